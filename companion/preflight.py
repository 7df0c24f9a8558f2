"""`trackjam companion --config FILE --check`: is this drone ready to fly its mission? One PASS/FAIL line per check.

Run on the companion computer before the service starts (it binds the same MAVLink
port and Zenoh endpoints, so not while the service runs). After the config has loaded
(a bad config is a usage error naming its key), it opens the configured links once
and listens for up to `wait_s`:

- autopilot: a HEARTBEAT from the autopilot's system id on the configured link; its
  flavour (and a mismatch with the configured one), mode, armed state and signing
  state (with a key configured, pymavlink drops frames not signed with it, so a
  heartbeat seen is a verified one);
- zenoh: the session opens on the configured endpoints and as many peers as there
  are connect endpoints (at least one) are connected; unreachable TCP endpoints are named;
- radar: the configured radar source delivers: ``sim``: readings on ``sim/radar/<id>``; a field radar
  (``zenoh``: scans on ``agent/<id>/radar_scan``; ``sapient``: a SAPIENT node connecting to
  ``radar.listen``): scans arrive, their measurement times are within ``radar.max_age_s`` of this
  computer's clock (the scan time is on the mission clock, UNIX time in the field), and the mounting
  the transform will use is shown;
- clock: the step schedule assumes synchronised clocks (slot deadlines are wall-clock
  times in the field). Every trackjam session stamps its samples with its hybrid logical
  clock (`companion.zenoh_io`); the offset of a peer is estimated from (sample timestamp −
  local receive time) = offset − one-way delay, taking the sample with the least delay (the
  largest value, NTP's minimum-delay filter); what remains is that sample's delay. Pass when
  every peer is within `max_clock_offset_s` (default 50 ms, a tenth of the default
  per-solve budget). Zenoh's HLC rejects timestamps more than 500 ms ahead, so keep
  the clocks disciplined by chrony/NTP or GPS; this check verifies the result;
- disk: the log directory exists (or can be made), is writable, and has `min_free_mb` free;
- keys: configured key files are readable and only by their owner (mode 0400/0600).
The process exit code is 0 only when every line passes.
"""
from __future__ import annotations

import asyncio
import os
import shutil
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from companion import schema
from companion.mission import AgentConfigIn, MissionIn


@dataclass(frozen=True)
class Check:
    name: str
    ok: bool
    detail: str

    def line(self) -> str:
        return f"{'PASS' if self.ok else 'FAIL'} {self.name:<9} {self.detail}"


@dataclass(frozen=True)
class PreflightSettings:
    wait_s: float = 5.0  # longest listen for heartbeat, peers, radar and timestamps
    max_clock_offset_s: float = 0.05
    min_free_mb: float = 200.0
    min_clock_samples: int = 5


@dataclass
class _Seen:
    radar: list[schema.SimRadar] = field(default_factory=list)
    radar_bad: int = 0
    scans: list[tuple[schema.RadarScan, float]] = field(default_factory=list)  # field radar: scan, its arrival
    offsets: dict[str, list[float]] = field(default_factory=dict)  # publisher zid -> timestamp − receive time

    def bad_radar(self) -> None:
        self.radar_bad += 1

    def offset(self, zid: str, value: float) -> None:
        self.offsets.setdefault(zid, []).append(value)


def check_keys(cfg: AgentConfigIn) -> Check:
    """Key files must be readable by the service user only (no group or other permission bits)."""
    if not cfg.signing_key_file:
        return Check("keys", True, "no key files configured (MAVLink signing off)")
    p = Path(cfg.signing_key_file)
    try:
        st = p.stat()
        with p.open("rb"):
            pass
    except OSError as exc:
        return Check("keys", False, f"signing_key_file {p}: {exc.strerror}")
    mode = st.st_mode & 0o777
    if mode & 0o077:
        return Check("keys", False, f"signing_key_file {p} has mode {mode:04o}: group/other may read it (chmod 0400)")
    return Check("keys", True, f"signing_key_file {p}: mode {mode:04o}, owner uid {st.st_uid}")


def check_disk(log_dir: str, min_free_mb: float) -> Check:
    p = Path(log_dir)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return Check("disk", False, f"cannot create log_dir {p}: {exc.strerror}")
    if not os.access(p, os.W_OK | os.X_OK):
        return Check("disk", False, f"log_dir {p} is not writable by uid {os.getuid()}")
    free_mb = shutil.disk_usage(p).free / 2**20
    ok = free_mb >= min_free_mb
    return Check("disk", ok, f"{free_mb:.0f} MB free for logs in {p} (need {min_free_mb:.0f} MB)")


def _autopilot_check(cfg: AgentConfigIn, link: Any, waited_s: float) -> Check:
    st = link.state
    url = cfg.autopilot_url
    sysid = cfg.system_id or cfg.agent_id
    if st.heartbeat_time is None:
        why = f"no HEARTBEAT from system {sysid} on {url} in {waited_s:.1f} s"
        if cfg.signing_key_file:
            why += " (signing key configured: frames not signed with it are dropped)"
        return Check("autopilot", False, why)
    signing = ("on: heartbeat signature verified with the configured key" if cfg.signing_key_file
               else "off (no signing_key_file)" + ("; the autopilot signs its frames" if st.signed else ""))
    detail = (f"HEARTBEAT from system {sysid} on {url}: {st.reported_flavour}, mode {st.mode}, "
              f"{'armed' if st.armed else 'disarmed'}; signing {signing}")
    if cfg.flavour != "auto" and st.reported_flavour != cfg.flavour:
        return Check("autopilot", False, f"{detail}; but the config says flavour = {cfg.flavour!r}")
    return Check("autopilot", True, detail)


def _tcp_unreachable(endpoints: list[str]) -> list[str]:
    """The plain `tcp/HOST:PORT` endpoints that refuse a TCP connection (others cannot be probed this way)."""
    bad = []
    for ep in endpoints:
        if not ep.startswith("tcp/"):
            continue
        host, _, port = ep[4:].rpartition(":")
        try:
            with socket.create_connection((host.strip("[]"), int(port.split("#")[0])), timeout=1.0):
                pass
        except (OSError, ValueError) as exc:
            bad.append(f"{ep} ({exc.strerror if isinstance(exc, OSError) and exc.strerror else exc})")
    return bad


def _zenoh_check(cfg: AgentConfigIn, peers: int) -> Check:
    want = max(1, len(cfg.zenoh.connect))
    if peers >= want:
        return Check("zenoh", True, f"{peers} peer(s) connected (connect {list(cfg.zenoh.connect) or 'none'}, "
                                    f"listen {list(cfg.zenoh.listen) or 'none'})")
    bad = _tcp_unreachable(list(cfg.zenoh.connect))
    return Check("zenoh", False, f"{peers} of {want} peer(s) connected" + (f"; unreachable: {', '.join(bad)}" if bad else ""))


def _field_radar_check(cfg: AgentConfigIn, mission: MissionIn, seen: _Seen, waited_s: float) -> Check:
    r = cfg.radar
    where = (f"SAPIENT node {r.node_id} at {r.listen}" if cfg.radar_source == "sapient"
             else schema.keys.radar_scan(mission.mission, cfg.agent_id))
    mount = f"mounting: lever arm {list(r.lever_arm_frd_m)} m, roll/pitch/yaw {list(r.mounting_rpy_rad)} rad"
    if not seen.scans:
        extra = f" ({seen.radar_bad} refused)" if seen.radar_bad else ""
        return Check("radar", False, f"no scans from {where} in {waited_s:.1f} s{extra}; {mount}")
    offsets = [scan.time_pertaining - arrived for scan, arrived in seen.scans]
    worst = max(offsets, key=abs)
    ok = abs(worst) <= r.max_age_s
    empty = sum(1 for s, _ in seen.scans if not s.detections)
    return Check("radar", ok, f"{len(seen.scans)} scan(s) ({empty} empty) from {where} in {waited_s:.1f} s; "
                              f"scan time − clock {1e3 * worst:+.0f} ms (bound ±{1e3 * r.max_age_s:.0f} ms); {mount}")


def _radar_check(cfg: AgentConfigIn, mission: MissionIn, seen: _Seen, waited_s: float) -> Check:
    if cfg.radar_source != "sim":
        return _field_radar_check(cfg, mission, seen, waited_s)
    key = schema.keys.sim_radar(mission.mission, cfg.agent_id)
    if not seen.radar:
        extra = f" ({seen.radar_bad} invalid)" if seen.radar_bad else ""
        return Check("radar", False, f"no readings on {key} in {waited_s:.1f} s{extra}")
    last = seen.radar[-1]
    return Check("radar", True, f"{len(seen.radar)} reading(s) on {key} in {waited_s:.1f} s "
                                f"(last: step {last.step}, {'detected' if last.detected else 'not detected'})")


def _clock_check(seen: _Seen, settings: PreflightSettings) -> Check:
    bound = settings.max_clock_offset_s
    # (timestamp − receive time) = offset − one-way delay, and the delay is never negative: the largest value
    # over the samples (the one that travelled fastest) is the tightest estimate of the offset (NTP's
    # minimum-delay filter); a median would add the typical delay of a loaded machine to the offset
    peers = {z: max(v) for z, v in seen.offsets.items() if len(v) >= settings.min_clock_samples}
    if not peers:
        return Check("clock", False, f"fewer than {settings.min_clock_samples} timestamped samples from any peer "
                                     f"(bound ±{1e3 * bound:.0f} ms)")
    worst_zid, worst = max(peers.items(), key=lambda kv: abs(kv[1]))
    text = ", ".join(f"{z[:8]} {1e3 * o:+.1f} ms" for z, o in sorted(peers.items()))
    ok = abs(worst) <= bound
    return Check("clock", ok, f"offset to {len(peers)} peer(s) {text}; bound ±{1e3 * bound:.0f} ms"
                              + ("" if ok else f": {worst_zid[:8]} is off by {1e3 * worst:+.1f} ms"))


async def run_checks(cfg: AgentConfigIn, mission: MissionIn, settings: PreflightSettings) -> list[Check]:
    """Open the configured links once, listen for up to `settings.wait_s`, return one Check per line."""
    import zenoh

    from companion.autopilot import AutopilotLink
    from companion.signing import load_signing_key
    from companion.zenoh_io import open_session

    loop = asyncio.get_running_loop()
    checks: dict[str, Check] = {"disk": check_disk(cfg.log_dir, settings.min_free_mb), "keys": check_keys(cfg)}
    seen = _Seen()
    link: Any = None
    session: Any = None
    handles: list[Any] = []
    radar_link: Any = None
    try:
        try:
            key = load_signing_key(cfg.signing_key_file) if cfg.signing_key_file else None
            link = AutopilotLink(cfg.autopilot_url, mission.geodetic_origin(), time.monotonic,
                                 system_id=cfg.system_id or cfg.agent_id, flavour=cfg.flavour, signing_key=key)
            link.start(loop)
        except (OSError, ValueError) as exc:
            checks["autopilot"] = Check("autopilot", False, f"cannot open {cfg.autopilot_url}: {exc}")
        try:
            session = open_session(cfg.zenoh.listen, cfg.zenoh.connect)
        except zenoh.ZError as exc:  # a bad endpoint, a listen port in use (the service running?)
            for name in ("zenoh", "radar", "clock"):
                checks[name] = Check(name, False, f"cannot open the Zenoh session: {exc}")
        if session is not None:
            own = str(session.zid())

            def on_radar(sample: Any) -> None:
                try:
                    msg = schema.decode_from(str(sample.key_expr), sample.payload.to_bytes(), schema.SimRadar)
                except schema.SchemaError:
                    loop.call_soon_threadsafe(seen.bad_radar)
                    return
                loop.call_soon_threadsafe(seen.radar.append, msg)

            def on_any(sample: Any) -> None:
                received = time.time()
                ts = sample.timestamp
                if ts is None:
                    return
                zid = str(ts.get_id())
                if zid != own:
                    loop.call_soon_threadsafe(seen.offset, zid, ts.get_time().timestamp() - received)

            def on_scan(sample: Any) -> None:
                arrived = time.time()
                try:
                    msg = schema.decode_from(str(sample.key_expr), sample.payload.to_bytes(), schema.RadarScan)
                except schema.SchemaError:
                    loop.call_soon_threadsafe(seen.bad_radar)
                    return
                loop.call_soon_threadsafe(seen.scans.append, (msg, arrived))

            if cfg.radar_source == "sim":
                handles.append(session.declare_subscriber(schema.keys.sim_radar(mission.mission, cfg.agent_id), on_radar))
            elif cfg.radar_source == "zenoh":
                handles.append(session.declare_subscriber(schema.keys.radar_scan(mission.mission, cfg.agent_id), on_scan))
            handles.append(session.declare_subscriber(f"trackjam/{mission.mission}/**", on_any))
        if cfg.radar_source == "sapient":
            from companion.sensing.sapient_server import SapientServer

            radar_link = SapientServer(cfg.radar.listen, cfg.radar.node_id, cfg.agent_id,
                                       lambda scan: seen.scans.append((scan, time.time())))
            try:
                await radar_link.start()
            except OSError as exc:
                checks["radar"] = Check("radar", False, f"cannot listen on {cfg.radar.listen}: {exc}")
                radar_link = None
        t0 = time.monotonic()
        next_beat = t0
        while True:
            waited = time.monotonic() - t0
            peers = 0 if session is None else len(list(session.info.peers_zid())) + len(list(session.info.routers_zid()))
            done = ((link is None or link.state.heartbeat_time is not None)
                    and (session is None or (peers >= max(1, len(cfg.zenoh.connect)) and (seen.radar or seen.scans)
                                             and any(len(v) >= settings.min_clock_samples for v in seen.offsets.values()))))
            if done or waited >= settings.wait_s:
                break
            if link is not None and time.monotonic() >= next_beat:
                link.heartbeat()  # some autopilots stream to a serial or udpout link only once they hear a peer
                next_beat += 1.0
            await asyncio.sleep(0.05)  # a bounded listen: poll what the reader threads have delivered
        waited = time.monotonic() - t0
        if link is not None:
            checks["autopilot"] = _autopilot_check(cfg, link, waited)
        if session is not None:
            checks["zenoh"] = _zenoh_check(cfg, peers)
            checks.setdefault("radar", _radar_check(cfg, mission, seen, waited))
            checks["clock"] = _clock_check(seen, settings)
    finally:
        if radar_link is not None:
            seen.radar_bad += sum(radar_link.refused.values())
            radar_link.close()
        for h in handles:
            h.undeclare()
        if session is not None:
            session.close()
        if link is not None:
            link.close()
    return [checks[n] for n in ("autopilot", "zenoh", "radar", "clock", "disk", "keys")]
