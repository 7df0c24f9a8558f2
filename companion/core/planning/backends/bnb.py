"""Structured exact solver for P3: best-first branch-and-bound over the per-step disjunctions.

P3 (eqs. mi, P3_1–P3_11) is a convex QP in the agent's 3T controls U plus a
few disjunctions, each a choice among options with a cost and a set of rows
on one position p_{τ+1} = a_τ + G_τ U (condensed dynamics):
- detection at τ ≤ T−2: "in" (cost −w1, the 12 rows D(x̂ − p) ≤ C − ε) or "out" (0);
- interference with peer i at τ ≤ T−2: "pay" (cost w2) or "outside through face l"
  (0, the row K_l (q − p) ≥ KC_l + ε), l = 1..12;
- obstacle ψ at τ ≤ T−1: "outside through face l" (0, A_l p ≥ B_l + ε), l = 1..6.
These are exactly the big-M disjunctions of the MIQP (same margins ε), so the
optimum is the same; options the reachable box rules out are dropped, as
`disjunctions` fixes their binaries.

A node fixes the options of some disjunctions; its relaxation drops the
others and credits each its cheapest option, so node value = QP value +
fixed costs + Σ cheapest costs is a lower bound. At the node's QP solution
every free disjunction is evaluated at its cheapest option that holds there:
if all hold at their cheapest, the node is a feasible leaf whose value is
exact; otherwise the solution still prices a feasible plan (an incumbent)
unless an obstacle is entered. Nodes are expanded best-first, so the first
leaf popped is optimal; branching is on the violated disjunction with the
largest cost (obstacles first), one child per option.

The node QP (3T variables, a few dozen rows) is solved by DAQP's dual
active-set method; its Hessian (terminal cost only, rank 3) is PSD, which
DAQP handles with proximal-point iterations, converging to the exact QP
optimum. Anytime: the best incumbent and the best open bound are kept; on
the time limit, or on a budget of node QPs (`qp_limit`: the same result on any
machine and under any load, which a lock-step simulation needs to replay), the
incumbent is returned with its gap (status "time_limit").
"""
from __future__ import annotations

import heapq
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import daqp
import numpy as np
from numpy.typing import NDArray

from companion.core.planning.disjunctions import reachable_position_box

Array = NDArray[np.float64]

_INF = 1e30
QP_PRIMAL_TOL = 1e-9
HOLD_TOL = 1e-7  # metres: a row within this of holding at a node solution counts as holding
_OK_FLAGS = (1, 2, 4)


@dataclass(frozen=True)
class Option:
    cost: float
    A: Array  # (m, n) rows A U ≤ b
    b: Array  # (m,)


@dataclass(frozen=True)
class Disjunction:
    kind: str  # "detection" | "interference" | "obstacle"
    step: int  # τ: the row is on p_{t+τ+1}
    label: str
    options: tuple[Option, ...]

    @property
    def cheapest(self) -> float:
        return min((o.cost for o in self.options), default=np.inf)


@dataclass(frozen=True)
class DisjunctiveQP:
    """min ½UᵀHU + fᵀU + r + Σ chosen option costs, |U| ≤ u_max, lo ≤ A0 U ≤ hi, one option per disjunction."""

    H: Array
    f: Array
    r: float
    u_lb: Array
    u_ub: Array
    A0: Array
    lo0: Array
    hi0: Array
    disjunctions: tuple[Disjunction, ...]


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
        self.rows_of: dict[tuple[int, int], Array] = {}
        at = m0
        for i, d in enumerate(dq.disjunctions):
            for k, o in enumerate(d.options):
                if o.b.size:
                    blocks.append(o.A); ub.append(o.b); lb.append(np.full(o.b.size, -_INF))
                    self.rows_of[(i, k)] = np.arange(at, at + o.b.size, dtype=np.intp)
                    at += o.b.size
        self.R = np.ascontiguousarray(np.vstack(blocks)) if at else np.zeros((0, self.n))
        self.hi = np.concatenate(ub) if ub else np.zeros(0)
        self.lo = np.concatenate(lb) if lb else np.zeros(0)
        self.base = np.arange(m0, dtype=np.intp)

    def solve(self, keys: tuple[tuple[int, int], ...]) -> tuple[Array, float] | None:
        """The QP with the rows of the options `keys` added to the base rows."""
        dq = self.dq
        idx = np.concatenate([self.base] + [self.rows_of[k] for k in keys]) if keys else self.base
        A, hi, lo = self.R[idx], self.hi[idx], self.lo[idx]
        bu = np.concatenate([dq.u_ub, hi])
        bl = np.concatenate([dq.u_lb, lo])
        self.calls += 1
        U, _, flag, _ = daqp.solve(dq.H, dq.f, A, bu, bl, np.zeros(bu.size, dtype=np.int32),
                                   primal_tol=QP_PRIMAL_TOL, iter_limit=100000)
        if flag not in _OK_FLAGS or U is None:
            return None
        U = np.asarray(U)
        return U, float(0.5 * U @ dq.H @ U + dq.f @ U + dq.r)


def _realised(d: Disjunction, U: Array) -> tuple[float, int]:
    """Cheapest cost among the options that hold at U (inf if none) and that option's index."""
    best, arg = np.inf, -1
    for k, o in enumerate(d.options):
        if o.cost < best and (o.b.size == 0 or np.all(o.A @ U <= o.b + HOLD_TOL)):
            best, arg = o.cost, k
    return best, arg


class _Pricer:
    """All option rows stacked, so pricing every disjunction at a node's U is one product."""

    def __init__(self, D: tuple[Disjunction, ...], n: int) -> None:
        rows, rhs, starts, cost, owner = [], [], [], [], []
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
        self.starts = np.array(starts, dtype=np.intp)
        self.cost = np.array(cost)
        self.owner = np.array(owner, dtype=np.intp)
        self.empty = empty
        self.cheapest = np.array([d.cheapest for d in D])
        self.step = np.array([d.step for d in D], dtype=float)
        # Branching priority among violated disjunctions with equal excess: obstacles, then
        # detection (both its children move the bound: +w1, or the QP with the target in
        # range), then interference (its 12 face children often leave the bound where it is),
        # earlier steps first.
        rank = {"obstacle": 0.0, "detection": 1.0, "interference": 2.0}
        self.priority = np.array([rank.get(d.kind, 3.0) * 1e3 + d.step for d in D], dtype=float)

    def realised(self, U: Array) -> Array:
        real = self.empty.copy()
        if self.starts.size:
            worst_row = np.maximum.reduceat(self.R @ U - self.rb, self.starts)
            np.minimum.at(real, self.owner, np.where(worst_row <= HOLD_TOL, self.cost, np.inf))
        return real


@dataclass(eq=False, slots=True)
class _Node:
    bound: float
    key: int  # −sequence: among equal bounds the newest first (depth first)
    fixed: dict[int, int]
    rows: tuple[tuple[int, int], ...]  # (disjunction, option) keys of the fixed rows
    base: float  # fixed costs + cheapest costs of the free disjunctions
    U: Array
    qp_value: float
    evaluated: bool

    def __lt__(self, other: "_Node") -> bool:  # heap order: (bound, key)
        return self.bound < other.bound or (self.bound == other.bound and self.key < other.key)


def _search(
    dq: DisjunctiveQP, time_limit: float | None, clock: Callable[[], float], abs_tol: float,
    node_limit: int | None = None, incumbent: tuple[float, Array] | None = None, qp_limit: int | None = None,
) -> BnbResult:
    """Exact best-first search; `abs_tol` (relative to max(1, |objective|)) is the proof tolerance.

    Children are bounded lazily: a child inherits its parent's QP value (a valid
    lower bound, its rows only shrink the feasible set) and its own QP is solved
    only when it reaches the top of the queue.
    """
    t0 = clock()
    qp = _QP(dq)
    D = dq.disjunctions
    pricer = _Pricer(D, dq.f.size)
    if not np.all(np.isfinite(pricer.cheapest)):
        return BnbResult("infeasible", None, None, None, 0, 0, "an obstacle cannot be avoided at some step")
    root = qp.solve(())
    if root is None:
        return BnbResult("infeasible", None, None, None, 1, qp.calls, "root QP infeasible")
    base0 = float(pricer.cheapest.sum())
    cheapest = pricer.cheapest.tolist()
    heap: list[_Node] = [_Node(root[1] + base0, 0, {}, (), base0, root[0], root[1], True)]
    seq = 0
    best_val, best_U = (np.inf, None) if incumbent is None else (incumbent[0], incumbent[1])
    nodes = 0

    def cutoff() -> float:
        return best_val - abs_tol * max(1.0, abs(best_val)) if np.isfinite(best_val) else np.inf

    def price(node: _Node) -> tuple[float, int]:
        """The node's plan value (its QP solution, each free disjunction at its cheapest holding option)
        and the disjunction to branch on (−1: every free one holds at its cheapest, a leaf)."""
        real = pricer.realised(node.U)
        free = np.ones(len(D), dtype=bool)
        if node.fixed:
            free[list(node.fixed)] = False
        excess = np.where(free, real - pricer.cheapest, 0.0)
        # every disjunction at its cheapest option that holds at U, fixed ones too: a fixed "pay" whose
        # peer U happens to clear costs nothing, so the value is exactly what the plan scores
        value = node.qp_value + float(real.sum())
        if not np.any(excess > 0):
            return value, -1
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
            if o.b.size == 0:
                children.append(_Node(node.qp_value + base, -seq, fixed, node.rows, base, node.U, node.qp_value, True))
            else:
                children.append(_Node(node.qp_value + base, -seq, fixed, node.rows + ((worst, k),), base,
                                      node.U, node.qp_value, False))
        return children

    def expand(node: _Node) -> tuple[float, list[_Node]]:
        value, worst = price(node)
        return value, ([] if worst < 0 else branch(node, worst, np.inf))

    def evaluate(node: _Node) -> bool:
        sol = qp.solve(node.rows)
        if sol is None:
            return False
        node.U, node.qp_value = sol
        node.bound = sol[1] + node.base
        node.evaluated = True
        return True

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
        if node_limit is not None and nodes >= node_limit:
            return BnbResult("node_limit", best_U, best_val, heap[0].bound, nodes, qp.calls, "node limit")
        node = heapq.heappop(heap)
        if not node.evaluated:
            if not evaluate(node) or node.bound >= cut:
                continue
            if heap and node.bound > heap[0].bound:
                heapq.heappush(heap, node)
                continue
        nodes += 1
        value, worst = price(node)
        if value < best_val:
            best_val, best_U = value, node.U
            cut = cutoff()
        if worst >= 0:
            for child in branch(node, worst, cut):
                heapq.heappush(heap, child)
    if timed_out and best_U is None:
        # Anytime without an incumbent (an obstacle unresolved): dive greedily from the best open node.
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
    choices = {i: _realised(d, best_U)[1] for i, d in enumerate(D)}
    if heap:
        return BnbResult("time_limit", best_U, best_val, min(heap[0].bound, best_val), nodes, qp.calls,
                         f"{why} after {nodes} nodes", choices)
    return BnbResult("optimal", best_U, best_val, best_val, nodes, qp.calls, f"{nodes} nodes, {qp.calls} QPs",
                     choices)


PROBE_AFTER_NODES = 30
MAX_OPEN_NODES = 200_000  # a queue this long (~100 MB) ends the search like a deadline


def _probe(dq: DisjunctiveQP, incumbent: float, abs_tol: float, qp_limit: int | None = None) -> tuple[DisjunctiveQP, int]:
    """Drop every option that cannot lead below the incumbent (probing, exact).

    Any plan taking option o of disjunction i scores at least QP(o's rows) +
    Σ_j cheapest_j − cheapest_i + cost_o: the QP with only o's rows relaxes all
    the others. When that is no better than the incumbent, no improving plan
    takes o, so o goes; a disjunction keeps at least its cost-only options.
    Past `qp_limit` QPs the remaining options are kept unprobed (still exact).
    """
    qp = _QP(dq)
    base0 = sum(d.cheapest for d in dq.disjunctions)
    cut = incumbent - abs_tol * max(1.0, abs(incumbent))
    out: list[Disjunction] = []
    for i, d in enumerate(dq.disjunctions):
        keep = []
        for k, o in enumerate(d.options):
            bound = base0 - d.cheapest + o.cost
            if o.b.size and qp_limit is not None and qp.calls >= qp_limit:
                keep.append(o)
                continue
            if o.b.size:
                sol = qp.solve(((i, k),))
                bound = np.inf if sol is None else bound + sol[1]
            if o.b.size == 0 or bound < cut:
                keep.append(o)
        out.append(Disjunction(d.kind, d.step, d.label, tuple(keep)))
    return DisjunctiveQP(dq.H, dq.f, dq.r, dq.u_lb, dq.u_ub, dq.A0, dq.lo0, dq.hi0, tuple(out)), qp.calls


def _incumbent_from_hint(dq: DisjunctiveQP, hint: Array | None) -> tuple[float, Array] | None:
    """(value, U) of a hint that keeps |U| ≤ u_max, the speed rows and one option of every obstacle; else None."""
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
    abs_tol: float = 1e-9, probe_after: int | None = PROBE_AFTER_NODES, hint: Array | None = None,
    qp_limit: int | None = None,
) -> BnbResult:
    """Best-first search; a search still open after `probe_after` nodes probes every option
    against its incumbent (`_probe`) and restarts on the reduced problem, keeping the incumbent.
    Choices and objective always refer to `dq` itself.

    `hint` (controls U, e.g. the previous plan shifted one step) that meets every bound and
    obstacle is priced and starts the search as its incumbent: it only prunes, so the result is
    still optimal (to `abs_tol`), and among exactly tied optima the hint is kept.

    `qp_limit` bounds the node QPs of the whole solve (search, probing and restart), a
    deterministic budget; with `time_limit` too, whichever comes first ends it.
    """
    t0 = clock()
    start = _incumbent_from_hint(dq, hint)
    first = _search(dq, time_limit, clock, abs_tol, node_limit=probe_after, incumbent=start, qp_limit=qp_limit)
    if first.status != "node_limit":
        return first

    def left(used: int) -> int | None:
        return None if qp_limit is None else max(qp_limit - used, 0)

    if first.U is None:  # no incumbent to probe against (obstacles unresolved): keep searching
        return _search(dq, None if time_limit is None else max(time_limit - (clock() - t0), 0.0), clock, abs_tol,
                       qp_limit=left(first.qps))
    reduced, probe_qps = _probe(dq, float(first.objective), abs_tol, qp_limit=left(first.qps))
    remaining = None if time_limit is None else max(time_limit - (clock() - t0), 0.0)
    second = _search(reduced, remaining, clock, abs_tol, incumbent=(float(first.objective), first.U),
                     qp_limit=left(first.qps + probe_qps))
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


# --- P3 in this form -------------------------------------------------------------------------


def position_maps(model, s0: Array, horizon: int) -> tuple[Array, Array, Array, Array]:  # type: ignore[no-untyped-def]
    """p_{k+1} = a_k + G_k U and v_{k+1} = c_k + V_k U for U = [u_0; …; u_{T−1}] (3T).

    Every axis has the same scalar response (eq. PhiGamma): the velocity at step
    k+1 takes γ φ^{k−j} of u_j (k ≥ j), and p_{k+1} = p_k + Δt v_k.
    """
    T, n = horizon, 3 * horizon
    k = np.arange(T)
    lag = k[:, None] - k[None, :]
    vel = np.where(lag >= 0, model.gamma * model.phi ** np.maximum(lag, 0), 0.0)  # (T, T)
    pos = np.zeros((T, T))
    pos[1:] = model.dt * np.cumsum(vel[:-1], axis=0)
    zero = model.rollout(s0, np.zeros((T, 3)))
    G = np.zeros((T, 3, n))
    V = np.zeros((T, 3, n))
    for ax in range(3):
        G[:, ax, ax::3] = pos
        V[:, ax, ax::3] = vel
    return zero[:, 0:3], G, zero[:, 3:6], V


def p3_disjunctive(problem) -> DisjunctiveQP:  # type: ignore[no-untyped-def]
    """P3 (companion.core.planning.p3.P3Problem) as a DisjunctiveQP in the controls."""
    T, w, eps = problem.horizon, problem.weights, problem.margin
    s0 = np.asarray(problem.agent_state, float)
    m = problem.model
    a, G, c, V = position_maps(m, s0, T)
    n = 3 * T
    p_lo, p_hi, _, _ = reachable_position_box(s0, T, m.dt, m.phi, m.gamma, problem.v_max, problem.u_max)
    H = np.zeros((n, n))
    f = np.zeros(n)
    r = 0.0
    if w.w3 > 0:
        GT = G[T - 1]
        d0 = a[T - 1] - np.asarray(problem.goal, float)
        H = 2.0 * w.w3 * GT.T @ GT
        f = 2.0 * w.w3 * GT.T @ d0
        r = w.w3 * float(d0 @ d0)
    A0, lo0, hi0 = speed_rows(c, V, problem.v_max)

    def box_ranges(N: Array, k: int) -> tuple[Array, Array]:
        """Range of N p over the reachable box of p_{k+1}, row by row."""
        Np, Nm = np.maximum(N, 0.0), np.minimum(N, 0.0)
        return Np @ p_lo[k] + Nm @ p_hi[k], Np @ p_hi[k] + Nm @ p_lo[k]

    empty = (np.zeros((0, n)), np.zeros(0))
    disj: list[Disjunction] = []
    D, C = problem.detection_polytope()
    K, KC = problem.keepout_polytope()
    peers = sorted(problem.peer_plans)
    for tau in range(T - 1):
        Gk, ak = G[tau], a[tau]
        if w.w1 > 0:
            # in: D (x̂ − p) ≤ C − ε  ⇔  −D G U ≤ C − ε − D x̂ + D a
            xh = np.asarray(problem.target_prediction[tau], float)
            need = C - eps - D @ xh  # −D p ≤ need
            lo, _ = box_ranges(-D, tau)
            if np.all(lo <= need):
                disj.append(Disjunction("detection", tau, f"det{tau}",
                                        (Option(-w.w1, -D @ Gk, need + D @ ak), Option(0.0, *empty))))
        if w.w2 > 0 and peers:
            KG = K @ Gk
            Ka = K @ ak
            lo, hi = box_ranges(K, tau)
            for pid in peers:
                q = np.asarray(problem.peer_plans[pid][tau], float)
                # face l separates: K_l (q − p) ≥ KC_l + ε  ⇔  K_l p ≤ K_l q − KC_l − ε
                need = K @ q - KC - eps
                if np.any(hi <= need):
                    continue  # some face separates every reachable position
                can = np.nonzero(lo <= need)[0]
                opts = [Option(w.w2, *empty)] + [Option(0.0, KG[l:l + 1], need[l:l + 1] - Ka[l:l + 1]) for l in can]
                disj.append(Disjunction("interference", tau, f"int{tau}.{pid}", tuple(opts)))
    disj += obstacle_disjunctions(problem.obstacles, a, G, p_lo, p_hi, eps)
    u = np.full(n, problem.u_max)
    return DisjunctiveQP(H, f, r, -u, u, A0, lo0, hi0, tuple(disj))


def speed_rows(c: Array, V: Array, v_max: float) -> tuple[Array, Array, Array]:
    """|v_{k+1}| ≤ v_max (elementwise, eqs. P1_6 / P3_10) as lo ≤ A0 U ≤ hi; rows with no U in them are dropped."""
    n = V.shape[-1]
    A0 = V.reshape(-1, n)
    cc = c.reshape(-1)
    keep = np.any(A0 != 0.0, axis=1)
    return np.ascontiguousarray(A0[keep]), (-v_max - cc)[keep], (v_max - cc)[keep]


def obstacle_disjunctions(obstacles, a: Array, G: Array, p_lo: Array, p_hi: Array,  # type: ignore[no-untyped-def]
                          eps: float) -> list[Disjunction]:
    """Obstacle ψ at every step τ (eqs. P1_2–P1_3, P3_6–P3_7): outside through face l, A_l p ≥ B_l + ε.

    A step whose reachable box some face always separates needs no disjunction; a face that can
    never separate there is not an option (the MIQP fixes the same binaries).
    """
    out: list[Disjunction] = []
    for tau in range(G.shape[0]):
        Gk, ak = G[tau], a[tau]
        for o, obstacle in enumerate(obstacles):
            A, B = obstacle.halfspaces()
            # face l: A_l p ≥ B_l + ε  ⇔  −A_l p ≤ −(B_l + ε)
            need = -(B + eps)
            N = -A
            Np, Nm = np.maximum(N, 0.0), np.minimum(N, 0.0)
            lo, hi = Np @ p_lo[tau] + Nm @ p_hi[tau], Np @ p_hi[tau] + Nm @ p_lo[tau]
            if np.any(hi <= need):
                continue
            AG, Aa = N @ Gk, N @ ak
            opts = [Option(0.0, AG[l:l + 1], need[l:l + 1] - Aa[l:l + 1]) for l in np.nonzero(lo <= need)[0]]
            out.append(Disjunction("obstacle", tau, f"obs{tau}.{o}", tuple(opts)))
    return out


class BnbBackend:
    """Registry entry. P3 goes to `branch_and_bound` through `solve_p3(..., backend="bnb")`, which
    needs P3's structure; a generic MIQP (P1 with obstacles, P2) has none of it, so it is solved by
    the exact SCIP backend and the output names it."""

    name = "bnb"
    structured = True

    def solve(self, problem, time_limit: float | None = None, mip_gap: float = 1e-9):  # type: ignore[no-untyped-def]
        from companion.core.planning.backends.scip import ScipBackend

        out = ScipBackend().solve(problem, time_limit=time_limit, mip_gap=mip_gap)
        return out
