"""`trackjam bench budget` prints the budget's cost against the exact optimum, measured in the same run."""
from __future__ import annotations

import re
import subprocess
import sys


def test_budget_bench_prints_regret_rows_and_a_large_budget_is_exact() -> None:
    out = subprocess.run([sys.executable, "-m", "companion.cli.main", "bench", "budget", "--trials", "1", "--agents", "3",
                          "--limits", "2", "100000", "--slots-ms", "5000"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    rows = {m.group(1): m.group(0).split() for m in re.finditer(r"^\s*(exact|\d+)\s+[\d.]+.*$", out.stdout, re.M)}
    assert set(rows) == {"exact", "2", "100000"}, out.stdout
    big = rows["100000"]
    assert float(big[4]) == 0.0 and float(big[6]) == 1.0 and big[7] == "0", out.stdout  # no regret, all exact
    assert float(rows["2"][4]) >= 0.0  # a budget never beats the optimum
    slot = re.search(r"^\s*5000ms\s+([\d.]+)\s+[\d.]+\s+[\d.]+\s+([\d.]+)", out.stdout, re.M)
    assert slot is not None and float(slot.group(2)) >= 0.0, out.stdout  # the time-slot row, never below the optimum
