"""The bridge's scenario file (TOML): validated once at the entry point; a bad value names its key.

A scenario is a mission file (``companion.mission.MissionIn``: origin, area = geofence,
target, radar, obstacles, Δt — the same file every companion reads) plus the
simulation-only keys that the companions skip (``companion.mission.SCENARIO_ONLY_KEYS``):

* ``seed``, ``duration_steps``, ``description``, ``schema_version``
* ``[[agents]]``: ``id``, ``start_enu``, ``flavour`` (``px4``/``ardupilot``), optional ``airborne``, ``sysid``,
  ``mavlink`` (``udp``/``pty``)
* ``[bridge]``: ``geofence_action``, ``radar_rate_hz``, ``target_planner``, ``target_solver`` and the
  tables ``[bridge.mavlink]``, ``[bridge.zenoh]``, ``[bridge.lockstep]``, ``[bridge.vehicle]``
* ``[sitl]``: the harness's own table (not read here)

:func:`load_scenario` maps both onto the flat, typed :class:`Scenario` the bridge runs on.
"""
from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNeg = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Vec3 = tuple[Finite, Finite, Finite]
Vec6 = tuple[Finite, Finite, Finite, Finite, Finite, Finite]
Port = Annotated[int, Field(ge=0, le=65535)]


class ScenarioError(ValueError):
    """A scenario that does not load or validate; the message names the key."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class OriginIn(_Strict):
    lat_deg: Annotated[float, Field(gt=-90, lt=90)]
    lon_deg: Annotated[float, Field(ge=-180, le=180)]
    alt_m: Finite


class RadarIn(_Strict):
    range_m: Positive = 20.0
    sigma_diag: tuple[Positive, Positive, Positive] = (0.5, 0.06283185307179587, 0.06283185307179587)  # Σ
    rate_hz: Positive | None = None  # default: once per step


class TargetIn(_Strict):
    initial_state: Vec6  # μ0, ENU
    goal: Vec3
    process_noise_diag: tuple[NonNeg, NonNeg, NonNeg, NonNeg, NonNeg, NonNeg] = (1, 1, 1, 0.5, 0.5, 0.5)  # Q
    v_max_m_s: Positive = 15.0
    u_max_n: Positive = 10.0
    smoothing: NonNeg = 0.01  # λ
    horizon: Annotated[int, Field(ge=1, le=30)] = 5
    mass_kg: Positive = 3.25
    eta: Annotated[float, Field(ge=0, lt=1)] = 0.2
    failsafe_jammed_s: NonNeg = 0.0  # K: land after K consecutive jammed seconds (0 = never)
    release_s: NonNeg = 0.0  # the target holds its initial state until this sim time (SITL warm-up: engage first)
    solver: str = "scip"  # or "bnb": P1 as a QP in the controls + exact obstacle branching (same optimum)
    planner: Literal["p1", "none"] = "p1"  # "none": no control input (u = 0), for benchmarks of the bridge itself
    mip_gap: Annotated[float, Field(gt=0, lt=1)] = 1e-9


class AgentIn(_Strict):
    id: Annotated[int, Field(ge=1, le=255)]
    start_enu: Vec3
    flavour: Literal["px4", "ardupilot"]
    airborne: bool = False  # start hovering at start_enu (armed, Hold) instead of on the ground below it
    sysid: Annotated[int, Field(ge=1, le=255)] | None = None  # default: the agent id
    mavlink_host: str | None = None  # where its companion listens (default: mavlink.host); the many-hosts layout
    #: "pty": the API link on a pseudo-terminal (a serial port for the companion) instead of UDP; no GCS link
    mavlink: Literal["udp", "pty"] = "udp"


class ObstacleIn(_Strict):
    min: Vec3
    max: Vec3

    @model_validator(mode="after")
    def _ordered(self) -> "ObstacleIn":
        if not all(h > lo for lo, h in zip(self.min, self.max)):
            raise ValueError("every max coordinate must exceed the min coordinate")
        return self


class GeofenceIn(_Strict):
    min_enu: Vec3
    max_enu: Vec3
    action: Literal["none", "hold", "rtl", "land"] = "hold"


class VehicleIn(_Strict):
    tau_s: Positive = 0.3
    a_max_m_s2: Positive = 8.0
    v_max_h_m_s: Positive = 20.0
    offboard_loss_s: Positive = 1.0
    guided_timeout_s: Positive = 3.0
    link_loss_s: NonNeg = 0.0
    link_loss_action: Literal["hold", "rtl", "land"] = "hold"
    battery_endurance_s: Positive = 1500.0


class MavlinkIn(_Strict):
    host: str = "127.0.0.1"
    api_port_base: Port = 14540  # instance k sends its API link to api_port_base + k
    gcs_port: Port = 14550  # 0: no GCS link
    local_api_port_base: Port = 0  # 0: ephemeral local ports
    signing_key_hex: Annotated[str, Field(pattern=r"^([0-9a-fA-F]{64})?$")] = ""
    signing_key_file: str = ""  # a key file (32 raw bytes or 64 hex digits); overrides signing_key_hex
    pty_link_dir: str = ""  # agents on a pty: symlink <dir>/agent<id> -> the slave (e.g. /dev/pts/3); "" = none


class ZenohIn(_Strict):
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    connect: tuple[str, ...] = ()
    tls_dir: str | None = None  # the team's certificates: TLS-only, mTLS, ACL; the bridge presents "bridge"


class LockstepIn(_Strict):
    deadline_s: Positive = 5.0  # wall-time per step before advancing without the missing companions
    substep_s: Positive = 0.1  # physics + telemetry period inside a step (sim time)
    wait_for_companions: Annotated[int, Field(ge=0)] = 0  # hold step 0 until this many are alive
    wait_for_recorder: bool = False  # and until a recorder is subscribed (so a run's recording starts at step 0)
    start_timeout_s: Positive = 60.0
    # at most this many times faster than real time (0: as fast as the team steps). A holding team steps in
    # milliseconds: watched live (console, tests keyed to wall time) the mission would be over, battery and all
    max_speedup: NonNeg = 0.0


class Scenario(_Strict):
    """The flat, typed view of a scenario that the bridge runs on (built by :func:`parse_scenario`)."""

    mission: Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,64}$")]
    dt_s: Positive = 1.0
    seed: Annotated[int, Field(ge=0)] = 0
    duration_s: Positive | None = None  # stop after this much sim time (None: run until stopped)
    origin: OriginIn
    radar: RadarIn = RadarIn()
    target: TargetIn
    agents: Annotated[tuple[AgentIn, ...], Field(min_length=1)]
    obstacles: tuple[ObstacleIn, ...] = ()
    geofence: GeofenceIn | None = None
    vehicle: VehicleIn = VehicleIn()
    mavlink: MavlinkIn = MavlinkIn()
    zenoh: ZenohIn = ZenohIn()
    lockstep: LockstepIn = LockstepIn()

    @model_validator(mode="after")
    def _ids(self) -> "Scenario":
        ids = [a.id for a in self.agents]
        if len(set(ids)) != len(ids):
            raise ValueError(f"agent ids must be unique, got {ids}")
        sysids = [a.sysid or a.id for a in self.agents]
        if len(set(sysids)) != len(sysids):
            raise ValueError(f"agent sysids must be unique, got {sysids}")
        return self


class BridgeIn(_Strict):
    """The ``[bridge]`` table of a scenario file."""

    geofence_action: Literal["none", "hold", "rtl", "land"] = "hold"
    radar_rate_hz: Positive | None = None
    target_planner: Literal["p1", "none"] = "p1"
    target_solver: str = "bnb"  # exact structured P1 (companion.core.planning.p1_structured); "scip": the same P1 as an MIQP
    target_mip_gap: Annotated[float, Field(gt=0, lt=1)] = 1e-9  # relative gap of the target's P1 solve
    vehicle: VehicleIn = VehicleIn()
    mavlink: MavlinkIn = MavlinkIn()
    zenoh: ZenohIn = ZenohIn()
    lockstep: LockstepIn = LockstepIn()


class SimKeysIn(_Strict):
    """The simulation-only keys of a scenario file."""

    schema_version: Annotated[int, Field(ge=1)] | None = None
    description: str = ""
    seed: Annotated[int, Field(ge=0)] = 0
    duration_steps: Annotated[int, Field(ge=1)] | None = None
    agents: Annotated[tuple[AgentIn, ...], Field(min_length=1)]
    bridge: BridgeIn = BridgeIn()
    sitl: dict[str, object] = {}
    target_behaviour: dict[str, object] = {}  # sim_bridge.target_behaviour.TargetBehaviourIn, read by the runner


def load_scenario(path: str | Path) -> Scenario:
    try:
        data = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ScenarioError(f"{path}: {exc}") from None
    return parse_scenario(data, str(path))


def parse_scenario(data: dict[str, object], source: str = "scenario") -> Scenario:
    """Validate a scenario (mission keys + simulation keys) and map it to the bridge's :class:`Scenario`."""
    from companion.mission import SCENARIO_ONLY_KEYS, MissionIn

    mission_part = {k: v for k, v in data.items() if k not in SCENARIO_ONLY_KEYS}
    sim_part = {k: v for k, v in data.items() if k in SCENARIO_ONLY_KEYS}
    try:
        m = MissionIn.model_validate(mission_part)
        sim = SimKeysIn.model_validate(sim_part)
    except ValidationError as exc:
        raise ScenarioError(f"{source}: {_errors(exc)}") from None
    if m.target.goal_m is None:
        raise ScenarioError(f"{source}: target.goal_m: the simulated target needs a goal to fly P1 to")
    b, t = sim.bridge, m.target
    flat = {
        "mission": m.mission, "dt_s": m.dt_s, "seed": sim.seed,
        "duration_s": None if sim.duration_steps is None else sim.duration_steps * m.dt_s,
        "origin": m.origin.model_dump(),
        "radar": {"range_m": m.radar.range_m, "sigma_diag": tuple(m.radar.Sigma_diag), "rate_hz": b.radar_rate_hz},
        "target": {"initial_state": tuple(t.mu0), "goal": tuple(t.goal_m), "process_noise_diag": tuple(t.Q_diag),
                   "v_max_m_s": t.vehicle.v_max_m_s, "u_max_n": t.vehicle.u_max_n, "smoothing": t.smoothing,
                   "horizon": m.planner.horizon, "mass_kg": t.vehicle.mass_kg, "eta": t.vehicle.eta,
                   "failsafe_jammed_s": 0.0 if t.failsafe_jammed_steps is None else t.failsafe_jammed_steps * m.dt_s,
                   "solver": b.target_solver, "planner": b.target_planner, "mip_gap": b.target_mip_gap,
                   "release_s": m.start_s},  # before the mission starts the target holds (SITL warm-up)
        "agents": [a.model_dump() for a in sim.agents],
        "obstacles": [o.model_dump() for o in m.obstacles],
        "geofence": {"min_enu": tuple(m.area.min), "max_enu": tuple(m.area.max), "action": b.geofence_action},
        "vehicle": b.vehicle.model_copy(update={"v_max_h_m_s": m.agent_vehicle.v_max_m_s}).model_dump(),
        "mavlink": b.mavlink.model_dump(), "zenoh": b.zenoh.model_dump(), "lockstep": b.lockstep.model_dump(),
    }
    try:
        sc = Scenario.model_validate(flat)
    except ValidationError as exc:  # cross-field checks (unique ids) on the mapped scenario
        raise ScenarioError(f"{source}: {_errors(exc)}") from None
    if sc.mavlink.signing_key_file:
        from companion.signing import SigningKeyError, load_signing_key

        try:
            load_signing_key(sc.mavlink.signing_key_file)
        except SigningKeyError as exc:
            raise ScenarioError(f"{source}: bridge.mavlink.signing_key_file: {exc}") from None
    return sc


def _errors(exc: ValidationError) -> str:
    lines = []
    for e in exc.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "(scenario)"
        lines.append(f"{loc}: {e['msg']}")
    return "; ".join(lines)
