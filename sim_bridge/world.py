"""The simulated world at step granularity, sans-I/O: the target (P1 + process noise), radar, ground truth.

The target flies P1 to its goal with the agents' own model (eq. target_dynamics):
x_{t+1} = Φ x_t + Γ u_t + w_t, w_t ~ N(0, Q), u_t the first control of P1 solved at
the true state. When P1 returns no usable plan the target coasts (u = 0) and the
world says so. With ``failsafe_jammed_s`` = K > 0 the target lands after K
consecutive jammed seconds (some agent within R of it) and stays landed. P1 keeps the
target's plan inside the area box (`area_lo`/`area_hi`, z: ground and ceiling), as the agents'
P3 keeps theirs.

Radar per agent (eq. measurement_model, sensing_model): y = h(x, s) + v, v ~ N(0, Σ)
when ‖x − s‖ ≤ R, else an explicit not-detected. Jamming and interference are
counted with the true sphere; only airborne agents radiate.
"""
from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion import defaults as D
from companion.core import radar
from companion.core.geometry import Cuboid
from companion.core.models import PointMassModel
from companion.core.planning.p1 import P1Problem, solve_p1

Array = NDArray[np.float64]
log = logging.getLogger(__name__)
LAND_SPEED_M_S = 2.0


@dataclass(frozen=True)
class TargetSpec:
    initial_state: Array
    goal: Array
    Q: Array  # (6, 6)
    v_max: float
    u_max: float
    smoothing: float
    horizon: int
    model: PointMassModel
    obstacles: Sequence[Cuboid] = ()
    failsafe_jammed_s: float = 0.0
    solver: str = D.BACKEND  # "bnb": exact structured P1 (companion.core.planning.p1_structured); or "scip"
    planner: str = "p1"  # or "none": u = 0
    mip_gap: float = D.TARGET_MIP_GAP  # exact
    area_lo: Array | None = None  # the area box of every planned position (ENU m); None: unbounded
    area_hi: Array | None = None


@dataclass(frozen=True)
class RadarReading:
    agent_id: int
    measurement: Array | None  # [ρ, θ, φ] or None when not detected


@dataclass(frozen=True)
class StepTruth:
    step: int
    target_state: Array
    target_landed: bool
    jamming: tuple[int, ...]
    interference: tuple[tuple[int, int], ...]
    jammed_seconds: float
    radar: tuple[RadarReading, ...]


class Target:
    """The malicious drone. `advance(dt)` moves it one step; P1 can be solved ahead with `plan_control`."""

    def __init__(self, spec: TargetSpec, rng: np.random.Generator) -> None:
        self.spec = spec
        self.state = np.asarray(spec.initial_state, dtype=float).copy()
        self.landed = False
        self.jammed_s = 0.0
        self.p1_failures = 0
        self._rng = rng

    def plan_control(self, state: Array) -> Array:
        """u_0 of P1 at `state`, in this process."""
        return self.take_control(plan_control(self.spec, state))

    def take_control(self, planned: tuple[Array, str]) -> Array:
        """Book-keep a result of :func:`plan_control` (run here or in a worker process)."""
        u, problem = planned
        if problem:
            log.warning("target P1 gave no plan (%s); coasting", problem)
            self.p1_failures += 1
        return u

    def advance(self, control: Array, jammed: bool) -> None:
        s = self.spec
        self.jammed_s = self.jammed_s + s.model.dt if jammed else 0.0
        if not self.landed and s.failsafe_jammed_s > 0 and self.jammed_s >= s.failsafe_jammed_s:
            self.landed = True
            log.info("target fail-safe: landing after %.0f s jammed", self.jammed_s)
        if self.landed:
            x = self.state.copy()
            x[3:5] = 0.0
            x[5] = -LAND_SPEED_M_S if x[2] > 0 else 0.0
            x[2] = max(0.0, x[2] + x[5] * s.model.dt)
            if x[2] == 0.0:
                x[5] = 0.0
            self.state = x
            return
        w = self._rng.multivariate_normal(np.zeros(6), s.Q)
        self.state = s.model.step(self.state, control) + w


def plan_control(spec: TargetSpec, state: Array) -> tuple[Array, str]:
    """(u_0 of P1 solved at `state`, "") or (0, why not). Pure and picklable: runs in a worker process,
    so a slow solve never stalls the bridge's event loop (the solver holds the GIL)."""
    s = spec
    if s.planner == "none":
        return np.zeros(3), ""
    result = solve_p1(P1Problem(s.model, s.horizon, s.v_max, s.u_max, s.smoothing, np.asarray(state, float),
                                np.asarray(s.goal, float), s.obstacles, area_lo=s.area_lo, area_hi=s.area_hi),
                       backend=s.solver, mip_gap=s.mip_gap)
    if not result.usable or result.controls is None:
        return np.zeros(3), f"{result.status}: {result.message}"
    return np.asarray(result.controls[0], dtype=float), ""


def jamming_and_interference(target_pos: Array, agent_pos: Mapping[int, Array], airborne: Mapping[int, bool],
                             radius: float) -> tuple[tuple[int, ...], tuple[tuple[int, int], ...]]:
    """Agents with the true target inside R; ordered pairs (i, j), i ≠ j, with agent i inside agent j's R."""
    ids = sorted(i for i in agent_pos if airborne.get(i, False))
    jam = tuple(i for i in ids if np.linalg.norm(agent_pos[i] - target_pos) <= radius)
    pairs = tuple((i, j) for i in ids for j in ids if i != j and np.linalg.norm(agent_pos[i] - agent_pos[j]) <= radius)
    return jam, pairs


def radar_readings(target_pos: Array, agent_pos: Mapping[int, Array], radius: float, Sigma: Array,
                   rngs: Mapping[int, np.random.Generator]) -> tuple[RadarReading, ...]:
    return tuple(RadarReading(i, radar.simulate(target_pos, agent_pos[i], radius, Sigma, rngs[i]))
                 for i in sorted(agent_pos))
