"""Persistence of finished designs in an embedded SQLite database (stdlib ``sqlite3``, WAL).

One row per design: its id, creation time, the request's canonical JSON and its sha256 (the
idempotency key, unique), and the response JSON exactly as served. A row is written in one
transaction after the solve has finished, so a failed or cancelled solve leaves nothing
behind. Listing is newest first with an opaque cursor (the row's insertion sequence), which
stays correct while rows are added.

Every method opens its own short-lived connection, so the store is safe to use from any
thread; callers on the event loop run the methods in a worker thread.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import json
import os
import sqlite3
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

_SCHEMA = """
CREATE TABLE IF NOT EXISTS designs (
    seq           INTEGER PRIMARY KEY AUTOINCREMENT,  -- insertion order: the cursor
    id            TEXT    NOT NULL UNIQUE,
    created_at    TEXT    NOT NULL,                   -- ISO 8601, UTC
    request_hash  TEXT    NOT NULL UNIQUE,            -- sha256 of request_json; a
                                                      -- provisional design: sha256/id
    request_json  TEXT    NOT NULL,                   -- canonical JSON of the request
    response_json TEXT    NOT NULL,                   -- DesignResponse as served
    status        TEXT    NOT NULL,
    n_segments    INTEGER NOT NULL,
    shape_rms_x_m REAL
);
"""


def canonical_json(data: Any) -> str:
    """Canonical JSON of a JSON-compatible value: sorted keys, no whitespace.

    Two requests that mean the same (same values, defaults filled in) have the same text.
    """
    return json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=False)


def request_hash(canonical: str) -> str:
    """sha256 hex digest of a canonical JSON text: the idempotency key."""
    return hashlib.sha256(canonical.encode()).hexdigest()


def new_design_id(now: float | None = None) -> str:
    """A 32-hex-digit id that sorts by creation time: 48-bit milliseconds + 80 random bits
    (the layout of a ULID, in hex)."""
    ms = int((time.time() if now is None else now) * 1000)
    return f"{ms:012x}{os.urandom(10).hex()}"


class InvalidCursor(ValueError):
    """A listing cursor that this store did not hand out."""


def encode_cursor(seq: int) -> str:
    return base64.urlsafe_b64encode(f"s{seq}".encode()).decode().rstrip("=")


def decode_cursor(cursor: str) -> int:
    try:
        raw = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4)).decode()
        if not raw.startswith("s") or not raw[1:].isdigit():
            raise ValueError(raw)
        return int(raw[1:])
    except (binascii.Error, UnicodeDecodeError, ValueError) as exc:
        raise InvalidCursor("not a cursor returned by this listing") from exc


@dataclass(frozen=True, slots=True)
class StoredDesign:
    """One stored design; ``response_json`` is the body served for it."""

    id: str
    created_at: datetime
    request_hash: str
    response_json: str
    status: str
    n_segments: int
    shape_rms_x_m: float | None


@dataclass(frozen=True, slots=True)
class DesignPage:
    items: list[StoredDesign]
    next_cursor: str | None


_COLUMNS = "id, created_at, request_hash, response_json, status, n_segments, shape_rms_x_m, seq"


def _row(row: tuple[Any, ...]) -> StoredDesign:
    return StoredDesign(
        id=row[0],
        created_at=datetime.fromisoformat(row[1]),
        request_hash=row[2],
        response_json=row[3],
        status=row[4],
        n_segments=row[5],
        shape_rms_x_m=row[6],
    )


class DesignStore:
    """Designs in one SQLite file (created on first use, with WAL journaling).

    Parameters
    ----------
    path : the database file; its directory is created if missing.
    timeout_s : how long a writer waits for a lock held by another connection [s].
    """

    def __init__(self, path: Path | str, *, timeout_s: float = 30.0) -> None:
        self.path = Path(path)
        self.timeout_s = timeout_s
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self._connect() as db:
            # WAL lets readers (GET, listing, readiness) go on while a design is written;
            # the mode is persistent in the file.
            db.execute("PRAGMA journal_mode=WAL")
            db.executescript(_SCHEMA)

    @contextmanager
    def _connect(self) -> Iterator[sqlite3.Connection]:
        db = sqlite3.connect(self.path, timeout=self.timeout_s, isolation_level=None)
        try:
            db.execute("PRAGMA synchronous=NORMAL")  # durable across crashes of the process
            yield db
        finally:
            db.close()

    def ping(self) -> bool:
        """True if the database answers a query."""
        try:
            with self._connect() as db:
                db.execute("SELECT count(*) FROM designs").fetchone()
        except sqlite3.Error:
            return False
        return True

    def get(self, design_id: str) -> StoredDesign | None:
        with self._connect() as db:
            row = db.execute(
                f"SELECT {_COLUMNS} FROM designs WHERE id = ?", (design_id,)
            ).fetchone()
        return None if row is None else _row(row)

    def find_by_hash(self, digest: str) -> StoredDesign | None:
        with self._connect() as db:
            row = db.execute(
                f"SELECT {_COLUMNS} FROM designs WHERE request_hash = ?", (digest,)
            ).fetchone()
        return None if row is None else _row(row)

    def put(
        self,
        *,
        design_id: str,
        created_at: datetime,
        request_json: str,
        response_json: str,
        status: str,
        n_segments: int,
        shape_rms_x_m: float | None,
        provisional: bool = False,
    ) -> tuple[StoredDesign, bool]:
        """Store a finished design in one transaction.

        Returns the stored design and whether it was inserted now; if a design of the same
        request is already stored (another process solved it first), that one is returned
        and nothing is written. A ``provisional`` design (one whose solve ran out of time) is
        stored under its id but is not the request's answer: ``find_by_hash`` never returns
        it, and a later design of the same request replaces it as the answer.
        """
        digest = request_hash(request_json)
        key = f"{digest}/{design_id}" if provisional else digest
        with self._connect() as db:
            db.execute("BEGIN IMMEDIATE")
            try:
                if not provisional:
                    # a time-limited design stored as the answer before that was ruled out
                    db.execute(
                        "UPDATE designs SET request_hash = request_hash || '/' || id "
                        "WHERE request_hash = ? AND status = 'time_limit'",
                        (digest,),
                    )
                cur = db.execute(
                    # only a stored twin of this request is skipped; any other constraint
                    # (OR IGNORE would swallow NOT NULL too) fails the transaction
                    "INSERT INTO designs (id, created_at, request_hash, request_json, "
                    "response_json, status, n_segments, shape_rms_x_m) "
                    "VALUES (?, ?, ?, ?, ?, ?, ?, ?) ON CONFLICT(request_hash) DO NOTHING",
                    (
                        design_id,
                        created_at.astimezone(UTC).isoformat(),
                        key,
                        request_json,
                        response_json,
                        status,
                        n_segments,
                        shape_rms_x_m,
                    ),
                )
                inserted = cur.rowcount == 1
                row = db.execute(
                    f"SELECT {_COLUMNS} FROM designs WHERE request_hash = ?", (key,)
                ).fetchone()
                db.execute("COMMIT")
            except BaseException:
                db.execute("ROLLBACK")
                raise
        return _row(row), inserted

    def request_of(self, design_id: str) -> dict[str, Any] | None:
        """The stored request (canonical JSON parsed) of a design."""
        with self._connect() as db:
            row = db.execute(
                "SELECT request_json FROM designs WHERE id = ?", (design_id,)
            ).fetchone()
        return None if row is None else json.loads(row[0])

    def list(self, *, limit: int, cursor: str | None = None) -> DesignPage:
        """Designs newest first, at most ``limit``; ``cursor`` continues a previous page.

        Raises InvalidCursor for a cursor this store did not produce.
        """
        before = decode_cursor(cursor) if cursor is not None else None
        with self._connect() as db:
            if before is None:
                rows = db.execute(
                    f"SELECT {_COLUMNS} FROM designs ORDER BY seq DESC LIMIT ?", (limit + 1,)
                ).fetchall()
            else:
                rows = db.execute(
                    f"SELECT {_COLUMNS} FROM designs WHERE seq < ? ORDER BY seq DESC LIMIT ?",
                    (before, limit + 1),
                ).fetchall()
        # one row more than asked tells whether a next page exists without a second query
        has_more = len(rows) > limit
        rows = rows[:limit]
        next_cursor = encode_cursor(rows[-1][7]) if has_more and rows else None
        return DesignPage(items=[_row(r) for r in rows], next_cursor=next_cursor)

    def count(self) -> int:
        with self._connect() as db:
            (n,) = db.execute("SELECT count(*) FROM designs").fetchone()
        return int(n)
