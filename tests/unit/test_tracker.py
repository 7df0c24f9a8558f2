"""The plan tracker (companion.tracking) against the emulated vehicle's velocity loop (sim_bridge.vehicle).

The closed loops are the bench's (`companion.bench.tracker.fly`): the real `Vehicle`, PX4
offboard, stepped in process at 20 Hz over a seeded plan sequence, every setpoint through the
safety supervisor's clamp. The tracker's timer is a fake (0 s per solve) so a loaded machine's
overrun cannot change the outcome; overruns are tested on their own.
"""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("casadi")

from companion.bench.tracker import FlightSpec, agent_model, fly  # noqa: E402
from companion.safety import SafetyLimits  # noqa: E402
from companion.tracking.mpc import LoopModel  # noqa: E402
from companion.tracking.reference import PlanProfile  # noqa: E402
from companion.tracking.tracker import PlanTracker, TrackerConfig, TrackerLimits  # noqa: E402
from sim_bridge.vehicle import Flavour  # noqa: E402

SEEDS = (1, 2, 3)


def tracker(spec: FlightSpec, tau_model_s: float = 0.3, **kw: object) -> PlanTracker:
    return PlanTracker(TrackerConfig(model=LoopModel(tau_s=tau_model_s), agent_model=agent_model(spec),  # type: ignore[arg-type]
                                     **kw), TrackerLimits.from_safety(spec.safety), timer=lambda: 0.0)


def test_profile_passes_through_every_planned_position_and_rebases_with_the_agent_model() -> None:
    rng = np.random.default_rng(0)
    start = rng.normal(0, 5, 6)
    ps, vs = rng.normal(0, 20, (5, 3)), rng.normal(0, 5, (5, 3))
    prof = PlanProfile.from_plan(10.0, 1.0, start, ps, vs)
    p, v = prof.sample(10.0 + np.arange(6))
    np.testing.assert_allclose(p, np.vstack([start[:3], ps]), atol=1e-9)
    np.testing.assert_allclose(v, np.vstack([start[3:], vs]), atol=1e-9)
    # finite differences of the position agree with the velocity between knots
    t = np.linspace(10.1, 14.9, 50)
    (pa, va), (pb, _) = prof.sample(t), prof.sample(t + 1e-6)
    np.testing.assert_allclose((pb - pa) / 1e-6, va, atol=1e-3)
    x = rng.normal(0, 5, 6)
    rb = prof.rebased(2, x)
    assert rb.t0 == 12.0
    np.testing.assert_allclose(rb.positions[1], x[:3] + x[3:])  # p_{t+1} = p_t + Δt v_t (eq. agent_dynamics)
    np.testing.assert_allclose(rb.velocities[1:], vs[2:])
    late = prof.rebased(9, x)  # past the plan's last boundary: straight on at its last velocity
    np.testing.assert_allclose(late.positions[1], x[:3] + x[3:])
    np.testing.assert_allclose(late.sample(np.array([21.0]))[0][0], x[:3] + x[3:] + vs[-1])
    with pytest.raises(ValueError, match="non-finite"):
        PlanProfile.from_plan(0.0, 1.0, start, ps * np.nan, vs)


@pytest.mark.parametrize("vehicle_tau_s", [0.3, 0.45])
def test_tracker_beats_hold_the_next_velocity_at_the_step_boundaries(vehicle_tau_s: float) -> None:
    """Two lags (one as modelled, one slower than modelled), three seeds, the same plans' generator."""
    mpc, hold = [], []
    for seed in SEEDS:
        spec = FlightSpec(seed=seed, steps=25, vehicle_tau_s=vehicle_tau_s, agent_model="euler")
        mpc += fly(spec, "mpc", tracker(spec)).errors_m
        hold += fly(spec, "hold").errors_m
    assert len(mpc) == len(hold) == 3 * 24
    assert np.percentile(mpc, 50) < 0.5 * np.percentile(hold, 50)
    assert np.percentile(mpc, 95) < 0.5 * np.percentile(hold, 95)
    assert np.percentile(mpc, 95) < 0.5  # the goal at the step boundaries


@pytest.mark.parametrize("flavour", [Flavour.PX4, Flavour.ARDUPILOT])
def test_vehicle_slower_than_modelled_with_feedforward_still_within_limits(flavour: Flavour) -> None:
    """Lag twice the model's, a lower acceleration limit: the error stays below the baseline's; limits hold."""
    spec = FlightSpec(seed=7, steps=25, vehicle_tau_s=0.6, vehicle_a_max_m_s2=6.0, flavour=flavour, agent_model="euler")
    for mode in ("mpc", "mpc_ff"):
        t = tracker(spec)
        f = fly(spec, mode, t)
        h = fly(spec, "hold")
        assert np.percentile(f.errors_m, 95) < np.percentile(h.errors_m, 95)
        assert np.median(f.errors_m) < 0.6 * np.median(h.errors_m)
        v = np.asarray(f.velocities_enu)
        assert np.all(np.abs(v) <= spec.safety.v_max_m_s + 1e-9)
        a = np.linalg.norm(np.diff(v, axis=0), axis=1) * 20.0
        assert a.max() <= spec.vehicle_a_max_m_s2 + 1e-6
        assert f.sources.get("mpc", 0) > 0.95 * sum(f.sources.values())


def _straight(spec: FlightSpec, t: PlanTracker, v_plan: np.ndarray, seconds: float) -> np.ndarray:
    """Fly a plan of constant velocity `v_plan`, replanned every step from the vehicle; positions at 20 Hz."""
    from sim_bridge.vehicle import Mode, Vehicle, VehicleConfig

    veh = Vehicle(VehicleConfig(Flavour.PX4))
    veh.start_airborne(spec.start_enu_m[2])
    veh.setpoint(0.0, np.zeros(3), None)
    veh.set_mode(0.0, Mode.OFFBOARD)
    out = []
    for n in range(round(seconds * 20)):
        now = n / 20
        x = np.concatenate([[veh.position_ned[1], veh.position_ned[0], -veh.position_ned[2]],
                            [veh.velocity_ned[1], veh.velocity_ned[0], -veh.velocity_ned[2]]])
        if n % 20 == 0:
            k = np.arange(1, 6)[:, None]
            t.adopt(now, 1.0, x, x[:3] + k * v_plan, np.tile(v_plan, (5, 1)))
        sp = t.setpoint(now, x)
        assert sp is not None and sp.source == "mpc", sp
        assert np.all(np.abs(sp.velocity_enu_m_s) <= t.limits.v_max_m_s + 1e-6)
        v = sp.velocity_enu_m_s
        veh.setpoint(now, np.array([v[1], v[0], -v[2]]), None)
        veh.advance(now + 0.05)
        out.append(x[:3])
    return np.array(out)


def test_geofence_floor_and_keepout_constrain_a_plan_that_would_cross_them() -> None:
    safety = SafetyLimits(v_max_m_s=10.0, geofence_min_enu_m=(-50.0, -50.0, 0.0), geofence_max_enu_m=(50.0, 50.0, 60.0),
                          min_altitude_m=20.0, keepouts=(((-10.0, 15.0, 0.0), (10.0, 25.0, 60.0)),))
    spec = FlightSpec(seed=0, start_enu_m=(0.0, 0.0, 30.0), safety=safety)
    lim = TrackerLimits.from_safety(safety)
    assert lim.box_min_enu_m == (-48.0, -48.0, 20.0) and lim.box_max_enu_m == (48.0, 48.0, 58.0)
    # east into the fence wall and down through the floor
    p = _straight(spec, PlanTracker(TrackerConfig(), lim, timer=lambda: 0.0), np.array([8.0, 0.0, -3.0]), 12.0)
    assert p[:, 0].max() <= 48.0 + 0.3 and p[:, 2].min() >= 20.0 - 0.3
    assert p[-1, 0] > 45.0  # it went as far as allowed
    # north through the keep-out box (vehicle home is at the mission origin)
    p = _straight(spec, PlanTracker(TrackerConfig(), lim, timer=lambda: 0.0), np.array([0.0, 6.0, 0.0]), 8.0)
    inside = np.all((p > np.array([-10.0, 15.0, 0.0])) & (p < np.array([10.0, 25.0, 60.0])), axis=1)
    assert not inside.any() and p[-1, 1] > 13.0


def _adopted(t: PlanTracker) -> PlanTracker:
    k = np.arange(1, 6)[:, None]
    t.adopt(0.0, 1.0, np.array([0, 0, 30, 2, 0, 0.0]), np.array([0, 0, 30.0]) + k * [3.0, 0, 0], np.tile([3.0, 0, 0], (5, 1)))
    return t


def test_solver_failure_overrun_and_missing_solver_fall_back_to_the_plans_next_velocity() -> None:
    lim = TrackerLimits.from_safety(FlightSpec(seed=0).safety)
    t = _adopted(PlanTracker(TrackerConfig(), lim, timer=lambda: 0.0))
    ok = t.setpoint(0.0, np.array([0, 0, 30, 2, 0, 0.0]))
    assert ok is not None and ok.source == "mpc" and ok.acceleration_enu_m_s2 is not None
    # falling at 9 m/s: no command within the vertical limits decelerates inside the acceleration limit
    bad = t.setpoint(0.05, np.array([0, 0, 30, 2, 0, -9.0]))
    assert bad is not None and bad.source == "hold" and "daqp" in bad.reason
    np.testing.assert_array_equal(bad.velocity_enu_m_s, [3.0, 0.0, 0.0])
    assert bad.acceleration_enu_m_s2 is None and bad.feedforward_velocity_enu_m_s is None
    assert t.setpoint(0.1, np.array([0, 0, np.nan, 0, 0, 0])).source == "hold"  # type: ignore[union-attr]
    clock = iter(np.arange(0.0, 100.0, 0.5))  # every solve "takes" 0.5 s
    slow = _adopted(PlanTracker(TrackerConfig(budget_s=0.02), lim, timer=lambda: float(next(clock))))
    s = slow.setpoint(0.0, np.array([0, 0, 30, 2, 0, 0.0]))
    assert s is not None and s.source == "hold" and s.reason.startswith("overrun")
    none = _adopted(PlanTracker(TrackerConfig(qp_solver="no_such_solver"), lim))
    s = none.setpoint(0.0, np.array([0, 0, 30, 2, 0, 0.0]))
    assert s is not None and s.source == "hold" and "no_such_solver" in s.reason
    assert PlanTracker(TrackerConfig(), lim).setpoint(0.0, np.zeros(6)) is None  # no plan yet


def test_adopt_reports_the_plan_following_error_at_the_boundary() -> None:
    lim = TrackerLimits.from_safety(FlightSpec(seed=0).safety)
    t = _adopted(PlanTracker(TrackerConfig(), lim, timer=lambda: 0.0))
    # the first plan's p_{t+1} is (3, 0, 30); the vehicle is measured 0.4 m east of it at t = 1
    err = t.adopt(1.0, 1.0, np.array([3.4, 0, 30, 3, 0, 0.0]), np.tile([6.0, 0, 30], (5, 1)), np.zeros((5, 3)))
    assert err == pytest.approx(0.4)
    assert t.adopt(7.5, 1.0, np.zeros(6), np.zeros((5, 3)), np.zeros((5, 3))) is None  # not a boundary of the plan


def test_deterministic() -> None:
    spec = FlightSpec(seed=5, steps=8, vehicle_tau_s=0.45)
    a, b = fly(spec, "mpc_ff", tracker(spec)), fly(spec, "mpc_ff", tracker(spec))
    assert a.errors_m == b.errors_m
    np.testing.assert_array_equal(np.asarray(a.positions_enu), np.asarray(b.positions_enu))


def test_tracker_builds_and_solves_in_the_lean_install(tmp_path: object) -> None:
    """casadi (and its daqp plugin) is a core dependency: the drone's install builds the tracker."""
    import subprocess
    import sys
    from pathlib import Path

    from tests.deploy.lean import NOT_ON_THE_DRONE, lean_env

    log = Path(str(tmp_path)) / "blocked.log"
    probe = ("import numpy as np\nfrom companion.tracking.tracker import PlanTracker, TrackerConfig, TrackerLimits\n"
             "t = PlanTracker(TrackerConfig(), TrackerLimits(20.0, (-99, -99, 5), (99, 99, 99)), timer=lambda: 0.0)\n"
             "k = np.arange(1, 6)[:, None]\n"
             "t.adopt(0.0, 1.0, np.array([0, 0, 30, 1, 0, 0.0]), [0, 0, 30] + k * [1.0, 0, 0], np.tile([1.0, 0, 0], (5, 1)))\n"
             "s = t.setpoint(0.0, np.array([0, 0, 30, 1, 0, 0.0]))\nprint(s.reason, s.source)\n")
    root = Path(__file__).resolve().parents[2]
    res = subprocess.run([sys.executable, "-c", probe], env=lean_env(log), cwd=root, capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.split()[-1] == "mpc", res.stdout
    assert not log.exists(), log.read_text()
    assert "casadi" not in NOT_ON_THE_DRONE


# ---------------------------------------------------------------- lock-step: one command held per step
def _fly_held(seed: int, vehicle_tau_s: float, tracked: bool) -> tuple[np.ndarray, np.ndarray]:
    """Lock-step SITL's plant: each step's plan is made from the measured state and its one setpoint is held by
    the emulated PX4 vehicle for the whole step (the bridge flies the step on the last setpoint it has).
    Returns the position and velocity errors at the boundaries against the plan's s_{t+1}."""
    from companion.bench.tracker import plan_from
    from companion.frames import enu_to_ned, ned_to_enu
    from sim_bridge.vehicle import Mode, Vehicle, VehicleConfig

    spec = FlightSpec(seed=seed, agent_model="euler")
    rng = np.random.default_rng(seed)
    veh = Vehicle(VehicleConfig(Flavour.PX4, tau_s=vehicle_tau_s))
    veh.start_airborne(30.0)
    veh.setpoint(0.0, np.zeros(3), None)
    veh.set_mode(0.0, Mode.OFFBOARD)
    tr = PlanTracker(TrackerConfig(model=LoopModel(tau_s=0.3), horizon=3, stage_s=1.0, held_stages=True,
                                   knot_decay=0.01), TrackerLimits.from_safety(spec.safety), timer=lambda: 0.0)
    v_goal, errors, v_errors, planned, planned_v = np.zeros(3), [], [], None, None
    for k in range(40):
        x = np.concatenate([ned_to_enu(veh.position_ned), ned_to_enu(veh.velocity_ned)])
        if planned is not None and planned_v is not None:
            errors.append(float(np.linalg.norm(x[0:3] - planned)))
            v_errors.append(float(np.linalg.norm(x[3:6] - planned_v)))
        v_goal = np.clip(v_goal + rng.normal(0.0, [2.0, 2.0, 0.5]), -12, 12) * np.array([1.0, 1.0, 0.3])
        ps, vs = plan_from(x, v_goal, spec)
        planned, planned_v = ps[0], vs[0]
        tr.adopt(float(k), 1.0, x, ps, vs)
        sp = tr.setpoint(float(k), x)
        assert sp is not None
        v = sp.velocity_enu_m_s if tracked else vs[0]
        for i in range(1, 11):
            veh.setpoint(k + 0.1 * (i - 1), enu_to_ned(v), None)
            veh.advance(k + 0.1 * i)
    return np.asarray(errors), np.asarray(v_errors)


@pytest.mark.parametrize("vehicle_tau_s", [0.3, 0.45])
def test_held_commands_reach_the_next_planned_position_where_holding_v_next_does_not(vehicle_tau_s: float) -> None:
    runs = {m: [_fly_held(s, vehicle_tau_s, m) for s in (1, 2)] for m in (False, True)}
    held, held_v = (np.concatenate([r[i] for r in runs[False]]) for i in (0, 1))
    tracked, tracked_v = (np.concatenate([r[i] for r in runs[True]]) for i in (0, 1))
    assert np.percentile(held, 95) > 1.5  # v_{t+1} held for a step ends ahead of the plan's p_t + Δt v_t
    assert np.percentile(tracked, 95) <= 0.5 * (1 + (vehicle_tau_s > 0.3))  # slower than modelled: looser
    assert np.percentile(tracked, 95) < 0.3 * np.percentile(held, 95)
    # the price (docs/tracker.md): one held command cannot give both p_{t+1} and v_{t+1} of eq. agent_dynamics,
    # whose position moves with v_t only; at p_{t+1} the vehicle keeps v_t and misses the planned velocity
    assert np.percentile(tracked_v, 95) > 2 * np.percentile(held_v, 95)


def test_follow_error_is_measured_at_the_boundaries_only() -> None:
    from companion.tracking.reference import follow_error

    ps = np.array([[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    assert follow_error(10.0, 1.0, ps, 11.0, np.array([1.0, 3.0, 4.0])) == pytest.approx(5.0)
    assert follow_error(10.0, 1.0, ps, 12.0, np.array([2.0, 0.0, 0.0])) == pytest.approx(0.0)
    assert follow_error(10.0, 1.0, ps, 10.0, np.zeros(3)) is None  # the plan's own start
    assert follow_error(10.0, 1.0, ps, 13.0, np.zeros(3)) is None  # past its horizon
    assert follow_error(10.0, 1.0, ps, 11.5, np.zeros(3)) is None  # between boundaries


def test_flight_tracker_off_streams_nothing_of_its_own_but_measures_the_error() -> None:
    from companion import schema
    from companion.mission import TrackerIn
    from companion.setpoints import FlightTracker
    from companion.step.events import Adopt

    events: list[str] = []
    limits = SafetyLimits(v_max_m_s=20.0, geofence_min_enu_m=(0.0, 0.0, 0.0), geofence_max_enu_m=(300.0, 300.0, 100.0),
                          min_altitude_m=5.0)

    def plan(step: int, p: float) -> schema.Plan:
        return schema.Plan(sender="1", time_pertaining=float(step), time_sent=float(step), step=step,
                           positions_enu=((p + 1, 50.0, 30.0), (p + 2, 50.0, 30.0)),
                           velocities_enu=((1.0, 0.0, 0.0), (1.0, 0.0, 0.0)), solve_status="optimal", solve_time_s=0.0)

    for enabled in (False, True):
        ft = FlightTracker(TrackerIn(enabled=enabled), 1.0, True, limits, lambda *a, **k: events.append(a[1]))
        ft.adopt(Adopt(1, plan(1, 50.0), None, np.array([50.0, 50.0, 30.0, 1.0, 0.0, 0.0])), "px4")
        ft.adopt(Adopt(2, plan(2, 51.5), None, np.array([51.5, 50.0, 30.0, 1.0, 0.0, 0.0])), "px4")
        sp = ft.setpoint(2.0, "px4", np.array([51.5, 50.0, 30.0, 1.0, 0.0, 0.0]), 2.0)
        log = ft.take_log()
        assert log["plan_follow_error_m"] == pytest.approx(0.5)  # 51.5 against the first plan's 51
        assert log["tracker"] == ("on" if enabled else "off")
        assert (sp is None) is (not enabled)
        assert ft.velocity(sp) is None if not enabled else ft.velocity(sp) is not None
        assert ft.acceleration(sp) is None  # lock-step: velocity only


# ---------------------------------------------------------------- plans of the exact ("zoh") agent model
@pytest.mark.parametrize("vehicle_tau_s", [0.3, 0.6])
def test_zoh_plans_are_flown_in_position_and_velocity_by_a_lagging_vehicle(vehicle_tau_s: float) -> None:
    """Plans whose positions agree with their velocities (companion.core.models "zoh"), adopted at their boundary,
    flown with feedforward by the emulated vehicle (one lag as modelled, one twice as slow), four seeds: the
    vehicle is at p_{t+1} with v_{t+1}, where the Euler plans' p_{t+1} is only reached at the old velocity."""
    pos, vel, euler_vel = [], [], []
    for seed in (1, 2, 3, 4):
        for model, out in (("zoh", vel), ("euler", euler_vel)):
            spec = FlightSpec(seed=seed, steps=25, adopt_delay_s=0.0, vehicle_tau_s=vehicle_tau_s, agent_model=model)
            f = fly(spec, "mpc_ff", tracker(spec))
            out += f.velocity_errors_m_s
            if model == "zoh":
                pos += f.errors_m
    assert np.percentile(pos, 95) < 0.1
    assert np.percentile(vel, 95) < 0.8
    assert np.percentile(vel, 95) < 0.3 * np.percentile(euler_vel, 95)


def test_flight_tracker_in_real_time_solves_on_its_own_thread_in_order() -> None:
    """Real time: the tick never waits for a solve; it streams the newest finished one (made for a recent tick)
    and adoptions and solves run in order on the tracker's thread."""
    import threading
    import time

    from companion import schema
    from companion.core.models import PointMassModel
    from companion.mission import TrackerIn
    from companion.setpoints import FlightTracker
    from companion.step.events import Adopt

    limits = SafetyLimits(v_max_m_s=20.0, geofence_min_enu_m=(0.0, 0.0, 0.0), geofence_max_enu_m=(300.0, 300.0, 100.0),
                          min_altitude_m=5.0)
    model = PointMassModel(1.0, 0.2, 3.25, "zoh")
    x0 = np.array([50.0, 50.0, 30.0, 1.0, 0.0, 0.0])
    states = model.rollout(x0, np.tile([2.0, 0.0, 0.0], (3, 1)))
    plan = schema.Plan(sender="1", time_pertaining=0.0, time_sent=0.0, step=0,
                       positions_enu=tuple(map(tuple, states[:, 0:3])), velocities_enu=tuple(map(tuple, states[:, 3:6])),
                       solve_status="optimal", solve_time_s=0.0)
    ft = FlightTracker(TrackerIn(enabled=True), 1.0, False, limits, lambda *a, **k: None, model)
    assert ft.threaded
    threads: set[str] = set()
    original = ft._solve

    def spy(tr: PlanTracker, now: float, x: np.ndarray) -> tuple[object, float]:
        threads.add(threading.current_thread().name)
        return original(tr, now, x)

    ft._solve = spy  # type: ignore[method-assign]
    built_on: set[str] = set()
    make = ft._make

    def make_spy(flavour: str) -> tuple[PlanTracker, float]:
        built_on.add(threading.current_thread().name)
        return make(flavour)

    ft._make = make_spy  # type: ignore[method-assign]
    ft.adopt(Adopt(0, plan, None, x0), "px4")  # the build (CasADi, 0.1-0.4 s) starts on the thread, the plan waits
    assert ft.setpoint(0.0, "px4", x0, 0.0) is None  # neither the build nor a solve is done: the plan's next velocity
    sp = None
    for n in range(1, 200):
        time.sleep(0.005)
        sp = ft.setpoint(0.05 * min(n, 2), "px4", x0, 0.0)
        if sp is not None and sp.source == "mpc":
            break
    assert sp is not None and sp.source == "mpc", sp
    assert threads and all(t.startswith("plan-tracker") for t in threads)
    assert built_on and all(t.startswith("plan-tracker") for t in built_on)  # the stream never stood for the build
    assert ft.setpoint(1.0, "px4", x0, 0.0) is None  # newest finished solve too old for this tick
    assert ft.take_log()["tracker_sources"]["mpc"] >= 1


def test_held_command_depends_on_state_and_plan_only() -> None:
    """Lock-step: the command sent after adoption must not depend on how many wall-time ticks solved before it
    (the smoothness term's last command and the warm start), or a replay of the same seed flies elsewhere."""
    from companion.core.models import PointMassModel

    model = PointMassModel(1.0, 0.2, 3.25, "zoh")
    spec = FlightSpec(seed=0)
    x0 = np.array([0.0, 0.0, 30.0, 4.0, -2.0, 0.0])
    states = model.rollout(x0, np.tile([6.0, 3.0, 0.0], (5, 1)))

    def fresh() -> PlanTracker:
        return PlanTracker(TrackerConfig(model=LoopModel(tau_s=0.3), horizon=3, stage_s=1.0, held_stages=True,
                                         knot_decay=0.01, agent_model=model), TrackerLimits.from_safety(spec.safety),
                           timer=lambda: 0.0)

    once, busy = fresh(), fresh()
    for n in range(7):  # earlier ticks on another plan and state
        busy.adopt(0.0, 1.0, x0 + n, states[:, 0:3] + n, states[:, 3:6])
        busy.setpoint(0.0, x0 + n)
    for t in (once, busy):
        t.adopt(0.0, 1.0, x0, states[:, 0:3], states[:, 3:6])
    a, b = once.setpoint(0.0, x0), busy.setpoint(0.0, x0)
    assert a is not None and b is not None and a.source == b.source == "mpc"
    np.testing.assert_array_equal(a.velocity_enu_m_s, b.velocity_enu_m_s)
