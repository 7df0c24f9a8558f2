"""Console commands (re-send until answered), config validation and the emergency link's MAVLink core."""
from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import common as MV

from companion import schema
from companion.mission import ConfigError
from gcs import commands
from gcs import config as gcs_config
from gcs.emergency import MavlinkCore

M = "t1"


def reply(aid: int, rid: str, ok: bool = True, reason: str = "ok") -> bytes:
    return schema.encode(schema.CommandReply(sender=str(aid), time_pertaining=0, time_sent=0, request_id=rid,
                                             command="land", accepted=ok, reason=reason))


class Team:
    """Stands in for the transport: answers from `answers[attempt]` and records what was sent."""

    def __init__(self, answers: list[list[tuple[int, bool, str]]]) -> None:
        self.answers, self.sent = answers, []

    def __call__(self, key: str, payload: bytes, timeout: float) -> list[bytes]:
        cmd = schema.decode(payload, schema.Command)
        self.sent.append((key, cmd.request_id))
        batch = self.answers[len(self.sent) - 1] if len(self.sent) <= len(self.answers) else []
        return [reply(a, cmd.request_id, ok, r) for a, ok, r in batch]


def test_build_checks_arguments():
    c = commands.build("set_goal", "r-1", 1.0, goal_enu=[1, 2, 3])
    assert c.goal_enu == (1.0, 2.0, 3.0) and c.sender == "gcs"
    with pytest.raises(commands.CommandError, match="unknown command"):
        commands.build("explode", "r-2", 1.0)
    with pytest.raises(commands.CommandError, match="goal_enu is required"):
        commands.build("set_goal", "r-3", 1.0)
    with pytest.raises(commands.CommandError, match="three numbers"):
        commands.build("set_weights", "r-4", 1.0, weights=[1, 2])
    with pytest.raises(commands.CommandError, match="w2"):
        commands.build("set_weights", "r-5", 1.0, weights=[1, -2, 1])


def test_re_sent_with_the_same_request_id_until_every_live_agent_answered():
    team = Team([[(1, True, "ok"), (2, True, "ok")], [(3, True, "ok")]])
    cmd = commands.build("land", "req-7", 0.0)
    rnd = commands.send(team, M, "all", cmd, {1, 2, 3}, attempts=3, timeout_s=1.0)
    assert rnd.ok and rnd.attempts == 2 and sorted(rnd.replies) == [1, 2, 3]
    assert team.sent == [(schema.keys.cmd(M, "all"), "req-7")] * 2
    assert rnd.text() == "land all: 3/3 accepted"


def test_refusals_and_silence_are_reported_and_not_ok():
    team = Team([[(1, True, "ok"), (2, False, "autopilot link lost")]])
    rnd = commands.send(team, M, "all", commands.build("engage", "r", 0.0), {1, 2, 3}, attempts=2, timeout_s=1.0)
    assert not rnd.ok and rnd.attempts == 2 and rnd.missing == [3]
    assert rnd.refused == {2: "autopilot link lost"}
    assert "agent 2 refused: autopilot link lost" in rnd.text() and "no answer from agent 3" in rnd.text()


def test_a_command_to_one_agent_ignores_other_senders_and_foreign_request_ids():
    rnd = commands.CommandRound(commands.build("hold", "mine", 0.0), 2, {2})
    rnd.take(reply(3, "mine"))
    rnd.take(reply(2, "someone-elses"))
    rnd.take(b"garbage")
    assert rnd.replies == {} and rnd.unexpected == 3 and not rnd.done
    rnd.take(reply(2, "mine"))
    assert rnd.ok


def test_an_empty_team_still_gets_one_query_and_nobody_answering_is_not_ok():
    team = Team([])
    rnd = commands.send(team, M, "all", commands.build("hold", "r", 0.0), set(), attempts=3, timeout_s=0.1)
    assert len(team.sent) == 1 and not rnd.ok


def test_request_ids_are_unique_and_valid():
    ids = commands.RequestIds()
    a, b = ids(), ids()
    assert a != b
    commands.build("hold", a, 0.0)  # matches the schema's request_id pattern


BASE = {"mission": "demo", "zenoh": {"connect": ["tcp/127.0.0.1:7447"]}}


def test_binding_beyond_loopback_needs_a_token(tmp_path):
    p = tmp_path / "gcs.toml"
    with pytest.raises(ConfigError, match="no_token.*token is required"):
        gcs_config.parse(BASE | {"http": {"bind": "0.0.0.0:8080"}, "no_token": True}, p)
    assert gcs_config.parse(BASE | {"http": {"bind": "0.0.0.0:8080"}}, p).token_path == tmp_path / "gcs.token"
    c = gcs_config.parse(BASE | {"http": {"bind": "0.0.0.0:8080"}, "token": "x" * 20}, p)
    assert c.links()["token"] is True
    assert gcs_config.parse(BASE, p).cfg.http.bind == "127.0.0.1:8080"
    assert gcs_config.parse(BASE | {"http": {"bind": "localhost:9000"}}, p).cfg.http.port == 9000


def test_bad_keys_are_named(tmp_path):
    p = tmp_path / "gcs.toml"
    with pytest.raises(ConfigError, match="colour"):
        gcs_config.parse(BASE | {"colour": "red"}, p)
    with pytest.raises(ConfigError, match="zenoh.connect"):
        gcs_config.parse({"mission": "demo", "zenoh": {"connect": []}}, p)
    with pytest.raises(ConfigError, match="emergency.0.url"):
        gcs_config.parse(BASE | {"emergency": [{"agent_id": 1, "url": "serial:/dev/ttyUSB0"}]}, p)
    with pytest.raises(ConfigError, match="lost_after_s"):
        gcs_config.parse(BASE | {"stale_after_s": 3.0, "lost_after_s": 2.0}, p)


def test_signing_key_file_and_link_flags(tmp_path):
    key = tmp_path / "key.hex"
    key.write_text("ab" * 32 + "\n")
    c = gcs_config.parse(BASE | {"signing_key_file": str(key), "zenoh": {"connect": ["tls/10.0.0.2:7447"]},
                                 "emergency": [{"agent_id": 2, "url": "udpin:127.0.0.1:14550"}]}, tmp_path / "g.toml")
    assert c.signing_key == bytes([0xAB]) * 32
    assert c.links() | {"http_bind": None} == {"zenoh_encrypted": True, "mavlink_signed": True, "token": True,
                                                "http_bind": None}  # no token given: the console makes one
    assert gcs_config.parse(BASE | {"no_token": True}, tmp_path / "g.toml").links()["token"] is False
    assert c.team == [2]
    key.write_text("short")
    with pytest.raises(ConfigError, match="signing_key_file.*32 bytes \\(raw\\) or 64 hex digits"):
        gcs_config.parse(BASE | {"signing_key_file": str(key)}, tmp_path / "g.toml")


def test_shipped_config_loads():
    from pathlib import Path

    c = gcs_config.load(Path(__file__).resolve().parents[2] / "config/gcs.toml")
    assert c.mission is not None and c.mission.mission == c.cfg.mission == "demo"
    assert len(c.cfg.zenoh.connect) == 4 and c.team == [1, 2, 3]


class _Sink:
    def __init__(self) -> None:
        self.buf = b""

    def write(self, b: bytes) -> None:
        self.buf += bytes(b)


def _vehicle_frames(sysid: int, key: bytes | None = None) -> bytes:
    sink = _Sink()
    mav = MV.MAVLink(sink, srcSystem=sysid, srcComponent=1)
    if key is not None:
        mav.signing.secret_key, mav.signing.sign_outgoing, mav.signing.timestamp = key, True, 10**12
    px4_land = (4 << 16) | (6 << 24)
    mav.heartbeat_send(MV.MAV_TYPE_QUADROTOR, MV.MAV_AUTOPILOT_PX4, MV.MAV_MODE_FLAG_SAFETY_ARMED | 1, px4_land, 4)
    mav.global_position_int_send(0, 0, 0, 0, 12_500, 0, 0, 0, 0)
    mav.command_ack_send(MV.MAV_CMD_NAV_LAND, MV.MAV_RESULT_ACCEPTED)
    return sink.buf


def test_mavlink_core_keeps_one_address_per_vehicle_and_frames_commands():
    core = MavlinkCore(None)
    core.on_datagram(_vehicle_frames(2), ("127.0.0.1", 40002), 5.0)
    core.on_datagram(_vehicle_frames(3), ("127.0.0.1", 40003), 5.0)
    v = core.vehicles[2]
    assert v.address == ("127.0.0.1", 40002) and core.vehicles[3].address == ("127.0.0.1", 40003)
    assert v.mode == "land" and v.armed and v.relative_alt_m == pytest.approx(12.5)
    assert core.acks[(2, MV.MAV_CMD_NAV_LAND)][0] == MV.MAV_RESULT_ACCEPTED
    dec = MV.MAVLink(None)
    msg = dec.parse_buffer(core.command_long(3, 1, MV.MAV_CMD_NAV_RETURN_TO_LAUNCH))[0]
    assert (msg.get_type(), msg.target_system, msg.command) == ("COMMAND_LONG", 3, MV.MAV_CMD_NAV_RETURN_TO_LAUNCH)


def test_mavlink_core_signs_and_refuses_unsigned_input_when_keyed():
    key = bytes(range(32))
    core = MavlinkCore(key)
    frame = core.command_long(1, 1, MV.MAV_CMD_NAV_LAND)
    assert frame[0] == 0xFD and frame[2] & MV.MAVLINK_IFLAG_SIGNED
    core.on_datagram(_vehicle_frames(1), ("127.0.0.1", 1), 0.0)  # unsigned: ignored
    assert 1 not in core.vehicles
    core.on_datagram(_vehicle_frames(1, key), ("127.0.0.1", 1), 0.0)
    assert core.vehicles[1].signed and core.vehicles[1].mode == "land"


def test_sitl_console_config_points_at_every_endpoint_of_the_run(tmp_path):
    from pathlib import Path

    from sim_bridge.sitl.console import write_console_config
    from sim_bridge.sitl.plan import prepare

    root = Path(__file__).resolve().parents[2]
    text = (root / "config/scenarios/demo.toml").read_text().replace(
        "warmup_s = 6.0", "warmup_s = 6.0\nzenoh_port_base = 18400\ngcs_port = 25400\nconsole_port = 18590")
    sc = tmp_path / "s.toml"
    sc.write_text(text)
    plan = prepare(sc, tmp_path / "run")
    c = gcs_config.load(write_console_config(plan))
    assert c.cfg.zenoh.connect == [f"tls/127.0.0.1:{18400 + i}" for i in range(4)]  # a run is secure by default
    assert c.signing_key is not None  # and its emergency links sign with the run's key
    assert c.cfg.zenoh.listen == [] and c.cfg.http.bind == "127.0.0.1:18590"
    assert [(v.agent_id, v.url, v.sysid) for v in c.cfg.emergency] == [(i, "udpin:127.0.0.1:25400", i) for i in (1, 2, 3)]
    assert c.mission is not None and c.mission.mission == "demo" and c.team == [1, 2, 3]
    # a token per run, in an owner-only file, carried by the address the harness prints
    from sim_bridge.sitl.console import console_url, pace_for_people

    assert c.cfg.token and (plan.out_dir / "gcs.toml").stat().st_mode & 0o077 == 0
    assert console_url(plan.out_dir / "gcs.toml") == f"http://127.0.0.1:18590/#token={c.cfg.token}"
    pace_for_people(plan, 2.5)
    assert "max_speedup = 2.5" in plan.bridge_file.read_text()


def test_sitl_console_config_in_the_many_hosts_layout_reaches_the_namespaces(tmp_path):
    from pathlib import Path

    from sim_bridge.sitl.console import write_console_config
    from sim_bridge.sitl.plan import prepare

    root = Path(__file__).resolve().parents[2]
    text = (root / "config/scenarios/demo.toml").read_text().replace(
        "warmup_s = 6.0", 'warmup_s = 6.0\nzenoh_port_base = 18400\ngcs_port = 25400\nnetns = true\nnetns_subnet = "10.77.9"')
    sc = tmp_path / "s.toml"
    sc.write_text(text)
    c = gcs_config.load(write_console_config(prepare(sc, tmp_path / "run", insecure=True)))  # no namespace is made
    assert c.cfg.zenoh.connect == ["tcp/10.77.9.1:18400"] + [f"tcp/10.77.9.{10 + i}:{18400 + i}" for i in (1, 2, 3)]
    assert {v.url for v in c.cfg.emergency} == {"udpin:10.77.9.1:25400"}
    assert c.cfg.http.bind == "127.0.0.1:8080"


def test_the_console_is_held_for_review_until_stopped():
    import io
    import threading

    from sim_bridge.sitl.console import hold_console

    stop, out = threading.Event(), io.StringIO()
    threading.Timer(0.2, stop.set).start()
    hold_console("http://127.0.0.1:8080/#token=t", out, lambda: True, stop)
    assert "stays up for review at http://127.0.0.1:8080/#token=t  (Ctrl-C to end)" in out.getvalue()
    hold_console("u", None, lambda: False)  # the console exited: no wait
