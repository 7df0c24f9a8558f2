"""Big-M encodings of the paper's polytope conditions, with per-row M from reachable boxes.

Three conditions appear in P1/P2/P3, all on an affine 3-vector e(x) and a
polytope {e : A e ≤ B} with L faces:
- reward "inside" (detection, eqs. P3_2–P3_3): b_l = 1 ⇒ A_l e ≤ B_l − ε, and
  L·b̃ − Σ b_l ≤ 0, so b̃ = 1 only when every face holds;
- penalise "inside" (interference, eqs. P3_4–P3_5): κ_l = 0 ⇒ A_l e ≥ B_l + ε, and
  Σ κ_l − (L−1) ≤ κ̃, so κ̃ = 0 only when some face separates;
- forbid "inside" (obstacles, eqs. P1_2–P1_3, P3_6–P3_7): the same with κ̃ ≡ 0.

Strict inequalities (< and >) are modelled with a margin ε > 0 (default 1 mm).
Big-M: each row gets its own M, the largest violation the row can take over
the box of values e can reach (interval arithmetic on variable bounds), so M
is as small as is valid. A row that can never be violated needs no binary; a
polytope out of reach needs none at all; these are fixed before the solver
sees them.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:  # the MIQP builder only for annotations: the disjunctive path (bnb) never loads it
    from companion.core.models import PointMassModel
    from companion.core.planning.miqp import MIQPBuilder

Array = NDArray[np.float64]
Index = NDArray[np.intp]

DEFAULT_MARGIN_M = 1e-3


@dataclass(frozen=True)
class Affine3:
    """e = Σ_k coef_k · x[idx_k] + const, with idx_k index triples (one per axis)."""

    terms: tuple[tuple[Index, float], ...]
    const: Array

    def row(self, normal: Array) -> tuple[Index, Array, float]:
        """(indices, coefficients, constant) of normal · e."""
        idx = np.concatenate([t[0] for t in self.terms]) if self.terms else np.zeros(0, np.intp)
        coef = np.concatenate([c * np.asarray(normal, float) for _, c in self.terms]) if self.terms else np.zeros(0)
        return idx, coef, float(np.asarray(normal, float) @ self.const)

    def interval(self, normal: Array, lb: Array, ub: Array) -> tuple[float, float]:
        """Range [lo, hi] of normal · e over the variable box."""
        idx, coef, c0 = self.row(normal)
        lo_v, hi_v = lb[idx], ub[idx]
        a, b = coef * lo_v, coef * hi_v
        return c0 + float(np.minimum(a, b).sum()), c0 + float(np.maximum(a, b).sum())


def reachable_position_box(
    s0: Array, horizon: int, model: "PointMassModel", v_max: float, u_max: float
) -> tuple[Array, Array, Array, Array]:
    """Outer boxes of positions and velocities at steps 1..T by interval propagation of the model's
    own Φ and Γ (x_{k+1} = Φ x_k + Γ u_k, |u| ≤ u_max, whichever discretisation the model uses).

    p_{k+1} = p_k + `dt` v_k + `gamma_p` u_k (the model's Φ_pv and Γ_p), v_{k+1} = φ v_k + γ u_k.

    Returns (p_lo, p_hi, v_lo, v_hi), each (T, 3). Velocities are clipped to
    ±v_max; an empty velocity interval means no plan can meet the speed bound.
    """
    s0 = np.asarray(s0, float)
    Phi, Gamma = np.asarray(model.Phi, float), np.asarray(model.Gamma, float)
    Pp, Pn = np.maximum(Phi, 0.0), np.minimum(Phi, 0.0)
    g = np.abs(Gamma).sum(axis=1) * u_max  # the input's reach on each state row
    out = np.empty((4, horizon, 3))
    lo, hi = s0.copy(), s0.copy()
    for k in range(horizon):
        lo, hi = Pp @ lo + Pn @ hi - g, Pp @ hi + Pn @ lo + g
        lo[3:6], hi[3:6] = np.maximum(lo[3:6], -v_max), np.minimum(hi[3:6], v_max)
        out[:, k] = lo[0:3], hi[0:3], lo[3:6], hi[3:6]
    return out[0], out[1], out[2], out[3]


def reward_inside(
    b: MIQPBuilder, name: str, expr: Affine3, A: Array, B: Array, margin: float = DEFAULT_MARGIN_M
) -> int | None:
    """Indicator b̃ with b̃ = 1 ⇒ A e ≤ B − ε (per-face b_l as eqs. P3_2–P3_3).

    Returns the index of b̃, or None when no reachable e is inside (b̃ ≡ 0).
    """
    lb, ub = np.asarray(b.lb), np.asarray(b.ub)
    rows = []
    for l in range(A.shape[0]):
        lo, hi = expr.interval(A[l], lb, ub)
        target = B[l] - margin
        if lo > target:
            return None  # face l can never hold: the polytope is out of reach
        M = hi - target
        rows.append((l, M))
    btilde = b.add_binary(f"{name}.b~")
    face_vars = []
    for l, M in rows:
        if M <= 0.0:
            face_vars.append(b.add_binary(f"{name}.b{l}", fixed=1))
            continue
        bl = b.add_binary(f"{name}.b{l}")
        idx, coef, c0 = expr.row(A[l])
        # A_l e − (B_l − ε) ≤ M (1 − b_l)
        b.add_le(np.append(idx, bl), np.append(coef, M), M + B[l] - margin - c0)
        face_vars.append(bl)
    L = len(face_vars)
    b.add_le(np.array([btilde] + face_vars), np.array([float(L)] + [-1.0] * L), 0.0)
    return btilde


def penalise_inside(
    b: MIQPBuilder, name: str, expr: Affine3, A: Array, B: Array, margin: float = DEFAULT_MARGIN_M,
    hard: bool = False,
) -> int | None:
    """Indicator κ̃ with κ̃ = 0 ⇒ some face l has A_l e ≥ B_l + ε (eqs. P3_4–P3_5).

    With hard=True κ̃ is fixed at 0, i.e. e must stay outside (eqs. P3_6–P3_7);
    the returned index is then that fixed variable. Returns None when some face
    separates every reachable e (nothing to encode).
    """
    lb, ub = np.asarray(b.lb), np.asarray(b.ub)
    rows = []
    for l in range(A.shape[0]):
        lo, hi = expr.interval(A[l], lb, ub)
        target = B[l] + margin
        if lo >= target:
            return None  # face l always separates
        rows.append((l, target - lo, hi >= target))
    ktilde = b.add_binary(f"{name}.k~", fixed=0 if hard else None)
    face_vars = []
    for l, M, can_separate in rows:
        if not can_separate:
            face_vars.append(b.add_binary(f"{name}.k{l}", fixed=1))
            continue
        kl = b.add_binary(f"{name}.k{l}")
        idx, coef, c0 = expr.row(A[l])
        # A_l e ≥ B_l + ε − M κ_l   ⇔   −A_l e − M κ_l ≤ −(B_l + ε)
        b.add_le(np.append(idx, kl), np.append(-coef, -M), -(B[l] + margin) + c0)
        face_vars.append(kl)
    L = len(face_vars)
    b.add_le(np.array(face_vars + [ktilde]), np.array([1.0] * L + [-1.0]), float(L - 1))
    return ktilde


def forbid_segment_inside(
    b: MIQPBuilder, name: str, start: Affine3 | Array, end: Affine3, A: Array, B: Array,
    margin: float = DEFAULT_MARGIN_M,
) -> None:
    """Both ends of the segment start → end outside through the same face l (A_l e ≥ B_l + ε): one
    binary κ_l per face shared by the two ends, Σ κ_l ≤ L − 1. `start` may be a constant point
    (the current position): a face it does not clear is then not an option. Adds nothing when
    one face always clears both ends; an infeasible model when no face can."""
    lb, ub = np.asarray(b.lb), np.asarray(b.ub)
    ends = [start, end] if isinstance(start, Affine3) else [end]
    const = None if isinstance(start, Affine3) else np.asarray(start, float)
    rows = []
    for l in range(A.shape[0]):
        target = B[l] + margin
        ivs = [e.interval(A[l], lb, ub) for e in ends]
        if const is not None:
            c = float(A[l] @ const)
            ivs.append((c, c))
        if all(lo >= target for lo, _ in ivs):
            return  # face l clears both ends always
        rows.append((l, ivs, all(hi >= target for _, hi in ivs)))
    face_vars = []
    for l, ivs, can in rows:
        if not can:
            face_vars.append(b.add_binary(f"{name}.k{l}", fixed=1))
            continue
        kl = b.add_binary(f"{name}.k{l}")
        for e, (lo, _) in zip(ends, ivs):
            idx, coef, c0 = e.row(A[l])
            M = B[l] + margin - lo
            if M <= 0:
                continue
            # A_l e ≥ B_l + ε − M κ_l   ⇔   −A_l e − M κ_l ≤ −(B_l + ε)
            b.add_le(np.append(idx, kl), np.append(-coef, -M), -(B[l] + margin) + c0)
        face_vars.append(kl)
    L = len(face_vars)
    b.add_le(np.array(face_vars), np.ones(L), float(L - 1))
