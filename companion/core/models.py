"""Linear point-mass models of the target and the agents (eq. PhiGamma).

State x = [p_x, p_y, p_z, v_x, v_y, v_z] in the mission ENU frame (m, m/s);
input u = force (N). Target and agents share the form and differ in mass.

Two discretisations of the same continuous point mass ṗ = v, v̇ = −c v + u/m with
e^{−cΔt} = 1 − η (the drag that decays the velocity by the paper's φ = 1 − η per step):

- "euler" (eq. PhiGamma as the paper writes it): p_{t+1} = p_t + Δt v_t,
  v_{t+1} = (1 − η) v_t + Δt u_t / m. The position moves with the velocity one step late;
- "zoh" (exact, u held over the step): p_{t+1} = p_t + (1 − φ)/c v_t + Γ_p u_t,
  v_{t+1} = φ v_t + γ u_t with γ = (1 − φ)/(c m) (→ Δt/m as η → 0) and
  Γ_p = (Δt − (1 − φ)/c)/(c m) (→ Δt²/2m). Positions agree with the velocities: a vehicle
  whose velocity follows the planned profile is at the planned positions (docs/tracker.md).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
Discretisation = Literal["zoh", "euler"]

#: Extracts the position from a 6-state (paper's H).
H: Array = np.hstack([np.eye(3), np.zeros((3, 3))])


def _zoh_gains(x: float) -> tuple[float, float]:
    """(1 − e^{−x})/x and (x − 1 + e^{−x})/x² for x = cΔt ≥ 0, without cancellation near 0."""
    if x < 1e-3:
        return 1.0 - x / 2 + x * x / 6 - x**3 / 24, 0.5 - x / 6 + x * x / 24 - x**3 / 120
    one_minus = -math.expm1(-x)
    return one_minus / x, (x - one_minus) / (x * x)


@dataclass(frozen=True)
class PointMassModel:
    """x_{t+1} = Φ x_t + Γ u_t (eq. target_dynamics / agent_dynamics without noise).

    "euler": Φ = [[I, Δt I], [0, (1-η) I]], Γ = [[0], [Δt/m I]] (eq. PhiGamma).
    "zoh": Φ = [[I, Φ_pv I], [0, (1-η) I]], Γ = [[Γ_p I], [γ I]], the exact discretisation (module doc).
    """

    dt: float
    eta: float
    mass: float
    discretisation: Discretisation = "euler"

    def __post_init__(self) -> None:
        if not (self.dt > 0 and np.isfinite(self.dt)):
            raise ValueError(f"dt must be positive and finite, got {self.dt}")
        if not (0.0 <= self.eta < 1.0):
            raise ValueError(f"eta must be in [0, 1), got {self.eta}")
        if not (self.mass > 0 and np.isfinite(self.mass)):
            raise ValueError(f"mass must be positive and finite, got {self.mass}")
        if self.discretisation not in ("zoh", "euler"):
            raise ValueError(f"discretisation must be 'zoh' or 'euler', got {self.discretisation!r}")

    @property
    def drag_per_s(self) -> float:
        """c of the continuous model, e^{−cΔt} = 1 − η (0 without drag)."""
        return -math.log1p(-self.eta) / self.dt

    @property
    def phi(self) -> float:
        """Φ_vv: the velocity kept over a step, 1 − η in both discretisations."""
        return 1.0 - self.eta

    @property
    def gamma(self) -> float:
        """Γ_v: the velocity gained per newton over a step."""
        if self.discretisation == "euler":
            return self.dt / self.mass
        return self.dt * _zoh_gains(self.drag_per_s * self.dt)[0] / self.mass

    @property
    def phi_pv(self) -> float:
        """Φ_pv: the position gained per m/s of the step's start velocity."""
        if self.discretisation == "euler":
            return self.dt
        return self.dt * _zoh_gains(self.drag_per_s * self.dt)[0]

    @property
    def gamma_p(self) -> float:
        """Γ_p: the position gained per newton over a step (0 for "euler")."""
        if self.discretisation == "euler":
            return 0.0
        return self.dt**2 * _zoh_gains(self.drag_per_s * self.dt)[1] / self.mass

    @property
    def Phi(self) -> Array:
        m = np.eye(6)
        m[0:3, 3:6] = self.phi_pv * np.eye(3)
        m[3:6, 3:6] = self.phi * np.eye(3)
        return m

    @property
    def Gamma(self) -> Array:
        g = np.zeros((6, 3))
        g[0:3, :] = self.gamma_p * np.eye(3)
        g[3:6, :] = self.gamma * np.eye(3)
        return g

    def step(self, x: Array, u: Array) -> Array:
        """One step for a state (6,) or a batch (N, 6) with input (3,) or (N, 3)."""
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        out = np.empty(np.broadcast_shapes(x.shape, u.shape[:-1] + (6,)))
        out[..., 0:3] = x[..., 0:3] + self.phi_pv * x[..., 3:6] + self.gamma_p * u
        out[..., 3:6] = self.phi * x[..., 3:6] + self.gamma * u
        return out

    def rollout(self, x0: Array, controls: Array) -> Array:
        """States x_1..x_T (T, 6) from x0 (6,) and controls u_0..u_{T-1} (T, 3)."""
        controls = np.atleast_2d(np.asarray(controls, dtype=float))
        states = np.empty((controls.shape[0], 6))
        x = np.asarray(x0, dtype=float)
        for k, u in enumerate(controls):
            x = self.step(x, u)
            states[k] = x
        return states

    def controls_of(self, v0: Array, velocities: Array) -> Array:
        """The controls u_0..u_{T-1} (T, 3) that give `velocities` (T, 3) from `v0` (3,): the velocity row inverted."""
        v = np.vstack([np.asarray(v0, float)[None, :], np.asarray(velocities, float)])
        return (v[1:] - self.phi * v[:-1]) / self.gamma

    def within_step(self, x: Array, u: Array, s: Array) -> tuple[Array, Array, Array]:
        """Continuous position, velocity and acceleration (n, 3) at times `s` (n,) in [0, Δt] after state `x`
        ((6,) or (n, 6)) with force `u` ((3,) or (n, 3)) held. "zoh" only: the Euler step has no continuous
        profile that meets both its rows."""
        if self.discretisation != "zoh":
            raise ValueError("within_step needs the 'zoh' discretisation")
        s = np.atleast_1d(np.asarray(s, float))[:, None]
        x, u = np.asarray(x, float), np.asarray(u, float)
        p0, v0 = x[..., 0:3], x[..., 3:6]
        c, m = self.drag_per_s, self.mass
        xs = (c * s).ravel()
        g = np.array([_zoh_gains(float(z)) for z in xs]).reshape(-1, 2)
        g1, g2 = g[:, 0:1], g[:, 1:2]
        pos = p0 + s * g1 * v0 + s * s * g2 * u / m
        vel = np.exp(-c * s) * v0 + s * g1 * u / m
        acc = -c * vel + u / m
        return pos, vel, acc
