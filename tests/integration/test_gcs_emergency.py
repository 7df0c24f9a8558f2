"""The console's emergency path over real UDP MAVLink 2 to the bridge's emulated autopilots, signed.

No companion runs: `trackjam gcs emergency` talks to each vehicle's GCS link (all
vehicles send to one port, as PX4 SITL's 14550) and must reach the right one by
system id; a console with the wrong signing key must reach none.
"""
from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink import mavutil

from tests.mavlink_helpers import write_scenario

pytestmark = [pytest.mark.realtime, pytest.mark.slow]
ROOT = Path(__file__).resolve().parents[2]
GCS_UDP, API_BASE = 25100, 25101
KEY = "5a" * 32
WRONG = "a5" * 32


def _console_cfg(tmp: Path, name: str, key_hex: str) -> Path:
    key = tmp / f"{name}.key"
    key.write_text(key_hex)
    lines = ['mission = "test"', f'signing_key_file = "{key}"', "", "[zenoh]", 'connect = ["tcp/127.0.0.1:18490"]', ""]
    for aid in (1, 2):
        lines += ["[[emergency]]", f"agent_id = {aid}", f'url = "udpin:127.0.0.1:{GCS_UDP}"', ""]
    p = tmp / f"{name}.toml"
    p.write_text("\n".join(lines))
    return p


def _gcs(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "companion.cli.main", "gcs", *args], capture_output=True, text=True,
                          cwd=ROOT, timeout=60)


def _observe() -> tuple[dict[int, str], dict[int, list[float]]]:
    """Modes and relative altitudes on the GCS link, read by a stock pymavlink client with the key."""
    obs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{GCS_UDP}", source_system=254, dialect="common")
    obs.setup_signing(bytes.fromhex(KEY), sign_outgoing=True, allow_unsigned_callback=lambda *_: False)
    modes: dict[int, str] = {}
    alt: dict[int, list[float]] = {1: [], 2: []}
    deadline = time.monotonic() + 15
    try:
        while time.monotonic() < deadline and (len(modes) < 2 or len(alt[1]) < 10):
            m = obs.recv_match(type=["HEARTBEAT", "GLOBAL_POSITION_INT"], blocking=True, timeout=0.5)
            if m is None or m.get_srcSystem() not in (1, 2):
                continue
            if m.get_type() == "HEARTBEAT":
                modes[m.get_srcSystem()] = mavutil.mode_string_v10(m)
            else:
                alt[m.get_srcSystem()].append(m.relative_alt / 1000.0)
    finally:
        obs.close()
    return modes, alt


def test_emergency_land_and_return_reach_each_vehicle_directly_and_only_with_the_key(tmp_path: Path) -> None:
    sc = write_scenario(tmp_path / "s.toml", [(1, "px4", (0.0, 0.0, 30.0)), (2, "ardupilot", (40.0, 0.0, 30.0))],
                        API_BASE, GCS_UDP, airborne=(1, 2))
    text = Path(sc).read_text().replace("[bridge.mavlink]\n", f'[bridge.mavlink]\nsigning_key_hex = "{KEY}"\n')
    Path(sc).write_text(text)
    good, bad = _console_cfg(tmp_path, "good", KEY), _console_cfg(tmp_path, "bad", WRONG)
    bridge = subprocess.Popen([sys.executable, "-m", "companion.cli.main", "bridge", sc, "--realtime", "--no-zenoh"],
                              cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        land = _gcs("emergency", "land", "--agent", "1", "--config", str(good), "--timeout", "15")
        assert land.returncode == 0 and "agent 1 (system 1): land ACCEPTED" in land.stdout, land.stdout + land.stderr
        assert "-> land" in land.stdout, land.stdout  # the heartbeats after the ack show the mode it went to
        wrong = _gcs("emergency", "return", "--agent", "2", "--config", str(bad), "--timeout", "3")
        assert wrong.returncode == 1 and "return REFUSED: agent 2: no heartbeat" in wrong.stdout, \
            wrong.stdout + wrong.stderr
        modes, alt = _observe()
        assert modes[1] == "LAND" and modes[2] not in ("LAND", "RTL"), modes  # only vehicle 1 was reached
        assert alt[1][-1] < alt[1][0] < 30.0, alt[1]  # descending
        rtl = _gcs("emergency", "return", "--agent", "2", "--config", str(good), "--timeout", "15")
        assert rtl.returncode == 0 and "agent 2 (system 2): return ACCEPTED" in rtl.stdout, rtl.stdout + rtl.stderr
        modes, _ = _observe()
        assert modes[2] in ("RTL", "LAND"), modes  # ArduCopter RTL lands once home (it starts above home)
        unknown = _gcs("emergency", "land", "--agent", "7", "--config", str(good))
        assert unknown.returncode == 2 and "agent 7 has no emergency link" in unknown.stderr
    finally:
        bridge.terminate()
        bridge.communicate(timeout=20)


FOREIGN_UDP, FOREIGN_API, FOREIGN_HTTP = 25120, 25121, 18560


def _mission_cfg(tmp: Path, name: str, mission_file: Path, http: int) -> Path:
    lines = ['mission = "test"', f'mission_file = "{mission_file}"', "", "[zenoh]",
             'connect = ["tcp/127.0.0.1:18491"]', "", "[http]", f'bind = "127.0.0.1:{http}"', ""]
    for aid in (1, 2):
        lines += ["[[emergency]]", f"agent_id = {aid}", f'url = "udpin:127.0.0.1:{FOREIGN_UDP}"', ""]
    p = tmp / f"{name}.toml"
    p.write_text("\n".join(lines))
    return p


def _mode_of(sysid: int) -> str:
    obs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{FOREIGN_UDP}", source_system=254, dialect="common")
    try:
        m = obs.recv_match(type="HEARTBEAT", blocking=True, timeout=10,
                           condition=f"HEARTBEAT.get_srcSystem() == {sysid}")
        return "none" if m is None else mavutil.mode_string_v10(m)
    finally:
        obs.close()


def test_a_foreign_vehicle_is_refused_and_the_cli_goes_through_a_running_console(tmp_path: Path) -> None:
    """Unsigned, as stock SITL: vehicles are matched on the mission's geometry; one console owns the GCS port."""
    sc = write_scenario(tmp_path / "s.toml", [(1, "px4", (100.0, 100.0, 30.0)), (2, "px4", (140.0, 100.0, 30.0))],
                        FOREIGN_API, FOREIGN_UDP, airborne=(1, 2), area=((0, 0, 0), (300, 300, 100)))
    elsewhere = tmp_path / "elsewhere.toml"  # another mission's file: same ids and shape, origin 5.5 km north
    elsewhere.write_text(Path(sc).read_text().replace("lat_deg = 35.0", "lat_deg = 35.05"))
    ours, foreign = _mission_cfg(tmp_path, "ours", Path(sc), FOREIGN_HTTP), \
        _mission_cfg(tmp_path, "foreign", elsewhere, FOREIGN_HTTP + 1)
    bridge = subprocess.Popen([sys.executable, "-m", "companion.cli.main", "bridge", sc, "--realtime", "--no-zenoh"],
                              cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    console = None
    try:
        refused = _gcs("emergency", "land", "--agent", "2", "--config", str(foreign), "--timeout", "5")
        assert refused.returncode == 1, refused.stdout + refused.stderr
        assert "land REFUSED" in refused.stdout and "foreign vehicle refused" in refused.stdout, refused.stdout
        assert _mode_of(2) not in ("LAND", "none")  # untouched (holding: nothing streams it setpoints)
        _foreign_console_refuses_in_the_browser(foreign, tmp_path / "foreign.token", FOREIGN_HTTP + 1)
        assert _mode_of(2) not in ("LAND", "none")
        console = subprocess.Popen([sys.executable, "-m", "companion.cli.main", "gcs", "--config", str(ours)],
                                   cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not (tmp_path / "ours.token").exists():
            time.sleep(0.1)  # the console writes its token once it serves
        assert (tmp_path / "ours.token").exists(), "console did not come up"
        time.sleep(2.0)  # a couple of heartbeats and positions reach it
        land = _gcs("emergency", "land", "--agent", "2", "--config", str(ours), "--timeout", "10")
        assert land.returncode == 0, land.stdout + land.stderr  # not "Address already in use"
        assert "through the console at http://127.0.0.1" in land.stdout, land.stdout
        assert re.search(r"agent 2 \(system 2\): land ACCEPTED; mode \w+ -> land; at \(140\.\d, 100\.\d, \d+\.\d\) m",
                         land.stdout), land.stdout
        st = _gcs("status", "--config", str(ours))
        assert st.returncode == 0 and "companion says" not in st.stdout, st.stdout + st.stderr
        rows = {line.split()[0]: line.split() for line in st.stdout.splitlines() if line[:1].isdigit()}
        # the vehicle's own word (the observer cannot bind the console's port): 2 in LAND, 1 not
        assert rows["2"][6] == "ok" and rows["2"][8] == "land" and rows["1"][8] != "land", st.stdout
        assert "from: console at" in st.stdout
        assert console.poll() is None
    finally:
        if console is not None:
            console.send_signal(2)
            out, _ = console.communicate(timeout=20)
            print(out[-2000:])
        bridge.terminate()
        bridge.communicate(timeout=20)


def _foreign_console_refuses_in_the_browser(cfg: Path, token_file: Path, http: int) -> None:
    """The other mission's console: its cards say the vehicles are not verified, and its MAVLink land is refused."""
    from playwright.sync_api import sync_playwright

    console = subprocess.Popen([sys.executable, "-m", "companion.cli.main", "gcs", "--config", str(cfg)],
                               cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not token_file.exists():
            time.sleep(0.1)  # the console writes its token once it serves
        token = token_file.read_text().strip()
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path="/usr/bin/chromium", args=[
                "--no-sandbox", "--disable-background-networking", "--disable-gpu", "--no-first-run"])
            page = browser.new_page(bypass_csp=True)
            page.goto(f"http://127.0.0.1:{http}/#token={token}")
            card = '.agent-card[data-agent="2"]'
            page.wait_for_selector(card + '[data-vehicle="ok"][data-severity="alarm"]', timeout=20_000)
            assert "foreign vehicle refused" in page.get_attribute(card, "title")
            page.click(card + ' button[data-emergency="land"]')
            page.click("#confirm-yes")
            page.wait_for_selector('#cmd-result[data-ok="false"]', timeout=20_000)
            res = page.inner_text("#cmd-result")
            assert "agent 2 (system 2): land REFUSED" in res and "foreign vehicle refused" in res, res
            browser.close()
    finally:
        console.send_signal(2)
        console.communicate(timeout=20)
