"""Problem P1: the target's own MPC to its goal, avoiding obstacles (eqs. mission_objective, P1_1–P1_7).

    min ‖H x_{t+T} − G_o‖² + λ Σ_{τ=1}^{T−1} ‖u_τ − u_{τ−1}‖²

The simulated target flies it; the agents solve it too, at the fused
estimate, to predict the target's controls (docs/architecture.md, "Target motion model").
Without obstacles it is a convex QP (strictly convex for λ > 0: a unique optimum).
"""
from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.core.geometry import Cuboid
from companion.core.models import PointMassModel
from companion.core.planning import verify
from companion.core.planning.backends import get_backend
from companion.core.planning.disjunctions import DEFAULT_MARGIN_M, penalise_inside
from companion.core.planning.miqp import MIQP, MIQPBuilder
from companion.core.planning.result import PlanResult
from companion.core.planning.trajectory import InfeasibleBounds, TrajectoryVars, add_trajectory

Array = NDArray[np.float64]


@dataclass(frozen=True)
class P1Problem:
    model: PointMassModel
    horizon: int
    v_max: float
    u_max: float
    smoothing: float  # λ
    state: Array  # (6,)
    goal: Array  # (3,) centroid G_o of the goal region
    obstacles: Sequence[Cuboid] = ()
    margin: float = DEFAULT_MARGIN_M

    def __post_init__(self) -> None:
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        for k in ("v_max", "u_max", "margin"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{k} must be positive and finite, got {v}")
        if not (np.isfinite(self.smoothing) and self.smoothing >= 0):
            raise ValueError(f"smoothing must be finite and non-negative, got {self.smoothing}")
        for name, arr, shape in (("state", self.state, (6,)), ("goal", self.goal, (3,))):
            a = np.asarray(arr, float)
            if a.shape != shape or not np.all(np.isfinite(a)):
                raise ValueError(f"{name} must be a finite array of shape {shape}")


def build_p1(problem: P1Problem) -> tuple[MIQP, TrajectoryVars]:
    b = MIQPBuilder()
    T = problem.horizon
    traj = add_trajectory(b, "x", problem.model, problem.state, T, problem.v_max, problem.u_max)
    for tau in range(T):
        for o, obstacle in enumerate(problem.obstacles):
            A, B = obstacle.halfspaces()
            penalise_inside(b, f"obs{tau}.{o}", traj.position(tau), A, B, problem.margin, hard=True)
    b.add_squared_distance_cost(traj.states[T - 1, 0:3], problem.goal, 1.0)
    if problem.smoothing > 0:
        for tau in range(1, T):
            b.add_squared_difference_cost(traj.controls[tau], traj.controls[tau - 1], problem.smoothing)
    return b.build(), traj


def solve_p1(
    problem: P1Problem, backend: str = "scip", time_limit: float | None = None, mip_gap: float = 1e-9
) -> PlanResult:
    """Build, solve and verify P1; `controls` of the result are u_t..u_{t+T−1}.

    A backend marked `structured` ("bnb") solves P1 as a QP in the controls with the
    obstacle disjunctions branched exactly (`p1_structured`); others solve the MIQP.
    """
    if getattr(get_backend(backend), "structured", False):
        from companion.core.planning.p1_structured import solve_p1_bnb

        return solve_p1_bnb(problem, time_limit=time_limit)
    t0 = time.perf_counter()
    try:
        miqp, traj = build_p1(problem)
    except InfeasibleBounds as exc:
        return PlanResult("infeasible", None, None, None, None, None, None, time.perf_counter() - t0, None, backend, str(exc))
    out = get_backend(backend).solve(miqp, time_limit=time_limit, mip_gap=mip_gap)
    elapsed = time.perf_counter() - t0
    if out.x is None:
        return PlanResult(out.status, None, None, None, None, None, None, elapsed, out.gap, out.backend, out.message, miqp.n_binary)
    pos, vel, ctl = traj.decode(out.x)
    problems = verify.check_trajectory(problem.model, problem.state, pos, vel, ctl, problem.v_max, problem.u_max,
                                       problem.obstacles, problem.margin)
    if problems:
        return PlanResult("error", out.objective, None, None, None, None, None, elapsed, out.gap, out.backend,
                          "plan failed verification: " + "; ".join(problems), miqp.n_binary)
    zeros = np.zeros(problem.horizon, dtype=int)
    return PlanResult(out.status, out.objective, pos, vel, ctl, zeros, zeros, elapsed, out.gap, out.backend,
                      out.message, miqp.n_binary)
