"""Mission and agent configuration files (TOML), parsed once at the entry point, validated strictly.

The mission file carries what every drone of the team shares: the geodetic
origin of the ENU mission frame, the geofence and floor, obstacles, the
target's model and goal, the radar, the planner and the safety timeouts. Its
tables use the same names as a scenario file, so a scenario (which adds the
agents' start states, a seed and a duration for simulation) is also a valid
mission file: the simulation-only keys are listed in SCENARIO_ONLY_KEYS and
skipped. A misspelt key fails at load and the error names it.
"""
from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from companion.core.geometry import Cuboid
from companion.core.models import PointMassModel
from companion.core.planning.p3 import Weights
from companion.frames import GeodeticOrigin
from companion.instances import ObstacleIn, WeightsIn, format_validation_error
from companion.mavlink_url import MavlinkUrlError, parse_mavlink_url
from companion.pipeline import PlannerSettings, TargetModel
from companion.safety import FaultAction, SafetyLimits, SafetyTimeouts, keepouts_from_obstacles

Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNeg = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Vec3 = Annotated[list[Finite], Field(min_length=3, max_length=3)]
Vec6 = Annotated[list[Finite], Field(min_length=6, max_length=6)]
PosVec3 = Annotated[list[Positive], Field(min_length=3, max_length=3)]
PosVec6 = Annotated[list[Positive], Field(min_length=6, max_length=6)]

#: top-level scenario keys that only a simulation reads
SCENARIO_ONLY_KEYS = ("schema_version", "description", "seed", "duration_steps", "agents", "bridge", "sitl",
                      "target_behaviour")


class ConfigError(ValueError):
    """A configuration file that cannot be used; the message names the file and the key."""


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class OriginIn(Strict):
    """Geodetic origin of the ENU mission frame (WGS-84)."""

    lat_deg: Annotated[float, Field(gt=-90, lt=90)]
    lon_deg: Annotated[float, Field(ge=-180, le=180)]
    alt_m: Finite = 0.0


class AreaIn(Strict):
    """The surveillance area, which is also the geofence (ENU, m)."""

    min: Vec3 = [0.0, 0.0, 0.0]
    max: Vec3 = [300.0, 300.0, 100.0]

    @model_validator(mode="after")
    def _ordered(self) -> "AreaIn":
        if not all(h > l for l, h in zip(self.min, self.max)):
            raise ValueError("every max coordinate must exceed the min coordinate")
        return self


class VehicleIn(Strict):
    """Point-mass model of eq. PhiGamma with elementwise speed and input bounds."""

    mass_kg: Positive = 3.25
    eta: Annotated[float, Field(ge=0, lt=1)] = 0.2
    v_max_m_s: Positive
    u_max_n: Positive


class TargetIn(Strict):
    mu0: Vec6  # prior mean of the target state N(μ0, P0)
    P0_diag: PosVec6 = [2.0, 2.0, 2.0, 0.8, 0.8, 0.8]
    goal_m: Vec3 | None  # centroid G_o of the goal region; None: unknown (constant-velocity model)
    goal_size_m: PosVec3 = [20.0, 20.0, 20.0]
    vehicle: VehicleIn = VehicleIn(v_max_m_s=15.0, u_max_n=10.0)
    smoothing: NonNeg = 0.01  # λ of eq. mission_objective
    Q_diag: PosVec6 = [1.0, 1.0, 1.0, 0.5, 0.5, 0.5]
    #: simulation only: auto-land after K consecutive steps jammed; None = off
    failsafe_jammed_steps: Annotated[int, Field(ge=1)] | None = None


class RadarIn(Strict):
    range_m: Positive = 20.0
    Sigma_diag: Annotated[list[Positive], Field(min_length=3, max_length=3)] = [0.5, math.pi / 50, math.pi / 50]


class PlannerIn(Strict):
    horizon: Annotated[int, Field(ge=2, le=20)] = 5
    weights: WeightsIn = WeightsIn()
    agent_goal: Literal["target_prediction", "target_goal"] = "target_prediction"
    interference_polytope: Literal["inscribed", "circumscribed"] = "inscribed"
    backend: str = "scip"
    time_limit_s: Positive = 10.0
    mip_gap: Annotated[float, Field(ge=0, lt=1)] = 1e-4
    # per-solve work budget of the structured P3 ("bnb"), in node QPs; past it the incumbent is flown.
    # Deterministic (a time limit is not: lock-step replays need the same plans under any load) and the
    # same in the companion and the in-process experiment. 0: no budget (exact, to time_limit_s).
    qp_limit: Annotated[int, Field(ge=0, le=10_000_000)] = 60


class EstimationIn(Strict):
    particles: Annotated[int, Field(ge=10, le=200_000)] = 1500
    target_model: Literal["p1", "zero_input"] = "p1"


class SafetyIn(Strict):
    min_altitude_m: NonNeg = 5.0
    takeoff_altitude_m: Positive = 30.0
    fence_margin_m: NonNeg = 2.0
    obstacle_keepout_m: NonNeg = 2.0
    lookahead_s: Positive = 2.0
    estimate_max_age_s: Positive = 3.0
    plan_max_age_s: Positive = 2.5
    peer_link_timeout_s: Positive = 5.0
    heartbeat_timeout_s: Positive = 3.0
    hold_timeout_s: Positive = 15.0
    fault_action: Literal["hold", "return", "land"] = "return"


class MissionIn(Strict):
    mission: Annotated[str, Field(pattern=r"^[A-Za-z0-9_\-]+$", min_length=1, max_length=64)]
    dt_s: Positive = 1.0
    #: mission time at which the target prior N(μ0, P0) holds and tracking starts; before it the team holds
    start_s: NonNeg = 0.0
    origin: OriginIn = OriginIn(lat_deg=35.1456, lon_deg=33.4105, alt_m=150.0)
    area: AreaIn = AreaIn()
    agent_vehicle: VehicleIn = VehicleIn(v_max_m_s=20.0, u_max_n=25.0)
    target: TargetIn
    radar: RadarIn = RadarIn()
    planner: PlannerIn = PlannerIn()
    estimation: EstimationIn = EstimationIn()
    obstacles: list[ObstacleIn] = []
    safety: SafetyIn = SafetyIn()

    # -- typed views for the core ------------------------------------------------------
    def agent_model(self) -> PointMassModel:
        v = self.agent_vehicle
        return PointMassModel(self.dt_s, v.eta, v.mass_kg)

    def target_model(self) -> PointMassModel:
        v = self.target.vehicle
        return PointMassModel(self.dt_s, v.eta, v.mass_kg)

    def obstacle_cuboids(self) -> list[Cuboid]:
        return [Cuboid(tuple(o.min), tuple(o.max)) for o in self.obstacles]  # type: ignore[arg-type]

    def geodetic_origin(self) -> GeodeticOrigin:
        return GeodeticOrigin(self.origin.lat_deg, self.origin.lon_deg, self.origin.alt_m)

    def target_knowledge(self) -> TargetModel:
        t = self.target
        return TargetModel(self.target_model(), t.vehicle.v_max_m_s, t.vehicle.u_max_n, t.smoothing,
                           np.diag(t.Q_diag), None if t.goal_m is None else np.asarray(t.goal_m, float),
                           self.obstacle_cuboids())

    def planner_settings(self) -> PlannerSettings:
        p, w = self.planner, self.planner.weights
        return PlannerSettings(self.agent_model(), p.horizon, self.agent_vehicle.v_max_m_s, self.agent_vehicle.u_max_n,
                               self.radar.range_m, Weights(w.w1, w.w2, w.w3), p.agent_goal, p.interference_polytope,
                               p.backend, p.mip_gap, self.obstacle_cuboids(), p.qp_limit)

    def safety_limits(self) -> SafetyLimits:
        s = self.safety
        return SafetyLimits(
            v_max_m_s=self.agent_vehicle.v_max_m_s, geofence_min_enu_m=tuple(self.area.min),  # type: ignore[arg-type]
            geofence_max_enu_m=tuple(self.area.max), min_altitude_m=s.min_altitude_m,  # type: ignore[arg-type]
            keepouts=keepouts_from_obstacles([(o.min, o.max) for o in self.obstacles], s.obstacle_keepout_m),
            lookahead_s=s.lookahead_s, fence_margin_m=s.fence_margin_m,
        )

    def safety_timeouts(self) -> SafetyTimeouts:
        s = self.safety
        return SafetyTimeouts(s.estimate_max_age_s, s.plan_max_age_s, s.peer_link_timeout_s, s.heartbeat_timeout_s,
                              s.hold_timeout_s, FaultAction(s.fault_action))


class ZenohIn(Strict):
    mode: Literal["peer", "client"] = "peer"
    listen: list[Annotated[str, Field(max_length=200)]] = []
    connect: list[Annotated[str, Field(max_length=200)]] = []
    #: the team's certificates (`trackjam certs`): TLS-only, mTLS, ACL; this agent presents agent-<id>
    tls_dir: str | None = None


class AgentConfigIn(Strict):
    """`config/agents/agentN.toml`: what differs per drone."""

    agent_id: Annotated[int, Field(ge=1, le=255)]
    mission_file: str
    mavlink_url: str | None = None  # default: PX4 SITL convention udpin:127.0.0.1:(14540 + id − 1)
    flavour: Literal["px4", "ardupilot", "auto"] = "auto"
    system_id: Annotated[int, Field(ge=1, le=255)] | None = None  # the autopilot's; default = agent_id
    zenoh: ZenohIn = ZenohIn()
    radar_source: Literal["sim"] = "sim"
    clock: Literal["wall", "sim"] = "sim"
    lockstep: bool = True  # with clock "sim": the bridge waits for our step_done (False: real-time SITL, deadlines)
    signing_key_file: str | None = None
    log_dir: str = "runs/logs"
    setpoint_rate_hz: Annotated[float, Field(ge=20, le=200)] = 20.0
    status_rate_hz: Annotated[float, Field(ge=2, le=50)] = 2.0
    per_solve_budget_s: Positive = 0.5
    peer_wait_s: Positive = 2.0  # lock-step: longest wall wait for this step's peer messages
    fuse_window_s: Positive = 0.3  # real time: peers' estimates are awaited this long after the step starts
    autostart: bool = True  # engage without waiting for an operator command
    seed: Annotated[int, Field(ge=0)] = 0

    @field_validator("mavlink_url")
    @classmethod
    def _url(cls, v: str | None) -> str | None:
        if v is not None:
            try:
                parse_mavlink_url(v)
            except MavlinkUrlError as exc:
                raise ValueError(str(exc)) from None
        return v

    @property
    def autopilot_url(self) -> str:
        return self.mavlink_url or f"udpin:127.0.0.1:{14540 + self.agent_id - 1}"


def _load_toml(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    try:
        with p.open("rb") as f:
            return tomllib.load(f)
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None


def load_mission(path: str | Path) -> MissionIn:
    raw = _load_toml(path)
    data = {k: v for k, v in raw.items() if k not in SCENARIO_ONLY_KEYS}
    try:
        return MissionIn.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"{path}: {format_validation_error(exc)}") from None


def load_agent_config(path: str | Path) -> tuple[AgentConfigIn, MissionIn]:
    raw = _load_toml(path)
    try:
        cfg = AgentConfigIn.model_validate(raw)
    except ValidationError as exc:
        raise ConfigError(f"{path}: {format_validation_error(exc)}") from None
    if cfg.signing_key_file:
        from companion.signing import SigningKeyError, load_signing_key

        try:
            load_signing_key(cfg.signing_key_file)
        except SigningKeyError as exc:
            raise ConfigError(f"{path}: signing_key_file: {exc}") from None
    mission_path = Path(cfg.mission_file)
    if not mission_path.is_absolute():
        mission_path = Path(path).parent / mission_path
    return cfg, load_mission(mission_path)
