"""SCIP backend (open source, exact MIQP by spatial branch-and-bound): the named cross-check of `bnb`.

SCIP takes only linear objectives, so ½xᵀPx enters through epigraph variables: with a diagonal P (P3's
terminal cost on p_T and the tie-break ε‖U‖², P1's and P2's terms) one t_i ≥ ½P_ii x_i² per variable, else
one t ≥ ½xᵀPx. The separable form is what lets SCIP close its gap with the tie-break on: six T = 3 P3
instances (tests/unit/test_p3_ties.py) are proved in 0.05–0.1 s each, against 4 of 6 still open at a 20 s
limit with one epigraph of the sum. The returned objective is recomputed from x, not read from t, so its
accuracy does not depend on the epigraphs' tolerance.
"""
from __future__ import annotations

import time

import numpy as np
import pyscipopt as scip

from companion.core.planning.miqp import MIQP, SolverOutput


#: one epigraph per variable when P is diagonal (see the module docstring)
SEPARABLE = True
#: SCIP's feasibility tolerance (its default 1e-6 lets each epigraph sit 1e-6 under its square: with many of them
#: the proved bound and the plan drift by the tie-break's own scale)
SCIP_FEASTOL = 1e-9


class ScipBackend:
    name = "scip"
    form = "miqp"

    def solve(self, problem: MIQP, time_limit: float | None = None, mip_gap: float = 1e-9) -> SolverOutput:
        t0 = time.perf_counter()
        m = scip.Model()
        m.hideOutput()
        m.setParam("limits/gap", mip_gap)
        m.setParam("limits/absgap", mip_gap)
        m.setParam("parallel/maxnthreads", 1)
        m.setParam("numerics/feastol", SCIP_FEASTOL)
        if time_limit is not None:
            m.setParam("limits/time", max(float(time_limit), 1e-3))
        x = [
            m.addVar(lb=problem.lb[i], ub=problem.ub[i], vtype="B" if problem.binary[i] else "C")
            for i in range(problem.n)
        ]
        for A, rhs, sense in ((problem.A_ub, problem.b_ub, "le"), (problem.A_eq, problem.b_eq, "eq")):
            for r in range(A.shape[0]):
                lo, hi = A.indptr[r], A.indptr[r + 1]
                expr = scip.quicksum(float(c) * x[j] for j, c in zip(A.indices[lo:hi], A.data[lo:hi]))
                m.addCons(expr <= float(rhs[r]) if sense == "le" else expr == float(rhs[r]))
        obj = scip.quicksum(float(problem.q[i]) * x[i] for i in np.nonzero(problem.q)[0])
        P = problem.P.tocoo()
        if P.nnz and SEPARABLE and np.all(P.row == P.col):
            # a diagonal P (P3's terminal cost on p_T, the tie-break on the controls): one epigraph per variable,
            # each a univariate convex square that SCIP bounds far more tightly than one epigraph of the sum
            for i, v in zip(P.row, P.data):
                t = m.addVar(lb=0.0, ub=None, name=f"epigraph{i}")
                m.addCons(0.5 * float(v) * x[i] * x[i] <= t)
                obj = obj + t
        elif P.nnz:
            t = m.addVar(lb=0.0, ub=None, name="epigraph")
            quad = scip.quicksum(0.5 * float(v) * x[i] * x[j] for i, j, v in zip(P.row, P.col, P.data))
            m.addCons(quad <= t)
            obj = obj + t
        m.setObjective(obj + float(problem.r), "minimize")
        m.optimize()
        status = m.getStatus()
        elapsed = time.perf_counter() - t0
        n_sols = m.getNSols()
        if status == "infeasible":
            return SolverOutput("infeasible", None, None, None, None, elapsed, self.name, "SCIP: infeasible")
        if n_sols == 0:
            mapped = "time_limit" if status in ("timelimit", "userinterrupt") else "error"
            return SolverOutput(mapped, None, None, None, None, elapsed, self.name, f"SCIP status {status}, no incumbent")
        sol = m.getBestSol()
        xv = np.array([m.getSolVal(sol, v) for v in x])
        # Round binaries: SCIP's integrality tolerance leaves 1e-9 dust.
        xv[problem.binary] = np.round(xv[problem.binary])
        objective = problem.objective(xv)
        bound = float(m.getDualbound())
        gap = max(0.0, (objective - bound) / max(1.0, abs(objective)))
        # "gaplimit": optimal within the requested mip_gap (what Gurobi reports as OPTIMAL under MIPGap)
        mapped = "optimal" if status in ("optimal", "gaplimit") else "time_limit" if status == "timelimit" else "error"
        return SolverOutput(mapped, xv, objective, bound, gap, elapsed, self.name, f"SCIP status {status}")
