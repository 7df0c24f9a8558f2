"""`trackjam sitl --console`: the operator console for one run, pointing at the run's endpoints, paced for people.

The console has no Zenoh listen endpoint: it connects to the bridge and to every
companion directly. Its emergency links listen on the bridge's GCS port (every
vehicle sends its GCS link there, PX4 SITL convention) when the run has one, and
sign with the run's MAVLink key. A token for the page is made per run and kept
in the (owner-only) console config; :func:`console_url` carries it. Lock-step
runs many times faster than real time, which leaves nothing to watch, so a run
with a console is paced at `speed` x real time (:func:`pace_for_people`).
"""
from __future__ import annotations

import os
import re
import secrets
import signal
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any, TextIO

from sim_bridge.sitl.plan import RunPlan, dump_toml

#: `trackjam sitl --console` without --speed: lock-step at real time
DEFAULT_SPEED = 1.0


def write_console_config(plan: RunPlan, http_port: int | None = None) -> Path:
    """Write `gcs.toml` (owner-only: it holds the page's token) into the run directory and return its path."""
    zb = plan.sitl.zenoh_port_base
    ns = plan.netns  # the many-hosts layout: companions in namespaces, the console on the host side

    def agent_host(aid: int) -> str:
        return ns.agent_ip(aid) if ns is not None else "127.0.0.1"

    proto = plan.bridge_endpoint.split("/", 1)[0]
    zenoh: dict[str, object] = {
        "connect": [plan.bridge_endpoint] + [f"{proto}/{agent_host(a.id)}:{zb + a.id}" for a in plan.scenario.agents]}
    if plan.sitl.tls_dir:  # the console presents the "console" identity
        zenoh["tls_dir"] = plan.sitl.tls_dir
    cfg: dict[str, object] = {
        "mission": plan.scenario.mission,
        "mission_file": str(plan.mission_file.resolve()),
        "token": secrets.token_urlsafe(24),
        "zenoh": zenoh,
        "agents": [a.id for a in plan.scenario.agents],
        "http": {"bind": f"127.0.0.1:{http_port or plan.sitl.console_port}"},
    }
    if plan.sitl.signing_key_file:
        cfg["signing_key_file"] = plan.sitl.signing_key_file  # the emergency links sign as the team does
    if plan.sitl.gcs_port:
        gcs_host = ns.host_ip if ns is not None else "127.0.0.1"
        cfg["emergency"] = [{"agent_id": a.id, "url": f"udpin:{gcs_host}:{plan.sitl.gcs_port}"}
                            for a in plan.scenario.agents]
    path = plan.out_dir / "gcs.toml"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(dump_toml(cfg))
    return path


def console_url(config: Path) -> str:
    """The page's address with its token (`#token=`: the fragment never reaches a server or a log)."""
    text = config.read_text(encoding="utf-8")
    bind = re.search(r'bind = "([^"]+)"', text)
    token = re.search(r'^token = "([^"]+)"', text, re.M)
    return f"http://{bind.group(1) if bind else '127.0.0.1:8080'}/" + (f"#token={token.group(1)}" if token else "")


def pace_for_people(plan: RunPlan, speed: float) -> None:
    """Lock-step at most `speed` x real time (0: unpaced), so an operator can follow the run on the console."""
    text = plan.bridge_file.read_text(encoding="utf-8")
    plan.bridge_file.write_text(re.sub(r"max_speedup = [0-9.eE+-]+", f"max_speedup = {float(speed)}", text),
                                encoding="utf-8")


def console_argv(python: list[str], config: Path) -> list[str]:
    return python + ["companion.cli.main", "--log-level", "INFO", "gcs", "--config", str(config)]


def hold_console(url: str, stream: TextIO | None, alive: Callable[[], bool], stop: threading.Event | None = None) -> None:
    """After the mission: keep the console up for review until Ctrl-C (or `stop`, or the console exits)."""
    stop = stop or threading.Event()
    old: Any = signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        if stream is not None:
            stream.write(f"mission over; the console stays up for review at {url}  (Ctrl-C to end)\n")
            stream.flush()
        while alive() and not stop.wait(0.5):
            pass
    finally:
        signal.signal(signal.SIGINT, old)
