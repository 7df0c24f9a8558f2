"""MAVLink 2 face of one emulated vehicle: bytes in, bytes out, sans-I/O.

:class:`MavlinkEndpoint` owns one :class:`~sim_bridge.vehicle.Vehicle`. It frames each datagram itself
(stateless per datagram, so garbage cannot poison the next one), checks MAVLink 2
signatures when a key is configured (signature before timestamp, so a forged frame
cannot advance a stream's replay window), decodes with pymavlink, and turns messages
into vehicle calls. :meth:`MavlinkEndpoint.tick` emits telemetry on the simulation
clock. Every rejected input is counted in :attr:`MavlinkEndpoint.rejected` and never
reaches the vehicle. The sockets are in :mod:`sim_bridge.udp`.
"""
from __future__ import annotations

import hashlib
import logging
import math
import struct
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from companion.frames import GeodeticOrigin
from sim_bridge.fault_injection import NO_FAULTS, VehicleFaults
from sim_bridge.params import ParamTable
from sim_bridge.vehicle import FORCE_MAGIC, Flavour, Mode, Result, Vehicle

log = logging.getLogger(__name__)

M = mavlink
SIGNED = M.MAVLINK_IFLAG_SIGNED
_SENSORS = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL | M.MAV_SYS_STATUS_SENSOR_3D_MAG
            | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_AHRS
            | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
            | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | M.MAV_SYS_STATUS_SENSOR_BATTERY)
_VEL_BITS = M.POSITION_TARGET_TYPEMASK_VX_IGNORE | M.POSITION_TARGET_TYPEMASK_VY_IGNORE | M.POSITION_TARGET_TYPEMASK_VZ_IGNORE
_POS_BITS = M.POSITION_TARGET_TYPEMASK_X_IGNORE | M.POSITION_TARGET_TYPEMASK_Y_IGNORE | M.POSITION_TARGET_TYPEMASK_Z_IGNORE
_ACC_BITS = (M.POSITION_TARGET_TYPEMASK_AX_IGNORE | M.POSITION_TARGET_TYPEMASK_AY_IGNORE
             | M.POSITION_TARGET_TYPEMASK_AZ_IGNORE)
MAX_SETPOINT_SPEED_M_S = 100.0
MAX_SETPOINT_DISTANCE_M = 1.0e5
MAX_SETPOINT_ACCEL_M_S2 = 100.0
#: Telemetry periods (s of simulation time); SET_MESSAGE_INTERVAL may change them.
DEFAULT_PERIODS: dict[int, float] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0, M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.1, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0.1,
    M.MAVLINK_MSG_ID_ATTITUDE: 0.1, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    M.MAVLINK_MSG_ID_HOME_POSITION: 5.0, M.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0, M.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
}
#: 10 µs ticks from the UNIX epoch to 2015-01-01, the MAVLink signing epoch.
SIGNING_EPOCH_S = 1420070400


@dataclass(frozen=True)
class Signing:
    """MAVLink 2 signing: a 32-byte key; when set, unsigned input is refused."""

    key: bytes = field(repr=False)  # never in a log line
    link_id: int = 0

    def __post_init__(self) -> None:
        if len(self.key) != 32:
            raise ValueError(f"signing key must be 32 bytes, got {len(self.key)}")


def signing_timestamp(unix_time_s: float) -> int:
    return max(0, int((unix_time_s - SIGNING_EPOCH_S) * 100_000))


class _Sink:
    """File-like object that pymavlink's encoder writes one packed frame into."""

    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, buf: bytes) -> None:
        self.frames.append(bytes(buf))


def split_frames(data: bytes) -> tuple[list[bytes], int]:
    """MAVLink v1/v2 frames of one datagram, and the number of bytes skipped as garbage/truncated."""
    frames: list[bytes] = []
    i, n, skipped = 0, len(data), 0
    while i < n:
        b = data[i]
        if b == 0xFD and i + 3 <= n:
            total = 12 + data[i + 1] + (13 if data[i + 2] & SIGNED else 0)
        elif b == 0xFE and i + 2 <= n:
            total = 8 + data[i + 1]
        else:
            i += 1
            skipped += 1
            continue
        if i + total > n:
            skipped += n - i
            break
        frames.append(data[i:i + total])
        i += total
    return frames, skipped


class MavlinkEndpoint:
    """MAVLink protocol of one vehicle. Outgoing frames are collected per link in :attr:`outbox`."""

    def __init__(self, vehicle: Vehicle, sysid: int, origin: GeodeticOrigin, home_enu: np.ndarray,
                 links: tuple[str, ...] = ("api", "gcs"), compid: int = 1, signing: Signing | None = None,
                 signing_time_s: float = SIGNING_EPOCH_S, boot_time_s: float = 0.0) -> None:
        if not 1 <= sysid <= 255:
            raise ValueError(f"sysid must be in 1..255, got {sysid}")
        self.vehicle = vehicle
        self.sysid, self.compid = sysid, compid
        self.origin = origin
        self.home_enu = np.asarray(home_enu, dtype=float)
        self.home_lat, self.home_lon, self.home_alt = origin.geodetic_from_enu(self.home_enu)
        self.signing = signing
        self.boot_time_s = boot_time_s
        self.rejected: Counter[str] = Counter()
        self.setpoints_seen = 0
        self.received: Counter[str] = Counter()
        self.faults: VehicleFaults = NO_FAULTS  # set by the bridge from sim/fault/<id> (fault injection)
        self.denied_by_fault = 0
        self.outbox: list[tuple[str, bytes]] = []
        self.params = ParamTable(vehicle.config.flavour, sysid)
        self.params.apply_to(vehicle)
        self._periods = dict(DEFAULT_PERIODS)
        self._next_due: dict[int, float] = {}
        self._decoder = M.MAVLink(None)
        self._decoder.robust_parsing = True
        self._encoders: dict[str, tuple[Any, _Sink]] = {}
        self._stream_ts: dict[tuple[int, int, int], int] = {}
        self._sign_ts = signing_timestamp(signing_time_s)
        for link in links:
            sink = _Sink()
            enc = M.MAVLink(sink, srcSystem=sysid, srcComponent=compid)
            if signing is not None:
                enc.signing.secret_key = signing.key
                enc.signing.link_id = signing.link_id
                enc.signing.sign_outgoing = True
                enc.signing.timestamp = self._sign_ts
            self._encoders[link] = (enc, sink)
        self._link_names = tuple(links)
        self._broadcast = self._encoders[links[0]]

    # ------------------------------------------------------------------ output
    def _send(self, msg: Any, link: str | None = None) -> None:
        """Encode once, then queue the frame on `link` or on every link (one sequence for all links)."""
        enc, sink = self._encoders[link] if link is not None else self._broadcast
        if self.signing is not None:
            enc.signing.timestamp = max(enc.signing.timestamp, self._sign_ts)
        enc.send(msg)
        self._sign_ts = max(self._sign_ts, enc.signing.timestamp)
        names = (link,) if link is not None else self._link_names
        for frame in sink.frames:
            for name in names:
                self.outbox.append((name, frame))
        sink.frames.clear()

    def drain(self) -> list[tuple[str, bytes]]:
        out, self.outbox = self.outbox, []
        return out

    def _boot_ms(self, now: float) -> int:
        return int(max(0.0, now - self.boot_time_s) * 1000) & 0xFFFFFFFF

    def statustext(self, severity: int, text: str) -> None:
        self._send(M.MAVLink_statustext_message(severity, text.encode()[:50]))

    # ------------------------------------------------------------------ input
    def on_datagram(self, link: str, data: bytes, now: float) -> None:
        """Handle one datagram from `link` at sim time `now`. Never raises on bad input."""
        frames, skipped = split_frames(data)
        if skipped:
            self.rejected["garbage_bytes"] += skipped
        for frame in frames:
            try:
                self._on_frame(link, frame, now)
            except (M.MAVError, struct.error, ValueError, TypeError, IndexError, OverflowError) as exc:
                self.rejected["bad_frame"] += 1
                log.debug("sys %d: dropped frame: %s", self.sysid, exc)

    def _on_frame(self, link: str, frame: bytes, now: float) -> None:
        if self.signing is not None and not self._signature_ok(frame):
            return
        msg = self._decoder.decode(bytearray(frame))
        name = msg.get_type()
        if name == "BAD_DATA" or name.startswith("UNKNOWN"):
            self.rejected["unknown_message" if name.startswith("UNKNOWN") else "bad_frame"] += 1
            return
        self.received[name] += 1
        handler = _HANDLERS.get(name)
        if handler is None:
            self.rejected["ignored_" + name.lower()] += 1
            return
        handler(self, link, msg, now)

    def _signature_ok(self, frame: bytes) -> bool:
        if frame[0] != 0xFD or not frame[2] & SIGNED:
            self.rejected["unsigned"] += 1
            return False
        key = self.signing.key if self.signing is not None else b""
        digest = hashlib.sha256(key + frame[:-6]).digest()[:6]
        if digest != frame[-6:]:
            self.rejected["bad_signature"] += 1
            return False
        link_id = frame[-13]
        ts = int.from_bytes(frame[-12:-6], "little")
        stream = (link_id, frame[5], frame[6])
        last = self._stream_ts.get(stream)
        if (last is not None and ts <= last) or (last is None and ts + 6_000_000 < self._sign_ts):
            self.rejected["replay"] += 1
            return False
        self._stream_ts[stream] = ts
        self._sign_ts = max(self._sign_ts, ts)
        return True

    def _for_me(self, target_system: int, target_component: int) -> bool:
        if target_system not in (0, self.sysid) or target_component not in (0, self.compid):
            self.rejected["wrong_target"] += 1
            return False
        return True

    # ------------------------------------------------------------------ handlers
    def _heartbeat(self, link: str, msg: Any, now: float) -> None:
        if msg.get_srcSystem() != self.sysid:
            self.vehicle.client_heartbeat(now)

    def _command(self, link: str, msg: Any, now: float) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            return
        params = [msg.param1, msg.param2, msg.param3, msg.param4]
        if msg.get_type() == "COMMAND_INT":
            params += [msg.x, msg.y, msg.z]  # x, y are degE7 integers; only z is used here
        else:
            params += [msg.param5, msg.param6, msg.param7]
        if self.faults.deny_commands:
            self.denied_by_fault += 1
            result = M.MAV_RESULT_DENIED
        else:
            result = self._run_command(msg.command, params, now, link)
        ack = M.MAVLink_command_ack_message(msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        self._send(ack, link)

    def _run_command(self, cmd: int, p: list[float], now: float, link: str) -> int:
        v = self.vehicle
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            force = abs(p[1] - FORCE_MAGIC) < 0.5
            return self._result(v.arm(now, force) if p[0] >= 0.5 else v.disarm(now, force))
        if cmd == M.MAV_CMD_NAV_TAKEOFF:
            alt = p[6]
            rel = None
            if math.isfinite(alt):
                rel = alt - self.home_alt if v.config.flavour is Flavour.PX4 else alt
            if v.config.flavour is Flavour.PX4 and rel is None:
                rel = self.params.get_float("MIS_TAKEOFF_ALT")
            return self._result(v.takeoff(now, rel))
        if cmd == M.MAV_CMD_NAV_LAND:
            return self._result(v.land(now))
        if cmd == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return self._result(v.return_to_launch(now))
        if cmd == M.MAV_CMD_NAV_LOITER_UNLIM:
            return self._result(v.set_mode(now, Mode.HOLD))
        if cmd == M.MAV_CMD_DO_SET_MODE:
            if not math.isfinite(p[1]) or not int(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return self._deny("Mode change denied: custom mode flag not set")
            if v.config.flavour is Flavour.PX4:
                custom = (int(p[1]) << 16) | ((int(p[2]) if math.isfinite(p[2]) else 0) << 24)
            else:
                custom = int(p[1])
            return self._set_custom_mode(custom, now)
        if cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval_us = int(p[0]), p[1]
            if msg_id not in DEFAULT_PERIODS:
                return M.MAV_RESULT_DENIED if msg_id in _REQUESTABLE else M.MAV_RESULT_UNSUPPORTED
            if interval_us == 0:
                self._periods[msg_id] = DEFAULT_PERIODS[msg_id]
            elif interval_us < 0:
                self._periods[msg_id] = math.inf
            else:
                self._periods[msg_id] = max(0.01, interval_us / 1e6)
            return M.MAV_RESULT_ACCEPTED
        if cmd == M.MAV_CMD_REQUEST_MESSAGE:
            return self._request_message(int(p[0]) if math.isfinite(p[0]) else -1, now, link)
        if cmd == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return self._request_message(M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, now, link)
        if cmd == M.MAV_CMD_GET_HOME_POSITION:
            return self._request_message(M.MAVLINK_MSG_ID_HOME_POSITION, now, link)
        self.rejected["unsupported_command"] += 1
        return M.MAV_RESULT_UNSUPPORTED

    def _result(self, r: Result) -> int:
        self._flush_notices()
        return M.MAV_RESULT_ACCEPTED if r.accepted else M.MAV_RESULT_DENIED

    def _deny(self, reason: str) -> int:
        self.statustext(M.MAV_SEVERITY_CRITICAL, reason)
        return M.MAV_RESULT_DENIED

    def _set_custom_mode(self, custom: int, now: float) -> int:
        mode = self.vehicle.mode_from_custom(custom)
        if mode is None:
            return self._deny(f"Mode change denied: unknown mode 0x{custom:08x}")
        return self._result(self.vehicle.set_mode(now, mode))

    def _set_mode_msg(self, link: str, msg: Any, now: float) -> None:
        if not self._for_me(msg.target_system, 0):
            return
        if not msg.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self.rejected["bad_set_mode"] += 1
            return
        result = self._set_custom_mode(msg.custom_mode, now)
        # ArduPilot answers SET_MODE with a COMMAND_ACK for command 11; clients (MAVProxy) accept it.
        self._send(M.MAVLink_command_ack_message(M.MAVLINK_MSG_ID_SET_MODE, result, 0, 0, msg.get_srcSystem(),
                                                 msg.get_srcComponent()), link)

    def _setpoint(self, link: str, msg: Any, now: float) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            return
        self.setpoints_seen += 1  # accepted or not: a lock-step bridge waits for what the companion says it sent
        if msg.coordinate_frame != M.MAV_FRAME_LOCAL_NED:
            self.rejected["bad_setpoint_frame"] += 1
            return
        mask = msg.type_mask
        use_vel = not mask & _VEL_BITS
        use_pos = not mask & _POS_BITS
        use_acc = not mask & _ACC_BITS
        partial = any(mask & bits and mask & bits != bits for bits in (_VEL_BITS, _POS_BITS, _ACC_BITS))
        # neither PX4 nor ArduCopter takes a force setpoint (FORCE_SET with acceleration used)
        force = use_acc and mask & M.POSITION_TARGET_TYPEMASK_FORCE_SET
        if partial or force or not (use_vel or use_pos or use_acc):
            self.rejected["bad_setpoint_mask"] += 1
            return
        vel = np.array([msg.vx, msg.vy, msg.vz]) if use_vel else None
        pos = np.array([msg.x, msg.y, msg.z]) if use_pos else None
        acc = np.array([msg.afx, msg.afy, msg.afz]) if use_acc else None
        if (vel is not None and not (np.all(np.isfinite(vel)) and np.linalg.norm(vel) <= MAX_SETPOINT_SPEED_M_S)) or \
                (pos is not None and not (np.all(np.isfinite(pos)) and np.linalg.norm(pos) <= MAX_SETPOINT_DISTANCE_M)) or \
                (acc is not None and not (np.all(np.isfinite(acc)) and np.linalg.norm(acc) <= MAX_SETPOINT_ACCEL_M_S2)):
            self.rejected["bad_setpoint_value"] += 1
            return
        if not self.vehicle.setpoint(now, vel, pos, acc).accepted:
            self.rejected["setpoint_refused"] += 1

    def _param_request_list(self, link: str, msg: Any, now: float) -> None:
        if self._for_me(msg.target_system, msg.target_component):
            for i in range(len(self.params)):
                self._send(self.params.value_message(i), link)

    def _param_request_read(self, link: str, msg: Any, now: float) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            return
        index = self.params.index_of(msg.param_id) if msg.param_index < 0 else msg.param_index
        if index is None or not 0 <= index < len(self.params):
            self.rejected["unknown_param"] += 1
            return
        self._send(self.params.value_message(index), link)

    def _param_set(self, link: str, msg: Any, now: float) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            return
        index = self.params.set_from_wire(msg.param_id, msg.param_value, msg.param_type)
        if index is None:
            self.rejected["bad_param_set"] += 1
            return
        self.params.apply_to(self.vehicle)
        self._send(self.params.value_message(index))

    def _mission_request_list(self, link: str, msg: Any, now: float) -> None:
        if self._for_me(msg.target_system, msg.target_component):
            self._send(M.MAVLink_mission_count_message(msg.get_srcSystem(), msg.get_srcComponent(), 0,
                                                       msg.mission_type), link)

    def _mission_refuse(self, link: str, msg: Any, now: float) -> None:
        if self._for_me(msg.target_system, msg.target_component):
            result = M.MAV_MISSION_ACCEPTED if msg.get_type() == "MISSION_CLEAR_ALL" else M.MAV_MISSION_UNSUPPORTED
            self._send(M.MAVLink_mission_ack_message(msg.get_srcSystem(), msg.get_srcComponent(), result,
                                                     msg.mission_type), link)

    def _ignore(self, link: str, msg: Any, now: float) -> None:
        """Messages a client may send that need no answer (REQUEST_DATA_STREAM, SYSTEM_TIME, ...)."""

    # ------------------------------------------------------------------ telemetry
    def _request_message(self, msg_id: int, now: float, link: str) -> int:
        build = _REQUESTABLE.get(msg_id)
        if build is None:
            return M.MAV_RESULT_UNSUPPORTED
        self._send(build(self, now), link)
        return M.MAV_RESULT_ACCEPTED

    def _flush_notices(self) -> None:
        for notice in self.vehicle.drain_notices():
            self.statustext(int(notice.severity), notice.text)

    def tick(self, now: float) -> None:
        """Emit every telemetry message whose period has elapsed at sim time `now`, and pending STATUSTEXTs."""
        self._flush_notices()
        for msg_id, period in self._periods.items():
            due = self._next_due.get(msg_id, now)
            if now + 1e-9 >= due and math.isfinite(period):
                if not (msg_id == M.MAVLINK_MSG_ID_HEARTBEAT and not self.faults.heartbeat):
                    self._send(_REQUESTABLE[msg_id](self, now))
                self._next_due[msg_id] = max(due + period, now + period * 0.5)

    def heartbeat(self, now: float) -> Any:
        v = self.vehicle
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED | M.MAV_MODE_FLAG_GUIDED_ENABLED
        if v.armed:
            base |= M.MAV_MODE_FLAG_SAFETY_ARMED
        autopilot = M.MAV_AUTOPILOT_PX4 if v.config.flavour is Flavour.PX4 else M.MAV_AUTOPILOT_ARDUPILOTMEGA
        state = M.MAV_STATE_ACTIVE if v.armed else M.MAV_STATE_STANDBY
        return M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, autopilot, base, v.custom_mode(), state, 3)

    def sys_status(self, now: float) -> Any:
        v = self.vehicle
        fence = v.config.geofence
        present = _SENSORS | M.MAV_SYS_STATUS_PREARM_CHECK | M.MAV_SYS_STATUS_GEOFENCE
        enabled = present if fence is not None else present & ~M.MAV_SYS_STATUS_GEOFENCE
        health = _SENSORS | (M.MAV_SYS_STATUS_PREARM_CHECK if v.ready_to_arm(now) is None else 0)
        if fence is None or fence.inside(v.position_ned):
            health |= M.MAV_SYS_STATUS_GEOFENCE
        return M.MAVLink_sys_status_message(present, enabled, health, 200, self._voltage_mv(), 1000 if v.armed else 50,
                                            int(round(v.battery_fraction * 100)), 0, 0, 0, 0, 0, 0)

    def _voltage_mv(self) -> int:
        return int(4 * (3.5 + 0.7 * self.vehicle.battery_fraction) * 1000)

    def global_position(self, now: float) -> Any:
        v = self.vehicle
        enu = self.mission_enu()
        lat, lon, alt = self.origin.geodetic_from_enu(enu)
        vel = v.velocity_ned
        hdg = int(round(math.degrees(v.yaw_rad) % 360 * 100)) % 36000
        return M.MAVLink_global_position_int_message(
            self._boot_ms(now), int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
            int(round(v.altitude_m * 1000)), *(_i16(c * 100) for c in vel), hdg)

    def mission_enu(self) -> np.ndarray:
        """The vehicle's position in the mission ENU frame (local NED offset from its home)."""
        p = self.vehicle.position_ned
        return self.home_enu + np.array([p[1], p[0], -p[2]])

    def system_time(self, now: float) -> Any:
        """SYSTEM_TIME: boot time against the "UNIX" time, which in SITL is the simulation's mission clock, so a
        client can put ATTITUDE/LOCAL_POSITION_NED (stamped in boot time) on the mission clock."""
        return M.MAVLink_system_time_message(int(round(now * 1e6)), self._boot_ms(now))

    def local_position(self, now: float) -> Any:
        p, vel = self.vehicle.position_ned, self.vehicle.velocity_ned
        return M.MAVLink_local_position_ned_message(self._boot_ms(now), *map(float, p), *map(float, vel))

    def attitude(self, now: float) -> Any:
        v = self.vehicle
        return M.MAVLink_attitude_message(self._boot_ms(now), v.roll_rad, v.pitch_rad, _wrap(v.yaw_rad), 0.0, 0.0, 0.0)

    def extended_sys_state(self, now: float) -> Any:
        return M.MAVLink_extended_sys_state_message(M.MAV_VTOL_STATE_UNDEFINED, int(self.vehicle.landed))

    def home_position(self, now: float) -> Any:
        return M.MAVLink_home_position_message(int(round(self.home_lat * 1e7)), int(round(self.home_lon * 1e7)),
                                               int(round(self.home_alt * 1000)), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0],
                                               0.0, 0.0, 0.0, int(now * 1e6))

    def gps_raw(self, now: float) -> Any:
        lat, lon, alt = self.origin.geodetic_from_enu(self.mission_enu())
        speed = float(np.hypot(*self.vehicle.velocity_ned[:2]))
        return M.MAVLink_gps_raw_int_message(int(now * 1e6), M.GPS_FIX_TYPE_3D_FIX, int(round(lat * 1e7)),
                                             int(round(lon * 1e7)), int(round(alt * 1000)), 80, 120,
                                             int(speed * 100), 65535, 12)

    def battery_status(self, now: float) -> Any:
        v = self.vehicle
        volts = [self._voltage_mv()] + [65535] * 9
        return M.MAVLink_battery_status_message(0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO, 2500, volts,
                                                1000 if v.armed else 50, -1, -1, int(round(v.battery_fraction * 100)))

    def autopilot_version(self, now: float) -> Any:
        px4 = self.vehicle.config.flavour is Flavour.PX4
        caps = (M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | (M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE if px4 else M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST))
        version = (1 << 24) | (14 << 16) | 255 if px4 else (4 << 24) | (5 << 16) | 255
        return M.MAVLink_autopilot_version_message(caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0,
                                                   self.sysid)


def _i16(x: float) -> int:
    return int(max(-32767, min(32767, round(x))))


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


_REQUESTABLE: dict[int, Callable[[MavlinkEndpoint, float], Any]] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: MavlinkEndpoint.heartbeat,
    M.MAVLINK_MSG_ID_SYS_STATUS: MavlinkEndpoint.sys_status,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: MavlinkEndpoint.global_position,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: MavlinkEndpoint.local_position,
    M.MAVLINK_MSG_ID_ATTITUDE: MavlinkEndpoint.attitude,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: MavlinkEndpoint.extended_sys_state,
    M.MAVLINK_MSG_ID_HOME_POSITION: MavlinkEndpoint.home_position,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: MavlinkEndpoint.gps_raw,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: MavlinkEndpoint.battery_status,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: MavlinkEndpoint.system_time,
    M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: MavlinkEndpoint.autopilot_version,
}
_HANDLERS: dict[str, Callable[[MavlinkEndpoint, str, Any, float], None]] = {
    "HEARTBEAT": MavlinkEndpoint._heartbeat,
    "COMMAND_LONG": MavlinkEndpoint._command,
    "COMMAND_INT": MavlinkEndpoint._command,
    "SET_MODE": MavlinkEndpoint._set_mode_msg,
    "SET_POSITION_TARGET_LOCAL_NED": MavlinkEndpoint._setpoint,
    "PARAM_REQUEST_LIST": MavlinkEndpoint._param_request_list,
    "PARAM_REQUEST_READ": MavlinkEndpoint._param_request_read,
    "PARAM_SET": MavlinkEndpoint._param_set,
    "MISSION_REQUEST_LIST": MavlinkEndpoint._mission_request_list,
    "MISSION_COUNT": MavlinkEndpoint._mission_refuse,
    "MISSION_CLEAR_ALL": MavlinkEndpoint._mission_refuse,
    "REQUEST_DATA_STREAM": MavlinkEndpoint._ignore,
    "SYSTEM_TIME": MavlinkEndpoint._ignore,
    "TIMESYNC": MavlinkEndpoint._ignore,
    "COMMAND_ACK": MavlinkEndpoint._ignore,
}
