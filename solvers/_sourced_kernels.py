"""The planar equilibrium in a coil set's or magnets' field as one compiled call (numba,
cached on disk).

Why: a coil design's insertions solve thousands of small equilibria (4-16 links) in a
position-dependent field, and the NumPy iteration of `solvers.chain.minimize` on a sourced
chain paid ~0.5 ms of interpreter and wrapper overhead per Newton evaluation (the chain's
energy and dense Hessian, scipy's Cholesky wrappers, the kinematics, the coils' per-ampere
pass and its contraction with the currents), of which the field's arithmetic is a small
part. Here the whole iteration runs in one kernel, the coils' field evaluated inside it:
the loops' per-ampere Biot-Savart quadrature of `solvers._fields.loops_per_ampere_in` (the
in-plane entries, as `solvers._coil_kernels` computes them), the calibrated coils' point
dipoles in closed form (`solvers._fields.dipole_field`'s formulas), times the currents; or
the axially magnetised cylinders' field of `solvers._magnet_kernels.cylinders_field` (the
permanent magnets' own compiled evaluation; cuboids keep the NumPy path); then the load of
`solvers._fieldload_kernels.planar_load`.

The iteration is `chain.minimize`'s (modified Newton, Armijo backtracking, the same
shift past the lowest eigenvalue, the same saddle escape, the same convergence rules; the
torque scale of the convergence test from the largest |B| at the magnetic links at the
start, as `fieldload.planar_equilibrium` sets it). It is not the same to the bit: the dense
Cholesky and its triangular solves here are plain loops where the NumPy path calls LAPACK's
potrf/potrs (blocked, vectorised sums), the energy's dot products are sequential sums where
NumPy calls BLAS, and the currents' contraction is a sequential sum where NumPy's matmul
calls gemv (the magnets' field is `cylinders_field`'s own, the same numbers as the source's).
Every such difference is a rounding of the last bits; the equilibria agree to
round-off (tests/unit/test_sourced_kernels.py). SI units; conventions of solvers/chain.py
(theta (N,) absolute angles, position-indexed) and solvers/fieldload.py.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ._fieldload_kernels import planar_load, planar_moments_centres
from ._fields import K_DIPOLE, MAX_NODES, _loops_nodes, loops_per_ampere_in
from ._kernels import energy_gradient, joint_torque_norm
from ._magnet_kernels import cylinders_field

__all__ = ["COILS", "CYLINDERS", "coils_field", "evaluate", "magnets_field", "sourced_newton"]

COILS, CYLINDERS = 0, 1  # the source a kernel evaluates (``kind``)

# the packed outcome of coils_newton (numba returns one type): energy, joint-torque norm,
# converged, positive definite, iterations, left a saddle, the field could be evaluated at
# every point asked (False: a centre on a wire or a dipole; the caller then asks the source
# itself, which says where), the largest |B| at the magnetic links at the start [T]
OUT_U, OUT_GN, OUT_CONV, OUT_PD, OUT_IT, OUT_SADDLE, OUT_OK, OUT_BSCALE = range(8)


@njit(cache=True)
def coils_field(
    points, centers, frames, radii, turns, loop_cols, dip_pos, dip_mom, dip_col, currents,
    curvature,
):  # pragma: no cover - compiled
    """The coils' field at ``points`` (M, 3) [m] for the currents (C,) [A], planar reads:
    (ok, B (M, 3) [T] whole, G (M, 3, 3) [T/m] and H (M, 3, 3, 3) [T/m^2] with their
    in-plane entries (i, j, k < 2; the others zero, never read by the planar load)).

    Loops: `loops_per_ampere_in` at dim 2 (the loop columns ``loop_cols``); calibrated coils:
    point dipoles (D, 3) at ``dip_pos`` with moments per ampere ``dip_mom``, dipole d in coil
    ``dip_col[d]``. ok False (nothing else meaningful) where a point needs more quadrature
    nodes than `_fields.MAX_NODES` (on a wire) or coincides with a dipole: the conditions
    under which `sources.Coils.per_ampere` raises. Without ``curvature`` H is zero."""
    M = points.shape[0]
    C = currents.shape[0]
    A = np.zeros((M, 3, C))
    GA = np.zeros((M, 3, 3, C))
    HA = np.zeros((M, 3, 3, 3, C))
    B = np.zeros((M, 3))
    G = np.zeros((M, 3, 3))
    H = np.zeros((M, 3, 3, 3))
    if centers.shape[0] > 0 and M > 0:
        counts = _loops_nodes(centers, frames, radii, points)
        if counts.max() > MAX_NODES:
            return False, B, G, H
        loops_per_ampere_in(centers, frames, radii, turns, counts, points, curvature,
                            loop_cols, A, GA, HA, 2)
    r = np.empty(3)
    for n in range(M):
        for d in range(dip_pos.shape[0]):
            c = dip_col[d]
            for i in range(3):
                r[i] = points[n, i] - dip_pos[d, i]
            r2 = r[0] * r[0] + r[1] * r[1] + r[2] * r[2]
            if r2 == 0.0:
                return False, B, G, H
            inv = 1.0 / math.sqrt(r2)
            i3 = inv * inv * inv
            i5 = i3 * inv * inv
            i7 = i5 * inv * inv
            i9 = i7 * inv * inv
            m = dip_mom[d]
            s = m[0] * r[0] + m[1] * r[1] + m[2] * r[2]
            # B = k (3 (m.r) r / r^5 - m / r^3) and its exact derivatives (dipole_field)
            for i in range(3):
                A[n, i, c] += K_DIPOLE * (3.0 * s * i5 * r[i] - i3 * m[i])
            for i in range(2):
                for j in range(2):
                    v = 3.0 * i5 * (r[i] * m[j] + m[i] * r[j]) - 15.0 * s * i7 * r[i] * r[j]
                    if i == j:
                        v += 3.0 * s * i5
                    GA[n, i, j, c] += K_DIPOLE * v
                    if not curvature:
                        continue
                    for k in range(2):
                        w = 105.0 * s * i9 * r[i] * r[j] * r[k] - 15.0 * i7 * (
                            m[i] * r[j] * r[k] + m[j] * r[i] * r[k] + m[k] * r[i] * r[j]
                        )
                        if j == k:
                            w += 3.0 * i5 * m[i] - 15.0 * s * i7 * r[i]
                        if i == k:
                            w += 3.0 * i5 * m[j] - 15.0 * s * i7 * r[j]
                        if i == j:
                            w += 3.0 * i5 * m[k] - 15.0 * s * i7 * r[k]
                        HA[n, i, j, k, c] += K_DIPOLE * w
    for n in range(M):
        for c in range(C):
            cur = currents[c]
            for i in range(3):
                B[n, i] += A[n, i, c] * cur
            for i in range(2):
                for j in range(2):
                    G[n, i, j] += GA[n, i, j, c] * cur
                    for k in range(2):
                        H[n, i, j, k] += HA[n, i, j, k, c] * cur
    return True, B, G, H


@njit(cache=True)
def magnets_field(
    points, positions, mframes, radius, half, remanence, gradient_rel, curvature_rel, offsets,
    sym3, curvature,
):  # pragma: no cover - compiled
    """Axially magnetised cylinders' field at ``points`` (M, 3) [m]: (ok, B (M, 3) [T],
    G (M, 3, 3) [T/m], H (M, 3, 3, 3) [T/m^2]), `sources.PermanentMagnets.at` with the
    curvature (``_magnet_kernels.cylinders_field``, then the sum over the magnets in NumPy's
    order, as `_descend_kernels.magnets_link_load` does). ok False where a point is on or
    inside a magnet or a distance is not finite (the source then raises saying where).
    Without ``curvature`` H is zero."""
    _dist, Bm, Gm, Hm = cylinders_field(points, positions, mframes, radius, half, remanence,
                                        gradient_rel, curvature_rel, offsets, curvature, sym3)
    M = points.shape[0]
    if Bm.shape[0] == 0:
        return False, np.zeros((M, 3)), np.zeros((M, 3, 3)), np.zeros((M, 3, 3, 3))
    B = Bm[0].copy()
    G = Gm[0].copy()
    for q in range(1, Bm.shape[0]):
        B += Bm[q]
        G += Gm[q]
    if not curvature:
        return True, B, G, np.zeros((M, 3, 3, 3))
    H = Hm[0].copy()
    for q in range(1, Hm.shape[0]):
        H += Hm[q]
    return True, B, G, H


@njit(cache=True)
def evaluate(
    theta, k, alpha, beta, bend_diag, bend_off, h, e, pos, body, W, kind,
    centers, frames, radii, turns, loop_cols, dip_pos, dip_mom, dip_col, currents,
    positions, mframes, radius, half, remanence, gradient_rel, curvature_rel, offsets, sym3,
    hessian, g, Hd,
):  # pragma: no cover - compiled
    """`chain.Chain.evaluate` of a sourced chain (`fieldload._SourcedChain`): fills g (N,)
    [N m] with dU/dtheta and Hd (N, N) [N m/rad] with the dense Hessian in theta; returns
    (ok, U [J], the largest |B| at the magnetic links [T]). ``alpha, beta`` the gravity
    loads (`Chain.loads(mu, 0)`), ``e`` the insertion direction; ``kind`` the source:
    COILS (``centers`` ... ``currents`` as `coils_field`) or CYLINDERS (``positions`` ...
    ``sym3`` as `magnets_field`), the other's arguments unread; the rest as
    `_fieldload_kernels.planar_load`. Without ``hessian`` Hd holds the chain's own
    (tridiagonal) Hessian only and the field's curvature is not computed."""
    N = theta.shape[0]
    # the chain's own energy and gradient: the uniform-field kernel's, the same arithmetic
    U = energy_gradient(theta, k, alpha, beta, g)
    d = np.empty((N, 2))
    p = np.zeros((N + 1, 2))
    for j in range(N):
        c = math.cos(theta[j])
        s = math.sin(theta[j])
        for i in range(N):
            Hd[j, i] = 0.0
        Hd[j, j] = alpha[j] * c + beta[j] * s + bend_diag[j]
        d[j, 0] = c * e[0] - s * e[1]
        d[j, 1] = s * e[0] + c * e[1]
        p[j + 1, 0] = p[j, 0] + h[j] * d[j, 0]
        p[j + 1, 1] = p[j, 1] + h[j] * d[j, 1]
    for j in range(N - 1):
        Hd[j, j + 1] = bend_off[j]
        Hd[j + 1, j] = bend_off[j]
    if pos.shape[0] == 0:
        return True, U, 0.0
    m, centre = planar_moments_centres(theta, d, p, h, pos, body)
    if kind == COILS:
        ok, B, G, H = coils_field(centre, centers, frames, radii, turns, loop_cols, dip_pos,
                                  dip_mom, dip_col, currents, hessian)
    else:
        ok, B, G, H = magnets_field(centre, positions, mframes, radius, half, remanence,
                                    gradient_rel, curvature_rel, offsets, sym3, hessian)
    if not ok:
        return False, U, 0.0
    Ul, gl, Hl = planar_load(m, d, pos, W, B, G, H, hessian)
    U += Ul
    for j in range(N):
        g[j] += gl[j]
        if hessian:
            for i in range(N):
                Hd[j, i] += Hl[j, i]
    b_max = 0.0
    for j in range(B.shape[0]):
        b = math.sqrt(B[j, 0] * B[j, 0] + B[j, 1] * B[j, 1] + B[j, 2] * B[j, 2])
        if not b <= b_max:  # NaN too, as NumPy's max gives it
            b_max = b
    return True, U, b_max


@njit(cache=True)
def _cholesky_solve(H, rhs, shift, L, y, x):  # pragma: no cover - compiled
    """x = (H + shift I)^-1 rhs by Cholesky (L the work factor); False where H + shift I is
    not numerically positive definite (a pivot <= 0 or NaN, as LAPACK's potrf reports)."""
    n = H.shape[0]
    for j in range(n):
        s = H[j, j] + shift
        for q in range(j):
            s -= L[j, q] * L[j, q]
        if not s > 0.0:
            return False
        dj = math.sqrt(s)
        L[j, j] = dj
        for i in range(j + 1, n):
            t = H[i, j]
            for q in range(j):
                t -= L[i, q] * L[j, q]
            L[i, j] = t / dj
    for i in range(n):
        s = rhs[i]
        for q in range(i):
            s -= L[i, q] * y[q]
        y[i] = s / L[i, i]
    for i in range(n - 1, -1, -1):
        s = y[i]
        for q in range(i + 1, n):
            s -= L[q, i] * x[q]
        x[i] = s / L[i, i]
    return True



@njit(cache=True)
def sourced_newton(
    theta0, k, alpha, beta, bend_diag, bend_off, h, e, pos, body, W, kind,
    centers, frames, radii, turns, loop_cols, dip_pos, dip_mom, dip_col, currents,
    positions, mframes, radius, half, remanence, gradient_rel, curvature_rel, offsets, sym3,
    gradient_tol, torque_base, mag_per_t, scale, max_newton, max_step, step_tol,
):  # pragma: no cover - compiled
    """`chain.minimize`'s NumPy iteration on a chain in a source's field (module docstring;
    the source's arguments as `evaluate`).

    The convergence tolerance is ``gradient_tol * (torque_base + mag_per_t * |B|max)``,
    |B|max the largest field at the magnetic links at theta0 (`chain.torque_scale` with
    `fieldload.planar_equilibrium`'s field scale: torque_base = k_ref + the gravity scale,
    mag_per_t = sum_j f_j |mu_s(j)|); ``scale`` the mean joint stiffness. Returns (theta,
    the Hessian's diagonal without the field (the NumPy path's ``Tridiagonal.diag``), the
    dense Hessian (N, N), the packed outcome (OUT_*))."""
    N = theta0.shape[0]
    theta = theta0.copy()
    g = np.empty(N)
    g_try = np.empty(N)
    Hd = np.empty((N, N))
    H_try = np.empty((N, N))
    p = np.empty(N)
    mg = np.empty(N)
    th_try = np.empty(N)
    L = np.empty((N, N))
    y = np.empty(N)
    out = np.zeros(8)
    # the Hessian at every evaluation, as a runtime bool: the literal True would make
    # evaluate and the field passes under it a second compiled specialisation besides the
    # ramp predictor's (hessian=False) one, doubling their compile time
    full = N >= 0
    ok, U, b_scale = evaluate(theta, k, alpha, beta, bend_diag, bend_off, h, e, pos, body, W,
                              kind, centers, frames, radii, turns, loop_cols, dip_pos,
                              dip_mom, dip_col, currents, positions, mframes, radius, half,
                              remanence, gradient_rel, curvature_rel, offsets, sym3, full, g,
                              Hd)
    out[OUT_BSCALE] = b_scale
    if not ok:
        return theta, np.zeros(N), Hd, out
    tol = gradient_tol * (torque_base + mag_per_t * b_scale)
    converged = False
    pd = False
    saddle = False
    it = 0
    for it in range(1, max_newton + 1):  # noqa: B007  (it is reported)
        gn = joint_torque_norm(g)
        if not (math.isfinite(gn) and math.isfinite(U)):
            break
        for j in range(N):
            mg[j] = -g[j]
        pd = _cholesky_solve(Hd, mg, 0.0, L, y, p)
        if pd and gn <= tol:
            converged = True
            break
        if not pd:
            w, V = np.linalg.eigh(Hd)
            lam = w[0]
            if not _cholesky_solve(Hd, mg, -lam + 1e-3 * scale, L, y, p):
                for j in range(N):
                    p[j] = -g[j] / scale
            if gn <= 1e3 * tol:
                saddle = True
                gv = 0.0
                vmax = 0.0
                for j in range(N):
                    gv += g[j] * V[j, 0]
                    vmax = max(vmax, abs(V[j, 0]))
                sgn = 0.1 if gv <= 0.0 else -0.1
                for j in range(N):
                    p[j] = p[j] + sgn * V[j, 0] / vmax
        pn = 0.0
        for j in range(N):
            a = abs(p[j])
            if a != a:
                pn = a
                break
            pn = max(pn, a)
        if not math.isfinite(pn):
            break
        if pn > max_step:
            for j in range(N):
                p[j] *= max_step / pn
            pn = max_step
        tried_full = False
        U_try = U
        if pd and pn < 1e-4:
            # inside Newton's quadratic region energy differences drown in round-off: take
            # the full step when it lowers the torques (the honest convergence measure)
            for j in range(N):
                th_try[j] = theta[j] + p[j]
            ok, U_try, _b = evaluate(th_try, k, alpha, beta, bend_diag, bend_off, h, e, pos,
                                     body, W, kind, centers, frames, radii, turns,
                                     loop_cols, dip_pos, dip_mom, dip_col, currents,
                                     positions, mframes, radius, half, remanence,
                                     gradient_rel, curvature_rel, offsets, sym3, full, g_try,
                                     H_try)
            if not ok:
                return theta, np.zeros(N), Hd, out
            if joint_torque_norm(g_try) < gn:
                theta[:] = th_try
                g[:] = g_try
                Hd[:, :] = H_try
                U = U_try
                continue
            tried_full = True  # the line search's first trial is this very point
        slope = 0.0
        for j in range(N):
            slope += g[j] * p[j]
        step = 1.0
        accepted = False
        for _ls in range(40):
            if not (tried_full and step == 1.0):
                for j in range(N):
                    th_try[j] = theta[j] + step * p[j]
                ok, U_try, _b = evaluate(th_try, k, alpha, beta, bend_diag, bend_off, h, e,
                                         pos, body, W, kind, centers, frames, radii, turns,
                                         loop_cols, dip_pos, dip_mom, dip_col, currents,
                                         positions, mframes, radius, half, remanence,
                                         gradient_rel, curvature_rel, offsets, sym3, full,
                                         g_try, H_try)
                if not ok:
                    return theta, np.zeros(N), Hd, out
            # Armijo, or (near the floor of double precision) no increase beyond round-off
            if U_try <= U + 1e-4 * step * min(slope, 0.0) or (
                gn <= 1e3 * tol and U_try <= U + 1e-13 * (abs(U) + scale)
            ):
                accepted = True
                break
            step *= 0.5
        if not accepted:
            break  # no decrease possible at double precision
        theta[:] = th_try
        g[:] = g_try
        Hd[:, :] = H_try
        U = U_try
        if pd and pn * step <= step_tol:
            for j in range(N):
                mg[j] = -g[j]
            pd = _cholesky_solve(Hd, mg, 0.0, L, y, p)
            converged = pd
            break
    gn = joint_torque_norm(g)
    if not converged:
        for j in range(N):
            mg[j] = -g[j]
        pd = _cholesky_solve(Hd, mg, 0.0, L, y, p)
        converged = pd and gn <= 1e3 * tol
    hd = np.empty(N)
    for j in range(N):
        hd[j] = alpha[j] * math.cos(theta[j]) + beta[j] * math.sin(theta[j]) + bend_diag[j]
    out[OUT_U] = U
    out[OUT_GN] = gn
    out[OUT_CONV] = 1.0 if converged else 0.0
    out[OUT_PD] = 1.0 if pd else 0.0
    out[OUT_IT] = it
    out[OUT_SADDLE] = 1.0 if saddle else 0.0
    out[OUT_OK] = 1.0
    return theta, hd, Hd, out
