"""The shipped systemd unit passes `systemd-analyze verify`, and the companion speaks sd_notify on a real socket."""
from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
UNIT = ROOT / "deploy/systemd/trackjam-companion@.service"
SHIPPED_EXEC = "/opt/trackjam/venv/bin/trackjam"


def _verify(unit_dir: Path, text: str, name: str = "trackjam-companion@.service") -> subprocess.CompletedProcess[str]:
    path = unit_dir / name
    path.write_text(text)
    exe = shutil.which("systemd-analyze") or "/usr/bin/systemd-analyze"
    return subprocess.run([exe, "verify", str(path)], capture_output=True, text=True, timeout=60)


def test_unit_passes_systemd_analyze_verify(tmp_path: Path) -> None:
    text = UNIT.read_text()
    assert SHIPPED_EXEC in text
    # verify checks that ExecStart's binary exists: point it at this checkout's installed entry point
    trackjam = Path(sys.executable).parent / "trackjam"
    assert trackjam.exists(), "the trackjam entry point is not installed next to this python"
    res = _verify(tmp_path, text.replace(SHIPPED_EXEC, str(trackjam)))
    # unknown or unparsable keys are only warnings for systemd (exit 0): any output fails the test
    assert res.returncode == 0 and not res.stdout.strip() and not res.stderr.strip(), res.stdout + res.stderr
    for key in ("Type=notify", "WatchdogSec=", "Restart=on-failure", "StartLimitBurst=", "User=trackjam",
                "StandardOutput=journal", "/etc/trackjam/agent%i.toml", "NoNewPrivileges=yes", "ProtectSystem=strict"):
        assert key in text, key


def test_verify_catches_a_broken_unit(tmp_path: Path) -> None:
    """The check above can fail: a misspelt key and a missing binary are both reported."""
    trackjam = Path(sys.executable).parent / "trackjam"
    text = UNIT.read_text().replace(SHIPPED_EXEC, str(trackjam)).replace("WatchdogSec=", "WatchdogSecs=")
    res = _verify(tmp_path, text)
    assert "WatchdogSecs" in res.stderr
    res = _verify(tmp_path, UNIT.read_text(), "other@.service")
    assert res.returncode != 0 and "not executable" in res.stderr


def _agent_config(tmp: Path, mav_port: int) -> Path:
    cfg = tmp / "agent1.toml"
    cfg.write_text(f'agent_id = 1\nmission_file = "{ROOT / "config/scenarios/demo.toml"}"\n'
                   f'mavlink_url = "udpin:127.0.0.1:{mav_port}"\nclock = "sim"\nlog_dir = "{tmp / "logs"}"\ninsecure = true\n'
                   "[zenoh]\nlisten = []\nconnect = []\n")
    return cfg


def test_companion_sends_ready_then_periodic_watchdog(tmp_path: Path) -> None:
    sock_path = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(sock_path))
    sock.settimeout(30.0)
    env = dict(os.environ, NOTIFY_SOCKET=str(sock_path), WATCHDOG_USEC="1000000")
    env.pop("WATCHDOG_PID", None)
    proc = subprocess.Popen([sys.executable, "-m", "companion.cli.main", "companion", "--config",
                             str(_agent_config(tmp_path, 26001))], env=env, cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    got: list[tuple[float, bytes]] = []
    try:
        while sum(1 for _, m in got if m == b"WATCHDOG=1") < 5:
            try:
                data = sock.recv(4096)
            except TimeoutError:
                break
            got.append((time.monotonic(), data))
        proc.send_signal(signal.SIGTERM)
        try:
            data = sock.recv(4096)
            while data == b"WATCHDOG=1":
                data = sock.recv(4096)
            got.append((time.monotonic(), data))
        except TimeoutError:
            pass
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        sock.close()
    msgs = [m for _, m in got]
    assert msgs and msgs[0].startswith(b"READY=1\n"), msgs[:3]
    assert b"STATUS=agent 1" in msgs[0]
    pings = [t for t, m in got if m == b"WATCHDOG=1"]
    assert len(pings) >= 5, msgs
    gaps = [b - a for a, b in zip(pings, pings[1:])]
    # every half of the 1 s watchdog interval: no burst, and never a gap systemd would kill the service for
    assert all(0.45 <= g <= 1.0 for g in gaps), gaps
    assert msgs[-1] == b"STOPPING=1", msgs[-3:]
    assert proc.returncode == 0, out.decode()[-2000:]


def test_notifier_is_off_without_systemd_and_honours_watchdog_pid() -> None:
    from companion.sdnotify import Notifier

    off = Notifier({})
    assert not off.enabled and not off.ready() and not off.watchdog()
    other = Notifier({"NOTIFY_SOCKET": "/nonexistent/sock", "WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "1"})
    assert other.watchdog_interval_s is None  # the watchdog is another process's
    mine = Notifier({"NOTIFY_SOCKET": "/nonexistent/sock", "WATCHDOG_USEC": "2000000",
                     "WATCHDOG_PID": str(os.getpid())})
    assert mine.watchdog_interval_s == pytest.approx(2.0)
    assert not mine.ready() and mine.failed == 1  # an unreachable socket is counted, never raised


def test_shipped_field_config_validates() -> None:
    import tomllib

    from companion.mavlink_url import parse_mavlink_url
    from companion.mission import AgentConfigIn

    cfg = AgentConfigIn.model_validate(tomllib.loads((ROOT / "deploy/etc/agent1.toml").read_text()))
    assert cfg.clock == "wall" and parse_mavlink_url(cfg.autopilot_url).is_serial
    assert cfg.log_dir == "/var/log/trackjam"  # the unit's LogsDirectory


def test_a_hung_setpoint_loop_stops_the_watchdog(tmp_path: Path) -> None:
    """The pings come from the setpoint loop itself: block the event loop and they stop, then resume."""
    import asyncio
    import threading

    from companion.autopilot import AutopilotLink
    from companion.mission import load_agent_config
    from companion.sdnotify import Notifier
    from companion.service import Companion

    sock_path = tmp_path / "n.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(sock_path))
    sock.settimeout(0.2)
    pings: list[float] = []
    done = threading.Event()

    def listen() -> None:
        while not done.is_set():
            try:
                if sock.recv(100) == b"WATCHDOG=1":
                    pings.append(time.monotonic())
            except TimeoutError:
                continue

    cfg, mission = load_agent_config(_agent_config(tmp_path, 26002))
    comp = Companion(cfg, mission, Notifier({"NOTIFY_SOCKET": str(sock_path), "WATCHDOG_USEC": "400000"}))

    async def main() -> tuple[float, float]:
        loop = asyncio.get_running_loop()
        comp.link = AutopilotLink(cfg.autopilot_url, comp.origin, comp.clock.now, system_id=1)
        comp.link.start(loop)
        task = loop.create_task(comp.setpoint_loop())
        await asyncio.sleep(1.0)
        hang_start = time.monotonic()
        time.sleep(1.5)  # the hang under test: the event loop (and so the setpoint loop) is stuck
        hang_end = time.monotonic()
        await asyncio.sleep(1.0)
        comp.stop()
        await task
        comp.link.close()
        return hang_start, hang_end

    thread = threading.Thread(target=listen)
    thread.start()
    try:
        hang_start, hang_end = asyncio.run(main())
    finally:
        done.set()
        thread.join()
        sock.close()
    before = [t for t in pings if t < hang_start]
    during = [t for t in pings if hang_start + 0.05 < t < hang_end]
    after = [t for t in pings if t > hang_end]
    assert len(before) >= 3 and not during and len(after) >= 3, (len(before), len(during), len(after))
