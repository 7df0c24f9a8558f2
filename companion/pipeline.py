"""One agent's planning step as pure functions (docs/architecture.md, "One planning step").

estimate → fuse → predict → plan, arrays in and arrays out. The step machine
(`companion.step`) calls these; the companion service and the in-process
experiment runner both drive that machine, so a SITL run and an experiment
differ only in transport and vehicles. The two solves (P1 at the fused estimate,
P3) are requests (`P1Request`, `P3Request`) that the driver runs with `solve`:
in the solver process on a drone, inline in process.
"""
from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from companion import defaults as D
from companion.core.estimation.fusion import fuse_chain, fuse_chain_with_models
from companion.core.estimation.imm import (IMMFilter, MixturePrediction, MotionHypothesis,
                                           default_hypotheses, floor_probabilities, predict_mixture)
from companion.core.estimation.particle_filter import (Covered, FilterResult, GaussianResetFilter, Reseed, eap,
                                                        log_likelihood, normalise, sample_gaussian)
from companion.core.estimation.prediction import predict_trajectory
from companion.core.geometry import Cuboid
from companion.core.models import PointMassModel
from companion.core.planning.envelope import DEFAULT_ENVELOPE, Envelope
from companion.core.planning.p1 import P1Problem, solve_p1
from companion.core.planning.p3 import P3Problem, Weights, solve_p3
from companion.core.planning.result import PlanResult

Array = NDArray[np.float64]
log = logging.getLogger(__name__)

#: smallest eigenvalue kept in a local covariance before fusion (m², (m/s)²): with few
#: effective particles the EAP covariance is near-singular and eq. fusion1 inverts it
COV_FLOOR = 1e-4
#: the target's P1 as the agents predict it: the exact structured P1 (`p1_structured`, ~1 ms; SCIP takes
#: 25–500 ms for the same optimum, to 1.7e-7 on 24 seeded instances)
P1_BACKEND = "bnb"


@dataclass(frozen=True)
class TargetModel:
    """What the agents assume of the target: its dynamics, bounds, goal and noise (P1 inputs)."""

    model: PointMassModel
    v_max: float
    u_max: float
    smoothing: float
    Q: Array
    goal: Array | None  # None: goal unknown -> near-constant-velocity model
    obstacles: Sequence[Cuboid] = ()
    #: `[estimation] target_model`: "p1" (the paper's Γu terms, docs/architecture.md "Target motion model") or
    #: "zero_input" (u = 0 with the drag and Q of the model: the paper's eq. state_prediction without Γu, an ablation)
    motion: Literal["p1", "zero_input"] = "p1"
    #: `target.goal_candidates_m`: candidate goals when `goal` is None (one P1 hypothesis each)
    goal_candidates: Sequence[Array] = ()


@dataclass(frozen=True)
class PlannerSettings:
    model: PointMassModel
    horizon: int
    v_max: float
    u_max: float
    radius: float
    weights: Weights
    agent_goal: str = "target_prediction"  # or "target_goal"
    interference_polytope: str = "inscribed"
    backend: str = "scip"
    mip_gap: float = 1e-4
    obstacles: Sequence[Cuboid] = ()
    qp_limit: int = 0  # P3 work budget in node QPs (0: none), `[planner] qp_limit`
    area_lo: Sequence[float] | None = None  # area box of planned positions, z: floor (docs/planner.md)
    area_hi: Sequence[float] | None = None
    min_separation_m: float = 5.0  # `[planner] min_separation_m`
    obstacle_inflation_m: float = 1.5  # `[planner] vehicle_radius_m + obstacle_margin_m`
    envelope: Envelope | None = DEFAULT_ENVELOPE  # `[airframe]` in every plan (`MissionIn.planner_settings`)
    tie_break: float = D.TIE_BREAK  # `[planner] tie_break`


def floor_cov(cov: Array) -> tuple[Array, bool]:
    """Symmetrise and clip eigenvalues to COV_FLOOR; True when the clipping changed something.

    With few effective particles (one particle takes almost all the weight after a
    sharp measurement) the EAP covariance is near-singular and eq. fusion1 inverts it.
    """
    c = 0.5 * (np.asarray(cov, float) + np.asarray(cov, float).T)
    w, v = np.linalg.eigh(c)
    if w.min() >= COV_FLOOR:
        return c, False
    return (v * np.maximum(w, COV_FLOOR)) @ v.T, True


def regularise_cov(cov: Array) -> Array:
    return floor_cov(cov)[0]


def local_estimate(
    filt: GaussianResetFilter, prior_mean: Array, prior_cov: Array, predicted_control: Array,
    measurement: Array | None, agent_pos: Array, rng: np.random.Generator,
    Sigma: Array | None = None, covered: Covered | None = None,
) -> FilterResult:
    """Step 3: the particle filter from the last fused Gaussian (a field radar: its return's Σ, the volume it covered)."""
    return filt.step(prior_mean, prior_cov, predicted_control, measurement, agent_pos, rng, Sigma, covered)


def initial_estimate(
    filt: GaussianResetFilter, prior_mean: Array, prior_cov: Array, measurement: Array | None, agent_pos: Array,
    rng: np.random.Generator, Sigma: Array | None = None, covered: Covered | None = None,
) -> FilterResult:
    """Step 3 at the first tracking step: the prior N(μ0, P0) already holds for x at this time (the mission's
    `start_s`), so the filter weights samples of it without a transition (eq. particle_filter, update only)."""
    particles = sample_gaussian(prior_mean, prior_cov, filt.n_particles, rng)
    w, degenerate = normalise(log_likelihood(particles, measurement, agent_pos, filt.radius,
                                             filt.Sigma if Sigma is None else Sigma, covered))
    mean, cov = eap(particles, w)
    return FilterResult(mean, cov, particles, degenerate, float(1.0 / np.sum(w**2)), measurement is not None)


def motion_hypotheses(tm: TargetModel, kinds: Sequence[str]) -> tuple[MotionHypothesis, ...] | None:
    """`[estimation] motion_models` as the IMM's hypotheses; None for the paper's single P1 model.

    The single-model path (the paper's filter and eq. state_prediction) is kept for ["p1"] unless the goal
    is unknown and candidates are given: then the p1 hypothesis becomes one per candidate ("p1:k"). A p1
    hypothesis with neither a goal nor candidates is dropped (there is nothing to fly P1 toward).
    """
    kinds = tuple(kinds)
    unknown = tm.goal is None
    if kinds == ("p1",) and not (unknown and tm.goal_candidates):
        return None
    with_p1 = "p1" in kinds and (not unknown or bool(tm.goal_candidates))
    hyps = default_hypotheses(tm.model, tm.Q, tm.u_max, with_p1=with_p1,
                              goal_candidates=len(tm.goal_candidates) if unknown else 1)
    out = tuple(h for h in hyps if h.kind in kinds)
    if not out:  # only p1 asked for, and no goal at all
        out = tuple(h for h in hyps if h.kind == "cv")
    return out


def branch_goals(tm: TargetModel, hypotheses: Sequence[MotionHypothesis]) -> tuple[Array, ...]:
    """The goal of each p1 hypothesis, in hypothesis order: candidate k for "p1:k", the believed goal (an operator's
    `set_goal` included) for "p1"."""
    goals = []
    for h in hypotheses:
        if h.name.startswith("p1:"):
            goals.append(np.asarray(tm.goal_candidates[int(h.name.split(":")[1])], float))
        elif h.name == "p1":  # the believed goal, or the only candidate
            if tm.goal is None and not tm.goal_candidates:
                raise ValueError("a p1 hypothesis needs target.goal_m or target.goal_candidates_m")
            goals.append(np.asarray(tm.goal if tm.goal is not None else tm.goal_candidates[0], float))
    return tuple(goals)


def imm_filter(hypotheses: Sequence[MotionHypothesis], Sigma: Array, radius: float, n_particles: int,
               reseed: bool) -> IMMFilter:
    return IMMFilter(tuple(hypotheses), np.asarray(Sigma, float), radius, n_particles,
                     reseed=Reseed() if reseed else None)


def single_filter(tm: TargetModel, Sigma: Array, radius: float, n_particles: int, reseed: bool) -> GaussianResetFilter:
    """The paper's filter (docs/architecture.md, step 3), with the re-seeding of a far return when `reseed`."""
    return GaussianResetFilter(tm.model, tm.Q, np.asarray(Sigma, float), radius, n_particles,
                               Reseed() if reseed else None)


def probabilities_of(names: Sequence[str], given: Mapping[str, float] | None, fallback: Array) -> Array:
    """An estimate's `model_probabilities` as the filter's vector (names order); `fallback` when it has none.

    A name the message lacks gets 0, then every entry is floored (`floor_probabilities`), so a peer
    flying fewer hypotheses cannot veto one.
    """
    if given is None:
        return np.asarray(fallback, float)
    v = np.array([float(given.get(n, 0.0)) for n in names])  # type: ignore[call-overload]
    if v.sum() <= 0:
        return np.asarray(fallback, float)
    return floor_probabilities(v / v.sum())


def fuse_with_models(estimates: Mapping[int, tuple[Array, Array, Array]]) -> tuple[Array, Array, Array]:
    """Step 4 with the IMM: covariance intersection in agent-id order, the model probabilities pooled with the
    same ω (`fuse_chain_with_models`)."""
    return fuse_chain_with_models([(i, np.asarray(m, float), regularise_cov(P), np.asarray(p, float))
                                   for i, (m, P, p) in estimates.items()])


def mixture_prediction(hypotheses: Sequence[MotionHypothesis], mean: Array, cov: Array, probabilities: Array,
                       p1_controls: Array) -> tuple[MixturePrediction, Array]:
    """Step 5 with the IMM: the mixture's eq. state_prediction (`predict_mixture`); also each hypothesis'
    first input, the next filter step's transition.

    `p1_controls` (K, T, 3): P1's controls toward each p1 hypothesis' goal (`branch_goals` order); every other
    hypothesis has u = 0 (a land hypothesis computes its own feedback).
    """
    M = len(hypotheses)
    pc = np.asarray(p1_controls, float)
    controls = np.zeros((M, pc.shape[1] if pc.ndim == 3 else 1, 3))
    k = 0
    for m, h in enumerate(hypotheses):
        if h.kind == "p1":
            controls[m] = pc[k]
            k += 1
    return predict_mixture(hypotheses, mean, cov, probabilities, controls), controls[:, 0, :]


def fuse(estimates: Mapping[int, tuple[Array, Array]]) -> tuple[Array, Array]:
    """Step 4: covariance intersection in agent-id order over whatever estimates arrived."""
    return fuse_chain([(i, np.asarray(m, float), regularise_cov(P)) for i, (m, P) in estimates.items()])


def target_controls(tm: TargetModel, mean: Array, horizon: int, time_limit: float | None = None) -> tuple[Array, str]:
    """The target's predicted controls u_t..u_{t+T-1}: P1 at the fused estimate toward its goal.

    Returns (controls, model) with model "p1"; "zero_input" when the mission asks for the
    zero-input ablation; or "cv" (near-constant velocity, see `predict_target`) when the goal
    is unknown or P1 has no usable plan.
    """
    if tm.motion == "zero_input":
        return np.zeros((horizon, 3)), "zero_input"
    if tm.goal is None:
        return np.zeros((horizon, 3)), "cv"
    s = np.asarray(mean, float).copy()
    s[3:6] = np.clip(s[3:6], -tm.v_max, tm.v_max)  # an estimate may carry a speed no plan can bring back
    res = solve_p1(P1Problem(tm.model, horizon, tm.v_max, tm.u_max, tm.smoothing, s, np.asarray(tm.goal, float),
                             tm.obstacles), backend=P1_BACKEND, time_limit=time_limit, mip_gap=1e-6)
    if not res.usable or res.controls is None:
        log.warning("P1 at the estimate: %s (%s); zero-input prediction", res.status, res.message)
        return np.zeros((horizon, 3)), "cv"
    return np.asarray(res.controls, float), "p1"


def predict_target(tm: TargetModel, mean: Array, cov: Array, controls: Array, model_used: str) -> tuple[Array, Array]:
    """Step 5: predicted target means (T, 6) and covariances over the horizon (eq. state_prediction).

    Two zero-input variants, on purpose: "cv" is the fallback when the target's goal is unknown
    (docs/architecture.md "Target motion model"): a target that keeps its speed, so the drag goes and Q
    is inflated 4x for the unmodelled manoeuvres; "zero_input" is the paper's prediction with
    u = 0 in the model as it is (drag and Q kept), the ablation that loses the target.
    """
    if model_used == "cv":
        cv = PointMassModel(tm.model.dt, 0.0, tm.model.mass)
        return predict_trajectory(cv, mean, cov, np.zeros_like(controls), 4.0 * tm.Q)
    return predict_trajectory(tm.model, mean, cov, controls, tm.Q)


def p3_problem(ps: PlannerSettings, own_state: Array, target_prediction: Array, target_goal: Array | None,
               peer_plans: Mapping[int, Array]) -> P3Problem:
    """The P3 instance (eq. mi, P3_1–P3_11, with the hard constraints and envelope) that `plan` solves: the one
    place it is built, so a recorded instance (`record_p3`) is exactly the solved one."""
    goal = target_prediction[-1] if ps.agent_goal == "target_prediction" or target_goal is None else target_goal
    return P3Problem(
        model=ps.model, horizon=ps.horizon, v_max=ps.v_max, u_max=ps.u_max, radius=ps.radius, weights=ps.weights,
        agent_state=np.asarray(own_state, float), goal=np.asarray(goal, float),
        target_prediction=np.asarray(target_prediction, float), peer_plans=dict(peer_plans),
        obstacles=ps.obstacles, interference_polytope=ps.interference_polytope,
        area_lo=None if ps.area_lo is None else np.asarray(ps.area_lo, float),
        area_hi=None if ps.area_hi is None else np.asarray(ps.area_hi, float),
        min_separation_m=ps.min_separation_m, obstacle_inflation_m=ps.obstacle_inflation_m, envelope=ps.envelope,
        tie_break=ps.tie_break,
    )


def plan(
    ps: PlannerSettings, own_state: Array, target_prediction: Array, target_goal: Array | None,
    peer_plans: Mapping[int, Array], time_limit: float | None, warm_start: Array | None = None,
) -> PlanResult:
    """Step 6: P3 for this agent given the peers' latest or predicted plans.

    `warm_start`: the last plan's controls shifted one step (`shifted_controls`), a first
    incumbent for the exact branch-and-bound; it never changes the optimal value. `ps.qp_limit`
    is the per-solve work budget (node QPs) after which the incumbent is flown.
    """
    problem = p3_problem(ps, own_state, target_prediction, target_goal, peer_plans)
    return solve_p3(problem, backend=ps.backend, time_limit=time_limit, mip_gap=ps.mip_gap, warm_start=warm_start,
                    qp_limit=ps.qp_limit or None)


def shifted_controls(controls: Array | None, horizon: int) -> Array | None:
    """The last plan's controls v_{t+1..t+T−1} with the final one repeated: this step's warm start."""
    if controls is None:
        return None
    c = np.asarray(controls, float)
    if c.shape != (horizon, 3):
        return None
    return np.vstack([c[1:], c[-1:]])


@dataclass(frozen=True)
class P1Request:
    """Solve P1 at the fused estimate (step 5): `solve` answers (controls (T, 3), model used)."""

    tm: TargetModel
    mean: Array
    horizon: int
    time_limit_s: float | None


@dataclass(frozen=True)
class P1GoalsRequest:
    """Solve P1 at the fused estimate toward each of `goals` (the IMM's p1 hypotheses): `solve` answers
    (controls (K, T, 3), model used per goal: "p1", or "cv" where P1 had no usable plan)."""

    tm: TargetModel
    mean: Array
    goals: tuple[Array, ...]
    horizon: int
    time_limit_s: float | None


def goals_controls(r: P1GoalsRequest) -> tuple[Array, tuple[str, ...]]:
    if not r.goals:
        return np.zeros((0, r.horizon, 3)), ()
    out = [target_controls(replace(r.tm, goal=np.asarray(g, float), motion="p1"), r.mean, r.horizon, r.time_limit_s)
           for g in r.goals]
    return np.stack([c for c, _ in out]), tuple(m for _, m in out)


@dataclass(frozen=True)
class P3Request:
    """Solve P3 for one agent (step 6): `solve` answers a `P3Outcome`."""

    ps: PlannerSettings
    own_state: Array
    target_prediction: Array
    target_goal: Array | None
    peer_plans: Mapping[int, Array]
    time_limit_s: float | None
    warm_start: Array | None = None


SolveRequest = P1Request | P1GoalsRequest | P3Request


@dataclass(frozen=True)
class P3Outcome:
    """What the step needs of a P3 solve (the one place that reads `PlanResult`): a usable plan or why not."""

    usable: bool
    status: str
    message: str
    solve_time_s: float
    objective: float | None = None
    positions: Array | None = None  # (T, 3) t+1..t+T
    velocities: Array | None = None  # (T, 3)
    controls: Array | None = None  # (T, 3) v_t..v_{t+T-1}

    @classmethod
    def of(cls, r: PlanResult) -> "P3Outcome":
        if not r.usable or r.positions is None or r.velocities is None or r.controls is None:
            return cls(False, r.status, r.message, float(r.solve_time_s))
        return cls(True, r.status, r.message, float(r.solve_time_s), r.objective, np.asarray(r.positions, float),
                   np.asarray(r.velocities, float), np.asarray(r.controls, float))


def solve(request: SolveRequest) -> tuple[Array, str] | tuple[Array, tuple[str, ...]] | P3Outcome:
    """Run one solve request (pure, picklable: the companion runs it in its solver process)."""
    if isinstance(request, P1Request):
        return target_controls(request.tm, request.mean, request.horizon, request.time_limit_s)
    if isinstance(request, P1GoalsRequest):
        return goals_controls(request)
    return P3Outcome.of(plan(request.ps, request.own_state, request.target_prediction, request.target_goal,
                             request.peer_plans, request.time_limit_s, request.warm_start))
