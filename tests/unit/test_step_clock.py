"""The clocks' `sleep_until`: a fake clock jumps to the deadline; a lock-step sim clock waits for the bridge."""
from __future__ import annotations

import asyncio
import time

import pytest

from companion.clock import FakeClock, MonotonicClock, SimTime


def test_fake_clock_jumps_to_the_deadline_and_never_goes_back() -> None:
    c = FakeClock(5.0)
    w0 = time.monotonic()
    asyncio.run(c.sleep_until(3600.0))
    assert c.now() == 3600.0 and time.monotonic() - w0 < 1.0
    asyncio.run(c.sleep_until(10.0))  # a past deadline returns at once
    assert c.now() == 3600.0
    with pytest.raises(ValueError):
        c.set(1.0)


def test_lockstep_sim_time_sleeps_until_the_bridge_sets_the_time() -> None:
    c = SimTime()

    async def main() -> list[float]:
        seen: list[float] = []

        async def sleeper() -> None:
            await c.sleep_until(2.0)
            seen.append(c.now())

        task = asyncio.create_task(sleeper())
        await asyncio.sleep(0.01)
        c.set(1.0)
        await asyncio.sleep(0.01)
        assert not seen  # 1.0 < 2.0: still asleep
        c.set(2.0)
        await asyncio.wait_for(task, 1.0)
        return seen

    assert asyncio.run(main()) == [2.0]


def test_monotonic_clock_sleeps_real_time() -> None:
    c = MonotonicClock()
    t = c.now() + 0.02
    asyncio.run(c.sleep_until(t))
    assert c.now() >= t
