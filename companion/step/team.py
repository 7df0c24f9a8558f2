"""N step machines over an in-memory transport, on a fake clock (the experiment runner; protocol tests).

Each machine's estimate and plan publications are delivered to every other member in id
order, at once; solves run inline (`pipeline.solve`); when nothing is left to deliver and a
step is still open, the clock jumps to the earliest deadline (trio's autojump), so a team
that waits for a vanished peer costs no time. With `wire=True` every delivered message is
encoded to its Zenoh payload and decoded again on receipt, through the functions the
companion service uses (`companion.step.wire`).
"""
from __future__ import annotations

from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from companion import pipeline, schema
from companion.clock import FakeClock
import companion.step.wire as wire
from companion.step.events import (Action, Adopt, Dropped, Joined, Left, Publish, Received, Solve, Solved, StepDone,
                                   StepInput, Tick, Wake, WaitUntil)
from companion.step.machine import StepMachine

Array = pipeline.Array


@dataclass
class StepOutcome:
    """What one machine did in one step."""

    done: StepDone | None = None
    adopted: Adopt | None = None
    published: list[Publish] = field(default_factory=list)
    dropped: list[Dropped] = field(default_factory=list)


class InMemoryTeam:
    def __init__(self, mission: str, machines: Mapping[int, StepMachine], clock: FakeClock | None = None,
                 wire_codec: bool = False, solve: Callable[[Any], Any] = pipeline.solve) -> None:
        self.mission = mission
        self.machines = dict(sorted(machines.items()))
        self.clock = clock if clock is not None else FakeClock()
        self.wire = wire_codec
        self.solve = solve
        self.messages = 0
        self.bytes = 0
        self._deadlines: dict[int, float] = {}
        self._queue: deque[tuple[int, StepInput]] = deque()
        self._outcome: dict[int, StepOutcome] = {}

    def join_all(self) -> None:
        """Every member sees every other's liveliness token."""
        now = self.clock.now()
        for i, m in self.machines.items():
            for j in self.machines:
                if j != i:
                    m.handle(Joined(j, now))

    def leave(self, agent_id: int) -> None:
        """`agent_id` vanishes: its token goes, nothing more is delivered to or from it."""
        self.machines.pop(agent_id, None)
        now = self.clock.now()
        for i, m in self.machines.items():
            self._queue.append((i, Left(agent_id, now)))

    def step(self, step: int, t: float, states: Mapping[int, Array | None],
             radar: Mapping[int, schema.SimRadar] | None = None) -> dict[int, StepOutcome]:
        """Run step `step` (mission time t) for every member to its end; radar reports go in before the ticks."""
        now = self.clock.now()
        self._outcome = {i: StepOutcome() for i in self.machines}
        for i in self.machines:
            if radar is not None and i in radar:
                self._queue.append((i, Received(radar[i], now, f"sim/radar/{i}")))
        for i in self.machines:
            self._queue.append((i, Tick(step, t, now, states.get(i))))
        while True:
            while self._queue:
                i, inp = self._queue.popleft()
                m = self.machines.get(i)
                if m is not None:
                    self._do(i, m.handle(inp))
            waiting = {i: d for i, d in self._deadlines.items() if i in self.machines and self.machines[i].busy}
            if not waiting:
                return self._outcome
            t_next = min(waiting.values())
            self.clock.set(max(self.clock.now(), t_next))
            for i, d in waiting.items():
                if d <= self.clock.now():
                    self._queue.append((i, Wake(self.clock.now())))

    def _do(self, i: int, actions: list[Action]) -> None:
        out = self._outcome.setdefault(i, StepOutcome())
        now = self.clock.now()
        for a in actions:
            if isinstance(a, Publish):
                out.published.append(a)
                if a.topic in ("estimate", "plan"):
                    self._deliver(i, a, now)
            elif isinstance(a, Solve):
                try:
                    answer = Solved(a.request_id, now, result=self.solve(a.request))
                except (ValueError, ArithmeticError, RuntimeError) as exc:
                    answer = Solved(a.request_id, now, error=f"{type(exc).__name__}: {exc}")
                self._queue.append((i, answer))
            elif isinstance(a, Adopt):
                out.adopted = a
            elif isinstance(a, StepDone):
                out.done = a
            elif isinstance(a, WaitUntil):
                self._deadlines[i] = a.deadline
            elif isinstance(a, Dropped):
                out.dropped.append(a)

    def _deliver(self, sender: int, p: Publish, now: float) -> None:
        key, payload = wire.publication(self.mission, sender, p)
        for j in self.machines:
            if j == sender:
                continue
            self.messages += 1
            self.bytes += len(payload)
            msg = wire.decode_sample(key, payload) if self.wire else p.msg
            self._queue.append((j, Received(msg, now, key)))
