"""The companion's solver process over its pipe: answers, errors, a cancelled call, a dead worker."""
from __future__ import annotations

import asyncio
import math
import os
import signal
import time

import pytest

from companion.solver_worker import SolverWorker, WorkerError


def _slow_sqrt(x: float, delay: float) -> float:
    time.sleep(delay)
    return math.sqrt(x)


def _nice_now() -> int:
    return os.nice(0)


def test_answers_errors_cancellation_and_a_dead_worker() -> None:
    async def main() -> None:
        w = SolverWorker(nice=5)
        try:
            assert await w.call(math.sqrt, 16.0) == 4.0
            assert await w.call(_nice_now) >= 5  # the solver runs below the service's priority
            with pytest.raises(ValueError):
                await w.call(math.sqrt, -1.0)  # the worker's exception comes back as itself
            # a call cancelled mid-solve: its late answer must not become the next call's answer
            with pytest.raises(asyncio.TimeoutError):
                await asyncio.wait_for(w.call(_slow_sqrt, 9.0, 0.5), 0.1)
            assert await w.call(_slow_sqrt, 25.0, 0.0) == 5.0
            assert w.pid is not None
            os.kill(w.pid, signal.SIGKILL)
            with pytest.raises(WorkerError, match="ended|unreachable"):
                await asyncio.wait_for(w.call(math.sqrt, 4.0), 10.0)
            with pytest.raises(WorkerError):  # and stays failed: the service holds rather than waiting forever
                await w.call(math.sqrt, 4.0)
        finally:
            w.close()

    asyncio.run(main())
