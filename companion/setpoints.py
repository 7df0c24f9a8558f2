"""Flying the adopted plan (docs/architecture.md "One planning step", 7): engage sequence, safety supervisor, one setpoint out.

`Flight.tick` runs at the stream's rate (≥ 20 Hz) and once more as soon as a plan is adopted:
without that extra pass a lock-step bridge whose step takes less wall time than the stream's
period advanced on a setpoint one or two steps old, and the vehicle's offboard timeout (sim
time) dropped it to HOLD. The engage machine (`companion.engage`) and the supervisor
(`companion.safety`, held by the step machine) decide; this module only moves their commands
to the autopilot link. Mode commands may retry for seconds, so they run as tasks.
"""
from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from companion.autopilot import AutopilotLink
from companion.engage import Ack, EngageMachine, Phase, Telemetry
from companion.safety import Mode
from companion.step.machine import StepMachine

EventFn = Callable[..., None]  # (category, text, severity=...)


class Flight:
    def __init__(self, link: AutopilotLink, machine: StepMachine, now: Callable[[], float], takeoff_altitude_m: float,
                 event: EventFn) -> None:
        self.link, self.machine, self.now = link, machine, now
        self.takeoff_altitude_m = takeoff_altitude_m
        self.event = event
        self.engage: EngageMachine | None = None
        self.gaps: list[float] = []  # wall seconds between consecutive setpoints, since the last `take_gaps`
        self._last_sent: float | None = None
        self._tasks: set[asyncio.Task[Any]] = set()

    def _spawn(self, coro: Any) -> None:
        task = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    def tick(self) -> None:
        st = self.link.state
        now = self.now()
        safety = self.machine.safety
        if self.engage is None and st.flavour is not None and safety.engaged:
            self.engage = EngageMachine(st.flavour, self.takeoff_altitude_m)
        if self.engage is not None and safety.engaged and st.heartbeat_time is not None:
            for c in self.engage.on_telemetry(Telemetry(now, st.healthy and st.position_enu_m is not None,
                                                        st.armed, st.mode, st.relative_altitude_m, st.landed)):
                self._spawn(self._send_engage(c))
            while self.engage.events:
                e = self.engage.events.pop(0)
                self.event("safety" if e.phase == "failed" else "info", f"engage {e.phase}: {e.message}",
                           severity="error" if e.phase == "failed" else "info")
        pos = st.position_enu_m if st.position_enu_m is not None else np.zeros(3)
        d = self.machine.supervise(now, pos, st.heartbeat_time)
        for ev in d.events:
            self.event("safety", f"{ev.old} -> {ev.new}: {ev.reason}",
                       severity="warning" if ev.new in ("hold", "stopped", "return", "land") else "info")
            self._spawn(self._on_mode_change(d.mode))
        sp = None
        if self.engage is not None and self.engage.wants_stream and d.mode in (Mode.TRACKING, Mode.HOLD):
            if self.engage.phase is Phase.TRACKING:
                sp = d.setpoint_enu_m_s
            elif self.engage.phase in (Phase.PRE_STREAM, Phase.SET_OFFBOARD):
                sp = np.zeros(3)
        if sp is not None and not np.all(np.isfinite(sp)):
            self.event("error", f"non-finite setpoint {sp} replaced by zero velocity", severity="error")
            sp = np.zeros(3)
        if sp is None:
            self._last_sent = None
            return
        self.link.send_velocity_enu(sp)
        w = time.monotonic()
        if self._last_sent is not None:
            self.gaps.append(w - self._last_sent)
        self._last_sent = w

    def take_gaps(self) -> dict[str, Any]:
        """The stream's gaps since the last call, as step-log fields (every gap: a true p99 over a run)."""
        gaps, self.gaps = np.asarray(self.gaps, float), []
        if not gaps.size:
            return {}
        return {"setpoint_gap_p50_s": float(np.percentile(gaps, 50)), "setpoint_gap_max_s": float(gaps.max()),
                "setpoint_gaps_ms": [round(1e3 * g, 2) for g in gaps.tolist()], "setpoints": int(gaps.size)}

    def operator_engaged(self) -> None:
        """An accepted `engage` command restarts a failed engage sequence."""
        if self.engage is not None and self.engage.phase is Phase.FAILED:
            self.engage = None

    def mode_label(self) -> str:
        mode = self.machine.safety.mode.value
        if self.engage is not None and self.engage.phase is not Phase.TRACKING and self.machine.safety.engaged:
            mode = f"engaging:{self.engage.phase.value}"
        return mode[:40]

    async def _send_engage(self, c: Any) -> None:
        engage = self.engage
        if engage is None:
            return
        res = await self.link.command(c.name, c.argument)
        if self.engage is not engage:
            return  # the sequence was restarted or dropped while we waited
        for retry in engage.on_ack(Ack(self.now(), c.name, res.accepted, res.reason)):
            self._spawn(self._send_engage(retry))  # a refusal is retried (bounded)

    async def _on_mode_change(self, mode: Mode) -> None:
        action = {Mode.RETURN: ("rtl", None), Mode.LAND: ("land", None), Mode.IDLE: ("set_mode", "hold")}.get(mode)
        if action is None or self.link.state.heartbeat_time is None:
            return
        if mode is Mode.IDLE and self.engage is None:
            return
        res = await self.link.command(*action)
        self.event("safety", f"autopilot {action[0]} {'accepted' if res.accepted else 'refused: ' + res.reason}",
                   severity="info" if res.accepted else "error")
        self.engage = None
