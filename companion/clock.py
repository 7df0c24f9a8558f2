"""Clocks the services take instead of reading time themselves (docs/architecture.md, "Code rules", Clock)."""
from __future__ import annotations

import time
from collections.abc import Callable


class WallClock:
    """Field mode: UNIX time."""

    def now(self) -> float:
        return time.time()


class SimTime:
    """SITL mode: the bridge's simulated time, set from `sim/clock` messages.

    Reads may come from other threads (the MAVLink reader); a float
    assignment is atomic in CPython, so no lock is needed.
    """

    def __init__(self, runs_on: "Callable[[], float] | None" = None) -> None:
        """`runs_on`: in real-time SITL, a monotonic source that carries the time on between `sim/clock`
        messages, so that a companion cut off from the bridge still sees its timeouts expire (a frozen
        clock would let it fly its last setpoint for ever). Lock-step: None, the clock waits for the bridge."""
        self._t = 0.0
        self._runs_on = runs_on
        self._set_at = runs_on() if runs_on is not None else 0.0

    def set(self, t: float) -> None:
        self._t = max(self._t, float(t))  # follows the bridge; between messages now() runs on
        if self._runs_on is not None:
            self._set_at = self._runs_on()

    def now(self) -> float:
        if self._runs_on is None:
            return self._t
        return self._t + (self._runs_on() - self._set_at)
