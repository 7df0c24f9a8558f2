"""Clocks the services take instead of reading time themselves (docs/architecture.md, "Clock").

Every clock has `now()` (seconds) and `sleep_until(t)` (an awaitable that returns once
`now() >= t`, or at once when t is past). The step machine (`companion.step`) never reads
a clock: its driver passes `now` in and sleeps until the deadlines it answers with.
- `WallClock`: the field, UNIX time.
- `SimTime`: SITL, the bridge's simulated time from `sim/clock`.
- `MonotonicClock`: the shell's wait clock in lock-step (simulated time stands still while
  the bridge waits for the team, so waits for peers are bounded in wall seconds).
- `FakeClock`: tests; `sleep_until` jumps time to the deadline (trio's autojump), so a
  10 s timeout runs in microseconds.
"""
from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from typing import Protocol


class Clock(Protocol):
    def now(self) -> float: ...

    async def sleep_until(self, t: float) -> None: ...


class WallClock:
    """Field mode: UNIX time."""

    def now(self) -> float:
        return time.time()

    async def sleep_until(self, t: float) -> None:
        await asyncio.sleep(max(0.0, t - self.now()))


class MonotonicClock:
    """Wall seconds that never jump (time.monotonic)."""

    def now(self) -> float:
        return time.monotonic()

    async def sleep_until(self, t: float) -> None:
        await asyncio.sleep(max(0.0, t - self.now()))


class SimTime:
    """SITL mode: the bridge's simulated time, set from `sim/clock` messages.

    Reads may come from other threads (the MAVLink reader); a float
    assignment is atomic in CPython, so no lock is needed.
    """

    def __init__(self, runs_on: Callable[[], float] | None = None) -> None:
        """`runs_on`: in real-time SITL, a monotonic source that carries the time on between `sim/clock`
        messages, so that a companion cut off from the bridge still sees its timeouts expire (a frozen
        clock would let it fly its last setpoint for ever). Lock-step: None, the clock waits for the bridge."""
        self._t = 0.0
        self._runs_on = runs_on
        self._set_at = runs_on() if runs_on is not None else 0.0
        self._changed: asyncio.Event | None = None

    def set(self, t: float) -> None:
        self._t = max(self._t, float(t))  # follows the bridge; between messages now() runs on
        if self._runs_on is not None:
            self._set_at = self._runs_on()
        if self._changed is not None:
            self._changed.set()

    def now(self) -> float:
        if self._runs_on is None:
            return self._t
        return self._t + (self._runs_on() - self._set_at)

    async def sleep_until(self, t: float) -> None:
        """Running clock: sleep the difference (re-checked when the bridge sets the time). Lock-step: wait
        until the bridge's clock reaches t (call `set` from the event loop's thread)."""
        if self._changed is None:
            self._changed = asyncio.Event()
        while self.now() < t:
            self._changed.clear()
            timeout = None if self._runs_on is None else max(0.0, t - self.now())
            try:
                await asyncio.wait_for(self._changed.wait(), timeout)
            except TimeoutError:
                pass


class FakeClock:
    """Tests: time moves only when told (`advance`, `set`) or when someone sleeps until a deadline."""

    def __init__(self, start: float = 0.0) -> None:
        self._t = float(start)

    def now(self) -> float:
        return self._t

    def set(self, t: float) -> None:
        if t < self._t:
            raise ValueError(f"FakeClock cannot go back from {self._t} to {t}")
        self._t = float(t)

    def advance(self, dt: float) -> float:
        self.set(self._t + dt)
        return self._t

    async def sleep_until(self, t: float) -> None:
        self._t = max(self._t, float(t))
        await asyncio.sleep(0)
