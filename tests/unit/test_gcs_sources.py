"""The console's two sources of truth (companion Zenoh status, vehicle MAVLink), vehicle verification, web rules."""
from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as MV

from companion import schema
from companion.frames import GeodeticOrigin
from gcs import cards, websec
from gcs.model import Geometry, TeamModel
from gcs.table import render
from gcs.vehicles import MavlinkCore, VehicleSeen, verify

ORIGIN = GeodeticOrigin(35.0, 33.0, 100.0)
PX4 = {"offboard": 6 << 16, "land": (4 << 16) | (6 << 24), "rtl": (4 << 16) | (5 << 24)}


class _Sink:
    def __init__(self) -> None:
        self.buf = b""

    def write(self, b: bytes) -> None:
        self.buf += bytes(b)


class Vehicle:
    """A PX4-like sender of GCS-link telemetry at a mission ENU position (frames only, sans-I/O)."""

    def __init__(self, sysid: int, enu=(10.0, 20.0, 30.0), origin: GeodeticOrigin = ORIGIN) -> None:
        self.sink = _Sink()
        self.mav = MV.MAVLink(self.sink, srcSystem=sysid, srcComponent=1)
        self.enu, self.origin = enu, origin

    def frames(self, mode: str = "offboard", armed: bool = True, skip: int = 0) -> bytes:
        self.mav.seq = (self.mav.seq + skip) % 256  # `skip` frames lost on the way
        lat, lon, alt = self.origin.geodetic_from_enu(self.enu)
        self.mav.heartbeat_send(MV.MAV_TYPE_QUADROTOR, MV.MAV_AUTOPILOT_PX4,
                                (MV.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0) | 1, PX4[mode], 4)
        self.mav.global_position_int_send(0, int(lat * 1e7), int(lon * 1e7), int(alt * 1000), int(self.enu[2] * 1000),
                                          0, 0, 0, 0)
        self.mav.sys_status_send(0, 0, 0, 0, 15800, -1, 72, 0, 0, 0, 0, 0, 0)
        self.mav.gps_raw_int_send(0, 3, 0, 0, 0, 0, 0, 0, 0, 11)
        out, self.sink.buf = self.sink.buf, b""
        return out


def status(aid: int, pos=(10.0, 20.0, 30.0), mode: str = "tracking", armed: bool = True) -> schema.Status:
    return schema.Status(sender=str(aid), time_pertaining=0, time_sent=0, mode=mode, armed=armed,
                         autopilot_link_ok=True, position_enu=pos)


def test_the_vehicle_view_reads_what_a_ground_station_reads_and_counts_lost_frames():
    core, v = MavlinkCore(None), Vehicle(2, (12.0, -5.0, 31.0))
    core.on_datagram(v.frames(), ("127.0.0.1", 40002), 1.0)
    core.on_datagram(v.frames(skip=4), ("127.0.0.1", 40002), 2.0)
    seen = core.vehicles[2]
    j = seen.to_json(2.5, ORIGIN, 2.5, 5.0)
    assert j["mode"] == "offboard" and j["armed"] and j["state"] == "ok"
    assert j["battery_fraction"] == pytest.approx(0.72) and j["battery_voltage_v"] == pytest.approx(15.8)
    assert (j["gps_fix"], j["gps_satellites"]) == (3, 11)
    assert j["position"] == pytest.approx([12.0, -5.0, 31.0], abs=0.05)
    # 8 frames received, 4 lost in the gap: quality 8/12
    assert (seen.received, seen.lost) == (8, 4) and j["link_quality"] == pytest.approx(8 / 12)
    assert seen.to_json(5.0, ORIGIN, 2.5, 5.0)["state"] == "stale"
    assert seen.to_json(7.1, ORIGIN, 2.5, 5.0)["state"] == "lost"


AREA = dict(area_min=(0.0, 0.0, 0.0), area_max=(300.0, 300.0, 100.0))


def _seen(sysid: int, enu, origin=ORIGIN, addr=("127.0.0.1", 40000), now=1.0) -> VehicleSeen:
    core = MavlinkCore(None)
    core.on_datagram(Vehicle(sysid, enu, origin).frames(), addr, now)
    return core.vehicles[sysid]


def test_a_vehicle_of_another_mission_is_refused_and_ours_accepted():
    ours = _seen(2, (100.0, 100.0, 30.0))
    assert verify(ours, 2, 1.5, signing=False, origin=ORIGIN, **AREA).ok
    # the same system id, flying around another mission's origin 2 km away
    other = _seen(2, (100.0, 100.0, 30.0), GeodeticOrigin(35.02, 33.0, 100.0))
    v = verify(other, 2, 1.5, signing=False, origin=ORIGIN, **AREA)
    assert not v.ok and "foreign vehicle refused" in v.reason
    # inside the area but not where our companion says vehicle 2 is
    gap = ours.gap_m(ORIGIN, (250.0, 250.0, 30.0), 0.0, 1.5)
    assert gap == pytest.approx(math.dist((100.0, 100.0), (250.0, 250.0)), abs=0.1)
    v = verify(ours, 2, 1.5, signing=False, origin=ORIGIN, companion_gap_m=gap, **AREA)
    assert not v.ok and "m from where companion 2 says" in v.reason
    # no geometry and no key: cannot tell, refused
    v = verify(ours, 2, 1.5, signing=False, origin=None, area_min=None, area_max=None)
    assert not v.ok and "no signing key and no mission_file" in v.reason
    # signed with the team key: the key is the identity (unsigned frames never reach the view)
    assert verify(other, 2, 1.5, signing=True, origin=ORIGIN, **AREA).ok
    # a silent vehicle, none at all
    assert not verify(ours, 2, 9.0, signing=True, origin=ORIGIN, **AREA).ok
    assert not verify(None, 2, 1.0, signing=True, origin=ORIGIN, **AREA).ok


def test_a_companion_report_is_compared_with_where_the_vehicle_was_when_it_was_read():
    """Lock-step SITL runs ~10x real time: a 0.5 s old report is 75 m behind the latest position, not wrong."""
    core, v = MavlinkCore(None), Vehicle(1, (0.0, 0.0, 30.0))
    for i in range(20):  # 150 m/s of console time along east
        v.enu = (7.5 * i, 0.0, 30.0)
        core.on_datagram(v.frames(), ("127.0.0.1", 1), 10.0 + 0.05 * i)
    seen = core.vehicles[1]
    assert seen.enu(ORIGIN)[0] == pytest.approx(142.5, abs=0.1)
    assert seen.gap_m(ORIGIN, (75.0, 0.0, 30.0), 9.0, 11.0) == pytest.approx(0.0, abs=0.1)
    assert seen.gap_m(ORIGIN, (75.0, 40.0, 30.0), 9.0, 11.0) == pytest.approx(40.0, abs=0.1)
    assert seen.gap_m(ORIGIN, (75.0, 0.0, 30.0), 20.0, 21.0) is None


def test_two_sources_under_one_system_id_are_refused():
    core = MavlinkCore(None)
    core.on_datagram(Vehicle(3, (50.0, 50.0, 30.0)).frames(), ("127.0.0.1", 40003), 1.0)
    core.on_datagram(Vehicle(3, (52.0, 50.0, 30.0)).frames(), ("127.0.0.1", 50003), 1.2)
    v = verify(core.vehicles[3], 3, 1.3, signing=True, origin=ORIGIN, **AREA)
    assert not v.ok and "2 vehicles claim system id 3" in v.reason


def _card(state="ok", mode="tracking", armed=True, pos=(10.0, 20.0, 30.0)):
    return {"state": state, "mode": mode, "armed": armed, "position": None if pos is None else list(pos)}


def _vj(mode="offboard", armed=True, pos=(10.0, 20.0, 30.0), state="ok", age=0.3):
    return {"state": state, "mode": mode, "armed": armed, "position": list(pos), "heartbeat_age_s": age}


def test_a_card_flags_disagreement_between_companion_and_autopilot():
    ok = cards.judge(_card(), _vj(), True, None, (True, "ok"), 0.0)
    assert ok.severity == "ok" and ok.flags == () and ok.position_source == "companion"
    land = cards.judge(_card(), _vj(mode="land"), True, None, (True, "ok"), 0.0)
    assert land.severity == "alarm" and ("alarm", "companion says tracking, autopilot in LAND") in land.flags
    moved = cards.judge(_card(), _vj(pos=(40.0, 20.0, 30.0)), True, None, (True, "ok"), 0.0, position_gap_m=30.0)
    assert moved.severity == "warning" and "positions differ by 30 m" in moved.flags[0][1]
    # commanded LAND: fine while the grace runs, an alarm after, info once reached
    assert cards.judge(_card(), _vj(), True, ("land", 0.0, False), (True, ""), 1.0).severity != "alarm"
    late = cards.judge(_card(mode="land"), _vj(), True, ("land", 0.0, False), (True, ""), 5.0)
    assert ("alarm", "commanded LAND not reached: autopilot in OFFBOARD") in late.flags
    done = cards.judge(_card(mode="land"), _vj(mode="land"), True, ("land", 0.0, False), (True, ""), 5.0)
    assert done.severity == "ok" and done.flags[0][0] == "info"
    # landed: PX4 drops to HOLD once disarmed on the ground, which is no alarm; back up in OFFBOARD is a warning
    down = cards.judge(_card(mode="land", armed=False), _vj(mode="hold", armed=False), True, ("land", 0.0, True), (True, ""), 30.0)
    assert down.flags == (("info", "down and disarmed after the commanded LAND"),)
    up = cards.judge(_card(), _vj(), True, ("land", 0.0, True), (True, ""), 30.0)
    assert ("warning", "left the commanded LAND: autopilot in OFFBOARD") in up.flags


def test_a_lost_companion_leaves_its_vehicle_on_the_map_and_a_lost_vehicle_link_is_an_alarm():
    c = cards.judge(_card(state="lost", pos=(0.0, 0.0, 30.0)), _vj(pos=(5.0, 6.0, 7.0)), True, None, (True, ""), 0.0)
    assert c.position == [5.0, 6.0, 7.0] and c.position_source == "mavlink"
    assert c.flags[0] == ("alarm", "COMPANION LOST: vehicle shown from MAVLink; emergency commands work")
    v = cards.judge(_card(), _vj(state="lost", age=7.0), True, None, (False, "lost"), 0.0)
    assert v.severity == "alarm" and v.flags[0] == ("alarm", "VEHICLE LINK LOST: no heartbeat for 7 s")
    assert v.position_source == "companion"


def test_the_model_shows_both_sources_and_the_table_says_the_same():
    m = TeamModel("t", Geometry(origin=ORIGIN, known=True), links={1, 2})
    core = MavlinkCore(None)
    v1, v2 = Vehicle(1, (10.0, 20.0, 30.0)), Vehicle(2, (60.0, 20.0, 30.0))
    core.on_datagram(v1.frames(), ("127.0.0.1", 1), 0.0)
    core.on_datagram(v2.frames(mode="land"), ("127.0.0.1", 2), 0.0)
    m.on_message(status(1), 0.0)
    m.on_message(status(2, (60.0, 20.0, 30.0)), 0.0)
    snap = m.snapshot(0.5, vehicles={1: core.vehicles[1], 2: core.vehicles[2]})
    cards_ = {a["id"]: a for a in snap["agents"]}
    assert cards_[1]["card"]["severity"] == "ok" and cards_[1]["verified"]["ok"]
    assert cards_[2]["card"]["severity"] == "alarm" and cards_[2]["vehicle"]["mode"] == "land"
    assert snap["run"]["state"] == "live"
    text = render(snap)
    assert "agent 2 ALARM: companion says tracking, autopilot in LAND" in text
    # the companions go silent: cards lost, vehicle 1 still placed from MAVLink, the run is "silent"
    core.on_datagram(v1.frames(), ("127.0.0.1", 1), 4.0)
    snap = m.snapshot(4.0, vehicles={1: core.vehicles[1], 2: core.vehicles[2]})
    a1 = snap["agents"][0]
    assert a1["state"] == "lost" and a1["card"]["position_source"] == "mavlink"
    assert snap["run"]["state"] == "silent" and "NO COMPANION HEARD" in render(snap)
    # vehicle 2 stops too: a logged, critical event
    m.snapshot(9.5, vehicles={1: core.vehicles[1], 2: core.vehicles[2]})
    assert any(e.text == "vehicle 2: MAVLink link LOST" and e.severity == "critical" for e in m.events)


def test_the_end_of_a_mission_is_a_banner_and_a_replay_is_badged():
    m = TeamModel("t")
    m.on_message(status(1), 0.0)
    m.on_message(schema.SimClock(sender="bridge", time_pertaining=40, time_sent=40, step=40, sim_time_s=40.0,
                                 dt_s=1.0, mode="lockstep", final=True), 0.1)
    run = m.snapshot(0.2)["run"]
    assert run["state"] == "ended" and run["text"].startswith("MISSION OVER at step 40")
    m.replay = True
    assert m.snapshot(0.3)["run"]["text"].startswith("REPLAY")
    # a clock that stops without its final step (the bridge killed): over or stuck, said so
    m = TeamModel("t")
    m.on_message(status(1), 0.0)
    m.on_message(schema.SimClock(sender="bridge", time_pertaining=9, time_sent=9, step=9, sim_time_s=9.0,
                                 dt_s=1.0, mode="lockstep"), 0.0)
    m.on_message(status(1), 5.5)
    run = m.snapshot(6.0)["run"]
    assert run["state"] == "stopped" and "SIMULATION CLOCK STOPPED at step 9" in run["text"]
    assert TeamModel("t").snapshot(0.0)["run"]["state"] == "waiting"


def test_an_accepted_goal_is_the_goal_the_map_draws():
    m = TeamModel("t", Geometry(goal=(286.0, 282.0, 30.0)))
    assert m.snapshot(0.0)["geometry"]["goal_source"] == "mission file"
    m.on_goal_set((100.0, 50.0, 20.0), 1.0)
    g = m.snapshot(1.0)["geometry"]
    assert g["goal"] == [100.0, 50.0, 20.0] and g["goal_source"] == "operator"


HOSTS = websec.own_hosts("127.0.0.1", 8080)


@pytest.mark.parametrize("method,path,host,origin,site,auth,want", [
    ("GET", "/", "127.0.0.1:8080", None, None, False, None),  # the page itself
    ("GET", "/", "localhost:8080", None, None, False, None),
    ("GET", "/", "evil.example:8080", None, None, False, 421),  # DNS rebinding
    ("GET", "/api/snapshot", "attacker.test:8080", None, None, True, 421),
    ("GET", "/api/snapshot", "127.0.0.1:8080", "http://evil.example", None, True, 403),  # cross-origin read
    ("GET", "/api/snapshot", "127.0.0.1:8080", None, None, False, 401),
    ("GET", "/api/snapshot", "127.0.0.1:8080", None, None, True, None),
    ("POST", "/api/command", "127.0.0.1:8080", "http://evil.example", None, True, 403),
    ("POST", "/api/command", "127.0.0.1:8080", "null", None, True, 403),  # sandboxed frame
    ("POST", "/api/command", "127.0.0.1:8080", None, None, False, 403),
    ("POST", "/api/command", "127.0.0.1:8080", "http://127.0.0.1:8080", "cross-site", True, 403),
    ("POST", "/api/command", "127.0.0.1:8080", "http://127.0.0.1:8080", "same-origin", False, 401),
    ("POST", "/api/emergency", "127.0.0.1:8080", "http://127.0.0.1:8080", "same-origin", True, None),
    ("POST", "/api/emergency", "127.0.0.1:8080", None, None, True, None),  # the CLI: token, no Origin
    ("GET", "/ws", "127.0.0.1:8080", "http://evil.example", None, True, 403),
    ("GET", "/ws", "127.0.0.1:8080", "http://localhost:8080", None, True, None),
])
def test_web_rules(method, path, host, origin, site, auth, want):
    r = websec.refusal(method, path, host, origin, site, HOSTS, auth, True)
    assert (None if r is None else r[0]) == want, r


def test_own_hosts_of_a_wildcard_bind_are_the_named_ones_and_loopback():
    h = websec.own_hosts("0.0.0.0", 8080, ["gcs.field.lan:8080"])
    assert "gcs.field.lan:8080" in h and "127.0.0.1:8080" in h and "0.0.0.0:8080" not in h
    assert websec.own_hosts("10.0.0.5", 80) == frozenset({"10.0.0.5:80"})
