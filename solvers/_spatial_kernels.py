"""Compiled energy, gradient and Hessian of the 3-D chain (numba, cached on disk).

The same arithmetic as ``SpatialChain.evaluate`` (solvers/spatial.py, which documents the
model and the coordinates) in one loop over the joints: for the few links of a design step
NumPy's per-call overhead, not the arithmetic, is the cost. Conventions are spatial.py's:
R (N, 3, 3) link orientations, K (N, 3, 3) joint stiffness matrices, b (N, 3) body moments,
we (N, 3) gravity levers times e_ins, B and g (3,) world vectors; the gradient and the
block-tridiagonal Hessian are in the link-local coordinates R_j exp([delta_j]x).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ._kernels import chain_layout

_SMALL = 0.1  # as spatial._SMALL


@njit(cache=True)
def _log(Q, phi):  # pragma: no cover - compiled
    """phi = log(Q) through the unit quaternion (Shepperd), |phi| <= pi."""
    tr = Q[0, 0] + Q[1, 1] + Q[2, 2]
    c0 = 1.0 + tr
    c1 = 1.0 + 2.0 * Q[0, 0] - tr
    c2 = 1.0 + 2.0 * Q[1, 1] - tr
    c3 = 1.0 + 2.0 * Q[2, 2] - tr
    if c0 >= c1 and c0 >= c2 and c0 >= c3:
        r = 0.5 * math.sqrt(max(c0, 0.0))
        s = 0.25 / r
        w, x, y, z = r, (Q[2, 1] - Q[1, 2]) * s, (Q[0, 2] - Q[2, 0]) * s, (Q[1, 0] - Q[0, 1]) * s
    elif c1 >= c2 and c1 >= c3:
        r = 0.5 * math.sqrt(max(c1, 0.0))
        s = 0.25 / r
        w, x, y, z = (Q[2, 1] - Q[1, 2]) * s, r, (Q[0, 1] + Q[1, 0]) * s, (Q[0, 2] + Q[2, 0]) * s
    elif c2 >= c3:
        r = 0.5 * math.sqrt(max(c2, 0.0))
        s = 0.25 / r
        w, x, y, z = (Q[0, 2] - Q[2, 0]) * s, (Q[0, 1] + Q[1, 0]) * s, r, (Q[1, 2] + Q[2, 1]) * s
    else:
        r = 0.5 * math.sqrt(max(c3, 0.0))
        s = 0.25 / r
        w, x, y, z = (Q[1, 0] - Q[0, 1]) * s, (Q[0, 2] + Q[2, 0]) * s, (Q[1, 2] + Q[2, 1]) * s, r
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    nq = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / nq, x / nq, y / nq, z / nq
    sv = math.sqrt(x * x + y * y + z * z)
    scale = 2.0 / max(w, 1e-300) if sv < 1e-12 else 2.0 * math.atan2(sv, w) / sv
    phi[0] = scale * x
    phi[1] = scale * y
    phi[2] = scale * z


@njit(cache=True)
def evaluate(R, K, b, B, we, gvec, g, D, off):  # pragma: no cover - compiled
    """U [J]; fills g (N, 3), D (N, 3, 3) and off (N-1, 3, 3) (block (j, j+1))."""
    N = R.shape[0]
    U = 0.0
    g[:] = 0.0
    D[:] = 0.0
    phi = np.empty(3)
    lam = np.empty(3)
    gw = np.empty(3)
    Q = np.empty((3, 3))
    P = np.empty((3, 3))
    Ji = np.empty((3, 3))
    G = np.empty((3, 3))
    Hw = np.empty((3, 3))
    KJ = np.empty((3, 3))
    QH = np.empty((3, 3))
    be = np.empty(3)
    ga = np.empty(3)
    for j in range(N):
        # joint j: Q = R_{j-1}^T R_j
        for a in range(3):
            for c in range(3):
                if j == 0:
                    Q[a, c] = R[0, a, c]
                else:
                    acc = 0.0
                    for k in range(3):
                        acc += R[j - 1, k, a] * R[j, k, c]
                    Q[a, c] = acc
        _log(Q, phi)
        th2 = phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2]
        th = math.sqrt(th2)
        if th < _SMALL:
            cc = 1.0 / 12.0 + th2 / 720.0 + th2 * th2 / 30240.0 + th2**3 / 1209600.0
            cc1 = 1.0 / 360.0 + th2 / 7560.0 + th2 * th2 / 201600.0
        else:
            half = 0.5 * th
            cot = math.cos(half) / math.sin(half)
            cc = 1.0 / th2 - cot / (2.0 * th)
            cc1 = (
                -2.0 / (th2 * th) + 1.0 / (4.0 * th * math.sin(half) ** 2) + cot / (2.0 * th2)
            ) / th
        for a in range(3):
            acc = 0.0
            for c in range(3):
                acc += K[j, a, c] * phi[c]
            lam[a] = acc
        P[0, 0], P[0, 1], P[0, 2] = 0.0, -phi[2], phi[1]
        P[1, 0], P[1, 1], P[1, 2] = phi[2], 0.0, -phi[0]
        P[2, 0], P[2, 1], P[2, 2] = -phi[1], phi[0], 0.0
        for a in range(3):
            for c in range(3):
                acc = 0.0
                for k in range(3):
                    acc += P[a, k] * P[k, c]
                Ji[a, c] = (1.0 if a == c else 0.0) + 0.5 * P[a, c] + cc * acc
        lp = 0.0
        for a in range(3):
            acc = 0.0
            for c in range(3):
                acc += Ji[c, a] * lam[c]
            gw[a] = acc
            lp += lam[a] * phi[a]
        U += 0.5 * lp
        # G = 1/2 [lam]x Ji + c1 (lp phi - th^2 lam) phi^T + c phi gw^T + c lp Ji - 2 c lam phi^T
        for a in range(3):
            for c in range(3):
                acc = 0.0
                for k in range(3):
                    # [lam]x[a, k]
                    if a == k:
                        lx = 0.0
                    elif a == 0 and k == 1:
                        lx = -lam[2]
                    elif a == 0 and k == 2:
                        lx = lam[1]
                    elif a == 1 and k == 0:
                        lx = lam[2]
                    elif a == 1 and k == 2:
                        lx = -lam[0]
                    elif a == 2 and k == 0:
                        lx = -lam[1]
                    else:
                        lx = lam[0]
                    acc += lx * Ji[k, c]
                G[a, c] = (
                    0.5 * acc
                    + cc1 * (lp * phi[a] - th2 * lam[a]) * phi[c]
                    + cc * phi[a] * gw[c]
                    + cc * lp * Ji[a, c]
                    - 2.0 * cc * lam[a] * phi[c]
                )
        for a in range(3):
            for c in range(3):
                acc = 0.0
                for k in range(3):
                    acc += K[j, a, k] * Ji[k, c]
                KJ[a, c] = acc
        for a in range(3):
            for c in range(3):
                acc = 0.0
                for k in range(3):
                    acc += Ji[k, a] * KJ[k, c]
                Hw[a, c] = acc + 0.5 * (G[a, c] + G[c, a])
        for a in range(3):
            g[j, a] += gw[a]
            for c in range(3):
                D[j, a, c] += Hw[a, c]
        if j > 0:
            for a in range(3):
                acc = 0.0
                for c in range(3):
                    acc += Q[a, c] * gw[c]
                g[j - 1, a] -= acc
            # Q Hw, then Q Hw Q^T and -Q (Hw - 1/2 [gw]x)
            for a in range(3):
                for c in range(3):
                    acc = 0.0
                    for k in range(3):
                        acc += Q[a, k] * Hw[k, c]
                    QH[a, c] = acc
            for a in range(3):
                for c in range(3):
                    acc = 0.0
                    for k in range(3):
                        acc += QH[a, k] * Q[c, k]
                    D[j - 1, a, c] += acc
            for a in range(3):
                # Q [gw]x column by column: [gw]x e_c = gw x e_c
                q0, q1, q2 = Q[a, 0], Q[a, 1], Q[a, 2]
                off[j - 1, a, 0] = -QH[a, 0] + 0.5 * (q1 * gw[2] - q2 * gw[1])
                off[j - 1, a, 1] = -QH[a, 1] + 0.5 * (q2 * gw[0] - q0 * gw[2])
                off[j - 1, a, 2] = -QH[a, 2] + 0.5 * (q0 * gw[1] - q1 * gw[0])
        # loads of link j: beta = R^T B, gamma = R^T g
        b0, b1, b2 = b[j, 0], b[j, 1], b[j, 2]
        w0, w1, w2 = we[j, 0], we[j, 1], we[j, 2]
        # (into preallocated vectors: an allocation per link was a tenth of the call)
        for a in range(3):
            acc_b = 0.0
            acc_g = 0.0
            for k in range(3):
                acc_b += R[j, k, a] * B[k]
                acc_g += R[j, k, a] * gvec[k]
            be[a] = acc_b
            ga[a] = acc_g
        U -= b0 * be[0] + b1 * be[1] + b2 * be[2] + w0 * ga[0] + w1 * ga[1] + w2 * ga[2]
        g[j, 0] += be[1] * b2 - be[2] * b1 + ga[1] * w2 - ga[2] * w1
        g[j, 1] += be[2] * b0 - be[0] * b2 + ga[2] * w0 - ga[0] * w2
        g[j, 2] += be[0] * b1 - be[1] * b0 + ga[0] * w1 - ga[1] * w0
        bb = (b0, b1, b2)
        ww = (w0, w1, w2)
        trace = b0 * be[0] + b1 * be[1] + b2 * be[2] + w0 * ga[0] + w1 * ga[1] + w2 * ga[2]
        for a in range(3):
            for c in range(3):
                pac = bb[a] * be[c] + ww[a] * ga[c]
                pca = bb[c] * be[a] + ww[c] * ga[a]
                D[j, a, c] += (trace if a == c else 0.0) - 0.5 * (pac + pca)
    return U


_BAND = 5  # a block-tridiagonal matrix of 3x3 blocks has 5 sub-diagonals


@njit(cache=True)
def _entry(D, off, i, j):  # pragma: no cover - compiled
    bi, bj = i // 3, j // 3
    if bi == bj:
        return D[bi, i % 3, j % 3]
    if bj == bi + 1:
        return off[bi, i % 3, j % 3]
    if bi == bj + 1:
        return off[bj, j % 3, i % 3]
    return 0.0


@njit(cache=True)
def _fill_band(D, off, Ab):  # pragma: no cover - compiled
    """Ab (3N, 6) = the lower band of the block-tridiagonal (D, off), Ab[i, k] = A[i, i - k]
    (the entries of _entry, block by block: no index division per entry); entries outside
    the two blocks are left as they are (zero in a fresh array)."""
    N = D.shape[0]
    for j in range(N):
        for a in range(3):
            i = 3 * j + a
            for c in range(a + 1):
                Ab[i, a - c] = D[j, a, c]
            if j > 0:  # A[3j + a, 3(j-1) + c] = off[j-1, c, a]
                for c in range(3):
                    Ab[i, 3 + a - c] = off[j - 1, c, a]


@njit(cache=True)
def solve_spd(D, off, rhs, x, L):  # pragma: no cover - compiled
    """x = H^-1 rhs (flat, 3N) by banded Cholesky of the block-tridiagonal H (D, off);
    L (3N, 6) is work space. False (x untouched) if a pivot is not positive."""
    n = rhs.shape[0]
    Ab = np.zeros((n, _BAND + 1))
    _fill_band(D, off, Ab)
    for i in range(n):
        lo = max(0, i - _BAND)
        for j in range(lo, i + 1):
            s = Ab[i, i - j]
            for k in range(max(lo, j - _BAND), j):
                s -= L[i, i - k] * L[j, j - k]
            if i == j:
                if not s > 0.0:
                    return False
                L[i, 0] = math.sqrt(s)
            else:
                L[i, i - j] = s / L[j, 0]
    # L y = rhs, then L^T x = y
    for i in range(n):
        s = rhs[i]
        for k in range(max(0, i - _BAND), i):
            s -= L[i, i - k] * x[k]
        x[i] = s / L[i, 0]
    for i in range(n - 1, -1, -1):
        s = x[i]
        for k in range(i + 1, min(n, i + _BAND + 1)):
            s -= L[k, k - i] * x[k]
        x[i] = s / L[i, 0]
    for i in range(n):  # noqa: SIM110  (numba compiles loops, not generator expressions)
        if not math.isfinite(x[i]):
            return False
    return True


# ------------------------------------------------------------------ Newton (spatial.equilibrium)
_OUT_U, _OUT_GN, _OUT_CONV, _OUT_PD, _OUT_IT, _OUT_SADDLE = range(6)


@njit(cache=True)
def _exp(v, out):  # pragma: no cover - compiled
    """exp([v]x) into out (3, 3), Rodrigues (series near zero) as spatial.so3_exp."""
    th2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
    th = math.sqrt(th2)
    if th < 1e-4:
        a = 1.0 - th2 / 6.0
        b = 0.5 - th2 / 24.0
    else:
        a = math.sin(th) / th
        b = (1.0 - math.cos(th)) / th2
    x, y, z = v[0], v[1], v[2]
    out[0, 0] = 1.0 - b * (y * y + z * z)
    out[1, 1] = 1.0 - b * (x * x + z * z)
    out[2, 2] = 1.0 - b * (x * x + y * y)
    out[0, 1] = -a * z + b * x * y
    out[1, 0] = a * z + b * x * y
    out[0, 2] = a * y + b * x * z
    out[2, 0] = -a * y + b * x * z
    out[1, 2] = -a * x + b * y * z
    out[2, 1] = a * x + b * y * z


@njit(cache=True)
def orientations(phi, R):  # pragma: no cover - compiled
    """R_j = R_{j-1} exp([phi_j]x), R_{-1} = I."""
    E = np.empty((3, 3))
    for j in range(phi.shape[0]):
        _exp(phi[j], E)
        if j == 0:
            R[0] = E
        else:
            for a in range(3):
                for c in range(3):
                    R[j, a, c] = (
                        R[j - 1, a, 0] * E[0, c]
                        + R[j - 1, a, 1] * E[1, c]
                        + R[j - 1, a, 2] * E[2, c]
                    )


@njit(cache=True)
def joint_rotations(R, phi):  # pragma: no cover - compiled
    Q = np.empty((3, 3))
    for j in range(R.shape[0]):
        for a in range(3):
            for c in range(3):
                if j == 0:
                    Q[a, c] = R[0, a, c]
                else:
                    Q[a, c] = (
                        R[j - 1, 0, a] * R[j, 0, c]
                        + R[j - 1, 1, a] * R[j, 1, c]
                        + R[j - 1, 2, a] * R[j, 2, c]
                    )
        _log(Q, phi[j])


@njit(cache=True)
def _retract(R, p, t, R_out, phi_work):  # pragma: no cover - compiled
    """R_out = R_j exp([t p_j]x), re-built from its joint rotations (stays in SO(3))."""
    E = np.empty((3, 3))
    v = np.empty(3)
    for j in range(R.shape[0]):
        v[0], v[1], v[2] = t * p[j, 0], t * p[j, 1], t * p[j, 2]
        _exp(v, E)
        for a in range(3):
            for c in range(3):
                R_out[j, a, c] = R[j, a, 0] * E[0, c] + R[j, a, 1] * E[1, c] + R[j, a, 2] * E[2, c]
    joint_rotations(R_out, phi_work)
    orientations(phi_work, R_out)


@njit(cache=True)
def torque_norm(R, g):  # pragma: no cover - compiled
    """max |tau| with tau_i = g_i + Q_{i+1} tau_{i+1} (spatial.SpatialChain.joint_torques)."""
    N = R.shape[0]
    tau = g[N - 1].copy()
    best = max(abs(tau[0]), abs(tau[1]), abs(tau[2]))
    nxt = np.empty(3)
    for i in range(N - 2, -1, -1):
        for a in range(3):
            acc = 0.0
            for c in range(3):
                # Q_{i+1} = R_i^T R_{i+1}
                q = (
                    R[i, 0, a] * R[i + 1, 0, c]
                    + R[i, 1, a] * R[i + 1, 1, c]
                    + R[i, 2, a] * R[i + 1, 2, c]
                )
                acc += q * tau[c]
            nxt[a] = g[i, a] + acc
        tau[:] = nxt
        best = max(best, abs(tau[0]), abs(tau[1]), abs(tau[2]))
    return best


@njit(cache=True)
def newton(
    phi0, K, b, B, we, gvec, tol, max_newton, max_step, scale
):  # pragma: no cover - compiled
    """spatial.equilibrium's iteration, compiled. Returns R, g, D, off and
    out = [U, torque norm, converged, positive definite, iterations, escaped a saddle]."""
    N = phi0.shape[0]
    n = 3 * N
    R = np.empty((N, 3, 3))
    orientations(phi0, R)
    g = np.empty((N, 3))
    D = np.empty((N, 3, 3))
    off = np.zeros((max(N - 1, 0), 3, 3))
    R_try = np.empty((N, 3, 3))
    g_try = np.empty((N, 3))
    D_try = np.empty((N, 3, 3))
    off_try = np.zeros((max(N - 1, 0), 3, 3))
    phi_work = np.empty((N, 3))
    Lw = np.zeros((n, 6))
    rhs = np.empty(n)
    x = np.empty(n)
    Ds = np.empty((N, 3, 3))
    vlow = np.empty(n)
    U = evaluate(R, K, b, B, we, gvec, g, D, off)
    converged = False
    pd = False
    saddle = False
    it = 0
    for it in range(1, max_newton + 1):  # noqa: B007
        gn = torque_norm(R, g)
        if not (math.isfinite(gn) and math.isfinite(U)):
            break
        for i in range(n):
            rhs[i] = -g[i // 3, i % 3]
        pd = solve_spd(D, off, rhs, x, Lw)
        if pd and gn <= tol:
            converged = True
            break
        p = np.empty((N, 3))
        if pd:
            for i in range(n):
                p[i // 3, i % 3] = x[i]
        else:
            # a shift past the lowest eigenvalue needs only a bracket of it
            lam, _ = lowest_bound(D, off, 1e-2)
            for j in range(N):
                for a in range(3):
                    for c in range(3):
                        Ds[j, a, c] = D[j, a, c]
                    Ds[j, a, a] += -lam + 1e-3 * scale
            if solve_spd(Ds, off, rhs, x, Lw):
                for i in range(n):
                    p[i // 3, i % 3] = x[i]
            else:
                for i in range(n):
                    p[i // 3, i % 3] = -g[i // 3, i % 3] / scale
            if gn <= 1e3 * tol:  # at a saddle: leave it downhill along the soft mode
                saddle = True
                lowest_mode(D, off, vlow)
                gv = 0.0
                vmax = 0.0
                for i in range(n):
                    gv += g[i // 3, i % 3] * vlow[i]
                    vmax = max(vmax, abs(vlow[i]))
                sgn = 0.1 if gv <= 0.0 else -0.1
                for i in range(n):
                    p[i // 3, i % 3] += sgn * vlow[i] / vmax
        pn = 0.0
        for j in range(N):
            pn = max(pn, math.sqrt(p[j, 0] ** 2 + p[j, 1] ** 2 + p[j, 2] ** 2))
        if not math.isfinite(pn):
            break
        if pn > max_step:
            p *= max_step / pn
            pn = max_step
        if pd and pn < 1e-4:
            _retract(R, p, 1.0, R_try, phi_work)
            U_try = evaluate(R_try, K, b, B, we, gvec, g_try, D_try, off_try)
            if torque_norm(R_try, g_try) < gn:
                R, R_try = R_try, R
                g, g_try = g_try, g
                D, D_try = D_try, D
                off, off_try = off_try, off
                U = U_try
                continue
        slope = 0.0
        for j in range(N):
            for a in range(3):
                slope += g[j, a] * p[j, a]
        t = 1.0
        accepted = False
        U_try = U
        for _ls in range(40):
            _retract(R, p, t, R_try, phi_work)
            U_try = evaluate(R_try, K, b, B, we, gvec, g_try, D_try, off_try)
            if U_try <= U + 1e-4 * t * min(slope, 0.0) or (
                gn <= 1e3 * tol and U_try <= U + 1e-13 * (abs(U) + scale)
            ):
                accepted = True
                break
            t *= 0.5
        if not accepted:
            break
        R, R_try = R_try, R
        g, g_try = g_try, g
        D, D_try = D_try, D
        off, off_try = off_try, off
        U = U_try
    gn = torque_norm(R, g)
    if not converged:
        for i in range(n):
            rhs[i] = -g[i // 3, i % 3]
        pd = solve_spd(D, off, rhs, x, Lw)
        converged = pd and gn <= 1e3 * tol
    out = np.empty(6)
    out[_OUT_SADDLE] = 1.0 if saddle else 0.0
    out[_OUT_U] = U
    out[_OUT_GN] = gn
    out[_OUT_CONV] = 1.0 if converged else 0.0
    out[_OUT_PD] = 1.0 if pd else 0.0
    out[_OUT_IT] = it
    return R, g, D, off, out


# ------------------------------------------------------------------ stability (pencils)
@njit(cache=True)
def _band_of(D, off):  # pragma: no cover - compiled
    """The lower band (3N, 6) of a block-tridiagonal matrix: Ab[i, k] = A[i, i - k]."""
    n = 3 * D.shape[0]
    Ab = np.zeros((n, _BAND + 1))
    _fill_band(D, off, Ab)
    return Ab


@njit(cache=True)
def _count_pencil(Ab, Mb, sigma, L, d):  # pragma: no cover - compiled
    """Eigenvalues of the pencil (H, M) below sigma: the negative pivots of the LDL^T of
    H - sigma M (Sylvester's law of inertia), from their lower bands Ab, Mb (3N, 6)
    (_band_of); L (3N, 6) and d (3N,) are work space."""
    n = Ab.shape[0]
    count = 0
    for i in range(n):
        lo = max(0, i - _BAND)
        for j in range(lo, i + 1):
            s = Ab[i, i - j] - sigma * Mb[i, i - j]
            for k in range(max(lo, j - _BAND), j):
                s -= L[i, i - k] * L[j, j - k] * d[k]
            if i == j:
                if s == 0.0:
                    s = 1e-300  # sigma hit an eigenvalue of a leading block
                d[i] = s
                L[i, 0] = 1.0
                if s < 0.0:
                    count += 1
            else:
                L[i, i - j] = s / d[j]
    return count


@njit(cache=True)
def pencil_min(HD, Hoff, MD, Moff):  # pragma: no cover - compiled
    """Smallest eigenvalue of the pencil H v = lambda M v (M positive definite, both block
    tridiagonal) by bisection on the inertia count, to round-off."""
    n = 3 * HD.shape[0]
    L = np.zeros((n, 6))
    d = np.empty(n)
    Ab = _band_of(HD, Hoff)
    Mb = _band_of(MD, Moff)
    hi = np.inf
    for i in range(n):  # Rayleigh quotients of the unit vectors bound it from above
        hi = min(hi, Ab[i, 0] / Mb[i, 0])
    step = abs(hi) + 1e-300
    lo = hi - step
    while _count_pencil(Ab, Mb, lo, L, d) > 0:
        step *= 2.0
        lo = hi - step
    for _ in range(200):
        if hi - lo <= 1e-13 * max(abs(hi), abs(lo)):
            break
        mid = 0.5 * (lo + hi)
        if _count_pencil(Ab, Mb, mid, L, d) > 0:
            hi = mid
        else:
            lo = mid
    return 0.5 * (lo + hi)


@njit(cache=True)
def _count_band(Ab, sigma, L, d):  # pragma: no cover - compiled
    """Eigenvalues of the banded symmetric A below sigma: the negative pivots of the LDL^T
    of A - sigma I; Ab (n, 6) holds A[i, i - k] in column k."""
    n = Ab.shape[0]
    count = 0
    for i in range(n):
        lo = max(0, i - _BAND)
        for j in range(lo, i + 1):
            s = Ab[i, i - j] - (sigma if i == j else 0.0)
            for k in range(max(lo, j - _BAND), j):
                s -= L[i, i - k] * L[j, j - k] * d[k]
            if i == j:
                if s == 0.0:
                    s = 1e-300
                d[i] = s
                if s < 0.0:
                    count += 1
            else:
                L[i, i - j] = s / d[j]
    return count


@njit(cache=True)
def lowest_bound(D, off, rtol):  # pragma: no cover - compiled
    """A bracket (lo, hi) of the smallest eigenvalue of the block-tridiagonal H (D, off),
    hi - lo <= rtol * max(|lo|, |hi|), by bisection on the inertia count: H - lo I is
    positive semi-definite, so a shift past -lo makes H positive definite."""
    Ab = _band_of(D, off)
    n = Ab.shape[0]
    size = 0.0
    for i in range(n):
        for k in range(_BAND + 1):
            size = max(size, abs(Ab[i, k]))
    Lw = np.zeros((n, 6))
    dw = np.empty(n)
    hi = np.inf
    for i in range(n):
        hi = min(hi, Ab[i, 0])
    step = abs(hi) + 1e-12 * size + 1e-300
    lo = hi - step
    while _count_band(Ab, lo, Lw, dw) > 0:
        step *= 2.0
        lo = hi - step
    for _ in range(200):
        if hi - lo <= rtol * max(abs(hi), abs(lo), 1e-12 * size):
            break
        mid = 0.5 * (lo + hi)
        if _count_band(Ab, mid, Lw, dw) > 0:
            hi = mid
        else:
            lo = mid
    return lo, hi


@njit(cache=True)
def lowest_mode(D, off, v):  # pragma: no cover - compiled
    """Smallest eigenvalue of the block-tridiagonal H (D, off) and its unit eigenvector in v
    (3N,), its largest component positive (a deterministic sign). O(N): the eigenvalue is
    bracketed by bisection on the inertia count (to 1e-4 relative), the vector found by
    inverse iteration just below the bracket (fast: the shift is that close) and the value
    is its Rayleigh quotient (accurate to the square of the vector's error). A dense
    eigensolver costs O(N^3) and, through a threaded BLAS on a loaded machine, milliseconds
    for a few dozen links."""
    N = D.shape[0]
    n = 3 * N
    lo, _ = lowest_bound(D, off, 1e-4)
    size = 0.0
    for j in range(N):
        for a in range(3):
            for c in range(3):
                size = max(size, abs(D[j, a, c]))
                if j < N - 1:
                    size = max(size, abs(off[j, a, c]))
    Ds = np.empty((N, 3, 3))
    L = np.zeros((n, 6))
    x = np.empty(n)
    # shift below the bracket: H - (lo - gap) I is positive definite but for round-off
    gap = 1e-9 * max(size, 1e-300)
    for _ in range(60):  # a shift that the bisection's round-off leaves positive definite
        for j in range(N):
            for a in range(3):
                for c in range(3):
                    Ds[j, a, c] = D[j, a, c]
                Ds[j, a, a] -= lo - gap
        for i in range(n):  # a start with a component along every eigenvector (generic)
            v[i] = 1.0 + 0.1 * math.sin(1.0 + 7.0 * i)
        ok = True
        for _it in range(8):
            if not solve_spd(Ds, off, v, x, L):
                ok = False
                break
            nrm = 0.0
            for i in range(n):
                nrm += x[i] * x[i]
            nrm = math.sqrt(nrm)
            for i in range(n):
                v[i] = x[i] / nrm
        if ok:
            break
        gap *= 4.0
    k = 0
    for i in range(n):
        if abs(v[i]) > abs(v[k]) * (1.0 + 1e-12):
            k = i
    if v[k] < 0.0:
        for i in range(n):
            v[i] = -v[i]
    lam = 0.0  # the Rayleigh quotient v^T H v (v is a unit vector)
    for i in range(n):
        acc = 0.0
        for j in range(max(0, i - _BAND), min(n, i + _BAND + 1)):
            acc += _entry(D, off, i, j) * v[j]  # the upper entries too (D is symmetric
            # only to round-off)
        lam += v[i] * acc
    return lam


# ------------------------------------------------------------------ continuation helpers
@njit(cache=True)
def max_rotation(A, B):  # pragma: no cover - compiled
    """The largest rotation angle [rad] of A_j^T B_j over the links (A, B (N, 3, 3))."""
    best = 0.0
    for j in range(A.shape[0]):
        tr = 0.0
        for a in range(3):
            for k in range(3):
                tr += A[j, k, a] * B[j, k, a]

        def q(a, c, j=j):
            return A[j, 0, a] * B[j, 0, c] + A[j, 1, a] * B[j, 1, c] + A[j, 2, a] * B[j, 2, c]

        s0 = q(2, 1) - q(1, 2)
        s1 = q(0, 2) - q(2, 0)
        s2 = q(1, 0) - q(0, 1)
        # sin from the antisymmetric part, cos from the trace: accurate at 0 and near pi
        angle = math.atan2(0.5 * math.sqrt(s0 * s0 + s1 * s1 + s2 * s2), 0.5 * (tr - 1.0))
        best = max(best, angle)
    return best


@njit(cache=True)
def advance(R, p, t):  # pragma: no cover - compiled
    """R_j exp([t p_j]x) (N, 3, 3), re-built from its joint rotations (stays in SO(3))."""
    out = np.empty_like(R)
    _retract(R, p, t, out, np.empty((R.shape[0], 3)))
    return out


@njit(cache=True)
def ramp_rhs(R, dB, b):  # pragma: no cover - compiled
    """-(R_j^T dB) x b_j (N, 3): minus the rate of the link gradients along a field ramp."""
    N = R.shape[0]
    out = np.empty((N, 3))
    for j in range(N):
        be0 = R[j, 0, 0] * dB[0] + R[j, 1, 0] * dB[1] + R[j, 2, 0] * dB[2]
        be1 = R[j, 0, 1] * dB[0] + R[j, 1, 1] * dB[1] + R[j, 2, 1] * dB[2]
        be2 = R[j, 0, 2] * dB[0] + R[j, 1, 2] * dB[1] + R[j, 2, 2] * dB[2]
        out[j, 0] = -(be1 * b[j, 2] - be2 * b[j, 1])
        out[j, 1] = -(be2 * b[j, 0] - be0 * b[j, 2])
        out[j, 2] = -(be0 * b[j, 1] - be1 * b[j, 0])
    return out


@njit(cache=True)
def max_norm(v):  # pragma: no cover - compiled
    """max_j |v_j| over the rows of v (N, 3)."""
    best = 0.0
    for j in range(v.shape[0]):
        best = max(best, math.sqrt(v[j, 0] ** 2 + v[j, 1] ** 2 + v[j, 2] ** 2))
    return best


# ------------------------------------------------------- compiled push-out and field ramp
# forward._Run.push and ._Run.ramp on the 3-D chain (chains.SpatialFamily), the Python
# iteration over the chain interface being their reference: the same rules, the same
# arithmetic (tests/unit/test_forward3d.py compares the two).
_RES_U, _RES_GN, _RES_CONV, _RES_PD, _RES_SNAP, _RES_SOLVES, _RES_ITS = range(7)


@njit(cache=True)
def _layout(ell, node, mlen, myoung, mdens, mfrac, mseg, area, second_moment, consistent,
            nu, e, mu, mu_norm):  # pragma: no cover - compiled
    """The 3-D chain with ``ell`` [m] outside (spatial.SpatialChain on chain.Chain's links):
    K (N, 3, 3), body moments b (N, 3), gravity levers times e_ins (N, 3), the total mass
    [kg], the moments' magnitude [A m^2] and the mean bending spring [N m/rad]."""
    frac, seg, k, _, _, lever, total = chain_layout(
        ell, node, mlen, myoung, mdens, mfrac, mseg, area, second_moment, consistent
    )
    N = k.shape[0]
    K = np.empty((N, 3, 3))
    b = np.empty((N, 3))
    we = np.empty((N, 3))
    mag = 0.0
    ksum = 0.0
    for j in range(N):
        kt = k[j] / (1.0 + nu)
        for a in range(3):
            for c in range(3):
                K[j, a, c] = k[j] * (1.0 if a == c else 0.0) + (kt - k[j]) * (e[a] * e[c])
            b[j, a] = frac[j] * mu[seg[j], a]
            we[j, a] = lever[j] * e[a]
        mag += frac[j] * mu_norm[seg[j]]
        ksum += k[j]
    return K, b, we, total, mag, ksum / N


@njit(cache=True)
def _emerged(th, ell, node, mlen, myoung, mdens, mfrac, mseg, area, second_moment,
             consistent, nu, e, mu, mu_norm, gradient_tol, k_ref, g_norm,
             B_abs):  # pragma: no cover - compiled
    """The push-out's problem at ``ell`` [m] outside, the same at every piece and at the
    budget-spent relaxation: the chain's loads (``_layout``: K, b, we, scale), the gradient
    tolerance and the start, the emerging links straight (R = I) ahead of the carried ``th``.
    Returns (start, K, b, we, tol, scale)."""
    K, b, we, total, mag, scale = _layout(ell, node, mlen, myoung, mdens, mfrac, mseg, area,
                                          second_moment, consistent, nu, e, mu, mu_norm)
    N = K.shape[0]
    tol = gradient_tol * (k_ref + total * g_norm * ell + mag * B_abs)
    new = N - th.shape[0]
    start = np.zeros((N, 3, 3))
    for j in range(new):
        start[j, 0, 0] = start[j, 1, 1] = start[j, 2, 2] = 1.0
    start[new:] = th
    return start, K, b, we, tol, scale


@njit(cache=True)
def _result(info, snapped, solves, its):  # pragma: no cover - compiled
    """push's and ramp's summary: [U, torque norm, converged, pd, snapped, solves,
    Newton iterations]."""
    res = np.empty(7)
    res[_RES_U] = info[_OUT_U]
    res[_RES_GN] = info[_OUT_GN]
    res[_RES_CONV] = info[_OUT_CONV]
    res[_RES_PD] = info[_OUT_PD]
    res[_RES_SNAP] = 1.0 if snapped else 0.0
    res[_RES_SOLVES] = solves
    res[_RES_ITS] = its
    return res


@njit(cache=True)
def _solve_from(R0, K, b, B, we, gvec, tol, max_newton, max_step, scale):  # pragma: no cover
    """Newton from the orientations R0 (chains.SpatialFamily.solve)."""
    phi = np.empty((R0.shape[0], 3))
    joint_rotations(R0, phi)
    return newton(phi, K, b, B, we, gvec, tol, max_newton, max_step, scale)


@njit(cache=True)
def _escape3(R, D, off, K, b, B, we, gvec, tol, max_newton, max_step, scale):  # pragma: no cover
    """forward._Run.escape_saddle: both ways along the softest mode (largest link rotation
    0.05 rad), keep a minimum of lower energy (the first on a tie). Returns (R, D, off,
    out, Newton iterations)."""
    N = R.shape[0]
    v = np.empty(3 * N)
    lowest_mode(D, off, v)
    vm = np.empty((N, 3))
    for i in range(3 * N):
        vm[i // 3, i % 3] = v[i]
    vmax = max_norm(vm)
    for j in range(N):
        for a in range(3):
            vm[j, a] = vm[j, a] / vmax
    R1, _, D1, o1, out1 = _solve_from(advance(R, vm, 0.05), K, b, B, we, gvec, tol,
                                      max_newton, max_step, scale)
    R2, _, D2, o2, out2 = _solve_from(advance(R, vm, -0.05), K, b, B, we, gvec, tol,
                                      max_newton, max_step, scale)
    its = int(out1[_OUT_IT]) + int(out2[_OUT_IT])
    pd1, pd2 = out1[_OUT_PD] > 0.5, out2[_OUT_PD] > 0.5
    if (pd2 and not pd1) or (pd2 == pd1 and -out2[_OUT_U] > -out1[_OUT_U]):
        return R2, D2, o2, out2, its
    return R1, D1, o1, out1, its


@njit(cache=True)
def push(R0, ell_from, ell_to, B, mu, node, mlen, myoung, mdens, mfrac, mseg, area,
         second_moment, consistent, nu, e, gvec, g_norm, k_ref, gradient_tol, max_newton,
         max_step, push_per_segment, push_tol, max_push_refinement, link_length,
         budget):  # pragma: no cover - compiled
    """Grow the outside length from ell_from to ell_to [m] under the field B (3,) [T]
    (forward._Run.push over chains.SpatialFamily, its reference): the emerging links leave
    the introducer straight (R = I), the links already out carried distally with their
    orientations; a piece whose carried links rotate by more than push_tol [rad], that lands
    off a minimum or whose descent left a saddle is halved, and a jump that survives the
    finest piece is a snap-through. Returns (R, D, off, [U, torque norm, converged, pd,
    snapped, solves, Newton iterations])."""
    mu_norm = np.empty(mu.shape[0])
    for s in range(mu.shape[0]):
        mu_norm[s] = math.sqrt(mu[s, 0] * mu[s, 0] + mu[s, 1] * mu[s, 1] + mu[s, 2] * mu[s, 2])
    B_abs = math.sqrt(B[0] * B[0] + B[1] * B[1] + B[2] * B[2])
    span = ell_to - ell_from
    min_piece = span / 2.0**max_push_refinement
    ell = ell_from
    piece = max(span / max(1, push_per_segment), link_length)
    th = R0.copy()
    snapped = False
    solves = 0
    its = 0
    have = False
    D = np.zeros((0, 3, 3))
    off = np.zeros((0, 3, 3))
    info = np.zeros(6)
    while ell < ell_to and solves < budget:
        piece = min(piece, ell_to - ell)
        target = ell_to if ell_to - (ell + piece) < 1e-3 * min_piece else ell + piece
        start, K, b, we, tol, scale = _emerged(th, target, node, mlen, myoung, mdens, mfrac,
                                               mseg, area, second_moment, consistent, nu, e,
                                               mu, mu_norm, gradient_tol, k_ref, g_norm, B_abs)
        R2, _, D2, o2, out2 = _solve_from(start, K, b, B, we, gvec, tol, max_newton,
                                          max_step, scale)
        solves += 1
        its += int(out2[_OUT_IT])
        new = K.shape[0] - th.shape[0]
        moved = max_rotation(R2[new:], th) if th.shape[0] > 0 else 0.0
        if (
            out2[_OUT_CONV] > 0.5
            and out2[_OUT_PD] > 0.5
            and out2[_OUT_SADDLE] < 0.5
            and moved <= push_tol
        ):
            th, D, off, info, ell, have = R2, D2, o2, out2, target, True
            piece *= 2.0
            continue
        if piece > min_piece * 1.0001:
            piece *= 0.5
            continue
        # the tracked branch ended inside the finest piece: the chain jumps
        snapped = True
        if out2[_OUT_PD] < 0.5:
            R2, D2, o2, out2, more = _escape3(R2, D2, o2, K, b, B, we, gvec, tol, max_newton,
                                              max_step, scale)
            solves += 2
            its += more
        th, D, off, info, ell, have = R2, D2, o2, out2, target, True
        piece = span
    if not have or ell < ell_to:
        # budget spent: relax once at the full length, reported not converged
        start, K, b, we, tol, scale = _emerged(th, ell_to, node, mlen, myoung, mdens, mfrac,
                                               mseg, area, second_moment, consistent, nu, e,
                                               mu, mu_norm, gradient_tol, k_ref, g_norm, B_abs)
        th, _, D, off, info = _solve_from(start, K, b, B, we, gvec, tol, max_newton, max_step,
                                          scale)
        solves += 1
        its += int(info[_OUT_IT])
        info[_OUT_CONV] = 0.0
    return th, D, off, _result(info, snapped, solves, its)


@njit(cache=True)
def ramp(R0, D0, off0, pd0, K, b, we, gvec, B_from, B_to, fixed, mag, scale, gradient_tol,
         max_newton, max_step, max_predicted_step, corrector_tol, min_ramp_step,
         budget):  # pragma: no cover - compiled
    """Track the equilibrium R0 (Hessian D0, off0; pd0 positive definite) while the field
    moves linearly from B_from to B_to (forward._Run.ramp over chains.SpatialFamily, its
    reference): predictor along the tangent -H^-1 d(gradient)/ds retracted on SO(3),
    capped at max_predicted_step [rad]; a corrector landing off a minimum, after leaving a
    saddle or further than corrector_tol [rad] from the prediction halves the step; below
    min_ramp_step the branch is lost (snap-through). ``fixed`` [N m] is k_ref plus the
    gravity scale, ``mag`` [A m^2] the moments' magnitude (the tolerance's scale).
    Returns (R, D, off, [U, torque norm, converged, pd, snapped, solves, iterations])."""
    N = R0.shape[0]
    n = 3 * N
    dB = np.empty(3)
    for a in range(3):
        dB[a] = B_to[a] - B_from[a]
    R, D, off = R0, D0, off0
    pd = pd0
    info = np.zeros(6)
    info[_OUT_PD] = 1.0 if pd0 else 0.0
    info[_OUT_CONV] = 1.0
    s, ds = 0.0, 1.0
    snapped = False
    solves = 0
    its = 0
    x = np.empty(n)
    Lw = np.zeros((n, 6))
    Bn = np.empty(3)
    tangent = np.empty((N, 3))
    while s < 1.0 and solves < budget:
        ds = min(ds, 1.0 - s)
        ok = False
        if pd:
            rhs = ramp_rhs(R, dB, b)
            ok = solve_spd(D, off, rhs.reshape(n), x, Lw)
        if ok:
            for i in range(n):
                tangent[i // 3, i % 3] = x[i]
            tn = max_norm(tangent)
            if tn * ds > max_predicted_step:
                ds = min(max(max_predicted_step / tn, min_ramp_step), 1.0 - s)
            pred = advance(R, tangent, ds)
        else:
            pred = R
        for a in range(3):
            Bn[a] = B_from[a] + (s + ds) * dB[a]
        tol = gradient_tol * (fixed + mag * math.sqrt(Bn[0] ** 2 + Bn[1] ** 2 + Bn[2] ** 2))
        R2, _, D2, o2, out2 = _solve_from(pred, K, b, Bn, we, gvec, tol, max_newton,
                                          max_step, scale)
        solves += 1
        its += int(out2[_OUT_IT])
        if (
            out2[_OUT_CONV] > 0.5
            and out2[_OUT_PD] > 0.5
            and out2[_OUT_SADDLE] < 0.5
            and max_rotation(R2, pred) <= corrector_tol
        ):
            R, D, off, info = R2, D2, o2, out2
            pd = True
            s += ds
            ds = min(2.0 * ds, 1.0)
            continue
        if ds > min_ramp_step * 1.0001:
            ds *= 0.5
            continue
        # the tracked branch ended inside the smallest ramp step: the chain jumps
        snapped = True
        R, _, D, off, info = _solve_from(R, K, b, Bn, we, gvec, tol, max_newton, max_step,
                                         scale)
        solves += 1
        its += int(info[_OUT_IT])
        if info[_OUT_PD] < 0.5:
            R, D, off, info, more = _escape3(R, D, off, K, b, Bn.copy(), we, gvec, tol,
                                             max_newton, max_step, scale)
            solves += 2
            its += more
        pd = info[_OUT_PD] > 0.5
        s += ds
        ds = 1.0
    if s < 1.0:  # budget spent mid-ramp: relax at the final field, not converged
        tol = gradient_tol * (
            fixed + mag * math.sqrt(B_to[0] ** 2 + B_to[1] ** 2 + B_to[2] ** 2)
        )
        R, _, D, off, info = _solve_from(R, K, b, B_to, we, gvec, tol, max_newton, max_step,
                                         scale)
        solves += 1
        its += int(info[_OUT_IT])
        info[_OUT_CONV] = 0.0
    return R, D, off, _result(info, snapped, solves, its)


# ------------------------------------------------ projected Hessian and its shape derivative
@njit(cache=True)
def _project(R, D, off, V, W, HW, out):  # pragma: no cover - compiled
    """out (r, r) = W^T H W with W = T(R) V: (T V)_j = R_j^T sum_{i<=j} R_i V_i (V (3N, r)),
    H the block-tridiagonal Hessian (D, off); W, HW (N, 3, r) work space."""
    N = R.shape[0]
    r = V.shape[1]
    for c in range(r):
        s0 = s1 = s2 = 0.0
        for j in range(N):
            v0, v1, v2 = V[3 * j, c], V[3 * j + 1, c], V[3 * j + 2, c]
            s0 += R[j, 0, 0] * v0 + R[j, 0, 1] * v1 + R[j, 0, 2] * v2
            s1 += R[j, 1, 0] * v0 + R[j, 1, 1] * v1 + R[j, 1, 2] * v2
            s2 += R[j, 2, 0] * v0 + R[j, 2, 1] * v1 + R[j, 2, 2] * v2
            for a in range(3):
                W[j, a, c] = R[j, 0, a] * s0 + R[j, 1, a] * s1 + R[j, 2, a] * s2
    for j in range(N):
        for a in range(3):
            for c in range(r):
                acc = D[j, a, 0] * W[j, 0, c] + D[j, a, 1] * W[j, 1, c] + D[j, a, 2] * W[j, 2, c]
                if j + 1 < N:
                    acc += (off[j, a, 0] * W[j + 1, 0, c] + off[j, a, 1] * W[j + 1, 1, c]
                            + off[j, a, 2] * W[j + 1, 2, c])
                if j > 0:
                    acc += (off[j - 1, 0, a] * W[j - 1, 0, c] + off[j - 1, 1, a] * W[j - 1, 1, c]
                            + off[j - 1, 2, a] * W[j - 1, 2, c])
                HW[j, a, c] = acc
    for c in range(r):
        for d in range(r):
            acc = 0.0
            for j in range(N):
                for a in range(3):
                    acc += W[j, a, c] * HW[j, a, d]
            out[c, d] = acc


@njit(cache=True)
def projected_hessian(R, K, b, B, we, gvec, V):  # pragma: no cover - compiled
    """V^T T(R)^T H(R) T(R) V (r, r): the joint-coordinate Hessian on the modes V (3N, r)
    (spatial.SpatialChain.projected_hessian)."""
    N = R.shape[0]
    r = V.shape[1]
    g = np.empty((N, 3))
    D = np.empty((N, 3, 3))
    off = np.zeros((max(N - 1, 0), 3, 3))
    evaluate(R, K, b, B, we, gvec, g, D, off)
    W = np.empty((N, 3, r))
    HW = np.empty((N, 3, r))
    out = np.empty((r, r))
    _project(R, D, off, V, W, HW, out)
    return out


@njit(cache=True)
def projected_hessian_shape_derivative(R, K, b, B, we, gvec, V, E, step):  # pragma: no cover
    """d vec(V^T Hq V) / d delta (r^2, 3N) by central differences along R_i -> R_i E_a^{+-1}
    (E (3, 3, 3): exp(step [e_a]x)), the modes V held fixed
    (spatial.SpatialChain.projected_hessian_shape_derivative)."""
    N = R.shape[0]
    r = V.shape[1]
    g = np.empty((N, 3))
    D = np.empty((N, 3, 3))
    off = np.zeros((max(N - 1, 0), 3, 3))
    W = np.empty((N, 3, r))
    HW = np.empty((N, 3, r))
    plus = np.empty((r, r))
    minus = np.empty((r, r))
    Rp = R.copy()
    res = np.zeros((r * r, 3 * N))
    for i in range(N):
        for a in range(3):
            for sgn in range(2):
                for p in range(3):
                    for q in range(3):
                        acc = 0.0
                        for k in range(3):
                            e = E[a, k, q] if sgn == 0 else E[a, q, k]
                            acc += R[i, p, k] * e
                        Rp[i, p, q] = acc
                evaluate(Rp, K, b, B, we, gvec, g, D, off)
                _project(Rp, D, off, V, W, HW, plus if sgn == 0 else minus)
            for c in range(r):
                for d in range(r):
                    res[c * r + d, 3 * i + a] = (plus[c, d] - minus[c, d]) / (2.0 * step)
        for p in range(3):
            for q in range(3):
                Rp[i, p, q] = R[i, p, q]
    return res


@njit(cache=True)
def quaternions(R, q):  # pragma: no cover - compiled
    """spatial.quaternions on R (M, 3, 3) into q (M, 4): Shepperd's method, w >= 0, the same
    arithmetic as the NumPy reference (which it replaces for every call: so3_log is on the
    path of every 3-D joint-rotation evaluation)."""
    for m in range(R.shape[0]):
        tr = R[m, 0, 0] + R[m, 1, 1] + R[m, 2, 2]
        c0 = 1.0 + tr
        c1 = 1.0 + 2.0 * R[m, 0, 0] - tr
        c2 = 1.0 + 2.0 * R[m, 1, 1] - tr
        c3 = 1.0 + 2.0 * R[m, 2, 2] - tr
        k, ck = 0, c0  # the first largest, as numpy.argmax
        if c1 > ck:
            k, ck = 1, c1
        if c2 > ck:
            k, ck = 2, c2
        if c3 > ck:
            k, ck = 3, c3
        r = 0.5 * math.sqrt(max(ck, 0.0))
        s = 0.25 / r
        w_ = (R[m, 2, 1] - R[m, 1, 2]) * s
        x_ = (R[m, 0, 2] - R[m, 2, 0]) * s
        y_ = (R[m, 1, 0] - R[m, 0, 1]) * s
        xy = (R[m, 0, 1] + R[m, 1, 0]) * s
        xz = (R[m, 0, 2] + R[m, 2, 0]) * s
        yz = (R[m, 1, 2] + R[m, 2, 1]) * s
        if k == 0:
            a, b, c, d = r, w_, x_, y_
        elif k == 1:
            a, b, c, d = w_, r, xy, xz
        elif k == 2:
            a, b, c, d = x_, xy, r, yz
        else:
            a, b, c, d = y_, xz, yz, r
        if a < 0.0:
            a, b, c, d = -a, -b, -c, -d
        nq = math.sqrt(a * a + b * b + c * c + d * d)
        q[m, 0] = a / nq
        q[m, 1] = b / nq
        q[m, 2] = c / nq
        q[m, 3] = d / nq
