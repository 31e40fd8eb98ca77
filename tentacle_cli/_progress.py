"""A progress indication on stderr while a long call runs."""

from __future__ import annotations

import sys
import threading
import time
from types import TracebackType
from typing import Any, TextIO


class Progress:
    """Show that ``what`` is running: a spinner with elapsed seconds on a terminal, a start
    and an end line otherwise (logs, pipes, CI). Never writes to stdout.

    >>> with Progress("designing scenario A"):   # doctest: +SKIP
    ...     result = run()
    """

    _FRAMES = "|/-\\"

    def __init__(self, what: str, *, stream: TextIO | None = None, enabled: bool = True,
                 interval_s: float = 0.2) -> None:
        self.what = what
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.interval_s = interval_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = 0.0
        self._tty = self.stream.isatty() if hasattr(self.stream, "isatty") else False

    def __enter__(self) -> Progress:
        self._t0 = time.monotonic()
        if not self.enabled:
            return self
        if self._tty:
            self._thread = threading.Thread(target=self._spin, daemon=True)
            self._thread.start()
        else:
            print(f"{self.what} ...", file=self.stream, flush=True)
        return self

    def _spin(self) -> None:
        frame = 0
        while not self._stop.wait(self.interval_s):
            elapsed = time.monotonic() - self._t0
            print(f"\r{self._FRAMES[frame % 4]} {self.what} ... {elapsed:4.0f} s", end="",
                  file=self.stream, flush=True)
            frame += 1

    @property
    def elapsed_s(self) -> float:
        return time.monotonic() - self._t0

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        if not self.enabled:
            return
        outcome = "failed" if exc_type is not None else "done"
        prefix = "\r\x1b[2K" if self._tty else ""
        print(f"{prefix}{self.what}: {outcome} in {self.elapsed_s:.1f} s", file=self.stream,
              flush=True)


class ProgressBar:
    """A progress bar for work that reports its share done (a job, a sweep): ``rich``'s bar
    on a terminal, a start and an end line otherwise. Never writes to stdout.

    >>> with ProgressBar("designing a.json") as bar:   # doctest: +SKIP
    ...     result = api.wait(job, progress=bar.update)
    """

    def __init__(self, what: str, *, stream: TextIO | None = None, enabled: bool = True,
                 unit: str = "") -> None:
        self.what = what
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.unit = unit
        self._tty = self.stream.isatty() if hasattr(self.stream, "isatty") else False
        self._bar: Any = None
        self._task: Any = None
        self._t0 = 0.0

    def __enter__(self) -> ProgressBar:
        self._t0 = time.monotonic()
        if not self.enabled:
            return self
        if self._tty:
            from rich.console import Console
            from rich.progress import BarColumn, Progress, TaskProgressColumn, TimeElapsedColumn

            self._bar = Progress(
                "{task.description}", BarColumn(), TaskProgressColumn(), TimeElapsedColumn(),
                "{task.fields[detail]}",
                console=Console(file=self.stream), transient=True,
            )
            self._bar.start()
            self._task = self._bar.add_task(self.what, total=1.0, detail="")
        else:
            print(f"{self.what} ...", file=self.stream, flush=True)
        return self

    def update(self, share: float, detail: str = "") -> None:
        """Show ``share`` [-] of the work done (and a short ``detail``, e.g. '3/8 items')."""
        if self._bar is not None:
            self._bar.update(self._task, completed=min(1.0, max(0.0, share)), detail=detail)

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if self._bar is not None:
            self._bar.stop()
        if not self.enabled:
            return
        outcome = "failed" if exc_type is not None else "done"
        print(f"{self.what}: {outcome} in {time.monotonic() - self._t0:.1f} s",
              file=self.stream, flush=True)
