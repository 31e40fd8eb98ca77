"""The full-space rival of issue 16: one NLP over the design *and* every step's shape, IPOPT.

CasADi (exact first and second derivatives), on the problem's own chain (any
``links_per_segment`` and stiffness rule, built from ``solvers.chain.Chain`` so the physics
is the library's):

    variables    a_s (n)          magnetisation angles from the distal axis [rad], a_1 = 0
                                  (the rotation gauge), mu_s = C R(a_s) e_ins (|mu_s| = C)
                 b_k (n, 2)       fields [mT]
                 q^(k) (k L)      every step's joint angles [rad], |q| <= 90 degrees
                 L_k (k L, k L)   lower triangular, diag(L_k) >= 0, one per step
    constraints  (dU/dq)(q^(k); mu, B(k)) / k_joint = 0         equilibrium of every step
                 |b_k|^2 <= (B_max in mT)^2
                 K^-1/2 H_q(q^(k)) K^-1/2 - 0.1 I = L_k L_k^T    stability margin 0.1 per step
                 (lower triangle; K = diag of the joint springs: the library's margin)
    objective    sum_k sum_j |c_j(q^(k)) - c_j^d|^2 [mm^2] + 1e-4 sum_k |b_k|^2 [mT^2]

IPOPT at its default tolerance. The start: axial magnets (or a given magnetisation), their
least-squares fields and the desired shapes, L_k the Cholesky factor of the start's margin
matrix with its eigenvalues clipped at 1e-3 (a stable start where the shape is unstable).
A solution is judged like every other design: by the forward insertion of (mu, B).

``stability="banded"`` writes the same margin in the absolute angles theta = T q:
``H_q - 0.1 K >= 0`` iff ``T^-T (H_q - 0.1 K) T^-1 = 0.9 D^T K D + diag(h) >= 0``, a
tridiagonal matrix whose Cholesky factor is lower bidiagonal (2N - 1 entries per step
instead of N (N + 1) / 2). Same feasible set, a sparser NLP: the rival at its strongest.
"""

from __future__ import annotations

import math
import os
import time

import numpy as np

from solvers.chain import Chain
from solvers.design import least_squares_fields
from solvers.problem import DesignProblem
from solvers.residuals import Context

MARGIN = 0.1  # [-] the stability margin the rival demands of every step
REGULARISER = 1e-4  # [1/mT^2 in mm^2] on |B|^2


class FullSpaceIpopt:
    """The NLP above for one problem, built once; ``solve(mu0)`` from a start magnetisation."""

    def __init__(self, problem: DesignProblem, ca, stability: str = "dense") -> None:
        if stability not in ("dense", "banded"):
            raise ValueError(f"stability must be 'dense' or 'banded', got {stability!r}")
        self.problem = problem
        self.banded = stability == "banded"
        t, env = problem.tentacle, problem.environment
        n, L = t.n_segments, t.links_per_segment
        self.n, self.L = n, L
        self.C = t.moment_magnitude
        self.ctx = Context(tentacle=t, environment=env, desired=problem.desired, obstacles=(),
                           max_field=problem.max_field, stability_rank=1)
        e = env.e_ins
        self.base = math.atan2(e[1], e[0])
        a_free = ca.SX.sym("a", n - 1)
        a = ca.vertcat(0.0, a_free)
        b = ca.SX.sym("b", 2 * n)  # mT
        mu_x = self.C * ca.cos(self.base + a)
        mu_y = self.C * ca.sin(self.base + a)
        qs, Ls, g_eq, g_stab, f = [], [], [], [], 0
        self.chains = [Chain.at_step(t, env, k) for k in range(1, n + 1)]
        for k, chain in enumerate(self.chains):
            N = chain.n_links
            q = ca.SX.sym(f"q{k}", N)
            if self.banded:
                bi = list(range(N)) + list(range(1, N))
                bj = list(range(N)) + list(range(N - 1))
                Lk = ca.SX.sym(f"L{k}", ca.Sparsity.triplet(N, N, bi, bj))
            else:
                Lk = ca.SX.sym(f"L{k}", ca.Sparsity.lower(N))
            qs.append(q)
            Ls.append(Lk)
            Bx, By = 1e-3 * b[2 * k], 1e-3 * b[2 * k + 1]
            seg = chain.segment
            fr = chain.fraction
            mx = ca.vertcat(*[fr[j] * mu_x[int(seg[j])] for j in range(N)])
            my = ca.vertcat(*[fr[j] * mu_y[int(seg[j])] for j in range(N)])
            alpha = mx * Bx + my * By + chain.lever * float(e @ env.g)
            beta = mx * By - my * Bx + chain.lever * float(e[0] * env.g[1] - e[1] * env.g[0])
            theta = ca.cumsum(q)
            c, s = ca.cos(theta), ca.sin(theta)
            kq = chain.stiffness * q
            # dU/dtheta_j = k_j q_j - k_{j+1} q_{j+1} + alpha_j sin - beta_j cos
            nxt = ca.vertcat(kq[1:N], 0.0) if N > 1 else ca.SX.zeros(1)
            dU_dth = kq - nxt + alpha * s - beta * c
            torque = ca.cumsum(dU_dth[::-1])[::-1]  # dU/dq_i = sum_{j >= i} dU/dtheta_j
            g_eq.append(torque / chain.stiffness)
            # H_q[a, b] = k_a delta_ab + sum_{j >= max(a, b)} h_j,  h = alpha cos + beta sin
            h = alpha * c + beta * s
            sh = ca.cumsum(h[::-1])[::-1]
            r = 1.0 / np.sqrt(chain.stiffness)
            LLt = ca.mtimes(Lk, Lk.T)
            rows = []
            if self.banded:
                # the same condition in theta = T q: H_q - 0.1 K >= 0 iff
                # H_theta - 0.1 D^T K D = 0.9 D^T K D + diag(h) >= 0 (tridiagonal), whose
                # Cholesky factor is lower bidiagonal; scaled by k_ref
                kk = np.append(chain.stiffness, 0.0)
                for i in range(N):
                    m_ii = ((1.0 - MARGIN) * (kk[i] + kk[i + 1]) + h[i]) / chain.k_ref
                    rows.append(m_ii - LLt[i, i])
                for i in range(1, N):
                    rows.append(-(1.0 - MARGIN) * kk[i] / chain.k_ref - LLt[i, i - 1])
            else:
                for i in range(N):
                    for j in range(i + 1):
                        m_ij = sh[i] * (r[i] * r[j]) + (1.0 - MARGIN if i == j else 0.0)
                        rows.append(m_ij - LLt[i, j])
            g_stab.append(ca.vertcat(*rows))
            dx = e[0] * c - e[1] * s
            dy = e[0] * s + e[1] * c
            hh = chain.h
            px = ca.cumsum(hh * dx)
            py = ca.cumsum(hh * dy)
            cx = px - 0.5 * hh * dx
            cy = py - 0.5 * hh * dy
            d = problem.desired.points[: N + 1]
            dc = 0.5 * (d[:-1] + d[1:])
            f = f + 1e6 * (ca.sumsqr(cx - dc[:, 0]) + ca.sumsqr(cy - dc[:, 1]))
        f = f + REGULARISER * ca.sumsqr(b)
        g_field = ca.vertcat(*[b[2 * k] ** 2 + b[2 * k + 1] ** 2 for k in range(n)])
        # the symbolic entries of each L_k, in its sparsity's (column-major lower) order
        x = ca.vertcat(a_free, b, *qs, *[Lk.nz[:] for Lk in Ls])
        g = ca.vertcat(*g_eq, g_field, *g_stab)
        self.sizes = {"q": [qq.shape[0] for qq in qs], "L": [Lk.nnz() for Lk in Ls]}
        self.n_eq = sum(self.sizes["q"])
        self.n_stab = sum(self.sizes["L"])
        self.L_sparsity = [Lk.sparsity() for Lk in Ls]
        opts = {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes"}
        if os.environ.get("FULLSPACE_IPOPT_VERBOSE"):  # IPOPT's log and timing statistics
            opts.update({"ipopt.print_level": 5, "ipopt.print_timing_statistics": "yes"})
        self.solver = ca.nlpsol("fullspace", "ipopt", {"x": x, "f": f, "g": g}, opts)
        self.ca = ca
        self.nx = x.shape[0]

    def _bounds(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        n = self.n
        lbx = np.full(self.nx, -np.inf)
        ubx = np.full(self.nx, np.inf)
        i = (n - 1) + 2 * n
        nq = self.n_eq
        lbx[i : i + nq], ubx[i : i + nq] = -math.pi / 2, math.pi / 2
        j = i + nq
        for sp in self.L_sparsity:
            rows = np.array(sp.row())
            cols = np.array(sp.get_col())
            diag = np.flatnonzero(rows == cols)
            lbx[j + diag] = 0.0
            j += sp.nnz()
        Bm = self.problem.max_field * 1e3
        lbg = np.concatenate([np.zeros(nq), np.full(n, -np.inf), np.zeros(self.n_stab)])
        ubg = np.concatenate([np.zeros(nq), np.full(n, Bm**2), np.zeros(self.n_stab)])
        return lbx, ubx, lbg, ubg

    def start(self, mu0: np.ndarray) -> np.ndarray:
        """x0: angles of mu0, its least-squares fields [mT], the desired shapes, the
        Cholesky factors of the start's margin matrices (eigenvalues clipped at 1e-3)."""
        n, L = self.n, self.L
        e = self.problem.environment.e_ins
        ang = np.arctan2(e[0] * mu0[:, 1] - e[1] * mu0[:, 0], mu0 @ e)
        q_d = [self.problem.desired.at_step(k, L) for k in range(1, n + 1)]
        B0 = least_squares_fields(self.ctx, mu0, q_d)
        parts = [ang[1:] - ang[0], (B0 * 1e3).ravel()]
        parts += q_d
        # rotate mu0 into the gauge (a_1 = 0) together with the fields
        rot = -ang[0]
        cr, sr = math.cos(rot), math.sin(rot)
        B0g = B0 @ np.array([[cr, sr], [-sr, cr]])
        parts[1] = (B0g * 1e3).ravel()
        mu_g = self.C * np.stack([np.cos(self.base + ang - ang[0]),
                                  np.sin(self.base + ang - ang[0])], 1)
        for k, chain in enumerate(self.chains):
            theta = np.cumsum(q_d[k])
            alpha, beta = chain.loads(mu_g, B0g[k])
            h = chain.load_curvature(theta, alpha, beta)
            sh = np.cumsum(h[::-1])[::-1]
            N = chain.n_links
            idx = np.arange(N)
            if self.banded:
                kk = np.append(chain.stiffness, 0.0)
                M = np.diag(((1.0 - MARGIN) * (kk[:-1] + kk[1:]) + h) / chain.k_ref)
                off = -(1.0 - MARGIN) * kk[1:N] / chain.k_ref
                M[idx[1:], idx[:-1]] = off
                M[idx[:-1], idx[1:]] = off
                # a shift keeps it tridiagonal (its factor bidiagonal) where it is not PD
                M += max(0.0, 1e-3 - float(np.linalg.eigvalsh(M)[0])) * np.eye(N)
                Lf = np.linalg.cholesky(M)
            else:
                Hq = sh[np.maximum.outer(idx, idx)] + np.diag(chain.stiffness)
                r = 1.0 / np.sqrt(chain.stiffness)
                M = Hq * r[:, None] * r[None, :] - MARGIN * np.eye(N)
                w, V = np.linalg.eigh(M)
                Lf = np.linalg.cholesky((V * np.maximum(w, 1e-3)) @ V.T)
            sp = self.L_sparsity[k]
            parts.append(Lf[np.array(sp.row()), np.array(sp.get_col())])
        return np.concatenate(parts)

    def solve(self, mu0: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, str]:
        """From start magnetisation mu0 (n, 2) [A m^2]: (solver time [s], mu (n, 2) [A m^2],
        B (n, 2) [T], IPOPT's return status). The time is the solver call alone."""
        x0 = self.start(mu0)
        lbx, ubx, lbg, ubg = self._bounds()
        t0 = time.perf_counter()
        sol = self.solver(x0=x0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        elapsed = time.perf_counter() - t0
        stats = self.solver.stats()
        status = str(stats.get("return_status", "?"))
        self.iterations = int(stats.get("iter_count", -1))
        x = np.asarray(sol["x"]).ravel()
        n = self.n
        # the NLP's own shape error (RMS over all steps' link centres) [m], to compare with
        # what the forward insertion reaches
        reg = REGULARISER * float(np.sum(x[n - 1 : n - 1 + 2 * n] ** 2))
        n_centres = sum(self.sizes["q"])
        self.nlp_rms = math.sqrt(max(float(sol["f"]) - reg, 0.0) / n_centres) * 1e-3
        ang = np.concatenate([[0.0], x[: n - 1]])
        mu = self.C * np.stack([np.cos(self.base + ang), np.sin(self.base + ang)], 1)
        B = x[n - 1 : n - 1 + 2 * n].reshape(n, 2) * 1e-3
        # the field bound holds to IPOPT's tolerance: onto the disk, as every peer's result
        scale = np.maximum(1.0, np.linalg.norm(B, axis=1) / self.problem.max_field)
        return elapsed, mu, B / scale[:, None], status
