"""A P3 solve that hits its time limit (issue 7, "Faults"): the incumbent or the shifted previous plan
is flown and the setpoint stream has no gap.

Lock-step team of 2 with `planner.time_limit_s` far below what branch-and-bound needs, so most
solves stop at the limit: with an incumbent (status `time_limit`) or without one (the previous
plan shifted, `shifted`). Every step still publishes a plan, and the setpoint stream on the wire
(relays on the API links) has no gap of a solve's length: 99 % of the intervals under 250 ms and
none over 500 ms (nominal 50 ms at 20 Hz; a stream that waited on the solver would show gaps of a
whole step, 0.2-2.5 s here). The bounds are loose because on this shared 2-core machine (load 5-9)
the OS deschedules the companion, and the relay in the test process, for a few ticks whatever the
solver does; the figures printed are the measured p99 and max.
"""
from __future__ import annotations

import json
import time
from collections import Counter

import numpy as np
import pytest

from tests.integration.team import running_team, scenario_text

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]
ZENOH_BASE, MAV_BASE = 20300, 27400
P99_GAP_S, MAX_GAP_S = 0.250, 0.500


def test_time_limited_solves_fly_incumbent_or_shifted_plan_without_setpoint_gaps(tmp_path):
    # the wall-time stream, as in the field: with the substep exchange (the default) a lock-step companion streams at
    # the bridge's substeps only (`Flight.exchanging`), and simulated time stands while the team plans
    text = scenario_text("tlimit", 2, ZENOH_BASE, MAV_BASE, planner_extra="time_limit_s = 0.0003",
                         sitl_extra="\n[bridge.lockstep]\nexchange_setpoints = false")
    with running_team(tmp_path, text, relay=True) as team:
        team.wait(lambda: len(team.status) == 2 and all(s.mode == "tracking" for s in team.status.values())
                  and team.step() >= 3, 120, "both tracking")
        t0, step0 = time.monotonic(), team.step()
        team.wait(lambda: team.step() >= step0 + 15, 180, "15 steps")
        t1 = time.monotonic()
        all_gaps = {aid: r.tap.gaps_s(t0, t1) for aid, r in team.relays.items()}
        gaps = {aid: max(g) for aid, g in all_gaps.items()}
        p99 = {aid: float(np.percentile(g, 99)) for aid, g in all_gaps.items()}
        assert team.alive()
    statuses: Counter[str] = Counter()
    steps = 0
    for aid in (1, 2):
        for line in (team.plan.out_dir / "logs" / f"agent{aid}.jsonl").read_text().splitlines():
            rec = json.loads(line)
            if rec["step"] >= step0:
                statuses[rec["status"]] += 1
                steps += 1
    assert statuses["time_limit"] + statuses["shifted"] >= steps // 2, statuses  # the limit really bit
    assert statuses["hold"] == 0, statuses  # never left without a plan
    assert max(p99.values()) < P99_GAP_S and max(gaps.values()) < MAX_GAP_S, (p99, gaps)
    print(f"\nFIGURE solver time limit: {steps} agent-steps, plan status {dict(statuses)}; setpoint gaps on the "
          f"wire p99/max " + ", ".join(f"agent {a} {p99[a] * 1000:.0f}/{gaps[a] * 1000:.0f} ms" for a in gaps)
          + f" (bounds {P99_GAP_S * 1000:.0f}/{MAX_GAP_S * 1000:.0f} ms)")
