"""The airframe's flight envelope as linear rows on each planned step (docs/planner.md, "The airframe's envelope").

The paper bounds speed and force per axis (eqs. P3_10–P3_11: |ṡ| ≤ v_max, |u| ≤ u_max elementwise);
as norms those boxes allow √2 v_max horizontally and √3 u_max/m of acceleration, more than an
autopilot flies. The autopilot limits the horizontal speed's norm, the climb and sink rates, and
the 3-D norm of the acceleration (sim_bridge/vehicle.py, `_clip_velocity`, `_clip_acceleration`).
`Envelope` is those limits; every agent plan meets them on top of the paper's boxes:

- speed: ‖v_xy‖ ≤ v_max_h as the regular `sides`-gon inscribed in the disc (face normals at
  2πj/sides, faces at v_max_h cos(π/sides)), −v_max_down ≤ v_z ≤ v_max_up, on v_{k+1}, k = 0..T−1;
- acceleration: a_k within the prism inscribed in the ball ‖a‖ ≤ a_max: the same polygon
  horizontally, |a_z| ≤ h = a_z_share · a_max, its corners on the sphere
  (faces at √(a_max² − h²) cos(π/sides)).

Which a_k. The model is ṗ = v, v̇ = −c v + u/m with u held over the step (eq. PhiGamma's "zoh"
form, companion/core/models.py). Within the step ä = −c v̇, so a(t) = a_k e^{−ct}: the acceleration
keeps its direction and is largest at the step start, a_k = u_k/m − c v_k, the one to bound; the
velocity moves on the segment from v_k to v_{k+1}, so a convex speed set holding at both ends holds
all along the step. The "euler" form (eq. PhiGamma as the paper writes it) has no continuous
profile meeting both its rows; a vehicle that flies its velocities linearly from v_k to v_{k+1}
accelerates at (v_{k+1} − v_k)/Δt = u_k/m − (η/Δt) v_k, and no profile reaching v_{k+1} in Δt
has a smaller peak (‖∫a‖ ≤ ∫‖a‖). Both are a_k = u_k/m − c_eff v_k (`acceleration_map`).

Never infeasible from a state the airframe flies: with u = 0 the drag alone brakes
(v_{k+1} = φ v_k, a_k = −c_eff v_k), so from any start velocity within 1/φ of the speed rows and
with c_eff ‖v_0‖ inside the acceleration prism the rows hold at every step.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion import defaults as D
from companion.core.models import PointMassModel

Array = NDArray[np.float64]

#: side counts of the inscribed polygons that are tested (a multiple of 4 puts faces on the x and y axes)
SIDES = (8, 16)


@dataclass(frozen=True)
class Envelope:
    """The airframe's limits (ENU: z up) and the inscribed polytopes that plan within them."""

    v_max_h: float  # ‖v_xy‖ (m/s)
    v_max_up: float  # climb rate (m/s)
    v_max_down: float  # sink rate (m/s)
    a_max: float  # ‖a‖, 3-D (m/s²)
    sides: int = D.AIRFRAME_ENVELOPE_SIDES  # of the inscribed regular polygons
    a_z_share: float = D.AIRFRAME_ENVELOPE_A_Z_SHARE  # h / a_max of the acceleration prism

    def __post_init__(self) -> None:
        for k in ("v_max_h", "v_max_up", "v_max_down", "a_max"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"envelope {k} must be positive and finite, got {v}")
        if self.sides not in SIDES:
            raise ValueError(f"envelope sides must be one of {SIDES}, got {self.sides}")
        if not 0.0 < self.a_z_share < 1.0:
            raise ValueError(f"envelope a_z_share must be in (0, 1), got {self.a_z_share}")

    def horizontal_normals(self) -> Array:
        """(sides/2, 3) unit normals at angles 2πj/sides, j < sides/2: each row is two opposite faces."""
        th = 2.0 * math.pi * np.arange(self.sides // 2) / self.sides
        return np.column_stack([np.cos(th), np.sin(th), np.zeros_like(th)])

    @property
    def inscription(self) -> float:
        """cos(π/sides): face distance over the circumradius of the inscribed polygon."""
        return math.cos(math.pi / self.sides)

    @property
    def a_max_z(self) -> float:
        return self.a_z_share * self.a_max

    @property
    def a_max_h(self) -> float:
        """Face distance of the acceleration prism's sides: its corners (radius a_max_h / cos(π/sides),
        height a_max_z) lie on the sphere ‖a‖ = a_max."""
        return math.sqrt(self.a_max**2 - self.a_max_z**2) * self.inscription

    def velocity_rows(self) -> tuple[Array, Array, Array]:
        """lo ≤ N v ≤ hi for one velocity: the speed polygon (two-sided rows) and the climb/sink row."""
        N = np.vstack([self.horizontal_normals(), [0.0, 0.0, 1.0]])
        r = self.v_max_h * self.inscription
        k = self.sides // 2
        return N, np.append(np.full(k, -r), -self.v_max_down), np.append(np.full(k, r), self.v_max_up)

    def acceleration_rows(self) -> tuple[Array, Array, Array]:
        """lo ≤ N a ≤ hi for one acceleration: the prism inscribed in the a_max ball."""
        N = np.vstack([self.horizontal_normals(), [0.0, 0.0, 1.0]])
        k = self.sides // 2
        return N, np.append(np.full(k, -self.a_max_h), -self.a_max_z), np.append(np.full(k, self.a_max_h),
                                                                                 self.a_max_z)


#: the default airframe's (companion/defaults.py, `[airframe]`): every P2/P3 plan meets it unless told otherwise
DEFAULT_ENVELOPE = Envelope(D.AIRFRAME_V_MAX_M_S, D.AIRFRAME_V_MAX_UP_M_S, D.AIRFRAME_V_MAX_DOWN_M_S,
                            D.AIRFRAME_A_MAX_M_S2, D.AIRFRAME_ENVELOPE_SIDES, D.AIRFRAME_ENVELOPE_A_Z_SHARE)


def acceleration_map(model: PointMassModel) -> tuple[float, float]:
    """(α, β) of the acceleration a_k = α u_k + β v_k the vehicle must produce in step k (module doc):
    α = 1/m; β = −c for "zoh" (a(t) is largest at the step start), −η/Δt for "euler" (the mean)."""
    if model.discretisation == "zoh":
        return 1.0 / model.mass, -model.drag_per_s
    return 1.0 / model.mass, -model.eta / model.dt


def step_accelerations(model: PointMassModel, v0: Array, velocities: Array, controls: Array) -> Array:
    """a_k (T, 3) of a plan: its start velocity v0 (3,), velocities v_1..v_T and controls u_0..u_{T−1} (T, 3)."""
    alpha, beta = acceleration_map(model)
    v = np.vstack([np.asarray(v0, float)[None, :], np.asarray(velocities, float)[:-1]])
    return alpha * np.asarray(controls, float) + beta * v
