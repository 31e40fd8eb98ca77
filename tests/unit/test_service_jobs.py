"""Asynchronous designs and sweeps in-process (TestClient): 202 and polling, progress,
cancellation, a killed worker, sweep expansion and its 422s.

The solves are tiny (two segments, one start) or time-limited; they run through the real
solvers in real worker processes.
"""

from __future__ import annotations

import math
import os
import signal
import time
from collections.abc import Callable, Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient

from api_schemas import Accepted, DesignRequest, DesignResponse, Job, Problem, Sweep
from service import Settings, convert, create_app
from service.runtime import get_runtime
from service.store import new_design_id

PATH = [[0.0, 0.0], [0.001, -0.014], [0.003, -0.028], [0.004, -0.042], [0.004, -0.056]]
FINAL = ("succeeded", "failed", "cancelled")


def tiny(seed: int = 0, **extra: Any) -> dict[str, Any]:
    body: dict[str, Any] = {
        "path": {"points_m": PATH},
        "tentacle": {"n_segments": 2},
        "solver": {"starts": 1, "max_iterations": 10, "seed": seed},
        "compare_baseline": False,
    }
    body.update(extra)
    return body


def slow(seed: int, time_limit_s: float) -> dict[str, Any]:
    """A gravity-loaded arc, six segments, many starts: runs until its time limit."""
    radius = 0.15
    arc = [[radius - radius * math.cos(s / radius), -radius * math.sin(s / radius)]
           for s in (0.002 * i for i in range(51))]
    body = tiny(seed)
    body["path"] = {"points_m": arc}
    body["tentacle"] = {"n_segments": 6}
    body["solver"] = {"starts": 64, "max_iterations": 10_000, "seed": seed,
                      "time_limit_s": time_limit_s}
    return body


@pytest.fixture(scope="module")
def api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    db = tmp_path_factory.mktemp("jobs") / "designs.sqlite3"
    app = create_app(Settings(db_path=db, workers=1, max_sweep_items=12, solve_grace_s=30))
    with TestClient(app) as client:
        yield client


def poll(api: TestClient, href: str, until: Callable[[dict[str, Any]], bool],
         timeout_s: float = 90.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        response = api.get(href)
        assert response.status_code == 200, response.text
        body: dict[str, Any] = response.json()
        if until(body):
            return body
        assert time.monotonic() < deadline, f"{href} never got there: {body}"
        time.sleep(0.05)


def submit(api: TestClient, body: dict[str, Any]) -> Accepted:
    response = api.post("/v1/designs", json=body, headers={"Prefer": "respond-async"})
    assert response.status_code == 202, response.text
    accepted = Accepted.model_validate_json(response.content)
    assert response.headers["location"] == accepted.href == f"/v1/jobs/{accepted.id}"
    assert response.headers["preference-applied"] == "respond-async"
    return accepted


def test_respond_async_answers_202_and_the_job_ends_with_the_stored_design(
    api: TestClient,
) -> None:
    accepted = submit(api, tiny(1))
    assert accepted.state in ("queued", "running")
    seen: list[float] = []
    job = Job.model_validate(poll(api, accepted.href,
                                  lambda j: seen.append(j["progress"]) or j["state"] in FINAL))
    assert job.state == "succeeded", job
    assert job.progress == 1.0 and job.attempts == 1 and job.problem is None
    assert seen == sorted(seen)  # progress never goes back
    assert job.design_href is not None
    design = DesignResponse.model_validate_json(api.get(job.design_href).content)
    # stored as a synchronous POST stores it: the same body now is a cache hit
    again = api.post("/v1/designs", json=tiny(1))
    assert again.status_code == 200 and again.headers["x-design-cache"] == "hit"
    assert again.json()["id"] == design.id


def test_without_the_preference_post_solves_before_answering(api: TestClient) -> None:
    response = api.post("/v1/designs", json=tiny(2), headers={"Prefer": "return=minimal"})
    assert response.status_code == 201
    DesignResponse.model_validate_json(response.content)


def test_a_stored_design_makes_an_async_job_succeed_at_once(api: TestClient) -> None:
    assert api.post("/v1/designs", json=tiny(3)).status_code in (200, 201)
    accepted = submit(api, tiny(3))
    assert accepted.state == "succeeded"
    job = Job.model_validate_json(api.get(accepted.href).content)
    assert job.design_href is not None and job.progress == 1.0


def test_an_impossible_async_design_is_a_422_not_a_job(api: TestClient) -> None:
    body = tiny(4, path={"points_m": [[0.0, 0.0], [0.0, -0.005]]})
    response = api.post("/v1/designs", json=body, headers={"Prefer": "respond-async"})
    assert response.status_code == 422
    assert response.headers["content-type"] == "application/problem+json"
    assert "shorter than one segment" in response.json()["detail"]


def test_a_job_answers_as_a_synchronous_post_history_and_notes(api: TestClient) -> None:
    # solver.history is a display option: not part of the stored request, so the job and a
    # synchronous POST without it share one design; the log is sent only when asked for
    body = tiny(15)
    body["solver"] = {**body["solver"], "history": True}
    accepted = submit(api, body)
    job = Job.model_validate(poll(api, accepted.href, lambda j: j["state"] in FINAL))
    assert job.state == "succeeded" and job.design_href is not None, job
    plain = api.get(job.design_href).json()
    assert "history" not in plain["diagnostics"]
    logged = api.get(job.design_href, params={"include": "history"}).json()
    assert len(logged["diagnostics"]["history"]) == logged["diagnostics"]["iterations"] >= 1
    # two segments of a four-segment path: the path's note is a warning, as in the sync path
    notes = [w for w in plain["warnings"] if "2 segments follow the first" in w]
    assert len(notes) == 1, plain["warnings"]
    again = api.post("/v1/designs", json=tiny(15))
    assert again.status_code == 200 and again.headers["x-design-cache"] == "hit"
    assert again.json()["id"] == plain["id"] and "history" not in again.json()["diagnostics"]
    assert again.json()["warnings"] == plain["warnings"]
    assert submit(api, tiny(15)).state == "succeeded"  # history or not: the same job


def test_a_time_limited_design_is_not_replayed_to_jobs_or_sweeps(api: TestClient) -> None:
    runtime = get_runtime(api)  # type: ignore[arg-type]
    body = slow(16, time_limit_s=1.0)
    first = Job.model_validate(poll(api, submit(api, body).href,
                                    lambda j: j["state"] in FINAL))
    assert first.state == "succeeded" and first.design_href is not None, first
    design = api.get(first.design_href).json()
    assert design["status"] == "time_limit"
    assert any("stopped at its time limit" in w for w in design["warnings"])
    # stored under its id, but not the answer: the same body is solved again
    second = submit(api, body)
    assert second.state in ("queued", "running")
    sweep = api.post("/v1/sweeps", json={"base": body, "grid": {"solver.seed": [16]}}).json()
    items = api.get(sweep["href"]).json()["items"]
    assert [i["state"] in ("queued", "running") for i in items] == [True]
    api.delete(sweep["href"])
    again = Job.model_validate(poll(api, second.href, lambda j: j["state"] in FINAL))
    assert again.state == "succeeded" and again.design_href not in (None, first.design_href)
    # a time-limited design stored as the answer before that rule is not replayed either
    legacy_body = tiny(17)
    canonical = convert.canonical_request(DesignRequest.model_validate(legacy_body))
    key = runtime.cache_key(DesignRequest.model_validate(legacy_body), canonical)
    legacy, _ = runtime.store.put(
        design_id=new_design_id(), created_at=datetime.now(UTC), cache_key=key,
        request_json=canonical, response_json=api.get(first.design_href).text,
        status="time_limit", n_segments=2, shape_rms_x_m=None)
    with runtime.store.engine.begin() as db:  # stored as the answer, as it used to be
        db.execute(sa.text("UPDATE designs SET request_hash = :k WHERE id = :id"),
                   {"k": key, "id": legacy.id})
    job = submit(api, legacy_body)
    assert job.state in ("queued", "running")
    done = Job.model_validate(poll(api, job.href, lambda j: j["state"] in FINAL))
    assert done.state == "succeeded" and done.design_href != f"/v1/designs/{legacy.id}"


def test_progress_is_reported_while_a_job_runs(api: TestClient) -> None:
    accepted = submit(api, slow(5, time_limit_s=4.0))
    running = poll(api, accepted.href, lambda j: j["state"] in FINAL or 0 < j["progress"] < 1)
    assert running["state"] == "running", running
    final = poll(api, accepted.href, lambda j: j["state"] in FINAL)
    assert final["state"] == "succeeded" and final["progress"] == 1.0


def test_cancelling_a_running_job_stops_it_and_stores_nothing(api: TestClient) -> None:
    runtime = get_runtime(api)  # type: ignore[arg-type]
    stored_before = runtime.store.count()
    accepted = submit(api, slow(6, time_limit_s=60.0))
    poll(api, accepted.href, lambda j: j["state"] == "running")
    t0 = time.monotonic()
    response = api.delete(accepted.href)
    assert response.status_code == 200, response.text
    assert response.json()["state"] == "cancelled"
    # the worker is stopped: the next job runs at once instead of after a 60 s solve
    quick = submit(api, tiny(7))
    assert poll(api, quick.href, lambda j: j["state"] in FINAL)["state"] == "succeeded"
    assert time.monotonic() - t0 < 30.0
    assert api.get(accepted.href).json()["state"] == "cancelled"
    assert runtime.store.count() == stored_before + 1  # the quick one only
    again = api.delete(accepted.href)  # idempotent
    assert again.status_code == 200 and again.json()["state"] == "cancelled"


def test_a_finished_job_cannot_be_cancelled_and_unknown_jobs_are_404(api: TestClient) -> None:
    accepted = submit(api, tiny(8))
    poll(api, accepted.href, lambda j: j["state"] in FINAL)
    response = api.delete(accepted.href)
    assert response.status_code == 409
    assert response.headers["content-type"] == "application/problem+json"
    for method in (api.get, api.delete):
        missing = method("/v1/jobs/nope")
        assert missing.status_code == 404
        Problem.model_validate_json(missing.content)


def test_a_killed_worker_is_retried_once_and_the_job_is_not_lost(api: TestClient) -> None:
    runtime = get_runtime(api)  # type: ignore[arg-type]
    accepted = submit(api, slow(9, time_limit_s=3.0))
    poll(api, accepted.href, lambda j: j["state"] == "running" and j["progress"] > 0)
    pids = runtime.pool.worker_pids()  # type: ignore[attr-defined]
    assert pids
    for pid in pids:
        os.kill(pid, signal.SIGKILL)
    job = Job.model_validate(poll(api, accepted.href, lambda j: j["state"] in FINAL))
    assert job.state == "succeeded", job
    assert job.attempts == 2


# --------------------------------------------------------------------------- sweeps


def test_a_sweep_designs_every_combination_and_reports_error_and_admissibility(
    api: TestClient,
) -> None:
    request = {"base": tiny(10), "grid": {"tentacle.n_segments": [2, 3],
                                          "actuation.max_field_t": [0.01, 0.02]}}
    response = api.post("/v1/sweeps", json=request)
    assert response.status_code == 202, response.text
    accepted = Accepted.model_validate_json(response.content)
    assert response.headers["location"] == accepted.href == f"/v1/sweeps/{accepted.id}"
    sweep = Sweep.model_validate(poll(api, accepted.href, lambda s: s["state"] in FINAL))
    assert sweep.state == "succeeded" and sweep.total == sweep.done == 4
    assert sweep.progress == 1.0
    assert [i.parameters for i in sweep.items] == [
        {"tentacle.n_segments": n, "actuation.max_field_t": b}
        for n in (2, 3) for b in (0.01, 0.02)
    ]
    for item in sweep.items:
        assert item.state == "succeeded" and item.design_href is not None
        design = DesignResponse.model_validate_json(api.get(item.design_href).content)
        assert len(design.magnetization) == item.parameters["tentacle.n_segments"]
        assert item.shape_rms_m == design.metrics.shape_rms_m
        assert design.assessment is not None
        assert item.admissible == design.assessment.admissible


def test_paths_replace_the_base_path(api: TestClient) -> None:
    other = [[0.0, 0.0], [-0.001, -0.014], [-0.003, -0.028], [-0.004, -0.042]]
    base = tiny(11)
    del base["path"]
    request = {"base": base, "paths": [{"points_m": PATH}, {"points_m": other}]}
    accepted = api.post("/v1/sweeps", json=request).json()
    sweep = Sweep.model_validate(poll(api, accepted["href"], lambda s: s["state"] in FINAL))
    assert [i.parameters for i in sweep.items] == [{"path": 0}, {"path": 1}]
    tips = [api.get(i.design_href).json()["desired"]["points_m"][-1] for i in sweep.items]
    assert tips[0][0] > 0 > tips[1][0]


def test_partial_results_are_visible_while_the_sweep_runs(api: TestClient) -> None:
    # whole objects are grid values too: one item solves quickly, the other runs into its
    # 4 s limit (one worker: they run one after the other, in either order)
    fast = {"starts": 1, "max_iterations": 10, "seed": 12}
    request = {"base": slow(12, time_limit_s=4.0),
               "grid": {"solver": [fast, slow(12, time_limit_s=4.0)["solver"]]}}
    accepted = api.post("/v1/sweeps", json=request).json()
    partial = Sweep.model_validate(poll(api, accepted["href"], lambda s: s["done"] >= 1))
    assert partial.state == "running" and partial.done == 1
    finished = [i for i in partial.items if i.state == "succeeded"]
    pending = [i for i in partial.items if i.state in ("queued", "running")]
    assert len(finished) == len(pending) == 1
    assert finished[0].design_href and finished[0].shape_rms_m is not None
    assert pending[0].design_href is None
    assert 0.5 <= partial.progress < 1.0
    assert api.delete(accepted["href"]).json()["state"] == "cancelled"


def test_a_bad_grid_key_or_value_is_a_422_naming_it(api: TestClient) -> None:
    cases = [
        ({"tentacle.raduis_m": [0.001]}, ["body", "grid", "tentacle.raduis_m", 0]),
        ({"tentacle.n_segments": [2, "three"]}, ["body", "grid", "tentacle.n_segments", 1]),
        ({"tentacle.n_segments": [2, 0]}, ["body", "grid", "tentacle.n_segments", 1]),
        ({"nothing.here": [1]}, ["body", "grid", "nothing.here"]),
        ({"tentacle.n_segments": [2, 99]}, ["body", "grid", "tentacle.n_segments", 1]),
    ]
    for grid, loc in cases:
        response = api.post("/v1/sweeps", json={"base": tiny(13), "grid": grid})
        assert response.status_code == 422, (grid, response.text)
        assert response.headers["content-type"] == "application/problem+json"
        problem = Problem.model_validate_json(response.content)
        assert problem.errors and problem.errors[0].loc == loc, (grid, problem)


def test_the_server_caps_the_number_of_sweep_items(api: TestClient) -> None:
    grid = {"solver.seed": list(range(13))}  # max_sweep_items = 12
    response = api.post("/v1/sweeps", json={"base": tiny(14), "grid": grid})
    assert response.status_code == 422
    assert response.json()["type"] == "urn:tentacle:problem:limit-exceeded"
    assert "13 items" in response.json()["detail"]


def test_unknown_sweeps_are_404(api: TestClient, tmp_path: Path) -> None:
    for method in (api.get, api.delete):
        assert method("/v1/sweeps/nope").status_code == 404
