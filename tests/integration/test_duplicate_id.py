"""One agent id, one drone (issue 16.3), with two real companion processes under the shipped secure defaults.

A secure lock-step team of two flies; a second companion with agent_id 2 (the team's genuine
agent-2 certificate, its own listen port, as a misconfigured second drone would have) starts.
It must find agent 2's liveliness token before declaring its own, refuse to run (exit code
EXIT_DUPLICATE_ID, one line on stderr naming the reason) without ever opening its autopilot link,
and both sides must raise an event; the running agent 2 keeps tracking.
"""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from companion.service import EXIT_DUPLICATE_ID
from tests.integration.team import ROOT, running_team, scenario_text


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_second_node_with_a_live_agent_id_refuses_and_both_raise_an_event(tmp_path: Path) -> None:
    text = scenario_text("dupid", 2, 22100, 29100, insecure=False)
    with running_team(tmp_path, text) as team:
        team.wait(lambda: len(team.status) == 2 and all(s.mode == "tracking" for s in team.status.values())
                  and team.step() >= 3, 150, "both tracking over mTLS")
        cfg = team.plan.agent_files[2].read_text()
        dup_cfg = tmp_path / "agent2_duplicate.toml"
        dup_cfg.write_text(cfg.replace('listen = ["tls/127.0.0.1:22102"]', 'listen = ["tls/127.0.0.1:22112"]')
                           .replace('mavlink_url = "udpin:127.0.0.1:29101"', 'mavlink_url = "udpin:127.0.0.1:29111"')
                           .replace(f'log_dir = "{team.plan.out_dir / "logs"}"', f'log_dir = "{tmp_path / "duplog"}"'))
        assert dup_cfg.read_text() != cfg
        t0 = time.monotonic()
        out = subprocess.run([sys.executable, "-m", "companion.cli.main", "companion", "--config", str(dup_cfg)],
                             capture_output=True, text=True, cwd=ROOT, timeout=120,
                             env=dict(os.environ, PYTHONUNBUFFERED="1"))
        took = time.monotonic() - t0
        step_then = team.step()
        team.wait(lambda: team.event_since(t0, "duplicate agent id: another session") is not None, 20,
                  "agent 2's duplicate-id event")
        team.wait(lambda: team.step() >= step_then + 3, 60, "three more steps")
        newcomer_event = team.event_since(t0, "refuses to run")
        holder_event = team.event_since(t0, "duplicate agent id: another session")
        modes = {i: s.mode for i, s in team.status.items()}
        armed = team.status[2].armed
        holder_steps = [st for st, _ in team.done.get(2, []) if st > step_then]
    lines = [ln for ln in out.stderr.splitlines() if ln.startswith("trackjam companion:")]
    assert out.returncode == EXIT_DUPLICATE_ID, out.stderr[-3000:]
    assert len(lines) == 1 and "agent id 2 is already live" in lines[0], out.stderr[-3000:]
    assert "Traceback" not in out.stderr
    assert not (tmp_path / "duplog").exists()  # refused before the autopilot link and the log
    assert newcomer_event is not None and newcomer_event.sender == "2" and newcomer_event.severity == "critical"
    assert holder_event is not None and holder_event.sender == "2"
    assert armed and modes[2] != "landing" and len(holder_steps) >= 2  # the genuine agent 2 flies on
    print(f"\nFIGURE duplicate id: newcomer agent 2 refused in {took:.1f} s, exit {out.returncode}: {lines[0]}; "
          f"holder event: {holder_event.text[:120]}; team modes after: {modes}")
