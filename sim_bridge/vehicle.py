"""One emulated multicopter: physics and the flight-mode state machine, sans-I/O.

Everything a MAVLink client can observe of a PX4 or ArduCopter vehicle that the
bridge emulates lives here, as a pure object: typed inputs plus ``now`` (s, on
the simulation clock) in, results and STATUSTEXT-like notices out. No sockets,
no clock reads. The MAVLink endpoint translates messages to these calls.

Frame: the vehicle's own local NED, origin at its home (as a real autopilot's
LOCAL_POSITION_NED); the bridge places homes in the mission frame.

Physics (per :meth:`Vehicle.advance`): the velocity follows the commanded
velocity through a first-order lag (time constant ``tau_s``) with an
acceleration limit, horizontal and vertical speed limits. Offboard/guided
setpoints take position, velocity and acceleration feedforward as PX4 and
ArduCopter 4.1+ do: v̇ = (v_sp + K(p_sp − p) − v)/τ + a_ff, which with the
feedforward held over a tick is the same lag toward v_sp + K(p_sp − p) + τ a_ff; a disarmed vehicle in
the air falls under gravity; the ground is at down = 0 (contact stops it, a hard
touchdown is reported). Battery drains while armed.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
G = 9.80665
FORCE_MAGIC = 21196
#: Longest physics tick (s). The velocity lag is discretised exactly, so accuracy does not hinge on it.
PHYSICS_DT_S = 0.1  # MAVLink param2 of COMPONENT_ARM_DISARM that bypasses checks


class Flavour(enum.Enum):
    PX4 = "px4"
    ARDUPILOT = "ardupilot"


class Mode(enum.Enum):
    """Flavour-neutral flight modes; :data:`PX4_MODES` and :data:`APM_MODES` give the wire numbers."""

    MANUAL = "MANUAL"
    POSCTL = "POSCTL"
    HOLD = "HOLD"  # PX4 AUTO.LOITER, ArduCopter LOITER
    TAKEOFF = "TAKEOFF"  # PX4 only (ArduCopter takes off in GUIDED)
    LAND = "LAND"
    RTL = "RTL"
    OFFBOARD = "OFFBOARD"  # PX4 only
    GUIDED = "GUIDED"  # ArduCopter only
    BRAKE = "BRAKE"  # ArduCopter only


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


#: PX4 custom_mode = main << 16 | sub << 24 (px4_custom_mode.h).
PX4_MODES: dict[Mode, int] = {
    Mode.MANUAL: px4_custom_mode(1),
    Mode.POSCTL: px4_custom_mode(3),
    Mode.TAKEOFF: px4_custom_mode(4, 2),  # 0x02040000
    Mode.HOLD: px4_custom_mode(4, 3),  # 0x03040000
    Mode.RTL: px4_custom_mode(4, 5),  # 0x05040000
    Mode.LAND: px4_custom_mode(4, 6),  # 0x06040000
    Mode.OFFBOARD: px4_custom_mode(6),  # 0x00060000
}
#: ArduCopter mode numbers (Copter/mode.h).
APM_MODES: dict[Mode, int] = {
    Mode.MANUAL: 0,  # STABILIZE
    Mode.GUIDED: 4,
    Mode.HOLD: 5,  # LOITER
    Mode.RTL: 6,
    Mode.LAND: 9,
    Mode.POSCTL: 16,  # POSHOLD
    Mode.BRAKE: 17,
}


class Landed(enum.IntEnum):
    """MAV_LANDED_STATE."""

    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class Severity(enum.IntEnum):
    """MAV_SEVERITY."""

    CRITICAL = 2
    WARNING = 4
    NOTICE = 5
    INFO = 6


@dataclass(frozen=True)
class Geofence:
    """A box in the vehicle's local NED frame (m) and what to do on a breach."""

    min_ned: tuple[float, float, float]
    max_ned: tuple[float, float, float]
    action: str = "hold"  # "none" (warn only), "hold", "rtl", "land"

    def __post_init__(self) -> None:
        if self.action not in ("none", "hold", "rtl", "land"):
            raise ValueError(f"geofence action must be none, hold, rtl or land, got {self.action!r}")
        if not all(lo < hi for lo, hi in zip(self.min_ned, self.max_ned)):
            raise ValueError("geofence max_ned must exceed min_ned on every axis")

    def inside(self, p_ned: Array) -> bool:
        lo, hi = self.min_ned, self.max_ned
        return (lo[0] <= p_ned[0] <= hi[0]) and (lo[1] <= p_ned[1] <= hi[1]) and (lo[2] <= p_ned[2] <= hi[2])


@dataclass(frozen=True)
class VehicleConfig:
    flavour: Flavour
    tau_s: float = 0.3  # velocity-loop time constant
    a_max_m_s2: float = 8.0
    v_max_h_m_s: float = 20.0
    v_max_up_m_s: float = 5.0
    v_max_down_m_s: float = 3.0
    takeoff_alt_m: float = 2.5  # MIS_TAKEOFF_ALT
    takeoff_speed_m_s: float = 1.5
    land_speed_m_s: float = 1.0
    rtl_alt_m: float = 30.0
    rtl_speed_m_s: float = 10.0
    hold_gain_1_s: float = 1.0
    offboard_loss_s: float = 1.0  # PX4 COM_OF_LOSS_T
    offboard_ready_s: float = 1.0  # setpoints this recent allow the switch into OFFBOARD
    guided_timeout_s: float = 3.0  # ArduCopter GUIDED velocity-command timeout
    disarm_after_land_s: float = 2.0  # PX4 COM_DISARM_LAND
    disarm_preflight_s: float = 10.0  # PX4 COM_DISARM_PRFLT (0 = off)
    link_loss_s: float = 0.0  # client-heartbeat loss failsafe timeout (0 = off)
    link_loss_action: str = "hold"
    battery_endurance_s: float = 1500.0  # full to empty at hover
    battery_low_fraction: float = 0.15  # refuse arming below
    battery_critical_fraction: float = 0.05  # land
    hard_touchdown_m_s: float = 3.0
    geofence: Geofence | None = None
    ready_after_s: float = 0.0  # EKF/GPS "warm-up" before arming is allowed

    def __post_init__(self) -> None:
        for name in ("tau_s", "a_max_m_s2", "v_max_h_m_s", "v_max_up_m_s", "v_max_down_m_s", "takeoff_speed_m_s",
                     "land_speed_m_s", "rtl_speed_m_s", "battery_endurance_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive and finite, got {v}")
        if self.link_loss_action not in ("hold", "rtl", "land"):
            raise ValueError(f"link_loss_action must be hold, rtl or land, got {self.link_loss_action!r}")


@dataclass(frozen=True)
class Result:
    """Outcome of a command: accepted, or refused with a reason (sent as COMMAND_ACK DENIED + STATUSTEXT)."""

    accepted: bool
    reason: str = ""

    @staticmethod
    def ok() -> "Result":
        return Result(True)

    @staticmethod
    def denied(reason: str) -> "Result":
        return Result(False, reason)


@dataclass(frozen=True)
class Notice:
    severity: Severity
    text: str


@dataclass
class _Setpoint:
    t: float
    velocity_ned: Array | None
    position_ned: Array | None
    acceleration_ned: Array | None = None


@dataclass
class Vehicle:
    """State and behaviour of one vehicle. All methods take the current simulation time `now` (s)."""

    config: VehicleConfig
    now: float = 0.0
    position_ned: Array = field(default_factory=lambda: np.zeros(3))
    velocity_ned: Array = field(default_factory=lambda: np.zeros(3))
    yaw_rad: float = 0.0
    #: tilt of a multirotor that accelerates (thrust along a − g): what ATTITUDE reports and the field radar sees
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    armed: bool = False
    mode: Mode = Mode.HOLD
    landed: Landed = Landed.ON_GROUND
    battery_fraction: float = 1.0
    notices: list[Notice] = field(default_factory=list)
    _hold_ned: Array = field(default_factory=lambda: np.zeros(3))
    _target_alt_m: float = 0.0
    _setpoint: _Setpoint | None = None
    _armed_at: float = 0.0
    _touchdown_at: float | None = None
    _last_client_heartbeat: float | None = None
    _was_inside_fence: bool = True
    _link_lost: bool = False
    _braking: bool = False  # decelerating to a stop; the hold point is set where it stops

    def __post_init__(self) -> None:
        self._hold_ned = self.position_ned.copy()

    # ------------------------------------------------------------------ queries
    @property
    def altitude_m(self) -> float:
        return float(-self.position_ned[2])

    @property
    def flying(self) -> bool:
        return self.landed is not Landed.ON_GROUND

    def custom_mode(self) -> int:
        table = PX4_MODES if self.config.flavour is Flavour.PX4 else APM_MODES
        return table[self.mode]

    def mode_from_custom(self, custom_mode: int) -> Mode | None:
        table = PX4_MODES if self.config.flavour is Flavour.PX4 else APM_MODES
        for mode, number in table.items():
            if number == custom_mode:
                return mode
        if self.config.flavour is Flavour.PX4 and custom_mode == px4_custom_mode(4):
            return Mode.HOLD  # AUTO with no sub-mode: PX4 treats as loiter
        return None

    def ready_to_arm(self, now: float) -> str | None:
        """None when arming is allowed, else the pre-arm failure reason."""
        if now < self.config.ready_after_s:
            return "Arming denied: EKF not ready"
        if self.battery_fraction < self.config.battery_low_fraction:
            return "Arming denied: battery low"
        if self.config.geofence is not None and not self.config.geofence.inside(self.position_ned):
            return "Arming denied: vehicle outside geofence"
        if self.mode in (Mode.LAND, Mode.RTL, Mode.BRAKE):
            return f"Arming denied: not armable in {self.mode.value}"
        return None

    def drain_notices(self) -> list[Notice]:
        out, self.notices = self.notices, []
        return out

    def _notice(self, text: str, severity: Severity = Severity.INFO) -> None:
        self.notices.append(Notice(severity, text))

    def start_airborne(self, altitude_m: float) -> None:
        """Scenario start: hovering armed in HOLD at `altitude_m` above home."""
        self.position_ned = np.array([0.0, 0.0, -float(altitude_m)])
        self.velocity_ned = np.zeros(3)
        self.armed, self.landed, self.mode, self._braking = True, Landed.IN_AIR, Mode.HOLD, False
        self._hold_ned = self.position_ned.copy()

    # ------------------------------------------------------------------ commands
    def arm(self, now: float, force: bool = False) -> Result:
        if self.armed:
            return Result.ok()
        if not force:
            reason = self.ready_to_arm(now)
            if reason is not None:
                self._notice(reason, Severity.CRITICAL)
                return Result.denied(reason)
        self.armed = True
        self._armed_at = now
        self._touchdown_at = None
        self._notice("Armed by external command")
        return Result.ok()

    def disarm(self, now: float, force: bool = False) -> Result:
        if not self.armed:
            return Result.ok()
        if self.flying and not force:
            reason = "Disarming denied: not landed"
            self._notice(reason, Severity.CRITICAL)
            return Result.denied(reason)
        self.armed = False
        self._notice("Disarmed by external command")
        return Result.ok()

    def takeoff(self, now: float, rel_alt_m: float | None) -> Result:
        """Climb to `rel_alt_m` above home (None: the configured takeoff altitude)."""
        alt = self.config.takeoff_alt_m if rel_alt_m is None or not math.isfinite(rel_alt_m) else rel_alt_m
        if not (0.5 <= alt <= 500.0):
            return self._deny(f"Takeoff denied: altitude {alt:.1f} m out of range")
        if not self.armed:
            return self._deny("Takeoff denied: disarmed")
        if self.config.flavour is Flavour.ARDUPILOT:
            if self.mode is not Mode.GUIDED:
                return self._deny("Takeoff denied: mode not GUIDED")
            if self.flying:
                return self._deny("Takeoff denied: already flying")
        self._target_alt_m = alt
        self._hold_ned = np.array([self.position_ned[0], self.position_ned[1], -alt])
        if self.config.flavour is Flavour.PX4:
            self.mode = Mode.TAKEOFF
        self.landed = Landed.TAKEOFF
        self._setpoint = None
        self._notice(f"Takeoff to {alt:.1f} m")
        return Result.ok()

    def set_mode(self, now: float, mode: Mode) -> Result:
        flav = self.config.flavour
        table = PX4_MODES if flav is Flavour.PX4 else APM_MODES
        if mode not in table:
            return self._deny(f"Mode {mode.value} not available on {flav.value}")
        if mode is self.mode:
            return Result.ok()
        if mode is Mode.OFFBOARD:
            sp = self._setpoint
            if sp is None or now - sp.t > self.config.offboard_ready_s:
                return self._deny("Switching to Offboard denied: no recent setpoints")
        if mode is Mode.TAKEOFF:
            return self.takeoff(now, None)
        self._enter(mode, now)
        return Result.ok()

    def land(self, now: float) -> Result:
        if not self.armed:
            return self._deny("Land denied: disarmed")
        self._enter(Mode.LAND, now)
        return Result.ok()

    def return_to_launch(self, now: float) -> Result:
        if not self.armed:
            return self._deny("RTL denied: disarmed")
        self._enter(Mode.RTL, now)
        return Result.ok()

    def setpoint(self, now: float, velocity_ned: Array | None, position_ned: Array | None,
                 acceleration_ned: Array | None = None) -> Result:
        """SET_POSITION_TARGET_LOCAL_NED content, already checked finite and in frame by the endpoint.

        Any of position, velocity and acceleration (feedforward), as both flavours take them. Outside the
        airframe's limits the autopilots' own checks apply: velocity is clamped to the horizontal and vertical
        maxima (PX4 MPC_XY_VEL_MAX / MPC_Z_VEL_MAX_UP / _DN in PositionControl, ArduCopter WPNAV_SPEED /
        _UP / _DN in its position controller), also after the position error's feedback, acceleration to
        ``a_max_m_s2``; ArduCopter ignores a GUIDED position target outside its fence, PX4 takes it and the
        fence's breach action acts when the vehicle gets there.
        """
        if velocity_ned is None and position_ned is None and acceleration_ned is None:
            return self._deny("setpoint has neither position, velocity nor acceleration")
        if self.config.flavour is Flavour.ARDUPILOT and self.mode is not Mode.GUIDED:
            return Result.denied("setpoint ignored: not in GUIDED")
        if self.config.flavour is Flavour.ARDUPILOT and velocity_ned is None and position_ned is not None \
                and acceleration_ned is not None:  # ArduCopter's GUIDED has no position + acceleration target
            return Result.denied("setpoint ignored: position with acceleration needs a velocity")
        fence = self.config.geofence
        if self.config.flavour is Flavour.ARDUPILOT and position_ned is not None and fence is not None \
                and not fence.inside(np.asarray(position_ned, float)):  # ArduCopter: DEST_OUTSIDE_FENCE, ignored
            return Result.denied("setpoint ignored: destination outside the fence")
        v = None if velocity_ned is None else _clip_velocity(np.asarray(velocity_ned, float), self.config)
        p = None if position_ned is None else np.asarray(position_ned, float)
        a = None if acceleration_ned is None else _clip_acceleration(np.asarray(acceleration_ned, float), self.config)
        self._setpoint = _Setpoint(now, v, p, a)
        return Result.ok()

    def client_heartbeat(self, now: float) -> None:
        self._last_client_heartbeat = now
        if self._link_lost:
            self._link_lost = False
            self._notice("Data link regained")

    def _deny(self, reason: str) -> Result:
        self._notice(reason, Severity.CRITICAL)
        return Result.denied(reason)

    def _enter(self, mode: Mode, now: float) -> None:
        if mode in (Mode.HOLD, Mode.BRAKE, Mode.POSCTL, Mode.MANUAL, Mode.GUIDED):
            self._hold_ned = self.position_ned.copy()
            self._braking = self.flying
        if mode is Mode.LAND and self.flying:
            self.landed = Landed.LANDING
        self.mode = mode

    # ------------------------------------------------------------------ physics
    def advance(self, now: float) -> None:
        """Integrate from self.now to `now` in ticks of at most PHYSICS_DT_S."""
        dt_total = now - self.now
        if dt_total <= 0:
            return
        n = max(1, math.ceil(dt_total / PHYSICS_DT_S - 1e-9))
        for i in range(1, n + 1):
            self._tick(self.now + dt_total * i / n, dt_total / n)
        self.now = now

    def _tick(self, t: float, dt: float) -> None:
        cfg = self.config
        self._failsafes(t)
        if not self.armed:
            if self.flying:  # free fall
                self.velocity_ned = self.velocity_ned + np.array([0.0, 0.0, G * dt])
                self.position_ned = self.position_ned + self.velocity_ned * dt
                self._ground_contact(t)
            else:
                self.velocity_ned = np.zeros(3)
            return
        self.battery_fraction = max(0.0, self.battery_fraction - dt / cfg.battery_endurance_s)
        v_cmd = self._commanded_velocity(t)
        dv = (v_cmd - self.velocity_ned) * (1.0 - math.exp(-dt / cfg.tau_s))  # exact first-order lag
        a = math.sqrt(dv[0] * dv[0] + dv[1] * dv[1] + dv[2] * dv[2]) / dt
        if a > cfg.a_max_m_s2:
            dv *= cfg.a_max_m_s2 / a
        v_old = self.velocity_ned
        self.velocity_ned = _clip_velocity(self.velocity_ned + dv, cfg)
        self._tilt((self.velocity_ned - v_old) / dt)
        if not self.flying:
            if self.velocity_ned[2] < -0.05:  # climbing away from the ground
                self.landed = Landed.IN_AIR if self.mode is not Mode.TAKEOFF else Landed.TAKEOFF
            else:
                self.velocity_ned = np.zeros(3)
        self.position_ned = self.position_ned + self.velocity_ned * dt
        vn, ve = float(self.velocity_ned[0]), float(self.velocity_ned[1])
        if vn * vn + ve * ve > 0.25:
            self.yaw_rad = math.atan2(ve, vn)
        self._ground_contact(t)
        self._mode_progress(t)

    def _tilt(self, accel_ned: np.ndarray) -> None:
        """Roll and pitch that point a multirotor's thrust along (a − g) at its yaw (no attitude rate limit)."""
        c, s_ = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        a_fwd = c * accel_ned[0] + s_ * accel_ned[1]
        a_right = -s_ * accel_ned[0] + c * accel_ned[1]
        lift = max(G - accel_ned[2], 1.0)
        self.pitch_rad = -math.atan2(a_fwd, lift)
        self.roll_rad = math.atan2(a_right * math.cos(self.pitch_rad), lift)

    def _ground_contact(self, t: float) -> None:
        if self.position_ned[2] < 0.0 or not self.flying or self.velocity_ned[2] < 0.0:
            return
        speed = float(self.velocity_ned[2])
        self.position_ned[2] = 0.0
        self.velocity_ned = np.zeros(3)
        if speed > self.config.hard_touchdown_m_s:
            self._notice(f"Hard touchdown at {speed:.1f} m/s", Severity.CRITICAL)
        if self.landed is Landed.TAKEOFF and self.armed:
            return
        self.landed = Landed.ON_GROUND
        self._touchdown_at = t
        if self.armed:
            self._notice("Landing detected")

    def _commanded_velocity(self, t: float) -> Array:
        cfg = self.config
        m = self.mode
        if m is Mode.TAKEOFF or (self.landed is Landed.TAKEOFF and m is Mode.GUIDED):
            return self._goto(self._hold_ned, cfg.takeoff_speed_m_s)
        if m is Mode.LAND:
            v = self._goto(np.array([self._hold_ned[0], self._hold_ned[1], self.position_ned[2]]), 2.0)
            v[2] = cfg.land_speed_m_s if self.flying else 0.0
            return v
        if m is Mode.RTL:
            home = np.zeros(3)
            horiz = float(np.hypot(*(self.position_ned[:2] - home[:2])))
            if self.altitude_m < cfg.rtl_alt_m - 0.5 and horiz > 2.0:
                return np.array([0.0, 0.0, -cfg.v_max_up_m_s])
            if horiz > 1.0:
                target = np.array([home[0], home[1], min(self.position_ned[2], -cfg.rtl_alt_m)])
                return self._goto(target, cfg.rtl_speed_m_s)
            self._hold_ned = np.array([0.0, 0.0, 0.0])
            self._enter(Mode.LAND, t)
            return np.zeros(3)
        if m in (Mode.OFFBOARD, Mode.GUIDED):
            sp = self._setpoint
            if sp is not None and (m is Mode.OFFBOARD or t - sp.t <= cfg.guided_timeout_s):
                if sp.velocity_ned is not None or sp.acceleration_ned is not None:
                    if m is Mode.GUIDED and not self.flying:
                        return np.zeros(3)  # ArduCopter needs a takeoff first
                    v = sp.velocity_ned if sp.velocity_ned is not None else self.velocity_ned
                    if sp.position_ned is not None:  # position error feedback on top of the velocity feedforward
                        v = _clip_velocity(v + (sp.position_ned - self.position_ned) * cfg.hold_gain_1_s, cfg)
                    if sp.acceleration_ned is not None:
                        v = v + cfg.tau_s * sp.acceleration_ned
                    return v
                target = sp.position_ned if sp.position_ned is not None else self._hold_ned
                return self._goto(target, cfg.v_max_h_m_s)
            return self._hold()
        return self._hold()

    def _hold(self) -> Array:
        """Brake to a stop, then hold the point where the vehicle stopped."""
        if not self.flying:
            return np.zeros(3)
        if self._braking:
            v = self.velocity_ned
            if v[0] * v[0] + v[1] * v[1] + v[2] * v[2] > 0.09:
                return np.zeros(3)
            self._braking = False
            self._hold_ned = self.position_ned.copy()
        return self._goto(self._hold_ned, self.config.v_max_h_m_s)

    def _goto(self, target: Array, speed: float) -> Array:
        v = (target - self.position_ned) * self.config.hold_gain_1_s
        n = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
        return v * (speed / n) if n > speed else v

    def _mode_progress(self, t: float) -> None:
        cfg = self.config
        if self.landed is Landed.TAKEOFF and self.altitude_m >= self._target_alt_m - 0.3:
            self.landed = Landed.IN_AIR
            if self.mode is Mode.TAKEOFF:
                self.mode = Mode.HOLD
            self._notice("Takeoff complete")
        if self.landed is Landed.IN_AIR and self.mode is Mode.LAND:
            self.landed = Landed.LANDING
        if self.mode is Mode.OFFBOARD or self.mode is Mode.GUIDED:
            sp = self._setpoint
            if self.mode is Mode.GUIDED and sp is not None and t - sp.t > cfg.guided_timeout_s \
                    and (sp.velocity_ned is not None or sp.acceleration_ned is not None):
                self._braking = True
                self._setpoint = None  # stop, then hold where stopped
        # auto-disarm
        if self.armed and not self.flying:
            if self._touchdown_at is not None and t - self._touchdown_at >= cfg.disarm_after_land_s:
                self.armed = False
                self._notice("Disarmed after landing")
                if self.mode in (Mode.LAND, Mode.RTL):
                    self._enter(Mode.HOLD if cfg.flavour is Flavour.PX4 else Mode.LAND, t)
            elif (self._touchdown_at is None and cfg.disarm_preflight_s > 0
                  and t - self._armed_at >= cfg.disarm_preflight_s and self.landed is Landed.ON_GROUND):
                self.armed = False
                self._notice("Disarmed: no takeoff after arming")

    def _failsafes(self, t: float) -> None:
        cfg = self.config
        if not self.armed or not self.flying:
            return
        if self.mode is Mode.OFFBOARD:
            sp = self._setpoint
            if sp is None or t - sp.t > cfg.offboard_loss_s + 1e-9:
                self._enter(Mode.HOLD, t)
                self._notice("Failsafe: offboard signal lost, switching to Hold", Severity.WARNING)
        fence = cfg.geofence
        if fence is not None:
            inside = fence.inside(self.position_ned)
            user_mode = self.mode in (Mode.OFFBOARD, Mode.GUIDED, Mode.POSCTL, Mode.MANUAL, Mode.TAKEOFF)
            if not inside and (self._was_inside_fence or user_mode):
                self._notice(f"Geofence breached, action {fence.action}", Severity.CRITICAL)
                self._action(fence.action, t, back_inside=True)
            self._was_inside_fence = inside
        if cfg.link_loss_s > 0 and self._last_client_heartbeat is not None and not self._link_lost \
                and t - self._last_client_heartbeat > cfg.link_loss_s:
            self._link_lost = True
            self._notice(f"Failsafe: data link lost, action {cfg.link_loss_action}", Severity.WARNING)
            self._action(cfg.link_loss_action, t)
        if self.battery_fraction <= cfg.battery_critical_fraction and self.mode is not Mode.LAND:
            self._notice("Failsafe: battery critical, landing", Severity.CRITICAL)
            self._enter(Mode.LAND, t)

    def _action(self, action: str, t: float, back_inside: bool = False) -> None:
        if action == "hold":
            self._enter(Mode.HOLD if self.config.flavour is Flavour.PX4 else Mode.BRAKE, t)
            if back_inside and self.config.geofence is not None:
                fence = self.config.geofence
                self._hold_ned = np.clip(self.position_ned, np.add(fence.min_ned, 1.0), np.subtract(fence.max_ned, 1.0))
                self._braking = False  # go straight back inside
        elif action == "rtl":
            self._enter(Mode.RTL, t)
        elif action == "land":
            self._enter(Mode.LAND, t)


def _clip_acceleration(a: Array, cfg: VehicleConfig) -> Array:
    n = float(np.linalg.norm(a))
    return a * (cfg.a_max_m_s2 / n) if n > cfg.a_max_m_s2 else a


def _clip_velocity(v: Array, cfg: VehicleConfig) -> Array:
    vn, ve, vd = float(v[0]), float(v[1]), float(v[2])
    h = math.hypot(vn, ve)
    if h > cfg.v_max_h_m_s:
        vn, ve = vn * cfg.v_max_h_m_s / h, ve * cfg.v_max_h_m_s / h
    return np.array([vn, ve, min(max(vd, -cfg.v_max_up_m_s), cfg.v_max_down_m_s)])
