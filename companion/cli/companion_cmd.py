"""`trackjam companion --config config/agents/agentN.toml [--check]`: run one drone's companion service, or its preflight."""
from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="agent config TOML (its mission_file is resolved next to it)")
    p.add_argument("--check", action="store_true",
                   help="preflight: validate the config, check autopilot, Zenoh peers, radar, clock and disk, "
                        "print one PASS/FAIL line each; exit 0 only if all pass")
    p.add_argument("--check-wait", type=float, default=5.0, metavar="S", help="preflight: longest listen (s)")
    p.add_argument("--max-clock-offset", type=float, default=0.05, metavar="S",
                   help="preflight: largest clock offset to a peer (s; default 0.05)")
    p.add_argument("--min-free-mb", type=float, default=200.0, help="preflight: free space needed for logs (MB)")


def run(args: argparse.Namespace) -> int:
    import asyncio
    import signal

    from companion.cli.errors import UsageError
    from companion.mission import ConfigError, load_agent_config

    try:
        cfg, mission = load_agent_config(args.config, check_key_permissions=not args.check)  # --check: own line
    except ConfigError as exc:
        if args.check:
            print(f"FAIL config    {exc}")
        raise UsageError(str(exc)) from exc

    if args.check:
        from companion.preflight import PreflightSettings, run_checks

        if not (args.check_wait > 0 and args.max_clock_offset > 0 and args.min_free_mb >= 0):
            raise UsageError("--check-wait and --max-clock-offset must be positive, --min-free-mb not negative")
        print(f"PASS config    {args.config}: agent {cfg.agent_id}, mission {mission.mission!r}, "
              f"autopilot {cfg.autopilot_url}", flush=True)
        checks = asyncio.run(run_checks(cfg, mission, PreflightSettings(args.check_wait, args.max_clock_offset,
                                                                        args.min_free_mb)))
        for c in checks:
            print(c.line(), flush=True)
        return 0 if all(c.ok for c in checks) else 1

    import sys

    from companion.service import EXIT_DUPLICATE_ID, Companion, DuplicateAgentId

    async def main() -> None:
        comp = Companion(cfg, mission)
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, comp.stop)
        await comp.run()

    try:
        asyncio.run(main())
    except DuplicateAgentId as exc:  # one agent id, one drone: the newcomer refuses to run
        print(f"trackjam companion: refused: {exc}", file=sys.stderr)
        return EXIT_DUPLICATE_ID
    return 0
