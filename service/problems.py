"""RFC 9457 problem documents for every non-2xx response, and the exception handlers.

Every error body is ``application/problem+json`` with ``type``, ``title``, ``status``,
``detail`` and ``instance``; validation errors (422) add ``errors``: one entry per
offending field with its location (``["body", "tentacle", "radius_m"]``) and reason.
Nothing ever answers with a traceback: an unexpected exception becomes a bare 500 problem
and is logged on the server.

Problem types (``type``) are URNs, stable across versions:

==============================================  ======  =====================================
type                                            status  when
==============================================  ======  =====================================
``urn:tentacle:problem:invalid-request``        422     the body or a parameter fails the schema
``urn:tentacle:problem:invalid-problem``        422     valid JSON, but no physical problem
                                                        (path shorter than a segment, ...)
``urn:tentacle:problem:limit-exceeded``         422     over a server limit (n_segments, ...)
``urn:tentacle:problem:body-too-large``         413     body over ``TENTACLE_MAX_BODY_BYTES``
``urn:tentacle:problem:unsupported-media-type`` 415     body not ``application/json``
``urn:tentacle:problem:saturated``              503     all workers busy and queue full
                                                        (``Retry-After``)
``urn:tentacle:problem:worker-lost``            503     the solve's process died, or was
                                                        interrupted too often (``Retry-After``)
``urn:tentacle:problem:solve-overrun``          422     the solve ran past its time limit plus
                                                        the grace period: deterministic for
                                                        the input, so not to be retried
``urn:tentacle:problem:solver-failed``          422     a convex solver crashed on this input
``about:blank``                                 any     plain HTTP errors (404, 405, ...)
==============================================  ======  =====================================
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping, Sequence
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from api_schemas import FieldError, Problem
from service.pool import Saturated, SolveOverrun, WorkerLost

log = logging.getLogger(__name__)

PROBLEM_MEDIA_TYPE = "application/problem+json"

INVALID_REQUEST = "urn:tentacle:problem:invalid-request"
INVALID_PROBLEM = "urn:tentacle:problem:invalid-problem"
LIMIT_EXCEEDED = "urn:tentacle:problem:limit-exceeded"
BODY_TOO_LARGE = "urn:tentacle:problem:body-too-large"
UNSUPPORTED_MEDIA_TYPE = "urn:tentacle:problem:unsupported-media-type"
SATURATED = "urn:tentacle:problem:saturated"
WORKER_LOST = "urn:tentacle:problem:worker-lost"
SOLVE_OVERRUN = "urn:tentacle:problem:solve-overrun"
SOLVER_FAILED = "urn:tentacle:problem:solver-failed"

# Tags of the discriminated unions that pydantic puts into error locations; a user thinks of
# ("path", "points_m", 3), not ("path", "points", "points_m", 3).
_UNION_TAGS = {
    "path": {"points", "angles"},
    "magnetization": {"optimize", "axial", "fixed"},
    "obstacles": {"circle", "wall", "tube", "lumen", "mesh"},  # after the index: obstacles.3.wall
    "source": {"uniform", "coils", "permanent_magnets", "builtin"},
    "coils": {"loop", "dipoles"},  # after the index: source.coils.0.loop.radius_m
}


class ProblemException(Exception):
    """Raise anywhere in the service to answer with this problem document."""

    def __init__(
        self,
        status: int,
        *,
        type: str = "about:blank",
        title: str | None = None,
        detail: str | None = None,
        errors: Sequence[FieldError] | None = None,
        headers: Mapping[str, str] | None = None,
    ) -> None:
        super().__init__(detail or title or str(status))
        self.status = status
        self.type = type
        self.title = title or HTTPStatus(status).phrase
        self.detail = detail
        self.errors = list(errors) if errors is not None else None
        self.headers = dict(headers or {})


def clean_location(loc: Iterable[Any]) -> list[str | int]:
    """An error location as the user wrote it: union tags dropped, ints kept as ints."""
    out: list[str | int] = []
    items = list(loc)
    skip = False
    key = ""  # the last field name: a tag may follow it directly or after a list index
    for i, part in enumerate(items):
        if skip:
            skip = False
            continue
        out.append(part if isinstance(part, int) else str(part))
        if isinstance(part, str):
            key = part
        nxt = items[i + 1] if i + 1 < len(items) else None
        if isinstance(nxt, str) and nxt in _UNION_TAGS.get(key, ()):
            skip = True
    return out


def problem_response(
    request: Request,
    status: int,
    *,
    type: str = "about:blank",
    title: str | None = None,
    detail: str | None = None,
    errors: Sequence[FieldError] | None = None,
    headers: Mapping[str, str] | None = None,
) -> JSONResponse:
    body = Problem(
        type=type,
        title=title or HTTPStatus(status).phrase,
        status=status,
        detail=detail,
        instance=request.url.path,
        errors=list(errors) if errors is not None else None,
    )
    return JSONResponse(
        status_code=status,
        content=body.model_dump(mode="json", exclude_none=True),
        media_type=PROBLEM_MEDIA_TYPE,
        headers=dict(headers or {}),
    )


def _json_error(e: Mapping[str, Any], document: Any) -> FieldError:
    """A body that does not parse, said with its place in words: FastAPI reports the
    decoder's message and a bare character offset as the last element of ``loc``."""
    reason = str((e.get("ctx") or {}).get("error") or e.get("msg") or "invalid JSON")
    loc = list(e.get("loc", ()))
    pos = loc[-1] if len(loc) > 1 and isinstance(loc[-1], int) else None
    where = ""
    if pos is not None:
        if isinstance(document, bytes):
            document = document.decode("utf-8", "replace")
        if isinstance(document, str):
            line = document.count("\n", 0, pos) + 1
            column = pos - (document.rfind("\n", 0, pos) + 1) + 1
            where = f" at line {line}, column {column} (character {pos})"
        else:
            where = f" at character {pos}"
    return FieldError(loc=["body"], msg=f"the body is not valid JSON: {reason}{where}",
                      type="json_invalid")


def _field_errors(raw: Iterable[Mapping[str, Any]], document: Any = None) -> list[FieldError]:
    errors = []
    for e in raw:
        if e.get("type") == "json_invalid":
            errors.append(_json_error(e, document))
            continue
        msg = str(e.get("msg", "invalid value"))
        errors.append(
            FieldError(loc=clean_location(e.get("loc", ())), msg=msg, type=str(e.get("type")))
        )
    return errors


async def _on_validation_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    errors = _field_errors(exc.errors(), exc.body)
    if len(errors) == 1 and errors[0].type == "json_invalid":
        return problem_response(request, 422, type=INVALID_REQUEST, title="Invalid request",
                                detail=errors[0].msg, errors=errors)
    if len(errors) == 1:
        detail = f"{_dotted(errors[0].loc)}: {errors[0].msg}"
    elif errors:
        detail = f"{len(errors)} invalid fields; first: {_dotted(errors[0].loc)}: {errors[0].msg}"
    else:
        detail = "The request is invalid"
    return problem_response(
        request, 422, type=INVALID_REQUEST, title="Invalid request", detail=detail, errors=errors
    )


def _dotted(loc: Sequence[str | int]) -> str:
    """``["body", "path", "points_m"]`` as ``path.points_m`` (the body is implied)."""
    parts = list(loc[1:]) if loc and loc[0] == "body" else list(loc)
    return ".".join(map(str, parts)) or "body"


def _allowed_methods(request: Request) -> str | None:
    """Every method some route accepts at this path (Starlette reports only the methods of
    the first route that matched it), found by asking each route whether it would take the
    request with another method; mounted static files answer GET and HEAD."""
    from starlette.routing import Match, Mount

    methods: set[str] = set()
    for route in request.app.router.routes:
        if isinstance(route, Mount):  # matches any method, then refuses all but GET/HEAD
            if route.matches(request.scope)[0] is not Match.NONE:
                methods |= {"GET", "HEAD"}
            continue
        for method in _METHODS:
            if route.matches({**request.scope, "method": method})[0] is Match.FULL:
                methods.add(method)
    if "GET" in methods:
        methods.add("HEAD")  # Starlette answers HEAD wherever it answers GET
    return ", ".join(sorted(methods)) if methods else None


_METHODS = ("GET", "POST", "PUT", "PATCH", "DELETE")


# Where a person who hits a wrong path should look instead.
_API_ROOTS = (
    "/v1/designs, /v1/jobs, /v1/sweeps, /v1/simulations, /v1/scenarios, /v1/actuators, "
    "/healthz, /readyz"
)


def _default_detail(request: Request, status: int, allowed: str | None) -> str | None:
    """A detail for the plain HTTP errors that Starlette raises without one."""
    if status == 404:
        return (
            f"nothing at {request.url.path}; the API's resources are {_API_ROOTS} "
            "(documented at /docs; the browser viewer is at /viewer)"
        )
    if status == 405:
        where = f"{request.method} is not allowed on {request.url.path}"
        return f"{where}; allowed: {allowed}" if allowed else where
    return None


async def _on_http_exception(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    status = exc.status_code
    headers = dict(exc.headers or {})
    allowed = None
    if status == 405:
        allowed = _allowed_methods(request) or headers.get("Allow")
        if allowed:
            headers["Allow"] = allowed
    type_ = {413: BODY_TOO_LARGE, 415: UNSUPPORTED_MEDIA_TYPE}.get(status, "about:blank")
    phrase = HTTPStatus(status).phrase if status in HTTPStatus._value2member_map_ else "Error"
    detail = exc.detail if isinstance(exc.detail, str) and exc.detail != phrase else None
    return problem_response(
        request,
        status,
        type=type_,
        title=phrase,
        detail=detail or _default_detail(request, status, allowed),
        headers=headers,
    )


async def _on_problem_exception(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, ProblemException)
    return problem_response(
        request,
        exc.status,
        type=exc.type,
        title=exc.title,
        detail=exc.detail,
        errors=exc.errors,
        headers=exc.headers,
    )


async def _on_unexpected(request: Request, exc: Exception) -> JSONResponse:
    # the traceback goes to the server log, never to the client
    log.exception("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
    return problem_response(
        request,
        500,
        title="Internal Server Error",
        detail="An unexpected error occurred; it has been logged",
    )


def saturated(retry_after_s: int) -> ProblemException:
    return ProblemException(
        503,
        type=SATURATED,
        title="Service saturated",
        detail="Every worker is busy and the queue is full; retry later",
        headers={"Retry-After": str(retry_after_s)},
    )


def worker_lost(detail: str, retry_after_s: int) -> ProblemException:
    return ProblemException(
        503,
        type=WORKER_LOST,
        title="Solve interrupted",
        detail=detail,
        headers={"Retry-After": str(retry_after_s)},
    )


def solve_overrun(detail: str) -> ProblemException:
    """A solve stopped past its time limit plus the grace period (``pool.SolveOverrun``).

    The solver stops by itself at its time limit, so overrunning it by the whole grace means
    one step of this request outlasts the grace: a new attempt would hold a worker as long
    and end the same way. It is the request's answer (422, like ``solver-failed``), not a
    "try later" (503, which clients retry).
    """
    return ProblemException(
        422,
        type=SOLVE_OVERRUN,
        title="Solve overran its time limit",
        detail=f"{detail}: the solver could not stop at its time limit on this request; "
        "it needs a smaller problem (fewer segments, links or starts) or, for a design, a "
        "shorter solver.time_limit_s: the same request would overrun again",
    )


def register_handlers(app: FastAPI, *, retry_after_s: int) -> None:
    """Install the handlers that turn every error into a problem document."""

    async def _on_saturated(request: Request, _exc: Exception) -> JSONResponse:
        return await _on_problem_exception(request, saturated(retry_after_s))

    async def _on_worker_lost(request: Request, exc: Exception) -> JSONResponse:
        if isinstance(exc, SolveOverrun):
            return await _on_problem_exception(request, solve_overrun(str(exc)))
        return await _on_problem_exception(request, worker_lost(str(exc) or "A worker "
                                                                "process died", retry_after_s))

    app.add_exception_handler(RequestValidationError, _on_validation_error)
    app.add_exception_handler(StarletteHTTPException, _on_http_exception)
    app.add_exception_handler(ProblemException, _on_problem_exception)
    app.add_exception_handler(Saturated, _on_saturated)
    app.add_exception_handler(WorkerLost, _on_worker_lost)
    app.add_exception_handler(Exception, _on_unexpected)
