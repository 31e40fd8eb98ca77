"""Desired path -> desired rigid-link chain; obstacles (circles, walls) and clearance.

A path is a polyline in metres from the insertion point (the origin). The desired chain puts
its joints on the path, consecutive joints one link length apart (chords), so the desired
absolute angle of link j is the direction of chord j measured from ``e_ins``. With
follow-the-leader insertion the desired shape at step k is the first ``k L`` links of it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from .errors import ProblemError
from .model import MAX_SEGMENTS, Environment, FloatArray, Tentacle, cross2, kinematics
from .result import Contact

ORIGIN_TOLERANCE = 1e-6  # [m] a path must start this close to the insertion point
VALIDITY_LIMIT_RAD = math.radians(15.0)  # the paper saw the rigid-link model fail beyond this
MAX_PATH_POINTS = 10_000


@dataclass(frozen=True, slots=True)
class Obstacle:
    """A circular obstacle: centre (2,) [m] in the insertion frame, radius [m]."""

    center: tuple[float, float]
    radius: float

    def __post_init__(self) -> None:
        c = np.asarray(self.center, dtype=float)
        if c.shape != (2,) or not np.all(np.isfinite(c)):
            raise ProblemError("obstacle centre must be two finite numbers", ("obstacles",))
        if not (math.isfinite(self.radius) and self.radius > 0):
            raise ProblemError("obstacle radius must be positive and finite", ("obstacles",))


Circle = Obstacle


@dataclass(frozen=True, slots=True, eq=False)
class Wall:
    """A thin wall: a polyline (m, 2) [m], m >= 2, e.g. a lumen boundary from segmentation.

    Its clearance to the tentacle is the distance from the tentacle's axis to the nearest
    wall segment minus the tentacle radius (the wall itself has no thickness).
    """

    points: FloatArray

    def __post_init__(self) -> None:
        try:
            P = np.array(self.points, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ProblemError("wall points must be numbers", ("obstacles",)) from exc
        if P.ndim != 2 or P.shape[1] != 2 or len(P) < 2:
            raise ProblemError("a wall needs at least two [x, y] points", ("obstacles",))
        if not np.all(np.isfinite(P)):
            raise ProblemError("wall points must be finite", ("obstacles",))
        P.setflags(write=False)
        object.__setattr__(self, "points", P)


ObstacleLike = Obstacle | Wall


def as_obstacles(obstacles: object) -> tuple[ObstacleLike, ...]:
    """The obstacles as this module's types (walls and circles as they are; anything with
    ``.center`` and ``.radius`` as a circle), or ProblemError naming the offending one."""
    out: list[ObstacleLike] = []
    for i, o in enumerate(tuple(obstacles)):  # type: ignore[call-overload]
        if isinstance(o, Wall | Obstacle):
            out.append(o)
            continue
        try:
            c = np.asarray(o.center, dtype=np.float64)
            out.append(Obstacle(center=(float(c[0]), float(c[1])), radius=float(o.radius)))
        except ProblemError as exc:
            raise ProblemError(str(exc), ("obstacles", i)) from exc
        except (AttributeError, TypeError, ValueError, IndexError) as exc:
            raise ProblemError(
                "an obstacle needs .center (2,) [m] and .radius [m], or is a Wall",
                ("obstacles", i),
            ) from exc
    return tuple(out)


@dataclass(frozen=True, slots=True)
class DesiredPath:
    """The desired final chain: joint_angles (N,) [rad] position-indexed, points (N+1, 2) [m]."""

    joint_angles: FloatArray
    points: FloatArray

    def at_step(self, step: int, links_per_segment: int) -> FloatArray:
        """Desired joint angles at insertion step k (follow-the-leader): the first k L."""
        return self.joint_angles[: step * links_per_segment]


def _as_points(points: object) -> FloatArray:
    try:
        P = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ProblemError("path points must be numbers", ("path", "points_m")) from exc
    if P.ndim != 2 or P.shape[1] != 2:
        raise ProblemError("path points must be a list of [x, y] pairs", ("path", "points_m"))
    if len(P) < 2:
        raise ProblemError("a path needs at least two points", ("path", "points_m"))
    if len(P) > MAX_PATH_POINTS:
        raise ProblemError(
            f"a path may have at most {MAX_PATH_POINTS} points", ("path", "points_m")
        )
    bad = np.flatnonzero(~np.all(np.isfinite(P), axis=1))
    if bad.size:
        raise ProblemError("path points must be finite", ("path", "points_m", int(bad[0])))
    if np.linalg.norm(P[0]) > ORIGIN_TOLERANCE:
        raise ProblemError(
            "the path must start at the insertion point (0, 0); "
            f"it starts at ({P[0, 0]:.6g}, {P[0, 1]:.6g}) m",
            ("path", "points_m", 0),
        )
    return P


def chord_walk(P: FloatArray, h: float, max_chords: int) -> FloatArray:
    """Joints on the polyline P, consecutive ones exactly h apart (Euclidean), from P[0].

    Returns (m+1, 2) joint positions, m <= max_chords the number of whole chords that fit.
    Each next joint is the first point of the polyline, beyond the current one, on the circle
    of radius h around the current joint.
    """
    joints = [P[0].copy()]
    seg, t = 0, 0.0  # current location on the polyline: P[seg] + t (P[seg+1] - P[seg])
    while len(joints) <= max_chords:
        c = joints[-1]
        found = False
        while seg < len(P) - 1:
            a, b = P[seg], P[seg + 1]
            d = b - a
            dd = float(d @ d)
            if dd == 0.0:
                seg, t = seg + 1, 0.0
                continue
            # solve |a + s d - c| = h for the largest root s >= t (leaving the circle)
            f = a - c
            bq = float(f @ d)
            cq = float(f @ f) - h * h
            disc = bq * bq - dd * cq
            if disc >= 0.0:
                s = (-bq + math.sqrt(disc)) / dd
                if t - 1e-12 <= s <= 1.0 + 1e-12:
                    s = min(max(s, t), 1.0)
                    joints.append(a + s * d)
                    t = s
                    found = True
                    break
            seg, t = seg + 1, 0.0
        if not found:
            break
    return np.asarray(joints)


def _angles_from_joints(J: FloatArray, e_ins: FloatArray) -> FloatArray:
    d = np.diff(J, axis=0)
    theta = np.arctan2(cross2(np.broadcast_to(e_ins, d.shape), d), d @ e_ins)
    q = np.diff(theta, prepend=0.0)
    return (q + np.pi) % (2 * np.pi) - np.pi  # relative angles in (-pi, pi]


def desired_from_points(
    points: object,
    tentacle: Tentacle,
    environment: Environment,
    *,
    n_segments: int | None = None,
) -> tuple[DesiredPath, Tentacle]:
    """Build the desired chain from a polyline [m] starting at the insertion point.

    n_segments: number of segments to insert; None takes as many whole segments as the
    path's length allows. Returns the desired chain and the tentacle with n_segments set.

    Raises ProblemError: malformed or non-finite points, a path not starting at the origin,
    shorter than one segment, or too short for the requested n_segments.
    """
    P = _as_points(points)
    L = tentacle.links_per_segment
    h = tentacle.link_length
    limit = (n_segments if n_segments is not None else MAX_SEGMENTS) * L
    J = chord_walk(P, h, limit)
    m = len(J) - 1
    n_fit = m // L
    if n_fit < 1:
        length = float(np.sum(np.linalg.norm(np.diff(P, axis=0), axis=1)))
        raise ProblemError(
            f"the path ({length * 1e3:.3g} mm) is shorter than one segment "
            f"({tentacle.segment_length * 1e3:.3g} mm)",
            ("path", "points_m"),
        )
    if n_segments is not None and n_fit < n_segments:
        raise ProblemError(
            f"the path holds only {n_fit} segments of {tentacle.segment_length * 1e3:.3g} mm, "
            f"{n_segments} were asked for",
            ("tentacle", "n_segments"),
        )
    n = n_segments if n_segments is not None else n_fit
    t = replace(tentacle, n_segments=n)
    J = J[: n * L + 1]
    q = _angles_from_joints(J, environment.e_ins)
    return DesiredPath(joint_angles=q, points=kinematics(q, h, environment.e_ins).p), t


def desired_from_angles(
    joint_angles: object, tentacle: Tentacle, environment: Environment
) -> tuple[DesiredPath, Tentacle]:
    """Desired chain from relative joint angles [rad], position-indexed from the insertion point.

    The count must be a multiple of links_per_segment; n_segments is set from it.
    """
    try:
        q = np.asarray(joint_angles, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ProblemError("joint angles must be numbers", ("path", "joint_angles_rad")) from exc
    if q.ndim != 1 or q.size == 0:
        raise ProblemError("joint angles must be a non-empty list", ("path", "joint_angles_rad"))
    bad = np.flatnonzero(~np.isfinite(q))
    if bad.size:
        raise ProblemError("joint angles must be finite", ("path", "joint_angles_rad", int(bad[0])))
    if np.any(np.abs(q) > np.pi):
        raise ProblemError("joint angles must lie in [-pi, pi]", ("path", "joint_angles_rad"))
    L = tentacle.links_per_segment
    if q.size % L:
        raise ProblemError(
            f"{q.size} joint angles do not make whole segments of {L} links",
            ("path", "joint_angles_rad"),
        )
    n = q.size // L
    if n > MAX_SEGMENTS:
        raise ProblemError(f"at most {MAX_SEGMENTS} segments", ("path", "joint_angles_rad"))
    t = replace(tentacle, n_segments=n)
    return DesiredPath(joint_angles=q, points=kinematics(q, t.link_length, environment.e_ins).p), t


def _point_segment_distance(P: FloatArray, a: FloatArray, b: FloatArray) -> FloatArray:
    """|P - closest point of segment ab|, broadcasting P (..., 2) against a, b (..., 2) [m]."""
    ab = b - a
    L2 = np.maximum(np.sum(ab * ab, axis=-1), 1e-300)
    t = np.clip(np.sum((P - a) * ab, axis=-1) / L2, 0.0, 1.0)
    return np.linalg.norm(P - (a + t[..., None] * ab), axis=-1)


def segment_distances(a: FloatArray, b: FloatArray, c: FloatArray, d: FloatArray) -> FloatArray:
    """Exact distance [m] between segments a_i b_i and c_j d_j for all pairs: (N, M).

    Two planar segments either cross (distance 0) or are closest at an end point of one of
    them, so the distance is 0 on a proper or touching intersection and otherwise the least
    of the four end-point-to-segment distances.
    """
    A, Bp = a[:, None, :], b[:, None, :]
    Cw, D = c[None, :, :], d[None, :, :]
    dist = np.minimum(
        np.minimum(_point_segment_distance(A, Cw, D), _point_segment_distance(Bp, Cw, D)),
        np.minimum(_point_segment_distance(Cw, A, Bp), _point_segment_distance(D, A, Bp)),
    )
    # crossing test: c and d on opposite sides of ab, and a and b on opposite sides of cd
    d1 = cross2(Bp - A, Cw - A)
    d2 = cross2(Bp - A, D - A)
    d3 = cross2(D - Cw, A - Cw)
    d4 = cross2(D - Cw, Bp - Cw)
    crossing = (d1 * d2 < 0.0) & (d3 * d4 < 0.0)
    return np.where(crossing, 0.0, dist)


def obstacle_clearances(
    points: FloatArray, radius: float, obstacles: tuple[ObstacleLike, ...] | list[ObstacleLike]
) -> FloatArray:
    """Surface clearance [m] of every link to every obstacle: (O, N), O obstacles, N links.

    Each link is a capsule of the tentacle's ``radius`` around segment p_{j-1} p_j. To a
    circle: dist(centre, segment) - radius - circle radius. To a wall: the least distance
    between the segment and the wall's segments, minus radius.
    """
    a, b = points[:-1], points[1:]
    out = np.empty((len(obstacles), len(a)))
    for o, obs in enumerate(obstacles):
        if isinstance(obs, Wall):
            W = obs.points
            out[o] = segment_distances(a, b, W[:-1], W[1:]).min(axis=1) - radius
        else:
            c = np.asarray(obs.center, dtype=float)
            out[o] = _point_segment_distance(c[None, :], a, b) - radius - obs.radius
    return out


@dataclass(frozen=True, slots=True)
class NearestPair:
    """The nearest point of a link to an obstacle, for linearising its clearance.

    link: 0-based link index; t: position of the nearest point on the link's axis
    (p_link + t (p_link+1 - p_link)); clearance [m]; normal (2,): the unit direction in which
    moving the nearest point raises the clearance (d clearance = normal . dP).
    """

    obstacle: int
    link: int
    t: float
    clearance: float
    normal: FloatArray


def _closest_on_segments(
    a: FloatArray, b: FloatArray, c: FloatArray, d: FloatArray
) -> tuple[float, float, FloatArray, FloatArray]:
    """Closest points of segments ab and cd: (t on ab, distance, point on ab, point on cd)."""
    best = (math.inf, 0.0, a, c)
    for P, on_ab in ((a, True), (b, True), (c, False), (d, False)):
        if on_ab:
            u = d - c
            s = float(np.clip((P - c) @ u / max(float(u @ u), 1e-300), 0.0, 1.0))
            Q = c + s * u
            dist = float(np.linalg.norm(P - Q))
            t = 0.0 if P is a else 1.0
            cand = (dist, t, P, Q)
        else:
            u = b - a
            t = float(np.clip((P - a) @ u / max(float(u @ u), 1e-300), 0.0, 1.0))
            Q = a + t * u
            cand = (float(np.linalg.norm(P - Q)), t, Q, P)
        if cand[0] < best[0]:
            best = cand
    dist, t, P, Q = best
    return t, dist, P, Q


def nearest_pairs(
    points: FloatArray,
    radius: float,
    obstacles: tuple[ObstacleLike, ...] | list[ObstacleLike],
    count: int,
) -> list[NearestPair]:
    """Each obstacle's nearest link, for the ``count`` obstacles nearest the chain, with
    what linearises their clearance.

    For a circle the normal points from its centre to the nearest point of the link's axis.
    For a wall it points from the wall's nearest point to the link's; where the link crosses
    the wall (distance 0) it is the wall segment's normal on the insertion point's side (the
    tentacle must stay on the side it starts).
    """
    if not obstacles or count <= 0:
        return []
    dist = obstacle_clearances(points, radius, obstacles)
    worst = np.argmin(dist, axis=1)  # each obstacle's nearest link
    order = np.argsort(dist[np.arange(len(obstacles)), worst])[:count]
    out = []
    for o in order:
        o, j = int(o), int(worst[o])
        a, b = points[j], points[j + 1]
        obs = obstacles[o]
        if isinstance(obs, Wall):
            W = obs.points
            seg = int(np.argmin(segment_distances(a[None], b[None], W[:-1], W[1:])[0]))
            t, gap, P, Q = _closest_on_segments(a, b, W[seg], W[seg + 1])
            if gap > 1e-12:
                normal = (P - Q) / gap
            else:
                w = W[seg + 1] - W[seg]
                normal = np.array([-w[1], w[0]]) / max(float(np.linalg.norm(w)), 1e-300)
                if float(normal @ (points[0] - W[seg])) < 0:
                    normal = -normal
        else:
            centre = np.asarray(obs.center, dtype=float)
            ab = b - a
            t = float(np.clip((centre - a) @ ab / max(float(ab @ ab), 1e-300), 0.0, 1.0))
            P = a + t * ab
            gap = float(np.linalg.norm(P - centre))
            normal = (P - centre) / gap if gap > 1e-15 else np.array([1.0, 0.0])
        out.append(NearestPair(int(o), int(j), t, float(dist[o, j]), normal))
    return out


def clearance(
    points: FloatArray,
    radius: float,
    obstacles: tuple[ObstacleLike, ...] | list[ObstacleLike],
    margin: float = 0.0,
) -> tuple[float, tuple[Contact, ...]]:
    """Smallest surface clearance [m] between the chain's links and the obstacles.

    ``points`` (N+1, 2) [m] are the chain's joints; see ``obstacle_clearances`` for the
    geometry. Returns (min clearance, contacts), where a contact is a link-obstacle pair
    closer than ``margin`` [m] (the request's ``min_clearance_m``; 0: overlap), and the
    clearance is inf without obstacles. Contact.link is 1-based, Contact.obstacle 0-based.
    """
    if not obstacles:
        return math.inf, ()
    dist = obstacle_clearances(points, radius, obstacles)
    o_idx, l_idx = np.nonzero(dist < margin)
    contacts = tuple(
        Contact(obstacle=int(o), link=int(j) + 1, clearance=float(dist[o, j]))
        for o, j in zip(o_idx, l_idx, strict=True)
    )
    return float(dist.min()), contacts
