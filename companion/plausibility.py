"""Receiver-side checks on schema-valid input that would still harm the planner (pure; no I/O).

The schema (`companion.schema`) guarantees types, shapes and finite numbers. A finite number
can still be absurd: a peer plan at 1e300 m gives the big-M rows of eq. P3 no usable M, a
covariance with negative eigenvalues breaks the covariance-intersection inverse (eq.
fusion1–fusion2), a goal outside the area sends the team away. Each check returns the reason
to drop the input (for the drop counter's log), or None when it is usable.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from companion import schema

#: how far outside the area a peer may plausibly be, and how much faster than the speed limit (m, ×)
AREA_SLACK_M = 1000.0
SPEED_SLACK = 5.0
#: largest plausible covariance entry (m², (m/s)²)
MAX_VARIANCE = 1.0e8
#: peer messages more than this many steps ahead of our clock are refused (they would be kept forever)
MAX_STEPS_AHEAD = 10
#: largest accepted P3 weight (eq. mi)
MAX_WEIGHT = 1.0e4


@dataclass(frozen=True)
class Bounds:
    """The mission's area (ENU, m) and the agents' speed limit, with the slack above.

    The checks run on every peer message (~20 a step) on a few numbers each, so they loop in plain Python
    floats rather than build arrays: the same IEEE comparisons, sums and square roots as numpy's."""

    area_min_enu_m: tuple[float, float, float]
    area_max_enu_m: tuple[float, float, float]
    v_max_m_s: float

    def _inside(self, points: np.ndarray | Sequence[Sequence[float]], slack: float) -> bool:
        rows = points.tolist() if isinstance(points, np.ndarray) else points
        (l0, l1, l2), (h0, h1, h2) = self.area_min_enu_m, self.area_max_enu_m
        l0, l1, l2, h0, h1, h2 = (float(l0) - slack, float(l1) - slack, float(l2) - slack,
                                  float(h0) + slack, float(h1) + slack, float(h2) + slack)
        for x, y, z in rows:
            x, y, z = float(x), float(y), float(z)
            if not (l0 <= x <= h0 and l1 <= y <= h1 and l2 <= z <= h2):
                return False
        return True

    def _speed_ok(self, velocities: np.ndarray | Sequence[float] | Sequence[Sequence[float]]) -> bool:
        rows = velocities.tolist() if isinstance(velocities, np.ndarray) else velocities
        if rows and not isinstance(rows[0], (list, tuple)):
            rows = [rows]
        limit = SPEED_SLACK * self.v_max_m_s
        for x, y, z in rows:
            x, y, z = float(x), float(y), float(z)
            if not math.sqrt(x * x + y * y + z * z) <= limit:  # numpy's norm: ((x² + y²) + z²), rounded root
                return False
        return True


def step_window(step: int, current_step: int | None) -> str | None:
    """A peer message's step must not run far ahead of our own clock."""
    if current_step is not None and step > current_step + MAX_STEPS_AHEAD:
        return f"future step {step} (clock at {current_step})"
    return None


_JITTER = 1e-9 * np.eye(6)


def estimate_problem(msg: schema.Estimate, bounds: Bounds) -> str | None:
    if not bounds._inside((msg.mean_enu[0:3],), AREA_SLACK_M):
        return "implausible estimate: position far outside the area"
    if max(abs(float(v)) for row in msg.covariance_enu for v in row) > MAX_VARIANCE:
        return "implausible estimate: covariance entry too large"
    try:
        np.linalg.cholesky(np.asarray(msg.covariance_enu, float) + _JITTER)
    except np.linalg.LinAlgError:
        return "implausible estimate: covariance not positive definite"
    return None


def plan_problem(msg: schema.Plan, bounds: Bounds) -> str | None:
    if not bounds._inside(msg.positions_enu, AREA_SLACK_M):
        return "implausible plan: positions far outside the area"
    if not bounds._speed_ok(msg.velocities_enu):
        return "implausible plan: velocities above the speed limit"
    return None


def goal_problem(goal_enu: Sequence[float], bounds: Bounds) -> str | None:
    if not bounds._inside(np.asarray(goal_enu, float)[None, :], 0.0):
        return "goal outside the mission area"
    return None


def weights_problem(w: schema.WeightsMsg) -> str | None:
    if max(w.w1, w.w2, w.w3) > MAX_WEIGHT:
        return f"weights above {MAX_WEIGHT:g}"
    return None
