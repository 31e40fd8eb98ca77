"""The SCP design solver on planted problems, the built-in scenarios and bad input."""

from __future__ import annotations

import functools
import math
from dataclasses import replace

import numpy as np
import pytest
from exact_designs import exact_torque_designs  # tests/unit/: scipy's exact designs
from scipy.optimize import minimize

from solvers import (
    DesignOptions,
    DesignProblem,
    DesignStatus,
    Environment,
    Obstacle,
    ProblemError,
    StepModel,
    StiffnessRule,
    Tentacle,
    Wall,
    design,
    desired_from_points,
    list_scenarios,
    load_scenario,
    paper_residual,
    simulate,
)
from solvers.design import disk_least_squares, tip_driven_design
from solvers.path import obstacle_clearances
from solvers.residuals import CLEARANCE_BUFFER


def _plant(seed: int):
    """A stable exact design for random desired angles, found independently by scipy.

    Desired angles q (|q| <= 14 deg) are drawn first; scipy's trust-region least squares then
    solves the 10 torque equations for the magnetisation angles and fields. Plants whose
    desired shapes are not stable with a margin, or need more than 18 mT, are redrawn.
    """
    env = Environment()
    n = 4
    for t, desired, mu, B in exact_torque_designs(
        seed, Tentacle(n_segments=n), env, n_angles=n, spread=0.25, max_field=0.018, tries=200
    ):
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


def _scenario_problem(name: str, tentacle: Tentacle | None = None) -> DesignProblem:
    """A built-in scenario on the paper's one link per segment (or ``tentacle``)."""
    sc = load_scenario(name)
    env = Environment()
    desired, t = desired_from_points(
        sc["path"]["points_m"], tentacle or Tentacle(), env,
        n_segments=sc["tentacle"]["n_segments"],
    )
    obstacles = tuple(
        Wall(np.array(o["polyline_m"])) if "polyline_m" in o
        else Obstacle(tuple(o["center_m"]), o["radius_m"])
        for o in sc["obstacles"]
    )
    return DesignProblem(
        tentacle=t,
        environment=env,
        desired=desired,
        obstacles=obstacles,
        max_field=sc["actuation"]["max_field_t"],
    )


PAPER_SCENARIOS = ["A", "B", "C", "D"]


@pytest.fixture(scope="module")
def scenario_results():
    return {
        name: design(_scenario_problem(name), DesignOptions(starts=8, time_limit_s=120))
        for name in PAPER_SCENARIOS
    }


def test_there_are_the_papers_four_scenarios_and_a_lumen() -> None:
    assert list_scenarios() == [*PAPER_SCENARIOS, "E"]
    for name in PAPER_SCENARIOS:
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
    # the baseline really is tip-driven: every moment along its distal axis
    C = Tentacle().moment_magnitude
    np.testing.assert_allclose(
        res.baseline.magnetization, np.tile([0.0, -C], (4, 1)), atol=1e-12 * C
    )


def test_returned_design_is_never_worse_than_the_baseline(scenario_results) -> None:
    for res in scenario_results.values():
        assert res.baseline is not None
        assert res.metrics.shape_rms <= res.baseline.metrics.shape_rms + 1e-15


@functools.cache
def _default_model_design(name: str, backend: str = "clarabel"):
    """(problem, design) of a scenario on the service's default model (two links per
    segment, consistent springs) with the scenario's own starts: the lumen test and the OSQP
    comparison judge the same Clarabel design of E, designed once."""
    p = _scenario_problem(name, Tentacle(links_per_segment=2,
                                         stiffness_rule=StiffnessRule.CONSISTENT))
    starts = load_scenario(name)["solver"]["starts"]
    return p, design(p, DesignOptions(starts=starts, backend=backend, time_limit_s=120))


def test_in_the_lumen_the_design_clears_the_walls_where_the_obstacle_blind_optimum_touches():
    """Scenario E: walls 0.35-0.9 mm from the tentacle's desired surface, 12 mT, the
    service's default model (two links per segment, consistent springs)."""
    p, ours = _default_model_design("E")
    walls = p.obstacles
    assert all(isinstance(w, Wall) for w in walls) and len(walls) == 2
    desired_gap = obstacle_clearances(p.desired.points, p.tentacle.radius, walls).min()
    assert desired_gap > 0.3e-3  # the path itself is well clear

    def reached(res):
        return simulate(p.tentacle, p.environment, res.magnetization, res.fields, walls)

    assert load_scenario("E")["solver"]["starts"] == 4
    blind = design(replace(p, obstacles=()), DesignOptions(starts=4, time_limit_s=120))
    assert min(s.min_clearance for s in reached(blind)) < 0.0  # it overlaps a wall

    shapes = reached(ours)
    assert all(s.stable and not s.snap_through and not s.contacts for s in shapes)
    assert min(s.min_clearance for s in shapes) > 0.0
    assert np.linalg.norm(ours.fields, axis=1).max() <= p.max_field * (1 + 1e-9)
    assert ours.assessment.admissible and ours.metrics.shape_rms < 0.5e-3
    # the tip-driven catheter, fields optimised for its reached shape, touches a wall
    assert ours.baseline is not None and any(s.contacts for s in ours.baseline.shapes)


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
    assert res.selected.startswith("tip-driven")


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


@pytest.mark.parametrize("name", ["A", "B", "C", "D", "E"])
def test_osqp_designs_the_built_in_scenarios_within_twice_clarabels_error(name: str) -> None:
    """On the service's default model (two links per segment, consistent springs).

    OSQP's design must be a converged one that keeps most of the engine's clearance buffer
    at every step: scenario E's lumen binds its clearance rows, where OSQP alone stopped at
    its iteration cap and the run ended ``subproblem_failed`` on a design a few micrometres
    from (or inside) obstacle 1, depending on the machine (issue 17); the Clarabel fallback
    of capped subproblems is what makes it converge onto the buffer.
    """
    p, clarabel = _default_model_design(name)
    by = {"clarabel": clarabel, "osqp": _default_model_design(name, "osqp")[1]}
    for b, res in by.items():  # re-simulated: what the returned inputs really do
        shapes = simulate(p.tentacle, p.environment, res.magnetization, res.fields, p.obstacles)
        assert all(s.stable and not s.snap_through and not s.contacts for s in shapes)
        if b == "osqp" and p.obstacles:
            clear = min(s.min_clearance for s in shapes)
            assert clear >= p.min_clearance + 0.5 * CLEARANCE_BUFFER, (name, clear)
    assert by["osqp"].status is DesignStatus.CONVERGED, by["osqp"].outcome
    assert by["osqp"].metrics.shape_rms <= 2.0 * by["clarabel"].metrics.shape_rms + 1e-6


@pytest.mark.parametrize("rank", [1, 2])
def test_disk_least_squares_is_the_constrained_minimum_of_least_norm(rank: int) -> None:
    """Against a dense polar grid of the disk; a rank-one A (one torque equation for two field
    components) leaves a line of minimisers, of which the shortest is returned."""
    rng = np.random.default_rng(rank)
    r_grid = np.sqrt(np.linspace(0.0, 1.0, 400))
    a_grid = np.linspace(0.0, 2 * np.pi, 720, endpoint=False)
    grid = (r_grid[:, None, None] * np.stack([np.cos(a_grid), np.sin(a_grid)], -1)[None]
            ).reshape(-1, 2)
    for _ in range(20):
        m = int(rng.integers(1, 4))
        A = rng.normal(size=(m, 2)) if rank == 2 and m > 1 else np.outer(
            rng.normal(size=m), rng.normal(size=2))
        r0 = rng.normal(size=m) * rng.choice([0.1, 1.0, 10.0])
        radius = float(rng.uniform(0.2, 2.0))
        B = disk_least_squares(A, r0, radius)
        assert np.linalg.norm(B) <= radius * (1 + 1e-9)
        best = np.min(np.linalg.norm(r0 + (radius * grid) @ A.T, axis=1))
        step = radius * 2 * np.pi / 720 + radius / 400
        assert np.linalg.norm(r0 + A @ B) <= best + 1e-12
        assert np.linalg.norm(r0 + A @ B) >= best - np.linalg.norm(A, 2) * step
        if rank == 1 and np.linalg.norm(B) < radius * (1 - 1e-9):
            null = np.array([-A[0, 1], A[0, 0]]) if np.any(A[0]) else np.array([-A[1, 1], A[1, 0]])
            assert abs(B @ null) <= 1e-9 * np.linalg.norm(null) * max(np.linalg.norm(B), 1e-30)


@pytest.mark.parametrize("name", ["A", "D"])
def test_tip_driven_fields_are_the_least_squares_fit_at_the_desired_shapes(name: str) -> None:
    """Axial magnets; no field within the limit gives a smaller torque residual at the desired
    shapes (scipy's SLSQP from ours, from zero and from random fields cannot improve on it)."""
    p = _scenario_problem(name, Tentacle(links_per_segment=2,
                                         stiffness_rule=StiffnessRule.CONSISTENT))
    mu, B = tip_driven_design(p)
    C = p.tentacle.moment_magnitude
    np.testing.assert_allclose(mu, np.tile(C * p.environment.e_ins, (p.tentacle.n_segments, 1)))
    assert np.all(np.linalg.norm(B, axis=1) <= p.max_field * (1 + 1e-9))
    k_ref = p.tentacle.reference_stiffness

    def f(z: np.ndarray) -> float:
        r = paper_residual(p.tentacle, p.environment, p.desired, mu,
                           z.reshape(-1, 2) * p.max_field) / k_ref
        return float(r @ r)

    n = p.tentacle.n_segments
    disk = {"type": "ineq", "fun": lambda z: 1.0 - np.sum(z.reshape(-1, 2) ** 2, axis=1)}
    ours = f(B.ravel() / p.max_field)
    rng = np.random.default_rng(0)
    for z0 in (B.ravel() / p.max_field, np.zeros(2 * n), rng.uniform(-0.7, 0.7, 2 * n)):
        best = minimize(f, z0, method="SLSQP", constraints=[disk],
                        options={"ftol": 1e-14, "maxiter": 500})
        assert ours <= best.fun * (1 + 1e-6) + 1e-12


def test_tip_driven_fields_keep_the_field_change_bound() -> None:
    p = replace(_scenario_problem("C"), max_field_change=0.002)
    _, B = tip_driven_design(p)
    assert np.linalg.norm(np.diff(B, axis=0), axis=1).max() <= 0.002 * (1 + 1e-9)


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
