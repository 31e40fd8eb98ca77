"""A design problem with a coil system (DesignProblem.source, solvers.design's hook).

Truths, measured from outside the design: the returned currents turned into fields by an
independent magpylib model of the same loops (built here from the coils' geometry) give the
field the result claims at every link centre of every shape; every current keeps the
current and power limits; the insertion re-simulated with the returned currents reaches
the claimed shapes; the metrics are those of the claimed shapes. A uniform source is
today's design bit for bit; what is not designed yet is refused with a ProblemError.
"""

from __future__ import annotations

import magpylib as magpy
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from solvers.actuators import builtin
from solvers.design import design
from solvers.errors import ProblemError
from solvers.forward import insert
from solvers.metrics import compute_metrics
from solvers.model import Environment, Tentacle
from solvers.path import desired_from_angles
from solvers.problem import DesignOptions, DesignProblem
from solvers.sources import Coils, LoopCoil, Uniform
from solvers.spatial import SpatialEnvironment

COILS = builtin()["eight_coil"][1]
MAX_FIELD = 0.01  # [T]


def magpylib_field(coils: Coils, currents: np.ndarray, points3: np.ndarray) -> np.ndarray:
    """B (N, 3) [T] of the loops carrying ``currents`` [A], one magpylib Circle per coil of
    turns x I, its axis (local z) turned onto the coil's normal."""
    B = np.zeros((len(points3), 3))
    for coil, current in zip(coils.coils, currents, strict=True):
        assert isinstance(coil, LoopCoil)
        normal = np.asarray(coil.normal, dtype=float)
        rot = Rotation.align_vectors([normal / np.linalg.norm(normal)], [[0.0, 0.0, 1.0]])[0]
        loop = magpy.current.Circle(
            current=coil.turns * float(current),
            diameter=2 * coil.radius_m,
            position=coil.center_m,
            orientation=rot,
        )
        B += np.asarray(loop.getB(points3)).reshape(-1, 3)
    return B


@pytest.fixture(scope="module")
def problem() -> DesignProblem:
    t = Tentacle(n_segments=2)
    desired, t = desired_from_angles(np.radians([4.0, -6.0]), t, Environment())
    return DesignProblem(
        tentacle=t, environment=Environment(), desired=desired, max_field=MAX_FIELD, source=COILS
    )


@pytest.fixture(scope="module")
def result(problem: DesignProblem):
    # through solvers.design.design
    return design(problem, DesignOptions(starts=1, seed=0))


def test_the_claimed_fields_are_the_coils_fields_of_the_returned_currents(problem, result):
    assert result.commands is not None and result.commands.shape == (2, COILS.n_coils)
    for shape, current in zip(result.shapes, result.commands, strict=True):
        centres = 0.5 * (shape.points[:-1] + shape.points[1:])
        truth = magpylib_field(COILS, current, np.column_stack([centres, np.zeros(len(centres))]))
        claimed = shape.field_at_links
        assert claimed is not None and claimed.shape == (len(centres), 2)
        err = np.linalg.norm(claimed - truth[:, :2], axis=1)
        assert np.all(err <= 0.01 * np.linalg.norm(truth[:, :2], axis=1)), shape.step
    # fields: the field at the tip link's centre, step by step
    np.testing.assert_array_equal(result.fields, [s.field_at_links[-1] for s in result.shapes])


def test_every_current_keeps_the_current_and_power_limits(result):
    I = result.commands
    assert np.abs(I).max() <= COILS.max_current_a * (1 + 1e-6)
    R = np.array([c.resistance_ohm for c in COILS.coils])
    assert np.all((I**2 * R).sum(axis=1) <= COILS.max_power_w * (1 + 1e-6))


def test_the_shapes_metrics_and_assessment_are_those_of_the_returned_currents(problem, result):
    again = insert(
        problem.tentacle, problem.environment, result.magnetization, result.commands,
        source=COILS,
    ).shapes
    for claimed, redone in zip(result.shapes, again, strict=True):
        np.testing.assert_allclose(redone.points, claimed.points, atol=1e-5)
        assert redone.stable == claimed.stable
    m = compute_metrics(again, problem.desired, problem.tentacle, 0.0)
    assert result.metrics.shape_rms == pytest.approx(m.shape_rms, rel=1e-6, abs=1e-9)
    assert result.assessment is not None
    assert result.assessment.stable == all(s.stable for s in again)
    assert result.assessment.within_field_limit == bool(
        max(np.linalg.norm(s.field_at_links, axis=1).max() for s in again)
        <= MAX_FIELD * (1 + 1e-6)
    )
    assert any(w.startswith("Designed for the coil system") for w in result.warnings)
    assert result.certificate is None  # the relaxation bounds uniform-field designs only


def test_a_uniform_source_is_todays_design_bit_for_bit(problem):
    from dataclasses import replace

    options = DesignOptions(starts=1, seed=0, reached_shape_phase=False, max_iterations=10)
    today = design(replace(problem, source=None), options)
    uniform = design(replace(problem, source=Uniform()), options)
    np.testing.assert_array_equal(uniform.magnetization, today.magnetization)
    np.testing.assert_array_equal(uniform.fields, today.fields)
    assert uniform.commands is None and today.commands is None


def test_what_is_not_designed_yet_is_refused_with_its_sentence(problem):
    with pytest.raises(ProblemError, match="refine_on_rod") as info:
        design(problem, DesignOptions(starts=1, refine_on_rod=True))
    assert info.value.location == ("solver", "refine_on_rod")
    env3 = SpatialEnvironment()
    t = Tentacle(n_segments=2)
    pts = np.array([[0.0, 0.0, 0.0], [0.0, -0.02, 0.0], [0.0, -0.04, 0.0]])
    from solvers.path import desired_from_points

    desired3, t = desired_from_points(pts, t, env3)
    p3 = DesignProblem(tentacle=t, environment=env3, desired=desired3, source=COILS)
    # a 3-D coil design is designed now (tests/unit/test_command_scp.py), not refused
    r3 = design(p3, DesignOptions(starts=1, seed=0))
    assert r3.commands is not None and r3.commands.shape == (t.n_segments, COILS.n_coils)
    # the path is straight: the coils off hold it exactly
    assert r3.metrics.shape_rms < 1e-9


def test_source_fields_are_checked(problem):
    from dataclasses import replace

    with pytest.raises(ProblemError, match="source must be") as info:
        replace(problem, source="eight_coil")
    assert info.value.location == ("actuation", "source")
    with pytest.raises(ProblemError, match="max_pose_change bounds"):
        replace(problem, max_pose_change=(0.01, 0.1))
    magnets = builtin()["dual_magnet"][1]
    with pytest.raises(ProblemError, match="angle_rad") as info:
        replace(problem, source=magnets, max_pose_change=(0.01, -0.1))
    assert info.value.location == ("actuation", "max_pose_change", "angle_rad")
    ok = replace(problem, source=magnets, max_pose_change=(0.01, 0.1))
    assert ok.max_pose_change == (0.01, 0.1)
