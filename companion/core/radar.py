"""Radar model: range, azimuth, inclination (eq. measurement_model) and detection Ξ (eq. sensing_model)."""
from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def measure(target_pos: Array, agent_pos: Array) -> Array:
    """h(x, s) = [ρ, θ, φ] for target positions (..., 3) seen from agent_pos (3,) or (..., 3).

    θ = atan2(Δy, Δx) (azimuth), φ = atan2(√(Δx²+Δy²), Δz) (inclination from +z).
    """
    d = np.asarray(target_pos, dtype=float) - np.asarray(agent_pos, dtype=float)
    horiz = np.hypot(d[..., 0], d[..., 1])
    rho = np.sqrt(horiz**2 + d[..., 2] ** 2)
    theta = np.arctan2(d[..., 1], d[..., 0])
    phi = np.arctan2(horiz, d[..., 2])
    return np.stack([rho, theta, phi], axis=-1)


def invert(measurement: Array, agent_pos: Array) -> Array:
    """Target position from [ρ, θ, φ] and the agent position: the inverse of `measure`."""
    y = np.asarray(measurement, dtype=float)
    rho, theta, phi = y[..., 0], y[..., 1], y[..., 2]
    rel = np.stack(
        [rho * np.sin(phi) * np.cos(theta), rho * np.sin(phi) * np.sin(theta), rho * np.cos(phi)], axis=-1
    )
    return rel + np.asarray(agent_pos, dtype=float)


def wrap_angle(a: Array) -> Array:
    """Wrap angles to [-π, π)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def residual(measurement: Array, predicted: Array) -> Array:
    """y − h(x) with the azimuth residual wrapped so ±π is one angle."""
    r = np.asarray(measurement, dtype=float) - np.asarray(predicted, dtype=float)
    r[..., 1] = wrap_angle(r[..., 1])
    return r


def detected(target_pos: Array, agent_pos: Array, radius: float) -> NDArray[np.bool_]:
    """Ξ: 1 when the target is within the sensing sphere, ‖Hx − Hs‖ ≤ R."""
    d = np.asarray(target_pos, dtype=float) - np.asarray(agent_pos, dtype=float)
    return np.linalg.norm(d, axis=-1) <= radius


def simulate(target_pos: Array, agent_pos: Array, radius: float, Sigma: Array, rng: np.random.Generator) -> Array | None:
    """A noisy measurement h(x, s) + w, w ~ N(0, Σ), or None when not detected."""
    if not bool(detected(target_pos, agent_pos, radius)):
        return None
    y = measure(target_pos, agent_pos) + rng.multivariate_normal(np.zeros(3), Sigma)
    y[0] = max(y[0], 0.0)  # range + noise next to the target: a radar reads 0, never a negative range
    y[1] = wrap_angle(y[1])
    return y
