"""`python -m companion.bench.planner_search` solves the stored instance set and reports the search's work."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_search_bench_proves_the_stored_T10_group(tmp_path: Path) -> None:
    out_json = tmp_path / "rows.json"
    out = subprocess.run([sys.executable, "-m", "companion.bench.planner_search", "--only", "c3T10", "--json",
                          str(out_json)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    rows = json.loads(out_json.read_text())
    assert [r["i"] for r in rows] == [0, 1, 2] and all(r["status"] == "optimal" for r in rows), out.stdout
    assert all(r["nodes"] >= 1 and r["qps"] >= 1 for r in rows)
    assert "c3T10" in out.stdout


def test_search_bench_names_an_unknown_group() -> None:
    out = subprocess.run([sys.executable, "-m", "companion.bench.planner_search", "--only", "nope"], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode != 0 and "unknown group 'nope'" in out.stderr


def test_search_bench_budgets_report_regret_against_the_proved_optimum(tmp_path: Path) -> None:
    """c3T10: some instance is not proved in 10 QPs, all three are in 1000; at a budget every instance's regret is ≥ 0
    and 0 where the budgeted solve proved its plan optimal."""
    out_json = tmp_path / "rows.json"
    out = subprocess.run([sys.executable, "-m", "companion.bench.planner_search", "--only", "c3T10", "--budgets", "10",
                          "1000", "--json", str(out_json)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    rows = json.loads(out_json.read_text())
    for r in rows:
        for q in (10, 1000):
            b = r[f"at{q}qp"]
            assert b["qps"] <= q and b["objective"] is not None
            assert b["objective"] >= r["objective"] - 1e-6 * max(1.0, abs(r["objective"]))
            if b["status"] == "optimal":
                assert abs(b["objective"] - r["objective"]) <= 1e-6 * max(1.0, abs(r["objective"]))
    assert all(r["at1000qp"]["status"] == "optimal" for r in rows)
    assert any(r["at10qp"]["status"] == "time_limit" for r in rows)
    assert "at 10 QPs: optimal" in out.stdout and "at 1000 QPs: optimal 3 of 3, regret mean 0.00" in out.stdout


def test_recorded_replay_gives_the_recorded_answers(tmp_path: Path) -> None:
    """`--recorded`: lines in the companions' `record_p3` form (here from stored instances, solved as the
    companion solves them) replay to the recorded status and objective at the recorded budget."""
    import numpy as np

    from companion.core.planning.p3 import solve_p3
    from companion.instances import problem_from_json, problem_to_instance

    stored = json.loads((ROOT / "tests" / "data" / "search_instances.json").read_text())["c9T5tp"][:4]
    logs = tmp_path / "run" / "logs"
    logs.mkdir(parents=True)
    lines, warm = [], None
    for k, raw in enumerate(stored):
        problem = problem_from_json(raw)
        res = solve_p3(problem, warm_start=warm, qp_limit=20)
        lines.append({"agent": 1, "request_id": k, "sim_time": float(k), "instance": problem_to_instance(problem),
                      "warm_start": None if warm is None else warm.tolist(), "qp_limit": 20, "time_limit_s": None,
                      "answer": {"status": res.status, "objective": res.objective if res.usable else None,
                                 "solve_time_s": res.solve_time_s}})
        warm = None if res.controls is None else np.vstack([res.controls[1:], res.controls[-1:]])
    (logs / "p3_agent1.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    out_json = tmp_path / "rows.json"
    out = subprocess.run([sys.executable, "-m", "companion.bench.planner_search", "--recorded", str(tmp_path),
                          "--budgets", "20", "2000", "--exact-time", "2", "--json", str(out_json)],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "recorded: 4 P3 solves of 1 agents" in out.stdout
    assert "replay at the recorded 20 QPs: the recorded status and objective in 4 of 4" in out.stdout, out.stdout
    rows = json.loads(out_json.read_text())
    for r in rows:  # the exact reference is never worse than a budgeted solve of the same instance
        for q in (20, 2000):
            b = r[f"at{q}qp"]
            assert b["qps"] <= q
            if r["status"] == "optimal" and b["objective"] is not None:
                assert b["objective"] >= r["objective"] - 1e-6 * max(1.0, abs(r["objective"]))
