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

Array = NDArray[np.float64]
Halfspaces = tuple[Array, Array]


def position_maps(model: PointMassModel, s0: Array, horizon: int) -> tuple[Array, Array, Array, Array]:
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


def speed_rows(c: Array, V: Array, v_max: float) -> tuple[Array, Array, Array]:
    """|v_{k+1}| ≤ v_max (elementwise, eqs. P1_6 / P3_10) as lo ≤ A0 U ≤ hi; rows with no U in them are dropped."""
    n = V.shape[-1]
    A0 = V.reshape(-1, n)
    cc = c.reshape(-1)
    keep = np.any(A0 != 0.0, axis=1)
    return np.ascontiguousarray(A0[keep]), (-v_max - cc)[keep], (v_max - cc)[keep]


def box_ranges(N: Array, p_lo: Array, p_hi: Array) -> tuple[Array, Array]:
    """Range of N p over the box p_lo ≤ p ≤ p_hi, row by row."""
    Np, Nm = np.maximum(N, 0.0), np.minimum(N, 0.0)
    return Np @ p_lo + Nm @ p_hi, Np @ p_hi + Nm @ p_lo


def obstacle_disjunctions(obstacles: Sequence[Halfspaces], a: Array, G: Array, p_lo: Array, p_hi: Array,
                          eps: float) -> list[Disjunction]:
    """Obstacle ψ = (A, B) at every step τ (eqs. P1_2–P1_3, P3_6–P3_7): outside through face l, A_l p ≥ B_l + ε.

    A step whose reachable box some face always separates needs no disjunction; a face that can
    never separate there is not an option (an empty option set is kept: the solver reports it).
    """
    out: list[Disjunction] = []
    for tau in range(G.shape[0]):
        for o, (A, B) in enumerate(obstacles):
            need = -(B + eps)  # −A_l p ≤ −(B_l + ε)
            lo, hi = box_ranges(-A, p_lo[tau], p_hi[tau])
            if np.any(hi <= need):
                continue
            AG, Aa = -A @ G[tau], -A @ a[tau]
            opts = [Option(0.0, AG[l:l + 1], need[l:l + 1] - Aa[l:l + 1]) for l in np.nonzero(lo <= need)[0]]
            out.append(Disjunction("obstacle", tau, f"obs{tau}.{o}", tuple(opts)))
    return out
