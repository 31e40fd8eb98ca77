"""Tests of the rod refinement (solvers/refine.py).

References: central finite differences of the rod residual and of the rod's stability
margin (the implicit-function-theorem Jacobian and the LMI linearisation must match them);
ReachedShapeResidual's row layout; an independent rod evaluation (evaluate_on_rod and the
residual itself) of the input and the returned design; a built-in scenario.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from solvers.design import DesignOptions, DesignProblem, design
from solvers.errors import ProblemError
from solvers.metrics import centres_of, desired_shape_points
from solvers.model import Environment, Material, Tentacle
from solvers.path import Obstacle, desired_from_angles, desired_from_points
from solvers.refine import (
    RodReachedShapeResidual,
    evaluate_on_rod,
    refine_on_rod,
)
from solvers.result import DesignResult
from solvers.rod import RodStepModel, rod_insertion, rod_points_at
from solvers.scenarios import load_scenario
from solvers.scp import Context, ReachedShapeResidual, merit, project

ENV = Environment()
E_FAST = 16  # rod elements per segment where the test is about algebra, not accuracy


def two_segment_context(L: int = 1) -> Context:
    desired, t = desired_from_angles(
        np.radians([8.0, -6.0] if L == 1 else [4.0, 4.0, -3.0, -3.0]),
        Tentacle(links_per_segment=L),
        ENV,
    )
    return Context(
        tentacle=t,
        environment=ENV,
        desired=desired,
        obstacles=(),
        max_field=0.02,
        stability_rank=4,
    )


def design_point(ctx: Context) -> np.ndarray:
    """A strongly loaded, stable two-segment design (scaled x): segment 2 at 50 degrees."""
    a = np.radians([0.0, 50.0])
    e = ctx.environment.e_ins
    mu = ctx.C * np.stack(
        [np.cos(a) * e[0] - np.sin(a) * e[1], np.sin(a) * e[0] + np.cos(a) * e[1]], -1
    )
    B = np.array([[-0.015, 0.012], [0.018, 0.008]])
    return project(ctx.pack(mu, B), ctx.n)


@pytest.mark.parametrize(("L", "tip_weight"), [(1, 0.0), (1, 1.0), (2, 0.5)])
def test_rod_residual_jacobian_matches_finite_differences(L: int, tip_weight: float) -> None:
    ctx = two_segment_context(L)
    res = RodReachedShapeResidual(ctx, elements_per_segment=E_FAST, tip_weight=tip_weight)
    x = design_point(ctx)
    ev = res(x)
    assert ev.lam_min.min() > 0.05  # a stable point: the implicit derivative exists
    eps = 1e-6
    J_fd = np.stack(
        [(res(x + eps * e).r - res(x - eps * e).r) / (2 * eps) for e in np.eye(len(x))], axis=1
    )
    assert np.abs(ev.J).max() > 0.1  # the design variables do move the shape
    np.testing.assert_allclose(ev.J, J_fd, rtol=0, atol=1e-7 * np.abs(J_fd).max())


def test_rod_stability_linearisation_matches_finite_differences_of_the_margin() -> None:
    ctx = two_segment_context()
    res = RodReachedShapeResidual(ctx, elements_per_segment=E_FAST)
    x = design_point(ctx)
    ev = res(x)
    d = np.random.default_rng(0).normal(size=len(x)) * 1e-4
    fd = 0.5 * (res(x + d).lam_min - res(x - d).lam_min)
    for k in range(ctx.n):
        r = ev.M0[k].shape[0]
        assert r == min((k + 1) * ctx.tentacle.links_per_segment, ctx.stability_rank)
        np.testing.assert_allclose(ev.M0[k][0, 0], ev.lam_min[k], rtol=1e-12)
        # first-order change of the softest eigenvalue = its diagonal entry of A d
        lin = (ev.A[k] @ d).reshape(r, r)[0, 0]
        assert abs(fd[k]) > 1e-9
        np.testing.assert_allclose(lin, fd[k], rtol=1e-3)


def test_rod_residual_has_the_reached_shape_layout_and_the_tip_rows_after_it() -> None:
    ctx = two_segment_context()
    x = design_point(ctx)
    rigid = ReachedShapeResidual(ctx)(x)
    plain = RodReachedShapeResidual(ctx, elements_per_segment=E_FAST)(x)
    tipped = RodReachedShapeResidual(ctx, elements_per_segment=E_FAST, tip_weight=2.0)(x)
    assert plain.r.shape == rigid.r.shape
    assert plain.J.shape == rigid.J.shape
    # row for row the same quantity: step-major, link centre j, then (x, y), over l
    t, h = ctx.tentacle, ctx.tentacle.link_length
    sim = RodReachedShapeResidual(ctx, elements_per_segment=E_FAST).simulate(x)
    row = 0
    for k, (s_rod, s_rigid) in enumerate(zip(sim.shapes, rigid.shapes or (), strict=True), 1):
        desired = centres_of(desired_shape_points(ctx.desired, t, k))
        at = rod_points_at(s_rod, t, h * (np.arange(k * t.links_per_segment) + 0.5))
        m = 2 * len(desired)
        np.testing.assert_allclose(plain.r[row : row + m], ((at - desired) / h).ravel(), atol=1e-12)
        np.testing.assert_allclose(
            rigid.r[row : row + m], ((s_rigid.centres - desired) / h).ravel(), atol=1e-12
        )
        row += m
    assert row == len(plain.r)
    np.testing.assert_array_equal(tipped.r[: len(plain.r)], plain.r)
    assert len(tipped.r) == len(plain.r) + 2 * ctx.n
    # the final tip row: tip_weight * (rod tip - desired tip) / link length
    want = 2.0 * (sim.shapes[-1].points[-1] - ctx.desired.points[-1]) / h
    np.testing.assert_allclose(tipped.r[-2:], want, atol=1e-12)


def test_a_snap_through_on_the_way_is_an_infinite_merit_when_rejected() -> None:
    # tip-driven rod, field 5 % beyond the buckling load of two segments anti-parallel to
    # the magnets: the second push-out buckles it (rod.py reports a snap-through), and its
    # end state is a stable bent minimum, which the merit alone cannot tell from a good one
    mat = Material(young_modulus=80e3, density=1200.0)
    t = Tentacle(n_segments=2, magnetic_length=0.014, plain=mat, magnetic=mat)
    env = Environment(gravity=(0.0, 0.0))
    desired, t = desired_from_angles(np.zeros(2), t, env)
    ctx = Context(
        tentacle=t,
        environment=env,
        desired=desired,
        obstacles=(),
        max_field=0.02,
        stability_rank=4,
    )
    m_per_length = t.moment_magnitude / t.magnetic_length
    B = -1.05 * np.pi**2 / 4 * 80e3 * t.second_moment / (m_per_length * (2 * 0.014) ** 2)
    fields = np.tile(B * env.e_ins, (2, 1))
    assert np.linalg.norm(fields[0]) < ctx.max_field
    x = ctx.pack(np.tile(t.moment_magnitude * env.e_ins, (2, 1)), fields)
    res = RodReachedShapeResidual(ctx, elements_per_segment=E_FAST)
    plain = res(x)
    assert [s.snap_through for s in plain.shapes] == [False, True]
    assert np.all(plain.lam_min > 0) and np.isfinite(merit(plain, 0.05, 10.0))
    res.reject_bad_steps = True
    flagged = res(x)
    assert flagged.lam_min[0] == plain.lam_min[0]
    assert flagged.lam_min[1] == -np.inf
    assert merit(flagged, 0.05, 10.0) == np.inf
    np.testing.assert_array_equal(flagged.r, plain.r)


@cache
def two_segment_design() -> tuple[DesignProblem, DesignResult]:
    ctx = two_segment_context()
    problem = DesignProblem(tentacle=ctx.tentacle, environment=ENV, desired=ctx.desired)
    return problem, design(problem, DesignOptions(starts=2, seed=1))


def rod_objective(problem: DesignProblem, mu: np.ndarray, B: np.ndarray, tw: float) -> tuple:
    """(bad steps, merit) computed here, independently of refine_on_rod's bookkeeping."""
    ctx = Context(
        tentacle=problem.tentacle,
        environment=problem.environment,
        desired=problem.desired,
        obstacles=problem.obstacles,
        max_field=problem.max_field,
        stability_rank=4,
    )
    ev = RodReachedShapeResidual(ctx, tip_weight=tw)(ctx.pack(mu, B))
    bad = sum((not s.stable) + s.snap_through + bool(s.contacts) for s in ev.shapes or ())
    return bad, merit(ev, DesignOptions().stability_margin, 10.0)


@pytest.mark.parametrize("tip_weight", [0.0, 1.0])
def test_refine_on_rod_never_returns_a_worse_design_on_the_rod(tip_weight: float) -> None:
    problem, rigid = two_segment_design()
    # a poor input too: the rigid-link design's fields at 60 % (it lands off the path)
    weak = DesignResult(
        **{f: getattr(rigid, f) for f in DesignResult.__dataclass_fields__ if f != "fields"},
        fields=0.6 * rigid.fields,
    )
    for given in (rigid, weak):
        out = refine_on_rod(
            problem, given, max_iterations=6, tip_weight=tip_weight, refine_baseline=False
        )
        before = rod_objective(problem, given.magnetization, given.fields, tip_weight)
        after = rod_objective(problem, out.magnetization, out.fields, tip_weight)
        assert after[0] <= before[0]
        assert after <= before
        rod_in = evaluate_on_rod(problem, given.magnetization, given.fields)
        rod_out = evaluate_on_rod(problem, out.magnetization, out.fields)
        assert out.metrics == rod_out.metrics  # the reported metrics are the rod's
        if tip_weight == 0.0:  # then the merit is the full-shape error itself
            assert rod_out.metrics.shape_rms <= rod_in.metrics.shape_rms
        changed = not np.array_equal(out.magnetization, given.magnetization) or not (
            np.array_equal(out.fields, given.fields)
        )
        assert (out.optimized_on == "rod") == changed
    # refining the refined design again cannot lose what was gained
    again = refine_on_rod(problem, out, max_iterations=3, tip_weight=tip_weight)
    assert rod_objective(problem, again.magnetization, again.fields, tip_weight) <= after


def test_a_fixed_magnetisation_is_kept_and_only_the_fields_move() -> None:
    ctx = two_segment_context()
    C = ctx.C
    mu = np.array([[0.0, -0.5 * C], [0.3 * C, -0.3 * C]])  # off the circle |mu| = C
    problem = DesignProblem(
        tentacle=ctx.tentacle,
        environment=ENV,
        desired=ctx.desired,
        magnetization_mode="fixed",
        fixed_magnetization=mu,
        compare_baseline=False,
    )
    rigid = design(problem, DesignOptions(starts=1))
    out = refine_on_rod(problem, rigid, max_iterations=5)
    # unchanged up to the scaling round trip (mu / C * C) and the solver's zero rows
    np.testing.assert_allclose(out.magnetization, rigid.magnetization, rtol=1e-12, atol=1e-12 * C)
    np.testing.assert_allclose(
        np.linalg.norm(out.magnetization, axis=1), [0.5 * C, 0.3 * C * 2**0.5]
    )
    assert out.optimized_on == "rod"
    assert not np.array_equal(out.fields, rigid.fields)
    before = evaluate_on_rod(problem, rigid.magnetization, rigid.fields).metrics.shape_rms
    assert out.metrics.shape_rms < before


def test_refined_shapes_keep_the_rigid_link_wire_layout() -> None:
    problem, rigid = two_segment_design()
    out = refine_on_rod(problem, rigid, max_iterations=3, refine_baseline=False)
    h = problem.tentacle.link_length
    for s, s_in in zip(out.shapes, rigid.shapes, strict=True):
        assert s.points.shape == s_in.points.shape
        assert s.joint_angles.shape == s_in.joint_angles.shape
        chords = np.diff(s.points, axis=0)
        # rod points one link length apart along the rod: chords a hair shorter than h
        assert np.all(np.linalg.norm(chords, axis=1) <= h * (1 + 1e-12))
        assert np.all(np.linalg.norm(chords, axis=1) > 0.99 * h)
        theta = np.cumsum(s.joint_angles)
        e = ENV.e_ins
        d = np.stack(
            [
                np.cos(theta) * e[0] - np.sin(theta) * e[1],
                np.sin(theta) * e[0] + np.cos(theta) * e[1],
            ],
            -1,
        )
        np.testing.assert_allclose(d, chords / np.linalg.norm(chords, axis=1)[:, None], atol=1e-12)
        assert s.stable
        # the rod's mesh-independent margin (rod.py's dense stability_margin), in N m/rad
        model = RodStepModel.at_step(problem.tentacle, ENV, s.step)
        q_rod = rod_insertion(problem.tentacle, ENV, out.magnetization, out.fields).shapes
        margin = model.stability_margin(
            q_rod[s.step - 1].joint_angles, out.magnetization, out.fields[s.step - 1]
        )
        assert margin > 0.05
        np.testing.assert_allclose(
            s.min_hessian_eigenvalue, margin * problem.tentacle.reference_stiffness, rtol=1e-8
        )
    assert out.solve_time_s > rigid.solve_time_s
    assert len(out.history) > len(rigid.history)
    assert any(r.phase.startswith("rod") for r in out.history)


def test_refine_on_rod_rejects_a_design_of_another_problem() -> None:
    problem, rigid = two_segment_design()
    bad = DesignResult(
        **{f: getattr(rigid, f) for f in DesignResult.__dataclass_fields__ if f != "fields"},
        fields=np.zeros((3, 2)),
    )
    with pytest.raises(ProblemError) as exc:
        refine_on_rod(problem, bad)
    assert exc.value.location == ("result",)
    with pytest.raises(ProblemError):
        refine_on_rod(problem, rigid, tip_weight=-1.0)
    with pytest.raises(ProblemError):
        refine_on_rod(problem, rigid, max_iterations=0)
    with pytest.raises(ProblemError):
        refine_on_rod(problem, rigid, elements_per_segment=1)


def scenario_problem(name: str) -> DesignProblem:
    """As the service builds it: desired chain from the points, n = 4, the obstacles."""
    sc = load_scenario(name)
    desired, t = desired_from_points(sc["path"]["points_m"], Tentacle(), ENV, n_segments=4)
    obstacles = tuple(
        Obstacle(center=tuple(o["center_m"]), radius=o["radius_m"]) for o in sc["obstacles"]
    )
    return DesignProblem(tentacle=t, environment=ENV, desired=desired, obstacles=obstacles)


def test_rod_refined_scenario_b_holds_on_the_rod() -> None:
    problem = scenario_problem("B")
    rigid = design(problem, DesignOptions(starts=8, seed=0))
    unrefined = evaluate_on_rod(problem, rigid.magnetization, rigid.fields)
    out = refine_on_rod(problem, rigid, refine_baseline=False)
    assert out.optimized_on == "rod"
    refined = evaluate_on_rod(problem, out.magnetization, out.fields)
    assert refined.metrics.shape_rms_x < unrefined.metrics.shape_rms_x
    assert refined.metrics.shape_rms_x < 0.5e-3
    # the tip rows keep the tip on the path as well (unrefined: several tenths of a mm)
    assert refined.metrics.final_tip_x < 0.2e-3
    assert refined.badness == 0
    np.testing.assert_allclose(
        np.linalg.norm(out.magnetization, axis=1), problem.tentacle.moment_magnitude, rtol=1e-9
    )
    assert np.all(np.linalg.norm(out.fields, axis=1) <= problem.max_field * (1 + 1e-9))
    # the gauge: the tip segment's moment did not move
    np.testing.assert_allclose(out.magnetization[0], rigid.magnetization[0], atol=1e-15)
