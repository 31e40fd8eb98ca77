"""``/v1/jobs``: asynchronous designs (``POST /v1/designs`` with ``Prefer: respond-async``)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from api_schemas import Accepted, DesignRequest, Job
from service import convert
from service.jobs import job_path, job_view
from service.problems import ProblemException
from service.routes._docs import problem_responses
from service.runtime import Runtime, RuntimeDep

router = APIRouter(prefix="/jobs", tags=["jobs"])

PREFER_DESCRIPTION = (
    "RFC 7240 preferences; `respond-async` answers 202 at once with a job to poll "
    "(`Location: /v1/jobs/{id}`) instead of solving before answering"
)

ACCEPTED_RESPONSE: dict[int | str, dict[str, Any]] = {
    202: {
        "model": Accepted,
        "description": "With Prefer: respond-async: the design runs as a job",
        "headers": {
            "Location": {"description": "Path of the job", "required": True,
                         "schema": {"type": "string"}},
            "Preference-Applied": {"description": "respond-async", "required": True,
                                   "schema": {"type": "string"}},
        },
    }
}


def prefers_async(prefer: str | None) -> bool:
    """Whether a ``Prefer`` header (RFC 7240: comma-separated, parameters after ``;``)
    holds the ``respond-async`` preference."""
    if not prefer:
        return False
    for preference in prefer.split(","):
        token = preference.split(";", 1)[0].split("=", 1)[0].strip().lower()
        if token == "respond-async":
            return True
    return False


async def accept_design(
    body: DesignRequest, canonical: str, digest: str, runtime: Runtime
) -> JSONResponse:
    """``POST /v1/designs`` with ``Prefer: respond-async``: 202 and the job.

    The problem is checked first (an impossible one is a 422 now, not a failed job later).
    """
    settings = runtime.settings
    await run_in_threadpool(convert.to_problem, body, max_segments=settings.max_segments,
                            max_links=settings.max_links)
    job = await runtime.jobs.submit_design(body, canonical, digest)
    accepted = Accepted(id=job.id, state=job.state, href=job_path(job.id))  # type: ignore[arg-type]
    return JSONResponse(
        status_code=202,
        content=accepted.model_dump(mode="json"),
        headers={"Location": job_path(job.id), "Preference-Applied": "respond-async",
                 "Vary": "Prefer"},
    )


@router.get("/{job_id}", response_model=Job, responses=problem_responses(404, 422))
async def get_job(job_id: str, runtime: RuntimeDep) -> Job:
    """State and progress of a job; ``design_href`` once succeeded, ``problem`` once failed.

    Answered from the store, so every replica sharing the database knows every job.
    """
    record = await runtime.jobs.get(job_id)
    if record is None:
        raise ProblemException(404, detail=f"no job with id {job_id!r}")
    return job_view(record)


@router.delete("/{job_id}", response_model=Job, responses=problem_responses(404, 409, 422))
async def cancel_job(job_id: str, runtime: RuntimeDep) -> Job:
    """Cancel a queued or running job: it ends ``cancelled`` and stores nothing.

    Cancelling a cancelled job answers it again; a job that already succeeded or failed
    cannot be cancelled (409; its design stays stored).
    """
    record = await runtime.jobs.cancel(job_id)
    if record is None:
        raise ProblemException(404, detail=f"no job with id {job_id!r}")
    if record.state != "cancelled":
        raise ProblemException(
            409, detail=f"the job has {record.state} already; there is nothing to cancel"
        )
    return job_view(record)
