"""The structured branch-and-bound for P3 against the MIQP backends (exactness) and under deadlines."""
from __future__ import annotations

import dataclasses
import importlib.util

import numpy as np
import pytest

from companion.bench.instances import make_scenario, sequential_round
from companion.core.geometry import Cuboid
from companion.core.planning.backends.bnb import branch_and_bound
from companion.core.planning.p3 import Weights, p3_disjunctive, solve_p3

HAVE_GUROBI = importlib.util.find_spec("gurobipy") is not None


def _rel(a: float, b: float) -> float:
    return abs(a - b) / max(1.0, abs(b))


def _round(seed: int, n: int, T: int, family: str, obstacles: int, w3: float,  # type: ignore[no-untyped-def]
           p1_backend: str = "scip"):
    sc = make_scenario(np.random.default_rng(seed), n, T, family, obstacles, Weights(w3=w3), p1_backend=p1_backend)
    return sequential_round(sc, lambda p: solve_p3(p, backend="bnb"))


VARIED = [
    # seed, agents, T, family, obstacles, w3
    (21, 3, 3, "clustered", 0, 1.0),
    (22, 3, 3, "clustered", 2, 0.001),
    (23, 4, 5, "clustered", 0, 0.001),
    (24, 4, 5, "clustered", 3, 1.0),
    (25, 3, 5, "random", 2, 0.001),
    (26, 5, 3, "clustered", 1, 0.001),
]


@pytest.mark.parametrize("seed,n,T,family,obstacles,w3", VARIED)
def test_bnb_matches_scip(seed: int, n: int, T: int, family: str, obstacles: int, w3: float) -> None:
    for problem, result in _round(seed, n, T, family, obstacles, w3):
        ref = solve_p3(problem, backend="scip")
        if result.status == "recovery":  # a peer's plan inside d_min of the fixed first step: no plan keeps it
            assert ref.status == "infeasible"
            continue
        assert result.status == "optimal", result.message
        assert ref.status == "optimal"
        assert _rel(result.objective, ref.objective) < 1e-6
        # The claimed objective is what the plan scores by the geometry (independent count).
        w = problem.weights
        score = w.w3 * np.sum((result.positions[-1] - problem.goal) ** 2) - w.w1 * result.detections[:-1].sum() \
            + w.w2 * result.interference[:-1].sum() + problem.tie_break * np.sum(result.controls ** 2)
        assert abs(score - result.objective) < 1e-6 * max(1.0, abs(score))


@pytest.mark.slow
@pytest.mark.parametrize("seed,obstacles,w3", [(32, 2, 0.001)])
def test_bnb_matches_scip_long_horizon(seed: int, obstacles: int, w3: float) -> None:
    # the target's T = 10 P1 with obstacles takes SCIP ~50 s; the exact structured P1 draws it in ms
    for problem, result in _round(seed, 2, 10, "random", obstacles, w3, p1_backend="bnb"):
        ref = solve_p3(problem, backend="scip", time_limit=120)
        assert result.status == "optimal" and ref.status == "optimal"
        assert _rel(result.objective, ref.objective) < 1e-6


@pytest.mark.skipif(not HAVE_GUROBI, reason="gurobipy not installed")
@pytest.mark.parametrize("seed,n,T,family,obstacles,w3", VARIED[:4])
def test_bnb_matches_gurobi(seed: int, n: int, T: int, family: str, obstacles: int, w3: float) -> None:
    compared = 0
    for problem, result in _round(seed, n, T, family, obstacles, w3):
        if result.status == "recovery":
            continue
        ref = solve_p3(problem, backend="gurobi")
        if ref.status == "error" and "size-limited" in ref.message:
            continue  # over the pip licence
        assert ref.status == "optimal"
        assert _rel(result.objective, ref.objective) < 1e-6
        compared += 1
    if not compared:
        pytest.skip("every instance over the Gurobi pip licence size limit")


def test_time_limit_returns_incumbent_with_gap() -> None:
    # A hard one: 7 agents packed round the target, small w3 (many near-ties).
    rounds = _round(41, 7, 5, "clustered", 2, 0.001)
    problem = max(rounds, key=lambda pr: pr[1].extra["qps"])[0]
    exact = solve_p3(problem, backend="bnb")
    dq = p3_disjunctive(problem)
    ticks = iter(range(10**9))
    # A clock that jumps a second per read: the limit expires right after the root.
    res = branch_and_bound(dq, time_limit=0.5, clock=lambda: float(next(ticks)))
    assert res.U is not None, "never nothing"
    assert res.status in ("time_limit", "optimal")
    assert res.objective >= exact.objective - 1e-6 * max(1.0, abs(exact.objective))
    assert res.bound <= exact.objective + 1e-6 * max(1.0, abs(exact.objective))
    assert res.gap is not None and res.gap >= 0.0
    limited = solve_p3(problem, backend="bnb", time_limit=1e-6)
    assert limited.usable and limited.status in ("time_limit", "optimal")


def test_unavoidable_obstacle_is_infeasible() -> None:
    sc = make_scenario(np.random.default_rng(5), 1, 3, "random")
    p1 = sc.agent_states[0, :3] + sc.agent_states[0, 3:]  # first-step position is fixed by the state
    box = Cuboid(tuple((p1 - 2.0).tolist()), tuple((p1 + 2.0).tolist()))
    problem = sc.p3(0, {})
    problem = type(problem)(**{**problem.__dict__, "obstacles": [box]})
    res = solve_p3(problem, backend="bnb")
    assert res.status == "recovery" and res.usable  # the drone's solver plans the least violation, and says so
    assert solve_p3(problem, backend="scip").status == "infeasible"


def test_position_maps_match_rollout(rng: np.random.Generator) -> None:
    from companion.core.models import PointMassModel
    from companion.core.planning.condensed import position_maps

    model = PointMassModel(0.5, 0.3, 2.0)
    s0, U = rng.normal(size=6), rng.normal(size=(7, 3))
    a, G, c, V = position_maps(model, s0, 7)
    states = model.rollout(s0, U)
    np.testing.assert_allclose(a + G @ U.ravel(), states[:, 0:3], atol=1e-12)
    np.testing.assert_allclose(c + V @ U.ravel(), states[:, 3:6], atol=1e-12)


def test_default_backend_is_bnb_and_plan_cli_uses_it(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import json

    from companion.cli.main import main
    from companion.instances import problem_to_instance

    (problem, _), *_ = _round(51, 2, 3, "clustered", 0, 1.0)
    path = tmp_path / "p3.json"
    path.write_text(json.dumps(problem_to_instance(problem)))
    assert main(["plan", str(path)]) == 0
    assert solve_p3(problem).backend == "bnb"


def test_open_node_limit_stops_like_a_deadline(monkeypatch: pytest.MonkeyPatch) -> None:
    import companion.core.planning.backends.bnb as bnb

    rounds = _round(41, 7, 5, "clustered", 2, 0.001)
    problem, exact = max(rounds, key=lambda pr: pr[1].extra["qps"])
    monkeypatch.setattr(bnb, "MAX_OPEN_NODES", 3)
    res = bnb.branch_and_bound(p3_disjunctive(problem), probe_after=None)
    assert res.U is not None and res.status in ("time_limit", "optimal")
    assert res.objective >= exact.objective - 1e-6 * max(1.0, abs(exact.objective))


def test_qp_budget_is_deterministic_bounded_and_never_worse_than_its_hint() -> None:
    rounds = _round(41, 7, 5, "clustered", 2, 0.001)
    problem, exact = max(rounds, key=lambda pr: pr[1].extra["qps"])
    assert exact.extra["qps"] > 60  # hard enough that the budgets below bind
    hint = np.zeros((problem.horizon, 3))
    dq = p3_disjunctive(problem)
    from companion.core.planning.backends.bnb import _incumbent_from_hint

    hinted = _incumbent_from_hint(dq, hint)
    values = []
    for limit in (1, 10, 40):
        a = solve_p3(problem, backend="bnb", qp_limit=limit, warm_start=hint)
        b = solve_p3(problem, backend="bnb", qp_limit=limit, warm_start=hint)
        assert a.usable and a.status == "time_limit", a.message
        assert "QP budget" in a.message or "nodes" in a.message
        assert a.extra["qps"] <= limit + 1  # the greedy dive may add one when no incumbent exists yet
        assert np.array_equal(a.controls, b.controls) and a.objective == b.objective  # same work, same plan
        assert a.objective >= exact.objective - 1e-6 * max(1.0, abs(exact.objective))
        if hinted is not None:
            assert a.objective <= hinted[0] + 1e-9
        values.append(a.objective)
    assert values[0] >= values[1] >= values[2]  # more budget never loses the incumbent
    big = solve_p3(problem, backend="bnb", qp_limit=10 * exact.extra["qps"])
    assert big.status == "optimal" and _rel(big.objective, exact.objective) < 1e-9


def test_budgeted_plans_always_pass_verification() -> None:
    """A search stopped by its budget flies a node's plan: its objective must be what that plan scores
    (a fixed "pay" option the plan happens to clear costs nothing), else verification rejects it."""
    sc = make_scenario(np.random.default_rng(11), 9, 5, "clustered", 0, Weights(w1=10.0, w2=7.0), p1_backend="bnb")
    problems = [p for p, _ in sequential_round(sc, lambda p: solve_p3(p, backend="bnb", qp_limit=100))]
    for limit in (5, 20, 60, 100):
        for problem in problems:
            res = solve_p3(problem, backend="bnb", qp_limit=limit)
            assert res.usable, f"qp_limit {limit}: {res.status} {res.message}"


@pytest.mark.parametrize("seed,n,T,family,obstacles,w3", [VARIED[2], VARIED[3], VARIED[5]])
def test_warm_start_keeps_the_optimum(seed: int, n: int, T: int, family: str, obstacles: int, w3: float) -> None:
    from companion.pipeline import shifted_controls

    from companion.core.planning.backends.bnb import _incumbent_from_hint

    rng = np.random.default_rng(seed)
    for problem, cold in _round(seed, n, T, family, obstacles, w3):
        if cold.status == "recovery":
            continue
        dq = p3_disjunctive(problem)
        start = _incumbent_from_hint(dq, cold.controls)
        assert start is not None and _rel(start[0], cold.objective) < 1e-9  # the optimum itself is a valid incumbent
        hints = [cold.controls, shifted_controls(cold.controls, T),
                 rng.uniform(-problem.u_max, problem.u_max, (T, 3)),  # usually breaks a bound: ignored
                 np.full((T, 3), np.nan), np.zeros((T + 1, 3))]  # not a plan: ignored
        for hint in hints:
            warm = solve_p3(problem, backend="bnb", warm_start=hint)
            assert warm.status == "optimal", warm.message
            assert _rel(warm.objective, cold.objective) < 1e-9
            again = solve_p3(problem, backend="bnb", warm_start=hint)
            assert np.array_equal(again.controls, warm.controls)  # deterministic


def test_shifted_controls() -> None:
    from companion.pipeline import shifted_controls

    c = np.arange(15.0).reshape(5, 3)
    np.testing.assert_array_equal(shifted_controls(c, 5), np.vstack([c[1:], c[-1:]]))
    assert shifted_controls(None, 5) is None and shifted_controls(c, 4) is None


def test_partitioned_children_keep_the_optimum_and_cut_nodes(monkeypatch: pytest.MonkeyPatch) -> None:
    """Children that partition the options' regions (bnb.PARTITION) and are solved when made (bnb.EAGER)
    return the same optimum as overlapping, lazily bounded children, in no more nodes over each round and
    fewer over the four (with the airframe's envelope the rounds are small: 113/113, 40/40, 71/64, 50/50
    nodes plain/split on seeds 11–14; 9089/2880, 97/74, 303/116, 1469/864 without it)."""
    from companion.core.planning.backends import bnb

    total_plain = total_split = 0
    for seed in (11, 12, 13, 14):
        plain, split = [], []
        for problem, _ in _round(seed, 9, 5, "clustered", 0, 1.0):
            dq = p3_disjunctive(dataclasses.replace(problem, tie_break=0.0))  # the counts above: the paper's objective
            with monkeypatch.context() as m:
                m.setattr(bnb, "PARTITION", False)
                m.setattr(bnb, "EAGER", False)
                plain.append(bnb.branch_and_bound(dq))
            split.append(bnb.branch_and_bound(dq))
        for a, b in zip(plain, split):
            assert a.status == b.status
            if a.status == "optimal":
                assert _rel(a.objective, b.objective) < 2 * bnb.PROOF_GAP  # each proved to the gap
        assert sum(r.nodes for r in split) <= sum(r.nodes for r in plain), seed
        total_plain += sum(r.nodes for r in plain)
        total_split += sum(r.nodes for r in split)
    assert total_split < total_plain


def test_a_budgeted_search_without_a_hint_dives_to_a_plan() -> None:
    """Instance 16 of the stored companion-like group: best-first alone ends 60 QPs without an incumbent;
    the first dive (bnb.DIVE) gives one within the budget."""
    import json
    from pathlib import Path

    from companion.core.planning.backends import bnb
    from companion.instances import problem_from_json

    stored = json.loads((Path(__file__).resolve().parents[1] / "data" / "search_instances.json").read_text())
    dq = p3_disjunctive(problem_from_json(stored["c9T5tp"][16]))
    res = bnb.branch_and_bound(dq, qp_limit=60)
    assert res.U is not None and res.objective is not None and np.isfinite(res.objective)
    assert res.qps <= 61


def test_a_budget_too_small_for_the_probe_goes_to_the_search(monkeypatch: pytest.MonkeyPatch) -> None:
    """Instance 4 of the stored c9T5w1 group with the paper's boxes only (no airframe envelope, which makes it easy):
    probing after 30 nodes (516 QPs, one per option with rows) does not fit what is left of a 150- or a 600-QP
    budget; cut short it drops nothing and leaves the restarted search no QPs (time_limit at 151 / 601 QPs), while
    the search carried on proves the optimum in 140 (bnb.PROBE_FITS)."""
    import dataclasses
    import json
    from pathlib import Path

    from companion.core.planning.backends import bnb
    from companion.instances import problem_from_json

    stored = json.loads((Path(__file__).resolve().parents[1] / "data" / "search_instances.json").read_text())
    # the paper's objective (no tie-break): with ε‖U‖² the search carried on proves it at once either way
    dq = p3_disjunctive(dataclasses.replace(problem_from_json(stored["c9T5w1"][4]), envelope=None, tie_break=0.0))
    assert 150 < bnb._probe_cost(dq) < 600
    for budget in (150, 600):
        res = bnb.branch_and_bound(dq, qp_limit=budget)
        assert res.status == "optimal" and res.qps <= 150
        with monkeypatch.context() as m:
            m.setattr(bnb, "PROBE_FITS", False)
            cut = bnb.branch_and_bound(dq, qp_limit=budget)
        assert cut.status == "time_limit" and cut.objective > res.objective + 0.5
    exact = bnb.branch_and_bound(dq)
    assert exact.status == "optimal" and _rel(exact.objective, res.objective) < 2 * bnb.PROOF_GAP


def _recorded_sitl9() -> list[tuple[object, np.ndarray | None]]:
    """Eight P3 solves of a recorded 9-agent lock-step SITL run (`trackjam bench companion --agents 9
    --record-p3`, every 46th line from the 6th), with their warm starts: instances the drones meet."""
    import json
    from pathlib import Path

    from companion.instances import problem_from_json

    path = Path(__file__).resolve().parents[1] / "data" / "recorded_p3_sitl9.jsonl"
    out = []
    for line in path.read_text().splitlines():
        x = json.loads(line)
        hint = None if x["warm_start"] is None else np.asarray(x["warm_start"], float).reshape(-1)
        out.append((p3_disjunctive(problem_from_json(x["instance"])), hint))
    return out


def test_neighbourhoods_give_better_plans_under_the_drones_budget(monkeypatch: pytest.MonkeyPatch) -> None:
    """At the companion's 150 QPs the search stays far from a proof on the drones' instances (gaps of 70–250
    objective units at 45 QPs); searching the incumbent's one-step neighbourhoods (bnb.NEIGHBOURHOODS) with the
    rest of the budget finds better plans: 7 of these 8 better, none worse, the sum 761.6 → 566.1. Each plan is
    what it scores and keeps the budget (a solve with no incumbent may overrun it to its first plan, as without)."""
    from companion.core.planning.backends import bnb

    plain, lns = [], []
    for dq, hint in _recorded_sitl9():
        with monkeypatch.context() as m:
            m.setattr(bnb, "NEIGHBOURHOODS", False)
            a = bnb.branch_and_bound(dq, hint=hint, qp_limit=150)
        b = bnb.branch_and_bound(dq, hint=hint, qp_limit=150)
        for r in (a, b):
            assert r.U is not None and r.objective is not None and r.status == "time_limit"
            value, _ = bnb._price(dq, r.U)
            assert abs(value - r.objective) <= 1e-9 * max(1.0, abs(value))
            assert r.qps <= 150 + bnb.DIVE_QPS
        plain.append(a.objective)
        lns.append(b.objective)
    better = sum(b < a - 1e-6 for a, b in zip(plain, lns))
    worse = sum(b > a + 1e-6 for a, b in zip(plain, lns))
    assert better >= 5 and worse <= 1, (plain, lns)
    assert sum(lns) < 0.9 * sum(plain)


def test_neighbourhoods_leave_a_small_gap_to_the_proof(monkeypatch: pytest.MonkeyPatch) -> None:
    """A gap of a few decisions' worth (≤ NEIGHBOURHOOD_GAP × the largest option cost) at 30 % of the budget is
    left to the proof: the stored c9T5w1 instances the plain search proves within 150 QPs stay proved, the same
    optimum (with the neighbourhoods whatever the gap, 3 of those 17 end the budget unproved)."""
    import json
    from pathlib import Path

    from companion.core.planning.backends import bnb
    from companion.instances import problem_from_json

    stored = json.loads((Path(__file__).resolve().parents[1] / "data" / "search_instances.json").read_text())
    proved = lost_without_gate = 0
    for x in stored["c9T5w1"]:
        dq = p3_disjunctive(problem_from_json(x))
        with monkeypatch.context() as m:
            m.setattr(bnb, "NEIGHBOURHOODS", False)
            plain = bnb.branch_and_bound(dq, qp_limit=150)
        if plain.status != "optimal":
            continue
        proved += 1
        res = bnb.branch_and_bound(dq, qp_limit=150)
        assert res.status == "optimal" and _rel(res.objective, plain.objective) < 2 * bnb.PROOF_GAP
        with monkeypatch.context() as m:
            m.setattr(bnb, "NEIGHBOURHOOD_GAP", 0.0)
            lost_without_gate += bnb.branch_and_bound(dq, qp_limit=150).status != "optimal"
    assert proved >= 15
    assert lost_without_gate >= 1  # the gate is what keeps them
