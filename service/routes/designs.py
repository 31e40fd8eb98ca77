"""``/v1/designs``: solve a design problem, fetch a stored design, list the stored ones."""

from __future__ import annotations

import json
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, Header, Query, Response
from starlette.concurrency import run_in_threadpool

from api_schemas import DesignList, DesignRequest, DesignResponse, DesignSummary, FieldError
from service import convert
from service.limits import check_limits, require_json
from service.problems import INVALID_REQUEST, ProblemException
from service.routes._docs import problem_responses
from service.routes.jobs import ACCEPTED_RESPONSE, PREFER_DESCRIPTION, accept_design, prefers_async
from service.runtime import RuntimeDep
from service.settings import SettingsDep
from service.store import InvalidCursor, StoredDesign, request_hash

router = APIRouter(prefix="/designs", tags=["designs"])

CACHE_HEADER = "X-Design-Cache"

_DESIGN_HEADERS = {
    "Location": {
        "description": "Path of the stored design",
        "required": True,
        "schema": {"type": "string"},
    },
    CACHE_HEADER: {
        "description": "'miss': solved for this request; 'hit': the stored design of an "
        "identical request (or of an identical one solving at the same time) was returned",
        "required": True,
        "schema": {"type": "string", "enum": ["hit", "miss"]},
    },
}


def _design_path(design_id: str) -> str:
    return f"/v1/designs/{design_id}"


IncludeQuery = Annotated[
    Literal["history"] | None,
    Query(description="'history': include diagnostics.history, the per-iteration log"),
]


def _stored_response(
    stored: StoredDesign,
    *,
    status: int,
    cache: str | None,
    include_history: bool,
    served_json: str | None = None,
) -> Response:
    # served from the store as stored, less the iteration log unless it was asked for
    # (``served_json``: that text already made, runtime.DesignOutcome)
    headers = {"Location": _design_path(stored.id)}
    if cache is not None:
        headers[CACHE_HEADER] = cache
    if include_history:
        content = stored.response_json
    else:
        content = served_json if served_json is not None \
            else convert.strip_history(stored.response_json)
    return Response(
        content=content,
        status_code=status,
        media_type="application/json",
        headers=headers,
    )


@router.post(
    "",
    status_code=201,
    response_model=DesignResponse,
    dependencies=[Depends(require_json)],
    responses={
        201: {"description": "Solved and stored", "headers": _DESIGN_HEADERS},
        200: {
            "model": DesignResponse,
            "description": "An identical request was already solved: its stored design",
            "headers": _DESIGN_HEADERS,
        },
        **ACCEPTED_RESPONSE,
        **problem_responses(400, 413, 415, 422, 503),
    },
)
async def create_design(
    body: DesignRequest,
    settings: SettingsDep,
    runtime: RuntimeDep,
    prefer: Annotated[str | None, Header(description=PREFER_DESCRIPTION)] = None,
) -> Response:
    """Solve one design problem (docs/wire-format.md) and store the result.

    The solve runs in the worker pool, never on the event loop, within ``solver.time_limit_s``
    (capped by the server; the cap is reported in ``warnings``). A run that does not converge
    is still a 201: ``status`` says how it ended (``time_limit``: the best design found in
    time). The same body (canonical JSON, defaults filled in) returns the stored design with
    200 and ``X-Design-Cache: hit`` instead of solving again, when it was solved with the same
    effective solver settings (after this server's caps) by the same solver version, and
    not cut by its time limit: a ``time_limit`` design is stored under its id but never
    replayed, so the same body solves again.
    ``diagnostics.history`` is included with ``solver.history: true``. 503 with
    ``Retry-After`` when every worker is busy and the queue is full.

    With ``Prefer: respond-async`` (RFC 7240) it answers 202 at once: the design runs as a
    job (``Location: /v1/jobs/{id}``), stored as above when it succeeds (the same rules: a
    stored answer completes the job at once, a ``time_limit`` one is solved again).
    """
    check_limits(body, settings)
    canonical = convert.canonical_request(body)
    digest = request_hash(canonical)
    if prefers_async(prefer):
        return await accept_design(body, canonical, digest, runtime)
    history = body.solver.history

    def lookup() -> tuple[str, StoredDesign | None]:
        # the key once (the lookup, the coalescing and the store use it), off the event loop
        key = runtime.cache_key(body, canonical)
        return key, runtime.find_answer(body, canonical, key)

    key, stored = await run_in_threadpool(lookup)
    if stored is not None:
        return _stored_response(stored, status=200, cache="hit", include_history=history)
    outcome = await runtime.design(body, canonical, digest, key)
    if outcome.created:
        return _stored_response(outcome.stored, status=201, cache="miss", include_history=history,
                                served_json=outcome.served_json)
    return _stored_response(outcome.stored, status=200, cache="hit", include_history=history,
                            served_json=outcome.served_json)


@router.get(
    "/{design_id}",
    response_model=DesignResponse,
    responses=problem_responses(404, 422),
)
async def get_design(
    design_id: str, runtime: RuntimeDep, include: IncludeQuery = None
) -> Response:
    """A stored design as it was returned when it was created; ``?include=history`` adds
    ``diagnostics.history``, the per-iteration log."""
    stored = await run_in_threadpool(runtime.store.get, design_id)
    if stored is None:
        raise ProblemException(404, detail=f"no design with id {design_id!r}")
    return _stored_response(
        stored, status=200, cache=None, include_history=include == "history"
    )


@router.get(
    "/{design_id}/request",
    response_model=DesignRequest,
    responses=problem_responses(404, 422),
)
async def get_design_request(design_id: str, runtime: RuntimeDep) -> Response:
    """The request a stored design answers (defaults filled in), e.g. for its obstacles."""
    request = await run_in_threadpool(runtime.store.request_of, design_id)
    if request is None:
        raise ProblemException(404, detail=f"no design with id {design_id!r}")
    return Response(content=json.dumps(request), media_type="application/json")


@router.get("", response_model=DesignList, responses=problem_responses(422))
async def list_designs(
    settings: SettingsDep,
    runtime: RuntimeDep,
    limit: Annotated[
        int | None, Query(ge=1, le=100, description="Page size (server default if omitted)")
    ] = None,
    cursor: Annotated[
        str | None,
        Query(max_length=64, description="next_cursor of the previous page"),
    ] = None,
) -> DesignList:
    """Stored designs, newest first, one page at a time (summaries; GET ``href`` for one)."""
    try:
        page = await run_in_threadpool(
            runtime.store.list, limit=limit or settings.list_default_limit, cursor=cursor
        )
    except InvalidCursor as exc:
        raise ProblemException(
            422,
            type=INVALID_REQUEST,
            title="Invalid request",
            detail=str(exc),
            errors=[FieldError(loc=["query", "cursor"], msg=str(exc), type="invalid_cursor")],
        ) from None
    return DesignList(
        items=[
            DesignSummary(
                id=s.id,
                created_at=s.created_at,
                status=s.status,  # type: ignore[arg-type]
                n_segments=s.n_segments,
                shape_rms_x_m=s.shape_rms_x_m,
                href=_design_path(s.id),
            )
            for s in page.items
        ],
        next_cursor=page.next_cursor,
    )
