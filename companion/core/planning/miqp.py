"""A solver-neutral mixed-integer QP and a small builder for it.

    min ½ xᵀ P x + qᵀ x + r
    s.t. A_ub x ≤ b_ub,  A_eq x = b_eq,  lb ≤ x ≤ ub,  x_i ∈ {0, 1} for binary i

Formulations (P1, P2, P3) build one of these for the MIQP backends (SCIP, Gurobi); the
structured backend takes the other generic form (`disjunctive`). scipy.sparse is loaded
when a model is built, so a drone that plans with the disjunctive form never loads it.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    import scipy.sparse as sp

Array = NDArray[np.float64]
Index = NDArray[np.intp]


@dataclass(frozen=True)
class MIQP:
    P: sp.csr_matrix  # (n, n), symmetric PSD
    q: Array
    r: float
    A_ub: sp.csr_matrix
    b_ub: Array
    A_eq: sp.csr_matrix
    b_eq: Array
    lb: Array
    ub: Array
    binary: NDArray[np.bool_]
    names: tuple[str, ...] = ()

    @property
    def n(self) -> int:
        return int(self.q.shape[0])

    @property
    def n_binary(self) -> int:
        return int(np.count_nonzero(self.binary & (self.lb < self.ub)))

    def objective(self, x: Array) -> float:
        x = np.asarray(x, float)
        return float(0.5 * x @ (self.P @ x) + self.q @ x + self.r)


@dataclass(frozen=True)
class MIQPLayout:
    """Where a vehicle's plan and the problem's claims sit in x: `states` (T, 6) and `controls` (T, 3)
    indices, and per cost-carrying indicator (by `disjunctive.ClaimKey`) its index and cost per unit."""

    states: Index
    controls: Index
    claims: dict[tuple[str, int, int | None], tuple[int, float]] = field(default_factory=dict)

    def decode(self, x: Array) -> tuple[Array, Array, Array]:
        s = x[self.states]
        return s[:, 0:3], s[:, 3:6], x[self.controls]

    def claimed_costs(self, x: Array) -> dict[tuple[str, int, int | None], float]:
        return {k: c * float(round(x[i])) for k, (i, c) in self.claims.items()}


@dataclass(frozen=True)
class SolverOutput:
    """What a backend returns: never a bare array. x is None when there is no incumbent."""

    status: str  # "optimal" | "time_limit" | "infeasible" | "error"
    x: Array | None
    objective: float | None
    bound: float | None
    gap: float | None
    solve_time_s: float
    backend: str
    message: str = ""


@dataclass
class MIQPBuilder:
    """Accumulates variables, rows and the objective; `build()` freezes them."""

    lb: list[float] = field(default_factory=list)
    ub: list[float] = field(default_factory=list)
    binary: list[bool] = field(default_factory=list)
    names: list[str] = field(default_factory=list)
    _ub_rows: list[tuple[Index, Array, float]] = field(default_factory=list)
    _eq_rows: list[tuple[Index, Array, float]] = field(default_factory=list)
    _quad: list[tuple[int, int, float]] = field(default_factory=list)
    _lin: dict[int, float] = field(default_factory=dict)
    r: float = 0.0

    @property
    def n(self) -> int:
        return len(self.lb)

    def add_vars(self, name: str, n: int, lb: Array | float, ub: Array | float, binary: bool = False) -> Index:
        lo = np.broadcast_to(np.asarray(lb, float), (n,))
        hi = np.broadcast_to(np.asarray(ub, float), (n,))
        start = self.n
        for k in range(n):
            self.lb.append(float(lo[k]))
            self.ub.append(float(hi[k]))
            self.binary.append(binary)
            self.names.append(f"{name}[{k}]")
        return np.arange(start, start + n, dtype=np.intp)

    def add_binary(self, name: str, fixed: int | None = None) -> int:
        lo, hi = (0.0, 1.0) if fixed is None else (float(fixed), float(fixed))
        return int(self.add_vars(name, 1, lo, hi, binary=True)[0])

    def add_le(self, idx: Index, coef: Array, rhs: float) -> None:
        self._ub_rows.append((np.asarray(idx, np.intp), np.asarray(coef, float), float(rhs)))

    def add_eq(self, idx: Index, coef: Array, rhs: float) -> None:
        self._eq_rows.append((np.asarray(idx, np.intp), np.asarray(coef, float), float(rhs)))

    def add_linear_cost(self, i: int, c: float) -> None:
        self._lin[i] = self._lin.get(i, 0.0) + float(c)

    def add_squared_distance_cost(self, idx: Index, target: Array, weight: float) -> None:
        """weight · ‖x[idx] − target‖² added to the objective."""
        target = np.asarray(target, float)
        for i, g in zip(idx, target):
            self._quad.append((int(i), int(i), 2.0 * weight))
            self.add_linear_cost(int(i), -2.0 * weight * g)
        self.r += weight * float(target @ target)

    def add_squared_difference_cost(self, a: Index, b: Index, weight: float) -> None:
        """weight · ‖x[a] − x[b]‖² added to the objective."""
        for i, j in zip(a, b):
            i, j = int(i), int(j)
            self._quad += [(i, i, 2.0 * weight), (j, j, 2.0 * weight), (i, j, -2.0 * weight), (j, i, -2.0 * weight)]

    @staticmethod
    def _matrix(rows: list[tuple[Index, Array, float]], n: int) -> tuple[sp.csr_matrix, Array]:
        import scipy.sparse as sp

        if not rows:
            return sp.csr_matrix((0, n)), np.zeros(0)
        indptr = np.cumsum([0] + [len(r[0]) for r in rows])
        indices = np.concatenate([r[0] for r in rows])
        data = np.concatenate([r[1] for r in rows])
        A = sp.csr_matrix((data, indices, indptr), shape=(len(rows), n))
        A.sum_duplicates()
        return A, np.array([r[2] for r in rows])

    def build(self) -> MIQP:
        import scipy.sparse as sp

        n = self.n
        A_ub, b_ub = self._matrix(self._ub_rows, n)
        A_eq, b_eq = self._matrix(self._eq_rows, n)
        if self._quad:
            i, j, v = zip(*self._quad)
            P = sp.csr_matrix((v, (i, j)), shape=(n, n))
        else:
            P = sp.csr_matrix((n, n))
        q = np.zeros(n)
        for i, c in self._lin.items():
            q[i] += c
        return MIQP(
            P=P, q=q, r=self.r, A_ub=A_ub, b_ub=b_ub, A_eq=A_eq, b_eq=b_eq,
            lb=np.array(self.lb), ub=np.array(self.ub), binary=np.array(self.binary, dtype=bool),
            names=tuple(self.names),
        )
