"""Decision variables of one vehicle over the horizon with its dynamics (eqs. P1_1, P3_1, P3_9–P3_11)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.core.models import PointMassModel
from companion.core.planning.disjunctions import Affine3, reachable_position_box
from companion.core.planning.miqp import MIQPBuilder

Array = NDArray[np.float64]
Index = NDArray[np.intp]


class InfeasibleBounds(ValueError):
    """No trajectory can meet the speed bound from this initial state."""


@dataclass(frozen=True)
class TrajectoryVars:
    states: Index  # (T, 6) indices of s_{t+1..t+T}
    controls: Index  # (T, 3) indices of v_{t..t+T-1}

    def position(self, k: int) -> Affine3:
        """Affine expression of the position at step k+1 (k = τ)."""
        return Affine3(((self.states[k, 0:3], 1.0),), np.zeros(3))

    def decode(self, x: Array) -> tuple[Array, Array, Array]:
        s = x[self.states]
        return s[:, 0:3], s[:, 3:6], x[self.controls]


def add_trajectory(
    b: MIQPBuilder, name: str, model: PointMassModel, s0: Array, horizon: int, v_max: float, u_max: float
) -> TrajectoryVars:
    """States and controls with s_{k+1} = Φ s_k + Γ v_k, |ṡ| ≤ v_max, |v| ≤ u_max (elementwise).

    Positions get the reachable box as bounds: implied by the dynamics, but it
    is what gives every big-M row its tight M.
    """
    s0 = np.asarray(s0, float)
    p_lo, p_hi, v_lo, v_hi = reachable_position_box(s0, horizon, model.phi_pv, model.phi, model.gamma, v_max, u_max,
                                                    gamma_p=model.gamma_p)
    if np.any(v_lo > v_hi + 1e-12):
        raise InfeasibleBounds(f"{name}: initial speed {np.abs(s0[3:6]).max():.2f} m/s cannot be brought within v_max")
    states = np.empty((horizon, 6), dtype=np.intp)
    controls = np.empty((horizon, 3), dtype=np.intp)
    for k in range(horizon):
        controls[k] = b.add_vars(f"{name}.v{k}", 3, -u_max, u_max)
        lo = np.concatenate([p_lo[k], np.minimum(v_lo[k], v_hi[k])])
        hi = np.concatenate([p_hi[k], np.maximum(v_lo[k], v_hi[k])])
        states[k] = b.add_vars(f"{name}.s{k + 1}", 6, lo, hi)
    Phi, Gamma = model.Phi, model.Gamma
    for k in range(horizon):
        for r in range(6):
            # s_{k+1}[r] − Φ[r] s_k − Γ[r] v_k = 0, with s_0 a constant
            idx = [states[k, r]]
            coef = [1.0]
            rhs = 0.0
            for c in range(6):
                if Phi[r, c] != 0.0:
                    if k == 0:
                        rhs += Phi[r, c] * s0[c]
                    else:
                        idx.append(states[k - 1, c])
                        coef.append(-Phi[r, c])
            for c in range(3):
                if Gamma[r, c] != 0.0:
                    idx.append(controls[k, c])
                    coef.append(-Gamma[r, c])
            b.add_eq(np.array(idx), np.array(coef), rhs)
    return TrajectoryVars(states, controls)
