"""The operator console in a real browser (Debian chromium driven by Playwright) against a lock-step SITL run.

Bridge, three companions and the console run as separate processes on the run's real
endpoints (the same console config `trackjam sitl --console` writes). The parts are
started here rather than through the harness, because the harness ends the whole run
when a part dies, and the test kills one companion to watch its card go lost while
the others stay live.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from companion import schema
from sim_bridge.sitl.console import console_argv, write_console_config
from sim_bridge.sitl.harness import Part, _python, _stop_all
from sim_bridge.sitl.plan import prepare

ROOT = Path(__file__).resolve().parents[2]
CHROMIUM = "/usr/bin/chromium"
ZB, MAV, GCS_UDP, HTTP = 18000, 25000, 25010, 18500
MISSION = "gcs_browser"
ARGS = ["--no-sandbox", "--disable-background-networking", "--disable-gpu", "--disable-component-update",
        "--no-first-run"]


def _scenario(tmp: Path) -> Path:
    text = (ROOT / "config/scenarios/demo.toml").read_text()
    text = text.replace('mission = "demo"', f'mission = "{MISSION}"').replace("duration_steps = 25", "duration_steps = 5000")
    text = text.replace("failsafe_jammed_steps = 5\n", "")  # the run must not end on its own
    # the whole chase at 12 m instead of 30 m: landing (1 m/s) takes 12 simulated seconds, not 30
    text = text.replace(", 30.0]", ", 12.0]").replace("30.0, 3.0, 3.0, 0.0]", "12.0, 3.0, 3.0, 0.0]")
    text = text.replace("warmup_s = 6.0", f"warmup_s = 4.0\nzenoh_port_base = {ZB}\nmavlink_port_base = {MAV}\n"
                                          f"gcs_port = {GCS_UDP}\nconsole_port = {HTTP}")
    p = tmp / "scenario_in.toml"
    p.write_text(text)
    return p


def _wait_port(port: int, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)  # polling a port that is not up yet
    raise AssertionError(f"nothing listens on 127.0.0.1:{port} after {timeout_s} s")


class Truth:
    """Vehicle altitudes from `sim/truth/state`, on an independent Zenoh session (not the console's)."""

    def __init__(self) -> None:
        from companion.zenoh_io import open_session

        self.lock = threading.Lock()
        self.alt: dict[int, float] = {}
        self.session = open_session([], [f"tcp/127.0.0.1:{ZB}"])
        self.sub = self.session.declare_subscriber(schema.keys.sim_truth_state(MISSION), self._on)

    def _on(self, sample: object) -> None:
        try:
            m = schema.decode(sample.payload.to_bytes(), schema.SimTruth)  # type: ignore[attr-defined]
        except schema.SchemaError:
            return
        with self.lock:
            self.alt = {a.agent_id: a.state_enu[2] for a in m.agents}

    def altitudes(self) -> dict[int, float]:
        with self.lock:
            return dict(self.alt)

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def _until(pred, timeout_s: float, what: str) -> float:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if pred():
            return time.monotonic() - t0
        time.sleep(0.2)  # polling sim truth arriving on another thread
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


@pytest.mark.slow
def test_console_shows_the_team_lands_it_and_marks_a_dead_companion_lost(tmp_path: Path) -> None:
    from playwright.sync_api import sync_playwright

    assert Path(CHROMIUM).exists(), f"{CHROMIUM} is missing: apt-get install chromium"
    run = tmp_path / "run"
    plan = prepare(_scenario(tmp_path), run, insecure=True)  # its observers use plain sessions
    # this test starts the parts itself, without a recorder: the bridge must not hold step 0 for one
    text = plan.bridge_file.read_text()
    assert "wait_for_recorder = true" in text
    # paced at 10x real time: an operator watches this one, and unpaced lock-step ran out its mission mid-test
    assert "max_speedup = 0.0" in text
    plan.bridge_file.write_text(text.replace("wait_for_recorder = true", "wait_for_recorder = false")
                                .replace("max_speedup = 0.0", "max_speedup = 10.0"))
    gcs_cfg = write_console_config(plan)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    bridge = Part("bridge", _python() + ["companion.cli.main", "--log-level", "INFO", "bridge", str(plan.bridge_file)],
                  run / "logs" / "bridge.log")
    comps = {aid: Part(f"companion{aid}", _python() + ["companion.cli.main", "--log-level", "INFO", "companion",
                                                        "--config", str(f)], run / "logs" / f"companion{aid}.log")
             for aid, f in plan.agent_files.items()}
    console = Part("console", console_argv(_python(), gcs_cfg), run / "logs" / "console.log")
    parts = [bridge, *comps.values(), console]
    figures: dict[str, float] = {}
    truth = None
    try:
        bridge.start(env)
        _wait_port(ZB, 30)
        t_start = time.monotonic()
        for p in [*comps.values(), console]:
            p.start(env)
        truth = Truth()
        _wait_port(HTTP, 30)
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            # bypass_csp: the page's CSP forbids eval, which wait_for_function("...") uses (the token test runs under it)
            page = browser.new_page(viewport={"width": 1400, "height": 1000}, bypass_csp=True)
            page.goto(f"http://127.0.0.1:{HTTP}/")
            t_page = time.monotonic()
            page.wait_for_function("document.querySelectorAll('.agent-card[data-state=\"ok\"]').length === 3",
                                   timeout=60_000)
            figures["first_3_cards_after_page_s"] = time.monotonic() - t_page
            figures["first_3_cards_after_start_s"] = time.monotonic() - t_start
            page.wait_for_selector("#est-ellipse", timeout=30_000)
            figures["estimate_after_start_s"] = time.monotonic() - t_start
            assert page.locator("#estimate-readout").get_attribute("data-stale") == "false"
            assert "target estimate step" in page.inner_text("#estimate-readout")
            # wait until the team is past the warm-up and tracking, every vehicle airborne
            page.wait_for_function("[...document.querySelectorAll('.agent-card')].every(c => "
                                   "c.innerText.includes('tracking'))", timeout=60_000)
            alts = truth.altitudes()
            assert len(alts) == 3 and all(z > 2.0 for z in alts.values()), alts
            assert page.locator("circle.sensing").count() == 3
            assert page.locator("polyline.plan").count() == 3
            assert page.locator("#truth-target").count() == 1
            assert page.inner_text("#link-mavlink") == "MAVLink unsigned"
            # a few steps into the chase, for the screenshot (docs/console.png)
            page.wait_for_function("Number(document.querySelector('#estimate-readout').dataset.step) >= 10",
                                   timeout=60_000)
            page.wait_for_selector("#m-detections", timeout=10_000)
            shot = tmp_path / "console.png"
            page.screenshot(path=str(shot), full_page=True)
            if os.environ.get("TRACKJAM_CONSOLE_PNG"):
                shutil.copy(shot, os.environ["TRACKJAM_CONSOLE_PNG"])
            # set weights (the mission's own values): confirmed, and every companion's ack shown
            page.fill("#w1", "1")
            page.fill("#w2", "1")
            page.fill("#w3", "1")
            page.click("#btn-set-weights")
            assert "set weights to (1, 1, 1)" in page.inner_text("#confirm-text")
            page.click("#confirm-yes")
            page.wait_for_selector('#cmd-result[data-ok="true"]', timeout=20_000)
            assert "set_weights all: 3/3 accepted" in page.inner_text("#cmd-result")
            # Land all: confirm, then every live agent's ack is shown and every vehicle comes down
            page.click("#btn-land-all")
            assert page.is_visible("#confirm")
            assert "land" in page.inner_text("#confirm-text")
            page.click("#confirm-yes")
            page.wait_for_selector('#cmd-result[data-ok="true"]', timeout=20_000)
            assert "land all: 3/3 accepted" in page.inner_text("#cmd-result")
            figures["land_all_to_ground_s"] = _until(
                lambda: len(truth.altitudes()) == 3 and all(z < 0.5 for z in truth.altitudes().values()), 90,
                "every vehicle on the ground")
            page.wait_for_function("[...document.querySelectorAll('.agent-card')].every(c => "
                                   "c.querySelector('table').innerText.includes('land'))", timeout=10_000)
            # kill -9 one companion: its card goes lost within 3 s, the others stay ok
            victim = comps[2].proc
            assert victim is not None
            os.kill(victim.pid, signal.SIGKILL)
            t_kill = time.monotonic()
            page.wait_for_selector('.agent-card[data-agent="2"][data-state="lost"]', timeout=3_000)
            figures["kill_to_lost_s"] = time.monotonic() - t_kill
            states = page.eval_on_selector_all(".agent-card", "cs => cs.map(c => [c.dataset.agent, c.dataset.state])")
            assert dict(states) == {"1": "ok", "2": "lost", "3": "ok"}, states
            # a companion that stops talking but keeps its token (SIGSTOP): stale, then lost, on status age alone
            frozen = comps[3].proc
            assert frozen is not None
            os.kill(frozen.pid, signal.SIGSTOP)
            t_stop = time.monotonic()
            try:
                page.wait_for_selector('.agent-card[data-agent="3"][data-state="stale"]', timeout=3_000)
                figures["silent_to_stale_s"] = time.monotonic() - t_stop
                page.wait_for_selector('.agent-card[data-agent="3"][data-state="lost"]', timeout=3_000)
                figures["silent_to_lost_s"] = time.monotonic() - t_stop
                assert figures["silent_to_lost_s"] <= 3.0, figures
                assert page.get_attribute('.agent-card[data-agent="1"]', "data-state") == "ok"
            finally:
                os.kill(frozen.pid, signal.SIGCONT)
            page.wait_for_selector('.agent-card[data-agent="3"][data-state="ok"]', timeout=10_000)
            # the event log has it, and its filter works
            page.wait_for_function("document.querySelector('#events').innerText.includes('agent 2')", timeout=5_000)
            page.select_option("#event-filter", "safety")
            cats = page.eval_on_selector_all("#events li", "ls => ls.map(l => l.dataset.category)")
            assert cats and set(cats) == {"safety"}, cats
            # the emergency path does not need the dead companion: MAVLink straight to vehicle 2 in the bridge
            page.click('.agent-card[data-agent="2"] button[data-emergency="land"]')
            assert "EMERGENCY" in page.inner_text("#confirm-text")
            page.click("#confirm-yes")
            page.wait_for_selector('#cmd-result[data-ok="true"], #cmd-result[data-ok="false"]', timeout=10_000)
            res = page.inner_text("#cmd-result")
            # landed already: ACCEPTED while still armed, DENIED once PX4 disarmed it; either way its ack
            assert re.search(r"emergency land: agent 2 (ACCEPTED|DENIED)", res), res
            page.screenshot(path=str(tmp_path / "console_after_kill.png"), full_page=True)
            browser.close()
        # the terminal side: status table and a command nobody can answer (exit code 1)
        st = subprocess.run([sys.executable, "-m", "companion.cli.main", "gcs", "status", "--config", str(gcs_cfg),
                             "--listen", "3"], capture_output=True, text=True, cwd=ROOT, timeout=60)
        assert st.returncode == 0, st.stderr
        rows = {line.split()[0]: line.split()[1] for line in st.stdout.splitlines() if line[:1].isdigit()}
        # a fresh listener never heard agent 2: the team list from the config still shows it
        assert rows == {"1": "ok", "2": "UNKNOWN", "3": "ok"}, st.stdout
        cmd = subprocess.run([sys.executable, "-m", "companion.cli.main", "gcs", "cmd", "hold", "--agent", "2",
                              "--config", str(gcs_cfg)], capture_output=True, text=True, cwd=ROOT, timeout=60)
        assert cmd.returncode == 1 and "no answer from agent 2" in cmd.stdout, cmd.stdout + cmd.stderr
        for p in parts:
            if p is not comps[2]:
                assert p.alive(), f"{p.name} died:\n{p.tail()}"
    finally:
        if truth is not None:
            truth.close()
        _stop_all(parts)
        (tmp_path / "figures.json").write_text(json.dumps(figures, indent=1))
        print("console figures:", json.dumps(figures))
