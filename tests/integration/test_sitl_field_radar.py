"""SITL through the field path: each drone's radar emulated in its own frame (mounting, the vehicle's tilt),
sent as SAPIENT over TCP to its companion, which undoes mounting, attitude and latency itself."""
from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_fig4_flies_on_the_field_radar_path(tmp_path: Path) -> None:
    text = (ROOT / "config/scenarios/paper_fig4.toml").read_text().replace('mission = "paper_fig4"', 'mission = "field"')
    text = text.replace("duration_steps = 20", "duration_steps = 12")
    sc = tmp_path / "field.toml"
    sc.write_text(text + '\n[sitl]\nradar_path = "sapient"\nradar_port_base = 25600\nzenoh_port_base = 25447\n'
                         'mavlink_port_base = 25540\ngcs_port = 0\nwarmup_s = 4.0\n')
    run = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "companion.cli.main", "sitl", str(sc), "--out", str(run),
                           "--timeout", "300"], capture_output=True, text=True, cwd=ROOT, timeout=360)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    report = json.loads((run / "report.json").read_text())
    s = report["summary"]
    truth_detections = sum(sum(row) for row in report["per_step"]["detections"])  # target inside R, from the truth
    verdicts: Counter[str] = Counter()
    tilted = 0
    for f in sorted((run / "logs").glob("agent*.jsonl")):
        for line in f.read_text().splitlines():
            r = json.loads(line)
            verdicts[r.get("radar", "-")] += 1
    # the companions took their radar from SAPIENT scans (not the simulator's world-frame reading): a return
    # for (nearly) every time the target was inside an agent's R, explicit empty scans otherwise
    assert verdicts["detected"] >= 0.8 * truth_detections and verdicts["empty"] > 0, (verdicts, truth_detections)
    # and tracked with it: the paper's Fig. 4 is a close pursuit; a frame or latency error shows as metres.
    # Detections per step vary from run to run (the solvers' budgets run on the wall clock: 1.25-2.6 seen here),
    # so they are asked only to show a pursuit that caught the target; the tracking error judges the transform
    assert s["mean_detections_per_step"] >= 1.0, s
    assert s["mean_tracking_error_after_interception_m"] <= 5.0, s
    # the vehicles tilted as they flew (the transform had attitude to undo), read back from a vehicle's tlog
    from pymavlink import mavutil

    tlog = next((run / "tlogs").glob("*1*.tlog"))
    m = mavutil.mavlink_connection(str(tlog))
    while (msg := m.recv_match(type="ATTITUDE")) is not None:
        tilted += abs(msg.roll) > 0.02 or abs(msg.pitch) > 0.02
    assert tilted >= 10
