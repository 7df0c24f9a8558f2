"""P1 through the structured solver ("bnb") against SCIP on the MIQP and an independent QP oracle."""
from __future__ import annotations

import numpy as np
import pytest

from companion.core.geometry import Cuboid
from companion.core.models import PointMassModel
from companion.core.planning.p1 import P1Problem, solve_p1
from companion.core.planning.p1 import p1_disjunctive

from .test_p1 import _oracle_p1

MODEL = PointMassModel(1.0, 0.2, 3.25)


def _instance(rng: np.random.Generator, T: int, n_obstacles: int, smoothing: float = 0.01) -> P1Problem:
    """A target anywhere in the area, a goal, and cuboids on the way (clear of the start by 2 m)."""
    x = np.concatenate([rng.uniform([0, 0, 10], [300, 300, 90]), rng.uniform(-12, 12, 3)])
    g = rng.uniform([0, 0, 10], [300, 300, 90])
    d = (g - x[:3]) / np.linalg.norm(g - x[:3])
    obstacles = []
    while len(obstacles) < n_obstacles:
        c = x[:3] + rng.uniform(8.0, 45.0) * d + rng.uniform(-8.0, 8.0, 3)
        h = rng.uniform(3.0, 10.0, 3)
        lo, hi = c - h, c + h
        if np.all((x[:3] > lo - 2.0) & (x[:3] < hi + 2.0)):
            continue
        obstacles.append(Cuboid(tuple(lo.tolist()), tuple(hi.tolist())))  # type: ignore[arg-type]
    return P1Problem(MODEL, T, 15.0, 10.0, smoothing, x, g, obstacles)


def _rel(a: float, b: float) -> float:
    return abs(a - b) / max(1.0, abs(b))


@pytest.mark.parametrize("seed", range(24))
def test_structured_p1_matches_scip(seed: int) -> None:
    rng = np.random.default_rng([808, seed])
    problem = _instance(rng, T=(3, 4, 5)[seed % 3] if seed % 4 == 0 else (3, 4)[seed % 2], n_obstacles=seed % 4)
    fast = solve_p1(problem, backend="bnb")
    ref = solve_p1(problem, backend="scip", time_limit=60)
    if ref.status == "time_limit":  # SCIP can stall for minutes on P1 with obstacles; bnb proves its optimum
        assert fast.status == "optimal" and fast.objective <= ref.objective + 1e-6 * max(1.0, abs(ref.objective))
        return
    if ref.status == "infeasible":  # started inside an obstacle's margin: the drone's solver plans a recovery
        assert fast.status == "recovery" and fast.usable
        return
    assert fast.status == ref.status
    assert ref.status == "optimal" and fast.usable
    assert _rel(fast.objective, ref.objective) < 1e-6
    # SCIP may overrun a bound by its 1e-6 feasibility tolerance (and score a hair lower); bnb's plan
    # keeps every bound to 1e-9.
    assert np.abs(fast.controls).max() <= problem.u_max + 1e-9
    assert np.abs(fast.velocities).max() <= problem.v_max + 1e-9
    for ob in problem.obstacles:
        A, B = ob.halfspaces()
        assert np.all(np.max(fast.positions @ A.T - B, axis=1) > 0)


@pytest.mark.parametrize("seed", range(5))
def test_obstacle_free_p1_is_one_qp_matching_the_oracle(seed: int) -> None:
    rng = np.random.default_rng([809, seed])
    problem = _instance(rng, T=5, n_obstacles=0)
    assert p1_disjunctive(problem).disjunctions == ()
    res = solve_p1(problem, backend="bnb")
    assert res.status == "optimal" and res.extra["qps"] == 1
    ref = _oracle_p1(problem)
    assert abs(res.objective - ref) <= 1e-6 * max(1.0, abs(ref)) + 1e-5


def test_obstacle_out_of_reach_adds_no_disjunction() -> None:
    state = np.array([50.0, 50.0, 30.0, 0.0, 0.0, 0.0])
    far = Cuboid((250.0, 250.0, 0.0), (260.0, 260.0, 60.0))  # > T·v_max away
    problem = P1Problem(MODEL, 5, 15.0, 10.0, 0.01, state, np.array([280.0, 280.0, 30.0]), [far])
    assert p1_disjunctive(problem).disjunctions == ()


def test_structured_p1_is_deterministic_and_handles_infeasible() -> None:
    problem = _instance(np.random.default_rng(3), T=5, n_obstacles=3)
    a, b = solve_p1(problem, backend="bnb"), solve_p1(problem, backend="bnb")
    assert a.usable and np.array_equal(a.controls, b.controls)
    inside = P1Problem(MODEL, 3, 15.0, 10.0, 0.01, np.array([80.0, 50.0, 30.0, 0.0, 0.0, 0.0]), np.zeros(3),
                       [Cuboid((70, 40, 0), (90, 60, 60))])
    assert solve_p1(inside, backend="bnb").status == "recovery"
    assert solve_p1(inside, backend="scip").status == "infeasible"
    fast = P1Problem(MODEL, 3, 15.0, 10.0, 0.01, np.array([0, 0, 30.0, 40.0, 0, 0]), np.ones(3))
    assert solve_p1(fast, backend="bnb").status == "infeasible"


def test_structured_p1_time_limit_still_returns_a_plan() -> None:
    problem = _instance(np.random.default_rng(11), T=5, n_obstacles=3)
    res = solve_p1(problem, backend="bnb", time_limit=1e-6)
    assert res.usable and res.status in ("optimal", "time_limit")
