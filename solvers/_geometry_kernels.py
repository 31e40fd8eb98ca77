"""Compiled nearest-triangle queries of solvers/geometry.py (numba, cached on disk).

The same exact distances as geometry.py's NumPy kernels (``point_triangle``,
``segment_triangle``, which are the reference the tests check these against), one query at a
time over its candidate triangles: a link in the middle of a segmented lumen has hundreds of
triangles about equally near, and NumPy's temporaries, not the arithmetic, dominate there.
Candidates come as CSR lists (``starts`` (Q+1,), ``cand`` triangle indices); a candidate whose
bounding sphere (``centre``, ``rad``) lies farther than the best distance so far is skipped.
"""

from __future__ import annotations

import math

from numba import njit


@njit(cache=True)
def _dot(u, v):  # pragma: no cover - compiled
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


@njit(cache=True)
def _sub(u, v):  # pragma: no cover - compiled
    return (u[0] - v[0], u[1] - v[1], u[2] - v[2])


@njit(cache=True)
def _axpy(a, u, v):  # pragma: no cover - compiled
    """v + a u"""
    return (v[0] + a * u[0], v[1] + a * u[1], v[2] + a * u[2])


@njit(cache=True)
def _cross(u, v):  # pragma: no cover - compiled
    return (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])


@njit(cache=True)
def _row(A, i):  # pragma: no cover - compiled
    return (A[i, 0], A[i, 1], A[i, 2])


@njit(cache=True)
def _closest_on_triangle(p, a, b, c):  # pragma: no cover - compiled
    """Closest point of triangle abc to p (Ericson, Real-Time Collision Detection 5.1.5)."""
    ab = _sub(b, a)
    ac = _sub(c, a)
    ap = _sub(p, a)
    d1 = _dot(ab, ap)
    d2 = _dot(ac, ap)
    if d1 <= 0.0 and d2 <= 0.0:
        return a
    bp = _sub(p, b)
    d3 = _dot(ab, bp)
    d4 = _dot(ac, bp)
    if d3 >= 0.0 and d4 <= d3:
        return b
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        return _axpy(d1 / (d1 - d3), ab, a)
    cp = _sub(p, c)
    d5 = _dot(ab, cp)
    d6 = _dot(ac, cp)
    if d6 >= 0.0 and d5 <= d6:
        return c
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        return _axpy(d2 / (d2 - d6), ac, a)
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        return _axpy((d4 - d3) / ((d4 - d3) + (d5 - d6)), _sub(c, b), b)
    den = 1.0 / (va + vb + vc)
    return _axpy(vc * den, ac, _axpy(vb * den, ab, a))


@njit(cache=True)
def _segment_segment(p1, q1, p2, q2):  # pragma: no cover - compiled
    """(s, t, squared distance) of the closest points of segments p1q1 and p2q2 (Ericson)."""
    d1 = _sub(q1, p1)
    d2 = _sub(q2, p2)
    r = _sub(p1, p2)
    a = _dot(d1, d1)
    e = _dot(d2, d2)
    f = _dot(d2, r)
    tiny = 1e-300
    if a <= tiny and e <= tiny:
        s = 0.0
        t = 0.0
    elif a <= tiny:
        s = 0.0
        t = min(max(f / e, 0.0), 1.0)
    else:
        c = _dot(d1, r)
        if e <= tiny:
            t = 0.0
            s = min(max(-c / a, 0.0), 1.0)
        else:
            b = _dot(d1, d2)
            denom = a * e - b * b
            s = min(max((b * f - c * e) / denom, 0.0), 1.0) if denom > 1e-14 * a * e else 0.0
            t = (b * s + f) / e
            if t < 0.0:
                t = 0.0
                s = min(max(-c / a, 0.0), 1.0)
            elif t > 1.0:
                t = 1.0
                s = min(max((b - c) / a, 0.0), 1.0)
    w = _sub(_axpy(s, d1, p1), _axpy(t, d2, p2))
    return s, t, _dot(w, w)


@njit(cache=True)
def _segment_triangle(a, b, v0, v1, v2):  # pragma: no cover - compiled
    """(s on ab, closest point q on the triangle, squared distance), exact."""
    q_best = _closest_on_triangle(a, v0, v1, v2)
    w = _sub(a, q_best)
    best = _dot(w, w)
    s_best = 0.0
    q = _closest_on_triangle(b, v0, v1, v2)
    w = _sub(b, q)
    d2 = _dot(w, w)
    if d2 < best:
        best, s_best, q_best = d2, 1.0, q
    for k in range(3):
        if k == 0:
            c, d = v0, v1
        elif k == 1:
            c, d = v1, v2
        else:
            c, d = v2, v0
        s, t, d2 = _segment_segment(a, b, c, d)
        if d2 < best:
            best, s_best, q_best = d2, s, _axpy(t, _sub(d, c), c)
    if best > 0.0:  # piercing (Moller-Trumbore on the segment)
        u = _sub(b, a)
        e0 = _sub(v1, v0)
        e1 = _sub(v2, v0)
        pvec = _cross(u, e1)
        det = _dot(e0, pvec)
        scale = math.sqrt(_dot(u, u) * _dot(e0, e0) * _dot(e1, e1))
        if abs(det) > 1e-14 * scale:
            inv = 1.0 / det
            tvec = _sub(a, v0)
            bu = _dot(tvec, pvec) * inv
            qvec = _cross(tvec, e0)
            bv = _dot(u, qvec) * inv
            s = _dot(e1, qvec) * inv
            if bu >= 0.0 and bv >= 0.0 and bu + bv <= 1.0 and 0.0 <= s <= 1.0:
                best, s_best, q_best = 0.0, s, _axpy(s, u, a)
    return s_best, q_best, best


@njit(cache=True)
def nearest_triangle_to_segments(
    a, b, V0, V1, V2, centre, rad, starts, cand, init, tri_out, s_out, q_out, d_out
):  # pragma: no cover - compiled
    """For every segment a_i b_i the nearest of its candidate triangles (exact), among those
    nearer than init[i] (tri_out[i] = -1 if none)."""
    for i in range(a.shape[0]):
        ai = _row(a, i)
        bi = _row(b, i)
        u = _sub(bi, ai)
        uu = _dot(u, u)
        best = init[i] * init[i]
        tri_out[i] = -1
        for j in range(starts[i], starts[i + 1]):
            k = cand[j]
            # the triangle lies within its bounding sphere: skip it if even that is farther
            cp = _sub(_row(centre, k), ai)
            t = min(max(_dot(cp, u) / uu, 0.0), 1.0) if uu > 1e-300 else 0.0
            w = _axpy(-t, u, cp)
            lower = math.sqrt(_dot(w, w)) - rad[k]
            if lower > 0.0 and lower * lower >= best:
                continue
            s, q, d2 = _segment_triangle(ai, bi, _row(V0, k), _row(V1, k), _row(V2, k))
            if d2 < best:
                best = d2
                tri_out[i] = k
                s_out[i] = s
                q_out[i, 0] = q[0]
                q_out[i, 1] = q[1]
                q_out[i, 2] = q[2]
        d_out[i] = math.sqrt(best)


@njit(cache=True)
def nearest_triangle_to_points(
    x, V0, V1, V2, centre, rad, lo, hi, cand, init, tri_out, q_out, d_out
):  # pragma: no cover - compiled
    """For every point x_i the nearest of its candidate triangles cand[lo_i:hi_i] (exact),
    among those nearer than init[i] (tri_out[i] = -1 if none)."""
    for i in range(x.shape[0]):
        xi = _row(x, i)
        best = init[i] * init[i]
        tri_out[i] = -1
        for j in range(lo[i], hi[i]):
            k = cand[j]
            w = _sub(_row(centre, k), xi)
            lower = math.sqrt(_dot(w, w)) - rad[k]
            if lower > 0.0 and lower * lower >= best:
                continue
            q = _closest_on_triangle(xi, _row(V0, k), _row(V1, k), _row(V2, k))
            w = _sub(xi, q)
            d2 = _dot(w, w)
            if d2 < best:
                best = d2
                tri_out[i] = k
                q_out[i, 0] = q[0]
                q_out[i, 1] = q[1]
                q_out[i, 2] = q[2]
        d_out[i] = math.sqrt(best)


@njit(cache=True)
def lumen_values(x, A, B, R0, R1, lo, hi, cand, tol, val, grad, dist):  # pragma: no cover
    """For every point x_i: R(q) - |x_i - q| with q its nearest point on the candidate
    centreline segments A_k B_k, k in cand[lo_i:hi_i] (radius R0_k + t (R1_k - R0_k) along
    each), the least value among the segments within ``tol`` of the nearest (a tie between
    two segments); its gradient and |x_i - q|."""
    for i in range(x.shape[0]):
        xi = _row(x, i)
        dmin = math.inf
        for j in range(lo[i], hi[i]):
            k = cand[j]
            a = _row(A, k)
            u = _sub(_row(B, k), a)
            uu = _dot(u, u)
            t = min(max(_dot(_sub(xi, a), u) / uu, 0.0), 1.0) if uu > 1e-300 else 0.0
            w = _sub(xi, _axpy(t, u, a))
            d = math.sqrt(_dot(w, w))
            if d < dmin:
                dmin = d
        best = math.inf
        bk = -1
        bt = 0.0
        bd = 0.0
        for j in range(lo[i], hi[i]):
            k = cand[j]
            a = _row(A, k)
            u = _sub(_row(B, k), a)
            uu = _dot(u, u)
            t = min(max(_dot(_sub(xi, a), u) / uu, 0.0), 1.0) if uu > 1e-300 else 0.0
            w = _sub(xi, _axpy(t, u, a))
            d = math.sqrt(_dot(w, w))
            if d <= dmin + tol:
                v = R0[k] + t * (R1[k] - R0[k]) - d
                if v < best:
                    best, bk, bt, bd = v, k, t, d
        val[i] = best
        dist[i] = bd
        a = _row(A, bk)
        u = _sub(_row(B, bk), a)
        w = _sub(xi, _axpy(bt, u, a))
        g0 = g1 = g2 = 0.0
        if bd > 1e-15:
            g0, g1, g2 = -w[0] / bd, -w[1] / bd, -w[2] / bd
        if 0.0 < bt < 1.0:
            slope = (R1[bk] - R0[bk]) / _dot(u, u)
            g0 += slope * u[0]
            g1 += slope * u[1]
            g2 += slope * u[2]
        grad[i, 0] = g0
        grad[i, 1] = g1
        grad[i, 2] = g2
