"""Covariance intersection of local Gaussian estimates (eqs. fusion1, fusion2)."""
from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

OMEGA_TOL = 1e-9


def _trace_of_fused(omega: float, I1: Array, I2: Array) -> float:
    """tr[(ω I1 + (1−ω) I2)⁻¹] by direct inversion: the reference the fast form is tested against."""
    return float(np.trace(np.linalg.inv(omega * I1 + (1.0 - omega) * I2)))


def _trace_terms(I1: Array, I2: Array) -> tuple[Array, Array]:
    """(c, μ) with tr[(ω I1 + (1−ω) I2)⁻¹] = Σ c_i / (1 + ω μ_i) for every ω.

    With I2 = L Lᵀ and L⁻¹ (I1 − I2) L⁻ᵀ = Q diag(μ) Qᵀ, ω I1 + (1−ω) I2 = L Q (I + ω diag μ) Qᵀ Lᵀ, so
    its inverse is W diag(1 / (1 + ω μ)) Wᵀ with W = L⁻ᵀ Q, and c_i is the squared norm of W's column i.
    One Cholesky and one 6×6 eigendecomposition replace an inversion per trial ω.
    """
    Linv = np.linalg.inv(np.linalg.cholesky(I2))
    M = Linv @ (I1 - I2) @ Linv.T
    mu, Q = np.linalg.eigh(0.5 * (M + M.T))
    W = Linv.T @ Q
    return np.sum(W * W, axis=0), mu


def ci_weight(P1: Array, P2: Array) -> float:
    """ω ∈ [0, 1] minimising tr[(ω P1⁻¹ + (1−ω) P2⁻¹)⁻¹] (eq. fusion2).

    The trace f(ω) = Σ c_i / (1 + ω μ_i) (`_trace_terms`) is convex on [0, 1] (f'' = 2 Σ c_i μ_i² /
    (1 + ω μ_i)³ > 0 where the information matrix is positive definite), so the minimum is an end
    point when f' does not change sign there, else the root of f', found by Newton's method kept inside a
    shrinking bracket (to OMEGA_TOL). Every agent fuses the same estimates with the same arithmetic.
    """
    I1, I2 = np.linalg.inv(P1), np.linalg.inv(P2)
    c, mu = _trace_terms(I1, I2)

    def f(w: float) -> float:
        return float(np.sum(c / (1.0 + w * mu)))

    def df(w: float) -> tuple[float, float]:
        d = 1.0 + w * mu
        return float(-np.sum(c * mu / d**2)), float(2.0 * np.sum(c * mu**2 / d**3))

    g0, g1 = df(0.0)[0], df(1.0)[0]
    if g0 >= 0.0:
        return 0.0 if f(0.0) <= f(1.0) else 1.0
    if g1 <= 0.0:
        return 1.0
    lo, hi, w = 0.0, 1.0, 0.5
    for _ in range(200):
        g, h = df(w)
        if g == 0.0:
            break
        if g > 0.0:
            hi = w
        else:
            lo = w
        step = w - g / h if h > 0.0 else 0.5 * (lo + hi)
        if abs(step - w) < 1e-3 * OMEGA_TOL:  # Newton has converged (from one side: the bracket may stay wide)
            break
        w = step if lo < step < hi else 0.5 * (lo + hi)
        if hi - lo < OMEGA_TOL:
            break
    return min((f(w), w), (f(0.0), 0.0), (f(1.0), 1.0))[1]


def covariance_intersection(m1: Array, P1: Array, m2: Array, P2: Array) -> tuple[Array, Array, float]:
    """Fuse two estimates (eq. fusion1); returns (mean, cov, ω)."""
    omega = ci_weight(P1, P2)
    I1, I2 = np.linalg.inv(P1), np.linalg.inv(P2)
    info = omega * I1 + (1.0 - omega) * I2
    cov = np.linalg.inv(info)
    mean = cov @ (omega * I1 @ m1 + (1.0 - omega) * I2 @ m2)
    return mean, 0.5 * (cov + cov.T), omega


def fuse_chain(estimates: Iterable[tuple[int, Array, Array]]) -> tuple[Array, Array]:
    """Sequential CI in agent-id order (Sec. Target State Estimation): agent 1 with 2, the result with 3, ...

    Every agent runs this on the same broadcast estimates, so every agent gets
    the same fused estimate. Raises ValueError on an empty set.
    """
    ordered = sorted(estimates, key=lambda e: e[0])
    if not ordered:
        raise ValueError("no estimates to fuse")
    _, mean, cov = ordered[0]
    mean, cov = np.asarray(mean, float), np.asarray(cov, float)
    for _, m, P in ordered[1:]:
        mean, cov, _ = covariance_intersection(mean, cov, np.asarray(m, float), np.asarray(P, float))
    return mean, cov


def fuse_model_probabilities(p1: Array, p2: Array, omega: float, floor: float = 1e-3) -> Array:
    """Model probabilities fused with the CI weight ω: p ∝ p₁^ω p₂^(1−ω).

    Covariance intersection (eq. fusion1) is the normalised weighted geometric mean of the two
    Gaussians; the same pooling of the discrete model distributions keeps the two consistent:
    the agent whose estimate CI trusts more also decides more of the model probabilities.
    Entries are floored first, so one agent's zero cannot veto a model.
    """
    a = np.maximum(np.asarray(p1, float), floor)
    b = np.maximum(np.asarray(p2, float), floor)
    log_p = omega * np.log(a / a.sum()) + (1.0 - omega) * np.log(b / b.sum())
    q = np.exp(log_p - np.max(log_p))
    return q / q.sum()


def fuse_chain_with_models(estimates: Iterable[tuple[int, Array, Array, Array]]) -> tuple[Array, Array, Array]:
    """`fuse_chain` over (id, μ, P, model probabilities); returns (μ, P, fused model probabilities).

    The Gaussians fuse exactly as in `fuse_chain`; each link's ω also pools the model
    probabilities (`fuse_model_probabilities`). Raises ValueError on an empty set.
    """
    ordered = sorted(estimates, key=lambda e: e[0])
    if not ordered:
        raise ValueError("no estimates to fuse")
    _, mean, cov, probs = ordered[0]
    mean, cov, probs = np.asarray(mean, float), np.asarray(cov, float), np.asarray(probs, float)
    probs = probs / probs.sum()
    for _, m, P, p in ordered[1:]:
        mean, cov, omega = covariance_intersection(mean, cov, np.asarray(m, float), np.asarray(P, float))
        probs = fuse_model_probabilities(probs, np.asarray(p, float), omega)
    return mean, cov, probs
