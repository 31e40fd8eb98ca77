"""The shared store on a real PostgreSQL server, started here in a temp dir (initdb, pg_ctl)
on a loopback port: the stores' semantics, and two service replicas on one database.

Without PostgreSQL's binaries (Debian's ``postgresql``) these tests are skipped locally, but
they fail in CI (``CI`` set), where ``.ci/run`` installs the package.
"""

from __future__ import annotations

import glob
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx
import pytest

from service.store import (
    DesignStore,
    InvalidCursor,
    JobStore,
    NewJob,
    canonical_json,
    create_engine,
    create_tables,
    encode_cursor,
    new_design_id,
    request_hash,
)

PATH = [[0.0, 0.0], [0.001, -0.014], [0.003, -0.028], [0.004, -0.042], [0.004, -0.056]]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _pg_bin() -> Path | None:
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/pg_ctl"),
                   key=lambda p: int(Path(p).parts[-3]) if Path(p).parts[-3].isdigit() else 0)
    if found:
        return Path(found[-1]).parent
    pg_ctl = shutil.which("pg_ctl")
    return Path(pg_ctl).parent if pg_ctl else None


@pytest.fixture(scope="module")
def postgres_url() -> Iterator[str]:
    """A throw-away PostgreSQL server; yields its URL."""
    bin_dir = _pg_bin()
    if bin_dir is None:
        message = "PostgreSQL is not installed (apt-get install postgresql)"
        if os.environ.get("CI"):
            pytest.fail(f"{message}; CI must run these tests")
        pytest.skip(message)
    as_user: list[str] = []
    root = Path(tempfile.mkdtemp(prefix="tentacle-pg-"))
    if os.geteuid() == 0:  # the server refuses to run as root
        as_user = ["runuser", "-u", "postgres", "--"]
        shutil.chown(root, "postgres")
    data, log = root / "data", root / "server.log"
    subprocess.run([*as_user, str(bin_dir / "initdb"), "-D", str(data), "-U", "postgres",
                    "-A", "trust", "--no-sync", "-E", "UTF8"],
                   check=True, capture_output=True, timeout=120)
    port = _free_port()
    options = f"-p {port} -k {root} -c listen_addresses=127.0.0.1 -c fsync=off"
    subprocess.run([*as_user, str(bin_dir / "pg_ctl"), "-D", str(data), "-o", options,
                    "-l", str(log), "-w", "-t", "60", "start"],
                   check=True, capture_output=True, timeout=90)
    try:
        yield f"postgresql://postgres@127.0.0.1:{port}/postgres"
    finally:
        subprocess.run([*as_user, str(bin_dir / "pg_ctl"), "-D", str(data), "-m", "immediate",
                        "stop"], check=False, capture_output=True, timeout=60)
        shutil.rmtree(root, ignore_errors=True)


@pytest.fixture
def engine(postgres_url: str) -> Iterator[Any]:
    engine = create_engine(postgres_url)
    create_tables(engine)
    with engine.begin() as db:
        db.exec_driver_sql("TRUNCATE designs, jobs, sweeps")
    yield engine
    engine.dispose()


def _put(store: DesignStore, request: dict[str, Any], response: str = "{}") -> Any:
    canonical = canonical_json(request)
    return store.put(design_id=new_design_id(), created_at=datetime.now(UTC),
                     cache_key=request_hash(canonical), request_json=canonical,
                     response_json=response, status="converged", n_segments=2,
                     shape_rms_x_m=1e-4)


def test_designs_are_stored_once_per_request_and_listed_newest_first(engine: Any) -> None:
    store = DesignStore(engine)
    assert store.ping() and store.count() == 0
    first, inserted = _put(store, {"a": 1}, '{"x": 1}')
    assert inserted
    twin, inserted_again = _put(store, {"a": 1}, '{"x": 2}')
    assert not inserted_again and twin.id == first.id and twin.response_json == '{"x": 1}'
    assert store.get(first.id) == first == store.find_answer(first.cache_key)
    assert store.request_of(first.id) == {"a": 1}
    ids = [first.id] + [_put(store, {"a": i})[0].id for i in range(2, 6)]
    page = store.list(limit=3)
    assert [d.id for d in page.items] == ids[::-1][:3] and page.next_cursor
    rest = store.list(limit=3, cursor=page.next_cursor)
    assert [d.id for d in rest.items] == ids[::-1][3:] and rest.next_cursor is None
    assert store.get("missing") is None and store.count() == 5
    # a cursor beyond 64 bits never reaches the database (it cannot compare it)
    with pytest.raises(InvalidCursor):
        store.list(limit=3, cursor=encode_cursor(2**63))


def test_time_limited_designs_are_stored_but_not_the_answer(engine: Any) -> None:
    # the rules of service.store.DesignStore (tests/unit/test_service_store.py), in PostgreSQL
    store = DesignStore(engine)
    request = canonical_json({"same": True})
    key = request_hash(request)

    def put(status: str) -> str:
        stored, inserted = store.put(
            design_id=new_design_id(), created_at=datetime.now(UTC), cache_key=key,
            request_json=request, response_json="{}", status=status, n_segments=2,
            shape_rms_x_m=None)
        assert inserted
        return stored.id

    provisional = [put("time_limit") for _ in range(2)]
    assert store.find_answer(key) is None
    assert store.count() == 2 and store.request_of(provisional[0]) == {"same": True}
    with engine.begin() as db:  # a time-limited answer stored before that rule
        db.exec_driver_sql(
            "UPDATE designs SET request_hash = %(key)s WHERE id = %(id)s",
            {"key": key, "id": provisional[0]},
        )
    assert store.find_answer(key) is None  # never replayed
    final = put("converged")
    found = store.find_answer(key)
    assert found is not None and found.id == final
    assert store.get(provisional[0]) is not None and store.count() == 3


def test_job_states_change_by_compare_and_set(engine: Any) -> None:
    jobs = JobStore(engine, owner="replica-a")
    job = jobs.add_job(NewJob(id="j1", request_json="{}"))
    assert job.state == "queued" and job.owner == "replica-a"
    assert jobs.start("j1")
    jobs.set_progress({"j1": 0.5})
    jobs.set_progress({"j1": 0.25})  # never goes back
    assert jobs.get("j1").progress == 0.5  # type: ignore[union-attr]
    assert jobs.cancel("j1").state == "cancelled"  # type: ignore[union-attr]
    # the replica that ran it cannot overwrite the cancellation
    assert not jobs.finish("j1", "succeeded", design_id="d1")
    assert jobs.get("j1").state == "cancelled"  # type: ignore[union-attr]
    assert jobs.cancelled_among(["j1", "nope"]) == {"j1"}
    # a replica that stopped: another adopts its jobs once they have no heartbeat
    jobs.add_job(NewJob(id="j2", request_json="{}"))
    with engine.begin() as db:
        db.exec_driver_sql("UPDATE jobs SET heartbeat = 0 WHERE id = 'j2'")
    other = JobStore(engine, owner="replica-b")
    adopted = other.adopt_orphans(stale_s=30.0)
    assert [j.id for j in adopted] == ["j2"] and adopted[0].owner == "replica-b"
    assert other.adopt_orphans(stale_s=30.0) == []


def test_a_sweep_and_its_items_are_written_together(engine: Any) -> None:
    jobs = JobStore(engine, owner="a")
    items = [NewJob(id=f"i{k}", request_json="{}", item=k, parameters_json=f'{{"k": {k}}}')
             for k in range(3)]
    jobs.add_sweep("s1", "{}", items)
    sweep, rows = jobs.get_sweep("s1")  # type: ignore[misc]
    assert sweep.total == 3 and [r.item for r in rows] == [0, 1, 2]
    assert jobs.finish("i0", "succeeded", design_id="d0", shape_rms_m=1e-4, admissible=True)
    assert jobs.cancel_sweep("s1")
    sweep, rows = jobs.get_sweep("s1")  # type: ignore[misc]
    assert sweep.cancelled and [r.state for r in rows] == ["succeeded", "cancelled", "cancelled"]
    assert rows[0].admissible is True


# --------------------------------------------------------------------------- replicas


@contextmanager
def replica(url: str, log: Path) -> Iterator[str]:
    """``python -m service`` on the shared database, one solver process."""
    port = _free_port()
    env = {**os.environ, "TENTACLE_DATABASE_URL": url}
    cmd = [sys.executable, "-m", "service", "--host", "127.0.0.1", "--port", str(port),
           "--workers", "1", "--log-level", "warning"]
    with log.open("ab") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env)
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
            assert time.monotonic() < deadline, "the replica did not become ready"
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


def _body(seed: int, **solver: Any) -> dict[str, Any]:
    return {"path": {"points_m": PATH}, "tentacle": {"n_segments": 2},
            "solver": {"starts": 1, "max_iterations": 10, "seed": seed, **solver},
            "compare_baseline": False}


def _until(get: Any, done: Any, timeout_s: float = 60.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        body: dict[str, Any] = get().json()
        if done(body):
            return body
        assert time.monotonic() < deadline, body
        time.sleep(0.1)


def test_two_replicas_on_one_database_see_every_design_job_and_sweep(
    engine: Any, postgres_url: str, tmp_path: Path
) -> None:
    with replica(postgres_url, tmp_path / "a.log") as a, \
         replica(postgres_url, tmp_path / "b.log") as b:
        created = httpx.post(f"{a}/v1/designs", json=_body(1), timeout=60)
        assert created.status_code == 201, created.text
        href = created.headers["location"]
        assert httpx.get(f"{b}{href}").json() == created.json()
        assert [d["id"] for d in httpx.get(f"{b}/v1/designs").json()["items"]] == \
            [created.json()["id"]]
        hit = httpx.post(f"{b}/v1/designs", json=_body(1), timeout=60)
        assert hit.status_code == 200 and hit.headers["x-design-cache"] == "hit"

        # a job accepted by B is followed through A
        accepted = httpx.post(f"{b}/v1/designs", json=_body(2),
                              headers={"Prefer": "respond-async"}).json()
        job = _until(lambda: httpx.get(f"{a}{accepted['href']}"),
                     lambda j: j["state"] == "succeeded")
        assert httpx.get(f"{a}{job['design_href']}").status_code == 200

        # a sweep accepted by A is followed through B
        sweep = httpx.post(f"{a}/v1/sweeps", json={
            "base": _body(3), "grid": {"actuation.max_field_t": [0.01, 0.02]}}).json()
        done = _until(lambda: httpx.get(f"{b}{sweep['href']}"),
                      lambda s: s["state"] == "succeeded")
        assert done["done"] == 2 and all(i["design_href"] for i in done["items"])

        # a job running on B is cancelled through A: B stops it
        radius = 0.15  # a gravity-loaded arc with many starts: runs into its time limit
        arc = [[radius - radius * math.cos(s / radius), -radius * math.sin(s / radius)]
               for s in (0.002 * i for i in range(51))]
        long = httpx.post(f"{b}/v1/designs", json={
            **_body(4), "tentacle": {"n_segments": 6}, "path": {"points_m": arc},
            "solver": {"starts": 64, "max_iterations": 10_000, "time_limit_s": 60.0}},
            headers={"Prefer": "respond-async"}).json()
        _until(lambda: httpx.get(f"{a}{long['href']}"), lambda j: j["state"] == "running")
        cancelled = httpx.delete(f"{a}{long['href']}")
        assert cancelled.status_code == 200 and cancelled.json()["state"] == "cancelled"
        quick = httpx.post(f"{b}/v1/designs", json=_body(5), timeout=30)  # B's worker is free
        assert quick.status_code == 201, quick.text
        assert httpx.get(f"{b}{long['href']}").json()["state"] == "cancelled"
