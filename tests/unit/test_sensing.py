"""The field radar path: frames (against scipy's rotations), noise, latency, empty scans, SAPIENT on the wire."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from companion import schema
from companion.core import radar
from companion.core.estimation.particle_filter import log_likelihood
from companion.sensing import field_radar, sapient
from companion.sensing.transform import (
    C_ENU_NED, Mounting, Pose, PoseHistory, measurement_jacobian, position_jacobian, target_position_enu, world_return,
)

MOUNT = Mounting(lever_arm_frd_m=(0.3, -0.1, 0.15), roll_rad=0.05, pitch_rad=-0.35, yaw_rad=0.6)
POSE = Pose(10.0, np.array([120.0, 80.0, 30.0]), math.radians(12.0), math.radians(-9.0), math.radians(135.0))


def _independent_sensor_return(target_enu: np.ndarray, pose: Pose, m: Mounting) -> np.ndarray:
    """[ρ, α, ε] of a target in the sensor frame, built from scipy's rotations (not from the module's matrices)."""
    r_ned_frd = Rotation.from_euler("ZYX", [pose.yaw_rad, pose.pitch_rad, pose.roll_rad])
    r_frd_s = Rotation.from_euler("ZYX", [m.yaw_rad, m.pitch_rad, m.roll_rad])
    ned = np.array([target_enu[1] - pose.position_enu_m[1], target_enu[0] - pose.position_enu_m[0],
                    -(target_enu[2] - pose.position_enu_m[2])])
    body = r_ned_frd.inv().apply(ned) - np.asarray(m.lever_arm_frd_m)
    s = r_frd_s.inv().apply(body)
    return np.array([np.linalg.norm(s), math.atan2(s[1], s[0]), math.atan2(-s[2], math.hypot(s[0], s[1]))])


@pytest.mark.parametrize("target", [[131.0, 92.0, 36.0], [110.0, 70.0, 22.0], [120.5, 80.2, 45.0]])
def test_sensor_to_enu_on_a_tilted_yawed_vehicle_with_lever_arm_matches_scipy(target: list[float]) -> None:
    t = np.array(target)
    y_s = _independent_sensor_return(t, POSE, MOUNT)
    np.testing.assert_allclose(target_position_enu(y_s, POSE, MOUNT), t, atol=1e-9)


def test_attitude_matters_a_level_vehicle_puts_the_same_return_elsewhere() -> None:
    t = np.array([131.0, 92.0, 36.0])
    y_s = _independent_sensor_return(t, POSE, MOUNT)
    level = Pose(POSE.time_s, POSE.position_enu_m, 0.0, 0.0, POSE.yaw_rad)
    assert np.linalg.norm(target_position_enu(y_s, level, MOUNT) - t) > 2.0


def test_enu_ned_is_its_own_inverse() -> None:
    np.testing.assert_allclose(C_ENU_NED @ C_ENU_NED, np.eye(3))


def test_jacobians_match_finite_differences() -> None:
    y = np.array([17.0, 0.4, -0.2])
    J = position_jacobian(y, POSE, MOUNT)
    h = 1e-6
    num = np.column_stack([(target_position_enu(y + h * e, POSE, MOUNT) - target_position_enu(y - h * e, POSE, MOUNT))
                           / (2 * h) for e in np.eye(3)])
    np.testing.assert_allclose(J, num, atol=1e-6)
    p, a = np.array([131.0, 92.0, 36.0]), POSE.position_enu_m
    Jh = measurement_jacobian(p, a)
    numh = np.column_stack([(radar.measure(p + h * e, a) - radar.measure(p - h * e, a)) / (2 * h) for e in np.eye(3)])
    np.testing.assert_allclose(Jh, numh, atol=1e-6)


def test_world_sigma_matches_monte_carlo_of_the_sensor_noise() -> None:
    rng = np.random.default_rng(7)
    target = np.array([128.0, 90.0, 34.0])
    y_s = _independent_sensor_return(target, POSE, MOUNT)
    sig = np.array([0.3, 0.02, 0.02])
    r = world_return(y_s, sig, POSE, MOUNT, POSE.position_enu_m, 0.0)
    samples = y_s + rng.standard_normal((20000, 3)) * sig
    ys = np.array([radar.measure(target_position_enu(s, POSE, MOUNT), POSE.position_enu_m) for s in samples])
    emp = np.cov(ys.T)
    # linearised Σ against the sampled one: within 10 % on the diagonal at this noise level
    np.testing.assert_allclose(np.diag(r.Sigma), np.diag(emp), rtol=0.1)


def test_a_late_report_is_used_at_its_own_time_and_carried_to_the_step() -> None:
    v_t = np.array([8.0, -3.0, 1.0])  # target velocity (ENU)
    hist = PoseHistory()
    for k in range(21):  # the vehicle flies and turns between the scan and the step
        t = 9.0 + 0.05 * k
        hist.add(Pose(t, np.array([100.0 + 5 * (t - 9.0), 60.0, 30.0]), 0.1, -0.05, 2.0 + 0.8 * (t - 9.0)))
    t_scan, t_step = 9.3, 10.0
    target_at_scan = np.array([112.0, 66.0, 33.0])
    pose_scan = hist.at(t_scan)
    assert pose_scan is not None
    y_s = _independent_sensor_return(target_at_scan, pose_scan, MOUNT)
    agent_step = hist.at(t_step).position_enu_m  # type: ignore[union-attr]
    r = world_return(y_s, np.array([0.3, 0.02, 0.02]), pose_scan, MOUNT, agent_step, t_step - t_scan, v_t,
                     np.eye(3) * 0.5)
    np.testing.assert_allclose(r.target_enu_m, target_at_scan + 0.7 * v_t, atol=1e-9)
    np.testing.assert_allclose(r.measurement, radar.measure(target_at_scan + 0.7 * v_t, agent_step), atol=1e-9)
    fresh = world_return(y_s, np.array([0.3, 0.02, 0.02]), pose_scan, MOUNT, agent_step, 0.0)
    assert np.trace(r.position_cov) > np.trace(fresh.position_cov) + 0.49 * 0.49 * 3 * 0.9  # grew by age² P_vv


def test_pose_history_interpolates_yaw_the_short_way_and_refuses_outside_its_span() -> None:
    h = PoseHistory()
    h.add(Pose(0.0, np.zeros(3), 0.0, 0.0, math.radians(170.0)))
    h.add(Pose(1.0, np.array([2.0, 0.0, 0.0]), 0.0, 0.0, math.radians(-170.0)))
    mid = h.at(0.5)
    assert mid is not None
    assert abs(abs(mid.yaw_rad) - math.pi) < 1e-6  # through 180°, not through 0°
    np.testing.assert_allclose(mid.position_enu_m, [1.0, 0.0, 0.0])
    assert h.at(2.0) is None and h.at(-1.0) is None and h.at(1.1) is not None


def _scan(t: float, dets: list[tuple[float, float, float]], **vol: float) -> schema.RadarScan:
    return schema.RadarScan(
        sender="2", time_pertaining=t, time_sent=t, sensor="r1",
        volume=schema.ScanVolume(max_range_m=vol.get("r", 25.0), azimuth_min_rad=vol.get("a0", -1.0),
                                 azimuth_max_rad=vol.get("a1", 1.0), elevation_min_rad=-0.6, elevation_max_rad=0.6),
        detections=tuple(schema.RadarDetection(range_m=r, azimuth_rad=a, elevation_rad=e, sigma_range_m=0.5,
                                               sigma_azimuth_rad=0.06, sigma_elevation_rad=0.06) for r, a, e in dets))


SIGMA = np.diag([0.5, 0.06, 0.06])


def _poses(st: field_radar.FieldRadarState) -> None:
    for dt in (-1.0, -0.5, 0.0):
        st.poses.add(Pose(POSE.time_s + dt, POSE.position_enu_m, POSE.roll_rad, POSE.pitch_rad, POSE.yaw_rad))


def _ll(particles: np.ndarray, v: field_radar.StepRadar, mount: Mounting) -> np.ndarray:
    y, Sigma, covered = field_radar.filter_inputs(v, mount)
    return log_likelihood(particles, y, POSE.position_enu_m, 20.0, SIGMA if Sigma is None else Sigma, covered)


def test_an_empty_scan_is_negative_information_only_inside_the_volume_it_covered() -> None:
    st = field_radar.FieldRadarState()
    field_radar.accept(st, [_scan(10.0, [])])
    mount = Mounting()
    assert not field_radar.ready_for(st, 10.0)  # no pose yet
    _poses(st)
    assert field_radar.ready_for(st, 10.0) and not field_radar.ready_for(st, 10.5)
    v = field_radar.select(st, mount, 10.0, POSE.position_enu_m, np.r_[POSE.position_enu_m, 0, 0, 0],
                           np.eye(6), max_age_s=1.0)
    assert v.kind == "empty"
    fwd_ned = Rotation.from_euler("ZYX", [POSE.yaw_rad, POSE.pitch_rad, POSE.roll_rad]).apply([10.0, 0, 0])
    fwd = POSE.position_enu_m + C_ENU_NED @ fwd_ned
    behind = POSE.position_enu_m - C_ENU_NED @ fwd_ned
    far = POSE.position_enu_m + np.array([0.0, 0.0, 40.0])
    ll = _ll(np.array([np.r_[fwd, 0, 0, 0], np.r_[behind, 0, 0, 0], np.r_[far, 0, 0, 0]]), v, mount)
    assert ll[0] == -np.inf and ll[1] == 0.0 and ll[2] == 0.0


def test_no_scan_in_the_window_keeps_the_prior_and_counts_the_stale_one() -> None:
    st = field_radar.FieldRadarState()
    field_radar.accept(st, [_scan(7.0, [(10.0, 0.1, 0.0)])])
    _poses(st)
    v = field_radar.select(st, Mounting(), 10.0, POSE.position_enu_m, np.zeros(6), np.eye(6), 1.0)
    assert v.kind == "none" and st.refused == {"scan outside the step window": 1}
    near = np.tile(np.r_[POSE.position_enu_m + 1.0, 0, 0, 0], (5, 1))  # inside R: a paper miss would zero them
    assert np.all(_ll(near, v, Mounting()) == 0.0)
    paper = log_likelihood(near, None, POSE.position_enu_m, 20.0, SIGMA)
    assert np.all(paper == -np.inf)


def test_the_return_nearest_the_prior_is_the_measurement_the_rest_is_clutter() -> None:
    mount = Mounting()
    target = POSE.position_enu_m + np.array([6.0, 7.0, 2.0])
    y_true = _independent_sensor_return(target, POSE, mount)
    clutter = _independent_sensor_return(POSE.position_enu_m + np.array([-9.0, 3.0, -4.0]), POSE, mount)
    st = field_radar.FieldRadarState()
    field_radar.accept(st, [_scan(9.8, [tuple(clutter), tuple(y_true)], a0=-3.1, a1=3.1)])
    _poses(st)
    v = field_radar.select(st, mount, 10.0, POSE.position_enu_m, np.r_[target, 0, 0, 0], np.eye(6) * 4.0, 1.0)
    assert v.kind == "detected" and v.clutter == 1 and v.ret is not None
    np.testing.assert_allclose(v.ret.target_enu_m, target, atol=1e-9)


# ------------------------------------------------------------------ SAPIENT


def _dec() -> sapient.SapientDecoder:
    return sapient.SapientDecoder(node_id="9f2c1d1e-0000-4000-8000-000000000002", agent_id=2, sensor="r1")


def test_sapient_round_trip_byte_by_byte() -> None:
    scans = [_scan(10.0, [(12.0, 0.3, -0.1), (18.5, -0.7, 0.2)]), _scan(11.0, [])]
    wire = b"".join(sapient.encode_scan(s, _dec().node_id) for s in scans)
    d = _dec()
    out = []
    for b in wire:
        out += d.feed(bytes([b]))
    assert len(out) == 2 and not d.refused
    for a, b in zip(scans, out):
        assert b.time_pertaining == pytest.approx(a.time_pertaining, abs=1e-9)
        assert len(b.detections) == len(a.detections)
        for x, y in zip(a.detections, b.detections):
            assert y.range_m == pytest.approx(x.range_m) and y.azimuth_rad == pytest.approx(x.azimuth_rad)
        assert b.volume.max_range_m == pytest.approx(a.volume.max_range_m)
        assert b.volume.azimuth_min_rad == pytest.approx(a.volume.azimuth_min_rad)
    # the scan decodes into the same message the Zenoh contract carries
    msg = schema.decode_from(schema.keys.radar_scan("m", 2), schema.encode(out[0]))
    assert isinstance(msg, schema.RadarScan)


def test_sapient_hostile_frames_are_refused_counted_and_lose_nothing_around_them() -> None:
    d = _dec()
    pb = sapient._pb()
    good1 = sapient.encode_scan(_scan(10.0, [(12.0, 0.3, -0.1)]), d.node_id)
    good2 = sapient.encode_scan(_scan(11.0, []), d.node_id)
    foreign = sapient.encode_scan(_scan(10.5, [(5.0, 0.0, 0.0)]), "someone-else")
    garbage = sapient.frame(b"\xff\x00\x13garbage-not-protobuf")
    m = pb.SapientMessage(node_id=d.node_id)
    m.timestamp.seconds = 10
    rb = m.detection_report.range_bearing
    rb.range, rb.azimuth, rb.elevation = float("nan"), 0.0, 0.0
    rb.range_error = rb.azimuth_error = rb.elevation_error = 0.1
    rb.coordinate_system = 2
    rb.datum = 4
    nan = sapient.frame(m.SerializeToString())
    out = d.feed(good1 + foreign + garbage + nan + good2)
    assert [len(s.detections) for s in out] == [1, 0]
    assert d.refused["unknown node_id"] == 2 and d.refused["not a SAPIENT message"] == 1
    assert sum(d.refused.values()) == 4 and not d.broken
    # an impossible length breaks the stream (the shell reconnects), never the process
    assert d.feed(b"\xff\xff\xff\x7f" + good1) == [] and d.broken


def test_schema_refuses_a_radar_scan_under_another_agents_key_or_with_nan() -> None:
    s = _scan(10.0, [(12.0, 0.3, -0.1)])
    with pytest.raises(schema.SchemaError):
        schema.decode_from(schema.keys.radar_scan("m", 3), schema.encode(s))
    bad = schema.encode(s).replace(b'"range_m":12.0', b'"range_m":NaN')
    with pytest.raises(schema.SchemaError):
        schema.decode(bad)


def test_the_bridges_radar_reads_what_the_companions_transform_undoes() -> None:
    from sim_bridge.field_radar import simulate_scan

    rng = np.random.default_rng(3)
    vol = schema.ScanVolume(max_range_m=25.0, azimuth_min_rad=-1.2, azimuth_max_rad=1.2, elevation_min_rad=-0.8,
                            elevation_max_rad=0.8)
    tiny = np.array([1e-6, 1e-9, 1e-9])
    fwd_ned = Rotation.from_euler("ZYX", [POSE.yaw_rad, POSE.pitch_rad, POSE.roll_rad]).apply([12.0, 1.0, 0.5])
    target = POSE.position_enu_m + C_ENU_NED @ fwd_ned
    scan = simulate_scan(10.0, 2, target, POSE, MOUNT, vol, 20.0, tiny, rng)
    assert len(scan.detections) == 1
    d = scan.detections[0]
    back = target_position_enu(np.array([d.range_m, d.azimuth_rad, d.elevation_rad]), POSE, MOUNT)
    np.testing.assert_allclose(back, target, atol=1e-4)
    behind = POSE.position_enu_m - C_ENU_NED @ fwd_ned
    assert simulate_scan(10.0, 2, behind, POSE, MOUNT, vol, 20.0, tiny, rng).detections == ()


def test_sapient_over_a_real_tcp_socket() -> None:
    import socket as so

    from sim_bridge.field_radar import SapientSender

    srv = so.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    d = _dec()
    tx = SapientSender("127.0.0.1", srv.getsockname()[1], d.node_id)
    tx.send(_scan(10.0, [(12.0, 0.3, -0.1)]))
    conn, _ = srv.accept()
    tx.send(_scan(11.0, []))
    conn.settimeout(2.0)
    out: list[schema.RadarScan] = []
    while len(out) < 2:
        out += d.feed(conn.recv(4096))
    assert [len(s.detections) for s in out] == [1, 0] and tx.sent == 2
    tx.close(), conn.close(), srv.close()
