"""Compiled kernels of the planar reached-shape iteration (issue 16, stop 23).

A planar reached-shape SCP iteration linearises every step's reached equilibrium and, for
each trial, follows every step's equilibrium to the trial design (tangent + Newton). The
arithmetic is tiny (a few links per step, 4n design columns), so interpreted NumPy spends
most of it in call overhead. These kernels do the documented NumPy expressions of
``residuals.ReachedShapeResidual.linearize`` (planar branch: one call for all steps) and
of ``fullspace.FullSpaceResidual._follow_pieces`` / ``_tracked_evaluation`` (one call per
piece for all steps), on the steps' chains packed end to end (``PackedChains``); and the
small per-iterate pieces around them: the soft modes' batches (``residuals.soft_modes``),
``lmi_data``'s mode rows, the centres' Jacobian weights and the planar
``subproblem.tangential``.

Conventions are chain.py's and residuals.py's: theta absolute angles, position-indexed per
step; the scaled design x = (mu / C, B / B_max) with the moments first, (x, y) in turn; the
packed arrays hold step k's N_k links at rows ``off[k]:off[k+1]`` (the bending matrix's
off-diagonal of step k at ``off[k]:off[k+1]-1``). The sums the NumPy code hands to BLAS
stay with BLAS, called per step as that code calls it (the loads' b . B:
``PackedChains.moment_field``; the tangent step, the centres' Jacobian and ``lmi_data``'s
products: the callers), because a compiled loop sums in another order and the SCP's crawl
along a flat valley turned such last-bit differences into up to 5e-6 mm of design. The one
sum taken here in loop order is the Newton tolerance's weighted sum of the moments' norms
(a BLAS dot in ``chain.torque_scale``): it decides only whether a torque is below the
tolerance, never an iterate. So the numbers are the NumPy code's to the bit on this machine
(the tests, tests/unit/test_linearize_kernels.py, ask 1e-12: libm's and BLAS's rounding may
differ elsewhere).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ._kernels import newton, pencil_min, solve_tridiagonal

# columns of ``follow``'s per-step statistics
(ST_OK, ST_U, ST_GN, ST_CONV, ST_PD, ST_IT, ST_SADDLE, ST_MARGIN) = range(8)
STATS = 8


@njit(cache=True)
def linearize(
    theta, hd, bend_off, off, stable, fraction, segment, h, lever, g_along, g_across,
    ex, ey, mu, B, bB, C, max_field, dth, dh, hcurv, pts, col,
):  # pragma: no cover - compiled
    """Every step's planar reached-shape linearisation at its equilibrium theta.

    Inputs (packed, M = sum N_k rows): theta, hd (the Hessian's diagonal), bend_off, off
    (n+1,), stable (n,) (whether step k has an implicit derivative: margin > 0), the chains'
    fraction, segment, h [m], lever [kg m]; g_along, g_across [m/s^2] the gravity along and
    across e_ins = (ex, ey); mu (n, 2) [A m^2], B (n, 2) [T]; bB (M,) [N m] every link's
    b_j . B_k (``PackedChains.moment_field``); C [A m^2], max_field [T] (the scaling of x).
    Fills (zeroed by the caller): dth (M, 4n) dtheta/dx [rad]; dh (M, 4n) the total derivative
    of the load curvature [N m]; hcurv (M,) the load curvature [N m]; pts (M + n, 2) [m]
    every step's joints; col (M, 2) [m] h_i perp(d_i) (the centres' Jacobian is the caller's
    product of col and dth). Returns (n,) whether each step's Hessian solve succeeded
    (False leaves its dth rows zero).
    """
    n = mu.shape[0]
    p = 4 * n
    out_ok = np.zeros(n, dtype=np.bool_)
    for k in range(n):
        a = off[k]
        N = off[k + 1] - a
        Bx = B[k, 0]
        By = B[k, 1]
        Gv = np.empty(N)
        present = np.zeros(n, dtype=np.bool_)  # the segments outside: their mu columns
        rhs = np.empty((N, 2 * n + 2))
        rhs[:, :] = 0.0
        px = 0.0
        py = 0.0
        pr = a + k  # this step's joints in pts
        pts[pr, 0] = 0.0
        pts[pr, 1] = 0.0
        for j in range(N):
            i = a + j
            t = theta[i]
            c = math.cos(t)
            s = math.sin(t)
            sg = segment[i]
            present[sg] = True
            f = fraction[i]
            b0 = f * mu[sg, 0]
            b1 = f * mu[sg, 1]
            dG_db0 = Bx * s - By * c
            dG_db1 = By * s + Bx * c
            dh_db0 = Bx * c + By * s
            dh_db1 = By * c - Bx * s
            dG_dB0 = b0 * s + b1 * c
            dG_dB1 = b1 * s - b0 * c
            dh_dB0 = b0 * c - b1 * s
            dh_dB1 = b1 * c + b0 * s
            alpha = bB[i] + lever[i] * g_along
            beta = (b0 * By - b1 * Bx) + lever[i] * g_across
            hcurv[i] = alpha * c + beta * s
            Gv[j] = alpha * s - beta * c
            d0 = c * ex - s * ey
            d1 = s * ex + c * ey
            px = px + h[i] * d0
            py = py + h[i] * d1
            pts[pr + j + 1, 0] = px
            pts[pr + j + 1, 1] = py
            col[i, 0] = h[i] * -d1
            col[i, 1] = h[i] * d0
            rhs[j, 2 * sg] = -(f * dG_db0)
            rhs[j, 2 * sg + 1] = -(f * dG_db1)
            rhs[j, 2 * n] = -dG_dB0
            rhs[j, 2 * n + 1] = -dG_dB1
            # the curvature's partial derivatives, scaled columns (dh_x)
            dh[i, 2 * sg] = (f * dh_db0) * C
            dh[i, 2 * sg + 1] = (f * dh_db1) * C
            dh[i, 2 * n + 2 * k] = dh_dB0 * max_field
            dh[i, 2 * n + 2 * k + 1] = dh_dB1 * max_field
        ok = False
        if stable[k]:
            sol = np.empty((N, 2 * n + 2))
            col_in = np.empty(N)
            col_out = np.empty(N)
            wd = np.empty(N)
            wl = np.empty(max(N - 1, 1))
            ok = True
            dsub = hd[a:a + N]
            esub = bend_off[a:a + N - 1]
            for q in range(2 * n + 2):
                if q < 2 * n and not present[q // 2]:
                    # a segment not yet outside: no column (a zero right-hand side)
                    for j in range(N):
                        sol[j, q] = 0.0
                    continue
                for j in range(N):
                    col_in[j] = rhs[j, q]
                if not solve_tridiagonal(dsub, esub, col_in, col_out, wd, wl):
                    ok = False
                    break
                for j in range(N):
                    sol[j, q] = col_out[j]
            if ok:
                for j in range(N):
                    i = a + j
                    for q in range(2 * n):
                        dth[i, q] = sol[j, q] * C
                    dth[i, 2 * n + 2 * k] = sol[j, 2 * n] * max_field
                    dth[i, 2 * n + 2 * k + 1] = sol[j, 2 * n + 1] * max_field
        out_ok[k] = ok
        # dh = dh_x - G dth (dth is zero without a sensitivity)
        for j in range(N):
            i = a + j
            for q in range(p):
                dh[i, q] = dh[i, q] - Gv[j] * dth[i, q]
    return out_ok


@njit(cache=True)
def follow(
    theta, steps, active, off, x, bB, n, C, max_field, fraction, segment, lever, g_along,
    g_across, k_ref, grav_scale, stiffness, bend_diag, bend_off, h, ex, ey, gradient_tol,
    max_newton, max_step, step_tol, corrector_tol, theta_out, hd_out, stats, centres, pts,
):  # pragma: no cover - compiled
    """One piece of every active step's equilibrium followed to the design x: predicted
    theta + steps (packed dtheta/dx . dx / pieces [rad]), corrected by the Newton kernel
    (chain.minimize's loads and tolerance; bB (M,) [N m] every link's b_j . B_k at x,
    ``PackedChains.moment_field``). A corrector that does not converge to a positive
    definite Hessian within ``corrector_tol`` [rad] of its prediction fails the step
    (stats[k, ST_OK] = 0); else theta_out and hd_out (the Hessian's diagonal) get its rows
    (theta may be theta_out itself: a step reads its rows first), stats[k] (ok, U [J], the
    torque norm [N m], converged, positive definite, iterations, left a saddle, the
    stability margin [-]) and the link centres (M, 2) [m] and joints pts (M + n, 2) [m].
    Step k's chain: rows off[k]:off[k+1] of the packed fraction, segment, lever [kg m],
    stiffness [N m/rad], bending matrix (bend_diag, bend_off), h [m]; grav_scale[k] [N m]."""
    mun = np.empty(n)
    for s_ in range(n):
        m0 = C * x[2 * s_]
        m1 = C * x[2 * s_ + 1]
        mun[s_] = math.sqrt(m0 ** 2 + m1 ** 2)
    for k in range(n):
        if not active[k]:
            continue
        a = off[k]
        N = off[k + 1] - a
        pred = np.empty(N)
        alpha = np.empty(N)
        beta = np.empty(N)
        kk = stiffness[a:a + N]
        bd = bend_diag[a:a + N]
        bo = bend_off[a:a + N - 1]
        stats[k, ST_OK] = 0.0
        finite = True
        for i in range(N):
            pred[i] = theta[a + i] + steps[a + i]
            if not math.isfinite(pred[i]):
                finite = False
        if not finite:
            continue
        Bx = max_field * x[2 * n + 2 * k]
        By = max_field * x[2 * n + 2 * k + 1]
        mag = 0.0
        for i in range(N):
            r = a + i
            sg = segment[r]
            b0 = fraction[r] * (C * x[2 * sg])
            b1 = fraction[r] * (C * x[2 * sg + 1])
            alpha[i] = bB[r] + lever[r] * g_along
            beta[i] = (b0 * By - b1 * Bx) + lever[r] * g_across
            mag += fraction[r] * mun[sg]
        mag = mag * math.hypot(Bx, By)
        tol = gradient_tol * (k_ref + grav_scale[k] + mag)
        th, hd, out = newton(pred, kk, bd, bo, alpha, beta, tol, max_newton, max_step,
                             step_tol)
        moved = 0.0
        for i in range(N):
            moved = max(moved, abs(th[i] - pred[i]))
        if not (out[2] > 0.5 and out[3] > 0.5 and moved <= corrector_tol):
            continue
        stats[k, ST_OK] = 1.0
        for q in range(6):
            stats[k, ST_U + q] = out[q]
        stats[k, ST_MARGIN] = pencil_min(hd, bo, bd, bo)
        px = 0.0
        py = 0.0
        pr = a + k
        pts[pr, 0] = 0.0
        pts[pr, 1] = 0.0
        for i in range(N):
            r = a + i
            theta_out[r] = th[i]
            hd_out[r] = hd[i]
            c = math.cos(th[i])
            s = math.sin(th[i])
            d0 = c * ex - s * ey
            d1 = s * ex + c * ey
            half = 0.5 * h[r]
            centres[r, 0] = px + half * d0
            centres[r, 1] = py + half * d1
            px = px + h[r] * d0
            py = py + h[r] * d1
            pts[pr + i + 1, 0] = px
            pts[pr + i + 1, 1] = py


@njit(cache=True)
def tangential(M, mu, free_mu, out):  # pragma: no cover - compiled
    """``subproblem.tangential``'s planar branch into ``out`` (M's shape): every free
    moment's column pair (2s, 2s+1) of M projected on the circle's tangent at mu_s, the
    fixed ones' copied, the field columns copied. The products and the two-term sums of
    the NumPy expression, in its order (the same numbers to the bit)."""
    rows, cols = M.shape
    n = mu.shape[0]
    T = np.empty((n, 2))
    for s in range(n):
        nrm = math.sqrt(mu[s, 0] * mu[s, 0] + mu[s, 1] * mu[s, 1])
        nrm = max(nrm, 1e-12)
        u0 = mu[s, 0] / nrm
        u1 = mu[s, 1] / nrm
        f = 1.0 if free_mu[s] > 0 else 0.0
        T[s, 0] = -u1 * f
        T[s, 1] = u0 * f
    for i in range(rows):
        for s in range(n):
            a = M[i, 2 * s]
            b = M[i, 2 * s + 1]
            if free_mu[s] <= 0:
                out[i, 2 * s] = a
                out[i, 2 * s + 1] = b
            else:
                along = a * T[s, 0] + b * T[s, 1]
                out[i, 2 * s] = along * T[s, 0]
                out[i, 2 * s + 1] = along * T[s, 1]
        for c in range(2 * n, cols):
            out[i, c] = M[i, c]


@njit(cache=True)
def soft_mode_batch(h, k, off, members, P, pad, batch):  # pragma: no cover - compiled
    """``residuals.soft_modes``' batch of one bucket into ``batch`` (len(members), P, P),
    zeroed by the caller: member b = step i's scaled Hessian K^-1/2 (K + T^T diag(h) T)
    K^-1/2, entries (s_max(a,b) + k_a [a = b]) r_a r_b (s the suffix sums of h, r = k^-1/2),
    padded with ``pad`` on the diagonal. h, k packed at rows off[i]:off[i+1]; the same
    sums and products as the NumPy gathers, in their order."""
    for b in range(members.shape[0]):
        i = members[b]
        a = off[i]
        N = off[i + 1] - a
        s = np.empty(N)
        r = np.empty(N)
        acc = 0.0
        for j in range(N - 1, -1, -1):
            acc = h[a + j] if j == N - 1 else acc + h[a + j]
            s[j] = acc
            r[j] = 1.0 / math.sqrt(k[a + j])
        for x in range(N):
            for y in range(N):
                v = s[max(x, y)]
                if x == y:
                    v = v + k[a + x]
                batch[b, x, y] = (v * r[x]) * r[y]
        for j in range(N, P):
            batch[b, j, j] = pad


@njit(cache=True)
def mode_outer(V, outer):  # pragma: no cover - compiled
    """``residuals.lmi_data``'s (W (x) W) rows: W = T V (running sums of V's rows, the
    soft modes in theta) and outer[j, a r + b] = W[j, a] W[j, b]; V (N, r), outer (N, r r)."""
    N, r = V.shape
    W = np.empty(r)
    for a in range(r):
        W[a] = 0.0
    for j in range(N):
        for a in range(r):
            W[a] = V[j, a] if j == 0 else W[a] + V[j, a]
        for a in range(r):
            for b in range(r):
                outer[j, a * r + b] = W[a] * W[b]


@njit(cache=True)
def centre_weights(col, off, dc):  # pragma: no cover - compiled
    """Every step's dc_j/dtheta_i (2N, N) row-major into the flat dc at 2 sum_{l<k} N_l^2:
    rows (j, xy), h_i perp(d_i)_xy for i < j, half of it for i = j, zero beyond (the
    products linearize's NumPy code forms: weights 1, 1/2, 0 times col)."""
    pos = 0
    for k in range(off.shape[0] - 1):
        a = off[k]
        N = off[k + 1] - a
        for j in range(N):
            for xy in range(2):
                for i in range(N):
                    w = 1.0 if i < j else (0.5 if i == j else 0.0)
                    dc[pos] = w * col[a + i, xy]
                    pos += 1


class PackedChains:
    """The planar steps' chains packed end to end for the kernels above (read-only)."""

    def __init__(self, chains: list) -> None:  # list[chain.Chain]
        sizes = [c.n_links for c in chains]
        self.n = len(chains)
        self.off = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        self.M = int(self.off[-1])

        def cat(get) -> np.ndarray:
            return np.ascontiguousarray(np.concatenate([get(c) for c in chains]),
                                        dtype=np.float64)

        self.fraction = cat(lambda c: c.fraction)
        self.segment = np.ascontiguousarray(
            np.concatenate([c.segment for c in chains]), dtype=np.int64)
        self.h = cat(lambda c: c.h)
        self.lever = cat(lambda c: c.lever)
        self.stiffness = cat(lambda c: c.stiffness)
        self.bend_diag = cat(lambda c: c._bend_diag)
        # step k's N_k - 1 off-diagonal entries at off[k]:off[k+1]-1 (the last row unused)
        self.bend_off = cat(lambda c: np.append(c._bend_off, 0.0))
        self.grav_scale = np.array([c._grav_scale for c in chains], dtype=np.float64)
        c0 = chains[0]
        self.g_along, self.g_across = float(c0._g_along), float(c0._g_across)
        self.ex, self.ey = float(c0.e_ins[0]), float(c0.e_ins[1])
        self.k_ref = float(c0.k_ref)
        self.dipole = any(c.dipole_interaction for c in chains)
        self.dc_size = int(sum(2 * N * N for N in sizes))  # centre_weights' buffer

    def moment_field(
        self, mu: np.ndarray, B: np.ndarray, active: np.ndarray | None = None
    ) -> np.ndarray:
        """(M,) [N m] b_j . B_k of every link of every step (of the ``active`` steps, zero
        elsewhere): the loads' bilinear term, by the product ``Chain.loads`` takes (a BLAS
        matrix-vector product per step, whose rounding a compiled loop does not repeat;
        so the kernels' loads are chain.py's to the bit)."""
        b = self.fraction[:, None] * mu[self.segment]
        off = self.off
        if active is None:
            return np.concatenate([b[off[k]:off[k + 1]] @ B[k] for k in range(self.n)])
        out = np.zeros(self.M)
        for k in np.flatnonzero(active):
            out[off[k]:off[k + 1]] = b[off[k]:off[k + 1]] @ B[k]
        return out


@njit(cache=True)
def csr_rows(indptr, indices, data, x, rows, sign, out):  # pragma: no cover - compiled
    """out[i] = sign * (row ``rows[i]`` of the CSR matrix (indptr, indices, data)) . x, for
    the rows a caller gathers (the subproblem's parameter map, ``ParameterMap.apply``).
    Each row summed from 0.0 in stored order, one product at a time: the loop of scipy's
    ``csr_matvec`` (which ``matrix @ x`` runs), so the entries are its to the bit; negation
    is exact."""
    for i in range(rows.size):
        r = rows[i]
        total = 0.0
        for jj in range(indptr[r], indptr[r + 1]):
            total += data[jj] * x[indices[jj]]
        out[i] = sign * total


@njit(cache=True)
def planar_parameters(
    pv, cols, rs, tB, RB, S, tm, Rm, mu, B, free, m0, stacked, gather, outside,
):  # pragma: no cover - compiled
    """The planar subproblem's parameter vector (``subproblem.Subproblem.values`` then
    ``ParameterMap.vector``, without the dictionary): writes into pv (zeroed, its other
    entries the caller's) at ``cols`` = the first entries of (tB, RB, S, tm, Rm, state, c,
    free, M0, A), each parameter column-major as cvxpy stores it. rs the objective's
    1 / sqrt(scale); tB, tm (p2,), RB (n, 3), S (p2, p2), Rm (p2, p2) upper triangular (its
    triangle row by row); mu, B (n, 2) scaled; free (n,); m0 the stacked vec(M0_k); stacked
    the stacked LMI Jacobians, flat, with ``gather`` the stored entries and ``outside`` the
    positions that must be zero. The same products and quotients as the NumPy expressions
    (U = mu / max(|mu|, 1e-12), c = U . mu_rows as u_x m_x + u_y m_y), so the same numbers.
    Returns whether an entry at ``outside`` is nonzero (the caller's guard then judges)."""
    n = mu.shape[0]
    p2 = tB.size
    c0 = cols[0]
    for i in range(p2):
        pv[c0 + i] = tB[i] * rs
    c0 = cols[1]
    for j in range(RB.shape[1]):
        for i in range(n):
            pv[c0 + j * n + i] = RB[i, j] * rs
    c0 = cols[2]
    for j in range(p2):
        for i in range(p2):
            pv[c0 + j * p2 + i] = S[i, j] * rs
    c0 = cols[3]
    for i in range(p2):
        pv[c0 + i] = tm[i] * rs
    c0 = cols[4]
    t = 0
    for i in range(p2):
        for j in range(i, p2):
            pv[c0 + t] = Rm[i, j] * rs
            t += 1
    cs, cc, cf = cols[5], cols[6], cols[7]
    for s in range(n):
        nrm = math.sqrt(mu[s, 0] * mu[s, 0] + mu[s, 1] * mu[s, 1])
        if not (nrm >= 1e-12 or nrm != nrm):  # np.maximum(nrm, 1e-12): NaN stays NaN
            nrm = 1e-12
        ux, uy = mu[s, 0] / nrm, mu[s, 1] / nrm
        if free[s] > 0:
            mx, my = mu[s, 0], mu[s, 1]
        else:
            mx, my = ux, uy
        # state (3n, 2) column-major: rows mu_rows, U, B
        pv[cs + s] = mx
        pv[cs + n + s] = ux
        pv[cs + 2 * n + s] = B[s, 0]
        pv[cs + 3 * n + s] = my
        pv[cs + 4 * n + s] = uy
        pv[cs + 5 * n + s] = B[s, 1]
        pv[cc + s] = ux * mx + uy * my
        pv[cf + s] = free[s]
    c0 = cols[8]
    for i in range(m0.size):
        pv[c0 + i] = m0[i]
    c0 = cols[9]
    for i in range(gather.size):
        pv[c0 + i] = stacked[gather[i]]
    for i in range(outside.size):  # noqa: SIM110 - compiled: a plain loop
        if stacked[outside[i]] != 0.0:
            return True
    return False


@njit(cache=True)
def project_planar(y, n, free, has_free, field_bound):  # pragma: no cover - compiled
    """``scp.project`` in the plane, in place on y (the copy): every free moment with
    |mu_s| > 1e-9 divided by its norm, every field with |B_k| > field_bound scaled by
    field_bound / |B_k| (the same norms, quotients and products as the NumPy code)."""
    for s in range(n):
        a, b = y[2 * s], y[2 * s + 1]
        nrm = math.sqrt(a * a + b * b)
        if nrm > 1e-9 and (not has_free or free[s] > 0):
            y[2 * s] = a / nrm
            y[2 * s + 1] = b / nrm
    o = 2 * n
    for k in range(n):
        a, b = y[o + 2 * k], y[o + 2 * k + 1]
        bn = math.sqrt(a * a + b * b)
        if bn > field_bound:
            f = field_bound / bn
            y[o + 2 * k] = a * f
            y[o + 2 * k + 1] = b * f


__all__ = [
    "STATS", "PackedChains", "centre_weights", "csr_rows", "follow", "linearize",
    "mode_outer", "planar_parameters", "project_planar", "soft_mode_batch", "tangential",
]
