"""`trackjam bench tracker`: the plan tracker's solve time, CPU per solve and plan-following error.

A seeded sequence of plans (the agent model, eq. agent_dynamics, in its "zoh" or "euler"
discretisation, replanned every step from the vehicle's state, as the companion does) is flown by the emulated vehicle's velocity
loop (`sim_bridge.vehicle.Vehicle`, PX4 offboard, stepped in process at 20 Hz) three ways in
the same run: holding the plan's next velocity (the fallback), the tracker's velocity command,
and the tracker's velocity + acceleration feedforward. Every streamed setpoint passes the
safety supervisor's clamp. Printed: solve time p50/p99 (wall, every solve that ran), CPU per solve (this process's CPU time
around `PlanTracker.setpoint`: mean, p99), the fallbacks to hold (solver failure or over budget), and the
plan-following error ‖p_vehicle(t+1) − p_plan(t+1)‖ p50/p95 at the step boundaries, and the velocity's
‖v_vehicle(t+1) − v_plan(t+1)‖ p95 there (the next plan starts from the vehicle's state, so it matters too).

    python -m companion.bench.tracker [--steps 60] [--seeds 3] [--tau 0.3] [--vehicle-tau 0.3 0.45]
                                      [--agent-model zoh|euler]
"""
from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from companion.core.models import Discretisation, PointMassModel
from companion.frames import enu_to_ned, ned_to_enu
from companion.safety import SafetyLimits, SafetySupervisor
from companion.tracking.mpc import LoopModel
from companion.tracking.tracker import PlanTracker, TrackerConfig, TrackerLimits
from sim_bridge.vehicle import Flavour, Mode, Vehicle, VehicleConfig

Array = NDArray[np.float64]
MODES = ("hold", "mpc", "mpc_ff")
RATE_HZ = 20.0


@dataclass(frozen=True)
class FlightSpec:
    """One flight: the plan sequence (seeded) and the vehicle that flies it."""

    seed: int
    steps: int = 40
    dt_s: float = 1.0
    horizon: int = 5
    adopt_delay_s: float = 0.3  # the plan is adopted this long after its step starts (fuse + solve)
    #: the state the companion sees is the autopilot's telemetry (GLOBAL_POSITION_INT at 10 Hz on the emulated
    #: vehicles), extrapolated to the tick at its velocity; 0.05 = fresh every 20 Hz tick
    telemetry_period_s: float = 0.05
    vehicle_tau_s: float = 0.3
    vehicle_a_max_m_s2: float = 8.0
    flavour: Flavour = Flavour.PX4
    #: the planner's agent (paper's Simulation Setup): Δt, η, mass, elementwise v_max, u_max
    eta: float = 0.2
    mass_kg: float = 3.25
    v_plan_max_m_s: float = 12.0
    u_max_n: float = 25.0
    agent_model: Discretisation = "zoh"
    agility_m_s: float = 2.0  # σ of the random walk of the velocity the plans steer toward, per step
    start_enu_m: tuple[float, float, float] = (0.0, 0.0, 30.0)
    safety: SafetyLimits = field(default_factory=lambda: SafetyLimits(
        v_max_m_s=20.0, geofence_min_enu_m=(-400.0, -400.0, 0.0), geofence_max_enu_m=(400.0, 400.0, 120.0),
        min_altitude_m=10.0))


@dataclass
class Flight:
    """What one flight measured."""

    errors_m: list[float] = field(default_factory=list)  # per step boundary
    velocity_errors_m_s: list[float] = field(default_factory=list)  # per step boundary
    solve_s: list[float] = field(default_factory=list)
    cpu_s: list[float] = field(default_factory=list)
    sources: dict[str, int] = field(default_factory=dict)
    positions_enu: list[Array] = field(default_factory=list)  # per 20 Hz tick
    velocities_enu: list[Array] = field(default_factory=list)


def plan_from(state: Array, v_goal: Array, spec: FlightSpec) -> tuple[Array, Array]:
    """A plan of `spec.horizon` steps from `state`: the agent model steering toward the velocity `v_goal`."""
    model = agent_model(spec)
    x = np.asarray(state, float).copy()
    ps, vs = [], []
    for _ in range(spec.horizon):
        u = np.clip((v_goal - model.phi * x[3:6]) / model.gamma, -spec.u_max_n, spec.u_max_n)
        # within the plan's speed bound, as the planner's |v| ≤ v_max (the force, so the state stays the model's)
        v_next = np.clip(model.phi * x[3:6] + model.gamma * u, -spec.v_plan_max_m_s, spec.v_plan_max_m_s)
        x = model.step(x, (v_next - model.phi * x[3:6]) / model.gamma)
        ps.append(x[0:3].copy())
        vs.append(x[3:6].copy())
    return np.array(ps), np.array(vs)


def agent_model(spec: FlightSpec) -> PointMassModel:
    return PointMassModel(spec.dt_s, spec.eta, spec.mass_kg, spec.agent_model)


def fly(spec: FlightSpec, mode: str, tracker: PlanTracker | None = None) -> Flight:
    """Fly the seeded plan sequence with `mode` in MODES ("mpc*" needs `tracker`)."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if mode != "hold" and tracker is None:
        raise ValueError(f"mode {mode!r} needs a tracker")
    rng = np.random.default_rng(spec.seed)
    veh = Vehicle(VehicleConfig(spec.flavour, tau_s=spec.vehicle_tau_s, a_max_m_s2=spec.vehicle_a_max_m_s2))
    veh.start_airborne(spec.start_enu_m[2])
    offset = np.array([spec.start_enu_m[0], spec.start_enu_m[1], 0.0])  # vehicle home in the mission frame
    engage_mode = Mode.OFFBOARD if spec.flavour is Flavour.PX4 else Mode.GUIDED
    if spec.flavour is Flavour.ARDUPILOT:
        veh.set_mode(0.0, Mode.GUIDED)
    veh.setpoint(0.0, np.zeros(3), None)
    veh.set_mode(0.0, engage_mode)
    supervisor = SafetySupervisor(spec.safety)
    tick = 1.0 / RATE_HZ
    ticks_per_step = round(spec.dt_s * RATE_HZ)
    delay_ticks = round(spec.adopt_delay_s * RATE_HZ)
    v_goal = np.zeros(3)
    out = Flight()
    pending: tuple[float, Array, Array, Array] | None = None
    current: tuple[float, Array, Array] | None = None  # (t_plan, planned positions, velocities) being flown
    hold_v = np.zeros(3)

    def state_enu() -> Array:
        return np.concatenate([ned_to_enu(veh.position_ned) + offset, ned_to_enu(veh.velocity_ned)])

    telemetry_ticks = max(1, round(spec.telemetry_period_s * RATE_HZ))
    seen = (0.0, state_enu())
    for n in range(spec.steps * ticks_per_step):
        t = n * tick
        truth = state_enu()
        if n % telemetry_ticks == 0:
            seen = (t, truth)
        x = np.concatenate([seen[1][0:3] + (t - seen[0]) * seen[1][3:6], seen[1][3:6]])
        if n % ticks_per_step == 0:  # step boundary: score the plan flown, plan the next from here
            if current is not None and abs(current[0] + spec.dt_s - t) < 1e-9:
                out.errors_m.append(float(np.linalg.norm(truth[0:3] - current[1][0])))
                out.velocity_errors_m_s.append(float(np.linalg.norm(truth[3:6] - current[2][0])))
            v_goal = np.clip(v_goal + rng.normal(0.0, [spec.agility_m_s, spec.agility_m_s, 0.25 * spec.agility_m_s]), -spec.v_plan_max_m_s,
                             spec.v_plan_max_m_s) * np.array([1.0, 1.0, 0.3])
            ps, vs = plan_from(x, v_goal, spec)
            pending = (t, x, ps, vs)
        if pending is not None and n % ticks_per_step == delay_ticks:
            t_plan, x_plan, ps, vs = pending
            if tracker is not None:
                tracker.adopt(t_plan, spec.dt_s, x_plan, ps, vs)
            current, hold_v, pending = (t_plan, ps, vs), vs[0].copy(), None
        acc_ned = None
        if mode == "hold" or tracker is None:
            v_cmd = hold_v
        else:
            c0 = time.process_time()
            sp = tracker.setpoint(t, x)
            cpu = time.process_time() - c0
            if sp is None:
                v_cmd = hold_v
            else:
                out.sources[sp.source] = out.sources.get(sp.source, 0) + 1
                if sp.solve_time_s > 0:  # a solve ran (kept, failed or over budget)
                    out.solve_s.append(sp.solve_time_s)
                    out.cpu_s.append(cpu)
                v_cmd = sp.velocity_enu_m_s
                if mode == "mpc_ff" and sp.feedforward_velocity_enu_m_s is not None and sp.acceleration_enu_m_s2 is not None:
                    v_cmd = sp.feedforward_velocity_enu_m_s
                    acc_ned = enu_to_ned(sp.acceleration_enu_m_s2)
        v_safe, clamped = supervisor.constrain(x[0:3], v_cmd)
        veh.setpoint(t, enu_to_ned(v_safe), None, None if clamped else acc_ned)
        veh.advance(t + tick)
        out.positions_enu.append(truth[0:3].copy())
        out.velocities_enu.append(truth[3:6].copy())
    return out


def tracker_for(spec: FlightSpec, tau_model_s: float, a_max_model_m_s2: float = 8.0, **kw: object) -> PlanTracker:
    return PlanTracker(TrackerConfig(model=LoopModel(tau_s=tau_model_s, a_max_m_s2=a_max_model_m_s2),  # type: ignore[arg-type]
                                     agent_model=agent_model(spec), **kw),
                       TrackerLimits.from_safety(spec.safety))


def _pct(a: list[float], q: float) -> float:
    return float(np.percentile(a, q)) if a else math.nan


def run_tracker_bench(args: argparse.Namespace) -> int:
    rows = []
    for vtau in args.vehicle_tau:
        res: dict[str, Flight] = {m: Flight() for m in MODES}
        for seed in range(args.seed, args.seed + args.seeds):
            spec = FlightSpec(seed=seed, steps=args.steps, vehicle_tau_s=vtau, adopt_delay_s=args.adopt_delay,
                              telemetry_period_s=args.telemetry_period, agent_model=args.agent_model,
                              vehicle_a_max_m_s2=args.vehicle_a_max)
            for mode in MODES:
                f = fly(spec, mode, None if mode == "hold" else tracker_for(spec, args.tau))
                r = res[mode]
                r.errors_m += f.errors_m
                r.velocity_errors_m_s += f.velocity_errors_m_s
                r.solve_s += f.solve_s
                r.cpu_s += f.cpu_s
                for k, c in f.sources.items():
                    r.sources[k] = r.sources.get(k, 0) + c
        for mode in MODES:
            r = res[mode]
            rows.append({
                "vehicle_tau_s": vtau, "model_tau_s": args.tau, "mode": mode, "boundaries": len(r.errors_m),
                "err_p50_m": _pct(r.errors_m, 50), "err_p95_m": _pct(r.errors_m, 95), "err_max_m": max(r.errors_m),
                "verr_p95_m_s": _pct(r.velocity_errors_m_s, 95), "agent_model": args.agent_model,
                "solve_p50_ms": 1e3 * _pct(r.solve_s, 50), "solve_p99_ms": 1e3 * _pct(r.solve_s, 99),
                "cpu_mean_ms": 1e3 * float(np.mean(r.cpu_s)) if r.cpu_s else math.nan,
                "cpu_p99_ms": 1e3 * _pct(r.cpu_s, 99),
                "solves": len(r.solve_s), "fallbacks": r.sources.get("hold", 0)})
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    print(f"{'veh tau':>7} {'mode':>7} {'err p50':>8} {'err p95':>8} {'err max':>8} {'solve p50':>10} "
          f"{'v err p95':>9} {'solve p99':>10} {'cpu mean':>10} {'cpu p99':>10} {'solves':>7} {'fallback':>8}")
    for r in rows:
        print(f"{r['vehicle_tau_s']:7.2f} {r['mode']:>7} {r['err_p50_m']:8.3f} {r['err_p95_m']:8.3f} "
              f"{r['err_max_m']:8.3f} {r['solve_p50_ms']:8.2f}ms {r['verr_p95_m_s']:9.3f} {r['solve_p99_ms']:8.2f}ms "
              f"{r['cpu_mean_ms']:8.2f}ms {r['cpu_p99_ms']:8.2f}ms {r['solves']:7d} {r['fallbacks']:8d}")
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--steps", type=int, default=60, help="plan steps per flight")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--seed", type=int, default=1, help="first seed")
    p.add_argument("--tau", type=float, default=0.3, help="the tracker's model of the velocity loop's lag (s)")
    p.add_argument("--vehicle-tau", type=float, nargs="+", default=[0.3, 0.45], help="the vehicles' lags (s)")
    p.add_argument("--adopt-delay", type=float, default=0.3, help="plan adopted this long after its step starts (s)")
    p.add_argument("--telemetry-period", type=float, default=0.05,
                   help="the state the tracker sees is this old at most, extrapolated (s; 0.1 = 10 Hz telemetry)")
    p.add_argument("--agent-model", choices=("zoh", "euler"), default="zoh", help="the plans' discretisation")
    p.add_argument("--vehicle-a-max", type=float, default=8.0, help="the vehicles' acceleration limit (m/s2)")
    p.add_argument("--json", action="store_true", help="rows as JSON")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="trackjam bench tracker", description=__doc__.splitlines()[0])
    add_arguments(p)
    return run_tracker_bench(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
