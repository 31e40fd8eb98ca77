"""Compiled planar segment-pair distances (numba, cached on disk), to the bit the NumPy ones
of `solvers.path._segment_pairs`.

Why: a planar design among walls (lumens) asks for the distances of every link to every
wall segment at every insertion, residual and linearisation, and for each nearest pair
once more; there the NumPy version's cost was its calls on (1, M) arrays, not its
arithmetic (scenario E's uniform design: 8004 calls, 3.5 s of its 7.6 s of CPU).

Why "to the bit": every operation is the NumPy one in its order (IEEE +, -, *, / and sqrt
correctly rounded; numba emits no fused multiply-add without fastmath; a sum over two
components is x0 + x1 in both), and NaN passes through np.clip and np.minimum as it does
there. `tests/unit/test_path_kernels.py` checks array_equal against the NumPy version.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["segment_pairs"]


@njit(cache=True, inline="always")
def _clip01(x):  # pragma: no cover - compiled
    # np.clip(x, 0, 1): NaN stays NaN
    if x < 0.0:
        return 0.0
    if x > 1.0:
        return 1.0
    return x


@njit(cache=True, inline="always")
def _minimum(x, y):  # pragma: no cover - compiled
    # np.minimum: NaN wins from either side
    if x != x or x < y:
        return x
    return y


@njit(cache=True, inline="always")
def _point_segment(p0, p1, a0, a1, b0, b1):  # pragma: no cover - compiled
    """path._point_segment_distance of point p from segment ab [m]."""
    ab0 = b0 - a0
    ab1 = b1 - a1
    L2 = ab0 * ab0 + ab1 * ab1
    if not L2 >= 1e-300:  # np.maximum(L2, 1e-300): NaN stays NaN
        L2 = L2 if L2 != L2 else 1e-300
    t = _clip01(((p0 - a0) * ab0 + (p1 - a1) * ab1) / L2)
    d0 = p0 - (a0 + t * ab0)
    d1 = p1 - (a1 + t * ab1)
    return np.sqrt(d0 * d0 + d1 * d1)


@njit(cache=True)
def segment_pairs(a, b, c, d):  # pragma: no cover - compiled
    """path._segment_pairs: for segments a_i b_i (N, 2) and c_j d_j (M, 2), (least
    end-point-to-segment distance (N, M) [m], whether they properly cross (N, M))."""
    N = a.shape[0]
    M = c.shape[0]
    dist = np.empty((N, M))
    cross = np.empty((N, M), dtype=np.bool_)
    for i in range(N):
        A0, A1 = a[i, 0], a[i, 1]
        B0, B1 = b[i, 0], b[i, 1]
        for j in range(M):
            C0, C1 = c[j, 0], c[j, 1]
            D0, D1 = d[j, 0], d[j, 1]
            dist[i, j] = _minimum(
                _minimum(_point_segment(A0, A1, C0, C1, D0, D1),
                         _point_segment(B0, B1, C0, C1, D0, D1)),
                _minimum(_point_segment(C0, C1, A0, A1, B0, B1),
                         _point_segment(D0, D1, A0, A1, B0, B1)),
            )
            # model.cross2(u, v) = u0 v1 - u1 v0
            d1 = (B0 - A0) * (C1 - A1) - (B1 - A1) * (C0 - A0)
            d2 = (B0 - A0) * (D1 - A1) - (B1 - A1) * (D0 - A0)
            d3 = (D0 - C0) * (A1 - C1) - (D1 - C1) * (A0 - C0)
            d4 = (D0 - C0) * (B1 - C1) - (D1 - C1) * (B0 - C0)
            cross[i, j] = (d1 * d2 < 0.0) and (d3 * d4 < 0.0)
    return dist, cross
