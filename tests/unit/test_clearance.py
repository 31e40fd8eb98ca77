"""Clearance of capsule links to circles and walls, against brute force (hypothesis).

The references here share no code with solvers/path.py: distances come from densely
sampled points, and crossings from solving the two segments' parametric equations.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, event, given, settings
from hypothesis import strategies as st

from solvers.path import Obstacle, Wall, clearance, nearest_pairs, obstacle_clearances

RADIUS = 0.001  # [m] the tentacle's
SAMPLES = 801  # points per sampled segment
coord = st.floats(-0.02, 0.02, allow_nan=False)
point = st.tuples(coord, coord).map(np.array)
quick = settings(max_examples=80, deadline=None)


def _samples(a: np.ndarray, b: np.ndarray, k: int = SAMPLES) -> np.ndarray:
    return a + np.linspace(0.0, 1.0, k)[:, None] * (b - a)


def _sampled_distance(P: np.ndarray, Q: np.ndarray) -> float:
    return float(np.min(np.linalg.norm(P[:, None, :] - Q[None, :, :], axis=-1)))


def _sampled_crossing_depth(a, b, W) -> tuple[float, float]:
    """How far link ab must move to stop crossing wall W, sampled: an end of it back across
    the wall, or the link slid off an end of the wall. Returns (depth, sampling step)."""
    wall_samples = np.concatenate([_samples(W[i], W[i + 1]) for i in range(len(W) - 1)])
    link_samples = _samples(a, b)
    depth = min(_sampled_distance(a[None], wall_samples),
                _sampled_distance(b[None], wall_samples),
                _sampled_distance(W[:1], link_samples),
                _sampled_distance(W[-1:], link_samples))
    h = max(max(np.linalg.norm(np.diff(W, axis=0), axis=1)),
            np.linalg.norm(b - a)) / (SAMPLES - 1)
    return depth, h


def _crosses(a, b, c, d) -> bool:
    """Whether segments ab and cd cross in their interiors: a + s (b - a) = c + t (d - c)."""
    M = np.column_stack([b - a, c - d])
    if abs(np.linalg.det(M)) < 1e-14:
        return False
    s, t = np.linalg.solve(M, c - a)
    return 1e-9 < s < 1 - 1e-9 and 1e-9 < t < 1 - 1e-9


def _crosses_wall(a, b, W) -> bool:
    """Whether segment ab crosses the polyline W: the interior of one of its segments, or
    through an inner vertex whose neighbours lie on opposite sides of ab's line (at a vertex
    with both neighbours on one side the wall only touches the link)."""
    if any(_crosses(a, b, W[i], W[i + 1]) for i in range(len(W) - 1)):
        return True
    u = b - a
    L2 = float(u @ u)
    for i in range(1, len(W) - 1):
        s = float((W[i] - a) @ u) / L2
        off = abs(float(u[0] * (W[i] - a)[1] - u[1] * (W[i] - a)[0])) / np.sqrt(L2)
        if not (1e-9 < s < 1 - 1e-9 and off < 1e-12):
            continue
        sides = [float(u[0] * (W[j] - a)[1] - u[1] * (W[j] - a)[0]) for j in (i - 1, i + 1)]
        if sides[0] * sides[1] < 0.0:
            return True
    return False


def _wall_points(data, count: int) -> np.ndarray:
    """A wall that turns by less than 90 degrees at each vertex, as a lumen boundary does
    (at a sharper spike the crossing depth counts only the wall's free ends as ways out)."""
    pts = [data.draw(point) for _ in range(count)]
    W = np.array(pts)
    u = np.diff(W, axis=0)
    assume(np.all(np.linalg.norm(u, axis=1) > 1e-3))
    assume(np.all(np.sum(u[1:] * u[:-1], axis=1) > 0.0))
    return W


@quick
@given(a=point, b=point, centre=point, r=st.floats(1e-4, 5e-3))
def test_link_to_circle_matches_sampled_distance(a, b, centre, r) -> None:
    assume(np.linalg.norm(b - a) > 1e-3)
    pts = np.stack([a, b])
    exact = obstacle_clearances(pts, RADIUS, [Obstacle(tuple(centre), r)])[0, 0]
    sampled = _sampled_distance(_samples(a, b), centre[None, :]) - RADIUS - r
    step = np.linalg.norm(b - a) / (SAMPLES - 1)
    assert exact <= sampled + 1e-12  # the true minimum is at most any sampled value
    assert sampled - exact <= 0.5 * step + 1e-12  # and the samples are 1-Lipschitz close


@quick
@given(a=point, b=point, data=st.data(), m=st.integers(2, 4))
def test_link_to_wall_matches_sampled_distance_or_crossing_depth(a, b, data, m) -> None:
    assume(np.linalg.norm(b - a) > 1e-3)
    W = _wall_points(data, m)
    exact = obstacle_clearances(np.stack([a, b]), RADIUS, [Wall(W)])[0, 0]
    wall_samples = np.concatenate([_samples(W[i], W[i + 1]) for i in range(m - 1)])
    crossing = _crosses_wall(a, b, W)
    event("crossing" if crossing else "apart")
    if crossing:
        depth, h = _sampled_crossing_depth(a, b, W)
        assert exact <= -RADIUS + 1e-12
        assert abs(exact - (-RADIUS - depth)) <= 0.5 * h + 1e-12
    else:
        sampled = _sampled_distance(_samples(a, b), wall_samples) - RADIUS
        h = np.linalg.norm(b - a) / (SAMPLES - 1) + max(
            np.linalg.norm(np.diff(W, axis=0), axis=1)) / (SAMPLES - 1)
        assert exact <= sampled + 1e-12
        assert sampled - exact <= 0.5 * h + 1e-12


@quick
@given(data=st.data(), links=st.integers(1, 5), with_wall=st.booleans())
def test_chain_clearance_and_contacts_are_the_per_link_minimum(data, links, with_wall) -> None:
    P = np.array([data.draw(point) for _ in range(links + 1)])
    assume(np.all(np.linalg.norm(np.diff(P, axis=0), axis=1) > 1e-3))
    obstacles = [Obstacle(tuple(data.draw(point)), data.draw(st.floats(5e-4, 4e-3)))]
    if with_wall:
        obstacles.append(Wall(_wall_points(data, 3)))
    margin = data.draw(st.floats(0.0, 2e-3))
    table = np.array([[obstacle_clearances(P[j : j + 2], RADIUS, [o])[0, 0]
                       for j in range(links)] for o in obstacles])
    np.testing.assert_array_equal(obstacle_clearances(P, RADIUS, obstacles), table)
    c, contacts = clearance(P, RADIUS, obstacles, margin)
    assert c == table.min()
    expected = {(o, j + 1) for o, j in zip(*np.nonzero(table < margin), strict=True)}
    assert {(ct.obstacle, ct.link) for ct in contacts} == expected


@quick
@given(a=point, b=point, data=st.data(), wall=st.booleans(),
       angle=st.floats(0.0, 2 * np.pi))
def test_nearest_pair_normal_is_the_clearance_gradient_under_a_translation(
    a, b, data, wall, angle
) -> None:
    assume(np.linalg.norm(b - a) > 2e-3)
    obs = (Wall(_wall_points(data, 3)) if wall
           else Obstacle(tuple(data.draw(point)), data.draw(st.floats(5e-4, 4e-3))))
    pts = np.stack([a, b])
    (pair,) = nearest_pairs(pts, RADIUS, [obs], 1)
    assert pair.clearance == obstacle_clearances(pts, RADIUS, [obs])[0, 0]
    # the axis through a circle's centre, or just touching a wall, is a kink of |distance|
    axis_gap = pair.clearance + RADIUS + (0.0 if wall else obs.radius)
    assume(abs(axis_gap) > 1e-6)
    event("crossing" if axis_gap < 0 and wall else "wall" if wall else "circle")
    v, eps = np.array([np.cos(angle), np.sin(angle)]), 1e-7

    def c(shift: float) -> float:
        return obstacle_clearances(pts + shift * v, RADIUS, [obs])[0, 0]

    lo, mid, hi = c(-eps), pair.clearance, c(eps)
    # away from kinks (a switch of nearest feature, the onset of a crossing) the clearance
    # is continuously differentiable along the translation, with slope normal . v; its
    # curvature is at most 1 / (the axis' distance to the nearest feature), which bounds
    # the central difference's error where it straddles a change of nearest feature
    assume(abs((hi - mid) - (mid - lo)) < 1e-3 * eps)
    assert abs(np.linalg.norm(pair.normal) - 1.0) < 1e-12
    tol = 1e-6 + 2.0 * eps / abs(axis_gap)
    assert abs((hi - lo) / (2 * eps) - float(pair.normal @ v)) < tol


def test_a_link_crossing_a_wall_has_a_clearance_that_falls_with_the_depth() -> None:
    W = Wall(np.array([[-0.01, -0.02], [0.01, -0.02]]))
    shallow = np.array([[0.0, -0.015], [0.0, -0.0205]])  # 0.5 mm beyond the wall
    deep = np.array([[0.0, -0.015], [0.0, -0.022]])  # 2 mm beyond
    c_shallow = obstacle_clearances(shallow, RADIUS, [W])[0, 0]
    c_deep = obstacle_clearances(deep, RADIUS, [W])[0, 0]
    assert c_shallow == pytest.approx(-RADIUS - 0.0005, abs=1e-15)
    assert c_deep == pytest.approx(-RADIUS - 0.002, abs=1e-15)
    (pair,) = nearest_pairs(deep, RADIUS, [W], 1)
    np.testing.assert_allclose(pair.normal, [0.0, 1.0])  # back up across the wall
    assert pair.t == 1.0


@quick
@given(data=st.data(), m=st.integers(2, 4), angle=st.floats(0.0, 2 * np.pi))
def test_crossing_links_get_the_depth_and_its_gradient(data, m, angle) -> None:
    """Links drawn through a point of the wall (so they cross), moved by a translation."""
    W = _wall_points(data, m)
    seg = data.draw(st.integers(0, m - 2))
    X = W[seg] + data.draw(st.floats(0.05, 0.95)) * (W[seg + 1] - W[seg])
    phi = data.draw(st.floats(0.0, 2 * np.pi))
    e = np.array([np.cos(phi), np.sin(phi)])
    a = X - data.draw(st.floats(5e-4, 0.01)) * e
    b = X + data.draw(st.floats(5e-4, 0.01)) * e
    assume(any(_crosses(a, b, W[i], W[i + 1]) for i in range(m - 1)))
    pts = np.stack([a, b])
    wall = Wall(W)
    exact = obstacle_clearances(pts, RADIUS, [wall])[0, 0]
    depth, h = _sampled_crossing_depth(a, b, W)
    assert abs(exact - (-RADIUS - depth)) <= 0.5 * h + 1e-12
    (pair,) = nearest_pairs(pts, RADIUS, [wall], 1)
    assume(depth > 1e-6)
    v, eps = np.array([np.cos(angle), np.sin(angle)]), 1e-8

    def c(shift: float) -> float:
        return obstacle_clearances(pts + shift * v, RADIUS, [wall])[0, 0]

    lo, hi = c(-eps), c(eps)
    # the way out may switch (another end becomes the nearer): a kink, not a slope
    assume(abs((hi - exact) - (exact - lo)) < 1e-3 * eps)
    assert abs((hi - lo) / (2 * eps) - float(pair.normal @ v)) < 1e-6 + 2.0 * eps / depth
