"""The target's goal when the team is not told it: candidate probabilities from the track.

The paper assumes the goal region G is known (Sec. Target Trajectory). Without it the
team keeps K candidate regions g_1..g_K and a probability for each, updated every step
from how well the observed motion fits P1 toward each candidate:

    log L_k = log N(v̂_t; v_k, P_v + Q_v)

where v̂_t, P_v are the fused velocity estimate and its covariance, v_k is the velocity
P1 toward g_k predicts for this step (`p1_velocities`, from the previous estimate and
P1's first control) or, without P1, the direction of travel at the target's speed
(`travel_velocities`), and Q_v the process noise on velocity. An uninformative estimate
(large P_v) moves the probabilities little; a sharp one decides. The candidates follow a
Markov chain that keeps the goal with probability `stay` (so a goal switch is followed)
and probabilities are floored so no candidate is ruled out for good.
"""
from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from companion.core.models import PointMassModel

Array = NDArray[np.float64]


def travel_velocities(position: Array, candidates: Array, speed: float) -> Array:
    """(K, 3): `speed` along the unit vector from `position` to each candidate (zero at a candidate)."""
    d = np.atleast_2d(np.asarray(candidates, float)) - np.asarray(position, float)[None, :]
    n = np.linalg.norm(d, axis=1, keepdims=True)
    return np.where(n > 1e-9, speed * d / np.maximum(n, 1e-9), 0.0)


def p1_velocities(model: PointMassModel, previous_state: Array, controls: Array) -> Array:
    """(K, 3): velocity after one step from `previous_state` under each candidate's P1 first control (K, 3)."""
    u = np.atleast_2d(np.asarray(controls, float))
    return np.asarray(model.step(np.broadcast_to(np.asarray(previous_state, float), (u.shape[0], 6)), u))[:, 3:6]


def goal_log_likelihood(velocity: Array, velocity_cov: Array, expected: Array, noise_cov: Array) -> Array:
    """(K,) log N(v̂; v_k, P_v + Q_v) of the observed velocity under each candidate's expected velocity."""
    S = np.asarray(velocity_cov, float) + np.asarray(noise_cov, float)
    S = 0.5 * (S + S.T)
    Sinv = np.linalg.inv(S)
    r = np.asarray(velocity, float)[None, :] - np.atleast_2d(np.asarray(expected, float))
    _, logdet = np.linalg.slogdet(2.0 * np.pi * S)
    return -0.5 * np.einsum("ki,ij,kj->k", r, Sinv, r) - 0.5 * logdet


def update_goal_probabilities(prior: Array, log_likelihood: Array, stay: float = 0.95, floor: float = 1e-3) -> Array:
    """Markov-switch the prior (keep with `stay`), multiply by the likelihoods, normalise, floor."""
    p = np.asarray(prior, float)
    K = p.shape[0]
    if K == 0:
        raise ValueError("goal candidates: need at least one")
    if not (np.all(np.isfinite(p)) and np.all(p >= 0) and p.sum() > 0):
        raise ValueError(f"goal prior must be finite, >= 0 and not all zero, got {p.tolist()}")
    p = p / p.sum()
    if K > 1:
        p = stay * p + (1.0 - stay) * (1.0 - p) / (K - 1)
    ll = np.asarray(log_likelihood, float)
    if not np.all(np.isfinite(ll)):
        raise ValueError("goal log-likelihoods must be finite")
    post = p * np.exp(ll - ll.max())
    post = np.maximum(post / post.sum(), floor)
    return post / post.sum()


def believed_goal(candidates: Array, probabilities: Array) -> tuple[Array, int]:
    """The most probable candidate and its index: the goal the p1 hypothesis flies toward."""
    k = int(np.argmax(np.asarray(probabilities, float)))
    return np.atleast_2d(np.asarray(candidates, float))[k].copy(), k
