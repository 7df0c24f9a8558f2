"""A companion flies through a serial link: the bridge's vehicle on a pseudo-terminal, lock-step, real processes."""
from __future__ import annotations

import queue
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from companion import schema
from companion.zenoh_io import open_session
from tests.deploy.lean import lean_env
from tests.mavlink_helpers import write_scenario

ROOT = Path(__file__).resolve().parents[2]
ZENOH_BRIDGE, ZENOH_AGENT = 19100, 19101
MISSION = "ptyfly"


def pty_scenario(tmp: Path, mission: str, zport: int, mav_port: int, steps: int, pty_dir: Path | None) -> Path:
    """One PX4 agent hovering 6 m from the target's start; its API link on a pty when pty_dir is given."""
    extra = ('\n[bridge.lockstep]\nwait_for_companions = 1\ndeadline_s = 5.0\n'
             '\n[planner]\nbackend = "bnb"\nhorizon = 5\n\n[estimation]\nparticles = 300\n')
    path = Path(write_scenario(tmp / f"{mission}.toml", [(1, "px4", (101.0, 95.0, 30.0))], mav_port, None, extra,
                               zenoh_port=zport, mission=mission, airborne=(1,),
                               mission_extra=f"start_s = 3.0\nduration_steps = {steps}"))
    text = path.read_text()
    if pty_dir is not None:
        text = text.replace("airborne = true\n", 'airborne = true\nmavlink = "pty"\n', 1)
        text = text.replace("gcs_port = 0\n", f'gcs_port = 0\npty_link_dir = "{pty_dir}"\n', 1)
    path.write_text(text)
    return path


def agent_config(tmp: Path, scenario: Path, url: str, listen: int, connect: int) -> Path:
    cfg = tmp / "agent1.toml"
    cfg.write_text(f'agent_id = 1\nmission_file = "{scenario}"\nmavlink_url = "{url}"\nclock = "sim"\n'
                   f'log_dir = "{tmp / "logs"}"\nper_solve_budget_s = 0.5\ninsecure = true\n'
                   f'[zenoh]\nlisten = ["tcp/127.0.0.1:{listen}"]\nconnect = ["tcp/127.0.0.1:{connect}"]\n')
    return cfg


def wait_for_path(p: Path, proc: subprocess.Popen[bytes], timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not p.exists():
        if proc.poll() is not None:
            raise AssertionError(f"bridge exited early: {proc.communicate()[0].decode()[-2000:]}")
        if time.monotonic() > deadline:
            raise AssertionError(f"{p} never appeared")
        time.sleep(0.1)


@pytest.mark.slow
def test_companion_engages_and_tracks_through_a_pty(tmp_path: Path) -> None:
    pty_dir = tmp_path / "pty"
    sc = pty_scenario(tmp_path, MISSION, ZENOH_BRIDGE, 26100, 14, pty_dir)
    bridge = subprocess.Popen([sys.executable, "-m", "companion.cli.main", "--log-level", "INFO", "bridge", str(sc)],
                              cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    comp = None
    session = None
    truth: queue.Queue[schema.SimTruth] = queue.Queue()
    try:
        wait_for_path(pty_dir / "agent1", bridge)
        session = open_session([], [f"tcp/127.0.0.1:{ZENOH_BRIDGE}"])
        session.declare_subscriber(f"trackjam/{MISSION}/sim/truth/state",
                                   lambda s: truth.put(schema.decode(s.payload.to_bytes(), schema.SimTruth)))
        cfg = agent_config(tmp_path, sc, f"{pty_dir / 'agent1'}:921600", ZENOH_AGENT, ZENOH_BRIDGE)
        # the companion (and its spawned solver worker) runs as on the lean install: other extras blocked
        comp = subprocess.Popen([sys.executable, "-m", "companion.cli.main", "--log-level", "INFO", "companion",
                                 "--config", str(cfg)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                env=lean_env(tmp_path / "blocked.log"))
        out, _ = bridge.communicate(timeout=240)
        text = out.decode()
    finally:
        if session is not None:
            session.close()
        for p in (bridge, comp):
            if p is not None and p.poll() is None:
                p.terminate()
                try:
                    p.wait(20)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
    comp_out = comp.communicate()[0].decode() if comp is not None else ""
    assert bridge.returncode == 0, text[-3000:]
    m = re.search(r"agent 1 MAVLink on (/dev/pts/\d+)", text)
    assert m, text[-2000:]
    # the vehicle got the companion's setpoints over the pty
    m = re.search(r"agent 1 pty link: (\d+) bytes in, (\d+) out, (\d+) frames, (\d+) setpoints", text)
    assert m, text[-2000:]
    # one per planned step at least (the companion sends the new plan's setpoint before step_done) plus the
    # 20 Hz stream of wall time; lock-step runs far faster than real time (14 steps in under 1 s here)
    assert int(m.group(4)) >= 10, text[-1500:]
    # lock-step steps completed by the companion, with plans
    log = (tmp_path / "logs" / "agent1.jsonl").read_text().splitlines()
    import json

    recs = [json.loads(line) for line in log]
    planned = [r for r in recs if "solve_s" in r]
    assert len(planned) >= 6, recs[-3:]
    assert all(r["status"] in ("optimal", "time_limit", "shifted") for r in planned), [r["status"] for r in planned]
    # the vehicle flew in OFFBOARD for the tracking steps (PX4 drops out within 1 s without setpoints)
    seen = []
    while not truth.empty():
        seen.append(truth.get())
    seen.sort(key=lambda t: t.step)
    offboard = [t.step for t in seen if t.agents[0].mode == "OFFBOARD"]
    assert len(offboard) >= 8, str([(t.step, t.agents[0].mode) for t in seen])
    tail = [t for t in seen if t.step >= offboard[0]]
    assert all(t.agents[0].mode == "OFFBOARD" for t in tail), str([(t.step, t.agents[0].mode) for t in tail]) + text[-3000:]
    assert "Traceback" not in comp_out, comp_out[-3000:]
    assert not (tmp_path / "blocked.log").exists(), (tmp_path / "blocked.log").read_text()
