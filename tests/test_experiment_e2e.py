"""A short seeded closed loop end to end, checked by what must hold of it on any machine.

The closed loop is chaotic: one solve that breaks a tie differently, one float summed in another
order, and the agents fly elsewhere from then on, so one seed's numbers are one machine's numbers.
So this file checks
- invariants of every run: the counts within their definitional bounds, the report's arrays equal to
  the metrics recomputed here from the recording's states (an independent oracle: plain distances),
  the summary equal to the per-step arrays it sums, the fail-safe's landing rule;
- replays: the same seed gives the same report on the same machine (timing fields aside), and the
  report rebuilt from the saved recording is the same;
- statistics over seeds, with bounds from a measured spread (see SPREAD below).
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

pytestmark = pytest.mark.slow  # closed loops with MIQP solves: ~10 s each on a loaded 2-core machine

HERE = Path(__file__).resolve().parent
SCENARIO = HERE / "data" / "short_scenario.toml"
STEPS, AGENTS, FAILSAFE_K = 10, 3, 5

# Measured spread of the short scenario over seeds 1-20 on 2026-12-24 (AMD EPYC 2-core VM, load 4-5,
# `python -m tests.test_experiment_e2e`, which prints these numbers), with the agents' exact ("zoh") point-mass
# model (`planner.agent_model`, docs/tracker.md) and the airframe's envelope in every plan (`airframe.envelope_in_plans`,
# docs/planner.md); without the envelope the same seeds gave 1.30-1.60 detections (mean 1.49, sd 0.09) and
# 2.00-4.00 interference per step (mean 3.13, sd 0.60): the envelope leaves detections and crowds the agents:
#   detections/step       min 1.30  max 1.70  mean 1.51  sd 0.09
#   interference/step     min 3.60  max 4.20  mean 3.98  sd 0.21  (ordered pairs; 6 is the maximum)
#   first detection step  0 on every seed (agent 3 starts 15.8 m from the target, inside R)
#   target landed step    4 on every seed (fail-safe after K = 5 jammed steps: >= 4 by definition)
#   steps with detection  7-8 of 10
# The test takes the mean over SEEDS (4 seeds); each bound is the measured per-seed range widened by
# about 3 sd / sqrt(4) of a 4-seed mean (0.15 and 0.32), so a spread like the measured one on another CPU or
# another solver passes, while a regression that halves detections, or lets the agents sit in each other's range
# (6 pairs per step), fails. Measured on one CPU type only: widen with data from another, never by trial and error.
SEEDS = (11, 12, 13, 14)
SPREAD = {
    "mean_detections_per_step": (1.30 - 0.15, 1.70 + 0.15),
    "mean_interference_per_step": (3.60 - 0.32, 4.20 + 0.32),
}


def _run(seed: int | None = None, steps: int | None = None) -> Recording:
    sc = load_scenario(SCENARIO)
    update: dict[str, Any] = {}
    if seed is not None:
        update["seed"] = seed
    if steps is not None:
        update["duration_steps"] = steps
    return run_experiment(sc.model_copy(update=update) if update else sc)


@pytest.fixture(scope="module")
def short_run() -> tuple[Recording, dict[str, Any]]:
    rec = _run()
    return rec, build_report(rec)


@pytest.fixture(scope="module")
def seed_runs() -> list[dict[str, Any]]:
    return [build_report(_run(seed))["summary"] for seed in SEEDS]


def test_counts_within_definitional_bounds(short_run: tuple[Recording, dict[str, Any]]) -> None:
    rec, report = short_run
    s, ps = report["summary"], report["per_step"]
    ids = rec.agent_ids
    assert s["steps"] == STEPS and s["agents"] == AGENTS and len(ps["detections"]) == STEPS
    assert 0 <= s["mean_detections_per_step"] <= AGENTS
    assert 0 <= s["mean_interference_per_step"] <= AGENTS * (AGENTS - 1)
    for k in range(STEPS):
        assert len(ps["detections"][k]) == AGENTS and set(ps["detections"][k]) <= {0, 1}
        pairs = [tuple(p) for p in ps["interference_pairs"][k]]
        assert len(set(pairs)) == len(pairs) and all(a != b and a in ids and b in ids for a, b in pairs)
        assert sorted(pairs) == sorted((b, a) for a, b in pairs)  # equal radii: i in j's R <=> j in i's R
        # the dodecahedron is inscribed in the sphere: inside it implies inside the sphere
        assert all(p <= d for p, d in zip(ps["polytope_detections"][k], ps["detections"][k]))
        assert {tuple(p) for p in ps["polytope_interference_pairs"][k]} <= set(pairs)
    assert s["polytope"]["mean_detections_per_step"] <= s["mean_detections_per_step"]
    assert s["polytope"]["total_interference_events"] <= s["total_interference_events"]


def test_report_arrays_are_the_metrics_of_the_recording(short_run: tuple[Recording, dict[str, Any]]) -> None:
    """Recomputed here with plain distances from the recording's states: the report adds nothing of its own."""
    rec, report = short_run
    s, ps = report["summary"], report["per_step"]
    R = rec.radius_m
    tgt, ag = rec.target_true[:, 0:3], rec.agent_states[:, :, 0:3]
    det = (np.linalg.norm(ag - tgt[:, None, :], axis=2) <= R).astype(int)
    assert det.tolist() == ps["detections"]
    for k in range(rec.steps):
        d = np.linalg.norm(ag[k][:, None, :] - ag[k][None, :, :], axis=2)
        pairs = sorted((rec.agent_ids[i], rec.agent_ids[j]) for i in range(AGENTS) for j in range(AGENTS)
                       if i != j and d[i, j] <= R)
        assert sorted(tuple(p) for p in ps["interference_pairs"][k]) == pairs
    err = np.linalg.norm(rec.target_estimate[:, 0:3] - tgt, axis=1)
    assert np.allclose(ps["tracking_error_m"], err)
    assert s["mean_detections_per_step"] == pytest.approx(det.sum(axis=1).mean())
    assert s["total_interference_events"] == sum(len(p) for p in ps["interference_pairs"])
    assert s["mean_interference_per_step"] == pytest.approx(s["total_interference_events"] / rec.steps)
    assert s["mean_tracking_error_m"] == pytest.approx(err.mean())
    first = next((k for k in range(rec.steps) if det[k].any()), None)
    assert s["first_detection_step"] == first
    assert s["steps_with_detection"] == int(det.any(axis=1).sum())
    assert np.asarray(ps["solve_ms"]).shape == (STEPS, AGENTS) and s["solve_ms"]["median"] > 0
    # the in-process runner flies every plan exactly: no plan-following error (SITL's autopilots have one)
    assert s["plan_follow_error_m"]["all"]["max"] < 1e-6 and len(ps["plan_follow_error_m"]) == rec.steps


def test_failsafe_lands_only_after_k_jammed_steps(short_run: tuple[Recording, dict[str, Any]]) -> None:
    rec, report = short_run
    s, ps = report["summary"], report["per_step"]
    assert s["plan_fallbacks"] == 0
    k = s["target_landed_step"]
    assert k is not None and k >= FAILSAFE_K - 1
    jammed = [any(r) for r in ps["detections"]]
    assert all(jammed[k - FAILSAFE_K + 1: k + 1])
    z = rec.target_true[:, 2]
    assert z[-1] < z[k] - 5.0  # then it descends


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
    a, b = _run(seed=load_scenario(SCENARIO).seed + 1, steps=2), _run(steps=2)
    assert not np.allclose(a.target_true, b.target_true)


def test_statistics_over_seeds(seed_runs: list[dict[str, Any]]) -> None:
    """The team finds the target on every seed, keeps it jammed until it lands, and the means sit in the spread."""
    for s in seed_runs:
        assert s["first_detection_step"] is not None and s["first_detection_step"] <= 2, s
        assert s["target_landed_step"] is not None, s  # every seed ends with the fail-safe landing
        assert s["steps_with_detection"] >= FAILSAFE_K, s
    for key, (lo, hi) in SPREAD.items():
        mean = float(np.mean([s[key] for s in seed_runs]))
        assert lo <= mean <= hi, (key, mean, [s[key] for s in seed_runs])


def _measure_spread(seeds: range = range(1, 21)) -> None:
    """Print the per-seed spread the SPREAD bounds come from."""
    rows = [build_report(_run(seed))["summary"] for seed in seeds]
    for key in ("mean_detections_per_step", "mean_interference_per_step", "first_detection_step",
                "target_landed_step", "steps_with_detection"):
        v = np.asarray([r[key] for r in rows if r[key] is not None], dtype=float)
        print(f"{key:28s} n={v.size} min {v.min():.2f} max {v.max():.2f} mean {v.mean():.2f} sd {v.std():.2f}")


if __name__ == "__main__":
    _measure_spread()
