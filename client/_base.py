"""Everything both clients share except the I/O: defaults, requests, retries, errors, parsing.

The sync and async clients differ only in how they send a request and how they sleep; the
decisions (what to send, whether and how long to wait before a retry, which exception a
response becomes, how a body is parsed) are made here, once.
"""

from __future__ import annotations

import email.utils
import json
import math
import random
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Final, Generic, TypeVar
from urllib.parse import quote

import httpx
import pydantic

from api_schemas import (
    Accepted,
    ActuatorSummary,
    DesignExport,
    DesignList,
    DesignRequest,
    DesignResponse,
    ExportFormat,
    ExportTable,
    Job,
    Problem,
    ScenarioSummary,
    SimulationRequest,
    SimulationResponse,
    Sweep,
    SweepRequest,
)

from . import errors

DEFAULT_TIMEOUT: Final = httpx.Timeout(120.0, connect=5.0)
"""A solve is slow (read up to 120 s), a connect is not (5 s)."""

DEFAULT_MAX_RETRIES: Final = 2
"""Retries after the first attempt, so at most three requests per call."""

API_PREFIX: Final = "/v1"

_USER_AGENT: Final = "tentacle-client/0.1"

_STATUS_ERRORS: Final[dict[int, type[errors.APIStatusError]]] = {
    400: errors.BadRequestError,
    404: errors.NotFoundError,
    409: errors.ConflictError,
    422: errors.InvalidProblemError,
    429: errors.RateLimitError,
}

SOLVE_OVERRUN: Final = "urn:tentacle:problem:solve-overrun"
"""Problem type of a solve stopped past its time limit and grace: the request's outcome."""

_TYPE_ERRORS: Final[dict[str, type[errors.APIStatusError]]] = {
    SOLVE_OVERRUN: errors.SolveOverrunError,
}

Model = TypeVar("Model", bound=pydantic.BaseModel)
T = TypeVar("T")

DesignRequestLike = DesignRequest | Mapping[str, Any]
SimulationRequestLike = SimulationRequest | Mapping[str, Any]
SweepRequestLike = SweepRequest | Mapping[str, Any]


# --------------------------------------------------------------------------- requests


def make_path(template: str, *params: str) -> str:
    """``template`` with each ``{}`` filled by a percent-quoted parameter.

    >>> make_path("/designs/{}", "a/b c")
    '/designs/a%2Fb%20c'
    """
    return template.format(*(quote(str(p), safe="") for p in params))


def make_url(base_url: str, path: str) -> str:
    """``base_url`` (which may carry a prefix, behind a proxy) + ``/v1`` + ``path``."""
    return base_url.rstrip("/") + API_PREFIX + path


def normalize_base_url(base_url: str) -> str:
    """Check ``base_url`` is an absolute http(s) URL; strip a trailing slash."""
    url = httpx.URL(base_url)
    if url.scheme not in ("http", "https") or not url.host:
        raise ValueError(f"base_url must be an absolute http(s) URL, got {base_url!r}")
    return base_url.rstrip("/")


def default_headers() -> dict[str, str]:
    return {
        "Accept": "application/json, application/problem+json",
        "User-Agent": _USER_AGENT,
    }


def encode_body(body: pydantic.BaseModel | Mapping[str, Any]) -> dict[str, Any]:
    """The JSON object to send for a request given as a contract model or a plain mapping.

    A model is dumped in full (``mode="json"``: tuples become arrays, enums their values);
    dropping unset fields would drop discriminator tags such as ``magnetization.mode``.
    A mapping is sent as it is: the service validates it and answers a typo with a 422
    (:class:`~client.errors.InvalidProblemError` listing the field), which keeps a client
    with older models usable against a newer service.

    Raises
    ------
    TypeError
        If ``body`` is neither, or the mapping is not JSON-serialisable (NaN and infinity
        included: JSON has no such numbers).
    """
    if isinstance(body, pydantic.BaseModel):
        return body.model_dump(mode="json")
    if not isinstance(body, Mapping):
        raise TypeError(f"expected a request model or a mapping, got {type(body).__name__}")
    try:
        json.dumps(body, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"the request is not JSON-serialisable: {exc}") from exc
    return dict(body)


# --------------------------------------------------------------------------- retries


def parse_retry_after(headers: httpx.Headers, *, now: float | None = None) -> float | None:
    """``Retry-After`` in seconds (delta-seconds or an HTTP date), ``None`` if absent or bad."""
    value = headers.get("retry-after")
    if value is None:
        return None
    value = value.strip()
    try:
        seconds = float(value)
    except ValueError:
        try:
            when = email.utils.parsedate_to_datetime(value)
        except (TypeError, ValueError):
            return None
        seconds = when.timestamp() - (time.time() if now is None else now)
    if not math.isfinite(seconds):
        return None
    return max(seconds, 0.0)


@dataclass(frozen=True, slots=True)
class RetryPolicy:
    """When to retry and how long to wait [s].

    Retried: connect failures (refused, connect timeout) and the statuses that mean "not
    now" (408, 429, 502, 503, 504). Not retried: a read timeout (the solve would take as
    long again), a 500 (a bug does not go away), every 4xx that describes the request
    (the service's 422 ``solve-overrun`` among them: a solve that could not stop at its
    time limit does the same again), and any answer whose problem ``type`` is in
    ``final_types`` whatever its status (an overrun relayed as a 5xx by an older service
    or a gateway). ``POST /v1/designs`` is a pure function of its body, so retrying it is
    safe.

    The wait before retry ``attempt`` (0-based) is the service's ``Retry-After`` when it
    sends one of at most ``max_retry_after_s``, else ``min(base_s * 2**attempt, cap_s)``
    shortened by up to ``jitter`` (a fraction) so that clients do not retry in lockstep.
    """

    max_retries: int = DEFAULT_MAX_RETRIES
    base_s: float = 0.5
    cap_s: float = 8.0
    jitter: float = 0.25
    max_retry_after_s: float = 60.0
    statuses: frozenset[int] = frozenset({408, 429, 502, 503, 504})
    final_types: frozenset[str] = frozenset({SOLVE_OVERRUN})

    def __post_init__(self) -> None:
        if self.max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {self.max_retries}")

    def backoff(self, attempt: int, rng: random.Random | None = None) -> float:
        """Exponential backoff [s] before retry ``attempt`` (0-based), with jitter."""
        delay = min(self.base_s * 2.0**attempt, self.cap_s)
        draw = (rng or random).random()
        return delay * (1.0 - self.jitter * draw)

    def delay_after_response(
        self, response: httpx.Response, attempt: int, rng: random.Random | None = None
    ) -> float | None:
        """Seconds to wait before retrying after ``response``, or ``None`` to give up."""
        if attempt >= self.max_retries or response.status_code not in self.statuses:
            return None
        if _problem_type(response) in self.final_types:
            return None
        retry_after = parse_retry_after(response.headers)
        if retry_after is not None and retry_after <= self.max_retry_after_s:
            return retry_after
        return self.backoff(attempt, rng)

    def delay_after_error(
        self, error: httpx.TransportError, attempt: int, rng: random.Random | None = None
    ) -> float | None:
        """Seconds to wait before retrying after a transport error, or ``None`` to give up."""
        if attempt >= self.max_retries:
            return None
        if isinstance(error, httpx.ConnectError | httpx.ConnectTimeout):
            return self.backoff(attempt, rng)
        return None


def _problem_type(response: httpx.Response) -> str | None:
    """The ``type`` of a problem document body (its body must have been read), else None."""
    if "json" not in response.headers.get("content-type", ""):
        return None
    try:
        body = json.loads(response.content)
    except ValueError:
        return None
    kind = body.get("type") if isinstance(body, dict) else None
    return kind if isinstance(kind, str) else None


# --------------------------------------------------------------------------- errors


def connection_error(error: httpx.TransportError) -> errors.APIConnectionError:
    """The client exception for a transport failure (raise it ``from error``)."""
    try:
        request: httpx.Request | None = error.request
    except RuntimeError:  # an httpx error raised without a request attached
        request = None
    where = f" ({request.method} {request.url})" if request is not None else ""
    if isinstance(error, httpx.TimeoutException):
        kind = type(error).__name__.removesuffix("Timeout").lower() or "request"
        return errors.APITimeoutError(f"{kind} timeout{where}: {error}", request=request)
    return errors.APIConnectionError(
        f"could not reach the design service{where}: {error or type(error).__name__}",
        request=request,
    )


def read_problem(response: httpx.Response) -> Problem:
    """The problem document of an error response (its body must have been read).

    A body that is not one (a proxy's HTML page, a bare string) is summarised as one, so
    every status error has a ``title`` and, when the body had text, a ``detail``.
    """
    try:
        return Problem.model_validate_json(response.content)
    except pydantic.ValidationError:
        pass
    text = response.text.strip()
    return Problem(
        title=response.reason_phrase or f"HTTP {response.status_code}",
        status=response.status_code,
        detail=text[:500] or None,
        instance=response.request.url.path,
    )


def status_error(response: httpx.Response) -> errors.APIStatusError:
    """The client exception for a non-2xx ``response`` (its body must have been read)."""
    status = response.status_code
    problem = read_problem(response)
    cls = _STATUS_ERRORS.get(status) or (
        errors.ServerError if status >= 500 else errors.APIStatusError
    )
    by_type = _TYPE_ERRORS.get(problem.type or "")
    if by_type is not None and issubclass(by_type, cls):
        cls = by_type
    return cls(errors.format_problem(problem), response=response, problem=problem,
               retry_after_s=parse_retry_after(response.headers))


# --------------------------------------------------------------------------- responses


def parse_response(model: type[Model], response: httpx.Response) -> Model:
    """``model.model_validate_json(response.content)``, as a client error if it fails."""
    try:
        return model.model_validate_json(response.content)
    except pydantic.ValidationError as exc:
        raise errors.APIResponseValidationError(
            f"{response.request.method} {response.request.url} answered {response.status_code} "
            f"with a body that is not a {model.__name__}: {exc.error_count()} error(s), "
            f"first: {exc.errors()[0]['msg']}",
            response=response,
        ) from exc


_SCENARIO_LIST: Final = pydantic.TypeAdapter(list[ScenarioSummary])


def parse_scenarios(response: httpx.Response) -> list[ScenarioSummary]:
    """The body of ``GET /v1/scenarios``: a JSON array of scenario summaries."""
    try:
        return _SCENARIO_LIST.validate_json(response.content)
    except pydantic.ValidationError as exc:
        raise errors.APIResponseValidationError(
            f"GET {response.request.url} answered {response.status_code} with a body that is "
            f"not a list of ScenarioSummary: {exc.errors()[0]['msg']}",
            response=response,
        ) from exc


_ACTUATOR_LIST: Final = pydantic.TypeAdapter(list[ActuatorSummary])


def parse_actuators(response: httpx.Response) -> list[ActuatorSummary]:
    """The body of ``GET /v1/actuators``: a JSON array of built-in actuators."""
    try:
        return _ACTUATOR_LIST.validate_json(response.content)
    except pydantic.ValidationError as exc:
        raise errors.APIResponseValidationError(
            f"GET {response.request.url} answered {response.status_code} with a body that is "
            f"not a list of ActuatorSummary: {exc.errors()[0]['msg']}",
            response=response,
        ) from exc


# --------------------------------------------------------------------------- operations


@dataclass(frozen=True, slots=True)
class Call(Generic[T]):
    """One operation of the API, ready to send: what both clients' methods build."""

    method: str
    path: str  # under /v1, already quoted
    parse: Callable[[httpx.Response], T]
    json: dict[str, Any] | None = None
    params: dict[str, str | int] = field(default_factory=dict)
    headers: dict[str, str] = field(default_factory=dict)

    def request_headers(self) -> dict[str, str]:
        return {**default_headers(), **self.headers}


def _parser(model: type[Model]) -> Callable[[httpx.Response], Model]:
    def parse(response: httpx.Response) -> Model:
        return parse_response(model, response)

    return parse


def design_call(request: DesignRequestLike) -> Call[DesignResponse]:
    return Call("POST", "/designs", _parser(DesignResponse), json=encode_body(request))


def get_design_call(design_id: str, include_history: bool = False) -> Call[DesignResponse]:
    params: dict[str, str | int] = {"include": "history"} if include_history else {}
    return Call("GET", make_path("/designs/{}", design_id), _parser(DesignResponse),
                params=params)


def get_design_request_call(design_id: str) -> Call[DesignRequest]:
    return Call("GET", make_path("/designs/{}/request", design_id), _parser(DesignRequest))


def export_call(
    design_id: str, format: ExportFormat = "json", table: ExportTable | None = None
) -> Call[DesignExport] | Call[str]:
    """``GET /v1/designs/{id}/export``: the sheet as a DesignExport (json) or CSV text."""
    if format not in ("csv", "json"):
        raise ValueError(f"format must be 'csv' or 'json', got {format!r}")
    params: dict[str, str | int] = {"format": format}
    if table is not None:
        params["table"] = table
    path = make_path("/designs/{}/export", design_id)
    if format == "csv":
        return Call("GET", path, _text, params=params,
                    headers={"Accept": "text/csv, application/problem+json"})
    return Call("GET", path, _parser(DesignExport), params=params)


def _text(response: httpx.Response) -> str:
    return response.text


def list_designs_call(limit: int | None, cursor: str | None) -> Call[DesignList]:
    params: dict[str, str | int] = {}
    if limit is not None:
        params["limit"] = limit
    if cursor is not None:
        params["cursor"] = cursor
    return Call("GET", "/designs", _parser(DesignList), params=params)


def simulate_call(request: SimulationRequestLike) -> Call[SimulationResponse]:
    return Call("POST", "/simulations", _parser(SimulationResponse), json=encode_body(request))


def scenarios_call() -> Call[list[ScenarioSummary]]:
    return Call("GET", "/scenarios", parse_scenarios)


def scenario_call(name: str) -> Call[DesignRequest]:
    return Call("GET", make_path("/scenarios/{}", name), _parser(DesignRequest))


def actuators_call() -> Call[list[ActuatorSummary]]:
    return Call("GET", "/actuators", parse_actuators)


# --------------------------------------------------------------------------- jobs and sweeps

JobLike = Accepted | Job | str
"""A job to wait for: what ``submit`` returned, a polled Job, or the job's id."""


def job_id_of(job: JobLike) -> str:
    return job if isinstance(job, str) else job.id


def submit_call(request: DesignRequestLike) -> Call[Accepted]:
    """``POST /v1/designs`` with ``Prefer: respond-async``: 202 and the job (RFC 7240)."""
    return Call("POST", "/designs", _parser(Accepted), json=encode_body(request),
                headers={"Prefer": "respond-async"})


def get_job_call(job_id: str) -> Call[Job]:
    return Call("GET", make_path("/jobs/{}", job_id), _parser(Job))


def cancel_job_call(job_id: str) -> Call[Job]:
    return Call("DELETE", make_path("/jobs/{}", job_id), _parser(Job))


def sweep_call(request: SweepRequestLike) -> Call[Accepted]:
    return Call("POST", "/sweeps", _parser(Accepted), json=encode_body(request))


def get_sweep_call(sweep_id: str) -> Call[Sweep]:
    return Call("GET", make_path("/sweeps/{}", sweep_id), _parser(Sweep))


def cancel_sweep_call(sweep_id: str) -> Call[Sweep]:
    return Call("DELETE", make_path("/sweeps/{}", sweep_id), _parser(Sweep))


def design_id_of(href: str) -> str:
    """The design id at the end of a ``design_href`` (``/v1/designs/{id}``)."""
    return href.rstrip("/").rsplit("/", 1)[-1]


@dataclass
class Waiter:
    """The decisions of ``wait()`` / ``wait_sweep()``, without the I/O: what a polled state
    means, whom to tell about progress, and how long to sleep before the next poll.

    Polls start ``first_s`` apart and back off by ``factor`` up to ``max_s`` (a long solve
    is not polled ten times a second); ``timeout_s`` (None: forever) bounds the whole wait.
    """

    href: str
    progress: Callable[[float], None] | None = None
    timeout_s: float | None = None
    first_s: float = 0.2
    factor: float = 1.5
    max_s: float = 2.0
    _polls: int = 0
    _started: float = field(default_factory=time.monotonic)
    _last_share: float = -1.0

    def _report(self, share: float) -> None:
        if self.progress is not None and share != self._last_share:
            self._last_share = share
            self.progress(share)

    def job_done(self, job: Job) -> str | None:
        """The design id once the job succeeded; None while it runs.

        Raises JobFailedError (with the problem document) or JobCancelledError.
        """
        self._report(job.progress)
        if job.state == "succeeded":
            if job.design_href is None:
                raise errors.JobFailedError(f"{self.href} succeeded without a design",
                                            href=self.href, problem=None)
            return design_id_of(job.design_href)
        if job.state == "failed":
            detail = errors.format_problem(job.problem) if job.problem else "no reason given"
            raise errors.JobFailedError(f"{self.href} failed: {detail}", href=self.href,
                                        problem=job.problem)
        if job.state == "cancelled":
            raise errors.JobCancelledError(f"{self.href} was cancelled", href=self.href)
        return None

    def sweep_done(self, sweep: Sweep) -> bool:
        """True once every item has finished (items may have failed: see their state).

        Raises JobCancelledError for a cancelled sweep.
        """
        self._report(sweep.progress)
        if sweep.state == "cancelled":
            raise errors.JobCancelledError(f"{self.href} was cancelled", href=self.href)
        return sweep.state in ("succeeded", "failed")

    def delay(self) -> float:
        """Seconds to sleep before the next poll; raises WaitTimeoutError past the timeout."""
        delay = min(self.first_s * self.factor**self._polls, self.max_s)
        self._polls += 1
        if self.timeout_s is not None:
            left = self.timeout_s - (time.monotonic() - self._started)
            if left <= 0:
                raise errors.WaitTimeoutError(
                    f"gave up waiting for {self.href} after {self.timeout_s:g} s; it goes on "
                    "in the service", href=self.href)
            delay = min(delay, left)
        return delay
