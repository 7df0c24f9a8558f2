"""Safety supervisor (sans-I/O): every setpoint passes through it (docs/architecture.md, "Safety supervisor").

Inputs are plain values plus `now`; outputs are a decision (what to stream or
command) and events. No sockets, no clocks: the service feeds it, tests drive it.

Rules, in priority order:
1. autopilot heartbeat lost            -> STOPPED: stop streaming, raise (the autopilot's own failsafe acts)
2. operator hold / return / land       -> that mode until the operator engages again
3. stale estimate, no plan in time, lost peer link, solver error
                                       -> HOLD (zero velocity); cleared automatically when the cause clears
4. HOLD longer than `hold_timeout_s`   -> the configured fault action (return or land)
Every setpoint that is streamed is clamped elementwise to the speed limit,
slowed so that it cannot leave the geofence, go below the minimum altitude or
enter an obstacle's keep-out box within the look-ahead time.
"""
from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass, field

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

    def __post_init__(self) -> None:
        if not self.v_max_m_s > 0:
            raise ValueError("v_max_m_s must be positive")
        lo, hi = np.array(self.geofence_min_enu_m), np.array(self.geofence_max_enu_m)
        if not np.all(hi - lo > 2 * self.fence_margin_m):
            raise ValueError("geofence must be larger than twice the fence margin on every axis")
        if not self.lookahead_s > 0:
            raise ValueError("lookahead_s must be positive")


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


@dataclass(frozen=True)
class SafetyEvent:
    time: float
    kind: str  # "safety_transition"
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


@dataclass
class SafetySupervisor:
    limits: SafetyLimits
    timeouts: SafetyTimeouts = field(default_factory=SafetyTimeouts)
    mode: Mode = Mode.IDLE
    reason: str = "not engaged"
    _hold_since: float | None = None
    _operator_mode: Mode | None = Mode.IDLE  # latched operator command; None = engaged

    # -- operator ---------------------------------------------------------------
    def command(self, name: str, now: float) -> tuple[bool, str]:
        """Apply an operator command; returns (accepted, reason)."""
        table = {"engage": None, "disengage": Mode.IDLE, "hold": Mode.HOLD, "return": Mode.RETURN, "land": Mode.LAND}
        if name not in table:
            return False, f"unknown command {name!r}"
        if name == "engage" and self.mode is Mode.STOPPED:
            return False, "autopilot link lost"
        self._operator_mode = table[name]
        if name == "engage":
            self._hold_since = None
        return True, "ok"

    @property
    def engaged(self) -> bool:
        return self._operator_mode is None

    # -- every tick -----------------------------------------------------------------
    def update(self, x: SafetyInputs) -> SafetyDecision:
        new_mode, reason = self._select_mode(x)
        events = self._transition(new_mode, reason, x.now)
        if new_mode in (Mode.TRACKING,) and x.plan_velocity_enu_m_s is not None:
            sp, clamped = self.constrain(x.position_enu_m, np.asarray(x.plan_velocity_enu_m_s, float))
            return SafetyDecision(new_mode, sp, reason, events, clamped)
        if new_mode is Mode.HOLD:
            sp, clamped = self.constrain(x.position_enu_m, np.zeros(3))
            return SafetyDecision(new_mode, sp, reason, events, clamped)
        return SafetyDecision(new_mode, None, reason, events)

    def _select_mode(self, x: SafetyInputs) -> tuple[Mode, str]:
        t = self.timeouts
        if x.last_heartbeat_time is None or x.now - x.last_heartbeat_time > t.heartbeat_timeout_s:
            return Mode.STOPPED, "autopilot heartbeat lost"
        if self._operator_mode is not None:
            return self._operator_mode, "operator command" if self._operator_mode is not Mode.IDLE else "not engaged"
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

    # -- geometry ---------------------------------------------------------------------
    def constrain(self, position: Array, velocity: Array) -> tuple[Array, bool]:
        """Clamp a velocity setpoint to the limits, the geofence, the floor and the keep-outs."""
        lim = self.limits
        p = np.asarray(position, float)
        raw = np.asarray(velocity, float)
        v = np.clip(np.nan_to_num(raw, nan=0.0, posinf=0.0, neginf=0.0), -lim.v_max_m_s, lim.v_max_m_s)
        lo = np.array(lim.geofence_min_enu_m, float) + lim.fence_margin_m
        hi = np.array(lim.geofence_max_enu_m, float) - lim.fence_margin_m
        lo[2] = max(lo[2], lim.min_altitude_m)
        T = lim.lookahead_s
        # per axis, the position after the look-ahead stays in [lo, hi]; outside already, this
        # turns into a return inside at (distance / T), capped by the speed limit below
        v = np.clip(v, (lo - p) / T, (hi - p) / T)
        v = np.clip(v, -lim.v_max_m_s, lim.v_max_m_s)
        for bmin, bmax in lim.keepouts:
            v = _avoid_box(p, v, np.array(bmin, float), np.array(bmax, float), T, lim.v_max_m_s)
        return v, not np.array_equal(v, raw)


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
