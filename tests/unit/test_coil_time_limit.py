"""A coil design keeps its time limit, and says so when the limit cut it (solvers/commands.py).

Truths: the wall clock (a generous margin: this is a behaviour, not a benchmark); the
returned shapes are the forward insertion of the returned magnetisation and currents in the
coils' field (forward.insert, run here again). A passed deadline leaving exactly the first
start, assessed: tests/unit/test_command_scp.py.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from solvers.actuators import builtin
from solvers.design import design
from solvers.forward import insert
from solvers.metrics import compute_metrics
from solvers.model import Environment, Tentacle
from solvers.path import desired_from_angles
from solvers.problem import DesignOptions, DesignProblem
from solvers.result import DesignStatus

COILS = builtin()["eight_coil"][1]
MAX_FIELD = 0.01  # [T]


def _problem(angles_deg) -> DesignProblem:
    t = Tentacle(n_segments=len(angles_deg))
    desired, t = desired_from_angles(np.radians(angles_deg), t, Environment())
    return DesignProblem(
        tentacle=t, environment=Environment(), desired=desired, max_field=MAX_FIELD, source=COILS
    )


def _assert_shapes_are_the_insertion(problem: DesignProblem, result) -> None:
    again = insert(
        problem.tentacle, problem.environment, result.magnetization, result.commands,
        source=COILS,
    ).shapes
    assert len(again) == len(result.shapes)
    for claimed, redone in zip(result.shapes, again, strict=True):
        np.testing.assert_allclose(claimed.points, redone.points, rtol=0, atol=1e-9)
        np.testing.assert_allclose(claimed.field_at_links, redone.field_at_links, atol=1e-12)
    m = compute_metrics(again, problem.desired, problem.tentacle, 0.0)
    assert result.metrics.shape_rms == pytest.approx(m.shape_rms, rel=1e-9, abs=1e-12)


@pytest.fixture(scope="module")
def two_segments():
    """A two-segment coil design with a limit it keeps well inside: the large-limit test's
    subject, and what warms the compiled code for the tiny-limit test (the same kernels; a
    design of its own three-segment problem cost a whole design more)."""
    problem = _problem([4.0, -6.0])
    return problem, design(problem, DesignOptions(starts=1, seed=0, time_limit_s=300.0))


def test_a_coil_design_with_a_tiny_time_limit_stops_near_it_and_says_time_limit(two_segments):
    problem = _problem([4.0, -6.0, 5.0])
    # well under the ~0.8 s this design takes warm since the compiled field loads (1.0 s no
    # longer stopped it)
    limit = 0.3
    t0 = time.perf_counter()
    result = design(problem, DesignOptions(starts=1, seed=0, time_limit_s=limit))
    wall = time.perf_counter() - t0
    assert wall <= limit + 5.0, wall
    assert result.status is DesignStatus.TIME_LIMIT
    assert not result.success
    assert "coil design stopped at the time limit" in result.message
    assert result.commands is not None and result.commands.shape == (3, COILS.n_coils)
    _assert_shapes_are_the_insertion(problem, result)


def test_a_coil_design_with_a_large_time_limit_says_its_real_status(two_segments):
    problem, result = two_segments
    assert result.solve_time_s < 300.0
    assert result.status is DesignStatus.CONVERGED, result.message
    assert "time limit" not in result.message
    _assert_shapes_are_the_insertion(problem, result)
