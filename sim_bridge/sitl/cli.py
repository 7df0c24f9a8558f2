"""`trackjam sitl SCENARIO.toml --out runs/NAME [--realtime]` and `trackjam report RECORDING.mcap [--out DIR]`."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="scenario TOML (the one format of trackjam experiment / sitl / bridge)")
    p.add_argument("--out", required=True, help="run directory (created; one holding a previous run is refused)")
    p.add_argument("--force", action="store_true", help="replace the previous run in --out")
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
    from sim_bridge.sitl.outdir import OutputDirError, check_output_dir, refuse_or_clear_previous_run
    from sim_bridge.sitl.plan import load
    from sim_bridge.sitl.ports import PortInUseError, check_ports, sitl_needs

    out = Path(args.out)
    try:
        sc = load(args.scenario)
        sitl = sc.sitl
        refuse_or_clear_previous_run(out, args.force)
        check_output_dir(out, sitl.min_free_mb)
        if not sitl.netns and not args.impair:
            check_ports(sitl_needs(sitl.zenoh_port_base, sitl.mavlink_port_base, [a.id for a in sc.agents],
                                   sitl.console_port if args.console else None))
    except (ScenarioFileError, OutputDirError, PortInUseError) as exc:
        raise UsageError(str(exc)) from exc
    if args.speed is not None and (not args.console or args.speed < 0):
        raise UsageError("--speed needs --console and a value >= 0")
    reported: list[Path] = []

    def review(rec: Path) -> None:  # --console: the report first, then the console stays up until Ctrl-C
        from sim_bridge.sitl.console import console_url, hold_console

        path, report = build_all(rec, out)
        reported.append(path)
        print(summary_text(report), flush=True)
        print(f"report: {path}", flush=True)
        hold_console(console_url(out / "gcs.toml"), sys.stdout, lambda: True)

    code = 0
    try:
        rec = run_sitl(args.scenario, out, realtime=args.realtime, timeout_s=args.timeout, console=args.console,
                       chaos=args.chaos, impair=args.impair, insecure=args.insecure, console_speed=args.speed,
                       after_mission=review if args.console and sys.stdin.isatty() else None)
    except (ScenarioFileError, ChaosSpecError, ImpairSpecError) as exc:
        raise UsageError(str(exc)) from exc
    except SitlError as exc:
        print(f"trackjam sitl: {exc}", flush=True)
        rec, code = out / "recording.mcap", 1
    except KeyboardInterrupt:
        if reported:  # Ctrl-C ends the console's review after the mission: the report is written
            return 0
        rec, code = out / "recording.mcap", 130
    if reported:
        return code
    return _report_after_run(rec, out, code)


def _report_after_run(rec: Path, out: Path, code: int) -> int:
    """The report from whatever was recorded; after a failed or interrupted run it says so."""
    try:
        path, report = build_all(rec, out)
    except (ValueError, OSError) as exc:
        print(f"no report: {exc}; the run directory is {out} (rebuild later: trackjam report {rec})", flush=True)
        return code or 1
    print(summary_text(report), flush=True)
    if code:
        print(f"the run did not complete: this report covers the {report['summary']['steps']} steps recorded", flush=True)
    print(f"report: {path}", flush=True)
    return code


def summary_text(report: dict[str, Any]) -> str:
    """The closing summary, in the words of `trackjam experiment`'s."""
    s = report["summary"]
    meta = s.get("meta", {})
    run = meta.get("run", {})

    def num(v: float | None, fmt: str = ".2f") -> str:
        return "-" if v is None else format(v, fmt)

    solve = s.get("solve_ms") or {}
    landed = s.get("target_landed_step")
    lines = [
        f"{s['mission']}: {run.get('mode', 'SITL')}, {s['steps']} steps after {run.get('warmup_steps', '?')} warm-up steps, "
        f"{s['agents']} agents" + (f", {run['wall_s']:.1f} s wall" if "wall_s" in run else "")
        + (f"; ended: {run['end_reason']}" if "end_reason" in run else ""),
        f"  first detection step {s['first_detection_step'] if s['first_detection_step'] is not None else 'never'}; "
        f"detections/step {num(s['mean_detections_per_step'])}; interference/step {num(s['mean_interference_per_step'])} "
        f"({s['total_interference_events']} events; polytope {s['polytope']['total_interference_events']}); "
        f"tracking error {num(s['mean_tracking_error_m'])} m (after interception "
        f"{num(s['mean_tracking_error_after_interception_m'])} m); P3 solve ms median {num(solve.get('median'), '.0f')} "
        f"p95 {num(solve.get('p95'), '.0f')}" + (f"; target landed at step {landed}" if landed is not None else ""),
    ]
    return "\n".join(lines)


def build_all(recording: Path, out_dir: Path) -> tuple[Path, dict[str, Any]]:
    """report.json, the figures and report.html from a SITL recording (and the run's run.json when present)."""
    from sim_bridge.report.html import write_run_report
    from sim_bridge.sitl.from_recording import recording_from_mcap

    rec = recording_from_mcap(recording)
    run_file = Path(recording).parent / "run.json"
    if run_file.is_file():
        rec.meta["run"] = json.loads(run_file.read_text(encoding="utf-8"))
    scenario = Path(recording).parent / "scenario.toml"
    return write_run_report(rec, out_dir, scenario_file=scenario if scenario.is_file() else None)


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
        path, report = build_all(rec, out)
    except ValueError as exc:
        raise UsageError(str(exc)) from exc
    print(summary_text(report))
    print(f"report: {path}")
    return 0
