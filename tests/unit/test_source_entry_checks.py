"""The library's rod check, robustness report and robust design apply a design's fields as
uniform fields: with coils or magnets as the problem's source they would answer another
problem than the one posed. They refuse it with a ProblemError at ``actuation.source``, as
the service's 422 does; the uniform source (today's problem) stays accepted."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from solvers.actuators import builtin
from solvers.design import design
from solvers.errors import ProblemError
from solvers.model import Environment, Tentacle
from solvers.path import desired_from_angles
from solvers.problem import DesignOptions, DesignProblem
from solvers.robustness import Tolerances, design_robustness, robust_design
from solvers.rod import check_on_rod
from solvers.sources import Uniform


@pytest.fixture(scope="module")
def designed() -> tuple[DesignProblem, object]:
    t = Tentacle(n_segments=2)
    desired, t = desired_from_angles(np.radians([4.0, -6.0]), t, Environment())
    problem = DesignProblem(tentacle=t, environment=Environment(), desired=desired)
    return problem, design(problem, DesignOptions(starts=1, max_iterations=5))


@pytest.mark.parametrize("name", ["eight_coil", "dual_magnet"])
def test_a_non_uniform_source_is_refused_where_fields_are_applied_as_uniform(
    designed, name: str
) -> None:
    problem, result = designed
    sourced = replace(problem, source=builtin()[name][1])
    calls = [
        ("rod check", lambda: check_on_rod(sourced, result, 4)),
        ("robustness report", lambda: design_robustness(sourced, result, Tolerances(samples=2))),
        ("robust design", lambda: robust_design(sourced, DesignOptions(starts=1),
                                                Tolerances(samples=2))),
    ]
    for what, call in calls:
        with pytest.raises(ProblemError, match="field source other than the uniform") as info:
            call()
        assert info.value.location == ("actuation", "source"), what
        assert type(sourced.source).__name__ in str(info.value), what


def test_the_uniform_source_is_today_s_problem_and_accepted(designed) -> None:
    problem, result = designed
    uniform = replace(problem, source=Uniform())
    rod = check_on_rod(uniform, result, 4)
    assert rod.metrics.shape_rms == check_on_rod(problem, result, 4).metrics.shape_rms
    report = design_robustness(uniform, result, Tolerances(samples=2))
    assert report.samples == 2
