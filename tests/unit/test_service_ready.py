"""Ready means ready: ``/readyz`` says 200 only once a worker has compiled its kernels and
built the subproblems of the warm sizes, so that a design of those sizes compiles nothing."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from api_schemas import Problem, Readiness
from service import Settings, create_app

WARM = 3  # segments; the size the test asks the workers to warm
COLD = 13  # a size nothing in this test run builds


def subproblems_built(n_segments: int, dim: int = 2) -> int:
    """In a worker: how many subproblems a design of n_segments (the service's default
    resolution; planar, or 3-D with dim 3) still has to build, i.e. compile or load (lru
    cache misses)."""
    from solvers.subproblem import get_subproblem, precompile

    before = get_subproblem.cache_info().misses
    precompile(n_segments, dim=dim)
    return get_subproblem.cache_info().misses - before


def test_readyz_waits_for_the_warm_up_and_then_nothing_is_compiled(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # a cache of this test's own: COLD must be cold whatever earlier runs left on disk
    monkeypatch.setenv("TENTACLE_CACHE_DIR", str(tmp_path / "cache"))
    settings = Settings(db_path=tmp_path / "d.sqlite3", workers=1, warm_segments=(WARM,))
    with TestClient(create_app(settings)) as client:
        answers = []
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            r = client.get("/readyz")
            answers.append(r.status_code)
            if r.status_code == 200:
                break
            problem = Problem.model_validate_json(r.content)
            assert r.status_code == 503 and "warming up" in (problem.detail or "")
            assert r.headers["retry-after"]
            time.sleep(0.1)
        assert answers[-1] == 200, answers
        ready = Readiness.model_validate_json(r.content)
        assert ready.status == "ready" and ready.warm_workers == 1
        pool = client.app.state.runtime.pool  # type: ignore[attr-defined]
        assert client.portal.call(pool.run, subproblems_built, WARM) == 0
        assert client.portal.call(pool.run, subproblems_built, WARM, 3) == 0  # 3-D too
        assert client.portal.call(pool.run, subproblems_built, COLD) > 0  # the check can fail


def test_without_warm_sizes_ready_follows_the_kernels(tmp_path: Path) -> None:
    settings = Settings(db_path=tmp_path / "d.sqlite3", workers=1, warm_segments=())
    with TestClient(create_app(settings)) as client:
        deadline = time.monotonic() + 300
        while client.get("/readyz").status_code != 200:
            assert time.monotonic() < deadline
            time.sleep(0.1)
        assert client.get("/readyz").json()["warm_workers"] == 1
