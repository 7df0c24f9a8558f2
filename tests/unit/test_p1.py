import numpy as np
import pytest

from companion.core.geometry import Cuboid
from companion.core.models import PointMassModel
from companion.core.planning.p1 import P1Problem, solve_p1

from .p3_oracle import _solve_qp

MODEL = PointMassModel(1.0, 0.2, 3.25)


def _oracle_p1(p: P1Problem) -> float:
    """P1 without obstacles as a condensed QP solved by Clarabel (independent of the MIQP builder)."""
    T = p.horizon
    zero = MODEL.rollout(p.state, np.zeros((T, 3)))
    G = np.stack([MODEL.rollout(p.state, np.eye(3 * T)[j].reshape(T, 3)) - zero for j in range(3 * T)], axis=-1)
    rows, ub = [], []
    for k in range(T):
        for r in range(3):
            rows += [G[k, 3 + r], -G[k, 3 + r]]
            ub += [p.v_max - zero[k, 3 + r], p.v_max + zero[k, 3 + r]]
    GT, pT = G[T - 1, 0:3], zero[T - 1, 0:3]
    H = 2 * GT.T @ GT
    c = 2 * GT.T @ (pT - p.goal)
    const = float((pT - p.goal) @ (pT - p.goal))
    Dm = np.zeros((3 * (T - 1), 3 * T))  # u_τ − u_{τ−1}
    for t in range(1, T):
        Dm[3 * (t - 1):3 * t, 3 * t:3 * t + 3] = np.eye(3)
        Dm[3 * (t - 1):3 * t, 3 * (t - 1):3 * t] = -np.eye(3)
    H = H + 2 * p.smoothing * Dm.T @ Dm
    return _solve_qp(H, c, const, np.array(rows), np.array(ub), np.full(3 * T, -p.u_max), np.full(3 * T, p.u_max))


@pytest.mark.parametrize("seed", range(5))
def test_p1_matches_qp_oracle(seed):
    rng = np.random.default_rng(seed)
    state = np.concatenate([rng.uniform(0, 300, 3) * [1, 1, 0.3], rng.uniform(-10, 10, 3)])
    goal = rng.uniform(0, 300, 3) * [1, 1, 0.3]
    p = P1Problem(MODEL, 5, 15.0, 10.0, 0.01, state, goal)
    res = solve_p1(p)
    ref = _oracle_p1(p)
    assert res.usable
    assert abs(res.objective - ref) <= 1e-6 * max(1.0, abs(ref)) + 1e-5


def test_p1_moves_toward_goal_and_avoids_obstacle():
    state = np.array([55.0, 30.0, 30.0, 3.0, 3.0, 1.0])
    goal = np.array([286.0, 282.0, 30.0])
    box = Cuboid((70.0, 40.0, 0.0), (90.0, 60.0, 60.0))
    res = solve_p1(P1Problem(MODEL, 5, 15.0, 10.0, 0.01, state, goal, [box]))
    assert res.usable
    A, B = box.halfspaces()
    assert np.all(np.max(res.positions @ A.T - B, axis=1) > 0)
    assert np.linalg.norm(res.positions[-1] - goal) < np.linalg.norm(state[0:3] - goal) - 20
    assert np.abs(res.velocities).max() <= 15.0 + 1e-5 and np.abs(res.controls).max() <= 10.0 + 1e-5


def test_p1_inside_obstacle_is_infeasible_or_recovers():
    state = np.array([80.0, 50.0, 30.0, 0.0, 0.0, 0.0])
    problem = P1Problem(MODEL, 3, 15.0, 10.0, 0.01, state, np.zeros(3), [Cuboid((70, 40, 0), (90, 60, 60))])
    res = solve_p1(problem, backend="scip")
    assert res.status == "infeasible" and not res.usable
    rec = solve_p1(problem)  # bnb: the plan that leaves the box soonest, said so
    assert rec.status == "recovery" and rec.usable and rec.extra["recovery_slack_m"] > 10.0
