"""``/healthz`` (the process is alive) and ``/readyz`` (store and worker pool usable).

Both answer without waiting for the worker pool, so they answer while every worker is busy
(a Dask cluster's workers are counted by asking its scheduler, off the event loop).
"""

from __future__ import annotations

from fastapi import APIRouter
from starlette.concurrency import run_in_threadpool

from api_schemas import Health, Readiness
from service.problems import ProblemException
from service.routes._docs import problem_responses
from service.runtime import RuntimeDep

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health)
async def healthz() -> Health:
    """Liveness: 200 while the process serves requests."""
    return Health()


@router.get("/readyz", response_model=Readiness, responses=problem_responses(503))
async def readyz(runtime: RuntimeDep) -> Readiness:
    """Readiness: 200 when the store answers, the pool takes work (a Dask cluster: it has a
    worker, counted now) and a worker has warmed up
    (numerical kernels compiled, the subproblems of TENTACLE_WARM_SEGMENTS built), so that a
    design of those sizes pays no compilation; else 503."""
    store_ok = await run_in_threadpool(runtime.store.ping)
    pool = runtime.pool
    refresh = getattr(pool, "refresh", None)  # a Dask cluster: its workers come and go
    counted = True
    if refresh is not None and pool.is_usable:
        try:
            await run_in_threadpool(refresh)
        except Exception:  # the scheduler did not answer: the count is not known
            counted = False
    # an executor that does not report warming (a Dask cluster) is taken as warm; a worker
    # still warming up takes no work, so one warm worker is enough for the next design
    warm: int | None = getattr(pool, "warm_workers", None)
    is_warm = warm is None or warm > 0
    has_workers = counted and pool.workers > 0
    ready = store_ok and pool.is_usable and is_warm and has_workers
    state = Readiness(
        status="ready" if ready else "not_ready",
        store="ok" if store_ok else "unavailable",
        workers=pool.workers,
        busy=pool.busy,
        queued=pool.queued,
        capacity=pool.capacity,
        warm_workers=warm,
    )
    if not ready:
        reasons = []
        if not store_ok:
            reasons.append("the store does not answer")
        if not pool.is_usable:
            reasons.append("the worker pool is not running")
        elif not counted:
            reasons.append("the Dask scheduler did not answer")
        elif not has_workers:
            reasons.append("the Dask cluster has no workers")
        if not is_warm:
            reasons.append(f"the workers are warming up (0 of {pool.workers} ready: "
                           "compiling kernels and subproblems)")
        raise ProblemException(
            503,
            title="Not ready",
            detail="; ".join(reasons),
            headers={"Retry-After": str(runtime.settings.retry_after_s)},
        )
    return state
