"""Decision variables of one vehicle over the horizon with its dynamics (eqs. P1_1, P3_1, P3_9–P3_11) and,
for an agent, the airframe's envelope (`envelope`)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.core.models import PointMassModel
from companion.core.planning.disjunctions import Affine3, reachable_position_box
from companion.core.planning.envelope import Envelope, acceleration_map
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
    b: MIQPBuilder, name: str, model: PointMassModel, s0: Array, horizon: int, v_max: float, u_max: float,
    envelope: Envelope | None = None,
) -> TrajectoryVars:
    """States and controls with s_{k+1} = Φ s_k + Γ v_k, |ṡ| ≤ v_max, |v| ≤ u_max (elementwise), and the
    airframe's `envelope` (the rows of `condensed.envelope_rows`, on the state and control variables).

    Positions get the reachable box as bounds: implied by the dynamics, but it
    is what gives every big-M row its tight M.
    """
    s0 = np.asarray(s0, float)
    p_lo, p_hi, v_lo, v_hi = reachable_position_box(s0, horizon, model, v_max, u_max)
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
    if envelope is not None:
        _add_envelope(b, model, s0, states, controls, envelope)
    return TrajectoryVars(states, controls)


def _add_envelope(b: MIQPBuilder, model: PointMassModel, s0: Array, states: Index, controls: Index,
                  envelope: Envelope) -> None:
    """lo ≤ N v_{k+1} ≤ hi and lo ≤ N a_k ≤ hi with a_k = α u_k + β v_k (v_0 = s0[3:6]) as ≤ rows."""
    Nv, vlo, vhi = envelope.velocity_rows()
    Na, alo, ahi = envelope.acceleration_rows()
    alpha, beta = acceleration_map(model)

    def two_sided(idx: Index, coef: Array, const: float, lo: float, hi: float) -> None:
        keep = coef != 0.0
        b.add_le(idx[keep], coef[keep], hi - const)
        b.add_le(idx[keep], -coef[keep], const - lo)

    for k in range(states.shape[0]):
        for N, lo, hi in zip(Nv, vlo, vhi):
            two_sided(states[k, 3:6], N, 0.0, lo, hi)
        for N, lo, hi in zip(Na, alo, ahi):
            if k == 0:
                two_sided(controls[0], alpha * N, beta * float(N @ s0[3:6]), lo, hi)
            else:
                two_sided(np.concatenate([controls[k], states[k - 1, 3:6]]), np.concatenate([alpha * N, beta * N]),
                          0.0, lo, hi)
