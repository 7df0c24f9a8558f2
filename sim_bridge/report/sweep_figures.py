"""Bar plots of a sweep table, like the paper's Fig. 6 and Fig. 8 (Agg backend)."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

SERIES_COLOURS = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#7f7f7f"]
#: table columns that are not parameters of a point
NOT_PARAMETERS = ("config", "agents", "trials")


def parameter_columns(rows: list[dict[str, Any]]) -> list[str]:
    """The columns that set a point apart besides its team size: w1, w2 and any grid keys."""
    return [k for k in rows[0] if k not in NOT_PARAMETERS and not k.endswith(("_mean", "_std", "_median"))]


def _fmt(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def plot_sweep(rows: list[dict[str, Any]], path: Path, title: str) -> None:
    """Four panels (detections, interference with the sphere and with the paper's dodecahedron, tracking error);
    groups = team sizes, bars = the other parameters (w1, w2, grid keys); error bars = 1 std."""
    groups = sorted({r["agents"] for r in rows})
    params = parameter_columns(rows)
    series: list[tuple[Any, ...]] = []
    for r in rows:
        key = tuple(r[k] for k in params)
        if key not in series:
            series.append(key)
    single_group = len(groups) == 1
    fig, axes = plt.subplots(1, 4, figsize=(17, 4.3))
    panels = (("detections", "detection-and-jamming events / step"),
              ("interference", "interference events / step (sphere R)"),
              ("polytope_interference", "interference events / step (dodecahedron)"),
              ("tracking_error", "tracking error (m)"))
    width = 0.8 / len(series)
    for ax, (col, label) in zip(axes, panels):
        for s, values in enumerate(series):
            xs, ys, es = [], [], []
            for g, n in enumerate(groups):
                match = [r for r in rows if r["agents"] == n and tuple(r[k] for k in params) == values]
                if match:
                    xs.append(g + (s - (len(series) - 1) / 2) * width)
                    ys.append(match[0][f"{col}_mean"])
                    es.append(match[0][f"{col}_std"])
            names = {r["config"] for r in rows if tuple(r[k] for k in params) == values}
            name = f"{next(iter(names))}: " if single_group and len(names) == 1 else ""
            ax.bar(xs, ys, width, yerr=es, capsize=3, color=SERIES_COLOURS[s % len(SERIES_COLOURS)],
                   label=name + ", ".join(f"{k.rsplit('.', 1)[-1]}={_fmt(v)}" for k, v in zip(params, values)))
        ax.set_xticks(range(len(groups)))
        ax.set_xticklabels([f"{n} agents" for n in groups])
        ax.set_ylabel(label)
        ax.set_ylim(bottom=0)
        ax.grid(axis="y", alpha=0.3)
    trials = sorted({r["trials"] for r in rows})
    fig.suptitle(f"{title}: mean over trials (trials per configuration: {', '.join(map(str, trials))}), error bars ±1 std")
    axes[0].legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
