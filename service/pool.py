"""The bounded process pool that runs every solve off the event loop.

Solves are CPU-bound and may take seconds: they run in a ``ProcessPoolExecutor`` (so they
use every core and a runaway one can be killed), started with ``spawn`` or ``forkserver``,
never ``fork`` (forking a process that already runs threads, as uvicorn's does, can deadlock
the child). Admission is bounded: at most ``workers + max_queue`` solves are running or
waiting at once; one more is refused at once with :class:`Saturated` (the route answers 503
with ``Retry-After``) instead of growing an unbounded backlog.

The slot of a solve is released when its process finishes, not when the awaiting request
goes away, so a client that disconnects cannot make the pool take more work than it has
cores for.
"""

from __future__ import annotations

import asyncio
import logging
import multiprocessing
import os
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, TypeVar

T = TypeVar("T")

_POLL_S = 0.25  # [s] how often a waiting solve checks for an overrun

log = logging.getLogger(__name__)


class Saturated(Exception):
    """Every worker is busy and the queue is full: try again later."""


class WorkerLost(Exception):
    """The process running a solve died or was killed (crash, memory, overrun)."""


class SolveOverrun(WorkerLost):
    """A solve ran past its time limit plus the grace period and was killed."""


def _warm_up() -> None:
    """Import the numerical core in each new worker and build the subproblems of the sizes
    in use on this machine (solvers.subproblem.warm_up), so a solve pays for neither."""
    from solvers.subproblem import warm_up

    warm_up()


def _noop() -> None:
    return None


class WorkerPool:
    """A process pool with bounded admission.

    Parameters
    ----------
    workers : number of solver processes.
    max_queue : solves that may wait for a free worker beyond the running ones.
    start_method : ``"spawn"`` or ``"forkserver"``.
    blas_threads : BLAS/OpenMP threads per worker process (None: leave the environment as
        is). One by default: the pool already uses every core, and several BLAS threads per
        process on small matrices make each solve many times slower, not faster.
    """

    def __init__(
        self,
        workers: int,
        max_queue: int,
        start_method: str = "spawn",
        blas_threads: int | None = 1,
    ) -> None:
        if start_method not in ("spawn", "forkserver"):
            raise ValueError("start_method must be 'spawn' or 'forkserver' (never 'fork')")
        self.workers = workers
        self.capacity = workers + max_queue
        self._context = multiprocessing.get_context(start_method)
        self._executor: ProcessPoolExecutor | None = None
        self._in_flight = 0
        self._blas_threads = blas_threads

    # ----------------------------------------------------------------- lifecycle
    def start(self) -> None:
        """Create the executor and start its processes in the background (not blocking)."""
        if self._blas_threads is not None:
            # read by the BLAS libraries when a new process loads them; this process has
            # loaded its own already, so only the workers are affected (an explicit setting
            # in the environment wins)
            for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
                os.environ.setdefault(name, str(self._blas_threads))
        self._executor = ProcessPoolExecutor(
            max_workers=self.workers, mp_context=self._context, initializer=_warm_up
        )
        # Processes are spawned on demand, one per submit that finds none idle: one no-op per
        # worker starts them all now, so the first solves do not wait for a process start.
        for _ in range(self.workers):
            self._executor.submit(_noop)

    def shutdown(self, *, kill: bool = False) -> None:
        """Stop the pool: queued calls are cancelled; running ones finish, or with ``kill``
        their processes are killed (a stopping server stores nothing of them anyway, and
        should not wait out a long solve)."""
        executor, self._executor = self._executor, None
        if executor is None:
            return
        if kill:
            for process in list(getattr(executor, "_processes", {}).values()):
                process.kill()
        executor.shutdown(wait=True, cancel_futures=True)

    def _kill(self) -> None:
        """Kill every worker process and start a fresh pool.

        ``ProcessPoolExecutor`` cannot stop one running task; killing its processes is the only
        way to stop a runaway solve. The other solves in flight then fail with WorkerLost.
        """
        executor, self._executor = self._executor, None
        if executor is not None:
            # _processes is private but stable since 3.2; Python 3.14 adds terminate_workers()
            for process in list(getattr(executor, "_processes", {}).values()):
                process.kill()
            executor.shutdown(wait=False, cancel_futures=True)
        self.start()

    # ----------------------------------------------------------------- state
    @property
    def is_usable(self) -> bool:
        """True while the pool accepts work (started, not broken)."""
        ex = self._executor
        return ex is not None and not getattr(ex, "_broken", False)

    @property
    def in_flight(self) -> int:
        return self._in_flight

    @property
    def busy(self) -> int:
        return min(self._in_flight, self.workers)

    @property
    def queued(self) -> int:
        return max(0, self._in_flight - self.workers)

    # ----------------------------------------------------------------- work
    async def run(self, fn: Callable[..., T], *args: Any, timeout_s: float | None = None) -> T:
        """Run ``fn(*args)`` in a worker process and await its result.

        Raises Saturated when the pool is full, SolveOverrun when the call takes longer than
        ``timeout_s`` [s] (its worker is killed), WorkerLost when a worker dies; whatever
        ``fn`` raises is re-raised here.
        """
        if self._in_flight >= self.capacity:
            raise Saturated
        if not self.is_usable:
            self._kill()  # a broken pool (a worker died) is replaced, not reported forever
        assert self._executor is not None
        loop = asyncio.get_running_loop()
        self._in_flight += 1
        try:
            future: Future[T] = self._executor.submit(fn, *args)
        except (BrokenProcessPool, RuntimeError) as exc:
            self._in_flight -= 1
            raise WorkerLost(str(exc)) from exc

        def _release(_: Future[T]) -> None:
            try:
                loop.call_soon_threadsafe(self._release)
            except RuntimeError:  # the loop is gone (app stopped): nobody else counts now
                self._release()

        future.add_done_callback(_release)
        # Not awaited directly: asyncio.wait leaves the future alone when the awaiting request
        # is cancelled, and polling lets the overrun clock start only once the call is
        # running, not while it waits in the queue.
        waiter = asyncio.wrap_future(future)
        started_at: float | None = None
        while True:
            done, _ = await asyncio.wait({waiter}, timeout=_POLL_S)
            if done:
                break
            if timeout_s is None:
                continue
            if started_at is None and future.running():
                started_at = loop.time()
            if started_at is not None and loop.time() - started_at > timeout_s:
                log.warning("a solve overran its limit (%.1f s); killing the workers", timeout_s)
                self._kill()
                raise SolveOverrun(f"the solve ran longer than {timeout_s:.3g} s and was stopped")
        try:
            return waiter.result()
        except BrokenProcessPool as exc:
            raise WorkerLost("a worker process died during the solve") from exc

    def _release(self) -> None:
        self._in_flight -= 1
