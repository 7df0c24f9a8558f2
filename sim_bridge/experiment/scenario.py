"""`trackjam experiment` reads the one scenario model (`sim_bridge.scenario.ScenarioIn`).

The same file flies in process, in SITL and under the standalone bridge; the in-process
runner needs a duration (``duration_steps``) and ignores `[bridge]` and `[sitl]`. The
mission part is the companions' own model (``ScenarioIn`` is a ``companion.mission.MissionIn``),
so the runner hands the step the drones fly the mission they would read.
"""
from __future__ import annotations

import json
import tomllib
from pathlib import Path

from companion.strict import ConfigError, NonNeg, Positive, Strict, load_toml
from sim_bridge.scenario import SCHEMA_VERSION, ScenarioIn, parse_scenario

__all__ = ["SCHEMA_VERSION", "ScenarioError", "ScenarioIn", "StrictModel", "NonNeg", "Positive", "apply_overrides",
           "load_scenario", "read_toml", "scenario_from_dict"]

#: a scenario or sweep file that cannot be used; the message names the file and the key
ScenarioError = ConfigError
StrictModel = Strict


def scenario_from_dict(raw: object, source: str | Path = "<scenario>") -> ScenarioIn:
    """Validate a parsed TOML/JSON mapping for an in-process run; raises ScenarioError naming the bad key."""
    sc = parse_scenario(raw, source)
    if sc.duration_steps is None:
        raise ScenarioError(f"{source}: duration_steps: required for an in-process experiment")
    return sc


def read_toml(path: str | Path) -> dict[str, object]:
    return load_toml(path)


def apply_overrides(raw: dict[str, object], overrides: list[str]) -> dict[str, object]:
    """Set dotted keys (`planner.weights.w2=0`) in a parsed scenario; values are TOML values.

    The result is validated like a file, so a misspelt key or value still fails naming it.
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
    """Read and validate a scenario file for an in-process run."""
    return scenario_from_dict(read_toml(path), path)
