"""Exact best-first branch-and-bound over a disjunctive QP (`disjunctive.DisjunctiveQP`).

It knows no problem: P1, P2 and P3 reach it as the generic form built by their own modules,
each a convex QP in the controls U plus disjunctions, each a choice among options with a cost
and a set of rows A U ≤ b (in P3: detection "in"/"out", interference "pay"/"outside through
face l", obstacle "outside through face l"). The options are exactly the big-M disjunctions
of the MIQP form (same margins ε), so the optimum is the same.

A node fixes the options of some disjunctions; its relaxation drops the
others and credits each its cheapest option, so node value = QP value +
fixed costs + Σ cheapest costs is a lower bound. At the node's QP solution
every free disjunction is evaluated at its cheapest option that holds there:
if all hold at their cheapest, the node is a feasible leaf whose value is
exact; otherwise the solution still prices a feasible plan (an incumbent)
unless a cost-free disjunction (an obstacle) is violated. Nodes are expanded
best-first, so the first leaf popped is optimal; branching is on the violated
disjunction with the largest cost (cost-free ones first), one child per option.

The children partition the plans instead of overlapping: with the options in (cost, index) order,
child k also requires every earlier one-row option to fail (its row reversed, a half-space), so
"pay" for interference keeps the position inside the peer's polytope (every face reversed) and face
l keeps faces before it failing. A plan lies in the child of its cheapest holding option, whose cost
it scores, so the bound stays valid and no plan is searched twice (the 12 face options of a
polytope overlap widely). A child's QP is solved when the child is made (pruned at once if its
bound reaches the incumbent, priced as an incumbent otherwise) unless the parent's optimum already
keeps the child's rows, which leaves it optimal. Without an incumbent (no usable hint) the search
first dives depth first for one (`DIVE`), each level taking the option the parent's solution
violates least: under a QP budget the drone then always has a plan to fly.

Under a QP budget on the drones' instances the proof is out of reach (gaps of many decisions' worth after
a third of the budget), and what the budget can still buy is a better plan: the search then looks
around its incumbent (`NEIGHBOURHOODS`), one step at a time, every other step's options fixed at the
incumbent's, a small best-first search each, and goes back to the main search with what is left (an
exact search does the same once, after 150 QPs). That changes incumbents only, so the main search's
bound, and a proof, are what they were.

The node QP (n variables, a few dozen rows) is solved by DAQP's dual
active-set method, warm-started from its parent's active set (`dual_start`:
a child's rows extend its parent's); its Hessian may be only PSD (P3 with
tie_break 0: terminal cost, rank 3), which DAQP handles with proximal-point
iterations, converging to the exact QP optimum. Anytime: the best incumbent and the best open bound are kept; on
the time limit, or on a budget of node QPs (`qp_limit`: the same result on any
machine and under any load, which a lock-step simulation needs to replay), the
incumbent is returned with its gap (status "time_limit").
"""
from __future__ import annotations

import heapq
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import daqp
import numpy as np
from numpy.typing import NDArray

from companion.core.planning.disjunctive import Disjunction, DisjunctiveOutput, DisjunctiveQP

Array = NDArray[np.float64]

_INF = 1e30
QP_PRIMAL_TOL = 1e-9
HOLD_TOL = 1e-7  # metres: a row within this of holding at a node solution counts as holding
_OK_FLAGS = (1, 2, 4)
#: children of a disjunction partition its options' regions (each takes "the earlier one-row options fail")
PARTITION = True
#: a child's QP is solved (and its plan priced) when it is created, not when it is popped
EAGER = True
#: the proof's relative gap: optimal when no open node can beat the incumbent by more than this × max(1, |obj|).
#: The node QPs are accurate to ~1e-9 relative, and near-tied plans (the 1 mm margins of the faces) differ by
#: 1e-8..1e-7: a proof at 1e-9 could not end there (c7T10 #2: 3643 nodes at 1e-6, no end in 5 s at 1e-9)
PROOF_GAP = 1e-6
#: without an incumbent, dive depth first for one (at most DIVE_QPS node QPs) before the best-first search
DIVE = True
DIVE_QPS = 40
#: among violated hard disjunctions, branch on the one the node's plan is deepest inside (else the first)
DEEPEST = True
#: after the probe, bound nodes with every option's own QP value too (`_Threshold`)
THRESHOLD = True
#: once the search has spent NEIGHBOURHOOD_AT of its QP budget (NEIGHBOURHOOD_UNBUDGETED_AT QPs without
#: one) without a proof and its gap is above NEIGHBOURHOOD_GAP × the largest option cost (several decisions'
#: worth: the budget will not close it), search the incumbent's neighbourhoods (`_search`'s `improve`): one
#: step's disjunctions free, the others fixed at the incumbent's options, at most NEIGHBOURHOOD_QPS node QPs
#: each, the steps in turn until a round of them improves nothing; then the main search goes on
NEIGHBOURHOODS = True
NEIGHBOURHOOD_AT = 0.3
NEIGHBOURHOOD_UNBUDGETED_AT = 150
NEIGHBOURHOOD_QPS = 20
NEIGHBOURHOOD_GAP = 5.0


@dataclass
class BnbResult:
    status: str  # "optimal" | "time_limit" | "infeasible" | "error"
    U: Array | None
    objective: float | None
    bound: float | None
    nodes: int
    qps: int
    message: str = ""
    choices: dict[int, int] = field(default_factory=dict)

    @property
    def gap(self) -> float | None:
        if self.objective is None or self.bound is None:
            return None
        return max(0.0, self.objective - self.bound) / max(1.0, abs(self.objective))


class _QP:
    """The node QP: base rows plus the rows of the fixed options, named by (disjunction, option) keys.

    Every row is stacked once at set-up; a node's constraint matrix is one gather of
    its row indices (base rows first, then the options in the order they were fixed).
    """

    def __init__(self, dq: DisjunctiveQP) -> None:
        self.dq = dq
        self.n = dq.f.size
        self.calls = 0
        m0 = dq.A0.shape[0]
        blocks, ub, lb = [dq.A0], [dq.hi0], [dq.lo0]
        # (disjunction, option) -> (its own rows' indices, indices of the reversed rows of the one-row options
        # before it in (cost, index) order); the index array a child's QP gathers is made on first use
        self._parts: dict[tuple[int, int], tuple[range, tuple[int, ...]]] = {}
        self._rows: dict[tuple[int, int], Array] = {}
        at = m0
        # (disjunction, option, 0) -> the option's own rows alone (a neighbourhood's fixed options, `_search`)
        self._own: dict[tuple[int, int, int], Array] = {}
        for i, d in enumerate(dq.disjunctions):
            own: dict[int, range] = {}
            for k, o in enumerate(d.options):
                if o.b.size:
                    blocks.append(o.A); ub.append(o.b)
                    own[k] = range(at, at + o.b.size)
                    self._own[(i, k, 0)] = np.arange(at, at + o.b.size, dtype=np.intp)
                    at += o.b.size
            order = sorted(range(len(d.options)), key=lambda j: (d.options[j].cost, j))
            single = [k for k in order if d.options[k].b.size == 1] if PARTITION else []
            failed: dict[int, int] = {}
            for k in single:
                blocks.append(-d.options[k].A); ub.append(-d.options[k].b)
                failed[k] = at
                at += 1
            before: tuple[int, ...] = ()
            for k in order:
                if k in own or before:
                    self._parts[(i, k)] = (own.get(k, range(0)), before)
                if k in failed:
                    before = before + (failed[k],)
        lb.append(np.full(at - m0, -_INF))
        self.R = np.ascontiguousarray(np.vstack(blocks)) if at else np.zeros((0, self.n))
        self.hi = np.minimum(np.concatenate(ub), _INF) if ub else np.zeros(0)
        self.lo = np.maximum(np.concatenate(lb), -_INF) if lb else np.zeros(0)
        self.u_ub, self.u_lb = np.minimum(dq.u_ub, _INF), np.maximum(dq.u_lb, -_INF)
        self.base = np.arange(m0, dtype=np.intp)

    def has_rows(self, key: tuple[int, ...]) -> bool:
        return key in self._parts or key in self._own

    def rows_of(self, key: tuple[int, ...]) -> Array:
        """Row indices of option `key` = (disjunction, option) in its child: its own rows, then the earlier
        one-row options reversed; of `key` = (disjunction, option, 0): its own rows alone."""
        if len(key) == 3:
            return self._own[key]
        idx = self._rows.get(key)
        if idx is None:
            own, before = self._parts[key]
            idx = self._rows[key] = np.array(list(own) + list(before), dtype=np.intp)
        return idx

    def solve(self, keys: tuple[tuple[int, ...], ...], dual: Array | None = None) -> tuple[Array, float, Array] | None:
        """The QP with the rows of the options `keys` added to the base rows: (U, value, multipliers).

        `dual`: the multipliers of a QP whose rows are a prefix of these (the parent node's), a warm
        start: DAQP starts from that active set, and a child adds a row or two to its parent's.
        """
        dq = self.dq
        idx = np.concatenate([self.base] + [self.rows_of(k) for k in keys]) if keys else self.base
        A, hi, lo = self.R[idx], self.hi[idx], self.lo[idx]
        bu = np.concatenate([self.u_ub, hi])
        bl = np.concatenate([self.u_lb, lo])
        self.calls += 1
        kw = {}
        if dual is not None and dual.size <= bu.size:
            kw["dual_start"] = np.concatenate([dual, np.zeros(bu.size - dual.size)])
        U, _, flag, info = daqp.solve(dq.H, dq.f, A, bu, bl, np.zeros(bu.size, dtype=np.int32),
                                      primal_tol=QP_PRIMAL_TOL, iter_limit=100000, **kw)
        if flag not in _OK_FLAGS or U is None:
            return None
        U = np.asarray(U)
        return U, float(0.5 * U @ dq.H @ U + dq.f @ U + dq.r), np.asarray(info["lam"], float)


def _realised(d: Disjunction, U: Array) -> tuple[float, int]:
    """Cheapest cost among the options that hold at U (inf if none) and that option's index."""
    best, arg = np.inf, -1
    for k, o in enumerate(d.options):
        if o.cost < best and (o.b.size == 0 or np.all(o.A @ U <= o.b + HOLD_TOL)):
            best, arg = o.cost, k
    return best, arg


def _rank(d: Disjunction) -> float:
    costs = [o.cost for o in d.options]
    if all(c == 0.0 for c in costs):
        return 0.0
    return 1.0 if min(costs) < 0.0 else 2.0


class _Pricer:
    """All option rows stacked, so pricing every disjunction at a node's U is one product."""

    def __init__(self, D: tuple[Disjunction, ...], n: int) -> None:
        rows, rhs, starts, cost, owner = [], [], [], [], []
        self.D = D
        empty = np.full(len(D), np.inf)
        at = 0
        for i, d in enumerate(D):
            for o in d.options:
                if o.b.size == 0:
                    empty[i] = min(empty[i], o.cost)
                    continue
                rows.append(o.A); rhs.append(o.b); starts.append(at); cost.append(o.cost); owner.append(i)
                at += o.b.size
        self.R = np.vstack(rows) if rows else np.zeros((0, n))
        self.rb = np.concatenate(rhs) if rhs else np.zeros(0)
        # every option, with rows or not: its disjunction, index, cost and row block (−1: none), for `choices`
        opts = [(i, k, o.cost) for i, d in enumerate(D) for k, o in enumerate(d.options)]
        self.opt_owner = np.array([i for i, _, _ in opts], dtype=np.intp)
        self.opt_k = np.array([k for _, k, _ in opts], dtype=np.intp)
        blocks = iter(range(len(starts)))
        self.opt_row = np.array([next(blocks) if D[i].options[k].b.size else -1 for i, k, _ in opts], dtype=np.intp)
        self.opt_order = np.lexsort((self.opt_k, np.array([c for _, _, c in opts]), self.opt_owner))
        self.starts = np.array(starts, dtype=np.intp)
        self.cost = np.array(cost)
        self.owner = np.array(owner, dtype=np.intp)
        self.empty = empty
        self.cheapest = np.array([d.cheapest for d in D])
        self.step = np.array([d.step for d in D], dtype=float)
        # Branching priority among violated disjunctions with equal excess: hard ones (every option
        # costs 0: obstacles), then rewards (P3 detection: both children move the bound, +w1 or
        # the QP with the target in range), then penalties (interference: its 12 face children
        # often leave the bound where it is), earlier steps first.
        self.priority = np.array([_rank(d) * 1e3 + d.step for d in D], dtype=float)

    def choices(self, U: Array) -> Array:
        """Each disjunction's cheapest option that holds at U, its index in `options` (−1: none holds), as
        `_realised` picks it (among equal costs the first)."""
        hold = np.ones(self.opt_row.size, dtype=bool)
        if self.starts.size:
            worst_row = np.maximum.reduceat(self.R @ U - self.rb, self.starts)
            with_rows = self.opt_row >= 0
            hold[with_rows] = worst_row[self.opt_row[with_rows]] <= HOLD_TOL
        at = np.flatnonzero(hold[self.opt_order])  # options in (owner, cost, index) order: the first per owner
        owners = self.opt_owner[self.opt_order[at]]
        out = np.full(len(self.D), -1, dtype=np.intp)
        first = np.unique(owners, return_index=True)
        out[first[0]] = self.opt_k[self.opt_order[at[first[1]]]]
        return out

    def realised(self, U: Array) -> tuple[Array, Array]:
        """(cheapest holding cost of every disjunction, its depth: how far U is from its nearest option, in the
        rows' units — 0 when one holds)."""
        real = self.empty.copy()
        depth = np.where(np.isfinite(self.empty), 0.0, np.inf)
        if self.starts.size:
            worst_row = np.maximum.reduceat(self.R @ U - self.rb, self.starts)
            np.minimum.at(real, self.owner, np.where(worst_row <= HOLD_TOL, self.cost, np.inf))
            np.minimum.at(depth, self.owner, np.maximum(worst_row, 0.0))
        return real, depth


class _Threshold:
    """A node bound from every option's own QP value q_o (from `_probe`: the QP with only o's rows).

    Any plan taking option o has QP value ≥ q_o (its rows include o's) and ≥ the node's QP value. So for
    some θ ≥ both, every free disjunction takes an option with q_o ≤ θ, and the plan scores at least
    fixed costs + min over θ of [θ + Σ_free min{cost_o : q_o ≤ θ}] — a bound that knows a detection
    far from the node's plan costs QP value to claim, that an interference escaped through a face costs
    one too, and that every hard disjunction must be met (θ ≥ its cheapest option's q). With every q_o
    at the root's value it is the plain bound (QP + Σ cheapest).
    """

    def __init__(self, D: tuple[Disjunction, ...], q: list[list[float]]) -> None:
        owner = np.array([i for i, d in enumerate(D) for _ in d.options], dtype=np.intp)
        qv = np.array([v for row in q for v in row], dtype=float)
        cost = np.array([o.cost for d in D for o in d.options], dtype=float)
        order = np.argsort(qv, kind="stable")
        self.q, self.c, self.owner = qv[order], cost[order], owner[order]
        run = np.full(len(D), np.inf)
        delta = np.zeros(order.size)
        for j in range(order.size):  # the drop of its disjunction's cheapest cost when option j becomes available
            d, c = self.owner[j], self.c[j]
            if c < run[d]:
                delta[j] = run[d] - c
                run[d] = c
        self.delta = delta
        self.qmin = np.full(len(D), np.inf)
        np.minimum.at(self.qmin, self.owner, self.q)
        self.cheapest = np.array([d.cheapest for d in D])
        self.n = len(D)

    def extra(self, qp_value: float, free: Array) -> float:
        """How far the bound is above QP + Σ_free cheapest at a node with this QP value and free disjunctions."""
        if not free.any():
            return 0.0
        h = max(qp_value, float(self.qmin[free].max()))
        fo = free[self.owner]
        avail = fo & (self.q <= h)
        cd = np.full(self.n, np.inf)
        np.minimum.at(cd, self.owner[avail], self.c[avail])
        S = float(cd[free].sum())
        best = h + S
        later = fo & (self.q > h) & (self.delta > 0)
        if later.any():
            best = min(best, float(np.min(self.q[later] + S - np.cumsum(self.delta[later]))))
        return max(0.0, best - qp_value - float(self.cheapest[free].sum()))


@dataclass(eq=False, slots=True)
class _Node:
    bound: float
    key: int  # −sequence: among equal bounds the newest first (depth first)
    fixed: dict[int, int]
    rows: tuple[tuple[int, ...], ...]  # (disjunction, option[, 0]) keys of the fixed rows (`_QP.rows_of`)
    base: float  # fixed costs + cheapest costs of the free disjunctions
    U: Array
    qp_value: float
    evaluated: bool
    dual: Array | None = None  # multipliers of the QP that gave U (the parent's until evaluated): a warm start

    def __lt__(self, other: "_Node") -> bool:  # heap order: (bound, key)
        return self.bound < other.bound or (self.bound == other.bound and self.key < other.key)


def _search(
    dq: DisjunctiveQP, time_limit: float | None, clock: Callable[[], float], abs_tol: float,
    node_limit: int | None = None, incumbent: tuple[float, Array] | None = None, qp_limit: int | None = None,
    probe_cost: int | None = None, qvals: list[list[float]] | None = None,
) -> BnbResult:
    """Exact best-first search; `abs_tol` (relative to max(1, |objective|)) is the proof tolerance.

    A child inherits its parent's QP value (a valid lower bound, its rows only shrink the feasible
    set) until its own QP is solved (`EAGER`: when it is made; else when it reaches the top of the queue).
    """
    t0 = clock()
    qp = _QP(dq)
    D = dq.disjunctions
    pricer = _Pricer(D, dq.f.size)
    if not np.all(np.isfinite(pricer.cheapest)):
        bad = D[int(np.argmin(np.isfinite(pricer.cheapest)))]
        return BnbResult("infeasible", None, None, None, 0, 0, f"{bad.label}: no option can hold")
    root = qp.solve(())
    if root is None:
        return BnbResult("infeasible", None, None, None, 1, qp.calls, "root QP infeasible")
    base0 = float(pricer.cheapest.sum())
    cheapest = pricer.cheapest.tolist()
    thr = _Threshold(D, qvals) if qvals is not None and THRESHOLD else None

    def free_of(fixed: dict[int, int]) -> Array:
        free = np.ones(len(D), dtype=bool)
        if fixed:
            free[list(fixed)] = False
        return free

    def extra(qp_value: float, fixed: dict[int, int]) -> float:
        return 0.0 if thr is None else thr.extra(qp_value, free_of(fixed))

    heap: list[_Node] = [_Node(root[1] + base0 + extra(root[1], {}), 0, {}, (), base0, root[0], root[1], True, root[2])]
    seq = 0
    best_val, best_U = (np.inf, None) if incumbent is None else (incumbent[0], incumbent[1])
    nodes = 0

    def cutoff() -> float:
        return best_val - abs_tol * max(1.0, abs(best_val)) if np.isfinite(best_val) else np.inf

    def price(node: _Node) -> tuple[float, int]:
        """The node's plan value (its QP solution, each free disjunction at its cheapest holding option)
        and the disjunction to branch on (−1: every free one holds at its cheapest, a leaf)."""
        real, depth = pricer.realised(node.U)
        free = free_of(node.fixed)
        excess = np.where(free, real - pricer.cheapest, 0.0)
        # every disjunction at its cheapest option that holds at U, fixed ones too: a fixed "pay" whose
        # peer U happens to clear costs nothing, so the value is exactly what the plan scores
        value = node.qp_value + float(real.sum())
        if not np.any(excess > 0):
            return value, -1
        hard = free & np.isinf(real)
        if DEEPEST and np.any(hard):  # a violated hard disjunction: the one U is deepest inside first
            return value, int(np.argmax(np.where(hard, depth, -np.inf)))
        return value, int(np.argmax(np.where(excess > 0, excess - 1e-9 * pricer.priority, -np.inf)))

    def branch(node: _Node, worst: int, cut: float) -> list[_Node]:
        """One child per option of disjunction `worst`, bounded by the parent's QP; those at or above `cut` are dropped."""
        nonlocal seq
        d = D[worst]
        d_cheapest = cheapest[worst]
        children = []
        for k, o in enumerate(d.options):
            base = node.base + o.cost - d_cheapest
            seq += 1
            if node.qp_value + base >= cut:
                continue
            fixed = dict(node.fixed)
            fixed[worst] = k
            bound = node.qp_value + base + extra(node.qp_value, fixed)
            if bound >= cut:
                continue
            if not qp.has_rows((worst, k)):
                children.append(_Node(bound, -seq, fixed, node.rows, base, node.U, node.qp_value, True, node.dual))
            else:
                children.append(_Node(bound, -seq, fixed, node.rows + ((worst, k),), base,
                                      node.U, node.qp_value, False, node.dual))
        return children

    def expand(node: _Node) -> tuple[float, list[_Node]]:
        value, worst = price(node)
        return value, ([] if worst < 0 else branch(node, worst, np.inf))

    def evaluate(node: _Node) -> bool:
        if node.rows:
            new = qp.rows_of(node.rows[-1])
            if np.all(qp.R[new] @ node.U <= qp.hi[new]):  # the parent's optimum keeps the new rows: still optimal
                node.evaluated = True
                if node.dual is not None:
                    node.dual = np.concatenate([node.dual, np.zeros(new.size)])
                return True
        sol = qp.solve(node.rows, node.dual)
        if sol is None:
            return False
        node.U, node.qp_value, node.dual = sol
        node.bound = sol[1] + node.base + extra(sol[1], node.fixed)
        node.evaluated = True
        return True

    def dive(start: _Node, cap: int) -> tuple[float, Array, int] | None:
        """Depth first from `start` to the first feasible plan, each level taking the option its parent's
        solution violates least (backtracking on infeasible QPs), at most `cap` QPs: a first incumbent."""
        used0, seen = qp.calls, 0
        stack = [start]
        while stack and qp.calls - used0 < cap:
            if time_limit is not None and clock() - t0 > time_limit:
                break
            node = stack.pop()
            if not node.evaluated and not evaluate(node):
                continue
            seen += 1
            value, worst = price(node)
            if np.isfinite(value):
                return value, node.U, seen
            if worst < 0:
                continue

            def violation(c: _Node) -> float:
                if c.rows == node.rows:
                    return 0.0
                r = qp.rows_of(c.rows[-1])
                return float(np.max(qp.R[r] @ node.U - qp.hi[r]))

            stack.extend(sorted(branch(node, worst, np.inf), key=violation, reverse=True))
        return None

    def visit(node: _Node) -> int:
        """A node popped: counted, its plan priced and taken as the incumbent if better; the disjunction to branch on."""
        nonlocal best_val, best_U, nodes, cut
        nodes += 1
        value, worst = price(node)
        if value < best_val:
            best_val, best_U = value, node.U
            cut = cutoff()
        return worst

    def admit(child: _Node) -> bool:
        """A child's QP solved when it is made and its plan priced as an incumbent; False: pruned."""
        nonlocal best_val, best_U, cut
        if not evaluate(child) or child.bound >= cut:
            return False
        cval, _ = price(child)
        if cval < best_val:
            best_val, best_U = cval, child.U
            cut = cutoff()
        return child.bound < cut

    def improve() -> None:
        """Large-neighbourhood search around the incumbent: for each step in turn, a best-first search
        over that step's disjunctions alone, every other disjunction fixed at the option the incumbent
        takes (its cheapest holding one, so the incumbent lies in the neighbourhood's root), pruned at the
        incumbent's cutoff, at most NEIGHBOURHOOD_QPS node QPs. A better plan becomes the incumbent (so
        the main search prunes against it too) and the passes go on until a whole round of steps finds none.
        Only incumbents change: the main queue's bounds stay valid, so a proof is still a proof."""
        nonlocal seq
        steps = sorted({d.step for d in D})
        stale, k = 0, 0
        limit = np.inf if qp_limit is None else qp_limit
        while stale < len(steps) and qp.calls < limit:
            if time_limit is not None and clock() - t0 > time_limit:
                return
            tau = steps[k % len(steps)]
            k += 1
            fixed = {i: int(o) for i, o in enumerate(pricer.choices(best_U)) if D[i].step != tau}
            if min(fixed.values(), default=0) < 0:
                return
            rows = tuple((i, o, 0) for i, o in fixed.items() if qp.has_rows((i, o, 0)))
            base = sum(D[i].options[o].cost for i, o in fixed.items()) + \
                sum(cheapest[i] for i in range(len(D)) if i not in fixed)
            cap = min(qp.calls + NEIGHBOURHOOD_QPS, limit)
            before = best_val
            sol = qp.solve(rows)
            sub: list[_Node] = []
            if sol is not None:
                seq += 1
                sub.append(_Node(sol[1] + base + extra(sol[1], fixed), -seq, fixed, rows, base, sol[0], sol[1],
                                 True, sol[2]))
            while sub and qp.calls < cap:
                node = heapq.heappop(sub)  # every node in `sub` is evaluated (`admit`)
                if node.bound >= cut:
                    continue
                worst = visit(node)
                for child in branch(node, worst, cut) if worst >= 0 else ():
                    if child.evaluated or (qp.calls < cap and admit(child)):
                        heapq.heappush(sub, child)
            # a round ends the passes unless it gained more than the proof's gap: a finite number of rounds
            stale = 0 if best_val < before - abs_tol * max(1.0, abs(before)) else stale + 1

    if best_U is None and DIVE:
        cap = DIVE_QPS if qp_limit is None else min(DIVE_QPS, max(qp_limit - qp.calls, 0))
        found = dive(heap[0], cap)
        if found is not None:
            best_val, best_U = found[0], found[1]
            nodes += found[2]
    improve_at = None if not NEIGHBOURHOODS else \
        NEIGHBOURHOOD_UNBUDGETED_AT if qp_limit is None else NEIGHBOURHOOD_AT * qp_limit

    timed_out = False
    why = "time limit"
    cut = cutoff()
    while heap:
        if heap[0].bound >= cut:
            heap.clear()
            break
        if time_limit is not None and clock() - t0 > time_limit:
            timed_out = True
            break
        if qp_limit is not None and qp.calls >= qp_limit:
            timed_out = True
            why = "QP budget"
            break
        if len(heap) > MAX_OPEN_NODES:
            timed_out = True  # memory guard: stop as on a deadline, with the incumbent and its gap
            why = "open-node limit"
            break
        if node_limit is not None and nodes >= node_limit and (
                probe_cost is None or qp_limit is None or PROBE_SHARE * (qp_limit - qp.calls) >= probe_cost):
            return BnbResult("node_limit", best_U, best_val, heap[0].bound, nodes, qp.calls, "node limit")
        if improve_at is not None and qp.calls >= improve_at and best_U is not None:
            improve_at = None
            cost_scale = max([1.0] + [abs(o.cost) for d in D for o in d.options])
            if best_val - heap[0].bound > NEIGHBOURHOOD_GAP * cost_scale:
                improve()
            if heap[0].bound >= cut or (qp_limit is not None and qp.calls >= qp_limit):
                continue
        node = heapq.heappop(heap)
        if not node.evaluated:
            if not evaluate(node) or node.bound >= cut:
                continue
            if heap and node.bound > heap[0].bound:
                heapq.heappush(heap, node)
                continue
        worst = visit(node)
        if worst >= 0:
            for child in branch(node, worst, cut):
                if EAGER and not child.evaluated and (qp_limit is None or qp.calls < qp_limit) and not admit(child):
                    continue
                heapq.heappush(heap, child)
    if timed_out and best_U is None:
        # Anytime without an incumbent (a hard disjunction unresolved): dive greedily from the best open node.
        node = heap[0]
        while True:
            if not node.evaluated and not evaluate(node):
                break
            value, children = expand(node)
            nodes += 1
            if np.isfinite(value):
                best_val, best_U = value, node.U
                break
            live = [c for c in children if c.evaluated or evaluate(c)]
            if not live:
                break
            node = min(live)
    if best_U is None:
        status = "time_limit" if heap else "infeasible"
        return BnbResult(status, None, None, heap[0].bound if heap else None, nodes, qp.calls,
                         "no incumbent" if heap else "every branch infeasible")
    choices = dict(enumerate(pricer.choices(best_U).tolist()))
    if heap:
        return BnbResult("time_limit", best_U, best_val, min(heap[0].bound, best_val), nodes, qp.calls,
                         f"{why} after {nodes} nodes", choices)
    return BnbResult("optimal", best_U, best_val, best_val, nodes, qp.calls, f"{nodes} nodes, {qp.calls} QPs",
                     choices)


PROBE_AFTER_NODES = 30
#: when what is left of a QP budget at the node limit is less than the probe's cost (one QP per option with
#: rows), search on instead of probing: a probe cut short by the budget drops nothing and leaves the restart no QPs
PROBE_FITS = True
#: ... and only when the probe takes at most this share of what is left of the budget: a probe that leaves the
#: restart little search ends on its first incumbent (recorded 9-agent SITL solves at 1000 QPs: regret mean
#: 22.2 with share 1, 10.9 with 0.5; at 3000 QPs the same either way, docs/planner.md)
PROBE_SHARE = 0.5
MAX_OPEN_NODES = 200_000  # a queue this long (~100 MB) ends the search like a deadline


def _probe(dq: DisjunctiveQP, incumbent: float, abs_tol: float,
           qp_limit: int | None = None) -> tuple[DisjunctiveQP, int, list[list[float]]]:
    """Drop every option that cannot lead below the incumbent (probing, exact).

    Any plan taking option o of disjunction i scores at least QP(o's rows) +
    Σ_j cheapest_j − cheapest_i + cost_o: the QP with only o's rows relaxes all
    the others. When that is no better than the incumbent, no improving plan
    takes o, so o goes; a disjunction keeps at least its cost-only options.
    Past `qp_limit` QPs the remaining options are kept unprobed (still exact).

    Also returns each kept option's QP value q_o (the root's for an option without rows or left
    unprobed: a lower bound all the same), the search's `_Threshold` bound.
    """
    qp = _QP(dq)
    base0 = sum(d.cheapest for d in dq.disjunctions)
    cut = incumbent - abs_tol * max(1.0, abs(incumbent))
    root = qp.solve(())
    q_root = -np.inf if root is None else root[1]
    out: list[Disjunction] = []
    qvals: list[list[float]] = []
    for i, d in enumerate(dq.disjunctions):
        keep, qs = [], []
        for k, o in enumerate(d.options):
            bound = base0 - d.cheapest + o.cost
            if o.b.size and qp_limit is not None and qp.calls >= qp_limit:
                keep.append(o)
                qs.append(q_root)
                continue
            q = q_root
            if o.b.size:
                sol = qp.solve(((i, k),))
                q = np.inf if sol is None else max(sol[1], q_root)
                bound = bound + q
            if o.b.size == 0 or bound < cut:
                keep.append(o)
                qs.append(q)
        out.append(replace(d, options=tuple(keep)))
        qvals.append(qs)
    return DisjunctiveQP(dq.H, dq.f, dq.r, dq.u_lb, dq.u_ub, dq.A0, dq.lo0, dq.hi0, tuple(out)), qp.calls, qvals


def _probe_cost(dq: DisjunctiveQP) -> int:
    """The node QPs `_probe` takes: the root's and one per option with rows."""
    return 1 + sum(1 for d in dq.disjunctions for o in d.options if o.b.size)


def _incumbent_from_hint(dq: DisjunctiveQP, hint: Array | None) -> tuple[float, Array] | None:
    """(value, U) of a hint that keeps |U| ≤ u_max, the speed rows and one option of every hard disjunction; else None."""
    if hint is None:
        return None
    U = np.asarray(hint, float).reshape(-1)
    if U.shape != dq.f.shape or not np.all(np.isfinite(U)):
        return None
    U = np.clip(U, dq.u_lb, dq.u_ub)
    AU = dq.A0 @ U
    if np.any(AU > dq.hi0 + HOLD_TOL) or np.any(AU < dq.lo0 - HOLD_TOL):
        return None
    value, _ = _price(dq, U)
    return (value, U) if np.isfinite(value) else None


def _price(dq: DisjunctiveQP, U: Array) -> tuple[float, dict[int, int]]:
    value = float(0.5 * U @ dq.H @ U + dq.f @ U + dq.r)
    choices = {}
    for i, d in enumerate(dq.disjunctions):
        c, k = _realised(d, U)
        value += c
        choices[i] = k
    return value, choices


def branch_and_bound(
    dq: DisjunctiveQP, time_limit: float | None = None, clock: Callable[[], float] = time.perf_counter,
    abs_tol: float = PROOF_GAP, probe_after: int | None = PROBE_AFTER_NODES, hint: Array | None = None,
    qp_limit: int | None = None,
) -> BnbResult:
    """Best-first search; a search still open after `probe_after` nodes probes every option
    against its incumbent (`_probe`) and restarts on the reduced problem, keeping the incumbent.
    Choices and objective always refer to `dq` itself.

    `hint` (controls U, e.g. the previous plan shifted one step) that meets every bound and
    hard disjunction is priced and starts the search as its incumbent: it only prunes, so the result is
    still optimal (to `abs_tol`), and among exactly tied optima the hint is kept.

    `qp_limit` bounds the node QPs of the whole solve (search, probing and restart), a
    deterministic budget; with `time_limit` too, whichever comes first ends it. When what is left
    of the budget at `probe_after` nodes cannot pay for the probe (`_probe_cost`, `PROBE_FITS`), the
    search goes on without it.
    """
    t0 = clock()
    start = _incumbent_from_hint(dq, hint)
    # what is left of a budget that cannot pay for the probe goes to the search
    probe_cost = _probe_cost(dq) if PROBE_FITS and qp_limit is not None and probe_after is not None else None
    first = _search(dq, time_limit, clock, abs_tol, node_limit=probe_after, incumbent=start, qp_limit=qp_limit,
                    probe_cost=probe_cost)
    if first.status != "node_limit":
        return first

    def left(used: int) -> int | None:
        return None if qp_limit is None else max(qp_limit - used, 0)

    if first.U is None:  # no incumbent to probe against (hard disjunctions unresolved): keep searching
        return _search(dq, None if time_limit is None else max(time_limit - (clock() - t0), 0.0), clock, abs_tol,
                       qp_limit=left(first.qps))
    reduced, probe_qps, qvals = _probe(dq, float(first.objective), abs_tol, qp_limit=left(first.qps))
    remaining = None if time_limit is None else max(time_limit - (clock() - t0), 0.0)
    second = _search(reduced, remaining, clock, abs_tol, incumbent=(float(first.objective), first.U),
                     qp_limit=left(first.qps + probe_qps), qvals=qvals)
    U = second.U if second.U is not None else first.U
    value, choices = _price(dq, U)
    bound = second.bound if second.status == "time_limit" else value
    if second.status == "infeasible":  # nothing in the reduced problem beats the incumbent
        status = "optimal"
    else:
        status = second.status
    return BnbResult(status, U, value, min(value, bound if bound is not None else value),
                     first.nodes + second.nodes, first.qps + probe_qps + second.qps,
                     f"{first.nodes}+{second.nodes} nodes (probed), {first.qps + probe_qps + second.qps} QPs", choices)


class BnbBackend:
    """Registry entry for the disjunctive form: exact, and the drones' solver."""

    name = "bnb"
    form = "disjunctive"

    def solve(self, problem: DisjunctiveQP, time_limit: float | None = None, hint: Array | None = None,
              qp_limit: int | None = None) -> DisjunctiveOutput:
        t0 = time.perf_counter()
        res = branch_and_bound(problem, time_limit=time_limit, hint=hint, qp_limit=qp_limit)
        return DisjunctiveOutput(status=res.status, U=res.U, objective=res.objective, bound=res.bound,
                                 solve_time_s=time.perf_counter() - t0, backend=self.name, message=res.message,
                                 choices=res.choices, nodes=res.nodes, qps=res.qps)
