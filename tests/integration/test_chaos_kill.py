"""kill -9 one companion mid-mission, then restart it: lock-step SITL, 5 agents.

Run exactly as a user would: `trackjam sitl SCENARIO --chaos kill:agent=2,at=K,restart=N`.
Asserts: the other four complete >= 99 % of their steps on time (the bridge never had to wait
out its deadline for them), the killed drone's PX4 autopilot falls back to Hold after its
offboard-loss time, every survivor reports the loss (an event on the team's feed), and the
restarted companion reports its steps again within 2 steps of rejoining.

Everything is read from what the run itself keeps: the recording (the recorder is a part the
bridge waits for before step 0, and links to each companion as it joins), the bridge's log, the
vehicle's tlog and the chaos log. A test-side Zenoh observer would not do: its session links to each
part with zenoh's connect back-off (1, 2, 4 s), so on a loaded machine it can join after the kill
at step 6 and miss the loss event and the HOLD it is asked to see; that was the cause of "no
survivor reported the loss" in full-suite runs (reproduced alone by opening the observer 8 s late).
"""
from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from companion import schema
from sim_bridge.recorder import read_messages
from tests.integration.team import ROOT, scenario_text

pytestmark = [pytest.mark.slow, pytest.mark.timeout(500)]
ZENOH_BASE, MAV_BASE = 20400, 27500
# the run must outlast the restarted companion's start-up (2-4 s of wall time) by a few steps; lock-step
# steps of 5 agents take 50-150 ms here
N, VICTIM, KILL_AT, RESTART_AFTER, STEPS = 5, 2, 6, 4, 90


def _read_run(run: Path) -> tuple[dict[int, set[int]], dict[int, str], list[tuple[int, str]], list[tuple[int, int]]]:
    """From the recording: steps done per agent, the victim's vehicle mode per step, the loss events
    (step, sender) and the victim's messages (step, log time ns) in recorded order."""
    done: dict[int, set[int]] = {}
    modes: dict[int, str] = {}
    left: list[tuple[int, str]] = []
    victim_msgs: list[tuple[int, int]] = []
    step = -1
    for key, t_ns, data in read_messages(run / "recording.mcap"):
        try:
            msg = schema.decode_from(key, data)
        except schema.SchemaError:
            continue
        if isinstance(msg, schema.SimClock):
            step = msg.step
        elif isinstance(msg, schema.StepDone):
            done.setdefault(int(msg.sender), set()).add(msg.step)
        elif isinstance(msg, schema.SimTruth):
            modes[msg.step] = next(a.mode for a in msg.agents if a.agent_id == VICTIM)
        elif isinstance(msg, schema.Event) and f"agent {VICTIM} left" in msg.text:
            left.append((step, msg.sender))
        if f"/agent/{VICTIM}/" in key:
            victim_msgs.append((step, t_ns))
    return done, modes, left, victim_msgs


def test_kill_minus_9_one_of_five_and_restart(tmp_path: Path) -> None:
    sc = tmp_path / "chaos.toml"
    # paced at 5x real time: the harness acts on the chaos plan as the clock ticks, and the PX4 HOLD check
    # counts steps from the kill
    sc.write_text(scenario_text("chaoskill", N, ZENOH_BASE, MAV_BASE, steps=STEPS, particles=150, max_speedup=5.0))
    run = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "companion.cli.main", "sitl", str(sc), "--out", str(run),
                           "--timeout", "400", "--chaos", f"kill:agent={VICTIM},at={KILL_AT},restart={RESTART_AFTER}"],
                          capture_output=True, text=True, cwd=ROOT, timeout=450)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    chaos = [json.loads(line) for line in (run / "chaos.jsonl").read_text().splitlines()]
    kill_step = next(c["clock_step"] for c in chaos if c["kind"] == "kill")  # the recording counts clock steps
    start_step = next(c["clock_step"] for c in chaos if c["kind"] == "start")
    done, modes, left, victim_msgs = _read_run(run)
    survivors = [i for i in range(1, N + 1) if i != VICTIM]
    # the steps every survivor was in the team for: from the first step all of them finished to the last one
    # the bridge ran (the final clock has no step to complete)
    last = max(modes)
    first = min(k for k in range(last) if all(k in done.get(i, set()) for i in survivors))
    steps = range(first, last)
    assert len(steps) >= 8, (first, last)
    # the restarted companion is back in the team when its first message after the restart is on the feed
    kill_wall_ns = int(next(c["wall"] for c in chaos if c["kind"] == "kill") * 1e9)
    start_wall_ns = int(next(c["wall"] for c in chaos if c["kind"] == "start") * 1e9)
    rejoin = next((s for s, t in victim_msgs if t >= start_wall_ns), None)
    # the two membership changes may run late for the survivors: the step the victim died in (nobody can know
    # before its liveliness token drops) and the step it rejoins in (its token is back before its first plan);
    # every other step must be on time
    changes = {kill_step} | ({rejoin} if rejoin is not None else set())
    misses = re.findall(r"step (\d+): deadline passed, missing \[([0-9, ]*)\]", (run / "logs" / "bridge.log").read_text())
    late = sum(1 for s_, ids in misses for i in map(int, filter(None, ids.split(",")))
               if i in survivors and int(s_) not in changes and int(s_) in steps)
    missing = sum(1 for i in survivors for k in steps if k not in done.get(i, set()))
    total = len(survivors) * len(steps)
    on_time = 1.0 - (late + missing) / total
    assert on_time >= 0.99, (late, missing, total, misses, kill_step)
    # the killed PX4 vehicle fails safe: its own notice in its MAVLink log between the kill and the restart,
    # and HOLD in the ground truth within its offboard-loss time (1 s = 1 step) of the kill
    from pymavlink import mavutil

    tlog = mavutil.mavlink_connection(str(run / "tlogs" / f"vehicle{VICTIM}.tlog"))
    notices = []
    while (m := tlog.recv_match(type="STATUSTEXT")) is not None:
        if "offboard signal lost" in m.text.lower():
            notices.append(m._timestamp)
    assert any(kill_wall_ns / 1e9 <= t <= start_wall_ns / 1e9 for t in notices), (notices, sorted(modes.items()))
    hold_step = next((k for k in sorted(modes) if k > kill_step and modes[k] == "HOLD"), None)
    assert hold_step is not None and hold_step <= kill_step + 2, (kill_step, sorted(modes.items()))
    # every survivor reported the loss on the team's feed, and in its own log
    assert sorted({int(s) for _, s in left}) == survivors, left
    for i in survivors:
        assert f"agent {VICTIM} left the team" in (run / "logs" / f"companion{i}.log").read_text(), i
    back = min((k for k in done.get(VICTIM, set()) if k >= start_step), default=None)
    assert rejoin is not None and back is not None and back - rejoin <= 2, (rejoin, back)
    victim_before = max((k for k in done.get(VICTIM, set()) if k <= kill_step), default=None)
    print(f"\nFIGURE kill -9 (clock steps): agent {VICTIM} of {N} killed at step {kill_step} (last step done {victim_before}), "
          f"restarted at step {start_step}; survivors on time {on_time * 100:.1f} % of {total} agent-steps "
          f"(deadline misses {late}, missing {missing}); its PX4 vehicle in HOLD at step {hold_step}; "
          f"loss reported by agents {sorted({int(s) for _, s in left})} at steps {sorted({s for s, _ in left})}; "
          f"back on the feed at step {rejoin}, first step done {back} (+{back - rejoin})")
