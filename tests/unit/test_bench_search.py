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
