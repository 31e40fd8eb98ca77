"""3-D desired paths and obstacles: analytic distances, finite differences, brute force."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import minimize

from solvers import Environment, ProblemError, Tentacle
from solvers.geometry import (
    Lumen,
    Sphere,
    SurfaceMesh,
    Tube,
    check_not_enclosed,
    point_triangle,
    segment_segment,
    segment_triangle,
    tube_mesh,
)
from solvers.path import (
    SegmentLimitError,
    Wall,
    check_followable,
    clearance,
    desired_from_points,
    nearest_pairs,
    obstacle_clearances,
    segment_bends,
)
from solvers.spatial import SpatialChain, SpatialEnvironment

E3 = SpatialEnvironment()


def _rz(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _smooth3d(length: float = 0.056, m: int = 80) -> np.ndarray:
    s = np.linspace(0.0, length, m)
    return np.stack([0.012 * np.sin(s * 35.0), -s, 0.008 * (1.0 - np.cos(s * 28.0))], axis=1)


# ------------------------------------------------------------------ desired path in 3-D
@pytest.mark.parametrize("links", [1, 3])
def test_planar_path_sent_in_3d_gives_the_planar_chain(links: int) -> None:
    s = np.linspace(0.0, 0.05, 60)
    P2 = np.stack([0.01 * np.sin(s * 40.0), -s], axis=1)
    t = Tentacle(n_segments=4, links_per_segment=links)
    d2, t2 = desired_from_points(P2, t, Environment())
    d3, t3 = desired_from_points(np.c_[P2, np.zeros(len(P2))], t, E3)
    assert t2.n_segments == t3.n_segments
    assert d3.points.shape == (len(d2.points), 3) and d3.joint_angles.shape == (
        len(d2.points) - 1,
        3,
    )
    np.testing.assert_allclose(d3.points[:, :2], d2.points, atol=1e-15)
    np.testing.assert_array_equal(d3.points[:, 2], 0.0)
    assert d3.notes == d2.notes and d3.extension == pytest.approx(d2.extension, abs=1e-15)
    # orientations: the planar absolute angles' rotations about z
    theta = np.cumsum(d2.joint_angles)
    for j, th in enumerate(theta):
        np.testing.assert_allclose(d3.orientations[j], _rz(th), atol=1e-14)
    np.testing.assert_allclose(d3.joint_angles[:, 2], d2.joint_angles, atol=1e-14)
    np.testing.assert_allclose(d3.joint_angles[:, :2], 0.0, atol=1e-15)
    np.testing.assert_allclose(d3.at_step(2, links), d3.joint_angles[: 2 * links])


def test_3d_desired_chain_is_the_chords_with_minimal_twist() -> None:
    t = Tentacle(n_segments=4, links_per_segment=2)
    P = _smooth3d()
    d, t4 = desired_from_points(P, t, E3, n_segments=3)  # within the path: no extension
    N = t4.n_links
    h = t4.link_length
    assert d.points.shape == (N + 1, 3) and d.joint_angles.shape == (N, 3)
    # joints one link apart, on the path (the path's polyline, within its sampling)
    np.testing.assert_allclose(np.linalg.norm(np.diff(d.points, axis=0), axis=1), h, rtol=1e-12)
    dense = np.concatenate([np.linspace(P[i], P[i + 1], 50) for i in range(len(P) - 1)])
    gap = np.min(np.linalg.norm(d.points[:-1, None, :] - dense[None], axis=-1), axis=1)
    assert gap.max() < 1e-5
    # the chain built from phi (the 3-D chain's own kinematics) reproduces the points
    chain = SpatialChain(t4, E3, t4.n_segments * t4.segment_length)
    R = chain.orientations(d.joint_angles)
    np.testing.assert_allclose(R, d.orientations, atol=1e-14)
    np.testing.assert_allclose(chain.kinematics(R)[1], d.points, atol=1e-15)
    # no torsion, and each joint turns by exactly the angle between its chords (the least
    # rotation taking one onto the other)
    np.testing.assert_allclose(d.joint_angles @ E3.e_ins, 0.0, atol=1e-15)
    chords = np.diff(d.points, axis=0) / h
    prev = np.vstack([E3.e_ins, chords[:-1]])
    between = np.arccos(np.clip(np.sum(prev * chords, axis=1), -1.0, 1.0))
    np.testing.assert_allclose(np.linalg.norm(d.joint_angles, axis=1), between, atol=1e-7)
    # minimal twist: transporting the body frame never spins it about the chord, i.e. each
    # R_j differs from R_{j-1} by a rotation about an axis normal to both chords
    for j in range(1, N):
        w = d.orientations[j] @ d.orientations[j - 1].T
        axis = np.array([w[2, 1] - w[1, 2], w[0, 2] - w[2, 0], w[1, 0] - w[0, 1]])
        if np.linalg.norm(axis) > 1e-9:
            assert abs(axis @ chords[j]) < 1e-9 * np.linalg.norm(axis) + 1e-12
            assert abs(axis @ chords[j - 1]) < 1e-9 * np.linalg.norm(axis) + 1e-12


def test_3d_desired_chain_from_rotations_round_trips_through_the_path() -> None:
    """A chain given by its joint rotations (twist included) has the points the 3-D chain's
    kinematics give; walking those points again gives the same points and a twist-free chain
    with the same link directions."""
    from solvers.path import desired_from_angles

    rng = np.random.default_rng(6)
    t = Tentacle(n_segments=3, links_per_segment=2)
    phi = rng.normal(scale=0.12, size=(6, 3))
    d, t3 = desired_from_angles(phi, t, E3)
    chain = SpatialChain(t3, E3, t3.n_segments * t3.segment_length)
    R = chain.orientations(phi)
    np.testing.assert_allclose(d.orientations, R, atol=1e-15)
    np.testing.assert_allclose(d.points, chain.kinematics(R)[1], atol=1e-15)
    again, _ = desired_from_points(d.points, t, E3)
    np.testing.assert_allclose(again.points, d.points, atol=1e-12)
    np.testing.assert_allclose(again.orientations @ E3.e_ins, R @ E3.e_ins, atol=1e-12)
    np.testing.assert_allclose(again.joint_angles @ E3.e_ins, 0.0, atol=1e-15)
    with pytest.raises(ProblemError, match="whole segments") as e:
        desired_from_angles(phi[:5], t, E3)
    assert e.value.location == ("path", "joint_rotations_rad")
    with pytest.raises(ProblemError, match="at most pi") as e:
        desired_from_angles(np.vstack([phi[:5], [4.0, 0.0, 0.0]]), t, E3)
    assert e.value.location == ("path", "joint_rotations_rad", 5)


def test_3d_path_errors_and_limits() -> None:
    t = Tentacle(n_segments=4)
    with pytest.raises(ProblemError, match=r"\[x, y, z\]") as e:
        desired_from_points([[0, 0], [0, -0.05]], t, E3)
    assert e.value.location == ("path", "points_m")
    with pytest.raises(ProblemError, match=r"insertion point \(0, 0, 0\)"):
        desired_from_points([[0, 0, 0.01], [0, -0.05, 0]], t, E3)
    with pytest.raises(ProblemError) as e:
        desired_from_points([[0, 0, 0], [0, -0.05, np.nan]], t, E3)
    assert e.value.location == ("path", "points_m", 1)
    with pytest.raises(SegmentLimitError):
        desired_from_points([[0, 0, 0], [0, -2.0, 1.0]], t, E3, max_segments=20)
    with pytest.raises(ProblemError, match="shorter than one segment"):
        desired_from_points([[0, 0, 0], [0, -0.001, 0.001]], t, E3)
    # a given n_segments shorter than the path: a note, as in 2-D, naming a 3-D end point
    d, t2 = desired_from_points(_smooth3d(), t, E3, n_segments=2)
    assert t2.n_segments == 2 and "are not followed" in d.notes[0] and d.points.shape == (3, 3)


def test_3d_followability_rules() -> None:
    t = Tentacle(n_segments=3)
    # straight down, then off to +z: bends 0 and 30 degrees, no turn-back
    a = math.radians(30.0)
    P = np.array(
        [[0, 0, 0], [0, -0.014, 0], [0, -0.014 - 0.014 * math.cos(a), 0.014 * math.sin(a)]]
    )
    P = np.vstack([P, P[-1] + [0, -0.014 * math.cos(a), 0.014 * math.sin(a)]])
    d, t3 = desired_from_points(P, t, E3)
    bends = segment_bends(d, t3, E3.e_ins)
    np.testing.assert_allclose(bends, [0.0, a, 0.0], atol=1e-12)
    warnings = check_followable(d, t3, E3)
    assert len(warnings) == 1 and "bends more than 15 degrees" in warnings[0]
    # turning back (more than 90 degrees from e_ins) warns; lying behind the introducer fails
    Q = np.array([[0, 0, 0], [0, -0.014, 0], [0.0099, -0.0041, 0.0099], [0.02, 0.0, 0.019]])
    d, t3 = desired_from_points(Q, t, E3)
    with pytest.raises(ProblemError, match="behind the insertion point"):
        check_followable(d, t3, E3)
    Q2 = np.array([[0, 0, 0], [0, -0.014, 0], [0.0, -0.0160, 0.0139], [0.0, -0.0150, 0.0279]])
    d, t3 = desired_from_points(Q2, t, E3)
    warnings = check_followable(d, t3, E3)
    assert any("turns back against the insertion direction" in w for w in warnings)
    with pytest.raises(ProblemError, match="3-D, the environment 2-D"):
        check_followable(d, t3, Environment())


# ------------------------------------------------------------------- analytic distances
def test_segment_kernels_against_dense_sampling() -> None:
    rng = np.random.default_rng(1)
    n = 300
    a, b, c, d = (rng.normal(size=(n, 3)) for _ in range(4))
    d[:20] = c[:20] + 1e-9 * rng.normal(size=(20, 3))  # near-point segments
    b[20:40] = a[20:40] + 0.5 * (d[20:40] - c[20:40])  # parallel
    s, t, dist = segment_segment(a, b, c, d)
    for i in range(0, n, 3):
        res = minimize(
            lambda z, i=i: np.sum((a[i] + z[0] * (b[i] - a[i]) - c[i] - z[1] * (d[i] - c[i])) ** 2),
            [0.5, 0.5],
            bounds=[(0, 1), (0, 1)],
            method="SLSQP",
            options={"ftol": 1e-15},
        )
        assert dist[i] <= math.sqrt(max(res.fun, 0.0)) + 1e-9
        assert dist[i] == pytest.approx(math.sqrt(max(res.fun, 0.0)), abs=1e-6)
    np.testing.assert_allclose(
        np.linalg.norm(a + s[:, None] * (b - a) - c - t[:, None] * (d - c), axis=1),
        dist,
        atol=1e-12,
    )
    # point and segment to triangle against an independent convex solve (the squared
    # distance is convex in the segment's and the triangle's barycentric parameters)
    v0, v1, v2 = (rng.normal(size=(n, 3)) for _ in range(3))
    p = rng.normal(size=(n, 3)) * 2
    q, dq = point_triangle(p, v0, v1, v2)
    sa, sq, sd, cross = segment_triangle(a, b, v0, v1, v2)
    cons = [{"type": "ineq", "fun": lambda z: np.array([z[-2], z[-1], 1.0 - z[-2] - z[-1]])}]
    for i in range(0, n, 5):
        e0, e1 = v1[i] - v0[i], v2[i] - v0[i]
        res = minimize(
            lambda z, i=i, e0=e0, e1=e1: np.sum((p[i] - v0[i] - z[0] * e0 - z[1] * e1) ** 2),
            [1 / 3, 1 / 3],
            constraints=cons,
            method="SLSQP",
            options={"ftol": 1e-14},
        )
        assert dq[i] == pytest.approx(math.sqrt(res.fun), abs=1e-6)
        res = minimize(
            lambda z, i=i, e0=e0, e1=e1: np.sum(
                (a[i] + z[0] * (b[i] - a[i]) - v0[i] - z[1] * e0 - z[2] * e1) ** 2
            ),
            [0.5, 1 / 3, 1 / 3],
            constraints=cons,
            bounds=[(0, 1), (0, 1), (0, 1)],
            method="SLSQP",
            options={"ftol": 1e-14},
        )
        assert sd[i] == pytest.approx(math.sqrt(max(res.fun, 0.0)), abs=1e-6)
    np.testing.assert_allclose(np.linalg.norm(p - q, axis=1), dq, atol=1e-12)
    np.testing.assert_allclose(
        np.linalg.norm(a + sa[:, None] * (b - a) - sq, axis=1), sd, atol=1e-12
    )
    assert cross.any() and np.all(sd[cross] == 0.0)


def test_capsule_to_sphere_tube_and_lumen_analytic() -> None:
    r = 0.0005
    # link along x from (-1, 0, 0) mm to (1, 0, 0) mm; the segment stored as a 2-link chain
    pts = np.array([[-0.001, 0, 0], [0.001, 0, 0], [0.003, 0, 0]])
    sph = Sphere((0.0002, 0.002, 0.001), 0.0007)
    got = obstacle_clearances(pts, r, [sph])[0]
    assert got[0] == pytest.approx(math.hypot(0.002, 0.001) - r - 0.0007, abs=1e-15)
    assert got[1] == pytest.approx(
        math.sqrt(0.0008**2 + 0.002**2 + 0.001**2) - r - 0.0007, abs=1e-15
    )
    # solid tube along z through (0.0005, 0.0015, *): skew to the link, distance 1.5 mm
    tube = Tube(
        np.array([[0.0005, 0.0015, -0.01], [0.0005, 0.0015, 0.0], [0.0005, 0.0015, 0.01]]), 0.0003
    )
    got = obstacle_clearances(pts, r, [tube])[0]
    assert got[0] == pytest.approx(0.0015 - r - 0.0003, abs=1e-15)
    assert got[1] == pytest.approx(math.hypot(0.0005, 0.0015) - r - 0.0003, abs=1e-15)
    # lumen: straight centreline along x at y = 0.3 mm, radius 3 mm: the link's farthest
    # point is 0.3 mm off it
    lum = Lumen(np.array([[-0.02, 0.0003, 0.0], [0.02, 0.0003, 0.0]]), 0.003)
    np.testing.assert_allclose(
        obstacle_clearances(pts, r, [lum])[0], 0.003 - r - 0.0003, atol=1e-15
    )
    # a lumen whose radius narrows linearly along the link (a cone): the least clearance is at
    # the narrow end, R(x) - offset - r
    cone = Lumen(np.array([[-0.01, 0.0, 0.0], [0.01, 0.0, 0.0]]), [0.004, 0.002])
    tilted = np.array([[-0.001, 0.0, 0.0002], [0.002, 0.0, 0.0008]])
    R_end = 0.004 + (0.002 - 0.004) * (0.002 + 0.01) / 0.02
    got = obstacle_clearances(tilted, r, [cone])[0, 0]
    assert got == pytest.approx(R_end - 0.0008 - r, abs=1e-15)


def _lumen_brute(lumen: Lumen, a: np.ndarray, b: np.ndarray, radius: float) -> float:
    """min over 20001 points of the link of R(nearest point) - distance - radius."""
    C, Rr = lumen.centerline, lumen.radii
    x = a + np.linspace(0.0, 1.0, 20001)[:, None] * (b - a)
    u = C[1:] - C[:-1]
    s = np.clip(np.einsum("pki,ki->pk", x[:, None] - C[None, :-1], u) / np.sum(u * u, axis=1), 0, 1)
    dist = np.linalg.norm(x[:, None] - (C[None, :-1] + s[..., None] * u[None]), axis=-1)
    val = Rr[:-1] + s * (Rr[1:] - Rr[:-1]) - dist
    # where two centreline segments are equally near, the lower value (as Lumen documents)
    val = np.where(dist <= dist.min(axis=1, keepdims=True) + 1e-12, val, np.inf)
    return float(val.min()) - radius


@pytest.mark.parametrize("varying", [False, True])
def test_lumen_clearance_of_links_cutting_bends_matches_brute_force(varying: bool) -> None:
    rng = np.random.default_rng(7)
    # a coarse, sharply bent centreline: chords of the chain cut the inside of its bends
    C = np.array(
        [
            [0, 0, 0],
            [0, -0.004, 0],
            [0.003, -0.007, 0.001],
            [0.003, -0.011, 0.004],
            [0.0, -0.014, 0.004],
        ]
    )
    radius = np.array([0.0030, 0.0025, 0.0035, 0.0020, 0.0028]) if varying else 0.003
    lumen = Lumen(C, radius)
    for k in range(90):
        if k % 2:  # anywhere near the lumen
            i = rng.integers(0, len(C) - 1)
            a = C[i] + rng.normal(scale=0.0012, size=3)
            b = a + rng.normal(scale=0.003, size=3)
        else:  # a chord across a bend, from one centreline segment to the next
            i = rng.integers(0, len(C) - 2)
            a = C[i] + rng.uniform(0.3, 0.9) * (C[i + 1] - C[i]) + rng.normal(scale=2e-4, size=3)
            b = C[i + 1] + rng.uniform(0.1, 0.7) * (C[i + 2] - C[i + 1])
        got = obstacle_clearances(np.array([a, b]), 0.0004, [lumen])[0, 0]
        want = _lumen_brute(lumen, a, b, 0.0004)
        assert got <= want + 1e-12  # attained at a point of the link
        assert got == pytest.approx(want, abs=2e-7)


def _fd_normal(obstacle, pts: np.ndarray, radius: float, link: int, h: float = 1e-8) -> np.ndarray:
    g = np.empty(3)
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        cp = obstacle_clearances(pts + e, radius, [obstacle])[0, link]
        cm = obstacle_clearances(pts - e, radius, [obstacle])[0, link]
        g[k] = (cp - cm) / (2 * h)
    return g


@pytest.mark.parametrize(
    "obstacle",
    [
        Sphere((0.002, -0.01, 0.003), 0.002),
        Tube(np.add(_smooth3d()[::7], [0.004, 0.0, -0.002]), 0.0008),
        Lumen(_smooth3d()[::5], 0.004),
        Lumen(_smooth3d()[::5], np.linspace(0.005, 0.003, len(_smooth3d()[::5]))),
    ],
    ids=["sphere", "tube", "lumen", "lumen-varying"],
)
def test_normals_are_the_clearance_gradient(obstacle) -> None:
    """Translating a link by dP changes its clearance by normal . dP (finite differences)."""
    rng = np.random.default_rng(3)
    d, _ = desired_from_points(_smooth3d(), Tentacle(n_segments=4, links_per_segment=2), E3)
    checked = 0
    for _ in range(6):
        pts = d.points + rng.normal(scale=0.0006, size=d.points.shape)
        pairs = nearest_pairs(pts, 0.0004, [obstacle], 4)
        for p in pairs:
            link = np.array([pts[p.link], pts[p.link + 1]])
            fd = _fd_normal(obstacle, link, 0.0004, 0)
            np.testing.assert_allclose(p.normal, fd, atol=2e-6)
            # the pair's point is where the clearance is attained
            x = link[0] + p.t * (link[1] - link[0])
            assert np.all(np.isfinite(x))
            checked += 1
    assert checked >= 20


def test_clearance_contacts_and_dimension_checks() -> None:
    d, _ = desired_from_points(_smooth3d(), Tentacle(n_segments=4), E3)
    # 1.5 mm off joint 2, normal to both links that meet there: they are nearest there
    chords = np.diff(d.points, axis=0)
    n = np.cross(chords[1], chords[2])
    sph = Sphere(tuple(d.points[2] + 0.0015 * n / np.linalg.norm(n)), 0.0005)
    cmin, contacts = clearance(d.points, 0.0005, [sph], 0.0006)
    assert cmin == pytest.approx(0.0015 - 0.001, abs=1e-12)
    assert {c.link for c in contacts} == {2, 3} and all(c.obstacle == 0 for c in contacts)
    with pytest.raises(ProblemError, match="planar obstacle") as e:
        clearance(d.points, 0.0005, [sph, Wall(np.array([[0, 0], [1, 0]]))])
    assert e.value.location == ("obstacles", 1)
    with pytest.raises(ProblemError, match="3-D obstacle"):
        obstacle_clearances(d.points[:, :2], 0.0005, [sph])
    bad = d.points.copy()
    bad[2, 1] = np.nan
    with pytest.raises(ProblemError, match="finite"):
        nearest_pairs(bad, 0.0005, [sph], 2)
    # a zero-length link is a point: its distance, no failure
    twice = np.vstack([d.points[:3], d.points[2:]])
    c = obstacle_clearances(twice, 0.0005, [sph, tube_mesh(_smooth3d(), 0.004, sides=8)])
    assert np.all(np.isfinite(c)) and c[0, 2] == pytest.approx(0.0015 - 0.001, abs=1e-12)


@pytest.mark.parametrize(
    ("make", "where"),
    [
        (lambda: Sphere((0, 0), 0.001), ("obstacles", "center_m")),
        (lambda: Sphere((0, 0, np.inf), 0.001), ("obstacles", "center_m")),
        (lambda: Sphere((0, 0, 0), 0.0), ("obstacles", "radius_m")),
        (lambda: Tube([[0, 0, 0]], 0.001), ("obstacles", "polyline_m")),
        (lambda: Tube([[0, 0, 0], [0, 1, np.nan]], 0.001), ("obstacles", "polyline_m", 1)),
        (lambda: Tube([[0, 0, 0], [0, 1, 0]], -1.0), ("obstacles", "radius_m")),
        (
            lambda: Lumen([[0, 0, 0], [0, 1, 0], [0, 2, 0]], [0.1, 0.1]),
            ("obstacles", "lumen", "radius_m"),
        ),
        (lambda: Lumen([[0, 0, 0], [0, 1, 0]], [0.1, 0.0]), ("obstacles", "lumen", "radius_m", 1)),
        (lambda: Lumen([[0, 0], [0, 1]], 0.1), ("obstacles", "lumen", "centerline_m")),
        # zero-length axis segments: two identical points, or a repeated one further on
        (lambda: Lumen([[0, 0, 0], [0, 0, 0]], 0.1), ("obstacles", "lumen", "centerline_m", 1)),
        (
            lambda: Lumen([[0, 0, 0], [0, -1, 0], [0, -1, 0], [0, -2, 0]], [0.1, 0.1, 0.2, 0.1]),
            ("obstacles", "lumen", "centerline_m", 2),
        ),
        (lambda: Tube([[0, 1, 0], [0, 1, 0]], 0.001), ("obstacles", "polyline_m", 1)),
        (lambda: Tube([[0, 0, 0], [0, 1, 0], [0, 1, 0]], 0.001), ("obstacles", "polyline_m", 2)),
        # radii that are not positive and finite
        (lambda: Tube([[0, 0, 0], [0, 1, 0]], np.nan), ("obstacles", "radius_m")),
        (lambda: Tube([[0, 0, 0], [0, 1, 0]], np.inf), ("obstacles", "radius_m")),
        (lambda: Tube([[0, 0, 0], [0, 1, 0]], 0.0), ("obstacles", "radius_m")),
        (lambda: Lumen([[0, 0, 0], [0, 1, 0]], -0.1), ("obstacles", "lumen", "radius_m")),
        (lambda: Lumen([[0, 0, 0], [0, 1, 0]], np.nan), ("obstacles", "lumen", "radius_m")),
        (
            lambda: Lumen([[0, 0, 0], [0, 1, 0]], [0.1, np.inf]),
            ("obstacles", "lumen", "radius_m", 1),
        ),
        (
            lambda: SurfaceMesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 3]]),
            ("obstacles", "mesh", "triangles", 0),
        ),
        (
            lambda: SurfaceMesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 1]]),
            ("obstacles", "mesh", "triangles", 0),
        ),
        (
            lambda: SurfaceMesh([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2]]),
            ("obstacles", "mesh", "triangles", 0),
        ),
        (
            lambda: SurfaceMesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2.5]]),
            ("obstacles", "mesh", "triangles", 0),
        ),
        (
            lambda: SurfaceMesh([[0, 0, 0], [1, 0, 0], [0, np.nan, 0]], [[0, 1, 2]]),
            ("obstacles", "mesh", "vertices_m", 2),
        ),
        (
            lambda: SurfaceMesh(
                [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], [[0, 1, 2], [1, 2, 3]]
            ),
            ("obstacles", "mesh", "triangles", 1),
        ),
    ],
)
def test_bad_obstacles_name_the_field(make, where) -> None:
    with pytest.raises(ProblemError) as e:
        make()
    assert e.value.location == where


# ------------------------------------------------------------------------------ meshes
def _cube(h: float) -> SurfaceMesh:
    """The cube [-h, h]^3, 12 outward-facing triangles."""
    V = h * np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    T = []
    for a, b, c, d in quads:
        T += [(a, b, c), (a, c, d)]
    return SurfaceMesh(V, np.array(T))


def _icosphere(radius: float, level: int, centre=(0.0, 0.0, 0.0)) -> SurfaceMesh:
    """A sphere's inscribed polyhedron: the icosahedron subdivided ``level`` times (outward)."""
    t = (1 + 5**0.5) / 2
    V = [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t], [0, -1, -t],
         [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]]  # fmt: skip
    F = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
         [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
         [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]]  # fmt: skip
    V = [np.array(v, float) / np.linalg.norm(v) for v in V]
    for _ in range(level):
        mids: dict[tuple[int, int], int] = {}

        def mid(i: int, j: int, mids: dict[tuple[int, int], int] = mids) -> int:
            key = (min(i, j), max(i, j))
            if key not in mids:
                m = V[i] + V[j]
                V.append(m / np.linalg.norm(m))
                mids[key] = len(V) - 1
            return mids[key]

        F = [f for a, b, c in F for f in ([a, mid(a, b), mid(c, a)], [b, mid(b, c), mid(a, b)],
             [c, mid(c, a), mid(b, c)], [mid(a, b), mid(b, c), mid(c, a)])]  # fmt: skip
    return SurfaceMesh(np.asarray(centre) + radius * np.array(V), np.array(F))


def _winding(mesh: SurfaceMesh, p: np.ndarray) -> np.ndarray:
    """Generalised winding numbers (P,) of a closed mesh at points p (solid angles, Van
    Oosterom and Strackee): 1 inside, 0 outside -- an inside test independent of normals."""
    V, T = mesh.vertices, mesh.triangles
    a = V[T[:, 0]][None] - p[:, None]
    b = V[T[:, 1]][None] - p[:, None]
    c = V[T[:, 2]][None] - p[:, None]
    la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
    num = np.einsum("pti,pti->pt", a, np.cross(b, c))
    den = la * lb * lc + np.einsum("pti,pti->pt", a, b) * lc
    den += np.einsum("pti,pti->pt", a, c) * lb + np.einsum("pti,pti->pt", b, c) * la
    return np.sum(2 * np.arctan2(num, den), axis=1) / (4 * np.pi)


def _brute_distance(mesh: SurfaceMesh, a: np.ndarray, b: np.ndarray) -> float:
    """The segment's distance to every triangle (NumPy kernel), least."""
    V, T = mesh.vertices, mesh.triangles
    n = len(T)
    return float(segment_triangle(np.repeat(a[None], n, 0), np.repeat(b[None], n, 0),
                                  V[T[:, 0]], V[T[:, 1]], V[T[:, 2]])[2].min())  # fmt: skip


def _brute_point_distance(mesh: SurfaceMesh, x: np.ndarray) -> np.ndarray:
    V, T = mesh.vertices, mesh.triangles
    out = np.empty(len(x))
    for i, p in enumerate(x):
        out[i] = point_triangle(np.repeat(p[None], len(T), 0), V[T[:, 0]], V[T[:, 1]], V[T[:, 2]])[
            1
        ].min()
    return out


def test_closed_cube_signed_distance_and_capsules_analytic() -> None:
    h = 0.002
    cube = _cube(h)
    assert cube.closed
    rng = np.random.default_rng(5)
    x = rng.uniform(-2.5 * h, 2.5 * h, size=(400, 3))
    sd, _ = cube.signed_distance(x)
    outside = np.linalg.norm(np.maximum(np.abs(x) - h, 0.0), axis=1)
    inside = np.min(h - np.abs(x), axis=1)
    want = np.where(np.all(np.abs(x) <= h, axis=1), -inside, outside)
    np.testing.assert_allclose(sd, want, atol=1e-15)
    r = 0.0003
    # beside a face, parallel to it: the distance to the face
    out = obstacle_clearances(np.array([[-h, 0.0, 1.5 * h], [h, 0.0, 1.5 * h]]), r, [cube])[0, 0]
    assert out == pytest.approx(0.5 * h - r, abs=1e-15)
    # poking in through the top face by 0.4 mm: the depth of its inner end
    poke = obstacle_clearances(
        np.array([[0.2 * h, 0.1 * h, 2 * h], [0.2 * h, 0.1 * h, h - 0.0004]]), r, [cube]
    )
    assert poke[0, 0] == pytest.approx(-0.0004 - r, abs=1e-12)
    # wholly inside, across the centre: its deepest point is the centre, h deep
    deep = np.array([[-0.3 * h, 0.0, 0.0], [0.3 * h, 0.0, 0.0]])
    assert obstacle_clearances(deep, r, [cube])[0, 0] == pytest.approx(-h - r, abs=1e-10)


def test_icosphere_sign_and_distance_against_brute_force() -> None:
    R = 0.004
    mesh = _icosphere(R, 3)  # 1280 triangles
    assert mesh.closed and len(mesh.triangles) == 1280
    rng = np.random.default_rng(11)
    x = rng.normal(size=(300, 3))
    x *= (R * rng.uniform(0.2, 1.6, size=300) / np.linalg.norm(x, axis=1))[:, None]
    sd, _ = mesh.signed_distance(x)
    wind = _winding(mesh, x)
    assert np.all(np.abs(wind - np.round(wind)) < 1e-6)
    np.testing.assert_array_equal(sd < 0, np.round(wind) == 1)
    np.testing.assert_allclose(np.abs(sd), _brute_point_distance(mesh, x), atol=1e-15)


@pytest.mark.parametrize("kind", ["icosphere", "lumen-wall"])
def test_mesh_clearance_of_random_links_matches_brute_force(kind: str) -> None:
    """Thousands of triangles, random links near and through the surface: the indexed query
    against every triangle (outside: the exact distance; across or inside: the least signed
    distance along the link, sampled densely, with the side from the winding number)."""
    rng = np.random.default_rng(2)
    r = 0.0002
    if kind == "icosphere":
        mesh = _icosphere(0.005, 4, centre=(0.002, -0.02, 0.001))  # 5120 triangles
        centre = np.array([0.002, -0.02, 0.001])
        ref = np.zeros((2, 3))
    else:
        C = _smooth3d(0.08, 60)
        mesh = tube_mesh(C, 0.003, sides=64)  # 7552 triangles, open, facing inward
        centre = None
        ref = np.array([[0.0, 0.0, 0.0], [0.0, -0.001, 0.0]])
    assert len(mesh.triangles) > 5000
    V, T = mesh.vertices, mesh.triangles
    v0 = V[T[:, 0]]
    fn = np.cross(V[T[:, 1]] - v0, V[T[:, 2]] - v0)
    n = 50
    if centre is not None:
        u = rng.normal(size=(n, 3))
        a = (
            centre
            + (0.005 * rng.uniform(0.6, 1.3, size=n) / np.linalg.norm(u, axis=1))[:, None] * u
        )
    else:
        k = rng.integers(5, 55, size=n)
        a = C[k] + rng.normal(scale=0.0016, size=(n, 3))
    b = a + rng.normal(scale=0.0012, size=(n, 3))
    pairs = [
        next(p for p in nearest_pairs(np.array([ref[0], a[i], b[i]]), r, [mesh], 2) if p.link == 1)
        for i in range(n)
    ]
    crossings = 0
    for i, p in enumerate(pairs):
        dist = _brute_distance(mesh, a[i], b[i])
        ts = np.linspace(0.0, 1.0, 401)
        xs = a[i] + ts[:, None] * (b[i] - a[i])
        sd = mesh.signed_distance(xs)[0]  # the indexed point query, checked above
        if kind == "icosphere":  # convex: outside iff beyond some face's plane
            allowed = np.any(np.einsum("pti,ti->pt", xs[:, None] - v0[None], fn) > 0.0, axis=1)
        else:  # the lumen's inside, where the insertion point is
            allowed = sd > 0
        if dist > 0 and (allowed.all() or kind == "lumen-wall"):
            assert p.clearance == pytest.approx(dist - r, abs=1e-15)
        else:
            crossings += 1
            sampled = np.where(allowed, 1.0, -1.0) * np.abs(sd)
            spacing = np.linalg.norm(b[i] - a[i]) / 400  # sd is 1-Lipschitz along the link
            assert p.clearance <= min(sampled.min(), 0.0) - r + 1e-12
            assert p.clearance >= sampled.min() - r - spacing
            # the depth at the pair's point, against every triangle
            x = a[i] + p.t * (b[i] - a[i])
            depth = _brute_point_distance(mesh, x[None])[0]
            assert p.clearance == pytest.approx(-depth - r, abs=1e-15)
    assert crossings >= 10


def test_dense_and_indexed_mesh_queries_agree(monkeypatch: pytest.MonkeyPatch) -> None:
    import solvers.geometry as geometry
    import solvers.path as path_module

    mesh = _icosphere(0.004, 2)
    rng = np.random.default_rng(4)
    pts = np.cumsum(rng.normal(scale=0.0015, size=(30, 3)), axis=0)
    monkeypatch.setattr(geometry, "_DENSE_PAIRS", 10**9)
    dense = nearest_pairs(pts, 0.0003, [mesh], 29)
    monkeypatch.setattr(geometry, "_DENSE_PAIRS", 0)
    path_module._TERMS_CACHE.clear()  # the same shape again: answer it anew
    indexed = nearest_pairs(pts, 0.0003, [mesh], 29)
    for p, q in zip(dense, indexed, strict=True):
        assert (p.link, p.obstacle) == (q.link, q.obstacle)
        assert p.clearance == pytest.approx(q.clearance, abs=1e-15)


def test_mesh_normals_are_the_clearance_gradient() -> None:
    mesh = _icosphere(0.004, 3, centre=(0.0, -0.012, 0.0))
    rng = np.random.default_rng(8)
    checked = deep = 0
    while checked < 30:
        c = np.array([0.0, -0.012, 0.0])
        u = rng.normal(size=3)
        a = c + u / np.linalg.norm(u) * rng.uniform(0.0035, 0.006)
        b = a + rng.normal(scale=0.0015, size=3)
        pts = np.array([[0.0, 0.0, 0.0], a, b])
        (p,) = [q for q in nearest_pairs(pts, 0.0002, [mesh], 2) if q.link == 1]
        fd = _fd_normal(mesh, pts[1:], 0.0002, 0, h=1e-9)
        if abs(p.clearance + 0.0002) < 1e-7:  # touching: the clearance has a corner there
            continue
        x = a + p.t * (b - a)
        g_before = mesh.signed_distance((x - 1e-3 * (b - a))[None])[1]
        g_after = mesh.signed_distance((x + 1e-3 * (b - a))[None])[1]
        if np.abs(g_before - g_after).max() > 1e-6:
            continue  # deepest on a ridge of the inside distance (two faces as near): a corner
        np.testing.assert_allclose(p.normal, fd, atol=1e-5)
        checked += 1
        deep += p.clearance < -0.0002
    assert deep >= 5


def test_open_and_capped_lumen_walls() -> None:
    C = np.array([[0.0, 0.001, 0.0], [0.0, -0.01, 0.0], [0.0, -0.02, 0.002], [0.0, -0.03, 0.004]])
    wall = tube_mesh(C, 0.003, sides=32)
    capped = tube_mesh(C, 0.003, sides=32, caps=True)
    assert not wall.closed and capped.closed
    r = 0.0003
    inside = np.array([[0.0, 0.0, 0.0], [0.0, -0.008, 0.001], [0.0, -0.016, 0.0015]])
    for mesh in (wall, capped):
        c = obstacle_clearances(inside, r, [mesh])[0]
        assert np.all(c > 0.0) and np.all(c < 0.003 - r)
    # a link through the wall: as deep as its far end is beyond it (4.5 mm off the
    # centreline, the 32-gon's faces 3 cos(pi/32) to 3 mm from it)
    through = np.array([[0.0, 0.0, 0.0], [0.0, -0.008, 0.0], [0.0045, -0.0085, 0.0]])
    c = obstacle_clearances(through, r, [wall])[0]
    assert -(0.0045 - 0.003 * math.cos(math.pi / 32)) - r - 1e-12 <= c[1] <= -0.0015 - r + 1e-12
    # an open wall: passing round its free end is no crossing; capped it is
    round_end = np.array(
        [[0.0, 0.0, 0.0], [0.0, 0.001, 0.0], [0.0, 0.002, 0.005], [0.0, 0.0005, 0.006]]
    )
    assert obstacle_clearances(round_end, 0.0001, [wall])[0].min() > 0.0
    assert obstacle_clearances(round_end, 0.0001, [capped])[0].min() < -0.0001
    # a closed lumen facing outward (the STL convention) encloses the insertion point: the
    # tentacle would have to stay outside it
    outward = SurfaceMesh(capped.vertices, capped.triangles[:, ::-1])
    assert outward.closed and outward.encloses() and not capped.encloses()
    assert not wall.encloses()
    assert obstacle_clearances(inside, r, [outward])[0].max() < -r
    # ... and a problem stated that way is refused for that reason, at that obstacle
    with pytest.raises(ProblemError, match="lies inside obstacle 1, a closed") as e:
        check_not_enclosed(inside, [capped, outward])
    assert e.value.location == ("obstacles", 1)
    check_not_enclosed(inside, [capped, wall])
    check_not_enclosed(inside + np.array([0.0, 0.0, 0.01]), [outward])  # outside it
    # tube_mesh's own input checks
    with pytest.raises(ProblemError, match="repeats a point"):
        tube_mesh(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, -0.01, 0.0]]), 0.003)
    with pytest.raises(ProblemError, match="at least 3 sides"):
        tube_mesh(C, 0.003, sides=2)
    with pytest.raises(ProblemError, match="positive"):
        tube_mesh(C, [0.003, 0.003, -0.001, 0.003])


def test_obstacles_survive_pickling_and_duck_typed_spheres() -> None:
    """The service solves in worker processes: obstacles (with their indices) pickle, and
    answer the same after."""
    import pickle
    from types import SimpleNamespace

    from solvers.path import as_obstacles

    d, _ = desired_from_points(_smooth3d(), Tentacle(n_segments=4), E3)
    obstacles = [
        Sphere((0.004, -0.02, 0.0), 0.002),
        Tube(np.add(_smooth3d()[::9], [0.004, 0.0, 0.0]), 0.001),
        Lumen(_smooth3d()[::5], np.linspace(0.004, 0.003, len(_smooth3d()[::5]))),
        tube_mesh(_smooth3d(), 0.004, sides=12),
    ]
    again = pickle.loads(pickle.dumps(obstacles))
    np.testing.assert_array_equal(
        obstacle_clearances(d.points, 0.0005, again),
        obstacle_clearances(d.points, 0.0005, obstacles),
    )
    (s,) = as_obstacles([SimpleNamespace(center=[0.0, -0.01, 0.002], radius=0.001)])
    assert isinstance(s, Sphere) and s.center == (0.0, -0.01, 0.002)
    with pytest.raises(ProblemError) as e:
        as_obstacles([obstacles[0], SimpleNamespace(center=[0.0, -0.01, 0.002], radius=-1.0)])
    assert e.value.location == ("obstacles", 1)


def test_repeated_queries_are_answered_from_the_cache_unchanged() -> None:
    import solvers.path as path_module

    mesh = tube_mesh(_smooth3d(), 0.004, sides=16)
    d, _ = desired_from_points(_smooth3d(), Tentacle(n_segments=4, links_per_segment=2), E3)
    path_module._TERMS_CACHE.clear()
    first = obstacle_clearances(d.points, 0.0005, [mesh])
    pairs = nearest_pairs(d.points, 0.0005, [mesh], 3)
    assert len(path_module._TERMS_CACHE) == 1  # the pairs came from the same answer
    first[...] = 0.0  # a caller's copy: the cached answer stays
    again = obstacle_clearances(d.points, 0.0005, [mesh])
    path_module._TERMS_CACHE.clear()
    np.testing.assert_array_equal(again, obstacle_clearances(d.points, 0.0005, [mesh]))
    assert pairs[0].clearance == again.min()
    # another radius or another shape is another question
    assert obstacle_clearances(d.points, 0.0006, [mesh]).min() == pytest.approx(again.min() - 1e-4)


@pytest.mark.parametrize("kind", ["tube", "lumen", "lumen-varying"])
def test_polyline_obstacles_indexed_and_dense_agree(
    kind: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Long polylines go through the spatial index; short ones are compared pair by pair:
    both must give the same clearances, points and normals."""
    import solvers.geometry as geometry
    import solvers.path as path_module

    C = _smooth3d(0.08, 400)
    rng = np.random.default_rng(12)
    if kind == "tube":
        obstacle = Tube(C + rng.normal(scale=1e-4, size=C.shape), 0.0008)
    else:
        radius = 0.003 if kind == "lumen" else 0.002 + 0.002 * rng.uniform(size=len(C))
        obstacle = Lumen(C, radius)
    pts = C[::6][:40] + rng.normal(scale=0.0015, size=(40, 3))
    answers = []
    for dense, compiled in ((10**12, 10**12), (0, 0)):
        monkeypatch.setattr(geometry, "_DENSE_PAIRS", dense)
        monkeypatch.setattr(geometry, "_DENSE_COMPILED", compiled)
        path_module._TERMS_CACHE.clear()
        answers.append(nearest_pairs(pts, 0.0003, [obstacle], 39))
    for p, q in zip(*answers, strict=True):
        assert p.link == q.link and p.t == pytest.approx(q.t, abs=1e-12)
        assert p.clearance == pytest.approx(q.clearance, abs=1e-15)
        np.testing.assert_allclose(p.normal, q.normal, atol=1e-12)


def test_mesh_of_mixed_triangle_sizes_matches_brute_force(monkeypatch: pytest.MonkeyPatch) -> None:
    """Triangles from 0.1 mm to 40 mm in one mesh (one index tree per size class): the
    indexed distance equals the distance to every triangle."""
    import solvers.geometry as geometry
    import solvers.path as path_module

    big = np.array([[-0.02, -0.04, 0.0], [0.02, -0.04, 0.0], [0.02, 0.0, 0.0], [-0.02, 0.0, 0.0]])
    g = np.linspace(0.0, 0.004, 41)
    X, Y = np.meshgrid(g, g - 0.03)
    fine = np.c_[X.ravel(), Y.ravel(), np.full(X.size, 0.006)]
    V = np.vstack([big, fine])
    T = [[0, 1, 2], [0, 2, 3]]
    for i in range(40):
        for j in range(40):
            a = 4 + i * 41 + j
            T += [[a, a + 1, a + 42], [a, a + 42, a + 41]]
    mesh = SurfaceMesh(V, np.array(T))
    assert len(mesh._index.classes) >= 2  # the big pair apart from the fine patch
    monkeypatch.setattr(geometry, "_DENSE_PAIRS", 0)
    rng = np.random.default_rng(9)
    checked = 0
    for _ in range(60):
        a = rng.uniform([-0.01, -0.035, 0.001], [0.01, -0.01, 0.012])
        b = a + rng.normal(scale=0.002, size=3)
        if min(a[2], b[2]) <= 0.0 or (min(a[2], b[2]) - 0.006) * (max(a[2], b[2]) - 0.006) <= 0:
            continue  # crossing a sheet: the depth, not the distance
        path_module._TERMS_CACHE.clear()
        got = obstacle_clearances(np.array([[0.0, 0.0, 0.003], a, b]), 0.0001, [mesh])[0, 1]
        assert got == pytest.approx(_brute_distance(mesh, a, b) - 0.0001, abs=1e-15)
        checked += 1
    assert checked >= 30
