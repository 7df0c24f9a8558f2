"""The bridge as a real process in --realtime mode, driven by pymavlink over real UDP sockets.

One bridge with six vehicles; each test flies its own vehicle on its own API port:
1 ArduPilot GUIDED stop-after-3-s, 2 PX4 offboard loss → Hold, 3 PX4 geofence breach,
4 PX4 outside the fence (arm refused), 5 ArduPilot client-heartbeat loss → LAND,
6 ArduPilot under a barrage of hostile datagrams.
"""
from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as M

from tests.mavlink_helpers import free_udp_run, write_scenario

pytestmark = [pytest.mark.realtime, pytest.mark.slow]
VEL_MASK = 0b0000_1111_1100_0111
AGENTS = [(1, "ardupilot", (0.0, 0.0, 0.0)), (2, "px4", (40.0, 0.0, 0.0)), (3, "px4", (80.0, 0.0, 0.0)),
          (4, "px4", (-200.0, 0.0, 0.0)), (5, "ardupilot", (0.0, 40.0, 0.0)), (6, "ardupilot", (40.0, 40.0, 0.0))]
EXTRA = """
[bridge.vehicle]
link_loss_s = 3.0
link_loss_action = "land"

[safety]
takeoff_altitude_m = 10.0  # below the ceiling of this low area
"""
AREA = ((-50.0, -50.0, 0.0), (350.0, 350.0, 15.0))


@pytest.fixture(scope="module")
def bridge(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[int, Any]]:
    base = free_udp_run(len(AGENTS))
    conns = {aid: mavutil.mavlink_connection(f"udpin:127.0.0.1:{base + aid - 1}", source_system=255,
                                             source_component=190, dialect="common") for aid, _, _ in AGENTS}
    path = write_scenario(tmp_path_factory.mktemp("udp") / "s.toml", AGENTS, base, None, EXTRA, area=AREA,
                          bridge_extra='geofence_action = "hold"')
    proc = subprocess.Popen([sys.executable, "-m", "companion.cli.main", "bridge", path, "--realtime", "--no-zenoh"],
                            cwd=Path(__file__).parent.parent.parent, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        for c in conns.values():
            hb = c.wait_heartbeat(timeout=20)
            assert hb is not None, "no heartbeat from the bridge"
        yield conns
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=20)
        for c in conns.values():
            c.close()
        assert proc.returncode == 0, out.decode()


def flush(c: Any) -> None:
    """Discard telemetry queued while other tests ran (a full socket buffer drops new datagrams)."""
    while c.recv_match(blocking=False) is not None:
        pass


def command(c: Any, sysid: int, cmd: int, *params: float, timeout: float = 2.0) -> Any:
    p = list(params) + [0.0] * (7 - len(params))
    c.mav.command_long_send(sysid, 1, cmd, 0, *p)
    deadline = time.monotonic() + timeout
    c.texts = []
    while time.monotonic() < deadline:
        m = c.recv_match(type=["COMMAND_ACK", "STATUSTEXT"], blocking=True, timeout=0.2)
        if m is not None and m.get_type() == "STATUSTEXT":
            c.texts.append(m.text)
        elif m is not None and m.command == cmd:
            return m
    raise AssertionError(f"no COMMAND_ACK for {cmd}")


def wait_for(c: Any, name: str, pred: Any, timeout: float) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        m = c.recv_match(type=name, blocking=True, timeout=0.2)
        if m is not None and pred(m):
            return m
    raise AssertionError(f"no {name} matching within {timeout} s")


def takeoff(c: Any, sysid: int, ardupilot: bool, alt: float = 5.0, heartbeats: bool = False) -> None:
    flush(c)
    if ardupilot:
        assert command(c, sysid, M.MAV_CMD_DO_SET_MODE, 1, 4).result == M.MAV_RESULT_ACCEPTED
    assert command(c, sysid, M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
    p7 = alt if ardupilot else 100.0 + alt  # PX4 takes AMSL (origin at 100 m), ArduPilot relative
    assert command(c, sysid, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, p7).result == 0
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline:
        if heartbeats:
            c.mav.heartbeat_send(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        m = c.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=0.5)
        if m is not None and m.relative_alt > (alt - 0.4) * 1000:
            return
    raise AssertionError("takeoff did not reach its altitude")


def stream(c: Any, sysid: int, v_ned: tuple[float, float, float], seconds: float, rate: float = 20.0) -> None:
    end = time.monotonic() + seconds
    c.texts = []
    while time.monotonic() < end:
        c.mav.set_position_target_local_ned_send(0, sysid, 1, M.MAV_FRAME_LOCAL_NED, VEL_MASK, 0, 0, 0, *v_ned,
                                                 0, 0, 0, 0, 0)
        t_next = time.monotonic() + 1.0 / rate
        while time.monotonic() < t_next:
            m = c.recv_match(blocking=True, timeout=max(0.0, t_next - time.monotonic()))
            if m is not None and m.get_type() == "STATUSTEXT":
                c.texts.append(m.text)
            elif m is not None and m.get_type() == "HEARTBEAT":
                c.last_mode = m.custom_mode
            elif m is not None and m.get_type() in ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"):
                c.last_boot_ms = m.time_boot_ms


def speed(c: Any) -> float:
    m = wait_for(c, "LOCAL_POSITION_NED", lambda m: True, 2)
    return math.sqrt(m.vx ** 2 + m.vy ** 2 + m.vz ** 2)


def test_heartbeat_identity_and_rate(bridge: dict[int, Any]) -> None:
    c = bridge[2]
    flush(c)
    hb = wait_for(c, "HEARTBEAT", lambda m: True, 3)
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (2, 1)
    assert hb.autopilot == M.MAV_AUTOPILOT_PX4 and hb.type == M.MAV_TYPE_QUADROTOR
    assert wait_for(bridge[1], "HEARTBEAT", lambda m: True, 3).autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
    t0 = time.monotonic()
    n = 0
    while time.monotonic() - t0 < 3.2:
        if c.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2) is not None:
            n += 1
    assert 2 <= n <= 5
    t0, stamps = time.monotonic(), []
    while time.monotonic() - t0 < 3.0:
        m = c.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=0.2)
        if m is not None:
            stamps.append(m.time_boot_ms)
    # rate on the vehicle's own clock (client scheduling on a loaded machine does not matter)
    # 10 Hz nominal; a starved process on a loaded 2-core machine may skip a tick, never send faster
    rate = (len(stamps) - 1) / ((stamps[-1] - stamps[0]) / 1000.0)
    assert len(stamps) >= 5 and 8.0 <= rate <= 10.5, rate


def test_ardupilot_guided_stops_3_s_after_setpoints(bridge: dict[int, Any]) -> None:
    c = bridge[1]
    takeoff(c, 1, ardupilot=True)
    stream(c, 1, (3.0, 0.0, 0.0), 3.0)
    boot_ms_at_last_setpoint = c.last_boot_ms  # vehicle clock (time_boot_ms) seen when the last setpoint left
    samples = []  # (time_boot_ms, horizontal speed), on the vehicle's own clock: immune to client scheduling
    end = time.monotonic() + 6.0
    while time.monotonic() < end:
        m = c.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.2)
        if m is not None:
            samples.append((m.time_boot_ms, math.hypot(m.vx, m.vy)))
    rel = [((t - boot_ms_at_last_setpoint) / 1000.0, v) for t, v in samples]
    early = [v for t, v in rel if 0.0 < t < 2.7]
    assert early and min(early) > 2.9, f"slowed down before 3 s: {rel}"  # kept the setpoint's velocity
    assert all(v < 2.9 for t, v in rel if t > 5.0), f"not stopping: {rel}"  # telemetry may lag, never lead
    assert samples[-1][1] < 0.2  # stopped
    assert wait_for(c, "HEARTBEAT", lambda m: True, 2).custom_mode == 4  # still GUIDED


def test_px4_offboard_refused_then_loss_to_hold(bridge: dict[int, Any]) -> None:
    c = bridge[2]
    takeoff(c, 2, ardupilot=False)
    ack = command(c, 2, M.MAV_CMD_DO_SET_MODE, 1, 6)
    assert ack.result == M.MAV_RESULT_DENIED
    assert any("Offboard" in t for t in c.texts)
    stream(c, 2, (0.0, 2.0, 0.0), 1.0)
    c.mav.set_position_target_local_ned_send(0, 2, 1, M.MAV_FRAME_LOCAL_NED, VEL_MASK, 0, 0, 0, 0, 2, 0, 0, 0, 0, 0, 0)
    assert command(c, 2, M.MAV_CMD_DO_SET_MODE, 1, 6).result == M.MAV_RESULT_ACCEPTED
    stream(c, 2, (0.0, 2.0, 0.0), 2.0)
    t_end = time.monotonic()
    assert c.last_mode == 0x00060000  # seen in offboard while streaming
    wait_for(c, "STATUSTEXT", lambda m: "Failsafe" in m.text and "offboard" in m.text, 3)
    assert time.monotonic() - t_end > 0.7
    assert wait_for(c, "HEARTBEAT", lambda m: True, 2).custom_mode == 0x03040000


def test_geofence_breach_holds(bridge: dict[int, Any]) -> None:
    c = bridge[3]
    takeoff(c, 3, ardupilot=False)
    stream(c, 3, (0.0, 0.0, -3.0), 0.5)
    assert command(c, 3, M.MAV_CMD_DO_SET_MODE, 1, 6).result == M.MAV_RESULT_ACCEPTED
    end = time.monotonic() + 8
    seen = False
    while time.monotonic() < end and not seen:
        stream(c, 3, (0.0, 0.0, -3.0), 0.2)
        seen = any("Geofence" in t for t in c.texts)
    assert seen
    m = wait_for(c, "GLOBAL_POSITION_INT", lambda m: True, 2)
    assert m.relative_alt < 17_000
    assert wait_for(c, "HEARTBEAT", lambda m: True, 2).custom_mode == 0x03040000


def test_arm_refused_outside_fence(bridge: dict[int, Any]) -> None:
    c = bridge[4]
    flush(c)
    ack = command(c, 4, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack.result == M.MAV_RESULT_DENIED
    assert any("geofence" in t for t in c.texts)
    st = wait_for(c, "SYS_STATUS", lambda m: True, 3)
    assert not st.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK
    assert not wait_for(c, "HEARTBEAT", lambda m: True, 2).base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED


def test_client_heartbeat_loss_lands(bridge: dict[int, Any]) -> None:
    c = bridge[5]
    takeoff(c, 5, ardupilot=True, heartbeats=True)
    c.mav.heartbeat_send(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    t_last = time.monotonic()
    wait_for(c, "STATUSTEXT", lambda m: "data link lost" in m.text, 6)
    assert time.monotonic() - t_last > 2.5
    assert wait_for(c, "HEARTBEAT", lambda m: True, 2).custom_mode == 9  # LAND


def test_hostile_datagrams_never_move_the_vehicle(bridge: dict[int, Any]) -> None:
    import numpy as np

    c = bridge[6]
    takeoff(c, 6, ardupilot=True)
    rng = np.random.default_rng(6)
    good = M.MAVLink(None, 255, 190)
    frames = []
    nan = float("nan")
    for args in [(0, 6, 1, M.MAV_FRAME_LOCAL_NED, VEL_MASK, 0, 0, 0, nan, 0, 0, 0, 0, 0, 0, 0),
                 (0, 6, 1, M.MAV_FRAME_LOCAL_NED, VEL_MASK, 0, 0, 0, 1e9, 0, 0, 0, 0, 0, 0, 0),
                 (0, 7, 1, M.MAV_FRAME_LOCAL_NED, VEL_MASK, 0, 0, 0, 5, 0, 0, 0, 0, 0, 0, 0),  # wrong system
                 (0, 6, 99, M.MAV_FRAME_LOCAL_NED, VEL_MASK, 0, 0, 0, 5, 0, 0, 0, 0, 0, 0, 0)]:  # wrong component
        frames.append(good.set_position_target_local_ned_encode(*args).pack(good))
    valid = good.set_position_target_local_ned_encode(0, 6, 1, M.MAV_FRAME_LOCAL_NED, VEL_MASK, 0, 0, 0, 5, 0, 0,
                                                      0, 0, 0, 0, 0).pack(good)
    bad_crc = bytearray(valid)
    bad_crc[-1] ^= 0xFF
    frames.append(bytes(bad_crc))
    start = wait_for(c, "LOCAL_POSITION_NED", lambda m: math.sqrt(m.vx ** 2 + m.vy ** 2 + m.vz ** 2) < 0.02, 15)
    end = time.monotonic() + 3.0
    sent = 0
    while time.monotonic() < end:
        for f in frames:
            c.write(f)
        c.write(rng.bytes(int(rng.integers(1, 280))))
        c.write(valid[: int(rng.integers(1, len(valid)))])  # truncated
        sent += len(frames) + 2
        c.recv_match(blocking=True, timeout=0.02)
    flush(c)
    now = wait_for(c, "LOCAL_POSITION_NED", lambda m: True, 2)
    assert math.dist((now.x, now.y, now.z), (start.x, start.y, start.z)) < 0.1, "hostile input moved the vehicle"
    assert sent > 300
    # and the vehicle still answers and flies on valid input
    assert command(c, 6, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION).result == 0
    stream(c, 6, (2.0, 0.0, 0.0), 1.5)
    assert wait_for(c, "LOCAL_POSITION_NED", lambda m: True, 2).vx > 1.5


KEY = bytes(range(1, 33))


def test_signing_over_udp(tmp_path: Path) -> None:
    """With a key configured: signed commands are answered (and signed); unsigned and wrong-key ones are not."""
    base = free_udp_run(1)
    c = mavutil.mavlink_connection(f"udpin:127.0.0.1:{base}", source_system=255, source_component=190,
                                   dialect="common")
    path = write_scenario(tmp_path / "sig.toml", [(1, "px4", (0.0, 0.0, 0.0))], base, None)
    text = Path(path).read_text().replace("[bridge.mavlink]", f'[bridge.mavlink]\nsigning_key_hex = "{KEY.hex()}"')
    Path(path).write_text(text)
    proc = subprocess.Popen([sys.executable, "-m", "companion.cli.main", "bridge", path, "--realtime", "--no-zenoh"],
                            cwd=Path(__file__).parent.parent.parent, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        assert c.wait_heartbeat(timeout=20) is not None
        c.setup_signing(KEY, sign_outgoing=True)  # pymavlink now also verifies what the bridge sends
        assert wait_for(c, "HEARTBEAT", lambda m: True, 3) is not None
        s = c.mav.signing
        assert s.goodsig_count > 0 and s.badsig_count == 0, (s.sig_count, s.badsig_count)  # the bridge signs
        # unsigned: no answer
        c.mav.signing.sign_outgoing = False
        c.mav.command_long_send(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
        assert c.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.5) is None
        # wrong key: no answer
        c.mav.signing.secret_key, c.mav.signing.sign_outgoing = bytes(32), True
        c.mav.command_long_send(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
        c.mav.signing.secret_key = KEY
        assert c.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.5) is None
        # right key: answered
        ack = command(c, 1, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, timeout=3)
        assert ack.result == M.MAV_RESULT_ACCEPTED
    finally:
        c.close()
        proc.terminate()
        out, _ = proc.communicate(timeout=20)
    log = out.decode()
    assert proc.returncode == 0, log
    assert "'unsigned': 1" in log and "'bad_signature': 1" in log, log
