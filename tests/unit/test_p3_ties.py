"""The tie-break ε‖U‖² (`defaults.TIE_BREAK`): every backend flies the same plan on a tied instance."""
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from companion.core.planning.p3 import solve_p3
from companion.defaults import TIE_BREAK
from companion.instances import P3InstanceIn

EXAMPLE = Path(__file__).resolve().parents[2] / "config" / "examples" / "p3_three_agents.json"


def _fig4_agent1():
    """Fig. 4, t = 0, agent 1: detections at τ = 2, 3, 4 can be had along many paths (a known tie)."""
    problem = P3InstanceIn.model_validate(json.loads(EXAMPLE.read_text())).to_problem()
    return dataclasses.replace(problem, tie_break=TIE_BREAK)


def _backends() -> list[str]:
    out = ["bnb", "scip"]
    try:
        import gurobipy  # noqa: F401
        out.append("gurobi")
    except ImportError:
        pass
    return out


def test_every_backend_returns_the_same_plan_on_a_tie():
    problem = _fig4_agent1()
    plans = {b: solve_p3(problem, backend=b, time_limit=30) for b in _backends()}
    for b, r in plans.items():
        assert r.status == "optimal", (b, r.message)
    ref = plans["bnb"]
    for b, r in plans.items():
        assert np.max(np.abs(r.positions - ref.positions)) < 1e-2, b
        assert np.array_equal(r.detections, ref.detections) and np.array_equal(r.interference, ref.interference)
        assert abs(r.objective - ref.objective) < 1e-5


def test_the_tie_break_keeps_the_paper_optimum_to_its_bound():
    """Without it the optimum is −2 (tied: the same detections along many paths); with it the
    plan's paper objective is within ε · 3T · u_max² of that and it is the least-effort plan among the tied."""
    problem = _fig4_agent1()
    paper = solve_p3(dataclasses.replace(problem, tie_break=0.0), backend="scip", time_limit=30)
    tied = solve_p3(problem, backend="bnb")
    effort = float(np.sum(tied.controls ** 2))
    primary = tied.objective - TIE_BREAK * effort
    bound = TIE_BREAK * 3 * problem.horizon * problem.u_max ** 2
    assert paper.objective - 1e-6 <= primary <= paper.objective + bound
    # the paper's solver picked some tied plan: never less effort than the tie-broken one
    assert float(np.sum(paper.controls ** 2)) >= effort - 1e-3


def test_tie_break_must_be_non_negative():
    with pytest.raises(ValueError, match="tie_break"):
        dataclasses.replace(_fig4_agent1(), tie_break=-1.0)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_scip_proves_the_tie_broken_optimum_and_flies_bnbs_plan(seed):
    """With the tie-break on, SCIP closes its gap (one epigraph per squared variable) and returns bnb's plan."""
    from tests.unit.test_p3 import random_problem

    problem = dataclasses.replace(random_problem(np.random.default_rng(seed), T=3, n_peers=1), tie_break=TIE_BREAK)
    scip, bnb = solve_p3(problem, backend="scip", time_limit=20), solve_p3(problem, backend="bnb")
    assert scip.status == "optimal" and bnb.status == "optimal", (scip.message, bnb.message)
    assert abs(scip.objective - bnb.objective) <= 1e-6 * max(1.0, abs(bnb.objective))
    assert np.max(np.abs(scip.positions - bnb.positions)) < 1e-2
