"""Plan-following error per agent: ‖p_vehicle(t+1) − p_plan(t+1)‖ at each step boundary (docs/tracker.md).

From the recording only: the true agent position at step k+1 against the first planned position of
the plan made at step k (eq. agent_dynamics, s_{t+1|t}). Plans with status "hold" (before the mission,
or holding after a failed solve) are left out: they ask to hover, not to follow. The in-process
runner flies its plans exactly (error 0); in SITL it is the autopilot's velocity loop and the tracker.
"""
from __future__ import annotations

from pathlib import Path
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


def plot(rec: Recording, report: dict[str, Any], path: Path) -> None:
    """The distribution per agent: one empirical CDF each."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sim_bridge.report.figures import DPI, agent_colour

    errors = report["per_step"].get("plan_follow_error_m", [])
    fig, ax = plt.subplots(figsize=(7, 3.5))
    drawn = False
    for j, aid in enumerate(rec.agent_ids):
        v = np.sort([r[j] for r in errors if r[j] is not None])
        if v.size:
            ax.step(v, np.arange(1, v.size + 1) / v.size, where="post", color=agent_colour(aid),
                    label=f"agent {aid}: p50 {np.percentile(v, 50):.2f} m, p95 {np.percentile(v, 95):.2f} m")
            drawn = True
    if drawn:
        ax.legend(fontsize=8, loc="lower right")
    else:
        ax.text(0.5, 0.5, "no plans followed", transform=ax.transAxes, ha="center", va="center")
    ax.set_xlabel("plan-following error at the step boundary ‖p(t+1) − p_plan(t+1)‖ (m)")
    ax.set_ylabel("fraction of steps")
    ax.set_xlim(left=0)
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.set_title("plan-following error per agent")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
