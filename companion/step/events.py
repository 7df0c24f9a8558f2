"""What goes into the step machine and what comes out (typed, frozen, no I/O).

Inputs carry `now`: seconds on the driver's wait clock (monotonic wall seconds in SITL, UNIX
time in the field, a fake clock in tests); the mission time comes with each `Tick`. Actions are what the driver must do:
publish a message, run a solve and hand back its result, fly an adopted plan, log a
finished step, wake the machine at a deadline.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from companion import schema
from companion.pipeline import SolveRequest

Array = NDArray[np.float64]

# ---------------------------------------------------------------- inputs


@dataclass(frozen=True)
class Tick:
    """Step `step` starts, at mission time `t`; `state_enu` is the vehicle's (6,) state or None if unknown."""

    step: int
    t: float
    now: float
    state_enu: Array | None


@dataclass(frozen=True)
class Received:
    """A decoded, schema-valid message from a peer or the bridge (`key`: where it came from, for logs)."""

    msg: schema.Estimate | schema.Plan | schema.SimRadar
    now: float
    key: str = ""


@dataclass(frozen=True)
class FieldScan:
    """A field radar's scan (`radar_source` zenoh/sapient); it is put in the mission frame with the pose of
    its measurement time when the step uses it."""

    scan: schema.RadarScan
    now: float


@dataclass(frozen=True)
class PoseSample:
    """The vehicle's pose (`companion.sensing.transform.Pose`: position, attitude, on the mission clock) from
    the autopilot's telemetry, for a field radar's scans."""

    pose: Any
    now: float


@dataclass(frozen=True)
class Joined:
    agent_id: int
    now: float


@dataclass(frozen=True)
class Left:
    agent_id: int
    now: float


@dataclass(frozen=True)
class Solved:
    """The answer to `Solve(request_id)`; `error` set when the solve raised (the worker died, a bad problem)."""

    request_id: int
    now: float
    result: Any = None
    error: str | None = None


@dataclass(frozen=True)
class Wake:
    """Time passed (the driver slept until a `WaitUntil` deadline)."""

    now: float


StepInput = Tick | Received | FieldScan | PoseSample | Joined | Left | Solved | Wake

# ---------------------------------------------------------------- actions


@dataclass(frozen=True)
class Publish:
    """Put `msg` on the agent's own key for its topic."""

    topic: Literal["estimate", "plan", "event"]
    msg: schema.Estimate | schema.Plan | schema.Event


@dataclass(frozen=True)
class Solve:
    """Run `pipeline.solve(request)` and answer `Solved(request_id, ...)`; the machine stops waiting at `deadline`."""

    request_id: int
    request: SolveRequest
    deadline: float


@dataclass(frozen=True)
class Adopt:
    """A new plan to fly (docs/architecture.md "One planning step", 7); `controls` of a fresh solve, None for shifted and hold plans."""

    step: int
    plan: schema.Plan
    controls: Array | None
    start_state_enu: Array | None = None  # the state [p, v] the plan was made from, at its step start


@dataclass(frozen=True)
class StepDone:
    """Step `step` is over: `record` is its line of the step log (None before the mission starts)."""

    step: int
    duration_s: float
    record: dict[str, Any] | None = None


@dataclass(frozen=True)
class WaitUntil:
    """Wake the machine (`Wake`) at `deadline` unless another input comes first."""

    deadline: float


@dataclass(frozen=True)
class Dropped:
    """An input refused by admission (counted in `StepMachine.dropped`; the shell logs it)."""

    reason: str
    key: str = ""


Action = Publish | Solve | Adopt | StepDone | WaitUntil | Dropped


@dataclass
class Outbox:
    """Actions of one input, in order."""

    actions: list[Action] = field(default_factory=list)

    def add(self, a: Action) -> None:
        self.actions.append(a)
