"""Flying the adopted plan (docs/architecture.md "One planning step", 7): engage sequence, safety supervisor, one setpoint out.

`Flight.tick` runs at the stream's rate (≥ 20 Hz) and once more as soon as a plan is adopted:
without that extra pass a lock-step bridge whose step takes less wall time than the stream's
period advanced on a setpoint one or two steps old, and the vehicle's offboard timeout (sim
time) dropped it to HOLD. The engage machine (`companion.engage`) and the supervisor
(`companion.safety`, held by the step machine) decide; this module only moves their commands
to the autopilot link. Mode commands may retry for seconds, so they run as tasks.

The plan tracker (`companion.tracking.tracker`, docs/tracker.md) turns each adopted plan into the
setpoint at each tick; the supervisor checks it like any other, and without the tracker (off, not
built, a failed or overrun solve) the stream holds the plan's next velocity v_{t+1}. In lock-step
SITL the bridge asks for a setpoint at each substep (`schema.SimTick`, `Flight.set_exchange`): those
ticks and the adoptions are the stream then (the wall-time loop skips, `Flight.exchanging`), and
the tracker runs as in real time on simulated time; a bridge that flies a whole step on the last
setpoint it has (`exchange_setpoints = false`) gets commands held per step (stage Δt), velocity only.
"""
from __future__ import annotations

import asyncio
import math
import time
from collections import Counter
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import numpy as np

from companion.autopilot import AutopilotLink
from companion.core.models import PointMassModel
from companion.core.planning.envelope import Envelope
from companion.engage import Ack, EngageMachine, Phase, Telemetry
from companion.mission import TrackerIn
from companion.safety import Mode
from companion.step.events import Adopt
from companion.step.machine import StepMachine
from companion.tracking.reference import PlanProfile, follow_error
from companion.tracking.tracker import PlanTracker, Setpoint

EventFn = Callable[..., None]  # (category, text, severity=...)


class Flight:
    def __init__(self, link: AutopilotLink, machine: StepMachine, now: Callable[[], float], takeoff_altitude_m: float,
                 event: EventFn, tracker: TrackerIn | None = None, dt_s: float = 1.0, lockstep: bool = False) -> None:
        self.link, self.machine, self.now = link, machine, now
        self.takeoff_altitude_m = takeoff_altitude_m
        self.event = event
        self.engage: EngageMachine | None = None
        self.gaps: list[float] = []  # wall seconds between consecutive setpoints, since the last `take_gaps`
        self._last_sent: float | None = None
        self._tasks: set[asyncio.Task[Any]] = set()
        self.track = FlightTracker(tracker if tracker is not None else TrackerIn(enabled=False), dt_s, lockstep,
                                   machine.safety.limits, event, machine.ps.model, machine.ps.envelope)

    def set_exchange(self, period_s: float | None) -> None:
        """Lock-step: the bridge's setpoint period inside a step (`SimClock.setpoint_period_s`; None: none)."""
        self.track.set_exchange(period_s)

    @property
    def exchanging(self) -> bool:
        """Lock-step with the substep exchange: the bridge's substeps (and adopted plans) call `tick`, and simulated
        time stands between them, so a tick of the wall-time stream would only send the same setpoint again and
        race the bridge reading it (the stream's loop skips it then)."""
        return self.track.exchanging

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
                alarm = e.phase in ("failed", "taken_over")
                self.event("safety" if alarm else "info", f"engage {e.phase}: {e.message}",
                           severity="error" if e.phase == "failed" else "warning" if alarm else "info")
            if self.engage.taken_over:  # someone else has the vehicle: stop streaming and engaging until `engage`
                safety.take_over(f"autopilot mode {st.mode}")
        pos = st.position_enu_m if st.position_enu_m is not None else np.zeros(3)
        tsp = None
        if self.engage is not None and self.engage.phase is Phase.TRACKING and st.flavour is not None:
            tsp = self.track.setpoint(now, st.flavour, st.state_enu, st.position_time)
        d = self.machine.supervise(now, pos, st.heartbeat_time, self.track.velocity(tsp))
        for ev in d.events:
            if ev.kind == "peer_separation":
                self.event("safety", ev.reason, severity="warning")
                continue
            self.event("safety", f"{ev.old} -> {ev.new}: {ev.reason}",
                       severity="warning" if ev.new in ("hold", "stopped", "return", "land", "taken_over") else "info")
            self._spawn(self._on_mode_change(d.mode))
        sp = acc = None
        if self.engage is not None and self.engage.wants_stream and d.mode in (Mode.TRACKING, Mode.HOLD):
            if self.engage.phase is Phase.TRACKING:
                sp = d.setpoint_enu_m_s
                if d.mode is Mode.TRACKING and not d.clamped:
                    acc = self.track.acceleration(tsp)
            elif self.engage.phase in (Phase.PRE_STREAM, Phase.SET_OFFBOARD):
                sp = np.zeros(3)
        if sp is not None and not np.all(np.isfinite(sp)):
            self.event("error", f"non-finite setpoint {sp} replaced by zero velocity", severity="error")
            sp, acc = np.zeros(3), None
        if sp is None:
            self._last_sent = None
            return
        self.link.send_setpoint_enu(sp, acc)
        w = time.monotonic()
        if self._last_sent is not None:
            self.gaps.append(w - self._last_sent)
        self._last_sent = w

    def adopt(self, a: Adopt) -> None:
        """A plan adopted (its Adopt action, before the tick that streams it)."""
        self.track.adopt(a, self.link.state.flavour)

    def take_gaps(self) -> dict[str, Any]:
        """The stream's step-log fields since the last call: its gaps (every gap: a true p99 over a run) and the
        tracker's (plan-following error at this step's start, setpoints by source, solve times)."""
        gaps, self.gaps = np.asarray(self.gaps, float), []
        out = self.track.take_log()
        if not gaps.size:
            return out
        return {**out, "setpoint_gap_p50_s": float(np.percentile(gaps, 50)), "setpoint_gap_max_s": float(gaps.max()),
                "setpoint_gaps_ms": [round(1e3 * g, 2) for g in gaps.tolist()], "setpoints": int(gaps.size)}

    def operator_engaged(self) -> None:
        """An accepted `engage` command restarts a failed or taken-over engage sequence."""
        if self.engage is not None and self.engage.phase in (Phase.FAILED, Phase.TAKEN_OVER):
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


class FlightTracker:
    """The plan tracker in the stream: built once the flavour is known, fed each adopted plan, asked each tick.

    Off (`enabled = false`) or unavailable, `setpoint` is None and the supervisor checks the plan's next
    velocity as without it. The plan-following error at each step start is measured either way.

    In real time with `solve_in_thread`, every call into the `PlanTracker` runs in order on one worker thread
    (CasADi releases the GIL while it solves), so a solve never delays the event loop: each tick streams the
    newest finished solve (made for a tick at most `STALE_S` ago, else the plan's next velocity) and starts the
    next. In lock-step the solve stays inline (the setpoint sent right after a plan is adopted must be that
    plan's), depends on the plan, the time and the state only, and is made once per (plan, time, state): the
    wall-time ticks while simulated time stands repeat it. With the bridge's substeps (`set_exchange`) the MPC
    is the real-time one on the substep's stages; without them commands are held per step.
    """

    STALE_S = 0.15  # a finished solve older than this (three 20 Hz ticks) is not streamed
    LOCKSTEP_BUDGET_S = 1.0

    def __init__(self, cfg: TrackerIn, dt_s: float, lockstep: bool, safety_limits: Any, event: EventFn,
                 agent_model: PointMassModel | None = None, envelope: Envelope | None = None) -> None:
        self.cfg, self.dt_s, self.lockstep, self.event = cfg, dt_s, lockstep, event
        self.envelope = envelope  # the airframe's limits the plans are made within: the loop model's speeds
        self.agent_model = agent_model  # the plans' model: its continuous motion is the reference
        self.safety_limits = safety_limits
        self.tracker: PlanTracker | None = None
        self._built_for: str | None = None
        self._last_plan: tuple[float, Any] | None = None  # (t_plan, positions (T, 3)) of the plan flown so far
        self._follow_error: float | None = None
        self.sources: Counter[str] = Counter()  # setpoints by source ("mpc", "hold: <why>") since take_log
        self.solve_ms: list[float] = []
        self.cpu_s = 0.0
        self.threaded = bool(cfg.solve_in_thread) and not lockstep
        self._pool: ThreadPoolExecutor | None = None
        self._future: Future[tuple[Setpoint | None, float]] | None = None
        self._latest: tuple[float, Setpoint] | None = None  # (tick it was solved for, result), threaded only
        self._solved_for = 0.0
        self.exchange_s: float | None = None  # lock-step: the bridge's setpoint period inside a step
        self._plans = 0  # plans adopted: the lock-step cache's key
        self._cache: tuple[tuple[Any, ...], Setpoint | None] | None = None
        self._building: tuple[str, Future[tuple[PlanTracker, float]]] | None = None  # threaded: the build under way
        self._pending: tuple[Any, ...] | None = None  # threaded: the last plan adopted while the build ran

    @property
    def held(self) -> bool:
        """Lock-step without substeps: the bridge flies the whole step on one command."""
        return self.lockstep and self.exchange_s is None

    @property
    def exchanging(self) -> bool:
        """Lock-step with substeps: the bridge asks for a setpoint at each one (`Flight.exchanging`)."""
        return self.lockstep and self.exchange_s is not None

    def set_exchange(self, period_s: float | None) -> None:
        if period_s != self.exchange_s:
            self.exchange_s = period_s
            self._built_for, self._cache = None, None  # rebuilt for the new stages at the next setpoint

    def _submit(self, fn: Callable[..., Any], *args: Any) -> Future[Any]:
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="plan-tracker")
        return self._pool.submit(fn, *args)

    @staticmethod
    def _solve(tr: PlanTracker, now: float, x: Any) -> tuple[Setpoint | None, float]:
        c0 = time.thread_time()
        tsp = tr.setpoint(now, x)
        return tsp, time.thread_time() - c0

    def _build(self, flavour: str) -> PlanTracker | None:
        """The tracker for `flavour`, built once. Threaded, the build (CasADi's QP and a first solve, 0.1–0.4 s)
        runs on the tracker's thread, so the stream never stands still for it: None (hold) until it is done."""
        if not self.cfg.enabled:
            return None
        if self._built_for == flavour:
            return self.tracker
        if not self.threaded:
            self._install(flavour, *self._make(flavour))
            return self.tracker
        if self._building is None or self._building[0] != flavour:
            self._building = (flavour, self._submit(self._make, flavour))
        fut = self._building[1]
        if not fut.done():
            return None
        self._building = None
        try:
            made = fut.result()
        except Exception as exc:  # noqa: BLE001 - a tracker that cannot be built leaves the hold stream
            self.cfg = self.cfg.model_copy(update={"enabled": False})
            self.event("error", f"plan tracker ({flavour}) not built: {type(exc).__name__}: {exc}"[:300],
                       severity="warning")
            return None
        self._install(flavour, *made)
        if self._pending is not None:  # the plan adopted while it was being built
            self._submit(self.tracker.adopt, *self._pending)
            self._pending = None
        return self.tracker

    def _install(self, flavour: str, tracker: PlanTracker, took_s: float) -> None:
        self.tracker, self._built_for = tracker, flavour
        tau, a_max = self.cfg.loop(flavour)
        why = tracker.unavailable
        self.event("info" if why is None else "error",
                   f"plan tracker ({flavour}: tau {tau} s, a_max {a_max} m/s2) "
                   + (f"built in {took_s:.2f} s" if why is None else f"unavailable: {why}"),
                   severity="info" if why is None else "warning")

    def _make(self, flavour: str) -> tuple[PlanTracker, float]:
        from companion.tracking.mpc import LoopModel, MpcWeights
        from companion.tracking.tracker import TrackerConfig, TrackerLimits

        tau, a_max = self.cfg.loop(flavour)
        weights = MpcWeights(velocity=self.cfg.velocity_weight)
        # lock-step: simulated time stands while a solve runs, so its wall time costs nothing there: a budget of 1 s
        # only catches a hung solve (the wall budget made lock-step runs differ by which solves the load delayed)
        stages: dict[str, Any] = {}
        if self.held:  # the bridge flies a whole step on the setpoint it has: commands held per step
            stages = dict(horizon=3, stage_s=self.dt_s, held_stages=True, knot_decay=0.01)
        elif self.lockstep and self.exchange_s is not None:  # the real-time MPC on the substeps' stages
            stages = dict(horizon=max(1, math.ceil(1.5 / self.exchange_s - 1e-9)), stage_s=self.exchange_s,
                          stateless=True)
        budget = max(self.cfg.budget_s, self.LOCKSTEP_BUDGET_S) if self.lockstep else self.cfg.budget_s
        w0 = time.monotonic()
        env = self.envelope
        loop = LoopModel(tau_s=tau, a_max_m_s2=a_max) if env is None else \
            LoopModel(tau_s=tau, a_max_m_s2=a_max, v_max_h_m_s=env.v_max_h, v_max_up_m_s=env.v_max_up,
                      v_max_down_m_s=env.v_max_down, a_vertical_share=env.a_z_share, sides=env.sides)
        tracker = PlanTracker(TrackerConfig(model=loop, budget_s=budget, weights=weights,
                                            agent_model=self.agent_model, **stages),  # type: ignore[arg-type]
                              TrackerLimits.from_safety(self.safety_limits))
        return tracker, time.monotonic() - w0

    def adopt(self, a: Adopt, flavour: str | None) -> None:
        plan = a.plan
        t, positions = float(plan.time_pertaining), np.asarray(plan.positions_enu, float)
        if a.start_state_enu is None or positions.ndim != 2 or positions.shape[1] != 3:
            return
        state = np.asarray(a.start_state_enu, float)
        if self._last_plan is not None:
            t0, before = self._last_plan
            self._follow_error = follow_error(t0, self.dt_s, before, t, state[0:3])
        self._last_plan = (t, positions)
        self._plans += 1
        tr = self._build(flavour) if flavour is not None else None
        args = (t, self.dt_s, state, positions, np.asarray(plan.velocities_enu, float))
        if tr is None:
            if self._building is not None:  # threaded: checked here, adopted once the build on its thread is done
                try:
                    PlanProfile.from_plan(*args, self.agent_model)
                    self._pending = args
                except ValueError:
                    self._pending = None
            return
        try:
            if self.threaded:  # checked here, adopted in order on the tracker's thread
                PlanProfile.from_plan(*args, self.agent_model)
                self._submit(tr.adopt, *args)
            else:
                tr.adopt(*args)
        except ValueError as exc:  # the stream holds the plan's next velocity until the next plan
            if self.threaded:
                self._submit(tr.drop)
                self._latest = None
            else:
                tr.drop()
            self.event("error", f"plan tracker: plan of step {a.step} not adopted: {exc}", severity="warning")

    def setpoint(self, now: float, flavour: str, state: Any, position_time: float | None) -> Setpoint | None:
        """The tracker's setpoint at `now` from the last telemetry, extrapolated to `now` in real time (in
        lock-step simulated time stands while the team works, and the telemetry is the step's)."""
        tr = self._build(flavour)
        if tr is None or state is None:
            return None
        x = np.array(state, float)
        if not self.lockstep and position_time is not None:
            x[0:3] += min(max(0.0, now - position_time), 0.5) * x[3:6]
        if self.lockstep:  # inline, once per (plan, time, state): the wall-time ticks while time stands repeat it
            key = (self._plans, now, x.tobytes())
            if self._cache is None or self._cache[0] != key:
                tsp, cpu = self._solve(tr, now, x)
                self._count(tsp, cpu)
                self._cache = (key, tsp)
            return self._cache[1]
        if not self.threaded:
            tsp, cpu = self._solve(tr, now, x)
            self._count(tsp, cpu)
            return tsp
        fut = self._future
        if fut is not None and fut.done():
            self._future = None
            try:
                tsp, cpu = fut.result()
            except Exception as exc:  # noqa: BLE001 - a tracker bug must not stop the stream: hold v_{t+1}
                self.event("error", f"plan tracker failed: {type(exc).__name__}: {exc}"[:300], severity="warning")
                tsp, cpu = None, 0.0
            self._count(tsp, cpu)
            self._latest = None if tsp is None else (self._solved_for, tsp)
        if self._future is None:
            self._solved_for = now
            self._future = self._submit(self._solve, tr, now, x)
        latest = self._latest
        return latest[1] if latest is not None and now - latest[0] <= self.STALE_S else None

    def _count(self, tsp: Setpoint | None, cpu: float) -> None:
        self.cpu_s += cpu
        if tsp is not None:
            self.sources["mpc" if tsp.source == "mpc" else f"hold: {tsp.reason.split(':')[0][:40]}"] += 1
            if tsp.solve_time_s > 0:
                self.solve_ms.append(1e3 * tsp.solve_time_s)

    def feedforward(self, tsp: Setpoint | None) -> bool:
        return tsp is not None and self.cfg.feedforward and not self.held and tsp.source == "mpc" \
            and tsp.feedforward_velocity_enu_m_s is not None and tsp.acceleration_enu_m_s2 is not None

    def velocity(self, tsp: Setpoint | None) -> Any:
        """What the supervisor checks: the tracker's velocity (feedforward's with it), None: the plan's next."""
        if tsp is None:
            return None
        return tsp.feedforward_velocity_enu_m_s if self.feedforward(tsp) else tsp.velocity_enu_m_s

    def acceleration(self, tsp: Setpoint | None) -> Any:
        return tsp.acceleration_enu_m_s2 if self.feedforward(tsp) else None

    def take_log(self) -> dict[str, Any]:
        out: dict[str, Any] = {"tracker": "off" if not self.cfg.enabled else
                               "unavailable" if self.tracker is not None and self.tracker.unavailable else "on"}
        if self._follow_error is not None:
            out["plan_follow_error_m"] = round(self._follow_error, 4)
        if self.sources:
            out["tracker_sources"] = dict(self.sources)
        if self.solve_ms:
            out["tracker_solve_ms"] = [round(v, 3) for v in self.solve_ms]
            out["tracker_cpu_s"] = round(self.cpu_s, 6)
        self._follow_error, self.sources, self.solve_ms, self.cpu_s = None, Counter(), [], 0.0
        return out
