"""Jobs and sweeps in SQL (SQLite or PostgreSQL), and designs in PostgreSQL: SQLAlchemy Core.

The embedded default keeps everything in the SQLite file of ``service.store``: designs in
its ``designs`` table (``DesignStore``), jobs and sweeps in two more tables beside it
(:class:`JobStore`). With ``TENTACLE_DATABASE_URL=postgresql://...`` the three tables live in
PostgreSQL (:class:`SqlDesignStore` and :class:`JobStore` on one engine), so several service
replicas share every design, job and sweep.

Job rows change state only by compare-and-set (``UPDATE ... WHERE state IN (...)``): a job
cancelled through one replica cannot be marked succeeded by the replica that runs it, and a
job finishes at most once. A sweep is one row plus one job row per item, written in one
transaction.
"""

from __future__ import annotations

import json
import os
import socket
import time
import uuid
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

import sqlalchemy as sa
from sqlalchemy.dialects import postgresql, sqlite

from service.settings import Settings
from service.store import (
    DesignPage,
    DesignStore,
    StoredDesign,
    decode_cursor,
    encode_cursor,
    request_hash,
)

ACTIVE_STATES = ("queued", "running")
FINAL_STATES = ("succeeded", "failed", "cancelled")

_metadata = sa.MetaData()
# an integer primary key that autoincrements on both: BIGSERIAL in PostgreSQL, the rowid in
# SQLite (which only aliases INTEGER PRIMARY KEY, not BIGINT)
_Seq = sa.BigInteger().with_variant(sa.Integer(), "sqlite")

designs = sa.Table(
    "designs",
    _metadata,
    sa.Column("seq", _Seq, primary_key=True, autoincrement=True),
    sa.Column("id", sa.Text, nullable=False, unique=True),
    sa.Column("created_at", sa.Text, nullable=False),
    sa.Column("request_hash", sa.Text, nullable=False, unique=True),
    sa.Column("request_json", sa.Text, nullable=False),
    sa.Column("response_json", sa.Text, nullable=False),
    sa.Column("status", sa.Text, nullable=False),
    sa.Column("n_segments", sa.Integer, nullable=False),
    sa.Column("shape_rms_x_m", sa.Float),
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


def create_engine(url: str) -> sa.Engine:
    """An engine for ``url`` (``sqlite:///file`` or ``postgresql://...``)."""
    url = engine_url(url)
    if url.startswith("sqlite"):
        engine = sa.create_engine(url, connect_args={"timeout": 30.0})

        @sa.event.listens_for(engine, "connect")
        def _pragmas(dbapi_connection: Any, _record: Any) -> None:
            cur = dbapi_connection.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA synchronous=NORMAL")
            cur.close()

        return engine
    # pre-ping: a replica outlives database restarts; a few pooled connections keep the
    # polling GETs from paying for a connect each
    return sa.create_engine(url, pool_pre_ping=True, pool_size=8, max_overflow=8)


def create_tables(engine: sa.Engine, *, with_designs: bool) -> None:
    """Create the tables that are missing (several replicas may start at once)."""
    tables = [jobs, sweeps] + ([designs] if with_designs else [])
    with engine.begin() as db:
        if engine.dialect.name == "postgresql":
            # CREATE TABLE IF NOT EXISTS races between sessions in PostgreSQL
            db.execute(sa.text("SELECT pg_advisory_xact_lock(7240117)"))
        _metadata.create_all(db, tables=tables, checkfirst=True)


def _now() -> str:
    return datetime.now(UTC).isoformat()


def _insert(engine: sa.Engine, table: sa.Table) -> Any:
    return (postgresql if engine.dialect.name == "postgresql" else sqlite).insert(table)


# --------------------------------------------------------------------------- designs


def _design(row: sa.Row[Any]) -> StoredDesign:
    return StoredDesign(
        id=row.id,
        created_at=datetime.fromisoformat(row.created_at),
        request_hash=row.request_hash,
        response_json=row.response_json,
        status=row.status,
        n_segments=row.n_segments,
        shape_rms_x_m=row.shape_rms_x_m,
    )


class SqlDesignStore:
    """``service.store.DesignStore``'s interface over SQLAlchemy (used for PostgreSQL)."""

    def __init__(self, engine: sa.Engine) -> None:
        self.engine = engine

    def ping(self) -> bool:
        try:
            with self.engine.connect() as db:
                db.execute(sa.select(sa.func.count()).select_from(designs)).scalar_one()
        except sa.exc.SQLAlchemyError:
            return False
        return True

    def get(self, design_id: str) -> StoredDesign | None:
        with self.engine.connect() as db:
            row = db.execute(sa.select(designs).where(designs.c.id == design_id)).first()
        return None if row is None else _design(row)

    def find_by_hash(self, digest: str) -> StoredDesign | None:
        with self.engine.connect() as db:
            row = db.execute(
                sa.select(designs).where(designs.c.request_hash == digest)
            ).first()
        return None if row is None else _design(row)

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
        """As ``DesignStore.put``: one transaction; a stored twin of the request wins.

        A ``provisional`` design (its solve ran out of time) is stored under its id, keyed
        ``sha256/id``, so ``find_by_hash`` never returns it; a later design of the same
        request becomes the answer (and a time-limited design stored as the answer before
        that rule gives way to it).
        """
        digest = request_hash(request_json)
        key = f"{digest}/{design_id}" if provisional else digest
        statement = (
            _insert(self.engine, designs)
            .values(
                id=design_id,
                created_at=created_at.astimezone(UTC).isoformat(),
                request_hash=key,
                request_json=request_json,
                response_json=response_json,
                status=status,
                n_segments=n_segments,
                shape_rms_x_m=shape_rms_x_m,
            )
            .on_conflict_do_nothing(index_elements=["request_hash"])
            .returning(designs.c.id)  # a row back only if this insert wrote one
        )
        with self.engine.begin() as db:
            if not provisional:
                db.execute(
                    sa.update(designs)
                    .where(designs.c.request_hash == digest, designs.c.status == "time_limit")
                    .values(request_hash=designs.c.request_hash + "/" + designs.c.id)
                )
            inserted = db.execute(statement).first() is not None
            row = db.execute(
                sa.select(designs).where(designs.c.request_hash == key)
            ).one()
        return _design(row), inserted

    def request_of(self, design_id: str) -> dict[str, Any] | None:
        with self.engine.connect() as db:
            text = db.execute(
                sa.select(designs.c.request_json).where(designs.c.id == design_id)
            ).scalar_one_or_none()
        return None if text is None else json.loads(text)

    def list(self, *, limit: int, cursor: str | None = None) -> DesignPage:
        before = decode_cursor(cursor) if cursor is not None else None
        query = sa.select(designs).order_by(designs.c.seq.desc()).limit(limit + 1)
        if before is not None:
            query = query.where(designs.c.seq < before)
        with self.engine.connect() as db:
            rows = db.execute(query).all()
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
    engine : the database (``create_engine``).
    owner : this replica's id, written into the jobs it runs (with heartbeats).
    """

    def __init__(self, engine: sa.Engine, owner: str) -> None:
        self.engine = engine
        self.owner = owner

    def ping(self) -> bool:
        try:
            with self.engine.connect() as db:
                db.execute(sa.select(sa.func.count()).select_from(jobs)).scalar_one()
        except sa.exc.SQLAlchemyError:
            return False
        return True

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


def open_stores(settings: Settings) -> tuple[DesignStore | SqlDesignStore, JobStore]:
    """The design store and the job store the settings ask for (tables created if missing).

    ``database_url`` set: both in that database (PostgreSQL for several replicas; a
    ``sqlite:///`` URL works too). Unset: the embedded SQLite file ``db_path``.
    """
    owner = new_replica_id()
    if settings.database_url:
        engine = create_engine(settings.database_url)
        create_tables(engine, with_designs=True)
        return SqlDesignStore(engine), JobStore(engine, owner)
    store = DesignStore(settings.db_path)
    engine = create_engine(f"sqlite:///{settings.db_path}")
    create_tables(engine, with_designs=False)
    return store, JobStore(engine, owner)
