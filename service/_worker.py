"""What runs inside a worker process: the solves, and nothing of the web stack's state.

Exceptions cross the process boundary by pickling, which keeps only ``args``: a solvers
ProblemError would arrive without its ``location``. So an invalid problem comes back as a
``Refused`` value instead, and the route re-raises it with its location intact.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from service.convert import SimulationJob, simulation_source_warnings
from solvers.design import design, simulate_design
from solvers.errors import OutOfTime, ProblemError, SubproblemSolveError
from solvers.problem import DesignOptions, DesignProblem
from solvers.result import DesignResult, Metrics, Shape
from solvers.robustness import (
    RobustnessReport,
    Tolerances,
    design_robustness,
    robust_design,
    robustness_report,
)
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


# [s] budget of a simulation's robustness report (a simulation has no time limit of its own;
# the pool's overrun limit, max_time_limit_s plus the grace, stays above it by default)
SIMULATION_REPORT_BUDGET_S = 60.0

# what the numerical core may raise on an input it cannot handle, besides ProblemError
_NUMERICAL_FAILURES = (SubproblemSolveError, np.linalg.LinAlgError, FloatingPointError)


@dataclass(frozen=True, slots=True)
class DesignRun:
    """A finished design, with the rod check when one was asked for."""

    result: DesignResult
    rod: RodCheck | None
    rod_error: str | None  # why the rod check could not be made
    robustness: RobustnessReport | None = None
    robustness_error: str | None = None  # why the robustness report could not be made


def rod_check(
    problem: DesignProblem, result: DesignResult, deadline: float | None = None
) -> RodCheck:
    """The design applied to the rod model (``solvers.rod.check_on_rod``), stopped at
    ``deadline`` (a ``time.perf_counter()`` value; OutOfTime)."""
    return check_on_rod(problem, result, deadline=deadline)


def run_design(
    problem: DesignProblem,
    options: DesignOptions,
    validate: bool = False,
    tolerances: Tolerances | None = None,
    *,
    progress: Callable[[float], None] | None = None,
) -> DesignRun | Refused | Crashed:
    """One design run (in a worker process); see ``solvers.design.design``.

    With ``validate`` the design is also applied to the rod model; a rod failure does not
    fail the design, it comes back as ``rod_error``. With ``tolerances`` the robustness
    report of the returned design is computed here too, within a budget of the design's own
    time limit (a failure comes back as ``robustness_error``); with ``tolerances.optimize``
    the design is ``solvers.robustness.robust_design``'s (its reports are part of the design,
    and a failure there fails the run). ``progress`` gets the share done [-].
    """
    report = None
    # the rod check is part of the answer, so it ends within the design's time limit: a
    # design that used all of it is returned unchecked rather than overrun (a 5xx)
    deadline = time.perf_counter() + options.time_limit_s
    try:
        if tolerances is not None and tolerances.optimize:
            # robust design: the reports are part of the design, not an afterthought
            result, report = robust_design(
                problem, options, tolerances, progress=progress,
                time_limit_s=options.time_limit_s,
            )
        else:
            result = design(problem, options, progress=progress)
    except ProblemError as exc:
        return Refused(str(exc), exc.location)
    except _NUMERICAL_FAILURES as exc:
        return Crashed(f"{type(exc).__name__}: {exc}")
    run = DesignRun(result=result, rod=None, rod_error=None, robustness=report)
    if validate:
        try:
            run = replace(run, rod=rod_check(problem, result, deadline))
        except OutOfTime:
            run = replace(run, rod_error=(
                f"not done: the design and its rod check must end within the time limit "
                f"({options.time_limit_s:g} s), and the design left too little of it"))
        except (ProblemError, *_NUMERICAL_FAILURES) as exc:
            run = replace(run, rod_error=str(exc))
    if tolerances is not None and report is None:
        try:
            report = design_robustness(
                problem, result, tolerances, time_limit_s=options.time_limit_s
            )
            run = replace(run, robustness=report)
        except (ProblemError, *_NUMERICAL_FAILURES) as exc:
            run = replace(run, robustness_error=str(exc))
    return run


def run_simulation(
    job: SimulationJob,
) -> (
    tuple[tuple[Shape, ...], Metrics | None, list[str], RobustnessReport | None]
    | Refused
    | Crashed
):
    """The forward insertion (in a worker process): shapes, metrics with a path, warnings,
    and with ``job.tolerances`` the robustness report."""
    try:
        shapes, metrics, warnings = simulate_design(
            job.tentacle,
            job.environment,
            job.magnetization,
            job.fields,
            job.obstacles,
            job.desired,
            source=job.source,
        )
        warnings = [*warnings, *simulation_source_warnings(job, shapes)]
        report = None
        if job.tolerances is not None:
            report = robustness_report(
                job.tentacle,
                job.environment,
                job.magnetization,
                job.fields,
                job.tolerances,
                obstacles=job.obstacles,
                desired=job.desired,
                time_limit_s=SIMULATION_REPORT_BUDGET_S,
            )
    except ProblemError as exc:
        return Refused(str(exc), exc.location)
    except _NUMERICAL_FAILURES as exc:
        return Crashed(f"{type(exc).__name__}: {exc}")
    return shapes, metrics if isinstance(metrics, Metrics) else None, list(warnings), report
