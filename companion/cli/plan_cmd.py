"""`trackjam plan INSTANCE.json`: solve one P3 instance, print the JSON result on stdout."""
from __future__ import annotations

import argparse
import json
import sys


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("instance", help="P3 instance JSON file ('-' for stdin)")
    from companion.core.planning.backends import DEFAULT_BACKEND

    p.add_argument("--backend", default=DEFAULT_BACKEND,
                   help=f"solver backend (default: {DEFAULT_BACKEND}; scip; gurobi if installed)")
    p.add_argument("--time-limit", type=float, default=None, help="solver time limit in seconds")


def run(args: argparse.Namespace) -> int:
    from companion.cli.errors import UsageError
    from companion.core.planning.backends import BackendUnavailable, available_backends
    from companion.core.planning.p3 import solve_p3
    from companion.instances import InstanceError, problem_from_json

    try:
        text = sys.stdin.read() if args.instance == "-" else open(args.instance, encoding="utf-8").read()
    except OSError as exc:
        raise UsageError(f"cannot read instance: {exc}") from exc
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as exc:
        raise UsageError(f"instance is not valid JSON: {exc}") from exc
    try:
        problem = problem_from_json(raw)
    except InstanceError as exc:
        raise UsageError(f"invalid instance: {exc}") from exc
    if args.backend not in available_backends():
        raise UsageError(f"unknown backend {args.backend!r}; choose from {available_backends()}")
    if args.time_limit is not None and not args.time_limit > 0:
        raise UsageError("--time-limit must be positive")
    try:
        result = solve_p3(problem, backend=args.backend, time_limit=args.time_limit)
    except BackendUnavailable as exc:
        raise UsageError(str(exc)) from exc
    json.dump(result.to_json(), sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0 if result.usable else 1
