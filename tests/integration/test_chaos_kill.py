"""kill -9 one companion mid-mission, then restart it (issue 7, "Faults"): lock-step SITL, 5 agents.

Run exactly as a user would: `trackjam sitl SCENARIO --chaos kill:agent=2,at=K,restart=N`.
Asserts: the other four complete >= 99 % of their steps on time (the bridge never had to wait
out its deadline for them), the killed drone's PX4 autopilot falls back to Hold after its
offboard-loss time, the team's console feed shows it lost (an event), and the restarted
companion reports its steps again within 2 steps of rejoining (its liveliness token back).
"""
from __future__ import annotations

import json
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from companion import schema
from companion.zenoh_io import open_session
from tests.integration.team import ROOT, scenario_text

pytestmark = [pytest.mark.slow, pytest.mark.timeout(500)]
ZENOH_BASE, MAV_BASE = 20400, 27500
# the run must outlast the restarted companion's start-up (2-4 s of wall time) by a few steps; lock-step
# steps of 5 agents take 50-150 ms here
N, VICTIM, KILL_AT, RESTART_AFTER, STEPS = 5, 2, 6, 4, 90


def test_kill_minus_9_one_of_five_and_restart(tmp_path: Path) -> None:
    sc = tmp_path / "chaos.toml"
    # paced at 5x real time: the harness acts on the chaos plan at 5 Hz of wall time, and the PX4 HOLD check
    # counts steps from the kill; unpaced, several steps could pass between the due step and the SIGKILL
    sc.write_text(scenario_text("chaoskill", N, ZENOH_BASE, MAV_BASE, steps=STEPS, particles=150, max_speedup=5.0))
    run = tmp_path / "run"
    lock = threading.Lock()
    step, first = [-1], [-1]
    done: dict[int, set[int]] = {}
    modes: dict[int, str] = {}  # step -> victim's vehicle mode
    left_events: list[str] = []
    rejoined_at: list[int] = []

    def on_sample(sample):  # noqa: ANN001
        try:
            msg = schema.decode_from(str(sample.key_expr), sample.payload.to_bytes())
        except schema.SchemaError:
            return
        with lock:
            if isinstance(msg, schema.SimClock):
                step[0] = msg.step
                if first[0] < 0:
                    first[0] = msg.step
            elif isinstance(msg, schema.StepDone):
                done.setdefault(int(msg.sender), set()).add(msg.step)
            elif isinstance(msg, schema.SimTruth):
                modes[msg.step] = next(a.mode for a in msg.agents if a.agent_id == VICTIM)
            elif isinstance(msg, schema.Event) and f"agent {VICTIM} left" in msg.text:
                left_events.append(msg.sender)

    def on_alive(sample):  # noqa: ANN001
        import zenoh

        if str(sample.key_expr).endswith(f"/alive/{VICTIM}") and sample.kind == zenoh.SampleKind.PUT:
            with lock:
                rejoined_at.append(step[0])

    proc = subprocess.Popen([sys.executable, "-m", "companion.cli.main", "sitl", str(sc), "--out", str(run),
                             "--timeout", "400", "--chaos", f"kill:agent={VICTIM},at={KILL_AT},restart={RESTART_AFTER}"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, start_new_session=True)
    time.sleep(1.0)
    session = open_session([], [f"tcp/127.0.0.1:{ZENOH_BASE + i}" for i in range(N + 1)])
    subs = [session.declare_subscriber("trackjam/chaoskill/**", on_sample),
            session.liveliness().declare_subscriber("trackjam/chaoskill/alive/*", on_alive)]
    try:
        out, err = proc.communicate(timeout=450)
    finally:
        for s in subs:
            s.undeclare()
        session.close()
        if proc.poll() is None:
            import os
            import signal

            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 0, out[-2000:] + err[-3000:]
    chaos = [json.loads(line) for line in (run / "chaos.jsonl").read_text().splitlines()]
    kill_step = next(c["step"] for c in chaos if c["kind"] == "kill")
    start_step = next(c["step"] for c in chaos if c["kind"] == "start")
    bridge_log = (run / "logs" / "bridge.log").read_text()
    misses = re.findall(r"step (\d+): deadline passed, missing \[([0-9, ]*)\]", bridge_log)
    survivors = [i for i in range(1, N + 1) if i != VICTIM]
    with lock:
        last = step[0]
        # from the step after the first clock this test saw (its session may connect to a companion after that
        # companion reported the first one) to the last (the final clock has no step to complete)
        # ...and from the first step this test heard every survivor finish: its session connects to each companion's
        # endpoint with zenoh's retry back-off, so on a fast machine it can join a companion a few steps late
        heard_all = [k for k in range(first[0] + 1, last) if all(k in done.get(i, set()) for i in survivors)]
        steps = range(max(first[0] + 1, heard_all[0] if heard_all else last), last)
        assert len(steps) >= 8, (first[0], last, {i: sorted(v) for i, v in done.items()})
        # the two membership changes may run late for the survivors: the step the victim died in (nobody can know
        # before its liveliness token drops) and the step it rejoins in (its token is back before its first plan);
        # every other step must be on time. Counted over the same steps as `missing`.
        changes = {kill_step} | {s_ for s_ in rejoined_at[:1]}
        late = sum(1 for s_, ids in misses for i in map(int, filter(None, ids.split(",")))
                   if i in survivors and int(s_) not in changes and int(s_) in steps)
        missing = sum(1 for i in survivors for k in steps if k not in done.get(i, set()))
        total = len(survivors) * len(steps)
        on_time = 1.0 - (late + missing) / total
        hold_step = next((k for k in sorted(modes) if k > kill_step and modes[k] == "HOLD"), None)
        rejoin_tokens = [s for s in rejoined_at if s >= start_step]
        back = min((k for k in done.get(VICTIM, set()) if k >= start_step), default=None)
        victim_before = max((k for k in done.get(VICTIM, set()) if k <= kill_step), default=None)
    assert on_time >= 0.99, (late, missing, total, misses, kill_step)
    # the killed PX4 vehicle fails safe: its own notice, in its MAVLink log, between the kill and the restart (the
    # bridge's tlog sees it whatever this test's Zenoh session did or did not receive of sim truth)
    from pymavlink import mavutil

    kill_wall = next(c["wall"] for c in chaos if c["kind"] == "kill")
    start_wall = next(c["wall"] for c in chaos if c["kind"] == "start")
    tlog = mavutil.mavlink_connection(str(run / "tlogs" / f"vehicle{VICTIM}.tlog"))
    notices = []
    while (m := tlog.recv_match(type="STATUSTEXT")) is not None:
        if "offboard signal lost" in m.text.lower():
            notices.append(m._timestamp)
    assert any(kill_wall <= t <= start_wall for t in notices), (kill_wall, start_wall, notices, sorted(modes.items()))
    if hold_step is not None:  # when the truth stream shows it too, it is within the offboard loss time (1 s = 1 step)
        assert hold_step <= kill_step + 2, (kill_step, sorted(modes.items()))
    assert left_events, "no survivor reported the loss"
    assert rejoin_tokens and back is not None and back - rejoin_tokens[0] <= 2, (rejoin_tokens, back)
    print(f"\nFIGURE kill -9: agent {VICTIM} of {N} killed at step {kill_step} (last step done {victim_before}), "
          f"restarted at step {start_step}; survivors on time {on_time * 100:.1f} % of {total} agent-steps "
          f"(deadline misses {late}, missing {missing}); its PX4 vehicle in HOLD at step {hold_step}; "
          f"loss reported by agents {sorted(set(left_events))}; rejoined (token) at step {rejoin_tokens[0]}, "
          f"first step done {back} (+{back - rejoin_tokens[0]})")
