"""The MAVLink endpoint, sans-I/O: commands, acks, params, missions, setpoints, signing, hostile input."""
from __future__ import annotations

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M

from companion.frames import GeodeticOrigin
from sim_bridge.mavlink_endpoint import MavlinkEndpoint, Signing, signing_timestamp, split_frames
from sim_bridge.vehicle import Flavour, Landed, Mode, Vehicle, VehicleConfig
from tests.mavlink_helpers import Client, decode_all, of_type

ORIGIN = GeodeticOrigin(35.0, 33.0, 100.0)
VEL_MASK = 0b0000_1111_1100_0111  # ignore position, acceleration, yaw, yaw rate


def make(flavour: Flavour = Flavour.PX4, signing: Signing | None = None, **cfg: object) -> MavlinkEndpoint:
    v = Vehicle(VehicleConfig(flavour, **cfg))  # type: ignore[arg-type]
    return MavlinkEndpoint(v, 3, ORIGIN, np.array([10.0, 20.0, 0.0]), signing=signing,
                           signing_time_s=1.7e9)


def send(ep: MavlinkEndpoint, c: Client, t: float = 0.0) -> list:
    for f in c.take():
        ep.on_datagram("api", f, t)
    return decode_all(ep.drain())


def fly(ep: MavlinkEndpoint, t0: float, t1: float) -> float:
    t = t0
    while t < t1 - 1e-9:
        t = round(t + 0.05, 9)
        ep.vehicle.advance(t)
        ep.tick(t)
    ep.drain()
    return t


def test_every_command_acked_unknown_unsupported() -> None:
    ep, c = make(), Client()
    c.mav.command_long_send(3, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    c.mav.command_long_send(3, 1, 31337, 0, 0, 0, 0, 0, 0, 0, 0)
    c.mav.command_int_send(3, 1, 0, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 0, 110.0)  # PX4: AMSL
    acks = of_type(send(ep, c), "COMMAND_ACK")
    assert [(a.command, a.result) for a in acks] == [
        (400, M.MAV_RESULT_ACCEPTED), (31337, M.MAV_RESULT_UNSUPPORTED), (22, M.MAV_RESULT_ACCEPTED)]
    assert acks[0].target_system == 255 and acks[0].target_component == 190
    assert ep.vehicle.armed and ep.vehicle.mode is Mode.TAKEOFF


def test_denied_with_statustext_reason() -> None:
    ep, c = make(ready_after_s=100.0), Client()
    c.mav.command_long_send(3, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    msgs = send(ep, c, 1.0)
    assert of_type(msgs, "COMMAND_ACK")[0].result == M.MAV_RESULT_DENIED
    assert any("EKF" in m.text for m in of_type(msgs, "STATUSTEXT"))
    assert not ep.vehicle.armed
    # SYS_STATUS says not armable until ready
    st = ep.sys_status(1.0)
    assert not st.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK
    assert ep.sys_status(200.0).onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK


def test_heartbeat_modes_and_set_mode_paths() -> None:
    ep, c = make(), Client()
    hb = ep.heartbeat(0.0)
    assert hb.autopilot == M.MAV_AUTOPILOT_PX4 and hb.type == M.MAV_TYPE_QUADROTOR
    assert hb.custom_mode == 0x03040000 and hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    # PX4 DO_SET_MODE: main 4 sub 6 = LAND; offboard refused without setpoints
    c.mav.command_long_send(3, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0)
    ack = of_type(send(ep, c), "COMMAND_ACK")[0]
    assert ack.result == M.MAV_RESULT_DENIED
    c.mav.set_position_target_local_ned_send(0, 3, 1, M.MAV_FRAME_LOCAL_NED, VEL_MASK, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0)
    c.mav.command_long_send(3, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0)
    assert of_type(send(ep, c, 0.5), "COMMAND_ACK")[0].result == M.MAV_RESULT_ACCEPTED
    assert ep.heartbeat(0.5).custom_mode == 0x00060000
    ap, c2 = make(Flavour.ARDUPILOT), Client()
    c2.mav.set_mode_send(3, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4)
    send(ap, c2)
    assert ap.vehicle.mode is Mode.GUIDED and ap.heartbeat(0).custom_mode == 4
    assert ap.heartbeat(0).autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA


def test_wrong_target_ignored_and_counted() -> None:
    ep, c = make(), Client()
    c.mav.command_long_send(7, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    c.mav.command_long_send(3, 42, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    c.mav.set_position_target_local_ned_send(0, 9, 1, M.MAV_FRAME_LOCAL_NED, VEL_MASK, 0, 0, 0, 5, 0, 0, 0, 0, 0, 0, 0)
    assert send(ep, c) == []
    assert ep.rejected["wrong_target"] == 3 and not ep.vehicle.armed


def test_params_list_read_set() -> None:
    ep, c = make(), Client()
    c.mav.param_request_list_send(3, 1)
    values = of_type(send(ep, c), "PARAM_VALUE")
    assert len(values) == values[0].param_count and {v.param_id for v in values} >= {"COM_OF_LOSS_T", "MIS_TAKEOFF_ALT"}
    c.mav.param_set_send(3, 1, b"COM_OF_LOSS_T", 2.5, M.MAV_PARAM_TYPE_REAL32)
    echo = of_type(send(ep, c), "PARAM_VALUE")
    assert echo[0].param_id == "COM_OF_LOSS_T" and echo[0].param_value == 2.5
    assert ep.vehicle.config.offboard_loss_s == 2.5
    c.mav.param_request_read_send(3, 1, b"COM_OF_LOSS_T", -1)
    assert of_type(send(ep, c), "PARAM_VALUE")[0].param_value == 2.5
    for bad in [(b"COM_OF_LOSS_T", float("nan"), M.MAV_PARAM_TYPE_REAL32), (b"COM_OF_LOSS_T", 1e9, 9),
                (b"NO_SUCH", 1.0, 9), (b"COM_OF_LOSS_T", 1.0, M.MAV_PARAM_TYPE_INT32)]:
        c.mav.param_set_send(3, 1, *bad)
        assert send(ep, c) == []
    assert ep.vehicle.config.offboard_loss_s == 2.5 and ep.rejected["bad_param_set"] == 4


def test_empty_mission_and_autopilot_version() -> None:
    ep, c = make(), Client()
    c.mav.mission_request_list_send(3, 1, M.MAV_MISSION_TYPE_FENCE)
    count = of_type(send(ep, c), "MISSION_COUNT")[0]
    assert count.count == 0 and count.mission_type == M.MAV_MISSION_TYPE_FENCE and count.target_system == 255
    c.mav.command_long_send(3, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
    msgs = send(ep, c)
    av = of_type(msgs, "AUTOPILOT_VERSION")[0]
    assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 and av.uid == 3
    assert of_type(msgs, "COMMAND_ACK")[0].result == M.MAV_RESULT_ACCEPTED


def test_telemetry_rates_and_global_position() -> None:
    ep = make()
    for k in range(21):  # 2 s at 10 Hz
        ep.tick(k * 0.1)
    msgs = decode_all(ep.drain())
    assert len(of_type(msgs, "GLOBAL_POSITION_INT")) == 21 and len(of_type(msgs, "LOCAL_POSITION_NED")) == 21
    assert len(of_type(msgs, "HEARTBEAT")) == 3 and len(of_type(msgs, "SYS_STATUS")) == 3
    for name in ("ATTITUDE", "EXTENDED_SYS_STATE", "HOME_POSITION", "GPS_RAW_INT", "BATTERY_STATUS"):
        assert of_type(msgs, name), name
    gp = of_type(msgs, "GLOBAL_POSITION_INT")[0]
    assert np.allclose(ORIGIN.enu_from_geodetic(gp.lat / 1e7, gp.lon / 1e7, gp.alt / 1000), [10, 20, 0], atol=0.02)
    assert decode_all(ep.drain(), "gcs") == []  # drained; both links got copies:
    ep.tick(5.0)
    out = ep.drain()
    assert {name for name, _ in out} == {"api", "gcs"}


def _airborne(ep: MavlinkEndpoint, c: Client) -> float:
    v = ep.vehicle
    if v.config.flavour is Flavour.ARDUPILOT:
        v.set_mode(0.0, Mode.GUIDED)
    v.arm(0.0)
    v.takeoff(0.0, 10.0)
    t = fly(ep, 0.0, 12.0)
    assert v.landed is Landed.IN_AIR
    return t


@pytest.mark.parametrize("vx,vy,vz,mask,frame,reason", [
    (float("nan"), 0, 0, VEL_MASK, M.MAV_FRAME_LOCAL_NED, "bad_setpoint_value"),
    (float("inf"), 0, 0, VEL_MASK, M.MAV_FRAME_LOCAL_NED, "bad_setpoint_value"),
    (1e6, 0, 0, VEL_MASK, M.MAV_FRAME_LOCAL_NED, "bad_setpoint_value"),
    (5, 0, 0, VEL_MASK, M.MAV_FRAME_BODY_NED, "bad_setpoint_frame"),
    (5, 0, 0, (VEL_MASK & ~0b1_1100_0000) | 0b10_0000_0000, M.MAV_FRAME_LOCAL_NED, "bad_setpoint_mask"),  # force
    (5, 0, 0, VEL_MASK & ~0b0_0100_0000, M.MAV_FRAME_LOCAL_NED, "bad_setpoint_mask"),  # ax used, ay, az ignored
    (5, 0, 0, 0b1111_1111_1111, M.MAV_FRAME_LOCAL_NED, "bad_setpoint_mask"),  # nothing used
    (5, 0, 0, VEL_MASK | 0b1000, M.MAV_FRAME_LOCAL_NED, "bad_setpoint_mask"),  # vx ignored, vy used
])
def test_hostile_setpoints_never_move(vx: float, vy: float, vz: float, mask: int, frame: int, reason: str) -> None:
    ep, c = make(Flavour.ARDUPILOT), Client()
    t = _airborne(ep, c)
    p0 = ep.vehicle.position_ned.copy()
    c.mav.set_position_target_local_ned_send(0, 3, 1, frame, mask, 0, 0, 0, vx, vy, vz, 0, 0, 0, 0, 0)
    send(ep, c, t)
    fly(ep, t, t + 3.0)
    assert ep.rejected[reason] == 1
    assert np.linalg.norm(ep.vehicle.position_ned - p0) < 0.05


def test_fuzz_random_bytes_and_corrupted_frames(rng: np.random.Generator) -> None:
    ep, c = make(Flavour.ARDUPILOT), Client()
    t = _airborne(ep, c)
    p0 = ep.vehicle.position_ned.copy()
    c.mav.set_position_target_local_ned_send(0, 3, 1, M.MAV_FRAME_LOCAL_NED, VEL_MASK, 0, 0, 0, 5, 0, 0, 0, 0, 0, 0, 0)
    good = c.take()[0]
    for _ in range(3000):
        kind = rng.integers(4)
        if kind == 0:
            data = rng.bytes(int(rng.integers(1, 300)))
        elif kind == 1:  # one flipped byte in a valid setpoint (bad CRC, or a different field/length)
            b = bytearray(good)
            b[int(rng.integers(len(b)))] ^= int(rng.integers(1, 256))
            data = bytes(b)
        elif kind == 2:  # truncated
            data = good[: int(rng.integers(1, len(good)))]
        else:  # valid header, random payload and length
            b = bytearray(good[:10]) + rng.bytes(int(rng.integers(0, 60)))
            b[1] = int(rng.integers(256))
            data = bytes(b)
        ep.on_datagram("api", data, t)
    ep.drain()
    fly(ep, t, t + 3.0)
    assert np.linalg.norm(ep.vehicle.position_ned - p0) < 0.05 or ep.rejected["bad_frame"] > 0
    # flipped bytes that happen to keep a valid CRC are astronomically unlikely; the vehicle must not have moved
    assert np.linalg.norm(ep.vehicle.position_ned - p0) < 0.05
    assert ep.rejected["bad_frame"] + ep.rejected["garbage_bytes"] > 1000
    # and the endpoint still works
    ep.on_datagram("api", good, t + 3.0)
    fly(ep, t + 3.0, t + 5.0)
    assert ep.vehicle.position_ned[0] - p0[0] > 5.0


def test_split_frames() -> None:
    c = Client()
    c.mav.heartbeat_send(6, 8, 0, 0, 0)
    c.mav.heartbeat_send(6, 8, 0, 0, 0)
    a, b = c.take()
    frames, skipped = split_frames(b"\x00\x01" + a + b"zz" + b + a[:5])
    assert frames == [a, b] and skipped == 4 + 5


KEY = bytes(range(32))


def test_signing_required_and_rejections_counted() -> None:
    ep = make(signing=Signing(KEY))
    ts = signing_timestamp(1.7e9)
    good = Client(key=KEY, timestamp=ts + 10)
    good.mav.command_long_send(3, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    frame = good.take()[0]
    unsigned, wrong = Client(), Client(key=bytes(32), timestamp=ts + 10)
    unsigned.mav.command_long_send(3, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    wrong.mav.command_long_send(3, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    for f in unsigned.take() + wrong.take():
        ep.on_datagram("api", f, 0.0)
    assert not ep.vehicle.armed and ep.drain() == []
    ep.on_datagram("api", frame, 0.0)
    out = decode_all(ep.drain())
    assert ep.vehicle.armed and of_type(out, "COMMAND_ACK")[0].result == M.MAV_RESULT_ACCEPTED
    ep.vehicle.disarm(0.0)
    ep.on_datagram("api", frame, 0.0)  # replay
    assert not ep.vehicle.armed
    assert (ep.rejected["unsigned"], ep.rejected["bad_signature"], ep.rejected["replay"]) == (1, 1, 1)
    # outgoing frames are signed and verify with the key
    ep.tick(0.0)
    frames = [f for name, f in ep.drain() if name == "api"]  # the gcs link carries the same frames
    assert frames and all(f[2] & M.MAVLINK_IFLAG_SIGNED for f in frames)
    checker = M.MAVLink(None)
    checker.signing.secret_key = KEY
    checker.signing.timestamp = ts
    assert {checker.decode(bytearray(f)).get_type() for f in frames} >= {"HEARTBEAT", "STATUSTEXT"}


def test_companion_velocity_acceleration_setpoint_over_real_udp() -> None:
    """AutopilotLink.send_setpoint_enu -> a real UDP datagram -> the endpoint: velocity + acceleration in NED."""
    import socket

    from companion.autopilot import VELOCITY_ONLY_MASK, AutopilotLink, setpoint_mask
    from companion.frames import enu_to_ned
    from tests.mavlink_helpers import free_udp_port

    ep, c = make(Flavour.ARDUPILOT), Client()
    t = _airborne(ep, c)
    port = free_udp_port()
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", port))
    rx.settimeout(5.0)
    link = AutopilotLink(f"udpout:127.0.0.1:{port}", ORIGIN, lambda: t, system_id=1, flavour="ardupilot",
                         target_system=3)
    try:
        v_enu, a_enu = np.array([3.0, -1.0, 0.5]), np.array([1.0, 2.0, -0.5])
        link.send_setpoint_enu(v_enu, a_enu)
        data, _ = rx.recvfrom(1024)
        msg = decode_all([("api", data)])[0]
        assert msg.type_mask == setpoint_mask(acceleration=True) and msg.type_mask & 0b111 == 0b111
        ep.on_datagram("api", data, t)
        sp = ep.vehicle._setpoint
        assert sp is not None and sp.position_ned is None
        np.testing.assert_allclose(sp.velocity_ned, enu_to_ned(v_enu), atol=1e-5)
        np.testing.assert_allclose(sp.acceleration_ned, enu_to_ned(a_enu), atol=1e-5)
        link.send_velocity_enu(v_enu)  # the velocity-only path is unchanged
        data, _ = rx.recvfrom(1024)
        assert decode_all([("api", data)])[0].type_mask == VELOCITY_ONLY_MASK
        ep.on_datagram("api", data, t + 0.05)
        assert ep.vehicle._setpoint.acceleration_ned is None
        with pytest.raises(ValueError, match="acceleration"):
            link.send_setpoint_enu(v_enu, np.array([np.nan, 0.0, 0.0]))
        with pytest.raises(ValueError, match="local_origin_enu_m"):
            link.send_setpoint_enu(v_enu, position_enu_m=np.zeros(3))
        assert not sum(ep.rejected.values())
    finally:
        link.close()
        rx.close()
