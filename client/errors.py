"""Everything the client raises: one hierarchy rooted at :class:`DesignError`.

::

    DesignError                      base of everything the client raises
    ├── APIConnectionError           the service could not be reached (__cause__: the httpx error)
    │   └── APITimeoutError          connect, read, write or pool timeout
    ├── APIResponseValidationError   a 2xx body that does not match the contract's model
    ├── JobError                     an asynchronous design or sweep did not give a result
    │   ├── JobFailedError           it failed (``.problem``: why)
    │   ├── JobCancelledError        it was cancelled
    │   └── WaitTimeoutError         ``wait()`` gave up (the job goes on in the service)
    └── APIStatusError               non-2xx answer, carrying the RFC 9457 problem document
        ├── BadRequestError          400
        ├── NotFoundError            404
        ├── ConflictError            409
        ├── InvalidProblemError      422  (field errors in ``.errors``)
        │   └── SolveOverrunError    422  the solve could not stop at its time limit
        ├── RateLimitError           429
        └── ServerError              5xx

A status error carries the problem document (``.problem``, an ``api_schemas.Problem``) and
its members as attributes (``status_code``, ``title``, ``detail``, ``errors``, ...), so code
handling it never has to look at the raw body.
"""

from __future__ import annotations

import httpx

from api_schemas import FieldError, Problem

__all__ = [
    "APIConnectionError",
    "APIResponseValidationError",
    "APIStatusError",
    "APITimeoutError",
    "BadRequestError",
    "ConflictError",
    "DesignError",
    "InvalidProblemError",
    "JobCancelledError",
    "JobError",
    "JobFailedError",
    "NotFoundError",
    "RateLimitError",
    "ServerError",
    "SolveOverrunError",
    "WaitTimeoutError",
    "format_field_error",
    "format_problem",
]


class DesignError(Exception):
    """Base of every exception raised by :mod:`client`."""

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


class APIConnectionError(DesignError):
    """The request never got an HTTP answer (refused, reset, DNS, TLS, ...).

    ``request`` is the :class:`httpx.Request` that failed; ``__cause__`` is the httpx error.
    """

    def __init__(self, message: str, *, request: httpx.Request | None = None) -> None:
        super().__init__(message)
        self.request = request


class APITimeoutError(APIConnectionError):
    """A connect, read, write or pool timeout [s] expired (see the client's ``timeout``)."""


class APIResponseValidationError(DesignError):
    """The service answered 2xx with a body the contract's model rejects (version skew?)."""

    def __init__(self, message: str, *, response: httpx.Response) -> None:
        super().__init__(message)
        self.response = response
        self.status_code = response.status_code


def format_field_error(error: FieldError) -> str:
    """``"obstacles.0.radius_m: Input should be greater than 0"`` (the ``body`` root dropped)."""
    where = ".".join(str(part) for part in error.loc if part != "body")
    return f"{where}: {error.msg}" if where else error.msg


def format_problem(problem: Problem) -> str:
    """One line ``"422 Invalid request: detail"``, then one line per field error."""
    message = f"{problem.status} {problem.title}" + (f": {problem.detail}" if problem.detail
                                                     else "")
    return message + "".join(f"\n  - {format_field_error(e)}" for e in problem.errors or [])


class APIStatusError(DesignError):
    """The service answered with a non-2xx status; ``problem`` is its RFC 9457 document.

    Attributes
    ----------
    status_code : int
        HTTP status.
    problem : api_schemas.Problem
        The problem document. A body that is none (a proxy's HTML error page, say) is
        summarised as one: ``title`` the reason phrase, ``detail`` the start of the body.
    title, detail, type, instance : str or None
        The document's members; ``detail`` is the sentence meant for the user.
    errors : list[api_schemas.FieldError]
        Field-level errors (``loc``, ``msg``, ``type``) of a validation failure, else empty.
    retry_after_s : float or None
        The ``Retry-After`` header [s], when the service sent one.
    request_id : str or None
        ``X-Request-ID`` of the answer, to quote in a bug report.
    response : httpx.Response
    """

    def __init__(
        self,
        message: str,
        *,
        response: httpx.Response,
        problem: Problem,
        retry_after_s: float | None = None,
    ) -> None:
        super().__init__(message)
        self.response = response
        self.status_code: int = response.status_code
        self.problem = problem
        self.title: str | None = problem.title
        self.detail: str | None = problem.detail
        self.type: str | None = problem.type
        self.instance: str | None = problem.instance
        self.errors: list[FieldError] = list(problem.errors or [])
        self.retry_after_s = retry_after_s
        self.request_id: str | None = response.headers.get("x-request-id")


class BadRequestError(APIStatusError):
    """400: the request could not be read (e.g. a body that is not JSON)."""


class NotFoundError(APIStatusError):
    """404: no design, scenario or route under that name."""


class ConflictError(APIStatusError):
    """409: the request conflicts with the service's state."""


class InvalidProblemError(APIStatusError):
    """422: the request is malformed or describes a physically invalid problem.

    ``errors`` lists the offending fields (``loc`` and ``msg``) for schema violations; a
    problem the solver rejects (a path shorter than one segment, ...) has only ``detail``.
    """


class SolveOverrunError(InvalidProblemError):
    """422 ``urn:tentacle:problem:solve-overrun``: the solve ran past its time limit plus
    the server's grace period and was stopped.

    The solver stops by itself at ``solver.time_limit_s``; overrunning it by the whole grace
    means one step of this request takes that long, so sending it again ends the same way
    (the client never retries it). Make the problem smaller (segments, links per segment,
    starts) or the time limit shorter.
    """


class RateLimitError(APIStatusError):
    """429: too many requests; ``retry_after_s`` says when to come back."""


class ServerError(APIStatusError):
    """5xx: the service failed (500 is a bug; 503 means busy or starting, try later)."""


class JobError(DesignError):
    """An asynchronous design (``/v1/jobs/{id}``) or sweep did not give a result.

    ``href`` is the job's (or sweep's) path: it can be polled again.
    """

    def __init__(self, message: str, *, href: str) -> None:
        super().__init__(message)
        self.href = href


class JobFailedError(JobError):
    """The job failed; ``problem`` is the service's RFC 9457 document saying why (a 422
    for an invalid problem or a ``solve-overrun``, a 503 ``worker-lost`` for a solve whose
    worker died twice or that was interrupted too often)."""

    def __init__(self, message: str, *, href: str, problem: Problem | None) -> None:
        super().__init__(message, href=href)
        self.problem = problem
        self.detail = problem.detail if problem is not None else None
        self.errors: list[FieldError] = list(problem.errors or []) if problem else []


class JobCancelledError(JobError):
    """The job was cancelled (``DELETE /v1/jobs/{id}``, by this client or another)."""


class WaitTimeoutError(JobError):
    """``wait(..., timeout_s=)`` ran out; the job goes on in the service (poll ``href``)."""
