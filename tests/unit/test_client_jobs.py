"""The clients' job and sweep waiting, against scripted answers (httpx.MockTransport)."""

from __future__ import annotations

import json
import types
from collections.abc import Iterator
from typing import Any

import httpx
import pytest

from client import (
    AsyncDesignClient,
    DesignClient,
    JobCancelledError,
    JobFailedError,
    WaitTimeoutError,
)
from client._base import Waiter

NOW = "2025-01-01T00:00:00Z"


def job(state: str, progress: float, **extra: Any) -> dict[str, Any]:
    return {"id": "j1", "state": state, "progress": progress, "created_at": NOW,
            "updated_at": NOW, **extra}


def scripted(states: list[dict[str, Any]], design: dict[str, Any] | None = None
             ) -> tuple[httpx.MockTransport, list[httpx.Request]]:
    seen: list[httpx.Request] = []
    answers: Iterator[dict[str, Any]] = iter(states)

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        if request.method == "POST":
            return httpx.Response(202, json={"id": "j1", "state": "queued",
                                             "href": "/v1/jobs/j1"},
                                  headers={"Location": "/v1/jobs/j1"})
        if request.url.path.startswith("/v1/designs/"):
            return httpx.Response(200, json=design)
        return httpx.Response(200, json=next(answers))

    return httpx.MockTransport(handler), seen


def fast(waiter: Waiter) -> Waiter:
    waiter.first_s = waiter.max_s = 0.0
    return waiter


def test_submit_sends_the_preference_and_wait_reports_progress_until_the_design(
    design_result_json: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    transport, seen = scripted(
        [job("queued", 0.0), job("running", 0.3), job("running", 0.3),
         job("succeeded", 1.0, design_href="/v1/designs/0190a1b2c3d4")],
        design_result_json,
    )
    monkeypatch.setattr("client._sync.time", types.SimpleNamespace(sleep=lambda s: None))
    shares: list[float] = []
    with DesignClient("http://svc", http_client=httpx.Client(transport=transport)) as api:
        accepted = api.submit({"path": {"points_m": [[0, 0], [0, -0.05]]}})
        result = api.wait(accepted, progress=shares.append)
    assert seen[0].headers["prefer"] == "respond-async"
    assert json.loads(seen[0].content)["path"]["points_m"][1] == [0, -0.05]
    assert result.id == "0190a1b2c3d4"
    assert seen[-1].url.path == "/v1/designs/0190a1b2c3d4"
    assert shares == [0.0, 0.3, 1.0]  # each change once


async def test_wait_fetches_the_design_with_its_history_only_when_asked(
    design_result_json: dict[str, Any],
) -> None:
    done = job("succeeded", 1.0, design_href="/v1/designs/0190a1b2c3d4")
    transport, seen = scripted([done, done], design_result_json)
    async with AsyncDesignClient("http://svc",
                                 http_client=httpx.AsyncClient(transport=transport)) as api:
        await api.wait("j1")
        assert seen[-1].url.path == "/v1/designs/0190a1b2c3d4" and not seen[-1].url.params
        await api.wait("j1", include_history=True)
        assert seen[-1].url.params["include"] == "history"


async def test_a_failed_job_raises_with_its_problem_document() -> None:
    problem = {"type": "urn:tentacle:problem:worker-lost", "title": "Solve interrupted",
               "status": 503, "detail": "the worker process died during the solve (2 times)"}
    transport, _ = scripted([job("failed", 0.4, problem=problem)])
    async with AsyncDesignClient("http://svc",
                                 http_client=httpx.AsyncClient(transport=transport)) as api:
        with pytest.raises(JobFailedError) as caught:
            await api.wait("j1")
    assert caught.value.problem is not None and caught.value.problem.status == 503
    assert caught.value.href == "/v1/jobs/j1"
    assert "died during the solve" in str(caught.value)


def test_a_cancelled_job_raises() -> None:
    transport, _ = scripted([job("cancelled", 0.2)])
    with DesignClient("http://svc", http_client=httpx.Client(transport=transport)) as api, \
            pytest.raises(JobCancelledError):
        api.wait("j1")


def test_polls_back_off_to_a_cap_and_stop_at_the_timeout() -> None:
    waiter = Waiter("/v1/jobs/j1", timeout_s=None)
    delays = [waiter.delay() for _ in range(12)]
    assert delays[0] == pytest.approx(0.2) and delays == sorted(delays)
    assert max(delays) == waiter.max_s == 2.0
    expired = Waiter("/v1/jobs/j1", timeout_s=0.0)
    with pytest.raises(WaitTimeoutError, match="goes on in the service"):
        expired.delay()
