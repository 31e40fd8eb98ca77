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

A call may report progress (``run(..., progress=callback)``: the function is called with a
``progress=`` keyword that sends the share done through a queue to this process) and may be
cancelled (``run(..., cancel=event)``). ``ProcessPoolExecutor`` cannot stop one running call:
cancelling or stopping an overrun one kills every worker and starts a fresh pool, and the
other calls that were in flight then fail with :class:`Interrupted`, which says that they
did nothing wrong and may simply be submitted again.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import multiprocessing
import os
import queue
import signal
import threading
import weakref
from collections.abc import Callable, Sequence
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


class Interrupted(WorkerLost):
    """The call's worker was killed to stop *another* call (an overrun or a cancellation):
    nothing is wrong with this one, and submitting it again is safe."""


class Cancelled(Exception):
    """The call was cancelled through its ``cancel`` event (its worker stopped, if running)."""


ProgressCallback = Callable[[float], None]

# In each worker process: the queue that carries progress reports to the service process,
# set by the pool's initializer (a multiprocessing queue is handed over at process start).
_progress_queue: Any = None
_MIN_PROGRESS_STEP = 0.01  # [-] smaller increments are not worth a message
_WARM = -2.0  # a worker's report (token 0, no call) that it finished warming up


_WORKER_NICENESS = 5  # [-] added to each worker's niceness: see _warm_up
# [s] how long a call handed to a process may go without its start report before its overrun
# clock starts anyway: more than a worker's set-up (compiling the kernels on a fresh install)
_START_REPORT_WAIT_S = 120.0


def _warm_up(progress_queue: Any = None, segments: Sequence[int] = ()) -> None:
    """Set up a new worker: lower its scheduling priority, import the numerical core, compile
    its kernels (solvers.forward.compile_kernels) and build the subproblems of the sizes in
    use on this machine (solvers.subproblem.warm_up), so the first solve pays for none of it.

    The workers keep every core busy while a sweep runs; a little lower priority lets the
    service process (polls of jobs, storing results) take a core the moment it needs one,
    so it stays responsive and keeps the workers fed, at no cost to throughput.
    """
    global _progress_queue
    _progress_queue = progress_queue
    # Ctrl-C in a terminal reaches the whole process group: the service stops its workers
    # itself, and a worker interrupted on its own would only print a traceback and break the pool
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    with contextlib.suppress(OSError):
        os.nice(_WORKER_NICENESS)
    from solvers.forward import compile_kernels
    from solvers.subproblem import precompile, warm_up

    compile_kernels()
    warm_up()
    for n in segments:  # the common sizes, compiled on a fresh machine, else loaded
        with contextlib.suppress(ValueError):
            precompile(n)
    if progress_queue is not None:
        progress_queue.put_nowait((0, _WARM))


def _tracked(token: int, with_progress: bool, fn: Callable[..., T], *args: Any) -> T:
    """Run ``fn(*args)`` in a worker, telling the service when it starts (``(token, -1.0)``)
    and, ``with_progress``, the share done (``(token, share)``) as ``progress=`` reports it."""
    if _progress_queue is not None:
        _progress_queue.put_nowait((token, -1.0))
    if not with_progress:
        return fn(*args)
    last = -1.0

    def report(share: float) -> None:
        nonlocal last
        if _progress_queue is not None and (share >= 1.0 or share - last >= _MIN_PROGRESS_STEP):
            last = share
            _progress_queue.put_nowait((token, float(share)))

    return fn(*args, progress=report)


def _noop() -> None:
    return None


def _discard(waiter: asyncio.Future[Any]) -> None:
    """Nobody will await this call's outcome (it was stopped): retrieve it when it comes, so
    that asyncio does not report an exception that was never retrieved."""
    waiter.add_done_callback(lambda f: f.cancelled() or f.exception())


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
        warm_segments: Sequence[int] = (),
    ) -> None:
        if start_method not in ("spawn", "forkserver"):
            raise ValueError("start_method must be 'spawn' or 'forkserver' (never 'fork')")
        self.workers = workers
        self.capacity = workers + max_queue
        self._context = multiprocessing.get_context(start_method)
        self._executor: ProcessPoolExecutor | None = None
        self._in_flight = 0
        self._blas_threads = blas_threads
        self._warm_segments = tuple(warm_segments)
        self._warm = 0  # workers of the current executor that finished warming up
        self._closed = False
        # executors this pool killed on purpose: their other calls end Interrupted
        self._sacrificed: weakref.WeakSet[ProcessPoolExecutor] = weakref.WeakSet()
        self._tokens = itertools.count(1)
        self._listeners: dict[int, Callable[[float], None]] = {}
        self._started: set[int] = set()  # tokens of calls running in a process
        self._kill_on_start: set[int] = set()  # cancelled while queued in a process's queue
        self._loop: asyncio.AbstractEventLoop | None = None
        self._progress_queue: Any = None
        self._progress_stop: threading.Event | None = None

    # ----------------------------------------------------------------- lifecycle
    def start(self) -> None:
        """Create the executor and start its processes in the background (not blocking)."""
        if self._blas_threads is not None:
            # read by the BLAS libraries when a new process loads them; this process has
            # loaded its own already, so only the workers are affected (an explicit setting
            # in the environment wins)
            for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
                os.environ.setdefault(name, str(self._blas_threads))
        self._closed = False
        self._start_progress_reader()
        self._executor = ProcessPoolExecutor(
            max_workers=self.workers,
            mp_context=self._context,
            initializer=_warm_up,
            initargs=(self._progress_queue, self._warm_segments),
        )
        # Processes are spawned on demand, one per submit that finds none idle: one no-op per
        # worker starts them all now, so the first solves do not wait for a process start.
        for _ in range(self.workers):
            self._executor.submit(_noop)

    def shutdown(self, *, kill: bool = False) -> None:
        """Stop the pool: queued calls are cancelled; running ones finish, or with ``kill``
        their processes are killed (a stopping server stores nothing of them anyway, and
        should not wait out a long solve)."""
        self._closed = True
        executor, self._executor = self._executor, None
        if executor is None:
            return
        if kill:
            for process in list(getattr(executor, "_processes", {}).values()):
                process.kill()
        executor.shutdown(wait=True, cancel_futures=True)
        self._stop_progress_reader()

    def _kill(self) -> None:
        """Kill every worker process and start a fresh pool.

        ``ProcessPoolExecutor`` cannot stop one running task; killing its processes is the only
        way to stop a runaway solve. The other solves in flight then fail with WorkerLost.
        """
        executor, self._executor = self._executor, None
        if executor is not None:
            self._sacrificed.add(executor)
            # _processes is private but stable since 3.2; Python 3.14 adds terminate_workers()
            for process in list(getattr(executor, "_processes", {}).values()):
                process.kill()
            executor.shutdown(wait=False, cancel_futures=True)
        # a process killed while writing to the progress queue may leave it corrupt: a new
        # pool gets a new queue (and reports still buffered in the old one are dropped)
        self._stop_progress_reader()
        self.start()

    # ----------------------------------------------------------------- progress
    def _start_progress_reader(self) -> None:
        self._stop_progress_reader()
        self._warm = 0  # a new queue serves new processes, none of them warm yet
        channel = self._context.Queue()
        stop = threading.Event()
        self._progress_queue, self._progress_stop = channel, stop
        threading.Thread(
            target=self._read_progress, args=(channel, stop), name="pool-progress", daemon=True
        ).start()

    def _stop_progress_reader(self) -> None:
        if self._progress_stop is not None:
            self._progress_stop.set()
        self._progress_queue = self._progress_stop = None

    def _read_progress(self, channel: Any, stop: threading.Event) -> None:
        """Forward ``(token, share)`` reports to the listeners (a thread of this process)."""
        while not stop.is_set():
            try:
                token, share = channel.get(timeout=0.2)
            except queue.Empty:
                continue
            except (EOFError, OSError, ValueError):  # the queue was torn down
                return
            if share == _WARM:
                self._warm += 1
                continue
            if share < 0:  # the call started in a process
                if token in self._kill_on_start and self._loop is not None:
                    self._kill_on_start.discard(token)
                    with contextlib.suppress(RuntimeError):
                        self._loop.call_soon_threadsafe(self._kill_cancelled)
                    continue
                self._started.add(token)
                continue
            listener = self._listeners.get(token)
            if listener is not None:
                listener(share)

    def _kill_cancelled(self) -> None:
        log.info("a cancelled call started; restarting the workers to stop it")
        self._kill()

    # ----------------------------------------------------------------- state
    @property
    def is_usable(self) -> bool:
        """True while the pool accepts work (started, not broken)."""
        ex = self._executor
        return ex is not None and not getattr(ex, "_broken", False)

    @property
    def warm_workers(self) -> int:
        """Workers that finished warming up (kernels compiled, common subproblems built)."""
        return min(self._warm, self.workers)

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
    async def run(
        self,
        fn: Callable[..., T],
        *args: Any,
        timeout_s: float | None = None,
        progress: ProgressCallback | None = None,
        cancel: asyncio.Event | None = None,
    ) -> T:
        """Run ``fn(*args)`` in a worker process and await its result.

        With ``progress``, ``fn`` is called as ``fn(*args, progress=report)`` and every share
        it reports reaches ``progress`` on this event loop. Setting ``cancel`` stops the call
        (Cancelled is raised); if it is already running, every worker is killed to stop it.

        Raises Saturated when the pool is full, SolveOverrun when the call takes longer than
        ``timeout_s`` [s] (its worker is killed), Interrupted when another call's overrun or
        cancellation killed its worker, WorkerLost when a worker dies; whatever ``fn``
        raises is re-raised here.
        """
        if self._closed:
            raise WorkerLost("the worker pool is shut down")
        if self._in_flight >= self.capacity:
            raise Saturated
        if not self.is_usable:
            self._kill()  # a broken pool (a worker died) is replaced, not reported forever
        executor = self._executor
        assert executor is not None
        loop = asyncio.get_running_loop()
        self._loop = loop
        token = next(self._tokens)
        if progress is not None:
            report = progress

            def _forward(share: float) -> None:
                with contextlib.suppress(RuntimeError):  # the loop is gone
                    loop.call_soon_threadsafe(report, share)

            self._listeners[token] = _forward
        self._in_flight += 1
        try:
            future: Future[T] = executor.submit(_tracked, token, progress is not None, fn, *args)
        except (BrokenProcessPool, RuntimeError) as exc:
            self._in_flight -= 1
            self._listeners.pop(token, None)
            raise WorkerLost(str(exc)) from exc
        try:
            return await self._await(executor, future, loop, token, timeout_s, cancel)
        finally:
            self._listeners.pop(token, None)
            self._started.discard(token)

    async def _await(
        self,
        executor: ProcessPoolExecutor,
        future: Future[T],
        loop: asyncio.AbstractEventLoop,
        token: int,
        timeout_s: float | None,
        cancel: asyncio.Event | None,
    ) -> T:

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
        handed_at: float | None = None
        while True:
            done, _ = await asyncio.wait({waiter}, timeout=_POLL_S)
            if done:
                break
            if cancel is not None and cancel.is_set():
                if future.cancel():
                    pass  # still in the executor's queue: it never runs
                elif token in self._started:
                    log.info("a call was cancelled while running; restarting the workers")
                    self._kill()
                else:  # in a process's queue, not started: stop it if it starts
                    self._kill_on_start.add(token)
                _discard(waiter)
                raise Cancelled
            if timeout_s is None:
                continue
            if started_at is None:
                # the clock starts when the call starts in its process (its report), not when
                # the executor hands it to a process that may still be setting itself up
                if token in self._started:
                    started_at = loop.time()
                elif future.running():
                    handed_at = handed_at if handed_at is not None else loop.time()
                    # a report lost with a torn-down queue must not leave a call unbounded
                    if loop.time() - handed_at > _START_REPORT_WAIT_S:
                        started_at = loop.time()
            if started_at is not None and loop.time() - started_at > timeout_s:
                log.warning("a solve overran its limit (%.1f s); killing the workers", timeout_s)
                self._kill()
                _discard(waiter)
                raise SolveOverrun(f"the solve ran longer than {timeout_s:.3g} s and was stopped")
        if cancel is not None and cancel.is_set():
            raise Cancelled
        try:
            return waiter.result()
        except (BrokenProcessPool, asyncio.CancelledError) as exc:
            # cancelled: the pool was restarted while the call waited in its queue
            if executor in self._sacrificed:
                raise Interrupted(
                    "the workers were restarted to stop another solve; submit again"
                ) from exc
            raise WorkerLost("a worker process died during the solve") from exc

    def _release(self) -> None:
        self._in_flight -= 1
