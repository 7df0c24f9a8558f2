"""Table 1 of the paper: centralized (P2) vs distributed (P3) solve time, 3/5/7 agents × T = 3/5.

As in Sec. Computational Complexity: obstacle-free, agents and target placed uniformly
at random in the 300 × 300 × 100 m area, 20 trials per (agents, T). Each trial builds
one planning step the way the closed loop does: the target's predicted trajectory is
P1 toward a random goal ≥ 100 m away, the agents' terminal goal is the predicted
target position at t+T (the shipped `agent_goal`), peers' predicted plans are their
current (resting) positions. "Distributed" is the time of one agent's P3 solve
(every agent of the instance solved in sequence, each with the earlier agents'
fresh plans); "centralized" one P2 solve for the whole team.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import dataclass
from typing import Any

import numpy as np

from companion.core.models import PointMassModel
from companion.core.planning.backends import BackendUnavailable, get_backend
from companion.core.planning.p1 import P1Problem, solve_p1
from companion.core.planning.p3 import P3Problem, Weights, solve_p3
from companion.core.estimation.prediction import predict_trajectory

log = logging.getLogger(__name__)

#: the paper's Table 1 (mean seconds over 20 trials; Matlab + Gurobi on a 2 GHz dual core)
PAPER_TABLE1 = {
    (3, 3): (0.0540, 0.0382), (5, 3): (0.0989, 0.0419), (7, 3): (1.2092, 0.0471),
    (3, 5): (0.0869, 0.0710), (5, 5): (1.8932, 0.0752), (7, 5): (8.3932, 0.0792),
}
AREA = np.array([300.0, 300.0, 100.0])
MODEL = PointMassModel(1.0, 0.2, 3.25)


@dataclass(frozen=True)
class Instance:
    agents: np.ndarray  # (N, 6)
    target_prediction: np.ndarray  # (T, 3)
    horizon: int


def make_instance(n_agents: int, horizon: int, seed: int, trial: int) -> Instance:
    rng = np.random.default_rng(np.random.SeedSequence([seed, n_agents, horizon, trial]))
    start = rng.uniform([0, 0, 0], AREA)
    while True:
        goal = rng.uniform([0, 0, 0], AREA)
        if np.linalg.norm(goal - start) >= 100.0:
            break
    x0 = np.concatenate([start, rng.uniform(-3, 3, 3)])
    p1 = solve_p1(P1Problem(MODEL, horizon, 15.0, 10.0, 0.01, x0, goal))
    controls = p1.controls if p1.usable and p1.controls is not None else np.zeros((horizon, 3))
    means, _ = predict_trajectory(MODEL, x0, np.diag([2.0, 2, 2, .8, .8, .8]), controls, np.diag([1.0, 1, 1, .5, .5, .5]))
    agents = np.hstack([rng.uniform([0, 0, 0], AREA, (n_agents, 3)), np.zeros((n_agents, 3))])
    return Instance(agents, means[:, 0:3], horizon)


def solve_distributed(inst: Instance, backend: str, time_limit: float, mip_gap: float = 1e-4) -> list[float]:
    """Sequential P3 over the team; returns each agent's solve time (s)."""
    T = inst.horizon
    plans: dict[int, np.ndarray] = {}
    times = []
    for j in range(inst.agents.shape[0]):
        peers = {i + 1: (plans[i] if i in plans else np.repeat(inst.agents[i, None, 0:3], T, axis=0))
                 for i in range(inst.agents.shape[0]) if i != j}
        prob = P3Problem(MODEL, T, 20.0, 25.0, 20.0, Weights(1.0, 1.0, 1.0), inst.agents[j],
                         inst.target_prediction[-1], inst.target_prediction, peers)
        res = solve_p3(prob, backend=backend, time_limit=time_limit, mip_gap=mip_gap)
        if not res.usable:
            log.warning("P3 agent %d: %s %s", j + 1, res.status, res.message)
        else:
            plans[j] = np.asarray(res.positions)
        times.append(res.solve_time_s)
    return times


def solve_centralized(inst: Instance, backend: str, time_limit: float, mip_gap: float = 1e-4) -> float | None:
    """One centralized P2 solve (companion.core.planning.p2) of the same instance, every agent's G_o the predicted
    target position at t+T as in the distributed runs."""
    from companion.core.planning import p2

    prob = p2.P2Problem(
        model=MODEL, horizon=inst.horizon, v_max=20.0, u_max=25.0, radius=20.0, weights=Weights(1.0, 1.0, 1.0),
        agent_states=inst.agents, goal=np.asarray(inst.target_prediction[-1], float),
        target_prediction=inst.target_prediction,
    )
    res = p2.solve_p2(prob, backend=backend, time_limit=time_limit, mip_gap=mip_gap)
    return float(res.solve_time_s)


def _stats(v: list[float]) -> dict[str, float | None]:
    a = np.asarray([x for x in v if x is not None], dtype=float)
    if a.size == 0:
        return {"mean": None, "median": None, "p95": None}
    return {"mean": float(a.mean()), "median": float(np.median(a)), "p95": float(np.percentile(a, 95))}


def run_table1(args: argparse.Namespace) -> int:
    backends = [args.backend]
    if args.baseline != "none":
        try:
            get_backend(args.baseline)
            backends.append(args.baseline)
        except BackendUnavailable as exc:
            log.info("baseline %s not installed: %s", args.baseline, exc)
    rows: list[dict[str, Any]] = []
    for T in (3, 5):
        for n in (3, 5, 7):
            insts = [make_instance(n, T, args.seed, k) for k in range(args.trials)]
            for be in backends:
                dist: list[float] = []
                cent: list[float] = []
                for inst in insts:
                    dist += solve_distributed(inst, be, args.time_limit, args.mip_gap)
                    if not args.no_p2:
                        c = solve_centralized(inst, be, args.time_limit, args.mip_gap)
                        if c is not None:
                            cent.append(c)
                paper_c, paper_d = PAPER_TABLE1[(n, T)]
                rows.append({"agents": n, "horizon": T, "backend": be, "trials": args.trials,
                             "distributed_s": _stats(dist), "centralized_s": _stats(cent),
                             "paper_distributed_s": paper_d, "paper_centralized_s": paper_c})
                sys.stderr.write(f"\rtable1: agents={n} T={T} {be} done")
    sys.stderr.write("\n")
    _print_table(rows, not args.no_p2)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump({"rows": rows}, fh, indent=1)
    return 0


def _fmt(x: float | None) -> str:
    return "   n/a" if x is None else f"{x:6.3f}"


def _print_table(rows: list[dict[str, Any]], with_p2: bool) -> None:
    out = sys.stdout
    out.write("Table 1: solve time per planning step (s): centralized P2 (whole team) vs distributed P3 (one agent)\n")
    if not with_p2:
        out.write("  --no-p2: centralized columns are n/a\n")
    out.write(f"{'agents':>6} {'T':>2} {'backend':>8} | {'P2 mean':>7} {'median':>7} {'p95':>7} | "
              f"{'P3 mean':>7} {'median':>7} {'p95':>7} | {'paper P2':>8} {'paper P3':>8}\n")
    for r in rows:
        c, d = r["centralized_s"], r["distributed_s"]
        out.write(f"{r['agents']:>6} {r['horizon']:>2} {r['backend']:>8} | {_fmt(c['mean'])}  {_fmt(c['median'])}  "
                  f"{_fmt(c['p95'])} | {_fmt(d['mean'])}  {_fmt(d['median'])}  {_fmt(d['p95'])} | "
                  f"{r['paper_centralized_s']:8.4f} {r['paper_distributed_s']:8.4f}\n")
