"""The in-process closed loop of the paper's experiments (Sec. Performance Evaluation).

No MAVLink, no Zenoh, no clock: the paper's exact models, stepped in lock-step.
At every step t (time t·Δt):
1. the target moves by eq. target_dynamics, x_t = Φx + Γu + ω, ω ~ N(0, Q), with u
   the first control of its own P1 toward its goal (or toward the ground once its
   fail-safe triggered); agents move by eq. agent_dynamics with the first control
   of their last plan;
2. each agent takes a radar measurement with noise Σ when the target is within R;
3. each agent runs its particle filter from the last fused Gaussian (docs/architecture.md,
   "One planning step", 3), the team fuses by covariance intersection in id order (eq. fusion1-2);
4. P1 is solved at the fused estimate toward the known goal G; its controls drive
   the prediction (eq. state_prediction) and the next step's filter transition;
5. agents plan P3 sequentially: agent j sees this step's plans of agents i < j and
   the predicted plans (last plan shifted, extended at constant velocity) of i > j.
Every agent computes the same fusion chain and the same P1 from the same broadcast
data, so the runner computes them once per step.

Randomness: one SeedSequence tree from the scenario seed — the target (initial
state, process noise) and per agent the radar noise and the filter — so the same
seed gives the same run.
"""
from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.core import radar
from companion.core.estimation.fusion import fuse_chain
from companion.core.estimation.particle_filter import GaussianResetFilter, eap, log_likelihood, normalise, sample_gaussian
from companion.core.estimation.prediction import predict_trajectory
from companion.core.metrics import consecutive_jammed, detections_sphere
from companion.core.planning.p1 import P1Problem, solve_p1
from companion.core.planning.p3 import P3Problem, solve_p3
from companion.pipeline import shifted_controls
from sim_bridge.experiment.scenario import ScenarioIn
from sim_bridge.report.recording import Recording

Array = NDArray[np.float64]
log = logging.getLogger(__name__)

ProgressFn = Callable[[int, int], None]


@dataclass
class _Plan:
    positions: Array  # (T, 3) t+1..t+T
    velocities: Array  # (T, 3)
    controls: Array  # (T, 3) v_t..v_{t+T-1}

    def shifted(self, dt: float) -> "_Plan":
        """The plan one step later: rows t+2..t+T plus one constant-velocity step (Sec. Distributed Control)."""
        pos = np.vstack([self.positions[1:], self.positions[-1] + dt * self.velocities[-1]])
        vel = np.vstack([self.velocities[1:], self.velocities[-1]])
        ctl = np.vstack([self.controls[1:], np.zeros(3)])
        return _Plan(pos, vel, ctl)


def constant_velocity_plan(state: Array, horizon: int, dt: float) -> _Plan:
    """A peer's predicted plan before it has planned: its current state extrapolated at constant velocity."""
    k = np.arange(1, horizon + 1, dtype=float)[:, None]
    pos = state[0:3] + k * dt * state[3:6]
    vel = np.repeat(state[None, 3:6], horizon, axis=0)
    return _Plan(pos, vel, np.zeros((horizon, 3)))


def _first_control_p1(
    sc: ScenarioIn, state: Array, goal: Array, backend: str
) -> tuple[Array, bool]:
    """Controls (T, 3) of P1 from `state` toward `goal`; zeros and False if P1 has no usable plan.

    The speed in the state is clipped to the target's v_max first: an estimate
    can carry a speed no plan could bring back within the bound (InfeasibleBounds).
    """
    tv = sc.target.vehicle
    s = np.array(state, dtype=float)
    s[3:6] = np.clip(s[3:6], -tv.v_max_m_s, tv.v_max_m_s)
    problem = P1Problem(
        model=sc.target_model(), horizon=sc.planner.horizon, v_max=tv.v_max_m_s, u_max=tv.u_max_n,
        smoothing=sc.target.smoothing, state=s, goal=np.asarray(goal, dtype=float), obstacles=sc.obstacle_cuboids(),
    )
    res = solve_p1(problem, backend=sc.planner.backend, time_limit=sc.planner.time_limit_s,
                   mip_gap=sc.planner.mip_gap)
    if not res.usable or res.controls is None:
        log.warning("P1 from %s toward %s: %s (%s); using zero input", s[0:3], goal, res.status, res.message)
        return np.zeros((sc.planner.horizon, 3)), False
    return np.asarray(res.controls, dtype=float), True


#: smallest eigenvalue kept in a local covariance (m², (m/s)²) before fusion
COV_FLOOR = 1e-4


def regularise_cov(cov: Array) -> tuple[Array, bool]:
    """Symmetrise and clip eigenvalues to COV_FLOOR; True when clipping changed something.

    With few effective particles (one particle takes almost all the weight after
    a sharp measurement) the EAP covariance is near-singular and covariance
    intersection (eq. fusion1, which inverts it) fails.
    """
    c = 0.5 * (cov + cov.T)
    w, v = np.linalg.eigh(c)
    if w.min() >= COV_FLOOR:
        return c, False
    return (v * np.maximum(w, COV_FLOOR)) @ v.T, True


def _initial_update(
    filt: GaussianResetFilter, mean: Array, cov: Array, y: Array | None, agent_pos: Array, rng: np.random.Generator
) -> tuple[Array, Array]:
    """Measurement update of the prior N(μ0, P0) at t = 0 (no transition: the prior is already of x_0)."""
    particles = sample_gaussian(mean, cov, filt.n_particles, rng)
    w, degenerate = normalise(log_likelihood(particles, y, agent_pos, filt.radius, filt.Sigma))
    if degenerate:
        log.warning("t=0: every particle weight is zero; keeping the prior")
    return eap(particles, w)


def run_experiment(sc: ScenarioIn, progress: ProgressFn | None = None) -> Recording:
    """Run the closed loop of scenario `sc` for `sc.duration_steps` steps; returns the recording."""
    N, T, dt, K = len(sc.agents), sc.planner.horizon, sc.dt_s, sc.duration_steps
    R = sc.radar.range_m
    Sigma = np.diag(sc.radar.Sigma_diag)
    Q = np.diag(sc.target.Q_diag)
    tmodel, amodel = sc.target_model(), sc.agent_model()
    weights = sc.weights()
    obstacles = sc.obstacle_cuboids()
    goal = np.asarray(sc.target.goal_m, dtype=float)
    av = sc.agent_vehicle

    root = np.random.SeedSequence(sc.seed)
    target_ss, agents_ss = root.spawn(2)
    target_rng = np.random.default_rng(target_ss)
    agent_children = agents_ss.spawn(N)
    radar_rngs = [np.random.default_rng(c.spawn(2)[0]) for c in agent_children]
    filter_rngs = [np.random.default_rng(c.spawn(2)[1]) for c in agent_children]
    filt = GaussianResetFilter(tmodel, Q, Sigma, R, sc.estimation.particles)

    mu0 = np.asarray(sc.target.mu0, dtype=float)
    P0 = np.diag(sc.target.P0_diag)
    x = sample_gaussian(mu0, P0, 1, target_rng)[0]
    S = sc.agent_states()
    fused_mean, fused_cov = mu0.copy(), P0.copy()
    predicted_control = np.zeros(3)
    target_control = np.zeros(3)
    applied = np.zeros((N, 3))
    plans: list[_Plan | None] = [None] * N
    solved: list[Array | None] = [None] * N  # each agent's last solved controls: the next solve's warm start
    landing_goal: Array | None = None
    landed_step: int | None = None
    jam_history: list[bool] = []
    degenerate_updates = 0
    p1_failures = 0
    cov_floored = 0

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
            x = tmodel.step(x, target_control) + sample_gaussian(np.zeros(6), Q, 1, target_rng)[0]
            S = amodel.step(S, applied)
        agent_pos = S[:, 0:3]
        ys = [radar.simulate(x[0:3], agent_pos[j], R, Sigma, radar_rngs[j]) for j in range(N)]

        # local filters and covariance-intersection fusion
        if t == 0:
            local = [(j + 1, *_initial_update(filt, fused_mean, fused_cov, ys[j], agent_pos[j], filter_rngs[j]))
                     for j in range(N)]
        else:
            local = []
            for j in range(N):
                r = filt.step(fused_mean, fused_cov, predicted_control, ys[j], agent_pos[j], filter_rngs[j])
                if r.degenerate:
                    degenerate_updates += 1
                    log.warning("t=%d agent %d: degenerate filter update, kept the predicted prior", t, j + 1)
                local.append((j + 1, r.mean, r.cov))
        regularised = [(j, m, *regularise_cov(P)) for j, m, P in local]
        cov_floored += sum(1 for *_, hit in regularised if hit)
        fused_mean, fused_cov = fuse_chain([(j, m, P) for j, m, P, _ in regularised])

        # target motion model and prediction (eq. state_prediction)
        if sc.estimation.target_model == "p1":
            u_pred, ok = _first_control_p1(sc, fused_mean, goal, sc.planner.backend)
            p1_failures += 0 if ok else 1
        else:
            u_pred = np.zeros((T, 3))
        predicted_control = u_pred[0]
        pred_means, _ = predict_trajectory(tmodel, fused_mean, fused_cov, u_pred, Q)
        target_prediction = pred_means[:, 0:3]
        agent_goal = target_prediction[-1] if sc.planner.agent_goal == "target_prediction" else goal

        # sequential planning (Sec. Distributed Control)
        new_plans: list[_Plan | None] = [None] * N
        statuses: list[str] = []
        for j in range(N):
            peers: dict[int, Array] = {}
            for i in range(N):
                if i == j:
                    continue
                if i < j and new_plans[i] is not None:
                    peers[i + 1] = new_plans[i].positions  # type: ignore[union-attr]
                else:
                    prev = plans[i]
                    peers[i + 1] = (prev.shifted(dt) if prev is not None else constant_velocity_plan(S[i], T, dt)).positions
            problem = P3Problem(
                model=amodel, horizon=T, v_max=av.v_max_m_s, u_max=av.u_max_n, radius=R, weights=weights,
                agent_state=S[j], goal=np.asarray(agent_goal, dtype=float), target_prediction=target_prediction,
                peer_plans=peers, obstacles=obstacles, interference_polytope=sc.planner.interference_polytope,
            )
            res = solve_p3(problem, backend=sc.planner.backend, time_limit=sc.planner.time_limit_s,
                           mip_gap=sc.planner.mip_gap, qp_limit=sc.planner.qp_limit or None,
                           warm_start=shifted_controls(solved[j], T))
            solved[j] = res.controls if res.usable else None
            rec_solve[t, j] = res.solve_time_s
            if res.usable:
                new_plans[j] = _Plan(np.asarray(res.positions), np.asarray(res.velocities), np.asarray(res.controls))
                statuses.append(res.status)
            else:
                log.warning("t=%d agent %d: P3 %s (%s); flying the previous plan", t, j + 1, res.status, res.message)
                prev = plans[j]
                new_plans[j] = prev.shifted(dt) if prev is not None else constant_velocity_plan(S[j], T, dt)
                statuses.append(f"fallback:{res.status}")
        plans = new_plans
        applied = np.array([p.controls[0] for p in plans])  # type: ignore[union-attr]

        # the target's own controller and fail-safe
        jam_history.append(bool(detections_sphere(x[0:3], agent_pos, R).any()))
        k_fs = sc.target.failsafe_jammed_steps
        if k_fs is not None and landing_goal is None and consecutive_jammed(jam_history) >= k_fs:
            landed_step = t
            landing_goal = np.array([x[0], x[1], sc.area.min[2]])
            log.info("t=%d: target jammed for %d steps, fail-safe auto-land", t, k_fs)
        u_target, ok = _first_control_p1(sc, x, goal if landing_goal is None else landing_goal, sc.planner.backend)
        p1_failures += 0 if ok else 1
        target_control = u_target[0]

        rec_true[t], rec_est[t] = x, fused_mean
        rec_std[t] = np.sqrt(np.clip(np.diag(fused_cov), 0.0, None))
        rec_pred[t] = target_prediction
        rec_agents[t] = S
        rec_plans[t] = np.stack([p.positions for p in plans])  # type: ignore[union-attr]
        rec_status.append(statuses)
        if progress is not None:
            progress(t + 1, K)

    return Recording(
        mission=sc.mission, dt_s=dt, horizon=T, agent_ids=list(range(1, N + 1)), radius_m=R,
        goal_m=goal, goal_size_m=np.asarray(sc.target.goal_size_m, dtype=float),
        area_min_m=np.asarray(sc.area.min, dtype=float), area_max_m=np.asarray(sc.area.max, dtype=float),
        obstacles=[(list(o.min), list(o.max)) for o in sc.obstacles],
        target_true=rec_true, target_estimate=rec_est, target_estimate_std=rec_std, target_prediction=rec_pred,
        agent_states=rec_agents, agent_plans=rec_plans, plan_status=rec_status, solve_time_s=rec_solve,
        target_landed_step=landed_step,
        meta={
            "seed": sc.seed, "weights": sc.planner.weights.model_dump(), "agent_goal": sc.planner.agent_goal,
            "target_model": sc.estimation.target_model, "interference_polytope": sc.planner.interference_polytope,
            "backend": sc.planner.backend, "particles": sc.estimation.particles,
            "degenerate_filter_updates": degenerate_updates, "p1_failures": p1_failures,
            "covariances_floored": cov_floored,
        },
    )
