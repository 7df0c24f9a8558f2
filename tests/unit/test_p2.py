"""P2 (centralized) against P3 and against a second solver."""
from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from companion.bench.instances import make_scenario, sequential_round
from companion.core.planning.p2 import build_p2, joint_objective, solve_p2
from companion.core.planning.p3 import Weights, solve_p3

HAVE_GUROBI = importlib.util.find_spec("gurobipy") is not None


def _rel(a: float, b: float) -> float:
    return abs(a - b) / max(1.0, abs(b))


@pytest.mark.parametrize("seed", [3, 4])
def test_p2_with_one_agent_equals_p3_without_peers(seed: int) -> None:
    sc = make_scenario(np.random.default_rng(seed), 1, 4, "clustered", 1, Weights(w3=0.001))
    p2 = solve_p2(sc.p2())
    p3 = solve_p3(sc.p2().agent_problem(0))  # the paper's P3, as P2 has it (no inflation, no d_min)
    assert p2.status == p3.status == "optimal"
    assert _rel(p2.objective, p3.objective) < 1e-6
    assert _rel(p2.plans[0].objective, p3.objective) < 1e-6


@pytest.mark.parametrize("seed", [5, 6, 7])
def test_p2_optimum_not_above_sequential_round(seed: int) -> None:
    sc = make_scenario(np.random.default_rng(seed), 3, 3, "clustered", 0, Weights(w3=0.001))
    round_ = sequential_round(sc, lambda p: solve_p3(p))
    assert all(r.usable for _, r in round_)
    sequential = joint_objective(sc.p2(), [r.positions for _, r in round_])
    joint = solve_p2(sc.p2())
    assert joint.status == "optimal"
    assert joint.objective <= sequential + 1e-6 * max(1.0, abs(sequential))
    # The reported optimum is what its own plans score with the geometry's best indicators.
    assert _rel(joint.objective, joint_objective(sc.p2(), [p.positions for p in joint.plans])) < 1e-6


def test_unordered_pair_binaries_and_per_agent_detection() -> None:
    sc = make_scenario(np.random.default_rng(8), 3, 3, "clustered")
    miqp, layout = build_p2(sc.p2())
    assert all(i < j for _, i, j in layout.interference)
    # κ̃ of a pair is charged 2·w2 (both ordered pairs of eq. mi).
    for idx in layout.interference.values():
        assert miqp.q[idx] == pytest.approx(2.0 * sc.weights.w2)
    for idx in layout.detection.values():
        assert miqp.q[idx] == pytest.approx(-sc.weights.w1)


@pytest.mark.skipif(not HAVE_GUROBI, reason="gurobipy not installed")
@pytest.mark.parametrize("seed,family,obstacles", [(11, "clustered", 0), (12, "clustered", 1), (13, "random", 0)])
def test_p2_scip_matches_gurobi(seed: int, family: str, obstacles: int) -> None:
    sc = make_scenario(np.random.default_rng(seed), 3, 3, family, obstacles, Weights(w3=0.001))
    g = solve_p2(sc.p2(), backend="gurobi")
    if g.status == "error" and "size-limited" in g.message:
        pytest.skip("instance over the Gurobi pip licence size limit")
    s = solve_p2(sc.p2(), backend="scip")
    assert s.status == g.status == "optimal"
    assert _rel(s.objective, g.objective) < 1e-6
