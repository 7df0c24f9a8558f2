"""`trackjam sitl SCENARIO.toml --out runs/NAME [--realtime]` and `trackjam report RECORDING.mcap [--out DIR]`."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="scenario TOML (the one format of trackjam experiment / sitl / bridge)")
    p.add_argument("--out", required=True, help="run directory (created)")
    p.add_argument("--realtime", action="store_true", help="wall-clock instead of lock-step")
    p.add_argument("--timeout", type=float, default=600.0, help="wall-time limit of the whole run (s)")
    p.add_argument("--chaos", default="", help="faults on the mission clock, e.g. 'kill:agent=2,at=10,restart=5' "
                   "or 'heartbeat:agent=1,at=8,for=4;deny:agent=1,at=8,for=4' (see sim_bridge/sitl/chaos.py)")
    p.add_argument("--impair", default="", help="degraded links without netem, e.g. 'loss=20,delay=50,jitter=20' "
                   "(%%, ms, ms) on every companion's Zenoh and MAVLink link (needs root; sim_bridge/impair.py)")
    p.add_argument("--insecure", action="store_true",
                   help="plain TCP and unsigned MAVLink (debugging; default: a per-run team CA, mTLS + ACL, signing)")
    p.add_argument("--console", action="store_true",
                   help="also run the operator console (http://127.0.0.1:[sitl] console_port, default 8080); lock-step "
                        "is then paced at --speed x real time and, at a terminal, the console stays up after the "
                        "mission until Ctrl-C")
    p.add_argument("--speed", type=float, default=None,
                   help="with --console: lock-step at most this many times real time (default 1; 0: unpaced)")


def run(args: argparse.Namespace) -> int:
    from companion.cli.errors import UsageError
    from sim_bridge.impair import ImpairSpecError
    from sim_bridge.sitl.chaos import ChaosSpecError, parse_chaos
    from sim_bridge.sitl.harness import SitlError, run_sitl
    from sim_bridge.sitl.plan import ScenarioFileError

    try:
        parse_chaos(args.chaos)
        if args.impair:
            import numpy as np

            from sim_bridge.impair import parse_impair

            parse_impair(args.impair, np.random.default_rng(0))  # checked before anything starts
    except (ChaosSpecError, ImpairSpecError) as exc:
        raise UsageError(str(exc)) from exc
    from sim_bridge.sitl.outdir import OutputDirError, check_output_dir
    from sim_bridge.sitl.plan import load

    out = Path(args.out)
    try:
        check_output_dir(out, load(args.scenario).sitl.min_free_mb)
    except (ScenarioFileError, OutputDirError) as exc:
        raise UsageError(str(exc)) from exc
    if args.speed is not None and (not args.console or args.speed < 0):
        raise UsageError("--speed needs --console and a value >= 0")
    reported: list[Path] = []

    def review(rec: Path) -> None:  # --console: the report first, then the console stays up until Ctrl-C
        from sim_bridge.sitl.console import console_url, hold_console

        reported.append(build_all(rec, out))
        print(f"report: {reported[0]}", flush=True)
        hold_console(console_url(out / "gcs.toml"), sys.stdout, lambda: True)

    try:
        rec = run_sitl(args.scenario, out, realtime=args.realtime, timeout_s=args.timeout, console=args.console,
                       chaos=args.chaos, impair=args.impair, insecure=args.insecure, console_speed=args.speed,
                       after_mission=review if args.console and sys.stdin.isatty() else None)
    except (ScenarioFileError, ChaosSpecError, ImpairSpecError) as exc:
        raise UsageError(str(exc)) from exc
    except SitlError as exc:
        print(f"trackjam sitl: {exc}")
        return 1
    if reported:
        return 0
    path = build_all(rec, out)
    print(f"report: {path}")
    return 0


def build_all(recording: Path, out_dir: Path) -> Path:
    from sim_bridge.report.figures import write_figures
    from sim_bridge.report.report import build_report, write_report
    from sim_bridge.sitl.from_recording import recording_from_mcap
    from sim_bridge.sitl.report_html import write_html

    rec = recording_from_mcap(recording)
    report = build_report(rec)
    write_report(report, out_dir)
    figs = write_figures(rec, report, out_dir)
    configs = [out_dir / "scenario.toml"]
    return write_html(report, [Path(f) for f in figs], configs, out_dir)


def add_report_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", help="MCAP recording written by trackjam sitl")
    p.add_argument("--out", default=None, help="output directory (default: next to the recording)")


def run_report(args: argparse.Namespace) -> int:
    from companion.cli.errors import UsageError

    rec = Path(args.recording)
    if not rec.is_file():
        raise UsageError(f"no such recording: {rec}")
    out = Path(args.out) if args.out else rec.parent
    out.mkdir(parents=True, exist_ok=True)
    try:
        path = build_all(rec, out)
    except ValueError as exc:
        raise UsageError(str(exc)) from exc
    print(f"report: {path}")
    return 0
