"""The SCP design solver on planted problems, the built-in scenarios and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import least_squares

from solvers import (
    DesignOptions,
    DesignProblem,
    DesignStatus,
    Environment,
    Obstacle,
    ProblemError,
    StepModel,
    Tentacle,
    design,
    desired_from_angles,
    desired_from_points,
    list_scenarios,
    load_scenario,
    paper_residual,
    simulate,
)


def _plant(seed: int):
    """A stable exact design for random desired angles, found independently by scipy.

    Desired angles q (|q| <= 14 deg) are drawn first; scipy's trust-region least squares then
    solves the 10 torque equations for the magnetisation angles and fields. Plants whose
    desired shapes are not stable with a margin, or need more than 18 mT, are redrawn.
    """
    rng = np.random.default_rng(seed)
    env = Environment()
    t0 = Tentacle(n_segments=4)
    C = t0.moment_magnitude
    n = 4
    for _ in range(200):
        q = rng.uniform(-0.25, 0.25, n)
        desired, t = desired_from_angles(q, t0, env)

        def unpack(z):
            a = np.concatenate([[0.0], z[: n - 1]])
            return C * np.stack([np.sin(a), -np.cos(a)], 1), z[n - 1 :].reshape(n, 2) * 0.01

        def res(z, d=desired, t=t):
            mu, B = unpack(z)
            return paper_residual(t, env, d, mu, B) / t.reference_stiffness

        z0 = np.concatenate([rng.uniform(-np.pi, np.pi, n - 1), rng.normal(size=2 * n) * 0.8])
        sol = least_squares(res, z0, method="trf", xtol=1e-15, ftol=1e-15, gtol=1e-15)
        mu, B = unpack(sol.x)
        if np.linalg.norm(res(sol.x)) > 1e-11 or np.linalg.norm(B, axis=1).max() > 0.018:
            continue
        lam = [
            np.linalg.eigvalsh(StepModel(t, env, k).hessian(desired.at_step(k, 1), mu, B[k - 1]))[0]
            for k in range(1, n + 1)
        ]
        if min(lam) > 0.2 * t.reference_stiffness:
            return t, env, desired
    raise AssertionError("no stable plant found")  # pragma: no cover


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_planted_problems_are_solved_exactly_with_stable_shapes(seed: int) -> None:
    t, env, desired = _plant(seed)
    res = design(
        DesignProblem(tentacle=t, environment=env, desired=desired),
        DesignOptions(starts=8, time_limit_s=120),
    )
    assert res.status is DesignStatus.CONVERGED
    assert res.metrics.residual_relative < 1e-9
    assert all(s.stable and not s.snap_through for s in res.shapes)
    assert res.metrics.shape_rms < 1e-9
    # the returned design obeys the fabrication and actuation constraints exactly
    np.testing.assert_allclose(
        np.linalg.norm(res.magnetization, axis=1), t.moment_magnitude, rtol=1e-12
    )
    assert np.linalg.norm(res.fields, axis=1).max() <= 0.02 * (1 + 1e-9)
    # and its shapes are what an independent forward run reaches
    again = simulate(t, env, res.magnetization, res.fields)
    for a, b in zip(res.shapes, again, strict=True):
        np.testing.assert_allclose(a.points, b.points, atol=1e-12)


def _scenario_problem(name: str) -> DesignProblem:
    sc = load_scenario(name)
    env = Environment()
    desired, t = desired_from_points(
        sc["path"]["points_m"], Tentacle(), env, n_segments=sc["tentacle"]["n_segments"]
    )
    obstacles = tuple(Obstacle(tuple(o["center_m"]), o["radius_m"]) for o in sc["obstacles"])
    return DesignProblem(
        tentacle=t,
        environment=env,
        desired=desired,
        obstacles=obstacles,
        max_field=sc["actuation"]["max_field_t"],
    )


@pytest.fixture(scope="module")
def scenario_results():
    return {
        name: design(_scenario_problem(name), DesignOptions(starts=8, time_limit_s=120))
        for name in list_scenarios()
    }


def test_there_are_the_papers_four_scenarios() -> None:
    assert list_scenarios() == ["A", "B", "C", "D"]
    for name in list_scenarios():
        q = _scenario_problem(name).desired.joint_angles
        assert len(q) == 4
        assert np.all(np.abs(q) <= math.radians(15.0))


@pytest.mark.parametrize("name", ["A", "B", "C", "D"])
def test_scenario_designs_follow_the_path_stably_and_clear_of_obstacles(
    scenario_results, name: str
) -> None:
    res = scenario_results[name]
    assert res.metrics.shape_rms < 0.05e-3
    for s in res.shapes:
        assert s.stable and not s.snap_through
        assert s.min_clearance > 0.0 and not s.contacts


def test_tip_driven_baseline_is_worse_than_shape_forming_on_A(scenario_results) -> None:
    res = scenario_results["A"]
    assert res.baseline is not None
    assert res.baseline.metrics.shape_rms_x > 5 * res.metrics.shape_rms_x
    assert res.shape_error_reduction is not None and res.shape_error_reduction > 0.48
    # as in the paper's Fig. 2, the tip-driven catheter touches an obstacle
    assert any(s.contacts for s in res.baseline.shapes)
    # the baseline really is tip-driven: every moment along its distal axis
    C = Tentacle().moment_magnitude
    np.testing.assert_allclose(
        res.baseline.magnetization, np.tile([0.0, -C], (4, 1)), atol=1e-12 * C
    )


def test_returned_design_is_never_worse_than_the_baseline(scenario_results) -> None:
    for res in scenario_results.values():
        assert res.baseline is not None
        assert res.metrics.shape_rms <= res.baseline.metrics.shape_rms + 1e-15


def test_axial_mode_returns_the_baseline_itself() -> None:
    p = _scenario_problem("B")
    res = design(
        DesignProblem(
            tentacle=p.tentacle,
            environment=p.environment,
            desired=p.desired,
            magnetization_mode="axial",
        ),
        DesignOptions(starts=1),
    )
    C = p.tentacle.moment_magnitude
    np.testing.assert_allclose(res.magnetization, np.tile([0.0, -C], (4, 1)), atol=1e-12 * C)
    assert res.selected == "tip-driven"


def test_time_limit_is_a_status_with_the_best_design_so_far() -> None:
    p = _scenario_problem("A")
    res = design(p, DesignOptions(starts=8, time_limit_s=0.05))
    assert res.status is DesignStatus.TIME_LIMIT
    assert len(res.shapes) == 4
    assert np.all(np.isfinite(res.fields))


def test_osqp_backend_solves_a_planted_problem() -> None:
    t, env, desired = _plant(0)
    res = design(
        DesignProblem(tentacle=t, environment=env, desired=desired),
        DesignOptions(starts=8, backend="osqp", time_limit_s=120),
    )
    assert res.metrics.shape_rms < 1e-6
    assert all(s.stable for s in res.shapes)


def test_field_change_bound_is_respected() -> None:
    p = _scenario_problem("C")
    lim = 0.002
    res = design(
        DesignProblem(
            tentacle=p.tentacle, environment=p.environment, desired=p.desired, max_field_change=lim
        ),
        DesignOptions(starts=2),
    )
    assert np.linalg.norm(np.diff(res.fields, axis=0), axis=1).max() <= lim * (1 + 1e-6)


@pytest.mark.parametrize(
    ("kwargs", "where"),
    [
        ({"max_field": 100.0}, ("actuation", "max_field_t")),
        ({"max_field": -0.01}, ("actuation", "max_field_t")),
        ({"max_field_change": 0.0}, ("actuation", "max_field_change_t")),
        ({"magnetization_mode": "fixed"}, ("magnetization", "vectors_a_m2")),
        (
            {"magnetization_mode": "fixed", "fixed_magnetization": np.zeros((3, 2))},
            ("magnetization", "vectors_a_m2"),
        ),
    ],
)
def test_invalid_problems_raise_problem_error_with_location(kwargs, where) -> None:
    p = _scenario_problem("D")
    with pytest.raises(ProblemError) as info:
        DesignProblem(tentacle=p.tentacle, environment=p.environment, desired=p.desired, **kwargs)
    assert info.value.location == where


def test_fixed_magnetisation_keeps_its_magnitudes_and_only_fields_move() -> None:
    p = _scenario_problem("B")
    C = p.tentacle.moment_magnitude
    rng = np.random.default_rng(7)
    ang = rng.uniform(-np.pi, np.pi, 4)
    mags = np.array([0.5, 0.8, 1.0, 0.3]) * C
    fixed = mags[:, None] * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    res = design(
        DesignProblem(
            tentacle=p.tentacle,
            environment=p.environment,
            desired=p.desired,
            magnetization_mode="fixed",
            fixed_magnetization=fixed,
        ),
        DesignOptions(starts=1),
    )
    np.testing.assert_allclose(res.magnetization, fixed, rtol=1e-12, atol=1e-15 * C)
    again = simulate(p.tentacle, p.environment, fixed, res.fields)
    for a, b in zip(res.shapes, again, strict=True):
        np.testing.assert_allclose(a.points, b.points, atol=1e-12)


def test_refine_on_rod_option_returns_rod_predicted_shapes_that_hold() -> None:
    from solvers.model import StiffnessRule
    from solvers.problem import ROD_RESOLUTION, at_resolution

    p = _scenario_problem("B")
    res = design(p, DesignOptions(starts=2, refine_on_rod=True, time_limit_s=120))
    assert res.predicted_by == "rod" and res.optimized_on == "rod"
    assert res.metrics.shape_rms < 0.25e-3  # the path is followed on the rod itself
    # the reported shapes are what the rod reaches with the returned design
    rod = at_resolution(p, ROD_RESOLUTION, StiffnessRule.CONSISTENT)
    again = simulate(rod.tentacle, rod.environment, res.magnetization, res.fields)
    for a, b in zip(res.shapes, again, strict=True):
        assert a.joint_angles.shape == (a.step * ROD_RESOLUTION,)
        np.testing.assert_allclose(a.points, b.points, atol=1e-12)
