"""service.convert: requests into solvers' types (SI, float64), results onto the wire."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import pytest

from api_schemas import DesignRequest, SimulationRequest, SolverSpec
from service import convert
from service.problems import INVALID_PROBLEM, LIMIT_EXCEEDED, ProblemException
from solvers.errors import ProblemError
from solvers.model import StiffnessRule
from solvers.result import Contact, Shape

PATH = [[0.0, 0.0], [0.001, -0.014], [0.003, -0.028], [0.004, -0.042], [0.004, -0.056]]


def _request(**body: Any) -> DesignRequest:
    return DesignRequest.model_validate_json(json.dumps({"path": {"points_m": PATH}, **body}))


def test_every_tentacle_field_reaches_the_solver_in_si() -> None:
    r = _request(tentacle={
        "n_segments": 2, "segment_length_m": 0.012, "radius_m": 0.0008,
        "links_per_segment": 3, "magnetic_length_m": 0.005, "magnetic_distal": False,
        "plain": {"young_modulus_pa": 50e3, "density_kg_per_m3": 1000},
        "magnetic": {"young_modulus_pa": 90e3, "density_kg_per_m3": 1500, "remanence_t": 0.2},
        "stiffness_rule": "consistent"},
        environment={"gravity_m_per_s2": [0.0, 0.0], "insertion_direction": [1.0, 0.0]})
    t = convert.to_tentacle(r.tentacle)
    assert (t.n_segments, t.segment_length, t.radius, t.links_per_segment) == (2, 0.012, 8e-4, 3)
    assert (t.magnetic_length, t.magnetic_distal, t.remanence) == (0.005, False, 0.2)
    assert (t.plain.young_modulus, t.plain.density) == (50e3, 1000)
    assert (t.magnetic.young_modulus, t.magnetic.density) == (90e3, 1500)
    assert t.stiffness_rule is StiffnessRule.CONSISTENT
    env = convert.to_environment(r.environment)
    assert env.gravity == (0.0, 0.0) and env.insertion_direction == (1.0, 0.0)


def test_problem_takes_its_segment_count_from_the_path() -> None:
    problem = convert.to_problem(_request(), max_segments=64)
    assert problem.tentacle.n_segments == 4  # 56 mm of path, 14 mm segments
    assert problem.desired.joint_angles.dtype == np.float64
    L = problem.tentacle.links_per_segment
    assert problem.desired.points.shape == (4 * L + 1, 2)
    np.testing.assert_allclose(problem.desired.points[0], [0.0, 0.0])
    assert problem.magnetization_mode == "optimize" and problem.fixed_magnetization is None
    assert problem.max_field == 0.02 and problem.compare_baseline


def test_fixed_magnetization_and_actuation_are_passed_on() -> None:
    r = _request(tentacle={"n_segments": 2},
                 magnetization={"mode": "fixed", "vectors_a_m2": [[0.0, -1e-3], [1e-3, 0.0]]},
                 actuation={"max_field_t": 0.03, "max_field_change_t": 0.005},
                 compare_baseline=False,
                 obstacles=[{"center_m": [0.01, -0.02], "radius_m": 0.002}])
    p = convert.to_problem(r, max_segments=64)
    np.testing.assert_array_equal(p.fixed_magnetization, [[0.0, -1e-3], [1e-3, 0.0]])
    assert (p.max_field, p.max_field_change, p.compare_baseline) == (0.03, 0.005, False)
    assert p.obstacles[0].center == (0.01, -0.02) and p.obstacles[0].radius == 0.002


def test_angles_path_sets_the_count_and_must_agree_with_n_segments() -> None:
    r = DesignRequest.model_validate({"path": {"joint_angles_rad": [0.1, 0.05, -0.02]}})
    assert convert.to_problem(r, max_segments=64).tentacle.n_segments == 3
    bad = DesignRequest.model_validate({"path": {"joint_angles_rad": [0.1, 0.05]},
                                        "tentacle": {"n_segments": 3}})
    with pytest.raises(ProblemException) as info:
        convert.to_problem(bad, max_segments=64)
    assert info.value.errors and info.value.errors[0].loc == ["body", "tentacle", "n_segments"]


def test_invalid_problem_keeps_the_solvers_location_under_body() -> None:
    exc = convert.invalid_problem(ProblemError("too short", ("path", "points_m", 3)))
    assert exc.status == 422 and exc.type == INVALID_PROBLEM and exc.detail == "too short"
    assert exc.errors and exc.errors[0].loc == ["body", "path", "points_m", 3]


def test_segment_count_over_the_server_limit() -> None:
    with pytest.raises(ProblemException) as info:
        convert.to_problem(_request(), max_segments=3)
    assert info.value.type == LIMIT_EXCEEDED
    # the path's length asks for the segments: the error points at it, and says how many
    assert info.value.errors and info.value.errors[0].loc == ["body", "path", "points_m"]
    assert "needs at least 4 segments" in str(info.value.detail)


def test_options_are_capped_with_a_warning_each() -> None:
    caps = convert.SolverCaps(max_starts=2, max_iterations=30, max_time_limit_s=1.5)
    spec = SolverSpec(starts=8, seed=3, max_iterations=100, time_limit_s=20.0, backend="osqp")
    options, used, warnings = convert.to_options(spec, caps)
    assert (options.starts, options.max_iterations, options.time_limit_s) == (2, 30, 1.5)
    assert options.seed == 3 and str(options.backend) == "osqp"
    assert (used.starts, used.max_iterations, used.time_limit_s, used.backend) == (
        2, 30, 1.5, "osqp")
    assert len(warnings) == 3
    _, _, none = convert.to_options(
        SolverSpec(starts=1, max_iterations=30, time_limit_s=1.0), caps)
    assert none == []


def test_non_finite_values_become_null_on_the_wire() -> None:
    shape = Shape(step=1, joint_angles=np.array([0.1]),
                  points=np.array([[0.0, 0.0], [0.0014, -0.0139]]), stable=True,
                  min_hessian_eigenvalue=1e-4, snap_through=False)  # min_clearance = inf
    wire = convert.to_shape(shape)
    assert math.isinf(shape.min_clearance) and wire.min_clearance_m is None
    assert json.loads(wire.model_dump_json())["min_clearance_m"] is None
    touching = Shape(step=1, joint_angles=np.array([0.1]), points=shape.points, stable=True,
                     min_hessian_eigenvalue=float("nan"), snap_through=False,
                     min_clearance=-1e-4,
                     contacts=(Contact(obstacle=0, link=1, clearance=-1e-4),))
    wire = convert.to_shape(touching)
    assert wire.min_clearance_m == -1e-4 and wire.min_hessian_eigenvalue is None
    assert wire.contacts[0].model_dump() == {"obstacle": 0, "link": 1, "clearance_m": -1e-4}


def test_magnetization_angles_are_from_the_distal_axis() -> None:
    from solvers.model import Environment

    mu = np.array([[0.0, -1e-3], [1e-3, 0.0]])  # along e_ins = (0, -1); 90 deg CCW of it
    out = convert.to_magnetization(mu, Environment())
    assert [m.segment for m in out] == [1, 2]
    assert out[0].angle_rad == pytest.approx(0.0)
    assert out[1].angle_rad == pytest.approx(math.pi / 2)


def test_simulation_job_axial_magnetization_and_field_rows() -> None:
    r = SimulationRequest.model_validate_json(json.dumps({
        "magnetization": {"mode": "axial"}, "fields_t": [[0.01, 0.0], [0.0, 0.01]],
        "path": {"points_m": PATH}}))
    job = convert.to_simulation(r, max_segments=64)
    assert job.tentacle.n_segments == 2 and job.fields.shape == (2, 2)
    np.testing.assert_allclose(job.magnetization,
                               [[0.0, -job.tentacle.moment_magnitude]] * 2)
    L = job.tentacle.links_per_segment
    assert job.desired is not None and job.desired.joint_angles.shape == (2 * L,)
