"""3-D obstacles and the clearance of the tentacle's capsules to them (DESIGN.md section 8).

The tentacle is a chain of capsules of radius ``radius`` [m] around the links' axes
(segments ``p_{j-1} p_j``). Every clearance here is surface to surface, in metres, negative
where the capsule overlaps the obstacle (or leaves a lumen):

* ``Sphere(center, radius)``: distance from the centre to the axis, minus both radii;
* ``Tube(polyline, radius)``: a solid tube (a vessel wall seen from outside, a rod): the
  distance between the axis and the polyline, minus both radii;
* ``Lumen(centerline, radius)``: the tentacle must stay inside: ``R - radius - dist`` at the
  link's axis point farthest out, with ``dist`` the distance to the centreline and ``R`` the
  lumen's radius at the nearest centreline point (one radius, or one per centreline point,
  linear in between). Beyond its end points the lumen is closed by half-balls of the end
  radius (the nearest centreline point is then the end point);
* ``SurfaceMesh(vertices, triangles)``: a segmented anatomy the tentacle must not cross.
  Closed (every edge shared by two consistently oriented triangles): the allowed side is the
  one the triangles face (outside a closed mesh with outward-oriented triangles), and the
  clearance is the least signed distance along the link's axis minus the radius. Open (a
  surface with a boundary, e.g. a lumen's wall with open ends): the tentacle must stay on the
  side of its first link, the side of ``points[0]``; a link whose axis does not cross the mesh
  has its distance minus the radius (it may pass round the mesh's free boundary, as round a
  planar wall's end), one that crosses it minus the depth of its deepest point on the far side.
  Both are continuous as a link comes to touch the surface. A spatial index (SciPy's cKDTree
  over the triangles' bounding spheres, with exact segment-triangle distances) keeps a query
  of a chain against thousands of triangles to the triangles near each link.

``link_terms(obstacle, a, b, radius, reference)`` gives, for links a_j b_j (N, 3), the
clearance (N,), the parameter t (N,) of the link's point where it is attained (a + t (b - a))
and the clearance's gradient (N, 3) with respect to that point (d clearance = normal . dP; a
unit vector except for a lumen whose radius varies, and zero where it is not defined, on a
lumen's centreline). ``reference`` (2, 3) is the chain's first link (from the insertion
point), used by open meshes only.

The exact distances have NumPy kernels here (``point_segment``, ``segment_segment``,
``point_triangle``, ``segment_triangle``: the references, checked against a convex solver in
the tests) and compiled twins in ``_geometry_kernels`` (numba, cached on disk) that the mesh
and lumen queries run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from itertools import chain

import numpy as np
from scipy.spatial import cKDTree

from . import _geometry_kernels as _gk
from .errors import ProblemError
from .model import FloatArray

MAX_MESH_TRIANGLES = 2_000_000
MAX_POLYLINE_POINTS = 100_000
# pairs (query x primitive) below which every pair is computed directly (no index): a
# handful of links against a short polyline or a small mesh
_DENSE_PAIRS = 4_000
# the same for the compiled point-to-centreline loop, whose pairs cost a few nanoseconds
_DENSE_COMPILED = 2_000_000
_TINY = 1e-300


# ------------------------------------------------------------------------- validation
def _finite_points(value: object, what: str, loc: tuple[str | int, ...], least: int) -> FloatArray:
    try:
        P = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ProblemError(f"{what} must be numbers", loc) from exc
    if P.ndim != 2 or P.shape[1] != 3:
        raise ProblemError(f"{what} must be a list of [x, y, z] points", loc)
    if len(P) < least:
        raise ProblemError(f"{what} needs at least {least} point(s), got {len(P)}", loc)
    bad = np.flatnonzero(~np.all(np.isfinite(P), axis=1))
    if bad.size:
        raise ProblemError(
            f"{what} must be finite (point {int(bad[0])} is not)", (*loc, int(bad[0]))
        )
    P.setflags(write=False)
    return P


def _distinct_steps(P: FloatArray, what: str, loc: tuple[str | int, ...]) -> None:
    """Refuse consecutive points that coincide: a zero-length axis segment has no direction,
    and a lumen or tube of identical points is a ball nobody meant (the normal planes that cut
    a link at the lumen's vertices would be undefined)."""
    same = np.flatnonzero(np.all(P[1:] == P[:-1], axis=1))
    if same.size:
        i = int(same[0]) + 1
        raise ProblemError(
            f"{what} point {i} repeats point {i - 1} ({list(map(float, P[i]))} m): consecutive "
            "points must differ (remove the duplicate)",
            (*loc, i),
        )


def _positive(value: object, what: str, loc: tuple[str | int, ...]) -> float:
    try:
        r = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise ProblemError(f"{what} must be a number", loc) from exc
    if not (math.isfinite(r) and r > 0.0):
        raise ProblemError(f"{what} must be positive and finite, got {r!r}", loc)
    return r


# --------------------------------------------------------------- exact distance kernels
def _dot(u: FloatArray, v: FloatArray) -> FloatArray:
    return np.einsum("...i,...i->...", u, v)


def point_segment(p: FloatArray, a: FloatArray, b: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Closest point of segments ab to points p (broadcast, (..., 3)): (t (...), distance)."""
    u = b - a
    t = np.clip(_dot(p - a, u) / np.maximum(_dot(u, u), _TINY), 0.0, 1.0)
    return t, np.linalg.norm(p - (a + t[..., None] * u), axis=-1)


def segment_segment(
    p1: FloatArray, q1: FloatArray, p2: FloatArray, q2: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Closest points of segments p1 q1 and p2 q2 (rows, (P, 3)): (s on the first, t on the
    second, distance), exact (Ericson's clamped solution, parallel and point cases too)."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a, e = _dot(d1, d1), _dot(d2, d2)
    b, c, f = _dot(d1, d2), _dot(d1, r), _dot(d2, r)
    a_ok, e_ok = a > _TINY, e > _TINY
    a_s, e_s = np.where(a_ok, a, 1.0), np.where(e_ok, e, 1.0)
    denom = a * e - b * b
    general = denom > 1e-14 * a * e  # not parallel: the unclamped s of the infinite lines
    s = np.where(general, np.clip((b * f - c * e) / np.where(general, denom, 1.0), 0.0, 1.0), 0.0)
    t = (b * s + f) / e_s
    s = np.where(
        t < 0.0, np.clip(-c / a_s, 0.0, 1.0), np.where(t > 1.0, np.clip((b - c) / a_s, 0.0, 1.0), s)
    )
    t = np.clip(t, 0.0, 1.0)
    # a degenerate segment is a point
    s = np.where(a_ok, np.where(e_ok, s, np.clip(-c / a_s, 0.0, 1.0)), 0.0)
    t = np.where(e_ok, np.where(a_ok, t, np.clip(f / e_s, 0.0, 1.0)), 0.0)
    dist = np.linalg.norm(p1 + s[:, None] * d1 - (p2 + t[:, None] * d2), axis=-1)
    return s, t, dist


def point_triangle(
    p: FloatArray, v0: FloatArray, v1: FloatArray, v2: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Closest point q (P, 3) of triangles v0 v1 v2 to points p (rows) and the distance (P,)."""
    e0, e1, w = v1 - v0, v2 - v0, p - v0
    d00, d01, d11 = _dot(e0, e0), _dot(e0, e1), _dot(e1, e1)
    d20, d21 = _dot(w, e0), _dot(w, e1)
    den = np.maximum(d00 * d11 - d01 * d01, _TINY)
    bv = (d11 * d20 - d01 * d21) / den
    bw = (d00 * d21 - d01 * d20) / den
    q = v0 + bv[:, None] * e0 + bw[:, None] * e1
    inside = (bv >= 0.0) & (bw >= 0.0) & (bv + bw <= 1.0)
    if not inside.all():  # the projection lies outside: the nearest point is on an edge
        out = ~inside
        po = p[out]
        best_d = np.full(po.shape[0], np.inf)
        best_q = np.empty_like(po)
        for a, b in ((v0, v1), (v1, v2), (v2, v0)):
            ao, bo = a[out], b[out]
            t, d = point_segment(po, ao, bo)
            better = d < best_d
            best_d = np.where(better, d, best_d)
            best_q[better] = (ao + t[:, None] * (bo - ao))[better]
        q[out] = best_q
    return q, np.linalg.norm(p - q, axis=-1)


def segment_triangle(
    a: FloatArray, b: FloatArray, v0: FloatArray, v1: FloatArray, v2: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Closest points of segments ab and triangles v0 v1 v2 (rows, (P, 3)), exact:
    (s on the segment (P,), point q on the triangle (P, 3), distance (P,), crossing (P,)).

    Unless the segment pierces the triangle (distance 0), the closest pair has a segment end
    point or a triangle edge in it, so the least of the two end-point-to-triangle and the
    three segment-to-edge distances is the distance.
    """
    qa, da = point_triangle(a, v0, v1, v2)
    qb, db = point_triangle(b, v0, v1, v2)
    best_d = da.copy()
    best_s = np.zeros_like(da)
    best_q = qa.copy()
    better = db < best_d
    best_d[better], best_s[better], best_q[better] = db[better], 1.0, qb[better]
    for c, d in ((v0, v1), (v1, v2), (v2, v0)):
        s, t, dist = segment_segment(a, b, c, d)
        better = dist < best_d
        if better.any():
            best_d[better], best_s[better] = dist[better], s[better]
            best_q[better] = (c + t[:, None] * (d - c))[better]
    # transversal piercing (Moller-Trumbore on the segment); a coplanar overlap is at an end
    # point or an edge and already has distance 0
    u = b - a
    e0, e1 = v1 - v0, v2 - v0
    pvec = np.cross(u, e1)
    det = _dot(e0, pvec)
    ok = np.abs(det) > 1e-14 * np.linalg.norm(u, axis=-1) * np.linalg.norm(
        e0, axis=-1
    ) * np.linalg.norm(e1, axis=-1)
    inv = 1.0 / np.where(ok, det, 1.0)
    tvec = a - v0
    bu = _dot(tvec, pvec) * inv
    qvec = np.cross(tvec, e0)
    bv = _dot(u, qvec) * inv
    s = _dot(e1, qvec) * inv
    cross = ok & (bu >= 0.0) & (bv >= 0.0) & (bu + bv <= 1.0) & (s >= 0.0) & (s <= 1.0)
    if cross.any():
        best_d[cross], best_s[cross] = 0.0, s[cross]
        best_q[cross] = (a + s[:, None] * u)[cross]
    return best_s, best_q, best_d, cross


# ----------------------------------------------------------------------- spatial index
class _Index:
    """Bounding spheres of primitives (centres (K, 3), radii (K,)) in cKDTrees, one per size
    class (radii within a factor 2), so that a query's reach is padded by its class's largest
    radius rather than the largest of all."""

    def __init__(self, centres: FloatArray, radii: FloatArray):
        self.count = len(centres)
        self.centres = centres
        self.radii = radii
        rmin = max(float(radii.min()), 1e-12 * max(float(radii.max()), 1e-300), 1e-300)
        cls = np.floor(np.log2(np.maximum(radii, rmin) / rmin)).astype(int)
        self.classes: list[tuple[cKDTree, FloatArray, float]] = []
        for c in np.unique(cls):
            members = np.flatnonzero(cls == c)
            self.classes.append((cKDTree(centres[members]), members, float(radii[members].max())))

    def seeds(self, x: FloatArray, k: int = 2) -> FloatArray:
        """(P, k * classes) primitive indices near the points x: each class's k nearest centres."""
        out = []
        for tree, members, _ in self.classes:
            kk = min(k, len(members))
            _, idx = tree.query(x, k=kk)
            out.append(members[np.asarray(idx).reshape(len(x), kk)])
        return np.concatenate(out, axis=1)

    def within(self, x: FloatArray, reach: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Pairs (query i, primitive k) with |x_i - centre_k| <= reach_i + radius_k (all
        primitives whose bounding sphere comes within reach of x_i), sorted by query."""
        qs, ps = [], []
        for tree, members, rmax in self.classes:
            r = reach + rmax
            lists = tree.query_ball_point(x, r, return_sorted=False)
            counts = np.fromiter(map(len, lists), dtype=np.int64, count=len(lists))
            total = int(counts.sum())
            if total == 0:
                continue
            qs.append(np.repeat(np.arange(len(x)), counts))
            ps.append(members[np.fromiter(chain.from_iterable(lists), dtype=np.int64, count=total)])
        if not qs:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        q, p = np.concatenate(qs), np.concatenate(ps)
        order = np.argsort(q, kind="stable")
        return q[order], p[order]


def _group_argmin(groups: FloatArray, values: FloatArray, count: int) -> FloatArray:
    """For each group 0..count-1 (every one present in ``groups``), the position in
    ``values`` of its least value."""
    order = np.lexsort((values, groups))
    g = groups[order]
    first = np.flatnonzero(np.concatenate([[True], g[1:] != g[:-1]]))
    if len(first) != count:
        raise RuntimeError("a query point lost all its candidate primitives")
    return order[first]


def _pairs(
    index: _Index,
    x: FloatArray,
    half: FloatArray,
    bound: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """Candidate pairs (query, primitive) for queries centred at x with half-extent ``half``
    (0 for points, half a link for segments), every primitive that can lie within ``bound``."""
    n = len(x)
    if n * index.count <= _DENSE_PAIRS:
        return np.repeat(np.arange(n), index.count), np.tile(np.arange(index.count), n)
    return index.within(x, bound + half + 1e-12 * (1.0 + bound))


# ---------------------------------------------------------------------------- sphere
@dataclass(frozen=True, slots=True)
class Sphere:
    """A solid ball: centre (3,) [m] in the world frame (insertion point at the origin),
    radius [m]."""

    center: tuple[float, float, float]
    radius: float

    def __post_init__(self) -> None:
        try:
            c = np.asarray(self.center, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ProblemError("sphere centre must be numbers", ("obstacles", "center_m")) from exc
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise ProblemError(
                "sphere centre must be three finite numbers [x, y, z]", ("obstacles", "center_m")
            )
        r = _positive(self.radius, "sphere radius", ("obstacles", "radius_m"))
        object.__setattr__(self, "center", (float(c[0]), float(c[1]), float(c[2])))
        object.__setattr__(self, "radius", r)


def _sphere_terms(s: Sphere, a: FloatArray, b: FloatArray, radius: float):
    c = np.asarray(s.center)
    t, d = point_segment(c[None, :], a, b)
    P = a + t[:, None] * (b - a)
    normal = _unit_or(P - c, b - a)
    return d - radius - s.radius, t, normal


def _unit_or(v: FloatArray, along: FloatArray) -> FloatArray:
    """v / |v| row-wise; where v vanishes, a unit vector normal to ``along`` (any: the
    clearance has a corner there and every such direction raises it)."""
    n = np.linalg.norm(v, axis=-1)
    out = v / np.maximum(n, _TINY)[:, None]
    zero = n <= 1e-15
    if zero.any():
        out[zero] = _perpendicular(along[zero])
    return out


def _perpendicular(u: FloatArray) -> FloatArray:
    """A unit vector normal to each row of u (rows of zeros get e_x)."""
    u = np.atleast_2d(u)
    axis = np.where(
        (np.abs(u[:, 0]) <= np.abs(u[:, 1]))[:, None], [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]]
    )
    w = np.cross(u, axis)
    n = np.linalg.norm(w, axis=-1)
    w[n <= 1e-300] = [1.0, 0.0, 0.0]
    return w / np.maximum(np.linalg.norm(w, axis=-1), _TINY)[:, None]


# ------------------------------------------------------------------------------ tube
class _Polyline:
    """Segments of a polyline (M, 3) with a spatial index over them."""

    def __init__(self, P: FloatArray):
        self.A, self.B = P[:-1], P[1:]
        mid = 0.5 * (self.A + self.B)
        self.index = _Index(mid, 0.5 * np.linalg.norm(self.B - self.A, axis=-1))

    def nearest_to_segments(self, a: FloatArray, b: FloatArray):
        """For links a_i b_i: (segment index k, s on the link, t on segment k, distance)."""
        m, half = 0.5 * (a + b), 0.5 * np.linalg.norm(b - a, axis=-1)
        seeds = self.index.seeds(m)
        rows = np.repeat(np.arange(len(a)), seeds.shape[1])
        _, _, d0 = segment_segment(a[rows], b[rows], self.A[seeds.ravel()], self.B[seeds.ravel()])
        bound = d0.reshape(seeds.shape).min(axis=1)
        qi, pk = _pairs(self.index, m, half, bound)
        s, t, d = segment_segment(a[qi], b[qi], self.A[pk], self.B[pk])
        best = _group_argmin(qi, d, len(a))
        return pk[best], s[best], t[best], d[best]


@dataclass(frozen=True, slots=True, eq=False)
class Tube:
    """A solid tube of ``radius`` [m] around a polyline (M, 3) [m], M >= 2 (a rod, a vessel
    seen from outside). Clearance: distance between the link's axis and the polyline minus
    both radii."""

    polyline: FloatArray
    radius: float
    _lines: _Polyline = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        P = _finite_points(self.polyline, "tube polyline", ("obstacles", "polyline_m"), 2)
        if len(P) > MAX_POLYLINE_POINTS:
            raise ProblemError(
                f"a tube polyline may have at most {MAX_POLYLINE_POINTS} points",
                ("obstacles", "polyline_m"),
            )
        _distinct_steps(P, "tube polyline", ("obstacles", "polyline_m"))
        object.__setattr__(self, "polyline", P)
        object.__setattr__(
            self, "radius", _positive(self.radius, "tube radius", ("obstacles", "radius_m"))
        )
        object.__setattr__(self, "_lines", _Polyline(P))


def _tube_terms(tube: Tube, a: FloatArray, b: FloatArray, radius: float):
    lines = tube._lines
    k, s, t, d = lines.nearest_to_segments(a, b)
    P = a + s[:, None] * (b - a)
    Q = lines.A[k] + t[:, None] * (lines.B[k] - lines.A[k])
    v = P - Q
    normal = _unit_or(v, b - a)
    crossing = np.linalg.norm(v, axis=-1) <= 1e-15
    if crossing.any():  # the axes meet: away from both at once
        w = np.cross(b - a, lines.B[k] - lines.A[k])[crossing]
        wn = np.linalg.norm(w, axis=-1)
        use = wn > 1e-300
        normal[np.flatnonzero(crossing)[use]] = w[use] / wn[use, None]
    return d - radius - tube.radius, s, normal


# ----------------------------------------------------------------------------- lumen
@dataclass(frozen=True, slots=True, eq=False)
class Lumen:
    """A lumen the tentacle stays inside: centreline (M, 3) [m], M >= 2, and its radius [m],
    one number or one per centreline point (linear in between along each centreline segment).

    Clearance of a link: the least over its axis points x of ``R(q) - |x - q| - radius``, q the
    nearest centreline point of x. On a part of the link whose nearest centreline feature (a
    segment's interior or a vertex) is one and the same, that function is concave in the
    position along the link (R linear, the distance convex), so its least value lies where the
    feature changes: the link is cut at the planes normal to the centreline at its vertices
    and the bisecting planes of its bends, and the least value of the cut points is exact
    wherever the nearest centreline point is decided locally (a lumen whose far parts come
    closer than its radius, folding back on itself, is the exception).
    """

    centerline: FloatArray
    radius: float | FloatArray
    _lines: _Polyline = field(init=False, repr=False, compare=False)
    _radii: FloatArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        loc = ("obstacles", "lumen", "centerline_m")
        P = _finite_points(self.centerline, "lumen centreline", loc, 2)
        if len(P) > MAX_POLYLINE_POINTS:
            raise ProblemError(
                f"a lumen centreline may have at most {MAX_POLYLINE_POINTS} points", loc
            )
        _distinct_steps(P, "lumen centreline", loc)
        rloc = ("obstacles", "lumen", "radius_m")
        try:
            r = np.array(self.radius, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ProblemError("lumen radius must be a number or a list of numbers", rloc) from exc
        if r.ndim == 0:
            radii = np.full(len(P), _positive(r, "lumen radius", rloc))
            stored: float | FloatArray = float(r)
        elif r.ndim == 1:
            if len(r) != len(P):
                raise ProblemError(
                    f"lumen radius has {len(r)} values for {len(P)} centreline points "
                    "(give one radius, or one per point)",
                    rloc,
                )
            bad = np.flatnonzero(~(np.isfinite(r) & (r > 0.0)))
            if bad.size:
                raise ProblemError(
                    "lumen radius must be positive and finite "
                    f"(value {int(bad[0])} is {r[bad[0]]!r})",
                    (*rloc, int(bad[0])),
                )
            radii = r
            r.setflags(write=False)
            stored = r
        else:
            raise ProblemError("lumen radius must be a number or a list of numbers", rloc)
        object.__setattr__(self, "centerline", P)
        object.__setattr__(self, "radius", stored)
        radii = np.array(radii)
        radii.setflags(write=False)
        object.__setattr__(self, "_radii", radii)
        object.__setattr__(self, "_lines", _Polyline(P))

    @property
    def radii(self) -> FloatArray:
        """The radius at each centreline point (M,) [m]."""
        return self._radii

    def wall_distance(
        self, x: FloatArray, ranges: tuple[FloatArray, FloatArray, FloatArray] | None = None
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """For points x (P, 3): R(q) - |x - q| [m] (positive inside), its gradient (P, 3), and
        the distance |x - q| (P,) [m].

        Where two centreline features are equally near (within 1e-12 m), the smaller value is
        taken: the clearance is the lower of its one-sided limits there. ``ranges`` (lo, hi,
        candidates): point i's nearest point is sought among segments candidates[lo_i:hi_i]
        (a superset of those that can be nearest); None: among all, or those the index finds.
        """
        lines = self._lines
        x = np.ascontiguousarray(x, dtype=np.float64)
        n, M = len(x), lines.index.count
        if ranges is not None:
            lo, hi, cand = ranges
        elif n * M <= _DENSE_COMPILED:  # every segment: cheaper than asking the index
            lo, hi = np.zeros(n, dtype=np.int64), np.full(n, M, dtype=np.int64)
            cand = np.arange(M)
        else:
            seeds = lines.index.seeds(x)
            rows = np.repeat(np.arange(n), seeds.shape[1])
            _, d0 = point_segment(x[rows], lines.A[seeds.ravel()], lines.B[seeds.ravel()])
            bound = d0.reshape(seeds.shape).min(axis=1) + 1e-12
            qi, pk = lines.index.within(x, bound + 1e-12 * (1.0 + bound))
            starts = np.zeros(n + 1, dtype=np.int64)
            np.cumsum(np.bincount(qi, minlength=n), out=starts[1:])
            lo, hi = starts[:-1], starts[1:]
            cand = np.ascontiguousarray(pk, dtype=np.int64)
        val, grad, dist = np.empty(n), np.empty((n, 3)), np.empty(n)
        R = self._radii
        _gk.lumen_values(x, lines.A, lines.B, R[:-1], R[1:], lo, hi, cand, 1e-12, val, grad, dist)
        return val, grad, dist

    def _cuts(
        self, a: FloatArray, b: FloatArray, li: FloatArray, seg: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Parameters t in (0, 1) where links a_i b_i meet the planes bounding the regions of
        the features of their candidate segments (pairs li, seg): the planes normal to each
        segment at its ends and, at its start vertex, the two bisecting planes of the bend
        there. Returns (link index, t)."""
        P = self.centerline
        u = np.diff(P, axis=0)
        un = u / np.maximum(np.linalg.norm(u, axis=-1), _TINY)[:, None]
        prev = un[np.maximum(seg - 1, 0)]
        here = un[seg]
        normals = np.stack([here, here, prev - here, prev + here], axis=1)  # (pairs, 4, 3)
        origins = np.stack([P[seg], P[seg + 1], P[seg], P[seg]], axis=1)
        valid = np.ones((len(seg), 4), dtype=bool)
        valid[:, 2:] = (seg > 0)[:, None]
        valid &= np.linalg.norm(normals, axis=-1) > 1e-12
        L = np.repeat(li, 4)
        Nn, Oo, ok = normals.reshape(-1, 3), origins.reshape(-1, 3), valid.ravel()
        L, Nn, Oo = L[ok], Nn[ok], Oo[ok]
        den = _dot(b[L] - a[L], Nn)
        num = _dot(Oo - a[L], Nn)
        okd = np.abs(den) > 1e-300
        t = np.where(okd, num / np.where(okd, den, 1.0), -1.0)
        inside = (t > 0.0) & (t < 1.0)
        return L[inside], t[inside]


def _lumen_terms(lumen: Lumen, a: FloatArray, b: FloatArray, radius: float):
    n = len(a)
    lines = lumen._lines
    M = lines.index.count
    ends = np.concatenate([a, b])
    v_end, g_end, d_end = lumen.wall_distance(ends)
    # every point x of a link has d(x) <= min(d(a), d(b)) + |b - a|, so the segments that can
    # be nearest to any of its points lie within that + half the link of its midpoint
    half = 0.5 * np.linalg.norm(b - a, axis=-1)
    m = 0.5 * (a + b)
    reach = np.minimum(d_end[:n], d_end[n:]) + 3.0 * half + 1e-12
    if n * M <= _DENSE_PAIRS:
        li, seg = np.repeat(np.arange(n), M), np.tile(np.arange(M), n)
    else:
        li, seg = lines.index.within(m, reach)
    starts = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(li, minlength=n), out=starts[1:])
    seg = np.ascontiguousarray(seg, dtype=np.int64)
    lc, t = lumen._cuts(a, b, li, seg)
    # evaluate at every cut and just either side of it: the value may jump where the nearest
    # centreline point jumps from one segment to the next
    eps = 1e-9
    link = np.concatenate([lc, lc, lc])
    tt = np.concatenate([t, np.clip(t - eps, 0.0, 1.0), np.clip(t + eps, 0.0, 1.0)])
    x = a[link] + tt[:, None] * (b[link] - a[link])
    if len(x):
        v_cut, g_cut, _ = lumen.wall_distance(x, (starts[link], starts[link + 1], seg))
    else:
        v_cut, g_cut = np.zeros(0), np.zeros((0, 3))
    link = np.concatenate([np.arange(n), np.arange(n), link])
    tt = np.concatenate([np.zeros(n), np.ones(n), tt])
    val = np.concatenate([v_end, v_cut])
    grad = np.concatenate([g_end, g_cut])
    best = _group_argmin(link, val, n)
    return val[best] - radius, tt[best], grad[best]


# ------------------------------------------------------------------------------ mesh
@dataclass(frozen=True, slots=True, eq=False)
class SurfaceMesh:
    """A triangulated surface the tentacle must not cross: vertices (V, 3) [m], triangles
    (T, 3) vertex indices (0-based), consistently oriented (each edge shared by two triangles
    runs opposite ways in them; the right-hand normal of (i, j, k) is the side it faces).

    ``closed``: every edge has two triangles (a watertight surface): the allowed side is the
    one the triangles face, e.g. outside an outward-oriented organ. Otherwise the allowed side
    is that of the chain's first link. See the module docstring for the clearance.
    """

    vertices: FloatArray
    triangles: FloatArray
    closed: bool = field(init=False, default=False)
    _v: tuple[FloatArray, FloatArray, FloatArray] = field(
        init=False, repr=False, compare=False, default=()
    )  # type: ignore[assignment]
    _face_normals: FloatArray = field(init=False, repr=False, compare=False, default=None)  # type: ignore[assignment]
    _edge_normals: FloatArray = field(init=False, repr=False, compare=False, default=None)  # type: ignore[assignment]
    _vertex_normals: FloatArray = field(init=False, repr=False, compare=False, default=None)  # type: ignore[assignment]
    _index: _Index = field(init=False, repr=False, compare=False, default=None)  # type: ignore[assignment]
    _sides: dict = field(init=False, repr=False, compare=False, default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        V = _finite_points(self.vertices, "mesh vertices", ("obstacles", "mesh", "vertices_m"), 3)
        tloc = ("obstacles", "mesh", "triangles")
        try:
            raw = np.array(self.triangles)
            T = raw.astype(np.int64)
        except (TypeError, ValueError, OverflowError) as exc:
            raise ProblemError("mesh triangles must be integer vertex indices", tloc) from exc
        if T.ndim != 2 or T.shape[1] != 3 or len(T) < 1:
            raise ProblemError(
                "mesh triangles must be a non-empty list of [i, j, k] index triples", tloc
            )
        if len(T) > MAX_MESH_TRIANGLES:
            raise ProblemError(f"a mesh may have at most {MAX_MESH_TRIANGLES} triangles", tloc)
        if raw.dtype.kind not in "iu" and not np.array_equal(raw, T):
            bad = int(np.flatnonzero(np.any(raw != T, axis=1))[0])
            raise ProblemError(
                f"mesh triangle {bad} has indices that are not integers", (*tloc, bad)
            )
        out = np.flatnonzero(np.any((T < 0) | (len(V) <= T), axis=1))
        if out.size:
            i = int(out[0])
            bad_v = int(T[i][(T[i] < 0) | (T[i] >= len(V))][0])
            raise ProblemError(
                f"mesh triangle {i} refers to vertex {bad_v}, outside 0..{len(V) - 1}",
                (*tloc, i),
            )
        rep = np.flatnonzero((T[:, 0] == T[:, 1]) | (T[:, 1] == T[:, 2]) | (T[:, 0] == T[:, 2]))
        if rep.size:
            raise ProblemError(
                f"mesh triangle {int(rep[0])} repeats a vertex (a degenerate triangle)",
                (*tloc, int(rep[0])),
            )
        v0, v1, v2 = V[T[:, 0]], V[T[:, 1]], V[T[:, 2]]
        n = np.cross(v1 - v0, v2 - v0)
        area2 = np.linalg.norm(n, axis=-1)
        longest = np.max(
            np.stack(
                [
                    np.linalg.norm(v1 - v0, axis=-1),
                    np.linalg.norm(v2 - v1, axis=-1),
                    np.linalg.norm(v0 - v2, axis=-1),
                ]
            ),
            axis=0,
        )
        flat = np.flatnonzero(area2 <= 1e-10 * longest**2)
        if flat.size:
            i = int(flat[0])
            raise ProblemError(
                f"mesh triangle {i} is degenerate (its vertices are collinear or coincide)",
                (*tloc, i),
            )
        # orientation: a directed edge used twice means two neighbours disagree (or more than
        # two triangles meet at the edge)
        nv = np.int64(len(V))
        heads = T.ravel()
        tails = T[:, [1, 2, 0]].ravel()
        directed = heads * nv + tails
        uniq, counts = np.unique(directed, return_counts=True)
        if np.any(counts > 1):
            key = uniq[np.argmax(counts > 1)]
            both = np.flatnonzero(directed == key) // 3
            raise ProblemError(
                f"mesh triangles {int(both[0])} and {int(both[1])} run along the edge "
                f"({int(key // nv)}, {int(key % nv)}) the same way: the triangles are not "
                "consistently oriented (or more than two meet at that edge)",
                (*tloc, int(both[1])),
            )
        closed = bool(np.all(np.isin(tails * nv + heads, uniq)))
        fn = n / area2[:, None]
        # pseudo-normals (angle-weighted at vertices, the mean of the faces at edges) make the
        # side of a point exact from its nearest surface point, whatever feature that is
        und = np.minimum(heads, tails) * nv + np.maximum(heads, tails)
        ekey, einv = np.unique(und, return_inverse=True)
        esum = np.zeros((len(ekey), 3))
        np.add.at(esum, einv, np.repeat(fn, 3, axis=0))
        # edge (T[:, k], T[:, k+1]) is opposite vertex k+2
        en = np.empty((len(T), 3, 3))
        e_of = einv.reshape(-1, 3)
        for k in range(3):
            en[:, (k + 2) % 3] = esum[e_of[:, k]]
        en /= np.maximum(np.linalg.norm(en, axis=-1), _TINY)[..., None]
        vn = np.zeros((len(V), 3))
        corners = (v0, v1, v2)
        for k in range(3):
            e1 = corners[(k + 1) % 3] - corners[k]
            e2 = corners[(k + 2) % 3] - corners[k]
            cosang = _dot(e1, e2) / (np.linalg.norm(e1, axis=-1) * np.linalg.norm(e2, axis=-1))
            ang = np.arccos(np.clip(cosang, -1.0, 1.0))
            np.add.at(vn, T[:, k], ang[:, None] * fn)
        vn /= np.maximum(np.linalg.norm(vn, axis=-1), _TINY)[:, None]
        centre = (v0 + v1 + v2) / 3.0
        rad = np.max(np.stack([np.linalg.norm(c - centre, axis=-1) for c in corners]), axis=0)
        T.setflags(write=False)
        object.__setattr__(self, "vertices", V)
        object.__setattr__(self, "triangles", T)
        object.__setattr__(self, "closed", closed)
        object.__setattr__(self, "_v", (v0, v1, v2))
        object.__setattr__(self, "_face_normals", fn)
        object.__setattr__(self, "_edge_normals", en)
        object.__setattr__(self, "_vertex_normals", vn)
        object.__setattr__(self, "_index", _Index(centre, rad))
        object.__setattr__(self, "_sides", {})

    # ---------------------------------------------------------------- nearest queries
    def _csr(self, x: FloatArray, half: FloatArray, bound: FloatArray):
        """Candidate triangles of queries at x (half-extent ``half``) within ``bound``, as
        CSR lists (starts (Q+1,), triangle indices)."""
        n = len(x)
        qi, pk = _pairs(self._index, x, half, bound)
        starts = np.zeros(n + 1, dtype=np.int64)
        np.cumsum(np.bincount(qi, minlength=n), out=starts[1:])
        return starts, np.ascontiguousarray(pk, dtype=np.int64)

    def nearest_to_segments(self, a: FloatArray, b: FloatArray):
        """For segments a_i b_i (N, 3): (triangle (N,), s on the segment, nearest surface
        point q (N, 3), distance (N,)), exact."""
        a = np.ascontiguousarray(a, dtype=np.float64)
        b = np.ascontiguousarray(b, dtype=np.float64)
        n = len(a)
        m, half = 0.5 * (a + b), 0.5 * np.linalg.norm(b - a, axis=-1)
        tri = np.empty(n, dtype=np.int64)
        s = np.empty(n)
        q = np.empty((n, 3))
        d = np.empty(n)
        # a few triangles near the midpoint bound the distance; then every triangle whose
        # bounding sphere comes within that bound is a candidate
        seeds = np.ascontiguousarray(self._index.seeds(m), dtype=np.int64)
        k = seeds.shape[1]
        args = (*self._v, self._index.centres, self._index.radii)
        _gk.nearest_triangle_to_segments(
            a,
            b,
            *args,
            np.arange(0, n * k + 1, k),
            seeds.ravel(),
            np.full(n, np.inf),
            tri,
            s,
            q,
            d,
        )
        bound = d * (1.0 + 1e-9) + 1e-15
        starts, cand = self._csr(m, half, bound)
        tri2, s2, q2, d2 = np.empty_like(tri), np.empty_like(s), np.empty_like(q), np.empty_like(d)
        _gk.nearest_triangle_to_segments(a, b, *args, starts, cand, bound, tri2, s2, q2, d2)
        better = (tri2 >= 0) & (d2 < d)
        tri[better], s[better], q[better], d[better] = (
            tri2[better],
            s2[better],
            q2[better],
            d2[better],
        )
        return tri, s, q, d

    def nearest_to_points(
        self, x: FloatArray, ranges: tuple[FloatArray, FloatArray, FloatArray] | None = None
    ):
        """For points x (P, 3): (triangle (P,), nearest surface point q (P, 3), distance).

        ``ranges`` (lo, hi, candidates[, bound]): point i's nearest triangle is among
        candidates[lo_i:hi_i] (a superset of those that can be nearest), and no farther than
        bound_i [m] if given; None: the index finds them."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        n = len(x)
        tri = np.empty(n, dtype=np.int64)
        q = np.empty((n, 3))
        d = np.empty(n)
        args = (*self._v, self._index.centres, self._index.radii)
        if ranges is not None:
            lo, hi, cand = ranges[:3]
            init = ranges[3] if len(ranges) > 3 else np.full(n, np.inf)  # type: ignore[misc]
            _gk.nearest_triangle_to_points(x, *args, lo, hi, cand, init, tri, q, d)
            return tri, q, d
        seeds = np.ascontiguousarray(self._index.seeds(x), dtype=np.int64)
        k = seeds.shape[1]
        lo = np.arange(0, n * k, k)
        _gk.nearest_triangle_to_points(
            x, *args, lo, lo + k, seeds.ravel(), np.full(n, np.inf), tri, q, d
        )
        bound = d * (1.0 + 1e-9) + 1e-15
        starts, cand = self._csr(x, np.zeros(n), bound)
        tri2, q2, d2 = np.empty_like(tri), np.empty_like(q), np.empty_like(d)
        _gk.nearest_triangle_to_points(x, *args, starts[:-1], starts[1:], cand, bound, tri2, q2, d2)
        better = (tri2 >= 0) & (d2 < d)
        tri[better], q[better], d[better] = tri2[better], q2[better], d2[better]
        return tri, q, d

    def pseudo_normals(self, tri: FloatArray, q: FloatArray) -> FloatArray:
        """The surface's pseudo-normal (N, 3) at points q on triangles tri: the face's normal
        inside it, the mean of the two faces' on an edge, angle-weighted at a vertex."""
        v0, v1, v2 = (v[tri] for v in self._v)
        e0, e1, w = v1 - v0, v2 - v0, q - v0
        d00, d01, d11 = _dot(e0, e0), _dot(e0, e1), _dot(e1, e1)
        d20, d21 = _dot(w, e0), _dot(w, e1)
        den = d00 * d11 - d01 * d01
        bary = np.empty((len(tri), 3))
        bary[:, 1] = (d11 * d20 - d01 * d21) / den
        bary[:, 2] = (d00 * d21 - d01 * d20) / den
        bary[:, 0] = 1.0 - bary[:, 1] - bary[:, 2]
        zero = bary < 1e-9
        nz = zero.sum(axis=1)
        out = self._face_normals[tri].copy()
        edge = nz == 1
        if edge.any():
            k = np.argmax(zero[edge], axis=1)
            out[edge] = self._edge_normals[tri[edge], k]
        vert = nz >= 2
        if vert.any():
            k = np.argmax(bary[vert], axis=1)
            out[vert] = self._vertex_normals[self.triangles[tri[vert], k]]
        return out

    def signed_distance(
        self, x: FloatArray, ranges: tuple[FloatArray, FloatArray, FloatArray] | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """Distance to the surface of points x (P, 3), positive on the side the triangles
        face, and the unit direction (P, 3) in which it grows (``ranges``: as in
        ``nearest_to_points``)."""
        tri, q, d = self.nearest_to_points(x, ranges)
        n = self.pseudo_normals(tri, q)
        side = np.where(_dot(x - q, n) >= 0.0, 1.0, -1.0)
        grad = side[:, None] * (x - q) / np.maximum(d, _TINY)[:, None]
        on = d <= 1e-15
        grad[on] = n[on]
        return side * d, grad

    def encloses(self, point: object = (0.0, 0.0, 0.0)) -> bool:
        """Whether a point [m] (default: the insertion point) lies on the forbidden side of a
        closed mesh: e.g. an outward-oriented lumen surface around the insertion point, which
        keeps the tentacle outside it (its triangles should face inward). For messages that
        say why every shape is in contact; False for an open mesh."""
        if not self.closed:
            return False
        x = np.asarray(point, dtype=np.float64).reshape(1, 3)
        return bool(self.signed_distance(x)[0][0] < 0.0)

    def allowed_side(self, reference: FloatArray) -> float:
        """+1: the allowed side is the one the triangles face, -1: the other. Closed: +1.
        Open: the side of the chain's first link (``reference`` (2, 3): its two ends; the
        first end that is not on the surface decides: the insertion point, unless it lies on
        the surface)."""
        if self.closed:
            return 1.0
        ref = np.asarray(reference, dtype=np.float64).reshape(-1, 3)
        key = ref[0].tobytes()
        side = self._sides.get(key)
        if side is None:
            sd, _ = self.signed_distance(ref)
            side = next((1.0 if v > 0.0 else -1.0 for v in sd if abs(v) > 1e-12), 1.0)
            if abs(sd[0]) > 1e-12:  # decided by the insertion point alone: keep it
                if len(self._sides) > 64:
                    self._sides.clear()
                self._sides[key] = side
        return side

    def link_terms(self, a: FloatArray, b: FloatArray, radius: float, reference: FloatArray):
        """(clearance (N,) [m], t (N,), normal (N, 3)) of links a_i b_i (module docstring)."""
        sigma = self.allowed_side(reference)
        tri, s, q, d = self.nearest_to_segments(a, b)
        x = a + s[:, None] * (b - a)
        n = self.pseudo_normals(tri, q)
        side = sigma * np.where(_dot(x - q, n) >= 0.0, 1.0, -1.0)
        value = d.copy()
        normal = (x - q) / np.maximum(d, _TINY)[:, None]
        # a link that crosses the surface (or, closed, lies on its far side) gets the signed
        # distance of its deepest point
        deep = (d <= 0.0) | ((side < 0.0) if self.closed else np.zeros(len(d), dtype=bool))
        if deep.any():
            J = np.flatnonzero(deep)
            t_j, f_j, g_j = self._deepest(a[J], b[J], sigma)
            value[J] = np.minimum(f_j, 0.0)
            s = s.copy()
            s[J] = t_j
            normal[J] = g_j
        return value - radius, s, normal

    def _deepest(self, a: FloatArray, b: FloatArray, sigma: float):
        """The least allowed-side signed distance along links a_i b_i: (t, value, gradient),
        by sampling the link and refining the best sample's bracket by golden sections."""

        n = len(a)
        # the triangles that can be nearest to any point of a link: d(x) <= min(d(a), d(b)) +
        # |b - a| on it, so they lie within that plus half the link of its midpoint
        _, _, d_ends = self.nearest_to_points(np.concatenate([a, b]))
        half = 0.5 * np.linalg.norm(b - a, axis=-1)
        starts, cand = self._csr(
            0.5 * (a + b), half, np.minimum(d_ends[:n], d_ends[n:]) + 2.0 * half + 1e-12
        )

        length = 2.0 * half

        def f(t: FloatArray, rows: FloatArray | None = None) -> tuple[FloatArray, FloatArray]:
            rows = np.arange(n) if rows is None else rows
            aa, bb = a[rows], b[rows]
            x = aa + t[:, None] * (bb - aa)
            # d(x) is no more than an end's distance plus the way to it: prunes the search
            L = length[rows]
            bound = np.minimum(d_ends[rows] + t * L, d_ends[n + rows] + (1.0 - t) * L)
            ranges = (starts[rows], starts[rows + 1], cand, bound * (1.0 + 1e-9) + 1e-15)
            sd, g = self.signed_distance(x, ranges)
            return sigma * sd, sigma * g

        K = 16
        ts = np.linspace(0.0, 1.0, K + 1)
        vals = f(np.tile(ts, n), np.repeat(np.arange(n), K + 1))[0].reshape(n, K + 1)
        k = np.argmin(vals, axis=1)
        lo = ts[np.maximum(k - 1, 0)]
        hi = ts[np.minimum(k + 1, K)]
        ratio = (math.sqrt(5.0) - 1.0) / 2.0
        c1 = hi - ratio * (hi - lo)
        c2 = lo + ratio * (hi - lo)
        f1, f2 = f(c1)[0], f(c2)[0]
        for _ in range(30):
            left = f1 < f2
            hi = np.where(left, c2, hi)
            lo = np.where(left, lo, c1)
            new = np.where(left, hi - ratio * (hi - lo), lo + ratio * (hi - lo))
            fn = f(new)[0]
            c2, f2, c1, f1 = (
                np.where(left, c1, new),
                np.where(left, f1, fn),
                np.where(left, new, c2),
                np.where(left, fn, f2),
            )
        t_best = np.where(f1 < f2, c1, c2)
        # the refined point or the best sample, whichever is lower
        t_all = np.stack([t_best, ts[k]], axis=1)
        v_all, g_all = f(t_all.ravel(), np.repeat(np.arange(n), 2))
        v_all, g_all = v_all.reshape(n, 2), g_all.reshape(n, 2, 3)
        pick = np.argmin(v_all, axis=1)
        r = np.arange(n)
        return t_all[r, pick], v_all[r, pick], g_all[r, pick]


# ------------------------------------------------------------------------ dispatch
def link_terms(
    obstacle: object, a: FloatArray, b: FloatArray, radius: float, reference: FloatArray
):
    """(clearance (N,) [m], t (N,), normal (N, 3)) of links a_i b_i (N, 3) to one 3-D obstacle
    (see the module docstring)."""
    if isinstance(obstacle, Sphere):
        return _sphere_terms(obstacle, a, b, radius)
    if isinstance(obstacle, Tube):
        return _tube_terms(obstacle, a, b, radius)
    if isinstance(obstacle, Lumen):
        return _lumen_terms(obstacle, a, b, radius)
    if isinstance(obstacle, SurfaceMesh):
        return obstacle.link_terms(a, b, radius, reference)
    raise ProblemError(
        f"a {type(obstacle).__name__} is a planar obstacle; a 3-D chain needs Sphere, Tube, "
        "Lumen or SurfaceMesh obstacles",
        ("obstacles",),
    )


SPATIAL_OBSTACLES: tuple[type, ...] = (Sphere, Tube, Lumen, SurfaceMesh)


# ------------------------------------------------------------------ building meshes
def check_not_enclosed(points: FloatArray, obstacles: object) -> None:
    """Raise ProblemError, located at the obstacle, when the insertion point (``points[0]``
    [m], the desired chain's first joint) lies inside a closed surface mesh whose triangles
    face outward: such a mesh keeps the tentacle out, so every shape would be in contact.
    That is almost always a lumen or an anatomy meant to keep the tentacle *in*, sent with
    the outward orientation of STL files; the message says how to send it the other way."""
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        return
    for o, obstacle in enumerate(obstacles):  # type: ignore[arg-type]
        if not (isinstance(obstacle, SurfaceMesh) and obstacle.encloses(P[0])):
            continue
        inside = int(np.count_nonzero(obstacle.signed_distance(P)[0] < 0.0))
        raise ProblemError(
            f"the path lies inside obstacle {o}, a closed surface mesh whose triangles "
            f"face outward (the insertion point and {inside - 1} of the desired chain's "
            f"other {len(P) - 1} joints are inside it), so the tentacle would have to stay "
            "outside it and every shape is in contact. If it is the wall of a lumen or an "
            "anatomy the tentacle moves inside, reverse every triangle ([i, j, k] -> "
            "[i, k, j]) so they face inward; a tubular lumen can also be sent as "
            "{'lumen': {'centerline_m', 'radius_m'}}",
            ("obstacles", o),
        )


def tube_mesh(
    centerline: object,
    radius: float | object,
    *,
    sides: int = 24,
    caps: bool = False,
) -> SurfaceMesh:
    """A lumen's wall as a SurfaceMesh: a tube of ``radius`` [m] (one, or one per centreline
    point) around ``centerline`` (M, 3) [m], a ring of ``sides`` vertices at every centreline
    point (the rings' frames transported along the centreline without twist), its triangles
    facing the inside. Open ends (``caps`` False): the tentacle stays on the side of its first
    link; with caps the mesh is closed and, facing inward, keeps the tentacle inside.

    For tests and tutorials (a segmented lumen from a scan comes as a mesh file instead).
    """
    loc = ("centerline_m",)
    C = _finite_points(centerline, "tube centreline", loc, 2)
    r = np.broadcast_to(np.asarray(radius, dtype=np.float64), (len(C),))
    if not np.all(np.isfinite(r) & (r > 0.0)):
        raise ProblemError("tube radius must be positive and finite", ("radius_m",))
    if not (isinstance(sides, int) and sides >= 3):
        raise ProblemError("a tube mesh needs at least 3 sides", ("sides",))
    seg = np.diff(C, axis=0)
    lengths = np.linalg.norm(seg, axis=-1)
    if np.any(lengths <= 0.0):
        raise ProblemError(
            "tube centreline repeats a point", (*loc, int(np.argmax(lengths <= 0.0)) + 1)
        )
    u = seg / lengths[:, None]
    tangent = np.vstack([u[:1], u[:-1] + u[1:], u[-1:]])
    tangent /= np.linalg.norm(tangent, axis=-1, keepdims=True)
    # first normal: normal to the first tangent; then parallel transport
    normal = np.empty_like(tangent)
    normal[0] = _perpendicular(tangent[:1])[0]
    for i in range(1, len(C)):
        w = np.cross(tangent[i - 1], tangent[i])
        s, c = float(np.linalg.norm(w)), float(tangent[i - 1] @ tangent[i])
        n = normal[i - 1]
        if s > 1e-15:
            k = w / s
            ang = math.atan2(s, c)
            n = (
                n * math.cos(ang)
                + np.cross(k, n) * math.sin(ang)
                + k * (k @ n) * (1 - math.cos(ang))
            )
        n = n - (n @ tangent[i]) * tangent[i]
        normal[i] = n / np.linalg.norm(n)
    binormal = np.cross(tangent, normal)
    ang = 2.0 * math.pi * np.arange(sides) / sides
    V = (
        C[:, None, :]
        + r[:, None, None]
        * (
            np.cos(ang)[None, :, None] * normal[:, None, :]
            + np.sin(ang)[None, :, None] * binormal[:, None, :]
        )
    ).reshape(-1, 3)
    i = np.arange(len(C) - 1)[:, None]
    k = np.arange(sides)[None, :]
    A = i * sides + k
    B = i * sides + (k + 1) % sides
    Cq = (i + 1) * sides + (k + 1) % sides
    D = (i + 1) * sides + k
    tris = [np.stack([A, Cq, B], -1).reshape(-1, 3), np.stack([A, D, Cq], -1).reshape(-1, 3)]
    if caps:
        first, last = len(V), len(V) + 1
        V = np.vstack([V, C[:1], C[-1:]])
        ring0 = np.arange(sides)
        ring1 = (len(C) - 1) * sides + np.arange(sides)
        tris.append(np.stack([np.full(sides, first), ring0, np.roll(ring0, -1)], -1))
        tris.append(np.stack([np.full(sides, last), np.roll(ring1, -1), ring1], -1))
    return SurfaceMesh(vertices=V, triangles=np.concatenate(tris))
