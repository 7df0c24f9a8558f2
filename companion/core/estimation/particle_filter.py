"""Bootstrap particle filter of the target state (eqs. bayes_filter, particle_filter, EAP).

The proposal is the transition density f = N(Φx + Γu, Q), so the weight of a
particle is its likelihood g(y | x, s):
- detected: N(y; h(x, s), Σ) inside the sensing sphere, 0 outside;
- not detected: 0 inside, 1 outside ("negative information").
Weights are kept in log space, so a far measurement cannot underflow every
weight.

A detection far from every predicted particle (nearest Mahalanobis² beyond a gate, or
no particle inside the agent's sphere) means the motion model has lost the target, not
that the return is false: with `Reseed` set, part of the set is drawn from the
measurement itself (radar model inverted around the agent with its noise Σ, velocities
from the prior), a measurement-born component whose mass is its evidence against the
predicted one's (`mixture_update`). So a real return is never discarded. Likewise a
non-detection that zeroes every weight (the whole prediction inside the sphere of an
agent that saw nothing) re-seeds from the prediction widened by R and keeps the part
outside the sphere. Without `Reseed` such an update falls back to the predicted particles
with uniform weights and says so (`degenerate`).
"""
from __future__ import annotations

from collections.abc import Callable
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
    reseeded: int = 0  # particles drawn from the measurement this step (0: the model explained it)


@dataclass(frozen=True)
class Reseed:
    """When a detection counts as far from every particle, and how the set is re-seeded from it.

    gate: Mahalanobis² (in measurement space, Σ) of the nearest predicted particle beyond
        which the return is "far"; 21.1 is the χ²₃ 0.9999 quantile, so a consistent model
        re-seeds about once in 10⁴ detections per particle set.
    fraction: share of the particle count drawn from the measurement.
    prior_mass: α, the prior probability that the motion model lost the target (the
        born component's prior weight).
    velocity_sd_m_s: spread added to the prior's velocity covariance for born particles.
    """

    gate: float = 21.1
    fraction: float = 0.5
    prior_mass: float = 0.05
    velocity_sd_m_s: float = 3.0

    def __post_init__(self) -> None:
        if not (self.gate > 0 and np.isfinite(self.gate)):
            raise ValueError(f"reseed gate must be positive, got {self.gate}")
        if not (0.0 < self.fraction <= 1.0):
            raise ValueError(f"reseed fraction must be in (0, 1], got {self.fraction}")
        if not (0.0 < self.prior_mass < 1.0):
            raise ValueError(f"reseed prior_mass must be in (0, 1), got {self.prior_mass}")
        if not (self.velocity_sd_m_s >= 0 and np.isfinite(self.velocity_sd_m_s)):
            raise ValueError(f"reseed velocity_sd_m_s must be >= 0, got {self.velocity_sd_m_s}")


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


def measurement_mahalanobis(particles: Array, measurement: Array, agent_pos: Array, Sigma: Array) -> Array:
    """(y − h(x, s))ᵀ Σ⁻¹ (y − h(x, s)) per particle, azimuth residual wrapped."""
    res = radar.residual(np.asarray(measurement, float), radar.measure(particles[:, 0:3], agent_pos))
    return np.einsum("ni,ij,nj->n", res, np.linalg.inv(Sigma), res)


Covered = Callable[[Array], NDArray[np.bool_]]


def log_likelihood(
    particles: Array, measurement: Array | None, agent_pos: Array, radius: float, Sigma: Array,
    covered: Covered | None = None,
) -> Array:
    """log g(y | x, s) per particle; -inf where the likelihood is zero.

    `covered(positions)`: where a miss is information (a field radar's scanned volume; nowhere when no
    scan covered the step); None: the whole sensing sphere, as in the paper.
    """
    pos = particles[:, 0:3]
    inside = radar.detected(pos, agent_pos, radius)
    if measurement is None:
        return np.where(inside & covered(pos) if covered is not None else inside, -np.inf, 0.0)
    mahal = measurement_mahalanobis(particles, measurement, agent_pos, Sigma)
    ll = -0.5 * mahal - 0.5 * np.log(np.linalg.det(2.0 * np.pi * Sigma))
    return np.where(inside, ll, -np.inf)


def is_far(particles: Array, measurement: Array, agent_pos: Array, radius: float, Sigma: Array, gate: float) -> bool:
    """True when no particle inside the sphere lies within the gate of the measurement."""
    inside = radar.detected(particles[:, 0:3], agent_pos, radius)
    if not inside.any():
        return True
    return bool(np.min(measurement_mahalanobis(particles[inside], measurement, agent_pos, Sigma)) > gate)


def particles_from_measurement(
    measurement: Array, agent_pos: Array, Sigma: Array, radius: float, n: int,
    velocity_mean: Array, velocity_cov: Array, rng: np.random.Generator,
) -> Array:
    """n states drawn from the radar model inverted around the agent (eq. measurement_model).

    [ρ, θ, φ] ~ N(y, Σ) (ρ kept in [0, R]: the target was detected, φ reflected into [0, π]),
    positions by `radar.invert`; velocities ~ N(velocity_mean, velocity_cov).
    """
    y = np.asarray(measurement, float)
    draws = y + sample_gaussian(np.zeros(3), Sigma, n, rng)
    draws[:, 0] = np.clip(draws[:, 0], 0.0, radius)
    draws[:, 1] = radar.wrap_angle(draws[:, 1])
    phi = np.abs(draws[:, 2])
    draws[:, 2] = np.where(phi > np.pi, 2.0 * np.pi - phi, phi)
    out = np.empty((n, 6))
    out[:, 0:3] = radar.invert(draws, agent_pos)
    out[:, 3:6] = sample_gaussian(velocity_mean, velocity_cov, n, rng)
    return out


def _logsumexp(a: Array) -> float:
    top = float(np.max(a))
    if not np.isfinite(top):
        return -np.inf
    return top + float(np.log(np.sum(np.exp(a - top))))


@dataclass(frozen=True)
class MixtureUpdate:
    """Posterior of a mixture of predicted particle sets (one per motion hypothesis), maybe with a born set."""

    particles: Array  # (n, 6) every predicted (and born) particle
    weights: Array  # (n,) normalised
    model_probabilities: Array  # (M,) posterior probability of each hypothesis given y
    log_evidence: Array  # (M,) log p(y | hypothesis m, y_1:t-1), particle estimate
    degenerate: bool
    reseeded: int


def mixture_update(
    predicted: list[Array], prior_probabilities: Array, measurement: Array | None, agent_pos: Array,
    radius: float, Sigma: Array, rng: np.random.Generator, reseed: Reseed | None = None,
    covered: Covered | None = None,
) -> MixtureUpdate:
    """Measurement update (eq. update) of the predictive Σ_m c_m p_m(x), each p_m a particle set.

    Particle i of set m weighs c_m g(y | x_i) / n_m, so the posterior model probability is
    c_m Λ_m / Σ c_k Λ_k with Λ_m = mean_i g(y | x_i^m) the model's evidence. With `reseed` and a
    far detection (`is_far` over every set), a born set of ⌈fraction·n⌉ particles drawn from
    the measurement (`particles_from_measurement`) joins with uniform weights and total mass
    β = α Λ_b / (α Λ_b + (1 − α) Σ c_m Λ_m), where Λ_b = N(0; 0, 2Σ) is the evidence of a
    measurement under a component that is itself the measurement's density. A far return
    has Σ c_m Λ_m ≈ 0, so β ≈ 1 and the posterior follows the return.
    """
    c = np.asarray(prior_probabilities, float)
    lls = [log_likelihood(x, measurement, agent_pos, radius, Sigma, covered) for x in predicted]
    log_ev = np.array([_logsumexp(ll) - np.log(ll.shape[0]) for ll in lls])
    with np.errstate(divide="ignore"):
        log_c = np.log(c)
    log_joint = log_c + log_ev  # log c_m Λ_m
    log_z = _logsumexp(log_joint)
    parts = [x for x in predicted]
    logw = [log_c[m] - np.log(x.shape[0]) + lls[m] for m, x in enumerate(predicted)]
    born = 0
    pool = np.vstack(predicted)
    if reseed is not None and measurement is not None and is_far(pool, measurement, agent_pos, radius, Sigma,
                                                                  reseed.gate):
        n_total = sum(x.shape[0] for x in predicted) // len(predicted)
        born = max(1, int(np.ceil(reseed.fraction * n_total)))
        prior_w = np.concatenate([np.full(x.shape[0], c[m] / x.shape[0]) for m, x in enumerate(predicted)])
        _, prior_cov = eap(pool, prior_w / prior_w.sum())
        prior_mean = (prior_w / prior_w.sum()) @ pool
        vcov = prior_cov[3:6, 3:6] + reseed.velocity_sd_m_s**2 * np.eye(3)
        new = particles_from_measurement(measurement, agent_pos, Sigma, radius, born, prior_mean[3:6], vcov, rng)
        log_ev_b = -0.5 * float(np.log(np.linalg.det(2.0 * np.pi * 2.0 * Sigma)))
        a = np.log(reseed.prior_mass)
        log_mass_b = a + log_ev_b
        log_mass_p = np.log1p(-reseed.prior_mass) + log_z
        log_norm = np.logaddexp(log_mass_b, log_mass_p)
        beta_log = log_mass_b - log_norm
        logw = [lw + (np.log1p(-reseed.prior_mass) - log_norm) for lw in logw]
        parts.append(new)
        logw.append(np.full(born, beta_log - np.log(born)))
    particles = np.vstack(parts)
    weights, degenerate = normalise(np.concatenate(logw))
    if degenerate and reseed is not None and measurement is None:
        # negative information everywhere: every particle sits inside the sphere of an agent that saw
        # nothing. The target is near but not there: widen the predictive by R in position (and
        # velocity_sd in velocity) and keep the part outside the sphere.
        prior_w = np.concatenate([np.full(x.shape[0], c[m] / x.shape[0]) for m, x in enumerate(predicted)])
        prior_w = prior_w / prior_w.sum()
        m0, P0 = eap(pool, prior_w)
        widen = np.diag([radius**2] * 3 + [reseed.velocity_sd_m_s**2] * 3)
        n_new = max(1, int(np.ceil(reseed.fraction * pool.shape[0] / len(predicted))))
        new = sample_gaussian(m0, P0 + widen, n_new, rng)
        outside = ~radar.detected(new[:, 0:3], agent_pos, radius)
        if outside.any():
            new = new[outside]
            born = new.shape[0]
            particles = np.vstack([pool, new])
            weights = np.concatenate([np.zeros(pool.shape[0]), np.full(born, 1.0 / born)])
            degenerate = False
    if degenerate:  # every weight zero and nothing born: keep the predictive mixture
        weights = np.concatenate([np.full(x.shape[0], c[m] / x.shape[0]) for m, x in enumerate(predicted)])
        weights = weights / weights.sum()
    if np.isfinite(log_z):
        post = np.exp(log_joint - log_z)
    else:
        post = c / c.sum()
    return MixtureUpdate(particles, weights, post, log_ev, degenerate, born)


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


def systematic_resample(weights: Array, rng: np.random.Generator, n: int | None = None) -> NDArray[np.intp]:
    """n indices (default: as many as weights) of a systematic resample (one uniform draw, low variance)."""
    n = weights.shape[0] if n is None else n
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
    reseed: Reseed | None = None,
    covered: Covered | None = None,
) -> FilterResult:
    """Predict, weight, estimate, resample: one step of the bootstrap filter (re-seeding a far return)."""
    predicted = predict(particles, model, control, Q, rng)
    if reseed is None:  # the paper's bootstrap filter, exactly
        weights, degenerate = normalise(log_likelihood(predicted, measurement, agent_pos, radius, Sigma, covered))
        mean, cov = eap(predicted, weights)
        ess = float(1.0 / np.sum(weights**2))
        resampled = predicted[systematic_resample(weights, rng)]
        return FilterResult(mean, cov, resampled, degenerate, ess, measurement is not None)
    up = mixture_update([predicted], np.ones(1), measurement, agent_pos, radius, Sigma, rng, reseed, covered)
    mean, cov = eap(up.particles, up.weights)
    ess = float(1.0 / np.sum(up.weights**2))
    resampled = up.particles[systematic_resample(up.weights, rng, particles.shape[0])]
    return FilterResult(mean, cov, resampled, up.degenerate, ess, measurement is not None, up.reseeded)


@dataclass
class GaussianResetFilter:
    """The filter as docs/architecture.md "One planning step" 3 runs it: each step the prior is the
    last fused Gaussian, sampled afresh, so fusion feeds back into every agent."""

    model: PointMassModel
    Q: Array
    Sigma: Array
    radius: float
    n_particles: int = 1500
    reseed: Reseed | None = None  # None: the paper's bootstrap filter, a far return is lost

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
        Sigma: Array | None = None,
        covered: Covered | None = None,
    ) -> FilterResult:
        """`Sigma`: this return's own noise (a field radar's, carried into the world frame); default the mission's."""
        particles = sample_gaussian(prior_mean, prior_cov, self.n_particles, rng)
        return filter_step(
            particles, self.model, control, self.Q, measurement, agent_pos, self.radius,
            self.Sigma if Sigma is None else Sigma, rng, self.reseed, covered,
        )
