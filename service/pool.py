"""The bounded process pool that runs every solve off the event loop.

Solves are CPU-bound and may take seconds: they run in worker processes (so they use every
core and a runaway one can be killed), started with ``spawn`` or ``forkserver``, never
``fork`` (forking a process that already runs threads, as uvicorn's does, can deadlock the
child). Admission is bounded: at most ``workers + max_queue`` solves are running or waiting
at once; one more is refused at once with :class:`Saturated` (the route answers 503 with
``Retry-After``) instead of growing an unbounded backlog.

Each worker is a slot of its own: a one-process ``ProcessPoolExecutor`` with its own
progress queue, handed one call at a time by this pool (the calls beyond the free slots wait
here, not in a process's queue). A call that is cancelled or overruns its limit is stopped
by killing *its* process only; the slot is replaced by a fresh process and every other call
in flight goes on untouched. (A shared ``ProcessPoolExecutor`` cannot stop one running call:
killing its processes stopped every other solve too, and a killed writer could corrupt a
shared progress queue.)

The slot of a solve is released when its process finishes, not when the awaiting request
goes away, so a client that disconnects cannot make the pool take more work than it has
cores for. The overrun clock is the pool's, not the awaiting caller's: it starts when the
call starts in its process (a report through the slot's queue) and stops a runaway call
even if nobody awaits it any more.

A call may report progress (``run(..., progress=callback)``: the function is called with a
``progress=`` keyword that sends the share done through the slot's queue to this process)
and may be cancelled (``run(..., cancel=event)``).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import itertools
import logging
import multiprocessing
import os
import queue
import signal
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from typing import Any, TypeVar

T = TypeVar("T")

log = logging.getLogger(__name__)


class Saturated(Exception):
    """Every worker is busy and the queue is full: try again later."""


class WorkerLost(Exception):
    """The process running a solve died or was killed (crash, memory, overrun)."""


class SolveOverrun(WorkerLost):
    """A solve ran past its time limit plus the grace period and was killed.

    The solver stops by itself at its time limit; running past it by the whole grace period
    means one step of this request takes longer than that, which a new attempt repeats: the
    service answers it as the request's outcome (422), never as a transient failure.
    """


class Interrupted(WorkerLost):
    """The call's worker was stopped to stop *another* call: nothing is wrong with this one,
    and submitting it again is safe. The local pool never does this (it stops only the
    offending call's process); a Dask worker with several threads may."""


MAX_RESUBMITS = 2
"""How many times a caller may submit an Interrupted call again before it reports it."""


class Cancelled(Exception):
    """The call was cancelled through its ``cancel`` event (its worker stopped, if running)."""


ProgressCallback = Callable[[float], None]

# In each worker process: the queue that carries progress reports to the service process,
# set by the slot's initializer (a multiprocessing queue is handed over at process start).
_progress_queue: Any = None
_MIN_PROGRESS_STEP = 0.01  # [-] smaller increments are not worth a message
_WARM = -2.0  # a worker's report (token 0, no call) that it finished warming up


_WORKER_NICENESS = 5  # [-] added to each worker's niceness: see _warm_up
# [s] how long a call handed to a process may go without its start report before its overrun
# clock starts anyway: more than a worker's set-up (compiling the kernels on a fresh install)
_START_REPORT_WAIT_S = 120.0


# imported once by the fork server (start method "forkserver"), inherited by every worker
_FORKSERVER_PRELOAD = ("service._preload",)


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
        for dim in (2, 3):  # planar and 3-D requests (about as cheap to build)
            with contextlib.suppress(ValueError):
                precompile(n, dim=dim)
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


def _kill_processes(executor: ProcessPoolExecutor) -> None:
    # _processes is private but stable since 3.2; Python 3.14 adds terminate_workers()
    for process in list((getattr(executor, "_processes", None) or {}).values()):
        with contextlib.suppress(Exception):
            process.kill()


@dataclass(eq=False)
class _Call:
    """One call of ``WorkerPool.run``: what to run, where it runs, how it ended."""

    token: int
    fn: Callable[..., Any]
    args: tuple[Any, ...]
    timeout_s: float | None
    progress: ProgressCallback | None
    outcome: asyncio.Future[Any]
    slot: _Slot | None = None
    started: bool = False
    timer: asyncio.TimerHandle | None = None

    def settle(self, *, result: Any = None, error: BaseException | None = None) -> bool:
        """Give the call its outcome (once); False if it had one already."""
        if self.timer is not None:
            self.timer.cancel()
            self.timer = None
        if self.outcome.done():
            return False
        if error is not None:
            self.outcome.set_exception(error)
        else:
            self.outcome.set_result(result)
        # nobody may await a stopped call any more: retrieve its exception now, so that
        # asyncio does not report one that was never retrieved
        self.outcome.add_done_callback(lambda f: f.cancelled() or f.exception())
        return True


@dataclass(eq=False)
class _Slot:
    """One worker process (a one-process executor) and the queue of its reports."""

    executor: ProcessPoolExecutor
    reports: Any
    stop: threading.Event = field(default_factory=threading.Event)
    call: _Call | None = None
    killed: bool = False
    warm: bool = False  # its process finished warming up (kernels, common subproblems)


class WorkerPool:
    """A process pool with bounded admission, whose calls can be stopped one by one.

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
        self._blas_threads = blas_threads
        self._warm_segments = tuple(warm_segments)
        self._closed = True
        self._slots: list[_Slot] = []
        self._waiting: collections.deque[_Call] = collections.deque()
        self._calls: dict[int, _Call] = {}  # token -> call, admitted and not yet settled
        self._in_flight = 0  # admitted calls whose process has not finished them
        self._tokens = itertools.count(1)
        self._loop: asyncio.AbstractEventLoop | None = None
        self.restarts = 0  # worker processes replaced (stopped or died), for monitoring

    # ----------------------------------------------------------------- lifecycle
    def start(self) -> None:
        """Start the worker processes in the background (not blocking)."""
        if self._blas_threads is not None:
            # read by the BLAS libraries when a new process loads them; this process has
            # loaded its own already, so only the workers are affected (an explicit setting
            # in the environment wins)
            for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
                os.environ.setdefault(name, str(self._blas_threads))
        if self._context.get_start_method() == "forkserver":
            # a replacement worker (one per cancel or overrun) is then a fork of a server
            # that has imported the numerical core already: no second of imports each time
            self._context.set_forkserver_preload(list(_FORKSERVER_PRELOAD))
        self._closed = False
        self._slots = [self._new_slot() for _ in range(self.workers)]

    def _new_slot(self) -> _Slot:
        reports = self._context.Queue()
        executor = ProcessPoolExecutor(
            max_workers=1, mp_context=self._context, initializer=_warm_up,
            initargs=(reports, self._warm_segments),
        )
        slot = _Slot(executor=executor, reports=reports)
        threading.Thread(
            target=self._read_reports, args=(slot,), name="pool-reports", daemon=True
        ).start()
        # the process is spawned on the first submit: a no-op starts it (and its warm-up) now,
        # so the first call does not wait for a process start
        executor.submit(_noop)
        return slot

    def shutdown(self, *, kill: bool = False) -> None:
        """Stop the pool: waiting calls fail; running ones finish, or with ``kill`` their
        processes are killed (a stopping server stores nothing of them anyway, and should
        not wait out a long solve). Their callers get WorkerLost."""
        self._closed = True
        slots, self._slots = self._slots, []
        for slot in slots:
            if kill:
                _kill_processes(slot.executor)
        for slot in slots:
            slot.executor.shutdown(wait=True, cancel_futures=True)
            slot.stop.set()
        waiting, self._waiting = list(self._waiting), collections.deque()
        if waiting and self._loop is not None:
            with contextlib.suppress(RuntimeError):  # the loop is gone: nobody awaits them
                self._loop.call_soon_threadsafe(self._fail_waiting, waiting)

    def _fail_waiting(self, calls: list[_Call]) -> None:
        for call in calls:
            if call.settle(error=WorkerLost("the worker pool is shut down")):
                self._in_flight -= 1
            self._calls.pop(call.token, None)

    # ----------------------------------------------------------------- reports
    def _read_reports(self, slot: _Slot) -> None:
        """Forward a slot's ``(token, share)`` reports to the event loop (a thread)."""
        channel, stop = slot.reports, slot.stop
        while not stop.is_set():
            try:
                token, share = channel.get(timeout=0.2)
            except queue.Empty:
                continue
            except (EOFError, OSError, ValueError):  # the queue was torn down
                return
            if share == _WARM:
                slot.warm = True
                continue
            loop = self._loop
            if loop is None:
                continue
            with contextlib.suppress(RuntimeError):  # the loop is gone
                loop.call_soon_threadsafe(self._on_report, token, share)

    def _on_report(self, token: int, share: float) -> None:
        call = self._calls.get(token)
        if call is None:
            return
        if share < 0:  # the call started in its process: its overrun clock starts
            self._start_clock(call)
        elif call.progress is not None:
            call.progress(share)

    def _start_clock(self, call: _Call) -> None:
        if call.started or call.outcome.done():
            return
        call.started = True
        if call.timer is not None:
            call.timer.cancel()
            call.timer = None
        if call.timeout_s is not None and self._loop is not None:
            call.timer = self._loop.call_later(call.timeout_s, self._overran, call)

    def _overran(self, call: _Call) -> None:
        if call.outcome.done() or call.slot is None:
            return
        log.warning("a solve overran its limit (%.1f s); killing its worker", call.timeout_s)
        self._stop(call, SolveOverrun(
            f"the solve ran longer than {call.timeout_s:.3g} s and was stopped"))

    # ----------------------------------------------------------------- state
    @property
    def is_usable(self) -> bool:
        """True while the pool accepts work (started, not shut down)."""
        return not self._closed and bool(self._slots)

    @property
    def warm_workers(self) -> int:
        """Workers that finished warming up (kernels compiled, common subproblems built); a
        replaced process counts again once its successor has warmed up."""
        return sum(slot.warm for slot in self._slots)

    @property
    def in_flight(self) -> int:
        return self._in_flight

    def worker_pids(self) -> list[int]:
        """The process ids of the workers now (a slot not yet spawned has none)."""
        return [pid for slot in self._slots
                for pid in (getattr(slot.executor, "_processes", None) or {})]

    @property
    def busy(self) -> int:
        return min(self._in_flight, self.workers)

    @property
    def queued(self) -> int:
        return max(0, self._in_flight - self.workers)

    # ----------------------------------------------------------------- dispatch
    def _dispatch(self) -> None:
        """Hand waiting calls to idle slots (on the event loop)."""
        for index in range(len(self._slots)):
            if not self._waiting:
                return
            slot = self._slots[index]
            # a process that died on its own, or one whose replacement could not start
            if slot.killed or getattr(slot.executor, "_broken", False):
                slot = self._replace(index)
                if slot.killed:
                    continue
            if slot.call is None:
                self._submit(slot, self._waiting.popleft())

    def _submit(self, slot: _Slot, call: _Call) -> None:
        loop = self._loop
        assert loop is not None
        try:
            future: Future[Any] = slot.executor.submit(
                _tracked, call.token, call.progress is not None, call.fn, *call.args)
        except (BrokenProcessPool, RuntimeError) as exc:
            self._calls.pop(call.token, None)
            if call.settle(error=WorkerLost(str(exc))):
                self._in_flight -= 1
            return
        slot.call, call.slot = call, slot
        if call.timeout_s is not None:
            # a start report lost with a torn-down queue must not leave a call unbounded
            call.timer = loop.call_later(_START_REPORT_WAIT_S, self._start_clock, call)

        def _done(f: Future[Any]) -> None:  # on the executor's thread
            with contextlib.suppress(RuntimeError):  # the loop is gone: nobody awaits it
                loop.call_soon_threadsafe(self._finished, slot, call, f)

        future.add_done_callback(_done)

    def _finished(self, slot: _Slot, call: _Call, future: Future[Any]) -> None:
        """A call's process is done with it (on the event loop)."""
        self._calls.pop(call.token, None)
        if slot.killed:  # stopped on purpose: settled and counted when it was stopped
            return
        slot.call = None
        self._in_flight -= 1
        if future.cancelled():
            call.settle(error=WorkerLost("the worker pool is shut down"))
        elif isinstance(future.exception(), BrokenProcessPool):
            call.settle(error=WorkerLost("a worker process died during the solve"))
            if not self._closed and slot in self._slots:
                self._replace(self._slots.index(slot))
        else:
            exc = future.exception()
            call.settle(result=None if exc is not None else future.result(), error=exc)
        if not self._closed:
            self._dispatch()

    def _replace(self, index: int) -> _Slot:
        """Kill slot ``index``'s process and put a fresh one in its place."""
        old = self._slots[index]
        old.killed = True
        _kill_processes(old.executor)
        old.executor.shutdown(wait=False, cancel_futures=True)
        old.stop.set()  # a queue whose writer was killed may be corrupt: it is dropped
        try:
            slot = self._new_slot()
        except Exception:  # no new process now (out of processes or files, say)
            log.exception("could not start a worker process; trying at the next call")
            # the broken executor stays: the next dispatch finds it broken and tries again
            return old
        self._slots[index] = slot
        self.restarts += 1
        return slot

    def _stop(self, call: _Call, error: BaseException) -> None:
        """Stop one call: dropped if it waits, its own process killed if it runs."""
        self._calls.pop(call.token, None)
        # settled first: whatever happens to its process next, its caller hears of it
        if call.settle(error=error):
            self._in_flight -= 1
        if call in self._waiting:
            self._waiting.remove(call)
        elif call.slot is not None and call.slot in self._slots and not call.slot.killed:
            self._replace(self._slots.index(call.slot))
        if not self._closed:
            self._dispatch()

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
        (Cancelled is raised); if it is already running, its process is killed (and
        replaced): no other call is affected.

        Raises Saturated when the pool is full, SolveOverrun when the call takes longer than
        ``timeout_s`` [s] (its worker is killed), WorkerLost when its worker dies; whatever
        ``fn`` raises is re-raised here.
        """
        if self._closed:
            raise WorkerLost("the worker pool is shut down")
        if self._in_flight >= self.capacity:
            raise Saturated
        loop = asyncio.get_running_loop()
        self._loop = loop
        call = _Call(token=next(self._tokens), fn=fn, args=args, timeout_s=timeout_s,
                     progress=progress, outcome=loop.create_future())
        self._calls[call.token] = call
        self._in_flight += 1
        self._waiting.append(call)
        self._dispatch()
        if cancel is None:
            # shielded: a caller that goes away leaves the call to finish in its process
            return await asyncio.shield(call.outcome)  # type: ignore[no-any-return]
        cancelled = loop.create_task(cancel.wait())
        try:
            await asyncio.wait({call.outcome, cancelled}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            cancelled.cancel()
        if cancel.is_set():
            if not call.outcome.done():
                log.info("a call was cancelled; stopping its worker only")
                self._stop(call, Cancelled())
            raise Cancelled
        return call.outcome.result()  # type: ignore[no-any-return]
