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
