"""The in-process closed loop of the paper's experiments (Sec. Performance Evaluation).

No MAVLink, no Zenoh, no wall clock: N companion step machines (`companion.step`, the
code the drones fly) over an in-memory transport (`companion.step.team`), with ideal
vehicles and the simulated target and radar. At every step t (time t·Δt):
1. the target moves by eq. target_dynamics, x_t = Φx + Γu + ω, ω ~ N(0, Q), with u
   the first control of its own P1 toward its goal (or, once its fail-safe triggered,
   the landing of `target_behaviour.landing_control`, as the bridge lands it); each agent's ideal vehicle (the paper's point-mass agent
   model, eq. agent_dynamics) is where its adopted plan put it: the plan's first state;
2. each agent takes a radar measurement with noise Σ when the target is within R;
3. the team runs one step of the step machines: particle filter, estimates broadcast and
   fused by covariance intersection in id order (eq. fusion1-2), P1 at the fused estimate
   for the prediction (eq. state_prediction), and P3 in sequence: agent j waits for this
   step's plans of i < j and predicts the plans of i > j (last plan shifted, extended at
   constant velocity).
Every machine computes the same fusion chain from the same broadcast data; the runner
checks that they agree and records agent 1's.

Randomness: one SeedSequence tree from the scenario seed — the target (initial
state, process noise) and per agent the radar noise and the filter — so the same
seed gives the same run.
"""
from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from companion import schema
from companion.core import radar
from companion.core.estimation.particle_filter import sample_gaussian
from companion.core.metrics import consecutive_jammed, detections_sphere
from companion.core.planning.p1 import P1Problem, solve_p1
from companion.mission import MissionIn
from companion.step.machine import StepConfig, StepMachine
from companion.step.team import InMemoryTeam
from sim_bridge import target_behaviour
from sim_bridge.experiment.scenario import ScenarioIn
from sim_bridge.report.recording import Recording

Array = NDArray[np.float64]
log = logging.getLogger(__name__)

#: plan statuses that are the solver's own plan (a recovery plan is the safest feasible one, not a fallback)
USABLE = ("optimal", "time_limit", "recovery")
ProgressFn = Callable[[int, int], None]

#: ScenarioIn tables that are the companions' mission tables (the rest is simulation: agents, seed, duration)
#: what the companions' mission holds of a scenario, but the SITL warm-up (`start_s`) and the geodetic origin
_MISSION_TABLES = tuple(sorted(set(MissionIn.model_fields) - {"origin", "start_s"}))


def mission_of(sc: ScenarioIn) -> MissionIn:
    """The companions' mission of an experiment scenario (the one adapter between the two models)."""
    data = sc.model_dump(include=set(_MISSION_TABLES))
    if sc.origin is not None:
        data["origin"] = sc.origin.model_dump()
    return MissionIn.model_validate(data)


def _target_control(sc: ScenarioIn, state: Array, goal: Array) -> tuple[Array, bool]:
    """u_0 of the simulated target's own P1 from its true `state` toward `goal`; zeros and False if P1 fails.

    The speed in the state is clipped to the target's v_max first (a noisy state can carry a
    speed no plan could bring back within the bound). The plan keeps inside the area box (z: the
    ground and the ceiling), as the agents' P3 does (`MissionIn.planner_settings`).
    """
    tv = sc.target.vehicle
    s = np.array(state, dtype=float)
    s[3:6] = np.clip(s[3:6], -tv.v_max_m_s, tv.v_max_m_s)
    problem = P1Problem(
        model=sc.target_model(), horizon=sc.planner.horizon, v_max=tv.v_max_m_s, u_max=tv.u_max_n,
        smoothing=sc.target.smoothing, state=s, goal=np.asarray(goal, dtype=float), obstacles=sc.obstacle_cuboids(),
        area_lo=np.asarray(sc.area.min, dtype=float), area_hi=np.asarray(sc.area.max, dtype=float),
    )
    res = solve_p1(problem, backend=sc.planner.backend, time_limit=sc.planner.time_limit_s,
                   mip_gap=sc.planner.mip_gap)
    if not res.usable or res.controls is None:
        log.warning("target P1 from %s toward %s: %s (%s); using zero input", s[0:3], goal, res.status, res.message)
        return np.zeros(3), False
    return np.asarray(res.controls[0], dtype=float), True


def _radar_report(agent_id: int, step: int, t: float, y: Array | None) -> schema.SimRadar:
    return schema.SimRadar(sender="bridge", time_pertaining=t, time_sent=t, agent_id=agent_id, step=step,
                           detected=y is not None, measurement=None if y is None else tuple(float(v) for v in y))


def run_experiment(sc: ScenarioIn, progress: ProgressFn | None = None,
                   transport: Literal["memory", "wire"] = "memory") -> Recording:
    """Run the closed loop of scenario `sc` for `sc.duration_steps` steps; returns the recording.

    `transport="wire"`: every message between the agents goes through its Zenoh payload (encode on
    publish, decode and validate on receipt) as between the companions; the plans must not change.
    """
    N, T, dt, K = len(sc.agents), sc.planner.horizon, sc.dt_s, sc.duration_steps
    R = sc.radar.range_m
    Sigma = np.diag(sc.radar.Sigma_diag)
    Q = np.diag(sc.target.Q_diag)
    tmodel = sc.target_model()
    goal = target_behaviour.true_goal(sc.target_behaviour, sc.target.goal_m)  # the simulated target's own
    mission = mission_of(sc)

    root = np.random.SeedSequence(sc.seed)
    target_ss, agents_ss = root.spawn(2)
    target_rng = np.random.default_rng(target_ss)
    behaviour_rng = np.random.default_rng(root.spawn(1)[0])  # evasive jinks only: other streams stay as they are
    agent_children = agents_ss.spawn(N)
    radar_rngs = [np.random.default_rng(c.spawn(2)[0]) for c in agent_children]
    filter_rngs = [np.random.default_rng(c.spawn(2)[1]) for c in agent_children]
    ids = list(range(1, N + 1))
    machines = {i: StepMachine(StepConfig(i, lockstep=True, per_solve_budget_s=sc.planner.time_limit_s), mission,
                               filter_rngs[i - 1]) for i in ids}
    team = InMemoryTeam(sc.mission, machines, wire_codec=transport == "wire")
    team.join_all()

    mu0 = np.asarray(sc.target.mu0, dtype=float)
    P0 = np.diag(sc.target.P0_diag)
    x = sample_gaussian(mu0, P0, 1, target_rng)[0]
    S = sc.agent_states()
    target_control = np.zeros(3)
    landing_goal: Array | None = None
    landed_step: int | None = None
    jam_history: list[bool] = []
    counts = {"degenerate_filter_updates": 0, "p1_failures": 0, "covariances_floored": 0, "fused_disagreements": 0}

    rec_true = np.empty((K, 6))
    rec_est = np.empty((K, 6))
    rec_std = np.empty((K, 6))
    rec_pred = np.empty((K, T, 3))
    rec_agents = np.empty((K, N, 6))
    rec_plans = np.empty((K, N, T, 3))
    rec_status: list[list[str]] = []
    rec_solve = np.full((K, N), np.nan)

    for t in range(K):
        if t > 0:
            x_next = tmodel.step(x, target_control) + sample_gaussian(np.zeros(6), Q, 1, target_rng)[0]
            x = x_next if landing_goal is None else target_behaviour.on_ground(x, x_next, sc.area.min[2])
        agent_pos = S[:, 0:3]
        reports = {j + 1: _radar_report(j + 1, t, t * dt, radar.simulate(x[0:3], agent_pos[j], R, Sigma, radar_rngs[j]))
                   for j in range(N)}
        outcome = team.step(t, t * dt, {i: S[i - 1] for i in ids}, reports)

        statuses: list[str] = []
        for i in ids:
            o = outcome[i]
            if o.adopted is None or o.done is None or o.done.record is None:
                raise RuntimeError(f"step {t}: agent {i} finished without a plan ({o.dropped[-3:]})")
            rec = o.done.record
            plan = o.adopted.plan
            counts["degenerate_filter_updates"] += bool(rec.get("degenerate"))
            counts["covariances_floored"] += bool(rec.get("cov_floored"))
            counts["p1_failures"] += rec.get("motion_model") == "cv"
            rec_plans[t, i - 1] = np.asarray(plan.positions_enu)
            rec_solve[t, i - 1] = plan.solve_time_s if plan.solve_status in USABLE else np.nan
            status = plan.solve_status
            statuses.append(status if status in USABLE else f"fallback:{status}")
        fused = [machines[i].fused for i in ids]
        counts["fused_disagreements"] += sum(not (np.array_equal(f[0], fused[0][0]) and np.array_equal(f[1], fused[0][1]))
                                             for f in fused[1:])
        fused_mean, fused_cov = fused[0]
        prediction = machines[1].prediction
        assert prediction is not None

        # the target's own controller and fail-safe
        jam_history.append(bool(detections_sphere(x[0:3], agent_pos, R).any()))
        k_fs = sc.target.failsafe_jammed_steps
        if k_fs is not None and landing_goal is None and consecutive_jammed(jam_history) >= k_fs:
            landed_step = t
            landing_goal = np.array([x[0], x[1], sc.area.min[2]])
            log.info("t=%d: target jammed for %d steps, fail-safe auto-land", t, k_fs)
        if landing_goal is None:
            target_control, ok = _target_control(sc, x, target_behaviour.goal_at(sc.target_behaviour, t, x, goal))
            target_control = target_behaviour.perturb_control(sc.target_behaviour, t, target_control,
                                                              sc.target.vehicle.u_max_n, behaviour_rng)
            counts["p1_failures"] += not ok
        else:  # the fail-safe, as the bridge lands it (sim_bridge.target_behaviour.landing_control)
            target_control = target_behaviour.landing_control(tmodel, x, sc.target.vehicle.u_max_n)

        rec_true[t], rec_est[t] = x, fused_mean
        rec_std[t] = np.sqrt(np.clip(np.diag(fused_cov), 0.0, None))
        rec_pred[t] = prediction
        rec_agents[t] = S
        rec_status.append(statuses)
        # ideal vehicles: each agent is where its adopted plan puts it one step later
        S = np.array([np.concatenate([outcome[i].adopted.plan.positions_enu[0],  # type: ignore[union-attr]
                                      outcome[i].adopted.plan.velocities_enu[0]]) for i in ids], dtype=float)  # type: ignore[union-attr]
        if progress is not None:
            progress(t + 1, K)

    return Recording(
        mission=sc.mission, dt_s=dt, horizon=T, agent_ids=ids, radius_m=R,
        goal_m=goal, goal_size_m=np.asarray(sc.target.goal_size_m, dtype=float),
        area_min_m=np.asarray(sc.area.min, dtype=float), area_max_m=np.asarray(sc.area.max, dtype=float),
        obstacles=[(list(o.min), list(o.max)) for o in sc.obstacles],
        target_true=rec_true, target_estimate=rec_est, target_estimate_std=rec_std, target_prediction=rec_pred,
        agent_states=rec_agents, agent_plans=rec_plans, plan_status=rec_status, solve_time_s=rec_solve,
        target_landed_step=landed_step,
        meta={
            "seed": sc.seed, "weights": sc.planner.weights.model_dump(), "agent_goal": sc.planner.agent_goal,
            "target_model": sc.estimation.target_model, "interference_polytope": sc.planner.interference_polytope,
            "backend": sc.planner.backend, "particles": sc.estimation.particles, "transport": transport,
            "messages": team.messages, **counts,
        },
    )
