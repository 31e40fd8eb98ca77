"""The store of designs on SQLite: cache key, replay policy, pagination, durability,
transactions (tests/e2e/test_postgres.py runs the same rules on PostgreSQL)."""

from __future__ import annotations

import base64
import sqlite3
import threading
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
import sqlalchemy as sa

from service.store import (
    DesignStore,
    InvalidCursor,
    JobStore,
    NewJob,
    canonical_json,
    decode_cursor,
    encode_cursor,
    new_design_id,
    replayable,
    request_hash,
    sqlite_url,
)

T0 = datetime(2026, 1, 1, tzinfo=UTC)


def _open(path: Path) -> DesignStore:
    return DesignStore.open(sqlite_url(path))


def _put(store: DesignStore, i: int, request: str | None = None) -> tuple[str, bool]:
    design_id = new_design_id((T0 + timedelta(seconds=i)).timestamp())
    request = request or canonical_json({"i": i})
    stored, inserted = store.put(
        design_id=design_id,
        created_at=T0 + timedelta(seconds=i),
        cache_key=request_hash(request),
        request_json=request,
        response_json=f'{{"id": "{design_id}"}}',
        status="converged",
        n_segments=4,
        shape_rms_x_m=1e-4 * i,
    )
    return stored.id, inserted


def test_canonical_json_sorts_keys_and_drops_whitespace() -> None:
    assert canonical_json({"b": 1, "a": [1.5, None]}) == '{"a":[1.5,null],"b":1}'
    assert request_hash(canonical_json({"a": 1})) == request_hash('{"a":1}')
    with pytest.raises(ValueError):
        canonical_json({"x": float("nan")})


def test_ids_sort_by_creation_time_and_are_unique() -> None:
    ids = [new_design_id(1_700_000_000 + i) for i in range(5)]
    assert ids == sorted(ids) and len(set(ids)) == 5
    assert len(ids[0]) == 32 and int(ids[0], 16) >= 0
    assert new_design_id(1.0) != new_design_id(1.0)  # same millisecond, random tail


def test_put_get_and_find_the_answer_by_its_key(tmp_path: Path) -> None:
    store = _open(tmp_path / "d.sqlite3")
    design_id, inserted = _put(store, 1)
    assert inserted
    got = store.get(design_id)
    assert got is not None and got.id == design_id and got.created_at == T0 + timedelta(seconds=1)
    assert got.response_json == f'{{"id": "{design_id}"}}'
    found = store.find_answer(request_hash(canonical_json({"i": 1})))
    assert found is not None and found.id == design_id
    assert store.get("0" * 32) is None
    assert store.find_answer("f" * 64) is None
    assert store.request_of(design_id) == {"i": 1}


def test_second_put_of_the_same_request_returns_the_first(tmp_path: Path) -> None:
    store = _open(tmp_path / "d.sqlite3")
    first, inserted = _put(store, 1, request='{"same":1}')
    second, inserted_again = _put(store, 2, request='{"same":1}')
    assert inserted and not inserted_again and second == first
    assert store.count() == 1


def test_listing_is_newest_first_with_a_cursor(tmp_path: Path) -> None:
    store = _open(tmp_path / "d.sqlite3")
    ids = [_put(store, i)[0] for i in range(7)]
    page = store.list(limit=3)
    assert [s.id for s in page.items] == ids[::-1][:3] and page.next_cursor
    seen = [s.id for s in page.items]
    while page.next_cursor:
        page = store.list(limit=3, cursor=page.next_cursor)
        seen += [s.id for s in page.items]
    assert seen == ids[::-1]
    # an exactly full last page has no next cursor
    assert store.list(limit=7).next_cursor is None


def test_new_designs_do_not_shift_a_listing_in_progress(tmp_path: Path) -> None:
    store = _open(tmp_path / "d.sqlite3")
    ids = [_put(store, i)[0] for i in range(4)]
    page = store.list(limit=2)
    _put(store, 99)
    rest = store.list(limit=10, cursor=page.next_cursor)
    assert [s.id for s in rest.items] == ids[::-1][2:]


@pytest.mark.parametrize("cursor", ["", "x", "!!!", encode_cursor(5)[:-1] + "~", "dDEy"])
def test_foreign_cursors_are_rejected(tmp_path: Path, cursor: str) -> None:
    store = _open(tmp_path / "d.sqlite3")
    with pytest.raises(InvalidCursor):
        store.list(limit=1, cursor=cursor)


def test_cursor_round_trip() -> None:
    assert decode_cursor(encode_cursor(12345)) == 12345


def test_designs_survive_reopening_and_the_file_is_in_wal_mode(tmp_path: Path) -> None:
    path = tmp_path / "sub" / "d.sqlite3"
    design_id, _ = _put(_open(path), 1)
    reopened = _open(path)
    assert reopened.get(design_id) is not None
    with sqlite3.connect(path) as db:
        assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_a_failing_write_leaves_nothing_behind(tmp_path: Path) -> None:
    store = _open(tmp_path / "d.sqlite3")
    with pytest.raises(sa.exc.IntegrityError):
        store.put(
            design_id="a" * 32, created_at=T0, cache_key="k", request_json="{}",
            response_json=None,  # type: ignore[arg-type]  # NOT NULL violated mid-transaction
            status="converged", n_segments=1, shape_rms_x_m=None,
        )
    assert store.count() == 0 and store.ping()


def test_concurrent_writers_lose_nothing(tmp_path: Path) -> None:
    store = _open(tmp_path / "d.sqlite3")
    errors: list[BaseException] = []

    def write(i: int) -> None:
        try:
            _put(store, i)
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=write, args=(i,)) for i in range(40)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and store.count() == 40


def test_ping_reports_an_unusable_database(tmp_path: Path) -> None:
    path = tmp_path / "d.sqlite3"
    store = _open(path)
    assert store.ping()
    path.unlink()
    path.mkdir()  # a directory where the file was: sqlite cannot open it
    assert not store.ping()


KEY = request_hash(canonical_json({"same": True}))


def _put_status(store: DesignStore, i: int, status: str, key: str = KEY) -> str:
    design_id = new_design_id((T0 + timedelta(seconds=i)).timestamp())
    store.put(design_id=design_id, created_at=T0 + timedelta(seconds=i), cache_key=key,
              request_json=canonical_json({"same": True}), response_json="{}", status=status,
              n_segments=4, shape_rms_x_m=None)
    return design_id


def test_the_replay_policy_refuses_time_limited_designs_only() -> None:
    assert not replayable("time_limit")
    for status in ("converged", "max_iterations", "subproblem_inaccurate", "subproblem_failed"):
        assert replayable(status)


def test_a_time_limited_design_is_stored_but_never_found_as_the_answer(tmp_path: Path) -> None:
    store = _open(tmp_path / "d.sqlite3")
    first = _put_status(store, 1, "time_limit")
    second = _put_status(store, 2, "time_limit")
    assert store.find_answer(KEY) is None
    assert {first, second} <= {d.id for d in store.list(limit=10).items}
    assert store.request_of(first) == {"same": True}
    final = _put_status(store, 3, "converged")
    found = store.find_answer(KEY)
    assert found is not None and found.id == final
    # the answer stays the first one stored: a later twin is not written
    assert _put_status(store, 4, "converged") != final
    assert store.find_answer(KEY).id == final  # type: ignore[union-attr]
    assert store.count() == 3


def test_a_time_limited_answer_stored_before_the_rule_gives_way(tmp_path: Path) -> None:
    store = _open(tmp_path / "d.sqlite3")
    legacy = _put_status(store, 1, "time_limit")
    with store.engine.begin() as db:  # stored as the answer, as it used to be
        db.execute(sa.text("UPDATE designs SET request_hash = :k WHERE id = :id"),
                   {"k": KEY, "id": legacy})
    assert store.find_answer(KEY) is None  # never replayed
    final = _put_status(store, 2, "converged")
    found = store.find_answer(KEY)
    assert found is not None and found.id == final
    assert store.get(legacy) is not None  # its id still answers


def test_keys_are_the_callers_one_key_one_answer(tmp_path: Path) -> None:
    store = _open(tmp_path / "d.sqlite3")
    a = _put_status(store, 1, "converged", key="a" * 64)
    b = _put_status(store, 2, "converged", key="b" * 64)  # same request, another key
    assert a != b and store.count() == 2
    assert store.find_answer("a" * 64).id == a  # type: ignore[union-attr]
    assert store.find_answer("b" * 64).id == b  # type: ignore[union-attr]
    assert store.find_answer(KEY) is None


def _cursor(text: str) -> str:
    return base64.urlsafe_b64encode(text.encode()).decode().rstrip("=")


@pytest.mark.parametrize("text", ["s" + "9" * 40, f"s{2**63}", "s" + "\u0663"])
def test_cursors_out_of_range_are_rejected_not_passed_to_the_database(
    tmp_path: Path, text: str
) -> None:
    store = _open(tmp_path / "d.sqlite3")
    _put(store, 1)
    with pytest.raises(InvalidCursor):
        store.list(limit=1, cursor=_cursor(text))
    assert store.list(limit=1, cursor=encode_cursor(2**63 - 1)).items  # the largest is fine


def test_the_listing_answers_an_out_of_range_cursor_with_a_422_problem(tmp_path: Path) -> None:
    from fastapi.testclient import TestClient

    from service import Settings, create_app

    cursor = _cursor("s" + "9" * 40)
    assert len(cursor) == 55
    with TestClient(create_app(Settings(db_path=tmp_path / "d.sqlite3", workers=1))) as api:
        answer = api.get("/v1/designs", params={"cursor": cursor})
    assert answer.status_code == 422, answer.text
    assert answer.headers["content-type"] == "application/problem+json"
    assert answer.json()["errors"][0]["loc"] == ["query", "cursor"]


def test_jobs_change_state_by_compare_and_set_and_only_live_ones_beat(tmp_path: Path) -> None:
    # the job store on the same SQLite file as the designs (tests/e2e/test_postgres.py: the
    # same on PostgreSQL)
    engine = _open(tmp_path / "d.sqlite3").engine
    jobs = JobStore(engine, owner="replica-a")
    assert jobs.ping() and jobs.add_job(NewJob(id="j1", request_json="{}")).state == "queued"
    assert jobs.start("j1")
    assert jobs.cancel("j1").state == "cancelled"  # type: ignore[union-attr]
    assert not jobs.finish("j1", "succeeded", design_id="d1")  # the cancel stands
    for job_id in ("live", "lost"):
        jobs.add_job(NewJob(id=job_id, request_json="{}"))
    with engine.begin() as db:
        db.execute(sa.text("UPDATE jobs SET heartbeat = 0"))
    jobs.heartbeat(["live"])  # a task runs it; "lost" has none (its end was never stored)
    other = JobStore(engine, owner="replica-b")
    assert [j.id for j in other.adopt_orphans(stale_s=30.0)] == ["lost"]
    assert other.adopt_orphans(stale_s=30.0) == []


# the designs table as the previous, sqlite3-only store wrote it (keys: sha256 of the request)
_LEGACY_SCHEMA = """
CREATE TABLE designs (
    seq INTEGER PRIMARY KEY AUTOINCREMENT, id TEXT NOT NULL UNIQUE, created_at TEXT NOT NULL,
    request_hash TEXT NOT NULL UNIQUE, request_json TEXT NOT NULL, response_json TEXT NOT NULL,
    status TEXT NOT NULL, n_segments INTEGER NOT NULL, shape_rms_x_m REAL);
"""


def test_a_database_of_the_previous_store_opens_and_keeps_its_designs(tmp_path: Path) -> None:
    path = tmp_path / "d.sqlite3"
    request = canonical_json({"old": True})
    with sqlite3.connect(path) as db:
        db.executescript(_LEGACY_SCHEMA)
        db.execute("INSERT INTO designs (id, created_at, request_hash, request_json, "
                   "response_json, status, n_segments, shape_rms_x_m) VALUES "
                   "(?, ?, ?, ?, '{}', 'converged', 2, NULL)",
                   ("a" * 32, T0.isoformat(), request_hash(request), request))
    db.close()
    store = _open(path)  # adds the job tables beside it
    assert store.get("a" * 32) is not None and store.request_of("a" * 32) == {"old": True}
    assert JobStore(store.engine, owner="r").ping()
    new_id, inserted = _put(store, 1)
    assert inserted and [d.id for d in store.list(limit=5).items] == [new_id, "a" * 32]
