"""Robust design in 3-D: the scenario set of sampled 3-D tentacles (solvers/robust_design.py).

The references are built here, independently of the module: each sampled tentacle's
moments turned by scipy's rotation-vector map about the documented axis (perpendicular to
the moment the phase starts from), its Young's modulus and fields, inserted with
``forward.insert`` in 3-D; the stacked residual and its Jacobian are checked against them
and against central differences of them.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from solvers import Material, StiffnessRule, Tentacle
from solvers.design import tip_driven_design
from solvers.forward import insert
from solvers.path import desired_from_points
from solvers.problem import DesignOptions, DesignProblem
from solvers.robust_design import ScenarioSetResidual, context_of, free_moments, scenario_draws
from solvers.robustness import Tolerances, rotate_moments
from solvers.spatial import SpatialEnvironment

MAX_FIELD = 0.02  # [T]


def _problem(n: int = 2, links: int = 2) -> tuple[DesignProblem, np.ndarray, np.ndarray]:
    env = SpatialEnvironment()
    length = n * 0.014
    s = np.linspace(0.0, length, 30 * n)
    pts = np.stack([0.15 * s**2 / length, -s, 0.1 * s**2 / length], axis=1)
    spec = Tentacle(n_segments=n, links_per_segment=links, stiffness_rule=StiffnessRule.CONSISTENT)
    desired, t = desired_from_points(pts, spec, env, n_segments=n)
    problem = DesignProblem(tentacle=t, environment=env, desired=desired, max_field=MAX_FIELD)
    mu, B = tip_driven_design(problem)
    return problem, mu, B


def _axis(m: np.ndarray, phi: float) -> np.ndarray:
    """cos(phi) e1 + sin(phi) e2, e1 = e x (the unit vector along e's smallest component),
    e2 = e x e1 (docs/robustness.md)."""
    e = m / np.linalg.norm(m)
    e1 = np.cross(e, np.eye(3)[int(np.argmin(np.abs(e)))])
    e1 /= np.linalg.norm(e1)
    return math.cos(phi) * e1 + math.sin(phi) * np.cross(e, e1)


def _scaled(t: Tentacle, f: float) -> Tentacle:
    return Tentacle(
        n_segments=t.n_segments, segment_length=t.segment_length, radius=t.radius,
        links_per_segment=t.links_per_segment, magnetic_length=t.magnetic_length,
        magnetic_distal=t.magnetic_distal, remanence=t.remanence,
        stiffness_rule=t.stiffness_rule,
        plain=Material(young_modulus=t.plain.young_modulus * f, density=t.plain.density),
        magnetic=Material(young_modulus=t.magnetic.young_modulus * f,
                          density=t.magnetic.density),
    )


def _stacked(problem, perts, anchor, x, C):
    """The nominal and sampled tentacles' reached-shape residuals, stacked step by step and
    scaled by 1 / sqrt(members), built by hand; the rotations' axes from ``anchor``."""
    t, env, desired = problem.tentacle, problem.environment, problem.desired
    n, L = t.n_segments, t.links_per_segment
    mu = C * x[: 3 * n].reshape(n, 3)
    B = problem.max_field * x[3 * n :].reshape(n, 3)
    members = [insert(t, env, mu, B).shapes]
    for p in perts:
        m = np.stack([Rotation.from_rotvec(p.rotation[s] * _axis(anchor[s], p.axis_phase[s]))
                      .apply(mu[s] * p.remanence_factor[s]) for s in range(n)])
        members.append(insert(_scaled(t, p.young_modulus_factor), env, m,
                              B * p.field_factor[:, None]).shapes)
    norm = t.segment_length * math.sqrt(L) * math.sqrt(len(members))
    rows = []
    for k in range(n):
        pts = desired.points[: (k + 1) * L + 1]
        want = 0.5 * (pts[:-1] + pts[1:])
        rows += [(shapes[k].centres - want).ravel() / norm for shapes in members]
    return np.concatenate(rows)


def test_the_3d_robust_residual_and_jacobian_match_resimulated_sampled_tentacles() -> None:
    problem, mu, B = _problem()
    n = problem.tentacle.n_segments
    tol = Tolerances(remanence_rel=0.1, young_modulus_rel=0.2,
                     magnetization_angle=math.radians(5.0), field_rel=0.05, seed=3)
    perts = scenario_draws(tol, n, 2)
    ctx = context_of(problem, DesignOptions())
    assert ctx.dim == 3
    res = ScenarioSetResidual(ctx, perts, anchor=mu)
    x = ctx.pack(mu, B)
    # at the anchor each member's moments are the report's sampled ones
    for (_, T), p in zip(res.members[1:], perts, strict=True):
        got, _ = ctx.unpack(T @ x)
        np.testing.assert_allclose(got, rotate_moments(mu * p.remanence_factor[:, None],
                                                       p.rotation, p.axis_phase),
                                   rtol=0.0, atol=1e-12 * float(np.max(np.abs(mu))))
    ev = res.linearize(res.confirm(res.evaluate(x)))
    np.testing.assert_allclose(ev.r, _stacked(problem, perts, mu, x, ctx.C),
                               rtol=1e-7, atol=1e-10)
    h = 1e-6
    fd = np.zeros_like(ev.J)
    for i in range(ctx.p):
        e = np.zeros(ctx.p)
        e[i] = h
        fd[:, i] = (_stacked(problem, perts, mu, x + e, ctx.C)
                    - _stacked(problem, perts, mu, x - e, ctx.C)) / (2 * h)
    scale = float(np.max(np.abs(fd)))
    assert scale > 0.0
    np.testing.assert_allclose(ev.J, fd, rtol=0.0, atol=1e-4 * scale)
    assert np.all(ev.margins <= res.parts(ev)[0].margins)
    # in 3-D no moment is held by a gauge
    assert np.all(free_moments(problem) == 1.0)
