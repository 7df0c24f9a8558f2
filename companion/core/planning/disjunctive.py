"""The disjunctive QP: a convex QP in the controls plus a few "one option of each" choices.

    min ½ Uᵀ H U + fᵀ U + r + Σ_d cost(chosen option of d)
    s.t. u_lb ≤ U ≤ u_ub,  lo0 ≤ A0 U ≤ hi0,  and for every disjunction d one option o with A_o U ≤ b_o

P1, P2 and P3 all have this form once the dynamics are condensed on the controls
(`condensed`): the polytope conditions of the paper (detection, eqs. P3_2–P3_3;
interference, eqs. P3_4–P3_5; obstacles, eqs. P1_2–P1_3, P3_6–P3_7) are choices
among faces. It is the form the structured branch-and-bound (`backends.bnb`)
takes; the big-M MIQP (`miqp`) is the other generic form, for SCIP and Gurobi.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


class ClaimKey(NamedTuple):
    """What a cost-carrying choice is about: `kind` at step τ (`step`), with `peer` (an agent id) or None."""

    kind: str
    step: int
    peer: int | None = None


@dataclass(frozen=True)
class Option:
    cost: float
    A: Array  # (m, n) rows A U ≤ b; m = 0: the option has no rows
    b: Array  # (m,)


@dataclass(frozen=True)
class Disjunction:
    """One choice: `kind` in "detection" | "interference" | "obstacle" | "separation" | "segment";
    `step` τ is the step whose position the rows constrain (a segment's later end)."""

    kind: str
    step: int
    label: str
    options: tuple[Option, ...]
    peer: int | None = None

    @property
    def key(self) -> ClaimKey:
        return ClaimKey(self.kind, self.step, self.peer)

    @property
    def cheapest(self) -> float:
        return min((o.cost for o in self.options), default=np.inf)


@dataclass(frozen=True)
class DisjunctiveQP:
    """See the module docstring; `A0` rows with no lower (upper) bound carry −inf (+inf) in `lo0` (`hi0`)."""

    H: Array
    f: Array
    r: float
    u_lb: Array
    u_ub: Array
    A0: Array
    lo0: Array
    hi0: Array
    disjunctions: tuple[Disjunction, ...]

    @property
    def n(self) -> int:
        return int(self.f.size)


@dataclass(frozen=True)
class DisjunctiveOutput:
    """What a disjunctive backend returns: never a bare array. U is None when there is no incumbent;
    `choices` maps each disjunction's index to its option that holds at U (−1: none)."""

    status: str  # "optimal" | "time_limit" | "infeasible" | "error"
    U: Array | None
    objective: float | None
    bound: float | None
    solve_time_s: float
    backend: str
    message: str = ""
    choices: dict[int, int] | None = None
    nodes: int = 0
    qps: int = 0

    @property
    def gap(self) -> float | None:
        if self.objective is None or self.bound is None:
            return None
        return max(0.0, self.objective - self.bound) / max(1.0, abs(self.objective))


def chosen_costs(dq: DisjunctiveQP, choices: dict[int, int]) -> dict[ClaimKey, float]:
    """Cost of the chosen option of every cost-carrying disjunction, by what it is about."""
    out: dict[ClaimKey, float] = {}
    for i, d in enumerate(dq.disjunctions):
        if any(o.cost != 0.0 for o in d.options):
            k = choices.get(i, -1)
            out[d.key] = d.options[k].cost if k >= 0 else float("nan")
    return out


RECOVERY_REGULARISATION = 1e-8  # ½δ‖U‖² in the recovery form: a strictly convex QP, ≤ 1e-4 m of slack at T = 10


def slack_form(dq: DisjunctiveQP, relaxable_rows: int, slack_max: float = 1e3) -> DisjunctiveQP:
    """The recovery problem of `dq`: min s + ½δ‖U‖² over [U; s], with every hard constraint loosened by
    s ≥ 0 (the last `relaxable_rows` rows of A0, and every option of the disjunctions whose options all
    cost 0), speed and input bounds kept, cost-carrying disjunctions dropped. Its optimum s* is the
    smallest violation (in metres, for unit-normal rows) that any plan must accept: minimising it
    maximises the worst separation or clearance."""
    n = dq.n
    m0 = dq.A0.shape[0] - relaxable_rows
    keep = dq.A0[:m0]
    rel = dq.A0[m0:]
    finite_hi, finite_lo = np.isfinite(dq.hi0[m0:]), np.isfinite(dq.lo0[m0:])
    A0 = np.vstack([np.hstack([keep, np.zeros((m0, 1))]),
                    np.hstack([rel[finite_hi], -np.ones((int(finite_hi.sum()), 1))]),
                    np.hstack([-rel[finite_lo], -np.ones((int(finite_lo.sum()), 1))])])
    hi0 = np.concatenate([dq.hi0[:m0], dq.hi0[m0:][finite_hi], -dq.lo0[m0:][finite_lo]])
    lo0 = np.concatenate([dq.lo0[:m0], np.full(int(finite_hi.sum() + finite_lo.sum()), -np.inf)])
    disj = []
    for d in dq.disjunctions:
        if any(o.cost != 0.0 for o in d.options):
            continue
        opts = tuple(Option(0.0, np.hstack([o.A, -np.ones((o.A.shape[0], 1))]), o.b) for o in d.options)
        disj.append(Disjunction(d.kind, d.step, d.label, opts, d.peer))
    H = RECOVERY_REGULARISATION * np.eye(n + 1)
    f = np.zeros(n + 1)
    f[n] = 1.0
    return DisjunctiveQP(H, f, 0.0, np.append(dq.u_lb, 0.0), np.append(dq.u_ub, slack_max), A0, lo0, hi0,
                         tuple(disj))
