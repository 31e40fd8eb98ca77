"""Compiled inner loops of the sourced field loads (solvers/fieldload.py).

A Newton evaluation of a chain in a coil or magnet field spent about a third of its time in
NumPy's per-call overhead (a dozen small einsums and temporaries on M, N = 4-16 links). These
kernels do the same arithmetic in one compiled loop each (numba, cached on disk after the
first call), fed with the source's field B, gradient G and curvature H at the link centres.
The formulas and conventions are those of the module docstring of solvers/fieldload.py; SI
units throughout.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def planar_moments_centres(theta, d, p, h, pos, body):  # type: ignore[no-untyped-def]
    """World moments m (M, 2) [A m^2] and centres (M, 3) [m] (z = 0) of the magnetic links
    ``pos`` of a planar chain at absolute angles ``theta``."""
    M = len(pos)
    m = np.empty((M, 2))
    centre = np.zeros((M, 3))
    for j in range(M):
        a = pos[j]
        c, s = np.cos(theta[a]), np.sin(theta[a])
        m[j, 0] = c * body[j, 0] - s * body[j, 1]
        m[j, 1] = s * body[j, 0] + c * body[j, 1]
        centre[j, 0] = p[a, 0] + 0.5 * h[a] * d[a, 0]
        centre[j, 1] = p[a, 1] + 0.5 * h[a] * d[a, 1]
    return m, centre


@njit(cache=True)
def planar_load(m, d, pos, W, B, G, H, hessian):  # type: ignore[no-untyped-def]
    """Energy [J], gradient (N,) [N m] and Hessian (N, N) [N m/rad] in theta of
    ``-sum_j m_j . B(c_j)`` on the planar chain.

    B (M, 3), G (M, 3, 3), H (M, 3, 3, 3): the source at the centres (only the in-plane
    components are read, DESIGN §9); W (M, N) the lever weights dc_j/d(direction of link l);
    ``d`` (N, 2) the link directions. Without ``hessian`` (H may then be a dummy) the
    returned Hessian is a (0, 0) array.
    """
    M, N = W.shape
    g = np.zeros(N)
    Hs = np.zeros((N, N)) if hessian else np.zeros((0, 0))
    U = 0.0
    for j in range(M):
        a = pos[j]
        m0, m1 = m[j, 0], m[j, 1]
        mp0, mp1 = -m1, m0  # perp(m) = dm/dtheta
        mB = m0 * B[j, 0] + m1 * B[j, 1]
        U -= mB
        F0 = m0 * G[j, 0, 0] + m1 * G[j, 1, 0]  # gradient force (F_k = m_i G_ik) [N]
        F1 = m0 * G[j, 0, 1] + m1 * G[j, 1, 1]
        g[a] -= mp0 * B[j, 0] + mp1 * B[j, 1]  # the torque (m x B)_z, with the sign of dE
        # links beyond the centre (W = 0) do not move it
        for n in range(a + 1):
            w = W[j, n]
            dp0, dp1 = -d[n, 1], d[n, 0]
            g[n] -= w * (F0 * dp0 + F1 * dp1)  # the force through the lever
        if not hessian:
            continue
        Hs[a, a] += mB  # -(d2 m) . B with d2m/dtheta^2 = -m
        # mp^T G (a row over k) and m_i H_ikl (symmetric 2x2 over k, l)
        q0 = mp0 * G[j, 0, 0] + mp1 * G[j, 1, 0]
        q1 = mp0 * G[j, 0, 1] + mp1 * G[j, 1, 1]
        h00 = m0 * H[j, 0, 0, 0] + m1 * H[j, 1, 0, 0]
        h01 = m0 * H[j, 0, 0, 1] + m1 * H[j, 1, 0, 1]
        h10 = m0 * H[j, 0, 1, 0] + m1 * H[j, 1, 1, 0]
        h11 = m0 * H[j, 0, 1, 1] + m1 * H[j, 1, 1, 1]
        for n in range(a + 1):
            w = W[j, n]
            dp0, dp1 = -d[n, 1], d[n, 0]
            x = w * (q0 * dp0 + q1 * dp1)  # -(dm)^T G dc and its transpose
            Hs[a, n] -= x
            Hs[n, a] -= x
            Hs[n, n] += w * (F0 * d[n, 0] + F1 * d[n, 1])  # -F . d2c, d2c/dtheta_n^2 = -W d_n
            # -m_i H_ikl dc_k dc_l, dc/dtheta_n = W_jn perp(d_n)
            r0 = w * (dp0 * h00 + dp1 * h10)
            r1 = w * (dp0 * h01 + dp1 * h11)
            for k in range(a + 1):
                wk = W[j, k]
                Hs[n, k] -= wk * (r0 * -d[k, 1] + r1 * d[k, 0])
    return U, g, Hs
