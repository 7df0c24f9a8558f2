"""An MCAP recording of a SITL (or field) run → the experiments' `Recording`, so both get the same report.

Ground truth comes from `sim/truth/state`; the fused estimate is recomputed
from the agents' recorded local estimates with the same covariance-intersection
chain the agents ran (eq. fusion1–2), so the report needs no private state of
any process. Steps before the mission start (the SITL warm-up) are dropped.
"""
from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from companion import pipeline, schema
from sim_bridge.recorder import read_messages, read_metadata
from sim_bridge.report.recording import Recording

log = logging.getLogger(__name__)


def recording_from_mcap(path: str | Path) -> Recording:
    meta = read_metadata(path)
    if "scenario" not in meta:
        raise ValueError(f"{path}: no trackjam metadata (was it written by `trackjam sitl`?)")
    info: dict[str, Any] = json.loads(meta["scenario"])
    start_step = int(round(info["start_s"] / info["dt_s"]))
    truth: dict[int, schema.SimTruth] = {}
    estimates: dict[int, dict[int, schema.Estimate]] = {}
    plans: dict[int, dict[int, schema.Plan]] = {}
    bad = 0
    events: list[dict[str, Any]] = []
    clock = -1
    final_step: int | None = None  # the closing tick marks the end time; no step is run at it
    for key, _t, data in read_messages(path):
        try:
            msg = schema.decode_from(key, data)
        except schema.SchemaError:
            bad += 1
            continue
        if isinstance(msg, schema.SimClock):
            clock = msg.step
            if msg.final:
                final_step = msg.step
        elif isinstance(msg, schema.Event):
            _keep_event(events, msg, clock, start_step)
        elif isinstance(msg, schema.SimTruth):
            truth[msg.step] = msg
        elif isinstance(msg, schema.Estimate) and msg.sender_agent_id is not None:
            estimates.setdefault(msg.step, {})[msg.sender_agent_id] = msg
        elif isinstance(msg, schema.Plan) and msg.sender_agent_id is not None:
            plans.setdefault(msg.step, {})[msg.sender_agent_id] = msg
    steps = sorted(k for k in truth if k >= start_step and (final_step is None or k < final_step))
    if not steps:
        raise ValueError(f"{path}: no ground truth after the mission start (step {start_step})")
    ids = list(info["agent_ids"])
    T = int(info["horizon"])
    K, N = len(steps), len(ids)
    rec_true, rec_est, rec_std = np.empty((K, 6)), np.full((K, 6), np.nan), np.full((K, 6), np.nan)
    rec_agents = np.full((K, N, 6), np.nan)
    rec_plans = np.full((K, N, T, 3), np.nan)
    rec_solve = np.full((K, N), np.nan)
    statuses: list[list[str]] = []
    landed: int | None = None
    last_fused: tuple[np.ndarray, np.ndarray] | None = None
    for r, k in enumerate(steps):
        tr = truth[k]
        rec_true[r] = tr.target_state_enu
        if tr.target_landed and landed is None:
            landed = r
        for a in tr.agents:
            if a.agent_id in ids:
                rec_agents[r, ids.index(a.agent_id)] = a.state_enu
        ests = {i: (np.asarray(e.mean_enu), np.asarray(e.covariance_enu)) for i, e in estimates.get(k, {}).items()}
        if ests:
            last_fused = pipeline.fuse(ests)
        if last_fused is not None:
            rec_est[r] = last_fused[0]
            rec_std[r] = np.sqrt(np.clip(np.diag(last_fused[1]), 0, None))
        row = []
        for j, aid in enumerate(ids):
            p = plans.get(k, {}).get(aid)
            if p is None:
                row.append("missing")
                continue
            pos = np.asarray(p.positions_enu)
            rec_plans[r, j, : min(T, len(pos))] = pos[:T]
            rec_solve[r, j] = p.solve_time_s
            row.append(p.solve_status if p.solve_status in ("optimal", "time_limit", "recovery") else f"fallback:{p.solve_status}")
        statuses.append(row)
    events += _chaos_events(Path(path).parent / "chaos.jsonl", start_step)
    events = [e for e in events if e["step"] <= len(steps) - 1]
    if bad:
        log.warning("%s: %d undecodable messages skipped", path, bad)
    return Recording(
        mission=info["mission"], dt_s=float(info["dt_s"]), horizon=T, agent_ids=ids, radius_m=float(info["radius_m"]),
        goal_m=np.asarray(info["goal_m"], float), goal_size_m=np.asarray(info.get("goal_size_m", [20, 20, 20]), float),
        area_min_m=np.asarray(info["area_min_m"], float), area_max_m=np.asarray(info["area_max_m"], float),
        obstacles=[(list(a), list(b)) for a, b in info.get("obstacles", [])],
        target_true=rec_true, target_estimate=rec_est, target_estimate_std=rec_std,
        target_prediction=np.full((K, T, 3), np.nan), agent_states=rec_agents, agent_plans=rec_plans,
        plan_status=statuses, solve_time_s=rec_solve, target_landed_step=landed,
        meta={"source": "sitl", "recording": str(path), "first_sim_step": start_step, "skipped_messages": bad,
              "events": events,
              **{k: v for k, v in info.items() if k in ("flavours", "realtime", "seed", "description", "weights", "backend",
                                                       "agent_goal", "particles")}},
    )


def _keep_event(events: list[dict[str, Any]], ev: schema.Event, clock: int, start_step: int) -> None:
    """Holds, faults, operator commands and errors go into the timeline; routine info (detections, engage steps) does not."""
    if ev.severity == "info" and (ev.category != "safety" or ev.text.startswith("engage")):
        return
    step = (ev.step if ev.step is not None else clock) - start_step
    if step < 0 and ev.severity not in ("error", "critical"):
        return  # the warm-up's engage chatter
    row = {"step": max(step, 0), "source": f"agent {ev.sender}", "text": ev.text, "severity": ev.severity}
    if events and all(events[-1][k] == row[k] for k in ("source", "text")):
        return  # the same thing again
    events.append(row)


def _chaos_events(path: Path, start_step: int) -> list[dict[str, Any]]:
    """The faults `trackjam sitl --chaos` injected (chaos.jsonl beside the recording)."""
    if not path.is_file():
        return []
    out = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            c = json.loads(line)
        except json.JSONDecodeError:
            continue
        step = c.get("clock_step", c.get("step", 0) + start_step) - start_step
        what = {"kill": "companion killed (SIGKILL)", "start": "companion restarted"}.get(c.get("kind"), "")
        if not what:
            off = c.get("heartbeat", True) and not c.get("deny_commands", False)
            what = "vehicle faults cleared" if off else ", ".join(
                w for w, on in (("heartbeat silenced", not c.get("heartbeat", True)),
                                ("commands denied", c.get("deny_commands", False))) if on)
        out.append({"step": max(step, 0), "source": f"chaos, agent {c.get('agent')}", "text": what, "severity": "warning"})
    return out
