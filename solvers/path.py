"""Desired path -> desired rigid-link chain; obstacles and clearance, in the plane and in 3-D.

A path is a polyline in metres from the insertion point (the origin). The desired chain puts
its joints on the path, consecutive joints one link length apart (chords), so the desired
absolute angle of link j is the direction of chord j measured from ``e_ins``. With
follow-the-leader insertion the desired shape at step k is the first ``k L`` links of it.

In 3-D (a ``SpatialEnvironment``) the chords are found the same way; the desired link
orientations are the minimal-twist (parallel-transport) frames along them: R_j is R_{j-1}
turned by the least rotation taking chord j-1 onto chord j (R_{-1} = I, chord -1 = e_ins),
so every joint rotation phi_j is a pure bend (no component along e_ins). The desired shape's
twist is free (errors are on positions only); these frames are one representative.

Planar obstacles are ``Obstacle`` (circle) and ``Wall``; 3-D ones (``solvers.geometry``)
``Sphere``, ``Tube``, ``Lumen`` and ``SurfaceMesh``. The clearance functions take (N+1, 2) or
(N+1, 3) points and the obstacles of that dimension.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from dataclasses import dataclass, replace

import numpy as np

from . import geometry
from ._path_kernels import segment_pairs as _compiled_pairs
from .errors import ProblemError
from .geometry import Lumen, Sphere, SurfaceMesh, Tube
from .model import MAX_SEGMENTS, Environment, FloatArray, Tentacle, cross2, kinematics
from .result import Contact
from .spatial import SpatialEnvironment, so3_exp

ORIGIN_TOLERANCE = 1e-6  # [m] a path must start this close to the insertion point
VALIDITY_LIMIT_RAD = math.radians(15.0)  # the paper saw the rigid-link model fail beyond this
MAX_PATH_POINTS = 10_000
# [-] fraction of a segment: this much of a path left over past the last whole segment (or
# missing before the next) is taken as the path's end, not as a part to follow or to warn
# about. Planning tools often overrun a target a little, and chords on a curve are shorter
# than its arc; a tenth of a segment (1.4 mm by default) absorbs both.
END_TOLERANCE = 0.1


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


ObstacleLike = Obstacle | Wall | Sphere | Tube | Lumen | SurfaceMesh
PLANAR_OBSTACLES = (Obstacle, Wall)


def as_obstacles(obstacles: object) -> tuple[ObstacleLike, ...]:
    """The obstacles as this module's types (walls, circles and the 3-D obstacles as they are;
    anything with ``.center`` and ``.radius`` as a circle, or a sphere if its centre has three
    components), or ProblemError naming the offending one."""
    out: list[ObstacleLike] = []
    for i, o in enumerate(tuple(obstacles)):  # type: ignore[call-overload]
        if isinstance(o, PLANAR_OBSTACLES + geometry.SPATIAL_OBSTACLES):
            out.append(o)
            continue
        try:
            c = np.asarray(o.center, dtype=np.float64)
            if c.shape == (3,):
                centre = (float(c[0]), float(c[1]), float(c[2]))
                out.append(Sphere(center=centre, radius=float(o.radius)))
            else:
                out.append(Obstacle(center=(float(c[0]), float(c[1])), radius=float(o.radius)))
        except ProblemError as exc:
            raise ProblemError(str(exc), ("obstacles", i)) from exc
        except (AttributeError, TypeError, ValueError, IndexError) as exc:
            raise ProblemError(
                "an obstacle needs .center (2,) or (3,) [m] and .radius [m], or is a Wall, "
                "Tube, Lumen or SurfaceMesh",
                ("obstacles", i),
            ) from exc
    return tuple(out)


@dataclass(frozen=True, slots=True)
class DesiredPath:
    """The desired final chain: joint_angles (N,) [rad] position-indexed, points (N+1, 2) [m];
    in 3-D joint_angles are the joint rotation vectors phi (N, 3) [rad] (body frame of the
    previous link, DESIGN.md section 8) of the minimal-twist frames, points (N+1, 3) [m] and
    orientations (N, 3, 3) the links' R_j (body to world).

    notes: sentences for the user about how the path was turned into the chain (a part of
    the path not followed, a straight extension past its end), to be reported as warnings;
    extension [m]: how far the chain runs straight on past the path's end point (0: it ends
    on the path).
    """

    joint_angles: FloatArray
    points: FloatArray
    notes: tuple[str, ...] = ()
    extension: float = 0.0
    orientations: FloatArray | None = None

    @property
    def dim(self) -> int:
        """2 (planar) or 3."""
        return int(self.points.shape[1])

    def at_step(self, step: int, links_per_segment: int) -> FloatArray:
        """Desired joint angles at insertion step k (follow-the-leader): the first k L (rows
        of phi in 3-D)."""
        return self.joint_angles[: step * links_per_segment]


def _fmt(p: FloatArray) -> str:
    """A point for a message: (x, y) or (x, y, z) [m]."""
    return "(" + ", ".join(f"{float(v):.4g}" for v in p) + ")"


def _as_points(points: object, dim: int = 2) -> FloatArray:
    try:
        P = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ProblemError("path points must be numbers", ("path", "points_m")) from exc
    if P.ndim != 2 or P.shape[1] != dim:
        raise ProblemError(
            "path points must be a list of [x, y] pairs"
            if dim == 2
            else "path points must be a list of [x, y, z] triples (a 3-D environment)",
            ("path", "points_m"),
        )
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
        origin = "(0, 0)" if dim == 2 else "(0, 0, 0)"
        start = ", ".join(f"{float(v):.6g}" for v in P[0])
        raise ProblemError(
            f"the path must start at the insertion point {origin}; it starts at ({start}) m",
            ("path", "points_m", 0),
        )
    return P


class SegmentLimitError(ProblemError):
    """The path needs more segments than may be designed (a server limit, or a unit mistake:
    a path in millimetres read as metres)."""


def chord_walk(P: FloatArray, h: float, max_chords: int) -> FloatArray:
    """Joints on the polyline P, consecutive ones exactly h apart (Euclidean), from P[0].

    Returns (m+1, dim) joint positions, m <= max_chords the number of whole chords that fit
    (P (M, 2) or (M, 3): the walk is the same in the plane and in space).
    Each next joint is the first point of the polyline, beyond the current one, on the circle
    of radius h around the current joint.
    """
    return _walk(P, h, max_chords)[0]


def _walk(P: FloatArray, h: float, max_chords: int) -> tuple[FloatArray, FloatArray]:
    """``chord_walk`` that also returns the arclength [m] along P of every joint, (m+1,)."""
    lengths = np.linalg.norm(np.diff(P, axis=0), axis=1)
    start_of = np.concatenate([[0.0], np.cumsum(lengths)])  # arclength of each vertex [m]
    joints = [P[0].copy()]
    arclengths = [0.0]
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
                    arclengths.append(float(start_of[seg] + s * lengths[seg]))
                    t = s
                    found = True
                    break
            seg, t = seg + 1, 0.0
        if not found:
            break
    return np.asarray(joints), np.asarray(arclengths)


def _extended(P: FloatArray, length: float) -> FloatArray:
    """P with one more vertex ``length`` [m] straight on from its end, along the direction
    of its last segment of non-zero length."""
    d = np.diff(P, axis=0)
    norms = np.linalg.norm(d, axis=1)
    last = int(np.flatnonzero(norms > 0.0)[-1])  # _as_points: the path has a length
    return np.vstack([P, P[-1] + length * d[last] / norms[last]])


def _angles_from_joints(J: FloatArray, e_ins: FloatArray) -> FloatArray:
    d = np.diff(J, axis=0)
    theta = np.arctan2(cross2(np.broadcast_to(e_ins, d.shape), d), d @ e_ins)
    q = np.diff(theta, prepend=0.0)
    return (q + np.pi) % (2 * np.pi) - np.pi  # relative angles in (-pi, pi]


def _mm(x: float) -> str:
    return f"{x * 1e3:.1f} mm"


def minimal_rotation(u: FloatArray, v: FloatArray, fallback_axis: FloatArray) -> FloatArray:
    """The rotation vector (3,) [rad] of the least rotation taking unit u onto unit v (axis
    u x v, angle atan2(|u x v|, u . v)); for v = -u a half turn about ``fallback_axis`` (a
    unit vector normal to u)."""
    w = np.cross(u, v)
    s = float(np.linalg.norm(w))
    c = float(u @ v)
    if s > 1e-300:
        return math.atan2(s, c) * w / s
    return np.zeros(3) if c > 0.0 else math.pi * fallback_axis


def transported_frames(J: FloatArray, e_ins: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Minimal-twist orientations of the chords of joints J (N+1, 3): (R (N, 3, 3), phi (N, 3)).

    R_j = exp([w_j]x) R_{j-1} with w_j the least rotation (world frame) from chord j-1 to
    chord j (R_{-1} = I, chord -1 = e_ins), so R_j e_ins is chord j's direction; the joint
    rotation phi_j = log(R_{j-1}^T R_j) = R_{j-1}^T w_j is normal to R_{j-1} e_ins in the world,
    i.e. to e_ins in the body frame: no torsion.
    """
    d = np.diff(J, axis=0)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    N = len(d)
    R = np.empty((N, 3, 3))
    phi = np.empty((N, 3))
    e = np.asarray(e_ins, dtype=np.float64)
    # a body axis normal to e_ins, for the (degenerate) half turn back along a chord
    helper = np.array([1.0, 0.0, 0.0]) if abs(e[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    body_normal = np.cross(e, helper)
    body_normal /= np.linalg.norm(body_normal)
    prev_R = np.eye(3)
    prev_d = e
    for j in range(N):
        w = minimal_rotation(prev_d, d[j], prev_R @ body_normal)
        phi[j] = prev_R.T @ w
        prev_R = prev_R @ so3_exp(phi[j])
        R[j] = prev_R
        prev_d = prev_R @ e
    return R, phi


def desired_from_points(
    points: object,
    tentacle: Tentacle,
    environment: Environment,
    *,
    n_segments: int | None = None,
    max_segments: int = MAX_SEGMENTS,
) -> tuple[DesiredPath, Tentacle]:
    """Build the desired chain from a polyline [m] starting at the insertion point.

    The joints are put on the path one link length apart (``chord_walk``).

    n_segments: number of segments to insert. None: as many as follow the path to its end,
    the last one continuing straight on past the end, along the path's final direction,
    when the path is not a whole number of segments long (``DesiredPath.extension`` says how
    far, ``notes`` says so in words). Given and shorter than the path: the chain follows the
    path's first ``n_segments`` segments, and ``notes`` says how much of the path is left
    out. A remainder below ``END_TOLERANCE`` of a segment counts as the path's end.
    max_segments: the most segments the automatic choice may take.
    Returns the desired chain and the tentacle with n_segments set.

    In 3-D (environment a ``SpatialEnvironment``, points (M, 3)) the walk is the same and the
    desired chain's joint_angles are the joint rotations phi (N, 3) of the minimal-twist
    frames along the chords (``transported_frames``), with their orientations.

    Raises ProblemError: malformed or non-finite points, a path not starting at the origin,
    shorter than one segment, or too short for the requested n_segments;
    SegmentLimitError: with n_segments None, a path that needs more than max_segments.
    """
    dim = 3 if isinstance(environment, SpatialEnvironment) else 2
    P = _as_points(points, dim)
    L = tentacle.links_per_segment
    h = tentacle.link_length
    dl = tentacle.segment_length
    tol = END_TOLERANCE * dl
    total = float(np.sum(np.linalg.norm(np.diff(P, axis=0), axis=1)))  # [m]
    cap = max(n_segments or 0, max_segments)
    J, s = _walk(P, h, cap * L)
    m = len(J) - 1
    n_whole = m // L
    left = total - s[n_whole * L]  # path beyond the last whole segment [m]
    too_long = m == cap * L and left > tol  # the walk stopped at cap, not at the end
    if too_long and n_segments is None:
        # chords are no longer than the arc they span: a lower bound on the count
        raise SegmentLimitError(
            f"the path is {total:.4g} m long and needs at least "
            f"{math.ceil((total - tol) / dl)} segments of {_mm(dl)}; at most {max_segments} "
            "can be designed (shorten the path, set tentacle.n_segments to follow only its "
            "first part, use longer segments, or check the units: lengths are in metres)",
            ("path", "points_m"),
        )
    n_follow = n_whole if left <= tol else n_whole + 1  # segments to the path's end
    n = n_segments if n_segments is not None else n_follow
    if n_follow < 1:  # a path no longer than END_TOLERANCE of a segment
        raise ProblemError(
            f"the path ({_mm(total)}) is shorter than one segment ({_mm(dl)})", ("path", "points_m")
        )
    notes: list[str] = []
    extension = 0.0
    if n * L <= m:
        J = J[: n * L + 1]
        unfollowed = total - s[n * L]
        if unfollowed > tol:  # only with n_segments given: otherwise n covers the path
            notes.append(
                f"{n} segments follow the first {_mm(s[n * L])} of the {_mm(total)} path: "
                f"its last {_mm(unfollowed)}, to the end point "
                f"{_fmt(P[-1])} m, are not followed ("
                + (
                    f"following all of it needs more than {cap} segments)"
                    if too_long
                    else f"{n_follow} segments would follow it to its end)"
                )
            )
    else:
        # extend the path straight on: each missing chord advances at most h along it, the
        # first one at most 2h (the last joint may lie up to h before the end)
        J, s = _walk(_extended(P, (n * L - m + 1) * h), h, n * L)
        extension = max(float(s[-1]) - total, 0.0)
        if len(J) - 1 < n * L:  # the extension is long enough for every missing chord
            raise RuntimeError("chord walk fell short on an extended path")
        if extension > tol and (n_whole < 1 or n_segments is not None):
            if n_whole < 1:
                raise ProblemError(
                    f"the path ({_mm(total)}) is shorter than one segment ({_mm(dl)})",
                    ("path", "points_m"),
                )
            raise ProblemError(
                f"the path ({_mm(total)}) holds only {n_whole} segment(s) of {_mm(dl)}, "
                f"n_segments = {n_segments} were asked for (they would need "
                f"{_mm(extension)} more path)",
                ("tentacle", "n_segments"),
            )
        if extension > tol:
            stop_short = (
                f" (tentacle.n_segments = {n - 1} would stop {_mm(left)} short of the end "
                "instead)"
            )
            notes.append(
                f"the path is {_mm(total)} long, {total / dl:.2f} segments of {_mm(dl)}: "
                f"{n} segments follow it to its end, and the desired shape of the last one "
                f"continues {_mm(extension)} straight on past the end point, along the "
                f"path's final direction{stop_short}"
            )
    t = replace(tentacle, n_segments=n)
    if dim == 3:
        R, phi = transported_frames(J, environment.e_ins)
        points3 = np.zeros((len(R) + 1, 3))
        np.cumsum(h * (R @ environment.e_ins), axis=0, out=points3[1:])
        desired = DesiredPath(
            joint_angles=phi, points=points3, notes=tuple(notes), extension=extension,
            orientations=R,
        )
        return desired, t
    q = _angles_from_joints(J, environment.e_ins)
    desired = DesiredPath(
        joint_angles=q,
        points=kinematics(q, h, environment.e_ins).p,
        notes=tuple(notes),
        extension=extension,
    )
    return desired, t


def segment_bends(desired: DesiredPath, tentacle: Tentacle, e_ins: FloatArray) -> FloatArray:
    """The bend of the desired chain at each segment joint [rad] (n,): the turn from the
    chord of segment s - 1 to the chord of segment s (from ``e_ins`` for s = 1), signed,
    counter-clockwise positive. At one link per segment these are the joint angles q; at
    finer resolutions, the same joints of the paper's model (one per segment), whose
    validity the paper bounds (15 degrees). In 3-D the angle between the chords, >= 0 (a
    bend has no sign in space)."""
    L = tentacle.links_per_segment
    ends = desired.points[::L]
    chords = np.diff(ends, axis=0)
    if chords.shape[1] == 3:
        prev = np.vstack([np.asarray(e_ins, dtype=np.float64)[None, :], chords[:-1]])
        return np.arctan2(
            np.linalg.norm(np.cross(prev, chords), axis=1), np.sum(prev * chords, axis=1)
        )
    ang = np.arctan2(chords[:, 1], chords[:, 0])
    prev = np.concatenate([[math.atan2(float(e_ins[1]), float(e_ins[0]))], ang[:-1]])
    return (ang - prev + math.pi) % (2 * math.pi) - math.pi


def check_followable(
    desired: DesiredPath, tentacle: Tentacle, environment: Environment | SpatialEnvironment
) -> list[str]:
    """Refuse a desired chain nothing can follow; warn where it stretches the model.

    ProblemError: a joint of the desired chain lies behind the insertion point, more than
    the tentacle's radius back along ``-e_ins`` (the plane through the insertion point normal
    to the insertion direction is where the tentacle enters the workspace: the introducer
    and what it passes through lie behind it, and a tentacle pushed out forward cannot be
    laid back there).
    Warnings (sentences): a segment chord pointing against the insertion direction (the path
    turns back, more than 90 degrees from it: follow-the-leader insertion then pushes the
    earlier segments backwards along the path), and a bend beyond the rigid-link model's
    validity (VALIDITY_LIMIT_RAD per segment joint, ``segment_bends``). The same in 3-D.
    """
    e = environment.e_ins
    P = desired.points
    if P.shape[1] != len(e):
        raise ProblemError(
            f"the desired chain is {P.shape[1]}-D, the environment {len(e)}-D", ("path",)
        )
    ahead = P @ e  # [m] progress along the insertion direction
    behind = np.flatnonzero(ahead < -tentacle.radius)
    if behind.size:
        j = int(behind[0])
        raise ProblemError(
            f"the path turns back behind the insertion point: its point {j} of the desired "
            f"chain, {_fmt(P[j])} m, is {-ahead[j] * 1e3:.2f} mm behind "
            "the plane of the introducer's tip (normal to the insertion direction); the "
            "tentacle leaves the introducer forward and cannot be laid back past it: keep "
            "the path ahead of the insertion point",
            ("path",),
        )
    out = []
    L = tentacle.links_per_segment
    ends = P[::L]
    chords = np.diff(ends, axis=0)
    back = np.flatnonzero(chords @ e < 0.0)
    if back.size:
        s = int(back[0])
        mid = 0.5 * (ends[s] + ends[s + 1])
        segs = ", ".join(str(int(i) + 1) for i in back[:8])
        out.append(
            f"the path turns back against the insertion direction: segment(s) {segs} of "
            f"the desired chain point more than 90 degrees away from it (first near "
            f"{_fmt(mid)} m); follow-the-leader insertion there pushes the "
            "earlier segments back along the path, and the designed shape may be far from it"
        )
    bends = segment_bends(desired, tentacle, e)
    big = np.flatnonzero(np.abs(bends) > VALIDITY_LIMIT_RAD)
    if big.size:
        j = int(big[np.argmax(np.abs(bends[big]))])
        at = ends[j]
        joints = ", ".join(str(int(i) + 1) for i in big[:8])
        out.append(
            f"the path bends more than {math.degrees(VALIDITY_LIMIT_RAD):g} degrees at "
            f"segment joint(s) {joints} (most: {math.degrees(abs(bends[j])):.1f} degrees at "
            f"joint {j + 1}, {_fmt(at)} m), beyond the rigid-link model's "
            "validity (the paper's 15 degrees per joint): predicted shapes there are less "
            "accurate; a gentler path or shorter segments keep within it"
        )
    return out


def desired_from_angles(
    joint_angles: object, tentacle: Tentacle, environment: Environment | SpatialEnvironment
) -> tuple[DesiredPath, Tentacle]:
    """Desired chain from relative joint angles [rad], position-indexed from the insertion point.

    The count must be a multiple of links_per_segment; n_segments is set from it. In 3-D (a
    ``SpatialEnvironment``) the joint rotation vectors phi (N, 3) [rad] (DESIGN.md section 8:
    R_j = R_{j-1} exp([phi_j]x), |phi_j| <= pi), e.g. the joints of a known 3-D shape.
    """
    if isinstance(environment, SpatialEnvironment):
        return _desired_from_rotations(joint_angles, tentacle, environment)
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


def _desired_from_rotations(
    rotations: object, tentacle: Tentacle, environment: SpatialEnvironment
) -> tuple[DesiredPath, Tentacle]:
    loc: tuple[str | int, ...] = ("path", "joint_rotations_rad")
    try:
        phi = np.array(rotations, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ProblemError("joint rotations must be numbers", loc) from exc
    if phi.ndim != 2 or phi.shape[1] != 3 or len(phi) == 0:
        raise ProblemError("joint rotations must be a non-empty list of [x, y, z] vectors", loc)
    bad = np.flatnonzero(~np.all(np.isfinite(phi), axis=1))
    if bad.size:
        raise ProblemError("joint rotations must be finite", (*loc, int(bad[0])))
    big = np.flatnonzero(np.linalg.norm(phi, axis=1) > np.pi)
    if big.size:
        raise ProblemError("a joint rotation turns by at most pi", (*loc, int(big[0])))
    L = tentacle.links_per_segment
    if len(phi) % L:
        raise ProblemError(
            f"{len(phi)} joint rotations do not make whole segments of {L} links", loc
        )
    n = len(phi) // L
    if n > MAX_SEGMENTS:
        raise ProblemError(f"at most {MAX_SEGMENTS} segments", loc)
    t = replace(tentacle, n_segments=n)
    Q = so3_exp(phi)
    R = np.empty_like(Q)
    acc = np.eye(3)
    for j in range(len(Q)):
        acc = acc @ Q[j]
        R[j] = acc
    points = np.zeros((len(R) + 1, 3))
    np.cumsum(t.link_length * (R @ environment.e_ins), axis=0, out=points[1:])
    phi.setflags(write=False)
    return DesiredPath(joint_angles=phi, points=points, orientations=R), t


def _point_segment_distance(P: FloatArray, a: FloatArray, b: FloatArray) -> FloatArray:
    """|P - closest point of segment ab|, broadcasting P (..., 2) against a, b (..., 2) [m]."""
    ab = b - a
    L2 = np.maximum(np.sum(ab * ab, axis=-1), 1e-300)
    t = np.clip(np.sum((P - a) * ab, axis=-1) / L2, 0.0, 1.0)
    return np.linalg.norm(P - (a + t[..., None] * ab), axis=-1)


def _segment_pairs(
    a: FloatArray, b: FloatArray, c: FloatArray, d: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """For all pairs of segments a_i b_i (N, 2) and c_j d_j (M, 2): (least end-point-to-segment
    distance [m], whether they cross), both (N, M). Compiled (solvers/_path_kernels.py), to
    the bit `_segment_pairs_numpy`."""
    f8 = np.float64
    return _compiled_pairs(np.ascontiguousarray(a, dtype=f8), np.ascontiguousarray(b, dtype=f8),
                         np.ascontiguousarray(c, dtype=f8), np.ascontiguousarray(d, dtype=f8))


def _segment_pairs_numpy(
    a: FloatArray, b: FloatArray, c: FloatArray, d: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """`_segment_pairs` in NumPy: the reference of the compiled one."""
    A, Bp = a[:, None, :], b[:, None, :]
    Cw, D = c[None, :, :], d[None, :, :]
    dist = np.minimum(
        np.minimum(_point_segment_distance(A, Cw, D), _point_segment_distance(Bp, Cw, D)),
        np.minimum(_point_segment_distance(Cw, A, Bp), _point_segment_distance(D, A, Bp)),
    )
    # proper crossing: c and d on opposite sides of ab, and a and b on opposite sides of cd
    d1 = cross2(Bp - A, Cw - A)
    d2 = cross2(Bp - A, D - A)
    d3 = cross2(D - Cw, A - Cw)
    d4 = cross2(D - Cw, Bp - Cw)
    return dist, (d1 * d2 < 0.0) & (d3 * d4 < 0.0)


def segment_distances(a: FloatArray, b: FloatArray, c: FloatArray, d: FloatArray) -> FloatArray:
    """Exact distance [m] between segments a_i b_i and c_j d_j for all pairs: (N, M).

    Two planar segments either cross (distance 0) or are closest at an end point of one of
    them, so the distance is 0 on a proper or touching intersection and otherwise the least
    of the four end-point-to-segment distances.
    """
    dist, crossing = _segment_pairs(a, b, c, d)
    return np.where(crossing, 0.0, dist)


def _polyline_distance(P: FloatArray, W: FloatArray) -> FloatArray:
    """Distance [m] of each point P (N, 2) to the polyline W (m, 2): (N,)."""
    return _point_segment_distance(P[:, None, :], W[None, :-1], W[None, 1:]).min(axis=1)


def _escapes(a: FloatArray, b: FloatArray, W: FloatArray) -> FloatArray:
    """For links a_i b_i that cross wall W, the ways out [m], (N, 4): the distances of either
    link end to the wall (moved back across), and of either wall end to the link (the link
    slid off the wall's free end). The least is the depth of the crossing."""
    return np.stack(
        [
            _polyline_distance(a, W),
            _polyline_distance(b, W),
            _point_segment_distance(W[0][None, :], a, b),
            _point_segment_distance(W[-1][None, :], a, b),
        ],
        axis=1,
    )


def _wall_clearance(a: FloatArray, b: FloatArray, W: FloatArray) -> FloatArray:
    """Signed axis-to-wall gap [m] of links a_i b_i: the distance where a link does not
    cross the wall, minus the depth of the crossing where it does (see obstacle_clearances)."""
    dist, crossing = _segment_pairs(a, b, W[:-1], W[1:])
    gap = np.where(crossing, 0.0, dist).min(axis=1)
    crosses = crossing.any(axis=1)
    if crosses.any():
        gap[crosses] = -_escapes(a[crosses], b[crosses], W).min(axis=1)
    return gap


def obstacle_clearances(
    points: FloatArray, radius: float, obstacles: tuple[ObstacleLike, ...] | list[ObstacleLike]
) -> FloatArray:
    """Surface clearance [m] of every link to every obstacle: (O, N), O obstacles, N links.

    Each link is a capsule of the tentacle's ``radius`` around segment p_{j-1} p_j. To a
    circle: dist(centre, segment) - radius - circle radius (negative: the overlap). To a
    wall: the least distance between the segment and the wall's segments, minus radius;
    where the link's axis crosses the wall, minus radius minus the depth of the crossing:
    how far the link must move to stop crossing, the least of its end points' distances to
    the wall and the wall's end points' distances to it. The value is continuous, and keeps
    falling as a link passes deeper through a wall, so an optimiser sees the way back.

    With (N+1, 3) points the obstacles must be 3-D ones (``solvers.geometry``), and planar
    ones with (N+1, 2) points (ProblemError otherwise).
    """
    points = _check_dims(points, obstacles)
    if points.shape[1] == 3:
        return np.stack([t[0] for t in _spatial_terms(points, radius, obstacles)]) if len(
            obstacles
        ) else np.empty((0, len(points) - 1))
    # the last answers are kept (read-only), as _spatial_terms keeps its own: an insertion
    # asks for each shape's clearances, the residual then for its violation and the
    # linearisation for its nearest pairs, all of the same points
    key = (points.tobytes(), points.shape, float(radius), tuple(id(o) for o in obstacles))
    with _TERMS_LOCK:
        hit = _PLANAR_CACHE.get(key)
        if hit is not None:
            _PLANAR_CACHE.move_to_end(key)
            return hit[1]
    out = _planar_clearances(points, radius, obstacles)
    out.setflags(write=False)
    with _TERMS_LOCK:
        _PLANAR_CACHE[key] = (tuple(obstacles), out)  # holds the obstacles: ids stay theirs
        while len(_PLANAR_CACHE) > _PLANAR_KEEP:
            _PLANAR_CACHE.popitem(last=False)
    return out


def _planar_clearances(
    points: FloatArray, radius: float, obstacles: tuple[ObstacleLike, ...] | list[ObstacleLike]
) -> FloatArray:
    """obstacle_clearances of planar points (N+1, 2), computed."""
    a, b = points[:-1], points[1:]
    out = np.empty((len(obstacles), len(a)))
    circles = []
    for o, obs in enumerate(obstacles):
        if isinstance(obs, Wall):
            out[o] = _wall_clearance(a, b, obs.points) - radius
        else:
            circles.append(o)
    if circles:
        # every circle in one broadcast (the same arithmetic per element as one at a time):
        # the robust phase asks this of every sampled tentacle's every step
        c = np.array([obstacles[o].center for o in circles], dtype=float)
        r = np.array([obstacles[o].radius for o in circles], dtype=float)
        out[circles] = _point_segment_distance(c[:, None, :], a, b) - radius - r[:, None]
    return out


def _check_dims(
    points: object, obstacles: tuple[ObstacleLike, ...] | list[ObstacleLike]
) -> FloatArray:
    """points as an (N+1, dim) array; ProblemError where an obstacle is of the other dimension."""
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] not in (2, 3) or len(P) < 2:
        raise ProblemError(f"chain points must be (N+1, 2) or (N+1, 3), got {P.shape}", ("points",))
    spatial = P.shape[1] == 3
    if spatial and not np.all(np.isfinite(P)):
        raise ProblemError("chain points must be finite", ("points",))
    for i, o in enumerate(obstacles):
        if spatial != isinstance(o, geometry.SPATIAL_OBSTACLES):
            raise ProblemError(
                f"obstacle {i} is a {type(o).__name__}, a "
                + ("planar obstacle: a 3-D chain needs Sphere, Tube, Lumen or SurfaceMesh"
                   if spatial else "3-D obstacle: a planar chain needs circles or walls"),
                ("obstacles", i),
            )
    return P


_TERMS_CACHE: OrderedDict[tuple, tuple] = OrderedDict()
_TERMS_LOCK = threading.Lock()
_TERMS_KEEP = 64  # the shapes of a design's steps, asked for clearances and then for pairs
_PLANAR_CACHE: OrderedDict[tuple, tuple] = OrderedDict()
# a robust phase's scenario set: 9 tentacles' shapes of every step of an evaluation
_PLANAR_KEEP = 256


def _spatial_terms(points: FloatArray, radius: float, obstacles) -> list:
    """Per 3-D obstacle: (clearance (N,), t (N,), normal (N, 3)) of the chain's links.

    The last few answers are kept: a design asks for a shape's clearances and then for its
    nearest pairs, and a mesh query is the expensive part. The cached entry holds the
    obstacles themselves, so their ids in the key cannot be reused while it lives."""
    key = (points.tobytes(), points.shape, float(radius), tuple(id(o) for o in obstacles))
    with _TERMS_LOCK:
        hit = _TERMS_CACHE.get(key)
        if hit is not None:
            _TERMS_CACHE.move_to_end(key)
            return hit[1]
    a, b = points[:-1], points[1:]
    terms = [geometry.link_terms(o, a, b, radius, points[:2]) for o in obstacles]
    for t in terms:
        for arr in t:
            arr.setflags(write=False)
    with _TERMS_LOCK:
        _TERMS_CACHE[key] = (tuple(obstacles), terms)
        while len(_TERMS_CACHE) > _TERMS_KEEP:
            _TERMS_CACHE.popitem(last=False)
    return terms


@dataclass(frozen=True, slots=True)
class NearestPair:
    """The nearest point of a link to an obstacle, for linearising its clearance.

    link: 0-based link index; t: position of the nearest point on the link's axis
    (p_link + t (p_link+1 - p_link)); clearance [m]; normal (dim,): the direction in which
    moving the nearest point raises the clearance (d clearance = normal . dP; a unit vector,
    except for a lumen of varying radius, where it is the clearance's gradient).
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


def _crossing_pair(a: FloatArray, b: FloatArray, W: FloatArray) -> tuple[float, FloatArray]:
    """For link ab crossing wall W: (t of the link's point that moves in the crossing's way
    out, the unit direction of that way out)."""
    way = int(np.argmin(_escapes(a[None], b[None], W)[0]))
    u = b - a
    if way < 2:  # a link end back across: from it to the wall's nearest point
        t = float(way)
        P, other = (a, b) if way == 0 else (b, a)
        seg_d = _point_segment_distance(P[None, :], W[:-1], W[1:])
        seg = int(np.argmin(seg_d))
        c, d = W[seg], W[seg + 1]
        w = d - c
        Q = c + float(np.clip((P - c) @ w / max(float(w @ w), 1e-300), 0.0, 1.0)) * w
        gap = float(np.linalg.norm(Q - P))
        if gap > 1e-12:
            return t, (Q - P) / gap
        normal = np.array([-w[1], w[0]]) / max(float(np.linalg.norm(w)), 1e-300)
        if float(normal @ (other - P)) < 0:  # towards the link's other end
            normal = -normal
        return t, normal
    # slid off the wall's free end V: the link's point nearest V moves past it
    V = W[0] if way == 2 else W[-1]
    t = float(np.clip((V - a) @ u / max(float(u @ u), 1e-300), 0.0, 1.0))
    P = a + t * u
    gap = float(np.linalg.norm(V - P))
    if gap > 1e-12:
        return t, (V - P) / gap
    w = (W[1] - W[0]) if way == 2 else (W[-1] - W[-2])
    w = w / max(float(np.linalg.norm(w)), 1e-300)
    return t, (-w if way == 2 else w)  # along the wall, off its end


def nearest_pairs(
    points: FloatArray,
    radius: float,
    obstacles: tuple[ObstacleLike, ...] | list[ObstacleLike],
    count: int,
) -> list[NearestPair]:
    """The ``count`` nearest link-obstacle pairs of the chain (any number of links per
    obstacle), with what linearises their clearance.

    For a circle the normal points from its centre to the nearest point of the link's axis.
    For a wall it points from the wall's nearest point to the link's; where the link touches
    the wall it is the wall segment's normal on the insertion point's side (the tentacle must
    stay on the side it starts). Where the link crosses the wall, the point is the link's end
    nearer the wall and the normal points from it to the wall (moving it back across lowers
    the depth).
    """
    if not obstacles or count <= 0:
        return []
    points = _check_dims(points, obstacles)
    if points.shape[1] == 3:
        terms = _spatial_terms(points, radius, obstacles)
        dist = np.stack([t[0] for t in terms])
        order = np.argsort(dist, axis=None, kind="stable")[:count]
        out3 = []
        for flat in order:
            o, j = (int(v) for v in np.unravel_index(flat, dist.shape))
            _, t_o, n_o = terms[o]
            out3.append(NearestPair(o, j, float(t_o[j]), float(dist[o, j]), n_o[j].copy()))
        return out3
    dist = obstacle_clearances(points, radius, obstacles)
    # the nearest link-obstacle pairs, several links per obstacle where they are nearest (a
    # chain pressed along a wall touches it with many links at once)
    order = np.argsort(dist, axis=None, kind="stable")[:count]
    out = []
    for flat in order:
        o, j = (int(v) for v in np.unravel_index(flat, dist.shape))
        a, b = points[j], points[j + 1]
        obs = obstacles[o]
        if isinstance(obs, Wall) and dist[o, j] < -radius:
            t, normal = _crossing_pair(a, b, obs.points)
        elif isinstance(obs, Wall):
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

    ``points`` (N+1, 2) or (N+1, 3) [m] are the chain's joints; see ``obstacle_clearances``
    (and ``solvers.geometry`` in 3-D) for the geometry. Returns (min clearance, contacts),
    where a contact is a link-obstacle pair closer than ``margin`` [m] (the request's
    ``min_clearance_m``; 0: overlap), and the clearance is inf without obstacles.
    Contact.link is 1-based, Contact.obstacle 0-based.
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
