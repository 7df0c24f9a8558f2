"""The search's fixed instance set: node counts, QPs and times of `bnb` on seeded P3 rounds.

    python -m companion.bench.planner_search [--only c9T5tp,c7T10] [--json out.json]
    python -m companion.bench.planner_search --write tests/data/search_instances.json   # redraw the set
    python -m companion.bench.planner_search --recorded RUN_DIR [--budgets 150 600] [--exact-time 3]

Five groups, each one sequential round (or two) of the bench's clustered scenarios (`instances`), the
peers' plans from a budgeted solve (`qp_limit` 60, `DRAW_QP_LIMIT`), so every instance is one a drone
meets: `c9T5w1` (9 agents, T = 5, w = 1, the target's own goal; 2 rounds), `c9T5w1071` (w = 10, 7, 1),
`c3T10`, `c7T10` (T = 10, the target's goal) and `c9T5tp` (9 agents, T = 5, every goal the target's last
predicted position, the companion's default `[planner] agent_goal`; 2 rounds). Each instance is solved
by `branch_and_bound` on its disjunctive form under a time limit (3 s at T = 5, 5 s at T = 10), under
the companion's QP budget (`defaults.QP_LIMIT`) and under its 9-agent time slot (94 ms); `--budgets`
adds each budget's proved share, regret against the best objective found and time. Node and QP counts do not
depend on the machine except where the time limit ends the search.

The set is stored (`tests/data/search_instances.json`, the `trackjam plan` format) so that every
version of the search is measured on the same instances: redrawing it solves the peers' plans
with the version at hand.

`--recorded DIR`: the instances the companions solved in a run with `record_p3` (every
`p3_agent*.jsonl` under DIR), each solved as the companion solves it (`branch_and_bound` on its
disjunctive form, the recorded warm start as the hint) under each budget (default: the recorded
`qp_limit`), against a long exact solve (`--exact-time`, 3 s); the recorded answers' own optimal
share is printed next to the replay's as a check that the replay is the companions' search.
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from companion import defaults as D
from companion.bench.instances import constant_velocity_plan, make_scenario
from companion.core.planning.backends.bnb import branch_and_bound
from companion.core.planning.p3 import P3Problem, Weights, solve_p3
from companion.instances import problem_from_json, problem_to_instance

STORED = Path(__file__).resolve().parents[2] / "tests" / "data" / "search_instances.json"

#: name -> (seed, agents, T, weights, rounds, goal at the target's last predicted position, time limit s)
GROUPS: dict[str, tuple[int, int, int, Weights, int, bool, float]] = {
    "c9T5w1": (11, 9, 5, Weights(), 2, False, 3.0),
    "c9T5w1071": (12, 9, 5, Weights(10, 7, 1), 1, False, 3.0),
    "c3T10": (13, 3, 10, Weights(), 1, False, 5.0),
    "c7T10": (14, 7, 10, Weights(), 1, False, 5.0),
    "c9T5tp": (21, 9, 5, Weights(), 2, True, 3.0),
}
#: the budget the stored set's peers' plans were solved with (a redraw keeps it, so the set stays the same)
DRAW_QP_LIMIT = 60
#: the companion's budget (`[planner] qp_limit`) and its 9-agent slot
QP_BUDGET, SLOT_S = D.QP_LIMIT, 0.094


def group_instances(name: str) -> list[P3Problem]:
    seed, n, T, w, rounds, to_prediction, _ = GROUPS[name]
    rng = np.random.default_rng(seed)
    out: list[P3Problem] = []
    for _ in range(rounds):
        sc = make_scenario(rng, n, T, "clustered", 0, w)
        goal = np.asarray(sc.target_prediction[-1], float) if to_prediction else sc.goal
        plans = {k + 1: constant_velocity_plan(s, T) for k, s in enumerate(sc.agent_states)}
        for k in range(n):
            # the paper's objective (tie_break 0): the set's node counts are those of the untied P3
            p = replace(sc.p3(k, {i: q for i, q in plans.items() if i != k + 1}), goal=goal, tie_break=0.0)
            r = solve_p3(p, qp_limit=DRAW_QP_LIMIT)
            if r.usable and r.positions is not None:
                plans[k + 1] = r.positions
            out.append(p)
    return out


def _budget_line(q: int, got: list[dict]) -> str:
    """One budget's line: proved optimal, regret (objective − the best objective any solve of the instance
    found, in the objective's units; an instance no budgeted solve gave a plan for is counted apart) and time."""
    regrets, times, proved, none, infeasible = [], [], 0, 0, 0
    for x in got:
        b = x[f"at{q}qp"]
        found = [v for v in [x["objective"]] + [x[k]["objective"] for k in x if k.startswith("at")] if v is not None]
        times.append(b["t"])
        proved += b["status"] == "optimal"
        if not found:  # the hard constraints leave no plan (the companion flies the recovery form)
            infeasible += 1
        elif b["objective"] is None:
            none += 1
        else:
            regrets.append(b["objective"] - min(found))
    r = np.asarray(regrets) if regrets else np.zeros(1)
    t = 1e3 * np.asarray(times)
    return (f"{'':>10} at {q} QPs: optimal {proved} of {len(got)}, regret mean {r.mean():.2f} max {r.max():.2f}"
            f"{f', {none} without a plan' if none else ''}{f', {infeasible} infeasible' if infeasible else ''}; time p50 {np.median(t):.1f} max {t.max():.1f} ms")


def recorded_solves(root: Path) -> list[dict]:
    """Every line of every `p3_agent*.jsonl` under `root` (the companions' `record_p3`), in file order."""
    out = []
    for f in sorted(root.rglob("p3_agent*.jsonl")):
        with f.open(encoding="utf-8") as fh:
            out += [json.loads(line) for line in fh if line.strip()]
    return out


def _matches(line: dict, status: str, objective: float | None) -> bool:
    """The replay at the recorded budget gave the recorded answer. A recorded "recovery" is a first stage
    without a plan (the dispatcher then flew the recovery form, which the replay does not run)."""
    rec = line["answer"]
    if rec["status"] == "recovery":
        return objective is None
    if status != rec["status"]:
        return False
    if rec["objective"] is None or objective is None:
        return rec["objective"] is None and objective is None
    return abs(objective - rec["objective"]) <= 1e-9 * max(1.0, abs(rec["objective"]))


def run_recorded(root: Path, budgets: list[int], exact_time: float, json_path: str | None = None) -> int:
    lines = recorded_solves(root)
    if not lines:
        raise SystemExit(f"no p3_agent*.jsonl lines under {root}")
    recorded_q = sorted({int(x["qp_limit"]) for x in lines if x.get("qp_limit")})
    qs = budgets or recorded_q
    statuses = [x["answer"]["status"] for x in lines]
    counts = {k: statuses.count(k) for k in sorted(set(statuses))}
    print(f"recorded: {len(lines)} P3 solves of {len({x['agent'] for x in lines})} agents under {root}, "
          f"qp_limit {recorded_q or 'none'}; recorded optimal {counts.get('optimal', 0)} of {len(lines)} "
          f"({100.0 * counts.get('optimal', 0) / len(lines):.1f} %) {counts}")
    rows, same = [], {q: 0 for q in qs if q in recorded_q}
    via_dispatch = dict.fromkeys(same, 0)
    for x in lines:
        problem = problem_from_json(x["instance"])
        dq = problem.disjunctive_form()
        hint = None if x["warm_start"] is None else np.asarray(x["warm_start"], float).reshape(-1)
        t0 = time.perf_counter()
        r = branch_and_bound(dq, time_limit=exact_time, hint=hint)
        row = dict(agent=x["agent"], request_id=x["request_id"], status=r.status, objective=r.objective,
                   t=time.perf_counter() - t0, qps=r.qps, recorded=x["answer"])
        for q in qs:
            t1 = time.perf_counter()
            b = branch_and_bound(dq, hint=hint, qp_limit=q)
            row[f"at{q}qp"] = dict(status=b.status, objective=b.objective, t=time.perf_counter() - t1, qps=b.qps)
            if q in same and x.get("qp_limit") == q:
                if _matches(x, b.status, b.objective):
                    same[q] += 1
                else:  # e.g. no plan in the budget: the dispatcher went on to the recovery search
                    ws = None if hint is None else hint.reshape(-1, 3)
                    d = solve_p3(problem, warm_start=ws, qp_limit=q)
                    via_dispatch[q] += _matches(x, d.status, d.objective if d.usable else None)
        rows.append(row)
    exact = sum(x["status"] == "optimal" for x in rows)
    t = np.asarray([x["t"] for x in rows])
    print(f"{'':>10} exact ({exact_time:g} s limit): optimal {exact} of {len(rows)} ({100.0 * exact / len(rows):.1f} %); "
          f"time p50 {1e3 * np.median(t):.1f} max {1e3 * t.max():.1f} ms")
    for q in qs:
        print(_budget_line(q, rows))
    for q, k in same.items():
        n = sum(x.get("qp_limit") == q for x in lines)
        print(f"{'':>10} replay at the recorded {q} QPs: the recorded status and objective in {k} of {n} "
              f"(branch_and_bound), {via_dispatch[q]} more through the dispatcher (solve_p3: the recovery search)")
    if json_path:
        with open(json_path, "w", encoding="utf-8") as fh:
            json.dump(rows, fh, indent=1)
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default=",".join(GROUPS), help="comma-separated group names")
    ap.add_argument("--json", default=None, help="also write the per-instance rows here")
    ap.add_argument("--instances", default=str(STORED), help="the stored set (default: %(default)s)")
    ap.add_argument("--write", default=None, help="draw the set afresh and write it here, then stop")
    ap.add_argument("--budgets", type=int, nargs="*", default=[],
                    help="also solve under these QP budgets and print each one's optimal share and regret")
    ap.add_argument("--recorded", default=None, metavar="DIR",
                    help="replay the companions' recorded solves (record_p3: every p3_agent*.jsonl under DIR)")
    ap.add_argument("--exact-time", type=float, default=3.0,
                    help="--recorded: the time limit (s) of each instance's exact reference solve")
    args = ap.parse_args(argv)
    if args.recorded:
        return run_recorded(Path(args.recorded), args.budgets, args.exact_time, args.json)
    names = [g for g in args.only.split(",") if g]
    bad = [g for g in names if g not in GROUPS]
    if bad:
        raise SystemExit(f"unknown group {bad[0]!r}; choose from {sorted(GROUPS)}")
    if args.write:
        with open(args.write, "w", encoding="utf-8") as fh:
            json.dump({g: [problem_to_instance(p) for p in group_instances(g)] for g in names}, fh, separators=(",", ":"))
        return 0
    with open(args.instances, encoding="utf-8") as fh:
        stored = json.load(fh)
    rows = []
    print(f"{'group':>10} {'n':>3} {'optimal':>8} {'nodes med':>9} {'nodes':>7} {'QPs':>8} {'t med s':>8} {'t sum s':>8} "
          f"{f'opt@{QP_BUDGET}QP':>9} {'opt@94ms':>8}")
    for g in names:
        got = []
        for i, p in enumerate(problem_from_json(raw) for raw in stored[g]):
            dq = p.disjunctive_form()
            t0 = time.perf_counter()
            r = branch_and_bound(dq, time_limit=GROUPS[g][6])
            dt = time.perf_counter() - t0
            budget = branch_and_bound(dq, qp_limit=QP_BUDGET)
            slot = branch_and_bound(dq, time_limit=SLOT_S)
            row = dict(group=g, i=i, status=r.status, nodes=r.nodes, qps=r.qps, t=dt, objective=r.objective,
                       bound=r.bound, budget=budget.status, slot=slot.status)
            for q in args.budgets:
                t1 = time.perf_counter()
                b = branch_and_bound(dq, qp_limit=q)
                row[f"at{q}qp"] = dict(status=b.status, objective=b.objective, t=time.perf_counter() - t1, qps=b.qps)
            got.append(row)
        rows += got
        print(f"{g:>10} {len(got):>3} {sum(x['status'] == 'optimal' for x in got):>8} "
              f"{np.median([x['nodes'] for x in got]):>9.0f} {sum(x['nodes'] for x in got):>7} "
              f"{sum(x['qps'] for x in got):>8} {np.median([x['t'] for x in got]):>8.3f} {sum(x['t'] for x in got):>8.2f} "
              f"{sum(x['budget'] == 'optimal' for x in got):>9} {sum(x['slot'] == 'optimal' for x in got):>8}")
        for q in args.budgets:
            print(_budget_line(q, got))
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(rows, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
