"""The convex subproblem of one SCP iteration, compiled once per problem size (DPP).

Unknowns are scaled [-]: ``mu_s / C`` and ``B_k / B_max`` stacked as
``x = (mu_1, ..., mu_n, B_1, ..., B_n)`` (4n entries); ``d`` is the step.

    minimize    ||rt + R d||_2^2 + w_t sum_s t_s + w_s sum_k sigma_k + w_d ||d||_2^2
    subject to  ||d||_inf <= radius                               (trust region)
                ||mu_s + d_mu_s||_2 <= 1                           (relaxed |mu_s| = C)
                u_s . (mu_s + d_mu_s) >= c_s - t_s,  t_s >= 0      (pulls mu back to the circle)
                ||B_k + d_B_k||_2 <= 1                             (|B(k)| <= B_max)
                ||B_{k+1} + d_B_{k+1} - B_k - d_B_k||_2 <= delta  (optional field-change bound)
                V_k^T (H_k + dH_k[d]) V_k + sigma_k I >= margin I  (linearised stability, per step)
                d_mu_s = 0 for fixed segments                      (gauge / tip-driven baseline)

``R, rt`` come from a QR factorisation of the linearised residual ``r + J d`` (so the
objective has 4n rows whatever the residual's length, and one compiled problem serves both
the torque-residual and the reached-shape phases); ``V_k`` holds the eigenvectors of the
``r_k = min(kL, stability_rank)`` smallest eigenvalues of the step-k Hessian, so the LMI is
exact for short chains and acts on the softest modes of long ones. The stability slack
``sigma`` keeps every subproblem feasible.

With the OSQP backend the subproblem must be a QP: the disks become regular polygons
(circumscribed for the relaxed magnetisation, inscribed for the field bound, so |B| <= B_max
still holds) and the LMI is replaced by its diagonal (each soft mode's Rayleigh quotient
linearised), a necessary condition of the LMI.

Every datum is a ``cp.Parameter``; products of data are formed in NumPy before assignment,
so the problem is DPP and ``solve`` only assigns values and re-solves.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from enum import StrEnum
from functools import lru_cache

import clarabel
import cvxpy as cp
import numpy as np
import scipy.sparse as sp

from .errors import SubproblemSolveError
from .model import FloatArray

POLYGON_SIDES = 16


class Backend(StrEnum):
    CLARABEL = "clarabel"
    OSQP = "osqp"


@dataclass(frozen=True, slots=True)
class SubproblemKey:
    n_segments: int
    links_per_segment: int
    stability_rank: int
    backend: Backend
    has_field_change: bool


@dataclass(slots=True)
class SubproblemData:
    """Numerical data of one iteration (scaled units)."""

    R: FloatArray  # (p, p)
    rt: FloatArray  # (p,)
    mu: FloatArray  # (n, 2) current scaled magnetisation
    B: FloatArray  # (n, 2) current scaled fields
    free_mu: FloatArray  # (n,) 1 where mu_s may move, 0 where fixed
    M0: list[FloatArray]  # per step (r_k, r_k): V^T H V / k_ref
    A: list[FloatArray]  # per step (r_k * r_k, p): d vec(V^T H V) / d x / k_ref
    radius: float
    margin: float
    field_change: float  # scaled bound on |B_{k+1} - B_k|
    scale: float = 1.0  # the objective is divided by this (the current merit)


@dataclass(slots=True)
class SubproblemSolution:
    status: str
    d: FloatArray
    model_value: float  # objective at d, without the constant the QR dropped
    zero_value: float  # objective at d = 0


class Subproblem:
    """See the module docstring; build through `get_subproblem` so it is compiled once."""

    def __init__(self, key: SubproblemKey) -> None:
        self.key = key
        n, L = key.n_segments, key.links_per_segment
        p = 4 * n
        self.p = p
        self.ranks = [min(k * L, key.stability_rank) for k in range(1, n + 1)]
        osqp = key.backend is Backend.OSQP

        self.R = cp.Parameter((p, p), name="R")
        self.rt = cp.Parameter(p, name="rt")
        # the state (mu, u, B) and the small data go in few, stacked parameters: cvxpy
        # validates every assignment, and at n = 4 that cost is comparable to the solve
        self.state = cp.Parameter((3 * n, 2), name="state")  # rows: mu, u = mu/|mu|, B
        self.c = cp.Parameter(n, name="c")
        self.free = cp.Parameter(n, nonneg=True, name="free_mu")
        # knobs: trust radius, field-change bound, stability margin, and the weights of the
        # circle term, the stability slack and the step regulariser (all scaled, see solve)
        self.knobs = cp.Parameter(6, nonneg=True, name="knobs")
        self.radius, self.delta, self.margin = self.knobs[0], self.knobs[1], self.knobs[2]
        self.w_t_scaled, self.w_s_scaled, self.w_d_scaled = (
            self.knobs[3],
            self.knobs[4],
            self.knobs[5],
        )
        self.mu0, self.U, self.B0 = self.state[:n], self.state[n : 2 * n], self.state[2 * n :]
        # the pull back to the circle, weighted relative to the current merit: it damps
        # tangential magnetisation steps (which cut a chord into the disk) equally at every scale
        self.w_t = 0.1
        self.w_s = 1e1  # exact (L1) penalty on the stability slack, as in the SCP merit
        self.w_d = 1e-8

        d = cp.Variable(p, name="d")
        # plain variables with explicit sign constraints: cvxpy replaces variables that carry
        # attributes, and their columns in the compiled data are needed after the solve
        t = cp.Variable(n, name="t")
        sigma = cp.Variable(n, name="sigma")
        self.d, self.t, self.sigma = d, t, sigma
        dmu = cp.reshape(d[: 2 * n], (n, 2), order="C")
        dB = cp.reshape(d[2 * n :], (n, 2), order="C")
        mu_new = self.mu0 + dmu
        B_new = self.B0 + dB

        cons = [cp.norm(d, "inf") <= self.radius, t >= 0, sigma >= 0]
        # fixed segments: their mu step is scaled by (1 - free) = 1 -> must vanish
        fixed = 1.0 - self.free
        cons.append(cp.multiply(cp.hstack([fixed, fixed]), cp.hstack([dmu[:, 0], dmu[:, 1]])) == 0)
        cons.append(cp.sum(cp.multiply(self.U, dmu), axis=1) + self.c >= 1.0 - t)
        if osqp:
            ang = 2 * math.pi * np.arange(POLYGON_SIDES) / POLYGON_SIDES
            F = np.stack([np.cos(ang), np.sin(ang)], axis=1)  # (m, 2) outward normals
            cons.append(mu_new @ F.T <= 1.0)
            cons.append(B_new @ F.T <= math.cos(math.pi / POLYGON_SIDES))
        else:
            cons.append(cp.norm(mu_new, 2, axis=1) <= 1.0)
            cons.append(cp.norm(B_new, 2, axis=1) <= 1.0)
        if key.has_field_change and n > 1:
            dBk = B_new[1:] - B_new[:-1]
            if osqp:
                cons.append(dBk @ F.T <= self.delta * math.cos(math.pi / POLYGON_SIDES))
            else:
                cons.append(cp.norm(dBk, 2, axis=1) <= self.delta)

        # every step's reduced LMI, stacked: rows offs[k]:offs[k+1] hold step k's vec(.)
        self.offs = np.concatenate([[0], np.cumsum([r * r for r in self.ranks])])
        self.M0all = cp.Parameter(int(self.offs[-1]), name="M0")
        # Step k's Hessian depends only on the moments of the k segments outside (the first
        # 2k entries of x) and on B_k: only those columns of its LMI Jacobian are stored.
        # Dense full-width rows made Clarabel's KKT system dense: at n = 32 that was most
        # of the solve time.
        self.a_blocks: list[tuple[int, int, int, int, int]] = []
        off = 0
        for k, r in enumerate(self.ranks):
            ncol = 2 * (k + 1)
            mid, end = off + r * r * ncol, off + r * r * (ncol + 2)
            self.a_blocks.append((off, mid, end, ncol, 2 * n + 2 * k))
            off = end
        self.Aflat = cp.Parameter(off, name="A")
        for k, r in enumerate(self.ranks):
            lo, hi = int(self.offs[k]), int(self.offs[k + 1])
            M0 = cp.reshape(self.M0all[lo:hi], (r, r), order="C")
            a0, a1, a2, ncol, cb = self.a_blocks[k]
            A_mu = cp.reshape(self.Aflat[a0:a1], (r * r, ncol), order="C")
            A_B = cp.reshape(self.Aflat[a1:a2], (r * r, 2), order="C")
            dM = cp.reshape(A_mu @ d[:ncol] + A_B @ d[cb : cb + 2], (r, r), order="C")
            if osqp:
                cons.append(cp.diag(M0) + cp.diag(dM) + sigma[k] >= self.margin)
            else:
                S = cp.Variable((r, r), symmetric=True, name=f"S_{k}")
                cons.append(M0 + dM + (sigma[k] - self.margin) * np.eye(r) == S)
                cons.append(S >> 0)

        obj = (
            cp.sum_squares(self.rt + self.R @ d)
            + self.w_t_scaled * cp.sum(t)
            + self.w_s_scaled * cp.sum(sigma)
            + self.w_d_scaled * cp.sum_squares(d)
        )
        self.problem = cp.Problem(cp.Minimize(obj), cons)
        self._cols: tuple[int, int, int] | None = None
        self._cones: list[object] = []
        if not self.problem.is_dcp(dpp=True):  # pragma: no cover - a construction bug
            raise SubproblemSolveError("subproblem is not DPP")

    def solve(self, data: SubproblemData) -> SubproblemSolution:
        """Assign the data and re-solve. Raises SubproblemSolveError if the solver crashes."""
        sc = max(data.scale, 1e-30)
        rs = 1.0 / math.sqrt(sc)
        self.R.value = data.R * rs
        self.rt.value = data.rt * rs
        norms = np.linalg.norm(data.mu, axis=1, keepdims=True)
        U = data.mu / np.maximum(norms, 1e-12)
        # a fixed moment does not move (d_mu = 0) and may have any magnitude: the disk and
        # circle rows see its direction only, so they hold trivially and cost nothing
        mu_rows = np.where(data.free_mu[:, None] > 0, data.mu, U)
        self.state.value = np.vstack([mu_rows, U, data.B])
        self.c.value = np.sum(U * mu_rows, axis=1)
        self.free.value = data.free_mu
        self.knobs.value = np.array(
            [
                data.radius,
                data.field_change,
                max(data.margin, 0.0),
                self.w_t,
                # capped: a slack weight far above the rest makes the interior-point method fail
                min(self.w_s / sc, 1e4),
                min(self.w_d / sc, 1e2),
            ]
        )
        self.M0all.value = np.concatenate([M.ravel() for M in data.M0])
        self.Aflat.value = self._pack_lmi_jacobians(data.A)
        if self.key.backend is Backend.CLARABEL:
            status, d, t, sig = self._solve_clarabel()
        else:
            status, d, t, sig = self._solve_cvxpy_osqp()
        if d is None:
            return SubproblemSolution(
                status=status, d=np.zeros(self.p), model_value=math.nan, zero_value=math.nan
            )
        return SubproblemSolution(
            status=status,
            d=d,
            model_value=self._unscaled_value(d, t, sig, data),
            zero_value=self.zero_value(data),
        )

    def _pack_lmi_jacobians(self, A: list[FloatArray]) -> FloatArray:
        """The stored columns of each step's (r^2, 4n) LMI Jacobian, flattened."""
        parts = []
        for Ak, (_, _, _, ncol, cb) in zip(A, self.a_blocks, strict=True):
            rest = np.abs(Ak[:, ncol:cb]).sum() + np.abs(Ak[:, cb + 2 :]).sum()
            if rest > 1e-12 * (1.0 + np.abs(Ak).sum()):
                # a residual model whose stability depends on segments not yet inserted, or
                # on another step's field, is a bug, not data
                raise SubproblemSolveError("stability Jacobian outside its step's columns")
            parts += [Ak[:, :ncol].ravel(), Ak[:, cb : cb + 2].ravel()]
        return np.concatenate(parts)

    def _solve_clarabel(self) -> tuple[str, FloatArray | None, FloatArray, FloatArray]:
        """cvxpy applies the parameters to its compiled conic data; Clarabel's own API solves it.

        At this size cvxpy's per-call layers cost about as much as the interior-point solve
        itself (DESIGN.md, performance notes); ``get_problem_data`` re-uses the DPP
        compilation and only evaluates the parameter-affine map.
        """
        try:
            data, _chain, _inv = self.problem.get_problem_data(cp.CLARABEL, enforce_dpp=True)
            if self._cols is None:
                cols = data["param_prob"].var_id_to_col
                self._cols = (cols[self.d.id], cols[self.t.id], cols[self.sigma.id])
                self._cones = _clarabel_cones(data["dims"])
            P = sp.triu(data["P"], format="csc")
            A = sp.csc_matrix(data["A"])
            solver = clarabel.DefaultSolver(
                P, data["c"], A, data["b"], self._cones, _clarabel_settings()
            )
            sol = solver.solve()
        except Exception as exc:  # Clarabel raises plain exceptions on numerical breakdown
            raise SubproblemSolveError(f"CLARABEL failed: {exc}") from exc
        status = _CLARABEL_STATUS.get(str(sol.status), f"clarabel: {sol.status}")
        if status not in ("optimal", "optimal_inaccurate"):
            return status, None, np.zeros(0), np.zeros(0)
        x = np.asarray(sol.x, dtype=float)
        n, p = self.key.n_segments, self.p
        cd, ct, cs = self._cols
        return status, x[cd : cd + p], x[ct : ct + n], x[cs : cs + n]

    def _solve_cvxpy_osqp(self) -> tuple[str, FloatArray | None, FloatArray, FloatArray]:
        try:
            with warnings.catch_warnings():
                # an inaccurate solve is reported through the status, not a warning
                warnings.simplefilter("ignore", UserWarning)
                self.problem.solve(
                    solver=cp.OSQP,
                    enforce_dpp=True,
                    eps_abs=1e-9,
                    eps_rel=1e-9,
                    max_iter=20000,
                    polishing=True,
                )
        except cp.error.SolverError as exc:
            raise SubproblemSolveError(f"OSQP failed: {exc}") from exc
        status = str(self.problem.status)
        if self.d.value is None:
            return status, None, np.zeros(0), np.zeros(0)
        return (
            status,
            np.asarray(self.d.value, dtype=float),
            np.asarray(self.t.value, dtype=float),
            np.asarray(self.sigma.value, dtype=float),
        )

    def _unscaled_value(
        self, d: FloatArray, t: FloatArray, sig: FloatArray, data: SubproblemData
    ) -> float:
        """The objective at the solution in the merit's own weights (for the ratio test)."""
        sc = max(data.scale, 1e-30)
        res = data.rt + data.R @ d
        return float(res @ res + self.w_t * sc * t.sum() + self.w_s * sig.sum() + self.w_d * d @ d)

    def zero_value(self, data: SubproblemData) -> float:
        """The subproblem objective at d = 0 (with the best t, sigma for it)."""
        norms = np.where(data.free_mu > 0, np.linalg.norm(data.mu, axis=1), 1.0)
        t0 = np.maximum(0.0, 1.0 - norms)
        sig0 = np.array([max(0.0, data.margin - float(np.linalg.eigvalsh(M)[0])) for M in data.M0])
        return float(data.rt @ data.rt + self.w_t * data.scale * t0.sum() + self.w_s * sig0.sum())


_CLARABEL_STATUS = {
    "Solved": "optimal",
    "AlmostSolved": "optimal_inaccurate",
    "PrimalInfeasible": "infeasible",
    "AlmostPrimalInfeasible": "infeasible_inaccurate",
    "DualInfeasible": "unbounded",
    "AlmostDualInfeasible": "unbounded_inaccurate",
    "MaxIterations": "max_iterations",
    "MaxTime": "time_limit",
    "NumericalError": "numerical_error",
    "InsufficientProgress": "insufficient_progress",
}


def _clarabel_settings() -> clarabel.DefaultSettings:
    st = clarabel.DefaultSettings()
    st.verbose = False
    st.max_iter = 200
    # the subproblem's objective is scaled to O(1) (see solve), so 1e-7 leaves the step
    # accurate to far better than the trust region; exactness comes from the end-game
    st.tol_gap_abs = 1e-7
    st.tol_gap_rel = 1e-7
    st.tol_feas = 1e-7
    return st


def _clarabel_cones(dims: object) -> list[object]:
    """cvxpy's ConeDims in Clarabel's cone order: zero, nonnegative, second-order, PSD.

    Exponential and power cones never occur in this subproblem.
    """
    cones: list[object] = []
    if dims.zero:
        cones.append(clarabel.ZeroConeT(dims.zero))
    if dims.nonneg:
        cones.append(clarabel.NonnegativeConeT(dims.nonneg))
    cones += [clarabel.SecondOrderConeT(k) for k in dims.soc]
    cones += [clarabel.PSDTriangleConeT(k) for k in dims.psd]
    if dims.exp or dims.p3d:  # pragma: no cover - construction bug
        raise SubproblemSolveError("unexpected cone type in the subproblem")
    return cones


@lru_cache(maxsize=32)
def get_subproblem(key: SubproblemKey) -> Subproblem:
    """Compile once per key; later iterations, starts and designs of that size re-use it."""
    return Subproblem(key)
