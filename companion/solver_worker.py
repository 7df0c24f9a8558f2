"""The companion's solver process, fed over one pipe straight from the event loop.

Why not a ProcessPoolExecutor: a call through it crosses three threads of the service
(executor manager, queue feeder, back to the loop) before and after the worker; on a busy
computer each wake-up costs scheduling latency, and in the sequential planning round the
hand-over sits on the critical path of every agent (measured 3.4 ms p50 per solve with 9
companions on 2 cores). Here the loop pickles the call onto the pipe itself and is woken
by the pipe's file descriptor when the answer is there: one wake-up each way.

Calls are serialised (one solver); a cancelled call's late answer is recognised by its
sequence number and dropped. A dead worker (EOF on the pipe) fails the pending call and
every later one with `WorkerError`, which the service treats like a solver error (hold).
"""
from __future__ import annotations

import asyncio
import multiprocessing
import os
from collections.abc import Callable
from typing import Any


class WorkerError(RuntimeError):
    """The solver process is gone or sent something that is not an answer."""


def _serve(conn: Any, nice: int) -> None:
    """The worker's loop: (seq, fn, args) in, (seq, ok, value) out, until the pipe closes."""
    if nice:
        try:
            os.nice(nice)  # planning yields the CPU to the setpoint stream and the peer I/O
        except OSError:
            pass
    while True:
        try:
            seq, fn, args = conn.recv()
        except (EOFError, OSError, KeyboardInterrupt):
            return
        try:
            out: tuple[int, bool, Any] = (seq, True, fn(*args))
        except Exception as exc:  # noqa: BLE001 - every failure goes back to the caller
            out = (seq, False, exc)
        try:
            conn.send(out)
        except Exception as exc:  # noqa: BLE001 - e.g. an exception that cannot be pickled
            try:
                conn.send((seq, False, RuntimeError(f"{type(exc).__name__}: {exc}")))
            except (EOFError, OSError):
                return


class SolverWorker:
    """One spawned solver process; `await worker.call(fn, *args)` runs fn(*args) in it."""

    def __init__(self, nice: int = 0) -> None:
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe(duplex=True)
        self._proc = ctx.Process(target=_serve, args=(child, nice), daemon=True, name="trackjam-solver")
        self._proc.start()
        child.close()
        self._seq = 0
        self._lock = asyncio.Lock()
        self._dead: str | None = None

    @property
    def pid(self) -> int | None:
        return self._proc.pid

    async def call(self, fn: Callable[..., Any], *args: Any) -> Any:
        async with self._lock:
            if self._dead is not None:
                raise WorkerError(self._dead)
            loop = asyncio.get_running_loop()
            self._seq += 1
            seq = self._seq
            fut: asyncio.Future[Any] = loop.create_future()
            fd = self._conn.fileno()

            def readable() -> None:
                while self._conn.poll():
                    try:
                        got = self._conn.recv()
                    except (EOFError, OSError) as exc:
                        self._dead = f"solver process ended ({type(exc).__name__}, exit code {self._proc.exitcode})"
                        break
                    if not (isinstance(got, tuple) and len(got) == 3):
                        self._dead = "solver process sent something that is not an answer"
                        break
                    if got[0] != seq:
                        continue  # the late answer of a cancelled call
                    if not fut.done():
                        if got[1]:
                            fut.set_result(got[2])
                        else:
                            fut.set_exception(got[2] if isinstance(got[2], BaseException) else WorkerError(str(got[2])))
                    return
                if self._dead is not None and not fut.done():
                    fut.set_exception(WorkerError(self._dead))

            try:
                self._conn.send((seq, fn, args))
            except (OSError, EOFError) as exc:
                self._dead = f"solver process unreachable: {exc}"
                raise WorkerError(self._dead) from None
            loop.add_reader(fd, readable)
            try:
                return await fut
            finally:
                loop.remove_reader(fd)

    def close(self) -> None:
        try:
            self._conn.close()
        except OSError:
            pass
        if self._proc.is_alive():
            self._proc.terminate()
        self._proc.join(timeout=2.0)
        if self._proc.is_alive():
            self._proc.kill()
