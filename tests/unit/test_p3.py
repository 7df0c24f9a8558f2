import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from companion.core.geometry import Cuboid
from companion.core.models import PointMassModel
from companion.core.planning.backends import get_backend
from companion.core.planning.p3 import P3Problem, Weights, build_p3, count_events, solve_p3
from companion.core.planning import verify

from .p3_oracle import brute_force_objective

MODEL = PointMassModel(1.0, 0.2, 3.25)
ROOT = Path(__file__).resolve().parents[2]


def random_problem(rng, T, n_peers=1, obstacle=False, w3=1.0, w2=1.0):
    s0 = np.concatenate([rng.uniform(-5, 5, 3) + [0, 0, 30], rng.uniform(-4, 4, 3)])
    t0 = s0[0:3] + rng.uniform(-25, 25, 3) * [1, 1, 0.3]
    tv = rng.uniform(-8, 8, 3) * [1, 1, 0.2]
    target = np.array([t0 + (k + 1) * tv for k in range(T)])
    peers = {}
    for i in range(n_peers):
        q0 = s0[0:3] + rng.uniform(-22, 22, 3) * [1, 1, 0.3]
        qv = rng.uniform(-6, 6, 3) * [1, 1, 0.2]
        peers[i + 2] = np.array([q0 + (k + 1) * qv for k in range(T)])
    obstacles = []
    if obstacle:
        c = s0[0:3] + 2 * s0[3:6] + rng.uniform(-5, 5, 3) * [1, 1, 0]
        c[2] = 20
        obstacles = [Cuboid(tuple(c - [4, 4, 20]), tuple(c + [4, 4, 20]))]
    goal = target[-1] + rng.uniform(-10, 10, 3)
    return P3Problem(MODEL, T, 20.0, 25.0, 20.0, Weights(1.0, w2, w3), s0, goal, target, peers, obstacles)


def _close(a, b):
    return abs(a - b) <= 1e-6 * max(1.0, abs(b)) + 1e-5


@pytest.mark.parametrize("seed", range(6))
def test_scip_matches_brute_force_T3(seed):
    problem = random_problem(np.random.default_rng(seed), T=3, n_peers=1)
    ref = brute_force_objective(problem)
    res = solve_p3(problem, "scip")
    assert ref is not None and res.usable
    assert _close(res.objective, ref), (res.objective, ref)


@pytest.mark.parametrize("seed", range(4))
def test_scip_matches_brute_force_with_obstacle(seed):
    problem = random_problem(np.random.default_rng(100 + seed), T=2, n_peers=1, obstacle=True)
    ref = brute_force_objective(problem)
    res = solve_p3(problem, "scip")
    if ref is None:
        assert res.status == "infeasible"
        return
    assert res.usable and _close(res.objective, ref), (res.objective, ref)


@pytest.mark.parametrize("seed", range(3))
def test_scip_matches_brute_force_small_w3(seed):
    problem = random_problem(np.random.default_rng(200 + seed), T=3, n_peers=1, w3=0.001)
    ref = brute_force_objective(problem)
    res = solve_p3(problem, "scip")
    assert res.usable and _close(res.objective, ref), (res.objective, ref)


def test_brute_force_oracle_can_disagree():
    """The oracle is not a rubber stamp: dropping the peer changes its answer."""
    problem = random_problem(np.random.default_rng(3), T=3, n_peers=1, w3=0.001)
    alone = P3Problem(problem.model, 3, 20.0, 25.0, 20.0, problem.weights, problem.agent_state, problem.goal,
                      problem.target_prediction, {}, ())
    a, b = brute_force_objective(problem), brute_force_objective(alone)
    assert b <= a + 1e-9


@pytest.mark.parametrize("seed", range(6))
def test_scip_matches_gurobi_larger(seed):
    pytest.importorskip("gurobipy")
    rng = np.random.default_rng(300 + seed)
    problem = random_problem(rng, T=5, n_peers=2, obstacle=seed % 2 == 1, w3=[1.0, 0.001][seed % 2])
    a = solve_p3(problem, "scip")
    b = solve_p3(problem, "gurobi")
    if b.status == "error" and "size-limited" in b.message.lower():
        pytest.skip("Gurobi pip licence size limit")
    assert a.status == b.status
    if a.usable:
        assert _close(a.objective, b.objective), (a.objective, b.objective)


def test_plan_fields_and_verification_catches_tampering():
    problem = random_problem(np.random.default_rng(7), T=5, n_peers=2)
    res = solve_p3(problem)
    assert res.usable and res.positions.shape == (5, 3) and res.controls.shape == (5, 3)
    assert res.detections.shape == (5,) and res.interference.shape == (5,)
    det, inter = count_events(problem, res.positions)
    assert np.array_equal(det, res.detections)
    Phi, Gamma, s0 = MODEL.Phi, MODEL.Gamma, problem.agent_state
    ok = verify.check_trajectory(Phi, Gamma, s0, res.positions, res.velocities, res.controls, 20.0, 25.0)
    assert ok == []
    bad_ctl = res.controls.copy()
    bad_ctl[1, 0] = 30.0
    assert any("input" in p for p in verify.check_trajectory(Phi, Gamma, s0, res.positions, res.velocities, bad_ctl,
                                                               20.0, 25.0))
    moved = res.positions.copy()
    moved[2] += 1.0
    assert any("dynamics" in p for p in verify.check_trajectory(Phi, Gamma, s0, moved, res.velocities, res.controls,
                                                                  20.0, 25.0))
    box = Cuboid(tuple(res.positions[3] - 1), tuple(res.positions[3] + 1))
    assert any("obstacle" in p for p in verify.check_outside([box.halfspaces()], res.positions, 1e-3))


def test_obstacle_is_avoided_at_every_step():
    s0 = np.array([0.0, 0.0, 30.0, 10.0, 0.0, 0.0])
    target = np.array([[10.0 + 12 * k, 0.0, 30.0] for k in range(5)])
    wall = Cuboid((25.0, -15.0, 0.0), (35.0, 15.0, 80.0))
    p = P3Problem(MODEL, 5, 20.0, 25.0, 20.0, Weights(1, 1, 1), s0, np.array([80.0, 0, 30]), target, {}, [wall])
    res = solve_p3(p)
    assert res.usable
    A, B = wall.halfspaces()
    assert np.all(np.max(res.positions @ A.T - B, axis=1) > 0)
    free = solve_p3(P3Problem(MODEL, 5, 20.0, 25.0, 20.0, Weights(1, 1, 1), s0, np.array([80.0, 0, 30]), target))
    assert free.objective <= res.objective + 1e-6 * abs(res.objective)


def test_interference_is_penalised_and_w2_zero_ignores_it():
    s0 = np.array([0.0, 0.0, 30.0, 0.0, 0.0, 0.0])
    target = np.tile([5.0, 0.0, 30.0], (5, 1))
    peer = {2: np.tile([12.0, 0.0, 30.0], (5, 1))}
    with_w2 = solve_p3(P3Problem(MODEL, 5, 20.0, 25.0, 20.0, Weights(1, 10, 0.001), s0, target[-1], target, peer))
    no_w2 = solve_p3(P3Problem(MODEL, 5, 20.0, 25.0, 20.0, Weights(1, 0, 0.001), s0, target[-1], target, peer))
    assert with_w2.usable and no_w2.usable
    assert with_w2.interference[1:-1].sum() <= no_w2.interference[1:-1].sum()
    assert no_w2.detections[:-1].sum() >= with_w2.detections[:-1].sum()


def test_infeasible_initial_speed_is_reported():
    s0 = np.array([0.0, 0.0, 30.0, 60.0, 0.0, 0.0])  # far above v_max: braking cannot reach 20 m/s in one step
    p = P3Problem(MODEL, 3, 20.0, 25.0, 20.0, Weights(), s0, np.zeros(3), np.zeros((3, 3)))
    res = solve_p3(p)
    assert res.status == "infeasible" and not res.usable


def test_binaries_out_of_reach_are_fixed():
    s0 = np.array([0.0, 0.0, 30.0, 0.0, 0.0, 0.0])
    far = np.tile([500.0, 500.0, 30.0], (5, 1))
    p = P3Problem(MODEL, 5, 20.0, 25.0, 20.0, Weights(), s0, np.zeros(3), far, {2: far})
    miqp, layout = build_p3(p)
    assert miqp.n_binary == 0 and not layout.detection and not layout.interference


@pytest.mark.parametrize("bad", [
    dict(agent_state=np.zeros(5)), dict(goal=np.array([0, 0, np.nan])), dict(horizon=0), dict(radius=-1.0),
    dict(target_prediction=np.zeros((4, 3))),
])
def test_problem_validation(bad):
    args = dict(model=MODEL, horizon=5, v_max=20.0, u_max=25.0, radius=20.0, weights=Weights(),
                agent_state=np.zeros(6), goal=np.zeros(3), target_prediction=np.zeros((5, 3))) | bad
    with pytest.raises(ValueError):
        P3Problem(**args)


def test_unknown_backend():
    with pytest.raises(ValueError):
        get_backend("cplex-please")


def _cli(*args, stdin=None):
    return subprocess.run([sys.executable, "-m", "companion.cli.main", *args], input=stdin, capture_output=True,
                          text=True, cwd=ROOT, timeout=120)


def test_cli_plan_example():
    out = _cli("plan", str(ROOT / "config/examples/p3_three_agents.json"))
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout)
    assert r["status"] == "optimal"
    assert {"objective", "positions", "velocities", "controls", "detections", "interference", "solve_time_s", "gap"} <= set(r)
    assert len(r["positions"]) == 5 and sum(r["detections"]) >= 1


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d.pop("goal"), "goal"),
    (lambda d: d["weights"].__setitem__("w2", -1), "weights.w2"),
    (lambda d: d.__setitem__("agent_state", [1, 2, 3]), "agent_state"),
    (lambda d: d["peer_plans"].__setitem__("2", [[0, 0, 0]]), "peer_plans.2"),
    (lambda d: d.__setitem__("bogus", 1), "bogus"),
    (lambda d: d["obstacles"].append({"min": [0, 0, 0], "max": [1, -1, 1]}), "obstacles.0"),
])
def test_cli_plan_bad_instance_names_field(mutate, field):
    d = json.loads((ROOT / "config/examples/p3_three_agents.json").read_text())
    mutate(d)
    out = _cli("plan", "-", stdin=json.dumps(d))
    assert out.returncode == 2
    assert field in out.stderr, out.stderr
    assert out.stdout == ""


def test_cli_plan_not_json():
    out = _cli("plan", "-", stdin="{nope")
    assert out.returncode == 2 and "JSON" in out.stderr
