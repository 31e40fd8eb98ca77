"""What runs inside a worker process: the solves, and nothing of the web stack's state.

Exceptions cross the process boundary by pickling, which keeps only ``args``: a solvers
ProblemError would arrive without its ``location``. So an invalid problem comes back as a
``Refused`` value instead, and the route re-raises it with its location intact.
"""

from __future__ import annotations

from dataclasses import dataclass

from service.convert import SimulationJob
from solvers.design import DesignOptions, DesignProblem, design, simulate_design
from solvers.errors import ProblemError, SubproblemSolveError
from solvers.result import DesignResult, Metrics, Shape


@dataclass(frozen=True, slots=True)
class Refused:
    """The solvers rejected the problem: ProblemError's message and location."""

    message: str
    location: tuple[str | int, ...]

    def error(self) -> ProblemError:
        return ProblemError(self.message, self.location)


@dataclass(frozen=True, slots=True)
class Crashed:
    """A convex solver crashed on this problem (SubproblemSolveError): its message."""

    message: str


def run_design(problem: DesignProblem, options: DesignOptions) -> DesignResult | Refused | Crashed:
    """One design run (in a worker process); see ``solvers.design.design``."""
    try:
        return design(problem, options)
    except ProblemError as exc:
        return Refused(str(exc), exc.location)
    except SubproblemSolveError as exc:
        return Crashed(str(exc))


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
    except SubproblemSolveError as exc:
        return Crashed(str(exc))
    return shapes, metrics if isinstance(metrics, Metrics) else None, list(warnings)
