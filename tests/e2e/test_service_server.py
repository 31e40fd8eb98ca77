"""The service as a user runs it: ``python -m service`` (what ``tentacle serve`` calls) in
its own process on a loopback port, configured by flags and TENTACLE_* variables."""

from __future__ import annotations

import asyncio
import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx

PATH = [[0.0, 0.0], [0.001, -0.014], [0.003, -0.028], [0.004, -0.042], [0.004, -0.056]]


def _body(seed: int) -> dict[str, Any]:
    """A tiny design (two segments, one start), distinct per seed so none is a cache hit."""
    return {
        "path": {"points_m": PATH},
        "tentacle": {"n_segments": 2},
        "solver": {"starts": 3, "max_iterations": 10, "seed": seed},
        "compare_baseline": False,
    }


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def serve(db: Path, log: Path, **env: str) -> Iterator[str]:
    """Run ``python -m service`` until the block ends (SIGTERM: graceful shutdown)."""
    port = _free_port()
    cmd = [sys.executable, "-m", "service", "--host", "127.0.0.1", "--port", str(port),
           "--db", str(db), "--workers", "2", "--log-level", "warning"]
    with log.open("ab") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT,
                                env={**os.environ, **env})
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            assert proc.poll() is None, log.read_text()
            try:
                if httpx.get(f"{base}/readyz", timeout=1.0).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, "the service did not become ready"
            time.sleep(0.1)
        yield base
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:  # pragma: no cover - a hang is the failure
            proc.kill()
            raise
    assert "Traceback" not in log.read_text(), log.read_text()


async def _post_all(base: str, bodies: list[dict[str, Any]]) -> list[httpx.Response]:
    async with httpx.AsyncClient(base_url=base, timeout=120.0) as api:
        return list(await asyncio.gather(*(api.post("/v1/designs", json=b) for b in bodies)))


def test_concurrent_posts_are_all_stored_and_survive_a_restart(tmp_path: Path) -> None:
    db, log = tmp_path / "designs.sqlite3", tmp_path / "server.log"
    env = {"TENTACLE_MAX_QUEUE": "32", "TENTACLE_MAX_STARTS": "1"}
    with serve(db, log, **env) as base:
        responses = asyncio.run(_post_all(base, [_body(seed) for seed in range(20)]))
        assert [r.status_code for r in responses] == [201] * 20, [r.text for r in responses]
        designs = {r.json()["id"]: r.json() for r in responses}
        assert len(designs) == 20
        # the environment reached the settings: starts were capped at 1
        assert all("solver.starts capped at 1" in " ".join(d["warnings"])
                   for d in designs.values())
        listed = httpx.get(f"{base}/v1/designs", params={"limit": 100}).json()
        assert {item["id"] for item in listed["items"]} == set(designs)
        assert listed["next_cursor"] is None

    assert db.exists()
    with serve(db, log, **env) as base:
        for design_id, design in designs.items():
            got = httpx.get(f"{base}/v1/designs/{design_id}")
            assert got.status_code == 200 and got.json() == design
        again = httpx.post(f"{base}/v1/designs", json=_body(7), timeout=60.0)
        assert again.status_code == 200 and again.headers["x-design-cache"] == "hit"
        assert again.json() == designs[again.json()["id"]]
        assert len(httpx.get(f"{base}/v1/designs", params={"limit": 100}).json()["items"]) == 20


def test_health_answers_while_every_worker_is_busy(tmp_path: Path) -> None:
    db, log = tmp_path / "designs.sqlite3", tmp_path / "server.log"
    # a gravity-loaded arc with many starts: each solve runs into its 2 s time limit
    arc = [[0.15 - 0.15 * math.cos(s / 0.15), -0.15 * math.sin(s / 0.15)]
           for s in (0.004 * i for i in range(51))]
    # a field limit far below what the arc needs: no start reaches it, so none ends the
    # design early, and 64 of them outlast the limit
    slow = [{"path": {"points_m": arc}, "tentacle": {"n_segments": 12},
             "actuation": {"max_field_t": 0.001},
             "solver": {"starts": 64, "max_iterations": 10_000, "seed": seed,
                        "time_limit_s": 2.0}} for seed in range(2)]

    async def scenario(base: str) -> tuple[list[httpx.Response], list[float], dict[str, Any]]:
        async with httpx.AsyncClient(base_url=base, timeout=60.0) as api:
            solves = [asyncio.create_task(api.post("/v1/designs", json=b)) for b in slow]
            while (await api.get("/readyz")).json()["busy"] < 2:
                await asyncio.sleep(0.02)
            latencies, ready = [], {}
            for _ in range(5):
                t0 = time.monotonic()
                assert (await api.get("/healthz")).status_code == 200
                ready = (await api.get("/readyz")).json()
                latencies.append(time.monotonic() - t0)
            return list(await asyncio.gather(*solves)), latencies, ready

    with serve(db, log) as base:
        solved, latencies, ready = asyncio.run(scenario(base))
    assert ready["busy"] == 2 and ready["status"] == "ready"
    assert max(latencies) < 0.5, latencies
    assert [r.status_code for r in solved] == [201, 201]
    assert {r.json()["status"] for r in solved} == {"time_limit"}
