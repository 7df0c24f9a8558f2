"""The companion's MAVLink 2 link to its own autopilot (pymavlink): telemetry in, commands and setpoints out.

The only place where NED and WGS-84 meet the mission ENU frame (via
`companion.frames`). pymavlink's reads block, so a reader thread parses frames
and hands results to the event loop with `call_soon_threadsafe`; sends are
serialised by a lock. Timestamps come from the injected clock.

Flavour-specific encodings: PX4 custom_mode = main << 16 | sub << 24 and its
NAV_TAKEOFF altitude is AMSL; ArduCopter custom_mode is the mode number and
its take-off altitude is relative to home.
"""
from __future__ import annotations

import asyncio
import logging
import math
import os
import threading
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.frames import GeodeticOrigin, enu_to_ned, ned_to_enu
from companion.mavlink_url import parse_mavlink_url
from companion.sensing.transform import Pose

Array = NDArray[np.float64]
log = logging.getLogger(__name__)

MAV_COMP_ID_ONBOARD_COMPUTER = 191
#: SET_POSITION_TARGET_LOCAL_NED type mask: use vx, vy, vz only (ignore position, acceleration, yaw, yaw rate)
VELOCITY_ONLY_MASK = 0b0000_1101_1100_0111
_POSITION_IGNORE = 0b0000_0000_0000_0111
_ACCELERATION_IGNORE = 0b0000_0001_1100_0000
_YAW_IGNORE = 0b0000_1100_0000_0000  # yaw and yaw rate


def setpoint_mask(position: bool = False, acceleration: bool = False) -> int:
    """The type mask of a velocity setpoint with optional position and acceleration (never force, never yaw)."""
    return _YAW_IGNORE | (0 if position else _POSITION_IGNORE) | (0 if acceleration else _ACCELERATION_IGNORE)

PX4_MODES = {  # (main, sub) -> name
    (1, 0): "manual", (2, 0): "altctl", (3, 0): "posctl", (4, 2): "takeoff", (4, 3): "hold", (4, 4): "mission",
    (4, 5): "rtl", (4, 6): "land", (6, 0): "offboard", (4, 0): "auto",
}
PX4_SET = {"offboard": (6, 0), "hold": (4, 3), "land": (4, 6), "rtl": (4, 5), "takeoff": (4, 2)}
APM_MODES = {0: "stabilize", 3: "auto", 4: "guided", 5: "loiter", 6: "rtl", 9: "land", 16: "poshold", 17: "brake"}
APM_SET = {"guided": 4, "hold": 5, "loiter": 5, "rtl": 6, "land": 9, "brake": 17}


def decode_mode(flavour: str, custom_mode: int) -> str:
    if flavour == "px4":
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        return PX4_MODES.get((main, sub), PX4_MODES.get((main, 0), f"px4:{main}.{sub}"))
    return APM_MODES.get(custom_mode, f"apm:{custom_mode}")


@dataclass(frozen=True)
class AutopilotState:
    """Latest telemetry, in the mission frame. Times are on the injected clock (None: never seen)."""

    heartbeat_time: float | None = None
    flavour: str | None = None
    armed: bool = False
    mode: str = "unknown"
    position_enu_m: Array | None = None
    velocity_enu_m_s: Array | None = None
    relative_altitude_m: float = 0.0
    home_amsl_m: float | None = None
    landed: bool = True
    healthy: bool = False
    battery_fraction: float | None = None
    position_time: float | None = None
    signed: bool = False
    #: what the heartbeat's autopilot field says ("px4" or "ardupilot"), whatever the configured flavour
    reported_flavour: str | None = None
    #: ATTITUDE: roll, pitch, yaw of the body (FRD) relative to NED (rad)
    attitude_rpy_rad: tuple[float, float, float] | None = None

    @property
    def state_enu(self) -> Array | None:
        if self.position_enu_m is None or self.velocity_enu_m_s is None:
            return None
        return np.concatenate([self.position_enu_m, self.velocity_enu_m_s])


@dataclass(frozen=True)
class CommandResult:
    command: str
    accepted: bool
    reason: str


class AutopilotLink:
    """One MAVLink connection. Construct, `start(loop)`, then send; `close()` stops the reader."""

    def __init__(
        self, url: str, origin: GeodeticOrigin, clock: Callable[[], float], *, system_id: int,
        flavour: str = "auto", target_system: int | None = None, signing_key: bytes | None = None,
    ) -> None:
        # MAVLink 2 from the first frame: left to itself, mavutil starts in MAVLink 1 and swaps in a new
        # parser when the first v2 frame arrives, which silently drops the signing set up below
        os.environ["MAVLINK20"] = "1"
        from pymavlink import mavutil

        self._mavutil = mavutil
        self.url = url
        self.origin = origin
        self.clock = clock
        self.flavour_config = flavour
        self.target_system = target_system if target_system is not None else system_id
        link = parse_mavlink_url(url)
        # a serial device that cannot be opened raises serial.SerialException (an OSError) here
        self.conn = mavutil.mavlink_connection(
            link.device, baud=link.baud or 115200, source_system=system_id,
            source_component=MAV_COMP_ID_ONBOARD_COMPUTER, dialect="common", autoreconnect=True,
        )
        self.conn.mav.robust_parsing = True
        self.signing = signing_key is not None
        if signing_key is not None:
            self.conn.setup_signing(signing_key, sign_outgoing=True, allow_unsigned_callback=lambda *_: False)
        self.state = AutopilotState(flavour=None if flavour == "auto" else flavour)
        #: dropped input by reason (bad_crc, bad_signature, bad_data, wrong_source, bad_values); in Status.mavlink_rejected
        self.rejected: Counter[str] = Counter()
        self.setpoints_sent = 0  # told to a lock-step bridge in step_done (schema.StepDone.setpoints_sent)
        self._send_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._pending: dict[int, asyncio.Future[CommandResult]] = {}
        #: called on the event loop with each pose (position with each ATTITUDE, on the mission clock): a field
        #: radar's scan is put in the mission frame with the pose of its measurement time
        self.on_pose: Callable[[Pose], None] | None = None
        self._boot_offset_s: float | None = None  # mission clock − autopilot boot clock (SYSTEM_TIME)
        self._position_boot_s: float | None = None
        #: the autopilot's LOCAL_POSITION_NED origin in the mission frame, for position setpoints (None: none sent)
        self.local_origin_enu_m: Array | None = None

    @property
    def position_boot_s(self) -> float | None:
        """The autopilot's boot time (s) of the last GLOBAL_POSITION_INT (None before the first)."""
        return self._position_boot_s

    # ---------------------------------------------------------------- lifecycle
    def start(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self._thread = threading.Thread(target=self._reader, name=f"mavlink-{self.url}", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        try:
            self.conn.close()
        except OSError:
            pass

    # ---------------------------------------------------------------- reader thread
    def _reader(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.conn.recv_match(blocking=True, timeout=0.1)
            except (OSError, ValueError) as exc:  # a socket error or an unparsable frame: keep reading
                log.debug("mavlink read error: %s", exc)
                continue
            # pymavlink parses one message per call: drain what is buffered now, or a burst of
            # garbage (one BAD_DATA per byte) would delay real telemetry by a call per byte
            while msg is not None and not self._stop.is_set():
                try:
                    self._handle(msg)
                except (ValueError, TypeError, OverflowError) as exc:
                    self.rejected["bad_values"] += 1
                    log.warning("dropped %s: %s", msg.get_type(), exc)
                try:
                    msg = self.conn.recv_msg()
                except (OSError, ValueError) as exc:
                    log.debug("mavlink read error: %s", exc)
                    msg = None

    def _handle(self, msg: Any) -> None:
        t = msg.get_type()
        if t == "BAD_DATA":
            reason = str(getattr(msg, "reason", ""))
            kind = "bad_signature" if "signature" in reason else "bad_crc" if "CRC" in reason else "bad_data"
            self.rejected[kind] += 1
            log.debug("dropped MAVLink input: %s", reason[:200])
            return
        if msg.get_srcSystem() != self.target_system:
            self.rejected["wrong_source"] += 1
            return
        now = self.clock()
        st = self.state
        M = self._mavutil.mavlink
        if t == "HEARTBEAT":
            if msg.get_srcComponent() != 1 or msg.type == M.MAV_TYPE_ONBOARD_CONTROLLER:
                return
            reported = "px4" if msg.autopilot == M.MAV_AUTOPILOT_PX4 else "ardupilot"
            flavour = st.flavour or reported
            self.state = replace(st, heartbeat_time=now, flavour=flavour, reported_flavour=reported,
                                 armed=bool(msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED),
                                 mode=decode_mode(flavour, msg.custom_mode),
                                 signed=bool(getattr(msg, "_signed", False)) or self.signing)
        elif t == "GLOBAL_POSITION_INT":
            lat, lon, alt = msg.lat / 1e7, msg.lon / 1e7, msg.alt / 1e3
            vel = np.array([msg.vx, msg.vy, msg.vz], float) / 100.0
            if not (abs(lat) <= 90 and abs(lon) <= 180 and abs(alt) < 1e5):
                raise ValueError(f"position out of range: {lat}, {lon}, {alt}")
            pos = self.origin.enu_from_geodetic(lat, lon, alt)
            self.state = replace(st, position_enu_m=pos, velocity_enu_m_s=ned_to_enu(vel),
                                 relative_altitude_m=msg.relative_alt / 1e3, position_time=now,
                                 home_amsl_m=alt - msg.relative_alt / 1e3)
            self._position_boot_s = msg.time_boot_ms / 1e3
        elif t == "SYSTEM_TIME":
            if msg.time_unix_usec > 0:
                self._boot_offset_s = msg.time_unix_usec / 1e6 - msg.time_boot_ms / 1e3
        elif t == "ATTITUDE":
            att = (float(msg.roll), float(msg.pitch), float(msg.yaw))
            if all(math.isfinite(a) and abs(a) <= 2 * math.pi for a in att):
                self.state = replace(st, attitude_rpy_rad=att)
                self._add_pose(now, msg.time_boot_ms, att)
        elif t == "EXTENDED_SYS_STATE":
            self.state = replace(st, landed=msg.landed_state in (M.MAV_LANDED_STATE_ON_GROUND, M.MAV_LANDED_STATE_UNDEFINED))
        elif t == "SYS_STATUS":
            need = M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL | M.MAV_SYS_STATUS_SENSOR_GPS
            healthy = (msg.onboard_control_sensors_health & need) == need
            batt = None if msg.battery_remaining < 0 else min(1.0, msg.battery_remaining / 100.0)
            self.state = replace(st, healthy=healthy, battery_fraction=batt)
        elif t == "COMMAND_ACK":
            self._resolve(msg.command, msg.result == M.MAV_RESULT_ACCEPTED, _result_name(M, msg.result))
        elif t == "STATUSTEXT":
            log.info("autopilot STATUSTEXT: %s", str(msg.text)[:200])

    def _add_pose(self, now: float, attitude_boot_ms: int, att: tuple[float, float, float]) -> None:
        """One pose for the history, on the mission clock: the autopilot's own timestamps mapped by SYSTEM_TIME
        (the arrival time `now` until one is heard), the position carried to the attitude's time."""
        st = self.state
        if st.position_enu_m is None or st.velocity_enu_m_s is None:
            return
        t_att = attitude_boot_ms / 1e3
        pos = st.position_enu_m
        if self._position_boot_s is not None and abs(t_att - self._position_boot_s) < 1.0:
            pos = pos + (t_att - self._position_boot_s) * st.velocity_enu_m_s
        t = t_att + self._boot_offset_s if self._boot_offset_s is not None else now
        if self.on_pose is not None:
            self._to_loop(self.on_pose, Pose(t, pos, *att, velocity_enu_m_s=st.velocity_enu_m_s))

    def _to_loop(self, fn: Callable[..., None], *args: Any) -> None:
        if self._loop is not None and not self._loop.is_closed():
            try:
                self._loop.call_soon_threadsafe(fn, *args)
            except RuntimeError:
                pass

    def _resolve(self, command: int, accepted: bool, reason: str) -> None:
        def done() -> None:
            fut = self._pending.pop(command, None)
            if fut is not None and not fut.done():
                fut.set_result(CommandResult(str(command), accepted, reason))
        self._to_loop(done)

    # ---------------------------------------------------------------- sending
    def _send(self, fn_name: str, *args: Any) -> None:
        with self._send_lock:
            getattr(self.conn.mav, fn_name)(*args)

    def heartbeat(self) -> None:
        M = self._mavutil.mavlink
        self._send("heartbeat_send", M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE)

    def send_velocity_enu(self, velocity_enu_m_s: Array) -> None:
        """One velocity setpoint: SET_POSITION_TARGET_LOCAL_NED, velocity-only mask, MAV_FRAME_LOCAL_NED."""
        self.send_setpoint_enu(velocity_enu_m_s)

    def send_setpoint_enu(self, velocity_enu_m_s: Array, acceleration_enu_m_s2: Array | None = None,
                          position_enu_m: Array | None = None) -> None:
        """One SET_POSITION_TARGET_LOCAL_NED: velocity, plus acceleration and position feedforward when given.

        Both PX4 (offboard) and ArduCopter 4.1+ (GUIDED) take velocity + acceleration; the mask says
        which fields are used (`setpoint_mask`). `position_enu_m` is in the mission frame and goes out
        in the autopilot's local NED only when `local_origin_enu_m` is set (its LOCAL_POSITION_NED origin).
        Raises ValueError on a non-finite or misshapen input (nothing is sent).
        """
        v = _vec3(velocity_enu_m_s, "velocity")
        a = None if acceleration_enu_m_s2 is None else _vec3(acceleration_enu_m_s2, "acceleration")
        p = None if position_enu_m is None else _vec3(position_enu_m, "position")
        if p is not None:
            if self.local_origin_enu_m is None:
                raise ValueError("position setpoint needs local_origin_enu_m (the autopilot's local NED origin)")
            p = p - self.local_origin_enu_m
        vn = enu_to_ned(v)
        an = np.zeros(3) if a is None else enu_to_ned(a)
        pn = np.zeros(3) if p is None else enu_to_ned(p)
        M = self._mavutil.mavlink
        t_ms = int(self.clock() * 1000) & 0xFFFFFFFF
        self._send("set_position_target_local_ned_send", t_ms, self.target_system, 1, M.MAV_FRAME_LOCAL_NED,
                   setpoint_mask(position=p is not None, acceleration=a is not None),
                   float(pn[0]), float(pn[1]), float(pn[2]), float(vn[0]), float(vn[1]), float(vn[2]),
                   float(an[0]), float(an[1]), float(an[2]), 0, 0)
        self.setpoints_sent += 1

    async def command(self, name: str, argument: float | str | None = None, timeout_s: float = 1.5) -> CommandResult:
        """arm | disarm | takeoff (rel. alt m) | set_mode (name) | land | rtl; waits for the COMMAND_ACK."""
        M = self._mavutil.mavlink
        flavour = self.state.flavour or "px4"
        p = [0.0] * 7
        if name == "arm":
            cmd, p[0] = M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0
        elif name == "disarm":
            cmd = M.MAV_CMD_COMPONENT_ARM_DISARM
        elif name == "takeoff":
            cmd = M.MAV_CMD_NAV_TAKEOFF
            rel = float(argument)  # type: ignore[arg-type]
            p[3] = math.nan
            home = self.state.home_amsl_m
            p[4] = p[5] = math.nan
            p[6] = (home + rel) if flavour == "px4" and home is not None else rel
        elif name == "set_mode":
            cmd = M.MAV_CMD_DO_SET_MODE
            p[0] = float(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
            mode = str(argument)
            if flavour == "px4":
                if mode not in PX4_SET:
                    return CommandResult(name, False, f"no PX4 mode {mode!r}")
                p[1], p[2] = map(float, PX4_SET[mode])
            else:
                if mode not in APM_SET:
                    return CommandResult(name, False, f"no ArduCopter mode {mode!r}")
                p[1] = float(APM_SET[mode])
        elif name == "land":
            cmd = M.MAV_CMD_NAV_LAND
            p[4] = p[5] = math.nan
        elif name == "rtl":
            cmd = M.MAV_CMD_NAV_RETURN_TO_LAUNCH
        else:
            return CommandResult(name, False, f"unknown command {name!r}")
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[CommandResult] = loop.create_future()
        old = self._pending.pop(cmd, None)
        if old is not None and not old.done():
            old.set_result(CommandResult(name, False, "superseded"))
        self._pending[cmd] = fut
        self._send("command_long_send", self.target_system, 1, cmd, 0, *p)
        try:
            res = await asyncio.wait_for(fut, timeout_s)
        except asyncio.TimeoutError:
            self._pending.pop(cmd, None)
            return CommandResult(name, False, "no COMMAND_ACK")
        return CommandResult(name, res.accepted, res.reason)


def _vec3(x: Array, name: str) -> Array:
    v = np.asarray(x, float)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"refusing non-finite {name} setpoint {v}")
    return v


def _result_name(M: Any, result: int) -> str:
    for k in dir(M):
        if k.startswith("MAV_RESULT_") and getattr(M, k) == result:
            return k[len("MAV_RESULT_"):].lower()
    return str(result)
