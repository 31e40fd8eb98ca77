"""A simultaneous (infeasible-start) full-space SCP for the planar reached-shape design.

Today's full-space phase (``fullspace.py``) keeps every iterate an equilibrium and tracks
every trial by Newton, so what it linearises is the reached-shape map x -> theta*(x), whose
curvature limits its steps. Here, as in the full-space NLP of issue 16, every step's
absolute link angles ``theta_k`` (N_k,) [rad] are free variables next to the scaled design
``x = (mu / C, B / B_max)`` (``residuals.Context``'s scaling), and each step's equilibrium is
a *constraint* that only has to hold at the solution:

    minimise    sum_k ||r_k(theta_k)||^2
                  r_k = (link centres of theta_k - desired centres) / (dl sqrt(L))
    subject to  g_k(theta_k, x) = dU/dtheta (theta_k; mu, B_k) / k_ref = 0     equilibrium
                lambda_min(H_k(theta_k, x), K_theta) >= margin                  stability
                |mu_s| = 1 (mu_1 along its axis: the gauge), |B_k| <= 1, |q| <= pi/2

(``dU/dtheta = 0`` iff ``dU/dq = 0``: T is invertible; theta rather than q because the
Hessian, its derivatives and the equilibrium rows are then banded per step). One iteration
linearises at the iterate (no equilibrium is solved for a trial) and solves the convex
subproblem over (dx, dtheta_k, slacks):

    minimise    sum_k ||r_k + J_k dtheta_k||^2 + w_d ||(dx, dtheta)||^2
                  + rho sum e + w_t sum t_s + w_s sum sigma_k
    subject to  |g_k + Gth_k dtheta_k + Gx_k dx| <= e_k            elastic equilibrium
                M0_k + A_k (dx, dtheta_k) + (sigma_k - margin) I PSD  stability (soft modes)
                ||mu_s + dmu_s|| <= 1, u_s . (mu_s + dmu_s) >= 1 - t_s  relaxed magnitude
                ||B_k + dB_k|| <= 1,  |q_k + D dtheta_k| <= pi/2
                ||(dx, dtheta)||_inf <= radius                        trust region

``Gth_k = (K_theta + diag h_k) / k_ref`` is tridiagonal, ``Gx_k`` the bilinear load
Jacobian (moment columns projected on the circles' tangents, as ``subproblem.tangential``),
the stability block the ``rank`` softest generalised modes of (H_k, K_theta) and their
derivative ``d h_j = dh_j/dx dx - G_j dtheta_j`` (H's only varying part is its diagonal
``h_j = alpha_j cos theta_j + beta_j sin theta_j``, whose theta-derivative is minus the load
torque ``G_j``): analytic. The merit is the exact penalty

    phi = sum_k ||r_k||^2 + rho sum_k ||g_k||_1 + w_s sum_k max(0, margin - lambda_k),

evaluated at the trial with its moments projected onto the circles; ratio test and radius
rules as ``scp.run_scp``. ``rho`` never falls and is kept above twice the least-squares
multiplier estimate of the equilibrium rows (``Gth^-1 2 J^T r``), so the penalty is exact.
Two additions the measurements asked for (docs/solver.md, "A simultaneous reached-shape
phase"): a trial short of an expanding ratio gets one Newton step in theta at its design
(a second-order correction: the L1 merit otherwise charges the step's second-order exit
from the equilibrium manifold in full, the Maratos effect), and the model's Hessian carries
the Lagrangian's curvature ``lambda^T d2g`` (the circles' own included), each step's block
with its Gauss-Newton part clipped to PSD.

At the end each step's equilibrium is polished by Newton from the iterate's angles (at most
a few steps; the iterate is an equilibrium to the elastic tolerance) and the forward
insertion of the design says whether it reaches those equilibria (the branch); ``run``
starts again from the inserted equilibria where it does not.

Planar chains without the dipole interaction only; obstacles and the field-change bound
are not modelled (the prototype measures the method on free paths). The subproblem is
posed for Clarabel directly as sparse rows.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from .chain import Chain, minimize
from .design import least_squares_fields
from .errors import ProblemError
from .model import FloatArray, axial_magnetization
from .problem import DesignProblem
from .residuals import Context, lmi_data, soft_modes
from .scp import CIRCLE_WEIGHT, project
from .spatial import SpatialEnvironment
from .subproblem import tangential

# the insertion reaches the iterate's equilibria when every angle agrees to this [rad]
BRANCH_TOL = 1e-6
# the subproblem's objective is divided by max(merit, this): near an exact design a merit of
# 1e-17 would scale its Hessian to 1e17 and Clarabel fails on every radius
SCALE_FLOOR = 1e-10


@dataclass(frozen=True, slots=True, kw_only=True)
class SimultaneousOptions:
    """Parameters of the simultaneous SCP (scaled units [-] unless stated).

    margin, stability_weight, rank: as scp.SCPOptions (the design's 0.05, 10, 2 modes).
    rho_min: the least exact-penalty weight on ||g||_1; rho_factor: rho is kept above this
    times the multiplier estimate. tol_feasibility: max |g| [-] (torque / k_ref) at which an
    iterate counts as an equilibrium for the stopping rules. theta_scale: the trust region
    on dtheta [rad] is this times the radius (on dx).
    """

    max_iterations: int = 150
    initial_radius: float = 0.3
    min_radius: float = 1e-9
    max_radius: float = 2.0
    theta_scale: float = 0.3
    accept_ratio: float = 0.05
    shrink_ratio: float = 0.25
    expand_ratio: float = 0.75
    margin: float = 0.05
    stability_weight: float = 10.0
    rank: int = 2
    rho_min: float = 1e-3
    rho_factor: float = 2.0
    tol_feasibility: float = 1e-9
    tol_decrease: float = 1e-6
    tol_merit: float = 1e-20  # an exact design: stop when ||r||^2 is this small (feasible)
    tol_progress: float = 0.02
    progress_window: int = 3
    regulariser: float = 1e-8
    joint_limit: float = math.pi / 2  # [rad] |q| bound (the rival's 90 degrees)
    # a trial short of an expanding ratio gets one Newton step in theta (its design fixed)
    second_order: bool = True
    # the subproblem's Hessian carries the Lagrangian's curvature (lambda^T d2g), clipped
    # to PSD with the Gauss-Newton part
    lagrangian: bool = True
    # its multipliers: "dual", the duals of the elastic rows of the subproblem whose step
    # was accepted (at the first iterate: the least-squares estimate), or "least_squares",
    # Gth^-T (-2 J^T r) at every iterate
    multipliers: str = "dual"
    # the convex model: each step's block clipped ("step", sparse) or the whole ("global")
    clip: str = "step"
    # runs again from the inserted equilibria where the insertion lands on another branch
    restarts: int = 2
    clarabel_tol: float | None = None  # Clarabel's gap and feasibility tolerances (None: 1e-8)


@dataclass(slots=True)
class Point:
    """An iterate: scaled x (4n,), theta per step, residual r (stacked), equilibrium rows g
    per step, stability margins (n,)."""

    x: FloatArray
    theta: list[FloatArray]
    r: FloatArray
    g: list[FloatArray]
    margins: FloatArray

    @property
    def g_max(self) -> float:
        return max(float(np.max(np.abs(gk))) for gk in self.g)

    def merit(self, rho: float, w_s: float, margin: float) -> float:
        return float(self.r @ self.r + rho * sum(float(np.sum(np.abs(gk))) for gk in self.g)
                     + w_s * np.sum(np.maximum(0.0, margin - self.margins)))


@dataclass(slots=True)
class Linearization:
    """Per step: J (2N, N) of r_k in theta_k, Gth (N, N) tridiagonal dense, Gx (N, 4n)
    (tangential), M0 (r, r), A (r*r, 4n + N) over (dx, dtheta_k)."""

    J: list[FloatArray]
    Gth: list[FloatArray]
    Gx: list[FloatArray]
    M0: list[FloatArray]
    A: list[FloatArray]
    # the Lagrangian's curvature: per step the multiplier estimate (N,) and, summed over
    # the steps, the Hessian of lambda^T g over (dx, dtheta) (tangential, the circles' own
    # curvature included); None when the options leave it out (Gauss-Newton alone)
    lam: list[FloatArray] | None = None
    W_steps: list[FloatArray] | None = None  # step k's part on (dx, dtheta_k) (_step_index)


@dataclass(slots=True)
class SimultaneousOutcome:
    point: Point
    mu: FloatArray  # (n, 2) [A m^2]
    B: FloatArray  # (n, 2) [T]
    status: str
    iterations: int
    accepted: int
    rho: float
    solve_time: float  # [s] CPU spent in Clarabel
    corrections: int = 0  # second-order corrections tried
    history: list[tuple[float, float, float, bool]] = field(default_factory=list)
    # filled by ``verify``: the polished equilibria and whether the insertion reaches them
    polished: list[FloatArray] | None = None
    reached: bool | None = None
    branch_gap: float = math.nan  # [rad] max |theta_insertion - theta_polished|
    inserted: list[FloatArray] | None = None  # the insertion's equilibria (theta per step)
    inserted_error: float = math.nan  # [-] ||r||^2 of the inserted shapes
    runs: int = 1  # SCP runs (restarts from the insertion after a branch mismatch)


class SimultaneousProblem:
    """The full-space problem of one planar DesignProblem (built once, solved from starts)."""

    def __init__(self, problem: DesignProblem, opts: SimultaneousOptions | None = None) -> None:
        if isinstance(problem.environment, SpatialEnvironment):
            raise ProblemError("the simultaneous reached-shape SCP is planar only",
                               ("environment",))
        self.problem = problem
        self.opts = opts or SimultaneousOptions()
        self.ctx = Context(tentacle=problem.tentacle, environment=problem.environment,
                           desired=problem.desired, obstacles=(), max_field=problem.max_field,
                           stability_rank=self.opts.rank)
        ctx = self.ctx
        self.chains: list[Chain] = ctx.chains  # type: ignore[assignment]
        if any(c.dipole_interaction for c in self.chains):
            raise ProblemError("the simultaneous SCP has no dipole interaction",
                               ("dipole_interaction",))
        t = problem.tentacle
        self.n = ctx.n
        self.p = ctx.p
        self.L = t.links_per_segment
        self.norm = t.segment_length * math.sqrt(self.L)
        self.sizes = [c.n_links for c in self.chains]
        self.offsets = np.concatenate([[0], np.cumsum(self.sizes)]).astype(int)
        self.Nt = int(self.offsets[-1])
        self.desired = []
        for k in range(1, self.n + 1):
            pts = problem.desired.points[: k * self.L + 1]
            self.desired.append(0.5 * (pts[:-1] + pts[1:]))
        self.free_mu = np.ones(self.n)
        self.free_mu[0] = 0.0  # the gauge: the tip segment's moment along its axis
        # the equilibrium rows' multipliers of the last subproblem solved (per step)
        self.duals: list[FloatArray] | None = None

    # ------------------------------------------------------------------ evaluation
    def _step_values(self, k: int, theta: FloatArray, mu: FloatArray, B: FloatArray):
        chain = self.chains[k]
        alpha, beta = chain.loads(mu, B[k])
        _, grad, H = chain.evaluate(theta, alpha, beta)
        return chain, alpha, beta, grad, H

    def evaluate(self, x: FloatArray, theta: list[FloatArray]) -> Point:
        mu, B = self.ctx.unpack(x)
        rs, gs, margins = [], [], []
        for k in range(self.n):
            chain, _, _, grad, H = self._step_values(k, theta[k], mu, B)
            rs.append(((chain.centres(theta[k]) - self.desired[k]) / self.norm).ravel())
            gs.append(grad / chain.k_ref)
            margins.append(chain.stability(H)[0])
        return Point(x=x, theta=[t.copy() for t in theta], r=np.concatenate(rs), g=gs,
                     margins=np.array(margins))

    def linearize(self, pt: Point, lam: list[FloatArray] | None = None) -> Linearization:
        """The model's data at pt; ``lam``: the equilibrium rows' multipliers to take the
        curvature with (None: their least-squares estimate at pt)."""
        ctx = self.ctx
        mu, B = ctx.unpack(pt.x)
        Js, Gths, Gxs, hs, dhs = [], [], [], [], []
        lams: list[FloatArray] = []
        Wks: list[FloatArray] = []
        curvature = self.opts.lagrangian
        Pm = self._tangent_projector(mu / ctx.C) if curvature else None
        for k in range(self.n):
            chain, alpha, beta, _, H = self._step_values(k, pt.theta[k], mu, B)
            N = chain.n_links
            th = pt.theta[k]
            d, _ = chain.kinematics(th)
            col = chain.h[:, None] * np.stack([-d[:, 1], d[:, 0]], -1)  # h_i perp(d_i)
            w = np.tril(np.ones((N, N)), -1) + 0.5 * np.eye(N)
            Js.append((w[:, :, None] * col[None, :, :]).transpose(0, 2, 1).reshape(2 * N, N)
                      / self.norm)
            Gths.append(H.full() / chain.k_ref)
            dG_db, dG_dB, dh_db, dh_dB = chain.load_jacobians(th, mu, B[k])
            rows = np.arange(N)
            dG_dmu = np.zeros((N, self.n, 2))
            dG_dmu[rows, chain.segment] = chain.fraction[:, None] * dG_db
            dh_dmu = np.zeros((N, self.n, 2))
            dh_dmu[rows, chain.segment] = chain.fraction[:, None] * dh_db
            Gx = ctx.scaled_columns(k, dG_dmu, dG_dB) / chain.k_ref  # raw (the curvature's)
            Gxs.append(tangential(Gx, mu / ctx.C, self.free_mu))
            G = alpha * np.sin(th) - beta * np.cos(th)
            dh_x = tangential(ctx.scaled_columns(k, dh_dmu, dh_dB), mu / ctx.C, self.free_mu)
            h = alpha * np.cos(th) + beta * np.sin(th)
            hs.append(h)
            dhs.append(np.hstack([dh_x, -np.diag(G)]))
            if curvature:
                a = 2 * int(self.offsets[k])
                lk = _multipliers(Gths[-1], -2.0 * Js[-1].T @ pt.r[a : a + 2 * N]) \
                    if lam is None else lam[k]
                lams.append(lk)
                Wks.append(self._step_curvature(k, chain, th, G, lk, dh_db, dh_dB, Gx,
                                                mu / ctx.C, Pm))
        modes = soft_modes([c.stiffness for c in self.chains], hs, self.opts.rank)
        M0s, As = [], []
        for k in range(self.n):
            M0, A = lmi_data(modes[k], dhs[k])
            M0s.append(M0)
            As.append(A)
        return Linearization(J=Js, Gth=Gths, Gx=Gxs, M0=M0s, A=As,
                             lam=lams if curvature else None,
                             W_steps=Wks if curvature else None)

    def curvature(self, lin: Linearization) -> FloatArray:
        """The Hessian of sum_k lambda_k^T g_k over (dx, dtheta) (4n + Nt square), summed
        from the steps' blocks."""
        assert lin.W_steps is not None
        W = np.zeros((self.p + self.Nt,) * 2)
        for k, Wk in enumerate(lin.W_steps):
            idx = self._step_index(k)
            W[np.ix_(idx, idx)] += Wk
        return W

    def _step_index(self, k: int) -> FloatArray:
        """The columns of (dx, dtheta) step k's rows touch: dx, then its own dtheta_k."""
        return np.concatenate([np.arange(self.p),
                               self.p + np.arange(self.offsets[k], self.offsets[k + 1])])

    def _step_curvature(
        self, k: int, chain: Chain, th: FloatArray, G: FloatArray, lam: FloatArray,
        dh_db: FloatArray, dh_dB: FloatArray, Gx: FloatArray, u: FloatArray, Pm: FloatArray,
    ) -> FloatArray:
        """The Hessian of lambda^T g_k over (x, theta_k) ((4n + N) square, scaled columns,
        the moments' rows and columns on their circles' tangents).

        g_kj = (spring terms, linear) + G_j / k_ref with G_j = alpha_j sin - beta_j cos,
        alpha = b.B + ..., beta = b x B + ...: dG/dtheta = h_j, d2G/dtheta2 = -G_j,
        d2G/dtheta d(b, B) = the load curvature's Jacobian (dh_db, dh_dB),
        d2G/db dB = sin I - cos [[0, 1], [-1, 0]], d2G/db2 = d2G/dB2 = 0. Plus, for each
        free moment, the circle's curvature: a move t along the tangent projected back onto
        the circle moves mu_s by -t^2/2 u_s, which changes lambda^T g by
        -t^2/2 lambda^T (dg/dmu_s . u_s) (Gx: the raw scaled columns)."""
        ctx = self.ctx
        p, n = self.p, self.n
        C, Bm = ctx.C, ctx.max_field
        N = chain.n_links
        om = lam / chain.k_ref
        W = np.zeros((p + N, p + N))
        th_idx = p + np.arange(N)
        W[th_idx, th_idx] = -om * G
        bk = p // 2 + 2 * k
        # theta_j with its segment's moment and with B_k
        ofm = (om * chain.fraction * C)[:, None]
        cross_mu = np.zeros((N, n, 2))
        cross_mu[np.arange(N), chain.segment] = ofm * dh_db
        W[p:, : 2 * n] = cross_mu.reshape(N, 2 * n)
        W[p:, bk : bk + 2] = (om * Bm)[:, None] * dh_dB
        W[: p, p:] = W[p:, : p].T
        # each moment with B_k: sum_j om_j f_j C Bm (sin I - cos rot) over its links
        c_, s_ = np.cos(th), np.sin(th)
        wgt = om * chain.fraction * C * Bm
        S = np.bincount(chain.segment, weights=wgt * s_, minlength=n)
        Cc = np.bincount(chain.segment, weights=wgt * c_, minlength=n)
        for s in np.flatnonzero((S != 0.0) | (Cc != 0.0)):
            M = np.array([[S[s], -Cc[s]], [Cc[s], S[s]]])  # sin I - cos [[0, 1], [-1, 0]]
            W[2 * s : 2 * s + 2, bk : bk + 2] += M
            W[bk : bk + 2, 2 * s : 2 * s + 2] += M.T
        for s in np.flatnonzero(self.free_mu > 0):
            slope = float(lam @ (Gx[:, 2 * s : 2 * s + 2] @ u[s]))
            tau = np.array([-u[s, 1], u[s, 0]])
            W[2 * s : 2 * s + 2, 2 * s : 2 * s + 2] -= slope * np.outer(tau, tau)
        # the tangent projection acts on the moment rows and columns only
        W[:p] = Pm @ W[:p]
        W[:, :p] = W[:, :p] @ Pm
        return W

    def _tangent_projector(self, u: FloatArray) -> FloatArray:
        """(4n, 4n): every free moment's block tau tau^T, fixed ones 0, fields identity."""
        Pm = np.eye(self.p)
        for s in range(self.n):
            blk = slice(2 * s, 2 * s + 2)
            if self.free_mu[s] > 0:
                tau = np.array([-u[s, 1], u[s, 0]])
                Pm[blk, blk] = np.outer(tau, tau)
            else:
                Pm[blk, blk] = 0.0
        return Pm

    # ------------------------------------------------------------------ subproblem
    def _layout(self) -> tuple[int, int, int, int, int]:
        p, Nt, n = self.p, self.Nt, self.n
        i_th, i_e = p, p + Nt
        i_t = p + 2 * Nt
        i_s = i_t + n
        return i_th, i_e, i_t, i_s, i_s + n

    def subproblem(
        self, pt: Point, lin: Linearization, radius: float, rho: float, w_s: float
    ) -> tuple[FloatArray, float, float] | None:
        """The step (dx, dtheta stacked (4n + Nt,)), the model's predicted decrease of the
        merit, and the Clarabel CPU time; None when Clarabel does not solve it."""
        import clarabel

        o = self.opts
        n, p, Nt = self.n, self.p, self.Nt
        i_th, i_e, i_t, i_s, nv = self._layout()
        nd = p + Nt
        margin = o.margin
        phi0 = pt.merit(rho, w_s, margin)
        scale = max(phi0, SCALE_FLOOR)
        w_d = min(o.regulariser, 1e2 * scale)
        w_t = CIRCLE_WEIGHT * scale
        # objective (divided by scale): ||r + J dth||^2 + w_d ||d||^2 + linear slack terms
        Jbig = sp.block_diag(lin.J, format="csr")
        if lin.W_steps is not None and o.clip == "step":
            # per step, 2 J_k'J_k + W_k on (dx, dtheta_k) clipped to PSD: the sum is PSD
            # and keeps the arrowhead (steps couple only through dx)
            rr, cc, vv = [np.arange(nd)], [np.arange(nd)], [np.full(nd, 2.0 * w_d)]
            for k, Wk in enumerate(lin.W_steps):
                Hk = Wk.copy()
                Hk[p:, p:] += 2.0 * lin.J[k].T @ lin.J[k]
                ev, V = np.linalg.eigh(0.5 * (Hk + Hk.T))
                Hk = (V * np.maximum(ev, 0.0)) @ V.T
                idx = self._step_index(k)
                ii, jj = np.meshgrid(idx, idx, indexing="ij")
                rr.append(ii.ravel())
                cc.append(jj.ravel())
                vv.append(Hk.ravel())
            P = sp.coo_matrix((np.concatenate(vv) / scale,
                               (np.concatenate(rr), np.concatenate(cc))),
                              shape=(nv, nv)).tocsc()
        elif lin.W_steps is not None:
            # 1/2 d'Hd with H = 2 J'J + W (+ 2 w_d I), the sum clipped to PSD
            Hd = self.curvature(lin)
            Hd[p:, p:] += 2.0 * (Jbig.T @ Jbig).toarray()
            ev, V = np.linalg.eigh(0.5 * (Hd + Hd.T))
            Hd = (V * np.maximum(ev, 0.0)) @ V.T + 2.0 * w_d * np.eye(nd)
            Hd[np.abs(Hd) < 1e-14 * max(float(np.abs(Hd).max()), 1e-300)] = 0.0
            Hs = sp.coo_matrix(Hd / scale)
            P = sp.coo_matrix((Hs.data, (Hs.row, Hs.col)), shape=(nv, nv)).tocsc()
        else:
            JtJ = (Jbig.T @ Jbig).tocoo()
            diag = np.arange(nd)
            P = sp.coo_matrix(
                (np.concatenate([JtJ.data, np.full(nd, w_d)]) * (2.0 / scale),
                 (np.concatenate([JtJ.row + p, diag]), np.concatenate([JtJ.col + p, diag]))),
                shape=(nv, nv)).tocsc()
        q = np.zeros(nv)
        q[i_th:i_e] = 2.0 * (Jbig.T @ pt.r)
        q[i_e:i_t] = rho
        q[i_t:i_s] = w_t
        q[i_s:nv] = w_s
        q /= scale
        groups = {"eq": _Rows(nv, 2 * n), "le": _Rows(nv, 2 * nd + 4 * Nt + 4 * n),
                  "soc": _Rows(nv, 9 * n)}
        eq, le, soc = groups["eq"], groups["le"], groups["soc"]
        soc_sizes: list[int] = []
        elastic: list[int] = []  # the first row of each step's elastic pair
        for s in np.flatnonzero(self.free_mu <= 0):  # the gauge (fixed moments)
            eq.add([(2 * s, np.eye(2))], np.zeros(2))
        # trust region on (dx, dtheta)
        lim = np.concatenate([np.full(p, radius), np.full(Nt, radius * o.theta_scale)])
        le.identity(0, nd, lim, 1.0)
        le.identity(0, nd, lim, -1.0)
        mu = pt.x[: 2 * n].reshape(n, 2)
        Bs = pt.x[2 * n :].reshape(n, 2)
        for k in range(n):
            N = self.sizes[k]
            a = int(self.offsets[k])
            qk = np.diff(pt.theta[k], prepend=0.0)
            # |q + D dth| <= qmax, only where the trust region lets a joint reach it (|D dth|
            # <= 2 radius theta_scale): the other rows cannot bind
            near = np.flatnonzero(np.abs(qk) + 2.0 * radius * o.theta_scale > o.joint_limit)
            if len(near):
                D = (np.eye(N) - np.eye(N, k=-1))[near]
                le.add([(i_th + a, D)], o.joint_limit - qk[near])
                le.add([(i_th + a, -D)], o.joint_limit + qk[near])
            # elastic equilibrium: +-(g + Gth dth + Gx dx) - e <= 0
            eye = -np.eye(N)
            elastic.append(le.m)
            le.add([(0, lin.Gx[k]), (i_th + a, lin.Gth[k]), (i_e + a, eye)], -pt.g[k])
            le.add([(0, -lin.Gx[k]), (i_th + a, -lin.Gth[k]), (i_e + a, eye)], pt.g[k])
            # stability: M0 + A d + (sigma - margin) I PSD over (dx, dtheta_k)
            A = lin.A[k]
            r = lin.M0[k].shape[0]
            Ax, Ath = A[:, :p], A[:, p:]
            m0 = np.diag(lin.M0[k])
            if r == 1:
                le.add([(0, -Ax), (i_th + a, -Ath), (i_s + k, -np.ones((1, 1)))],
                       np.array([m0[0] - margin]))
            elif r == 2:
                # [[a, b], [b, c]] PSD iff a + c >= ||(a - c, 2 b)||: (t, u) = b - A v
                soc.add([(0, -(Ax[0] + Ax[3])[None, :]), (i_th + a, -(Ath[0] + Ath[3])[None, :]),
                         (i_s + k, -2.0 * np.ones((1, 1)))],
                        np.array([m0[0] + m0[1] - 2.0 * margin]))
                soc.add([(0, -np.vstack([Ax[0] - Ax[3], 2.0 * Ax[1]])),
                         (i_th + a, -np.vstack([Ath[0] - Ath[3], 2.0 * Ath[1]]))],
                        np.array([m0[0] - m0[1], 0.0]))
                soc_sizes.append(3)
            else:
                raise ValueError("the stability block is 1 or 2 modes")
            # the field limit ||B_k + dB_k|| <= 1
            soc.add([], np.array([1.0]))
            soc.add([(p // 2 + 2 * k, -np.eye(2))], Bs[k])
            soc_sizes.append(3)
        for s in np.flatnonzero(self.free_mu > 0):
            u = mu[s] / max(float(np.linalg.norm(mu[s])), 1e-12)
            # relaxed magnitude ||mu_s + dmu_s|| <= 1 and its pull back
            soc.add([], np.array([1.0]))
            soc.add([(2 * s, -np.eye(2))], mu[s])
            soc_sizes.append(3)
            le.add([(2 * s, -u[None, :]), (i_t + s, -np.ones((1, 1)))],
                   np.array([float(u @ mu[s]) - 1.0]))
        le.identity(i_t, 2 * n, np.zeros(2 * n), -1.0)  # t, sigma >= 0
        cones = []
        parts = []
        if eq.m:
            cones.append(clarabel.ZeroConeT(eq.m))
            parts.append(eq)
        cones.append(clarabel.NonnegativeConeT(le.m))
        parts.append(le)
        cones += [clarabel.SecondOrderConeT(m) for m in soc_sizes]
        parts.append(soc)
        Amat = sp.csc_matrix(np.vstack([g.rows() for g in parts]))
        bvec = np.concatenate([g.rhs() for g in parts])
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        if o.clarabel_tol is not None:
            settings.tol_gap_abs = settings.tol_gap_rel = o.clarabel_tol
            settings.tol_feas = settings.tol_ktratio = o.clarabel_tol
        c0 = time.process_time()
        try:
            sol = clarabel.DefaultSolver(sp.triu(P, format="csc"), q, Amat, bvec, cones,
                                         settings).solve()
        except Exception:  # a breakdown (singular KKT): no step
            return None
        spent = time.process_time() - c0
        if sol.status not in (clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved):
            return None
        v = np.asarray(sol.x)
        if not np.all(np.isfinite(v)):
            return None
        model = 0.5 * float(v @ (P @ v)) + float(q @ v)  # scaled, minus the constant
        # the full model is (model + ||r||^2 / scale) * scale; at d = 0 it is phi0
        predicted = phi0 - scale * model - float(pt.r @ pt.r)
        z = np.asarray(sol.z)
        self.duals = [scale * (z[eq.m + e0 : eq.m + e0 + N] - z[eq.m + e0 + N : eq.m + e0 + 2 * N])
                      for e0, N in zip(elastic, self.sizes, strict=True)]
        return v[:nd], predicted, spent

    # ------------------------------------------------------------------ the loop
    def multiplier_bound(self, pt: Point, lin: Linearization) -> float:
        """max |lambda| of the least-squares multiplier estimate of the equilibrium rows,
        Gth^T lambda = -2 J^T r per step (stability ignored)."""
        best = 0.0
        for k in range(self.n):
            a = 2 * int(self.offsets[k])
            b = 2 * int(self.offsets[k + 1])
            rhs = -2.0 * lin.J[k].T @ pt.r[a:b]
            lam = np.linalg.lstsq(lin.Gth[k], rhs, rcond=None)[0]
            best = max(best, float(np.max(np.abs(lam))))
        return best

    def correction(self, pt: Point) -> list[FloatArray]:
        """theta - Gth^-1 g per step at pt's design: one Newton step towards each step's
        equilibrium (a tridiagonal solve; where Gth is not positive definite, none)."""
        mu, B = self.ctx.unpack(pt.x)
        out = []
        for k in range(self.n):
            _, _, _, grad, H = self._step_values(k, pt.theta[k], mu, B)
            step = H.solve(-grad)
            out.append(pt.theta[k] if step is None else pt.theta[k] + step)
        return out

    def start(self, mu0: FloatArray | None = None) -> tuple[FloatArray, list[FloatArray]]:
        """The rival's start: axial moments (or mu0 (n, 2)), their least-squares fields at
        the desired shapes, and the desired shapes as the angles."""
        ctx = self.ctx
        mu = axial_magnetization(self.problem.tentacle, self.problem.environment) \
            if mu0 is None else np.asarray(mu0, dtype=np.float64)
        q_d = [self.problem.desired.at_step(k, self.L) for k in range(1, self.n + 1)]
        B = least_squares_fields(ctx, mu, q_d)
        return ctx.pack(mu, B), [np.cumsum(q) for q in q_d]

    def solve(
        self,
        x0: FloatArray,
        theta0: list[FloatArray],
        *,
        deadline: float = math.inf,
        radius: float | None = None,
    ) -> SimultaneousOutcome:
        o = self.opts
        n = self.n
        x0 = project(np.asarray(x0, dtype=np.float64), n, self.free_mu)
        pt = self.evaluate(x0, theta0)
        lin = self.linearize(pt)
        rho = max(o.rho_min, o.rho_factor * self.multiplier_bound(pt, lin))
        radius = o.initial_radius if radius is None else radius
        status = "max_iterations"
        accepted = 0
        solve_time = 0.0
        history: list[tuple[float, float, float, bool]] = []
        recent: list[Point] = []
        corrections = 0
        it = 0
        while it < o.max_iterations:
            if time.perf_counter() > deadline:
                status = "time_limit"
                break
            if (float(pt.r @ pt.r) <= o.tol_merit and pt.g_max <= o.tol_feasibility
                    and pt.margins.min() >= o.margin):
                status = "converged"  # an exact design: nothing left to gain
                break
            it += 1
            phi = pt.merit(rho, 0.0, o.margin)  # w_s set below
            w_s = min(o.stability_weight, 1e4 * max(phi, 1e-6))
            phi = pt.merit(rho, w_s, o.margin)
            out = self.subproblem(pt, lin, radius, rho, w_s)
            if out is None:
                radius *= 0.25
                history.append((phi, radius, 0.0, False))
                if radius < o.min_radius:
                    status = "subproblem_failed"
                    break
                continue
            d, predicted, spent = out
            solve_time += spent
            step = float(np.max(np.abs(d[: self.p]))) if self.p else 0.0
            step = max(step, float(np.max(np.abs(d[self.p :]))) / o.theta_scale)
            interior = step < 0.99 * radius
            unit = predicted if interior else predicted / min(radius, 1.0)
            if unit <= o.tol_decrease * phi + 1e-30 and pt.g_max <= max(o.tol_feasibility, 0):
                status = "converged"
                history.append((phi, radius, predicted, False))
                break
            if predicted <= 0.0:
                radius *= 0.25
                history.append((phi, radius, predicted, False))
                if radius < o.min_radius:
                    status = "stalled"
                    break
                continue
            x_new = project(pt.x + d[: self.p], n, self.free_mu)
            theta_new = [pt.theta[k] + d[self.p + self.offsets[k] : self.p + self.offsets[k + 1]]
                         for k in range(n)]
            trial = self.evaluate(x_new, theta_new)
            phi_new = trial.merit(rho, w_s, o.margin)
            ratio = (phi - phi_new) / predicted
            if o.second_order and ratio < o.expand_ratio:
                # the step moves along the linearised equilibrium manifold and leaves it by
                # its curvature (second order), which the L1 penalty charges in full (the
                # Maratos effect): one Newton step in theta at the trial design removes it
                better = self.evaluate(x_new, self.correction(trial))
                phi_better = better.merit(rho, w_s, o.margin)
                corrections += 1
                if phi_better < phi_new:
                    trial, phi_new = better, phi_better
                    ratio = (phi - phi_new) / predicted
            ok = bool(ratio > o.accept_ratio and math.isfinite(phi_new))
            if ratio < o.shrink_ratio or not math.isfinite(ratio):
                radius = 0.25 * min(radius, max(step, 1e-12))
            elif ratio > o.expand_ratio and not interior:
                radius = min(2.0 * radius, o.max_radius)
            history.append((phi, radius, predicted, ok))
            if ok:
                accepted += 1
                pt = trial
                lin = self.linearize(pt, self.duals if o.multipliers == "dual" else None)
                rho = max(rho, o.rho_factor * self.multiplier_bound(pt, lin))
                recent = [*recent[-o.progress_window :], pt]
                if (len(recent) > o.progress_window and pt.g_max <= 1e-7
                        and recent[0].g_max <= 1e-7):
                    w_now = min(o.stability_weight, 1e4 * max(pt.merit(rho, 0, o.margin), 1e-6))
                    old = recent[0].merit(rho, w_now, o.margin)
                    new = pt.merit(rho, w_now, o.margin)
                    if old - new <= o.tol_progress * new:
                        status = "converged"
                        break
            if radius < o.min_radius:
                status = "stalled"
                break
        mu, B = self.ctx.unpack(pt.x)
        return SimultaneousOutcome(point=pt, mu=mu, B=B, status=status, iterations=it,
                                   accepted=accepted, rho=rho, solve_time=solve_time,
                                   corrections=corrections,
                                   history=history)

    def verify(self, out: SimultaneousOutcome) -> SimultaneousOutcome:
        """Polish each step's equilibrium by Newton from the iterate's angles and check that
        the forward insertion of (mu, B) reaches them (the same branch)."""
        mu, B = out.mu, out.B
        polished = []
        for k, chain in enumerate(self.chains):
            eq = minimize(chain, out.point.theta[k], mu, B[k])
            polished.append(eq.theta)
        ins = self.ctx.insert(self.ctx.pack(mu, B))
        gap = max(float(np.max(np.abs(st.equilibrium.theta - th)))
                  for st, th in zip(ins.states, polished, strict=True))
        out.polished = polished
        out.inserted = [st.equilibrium.theta for st in ins.states]
        out.inserted_error = float(np.sum(self.evaluate(out.point.x, out.inserted).r ** 2))
        out.branch_gap = gap
        out.reached = gap <= BRANCH_TOL
        return out

    def run(
        self, x0: FloatArray, theta0: list[FloatArray], *, deadline: float = math.inf
    ) -> SimultaneousOutcome:
        """solve + verify; where the insertion lands on another branch, the SCP starts again
        from the inserted equilibria (a feasible start at the same design), at most
        ``opts.restarts`` times. Returns the run whose inserted shapes are closest (a run
        whose insertion reaches its equilibria first), its counts summed over the runs."""
        out = self.verify(self.solve(x0, theta0, deadline=deadline))
        best, total, accepted, solve_time, runs = out, out.iterations, out.accepted, \
            out.solve_time, 1
        while not out.reached and runs <= self.opts.restarts and time.perf_counter() < deadline:
            assert out.inserted is not None
            out = self.verify(self.solve(out.point.x, out.inserted, deadline=deadline))
            runs += 1
            total += out.iterations
            accepted += out.accepted
            solve_time += out.solve_time
            if (not out.reached, out.inserted_error) < (not best.reached, best.inserted_error):
                best = out
        best.iterations, best.accepted, best.solve_time, best.runs = total, accepted, \
            solve_time, runs
        return best


def _multipliers(Gth: FloatArray, rhs: FloatArray) -> FloatArray:
    """lambda with Gth^T lambda = rhs (least squares where Gth is singular)."""
    return np.linalg.lstsq(Gth.T, rhs, rcond=None)[0]


def simultaneous_design(
    problem: DesignProblem,
    opts: SimultaneousOptions | None = None,
    *,
    mu0: FloatArray | None = None,
    deadline: float = math.inf,
) -> SimultaneousOutcome:
    """One run from the rival's start (axial or mu0, least-squares fields, the desired
    shapes), verified by the forward insertion."""
    sim = SimultaneousProblem(problem, opts)
    x0, th0 = sim.start(mu0)
    return sim.run(x0, th0, deadline=deadline)


__all__ = [
    "BRANCH_TOL",
    "Linearization",
    "Point",
    "SimultaneousOptions",
    "SimultaneousOutcome",
    "SimultaneousProblem",
    "simultaneous_design",
]


class _Rows:
    """Constraint rows written into a dense buffer (the programs are small: a few hundred
    rows over a few hundred columns), dense blocks placed at column offsets; ``matrix``
    keeps the nonzeros."""

    def __init__(self, nv: int, capacity: int) -> None:
        self.m = 0
        self.A = np.zeros((capacity, nv))
        self.b: list[FloatArray] = []

    def add(self, blocks: list[tuple[int, FloatArray]], rhs: FloatArray) -> None:
        m = len(rhs)
        for c0, blk in blocks:
            self.A[self.m : self.m + m, c0 : c0 + blk.shape[1]] = blk
        self.b.append(np.asarray(rhs, dtype=np.float64))
        self.m += m

    def identity(self, c0: int, size: int, rhs: FloatArray, sign: float) -> None:
        idx = np.arange(size)
        self.A[self.m + idx, c0 + idx] = sign
        self.b.append(np.asarray(rhs, dtype=np.float64))
        self.m += size

    def rows(self) -> FloatArray:
        return self.A[: self.m]

    def rhs(self) -> FloatArray:
        return np.concatenate(self.b) if self.b else np.zeros(0)
