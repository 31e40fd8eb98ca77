"""The paper's objective in 3-D, solved by IPOPT (CasADi, exact derivatives): a rival.

    variables    m_s (n, 3)   magnetisation directions, mu_s = C m_s (body frame)
                 b_k (n, 3)   fields, B(k) = B_max b_k (world frame)
    constraints  |m_s|^2 = 1, |b_k|^2 <= 1
    objective    sum_k |tau^(k)(mu, B(k))|^2 / k_ref^2

``tau^(k)`` (k L, 3) [N m] is the 3-D chain's joint torque residual (``SpatialChain.torques``,
the joint-local torques, zero at an equilibrium) at step k evaluated at the *desired* shape:
the chain's links along the chords of the desired joints, with minimal-twist frames (each
link's frame the previous one turned by the smallest rotation taking the previous chord to
its own; the first from the introducer's identity), as CONTRACT3D's desired shapes are.
At fixed frames tau is affine in B for fixed mu and bilinear in (mu, B): ``tau = c + sum
M[s, a, b] mu_sa B_b``; c and M are read off the library's own torque function with unit
moments and fields (exact, since it is bilinear), so the rival sees the library's physics.

Like the paper's formulation, it asks for torque balance at the desired shape and knows
nothing of stability or of the twist the real tentacle takes: a solution is worth what the
judge's insertion of it reaches.
"""

from __future__ import annotations

import time

import numpy as np

from solvers.model import Tentacle
from solvers.spatial import SpatialChain, SpatialEnvironment


def minimal_twist_frames(joints: np.ndarray, e_ins: np.ndarray) -> np.ndarray:
    """R (N, 3, 3): link j along chord j, each frame the smallest turn of the previous."""
    d = np.diff(joints, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    R = np.empty((len(d), 3, 3))
    prev_R, prev_d = np.eye(3), np.asarray(e_ins, dtype=float)
    for j, dj in enumerate(d):
        axis = np.cross(prev_d, dj)
        s, c = float(np.linalg.norm(axis)), float(prev_d @ dj)
        if s < 1e-15:
            Q = np.eye(3)
        else:
            a = axis / s
            A = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
            ang = np.arctan2(s, c)
            Q = np.eye(3) + np.sin(ang) * A + (1 - np.cos(ang)) * (A @ A)
        prev_R = Q @ prev_R
        prev_d = dj
        R[j] = prev_R
    return R


class TorqueModel:
    """tau^(k) = c_k + M_k (mu, B) at the desired shapes of every step (module docstring)."""

    def __init__(self, tentacle: Tentacle, env: SpatialEnvironment, joints: np.ndarray):
        n, L = tentacle.n_segments, tentacle.links_per_segment
        self.n, self.C, self.k_ref = n, tentacle.moment_magnitude, tentacle.reference_stiffness
        R_all = minimal_twist_frames(joints, env.e_ins)
        self.c, self.M, self.chains, self.frames = [], [], [], []
        for k in range(1, n + 1):
            chain = SpatialChain.at_step(tentacle, env, k)
            R = R_all[: k * L]
            self.chains.append(chain)
            self.frames.append(R)
            zero_mu, zero_B = np.zeros((n, 3)), np.zeros(3)
            c = chain.torques(R, zero_mu, zero_B).ravel()
            M = np.zeros((len(c), n, 3, 3))
            for s in range(n):
                for a in range(3):
                    mu = zero_mu.copy()
                    mu[s, a] = 1.0
                    for b in range(3):
                        B = zero_B.copy()
                        B[b] = 1.0
                        M[:, s, a, b] = chain.torques(R, mu, B).ravel() - c
            self.c.append(c)
            self.M.append(M)

    def field_matrix(self, k: int, mu: np.ndarray) -> np.ndarray:
        """A (3 k L, 3): tau^(k) = c_k + A B at the magnetisation mu."""
        return np.einsum("isab,sa->ib", self.M[k - 1], mu)

    def residual(self, mu: np.ndarray, B: np.ndarray) -> float:
        """The paper's objective [-] (sum of squared torques / k_ref^2)."""
        return float(sum(np.sum((c + self.field_matrix(k, mu) @ B[k - 1]) ** 2)
                         for k, c in enumerate(self.c, start=1))) / self.k_ref**2

    def least_squares_fields(self, mu: np.ndarray, max_field: float) -> np.ndarray:
        """Each step's least-squares field for the magnetisation mu, scaled into |B| <= max."""
        B = np.zeros((self.n, 3))
        for k, c in enumerate(self.c, start=1):
            b = np.linalg.lstsq(self.field_matrix(k, mu), -c, rcond=None)[0]
            B[k - 1] = b * min(1.0, max_field / max(float(np.linalg.norm(b)), 1e-300))
        return B


    def stable_fields(self, mu: np.ndarray, max_field: float, margin: float = 0.1) -> np.ndarray:
        """The least-squares fields kept stable: per step, min |tau^(k)| over |B| <= max
        subject to the energy's Hessian at the desired shape being at least ``margin`` of
        the springs' (H(B) - margin D^T K D >= 0, link-local coordinates; H is affine in B
        at fixed mu, so this is a small semidefinite program). Where that is infeasible,
        the plain least-squares field."""
        import cvxpy as cp

        B = self.least_squares_fields(mu, max_field)
        for k, (c, chain, R) in enumerate(zip(self.c, self.chains, self.frames, strict=True),
                                          start=1):
            H0 = chain.evaluate(R, mu, np.zeros(3))[2].full()
            Hb = [chain.evaluate(R, mu, e)[2].full() - H0 for e in np.eye(3)]
            Kd = chain.joint_metric(R, chain.K).full()
            A = self.field_matrix(k, mu)
            x = cp.Variable(3)  # [mT]
            Hx = H0 - margin * Kd + sum(1e-3 * x[b] * Hb[b] for b in range(3))
            S = 0.5 * (Hx + Hx.T) / self.k_ref
            prob = cp.Problem(cp.Minimize(cp.sum_squares((c + 1e-3 * A @ x) / self.k_ref)),
                              [cp.norm(x) <= max_field * 1e3, S >> 0])
            try:
                prob.solve(solver=cp.CLARABEL)
            except cp.SolverError:
                continue
            if prob.status in ("optimal", "optimal_inaccurate") and x.value is not None:
                b = x.value * 1e-3
                B[k - 1] = b * min(1.0, max_field / max(float(np.linalg.norm(b)), 1e-300))
        return B


class Ipopt3D:
    """The NLP of the module docstring for one problem, built once."""

    def __init__(self, model: TorqueModel, max_field: float, ca) -> None:
        n, C = model.n, model.C
        self.model, self.n, self.C, self.max_field = model, n, C, max_field
        x = ca.SX.sym("x", 6 * n)
        m = ca.reshape(x[: 3 * n], 3, n).T
        b = ca.reshape(x[3 * n:], 3, n).T
        scale = C * max_field / model.k_ref
        terms = []
        for k, (c, M) in enumerate(zip(model.c, model.M, strict=True), start=1):
            for i in range(len(c)):
                e = c[i] / model.k_ref
                for s in range(n):
                    Ms = M[i, s]
                    if np.any(Ms):
                        e = e + scale * ca.mtimes(ca.mtimes(m[s, :], ca.DM(Ms)), b[k - 1, :].T)
                terms.append(e)
        g = ca.vertcat(*[ca.sumsqr(m[s, :]) for s in range(n)],
                       *[ca.sumsqr(b[k, :]) for k in range(n)])
        self.solver = ca.nlpsol(
            "ipopt3d", "ipopt", {"x": x, "f": ca.sumsqr(ca.vertcat(*terms)), "g": g},
            {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes", "ipopt.tol": 1e-12,
             "ipopt.max_iter": 1000})

    def solve(self, mu0: np.ndarray, B0: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """(IPOPT's wall time [s], mu (n, 3), B (n, 3)) from the start (mu0, B0)."""
        n = self.n
        x0 = np.concatenate([(mu0 / self.C).ravel(), (B0 / self.max_field).ravel()])
        lbg = np.concatenate([np.ones(n), np.full(n, -np.inf)])
        ubg = np.ones(2 * n)
        t0 = time.perf_counter()
        sol = self.solver(x0=x0, lbg=lbg, ubg=ubg)
        elapsed = time.perf_counter() - t0
        x = np.asarray(sol["x"]).ravel()
        m = x[: 3 * n].reshape(n, 3)
        mu = self.C * m / np.linalg.norm(m, axis=1, keepdims=True)
        B = x[3 * n:].reshape(n, 3) * self.max_field
        B /= np.maximum(1.0, np.linalg.norm(B, axis=1) / self.max_field)[:, None]
        return elapsed, mu, B
