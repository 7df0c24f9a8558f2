"""The plan's continuous-time profile: the reference the tracker flies (docs/architecture.md "One planning step", 7).

A plan adopted at step start t gives the agent's positions and velocities at the
step boundaries t + kΔt, k = 1..T (eq. agent_dynamics, s_{t+k|t}); the state the
plan was made from is the knot at k = 0. Between knots:

- with the agent model's exact discretisation ("zoh", `companion.core.models`), the model's own
  continuous motion under the step's force (recovered from the velocity row), so positions,
  velocities and accelerations are the plan's at every instant and meet every knot;
- without a model or with "euler" (whose positions move with the velocity one step late, so no
  continuous motion meets both rows), the cubic Hermite curve through both ends' positions and
  velocities, which meets every planned position at its boundary time.

Before the first knot the profile extends backward at the start velocity, after the last at the
last velocity.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.core.models import PointMassModel

Array = NDArray[np.float64]


@dataclass(frozen=True)
class PlanProfile:
    """Knots (T+1, 3) at times t0 + kΔt; `positions[0]`, `velocities[0]` are the state the plan starts from."""

    t0: float
    dt_s: float
    positions: Array
    velocities: Array
    #: the agent model the plan was made with: its continuous motion between the knots when "zoh"
    model: PointMassModel | None = None

    @property
    def exact(self) -> bool:
        """The profile is the model's continuous motion (not a cubic through the knots)."""
        return self.model is not None and self.model.discretisation == "zoh"

    @staticmethod
    def from_plan(t_plan: float, dt_s: float, start_state: Array, positions: Array, velocities: Array,
                  model: PointMassModel | None = None) -> "PlanProfile":
        """A plan's profile: `start_state` (6,) [p, v] at `t_plan`, planned `positions`/`velocities` (T, 3) after it."""
        s = np.asarray(start_state, float)
        p = np.asarray(positions, float)
        v = np.asarray(velocities, float)
        if s.shape != (6,):
            raise ValueError(f"start_state must have shape (6,), got {s.shape}")
        if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 1 or v.shape != p.shape:
            raise ValueError(f"plan positions and velocities must both have shape (T, 3), got {p.shape} and {v.shape}")
        if not (np.all(np.isfinite(s)) and np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
            raise ValueError("plan has non-finite values")
        if not (np.isfinite(t_plan) and dt_s > 0 and np.isfinite(dt_s)):
            raise ValueError(f"t_plan must be finite and dt_s positive, got {t_plan}, {dt_s}")
        if model is not None and abs(model.dt - dt_s) > 1e-9 * dt_s:
            raise ValueError(f"the agent model's dt {model.dt} s is not the plan's {dt_s} s")
        return PlanProfile(float(t_plan), float(dt_s), np.vstack([s[0:3], p]), np.vstack([s[3:6], v]), model)

    def controls(self) -> Array:
        """The plan's forces u_0..u_{T−1} (T, 3), from its velocity row (needs a model)."""
        if self.model is None:
            raise ValueError("a profile without a model has no controls")
        return self.model.controls_of(self.velocities[0], self.velocities[1:])

    def rebased(self, k: int, state: Array) -> "PlanProfile":
        """The plan still flown after its boundary k, restarted from the vehicle's measured `state` there.

        The next plan will start from that state. With a "zoh" model the rest of this plan's forces are
        rolled on from it (past the horizon: the force that holds the velocity). Otherwise the Euler
        model puts the first position at p + Δt v (eq. agent_dynamics: position moves with the current
        velocity) and the later knots roll on with this plan's remaining velocities (as `slots.predicted_plan`).
        """
        s = np.asarray(state, float)
        if self.exact:
            m = self.model
            assert m is not None
            u = self.controls()[k:] if k < self.horizon else (1.0 - m.phi) / m.gamma * s[None, 3:6]
            roll = m.rollout(s, u)
            return PlanProfile(self.t0 + k * self.dt_s, self.dt_s, np.vstack([s[0:3], roll[:, 0:3]]),
                               np.vstack([s[3:6], roll[:, 3:6]]), m)
        vs = self.velocities[k + 1:] if k < self.horizon else self.velocities[-1:]
        ps = s[0:3] + self.dt_s * np.cumsum(np.vstack([s[3:6], vs[:-1]]), axis=0)
        return PlanProfile(self.t0 + k * self.dt_s, self.dt_s, np.vstack([s[0:3], ps]), np.vstack([s[3:6], vs]),
                           self.model)

    @property
    def horizon(self) -> int:
        return self.positions.shape[0] - 1

    def knot_times(self) -> Array:
        return self.t0 + self.dt_s * np.arange(self.horizon + 1)

    def sample(self, times: Array) -> tuple[Array, Array]:
        """Positions and velocities (n, 3) of the profile at `times` (n,)."""
        pos, vel, _ = self.sample_full(times)
        return pos, vel

    def sample_full(self, times: Array) -> tuple[Array, Array, Array | None]:
        """Positions, velocities and (for an exact profile, else None) accelerations (n, 3) at `times` (n,)."""
        t = np.atleast_1d(np.asarray(times, float))
        if self.exact and self.horizon > 0:
            m = self.model
            assert m is not None
            k = np.clip(np.floor((t - self.t0) / self.dt_s + 1e-12).astype(int), 0, self.horizon - 1)
            s = np.clip(t - (self.t0 + k * self.dt_s), 0.0, self.dt_s)
            x = np.hstack([self.positions[k], self.velocities[k]])
            pos, vel, acc = m.within_step(x, self.controls()[k], s)
            before, after = (t < self.t0)[:, None], (t > self.knot_times()[-1])[:, None]
            pos = np.where(before, self.positions[0] + (t - self.t0)[:, None] * self.velocities[0], pos)
            vel = np.where(before, self.velocities[0], vel)
            pos = np.where(after, self.positions[-1] + (t - self.knot_times()[-1])[:, None] * self.velocities[-1], pos)
            vel = np.where(after, self.velocities[-1], vel)
            acc = np.where(before | after, 0.0, acc)
            return pos, vel, acc
        pos, vel = self._hermite(t)
        return pos, vel, None

    def _hermite(self, t: Array) -> tuple[Array, Array]:
        h = self.dt_s
        s = (t - self.t0) / h
        k = np.clip(np.floor(s).astype(int), 0, self.horizon - 1) if self.horizon > 0 else np.zeros(t.shape, int)
        if self.horizon == 0:
            p0, v0 = self.positions[0], self.velocities[0]
            return p0 + (t - self.t0)[:, None] * v0, np.tile(v0, (t.size, 1))
        u = (s - k)[:, None]
        p0, p1 = self.positions[k], self.positions[k + 1]
        v0, v1 = self.velocities[k] * h, self.velocities[k + 1] * h
        uc = np.clip(u, 0.0, 1.0)
        # cubic Hermite basis and its derivative
        h00, h10, h01, h11 = 2 * uc**3 - 3 * uc**2 + 1, uc**3 - 2 * uc**2 + uc, -2 * uc**3 + 3 * uc**2, uc**3 - uc**2
        d00, d10, d01, d11 = 6 * uc**2 - 6 * uc, 3 * uc**2 - 4 * uc + 1, -6 * uc**2 + 6 * uc, 3 * uc**2 - 2 * uc
        pos = h00 * p0 + h10 * v0 + h01 * p1 + h11 * v1
        vel = (d00 * p0 + d10 * v0 + d01 * p1 + d11 * v1) / h
        # outside the knots: straight on at the end velocity
        before, after = (t < self.t0)[:, None], (t > self.knot_times()[-1])[:, None]
        pos = np.where(before, self.positions[0] + (t - self.t0)[:, None] * self.velocities[0], pos)
        vel = np.where(before, self.velocities[0], vel)
        pos = np.where(after, self.positions[-1] + (t - self.knot_times()[-1])[:, None] * self.velocities[-1], pos)
        vel = np.where(after, self.velocities[-1], vel)
        return pos, vel


def follow_error(t_plan: float, dt_s: float, positions: Array, t: float, position_enu_m: Array) -> float | None:
    """‖p − p_plan(t)‖ of a plan made at `t_plan` (`positions` (T, 3) at t_plan + kΔt, k = 1..T) when `t` is one
    of its boundaries, else None: the plan-following error at a step boundary, with or without the tracker."""
    k = round((t - t_plan) / dt_s)
    if k < 1 or k > len(positions) or abs(t_plan + k * dt_s - t) > 0.25 * dt_s:
        return None
    return float(np.linalg.norm(np.asarray(position_enu_m, float) - np.asarray(positions, float)[k - 1]))
