"""The axially magnetised cylinder's field (Derby and Olbert 2010, as magpylib evaluates it),
compiled, to the bit what ``magpylib.core.magnet_cylinder_axial_Bfield`` returns.

Why: an insertion in the magnets' field calls it at every Newton iteration (11 stencil
points per link and magnet, `solvers._fields.magnet_field`), and magpylib's vectorised
form (Bulirsch's ``cel`` in numpy, four calls, a dozen array temporaries per iteration) was
~30 % of a 3-D magnet-pose design's CPU. The same operations in one compiled loop give the
same numbers, so no design changes.

Why "to the bit" holds: every operation is the one magpylib performs, in its order (IEEE
+, -, *, /, sqrt are correctly rounded in numpy and in numba without fastmath; numba emits
no fused multiply-add without it). Two details of magpylib are kept on purpose:

* its vectorised ``cel`` (arrays of 10 or more entries) iterates *every* entry until *all*
  have converged (one iteration count per call, the largest), while arrays of fewer than
  10 entries go through its scalar ``cel``, each entry stopping on its own;
* an entry with ``kc == 0`` gives NaN, a ``p <= 0`` (a point on the cylinder's radius)
  takes Bulirsch's other branch.

`tests/unit/test_magnet_kernels.py` compares the two with ``array_equal`` on points near and
far, on the radius, on the axis and in both size regimes.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

__all__ = ["CEL_ERRORTOL", "CEL_SCALAR_THRESHOLD", "cylinder_axial_b"]

CEL_SCALAR_THRESHOLD = 10  # magpylib's _CEL_SCALAR_THRESHOLD (special_cel.py)
CEL_ERRORTOL = 1e-8  # magpylib's _CEL_ERRORTOL


@njit(cache=True, error_model="numpy")
def _cel_scalar(kc: float, p: float, c: float, s: float) -> float:  # pragma: no cover
    # magpylib's _cel_scalar (the caller ensures kc != 0)
    if p > 0:
        p = math.sqrt(p)
        s /= p
    else:
        f = kc * kc
        q = 1 - f
        g = 1 - p
        f -= p
        q *= s - c * p
        p = math.sqrt(f / g)
        c = (c - s) / g
        s = -q / (g * g * p) + c * p
    em = 1.0
    qc = abs(kc)
    kk = qc
    while True:
        g = kk / p
        c, s = c + s / p, 2 * (s + c * g)
        p += g
        g = em
        em += qc
        if abs(g - qc) <= g * CEL_ERRORTOL:
            break
        qc = 2 * math.sqrt(kk)
        kk = em * qc
    return (math.pi / 2) * (s + c * em) / (em * (em + p))


@njit(cache=True, error_model="numpy")
def _cel(  # pragma: no cover
    kc: FloatArray, p: FloatArray, c: FloatArray, s: FloatArray
) -> FloatArray:
    """magpylib's _cel: the scalar form entry by entry below the threshold, else the
    vectorised form (one iteration count for all entries)."""
    n = kc.size
    out = np.empty(n)
    if n < CEL_SCALAR_THRESHOLD:
        for i in range(n):
            out[i] = np.nan if kc[i] == 0 else _cel_scalar(kc[i], p[i], c[i], s[i])
        return out
    pp = p.copy()
    cc = c.copy()
    ss = s.copy()
    for i in range(n):
        if pp[i] <= 0:
            f = kc[i] * kc[i]
            q = 1 - f
            g = 1 - pp[i]
            f -= pp[i]
            q *= ss[i] - cc[i] * pp[i]
            pp[i] = math.sqrt(f / g)
            cc[i] = (cc[i] - ss[i]) / g
            ss[i] = -q / (g * g * pp[i]) + cc[i] * pp[i]
        else:
            pp[i] = math.sqrt(pp[i])
            ss[i] /= pp[i]
    em = np.ones(n)
    qc = np.empty(n)
    for i in range(n):
        qc[i] = 1.0 if kc[i] == 0 else abs(kc[i])
    kk = qc.copy()
    g = np.empty(n)
    while True:
        done = True
        for i in range(n):
            gi = kk[i] / pp[i]
            c_old = cc[i]
            cc[i] = c_old + ss[i] / pp[i]
            ss[i] = 2 * (ss[i] + c_old * gi)
            pp[i] += gi
            g[i] = em[i]
            em[i] += qc[i]
            if not (abs(g[i] - qc[i]) <= g[i] * CEL_ERRORTOL):
                done = False
        if done:
            break
        for i in range(n):
            qc[i] = 2 * math.sqrt(kk[i])
            kk[i] = em[i] * qc[i]
    for i in range(n):
        out[i] = np.nan if kc[i] == 0 else (math.pi / 2) * (ss[i] + cc[i] * em[i]) / (
            em[i] * (em[i] + pp[i]))
    return out


@njit(cache=True, error_model="numpy")
def _cylinder_axial_b(  # pragma: no cover
    z0: FloatArray, r: FloatArray, z: FloatArray
) -> FloatArray:
    n = z0.size
    zph = z + z0
    zmh = z - z0
    dpr = 1 + r
    dmr = 1 - r
    sq0 = np.sqrt(zmh * zmh + dpr * dpr)
    sq1 = np.sqrt(zph * zph + dpr * dpr)
    k1 = np.sqrt((zph * zph + dmr * dmr) / (zph * zph + dpr * dpr))
    k0 = np.sqrt((zmh * zmh + dmr * dmr) / (zmh * zmh + dpr * dpr))
    gamma = dmr / dpr
    one = np.ones(n)
    g2 = gamma * gamma
    c1 = _cel(k1, one, one, -one)
    c0 = _cel(k0, one, one, -one)
    d1 = _cel(k1, g2, one, gamma)
    d0 = _cel(k0, g2, one, gamma)
    out = np.zeros((3, n))
    for i in range(n):
        out[0, i] = (c1[i] / sq1[i] - c0[i] / sq0[i]) / np.pi
        out[2, i] = 1 / dpr[i] * (zph[i] * d1[i] / sq1[i] - zmh[i] * d0[i] / sq0[i]) / np.pi
    return out


def cylinder_axial_b(z0: FloatArray, r: FloatArray, z: FloatArray) -> FloatArray:
    """(Br, Bphi, Bz) (3, n) [T per T of polarisation] of n axially magnetised cylinders in
    cylindrical coordinates, lengths in units of each cylinder's radius (z0 its half height,
    r and z the point's): ``magpylib.core.magnet_cylinder_axial_Bfield``'s arguments and
    result, to the bit."""
    return _cylinder_axial_b(
        np.ascontiguousarray(z0, dtype=np.float64),
        np.ascontiguousarray(r, dtype=np.float64),
        np.ascontiguousarray(z, dtype=np.float64),
    )


# ---------------------------------------------------------------------------- the stencil
# `solvers._fields.magnet_field`'s elementwise work in compiled loops, each expression the
# numpy one's, in its order (the matrix products stay numpy's: BLAS may fuse their
# multiply-adds, a loop would not, and the bits would differ)
@njit(cache=True, error_model="numpy")
def stencil_points(  # pragma: no cover
    P: FloatArray, hg: FloatArray, hc: FloatArray, offsets: FloatArray, n_gradient: int
) -> FloatArray:
    """The observation points (M, S N, 3) of the stencil: P (N, 3) itself, then P + hg o
    for the first ``n_gradient`` offsets o (rows of ``offsets``), then P + hc o for the
    rest; hg, hc (M, N) the steps per magnet and point."""
    M, N = hg.shape
    S = 1 + offsets.shape[0]
    out = np.empty((M, S * N, 3))
    for m in range(M):
        for n in range(N):
            for j in range(3):
                out[m, n, j] = P[n, j]
        for s in range(1, S):
            o = offsets[s - 1]
            for n in range(N):
                h = hg[m, n] if s <= n_gradient else hc[m, n]
                for j in range(3):
                    out[m, s * N + n, j] = P[n, j] + h * o[j]
    return out


@njit(cache=True, error_model="numpy")
def cylinder_local_b(  # pragma: no cover
    loc: FloatArray, radius: FloatArray, half: FloatArray, remanence: FloatArray
) -> FloatArray:
    """B (n, 3) [T] in each cylinder's own frame at the local points ``loc`` (n, 3), per
    point its cylinder's radius, half height [m] and remanence [T]: `magnets_b`'s
    cylindrical-to-Cartesian step around `cylinder_axial_b`."""
    n = loc.shape[0]
    rho = np.empty(n)
    for i in range(n):
        rho[i] = np.hypot(loc[i, 0], loc[i, 1])
    Bc = _cylinder_axial_b(half / radius, rho / radius, loc[:, 2] / radius)
    out = np.empty((n, 3))
    for i in range(n):
        if rho[i] > 0:
            cos = loc[i, 0] / rho[i]
            sin = loc[i, 1] / rho[i]
        else:
            cos = 1.0
            sin = 0.0
        out[i, 0] = Bc[0, i] * cos * remanence[i]
        out[i, 1] = Bc[0, i] * sin * remanence[i]
        out[i, 2] = Bc[2, i] * remanence[i]
    return out


@njit(cache=True, error_model="numpy")
def stencil_derivatives(  # pragma: no cover
    F: FloatArray, hg: FloatArray, hc: FloatArray, curvature: bool, sym3: np.ndarray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """B (M, N, 3), G (M, N, 3, 3) and (``curvature``) H (M, N, 3, 3, 3) from the stencil's
    fields F (M, S, N, 3): `solvers._fields.magnet_field`'s differences, completed by
    curl B = 0 and div B = 0 (H is (0, N, 3, 3, 3) without curvature)."""
    M, _, N, _ = F.shape
    B = np.empty((M, N, 3))
    G = np.empty((M, N, 3, 3))
    H = np.empty((M if curvature else 0, N, 3, 3, 3))
    dx = np.empty(3)
    dy = np.empty(3)
    fxx = np.empty(3)
    fyy = np.empty(3)
    fxy = np.empty(3)
    T = np.empty(10)
    for m in range(M):
        for n in range(N):
            two_h = 2 * hg[m, n]
            for i in range(3):
                B[m, n, i] = F[m, 0, n, i]
                dx[i] = (F[m, 1, n, i] - F[m, 2, n, i]) / two_h
                dy[i] = (F[m, 3, n, i] - F[m, 4, n, i]) / two_h
            gxy = 0.5 * (dx[1] + dy[0])
            G[m, n, 0, 0] = dx[0]
            G[m, n, 1, 1] = dy[1]
            G[m, n, 0, 1] = gxy
            G[m, n, 1, 0] = gxy
            G[m, n, 0, 2] = dx[2]
            G[m, n, 2, 0] = dx[2]
            G[m, n, 1, 2] = dy[2]
            G[m, n, 2, 1] = dy[2]
            G[m, n, 2, 2] = -(dx[0] + dy[1])
            if not curvature:
                continue
            h2 = hc[m, n] * hc[m, n]
            for i in range(3):
                b = B[m, n, i]
                fxx[i] = (F[m, 5, n, i] - 2 * b + F[m, 6, n, i]) / h2
                fyy[i] = (F[m, 7, n, i] - 2 * b + F[m, 8, n, i]) / h2
            for i in range(3):
                b = B[m, n, i]
                fxy[i] = (F[m, 9, n, i] + F[m, 10, n, i] - 2 * b) / (2 * h2) - 0.5 * (
                    fxx[i] + fyy[i])
            T[0] = fxx[0]  # xxx
            T[1] = 0.5 * (fxx[1] + fxy[0])  # xxy
            T[2] = fxx[2]  # xxz
            T[3] = 0.5 * (fyy[0] + fxy[1])  # xyy
            T[4] = fxy[2]  # xyz
            T[5] = -(T[0] + T[3])  # xzz
            T[6] = fyy[1]  # yyy
            T[7] = fyy[2]  # yyz
            T[8] = -(T[1] + T[6])  # yzz
            T[9] = -(T[2] + T[7])  # zzz
            for q in range(27):
                H[m, n, q // 9, (q // 3) % 3, q % 3] = T[sym3[q]]
    return B, G, H


# ------------------------------------------------------------------- the whole evaluation
@njit(cache=True, error_model="numpy")
def cylinders_field(  # pragma: no cover
    P: FloatArray,
    positions: FloatArray,
    frames: FloatArray,
    radius: FloatArray,
    half: FloatArray,
    remanence: FloatArray,
    gradient_rel: float,
    curvature_rel: float,
    offsets: FloatArray,
    curvature: bool,
    sym3: np.ndarray,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """`PermanentMagnets`' whole evaluation for M axially magnetised cylinders at the points
    P (N, 3) [m], in one compiled call: the surface distances (M, N) [m] (`_distances`), then
    (if every distance is > 0; otherwise only the distances, the caller raising) per magnet
    B (M, N, 3), G (M, N, 3, 3) and H (M, N, 3, 3, 3) (`solvers._fields.magnet_field`: the
    stencil with steps ``gradient_rel`` and ``curvature_rel`` times the distance, `magnets_b`
    at its points, `stencil_derivatives`). positions (M, 3), frames (M, 3, 3) (columns: the
    magnet's axes), radius, half (height) [m] and remanence [T] (M,).

    Why: in a 3-D pose design the field is evaluated at every Newton iteration of every
    equilibrium, and the NumPy glue around the compiled pieces (two dozen small array
    operations) cost more than their arithmetic. The same numbers to the bit: the matrix
    products are np.dot here, which numba hands to BLAS as NumPy's matmul does (same
    library, same shapes, so the same fused multiply-adds), every other operation is the
    NumPy one in its order, and the cylinder field is evaluated over all magnets' stencil
    points in one `cylinder_local_b` call as `magnets_b` does (magpylib's vectorised cel
    iterates the whole batch to one count). `tests/unit/test_magnet_kernels.py` compares it
    with the NumPy path with array_equal."""
    M = positions.shape[0]
    N = P.shape[0]
    dist = np.empty((M, N))
    for m in range(M):
        local = np.dot(P - positions[m], frames[m])
        for n in range(N):
            a = np.hypot(local[n, 0], local[n, 1]) - radius[m]
            b = np.abs(local[n, 2]) - half[m]
            dist[m, n] = np.hypot(max(a, 0.0), max(b, 0.0)) + min(max(a, b), 0.0)
    empty3 = np.empty((0, N, 3))
    for m in range(M):
        for n in range(N):
            if not dist[m, n] > 0.0:
                return dist, empty3, np.empty((0, N, 3, 3)), np.empty((0, N, 3, 3, 3))
    hg = gradient_rel * dist
    hc = curvature_rel * dist
    n_off = offsets.shape[0] if curvature else 4
    obs = stencil_points(P, hg, hc, offsets[:n_off], 4)  # (M, S N, 3)
    K = obs.shape[1]
    loc = np.empty((M * K, 3))
    r0 = np.empty(M * K)
    hh = np.empty(M * K)
    rem = np.empty(M * K)
    for m in range(M):
        local = np.dot(obs[m] - positions[m], frames[m])
        for k in range(K):
            for j in range(3):
                loc[m * K + k, j] = local[k, j]
            r0[m * K + k] = radius[m]
            hh[m * K + k] = half[m]
            rem[m * K + k] = remanence[m]
    Bl = cylinder_local_b(loc, r0, hh, rem)
    S = 1 + n_off
    F = np.empty((M, S, N, 3))
    for m in range(M):
        world = np.dot(Bl[m * K:(m + 1) * K], frames[m].T)
        for s in range(S):
            for n in range(N):
                for j in range(3):
                    F[m, s, n, j] = world[s * N + n, j]
    B, G, H = stencil_derivatives(F, hg, hc, curvature, sym3)
    return dist, B, G, H
