"""Optional Gurobi backend (pip gurobipy) for cross-checks and benchmarks; never required.

The pip licence is size-limited (200 variables with a quadratic objective);
a model over the limit comes back as status "error" saying so.
"""
from __future__ import annotations

import time

import numpy as np

import gurobipy as gp
from gurobipy import GRB

from companion.core.planning.miqp import MIQP, SolverOutput


def _without_fixed(m: MIQP) -> tuple[MIQP, np.ndarray, np.ndarray]:
    """The same model with fixed variables (lb = ub, e.g. binaries fixed by reachability) substituted out.

    Mathematically identical; it only keeps more instances under the pip
    licence's variable limit.
    """
    fixed = m.lb >= m.ub
    keep = np.nonzero(~fixed)[0]
    xf = np.where(fixed, m.lb, 0.0)
    P = m.P.tocsr()
    Pk = P[keep][:, keep]
    q = m.q[keep] + (P[keep] @ xf)
    r = float(m.r + m.q @ xf + 0.5 * xf @ (P @ xf))
    A_ub = m.A_ub.tocsc()
    A_eq = m.A_eq.tocsc()
    reduced = MIQP(
        P=Pk.tocsr(), q=np.asarray(q).ravel(), r=r,
        A_ub=A_ub[:, keep].tocsr(), b_ub=m.b_ub - A_ub @ xf, A_eq=A_eq[:, keep].tocsr(), b_eq=m.b_eq - A_eq @ xf,
        lb=m.lb[keep], ub=m.ub[keep], binary=m.binary[keep],
    )
    return reduced, keep, xf


class GurobiBackend:
    name = "gurobi"
    form = "miqp"

    def __init__(self) -> None:
        self._env = gp.Env(empty=True)
        self._env.setParam("OutputFlag", 0)
        self._env.start()

    def solve(self, problem: MIQP, time_limit: float | None = None, mip_gap: float = 1e-9) -> SolverOutput:
        t0 = time.perf_counter()
        full = problem
        problem, keep, x_fixed = _without_fixed(problem)
        try:
            m = gp.Model(env=self._env)
            m.Params.MIPGap = mip_gap
            m.Params.MIPGapAbs = mip_gap
            m.Params.Threads = 1
            if time_limit is not None:
                m.Params.TimeLimit = max(float(time_limit), 1e-3)
            vtype = np.where(problem.binary, GRB.BINARY, GRB.CONTINUOUS)
            x = m.addMVar(problem.n, lb=problem.lb, ub=problem.ub, vtype=vtype)
            if problem.A_ub.shape[0]:
                m.addMConstr(problem.A_ub, x, "<", problem.b_ub)
            if problem.A_eq.shape[0]:
                m.addMConstr(problem.A_eq, x, "=", problem.b_eq)
            m.setMObjective(0.5 * problem.P, problem.q, problem.r, sense=GRB.MINIMIZE)
            m.optimize()
        except gp.GurobiError as exc:
            return SolverOutput("error", None, None, None, None, time.perf_counter() - t0, self.name, f"Gurobi: {exc}")
        elapsed = time.perf_counter() - t0
        if m.Status in (GRB.INFEASIBLE, GRB.INF_OR_UNBD):
            return SolverOutput("infeasible", None, None, None, None, elapsed, self.name, "Gurobi: infeasible")
        if m.SolCount == 0:
            mapped = "time_limit" if m.Status == GRB.TIME_LIMIT else "error"
            return SolverOutput(mapped, None, None, None, None, elapsed, self.name, f"Gurobi status {m.Status}, no incumbent")
        xv = x_fixed.copy()
        xv[keep] = np.array(x.X)
        xv[full.binary] = np.round(xv[full.binary])
        objective = full.objective(xv)
        bound = float(m.ObjBound)
        gap = max(0.0, (objective - bound) / max(1.0, abs(objective)))
        mapped = "optimal" if m.Status == GRB.OPTIMAL else "time_limit" if m.Status == GRB.TIME_LIMIT else "error"
        return SolverOutput(mapped, xv, objective, bound, gap, elapsed, self.name, f"Gurobi status {m.Status}")
