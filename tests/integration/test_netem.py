"""Degraded links (issue 7, "Faults"): tc netem 20 % loss, 50 ± 20 ms delay on every companion mesh link.

Real-time SITL, 3 agents, all companions in one network namespace (`sim_bridge/partition.py`):
netem on its loopback (companion <-> companion) and on both ends of its Zenoh veth (companion <->
bridge); the MAVLink autopilot links (relays on another veth) are not degraded. Asserts: >= 95 %
of the steps complete within Δt, a late plan of an earlier agent is replaced by its predicted
plan (counted), and every setpoint on the wire is within the speed limit. Needs root.
"""
from __future__ import annotations

import contextlib
import json
import os
import re
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from companion import schema
from companion.zenoh_io import open_session
from sim_bridge.partition import MAVLINK_HOST, MAVLINK_NS, ZENOH_HOST, ZENOH_NS, IsolatedNamespace
from sim_bridge.sitl.harness import Part, _stop_all
from sim_bridge.sitl.plan import prepare
from sim_bridge.udp_relay import UdpRelay
from tests.integration.team import TeamWatch, scenario_text

def _netem() -> bool:
    from sim_bridge.partition import netem_available

    return os.geteuid() == 0 and netem_available()


pytestmark = [pytest.mark.slow, pytest.mark.realtime, pytest.mark.timeout(300)]
ZB, MB, RUN_S, V_MAX = 20800, 27800, 20.0, 20.0


def test_netem_loss_and_delay_steps_within_dt(tmp_path: Path) -> None:
    if not _netem():  # probed here, not at collection: the probe makes a scratch namespace
        pytest.skip("needs root and a kernel with the netem qdisc (sch_netem)")
    sc = tmp_path / "n.toml"
    sc.write_text(scenario_text("netem", 3, ZB, MB, steps=80, particles=150))
    plan = prepare(sc, tmp_path / "run", realtime=True)
    plan.bridge_file.write_text(plan.bridge_file.read_text().replace(f"tcp/127.0.0.1:{ZB}", f"tcp/{ZENOH_HOST}:{ZB}"))
    for aid, f in plan.agent_files.items():
        t = f.read_text().replace(f"tcp/127.0.0.1:{ZB}\"", f"tcp/{ZENOH_HOST}:{ZB}\"")
        t = t.replace(f"tcp/127.0.0.1:{ZB + aid}", f"tcp/{ZENOH_NS}:{ZB + aid}")
        t = re.sub(r'mavlink_url = "[^"]+"', f'mavlink_url = "udpin:{MAVLINK_NS}:{MB + 100 + aid - 1}"', t)
        f.write_text(t)
    py = [sys.executable, "-m", "companion.cli.main", "--log-level", "INFO"]
    logs = plan.out_dir / "logs"
    watch = TeamWatch()  # agents' modes and the bridge's step (the agents' logs are in mission steps)

    with IsolatedNamespace("tjnetem") as ns, contextlib.ExitStack() as stack:
        relays = {aid: stack.enter_context(UdpRelay(MB + aid - 1, MB + 100 + aid - 1, companion_host=MAVLINK_NS,
                                                    companion_bind=MAVLINK_HOST)) for aid in (1, 2, 3)}
        parts = [Part("bridge", py + ["bridge", str(plan.bridge_file), "--realtime"], logs / "bridge.log")]
        parts += [Part(f"companion{aid}", ns.command(py + ["companion", "--config", str(f)]), logs / f"companion{aid}.log")
                  for aid, f in plan.agent_files.items()]
        session = None
        try:
            env = dict(os.environ, PYTHONUNBUFFERED="1")
            for p in parts:
                p.start(env)
            session = open_session([], [f"tcp/{ZENOH_HOST}:{ZB}"] + [f"tcp/{ZENOH_NS}:{ZB + i}" for i in (1, 2, 3)])
            sub = session.declare_subscriber("trackjam/netem/agent/*/status", watch.on_sample)
            clock_sub = session.declare_subscriber(schema.keys.sim_clock("netem"), watch.on_sample)
            watch.wait_tracking(3, parts, 120)
            ns.netem(20, 50, 20)
            t0 = time.monotonic()
            s0 = watch.step()
            time.sleep(RUN_S)  # the degraded period itself (wall time), not a synchronisation
            s1 = watch.step()
            assert all(p.alive() for p in parts)
            sub.undeclare()
            clock_sub.undeclare()
        finally:
            if session is not None:
                session.close()
            _stop_all(parts)
        speeds = [float(np.max(np.abs(v))) for r in relays.values() for t, v in r.tap.setpoints if t >= t0]
    on_time = total = late = earlier = 0
    for aid in (1, 2, 3):
        recs = [json.loads(l) for l in (logs / f"agent{aid}.jsonl").read_text().splitlines()]
        window = [r for r in recs if s0 + 1 <= r["step"] <= s1 - 1]  # steps wholly inside the degraded period
        total += s1 - 1 - s0  # a step missing from the log is not on time
        on_time += sum(1 for r in window if r["duration_s"] <= 1.0)
        late += sum(r.get("late_peers", 0) for r in window)
        earlier += (aid - 1) * len(window)
    frac = on_time / total
    assert frac >= 0.95, (on_time, total)
    assert speeds and max(speeds) <= V_MAX + 1e-4
    print(f"\nFIGURE netem 20% loss 50±20 ms: {on_time}/{total} agent-steps within Δt ({frac * 100:.1f} %); "
          f"late plans of earlier agents replaced by predicted plans {late}/{earlier}; {len(speeds)} setpoints, "
          f"max |v_axis| {max(speeds):.2f} m/s (limit {V_MAX})")
