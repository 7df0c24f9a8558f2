"""A short seeded closed loop end to end: metrics within the golden file's tolerances, same seed ⇒ same report.

The golden file (tests/golden/ci_short.json) is readable JSON: each metric with its
value and absolute tolerance. Regenerate it after an intended behaviour change with
`python -m tests.test_experiment_e2e` and review the diff.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.cli.main import main
from sim_bridge.experiment.runner import run_experiment
from sim_bridge.experiment.scenario import load_scenario
from sim_bridge.report.recording import Recording
from sim_bridge.report.report import build_report, strip_timing

pytestmark = pytest.mark.slow  # a closed loop with MIQP solves: ~30-90 s on a loaded 2-core machine

HERE = Path(__file__).resolve().parent
SCENARIO = HERE / "data" / "short_scenario.toml"
GOLDEN = HERE / "golden" / "ci_short.json"

# metric -> absolute tolerance (counts per step, metres, steps)
TOLERANCES = {
    "mean_detections_per_step": 0.35,
    "mean_interference_per_step": 0.35,
    "mean_tracking_error_m": 1.0,
    "mean_tracking_error_after_interception_m": 1.0,
    "first_detection_step": 1,
    "target_landed_step": 2,
    "steps_with_detection": 2,
}


@pytest.fixture(scope="module")
def short_run() -> tuple[Recording, dict[str, Any]]:
    rec = run_experiment(load_scenario(SCENARIO))
    return rec, build_report(rec)


def test_metrics_match_golden(short_run: tuple[Recording, dict[str, Any]]) -> None:
    _, report = short_run
    golden = json.loads(GOLDEN.read_text(encoding="utf-8"))
    s = report["summary"]
    for key, ref in golden["summary"].items():
        got = s[key]
        if ref["value"] is None:
            assert got is None, key
        else:
            assert got is not None and abs(got - ref["value"]) <= ref["abs_tol"], (key, got, ref)


def test_report_schema_and_behaviour(short_run: tuple[Recording, dict[str, Any]]) -> None:
    rec, report = short_run
    s, ps = report["summary"], report["per_step"]
    assert s["steps"] == 10 and s["agents"] == 3
    for key in ("median", "p95", "max"):
        assert s["solve_ms"][key] > 0
    assert len(ps["detections"]) == 10 and all(len(r) == 3 for r in ps["detections"])
    assert len(ps["tracking_error_m"]) == 10 and np.asarray(ps["solve_ms"]).shape == (10, 3)
    assert s["plan_fallbacks"] == 0
    # the in-process runner flies every plan exactly: no plan-following error (SITL's autopilots have one)
    assert s["plan_follow_error_m"]["all"]["max"] < 1e-6 and len(ps["plan_follow_error_m"]) == 10
    # fail-safe (K = 5): the target lands only after 5 consecutive jammed steps, then descends
    k = s["target_landed_step"]
    # the team intercepts and tracks while the target flies P1 to its goal (after the fail-safe the
    # agents' P1 motion model no longer holds and the error grows: see README)
    assert s["first_detection_step"] is not None and np.mean(ps["tracking_error_m"][: k + 1]) < 5.0
    assert k is not None and k >= 4
    jammed = [any(r) for r in ps["detections"]]
    assert all(jammed[k - 4: k + 1])
    z = rec.target_true[:, 2]
    assert z[-1] < z[k] - 5.0
    # every interference pair is between two distinct agent ids and symmetric (equal radii)
    for row in ps["interference_pairs"]:
        assert all(a != b for a, b in row)
        assert sorted(tuple(p) for p in row) == sorted((b, a) for a, b in row)


def test_same_seed_same_report_via_cli(short_run: tuple[Recording, dict[str, Any]], tmp_path: Path) -> None:
    _, report = short_run
    assert main(["experiment", str(SCENARIO), "--out", str(tmp_path)]) == 0
    again = json.loads((tmp_path / "report.json").read_text(encoding="utf-8"))
    assert strip_timing(again) == strip_timing(report)
    for name in ("trajectories_3d.png", "top_down.png", "events.png", "recording.json"):
        assert (tmp_path / name).stat().st_size > 1000
    # the report is a function of the recording: rebuilding it from the saved file gives the same metrics
    rebuilt = build_report(Recording.load(tmp_path / "recording.json"))
    assert strip_timing(rebuilt) == strip_timing(again)


def test_other_seed_other_run() -> None:
    sc = load_scenario(SCENARIO)
    sc = sc.model_copy(update={"seed": sc.seed + 1, "duration_steps": 2})
    a = run_experiment(sc)
    b = run_experiment(load_scenario(SCENARIO).model_copy(update={"duration_steps": 2}))
    assert not np.allclose(a.target_true, b.target_true)


def _write_golden() -> None:
    report = build_report(run_experiment(load_scenario(SCENARIO)))
    s = report["summary"]
    golden = {
        "scenario": str(SCENARIO.relative_to(HERE.parent)),
        "note": "summary metrics of the short seeded run; abs_tol absorbs solver/platform differences",
        "summary": {k: {"value": s[k], "abs_tol": tol} for k, tol in TOLERANCES.items()},
    }
    GOLDEN.write_text(json.dumps(golden, indent=1) + "\n", encoding="utf-8")


if __name__ == "__main__":
    _write_golden()
