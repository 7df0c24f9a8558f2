"""Bootstrap particle filter of the target state (eqs. bayes_filter, particle_filter, EAP).

The proposal is the transition density f = N(Φx + Γu, Q), so the weight of a
particle is its likelihood g(y | x, s):
- detected: N(y; h(x, s), Σ) inside the sensing sphere, 0 outside;
- not detected: 0 inside, 1 outside ("negative information").
Weights are kept in log space, so a far measurement cannot underflow every
weight; a genuinely degenerate update (every weight zero) falls back to the
predicted particles with uniform weights and says so.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.core import radar
from companion.core.models import PointMassModel

Array = NDArray[np.float64]


@dataclass(frozen=True)
class FilterResult:
    """Posterior after one step: EAP mean and covariance plus diagnostics."""

    mean: Array  # (6,)
    cov: Array  # (6, 6)
    particles: Array  # (N, 6), resampled, equal weights
    degenerate: bool  # True when every weight was zero and the predicted prior was kept
    effective_sample_size: float
    detected: bool


def sample_gaussian(mean: Array, cov: Array, n: int, rng: np.random.Generator) -> Array:
    """n draws from N(mean, cov); a covariance that is not quite PSD is repaired first."""
    cov = 0.5 * (np.asarray(cov, float) + np.asarray(cov, float).T)
    w, v = np.linalg.eigh(cov)
    root = v * np.sqrt(np.clip(w, 0.0, None))
    return np.asarray(mean, float) + rng.standard_normal((n, cov.shape[0])) @ root.T


def predict(particles: Array, model: PointMassModel, control: Array, Q: Array, rng: np.random.Generator) -> Array:
    """Draw x_t ~ f(· | x_{t-1}) = N(Φx + Γu, Q) for every particle (eq. prediction)."""
    moved = model.step(particles, np.asarray(control, float))
    return moved + sample_gaussian(np.zeros(6), Q, particles.shape[0], rng)


def log_likelihood(
    particles: Array, measurement: Array | None, agent_pos: Array, radius: float, Sigma: Array
) -> Array:
    """log g(y | x, s) per particle; -inf where the likelihood is zero."""
    pos = particles[:, 0:3]
    inside = radar.detected(pos, agent_pos, radius)
    if measurement is None:
        return np.where(inside, -np.inf, 0.0)
    res = radar.residual(np.asarray(measurement, float), radar.measure(pos, agent_pos))
    Sinv = np.linalg.inv(Sigma)
    mahal = np.einsum("ni,ij,nj->n", res, Sinv, res)
    ll = -0.5 * mahal - 0.5 * np.log(np.linalg.det(2.0 * np.pi * Sigma))
    return np.where(inside, ll, -np.inf)


def normalise(log_weights: Array) -> tuple[Array, bool]:
    """Normalised weights from log weights; (uniform, True) when all are zero."""
    top = np.max(log_weights)
    if not np.isfinite(top):
        n = log_weights.shape[0]
        return np.full(n, 1.0 / n), True
    w = np.exp(log_weights - top)
    return w / w.sum(), False


def eap(particles: Array, weights: Array) -> tuple[Array, Array]:
    """Expected a posteriori mean and covariance (eq. EAP)."""
    mean = weights @ particles
    d = particles - mean
    cov = (weights[:, None] * d).T @ d
    return mean, 0.5 * (cov + cov.T)


def systematic_resample(weights: Array, rng: np.random.Generator) -> NDArray[np.intp]:
    """Indices of a systematic resample (one uniform draw, low variance)."""
    n = weights.shape[0]
    positions = (rng.random() + np.arange(n)) / n
    cumulative = np.cumsum(weights)
    cumulative[-1] = 1.0
    return np.searchsorted(cumulative, positions)


def filter_step(
    particles: Array,
    model: PointMassModel,
    control: Array,
    Q: Array,
    measurement: Array | None,
    agent_pos: Array,
    radius: float,
    Sigma: Array,
    rng: np.random.Generator,
) -> FilterResult:
    """Predict, weight, estimate, resample: one step of the bootstrap filter."""
    predicted = predict(particles, model, control, Q, rng)
    weights, degenerate = normalise(log_likelihood(predicted, measurement, agent_pos, radius, Sigma))
    mean, cov = eap(predicted, weights)
    ess = float(1.0 / np.sum(weights**2))
    resampled = predicted[systematic_resample(weights, rng)]
    return FilterResult(mean, cov, resampled, degenerate, ess, measurement is not None)


@dataclass
class GaussianResetFilter:
    """The filter as docs/architecture.md "One planning step" 3 runs it: each step the prior is the
    last fused Gaussian, sampled afresh, so fusion feeds back into every agent."""

    model: PointMassModel
    Q: Array
    Sigma: Array
    radius: float
    n_particles: int = 1500

    def __post_init__(self) -> None:
        if self.n_particles < 10:
            raise ValueError(f"n_particles must be at least 10, got {self.n_particles}")

    def step(
        self,
        prior_mean: Array,
        prior_cov: Array,
        control: Array,
        measurement: Array | None,
        agent_pos: Array,
        rng: np.random.Generator,
    ) -> FilterResult:
        particles = sample_gaussian(prior_mean, prior_cov, self.n_particles, rng)
        return filter_step(
            particles, self.model, control, self.Q, measurement, agent_pos, self.radius, self.Sigma, rng
        )
