"""The rod check ends within its design's time limit (issue 17: a validated design cut short
spent minutes in the rod check and its solve overran into a 5xx)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from service._worker import DesignRun, run_design
from solvers import OutOfTime
from solvers.design import design, tip_driven_design
from solvers.forward import insert
from solvers.model import Environment, Tentacle
from solvers.path import desired_from_points
from solvers.problem import DesignOptions, DesignProblem
from solvers.rod import check_on_rod

SEGMENT = 0.014  # [m]


def problem(n: int = 3) -> DesignProblem:
    s = np.linspace(0.0, n * SEGMENT, 8 * n + 1)
    points = np.stack([0.002 * np.sin(s / (n * SEGMENT) * np.pi), -s], axis=1)
    env = Environment()
    desired, tentacle = desired_from_points(points, Tentacle(n_segments=n), env, n_segments=n)
    return DesignProblem(tentacle=tentacle, environment=env, desired=desired,
                         compare_baseline=False, path=points)


def test_an_insertion_past_its_deadline_stops_with_out_of_time_and_one_within_it_is_unchanged(
) -> None:
    p = problem()
    mu, B = tip_driven_design(p)
    with pytest.raises(OutOfTime):
        insert(p.tentacle, p.environment, mu, B, deadline=time.perf_counter() - 1.0)
    free = insert(p.tentacle, p.environment, mu, B)
    timed = insert(p.tentacle, p.environment, mu, B, deadline=time.perf_counter() + 3600.0)
    for a, b in zip(free.shapes, timed.shapes, strict=True):
        np.testing.assert_array_equal(a.joint_angles, b.joint_angles)


def test_the_rod_check_past_its_deadline_raises_out_of_time() -> None:
    p = problem()
    result = design(p, DesignOptions(starts=1, max_iterations=5))
    with pytest.raises(OutOfTime):
        check_on_rod(p, result, deadline=time.perf_counter() - 1.0)
    assert check_on_rod(p, result, deadline=time.perf_counter() + 3600.0).metrics is not None


def test_a_validated_design_that_used_its_time_limit_comes_back_unchecked_not_late() -> None:
    # a design cut at once by its limit: the rod check has no time left and is not run
    run = run_design(problem(), DesignOptions(starts=1, time_limit_s=1e-3), validate=True)
    assert isinstance(run, DesignRun)
    assert run.rod is None
    assert run.rod_error is not None and "time limit" in run.rod_error
