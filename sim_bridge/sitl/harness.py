"""`trackjam sitl`: bridge + recorder + one companion per drone as separate OS processes, one scenario file.

Every part runs in its own session (process group), so stopping the run
reaches every child of every part; `finally` stops them all on any exit path
(end of the mission, a part that dies, a timeout, Ctrl-C). The progress line
is computed from the same Zenoh traffic the recorder writes.
"""
from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from companion import pipeline, schema
from sim_bridge.impair import ImpairError, ImpairSpecError
from sim_bridge.sitl.netns import NetnsError
from sim_bridge.sitl.plan import RunPlan, prepare
from sim_bridge.target_behaviour import true_goal
from sim_bridge.udp_relay import ImpairedLinks

log = logging.getLogger(__name__)


class SitlError(RuntimeError):
    """A part failed to start or died; the message carries its log tail."""


@dataclass
class Part:
    name: str
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen[bytes] | None = None
    _log: Any = None

    def start(self, env: dict[str, str], append: bool = False) -> None:
        if self._log is not None:
            self._log.close()
        self._log = self.log_path.open("ab" if append else "wb")
        self.proc = subprocess.Popen(self.argv, stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     env=env, start_new_session=True, preexec_fn=_die_with_parent)

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def signal_group(self, sig: int) -> None:
        if self.proc is None:
            return
        try:
            os.killpg(self.proc.pid, sig)
        except ProcessLookupError:
            pass

    def tail(self, lines: int = 15) -> str:
        try:
            text = self.log_path.read_text(encoding="utf-8", errors="replace").splitlines()
        except OSError:
            return "(no log)"
        return "\n".join(text[-lines:])

    def close(self) -> None:
        if self._log is not None:
            self._log.close()


@dataclass
class Progress:
    """Live metrics from the wire (what the progress line prints)."""

    step: int = -1
    sim_time: float = 0.0
    detections: int = 0
    interference: int = 0
    tracking_error: float | None = None
    target_landed: bool = False
    final: bool = False
    truth: dict[int, np.ndarray] = field(default_factory=dict)
    estimates: dict[int, dict[int, tuple[np.ndarray, np.ndarray]]] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_sample(self, sample: Any) -> None:
        try:
            msg = schema.decode_from(str(sample.key_expr), sample.payload.to_bytes())
        except schema.SchemaError:
            return
        with self.lock:
            if isinstance(msg, schema.SimClock):
                self.step, self.sim_time, self.final = msg.step, msg.sim_time_s, msg.final
                done = msg.step - 1  # every estimate of the last step is in: fuse once per step, not per estimate
                if done in self.estimates and done in self.truth:
                    fused = pipeline.fuse(self.estimates[done])
                    self.tracking_error = float(np.linalg.norm(fused[0][0:3] - self.truth[done][0:3]))
            elif isinstance(msg, schema.SimTruthEvents):
                self.detections, self.interference = len(msg.jamming), len(msg.interference)
            elif isinstance(msg, schema.SimTruth):
                self.truth[msg.step] = np.asarray(msg.target_state_enu)
                self.target_landed = msg.target_landed
            elif isinstance(msg, schema.Estimate) and msg.sender_agent_id is not None:
                self.estimates.setdefault(msg.step, {})[msg.sender_agent_id] = (np.asarray(msg.mean_enu),
                                                                                np.asarray(msg.covariance_enu))
                for k in [k for k in self.estimates if k < msg.step - 2]:
                    del self.estimates[k]
                for k in [k for k in self.truth if k < msg.step - 2]:
                    del self.truth[k]


def _die_with_parent() -> None:
    """In the child: get SIGTERM when the harness dies, even by SIGKILL (Linux PR_SET_PDEATHSIG)."""
    import ctypes

    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG = 1
    except OSError:
        pass


def _python() -> list[str]:
    return [sys.executable, "-m"]


def run_sitl(scenario: str | Path, out_dir: str | Path, *, realtime: bool = False, timeout_s: float = 600.0,
             progress_stream: TextIO | None = sys.stderr, console: bool = False, chaos: str = "",
             impair: str = "", insecure: bool = False, console_speed: float | None = None,
             after_mission: Callable[[Path], None] | None = None) -> Path:
    """Fly the scenario; returns the MCAP recording's path. Raises SitlError when a part fails.

    With `console`, the operator console runs too, as one more part (`gcs.toml` in the run directory), and
    lock-step is paced at `console_speed` x real time (default 1); `after_mission(recording)` then runs
    once the other parts are stopped, with the console still up (e.g. to hold it for review).
    `chaos`: a `sim_bridge.sitl.chaos` spec (kill/restart companions, vehicle faults) applied on the
    mission clock; what was done is written to `chaos.jsonl` in the run directory.
    `impair`: a `sim_bridge.impair.parse_impair` spec (`loss=20,delay=50,jitter=20`): every companion in its own
    network namespace, its Zenoh and MAVLink links impaired in userspace (needs root); `links.json` says what.
    """
    from sim_bridge.sitl.chaos import ChaosPlan, ChaosSpecError, parse_chaos

    chaos_plan = ChaosPlan(parse_chaos(chaos))
    plan = prepare(scenario, out_dir, realtime=realtime, insecure=insecure)
    unknown = sorted({a.agent for a in chaos_plan.actions} - set(plan.agent_files))
    if unknown:
        raise ChaosSpecError(f"chaos: no agent {unknown} in the scenario")
    out = plan.out_dir
    links = _impaired_links(plan, impair) if impair else None
    rec_path = out / "recording.mcap"
    info = _scenario_info(plan, realtime)
    env = dict(os.environ)
    env.setdefault("PYTHONUNBUFFERED", "1")
    parts = [Part("recorder", _python() + ["sim_bridge.recorder", "--mission", plan.scenario.mission, "--out",
                                             str(rec_path), "--listen", plan.recorder_endpoint, "--connect",
                                             plan.bridge_endpoint, "--meta", json.dumps({"scenario": json.dumps(info)})]
                  + (["--tls-dir", plan.sitl.tls_dir] if plan.sitl.tls_dir else []),
                  out / "logs" / "recorder.log")]
    bridge = Part("bridge", _python() + ["companion.cli.main", "--log-level", "INFO", "bridge", str(plan.bridge_file),
                                         "--tlog-dir", str(out / "tlogs")]
                  + (["--realtime"] if realtime else []), out / "logs" / "bridge.log")
    parts.append(bridge)
    for aid, f in plan.agent_files.items():
        prefix = plan.netns.exec_prefix(aid) if plan.netns is not None else links.command(aid, []) if links else []
        parts.append(Part(f"companion{aid}", prefix + _python() + ["companion.cli.main", "--log-level", "INFO", "companion",
                                                           "--config", str(f)], out / "logs" / f"companion{aid}.log"))
    if console:
        from sim_bridge.sitl.console import DEFAULT_SPEED, console_argv, console_url, pace_for_people, write_console_config

        if not realtime:
            pace_for_people(plan, DEFAULT_SPEED if console_speed is None else console_speed)
        gcs_cfg = write_console_config(plan)
        parts.append(Part("console", console_argv(_python(), gcs_cfg), out / "logs" / "console.log"))
        if progress_stream is not None:
            progress_stream.write(f"console: {console_url(gcs_cfg)}\n")
    held: Part | None = None  # the console, kept up after the mission for `after_mission`
    if progress_stream is not None:
        progress_stream.write(plan.security_line() + "\n")
    from companion.zenoh_io import open_session

    progress = Progress()
    session = None
    wall0 = time.monotonic()
    try:
        if plan.netns is not None:
            try:
                plan.netns.up()
            except NetnsError as exc:
                raise SitlError(str(exc)) from None
        if links is not None:
            try:
                links.__enter__()
            except (OSError, ImpairError) as exc:
                links = None
                raise SitlError(f"impaired links: {exc}") from None
        for p in parts:
            p.start(env)
            if p.name == "bridge":
                time.sleep(0.3)  # let it bind its Zenoh endpoint before the others connect
        session = open_session([], [plan.bridge_endpoint], tls_dir=plan.sitl.tls_dir or None, tls_name="console",
                               mission=plan.scenario.mission)
        # only what the progress line needs: every extra key is one more copy of it for each publisher to send
        m = plan.scenario.mission
        subs = [session.declare_subscriber(k, progress.on_sample)
                for k in (schema.keys.sim_clock(m), schema.keys.sim_truth_all(m), schema.keys.agent_all(m, "estimate"))]
        last_step = -2
        tty = progress_stream is not None and progress_stream.isatty()
        while True:
            time.sleep(0.2)
            if chaos_plan.actions:
                _apply_chaos(chaos_plan, progress.step, parts, env, session, plan, out / "chaos.jsonl")
            killed = {f"companion{a}" for a in chaos_plan.killed()}
            for p in parts:
                if p.name != "bridge" and p.name not in killed and not p.alive():
                    raise SitlError(f"{p.name} exited with code {p.proc.returncode if p.proc else '?'}:\n{p.tail()}")
            if not bridge.alive():
                if bridge.proc is not None and bridge.proc.returncode != 0:
                    raise SitlError(f"bridge exited with code {bridge.proc.returncode}:\n{bridge.tail()}")
                break
            if progress.target_landed:
                time.sleep(1.0)  # let the recorder take the last truth and estimates
                break  # mission accomplished: the target's fail-safe put it down
            wall = time.monotonic() - wall0
            if wall > timeout_s:
                raise SitlError(f"run exceeded its {timeout_s:.0f} s timeout at step {progress.step}")
            if progress_stream is not None and progress.step != last_step and (tty or progress.step >= 0):
                last_step = progress.step
                with progress.lock:
                    err = "-" if progress.tracking_error is None else f"{progress.tracking_error:5.1f} m"
                    progress_stream.write(
                        ("\r" if tty else "") + f"step {progress.step:4d}  t={progress.sim_time:6.1f} s  x{progress.sim_time / max(wall, 1e-9):4.1f} "
                        f"real time  detections {progress.detections}  interference {progress.interference}  "
                        f"tracking error {err}{'  target landed' if progress.target_landed else ''}   " + ("" if tty else "\n"))
                    progress_stream.flush()
        for sub in subs:
            sub.undeclare()
        if after_mission is not None:
            held = next((p for p in parts if p.name == "console"), None)
    finally:
        if progress_stream is not None:
            progress_stream.write("\n")
        if session is not None:
            session.close()
        _stop_all([p for p in parts if p is not held])
        if plan.netns is not None:
            plan.netns.down()
        if links is not None:
            (out / "links.json").write_text(json.dumps(links.summary(), indent=1))
            links.__exit__()
    if after_mission is not None:
        try:
            after_mission(rec_path)
        finally:
            if held is not None:
                _stop_all([held])
    return rec_path


def _impaired_links(plan: RunPlan, spec: str) -> ImpairedLinks:
    import re

    from sim_bridge.impair import parse_impair

    imp = parse_impair(spec, np.random.default_rng(plan.scenario.seed + 7919))
    if plan.netns is not None:
        raise ImpairSpecError("impair: does not combine with [sitl] netns")
    zb = plan.sitl.zenoh_port_base
    mav = {}
    for aid, f in plan.agent_files.items():
        m = re.search(r'mavlink_url = "udpin:127\.0\.0\.1:(\d+)"', f.read_text())
        if m is None:
            raise ImpairSpecError(f"impair: agent {aid} has no udpin:127.0.0.1 MAVLink link")
        mav[aid] = int(m.group(1))
    return ImpairedLinks(imp, {aid: zb + aid for aid in plan.agent_files}, [zb, zb + 200], mav,
                         prefix=f"tjimp{os.getpid() % 100000}-")


def _apply_chaos(chaos: Any, step: int, parts: list[Part], env: dict[str, str], session: Any, plan: RunPlan,
                 record: Path) -> None:
    from sim_bridge.fault_injection import fault_message

    by_name = {p.name: p for p in parts}
    for d in chaos.due(step):
        part = by_name[f"companion{d.agent}"]
        if d.kind == "kill":
            part.signal_group(signal.SIGKILL)
            if part.proc is not None:
                part.proc.wait(5.0)
        elif d.kind == "start":
            part.start(env, append=True)
        else:
            session.put(schema.keys.sim_fault(plan.scenario.mission, d.agent),
                        fault_message(d.agent, heartbeat=d.heartbeat, deny_commands=d.deny_commands))
        log.warning("chaos at step %d: %s", step, d)
        with record.open("a", encoding="utf-8") as f:
            f.write(json.dumps({"step": step, "wall": time.time(), "kind": d.kind, "agent": d.agent,
                                "heartbeat": d.heartbeat, "deny_commands": d.deny_commands}) + "\n")


def _stop_all(parts: list[Part], grace_s: float = 5.0) -> None:
    """SIGTERM every group (companions first, recorder last so it records their goodbyes), then SIGKILL."""
    order = [p for p in parts if p.name == "console"] + [p for p in parts if p.name.startswith("companion")] + \
            [p for p in parts if p.name == "bridge"] + [p for p in parts if p.name == "recorder"]
    for p in order:
        p.signal_group(signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    for p in order:
        if p.proc is None:
            continue
        try:
            p.proc.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop in %.0f s: killing it", p.name, grace_s)
            p.signal_group(signal.SIGKILL)
            p.proc.wait(2.0)
        p.signal_group(signal.SIGKILL)  # anything it left behind in its group
        p.close()


def _scenario_info(plan: RunPlan, realtime: bool) -> dict[str, Any]:
    sc = plan.scenario
    return {
        "mission": sc.mission, "dt_s": sc.dt_s, "horizon": sc.planner.horizon, "radius_m": sc.radar.range_m,
        "agent_ids": [a.id for a in sc.agents],
        "goal_m": [float(v) for v in true_goal(sc.target_behaviour, sc.target.goal_m)],  # the target's own
        "goal_size_m": list(sc.target.goal_size_m), "area_min_m": list(sc.area.min), "area_max_m": list(sc.area.max),
        "obstacles": [[list(o.min), list(o.max)] for o in sc.obstacles], "start_s": plan.sitl.warmup_s,
        "flavours": [a.flavour for a in sc.agents], "realtime": realtime, "seed": sc.seed,
    }
