"""The per-drone companion service: the asyncio shell that moves bytes and time for the step machine.

The step protocol (docs/architecture.md "One planning step", 2–6) is `companion.step.StepMachine`, sans-I/O. This
shell feeds it decoded Zenoh samples, liveliness, ticks and solver answers, and carries out
its actions: publish, solve in the worker process, fly the adopted plan, log the finished
step, wake it at its deadlines. Tasks (one TaskGroup): the setpoint loop (≥ 20 Hz,
`companion.setpoints`), heartbeat (1 Hz) and status (≥ 2 Hz) loops, and in the field the
wall-clock ticks (in SITL the ticks are `sim/clock` samples). Zenoh calls back on its own
threads; `companion.zenoh_io.to_loop` hands every sample to the loop. The solver runs in a
separate process so a long solve can never starve the setpoint stream (pyscipopt holds the
GIL while it solves).
"""
from __future__ import annotations

import asyncio
import json
import logging
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from companion import pipeline, schema
from companion.autopilot import AutopilotLink
from companion.clock import MonotonicClock, SimTime, WallClock
from companion.mission import AgentConfigIn, MissionIn
from companion.sdnotify import Notifier
from companion.setpoints import Flight
from companion.signing import load_signing_key
from companion.solver_worker import SolverWorker, WorkerError
from companion.step.events import (Action, Adopt, Dropped, FieldScan, Joined, Left, PoseSample, Publish, Received,
                                   Solve, Solved, StepDone, StepInput, Tick, Wake, WaitUntil)
from companion.step.machine import StepConfig, StepMachine
from companion.step.wire import STEP_MESSAGES, decode_sample

log = logging.getLogger(__name__)

#: niceness added to the solver worker: planning yields the CPU to the setpoint stream and the peer I/O
#: (the OS scheduler weighs nice 0 about 10x nice 10), so a solve may take its whole budget on a busy computer
SOLVER_NICE = 10
#: how long a starting companion looks for a live holder of its agent id before declaring its own token (s):
#: at most CLAIM_WINDOW_S, and CLAIM_SETTLE_S after its first link (gossip links it to the rest of the team)
CLAIM_WINDOW_S = 1.5
CLAIM_SETTLE_S = 0.5
#: exit code of a companion that refuses to run because its agent id is live elsewhere (`trackjam companion`)
EXIT_DUPLICATE_ID = 3


class DuplicateAgentId(RuntimeError):
    """Another session already holds this agent's liveliness token: one agent id, one drone (issue 16.3)."""


class Companion:
    def __init__(self, cfg: AgentConfigIn, mission: MissionIn, notifier: Notifier | None = None) -> None:
        self.cfg, self.mission, self.id, self.m = cfg, mission, cfg.agent_id, mission.mission
        #: systemd notifications (a no-op outside systemd): READY once open, WATCHDOG from the setpoint loop
        self.notifier = notifier if notifier is not None else Notifier()
        self.sim_clock = cfg.clock == "sim"  # steps come from `sim/clock` (SITL), not the wall clock
        self.clock: SimTime | WallClock = WallClock() if not self.sim_clock else \
            SimTime() if cfg.lockstep else SimTime(runs_on=time.monotonic)
        # the machine's deadlines: wall seconds from each tick's arrival in SITL (in lock-step simulated time
        # stands while the bridge waits; in real time it jumps with each `sim/clock`), UNIX time in the field
        self.wait_clock: MonotonicClock | WallClock = MonotonicClock() if self.sim_clock else WallClock()
        self.origin = mission.geodetic_origin()
        self.machine = StepMachine(StepConfig.of(cfg), mission,
                                   np.random.default_rng(np.random.SeedSequence([cfg.seed, self.id])))
        self.dropped: Counter[str] = Counter()  # refused at decode and refused commands, by reason
        self.received = 0  # Zenoh samples handed to _on_sample (per-step count in the log)
        self.substep_wait_s: list[float] = []  # lock-step: telemetry waits of the substeps answered since the last log
        self.link: AutopilotLink | None = None
        self.flight: Flight | None = None
        self.last_step_duration: float | None = None
        self._stop = asyncio.Event()
        self._seen_requests: dict[str, tuple[bool, str]] = {}
        self._session: Any = None
        self._pubs: dict[str, Any] = {}
        self._handles: list[Any] = []
        self._worker: SolverWorker | None = None
        self._log_file: Any = None
        self._p3_file: Any = None  # cfg.record_p3: log_dir/p3_agent<id>.jsonl
        self._wake: asyncio.TimerHandle | None = None
        self._solves: set[asyncio.Task[None]] = set()  # running solves (a task without a reference may be collected)
        self._step_marks: dict[str, float] = {}  # the running step's wall marks and shell-side timings
        self._cpu_mark: float | None = None
        self._received_mark = 0
        #: ticks wait until the solver is warm and the setpoint loop runs (a lock-step bridge waits for us
        #: meanwhile, so the team engages before the mission starts): the newest held tick, then, runs
        self._ready = False
        self._held_tick: tuple[int, float] | None = None
        self._own_key_samples = 0  # samples under our agent key from another session (a duplicate id)
        self.log_write_errors = 0  # failed log writes (disk full...): counted, reported once, never fatal

    # ------------------------------------------------------------------ setup
    def _open(self, loop: asyncio.AbstractEventLoop) -> None:
        import zenoh

        from companion.zenoh_io import open_session, to_loop

        z = self.cfg.zenoh
        self._session = s = open_session(z.listen, z.connect, tls_dir=z.tls_dir, tls_name=f"agent-{self.id}",
                                         mission=self.m)
        K = schema.keys
        for name, k in (("estimate", K.estimate(self.m, self.id)), ("plan", K.plan(self.m, self.id)),
                        ("status", K.status(self.m, self.id)), ("event", K.event(self.m, self.id)),
                        ("step_done", K.step_done(self.m, self.id))):
            self._pubs[name] = s.declare_publisher(k)
        self._claim_agent_id(s)  # before the autopilot link: a duplicate never talks to the vehicle
        key = load_signing_key(self.cfg.signing_key_file) if self.cfg.signing_key_file else None
        self.link = AutopilotLink(self.cfg.autopilot_url, self.origin, self.clock.now,
                                  system_id=self.cfg.system_id or self.id, flavour=self.cfg.flavour, signing_key=key)
        if self.cfg.radar_source != "sim":  # a field radar's scans need the vehicle's pose at their time
            self.link.on_pose = lambda pose: self._feed(PoseSample(pose, self.wait_clock.now()))
        self.link.start(loop)
        self._handles.append(s.liveliness().declare_token(K.alive(self.m, self.id)))
        # what only this companion publishes, from another session: a second node with our id (issue 16.3);
        # not `agent/<id>/radar_scan`, which a radar driver on this drone publishes from its own session
        for own in (K.estimate(self.m, self.id), K.plan(self.m, self.id), K.status(self.m, self.id),
                    K.event(self.m, self.id)):
            self._handles.append(s.declare_subscriber(own, to_loop(loop, self._on_own_key),
                                                      allowed_origin=zenoh.Locality.REMOTE))
        # peers' data only from other sessions: a sample under our own id is then a spoof, and counted
        for topic in ("estimate", "plan", "status"):  # status: the peers' positions for the safety supervisor
            self._handles.append(s.declare_subscriber(K.agent_all(self.m, topic), to_loop(loop, self._on_sample),
                                                      allowed_origin=zenoh.Locality.REMOTE))
        self._handles.append(s.declare_subscriber(K.sim_clock(self.m), to_loop(loop, self._on_sample)))
        if self.sim_clock and self.cfg.lockstep:  # the bridge's substeps: the setpoint stream inside a step
            self._handles.append(s.declare_subscriber(K.sim_tick(self.m), to_loop(loop, self._on_sample)))
        if self.cfg.radar_source == "sim":
            self._handles.append(s.declare_subscriber(K.sim_radar(self.m, self.id), to_loop(loop, self._on_sample)))
        elif self.cfg.radar_source == "zenoh":  # any radar driver on this drone, publishing under our id
            self._handles.append(s.declare_subscriber(K.radar_scan(self.m, self.id), to_loop(loop, self._on_sample)))
        self._handles.append(s.liveliness().declare_subscriber(K.alive_all(self.m), to_loop(loop, self._on_alive),
                                                               history=True))
        for ck in (K.cmd(self.m, self.id), K.cmd(self.m, "all")):
            self._handles.append(s.declare_queryable(ck, lambda q: loop.call_soon_threadsafe(self._on_query, q)))
        self._worker = SolverWorker(nice=SOLVER_NICE)
        log_dir = Path(self.cfg.log_dir)
        log_dir.mkdir(parents=True, exist_ok=True)
        self._log_file = (log_dir / f"agent{self.id}.jsonl").open("a", encoding="utf-8")
        if self.cfg.record_p3:
            self._p3_file = (log_dir / f"p3_agent{self.id}.jsonl").open("a", encoding="utf-8")

    # ------------------------------------------------------------------ identity (one agent id, one drone)
    def _claim_agent_id(self, s: Any) -> None:
        """Refuse to run if another session holds `alive/<id>`: ask the team (liveliness query) before declaring
        ours. Links come up after open, so the query is repeated for CLAIM_SETTLE_S after the first link (within
        CLAIM_WINDOW_S); the refusal is published as an event under our key, which the holder sees as a second
        session (`_on_own_key`)."""
        key = schema.keys.alive(self.m, self.id)
        zid = str(s.info.zid())
        deadline = time.monotonic() + CLAIM_WINDOW_S
        while time.monotonic() < deadline:
            if list(s.info.peers_zid()):
                deadline = min(deadline, time.monotonic() + CLAIM_SETTLE_S)
                holders = [r.ok for r in s.liveliness().get(key, timeout=0.3) if r.ok is not None]
                if holders:
                    reason = (f"agent id {self.id} is already live (liveliness token {key} held by another session); "
                              f"this session {zid} refuses to run")
                    self._event("error", f"duplicate agent id: {reason}", "critical")
                    raise DuplicateAgentId(reason)
            time.sleep(0.1)

    def _on_own_key(self, key: str, data: bytes, is_put: bool) -> None:
        """A sample under our own agent key from another session: a second node claims our id. One event per
        ten such samples at most (the first at once); the machine still drops its estimates and plans as spoofed."""
        self._own_key_samples += 1
        if self._own_key_samples % 10 != 1:
            return
        said = ""
        try:
            msg = schema.decode_from(key, data)
            if isinstance(msg, schema.Event):
                said = f" (it says: {msg.text[:300]})"
        except schema.SchemaError:
            pass
        self._event("error", f"duplicate agent id: another session publishes under agent {self.id} ({key}, "
                             f"{self._own_key_samples} samples){said}", "critical")

    def close(self) -> None:
        from companion.zenoh_io import close_session

        close_session(self._session, self._handles)
        self._session = None
        for r in (self.link, self._worker):
            if r is not None:
                r.close()
        if self._log_file is not None:
            try:
                self._log_file.close()
            except OSError as exc:  # the last buffered records could not be written either (already counted)
                log.warning("closing the step log: %s", exc)
        if self._p3_file is not None:
            try:
                self._p3_file.close()
            except OSError as exc:
                log.warning("closing the P3 record: %s", exc)

    # ------------------------------------------------------------------ into the machine
    def _feed(self, inp: StepInput) -> None:
        w0 = time.monotonic()
        actions = self.machine.handle(inp)
        took = time.monotonic() - w0
        if any(isinstance(a, Publish) and a.topic == "estimate" for a in actions):
            self._step_marks["estimate_s"] = took  # the particle filter ran in this call
        if took > 0.1:  # the event loop (and the setpoint stream) stood still that long
            log.warning("step machine took %.3f s for %s", took, type(inp).__name__)
        self._act(actions)

    def _tick(self, step: int, t: float) -> None:
        if not self._ready:
            self._held_tick = (step, t)
            return
        self._step_marks.setdefault(f"wall_start:{step}", time.time())  # Unix time: lines up the team's logs
        assert self.link is not None
        self._feed(Tick(step, t, self.wait_clock.now(), self.link.state.state_enu))

    def _when_fresh(self, t: float, since: float, then: Callable[[float], None]) -> None:
        """Lock-step: run `then(waited_s)` once the autopilot's telemetry of sim time t is in. The bridge sends it
        before the clock or tick sample, but it can be read after it; so wait for it (at most `FRESH_WAIT_S` of wall
        time, then go on with what there is): a plan or setpoint made from a state one step old sends a tracked
        vehicle back. The mission clock moves to t then, not before: while the telemetry is awaited, the 20 Hz pass
        must not judge the last heartbeat (stamped on the old time) against the new one."""
        boot = self.link.position_boot_s if self.link is not None else None
        if (self.sim_clock and self.cfg.lockstep and boot is not None and boot < t - 0.02
                and time.monotonic() - since < self.FRESH_WAIT_S):
            asyncio.get_running_loop().call_later(0.001, self._when_fresh, t, since, then)
            return
        if isinstance(self.clock, SimTime):
            self.clock.set(t)
        then(time.monotonic() - since)

    FRESH_WAIT_S = 0.25

    def _on_clock(self, msg: schema.SimClock) -> None:
        if self.flight is not None:
            self.flight.set_exchange(msg.setpoint_period_s if self.cfg.lockstep else None)

        def start(waited: float) -> None:
            self._step_marks["state_wait_s"] = waited
            self._tick(msg.step, msg.sim_time_s)
        self._when_fresh(msg.sim_time_s, time.monotonic(), start)

    def _on_substep(self, msg: schema.SimTick) -> None:
        """The bridge waits inside a lock-step step: stream the setpoint for its time, then say so (`StepDone`
        with the substep and the setpoints sent, which the bridge lets its vehicle read before it flies on)."""
        def answer(waited: float) -> None:
            self.substep_wait_s.append(waited)
            if self.flight is not None:
                self.flight.tick()
            t = msg.sim_time_s
            self._put("step_done", schema.StepDone(sender=str(self.id), time_pertaining=t, time_sent=t, step=msg.step,
                                                   substep=msg.substep,
                                                   setpoints_sent=self.link.setpoints_sent if self.link else None))
        self._when_fresh(msg.sim_time_s, time.monotonic(), answer)

    def _on_sample(self, key: str, data: bytes, is_put: bool) -> None:
        self.received += 1
        try:
            msg = decode_sample(key, data)
        except schema.SchemaError as exc:
            self._drop(exc.reason, key)
            return
        if isinstance(msg, schema.SimClock):
            self._on_clock(msg)
        elif isinstance(msg, schema.SimTick):
            self._on_substep(msg)
        elif isinstance(msg, schema.RadarScan):
            self._on_scan(msg)
        elif isinstance(msg, STEP_MESSAGES):
            self._feed(Received(msg, self.wait_clock.now(), key))
        elif isinstance(msg, schema.Status) and (why := self.machine.observe_status(msg)) is not None:
            self._drop(why, key)

    def _on_scan(self, scan: schema.RadarScan) -> None:
        self._feed(FieldScan(scan, self.wait_clock.now()))

    def _on_alive(self, key: str, data: bytes, is_put: bool) -> None:
        try:
            aid = int(key.rsplit("/", 1)[1])
        except ValueError:
            return
        now = self.wait_clock.now()
        self._feed(Joined(aid, now) if is_put else Left(aid, now))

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
        ok, reason, actions = self.machine.command(cmd, self.wait_clock.now())
        self._act(actions)
        if ok and cmd.command == "engage" and self.flight is not None:
            self.flight.operator_engaged()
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

    # ------------------------------------------------------------------ out of the machine
    def _act(self, actions: list[Action]) -> None:
        for a in actions:
            if isinstance(a, Publish):
                self._put(a.topic, a.msg)
            elif isinstance(a, Solve):
                task = asyncio.get_running_loop().create_task(self._solve(a))
                self._solves.add(task)
                task.add_done_callback(self._solves.discard)
            elif isinstance(a, Adopt):
                # the new plan's setpoint goes out before step_done lets a lock-step bridge advance
                if self.flight is not None:
                    self.flight.adopt(a)
                    self.flight.tick()
            elif isinstance(a, StepDone):
                self._step_done(a)
            elif isinstance(a, WaitUntil):
                self._wake_at(a.deadline)
            elif isinstance(a, Dropped):
                log.warning("dropped message on %s: %s", a.key[:200], a.reason[:300])

    async def _solve(self, s: Solve) -> None:
        assert self._worker is not None
        sim_time = self.clock.now()
        try:
            result = await self._worker.call(pipeline.solve, s.request)
            answer = Solved(s.request_id, self.wait_clock.now(), result=result)
        except (WorkerError, ValueError, ArithmeticError, RuntimeError) as exc:
            log.exception("solve %d failed", s.request_id)
            answer = Solved(s.request_id, self.wait_clock.now(), error=f"{type(exc).__name__}: {exc}")
        self._feed(answer)
        if self._p3_file is not None and isinstance(s.request, pipeline.P3Request):
            self._record_p3(s.request_id, sim_time, s.request, answer.result)

    def _record_p3(self, request_id: int, sim_time: float, r: pipeline.P3Request, outcome: object) -> None:
        """One line of p3_agent<id>.jsonl (`record_p3`): the solved instance (the same `pipeline.p3_problem`
        that `plan` builds), its warm start and budget, and the answer; replayed by
        `python -m companion.bench.planner_search --recorded`. After the answer, off the step's path;
        a failed write is counted like the step log's."""
        from companion.instances import problem_to_instance

        problem = pipeline.p3_problem(r.ps, r.own_state, r.target_prediction, r.target_goal, r.peer_plans)
        ok = isinstance(outcome, pipeline.P3Outcome)
        rec = {"agent": self.id, "request_id": request_id, "sim_time": sim_time,
               "instance": problem_to_instance(problem),
               "warm_start": None if r.warm_start is None else np.asarray(r.warm_start, float).tolist(),
               "backend": r.ps.backend, "qp_limit": r.ps.qp_limit or None, "time_limit_s": r.time_limit_s,
               "answer": {"status": outcome.status if ok else "error",  # type: ignore[union-attr]
                          "objective": outcome.objective if ok else None,  # type: ignore[union-attr]
                          "solve_time_s": outcome.solve_time_s if ok else None}}  # type: ignore[union-attr]
        try:
            self._p3_file.write(json.dumps(rec) + "\n")
            self._p3_file.flush()
        except OSError as exc:
            self.log_write_errors += 1
            log.warning("P3 record write failed: %s", exc)

    def _wake_at(self, deadline: float) -> None:
        if self._wake is not None:
            self._wake.cancel()
        delay = max(0.0, deadline - self.wait_clock.now())
        self._wake = asyncio.get_running_loop().call_later(delay, lambda: self._feed(Wake(self.wait_clock.now())))

    def _step_done(self, done: StepDone) -> None:
        self.last_step_duration = done.duration_s
        if done.record is not None:
            rec = dict(done.record)
            rec["wall_start"] = self._step_marks.pop(f"wall_start:{done.step}", time.time())
            rec["estimate_s"] = self._step_marks.pop("estimate_s", 0.0)
            rec["state_wait_s"] = round(self._step_marks.pop("state_wait_s", 0.0), 6)  # lock-step: fresh telemetry
            rec["estimate_sent_s"] = rec.get("radar_wait_s", 0.0) + rec["estimate_s"]
            cpu = time.process_time()  # this process, every thread (Zenoh's, the MAVLink reader), since the last step
            if self._cpu_mark is not None:
                rec["process_cpu_s"] = cpu - self._cpu_mark
            self._cpu_mark = cpu
            rec["received"] = self.received - self._received_mark
            if self.substep_wait_s:  # the previous step's substeps (they come after its step_done)
                rec["substeps"] = len(self.substep_wait_s)
                rec["substep_wait_max_s"] = round(max(self.substep_wait_s), 6)
                self.substep_wait_s = []
            self._received_mark = self.received
            if self.flight is not None:
                rec.update(self.flight.take_gaps())
            rec["zenoh_rejected"] = dict(self.dropped + Counter(self.machine.dropped))
            rec["mavlink_rejected"] = dict(self.link.rejected) if self.link is not None else {}
            self._jlog(rec)
        for k in [k for k in self._step_marks if k.startswith("wall_start:") and int(k[11:]) <= done.step]:
            del self._step_marks[k]
        if self.sim_clock:  # the bridge waits on these in lock-step; in real time they only inform
            now = self.clock.now()
            self._put("step_done", schema.StepDone(sender=str(self.id), time_pertaining=now, time_sent=now,
                                                   step=done.step, duration_s=done.duration_s,
                                                   setpoints_sent=self.link.setpoints_sent if self.link else None))

    def _drop(self, reason: str, key: str) -> None:
        """Count and log one rejected input (the count is published in Status.zenoh_rejected)."""
        self.dropped[reason.split(":")[0][:60]] += 1
        log.warning("dropped message on %s: %s", key[:200], reason[:300])

    def _put(self, name: str, msg: schema._Message) -> None:
        if name not in self._pubs:
            return
        try:
            self._pubs[name].put(schema.encode(msg))
        except Exception as exc:  # a closed session during shutdown
            log.debug("publish %s failed: %s", name, exc)

    def _event(self, category: str, text: str, severity: str = "info") -> None:
        log.log(logging.WARNING if severity in ("warning", "error", "critical") else logging.INFO,
                "event %s: %s", category, text)
        now = self.clock.now()
        self._put("event", schema.Event(sender=str(self.id), time_pertaining=now, time_sent=now,
                                        category=category, severity=severity, text=text[:1000]))  # type: ignore[arg-type]

    def _jlog(self, record: dict[str, Any]) -> None:
        """Append one step record. A failed write (disk full, I/O error) never stops the flight (issue 16.6):
        it is counted (Status.log_write_errors) and reported once as an event; later records are tried again."""
        if self._log_file is None:
            return
        try:
            self._log_file.write(json.dumps(record) + "\n")
            self._log_file.flush()
        except OSError as exc:
            self.log_write_errors += 1
            if self.log_write_errors == 1:
                self._event("error", f"log write failed ({exc.strerror or exc}): step records are being lost, "
                                     f"flight continues", "warning")

    # ------------------------------------------------------------------ loops
    async def tick_loop(self) -> None:
        """The field: a step at every multiple of Δt of the wall clock (SITL ticks are `sim/clock` samples)."""
        dt = self.mission.dt_s
        while not self._stop.is_set():
            now = self.clock.now()
            t = (int(now / dt) + 1) * dt
            await self.clock.sleep_until(t)
            self._tick(int(round(t / dt)), t)

    async def setpoint_loop(self) -> None:
        assert self.link is not None
        self.flight = Flight(self.link, self.machine, self.clock.now, self.mission.safety.takeoff_altitude_m,
                             self._event, self.cfg.tracker, self.mission.dt_s, self.sim_clock and self.cfg.lockstep)
        period = 1.0 / self.cfg.setpoint_rate_hz
        next_t = time.monotonic()
        if self.cfg.autostart:
            self.machine.safety.command("engage", self.clock.now())
        while not self._stop.is_set():
            self.notifier.watchdog()  # a hung setpoint loop stops the pings and systemd restarts us
            if not self.flight.exchanging:  # else the bridge's substeps tick (`_on_substep`)
                self.flight.tick()
            next_t += period
            await asyncio.sleep(max(0.0, next_t - time.monotonic()))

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
            st, now, m = self.link.state, self.clock.now(), self.machine
            hb_ok = st.heartbeat_time is not None and now - st.heartbeat_time <= self.mission.safety.heartbeat_timeout_s
            self._put("status", schema.Status(
                sender=str(self.id), time_pertaining=now, time_sent=now,
                mode=self.flight.mode_label() if self.flight is not None else m.safety.mode.value, armed=st.armed,
                autopilot_link_ok=hb_ok, peers_alive=tuple(sorted(i for i in m.live if 1 <= i <= 255)),
                position_enu=None if st.position_enu_m is None else tuple(st.position_enu_m),
                velocity_enu=None if st.velocity_enu_m_s is None else tuple(st.velocity_enu_m_s),
                battery_fraction=st.battery_fraction, last_step=m.last_step,
                last_step_duration_s=self.last_step_duration, safety_state=m.safety.reason[:40],
                zenoh_rejected=sum(self.dropped.values()) + sum(m.dropped.values()),
                mavlink_rejected=sum(self.link.rejected.values()), log_write_errors=self.log_write_errors))
            await asyncio.sleep(1.0 / self.cfg.status_rate_hz)

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        radar_link = None
        try:
            self._open(loop)
            if self.cfg.radar_source == "sapient":
                from companion.sensing.sapient_server import SapientServer

                radar_link = SapientServer(self.cfg.radar.listen, self.cfg.radar.node_id, self.id, self._on_scan)
                await radar_link.start()
            # the first P1 in a fresh worker pays for imports and model building (about 1 s): not in step 1
            assert self._worker is not None
            await self._worker.call(pipeline.target_controls, self.machine.tm, np.zeros(6), self.machine.ps.horizon,
                                    self.cfg.per_solve_budget_s)
            # ready (and systemd's watchdog clock running) once links are open and the worker is warm
            self.notifier.ready(f"agent {self.id}: mission {self.m}, autopilot {self.cfg.autopilot_url}")
            loops = [self.setpoint_loop, self.heartbeat_loop, self.status_loop]
            if not self.sim_clock:
                loops.append(self.tick_loop)
            async with asyncio.TaskGroup() as tg:
                tasks = [tg.create_task(c()) for c in loops]
                await asyncio.sleep(0)  # the loops have started
                self._ready = True
                if self._held_tick is not None:
                    self._tick(*self._held_tick)
                await self._stop.wait()
                for t in tasks:
                    t.cancel()
        finally:
            if radar_link is not None:
                radar_link.close()
            if self._wake is not None:
                self._wake.cancel()
            self.notifier.stopping()
            self.close()
            self.notifier.close()

    def stop(self) -> None:
        self._stop.set()
