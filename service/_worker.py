"""What runs inside a worker process: the solves, and nothing of the web stack's state.

Exceptions cross the process boundary by pickling, which keeps only ``args``: a solvers
ProblemError would arrive without its ``location``. So an invalid problem comes back as a
``Refused`` value instead, and the route re-raises it with its location intact.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from service.convert import SimulationJob
from solvers.design import design, simulate_design
from solvers.errors import ProblemError, SubproblemSolveError
from solvers.problem import DesignOptions, DesignProblem
from solvers.result import DesignResult, Metrics, Shape
from solvers.rod import RodCheck, check_on_rod


@dataclass(frozen=True, slots=True)
class Refused:
    """The solvers rejected the problem: ProblemError's message and location."""

    message: str
    location: tuple[str | int, ...]

    def error(self) -> ProblemError:
        return ProblemError(self.message, self.location)


@dataclass(frozen=True, slots=True)
class Crashed:
    """The numerics failed on this problem: a convex solver crashed (SubproblemSolveError)
    or a linear-algebra routine did not converge (LinAlgError). Deterministic for the input,
    so it is the input's answer (422), not a server fault."""

    message: str


# what the numerical core may raise on an input it cannot handle, besides ProblemError
_NUMERICAL_FAILURES = (SubproblemSolveError, np.linalg.LinAlgError, FloatingPointError)


@dataclass(frozen=True, slots=True)
class DesignRun:
    """A finished design, with the rod check when one was asked for."""

    result: DesignResult
    rod: RodCheck | None
    rod_error: str | None  # why the rod check could not be made


def rod_check(problem: DesignProblem, result: DesignResult) -> RodCheck:
    """The design applied to the rod model (``solvers.rod.check_on_rod``)."""
    return check_on_rod(problem, result)


def run_design(
    problem: DesignProblem,
    options: DesignOptions,
    validate: bool = False,
    *,
    progress: Callable[[float], None] | None = None,
) -> DesignRun | Refused | Crashed:
    """One design run (in a worker process); see ``solvers.design.design``.

    With ``validate`` the design is also applied to the rod model; a rod failure does not
    fail the design, it comes back as ``rod_error``. ``progress`` gets the share done [-].
    """
    try:
        result = design(problem, options, progress=progress)
    except ProblemError as exc:
        return Refused(str(exc), exc.location)
    except _NUMERICAL_FAILURES as exc:
        return Crashed(f"{type(exc).__name__}: {exc}")
    if not validate:
        return DesignRun(result=result, rod=None, rod_error=None)
    try:
        return DesignRun(result=result, rod=rod_check(problem, result), rod_error=None)
    except (ProblemError, *_NUMERICAL_FAILURES) as exc:
        return DesignRun(result=result, rod=None, rod_error=str(exc))


def run_simulation(
    job: SimulationJob,
) -> tuple[tuple[Shape, ...], Metrics | None, list[str]] | Refused | Crashed:
    """The forward insertion (in a worker process): shapes, metrics with a path, warnings."""
    try:
        shapes, metrics, warnings = simulate_design(
            job.tentacle,
            job.environment,
            job.magnetization,
            job.fields,
            job.obstacles,
            job.desired,
        )
    except ProblemError as exc:
        return Refused(str(exc), exc.location)
    except _NUMERICAL_FAILURES as exc:
        return Crashed(f"{type(exc).__name__}: {exc}")
    return shapes, metrics if isinstance(metrics, Metrics) else None, list(warnings)
