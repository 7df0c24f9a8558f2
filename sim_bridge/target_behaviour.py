"""What the simulated target does besides flying P1 to its goal: goal switch, evasive jinks, loiter.

Pure functions the in-process runner and the bridge both call around their P1 solve:

    goal = goal_at(behaviour, step, state, goal)          # the goal P1 is solved toward this step
    u = perturb_control(behaviour, control, u_max, rng)   # the force actually applied

The scenario's ``[target_behaviour]`` table (:class:`TargetBehaviourIn`, simulation only)
chooses the behaviour and says what the agents are told about the goal:

* ``kind = "p1"``          – the paper's target (default): nothing changes, no random draw;
* ``kind = "goal_switch"`` – from ``switch_step`` on the target flies to ``switch_goal_m``;
* ``kind = "evasive"``     – from ``start_step`` on, a random force uniform in the box
  [−u_max, u_max]³ is added to P1's each step and the sum clipped to the box;
* ``kind = "loiter"``      – from ``start_step`` on, the target circles ``loiter_centre_m`` at
  ``loiter_radius_m`` (P1 toward a point ``loiter_lead_rad`` ahead of it on the circle);
* ``goal_m``               – the simulated target's own goal when it differs from what the agents are
  told (``target.goal_m``, which may then be absent: an unknown goal, with ``target.goal_candidates_m``).

The fail-safe landing is the target table's own ``failsafe_jammed_steps``; both simulators land the
target the same way (`landing_control`, `on_ground`): within its own dynamics and force bound, braking
and descending at `LAND_DESCENT_M_S` (a multirotor's auto-land), with its process noise, until it
touches the floor of the area, where it stays.
"""
from __future__ import annotations

from typing import Annotated, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator

from companion.core.estimation.imm import LAND_DESCENT_M_S, feedback_control
from companion.core.models import PointMassModel

Array = NDArray[np.float64]
Finite = Annotated[float, Field(allow_inf_nan=False)]
Vec3 = Annotated[list[Finite], Field(min_length=3, max_length=3)]


class TargetBehaviourIn(BaseModel):
    """The ``[target_behaviour]`` table of a scenario."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    kind: Literal["p1", "goal_switch", "evasive", "loiter"] = "p1"
    start_step: Annotated[int, Field(ge=0)] = 0  # evasive, loiter: first step of the behaviour
    switch_step: Annotated[int, Field(ge=0)] = 0  # goal_switch: first step toward the new goal
    switch_goal_m: Vec3 | None = None
    loiter_centre_m: Vec3 | None = None
    loiter_radius_m: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 30.0
    loiter_lead_rad: Annotated[float, Field(gt=0, lt=np.pi, allow_inf_nan=False)] = 0.8
    goal_m: Vec3 | None = None  # the target's own goal; None: target.goal_m (what the agents are told)

    @model_validator(mode="after")
    def _needs(self) -> "TargetBehaviourIn":
        if self.kind == "goal_switch" and self.switch_goal_m is None:
            raise ValueError("switch_goal_m: required when kind = 'goal_switch'")
        if self.kind == "loiter" and self.loiter_centre_m is None:
            raise ValueError("loiter_centre_m: required when kind = 'loiter'")
        return self


def goal_at(b: TargetBehaviourIn, step: int, state: Array, goal: Array) -> Array:
    """The goal the target solves P1 toward at `step` from `state` (its own goal unless the behaviour says other)."""
    if b.kind == "goal_switch" and step >= b.switch_step:
        return np.asarray(b.switch_goal_m, float)
    if b.kind == "loiter" and step >= b.start_step:
        c = np.asarray(b.loiter_centre_m, float)
        d = np.asarray(state, float)[0:2] - c[0:2]
        angle = float(np.arctan2(d[1], d[0])) + b.loiter_lead_rad  # counter-clockwise
        return np.array([c[0] + b.loiter_radius_m * np.cos(angle), c[1] + b.loiter_radius_m * np.sin(angle), c[2]])
    return np.asarray(goal, float)


def perturb_control(b: TargetBehaviourIn, step: int, control: Array, u_max: float, rng: np.random.Generator) -> Array:
    """The force applied: P1's `control`, plus for an evasive target a uniform jink, clipped to ±u_max.

    Draws from `rng` only for an evasive target at or after its start step, so other
    scenarios keep their random streams.
    """
    u = np.asarray(control, float)
    if b.kind != "evasive" or step < b.start_step:
        return u
    return np.clip(u + rng.uniform(-u_max, u_max, size=3), -u_max, u_max)


def true_goal(b: TargetBehaviourIn, told: Array | None) -> Array:
    """The goal the simulated target flies to: ``[target_behaviour] goal_m``, else ``target.goal_m``."""
    g = b.goal_m if b.goal_m is not None else told
    if g is None:
        raise ValueError("target_behaviour.goal_m: the simulated target needs a goal when target.goal_m is absent")
    return np.asarray(g, float)


def landing_control(model: PointMassModel, state: Array, u_max: float) -> Array:
    """The fail-safe's force: within ±u_max, toward the velocity (0, 0, −LAND_DESCENT_M_S) (eq. target_dynamics).

    A point mass with the target's force bound cannot stop a 15 m/s flight in one step: it brakes over a few
    steps while it descends, as a multirotor's auto-land does; the agents' land hypothesis is the same law.
    """
    return feedback_control(model, np.asarray(state, float), np.array([0.0, 0.0, -LAND_DESCENT_M_S]), u_max)


def on_ground(previous: Array, state: Array, floor_z: float) -> Array:
    """A landing target's next state: `state`, or at rest on the floor once it reaches it (and from then on)."""
    prev = np.asarray(previous, float)
    if prev[2] <= floor_z + 1e-9 and not np.any(prev[3:6]):
        return prev.copy()
    x = np.asarray(state, float).copy()
    if x[2] <= floor_z:
        x[2] = floor_z
        x[3:6] = 0.0
    return x
