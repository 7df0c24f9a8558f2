"""The console's model of the team: merge wire messages, judge staleness, compute team metrics. Pure.

Inputs are decoded schema messages and liveliness changes, each with the
console's receive time `now` (the console's own clock, passed in: staleness is
judged on the time the console last heard from an agent, not on the mission
clock, which runs faster than real time in lock-step SITL). Output is a
JSON-ready snapshot for the web page and the terminal table.

An agent's card is ``ok`` while its status keeps coming, ``stale`` after
`stale_after_s` without one, and ``lost`` after `lost_after_s` or at once when
its liveliness token ``alive/<id>`` goes. Beside it, each vehicle's own MAVLink
(`gcs.vehicles.VehicleSeen`, passed in per agent) is judged on its heartbeat age
and the card (`gcs.cards.judge`) flags where the two sources disagree. The
snapshot's ``mission`` says whether the run is live, over or a replay.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from companion import schema
from companion.core.estimation.prediction import predict_trajectory
from companion.core.models import PointMassModel
from companion.frames import GeodeticOrigin
from companion.pipeline import fuse
from gcs import cards
from gcs.vehicles import EXPECTED_MODES, VehicleSeen, Verdict, verify

#: χ²(2) quantile for a 95 % confidence ellipse
CHI2_2_95 = 5.991464547107979
MAX_EVENTS = 500
MAX_METRIC_STEPS = 300


@dataclass(frozen=True)
class Geometry:
    """What the map draws that does not move: geofence, obstacles, goal; and R, Δt, T for drawing and prediction."""

    area_min: tuple[float, float, float] = (0.0, 0.0, 0.0)
    area_max: tuple[float, float, float] = (300.0, 300.0, 100.0)
    obstacles: tuple[tuple[tuple[float, ...], tuple[float, ...]], ...] = ()
    goal: tuple[float, float, float] | None = None
    goal_size: tuple[float, float, float] = (20.0, 20.0, 20.0)
    radius_m: float = 20.0
    dt_s: float = 1.0
    horizon: int = 5
    mass_kg: float = 3.25
    Q_diag: tuple[float, ...] = (1.0, 1.0, 1.0, 0.5, 0.5, 0.5)
    origin: GeodeticOrigin | None = None  # the mission frame's geodetic origin: places MAVLink positions
    known: bool = False  # from a mission file (else the defaults, and the emergency path cannot check geometry)

    def to_json(self) -> dict[str, Any]:
        return {"area_min": list(self.area_min), "area_max": list(self.area_max),
                "obstacles": [[list(a), list(b)] for a, b in self.obstacles],
                "goal": None if self.goal is None else list(self.goal), "goal_size": list(self.goal_size),
                "radius_m": self.radius_m, "dt_s": self.dt_s, "horizon": self.horizon}


def geometry_from_mission(m: Any) -> Geometry:
    """A Geometry from a `companion.mission.MissionIn`."""
    t = m.target
    return Geometry(tuple(m.area.min), tuple(m.area.max), tuple((tuple(o.min), tuple(o.max)) for o in m.obstacles),
                    None if t.goal_m is None else tuple(t.goal_m), tuple(t.goal_size_m), m.radar.range_m, m.dt_s,
                    m.planner.horizon, t.vehicle.mass_kg, tuple(t.Q_diag), m.geodetic_origin(), True)


def covariance_ellipse(P_xy: np.ndarray, chi2: float = CHI2_2_95) -> tuple[float, float, float]:
    """(semi-major, semi-minor, angle of the major axis from +x, rad) of {d: dᵀ P⁻¹ d ≤ chi2}."""
    P = 0.5 * (np.asarray(P_xy, float) + np.asarray(P_xy, float).T)
    w, V = np.linalg.eigh(P)
    w = np.clip(w, 0.0, None)
    a, b = math.sqrt(chi2 * w[1]), math.sqrt(chi2 * w[0])
    angle = math.atan2(V[1, 1], V[0, 1])
    return a, b, angle


def interference_pairs(positions: dict[int, np.ndarray], radius_m: float) -> list[tuple[int, int]]:
    """Ordered pairs (i, j), i ≠ j, with agent i inside agent j's sphere of radius R (equal radii: both orders)."""
    ids = sorted(positions)
    out = []
    for i in ids:
        for j in ids:
            if i != j and float(np.linalg.norm(positions[i] - positions[j])) < radius_m:
                out.append((i, j))
    return out


@dataclass
class AgentView:
    agent_id: int
    alive: bool | None = None  # liveliness: True / False, None = never seen a token
    alive_changed_at: float | None = None
    status: schema.Status | None = None
    status_at: float | None = None
    estimate: schema.Estimate | None = None
    estimate_at: float | None = None
    plan: schema.Plan | None = None
    plan_at: float | None = None
    heading_rad: float | None = None
    state: str = "unknown"

    def judge(self, now: float, stale_s: float, lost_s: float) -> str:
        """ok / stale / lost / unknown: the age of the last status (≥ 2 Hz), or lost once the token went."""
        if self.alive is False:
            return "lost"
        if self.status_at is None:
            return "stale" if self.alive else "unknown"  # a token but no status yet / never heard
        age = now - self.status_at
        if age > lost_s:
            return "lost"
        if age > stale_s:
            return "stale"
        return "ok"


@dataclass
class MetricRow:
    step: int
    detections: int = 0  # agents whose radar detected the target this step (their estimate's flag)
    interference: int = 0  # ordered pairs; from truth when the source is a simulation, else from positions
    jamming_truth: int | None = None  # agents with the true target within R (simulation only)
    tracking_error_m: float | None = None  # ‖fused − true position‖ (simulation only)

    def to_json(self) -> dict[str, Any]:
        return {"step": self.step, "detections": self.detections, "interference": self.interference,
                "jamming_truth": self.jamming_truth, "tracking_error_m": self.tracking_error_m}


@dataclass
class LogEntry:
    seq: int
    at: float
    source: str  # "1".."255", "console", "bridge"
    category: str
    severity: str
    text: str
    step: int | None = None

    def to_json(self) -> dict[str, Any]:
        return {"seq": self.seq, "at": self.at, "source": self.source, "category": self.category,
                "severity": self.severity, "text": self.text, "step": self.step}


@dataclass
class TeamModel:
    """Everything the console knows about the team, updated message by message."""

    mission: str
    geometry: Geometry = field(default_factory=Geometry)
    stale_after_s: float = 1.5
    lost_after_s: float = 2.0
    agents: dict[int, AgentView] = field(default_factory=dict)
    clock: schema.SimClock | None = None
    truth: schema.SimTruth | None = None
    truth_at: float | None = None
    truth_events: schema.SimTruthEvents | None = None
    estimates: dict[int, dict[int, schema.Estimate]] = field(default_factory=dict)  # step -> id -> local estimate
    fused: tuple[int, np.ndarray, np.ndarray, tuple[int, ...]] | None = None  # step, μ, P, ids
    fused_at: float | None = None
    truth_by_step: dict[int, np.ndarray] = field(default_factory=dict)
    metrics: dict[int, MetricRow] = field(default_factory=dict)
    events: deque[LogEntry] = field(default_factory=lambda: deque(maxlen=MAX_EVENTS))
    dropped: int = 0
    vehicle_stale_s: float = 2.5  # autopilot heartbeats are 1 Hz
    vehicle_lost_s: float = 5.0
    signing: bool = False  # the MAVLink links are signed with the team key
    replay: bool = False  # the feed is a recording: show it as such, offer no commands
    links: set[int] = field(default_factory=set)  # agents with a MAVLink link configured
    #: agent -> last emergency action, when, and whether the vehicle has been in its mode since
    commanded: dict[int, tuple[str, float, bool]] = field(default_factory=dict)
    goal_set: tuple[tuple[float, float, float], float] | None = None  # the operator's goal, when it was accepted
    vehicle_states: dict[int, str] = field(default_factory=dict)
    clock_at: float | None = None
    #: a simulation clock silent this long: the run is over or stuck
    clock_stopped_s: float = 5.0
    _seq: int = 0

    # ------------------------------------------------------------------ input
    def agent(self, agent_id: int) -> AgentView:
        if agent_id not in self.agents:
            self.agents[agent_id] = AgentView(agent_id)
        return self.agents[agent_id]

    def log(self, now: float, source: str, category: str, severity: str, text: str, step: int | None = None) -> None:
        self._seq += 1
        self.events.append(LogEntry(self._seq, now, source, category, severity, text[:1000], step))

    def on_sample(self, key: str, data: bytes, now: float) -> None:
        """One Zenoh sample: decode, check its key, merge. A bad one is dropped and counted, never raised."""
        try:
            msg = schema.decode_from(key, data)
        except schema.SchemaError:
            self.dropped += 1
            return
        self.on_message(msg, now)

    def on_message(self, msg: Any, now: float) -> None:
        sid = msg.sender_agent_id
        if isinstance(msg, schema.Status) and sid is not None:
            a = self.agent(sid)
            a.status, a.status_at = msg, now
            if msg.velocity_enu is not None and math.hypot(msg.velocity_enu[0], msg.velocity_enu[1]) > 0.5:
                a.heading_rad = math.atan2(msg.velocity_enu[1], msg.velocity_enu[0])
        elif isinstance(msg, schema.Plan) and sid is not None:
            a = self.agent(sid)
            if a.plan is None or msg.step >= a.plan.step:
                a.plan, a.plan_at = msg, now
        elif isinstance(msg, schema.Estimate) and sid is not None:
            self._on_estimate(sid, msg, now)
        elif isinstance(msg, schema.Event) and sid is not None:
            self.agent(sid)
            self.log(now, str(sid), msg.category, msg.severity, msg.text, msg.step)
        elif isinstance(msg, schema.SimClock):
            self.clock, self.clock_at = msg, now
        elif isinstance(msg, schema.SimTruth):
            self.truth, self.truth_at = msg, now
            self.truth_by_step[msg.step] = np.asarray(msg.target_state_enu, float)
            self._prune(self.truth_by_step, msg.step)
            self._update_error(msg.step)
        elif isinstance(msg, schema.SimTruthEvents):
            self.truth_events = msg
            row = self._row(msg.step)
            row.jamming_truth = len(msg.jamming)
            row.interference = len(msg.interference)

    def on_alive(self, agent_id: int, alive: bool, now: float) -> None:
        a = self.agent(agent_id)
        if a.alive == alive:
            return
        a.alive, a.alive_changed_at = alive, now
        self.log(now, "console", "info" if alive else "safety", "info" if alive else "critical",
                 f"agent {agent_id} {'joined (liveliness token)' if alive else 'liveliness token gone'}")

    def _on_estimate(self, sid: int, msg: schema.Estimate, now: float) -> None:
        a = self.agent(sid)
        if a.estimate is None or msg.step >= a.estimate.step:
            a.estimate, a.estimate_at = msg, now
        self.estimates.setdefault(msg.step, {})[sid] = msg
        self._prune(self.estimates, msg.step)
        row = self._row(msg.step)
        row.detections = sum(1 for e in self.estimates[msg.step].values() if e.detected)
        if self.truth_events is None or self.truth_events.step < msg.step - 2:  # no simulation: from positions
            pos = {i: np.asarray(v.status.position_enu, float) for i, v in self.agents.items()
                   if v.status is not None and v.status.position_enu is not None and v.state != "lost"}
            row.interference = len(interference_pairs(pos, self.geometry.radius_m))
        if self.fused is None or msg.step >= self.fused[0]:
            ests = self.estimates[msg.step]
            fm, fP = fuse({i: (np.asarray(e.mean_enu), np.asarray(e.covariance_enu)) for i, e in sorted(ests.items())})
            self.fused, self.fused_at = (msg.step, fm, fP, tuple(sorted(ests))), now
            self._update_error(msg.step)

    def _row(self, step: int) -> MetricRow:
        if step not in self.metrics:
            self.metrics[step] = MetricRow(step)
            self._prune(self.metrics, step, MAX_METRIC_STEPS)
        return self.metrics[step]

    def _update_error(self, step: int) -> None:
        if self.fused is not None and self.fused[0] == step and step in self.truth_by_step:
            self._row(step).tracking_error_m = float(np.linalg.norm(self.fused[1][0:3] - self.truth_by_step[step][0:3]))

    @staticmethod
    def _prune(d: dict[int, Any], step: int, keep: int = 5) -> None:
        for k in [k for k in d if k <= step - keep]:
            del d[k]

    # ------------------------------------------------------------------ judging
    def tick(self, now: float, vehicles: dict[int, VehicleSeen | None] | None = None) -> None:
        """Re-judge every agent's card at `now`; a change of state of either source is an event in the log."""
        for a in self.agents.values():
            new = a.judge(now, self.stale_after_s, self.lost_after_s)
            if new != a.state:
                if a.state != "unknown" or new != "ok":
                    sev = {"ok": "info", "stale": "warning", "lost": "critical"}.get(new, "info")
                    self.log(now, "console", "safety" if new != "ok" else "info", sev,
                             f"agent {a.agent_id} is {new}")
                a.state = new
        for aid, v in (vehicles or {}).items():
            new = self._vehicle_json(v, now)["state"] if v is not None else "unknown"
            old = self.vehicle_states.get(aid, "unknown")
            if new != old:
                if old != "unknown" or new != "ok":
                    sev = {"ok": "info", "stale": "warning", "lost": "critical"}.get(new, "info")
                    text = {"lost": "MAVLink link LOST", "stale": "MAVLink heartbeat late",
                            "ok": "MAVLink link back"}.get(new, new)
                    self.log(now, "console", "safety" if new != "ok" else "info", sev, f"vehicle {aid}: {text}")
                self.vehicle_states[aid] = new

    def _vehicle_json(self, v: VehicleSeen, now: float) -> dict[str, Any]:
        return v.to_json(now, self.geometry.origin, self.vehicle_stale_s, self.vehicle_lost_s)

    def position_gap_m(self, agent_id: int, v: VehicleSeen | None, now: float) -> float | None:
        """Companion's last position against the vehicle's own positions of the 2 s before it arrived (None: the
        companion is not fresh, or no MAVLink positions then)."""
        a = self.agents.get(agent_id)
        if v is None or a is None or a.status is None or a.status.position_enu is None or a.status_at is None or \
                a.judge(now, self.stale_after_s, self.lost_after_s) != "ok":
            return None
        return v.gap_m(self.geometry.origin, tuple(a.status.position_enu), a.status_at - 2.0, a.status_at + 0.2)

    def verify_vehicle(self, agent_id: int, v: VehicleSeen | None, now: float, gap_m: float | None = None) -> Verdict:
        """Is `v` this mission's vehicle for `agent_id`? (`gcs.vehicles.verify` with this model's geometry and
        the companion's last position while its status is fresh.)"""
        g = self.geometry
        return verify(v, agent_id, now, signing=self.signing, origin=g.origin if g.known else None,
                      area_min=g.area_min if g.known else None, area_max=g.area_max if g.known else None,
                      companion_gap_m=self.position_gap_m(agent_id, v, now) if gap_m is None else gap_m,
                      lost_s=self.vehicle_lost_s)

    def on_emergency(self, agent_id: int, action: str, now: float) -> None:
        """An emergency action was acknowledged: the card watches for the mode it should bring."""
        self.commanded[agent_id] = (action, now, False)

    def on_goal_set(self, goal_enu: tuple[float, float, float], now: float) -> None:
        """The team accepted a new assumed destination for the target: the map draws it from now on."""
        self.goal_set = (goal_enu, now)

    def mission_state(self, now: float) -> dict[str, Any]:
        """live / ended / stopped / silent / waiting (and whether a replay), with the banner text the page and
        the table show."""
        heard = [a.status_at for a in self.agents.values() if a.status_at is not None]
        last = max(heard) if heard else None
        if self.clock is not None and self.clock.final:
            st, text = "ended", f"MISSION OVER at step {self.clock.step} (t = {self.clock.sim_time_s:.0f} s)"
        elif self.truth is not None and self.truth.target_landed:
            st, text = "ended", f"MISSION OVER: the target landed (step {self.truth.step})"
        elif self.clock_at is not None and now - self.clock_at > self.clock_stopped_s:
            st, text = "stopped", (f"SIMULATION CLOCK STOPPED at step {self.clock.step if self.clock else '?'} "
                                   f"({now - self.clock_at:.0f} s ago): the run is over or stuck")
        elif self.vehicle_states and all(v == "lost" for v in self.vehicle_states.values()):
            st, text = "silent", "ALL VEHICLE LINKS LOST"
        elif last is None:
            st, text = "waiting", "nothing heard from the team yet"
        elif now - last > self.lost_after_s:
            st, text = "silent", f"NO COMPANION HEARD for {now - last:.0f} s"
        else:
            st, text = "live", ""
        if self.replay:
            text = ("REPLAY of a recording: no commands. " + text).strip()
        return {"state": st, "replay": self.replay, "text": text,
                "last_heard_age_s": None if last is None else now - last}

    def predicted_track(self) -> np.ndarray | None:
        """Positions (T, 3) of a constant-velocity prediction from the fused estimate (drag-free eq. PhiGamma, u = 0).

        The companions predict with the target's P1 controls toward its goal; the
        console only draws where the target is heading, so the cheap model will do.
        """
        if self.fused is None:
            return None
        g = self.geometry
        model = PointMassModel(g.dt_s, 0.0, g.mass_kg)
        means, _ = predict_trajectory(model, self.fused[1], self.fused[2], np.zeros((g.horizon, 3)), np.diag(g.Q_diag))
        return means[:, 0:3]

    def snapshot(self, now: float, events_after: int = 0,
                 vehicles: dict[int, VehicleSeen | None] | None = None) -> dict[str, Any]:
        """JSON-ready view of the whole team at `now` (what the page and the terminal table show).

        `vehicles`: what each agent's autopilot says on the console's MAVLink link (None: not heard).
        Only log entries with a sequence number above `events_after` are included (the page keeps its own log).
        """
        vehicles = vehicles or {}
        for aid in vehicles:
            self.agent(aid)
        self.tick(now, vehicles)
        jam_truth: set[int] | None = None
        intf: set[int] = set()
        te = self.truth_events
        if te is not None and self.truth is not None and te.step >= self.truth.step - 1:
            jam_truth = set(te.jamming)
            intf = {i for pair in te.interference for i in pair}
        else:
            pos = {i: np.asarray(v.status.position_enu, float) for i, v in self.agents.items()
                   if v.status is not None and v.status.position_enu is not None and v.state != "lost"}
            intf = {i for pair in interference_pairs(pos, self.geometry.radius_m) for i in pair}
        agents = []
        for aid in sorted(self.agents):
            a = self.agents[aid]
            s, p, e = a.status, a.plan, a.estimate
            agents.append({
                "id": aid, "state": a.state, "alive": a.alive,
                "status_age_s": None if a.status_at is None else now - a.status_at,
                "mode": s.mode if s else None, "armed": s.armed if s else None,
                "autopilot_link_ok": s.autopilot_link_ok if s else None,
                "battery_fraction": s.battery_fraction if s else None,
                "safety_state": s.safety_state if s else None,
                "position": list(s.position_enu) if s and s.position_enu else None,
                "velocity": list(s.velocity_enu) if s and s.velocity_enu else None,
                "heading_rad": a.heading_rad,
                "peers_alive": list(s.peers_alive) if s else [],
                "last_step": s.last_step if s else None,
                "last_step_duration_s": s.last_step_duration_s if s else None,
                "plan_step": p.step if p else None, "plan_age_s": None if a.plan_at is None else now - a.plan_at,
                "solve_time_s": p.solve_time_s if p else None, "solve_status": p.solve_status if p else None,
                "plan": [list(x) for x in p.positions_enu] if p else [],
                "detected": bool(e.detected) if e else False,
                "jamming": (aid in jam_truth) if jam_truth is not None else bool(e and e.detected),
                "interfering": aid in intf,
            })
            card = agents[-1]
            v = vehicles.get(aid)
            vj = None if v is None else self._vehicle_json(v, now)
            card["vehicle"] = vj
            card["has_link"] = aid in self.links or aid in vehicles
            gap = self.position_gap_m(aid, v, now)
            verdict = self.verify_vehicle(aid, v, now, gap) if card["has_link"] else None
            card["verified"] = None if verdict is None else {"ok": verdict.ok, "reason": verdict.reason}
            if aid in self.commanded and vj is not None and vj["mode"] in EXPECTED_MODES[self.commanded[aid][0]]:
                self.commanded[aid] = self.commanded[aid][:2] + (True,)
            card["commanded"] = None if aid not in self.commanded else {
                "action": self.commanded[aid][0], "age_s": now - self.commanded[aid][1],
                "reached": self.commanded[aid][2]}
            card["card"] = cards.judge(card, vj, card["has_link"], self.commanded.get(aid),
                                       None if verdict is None else (verdict.ok, verdict.reason), now,
                                       gap).to_json()
        est = None
        if self.fused is not None:
            step, m, P, ids = self.fused
            a_, b_, ang = covariance_ellipse(P[0:2, 0:2])
            track = self.predicted_track()
            est = {"step": step, "mean": [float(x) for x in m], "ellipse": {"a": a_, "b": b_, "angle": ang},
                   "sigma_z": math.sqrt(max(0.0, float(P[2, 2]))), "agents": list(ids),
                   "age_s": None if self.fused_at is None else now - self.fused_at,
                   "predicted": [] if track is None else track.tolist(),
                   "stale": self.fused_at is None or now - self.fused_at > self.lost_after_s}
        truth = None
        if self.truth is not None:
            t = self.truth
            truth = {"step": t.step, "target": list(t.target_state_enu), "landed": t.target_landed,
                     "agents": {str(x.agent_id): {"state": list(x.state_enu), "mode": x.mode, "armed": x.armed}
                                for x in t.agents},
                     "age_s": None if self.truth_at is None else now - self.truth_at}
        clock = None if self.clock is None else {"step": self.clock.step, "time_s": self.clock.sim_time_s,
                                                  "mode": self.clock.mode, "final": self.clock.final}
        geometry = self.geometry.to_json()
        geometry["goal_source"] = "mission file" if self.geometry.goal is not None else None
        if self.goal_set is not None:
            geometry["goal"], geometry["goal_source"] = list(self.goal_set[0]), "operator"
        return {"mission": self.mission, "now": now, "geometry": geometry, "clock": clock,
                "run": self.mission_state(now), "pairs": self._pairs(),
                "agents": agents, "estimate": est, "truth": truth,
                "metrics": [self.metrics[k].to_json() for k in sorted(self.metrics)],
                "events": [e.to_json() for e in self.events if e.seq > events_after], "dropped": self.dropped}

    def _pairs(self) -> dict[str, list[list[int]]]:
        """The jamming graph: who jams the target, which ordered pairs interfere (truth when simulated)."""
        te = self.truth_events
        if te is not None and self.truth is not None and te.step >= self.truth.step - 1:
            return {"jamming": [[i] for i in sorted(te.jamming)],
                    "interference": sorted([list(p) for p in te.interference])}
        pos = {i: np.asarray(v.status.position_enu, float) for i, v in self.agents.items()
               if v.status is not None and v.status.position_enu is not None and v.state != "lost"}
        return {"jamming": [[i] for i, v in sorted(self.agents.items()) if v.estimate is not None and v.estimate.detected
                            and v.state == "ok"],
                "interference": [list(p) for p in interference_pairs(pos, self.geometry.radius_m)]}

    def live_ids(self) -> set[int]:
        """Agents expected to answer a team command: liveliness token present, or not lost."""
        return {i for i, a in self.agents.items() if a.alive is True or (a.alive is None and a.state in ("ok", "stale"))}
