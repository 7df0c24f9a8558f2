"""The `trackjam plan` instance file: one P3 problem as JSON (mission ENU frame, SI units).

The schema is `companion.instance_schema.P3InstanceIn` (pydantic, re-exported here with the other
models). `problem_from_json` first checks the plain JSON by hand — exactly the values the schema
accepts, a subset of its coercions (numbers as JSON numbers, no booleans) — and builds the problem
without importing pydantic, which `trackjam plan` would otherwise spend most of its start-up on;
anything else goes through the schema, so a bad field is still reported by its name
(e.g. `weights.w2`).
"""
from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING, Any

import numpy as np

from companion import defaults as D
from companion.core.geometry import Cuboid
from companion.core.models import PointMassModel
from companion.core.planning.p3 import P3Problem, Weights

if TYPE_CHECKING:
    from companion.instance_schema import EnvelopeIn, ObstacleIn, P3InstanceIn, WeightsIn, format_validation_error

__all__ = ["WeightsIn", "ObstacleIn", "EnvelopeIn", "P3InstanceIn", "InstanceError", "problem_from_json", "problem_to_instance",
           "format_validation_error"]

_SCHEMA_NAMES = ("WeightsIn", "ObstacleIn", "EnvelopeIn", "P3InstanceIn", "format_validation_error")
#: the keys the fast path checks; any other (the hard constraints, the envelope, the tie-break, ...) goes
#: through the schema
_KEYS = {"horizon", "dt", "eta", "mass", "v_max", "u_max", "radius", "weights", "agent_state", "goal",
         "target_prediction", "peer_plans", "obstacles", "interference_polytope"}
_POSITIVE = {"dt": D.DT_S, "mass": D.MASS_KG, "v_max": D.AGENT_V_MAX_M_S, "u_max": D.AGENT_U_MAX_N,
             "radius": D.RADAR_RANGE_M}
_MAX_HORIZON = 50


def __getattr__(name: str) -> Any:
    """The pydantic models, imported on first use (PEP 562)."""
    if name in _SCHEMA_NAMES:
        from companion import instance_schema

        return getattr(instance_schema, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


class InstanceError(ValueError):
    """The instance does not validate; the message names the field."""


def _num(x: object) -> bool:
    return type(x) in (int, float) and math.isfinite(x)  # type: ignore[arg-type]


def _vec(x: object, n: int) -> bool:
    return type(x) is list and len(x) == n and all(_num(v) for v in x)


def _rows(x: object, n: int) -> bool:
    return type(x) is list and len(x) == n and all(_vec(r, 3) for r in x)


def _fast(raw: object) -> P3Problem | None:
    """The problem when `raw` is plainly valid (every check of the schema, done by hand), else None."""
    if type(raw) is not dict or not set(raw) <= _KEYS:
        return None
    T = raw.get("horizon")
    if type(T) is not int or not 1 <= T <= _MAX_HORIZON:
        return None
    vals = {k: raw.get(k, d) for k, d in _POSITIVE.items()}
    if not all(_num(v) and v > 0 for v in vals.values()):
        return None
    eta = raw.get("eta", D.ETA)
    w = raw.get("weights", {})
    if not (_num(eta) and 0 <= eta < 1) or type(w) is not dict or not set(w) <= {"w1", "w2", "w3"}:
        return None
    weights = {k: w.get(k, D.WEIGHT) for k in ("w1", "w2", "w3")}
    if not all(_num(v) and v >= 0 for v in weights.values()):
        return None
    if not (_vec(raw.get("agent_state"), 6) and _vec(raw.get("goal"), 3) and _rows(raw.get("target_prediction"), T)):
        return None
    peers = raw.get("peer_plans", {})
    if type(peers) is not dict or not all(type(k) is str and k.isdigit() and int(k) >= 1 and _rows(v, T)
                                          for k, v in peers.items()):
        return None
    obstacles = raw.get("obstacles", [])
    if type(obstacles) is not list or not all(
            type(o) is dict and set(o) == {"min", "max"} and _vec(o["min"], 3) and _vec(o["max"], 3)
            and all(h > lo for lo, h in zip(o["min"], o["max"])) for o in obstacles):
        return None
    polytope = raw.get("interference_polytope", "inscribed")
    if polytope not in ("inscribed", "circumscribed"):
        return None
    return P3Problem(
        model=PointMassModel(float(vals["dt"]), float(eta), float(vals["mass"])), horizon=T,
        v_max=float(vals["v_max"]), u_max=float(vals["u_max"]), radius=float(vals["radius"]),
        weights=Weights(*(float(weights[k]) for k in ("w1", "w2", "w3"))),
        agent_state=np.array(raw["agent_state"], float), goal=np.array(raw["goal"], float),
        target_prediction=np.array(raw["target_prediction"], float),
        peer_plans={int(k): np.array(v, float) for k, v in peers.items()},
        obstacles=[Cuboid(tuple(map(float, o["min"])), tuple(map(float, o["max"]))) for o in obstacles],  # type: ignore[arg-type]
        interference_polytope=polytope,
    )


def problem_from_json(raw: object) -> P3Problem:
    """The P3 problem of a parsed instance file; InstanceError (one line, naming the field) if invalid."""
    problem = _fast(raw)
    if problem is not None:
        return problem
    from pydantic import ValidationError

    from companion.instance_schema import P3InstanceIn, format_validation_error

    try:
        return P3InstanceIn.model_validate(raw).to_problem()
    except ValidationError as exc:
        raise InstanceError(format_validation_error(exc)) from exc


def problem_to_instance(problem: P3Problem) -> dict[str, object]:
    """The JSON form of a P3Problem, every field written (inverse of P3InstanceIn.to_problem:
    `problem_from_json(problem_to_instance(p))` is `p`)."""
    env = problem.envelope
    lo, hi = problem.area_lo, problem.area_hi
    return {
        "horizon": problem.horizon, "dt": problem.model.dt, "eta": problem.model.eta, "mass": problem.model.mass,
        "v_max": problem.v_max, "u_max": problem.u_max, "radius": problem.radius,
        "weights": {"w1": problem.weights.w1, "w2": problem.weights.w2, "w3": problem.weights.w3},
        "agent_state": np.asarray(problem.agent_state).tolist(), "goal": np.asarray(problem.goal).tolist(),
        "target_prediction": np.asarray(problem.target_prediction).tolist(),
        "peer_plans": {str(k): np.asarray(v).tolist() for k, v in problem.peer_plans.items()},
        "obstacles": [{"min": list(o.min_corner), "max": list(o.max_corner)} for o in problem.obstacles],
        "interference_polytope": problem.interference_polytope,
        "discretisation": problem.model.discretisation, "margin": problem.margin,
        "area_lo": None if lo is None else np.asarray(lo, float).tolist(),
        "area_hi": None if hi is None else np.asarray(hi, float).tolist(),
        "min_separation_m": problem.min_separation_m, "obstacle_inflation_m": problem.obstacle_inflation_m,
        "obstacle_segments": problem.obstacle_segments, "relax_m": problem.relax_m, "tie_break": problem.tie_break,
        "envelope": None if env is None else dataclasses.asdict(env),
    }
