"""Sweeps on a real Dask cluster: a scheduler and two worker processes on loopback, started here.

A worker SIGKILLed mid-sweep loses its running (and finished, not yet fetched) trials; the scheduler
reruns them on the other worker, and every trial is written exactly once with the result a direct
in-process run gives. A sweep interrupted half-way resumes: the rerun computes only the missing trials.
Tiny trials (2 agents, 4 steps, horizon 3, 100 particles) keep this short on a shared 2-core machine.
"""
from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import pytest

from sim_bridge.experiment.executor import run_trial
from sim_bridge.experiment.sweep import Sweep, load_sweep, pending_trials, run_sweep

distributed = pytest.importorskip("distributed")

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]
log = logging.getLogger(__name__)
ROOT = Path(__file__).resolve().parents[2]
BASE = ROOT / "tests" / "data" / "short_scenario.toml"
TRIALS = 5
SETS = ["estimation.particles=100", "planner.backend=bnb"]


def _sweep(tmp_path: Path) -> Sweep:
    p = tmp_path / "cluster_sweep.toml"
    p.write_text(f"""schema_version = 1
name = "cluster"
base_scenario = "{BASE}"
trials = {TRIALS}
seed = 5
duration_steps = 4
horizon = 3

[sampling]
agent_radius_m = 25.0

[[configs]]
name = "a"
agents = 2
w1 = 10.0
w2 = 2.0

[[configs]]
name = "b"
agents = 2
w1 = 2.0
w2 = 10.0
""", encoding="utf-8")
    return load_sweep(p).with_overrides(SETS)


@pytest.fixture
def cluster(tmp_path: Path) -> Iterator[tuple[str, dict[str, subprocess.Popen[bytes]]]]:
    """`dask scheduler` and two single-threaded `dask worker --no-nanny` processes (a kill is a real loss)."""
    info = tmp_path / "scheduler.json"
    logs = tmp_path / "logs"
    logs.mkdir()
    procs: list[subprocess.Popen[bytes]] = []

    def spawn(name: str, args: list[str]) -> subprocess.Popen[bytes]:
        with (logs / f"{name}.log").open("wb") as fh:
            proc = subprocess.Popen([sys.executable, "-m", *args], cwd=ROOT, stdout=fh, stderr=subprocess.STDOUT,
                                    start_new_session=True)
        procs.append(proc)
        return proc

    try:
        spawn("scheduler", ["distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", "0",
                            "--no-dashboard", "--scheduler-file", str(info)])
        deadline = time.monotonic() + 60
        while not info.is_file() and time.monotonic() < deadline:
            time.sleep(0.1)  # polling for the scheduler's file: no event to wait on across processes
        address = json.loads(info.read_text(encoding="utf-8"))["address"]
        workers = {name: spawn(name, ["distributed.cli.dask_worker", "--scheduler-file", str(info), "--name", name,
                                      "--nthreads", "1", "--no-nanny", "--no-dashboard", "--host", "127.0.0.1",
                                      "--death-timeout", "60"])
                   for name in ("w1", "w2")}
        with distributed.Client(address, timeout="30s") as client:
            client.wait_for_workers(2, timeout=90)
        yield address, workers
    finally:
        for proc in reversed(procs):  # workers first: a worker whose scheduler is gone waits to reconnect
            if proc.poll() is None:
                proc.terminate()
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def _untimed(summary: dict[str, object]) -> dict[str, object]:
    return {k: v for k, v in summary.items() if k not in ("solve_ms", "trial")}


def test_worker_sigkill_mid_sweep_every_trial_once(tmp_path: Path, cluster: tuple[str, dict]) -> None:
    address, workers = cluster
    sweep, out = _sweep(tmp_path), tmp_path / "out"
    jobs = {j.key: j for j in pending_trials(sweep, out, TRIALS)[0]}
    written: list[str] = []
    lost: set[str] = set()
    times: dict[str, float] = {}
    with distributed.Client(address, timeout="30s") as watcher:
        names = {w["name"]: a for a, w in watcher.scheduler_info()["workers"].items()}

        def on_progress(done: int, total: int) -> None:
            if done == 1 and not lost:  # after the first result: kill a worker that holds trials
                processing, memory = watcher.processing(), watcher.has_what()
                name = max(workers, key=lambda n: len(processing.get(names[n], ())))
                addr = names[name]
                fetched = {k for k, j in jobs.items() if j.trial_id in written}
                lost.update(set(processing.get(addr, ())) | set(memory.get(addr, ())) - fetched)
                os.kill(workers[name].pid, signal.SIGKILL)
                workers[name].wait(timeout=10)
                times["kill"] = time.monotonic()

        t0 = time.monotonic()
        table = run_sweep(sweep, out, max_trials=TRIALS, progress=on_progress, figures=False, scheduler=address,
                          on_trial=written.append)
        wall = time.monotonic() - t0
        assert len(watcher.scheduler_info()["workers"]) == 1  # the kill took: one worker ran the rest
    assert lost and lost <= set(jobs)
    counts = Counter(written)
    assert sorted(counts) == sorted(j.trial_id for j in jobs.values()) and set(counts.values()) == {1}
    files = sorted((out / "trials").rglob("*.json"))
    assert len(files) == len(jobs)
    for f in files:
        trial = json.loads(f.read_text(encoding="utf-8"))["trial"]
        assert trial["id"] == f"{f.parent.name}/{f.stem}"
    assert [r["trials"] for r in table] == [TRIALS, TRIALS]
    # a rerun trial gives what a direct in-process run of its scenario gives
    for key in sorted(lost)[:2]:
        job = jobs[key]
        assert _untimed(json.loads(Path(job.path).read_text(encoding="utf-8"))) == _untimed(run_trial(job.scenario))
    log.info("worker kill: %d trials, %d lost with the worker and rerun, sweep %.1f s, %.1f s after the kill",
             len(jobs), len(lost), wall, time.monotonic() - times["kill"])


class _Interrupt(Exception):
    pass


def test_interrupted_sweep_resumes_only_the_missing_trials(tmp_path: Path, cluster: tuple[str, dict]) -> None:
    address, _ = cluster
    sweep, out = _sweep(tmp_path), tmp_path / "out"
    first: list[str] = []

    def stop_half_way(done: int, total: int) -> None:
        if done >= total // 2:
            raise _Interrupt

    with pytest.raises(_Interrupt):
        run_sweep(sweep, out, progress=stop_half_way, figures=False, scheduler=address, on_trial=first.append)
    kept = {p: p.stat().st_mtime_ns for p in (out / "trials").rglob("*.json")}
    assert len(kept) == len(first) == TRIALS and not list((out / "trials").rglob("*.tmp"))
    second: list[str] = []
    seen: list[tuple[int, int]] = []
    table = run_sweep(sweep, out, progress=lambda d, t: seen.append((d, t)), figures=True, scheduler=address,
                      on_trial=second.append)
    assert seen[0] == (TRIALS, 2 * TRIALS) and seen[-1] == (2 * TRIALS, 2 * TRIALS)
    assert set(first).isdisjoint(second) and len(set(first) | set(second)) == 2 * TRIALS == len(first) + len(second)
    assert {p: p.stat().st_mtime_ns for p in kept} == kept  # finished trials untouched
    assert [r["trials"] for r in table] == [TRIALS, TRIALS] and (out / "cluster.png").is_file()
