"""PlanTracker: the adopted plan in, a 20 Hz setpoint out (docs/architecture.md "One planning step", 7), sans-I/O.

The shell calls `adopt` once per planning step and `setpoint` at the stream's rate;
both take plain arrays and `now` (s, on the injected clock), neither reads a clock
or a socket. Each `setpoint` solves the MPC of `companion.tracking.mpc` from the
vehicle's measured state toward the plan's continuous-time profile
(`companion.tracking.reference`). A solve that fails, runs over `budget_s`, or
cannot run (CasADi missing) falls back to holding the plan's next velocity v_{t+1}
for the step; the result says which was used. The safety supervisor still checks
whatever the shell streams.
"""
from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from companion.core.models import PointMassModel
from companion.tracking.mpc import LoopModel, MpcSolution, MpcWeights, VelocityLoopMpc, shoot_held_command
from companion.tracking.reference import PlanProfile

Array = NDArray[np.float64]
Box = tuple[tuple[float, float, float], tuple[float, float, float]]


@dataclass(frozen=True)
class TrackerConfig:
    """Per agent: the autopilot's loop model (per flavour) and the solve's size and budget."""

    model: LoopModel = field(default_factory=LoopModel)
    horizon: int = 15
    stage_s: float = 0.1
    budget_s: float = 0.025  # a solve over this (wall time; half the 20 Hz period) is discarded: hold v_{t+1}
    weights: MpcWeights = field(default_factory=MpcWeights)
    qp_solver: str = "daqp"
    #: the autopilot holds each command for a whole stage (lock-step SITL: stage = Δt): the first command is
    #: corrected by shooting over the loop model with its acceleration limit (`mpc.shoot_held_command`)
    held_stages: bool = False
    #: each solve from the state and the plan only (lock-step SITL): no warm start, the smoothness term's last
    #: command is the vehicle's velocity, so the wall-time ticks while simulated time stands change nothing
    stateless: bool = False
    #: weight of the plan's j-th boundary ahead: knot × knot_decay^j (below 1: the next boundary first, as when
    #: every plan is made from the state measured at its boundary and commands are held per step)
    knot_decay: float = 1.0
    #: the agent model the plans are made with (`MissionIn.agent_model`): with "zoh" the reference is its
    #: continuous motion; None or "euler": a cubic through the knots
    agent_model: PointMassModel | None = None

    def __post_init__(self) -> None:
        if not (self.budget_s > 0 and math.isfinite(self.budget_s)):
            raise ValueError(f"budget_s must be positive, got {self.budget_s}")


@dataclass(frozen=True)
class TrackerLimits:
    """The safety supervisor's limits, as the tracker's constraints (ENU, m, m/s)."""

    v_max_m_s: float  # per axis
    box_min_enu_m: tuple[float, float, float]  # geofence minus its margin, floor included
    box_max_enu_m: tuple[float, float, float]
    keepouts: tuple[Box, ...] = ()

    @staticmethod
    def from_safety(limits: object) -> "TrackerLimits":
        """From a `companion.safety.SafetyLimits` (duck-typed, so this module needs nothing from the shell)."""
        m = float(getattr(limits, "fence_margin_m"))
        lo = np.asarray(getattr(limits, "geofence_min_enu_m"), float) + m
        hi = np.asarray(getattr(limits, "geofence_max_enu_m"), float) - m
        lo[2] = max(lo[2], float(getattr(limits, "min_altitude_m")))
        return TrackerLimits(float(getattr(limits, "v_max_m_s")), tuple(lo), tuple(hi),  # type: ignore[arg-type]
                             tuple(getattr(limits, "keepouts")))


@dataclass(frozen=True)
class Setpoint:
    """What to stream now. `source` "mpc": the tracker's solve; "hold": the plan's next velocity (fallback).

    `velocity_enu_m_s` is the command for a velocity-only link (the MPC's u_0, which leads the
    autopilot's lag). For an autopilot that takes feedforward, stream `feedforward_velocity_enu_m_s`
    with `acceleration_enu_m_s2` (the MPC's predicted trajectory at the middle of its first stage);
    both are None when `source` is "hold". `position_enu_m` is the predicted position there.
    """

    velocity_enu_m_s: Array
    source: str
    reason: str
    solve_time_s: float = 0.0
    feedforward_velocity_enu_m_s: Array | None = None
    acceleration_enu_m_s2: Array | None = None
    position_enu_m: Array | None = None


class PlanTracker:
    """Sans-I/O: `adopt(...)` per plan, `setpoint(now, state)` per tick. Build once (CasADi), solve many."""

    def __init__(self, config: TrackerConfig, limits: TrackerLimits,
                 timer: Callable[[], float] = time.perf_counter) -> None:
        self.config, self.limits, self._timer = config, limits, timer
        self.profile: PlanProfile | None = None  # what is flown: the adopted plan, rebased at each boundary passed
        self._plan: PlanProfile | None = None  # the adopted plan as it came
        self._u_prev: Array | None = None
        self._mpc: VelocityLoopMpc | None = None
        self.unavailable: str | None = None
        try:
            self._mpc = VelocityLoopMpc(config.model, config.horizon, config.stage_s, config.weights, config.qp_solver)
        except ImportError as exc:  # the lean install without casadi: every setpoint is the hold fallback
            self.unavailable = f"casadi not installed ({exc})"
        except RuntimeError as exc:  # casadi without the QP plugin asked for
            self.unavailable = f"no QP solver {config.qp_solver!r}: {str(exc).splitlines()[0][:200]}"

    # ------------------------------------------------------------------ plans
    def adopt(self, t_plan: float, dt_s: float, start_state: Array, positions: Array,
              velocities: Array) -> float | None:
        """Fly a new plan made at `t_plan` from `start_state` [p, v]; `positions`/`velocities` (T, 3) at t_plan + kΔt.

        Returns plan_follow_error_m: ‖p_vehicle − p_plan‖ of the plan flown so far at its boundary `t_plan`
        (the vehicle's position being `start_state`'s), or None when no earlier plan has a knot there.
        """
        new = PlanProfile.from_plan(t_plan, dt_s, start_state, positions, velocities, self.config.agent_model)
        err = self.follow_error(t_plan, new.positions[0])
        self.profile, self._plan = new, new
        return err

    def drop(self) -> None:
        """Forget the plan (one that could not be adopted): `setpoint` is None until the next `adopt`."""
        self.profile = self._plan = None

    def follow_error(self, t: float, position_enu_m: Array) -> float | None:
        """‖p − p_plan(t)‖ when `t` is one of the adopted plan's boundaries after its start, else None."""
        prof = self._plan
        if prof is None:
            return None
        k = round((t - prof.t0) / prof.dt_s)
        if k < 1 or k > prof.horizon or abs(prof.t0 + k * prof.dt_s - t) > 0.25 * prof.dt_s:
            return None
        return float(np.linalg.norm(np.asarray(position_enu_m, float) - prof.positions[k]))

    def hold_velocity(self) -> Array | None:
        """The fallback: the adopted plan's next velocity v_{t+1}, held until the next plan (the stream without a tracker)."""
        return None if self._plan is None else self._plan.velocities[1].copy()

    # ------------------------------------------------------------------ setpoints
    def setpoint(self, now: float, state: Array) -> Setpoint | None:
        """The setpoint at `now` from the vehicle's measured `state` [p, v] (6,) in ENU; None without a plan."""
        prof = self.profile
        hold = self.hold_velocity()
        if prof is None or hold is None:
            return None
        x = np.asarray(state, float)
        if x.shape != (6,) or not np.all(np.isfinite(x)):
            return self._hold(hold, f"bad state {x!r:.80}")
        k = math.floor((now - prof.t0) / prof.dt_s + 1e-9)
        if k >= 1:  # a boundary passed before the next plan came: fly on from where the vehicle is there
            back = now - (prof.t0 + k * prof.dt_s)
            prof = self.profile = prof.rebased(k, np.concatenate([x[0:3] - back * x[3:6], x[3:6]]))
        if self._mpc is None:
            return self._hold(hold, self.unavailable or "no tracker")
        cfg = self.config
        h, N = cfg.stage_s, cfg.horizon
        times = now + h * np.arange(1, N + 1)
        ref_p, ref_v = prof.sample(times)
        w = np.full(N, float(cfg.weights.position))
        ahead = [tk for tk in prof.knot_times()[1:] if tk > now + 1e-9]
        for j, tk in enumerate(ahead):
            w += cfg.weights.knot * cfg.knot_decay ** j * np.maximum(0.0, 1.0 - np.abs(times - tk) / h)
        lo, hi = self._box(x[0:3], ref_p[-1])
        # lock-step: the solve depends on the state and the plan only, never on how many ticks the wall-time
        # stream ran while simulated time stood (the smoothness term's last command, the warm start)
        stateless = cfg.stateless or cfg.held_stages
        u_prev = x[3:6] if stateless or self._u_prev is None else self._u_prev
        t0 = self._timer()
        sol: MpcSolution = self._mpc.solve(x, ref_p, ref_v, w, u_prev, lo, hi, self.limits.v_max_m_s,
                                           warm=not stateless)
        elapsed = self._timer() - t0
        if not sol.ok or sol.commands is None or sol.velocities is None or sol.positions is None:
            return self._hold(hold, sol.status, elapsed)
        if elapsed > cfg.budget_s:
            return self._hold(hold, f"overrun: {1e3 * elapsed:.1f} ms > {1e3 * cfg.budget_s:.1f} ms budget", elapsed)
        u0 = sol.commands[0]
        if cfg.held_stages:
            m = cfg.model
            vx = min(m.v_max_h_m_s * m.inscription, self.limits.v_max_m_s)
            vz = (min(m.v_max_down_m_s, self.limits.v_max_m_s), min(m.v_max_up_m_s, self.limits.v_max_m_s))
            u0 = shoot_held_command(m, x, sol.positions[0], u0, h, np.array([-vx, -vx, -vz[0]]),
                                    np.array([vx, vx, vz[1]]))
        v1 = sol.velocities[0]
        acc = (v1 - x[3:6]) / h
        self._u_prev = u0.copy()
        reason = "optimal" if sol.slack_m < 1e-3 else f"box softened by {sol.slack_m:.2f} m"
        return Setpoint(u0.copy(), "mpc", reason, elapsed, 0.5 * (x[3:6] + v1), acc,
                        0.5 * (x[0:3] + sol.positions[0]))

    def _hold(self, v: Array, reason: str, elapsed: float = 0.0) -> Setpoint:
        self._u_prev = v.copy()
        return Setpoint(v, "hold", reason, elapsed)

    def _box(self, p: Array, p_ref_end: Array) -> tuple[Array, Array]:
        """The geofence box, tightened by one face of each keep-out box within reach (a convex inner set)."""
        lim = self.limits
        lo, hi = np.array(lim.box_min_enu_m, float), np.array(lim.box_max_enu_m, float)
        reach = lim.v_max_m_s * math.sqrt(3) * self.config.horizon * self.config.stage_s
        for bmin_t, bmax_t in lim.keepouts:
            bmin, bmax = np.asarray(bmin_t, float), np.asarray(bmax_t, float)
            gap_now = np.concatenate([bmin - p, p - bmax])  # > 0: outside beyond that face
            if np.all(gap_now <= 0) or np.linalg.norm(np.maximum(gap_now[:3], gap_now[3:]).clip(0)) > reach:
                continue  # inside (the supervisor steers out) or out of reach
            gap_ref = np.concatenate([bmin - p_ref_end, p_ref_end - bmax])
            score = np.minimum(gap_now, gap_ref)
            k = int(np.argmax(score)) if np.max(score) > 0 else int(np.argmax(gap_now))
            axis = k % 3
            if k < 3:
                hi[axis] = min(hi[axis], bmin[axis])
            else:
                lo[axis] = max(lo[axis], bmax[axis])
        return lo, hi
