"""The robust phase's speed-ups change no number (solvers/robust_design.py, solvers/path.py).

* Clearance first, a sampled member's linearisation fills only the clearance rows the
  scenario set reads of it (``_ClearanceFirstMember``): the combined model (residual,
  Jacobian, LMI data, clearance rows and values, the pairs each row sums) must be equal,
  bit for bit, to the one built from members that fill every row (plain
  ``ReachedShapeResidual``s on the same contexts), at the start and along a few steps.
* ``path.obstacle_clearances`` takes every circle in one broadcast: each row must equal,
  bit for bit, that obstacle's clearances asked alone, and a by-hand capsule distance.
"""

from __future__ import annotations

import math

import numpy as np
from planar_paths import gentle_curve  # tests/unit/

from solvers import Environment, Tentacle
from solvers.design import tip_driven_design
from solvers.path import Obstacle, Wall, desired_from_points, obstacle_clearances
from solvers.problem import DesignOptions, DesignProblem
from solvers.residuals import ReachedShapeResidual
from solvers.robust_design import MEMBER_ROWS, ScenarioSetResidual, context_of, scenario_draws
from solvers.robustness import Tolerances

MAX_FIELD = 0.02  # [T]


def _crowded_set(scenarios: int = 8):
    """n = 4, two links per segment, circles grazing the desired path on both sides (80
    link-circle pairs, more than a member's 32 rows), so that some sampled
    tentacles touch several circles and others none."""
    n = 4
    env = Environment()
    desired, t = desired_from_points(gentle_curve(n),
                                     Tentacle(n_segments=n, links_per_segment=2), env,
                                     n_segments=n)
    free = DesignProblem(tentacle=t, environment=env, desired=desired, max_field=MAX_FIELD)
    mu, B = tip_driven_design(free)
    final = desired.points
    circles = []
    rc = 0.002
    for j in range(1, len(final) - 1, 2):
        a, b = final[j - 1], final[j + 1]
        u = (b - a) / np.linalg.norm(b - a)
        normal = np.array([-u[1], u[0]])
        for side, gap in ((1.0, 0.3e-3), (-1.0, 0.6e-3)):
            c = final[j] + side * normal * (t.radius + rc + gap)
            circles.append(Obstacle(center=(float(c[0]), float(c[1])), radius=rc))
    circles = circles[:10]
    problem = DesignProblem(tentacle=t, environment=env, desired=desired,
                            max_field=MAX_FIELD, obstacles=tuple(circles))
    tol = Tolerances(remanence_rel=0.1, young_modulus_rel=0.2,
                     magnetization_angle=math.radians(5.0), seed=5)
    ctx = context_of(problem, DesignOptions())
    perts = scenario_draws(tol, n, scenarios)
    return problem, ctx, perts, ctx.pack(mu, B)


def _full_rows_twin(res: ScenarioSetResidual) -> ScenarioSetResidual:
    """The same scenario set with members that fill every clearance row (the reference)."""
    twin = ScenarioSetResidual(res.ctx, (), clearance_first=res.clearance_first)
    twin.members = [(ReachedShapeResidual(r.ctx), T) for r, T in res.members]
    return twin


def _assert_same_model(a, b) -> None:
    for name in ("x", "r", "margins", "bounds", "J"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.clearance_violation == b.clearance_violation
    for name in ("M0", "A", "G", "g"):
        for k, (u, v) in enumerate(zip(getattr(a, name), getattr(b, name), strict=True)):
            np.testing.assert_array_equal(u, v, err_msg=f"{name}[{k}]")


def test_lean_clearance_first_members_give_the_full_rows_model_bit_for_bit() -> None:
    problem, ctx, perts, x = _crowded_set()
    lean = ScenarioSetResidual(ctx, perts, clearance_first=True)
    full = _full_rows_twin(lean)
    assert type(lean.members[1][0]) is not ReachedShapeResidual  # the lean members are used
    assert len(problem.obstacles) * problem.tentacle.n_links > MEMBER_ROWS
    rng = np.random.default_rng(0)
    seen_deep = seen_clear = False
    for trial in range(4):
        y = x if trial == 0 else x + 0.02 * rng.standard_normal(ctx.p)
        ev_l = lean.linearize(lean.confirm(lean.evaluate(y)))
        ev_f = full.linearize(full.confirm(full.evaluate(y)))
        _assert_same_model(ev_l, ev_f)
        for k in range(ctx.n):
            assert lean.clearance_rows(lean.parts(ev_l), k)[2] == \
                full.clearance_rows(full.parts(ev_f), k)[2]
        # the case exercises both branches: members touching several circles at a step
        # (their violated prefix), and members clear everywhere (their nearest pair)
        for e in full.parts(ev_f)[1:]:
            for k in range(ctx.n):
                bad = int(np.sum(e.g[k] < 0.0))
                seen_deep |= bad >= 2
                seen_clear |= bad == 0
        assert all(np.isfinite(e.clearance_violation) for e in full.parts(ev_f))
    assert seen_deep and seen_clear
    # and the lean members did skip rows: past what is read, no pair was linearised
    skipped = [int(np.sum(np.isinf(e.g[k]))) for e in lean.parts(ev_l)[1:] for k in range(ctx.n)]
    assert max(skipped) > 0


def test_lean_rows_equal_full_rows_when_the_chain_has_fewer_pairs_than_rows() -> None:
    """One circle, 8 links: fewer pairs than a member's rows, so the full rows end in the
    unused-row padding (g = 1), which the nearest-pair choice can land on when every real
    pair is more than a segment clear."""
    problem, ctx, perts, x = _crowded_set(4)
    far = (Obstacle(center=(0.08, -0.02), radius=0.002),)
    near = (problem.obstacles[0],)
    for obstacles in (near, far):
        c = type(ctx)(tentacle=ctx.tentacle, environment=ctx.environment, desired=ctx.desired,
                      obstacles=obstacles, max_field=ctx.max_field,
                      stability_rank=ctx.stability_rank, min_clearance=ctx.min_clearance)
        lean = ScenarioSetResidual(c, perts, clearance_first=True)
        full = _full_rows_twin(lean)
        ev_l = lean.linearize(lean.confirm(lean.evaluate(x)))
        ev_f = full.linearize(full.confirm(full.evaluate(x)))
        _assert_same_model(ev_l, ev_f)


def test_every_circle_at_once_equals_each_circle_alone_and_the_hand_distance() -> None:
    rng = np.random.default_rng(3)
    radius = 0.001
    for _ in range(50):
        N = int(rng.integers(1, 12))
        points = np.cumsum(rng.normal(size=(N + 1, 2)) * 0.004, axis=0)
        obstacles = []
        for _ in range(int(rng.integers(1, 7))):
            if rng.random() < 0.3:
                obstacles.append(Wall(rng.normal(size=(int(rng.integers(2, 4)), 2)) * 0.01))
            else:
                c = rng.normal(size=2) * 0.01
                obstacles.append(Obstacle(center=(float(c[0]), float(c[1])),
                                          radius=float(rng.uniform(5e-4, 3e-3))))
        got = obstacle_clearances(points, radius, obstacles)
        for o, obs in enumerate(obstacles):
            np.testing.assert_array_equal(got[o], obstacle_clearances(points, radius, (obs,))[0])
            if isinstance(obs, Wall):
                continue
            cx, cy = obs.center
            for j in range(N):  # by hand: the capsule's axis segment against the centre
                (ax, ay), (bx, by) = points[j], points[j + 1]
                ux, uy = bx - ax, by - ay
                t = min(1.0, max(0.0, ((cx - ax) * ux + (cy - ay) * uy) / (ux * ux + uy * uy)))
                d = math.hypot(cx - ax - t * ux, cy - ay - t * uy) - radius - obs.radius
                assert abs(got[o, j] - d) <= 1e-15


def test_kept_planar_clearances_are_read_only_and_those_of_the_points_asked() -> None:
    """path.obstacle_clearances keeps its last answers: asked again for the same points it
    returns the kept array (read-only); for points moved in place, other obstacles or
    another radius, it computes theirs."""
    from solvers import path

    rng = np.random.default_rng(4)
    points = np.cumsum(rng.normal(size=(7, 2)) * 0.004, axis=0)
    obstacles = (Obstacle(center=(0.003, -0.01), radius=0.002),
                 Wall(np.array([[0.01, 0.0], [0.01, -0.03]])))
    first = obstacle_clearances(points, 0.001, obstacles)
    assert not first.flags.writeable
    assert obstacle_clearances(points.copy(), 0.001, obstacles) is first
    np.testing.assert_array_equal(first, path._planar_clearances(points, 0.001, obstacles))
    points[3] += 0.002  # the same array, moved: its own clearances, not the kept ones
    moved = obstacle_clearances(points, 0.001, obstacles)
    np.testing.assert_array_equal(moved, path._planar_clearances(points, 0.001, obstacles))
    assert not np.array_equal(moved, first)
    shifted = (Obstacle(center=(0.003, -0.012), radius=0.002), obstacles[1])
    np.testing.assert_array_equal(obstacle_clearances(points, 0.001, shifted),
                                  path._planar_clearances(points, 0.001, shifted))
    np.testing.assert_allclose(obstacle_clearances(points, 0.0015, obstacles),
                               moved - 0.0005, rtol=0.0, atol=1e-15)  # another radius
