"""The residual models the SCP loop linearises: the paper's torques and the reached shapes.

Both work on the scaled design ``x = (mu_1 / C, ..., mu_n / C, B_1 / B_max, ..., B_n / B_max)``
(2 dim n entries, each vector's dim components in turn: dim = 2 in the plane, 3 in space)
and give an ``Evaluation``: the residual r, the stability
margin of every step (the merit needs both), and, once ``linearize``d, the Jacobian J and the
data of the linearised stability LMI of every step.

* ``TorqueResidual``: the paper's objective, the joint torques of every step at the
  *desired* shapes divided by the reference stiffness k (eq. 3 stacked), exactly bilinear in
  (mu, B); the stability LMI at the desired shapes.
* ``ReachedShapeResidual``: the shape actually reached, (centres of the equilibria found by
  the follow-the-leader insertion - desired centres) / (dl sqrt(L)), linearised by the
  implicit function theorem ``dtheta*/dx = -H^-1 d(dU/dtheta)/dx``; the stability LMI at the
  reached shapes with its *total* derivative (the shape's own sensitivity included). A trial
  point is evaluated cheaply, step by step, from the last accepted equilibria by an
  implicit-function predictor and a Newton corrector; ``confirm`` runs the full insertion
  (continuation, snap-through detection) on a point the loop wants to accept.

3-D (``Context.dim == 3``, a SpatialEnvironment): the same two models on the spatial chain.
The torque rows are the three components of every joint torque at the desired orientations
(built from the desired joint rotations, minimal-twist frames), again exactly bilinear; the
sensitivities are link-local (R_j -> R_j exp([delta_j]x), forward.equilibrium_sensitivity),
the centres move by dc_j/d delta_i = -w_ji h_i R_i [e_ins]x (w = 1 for i < j, 1/2 for i = j),
a trial point is predicted by rotating each link by its predicted delta and corrected by
spatial.equilibrium, and the stability data are the softest generalised modes of (joint
Hessian T^T H T, blockdiag K): out-of-plane bending and torsion modes with the in-plane ones.
The design moves only H's diagonal blocks (bilinearly); the reached shape's own motion enters
the LMI's total derivative through differences of V^T T^T H T V along each link rotation.

Stability data: per step, the ``r`` softest generalised modes V of (H_q, K) (K = diag of the
joint stiffnesses, V^T K V = I), so ``V^T H_q V = diag(lambda)`` and the LMI
``V^T H_q(x + d) V >= margin I`` linearises to ``diag(lambda) + A d >= margin I`` with
``A = d vec(V^T H_q V)/dx = (W (x) W)^T dh/dx`` (W = T V: H_q = K + T^T diag(h) T).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import lru_cache

import numpy as np
import scipy.linalg as sla

from . import _kernels
from . import _linearize_kernels as _lk
from .chain import Chain, Equilibrium, Tridiagonal, minimize
from .curvature import planar_step_curvature
from .forward import (
    DEFAULT_OPTIONS,
    ForwardOptions,
    Insertion,
    StepState,
    equilibrium_sensitivity,
    insert,
    make_shape,
    planar_sensitivity,
)
from .model import Environment, FloatArray, Tentacle, suffix_sum
from .path import DesiredPath, ObstacleLike, nearest_pairs, obstacle_clearances
from .result import Shape
from .spatial import (
    SpatialChain,
    SpatialEnvironment,
    SpatialEquilibrium,
    so3_exp,
    so3_log,
)
from .spatial import equilibrium as spatial_equilibrium

# [m] the optimisation aims this far beyond min_clearance: the penalty is exact but its
# linearisation is not, and a design that converges onto the bound from either side would
# touch by a micrometre; the assessment judges against min_clearance itself
CLEARANCE_BUFFER = 20e-6
CLEARANCE_ROWS = 8  # linearised clearance rows per step: its nearest link-obstacle pairs
_PAD = 1e12  # diagonal of the padding in batched eigenproblems: far above any real mode
_EIG_BUCKET = 8  # batched eigenproblems are padded to a multiple of this size
# a 3-D trial point's equilibria are followed from the accepted point's in this many pieces,
# in turn, before the trial is inserted instead (a trial the loop accepts is inserted anyway)
SPATIAL_PREDICT_PIECES: tuple[int, ...] = (1,)
# beyond this many links (the longest step's chain) the soft modes come from the tridiagonal
# pencil in theta, O(N) per mode, instead of dense eigenproblems, O(N^3) per step (measured:
# a call for the 32 steps of a 64-link chain, 85 ms -> 2.5 ms of CPU); the small chains keep
# the dense path, whose numbers their designs were tuned and tested on
TRIDIAGONAL_MODES_MIN_LINKS = 17


@dataclass(slots=True)
class Context:
    """Everything the residual models need, with the scaling of x."""

    tentacle: Tentacle
    environment: Environment | SpatialEnvironment
    desired: DesiredPath
    obstacles: tuple[ObstacleLike, ...]
    max_field: float  # [T]
    stability_rank: int
    min_clearance: float = 0.0  # [m] a link closer than this to an obstacle is a contact
    forward: ForwardOptions = DEFAULT_OPTIONS
    # linearised clearance constraints per step (the nearest obstacles), 0 without obstacles
    clearance_rows: int = field(default=-1)
    C: float = field(init=False)
    k_ref: float = field(init=False)
    chains: list[Chain] | list[SpatialChain] = field(init=False)
    dim: int = field(init=False)  # 2: the planar chain, 3: the spatial one

    def __post_init__(self) -> None:
        self.C = self.tentacle.moment_magnitude
        self.k_ref = self.tentacle.reference_stiffness
        n = self.tentacle.n_segments
        self.dim = 3 if isinstance(self.environment, SpatialEnvironment) else 2
        make = SpatialChain.at_step if self.dim == 3 else Chain.at_step
        self.chains = [make(self.tentacle, self.environment, k) for k in range(1, n + 1)]
        if self.clearance_rows < 0:
            self.clearance_rows = CLEARANCE_ROWS if self.obstacles else 0

    @property
    def n(self) -> int:
        return self.tentacle.n_segments

    @property
    def p(self) -> int:
        return 2 * self.dim * self.tentacle.n_segments

    def unpack(self, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Scaled x -> (mu (n, dim) [A m^2], B (n, dim) [T])."""
        n, dim = self.n, self.dim
        return (self.C * x[: dim * n].reshape(n, dim),
                self.max_field * x[dim * n :].reshape(n, dim))

    def pack(self, mu: FloatArray, B: FloatArray) -> FloatArray:
        return np.concatenate([(mu / self.C).ravel(), (B / self.max_field).ravel()])

    def ranks(self) -> list[int]:
        """Per step, the size of its stability block: at most the chain's modes (one per
        link in the plane, three in 3-D)."""
        per_link = 1 if self.dim == 2 else 3
        return [min(per_link * c.n_links, self.stability_rank) for c in self.chains]

    def insert(self, x: FloatArray) -> Insertion:
        mu, B = self.unpack(x)
        return insert(
            self.tentacle,
            self.environment,
            mu,
            B,
            self.obstacles,
            self.forward,
            min_clearance=self.min_clearance,
        )

    def scaled_columns(self, k: int, d_dmu: FloatArray, d_dB: FloatArray) -> FloatArray:
        """Derivatives w.r.t. (mu (rows, n, dim), B_k (rows, dim)) [per A m^2, per T] as
        columns of scaled x: (rows, p)."""
        rows = d_dmu.shape[0]
        n, dim = self.n, self.dim
        out = np.zeros((rows, 2 * dim * n))
        out[:, : dim * n] = d_dmu.reshape(rows, dim * n) * self.C
        c0 = dim * n + dim * k
        out[:, c0 : c0 + dim] = d_dB.reshape(rows, dim) * self.max_field
        return out


@dataclass(slots=True)
class Evaluation:
    """A residual model at scaled x: r (m,), the margins (n,) [-] of every step, the
    clearance violation, and after ``linearize`` the Jacobian J (m, 4n), the LMI data M0 (per
    step (r_k, r_k)) and A (per step (r_k^2, 4n)) and the clearance rows G, g.
    ``confirmed``: the values come from the full model (for the reached shapes: the full
    insertion, with continuation), not a cheap prediction."""

    x: FloatArray
    r: FloatArray
    margins: FloatArray
    bounds: FloatArray  # (n+1,) the rows of step k are bounds[k]:bounds[k+1]
    J: FloatArray | None = None
    M0: list[FloatArray] | None = None
    A: list[FloatArray] | None = None
    # clearance: the violation sum_k sum_oj max(0, target - c_koj) / dl [-] over link-obstacle
    # pairs (the merit's term,
    # target = min_clearance + CLEARANCE_BUFFER), and once linearised, per step (rows, 4n)
    # gradients G and values g of the nearest obstacles' scaled margins (c - target) / dl
    clearance_violation: float = 0.0
    G: list[FloatArray] | None = None
    g: list[FloatArray] | None = None
    confirmed: bool = True
    insertion: Insertion | None = None
    states: tuple[StepState, ...] | None = None
    sensitivities: list[FloatArray] | None = None  # per step dtheta/dx (N_k, 4n)
    # per step (4n, 4n) the exact curvature the Gauss-Newton model drops (planar reached
    # shapes, when the residual is asked for it: ``curvature.planar_step_curvature``)
    curvature: list[FloatArray] | None = None

    @property
    def shapes(self) -> tuple[Shape, ...] | None:
        return self.insertion.shapes if self.insertion is not None else None

    @property
    def linearized(self) -> bool:
        return self.J is not None


def soft_modes(
    stiffness: list[FloatArray], h: list[FloatArray], rank: int, *, compiled: bool = True
) -> list[tuple[FloatArray, FloatArray]]:
    """Per step, the ``rank`` softest generalised modes of (K + T^T diag(h) T, K).

    Returns (lambda (r,), V (N, r)) with V^T K V = I. The scaled Hessians
    K^-1/2 H_q K^-1/2 are padded with far-away modes to a few sizes (multiples of
    ``_EIG_BUCKET``) and each size handed to one batched symmetric eigensolver: one batch
    padded to the largest step would cost the longest chain's size cubed for every step
    (at 64 links, 2.5 times the bucketed cost). The batches are built by a compiled kernel
    (``_linearize_kernels.soft_mode_batch``: the same entries); ``compiled=False`` by the
    NumPy gathers below (its reference).
    """
    sizes = [len(k) for k in stiffness]
    if max(sizes) >= TRIDIAGONAL_MODES_MIN_LINKS:
        return tridiagonal_soft_modes(stiffness, h, rank)
    out: list[tuple[FloatArray, FloatArray] | None] = [None] * len(sizes)
    if compiled:
        off, buckets = _mode_buckets(tuple(sizes))
        h_all = np.concatenate(h).astype(np.float64, copy=False)
        k_all = np.concatenate(stiffness).astype(np.float64, copy=False)
        for P, members in buckets:
            batch = np.zeros((len(members), P, P))
            _lk.soft_mode_batch(h_all, k_all, off, members, P, _PAD, batch)
            w, U = np.linalg.eigh(batch)
            for b, i in enumerate(members.tolist()):
                N = sizes[i]
                r = min(rank, N)
                out[i] = (w[b, :r].copy(), U[b, :N, :r] / np.sqrt(stiffness[i])[:, None])
        return out  # type: ignore[return-value]
    padded = [min(max(sizes), _EIG_BUCKET * -(-N // _EIG_BUCKET)) for N in sizes]
    for P in sorted(set(padded)):
        members = [i for i, p in enumerate(padded) if p == P]
        # every member's scaled Hessian (s_max(a,b) + k_a [a = b]) r_a r_b at once, by
        # gathers fixed per bucket: the entries (and so the eigenpairs) of the step-by-step
        # construction, in a handful of calls
        pos, src, diag, ra, rc, pad = _bucket_gather(tuple(sizes[i] for i in members), P)
        s_all = np.concatenate([suffix_sum(h[i]) for i in members])
        k_all = np.concatenate([stiffness[i] for i in members])
        r_all = 1.0 / np.sqrt(k_all)
        vals = s_all[src]
        vals[diag] += k_all[src[diag]]
        batch = np.zeros((len(members), P, P))
        flat = batch.reshape(-1)
        flat[pos] = vals * r_all[ra] * r_all[rc]
        flat[pad] = _PAD
        w, U = np.linalg.eigh(batch)
        for b, i in enumerate(members):
            N = sizes[i]
            r = min(rank, N)
            V = U[b, :N, :r] / np.sqrt(stiffness[i])[:, None]
            out[i] = (w[b, :r].copy(), V)
    return out  # type: ignore[return-value]


def tridiagonal_soft_modes(
    stiffness: list[FloatArray], h: list[FloatArray], rank: int
) -> list[tuple[FloatArray, FloatArray]]:
    """``soft_modes`` by the pencil of tridiagonal matrices it is in theta.

    With w = T v (the modes' theta-space image) the generalised problem
    (K + T^T diag(h) T) v = lambda K v is (K_theta + diag(h)) w = lambda K_theta w, with
    K_theta = T^-T K T^-1 = tridiag(-k_{i+1}, k_i + k_{i+1}, -k_{i+1}) (the springs in the
    absolute angles; the last diagonal entry k_N): both tridiagonal, K_theta positive
    definite. Its lowest pairs cost O(N) each (``_kernels.pencil_lowest``); v = T^-1 w is a
    first difference, and W^T K_theta W = I is V^T K V = I.
    """
    out = []
    for k, hk in zip(stiffness, h, strict=True):
        N = len(k)
        r = min(rank, N)
        m = k.astype(np.float64, copy=True)
        m[:-1] += k[1:]
        c = -np.ascontiguousarray(k[1:], dtype=np.float64)
        w = np.empty(r)
        W = np.empty((N, r))
        _kernels.pencil_lowest(m + hk, c, m, c, r, w, W)
        V = W.copy()
        V[1:] -= W[:-1]
        out.append((w, V))
    return out


def lmi_data(
    modes: tuple[FloatArray, FloatArray], dh_dx: FloatArray, *, compiled: bool = True
) -> tuple[FloatArray, FloatArray]:
    """(M0 = diag(lambda), A = (W (x) W)^T dh/dx) of one step; dh_dx (N, 4n) scaled.
    The rows W (x) W by a compiled kernel (``_linearize_kernels.mode_outer``, the same
    numbers; ``compiled=False`` the NumPy expression), the product by BLAS."""
    w, V = modes
    if compiled and V.dtype == np.float64 and V.ndim == 2:
        r = V.shape[1]
        outer = np.empty((V.shape[0], r * r))
        _lk.mode_outer(np.ascontiguousarray(V), outer)
        return np.diag(w), outer.T @ dh_dx
    W = np.cumsum(V, axis=0)  # T V: the theta-space image of the soft modes
    N, r = W.shape
    outer = (W[:, :, None] * W[:, None, :]).reshape(N, r * r)
    return np.diag(w), outer.T @ dh_dx


def spatial_soft_modes(
    Hq: FloatArray, K_inv_half: FloatArray, rank: int
) -> tuple[FloatArray, FloatArray]:
    """The ``rank`` softest generalised modes of (Hq, blockdiag K) of a 3-D chain.

    Hq (3N, 3N) the Hessian in joint coordinates, K_inv_half (N, 3, 3) the blocks of
    K^-1/2. Returns (lambda (r,), V (3N, r)) with V^T blockdiag(K) V = I."""
    N = len(K_inv_half)
    S = np.zeros((N, 3, N, 3))
    S[np.arange(N), :, np.arange(N), :] = K_inv_half
    S = S.reshape(3 * N, 3 * N)
    r = min(rank, 3 * N)
    # only the r softest pairs (LAPACK's evx): measured 0.2 ms at 3N = 48 against 30 ms
    # for numpy's full decomposition on this machine
    w, U = _softest_pairs(S @ Hq @ S, r)
    return w, S @ U


@lru_cache(maxsize=64)
def _syevx_work(n: int) -> int:
    """LAPACK dsyevx's workspace for order n (scipy.linalg.eigh's own query)."""
    from scipy.linalg.lapack import _compute_lwork, get_lapack_funcs

    return int(_compute_lwork(get_lapack_funcs("syevx_lwork", (np.zeros(1),)), n, lower=True))


_SYEVX = sla.get_lapack_funcs("syevx", (np.zeros(1),))


def _softest_pairs(A: FloatArray, r: int) -> tuple[FloatArray, FloatArray]:
    """The r lowest eigenpairs of the symmetric A: the call ``sla.eigh(A, subset_by_index=
    [0, r - 1], driver="evx", check_finite=False)`` makes, with the same arguments (so the
    same numbers), without its checks and workspace query (a third of a 3-D linearisation's
    eigenproblem time at 3N = 24: they run per step of every evaluation)."""
    w, v, m, _, info = _SYEVX(A, range="I", il=1, iu=r, lower=1, compute_v=1,
                              lwork=_syevx_work(len(A)), overwrite_a=0)
    if info != 0 or m != r:
        return sla.eigh(A, subset_by_index=[0, r - 1], driver="evx", check_finite=False)
    return w[:r], v[:, :r]


def spatial_lmi_data(
    modes: tuple[FloatArray, FloatArray], T: FloatArray, dD_dx: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """(M0 = diag(lambda), A) of one 3-D step: V^T T^T H T V = W^T H W with W = T V (the
    modes in link-local coordinates), and the design moves only H's diagonal blocks, so
    A = sum_j (W_j (x) W_j)^T dD_j/dx. dD_dx (9N, p): d vec(D_j)/dx, scaled columns."""
    w, V = modes
    r = len(w)
    W = (T @ V).reshape(-1, 3, r)  # (N, 3, r)
    outer = (W[:, :, None, :, None] * W[:, None, :, None, :]).reshape(-1, r * r)
    return np.diag(w), outer.T @ dD_dx


def _k_inv_half(K: FloatArray) -> FloatArray:
    """K_j^-1/2 (N, 3, 3) of symmetric positive definite 3x3 blocks."""
    w, U = np.linalg.eigh(K)
    return np.einsum("jab,jb,jcb->jac", U, 1.0 / np.sqrt(w), U)


class _SpatialTorques:
    """The 3-D torque residual's data at the desired shapes (``TorqueResidual`` in 3-D).

    Per step, at the desired orientations R (from the desired joint rotations phi): the joint
    torques tau (N, 3) = c + sum M[., s, c, b] mu_sc B_b (bilinear: ``design_jacobians`` at unit
    fields), the Hessian in link-local coordinates H = H0 + blockdiag(D_j) with the magnetic
    blocks D_j bilinear too (``hessian_design_jacobians``), the transport T (delta = T eps) and
    the blocks of K^-1/2 for the generalised soft modes of (T^T H T, blockdiag K)."""

    def __init__(self, ctx: Context) -> None:
        L = ctx.tentacle.links_per_segment
        n = ctx.n
        zero = np.zeros((n, 3))
        self.c, self.M, self.H0, self.D2, self.T, self.Kih = [], [], [], [], [], []
        for k, chain in enumerate(ctx.chains):
            R = chain.orientations(ctx.desired.at_step(k + 1, L))
            self.c.append(chain.torques(R, zero, np.zeros(3)).ravel())
            jac = [chain.design_jacobians(R, zero, e) for e in np.eye(3)]
            N = chain.n_links
            # (3N, n, 3, 3): [row, s, c, b]
            self.M.append(np.stack([j[2] for j in jac], axis=-1).reshape(3 * N, n, 3, 3))
            self.H0.append(chain.evaluate(R, zero, np.zeros(3))[2].full())
            hj = [chain.hessian_design_jacobians(R, zero, e)[0] for e in np.eye(3)]
            self.D2.append(np.stack(hj, axis=-1).reshape(N, 9, n, 3, 3))
            self.T.append(chain.transport(R))
            self.Kih.append(_k_inv_half(chain.K))
        self.bounds = np.concatenate([[0], np.cumsum([len(c) for c in self.c])])

    def residual(self, ctx: Context, mu: FloatArray, B: FloatArray) -> FloatArray:
        return np.concatenate([
            (c + np.einsum("isab,sa,b->i", M, mu, B[k])) / ctx.k_ref
            for k, (c, M) in enumerate(zip(self.c, self.M, strict=True))
        ])

    def joint_hessian(self, k: int, mu: FloatArray, B: FloatArray) -> FloatArray:
        D = np.einsum("jesab,sa,b->je", self.D2[k], mu, B[k]).reshape(-1, 3, 3)
        H = self.H0[k].copy()
        N = len(D)
        Hv = H.reshape(N, 3, N, 3)
        Hv[np.arange(N), :, np.arange(N), :] += D
        T = self.T[k]
        return T.T @ H @ T

    def modes(
        self, k: int, mu: FloatArray, B: FloatArray, rank: int
    ) -> tuple[FloatArray, FloatArray]:
        return spatial_soft_modes(self.joint_hessian(k, mu, B), self.Kih[k], rank)


class TorqueResidual:
    """The paper's torques / k at the desired shapes, exactly bilinear in (mu, B).

    At a fixed shape every joint torque and every load curvature is ``c + sum_s mu_s^T M_s B``:
    the tensors are extracted once (the model's Jacobians are linear in B) and stacked over
    all steps, so an evaluation is a few tensor contractions. In 3-D (``ctx.dim == 3``) the
    rows are the three components of every joint torque (joint-local frames) and the
    stability data the 3-D soft modes (``_SpatialTorques``).
    """

    def __init__(self, ctx: Context) -> None:
        self.ctx = ctx
        self.spatial: _SpatialTorques | None = None
        # the soft modes of the last evaluated x (its bytes, the modes, the curvatures h and
        # dh/dmu they came from and dr/dB: ``linearize`` at that x reuses them)
        self._modes: tuple[bytes, list[tuple[FloatArray, FloatArray]],
                           tuple[FloatArray, FloatArray], FloatArray] | None = None
        # certificate._affine_map of these tensors (c, A, p), built on its first use: the
        # relaxation's start and the certificate of one design share it
        self.relaxation_affine: tuple[FloatArray, object, int] | None = None
        if ctx.dim == 3:
            self.spatial = _SpatialTorques(ctx)
            self.bounds = self.spatial.bounds
            return
        L = ctx.tentacle.links_per_segment
        n = ctx.n
        zero = np.zeros((n, 2))
        c, h0, M, Nc, step = [], [], [], [], []
        for k, chain in enumerate(ctx.chains):
            q = ctx.desired.at_step(k + 1, L)
            theta = np.cumsum(q)
            c.append(chain.torques(theta, zero, np.zeros(2)))
            alpha, beta = chain.loads(zero, np.zeros(2))
            h0.append(chain.load_curvature(theta, alpha, beta))
            jac = [chain.design_jacobians(theta, zero, e) for e in np.eye(2)]
            M.append(np.stack([j[0] for j in jac], axis=-1))  # (N, n, 2, 2): [i, s, a, b]
            Nc.append(np.stack([j[2] for j in jac], axis=-1))
            step.append(np.full(chain.n_links, k))
        self.c = np.concatenate(c)
        self.h0 = np.concatenate(h0)
        # flattened (m, 2n, 2) so that every contraction is one batched matrix product
        self.M = np.ascontiguousarray(np.concatenate(M).reshape(-1, 2 * n, 2))
        self.Nc = np.ascontiguousarray(np.concatenate(Nc).reshape(-1, 2 * n, 2))
        self.Mt = np.ascontiguousarray(self.M.transpose(0, 2, 1))
        self.Nct = np.ascontiguousarray(self.Nc.transpose(0, 2, 1))
        self.step = np.concatenate(step)
        self.bounds = np.concatenate([[0], np.cumsum([ch.n_links for ch in ctx.chains])])
        self.stiffness = [ch.stiffness for ch in ctx.chains]

    def _curvatures(self, mu: FloatArray, B: FloatArray) -> tuple[FloatArray, FloatArray]:
        Br = B[self.step]  # (m, 2) the field of each row's step
        dh_dmu = (self.Nc @ Br[:, :, None])[:, :, 0]  # (m, 2n)
        return self.h0 + dh_dmu @ mu.ravel(), dh_dmu

    def evaluate(self, x: FloatArray, near: Evaluation | None = None) -> Evaluation:  # noqa: ARG002
        ctx = self.ctx
        mu, B = ctx.unpack(x)
        if self.spatial is not None:
            sp = self.spatial
            margins = np.array([sp.modes(k, mu, B, 1)[0][0] for k in range(ctx.n)])
            return Evaluation(x=x, r=sp.residual(ctx, mu, B), margins=margins,
                              bounds=self.bounds)
        Br = B[self.step]
        dr_dB = self.Mt @ mu.ravel()  # (m, 2): the residual is affine in each row's field
        r = (self.c + np.einsum("ib,ib->i", dr_dB, Br)) / ctx.k_ref
        curvatures = self._curvatures(mu, B)
        h = curvatures[0]
        hs = [h[a:b] for a, b in zip(self.bounds[:-1], self.bounds[1:], strict=True)]
        # the LMI's modes, not the margin's alone: the same eigendecomposition, which
        # ``linearize`` at an accepted x then reuses instead of repeating it
        modes = soft_modes(self.stiffness, hs, ctx.stability_rank)
        self._modes = (x.tobytes(), modes, curvatures, dr_dB)
        return Evaluation(
            x=x, r=r, margins=np.array([m[0][0] for m in modes]), bounds=self.bounds
        )

    def confirm(self, ev: Evaluation) -> Evaluation:
        return ev

    def _linearize_spatial(self, ev: Evaluation) -> Evaluation:
        ctx, sp = self.ctx, self.spatial
        assert sp is not None
        mu, B = ctx.unpack(ev.x)
        Js, M0s, As = [], [], []
        for k in range(ctx.n):
            M = sp.M[k]
            dr_dmu = np.einsum("isab,b->isa", M, B[k]) / ctx.k_ref
            dr_dB = np.einsum("isab,sa->ib", M, mu) / ctx.k_ref
            Js.append(ctx.scaled_columns(k, dr_dmu, dr_dB))
            D2 = sp.D2[k]
            N = D2.shape[0]
            dD_dmu = np.einsum("jesab,b->jesa", D2, B[k]).reshape(9 * N, ctx.n, 3)
            dD_dB = np.einsum("jesab,sa->jeb", D2, mu).reshape(9 * N, 3)
            modes = sp.modes(k, mu, B, ctx.ranks()[k])
            M0, A = spatial_lmi_data(modes, sp.T[k], ctx.scaled_columns(k, dD_dmu, dD_dB))
            M0s.append(M0)
            As.append(A)
        rows = ctx.clearance_rows
        G = [np.zeros((rows, ctx.p)) for _ in range(ctx.n)]
        g = [np.ones(rows) for _ in range(ctx.n)]
        return replace(ev, J=np.vstack(Js), M0=M0s, A=As, G=G, g=g)

    def linearize(self, ev: Evaluation) -> Evaluation:
        if self.spatial is not None:
            return self._linearize_spatial(ev)
        ctx = self.ctx
        mu, B = ctx.unpack(ev.x)
        n, m = ctx.n, len(self.c)
        Br = B[self.step]
        dr_dmu = (self.M @ Br[:, :, None])[:, :, 0]  # (m, 2n)
        cached = self._modes
        if cached is not None and cached[0] == ev.x.tobytes():
            dr_dB = cached[3]  # evaluated at this very x, as the modes below
        else:
            cached = None
            dr_dB = self.Mt @ mu.ravel()
        J = np.zeros((m, 4 * n))
        J[:, : 2 * n] = dr_dmu.reshape(m, 2 * n) * (ctx.C / ctx.k_ref)
        cols = 2 * n + 2 * self.step
        rows = np.arange(m)
        J[rows, cols] = dr_dB[:, 0] * (ctx.max_field / ctx.k_ref)
        J[rows, cols + 1] = dr_dB[:, 1] * (ctx.max_field / ctx.k_ref)
        dh_dB = self.Nct @ mu.ravel()
        M0s, As = [], []
        if cached is not None:
            modes, (h, dh_dmu) = cached[1], cached[2]
        else:
            h, dh_dmu = self._curvatures(mu, B)
            hs = [h[a:b] for a, b in zip(self.bounds[:-1], self.bounds[1:], strict=True)]
            modes = soft_modes(self.stiffness, hs, ctx.stability_rank)
        # every row's scaled_columns at once (its step's field columns): the same products
        dh_all = np.zeros((m, 4 * n))
        dh_all[:, : 2 * n] = dh_dmu.reshape(m, 2 * n) * ctx.C
        dh_all[rows, cols] = dh_dB[:, 0] * ctx.max_field
        dh_all[rows, cols + 1] = dh_dB[:, 1] * ctx.max_field
        for k, (a, b) in enumerate(zip(self.bounds[:-1], self.bounds[1:], strict=True)):
            M0, A = lmi_data(modes[k], dh_all[a:b])
            M0s.append(M0)
            As.append(A)
        # the desired shapes do not move: their clearance is no constraint of this phase
        rows = ctx.clearance_rows
        G = [np.zeros((rows, 4 * n)) for _ in range(n)]
        g = [np.ones(rows) for _ in range(n)]
        return replace(ev, J=J, M0=M0s, A=As, G=G, g=g)


class ReachedShapeResidual:
    """(centres of the reached shapes - desired centres) / (dl sqrt(L)), all steps stacked.

    ``evaluate(x, near)``: with ``near`` (an accepted, linearised evaluation) the equilibria
    are predicted from its states by the implicit-function tangent and corrected by Newton,
    step by step; a step whose corrector fails or leaves its branch falls back to the full
    insertion. ``confirm`` runs the full insertion where the values were predicted.
    """

    def __init__(self, ctx: Context) -> None:
        self.ctx = ctx
        t = ctx.tentacle
        self.norm = t.segment_length * math.sqrt(t.links_per_segment)
        L = t.links_per_segment
        self.desired_centres = []
        for k in range(1, ctx.n + 1):
            pts = ctx.desired.points[: k * L + 1]
            self.desired_centres.append(0.5 * (pts[:-1] + pts[1:]))
        self.desired_flat = np.concatenate([c.ravel() for c in self.desired_centres])
        self.bounds = np.concatenate(
            [[0], np.cumsum([ctx.dim * len(c) for c in self.desired_centres])]
        )
        self.full_insertions = 0
        self.predictions = 0
        # linearize also computes each step's exact curvature (planar, no dipole term)
        self.curvature = False
        # the planar steps' chains packed for the compiled iteration (_linearize_kernels);
        # None on the 3-D chain and with a dipole term (the NumPy code then runs)
        packed = _lk.PackedChains(ctx.chains) if ctx.dim == 2 else None
        self._packed = packed if packed is not None and not packed.dipole else None
        # False runs the NumPy reference of the compiled paths (tests)
        self.compiled = True

    def _residual(self, centres: list[FloatArray]) -> FloatArray:
        return (np.concatenate([c.ravel() for c in centres]) - self.desired_flat) / self.norm

    def _violation(self, points: list[FloatArray]) -> float:
        """sum over steps, links and obstacles of max(0, target - clearance) / dl: every
        link-obstacle pair, as the subproblem's rows are (the nearest pairs)."""
        ctx = self.ctx
        if not ctx.obstacles:
            return 0.0
        total = 0.0
        for p in points:
            c = obstacle_clearances(p, ctx.tentacle.radius, ctx.obstacles)
            total += float(np.sum(np.maximum(0.0, ctx.min_clearance + CLEARANCE_BUFFER - c)))
        return total / ctx.tentacle.segment_length

    def evaluate(self, x: FloatArray, near: Evaluation | None = None) -> Evaluation:
        if near is not None and near.states is not None and near.sensitivities is not None:
            ev = self._predict(x, near)
            if ev is not None:
                return ev
        return self._full(x)

    def _full(self, x: FloatArray) -> Evaluation:
        ins = self.ctx.insert(x)
        self.full_insertions += 1
        centres = [s.centres for s in ins.shapes]
        margins = np.array([st.margin for st in ins.states])
        return Evaluation(
            x=x,
            r=self._residual(centres),
            margins=margins,
            bounds=self.bounds,
            clearance_violation=self._violation([s.points for s in ins.shapes]),
            confirmed=True,
            insertion=ins,
            states=ins.states,
        )

    def _predict(self, x: FloatArray, near: Evaluation) -> Evaluation | None:
        ctx = self.ctx
        mu, B = ctx.unpack(x)
        dx = x - near.x
        opts = ctx.forward
        followed: list[tuple[StepState, Equilibrium]] = []
        self.predictions += 1
        if ctx.dim == 3:
            for k, (st, dd) in enumerate(zip(near.states, near.sensitivities, strict=True)):
                eq = None
                for pieces in SPATIAL_PREDICT_PIECES:
                    eq = spatial_follow(ctx, st, dd, near.x, x, k, pieces)
                    if eq is not None:
                        break
                if eq is None:
                    return None
                followed.append((st, eq))
            return self._tracked_evaluation(x, followed)
        if self._compiled_states(near):
            return self._follow_compiled(x, near, (1,), x)
        for k, (st, dth) in enumerate(zip(near.states, near.sensitivities, strict=True)):
            pred = st.equilibrium.theta + dth @ dx
            if not np.all(np.isfinite(pred)):
                return None
            eq = minimize(st.chain, pred, mu, B[k], opts.newton)
            if not (
                eq.converged
                and eq.positive_definite
                and float(np.max(np.abs(eq.theta - pred))) <= opts.corrector_tol
            ):
                return None
            followed.append((st, eq))
        return self._tracked_evaluation(x, followed)

    def _compiled_states(self, ev: Evaluation) -> bool:
        """Whether ev's planar states can take the compiled kernels: packed chains (no
        dipole term), the steps' full chains and tridiagonal Hessians."""
        pk = self._packed
        if pk is None or not self.compiled or ev.states is None:
            return False
        for k, st in enumerate(ev.states):
            eq = st.equilibrium
            if (eq.hessian.dense is not None
                    or len(eq.theta) != pk.off[k + 1] - pk.off[k]):  # type: ignore[union-attr]
                return False
        return True

    def _follow_compiled(
        self, x: FloatArray, near: Evaluation, pieces: tuple[int, ...], x_last: FloatArray
    ) -> Evaluation | None:
        """The planar trial x followed from ``near`` by the compiled kernel
        (``_linearize_kernels.follow``): every step in 1 piece, the steps it cannot follow
        in the next count of ``pieces``, and so on; the last piece's design is ``x_last``
        (the NumPy paths' own expression of x). None where a step cannot be followed; else
        the unconfirmed evaluation ``_tracked_evaluation`` makes of the same equilibria."""
        ctx, pk = self.ctx, self._packed
        assert pk is not None and near.states is not None and near.sensitivities is not None
        opts = ctx.forward
        nw = opts.newton
        n, M = ctx.n, pk.M
        states = near.states
        theta = np.concatenate([st.equilibrium.theta for st in states])
        dx = x - near.x
        theta_out = np.empty(M)
        hd_out = np.empty(M)
        stats = np.zeros((n, _lk.STATS))
        centres = np.empty((M, 2))
        pts = np.empty((M + n, 2))
        active = np.ones(n, dtype=np.bool_)
        for P in pieces:
            # per step, as the NumPy paths form it (one stacked product rounds differently)
            piece = dx / P
            step = np.concatenate([dth @ piece for dth in near.sensitivities])
            run = active.copy()
            start = theta
            for j in range(1, P + 1):
                # the piece's design as _follow_pieces forms it
                xj = x_last if j == P else near.x + (j / P) * dx
                mu, B = ctx.unpack(xj)
                bB = pk.moment_field(mu, B, None if run.all() else run)
                _lk.follow(start, step, run, pk.off, xj, bB, n, ctx.C, ctx.max_field,
                           pk.fraction, pk.segment, pk.lever, pk.g_along, pk.g_across,
                           pk.k_ref, pk.grav_scale, pk.stiffness, pk.bend_diag, pk.bend_off,
                           pk.h, pk.ex, pk.ey, nw.gradient_tol, nw.max_newton, nw.max_step,
                           nw.step_tol, opts.corrector_tol, theta_out, hd_out, stats,
                           centres, pts)
                run &= stats[:, _lk.ST_OK] > 0.5
                if not run.any():
                    break
                start = theta_out
            # a step is done where all its pieces were followed
            active &= ~run
            if not active.any():
                break
        if active.any():
            return None
        # one copy of the fields, each state's its own row of it (as B[k].copy() was)
        fields = ctx.unpack(x)[1].copy()
        off = pk.off.tolist()
        rows = stats.tolist()
        out_states: list[StepState] = []
        for k, st in enumerate(states):
            a, b = off[k], off[k + 1]
            sk = rows[k]
            eq = Equilibrium(
                theta=theta_out[a:b],
                gradient_norm=sk[_lk.ST_GN],
                converged=sk[_lk.ST_CONV] > 0.5,
                positive_definite=sk[_lk.ST_PD] > 0.5,
                iterations=int(sk[_lk.ST_IT]),
                energy=sk[_lk.ST_U],
                hessian=Tridiagonal(hd_out[a:b], st.chain._bend_off),  # type: ignore[union-attr]
                escaped_saddle=sk[_lk.ST_SADDLE] > 0.5,
            )
            # lambda_min left to be computed if ever read (StepState.min_eigenvalue)
            out_states.append(StepState(st.chain, eq, fields[k], False, sk[_lk.ST_MARGIN]))
        violation = self._violation(
            [pts[off[k] + k : off[k + 1] + k + 1] for k in range(n)]) if ctx.obstacles else 0.0
        return Evaluation(
            x=x,
            r=(centres.ravel() - self.desired_flat) / self.norm,
            margins=stats[:, _lk.ST_MARGIN].copy(),
            bounds=self.bounds,
            clearance_violation=violation,
            confirmed=False,
            states=tuple(out_states),
        )

    def _tracked_evaluation(
        self, x: FloatArray, followed: list[tuple[StepState, Equilibrium]]
    ) -> Evaluation:
        """The (unconfirmed) evaluation at x of equilibria followed step by step from an
        earlier evaluation's states: each (that step's earlier state, its new equilibrium)."""
        B = self.ctx.unpack(x)[1]
        centres, margins, points = [], [], []
        states: list[StepState] = []
        spatial = self.ctx.dim == 3
        for k, (st, eq) in enumerate(followed):
            if spatial:  # the margin alone: the state's lambda_min is computed if ever read
                margin = st.chain.stability_margin(eq.R, eq.hessian)
                states.append(StepState(st.chain, eq, B[k].copy(), False, margin))
            else:
                margin, lam = st.chain.stability(eq.hessian)
                states.append(StepState(st.chain, eq, B[k].copy(), False, margin, lam))
            d, p = st.chain.kinematics(eq.R if spatial else eq.theta)
            centres.append(p[:-1] + 0.5 * st.chain.h[:, None] * d)
            points.append(p)
            margins.append(margin)
        return Evaluation(
            x=x,
            r=self._residual(centres),
            margins=np.array(margins),
            bounds=self.bounds,
            clearance_violation=self._violation(points),
            confirmed=False,
            states=tuple(states),
        )

    def confirm(self, ev: Evaluation) -> Evaluation:
        return ev if ev.confirmed else self._full(ev.x)

    def shapes_of(self, ev: Evaluation) -> tuple[Shape, ...]:
        """The Shapes of a confirmed evaluation."""
        if ev.insertion is None:
            ev = self._full(ev.x)
        return ev.insertion.shapes  # type: ignore[union-attr]

    def _linearize_spatial(self, ev: Evaluation) -> Evaluation:
        """The 3-D linearisation: the link-local sensitivities d delta/dx of every reached
        equilibrium (implicit function theorem), the centres' Jacobian through them
        (dc_j/d delta_i = -w_ji h_i R_i [e_ins]x), and the stability LMI's total derivative:
        the design's own (bilinear) part on the Hessian's diagonal blocks and the shape's
        part, V^T Hq V along each link rotation by central differences, through d delta/dx."""
        ctx = self.ctx
        mu, B = ctx.unpack(ev.x)
        Js, M0s, As, sens = [], [], [], []
        G_all: list[FloatArray] = []
        g_all: list[FloatArray] = []
        for k, st in enumerate(ev.states or ()):
            chain, eq = st.chain, st.equilibrium
            N = chain.n_links
            s = equilibrium_sensitivity(chain, eq, mu, B[k]) if st.margin > 0 else None
            if s is None:
                dd = np.zeros((3 * N, ctx.p))
            else:
                dd = ctx.scaled_columns(k, s[0].reshape(3 * N, ctx.n, 3), s[1].reshape(3 * N, 3))
            sens.append(dd)
            R = eq.R
            _, pts = chain.kinematics(R)
            col, dc = chain.centre_jacobian(R)
            Js.append(dc @ dd / self.norm)
            Gk, gk = self._clearance_rows(pts, col, dd)
            G_all.append(Gk)
            g_all.append(gk)
            # the LMI at the reached shape
            H = eq.hessian
            lam, V = spatial_soft_modes(chain.joint_hessian(R, H), chain.k_inv_half,
                                        ctx.ranks()[k])
            T = chain.transport(R)
            dD_dmu, dD_dB = chain.hessian_design_jacobians(R, mu, B[k])
            partial = ctx.scaled_columns(k, dD_dmu.reshape(9 * N, ctx.n, 3),
                                         dD_dB.reshape(9 * N, 3))
            M0, A = spatial_lmi_data((lam, V), T, partial)
            if s is not None:
                A = A + chain.projected_hessian_shape_derivative(R, mu, B[k], V) @ dd
            M0s.append(M0)
            As.append(A)
        return replace(
            ev, J=np.vstack(Js), M0=M0s, A=As, sensitivities=sens, G=G_all, g=g_all
        )

    def linearize(self, ev: Evaluation) -> Evaluation:
        ctx = self.ctx
        ev = self.confirm(ev)
        if ctx.dim == 3:
            return self._linearize_spatial(ev)
        mu, B = ctx.unpack(ev.x)
        if not (self.curvature or ev.states is None) and self._compiled_states(ev):
            return self._linearize_compiled(ev, mu, B)
        Js, M0s, As, sens, dh_all, h_all = [], [], [], [], [], []
        G_all: list[FloatArray] = []
        g_all: list[FloatArray] = []
        states = ev.states or ()
        curv: list[FloatArray] | None = (
            [] if self.curvature and not any(st.chain.dipole_interaction for st in states)
            else None
        )
        for k, st in enumerate(states):
            chain, eq = st.chain, st.equilibrium
            N = chain.n_links
            # one load Jacobian for the sensitivity and the curvature's total derivative, and
            # the shape and the loads' curvature, cos and sin of the angles taken once
            dG_db, dG_dB, dh_db, dh_dB, d, pts, h, G = chain.linearization_terms(
                eq.theta, mu, B[k])
            s = planar_sensitivity(chain, eq, dG_db, dG_dB) if st.margin > 0 else None
            # no implicit derivative at an unstable or singular point: the ratio test then
            # judges steps on the true insertion alone
            dth = np.zeros((N, ctx.p)) if s is None else ctx.scaled_columns(k, s[0], s[1])
            sens.append(dth)
            # c_j = sum_{i<j} h_i d_i + h_j/2 d_j:  dc_j/dtheta_i = h_i perp(d_i) (i < j),
            # half of it for i = j
            col = np.empty((N, 2))  # h_i perp(d_i)
            col[:, 0] = chain.h * -d[:, 1]
            col[:, 1] = chain.h * d[:, 0]
            Gk, gk = self._clearance_rows(pts, col, dth)
            G_all.append(Gk)
            g_all.append(gk)
            # (j, xy, i), formed in that order: no transposed copy
            dc_dth = (_centre_weights(N)[:, None, :] * col.T[None, :, :]).reshape(2 * N, N)
            Js.append(dc_dth @ dth / self.norm)
            # total derivative of the load curvature h_j(theta_j(x), x):
            # dh_j/dtheta_j = -(alpha_j sin theta_j - beta_j cos theta_j) = -G_j
            dh_dmu = np.zeros((N, ctx.n, 2))
            dh_dmu[np.arange(N), chain.segment] = chain.fraction[:, None] * dh_db
            dh_x = ctx.scaled_columns(k, dh_dmu, dh_dB)
            dh = dh_x - G[:, None] * dth
            h_all.append(h)
            dh_all.append(dh)
            if curv is not None:
                a, b = int(ev.bounds[k]), int(ev.bounds[k + 1])
                Sk = None if s is None else planar_step_curvature(
                    chain, eq, mu, B[k], ev.r[a:b], dth, dc_dth, dh_x, self.norm, ctx.C,
                    ctx.max_field, k)
                curv.append(np.zeros((ctx.p, ctx.p)) if Sk is None else Sk)
        modes = soft_modes([st.chain.stiffness for st in states], h_all, ctx.stability_rank)
        for k in range(len(states)):
            M0, A = lmi_data(modes[k], dh_all[k])
            M0s.append(M0)
            As.append(A)
        return replace(
            ev, J=np.vstack(Js), M0=M0s, A=As, sensitivities=sens, G=G_all, g=g_all,
            curvature=curv,
        )

    def _linearize_compiled(self, ev: Evaluation, mu: FloatArray, B: FloatArray) -> Evaluation:
        """``linearize``'s planar branch (without the exact curvature) by the compiled kernel
        ``_linearize_kernels.linearize``: the same quantities, every step in one call."""
        ctx, pk = self.ctx, self._packed
        assert pk is not None and ev.states is not None
        states = ev.states
        n, M, p = ctx.n, pk.M, ctx.p
        theta = np.concatenate([st.equilibrium.theta for st in states])
        hd = np.concatenate([st.equilibrium.hessian.diag for st in states])  # type: ignore[union-attr]
        stable = np.array([st.margin > 0 for st in states], dtype=np.bool_)
        dth = np.zeros((M, p))
        dh = np.zeros((M, p))
        h = np.empty(M)
        pts = np.empty((M + n, 2))
        col = np.empty((M, 2))
        _lk.linearize(theta, hd, pk.bend_off, pk.off, stable, pk.fraction, pk.segment, pk.h,
                      pk.lever, pk.g_along, pk.g_across, pk.ex, pk.ey, mu, B,
                      pk.moment_field(mu, B), ctx.C, ctx.max_field, dth, dh, h, pts, col)
        off = pk.off
        dc = np.empty(pk.dc_size)
        _lk.centre_weights(col, off, dc)
        J = np.empty((2 * M, p))
        sens, hs, G_all, g_all, M0s, As = [], [], [], [], [], []
        pos = 0
        for k in range(n):
            a, b = off[k], off[k + 1]
            N = b - a
            sens.append(dth[a:b])
            hs.append(h[a:b])
            # the centres' Jacobian by linearize's own product, per step (see
            # _linearize_kernels): dc_dth (2N, N) @ dtheta/dx, divided by norm below
            np.matmul(dc[pos : pos + 2 * N * N].reshape(2 * N, N), dth[a:b],
                      out=J[2 * a : 2 * b])
            pos += 2 * N * N
            if ctx.clearance_rows:
                Gk, gk = self._clearance_rows(pts[a + k : b + k + 1], col[a:b], dth[a:b])
            else:
                Gk, gk = np.zeros((0, p)), np.ones(0)
            G_all.append(Gk)
            g_all.append(gk)
        J /= self.norm
        modes = soft_modes([st.chain.stiffness for st in states], hs, ctx.stability_rank)
        for k in range(n):
            M0, A = lmi_data(modes[k], dh[off[k] : off[k + 1]])
            M0s.append(M0)
            As.append(A)
        return replace(
            ev, J=J, M0=M0s, A=As, sensitivities=sens, G=G_all, g=g_all, curvature=None
        )

    def _clearance_rows(
        self, points: FloatArray, col: FloatArray, dth: FloatArray, count: int | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """Gradients (rows, 4n) and values (rows,) of the nearest obstacles' scaled margins;
        with ``count``, only the first ``count`` rows are filled (the rest as unused rows).

        The nearest point of link j is P = p_j + t (p_j+1 - p_j) (position-indexed joints
        p_0 = 0); dp_i/dtheta_l = h_l perp(d_l) for l < i, and the clearance moves by
        normal . dP (the nearest point's parameter t is stationary or at a bound). In 3-D
        ``col`` is (N, 3, 3), the link-local d(h_l d_l)/d delta_l, and ``dth`` is d delta/dx.
        """
        ctx = self.ctx
        rows = ctx.clearance_rows
        G = np.zeros((rows, ctx.p))
        g = np.ones(rows)
        if rows == 0:  # no obstacles: nothing to look for
            return G, g
        dl = ctx.tentacle.segment_length
        want = rows if count is None else min(count, rows)
        for i, pair in enumerate(nearest_pairs(points, ctx.tentacle.radius, ctx.obstacles, want)):
            j = pair.link
            # dP/dtheta_l = (sum over the joints' links before the point) of col_l
            weight = np.zeros(len(col))
            weight[:j] = 1.0
            weight[j] = pair.t
            if col.ndim == 3:
                dP_dth = (weight[:, None, None] * col).transpose(1, 0, 2).reshape(3, -1)
            else:
                dP_dth = (weight[:, None] * col).T  # (2, N)
            G[i] = pair.normal @ dP_dth @ dth / dl
            g[i] = (pair.clearance - ctx.min_clearance - CLEARANCE_BUFFER) / dl
        return G, g


@lru_cache(maxsize=256)
def _mode_buckets(sizes: tuple[int, ...]) -> tuple[FloatArray, list[tuple[int, FloatArray]]]:
    """For the compiled ``soft_modes``: the steps' offsets in the packed arrays and, per
    padded size P (ascending), the steps padded to it (read-only, shared)."""
    off = np.zeros(len(sizes) + 1, dtype=np.int64)
    off[1:] = np.cumsum(np.array(sizes, dtype=np.int64))
    top = max(sizes)
    padded = [min(top, _EIG_BUCKET * -(-N // _EIG_BUCKET)) for N in sizes]
    buckets = []
    for P in sorted(set(padded)):
        members = np.array([i for i, p in enumerate(padded) if p == P], dtype=np.int64)
        members.flags.writeable = False
        buckets.append((P, members))
    off.flags.writeable = False
    return off, buckets


@lru_cache(maxsize=256)
def _bucket_gather(sizes: tuple[int, ...], P: int) -> tuple[FloatArray, ...]:
    """For ``soft_modes``' batch of chains of ``sizes`` links padded to P: the flat batch
    positions of every chain's (N, N) block, row-major; for each the index of its suffix sum
    s_max(a,b) in the members' concatenated sums (on the diagonal also that of k_a in the
    concatenated stiffnesses); the diagonal mask; the indices of r_a and r_b; and the
    padding's diagonal positions (read-only, shared)."""
    pos, src, diag, ra, rc, pad = [], [], [], [], [], []
    off = 0
    for b, N in enumerate(sizes):
        idx, later = _outer_max(N)
        base = b * P * P
        pos.append((base + idx[:, None] * P + idx[None, :]).ravel())
        src.append((off + later).ravel())
        diag.append(np.eye(N, dtype=bool).ravel())
        ra.append(np.repeat(off + idx, N))
        rc.append(np.tile(off + idx, N))
        extra = np.arange(N, P)
        pad.append(base + extra * P + extra)
        off += N
    out = tuple(np.concatenate(v) for v in (pos, src, diag, ra, rc, pad))
    for a in out:
        a.flags.writeable = False
    return out


@lru_cache(maxsize=128)
def _outer_max(N: int) -> tuple[FloatArray, FloatArray]:
    """(arange(N), max(a, b) for every entry (a, b) of an N x N matrix), read-only."""
    idx = np.arange(N)
    later = np.maximum.outer(idx, idx)
    idx.flags.writeable = later.flags.writeable = False
    return idx, later


@lru_cache(maxsize=64)
def _centre_weights(N: int) -> FloatArray:
    """(N, N) dc_j/d(h_i perp d_i): 1 for i < j, 1/2 for i = j (read-only, shared)."""
    tri = np.tril(np.ones((N, N)), -1) + 0.5 * np.eye(N)
    tri.flags.writeable = False
    return tri


def spatial_follow(
    ctx: Context,
    st: StepState,
    dd: FloatArray,
    x0: FloatArray,
    x: FloatArray,
    k: int,
    pieces: int,
) -> SpatialEquilibrium | None:
    """Step k's equilibrium ``st`` (at the design x0) followed to the design x in ``pieces``
    equal pieces, each predicted by its link-local sensitivity ``dd`` (3N, p) (taken as that
    of every piece's start: the pieces are short) and corrected by ``spatial_corrector``;
    None where a piece cannot be followed. One piece is the plain predictor-corrector."""
    opts = ctx.forward
    dx = x - x0
    step = (dd @ (dx if pieces == 1 else dx / pieces)).reshape(-1, 3)
    R = st.equilibrium.R
    eq = None
    for j in range(1, pieces + 1):
        mu, B = ctx.unpack(x if j == pieces else x0 + (j / pieces) * dx)
        eq = spatial_corrector(st.chain, R, step, mu, B[k], opts)
        if eq is None:
            return None
        R = eq.R
    return eq


def spatial_corrector(
    chain: SpatialChain,
    R: FloatArray,
    delta: FloatArray,
    mu: FloatArray,
    B: FloatArray,
    opts: ForwardOptions,
) -> SpatialEquilibrium | None:
    """The 3-D predictor-corrector of one step: the orientations R (N, 3, 3) of ``chain``
    rotated link by link by the predicted delta (N, 3), then Newton (spatial.equilibrium);
    None when the corrector fails, lands on a non-minimum or further than
    ``opts.corrector_tol`` [rad] from the prediction (another branch)."""
    if not np.all(np.isfinite(delta)):
        return None
    R_pred = R @ so3_exp(delta)
    newton = opts.newton
    eq = spatial_equilibrium(
        chain, chain.joint_rotations(R_pred), mu, B, gradient_tol=newton.gradient_tol,
        max_newton=newton.max_newton, max_step=newton.max_step,
    )
    if not (eq.converged and eq.positive_definite):
        return None
    moved = so3_log(np.swapaxes(R_pred, 1, 2) @ eq.R)
    if float(np.max(np.linalg.norm(moved, axis=1))) > opts.corrector_tol:
        return None
    return eq


def shapes_with_obstacles(ctx: Context, ev: Evaluation) -> tuple[Shape, ...]:
    """The Shapes of an evaluation's states (clearances included), for predicted ones too."""
    if ev.insertion is not None:
        return ev.insertion.shapes
    mu, B = ctx.unpack(ev.x)
    out = []
    for k, st in enumerate(ev.states or ()):
        shape, _, _ = make_shape(
            k + 1,
            st.chain,
            st.equilibrium,
            mu,
            B[k],
            snapped=st.snapped,
            obstacles=ctx.obstacles,
            min_clearance=ctx.min_clearance,
            stability_tol=ctx.forward.stability_tol,
        )
        out.append(shape)
    return tuple(out)


__all__ = [
    "Context",
    "Evaluation",
    "ReachedShapeResidual",
    "TorqueResidual",
    "lmi_data",
    "soft_modes",
    "spatial_corrector",
    "spatial_follow",
    "spatial_lmi_data",
    "spatial_soft_modes",
    "tridiagonal_soft_modes",
]
