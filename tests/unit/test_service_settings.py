"""Settings: documented defaults, TENTACLE_* environment variables, bounds."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from pydantic import ValidationError

from service import Settings


def test_defaults(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in list(os.environ):
        if name.startswith("TENTACLE_"):
            monkeypatch.delenv(name)
    s = Settings()
    assert (s.host, s.port) == ("127.0.0.1", 8000)
    assert s.db_path == Path("tentacle-designs.sqlite3")
    assert s.workers == (os.cpu_count() or 1)
    assert s.max_body_bytes == 1024 * 1024
    assert (s.max_segments, s.max_obstacles, s.max_path_points) == (64, 256, 10_000)
    assert s.start_method == "forkserver"
    assert s.capacity == s.workers + s.max_queue


def test_environment_variables_are_read_with_the_prefix(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setenv("TENTACLE_DB_PATH", str(tmp_path / "x.sqlite3"))
    monkeypatch.setenv("TENTACLE_WORKERS", "3")
    monkeypatch.setenv("TENTACLE_MAX_TIME_LIMIT_S", "2.5")
    monkeypatch.setenv("TENTACLE_START_METHOD", "forkserver")
    s = Settings()
    assert s.db_path == tmp_path / "x.sqlite3" and s.workers == 3
    assert s.max_time_limit_s == 2.5 and s.start_method == "forkserver"
    assert Settings(workers=1).workers == 1  # arguments win over the environment


@pytest.mark.parametrize(
    "bad",
    [{"workers": 0}, {"max_segments": 65}, {"max_obstacles": 257}, {"start_method": "fork"},
     {"max_time_limit_s": 0}, {"port": 70000}],
)
def test_out_of_range_settings_are_refused(bad: dict[str, object]) -> None:
    with pytest.raises(ValidationError):
        Settings(**bad)  # type: ignore[arg-type]
