"""Safety supervisor (sans-I/O): every setpoint passes through it (docs/architecture.md, "Safety supervisor").

Inputs are plain values plus `now`; outputs are a decision (what to stream or
command) and events. No sockets, no clocks: the service feeds it, tests drive it.

Rules, in priority order:
1. autopilot heartbeat lost            -> STOPPED: stop streaming, raise (the autopilot's own failsafe acts)
2. operator hold / return / land       -> that mode until the operator engages again;
   a mode change the companion did not command (an operator's LAND/RTL over MAVLink, a pilot's
   manual mode; `take_over`) -> TAKEN_OVER: nothing streamed, nothing engaged until `engage`
3. stale estimate, no plan in time, lost peer link, solver error
                                       -> HOLD (zero velocity); cleared automatically when the cause clears
4. HOLD longer than `hold_timeout_s`   -> the configured fault action (return or land)
Every setpoint that is streamed is clamped elementwise to the speed limit,
slowed so that it cannot leave the geofence, go below the minimum altitude or
enter an obstacle's keep-out box within the look-ahead time, and stripped of any component
that closes on a peer (its reported position when fresh, else its latest plan, at `now`) when the straight projection over
the look-ahead comes within `min_separation_m + peer_margin_m`; inside `min_separation_m` it
opens the distance at `peer_open_m_s`. The fence, floor and keep-outs are applied after the peers
and win over them.
"""
from __future__ import annotations

import bisect
import enum
import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


class Mode(str, enum.Enum):
    IDLE = "idle"  # not engaged: nothing streamed
    TRACKING = "tracking"
    HOLD = "hold"
    RETURN = "return"
    LAND = "land"
    STOPPED = "stopped"  # autopilot link lost: nothing streamed
    TAKEN_OVER = "taken_over"  # someone else commanded the autopilot: nothing streamed until `engage`


class FaultAction(str, enum.Enum):
    HOLD = "hold"
    RETURN = "return"
    LAND = "land"


@dataclass(frozen=True)
class SafetyLimits:
    v_max_m_s: float  # elementwise speed limit (paper: |ṡ| <= v_max per axis)
    geofence_min_enu_m: tuple[float, float, float]
    geofence_max_enu_m: tuple[float, float, float]
    min_altitude_m: float
    keepouts: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...] = ()  # (min, max) boxes, already inflated
    lookahead_s: float = 2.0
    fence_margin_m: float = 2.0
    min_separation_m: float = 0.0  # d_min from every peer (0: peers not checked)
    peer_margin_m: float = 1.5  # act when the projection comes within d_min + this (vehicle radius + tracking margin)
    peer_open_m_s: float = 1.0  # inside d_min: the rate at which the distance is opened
    peer_max_age_s: float = 5.0  # a peer track whose newest point is older than this is ignored
    peer_state_max_age_s: float = 1.0  # a peer's reported position younger than this replaces its plan

    def __post_init__(self) -> None:
        if not self.v_max_m_s > 0:
            raise ValueError("v_max_m_s must be positive")
        lo, hi = np.array(self.geofence_min_enu_m), np.array(self.geofence_max_enu_m)
        if not np.all(hi - lo > 2 * self.fence_margin_m):
            raise ValueError("geofence must be larger than twice the fence margin on every axis")
        if not self.lookahead_s > 0:
            raise ValueError("lookahead_s must be positive")
        for k in ("min_separation_m", "peer_margin_m", "peer_open_m_s", "peer_max_age_s", "peer_state_max_age_s"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{k} must be finite and non-negative, got {v}")


@dataclass(frozen=True)
class PeerTrack:
    """A peer's expected positions over time (mission clock, s; ENU, m): its latest plan as a polyline.

    Immutable: the arrays are read-only copies, and the points, the segment velocities and the first and
    last times are also kept as plain floats (`at` runs at every setpoint for every peer; on 3-vectors
    Python floats cost a fraction of numpy's per-call overhead, with the same IEEE operations in the same
    order, so the same bits)."""

    agent_id: int
    times_s: Array  # (K,), increasing
    positions_enu_m: Array  # (K, 3)
    start_s: float = field(init=False, repr=False, compare=False)  # times_s[0]
    end_s: float = field(init=False, repr=False, compare=False)  # times_s[-1]
    _t: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _p: tuple[tuple[float, float, float], ...] = field(init=False, repr=False, compare=False)
    _v: tuple[tuple[float, float, float], ...] = field(init=False, repr=False, compare=False)  # segment k's velocity

    def __post_init__(self) -> None:
        t, p = np.array(self.times_s, float), np.array(self.positions_enu_m, float)
        tl = tuple(t.tolist()) if t.ndim == 1 else ()
        pl = tuple(tuple(r) for r in p.tolist()) if p.shape == (t.size, 3) else ()
        if not tl or not pl or not (all(map(math.isfinite, tl)) and all(math.isfinite(x) for r in pl for x in r)):
            raise ValueError(f"peer {self.agent_id}: times_s (K,) and positions_enu_m (K, 3) must be finite")
        if any(t1 - t0 <= 0 for t0, t1 in zip(tl, tl[1:])):
            raise ValueError(f"peer {self.agent_id}: times_s must increase")
        t.flags.writeable = p.flags.writeable = False
        # (p[k+1] - p[k]) / (t[k+1] - t[k]) elementwise, as numpy computes it on the rows
        vl = tuple(tuple((b - a) / (t1 - t0) for a, b in zip(pa, pb))
                   for t0, t1, pa, pb in zip(tl, tl[1:], pl, pl[1:]))
        for k, val in (("times_s", t), ("positions_enu_m", p), ("start_s", tl[0]), ("end_s", tl[-1]),
                       ("_t", tl), ("_p", pl), ("_v", vl)):
            object.__setattr__(self, k, val)

    def at(self, now: float) -> tuple[Array, Array]:
        """(position, velocity) at `now`: interpolated; held (velocity 0) before the first and after the last point."""
        t, p = self._t, self._p
        if len(t) == 1 or now <= t[0] or now >= t[-1]:
            return np.array(p[0] if now <= t[0] else p[-1]), np.zeros(3)
        k = bisect.bisect_right(t, now) - 1  # = searchsorted(t, now, side="right") - 1
        (x, y, z), v, dt = p[k], self._v[k], now - t[k]
        return np.array((x + v[0] * dt, y + v[1] * dt, z + v[2] * dt)), np.array(v)


def track_of_state(agent_id: int, t_s: float, position_enu_m: Array, velocity_enu_m_s: Array, horizon_s: float) -> PeerTrack:
    """A peer's reported state (its status: where its autopilot says it is) as a track: straight on at
    its velocity for `horizon_s`."""
    p, v = np.asarray(position_enu_m, float), np.asarray(velocity_enu_m_s, float)
    return PeerTrack(agent_id, np.array([t_s, t_s + horizon_s]), np.vstack([p, p + v * horizon_s]))


def track_of_plan(agent_id: int, t_s: float, dt_s: float, positions_enu_m: Array, velocities_enu_m_s: Array) -> PeerTrack:
    """A peer's plan of step time `t_s` as a track: position k at t + (k+1)Δt, and its start at t
    extrapolated back from the first planned state (the plan does not carry the state it started from)."""
    pos = np.asarray(positions_enu_m, float).reshape(-1, 3)
    v0 = np.asarray(velocities_enu_m_s, float).reshape(-1, 3)[0]
    times = t_s + dt_s * np.arange(0, pos.shape[0] + 1)
    return PeerTrack(agent_id, times, np.vstack([pos[0] - v0 * dt_s, pos]))


@dataclass(frozen=True)
class SafetyTimeouts:
    estimate_max_age_s: float = 3.0
    plan_max_age_s: float = 2.0
    peer_link_timeout_s: float = 5.0
    heartbeat_timeout_s: float = 3.0
    hold_timeout_s: float = 10.0
    fault_action: FaultAction = FaultAction.RETURN


@dataclass(frozen=True)
class SafetyInputs:
    """What the supervisor needs to know at `now` (times in seconds on the injected clock; None = never)."""

    now: float
    position_enu_m: Array
    plan_velocity_enu_m_s: Array | None  # the plan's first-step velocity
    plan_time: float | None
    estimate_time: float | None
    last_peer_message_time: float | None
    expects_peers: bool
    last_heartbeat_time: float | None
    solver_failed: bool = False
    peers: tuple[PeerTrack, ...] = ()  # the peers' plans as tracks (kept when newer than the held one)
    peer_states: tuple[PeerTrack, ...] = ()  # the peers' reported positions (`track_of_state`), preferred when fresh


@dataclass(frozen=True)
class SafetyEvent:
    time: float
    kind: str  # "safety_transition" | "peer_separation" (old == new: the setpoint was limited, the mode stays)
    old: str
    new: str
    reason: str


@dataclass(frozen=True)
class SafetyDecision:
    mode: Mode
    setpoint_enu_m_s: Array | None  # None: stream nothing
    reason: str
    events: tuple[SafetyEvent, ...] = ()
    clamped: bool = False
    limited_by: tuple[int, ...] = ()  # peers whose closing component was removed from the setpoint


@dataclass
class SafetySupervisor:
    limits: SafetyLimits
    timeouts: SafetyTimeouts = field(default_factory=SafetyTimeouts)
    mode: Mode = Mode.IDLE
    reason: str = "not engaged"
    _hold_since: float | None = None
    _operator_mode: Mode | None = Mode.IDLE  # latched operator command; None = engaged
    _operator_reason: str = "not engaged"
    _peers: dict[int, PeerTrack] = field(default_factory=dict)
    _peer_states: dict[int, PeerTrack] = field(default_factory=dict)
    _peer_acted: dict[int, float] = field(default_factory=dict)  # agent -> last time it limited a setpoint
    #: the last `constrain_peers` call: (limits, key of its inputs, the peer tracks it used, its result)
    _memo: tuple[Any, ...] | None = field(default=None, repr=False, compare=False)
    _fence: tuple[Any, ...] | None = field(default=None, repr=False, compare=False)  # (limits, lo, hi, keep-outs)

    # -- operator ---------------------------------------------------------------
    def command(self, name: str, now: float) -> tuple[bool, str]:
        """Apply an operator command; returns (accepted, reason)."""
        table = {"engage": None, "disengage": Mode.IDLE, "hold": Mode.HOLD, "return": Mode.RETURN, "land": Mode.LAND}
        if name not in table:
            return False, f"unknown command {name!r}"
        if name == "engage" and self.mode is Mode.STOPPED:
            return False, "autopilot link lost"
        self._operator_mode = table[name]
        self._operator_reason = "not engaged" if name == "disengage" else "operator command"
        if name == "engage":
            self._hold_since = None
        return True, "ok"

    def take_over(self, reason: str) -> None:
        """Someone else commanded the autopilot (a mode we did not ask for): stop until `engage`."""
        self._operator_mode, self._operator_reason = Mode.TAKEN_OVER, f"operator took over ({reason})"[:200]
        self._hold_since = None

    @property
    def engaged(self) -> bool:
        return self._operator_mode is None

    # -- every tick -----------------------------------------------------------------
    def update(self, x: SafetyInputs) -> SafetyDecision:
        for store, tracks in ((self._peers, x.peers), (self._peer_states, x.peer_states)):
            for tr in tracks:
                held = store.get(tr.agent_id)
                if held is not tr and (held is None or tr.start_s >= held.start_s):
                    store[tr.agent_id] = tr
        new_mode, reason = self._select_mode(x)
        events = self._transition(new_mode, reason, x.now)
        if new_mode not in (Mode.TRACKING, Mode.HOLD) or (new_mode is Mode.TRACKING and x.plan_velocity_enu_m_s is None):
            return SafetyDecision(new_mode, None, reason, events)
        want = np.asarray(x.plan_velocity_enu_m_s, float) if new_mode is Mode.TRACKING else np.zeros(3)
        sp, clamped, limited = self.constrain_peers(x.position_enu_m, want, x.now)
        events += self._peer_events(limited, x.now, x.position_enu_m)
        return SafetyDecision(new_mode, sp, reason, events, clamped, tuple(limited))

    def _peer_events(self, limited: dict[int, float], now: float, position: Array) -> tuple[SafetyEvent, ...]:
        """One event when a peer starts limiting the setpoints (again after a second without)."""
        out = []
        for i, dist in sorted(limited.items()):
            last = self._peer_acted.get(i)
            if last is None or now - last > 1.0:
                out.append(SafetyEvent(now, "peer_separation", self.mode.value, self.mode.value,
                                       f"setpoint limited: agent {i} at {dist:.1f} m would close below "
                                       f"d_min {self.limits.min_separation_m:g} m within {self.limits.lookahead_s:g} s"))
            self._peer_acted[i] = now
        return tuple(out)

    def _select_mode(self, x: SafetyInputs) -> tuple[Mode, str]:
        t = self.timeouts
        if x.last_heartbeat_time is None:
            return Mode.STOPPED, "no autopilot heartbeat yet"
        if x.now - x.last_heartbeat_time > t.heartbeat_timeout_s:
            return Mode.STOPPED, "autopilot heartbeat lost"
        if self._operator_mode is not None:
            return self._operator_mode, self._operator_reason
        fault = self._fault(x)
        if fault is None:
            return Mode.TRACKING, "tracking"
        if self.mode in (Mode.RETURN, Mode.LAND) and self._hold_since is None:
            return self.mode, self.reason  # a fault action, once taken, stays until the operator engages
        hold_since = self._hold_since if self._hold_since is not None else x.now
        if x.now - hold_since > t.hold_timeout_s and t.fault_action is not FaultAction.HOLD:
            self._operator_mode = Mode(t.fault_action.value)
            return self._operator_mode, f"hold timeout ({fault})"
        return Mode.HOLD, fault

    def _fault(self, x: SafetyInputs) -> str | None:
        t = self.timeouts
        if x.solver_failed:
            return "solver error"
        if x.estimate_time is None or x.now - x.estimate_time > t.estimate_max_age_s:
            return "stale estimate"
        if x.plan_time is None or x.plan_velocity_enu_m_s is None or x.now - x.plan_time > t.plan_max_age_s:
            return "no plan in time"
        if x.expects_peers and (x.last_peer_message_time is None or x.now - x.last_peer_message_time > t.peer_link_timeout_s):
            return "peer link lost"
        v = np.asarray(x.plan_velocity_enu_m_s, float)
        if not np.all(np.isfinite(v)):
            return "non-finite plan"
        return None

    def _transition(self, new: Mode, reason: str, now: float) -> tuple[SafetyEvent, ...]:
        if new is Mode.HOLD and self.mode is not Mode.HOLD:
            self._hold_since = now
        elif new is not Mode.HOLD:
            self._hold_since = None if new is Mode.TRACKING or new is Mode.IDLE else self._hold_since
        if new is self.mode and reason == self.reason:
            return ()
        ev = SafetyEvent(now, "safety_transition", self.mode.value, new.value, reason)
        self.mode, self.reason = new, reason
        if new is not Mode.HOLD and new is not Mode.TRACKING:
            self._hold_since = None
        return (ev,)

    def _peer_tracks(self, now: float) -> dict[int, PeerTrack]:
        """Per peer: its reported state when fresh, else its plan when not too old."""
        lim = self.limits
        out = {i: tr for i, tr in self._peers.items() if now - tr.end_s <= lim.peer_max_age_s}
        out.update({i: tr for i, tr in self._peer_states.items() if now - tr.start_s <= lim.peer_state_max_age_s})
        return out

    # -- geometry ---------------------------------------------------------------------
    def constrain(self, position: Array, velocity: Array, now: float | None = None) -> tuple[Array, bool]:
        """Clamp a velocity setpoint to the limits, the peers (at `now`; None: not checked), the geofence,
        the floor and the keep-outs; (setpoint, changed)."""
        v, clamped, _ = self.constrain_peers(position, velocity, now)
        return v, clamped

    def constrain_peers(self, position: Array, velocity: Array, now: float | None) -> tuple[Array, bool, dict[int, float]]:
        """`constrain`, also returning {peer: distance} of the peers that limited the setpoint.

        A pure function of (position, velocity, now, the peer tracks in force at `now`, the limits); the
        setpoint stream asks it again with the same inputs at every tick while a lock-step team works
        (simulated time and the vehicle stand still), so the last call's result is kept and returned again
        when every input is bitwise the same and the tracks are the same objects."""
        lim = self.limits
        p = np.asarray(position, float)
        raw = np.asarray(velocity, float)
        tracks = sorted(self._peer_tracks(now).items()) if now is not None and lim.min_separation_m > 0 else []
        key = (p.shape, p.tobytes(), raw.shape, raw.tobytes(), None if now is None else struct.pack("<d", now),
               tuple((i, id(tr)) for i, tr in tracks))
        m = self._memo
        if m is not None and m[0] is lim and m[1] == key:  # m[2] holds the tracks: their ids are not reused
            v, clamped, limited = m[3]
            return v.copy(), clamped, dict(limited)
        v = np.clip(np.where(np.isfinite(raw), raw, 0.0), -lim.v_max_m_s, lim.v_max_m_s)  # NaN, ±inf -> 0
        limited: dict[int, float] = {}
        if tracks:
            peers = [(i, *tr.at(now)) for i, tr in tracks]  # type: ignore[arg-type]
            v, limited = separate(p, v, peers, lim.min_separation_m, lim.peer_margin_m, lim.lookahead_s,
                                  lim.peer_open_m_s, lim.v_max_m_s)
        lo, hi, boxes = self._fence_of(lim)
        T = lim.lookahead_s
        # per axis, the position after the look-ahead stays in [lo, hi]; outside already, this
        # turns into a return inside at (distance / T), capped by the speed limit below
        v = np.clip(v, (lo - p) / T, (hi - p) / T)
        v = np.clip(v, -lim.v_max_m_s, lim.v_max_m_s)
        for bmin, bmax in boxes:
            v = _avoid_box(p, v, bmin, bmax, T, lim.v_max_m_s)
        clamped = not np.array_equal(v, raw)
        self._memo = (lim, key, tracks, (v.copy(), clamped, dict(limited)))
        return v, clamped, limited

    def _fence_of(self, lim: SafetyLimits) -> tuple[Array, Array, list[tuple[Array, Array]]]:
        """The fence shrunk by its margin (floor: the minimum altitude) and the keep-out boxes, as arrays, per limits."""
        f = self._fence
        if f is None or f[0] is not lim:
            lo = np.array(lim.geofence_min_enu_m, float) + lim.fence_margin_m
            hi = np.array(lim.geofence_max_enu_m, float) - lim.fence_margin_m
            lo[2] = max(lo[2], lim.min_altitude_m)
            f = self._fence = (lim, lo, hi, [(np.array(a, float), np.array(b, float)) for a, b in lim.keepouts])
        return f[1], f[2], f[3]


def separate(p: Array, v: Array, peers: Sequence[tuple[int, Array, Array]], d_min: float, margin: float, T: float,
             open_m_s: float, v_max: float) -> tuple[Array, dict[int, float]]:
    """Remove from v the component that closes on a peer (position q, velocity w) when the straight relative
    motion over [0, T] comes within d_min + margin; inside d_min, open the distance at `open_m_s`.

    n = (p − q)/‖p − q‖; the relative rate along n, (v − w)·n, is raised to 0 (to `open_m_s` inside d_min).
    Two passes over the peers, so a correction for one does not silently close on another already handled;
    a first pass that changes nothing leaves nothing for the second. Returns (v, {peer: distance} of the
    peers that changed it). ‖x‖ is √(x·x), as `np.linalg.norm` computes it for a vector."""
    v = np.asarray(v, float).copy()
    limited: dict[int, float] = {}
    geo = []
    for i, q, w in peers:
        r = p - q
        geo.append((i, r, math.sqrt(float(r.dot(r))), w))
    for _ in range(2):
        changed = False
        for i, r, dist, w in geo:
            rel = v - w
            rr = float(rel @ rel)
            tau = 0.0 if rr < 1e-12 else min(T, max(0.0, -float(r @ rel) / rr))
            c = r + rel * tau
            if math.sqrt(float(c.dot(c))) >= d_min + margin and dist >= d_min:
                continue
            n = r / dist if dist > 1e-6 else np.array([0.0, 0.0, 1.0])
            need = open_m_s if dist < d_min else 0.0
            rate = float(rel @ n)
            if rate >= need - 1e-9:
                continue
            v = np.clip(v + (need - rate) * n, -v_max, v_max)
            limited[i] = dist
            changed = True
        if not changed:
            break
    return v, limited


def _avoid_box(p: Array, v: Array, bmin: Array, bmax: Array, T: float, v_max: float) -> Array:
    """Scale v so the segment p -> p + v T does not enter the box; inside already -> leave by the nearest face."""
    if np.all(p > bmin) and np.all(p < bmax):
        dist = np.concatenate([p - bmin, bmax - p])
        k = int(np.argmin(dist))
        out = np.zeros(3)
        out[k % 3] = (-1.0 if k < 3 else 1.0) * min(v_max, 2.0)
        return out
    d = v * T
    t_enter, t_exit = 0.0, 1.0
    for i in range(3):
        if abs(d[i]) < 1e-12:
            if p[i] <= bmin[i] or p[i] >= bmax[i]:
                return v  # parallel and outside this slab: no hit
            continue
        t1, t2 = (bmin[i] - p[i]) / d[i], (bmax[i] - p[i]) / d[i]
        t_enter, t_exit = max(t_enter, min(t1, t2)), min(t_exit, max(t1, t2))
        if t_enter >= t_exit:
            return v
    return v * max(0.0, t_enter - 1e-3)


def keepouts_from_obstacles(obstacles: Sequence[tuple[Sequence[float], Sequence[float]]], inflate_m: float) -> tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...]:
    """Obstacle boxes grown by a keep-out distance."""
    out = []
    for lo, hi in obstacles:
        out.append((tuple(float(a) - inflate_m for a in lo), tuple(float(a) + inflate_m for a in hi)))
    return tuple(out)  # type: ignore[return-value]
