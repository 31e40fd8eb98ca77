"""Typed errors of the numerical core.

`ProblemError` is raised for a physically invalid or malformed problem (bad input);
`SubproblemSolveError` when a convex solver crashes outright. Not converging is never an
exception: it is a `DesignStatus` on the result.
"""

from __future__ import annotations


class ProblemError(ValueError):
    """The problem as given cannot be solved: says what is wrong and where.

    Attributes
    ----------
    location : tuple[str | int, ...]
        Where in the problem the offending value sits, e.g. ``("path", "points_m", 0)``;
        empty when the error concerns the problem as a whole.
    """

    def __init__(self, message: str, location: tuple[str | int, ...] = ()) -> None:
        super().__init__(message)
        self.location = tuple(location)

    def __reduce__(self) -> tuple[type, tuple[str, tuple[str | int, ...]]]:
        # keeps .location across process boundaries (the service solves in worker processes)
        return (type(self), (str(self), self.location))


class OutOfTime(RuntimeError):
    """A forward computation reached the deadline its caller gave it (``deadline``, a
    ``time.perf_counter()`` value) and stopped between two insertion steps: no result."""


class SubproblemSolveError(RuntimeError):
    """A convex subproblem solver crashed (not: returned a non-optimal status)."""
