"""Autopilot faults against a running companion (issue 7, "Faults"): heartbeat loss and refused commands.

The bridge's fault-injection hook (`sim/fault/<id>`, `sim_bridge/fault_injection.py`) silences
the vehicle's HEARTBEAT and makes it deny every command. The companion must stop streaming and
raise an event when the heartbeat goes, re-engage when it returns, retry a refused OFFBOARD
switch no more than its limit and stop streaming when it gives up; an operator `engage` then
starts afresh. Setpoints and commands are read on the wire (a relay on the vehicle's API link).
"""
from __future__ import annotations

import time

import pytest
from pymavlink.dialects.v20 import common as M

from companion import schema
from companion.engage import EngageMachine
from companion.zenoh_io import query
from sim_bridge.fault_injection import fault_message
from tests.integration.team import running_team, scenario_text

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]
ZENOH_BASE, MAV_BASE = 20200, 27300


def _setpoints_between(tap, t0: float, t1: float) -> int:
    with tap.lock:
        return sum(1 for t, _ in tap.setpoints if t0 <= t <= t1)


def test_heartbeat_loss_and_refused_commands(tmp_path):
    # lock-step with a holding companion runs hundreds of steps per second: the mission must outlast the test
    text = scenario_text("apfault", 1, ZENOH_BASE, MAV_BASE, steps=10_000, max_speedup=20.0)
    with running_team(tmp_path, text, relay=True) as team:
        team.wait(lambda: 1 in team.status and team.status[1].mode == "tracking" and team.step() >= 3, 120, "tracking")
        s, tap, key = team.session, team.relays[1].tap, schema.keys.sim_fault(team.mission, 1)  # type: ignore[attr-defined]
        # 1. heartbeat lost (and commands denied from now on)
        t_mute = time.monotonic()
        s.put(key, fault_message(1, heartbeat=False, deny_commands=True))
        team.wait(lambda: team.event_since(t_mute, "autopilot heartbeat lost") is not None, 60, "heartbeat-lost event")
        t_event = time.monotonic()
        with tap.lock:
            last_sp = max(t for t, _ in tap.setpoints)
        time.sleep(1.5)
        assert _setpoints_between(tap, t_event + 0.1, time.monotonic()) == 0  # stopped streaming
        stop_after = last_sp - t_mute
        # 2. heartbeat back, commands still denied: re-engage, OFFBOARD refused, retried up to the limit, gives up
        t_back = time.monotonic()
        s.put(key, fault_message(1, heartbeat=True, deny_commands=True))
        team.wait(lambda: team.event_since(t_back, "gave up") is not None, 90, "the engage sequence to give up")
        t_gave_up = time.monotonic()
        with tap.lock:
            set_mode = [c for t, c, _ in tap.commands if t >= t_back and c == M.MAV_CMD_DO_SET_MODE]
        limit = EngageMachine("px4", 30.0).max_retries + 1
        assert len(set_mode) == limit, set_mode
        time.sleep(1.5)
        assert _setpoints_between(tap, t_gave_up + 0.2, time.monotonic()) == 0  # not streaming after giving up
        with tap.lock:
            later = [c for t, c, _ in tap.commands if t >= t_gave_up]
        assert not later  # no more retries
        # 3. fault cleared, operator engages: tracking again
        s.put(key, fault_message(1))
        cmd = schema.Command(sender="gcs", time_pertaining=0.0, time_sent=0.0, request_id="re-1", command="engage")
        replies = [schema.decode(r, schema.CommandReply) for r in
                   query(s, schema.keys.cmd(team.mission, 1), schema.encode(cmd))]
        assert replies and replies[0].accepted, replies
        t_engage = time.monotonic()
        team.wait(lambda: team.event_since(t_engage, "engage tracking") is not None, 60, "tracking again")
        recovered = time.monotonic() - t_engage
        time.sleep(0.5)
        assert _setpoints_between(tap, time.monotonic() - 0.4, time.monotonic()) >= 4
        assert team.alive()
    print(f"\nFIGURE autopilot faults: heartbeat muted -> last setpoint {stop_after:.2f} s later (wall), "
          f"heartbeat-lost event {t_event - t_mute:.2f} s; OFFBOARD refused: {len(set_mode)} attempts "
          f"(limit {limit}), then streaming stopped; operator engage -> tracking in {recovered:.2f} s")
