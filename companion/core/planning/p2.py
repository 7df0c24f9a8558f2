"""Problem P2: the centralized tracking-and-jamming MPC over the whole team (eqs. objective_P2, P2_1–P2_6).

The objective is the sum over agents j of the P3 objective (eq. mi):

    Σ_j [ −w1 Σ_{τ=0}^{T−2} b̃^j_τ + w2 Σ_{τ=0}^{T−2} Σ_{i≠j} κ̃^j_{τ,i} + w3 ‖p^j_{t+T} − G‖² ]

with every agent's dynamics, bounds, the airframe's envelope (as P3's) and obstacles, detection per agent, and
interference per pair with both positions as variables. As in the paper the
interference condition of eq. P2_6 is penalised (as in P3), not forbidden.

Pairs: with equal radii and the same centrally symmetric dodecahedron
(D = −D up to a row permutation, equal offsets), p_i − p_j ∈ D ⇔ p_j − p_i ∈ D,
so κ̃^j_{τ,i} = κ̃^i_{τ,j} at every feasible point. One binary set per unordered
pair {i, j} weighted 2·w2 is then equivalent to the two ordered sets of eq. mi.
Its big-M rows take M from both agents' reachable boxes (an `Affine3` with two
terms); a pair out of reach of each other at step τ needs no binaries.
"""
from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.core.geometry import Cuboid, max_violation
from companion.core.models import PointMassModel
from companion.core.planning import verify
from companion.core.planning.backends import backend_form, get_backend
from companion.core.planning.disjunctions import DEFAULT_MARGIN_M, Affine3, penalise_inside, reward_inside
from companion.core.planning.envelope import DEFAULT_ENVELOPE, Envelope
from companion.core.planning.miqp import MIQP, MIQPBuilder
from companion.core.planning.p3 import P3Problem, Weights, _check_array, count_events
from companion.core.planning.trajectory import InfeasibleBounds, TrajectoryVars, add_trajectory
from companion.core.planning.result import PlanResult

Array = NDArray[np.float64]

P2_BACKEND = "scip"  # P2 is the paper's centralized comparison (Table 1), built as an MIQP only
#: the MIQP backends' row tolerance as `joint_objective` reads a plan (m; far below the margin ε = 1 mm)
FEAS_TOL = 1e-6


@dataclass(frozen=True)
class P2Problem:
    """The team's joint instance; agent k of `agent_states` has id k+1."""

    model: PointMassModel
    horizon: int
    v_max: float
    u_max: float
    radius: float
    weights: Weights
    agent_states: Array  # (N, 6)
    goal: Array  # (3,)
    target_prediction: Array  # (T, 3)
    obstacles: Sequence[Cuboid] = ()
    margin: float = DEFAULT_MARGIN_M
    interference_polytope: str = "inscribed"
    #: the airframe's envelope on every agent's every step (as P3's); None: the paper's boxes only
    envelope: Envelope | None = DEFAULT_ENVELOPE

    def __post_init__(self) -> None:
        # Reuse P3's checks on agent 1's view; then the team array itself.
        self.agent_problem(0)
        states = np.asarray(self.agent_states, float)
        if states.ndim != 2 or states.shape[1] != 6 or states.shape[0] < 1:
            raise ValueError(f"agent_states must have shape (N, 6) with N >= 1, got {states.shape}")
        _check_array("agent_states", states, states.shape)

    @property
    def n_agents(self) -> int:
        return int(np.asarray(self.agent_states).shape[0])

    def agent_problem(self, k: int, peer_plans: dict[int, Array] | None = None) -> P3Problem:
        """Agent k's P3 with the given peer plans (ids are k+1 based), as the paper writes it: no hard
        separation, obstacles not inflated and checked at the steps, no tie-break (P2 is the paper's comparison)."""
        return P3Problem(
            model=self.model, horizon=self.horizon, v_max=self.v_max, u_max=self.u_max, radius=self.radius,
            weights=self.weights, agent_state=np.asarray(self.agent_states, float)[k], goal=self.goal,
            target_prediction=self.target_prediction, peer_plans=peer_plans or {}, obstacles=self.obstacles,
            margin=self.margin, interference_polytope=self.interference_polytope, min_separation_m=0.0,
            obstacle_inflation_m=0.0, obstacle_segments=False, tie_break=0.0, envelope=self.envelope,
        )


@dataclass(frozen=True)
class P2Layout:
    trajs: tuple[TrajectoryVars, ...]
    detection: dict[tuple[int, int], int]  # (agent k, τ) -> b̃
    interference: dict[tuple[int, int, int], int]  # (τ, k_low, k_high) -> κ̃ of the unordered pair


@dataclass(frozen=True, kw_only=True)
class P2Result:
    """Joint solve outcome; `plans[k]` is agent k's PlanResult (its objective is its own eq. mi share)."""

    status: str
    objective: float | None = None
    plans: tuple[PlanResult, ...] = ()
    solve_time_s: float
    gap: float | None = None
    backend: str
    message: str = ""
    n_binaries: int = 0

    @property
    def usable(self) -> bool:
        return self.status in ("optimal", "time_limit") and all(p.usable for p in self.plans)


def build_p2(problem: P2Problem) -> tuple[MIQP, P2Layout]:
    """Formulate P2 as a solver-neutral MIQP; raises InfeasibleBounds if some agent cannot meet the speed bound."""
    b = MIQPBuilder()
    T, w, N = problem.horizon, problem.weights, problem.n_agents
    states = np.asarray(problem.agent_states, float)
    ref = problem.agent_problem(0)
    D, C = ref.detection_polytope()
    K, KC = ref.keepout_polytope()
    trajs = tuple(
        add_trajectory(b, f"s{k + 1}", problem.model, states[k], T, problem.v_max, problem.u_max, problem.envelope)
        for k in range(N)
    )
    detection: dict[tuple[int, int], int] = {}
    interference: dict[tuple[int, int, int], int] = {}
    for tau in range(T - 1):
        for k, traj in enumerate(trajs):
            if w.w1 > 0:
                expr = Affine3(((traj.states[tau, 0:3], -1.0),), np.asarray(problem.target_prediction[tau], float))
                bt = reward_inside(b, f"det{k + 1}.{tau}", expr, D, C, problem.margin)
                if bt is not None:
                    detection[(k, tau)] = bt
                    b.add_linear_cost(bt, -w.w1)
        if w.w2 > 0:
            for i in range(N):
                for j in range(i + 1, N):
                    # e = p_i − p_j: agent i inside agent j's polytope (and, by symmetry, vice versa)
                    expr = Affine3(((trajs[i].states[tau, 0:3], 1.0), (trajs[j].states[tau, 0:3], -1.0)), np.zeros(3))
                    kt = penalise_inside(b, f"int{tau}.{i + 1}.{j + 1}", expr, K, KC, problem.margin)
                    if kt is not None:
                        interference[(tau, i, j)] = kt
                        b.add_linear_cost(kt, 2.0 * w.w2)
    for k, traj in enumerate(trajs):
        for tau in range(T):
            for o, obstacle in enumerate(problem.obstacles):
                A, B = obstacle.halfspaces()
                penalise_inside(b, f"obs{k + 1}.{tau}.{o}", traj.position(tau), A, B, problem.margin, hard=True)
        if w.w3 > 0:
            b.add_squared_distance_cost(traj.states[T - 1, 0:3], problem.goal, w.w3)
    return b.build(), P2Layout(trajs, detection, interference)


def joint_objective(problem: P2Problem, positions: Sequence[Array]) -> float:
    """The P2 objective of given team positions with the best indicators for them.

    Detection counts when the target is inside D by the margin ε, interference
    whenever no face separates by ε: exactly the binaries the MIQP would pick
    for these continuous values, so P2's optimum is never above this value.
    Both up to `FEAS_TOL` (m): a solver's row meets ε to its feasibility tolerance, and a plan
    on a face (the envelope's rows bind often) is read as the solver read it.
    """
    ref = problem.agent_problem(0)
    D, C = ref.detection_polytope()
    K, KC = ref.keepout_polytope()
    w, T, eps = problem.weights, problem.horizon, problem.margin
    total = 0.0
    for k, p in enumerate(positions):
        for tau in range(T - 1):
            if w.w1 > 0 and max_violation(D, C, problem.target_prediction[tau], p[tau]) <= -eps + FEAS_TOL:
                total -= w.w1
            if w.w2 > 0:
                for i, q in enumerate(positions):
                    if i != k and max_violation(K, KC, q[tau], p[tau]) < eps - FEAS_TOL:
                        total += w.w2
        total += w.w3 * float(np.sum((p[T - 1] - problem.goal) ** 2))
    return total


def _check_pairs(problem: P2Problem, layout: P2Layout, x: Array, positions: list[Array]) -> list[str]:
    K, KC = problem.agent_problem(0).keepout_polytope()
    out = []
    for (tau, i, j), idx in layout.interference.items():
        if x[idx] < 0.5 and max_violation(K, KC, positions[i][tau], positions[j][tau]) < problem.margin / 2:
            out.append(f"no interference claimed for agents {i + 1},{j + 1} at step {tau + 1} but they overlap")
    return out


def solve_p2(
    problem: P2Problem, backend: str = P2_BACKEND, time_limit: float | None = None, mip_gap: float = 1e-9
) -> P2Result:
    """Build, solve and verify P2 (MIQP form only); a plan failing verification makes the whole result
    status "error". A backend of another form is a ValueError."""
    if backend_form(backend) != "miqp":
        raise ValueError(f"P2 has an MIQP form only: backend {backend!r} does not take it (use 'scip' or 'gurobi')")
    t0 = time.perf_counter()
    try:
        miqp, layout = build_p2(problem)
    except InfeasibleBounds as exc:
        return P2Result(status="infeasible", solve_time_s=time.perf_counter() - t0, backend=backend, message=str(exc))
    out = get_backend(backend).solve(miqp, time_limit=time_limit, mip_gap=mip_gap)
    elapsed = time.perf_counter() - t0
    if out.x is None:
        return P2Result(status=out.status, solve_time_s=elapsed, gap=out.gap, backend=out.backend, message=out.message,
                        n_binaries=miqp.n_binary)
    D, C = problem.agent_problem(0).detection_polytope()
    decoded = [traj.decode(out.x) for traj in layout.trajs]
    positions = [d[0] for d in decoded]
    problems: list[str] = []
    plans = []
    for k, (pos, vel, ctl) in enumerate(decoded):
        m = problem.model
        own = verify.check_trajectory(m.Phi, m.Gamma, np.asarray(problem.agent_states, float)[k], pos, vel, ctl,
                                      problem.v_max, problem.u_max)
        if problem.envelope is not None:
            own += verify.check_envelope(m, np.asarray(problem.agent_states, float)[k], vel, ctl, problem.envelope)
        own += verify.check_outside([o.halfspaces() for o in problem.obstacles], pos, problem.margin)
        for tau in range(problem.horizon - 1):
            idx = layout.detection.get((k, tau))
            if idx is not None and out.x[idx] > 0.5 and \
                    max_violation(D, C, problem.target_prediction[tau], pos[tau]) > -problem.margin / 2:
                own.append(f"detection claimed at step {tau + 1} but target not inside")
        problems += [f"agent {k + 1}: {m}" for m in own]
        peers = {i + 1: positions[i] for i in range(problem.n_agents) if i != k}
        sub = problem.agent_problem(k, peers)
        det, inter = count_events(sub, pos)
        w = problem.weights
        share = float(-w.w1 * det[:-1].sum() + w.w2 * inter[:-1].sum()
                      + w.w3 * np.sum((pos[-1] - problem.goal) ** 2))
        plans.append(PlanResult(status=out.status, objective=share, positions=pos, velocities=vel, controls=ctl,
                                detections=det, interference=inter, solve_time_s=elapsed, gap=out.gap,
                                backend=out.backend, message=out.message))
    problems += _check_pairs(problem, layout, out.x, positions)
    if problems:
        return P2Result(status="error", objective=out.objective, solve_time_s=elapsed, gap=out.gap, backend=out.backend,
                        message="plan failed verification: " + "; ".join(problems), n_binaries=miqp.n_binary)
    return P2Result(status=out.status, objective=out.objective, plans=tuple(plans), solve_time_s=elapsed, gap=out.gap,
                    backend=out.backend, message=out.message, n_binaries=miqp.n_binary)
