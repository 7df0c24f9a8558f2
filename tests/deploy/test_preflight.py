"""`trackjam companion --check` against a running bridge (every line passes) and a stopped one (the autopilot fails)."""
from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.deploy.test_serial_flight import agent_config, pty_scenario, wait_for_path

ROOT = Path(__file__).resolve().parents[2]
Z_BRIDGE, Z_AGENT = 19200, 19201
MAV = 26200


def _check(cfg: Path, *extra: str, wait_s: float = 6.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "companion.cli.main", "companion", "--config", str(cfg), "--check",
                           "--check-wait", str(wait_s), "--min-free-mb", "1", *extra],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)


def _lines(out: str) -> dict[str, str]:
    return {m.group(2): m.group(1) + " " + m.group(3) for m in re.finditer(r"^(PASS|FAIL) (\w+)\s+(.*)$", out, re.M)}


@pytest.mark.slow
@pytest.mark.parametrize("transport", ["udp", "pty"])
def test_preflight_passes_against_a_running_bridge(tmp_path: Path, transport: str) -> None:
    shift = 0 if transport == "udp" else 10
    pty_dir = tmp_path / "pty" if transport == "pty" else None
    sc = pty_scenario(tmp_path, f"pre{transport}", Z_BRIDGE + shift, MAV + shift, 600, pty_dir)
    bridge = subprocess.Popen([sys.executable, "-m", "companion.cli.main", "bridge", str(sc), "--realtime"],
                              cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        if pty_dir is not None:
            wait_for_path(pty_dir / "agent1", bridge)
            url = f"{pty_dir / 'agent1'}:921600"
        else:
            url = f"udpin:127.0.0.1:{MAV + shift}"
        cfg = agent_config(tmp_path, sc, url, Z_AGENT + shift, Z_BRIDGE + shift)
        res = _check(cfg)
        # the same check with a bound no real clock meets: the clock line must be able to fail
        tight = _check(cfg, "--max-clock-offset", "1e-9")
    finally:
        bridge.terminate()
        bridge.communicate(timeout=30)
    lines = _lines(res.stdout)
    assert set(lines) == {"config", "autopilot", "zenoh", "radar", "clock", "disk", "keys"}, res.stdout + res.stderr
    assert res.returncode == 0, res.stdout + res.stderr[-2000:]
    assert all(v.startswith("PASS") for v in lines.values()), res.stdout
    assert "HEARTBEAT from system 1" in lines["autopilot"] and "px4" in lines["autopilot"]
    assert "signing off" in lines["autopilot"]
    assert "1 peer(s) connected" in lines["zenoh"]
    assert re.search(r"offset to 1 peer\(s\) \w+ [+-]\d+\.\d ms; bound ±50 ms", lines["clock"]), lines["clock"]
    assert tight.returncode == 1 and _lines(tight.stdout)["clock"].startswith("FAIL"), tight.stdout


def test_preflight_fails_against_a_stopped_bridge(tmp_path: Path) -> None:
    sc = pty_scenario(tmp_path, "prestop", Z_BRIDGE + 20, MAV + 20, 600, None)
    cfg = agent_config(tmp_path, sc, f"udpin:127.0.0.1:{MAV + 20}", Z_AGENT + 20, Z_BRIDGE + 20)
    t0 = time.monotonic()
    res = _check(cfg, wait_s=3.0)
    lines = _lines(res.stdout)
    assert res.returncode == 1, res.stdout + res.stderr
    assert lines["config"].startswith("PASS")
    assert lines["autopilot"].startswith("FAIL")
    # the time it waited, at least the 3 s asked (a loaded machine wakes the check a little later)
    waited = re.search(rf"no HEARTBEAT from system 1 on udpin:127\.0\.0\.1:{MAV + 20} in (\d+\.\d) s", lines["autopilot"])
    assert waited is not None and 3.0 <= float(waited.group(1)) < 30.0, lines
    assert lines["zenoh"].startswith("FAIL") and "Connection refused" in lines["zenoh"], lines
    assert lines["radar"].startswith("FAIL") and lines["clock"].startswith("FAIL")
    assert lines["disk"].startswith("PASS")
    assert time.monotonic() - t0 < 60


def test_preflight_reports_a_bad_config_and_a_missing_serial_port(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('agent_id = 1\nmission_file = "x.toml"\nmavlink_url = "/dev/ttyAMA0:fast"\n')
    res = _check(bad)
    assert res.returncode == 2 and res.stdout.startswith("FAIL config") and "mavlink_url" in res.stdout, res.stdout
    sc = pty_scenario(tmp_path, "prenoport", Z_BRIDGE + 30, MAV + 30, 600, None)
    cfg = agent_config(tmp_path, sc, str(tmp_path / "no-such-tty") + ":921600", Z_AGENT + 30, Z_BRIDGE + 30)
    res = subprocess.run([sys.executable, "-m", "companion.cli.main", "companion", "--config", str(cfg), "--check",
                          "--check-wait", "1", "--min-free-mb", "1e12"], cwd=ROOT, capture_output=True, text=True,
                         timeout=60)
    lines = _lines(res.stdout)
    assert res.returncode == 1
    assert lines["autopilot"].startswith("FAIL cannot open") and "no-such-tty" in lines["autopilot"], lines
    assert lines["disk"].startswith("FAIL") and "MB free" in lines["disk"], lines


@pytest.mark.slow
def test_preflight_with_signing_checks_the_key_and_reports_verified_heartbeats(tmp_path: Path) -> None:
    key_hex = "5a" * 32
    sc = pty_scenario(tmp_path, "presign", Z_BRIDGE + 40, MAV + 40, 600, None)
    sc.write_text(sc.read_text().replace("gcs_port = 0\n", f'gcs_port = 0\nsigning_key_hex = "{key_hex}"\n', 1))
    key = tmp_path / "mavlink.key"
    key.write_text(key_hex)
    key.chmod(0o644)
    cfg = agent_config(tmp_path, sc, f"udpin:127.0.0.1:{MAV + 40}", Z_AGENT + 40, Z_BRIDGE + 40)
    cfg.write_text(f'signing_key_file = "{key}"\n' + cfg.read_text())
    bridge = subprocess.Popen([sys.executable, "-m", "companion.cli.main", "bridge", str(sc), "--realtime"],
                              cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        loose = _check(cfg)
        key.chmod(0o400)
        tight = _check(cfg)
    finally:
        bridge.terminate()
        bridge.communicate(timeout=30)
    lines = _lines(loose.stdout)
    assert loose.returncode == 1 and lines["keys"].startswith("FAIL") and "0644" in lines["keys"], loose.stdout
    lines = _lines(tight.stdout)
    assert tight.returncode == 0, tight.stdout + tight.stderr[-2000:]
    assert "signing on: heartbeat signature verified" in lines["autopilot"], lines


def test_clock_estimate_takes_the_least_delayed_sample() -> None:
    from companion.preflight import PreflightSettings, _clock_check, _Seen

    s = _Seen()
    for v in (-0.060, -0.002, -0.030, -0.090, -0.004):  # a peer in sync, samples delayed 2-90 ms
        s.offset("aaaaaaaaaaaa", v)
    assert _clock_check(s, PreflightSettings()).ok  # a median (-30 ms) would be a worse estimate
    for v in (0.20, 0.21, 0.25, 0.3, 0.22):  # a peer 200 ms ahead
        s.offset("bbbbbbbbbbbb", v)
    c = _clock_check(s, PreflightSettings())
    assert not c.ok and "bbbbbbbb is off by +300.0 ms" in c.detail, c.detail
    few = _Seen()
    few.offset("cccccccc", 0.0)
    assert not _clock_check(few, PreflightSettings()).ok
