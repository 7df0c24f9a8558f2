"""Mission and agent configuration files (TOML), parsed once at the entry point, validated strictly.

The mission file carries what every drone of the team shares: the geodetic
origin of the ENU mission frame, the geofence and floor, obstacles, the
target's model and goal, the radar, the planner, the airframe's limits and the
safety timeouts. A scenario (`sim_bridge.scenario.ScenarioIn`) is this model
plus the simulation keys (seed, duration, agents' start states, `[bridge]`,
`[sitl]`), so a scenario file is also a mission file: the companion skips the
simulation-only keys listed in SCENARIO_ONLY_KEYS. Defaults come from
`companion.defaults`. A misspelt key or value fails at load, the one-line error
names it (`companion.strict`).

Limits are checked against each other and against the airframe: the planner's
speed and acceleration bounds within the airframe's, the floor below the
ceiling, the fence margin smaller than the area, every timeout bounded.
"""
from __future__ import annotations

import logging
import stat
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal

import numpy as np
from pydantic import Field, field_validator, model_validator

from companion import defaults as D
from companion.core.geometry import Cuboid
from companion.core.models import Discretisation, PointMassModel
from companion.core.planning.envelope import Envelope, acceleration_map
from companion.core.planning.p3 import Weights
from companion.frames import GeodeticOrigin
from companion.instances import ObstacleIn, WeightsIn
from companion.mavlink_url import MavlinkUrlError, parse_mavlink_url
from companion.pipeline import PlannerSettings, TargetModel
from companion.safety import FaultAction, SafetyLimits, SafetyTimeouts, keepouts_from_obstacles
from companion.strict import (
    ConfigError, Finite, MissionName, NonNeg, PosVec3, PosVec6, Positive, Strict, Vec3, Vec6, load_toml, validate,
)

if TYPE_CHECKING:
    from companion.sensing.transform import Mounting

__all__ = ["ConfigError", "Strict", "MissionIn", "AgentConfigIn", "load_mission", "load_agent_config"]

#: top-level scenario keys that only a simulation reads (`sim_bridge.scenario.ScenarioIn`)
SCENARIO_ONLY_KEYS = ("schema_version", "description", "seed", "duration_steps", "agents", "bridge", "sitl",
                      "target_behaviour")

Backend = Literal["bnb", "scip", "gurobi"]
log = logging.getLogger(__name__)
Seconds = Annotated[float, Field(gt=0, le=600, allow_inf_nan=False)]


class OriginIn(Strict):
    """Geodetic origin of the ENU mission frame (WGS-84)."""

    lat_deg: Annotated[float, Field(gt=-90, lt=90)]
    lon_deg: Annotated[float, Field(ge=-180, le=180)]
    alt_m: Finite = 0.0


class AreaIn(Strict):
    """The surveillance area, which is also the geofence (ENU, m)."""

    min: Vec3 = list(D.AREA_MIN_M)
    max: Vec3 = list(D.AREA_MAX_M)

    @model_validator(mode="after")
    def _ordered(self) -> "AreaIn":
        if not all(h > l for l, h in zip(self.min, self.max)):
            raise ValueError("every max coordinate must exceed the min coordinate")
        return self


class PointMassIn(Strict):
    """Point-mass model of eq. PhiGamma with elementwise speed and input bounds."""

    mass_kg: Positive = D.MASS_KG
    eta: Annotated[float, Field(ge=0, lt=1)] = D.ETA
    v_max_m_s: Positive
    u_max_n: Positive


class AirframeIn(Strict):
    """What the airframe can do (its autopilot's limits; the emulated vehicles of SITL are built from them).

    The planner's per-axis boxes (`agent_vehicle`, the paper's eqs. P3_10–P3_11) must stay within them
    per axis; with `envelope_in_plans` every agent plan also meets them as norms (docs/planner.md,
    "The airframe's envelope"): ‖v_xy‖ ≤ v_max_m_s, climb and sink rates, ‖a‖ ≤ a_max_m_s2."""

    v_max_m_s: Annotated[float, Field(gt=0, le=100, allow_inf_nan=False)] = D.AIRFRAME_V_MAX_M_S  # horizontal, norm
    a_max_m_s2: Annotated[float, Field(gt=0, le=100, allow_inf_nan=False)] = D.AIRFRAME_A_MAX_M_S2  # 3-D norm
    v_max_up_m_s: Annotated[float, Field(gt=0, le=100, allow_inf_nan=False)] = D.AIRFRAME_V_MAX_UP_M_S  # climb rate
    v_max_down_m_s: Annotated[float, Field(gt=0, le=100, allow_inf_nan=False)] = D.AIRFRAME_V_MAX_DOWN_M_S  # sink rate
    #: the envelope as rows of every agent plan (P3, P2); false: the paper's per-axis boxes only
    envelope_in_plans: bool = D.AIRFRAME_ENVELOPE_IN_PLANS
    #: side count of the polygons inscribed in the speed disc and the acceleration ball
    envelope_sides: Literal[8, 16] = D.AIRFRAME_ENVELOPE_SIDES
    #: the acceleration prism's vertical half-height over a_max_m_s2 (its corners on the a_max sphere)
    envelope_a_z_share: Annotated[float, Field(gt=0, lt=1, allow_inf_nan=False)] = D.AIRFRAME_ENVELOPE_A_Z_SHARE

    def envelope(self) -> Envelope | None:
        """The planner's view (`companion.core.planning.envelope`), None when `envelope_in_plans` is false."""
        if not self.envelope_in_plans:
            return None
        return Envelope(self.v_max_m_s, self.v_max_up_m_s, self.v_max_down_m_s, self.a_max_m_s2,
                        self.envelope_sides, self.envelope_a_z_share)


class TargetIn(Strict):
    """The target: the agents' prior, its model, and its goal region G."""

    mu0: Vec6  # prior mean of the target state N(μ0, P0)
    P0_diag: PosVec6 = list(D.P0_DIAG)  # prior covariance P0 (diagonal)
    #: centroid G_o of the goal region as the agents are told it; absent: unknown (see goal_candidates_m)
    goal_m: Vec3 | None = None
    #: candidate goal regions when goal_m is absent: one P1 hypothesis each (`[estimation] motion_models`
    #: with "p1"); none: a near-constant-velocity model (docs/tracking.md)
    goal_candidates_m: Annotated[list[Vec3], Field(max_length=16)] = []
    goal_size_m: PosVec3 = list(D.GOAL_SIZE_M)  # extent of the goal region (report and map)
    vehicle: PointMassIn = PointMassIn(v_max_m_s=D.TARGET_V_MAX_M_S, u_max_n=D.TARGET_U_MAX_N)  # its P1 model
    smoothing: NonNeg = D.SMOOTHING  # λ of eq. mission_objective
    Q_diag: PosVec6 = list(D.Q_DIAG)  # process noise Q (diagonal)
    #: simulation only: auto-land after K consecutive steps jammed; None = off
    failsafe_jammed_steps: Annotated[int, Field(ge=1)] | None = None

    @model_validator(mode="after")
    def _goal(self) -> "TargetIn":
        if self.goal_m is not None and self.goal_candidates_m:
            raise ValueError("goal_candidates_m: only when goal_m is absent (the goal is unknown)")
        return self


class RadarIn(Strict):
    """The radar of every agent (eq. measurement_model, sensing_model)."""

    range_m: Positive = D.RADAR_RANGE_M  # R: detection range, also the jamming radius
    Sigma_diag: PosVec3 = list(D.SIGMA_DIAG)  # Σ: noise of range (m), azimuth and inclination (rad)


class PlannerIn(Strict):
    """P3, the agents' planning problem (Sec. Distributed Control)."""

    horizon: Annotated[int, Field(ge=2, le=20)] = D.HORIZON  # T, steps
    #: the agents' point-mass model (eq. agent_dynamics) every consumer uses (P2/P3 and their checks, the in-process
    #: vehicles, the tracker's reference): "zoh", the exact discretisation of ṗ = v, v̇ = −c v + u/m with
    #: e^{−cΔt} = 1 − η (positions agree with velocities); "euler", eq. PhiGamma as the paper writes it
    agent_model: Discretisation = D.AGENT_MODEL
    weights: WeightsIn = WeightsIn()  # w1 (tracking), w2 (interference), w3 (goal) of eq. mi
    #: G_o of the agents' terminal term: the predicted target position at t+T, or the target's goal
    agent_goal: Literal["target_prediction", "target_goal"] = "target_prediction"
    #: the sensing polytope for interference: the paper's inscribed dodecahedron, or a keep-out one around R
    interference_polytope: Literal["inscribed", "circumscribed"] = "inscribed"
    #: "bnb": the drones' exact structured branch-and-bound; "scip", "gurobi": cross-checks
    backend: Backend = D.BACKEND
    time_limit_s: Seconds = D.TIME_LIMIT_S  # per solve
    mip_gap: Annotated[float, Field(ge=0, lt=1)] = D.MIP_GAP
    # per-solve work budget of the structured P3 ("bnb"), in node QPs; past it the incumbent is flown.
    # Deterministic (a time limit is not: lock-step replays need the same plans under any load) and the
    # same in the companion and the in-process experiment. 0: no budget (exact, to time_limit_s).
    qp_limit: Annotated[int, Field(ge=0, le=10_000_000)] = D.QP_LIMIT
    #: ε of P3's tie-break ε‖U‖² (per N²): one plan from every solver among tied optima; 0: the paper's P3, with its ties
    tie_break: Annotated[float, Field(ge=0, le=1e-3, allow_inf_nan=False)] = D.TIE_BREAK
    #: hard minimum distance (m) from every peer's plan at every step (docs/planner.md); 0: off
    min_separation_m: NonNeg = D.MIN_SEPARATION_M
    #: obstacles are inflated by vehicle_radius_m + obstacle_margin_m (tracking margin) and cleared along each segment
    vehicle_radius_m: NonNeg = D.VEHICLE_RADIUS_M
    obstacle_margin_m: NonNeg = D.OBSTACLE_MARGIN_M


class EstimationIn(Strict):
    """The particle filter and the target motion model it predicts with."""

    particles: Annotated[int, Field(ge=10, le=200_000)] = D.PARTICLES
    #: "p1": the target flies P1 toward its goal (Γu kept); "zero_input": u = 0
    target_model: Literal["p1", "zero_input"] = "p1"
    #: re-seed part of the particle set from a return far from every particle, and from a miss that empties
    #: the prediction (docs/tracking.md "Re-seeding")
    reseed: bool = D.RESEED
    #: the target's motion hypotheses: ["p1"] is the paper's single model; more make the IMM filter
    #: (interacting multiple models) and mixture prediction of docs/tracking.md (p1, cv, manoeuvre, land)
    motion_models: Annotated[list[Literal["p1", "cv", "manoeuvre", "land"]], Field(min_length=1, max_length=4)] = \
        list(D.MOTION_MODELS)

    @model_validator(mode="after")
    def _models(self) -> "EstimationIn":
        if len(set(self.motion_models)) != len(self.motion_models):
            raise ValueError(f"motion_models: each model at most once, got {self.motion_models}")
        if self.target_model == "zero_input" and self.motion_models != ["p1"]:
            raise ValueError("motion_models: the zero_input ablation is a single model; use motion_models = ['p1']")
        return self


class SafetyIn(Strict):
    """The companion's safety supervisor: what every setpoint is checked against, and its timeouts."""

    min_altitude_m: NonNeg = 5.0  # the floor (ENU z)
    takeoff_altitude_m: Positive = 30.0
    fence_margin_m: NonNeg = 2.0  # kept inside the area (the geofence)
    obstacle_keepout_m: Annotated[float, Field(ge=0, le=100, allow_inf_nan=False)] = 2.0  # obstacles inflated by
    lookahead_s: Annotated[float, Field(gt=0, le=30, allow_inf_nan=False)] = 2.0  # a setpoint's path checked this far
    estimate_max_age_s: Annotated[float, Field(gt=0, le=60, allow_inf_nan=False)] = 3.0  # older: hold
    plan_max_age_s: Annotated[float, Field(gt=0, le=60, allow_inf_nan=False)] = 2.5  # older: hold
    peer_link_timeout_s: Annotated[float, Field(gt=0, le=60, allow_inf_nan=False)] = 5.0  # no peer heard: hold
    heartbeat_timeout_s: Annotated[float, Field(gt=0, le=30, allow_inf_nan=False)] = 3.0  # no autopilot: fault action
    hold_timeout_s: Annotated[float, Field(gt=0, le=600, allow_inf_nan=False)] = 15.0  # holding longer: fault action
    fault_action: Literal["hold", "return", "land"] = "return"


class MissionIn(Strict):
    mission: MissionName  # the Zenoh key space trackjam/<mission>/...
    dt_s: Annotated[float, Field(gt=0, le=60, allow_inf_nan=False)] = D.DT_S  # Δt, the planning step
    #: mission time at which the target prior N(μ0, P0) holds and tracking starts; before it the team holds
    start_s: NonNeg = 0.0
    origin: OriginIn = OriginIn(lat_deg=D.ORIGIN[0], lon_deg=D.ORIGIN[1], alt_m=D.ORIGIN[2])
    area: AreaIn = AreaIn()
    #: the agents' point-mass model and bounds as the planner uses them
    agent_vehicle: PointMassIn = PointMassIn(v_max_m_s=D.AGENT_V_MAX_M_S, u_max_n=D.AGENT_U_MAX_N)
    airframe: AirframeIn = AirframeIn()
    target: TargetIn
    radar: RadarIn = RadarIn()
    planner: PlannerIn = PlannerIn()
    estimation: EstimationIn = EstimationIn()
    obstacles: list[ObstacleIn] = []  # cuboids, min and max corners (ENU, m)
    safety: SafetyIn = SafetyIn()

    @model_validator(mode="after")
    def _limits(self) -> "MissionIn":
        errors = mission_limit_errors(self)
        if errors:
            raise ValueError("; ".join(errors))
        return self

    # -- typed views for the core ------------------------------------------------------
    def agent_model(self) -> PointMassModel:
        v = self.agent_vehicle
        return PointMassModel(self.dt_s, v.eta, v.mass_kg, self.planner.agent_model)

    def target_model(self) -> PointMassModel:
        v = self.target.vehicle
        return PointMassModel(self.dt_s, v.eta, v.mass_kg)

    def weights(self) -> Weights:
        w = self.planner.weights
        return Weights(w.w1, w.w2, w.w3)

    def obstacle_cuboids(self) -> list[Cuboid]:
        return [Cuboid(tuple(o.min), tuple(o.max)) for o in self.obstacles]  # type: ignore[arg-type]

    def geodetic_origin(self) -> GeodeticOrigin:
        return GeodeticOrigin(self.origin.lat_deg, self.origin.lon_deg, self.origin.alt_m)

    def target_knowledge(self) -> TargetModel:
        t = self.target
        return TargetModel(self.target_model(), t.vehicle.v_max_m_s, t.vehicle.u_max_n, t.smoothing,
                           np.diag(t.Q_diag), None if t.goal_m is None else np.asarray(t.goal_m, float),
                           self.obstacle_cuboids(),
                           goal_candidates=tuple(np.asarray(g, float) for g in t.goal_candidates_m))

    def planning_floor_m(self) -> float:
        """The lowest planned altitude: the area's floor or the safety floor, plus the tracking margin
        (`planner.obstacle_margin_m`), so a vehicle that overshoots its plan stays above the floor."""
        return max(self.area.min[2], self.safety.min_altitude_m) + self.planner.obstacle_margin_m

    def planner_settings(self) -> PlannerSettings:
        p = self.planner
        return PlannerSettings(self.agent_model(), p.horizon, self.agent_vehicle.v_max_m_s, self.agent_vehicle.u_max_n,
                               self.radar.range_m, self.weights(), p.agent_goal, p.interference_polytope,
                               p.backend, p.mip_gap, self.obstacle_cuboids(), p.qp_limit,
                               area_lo=(self.area.min[0], self.area.min[1], self.planning_floor_m()),
                               area_hi=tuple(self.area.max), min_separation_m=p.min_separation_m,
                               obstacle_inflation_m=p.vehicle_radius_m + p.obstacle_margin_m,
                               envelope=self.airframe.envelope(), tie_break=p.tie_break)

    def safety_limits(self) -> SafetyLimits:
        s = self.safety
        return SafetyLimits(
            v_max_m_s=self.agent_vehicle.v_max_m_s, geofence_min_enu_m=tuple(self.area.min),  # type: ignore[arg-type]
            geofence_max_enu_m=tuple(self.area.max), min_altitude_m=s.min_altitude_m,  # type: ignore[arg-type]
            keepouts=keepouts_from_obstacles([(o.min, o.max) for o in self.obstacles], s.obstacle_keepout_m),
            lookahead_s=s.lookahead_s, fence_margin_m=s.fence_margin_m, min_separation_m=self.planner.min_separation_m,
        )

    def safety_timeouts(self) -> SafetyTimeouts:
        s = self.safety
        return SafetyTimeouts(s.estimate_max_age_s, s.plan_max_age_s, s.peer_link_timeout_s, s.heartbeat_timeout_s,
                              s.hold_timeout_s, FaultAction(s.fault_action))


def mission_limit_errors(m: MissionIn) -> list[str]:
    """Limits checked against each other and against the airframe; each message starts with its key."""
    out = []
    av, af, s, a = m.agent_vehicle, m.airframe, m.safety, m.area
    if av.v_max_m_s > af.v_max_m_s:
        out.append(f"agent_vehicle.v_max_m_s: {av.v_max_m_s} m/s exceeds the airframe's airframe.v_max_m_s "
                   f"{af.v_max_m_s} m/s")
    if av.u_max_n / av.mass_kg > af.a_max_m_s2 + 1e-9:
        out.append(f"agent_vehicle.u_max_n: {av.u_max_n} N on {av.mass_kg} kg is {av.u_max_n / av.mass_kg:.2f} m/s², "
                   f"more than the airframe's airframe.a_max_m_s2 {af.a_max_m_s2} m/s²")
    env = af.envelope()
    if env is not None:
        # the rows hold with u = 0 from any velocity the airframe flies (the drag alone brakes,
        # companion/core/planning/envelope.py) only if that drag's deceleration fits the acceleration prism
        _, beta = acceleration_map(m.agent_model())
        for key, v, lim in (("airframe.v_max_m_s", af.v_max_m_s, env.a_max_h),
                            ("airframe.v_max_up_m_s", af.v_max_up_m_s, env.a_max_z),
                            ("airframe.v_max_down_m_s", af.v_max_down_m_s, env.a_max_z)):
            if -beta * v > lim + 1e-9:
                out.append(f"{key}: the drag at {v} m/s decelerates at {-beta * v:.2f} m/s², more than the plans' "
                           f"acceleration bound {lim:.2f} m/s² from airframe.a_max_m_s2 {af.a_max_m_s2} m/s² "
                           f"(airframe.envelope_a_z_share {af.envelope_a_z_share}, envelope_sides "
                           f"{af.envelope_sides}): a plan from that speed may not exist")
    extent = [h - l for l, h in zip(a.min, a.max)]
    if 2 * s.fence_margin_m >= min(extent):
        out.append(f"safety.fence_margin_m: {s.fence_margin_m} m leaves no room in the area (smallest side "
                   f"{min(extent)} m)")
    ceiling = a.max[2] - s.fence_margin_m
    if not a.min[2] <= s.min_altitude_m < ceiling:
        out.append(f"safety.min_altitude_m: the floor {s.min_altitude_m} m must lie in [area.min z {a.min[2]}, "
                   f"ceiling {ceiling} m) (area.max z minus safety.fence_margin_m)")
    elif not s.min_altitude_m <= s.takeoff_altitude_m <= ceiling:
        out.append(f"safety.takeoff_altitude_m: {s.takeoff_altitude_m} m must lie between the floor "
                   f"{s.min_altitude_m} m and the ceiling {ceiling} m")
    for key in ("estimate_max_age_s", "plan_max_age_s"):
        if getattr(s, key) < m.dt_s:
            out.append(f"safety.{key}: {getattr(s, key)} s is shorter than one step (dt_s = {m.dt_s} s)")
    if s.hold_timeout_s < s.plan_max_age_s:
        out.append(f"safety.hold_timeout_s: {s.hold_timeout_s} s is shorter than safety.plan_max_age_s")
    return out


class ZenohIn(Strict):
    """This drone's Zenoh session: peer mode over the mesh, explicit endpoints, multicast scouting off."""

    mode: Literal["peer", "client"] = "peer"
    listen: list[Annotated[str, Field(max_length=200)]] = []  # e.g. "tls/10.42.0.1:7447"
    connect: list[Annotated[str, Field(max_length=200)]] = []  # every other drone's listen endpoint
    #: the team's certificates (`trackjam certs`): TLS-only, mTLS, ACL; this agent presents agent-<id>
    tls_dir: str | None = None


class TrackerIn(Strict):
    """`[tracker]`: the plan tracker (docs/tracker.md), on by default; off, the stream holds the plan's next velocity."""

    enabled: bool = D.TRACKER_ENABLED  # false: stream the plan's next velocity v_{t+1} for the whole step
    feedforward: bool = D.TRACKER_FEEDFORWARD  # velocity + acceleration to the autopilot; false: velocity only
    tau_px4_s: Annotated[float, Field(gt=0, le=5, allow_inf_nan=False)] = D.TRACKER_TAU_PX4_S  # PX4's velocity-loop time constant
    tau_ardupilot_s: Annotated[float, Field(gt=0, le=5, allow_inf_nan=False)] = D.TRACKER_TAU_ARDUPILOT_S  # ArduCopter's
    a_max_px4_m_s2: Annotated[float, Field(gt=0, le=100, allow_inf_nan=False)] = D.TRACKER_A_MAX_PX4_M_S2  # PX4's acceleration limit
    a_max_ardupilot_m_s2: Annotated[float, Field(gt=0, le=100, allow_inf_nan=False)] = D.TRACKER_A_MAX_ARDUPILOT_M_S2  # ArduCopter's
    #: weight of the planned velocities against the planned positions (MPC cost per stage; positions at the step
    #: boundaries weigh 300, between them 0.1)
    velocity_weight: Annotated[float, Field(ge=0, le=1e4, allow_inf_nan=False)] = D.TRACKER_VELOCITY_WEIGHT
    budget_s: Annotated[float, Field(gt=0, le=1, allow_inf_nan=False)] = D.TRACKER_BUDGET_S  # wall time per solve; over it: hold v_{t+1}
    #: real time: solve on a worker thread, never on the event loop (each tick streams the newest finished solve)
    solve_in_thread: bool = D.TRACKER_SOLVE_IN_THREAD

    def loop(self, flavour: str) -> tuple[float, float]:
        """(τ s, a_max m/s²) of this flavour's velocity loop."""
        return (self.tau_ardupilot_s, self.a_max_ardupilot_m_s2) if flavour == "ardupilot" else \
            (self.tau_px4_s, self.a_max_px4_m_s2)


class FieldRadarIn(Strict):
    """`[radar]` of an agent config: the radar this drone carries (docs/radar.md), with `radar_source` zenoh/sapient."""

    #: SAPIENT (`radar_source = "sapient"`): the TCP address this companion listens on for its radar node
    listen: Annotated[str, Field(pattern=r"^[A-Za-z0-9_.:-]+:[0-9]{1,5}$")] = "127.0.0.1:5601"
    #: SAPIENT: the radar node's node_id (its UUID); messages from any other node are refused
    node_id: Annotated[str, Field(min_length=1, max_length=64)] = "trackjam-radar"
    lever_arm_frd_m: Vec3 = [0.0, 0.0, 0.0]  # the radar's position on the airframe (body FRD, m)
    #: the radar's rotation relative to the body (roll, pitch, yaw; rad, ZYX): its boresight is its x axis
    mounting_rpy_rad: Vec3 = [0.0, 0.0, 0.0]
    #: a scan older than this at the step start is not used (then the step has no radar information)
    max_age_s: Annotated[float, Field(gt=0, le=10, allow_inf_nan=False)] = D.RADAR_MAX_AGE_S

    def mounting(self) -> "Mounting":
        from companion.sensing.transform import Mounting

        r, p, y = self.mounting_rpy_rad
        return Mounting(tuple(self.lever_arm_frd_m), r, p, y)  # type: ignore[arg-type]


class AgentConfigIn(Strict):
    """`config/agents/agentN.toml`: what differs per drone.

    Secure unless told otherwise: without ``insecure = true`` the config needs mTLS + ACL on every
    Zenoh link (``zenoh.tls_dir``, ``tls/`` endpoints) and a MAVLink signing key (``signing_key_file``),
    and :func:`load_agent_config` refuses to start without them.
    """

    agent_id: Annotated[int, Field(ge=1, le=255)]
    mission_file: str  # the team's mission (or scenario) file, relative to this file
    mavlink_url: str | None = None  # default: PX4 SITL convention udpin:127.0.0.1:(14540 + id − 1)
    flavour: Literal["px4", "ardupilot", "auto"] = "auto"  # "auto": from the autopilot's heartbeat
    system_id: Annotated[int, Field(ge=1, le=255)] | None = None  # the autopilot's; default = agent_id
    zenoh: ZenohIn = ZenohIn()
    #: "sim": the SITL bridge's world-frame radar (sim/radar/<id>); "zenoh": any radar driver publishing
    #: agent/<id>/radar_scan; "sapient": a SAPIENT (BSI Flex 335) radar node over TCP at radar.listen
    radar_source: Literal["sim", "zenoh", "sapient"] = "sim"
    radar: FieldRadarIn = FieldRadarIn()
    clock: Literal["wall", "sim"] = "sim"  # "wall" in the field; "sim": the bridge's clock
    lockstep: bool = True  # with clock "sim": the bridge waits for our step_done (False: real-time SITL, deadlines)
    signing_key_file: str | None = None  # MAVLink 2 signing key (32 raw bytes or 64 hex digits), mode 0400/0600
    #: fly without mTLS/ACL or MAVLink signing (debugging only): said in every log line at start
    insecure: Annotated[bool, Field(strict=True)] = False
    log_dir: str = "runs/logs"  # agent<id>.jsonl, one record per step
    setpoint_rate_hz: Annotated[float, Field(ge=20, le=200)] = 20.0  # the tracker's setpoint stream
    status_rate_hz: Annotated[float, Field(ge=2, le=50)] = 2.0  # agent/<id>/status to the console
    per_solve_budget_s: Annotated[float, Field(gt=0, le=10, allow_inf_nan=False)] = 0.5  # P3 time per solve
    peer_wait_s: Annotated[float, Field(gt=0, le=60, allow_inf_nan=False)] = 2.0  # lock-step: longest wall wait for this step's peer messages
    fuse_window_s: Annotated[float, Field(gt=0, le=10, allow_inf_nan=False)] = 0.3  # real time: peers' estimates are awaited this long after the step starts
    autostart: bool = True  # engage without waiting for an operator command
    seed: Annotated[int, Field(ge=0)] = 0  # this drone's particle filter
    tracker: TrackerIn = TrackerIn()  # flying the plan between the steps
    #: research: log_dir/p3_agent<id>.jsonl, every P3 solve as a `trackjam plan` instance with its warm start,
    #: budget and answer (~4 kB per solve at T = 5 with 8 peers)
    record_p3: Annotated[bool, Field(strict=True)] = False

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
        return self.mavlink_url or f"udpin:127.0.0.1:{D.MAVLINK_API_PORT_BASE + self.agent_id - 1}"


def security_errors(cfg: AgentConfigIn) -> list[str]:
    """What a secure config lacks (empty with `insecure = true`); each message starts with its key."""
    if cfg.insecure:
        return []
    out = []
    if not cfg.zenoh.tls_dir:
        out.append("zenoh.tls_dir: required (mTLS + ACL on every Zenoh link; `trackjam certs`) unless insecure = true")
    plain = [e for e in cfg.zenoh.listen + cfg.zenoh.connect if not e.startswith(("tls/", "quic/"))]
    if plain:
        out.append(f"zenoh: endpoints {plain} are not tls/ (mTLS required unless insecure = true)")
    if not cfg.signing_key_file:
        out.append("signing_key_file: required (MAVLink 2 signing) unless insecure = true")
    return out


def _private_file_error(p: Path) -> str | None:
    try:
        mode = stat.S_IMODE(p.stat().st_mode)
    except OSError as exc:
        return f"{p}: cannot read: {exc.strerror}"
    if mode & 0o077:
        return f"{p} has mode {mode:04o}: group/other may read it (chmod 0400)"
    return None


def load_mission(path: str | Path) -> MissionIn:
    raw = load_toml(path)
    return validate(MissionIn, {k: v for k, v in raw.items() if k not in SCENARIO_ONLY_KEYS}, path)


def load_agent_config(path: str | Path, *, check_key_permissions: bool = True) -> tuple[AgentConfigIn, MissionIn]:
    """Agent config and its mission file; refuses an insecure config that does not say `insecure = true`.

    Key files (the MAVLink signing key, the agent's TLS private key) must be readable by their owner
    only (`check_key_permissions`; the preflight `--check` reports it as its own line instead).
    """
    from companion.signing import SigningKeyError, load_signing_key

    cfg = validate(AgentConfigIn, load_toml(path), path)
    errors = security_errors(cfg)
    if errors:
        raise ConfigError(f"{path}: " + "; ".join(errors))
    if cfg.signing_key_file:
        try:
            load_signing_key(cfg.signing_key_file)
        except SigningKeyError as exc:
            raise ConfigError(f"{path}: signing_key_file: {exc}") from None
        if check_key_permissions and (why := _private_file_error(Path(cfg.signing_key_file))):
            raise ConfigError(f"{path}: signing_key_file: {why}")
    if cfg.zenoh.tls_dir:
        tls = Path(cfg.zenoh.tls_dir)
        names = ["ca.pem", f"agent-{cfg.agent_id}.pem", f"agent-{cfg.agent_id}.key"]
        missing = [n for n in names if not (tls / n).is_file()]
        if missing:
            raise ConfigError(f"{path}: zenoh.tls_dir: {tls} lacks {missing} (trackjam certs --team N --out DIR)")
        if check_key_permissions and (why := _private_file_error(tls / names[2])):
            raise ConfigError(f"{path}: zenoh.tls_dir: {why}")
    mission_path = Path(cfg.mission_file)
    if not mission_path.is_absolute():
        mission_path = Path(path).parent / mission_path
    mission = load_mission(mission_path)
    if cfg.insecure:
        log.warning("INSECURE: agent %d runs without mTLS/ACL or MAVLink signing (insecure = true in %s)",
                    cfg.agent_id, path)
    return cfg, mission
