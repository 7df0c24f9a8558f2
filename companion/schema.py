"""The one wire schema: every payload that crosses a process over Zenoh (docs/architecture.md, "Wire contract").

Every message is a frozen pydantic model with ``extra="forbid"`` and finite
numbers only, and carries

* ``kind``            – discriminator naming the payload type,
* ``version``         – :data:`SCHEMA_VERSION`; any other value is refused,
* ``sender``          – ``"<agent id>"`` for a companion, ``"bridge"``, ``"gcs"``, ``"recorder"``,
* ``time_pertaining`` – when the data holds (s, on the mission clock: sim time in SITL, UNIX time in the field),
* ``time_sent``       – when it was published (s, same clock), kept apart as in Stone Soup's ``edge.py``.

Vectors are in the mission ENU frame, SI units, angles in radians.

Key space (helpers in :class:`keys`), all below ``trackjam/<mission>/``:

=================================  ======================  =========================
key                                from → to               payload
=================================  ======================  =========================
``agent/<id>/estimate``            companion → all         :class:`Estimate`
``agent/<id>/plan``                companion → all         :class:`Plan`
``agent/<id>/status``              companion → gcs         :class:`Status`
``agent/<id>/event``               companion → gcs         :class:`Event`
``alive/<id>``                     companion (liveliness)  (token, no payload)
``cmd/<id>``, ``cmd/all``          gcs → companion (query) :class:`Command` → :class:`CommandReply`
``sim/clock``                      bridge → all            :class:`SimClock`
``sim/tick``                       bridge → companions     :class:`SimTick` (lock-step, inside a step)
``sim/radar/<id>``                 bridge → companion id   :class:`SimRadar`
``agent/<id>/radar_scan``          radar driver → id       :class:`RadarScan` (field radar, sensor frame)
``sim/truth/state``                bridge → recorder       :class:`SimTruth`
``sim/truth/events``               bridge → recorder       :class:`SimTruthEvents`
``sim/step_done/<id>``             companion → bridge      :class:`StepDone`
``sim/fault/<id>``                 harness → bridge        :class:`SimFault` (fault injection)
=================================  ======================  =========================

Lock-step protocol (SITL): the bridge publishes ``sim/clock`` for step k (sim
time t_k). Each live companion runs its planning step for k and then publishes
``StepDone(step=k)`` on ``sim/step_done/<id>``. The bridge advances to k+1 when
every live companion (liveliness ``alive/<id>``) has reported k, or when its
wall-time deadline for the step passes. ``sim/truth/**`` is never read by a companion.
The bridge publishes radar and truth of step k before the clock of step k, but samples on
different keys may be delivered in either order: match ``sim/radar/<id>`` to the clock by
its ``step`` field. Setpoints for step k must be sent over MAVLink before ``StepDone(k)``.
Inside the step (``SimClock.setpoint_period_s`` set), the bridge flies to each multiple t of that
period, sends the telemetry of t, publishes ``SimTick(step=k, substep=i, sim_time_s=t)`` and waits for
``StepDone(step=k, substep=i)`` from the same companions, each sent after the setpoint for t: the
setpoint stream within a step on simulated time, as the 20 Hz stream does on wall time.

:func:`decode` validates and raises :class:`SchemaError` on anything bad (bytes
that are not JSON, a wrong version, an unknown kind or field, a non-finite
number, a shape error); :func:`check_key` checks that the sender matches the id
in the key the message arrived on. Receivers drop, count and log; they never crash.
"""
from __future__ import annotations

import json
import re
from typing import Annotated, Any, Literal, TypeVar, Union

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, field_validator, model_validator

SCHEMA_VERSION = 1
#: Larger payloads are refused before parsing.
MAX_MESSAGE_BYTES = 1 << 20
KEY_PREFIX = "trackjam"

Finite = Annotated[float, Field(allow_inf_nan=False)]
NonNeg = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Time = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Step = Annotated[int, Field(ge=0)]
ModelName = Annotated[str, Field(pattern=r"^(p1(:[0-9]{1,2})?|cv|manoeuvre|land)$")]
AgentId = Annotated[int, Field(ge=1, le=255)]
Vec3 = tuple[Finite, Finite, Finite]
Vec6 = tuple[Finite, Finite, Finite, Finite, Finite, Finite]
Mat6 = tuple[Vec6, Vec6, Vec6, Vec6, Vec6, Vec6]
Text = Annotated[str, Field(max_length=1000)]
Scalar = Union[bool, int, Finite, Annotated[str, Field(max_length=200)]]
_SENDER_RE = r"^(bridge|gcs|recorder|harness|[1-9][0-9]{0,2})$"
Sender = Annotated[str, Field(pattern=_SENDER_RE)]


class SchemaError(ValueError):
    """A message that failed decoding or validation; `reason` says why (for the drop counter's log)."""

    def __init__(self, reason: str, key: str | None = None) -> None:
        self.reason = reason
        self.key = key
        super().__init__(f"{reason}" + (f" (key {key})" if key else ""))


class _Message(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, strict=False)

    version: Literal[1] = SCHEMA_VERSION
    sender: Sender
    time_pertaining: Time
    time_sent: Time

    @field_validator("version", mode="before")
    @classmethod
    def _integer_version(cls, v: Any) -> Any:
        if type(v) is not int:  # JSON `true` equals 1 in Python: a version is an integer, nothing else
            raise ValueError(f"schema version {v!r} is not an integer")
        return v

    @property
    def sender_agent_id(self) -> int | None:
        """The sender as an agent id, or None for bridge/gcs/recorder/harness."""
        return int(self.sender) if self.sender.isdigit() else None


# ---------------------------------------------------------------- companion → all / gcs


class Estimate(_Message):
    """Local EAP estimate (μ_j, P_j) of agent j after its particle filter (eq. EAP), the input to fusion."""

    kind: Literal["estimate"] = "estimate"
    step: Step
    mean_enu: Vec6  # [p (m), v (m/s)]
    covariance_enu: Mat6
    detected: bool
    motion_model: Literal["p1", "cv"] = "p1"
    degenerate: bool = False  # all particle weights were zero; the predicted prior was published
    #: motion-hypothesis probabilities after the update (companion.core.estimation.imm); None: one model.
    #: Keys: p1, cv, manoeuvre, land; "p1:k" for P1 toward goal candidate k (`target.goal_candidates_m`)
    model_probabilities: Annotated[dict[ModelName, NonNeg], Field(max_length=20)] | None = None

    @model_validator(mode="after")
    def _covariance(self) -> "Estimate":
        P = self.covariance_enu
        for i in range(6):
            if P[i][i] < 0:
                raise ValueError(f"covariance_enu[{i}][{i}] is negative")
            for j in range(i):
                if abs(P[i][j] - P[j][i]) > 1e-6 * (1.0 + abs(P[i][j])):
                    raise ValueError(f"covariance_enu is not symmetric at [{i}][{j}]")
        mp = self.model_probabilities
        if mp is not None and (not mp or abs(sum(mp.values()) - 1.0) > 1e-6):
            raise ValueError(f"model_probabilities must sum to 1, got {sum(mp.values()) if mp else 'none'}")
        return self


class Plan(_Message):
    """Agent j's P3 plan for steps t+1..t+T (Sec. Distributed Control)."""

    kind: Literal["plan"] = "plan"
    step: Step
    positions_enu: Annotated[tuple[Vec3, ...], Field(min_length=1, max_length=100)]
    velocities_enu: Annotated[tuple[Vec3, ...], Field(min_length=1, max_length=100)]
    solve_status: Literal["optimal", "time_limit", "recovery", "infeasible", "error", "shifted", "hold"]
    solve_time_s: NonNeg
    predicted: bool = False  # True when this is the previous plan shifted, not a fresh solve

    @model_validator(mode="after")
    def _lengths(self) -> "Plan":
        if len(self.positions_enu) != len(self.velocities_enu):
            raise ValueError(
                f"positions_enu has {len(self.positions_enu)} rows, velocities_enu {len(self.velocities_enu)}")
        return self


class Status(_Message):
    """Companion health for the console, about 1 Hz."""

    kind: Literal["status"] = "status"
    mode: Annotated[str, Field(max_length=40)]  # e.g. "idle", "engaging", "tracking", "holding", "landing"
    armed: bool
    autopilot_link_ok: bool
    peers_alive: tuple[AgentId, ...] = ()
    position_enu: Vec3 | None = None
    velocity_enu: Vec3 | None = None
    battery_fraction: Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)] | None = None
    last_step: Step | None = None
    last_step_duration_s: NonNeg | None = None
    safety_state: Annotated[str, Field(max_length=40)] = "nominal"
    #: inputs dropped so far (bad, spoofed, stale or replayed Zenoh messages and refused commands; bad MAVLink)
    zenoh_rejected: Annotated[int, Field(ge=0)] = 0
    mavlink_rejected: Annotated[int, Field(ge=0)] = 0
    #: step-log records lost to failed writes (disk full): flight goes on, the console shows it
    log_write_errors: Annotated[int, Field(ge=0)] = 0


class Event(_Message):
    """Something the console shows in its log: detection, interference, safety transition, error."""

    kind: Literal["event"] = "event"
    category: Literal["detection", "interference", "safety", "error", "info"]
    severity: Literal["info", "warning", "error", "critical"] = "info"
    text: Text
    step: Step | None = None
    data: dict[Annotated[str, Field(max_length=64)], Scalar] = {}


# ---------------------------------------------------------------- gcs → companion (queryable)

CommandName = Literal["engage", "disengage", "hold", "return", "land", "set_goal", "set_weights"]


class WeightsMsg(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)
    w1: NonNeg
    w2: NonNeg
    w3: NonNeg


class Command(_Message):
    """An operator command sent as a query on ``cmd/<id>`` or ``cmd/all``; answered by :class:`CommandReply`."""

    kind: Literal["command"] = "command"
    request_id: Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.:-]+$")]
    command: CommandName
    goal_enu: Vec3 | None = None
    weights: WeightsMsg | None = None

    @model_validator(mode="after")
    def _arguments(self) -> "Command":
        if (self.command == "set_goal") != (self.goal_enu is not None):
            raise ValueError("goal_enu is required by set_goal and only by it")
        if (self.command == "set_weights") != (self.weights is not None):
            raise ValueError("weights is required by set_weights and only by it")
        return self


class CommandReply(_Message):
    """The ack (accepted) or refusal (with a reason) of one :class:`Command`."""

    kind: Literal["command_reply"] = "command_reply"
    request_id: Annotated[str, Field(min_length=1, max_length=64)]
    command: CommandName
    accepted: bool
    reason: Text = ""


# ---------------------------------------------------------------- simulation (bridge)


class SimClock(_Message):
    """Simulated time at step k: t = k Δt. Lock-step: companions run step k on receipt."""

    kind: Literal["sim_clock"] = "sim_clock"
    step: Step
    sim_time_s: Time
    dt_s: Annotated[float, Field(gt=0, allow_inf_nan=False)]
    mode: Literal["lockstep", "realtime"]
    final: bool = False  # the last step of the run
    #: lock-step: the bridge asks for a setpoint at every multiple of this inside the step (`SimTick`);
    #: None: it flies the whole step on the last setpoint it has
    setpoint_period_s: Annotated[float, Field(gt=0, allow_inf_nan=False)] | None = None


class SimTick(_Message):
    """Lock-step, inside step k: the bridge has flown to t_k + i·period and waits for each companion's setpoint
    for that time (`StepDone` with this `substep`), sent from the telemetry of t."""

    kind: Literal["sim_tick"] = "sim_tick"
    step: Step
    substep: Annotated[int, Field(ge=1, le=10_000)]
    sim_time_s: Time


class SimRadar(_Message):
    """Radar of agent `agent_id` at step k: [range, azimuth, inclination] (eq. measurement_model) or not detected."""

    kind: Literal["sim_radar"] = "sim_radar"
    agent_id: AgentId
    step: Step
    detected: bool
    measurement: Vec3 | None = None  # (m, rad, rad); present iff detected

    @model_validator(mode="after")
    def _consistent(self) -> "SimRadar":
        if self.detected != (self.measurement is not None):
            raise ValueError("measurement must be present exactly when detected is true")
        if self.measurement is not None and self.measurement[0] < 0:
            raise ValueError("measurement range must be non-negative")
        return self


class RadarDetection(BaseModel):
    """One return in the radar's own frame (x boresight, y right, z down): range, azimuth (positive to the
    right), elevation (positive up), each with its 1-σ noise, as the sensor reports it."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)
    range_m: Annotated[float, Field(gt=0, le=1e5, allow_inf_nan=False)]
    azimuth_rad: Annotated[float, Field(ge=-3.1416, le=3.1416, allow_inf_nan=False)]
    elevation_rad: Annotated[float, Field(ge=-1.5708, le=1.5708, allow_inf_nan=False)]
    sigma_range_m: Annotated[float, Field(gt=0, le=1e3, allow_inf_nan=False)]
    sigma_azimuth_rad: Annotated[float, Field(gt=0, le=3.1416, allow_inf_nan=False)]
    sigma_elevation_rad: Annotated[float, Field(gt=0, le=3.1416, allow_inf_nan=False)]


class ScanVolume(BaseModel):
    """The volume one scan covered, in the sensor frame: the negative information of "no return" holds there only."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)
    max_range_m: Annotated[float, Field(gt=0, le=1e5, allow_inf_nan=False)]
    azimuth_min_rad: Annotated[float, Field(ge=-3.1416, le=3.1416, allow_inf_nan=False)] = -3.1416
    azimuth_max_rad: Annotated[float, Field(ge=-3.1416, le=3.1416, allow_inf_nan=False)] = 3.1416
    elevation_min_rad: Annotated[float, Field(ge=-1.5708, le=1.5708, allow_inf_nan=False)] = -1.5708
    elevation_max_rad: Annotated[float, Field(ge=-1.5708, le=1.5708, allow_inf_nan=False)] = 1.5708

    @model_validator(mode="after")
    def _ordered(self) -> "ScanVolume":
        if self.azimuth_min_rad > self.azimuth_max_rad or self.elevation_min_rad > self.elevation_max_rad:
            raise ValueError("scan volume limits must be min <= max")
        return self


class RadarScan(_Message):
    """One completed scan of a field radar (driver → companion): the volume it covered and what it found.

    ``time_pertaining`` is the scan's measurement time on the mission clock; ``detections`` empty is an
    explicit empty scan (negative information inside ``volume``). Sender: the drone's own agent id."""

    kind: Literal["radar_scan"] = "radar_scan"
    sensor: Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.:-]+$")]
    volume: ScanVolume
    detections: Annotated[tuple[RadarDetection, ...], Field(max_length=64)] = ()


class AgentTruth(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)
    agent_id: AgentId
    state_enu: Vec6
    armed: bool
    mode: Annotated[str, Field(max_length=40)]
    battery_fraction: Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)]


class SimTruth(_Message):
    """Ground truth of the target and every agent at step k. For the recorder/evaluation only."""

    kind: Literal["sim_truth"] = "sim_truth"
    step: Step
    target_state_enu: Vec6
    target_landed: bool = False
    agents: tuple[AgentTruth, ...]


class SimTruthEvents(_Message):
    """Jamming (agent has the true target inside R) and interference (ordered pairs (i, j): i inside j's R)."""

    kind: Literal["sim_truth_events"] = "sim_truth_events"
    step: Step
    jamming: tuple[AgentId, ...]
    interference: tuple[tuple[AgentId, AgentId], ...]
    jammed_seconds: NonNeg = 0.0  # consecutive seconds the target has been jammed


class StepDone(_Message):
    """Companion `sender` finished lock-step step k (see module docstring)."""

    kind: Literal["step_done"] = "step_done"
    step: Step
    duration_s: NonNeg | None = None  # wall time the step took
    # SET_POSITION_TARGET_LOCAL_NED frames sent to the autopilot so far: the bridge integrates the step only once
    # its vehicle has read them (a pty hands bytes over asynchronously, after the Zenoh message may have arrived)
    setpoints_sent: Annotated[int, Field(ge=0)] | None = None
    substep: Annotated[int, Field(ge=0, le=10_000)] = 0  # ≥ 1: the answer to that `SimTick` of the step


class SimFault(_Message):
    """Fault injection into emulated vehicle `agent_id` (SITL only; sender ``harness``): silence its
    heartbeat, or make it deny every command. Each message sets the whole fault state."""

    kind: Literal["sim_fault"] = "sim_fault"
    agent_id: AgentId
    heartbeat: bool = True  # False: the vehicle stops sending HEARTBEAT (telemetry continues)
    deny_commands: bool = False  # True: every COMMAND_LONG/INT is answered DENIED


Message = Annotated[
    Union[Estimate, Plan, Status, Event, Command, CommandReply, SimClock, SimTick, SimRadar, SimTruth,
          SimTruthEvents, StepDone, SimFault, RadarScan],
    Field(discriminator="kind"),
]
_ADAPTER: TypeAdapter[Any] = TypeAdapter(Message)
M = TypeVar("M", bound=_Message)


# ---------------------------------------------------------------- encode / decode


def encode(msg: _Message) -> bytes:
    """Compact JSON bytes of a message."""
    return msg.model_dump_json().encode("utf-8")


def decode(data: bytes | bytearray | memoryview, expected: type[M] | None = None, key: str | None = None) -> Any:
    """Parse and validate one message; with `expected`, also require that type. Raises SchemaError."""
    raw = bytes(data)
    if len(raw) > MAX_MESSAGE_BYTES:
        raise SchemaError(f"message of {len(raw)} bytes exceeds {MAX_MESSAGE_BYTES}", key)
    msg = _decode_valid(raw)
    if msg is None:
        msg = _decode_checked(raw, key)
    if expected is not None and not isinstance(msg, expected):
        raise SchemaError(f"expected {expected.__name__}, got {type(msg).__name__}", key)
    return msg


def _decode_valid(raw: bytes) -> Any:
    """The message, parsed and validated in one pass by pydantic's own JSON parser, when it is plainly valid;
    else None, and `_decode_checked` decides (and says why). Every message every companion receives comes
    through here (~30 a step), and parsing the JSON apart first costs a third more. It accepts exactly what
    `_decode_checked` accepts and returns the same message: both take the last of duplicate keys and refuse the
    same malformed JSON; the NaN/Infinity literals that `json.loads` would parse (and we refuse) go to the
    checked path, and so does a message without an explicit `version` (the field's default would fill it in)."""
    if b"NaN" in raw or b"Infinity" in raw:
        return None
    try:
        msg = _ADAPTER.validate_json(raw)
    except ValidationError:
        return None
    return msg if "version" in msg.model_fields_set else None


def _decode_checked(raw: bytes, key: str | None) -> Any:
    """The message, or SchemaError with the first reason it is refused: JSON, object, version, then fields."""
    try:
        obj = json.loads(raw, parse_constant=_refuse_constant)
    except (UnicodeDecodeError, json.JSONDecodeError, _NonFinite) as exc:
        raise SchemaError(f"not a JSON message: {exc}", key) from None
    if not isinstance(obj, dict):
        raise SchemaError("message is not a JSON object", key)
    version = obj.get("version")
    if type(version) is not int or version != SCHEMA_VERSION:
        raise SchemaError(f"schema version {version!r} is not {SCHEMA_VERSION}", key)
    try:
        return _ADAPTER.validate_python(obj)
    except ValidationError as exc:
        raise SchemaError(format_errors(exc), key) from None


def decode_from(key: str, data: bytes | bytearray | memoryview, expected: type[M] | None = None) -> Any:
    """decode() plus check_key(): what a subscriber calls on every sample."""
    msg = decode(data, expected, key)
    check_key(key, msg)
    return msg


class _NonFinite(ValueError):
    pass


def _refuse_constant(name: str) -> float:
    raise _NonFinite(f"non-finite number {name}")


def format_errors(exc: ValidationError) -> str:
    """'field.path: message' for each error, joined by '; ' (`companion.strict`, the one formatter)."""
    from companion.strict import format_validation_error

    return format_validation_error(exc)


# ---------------------------------------------------------------- keys

_MISSION_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
_KEY_RE = re.compile(
    r"^trackjam/(?P<mission>[A-Za-z0-9_-]{1,64})/(?:"
    r"agent/(?P<agent>[0-9]+)/(?P<topic>estimate|plan|status|event|radar_scan)"
    r"|sim/(?P<simtopic>radar|step_done|fault)/(?P<simid>[0-9]+)"
    r"|sim/(?P<simflat>clock|tick|truth/state|truth/events)"
    r"|cmd/(?P<cmd>[0-9]+|all)"
    r"|alive/(?P<alive>[0-9]+))$"
)
_KEY_KIND: dict[str, type[_Message]] = {
    "estimate": Estimate, "plan": Plan, "status": Status, "event": Event, "radar_scan": RadarScan,
    "radar": SimRadar, "step_done": StepDone, "fault": SimFault,
    "clock": SimClock, "tick": SimTick, "truth/state": SimTruth, "truth/events": SimTruthEvents,
}


class keys:
    """Key-expression builders; the mission name is checked (no '/', '*', '$', '?', '#')."""

    @staticmethod
    def _m(mission: str) -> str:
        if not _MISSION_RE.match(mission):
            raise ValueError(f"mission name {mission!r} must match {_MISSION_RE.pattern}")
        return f"{KEY_PREFIX}/{mission}"

    @staticmethod
    def _id(agent_id: int) -> int:
        if not (isinstance(agent_id, int) and 1 <= agent_id <= 255):
            raise ValueError(f"agent id {agent_id!r} must be an integer in 1..255")
        return agent_id

    @staticmethod
    def estimate(mission: str, agent_id: int) -> str:
        return f"{keys._m(mission)}/agent/{keys._id(agent_id)}/estimate"

    @staticmethod
    def plan(mission: str, agent_id: int) -> str:
        return f"{keys._m(mission)}/agent/{keys._id(agent_id)}/plan"

    @staticmethod
    def status(mission: str, agent_id: int) -> str:
        return f"{keys._m(mission)}/agent/{keys._id(agent_id)}/status"

    @staticmethod
    def event(mission: str, agent_id: int) -> str:
        return f"{keys._m(mission)}/agent/{keys._id(agent_id)}/event"

    @staticmethod
    def agent_all(mission: str, topic: str) -> str:
        """Wildcard over every agent's `topic` (estimate, plan, status, event)."""
        return f"{keys._m(mission)}/agent/*/{topic}"

    @staticmethod
    def alive(mission: str, agent_id: int) -> str:
        return f"{keys._m(mission)}/alive/{keys._id(agent_id)}"

    @staticmethod
    def alive_all(mission: str) -> str:
        return f"{keys._m(mission)}/alive/*"

    @staticmethod
    def recorder_alive(mission: str) -> str:
        """Liveliness token of a recorder that is subscribed (lock-step SITL holds step 0 for it)."""
        return f"{keys._m(mission)}/rec/alive"

    @staticmethod
    def cmd(mission: str, agent_id: int | Literal["all"]) -> str:
        target = "all" if agent_id == "all" else keys._id(agent_id)  # type: ignore[arg-type]
        return f"{keys._m(mission)}/cmd/{target}"

    @staticmethod
    def radar_scan(mission: str, agent_id: int) -> str:
        return f"{keys._m(mission)}/agent/{keys._id(agent_id)}/radar_scan"

    @staticmethod
    def sim_clock(mission: str) -> str:
        return f"{keys._m(mission)}/sim/clock"

    @staticmethod
    def sim_tick(mission: str) -> str:
        return f"{keys._m(mission)}/sim/tick"

    @staticmethod
    def sim_radar(mission: str, agent_id: int) -> str:
        return f"{keys._m(mission)}/sim/radar/{keys._id(agent_id)}"

    @staticmethod
    def sim_truth_state(mission: str) -> str:
        return f"{keys._m(mission)}/sim/truth/state"

    @staticmethod
    def sim_truth_events(mission: str) -> str:
        return f"{keys._m(mission)}/sim/truth/events"

    @staticmethod
    def sim_truth_all(mission: str) -> str:
        return f"{keys._m(mission)}/sim/truth/**"

    @staticmethod
    def step_done(mission: str, agent_id: int) -> str:
        return f"{keys._m(mission)}/sim/step_done/{keys._id(agent_id)}"

    @staticmethod
    def step_done_all(mission: str) -> str:
        return f"{keys._m(mission)}/sim/step_done/*"

    @staticmethod
    def sim_fault(mission: str, agent_id: int) -> str:
        return f"{keys._m(mission)}/sim/fault/{keys._id(agent_id)}"

    @staticmethod
    def sim_fault_all(mission: str) -> str:
        return f"{keys._m(mission)}/sim/fault/*"


def parse_key(key: str) -> tuple[str, str, int | str | None]:
    """(mission, topic, id) of a concrete key; topic is e.g. 'estimate', 'radar', 'clock', 'cmd', 'alive'."""
    m = _KEY_RE.match(key)
    if m is None:
        raise SchemaError(f"unknown key {key!r}", key)
    mission = m["mission"]
    if m["topic"]:
        return mission, m["topic"], int(m["agent"])
    if m["simtopic"]:
        return mission, m["simtopic"], int(m["simid"])
    if m["simflat"]:
        return mission, m["simflat"], None
    if m["cmd"]:
        return mission, "cmd", "all" if m["cmd"] == "all" else int(m["cmd"])
    return mission, "alive", int(m["alive"])


def check_key(key: str, msg: _Message) -> None:
    """Raise SchemaError unless `msg` is the payload type of `key` and its sender/agent id matches the key's id."""
    _mission, topic, ident = parse_key(key)
    expected = _KEY_KIND.get(topic)
    if expected is None:
        if topic == "cmd":
            if not isinstance(msg, (Command, CommandReply)):
                raise SchemaError(f"{type(msg).__name__} is not a command payload", key)
            if isinstance(msg, CommandReply) and ident != "all" and msg.sender != str(ident):
                raise SchemaError(f"reply sender {msg.sender!r} does not match key id {ident}", key)
            return
        raise SchemaError(f"key topic {topic!r} carries no payload", key)
    if not isinstance(msg, expected):
        raise SchemaError(f"{type(msg).__name__} on a {expected.__name__} key", key)
    if isinstance(msg, SimRadar):
        if msg.agent_id != ident:
            raise SchemaError(f"radar for agent {msg.agent_id} on the key of agent {ident}", key)
        if msg.sender != "bridge":
            raise SchemaError(f"radar from {msg.sender!r}, not the bridge", key)
    elif isinstance(msg, SimFault):
        if msg.agent_id != ident or msg.sender != "harness":
            raise SchemaError(f"fault for agent {msg.agent_id} from {msg.sender!r} on the key of agent {ident}", key)
    elif isinstance(msg, (SimClock, SimTick, SimTruth, SimTruthEvents)):
        if msg.sender != "bridge":
            raise SchemaError(f"{msg.kind} from {msg.sender!r}, not the bridge", key)
    elif msg.sender != str(ident):
        raise SchemaError(f"sender {msg.sender!r} does not match key id {ident}", key)
