"""`trackjam bench companion`: step latency per agent and setpoint-stream gaps from real lock-step SITL runs.

For N agents placed around the target (within 30 m, as the paper's Fig. 8),
fly a short lock-step mission and read every companion's per-step timing log.
The sequential round of a step runs from the first agent's step start to the
last agent's step end (the last in the order finishes last). Setpoint gaps are wall time between
consecutive setpoints. With the substep exchange (the default) the substeps are the stream and nothing is sent
while simulated time stands, so the gaps include the team's planning; with `--no-exchange` they are the wall-time
stream's while the solver works in its worker process.
"""
from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from sim_bridge.sitl.harness import run_sitl
from sim_bridge.sitl.plan import dump_toml


def add_bench_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--agents", type=int, nargs="+", default=[3, 5, 9])
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--horizon", type=int, default=5)
    p.add_argument("--seed", type=int, default=11)
    p.add_argument("--backend", default="bnb")
    p.add_argument("--qp-limit", type=int, default=None,
                   help="planner.qp_limit: the per-solve budget in node QPs (default: the mission's; 0 = exact)")
    p.add_argument("--no-exchange", action="store_true",
                   help="bridge.lockstep.exchange_setpoints = false: fly each step on one setpoint (no substeps)")
    p.add_argument("--record-p3", action="store_true",
                   help="sitl.record_p3: every P3 solve to logs/p3_agent<id>.jsonl (replay: planner_search --recorded)")
    p.add_argument("--out", default=None, help="keep the runs here (default: a temporary directory)")
    p.add_argument("--zenoh-port-base", type=int, default=21000, help="run k uses base + 300 k")
    p.add_argument("--mavlink-port-base", type=int, default=31000, help="run k uses base + 300 k")


def _scenario(n: int, steps: int, horizon: int, seed: int, backend: str, port_shift: int,
              zenoh_base: int = 21000, mavlink_base: int = 31000, qp_limit: int | None = None,
              exchange: bool = True, record_p3: bool = False) -> dict:
    rng = np.random.default_rng(seed + n)
    target = np.array([100.0, 100.0, 30.0])
    agents = []
    for i in range(n):
        ang = 2 * np.pi * i / n + rng.uniform(-0.2, 0.2)
        r = rng.uniform(22.0, 30.0)
        agents.append({"id": i + 1, "position_m": [float(target[0] + r * np.cos(ang)), float(target[1] + r * np.sin(ang)), 30.0]})
    return {
        "schema_version": 1, "mission": f"bench{n}", "seed": seed, "duration_steps": steps, "dt_s": 1.0,
        "agents": agents,
        "target": {"mu0": [100.0, 100.0, 30.0, 3.0, 3.0, 0.0], "goal_m": [260.0, 260.0, 30.0]},
        "planner": {"horizon": horizon, "backend": backend, "weights": {"w1": 10.0, "w2": 7.0, "w3": 1.0},
                    **({} if qp_limit is None else {"qp_limit": qp_limit})},
        **({} if exchange else {"bridge": {"lockstep": {"exchange_setpoints": False}}}),
        "sitl": {"warmup_s": 6.0, "zenoh_port_base": zenoh_base + port_shift, "mavlink_port_base": mavlink_base + port_shift,
                 "gcs_port": 0, **({"record_p3": True} if record_p3 else {})},
    }


def _round_s(recs: list[dict]) -> float:
    """One step's sequential round: from the first agent's step start to the last agent's step end (all
    companions run on this machine, so their Unix clocks agree); the clock's arrival skew counts too."""
    return max(r["wall_start"] + r["duration_s"] for r in recs) - min(r["wall_start"] for r in recs)


def run_companion_bench(args: argparse.Namespace) -> int:
    base = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="trackjam-bench-"))
    rows = []
    for k, n in enumerate(args.agents):
        run = base / f"agents{n}"
        run.mkdir(parents=True, exist_ok=True)
        sc = run / "bench.toml"
        sc.write_text(dump_toml(_scenario(n, args.steps, args.horizon, args.seed, args.backend, 300 * k,
                                          args.zenoh_port_base, args.mavlink_port_base, args.qp_limit,
                                          not args.no_exchange, args.record_p3)))
        run_sitl(sc, run, progress_stream=None, timeout_s=900)
        per_step: dict[int, list[dict]] = {}
        gaps_max, gaps_all = [], []
        statuses: list[str] = []
        cpu: list[float] = []
        for i in range(1, n + 1):
            for line in (run / "logs" / f"agent{i}.jsonl").read_text().splitlines():
                rec = json.loads(line)
                if "solve_s" not in rec:
                    continue  # warm-up steps
                per_step.setdefault(rec["step"], []).append(rec)
                statuses.append(str(rec.get("status", "")))
                if "process_cpu_s" in rec:
                    cpu.append(float(rec["process_cpu_s"]))
                if "setpoint_gap_p50_s" in rec:
                    gaps_max.append(rec["setpoint_gap_max_s"])
                    gaps_all.extend(1e-3 * np.asarray(rec.get("setpoint_gaps_ms", []), float))
        rounds = np.array([_round_s(recs) for recs in per_step.values() if len(recs) == n])
        parts = {key: np.array([r[key] for recs in per_step.values() for r in recs])
                 for key in ("estimate_s", "fuse_wait_s", "predict_s", "plan_wait_s", "solve_s")}
        rows.append((n, len(rounds), rounds, parts, np.array(gaps_all), np.array(gaps_max), statuses, np.array(cpu)))
    qp = "mission default" if args.qp_limit is None else args.qp_limit
    print(f"companion bench: lock-step SITL, T = {args.horizon}, backend {args.backend}, qp_limit {qp}, "
          f"{args.steps} steps (ms)")
    print(f"{'agents':>6} {'steps':>5} {'round p50':>9} {'round p99':>9} {'solve p50':>9} {'solve p99':>9} "
          f"{'predict p50':>11} {'fuse wait':>9} {'plan wait':>9} {'gap p50':>7} {'gap p99':>7} {'gap max':>7}")
    for n, m, rounds, parts, gall, gmax, statuses, cpu in rows:
        def pc(a: np.ndarray, q: float) -> str:
            return f"{1e3 * np.percentile(a, q):.1f}" if a.size else "-"
        print(f"{n:>6} {m:>5} {pc(rounds, 50):>9} {pc(rounds, 99):>9} {pc(parts['solve_s'], 50):>9} "
              f"{pc(parts['solve_s'], 99):>9} {pc(parts['predict_s'], 50):>11} {pc(parts['fuse_wait_s'], 50):>9} "
              f"{pc(parts['plan_wait_s'], 50):>9} {pc(gall, 50):>7} {pc(gall, 99):>7} "
              f"{(f'{1e3 * gmax.max():.1f}' if gmax.size else '-'):>7}")
        counts = {k: statuses.count(k) for k in sorted(set(statuses))}
        share = 100.0 * counts.get("optimal", 0) / max(len(statuses), 1)
        print(f"{'':>6} solves {len(statuses)}: optimal {share:.1f} % {counts}; service CPU per step p50 "
              f"{pc(cpu, 50)} ms, p99 {pc(cpu, 99)} ms")
    print(f"runs kept in {base}")
    return 0
