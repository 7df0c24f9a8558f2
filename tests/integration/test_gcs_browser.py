"""The operator console in a real browser (Debian chromium driven by Playwright) against a lock-step SITL run.

Bridge, three companions and the console run as separate processes on the run's real
endpoints (the same console config `trackjam sitl --console` writes). The parts are
started here rather than through the harness, because the harness ends the whole run
when a part dies, and the test kills one companion to watch its vehicle stay on the
map and controllable over MAVLink while the others stay live.

Screenshots go to the test's tmp dir, and to docs/ (`console-*.png`) with
TRACKJAM_CONSOLE_DOCS=1.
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
    # a tower off the chase path: the map labels obstacle heights
    text = text.replace("[planner]\n", "[[obstacles]]\nmin = [30.0, 140.0, 0.0]\nmax = [55.0, 170.0, 60.0]\n\n[planner]\n", 1)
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


WIDTHS = {"wide": (1280, 800), "tablet": (800, 1280), "phone": (390, 844)}
DOCS = ROOT / "docs"


def _shot(page, tmp: Path, name: str) -> None:
    path = tmp / f"console-{name}.png"
    page.screenshot(path=str(path), full_page=True)
    if os.environ.get("TRACKJAM_CONSOLE_DOCS"):
        shutil.copy(path, DOCS / path.name)


def _layout_ok(page, width: int) -> None:
    """Nothing cut off: no horizontal scroll, every command button inside the viewport's width."""
    sw = page.evaluate("document.documentElement.scrollWidth")
    assert sw <= width, f"page is {sw} px wide at a {width} px viewport"
    outside = page.evaluate(f"[...document.querySelectorAll('button')].filter(b => b.offsetParent !== null)"
                            f".map(b => b.getBoundingClientRect()).filter(r => r.left < 0 || r.right > {width}).length")
    assert outside == 0, f"{outside} buttons cut off at {width} px"


def _gcs(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "companion.cli.main", "gcs", *args], capture_output=True, text=True,
                          cwd=ROOT, timeout=90)


CARD_STATES = "cs => cs.map(c => [c.dataset.agent, c.dataset.state, c.dataset.vehicle, c.dataset.severity])"


@pytest.mark.slow
def test_console_two_sources_emergency_kill_narrow_layouts_and_mission_end(tmp_path: Path) -> None:
    from playwright.sync_api import sync_playwright

    from sim_bridge.sitl.console import console_url

    assert Path(CHROMIUM).exists(), f"{CHROMIUM} is missing: apt-get install chromium"
    run = tmp_path / "run"
    plan = prepare(_scenario(tmp_path), run, insecure=True)  # its observers use plain sessions
    # this test starts the parts itself, without a recorder: the bridge must not hold step 0 for one
    text = plan.bridge_file.read_text()
    assert "wait_for_recorder = true" in text
    plan.bridge_file.write_text(text.replace("wait_for_recorder = true", "wait_for_recorder = false"))
    from sim_bridge.sitl.console import pace_for_people

    pace_for_people(plan, 10.0)  # what `trackjam sitl --console --speed 10` does
    assert "max_speedup = 10.0" in plan.bridge_file.read_text()
    gcs_cfg = write_console_config(plan)
    url = console_url(gcs_cfg)
    assert "#token=" in url and gcs_cfg.stat().st_mode & 0o077 == 0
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
            # bypass_csp: the page's CSP forbids eval, which wait_for_function("...") uses
            page = browser.new_page(viewport={"width": 1280, "height": 800}, bypass_csp=True)
            # without the token the page shows nothing
            page.goto(url.split("#")[0])
            page.wait_for_timeout(1500)
            assert page.locator(".agent-card").count() == 0
            page.goto(url)
            page.reload()  # the fragment is read at load
            t_page = time.monotonic()
            page.wait_for_function("[...document.querySelectorAll('.agent-card')].filter(c => c.dataset.state === 'ok'"
                                   " && c.dataset.vehicle === 'ok').length === 3", timeout=90_000)
            figures["both_sources_ok_after_page_s"] = time.monotonic() - t_page
            figures["both_sources_ok_after_start_s"] = time.monotonic() - t_start
            order = page.eval_on_selector_all(".agent-card", "cs => cs.map(c => c.dataset.agent)")
            assert order == ["1", "2", "3"], order
            # where the buttons are before the estimate shows up: they must not move when it does
            boxes = lambda: page.evaluate("['#btn-land-all', '#btn-set-goal', '.agent-card[data-agent=\"3\"] "  # noqa: E731
                                          "button[data-emergency=\"land\"]'].map(s => document.querySelector(s)"
                                          ".getBoundingClientRect()).map(r => [r.x, r.y])")
            before = boxes()
            page.wait_for_selector("#est-ellipse", timeout=60_000)
            figures["estimate_after_start_s"] = time.monotonic() - t_start
            page.wait_for_function("[...document.querySelectorAll('.agent-card')].every(c => "
                                   "c.querySelector('.companion').innerText.includes('tracking'))", timeout=90_000)
            alts = truth.altitudes()
            assert len(alts) == 3 and all(z > 2.0 for z in alts.values()), alts
            after = boxes()
            jump = max(abs(a - b) for p, q in zip(before, after) for a, b in zip(p, q))
            figures["layout_jump_px"] = jump
            assert jump <= 1.0, (before, after)
            states = page.eval_on_selector_all(".agent-card", CARD_STATES)
            assert states == [[str(i), "ok", "ok", "ok"] for i in (1, 2, 3)], \
                (states, page.eval_on_selector_all(".agent-card .flags", "fs => fs.map(f => f.innerText)"))
            # the map an operator reads: grid, scale bar, north arrow, obstacle height, per-agent colours and trails
            for sel in ("#grid line", "#scale-bar", "#north-arrow", "#est-track", "#truth-target", "#goal"):
                assert page.locator(sel).count() >= 1, sel
            assert page.text_content(".obstacle-height") == "60 m"
            page.wait_for_function("document.querySelectorAll('polyline.trail').length === 3", timeout=20_000)
            colours = page.evaluate("[1,2,3].map(i => [getComputedStyle(document.querySelector("
                                    "`.agent-card[data-agent=\"${i}\"]`)).borderLeftColor, document.querySelector("
                                    "`polygon.agent[data-agent=\"${i}\"]`).getAttribute('fill'), document.querySelector("
                                    "`polyline.trail[data-agent=\"${i}\"]`).getAttribute('stroke')])")
            assert len({c[1] for c in colours}) == 3 and all(c[1] == c[2] for c in colours), colours
            plot = page.eval_on_selector_all("polyline.agent-steptime", "ps => ps.map(p => [p.dataset.agent, "
                                             "p.getAttribute('stroke')])")
            assert sorted(plot) == sorted([str(i), c[1]] for i, c in zip((1, 2, 3), colours)), (plot, colours)
            team_bar = page.text_content("#scale-label")
            page.click("#fit-area")
            area_bar = page.text_content("#scale-label")
            assert int(area_bar.split()[0]) > int(team_bar.split()[0]), (team_bar, area_bar)
            page.click("#zoom-in")
            assert "manual" in page.inner_text("#view-mode")
            page.click("#fit-team")
            page.wait_for_function("Number(document.querySelector('#estimate-readout').dataset.step) >= 10",
                                   timeout=60_000)
            _shot(page, tmp_path, "tracking-1280")
            for name, (w, h) in WIDTHS.items():
                if name == "wide":
                    continue
                narrow = browser.new_page(viewport={"width": w, "height": h}, bypass_csp=True)
                narrow.goto(url)
                narrow.wait_for_function("document.querySelectorAll('.agent-card[data-state=\"ok\"]').length === 3",
                                         timeout=30_000)
                narrow.wait_for_timeout(1000)
                _layout_ok(narrow, w)
                _shot(narrow, tmp_path, f"tracking-{w}")
                narrow.close()
            # Set target's goal: says what it sets, and the map follows it
            page.fill("#goal-e", "240")
            page.fill("#goal-n", "240")
            page.fill("#goal-u", "12")
            page.click("#btn-set-goal")
            assert "target's assumed destination" in page.inner_text("#confirm-text")
            page.click("#confirm-yes")
            page.wait_for_selector('#cmd-result[data-ok="true"]', timeout=20_000)
            assert "set_goal all: 3/3 accepted" in page.inner_text("#cmd-result")
            page.wait_for_selector('#goal[data-source="operator"]', timeout=5_000)
            assert "(240, 240, 12) from the operator" in page.inner_text("#goal-now")
            # the CLI's emergency command while the console runs: through the console, which owns the GCS link
            t0 = time.monotonic()
            em = _gcs("emergency", "land", "--agent", "3", "--config", str(gcs_cfg), "--timeout", "10")
            figures["cli_emergency_s"] = time.monotonic() - t0
            assert em.returncode == 0, em.stdout + em.stderr
            assert "through the console at" in em.stdout, em.stdout
            assert re.search(r"agent 3 \(system 3\): land ACCEPTED; mode guided -> land; at \(-?\d+\.\d, -?\d+\.\d, "
                             r"\d+\.\d\) m", em.stdout), em.stdout
            print(em.stdout)
            page.wait_for_function("document.querySelector('.agent-card[data-agent=\"3\"] .vehicle').innerText"
                                   ".includes('LAND')", timeout=10_000)
            page.wait_for_function("document.querySelector('.agent-card[data-agent=\"3\"] .flags').innerText"
                                   ".includes('LAND')", timeout=10_000)
            figures["land_3_flags"] = 1.0
            # kill -9 companion 2: its card goes lost, its vehicle stays on the map from MAVLink, controllable
            victim = comps[2].proc
            assert victim is not None
            alt2 = truth.altitudes()[2]
            os.kill(victim.pid, signal.SIGKILL)
            t_kill = time.monotonic()
            # how fast is a printed figure (liveliness: well under a second here); the bound only says "it happens"
            page.wait_for_selector('.agent-card[data-agent="2"][data-state="lost"]', timeout=10_000)
            figures["kill_to_lost_s"] = time.monotonic() - t_kill
            page.wait_for_selector('polygon.agent[data-agent="2"][data-source="mavlink"]', timeout=10_000)
            card2 = '.agent-card[data-agent="2"]'
            assert "COMPANION LOST: vehicle shown from MAVLink" in page.inner_text(card2 + " .flags")
            assert page.get_attribute(card2, "data-vehicle") == "ok"
            assert page.is_disabled(card2 + ' button[data-cmd="land"]')
            assert page.is_enabled(card2 + ' button[data-emergency="land"]')
            page.click(card2 + ' button[data-emergency="land"]')
            assert "EMERGENCY" in page.inner_text("#confirm-text")
            page.click("#confirm-yes")
            page.wait_for_selector('#cmd-result[data-ok="true"], #cmd-result[data-ok="false"]', timeout=20_000)
            res = page.inner_text("#cmd-result")
            got = re.search(r"agent 2 \(system 2\): land ACCEPTED; mode (offboard|hold) -> land; "
                            r"at \(-?[0-9.]+, -?[0-9.]+, (-?[0-9.]+)\) m", res)  # hold: its setpoints stopped
            assert got, res
            z_ack = float(got.group(2))
            assert abs(z_ack - alt2) < 5.0, (z_ack, alt2)  # the position the command printed is the vehicle's
            figures["killed_vehicle_2m_down_s"] = _until(lambda: truth.altitudes().get(2, z_ack) < z_ack - 2.0, 60,
                                                         "vehicle 2 descending")
            page.wait_for_function(f"document.querySelector('{card2} .vehicle').innerText.includes('LAND')",
                                   timeout=10_000)
            _shot(page, tmp_path, "after-kill-1280")
            phone = browser.new_page(viewport={"width": 390, "height": 844}, bypass_csp=True)
            phone.goto(url)
            phone.wait_for_selector('.agent-card[data-agent="2"][data-state="lost"]', timeout=30_000)
            phone.wait_for_timeout(1000)
            _layout_ok(phone, 390)
            _shot(phone, tmp_path, "after-kill-390")
            phone.close()
            # a companion that stops talking but keeps its token (SIGSTOP): stale, then lost, on status age alone
            frozen = comps[1].proc
            assert frozen is not None
            os.kill(frozen.pid, signal.SIGSTOP)
            t_stop = time.monotonic()
            try:
                # stale lasts 0.5 s (1.5 s to 2 s of silence): a loaded machine's 4 Hz push may step over it
                page.wait_for_selector('.agent-card[data-agent="1"][data-state="stale"], '
                                       '.agent-card[data-agent="1"][data-state="lost"]', state="attached", timeout=10_000)
                figures["silent_to_stale_or_lost_s"] = time.monotonic() - t_stop
                page.wait_for_selector('.agent-card[data-agent="1"][data-state="lost"]', state="attached", timeout=10_000)
                figures["silent_to_lost_s"] = time.monotonic() - t_stop
            finally:
                os.kill(frozen.pid, signal.SIGCONT)
            page.wait_for_selector('.agent-card[data-agent="1"][data-state="ok"]', timeout=10_000)
            page.wait_for_function("document.querySelector('#events').innerText.includes('agent 2')", timeout=5_000)
            page.select_option("#event-filter", "safety")
            cats = page.eval_on_selector_all("#events li", "ls => ls.map(l => l.dataset.category)")
            assert cats and set(cats) == {"safety"}, cats
            page.select_option("#event-filter", "")
            # the terminal table is the page's model: through the console, agent 2's companion lost, vehicle heard
            st = _gcs("status", "--config", str(gcs_cfg))
            assert st.returncode == 0, st.stdout + st.stderr
            print(st.stdout)
            rows = {line.split()[0]: line.split() for line in st.stdout.splitlines() if line[:1].isdigit()}
            assert "from: console at" in st.stdout
            assert rows["2"][2] == "lost" and rows["2"][6] == "ok" and rows["2"][8] in ("land", "hold"), st.stdout
            assert "not reached" not in st.stdout, st.stdout
            assert "COMPANION LOST" in st.stdout and "target estimate (step" in st.stdout
            # the end of the mission is a banner, not green cards
            bridge.signal_group(signal.SIGTERM)
            t_end = time.monotonic()
            page.wait_for_selector('#banner[data-kind="ended"], #banner[data-kind="stopped"]', timeout=15_000)
            figures["bridge_stop_to_banner_s"] = time.monotonic() - t_end
            banner = page.inner_text("#banner")
            assert "MISSION OVER" in banner or "SIMULATION CLOCK STOPPED" in banner, banner
            assert page.get_attribute("body", "data-run") in ("ended", "stopped")
            page.wait_for_timeout(1500)
            _shot(page, tmp_path, "ended-1280")
            browser.close()
        for p in parts:
            if p is not comps[2] and p is not bridge:
                assert p.alive(), f"{p.name} died:\n{p.tail()}"
    finally:
        if truth is not None:
            truth.close()
        _stop_all(parts)
        (tmp_path / "figures.json").write_text(json.dumps(figures, indent=1))
        print("console figures:", json.dumps(figures))
