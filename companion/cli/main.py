"""`trackjam` console entry point: one command, one subcommand per part.

Subcommand modules are registered by name and imported only when their
command runs, so the lean companion install never imports plotting, the
console or the bridge.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from companion.cli.errors import UsageError

# name -> (module exposing `add_arguments(parser)` and `run(args) -> int`, help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "plan": ("companion.cli.plan_cmd", "solve one P3 instance (JSON) and print the result"),
    "bench": ("companion.cli.bench_cmd", "benchmarks: planner, ..."),
    "companion": ("companion.cli.companion_cmd", "run one drone's companion service"),
    "bridge": ("sim_bridge.cli", "SITL bridge: emulated autopilots, radar, target, simulation clock"),
    "experiment": ("sim_bridge.experiment.cli", "closed-loop paper experiments and sweeps (in process)"),
    "sitl": ("sim_bridge.sitl.cli", "fly a whole SITL mission from one scenario file and write its report"),
    "report": ("sim_bridge.sitl.report_cli", "rebuild a run's report from its MCAP recording"),
    "replay": ("sim_bridge.replay", "re-publish an MCAP recording on Zenoh (e.g. for the console)"),
    "gcs": ("gcs.cli", "operator console: web page, status table, team and emergency commands"),
    "certs": ("companion.cli.certs_cmd", "make a team CA and certificates for Zenoh mTLS + access control"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="trackjam", description=__doc__.splitlines()[0])
    parser.add_argument("--log-level", default="WARNING", help="python logging level")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text)
        p.set_defaults(_module=module, _command=name)
        _module_add_arguments(module, p)
    return parser


def _module_add_arguments(module: str, parser: argparse.ArgumentParser) -> None:
    mod = importlib.import_module(module)
    mod.add_arguments(parser)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    mod = importlib.import_module(args._module)
    try:
        return int(mod.run(args) or 0)
    except UsageError as exc:
        # `args.command` may be a subcommand's own positional (gcs cmd's "hold"): label by the subcommand's name
        action = getattr(args, "gcs_action", None)
        print(f"trackjam {args._command}{' ' + action if action else ''}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `trackjam plan ... | head`: the reader left; nothing to say, no traceback
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    sys.exit(main())
