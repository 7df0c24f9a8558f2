"""`trackjam bridge SCENARIO.toml [--realtime]`: run the SITL bridge (emulated autopilots, radar, target, clock)."""
from __future__ import annotations

import argparse
import asyncio
import logging
import signal
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from sim_bridge.bridge import Bridge

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="scenario TOML file")
    p.add_argument("--realtime", action="store_true", help="run on the wall clock (for stock MAVLink clients)")
    p.add_argument("--duration", type=float, default=None, help="stop after this much simulated time (s)")
    p.add_argument("--api-port-base", type=int, default=None, help="override bridge.mavlink.api_port_base")
    p.add_argument("--gcs-port", type=int, default=None, help="override bridge.mavlink.gcs_port (0: no GCS link)")
    p.add_argument("--zenoh-listen", action="append", default=None, help="override bridge.zenoh.listen (repeatable)")
    p.add_argument("--zenoh-connect", action="append", default=None, help="override bridge.zenoh.connect (repeatable)")
    p.add_argument("--no-zenoh", action="store_true", help="MAVLink only (no radar/clock/truth publishing)")
    p.add_argument("--tlog-dir", default=None, help="write each vehicle's MAVLink traffic to DIR/vehicle<id>.tlog")
    p.add_argument("--wait-for", type=int, default=None, help="override bridge.lockstep.wait_for_companions")


def run(args: argparse.Namespace) -> int:
    from companion.cli.errors import UsageError
    from companion.strict import load_toml
    from sim_bridge.bridge import Bridge
    from sim_bridge.scenario import ScenarioError, parse_scenario

    overrides: dict[str, dict[str, object]] = {"mavlink": {}, "zenoh": {}, "lockstep": {}}
    if args.api_port_base is not None:
        overrides["mavlink"]["api_port_base"] = args.api_port_base
    if args.gcs_port is not None:
        overrides["mavlink"]["gcs_port"] = args.gcs_port
    if args.zenoh_listen is not None:
        overrides["zenoh"]["listen"] = list(args.zenoh_listen)
    if args.zenoh_connect is not None:
        overrides["zenoh"]["connect"] = list(args.zenoh_connect)
    if args.wait_for is not None:
        overrides["lockstep"]["wait_for_companions"] = args.wait_for
    try:
        raw = load_toml(args.scenario)
        bridge = raw.setdefault("bridge", {})
        for table, values in overrides.items():
            if values and isinstance(bridge, dict):
                bridge.setdefault(table, {}).update(values)
        sc = parse_scenario(raw, args.scenario)  # the command line's values are validated like the file's
    except ScenarioError as exc:
        raise UsageError(str(exc)) from None
    mav, zen = sc.bridge.mavlink, sc.bridge.zenoh
    log.info("bridge %s: MAVLink %s; Zenoh %s", sc.mission,
             "signed" if (mav.signing_key_file or mav.signing_key_hex) else "unsigned (stock clients without signing)",
             "mTLS + ACL" if zen.tls_dir else "plain")
    return asyncio.run(_main(Bridge(sc, realtime=args.realtime, use_zenoh=not args.no_zenoh,
                                    tlog_dir=Path(args.tlog_dir) if args.tlog_dir else None), args.duration))


async def _main(bridge: "Bridge", duration: float | None) -> int:
    from sim_bridge.pty_link import PtyLink

    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, bridge.stop)
    await bridge.open()
    for sv in bridge.vehicles:  # where a companion finds a vehicle that is on a pseudo-terminal
        if isinstance(sv.links, PtyLink):
            print(f"bridge: agent {sv.agent_id} MAVLink on {sv.links.slave_path}"
                  + (f" ({sv.links.link_path})" if sv.links.link_path else ""), flush=True)
    try:
        stats = await bridge.run(duration)
    finally:
        bridge.close()
    log.info("bridge done: %s", stats)
    for sv in bridge.vehicles:
        if isinstance(sv.links, PtyLink):
            print(f"bridge: agent {sv.agent_id} pty link: {sv.links.bytes_in} bytes in, {sv.links.bytes_out} out, "
                  f"{sv.links.framer.frames} frames, {sv.endpoint.received['SET_POSITION_TARGET_LOCAL_NED']} setpoints, "
                  f"{sv.links.framer.skipped} bytes skipped", flush=True)
    print(f"bridge: {stats.steps} steps, {stats.sim_time_s:.1f} s simulated in {stats.wall_time_s:.2f} s wall "
          f"({stats.cpu_time_s:.2f} s CPU), deadline misses {stats.deadline_misses} "
          f"(substeps {stats.substep_deadline_misses}), "
          f"setpoint waits timed out {stats.setpoint_waits_timed_out}, "
          f"rejected MAVLink {dict(stats.rejected)}, rejected Zenoh {dict(stats.dropped)}", flush=True)
    return 0
