"""The service's one store: designs, jobs and sweeps in SQL (SQLite or PostgreSQL), through
SQLAlchemy Core, one schema for both.

The embedded default is one SQLite file (``TENTACLE_DB_PATH``, WAL journaling); with
``TENTACLE_DATABASE_URL=postgresql://...`` the same three tables live in PostgreSQL, so that
several service replicas share every design, job and sweep. :func:`open_stores` opens both
facades on one engine: :class:`DesignStore` (finished designs) and :class:`JobStore` (jobs and
sweeps).

**Designs.** One row per design: its id, creation time, its cache key (unique), the request's
canonical JSON, and the response JSON exactly as served. A row is written in one transaction
after the solve has finished, so a failed or cancelled solve leaves nothing behind. The cache
key is the caller's (``service.convert.cache_key``: the request with the solver settings
actually used, and the solver's version); the store only keeps it unique. Listing is newest
first with an opaque cursor (the row's insertion sequence), which stays correct while rows are
added.

**What may be replayed** is decided by :func:`replayable` alone: a design whose solve was cut
by its time limit depends on the server's load, not only on its request, so it is stored under
its id but never becomes the answer to its key (see ``DesignStore.put`` and
``DesignStore.find_answer``).

**Jobs** change state only by compare-and-set (``UPDATE ... WHERE state IN (...)``): a job
cancelled through one replica cannot be marked succeeded by the replica that runs it, and a
job finishes at most once. A sweep is one row plus one job row per item, written in one
transaction.

Every method is one short transaction on a connection of its own, so the stores are safe to
use from any thread; callers on the event loop run them in a worker thread.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import json
import os
import socket
import time
import uuid
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import sqlalchemy as sa
from sqlalchemy.dialects import postgresql, sqlite

from service.settings import Settings

ACTIVE_STATES = ("queued", "running")
FINAL_STATES = ("succeeded", "failed", "cancelled")

# --------------------------------------------------------------------------- policy

# Solver statuses whose design is not a function of the request: a time-limited solve ends
# wherever the clock stopped it, and how far it got depends on the server's load.
_LOAD_DEPENDENT_STATUSES = frozenset({"time_limit"})


def replayable(status: str) -> bool:
    """Whether a stored design of this ``status`` may answer a later request with its key.

    The one place of the rule "a time-limited design is not an answer": ``DesignStore.put``
    stores such a design under its id only (provisional), ``DesignStore.find_answer`` never
    returns one, and the service warns the user from the same test.
    """
    return status not in _LOAD_DEPENDENT_STATUSES


# --------------------------------------------------------------------------- keys, ids


def canonical_json(data: Any) -> str:
    """Canonical JSON of a JSON-compatible value: sorted keys, no whitespace.

    Two requests that mean the same (same values, defaults filled in) have the same text.
    """
    return json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=False)


def request_hash(canonical: str) -> str:
    """sha256 hex digest of a canonical JSON text."""
    return hashlib.sha256(canonical.encode()).hexdigest()


def new_design_id(now: float | None = None) -> str:
    """A 32-hex-digit id that sorts by creation time: 48-bit milliseconds + 80 random bits
    (the layout of a ULID, in hex)."""
    ms = int((time.time() if now is None else now) * 1000)
    return f"{ms:012x}{os.urandom(10).hex()}"


class InvalidCursor(ValueError):
    """A listing cursor that this store did not hand out."""


# sequence numbers are 64-bit signed integers in both databases (BIGSERIAL, SQLite's rowid)
_MAX_SEQ = 2**63 - 1


def encode_cursor(seq: int) -> str:
    return base64.urlsafe_b64encode(f"s{seq}".encode()).decode().rstrip("=")


def decode_cursor(cursor: str) -> int:
    """The sequence number in a cursor of :func:`encode_cursor`.

    Raises InvalidCursor for anything else, including a well-formed number no row can have
    (beyond 64 bits the databases cannot even compare it).
    """
    try:
        raw = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4)).decode("ascii")
        digits = raw[1:]
        if not raw.startswith("s") or not (digits.isascii() and digits.isdigit()):
            raise ValueError(raw)
        seq = int(digits)
    except (binascii.Error, UnicodeDecodeError, ValueError) as exc:
        raise InvalidCursor("not a cursor returned by this listing") from exc
    if seq > _MAX_SEQ:
        raise InvalidCursor("not a cursor returned by this listing (out of range)")
    return seq


# --------------------------------------------------------------------------- schema

_metadata = sa.MetaData()
# an integer primary key that autoincrements on both: BIGSERIAL in PostgreSQL, the rowid in
# SQLite (which only aliases INTEGER PRIMARY KEY, not BIGINT)
_Seq = sa.BigInteger().with_variant(sa.Integer(), "sqlite")

designs = sa.Table(
    "designs",
    _metadata,
    sa.Column("seq", _Seq, primary_key=True, autoincrement=True),  # the listing cursor
    sa.Column("id", sa.Text, nullable=False, unique=True),
    sa.Column("created_at", sa.Text, nullable=False),  # ISO 8601, UTC
    # the cache key; a provisional design's is "key/id", so that it never matches one.
    # (The column keeps its first name so that existing databases open unchanged: their
    # keys, plain request hashes, match no key of today's, so nothing older is replayed.)
    sa.Column("request_hash", sa.Text, nullable=False, unique=True),
    sa.Column("request_json", sa.Text, nullable=False),  # canonical JSON of the request
    sa.Column("response_json", sa.Text, nullable=False),  # DesignResponse as served
    sa.Column("status", sa.Text, nullable=False),
    sa.Column("n_segments", sa.Integer, nullable=False),
    sa.Column("shape_rms_x_m", sa.Float),
    # never reuse a sequence number, so a cursor never skips a newer row
    sqlite_autoincrement=True,
)

jobs = sa.Table(
    "jobs",
    _metadata,
    sa.Column("seq", _Seq, primary_key=True, autoincrement=True),
    sa.Column("id", sa.Text, nullable=False, unique=True),
    sa.Column("state", sa.Text, nullable=False),
    sa.Column("progress", sa.Float, nullable=False, default=0.0),
    sa.Column("created_at", sa.Text, nullable=False),  # ISO 8601, UTC
    sa.Column("updated_at", sa.Text, nullable=False),
    sa.Column("request_json", sa.Text, nullable=False),  # canonical DesignRequest JSON
    sa.Column("design_id", sa.Text),
    sa.Column("problem_json", sa.Text),
    sa.Column("sweep_id", sa.Text, index=True),
    sa.Column("item", sa.Integer),  # position in the sweep, 0-based
    sa.Column("parameters_json", sa.Text),  # the sweep item's grid values
    sa.Column("shape_rms_m", sa.Float),
    sa.Column("admissible", sa.Boolean),
    sa.Column("attempts", sa.Integer, nullable=False, default=0),
    sa.Column("owner", sa.Text),  # the replica that runs it
    sa.Column("heartbeat", sa.Float),  # [s] epoch of its owner's last sign of life
    sa.Index("ix_jobs_state_heartbeat", "state", "heartbeat"),
)

sweeps = sa.Table(
    "sweeps",
    _metadata,
    sa.Column("seq", _Seq, primary_key=True, autoincrement=True),
    sa.Column("id", sa.Text, nullable=False, unique=True),
    sa.Column("created_at", sa.Text, nullable=False),
    sa.Column("request_json", sa.Text, nullable=False),
    sa.Column("total", sa.Integer, nullable=False),
    sa.Column("cancelled", sa.Boolean, nullable=False, default=False),
)


def engine_url(url: str) -> str:
    """The SQLAlchemy URL of a database URL: ``postgresql://`` means psycopg (version 3)."""
    for prefix in ("postgresql://", "postgres://"):
        if url.startswith(prefix):
            return "postgresql+psycopg://" + url[len(prefix):]
    return url


def sqlite_url(path: Path | str) -> str:
    """The URL of a SQLite file (its directory is created if missing)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return f"sqlite:///{path}"


def create_engine(url: str) -> sa.Engine:
    """An engine for ``url`` (``sqlite:///file`` or ``postgresql://...``)."""
    url = engine_url(url)
    if url.startswith("sqlite"):
        # pooled connections (a new one costs its PRAGMAs: a GET 3.8x slower measured with
        # a connection per use); ping() opens a fresh one, so it sees a removed file
        engine = sa.create_engine(url, connect_args={"timeout": 30.0})

        @sa.event.listens_for(engine, "connect")
        def _pragmas(dbapi_connection: Any, _record: Any) -> None:
            cur = dbapi_connection.cursor()
            # WAL lets readers (GET, listing, readiness) go on while a design is written
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA synchronous=NORMAL")  # durable across crashes of the process
            cur.close()

        return engine
    # pre-ping: a replica outlives database restarts; a few pooled connections keep the
    # polling GETs from paying for a connect each
    return sa.create_engine(url, pool_pre_ping=True, pool_size=8, max_overflow=8)


def create_tables(engine: sa.Engine) -> None:
    """Create the tables that are missing (several replicas may start at once)."""
    with engine.begin() as db:
        if engine.dialect.name == "postgresql":
            # CREATE TABLE IF NOT EXISTS races between sessions in PostgreSQL
            db.execute(sa.text("SELECT pg_advisory_xact_lock(7240117)"))
        _metadata.create_all(db, checkfirst=True)


def _now() -> str:
    return datetime.now(UTC).isoformat()


def _insert(engine: sa.Engine, table: sa.Table) -> Any:
    return (postgresql if engine.dialect.name == "postgresql" else sqlite).insert(table)


def _ping(engine: sa.Engine, table: sa.Table) -> bool:
    if engine.dialect.name == "sqlite":
        # a pooled connection keeps a removed or replaced file open and still answers:
        # start afresh (connections in use stay valid and are closed when returned)
        engine.dispose()
    try:
        with engine.connect() as db:
            db.execute(sa.select(sa.func.count()).select_from(table)).scalar_one()
    except sa.exc.SQLAlchemyError:
        return False
    return True


# --------------------------------------------------------------------------- designs


@dataclass(frozen=True, slots=True)
class StoredDesign:
    """One stored design; ``response_json`` is the body served for it."""

    id: str
    created_at: datetime
    cache_key: str  # "key/id" for a provisional design
    response_json: str
    status: str
    n_segments: int
    shape_rms_x_m: float | None


@dataclass(frozen=True, slots=True)
class DesignPage:
    items: list[StoredDesign]
    next_cursor: str | None


def _design(row: sa.Row[Any]) -> StoredDesign:
    return StoredDesign(
        id=row.id,
        created_at=datetime.fromisoformat(row.created_at),
        cache_key=row.request_hash,
        response_json=row.response_json,
        status=row.status,
        n_segments=row.n_segments,
        shape_rms_x_m=row.shape_rms_x_m,
    )


class DesignStore:
    """Finished designs (see the module docstring).

    Parameters
    ----------
    engine : the database (:func:`create_engine`), with its tables (:func:`create_tables`).
    """

    def __init__(self, engine: sa.Engine) -> None:
        self.engine = engine

    @classmethod
    def open(cls, url: str) -> DesignStore:
        """A store on ``url``, its tables created if missing (tests, tools)."""
        engine = create_engine(url)
        create_tables(engine)
        return cls(engine)

    def ping(self) -> bool:
        """True if the database answers a query."""
        return _ping(self.engine, designs)

    def get(self, design_id: str) -> StoredDesign | None:
        with self.engine.connect() as db:
            row = db.execute(sa.select(designs).where(designs.c.id == design_id)).first()
        return None if row is None else _design(row)

    def find_answer(self, cache_key: str) -> StoredDesign | None:
        """The design that answers ``cache_key``, if one may be replayed (:func:`replayable`)."""
        with self.engine.connect() as db:
            row = db.execute(
                sa.select(designs).where(designs.c.request_hash == cache_key)
            ).first()
        if row is None or not replayable(row.status):  # one stored before the rule
            return None
        return _design(row)

    def put(
        self,
        *,
        design_id: str,
        created_at: datetime,
        cache_key: str,
        request_json: str,
        response_json: str,
        status: str,
        n_segments: int,
        shape_rms_x_m: float | None,
    ) -> tuple[StoredDesign, bool]:
        """Store a finished design in one transaction.

        Returns the stored design and whether it was inserted now. A design that may be
        replayed (:func:`replayable`) becomes the answer to ``cache_key``, unless one is
        stored already (another process solved it first): then that one is returned and
        nothing is written. Any other design is provisional: stored under its id (and
        listed), but never the answer; a later answer of the same key displaces a
        provisional design that was stored as the answer before that rule.
        """
        provisional = not replayable(status)
        key = f"{cache_key}/{design_id}" if provisional else cache_key
        stamp = created_at.astimezone(UTC).isoformat()
        statement = (
            _insert(self.engine, designs)
            .values(
                id=design_id,
                created_at=stamp,
                request_hash=key,
                request_json=request_json,
                response_json=response_json,
                status=status,
                n_segments=n_segments,
                shape_rms_x_m=shape_rms_x_m,
            )
            # only a stored twin of this key is skipped; any other constraint (NOT NULL)
            # fails the transaction
            .on_conflict_do_nothing(index_elements=["request_hash"])
            .returning(designs.c.id)  # a row back only if this insert wrote one
        )
        with self.engine.begin() as db:
            if not provisional:
                # a write first: SQLite takes its write lock now, before anything is read
                db.execute(
                    sa.update(designs)
                    .where(designs.c.request_hash == key,
                           designs.c.status.in_(sorted(_LOAD_DEPENDENT_STATUSES)))
                    .values(request_hash=designs.c.request_hash + "/" + designs.c.id)
                )
            inserted = db.execute(statement).first() is not None
            if inserted:  # the row is what was just written: not read back (10-30 kB)
                return StoredDesign(
                    id=design_id, created_at=datetime.fromisoformat(stamp), cache_key=key,
                    response_json=response_json, status=status, n_segments=n_segments,
                    shape_rms_x_m=shape_rms_x_m,
                ), True
            row = db.execute(sa.select(designs).where(designs.c.request_hash == key)).one()
        return _design(row), False

    def request_of(self, design_id: str) -> dict[str, Any] | None:
        """The stored request (canonical JSON parsed) of a design."""
        with self.engine.connect() as db:
            text = db.execute(
                sa.select(designs.c.request_json).where(designs.c.id == design_id)
            ).scalar_one_or_none()
        return None if text is None else json.loads(text)

    def list(self, *, limit: int, cursor: str | None = None) -> DesignPage:
        """Designs newest first, at most ``limit``; ``cursor`` continues a previous page.

        Raises InvalidCursor for a cursor this store did not produce.
        """
        before = decode_cursor(cursor) if cursor is not None else None
        query = sa.select(designs).order_by(designs.c.seq.desc()).limit(limit + 1)
        if before is not None:
            query = query.where(designs.c.seq < before)
        with self.engine.connect() as db:
            rows = db.execute(query).all()
        # one row more than asked tells whether a next page exists without a second query
        has_more = len(rows) > limit
        rows = rows[:limit]
        next_cursor = encode_cursor(rows[-1].seq) if has_more and rows else None
        return DesignPage(items=[_design(r) for r in rows], next_cursor=next_cursor)

    def count(self) -> int:
        with self.engine.connect() as db:
            return int(db.execute(sa.select(sa.func.count()).select_from(designs)).scalar_one())


# --------------------------------------------------------------------------- jobs


@dataclass(frozen=True, slots=True)
class JobRecord:
    """One job row (a design run asynchronously, alone or as a sweep item)."""

    id: str
    state: str
    progress: float
    created_at: datetime
    updated_at: datetime
    request_json: str
    design_id: str | None
    problem_json: str | None
    sweep_id: str | None
    item: int | None
    parameters_json: str | None
    shape_rms_m: float | None
    admissible: bool | None
    attempts: int
    owner: str | None

    @property
    def is_final(self) -> bool:
        return self.state in FINAL_STATES


@dataclass(frozen=True, slots=True)
class NewJob:
    """A job to insert; ``state`` is ``queued``, or ``succeeded`` for a design already stored."""

    id: str
    request_json: str
    state: str = "queued"
    design_id: str | None = None
    shape_rms_m: float | None = None
    admissible: bool | None = None
    item: int | None = None
    parameters_json: str | None = None


@dataclass(frozen=True, slots=True)
class SweepRecord:
    id: str
    created_at: datetime
    total: int
    cancelled: bool


def _job(row: sa.Row[Any]) -> JobRecord:
    return JobRecord(
        id=row.id,
        state=row.state,
        progress=row.progress,
        created_at=datetime.fromisoformat(row.created_at),
        updated_at=datetime.fromisoformat(row.updated_at),
        request_json=row.request_json,
        design_id=row.design_id,
        problem_json=row.problem_json,
        sweep_id=row.sweep_id,
        item=row.item,
        parameters_json=row.parameters_json,
        shape_rms_m=row.shape_rms_m,
        admissible=None if row.admissible is None else bool(row.admissible),
        attempts=row.attempts,
        owner=row.owner,
    )


class JobStore:
    """Jobs and sweeps. Every method is one short transaction; safe from any thread.

    Parameters
    ----------
    engine : the database (:func:`create_engine`), with its tables (:func:`create_tables`).
    owner : this replica's id, written into the jobs it runs (with heartbeats).
    """

    def __init__(self, engine: sa.Engine, owner: str) -> None:
        self.engine = engine
        self.owner = owner

    def ping(self) -> bool:
        return _ping(self.engine, jobs)

    def _rows(self, job: NewJob, now: str, sweep_id: str | None) -> dict[str, Any]:
        final = job.state in FINAL_STATES
        return {
            "id": job.id,
            "state": job.state,
            "progress": 1.0 if final else 0.0,
            "created_at": now,
            "updated_at": now,
            "request_json": job.request_json,
            "design_id": job.design_id,
            "problem_json": None,
            "sweep_id": sweep_id,
            "item": job.item,
            "parameters_json": job.parameters_json,
            "shape_rms_m": job.shape_rms_m,
            "admissible": job.admissible,
            "attempts": 0,
            "owner": None if final else self.owner,
            "heartbeat": None if final else time.time(),
        }

    def add_job(self, job: NewJob) -> JobRecord:
        now = _now()
        with self.engine.begin() as db:
            db.execute(sa.insert(jobs), [self._rows(job, now, None)])
            return _job(db.execute(sa.select(jobs).where(jobs.c.id == job.id)).one())

    def add_sweep(
        self, sweep_id: str, request_json: str, items: Sequence[NewJob]
    ) -> SweepRecord:
        """The sweep and all its item jobs, in one transaction."""
        now = _now()
        with self.engine.begin() as db:
            db.execute(
                sa.insert(sweeps),
                [{"id": sweep_id, "created_at": now, "request_json": request_json,
                  "total": len(items), "cancelled": False}],
            )
            if items:
                db.execute(sa.insert(jobs), [self._rows(j, now, sweep_id) for j in items])
        return SweepRecord(
            id=sweep_id, created_at=datetime.fromisoformat(now), total=len(items),
            cancelled=False,
        )

    def get(self, job_id: str) -> JobRecord | None:
        with self.engine.connect() as db:
            row = db.execute(sa.select(jobs).where(jobs.c.id == job_id)).first()
        return None if row is None else _job(row)

    def start(self, job_id: str) -> bool:
        """queued -> running (one more attempt) by this replica; False if no longer queued."""
        with self.engine.begin() as db:
            n = db.execute(
                sa.update(jobs)
                .where(jobs.c.id == job_id, jobs.c.state.in_(ACTIVE_STATES))
                .values(state="running", attempts=jobs.c.attempts + 1, owner=self.owner,
                        heartbeat=time.time(), updated_at=_now())
            ).rowcount
        return n == 1

    def finish(
        self,
        job_id: str,
        state: str,
        *,
        design_id: str | None = None,
        problem_json: str | None = None,
        shape_rms_m: float | None = None,
        admissible: bool | None = None,
    ) -> bool:
        """A still active job -> ``state`` (final); False if it had finished already
        (cancelled meanwhile, say), in which case nothing changes."""
        if state not in FINAL_STATES:
            raise ValueError(f"not a final state: {state!r}")
        values: dict[str, Any] = {"state": state, "updated_at": _now(),
                                  "design_id": design_id, "problem_json": problem_json,
                                  "shape_rms_m": shape_rms_m, "admissible": admissible}
        if state == "succeeded":
            values["progress"] = 1.0
        with self.engine.begin() as db:
            n = db.execute(
                sa.update(jobs)
                .where(jobs.c.id == job_id, jobs.c.state.in_(ACTIVE_STATES))
                .values(**values)
            ).rowcount
        return n == 1

    def cancel(self, job_id: str) -> JobRecord | None:
        """Cancel an active job (a final one is left as it is); the job as it is now."""
        with self.engine.begin() as db:
            db.execute(
                sa.update(jobs)
                .where(jobs.c.id == job_id, jobs.c.state.in_(ACTIVE_STATES))
                .values(state="cancelled", updated_at=_now())
            )
            row = db.execute(sa.select(jobs).where(jobs.c.id == job_id)).first()
        return None if row is None else _job(row)

    def set_progress(self, shares: dict[str, float]) -> None:
        """Record the progress of running jobs (it never goes back)."""
        if not shares:
            return
        now = _now()
        with self.engine.begin() as db:
            db.execute(
                sa.update(jobs)
                .where(jobs.c.id == sa.bindparam("job_id"), jobs.c.state == "running",
                       jobs.c.progress < sa.bindparam("share"))
                .values(progress=sa.bindparam("share"), updated_at=now),
                [{"job_id": k, "share": v} for k, v in shares.items()],
            )

    def cancelled_among(self, job_ids: Iterable[str]) -> set[str]:
        """Which of these jobs were cancelled (through any replica)."""
        ids = list(job_ids)
        if not ids:
            return set()
        with self.engine.connect() as db:
            rows = db.execute(
                sa.select(jobs.c.id).where(jobs.c.id.in_(ids), jobs.c.state == "cancelled")
            ).all()
        return {r.id for r in rows}

    def heartbeat(self, job_ids: Iterable[str]) -> None:
        """These jobs are alive (a task of this replica runs each): stamp them. Only those:
        an active row of this replica with no task left (its end could not be stored) must
        go stale, so that it is adopted and run again."""
        ids = list(job_ids)
        if not ids:
            return
        with self.engine.begin() as db:
            db.execute(
                sa.update(jobs)
                .where(jobs.c.id.in_(ids), jobs.c.owner == self.owner,
                       jobs.c.state.in_(ACTIVE_STATES))
                .values(heartbeat=time.time())
            )

    def adopt_orphans(self, stale_s: float) -> list[JobRecord]:
        """Take over the active jobs whose owner gave no sign of life for ``stale_s`` [s]
        (its replica stopped or died): they become this replica's, queued again."""
        cutoff = time.time() - stale_s
        adopted = []
        with self.engine.connect() as db:
            ids = db.execute(
                sa.select(jobs.c.id).where(jobs.c.state.in_(ACTIVE_STATES),
                                           jobs.c.heartbeat < cutoff)
            ).scalars().all()
        for job_id in ids:
            with self.engine.begin() as db:
                # compare-and-set: of two replicas adopting at once, one wins
                n = db.execute(
                    sa.update(jobs)
                    .where(jobs.c.id == job_id, jobs.c.state.in_(ACTIVE_STATES),
                           jobs.c.heartbeat < cutoff)
                    .values(owner=self.owner, state="queued", heartbeat=time.time(),
                            updated_at=_now())
                ).rowcount
                if n == 1:
                    adopted.append(_job(db.execute(
                        sa.select(jobs).where(jobs.c.id == job_id)).one()))
        return adopted

    # ----------------------------------------------------------------- sweeps
    def get_sweep(self, sweep_id: str) -> tuple[SweepRecord, list[JobRecord]] | None:
        with self.engine.connect() as db:
            row = db.execute(sa.select(sweeps).where(sweeps.c.id == sweep_id)).first()
            if row is None:
                return None
            items = db.execute(
                sa.select(jobs).where(jobs.c.sweep_id == sweep_id).order_by(jobs.c.item)
            ).all()
        sweep = SweepRecord(id=row.id, created_at=datetime.fromisoformat(row.created_at),
                            total=row.total, cancelled=bool(row.cancelled))
        return sweep, [_job(r) for r in items]

    def cancel_sweep(self, sweep_id: str) -> bool:
        """Mark the sweep cancelled and cancel its active items; False if unknown."""
        now = _now()
        with self.engine.begin() as db:
            n = db.execute(
                sa.update(sweeps).where(sweeps.c.id == sweep_id).values(cancelled=True)
            ).rowcount
            db.execute(
                sa.update(jobs)
                .where(jobs.c.sweep_id == sweep_id, jobs.c.state.in_(ACTIVE_STATES))
                .values(state="cancelled", updated_at=now)
            )
        return n == 1


def release(store: JobStore, job_ids: Iterable[str]) -> None:
    """Hand these active jobs back (this replica stops): queued, with no sign of life, so
    that the next replica to look adopts them at once."""
    ids = list(job_ids)
    if not ids:
        return
    with store.engine.begin() as db:
        db.execute(
            sa.update(jobs)
            .where(jobs.c.id.in_(ids), jobs.c.state.in_(ACTIVE_STATES),
                   jobs.c.owner == store.owner)
            .values(state="queued", heartbeat=0.0, updated_at=_now())
        )


def new_replica_id() -> str:
    """This service process's id in the job store: host, pid and a random part."""
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"


def open_stores(settings: Settings) -> tuple[DesignStore, JobStore]:
    """The design store and the job store the settings ask for, on one engine (tables
    created if missing).

    ``database_url`` set: that database (PostgreSQL for several replicas; a ``sqlite:///``
    URL works too). Unset: the embedded SQLite file ``db_path``.
    """
    url = settings.database_url or sqlite_url(settings.db_path)
    engine = create_engine(url)
    create_tables(engine)
    return DesignStore(engine), JobStore(engine, new_replica_id())
