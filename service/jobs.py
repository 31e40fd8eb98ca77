"""Asynchronous designs and sweeps: jobs that run on the executor, recorded in the job store.

A job is accepted (a row, ``queued``), then run by an asyncio task of the replica that owns
it: it waits for one of ``2 * workers`` slots (so the executor always has the next solve
queued while a finished one is being stored), turns ``running``, solves and stores the
design exactly as a synchronous ``POST /v1/designs`` does, and ends ``succeeded`` (with the
design's id), ``failed`` (with an RFC 9457 problem document) or ``cancelled``. The task is
detached from the request that created it: a client that disconnects loses nothing.

The store's rules are the synchronous route's: requests are identified by
``convert.canonical_request`` (display options such as ``solver.history`` left out; the
design's ``GET`` adds the history when asked), a stored design makes a new job succeed at
once unless it stopped at its time limit (that one is stored under its id, never replayed),
and the design's warnings carry the path's notes (``Runtime.solve_and_store``).

- **Progress**: the solver's progress callback reaches this process through the executor;
  a ticker writes the latest share of every running job to the store every ``_TICK_S``, so
  every replica serves it from the store.
- **Cancellation**: ``DELETE`` marks the job ``cancelled`` in the store (compare-and-set, so
  it cannot later be marked succeeded), and the owner stops the solve (at once when the
  request reached the owner, at its next tick otherwise).
- **Lost workers**: a job whose worker process died is run once more; a second loss fails it
  with a ``worker-lost`` problem (503), as does a solve interrupted more often than
  ``pool.MAX_RESUBMITS`` times. An overrun (time limit plus grace) fails it at once with a
  ``solve-overrun`` problem (422): a new attempt would end the same way.
- **Lost replicas**: the owner stamps the jobs it has a live task for every ``_HEARTBEAT_S``
  (only those); a job without a stamp for ``_ORPHAN_AFTER_S`` is adopted (queued again) by
  whichever replica notices, at most ``_MAX_ADOPTIONS`` times. A job whose end could not be
  stored (``finish`` raised ``_FINISH_TRIES`` times: the database locked, say) loses its
  task, so it goes stale and is adopted (the heartbeat stamps only jobs with a live task).
  A replica that stops hands its active jobs back so the next one adopts them at once.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from starlette.concurrency import run_in_threadpool

from api_schemas import DesignRequest, Job, Problem, Sweep, SweepItem, SweepRequest
from service import convert, sweeps
from service.pool import Cancelled, Interrupted, Saturated, SolveOverrun, WorkerLost
from service.problems import WORKER_LOST, ProblemException, saturated, solve_overrun
from service.store import (
    JobRecord,
    JobStore,
    NewJob,
    SweepRecord,
    new_design_id,
    release,
    request_hash,
)
from solvers.errors import ProblemError

if TYPE_CHECKING:
    from service.runtime import Runtime

log = logging.getLogger(__name__)

_TICK_S = 0.2  # [s] progress flush and cancellation check
_HEARTBEAT_S = 5.0  # [s]
_ORPHAN_AFTER_S = 30.0  # [s] without a heartbeat: the owner is gone
_MAX_ATTEMPTS = 2  # a lost worker is retried once
_MAX_ADOPTIONS = 5  # runs of a job (its attempts) after which it is not adopted again
_FINISH_TRIES = 4  # tries to store a job's end before its row is left to be adopted
_FINISH_BACKOFF_S = 0.5  # [s] before the second try, doubled after each
_SATURATED_WAIT_S = 0.25  # [s] before trying a saturated executor again


class _FinishFailed(Exception):
    """A job's end could not be stored (``_finish`` gave up)."""


def job_path(job_id: str) -> str:
    return f"/v1/jobs/{job_id}"


def sweep_path(sweep_id: str) -> str:
    return f"/v1/sweeps/{sweep_id}"


def design_path(design_id: str) -> str:
    return f"/v1/designs/{design_id}"


def _problem_json(job_id: str, exc: ProblemException) -> str:
    problem = Problem(type=exc.type, title=exc.title, status=exc.status, detail=exc.detail,
                      instance=job_path(job_id), errors=exc.errors)
    return problem.model_dump_json(exclude_none=True)


def _lost(detail: str) -> ProblemException:
    return ProblemException(503, type=WORKER_LOST, title="Solve interrupted", detail=detail)


def _quality(response_json: str) -> tuple[float | None, bool | None]:
    """shape_rms_m and assessment.admissible of a stored design response."""
    data = json.loads(response_json)
    assessment = data.get("assessment") or {}
    return (data.get("metrics") or {}).get("shape_rms_m"), assessment.get("admissible")


# --------------------------------------------------------------------------- views


def job_view(job: JobRecord) -> Job:
    return Job(
        id=job.id,
        state=job.state,  # type: ignore[arg-type]
        progress=min(1.0, max(0.0, job.progress)),
        design_href=design_path(job.design_id) if job.design_id else None,
        problem=Problem.model_validate_json(job.problem_json) if job.problem_json else None,
        created_at=job.created_at,
        updated_at=job.updated_at,
        attempts=job.attempts,
        sweep_href=sweep_path(job.sweep_id) if job.sweep_id else None,
    )


def sweep_state(sweep: SweepRecord, items: Sequence[JobRecord]) -> str:
    """``cancelled`` if cancelled; once every item is final ``succeeded`` (``failed`` if
    all failed); else ``running`` once any item has started, ``queued`` before."""
    if sweep.cancelled:
        return "cancelled"
    if all(i.is_final for i in items):
        return "failed" if items and all(i.state == "failed" for i in items) else "succeeded"
    if any(i.state != "queued" for i in items):
        return "running"
    return "queued"


def sweep_view(sweep: SweepRecord, items: Sequence[JobRecord]) -> Sweep:
    total = max(sweep.total, len(items))
    return Sweep(
        id=sweep.id,
        state=sweep_state(sweep, items),  # type: ignore[arg-type]
        progress=sum(1.0 if i.is_final else i.progress for i in items) / total if total else 1.0,
        total=total,
        done=sum(i.is_final for i in items),
        created_at=sweep.created_at,
        items=[
            SweepItem(
                parameters=json.loads(i.parameters_json or "{}"),
                state=i.state,  # type: ignore[arg-type]
                job_href=job_path(i.id),
                design_href=design_path(i.design_id) if i.design_id else None,
                shape_rms_m=i.shape_rms_m,
                admissible=i.admissible,
                problem=Problem.model_validate_json(i.problem_json) if i.problem_json else None,
            )
            for i in items
        ],
    )


# --------------------------------------------------------------------------- runner


class JobRunner:
    """The jobs of one replica (see the module docstring)."""

    def __init__(self, runtime: Runtime) -> None:
        self.runtime = runtime
        self.store: JobStore | None = None
        self._slots: asyncio.Semaphore | None = None
        self._tasks: dict[str, asyncio.Task[None]] = {}
        self._cancel: dict[str, asyncio.Event] = {}
        self._progress: dict[str, float] = {}
        self._ticker: asyncio.Task[None] | None = None

    # ----------------------------------------------------------------- lifecycle
    def open(self, store: JobStore) -> None:
        self.store = store
        self._slots = asyncio.Semaphore(2 * max(1, self.runtime.pool.workers))
        self._ticker = asyncio.get_running_loop().create_task(self._tick_forever())

    async def close(self) -> None:
        """Stop the ticker and the job tasks; hand the active jobs back to the store."""
        if self._ticker is not None:
            self._ticker.cancel()
            with contextlib.suppress(BaseException):
                await self._ticker
        tasks = dict(self._tasks)
        for task in tasks.values():
            task.cancel()
        for task in tasks.values():
            with contextlib.suppress(BaseException):
                await task
        if self.store is not None:
            if tasks:
                await run_in_threadpool(release, self.store, list(tasks))
            self.store.engine.dispose()  # the design store may share it: it is closing too

    @property
    def _store(self) -> JobStore:
        if self.store is None:
            raise RuntimeError("the job runner is not open")
        return self.store

    # ----------------------------------------------------------------- submit
    def _admit(self, n: int) -> None:
        if len(self._tasks) + n > self.runtime.settings.max_active_jobs:
            raise saturated(self.runtime.settings.retry_after_s)

    async def submit_design(self, body: DesignRequest, canonical: str, digest: str) -> JobRecord:
        """Accept one design as a job (already succeeded if the store has the design)."""
        stored = await run_in_threadpool(self.runtime.find_answer, body, canonical)
        job_id = new_design_id()
        if stored is not None:
            rms, ok = _quality(stored.response_json)
            new = NewJob(id=job_id, request_json=canonical, state="succeeded",
                         design_id=stored.id, shape_rms_m=rms, admissible=ok)
            return await run_in_threadpool(self._store.add_job, new)
        self._admit(1)
        record = await run_in_threadpool(self._store.add_job,
                                         NewJob(id=job_id, request_json=canonical))
        self._launch(job_id, body, canonical, digest)
        return record

    async def submit_sweep(self, request: SweepRequest) -> SweepRecord:
        """Validate and accept a sweep: one job per item (422 if any item is invalid)."""
        settings = self.runtime.settings
        entries = await run_in_threadpool(sweeps.expand, request, settings)
        found = await run_in_threadpool(
            lambda: [self.runtime.find_answer(e.body, e.canonical) for e in entries]
        )
        self._admit(sum(f is None for f in found))
        items: list[NewJob] = []
        for index, (entry, stored) in enumerate(zip(entries, found, strict=True)):
            parameters = json.dumps(entry.parameters)
            if stored is None:
                items.append(NewJob(id=new_design_id(), request_json=entry.canonical,
                                    item=index, parameters_json=parameters))
            else:
                rms, ok = _quality(stored.response_json)
                items.append(NewJob(id=new_design_id(), request_json=entry.canonical,
                                    state="succeeded", design_id=stored.id, shape_rms_m=rms,
                                    admissible=ok, item=index, parameters_json=parameters))
        sweep_id = new_design_id()
        request_json = request.model_dump_json()
        record = await run_in_threadpool(self._store.add_sweep, sweep_id, request_json, items)
        for job, entry in zip(items, entries, strict=True):
            if job.state == "queued":
                self._launch(job.id, entry.body, entry.canonical, entry.digest)
        return record

    def _launch(self, job_id: str, body: DesignRequest, canonical: str, digest: str) -> None:
        self._cancel[job_id] = asyncio.Event()
        task = asyncio.get_running_loop().create_task(self._run(job_id, body, canonical, digest))
        self._tasks[job_id] = task

    # ----------------------------------------------------------------- queries
    async def get(self, job_id: str) -> JobRecord | None:
        return await run_in_threadpool(self._store.get, job_id)

    async def cancel(self, job_id: str) -> JobRecord | None:
        """Cancel a queued or running job (a final one stays as it is); None if unknown."""
        record = await run_in_threadpool(self._store.cancel, job_id)
        if record is not None and record.state == "cancelled" and job_id in self._cancel:
            self._cancel[job_id].set()
        return record

    async def get_sweep(self, sweep_id: str) -> tuple[SweepRecord, list[JobRecord]] | None:
        return await run_in_threadpool(self._store.get_sweep, sweep_id)

    async def cancel_sweep(self, sweep_id: str) -> tuple[SweepRecord, list[JobRecord]] | None:
        if not await run_in_threadpool(self._store.cancel_sweep, sweep_id):
            return None
        found = await self.get_sweep(sweep_id)
        for item in found[1] if found else []:
            if item.state == "cancelled" and item.id in self._cancel:
                self._cancel[item.id].set()
        return found

    # ----------------------------------------------------------------- running
    async def _run(self, job_id: str, body: DesignRequest, canonical: str, digest: str) -> None:
        cancel = self._cancel[job_id]
        try:
            assert self._slots is not None
            async with self._slots:
                if cancel.is_set() or not await run_in_threadpool(self._store.start, job_id):
                    return  # cancelled while it waited
                await self._attempt(job_id, body, canonical, digest, cancel)
        except asyncio.CancelledError:
            raise  # the replica stops: close() hands the job back
        except _FinishFailed:
            # its row stays active; with no task of this replica left, no heartbeat stamps it
            # any more, so it goes stale and is adopted (and run again)
            log.error("job %s: its end could not be stored; it will be adopted", job_id)
        except Exception:  # a bug: the job must still end, with a problem document
            log.exception("job %s failed unexpectedly", job_id)
            error = ProblemException(500, title="Internal Server Error",
                                     detail="An unexpected error occurred; it has been logged")
            with contextlib.suppress(Exception):
                await run_in_threadpool(self._store.finish, job_id, "failed",
                                        problem_json=_problem_json(job_id, error))
        finally:
            self._tasks.pop(job_id, None)
            self._cancel.pop(job_id, None)
            self._progress.pop(job_id, None)

    async def _finish(self, job_id: str, state: str, **values: Any) -> None:
        """Store a job's end, trying again while the store refuses (a lock held, a database
        briefly away); raises _FinishFailed if it never could."""
        delay = _FINISH_BACKOFF_S
        for attempt in range(_FINISH_TRIES):
            try:
                await run_in_threadpool(self._store.finish, job_id, state, **values)
                return
            except Exception as exc:
                if attempt + 1 == _FINISH_TRIES:
                    raise _FinishFailed(job_id) from exc
                log.warning("job %s: storing its end failed (%s); trying again", job_id, exc)
                await asyncio.sleep(delay)
                delay *= 2

    async def _attempt(
        self, job_id: str, body: DesignRequest, canonical: str, digest: str,
        cancel: asyncio.Event,
    ) -> None:
        attempts = 1
        error: ProblemException | None = None

        def progress(share: float) -> None:
            self._progress[job_id] = share

        while True:
            try:
                outcome = await self.runtime.solve_and_store(
                    body, canonical, digest, progress=progress, cancel=cancel
                )
            except Cancelled:
                return  # the store says cancelled already
            except Saturated:  # synchronous designs hold every slot: wait for one
                await asyncio.sleep(_SATURATED_WAIT_S)
                continue
            except SolveOverrun as exc:
                error = solve_overrun(str(exc))
            except Interrupted:  # resubmitted MAX_RESUBMITS times already
                error = _lost("the solve was interrupted too often to stop other solves")
            except WorkerLost as exc:
                if attempts < _MAX_ATTEMPTS and not cancel.is_set():
                    log.warning("job %s lost its worker (%s); running it again", job_id, exc)
                    attempts += 1
                    if await run_in_threadpool(self._store.start, job_id):
                        continue
                    return  # cancelled meanwhile
                error = _lost(f"the worker process died during the solve ({attempts} times)")
            except ProblemException as exc:
                error = exc
            except ProblemError as exc:
                error = convert.invalid_problem(exc)
            break
        if error is not None:
            await self._finish(job_id, "failed", problem_json=_problem_json(job_id, error))
            return
        rms, ok = _quality(outcome.stored.response_json)
        await self._finish(job_id, "succeeded", design_id=outcome.stored.id, shape_rms_m=rms,
                           admissible=ok)

    # ----------------------------------------------------------------- ticker
    async def _tick_forever(self) -> None:
        last_beat = -_HEARTBEAT_S  # the first tick beats (and adopts what was handed back)
        while True:
            await asyncio.sleep(_TICK_S)
            beat = time.monotonic() - last_beat >= _HEARTBEAT_S
            try:
                await self._tick(beat=beat)
            except asyncio.CancelledError:
                raise
            except Exception:  # the store may be briefly unavailable; try again next tick
                log.exception("job ticker failed")
                continue
            if beat:
                last_beat = time.monotonic()

    async def _tick(self, *, beat: bool) -> None:
        store = self._store
        shares, self._progress = self._progress, {}
        if shares:
            await run_in_threadpool(store.set_progress, shares)
        running = [j for j, e in self._cancel.items() if not e.is_set()]
        if running:
            for job_id in await run_in_threadpool(store.cancelled_among, running):
                if job_id in self._cancel:
                    self._cancel[job_id].set()
        if beat:
            await run_in_threadpool(store.heartbeat, list(self._tasks))
            for job in await run_in_threadpool(store.adopt_orphans, _ORPHAN_AFTER_S):
                await self._adopt(job)
            refresh: Any = getattr(self.runtime.pool, "refresh", None)
            if refresh is not None:
                await run_in_threadpool(refresh)

    async def _adopt(self, job: JobRecord) -> None:
        if job.attempts >= _MAX_ADOPTIONS:  # it keeps losing its replica: stop trying
            log.warning("job %s was run %d times without an end; failing it", job.id,
                        job.attempts)
            error = _lost(f"the job was run {job.attempts} times and lost its replica each "
                          "time; it is not run again")
            await self._finish(job.id, "failed", problem_json=_problem_json(job.id, error))
            return
        log.info("adopting job %s of a replica that stopped", job.id)
        try:
            body = DesignRequest.model_validate_json(job.request_json)
        except ValueError as exc:  # a request the contract no longer accepts
            error = ProblemException(422, title="Invalid request", detail=str(exc))
            await run_in_threadpool(self._store.finish, job.id, "failed",
                                    problem_json=_problem_json(job.id, error))
            return
        self._launch(job.id, body, job.request_json, request_hash(job.request_json))

