"""Problem P1: the target's own MPC to its goal, avoiding obstacles (eqs. mission_objective, P1_1–P1_7).

    min ‖H x_{t+T} − G_o‖² + λ Σ_{τ=1}^{T−1} ‖u_τ − u_{τ−1}‖²

The simulated target flies it; the agents solve it too, at the fused
estimate, to predict the target's controls (docs/architecture.md, "Target motion model").
Without obstacles it is a convex QP (strictly convex for λ > 0: a unique optimum).

Two generic forms of the same problem: the big-M MIQP (`build_p1`, for SCIP and Gurobi)
and the disjunctive QP in the controls (`p1_disjunctive`, for the structured `bnb`):

    min ‖a_T + G_T U − G_o‖² + λ Σ_{τ=1}^{T−1} ‖u_τ − u_{τ−1}‖²,  |u| ≤ u_max,  |c + V U| ≤ v_max

plus, per obstacle ψ (inflated) and segment whose cuboid the reachable boxes meet, the disjunction
"both ends outside through face l" (A_l p ≥ B_l + ε, the MIQP's margin), and the area box (`hard`). With no obstacle in reach
the search is one convex QP; with λ > 0 its optimum is unique and equals SCIP's on the MIQP.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from companion.core.geometry import Cuboid
from companion.core.models import PointMassModel
from companion.core.planning import hard, verify
from companion.core.planning.backends import DEFAULT_BACKEND
from companion.core.planning.condensed import position_maps, speed_rows
from companion.core.planning.dispatch import solve
from companion.core.planning.disjunctions import DEFAULT_MARGIN_M, reachable_position_box
from companion.core.planning.disjunctive import ClaimKey, DisjunctiveQP, slack_form
from companion.core.planning.hard import DEFAULT_OBSTACLE_INFLATION_M, HardSet, check_hard_fields, hard_set
from companion.core.planning.miqp import MIQP, MIQPBuilder, MIQPLayout
from companion.core.planning.result import PlanResult
from companion.core.planning.trajectory import TrajectoryVars, add_trajectory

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
    #: area box of every planned position (ENU m; z: floor and ceiling); None: unbounded
    area_lo: Array | None = None
    area_hi: Array | None = None
    #: obstacles grown by this (vehicle radius + tracking margin) and cleared along each segment
    obstacle_inflation_m: float = DEFAULT_OBSTACLE_INFLATION_M
    #: obstacles cleared along every segment; False: at the steps only, as the paper (eqs. P1_2–P1_3, P3_6–P3_7)
    obstacle_segments: bool = True
    #: every hard constraint loosened by this (m): the recovery plan's second stage
    relax_m: float = 0.0

    def __post_init__(self) -> None:
        check_hard_fields(self)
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

    @property
    def initial_state(self) -> Array:
        return np.asarray(self.state, float)

    def obstacle_halfspaces(self) -> list[tuple[Array, Array]]:
        """The obstacles as planned: inflated by `obstacle_inflation_m`, loosened by `relax_m`."""
        return self.hard().halfspaces

    def hard(self) -> HardSet:
        return hard_set(self.state, self.obstacles, self.obstacle_inflation_m, self.relax_m, self.area_lo, self.area_hi,
                        segments=self.obstacle_segments)

    def relaxed(self, relax_m: float) -> "P1Problem":
        return replace(self, relax_m=float(relax_m))

    @property
    def hard_rows(self) -> int:
        return 3 * self.horizon if self.area_lo is not None and self.area_hi is not None else 0

    def recovery_form(self) -> DisjunctiveQP:
        """`disjunctive.slack_form` of the hard constraints: least violation s* any plan must accept."""
        return slack_form(p1_disjunctive(self, prune=False), relaxable_rows=self.hard_rows)

    def miqp_form(self) -> tuple[MIQP, MIQPLayout]:
        miqp, traj = build_p1(self)
        return miqp, MIQPLayout(traj.states, traj.controls)

    def disjunctive_form(self) -> DisjunctiveQP:
        return p1_disjunctive(self)

    def score(self, positions: Array, controls: Array) -> float:
        """The P1 objective of a plan (eq. mission_objective)."""
        return float(np.sum((positions[-1] - self.goal) ** 2)) + \
            self.smoothing * float(np.sum(np.diff(controls, axis=0) ** 2))

    def check(self, positions: Array, controls: Array, claims: Mapping[ClaimKey, float],
              objective: float | None) -> list[str]:
        """Obstacles at every step and the objective against the plan's score (P1 has no cost claims)."""
        return hard.check(self.hard(), positions, self.margin) + \
            verify.check_objective(objective, self.score(positions, controls))

    def events(self, positions: Array) -> tuple[NDArray[np.int_], NDArray[np.int_]]:
        zeros = np.zeros(self.horizon, dtype=int)  # P1 has no detections or peers
        return zeros, zeros


def build_p1(problem: P1Problem) -> tuple[MIQP, TrajectoryVars]:
    """P1 as a big-M MIQP; raises trajectory.InfeasibleBounds if no plan can meet the speed bound."""
    b = MIQPBuilder()
    T = problem.horizon
    traj = add_trajectory(b, "x", problem.model, problem.state, T, problem.v_max, problem.u_max)
    hard.add_to_miqp(b, traj, problem.hard(), problem.margin)
    b.add_squared_distance_cost(traj.states[T - 1, 0:3], problem.goal, 1.0)
    if problem.smoothing > 0:
        for tau in range(1, T):
            b.add_squared_difference_cost(traj.controls[tau], traj.controls[tau - 1], problem.smoothing)
    return b.build(), traj


def p1_disjunctive(problem: P1Problem, prune: bool = True) -> DisjunctiveQP:
    """P1 as a disjunctive QP in the controls (see the module docstring); area rows last in A0."""
    T, m = problem.horizon, problem.model
    s0 = np.asarray(problem.state, float)
    a, G, c, V = position_maps(m, s0, T)
    n = 3 * T
    GT = G[T - 1]
    d0 = a[T - 1] - np.asarray(problem.goal, float)
    H = 2.0 * GT.T @ GT
    f = 2.0 * GT.T @ d0
    r = float(d0 @ d0)
    if problem.smoothing > 0 and T > 1:
        Dm = np.zeros((3 * (T - 1), n))  # rows: u_τ − u_{τ−1}, τ = 1..T−1
        idx = np.arange(3 * (T - 1))
        Dm[idx, idx + 3] = 1.0
        Dm[idx, idx] = -1.0
        H = H + 2.0 * problem.smoothing * Dm.T @ Dm
    A0, lo0, hi0 = speed_rows(c, V, problem.v_max)
    p_lo, p_hi, _, _ = reachable_position_box(s0, T, m.phi_pv, m.phi, m.gamma, problem.v_max, problem.u_max,
                                             gamma_p=m.gamma_p)
    rows, disj = hard.disjunctive_parts(problem.hard(), a, G, p_lo, p_hi, problem.margin, prune=prune)
    if rows is not None:
        A0, lo0, hi0 = np.vstack([A0, rows[0]]), np.concatenate([lo0, rows[1]]), np.concatenate([hi0, rows[2]])
    u = np.full(n, problem.u_max)
    return DisjunctiveQP(H, f, r, -u, u, A0, lo0, hi0, tuple(disj))


def solve_p1(
    problem: P1Problem, backend: str = DEFAULT_BACKEND, time_limit: float | None = None, mip_gap: float = 1e-9
) -> PlanResult:
    """Solve and verify P1 (`dispatch.solve`); `controls` of the result are u_t..u_{t+T−1}."""
    return solve(problem, backend=backend, time_limit=time_limit, mip_gap=mip_gap)
