"""report.html for a run (in-process experiment or SITL): what a researcher keeps of it.

One page: the scenario (description, parameters), how it was run (mode, seed, end reason), the
summary with units (true-sphere counts beside the paper's dodecahedron counts), an event timeline
(detections, faults, operator commands, holds, landing), the figures (PNG at print resolution,
with SVG beside them) and the configuration file as it was run. Computed from the Recording and
its report only, like everything else of the report (docs/architecture.md, "Metrics").
"""
from __future__ import annotations

import html
import tomllib
from pathlib import Path
from typing import Any

from sim_bridge.report.recording import Recording


def write_run_report(rec: Recording, out_dir: str | Path, scenario_file: Path | None = None,
                     figures: bool = True) -> tuple[Path, dict[str, Any]]:
    """report.json, the figures (PNG + SVG) and report.html into out_dir; returns (report.html, report)."""
    from sim_bridge.report.report import build_report, write_report

    out = Path(out_dir)
    report = build_report(rec)
    write_report(report, out)
    figs: list[Path] = []
    if figures:
        from sim_bridge.report.figures import write_figures

        figs = write_figures(rec, report, out)
    return write_html(rec, report, figs, scenario_file, out), report


def _e(v: Any) -> str:
    return html.escape(str(v))


def _num(v: Any, unit: str = "", fmt: str = ".2f") -> str:
    if v is None:
        return "–"
    s = format(v, fmt) if isinstance(v, float) else str(v)
    return f"{s} {unit}".strip()


def _vec(v: Any, unit: str = "m") -> str:
    return "(" + ", ".join(f"{float(x):g}" for x in v) + f") {unit}"


def run_mode(rec: Recording) -> str:
    run = rec.meta.get("run", {})
    if "mode" in run:
        return str(run["mode"])
    if rec.meta.get("source") == "sitl":
        return "SITL real time" if rec.meta.get("realtime") else "SITL lock-step"
    return "in-process experiment"


def _scenario(scenario_file: Path | None) -> dict[str, Any]:
    if scenario_file is None or not scenario_file.is_file():
        return {}
    try:
        return tomllib.loads(scenario_file.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError):
        return {}


def _get(d: dict[str, Any], *path: str) -> Any:
    for p in path:
        if not isinstance(d, dict) or p not in d:
            return None
        d = d[p]
    return d


GOALS = {"target_prediction": "the target's predicted position at t+T", "target_goal": "the target's goal region"}


def parameters(rec: Recording, raw: dict[str, Any]) -> list[tuple[str, str]]:
    """(label, value with unit) of the scenario's parameters, from the recording first, the file second."""
    m = rec.meta
    weights = m.get("weights") or _get(raw, "planner", "weights") or {}
    rows = [
        ("Agents", f"{rec.n_agents} (ids {', '.join(map(str, rec.agent_ids))})"
         + (f"; autopilots {', '.join(m['flavours'])}" if m.get("flavours") else "")),
        ("Time step Δt", _num(rec.dt_s, "s", "g")),
        ("Planning horizon T", _num(rec.horizon, "steps")),
        ("Sensing and jamming range R", _num(rec.radius_m, "m", "g")),
        ("Objective weights w1, w2, w3",
         ", ".join(f"{float(weights[k]):g}" for k in ("w1", "w2", "w3") if k in weights) or None),
        ("P3 solver", m.get("backend") or _get(raw, "planner", "backend")),
        ("Agents' terminal goal G_o", GOALS.get(str(m.get("agent_goal") or _get(raw, "planner", "agent_goal")))),
        ("Particles per filter", m.get("particles") or _get(raw, "estimation", "particles")),
        ("Target's initial estimate μ0", _vec(_get(raw, "target", "mu0"), "m, m/s") if _get(raw, "target", "mu0") else None),
        ("Target's goal region", f"{_vec(rec.goal_m)} centre, {_vec(rec.goal_size_m)} size"),
        ("Target fail-safe", (f"lands after {_get(raw, 'target', 'failsafe_jammed_steps')} jammed steps"
                              if _get(raw, "target", "failsafe_jammed_steps") else None)),
        ("Area", f"{_vec(rec.area_min_m)} to {_vec(rec.area_max_m)}"),
        ("Obstacles", f"{len(rec.obstacles)} cuboid{'s' if len(rec.obstacles) != 1 else ''}"),
    ]
    return [(k, str(v)) for k, v in rows if v not in (None, "", "None")]


def summary_rows(report: dict[str, Any]) -> list[tuple[str, str, str]]:
    """(quantity, true sphere R, paper's dodecahedron) with units."""
    s = report["summary"]
    p = s.get("polytope", {})
    solve = s.get("solve_ms") or {}
    per_agent = s.get("first_detection_step_per_agent") or {}
    first_agents = ", ".join(f"agent {a}: {'never' if v is None else f'step {v}'}" for a, v in per_agent.items())
    landed = s.get("target_landed_step")
    return [
        ("Steps flown", f"{s['steps']}", ""),
        ("Detection-and-jamming events per step (agents with the target in range)",
         _num(s["mean_detections_per_step"]), _num(p.get("mean_detections_per_step"))),
        ("Steps with the target jammed", f"{s['steps_with_detection']} of {s['steps']}", ""),
        ("First detection", "never" if s["first_detection_step"] is None else f"step {s['first_detection_step']}"
         + (f" ({first_agents})" if first_agents else ""),
         "never" if p.get("first_detection_step") is None else f"step {p['first_detection_step']}"),
        ("Jamming interference events per step (ordered pairs)", _num(s["mean_interference_per_step"]),
         _num(p.get("mean_interference_per_step"))),
        ("Jamming interference events in total", str(s["total_interference_events"]),
         str(p.get("total_interference_events", "–"))),
        ("Mean tracking error", _num(s["mean_tracking_error_m"], "m"), ""),
        ("Mean tracking error from the first detection", _num(s["mean_tracking_error_after_interception_m"], "m"), ""),
        ("P3 solve time: median / 95th percentile / max",
         " / ".join(_num(solve.get(k), "", ".1f") for k in ("median", "p95", "max")) + " ms", ""),
        ("Plans not flown (solver fallbacks)", str(s.get("plan_fallbacks", 0)), ""),
        ("Target landed", "no" if landed is None else f"at step {landed}", ""),
    ]


def timeline(rec: Recording, report: dict[str, Any]) -> list[tuple[int, str, str]]:
    """(step, source, what) in step order: first detections, faults, commands, holds, errors, landing."""
    s, ps = report["summary"], report["per_step"]
    rows: list[tuple[int, str, str]] = []
    for a, k in (s.get("first_detection_step_per_agent") or {}).items():
        if k is not None:
            rows.append((int(k), f"agent {a}", "first detection of the target"))
    was = False
    for k, pairs in enumerate(ps["interference_pairs"]):
        now = bool(pairs)
        if now and not was:
            rows.append((k, "team", "interference: " + ", ".join(f"{a} inside {b}'s range" for a, b in pairs)))
        was = now
    for k, row in enumerate(rec.plan_status):
        for aid, st in zip(rec.agent_ids, row):
            if st.startswith("fallback") or st == "missing":
                rows.append((k, f"agent {aid}", "no plan (missing)" if st == "missing" else f"plan not flown: {st[9:]}"))
    for ev in rec.meta.get("events", []):
        rows.append((int(ev["step"]), str(ev["source"]), str(ev["text"])))
    if s.get("target_landed_step") is not None:
        rows.append((int(s["target_landed_step"]), "target", "landed (fail-safe after being jammed)"))
    end = rec.meta.get("run", {}).get("end_reason")
    if end:
        rows.append((s["steps"] - 1, "run", f"ended: {end}"))
    return _merge_runs(sorted(rows, key=lambda r: r[0]))


def _merge_runs(rows: list[tuple[int, str, str]]) -> list[tuple[int, str, str]]:
    """The same thing from the same source on consecutive steps is one row: 'no plan (missing), steps 6–16'."""
    last: dict[tuple[str, str], list[int]] = {}  # (who, what) -> [first step, last step, row index]
    out: list[tuple[int, str, str]] = []
    for k, who, what in rows:
        run = last.get((who, what))
        if run is not None and run[1] == k - 1:
            run[1] = k
            out[run[2]] = (run[0], who, f"{what}, steps {run[0]}–{k}")
            continue
        last[(who, what)] = [k, k, len(out)]
        out.append((k, who, what))
    return out


CSS = """body{font-family:system-ui,-apple-system,'Segoe UI',sans-serif;max-width:1100px;margin:1.5em auto;color:#222;
line-height:1.4;padding:0 1em}h1{margin-bottom:.1em}.sub{color:#555;margin-top:0}table{border-collapse:collapse;margin:.5em 0 1em}
th,td{border:1px solid #ccc;padding:4px 10px;text-align:left;vertical-align:top}th{background:#f3f3f3;font-weight:600}
td.n{text-align:right;font-variant-numeric:tabular-nums}figure{margin:1em 0}figure img{width:100%;border:1px solid #ddd}
figcaption{color:#444;font-size:.95em}pre{background:#f6f6f6;padding:8px;overflow:auto;font-size:.85em}
.grid{display:grid;grid-template-columns:1fr 1fr;gap:1.5em}.timeline{max-height:28em;overflow:auto}"""

CAPTIONS = {
    "top_down": "Top-down view: true target (black), fused estimate (red, dashed), each agent's path in its colour, "
                "sensing range R at a few steps (dashed circles), goal region and obstacles.",
    "trajectories_3d": "3D view: the same paths; each agent's sensing dodecahedron at the step of the plans shown.",
    "events": "Over time: which agents jam the target, which pairs interfere, and the tracking error.",
}


def write_html(rec: Recording, report: dict[str, Any], figures: list[Path], scenario_file: Path | None,
               out_dir: Path) -> Path:
    s = report["summary"]
    raw = _scenario(scenario_file)
    run = rec.meta.get("run", {})
    description = rec.meta.get("description") or raw.get("description") or ""
    how = [("Mode", run_mode(rec)), ("Seed", rec.meta.get("seed", raw.get("seed", "–")))]
    if run.get("end_reason"):
        how.append(("Ended", run["end_reason"]))
    if run.get("warmup_steps") is not None:
        how.append(("Warm-up", f"{run['warmup_steps']} steps before step 0 (engage, take off; target held)"))
    if run.get("wall_s") is not None:
        how.append(("Wall time", f"{run['wall_s']:.1f} s"))
    if run.get("command"):
        how.append(("Command", f"<code>{_e(run['command'])}</code>"))
    how_html = "".join(f"<tr><th>{_e(k)}</th><td>{v if k == 'Command' else _e(v)}</td></tr>" for k, v in how)
    params = "".join(f"<tr><th>{_e(k)}</th><td>{_e(v)}</td></tr>" for k, v in parameters(rec, raw))
    summ = "".join(f"<tr><th>{_e(q)}</th><td class=n>{_e(a)}</td><td class=n>{_e(b)}</td></tr>"
                   for q, a, b in summary_rows(report))
    tl = timeline(rec, report)
    tl_html = "".join(f"<tr><td class=n>{k}</td><td class=n>{k * rec.dt_s:g} s</td><td>{_e(src)}</td><td>{_e(txt)}</td></tr>"
                      for k, src, txt in tl) or "<tr><td colspan=4>nothing happened worth a line</td></tr>"
    figs = ""
    for f in figures:
        svg = f.with_suffix(".svg")
        link = f' (<a href="{_e(svg.name)}">SVG</a>)' if svg.exists() else ""
        figs += (f'<figure><img src="{_e(f.name)}" alt="{_e(CAPTIONS.get(f.stem, f.stem))}">'
                 f"<figcaption>{_e(CAPTIONS.get(f.stem, ''))}{link}</figcaption></figure>")
    cfg = ""
    if scenario_file is not None and scenario_file.is_file():
        cfg = (f"<details><summary>{_e(scenario_file.name)} as run</summary>"
               f"<pre>{_e(scenario_file.read_text(encoding='utf-8'))}</pre></details>")
    page = f"""<!doctype html><html lang="en"><head><meta charset="utf-8"><title>trackjam report: {_e(s['mission'])}</title>
<style>{CSS}</style></head><body>
<h1>{_e(s['mission'])}</h1><p class="sub">{_e(description) or 'trackjam run report'}</p>
<div class="grid"><div><h2>Run</h2><table>{how_html}</table></div>
<div><h2>Scenario</h2><table>{params}</table></div></div>
<h2>Summary</h2>
<p>Counted from the recording: a detection-and-jamming event is an agent with the true target inside its range R; an
interference event is an ordered pair of agents (i inside j's range), so one close pair counts twice. The paper
planned and counted with the dodecahedron inscribed in that sphere.</p>
<table><tr><th>quantity</th><th>true sphere, R = {rec.radius_m:g} m</th><th>paper's dodecahedron</th></tr>{summ}</table>
<h2>Timeline</h2><p>Step k is time t = k Δt from the mission start.</p>
<div class="timeline"><table><tr><th>step</th><th>t</th><th>who</th><th>what</th></tr>{tl_html}</table></div>
<h2>Figures</h2>{figs or '<p>no figures written</p>'}
<h2>Configuration</h2>{cfg}
<p>All numbers: <a href="report.json">report.json</a>.</p>
</body></html>"""
    path = out_dir / "report.html"
    path.write_text(page, encoding="utf-8")
    return path
