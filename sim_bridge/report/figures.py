"""Figures of one run, like the paper's Fig. 4 / 5 / 7, drawn from a Recording and its report.

matplotlib with the Agg backend (no display). Every figure is written as PNG at print
resolution (200 dpi) and as SVG. One colour per agent id in every figure, from one
colour-blind-safe palette (Okabe-Ito: blue, orange, green, purple, sky blue, yellow, then
greys), none of them black or red: the true target is always black (solid line, filled
circles) and the fused estimate red (dashed line, open squares), so the two never look alike.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

from companion.core.geometry import dodecahedron_halfspaces, dodecahedron_vertices  # noqa: E402
from sim_bridge.report.recording import Recording  # noqa: E402

AGENT_COLOURS = ["#0072B2", "#E69F00", "#009E73", "#CC79A7", "#56B4E9", "#B8A200", "#7f7f7f", "#8c564b", "#404080"]
TARGET_TRUE = "#000000"
TARGET_EST = "#D62728"
GOAL = "#999999"
DPI = 200


def _save(fig: Any, path: Path) -> None:
    """PNG at DPI and SVG beside it."""
    fig.savefig(path, dpi=DPI)
    fig.savefig(path.with_suffix(".svg"))
    plt.close(fig)


def agent_colour(agent_id: int) -> str:
    return AGENT_COLOURS[(agent_id - 1) % len(AGENT_COLOURS)]


def dodecahedron_faces(center: np.ndarray, radius: float) -> list[np.ndarray]:
    """The 12 pentagons (5 × 3 vertices each, in order) of the dodecahedron of circumradius R at `center`."""
    V = dodecahedron_vertices(radius)
    D, C = dodecahedron_halfspaces(radius)
    faces = []
    for n, c in zip(D, C):
        pts = V[np.abs(V @ n - c) < 1e-6 * radius]
        mid = pts.mean(axis=0)
        u = pts[0] - mid
        u /= np.linalg.norm(u)
        w = np.cross(n, u)
        ang = np.arctan2((pts - mid) @ w, (pts - mid) @ u)
        faces.append(pts[np.argsort(ang)] + center)
    return faces


def _snapshot_steps(steps: int, count: int = 5) -> list[int]:
    if steps <= count:
        return list(range(steps))
    return sorted({int(round(v)) for v in np.linspace(0, steps - 1, count)})


def _cuboid_faces(lo: np.ndarray, hi: np.ndarray) -> list[np.ndarray]:
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    c = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                  [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]])
    idx = [[0, 1, 2, 3], [4, 5, 6, 7], [0, 1, 5, 4], [2, 3, 7, 6], [1, 2, 6, 5], [0, 3, 7, 4]]
    return [c[i] for i in idx]


def plot_trajectories_3d(rec: Recording, path: Path, snapshot_step: int | None = None) -> None:
    """True/estimated target and agents' paths in 3D; at one step, each agent's dodecahedron and plan."""
    fig = plt.figure(figsize=(9, 7.5))
    ax = fig.add_subplot(projection="3d")
    k_snap = snapshot_step if snapshot_step is not None else min(4, rec.steps - 1)
    for o_lo, o_hi in rec.obstacles:
        ax.add_collection3d(Poly3DCollection(_cuboid_faces(np.array(o_lo), np.array(o_hi)), facecolor="0.6",
                                             edgecolor="0.35", alpha=0.25, linewidths=0.5))
    g_lo, g_hi = rec.goal_m - rec.goal_size_m / 2, rec.goal_m + rec.goal_size_m / 2
    ax.add_collection3d(Poly3DCollection(_cuboid_faces(g_lo, g_hi), facecolor=GOAL, edgecolor=GOAL,
                                         alpha=0.12, linewidths=0.6))
    floor = 0.0
    for j, aid in enumerate(rec.agent_ids):
        col = agent_colour(aid)
        p = rec.agent_states[:, j, 0:3]
        ax.plot(p[:, 0], p[:, 1], p[:, 2], "-", color=col, lw=1.8, label=f"agent {aid}")
        ax.plot(p[:, 0], p[:, 1], np.full(len(p), floor), "-", color=col, lw=0.6, alpha=0.35)  # shadow on the ground
        ax.scatter(*p[0], marker="D", s=30, color=col)
        ax.add_collection3d(Poly3DCollection(dodecahedron_faces(p[k_snap], rec.radius_m), facecolor=col,
                                             edgecolor=col, alpha=0.08, linewidths=0.4))
        plan = rec.agent_plans[k_snap, j]
        ax.plot(plan[:, 0], plan[:, 1], plan[:, 2], ":", color=col, lw=1.2)
    xt, xe = rec.target_true[:, 0:3], rec.target_estimate[:, 0:3]
    ax.plot(xt[:, 0], xt[:, 1], xt[:, 2], "-o", color=TARGET_TRUE, lw=1.8, ms=3.5, label="target, true")
    ax.plot(xt[:, 0], xt[:, 1], np.full(len(xt), floor), "-", color=TARGET_TRUE, lw=0.6, alpha=0.35)
    ax.plot(xe[:, 0], xe[:, 1], xe[:, 2], "--s", color=TARGET_EST, lw=1.2, ms=3.5, mfc="none", label="target, estimated")
    pr = rec.target_prediction[k_snap]
    if np.isfinite(pr).any():
        ax.plot(pr[:, 0], pr[:, 1], pr[:, 2], ":o", color=TARGET_EST, ms=3, mfc="none", lw=1.0,
                label=f"target, predicted at t = {k_snap}")
    ax.plot([], [], ":", color="0.3", label=f"agents' plans at t = {k_snap}")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_zlabel("z up (m)")
    ax.view_init(elev=28, azim=-62)
    ax.set_title(f"{rec.mission}: paths in 3D (dodecahedra at t = {k_snap})", fontsize=10)
    plans = rec.agent_plans[k_snap].reshape(-1, 3)
    _equalise_3d(ax, np.vstack([xt, rec.agent_states[:, :, 0:3].reshape(-1, 3), plans[np.isfinite(plans).all(axis=1)]]))
    ax.legend(loc="upper left", fontsize=8, framealpha=0.9)
    fig.tight_layout()
    _save(fig, path)


def _equalise_3d(ax: Any, pts: np.ndarray) -> None:
    lo, hi = pts.min(axis=0) - 25.0, pts.max(axis=0) + 25.0
    half = (hi - lo).max() / 2
    mid = (hi + lo) / 2
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(max(0.0, mid[2] - half / 2), mid[2] + half / 2)


def plot_top_down(rec: Recording, path: Path) -> None:
    """x–y view: paths, sensing circles of radius R at a few steps, obstacles and the goal."""
    fig, ax = plt.subplots(figsize=(8, 7.5))
    for o_lo, o_hi in rec.obstacles:
        ax.add_patch(plt.Rectangle((o_lo[0], o_lo[1]), o_hi[0] - o_lo[0], o_hi[1] - o_lo[1], color="0.6", alpha=0.5))
    g = rec.goal_m
    gs = rec.goal_size_m
    ax.add_patch(plt.Rectangle((g[0] - gs[0] / 2, g[1] - gs[1] / 2), gs[0], gs[1], facecolor=GOAL,
                               alpha=0.25, edgecolor=GOAL, label="goal region"))
    snaps = _snapshot_steps(rec.steps)
    for j, aid in enumerate(rec.agent_ids):
        col = agent_colour(aid)
        p = rec.agent_states[:, j, 0:3]
        ax.plot(p[:, 0], p[:, 1], "-D", color=col, ms=3.5, lw=1.2, label=f"agent {aid}")
        ax.annotate("start", p[0, 0:2], fontsize=7, color=col, xytext=(3, 3), textcoords="offset points")
        for k in snaps:
            ax.add_patch(plt.Circle(p[k, 0:2], rec.radius_m, fill=False, color=col, alpha=0.5, lw=0.8, ls="--"))
    xt, xe = rec.target_true, rec.target_estimate
    ax.plot(xt[:, 0], xt[:, 1], "-o", color=TARGET_TRUE, ms=3.5, lw=1.6, label="target, true")
    ax.plot(xe[:, 0], xe[:, 1], "--s", color=TARGET_EST, ms=3.5, lw=1.1, mfc="none", label="target, estimated")
    for k in snaps:
        ax.annotate(f"t={k}", xt[k, 0:2], fontsize=7, xytext=(4, -9), textcoords="offset points")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.set_title(f"{rec.mission}: top-down view (dashed: sensing range R = {rec.radius_m:g} m at t = {', '.join(map(str, snaps))})",
                 fontsize=9)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    _save(fig, path)


def plot_events(rec: Recording, report: dict[str, Any], path: Path) -> None:
    """Detection-and-jamming events per agent, interference events, and the tracking error over time."""
    ps = report["per_step"]
    t = np.asarray(ps["time_s"])
    det = np.asarray(ps["detections"])
    det_poly = np.asarray(ps["polytope_detections"])
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    ax = axes[0]
    n = rec.n_agents
    for j, aid in enumerate(rec.agent_ids):
        hits = t[det[:, j] > 0]
        ax.scatter(hits, np.full(hits.shape, aid), marker="s", s=60, color=agent_colour(aid), label=f"agent {aid}")
        phits = t[det_poly[:, j] > 0]
        ax.scatter(phits, np.full(phits.shape, aid + 0.3), marker="|", s=60, color="k")
    ax.scatter([], [], marker="|", color="k", label="inside dodecahedron")
    ax.set_yticks(rec.agent_ids)
    ax.set_ylim(0.5, n + 0.8)
    ax.set_ylabel("agent id")
    ax.set_title("detection-and-jamming events (target within R of the agent)")
    ax.legend(loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=8)
    ax = axes[1]
    pairs = ps["interference_pairs"]
    labels = sorted({(a, b) for row in pairs for a, b in row})
    if labels:
        for r, (a, b) in enumerate(labels):
            hits = [t[k] for k, row in enumerate(pairs) if [a, b] in row]
            ax.scatter(hits, np.full(len(hits), r), marker="s", s=60, color=agent_colour(b))
        ax.set_yticks(range(len(labels)))
        ax.set_yticklabels([f"{b} jams {a}" for a, b in labels], fontsize=8)
        ax.set_ylim(-0.5, len(labels) - 0.5)
    else:
        ax.text(0.5, 0.5, "no interference events", transform=ax.transAxes, ha="center", va="center")
        ax.set_yticks([])
    total = sum(len(r) for r in pairs)
    ax.set_title(f"jamming interference events (agent inside another's R): {total} ordered pairs in total")
    ax = axes[2]
    ax.plot(t, ps["tracking_error_m"], "-o", color=TARGET_EST, ms=3)
    ax.set_ylabel("tracking error (m)")
    ax.set_xlabel("time (s)")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.set_title("tracking error ‖estimated − true target position‖")
    for a in axes:
        a.set_xlim(t[0] - 0.5, t[-1] + 0.5)
    fig.tight_layout()
    _save(fig, path)


def plot_plan_following(rec: Recording, report: dict[str, Any], path: Path) -> None:
    """The plan-following error per agent (`plan_following`): one empirical CDF each."""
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


def write_figures(rec: Recording, report: dict[str, Any], out_dir: str | Path) -> list[Path]:
    """All run figures into out_dir; returns their paths."""
    out = Path(out_dir)
    first = report["summary"].get("first_detection_step")
    snap = min(4 if first is None else max(first, 4), rec.steps - 1)
    paths = [out / "top_down.png", out / "trajectories_3d.png", out / "events.png"]
    plot_top_down(rec, paths[0])
    plot_trajectories_3d(rec, paths[1], snapshot_step=snap)
    plot_events(rec, report, paths[2])
    if "plan_follow_error_m" in report["per_step"]:
        paths.append(out / "plan_following.png")
        plot_plan_following(rec, report, paths[-1])
    return paths
