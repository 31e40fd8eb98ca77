"""``/healthz`` (the process is alive) and ``/readyz`` (store and worker pool usable).

Both answer on the event loop without touching the worker pool, so they answer while every
worker is busy.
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
    """Readiness: 200 when the store answers and the pool takes work, else 503."""
    store_ok = await run_in_threadpool(runtime.store.ping)
    pool = runtime.pool
    ready = store_ok and pool.is_usable
    state = Readiness(
        status="ready" if ready else "not_ready",
        store="ok" if store_ok else "unavailable",
        workers=pool.workers,
        busy=pool.busy,
        queued=pool.queued,
        capacity=pool.capacity,
    )
    if not ready:
        raise ProblemException(
            503,
            title="Not ready",
            detail=f"store: {state.store}; worker pool usable: {pool.is_usable}",
            headers={"Retry-After": str(runtime.settings.retry_after_s)},
        )
    return state
