"""The result object every planner returns (never a bare array)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


@dataclass(frozen=True, kw_only=True)
class PlanResult:
    """A verified plan over the horizon (rows are steps t+1..t+T), or a status saying why there is none.

    Status: "optimal", "time_limit" (best incumbent within the budget), "recovery" (the hard
    constraints leave no plan; this is the plan that violates them least, see `recovery`),
    "infeasible" or "error" (no plan). `usable` is True only when a plan passed verification;
    `positions` etc. are None otherwise. `detections` and `interference` are counted from the
    geometry of the returned plan, not read from the solver's choices. Build failures with
    `PlanResult.failed`.
    """

    status: str
    objective: float | None = None
    positions: Array | None = None
    velocities: Array | None = None
    controls: Array | None = None
    detections: NDArray[np.int_] | None = None
    interference: NDArray[np.int_] | None = None
    solve_time_s: float
    gap: float | None = None
    backend: str
    message: str = ""
    n_binaries: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def failed(cls, status: str, message: str, *, backend: str, solve_time_s: float, gap: float | None = None,
               objective: float | None = None, n_binaries: int = 0) -> PlanResult:
        """No plan: `status` says why ("infeasible", "time_limit" without incumbent, "error")."""
        return cls(status=status, message=message, backend=backend, solve_time_s=solve_time_s, gap=gap,
                   objective=objective, n_binaries=n_binaries)

    @property
    def usable(self) -> bool:
        return self.status in ("optimal", "time_limit", "recovery") and self.positions is not None

    @property
    def recovery(self) -> bool:
        """The plan breaks some hard constraint (separation, floor, area, obstacle clearance) by as little as
        possible: fly it, and say so."""
        return self.status == "recovery"

    def to_json(self) -> dict[str, Any]:
        def arr(a: Array | None) -> Any:
            return None if a is None else np.asarray(a).tolist()

        return {
            "status": self.status,
            "objective": self.objective,
            "positions": arr(self.positions),
            "velocities": arr(self.velocities),
            "controls": arr(self.controls),
            "detections": arr(self.detections),
            "interference": arr(self.interference),
            "solve_time_s": self.solve_time_s,
            "gap": self.gap,
            "backend": self.backend,
            "message": self.message,
            "n_binaries": self.n_binaries,
        }
