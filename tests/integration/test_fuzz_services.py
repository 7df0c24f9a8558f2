"""Hostile input against running services (issue 7, "Bad input"): bridge + one companion, lock-step.

Every Zenoh payload type (random, truncated, wrong types, NaN/inf, huge arrays, old versions,
spoofed ids, replayed and future steps, implausible values), bad operator commands, and MAVLink
frames (random, bad CRC, wrong target/source, NaN and absurd setpoints, impossible telemetry) at
the bridge's vehicle endpoint and at the companion's autopilot link. Asserts: both processes
alive and steps still completing, every setpoint on the wire within the speed limit, every
rejection counted exactly once (companion: Status.zenoh_rejected / mavlink_rejected; bridge:
its exit line) and logged. Prints the figures.
"""
from __future__ import annotations

import time

import numpy as np
import pytest

from companion import schema
from companion.zenoh_io import query
from tests import fuzz_payloads as fz
from tests.integration.team import bridge_counts, running_team, scenario_text

pytestmark = [pytest.mark.slow, pytest.mark.timeout(400)]
ZENOH_BASE, MAV_BASE = 20000, 27000
V_MAX = 20.0


def _drop_lines(log_text: str) -> int:
    return log_text.count("dropped message on")


def test_fuzz_zenoh_and_mavlink_against_running_bridge_and_companion(tmp_path):
    import zenoh

    rng = np.random.default_rng(2026)
    # paced at real time: a peer's message counts only one step either side of the current one, so the valid
    # "first" messages put for step k+1 must arrive while the companion is still within a step of it (at 20x a
    # loaded machine let the team run past it); unpaced, the vehicle's battery would also be flat mid-test
    text = scenario_text("fuzz", 1, ZENOH_BASE, MAV_BASE, steps=10_000, max_speedup=1.0)
    with running_team(tmp_path, text, relay=True) as team:
        team.wait(lambda: team.step() >= 4 and 1 in team.status, 120, "the team to run 4 steps")
        s = team.session  # type: ignore[attr-defined]
        log_path = team.parts["companion1"].log_path
        # a loaded machine can make a genuine message late before the fuzz starts (e.g. a step's radar after the
        # step): counted and logged like any other drop. The baseline is taken where count and log agree
        team.wait(lambda: _drop_lines(log_path.read_text()) == team.status[1].zenoh_rejected, 30,
                  "the companion's log and drop count to agree before the fuzz")
        base_z = team.status[1].zenoh_rejected
        base_log = _drop_lines(log_path.read_text())
        base_m = team.status[1].mavlink_rejected
        step0 = team.step()
        cases = fz.zenoh_cases(team.mission, rng, step0)
        for c in cases:
            s.put(c.key, c.payload, congestion_control=zenoh.CongestionControl.BLOCK)
        # a valid estimate and plan for the next step (a peer's counts only from one step behind to one ahead:
        # `companion.step.admission.PEER_STEPS_AHEAD`), then their replays
        first, replays = fz.replay_cases(team.mission, team.step() + 1)
        for c in first + replays:
            s.put(c.key, c.payload, congestion_control=zenoh.CongestionControl.BLOCK)
        want_companion = sum(c.receiver == "companion" for c in cases + replays)
        want_bridge = sum(c.receiver == "bridge" for c in cases + replays)
        # operator commands: each is answered with a refusal and a reason, and counted
        refused = 0
        for payload, label in fz.command_cases():
            replies = [schema.decode(r, schema.CommandReply) for r in query(s, f"trackjam/{team.mission}/cmd/1", payload)]
            assert len(replies) == 1 and not replies[0].accepted and replies[0].reason, (label, replies)
            refused += 1
        want_companion += refused
        team.wait(lambda: team.status[1].zenoh_rejected >= base_z + want_companion, 60, "the companion's drop count")
        time.sleep(1.5)  # two more status periods: the count must not run past the number sent
        got_z = team.status[1].zenoh_rejected - base_z
        assert got_z == want_companion

        # MAVLink at the companion's autopilot link, one counter at a time
        relay = team.relays[1]
        mav_c = fz.mavlink_to_companion(rng, 1)
        expect_m = 0
        for kind in ("bad_crc", "wrong_source", "bad_values"):
            for d in mav_c[kind]:
                relay.inject_to_companion(d)
            expect_m += len(mav_c[kind])
            team.wait(lambda: team.status[1].mavlink_rejected - base_m >= expect_m, 30, f"companion {kind} count")
        time.sleep(1.0)
        assert team.status[1].mavlink_rejected - base_m == expect_m
        # pymavlink: one BAD_DATA per run of garbage without a start marker. Two garbage datagrams the reader
        # finds buffered together form one run, so each is sent after the previous one was counted
        for d in mav_c["bad_data"]:
            relay.inject_to_companion(d)
            expect_m += 1
            try:
                team.wait(lambda: team.status[1].mavlink_rejected - base_m >= expect_m, 30, "companion garbage count")
            except AssertionError:
                raise AssertionError(f"garbage: companion counted {team.status[1].mavlink_rejected - base_m} of "
                                     f"{expect_m} ({team.status[1]})") from None
        time.sleep(1.0)
        got_m = team.status[1].mavlink_rejected - base_m
        assert got_m == expect_m

        # MAVLink at the bridge's vehicle endpoint
        mav_b = fz.mavlink_to_bridge(rng, 1)
        for frames in mav_b.values():
            for d in frames:
                relay.inject_to_bridge(d)
        step1 = team.step()
        team.wait(lambda: team.step() >= step1 + 5, 120, "5 more steps after the fuzz")
        assert team.alive()
        with relay.tap.lock:
            speeds = [float(np.max(np.abs(v))) for _, v in relay.tap.setpoints]  # the limit is per axis (paper)
        assert speeds and max(speeds) <= V_MAX + 1e-4 and all(np.isfinite(speeds))
        team.stop_bridge()
        mav_rej, zen_rej = bridge_counts(team)
        log_text = team.parts["companion1"].log_path.read_text()
        bridge_log = team.parts["bridge"].log_path.read_text()
    assert sum(zen_rej.values()) == want_bridge, zen_rej
    assert mav_rej.get("bad_frame", 0) == len(mav_b["bad_frame"])
    assert mav_rej.get("wrong_target", 0) == len(mav_b["wrong_target"])
    assert mav_rej.get("bad_setpoint_value", 0) == len(mav_b["bad_setpoint_value"])
    assert mav_rej.get("garbage_bytes", 0) == sum(len(d) for d in mav_b["garbage_bytes"])
    drops = [ln.split("dropped message on ", 1)[1][:160] for ln in log_text.splitlines() if "dropped message on" in ln]
    logged = len(drops) - base_log
    assert logged == want_companion, (logged, want_companion, drops)
    assert bridge_log.count("dropped message on") == want_bridge
    sent_z = len(cases) + len(first) + len(replays) + refused
    print(f"\nFIGURE fuzz: Zenoh sent {sent_z} (valid {len(first)}), rejected companion {got_z}/{want_companion} "
          f"bridge {sum(zen_rej.values())}/{want_bridge}, logged {logged}; MAVLink to companion "
          f"{sum(map(len, mav_c.values()))} datagrams -> {got_m} rejections counted; MAVLink to bridge "
          f"{sum(map(len, mav_b.values()))} datagrams -> {dict(mav_rej)}; setpoints on the wire {len(speeds)}, "
          f"max |v_axis| {max(speeds):.2f} m/s (limit {V_MAX}); steps {step0} -> {team.step()}, crashes 0")
