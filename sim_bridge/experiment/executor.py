"""Sweep trials as Dask tasks: a local cluster on this machine, or any running Dask scheduler.

A trial is one call of the in-process experiment (`runner.run_experiment`, the code the
drones fly, driven over an in-memory transport) and its report summary; the task returns
the summary and the client writes it, so workers need no shared file system and a result
is written once, by one process, keyed by its trial id. A worker that dies (killed,
out of memory, machine lost) loses its running and finished-but-unfetched tasks; the
scheduler reruns them on another worker (at most `distributed.scheduler.allowed-failures`
times, then the trial fails as `KilledWorker`). A trial is a pure function of its scenario
(seeded), so a rerun gives the same result.

The task key is the trial id plus the scenario's sha-256, so two clients submitting the
same trial to one cluster share its result, and a different scenario never does.
"""
from __future__ import annotations

import logging
import os
import socket
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

log = logging.getLogger(__name__)

#: how long a sweep waits for a remote cluster to have at least one worker
WORKER_WAIT_S = 60.0


class SweepRunError(RuntimeError):
    """A trial failed, or the cluster could not be used; the message names the trial or the address."""


@dataclass(frozen=True)
class TrialJob:
    trial_id: str  # "<point>/<k>": unique in the sweep
    key: str  # Dask task key
    scenario: dict[str, Any]  # ScenarioIn.model_dump() of the trial
    sha256: str  # of the scenario (sweep.scenario_sha256)
    path: str  # where the client writes the summary


def run_trial(scenario: dict[str, Any]) -> dict[str, Any]:
    """The task: one closed-loop experiment and its report summary (no file I/O)."""
    from sim_bridge.experiment.runner import run_experiment
    from sim_bridge.experiment.scenario import ScenarioIn
    from sim_bridge.report.report import build_report

    return build_report(run_experiment(ScenarioIn.model_validate(scenario)))["summary"]


def timed_trial(scenario: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """`run_trial` and where and how long it ran (wall and CPU seconds: the CPU time does not grow with load)."""
    wall, cpu = time.perf_counter(), time.process_time()
    summary = run_trial(scenario)
    return summary, {"wall_s": round(time.perf_counter() - wall, 3), "cpu_s": round(time.process_time() - cpu, 3),
                     "worker": f"{socket.gethostname()}:{os.getpid()}"}


@contextmanager
def dask_client(scheduler: str | None, workers: int) -> Iterator[Any]:
    """A client of `scheduler`, or of a local cluster of `workers` single-threaded processes."""
    quiet = logging.getLogger("distributed")  # its INFO chatter (cluster start, clients) is not the sweep's output
    level = quiet.level
    quiet.setLevel(max(logging.WARNING, logging.getLogger().getEffectiveLevel()))
    try:
        with _client(scheduler, workers) as client:
            yield client
    finally:
        quiet.setLevel(level)


@contextmanager
def _client(scheduler: str | None, workers: int) -> Iterator[Any]:
    from distributed import Client, LocalCluster

    if scheduler is None:
        with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                          dashboard_address=None, silence_logs=logging.CRITICAL) as cluster, Client(cluster) as client:
            yield client
        return
    try:
        client = Client(scheduler, timeout="10s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise SweepRunError(f"--scheduler {scheduler}: cannot connect: {exc}") from exc
    with client:
        try:
            client.wait_for_workers(1, timeout=WORKER_WAIT_S)
        except TimeoutError as exc:
            raise SweepRunError(f"--scheduler {scheduler}: no worker joined in {WORKER_WAIT_S:.0f} s") from exc
        yield client


def run_jobs(
    jobs: list[TrialJob], on_result: Callable[[TrialJob, dict[str, Any], dict[str, Any]], None],
    scheduler: str | None = None, workers: int = 2,
) -> None:
    """Run every job as a task; `on_result(job, summary, timing)` once per job, in completion order.

    The first failed trial cancels the rest and raises SweepRunError naming it; the
    results already handed to `on_result` stay (a rerun resumes)."""
    from distributed import as_completed

    with dask_client(scheduler, max(1, min(workers, len(jobs)))) as client:
        futures = {client.submit(timed_trial, j.scenario, key=j.key, retries=0): j for j in jobs}
        try:
            for fut in as_completed(list(futures)):
                job = futures.pop(fut)
                try:  # waits if the result was lost with its worker after it finished: the scheduler reruns it
                    summary, timing = fut.result()
                except Exception as exc:  # the trial's own error, or KilledWorker after repeated worker deaths
                    raise SweepRunError(f"trial {job.trial_id} failed: {type(exc).__name__}: {exc}") from exc
                on_result(job, summary, timing)
                fut.release()
        finally:
            if futures:
                client.cancel(list(futures))
