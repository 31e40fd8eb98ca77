"""Service settings: one object, read from ``TENTACLE_*`` environment variables.

Every setting has a documented default; ``Settings(...)`` keyword arguments override the
environment (tests pass them directly). Limits that the contract (``api_schemas``) already
bounds can only be tightened here, never widened.

Variables (``TENTACLE_`` + the field name in upper case) and defaults:

- ``TENTACLE_HOST`` = ``127.0.0.1``: interface ``tentacle serve`` binds
- ``TENTACLE_PORT`` = ``8000``: TCP port
- ``TENTACLE_DB_PATH`` = ``./tentacle-designs.sqlite3``: SQLite file of stored designs, jobs and
  sweeps (WAL), when ``TENTACLE_DATABASE_URL`` is unset
- ``TENTACLE_WORKERS`` = the CPU count: solver processes
- ``TENTACLE_MAX_QUEUE`` = ``64``: solves that may wait for a worker (503 beyond)
- ``TENTACLE_RETRY_AFTER_S`` = ``5``: ``Retry-After`` [s] on 503
- ``TENTACLE_MAX_TIME_LIMIT_S`` = ``120``: cap on a request's ``solver.time_limit_s`` [s]; a
  request's solver settings after these caps are part of the store's cache key (a design
  solved under another cap is not replayed)
- ``TENTACLE_MAX_STARTS`` = ``64``: cap on ``solver.starts``
- ``TENTACLE_MAX_ITERATIONS`` = ``10000``: cap on ``solver.max_iterations``
- ``TENTACLE_SOLVE_GRACE_S`` = ``60``: overrun [s] past the time limit after which a solve's
  worker is killed (503)
- ``TENTACLE_MAX_BODY_BYTES`` = ``1048576``: request body limit [bytes] (413 above)
- ``TENTACLE_MAX_SEGMENTS`` = ``64``: n_segments limit (at most the contract's 64)
- ``TENTACLE_MAX_LINKS`` = ``512``: n_segments * links_per_segment limit (at most 512); the
  cost of a solve grows with the number of links, not of segments
- ``TENTACLE_MAX_OBSTACLES`` = ``256``: obstacles limit (at most 256)
- ``TENTACLE_MAX_PATH_POINTS`` = ``10000``: path points limit (at most 10000)
- ``TENTACLE_START_METHOD`` = ``forkserver``: worker start method, ``forkserver`` or ``spawn``
- ``TENTACLE_WARM_SEGMENTS`` = ``[2, 3, 4, 5, 6, 7, 8]``: tentacle sizes (JSON list of segment
  counts) whose subproblems every worker builds before ``/readyz`` says ready, so a first
  design of these sizes pays no compilation (about 25 s once per machine, then ~4 s a start)
- ``TENTACLE_LIST_DEFAULT_LIMIT`` = ``20``: page size of ``GET /v1/designs``
- ``TENTACLE_DATABASE_URL`` = unset: ``postgresql://user:password@host/db`` keeps designs,
  jobs and sweeps in PostgreSQL (shared by several replicas; the ``[postgres]`` extra);
  unset, they live in the SQLite file ``TENTACLE_DB_PATH``
- ``TENTACLE_DASK_ADDRESS`` = unset: ``tcp://host:8786`` runs the solves on that Dask
  cluster (the ``[dask]`` extra) instead of the local process pool
- ``TENTACLE_MAX_SWEEP_ITEMS`` = ``1000``: designs one sweep may ask for (422 beyond)
- ``TENTACLE_MAX_ACTIVE_JOBS`` = ``10000``: jobs (sweep items included) that may be queued or
  running in one replica (503 beyond)
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Literal

from fastapi import Depends, Request
from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from api_schemas import MAX_LINKS, MAX_OBSTACLES, MAX_PATH_POINTS, MAX_SEGMENTS


def _cpu_count() -> int:
    return os.cpu_count() or 1


class Settings(BaseSettings):
    """Configuration of one service process (see the module docstring for the variables)."""

    model_config = SettingsConfigDict(env_prefix="TENTACLE_", frozen=True, extra="ignore")

    host: str = "127.0.0.1"
    port: Annotated[int, Field(ge=0, le=65535)] = 8000
    db_path: Path = Path("tentacle-designs.sqlite3")
    workers: Annotated[int, Field(ge=1, le=256)] = Field(default_factory=_cpu_count)
    max_queue: Annotated[int, Field(ge=0)] = 64
    retry_after_s: Annotated[int, Field(ge=1)] = 5
    max_time_limit_s: Annotated[float, Field(gt=0)] = 120.0
    max_starts: Annotated[int, Field(ge=1)] = 64
    max_iterations: Annotated[int, Field(ge=1)] = 10_000
    solve_grace_s: Annotated[float, Field(gt=0)] = 60.0
    max_body_bytes: Annotated[int, Field(ge=1024)] = 1024 * 1024
    max_segments: Annotated[int, Field(ge=1, le=MAX_SEGMENTS)] = MAX_SEGMENTS
    max_links: Annotated[int, Field(ge=1, le=MAX_LINKS)] = MAX_LINKS
    max_obstacles: Annotated[int, Field(ge=0, le=MAX_OBSTACLES)] = MAX_OBSTACLES
    max_path_points: Annotated[int, Field(ge=2, le=MAX_PATH_POINTS)] = MAX_PATH_POINTS
    # forkserver: a worker replaced after a cancel or an overrun is a fork of a server that has
    # imported the numerical core once, so a cancel costs the other solves little CPU
    # (benchmarks/isolation.py: 1.14x against 1.64x with spawn on 2 cores)
    start_method: Literal["spawn", "forkserver"] = "forkserver"
    warm_segments: tuple[Annotated[int, Field(ge=1, le=MAX_SEGMENTS)], ...] = (2, 3, 4, 5, 6, 7, 8)
    list_default_limit: Annotated[int, Field(ge=1, le=100)] = 20
    database_url: str | None = None
    dask_address: str | None = None
    max_sweep_items: Annotated[int, Field(ge=1)] = 1000
    max_active_jobs: Annotated[int, Field(ge=1)] = 10_000

    @property
    def capacity(self) -> int:
        """Solves that may be running or waiting at once; one more gets 503."""
        return self.workers + self.max_queue


def get_settings(request: Request) -> Settings:
    """The settings the running app was created with (``app.state.settings``)."""
    settings: Settings = request.app.state.settings
    return settings


SettingsDep = Annotated[Settings, Depends(get_settings)]
