"""Problem P3: one agent's distributed tracking-and-jamming MPC (eqs. mi, P3_1–P3_11).

    min  −w1 Σ_{τ=0}^{T−2} b̃_τ + w2 Σ_{τ=0}^{T−2} Σ_{i≠j} κ̃_{τ,i} + w3 ‖p_{t+T} − G‖²

subject to the agent dynamics, detection of the predicted target x̂ through the
12 faces of the dodecahedron D around the agent, interference with every peer's
(latest or predicted) plan, obstacle avoidance at every step, and elementwise
speed and input bounds.

Binaries at τ = T−1 carry no cost in eq. mi, so they are left out; binaries
whose polytope is out of reach of the agent at that step are fixed (see
`disjunctions`). Neither changes the optimum.
"""
from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from companion.core.geometry import Cuboid, circumscribing_dodecahedron_halfspaces, dodecahedron_halfspaces
from companion.core.models import PointMassModel
from companion.core.planning.backends import DEFAULT_BACKEND, get_backend
from companion.core.planning.disjunctions import DEFAULT_MARGIN_M, Affine3, penalise_inside, reward_inside
from companion.core.planning.miqp import MIQP, MIQPBuilder
from companion.core.planning.result import PlanResult
from companion.core.planning.trajectory import InfeasibleBounds, TrajectoryVars, add_trajectory
from companion.core.planning import verify

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Weights:
    w1: float = 1.0  # detection-and-jamming reward
    w2: float = 1.0  # interference penalty
    w3: float = 1.0  # terminal distance to the goal

    def __post_init__(self) -> None:
        for k in ("w1", "w2", "w3"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"weight {k} must be finite and non-negative, got {v}")


@dataclass(frozen=True)
class P3Problem:
    """One agent's P3 instance in the mission ENU frame; rows of arrays are steps t+1..t+T."""

    model: PointMassModel
    horizon: int
    v_max: float
    u_max: float
    radius: float
    weights: Weights
    agent_state: Array  # (6,)
    goal: Array  # (3,)
    target_prediction: Array  # (T, 3)
    peer_plans: Mapping[int, Array] = field(default_factory=dict)  # id -> (T, 3)
    obstacles: Sequence[Cuboid] = ()
    margin: float = DEFAULT_MARGIN_M
    interference_polytope: str = "inscribed"  # "inscribed" (paper) or "circumscribed" (keep-out)

    def __post_init__(self) -> None:
        T = self.horizon
        if T < 1:
            raise ValueError(f"horizon must be >= 1, got {T}")
        for k in ("v_max", "u_max", "radius", "margin"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{k} must be positive and finite, got {v}")
        _check_array("agent_state", self.agent_state, (6,))
        _check_array("goal", self.goal, (3,))
        _check_array("target_prediction", self.target_prediction, (T, 3))
        for pid, plan in self.peer_plans.items():
            _check_array(f"peer_plans.{pid}", plan, (T, 3))
        if self.interference_polytope not in ("inscribed", "circumscribed"):
            raise ValueError(f"interference_polytope must be 'inscribed' or 'circumscribed', got {self.interference_polytope!r}")

    def detection_polytope(self) -> tuple[Array, Array]:
        return dodecahedron_halfspaces(self.radius)

    def keepout_polytope(self) -> tuple[Array, Array]:
        if self.interference_polytope == "circumscribed":
            return circumscribing_dodecahedron_halfspaces(self.radius)
        return dodecahedron_halfspaces(self.radius)


def _check_array(name: str, a: Array, shape: tuple[int, ...]) -> None:
    arr = np.asarray(a, dtype=float)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")


@dataclass(frozen=True)
class P3Layout:
    traj: TrajectoryVars
    detection: dict[int, int]  # τ -> index of b̃_τ (absent: out of reach)
    interference: dict[tuple[int, int], int]  # (τ, peer id) -> index of κ̃


def build_p3(problem: P3Problem) -> tuple[MIQP, P3Layout]:
    """Formulate P3 as a solver-neutral MIQP; raises InfeasibleBounds if no plan can meet the speed bound."""
    b = MIQPBuilder()
    T = problem.horizon
    w = problem.weights
    traj = add_trajectory(b, "s", problem.model, problem.agent_state, T, problem.v_max, problem.u_max)
    D, C = problem.detection_polytope()
    K, KC = problem.keepout_polytope()
    detection: dict[int, int] = {}
    interference: dict[tuple[int, int], int] = {}
    for tau in range(T - 1):
        p = traj.position(tau)
        if w.w1 > 0:
            # target x̂ inside D around the agent: D (x̂ − p) ≤ C
            expr = Affine3(((p.terms[0][0], -1.0),), np.asarray(problem.target_prediction[tau], float))
            bt = reward_inside(b, f"det{tau}", expr, D, C, problem.margin)
            if bt is not None:
                detection[tau] = bt
                b.add_linear_cost(bt, -w.w1)
        if w.w2 > 0:
            for pid in sorted(problem.peer_plans):
                other = np.asarray(problem.peer_plans[pid][tau], float)
                expr = Affine3(((p.terms[0][0], -1.0),), other)
                kt = penalise_inside(b, f"int{tau}.{pid}", expr, K, KC, problem.margin)
                if kt is not None:
                    interference[(tau, pid)] = kt
                    b.add_linear_cost(kt, w.w2)
    for tau in range(T):
        for o, obstacle in enumerate(problem.obstacles):
            A, B = obstacle.halfspaces()
            penalise_inside(b, f"obs{tau}.{o}", traj.position(tau), A, B, problem.margin, hard=True)
    if w.w3 > 0:
        b.add_squared_distance_cost(traj.states[T - 1, 0:3], problem.goal, w.w3)
    return b.build(), P3Layout(traj, detection, interference)


def count_events(problem: P3Problem, positions: Array) -> tuple[NDArray[np.int_], NDArray[np.int_]]:
    """Detections (target strictly inside D) and interference counts (peers strictly inside the keep-out polytope) per step."""
    D, C = problem.detection_polytope()
    K, KC = problem.keepout_polytope()
    det = (np.max((problem.target_prediction - positions) @ D.T - C, axis=1) < 0).astype(int)
    inter = np.zeros(problem.horizon, dtype=int)
    for plan in problem.peer_plans.values():
        inter += (np.max((np.asarray(plan) - positions) @ K.T - KC, axis=1) < 0).astype(int)
    return det, inter


def solve_p3(
    problem: P3Problem, backend: str = DEFAULT_BACKEND, time_limit: float | None = None, mip_gap: float = 1e-9,
    warm_start: NDArray[np.float64] | None = None, qp_limit: int | None = None,
) -> PlanResult:
    """Build, solve and verify P3. A plan that fails verification comes back as status "error".

    A backend marked `structured` (the branch-and-bound "bnb") solves P3 from its
    structure rather than from the generic MIQP; it takes `warm_start` controls (T, 3)
    as a first incumbent and `qp_limit`, a deterministic budget of node QPs (other backends ignore both).
    """
    if getattr(get_backend(backend), "structured", False):
        from companion.core.planning.p3_structured import solve_p3_bnb

        return solve_p3_bnb(problem, time_limit=time_limit, warm_start=warm_start, qp_limit=qp_limit)
    t0 = time.perf_counter()
    try:
        miqp, layout = build_p3(problem)
    except InfeasibleBounds as exc:
        return PlanResult("infeasible", None, None, None, None, None, None, time.perf_counter() - t0, None, backend, str(exc))
    out = get_backend(backend).solve(miqp, time_limit=time_limit, mip_gap=mip_gap)
    elapsed = time.perf_counter() - t0
    if out.x is None:
        return PlanResult(out.status, None, None, None, None, None, None, elapsed, out.gap, out.backend, out.message, miqp.n_binary)
    positions, velocities, controls = layout.traj.decode(out.x)
    problems = verify.check_trajectory(
        problem.model, problem.agent_state, positions, velocities, controls, problem.v_max, problem.u_max,
        problem.obstacles, problem.margin,
    )
    problems += verify.check_indicators(problem, layout, out.x, positions)
    if problems:
        return PlanResult("error", out.objective, None, None, None, None, None, elapsed, out.gap, out.backend,
                          "plan failed verification: " + "; ".join(problems), miqp.n_binary)
    det, inter = count_events(problem, positions)
    return PlanResult(out.status, out.objective, positions, velocities, controls, det, inter, elapsed, out.gap,
                      out.backend, out.message, miqp.n_binary)
