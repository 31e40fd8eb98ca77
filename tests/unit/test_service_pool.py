"""The bounded process pool: admission, overrun kill, dead workers, slot accounting.

The calls run stdlib functions in real worker processes (time.sleep as a solve that takes
long, os._exit as a worker that dies), so these test the pool itself, not a solver.
"""

from __future__ import annotations

import asyncio
import math
import os
import time
from collections.abc import Iterator
from typing import Any

import pytest

from service.pool import (
    Cancelled,
    Saturated,
    SolveOverrun,
    WorkerLost,
    WorkerPool,
)


@pytest.fixture(scope="module")
def pool() -> Iterator[WorkerPool]:
    p = WorkerPool(workers=1, max_queue=1, start_method="spawn")
    p.start()
    yield p
    p.shutdown()


async def _idle(pool: WorkerPool, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while pool.in_flight and time.monotonic() < deadline:
        await asyncio.sleep(0.02)
    assert pool.in_flight == 0


async def test_runs_a_call_in_another_process(pool: WorkerPool) -> None:
    assert await pool.run(math.sqrt, 9.0) == 3.0
    assert await pool.run(os.getpid) != os.getpid()
    # workers get single-threaded BLAS unless the environment says otherwise
    blas_threads = await pool.run(os.getenv, "OPENBLAS_NUM_THREADS")
    assert blas_threads is not None and blas_threads == os.environ["OPENBLAS_NUM_THREADS"]
    await _idle(pool)


async def test_exceptions_of_the_call_are_reraised(pool: WorkerPool) -> None:
    with pytest.raises(ValueError, match="math domain error"):
        await pool.run(math.sqrt, -1.0)
    await _idle(pool)


async def test_full_pool_refuses_at_once_and_recovers(pool: WorkerPool) -> None:
    assert pool.capacity == 2
    running = [asyncio.create_task(pool.run(time.sleep, 0.5)) for _ in range(2)]
    await asyncio.sleep(0.05)
    assert pool.busy == 1 and pool.queued == 1
    t0 = time.monotonic()
    with pytest.raises(Saturated):
        await pool.run(math.sqrt, 4.0)
    assert time.monotonic() - t0 < 0.1  # refused, not queued
    await asyncio.gather(*running)
    await _idle(pool)
    assert await pool.run(math.sqrt, 4.0) == 2.0


async def test_slot_is_held_until_the_process_finishes_even_if_the_caller_leaves(
    pool: WorkerPool,
) -> None:
    task = asyncio.create_task(pool.run(time.sleep, 0.6))
    await asyncio.sleep(0.1)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    assert pool.in_flight == 1  # still running in its process: still counts
    await _idle(pool)


async def test_overrun_kills_the_worker_and_the_pool_recovers(pool: WorkerPool) -> None:
    t0 = time.monotonic()
    with pytest.raises(SolveOverrun):
        await pool.run(time.sleep, 30.0, timeout_s=0.5)
    assert time.monotonic() - t0 < 5.0
    await _idle(pool)
    assert pool.is_usable
    assert await pool.run(math.sqrt, 16.0) == 4.0


async def test_a_dying_worker_is_reported_and_replaced(pool: WorkerPool) -> None:
    with pytest.raises(WorkerLost):
        await pool.run(os._exit, 3)
    await _idle(pool)
    assert await pool.run(math.sqrt, 25.0) == 5.0
    assert pool.is_usable


def test_fork_is_refused() -> None:
    with pytest.raises(ValueError, match="never 'fork'"):
        WorkerPool(workers=1, max_queue=0, start_method="fork")


async def test_shutdown_with_kill_does_not_wait_out_a_running_call() -> None:
    p = WorkerPool(workers=1, max_queue=0)
    p.start()
    task = asyncio.create_task(p.run(time.sleep, 30.0))
    while p.busy < 1:
        await asyncio.sleep(0.02)
    t0 = time.monotonic()
    p.shutdown(kill=True)
    assert time.monotonic() - t0 < 10.0
    assert not p.is_usable
    with pytest.raises(WorkerLost):
        await task


def report_progress(shares: list[float], *, progress: Any) -> str:
    """A call that reports the given shares (in a worker process)."""
    for share in shares:
        progress(share)
        time.sleep(0.01)
    return "done"


async def test_progress_reports_reach_the_caller(pool: WorkerPool) -> None:
    seen: list[float] = []
    result = await pool.run(report_progress, [0.001, 0.25, 0.5, 1.0], progress=seen.append)
    assert result == "done"
    for _ in range(100):  # the last reports travel through a queue: let them arrive
        if seen and seen[-1] == 1.0:
            break
        await asyncio.sleep(0.02)
    assert seen == [0.001, 0.25, 0.5, 1.0]
    await _idle(pool)


def sleep_then_pid(seconds: float, *, progress: Any) -> int:
    """A call that says it started (a report of 0.5), takes ``seconds`` [s] and says which
    process ran it."""
    progress(0.5)
    time.sleep(seconds)
    return os.getpid()


async def _until(flag: asyncio.Event) -> None:
    await asyncio.wait_for(flag.wait(), timeout=60.0)


@pytest.mark.parametrize(("how", "start_method"), [("cancel", "spawn"),
                                                   ("overrun", "forkserver")])
async def test_stopping_a_running_call_ends_only_its_own_process(how: str, start_method: str
                                                                 ) -> None:
    """A cancel or an overrun kills the offending call's worker and nothing else: the call
    beside it finishes in its process and is not told it was interrupted (it used to be:
    the whole pool was killed, and every other solve in flight had to start again)."""
    p = WorkerPool(workers=2, max_queue=0, start_method=start_method)
    p.start()
    try:
        cancel = asyncio.Event()
        bystander_started, victim_started = asyncio.Event(), asyncio.Event()
        bystander = asyncio.create_task(p.run(
            sleep_then_pid, 3.0, progress=lambda _: bystander_started.set()))
        victim = asyncio.create_task(p.run(
            sleep_then_pid, 30.0, progress=lambda _: victim_started.set(), cancel=cancel,
            timeout_s=0.5 if how == "overrun" else None))
        await _until(bystander_started)
        await _until(victim_started)
        t0 = time.monotonic()
        if how == "cancel":
            cancel.set()
            with pytest.raises(Cancelled):
                await victim
        else:
            with pytest.raises(SolveOverrun):
                await victim
        assert time.monotonic() - t0 < 5.0
        assert not bystander.done()
        pid = await bystander  # not Interrupted, not WorkerLost
        assert isinstance(pid, int) and pid != os.getpid()
        await _idle(p)
        assert await p.run(math.sqrt, 36.0) == 6.0
    finally:
        p.shutdown(kill=True)


async def test_cancelling_a_queued_call_leaves_the_running_one_alone(pool: WorkerPool) -> None:
    running = asyncio.create_task(pool.run(time.sleep, 0.5))
    cancel = asyncio.Event()
    waiting = asyncio.create_task(pool.run(math.sqrt, 4.0, cancel=cancel))
    await asyncio.sleep(0.1)
    cancel.set()
    with pytest.raises(Cancelled):
        await waiting
    assert await running is None
    await _idle(pool)


async def test_an_overrun_is_stopped_even_when_nobody_awaits_it(pool: WorkerPool) -> None:
    """The overrun clock is the pool's: a caller that went away (a disconnected client's
    solve, a stopped job) does not leave a runaway call holding its worker."""
    assert await pool.run(math.sqrt, 1.0) == 1.0  # its worker is up
    started = asyncio.Event()
    caller = asyncio.create_task(pool.run(
        sleep_then_pid, 30.0, progress=lambda _: started.set(), timeout_s=0.5))
    await asyncio.wait_for(started.wait(), timeout=60.0)
    caller.cancel()
    with pytest.raises(asyncio.CancelledError):
        await caller
    t0 = time.monotonic()
    await _idle(pool, timeout_s=15.0)  # the 30 s call was stopped at its limit
    assert time.monotonic() - t0 < 15.0
    assert await pool.run(math.sqrt, 49.0) == 7.0
