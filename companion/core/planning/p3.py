"""Problem P3: one agent's distributed tracking-and-jamming MPC (eqs. mi, P3_1–P3_11).

    min  −w1 Σ_{τ=0}^{T−2} b̃_τ + w2 Σ_{τ=0}^{T−2} Σ_{i≠j} κ̃_{τ,i} + w3 ‖p_{t+T} − G‖²

subject to the agent dynamics, detection of the predicted target x̂ through the
12 faces of the dodecahedron D around the agent, interference with every peer's
(latest or predicted) plan, obstacle avoidance at every step, and elementwise
speed and input bounds. On top of the paper, the airframe's envelope (`envelope`: horizontal and
vertical speed, the acceleration's norm, on every step) and hard constraints a real vehicle needs (`hard`): area
box, altitude floor and ceiling, d_min from every peer's plan, obstacles (inflated) cleared along
every segment; when they leave no plan, the dispatcher returns the recovery plan.

Binaries at τ = T−1 carry no cost in eq. mi, so they are left out; binaries
whose polytope is out of reach of the agent at that step are fixed (see
`disjunctions`). Neither changes the optimum.

Ties: P3 has many exactly tied optima (the same detections, interference and terminal point reached by
different paths), and solvers break them differently. `P3Problem.tie_break` = ε > 0 (`defaults.TIE_BREAK`
= 1e-6 per N², the default; `[planner] tie_break`) adds ε‖U‖² on the controls to every form:
strictly convex, so for a given choice of options the plan is unique, and among tied choices the least
control effort wins — the same plan from `bnb`, SCIP and Gurobi. It is part of the reported objective;
it moves the P3 optimum by at most ε · 3T · u_max² (0.019 at T = 10, u_max = 25 N). SCIP proves it with
one epigraph per squared variable (`backends.scip`); 0 is the paper's objective, with its tied optima.

Two generic forms of the same problem: the big-M MIQP (`build_p3`, for SCIP and Gurobi)
and the disjunctive QP in the controls (`p3_disjunctive`, for the structured `bnb`), whose
choices are the same conditions: detection at τ ≤ T−2 "in" (cost −w1, the 12 rows
D(x̂ − p) ≤ C − ε) or "out"; interference with peer i "pay" (w2) or "outside through face
l" (K_l (q − p) ≥ KC_l + ε); obstacle ψ "outside through face l" (A_l p ≥ B_l + ε).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from companion import defaults as D
from companion.core.geometry import Cuboid, circumscribing_dodecahedron_halfspaces, dodecahedron_halfspaces
from companion.core.models import PointMassModel
from companion.core.planning import hard, verify
from companion.core.planning.backends import DEFAULT_BACKEND
from companion.core.planning.condensed import box_ranges, envelope_rows, position_maps, speed_rows
from companion.core.planning.dispatch import solve
from companion.core.planning.disjunctions import DEFAULT_MARGIN_M, reachable_position_box
from companion.core.planning.disjunctive import ClaimKey, Disjunction, DisjunctiveQP, Option, slack_form
from companion.core.planning.envelope import DEFAULT_ENVELOPE, Envelope
from companion.core.planning.hard import (
    DEFAULT_MIN_SEPARATION_M, DEFAULT_OBSTACLE_INFLATION_M, HardSet, check_hard_fields as _check_hard_fields, hard_set,
)
from companion.core.planning.result import PlanResult

if TYPE_CHECKING:  # the MIQP form (SCIP, Gurobi) is built on demand: `trackjam plan` with bnb never loads it
    from companion.core.planning.miqp import MIQP, MIQPLayout
    from companion.core.planning.trajectory import TrajectoryVars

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
    #: area box of every planned position (ENU m; z: the altitude floor and ceiling); None: unbounded
    area_lo: Array | None = None
    area_hi: Array | None = None
    #: hard d_min from every peer's plan at every step; 0 switches it off
    min_separation_m: float = DEFAULT_MIN_SEPARATION_M
    #: obstacles grown by this (vehicle radius + tracking margin) and cleared along each segment
    obstacle_inflation_m: float = DEFAULT_OBSTACLE_INFLATION_M
    #: obstacles cleared along every segment; False: at the steps only, as the paper (eqs. P1_2–P1_3, P3_6–P3_7)
    obstacle_segments: bool = True
    #: every hard constraint loosened by this (m): the recovery plan's second stage
    relax_m: float = 0.0
    #: ε of the tie-break ε‖U‖² (per N²; 0: the paper's objective, with its tied optima)
    tie_break: float = D.TIE_BREAK
    #: the airframe's speed and acceleration limits on every planned step (`envelope`); None: the paper's boxes only
    envelope: Envelope | None = DEFAULT_ENVELOPE

    def __post_init__(self) -> None:
        _check_hard_fields(self)
        T = self.horizon
        if T < 1:
            raise ValueError(f"horizon must be >= 1, got {T}")
        if not (np.isfinite(self.tie_break) and self.tie_break >= 0):
            raise ValueError(f"tie_break must be finite and non-negative, got {self.tie_break}")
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

    @property
    def initial_state(self) -> Array:
        return np.asarray(self.agent_state, float)

    def obstacle_halfspaces(self) -> list[tuple[Array, Array]]:
        """The obstacles as planned: inflated by `obstacle_inflation_m`, loosened by `relax_m`."""
        return self.hard().halfspaces

    def hard(self) -> HardSet:
        return hard_set(self.agent_state, self.obstacles, self.obstacle_inflation_m, self.relax_m, self.area_lo,
                        self.area_hi, {pid: np.asarray(p, float) for pid, p in self.peer_plans.items()},
                        self.min_separation_m, self.obstacle_segments)

    def relaxed(self, relax_m: float) -> "P3Problem":
        return replace(self, relax_m=float(relax_m))

    def recovery_form(self) -> DisjunctiveQP:
        """`disjunctive.slack_form` of the hard constraints: least violation s* any plan must accept."""
        return slack_form(p3_disjunctive(self, prune=False), relaxable_rows=self.hard_rows)

    @property
    def hard_rows(self) -> int:
        return 3 * self.horizon if self.area_lo is not None and self.area_hi is not None else 0

    def miqp_form(self) -> tuple[MIQP, MIQPLayout]:
        from companion.core.planning.miqp import MIQPLayout

        miqp, layout = build_p3(self)
        claims: dict[tuple[str, int, int | None], tuple[int, float]] = {
            ClaimKey("detection", tau, None): (i, -self.weights.w1) for tau, i in layout.detection.items()}
        claims.update({ClaimKey("interference", tau, pid): (i, self.weights.w2)
                       for (tau, pid), i in layout.interference.items()})
        return miqp, MIQPLayout(layout.traj.states, layout.traj.controls, claims)

    def disjunctive_form(self) -> DisjunctiveQP:
        return p3_disjunctive(self)

    def check(self, positions: Array, controls: Array, claims: Mapping[ClaimKey, float],
              objective: float | None) -> list[str]:
        """Obstacles at every step; claimed detections are real and unpaid interference is clear (to
        margin/2); the objective is what the plan and its claims score (eq. mi)."""
        peers = {pid: np.asarray(p, float) for pid, p in self.peer_plans.items()}
        score = self.weights.w3 * float(np.sum((positions[-1] - self.goal) ** 2)) + \
            self.tie_break * float(np.sum(np.asarray(controls, float) ** 2)) + \
            float(sum(c for c in claims.values() if np.isfinite(c)))
        return (hard.check(self.hard(), positions, self.margin)
                + verify.check_claims(positions, claims, self.margin, detection=self.detection_polytope(),
                                      target=np.asarray(self.target_prediction, float),
                                      keepout=self.keepout_polytope(), peers=peers)
                + verify.check_objective(objective, score))

    def events(self, positions: Array) -> tuple[NDArray[np.int_], NDArray[np.int_]]:
        return count_events(self, positions)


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
    from companion.core.planning.disjunctions import Affine3, penalise_inside, reward_inside
    from companion.core.planning.miqp import MIQPBuilder
    from companion.core.planning.trajectory import add_trajectory

    b = MIQPBuilder()
    T = problem.horizon
    w = problem.weights
    traj = add_trajectory(b, "s", problem.model, problem.agent_state, T, problem.v_max, problem.u_max,
                          problem.envelope)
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
    hard.add_to_miqp(b, traj, problem.hard(), problem.margin)
    if w.w3 > 0:
        b.add_squared_distance_cost(traj.states[T - 1, 0:3], problem.goal, w.w3)
    if problem.tie_break > 0:
        b.add_squared_distance_cost(traj.controls.reshape(-1), np.zeros(3 * T), problem.tie_break)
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


def p3_disjunctive(problem: P3Problem, prune: bool = True) -> DisjunctiveQP:
    """P3 as a disjunctive QP in the controls (see the module docstring); the hard constraints' area rows
    are the last `problem.hard_rows` rows of A0. `prune=False` keeps every face (the recovery form)."""
    T, w, eps = problem.horizon, problem.weights, problem.margin
    s0 = np.asarray(problem.agent_state, float)
    m = problem.model
    a, G, c, V = position_maps(m, s0, T)
    n = 3 * T
    p_lo, p_hi, _, _ = reachable_position_box(s0, T, m, problem.v_max, problem.u_max)
    H = np.zeros((n, n))
    f = np.zeros(n)
    r = 0.0
    if w.w3 > 0:
        GT = G[T - 1]
        d0 = a[T - 1] - np.asarray(problem.goal, float)
        H = 2.0 * w.w3 * GT.T @ GT
        f = 2.0 * w.w3 * GT.T @ d0
        r = w.w3 * float(d0 @ d0)
    if problem.tie_break > 0:
        H = H + 2.0 * problem.tie_break * np.eye(n)
    A0, lo0, hi0 = speed_rows(c, V, problem.v_max)
    if problem.envelope is not None:  # before the hard rows: the recovery form loosens the last `hard_rows` only
        E = envelope_rows(m, s0[3:6], c, V, problem.envelope)
        A0, lo0, hi0 = np.vstack([A0, E[0]]), np.concatenate([lo0, E[1]]), np.concatenate([hi0, E[2]])
    empty = (np.zeros((0, n)), np.zeros(0))
    disj: list[Disjunction] = []
    D, C = problem.detection_polytope()
    K, KC = problem.keepout_polytope()
    peers = sorted(problem.peer_plans)
    for tau in range(T - 1):
        Gk, ak = G[tau], a[tau]
        if w.w1 > 0:
            # in: D (x̂ − p) ≤ C − ε  ⇔  −D G U ≤ C − ε − D x̂ + D a
            xh = np.asarray(problem.target_prediction[tau], float)
            need = C - eps - D @ xh  # −D p ≤ need
            lo, _ = box_ranges(-D, p_lo[tau], p_hi[tau])
            if np.all(lo <= need):
                disj.append(Disjunction("detection", tau, f"det{tau}",
                                        (Option(-w.w1, -D @ Gk, need + D @ ak), Option(0.0, *empty))))
        if w.w2 > 0 and peers:
            KG = K @ Gk
            Ka = K @ ak
            lo, hi = box_ranges(K, p_lo[tau], p_hi[tau])
            for pid in peers:
                q = np.asarray(problem.peer_plans[pid][tau], float)
                # face l separates: K_l (q − p) ≥ KC_l + ε  ⇔  K_l p ≤ K_l q − KC_l − ε
                need = K @ q - KC - eps
                if np.any(hi <= need):
                    continue  # some face separates every reachable position
                can = np.nonzero(lo <= need)[0]
                opts = [Option(w.w2, *empty)] + [Option(0.0, KG[l:l + 1], need[l:l + 1] - Ka[l:l + 1]) for l in can]
                disj.append(Disjunction("interference", tau, f"int{tau}.{pid}", tuple(opts), peer=pid))
    rows, more = hard.disjunctive_parts(problem.hard(), a, G, p_lo, p_hi, eps, prune=prune)
    disj += more
    if rows is not None:
        A0, lo0, hi0 = np.vstack([A0, rows[0]]), np.concatenate([lo0, rows[1]]), np.concatenate([hi0, rows[2]])
    u = np.full(n, problem.u_max)
    return DisjunctiveQP(H, f, r, -u, u, A0, lo0, hi0, tuple(disj))


def solve_p3(
    problem: P3Problem, backend: str = DEFAULT_BACKEND, time_limit: float | None = None, mip_gap: float = 1e-9,
    warm_start: NDArray[np.float64] | None = None, qp_limit: int | None = None,
) -> PlanResult:
    """Solve and verify P3 (`dispatch.solve`). A plan that fails verification comes back as status "error".

    `warm_start` controls (T, 3) are a first incumbent and `qp_limit` a deterministic budget of node
    QPs, for the disjunctive backend ("bnb"); the MIQP backends take `mip_gap` and ignore both.
    """
    return solve(problem, backend=backend, time_limit=time_limit, mip_gap=mip_gap, warm_start=warm_start,
                 qp_limit=qp_limit)
