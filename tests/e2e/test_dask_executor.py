"""The Dask executor against a real ``distributed.LocalCluster`` on the loopback: the same
behaviour as the local pool (results, errors, progress, time limits, cancellation), and a
service configured with ``TENTACLE_DASK_ADDRESS`` whose designs the cluster computes."""

from __future__ import annotations

import asyncio
import math
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

distributed = pytest.importorskip("distributed")

from fastapi.testclient import TestClient  # noqa: E402

from api_schemas import DesignResponse, Job, Readiness  # noqa: E402
from service import Settings, create_app  # noqa: E402
from service._dask_plugin import PLUGIN_NAME  # noqa: E402
from service.executors import PROGRESS_TOPIC, DaskExecutor, _exit_if_running  # noqa: E402
from service.pool import Cancelled, SolveOverrun, WorkerLost  # noqa: E402

PATH = [[0.0, 0.0], [0.001, -0.014], [0.003, -0.028], [0.004, -0.042], [0.004, -0.056]]


@pytest.fixture(scope="module")
def cluster() -> Iterator[Any]:
    """One worker process with one thread (what the README asks of real workers)."""
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=None) as c:
        yield c


@pytest.fixture(scope="module")
def observer(cluster: Any) -> Iterator[Any]:
    """A client of our own, to ask the scheduler what ran where."""
    with distributed.Client(cluster.scheduler_address, set_as_default=False) as c:
        yield c


def report(n: int, *, progress: Any) -> int:
    for i in range(n):
        progress((i + 1) / n)
        time.sleep(0.3)  # events travel through the scheduler: give them time to arrive
    return os.getpid()


def worker_pids(observer: Any) -> set[int]:
    return set(observer.run(os.getpid).values())


def _has_warm_up(dask_worker: Any) -> bool:
    return PLUGIN_NAME in dask_worker.plugins


def warmed_up(observer: Any) -> list[bool]:
    """Per worker: whether it has the plugin that builds the cached subproblems."""
    return list(observer.run(_has_warm_up).values())


async def test_results_errors_and_progress_are_the_local_pools(cluster: Any, observer: Any
                                                               ) -> None:
    executor = DaskExecutor(cluster.scheduler_address, max_queue=2)
    executor.start()
    try:
        assert executor.is_usable and executor.workers == 1 and executor.capacity == 3
        assert warmed_up(observer) == [True]  # as the local pool's initializer: warm_up()
        assert await executor.run(math.sqrt, 9.0) == 3.0
        seen: list[float] = []
        pid = await executor.run(report, 4, progress=seen.append)
        assert pid in worker_pids(observer) and pid != os.getpid()
        # reports that arrive after the result are of no use to anyone and may be dropped
        assert seen and seen == sorted(seen) and set(seen) <= {0.25, 0.5, 0.75, 1.0}
        assert 0.25 in seen and 0.5 in seen
        with pytest.raises(ValueError, match="math domain error"):
            await executor.run(math.sqrt, -1.0)
    finally:
        executor.shutdown()


async def test_an_overrun_or_a_cancellation_restarts_the_worker_and_work_goes_on(
    cluster: Any, observer: Any
) -> None:
    executor = DaskExecutor(cluster.scheduler_address, max_queue=2)
    executor.start()
    try:
        before = worker_pids(observer)
        t0 = time.monotonic()
        with pytest.raises(SolveOverrun):
            await executor.run(time.sleep, 60.0, timeout_s=1.0)
        assert time.monotonic() - t0 < 10.0
        assert await executor.run(math.sqrt, 16.0) == 4.0  # on the restarted worker
        assert worker_pids(observer).isdisjoint(before)
        assert warmed_up(observer) == [True]  # a restarted worker is set up again
        cancel = asyncio.Event()
        task = asyncio.create_task(executor.run(time.sleep, 60.0, cancel=cancel))
        await asyncio.sleep(1.0)
        cancel.set()
        with pytest.raises(Cancelled):
            await task
        assert await executor.run(math.sqrt, 25.0) == 5.0
        assert executor.in_flight == 0
    finally:
        executor.shutdown()


def test_a_service_with_a_dask_address_designs_on_the_cluster(
    cluster: Any, observer: Any, tmp_path: Path
) -> None:
    settings = Settings(db_path=tmp_path / "d.sqlite3", dask_address=cluster.scheduler_address)
    body = {"path": {"points_m": PATH}, "tentacle": {"n_segments": 2},
            "solver": {"starts": 1, "max_iterations": 10}, "compare_baseline": False}
    with TestClient(create_app(settings)) as api:
        ready = Readiness.model_validate_json(api.get("/readyz").content)
        assert ready.workers == 1
        created = api.post("/v1/designs", json=body)
        assert created.status_code == 201, created.text
        DesignResponse.model_validate_json(created.content)
        accepted = api.post("/v1/designs", json={**body, "solver": {"starts": 1, "seed": 1}},
                            headers={"Prefer": "respond-async"}).json()
        deadline = time.monotonic() + 60
        while (job := Job.model_validate(api.get(accepted["href"]).json())).state != "succeeded":
            assert job.state in ("queued", "running") and time.monotonic() < deadline, job
            time.sleep(0.1)
        assert job.progress == 1.0
    # the scheduler saw both designs start on its worker, in the worker's process
    starts = [msg for _, msg in observer.get_events(PROGRESS_TOPIC) if msg["kind"] == "start"]
    workers = set(observer.scheduler_info()["workers"])
    pids = worker_pids(observer)
    recent = starts[-2:]
    assert len(recent) == 2
    assert all(m["address"] in workers and m["pid"] in pids for m in recent), (recent, workers)
    assert all(m["pid"] != os.getpid() for m in recent)


def test_a_worker_is_ended_only_while_the_stopped_task_still_runs_there(
    cluster: Any, observer: Any
) -> None:
    """A stop that arrives after its task ended must not end the worker: the process may
    already run another call's task."""
    before = worker_pids(observer)
    answers = observer.run(_exit_if_running, ["a-task-that-ended"])
    assert list(answers.values()) == [False]
    assert worker_pids(observer) == before


def sleep_on(seconds: float, *, progress: Any) -> int:
    progress(0.5)  # says it runs
    time.sleep(seconds)
    return os.getpid()


async def test_stopping_one_task_leaves_the_task_on_the_other_worker_alone() -> None:
    # its own dashboard port: the module's cluster holds the default one
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=":0") as two, \
            distributed.Client(two.scheduler_address, set_as_default=False) as observer:
        executor = DaskExecutor(two.scheduler_address, max_queue=0)
        executor.start()
        try:
            before = worker_pids(observer)
            assert len(before) == 2
            running = (asyncio.Event(), asyncio.Event())
            bystander = asyncio.create_task(executor.run(
                sleep_on, 8.0, progress=lambda _: running[0].set()))
            cancel = asyncio.Event()
            victim = asyncio.create_task(executor.run(
                sleep_on, 60.0, progress=lambda _: running[1].set(), cancel=cancel))
            for started in running:  # one on each worker (one thread each)
                await asyncio.wait_for(started.wait(), timeout=60.0)
            cancel.set()
            with pytest.raises(Cancelled):
                await victim
            pid = await bystander  # finished where it started: its worker was not ended
            assert pid in before
            deadline = time.monotonic() + 30.0
            while not worker_pids(observer) - before:  # the victim's worker is a new one
                assert time.monotonic() < deadline, "the victim's worker was not ended"
                await asyncio.sleep(0.2)
            assert pid in worker_pids(observer)
        finally:
            executor.shutdown()


async def test_a_cluster_without_workers_refuses_a_call_instead_of_queueing_it_for_ever(
    tmp_path: Path,
) -> None:
    # its own cluster: it loses its only worker here
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=":0") as lone, \
            distributed.Client(lone.scheduler_address, set_as_default=False) as observer:
        executor = DaskExecutor(lone.scheduler_address, max_queue=1, no_workers_timeout_s=1.0)
        executor.start()
        try:
            assert executor.workers == 1
            lone.scale(0)
            deadline = time.monotonic() + 60.0
            while observer.nthreads():
                assert time.monotonic() < deadline, "the worker did not go"
                await asyncio.sleep(0.2)
            t0 = time.monotonic()
            with pytest.raises(WorkerLost, match="no workers"):
                await executor.run(math.sqrt, 4.0, timeout_s=600.0)
            # the first count after 2 s, the limit 1 s later: not the 600 s of the solve
            assert time.monotonic() - t0 < 20.0
            assert executor.workers == 0
            deadline = time.monotonic() + 10.0
            while executor.in_flight:  # the cancelled future settles on the client's thread
                assert time.monotonic() < deadline, "the refused call still holds its slot"
                await asyncio.sleep(0.1)
            # readiness says so instead of counting the worker the cluster had at start
            settings = Settings(db_path=tmp_path / "d.sqlite3",
                                dask_address=lone.scheduler_address)
            with TestClient(create_app(settings)) as api:
                r = api.get("/readyz")
                assert r.status_code == 503
                assert "no workers" in r.json()["detail"]
            lone.scale(1)  # a worker back: calls run again
            deadline = time.monotonic() + 60.0
            while not observer.nthreads():
                assert time.monotonic() < deadline, "no worker came back"
                await asyncio.sleep(0.2)
            assert await executor.run(math.sqrt, 9.0) == 3.0
        finally:
            executor.shutdown()
