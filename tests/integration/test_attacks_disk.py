"""Disk full never kills flight (issue 16.6), with real processes under the shipped secure defaults.

Agent 1's step log is pointed at /dev/full (every write fails with ENOSPC, as on a full disk).
The companion must keep flying: steps go on, the mode stays tracking, the failures are counted
in Status.log_write_errors and reported by exactly one event.
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest

from tests.integration.team import running_team, scenario_text


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_companion_whose_log_disk_is_full_keeps_flying(tmp_path: Path) -> None:
    full = tmp_path / "full_logs"
    full.mkdir()
    os.symlink("/dev/full", full / "agent1.jsonl")

    def edit(aid: int, text: str) -> str:
        if aid != 1:
            return text
        lines = [f'log_dir = "{full}"' if ln.startswith("log_dir = ") else ln for ln in text.splitlines()]
        return "\n".join(lines) + "\n"

    with running_team(tmp_path, scenario_text("diskfull", 2, 22500, 29500, insecure=False), agent_edit=edit) as team:
        team.wait(lambda: 1 in team.status and team.status[1].log_write_errors >= 3 and team.step() >= 8, 200,
                  "agent 1 flying with failing log writes")
        # its own step count (its status, sent at its own rate, may lag the bridge's clock by a step)
        team.wait(lambda: team.status[1].mode == "tracking" and team.status[1].log_write_errors >= 5
                  and (team.status[1].last_step or 0) + 1 >= 8, 120, "agent 1 tracking on, 8 steps done")
        st = team.status[1]
        events = [e for _, e in team.events if e.sender == "1" and e.text.startswith("log write failed")]
        # the agent's own count (its status), not the step_done messages this test's late-joining observer saw
        steps_done = 0 if st.last_step is None else st.last_step + 1
        alive = team.parts["companion1"].alive()
    assert alive and st.mode == "tracking" and steps_done >= 8
    assert len(events) == 1 and "No space left on device" in events[0].text, events
    print(f"\nFIGURE disk full: agent 1 log on /dev/full: {st.log_write_errors} failed writes counted, "
          f"{len(events)} event ({events[0].text}); {steps_done} steps done, mode {st.mode}")
