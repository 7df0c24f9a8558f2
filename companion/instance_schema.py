"""The pydantic schema of the `trackjam plan` instance file (`companion.instances` re-exports it).

Validated strictly; a bad field is reported by its name (e.g. `weights.w2`). Kept apart so the
`trackjam plan` fast path (`companion.instances.problem_from_json`) never imports pydantic.
"""
from __future__ import annotations

from typing import Annotated, Literal

import numpy as np
from pydantic import Field, field_validator, model_validator

from companion import defaults as D
from companion.core.geometry import Cuboid
from companion.core.models import PointMassModel
from companion.core.planning.p3 import P3Problem, Weights
from companion.strict import NonNeg, Positive, Strict, Vec3, Vec6, format_validation_error

__all__ = ["WeightsIn", "ObstacleIn", "P3InstanceIn", "format_validation_error"]


class WeightsIn(Strict):
    w1: NonNeg = D.WEIGHT
    w2: NonNeg = D.WEIGHT
    w3: NonNeg = D.WEIGHT


class ObstacleIn(Strict):
    min: Vec3
    max: Vec3

    @model_validator(mode="after")
    def _ordered(self) -> "ObstacleIn":
        if not all(h > l for l, h in zip(self.min, self.max)):
            raise ValueError("every max coordinate must exceed the min coordinate")
        return self


class P3InstanceIn(Strict):
    horizon: Annotated[int, Field(ge=1, le=50)]
    dt: Positive = D.DT_S
    eta: Annotated[float, Field(ge=0, lt=1)] = D.ETA
    mass: Positive = D.MASS_KG
    v_max: Positive = D.AGENT_V_MAX_M_S
    u_max: Positive = D.AGENT_U_MAX_N
    radius: Positive = D.RADAR_RANGE_M
    weights: WeightsIn = WeightsIn()
    agent_state: Vec6
    goal: Vec3
    target_prediction: list[Vec3]
    peer_plans: dict[str, list[Vec3]] = {}
    obstacles: list[ObstacleIn] = []
    interference_polytope: Literal["inscribed", "circumscribed"] = "inscribed"

    @field_validator("peer_plans")
    @classmethod
    def _peer_ids(cls, v: dict[str, list[list[float]]]) -> dict[str, list[list[float]]]:
        for k in v:
            if not k.isdigit() or int(k) < 1:
                raise ValueError(f"peer id {k!r} must be a positive integer")
        return v

    @model_validator(mode="after")
    def _lengths(self) -> "P3InstanceIn":
        if len(self.target_prediction) != self.horizon:
            raise ValueError(f"target_prediction has {len(self.target_prediction)} rows, horizon is {self.horizon}")
        for k, plan in self.peer_plans.items():
            if len(plan) != self.horizon:
                raise ValueError(f"peer_plans.{k} has {len(plan)} rows, horizon is {self.horizon}")
        return self

    def to_problem(self) -> P3Problem:
        return P3Problem(
            model=PointMassModel(self.dt, self.eta, self.mass),
            horizon=self.horizon,
            v_max=self.v_max,
            u_max=self.u_max,
            radius=self.radius,
            weights=Weights(self.weights.w1, self.weights.w2, self.weights.w3),
            agent_state=np.array(self.agent_state),
            goal=np.array(self.goal),
            target_prediction=np.array(self.target_prediction),
            peer_plans={int(k): np.array(v) for k, v in self.peer_plans.items()},
            obstacles=[Cuboid(tuple(o.min), tuple(o.max)) for o in self.obstacles],  # type: ignore[arg-type]
            interference_polytope=self.interference_polytope,
        )
