"""Degraded links without netem (issue 7, "Faults"): 20 % loss, 50 ± 20 ms on every companion link.

For kernels without the netem qdisc (tests/integration/test_netem.py skips there): real-time SITL,
3 agents, each companion in its own network namespace with only a loopback, so its Zenoh link
(TCP proxies, `sim_bridge/impair.py`) and its MAVLink autopilot link (the UDP relay, with loss and
delay) are its only way out, both impaired. A companion-to-companion link crosses both companions'
impaired links. Asserts: >= 95 % of the steps run complete within Δt and <= 10 % are skipped
(their clock came after the next one), late plans of earlier agents are
replaced by their predicted plans (counted), and every SET_POSITION_TARGET_LOCAL_NED seen at the
relays is within the speed limit. Needs root (namespaces).
"""
from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from companion.zenoh_io import open_session
from sim_bridge.impair import CompanionNamespaces, LinkImpairment, TcpLinkProxy
from sim_bridge.sitl.harness import Part, _stop_all
from sim_bridge.sitl.plan import prepare
from sim_bridge.udp_relay import UdpRelay
from tests.integration.team import TeamWatch, scenario_text

ROOT = Path(__file__).resolve().parents[2]

pytestmark = [pytest.mark.slow, pytest.mark.realtime, pytest.mark.timeout(120),
              pytest.mark.skipif(os.geteuid() != 0, reason="network namespaces need root")]
ZB, MB, RUN_S, V_MAX = 23200, 23700, 12.0, 20.0
IDS = (1, 2, 3)


def test_userspace_loss_and_delay_steps_within_dt(tmp_path: Path) -> None:
    sc = tmp_path / "d.toml"
    sc.write_text(scenario_text("degraded", 3, ZB, MB, steps=80, particles=150))
    plan = prepare(sc, tmp_path / "run", realtime=True)
    py = [sys.executable, "-m", "companion.cli.main", "--log-level", "INFO"]
    logs = plan.out_dir / "logs"
    watch = TeamWatch()  # agents' modes and the bridge's step (the agents' logs are in mission steps)

    imp = LinkImpairment(loss=0.20, delay_s=0.050, jitter_s=0.020, rng=np.random.default_rng(7))
    with CompanionNamespaces(list(IDS)) as ns, contextlib.ExitStack() as stack:
        proxies: list[TcpLinkProxy] = []
        for aid in IDS:
            n = ns.names[aid]
            # into the namespace: its listen port, reached from the host (bridge, peers, observer)
            proxies.append(TcpLinkProxy(ZB + aid, imp, listen_netns=None, target_netns=n))
            # out of it: the bridge's and every peer's listen port, as the companion dials them
            proxies += [TcpLinkProxy(p, imp, listen_netns=n, target_netns=None)
                        for p in [ZB] + [ZB + j for j in IDS if j != aid]]
        for p in proxies:
            stack.callback(p.close)
        relays = {aid: stack.enter_context(UdpRelay(MB + aid - 1, MB + aid - 1, impair=imp,
                                                    companion_netns=ns.names[aid])) for aid in IDS}
        parts = [Part("bridge", py + ["bridge", str(plan.bridge_file), "--realtime"], logs / "bridge.log")]
        parts += [Part(f"companion{aid}", ns.command(aid, py + ["companion", "--config", str(f)]),
                       logs / f"companion{aid}.log") for aid, f in plan.agent_files.items()]
        session = None
        try:
            env = dict(os.environ, PYTHONUNBUFFERED="1")
            for p in parts:
                p.start(env)
            session = open_session([], [f"tcp/127.0.0.1:{ZB + i}" for i in (0, *IDS)])
            sub = session.declare_subscriber("trackjam/degraded/**", watch.on_sample)
            watch.wait_tracking(3, parts, 60)
            imp.enabled = True
            t0 = time.monotonic()
            s0 = watch.step()
            time.sleep(RUN_S)  # the degraded period itself (wall time), not a synchronisation
            s1 = watch.step()
            imp.enabled = False
            assert all(p.alive() for p in parts), [p.tail(20) for p in parts if not p.alive()]
            sub.undeclare()
        finally:
            if session is not None:
                session.close()
            _stop_all(parts)
        speeds = [float(np.max(np.abs(v))) for r in relays.values() for t, v in r.tap.setpoints if t >= t0]
        dropped = sum(r.dropped for r in relays.values())
        links = sum(p.connections for p in proxies)
    on_time = total = late = earlier = ran = 0
    for aid in IDS:
        recs = [json.loads(l) for l in (logs / f"agent{aid}.jsonl").read_text().splitlines()]
        window = [r for r in recs if s0 + 1 <= r["step"] <= s1 - 1]  # steps wholly inside the degraded period
        total += s1 - 1 - s0
        ran += len(window)
        on_time += sum(1 for r in window if r["duration_s"] <= 1.0)
        late += sum(r.get("late_peers", 0) for r in window)
        earlier += (aid - 1) * len(window)
    assert s0 >= 0 and s1 - s0 >= RUN_S - 3, (s0, s1)
    frac = on_time / max(ran, 1)
    assert links >= 3, links  # the companions' Zenoh traffic really went through the proxies
    assert dropped > 0  # the MAVLink links really lost datagrams
    # every step a companion ran finished within Δt (95 %: the OS may deschedule it on this shared machine). A step
    # is skipped, not run late, when its clock arrives after the next one: with 20 % TCP segment loss a sample
    # can wait out retransmission timeouts (200 ms, then doubling); counted, and bounded apart
    assert frac >= 0.95, (on_time, ran)
    skipped = total - ran
    assert skipped <= 0.1 * total, (skipped, total)
    assert late > 0  # plans did come late, and the fallback to the predicted plan was taken
    assert speeds and max(speeds) <= V_MAX + 1e-4
    print(f"\nFIGURE userspace 20% loss 50±20 ms (Zenoh TCP + MAVLink UDP, {RUN_S:.0f} s): {on_time}/{ran} "
          f"agent-steps run within Δt ({frac * 100:.1f} %), {skipped}/{total} skipped (clock late); late plans of earlier agents replaced by predicted plans "
          f"{late}/{earlier}; {len(speeds)} setpoints at the relays ({dropped} MAVLink datagrams dropped), "
          f"max |v_axis| {max(speeds):.2f} m/s (limit {V_MAX}); {links} Zenoh TCP links proxied")


def test_trackjam_sitl_realtime_impair_option(tmp_path: Path) -> None:
    """The user's form: `trackjam sitl SCENARIO --out DIR --realtime --impair loss=20,delay=50,jitter=20`."""
    sc = tmp_path / "c.toml"
    sc.write_text(scenario_text("degradedcli", 3, 23250, 23800, steps=16, particles=150))
    run = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "companion.cli.main", "sitl", str(sc), "--out", str(run), "--realtime",
                           "--impair", "loss=20,delay=50,jitter=20", "--timeout", "80"],
                          capture_output=True, text=True, cwd=ROOT, timeout=100)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    links = json.loads((run / "links.json").read_text())
    assert links["mavlink_dropped"] > 0 and links["zenoh_tcp_links"] >= 3, links
    assert links["setpoints"] > 0 and links["max_abs_velocity_m_s"] <= V_MAX + 1e-4, links
    on_time = total = late = 0
    for aid in IDS:
        recs = [json.loads(l) for l in (run / "logs" / f"agent{aid}.jsonl").read_text().splitlines()][2:]
        total += len(recs)
        on_time += sum(1 for r in recs if r["duration_s"] <= 1.0)
        late += sum(r.get("late_peers", 0) for r in recs)
    assert total >= 15 and on_time >= 0.95 * total, (on_time, total)
    assert late > 0  # late peer plans came, and were replaced by their predicted plans
    print(f"\nFIGURE trackjam sitl --realtime --impair loss=20,delay=50,jitter=20: {on_time}/{total} agent-steps "
          f"within Δt; late peer plans replaced by predicted plans {late}; {links['setpoints']} setpoints, "
          f"max |v_axis| {links['max_abs_velocity_m_s']:.2f} m/s; {links['mavlink_dropped']} datagrams dropped")
