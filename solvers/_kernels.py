"""Compiled kernels of the equilibrium solver: Newton on the chain's energy, and the field ramp.

The forward insertion spends nearly all its time in many small Newton solves (a few links
each, a few iterations each), where interpreted NumPy pays microseconds of call overhead per
operation on arrays of a handful of numbers. These kernels do the same arithmetic as the
documented model (chain.py) in one compiled loop (numba, cached on disk after the first
compilation). Conventions are chain.py's: theta (N,) absolute angles, position-indexed;
the energy U = 1/2 sum k_j q_j^2 - sum_j (alpha_j cos theta_j + beta_j sin theta_j); the
theta-Hessian is tridiagonal with diagonal ``bend_diag + alpha cos + beta sin`` and
off-diagonal ``bend_off``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# Newton outcome flags, packed into the returned float array (numba returns one type);
# SADDLE: the descent had to leave an equilibrium that is not a minimum (a saddle, tiny
# gradient), i.e. it started on (or met) a branch that has lost its stability
_OUT_U, _OUT_GN, _OUT_CONV, _OUT_PD, _OUT_IT, _OUT_SADDLE = range(6)


@njit(cache=True)
def energy_gradient(theta, k, alpha, beta, g):  # pragma: no cover - compiled
    """U [J]; fills g (N,) with dU/dtheta [N m]."""
    N = theta.shape[0]
    U = 0.0
    prev = 0.0
    for j in range(N):
        q = theta[j] - prev
        kq = k[j] * q
        c = math.cos(theta[j])
        s = math.sin(theta[j])
        U += 0.5 * kq * q - (alpha[j] * c + beta[j] * s)
        g[j] = alpha[j] * s - beta[j] * c + kq
        if j > 0:
            g[j - 1] -= kq
        prev = theta[j]
    return U


@njit(cache=True)
def hessian_diagonal(theta, alpha, beta, bend_diag, hd):  # pragma: no cover - compiled
    for j in range(theta.shape[0]):
        hd[j] = bend_diag[j] + alpha[j] * math.cos(theta[j]) + beta[j] * math.sin(theta[j])


@njit(cache=True)
def solve_tridiagonal(d, e, b, x, work_d, work_l):  # pragma: no cover - compiled
    """x = H^-1 b for H = tridiag(e, d, e) by LDL^T; False if a pivot is not positive."""
    N = d.shape[0]
    work_d[0] = d[0]
    if not work_d[0] > 0.0:
        return False
    for i in range(1, N):
        work_l[i - 1] = e[i - 1] / work_d[i - 1]
        work_d[i] = d[i] - work_l[i - 1] * e[i - 1]
        if not work_d[i] > 0.0:
            return False
    x[0] = b[0]
    for i in range(1, N):
        x[i] = b[i] - work_l[i - 1] * x[i - 1]
    x[N - 1] = x[N - 1] / work_d[N - 1]
    for i in range(N - 2, -1, -1):
        x[i] = x[i] / work_d[i] - work_l[i] * x[i + 1]
    for i in range(N):  # noqa: SIM110  (numba compiles loops, not generator expressions)
        if not math.isfinite(x[i]):
            return False
    return True


@njit(cache=True)
def lowest_mode(d, e):  # pragma: no cover - compiled
    """Smallest eigenvalue and unit eigenvector of tridiag(e, d, e) (dense; rare path)."""
    N = d.shape[0]
    H = np.zeros((N, N))
    for i in range(N):
        H[i, i] = d[i]
        if i + 1 < N:
            H[i, i + 1] = e[i]
            H[i + 1, i] = e[i]
    w, V = np.linalg.eigh(H)
    return w[0], V[:, 0].copy()


@njit(cache=True)
def joint_torque_norm(g):  # pragma: no cover - compiled
    """||T^T g||_inf: the largest joint torque of a theta-gradient; NaN if any torque is NaN
    (as NumPy's max gives it), so a NaN gradient never passes a torque test."""
    acc = 0.0
    best = 0.0
    for j in range(g.shape[0] - 1, -1, -1):
        acc += g[j]
        a = abs(acc)
        if a != a:
            return a
        best = max(best, a)
    return best


@njit(cache=True)
def newton(
    theta0, k, bend_diag, bend_off, alpha, beta, tol, max_newton, max_step, step_tol
):  # pragma: no cover - compiled
    """Energy minimum by descent from theta0: modified Newton with Armijo backtracking.

    Where the Hessian is not positive definite it is shifted past its lowest eigenvalue;
    at a saddle (tiny gradient) the step follows the negative-curvature direction downhill.
    Returns (theta, diag of the final Hessian, [U, ||torque||_inf, converged, positive
    definite, iterations, left a saddle]).
    """
    N = theta0.shape[0]
    theta = theta0.copy()
    g = np.empty(N)
    g_try = np.empty(N)
    hd = np.empty(N)
    p = np.empty(N)
    th_try = np.empty(N)
    wd = np.empty(N)
    wl = np.empty(max(N - 1, 1))
    shifted = np.empty(N)
    scale = 0.0
    for j in range(N):
        scale += k[j]
    scale /= N
    U = energy_gradient(theta, k, alpha, beta, g)
    hessian_diagonal(theta, alpha, beta, bend_diag, hd)
    converged = False
    pd = False
    saddle = False
    it = 0
    for it in range(1, max_newton + 1):  # noqa: B007  (it is reported)
        gn = joint_torque_norm(g)
        if not (math.isfinite(gn) and math.isfinite(U)):
            break
        for j in range(N):
            g_try[j] = -g[j]
        pd = solve_tridiagonal(hd, bend_off, g_try, p, wd, wl)
        if pd and gn <= tol:
            converged = True
            break
        if not pd:
            lam, v = lowest_mode(hd, bend_off)
            for j in range(N):
                shifted[j] = hd[j] - lam + 1e-3 * scale
            ok = solve_tridiagonal(shifted, bend_off, g_try, p, wd, wl)
            if not ok:
                for j in range(N):
                    p[j] = -g[j] / scale
            if gn <= 1e3 * tol:
                saddle = True
                gv = 0.0
                vmax = 0.0
                for j in range(N):
                    gv += g[j] * v[j]
                    vmax = max(vmax, abs(v[j]))
                sgn = 0.1 if gv <= 0.0 else -0.1
                for j in range(N):
                    p[j] += sgn * v[j] / vmax
        pn = 0.0
        for j in range(N):
            pn = max(pn, abs(p[j]))
        if not math.isfinite(pn):
            break
        if pn > max_step:
            for j in range(N):
                p[j] *= max_step / pn
            pn = max_step
        slope = 0.0
        for j in range(N):
            slope += g[j] * p[j]
        step = 1.0
        accepted = False
        U_try = U
        if pd and pn < 1e-4:
            # inside Newton's quadratic region energy differences drown in round-off: take
            # the full step when it lowers the torques (the honest convergence measure)
            for j in range(N):
                th_try[j] = theta[j] + p[j]
            U_try = energy_gradient(th_try, k, alpha, beta, g_try)
            if joint_torque_norm(g_try) < gn:
                for j in range(N):
                    theta[j] = th_try[j]
                    g[j] = g_try[j]
                U = U_try
                hessian_diagonal(theta, alpha, beta, bend_diag, hd)
                continue
        for _ls in range(40):
            for j in range(N):
                th_try[j] = theta[j] + step * p[j]
            U_try = energy_gradient(th_try, k, alpha, beta, g_try)
            if U_try <= U + 1e-4 * step * min(slope, 0.0) or (
                gn <= 1e3 * tol and U_try <= U + 1e-13 * (abs(U) + scale)
            ):
                accepted = True
                break
            step *= 0.5
        if not accepted:
            break
        for j in range(N):
            theta[j] = th_try[j]
            g[j] = g_try[j]
        U = U_try
        hessian_diagonal(theta, alpha, beta, bend_diag, hd)
        if pd and pn * step <= step_tol:
            for j in range(N):
                g_try[j] = -g[j]
            pd = solve_tridiagonal(hd, bend_off, g_try, p, wd, wl)
            converged = pd
            break
    gn = joint_torque_norm(g)
    if not converged:
        for j in range(N):
            g_try[j] = -g[j]
        pd = solve_tridiagonal(hd, bend_off, g_try, p, wd, wl)
        converged = pd and gn <= 1e3 * tol
    out = np.empty(6)
    out[_OUT_U] = U
    out[_OUT_GN] = gn
    out[_OUT_CONV] = 1.0 if converged else 0.0
    out[_OUT_PD] = 1.0 if pd else 0.0
    out[_OUT_IT] = it
    out[_OUT_SADDLE] = 1.0 if saddle else 0.0
    return theta, hd, out


@njit(cache=True)
def _loads(b, lever, g_along, g_across, Bx, By, alpha, beta):  # pragma: no cover - compiled
    for j in range(b.shape[0]):
        alpha[j] = b[j, 0] * Bx + b[j, 1] * By + lever[j] * g_along
        beta[j] = b[j, 0] * By - b[j, 1] * Bx + lever[j] * g_across


@njit(cache=True)
def ramp(
    theta0,
    hd0,
    pd0,
    k,
    bend_diag,
    bend_off,
    b,
    lever,
    g_along,
    g_across,
    B_from,
    B_to,
    tol_base,
    tol_per_tesla,
    gradient_tol,
    max_newton,
    max_step,
    step_tol,
    max_predicted_step,
    corrector_tol,
    min_ramp_step,
    budget,
):  # pragma: no cover - compiled
    """Track the equilibrium while B moves linearly from B_from to B_to (forward.py).

    Predictor: the tangent dtheta/ds = -H^-1 d(dU/dtheta)/ds, capped at
    max_predicted_step; corrector: Newton from the prediction, rejected (and the ramp step
    halved) when it lands further than corrector_tol from the prediction or not on a
    minimum (or only after leaving a saddle: the predicted point is an equilibrium that
    lost its stability, a bifurcation); below min_ramp_step the branch is lost and the
    chain snaps through to the minimum descent finds (escaping a saddle along its softest
    mode). ``budget`` caps the corrector solves; once spent, the chain is relaxed at B_to
    and reported not converged. The Newton tolerance at field B is
    gradient_tol * (tol_base + tol_per_tesla |B|).

    Returns (theta, Hessian diagonal, [U, ||torque||, converged, pd, snapped, solves,
    Newton iterations, s reached]).
    """
    N = theta0.shape[0]
    theta = theta0.copy()
    hd = hd0.copy()
    pd = pd0
    dBx = B_to[0] - B_from[0]
    dBy = B_to[1] - B_from[1]
    alpha = np.empty(N)
    beta = np.empty(N)
    dgds = np.empty(N)
    tangent = np.empty(N)
    pred = np.empty(N)
    wd = np.empty(N)
    wl = np.empty(max(N - 1, 1))
    d_alpha = np.empty(N)
    d_beta = np.empty(N)
    for j in range(N):
        d_alpha[j] = b[j, 0] * dBx + b[j, 1] * dBy
        d_beta[j] = b[j, 0] * dBy - b[j, 1] * dBx
    s = 0.0
    ds = 1.0
    snapped = False
    solves = 0
    newton_its = 0
    info = np.zeros(6)
    info[_OUT_CONV] = 1.0
    info[_OUT_PD] = 1.0 if pd0 else 0.0
    if dBx == 0.0 and dBy == 0.0:
        s = 1.0
    while s < 1.0 and solves < budget:
        ds = min(ds, 1.0 - s)
        have_tangent = False
        if pd:
            for j in range(N):
                dgds[j] = -(d_alpha[j] * math.sin(theta[j]) - d_beta[j] * math.cos(theta[j]))
            have_tangent = solve_tridiagonal(hd, bend_off, dgds, tangent, wd, wl)
        if have_tangent:
            tn = 0.0
            for j in range(N):
                tn = max(tn, abs(tangent[j]))
            if tn * ds > max_predicted_step:
                ds = min(max(max_predicted_step / tn, min_ramp_step), 1.0 - s)
            for j in range(N):
                pred[j] = theta[j] + ds * tangent[j]
        else:
            for j in range(N):
                pred[j] = theta[j]
        Bx = B_from[0] + (s + ds) * dBx
        By = B_from[1] + (s + ds) * dBy
        _loads(b, lever, g_along, g_across, Bx, By, alpha, beta)
        tol = gradient_tol * (tol_base + tol_per_tesla * math.hypot(Bx, By))
        th_new, hd_new, out = newton(
            pred, k, bend_diag, bend_off, alpha, beta, tol, max_newton, max_step, step_tol
        )
        solves += 1
        newton_its += int(out[_OUT_IT])
        dist = 0.0
        for j in range(N):
            dist = max(dist, abs(th_new[j] - pred[j]))
        if (
            out[_OUT_CONV] > 0.5
            and out[_OUT_PD] > 0.5
            and out[_OUT_SADDLE] < 0.5
            and dist <= corrector_tol
        ):
            theta = th_new
            hd = hd_new
            pd = True
            info = out
            s += ds
            ds = min(2.0 * ds, 1.0)
            continue
        if ds > min_ramp_step * 1.0001:
            ds *= 0.5
            continue
        # the tracked branch ended inside the smallest ramp step: the chain jumps
        snapped = True
        th_new, hd_new, out = newton(
            theta, k, bend_diag, bend_off, alpha, beta, tol, max_newton, max_step, step_tol
        )
        solves += 1
        newton_its += int(out[_OUT_IT])
        if out[_OUT_PD] < 0.5:
            th_new, hd_new, out, its = _escape(
                th_new, hd_new, k, bend_diag, bend_off, alpha, beta, tol, max_newton,
                max_step, step_tol,
            )
            solves += 2
            newton_its += its
        theta = th_new
        hd = hd_new
        pd = out[_OUT_PD] > 0.5
        info = out
        s += ds
        ds = 1.0
    if s < 1.0:
        # budget spent mid-ramp: at least relax at the final field (not converged)
        _loads(b, lever, g_along, g_across, B_to[0], B_to[1], alpha, beta)
        tol = gradient_tol * (tol_base + tol_per_tesla * math.hypot(B_to[0], B_to[1]))
        theta, hd, info = newton(
            theta, k, bend_diag, bend_off, alpha, beta, tol, max_newton, max_step, step_tol
        )
        solves += 1
        newton_its += int(info[_OUT_IT])
        info[_OUT_CONV] = 0.0
    res = np.empty(8)
    res[0] = info[_OUT_U]
    res[1] = info[_OUT_GN]
    res[2] = info[_OUT_CONV]
    res[3] = info[_OUT_PD]
    res[4] = 1.0 if snapped else 0.0
    res[5] = solves
    res[6] = newton_its
    res[7] = s
    return theta, hd, res


@njit(cache=True)
def _count_below(a, b, m, c, sigma):  # pragma: no cover - compiled
    """Eigenvalues of the pencil (A, M) below sigma: negative pivots of A - sigma M."""
    N = a.shape[0]
    d = a[0] - sigma * m[0]
    count = 1 if d < 0.0 else 0
    for i in range(1, N):
        if d == 0.0:
            d = 1e-300  # sigma hit an eigenvalue of a leading block
        off = b[i - 1] - sigma * c[i - 1]
        d = a[i] - sigma * m[i] - off * off / d
        if d < 0.0:
            count += 1
    return count


@njit(cache=True)
def pencil_min(a, b, m, c):  # pragma: no cover - compiled
    """Smallest eigenvalue of the tridiagonal pencil A w = lambda M w (M positive definite).

    A = tridiag(b, a, b), M = tridiag(c, m, c). Bisection on Sylvester's inertia count of
    A - sigma M, between a Rayleigh quotient (above) and a Gershgorin bound (below), to
    round-off.
    """
    N = a.shape[0]
    hi = a[0] / m[0]
    for i in range(1, N):
        hi = min(hi, a[i] / m[i])
    ga = math.inf
    m_lo = math.inf
    m_hi = 0.0
    m_min = math.inf
    for i in range(N):
        rb = 0.0
        rc = 0.0
        if i > 0:
            rb += abs(b[i - 1])
            rc += abs(c[i - 1])
        if i < N - 1:
            rb += abs(b[i])
            rc += abs(c[i])
        ga = min(ga, a[i] - rb)
        m_lo = min(m_lo, m[i] - rc)
        m_hi = max(m_hi, m[i] + rc)
        m_min = min(m_min, m[i])
    m_lo = max(m_lo, m_min / (4.0 * (N + 1) ** 2))
    lo = ga / m_hi if ga >= 0.0 else ga / m_lo
    lo = min(lo, hi - abs(hi) - 1e-300)
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if hi - lo <= 1e-14 * max(abs(hi), abs(lo), 1e-300) or mid in (lo, hi):
            break
        if _count_below(a, b, m, c, mid) >= 1:
            hi = mid
        else:
            lo = mid
    return 0.5 * (lo + hi)


@njit(cache=True)
def _tridiagonal_solve(dl, d, du, x):  # pragma: no cover - compiled
    """x <- A^-1 x for the tridiagonal A = (dl, d, du), by Gaussian elimination with partial
    pivoting (LAPACK's gtsv; the arrays are overwritten). A zero pivot is replaced by a tiny
    one: inverse iteration solves with a shift on an eigenvalue, where that is what it wants
    (the solution blows up along the eigenvector)."""
    N = d.shape[0]
    scale = 0.0
    for i in range(N):
        scale = max(scale, abs(d[i]))
    for i in range(N - 1):
        scale = max(scale, abs(dl[i]), abs(du[i]))
    tiny = 1e-300 + 1e-17 * scale
    du2 = np.zeros(max(N - 2, 0))
    for i in range(N - 1):
        if abs(d[i]) >= abs(dl[i]):
            if d[i] == 0.0:
                d[i] = tiny
            fact = dl[i] / d[i]
            d[i + 1] -= fact * du[i]
            x[i + 1] -= fact * x[i]
        else:
            fact = d[i] / dl[i]
            d[i] = dl[i]
            temp = d[i + 1]
            d[i + 1] = du[i] - fact * temp
            if i < N - 2:
                du2[i] = du[i + 1]
                du[i + 1] = -fact * du2[i]
            du[i] = temp
            temp = x[i]
            x[i] = x[i + 1]
            x[i + 1] = temp - fact * x[i + 1]
    if d[N - 1] == 0.0:
        d[N - 1] = tiny
    x[N - 1] /= d[N - 1]
    if N > 1:
        x[N - 2] = (x[N - 2] - du[N - 2] * x[N - 1]) / d[N - 2]
    for i in range(N - 3, -1, -1):
        x[i] = (x[i] - du[i] * x[i + 1] - du2[i] * x[i + 2]) / d[i]


@njit(cache=True)
def pencil_lowest(a, b, m, c, r, values, vectors):  # pragma: no cover - compiled
    """The r smallest eigenpairs of the tridiagonal pencil A w = lambda M w (M positive
    definite; A = tridiag(b, a, b), M = tridiag(c, m, c)), in O(N) work per pair.

    The values by bisection on Sylvester's inertia count of A - sigma M (to round-off),
    the vectors by inverse iteration with the shift on the value, M-orthogonalised against
    the lower ones (a cluster yields an M-orthonormal basis of its subspace). Fills values
    (r,) ascending and vectors (N, r) with W^T M W = I.
    """
    N = a.shape[0]
    lo = -1.0
    for _ in range(2100):
        if _count_below(a, b, m, c, lo) == 0:
            break
        lo *= 2.0
    hi = 1.0
    for _ in range(2100):
        if _count_below(a, b, m, c, hi) >= r:
            break
        hi *= 2.0
    left = lo
    for j in range(r):
        lo_j, hi_j = left, hi
        for _ in range(300):
            mid = 0.5 * (lo_j + hi_j)
            if hi_j - lo_j <= 1e-15 * max(abs(hi_j), abs(lo_j), 1e-300) or mid in (lo_j, hi_j):
                break
            if _count_below(a, b, m, c, mid) >= j + 1:
                hi_j = mid
            else:
                lo_j = mid
        values[j] = 0.5 * (lo_j + hi_j)
        left = lo_j
    x = np.empty(N)
    y = np.empty(N)
    dl = np.empty(max(N - 1, 0))
    dd = np.empty(N)
    du = np.empty(max(N - 1, 0))
    for j in range(r):
        # the shift just below the value: on it exactly, A - sigma M can be singular to the
        # last bit (a one-link chain, or no load at all: A = M), and the solve would
        # overflow; this close, each iteration still gains a factor of gap / 1e-10
        sigma = values[j] - 1e-10 * max(abs(values[j]), 1.0)
        for i in range(N):  # a fixed start with no symmetry (any overlap will do)
            x[i] = 1.0 + 0.5 * math.sin(1.0 + 2.3 * (i + 1) * (j + 1))
        for _ in range(3):
            # y = M x, then x = (A - sigma M)^-1 y
            for i in range(N):
                y[i] = m[i] * x[i]
                if i > 0:
                    y[i] += c[i - 1] * x[i - 1]
                if i < N - 1:
                    y[i] += c[i] * x[i + 1]
            for i in range(N):
                dd[i] = a[i] - sigma * m[i]
            for i in range(N - 1):
                dl[i] = b[i] - sigma * c[i]
                du[i] = dl[i]
            _tridiagonal_solve(dl, dd, du, y)
            for i in range(N):
                x[i] = y[i]
            # M-orthogonalise against the lower modes (twice, for a cluster) and normalise
            for _rep in range(2):
                for p in range(j):
                    dot = 0.0
                    for i in range(N):
                        mw = m[i] * vectors[i, p]
                        if i > 0:
                            mw += c[i - 1] * vectors[i - 1, p]
                        if i < N - 1:
                            mw += c[i] * vectors[i + 1, p]
                        dot += x[i] * mw
                    for i in range(N):
                        x[i] -= dot * vectors[i, p]
            nrm = 0.0
            for i in range(N):
                mx = m[i] * x[i]
                if i > 0:
                    mx += c[i - 1] * x[i - 1]
                if i < N - 1:
                    mx += c[i] * x[i + 1]
                nrm += x[i] * mx
            nrm = math.sqrt(max(nrm, 1e-300))
            for i in range(N):
                x[i] /= nrm
        for i in range(N):
            vectors[i, j] = x[i]


@njit(cache=True)
def chain_layout(
    ell, node, mlen, myoung, mdens, mfrac, mseg, area, second_moment, consistent
):  # pragma: no cover - compiled
    """The chain with a length ``ell`` [m] outside, as chain.Chain builds it (position-indexed).

    node, mlen, myoung, mdens, mfrac, mseg: the material mesh (chain.Mesh, tip first).
    Returns (fraction, segment, stiffness, bend_diag, bend_off, lever / g, total mass): the
    lever is per unit gravity (w_j = h_j (M_{>j} + m_j / 2), multiply by e_ins . g and
    e_ins x g). A link emerged by less than 1e-6 of its length is left out, as in Chain.
    """
    M = mlen.shape[0]
    h_min = mlen[0]
    for i in range(M):
        h_min = min(h_min, mlen[i])
    x = ell + 1e-9 * h_min
    n_full = -1
    for i in range(M + 1):
        if node[i] <= x:
            n_full += 1
    n_full = min(n_full, M)
    rest = ell - node[n_full]
    N = n_full + 1 if (n_full < M and rest > 1e-6 * mlen[n_full]) else n_full
    h = np.empty(N)
    young = np.empty(N)
    mass = np.empty(N)
    frac = np.empty(N)
    seg = np.empty(N, dtype=np.int64)
    for j in range(N):
        m = N - 1 - j  # material link at position j
        h[j] = mlen[m] if m < n_full else rest
        young[j] = myoung[m]
        seg[j] = mseg[m]
        mass[j] = area * mdens[m] * h[j]
        frac[j] = mfrac[m] * (h[j] / mlen[m])
    k = np.empty(N)
    if consistent:
        for j in range(N):
            c = h[j] / (2.0 * (young[j] * second_moment))
            if j > 0:
                c += h[j - 1] / (2.0 * (young[j - 1] * second_moment))
            k[j] = 1.0 / c
    else:
        for j in range(N):
            k[j] = young[j] * second_moment / h[j]
    lever = np.empty(N)
    distal = 0.0  # the mass beyond link j (suffix sum, tip first)
    for j in range(N - 1, -1, -1):
        distal += mass[j]
        lever[j] = h[j] * (distal - 0.5 * mass[j])
    bend_diag = k.copy()
    for j in range(N - 1):
        bend_diag[j] += k[j + 1]
    bend_off = np.empty(max(N - 1, 0))
    for j in range(N - 1):
        bend_off[j] = -k[j + 1]
    total = 0.0
    for j in range(N):
        total += mass[j]
    return frac, seg, k, bend_diag, bend_off, lever, total


@njit(cache=True)
def _escape(
    theta, hd, k, bend_diag, bend_off, alpha, beta, tol, max_newton, max_step, step_tol
):  # pragma: no cover - compiled
    """From an equilibrium that is not a minimum, descend both ways along the softest mode;
    keep a minimum (positive definite) of lower energy (forward._Run.escape_saddle).
    Returns (theta, hd, out, Newton iterations)."""
    N = theta.shape[0]
    _, v = lowest_mode(hd, bend_off)
    vmax = 0.0
    for j in range(N):
        vmax = max(vmax, abs(v[j]))
    start = np.empty(N)
    best_U = math.inf
    best_pd = False
    th_best, hd_best, out_best = theta, hd, np.zeros(6)
    its = 0
    for sgn in (1.0, -1.0):
        for j in range(N):
            start[j] = theta[j] + sgn * 0.05 * v[j] / vmax
        t2, h2, o2 = newton(start, k, bend_diag, bend_off, alpha, beta, tol, max_newton,
                            max_step, step_tol)
        its += int(o2[_OUT_IT])
        better = (o2[_OUT_PD] > 0.5 and not best_pd) or (
            (o2[_OUT_PD] > 0.5) == best_pd and o2[_OUT_U] < best_U
        )
        if better:
            best_U = o2[_OUT_U]
            best_pd = o2[_OUT_PD] > 0.5
            th_best, hd_best, out_best = t2, h2, o2
    return th_best, hd_best, out_best, its


@njit(cache=True)
def _partial_loads(frac, seg, mu, mu_norm, lever, g_along, g_across, Bx, By):  # pragma: no cover
    """The load coefficients (alpha, beta) of a partly emerged chain's links, whose moments are
    the fraction ``frac`` of their segment's, and the magnitude of its moments [A m^2] (the
    scale of the gradient tolerance): the same at every push-out piece and at the relaxation."""
    N = frac.shape[0]
    alpha = np.empty(N)
    beta = np.empty(N)
    mag = 0.0
    for j in range(N):
        bx = frac[j] * mu[seg[j], 0]
        by = frac[j] * mu[seg[j], 1]
        alpha[j] = bx * Bx + by * By + lever[j] * g_along
        beta[j] = bx * By - by * Bx + lever[j] * g_across
        mag += frac[j] * mu_norm[seg[j]]
    return alpha, beta, mag


@njit(cache=True)
def push(
    theta0,
    ell_from,
    ell_to,
    Bx,
    By,
    mu,
    node,
    mlen,
    myoung,
    mdens,
    mfrac,
    mseg,
    area,
    second_moment,
    consistent,
    g_along,
    g_across,
    g_norm,
    k_ref,
    gradient_tol,
    max_newton,
    max_step,
    step_tol,
    push_per_segment,
    push_tol,
    max_push_refinement,
    link_length,
    budget,
):  # pragma: no cover - compiled
    """Grow the outside length from ell_from to ell_to [m] under the field (Bx, By) [T]
    (forward._Run.push, its reference): the emerging material leaves the introducer
    straight, a piece at a time, each piece relaxed from the last state. A piece after
    which the links already outside lie further than push_tol [rad] from where they were,
    that lands off a minimum, or whose descent had to leave a saddle (the tracked branch
    turned unstable: a bifurcation) is halved; a jump that survives the finest piece
    (span / 2**max_push_refinement) is a snap-through. ``budget`` caps the Newton solves;
    once spent, the chain at ell_to is relaxed once and reported not converged.

    mu (n, 2) [A m^2] body moments per segment; node ... mseg the material mesh
    (chain.Mesh); g_along, g_across, g_norm [m/s^2] e_ins . g, e_ins x g, |g|.
    Returns (theta at ell_to, Hessian diagonal, [U, ||torque||, converged, pd, snapped,
    solves, Newton iterations]).
    """
    span = ell_to - ell_from
    min_piece = span / 2.0**max_push_refinement
    ell = ell_from
    piece = max(span / max(1, push_per_segment), link_length)
    th = theta0.copy()
    snapped = False
    solves = 0
    newton_its = 0
    have = False
    hd = np.empty(0)
    info = np.zeros(6)
    B_abs = math.hypot(Bx, By)
    mu_norm = np.empty(mu.shape[0])
    for s in range(mu.shape[0]):
        mu_norm[s] = math.hypot(mu[s, 0], mu[s, 1])
    while ell < ell_to and solves < budget:
        piece = min(piece, ell_to - ell)
        target = ell_to if ell_to - (ell + piece) < 1e-3 * min_piece else ell + piece
        frac, seg, k, bend_diag, bend_off, lever, total = chain_layout(
            target, node, mlen, myoung, mdens, mfrac, mseg, area, second_moment, consistent
        )
        N = k.shape[0]
        alpha, beta, mag = _partial_loads(frac, seg, mu, mu_norm, lever, g_along, g_across,
                                          Bx, By)
        tol = gradient_tol * (k_ref + total * g_norm * target + mag * B_abs)
        new = N - th.shape[0]
        start = np.zeros(N)
        for j in range(th.shape[0]):
            start[new + j] = th[j]
        t2, h2, o2 = newton(start, k, bend_diag, bend_off, alpha, beta, tol, max_newton,
                            max_step, step_tol)
        solves += 1
        newton_its += int(o2[_OUT_IT])
        moved = 0.0
        for j in range(th.shape[0]):
            moved = max(moved, abs(t2[new + j] - th[j]))
        if (
            o2[_OUT_CONV] > 0.5
            and o2[_OUT_PD] > 0.5
            and o2[_OUT_SADDLE] < 0.5
            and moved <= push_tol
        ):
            th, hd, info, ell, have = t2, h2, o2, target, True
            piece *= 2.0
            continue
        if piece > min_piece * 1.0001:
            piece *= 0.5
            continue
        # the tracked branch ended inside the finest piece: the chain jumps
        snapped = True
        if o2[_OUT_PD] < 0.5:
            t2, h2, o2, its = _escape(t2, h2, k, bend_diag, bend_off, alpha, beta, tol,
                                      max_newton, max_step, step_tol)
            solves += 2
            newton_its += its
        th, hd, info, ell, have = t2, h2, o2, target, True
        piece = span
    if not have or ell < ell_to:
        # budget spent: relax once at the full length, reported not converged
        frac, seg, k, bend_diag, bend_off, lever, total = chain_layout(
            ell_to, node, mlen, myoung, mdens, mfrac, mseg, area, second_moment, consistent
        )
        N = k.shape[0]
        alpha, beta, mag = _partial_loads(frac, seg, mu, mu_norm, lever, g_along, g_across,
                                          Bx, By)
        tol = gradient_tol * (k_ref + total * g_norm * ell_to + mag * B_abs)
        start = np.zeros(N)
        new = N - th.shape[0]
        for j in range(th.shape[0]):
            start[new + j] = th[j]
        th, hd, info = newton(start, k, bend_diag, bend_off, alpha, beta, tol, max_newton,
                              max_step, step_tol)
        solves += 1
        newton_its += int(info[_OUT_IT])
        info[_OUT_CONV] = 0.0
    res = np.empty(7)
    res[0] = info[_OUT_U]
    res[1] = info[_OUT_GN]
    res[2] = info[_OUT_CONV]
    res[3] = info[_OUT_PD]
    res[4] = 1.0 if snapped else 0.0
    res[5] = solves
    res[6] = newton_its
    return th, hd, res


@njit(cache=True)
def shape_summary(theta, k, b, lever, g_along, g_across, Bx, By, h, ex, ey):  # pragma: no cover
    """Joint positions (N+1, 2) [m] (p_0 = 0, link j along R(theta_j) e_ins, e_ins = (ex, ey))
    and the 2-norm of the joint torques dU/dq [N m] at field (Bx, By) [T] (chain.Chain's
    kinematics and torques, in one compiled pass)."""
    N = theta.shape[0]
    p = np.zeros((N + 1, 2))
    g = np.empty(N)
    prev = 0.0
    for j in range(N):
        c = math.cos(theta[j])
        s = math.sin(theta[j])
        p[j + 1, 0] = p[j, 0] + h[j] * (c * ex - s * ey)
        p[j + 1, 1] = p[j, 1] + h[j] * (s * ex + c * ey)
        alpha = b[j, 0] * Bx + b[j, 1] * By + lever[j] * g_along
        beta = b[j, 0] * By - b[j, 1] * Bx + lever[j] * g_across
        kq = k[j] * (theta[j] - prev)
        g[j] = alpha * s - beta * c + kq
        if j > 0:
            g[j - 1] -= kq
        prev = theta[j]
    acc = 0.0
    total = 0.0
    for j in range(N - 1, -1, -1):
        acc += g[j]
        total += acc * acc
    return p, math.sqrt(total)
