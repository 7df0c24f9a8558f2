"""`trackjam bench bridge`: CPU per vehicle per simulated second and the lock-step speed-up.

The bridge runs in this process; a minimal setpoint sender (``python -m sim_bridge.bench feeder``)
runs as a separate process and stands in for N companions: it holds N liveliness tokens, and on
every ``sim/clock`` and ``sim/tick`` sends each vehicle one velocity setpoint over UDP and reports
``step_done`` (with the tick's substep) for every agent. Vehicles start airborne (PX4, offboard). Figures are printed, never asserted.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import logging
import queue
import socket
import subprocess
import sys
import time
from typing import Any

log = logging.getLogger(__name__)


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _free_udp_run(n: int) -> int:
    for _ in range(200):
        first = _free_port(socket.SOCK_DGRAM)
        socks: list[socket.socket] = []
        try:
            for k in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", first + k))
            return first
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no run of free UDP ports")


def bench_scenario(n: int, duration_s: float, planner: str, zenoh_port: int, api_base: int, local_base: int) -> Any:
    from sim_bridge.scenario import parse_scenario

    agents = [{"id": i + 1, "position_m": [20.0 * (i % 10), 20.0 * (i // 10), 30.0], "flavour": "px4",
               "airborne": True} for i in range(n)]
    return parse_scenario({
        "mission": "bench", "dt_s": 1.0, "seed": 1, "duration_steps": int(duration_s),
        "origin": {"lat_deg": 35.0, "lon_deg": 33.0, "alt_m": 100.0},
        "area": {"min": [-100.0, -100.0, 0.0], "max": [400.0, 400.0, 100.0]},
        "target": {"mu0": [95.0, 95.0, 30.0, 3.0, 3.0, 0.0], "goal_m": [286.0, 282.0, 30.0]},
        "agents": agents,
        "bridge": {"target_planner": planner,
                   "mavlink": {"api_port_base": api_base, "gcs_port": 0, "local_api_port_base": local_base},
                   "zenoh": {"listen": [f"tcp/127.0.0.1:{zenoh_port}"]},
                   "lockstep": {"wait_for_companions": n, "deadline_s": 10.0, "start_timeout_s": 60.0}},
    }, "bench")


async def _run_one(n: int, duration_s: float, planner: str) -> dict[str, float]:
    from sim_bridge.bridge import Bridge

    zport = _free_port(socket.SOCK_STREAM)
    api_base, local_base = _free_udp_run(n), _free_udp_run(n)
    sc = bench_scenario(n, duration_s, planner, zport, api_base, local_base)
    bridge = Bridge(sc)
    await bridge.open()
    feeder = subprocess.Popen([sys.executable, "-m", "sim_bridge.bench", "feeder", "--n", str(n),
                               "--zenoh", f"tcp/127.0.0.1:{zport}", "--api-base", str(api_base),
                               "--bridge-base", str(local_base)], stdout=subprocess.PIPE)
    try:
        await bridge._wait_for_start()
        t0 = time.monotonic()
        stats = await bridge.run(duration_s)
        wall = time.monotonic() - t0
    finally:
        bridge.close()
        out, _ = feeder.communicate(timeout=60)
    feed = json.loads(out.decode().strip().splitlines()[-1]) if out.strip() else {}
    modes = {sv.vehicle.mode.value for sv in bridge.vehicles}
    return {"vehicles": n, "sim_s": stats.sim_time_s, "wall_s": wall, "speedup": stats.sim_time_s / wall,
            "cpu_s": stats.cpu_time_s, "cpu_ms_per_vehicle_sim_s": 1000 * stats.cpu_time_s / (n * stats.sim_time_s),
            "deadline_misses": stats.deadline_misses, "rejected": sum(stats.rejected.values()),
            "feeder_cpu_s": float(feed.get("cpu_s", float("nan"))), "modes": ",".join(sorted(modes))}


def run_bridge_bench(args: argparse.Namespace) -> int:
    rows = []
    for n in args.vehicles:
        rows.append(asyncio.run(_run_one(n, args.duration, "none")))
    if not args.no_p1:
        rows.append(asyncio.run(_run_one(max(args.vehicles), args.duration, "p1")) | {"target": "p1"})
    print(f"bridge lock-step benchmark: {args.duration:.0f} simulated s per row, Δt = 1 s, "
          "10 physics/telemetry substeps per step; target planner 'none' unless marked p1")
    print(f"{'vehicles':>8} {'target':>6} {'sim s':>6} {'wall s':>7} {'speed-up':>9} {'CPU s':>6} "
          f"{'CPU ms/veh/sim s':>17} {'misses':>6} {'feeder CPU s':>12}  modes")
    for r in rows:
        print(f"{r['vehicles']:>8} {r.get('target', 'none'):>6} {r['sim_s']:>6.0f} {r['wall_s']:>7.2f} "
              f"{r['speedup']:>8.1f}x {r['cpu_s']:>6.2f} {r['cpu_ms_per_vehicle_sim_s']:>17.2f} "
              f"{r['deadline_misses']:>6} {r['feeder_cpu_s']:>12.2f}  {r['modes']}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)
    return 0


def add_bench_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--vehicles", type=int, nargs="+", default=[1, 5, 20])
    p.add_argument("--duration", type=float, default=60.0, help="simulated seconds per configuration")
    p.add_argument("--no-p1", action="store_true", help="skip the row with the target flying P1")
    p.add_argument("--json", default=None)


# ---------------------------------------------------------------------- feeder process


def feeder_main(argv: list[str]) -> int:
    """The minimal setpoint sender (separate process)."""
    from pymavlink.dialects.v20 import common as M

    from companion import schema
    from companion.schema import keys
    from companion.zenoh_io import open_session

    p = argparse.ArgumentParser()
    p.add_argument("--n", type=int, required=True)
    p.add_argument("--zenoh", required=True)
    p.add_argument("--api-base", type=int, required=True)
    p.add_argument("--bridge-base", type=int, required=True)
    a = p.parse_args(argv)
    socks, encoders = [], []

    class Sink:
        def __init__(self) -> None:
            self.frames: list[bytes] = []

        def write(self, b: bytes) -> None:
            self.frames.append(bytes(b))

    for k in range(a.n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", a.api_base + k))
        s.setblocking(False)
        socks.append(s)
        sink = Sink()
        encoders.append((M.MAVLink(sink, 200 + k % 50, M.MAV_COMP_ID_ONBOARD_COMPUTER), sink))
    clocks: queue.Queue[bytes] = queue.Queue()
    session = open_session(connect=[a.zenoh])
    subs = [session.declare_subscriber(k, lambda s: clocks.put(s.payload.to_bytes()))
            for k in (keys.sim_clock("bench"), keys.sim_tick("bench"))]  # a step's start and its substeps
    tokens = [session.liveliness().declare_token(keys.alive("bench", k + 1)) for k in range(a.n)]
    mask = 0b0000_1111_1100_0111
    steps = 0
    cpu0 = time.process_time()
    try:
        while True:
            try:
                msg = schema.decode(clocks.get(timeout=30))
            except queue.Empty:
                break
            substep = msg.substep if isinstance(msg, schema.SimTick) else 0
            for k, (mav, sink) in enumerate(encoders):
                sysid = k + 1
                mav.set_position_target_local_ned_send(0, sysid, 1, M.MAV_FRAME_LOCAL_NED, mask, 0, 0, 0,
                                                       1.0 + 0.1 * (k % 5), 0.5, 0, 0, 0, 0, 0, 0)
                if msg.step == 0 and not substep:
                    mav.command_long_send(sysid, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0)
                for f in sink.frames:
                    socks[k].sendto(f, ("127.0.0.1", a.bridge_base + k))
                sink.frames.clear()
                while True:  # discard telemetry so the socket never fills
                    try:
                        socks[k].recv(65536)
                    except BlockingIOError:
                        break
            for k in range(a.n):
                done = schema.StepDone(sender=str(k + 1), step=msg.step, time_pertaining=msg.sim_time_s,
                                       time_sent=msg.sim_time_s, substep=substep)
                session.put(keys.step_done("bench", k + 1), schema.encode(done))
            if substep:
                continue
            steps += 1
            if isinstance(msg, schema.SimClock) and msg.final:
                break
    finally:
        for t in tokens:
            t.undeclare()
        for sub in subs:
            sub.undeclare()
        session.close()
        for s in socks:
            s.close()
    print(json.dumps({"steps": steps, "cpu_s": time.process_time() - cpu0}))
    return 0


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "feeder":
        sys.exit(feeder_main(sys.argv[2:]))
    sys.exit(2)
