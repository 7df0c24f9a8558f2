"""Scenario files (TOML): one mission, parsed once, validated strictly.

The same file is meant for the in-process experiment runner and for the SITL
harness: mission name, optional geodetic origin of the ENU mission frame,
agents with ids and start states, the target (μ0, P0, goal, fail-safe K),
obstacles as min/max corners, Δt, T, weights, radar R/Σ, particles, seed and
duration. Every model is frozen with `extra="forbid"`, so a misspelt key fails
at load and the error names it (`planner.weights.w4: Extra inputs ...`).
Defaults are the paper's Simulation Setup; values with no paper value
(the agents, μ0, the goal, the seed, the duration) are required.
"""
from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import Field, ValidationError, model_validator

from companion.core.geometry import Cuboid
from companion.core.models import PointMassModel
from companion.core.planning.p3 import Weights
from companion import mission as _mission
from companion.instances import format_validation_error
from sim_bridge.target_behaviour import TargetBehaviourIn

SCHEMA_VERSION = 1

Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNeg = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Vec3 = Annotated[list[Finite], Field(min_length=3, max_length=3)]
Vec6 = Annotated[list[Finite], Field(min_length=6, max_length=6)]


class ScenarioError(ValueError):
    """A scenario or sweep file that cannot be used; the message names the file and the key."""


# The mission tables are the companions' own models (companion.mission): a scenario is a
# mission file plus the simulation keys, so the same file flies in process and in SITL.
StrictModel = _mission.Strict
OriginIn = _mission.OriginIn
AreaIn = _mission.AreaIn
VehicleIn = _mission.VehicleIn
RadarIn = _mission.RadarIn
WeightsIn = _mission.WeightsIn
PlannerIn = _mission.PlannerIn
EstimationIn = _mission.EstimationIn
ObstacleIn = _mission.ObstacleIn


class AgentIn(StrictModel):
    id: Annotated[int, Field(ge=1)]
    position_m: Vec3
    velocity_m_s: Vec3 = [0.0, 0.0, 0.0]


class TargetIn(_mission.TargetIn):
    """The mission's target table with a required goal: the simulated target flies P1 to it."""

    goal_m: Vec3  # centroid G_o of the goal region


class ScenarioIn(StrictModel):
    schema_version: Literal[1]
    mission: Annotated[str, Field(pattern=r"^[A-Za-z0-9_\-]+$", min_length=1, max_length=64)]
    description: str = ""
    seed: Annotated[int, Field(ge=0)]
    duration_steps: Annotated[int, Field(ge=1, le=10_000)]
    dt_s: Positive = 1.0
    origin: OriginIn | None = None
    area: AreaIn = AreaIn()
    agent_vehicle: VehicleIn = VehicleIn(v_max_m_s=20.0, u_max_n=25.0)
    agents: Annotated[list[AgentIn], Field(min_length=1)]
    target: TargetIn
    radar: RadarIn = RadarIn()
    planner: PlannerIn = PlannerIn()
    estimation: EstimationIn = EstimationIn()
    obstacles: list[ObstacleIn] = []
    target_behaviour: TargetBehaviourIn = TargetBehaviourIn()  # simulation only (sim_bridge.target_behaviour)

    @model_validator(mode="after")
    def _ids(self) -> "ScenarioIn":
        ids = [a.id for a in self.agents]
        if sorted(ids) != list(range(1, len(ids) + 1)):
            raise ValueError(f"agents: ids must be 1..N without gaps or repeats, got {ids}")
        return self

    # --- typed views for the runner -------------------------------------------------
    def agent_model(self) -> PointMassModel:
        return PointMassModel(self.dt_s, self.agent_vehicle.eta, self.agent_vehicle.mass_kg)

    def target_model(self) -> PointMassModel:
        return PointMassModel(self.dt_s, self.target.vehicle.eta, self.target.vehicle.mass_kg)

    def weights(self) -> Weights:
        w = self.planner.weights
        return Weights(w.w1, w.w2, w.w3)

    def obstacle_cuboids(self) -> list[Cuboid]:
        return [Cuboid(tuple(o.min), tuple(o.max)) for o in self.obstacles]  # type: ignore[arg-type]

    def agent_states(self) -> np.ndarray:
        """(N, 6) start states in id order."""
        ordered = sorted(self.agents, key=lambda a: a.id)
        return np.array([a.position_m + a.velocity_m_s for a in ordered], dtype=float)


#: Tables only `trackjam sitl` reads (its processes and the companions' safety supervisor): the in-process
#: runner has neither, so one scenario file serves both and their results can be compared on the same seed.
SITL_ONLY_TABLES = ("sitl", "safety")


def scenario_from_dict(raw: object, source: str = "<scenario>") -> ScenarioIn:
    """Validate a parsed TOML/JSON mapping; raises ScenarioError naming the bad key."""
    if isinstance(raw, dict):
        raw = {k: v for k, v in raw.items() if k not in SITL_ONLY_TABLES}
    try:
        return ScenarioIn.model_validate(raw)
    except ValidationError as exc:
        raise ScenarioError(f"{source}: {format_validation_error(exc)}") from exc


def read_toml(path: str | Path) -> dict[str, object]:
    p = Path(path)
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except OSError as exc:
        raise ScenarioError(f"{p}: cannot read: {exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{p}: not valid TOML: {exc}") from exc


def apply_overrides(raw: dict[str, object], overrides: list[str]) -> dict[str, object]:
    """Set dotted keys (`planner.weights.w2=0`) in a parsed scenario; values are TOML values.

    The result is validated like a file, so a misspelt key still fails naming it.
    """
    out = json.loads(json.dumps(raw))
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise ScenarioError(f"--set {item!r}: expected KEY=VALUE")
        try:
            value = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError:
            value = text  # a bare word is taken as a string
        node = out
        parts = key.split(".")
        for part in parts[:-1]:
            nxt = node.setdefault(part, {})
            if not isinstance(nxt, dict):
                raise ScenarioError(f"--set {item!r}: {part} is not a table")
            node = nxt
        node[parts[-1]] = value
    return out


def load_scenario(path: str | Path) -> ScenarioIn:
    """Read and validate a scenario file; nothing runs half-configured."""
    return scenario_from_dict(read_toml(path), str(path))
