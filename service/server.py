"""Run the service under uvicorn: ``service.run(...)``, used by ``tentacle serve``."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import uvicorn

from service.app import create_app
from service.settings import Settings


def run(
    host: str | None = None,
    port: int | None = None,
    db: str | Path | None = None,
    workers: int | None = None,
    *,
    log_level: str = "info",
    **overrides: Any,
) -> None:
    """Serve the API until interrupted (blocks).

    Parameters
    ----------
    host, port : where to listen; default ``TENTACLE_HOST``/``TENTACLE_PORT`` or
        127.0.0.1:8000.
    db : SQLite file of stored designs; default ``TENTACLE_DB_PATH`` or
        ``./tentacle-designs.sqlite3``.
    workers : solver processes; default ``TENTACLE_WORKERS`` or the CPU count.
    overrides : any other Settings field (``max_queue=8``, ``max_time_limit_s=30``, ...).

    One uvicorn process serves the API; the parallelism is the solver pool inside it.
    """
    given = {"host": host, "port": port, "db_path": db, "workers": workers, **overrides}
    settings = Settings(**{k: v for k, v in given.items() if v is not None})
    uvicorn.run(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_level=log_level,
        # one process: it owns the SQLite writer and the solver pool
        workers=None,
    )


cli_serve = serve = run  # the names the CLI and the issue use


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m service [--host H] [--port P] [--db PATH] [--workers N]``."""
    parser = argparse.ArgumentParser(prog="python -m service", description=run.__doc__)
    parser.add_argument("--host", help="interface to bind (default 127.0.0.1)")
    parser.add_argument("--port", type=int, help="TCP port (default 8000)")
    parser.add_argument("--db", help="SQLite file of stored designs")
    parser.add_argument("--workers", type=int, help="solver processes (default: CPU count)")
    parser.add_argument("--log-level", default="info")
    args = parser.parse_args(argv)
    run(args.host, args.port, args.db, args.workers, log_level=args.log_level)
