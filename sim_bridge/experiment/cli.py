"""`trackjam experiment SCENARIO.toml --out DIR` and `trackjam experiment sweep SWEEP.toml --out DIR`."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("args", nargs="+", metavar="SCENARIO.toml | sweep SWEEP.toml",
                   help="a scenario file, or 'sweep' and a sweep file")
    p.add_argument("--out", required=True, help="output directory (created if missing)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario key before validation, e.g. planner.agent_goal='\"target_goal\"' "
                        "(VALUE is a TOML value; repeatable; a sweep applies it to every trial)")
    add_sweep_arguments(p)


def add_sweep_arguments(p: argparse.ArgumentParser) -> None:
    """The options of `trackjam experiment sweep` (sim_bridge.experiment.sweep, .executor)."""
    p.add_argument("--workers", type=int, default=None,
                   help="sweep: local Dask cluster size in processes (default 2; not with --scheduler)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="sweep: run the trials on this running Dask scheduler, e.g. tcp://10.0.0.5:8786")
    p.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2",
                   help="sweep: also vary KEY over these values (agents, seed or a dotted scenario key such as "
                        "radar.range_m; repeatable; replaces the same key of the file's [grid])")
    p.add_argument("--trials", type=int, default=None, help="sweep: run only the first N trials of each configuration")
    p.add_argument("--duration-steps", type=int, default=None,
                   help="sweep: override the trials' length in steps (use a fresh --out)")
    p.add_argument("--aggregate-only", action="store_true",
                   help="sweep: run nothing, tabulate the finished trials in --out")


class _Progress:
    """A one-line progress bar on stderr (user interface, not diagnostics)."""

    def __init__(self, label: str) -> None:
        self.label = label
        self.tty = sys.stderr.isatty()

    def __call__(self, done: int, total: int) -> None:
        width = 30
        filled = int(width * done / max(total, 1))
        line = f"\r{self.label} [{'#' * filled}{'.' * (width - filled)}] {done}/{total}"
        if self.tty:
            sys.stderr.write(line + ("\n" if done == total else ""))
        else:  # a log file: one line per update
            sys.stderr.write(line[1:] + "\n")
        sys.stderr.flush()


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from companion.cli.errors import UsageError
    from sim_bridge.experiment.scenario import ScenarioError

    out = Path(args.out)
    try:
        if args.args[0] == "sweep":
            return run_sweep_command(args, out)
        if len(args.args) != 1:
            raise UsageError("usage: trackjam experiment SCENARIO.toml --out DIR")
        reject_sweep_options(args)
        from sim_bridge.experiment.runner import run_experiment
        from sim_bridge.experiment.scenario import apply_overrides, read_toml, scenario_from_dict

        raw = apply_overrides(read_toml(args.args[0]), args.set)
        scenario = scenario_from_dict(raw, args.args[0])
        out.mkdir(parents=True, exist_ok=True)
        rec = run_experiment(scenario, progress=_Progress(scenario.mission))
        rec.save(out / "recording.json")
        from sim_bridge.report.html import write_run_report

        _, report = write_run_report(rec, out, Path(args.args[0]), figures=not args.no_figures)
        s = report["summary"]
        sys.stdout.write(
            f"{s['mission']}: {s['steps']} steps, {s['agents']} agents; first detection step "
            f"{s['first_detection_step']}; detections/step {s['mean_detections_per_step']:.2f}; "
            f"interference/step {s['mean_interference_per_step']:.2f} ({s['total_interference_events']} events; "
            f"polytope {s['polytope']['total_interference_events']}); tracking error {s['mean_tracking_error_m']:.2f} m "
            f"(after interception {s['mean_tracking_error_after_interception_m'] or float('nan'):.2f} m); "
            f"P3 solve ms median {s['solve_ms']['median']:.0f} p95 {s['solve_ms']['p95']:.0f}\n"
            f"wrote {out / 'report.json'}\n")
        return 0
    except ScenarioError as exc:
        raise UsageError(str(exc)) from exc


def reject_sweep_options(args: argparse.Namespace) -> None:
    """A single experiment takes no sweep option: say so rather than ignore it."""
    from companion.cli.errors import UsageError

    given = [f"--{k.replace('_', '-')}" for k in ("workers", "scheduler", "grid", "trials", "duration_steps",
                                                   "aggregate_only") if getattr(args, k) not in (None, [], False)]
    if given:
        raise UsageError(f"{', '.join(given)}: sweep options (trackjam experiment sweep SWEEP.toml)")


def run_sweep_command(args: argparse.Namespace, out: Path) -> int:
    """`trackjam experiment sweep SWEEP.toml`: overrides and grid validated before any trial runs."""
    from companion.cli.errors import UsageError
    from sim_bridge.experiment.executor import SweepRunError
    from sim_bridge.experiment.sweep import load_sweep, parse_grid_option, run_sweep, write_tables

    if len(args.args) != 2:
        raise UsageError("usage: trackjam experiment sweep SWEEP.toml --out DIR")
    if args.workers is not None and args.scheduler is not None:
        raise UsageError("--workers sizes the local cluster; with --scheduler the cluster's workers run the trials")
    workers = 2 if args.workers is None else args.workers
    if workers < 1:
        raise UsageError("--workers must be at least 1")
    if args.duration_steps is not None and args.duration_steps < 1:
        raise UsageError("--duration-steps must be positive")
    if args.trials is not None and args.trials < 1:
        raise UsageError("--trials must be positive")
    sweep = load_sweep(args.args[1]).with_grid(parse_grid_option(args.grid)).with_overrides(args.set)
    out.mkdir(parents=True, exist_ok=True)
    if args.aggregate_only:
        table = write_tables(sweep, out, args.trials or sweep.spec.trials, figures=not args.no_figures)
    else:
        try:
            table = run_sweep(sweep, out, workers=workers, max_trials=args.trials, progress=_Progress(sweep.name),
                              figures=not args.no_figures, duration_steps=args.duration_steps,
                              scheduler=args.scheduler)
        except SweepRunError as exc:
            sys.stderr.write(f"trackjam experiment sweep: {exc}\n")
            return 1
    params = [k for k in table[0] if k not in ("config", "agents", "trials") and not k.endswith(("_mean", "_std",
                                                                                                   "_median"))]
    for row in table:
        extra = "  ".join(f"{k}={row[k]}" for k in params if k not in ("w1", "w2"))
        sys.stdout.write(
            f"{row['config']:>12s}  agents={row['agents']}  w1={row['w1']:g} w2={row['w2']:g}  "
            + (f"{extra}  " if extra else "") + f"trials={row['trials']}  "
            f"det/step={row['detections_mean']:.2f}±{row['detections_std']:.2f}  "
            f"int/step={row['interference_mean']:.2f}±{row['interference_std']:.2f}  "
            f"err={row['tracking_error_mean']:.2f}±{row['tracking_error_std']:.2f} m\n")
    return 0
