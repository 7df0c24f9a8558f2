"""The scenario file (TOML): one model, read by `trackjam experiment`, `trackjam sitl` and `trackjam bridge`.

A scenario is the companions' mission file (:class:`companion.mission.MissionIn`: origin, area
= geofence, target, radar, planner, estimation, obstacles, airframe, safety, Δt) plus the
simulation keys (``companion.mission.SCENARIO_ONLY_KEYS``), which the companions skip:

* ``seed``, ``duration_steps``, ``description``, ``schema_version``
* ``[[agents]]``: ``id``, ``position_m`` and ``velocity_m_s`` (the start state, ENU), ``flavour``
  (``px4``/``ardupilot``), ``airborne``, ``sysid``, ``mavlink`` (``udp``/``pty``), ``mavlink_host``
* ``[bridge]``: the emulated autopilots, the simulated target's solver, radar rate, and the tables
  ``[bridge.mavlink]``, ``[bridge.zenoh]``, ``[bridge.lockstep]``, ``[bridge.vehicle]``
* ``[sitl]``: how `trackjam sitl` lays out its processes (ports, warm-up, security)

`trackjam sitl` hands the bridge a scenario written by dumping this model (`sim_bridge.sitl.plan`),
so every process reads its files with the same model. Defaults: `companion.defaults`.
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal

import numpy as np
from pydantic import Field, model_validator

from companion import defaults as D
from companion.mission import Backend, MissionIn
from companion.strict import ConfigError, NonNeg, Finite, Port, PosVec3, Positive, Strict, Vec3, load_toml, validate
from sim_bridge.target_behaviour import TargetBehaviourIn

if TYPE_CHECKING:
    from sim_bridge.world import TargetSpec

#: a scenario that does not load or validate (the message names the key); the same class as ConfigError
ScenarioError = ConfigError
SCHEMA_VERSION = 1


class AgentIn(Strict):
    id: Annotated[int, Field(ge=1, le=255)]  # 1..N, also the MAVLink system id unless sysid
    position_m: Vec3  # start position (ENU)
    velocity_m_s: Vec3 = [0.0, 0.0, 0.0]  # start velocity (ENU); the emulated vehicles start at rest
    flavour: Literal["px4", "ardupilot"] = "px4"  # the emulated autopilot: PX4 (OFFBOARD) or ArduPilot (GUIDED)
    #: start hovering at position_m (armed, holding: the paper's t = 0); false: on the ground below it
    airborne: bool = True
    sysid: Annotated[int, Field(ge=1, le=255)] | None = None  # the autopilot's MAVLink system id; default: id
    #: "pty": the API link on a pseudo-terminal (a serial port for the companion) instead of UDP; no GCS link
    mavlink: Literal["udp", "pty"] = "udp"
    mavlink_host: str | None = None  # where its companion listens (default: bridge.mavlink.host)


class EmulatedVehicleIn(Strict):
    """The emulated autopilots' velocity loop and failsafes; speed and acceleration limits: `[airframe]`."""

    tau_s: Positive = 0.3  # first-order lag of the velocity loop
    offboard_loss_s: Positive = 1.0  # PX4 COM_OF_LOSS_T
    guided_timeout_s: Positive = 3.0  # ArduCopter GUID_TIMEOUT
    link_loss_s: NonNeg = 0.0  # client-heartbeat loss failsafe (0: off)
    link_loss_action: Literal["hold", "rtl", "land"] = "hold"
    battery_endurance_s: Positive = 1500.0  # full to empty at hover


class MavlinkIn(Strict):
    """The emulated autopilots' MAVLink links (PX4 SITL port convention); signed when given a key."""

    host: str = "127.0.0.1"  # the address the vehicles send from and to
    api_port_base: Port = D.MAVLINK_API_PORT_BASE  # instance k sends its API link to api_port_base + k
    gcs_port: Port = D.MAVLINK_GCS_PORT  # 0: no GCS link
    local_api_port_base: Port = 0  # 0: ephemeral local ports
    signing_key_hex: Annotated[str, Field(pattern=r"^([0-9a-fA-F]{64})?$")] = ""  # a key inline (tests); "" = none
    signing_key_file: str = ""  # a key file (32 raw bytes or 64 hex digits); overrides signing_key_hex
    pty_link_dir: str = ""  # agents on a pty: symlink <dir>/agent<id> -> the slave (e.g. /dev/pts/3); "" = none


class BridgeZenohIn(Strict):
    """The bridge's Zenoh session (radar, clock, truth)."""

    listen: list[str] = [f"tcp/127.0.0.1:{D.ZENOH_PORT_BASE}"]  # endpoints, e.g. "tls/127.0.0.1:7447"
    connect: list[str] = []
    tls_dir: str | None = None  # the team's certificates: TLS-only, mTLS, ACL; the bridge presents "bridge"


class LockstepIn(Strict):
    """Lock-step simulated time: the bridge advances when every live companion has finished its step."""

    deadline_s: Annotated[float, Field(gt=0, le=600)] = 5.0  # wall time per step before advancing without the missing
    substep_s: Annotated[float, Field(gt=0, le=1)] = 0.1  # physics + telemetry period inside a step (sim time)
    #: at every substep inside a step, send its telemetry and wait for each companion's setpoint for it
    #: (`SimTick`, schema.py): the setpoint stream within the step, as on wall time; false: fly the whole step
    #: on the setpoint the companion sent before its step_done
    exchange_setpoints: bool = True
    substep_deadline_s: Annotated[float, Field(gt=0, le=60)] = 1.0  # wall time per substep before flying on
    wait_for_companions: Annotated[int, Field(ge=0)] = 0  # hold step 0 until this many are alive
    wait_for_recorder: bool = False  # and until a recorder is subscribed (so a run's recording starts at step 0)
    start_timeout_s: Positive = 60.0  # longest wait for the companions (and recorder) before step 0
    # at most this many times faster than real time (0: as fast as the team steps). A holding team steps in
    # milliseconds: watched live (console, tests keyed to wall time) the mission would be over, battery and all
    max_speedup: NonNeg = 0.0


class BridgeIn(Strict):
    """`[bridge]`: what `trackjam bridge` runs besides the mission (the emulated autopilots, the target)."""

    geofence_action: Literal["none", "hold", "rtl", "land"] = "hold"  # the autopilots' own fence = the area
    radar_rate_hz: Positive | None = None  # default: once per step
    target_planner: Literal["p1", "none"] = "p1"  # "none": no control input (u = 0), for benchmarks of the bridge
    target_solver: Backend = D.BACKEND  # the simulated target's P1 ("bnb": exact structured P1)
    target_mip_gap: Annotated[float, Field(gt=0, lt=1)] = D.TARGET_MIP_GAP  # relative gap of the target's P1
    vehicle: EmulatedVehicleIn = EmulatedVehicleIn()
    mavlink: MavlinkIn = MavlinkIn()
    zenoh: BridgeZenohIn = BridgeZenohIn()
    lockstep: LockstepIn = LockstepIn()


SitlPort = Annotated[int, Field(ge=1024, le=65000)]


Vec2 = Annotated[list[Finite], Field(min_length=2, max_length=2)]


class FieldRadarSimIn(Strict):
    """`[sitl.field_radar]`: the radar each drone carries, as the bridge emulates it on the field path."""

    lever_arm_frd_m: Vec3 = [0.10, 0.0, 0.05]  # on the airframe (body FRD, m)
    mounting_rpy_rad: Vec3 = [0.0, -0.1, 0.0]  # sensor → body (rad, ZYX): boresight forward, tilted 0.1 rad down
    azimuth_limits_rad: Vec2 = [-3.14159, 3.14159]  # the volume a scan covers, in the sensor frame
    elevation_limits_rad: Vec2 = [-1.5707, 1.5707]
    #: 1-σ noise of range (m), azimuth and elevation (rad): the paper's Σ (diag 0.5, π/50, π/50) as standard deviations
    sigma: PosVec3 = [0.7071, 0.2507, 0.2507]


class SitlIn(Strict):
    """`[sitl]`: how `trackjam sitl` lays out its processes. Signed MAVLink over mTLS + ACL unless `insecure`."""

    warmup_s: Annotated[float, Field(ge=0, le=120)] = 6.0  # the target holds while the team engages
    mavlink_port_base: SitlPort = D.MAVLINK_API_PORT_BASE  # vehicle k's API link: base + k
    gcs_port: Annotated[int, Field(ge=0, le=65000)] = D.MAVLINK_GCS_PORT  # every vehicle's GCS link; 0: none
    zenoh_port_base: SitlPort = D.ZENOH_PORT_BASE  # bridge listens here, companion i on base + i, recorder on base + 200
    lockstep_deadline_s: Annotated[float, Field(gt=0, le=60)] = 10.0  # bridge.lockstep.deadline_s
    max_speedup: Annotated[float, Field(ge=0, le=1e6)] = 0.0  # lock-step at most this × real time (0: unpaced)
    per_solve_budget_s: Annotated[float, Field(gt=0, le=10)] = 0.5  # each companion's per_solve_budget_s
    tracker: bool = D.TRACKER_ENABLED  # each companion's tracker.enabled (false: hold the plan's next velocity)
    tracker_solve_in_thread: bool = D.TRACKER_SOLVE_IN_THREAD  # each companion's tracker.solve_in_thread
    #: each companion's record_p3: logs/p3_agent<id>.jsonl, every P3 solve as a `trackjam plan` instance (research)
    record_p3: bool = False
    #: plain TCP and unsigned MAVLink (debugging only; `trackjam sitl --insecure`)
    insecure: bool = False
    #: a MAVLink 2 signing key file (relative to the scenario file); empty: a fresh key per run
    signing_key_file: str = ""
    #: the team's certificates (`trackjam certs`, relative to the scenario file); empty: a fresh team CA per run
    tls_dir: str = ""
    # the many-hosts layout: each companion in its own network namespace on a veth bridge (needs root)
    netns: bool = False
    netns_subnet: Annotated[str, Field(pattern=r"^(10|172\.(1[6-9]|2[0-9]|3[01])|192\.168)(\.\d{1,3}){1,2}$")] = "10.77.0"
    console_port: SitlPort = 8080  # `trackjam sitl --console`: the console's HTTP port on 127.0.0.1
    #: free space the run directory needs at start (recording, logs, tlogs); less is an error before any part starts
    min_free_mb: Annotated[float, Field(ge=0, le=1e6)] = 50.0
    #: "sim": the bridge hands each companion the paper's world-frame measurement (sim/radar/<id>); "sapient": each
    #: drone's radar emulated in its own frame (mounting, attitude), sent as SAPIENT over TCP: the field path
    radar_path: Literal["sim", "sapient"] = "sim"
    radar_port_base: SitlPort = D.RADAR_PORT_BASE  # sapient: companion i listens on base + i
    field_radar: FieldRadarSimIn = FieldRadarSimIn()


class ScenarioIn(MissionIn):
    """One scenario: the mission every drone flies plus what only a simulation needs."""

    schema_version: Literal[1] = SCHEMA_VERSION
    description: str = ""
    seed: Annotated[int, Field(ge=0)]  # every random stream of the run (target noise, radar, filters) from it
    duration_steps: Annotated[int, Field(ge=1, le=100_000)] | None = None  # None: the bridge runs until stopped
    agents: Annotated[list[AgentIn], Field(min_length=1, max_length=255)]  # the team, ids 1..N
    bridge: BridgeIn = BridgeIn()
    sitl: SitlIn = SitlIn()
    target_behaviour: TargetBehaviourIn = TargetBehaviourIn()  # what the simulated target does besides P1

    @model_validator(mode="after")
    def _simulation(self) -> "ScenarioIn":
        errors = []
        ids = [a.id for a in self.agents]
        if sorted(ids) != list(range(1, len(ids) + 1)):
            errors.append(f"agents: ids must be 1..N without gaps or repeats, got {ids}")
        sysids = [a.sysid or a.id for a in self.agents]
        if len(set(sysids)) != len(sysids):
            errors.append(f"agents: sysids must be unique, got {sysids}")
        if self.target.goal_m is None and self.target_behaviour.goal_m is None:
            errors.append("target.goal_m: the simulated target needs a goal to fly P1 to "
                          "(or target_behaviour.goal_m when the agents are not told it)")
        if errors:
            raise ValueError("; ".join(errors))
        return self

    # --- typed views -----------------------------------------------------------------------------
    def mission_in(self) -> MissionIn:
        """The mission part alone: what every companion reads from this file."""
        return MissionIn.model_validate(self.model_dump(include=set(MissionIn.model_fields)))

    def agent_states(self) -> np.ndarray:
        """(N, 6) start states in id order."""
        ordered = sorted(self.agents, key=lambda a: a.id)
        return np.array([a.position_m + a.velocity_m_s for a in ordered], dtype=float)

    @property
    def duration_s(self) -> float | None:
        return None if self.duration_steps is None else self.duration_steps * self.dt_s

    def target_spec(self) -> "TargetSpec":
        """The simulated target (eq. target_dynamics): P1 toward its goal with the mission's target model."""
        from sim_bridge.world import TargetSpec

        t, b = self.target, self.bridge
        from sim_bridge.target_behaviour import true_goal

        return TargetSpec(np.asarray(t.mu0, float), true_goal(self.target_behaviour, t.goal_m), np.diag(t.Q_diag),
                          t.vehicle.v_max_m_s, t.vehicle.u_max_n, t.smoothing, self.planner.horizon,
                          self.target_model(), self.obstacle_cuboids(),
                          0.0 if t.failsafe_jammed_steps is None else t.failsafe_jammed_steps * self.dt_s,
                          b.target_solver, b.target_planner, b.target_mip_gap,
                          np.asarray(self.area.min, float), np.asarray(self.area.max, float))


def parse_scenario(data: object, source: str | Path = "scenario") -> ScenarioIn:
    """Validate a parsed scenario (a TOML/JSON mapping); ConfigError names the bad key."""
    sc = validate(ScenarioIn, data, source)
    key = sc.bridge.mavlink.signing_key_file
    if key:
        from companion.signing import SigningKeyError, load_signing_key

        try:
            load_signing_key(key)
        except SigningKeyError as exc:
            raise ConfigError(f"{source}: bridge.mavlink.signing_key_file: {exc}") from None
    return sc


def load_scenario(path: str | Path) -> ScenarioIn:
    """Read and validate a scenario file; nothing runs half-configured."""
    return parse_scenario(load_toml(path), path)
