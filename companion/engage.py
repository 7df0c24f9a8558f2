"""Engage sequence (sans-I/O): health → arm → take off → stream → OFFBOARD/GUIDED → track.

Bytes never enter here: the autopilot link turns MAVLink into `Telemetry` and
`Ack` inputs and turns `Command` outputs into MAVLink. Flavours differ in
order: ArduCopter takes off only in GUIDED, so it switches mode first; PX4
needs setpoints streaming before OFFBOARD is accepted, so it streams first.
Refusals and timeouts are events with reasons, retried up to `max_retries`.

Once airborne, a change into a mode the companion never asks for (LAND or RTL from the operator's emergency
path, a pilot's manual mode, a mission) means someone else has the vehicle: the machine goes to
TAKEN_OVER and commands nothing more (the caller stops streaming) until it is replaced after an
explicit `engage`. Leaving the tracking mode for the autopilot's own fallback (HOLD/LOITER after a
setpoint timeout) is not a take-over: the machine re-engages.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass, field


class Phase(str, enum.Enum):
    WAIT_HEALTH = "wait_health"
    SET_GUIDED = "set_guided"  # ArduPilot only, before arming
    ARMING = "arming"
    TAKING_OFF = "taking_off"
    PRE_STREAM = "pre_stream"  # PX4: setpoints must flow before OFFBOARD
    SET_OFFBOARD = "set_offboard"  # PX4 only
    TRACKING = "tracking"
    FAILED = "failed"
    TAKEN_OVER = "taken_over"  # terminal: someone else commanded the autopilot

#: modes the companion never commands while engaged: seen once airborne, someone else has the vehicle
FOREIGN_MODES = frozenset({"land", "rtl", "manual", "altctl", "posctl", "stabilize", "poshold", "mission", "auto",
                           "acro", "althold"})


@dataclass(frozen=True)
class Telemetry:
    time: float
    healthy: bool  # pre-arm checks pass, position valid
    armed: bool
    mode: str  # "offboard", "guided", "takeoff", "hold", "loiter", "land", "rtl", ...
    relative_altitude_m: float
    landed: bool


@dataclass(frozen=True)
class Ack:
    time: float
    command: str  # the Command.name it answers
    accepted: bool
    reason: str = ""


@dataclass(frozen=True)
class Command:
    name: str  # "arm" | "takeoff" | "set_mode"
    argument: float | str | None = None


@dataclass(frozen=True)
class EngageEvent:
    time: float
    phase: str
    message: str


@dataclass
class EngageMachine:
    flavour: str  # "px4" | "ardupilot"
    takeoff_altitude_m: float
    command_timeout_s: float = 3.0
    takeoff_timeout_s: float = 30.0
    health_timeout_s: float = 60.0
    pre_stream_s: float = 1.0
    max_retries: int = 3
    altitude_tolerance_m: float = 1.0
    phase: Phase = Phase.WAIT_HEALTH
    _phase_since: float | None = None
    _pending: Command | None = None
    _sent_at: float | None = None
    _retries: int = 0
    _last_mode: str | None = None  # the mode of the previous telemetry
    events: list[EngageEvent] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.flavour not in ("px4", "ardupilot"):
            raise ValueError(f"flavour must be 'px4' or 'ardupilot', got {self.flavour!r}")
        if not self.takeoff_altitude_m > 0:
            raise ValueError("takeoff_altitude_m must be positive")

    @property
    def wants_stream(self) -> bool:
        """Whether setpoints should be streaming now (PX4 needs them before the OFFBOARD switch)."""
        return self.phase in (Phase.PRE_STREAM, Phase.SET_OFFBOARD, Phase.TRACKING) or (
            self.flavour == "ardupilot" and self.phase is Phase.TRACKING
        )

    @property
    def tracking_mode(self) -> str:
        return "offboard" if self.flavour == "px4" else "guided"

    def _enter(self, phase: Phase, now: float, message: str) -> None:
        self.phase, self._phase_since = phase, now
        self._pending, self._sent_at, self._retries = None, None, 0
        self.events.append(EngageEvent(now, phase.value, message))

    def _send(self, cmd: Command, now: float) -> list[Command]:
        self._pending, self._sent_at = cmd, now
        return [cmd]

    def _await(self, cmd: Command, now: float, timeout: float) -> list[Command]:
        """Send cmd once; resend when the state it asks for has not appeared within the timeout."""
        if self._sent_at is None:
            return self._send(cmd, now)
        if now - self._sent_at > timeout:
            self._pending = cmd
            return self._retry(now, f"{cmd.name} timed out")
        return []

    def on_ack(self, ack: Ack) -> list[Command]:
        if self._pending is None or ack.command != self._pending.name:
            return []
        if ack.accepted:
            self._pending = None  # progress is judged from telemetry
            return []
        return self._retry(ack.time, f"{ack.command} refused: {ack.reason or 'no reason given'}")

    def _retry(self, now: float, why: str) -> list[Command]:
        self._retries += 1
        self.events.append(EngageEvent(now, self.phase.value, why))
        if self._retries > self.max_retries:
            failed_in = self.phase.value
            self._enter(Phase.FAILED, now, f"gave up in {failed_in} after {self.max_retries} retries: {why}")
            return []
        cmd = self._pending
        assert cmd is not None
        return self._send(cmd, now)

    @property
    def taken_over(self) -> bool:
        return self.phase is Phase.TAKEN_OVER

    def on_telemetry(self, t: Telemetry) -> list[Command]:
        """Advance on fresh telemetry; returns the commands to send now."""
        now = t.time
        if self._phase_since is None:
            self._phase_since = now
        ph = self.phase
        before, self._last_mode = self._last_mode, t.mode
        if (ph in (Phase.TAKING_OFF, Phase.PRE_STREAM, Phase.SET_OFFBOARD, Phase.TRACKING) and t.mode in FOREIGN_MODES
                and before is not None and before not in FOREIGN_MODES):
            # a change into a foreign mode (a sequence started in one, after `engage`, is no take-over)
            self._enter(Phase.TAKEN_OVER, now, f"operator took over: mode {before} -> {t.mode}, not commanded "
                                               "by the companion")
            return []
        if ph is Phase.WAIT_HEALTH:
            if t.healthy:
                self._enter(Phase.SET_GUIDED if self.flavour == "ardupilot" else Phase.ARMING, now, "vehicle healthy")
                return self.on_telemetry(t)
            if now - self._phase_since > self.health_timeout_s:
                self._enter(Phase.FAILED, now, "vehicle never became healthy")
            return []
        if ph is Phase.SET_GUIDED:
            if t.mode == "guided":
                self._enter(Phase.ARMING, now, "in GUIDED")
                return self.on_telemetry(t)
            return self._await(Command("set_mode", "guided"), now, self.command_timeout_s)
        if ph is Phase.ARMING:
            if t.armed:
                if t.relative_altitude_m >= self.takeoff_altitude_m - self.altitude_tolerance_m:
                    self._enter(self._after_takeoff(), now, "armed and already at altitude")
                    return []
                self._enter(Phase.TAKING_OFF, now, "armed")
                return self.on_telemetry(t)
            return self._await(Command("arm"), now, self.command_timeout_s)
        if ph is Phase.TAKING_OFF:
            if not t.armed:
                self._enter(Phase.ARMING, now, "disarmed during take-off")
                return []
            if t.relative_altitude_m >= self.takeoff_altitude_m - self.altitude_tolerance_m:
                self._enter(self._after_takeoff(), now, f"reached {t.relative_altitude_m:.1f} m")
                return []
            return self._await(Command("takeoff", self.takeoff_altitude_m), now, self.takeoff_timeout_s)
        if ph is Phase.PRE_STREAM:
            if now - self._phase_since >= self.pre_stream_s:
                self._enter(Phase.SET_OFFBOARD, now, "setpoints streaming")
                return self.on_telemetry(t)
            return []
        if ph is Phase.SET_OFFBOARD:
            if t.mode == "offboard":
                self._enter(Phase.TRACKING, now, "in OFFBOARD")
                return []
            return self._await(Command("set_mode", "offboard"), now, self.command_timeout_s)
        if ph is Phase.TRACKING:
            if not t.armed or t.mode != self.tracking_mode:
                self.events.append(EngageEvent(now, ph.value, f"left {self.tracking_mode} (mode {t.mode}, armed {t.armed})"))
                self._enter(Phase.ARMING if not t.armed else self._after_takeoff(), now, "re-engaging")
            return []
        return []

    def _after_takeoff(self) -> Phase:
        return Phase.PRE_STREAM if self.flavour == "px4" else Phase.TRACKING
