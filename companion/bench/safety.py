"""`trackjam bench safety RUN_DIR...`: what a run's flown positions did against the hard constraints.

Reads each run's `recording.json` (written by `trackjam experiment`) or `recording.mcap` (written by
`trackjam sitl` or a recorded flight: the flown positions at the steps, from the recorded truth) and its
`report.json`, and prints, per run and in total: the minimum distance between any
two agents, positions below the floor / ground or outside the area, straight segments between steps
that cross an obstacle (as given, and inflated by the vehicle radius + tracking margin), for the
agents and for the target, next to the run's detection, interference and tracking figures.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from companion.core.planning.verify import segment_hits_box


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("runs", nargs="+", help="run directories (each with recording.json or recording.mcap, "
                                           "and report.json)")
    p.add_argument("--floor-m", type=float, default=None, help="altitude floor (default: the area's lowest z)")
    p.add_argument("--d-min-m", type=float, default=5.0, help="minimum separation to count against")
    p.add_argument("--inflation-m", type=float, default=1.5, help="obstacle inflation (vehicle radius + margin)")
    p.add_argument("--json", default=None, help="also write the table to this JSON file")


def _segments_crossing(path: np.ndarray, boxes: list[tuple[np.ndarray, np.ndarray]], grow: float) -> int:
    return sum(segment_hits_box(path[k], path[k + 1], lo - grow, hi + grow)
               for k in range(len(path) - 1) for lo, hi in boxes)


def _recording(run: Path) -> dict[str, Any]:
    """The run's recording as the experiments' JSON: `recording.json`, else converted from `recording.mcap`."""
    if (run / "recording.json").exists():
        return json.loads((run / "recording.json").read_text(encoding="utf-8"))  # type: ignore[no-any-return]
    if (run / "recording.mcap").exists():
        from sim_bridge.sitl.from_recording import recording_from_mcap  # the sim extra: only for SITL runs

        return recording_from_mcap(run / "recording.mcap").to_json()
    raise SystemExit(f"{run}: neither recording.json nor recording.mcap")


def run_metrics(run: Path, floor: float | None, d_min: float, inflation: float) -> dict[str, Any]:
    rec = _recording(run)
    summary = json.loads((run / "report.json").read_text(encoding="utf-8"))["summary"]
    agents = np.asarray(rec["agent_states"], float)[:, :, 0:3]  # (steps, N, 3)
    target = np.asarray(rec["target_true"], float)[:, 0:3]
    lo, hi = np.asarray(rec["area_min_m"], float), np.asarray(rec["area_max_m"], float)
    z_floor = float(lo[2]) if floor is None else floor
    boxes = [(np.asarray(a, float), np.asarray(b, float)) for a, b in rec["obstacles"]]
    n = agents.shape[1]
    pair = [float(np.min(np.linalg.norm(agents[:, i] - agents[:, j], axis=1)))
            for i in range(n) for j in range(i + 1, n)]
    below_pairs = sum(int(np.sum(np.linalg.norm(agents[:, i] - agents[:, j], axis=1) < d_min))
                      for i in range(n) for j in range(i + 1, n))
    flat = agents.reshape(-1, 3)
    outside = np.any(flat < lo - 1e-6, axis=1) | np.any(flat > hi + 1e-6, axis=1)
    t_out = np.any(target < lo - 1e-6, axis=1) | np.any(target > hi + 1e-6, axis=1)
    return {
        "run": str(run), "steps": int(agents.shape[0]), "agents": n,
        "min_pair_distance_m": min(pair, default=float("inf")),
        "pair_steps_below_d_min": below_pairs,
        "agent_positions_below_floor": int(np.sum(flat[:, 2] < z_floor - 1e-6)),
        "agent_positions_outside_area": int(np.sum(outside)),
        "lowest_agent_z_m": float(flat[:, 2].min()),
        "target_positions_outside_area": int(np.sum(t_out)),
        "agent_segments_crossing_boxes": sum(_segments_crossing(agents[:, i], boxes, 0.0) for i in range(n)),
        "agent_segments_crossing_inflated": sum(_segments_crossing(agents[:, i], boxes, inflation) for i in range(n)),
        "target_segments_crossing_boxes": _segments_crossing(target, boxes, 0.0),
        "detections_per_step": summary.get("mean_detections_per_step"),
        "interference_per_step": summary.get("mean_interference_per_step"),
        "tracking_error_m": summary.get("mean_tracking_error_m"),
        "plan_fallbacks": summary.get("plan_fallbacks"),
    }


COLUMNS = ("min_pair_distance_m", "pair_steps_below_d_min", "agent_positions_below_floor",
           "agent_positions_outside_area", "target_positions_outside_area", "agent_segments_crossing_boxes",
           "agent_segments_crossing_inflated", "target_segments_crossing_boxes", "detections_per_step",
           "interference_per_step", "tracking_error_m")
SHORT = ("min pair m", "<d_min", "<floor", "out(a)", "out(t)", "seg×box", "seg×infl", "tgt seg×box", "det/step",
         "intf/step", "err m")


def run_safety_bench(args: argparse.Namespace) -> int:
    rows = [run_metrics(Path(r), args.floor_m, args.d_min_m, args.inflation_m) for r in args.runs]
    print("run".ljust(40) + "".join(h.rjust(12) for h in SHORT))
    for row in rows:
        cells = [row[c] for c in COLUMNS]
        print(Path(row["run"]).name[:39].ljust(40) + "".join(
            (f"{v:12.2f}" if isinstance(v, float) else f"{v!s:>12}") for v in cells))
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows}, indent=1), encoding="utf-8")
    return 0
