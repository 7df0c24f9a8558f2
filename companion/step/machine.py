"""One agent's planning step as a sans-I/O state machine (docs/architecture.md "One planning step", 2–6).

Inputs (`companion.step.events`): a tick per step, radar reports, peers' estimates and plans,
liveliness join/leave, solver answers, wake-ups; operator commands through `command`. Answers
are actions: publish, solve, adopt a plan, step done, wait until a deadline. The numerics are
`companion.pipeline`'s; the machine decides only what happens when. Phases of one step:

| phase     | waits for                                     | until (lock-step / real time)            | then                     |
|-----------|-----------------------------------------------|------------------------------------------|--------------------------|
| RADAR     | this step's radar report                      | peer_wait_s / fuse_window/4              | filter, publish estimate |
| ESTIMATES | estimates of every live peer                  | peer_wait_s / fuse_window/2              | fuse, Solve(P1)          |
| PREDICT   | the P1 answer                                 | time_limit+grace / budget+grace          | predict, slot schedule   |
| PLANS     | this step's plans of live smaller ids         | peer_wait_s·(1+slot) / slot opens        | Solve(P3) with peers'    |
|           |                                               |                                          | plans or predicted plans |
| SOLVE     | the P3 answer                                 | time_limit+grace / slot deadline+grace   | plan, or shifted, or hold|

A peer that leaves (liveliness) is not waited for; one that is late for its slot is planned
around with its predicted plan (`slots.predicted_plan`); a solve that fails or overruns leaves
the previous plan shifted, or a hold plan when there is none (the safety supervisor then holds,
and after `hold_timeout_s` takes the fault action). A tick that comes while a step runs waits
for it (only the newest waiting tick is kept: a late agent skips steps, it does not queue them).
"""
from __future__ import annotations

import enum
import logging
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from companion import pipeline, plausibility, schema
from companion.core.estimation.imm import Belief
from companion.core.estimation.particle_filter import Covered, GaussianResetFilter
from companion.core.planning.p3 import Weights
from companion.mission import AgentConfigIn, MissionIn
from companion.safety import PeerTrack, SafetyDecision, SafetyInputs, SafetySupervisor, track_of_plan, track_of_state
from companion.slots import Slot, constant_velocity_plan, predicted_plan, schedule
from companion.sensing import field_radar
from companion.sensing.field_radar import FieldRadarState
from companion.sensing.transform import Mounting
from companion.step.admission import PeerStore
from companion.step.events import (Action, Adopt, Dropped, FieldScan, Joined, Left, PoseSample, Publish, Received,
                                   Solve, Solved, StepDone, StepInput, Tick, Wake, WaitUntil)

Array = pipeline.Array
log = logging.getLogger(__name__)


@dataclass(frozen=True)
class StepConfig:
    """The per-drone settings the step protocol needs (from `AgentConfigIn`, or the experiment runner's)."""

    agent_id: int
    lockstep: bool = True  # someone (the bridge, the runner) waits for the team: waits bounded by peer_wait_s
    radar_per_step: bool = True  # radar reports carry the step (the simulated radar); False: newest fresh report
    #: "sim": the bridge's world-frame SimRadar; "zenoh"/"sapient": a field radar's scans (FieldScan inputs)
    radar_source: str = "sim"
    mounting: Mounting = Mounting()
    radar_max_age_s: float = 1.0
    peer_wait_s: float = 2.0
    fuse_window_s: float = 0.3
    per_solve_budget_s: float = 0.5
    solver_grace_s: float = 0.5  # past a solve's time limit, how long the machine still waits for its answer

    @classmethod
    def of(cls, cfg: AgentConfigIn) -> "StepConfig":
        sim = cfg.clock == "sim"
        return cls(cfg.agent_id, lockstep=sim and cfg.lockstep, radar_per_step=sim, peer_wait_s=cfg.peer_wait_s,
                   fuse_window_s=cfg.fuse_window_s, per_solve_budget_s=cfg.per_solve_budget_s,
                   radar_source=cfg.radar_source, mounting=cfg.radar.mounting(), radar_max_age_s=cfg.radar.max_age_s)

    @property
    def field_radar(self) -> bool:
        return self.radar_source != "sim"


class Phase(str, enum.Enum):
    RADAR = "radar"
    ESTIMATES = "estimates"
    PREDICT = "predict"
    PLANS = "plans"
    SOLVE = "solve"


@dataclass
class _Step:
    """The step in progress."""

    step: int
    t: float
    start: float  # `now` at the tick
    state: Array
    phase: Phase = Phase.RADAR
    mark: float = 0.0  # `now` when the phase began
    deadline: float = 0.0
    peers: tuple[int, ...] = ()  # live peers at the step's start: the team of this step
    y: Array | None = None
    local: tuple[Array, Array] | None = None
    own_estimate: schema.Estimate | None = None
    prediction: Array | None = None  # (T, 3) predicted target positions
    slot: Slot | None = None
    request_id: int = 0
    late_peers: int = 0
    record: dict[str, Any] = field(default_factory=dict)


class StepMachine:
    """The step protocol of agent `cfg.agent_id`; `handle(input)` → actions. Never reads a clock."""

    def __init__(self, cfg: StepConfig, mission: MissionIn, rng: np.random.Generator) -> None:
        self.cfg, self.mission, self.id = cfg, mission, cfg.agent_id
        self.dt = mission.dt_s
        self.tm = replace(mission.target_knowledge(), motion=mission.estimation.target_model)
        self.ps = mission.planner_settings()
        est, Sigma, R = mission.estimation, np.diag(mission.radar.Sigma_diag), mission.radar.range_m
        self.filter: GaussianResetFilter = pipeline.single_filter(self.tm, Sigma, R, est.particles, est.reseed)
        # the IMM (docs/tracking.md) when `[estimation] motion_models` asks for more than the paper's P1 model
        self.hypotheses = pipeline.motion_hypotheses(self.tm, est.motion_models)
        self.imm = None if self.hypotheses is None else pipeline.imm_filter(self.hypotheses, Sigma, R, est.particles,
                                                                            est.reseed)
        self.rng = rng
        self.safety = SafetySupervisor(mission.safety_limits(), mission.safety_timeouts())
        self.bounds = plausibility.Bounds(tuple(mission.area.min), tuple(mission.area.max),  # type: ignore[arg-type]
                                          mission.agent_vehicle.v_max_m_s)
        self.store = PeerStore(self.id, self.bounds)
        self.live: set[int] = set()
        self.dropped: dict[str, int] = {}  # refused input by reason (Status.zenoh_rejected counts them)
        # estimation state: the last fused Gaussian and the controls it predicts (eq. state_prediction)
        self.fused = (np.asarray(mission.target.mu0, float), np.diag(mission.target.P0_diag))
        self.predicted_control = np.zeros(3)
        self.motion_model = "p1"
        # the IMM's state: fused model probabilities, each hypothesis' first input, this agent's own
        # model-conditional particle sets (local, never broadcast)
        self.model_probabilities = None if self.imm is None else self.imm.initial_probabilities()
        self.model_controls = None if self.imm is None else np.zeros((len(self.imm.hypotheses), 3))
        self.model_particles: tuple[Array, ...] | None = None
        self.prediction: Array | None = None  # the last step's predicted target positions (T, 3)
        self.tracking = False  # a tracking step ran: the prior is the fused estimate, not N(μ0, P0)
        # times on the mission clock, for the safety supervisor (None: never)
        self.fused_time: float | None = None
        self.last_peer_time: float | None = None
        self.my_plan: schema.Plan | None = None
        self.my_plan_time: float | None = None
        self.my_controls: Array | None = None  # the last solved plan's controls (warm start of the next solve)
        self.solver_failed = False
        self.peer_states: dict[int, schema.Status] = {}  # the newest status with a position of each peer
        # each peer's plan and status as the supervisor's track, built once per message (the messages are
        # immutable; the entry holds the message, so its identity is the key): peer -> (message, param, track)
        self._plan_tracks: dict[int, tuple[schema.Plan, float, PeerTrack]] = {}
        self._state_tracks: dict[int, tuple[schema.Status, float, PeerTrack]] = {}
        self.last_tick: int | None = None  # newest step ticked
        self.last_step: int | None = None  # newest step finished
        self._radar_latest: tuple[schema.SimRadar, float] | None = None  # radar_per_step False: report, arrival
        self.field = FieldRadarState()  # a field radar's scans awaiting the next step
        self._clock_ref: tuple[float, float] | None = None  # (mission time, `now`) of the newest tick started
        self._cur: _Step | None = None
        self._pending: Tick | None = None
        self._next_request = 0

    # ------------------------------------------------------------------ inputs
    def handle(self, inp: StepInput) -> list[Action]:
        out: list[Action] = []
        if isinstance(inp, Tick):
            self._on_tick(inp, out)
        elif isinstance(inp, Received):
            self._on_received(inp, out)
        elif isinstance(inp, FieldScan):
            field_radar.accept(self.field, [inp.scan])
        elif isinstance(inp, PoseSample):
            self.field.poses.add(inp.pose)
        elif isinstance(inp, Joined):
            if inp.agent_id != self.id:
                self.live.add(inp.agent_id)
                self.last_peer_time = self._mission_now(inp.now)
        elif isinstance(inp, Left):
            if inp.agent_id in self.live:
                self.live.discard(inp.agent_id)
                self._event(out, inp.now, "info", f"agent {inp.agent_id} left the team", "warning")
        elif isinstance(inp, Solved):
            self._on_solved(inp, out)
        elif not isinstance(inp, Wake):
            raise TypeError(f"not a step input: {type(inp).__name__}")
        self._advance(inp.now, out)
        return out

    def command(self, cmd: schema.Command, now: float) -> tuple[bool, str, list[Action]]:
        """An operator command (set_goal, set_weights, or a safety command); (accepted, reason, actions)."""
        out: list[Action] = []
        if cmd.command == "set_goal":
            if cmd.goal_enu is None:
                return False, "set_goal needs goal_enu", out
            if (why := plausibility.goal_problem(cmd.goal_enu, self.bounds)) is not None:
                return False, why, out
            self.tm = replace(self.tm, goal=np.asarray(cmd.goal_enu, float))
            self._event(out, now, "info", f"goal set to {list(cmd.goal_enu)}")
            return True, "ok", out
        if cmd.command == "set_weights":
            if cmd.weights is None:
                return False, "set_weights needs weights", out
            if (why := plausibility.weights_problem(cmd.weights)) is not None:
                return False, why, out
            self.ps = replace(self.ps, weights=Weights(cmd.weights.w1, cmd.weights.w2, cmd.weights.w3))
            self._event(out, now, "info", f"weights set to {cmd.weights.model_dump()}")
            return True, "ok", out
        ok, reason = self.safety.command(cmd.command, self._mission_now(now))
        if ok:
            self._event(out, now, "safety", f"operator {cmd.command}", "warning")
        return ok, reason, out

    def supervise(self, now: float, position_enu_m: Array, heartbeat_time: float | None,
                  plan_velocity_enu_m_s: Array | None = None) -> SafetyDecision:
        """One pass of the safety supervisor over the step's state (`now` on the mission clock); the velocity
        to check is `plan_velocity_enu_m_s` (the plan tracker's), by default the plan's next velocity."""
        plan_v = None if self.my_plan is None else np.asarray(self.my_plan.velocities_enu[0])
        if plan_v is not None and plan_velocity_enu_m_s is not None:
            plan_v = np.asarray(plan_velocity_enu_m_s, float)
        return self.safety.update(SafetyInputs(
            now=now, position_enu_m=position_enu_m, plan_velocity_enu_m_s=plan_v, plan_time=self.my_plan_time,
            estimate_time=self.fused_time, last_peer_message_time=self.last_peer_time,
            expects_peers=bool(self.live) or self.last_peer_time is not None, last_heartbeat_time=heartbeat_time,
            solver_failed=self.solver_failed, peers=self._peer_tracks(), peer_states=self._peer_state_tracks()))

    def _peer_tracks(self) -> tuple[PeerTrack, ...]:
        """The peers' newest plans as tracks (`safety.track_of_plan`), by agent id; rebuilt only for a plan
        that is not the one the held track was built from (or when Δt changed)."""
        cache, dt, out = self._plan_tracks, self.dt, []
        for i, p in sorted(self.store.last_plan.items()):
            c = cache.get(i)
            if c is None or c[0] is not p or c[1] != dt:
                c = cache[i] = (p, dt, track_of_plan(i, p.time_pertaining, dt, p.positions_enu,  # type: ignore[arg-type]
                                                     p.velocities_enu))  # type: ignore[arg-type]
            out.append(c[2])
        if len(cache) > len(out):  # a peer whose plan was dropped (a conflict): forget its track
            for i in [i for i in cache if i not in self.store.last_plan]:
                del cache[i]
        return tuple(out)

    def _peer_state_tracks(self) -> tuple[PeerTrack, ...]:
        """The peers' newest statuses as tracks (`safety.track_of_state` over the look-ahead), by agent id;
        rebuilt only for a status that is not the one the held track was built from."""
        cache, horizon, out = self._state_tracks, self.safety.limits.lookahead_s, []
        for i, st in sorted(self.peer_states.items()):
            c = cache.get(i)
            if c is None or c[0] is not st or c[1] != horizon:
                c = cache[i] = (st, horizon, track_of_state(i, st.time_pertaining, st.position_enu,  # type: ignore[arg-type]
                                                            st.velocity_enu, horizon))  # type: ignore[arg-type]
            out.append(c[2])
        if len(cache) > len(out):
            for i in [i for i in cache if i not in self.peer_states]:
                del cache[i]
        return tuple(out)

    def observe_status(self, st: schema.Status) -> str | None:
        """A peer's status: its reported position for the safety supervisor; why not, or None when kept."""
        sid = st.sender_agent_id
        if sid is None or sid == self.id:
            return f"status under {'no' if sid is None else 'our own'} agent id from {st.sender}"
        if st.position_enu is None or st.velocity_enu is None:
            return None  # no position yet: nothing to keep
        if not (self.bounds._inside(np.asarray(st.position_enu, float)[None, :], plausibility.AREA_SLACK_M)
                and self.bounds._speed_ok(np.asarray(st.velocity_enu, float))):
            return f"implausible status of agent {sid}: position far outside the area or speed above the limit"
        held = self.peer_states.get(sid)
        if held is None or st.time_pertaining >= held.time_pertaining:
            self.peer_states[sid] = st
        return None

    @property
    def busy(self) -> bool:
        return self._cur is not None

    @property
    def phase(self) -> Phase | None:
        return None if self._cur is None else self._cur.phase

    # ------------------------------------------------------------------ helpers
    def _mission_now(self, now: float) -> float:
        """Mission time of `now` (for the safety supervisor's ages and the messages' stamps): the newest tick's
        time, carried on by the wait clock in real time; in lock-step simulated time stands at the tick's time
        while the team works. 0 before the first tick."""
        if self._clock_ref is None:
            return 0.0
        t, at = self._clock_ref
        return t if self.cfg.lockstep else t + max(0.0, now - at)

    def _stamp(self, now: float, t: float) -> dict[str, Any]:
        return {"sender": str(self.id), "time_pertaining": max(0.0, t), "time_sent": max(0.0, self._mission_now(now))}

    def _event(self, out: list[Action], now: float, category: str, text: str, severity: str = "info",
               step: int | None = None) -> None:
        log.log(logging.WARNING if severity in ("warning", "error", "critical") else logging.INFO,
                "agent %d event %s: %s", self.id, category, text)
        t = self._mission_now(now)
        out.append(Publish("event", schema.Event(**self._stamp(now, t), category=category,  # type: ignore[arg-type]
                                                 severity=severity, text=text[:1000], step=step)))

    def _drop(self, out: list[Action], reason: str, key: str, count: bool = True) -> None:
        """A refused input; `count`: a message refused by admission (solver answers are not counted)."""
        if count:
            head = reason.split(":")[0][:60]
            self.dropped[head] = self.dropped.get(head, 0) + 1
        out.append(Dropped(reason, key))

    def _current_step(self) -> int | None:
        return self.last_tick

    # ------------------------------------------------------------------ handlers
    def _on_tick(self, tick: Tick, out: list[Action]) -> None:
        if self.last_tick is not None and tick.step <= self.last_tick:
            self._drop(out, f"replayed step: clock {tick.step} after {self.last_tick}", "tick")
            return
        if self._pending is not None and tick.step <= self._pending.step:
            self._drop(out, f"replayed step: clock {tick.step} after {self._pending.step}", "tick")
            return
        if self._cur is not None:
            self._pending = tick  # runs when the current step is done; an older waiting tick is skipped
            return
        self._start(tick, out)

    def _start(self, tick: Tick, out: list[Action]) -> None:
        self.last_tick = tick.step
        self._clock_ref = (tick.t, tick.now)
        if tick.state_enu is None:
            self._event(out, tick.now, "error", "no position from the autopilot yet", "warning", tick.step)
            out.append(StepDone(tick.step, 0.0, None))
            return
        state = np.asarray(tick.state_enu, float)
        if tick.t < self.mission.start_s - 1e-9:  # before the mission: hold where we are
            T = self.ps.horizon
            plan = schema.Plan(**self._stamp(tick.now, tick.t), step=tick.step,
                               positions_enu=tuple(map(tuple, np.tile(state[0:3], (T, 1)))),
                               velocities_enu=tuple(map(tuple, np.zeros((T, 3)))), solve_status="hold", solve_time_s=0.0)
            out.append(Publish("plan", plan))
            out.append(Adopt(tick.step, plan, None, state))
            self.my_plan, self.my_plan_time, self.fused_time = plan, tick.t, tick.t
            self.last_step = tick.step
            out.append(StepDone(tick.step, 0.0, None))
            return
        cur = _Step(tick.step, tick.t, tick.now, state, peers=tuple(sorted(self.live)))
        cur.mark = tick.now
        cur.deadline = tick.now + (self.cfg.peer_wait_s if self.cfg.lockstep else self.cfg.fuse_window_s / 4)
        cur.record = {"step": tick.step, "t": tick.t, "state_enu": [round(float(v), 3) for v in state]}
        self._cur = cur

    def _on_received(self, r: Received, out: list[Action]) -> None:
        msg = r.msg
        if isinstance(msg, schema.SimRadar) and not self.cfg.radar_per_step:
            self._radar_latest = (msg, r.now)
            return
        current = self._current_step()
        if isinstance(msg, schema.SimRadar) and self._cur is None and current is not None:
            current += 1  # between steps the next step's report may come before its tick
        v = self.store.admit(msg, current)
        if not v.accepted:
            self._drop(out, v.reason, r.key)
            if v.conflict:
                self._event(out, r.now, "error", v.reason, "warning", getattr(msg, "step", None))
            return
        sid = getattr(msg, "sender_agent_id", None)
        if sid is not None and sid in self.live:  # only team members (liveliness token) count as a peer link
            self.last_peer_time = self._mission_now(r.now)

    def _on_solved(self, s: Solved, out: list[Action]) -> None:
        cur = self._cur
        if cur is None or s.request_id != cur.request_id or cur.phase not in (Phase.PREDICT, Phase.SOLVE):
            self._drop(out, f"late solve: answer {s.request_id} after its deadline", "solver", count=False)
            return
        cur.record["solve_s" if cur.phase is Phase.SOLVE else "predict_s"] = s.now - cur.mark
        try:
            if cur.phase is Phase.PREDICT:
                self._predicted(cur, s.now, s.result if s.error is None else None, s.error, out)
            else:
                self._planned(cur, s.now, s.result, s.error, out)
        except (ValueError, np.linalg.LinAlgError) as exc:
            self._fail(cur, s.now, exc, out)

    # ------------------------------------------------------------------ the step's progress
    def _advance(self, now: float, out: list[Action]) -> None:
        """Move the step in progress on as far as its inputs (or the passing of its deadlines) allow."""
        while True:
            cur = self._cur
            if cur is None:
                if self._pending is None:
                    return
                tick, self._pending = self._pending, None
                self._start(replace(tick, now=max(tick.now, now)), out)
                continue
            phase = cur.phase
            try:
                if phase is Phase.RADAR:
                    if self.cfg.field_radar:
                        if self.cfg.lockstep and not field_radar.ready_for(self.field, cur.t) and now < cur.deadline:
                            break
                    elif self.cfg.radar_per_step and cur.step not in self.store.radar and now < cur.deadline:
                        break
                    self._estimate(cur, now, out)
                elif phase is Phase.ESTIMATES:
                    if now < cur.deadline and not all(self.store.settled("estimate", cur.step, i)
                                                      for i in cur.peers if i in self.live):
                        break
                    self._fuse(cur, now, out)
                elif phase is Phase.PLANS:
                    assert cur.slot is not None
                    if now < cur.deadline and not all(self.store.settled("plan", cur.step, i)
                                                      for i in cur.slot.earlier if i in self.live):
                        break
                    self._solve_p3(cur, now, out)
                else:  # PREDICT, SOLVE: the answer comes as Solved
                    if now < cur.deadline:
                        break
                    self._drop(out, f"solver timeout: {phase.value} of step {cur.step}", "solver", count=False)
                    if phase is Phase.PREDICT:
                        self._predicted(cur, now, None, "solver timeout", out)
                    else:
                        self._planned(cur, now, None, "solver timeout", out)
            except (ValueError, np.linalg.LinAlgError) as exc:
                self._fail(cur, now, exc, out)
            if self._cur is cur and cur.phase is phase:
                break  # waiting for a solve answer
        if self._cur is not None:
            out.append(WaitUntil(self._cur.deadline))

    def _enter(self, cur: _Step, phase: Phase, now: float, deadline: float) -> None:
        cur.phase, cur.mark, cur.deadline = phase, now, deadline

    def _estimate(self, cur: _Step, now: float, out: list[Action]) -> None:
        """Step 3: the particle filter, then publish our estimate (step 4's input for the team)."""
        cur.record["radar_wait_s"] = now - cur.mark
        pos = cur.state[0:3]
        Sigma: Array | None = None
        covered: Covered | None = None
        if self.cfg.field_radar:
            y, Sigma, covered = self._field_radar(cur, pos)
        else:
            if self.cfg.radar_per_step:
                r = self.store.radar.pop(cur.step, None)
            else:
                latest, self._radar_latest = self._radar_latest, None
                r = latest[0] if latest is not None and now - latest[1] <= self.dt else None
            y = None if r is None or not r.detected or r.measurement is None else np.asarray(r.measurement, float)
        cur.y = y
        probabilities: dict[str, float] | None = None
        if self.imm is not None:
            assert self.model_probabilities is not None and self.model_controls is not None
            belief = Belief(*self.fused, self.model_probabilities, self.model_particles)
            res = (self.imm.step(belief, self.model_controls, y, pos, self.rng, Sigma, covered) if self.tracking
                   else self.imm.initial_update(belief, y, pos, self.rng, Sigma, covered))
            self.model_particles = res.model_particles
            probabilities = {n: float(p) for n, p in zip(res.model_names, res.model_probabilities)}
        elif self.tracking:
            res = pipeline.local_estimate(self.filter, *self.fused, self.predicted_control, y, pos, self.rng, Sigma,
                                          covered)
        else:
            res = pipeline.initial_estimate(self.filter, *self.fused, y, pos, self.rng, Sigma, covered)
        self.tracking = True
        if res.degenerate:
            self._event(out, now, "error", "particle filter degenerate: kept the predicted prior", "warning", cur.step)
        if res.reseeded:
            self._event(out, now, "info", f"particle filter re-seeded {res.reseeded} particles from the "
                        f"{'return' if y is not None else 'miss'}", step=cur.step)
        cov, floored = pipeline.floor_cov(res.cov)
        cur.local = (res.mean, cov)
        cur.record.update(detected=y is not None, degenerate=res.degenerate, cov_floored=floored)
        if res.reseeded:
            cur.record["reseeded"] = res.reseeded
        motion = "p1" if self.motion_model == "p1" else "cv"
        if self.hypotheses is not None:
            motion = "p1" if any(h.kind == "p1" for h in self.hypotheses) else "cv"
        msg = schema.Estimate(
            **self._stamp(now, cur.t), step=cur.step, mean_enu=tuple(res.mean), covariance_enu=tuple(map(tuple, cov)),
            detected=y is not None, motion_model=motion, degenerate=res.degenerate,
            model_probabilities=probabilities)
        cur.own_estimate = msg
        out.append(Publish("estimate", msg))
        if y is not None:
            self._event(out, now, "detection", "target detected", step=cur.step)
        wait = self.cfg.peer_wait_s if self.cfg.lockstep else max(0.0, cur.start + self.cfg.fuse_window_s / 2 - now)
        self._enter(cur, Phase.ESTIMATES, now, now + wait)

    def _field_radar(self, cur: _Step, pos: Array) -> tuple[Array | None, Array | None, Covered | None]:
        """The field radar's verdict for this step against the prior the filter will predict (eq. state_prediction)."""
        model = self.filter.model
        mean, cov = self.fused
        if self.tracking:
            mean = model.step(mean, self.predicted_control)
            cov = model.Phi @ cov @ model.Phi.T + self.filter.Q
        verdict = field_radar.select(self.field, self.cfg.mounting, cur.t, pos, mean, cov, self.cfg.radar_max_age_s)
        cur.record.update(radar=verdict.kind, radar_clutter=verdict.clutter,
                          radar_refused=dict(self.field.refused))
        if verdict.ret is not None:
            cur.record["radar_age_s"] = round(verdict.ret.age_s, 4)
        return field_radar.filter_inputs(verdict, self.cfg.mounting)

    def _fuse(self, cur: _Step, now: float, out: list[Action]) -> None:
        """Step 4: covariance intersection over our estimate and the team's of this step; then ask for P1."""
        cur.record["fuse_wait_s"] = now - cur.mark
        assert cur.local is not None
        peers = {i: e for i, e in self.store.estimates.get(cur.step, {}).items()
                 if i in cur.peers}  # a sender without a liveliness token is not a member of the team
        if self.imm is None:
            ests: dict[int, tuple[Array, Array]] = {self.id: cur.local}
            for i, e in peers.items():
                ests[i] = (np.asarray(e.mean_enu), np.asarray(e.covariance_enu))
            self.fused = pipeline.fuse(ests)
            fused_ids = sorted(ests)
        else:  # every agent pools the broadcast probabilities, its own as sent, so every chain is the same
            assert cur.own_estimate is not None and self.model_probabilities is not None
            names, prior_p = self.imm.names, self.model_probabilities
            ests_m: dict[int, tuple[Array, Array, Array]] = {self.id: (*cur.local, pipeline.probabilities_of(
                names, cur.own_estimate.model_probabilities, prior_p))}
            for i, e in peers.items():
                ests_m[i] = (np.asarray(e.mean_enu), np.asarray(e.covariance_enu),
                             pipeline.probabilities_of(names, e.model_probabilities, prior_p))
            mean, cov, p = pipeline.fuse_with_models(ests_m)
            self.fused, self.model_probabilities = (mean, cov), p
            cur.record["model_probabilities"] = {n: round(float(v), 4) for n, v in zip(names, p)}
            fused_ids = sorted(ests_m)
        self.fused_time = cur.t
        cur.record["fused"] = fused_ids
        self._next_request += 1
        cur.request_id = self._next_request
        limit = self.mission.planner.time_limit_s if self.cfg.lockstep else self.cfg.per_solve_budget_s
        deadline = now + limit + self.cfg.solver_grace_s
        self._enter(cur, Phase.PREDICT, now, deadline)
        request: pipeline.SolveRequest
        if self.hypotheses is None:
            request = pipeline.P1Request(self.tm, self.fused[0], self.ps.horizon, self.cfg.per_solve_budget_s)
        else:
            request = pipeline.P1GoalsRequest(self.tm, self.fused[0], pipeline.branch_goals(self.tm, self.hypotheses),
                                              self.ps.horizon, self.cfg.per_solve_budget_s)
        out.append(Solve(cur.request_id, request, deadline))

    def _predicted(self, cur: _Step, now: float, answer: Any, error: str | None, out: list[Action]) -> None:
        """Step 5: the target's predicted trajectory; then the slot schedule and the wait for earlier plans."""
        T = self.ps.horizon
        if self.hypotheses is not None:
            self._predicted_mixture(cur, now, answer, error, out)
        else:
            if error is not None or answer is None:
                self._event(out, now, "error", f"P1 prediction: {error}; near-constant-velocity model", "warning",
                            cur.step)
                controls, model = np.zeros((T, 3)), "cv"
            else:
                controls, model = answer
            controls = np.asarray(controls, float)
            self.predicted_control, self.motion_model = controls[0], model
            means, _ = pipeline.predict_target(self.tm, *self.fused, controls, model)
            cur.prediction = self.prediction = means[:, 0:3]
            cur.record["motion_model"] = model
        slot = schedule(cur.peers, self.id, cur.t, self.dt, self.cfg.per_solve_budget_s, fuse_s=self.cfg.fuse_window_s)
        cur.slot = slot
        if self.cfg.lockstep:
            deadline = now + self.cfg.peer_wait_s * (1 + slot.index)
        else:
            deadline = cur.start + (slot.opens - cur.t)
        self._enter(cur, Phase.PLANS, now, deadline)

    def _predicted_mixture(self, cur: _Step, now: float, answer: Any, error: str | None, out: list[Action]) -> None:
        """Step 5 with the IMM: P1 toward each p1 hypothesis' goal, the mixture prediction (docs/tracking.md)."""
        assert self.hypotheses is not None and self.model_probabilities is not None
        T = self.ps.horizon
        K = sum(h.kind == "p1" for h in self.hypotheses)
        if error is not None or answer is None:
            if K:
                self._event(out, now, "error", f"P1 prediction: {error}; p1 hypotheses with u = 0", "warning",
                            cur.step)
            p1_controls, models = np.zeros((K, T, 3)), ("cv",) * K
        else:
            p1_controls, models = answer
        mix, self.model_controls = pipeline.mixture_prediction(self.hypotheses, *self.fused, self.model_probabilities,
                                                               np.asarray(p1_controls, float).reshape(K, T, 3))
        self.motion_model = "imm"
        cur.prediction = self.prediction = mix.means[:, 0:3]
        cur.record["motion_model"] = "cv" if K and all(m == "cv" for m in models) else "imm"

    def _peer_plans(self, cur: _Step) -> dict[int, Array]:
        """This step's plans of earlier agents; for later (and late earlier) ones their last plan shifted."""
        T = self.ps.horizon
        peers: dict[int, Array] = {}
        cur.late_peers = 0
        for i in cur.peers:
            p = self.store.plan(cur.step, i) if i < self.id else None
            if p is not None and len(p.positions_enu) == T:
                peers[i] = np.asarray(p.positions_enu, float)
                continue
            cur.late_peers += i < self.id
            last = self.store.last_plan.get(i)
            if last is None or len(last.positions_enu) != T or last.step > cur.step:
                continue
            pos, vel = np.asarray(last.positions_enu, float), np.asarray(last.velocities_enu, float)
            for _ in range(max(1, cur.step - last.step)):
                pos, vel = predicted_plan(pos, vel, self.dt)
            peers[i] = pos
        return peers

    def _solve_p3(self, cur: _Step, now: float, out: list[Action]) -> None:
        """Step 6: P3 with the peers' plans (docs/architecture.md "One planning step", 6)."""
        assert cur.prediction is not None and cur.slot is not None
        cur.record["plan_wait_s"] = now - cur.mark
        peers = self._peer_plans(cur)
        limit = self.mission.planner.time_limit_s if self.cfg.lockstep else cur.slot.budget_s
        if self.cfg.lockstep:
            deadline = now + limit + self.cfg.solver_grace_s
        else:
            deadline = max(now, cur.start + (cur.slot.deadline - cur.t)) + self.cfg.solver_grace_s
        self._next_request += 1
        cur.request_id = self._next_request
        self._enter(cur, Phase.SOLVE, now, deadline)
        out.append(Solve(cur.request_id, pipeline.P3Request(
            self.ps, cur.state, cur.prediction, self.tm.goal, peers, limit,
            pipeline.shifted_controls(self.my_controls, self.ps.horizon)), deadline))

    def _planned(self, cur: _Step, now: float, result: Any, error: str | None, out: list[Action]) -> None:
        """The P3 answer, or the fallback: the previous plan shifted, else hold (docs/architecture.md "One planning step")."""
        T = self.ps.horizon
        if error is None and not isinstance(result, pipeline.P3Outcome):
            error = f"not a P3 answer: {type(result).__name__}"
        usable = error is None and result.usable
        why = error if error is not None else f"P3 {result.status} ({result.message[:200]})"
        if usable:
            positions, velocities, status = result.positions, result.velocities, result.status
            self.my_controls = result.controls
            self.solver_failed = False
            if status == "recovery":  # hard constraints left no plan: fly the safest one (docs/planner.md)
                cur.record["recovery"] = result.message[:200]
                self._event(out, now, "safety", f"P3 recovery plan: {result.message[:200]}", "warning", cur.step)
        else:
            self.my_controls = None
            if self.my_plan is not None and len(self.my_plan.positions_enu) == T:
                positions, velocities = predicted_plan(np.asarray(self.my_plan.positions_enu),
                                                       np.asarray(self.my_plan.velocities_enu), self.dt)
                status = "shifted"
                self._event(out, now, "error", f"{why}: flying the shifted previous plan", "warning", cur.step)
            else:
                positions, velocities = constant_velocity_plan(np.concatenate([cur.state[0:3], np.zeros(3)]), T, self.dt)
                status = "hold"
                self.solver_failed = True
                self._event(out, now, "error", f"{why}: holding", "error", cur.step)
        solve_time = result.solve_time_s if isinstance(result, pipeline.P3Outcome) else 0.0
        plan = schema.Plan(**self._stamp(now, cur.t), step=cur.step, positions_enu=tuple(map(tuple, positions)),
                           velocities_enu=tuple(map(tuple, velocities)), solve_status=status,
                           solve_time_s=solve_time, predicted=status == "shifted")
        out.append(Publish("plan", plan))
        out.append(Adopt(cur.step, plan, self.my_controls if usable else None, cur.state))
        self.my_plan, self.my_plan_time = plan, cur.t
        cur.record.update(status=status, solver_s=solve_time, peers=list(cur.peers), late_peers=cur.late_peers,
                          objective=result.objective if usable else None)
        self._finish(cur, now, out, cur.record)

    def _fail(self, cur: _Step, now: float, exc: Exception, out: list[Action]) -> None:
        self.solver_failed = True
        log.exception("agent %d step %d failed", self.id, cur.step)
        self._event(out, now, "error", f"step {cur.step} failed: {exc}", "error", cur.step)
        self._finish(cur, now, out, None)

    def _finish(self, cur: _Step, now: float, out: list[Action], record: dict[str, Any] | None) -> None:
        duration = now - cur.start
        if record is not None:
            record["duration_s"] = duration
        self.store.forget_before(cur.step)
        self.last_step = cur.step
        self._cur = None
        out.append(StepDone(cur.step, duration, record))

