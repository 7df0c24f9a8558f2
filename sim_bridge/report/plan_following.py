"""Plan-following error per agent: ‖p_vehicle(t+1) − p_plan(t+1)‖ at each step boundary (docs/tracker.md).

From the recording only: the true agent position at step k+1 against the first planned position of
the plan made at step k (eq. agent_dynamics, s_{t+1|t}). Plans with status "hold" (before the mission,
or holding after a failed solve) are left out: they ask to hover, not to follow. The in-process
runner flies its plans exactly (error 0); in SITL it is the autopilot's velocity loop and the tracker.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from sim_bridge.report.recording import Recording


def plan_follow_errors(rec: Recording) -> list[list[float | None]]:
    """(K, N): row k+1 is the error at step k+1 of the plan made at step k; row 0 and left-out plans None."""
    out: list[list[float | None]] = [[None] * rec.n_agents]
    for k in range(rec.steps - 1):
        row: list[float | None] = []
        for j in range(rec.n_agents):
            planned = rec.agent_plans[k, j, 0]
            status = rec.plan_status[k][j] if k < len(rec.plan_status) and j < len(rec.plan_status[k]) else ""
            if status == "hold" or not np.all(np.isfinite(planned)):
                row.append(None)
                continue
            row.append(round(float(np.linalg.norm(rec.agent_states[k + 1, j, 0:3] - planned)), 4))
        out.append(row)
    return out


def summary(rec: Recording, errors: list[list[float | None]]) -> dict[str, Any]:
    """p50 / p95 / max (m) and count per agent id and over all agents (None where nothing was measured)."""
    def stats(v: list[float]) -> dict[str, Any] | None:
        if not v:
            return None
        a = np.asarray(v, float)
        return {"p50": round(float(np.percentile(a, 50)), 4), "p95": round(float(np.percentile(a, 95)), 4),
                "max": round(float(a.max()), 4), "n": int(a.size)}
    per = {str(aid): stats([r[j] for r in errors if r[j] is not None]) for j, aid in enumerate(rec.agent_ids)}
    return {"all": stats([e for r in errors for e in r if e is not None]), "per_agent": per}
