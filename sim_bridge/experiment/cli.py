"""`trackjam experiment SCENARIO.toml --out DIR` and `trackjam experiment sweep SWEEP.toml --out DIR`."""
from __future__ import annotations

import argparse
import sys


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("args", nargs="+", metavar="SCENARIO.toml | sweep SWEEP.toml",
                   help="a scenario file, or 'sweep' and a sweep file")
    p.add_argument("--out", required=True, help="output directory (created if missing)")
    p.add_argument("--workers", type=int, default=2, help="sweep: process-pool size (at most 2 on this machine)")
    p.add_argument("--trials", type=int, default=None, help="sweep: run only the first N trials of each configuration")
    p.add_argument("--duration-steps", type=int, default=None,
                   help="sweep: override the trials' length in steps (use a fresh --out)")
    p.add_argument("--aggregate-only", action="store_true",
                   help="sweep: run nothing, tabulate the finished trials in --out")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario key before validation, e.g. planner.agent_goal='\"target_goal\"' "
                        "(VALUE is a TOML value; repeatable)")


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
            if len(args.args) != 2:
                raise UsageError("usage: trackjam experiment sweep SWEEP.toml --out DIR")
            from sim_bridge.experiment.sweep import load_sweep, run_sweep

            sweep = load_sweep(args.args[1])
            if not 1 <= args.workers <= 2:
                raise UsageError("--workers must be 1 or 2")
            out.mkdir(parents=True, exist_ok=True)
            if args.duration_steps is not None and args.duration_steps < 1:
                raise UsageError("--duration-steps must be positive")
            if args.aggregate_only:
                from sim_bridge.experiment.sweep import write_tables

                table = write_tables(sweep, out, args.trials or sweep.spec.trials, figures=not args.no_figures)
            else:
                table = run_sweep(sweep, out, workers=args.workers, max_trials=args.trials,
                                  progress=_Progress(sweep.name), figures=not args.no_figures,
                                  duration_steps=args.duration_steps)
            for row in table:
                sys.stdout.write(
                    f"{row['config']:>12s}  agents={row['agents']}  trials={row['trials']}  "
                    f"det/step={row['detections_mean']:.2f}±{row['detections_std']:.2f}  "
                    f"int/step={row['interference_mean']:.2f}±{row['interference_std']:.2f}  "
                    f"err={row['tracking_error_mean']:.2f}±{row['tracking_error_std']:.2f} m\n")
            return 0
        if len(args.args) != 1:
            raise UsageError("usage: trackjam experiment SCENARIO.toml --out DIR")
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
