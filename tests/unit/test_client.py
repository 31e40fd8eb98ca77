"""The client's request building, retry policy and error mapping, over httpx.MockTransport."""

from __future__ import annotations

import email.utils
import json
import random
import subprocess
import sys
import time
import types
from collections.abc import Callable
from typing import Any

import httpx
import pytest

import client
import client._async
import client._sync
from api_schemas import (
    AxialMagnetization,
    DesignList,
    DesignRequest,
    DesignResponse,
    PointsPath,
    ScenarioSummary,
    SimulationResponse,
)
from client import _base

BASE = "http://design.test"
PROBLEM = "application/problem+json"
Handler = Callable[[httpx.Request], httpx.Response]


def _problem(status: int, title: str, detail: str | None = None, **extra: Any) -> httpx.Response:
    body = {"type": "about:blank", "title": title, "status": status, "detail": detail, **extra}
    return httpx.Response(status, json=body, headers={"content-type": PROBLEM})


def _client(handler: Handler, **kwargs: Any) -> client.DesignClient:
    return client.DesignClient(
        BASE, http_client=httpx.Client(transport=httpx.MockTransport(handler)), **kwargs
    )


@pytest.fixture
def sleeps(monkeypatch: pytest.MonkeyPatch) -> list[float]:
    """Record the retry waits [s] instead of sleeping them."""
    waited: list[float] = []

    async def fake_async_sleep(seconds: float) -> None:
        waited.append(seconds)

    # the clients' own references to the modules, not the modules: a server running in
    # another thread of this process (the live_server fixture) keeps its real sleeps
    monkeypatch.setattr(client._sync, "time", types.SimpleNamespace(sleep=waited.append))
    monkeypatch.setattr(client._async, "asyncio",
                        types.SimpleNamespace(sleep=fake_async_sleep))
    return waited


# ----------------------------------------------------------------------- requests


def test_model_request_is_sent_in_full_with_discriminators_and_wire_aliases() -> None:
    request = DesignRequest(path=PointsPath(points_m=[[0.0, 0.0], [0.0, -0.056]]),
                            magnetization=AxialMagnetization())
    body = _base.encode_body(request)
    assert body["magnetization"] == {"mode": "axial"}  # exclude_unset would drop the tag
    assert body["path"]["points_m"] == [[0.0, 0.0], [0.0, -0.056]]
    assert "validate" in body and "validate_rod" not in body
    assert DesignRequest.model_validate_json(json.dumps(body)) == request


def test_mapping_request_is_sent_unchanged_so_the_service_validates_it() -> None:
    body = {"path": {"points_m": [[0, 0], [0, -0.05]]}, "raduis_m": 1}
    assert _base.encode_body(body) == body


@pytest.mark.parametrize("bad", [{"x": float("nan")}, {"x": object()}, [1, 2]])
def test_unserialisable_request_is_a_type_error_before_anything_is_sent(bad: Any) -> None:
    with pytest.raises(TypeError):
        _base.encode_body(bad)


def test_base_url_must_be_absolute_http() -> None:
    with pytest.raises(ValueError, match="absolute"):
        client.DesignClient("127.0.0.1:8000")


def test_every_method_uses_its_route_and_parses_the_contract_model(
    design_result_json: dict[str, Any],
) -> None:
    seen: list[tuple[str, str, Any]] = []
    scenario = {"path": {"points_m": [[0.0, 0.0], [0.0, -0.056]]},
                "solver": {"starts": 1}}
    simulation = {key: design_result_json[key] for key in ("magnetization", "fields", "shapes")}
    summary = {"id": "abc", "created_at": "2025-01-01T00:00:00Z", "status": "converged",
               "n_segments": 4, "href": "/v1/designs/abc"}
    answers = {
        ("POST", "/prefix/v1/designs"): (201, design_result_json),
        ("GET", "/prefix/v1/designs/a%2Fb"): (200, design_result_json),
        ("GET", "/prefix/v1/designs"): (200, {"items": [summary], "next_cursor": None}),
        ("POST", "/prefix/v1/simulations"): (200, simulation),
        ("GET", "/prefix/v1/scenarios"): (200, [{"name": "A", "href": "/v1/scenarios/A"}]),
        ("GET", "/prefix/v1/scenarios/A"): (200, scenario),
    }

    def handler(request: httpx.Request) -> httpx.Response:
        body = json.loads(request.content) if request.content else None
        seen.append((request.method, request.url.raw_path.decode(), body))
        assert request.headers["accept"].startswith("application/json")
        status, answer = answers[(request.method, request.url.raw_path.decode().split("?")[0])]
        return httpx.Response(status, json=answer)

    transport = httpx.MockTransport(handler)
    # A service behind a proxy, under a path prefix.
    with client.DesignClient(BASE + "/prefix/", http_client=httpx.Client(transport=transport)
                             ) as api:
        assert isinstance(api.design({"path": scenario["path"]}), DesignResponse)
        assert api.get_design("a/b").id == design_result_json["id"]
        page = api.list_designs(limit=5, cursor="c1")
        assert isinstance(page, DesignList) and page.items[0].id == "abc"
        assert isinstance(api.simulate({"fields_t": [[0.0, 0.01]]}), SimulationResponse)
        assert api.scenarios() == [ScenarioSummary(name="A", href="/v1/scenarios/A")]
        request = api.scenario("A")
        assert isinstance(request, DesignRequest) and request.solver.starts == 1
    assert [(m, p.split("?")[0]) for m, p, _ in seen] == [
        ("POST", "/prefix/v1/designs"), ("GET", "/prefix/v1/designs/a%2Fb"),
        ("GET", "/prefix/v1/designs"), ("POST", "/prefix/v1/simulations"),
        ("GET", "/prefix/v1/scenarios"), ("GET", "/prefix/v1/scenarios/A"),
    ]
    assert seen[0][2] == {"path": scenario["path"]}
    assert seen[2][1].endswith("?limit=5&cursor=c1")


def test_history_and_the_stored_request_are_asked_for_by_their_own_urls(
    design_result_json: dict[str, Any],
) -> None:
    urls: list[str] = []
    request_json = {"path": {"points_m": [[0.0, 0.0], [0.0, -0.056]]}}

    def handler(request: httpx.Request) -> httpx.Response:
        urls.append(request.url.raw_path.decode())
        if request.url.path.endswith("/request"):
            return httpx.Response(200, json=request_json)
        return httpx.Response(200, json=design_result_json)

    with _client(handler) as api:
        assert api.get_design("abc").diagnostics.history == []  # the fixture's (empty) log
        api.get_design("abc", include_history=True)
        stored = api.get_design_request("abc")
    assert urls == ["/v1/designs/abc", "/v1/designs/abc?include=history",
                    "/v1/designs/abc/request"]
    assert isinstance(stored, DesignRequest) and stored.tentacle.n_segments is None


async def test_async_client_asks_for_history_the_same_way(
    design_result_json: dict[str, Any],
) -> None:
    urls: list[str] = []

    def handler(request: httpx.Request) -> httpx.Response:
        urls.append(request.url.raw_path.decode())
        return httpx.Response(200, json=design_result_json)

    async with _async_client(handler) as api:
        await api.get_design("abc", include_history=True)
    assert urls == ["/v1/designs/abc?include=history"]


def test_per_call_timeout_overrides_the_client_default() -> None:
    timeouts: list[dict[str, Any]] = []

    def handler(request: httpx.Request) -> httpx.Response:
        timeouts.append(request.extensions["timeout"])
        return httpx.Response(200, json=[])

    with _client(handler, timeout=httpx.Timeout(30.0, connect=2.0)) as api:
        api.scenarios()
        api.scenarios(timeout=3.0)
    assert timeouts[0] == {"connect": 2.0, "read": 30.0, "write": 30.0, "pool": 30.0}
    assert timeouts[1]["read"] == 3.0
    assert httpx.Timeout(120.0, connect=5.0) == client.DEFAULT_TIMEOUT


def test_client_closes_its_own_pool_but_not_an_injected_one() -> None:
    injected = httpx.Client(transport=httpx.MockTransport(lambda r: httpx.Response(200)))
    with client.DesignClient(BASE, http_client=injected):
        pass
    assert not injected.is_closed
    with client.DesignClient(BASE) as own:
        pool = own._http
    assert pool.is_closed


# ------------------------------------------------------------------- error mapping


@pytest.mark.parametrize(
    ("status", "cls"),
    [
        (400, client.BadRequestError),
        (404, client.NotFoundError),
        (409, client.ConflictError),
        (422, client.InvalidProblemError),
        (429, client.RateLimitError),
        (500, client.ServerError),
        (503, client.ServerError),
        (418, client.APIStatusError),
    ],
)
def test_status_maps_to_its_error_class_carrying_the_problem(
    status: int, cls: type[client.APIStatusError]
) -> None:
    def handler(request: httpx.Request) -> httpx.Response:
        return _problem(status, "Something", "what went wrong", instance="/v1/scenarios")

    with _client(handler, max_retries=0) as api, pytest.raises(cls) as info:
        api.scenarios()
    error = info.value
    assert type(error) is cls and isinstance(error, client.DesignError)
    assert error.status_code == status and error.problem.status == status
    assert (error.title, error.detail, error.instance) == ("Something", "what went wrong",
                                                           "/v1/scenarios")
    assert str(error) == f"{status} Something: what went wrong"


def test_validation_problem_lists_its_field_errors() -> None:
    errors = [{"loc": ["body", "obstacles", 0, "radius_m"], "msg": "Input should be > 0",
               "type": "greater_than"}]

    def handler(request: httpx.Request) -> httpx.Response:
        return _problem(422, "Invalid request", "1 invalid field", errors=errors)

    with _client(handler) as api, pytest.raises(client.InvalidProblemError) as info:
        api.design({"path": {"points_m": [[0, 0], [0, -0.05]]}})
    assert info.value.errors[0].loc == ["body", "obstacles", 0, "radius_m"]
    assert info.value.errors[0].type == "greater_than"
    assert "obstacles.0.radius_m: Input should be > 0" in str(info.value)


def test_error_body_that_is_no_problem_document_is_summarised_as_one() -> None:
    def handler(request: httpx.Request) -> httpx.Response:
        return httpx.Response(502, text="<html>Bad gateway</html>",
                              headers={"x-request-id": "r-1"})

    with _client(handler, max_retries=0) as api, pytest.raises(client.ServerError) as info:
        api.get_design("x")
    assert info.value.title == "Bad Gateway"
    assert info.value.detail == "<html>Bad gateway</html>"
    assert info.value.request_id == "r-1"
    assert info.value.errors == []


def test_success_body_that_breaks_the_contract_is_a_response_validation_error() -> None:
    with _client(lambda r: httpx.Response(200, json={"id": 3})) as api, pytest.raises(
        client.APIResponseValidationError, match="not a DesignResponse"
    ) as info:
        api.get_design("x")
    assert info.value.status_code == 200


def test_refused_connection_is_a_connection_error_with_the_httpx_cause(
    sleeps: list[float],
) -> None:
    def handler(request: httpx.Request) -> httpx.Response:
        raise httpx.ConnectError("connection refused", request=request)

    with _client(handler, max_retries=2) as api, pytest.raises(client.APIConnectionError) as info:
        api.scenarios()
    assert not isinstance(info.value, client.APITimeoutError)
    assert isinstance(info.value.__cause__, httpx.ConnectError)
    assert info.value.request is not None and info.value.request.url.path == "/v1/scenarios"
    assert len(sleeps) == 2  # retried twice, then gave up


def test_read_timeout_is_a_timeout_error_and_is_not_retried(sleeps: list[float]) -> None:
    calls = []

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(request)
        raise httpx.ReadTimeout("timed out", request=request)

    with _client(handler) as api, pytest.raises(client.APITimeoutError, match="read timeout"):
        api.design({"path": {"points_m": [[0, 0], [0, -0.05]]}})
    assert len(calls) == 1 and sleeps == []


def test_connect_timeout_is_a_timeout_error_and_is_retried(sleeps: list[float]) -> None:
    def handler(request: httpx.Request) -> httpx.Response:
        raise httpx.ConnectTimeout("timed out", request=request)

    with _client(handler, max_retries=1) as api, pytest.raises(client.APITimeoutError) as info:
        api.scenarios()
    assert isinstance(info.value, client.APIConnectionError)
    assert len(sleeps) == 1


# ----------------------------------------------------------------------- retries


def _flaky(failures: list[httpx.Response], final: httpx.Response) -> tuple[Handler, list[int]]:
    calls: list[int] = []

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(1)
        return failures[len(calls) - 1] if len(calls) <= len(failures) else final

    return handler, calls


def test_503_with_retry_after_is_retried_after_the_advertised_wait(sleeps: list[float]) -> None:
    busy = _problem(503, "Busy", "all workers busy")
    busy.headers["Retry-After"] = "7"
    handler, calls = _flaky([busy], httpx.Response(200, json=[]))
    with _client(handler) as api:
        assert api.scenarios() == []
    assert len(calls) == 2 and sleeps == [7.0]


@pytest.mark.parametrize("status", [422, 503])
def test_a_solve_overrun_is_never_retried_and_says_what_to_change(
    sleeps: list[float], status: int
) -> None:
    """The service answers an overrun 422 (not retried, as every 4xx); one relayed as a 503
    (an older service, a gateway) is not retried either: its problem type says the request
    would overrun again."""
    overrun = _problem(status, "Solve overran its time limit",
                       "the solve ran longer than 80 s and was stopped",
                       type="urn:tentacle:problem:solve-overrun")
    overrun.headers["Retry-After"] = "1"
    handler, calls = _flaky([overrun] * 3, httpx.Response(200, json=[]))
    expected = client.SolveOverrunError if status == 422 else client.ServerError
    with _client(handler, max_retries=2) as api, pytest.raises(expected) as info:
        api.scenarios()
    assert len(calls) == 1 and sleeps == []
    assert info.value.type == "urn:tentacle:problem:solve-overrun"
    assert "80 s" in str(info.value)


def test_a_503_of_another_type_is_still_retried(sleeps: list[float]) -> None:
    lost = _problem(503, "Solve interrupted", "a worker process died",
                    type="urn:tentacle:problem:worker-lost")
    handler, calls = _flaky([lost], httpx.Response(200, json=[]))
    with _client(handler) as api:
        assert api.scenarios() == []
    assert len(calls) == 2 and len(sleeps) == 1


def test_429_gives_up_after_max_retries_and_reports_retry_after(sleeps: list[float]) -> None:
    limited = _problem(429, "Too many requests")
    limited.headers["Retry-After"] = "1"
    handler, calls = _flaky([limited] * 5, httpx.Response(200, json=[]))
    with _client(handler, max_retries=2) as api, pytest.raises(client.RateLimitError) as info:
        api.scenarios()
    assert len(calls) == 3 and sleeps == [1.0, 1.0]
    assert info.value.retry_after_s == 1.0


@pytest.mark.parametrize("status", [400, 404, 422, 500])
def test_errors_that_describe_the_request_or_a_bug_are_not_retried(
    status: int, sleeps: list[float]
) -> None:
    handler, calls = _flaky([_problem(status, "No")] * 3, httpx.Response(200, json=[]))
    with _client(handler) as api, pytest.raises(client.APIStatusError):
        api.scenarios()
    assert len(calls) == 1 and sleeps == []


def test_retry_after_beyond_sixty_seconds_falls_back_to_backoff(sleeps: list[float]) -> None:
    busy = _problem(503, "Busy")
    busy.headers["Retry-After"] = "3600"
    handler, _ = _flaky([busy], httpx.Response(200, json=[]))
    with _client(handler) as api:
        api.scenarios()
    assert len(sleeps) == 1 and 0.375 <= sleeps[0] <= 0.5


def test_backoff_doubles_is_capped_at_eight_seconds_and_jitters_by_a_quarter() -> None:
    policy = client.RetryPolicy(max_retries=10)
    rng = random.Random(0)
    for attempt in range(8):
        nominal = min(0.5 * 2**attempt, 8.0)
        draws = [policy.backoff(attempt, rng) for _ in range(200)]
        assert all(0.75 * nominal <= d <= nominal for d in draws)
        assert max(draws) - min(draws) > 0.2 * nominal  # the jitter is really there
    with pytest.raises(ValueError):
        client.RetryPolicy(max_retries=-1)


def test_retry_after_accepts_seconds_and_http_dates() -> None:
    now = time.time()
    date = email.utils.formatdate(now + 30, usegmt=True)
    assert _base.parse_retry_after(httpx.Headers({"Retry-After": date}), now=now) == (
        pytest.approx(30, abs=1.0)
    )
    assert _base.parse_retry_after(httpx.Headers({"Retry-After": "2.5"})) == 2.5
    assert _base.parse_retry_after(httpx.Headers({"Retry-After": "-3"})) == 0.0
    assert _base.parse_retry_after(httpx.Headers({"Retry-After": "soon"})) is None
    assert _base.parse_retry_after(httpx.Headers()) is None


# ------------------------------------------------------------------------- async


def _async_client(handler: Handler, **kwargs: Any) -> client.AsyncDesignClient:
    return client.AsyncDesignClient(
        BASE, http_client=httpx.AsyncClient(transport=httpx.MockTransport(handler)), **kwargs
    )


async def test_async_client_retries_503_then_parses_the_design(
    design_result_json: dict[str, Any], sleeps: list[float]
) -> None:
    busy = _problem(503, "Busy")
    busy.headers["Retry-After"] = "0"
    handler, calls = _flaky([busy], httpx.Response(201, json=design_result_json))
    async with _async_client(handler) as api:
        result = await api.design({"path": {"points_m": [[0, 0], [0, -0.05]]}})
    assert result.baseline is not None and result.baseline.shape_error_reduction == 0.8
    assert len(calls) == 2 and sleeps == [0.0]


async def test_async_client_maps_errors_like_the_sync_one(sleeps: list[float]) -> None:
    def handler(request: httpx.Request) -> httpx.Response:
        if request.url.path.endswith("/nope"):
            return _problem(404, "Not found", "no scenario 'nope'")
        raise httpx.ConnectError("refused", request=request)

    async with _async_client(handler, max_retries=1) as api:
        with pytest.raises(client.NotFoundError, match="no scenario 'nope'"):
            await api.scenario("nope")
        with pytest.raises(client.APIConnectionError):
            await api.list_designs()
    assert len(sleeps) == 1


def test_client_imports_neither_the_numerics_nor_the_service() -> None:
    """The client installs without the numerical stack: importing it (and client.plot, whose
    matplotlib import is lazy) must not pull solvers, service, numpy or the web framework."""
    code = (
        "import sys, client, client.plot\n"
        "banned = ('solvers', 'service', 'numpy', 'scipy', 'cvxpy', 'fastapi', 'matplotlib')\n"
        "print(sorted({m.split('.')[0] for m in sys.modules} & set(banned)))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "[]"
