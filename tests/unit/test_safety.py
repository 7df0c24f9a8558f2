from dataclasses import replace

import numpy as np
import pytest

from companion.safety import FaultAction, Mode, SafetyInputs, SafetyLimits, SafetySupervisor, SafetyTimeouts

LIM = SafetyLimits(v_max_m_s=20.0, geofence_min_enu_m=(0, 0, 0), geofence_max_enu_m=(300, 300, 100),
                   min_altitude_m=10.0, keepouts=(((100, 100, 0), (120, 120, 60)),), lookahead_s=2.0, fence_margin_m=2.0)


def inputs(now, pos=(50, 50, 30), v=(5, 0, 0), plan_t=None, est_t=None, peer_t=None, hb_t=None, peers=True, solver_failed=False):
    return SafetyInputs(now=now, position_enu_m=np.array(pos, float), plan_velocity_enu_m_s=None if v is None else np.array(v, float),
                        plan_time=now if plan_t is None else plan_t, estimate_time=now if est_t is None else est_t,
                        last_peer_message_time=now if peer_t is None else peer_t, expects_peers=peers,
                        last_heartbeat_time=now if hb_t is None else hb_t, solver_failed=solver_failed)


def engaged():
    s = SafetySupervisor(LIM, SafetyTimeouts(hold_timeout_s=10.0, fault_action=FaultAction.RETURN))
    assert s.command("engage", 0.0) == (True, "ok")
    return s


def test_idle_until_engaged_then_tracks():
    s = SafetySupervisor(LIM)
    d = s.update(inputs(0.0))
    assert d.mode is Mode.IDLE and d.setpoint_enu_m_s is None
    s.command("engage", 0.0)
    d = s.update(inputs(0.1))
    assert d.mode is Mode.TRACKING and np.allclose(d.setpoint_enu_m_s, [5, 0, 0])
    assert d.events and d.events[0].old == "idle" and d.events[0].new == "tracking"


@pytest.mark.parametrize("kw, reason", [
    (dict(est_t=-10.0), "stale estimate"),
    (dict(plan_t=-10.0), "no plan in time"),
    (dict(v=None), "no plan in time"),
    (dict(peer_t=-10.0), "peer link lost"),
    (dict(solver_failed=True), "solver error"),
])
def test_faults_hold_with_zero_velocity_and_recover(kw, reason):
    s = engaged()
    s.update(inputs(0.0))
    d = s.update(inputs(1.0, **kw))
    assert d.mode is Mode.HOLD and d.reason == reason
    assert np.allclose(d.setpoint_enu_m_s, 0.0)
    assert d.events[0].new == "hold"
    d = s.update(inputs(2.0))
    assert d.mode is Mode.TRACKING


def test_single_agent_does_not_need_peers():
    s = engaged()
    assert s.update(inputs(1.0, peer_t=-100.0, peers=False)).mode is Mode.TRACKING


def test_hold_times_out_into_fault_action_and_stays():
    s = engaged()
    s.update(inputs(0.0))
    for t in np.arange(1.0, 12.0, 0.5):
        d = s.update(inputs(t, est_t=-10.0))
    assert d.mode is Mode.RETURN and d.setpoint_enu_m_s is None and "hold timeout" in d.reason
    # the fault clearing does not silently resume: the operator must engage again
    assert s.update(inputs(12.0)).mode is Mode.RETURN
    s.command("engage", 12.5)
    assert s.update(inputs(13.0)).mode is Mode.TRACKING
    assert s.update(inputs(13.5, est_t=-10)).mode is Mode.HOLD  # a new fault holds again


def test_heartbeat_loss_stops_streaming_first():
    s = engaged()
    s.update(inputs(0.0))
    d = s.update(inputs(5.0, hb_t=1.0))
    assert d.mode is Mode.STOPPED and d.setpoint_enu_m_s is None
    assert s.command("engage", 5.0)[0] is False


def test_operator_commands():
    s = engaged()
    s.update(inputs(0.0))
    for cmd, mode in (("hold", Mode.HOLD), ("land", Mode.LAND), ("return", Mode.RETURN), ("disengage", Mode.IDLE)):
        assert s.command(cmd, 1.0)[0]
        assert s.update(inputs(1.0)).mode is mode
    assert s.command("selfdestruct", 1.0)[0] is False


def test_speed_clamped_elementwise_and_nan_zeroed():
    s = engaged()
    v, clamped = s.constrain(np.array([150, 150, 50.0]), np.array([35.0, -40.0, np.nan]))
    assert clamped and np.allclose(v, [20.0, -20.0, 0.0])


def test_geofence_and_floor():
    s = engaged()
    v, _ = s.constrain(np.array([295.0, 150, 50]), np.array([20.0, 0, 0]))
    assert v[0] <= (298 - 295) / 2 + 1e-9
    v, _ = s.constrain(np.array([150.0, 150, 12]), np.array([0, 0, -10.0]))
    assert 12 + 2 * v[2] >= 10 - 1e-9  # never below the 10 m floor within the look-ahead
    v, _ = s.constrain(np.array([305.0, 150, 50]), np.array([10.0, 0, 0]))  # outside: only back inside
    assert v[0] < 0


def test_never_toward_an_obstacle(rng):
    s = engaged()
    for _ in range(500):
        p = rng.uniform([60, 60, 5], [160, 160, 90])
        if np.all(p > [100, 100, 0]) and np.all(p < [120, 120, 60]):
            continue
        v, _ = s.constrain(p, rng.uniform(-20, 20, 3))
        for f in np.linspace(0, 1, 21):
            q = p + f * 2.0 * v
            assert not (np.all(q > [100, 100, 0]) and np.all(q < [120, 120, 60]))
        assert np.all(np.abs(v) <= 20.0 + 1e-9)


def test_limits_validation():
    with pytest.raises(ValueError):
        SafetyLimits(v_max_m_s=0.0, geofence_min_enu_m=(0, 0, 0), geofence_max_enu_m=(1, 1, 1), min_altitude_m=0)


# -- peers (the supervisor keeps the latest peer tracks; ARCHITECTURE "Safety supervisor") -----------------

from companion.safety import PeerTrack, track_of_plan  # noqa: E402

PLIM = SafetyLimits(v_max_m_s=20.0, geofence_min_enu_m=(0, 0, 0), geofence_max_enu_m=(300, 300, 100),
                    min_altitude_m=10.0, lookahead_s=2.0, fence_margin_m=2.0, min_separation_m=5.0, peer_margin_m=0.5)


def peer_still(agent_id, pos, t0=-1.0, t1=10.0):
    return PeerTrack(agent_id, np.array([t0, t1]), np.array([pos, pos], float))


def peered():
    s = SafetySupervisor(PLIM)
    s.command("engage", 0.0)
    return s


def test_closing_on_a_peer_is_removed_and_raises_one_event():
    s = peered()
    d = s.update(replace(inputs(0.0, pos=(50, 50, 30), v=(10, 3, 0)), peers=(peer_still(2, (60, 50, 30)),)))
    assert d.mode is Mode.TRACKING and d.limited_by == (2,)
    assert d.setpoint_enu_m_s[0] <= 1e-9 and d.setpoint_enu_m_s[1] == pytest.approx(3.0)  # the sideways part stays
    assert [e.kind for e in d.events].count("peer_separation") == 1 and "agent 2" in d.events[-1].reason
    d = s.update(replace(inputs(0.05, pos=(50, 50, 30), v=(10, 3, 0))))  # the track is kept between plans
    assert d.limited_by == (2,) and not [e for e in d.events if e.kind == "peer_separation"]  # no event per tick


def test_peer_far_or_parallel_or_stale_is_left_alone():
    s = peered()
    v = (5.0, 0, 0)
    # moving alongside at 5.5 m, same velocity: never closing
    along = PeerTrack(3, np.array([0.0, 5.0]), np.array([[50, 55.5, 30], [75, 55.5, 30]], float))
    d = s.update(replace(inputs(0.0, pos=(50, 50, 30), v=v), peers=(along, peer_still(4, (150, 50, 30)))))
    assert d.limited_by == () and np.allclose(d.setpoint_enu_m_s, v)
    old = peer_still(5, (55, 50, 30), t0=-30.0, t1=-20.0)  # newest point 20 s old: ignored
    d = s.update(replace(inputs(0.1, pos=(50, 50, 30), v=v), peers=(old,)))
    assert 5 not in d.limited_by and np.allclose(d.setpoint_enu_m_s, v)


def test_inside_d_min_the_distance_opens_even_when_the_plan_says_stay():
    s = peered()
    d = s.update(replace(inputs(0.0, pos=(50, 50, 30), v=(0, 0, 0)), peers=(peer_still(2, (52, 50, 30)),)))
    assert d.setpoint_enu_m_s[0] <= -PLIM.peer_open_m_s + 1e-9  # away from the peer along -x
    s2 = peered()  # coincident: leaves upward
    d = s2.update(replace(inputs(0.0, pos=(50, 50, 30), v=(0, 0, 0)), peers=(peer_still(2, (50, 50, 30)),)))
    assert d.setpoint_enu_m_s[2] >= PLIM.peer_open_m_s - 1e-9


def test_fence_still_wins_over_a_peer():
    s = peered()
    d = s.update(replace(inputs(0.0, pos=(50, 50, 10.5), v=(0, 0, 0)), peers=(peer_still(2, (50, 50, 13)),)))
    assert d.limited_by == (2,)  # the peer asks for -1 m/s down; the floor allows 0.5 m in the look-ahead
    assert d.setpoint_enu_m_s[2] == pytest.approx((PLIM.min_altitude_m - 10.5) / PLIM.lookahead_s)


@pytest.mark.parametrize("seed", range(6))
def test_closed_loop_never_closes_below_d_min(seed):
    """Invariant: an agent that wants to fly at a moving peer (slower than itself) stays ≥ d_min away."""
    rng = np.random.default_rng(seed)
    s = peered()
    dt = 0.05  # the 20 Hz stream
    p = np.array([150.0, 150.0, 50.0]) + rng.uniform(-30, 30, 3) * [1, 1, 0.5]
    q0 = np.array([150.0, 150.0, 50.0])
    w = rng.uniform(-4, 4, 3)
    track = PeerTrack(2, np.array([0.0, 20.0]), np.vstack([q0, q0 + 20 * w]))
    closest = np.inf
    for k in range(200):
        now = k * dt
        q = q0 + w * now
        want = (q - p) / max(1e-9, np.linalg.norm(q - p)) * 20.0 + rng.normal(0, 3, 3)  # straight at it
        d = s.update(replace(inputs(now, pos=p, v=want), peers=(track,) if k % 20 == 0 else ()))
        p = p + d.setpoint_enu_m_s * dt
        closest = min(closest, float(np.linalg.norm(p - (q0 + w * (now + dt)))))
    assert closest >= PLIM.min_separation_m - 0.25, closest


def test_no_separation_configured_means_no_peer_check():
    s = SafetySupervisor(LIM)
    s.command("engage", 0.0)
    d = s.update(replace(inputs(0.0, pos=(50, 50, 30), v=(10, 0, 0)), peers=(peer_still(2, (52, 50, 30)),)))
    assert d.limited_by == () and np.allclose(d.setpoint_enu_m_s, [10, 0, 0])


def test_track_of_plan_starts_at_the_step_time():
    pos = np.array([[10.0, 0, 30], [20, 0, 30], [30, 0, 30]])
    tr = track_of_plan(2, 4.0, 1.0, pos, np.tile([10.0, 0, 0], (3, 1)))
    assert np.allclose(tr.times_s, [4, 5, 6, 7]) and np.allclose(tr.positions_enu_m[0], [0, 0, 30])
    q, v = tr.at(5.5)
    assert np.allclose(q, [15, 0, 30]) and np.allclose(v, [10, 0, 0])
    assert np.allclose(tr.at(100.0)[0], [30, 0, 30]) and np.allclose(tr.at(100.0)[1], 0.0)
    with pytest.raises(ValueError, match="times_s must increase"):
        PeerTrack(2, np.array([1.0, 1.0]), np.zeros((2, 3)))


def test_newer_track_replaces_older_one_not_the_reverse():
    s = peered()
    new = peer_still(2, (150, 150, 50), t0=5.0, t1=10.0)
    s.update(replace(inputs(5.0), peers=(new,)))
    s.update(replace(inputs(5.1), peers=(peer_still(2, (55, 50, 30), t0=1.0, t1=10.0),)))  # a late, older plan
    d = s.update(inputs(5.2, pos=(50, 50, 30), v=(10, 0, 0)))
    assert d.limited_by == ()


# -- an operator's take-over (a mode the companion did not command) -----------------------------------

def test_take_over_stops_streaming_until_engage():
    s = engaged()
    assert s.update(inputs(0.0)).mode is Mode.TRACKING
    s.take_over("autopilot mode land")
    for t in (0.1, 1.0, 30.0):  # terminal: no fault timeout, no hold, nothing streamed
        d = s.update(inputs(t))
        assert d.mode is Mode.TAKEN_OVER and d.setpoint_enu_m_s is None and not s.engaged
    assert "operator took over" in s.reason
    s.command("engage", 31.0)
    assert s.update(inputs(31.0)).mode is Mode.TRACKING


def test_a_fresh_reported_position_replaces_the_plan_a_stale_one_does_not():
    from companion.safety import track_of_state

    s = peered()
    plan_far = peer_still(2, (150, 150, 50), t0=0.0, t1=10.0)  # the plan says far away ...
    state_near = track_of_state(2, 0.0, np.array([60.0, 50, 30]), np.zeros(3), 2.0)  # ... the autopilot says 10 m
    d = s.update(replace(inputs(0.5, pos=(50, 50, 30), v=(10, 0, 0)), peers=(plan_far,), peer_states=(state_near,)))
    assert d.limited_by == (2,) and d.setpoint_enu_m_s[0] <= 1e-9
    d = s.update(inputs(1.6, pos=(50, 50, 30), v=(10, 0, 0)))  # the report is 1.6 s old: back to the plan
    assert d.limited_by == () and np.allclose(d.setpoint_enu_m_s, [10, 0, 0])
