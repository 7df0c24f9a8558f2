"""P3 through the structured branch-and-bound (`backends.bnb`): build, solve, verify.

Same contract as the MIQP path of `solve_p3`: a PlanResult whose plan is
re-simulated and checked against every bound and obstacle, and whose claimed
indicators are checked against the geometry they claim; a failed check is
status "error", never a plan.
"""
from __future__ import annotations

import numpy as np

from companion.core.geometry import max_violation
from companion.core.planning.backends.bnb import BnbResult, p3_disjunctive
from companion.core.planning.p3 import P3Problem, count_events
from companion.core.planning.result import PlanResult
from companion.core.planning.structured import solve_structured


def solve_p3_bnb(problem: P3Problem, time_limit: float | None = None, warm_start: np.ndarray | None = None,
                 qp_limit: int | None = None) -> PlanResult:
    """`warm_start`: controls (T, 3) to try as the first incumbent (the previous plan shifted one step);
    `qp_limit`: stop after that many node QPs with the incumbent (deterministic, unlike a time limit)."""
    return solve_structured(problem, np.asarray(problem.agent_state, float), p3_disjunctive, _claims, count_events,
                            time_limit, hint=warm_start, qp_limit=qp_limit)


def _claims(problem: P3Problem, dq, res: BnbResult, positions: np.ndarray, controls: np.ndarray) -> list[str]:  # type: ignore[no-untyped-def]
    """Claimed detections are real, unpaid interference is clear (both to margin/2, as
    `verify.check_indicators`), and the objective is what the plan and its claims score."""
    D, C = problem.detection_polytope()
    K, KC = problem.keepout_polytope()
    w, T, half = problem.weights, problem.horizon, problem.margin / 2
    out: list[str] = []
    score = w.w3 * float(np.sum((positions[T - 1] - problem.goal) ** 2))
    for i, d in enumerate(dq.disjunctions):
        k = res.choices.get(i, -1)
        if k < 0:
            out.append(f"{d.label}: no option holds at the returned plan")
            continue
        cost = d.options[k].cost
        score += cost
        tau = d.step
        if d.kind == "detection" and cost < 0 and \
                max_violation(D, C, problem.target_prediction[tau], positions[tau]) > -half:
            out.append(f"detection claimed at step {tau + 1} but target not inside")
        if d.kind == "interference" and cost == 0:
            pid = int(d.label.split(".")[1])
            if max_violation(K, KC, problem.peer_plans[pid][tau], positions[tau]) < half:
                out.append(f"no interference claimed with agent {pid} at step {tau + 1} but it is inside")
    if res.objective is not None and abs(score - res.objective) > 1e-6 * max(1.0, abs(score)):
        out.append(f"objective {res.objective:.9g} does not match the plan's score {score:.9g}")
    return out
