"""Compiled steps of `solvers.spatial.descend` (numba, cached on disk), to the bit the NumPy
ones.

Why: in a 3-D design with magnets every equilibrium is found by `descend` (a dense Hessian:
the field couples every link), and per Newton iteration its retraction ``R exp([p]x)``
(re-built from the joint rotations) and its torque norm were a dozen small NumPy calls
each, more than their arithmetic. Here they are one compiled call each.

Why "to the bit": every elementwise operation is the NumPy one in its order (IEEE +, -, *,
/, sqrt correctly rounded; numba emits no fused multiply-add without fastmath), sin, cos
and arctan2 are the C library's in both, and every matrix product is ``np.dot``, which
numba hands to BLAS as NumPy's matmul does (the same library and shapes, so the same fused
multiply-adds inside it). `tests/unit/test_descend_kernels.py` checks array_equal against
`SpatialChain.retract` and `SpatialChain.joint_torques`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ._fieldload_kernels import spatial_load
from ._magnet_kernels import cylinders_field
from ._spatial_kernels import quaternions

__all__ = ["add_block_tridiagonal", "magnets_link_load", "retract", "torque_max"]


@njit(cache=True)
def _exp_stack(phi):  # pragma: no cover - compiled
    """spatial.so3_exp (N, 3, 3) of phi (N, 3): Rodrigues, series below 1e-4 rad."""
    N = phi.shape[0]
    out = np.empty((N, 3, 3))
    P = np.zeros((3, 3))
    for j in range(N):
        x, y, z = phi[j, 0], phi[j, 1], phi[j, 2]
        th2 = x * x + y * y + z * z
        th = np.sqrt(th2)
        if th < 1e-4:
            a = 1.0 - th2 / 6.0
            b = 0.5 - th2 / 24.0
        else:
            a = np.sin(th) / th
            b = (1.0 - np.cos(th)) / (th * th)
        P[0, 1], P[0, 2] = -z, y
        P[1, 0], P[1, 2] = z, -x
        P[2, 0], P[2, 1] = -y, x
        PP = np.dot(P, P)
        for r in range(3):
            for c in range(3):
                eye = 1.0 if r == c else 0.0
                out[j, r, c] = (eye + a * P[r, c]) + b * PP[r, c]
    return out


@njit(cache=True)
def _log_stack(Q):  # pragma: no cover - compiled
    """spatial.so3_log (N, 3) of Q (N, 3, 3), through the compiled quaternions."""
    N = Q.shape[0]
    q = np.empty((N, 4))
    quaternions(Q, q)
    out = np.empty((N, 3))
    for j in range(N):
        v0, v1, v2 = q[j, 1], q[j, 2], q[j, 3]
        s = np.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
        th = 2.0 * np.arctan2(s, q[j, 0])
        scale = 2.0 / max(q[j, 0], 1e-300) if s < 1e-12 else th / s
        out[j, 0] = scale * v0
        out[j, 1] = scale * v1
        out[j, 2] = scale * v2
    return out


@njit(cache=True)
def retract(R, p):  # pragma: no cover - compiled
    """SpatialChain.retract: R_j exp([p_j]x) (N, 3, 3), re-built from its joint rotations
    (R_j = R_{j-1} exp([phi_j]x)) so that it stays in SO(3)."""
    N = R.shape[0]
    E = _exp_stack(p)
    Rn = np.empty((N, 3, 3))
    for j in range(N):
        Rn[j] = np.dot(R[j], E[j])
    Q = np.empty((N, 3, 3))
    if N:
        Q[0] = Rn[0]
    for j in range(1, N):
        Q[j] = np.dot(Rn[j - 1].T, Rn[j])
    Ej = _exp_stack(_log_stack(Q))
    out = np.empty((N, 3, 3))
    acc = np.eye(3)
    for j in range(N):
        acc = np.dot(acc, Ej[j])
        out[j] = acc
    return out


@njit(cache=True)
def torque_max(R, g):  # pragma: no cover - compiled
    """max |tau| of SpatialChain.joint_torques(R, g): tau_i = g_i + Q_{i+1} tau_{i+1},
    Q_{i+1} = R_i^T R_{i+1}."""
    N = R.shape[0]
    tau = g.copy()
    for i in range(N - 2, -1, -1):
        Q = np.dot(R[i].T, R[i + 1])
        t = np.dot(Q, tau[i + 1].copy())
        for a in range(3):
            tau[i, a] += t[a]
    best = 0.0
    for i in range(N):
        for a in range(3):
            v = abs(tau[i, a])
            if v != v:  # NaN, as NumPy's max gives it (the descent then stops)
                return v
            best = max(best, v)
    return best


@njit(cache=True)
def add_block_tridiagonal(H, diag, off):  # pragma: no cover - compiled
    """H (3N, 3N) += the block-tridiagonal matrix (diag (N, 3, 3), off (N-1, 3, 3), off[j]
    the block (j, j+1)), in place: each entry the sum BlockTridiagonal.full() + H gives."""
    N = diag.shape[0]
    for j in range(N):
        for a in range(3):
            for b in range(3):
                H[3 * j + a, 3 * j + b] += diag[j, a, b]
    for j in range(N - 1):
        for a in range(3):
            for b in range(3):
                H[3 * j + a, 3 * j + 3 + b] += off[j, a, b]
                H[3 * j + 3 + b, 3 * j + a] += off[j, a, b]
    return H


@njit(cache=True)
def magnets_link_load(  # pragma: no cover - compiled
    centre, positions, frames, radius, half, remanence, gradient_rel, curvature_rel, offsets,
    hessian, sym3, R, pos, body, W, e, dummy_h,
):
    """One evaluation of `fieldload.SpatialFieldLoad` in the field of axially magnetised
    cylinders, in one compiled call: `PermanentMagnets.at` at the magnetic links' centres
    (``_magnet_kernels.cylinders_field``, then the sum over the magnets in NumPy's order)
    and the load's energy, gradient and Hessian (``_fieldload_kernels.spatial_load``).
    Returns (ok, U, g, H (N, 3, N, 3) or (0, 3, 0, 3), B (M, 3) at the centres); ok False
    (a centre on or inside a magnet, or not finite) and nothing else meaningful: the caller
    asks the source itself, which raises saying where."""
    _dist, Bm, Gm, Hm = cylinders_field(centre, positions, frames, radius, half, remanence,
                                        gradient_rel, curvature_rel, offsets, hessian, sym3)
    N = R.shape[0]
    if Bm.shape[0] == 0:
        return False, 0.0, np.zeros((N, 3)), np.zeros((0, 3, 0, 3)), np.zeros((0, 3))
    B = Bm[0].copy()
    G = Gm[0].copy()
    for m in range(1, Bm.shape[0]):
        B += Bm[m]
        G += Gm[m]
    if hessian:
        H = Hm[0].copy()
        for m in range(1, Hm.shape[0]):
            H += Hm[m]
    else:
        H = dummy_h
    U, g, Hk = spatial_load(R, pos, body, W, e, B, G, H, hessian)
    return True, U, g, Hk, B
