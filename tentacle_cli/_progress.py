"""A progress indication on stderr while a long call runs."""

from __future__ import annotations

import sys
import threading
import time
from types import TracebackType
from typing import TextIO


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
