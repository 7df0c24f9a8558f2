"""`trackjam plan` with the default backend loads only the disjunctive path (CLI start-up, docs/planner.md)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

PROBE = """
import contextlib, io, sys
from companion.cli.main import main
with contextlib.redirect_stdout(io.StringIO()):
    rc = main(["plan", "config/examples/p3_three_agents.json"])
heavy = [m for m in ("companion.core.planning.miqp", "companion.core.planning.trajectory", "pydantic", "scipy",
                     "pyscipopt", "gurobipy", "casadi", "zenoh") if m in sys.modules]
print(rc, heavy)
"""


def test_plan_with_bnb_loads_no_miqp_form_nor_heavy_packages() -> None:
    out = subprocess.run([sys.executable, "-c", PROBE], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "0 []"
