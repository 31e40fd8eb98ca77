"""The blocking client: :class:`DesignClient`."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from types import TracebackType
from typing import Any, Literal, TypeVar, overload

import httpx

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
    ScenarioSummary,
    SimulationResponse,
    Sweep,
)

from . import _base
from ._base import (
    DEFAULT_MAX_RETRIES,
    DEFAULT_TIMEOUT,
    DesignRequestLike,
    SimulationRequestLike,
    SweepRequestLike,
)

__all__ = ["DesignClient"]

_log = logging.getLogger("client")
T = TypeVar("T")
TimeoutLike = float | httpx.Timeout | None


class DesignClient:
    """Blocking client of the design service.

    Parameters
    ----------
    base_url : str
        Where the service runs, e.g. ``"http://127.0.0.1:8000"`` (``/v1`` is added).
    timeout : float or httpx.Timeout
        Per-request timeout [s]; default ``httpx.Timeout(120, connect=5)``: a solve is slow,
        a connect is not. Every method also takes ``timeout=`` for one call (``None``
        there means the client's; ``httpx.Timeout(None)`` waits forever).
    max_retries : int
        Retries after the first attempt on connect failures and on 408/429/502/503/504
        (never a ``solve-overrun``: the same request would overrun again), with backoff
        ``min(0.5 * 2**attempt, 8)`` s less up to 25 % jitter, or the
        service's ``Retry-After`` when it is at most 60 s.
    http_client : httpx.Client, optional
        A client to send through (a ``fastapi.testclient.TestClient``, a client with
        proxies or certificates). It is not closed by :meth:`close`.

    Every method returns the contract's model (``api_schemas``) and raises a
    :class:`~client.errors.DesignError`; requests are models or plain mappings.
    Use it as a context manager, or call :meth:`close`.
    """

    def __init__(
        self,
        base_url: str,
        *,
        timeout: float | httpx.Timeout = DEFAULT_TIMEOUT,
        max_retries: int = DEFAULT_MAX_RETRIES,
        http_client: httpx.Client | None = None,
    ) -> None:
        self.base_url = _base.normalize_base_url(base_url)
        self.timeout = timeout
        self.retry = _base.RetryPolicy(max_retries=max_retries)
        self._owns_http = http_client is None
        self._http = http_client if http_client is not None else httpx.Client(timeout=timeout)

    # ------------------------------------------------------------------ operations
    def design(self, request: DesignRequestLike, *, timeout: TimeoutLike = None
               ) -> DesignResponse:
        """``POST /v1/designs``: solve a design problem (a run that does not converge is
        still a result; ``status`` says how it ended)."""
        return self._send(_base.design_call(request), timeout)

    def get_design(self, design_id: str, *, include_history: bool = False,
                   timeout: TimeoutLike = None) -> DesignResponse:
        """``GET /v1/designs/{id}``: a stored design. Raises NotFoundError for unknown ids.

        ``include_history``: with ``diagnostics.history``, the per-iteration log (left out
        by default: it is most of a response's size)."""
        return self._send(_base.get_design_call(design_id, include_history), timeout)

    def get_design_request(self, design_id: str, *, timeout: TimeoutLike = None
                           ) -> DesignRequest:
        """``GET /v1/designs/{id}/request``: the request a stored design answers."""
        return self._send(_base.get_design_request_call(design_id), timeout)

    @overload
    def export(self, design_id: str, format: Literal["json"] = ..., *,
               table: None = ..., timeout: TimeoutLike = None) -> DesignExport: ...

    @overload
    def export(self, design_id: str, format: Literal["csv"], *,
               table: ExportTable | None = ..., timeout: TimeoutLike = None) -> str: ...

    def export(self, design_id: str, format: ExportFormat = "json", *,
               table: ExportTable | None = None, timeout: TimeoutLike = None
               ) -> DesignExport | str:
        """``GET /v1/designs/{id}/export``: the design as a fabrication and actuation sheet
        (docs/export.md). ``format="json"`` gives a :class:`~api_schemas.DesignExport`;
        ``"csv"`` the CSV text, both tables or, with ``table="segments"`` / ``"steps"``,
        that one alone. Raises NotFoundError for unknown ids."""
        call: Any = _base.export_call(design_id, format, table)
        return self._send(call, timeout)

    def list_designs(self, *, limit: int | None = None, cursor: str | None = None,
                     timeout: TimeoutLike = None) -> DesignList:
        """``GET /v1/designs``: one page of stored designs, newest first; pass the page's
        ``next_cursor`` as ``cursor`` for the next one."""
        return self._send(_base.list_designs_call(limit, cursor), timeout)

    def simulate(self, request: SimulationRequestLike, *, timeout: TimeoutLike = None
                 ) -> SimulationResponse:
        """``POST /v1/simulations``: the predicted insertion for a given magnetisation and
        fields (with a ``path``, compared with it)."""
        return self._send(_base.simulate_call(request), timeout)

    def scenarios(self, *, timeout: TimeoutLike = None) -> list[ScenarioSummary]:
        """``GET /v1/scenarios``: the built-in scenarios."""
        return self._send(_base.scenarios_call(), timeout)

    def scenario(self, name: str, *, timeout: TimeoutLike = None) -> DesignRequest:
        """``GET /v1/scenarios/{name}``: a built-in scenario as a ready request."""
        return self._send(_base.scenario_call(name), timeout)

    def actuators(self, *, timeout: TimeoutLike = None) -> list[ActuatorSummary]:
        """``GET /v1/actuators``: the built-in actuators; put one's ``source`` into a
        request's ``actuation.source``."""
        return self._send(_base.actuators_call(), timeout)

    # ------------------------------------------------------------------ jobs and sweeps
    def submit(self, request: DesignRequestLike, *, timeout: TimeoutLike = None) -> Accepted:
        """``POST /v1/designs`` with ``Prefer: respond-async``: start the design as a job and
        return at once (``id``, ``state``, ``href``); :meth:`wait` for its result."""
        return self._send(_base.submit_call(request), timeout)

    def get_job(self, job_id: str, *, timeout: TimeoutLike = None) -> Job:
        """``GET /v1/jobs/{id}``: a job's state and progress."""
        return self._send(_base.get_job_call(job_id), timeout)

    def cancel_job(self, job_id: str, *, timeout: TimeoutLike = None) -> Job:
        """``DELETE /v1/jobs/{id}``: cancel a queued or running job (ConflictError if it has
        finished already)."""
        return self._send(_base.cancel_job_call(job_id), timeout)

    def wait(self, job: _base.JobLike, *, progress: Callable[[float], None] | None = None,
             timeout_s: float | None = None, include_history: bool = False
             ) -> DesignResponse:
        """Poll a job until it ends; its design once it succeeded.

        ``progress`` is called with the share done [-] whenever it changes;
        ``include_history`` fetches the design with ``diagnostics.history`` (as
        ``get_design``: a job's request has no say in it). Raises
        JobFailedError (``.problem`` says why), JobCancelledError, or WaitTimeoutError after
        ``timeout_s`` [s] (the job goes on in the service).
        """
        job_id = _base.job_id_of(job)
        waiter = _base.Waiter(_base.make_path("/v1/jobs/{}", job_id), progress, timeout_s)
        while True:
            design_id = waiter.job_done(self.get_job(job_id))
            if design_id is not None:
                return self.get_design(design_id, include_history=include_history)
            time.sleep(waiter.delay())

    def sweep(self, request: SweepRequestLike, *, timeout: TimeoutLike = None) -> Accepted:
        """``POST /v1/sweeps``: start a sweep (one design per grid combination)."""
        return self._send(_base.sweep_call(request), timeout)

    def get_sweep(self, sweep_id: str, *, timeout: TimeoutLike = None) -> Sweep:
        """``GET /v1/sweeps/{id}``: a sweep's state, progress and items so far."""
        return self._send(_base.get_sweep_call(sweep_id), timeout)

    def cancel_sweep(self, sweep_id: str, *, timeout: TimeoutLike = None) -> Sweep:
        """``DELETE /v1/sweeps/{id}``: cancel the items not finished yet."""
        return self._send(_base.cancel_sweep_call(sweep_id), timeout)

    def wait_sweep(self, sweep: Accepted | Sweep | str, *,
                   progress: Callable[[float], None] | None = None,
                   on_update: Callable[[Sweep], None] | None = None,
                   timeout_s: float | None = None) -> Sweep:
        """Poll a sweep until every item has finished; the sweep with all its items.

        ``progress`` gets the share done [-]; ``on_update`` every polled Sweep (items fill
        in while it runs). Raises JobCancelledError or WaitTimeoutError.
        """
        sweep_id = sweep if isinstance(sweep, str) else sweep.id
        waiter = _base.Waiter(_base.make_path("/v1/sweeps/{}", sweep_id), progress, timeout_s)
        while True:
            state = self.get_sweep(sweep_id)
            if on_update is not None:
                on_update(state)
            if waiter.sweep_done(state):
                return state
            time.sleep(waiter.delay())

    # ------------------------------------------------------------------ plumbing
    def _send(self, call: _base.Call[T], timeout: TimeoutLike) -> T:
        request = self._http.build_request(
            call.method, _base.make_url(self.base_url, call.path), json=call.json,
            params=call.params, headers=call.request_headers(),
            timeout=self.timeout if timeout is None else timeout,
        )
        attempt = 0
        while True:
            try:
                response = self._http.send(request)
            except httpx.TransportError as exc:
                delay = self.retry.delay_after_error(exc, attempt)
                if delay is None:
                    raise _base.connection_error(exc) from exc
                reason: Any = type(exc).__name__
            else:
                if response.is_success:
                    return call.parse(response)
                delay = self.retry.delay_after_response(response, attempt)
                if delay is None:
                    raise _base.status_error(response)
                reason = response.status_code
                response.close()
            _log.info("%s %s: %s, retry %d in %.2f s", call.method, call.path, reason,
                      attempt + 1, delay)
            time.sleep(delay)
            attempt += 1

    def close(self) -> None:
        """Close the connection pool (not an injected ``http_client``)."""
        if self._owns_http:
            self._http.close()

    def __enter__(self) -> DesignClient:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"DesignClient({self.base_url!r})"
