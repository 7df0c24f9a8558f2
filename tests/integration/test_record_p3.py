"""`record_p3` in lock-step SITL with real processes: every P3 solve of the companions is recorded as a
`trackjam plan` instance that re-solves offline to the same answer (bnb under a QP budget is deterministic)."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from companion.core.planning.p3 import solve_p3
from companion.instances import problem_from_json
from sim_bridge.sitl.bench import _scenario
from sim_bridge.sitl.plan import dump_toml

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_recorded_p3_solves_replay_to_the_recorded_answers(tmp_path: Path) -> None:
    raw = _scenario(2, 4, 5, 11, "bnb", 0, zenoh_base=18900, mavlink_base=26900, qp_limit=60, record_p3=True)
    raw["sitl"]["warmup_s"] = 3.0
    raw["sitl"]["per_solve_budget_s"] = 10.0  # the QP budget ends every solve, never the clock
    sc = tmp_path / "rec.toml"
    sc.write_text(dump_toml(raw))
    run = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "companion.cli.main", "sitl", str(sc), "--out", str(run),
                           "--timeout", "300"], capture_output=True, text=True, cwd=ROOT, timeout=360)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    replayed = 0
    for aid in (1, 2):
        steps = [json.loads(l) for l in (run / "logs" / f"agent{aid}.jsonl").read_text().splitlines()]
        solved = [r for r in steps if "solver_s" in r]
        lines = [json.loads(l) for l in (run / "logs" / f"p3_agent{aid}.jsonl").read_text().splitlines()]
        assert len(lines) == len(solved) >= 4, (len(lines), [sorted(r) for r in steps[:2]])
        assert [l["answer"]["status"] for l in lines] == [r["status"] for r in solved]
        for line in lines:
            assert line["agent"] == aid and line["qp_limit"] == 60
            ws = None if line["warm_start"] is None else np.asarray(line["warm_start"], float)
            res = solve_p3(problem_from_json(line["instance"]), warm_start=ws, qp_limit=line["qp_limit"])
            assert res.status == line["answer"]["status"], line["request_id"]
            if line["answer"]["objective"] is not None:
                assert res.objective == pytest.approx(line["answer"]["objective"], rel=1e-9, abs=1e-9)
            replayed += 1
    assert replayed >= 8
