"""Lock-step SITL with real processes: bridge, recorder and companions over real UDP MAVLink and Zenoh."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sim_bridge.recorder import read_messages
from sim_bridge.sitl.cli import build_all

ROOT = Path(__file__).resolve().parents[2]


def _scenario(tmp: Path, name: str, steps: int, port_base: int, mav_base: int, extra: str = "") -> Path:
    text = (ROOT / "config/scenarios/demo.toml").read_text()
    text = text.replace('mission = "demo"', f'mission = "{name}"').replace("duration_steps = 25", f"duration_steps = {steps}")
    text = text.replace("warmup_s = 6.0", f"warmup_s = 5.0\nzenoh_port_base = {port_base}\nmavlink_port_base = {mav_base}\ngcs_port = 0\n{extra}")
    p = tmp / f"{name}.toml"
    p.write_text(text)
    return p


def _no_orphans(run_dir: Path) -> list[str]:
    out = subprocess.run(["pgrep", "-af", str(run_dir)], capture_output=True, text=True).stdout
    return [l for l in out.splitlines() if "pgrep" not in l]


@pytest.mark.slow
def test_short_sitl_run_tracks_and_report_rebuilds(tmp_path):
    sc = _scenario(tmp_path, "ci_short", steps=12, port_base=17447, mav_base=24540, extra="console_port = 18520")
    run = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "companion.cli.main", "sitl", str(sc), "--out", str(run),
                           "--timeout", "400", "--console"], capture_output=True, text=True, cwd=ROOT, timeout=450)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "report:" in proc.stdout
    assert "console: http://127.0.0.1:18520/" in proc.stderr  # --console: one more part, stopped with the rest
    assert "console at http://127.0.0.1:18520/" in (run / "logs" / "console.log").read_text()
    report = json.loads((run / "report.json").read_text())
    s, ps = report["summary"], report["per_step"]
    assert s["agents"] == 3
    # the run ends at the duration or when the target's fail-safe (5 s jammed) has put it down
    assert s["steps"] == 12 or (s["target_landed_step"] is not None and s["steps"] >= 5), s
    # one step count: the progress lines, the report and the bridge's clock (5 warm-up steps) agree
    lines = [l for l in proc.stderr.splitlines() if l.startswith("step ")]
    assert [int(l.split()[1].split("/")[0]) for l in lines] == list(range(s["steps"])), lines
    assert f"bridge: {5 + s['steps']} steps" in (run / "logs" / "bridge.log").read_text()
    # the setpoint stream inside each step: every companion answered each of the bridge's 9 substeps of every step
    # it ran (logged with the next step, as they come after the step's step_done)
    for aid in (1, 2, 3):
        recs = [json.loads(line) for line in (run / "logs" / f"agent{aid}.jsonl").read_text().splitlines()]
        subs = [r["substeps"] for r in recs if "substeps" in r]
        # (the first record also counts the warm-up steps answered before the companion's first step record)
        assert len(subs) >= s["steps"] - 1 and subs[0] % 9 == 0 and set(subs[1:]) <= {9}, subs
        # ... and those substeps (with the adoption of each plan) are the whole stream: nothing is sent while
        # simulated time stands (`Flight.exchanging`), so a step carries its 9 substeps' setpoints and one or two more
        sent = [(r["substeps"], r["setpoints"]) for r in recs[1:] if "substeps" in r and "setpoints" in r]
        assert sent and all(n <= k + 2 for k, n in sent), sent
    assert proc.stderr.splitlines()[-1].startswith("end: "), proc.stderr[-500:]
    # counts within their definitional bounds
    assert 0 <= s["mean_detections_per_step"] <= 3 and 0 <= s["mean_interference_per_step"] <= 6
    assert all(set(r) <= {0, 1} and len(r) == 3 for r in ps["detections"])
    assert all(sorted(map(tuple, r)) == sorted((b, a) for a, b in r) for r in ps["interference_pairs"])
    # the team finds the target and keeps it: agent 3 starts 15.8 m from it (inside R), so it is detected at
    # once; the bounds are behaviour, not one run's numbers (the SITL loop adds autopilot lag and engagement)
    assert s["first_detection_step"] is not None and s["first_detection_step"] <= 4, s
    assert s["steps_with_detection"] >= 0.5 * s["steps"], s
    assert s["mean_tracking_error_after_interception_m"] <= 12.0, s  # R = 20 m: well inside the sensing range
    html = (run / "report.html").read_text()
    assert "SITL lock-step" in html and "None" not in html and "Timeline" in html
    for name in ("report.html", "top_down.png", "trajectories_3d.png", "events.png", "top_down.svg"):
        assert (run / name).stat().st_size > 1000
    # each vehicle's MAVLink traffic, both directions, in a .tlog that pymavlink reads back
    from pymavlink import mavutil

    for aid in (1, 2, 3):
        tlog = mavutil.mavlink_connection(str(run / "tlogs" / f"vehicle{aid}.tlog"))
        seen: dict[tuple[str, int], int] = {}
        while (m := tlog.recv_match()) is not None:
            seen[(m.get_type(), m.get_srcComponent())] = seen.get((m.get_type(), m.get_srcComponent()), 0) + 1
        assert seen.get(("HEARTBEAT", 191), 0) >= 1, seen  # the companion's own 1 Hz heartbeat (short wall time)
        # at least one per planned step (sent before step_done) plus the 20 Hz stream of wall time, which lock-step
        # outruns (a whole short run takes 1-3 s of wall time)
        assert seen.get(("SET_POSITION_TARGET_LOCAL_NED", 191), 0) >= 10, seen
        assert seen.get(("GLOBAL_POSITION_INT", 1), 0) >= 5, seen
    # the recording alone rebuilds the same report
    first = (run / "report.json").read_text()
    again = tmp_path / "again"
    again.mkdir()
    build_all(run / "recording.mcap", again)
    assert json.loads((again / "report.json").read_text())["summary"] | {"meta": None} == json.loads(first)["summary"] | {"meta": None}
    assert not _no_orphans(run)


@pytest.mark.slow
def test_sitl_flies_fig4_close_to_the_in_process_run_on_the_same_seed(tmp_path):
    """Fig. 4 to completion through both autopilot flavours, against the paper-exact in-process loop (same seed).

    SITL adds what the in-process loop has not: autopilot velocity tracking lag, MAVLink
    quantisation, and engagement, and lock-step SITL is not bit-reproducible (the setpoint
    stream runs on the wall clock), so two SITL runs of one seed differ. Measured on this scenario:
    2026-12-13 (before the plan tracker), in process 2.30 detections/step, 0 interference, 1.6 m;
    SITL (7 runs) 1.33-2.57 detections/step, 0-0.86 polytope interference (0.29-1.71 with the true
    sphere: pairs 16-20 m apart count, each pair twice), 1.4-3.1 m. 2026-12-18 (with the tracker, 2
    runs): in process 2.10, 0 polytope, 1.6 m; SITL 2.43-2.70 detections/step, 0.95-1.6 polytope
    interference (1.8-2.2 sphere), 1.2-1.7 m: the vehicles' lag puts agents inside each other's planned
    keep-out more often. 2026-12-24 (airframe envelope, substep exchange, tracker on; ten seeds of the
    shipped file, all PX4): SITL - in process detections +0.00 +- 0.04, tracking error -15 %, interference
    +0.07 +- 0.37 per step. The bounds take the whole measured spread and no more: detections and
    tracking must stay near the in-process run, and interference well below the 6 ordered pairs a step
    that agents sitting together would give.
    """
    text = (ROOT / "config/scenarios/paper_fig4.toml").read_text().replace('mission = "paper_fig4"', 'mission = "ci_fig4"')
    text = text.replace('agent_goal = "target_prediction"', 'agent_goal = "target_prediction"\nbackend = "bnb"')
    text = text.replace("id = 2\n", 'id = 2\nflavour = "ardupilot"\n')
    text += '\n[sitl]\nwarmup_s = 5.0\nzenoh_port_base = 22300\nmavlink_port_base = 22400\ngcs_port = 0\n'
    sc = tmp_path / "fig4.toml"
    sc.write_text(text)
    exp = subprocess.run([sys.executable, "-m", "companion.cli.main", "experiment", str(sc), "--out", str(tmp_path / "inproc")],
                         capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert exp.returncode == 0, exp.stderr[-3000:]
    sitl = subprocess.run([sys.executable, "-m", "companion.cli.main", "sitl", str(sc), "--out", str(tmp_path / "sitl"),
                           "--timeout", "300"], capture_output=True, text=True, cwd=ROOT, timeout=360)
    assert sitl.returncode == 0, sitl.stdout[-3000:] + sitl.stderr[-3000:]
    a = json.loads((tmp_path / "inproc" / "report.json").read_text())["summary"]
    b = json.loads((tmp_path / "sitl" / "report.json").read_text())["summary"]
    print(f"fig4 in-process vs SITL: detections/step {a['mean_detections_per_step']:.2f} vs {b['mean_detections_per_step']:.2f}, "
          f"interference {a['mean_interference_per_step']:.2f} vs {b['mean_interference_per_step']:.2f}, "
          f"error {a['mean_tracking_error_m']:.2f} vs {b['mean_tracking_error_m']:.2f} m, "
          f"SITL plan following {b['plan_follow_error_m']['all']}")
    assert b["steps"] >= a["steps"]  # flown to completion
    assert b["first_detection_step"] is not None and b["first_detection_step"] <= a["first_detection_step"] + 3
    assert b["mean_detections_per_step"] >= 0.4 * a["mean_detections_per_step"]
    assert b["steps_with_detection"] >= 0.5 * a["steps_with_detection"]
    assert b["polytope"]["mean_interference_per_step"] <= a["polytope"]["mean_interference_per_step"] + 2.0
    assert b["mean_interference_per_step"] <= a["mean_interference_per_step"] + 2.5
    assert b["mean_tracking_error_after_interception_m"] <= a["mean_tracking_error_after_interception_m"] + 6.0
    # the plan tracker flies the plans (2026-12-24, ten seeds: p50 0.009-0.013 m; holding v_{t+1}: 0.54-0.65 m)
    follow = b["plan_follow_error_m"]["all"]
    assert follow["n"] >= 2 * b["steps"] and follow["p50"] <= 0.2, follow


@pytest.mark.slow
def test_realtime_sitl_meets_its_deadlines_and_tracks(tmp_path):
    """Real-time mode: the bridge does not wait, so every step must fit in Δt (late peers are fused without)."""
    sc = _scenario(tmp_path, "ci_rt", steps=12, port_base=22100, mav_base=22200)
    run = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "companion.cli.main", "sitl", str(sc), "--out", str(run), "--realtime",
                           "--timeout", "200"], capture_output=True, text=True, cwd=ROOT, timeout=260)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    s = json.loads((run / "report.json").read_text())["summary"]
    assert s["steps"] >= 12 or (s["target_landed_step"] is not None and s["steps"] >= 5), s
    assert s["first_detection_step"] is not None and s["mean_detections_per_step"] >= 0.5, s
    assert s["solve_ms"]["median"] is not None  # plans are matched to the bridge's steps
    durations, steps_by_agent = [], {}
    for aid in (1, 2, 3):
        rows = [json.loads(l) for l in (run / "logs" / f"agent{aid}.jsonl").read_text().splitlines()]
        rows = [r for r in rows if "solve_s" in r]  # tracking steps (not the pre-start hold)
        steps_by_agent[aid] = [r["step"] for r in rows]
        durations += [r["duration_s"] for r in rows]
    dt = 1.0
    on_time = sum(d <= dt for d in durations) / len(durations)
    print(f"real-time SITL: {len(durations)} agent-steps, {on_time:.1%} within dt, max {max(durations):.3f} s")
    assert on_time >= 0.9, durations
    # the team stays in step: every agent planned (almost) every step of the bridge
    common = set.intersection(*(set(v) for v in steps_by_agent.values()))
    assert len(common) >= 0.8 * max(len(v) for v in steps_by_agent.values()), steps_by_agent


@pytest.mark.slow
@pytest.mark.skipif(os.geteuid() != 0, reason="network namespaces need root (CI runs as root)")
def test_many_hosts_layout_runs_each_companion_in_its_own_network_namespace(tmp_path):
    """[sitl] netns = true: companions reach the bridge and each other only over veth pairs, never loopback."""
    from sim_bridge.sitl.netns import NetnsLayout

    sc = _scenario(tmp_path, "ci_ns", steps=8, port_base=22700, mav_base=22800,
                   extra='netns = true\nnetns_subnet = "10.77.3"')
    run = tmp_path / "run"
    layout = NetnsLayout.for_run(str(run.resolve()), "10.77.3", [1, 2, 3])
    proc = subprocess.Popen([sys.executable, "-m", "companion.cli.main", "sitl", str(sc), "--out", str(run),
                             "--timeout", "200"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                            start_new_session=True)
    try:
        in_ns: dict[int, list[str]] = {}
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None and len(in_ns) < 3:
            time.sleep(0.5)
            for aid in (1, 2, 3):
                pids = subprocess.run(["ip", "netns", "pids", layout.namespace(aid)], capture_output=True,
                                      text=True).stdout.split()
                cmdlines = [Path(f"/proc/{p}/cmdline").read_bytes().replace(b"\0", b" ").decode()
                            for p in pids if Path(f"/proc/{p}/cmdline").exists()]
                if any(f"agent{aid}.toml" in c for c in cmdlines):
                    in_ns[aid] = cmdlines
        out, err = proc.communicate(timeout=200)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert sorted(in_ns) == [1, 2, 3], in_ns  # each companion ran inside its own namespace
    assert proc.returncode == 0, out[-2000:] + err[-2000:]
    cfg = (run / "agents" / "agent2.toml").read_text()
    # Zenoh over TLS by default (tcp/ with --insecure): either way on the namespace's own address
    assert "udpin:10.77.3.12:" in cfg and ("tls/10.77.3.12:" in cfg or "tcp/10.77.3.12:" in cfg) and "127.0.0.1" not in cfg
    s = json.loads((run / "report.json").read_text())["summary"]
    # what this test is for is the layout (tracking quality is the other tests'): the team ran and saw the target
    assert s["steps"] >= 5 and s["first_detection_step"] is not None, s
    # everything the layout made is gone
    assert not [l for l in subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.splitlines()
                if f"tj-{layout.tag}-" in l]
    assert layout.bridge_dev not in subprocess.run(["ip", "link"], capture_output=True, text=True).stdout


@pytest.mark.slow
def test_killing_a_companion_ends_the_run_cleanly(tmp_path):
    sc = _scenario(tmp_path, "ci_kill", steps=40, port_base=17647, mav_base=24740)
    sc.write_text(sc.read_text().replace("failsafe_jammed_steps = 5\n", ""))  # the run must not end on its own
    run = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "companion.cli.main", "sitl", str(sc), "--out", str(run)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, start_new_session=True)
    try:
        deadline = time.monotonic() + 200
        victim = None
        while time.monotonic() < deadline and victim is None:
            time.sleep(1.0)
            log = run / "logs" / "agent2.jsonl"
            if log.exists() and len(log.read_text().splitlines()) >= 3:
                pids = subprocess.run(["pgrep", "-f", f"{run}/agents/agent2.toml"], capture_output=True, text=True).stdout.split()
                victim = int(pids[0]) if pids else None
        assert victim is not None, "companion 2 never got going"
        os.kill(victim, signal.SIGKILL)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 1
    assert "companion2 was killed by SIGKILL" in out, out[-2000:]
    assert "the run did not complete" in out and (run / "report.html").exists()  # the report from what was recorded
    msgs = list(read_messages(run / "recording.mcap"))
    assert len(msgs) > 50  # the partial recording is readable
    assert not _no_orphans(run)


@pytest.mark.slow
def test_land_on_cmd_all_lands_every_vehicle_and_ctrl_c_cleans_up(tmp_path):
    from companion import schema
    from companion.zenoh_io import open_session

    # long enough that the run cannot reach its duration before every vehicle is down
    sc = _scenario(tmp_path, "ci_land", steps=300, port_base=17847, mav_base=24940)
    text = sc.read_text().replace("failsafe_jammed_steps = 5\n", "")
    sc.write_text(text)
    run = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "companion.cli.main", "sitl", str(sc), "--out", str(run), "--insecure"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, start_new_session=True)
    # a console connects to the team's endpoints, not only to the bridge: a peer without a listen
    # endpoint of its own cannot count on being reached through gossip
    session = open_session([], [f"tcp/127.0.0.1:{17847 + i}" for i in range(4)])
    modes: dict[int, tuple[str, float]] = {}

    def on_truth(sample):
        try:
            m = schema.decode(sample.payload.to_bytes(), schema.SimTruth)
        except schema.SchemaError:
            return
        for a in m.agents:
            modes[a.agent_id] = (a.mode, a.state_enu[2])

    sub = session.declare_subscriber("trackjam/ci_land/sim/truth/state", on_truth)
    try:
        deadline = time.monotonic() + 200
        while time.monotonic() < deadline:
            time.sleep(1.0)
            log = run / "logs" / "agent3.jsonl"
            if log.exists() and len(log.read_text().splitlines()) >= 8:  # past the warm-up, tracking
                break
        # an operator console sends once it sees every agent's liveliness token (a direct link to it),
        # and re-sends the same request id until every live agent has answered (answers are idempotent)
        members: set[str] = set()
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and len(members) < 3:
            members = {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in
                       session.liveliness().get(schema.keys.alive_all("ci_land"), timeout=2.0) if r.ok is not None}
            if len(members) < 3:
                time.sleep(0.5)
        assert len(members) == 3, members
        cmd = schema.Command(sender="gcs", time_pertaining=0.0, time_sent=0.0, request_id="land-all-1", command="land")
        from companion.zenoh_io import query

        got: dict[int, schema.CommandReply] = {}
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and len(got) < 3:
            for raw in query(session, "trackjam/ci_land/cmd/all", schema.encode(cmd)):
                r = schema.decode(raw, schema.CommandReply)
                got[int(r.sender)] = r
        assert sorted(got) == [1, 2, 3], (got, (run / "logs" / "agent3.jsonl").read_text()[-2000:])
        assert all(r.accepted and r.request_id == "land-all-1" for r in got.values())
        deadline = time.monotonic() + 150
        while time.monotonic() < deadline:
            time.sleep(1.0)
            if len(modes) == 3 and all(z < 0.5 for _, z in modes.values()):
                break
        assert len(modes) == 3 and all(z < 0.5 for _, z in modes.values()), modes
        assert all(m in ("LAND", "HOLD", "RTL") or "LAND" in m for m, _ in modes.values()), modes
        os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C
        t_int = time.monotonic()
        # the parts stop and the report is built from the recording: 2.5-3 s here when quiet, over 60 s once at load
        # 14-21 on two cores (the figures' CPU); what is checked is that it ends and leaves nothing behind
        proc.communicate(timeout=180)
        print(f"exit {time.monotonic() - t_int:.1f} s after Ctrl-C")
    finally:
        sub.undeclare()
        session.close()
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert not _no_orphans(run)
