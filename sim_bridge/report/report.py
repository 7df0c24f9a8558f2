"""report.json: the metrics of one run, computed from its Recording only.

Schema (`report_version` 1):
- `summary`: steps, agents, mean_detections_per_step, mean_interference_per_step,
  mean_tracking_error_m, first_detection_step (null if never), first_detection_step_per_agent,
  mean_tracking_error_after_interception_m, solve_ms {median, p95, max},
  target_landed_step, `polytope` (the same counts with the paper's dodecahedron), and
  `plan_follow_error_m` {all, per_agent: {id: {p50, p95, max, n}}} (`plan_following`);
- `per_step`: detections per agent (true sphere), interference ordered pairs
  [i, j] = agent i inside agent j's R (agent ids), tracking error, solve_ms per
  agent, the polytope counts and the plan statuses.
Timing fields (`solve_ms` in both parts) are the only ones that differ between two
runs of the same seed; `strip_timing` removes them for comparisons.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from companion.core import metrics
from sim_bridge.report import plan_following
from sim_bridge.report.recording import Recording

REPORT_VERSION = 1
TIMING_KEYS = ("solve_ms",)


def _mean(values: list[float] | np.ndarray) -> float | None:
    a = np.asarray(values, dtype=float)
    return float(a.mean()) if a.size else None


def build_report(rec: Recording) -> dict[str, Any]:
    """Per-step and summary metrics of a recording (docs/architecture.md, "Metrics")."""
    ids = rec.agent_ids
    det_sphere, det_poly, err = [], [], []
    int_sphere: list[list[list[int]]] = []
    int_poly: list[list[list[int]]] = []
    for k in range(rec.steps):
        x = rec.target_true[k, 0:3]
        s = rec.agent_states[k, :, 0:3]
        det_sphere.append(metrics.detections_sphere(x, s, rec.radius_m).astype(int).tolist())
        det_poly.append(metrics.detections_polytope(x, s, rec.radius_m).astype(int).tolist())
        int_sphere.append([[ids[i], ids[j]] for i, j in metrics.interference_sphere(s, rec.radius_m)])
        int_poly.append([[ids[i], ids[j]] for i, j in metrics.interference_polytope(s, rec.radius_m)])
        err.append(metrics.tracking_error(rec.target_estimate[k], rec.target_true[k]))
    det_arr = np.asarray(det_sphere)
    first = metrics.first_detection_step(det_arr)
    after = err[first:] if first is not None else []
    solve = np.asarray(rec.solve_time_s, dtype=float)
    fallbacks = sum(s.startswith("fallback") for row in rec.plan_status for s in row)
    summary: dict[str, Any] = {
        "mission": rec.mission,
        "steps": rec.steps,
        "agents": rec.n_agents,
        "horizon": rec.horizon,
        "mean_detections_per_step": _mean(det_arr.sum(axis=1)),
        "mean_interference_per_step": _mean([len(p) for p in int_sphere]),
        "total_interference_events": int(sum(len(p) for p in int_sphere)),
        "mean_tracking_error_m": _mean(err),
        "first_detection_step": first,
        "first_detection_step_per_agent": {
            str(aid): metrics.first_detection_step(det_arr[:, j:j + 1]) for j, aid in enumerate(ids)
        },
        "mean_tracking_error_after_interception_m": _mean(after),
        "steps_with_detection": int(det_arr.any(axis=1).sum()),
        "solve_ms": metrics.percentile_summary_ms(solve),
        "target_landed_step": rec.target_landed_step,
        "plan_fallbacks": int(fallbacks),
        "polytope": {
            "mean_detections_per_step": _mean(np.asarray(det_poly).sum(axis=1)),
            "mean_interference_per_step": _mean([len(p) for p in int_poly]),
            "total_interference_events": int(sum(len(p) for p in int_poly)),
            "first_detection_step": metrics.first_detection_step(np.asarray(det_poly)),
        },
        "meta": rec.meta,
    }
    follow = plan_following.plan_follow_errors(rec)
    summary["plan_follow_error_m"] = plan_following.summary(rec, follow)
    per_step: dict[str, Any] = {
        "time_s": [round(k * rec.dt_s, 9) for k in range(rec.steps)],
        "agent_ids": ids,
        "detections": det_sphere,
        "interference_pairs": int_sphere,
        "tracking_error_m": err,
        "solve_ms": np.round(solve * 1e3, 3).tolist(),
        "polytope_detections": det_poly,
        "polytope_interference_pairs": int_poly,
        "plan_status": rec.plan_status,
        "plan_follow_error_m": follow,
    }
    return {"report_version": REPORT_VERSION, "summary": summary, "per_step": per_step}


def strip_timing(report: dict[str, Any]) -> dict[str, Any]:
    """A copy of the report without wall-clock timing fields (for determinism checks)."""
    out = json.loads(json.dumps(report))
    for part in ("summary", "per_step"):
        for key in TIMING_KEYS:
            out.get(part, {}).pop(key, None)
    return out


def write_report(report: dict[str, Any], out_dir: str | Path) -> Path:
    path = Path(out_dir) / "report.json"
    path.write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
    return path
