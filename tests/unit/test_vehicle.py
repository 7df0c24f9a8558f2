"""The emulated vehicle, sans-I/O: physics and both flavours' mode logic, on a simulated clock."""
from __future__ import annotations

import numpy as np
import pytest

from sim_bridge.vehicle import (APM_MODES, PX4_MODES, Flavour, Geofence, Landed, Mode, Vehicle, VehicleConfig)


def fly(v: Vehicle, t0: float, t1: float, dt: float = 0.05, setpoint: np.ndarray | None = None) -> float:
    t = t0
    while t < t1 - 1e-9:
        t = round(t + dt, 9)
        if setpoint is not None:
            v.setpoint(t, setpoint, None)
        v.advance(t)
    return t


def airborne(flavour: Flavour, alt: float = 10.0, **cfg: object) -> tuple[Vehicle, float]:
    v = Vehicle(VehicleConfig(flavour, **cfg))  # type: ignore[arg-type]
    if flavour is Flavour.ARDUPILOT:
        assert v.set_mode(0.0, Mode.GUIDED).accepted
    assert v.arm(0.0).accepted
    assert v.takeoff(0.0, alt).accepted
    t = fly(v, 0.0, 15.0)
    assert v.landed is Landed.IN_AIR and v.altitude_m == pytest.approx(alt, abs=0.5)
    return v, t


def test_mode_numbers() -> None:
    assert PX4_MODES[Mode.HOLD] == 0x03040000 and PX4_MODES[Mode.TAKEOFF] == 0x02040000
    assert PX4_MODES[Mode.LAND] == 0x06040000 and PX4_MODES[Mode.OFFBOARD] == 0x00060000
    assert APM_MODES[Mode.GUIDED] == 4 and APM_MODES[Mode.HOLD] == 5 and APM_MODES[Mode.RTL] == 6
    assert APM_MODES[Mode.LAND] == 9 and APM_MODES[Mode.BRAKE] == 17
    v = Vehicle(VehicleConfig(Flavour.PX4))
    assert v.mode_from_custom(0x00060000) is Mode.OFFBOARD and v.mode_from_custom(12345) is None


def test_px4_takeoff_hold_and_land_disarm() -> None:
    v, t = airborne(Flavour.PX4)
    assert v.mode is Mode.HOLD  # PX4 goes to Hold after takeoff
    assert v.land(t).accepted and v.mode is Mode.LAND
    t = fly(v, t, t + 20.0)
    assert v.landed is Landed.ON_GROUND and not v.armed and v.altitude_m == 0.0
    assert any("Disarmed after landing" in n.text for n in v.drain_notices())


def test_arm_refusals() -> None:
    v = Vehicle(VehicleConfig(Flavour.PX4, ready_after_s=5.0))
    r = v.arm(1.0)
    assert not r.accepted and "EKF" in r.reason
    assert v.arm(1.0, force=True).accepted
    low = Vehicle(VehicleConfig(Flavour.PX4), battery_fraction=0.1)
    assert "battery" in low.arm(0.0).reason
    fenced = Vehicle(VehicleConfig(Flavour.PX4, geofence=Geofence((10, 10, -50), (20, 20, 1))))
    assert "geofence" in fenced.arm(0.0).reason
    ap = Vehicle(VehicleConfig(Flavour.ARDUPILOT), mode=Mode.LAND)
    assert "not armable" in ap.arm(0.0).reason
    # takeoff while disarmed; AP takeoff outside GUIDED
    assert not Vehicle(VehicleConfig(Flavour.PX4)).takeoff(0.0, 10).accepted
    ap2 = Vehicle(VehicleConfig(Flavour.ARDUPILOT))
    ap2.arm(0.0)
    assert "GUIDED" in ap2.takeoff(0.0, 10).reason


def test_disarm_in_air_refused_unless_forced_then_falls() -> None:
    v, t = airborne(Flavour.PX4, alt=20.0)
    assert not v.disarm(t).accepted and v.armed
    assert v.disarm(t, force=True).accepted
    t2 = fly(v, t, t + 1.0)
    # free fall: after 1 s it dropped about g/2 metres and falls at about g m/s
    assert 20.0 - v.altitude_m == pytest.approx(9.80665 / 2, rel=0.05)
    t2 = fly(v, t2, t2 + 5.0)
    assert v.landed is Landed.ON_GROUND and v.altitude_m == 0.0
    assert any("Hard touchdown" in n.text for n in v.drain_notices())


def test_velocity_tracking_lag_and_limits() -> None:
    v, t = airborne(Flavour.PX4)
    sp = np.array([4.0, 0.0, 0.0])
    v.setpoint(t, sp, None)
    assert v.set_mode(t, Mode.OFFBOARD).accepted
    t1 = fly(v, t, t + 0.3, setpoint=sp)  # one time constant: ~63 % of the step (acceleration-limited start)
    assert 0.4 * 4.0 < v.velocity_ned[0] < 0.75 * 4.0
    t1 = fly(v, t1, t1 + 3.0, setpoint=sp)
    assert v.velocity_ned[0] == pytest.approx(4.0, abs=0.05) and abs(v.velocity_ned[2]) < 0.1
    # speed limit and acceleration limit
    fast = np.array([100.0, 0.0, 0.0])
    v0 = v.velocity_ned.copy()
    fly(v, t1, t1 + 0.1, dt=0.02, setpoint=fast)
    assert np.linalg.norm(v.velocity_ned - v0) <= 8.0 * 0.1 + 1e-6
    fly(v, t1 + 0.1, t1 + 5.0, setpoint=fast)
    assert 19.99 < np.hypot(*v.velocity_ned[:2]) <= 20.0 + 1e-9


def test_px4_offboard_needs_setpoints_and_falls_back_to_hold() -> None:
    v, t = airborne(Flavour.PX4)
    r = v.set_mode(t, Mode.OFFBOARD)
    assert not r.accepted and "setpoints" in r.reason
    sp = np.array([0.0, 3.0, 0.0])
    v.setpoint(t, sp, None)
    fly(v, t, t + 1.5)  # setpoint now 1.5 s old: too old to switch
    assert not v.set_mode(t + 1.5, Mode.OFFBOARD).accepted
    t = t + 1.5
    v.setpoint(t, sp, None)
    assert v.set_mode(t, Mode.OFFBOARD).accepted
    t = fly(v, t, t + 3.0, setpoint=sp)
    assert v.mode is Mode.OFFBOARD and v.velocity_ned[1] == pytest.approx(3.0, abs=0.1)
    v.drain_notices()
    fly(v, t, t + 0.9)
    assert v.mode is Mode.OFFBOARD
    fly(v, t + 0.9, t + 1.2)
    assert v.mode is Mode.HOLD
    assert any("offboard" in n.text.lower() for n in v.drain_notices())
    fly(v, t + 1.2, t + 8.0)
    assert np.linalg.norm(v.velocity_ned) < 0.2  # holds position


def test_ardupilot_guided_velocity_without_stream_stops_after_3_s() -> None:
    v, t = airborne(Flavour.ARDUPILOT)
    assert v.mode is Mode.GUIDED
    assert v.setpoint(t, np.array([2.0, 0.0, 0.0]), None).accepted  # no prior stream required
    t_sp = t
    fly(v, t, t_sp + 2.9)
    assert v.velocity_ned[0] == pytest.approx(2.0, abs=0.05)
    fly(v, t_sp + 2.9, t_sp + 6.0)
    assert np.linalg.norm(v.velocity_ned) < 0.1
    x_stop = v.position_ned[0]
    fly(v, t_sp + 6.0, t_sp + 10.0)
    assert v.position_ned[0] == pytest.approx(x_stop, abs=0.2) and v.mode is Mode.GUIDED


def test_ardupilot_setpoint_outside_guided_ignored() -> None:
    v, t = airborne(Flavour.ARDUPILOT)
    v.set_mode(t, Mode.HOLD)
    assert not v.setpoint(t, np.array([5.0, 0, 0]), None).accepted
    fly(v, t, t + 3)
    assert np.linalg.norm(v.velocity_ned) < 0.1


def test_rtl_returns_home_and_lands() -> None:
    v, t = airborne(Flavour.PX4)
    v.setpoint(t, np.array([10.0, 5.0, 0.0]), None)
    v.set_mode(t, Mode.OFFBOARD)
    t = fly(v, t, t + 5.0, setpoint=np.array([10.0, 5.0, 0.0]))
    assert np.hypot(*v.position_ned[:2]) > 30
    assert v.return_to_launch(t).accepted
    t = fly(v, t, t + 60.0)
    assert v.landed is Landed.ON_GROUND and not v.armed
    assert np.hypot(*v.position_ned[:2]) < 1.5


@pytest.mark.parametrize("action,mode", [("hold", Mode.HOLD), ("land", Mode.LAND), ("rtl", Mode.RTL)])
def test_geofence_breach_action(action: str, mode: Mode) -> None:
    fence = Geofence((-30.0, -30.0, -40.0), (30.0, 30.0, 1.0), action)
    v, t = airborne(Flavour.PX4, geofence=fence)
    sp = np.array([8.0, 0.0, 0.0])
    v.setpoint(t, sp, None)
    v.set_mode(t, Mode.OFFBOARD)
    t = fly(v, t, t + 6.0, setpoint=sp)
    assert v.mode in (mode, Mode.LAND) and v.mode is not Mode.OFFBOARD
    assert any("Geofence" in n.text for n in v.drain_notices())
    fly(v, t, t + 60.0)
    if action == "hold":
        assert fence.inside(v.position_ned) and v.flying
    else:
        assert not v.flying


def test_link_loss_failsafe() -> None:
    v, t = airborne(Flavour.ARDUPILOT, link_loss_s=3.0, link_loss_action="land")
    v.client_heartbeat(t)
    fly(v, t, t + 2.9)
    assert v.mode is Mode.GUIDED
    fly(v, t + 2.9, t + 3.2)
    assert v.mode is Mode.LAND
    assert any("data link lost" in n.text for n in v.drain_notices())


def test_battery_drains_only_when_armed_and_preflight_disarm() -> None:
    v = Vehicle(VehicleConfig(Flavour.PX4, battery_endurance_s=100.0))
    fly(v, 0.0, 5.0)
    assert v.battery_fraction == 1.0
    v.arm(5.0)
    fly(v, 5.0, 9.0)
    assert v.battery_fraction == pytest.approx(0.96, abs=1e-6) and v.armed
    fly(v, 9.0, 15.1)
    assert not v.armed  # no takeoff within 10 s of arming


def test_guided_ground_setpoints_do_not_move() -> None:
    v = Vehicle(VehicleConfig(Flavour.ARDUPILOT))
    v.set_mode(0.0, Mode.GUIDED)
    v.arm(0.0)
    v.setpoint(0.0, np.array([3.0, 0, -2.0]), None)
    fly(v, 0.0, 2.0)
    assert np.allclose(v.position_ned, 0.0) and v.landed is Landed.ON_GROUND


@pytest.mark.parametrize("flavour", [Flavour.PX4, Flavour.ARDUPILOT])
def test_acceleration_feedforward_removes_the_velocity_loops_lag(flavour: Flavour) -> None:
    """A velocity ramp with its acceleration fed forward is followed without the lag τ·a of velocity only."""
    lags = {}
    for ff in (False, True):
        v, t = airborne(flavour, tau_s=0.4)
        if flavour is Flavour.PX4:
            v.setpoint(t, np.zeros(3), None)
            assert v.set_mode(t, Mode.OFFBOARD).accepted
        a = np.array([2.0, 0.0, 0.0])
        t0 = t
        while t < t0 + 2.0 - 1e-9:
            t = round(t + 0.05, 9)
            v_sp = a * (t - t0)
            assert v.setpoint(t, v_sp, None, a if ff else None).accepted
            v.advance(t)
        lags[ff] = float(v_sp[0] - v.velocity_ned[0])
    assert lags[False] > 0.5 * 0.4 * 2.0  # velocity only: behind by about τ·a
    assert abs(lags[True]) < 0.1 * lags[False]


def test_ardupilot_refuses_position_with_acceleration_without_velocity_px4_takes_it() -> None:
    apm, t = airborne(Flavour.ARDUPILOT)
    r = apm.setpoint(t, None, np.array([0.0, 0.0, -10.0]), np.array([1.0, 0.0, 0.0]))
    assert not r.accepted and "velocity" in r.reason
    px4, t = airborne(Flavour.PX4)
    assert px4.setpoint(t, None, np.array([0.0, 0.0, -10.0]), np.array([1.0, 0.0, 0.0])).accepted
    assert not px4.setpoint(t, None, None, None).accepted


def test_acceleration_only_setpoint_accelerates_and_is_clipped_to_a_max() -> None:
    v, t = airborne(Flavour.PX4, a_max_m_s2=4.0)
    v.setpoint(t, np.zeros(3), None)
    assert v.set_mode(t, Mode.OFFBOARD).accepted
    v0 = v.velocity_ned.copy()
    t = fly(v, t, t + 0.5)  # keeps streaming nothing new: the last setpoint (zero velocity) holds
    for _ in range(10):
        t = round(t + 0.05, 9)
        assert v.setpoint(t, None, None, np.array([50.0, 0.0, 0.0])).accepted
        v.advance(t)
    dv = v.velocity_ned[0] - v0[0]
    assert 0.5 * 4.0 * 0.5 < dv <= 4.0 * 0.5 + 1e-6  # at most a_max for 0.5 s


@pytest.mark.parametrize("flavour", [Flavour.PX4, Flavour.ARDUPILOT])
def test_setpoints_beyond_the_airframe_are_clamped_as_the_autopilots_do(flavour: Flavour) -> None:
    """90 m/s velocity setpoints (issue 16.7) and a 5 km position target: the speed stays within the airframe's."""
    v, t = airborne(flavour)
    cfg = v.config
    if flavour is Flavour.PX4:
        v.setpoint(t, np.array([90.0, 0.0, 0.0]), None)
        assert v.set_mode(t, Mode.OFFBOARD).accepted
    worst_h = worst_up = worst_down = 0.0
    for sp, pos in [(np.array([90.0, 0.0, 0.0]), None), (np.array([0.0, 0.0, -90.0]), None),
                    (np.array([0.0, 0.0, 90.0]), None), (np.zeros(3), np.array([5000.0, 0.0, -30.0]))]:
        for _ in range(60):
            t = round(t + 0.05, 9)
            assert v.setpoint(t, sp, pos).accepted
            v.advance(t)
            worst_h = max(worst_h, float(np.hypot(*v.velocity_ned[:2])))
            worst_up, worst_down = max(worst_up, -float(v.velocity_ned[2])), max(worst_down, float(v.velocity_ned[2]))
    assert worst_h <= cfg.v_max_h_m_s + 1e-9 and worst_h > 0.9 * cfg.v_max_h_m_s  # clamped, not refused
    assert worst_up <= cfg.v_max_up_m_s + 1e-9 and worst_down <= cfg.v_max_down_m_s + 1e-9


def test_ardupilot_ignores_a_position_target_outside_its_fence_px4_flies_to_the_breach() -> None:
    fence = Geofence((-100.0, -100.0, -60.0), (100.0, 100.0, 1.0), "hold")
    far = np.array([5000.0, 0.0, -20.0])
    v, t = airborne(Flavour.ARDUPILOT, geofence=fence)
    assert not v.setpoint(t, None, far).accepted
    fly(v, t, t + 5.0)
    assert fence.inside(v.position_ned) and np.linalg.norm(v.velocity_ned) < 0.5
    p, t = airborne(Flavour.PX4, geofence=fence)
    p.setpoint(t, None, far)
    assert p.set_mode(t, Mode.OFFBOARD).accepted
    for _ in range(400):
        t = round(t + 0.05, 9)
        p.setpoint(t, None, far)
        p.advance(t)
    assert p.mode is not Mode.OFFBOARD and any("Geofence" in n.text for n in p.drain_notices())
