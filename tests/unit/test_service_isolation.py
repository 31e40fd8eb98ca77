"""One request never hurts another: bounded resubmission of interrupted solves, an overrun
answered as the request's outcome (422, not retried), and jobs that cannot stay "running"
for ever (the heartbeat stamps only jobs with a live task; a job whose end could not be
stored is adopted and ends).

The executor is replaced by a scripted one where a test needs a solve to be interrupted or
to overrun (the real pool's stopping of one process is tested in test_service_pool.py);
the store and the job runner are the real ones.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient

from service import Settings, create_app, jobs
from service.jobs import JobStore, NewJob
from service.pool import MAX_RESUBMITS, Interrupted, SolveOverrun

PATH = [[0.0, 0.0], [0.001, -0.014], [0.003, -0.028], [0.004, -0.042], [0.004, -0.056]]
FINAL = ("succeeded", "failed", "cancelled")
_RUNAWAY = 20  # calls after which the scripted executor says the caller never stops


def tiny(seed: int) -> dict[str, Any]:
    return {"path": {"points_m": PATH}, "tentacle": {"n_segments": 2},
            "solver": {"starts": 1, "max_iterations": 10, "seed": seed},
            "compare_baseline": False}


class Scripted:
    """An executor whose every call raises ``error()``, counting the calls."""

    def __init__(self, real: Any, error: Callable[[], Exception]) -> None:
        self.real, self.error, self.calls = real, error, 0
        self.workers, self.capacity = real.workers, real.capacity
        self.is_usable, self.busy, self.queued = True, 0, 0

    async def run(self, fn: Any, *args: Any, **kwargs: Any) -> Any:
        self.calls += 1
        if self.calls > _RUNAWAY:
            raise RuntimeError("resubmitted without bound")
        raise self.error()


@pytest.fixture(scope="module")
def app_and_client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Any, TestClient]]:
    db = tmp_path_factory.mktemp("isolation") / "designs.sqlite3"
    app = create_app(Settings(db_path=db, workers=1, solve_grace_s=30))
    with TestClient(app) as client:
        yield app, client


@pytest.fixture
def scripted(app_and_client: tuple[Any, TestClient]) -> Iterator[Callable[..., Scripted]]:
    runtime = app_and_client[0].state.runtime
    real = runtime.pool

    def install(error: Callable[[], Exception]) -> Scripted:
        runtime.pool = Scripted(real, error)
        return runtime.pool  # type: ignore[no-any-return]

    yield install
    runtime.pool = real


def poll(api: TestClient, href: str, timeout_s: float = 30.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        body: dict[str, Any] = api.get(href).json()
        if body["state"] in FINAL:
            return body
        assert time.monotonic() < deadline, f"{href} never ended: {body}"
        time.sleep(0.05)


def submit(api: TestClient, body: dict[str, Any]) -> str:
    response = api.post("/v1/designs", json=body, headers={"Prefer": "respond-async"})
    assert response.status_code == 202, response.text
    href: str = response.json()["href"]
    return href


# --------------------------------------------------------------------------- interrupted


def test_an_always_interrupted_solve_is_resubmitted_a_bounded_number_of_times(
    app_and_client: tuple[Any, TestClient], scripted: Callable[..., Scripted],
) -> None:
    executor = scripted(lambda: Interrupted("stopped to stop another solve"))
    r = app_and_client[1].post("/v1/designs", json=tiny(1))
    assert r.status_code == 503, r.text
    assert r.json()["type"] == "urn:tentacle:problem:worker-lost"
    assert "retry-after" in r.headers  # not this request's fault: it may come back
    assert executor.calls == 1 + MAX_RESUBMITS


def test_an_always_interrupted_job_fails_with_a_problem_document(
    app_and_client: tuple[Any, TestClient], scripted: Callable[..., Scripted],
) -> None:
    api = app_and_client[1]
    executor = scripted(lambda: Interrupted("stopped to stop another solve"))
    job = poll(api, submit(api, tiny(2)))
    assert job["state"] == "failed"
    assert job["problem"]["type"] == "urn:tentacle:problem:worker-lost"
    assert job["problem"]["status"] == 503
    assert executor.calls == 1 + MAX_RESUBMITS  # no further rounds of the job's own


# --------------------------------------------------------------------------- overrun


def test_an_overrun_is_a_422_that_says_so_without_retry_after(
    app_and_client: tuple[Any, TestClient], scripted: Callable[..., Scripted],
) -> None:
    executor = scripted(lambda: SolveOverrun("the solve ran longer than 31 s and was stopped"))
    r = app_and_client[1].post("/v1/designs", json=tiny(3))
    assert r.status_code == 422, r.text
    problem = r.json()
    assert problem["type"] == "urn:tentacle:problem:solve-overrun"
    assert "31 s" in problem["detail"] and "time_limit_s" in problem["detail"]
    assert "retry-after" not in r.headers
    assert executor.calls == 1


def test_an_overrunning_job_fails_at_once_with_the_422(
    app_and_client: tuple[Any, TestClient], scripted: Callable[..., Scripted],
) -> None:
    api = app_and_client[1]
    executor = scripted(lambda: SolveOverrun("the solve ran longer than 31 s and was stopped"))
    job = poll(api, submit(api, tiny(4)))
    assert job["state"] == "failed" and job["attempts"] == 1
    assert job["problem"]["type"] == "urn:tentacle:problem:solve-overrun"
    assert job["problem"]["status"] == 422
    assert executor.calls == 1


# --------------------------------------------------------------------------- heartbeat


def _jobs_table(engine: sa.Engine) -> sa.Table:
    return sa.Table("jobs", sa.MetaData(), autoload_with=engine)


def test_the_heartbeat_stamps_only_the_jobs_it_is_given(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(jobs, "_ORPHAN_AFTER_S", 1e6)  # the app's runner adopts nothing
    app = create_app(Settings(db_path=tmp_path / "designs.sqlite3", workers=1))
    with TestClient(app):  # the tables, as the service creates them
        engine = app.state.runtime.jobs.store.engine
        table = _jobs_table(engine)
        store = JobStore(engine, owner="replica-a")  # not the app's runner: it never beats
        for job_id in ("live", "orphan"):
            store.add_job(NewJob(id=job_id, request_json="{}"))
            assert store.start(job_id)
        with engine.begin() as db:
            db.execute(sa.update(table).values(heartbeat=time.time() - 100.0))
        store.heartbeat(["live"])
        with engine.connect() as db:
            beats = dict(db.execute(sa.select(table.c.id, table.c.heartbeat)).all())
        assert beats["live"] > time.time() - 10.0 > beats["orphan"]
        # the one without a task goes stale and is adopted; the live one is not
        adopted = JobStore(engine, owner="replica-b").adopt_orphans(30.0)
        assert [j.id for j in adopted] == ["orphan"]


class _Locked:
    """``JobStore.finish`` that raises while ``locked`` (a database lock held too long)."""

    def __init__(self, finish: Callable[..., bool], fails: int | None) -> None:
        self.finish, self.fails, self.calls, self.locked = finish, fails, 0, True

    def __call__(self, *args: Any, **kwargs: Any) -> bool:
        self.calls += 1
        if self.locked and (self.fails is None or self.calls <= self.fails):
            raise sa.exc.OperationalError("UPDATE jobs", {}, Exception("database is locked"))
        return self.finish(*args, **kwargs)


def test_a_finish_that_raises_briefly_is_tried_again(
    app_and_client: tuple[Any, TestClient], monkeypatch: pytest.MonkeyPatch,
) -> None:
    app, api = app_and_client
    store = app.state.runtime.jobs.store
    locked = _Locked(store.finish, fails=2)
    monkeypatch.setattr(store, "finish", locked)
    monkeypatch.setattr(jobs, "_FINISH_BACKOFF_S", 0.05, raising=False)
    job = poll(api, submit(api, tiny(5)), timeout_s=30.0)
    assert job["state"] == "succeeded", job  # not "failed" with a 500, not stuck "running"
    assert locked.calls == 3


def test_a_job_whose_end_cannot_be_stored_is_adopted_and_ends(
    app_and_client: tuple[Any, TestClient], monkeypatch: pytest.MonkeyPatch,
) -> None:
    app, api = app_and_client
    store = app.state.runtime.jobs.store
    locked = _Locked(store.finish, fails=None)
    monkeypatch.setattr(store, "finish", locked)
    monkeypatch.setattr(jobs, "_FINISH_BACKOFF_S", 0.05, raising=False)
    monkeypatch.setattr(jobs, "_HEARTBEAT_S", 0.2)
    monkeypatch.setattr(jobs, "_ORPHAN_AFTER_S", 1.0)
    href = submit(api, tiny(6))
    job_id = href.rsplit("/", 1)[-1]
    runner = app.state.runtime.jobs
    deadline = time.monotonic() + 60.0
    while locked.calls == 0 or job_id in runner._tasks:  # until its task gave up
        assert time.monotonic() < deadline, "the job's task never ended"
        time.sleep(0.05)
    assert api.get(href).json()["state"] == "running"
    locked.locked = False  # the lock is released: the row, left without a task, is adopted
    job = poll(api, href, timeout_s=20.0)
    assert job["state"] == "succeeded", job
    assert job["attempts"] == 2  # adopted once, and run to its end


def test_a_job_that_keeps_losing_its_replica_is_failed_not_adopted_again(
    app_and_client: tuple[Any, TestClient], monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Adoption is bounded: a job already run _MAX_ADOPTIONS times (its replica died each
    time, say because of it) fails with a worker-lost problem instead of running again."""
    app, api = app_and_client
    engine = app.state.runtime.jobs.store.engine
    gone = JobStore(engine, owner="replica-that-died")
    gone.add_job(NewJob(id="unlucky", request_json='{"not": "run again"}'))
    with engine.begin() as db:
        table = _jobs_table(engine)
        db.execute(sa.update(table).where(table.c.id == "unlucky")
                   .values(state="running", attempts=jobs._MAX_ADOPTIONS, heartbeat=0.0))
    monkeypatch.setattr(jobs, "_HEARTBEAT_S", 0.2)
    job = poll(api, "/v1/jobs/unlucky", timeout_s=20.0)
    assert job["state"] == "failed" and job["attempts"] == jobs._MAX_ADOPTIONS
    assert job["problem"]["type"] == "urn:tentacle:problem:worker-lost"
    assert f"{jobs._MAX_ADOPTIONS} times" in job["problem"]["detail"]
