"""Closed-loop tracking bench for docs/tracking.md: the paper's filter against the IMM filter, same loop, same seeds.

    python docs/tracking_bench.py config/scenarios/robust_evasive.toml --seeds 0-9 [--filter main,imm] [--json out.json]
    python docs/tracking_bench.py config/scenarios/robust_evasive.toml --seeds 0-9 --loop step --filter paper,robust
    python docs/tracking_bench.py config/scenarios/robust_evasive.toml --sitl RUN_DIR/recording.mcap

``--loop step`` measures the real step (`trackjam experiment`'s loop: the step machines the drones fly) with
the scenario's ``[estimation]`` ("robust") or the paper's (``paper``: motion_models = ["p1"], reseed off);
``--sitl`` summarises one `trackjam sitl` run. Without them:

The loop is the in-process experiment's (sim_bridge.experiment.runner, same random
streams, P3 by the scenario's backend), with the target's behaviour from the scenario's
``[target_behaviour]`` table (sim_bridge.target_behaviour) and one estimator swapped:

* ``main`` – the paper's bootstrap filter with the P1 model toward `target.goal_m`
  (a zero-input transition and the near-constant-velocity prediction when the goal is withheld);
* ``reseed`` – ``main`` with the re-seeding of a far return (`particle_filter.Reseed`), one model;
* ``imm``  – `companion.core.estimation.imm.IMMFilter` (p1 / cv / manoeuvre, re-seeding), model
  probabilities fused with the CI weights, the mixture prediction, and, when the goal is withheld, one
  p1 hypothesis per candidate goal (``--goal branches``) or the candidates' velocity likelihood
  (``--goal velocity``, `companion.core.estimation.goal`) with p1 toward the most probable one.

Metrics per run: mean tracking error after interception (first detection on), share of steps with a
detection, steps to re-acquire after the manoeuvre (from the first step after the manoeuvre with error > R
to the first step from which it stays ≤ R for 3 steps; 0 when the error never exceeds R after it, "never"
when it does not come back), whether the track was lost (error > R for 5 consecutive steps after interception).
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field

import numpy as np

from companion.core import radar
from companion.core.estimation import goal as goal_est
from companion.core.estimation.fusion import fuse_chain, fuse_chain_with_models
from companion.core.estimation.imm import Belief, IMMFilter, default_hypotheses, goal_probabilities, predict_mixture
from companion.core.estimation.particle_filter import (
    GaussianResetFilter, Reseed, eap, log_likelihood, normalise, sample_gaussian,
)
from companion.core.estimation.prediction import predict_trajectory
from companion.core.metrics import consecutive_jammed, detections_sphere
from companion.core.models import PointMassModel
from companion.core.planning.p3 import P3Problem, solve_p3
from companion.core.planning.p1 import P1Problem, solve_p1
from companion.pipeline import floor_cov, shifted_controls
from companion.slots import constant_velocity_plan as cv_plan
from companion.slots import predicted_plan
from sim_bridge import target_behaviour as tb
from sim_bridge.experiment.scenario import ScenarioIn, apply_overrides, read_toml, scenario_from_dict
from sim_bridge.report.recording import Recording

LOST_STEPS = 5
#: `--loop step --filter paper`: the paper's estimator whatever the scenario file asks for
PAPER_SETS = ['estimation.motion_models=["p1"]', "estimation.reseed=false"]
REACQUIRED_STEPS = 3


@dataclass
class Run:
    errors: list[float] = field(default_factory=list)
    estimates: list[list[float]] = field(default_factory=list)
    detected_any: list[bool] = field(default_factory=list)
    detections: list[int] = field(default_factory=list)
    reseeds: int = 0
    degenerate: int = 0
    discarded_returns: int = 0  # degenerate updates of an agent that had detected the target
    manoeuvre_step: int | None = None
    model_probabilities: list[list[float]] = field(default_factory=list)
    goal_probabilities: list[list[float]] = field(default_factory=list)


def manoeuvre_step(sc: ScenarioIn, landed_step: int | None) -> int | None:
    b = sc.target_behaviour
    if sc.target.failsafe_jammed_steps is not None:
        return landed_step
    if b.kind == "goal_switch":
        return b.switch_step
    if b.kind in ("evasive", "loiter"):
        return b.start_step
    return 0 if sc.target.goal_m is None else None


def _first_control_p1(sc: ScenarioIn, state: np.ndarray, goal: np.ndarray, backend: str) -> tuple[np.ndarray, bool]:
    """P1's controls (T, 3) from `state` toward `goal` (the speed clipped to v_max first); zeros and False if none."""
    tv = sc.target.vehicle
    s = np.array(state, float)
    s[3:6] = np.clip(s[3:6], -tv.v_max_m_s, tv.v_max_m_s)
    res = solve_p1(P1Problem(sc.target_model(), sc.planner.horizon, tv.v_max_m_s, tv.u_max_n, sc.target.smoothing, s,
                             np.asarray(goal, float), sc.obstacle_cuboids()), backend=backend, mip_gap=1e-6)
    if not res.usable or res.controls is None:
        return np.zeros((sc.planner.horizon, 3)), False
    return np.asarray(res.controls, float), True


@dataclass
class _Plan:
    positions: np.ndarray
    velocities: np.ndarray
    controls: np.ndarray

    def shifted(self, dt: float) -> "_Plan":
        pos, vel = predicted_plan(self.positions, self.velocities, dt)
        return _Plan(pos, vel, np.vstack([self.controls[1:], self.controls[-1:]]))


def constant_velocity_plan(state: np.ndarray, T: int, dt: float) -> _Plan:
    pos, vel = cv_plan(np.asarray(state, float), T, dt)
    return _Plan(pos, vel, np.zeros((T, 3)))


def regularise_cov(P: np.ndarray) -> tuple[np.ndarray, bool]:
    return floor_cov(P)


def run_step(sc: ScenarioIn) -> Run:
    """The real step: `trackjam experiment`'s loop (the step machines), summarised from its recording."""
    from sim_bridge.experiment.runner import run_experiment

    return run_of_recording(run_experiment(sc), sc)


def run_of_recording(rec: Recording, sc: ScenarioIn) -> Run:
    out = Run()
    R = sc.radar.range_m
    for t in range(rec.steps):
        x, est = rec.target_true[t], rec.target_estimate[t]
        det = detections_sphere(x[0:3], rec.agent_states[t, :, 0:3], R)
        out.errors.append(float(np.linalg.norm(est[0:3] - x[0:3])) if np.all(np.isfinite(est[0:3])) else np.inf)
        out.detected_any.append(bool(det.any()))
        out.detections.append(int(det.sum()))
    out.degenerate = int(rec.meta.get("degenerate_filter_updates", 0))
    out.manoeuvre_step = manoeuvre_step(sc, rec.target_landed_step)
    return out


def run_sitl(path: str, sc: ScenarioIn) -> Run:
    """A `trackjam sitl` run's MCAP: truth and the team's fused estimate per mission step (the agents' CI chain),
    not cut at the landing as the report's recording is."""
    from companion import pipeline, schema
    from sim_bridge.recorder import read_messages

    truth: dict[int, schema.SimTruth] = {}
    ests: dict[int, dict[int, schema.Estimate]] = {}
    for key, _t, data in read_messages(path):
        try:
            msg = schema.decode_from(key, data)
        except schema.SchemaError:
            continue
        if isinstance(msg, schema.SimTruth):
            truth[msg.step] = msg
        elif isinstance(msg, schema.Estimate) and msg.sender_agent_id is not None:
            ests.setdefault(msg.step, {})[msg.sender_agent_id] = msg
    first = min(ests) if ests else 0
    out, R, landed = Run(), sc.radar.range_m, None
    fused = None
    for r, k in enumerate(k for k in sorted(truth) if k >= first):
        tr = truth[k]
        if k in ests:
            fused = pipeline.fuse({i: (np.asarray(e.mean_enu), np.asarray(e.covariance_enu))
                                   for i, e in ests[k].items()})
        x = np.asarray(tr.target_state_enu)
        pos = np.array([a.state_enu[0:3] for a in tr.agents])
        det = detections_sphere(x[0:3], pos, R) if len(pos) else np.zeros(0, bool)
        out.errors.append(float(np.linalg.norm(fused[0][0:3] - x[0:3])) if fused is not None else np.inf)
        out.detected_any.append(bool(det.any()))
        out.detections.append(int(det.sum()))
        if tr.target_landed and landed is None:
            landed = r
    out.manoeuvre_step = manoeuvre_step(sc, landed)
    return out


def run(sc: ScenarioIn, estimator: str, goal_method: str = "branches") -> Run:
    """The bench's own loop: the in-process experiment's loop with the estimator swapped (`--loop bench`)."""
    N, T, dt, K, R = len(sc.agents), sc.planner.horizon, sc.dt_s, sc.duration_steps, sc.radar.range_m
    Sigma, Q = np.diag(sc.radar.Sigma_diag), np.diag(sc.target.Q_diag)
    tmodel, amodel = sc.target_model(), sc.agent_model()
    tv, av, beh = sc.target.vehicle, sc.agent_vehicle, sc.target_behaviour
    true_goal = tb.true_goal(beh, sc.target.goal_m)
    known_goal = None if sc.target.goal_m is None else np.asarray(sc.target.goal_m, float)
    candidates = np.asarray(sc.target.goal_candidates_m, float).reshape(-1, 3)

    root = np.random.SeedSequence(sc.seed)
    target_ss, agents_ss = root.spawn(2)
    behaviour_rng = np.random.default_rng(root.spawn(1)[0])
    target_rng = np.random.default_rng(target_ss)
    children = agents_ss.spawn(N)
    radar_rngs = [np.random.default_rng(c.spawn(2)[0]) for c in children]
    filter_rngs = [np.random.default_rng(c.spawn(2)[1]) for c in children]

    main_filt = GaussianResetFilter(tmodel, Q, Sigma, R, sc.estimation.particles,
                                    Reseed() if estimator == "reseed" else None)
    believed = known_goal if known_goal is not None else (candidates[0] if len(candidates) else None)
    branches = known_goal is None and len(candidates) > 1 and goal_method == "branches"
    hyps = default_hypotheses(tmodel, Q, tv.u_max_n, with_p1=believed is not None,
                              goal_candidates=len(candidates) if branches else 1)
    n_p1 = len(candidates) if branches else int(believed is not None)
    imm = IMMFilter(hyps, Sigma, R, sc.estimation.particles)
    goal_p = np.full(len(candidates), 1.0 / max(1, len(candidates)))
    cv_model = PointMassModel(dt, 0.0, tmodel.mass)

    mu0, P0 = np.asarray(sc.target.mu0, float), np.diag(sc.target.P0_diag)
    x = sample_gaussian(mu0, P0, 1, target_rng)[0]
    S = sc.agent_states()
    belief = Belief(mu0.copy(), P0.copy(), imm.initial_probabilities())
    prev_mean = mu0.copy()
    u_pred_first = np.zeros(3)  # main: P1's first predicted control
    model_controls = np.zeros((len(hyps), 3))
    target_control, applied = np.zeros(3), np.zeros((N, 3))
    plans: list[_Plan | None] = [None] * N
    solved: list[np.ndarray | None] = [None] * N
    landing_goal, landed_step = None, None
    jam_history: list[bool] = []
    out = Run()

    for t in range(K):
        if t > 0:
            x_next = tmodel.step(x, target_control) + sample_gaussian(np.zeros(6), Q, 1, target_rng)[0]
            x = x_next if landing_goal is None else tb.on_ground(x, x_next, sc.area.min[2])
            S = amodel.step(S, applied)
        agent_pos = S[:, 0:3]
        ys = [radar.simulate(x[0:3], agent_pos[j], R, Sigma, radar_rngs[j]) for j in range(N)]

        if estimator in ("main", "reseed"):
            local = []
            for j in range(N):
                if t == 0:
                    pts = sample_gaussian(belief.mean, belief.cov, main_filt.n_particles, filter_rngs[j])
                    w, _ = normalise(log_likelihood(pts, ys[j], agent_pos[j], R, Sigma))
                    m, P = eap(pts, w)
                else:
                    r = main_filt.step(belief.mean, belief.cov, u_pred_first, ys[j], agent_pos[j], filter_rngs[j])
                    out.degenerate += int(r.degenerate)
                    out.discarded_returns += int(r.degenerate and ys[j] is not None)
                    out.reseeds += int(r.reseeded > 0)
                    m, P = r.mean, r.cov
                local.append((j + 1, m, regularise_cov(P)[0]))
            fm, fP = fuse_chain(local)
            belief = Belief(fm, fP, belief.model_probabilities)
            if known_goal is not None and sc.estimation.target_model == "p1":
                u_pred, _ = _first_control_p1(sc, fm, known_goal, sc.planner.backend)
                pred_means, _ = predict_trajectory(tmodel, fm, fP, u_pred, Q)
            else:  # pipeline.target_controls / predict_target: zero input in the filter, cv prediction
                u_pred = np.zeros((T, 3))
                pred_means, _ = predict_trajectory(cv_model, fm, fP, u_pred, 4.0 * Q)
            u_pred_first = u_pred[0]
        else:
            local4, sets = [], []
            for j in range(N):
                if t == 0:
                    r = imm.initial_update(belief, ys[j], agent_pos[j], filter_rngs[j])
                else:
                    prior_j = Belief(belief.mean, belief.cov, belief.model_probabilities, agent_sets[j])
                    r = imm.step(prior_j, model_controls, ys[j], agent_pos[j], filter_rngs[j])
                out.reseeds += int(r.reseeded > 0)
                out.degenerate += int(r.degenerate)
                out.discarded_returns += int(r.degenerate and ys[j] is not None)
                local4.append((j + 1, r.mean, regularise_cov(r.cov)[0], r.model_probabilities))
                sets.append(r.model_particles)
            agent_sets = sets
            fm, fP, fp = fuse_chain_with_models(local4)
            belief = Belief(fm, fP, fp)
            out.model_probabilities.append(fp.tolist())
            if branches:
                goal_p = goal_probabilities(imm.names, fp)
                out.goal_probabilities.append(goal_p.tolist())
            elif known_goal is None and len(candidates):
                if t > 0:
                    u_k = np.array([_first_control_p1(sc, prev_mean, g, sc.planner.backend)[0][0] for g in candidates])
                    v_k = goal_est.p1_velocities(tmodel, prev_mean, u_k)
                    ll = goal_est.goal_log_likelihood(fm[3:6], fP[3:6, 3:6], v_k, Q[3:6, 3:6])
                    goal_p = goal_est.update_goal_probabilities(goal_p, ll)
                believed, _ = goal_est.believed_goal(candidates, goal_p)
                out.goal_probabilities.append(goal_p.tolist())
            controls = np.zeros((len(hyps), T, 3))
            if branches:
                for k, g in enumerate(candidates):
                    controls[k], _ = _first_control_p1(sc, fm, g, sc.planner.backend)
            elif believed is not None:
                controls[0], _ = _first_control_p1(sc, fm, believed, sc.planner.backend)
            mix = predict_mixture(hyps, fm, fP, fp, controls)
            pred_means = mix.means
            model_controls = controls[:, 0, :]
        prev_mean = belief.mean.copy()
        target_prediction = pred_means[:, 0:3]
        agent_goal = target_prediction[-1] if sc.planner.agent_goal == "target_prediction" or known_goal is None \
            else known_goal

        new_plans: list[_Plan | None] = [None] * N
        for j in range(N):
            peers = {}
            for i in range(N):
                if i == j:
                    continue
                if i < j and new_plans[i] is not None:
                    peers[i + 1] = new_plans[i].positions  # type: ignore[union-attr]
                else:
                    prev = plans[i]
                    peers[i + 1] = (prev.shifted(dt) if prev is not None else constant_velocity_plan(S[i], T, dt)).positions
            problem = P3Problem(model=amodel, horizon=T, v_max=av.v_max_m_s, u_max=av.u_max_n, radius=R,
                                weights=sc.weights(), agent_state=S[j], goal=np.asarray(agent_goal, float),
                                target_prediction=target_prediction, peer_plans=peers,
                                obstacles=sc.obstacle_cuboids(), interference_polytope=sc.planner.interference_polytope)
            res = solve_p3(problem, backend=sc.planner.backend, time_limit=sc.planner.time_limit_s,
                           mip_gap=sc.planner.mip_gap, qp_limit=sc.planner.qp_limit or None,
                           warm_start=shifted_controls(solved[j], T))
            solved[j] = res.controls if res.usable else None
            if res.usable:
                new_plans[j] = _Plan(np.asarray(res.positions), np.asarray(res.velocities), np.asarray(res.controls))
            else:
                prev = plans[j]
                new_plans[j] = prev.shifted(dt) if prev is not None else constant_velocity_plan(S[j], T, dt)
        plans = new_plans
        applied = np.array([p.controls[0] for p in plans])  # type: ignore[union-attr]

        det = detections_sphere(x[0:3], agent_pos, R)
        jam_history.append(bool(det.any()))
        k_fs = sc.target.failsafe_jammed_steps
        if k_fs is not None and landing_goal is None and consecutive_jammed(jam_history) >= k_fs:
            landed_step, landing_goal = t, np.array([x[0], x[1], sc.area.min[2]])
        if landing_goal is None:
            u_target, _ = _first_control_p1(sc, x, tb.goal_at(beh, t, x, true_goal), sc.planner.backend)
            target_control = tb.perturb_control(beh, t, u_target[0], tv.u_max_n, behaviour_rng)
        else:
            target_control = tb.landing_control(tmodel, x, tv.u_max_n)

        out.errors.append(float(np.linalg.norm(belief.mean[0:3] - x[0:3])))
        out.estimates.append(belief.mean.tolist())
        out.detected_any.append(bool(det.any()))
        out.detections.append(int(det.sum()))
    out.manoeuvre_step = manoeuvre_step(sc, landed_step)
    return out


def summarise(r: Run, R: float) -> dict[str, float | int | None]:
    err = np.asarray(r.errors)
    first = int(np.argmax(r.detected_any)) if any(r.detected_any) else None
    after = err[first:] if first is not None else np.array([])
    lost = False
    run_len = 0
    for e in after:
        run_len = run_len + 1 if e > R else 0
        lost = lost or run_len >= LOST_STEPS
    reacq: int | None = 0  # no loss after the manoeuvre
    if r.manoeuvre_step is not None:
        over = [t for t in range(r.manoeuvre_step, len(err)) if err[t] > R]
        if over:
            t0 = over[0]
            reacq = next((t - t0 for t in range(t0 + 1, len(err) - REACQUIRED_STEPS + 1)
                          if np.all(err[t:t + REACQUIRED_STEPS] <= R)), None)
    else:
        reacq = None
    return {
        "error_after_interception_m": float(after.mean()) if after.size else None,
        "share_steps_detected": float(np.mean(r.detected_any)),
        "detections_per_step": float(np.mean(r.detections)),
        "reacquire_steps": reacq, "lost": int(lost), "reseed_updates": r.reseeds, "degenerate_updates": r.degenerate,
        "discarded_returns": r.discarded_returns,
        "manoeuvre_step": r.manoeuvre_step,
    }


def _seeds(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(s) for s in text.split(",")]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario")
    ap.add_argument("--seeds", default="0-9")
    ap.add_argument("--filter", default="main,imm")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--json", default=None)
    ap.add_argument("--loop", choices=("bench", "step"), default="bench",
                    help="step: the real step machines (`trackjam experiment`); --filter then names configs: "
                         "paper (motion_models=[p1], reseed off) and robust (the scenario's [estimation])")
    ap.add_argument("--sitl", default=None, metavar="MCAP", help="summarise one `trackjam sitl` run's recording")
    ap.add_argument("--goal", choices=("branches", "velocity"), default="branches",
                    help="unknown goal: one p1 hypothesis per candidate, or the velocity likelihood (goal.py)")
    a = ap.parse_args(argv)
    raw = read_toml(a.scenario)
    results: dict[str, list[dict[str, float | int | None]]] = {}
    if a.sitl:
        sc = scenario_from_dict(apply_overrides(raw, a.set), a.scenario)
        results["sitl"] = [summarise(run_sitl(a.sitl, sc), sc.radar.range_m)]
    for est in [] if a.sitl else a.filter.split(","):
        results[est] = []
        for seed in _seeds(a.seeds):
            extra = PAPER_SETS if a.loop == "step" and est == "paper" else []
            sc = scenario_from_dict(apply_overrides(raw, [*a.set, *extra, f"seed={seed}"]), a.scenario)
            r = run_step(sc) if a.loop == "step" else run(sc, est, a.goal)
            results[est].append(summarise(r, sc.radar.range_m))
    for est, rows in results.items():
        def col(k: str) -> list[float]:
            return [float(r[k]) for r in rows if r[k] is not None]  # type: ignore[arg-type]
        e, re_ = col("error_after_interception_m"), col("reacquire_steps")
        print(f"{a.scenario} {est}: error after interception {np.mean(e):.1f} ± {np.std(e):.1f} m "
              f"(median {np.median(e):.1f}); steps detected {np.mean(col('share_steps_detected')):.2f}; "
              f"detections/step {np.mean(col('detections_per_step')):.2f}; "
              f"re-acquire {np.mean(re_) if re_ else float('nan'):.1f} steps ({len(rows) - len(re_)} never); "
              f"lost {int(sum(col('lost')))}/{len(rows)}; reseed updates {int(sum(col('reseed_updates')))}; "
              f"degenerate {int(sum(col('degenerate_updates')))}, of them with a detection "
              f"{int(sum(col('discarded_returns')))}")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(results, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
