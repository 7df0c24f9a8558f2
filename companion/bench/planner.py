"""`trackjam bench planner`: P3 (sequential round) and P2 solve times on seeded instances.

Configurations follow Table 1 (3/5/7 agents × T = 3/5, random placement, no
obstacles, 20 trials) plus T = 10, the clustered family (agents near the
target), an obstacle variant and w3 = 0.001. Every P3 instance of the round
is built with the primary backend's plans; the baseline (Gurobi when
installed) solves the very same instances in the same run, so times and
objectives compare like for like. Figures are printed, never asserted.
"""
from __future__ import annotations

import argparse
import json
import logging
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from companion.bench.instances import Scenario, make_scenario, sequential_round
from companion.core.planning.backends import BackendUnavailable, backend_form, get_backend
from companion.core.planning.p2 import P2_BACKEND, solve_p2
from companion.core.planning.p3 import Weights, solve_p3

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Config:
    family: str
    n_agents: int
    horizon: int
    n_obstacles: int = 0
    w3: float = 1.0

    @property
    def name(self) -> str:
        obs = f"+{self.n_obstacles}obs" if self.n_obstacles else ""
        w3 = "" if self.w3 == 1.0 else f" w3={self.w3:g}"
        return f"{self.family}{obs} N={self.n_agents} T={self.horizon}{w3}"


def configurations(quick: bool) -> list[Config]:
    if quick:
        return [Config("random", 3, 3), Config("clustered", 3, 3, 1, 0.001)]
    table1 = [Config("random", n, T) for T in (3, 5) for n in (3, 5, 7)]
    extra = [Config("random", n, 10) for n in (3, 5, 7)]
    extra += [Config("clustered", n, T) for T in (5, 10) for n in (3, 5, 7)]
    extra += [Config("clustered", n, 5, 3) for n in (3, 5, 7)]
    extra += [Config("clustered", n, 5, 0, 0.001) for n in (3, 5, 7)]
    extra += [Config("clustered", 7, 5, 3, 0.001), Config("random", 7, 5, 3)]
    return table1 + extra


def _stats_ms(times_s: list[float]) -> dict[str, float]:
    if not times_s:
        return {}
    a = 1e3 * np.asarray(times_s)
    return {"n": int(a.size), "mean": float(a.mean()), "median": float(np.median(a)),
            "p95": float(np.percentile(a, 95)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def _over_licence(message: str) -> bool:
    return "size-limited" in message or "too large" in message.lower()


def _rel_diff(a: float | None, b: float | None) -> float | None:
    if a is None or b is None:
        return None
    return abs(a - b) / max(1.0, abs(b))


class _Side:
    """Times, statuses and objectives of one backend on one kind of problem."""

    def __init__(self) -> None:
        self.times: list[float] = []
        self.objectives: list[float | None] = []
        self.nodes: list[int] = []
        self.not_optimal = 0
        self.over_licence = 0

    def add(self, status: str, objective: float | None, time_s: float, message: str, nodes: int | None = None) -> None:
        if status == "error" and _over_licence(message):
            self.over_licence += 1
            self.objectives.append(None)
            return
        self.times.append(time_s)
        if nodes is not None:
            self.nodes.append(int(nodes))
        self.objectives.append(objective if status == "optimal" else None)
        if status != "optimal":
            self.not_optimal += 1
            log.warning("solve status %s: %s", status, message)

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {"ms": _stats_ms(self.times), "not_optimal": self.not_optimal,
                               "over_licence": self.over_licence}
        if self.nodes:
            a = np.asarray(self.nodes)
            out["nodes"] = {"median": float(np.median(a)), "mean": float(a.mean()), "max": int(a.max()),
                            "total": int(a.sum()), "per_instance": self.nodes}
        return out


def _compare(primary: _Side, baseline: _Side) -> dict[str, Any]:
    diffs = [d for d in (_rel_diff(a, b) for a, b in zip(primary.objectives, baseline.objectives)) if d is not None]
    # Median ratio over the instances both solved to optimality.
    pairs = [(a, b) for a, b, oa, ob in zip(primary.times, baseline.times, primary.objectives, baseline.objectives)
             if oa is not None and ob is not None] if len(primary.times) == len(baseline.times) else []
    pm, bm = primary.summary()["ms"], baseline.summary()["ms"]
    ratios = [a / b for a, b in pairs if b > 0]
    return {
        "compared": len(diffs),
        "max_rel_objective_diff": max(diffs) if diffs else None,
        "median_ratio": (pm["median"] / bm["median"]) if pm and bm and bm["median"] > 0 else None,
        # the figure: median over instances of (backend time / baseline time) on the same instance
        "paired_median_ratio": float(np.median(ratios)) if ratios else None,
        "p99_ratio": (pm["p99"] / bm["p99"]) if pm and bm and bm["p99"] > 0 else None,
        "paired_instances": len(pairs),
    }


def run_config(cfg: Config, trials: int, rng: np.random.Generator, backend: str, baseline: str | None,
               time_limit: float, with_p2: bool) -> dict[str, Any]:
    sides = {k: _Side() for k in ("p3", "p3_base", "p2", "p2_base")}
    # P2 has an MIQP form only: a disjunctive backend (bnb) hands it to SCIP.
    p2_backend = backend if backend_form(backend) == "miqp" else P2_BACKEND
    weights = Weights(w3=cfg.w3)
    for _ in range(trials):
        scenario: Scenario = make_scenario(rng, cfg.n_agents, cfg.horizon, cfg.family, cfg.n_obstacles, weights)
        round_ = sequential_round(scenario, lambda p: solve_p3(p, backend=backend, time_limit=time_limit))
        for problem, result in round_:
            sides["p3"].add(result.status, result.objective, result.solve_time_s, result.message,
                            result.extra.get("nodes"))
            if baseline:
                r = solve_p3(problem, backend=baseline, time_limit=time_limit)
                sides["p3_base"].add(r.status, r.objective, r.solve_time_s, r.message)
        if with_p2:
            p2 = scenario.p2()
            r2 = solve_p2(p2, backend=p2_backend, time_limit=time_limit)
            sides["p2"].add(r2.status, r2.objective, r2.solve_time_s, r2.message)
            if baseline:
                r2b = solve_p2(p2, backend=baseline, time_limit=time_limit)
                sides["p2_base"].add(r2b.status, r2b.objective, r2b.solve_time_s, r2b.message)
    row: dict[str, Any] = {"config": asdict(cfg), "name": cfg.name, "trials": trials,
                           "p3": sides["p3"].summary()}
    if baseline:
        row["p3_baseline"] = sides["p3_base"].summary()
        row["p3_compare"] = _compare(sides["p3"], sides["p3_base"])
    if with_p2:
        row["p2"] = sides["p2"].summary()
        row["p2_backend"] = p2_backend
        if baseline:
            row["p2_baseline"] = sides["p2_base"].summary()
            row["p2_compare"] = _compare(sides["p2"], sides["p2_base"])
    return row


def _fmt(x: float | None, spec: str = ".1f") -> str:
    return "-" if x is None else format(x, spec)


def format_table(rows: list[dict[str, Any]], backend: str, baseline: str | None) -> str:
    lines = []
    head = f"{'configuration':34s} {'prob':4s} {'backend':8s} {'n':>4s} {'mean':>8s} {'median':>8s} {'p95':>8s} " \
           f"{'p99':>8s} {'max':>8s} {'nonopt':>6s} {'overlic':>7s} {'ratio':>6s} {'maxrel':>8s}"
    lines.append(head)
    lines.append("-" * len(head))
    for row in rows:
        for prob in ("p3", "p2"):
            if prob not in row:
                continue
            entries = [(row.get(f"{prob}_backend", backend), row[prob], None)]
            if baseline and f"{prob}_baseline" in row:
                entries.append((baseline, row[f"{prob}_baseline"], row[f"{prob}_compare"]))
            for name, side, cmp in entries:
                ms = side["ms"] or {}
                ratio = _fmt(cmp.get("paired_median_ratio"), ".2f") if cmp else ""
                maxrel = _fmt(cmp["max_rel_objective_diff"], ".1e") if cmp else ""
                lines.append(
                    f"{row['name']:34s} {prob:4s} {name:8s} {ms.get('n', 0):4d} {_fmt(ms.get('mean')):>8s} "
                    f"{_fmt(ms.get('median')):>8s} {_fmt(ms.get('p95')):>8s} {_fmt(ms.get('p99')):>8s} "
                    f"{_fmt(ms.get('max')):>8s} {side['not_optimal']:6d} {side['over_licence']:7d} {ratio:>6s} {maxrel:>8s}"
                )
    lines.append("times in ms per solve (build + solve + verify); ratio = median over instances of "
                 "backend time / baseline time (on the baseline row); maxrel = max |Δobjective| / max(1, |baseline objective|) over instances "
                 "both solved to optimality; overlic = baseline refused (licence size limit)")
    return "\n".join(lines)


def run_planner_bench(args: argparse.Namespace) -> int:
    from companion.cli.main import UsageError

    if args.backend is None:
        from companion.core.planning.backends import DEFAULT_BACKEND

        args.backend = DEFAULT_BACKEND
    if args.trials < 1:
        raise UsageError("--trials must be >= 1")
    if not args.time_limit > 0:
        raise UsageError("--time-limit must be positive")
    try:
        get_backend(args.backend)
    except (ValueError, BackendUnavailable) as exc:
        raise UsageError(str(exc)) from exc
    baseline: str | None = None if args.baseline in ("none", "", args.backend) else args.baseline
    if baseline is not None:
        try:
            get_backend(baseline)
        except BackendUnavailable as exc:
            log.warning("baseline skipped: %s", exc)
            print(f"baseline {baseline!r} not installed: skipped")
            baseline = None
        except ValueError as exc:
            raise UsageError(str(exc)) from exc
    configs = list(enumerate(configurations(args.quick)))
    only = getattr(args, "only", None)
    if only:
        wanted = [w.strip() for w in only.split(",") if w.strip()]
        configs = [(i, c) for i, c in configs if any(w in c.name for w in wanted)]
        if not configs:
            raise UsageError(f"no configuration matches --only {only!r}")
    trials = min(args.trials, 2) if args.quick else args.trials
    rows: list[dict[str, Any]] = []
    header = format_table([], args.backend, baseline).splitlines()
    print("\n".join(header[:2]), flush=True)
    for index, cfg in configs:
        # One stream per configuration: a filtered run draws the same instances as the full one.
        rng = np.random.default_rng([args.seed, index])
        rows.append(run_config(cfg, trials, rng, args.backend, baseline, args.time_limit, not args.no_p2))
        # Rows as they finish (a long run shows progress), the legend at the end.
        print("\n".join(format_table(rows[-1:], args.backend, baseline).splitlines()[2:-1]), flush=True)
        if args.json:
            with open(args.json, "w", encoding="utf-8") as f:
                json.dump({"backend": args.backend, "baseline": baseline, "seed": args.seed, "trials": trials,
                           "time_limit_s": args.time_limit, "rows": rows}, f, indent=2)
    print(header[-1])
    return 0
