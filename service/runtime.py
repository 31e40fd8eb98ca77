"""The service's moving parts for one app: settings, store, worker pool, in-flight solves.

Design requests are coalesced: requests with one cache key (``convert.cache_key``: the
canonical request with the solver settings after this server's caps, and the solver's
version) arriving while the first is still solving wait for that one solve instead of
starting another. A solve runs in its own task, detached from the request that started it,
so a client that disconnects does not waste the work: the design is still stored and a
retry finds it. A design is stored only after it has finished; a solve that fails or is
cancelled (shutdown) stores nothing; one that the store may not replay
(``store.replayable``: cut by its time limit) is stored under its id only.

Solves run on an executor (``service.executors``: the local process pool, or a Dask
cluster); asynchronous designs and sweeps are jobs (``service.jobs``), kept in the job store
beside the designs (``service.store``).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Annotated

from fastapi import Depends, Request
from starlette.concurrency import run_in_threadpool

from api_schemas import DesignRequest, SimulationRequest, SimulationResponse
from service import _worker, convert
from service.executors import Executor, open_executor
from service.jobs import JobRunner
from service.pool import MAX_RESUBMITS, Interrupted, ProgressCallback
from service.settings import Settings
from service.store import DesignStore, StoredDesign, new_design_id, open_stores, replayable

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class DesignOutcome:
    stored: StoredDesign
    created: bool  # solved and stored for this request (False: the store already had it)
    # the stored response without diagnostics.history (convert.strip_history of it), made
    # from the response model when it was stored for this request; None: not made
    served_json: str | None = None


@dataclass
class Runtime:
    settings: Settings
    store: DesignStore
    pool: Executor
    jobs: JobRunner = field(init=False)
    _in_flight: dict[str, asyncio.Task[DesignOutcome]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.jobs = JobRunner(self)

    @classmethod
    def start(cls, settings: Settings) -> Runtime:
        store, job_store = open_stores(settings)
        pool = open_executor(settings)
        pool.start()
        runtime = cls(settings=settings, store=store, pool=pool)
        runtime.jobs.open(job_store)
        return runtime

    async def stop(self) -> None:
        """Cancel the solves in flight (nothing of theirs is stored), then stop the pool,
        killing its processes."""
        await self.jobs.close()
        tasks = list(self._in_flight.values())
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(BaseException):
                await task
        # nothing a worker still computes is kept (designs in flight are cancelled, jobs
        # handed back to the store), and idle workers exit in seconds (unloading numba,
        # cvxpy, scipy) against milliseconds when killed: stop them all at once
        await run_in_threadpool(lambda: self.pool.shutdown(kill=True))

    @property
    def caps(self) -> convert.SolverCaps:
        s = self.settings
        return convert.SolverCaps(
            max_starts=s.max_starts,
            max_iterations=s.max_iterations,
            max_time_limit_s=s.max_time_limit_s,
        )

    # ------------------------------------------------------------------ designs
    def cache_key(self, body: DesignRequest, canonical: str) -> str:
        """The store's key of this request's design on this server (``convert.cache_key``)."""
        _, effective, _ = convert.to_options(body.solver, self.caps)
        return convert.cache_key(canonical, effective)

    def find_answer(
        self, body: DesignRequest, canonical: str, key: str | None = None
    ) -> StoredDesign | None:
        """The stored design that answers this request here, if any may be replayed
        (blocking: call it in a worker thread). ``key``: ``cache_key(body, canonical)`` if
        the caller has it (it parses and hashes the whole request: about 0.5 ms at n = 4)."""
        return self.store.find_answer(key if key is not None else self.cache_key(body, canonical))

    async def design(
        self, body: DesignRequest, canonical: str, digest: str, key: str | None = None
    ) -> DesignOutcome:
        """The stored design of this request, solving it if needed (coalesced by cache key).

        ``digest``: the request's hash (``request_sha256`` of the response); ``key`` as for
        ``find_answer``."""
        key = key if key is not None else self.cache_key(body, canonical)
        task = self._in_flight.get(key)
        if task is not None:
            outcome = await asyncio.shield(task)
            return DesignOutcome(stored=outcome.stored, created=False,
                                 served_json=outcome.served_json)
        task = asyncio.create_task(self.solve_and_store(body, canonical, digest, key=key))
        self._in_flight[key] = task
        task.add_done_callback(lambda t: self._finished(key, t))
        return await asyncio.shield(task)

    def _finished(self, key: str, task: asyncio.Task[DesignOutcome]) -> None:
        self._in_flight.pop(key, None)
        if not task.cancelled() and task.exception() is not None:
            # retrieved here so that a solve whose requests all went away is not reported as
            # "exception never retrieved"; the requests that waited get it re-raised
            log.debug("design solve failed: %r", task.exception())

    async def solve_and_store(
        self,
        body: DesignRequest,
        canonical: str,
        digest: str,
        *,
        progress: ProgressCallback | None = None,
        cancel: asyncio.Event | None = None,
        key: str | None = None,
    ) -> DesignOutcome:
        """Solve on the executor and store the design (not coalesced: see ``design``).

        ``progress`` gets the share done; ``cancel`` stops the solve (pool.Cancelled);
        ``key`` as for ``find_answer``.
        """
        resubmits = 0  # of an Interrupted solve: at most pool.MAX_RESUBMITS
        problem = await run_in_threadpool(
            convert.to_problem,
            body,
            max_segments=self.settings.max_segments,
            max_links=self.settings.max_links,
        )
        options, effective, warnings = convert.to_options(body.solver, self.caps)
        warnings = [*problem.desired.notes, *warnings]
        tolerances = convert.to_tolerances(body.robustness)
        # the robustness report has a budget of the design's own time limit after it
        budget_s = effective.time_limit_s * (2 if tolerances is not None else 1)
        while True:
            try:
                run = await self.pool.run(
                    _worker.run_design,
                    problem,
                    options,
                    body.validate_rod,
                    tolerances,
                    timeout_s=budget_s + self.settings.solve_grace_s,
                    progress=progress,
                    cancel=cancel,
                )
                break
            except Interrupted:
                # its worker was stopped to stop another solve: this one did nothing wrong,
                # but a bounded number of times, so that it cannot go round for ever
                if resubmits >= MAX_RESUBMITS:
                    raise
                resubmits += 1
                log.info("a solve was interrupted by another's stop; submitting it again")
        if isinstance(run, _worker.Refused):
            raise convert.invalid_problem(run.error())
        if isinstance(run, _worker.Crashed):
            raise convert.solver_failed(run.message)
        if run.rod_error is not None:
            warnings.append(f"validate: the rod model could not be evaluated: {run.rod_error}")
        if run.robustness_error is not None:
            warnings.append(f"robustness: the report could not be made: {run.robustness_error}")
        # a run cut short by its time limit (under load, say) is not the request's answer
        if not replayable(run.result.status.value):
            warnings.append(
                "the solve stopped at its time limit: this design is stored under its id, but "
                "not as the answer to this request, so the same request is solved again"
            )
        created_at = datetime.now(UTC)
        design_id = new_design_id(created_at.timestamp())
        if key is None:
            key = convert.cache_key(canonical, effective)

        def respond_and_store() -> DesignOutcome:
            # one hand-off to a thread for all of it (each costs a thread switch, more under
            # load), and the response's JSON written off the event loop
            response = convert.to_design_response(
                run.result,
                environment=problem.environment,
                design_id=design_id,
                created_at=created_at,
                request_sha256=digest,
                solver=effective,
                extra_warnings=warnings,
                rod=run.rod,
                robustness=run.robustness,
                source=getattr(problem, "source", None),
            )
            stored, inserted = self.store.put(
                design_id=design_id,
                created_at=created_at,
                cache_key=key,
                request_json=canonical,
                response_json=response.model_dump_json(),
                status=response.status,
                n_segments=len(response.magnetization),
                shape_rms_x_m=response.metrics.shape_rms_x_m,
            )
            # not inserted: the store had another process's design, served as stored
            served = convert.served_design_json(response) if inserted else None
            return DesignOutcome(stored=stored, created=inserted, served_json=served)

        return await run_in_threadpool(respond_and_store)

    # -------------------------------------------------------------- simulations
    async def simulate(self, body: SimulationRequest) -> SimulationResponse:
        job = await run_in_threadpool(
            convert.to_simulation,
            body,
            max_segments=self.settings.max_segments,
            max_links=self.settings.max_links,
        )
        out = await self.pool.run(
            _worker.run_simulation,
            job,
            timeout_s=self.settings.max_time_limit_s + self.settings.solve_grace_s,
        )
        if isinstance(out, _worker.Refused):
            raise convert.invalid_problem(out.error())
        if isinstance(out, _worker.Crashed):
            raise convert.solver_failed(out.message)
        shapes, metrics, warnings, report = out
        return await run_in_threadpool(
            convert.to_simulation_response, job, shapes, metrics, warnings, report
        )


def get_runtime(request: Request) -> Runtime:
    runtime: Runtime = request.app.state.runtime
    return runtime


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]
