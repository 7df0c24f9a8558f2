"""One dispatcher: a single-vehicle problem (P1, P3) to the backend's generic form, the plan back, verified.

A problem supplies its two generic forms and its own checks (`Problem`); a backend solves one
form (`backends`); this module joins them and never trusts a solver's status alone: the plan is
re-simulated from the controls, checked against the dynamics, bounds and airframe envelope (`verify`) and against
the problem's own constraints and claims. A failed check is status "error", never a plan.
"""
from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import replace
from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import NDArray

from companion.core.models import PointMassModel
from companion.core.planning import verify
from companion.core.planning.backends import DEFAULT_BACKEND, backend_form, get_backend
from companion.core.planning.disjunctions import reachable_position_box
from companion.core.planning.disjunctive import ClaimKey, DisjunctiveQP, chosen_costs
from companion.core.planning.result import PlanResult

if TYPE_CHECKING:  # the MIQP form: its modules load with the MIQP backends' path
    from companion.core.planning.miqp import MIQP, MIQPLayout

Array = NDArray[np.float64]


class Problem(Protocol):
    """What the dispatcher needs of a planning problem (P1Problem and P3Problem have it)."""

    model: PointMassModel
    horizon: int
    v_max: float
    u_max: float

    @property
    def initial_state(self) -> Array: ...

    def disjunctive_form(self) -> DisjunctiveQP: ...

    def miqp_form(self) -> tuple[MIQP, MIQPLayout]: ...

    def check(self, positions: Array, controls: Array, claims: Mapping[ClaimKey, float],
              objective: float | None) -> list[str]: ...

    def events(self, positions: Array) -> tuple[NDArray[np.int_], NDArray[np.int_]]: ...


def solve(problem: Problem, backend: str = DEFAULT_BACKEND, time_limit: float | None = None,
          mip_gap: float = 1e-9, warm_start: Array | None = None, qp_limit: int | None = None) -> PlanResult:
    """Build the form `backend` takes, solve, verify. `warm_start` (controls (T, 3), e.g. the previous
    plan shifted) and `qp_limit` (a deterministic budget of node QPs) reach the disjunctive backend
    only; `mip_gap` the MIQP backends only. An unknown backend is a ValueError.

    Feasibility first: when the hard constraints leave no plan (a peer already inside d_min, the
    vehicle inside an obstacle's margin or below the floor) and the problem has a recovery form,
    the disjunctive backend finds the least violation s* any plan must accept
    (`disjunctive.slack_form`, i.e. the largest worst-case separation and clearance) and plans
    with every hard constraint loosened by s*: status "recovery", usable, its message saying by
    how much. The same search runs when the budget (`time_limit`, `qp_limit`, each stage its own)
    ends without an incumbent: with s* = 0 that is a feasible plan, status "time_limit". The MIQP
    backends report "infeasible" there (the recovery form is disjunctive)."""
    t0 = time.perf_counter()
    res = _solve_once(problem, backend, time_limit, mip_gap, warm_start, qp_limit)
    no_plan = res.status == "infeasible" or (res.status == "time_limit" and not res.usable)
    if not no_plan or not hasattr(problem, "recovery_form") or getattr(problem, "relax_m", 0.0) > 0:
        return res
    if backend_form(backend) != "disjunctive":
        return replace(res, message=res.message + " (a recovery plan needs the disjunctive form: backend 'bnb')")
    dq = problem.recovery_form()  # type: ignore[attr-defined]
    left = None if time_limit is None else max(time_limit - (time.perf_counter() - t0), 1e-4)
    out = get_backend(backend).solve(dq, time_limit=left, qp_limit=qp_limit)
    if out.U is None:
        return replace(res, message=f"{res.message}; recovery: {out.status} {out.message}",
                       solve_time_s=time.perf_counter() - t0)
    slack = float(out.U[-1])
    relaxed = problem.relaxed(slack * (1.0 + 1e-6) + 1e-6)  # type: ignore[attr-defined]
    left = None if time_limit is None else max(time_limit - (time.perf_counter() - t0), 1e-4)
    second = _solve_once(relaxed, backend, left, mip_gap, out.U[:-1].reshape(problem.horizon, 3), qp_limit)
    if not second.usable:
        return replace(res, message=f"{res.message}; recovery plan with slack {slack:.3f} m: {second.status} "
                       f"{second.message}", solve_time_s=time.perf_counter() - t0)
    if slack <= 1e-6:  # feasible after all: the budget ran out before the search found it
        return replace(second, status="time_limit", solve_time_s=time.perf_counter() - t0,
                       message=f"{res.message}; feasible plan from the recovery search: {second.message}")
    return replace(second, status="recovery", solve_time_s=time.perf_counter() - t0,
                   message=f"hard constraints leave no plan ({res.message}); recovery plan violates them by at most "
                           f"{slack:.3f} m", extra={**second.extra, "recovery_slack_m": slack})


def _solve_once(problem: Problem, backend: str, time_limit: float | None, mip_gap: float,
                warm_start: Array | None, qp_limit: int | None) -> PlanResult:
    form = backend_form(backend)
    t0 = time.perf_counter()
    s0 = np.asarray(problem.initial_state, float)
    m = problem.model
    _, _, v_lo, v_hi = reachable_position_box(s0, problem.horizon, m, problem.v_max, problem.u_max)
    if np.any(v_lo > v_hi + 1e-12):
        return PlanResult.failed("infeasible", f"initial speed {np.abs(s0[3:6]).max():.2f} m/s cannot be brought "
                                 f"within v_max {problem.v_max}", backend=backend,
                                 solve_time_s=time.perf_counter() - t0)
    solver = get_backend(backend)
    stats: dict[str, int] = {}
    if form == "disjunctive":
        dq = problem.disjunctive_form()
        left = None if time_limit is None else max(time_limit - (time.perf_counter() - t0), 1e-4)
        out = solver.solve(dq, time_limit=left, hint=warm_start, qp_limit=qp_limit)
        n_choices = len(dq.disjunctions)
        if out.U is None:
            return PlanResult.failed(out.status, out.message, backend=backend, gap=out.gap, n_binaries=n_choices,
                                     solve_time_s=time.perf_counter() - t0)
        controls = np.asarray(out.U, float)[: 3 * problem.horizon].reshape(problem.horizon, 3)
        states = m.rollout(s0, controls)
        positions, velocities = states[:, 0:3], states[:, 3:6]
        claims = chosen_costs(dq, out.choices or {})
        status, objective, gap, message = out.status, out.objective, out.gap, out.message
        stats = {"nodes": out.nodes, "qps": out.qps}
    else:
        miqp, layout = problem.miqp_form()
        left = None if time_limit is None else max(time_limit - (time.perf_counter() - t0), 1e-3)
        mout = solver.solve(miqp, time_limit=left, mip_gap=mip_gap)
        n_choices = miqp.n_binary
        if mout.x is None:
            return PlanResult.failed(mout.status, mout.message, backend=backend, gap=mout.gap, n_binaries=n_choices,
                                     solve_time_s=time.perf_counter() - t0)
        positions, velocities, controls = layout.decode(mout.x)
        claims = layout.claimed_costs(mout.x)
        status, objective, gap, message = mout.status, mout.objective, mout.gap, mout.message
    problems = verify.check_trajectory(m.Phi, m.Gamma, s0, positions, velocities, controls, problem.v_max,
                                       problem.u_max)
    envelope = getattr(problem, "envelope", None)  # the agents' (P3); the target's P1 has none
    if envelope is not None:
        problems += verify.check_envelope(m, s0, velocities, controls, envelope)
    problems += problem.check(positions, controls, claims, objective)
    elapsed = time.perf_counter() - t0
    if problems:
        return PlanResult.failed("error", "plan failed verification: " + "; ".join(problems), backend=backend,
                                 objective=objective, gap=gap, n_binaries=n_choices, solve_time_s=elapsed)
    det, inter = problem.events(positions)
    return PlanResult(status=status, objective=objective, positions=positions, velocities=velocities,
                      controls=controls, detections=det, interference=inter, solve_time_s=elapsed, gap=gap,
                      backend=backend, message=message, n_binaries=n_choices, extra=stats)
