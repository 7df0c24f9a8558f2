"""`trackjam bench budget`: what a per-solve QP budget (`[planner] qp_limit`) costs P3.

Seeded sequential rounds (agents 1..N in id order, each seeing the plans before it) are
drawn and every P3 instance of them is solved exactly (bnb, no budget, up to the time
limit) and under each budget, in the same run. Printed per budget: solve time (build +
search + verification, this process) and the objective's regret against the exact
optimum, in the objective's own units (a detection is worth w1, an interference costs w2).
`--slots-ms` adds rows for solves stopped by a time limit instead (the companion's slot,
(Δt − fuse − reserve)/N = 94 ms for 9 agents at Δt = 1 s): those depend on the machine and its load.
`--goal target_prediction` (the default, as the companion's `[planner] agent_goal`) sets every
agent's goal to the target's last predicted position; `target_goal` to the target's own goal.
"""
from __future__ import annotations

import argparse

import numpy as np

from dataclasses import replace

from companion.bench.instances import make_scenario, sequential_round
from companion.core.planning.p3 import P3Problem, Weights, solve_p3
from companion.core.planning.result import PlanResult


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--limits", type=int, nargs="+", default=[25, 50, 100, 200, 400], help="budgets in node QPs")
    p.add_argument("--agents", type=int, default=9)
    p.add_argument("--horizon", type=int, default=5)
    p.add_argument("--family", default="clustered", choices=("clustered", "random"))
    p.add_argument("--trials", type=int, default=6, help="rounds (each gives `agents` instances)")
    p.add_argument("--seed", type=int, default=5)
    p.add_argument("--w1", type=float, default=10.0)
    p.add_argument("--w2", type=float, default=7.0)
    p.add_argument("--w3", type=float, default=1.0)
    p.add_argument("--time-limit", type=float, default=20.0, help="the exact solves' limit (s)")
    p.add_argument("--slots-ms", type=float, nargs="*", default=[], help="also solve under these time limits (ms)")
    p.add_argument("--goal", default="target_prediction", choices=("target_prediction", "target_goal"),
                   help="the agents' goal G (the companion's [planner] agent_goal)")


def _row(name: str, times: list[float], regrets: list[float] | None, statuses: list[str], nodes: int,
         qps: int) -> str:
    t = 1e3 * np.asarray(times)
    cols = f"{name:>8} {np.median(t):9.2f} {np.percentile(t, 99):9.2f} {t.max():9.2f}"
    work = f" {nodes:>9} {qps:>9}"
    if regrets is None:
        return cols + f" {'-':>11} {'-':>10} {'-':>9} {sum(s != 'optimal' for s in statuses):>9}" + work
    r = np.asarray(regrets)
    return cols + (f" {r.mean():11.3f} {r.max():10.2f} {np.mean(np.abs(r) < 1e-6):9.2f} "
                   f"{sum(s != 'optimal' for s in statuses):>9}") + work


def _work(results: list[PlanResult]) -> tuple[int, int]:
    return sum(int(r.extra.get("nodes", 0)) for r in results), sum(int(r.extra.get("qps", 0)) for r in results)


def run_budget_bench(args: argparse.Namespace) -> int:
    from companion.cli.main import UsageError

    if args.trials < 1 or args.agents < 1 or any(L < 1 for L in args.limits):
        raise UsageError("--trials, --agents and every --limits value must be >= 1")
    if any(not ms > 0 for ms in args.slots_ms):
        raise UsageError("every --slots-ms value must be positive")
    rng = np.random.default_rng(args.seed)
    weights = Weights(w1=args.w1, w2=args.w2, w3=args.w3)
    problems: list[P3Problem] = []
    for _ in range(args.trials):
        sc = make_scenario(rng, args.agents, args.horizon, args.family, 0, weights, p1_backend="bnb")
        if args.goal == "target_prediction":
            sc = replace(sc, goal=np.asarray(sc.target_prediction[-1], float))
        problems += [p for p, _ in sequential_round(sc, lambda p: solve_p3(p, backend="bnb", qp_limit=max(args.limits)))]
    exact = [solve_p3(p, backend="bnb", time_limit=args.time_limit) for p in problems]
    usable = [i for i, e in enumerate(exact) if e.usable and e.objective is not None]
    print(f"P3 under a QP budget: {len(problems)} instances ({args.trials} {args.family} rounds of {args.agents} agents, "
          f"T = {args.horizon}, w = ({args.w1:g}, {args.w2:g}, {args.w3:g}), goal {args.goal}, seed {args.seed}); "
          f"times in ms")
    print(f"{'budget':>8} {'t p50':>9} {'t p99':>9} {'t max':>9} {'regret mean':>11} {'regret max':>10} "
          f"{'= exact':>9} {'not opt.':>9} {'nodes':>9} {'QPs':>9}")
    print(_row("exact", [exact[i].solve_time_s for i in usable], None, [exact[i].status for i in usable],
               *_work([exact[i] for i in usable])))
    runs = [(str(L), {"qp_limit": L}) for L in args.limits] + \
        [(f"{ms:g}ms", {"time_limit": ms / 1e3}) for ms in args.slots_ms]
    for name, kw in runs:
        res = [solve_p3(problems[i], backend="bnb", **kw) for i in usable]
        bad = [r for r in res if not r.usable or r.objective is None]
        if bad:
            print(f"{name:>8} {len(bad)} solves without a plan: {bad[0].status} {bad[0].message[:120]}")
            continue
        regrets = [float(r.objective) - float(exact[i].objective) for r, i in zip(res, usable)]  # type: ignore[arg-type]
        print(_row(name, [r.solve_time_s for r in res], regrets, [r.status for r in res], *_work(res)))
    print("regret = objective under the budget − exact optimum (≥ 0; w1 per lost detection, w2 per extra interference); "
          "'= exact': share of instances where the budget found the optimum; 'not opt.': stopped by the budget or the limit; "
          "nodes, QPs: summed over the instances")
    return 0
