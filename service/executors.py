"""Where solves run: the embedded process pool, or an existing Dask distributed cluster.

Both executors have one interface, ``await executor.run(fn, *args, timeout_s=, progress=,
cancel=)``, and the same behaviour:

- admission is bounded (``workers + max_queue`` calls running or waiting; one more raises
  :class:`~service.pool.Saturated`);
- a call running longer than ``timeout_s`` [s] is stopped and raises
  :class:`~service.pool.SolveOverrun`; setting ``cancel`` stops it and raises
  :class:`~service.pool.Cancelled`;
- a worker that dies raises :class:`~service.pool.WorkerLost`; what ``fn`` raises is
  re-raised;
- with ``progress``, ``fn`` is called with a ``progress=`` callback and the shares it reports
  reach ``progress`` on the caller's event loop.

The default is :class:`service.pool.WorkerPool`. With ``TENTACLE_DASK_ADDRESS`` set, solves
go to :class:`DaskExecutor`: the scheduler places them on its workers (which must have this
package installed: ``fn`` travels by reference). Dask cannot interrupt a running task, so
stopping one ends the worker process that runs it (its nanny starts a fresh one), and only
if that task still runs there: the worker checks it (``_exit_if_running``), so a task that
ended meanwhile does not cost the next one on that worker its process. Run workers with one
thread each (``dask worker ADDRESS --nthreads 1 --nworkers N``) so that this stops nothing
else; a task that was running beside it on a worker with several threads is rescheduled
by Dask, or lost (``WorkerLost``).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import threading
import uuid
from collections.abc import Callable
from typing import Any, Protocol, TypeVar

from service.pool import (
    Cancelled,
    ProgressCallback,
    Saturated,
    SolveOverrun,
    WorkerLost,
    WorkerPool,
)
from service.settings import Settings

T = TypeVar("T")

log = logging.getLogger(__name__)

PROGRESS_TOPIC = "tentacle-progress"
"""Topic of the Dask events by which a task reports its start (worker, pid) and progress."""

_POLL_S = 0.25  # [s] how often a waiting call checks for an overrun or a cancellation
# [s] how often a call not yet started asks the scheduler how many worker threads it has (a
# round trip, off the event loop)
_WORKER_CHECK_S = 2.0
_MIN_PROGRESS_STEP = 0.01  # [-]


class Executor(Protocol):
    """What the service needs of the thing that runs its solves."""

    @property
    def workers(self) -> int: ...

    @property
    def capacity(self) -> int: ...

    @property
    def is_usable(self) -> bool: ...

    @property
    def busy(self) -> int: ...

    @property
    def queued(self) -> int: ...

    def start(self) -> None: ...

    def shutdown(self, *, kill: bool = False) -> None: ...

    async def run(
        self,
        fn: Callable[..., T],
        *args: Any,
        timeout_s: float | None = None,
        progress: ProgressCallback | None = None,
        cancel: asyncio.Event | None = None,
    ) -> T: ...


def open_executor(settings: Settings) -> Executor:
    """The executor the settings ask for (not started)."""
    if settings.dask_address:
        return DaskExecutor(settings.dask_address, max_queue=settings.max_queue)
    return WorkerPool(settings.workers, settings.max_queue, settings.start_method,
                      warm_segments=settings.warm_segments)


# --------------------------------------------------------------------------- dask


# In a Dask worker process: the tokens of this service's tasks running in it now
_running_here: set[str] = set()


def run_on_dask_worker(token: str, fn: Callable[..., T], *args: Any, with_progress: bool) -> T:
    """The task on a Dask worker: say where it runs, then run ``fn`` reporting progress."""
    from distributed import get_worker

    worker = get_worker()
    _running_here.add(token)
    try:
        worker.log_event(
            PROGRESS_TOPIC,
            {"token": token, "kind": "start", "address": worker.address, "pid": os.getpid()},
        )
        return _run_reporting(worker, token, fn, args, with_progress)
    finally:
        _running_here.discard(token)


def _run_reporting(worker: Any, token: str, fn: Callable[..., T], args: tuple[Any, ...],
                   with_progress: bool) -> T:
    if not with_progress:
        return fn(*args)
    last = -1.0

    def report(share: float) -> None:
        nonlocal last
        if share >= 1.0 or share - last >= _MIN_PROGRESS_STEP:
            last = share
            worker.log_event(
                PROGRESS_TOPIC, {"token": token, "kind": "progress", "share": float(share)}
            )

    return fn(*args, progress=report)


class _Call:
    """What this process knows of one task: where it runs, and who wants its progress."""

    def __init__(self, token: str, loop: asyncio.AbstractEventLoop,
                 progress: ProgressCallback | None) -> None:
        self.token = token
        self.loop = loop
        self.progress = progress
        self.worker: str | None = None
        self.started = asyncio.Event()

    def on_event(self, msg: dict[str, Any]) -> None:  # on this event loop
        if msg.get("kind") == "start":
            self.worker = str(msg["address"])
            self.started.set()
        elif msg.get("kind") == "progress" and self.progress is not None:
            self.progress(float(msg["share"]))


async def _exit_if_running(tokens: list[str]) -> bool:  # runs in a Dask worker
    """End this worker process if one of these tasks still runs in it; False if none does.

    A coroutine: it runs on the worker's event loop, which a solve in the worker's thread
    does not block (and Dask runs coroutines without waiting for a reply).
    """
    if _running_here.isdisjoint(tokens):
        return False  # it ended meanwhile: whatever runs here now is another call's
    os._exit(70)  # pragma: no cover - ends the process that runs it


def _end_worker_processes(client: Any, workers: list[str], tokens: list[str]) -> None:
    """End these workers' processes at once if they still run one of these tasks; their
    nannies start fresh ones.

    A worker process that exits unexpectedly is the nanny's plainest case: it starts a new
    one. The scheduler's graceful ``restart_workers`` (ask the worker to close, wait, kill)
    was measured to leave a nanny closed for good, with no worker, when a second restart
    came soon after a first one; the cluster then hung every later call.
    """
    with contextlib.suppress(Exception):  # the worker may be gone already
        client.run(_exit_if_running, tokens, workers=workers, wait=False)


class DaskExecutor:
    """Solves on an existing Dask distributed cluster (``distributed`` is the ``[dask]`` extra).

    Parameters
    ----------
    address : the scheduler, e.g. ``tcp://10.0.0.5:8786``.
    max_queue : calls that may wait beyond one per worker thread.
    connect_timeout_s : how long to wait for the scheduler at start [s].
    no_workers_timeout_s : how long a call that has not started waits while the cluster has
        no worker at all [s] before it gives up (``WorkerLost``: a 503 on the API). Dask
        would queue it for ever: a nanny that cannot start its worker again (seen under
        heavy load after a restart) leaves a cluster that takes tasks and runs none.

    A synchronous ``distributed.Client`` runs its own event loop in a thread; this class
    bridges its futures and events to the caller's asyncio loop.
    """

    def __init__(self, address: str, *, max_queue: int, connect_timeout_s: float = 30.0,
                 no_workers_timeout_s: float = 30.0) -> None:
        self.address = address
        self.max_queue = max_queue
        self.connect_timeout_s = connect_timeout_s
        self.no_workers_timeout_s = no_workers_timeout_s
        self._client: Any = None
        self._threads = 1  # admission's count: at least one, so a call can wait for a worker
        self._live = 0  # worker threads the scheduler had when last asked
        self._in_flight = 0
        self._calls: dict[str, _Call] = {}
        self._lock = threading.Lock()
        self._restarts: set[asyncio.Task[Any]] = set()

    # ----------------------------------------------------------------- lifecycle
    def start(self) -> None:
        from distributed import Client

        self._client = Client(
            self.address, set_as_default=False, timeout=self.connect_timeout_s
        )
        self._client.subscribe_topic(PROGRESS_TOPIC, self._on_event)
        from service._dask_plugin import PLUGIN_NAME, WarmUp

        # what the local pool's initializer does, on each worker (and each restarted one)
        self._client.register_plugin(WarmUp(), name=PLUGIN_NAME)
        self.refresh()

    def refresh(self) -> None:
        """Count the cluster's worker threads again (blocking: call off the event loop)."""
        if self._client is not None:
            self._live = sum(self._client.nthreads().values())
            self._threads = max(1, self._live)

    def shutdown(self, *, kill: bool = False) -> None:
        """Leave the cluster: cancel this service's tasks (with ``kill``, restart the workers
        that run them), close the client. The cluster itself keeps running."""
        client, self._client = self._client, None
        if client is None:
            return
        with self._lock:
            calls = dict(self._calls)
        try:
            busy = {t: c.worker for t, c in calls.items() if c.worker is not None}
            if kill and busy:
                _end_worker_processes(client, sorted(set(busy.values())), list(busy))
        finally:
            client.close()

    # ----------------------------------------------------------------- state
    @property
    def workers(self) -> int:
        """Worker threads of the cluster when last counted (``refresh``); 0 when it had none."""
        return self._live

    @property
    def capacity(self) -> int:
        return self._threads + self.max_queue

    @property
    def is_usable(self) -> bool:
        return self._client is not None and self._client.status == "running"

    @property
    def in_flight(self) -> int:
        return self._in_flight

    @property
    def busy(self) -> int:
        return min(self._in_flight, self._threads)

    @property
    def queued(self) -> int:
        return max(0, self._in_flight - self._threads)

    # ----------------------------------------------------------------- events
    def _on_event(self, event: tuple[float, dict[str, Any]]) -> None:
        """Handler of the progress topic (runs on the Dask client's thread)."""
        _, msg = event
        with self._lock:
            call = self._calls.get(str(msg.get("token")))
        if call is not None:
            with contextlib.suppress(RuntimeError):  # that loop is gone
                call.loop.call_soon_threadsafe(call.on_event, msg)

    # ----------------------------------------------------------------- work
    async def run(
        self,
        fn: Callable[..., T],
        *args: Any,
        timeout_s: float | None = None,
        progress: ProgressCallback | None = None,
        cancel: asyncio.Event | None = None,
    ) -> T:
        """As ``WorkerPool.run``, on the cluster (see the module docstring)."""
        client = self._client
        if client is None:
            raise WorkerLost("not connected to the Dask cluster")
        if self._in_flight >= self.capacity:
            raise Saturated
        loop = asyncio.get_running_loop()
        token = uuid.uuid4().hex
        call = _Call(token, loop, progress)
        with self._lock:
            self._calls[token] = call
        self._in_flight += 1
        outcome: asyncio.Future[tuple[bool, Any]] = loop.create_future()

        def _settle(future: Any) -> None:  # on a thread of the Dask client
            try:
                result: tuple[bool, Any] = (True, future.result())
            except BaseException as exc:  # handed over to the awaiting caller
                result = (False, exc)

            def _deliver() -> None:
                self._in_flight -= 1
                if not outcome.done():
                    outcome.set_result(result)

            try:
                loop.call_soon_threadsafe(_deliver)
            except RuntimeError:
                self._in_flight -= 1

        try:
            future = client.submit(
                run_on_dask_worker, token, fn, *args, with_progress=progress is not None,
                key=f"tentacle-{token}", pure=False,
            )
        except Exception as exc:
            self._in_flight -= 1
            with self._lock:
                self._calls.pop(token, None)
            raise WorkerLost(f"the Dask cluster refused the task: {exc}") from exc
        future.add_done_callback(_settle)
        try:
            return await self._await(client, future, call, outcome, timeout_s, cancel)
        finally:
            with self._lock:
                self._calls.pop(token, None)

    async def _await(
        self,
        client: Any,
        future: Any,
        call: _Call,
        outcome: asyncio.Future[tuple[bool, Any]],
        timeout_s: float | None,
        cancel: asyncio.Event | None,
    ) -> Any:
        loop = asyncio.get_running_loop()
        started_at: float | None = None
        checked_at = loop.time()
        no_workers_since: float | None = None
        while True:
            # asyncio.wait never cancels what it waits for: a caller that goes away leaves
            # the task to finish on the cluster
            done, _ = await asyncio.wait({outcome}, timeout=_POLL_S)
            if done:
                break
            if cancel is not None and cancel.is_set():
                await self._stop(client, future, call)
                raise Cancelled
            if started_at is None and call.started.is_set():
                started_at = loop.time()
            if started_at is None and loop.time() - checked_at >= _WORKER_CHECK_S:
                checked_at = loop.time()
                with contextlib.suppress(Exception):  # a scheduler that does not answer
                    await asyncio.to_thread(self.refresh)  # is the overrun's business
                if self._live > 0:
                    no_workers_since = None
                elif no_workers_since is None:
                    no_workers_since = checked_at
                elif checked_at - no_workers_since >= self.no_workers_timeout_s:
                    await asyncio.to_thread(client.cancel, future, force=True)
                    raise WorkerLost(
                        f"the Dask cluster has had no workers for "
                        f"{checked_at - no_workers_since:.0f} s; the solve was not started")
            if (timeout_s is not None and started_at is not None
                    and loop.time() - started_at > timeout_s):
                log.warning("a solve overran its limit (%.1f s) on %s; restarting that worker",
                            timeout_s, call.worker)
                await self._stop(client, future, call)
                raise SolveOverrun(f"the solve ran longer than {timeout_s:.3g} s and was stopped")
        ok, value = outcome.result()
        if ok:
            return value
        if type(value).__name__ in ("KilledWorker", "FutureCancelledError", "CancelledError"):
            raise WorkerLost(f"the Dask worker running the solve was lost: {value}") from None
        raise value

    async def _stop(self, client: Any, future: Any, call: _Call) -> None:
        """Cancel the task; if it runs, end its worker process (the only way to stop it),
        that worker only and only while the task still runs there.

        The restart takes seconds; it goes on in the background, and the scheduler sends no
        task to that worker meanwhile.
        """
        await asyncio.to_thread(client.cancel, future, force=True)
        if call.worker is not None:
            restart = asyncio.create_task(asyncio.to_thread(
                _end_worker_processes, client, [call.worker], [call.token]
            ))
            self._restarts.add(restart)
            restart.add_done_callback(self._restarts.discard)
