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


@njit(cache=True)
def _hat(v):  # type: ignore[no-untyped-def]
    out = np.zeros((3, 3))
    out[0, 1], out[0, 2] = -v[2], v[1]
    out[1, 0], out[1, 2] = v[2], -v[0]
    out[2, 0], out[2, 1] = -v[1], v[0]
    return out


@njit(cache=True)
def spatial_load(R, pos, body, W, e, B, G, H, hessian):  # type: ignore[no-untyped-def]
    """Energy [J], gradient (N, 3) [N m] and Hessian (N, 3, N, 3) [N m/rad] in the link-local
    rotations delta of ``-sum_j m_j . B(c_j)`` on the 3-D chain (``R_j -> R_j exp([delta_j]x)``,
    the exact second-order expansion).

    R (N, 3, 3) the link frames, body (M, 3) the body moments of the magnetic links ``pos``,
    W (M, N) the lever weights, ``e`` the insertion direction (body frame); B (M, 3),
    G (M, 3, 3), H (M, 3, 3, 3) the source at the centres. Without ``hessian`` (H may then be
    a dummy) the returned Hessian is a (0, 3, 0, 3) array.
    """
    M, N = W.shape
    g = np.zeros((N, 3))
    Hs = np.zeros((N, 3, N, 3)) if hessian else np.zeros((0, 3, 0, 3))
    U = 0.0
    lever = np.zeros((N, 3))  # sum_j W_ja F_j (world frame)
    Re = np.zeros((N, 3, 3))  # R_a [e]x: dc/d delta_a = -W R_a [e]x
    he = _hat(e)
    for a in range(N):
        for i in range(3):
            for k in range(3):
                Re[a, i, k] = R[a, i, 0] * he[0, k] + R[a, i, 1] * he[1, k] + R[a, i, 2] * he[2, k]
    m = np.zeros(3)
    beta = np.zeros(3)
    F = np.zeros(3)
    P = np.zeros((3, 3))
    Hm = np.zeros((3, 3))
    T = np.zeros((N, 3, 3))
    for j in range(M):
        a0 = pos[j]
        bj = body[j]
        for i in range(3):
            m[i] = R[a0, i, 0] * bj[0] + R[a0, i, 1] * bj[1] + R[a0, i, 2] * bj[2]
        for i in range(3):
            beta[i] = R[a0, 0, i] * B[j, 0] + R[a0, 1, i] * B[j, 1] + R[a0, 2, i] * B[j, 2]
            U -= m[i] * B[j, i]
        for k in range(3):
            F[k] = m[0] * G[j, 0, k] + m[1] * G[j, 1, k] + m[2] * G[j, 2, k]
        # the torque: beta x b on the link itself
        g[a0, 0] += beta[1] * bj[2] - beta[2] * bj[1]
        g[a0, 1] += beta[2] * bj[0] - beta[0] * bj[2]
        g[a0, 2] += beta[0] * bj[1] - beta[1] * bj[0]
        for n in range(a0 + 1):
            w = W[j, n]
            for k in range(3):
                lever[n, k] += w * F[k]
        if not hessian:
            continue
        # -(d2 m) . B: (beta . b) I - sym(b beta^T) on the link's own block
        bb = beta[0] * bj[0] + beta[1] * bj[1] + beta[2] * bj[2]
        for i in range(3):
            Hs[a0, i, a0, i] += bb
            for k in range(3):
                Hs[a0, i, a0, k] -= 0.5 * (bj[i] * beta[k] + beta[i] * bj[k])
        # P = [b]x R^T G and Hm = m_i H_ikl
        hb = _hat(bj)
        for i in range(3):
            for k in range(3):
                s = 0.0
                for q in range(3):
                    rg = (
                        R[a0, 0, q] * G[j, 0, k]
                        + R[a0, 1, q] * G[j, 1, k]
                        + R[a0, 2, q] * G[j, 2, k]
                    )
                    s += hb[i, q] * rg
                P[i, k] = s
                Hm[i, k] = m[0] * H[j, 0, i, k] + m[1] * H[j, 1, i, k] + m[2] * H[j, 2, i, k]
        for n in range(a0 + 1):
            w = W[j, n]
            # -(dm)^T G dc and its transpose: block (j, n) += W_jn P R_n [e]x
            for i in range(3):
                for l in range(3):
                    x = w * (P[i, 0] * Re[n, 0, l] + P[i, 1] * Re[n, 1, l] + P[i, 2] * Re[n, 2, l])
                    Hs[a0, i, n, l] += x
                    Hs[n, l, a0, i] += x
            # T_n = Hm R_n [e]x
            for i in range(3):
                for l in range(3):
                    T[n, i, l] = (
                        Hm[i, 0] * Re[n, 0, l] + Hm[i, 1] * Re[n, 1, l] + Hm[i, 2] * Re[n, 2, l]
                    )
        # -m_i H_ikl dc_k dc_l: block (a, n) -= W_ja W_jn (R_a [e]x)^T Hm R_n [e]x
        for a in range(a0 + 1):
            wa = W[j, a]
            for n in range(a0 + 1):
                wan = wa * W[j, n]
                for i in range(3):
                    for l in range(3):
                        Hs[a, i, n, l] -= wan * (
                            Re[a, 0, i] * T[n, 0, l]
                            + Re[a, 1, i] * T[n, 1, l]
                            + Re[a, 2, i] * T[n, 2, l]
                        )
    # the force through the levers: u_a = R_a^T sum_j W_ja F_j, gradient u_a x e
    for a in range(N):
        u = np.zeros(3)
        for k in range(3):
            u[k] = R[a, 0, k] * lever[a, 0] + R[a, 1, k] * lever[a, 1] + R[a, 2, k] * lever[a, 2]
        g[a, 0] += u[1] * e[2] - u[2] * e[1]
        g[a, 1] += u[2] * e[0] - u[0] * e[2]
        g[a, 2] += u[0] * e[1] - u[1] * e[0]
        if hessian:
            # -F . d2c: the second-order term of exp([delta_a]x) e in c_j
            ue = u[0] * e[0] + u[1] * e[1] + u[2] * e[2]
            for i in range(3):
                Hs[a, i, a, i] += ue
                for k in range(3):
                    Hs[a, i, a, k] -= 0.5 * (u[i] * e[k] + e[i] * u[k])
    return U, g, Hs
