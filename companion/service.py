"""The per-drone companion service: a thin asyncio shell around the pure pipeline (docs/architecture.md, "One planning step" 1–7).

Tasks (one TaskGroup):
- step loop: on each step (a `sim/clock` message in SITL, the wall clock in the
  field) estimate, publish, fuse, predict, wait for earlier agents' plans,
  solve P3 in a worker process, publish the plan, report the step done;
- setpoint loop (≥ 20 Hz): engage sequence, safety supervisor, one setpoint out;
- heartbeat (1 Hz) and status (≥ 2 Hz) loops;
- command handling from the `cmd/<id>` and `cmd/all` queryables.
Zenoh calls back on its own threads; `companion.zenoh_io.to_loop` hands every
sample to the loop, where it is decoded and validated (bad ones dropped and counted).
The solver runs in a separate process so a long solve can never starve the
setpoint stream (pyscipopt holds the GIL while it solves).
"""
from __future__ import annotations

import asyncio
import json
import logging
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from companion import pipeline, plausibility, schema
from companion.autopilot import AutopilotLink
from companion.clock import SimTime, WallClock
from companion.core.estimation.particle_filter import GaussianResetFilter
from companion.engage import Ack, EngageMachine, Phase, Telemetry
from companion.mission import AgentConfigIn, MissionIn
from companion.safety import Mode, SafetyInputs, SafetySupervisor
from companion.sdnotify import Notifier
from companion.signing import load_signing_key
from companion.slots import constant_velocity_plan, predicted_plan, schedule
from companion.solver_worker import SolverWorker, WorkerError

log = logging.getLogger(__name__)

#: niceness added to the solver worker: planning yields the CPU to the setpoint stream and the peer I/O
#: (the OS scheduler weighs nice 0 about 10x nice 10), so a solve may take its whole budget on a busy computer
SOLVER_NICE = 10


class Companion:
    def __init__(self, cfg: AgentConfigIn, mission: MissionIn, notifier: Notifier | None = None) -> None:
        self.cfg, self.mission = cfg, mission
        #: systemd notifications (a no-op outside systemd): READY once open, WATCHDOG from the setpoint loop
        self.notifier = notifier if notifier is not None else Notifier()
        self.id = cfg.agent_id
        self.m = mission.mission
        self.clock: SimTime | WallClock = WallClock() if cfg.clock != "sim" else \
            SimTime() if cfg.lockstep else SimTime(runs_on=time.monotonic)
        self.sim_clock = cfg.clock == "sim"  # steps come from `sim/clock` (SITL), not the wall clock
        self.lockstep = self.sim_clock and cfg.lockstep  # the bridge waits for us: no deadlines, wall waits only
        self.origin = mission.geodetic_origin()
        self.tm = mission.target_knowledge()
        self.ps = mission.planner_settings()
        self.filter = GaussianResetFilter(mission.target_model(), np.diag(mission.target.Q_diag),
                                          np.diag(mission.radar.Sigma_diag), mission.radar.range_m,
                                          mission.estimation.particles)
        self.rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, self.id]))
        self.safety = SafetySupervisor(mission.safety_limits(), mission.safety_timeouts())
        self.engage: EngageMachine | None = None
        self.fused = (np.asarray(mission.target.mu0, float), np.diag(mission.target.P0_diag))
        self.predicted_control = np.zeros(3)
        self.fused_time: float | None = None
        # peer data: step -> id -> message
        self.estimates: dict[int, dict[int, schema.Estimate]] = {}
        self.plans: dict[int, dict[int, schema.Plan]] = {}
        self.last_plan: dict[int, schema.Plan] = {}
        self.radar: dict[int, schema.SimRadar] = {}
        self._last_setpoint_sent: float | None = None  # for the stream's gap statistics
        self._radar_latest: tuple[schema.SimRadar, float] | None = None  # real time: newest report, its arrival
        self.live: set[int] = set()
        self.last_peer_time: float | None = None
        self.my_plan: schema.Plan | None = None
        self.my_plan_time: float | None = None
        self.my_controls: np.ndarray | None = None  # the last solved plan's controls (warm start of the next solve)
        self.solver_failed = False
        self.dropped: Counter[str] = Counter()  # rejected Zenoh input and refused commands, by reason
        self.bounds = plausibility.Bounds(tuple(mission.area.min), tuple(mission.area.max),  # type: ignore[arg-type]
                                          mission.agent_vehicle.v_max_m_s)
        self.clock_step: int | None = None  # newest sim/clock step seen (lock-step)
        self.step_durations: list[float] = []
        self.setpoint_gaps: list[float] = []  # wall seconds between consecutive setpoints
        self._gap_mark = 0
        self._step_queue: asyncio.Queue[schema.SimClock] = asyncio.Queue()
        self._news = asyncio.Event()
        self._stop = asyncio.Event()
        self._seen_requests: dict[str, tuple[bool, str]] = {}
        self._session: Any = None
        self._pubs: dict[str, Any] = {}
        self._handles: list[Any] = []
        self._worker: SolverWorker | None = None
        self._cpu_mark: float | None = None
        self.received = 0  # Zenoh samples handed to _on_sample (per-step count in the log)
        self._received_mark = 0
        self.link: AutopilotLink | None = None
        self._log_file: Any = None
        self.last_step: int | None = None
        self.final_step_seen = False

    # ------------------------------------------------------------------ setup
    def _open(self, loop: asyncio.AbstractEventLoop) -> None:
        from companion.zenoh_io import open_session, to_loop

        key = load_signing_key(self.cfg.signing_key_file) if self.cfg.signing_key_file else None
        self.link = AutopilotLink(self.cfg.autopilot_url, self.origin, self.clock.now,
                                  system_id=self.cfg.system_id or self.id,
                                  flavour=self.cfg.flavour, signing_key=key)
        self.link.start(loop)
        z = self.cfg.zenoh
        self._session = s = open_session(z.listen, z.connect, tls_dir=z.tls_dir, tls_name=f"agent-{self.id}",
                                         mission=self.m)
        K = schema.keys
        for name, k in (("estimate", K.estimate(self.m, self.id)), ("plan", K.plan(self.m, self.id)),
                        ("status", K.status(self.m, self.id)), ("event", K.event(self.m, self.id)),
                        ("step_done", K.step_done(self.m, self.id))):
            self._pubs[name] = s.declare_publisher(k)
        self._handles.append(s.liveliness().declare_token(K.alive(self.m, self.id)))
        # peers' data only from other sessions: a sample under our own id is then a spoof, and counted
        import zenoh

        for topic in ("estimate", "plan"):
            self._handles.append(s.declare_subscriber(K.agent_all(self.m, topic), to_loop(loop, self._on_sample),
                                                      allowed_origin=zenoh.Locality.REMOTE))
        self._handles.append(s.declare_subscriber(K.sim_clock(self.m), to_loop(loop, self._on_sample)))
        self._handles.append(s.declare_subscriber(K.sim_radar(self.m, self.id), to_loop(loop, self._on_sample)))
        self._handles.append(s.liveliness().declare_subscriber(K.alive_all(self.m), to_loop(loop, self._on_alive),
                                                               history=True))
        for ck in (K.cmd(self.m, self.id), K.cmd(self.m, "all")):
            self._handles.append(s.declare_queryable(ck, lambda q: loop.call_soon_threadsafe(self._on_query, q)))
        self._worker = SolverWorker(nice=SOLVER_NICE)
        log_dir = Path(self.cfg.log_dir)
        log_dir.mkdir(parents=True, exist_ok=True)
        self._log_file = (log_dir / f"agent{self.id}.jsonl").open("a", encoding="utf-8")

    def close(self) -> None:
        from companion.zenoh_io import close_session

        close_session(self._session, self._handles)
        self._session = None
        if self.link is not None:
            self.link.close()
        if self._worker is not None:
            self._worker.close()
        if self._log_file is not None:
            self._log_file.close()

    # ------------------------------------------------------------------ zenoh input (on the loop)
    def _drop(self, reason: str, key: str) -> None:
        """Count and log one rejected input (the count is published in Status.zenoh_rejected)."""
        self.dropped[reason.split(":")[0][:60]] += 1
        log.warning("dropped message on %s: %s", key[:200], reason[:300])

    def _on_sample(self, key: str, data: bytes, is_put: bool) -> None:
        self.received += 1
        try:
            msg = schema.decode_from(key, data)
        except schema.SchemaError as exc:
            self._drop(exc.reason, key)
            return
        now = self.clock.now()
        if isinstance(msg, schema.SimClock):
            if self.clock_step is not None and msg.step <= self.clock_step:
                self._drop(f"replayed step: clock {msg.step} after {self.clock_step}", key)
                return
            self.clock_step = msg.step
            if isinstance(self.clock, SimTime):
                self.clock.set(msg.sim_time_s)
            self._step_queue.put_nowait(msg)
        elif isinstance(msg, schema.SimRadar):
            if self.sim_clock and self.last_step is not None and msg.step < self.last_step:
                self._drop(f"stale step: radar {msg.step} after step {self.last_step}", key)
                return
            if (why := plausibility.step_window(msg.step, self._current_step())) is not None:
                self._drop(why, key)
                return
            self.radar[msg.step] = msg
            self._radar_latest = (msg, time.monotonic())
        elif isinstance(msg, (schema.Estimate, schema.Plan)) and msg.sender_agent_id == self.id:
            self._drop(f"spoofed sender: {msg.kind} under our own id {self.id} from another session", key)
            return
        elif isinstance(msg, schema.Estimate):
            sid = msg.sender_agent_id
            if sid is not None and sid != self.id:
                if self.last_step is not None and msg.step < self.last_step - 5:
                    self._drop(f"stale step: estimate {msg.step} at step {self.last_step}", key)
                    return
                why = plausibility.step_window(msg.step, self._current_step()) or plausibility.estimate_problem(msg, self.bounds)
                if why is None and sid in self.estimates.get(msg.step, {}):
                    why = f"replayed step: second estimate of agent {sid} for step {msg.step}"
                if why is not None:
                    self._drop(why, key)
                    return
                self.estimates.setdefault(msg.step, {})[sid] = msg
                if sid in self.live:  # only team members (liveliness token) count as a peer link
                    self.last_peer_time = now
        elif isinstance(msg, schema.Plan):
            sid = msg.sender_agent_id
            if sid is not None and sid != self.id:
                prev = self.last_plan.get(sid)
                if prev is not None and msg.step <= prev.step:
                    self._drop(f"replayed step: plan {msg.step} after {prev.step}", key)
                    return
                why = plausibility.step_window(msg.step, self._current_step()) or plausibility.plan_problem(msg, self.bounds)
                if why is not None:
                    self._drop(why, key)
                    return
                self.plans.setdefault(msg.step, {})[sid] = msg
                self.last_plan[sid] = msg
                if sid in self.live:
                    self.last_peer_time = now
        self._news.set()

    def _current_step(self) -> int | None:
        """Our step now: the newest sim/clock step in SITL, the wall-clock step number otherwise."""
        if self.sim_clock:
            return self.clock_step
        return int(self.clock.now() / self.mission.dt_s)

    def _on_alive(self, key: str, data: bytes, is_put: bool) -> None:
        try:
            aid = int(key.rsplit("/", 1)[1])
        except ValueError:
            return
        if aid == self.id:
            return
        if is_put:
            self.live.add(aid)
            self.last_peer_time = self.clock.now()
        else:
            self.live.discard(aid)
            self._event("info", f"agent {aid} left the team", severity="warning")
        self._news.set()

    def _on_query(self, query: Any) -> None:
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            cmd = schema.decode(payload, schema.Command)
        except schema.SchemaError as exc:
            self._drop(f"bad command: {exc.reason}", str(query.key_expr))
            self._reply(query, None, False, f"bad command: {exc.reason}")
            return
        seen = self._seen_requests.get(cmd.request_id)
        if seen is not None:  # a re-sent command: answer again, do not apply twice
            self._reply(query, cmd, *seen)
            return
        ok, reason = self._apply_command(cmd)
        if not ok:
            self._drop(f"refused command: {cmd.command}: {reason}", str(query.key_expr))
        self._seen_requests[cmd.request_id] = (ok, reason)
        if len(self._seen_requests) > 1000:
            self._seen_requests.pop(next(iter(self._seen_requests)))
        self._reply(query, cmd, ok, reason)

    def _reply(self, query: Any, cmd: schema.Command | None, ok: bool, reason: str) -> None:
        now = self.clock.now()
        reply = schema.CommandReply(sender=str(self.id), time_pertaining=now, time_sent=now,
                                    request_id=cmd.request_id if cmd else "invalid",
                                    command=cmd.command if cmd else "hold", accepted=ok, reason=reason)
        try:
            query.reply(str(query.key_expr), schema.encode(reply))
        except Exception as exc:  # the querier may have gone; nothing to do
            log.warning("command reply failed: %s", exc)

    def _apply_command(self, cmd: schema.Command) -> tuple[bool, str]:
        now = self.clock.now()
        if cmd.command == "set_goal":
            assert cmd.goal_enu is not None
            if (why := plausibility.goal_problem(cmd.goal_enu, self.bounds)) is not None:
                return False, why
            self.tm = pipeline.TargetModel(self.tm.model, self.tm.v_max, self.tm.u_max, self.tm.smoothing, self.tm.Q,
                                           np.asarray(cmd.goal_enu, float), self.tm.obstacles)
            self._event("info", f"goal set to {list(cmd.goal_enu)}")
            return True, "ok"
        if cmd.command == "set_weights":
            assert cmd.weights is not None
            if (why := plausibility.weights_problem(cmd.weights)) is not None:
                return False, why
            from dataclasses import replace

            from companion.core.planning.p3 import Weights

            self.ps = replace(self.ps, weights=Weights(cmd.weights.w1, cmd.weights.w2, cmd.weights.w3))
            self._event("info", f"weights set to {cmd.weights.model_dump()}")
            return True, "ok"
        ok, reason = self.safety.command(cmd.command, now)
        if ok:
            self._event("safety", f"operator {cmd.command}", severity="warning")
            if cmd.command == "engage" and self.engage is not None and self.engage.phase is Phase.FAILED:
                self.engage = None  # start the engage sequence afresh
        return ok, reason

    # ------------------------------------------------------------------ publishing
    def _now_pair(self) -> dict[str, Any]:
        t = self.clock.now()
        return {"sender": str(self.id), "time_pertaining": t, "time_sent": t}

    def _put(self, name: str, msg: schema._Message) -> None:
        try:
            self._pubs[name].put(schema.encode(msg))
        except Exception as exc:  # a closed session during shutdown
            log.debug("publish %s failed: %s", name, exc)

    def _event(self, category: str, text: str, severity: str = "info", step: int | None = None) -> None:
        log.log(logging.WARNING if severity in ("warning", "error", "critical") else logging.INFO,
                "event %s: %s", category, text)
        if "event" not in self._pubs:
            return
        self._put("event", schema.Event(**self._now_pair(), category=category, severity=severity, text=text[:1000],
                                        step=step))

    def _jlog(self, record: dict[str, Any]) -> None:
        if self._log_file is not None:
            self._log_file.write(json.dumps(record) + "\n")
            self._log_file.flush()

    # ------------------------------------------------------------------ the planning step
    async def _wait_for(self, pred: Any, wall_timeout: float) -> bool:
        deadline = time.monotonic() + wall_timeout
        while not pred():
            remaining = deadline - time.monotonic()
            if remaining <= 0 or self._stop.is_set():
                return False
            self._news.clear()
            try:
                await asyncio.wait_for(self._news.wait(), remaining)
            except TimeoutError:
                return bool(pred())
        return True

    async def run_step(self, step: int, t: float) -> None:
        """docs/architecture.md "One planning step" 1–7 for step `step` at mission time t."""
        assert self.link is not None and self._worker is not None
        w0 = time.monotonic()
        timing: dict[str, float] = {"wall_start": time.time()}  # Unix time: lines up the team's logs
        state = self.link.state.state_enu
        if state is None:
            self._event("error", "no position from the autopilot yet", severity="warning", step=step)
            return
        if t < self.mission.start_s - 1e-9:
            await self._publish_hold_plan(step, t, state)
            return
        # 2. radar
        if self.sim_clock:  # the simulated radar reports per step; in real time only until the fuse window
            radar_wait = self.cfg.peer_wait_s if self.lockstep else max(0.0, w0 + self.cfg.fuse_window_s / 4 - time.monotonic())
            t1 = time.monotonic()
            await self._wait_for(lambda: step in self.radar, radar_wait)
            timing["radar_wait_s"] = time.monotonic() - t1
            r = self.radar.pop(step, None)
        else:  # a radar driver with its own clock: use its newest report if it is from this step
            latest = self._radar_latest
            fresh = latest is not None and time.monotonic() - latest[1] <= self.mission.dt_s
            r = latest[0] if fresh and latest is not None else None
            self._radar_latest = None
        y = None if r is None or not r.detected else np.asarray(r.measurement, float)
        # 3. filter
        t1 = time.monotonic()
        res = pipeline.local_estimate(self.filter, *self.fused, self.predicted_control, y, state[0:3], self.rng)
        timing["estimate_s"] = time.monotonic() - t1
        if res.degenerate:
            self._event("error", "particle filter degenerate: kept the predicted prior", severity="warning", step=step)
        mean = res.mean
        cov = pipeline.regularise_cov(res.cov)
        self._put("estimate", schema.Estimate(**self._now_pair(), step=step, mean_enu=tuple(mean),
                                              covariance_enu=tuple(map(tuple, cov)), detected=y is not None,
                                              degenerate=res.degenerate))
        timing["estimate_sent_s"] = time.monotonic() - w0
        if y is not None:
            self._event("detection", "target detected", step=step)
        # 4. fuse
        t1 = time.monotonic()
        peers_live = sorted(self.live)
        # a peer that vanishes while we wait (liveliness token gone) is not waited for
        # lock-step: the bridge waits for everyone; real time: a peer late for the fuse window (say it overran
        # its last step and skipped this one) is fused without, rather than making the whole team late
        fuse_wait = self.cfg.peer_wait_s if self.lockstep else max(0.0, w0 + self.cfg.fuse_window_s / 2 - time.monotonic())
        await self._wait_for(lambda: all(i in self.estimates.get(step, {}) for i in peers_live if i in self.live),
                             fuse_wait)
        ests = {self.id: (mean, cov)}
        for i, e in self.estimates.get(step, {}).items():
            if i in peers_live:  # a sender without a liveliness token is not a member of the team
                ests[i] = (np.asarray(e.mean_enu), np.asarray(e.covariance_enu))
        self.fused = pipeline.fuse(ests)
        self.fused_time = t
        timing["fuse_wait_s"] = time.monotonic() - t1
        # 5. predict (P1 at the fused estimate, in the worker)
        T = self.ps.horizon
        t1 = time.monotonic()
        controls, model_used = await self._worker.call(pipeline.target_controls, self.tm, self.fused[0], T,
                                                       self.cfg.per_solve_budget_s)
        self.predicted_control = controls[0]
        means, _ = pipeline.predict_target(self.tm, *self.fused, controls, model_used)
        timing["predict_s"] = time.monotonic() - t1
        # 6. sequential planning
        slot = schedule(peers_live, self.id, t, self.mission.dt_s, self.cfg.per_solve_budget_s,
                        fuse_s=self.cfg.fuse_window_s)
        t1 = time.monotonic()
        earlier = slot.earlier
        wait = self.cfg.peer_wait_s * (1 + slot.index) if self.lockstep else max(0.0, w0 + (slot.opens - t) - time.monotonic())
        await self._wait_for(lambda: all(i in self.plans.get(step, {}) for i in earlier if i in self.live), wait)
        timing["plan_wait_s"] = time.monotonic() - t1
        peer_plans = {}
        late_peers = 0  # earlier peers whose plan for this step did not come in time: their predicted plan is used
        for i in peers_live:
            p = self.plans.get(step, {}).get(i) if i < self.id else None
            if p is not None:
                peer_plans[i] = np.asarray(p.positions_enu)
                continue
            late_peers += i < self.id
            last = self.last_plan.get(i)
            if last is None or len(last.positions_enu) != T:
                continue
            pos, vel = np.asarray(last.positions_enu), np.asarray(last.velocities_enu)
            for _ in range(max(1, step - last.step)):
                pos, vel = predicted_plan(pos, vel, self.mission.dt_s)
            peer_plans[i] = pos
        t1 = time.monotonic()
        result = await self._worker.call(pipeline.plan, self.ps, state, means[:, 0:3], self.tm.goal, peer_plans,
                                         slot.budget_s if not self.lockstep else self.mission.planner.time_limit_s,
                                         pipeline.shifted_controls(self.my_controls, T))
        timing["solve_s"] = time.monotonic() - t1
        timing["solver_s"] = float(result.solve_time_s)  # inside the worker; solve_s adds the hand-over
        self.my_controls = result.controls if result.usable else None
        if result.usable:
            positions, velocities, status = result.positions, result.velocities, result.status
            self.solver_failed = False
        elif self.my_plan is not None and len(self.my_plan.positions_enu) == T:
            positions, velocities = predicted_plan(np.asarray(self.my_plan.positions_enu), np.asarray(self.my_plan.velocities_enu), self.mission.dt_s)
            status = "shifted"
            self._event("error", f"P3 {result.status}: flying the shifted previous plan ({result.message[:200]})", severity="warning", step=step)
        else:
            positions, velocities = constant_velocity_plan(np.concatenate([state[0:3], np.zeros(3)]), T, self.mission.dt_s)
            status = "hold"
            self.solver_failed = True
            self._event("error", f"P3 {result.status}: holding ({result.message[:200]})", severity="error", step=step)
        plan_msg = schema.Plan(**self._now_pair(), step=step, positions_enu=tuple(map(tuple, positions)),
                               velocities_enu=tuple(map(tuple, velocities)), solve_status=status,
                               solve_time_s=float(result.solve_time_s), predicted=status == "shifted")
        self._put("plan", plan_msg)
        self.my_plan, self.my_plan_time = plan_msg, t
        # the new plan's setpoint goes out before step_done lets a lock-step bridge advance: a fast step can
        # take less wall time than the 20 Hz stream's period, and the vehicle's offboard timeout counts sim time
        await self._setpoint_tick(from_step=True)
        # housekeeping
        for d in (self.estimates, self.plans):
            for k in [k for k in d if k < step - 3]:
                del d[k]
        for k in [k for k in self.radar if k < step]:
            del self.radar[k]
        duration = time.monotonic() - w0
        cpu = time.process_time()  # this process, every thread (Zenoh's, the MAVLink reader), since the last step
        if self._cpu_mark is not None:
            timing["process_cpu_s"] = cpu - self._cpu_mark
        self._cpu_mark = cpu
        timing["received"] = self.received - self._received_mark
        self._received_mark = self.received
        self.step_durations.append(duration)
        self.last_step = step
        gaps = np.asarray(self.setpoint_gaps[self._gap_mark:], float)
        self._gap_mark = len(self.setpoint_gaps)
        if self._gap_mark > 100_000:
            self.setpoint_gaps.clear()
            self._gap_mark = 0
        if gaps.size:
            timing["setpoint_gap_p50_s"] = float(np.percentile(gaps, 50))
            timing["setpoint_gap_max_s"] = float(gaps.max())
            timing["setpoint_gaps_ms"] = [round(1e3 * g, 2) for g in gaps.tolist()]  # every gap: true p99 over a run
            timing["setpoints"] = int(gaps.size)
        self._jlog({"step": step, "t": t, "duration_s": duration, **timing, "status": status,
                    "detected": y is not None, "peers": peers_live, "late_peers": late_peers,
                    "objective": result.objective,
                    "zenoh_rejected": dict(self.dropped), "mavlink_rejected": dict(self.link.rejected)})

    async def _publish_hold_plan(self, step: int, t: float, state: np.ndarray) -> None:
        """Before the mission starts: hold where we are (a plan of zero velocity)."""
        T = self.ps.horizon
        plan_msg = schema.Plan(**self._now_pair(), step=step, positions_enu=tuple(map(tuple, np.tile(state[0:3], (T, 1)))),
                               velocities_enu=tuple(map(tuple, np.zeros((T, 3)))), solve_status="hold", solve_time_s=0.0)
        self._put("plan", plan_msg)
        self.my_plan, self.my_plan_time, self.fused_time = plan_msg, t, t
        self.last_step = step
        self.step_durations.append(0.0)

    async def step_loop(self) -> None:
        while not self._stop.is_set():
            if self.sim_clock:
                clock_msg = await self._step_queue.get()
                while not self._step_queue.empty():  # late: run only the newest step
                    clock_msg = self._step_queue.get_nowait()
                step, t = clock_msg.step, clock_msg.sim_time_s
            else:
                dt = self.mission.dt_s
                now = self.clock.now()
                t = (int(now / dt) + 1) * dt
                await asyncio.sleep(t - now)
                step = int(round(t / dt))
            try:
                await self.run_step(step, t)
            except (ValueError, np.linalg.LinAlgError, WorkerError) as exc:
                self.solver_failed = True
                log.exception("step %d failed", step)
                self._event("error", f"step {step} failed: {exc}", severity="error", step=step)
            if self.sim_clock:  # the bridge waits on these in lock-step; in real time they only inform
                self._put("step_done", schema.StepDone(**self._now_pair(), step=step,
                                                       duration_s=self.step_durations[-1] if self.step_durations else 0.0))
                if clock_msg.final:
                    self.final_step_seen = True

    # ------------------------------------------------------------------ setpoints, engage, safety
    async def setpoint_loop(self) -> None:
        assert self.link is not None
        period = 1.0 / self.cfg.setpoint_rate_hz
        next_t = time.monotonic()
        if self.cfg.autostart:
            self.safety.command("engage", self.clock.now())
        while not self._stop.is_set():
            self.notifier.watchdog()  # a hung setpoint loop stops the pings and systemd restarts us
            await self._setpoint_tick()
            next_t += period
            await asyncio.sleep(max(0.0, next_t - time.monotonic()))

    async def _setpoint_tick(self, from_step: bool = False) -> None:
        """One pass of engage, safety supervisor and setpoint: at the stream's rate, and once more as soon as
        a plan is adopted (`from_step`: then mode commands go to a task, never inside the planning step).

        Without that extra pass a lock-step bridge whose step takes less wall time than the stream's
        period advanced on a setpoint one or two steps old, and the vehicle's offboard timeout (sim
        time) dropped it to HOLD. With it, on Fig. 4 over 4 runs: 1.95-2.57 detections/step, polytope
        interference 0-0.86 (the vehicle holds v_{t+1} for the whole step and can overshoot the planned
        position; a trajectory-following setpoint would do better).
        """
        assert self.link is not None
        st = self.link.state
        now = self.clock.now()
        if self.engage is None and st.flavour is not None and self.safety.engaged:
            self.engage = EngageMachine(st.flavour, self.mission.safety.takeoff_altitude_m)
        if self.engage is not None and self.safety.engaged and st.heartbeat_time is not None:
            cmds = self.engage.on_telemetry(Telemetry(now, st.healthy and st.position_enu_m is not None,
                                                      st.armed, st.mode, st.relative_altitude_m, st.landed))
            for c in cmds:
                asyncio.get_running_loop().create_task(self._send_engage(c))
            while self.engage.events:
                e = self.engage.events.pop(0)
                self._event("safety" if e.phase == "failed" else "info", f"engage {e.phase}: {e.message}",
                            severity="error" if e.phase == "failed" else "info")
        pos = st.position_enu_m if st.position_enu_m is not None else np.zeros(3)
        plan_v = None if self.my_plan is None else np.asarray(self.my_plan.velocities_enu[0])
        d = self.safety.update(SafetyInputs(
            now=now, position_enu_m=pos, plan_velocity_enu_m_s=plan_v, plan_time=self.my_plan_time,
            estimate_time=self.fused_time, last_peer_message_time=self.last_peer_time,
            expects_peers=bool(self.live) or self.last_peer_time is not None,
            last_heartbeat_time=st.heartbeat_time, solver_failed=self.solver_failed))
        for ev in d.events:
            self._event("safety", f"{ev.old} -> {ev.new}: {ev.reason}",
                        severity="warning" if ev.new in ("hold", "stopped", "return", "land") else "info")
            if from_step:  # a mode command may retry for seconds: never inside the planning step
                asyncio.get_running_loop().create_task(self._on_mode_change(d.mode))
            else:
                await self._on_mode_change(d.mode)
        sp = None
        if self.engage is not None and self.engage.wants_stream:
            if self.engage.phase is Phase.TRACKING and d.mode in (Mode.TRACKING, Mode.HOLD):
                sp = d.setpoint_enu_m_s
            elif self.engage.phase in (Phase.PRE_STREAM, Phase.SET_OFFBOARD) and d.mode in (Mode.TRACKING, Mode.HOLD):
                sp = np.zeros(3)
        if sp is not None and not np.all(np.isfinite(sp)):
            self._event("error", f"non-finite setpoint {sp} replaced by zero velocity", severity="error")
            sp = np.zeros(3)
        if sp is not None:
            self.link.send_velocity_enu(sp)
            w = time.monotonic()
            if self._last_setpoint_sent is not None:
                self.setpoint_gaps.append(w - self._last_setpoint_sent)
            self._last_setpoint_sent = w
        else:
            self._last_setpoint_sent = None

    async def _send_engage(self, c: Any) -> None:
        assert self.link is not None and self.engage is not None
        engage = self.engage
        res = await self.link.command(c.name, c.argument)
        if self.engage is not engage or engage is None:
            return  # the sequence was restarted or dropped while we waited
        for retry in engage.on_ack(Ack(self.clock.now(), c.name, res.accepted, res.reason)):
            asyncio.get_running_loop().create_task(self._send_engage(retry))  # a refusal is retried (bounded)

    async def _on_mode_change(self, mode: Mode) -> None:
        assert self.link is not None
        action = {Mode.RETURN: ("rtl", None), Mode.LAND: ("land", None), Mode.IDLE: ("set_mode", "hold")}.get(mode)
        if action is None or self.link.state.heartbeat_time is None:
            return
        if mode is Mode.IDLE and self.engage is None:
            return
        res = await self.link.command(*action)
        self._event("safety", f"autopilot {action[0]} {'accepted' if res.accepted else 'refused: ' + res.reason}",
                    severity="info" if res.accepted else "error")
        if mode in (Mode.RETURN, Mode.LAND, Mode.IDLE):
            self.engage = None

    async def heartbeat_loop(self) -> None:
        """Our 1 Hz heartbeat, plus one as soon as the autopilot is first heard: on a listening UDP link
        the earlier ones had nowhere to go, and the autopilot should not wait a second to see us."""
        assert self.link is not None
        heard = False
        next_t = time.monotonic()
        while not self._stop.is_set():
            now_heard = self.link.state.heartbeat_time is not None
            if time.monotonic() >= next_t or (now_heard and not heard):
                self.link.heartbeat()
                next_t = time.monotonic() + 1.0
            heard = now_heard
            await asyncio.sleep(0.05)

    async def status_loop(self) -> None:
        assert self.link is not None
        while not self._stop.is_set():
            st = self.link.state
            now = self.clock.now()
            mode = self.safety.mode.value
            if self.engage is not None and self.engage.phase is not Phase.TRACKING and self.safety.engaged:
                mode = f"engaging:{self.engage.phase.value}"
            self._put("status", schema.Status(
                **self._now_pair(), mode=mode[:40], armed=st.armed,
                autopilot_link_ok=st.heartbeat_time is not None and now - st.heartbeat_time <= self.mission.safety.heartbeat_timeout_s,
                peers_alive=tuple(sorted(i for i in self.live if 1 <= i <= 255)),
                position_enu=None if st.position_enu_m is None else tuple(st.position_enu_m),
                velocity_enu=None if st.velocity_enu_m_s is None else tuple(st.velocity_enu_m_s),
                battery_fraction=st.battery_fraction, last_step=self.last_step,
                last_step_duration_s=self.step_durations[-1] if self.step_durations else None,
                safety_state=self.safety.reason[:40], zenoh_rejected=sum(self.dropped.values()),
                mavlink_rejected=sum(self.link.rejected.values())))
            await asyncio.sleep(1.0 / self.cfg.status_rate_hz)

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        self._open(loop)
        try:
            # the first P1 in a fresh worker pays for imports and model building (about 1 s): not in step 1
            assert self._worker is not None
            await self._worker.call(pipeline.target_controls, self.tm, np.zeros(6), self.ps.horizon,
                                    self.cfg.per_solve_budget_s)
            # ready (and systemd's watchdog clock running) once links are open and the worker is warm
            self.notifier.ready(f"agent {self.id}: mission {self.m}, autopilot {self.cfg.autopilot_url}")
            async with asyncio.TaskGroup() as tg:
                tasks = [tg.create_task(c()) for c in (self.step_loop, self.setpoint_loop, self.heartbeat_loop,
                                                       self.status_loop)]
                await self._stop.wait()
                for t in tasks:
                    t.cancel()
        finally:
            self.notifier.stopping()
            self.close()
            self.notifier.close()

    def stop(self) -> None:
        self._stop.set()
