"""The client against real servers on loopback: the service under uvicorn, and a tiny
stdlib server that misbehaves on purpose (503 with Retry-After, a slow answer)."""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import httpx
import numpy as np
import pytest

import client
from api_schemas import DesignRequest, DesignResponse, SimulationResponse

# A small problem: four segments along a gentle S, one start, few iterations (plumbing only).
DESIGN = {
    "path": {"points_m": [[0.0, 0.0], [0.001, -0.014], [0.003, -0.028], [0.004, -0.042],
                          [0.004, -0.056]]},
    "obstacles": [{"center_m": [0.009, -0.030], "radius_m": 0.002}],
    "solver": {"starts": 1, "max_iterations": 15, "time_limit_s": 20.0},
}


def _design(seed: int) -> dict[str, Any]:
    """A distinct body per test (the service answers a repeated body from its store)."""
    return {**DESIGN, "solver": {**DESIGN["solver"], "seed": seed}}


# ------------------------------------------------------------------- the service


def test_sync_client_designs_stores_lists_and_simulates(live_server: str) -> None:
    with client.DesignClient(live_server) as api:
        result = api.design(DesignRequest.model_validate_json(json.dumps(_design(1))))
        assert isinstance(result, DesignResponse)
        assert [s.step for s in result.shapes] == [1, 2, 3, 4]
        assert len(result.magnetization) == 4 and len(result.fields) == 4
        assert result.baseline is not None  # compare_baseline defaults to true

        assert api.get_design(result.id) == result
        assert result.id in [item.id for item in api.list_designs(limit=100).items]

        # The forward simulation of the design's own inputs reproduces its predicted shapes.
        simulation = api.simulate({
            "magnetization": {"mode": "fixed",
                              "vectors_a_m2": [m.vector_a_m2 for m in result.magnetization]},
            "fields_t": [f.vector_t for f in result.fields],
            "obstacles": DESIGN["obstacles"],
        })
    assert isinstance(simulation, SimulationResponse)
    for simulated, designed in zip(simulation.shapes, result.shapes, strict=True):
        np.testing.assert_allclose(simulated.points_m, designed.points_m, atol=1e-6)


async def test_async_client_has_the_same_methods(live_server: str) -> None:
    async with client.AsyncDesignClient(live_server) as api:
        result = await api.design(_design(2))
        again = await api.get_design(result.id)
        page = await api.list_designs(limit=1)
        with pytest.raises(client.NotFoundError):
            await api.get_design("0" * 32)
    assert again.id == result.id and again.metrics == result.metrics
    assert len(page.items) == 1


def test_schema_violation_is_invalid_problem_error_with_field_locations(
    live_server: str,
) -> None:
    body = {**DESIGN, "obstacles": [{"center_m": [0.0, -0.03], "radius_m": -0.002}]}
    with client.DesignClient(live_server) as api, pytest.raises(
        client.InvalidProblemError
    ) as info:
        api.design(body)
    error = info.value
    assert error.status_code == 422 and error.problem.status == 422
    assert [e.loc for e in error.errors] == [["body", "obstacles", 0, "radius_m"]]
    assert "obstacles.0.radius_m" in str(error)


def test_physically_invalid_problem_is_invalid_problem_error_with_detail(
    live_server: str,
) -> None:
    short = {"path": {"points_m": [[0.0, 0.0], [0.0, -0.005]]}}  # shorter than one segment
    with client.DesignClient(live_server) as api, pytest.raises(
        client.InvalidProblemError
    ) as info:
        api.design(short)
    assert info.value.detail and info.value.title == "Invalid design problem"


def test_unknown_ids_and_routes_are_not_found(live_server: str) -> None:
    with client.DesignClient(live_server) as api:
        with pytest.raises(client.NotFoundError, match="no design"):
            api.get_design("no-such-design")
        with pytest.raises(client.NotFoundError):
            api.scenario("no-such-scenario")


def test_nothing_listening_is_a_connection_error_not_a_timeout() -> None:
    with socket.socket() as sock:  # a port that was free a moment ago, now closed
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    with client.DesignClient(f"http://127.0.0.1:{port}", max_retries=1) as api, pytest.raises(
        client.APIConnectionError
    ) as info:
        api.scenarios()
    assert not isinstance(info.value, client.APITimeoutError)
    assert isinstance(info.value.__cause__, httpx.ConnectError)


# ---------------------------------------------------------- a misbehaving server


class _Flaky(BaseHTTPRequestHandler):
    """/v1/scenarios: 503 with Retry-After the first time, then []; /v1/designs/slow: slow."""

    calls: list[tuple[float, str]]

    def do_GET(self) -> None:
        self.calls.append((time.monotonic(), self.path))
        if self.path.startswith("/v1/designs/slow"):
            time.sleep(1.0)
            self._send(200, b"{}", "application/json")
        elif len([c for c in self.calls if c[1] == self.path]) == 1:
            body = json.dumps({"type": "urn:tentacle:problem:saturated", "title": "Busy",
                               "status": 503, "detail": "all workers are busy"}).encode()
            self._send(503, body, "application/problem+json", {"Retry-After": "1"})
        else:
            self._send(200, b"[]", "application/json")

    def _send(self, status: int, body: bytes, media: str,
              headers: dict[str, str] | None = None) -> None:
        self.send_response(status)
        self.send_header("Content-Type", media)
        self.send_header("Content-Length", str(len(body)))
        for key, value in (headers or {}).items():
            self.send_header(key, value)
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, format: str, *args: Any) -> None:  # keep the test output clean
        pass


@pytest.fixture
def flaky_server() -> Iterator[tuple[str, list[tuple[float, str]]]]:
    calls: list[tuple[float, str]] = []
    handler = type("Handler", (_Flaky,), {"calls": calls})
    server = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}", calls
    finally:
        server.shutdown()
        server.server_close()


def test_sync_client_waits_retry_after_then_succeeds(
    flaky_server: tuple[str, list[tuple[float, str]]],
) -> None:
    url, calls = flaky_server
    with client.DesignClient(url) as api:
        assert api.scenarios() == []
    assert len(calls) == 2
    assert calls[1][0] - calls[0][0] >= 0.95  # honoured Retry-After: 1 (no jitter on it)


async def test_async_client_waits_retry_after_then_succeeds(
    flaky_server: tuple[str, list[tuple[float, str]]],
) -> None:
    url, calls = flaky_server
    async with client.AsyncDesignClient(url) as api:
        assert await api.scenarios() == []
    assert len(calls) == 2 and calls[1][0] - calls[0][0] >= 0.95


def test_without_retries_the_503_is_a_server_error_with_retry_after(
    flaky_server: tuple[str, list[tuple[float, str]]],
) -> None:
    url, calls = flaky_server
    with client.DesignClient(url, max_retries=0) as api, pytest.raises(
        client.ServerError
    ) as info:
        api.scenarios()
    assert info.value.retry_after_s == 1.0 and info.value.detail == "all workers are busy"
    assert len(calls) == 1


def test_slow_answer_is_a_timeout_error(
    flaky_server: tuple[str, list[tuple[float, str]]],
) -> None:
    url, calls = flaky_server
    with client.DesignClient(url, timeout=httpx.Timeout(0.2, connect=2.0)) as api, pytest.raises(
        client.APITimeoutError, match="read timeout"
    ):
        api.get_design("slow")
    assert len(calls) == 1  # a read timeout is not retried: the solve would take as long
