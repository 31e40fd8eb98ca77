"""The exact curvature of the planar reached-shape error: the term Gauss-Newton drops.

Step k's residual r_k(x) = (c(theta_k(x)) - c*) / norm is the centre error of its
equilibrium theta_k(x), defined by g(theta, x) = dU/dtheta = 0 (scaled x: mu / C, B_k /
B_max). The Hessian of f_k = 0.5 ||r_k||^2 in x is, with the adjoint
lambda = H^-1 (dr/dtheta)^T r_k (H = dg/dtheta, the equilibrium's Hessian) and
Z = [dtheta/dx; I],

    nabla^2 f_k = J_k^T J_k + S_k,
    S_k = Z^T [ sum_i r_i nabla^2_theta r_i (theta block)  -  nabla^2_(theta, x) (lambda^T g) ] Z.

On the planar chain every piece is a closed form (the angles theta are absolute):

* kinematics: c_j = sum_i w_ji h_i d(theta_i), d'' = -d, so sum_i r_i nabla^2 r_i is
  diagonal, -h_i d_i . (sum_j w_ji r_j) / norm;
* the springs are quadratic in theta: no third derivative. The load energy of link j is
  -(alpha_j cos theta_j + beta_j sin theta_j), whose third derivative is -G_j
  (G_j = alpha_j sin - beta_j cos, its torque): lambda_j G_j on the theta diagonal;
* mixed: d^2 g_j / dtheta_j dx = dh_j / dx (h_j the load curvature, at fixed theta);
* design block: G_j = b_j^T M_j B with M_j = [[s, -c], [c, s]] is bilinear in
  (b_j = f_j mu_seg(j), B_k): -lambda_j f_j M_j on the (mu_seg(j), B_k) block.

The SCP model sees a free moment's step along the circle |mu_s| = 1 only
(``subproblem.tangential``) and projects every trial back onto it. Along the circle,
mu_s(a) = cos a u_s + sin a t_s, so d^2 f / da^2 = t_s^T nabla^2 f t_s - (nabla_mu_s f . u_s):
the circle's own curvature, added per step in ``curvature_rows``.

``curvature_rows`` turns each step's model into least-squares rows that touch the moments
and B_k only, so ``block_qr`` keeps its structure and the compiled subproblem is unchanged:

* ``MODE = "clip"``: the step's exact Hessian H_k clipped to PSD (eigenvalues at least
  EIGENVALUE_FLOOR of the largest) as rows [M_k | t_k], ||t_k + M_k d||^2 = const +
  2 r_k^T J_k d + d^T H_k,+ d;
* ``MODE = "gn+s+"``: Gauss-Newton's own rows and, appended with zero residual, L^T with
  L L^T the PSD part of H_k - J_k^T J_k (never less curvature than Gauss-Newton).

Neither is used by default (``fullspace.EXACT_CURVATURE``): measured on benchmarks/engine.py
they cost more CPU than Gauss-Newton and moved designs both ways (docs/solver.md).
"""

from __future__ import annotations

import numpy as np

from .chain import Chain, Equilibrium
from .model import FloatArray
from .subproblem import tangential

# the smallest eigenvalue a step's clipped Hessian keeps, relative to its largest: a
# direction of negative curvature becomes (nearly) linear, and its residual entry
# g_v / sqrt(floor) stays within a few orders of the merit
EIGENVALUE_FLOOR = 1e-6
# "clip": each step's exact Hessian clipped to PSD; "gn+s+": Gauss-Newton plus the PSD part
# of the dropped term (never less curvature than Gauss-Newton)
MODE = "clip"


def planar_step_curvature(
    chain: Chain,
    eq: Equilibrium,
    mu: FloatArray,
    B: FloatArray,
    r: FloatArray,
    dth: FloatArray,
    dc_dth: FloatArray,
    dh_x: FloatArray,
    norm: float,
    C: float,
    max_field: float,
    k: int,
) -> FloatArray | None:
    """S_k (p, p) in scaled x (module docstring), or None where the adjoint solve fails.

    mu (n, 2) [A m^2], B (2,) [T] the design of step k; r (2N,) the step's scaled residual;
    dth (N, p) the scaled sensitivity dtheta/dx; dc_dth (2N, N) [m/rad] the centres'
    Jacobian; dh_x (N, p) the partial derivative of the load curvature h (at fixed theta)
    in scaled x [N m]; norm [m] the residual's scale; C [A m^2], max_field [T] the scales.
    """
    N = chain.n_links
    n = len(mu)
    p = 4 * n
    theta = eq.theta
    q = dc_dth.T @ r / norm  # d f / d theta
    lam = eq.hessian.solve(q)
    if lam is None or not np.all(np.isfinite(lam)):
        return None
    d, _ = chain.kinematics(theta)
    rj = r.reshape(N, 2)
    # sum_j w_ji r_j (w_ji = 1 for j > i, 1/2 for j = i): the links beyond i, half of its own
    weighted = np.cumsum(rj[::-1], axis=0)[::-1] - 0.5 * rj
    alpha, beta = chain.loads(mu, B)
    c, s = np.cos(theta), np.sin(theta)
    G = alpha * s - beta * c
    diag = -chain.h * np.einsum("ia,ia->i", d, weighted) / norm + lam * G
    A_tx = -lam[:, None] * dh_x  # (N, p)
    # d^2 G_j / d b_j d B = M_j = [[s, -c], [c, s]], summed per segment with lambda_j f_j
    M = np.stack([np.stack([s, -c], -1), np.stack([c, s], -1)], 1)  # (N, 2, 2)
    blocks = np.zeros((n, 2, 2))
    np.add.at(blocks, chain.segment, (lam * chain.fraction * (C * max_field))[:, None, None] * M)
    A_xx = np.zeros((p, p))
    c0 = 2 * n + 2 * k
    A_xx[: 2 * n, c0 : c0 + 2] = -blocks.reshape(2 * n, 2)
    A_xx = A_xx + A_xx.T
    cross = dth.T @ A_tx
    return dth.T @ (diag[:, None] * dth) + cross + cross.T + A_xx


def _step_basis(
    mu: FloatArray, free_mu: FloatArray, k: int, active: FloatArray
) -> FloatArray:
    """(p, m) orthonormal columns: each active moment's tangent (both axes of a fixed one)
    and B_k's two axes."""
    n = len(mu)
    p = 4 * n
    cols = []
    for s in range(n):
        if not active[s]:
            continue
        if free_mu[s] > 0:
            u = mu[s] / max(float(np.linalg.norm(mu[s])), 1e-12)
            e = np.zeros(p)
            e[2 * s : 2 * s + 2] = (-u[1], u[0])
            cols.append(e)
        else:
            for a in range(2):
                e = np.zeros(p)
                e[2 * s + a] = 1.0
                cols.append(e)
    for a in range(2):
        e = np.zeros(p)
        e[2 * n + 2 * k + a] = 1.0
        cols.append(e)
    return np.stack(cols, axis=1)


def step_hessian(
    Jk: FloatArray, rk: FloatArray, Sk: FloatArray, mu: FloatArray, free_mu: FloatArray, k: int
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(E (p, m), Hred (m, m), gred (m,)): step k's exact Hessian and gradient of
    0.5 ||r_k||^2 in the step's coordinates E (``_step_basis``: along the circles), the
    circle's own curvature included."""
    n = len(mu)
    grad = Jk.T @ rk  # (p,) in the plain coordinates
    used = np.any(Jk[:, : 2 * n] != 0.0, axis=0) | np.any(Sk[:, : 2 * n] != 0.0, axis=0)
    active = used.reshape(n, 2).any(axis=1)
    E = _step_basis(mu, free_mu, k, active)
    JE = Jk @ E
    H = JE.T @ JE + E.T @ Sk @ E
    i = 0
    for s in range(n):
        if not active[s]:
            continue
        if free_mu[s] > 0:
            u = mu[s] / max(float(np.linalg.norm(mu[s])), 1e-12)
            H[i, i] -= float(grad[2 * s : 2 * s + 2] @ u)
            i += 1
        else:
            i += 2
    return E, 0.5 * (H + H.T), E.T @ grad


def curvature_rows(
    J: FloatArray,
    r: FloatArray,
    bounds: FloatArray,
    S: list[FloatArray],
    mu: FloatArray,
    free_mu: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(J', r', bounds'): per step, rows whose least-squares model is the step's exact
    quadratic model along the circles, its Hessian clipped to PSD (module docstring).

    J (m, p), r (m,) the scaled residual's Jacobian and value (rows of step k:
    bounds[k]:bounds[k+1]); S per step (p, p) from ``planar_step_curvature``; mu (n, 2) the
    scaled moments. ||r' + J' d||^2 = ||r + J d||^2 + d^T (H_+ - J^T J) d + const for d
    along the circles (the moments' tangents)."""
    n = len(mu)
    rows_J, rows_r, sizes = [], [], []
    Jt = tangential(J, mu, free_mu) if MODE == "gn+s+" else J
    for k in range(n):
        a, b = int(bounds[k]), int(bounds[k + 1])
        E, H, g = step_hessian(J[a:b], r[a:b], S[k], mu, free_mu, k)
        if MODE == "gn+s+":
            # Gauss-Newton's own rows, and the PSD part of the rest as rows of zero residual
            JE = J[a:b] @ E
            w, V = np.linalg.eigh(H - JE.T @ JE)
            keep = w > 0.0
            rows_J.append(Jt[a:b])
            rows_r.append(r[a:b])
            rows_J.append((np.sqrt(w[keep])[:, None] * V[:, keep].T) @ E.T)
            rows_r.append(np.zeros(int(keep.sum())))
            sizes.append(b - a + int(keep.sum()))
            continue
        w, V = np.linalg.eigh(H)
        top = max(float(w[-1]), 1e-300)
        w = np.maximum(w, EIGENVALUE_FLOOR * top)
        root = np.sqrt(w)
        rows_J.append((root[:, None] * V.T) @ E.T)
        rows_r.append((V.T @ g) / root)
        sizes.append(len(w))
    new_bounds = np.concatenate([[0], np.cumsum(sizes)]).astype(bounds.dtype)
    return np.vstack(rows_J), np.concatenate(rows_r), new_bounds


__all__ = ["EIGENVALUE_FLOOR", "curvature_rows", "planar_step_curvature", "step_hessian"]
