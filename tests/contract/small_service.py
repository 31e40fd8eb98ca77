"""The small in-process service the contract design tests run against (a helper module, not
tests): one worker process, a short queue, one start, at most 4 segments, no warm-up (each
test module's first design compiles what it needs)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from fastapi.testclient import TestClient

from service import Settings, create_app


@contextmanager
def small_client(db_dir: Path, max_time_limit_s: float) -> Iterator[TestClient]:
    """A TestClient of the app with its store in ``db_dir`` and requests' time limits capped
    at ``max_time_limit_s`` [s]."""
    settings = Settings(
        db_path=db_dir / "designs.sqlite3",
        workers=1,
        max_queue=4,
        max_time_limit_s=max_time_limit_s,
        max_starts=1,
        max_iterations=30,
        max_segments=4,
        warm_segments=(),
    )
    with TestClient(create_app(settings)) as c:
        yield c
