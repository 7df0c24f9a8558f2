"""The bridge process on a real Zenoh session (loopback, scouting off): lock-step clock, substeps, radar, truth."""
from __future__ import annotations

import queue
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from companion import schema
from companion.schema import keys
from companion.zenoh_io import open_session
from tests.mavlink_helpers import free_tcp_port, free_udp_run, write_scenario

MISSION = "zt"
EXTRA = """
[bridge.lockstep]
wait_for_companions = 1
deadline_s = 20.0
"""


def test_lockstep_clock_radar_truth(tmp_path: Path) -> None:
    zport = free_tcp_port()
    base = free_udp_run(2)
    # agent 1 hovers 5 m east of the target's start: detected; agent 2 far away: explicit not-detected
    agents = [(1, "px4", (100.0, 95.0, 30.0)), (2, "ardupilot", (0.0, 0.0, 0.0))]
    path = write_scenario(tmp_path / "z.toml", agents, base, None, EXTRA, zenoh_port=zport, mission=MISSION,
                          airborne=(1,), bridge_extra="radar_rate_hz = 2.0", target_planner="p1")
    proc = subprocess.Popen([sys.executable, "-m", "companion.cli.main", "bridge", path, "--duration", "6"],
                            cwd=Path(__file__).parent.parent.parent, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    got: queue.Queue[tuple[str, bytes]] = queue.Queue()
    session = open_session(connect=[f"tcp/127.0.0.1:{zport}"])
    try:
        subs = [session.declare_subscriber(k, lambda s: got.put((str(s.key_expr), s.payload.to_bytes())))
                for k in (keys.sim_clock(MISSION), keys.sim_tick(MISSION), f"trackjam/{MISSION}/sim/radar/*",
                          keys.sim_truth_all(MISSION))]
        token = session.liveliness().declare_token(keys.alive(MISSION, 1))
        clocks: list[schema.SimClock] = []
        radar: dict[tuple[int, int], schema.SimRadar] = {}
        radar_times: dict[int, list[float]] = {}
        truths: list[schema.SimTruth] = []
        events: list[schema.SimTruthEvents] = []
        deadline = time.monotonic() + 60
        held_once = False
        ticks: list[schema.SimTick] = []
        tick_held = False

        def keep(m: object) -> None:
            # radar/truth of step k may arrive before or after the clock of step k (different keys)
            if isinstance(m, schema.SimRadar):
                radar_times.setdefault(m.agent_id, []).append(m.time_pertaining)
                if m.time_pertaining == float(m.step):
                    radar[(m.step, m.agent_id)] = m
            elif isinstance(m, schema.SimTruth):
                truths.append(m)
            elif isinstance(m, schema.SimTruthEvents):
                events.append(m)

        def withhold(seconds: float, went_on: Callable[[object], bool], why: str) -> None:
            """Answer nothing for `seconds`: what arrives meanwhile must not show the bridge going on."""
            t0 = time.monotonic()
            while time.monotonic() - t0 < seconds:
                try:
                    k2, d2 = got.get(timeout=0.1)
                except queue.Empty:
                    continue
                m2 = schema.decode_from(k2, d2)
                assert not went_on(m2), f"{why}: {m2}"
                keep(m2)

        while time.monotonic() < deadline:
            try:
                key, data = got.get(timeout=1.0)
            except queue.Empty:
                if clocks and clocks[-1].final:
                    break
                continue
            msg = schema.decode_from(key, data)  # validates and checks the key/sender
            if isinstance(msg, schema.SimTick):
                ticks.append(msg)
                if (msg.step, msg.substep) == (3, 4) and not tick_held:
                    # inside the step too: no further substep and no next step until this one is answered
                    tick_held = True
                    withhold(0.5, lambda m2: isinstance(m2, (schema.SimTick, schema.SimClock)), "bridge went on")
                done = schema.StepDone(sender="1", step=msg.step, substep=msg.substep, time_pertaining=msg.sim_time_s,
                                       time_sent=msg.sim_time_s)
                session.put(keys.step_done(MISSION, 1), schema.encode(done))
            elif not isinstance(msg, schema.SimClock):
                keep(msg)
            else:
                clocks.append(msg)
                if msg.final:
                    continue  # drain what is still in flight, then stop
                if msg.step == 2 and not held_once:
                    # lock-step: nothing advances while this companion has not reported step 2
                    held_once = True
                    withhold(1.0, lambda m2: getattr(m2, "step", 2) > 2, "bridge advanced without step_done")
                done = schema.StepDone(sender="1", step=msg.step, time_pertaining=msg.sim_time_s,
                                       time_sent=msg.sim_time_s, duration_s=0.01)
                session.put(keys.step_done(MISSION, 1), schema.encode(done))
        assert [c.step for c in clocks] == list(range(7)) and clocks[-1].final
        assert [c.sim_time_s for c in clocks] == [float(k) for k in range(7)]
        assert all(c.mode == "lockstep" for c in clocks)
        # substeps of 0.1 s: a tick at every one inside each of the 6 flown steps, in order, none at a step's start
        assert all(c.setpoint_period_s == pytest.approx(0.1) for c in clocks)
        assert [(t.step, t.substep) for t in ticks] == [(k, i) for k in range(6) for i in range(1, 10)]
        assert all(abs(t.sim_time_s - (t.step + 0.1 * t.substep)) < 1e-9 for t in ticks)
        r0 = radar[(0, 1)]
        assert r0.detected and r0.measurement is not None and abs(r0.measurement[0] - 5.0) < 3.0
        assert all(not radar[(k, 2)].detected and radar[(k, 2)].measurement is None for k in range(7))
        assert {s for s, _ in radar} == set(range(7))
        # radar.rate_hz = 2: a reading at every step and one half-way through each step
        assert sorted(radar_times[2]) == [0.5 * k for k in range(13)]
        truths.sort(key=lambda t: t.step)
        events.sort(key=lambda e: e.step)
        assert [t.step for t in truths] == list(range(7)), [t.step for t in truths]
        assert np.allclose(truths[0].target_state_enu, [95, 95, 30, 3, 3, 0])
        # the target flies toward its goal (P1): it moves north-east
        assert truths[-1].target_state_enu[0] > 100 and truths[-1].target_state_enu[1] > 100
        assert events[0].jamming == (1,) and events[0].interference == ()
        token.undeclare()
        for s in subs:
            s.undeclare()
    finally:
        session.close()
        out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 0, out.decode()
    assert b"deadline misses 0" in out


@pytest.mark.realtime
def test_realtime_clock_runs_on_wall_time(tmp_path: Path) -> None:
    zport = free_tcp_port()
    base = free_udp_run(1)
    path = write_scenario(tmp_path / "r.toml", [(1, "px4", (0.0, 0.0, 0.0))], base, None, "", zenoh_port=zport,
                          mission=MISSION)
    got: queue.Queue[tuple[float, bytes]] = queue.Queue()
    proc = subprocess.Popen([sys.executable, "-m", "companion.cli.main", "bridge", path, "--realtime", "--duration",
                             "5"], cwd=Path(__file__).parent.parent.parent, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    # connect once the bridge listens: a session opened before would retry on Zenoh's back-off, which on a loaded
    # machine can outlast the whole run
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and proc.poll() is None:
        with socket.socket() as probe:
            if probe.connect_ex(("127.0.0.1", zport)) == 0:
                break
        time.sleep(0.02)
    session = open_session(connect=[f"tcp/127.0.0.1:{zport}"])
    try:
        sub = session.declare_subscriber(keys.sim_clock(MISSION),
                                         lambda s: got.put((time.monotonic(), s.payload.to_bytes())))
        clocks = []
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline:
            try:
                t, data = got.get(timeout=1.0)
            except queue.Empty:
                continue
            clocks.append((t, schema.decode(data, schema.SimClock)))
            if clocks[-1][1].final:
                break
        sub.undeclare()
    finally:
        session.close()
        out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 0, out.decode()
    steps = [c.step for _, c in clocks]
    assert len(steps) >= 3 and steps[-1] == 5 and steps == list(range(steps[0], 6)), steps
    assert all(c.mode == "realtime" for _, c in clocks)
    gaps = np.diff([t for t, _ in clocks])
    assert np.all(gaps > 0.7) and np.all(gaps < 1.5), gaps  # one step per wall-clock second
