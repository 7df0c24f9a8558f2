"""`trackjam bench ...`: benchmarks that print their figures."""
from __future__ import annotations

import argparse
import importlib
from collections.abc import Sequence


# bench -> (help, "module:function" adding its arguments, or None for the ones defined here)
BENCHES: dict[str, tuple[str, str | None]] = {
    "planner": ("P3/P2 solve times on seeded instances (Table 1 configurations)", None),
    "table1": ("the paper's Table 1: centralized P2 vs distributed P3 solve times", None),
    "bridge": ("SITL bridge: CPU per vehicle per simulated second, lock-step speed-up",
               "sim_bridge.bench:add_bench_arguments"),
    "companion": ("step latency per agent and setpoint-stream gaps in lock-step SITL",
                  "sim_bridge.sitl.bench:add_bench_arguments"),
    "resources": ("one companion's CPU and peak RSS in a 9-agent, T = 5 lock-step run",
                  "sim_bridge.sitl.resources:add_arguments"),
    "budget": ("P3 under a per-solve QP budget against the exact optimum: time and regret",
               "companion.bench.budget:add_arguments"),
    "safety": ("runs' flown positions against the hard constraints: separation, floor, area, obstacle segments",
               "companion.bench.safety:add_arguments"),
}


def add_arguments(p: argparse.ArgumentParser, argv: Sequence[str] | None = None) -> None:
    """Every bench is listed; only the one `argv` (the words after `bench`) names has its arguments
    loaded, so `trackjam bench planner` never imports the SITL harness. `argv` None: load all."""
    sub = p.add_subparsers(dest="bench", required=True, metavar="BENCH")
    chosen = None if argv is None else next((a for a in argv if not a.startswith("-")), None)
    for name, (help_text, adder) in BENCHES.items():
        bp = sub.add_parser(name, help=help_text, description=help_text)
        if argv is not None and name != chosen:
            continue
        if adder is None:
            _LOCAL[name](bp)
        else:
            module, fn = adder.split(":")
            getattr(importlib.import_module(module), fn)(bp)


def _planner_arguments(planner: argparse.ArgumentParser) -> None:
    planner.add_argument("--trials", type=int, default=20)
    planner.add_argument("--seed", type=int, default=2022)
    planner.add_argument("--backend", default=None, help="backend under test (default: the default backend)")
    planner.add_argument("--baseline", default="gurobi", help="baseline backend, used when installed ('none' to skip)")
    planner.add_argument("--time-limit", type=float, default=30.0, help="per-solve time limit (s)")
    planner.add_argument("--quick", action="store_true", help="a small subset of configurations")
    planner.add_argument("--no-p2", action="store_true", help="skip the centralized P2 solves")
    planner.add_argument("--json", default=None, help="also write the table to this JSON file")
    planner.add_argument("--only", default=None, help="comma-separated texts: run only configurations whose name contains one of them")


def _table1_arguments(table1: argparse.ArgumentParser) -> None:
    table1.add_argument("--trials", type=int, default=20, help="random instances per (agents, T) (paper: 20)")
    table1.add_argument("--seed", type=int, default=2022)
    table1.add_argument("--backend", default="scip", help="one MIQP solver for P2 and P3, as in the paper (cross-check)")
    table1.add_argument("--baseline", default="gurobi", help="also time this backend when installed ('none' to skip)")
    table1.add_argument("--time-limit", type=float, default=60.0, help="per-solve time limit (s)")
    table1.add_argument("--mip-gap", type=float, default=1e-4, help="relative gap (1e-4: Gurobi's default, as in the paper)")
    table1.add_argument("--no-p2", action="store_true", help="skip the centralized P2 solves")
    table1.add_argument("--json", default=None, help="also write the table to this JSON file")


_LOCAL = {"planner": _planner_arguments, "table1": _table1_arguments}


def run(args: argparse.Namespace) -> int:
    if args.bench == "planner":
        from companion.bench.planner import run_planner_bench

        return run_planner_bench(args)
    if args.bench == "budget":
        from companion.bench.budget import run_budget_bench

        return run_budget_bench(args)
    if args.bench == "safety":
        from companion.bench.safety import run_safety_bench

        return run_safety_bench(args)
    if args.bench == "table1":
        from sim_bridge.experiment.table1 import run_table1

        return run_table1(args)
    if args.bench == "companion":
        from sim_bridge.sitl.bench import run_companion_bench

        return run_companion_bench(args)
    if args.bench == "resources":
        from sim_bridge.sitl.resources import run_resource_bench

        return run_resource_bench(args)
    if args.bench == "bridge":
        from sim_bridge.bench import run_bridge_bench

        return run_bridge_bench(args)
    raise SystemExit(f"unknown bench {args.bench}")
