"""The shared skeleton of the structured solves (P1 and P3 through `backends.bnb`): build, solve, verify.

Both return a PlanResult whose plan is re-simulated and checked against every bound and obstacle, plus the
problem's own claims (P3: indicators against the geometry; P1: the objective against the plan's score);
a failed check is status "error", never a plan.
"""
from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from companion.core.planning import verify
from companion.core.planning.backends.bnb import BnbResult, DisjunctiveQP, branch_and_bound
from companion.core.planning.disjunctions import reachable_position_box
from companion.core.planning.result import PlanResult
from companion.core.planning.trajectory import InfeasibleBounds

NAME = "bnb"
Claims = Callable[[Any, DisjunctiveQP, BnbResult, np.ndarray, np.ndarray], list[str]]
Events = Callable[[Any, np.ndarray], tuple[np.ndarray, np.ndarray]]


def solve_structured(problem: Any, s0: np.ndarray, build: Callable[[Any], DisjunctiveQP], claims: Claims,
                     events: Events, time_limit: float | None = None,
                     hint: np.ndarray | None = None, qp_limit: int | None = None) -> PlanResult:
    """`problem` has model, horizon, v_max, u_max, obstacles, margin; `claims(problem, dq, res, positions,
    controls)` lists what the solution claims but the plan does not show; `events` counts detections and
    interference at the plan's positions. `qp_limit`: a deterministic work budget (node QPs), see `branch_and_bound`."""
    t0 = time.perf_counter()
    m = problem.model
    _, _, v_lo, v_hi = reachable_position_box(s0, problem.horizon, m.dt, m.phi, m.gamma, problem.v_max, problem.u_max)
    if np.any(v_lo > v_hi + 1e-12):
        return PlanResult("infeasible", None, None, None, None, None, None, time.perf_counter() - t0, None, NAME,
                          str(InfeasibleBounds("initial speed cannot be brought within v_max")))
    dq = build(problem)
    budget = None if time_limit is None else max(time_limit - (time.perf_counter() - t0), 1e-4)
    res = branch_and_bound(dq, time_limit=budget, hint=hint, qp_limit=qp_limit)
    elapsed = time.perf_counter() - t0
    n_disj = len(dq.disjunctions)
    if res.U is None:
        return PlanResult(res.status, None, None, None, None, None, None, elapsed, res.gap, NAME, res.message, n_disj)
    controls = res.U.reshape(problem.horizon, 3)
    states = m.rollout(s0, controls)
    positions, velocities = states[:, 0:3], states[:, 3:6]
    problems = verify.check_trajectory(m, s0, positions, velocities, controls, problem.v_max, problem.u_max,
                                       problem.obstacles, problem.margin)
    problems += claims(problem, dq, res, positions, controls)
    if problems:
        return PlanResult("error", res.objective, None, None, None, None, None, elapsed, res.gap, NAME,
                          "plan failed verification: " + "; ".join(problems), n_disj)
    det, inter = events(problem, positions)
    return PlanResult(res.status, res.objective, positions, velocities, controls, det, inter, elapsed, res.gap, NAME,
                      res.message, n_disj, {"nodes": res.nodes, "qps": res.qps})
