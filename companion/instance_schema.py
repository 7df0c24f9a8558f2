"""The pydantic schema of the `trackjam plan` instance file (`companion.instances` re-exports it).

Validated strictly; a bad field is reported by its name (e.g. `weights.w2`). Kept apart so the
`trackjam plan` fast path (`companion.instances.problem_from_json`) never imports pydantic.
"""
from __future__ import annotations

import dataclasses
from typing import Annotated, Literal

import numpy as np
from pydantic import Field, StrictBool, field_validator, model_validator

from companion import defaults as D
from companion.core.geometry import Cuboid
from companion.core.models import Discretisation, PointMassModel
from companion.core.planning.envelope import SIDES, Envelope
from companion.core.planning.p3 import P3Problem, Weights
from companion.strict import NonNeg, Positive, Strict, Vec3, Vec6, format_validation_error

__all__ = ["WeightsIn", "ObstacleIn", "EnvelopeIn", "P3InstanceIn", "format_validation_error"]

#: P3Problem's and PointMassModel's own defaults: an absent key means what the dataclass means
_P3 = {f.name: f.default for f in dataclasses.fields(P3Problem) if f.default is not dataclasses.MISSING}
_MODEL = {f.name: f.default for f in dataclasses.fields(PointMassModel) if f.default is not dataclasses.MISSING}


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


class EnvelopeIn(Strict):
    """`companion.core.planning.envelope.Envelope`: the airframe's speed and acceleration limits."""

    v_max_h: Positive
    v_max_up: Positive
    v_max_down: Positive
    a_max: Positive
    sides: int = D.AIRFRAME_ENVELOPE_SIDES
    a_z_share: Annotated[float, Field(gt=0, lt=1)] = D.AIRFRAME_ENVELOPE_A_Z_SHARE

    @field_validator("sides")
    @classmethod
    def _sides(cls, v: int) -> int:
        if v not in SIDES:
            raise ValueError(f"must be one of {SIDES}")
        return v

    @classmethod
    def of(cls, e: Envelope) -> "EnvelopeIn":
        return cls(**dataclasses.asdict(e))

    def to_envelope(self) -> Envelope:
        return Envelope(self.v_max_h, self.v_max_up, self.v_max_down, self.a_max, self.sides, self.a_z_share)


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
    interference_polytope: Literal["inscribed", "circumscribed"] = _P3["interference_polytope"]
    discretisation: Discretisation = _MODEL["discretisation"]
    margin: Positive = _P3["margin"]
    area_lo: Vec3 | None = _P3["area_lo"]
    area_hi: Vec3 | None = _P3["area_hi"]
    min_separation_m: NonNeg = _P3["min_separation_m"]
    obstacle_inflation_m: NonNeg = _P3["obstacle_inflation_m"]
    obstacle_segments: StrictBool = _P3["obstacle_segments"]
    relax_m: NonNeg = _P3["relax_m"]
    tie_break: NonNeg = _P3["tie_break"]
    #: absent: P3Problem's DEFAULT_ENVELOPE; null: none (the paper's boxes only)
    envelope: EnvelopeIn | None = EnvelopeIn.of(_P3["envelope"])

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
        if (self.area_lo is None) != (self.area_hi is None):
            raise ValueError("area_lo and area_hi must be given together")
        if self.area_lo is not None and not all(h > lo for lo, h in zip(self.area_lo, self.area_hi)):  # type: ignore[arg-type]
            raise ValueError("every area_hi coordinate must exceed the area_lo coordinate")
        return self

    def to_problem(self) -> P3Problem:
        return P3Problem(
            model=PointMassModel(self.dt, self.eta, self.mass, self.discretisation),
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
            margin=self.margin,
            area_lo=None if self.area_lo is None else np.array(self.area_lo, float),
            area_hi=None if self.area_hi is None else np.array(self.area_hi, float),
            min_separation_m=self.min_separation_m, obstacle_inflation_m=self.obstacle_inflation_m,
            obstacle_segments=self.obstacle_segments, relax_m=self.relax_m, tie_break=self.tie_break,
            envelope=None if self.envelope is None else self.envelope.to_envelope(),
        )
