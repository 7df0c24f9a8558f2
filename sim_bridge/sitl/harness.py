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
class StepView:
    """What one finished step looked like on the wire (one progress line)."""

    clock_step: int
    sim_time: float
    jamming: int = 0
    interference: int = 0
    tracking_error: float | None = None
    target_landed: bool = False
    notes: list[str] = field(default_factory=list)
    speed: float | None = None  # × real time from the mission's step 0 to the end of this step


@dataclass
class Progress:
    """Live metrics from the wire, one `StepView` per finished step (what the progress lines print).

    Step k is finished once the clock of step k+1 is out (lock-step: every live companion reported
    step k; real time: its Δt is over) and every agent's estimate of step k is in, then fused once.
    `on_sample` runs on zenoh's threads; the harness takes finished steps with `take`.
    """

    n_agents: int = 1
    dt: float = 1.0
    warm: int = 0
    step: int = -1
    done: int = -1
    final: bool = False
    target_landed_at: int | None = None
    wall: dict[int, float] = field(default_factory=dict)
    truth: dict[int, np.ndarray] = field(default_factory=dict)
    landed: dict[int, bool] = field(default_factory=dict)
    jam: dict[int, tuple[int, int]] = field(default_factory=dict)
    estimates: dict[int, dict[int, tuple[np.ndarray, np.ndarray]]] = field(default_factory=dict)
    notes: dict[int, list[str]] = field(default_factory=dict)
    finished: list[StepView] = field(default_factory=list)
    times: dict[int, float] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)
    news: threading.Event = field(default_factory=threading.Event)

    def on_sample(self, sample: Any) -> None:
        try:
            msg = schema.decode_from(str(sample.key_expr), sample.payload.to_bytes())
        except schema.SchemaError:
            return
        with self.lock:
            self._take(msg)
        self.news.set()

    def _take(self, msg: Any) -> None:
        if isinstance(msg, schema.SimClock):
            if msg.step <= self.step:
                return
            self.step, self.final = msg.step, msg.final
            self.times[msg.step] = msg.sim_time_s
            self.wall[msg.step] = time.monotonic()
            self._finish_ready()
        elif isinstance(msg, schema.SimTruthEvents):
            self.jam[msg.step] = (len(msg.jamming), len(msg.interference))
        elif isinstance(msg, schema.SimTruth):
            self.truth[msg.step] = np.asarray(msg.target_state_enu)
            self.landed[msg.step] = msg.target_landed
            if msg.target_landed and self.target_landed_at is None:
                self.target_landed_at = msg.step
        elif isinstance(msg, schema.Estimate) and msg.sender_agent_id is not None:
            self.estimates.setdefault(msg.step, {})[msg.sender_agent_id] = (np.asarray(msg.mean_enu),
                                                                            np.asarray(msg.covariance_enu))
            self._finish_ready()
        elif isinstance(msg, schema.Event) and _worth_a_note(msg):
            at = msg.step if msg.step is not None and msg.step >= self.step - 1 else max(self.step, 0)
            self.notes.setdefault(at, []).append(f"agent {msg.sender}: {msg.text}")

    def _finish_ready(self) -> None:
        """Finish every step whose successor's clock is out and whose estimates are all in (or two clocks later:
        estimates come over other links than the clock, so one may trail it)."""
        while self.done + 1 < self.step:
            k = self.done + 1
            if len(self.estimates.get(k, {})) < self.n_agents and k + 2 > self.step:
                return
            self._finish(k)

    def flush(self) -> None:
        """Finish what is left (the run is over): every step the bridge ran."""
        with self.lock:
            last = self.step - 1 if self.final else self.step  # the final tick marks the end; no step runs at it
            while self.done < last:
                self._finish(self.done + 1)

    def _speed(self, k: int) -> float | None:
        """Simulated seconds per wall second from the mission's step 0 to the end of step k (the warm-up's pace is the
        engage sequence's, so it has none)."""
        start, end = self.wall.get(self.warm), self.wall.get(k + 1)
        if start is None or end is None or k < self.warm or end <= start:
            return None
        return (k + 1 - self.warm) * self.dt / (end - start)

    def _finish(self, k: int) -> None:
        self.done = k
        err = None
        if k in self.estimates and k in self.truth:
            fused = pipeline.fuse(self.estimates[k])
            err = float(np.linalg.norm(fused[0][0:3] - self.truth[k][0:3]))
        jam, inter = self.jam.get(k, (0, 0))
        self.finished.append(StepView(k, self.times.get(k, 0.0), jam, inter, err, self.landed.get(k, False),
                                      self.notes.pop(k, []), self._speed(k)))
        for store in (self.estimates, self.truth, self.jam, self.landed, self.times):
            for old in [s for s in store if s <= k]:
                del store[old]

    def note(self, text: str) -> None:
        """A harness note (a chaos action) on the current step's line."""
        with self.lock:
            self.notes.setdefault(max(self.step, 0), []).append(text)

    def take(self) -> list[StepView]:
        with self.lock:
            out, self.finished = self.finished, []
        return out



def _worth_a_note(ev: Any) -> bool:
    """Holds, faults, operator commands and errors make the progress line; routine info does not."""
    if ev.severity in ("warning", "error", "critical"):
        return True
    return ev.category == "safety" and "engage" not in ev.text and not ev.text.endswith(": tracking")


class ProgressPrinter:
    """One line per step, or one bar redrawn in place when the stream is a terminal (notes stay above it)."""

    def __init__(self, stream: TextIO | None, warm_steps: int, mission_steps: int, dt: float) -> None:
        self.stream = stream
        self.dt = dt
        self.tty = stream is not None and stream.isatty()
        self.warm, self.total = warm_steps, mission_steps
        self._bar = False

    def _write(self, text: str) -> None:
        if self.stream is None:
            return
        try:
            self.stream.write(text)
            self.stream.flush()
        except (BrokenPipeError, ValueError):
            self.stream = None

    def line(self, text: str, keep_bar: bool = False) -> None:
        """A line that stays: a note goes above the bar (cleared, redrawn with the next step); the end line below it."""
        self._write(("\n" if keep_bar else "\r\033[K") * self._bar + text + "\n")
        self._bar = False

    def step(self, v: StepView) -> None:
        k = v.clock_step - self.warm
        pace = "" if v.speed is None else f"  x{v.speed:4.1f} real time"
        if k < 0:
            text = f"warm-up {k + self.warm + 1:3d}/{self.warm}{pace}"
        else:
            err = "-" if v.tracking_error is None else f"{v.tracking_error:5.1f} m"
            text = (f"step {k:4d}/{self.total}  t={k * self.dt:6.1f} s{pace}  jamming {v.jamming}  "
                    f"interference {v.interference}  tracking error {err}" + ("  target landed" if v.target_landed else ""))
        if self.tty:
            done = min(max(k + 1, 0), self.total)
            bar = "#" * int(20 * done / max(self.total, 1))
            for n in v.notes:
                self.line(f"  step {k}: {n}")
            self._write(f"\r\033[K[{bar:20s}] {text}")
            self._bar = True
        else:
            self._write(text + "".join(f"  | {n}" for n in v.notes) + "\n")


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

    warm = int(round(plan.sitl.warmup_s / plan.scenario.dt_s))
    progress = Progress(n_agents=len(plan.agent_files), dt=plan.scenario.dt_s, warm=warm)
    printer = ProgressPrinter(progress_stream, warm, plan.scenario.duration_steps, plan.scenario.dt_s)
    session = None
    wall0 = time.monotonic()
    end = RunEnd("stopped before the first step", ok=False)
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
        # only what the progress lines need: every extra key is one more copy of it for each publisher to send
        m = plan.scenario.mission
        subs = [session.declare_subscriber(k, progress.on_sample)
                for k in (schema.keys.sim_clock(m), schema.keys.sim_truth_all(m), schema.keys.agent_all(m, "estimate"),
                          schema.keys.agent_all(m, "event"), schema.keys.agent_all(m, "status"))]
        end = _supervise(plan, parts, bridge, progress, printer, chaos_plan, env, session, out, wall0, timeout_s, warm)
        for sub in subs:
            sub.undeclare()
        if after_mission is not None:
            held = next((p for p in parts if p.name == "console"), None)
    except KeyboardInterrupt:
        end = RunEnd(f"interrupted (Ctrl-C) at {_at(progress.step, warm)}", ok=False, interrupted=True)
        raise
    except SitlError as exc:
        end = RunEnd(str(exc).splitlines()[0], ok=False)
        raise
    finally:
        progress.flush()
        for v in progress.take():
            printer.step(v)
        printer.line(f"end: {end.reason}", keep_bar=True)
        if session is not None:
            session.close()
        _stop_all([p for p in parts if p is not held])
        if plan.netns is not None:
            plan.netns.down()
        if links is not None:
            (out / "links.json").write_text(json.dumps(links.summary(), indent=1))
            links.__exit__()
        end.write(out / "run.json", mode="SITL real time" if realtime else "SITL lock-step",
                  wall_s=time.monotonic() - wall0, last_clock_step=progress.step, warmup_steps=warm)
    if after_mission is not None:
        try:
            after_mission(rec_path)
        finally:
            if held is not None:
                _stop_all([held])
    return rec_path


@dataclass
class RunEnd:
    """Why a run ended, kept in the run directory (`run.json`) so the report can say it."""

    reason: str
    ok: bool = True
    interrupted: bool = False

    def write(self, path: Path, **extra: Any) -> None:
        try:
            path.write_text(json.dumps({"end_reason": self.reason, "completed": self.ok, **extra}, indent=1) + "\n")
        except OSError as exc:
            log.warning("cannot write %s: %s", path, exc)


def _at(clock_step: int, warm: int) -> str:
    if clock_step < 0:
        return "start-up"
    return f"warm-up step {clock_step + 1}/{warm}" if clock_step < warm else f"step {clock_step - warm}"


def _died(p: Part) -> str:
    code = p.proc.returncode if p.proc is not None else None
    if code is not None and code < 0:
        try:
            how = f"was killed by {signal.Signals(-code).name}"
        except ValueError:
            how = f"was killed by signal {-code}"
    else:
        how = f"exited with code {code}"
    return f"{p.name} {how}; last lines of {p.log_path}:\n{p.tail()}"


def _supervise(plan: RunPlan, parts: list[Part], bridge: Part, progress: Progress, printer: ProgressPrinter,
               chaos_plan: Any, env: dict[str, str], session: Any, out: Path, wall0: float, timeout_s: float,
               warm: int) -> RunEnd:
    """Print each finished step, apply chaos on the mission clock, watch the parts; returns why the run ended."""
    while True:
        progress.news.wait(0.2)
        progress.news.clear()
        for v in progress.take():
            printer.step(v)
        if chaos_plan.actions and progress.step >= 0:
            for text in _apply_chaos(chaos_plan, progress.step - warm, progress.step, parts, env, session, plan,
                                     out / "chaos.jsonl"):
                progress.note(text)
        killed = {f"companion{a}" for a in chaos_plan.killed()}
        for p in parts:
            if p.name != "bridge" and p.name not in killed and not p.alive():
                raise SitlError(_died(p))
        if not bridge.alive():
            if bridge.proc is not None and bridge.proc.returncode != 0:
                raise SitlError(_died(bridge))
            return RunEnd(f"duration reached: {plan.scenario.duration_steps} steps after {warm} warm-up steps")
        if progress.target_landed_at is not None:
            # mission accomplished: the target's fail-safe put it down. Stop the clock first, so the bridge ends
            # within a step of it (its final clock tick marks the end) and the recorder gets everything up to it
            landed = progress.target_landed_at
            try:
                if bridge.proc is not None:
                    # the bridge process alone (not its group): it finishes the step with its target worker and
                    # publishes its final clock tick, so it counts the steps the report counts
                    bridge.proc.send_signal(signal.SIGTERM)
                    bridge.proc.wait(10.0)
            except subprocess.TimeoutExpired:
                pass
            time.sleep(0.3)
            return RunEnd(f"target landed at step {landed - warm} (its fail-safe after being jammed)")
        if time.monotonic() - wall0 > timeout_s:
            raise SitlError(f"run exceeded its --timeout of {timeout_s:.0f} s at {_at(progress.step, warm)}")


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


def _apply_chaos(chaos: Any, step: int, clock_step: int, parts: list[Part], env: dict[str, str], session: Any,
                 plan: RunPlan, record: Path) -> list[str]:
    """Do what the chaos plan says is due at mission step `step`; returns one note per action for the progress line."""
    from sim_bridge.fault_injection import fault_message

    by_name = {p.name: p for p in parts}
    notes = []
    for d in chaos.due(step):
        part = by_name[f"companion{d.agent}"]
        if d.kind == "kill":
            part.signal_group(signal.SIGKILL)
            if part.proc is not None:
                part.proc.wait(5.0)
            notes.append(f"fault: companion {d.agent} killed (SIGKILL)")
        elif d.kind == "start":
            part.start(env, append=True)
            notes.append(f"fault: companion {d.agent} restarted")
        else:
            session.put(schema.keys.sim_fault(plan.scenario.mission, d.agent),
                        fault_message(d.agent, heartbeat=d.heartbeat, deny_commands=d.deny_commands))
            what = [w for w, on in (("heartbeat silenced", not d.heartbeat), ("commands denied", d.deny_commands)) if on]
            notes.append(f"fault: vehicle {d.agent} {', '.join(what) if what else 'back to normal'}")
        log.info("chaos at step %d: %s", step, d)
        with record.open("a", encoding="utf-8") as f:
            f.write(json.dumps({"step": step, "clock_step": clock_step, "wall": time.time(), "kind": d.kind,
                                "agent": d.agent, "heartbeat": d.heartbeat, "deny_commands": d.deny_commands}) + "\n")
    return notes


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
        "agent_ids": [a.id for a in sc.agents], "goal_m": list(sc.target.goal_m),
        "goal_size_m": list(sc.target.goal_size_m), "area_min_m": list(sc.area.min), "area_max_m": list(sc.area.max),
        "obstacles": [[list(o.min), list(o.max)] for o in sc.obstacles], "start_s": plan.sitl.warmup_s,
        "flavours": [a.flavour for a in sc.agents], "realtime": realtime, "seed": sc.seed,
        "description": getattr(sc, "description", "") or "",
        "weights": _plain(getattr(getattr(sc, "planner", None), "weights", None)),
        "backend": _plain(getattr(sc.planner, "backend", None)), "agent_goal": _plain(getattr(sc.planner, "agent_goal", None)),
        "particles": _plain(getattr(getattr(sc, "estimation", None), "particles", None)),
    }


def _plain(v: Any) -> Any:
    """A model or enum value as JSON-able plain data (the recording's metadata is JSON)."""
    if hasattr(v, "model_dump"):
        return v.model_dump(mode="json")
    return getattr(v, "value", v)
