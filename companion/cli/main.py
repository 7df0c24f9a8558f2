"""`trackjam` console entry point: one command, one subcommand per part.

Subcommand modules are registered by name and imported only when their
command runs, so the lean companion install never imports plotting, the
console or the bridge.
"""
from __future__ import annotations

import argparse
import importlib
import inspect
import logging
import sys
from collections.abc import Sequence
from typing import Any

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


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The parser for `argv`: every subcommand is listed, but only the one `argv` names is loaded
    (its module's `add_arguments`), so `trackjam --help` and `trackjam plan ...` import no SITL
    harness, bench or console. Without `argv` every subcommand is loaded (for docs and tests)."""
    parser = argparse.ArgumentParser(prog="trackjam", description=__doc__.splitlines()[0])
    parser.add_argument("--log-level", default="WARNING", help="python logging level")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    chosen = None if argv is None else _chosen_command(argv)
    for name, (module, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module, _command=name)
        if argv is None:
            importlib.import_module(module).add_arguments(p)
        elif name == chosen:
            _add_arguments(importlib.import_module(module), p, argv)
    return parser


def _add_arguments(mod: Any, parser: argparse.ArgumentParser, argv: Sequence[str]) -> None:
    """`mod.add_arguments(parser)`, with the words after the subcommand when it takes them (nested lazy loading)."""
    if "argv" in inspect.signature(mod.add_arguments).parameters:
        words = list(argv)
        at = words.index(parser.prog.split()[-1]) if parser.prog.split()[-1] in words else len(words)
        mod.add_arguments(parser, words[at + 1:])
    else:
        mod.add_arguments(parser)


def _chosen_command(argv: Sequence[str]) -> str | None:
    """The subcommand `argv` names (the first word that is not a global option or its value)."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--log-level")
    pre.add_argument("command", nargs="?")
    known, _ = pre.parse_known_args(list(argv))
    return known.command if known.command in SUBCOMMANDS else None


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv)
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
