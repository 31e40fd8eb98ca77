"""service.runtime: a solve stops cleanly (nothing stored) when the service shuts down."""

from __future__ import annotations

import asyncio
import json
import math
import time
from pathlib import Path

import pytest

from api_schemas import DesignRequest
from service import Settings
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
