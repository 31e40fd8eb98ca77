"""service.runtime: a solve stops cleanly (nothing stored) when the service shuts down; the
store's cache key holds the effective solver settings and the solver's version."""

from __future__ import annotations

import asyncio
import json
import math
import time
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from api_schemas import DesignRequest
from service import Settings, convert, create_app
from service.runtime import Runtime
from service.store import canonical_json, request_hash


def _slow_request() -> DesignRequest:
    radius = 0.15  # a gravity-loaded arc with many starts: runs into its time limit
    arc = [[radius - radius * math.cos(s / radius), -radius * math.sin(s / radius)]
           for s in (0.002 * i for i in range(51))]
    return DesignRequest.model_validate_json(json.dumps({
        "path": {"points_m": arc}, "tentacle": {"n_segments": 6},
        "solver": {"starts": 64, "max_iterations": 10_000, "time_limit_s": 20.0}}))


async def test_shutdown_cancels_a_running_solve_and_stores_nothing(tmp_path: Path) -> None:
    runtime = Runtime.start(Settings(db_path=tmp_path / "d.sqlite3", workers=1))
    body = _slow_request()
    canonical = canonical_json(body.model_dump(mode="json"))
    solve = asyncio.create_task(runtime.design(body, canonical, request_hash(canonical)))
    deadline = time.monotonic() + 20
    while runtime.pool.busy < 1:
        assert time.monotonic() < deadline
        await asyncio.sleep(0.02)
    t0 = time.monotonic()
    await runtime.stop()
    assert time.monotonic() - t0 < 10  # did not wait out the 20 s solve
    with pytest.raises(asyncio.CancelledError):
        await solve
    assert runtime.store.count() == 0


# ----------------------------------------------------------------------- cache key

PATH = [[0.0, 0.0], [0.001, -0.014], [0.003, -0.028], [0.004, -0.042], [0.004, -0.056]]


def _tiny(seed: int, starts: int = 2) -> dict[str, object]:
    return {"path": {"points_m": PATH}, "tentacle": {"n_segments": 2},
            "solver": {"starts": starts, "max_iterations": 10, "seed": seed},
            "compare_baseline": False}


def _post(db: Path, body: dict[str, object], **caps: object) -> tuple[int, str, dict[str, object]]:
    """POST a design to a fresh service on the database ``db``: (status, cache, design)."""
    settings = Settings(db_path=db, workers=1, max_time_limit_s=5.0, **caps)  # type: ignore[arg-type]
    with TestClient(create_app(settings)) as api:
        answer = api.post("/v1/designs", json=body)
    assert answer.status_code in (200, 201), answer.text
    return answer.status_code, answer.headers["x-design-cache"], answer.json()


def test_a_design_made_under_a_server_cap_is_not_replayed_where_the_cap_differs(
    tmp_path: Path,
) -> None:
    db = tmp_path / "shared.sqlite3"
    status, cache, capped = _post(db, _tiny(1, starts=2), max_starts=1)
    assert (status, cache) == (201, "miss") and capped["diagnostics"]["solver"]["starts"] == 1
    # another replica of the same database, with another cap: the request means 2 starts
    status, cache, full = _post(db, _tiny(1, starts=2), max_starts=2)
    assert (status, cache) == (201, "miss"), "a design capped at 1 start was replayed"
    assert full["diagnostics"]["solver"]["starts"] == 2 and full["id"] != capped["id"]
    # where the same settings are used, the design is the answer: same cap, or a request
    # that asked for what the cap allowed in the first place
    assert _post(db, _tiny(1, starts=2), max_starts=1)[:2] == (200, "hit")
    status, cache, same = _post(db, _tiny(1, starts=1), max_starts=2)
    assert (status, cache) == (200, "hit") and same["id"] == capped["id"]


def test_a_design_made_by_other_code_is_not_replayed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    db = tmp_path / "shared.sqlite3"
    first = _post(db, _tiny(2))
    assert first[:2] == (201, "miss")
    assert _post(db, _tiny(2))[:2] == (200, "hit")
    monkeypatch.setattr(convert, "solver_version", lambda: "a later solver")
    status, cache, again = _post(db, _tiny(2))
    assert (status, cache) == (201, "miss") and again["id"] != first[2]["id"]
    assert again["request_sha256"] == first[2]["request_sha256"]  # the same request


def test_the_solver_version_names_the_numerical_code() -> None:
    version = convert.solver_version()
    assert f"numpy={np.__version__}" in version and "cvxpy=" in version
    assert "source=" in version and version == convert.solver_version()


def test_the_cache_key_holds_the_effective_settings_not_the_requested_ones() -> None:
    caps = convert.SolverCaps(max_starts=8, max_iterations=100, max_time_limit_s=10.0)

    def key(**solver: object) -> str:
        body = DesignRequest.model_validate({"path": {"points_m": PATH}, "solver": solver})
        _, effective, _ = convert.to_options(body.solver, caps)
        return convert.cache_key(convert.canonical_request(body), effective)

    assert key(starts=64) == key(starts=16) == key(starts=8) != key(starts=4)
    assert key(time_limit_s=30.0) == key(time_limit_s=10.0) != key(time_limit_s=5.0)
    assert key(max_iterations=500) == key(max_iterations=100) != key(max_iterations=99)
    assert key(seed=1) != key(seed=2)
    assert key(history=True) == key()  # display only
