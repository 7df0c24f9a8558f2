"""The console's second source of truth: each vehicle's own MAVLink GCS link, as QGroundControl reads it. Pure.

:class:`MavlinkCore` is sans-I/O (datagrams in with the console's receive time,
frames out): it keeps one :class:`VehicleSeen` per system id with what the
autopilot itself says (mode, armed, battery, GPS, position, home, heartbeat time,
link quality from the MAVLink sequence numbers), independent of the companions.
:func:`verify` decides whether a vehicle heard under an agent's system id is
this mission's vehicle before the emergency path commands it.
"""
from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as M

from companion.autopilot import decode_mode
from companion.frames import GeodeticOrigin

log = logging.getLogger(__name__)
GCS_SYSID, GCS_COMPID = 255, 190
#: MAVLink signing epoch (2015-01-01) in UNIX seconds; the timestamp counts 10 µs ticks from it
SIGNING_EPOCH_S = 1420070400
#: modes an emergency action should bring the vehicle to (PX4 / ArduPilot names as `decode_mode` gives them)
EXPECTED_MODES = {"land": ("land",), "return": ("rtl", "land")}
#: autopilot modes in which a companion can be flying its plan
COMPANION_MODES = ("offboard", "guided")
RATE_WINDOW_S = 5.0
#: two sources under one system id within this window: a conflict
CONFLICT_WINDOW_S = 5.0


@dataclass
class VehicleSeen:
    """What one autopilot (one system id on one socket) said last; times on the console's clock."""

    sysid: int
    address: tuple[str, int] | None = None
    addresses: dict[tuple[str, int], float] = field(default_factory=dict)  # source address -> last heard
    heartbeat_at: float | None = None
    first_heartbeat_at: float | None = None
    flavour: str | None = None
    mode: str = "unknown"
    armed: bool = False
    landed_state: str | None = None
    lat_deg: float | None = None
    lon_deg: float | None = None
    alt_amsl_m: float | None = None
    relative_alt_m: float | None = None
    velocity_ned_m_s: tuple[float, float, float] | None = None
    position_at: float | None = None
    home: tuple[float, float, float] | None = None  # lat, lon, alt AMSL
    battery_fraction: float | None = None
    battery_voltage_v: float | None = None
    gps_fix: int | None = None
    gps_satellites: int | None = None
    signed: bool = False
    received: int = 0
    lost: int = 0
    #: recent positions (receive time, lat, lon, alt AMSL): a companion's report is compared with the vehicle's
    #: own position when the companion read it, not with the latest (lock-step SITL runs many times real time)
    track: deque[tuple[float, float, float, float]] = field(default_factory=lambda: deque(maxlen=400))
    _seq: dict[int, int] = field(default_factory=dict)  # compid -> last sequence number
    _times: deque[float] = field(default_factory=lambda: deque(maxlen=2000))

    def count(self, compid: int, seq: int, now: float) -> None:
        """Link quality as a GCS judges it: gaps in the sender's MAVLink sequence are lost frames."""
        last = self._seq.get(compid)
        if last is not None:
            gap = (seq - last - 1) % 256
            if gap < 128:  # a big jump is a restart or reordering, not 200 lost frames
                self.lost += gap
        self._seq[compid] = seq
        self.received += 1
        self._times.append(now)

    def link_quality(self) -> float | None:
        total = self.received + self.lost
        return None if total == 0 else self.received / total

    def rate_hz(self, now: float) -> float:
        n = sum(1 for t in self._times if now - t <= RATE_WINDOW_S)
        return n / RATE_WINDOW_S

    def sources(self, now: float) -> list[tuple[str, int]]:
        return sorted(a for a, t in self.addresses.items() if now - t <= CONFLICT_WINDOW_S)

    def enu(self, origin: GeodeticOrigin | None) -> tuple[float, float, float] | None:
        if origin is None or self.lat_deg is None or self.lon_deg is None or self.alt_amsl_m is None:
            return None
        e = origin.enu_from_geodetic(self.lat_deg, self.lon_deg, self.alt_amsl_m)
        return float(e[0]), float(e[1]), float(e[2])

    def gap_m(self, origin: GeodeticOrigin | None, point: tuple[float, ...], t_from: float, t_to: float) -> float | None:
        """Least horizontal-and-vertical distance (m) from `point` (mission ENU) to where the vehicle said it was
        between console times `t_from` and `t_to`; None without positions in that window."""
        if origin is None:
            return None
        best = None
        for t, lat, lon, alt in self.track:
            if t_from <= t <= t_to:
                e = origin.enu_from_geodetic(lat, lon, alt)
                d = math.dist((float(e[0]), float(e[1]), float(e[2])), tuple(point)[0:3])
                best = d if best is None or d < best else best
        return best

    def home_enu(self, origin: GeodeticOrigin | None) -> tuple[float, float, float] | None:
        if origin is None or self.home is None:
            return None
        e = origin.enu_from_geodetic(*self.home)
        return float(e[0]), float(e[1]), float(e[2])

    def to_json(self, now: float, origin: GeodeticOrigin | None, stale_s: float, lost_s: float) -> dict[str, Any]:
        age = None if self.heartbeat_at is None else now - self.heartbeat_at
        state = "unknown" if age is None else ("lost" if age > lost_s else "stale" if age > stale_s else "ok")
        q = self.link_quality()
        v = self.velocity_ned_m_s
        return {"sysid": self.sysid, "state": state, "heartbeat_age_s": age, "flavour": self.flavour,
                "mode": self.mode, "armed": self.armed, "landed_state": self.landed_state,
                "position": None if (p := self.enu(origin)) is None else list(p),
                "velocity": None if v is None else [v[1], v[0], -v[2]],
                "relative_alt_m": self.relative_alt_m, "battery_fraction": self.battery_fraction,
                "battery_voltage_v": self.battery_voltage_v, "gps_fix": self.gps_fix,
                "gps_satellites": self.gps_satellites, "signed": self.signed,
                "link_quality": q, "rate_hz": self.rate_hz(now), "sources": [f"{h}:{p}" for h, p in self.sources(now)]}


@dataclass(frozen=True)
class Verdict:
    ok: bool
    reason: str


def verify(v: VehicleSeen | None, agent_id: int, now: float, *, signing: bool, origin: GeodeticOrigin | None,
           area_min: tuple[float, ...] | None, area_max: tuple[float, ...] | None,
           companion_gap_m: float | None = None, margin_m: float = 50.0,
           tolerance_m: float = 30.0, lost_s: float = 5.0) -> Verdict:
    """Is the vehicle heard under agent `agent_id`'s system id this mission's vehicle? Refuse when in doubt.

    With a signing key, only frames signed with the team's key are read at all, so
    a heartbeat is proof enough. Unsigned, the vehicle must be the only source of its
    system id, lie (and have its home) inside the mission's area widened by
    `margin_m`, and have been within `tolerance_m` of where its companion last said it is
    (`companion_gap_m`, see :meth:`VehicleSeen.gap_m`; None when the companion is not heard).
    """
    if v is None or v.heartbeat_at is None:
        return Verdict(False, f"agent {agent_id}: no heartbeat from its vehicle")
    if now - v.heartbeat_at > lost_s:
        return Verdict(False, f"agent {agent_id}: vehicle link lost ({now - v.heartbeat_at:.0f} s without heartbeat)")
    src = v.sources(now)
    if len(src) > 1:
        return Verdict(False, f"agent {agent_id}: {len(src)} vehicles claim system id {v.sysid} "
                              f"({', '.join(f'{h}:{p}' for h, p in src)}): refused")
    if signing:
        return Verdict(True, f"system {v.sysid} signed with the team key")
    if origin is None or area_min is None or area_max is None:
        return Verdict(False, f"agent {agent_id}: cannot tell system {v.sysid} is this mission's vehicle "
                              "(no signing key and no mission_file): refused")
    pos = v.enu(origin)
    if pos is None:
        return Verdict(False, f"agent {agent_id}: no position from system {v.sysid} yet: refused")

    def outside(p: tuple[float, ...]) -> bool:
        return any(p[i] < area_min[i] - margin_m or p[i] > area_max[i] + margin_m for i in range(2))

    where = f"({pos[0]:.0f}, {pos[1]:.0f}, {pos[2]:.0f}) m"
    if outside(pos):
        return Verdict(False, f"agent {agent_id}: system {v.sysid} is at {where}, outside this mission's area: "
                              "foreign vehicle refused")
    home = v.home_enu(origin)
    if home is not None and outside(home):
        return Verdict(False, f"agent {agent_id}: system {v.sysid} has its home outside this mission's area: "
                              "foreign vehicle refused")
    if companion_gap_m is not None and companion_gap_m > tolerance_m:
        return Verdict(False, f"agent {agent_id}: system {v.sysid} is {companion_gap_m:.0f} m from where companion "
                              f"{agent_id} says its vehicle is: refused")
    return Verdict(True, f"system {v.sysid} at {where}, inside the mission area")


class _Sink:
    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, buf: bytes) -> None:
        self.frames.append(bytes(buf))


LANDED = {M.MAV_LANDED_STATE_ON_GROUND: "on ground", M.MAV_LANDED_STATE_IN_AIR: "in air",
          M.MAV_LANDED_STATE_TAKEOFF: "taking off", M.MAV_LANDED_STATE_LANDING: "landing"}


class MavlinkCore:
    """MAVLink of one socket, sans-I/O: :meth:`on_datagram` in, :meth:`frame` out; acks kept per (sysid, command)."""

    def __init__(self, signing_key: bytes | None, unix_time: Callable[[], float] = time.time) -> None:
        self.key = signing_key
        self.vehicles: dict[int, VehicleSeen] = {}
        self.acks: dict[tuple[int, int], tuple[int, float]] = {}
        self.ack_count = 0
        self.heartbeat_count = 0
        self.rejected = 0
        self._sink = _Sink()
        self._enc = M.MAVLink(self._sink, srcSystem=GCS_SYSID, srcComponent=GCS_COMPID)
        self._dec = M.MAVLink(None)
        self._dec.robust_parsing = True
        if signing_key is not None:
            for m in (self._enc, self._dec):
                m.signing.secret_key = signing_key
                m.signing.link_id = 0
            self._enc.signing.sign_outgoing = True
            self._enc.signing.timestamp = int((unix_time() - SIGNING_EPOCH_S) * 100_000)
            self._dec.signing.allow_unsigned_callback = lambda *_: False

    def on_datagram(self, data: bytes, addr: tuple[str, int], now: float) -> None:
        try:
            msgs = self._dec.parse_buffer(data) or []
        except M.MAVError as exc:
            self.rejected += 1
            log.debug("bad MAVLink datagram from %s: %s", addr, exc)
            return
        for msg in msgs:
            self._take(msg, addr, now)

    def _take(self, msg: Any, addr: tuple[str, int], now: float) -> None:
        name = msg.get_type()
        if name == "BAD_DATA":
            self.rejected += 1
            return
        sysid = msg.get_srcSystem()
        if sysid == GCS_SYSID:
            return
        v = self.vehicles.setdefault(sysid, VehicleSeen(sysid))
        v.address = addr
        v.addresses[addr] = now
        v.signed = bool(getattr(msg, "_signed", False))
        v.count(msg.get_srcComponent(), msg.get_seq(), now)
        if name == "HEARTBEAT" and msg.get_srcComponent() == 1:
            if msg.type in (M.MAV_TYPE_GCS, M.MAV_TYPE_ONBOARD_CONTROLLER):
                return
            self.heartbeat_count += 1
            v.heartbeat_at = now
            v.first_heartbeat_at = v.first_heartbeat_at or now
            v.flavour = "px4" if msg.autopilot == M.MAV_AUTOPILOT_PX4 else "ardupilot"
            v.mode = decode_mode(v.flavour, msg.custom_mode)
            v.armed = bool(msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
        elif name == "GLOBAL_POSITION_INT":
            v.lat_deg, v.lon_deg, v.alt_amsl_m = msg.lat * 1e-7, msg.lon * 1e-7, msg.alt / 1000.0
            v.relative_alt_m = msg.relative_alt / 1000.0
            v.velocity_ned_m_s = (msg.vx / 100.0, msg.vy / 100.0, msg.vz / 100.0)
            v.position_at = now
            v.track.append((now, v.lat_deg, v.lon_deg, v.alt_amsl_m))
        elif name == "HOME_POSITION":
            v.home = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude / 1000.0)
        elif name == "SYS_STATUS":
            v.battery_fraction = None if msg.battery_remaining < 0 else msg.battery_remaining / 100.0
            v.battery_voltage_v = None if msg.voltage_battery == 65535 else msg.voltage_battery / 1000.0
        elif name == "GPS_RAW_INT":
            v.gps_fix, v.gps_satellites = int(msg.fix_type), int(msg.satellites_visible)
        elif name == "EXTENDED_SYS_STATE":
            v.landed_state = LANDED.get(msg.landed_state)
        elif name == "COMMAND_ACK":
            self.acks[(sysid, msg.command)] = (msg.result, now)
            self.ack_count += 1

    def frame(self, msg: Any) -> bytes:
        self._enc.send(msg)
        out = b"".join(self._sink.frames)
        self._sink.frames.clear()
        return out

    def command_long(self, sysid: int, compid: int, command: int, confirmation: int = 0) -> bytes:
        return self.frame(M.MAVLink_command_long_message(sysid, compid, command, confirmation, 0, 0, 0, 0, 0, 0, 0))

    def heartbeat(self) -> bytes:
        return self.frame(M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0))


def result_name(result: int) -> str:
    e = M.enums["MAV_RESULT"].get(result)
    return e.name.removeprefix("MAV_RESULT_") if e is not None else str(result)
