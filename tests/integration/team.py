"""A running lock-step team for reliability tests: bridge + N companions as real processes.

Built with the SITL harness's own `prepare` (so the files are what `trackjam sitl` writes);
optionally a `UdpRelay` on each vehicle's API link to watch the companion's setpoints.
"""
from __future__ import annotations

import contextlib
import os
import re
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from companion import schema
from sim_bridge.sitl.harness import Part, _stop_all
from sim_bridge.sitl.plan import RunPlan, prepare
from sim_bridge.udp_relay import UdpRelay

ROOT = Path(__file__).resolve().parents[2]


def scenario_text(name: str, n_agents: int, zenoh_base: int, mav_base: int, steps: int = 300,
                  sitl_extra: str = "", particles: int = 200, planner_extra: str = "", max_speedup: float = 0.0, insecure: bool = True) -> str:
    starts = [(110.0, 70.0), (80.0, 70.0), (80.0, 100.0), (120.0, 110.0), (60.0, 85.0)]
    agents = "".join(f"[[agents]]\nid = {i + 1}\nposition_m = [{starts[i][0]}, {starts[i][1]}, 30.0]\n\n"
                     for i in range(n_agents))
    return f"""schema_version = 1
mission = "{name}"
seed = 5
duration_steps = {steps}

{agents}
[target]
mu0 = [95.0, 95.0, 30.0, 3.0, 3.0, 0.0]
goal_m = [250.0, 250.0, 30.0]

[planner]
horizon = 3
backend = "bnb"
{planner_extra}

[estimation]
particles = {particles}

[sitl]
warmup_s = 2.0
insecure = {"true" if insecure else "false"}  # the tests' observers use plain sessions; secure runs: test_zenoh_tls_acl
zenoh_port_base = {zenoh_base}
mavlink_port_base = {mav_base}
gcs_port = 0
max_speedup = {max_speedup}
{sitl_extra}
"""


@dataclass
class Team:
    plan: RunPlan
    parts: dict[str, Part]
    relays: dict[int, UdpRelay]
    clock_steps: list[int] = field(default_factory=list)
    done: dict[int, list[tuple[int, float]]] = field(default_factory=dict)  # id -> [(step, wall)]
    status: dict[int, schema.Status] = field(default_factory=dict)
    truth: list[schema.SimTruth] = field(default_factory=list)
    events: list[tuple[float, schema.Event]] = field(default_factory=list)
    lock: threading.RLock = field(default_factory=threading.RLock)

    @property
    def mission(self) -> str:
        return self.plan.scenario.mission

    def endpoints(self) -> list[str]:
        zb = self.plan.sitl.zenoh_port_base
        proto = self.plan.bridge_endpoint.split("/", 1)[0]
        return [self.plan.bridge_endpoint] + [f"{proto}/127.0.0.1:{zb + a.id}" for a in self.plan.scenario.agents]

    def on_sample(self, sample: Any) -> None:
        try:
            msg = schema.decode_from(str(sample.key_expr), sample.payload.to_bytes())
        except schema.SchemaError:
            return
        with self.lock:
            if isinstance(msg, schema.SimClock):
                self.clock_steps.append(msg.step)
            elif isinstance(msg, schema.StepDone) and not msg.substep:  # a step's, not a substep's answer
                self.done.setdefault(int(msg.sender), []).append((msg.step, time.monotonic()))
            elif isinstance(msg, schema.Status):
                self.status[int(msg.sender)] = msg
            elif isinstance(msg, schema.SimTruth):
                self.truth.append(msg)
            elif isinstance(msg, schema.Event):
                self.events.append((time.monotonic(), msg))

    def event_since(self, t: float, text: str) -> schema.Event | None:
        with self.lock:
            return next((e for w, e in self.events if w >= t and text in e.text), None)

    def step(self) -> int:
        with self.lock:
            return self.clock_steps[-1] if self.clock_steps else -1

    def wait(self, pred: Any, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for name, p in self.parts.items():
                if not p.alive():
                    raise AssertionError(f"{name} died:\n{p.tail(30)}")
            with self.lock:
                if pred():
                    return
            time.sleep(0.1)
        raise AssertionError(f"timed out waiting for {what}")

    def alive(self) -> bool:
        return all(p.alive() for p in self.parts.values())

    def stop_bridge(self) -> None:
        """SIGTERM the bridge and wait: it then prints its rejection counts (see `bridge_counts`)."""
        import signal

        p = self.parts["bridge"]
        assert p.proc is not None
        p.proc.send_signal(signal.SIGTERM)
        p.proc.wait(30)


@contextlib.contextmanager
def running_team(tmp: Path, text: str, relay: bool = False, agent_edit: Any = None) -> Iterator[Team]:
    """Write the run files, start bridge + companions (+ a relay per vehicle), subscribe to the mission."""
    from companion.zenoh_io import open_session

    sc = tmp / "scenario_in.toml"
    sc.write_text(text)
    plan = prepare(sc, tmp / "run")
    # no recorder in these runs: a bridge waiting for one would hold step 0 for its whole start timeout (60 s)
    bridge_text = plan.bridge_file.read_text()
    assert "wait_for_recorder = true" in bridge_text
    plan.bridge_file.write_text(bridge_text.replace("wait_for_recorder = true", "wait_for_recorder = false"))
    mav = plan.sitl.mavlink_port_base
    relays: dict[int, UdpRelay] = {}
    for aid, f in plan.agent_files.items():
        t = f.read_text()
        if relay:
            t = re.sub(r'mavlink_url = "udpin:127.0.0.1:\d+"', f'mavlink_url = "udpin:127.0.0.1:{mav + 100 + aid - 1}"', t)
            relays[aid] = UdpRelay(mav + aid - 1, mav + 100 + aid - 1)
        if agent_edit is not None:
            t = agent_edit(aid, t)
        f.write_text(t)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    py = [sys.executable, "-m", "companion.cli.main", "--log-level", "INFO"]
    parts = {"bridge": Part("bridge", py + ["bridge", str(plan.bridge_file)], plan.out_dir / "logs" / "bridge.log")}
    for aid, f in plan.agent_files.items():
        parts[f"companion{aid}"] = Part(f"companion{aid}", py + ["companion", "--config", str(f)],
                                        plan.out_dir / "logs" / f"companion{aid}.log")
    team = Team(plan, parts, relays)
    session = None
    stack = contextlib.ExitStack()
    try:
        for r in relays.values():
            stack.enter_context(r)
        for p in parts.values():
            p.start(env)
        session = open_session([], team.endpoints(), tls_dir=plan.sitl.tls_dir or None, tls_name="console",
                               mission=team.mission)
        sub = session.declare_subscriber(f"trackjam/{team.mission}/**", team.on_sample)
        team.session = session  # type: ignore[attr-defined]
        yield team
        sub.undeclare()
    finally:
        if session is not None:
            session.close()
        _stop_all(list(parts.values()))
        stack.close()


def bridge_counts(team: Team) -> tuple[dict[str, int], dict[str, int]]:
    """The bridge's exit line: rejected MAVLink and rejected Zenoh counts by reason (after it stopped)."""
    text = team.parts["bridge"].log_path.read_text()
    m = re.search(r"rejected MAVLink (\{.*?\}), rejected Zenoh (\{.*?\})", text)
    assert m is not None, text[-2000:]
    import ast

    return ast.literal_eval(m.group(1)), ast.literal_eval(m.group(2))


class TeamWatch:
    """What an observer session sees of a running team: each agent's mode, and the bridge's latest step.

    `on_sample` is a zenoh callback (a zenoh thread); read through `tracking(n)` and `step()`.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.modes: dict[int, str] = {}
        self._step = -1

    def on_sample(self, sample: Any) -> None:
        try:
            msg = schema.decode_from(str(sample.key_expr), sample.payload.to_bytes())
        except schema.SchemaError:
            return
        with self._lock:
            if isinstance(msg, schema.Status):
                self.modes[int(msg.sender)] = msg.mode
            elif isinstance(msg, schema.SimClock):
                self._step = msg.step

    def tracking(self, n: int) -> bool:
        with self._lock:
            return len(self.modes) == n and all(m == "tracking" for m in self.modes.values())

    def step(self) -> int:
        with self._lock:
            return self._step

    def wait_tracking(self, n: int, parts: list[Part], timeout_s: float) -> None:
        """Until all n agents report tracking; a part that dies, or the timeout, fails with the parts' log tails."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            assert all(p.alive() for p in parts), [p.tail(20) for p in parts if not p.alive()]
            if self.tracking(n):
                return
            time.sleep(0.2)
        raise AssertionError(f"not all tracking: {self.modes}\n" + "\n".join(p.tail(10) for p in parts))
