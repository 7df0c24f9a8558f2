"""Building blocks of the disjunctive forms: the dynamics condensed on the controls, and the rows of
the bounds and the polytope conditions on a position p_{τ+1} = a_τ + G_τ U.

With U = [u_0; …; u_{T−1}] (3T) every position and velocity over the horizon is affine in U
(eqs. P1_1, P3_1, PhiGamma), so bounds are rows in U and each polytope condition is a
disjunction over faces. A face that the reachable box (`disjunctions.reachable_position_box`)
always satisfies makes its disjunction redundant; a face it never satisfies is not an option.
The big-M encodings of the MIQP form (`disjunctions`) fix the same binaries.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from companion.core.models import PointMassModel
from companion.core.planning.disjunctive import Disjunction, Option
from companion.core.planning.envelope import Envelope, acceleration_map

Array = NDArray[np.float64]
Halfspaces = tuple[Array, Array]


def position_maps(model: PointMassModel, s0: Array, horizon: int) -> tuple[Array, Array, Array, Array]:
    """p_{k+1} = a_k + G_k U and v_{k+1} = c_k + V_k U for U = [u_0; …; u_{T−1}] (3T).

    Read from the model's own Φ and Γ (eq. PhiGamma, whichever discretisation the model uses):
    x_{k+1} = Φ x_k + Γ u_k, so x_{k+1} takes Φ^{k−j} Γ of u_j (j ≤ k); the free response is the
    model's rollout with zero input.
    """
    T, n = horizon, 3 * horizon
    Phi, Gamma = np.asarray(model.Phi, float), np.asarray(model.Gamma, float)
    S = np.zeros((T, 6, n))
    blk = Gamma.copy()  # Φ^{k−j} Γ for lag k − j = 0, 1, …
    for lag in range(T):
        for j in range(T - lag):
            S[j + lag, :, 3 * j:3 * j + 3] = blk
        blk = Phi @ blk
    zero = model.rollout(s0, np.zeros((T, 3)))
    return zero[:, 0:3], np.ascontiguousarray(S[:, 0:3]), zero[:, 3:6], np.ascontiguousarray(S[:, 3:6])


def speed_rows(c: Array, V: Array, v_max: float) -> tuple[Array, Array, Array]:
    """|v_{k+1}| ≤ v_max (elementwise, eqs. P1_6 / P3_10) as lo ≤ A0 U ≤ hi; rows with no U in them are dropped."""
    n = V.shape[-1]
    A0 = V.reshape(-1, n)
    cc = c.reshape(-1)
    keep = np.any(A0 != 0.0, axis=1)
    return np.ascontiguousarray(A0[keep]), (-v_max - cc)[keep], (v_max - cc)[keep]


def envelope_rows(model: PointMassModel, v0: Array, c: Array, V: Array,
                  envelope: Envelope) -> tuple[Array, Array, Array]:
    """The airframe's envelope (`envelope`) on every step as lo ≤ A U ≤ hi: the speed polygon and the
    climb/sink row on v_{k+1} = c_k + V_k U, the acceleration prism on a_k = α u_k + β v_k (v_0 the
    start velocity, `envelope.acceleration_map`). Per step: sides/2 + 1 velocity rows, then as many
    acceleration rows."""
    T, n = V.shape[0], V.shape[-1]
    Nv, vlo, vhi = envelope.velocity_rows()
    Na, alo, ahi = envelope.acceleration_rows()
    alpha, beta = acceleration_map(model)
    rows, lo, hi = [], [], []
    for k in range(T):
        rows.append(Nv @ V[k]); cv = Nv @ c[k]
        lo.append(vlo - cv); hi.append(vhi - cv)
        E = np.zeros((3, n))
        E[:, 3 * k:3 * k + 3] = np.eye(3)
        if k == 0:
            Ak, ak = alpha * E, beta * np.asarray(v0, float)
        else:
            Ak, ak = alpha * E + beta * V[k - 1], beta * c[k - 1]
        rows.append(Na @ Ak); ca = Na @ ak
        lo.append(alo - ca); hi.append(ahi - ca)
    return np.ascontiguousarray(np.vstack(rows)), np.concatenate(lo), np.concatenate(hi)


def box_ranges(N: Array, p_lo: Array, p_hi: Array) -> tuple[Array, Array]:
    """Range of N p over the box p_lo ≤ p ≤ p_hi, row by row."""
    Np, Nm = np.maximum(N, 0.0), np.minimum(N, 0.0)
    return Np @ p_lo + Nm @ p_hi, Np @ p_hi + Nm @ p_lo


def obstacle_disjunctions(obstacles: Sequence[Halfspaces], a: Array, G: Array, p_lo: Array, p_hi: Array,
                          eps: float, prune: bool = True) -> list[Disjunction]:
    """Obstacle ψ = (A, B) at every step τ only, as the paper writes it (eqs. P1_2–P1_3, P3_6–P3_7):
    outside through face l, A_l p ≥ B_l + ε. `segment_disjunctions` is the stronger condition."""
    out: list[Disjunction] = []
    for tau in range(G.shape[0]):
        for o, (A, B) in enumerate(obstacles):
            need = -(B + eps)  # −A_l p ≤ −(B_l + ε)
            lo, hi = box_ranges(-A, p_lo[tau], p_hi[tau])
            if prune and np.any(hi <= need):
                continue
            AG, Aa = -A @ G[tau], -A @ a[tau]
            faces = np.nonzero(lo <= need)[0] if prune else range(A.shape[0])
            opts = [Option(0.0, AG[l:l + 1], need[l:l + 1] - Aa[l:l + 1]) for l in faces]
            out.append(Disjunction("obstacle", tau, f"obs{tau}.{o}", tuple(opts)))
    return out


def area_rows(a: Array, G: Array, lo: Array, hi: Array) -> tuple[Array, Array, Array]:
    """lo ≤ p_{τ+1} ≤ hi at every step (area box, altitude floor and ceiling) as lo' ≤ A U ≤ hi'."""
    n = G.shape[-1]
    return (np.ascontiguousarray(G.reshape(-1, n)), (np.asarray(lo, float)[None, :] - a).reshape(-1),
            (np.asarray(hi, float)[None, :] - a).reshape(-1))


def separation_disjunctions(peers: dict[int, Array], K: Array, KC: Array, a: Array, G: Array, p_lo: Array,
                            p_hi: Array, eps: float, prune: bool = True) -> list[Disjunction]:
    """p_{τ+1} outside the keep-out polytope (K, KC) around each peer's planned q_{τ+1}, at every step:
    K_l (p − q) ≥ KC_l + ε for some face l (a hard disjunction, no option to pay). `prune=False` keeps
    redundant disjunctions and impossible faces (the recovery form loosens every row)."""
    out: list[Disjunction] = []
    for tau in range(G.shape[0]):
        lo, hi = box_ranges(-K, p_lo[tau], p_hi[tau])
        KG, Ka = -K @ G[tau], -K @ a[tau]
        for pid in sorted(peers):
            q = np.asarray(peers[pid][tau], float)
            need = -(K @ q) - KC - eps  # −K_l p ≤ −K_l q − KC_l − ε
            if prune and np.any(hi <= need):
                continue  # some face separates every reachable position
            faces = np.nonzero(lo <= need)[0] if prune else range(K.shape[0])
            opts = [Option(0.0, KG[l:l + 1], need[l:l + 1] - Ka[l:l + 1]) for l in faces]
            out.append(Disjunction("separation", tau, f"sep{tau}.{pid}", tuple(opts), peer=pid))
    return out


def segment_disjunctions(obstacles: Sequence[Halfspaces], p0: Array, a: Array, G: Array, p_lo: Array,
                         p_hi: Array, eps: float, prune: bool = True) -> list[Disjunction]:
    """Each segment p_k → p_{k+1} (k = 0..T−1, p_0 the current position) clear of each obstacle: both ends
    outside through the same face l, A_l p ≥ B_l + ε (a half-space is convex, so the whole segment is
    outside). It implies the per-step condition of eqs. P3_6–P3_7 and replaces it. `prune=False`: as
    in `separation_disjunctions`."""
    out: list[Disjunction] = []
    p0 = np.asarray(p0, float)
    for o, (A, B) in enumerate(obstacles):
        need = -(B + eps)  # −A_l p ≤ −(B_l + ε)
        for k in range(G.shape[0]):
            lo1, hi1 = box_ranges(-A, p_lo[k], p_hi[k])
            if k == 0:
                lo0 = hi0 = -A @ p0
            else:
                lo0, hi0 = box_ranges(-A, p_lo[k - 1], p_hi[k - 1])
            if prune and np.any((hi1 <= need) & (hi0 <= need)):
                continue  # one face always separates both ends
            opts = []
            for l in (np.nonzero((lo1 <= need) & (lo0 <= need))[0] if prune else range(A.shape[0])):
                rows, rhs = [-A[l] @ G[k]], [need[l] + A[l] @ a[k]]
                if k > 0:
                    rows.append(-A[l] @ G[k - 1]); rhs.append(need[l] + A[l] @ a[k - 1])
                elif not prune:  # the fixed start as a row with no U in it, for the recovery form to loosen
                    rows.append(np.zeros(G.shape[-1])); rhs.append(need[l] + A[l] @ p0)
                opts.append(Option(0.0, np.vstack(rows), np.array(rhs)))
            out.append(Disjunction("segment", k, f"seg{k}.{o}", tuple(opts)))
    return out
