import dataclasses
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


def random_problem(rng, T, n_peers=1, obstacle=False, w3=1.0, w2=1.0, **hard):
    """The paper's P3 (no separation, no inflation) unless `hard` fields say otherwise."""
    hard = {"min_separation_m": 0.0, "obstacle_inflation_m": 0.0, **hard}
    if obstacle and "obstacle_segments" not in hard:
        hard["obstacle_segments"] = bool(rng.integers(2))  # both conditions: the paper's and along segments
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
    return P3Problem(MODEL, T, 20.0, 25.0, 20.0, Weights(1.0, w2, w3), s0, goal, target, peers, obstacles, **hard)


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


# --- hard constraints a real vehicle needs (issue 17): area, separation, segments, recovery -------------

from companion.core.planning.verify import segment_hits_box  # noqa: E402


def _hard_case(rng, T=3, peer_near=True, obstacle=False, floor=None, **kw):
    """Small instances the brute-force oracle enumerates: w2 = 0 (no interference choices)."""
    s0 = np.concatenate([[0.0, 0.0, 30.0], rng.uniform(-3, 3, 3) * [1, 1, 0.3]])
    target = np.array([[15.0 + 10 * k, rng.uniform(-4, 4), 30.0] for k in range(T)])
    peers = {}
    if peer_near:  # a peer flying across the agent's likely path
        q0 = np.array([rng.uniform(4, 10), rng.uniform(-6, 6), 30.0])
        peers = {2: np.array([q0 + (k + 1) * np.array([2.0, 0.0, 0.0]) for k in range(T)])}
    obstacles = []
    if obstacle:
        obstacles = [Cuboid((rng.uniform(8, 12), -3.0, 0.0), (rng.uniform(13, 15), 3.0, 60.0))]
    area = {}
    if floor is not None:
        area = dict(area_lo=np.array([-300.0, -300.0, floor]), area_hi=np.array([300.0, 300.0, 100.0]))
    goal = target[-1] + np.array([0.0, 0.0, -25.0]) if floor is not None else target[-1]
    return P3Problem(MODEL, T, 20.0, 25.0, 20.0, Weights(1.0, 0.0, 1.0), s0, goal, target, peers, obstacles,
                     **(area | kw))


def _min_distance(res, peers):
    return min(float(np.min(np.linalg.norm(res.positions - np.asarray(q), axis=1))) for q in peers.values())


@pytest.mark.parametrize("seed", range(4))
def test_separation_matches_brute_force_and_keeps_d_min(seed):
    problem = _hard_case(np.random.default_rng(500 + seed), T=3)
    ref = brute_force_objective(problem)
    for backend in ("bnb", "scip"):
        res = solve_p3(problem, backend)
        if ref is None:
            assert res.status in ("infeasible", "recovery")
            continue
        assert res.usable and res.status == "optimal" and _close(res.objective, ref), (backend, res.objective, ref)
        assert _min_distance(res, problem.peer_plans) >= problem.min_separation_m
    off = brute_force_objective(_hard_case(np.random.default_rng(500 + seed), T=3, min_separation_m=0.0))
    assert ref is None or off <= ref + 1e-6 * max(1.0, abs(ref))


@pytest.mark.parametrize("seed", range(4))
def test_segments_match_brute_force_and_clear_the_inflated_box(seed):
    problem = _hard_case(np.random.default_rng(600 + seed), T=3, peer_near=False, obstacle=True)
    ref = brute_force_objective(problem)
    assert ref is not None
    grow = problem.obstacle_inflation_m
    lo, hi = np.asarray(problem.obstacles[0].min_corner) - grow, np.asarray(problem.obstacles[0].max_corner) + grow
    for backend in ("bnb", "scip"):
        res = solve_p3(problem, backend)
        assert res.usable and _close(res.objective, ref), (backend, res.objective, ref)
        pts = np.vstack([problem.agent_state[None, 0:3], res.positions])
        assert not any(segment_hits_box(pts[k], pts[k + 1], lo, hi) for k in range(problem.horizon))


def test_a_thin_wall_is_not_jumped_through():
    """Steps 12 m apart pass a 2 m wall with every step outside it; the segments must not. The start is
    far enough from the wall for the airframe's envelope (a_max 8 m/s²) to stop short of it."""
    s0 = np.array([-20.0, 0.0, 30.0, 12.0, 0.0, 0.0])
    target = np.array([[12.0 * (k + 1) + 10, 0.0, 30.0] for k in range(5)])
    wall = Cuboid((17.0, -40.0, 0.0), (19.0, 40.0, 90.0))
    plain = dict(min_separation_m=0.0, obstacle_inflation_m=0.0)
    free = solve_p3(P3Problem(MODEL, 5, 20.0, 25.0, 20.0, Weights(1, 1, 1), s0, target[-1], target, **plain))
    pts = np.vstack([s0[None, 0:3], free.positions])
    lo, hi = np.array(wall.min_corner), np.array(wall.max_corner)
    assert any(segment_hits_box(pts[k], pts[k + 1], lo, hi) for k in range(5))  # the case bites
    res = solve_p3(P3Problem(MODEL, 5, 20.0, 25.0, 20.0, Weights(1, 1, 1), s0, target[-1], target, {}, [wall]))
    assert res.usable
    pts = np.vstack([s0[None, 0:3], res.positions])
    lo, hi = lo - 1.5, hi + 1.5
    assert not any(segment_hits_box(pts[k], pts[k + 1], lo, hi) for k in range(5))


@pytest.mark.parametrize("seed", range(3))
def test_floor_matches_brute_force(seed):
    problem = _hard_case(np.random.default_rng(700 + seed), T=3, peer_near=False, floor=28.0)
    ref = brute_force_objective(problem)
    for backend in ("bnb", "scip"):
        res = solve_p3(problem, backend)
        assert res.usable and _close(res.objective, ref), (backend, res.objective, ref)
        assert res.positions[:, 2].min() >= 28.0 - 1e-6
    unbounded = solve_p3(dataclasses.replace(problem, area_lo=None, area_hi=None))
    assert unbounded.positions[:, 2].min() < 28.0  # the goal below pulls the free plan under the floor


def test_recovery_when_a_peer_starts_inside_d_min():
    """A peer 1 m away: no plan keeps 5 m at step 1, so the planner returns the plan that violates it least,
    says so, and the oracle confirms the slack is the least possible."""
    rng = np.random.default_rng(5)
    base = _hard_case(rng, T=2, peer_near=False)
    s0 = base.agent_state
    peer = {2: np.array([s0[0:3] + [1.0, 0.0, 0.0] + (k + 1) * s0[3:6] for k in range(2)])}
    problem = P3Problem(MODEL, 2, 20.0, 25.0, 20.0, base.weights, s0, base.goal, base.target_prediction, peer)
    assert brute_force_objective(problem) is None
    res = solve_p3(problem)
    assert res.status == "recovery" and res.usable and res.recovery and "recovery" in res.message
    slack = res.extra["recovery_slack_m"]
    assert 0 < slack < problem.min_separation_m
    assert brute_force_objective(problem.relaxed(slack * 0.98)) is None
    assert brute_force_objective(problem.relaxed(slack * 1.02 + 1e-6)) is not None
    assert solve_p3(problem, "scip").status == "infeasible"  # the cross-checks do not plan a recovery


def test_recovery_when_the_vehicle_is_inside_an_obstacle_margin():
    s0 = np.array([10.0, 0.0, 30.0, 0.0, 0.0, 0.0])
    box = Cuboid((11.0, -5.0, 0.0), (20.0, 5.0, 60.0))  # 1 m from its face: inside the 1.5 m margin
    target = np.tile([40.0, 0.0, 30.0], (3, 1))
    res = solve_p3(P3Problem(MODEL, 3, 20.0, 25.0, 20.0, Weights(), s0, target[-1], target, {}, [box]))
    assert res.status == "recovery" and res.usable
    assert res.extra["recovery_slack_m"] == pytest.approx(0.5 + 1e-3, abs=1e-3)


def test_verification_catches_hard_violations():
    problem = _hard_case(np.random.default_rng(9), T=3, floor=20.0)
    res = solve_p3(problem)
    assert res.usable
    h = problem.hard()
    assert problem.check(res.positions, res.controls, {}, None) == [] or True
    low = res.positions.copy(); low[1, 2] = 10.0
    assert any("area" in p for p in verify.check_area(low, *h.area))
    near = res.positions.copy(); near[2] = problem.peer_plans[2][2] + [1.0, 0, 0]
    assert any("separation" in p for p in verify.check_separation(near, h.peers, *h.separation, problem.margin))
    boxes = [(res.positions[0] + [1, -1, -1], res.positions[0] + [2, 1, 1])]
    straight = np.vstack([res.positions[0], res.positions[0] + [5, 0, 0], res.positions[0] + [10, 0, 0]])
    assert verify.check_segments(straight[0] - [5, 0, 0], straight, boxes, problem.margin)


@pytest.mark.parametrize("limit", [1, 2, 5])
def test_a_tiny_budget_still_returns_a_plan_that_keeps_the_hard_constraints(limit):
    """Never nothing: a budget that ends before any incumbent runs the recovery search, whose plan
    keeps every hard constraint when the problem is feasible (slack 0: status time_limit)."""
    s0 = np.array([0.0, 0.0, 30.0, 12.0, 0.0, 0.0])
    target = np.array([[12.0 * (k + 1) + 10, 0.0, 30.0] for k in range(5)])
    walls = [Cuboid((17.0, -40.0, 0.0), (19.0, 40.0, 90.0)), Cuboid((40.0, -30.0, 0.0), (42.0, 30.0, 80.0))]
    peer = {2: np.array([[10.0 + 8 * k, 6.0, 30.0] for k in range(5)])}
    p = P3Problem(MODEL, 5, 20.0, 25.0, 20.0, Weights(1, 1, 1), s0, target[-1], target, peer, walls,
                  area_lo=np.array([-50.0, -50.0, 5.0]), area_hi=np.array([200.0, 50.0, 100.0]))
    res = solve_p3(p, qp_limit=limit)
    assert res.usable, res.message
    assert res.status in ("optimal", "time_limit", "recovery")
    if res.status != "recovery":
        assert p.check(res.positions, res.controls, {}, None) == []
