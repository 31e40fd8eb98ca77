"""The convex subproblem of one SCP iteration: built once per size in cvxpy (DPP), solved fast.

Unknowns are scaled [-]: ``mu_s / C`` and ``B_k / B_max`` stacked as
``x = (mu_1, ..., mu_n, B_1, ..., B_n)`` (2 dim n entries: dim = 2 in the plane, 3 in
space, each vector's dim components in turn); ``d`` is the step.

    minimize    ||t + R d||_2^2 + w_t sum_s t_s + w_s sum_k sigma_k + w_c sum xi + w_d ||d||^2
    subject to  ||d||_inf <= radius                               (trust region)
                ||mu_s + d_mu_s||_2 <= 1                           (relaxed |mu_s| = C, disk / ball)
                u_s . (mu_s + d_mu_s) >= c_s - t_s,  t_s >= 0      (pulls mu back to the circle)
                ||B_k + d_B_k||_2 <= 1                             (|B(k)| <= B_max)
                ||B_{k+1} + d_B_{k+1} - B_k - d_B_k||_2 <= delta  (optional field-change bound)
                S_k(d) = M0_k + A_k[d] + (sigma_k - margin) I >= 0  (linearised stability, per step)
                0 <= sigma_k <= sigma_max_k                        (stability slack)
                g_ki + G_ki d + xi_ki >= 0,  xi >= 0              (linearised clearance, per step)
                d_mu_s = 0 for fixed segments                      (gauge / tip-driven baseline)

``R, t`` come from a QR factorisation of the linearised residual ``r + J d`` that keeps its
structure: step k's residual depends on the moments and on B_k alone, so with the field
columns eliminated first, step by step, R = [[R_B, S], [0, R_mu]] with R_B block diagonal
(one upper-triangular dim x dim block per step) and R_mu upper triangular (``block_qr``). The
Gauss-Newton Hessian R^T R is then an arrowhead, which the solver factorises at the cost of
the moments' block alone; a dense R would make every interior-point iteration cubic in the
unknowns. There are 2 dim n rows whatever the residual's length, so one compiled problem
serves every residual model.
``M0_k = diag(lambda)`` holds the ``r_k`` softest generalised eigenvalues of the step-k
Hessian against the joint stiffnesses and ``A_k`` the derivative of the Hessian projected on
those modes, so the LMI is the linearised condition "margin <= lambda_min"; it is exact for
a chain of at most ``r_k`` links and acts on the softest modes of longer ones. A 1x1 block is
a linear inequality and a 2x2 block the second-order cone ``a + c >= ||(a - c, 2b)||``
(exactly the PSD condition); larger blocks are PSD cones. ``sigma_max_k`` is the current
violation of step k, so a step that is stable (in the linearisation) stays so and an
unstable one may not get worse; the slack keeps every subproblem feasible (d = 0 is).
The clearance rows are each step's nearest obstacles: the margin (c - min_clearance) / dl of
the link nearest each, with its gradient (the reached shape's sensitivity included); their
slack is an exact penalty, so a subproblem is always feasible yet never buys error with
contact. The residual and stability models see the free moments' steps along the circle only
(``tangential``): moving into the disk gains them nothing, so the relaxation's chord costs
only the pull back to the circle (weight ``w_t`` relative to the merit), and projecting the
step back onto the circle changes the merit at second order only. In 3-D the same holds with
the sphere |mu_s| = C and its tangent plane, the disks become balls, and the stability LMI
acts on the 3-D soft modes (out-of-plane bending and torsion included).

Every datum is a ``cp.Parameter`` and the problem is DPP. cvxpy compiles it once per size;
its compiled affine map from the parameters to Clarabel's data (P, q, A, b) is extracted
then (``ParameterMap``), and each iteration only evaluates that map (three sparse
mat-vecs) and updates the data of one persistent Clarabel solver, which keeps its symbolic
factorisation. With the OSQP backend the subproblem must be a QP: the disks become regular
polygons (circumscribed for the relaxed magnetisation, inscribed for the field bound, so
|B| <= B_max still holds; in 3-D, polyhedra: ``polyhedron_normals``) and the LMI becomes
its diagonal (each soft mode's Rayleigh quotient linearised), a necessary condition of it,
compiled the same way for OSQP's (P, q, A, l, u) and solved by a fresh OSQP instance each
time (see ``_solve_osqp``); a QP that OSQP does not solve to its tolerance is handed, the
same data, to Clarabel (``SubproblemSolution.fallback``, docs/solver.md).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import math
import os
import tempfile
import time
from dataclasses import dataclass, field
from enum import StrEnum
from functools import lru_cache
from pathlib import Path

import clarabel
import cvxpy as cp
import numpy as np
import osqp
import scipy.sparse as sp

from . import _linearize_kernels as _lk
from .errors import SubproblemSolveError
from .model import FloatArray

_log = logging.getLogger(__name__)

POLYGON_SIDES = 16
# From this many segments a 2x2 stability block enters the compiled problem as its cone's
# three rows (S00 - S11, S01 + S10, S00 + S11), each a parameter of its own, instead of a
# reshaped 2x2 expression indexed entry by entry: the same cone, but cvxpy's
# canonicalisation of the indexed form needed memory growing as n^3.6 (measured 456 vs
# 46 MiB at n = 24, about 16 GiB by extrapolation at n = 64, where it refused designs).
# Below it the form the small designs were tuned and tested on is kept (same numbers).
SOC_ROWS_MIN_SEGMENTS = 9
_EMPTY_F = np.zeros(0)  # planar_parameters's M0 and A where the cone rows replace them
_EMPTY_I = np.zeros(0, dtype=np.int64)
# From this many segments ``block_qr`` factorises each step on its own rows and columns
# (``_block_qr_trimmed``): measured (CPU, 2 links per segment) 1.0 -> 2.3 ms at n = 16
# (slower: one LAPACK call per step), 13.6 -> 11.0 ms at n = 32, 90 -> 57 ms at n = 64
TRIMMED_QR_MIN_SEGMENTS = 32
_DIRECT_SOLVER = "qdldl"


class Backend(StrEnum):
    CLARABEL = "clarabel"
    OSQP = "osqp"


class Accuracy(StrEnum):
    """How exactly the convex subproblem is solved: ``rough`` early in a run (the step only
    has to be good enough for the ratio test), ``fine`` near convergence."""

    ROUGH = "rough"
    FINE = "fine"


_TOLERANCE = {Accuracy.ROUGH: 1e-5, Accuracy.FINE: 1e-8}
# a first-order method: rough solves two orders looser than the interior point's (early
# steps need a direction, not digits; tighter ones cost OSQP tens of thousands of
# iterations on these ill-conditioned QPs), fine ones tight enough for an exact design;
# an iteration cap well short of convergence at 1e-7 (measured on scenarios A-E: 20k
# iterations cost 10-20 s a design, 4k gives the same designs in a third of it)
_OSQP_TOLERANCE = {Accuracy.ROUGH: 1e-3, Accuracy.FINE: 1e-7}
_OSQP_MAX_ITER = 4_000


def rough_tolerance(backend: Backend) -> float:
    """The relative accuracy [-] of a rough solve (its gap and feasibility tolerances) on
    ``backend``: what a caller may assume of a rough solve's objective, in units of the
    subproblem's scale (the current merit)."""
    return (_OSQP_TOLERANCE if backend is Backend.OSQP else _TOLERANCE)[Accuracy.ROUGH]


@dataclass(frozen=True, slots=True)
class SubproblemKey:
    """What fixes the structure of a compiled subproblem.

    ranks: per step, the size of its stability block (min(links outside, stability rank)).
    dim: 2 (the plane) or 3; left out of the key's repr, so a planar key names the same
    cache entry it always did (``_cache_path`` adds it for 3-D).
    """

    n_segments: int
    ranks: tuple[int, ...]
    backend: Backend
    has_field_change: bool
    clearance_rows: int = 0
    dim: int = field(default=2, repr=False)


@lru_cache(maxsize=4)
def _triu(dim: int) -> tuple[np.ndarray, np.ndarray]:
    """The upper triangle of a dim x dim block, row by row: (0,0), (0,1), (1,1) in 2-D
    (read-only arrays, shared: every iteration asks for them)."""
    iu = np.triu_indices(dim)
    for a in iu:
        a.flags.writeable = False
    return iu


@lru_cache(maxsize=64)
def _below_diagonal(rows: int, cols: int) -> np.ndarray:
    """The mask of the entries below the diagonal of a (rows, cols) block (read-only,
    cached per size: ``np.triu`` builds it anew on every call)."""
    mask = np.tri(rows, cols, k=-1, dtype=bool)
    mask.flags.writeable = False
    return mask


def _triangle(a: FloatArray) -> FloatArray:
    """``np.triu(a)`` over the last two axes, with the mask cached per size (the same
    selection, so the same numbers to the bit)."""
    return np.where(_below_diagonal(*a.shape[-2:]), 0.0, a)


def _householder(a: FloatArray) -> FloatArray:
    """LAPACK's geqrf of ``a`` (stacked over leading axes) as ``np.linalg.qr`` computes it:
    R in the upper triangle, the reflectors below it. ``np.linalg.qr(a, mode="r")`` is
    ``np.triu`` of its first min(m, n) rows; the callers take the triangle only where they
    read entries below the diagonal (a mask per size instead of one per call)."""
    h, _tau = np.linalg.qr(a, mode="raw")
    return np.swapaxes(h, -1, -2)


@lru_cache(maxsize=4)
def polyhedron_normals(dim: int) -> tuple[FloatArray, float]:
    """Outward unit normals F (m, dim) of the polygon (2-D) or polyhedron (3-D) that stands
    for the unit disk / ball in the OSQP form, and the cosine c of their covering angle: the
    polytope {F x <= 1} contains the unit ball, {F x <= c} lies inside it (a direction is at
    most the covering angle from its nearest normal), and c is the radius of the ball
    inscribed in the latter. 2-D: POLYGON_SIDES regular sides, c = cos(pi / sides); 3-D: the
    42 vertices of a once-subdivided icosahedron, c from its spherical Voronoi vertices."""
    if dim == 2:
        ang = 2 * math.pi * np.arange(POLYGON_SIDES) / POLYGON_SIDES
        return np.stack([np.cos(ang), np.sin(ang)], axis=1), math.cos(math.pi / POLYGON_SIDES)
    from scipy.spatial import SphericalVoronoi

    g = (1.0 + math.sqrt(5.0)) / 2.0
    V = np.array([[-1, g, 0], [1, g, 0], [-1, -g, 0], [1, -g, 0], [0, -1, g], [0, 1, g],
                  [0, -1, -g], [0, 1, -g], [g, 0, -1], [g, 0, 1], [-g, 0, -1], [-g, 0, 1]],
                 dtype=np.float64)
    V /= np.linalg.norm(V, axis=1, keepdims=True)
    near = np.isclose(V @ V.T, float(np.max((V @ V.T)[~np.eye(12, dtype=bool)])))
    mids = [V[i] + V[j] for i, j in zip(*np.nonzero(np.triu(near, 1)), strict=True)]
    F = np.vstack([V, np.array(mids)])
    F /= np.linalg.norm(F, axis=1, keepdims=True)
    sv = SphericalVoronoi(F)
    # a Voronoi vertex is a point of the sphere furthest from every normal near it
    c = float(np.min(np.max(sv.vertices @ F.T, axis=1)))
    return F, c * (1.0 - 1e-12)


@dataclass(slots=True)
class LeastSquaresModel:
    """||r + J d||^2 = ||tB + R_B d_B + S d_mu||^2 + ||tm + Rm d_mu||^2 + const (block_qr).

    dn = dim n; RB (n, dim (dim + 1) / 2) holds each step's upper-triangular dim x dim block
    row by row (2-D: R_B[2k, 2k], R_B[2k, 2k+1], R_B[2k+1, 2k+1])."""

    tB: FloatArray  # (dn,)
    RB: FloatArray  # (n, dim (dim + 1) / 2)
    S: FloatArray  # (dn, dn)
    tm: FloatArray  # (dn,)
    Rm: FloatArray  # (dn, dn) upper triangular

    @property
    def dim(self) -> int:
        return 2 if self.RB.shape[1] == 3 else 3

    def residual(self, d: FloatArray) -> tuple[FloatArray, FloatArray]:
        n, dim = len(self.RB), self.dim
        dmu, dB = d[: dim * n], d[dim * n :].reshape(n, dim)
        yB = self.tB + self.S @ dmu
        if dim == 2:  # the loop below, written out (the same sums in the same order)
            RB = self.RB
            yB[0::2] += RB[:, 0] * dB[:, 0] + RB[:, 1] * dB[:, 1]
            yB[1::2] += RB[:, 2] * dB[:, 1]
            return yB, self.tm + self.Rm @ dmu
        iu = _triu(dim)
        for a in range(dim):
            terms = [self.RB[:, c] * dB[:, b] for c, (a_, b) in enumerate(zip(*iu, strict=True))
                     if a_ == a]
            total = terms[0]
            for t in terms[1:]:
                total = total + t
            yB[a::dim] += total
        return yB, self.tm + self.Rm @ dmu

    def value(self, d: FloatArray) -> float:
        yB, ym = self.residual(d)
        return float(yB @ yB + ym @ ym)

    def zero_value(self) -> float:
        return float(self.tB @ self.tB + self.tm @ self.tm)


def block_qr(
    J: FloatArray, r: FloatArray, bounds: FloatArray, n: int, dim: int = 2
) -> LeastSquaresModel:
    """The structured QR of ``r + J d`` (see the module docstring).

    J (m, 2 dim n) with columns (mu_1..mu_n, B_1..B_n); the rows of step k are
    ``bounds[k]:bounds[k+1]`` and have no entries in the other steps' field columns. The
    steps' dim-column factorisations run as one batched QR (steps padded with zero rows).
    """
    p2 = dim * n
    if n >= TRIMMED_QR_MIN_SEGMENTS:
        return _block_qr_trimmed(J, r, bounds, n, dim)
    sizes = np.diff(bounds).astype(np.int64)
    m_max = max(int(sizes.max()), dim)
    # per step: [J_B (dim columns) | J_mu (dim n) | r], zero-padded to m_max rows
    blocks = np.zeros((n, m_max, dim + 1 + p2))
    for k in range(n):
        a, b = int(bounds[k]), int(bounds[k + 1])
        blocks[k, : b - a, :dim] = J[a:b, p2 + dim * k : p2 + dim * k + dim]
        blocks[k, : b - a, dim : dim + p2] = J[a:b, :p2]
        blocks[k, : b - a, dim + p2] = r[a:b]
    # the triangular factor of [J_B | J_mu | r] alone: its first dim rows are the pivots
    # [R_B | S | tB], the rest an orthogonal image of the rows beyond them (all the second
    # stage needs); no Q is formed (at n = 32 forming it was most of the factorisation)
    # the triangular factor's rows read below are on or above its diagonal, but for the
    # tail's, taken as a triangle (_householder)
    R = _householder(blocks)  # (n, m_max, dim + 1 + dim n)
    R = R[:, : min(R.shape[1], R.shape[2])]
    iu = _triu(dim)
    RB = R[:, iu[0], iu[1]]  # (n, dim (dim + 1) / 2): every step's triangle, row by row
    # a step with fewer rows than dim has fewer pivots: its remaining rows are zero
    S = R[:, :dim, dim : dim + p2].reshape(p2, p2)
    tB = R[:, :dim, dim + p2].reshape(p2)
    tail = _triangle(R[:, dim:, dim:])  # rows beyond the pivots: they see the moments only
    rows = tail.shape[0] * tail.shape[1]
    rest = np.zeros((rows + p2, p2 + 1))
    rest[:rows] = tail.reshape(rows, p2 + 1)
    R2 = _householder(rest)
    return LeastSquaresModel(tB=tB, RB=RB, S=S, tm=R2[:p2, p2].copy(),
                             Rm=_triangle(R2[:p2, :p2]))


def _block_qr_trimmed(
    J: FloatArray, r: FloatArray, bounds: FloatArray, n: int, dim: int
) -> LeastSquaresModel:
    """``block_qr`` for long chains: each step factorised on its own rows and on the moment
    columns up to its last nonzero one (step k sees the k segments outside: the padded
    batch does about four times the arithmetic), and the second stage on the rows that
    can be nonzero only. The same model up to round-off (and the signs of R's rows)."""
    p2 = dim * n
    iu = _triu(dim)
    RB = np.zeros((n, len(iu[0])))
    S = np.zeros((p2, p2))
    tB = np.zeros(p2)
    tails = []
    for k in range(n):
        a, b = int(bounds[k]), int(bounds[k + 1])
        Jmu = J[a:b, :p2]
        used = np.flatnonzero(np.any(Jmu != 0.0, axis=0))
        c = int(used[-1]) + 1 if len(used) else 0
        block = np.zeros((max(b - a, dim), dim + c + 1))
        block[: b - a, :dim] = J[a:b, p2 + dim * k : p2 + dim * k + dim]
        block[: b - a, dim : dim + c] = Jmu[:, :c]
        block[: b - a, dim + c] = r[a:b]
        # np.linalg.qr(block, mode="r") without its per-call mask (the same R to the bit)
        R = _triangle(_householder(block)[: min(block.shape)])
        RB[k] = R[iu]
        S[dim * k : dim * k + dim, :c] = R[:dim, dim : dim + c]
        tB[dim * k : dim * k + dim] = R[:dim, dim + c]
        if R.shape[0] > dim:
            tail = np.zeros((R.shape[0] - dim, p2 + 1))
            tail[:, :c] = R[dim:, dim : dim + c]
            tail[:, p2] = R[dim:, dim + c]
            tails.append(tail)
    rest = np.vstack([*tails, np.zeros((p2, p2 + 1))])
    R2 = _householder(rest)  # (only R2's first p2 rows are read: its triangle below)
    return LeastSquaresModel(tB=tB, RB=RB, S=S, tm=R2[:p2, p2].copy(), Rm=_triangle(R2[:p2, :p2]))


@dataclass(slots=True)
class SubproblemData:
    """Numerical data of one iteration (scaled units)."""

    model: LeastSquaresModel
    mu: FloatArray  # (n, dim) current scaled magnetisation
    B: FloatArray  # (n, dim) current scaled fields
    free_mu: FloatArray  # (n,) 1 where mu_s may move, 0 where fixed
    M0: list[FloatArray]  # per step (r_k, r_k): diag of the softest generalised eigenvalues
    A: list[FloatArray]  # per step (r_k * r_k, p): d vec(V^T H V) / d x, scaled by 1 / K
    radius: float
    margin: float
    field_change: float  # scaled bound on |B_{k+1} - B_k|
    w_stability: float  # weight of the stability slack, in the merit's own units
    w_circle: float  # weight of the pull back to the circle, in the merit's own units
    G: list[FloatArray] | None = None  # per step (rows, p) clearance-margin gradients
    g: list[FloatArray] | None = None  # per step (rows,) scaled clearance margins
    w_clearance: float = 0.0  # weight of the clearance slack, in the merit's own units
    scale: float = 1.0  # the objective is divided by this (the current merit)


@dataclass(slots=True)
class SubproblemSolution:
    status: str
    d: FloatArray
    model_value: float  # objective at d, without the constant the QR dropped
    zero_value: float  # objective at d = 0 (with the best t, sigma for it)
    # True when OSQP stopped short (iteration cap or inaccurate) and Clarabel solved the
    # same QP instead (``Subproblem._solve_osqp``)
    fallback: bool = False


def tangential(
    M: FloatArray, mu: FloatArray, free_mu: FloatArray, *, compiled: bool = True
) -> FloatArray:
    """M with every free moment's columns projected on the circle's tangent there (in 3-D,
    the sphere's tangent plane, I - u u^T).

    A model that could gain by shrinking a moment (moving into the disk) would predict
    decreases the projection back onto the circle then takes away; with the moment columns
    restricted to the tangent (u_perp u_perp^T), radial moves are worth nothing to the
    residual and stability models, so the relaxation's chord costs only the small pull back
    to the circle, and the model is exact to first order along the circle.

    The planar case runs a compiled kernel (``_linearize_kernels.tangential``, the same
    numbers); ``compiled=False`` the NumPy expression below (its reference).
    """
    n, dim = mu.shape
    if dim == 3:
        U3 = mu / np.maximum(np.linalg.norm(mu, axis=1, keepdims=True), 1e-12)
        out = M.copy()
        trip = M[:, : 3 * n].reshape(M.shape[0], n, 3)
        radial = (trip * U3[None, :, :]).sum(axis=2)
        proj = trip - radial[:, :, None] * U3[None, :, :]
        fixed = free_mu <= 0
        proj[:, fixed, :] = trip[:, fixed, :]
        out[:, : 3 * n] = proj.reshape(M.shape[0], 3 * n)
        return out
    if compiled and M.dtype == np.float64 and M.ndim == 2 and M.shape[1] >= 2 * n:
        out = np.empty_like(M, order="C")
        _lk.tangential(np.ascontiguousarray(M), np.ascontiguousarray(mu, dtype=np.float64),
                       np.ascontiguousarray(free_mu, dtype=np.float64), out)
        return out
    U = mu / np.maximum(np.linalg.norm(mu, axis=1, keepdims=True), 1e-12)
    T = np.stack([-U[:, 1], U[:, 0]], axis=1) * (free_mu > 0)[:, None]  # (n, 2) tangents
    out = M.copy()
    pairs = M[:, : 2 * n].reshape(M.shape[0], n, 2)
    along = (pairs * T[None, :, :]).sum(axis=2)  # the columns' tangential components
    proj = along[:, :, None] * T[None, :, :]
    fixed = free_mu <= 0
    proj[:, fixed, :] = pairs[:, fixed, :]
    out[:, : 2 * n] = proj.reshape(M.shape[0], 2 * n)
    return out


def stability_violation(M0: list[FloatArray], margin: float) -> FloatArray:
    """max(0, margin - lambda_min(M0_k)) per step: the least sigma_k that d = 0 needs
    (M0_k is diagonal: the soft modes' eigenvalues)."""
    return np.array([max(0.0, margin - float(M.diagonal().min())) for M in M0])


def _stability_violation_flat(
    m0: FloatArray, diag: FloatArray, starts: FloatArray, margin: float
) -> FloatArray:
    """``stability_violation`` from the stacked vec(M0_k) ``m0``: ``diag`` the positions of
    every block's diagonal in it, ``starts`` each block's first diagonal entry in those. The
    same minima and the same max(0, .) (NaN and -0 give 0, as Python's max does)."""
    v = margin - np.minimum.reduceat(m0[diag], starts)
    return np.where(v > 0.0, v, 0.0)


class ParameterMap:
    """cvxpy's compiled affine map from parameter values to Clarabel's (P, q, A, b).

    Extracted once from ``Problem.get_problem_data``: the problem data is
    ``reduced_mat @ [parameter values, 1]`` laid out on a fixed sparsity pattern, so each
    iteration is three sparse mat-vecs and an index gather (no re-canonicalisation, no
    parameter validation). The layout matches ``get_problem_data(cp.CLARABEL)`` exactly
    (tests/unit/test_subproblem.py checks it). Parameters and variables are known by name,
    not by cvxpy's per-process ids, so a map can be stored on disk and loaded into another
    process that builds the same problem (``save``/``load``).
    """

    _ARRAYS = ("A_gather", "A_indices", "A_indptr", "b_rows", "b_gather",
               "P_gather", "P_indices", "P_indptr")
    _SPARSE = ("RA", "RP", "Q")
    _rows: tuple | None = None  # _apply_compiled's layout, built on first use

    @classmethod
    def compile(cls, problem: cp.Problem, solver: str = cp.CLARABEL) -> ParameterMap:
        """Canonicalise ``problem`` (every parameter must have a value) for ``solver``
        (Clarabel, or OSQP for the QP form) and extract its map."""
        data, _, _ = problem.get_problem_data(solver, enforce_dpp=True)
        pp = data["param_prob"]
        names = {prm.id: prm.name() for prm in problem.parameters()}
        var_names = {var.id: var.name() for var in problem.variables()}
        self = cls()
        self.n_var = int(pp.x.size)
        self.n_param = int(pp.total_param_size)
        self.columns = {
            names[pid]: (int(col), int(pp.param_id_to_size[pid]))
            for pid, col in pp.param_id_to_col.items()
            if pid != -1
        }
        self.const_col = int(pp.param_id_to_col[-1])
        # the problem's own variables (canonicalisation adds unnamed ones of its own)
        self.var_offset = {
            var_names[vid]: int(col) for vid, col in pp.var_id_to_col.items() if vid in var_names
        }
        dims = data["dims"]
        if dims.exp or dims.p3d:  # pragma: no cover - construction bug
            raise SubproblemSolveError("unexpected cone type in the subproblem")
        self.cones = (int(dims.zero), int(dims.nonneg), tuple(map(int, dims.soc)),
                      tuple(map(int, dims.psd)))

        rA = pp.reduced_A
        rA.cache()
        self.RA = sp.csr_array(rA.reduced_mat)
        ind, ptr, shape = rA.problem_data_index
        self.m = int(shape[0])
        # the positions of A's and b's entries in the mapped values, via a numbered pattern
        pattern = sp.csc_array((np.arange(len(ind)) + 1.0, ind, ptr), shape=shape)
        A_pat = sp.csc_array(pattern[:, : self.n_var])
        A_pat.sort_indices()
        self.A_gather = A_pat.data.astype(np.int64) - 1
        self.A_indices, self.A_indptr = A_pat.indices.copy(), A_pat.indptr.copy()
        b_pat = sp.csc_array(pattern[:, [self.n_var]])
        self.b_rows = b_pat.indices.copy()
        self.b_gather = b_pat.data.astype(np.int64) - 1

        rP = pp.reduced_P
        rP.cache()
        self.RP = sp.csr_array(rP.reduced_mat)
        indP, ptrP, shapeP = rP.problem_data_index
        P_pat = sp.csc_array(sp.triu(sp.csc_array((np.arange(len(indP)) + 1.0, indP, ptrP),
                                                  shape=shapeP)))
        P_pat.sort_indices()
        self.P_gather = P_pat.data.astype(np.int64) - 1
        self.P_indices, self.P_indptr = P_pat.indices.copy(), P_pat.indptr.copy()
        self.Q = sp.csr_array(pp.q)
        return self

    def save(self, path: Path, label: dict[str, object] | None = None) -> None:
        """Write the map as one ``.npz`` (no pickles), atomically: a reader sees all or none.
        ``label`` (JSON) is stored with it, to say what it is without loading it."""
        arrays: dict[str, np.ndarray] = {k: getattr(self, k) for k in self._ARRAYS}
        for k in self._SPARSE:
            mat = sp.csr_array(getattr(self, k))
            arrays[f"{k}_data"], arrays[f"{k}_indices"] = mat.data, mat.indices
            arrays[f"{k}_indptr"], arrays[f"{k}_shape"] = mat.indptr, np.array(mat.shape)
        meta = {
            "n_var": self.n_var, "n_param": self.n_param, "const_col": self.const_col,
            "m": self.m, "columns": self.columns, "var_offset": self.var_offset,
            "cones": self.cones, "label": label or {},
        }
        arrays["meta"] = np.array(json.dumps(meta))
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as fh:
                np.savez(fh, **arrays)
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise

    @classmethod
    def load(cls, path: Path) -> ParameterMap:
        """Read a map written by ``save``. Raises OSError/ValueError/KeyError if unreadable."""
        self = cls()
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            for k in cls._ARRAYS:
                setattr(self, k, z[k])
            for k in cls._SPARSE:
                shape = tuple(int(v) for v in z[f"{k}_shape"])
                setattr(self, k, sp.csr_array(
                    (z[f"{k}_data"], z[f"{k}_indices"], z[f"{k}_indptr"]), shape=shape))
        self.n_var, self.n_param = int(meta["n_var"]), int(meta["n_param"])
        self.const_col, self.m = int(meta["const_col"]), int(meta["m"])
        self.columns = {k: (int(c), int(n)) for k, (c, n) in meta["columns"].items()}
        self.var_offset = {k: int(v) for k, v in meta["var_offset"].items()}
        zero, nonneg, soc, psd = meta["cones"]
        self.cones = (int(zero), int(nonneg), tuple(soc), tuple(psd))
        return self

    def vector(self, values: dict[str, FloatArray]) -> FloatArray:
        """The parameter vector of cvxpy's map (values by parameter name), column-major."""
        pv = np.zeros(self.n_param + 1)
        for name, value in values.items():
            col, size = self.columns[name]
            pv[col : col + size] = np.asarray(value, dtype=np.float64).ravel(order="F")
        pv[self.const_col] = 1.0
        return pv

    def apply(
        self, pv: FloatArray, *, compiled: bool = True
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """(P data (upper triangle, CSC order), q, A data (CSC order), b) for Clarabel.
        Compiled: only the gathered rows of the three products, each summed as scipy's
        ``csr_matvec`` sums it (``_linearize_kernels.csr_rows``: the same numbers to the bit,
        without scipy's per-product checks and the rows nothing reads); ``compiled=False``:
        the sparse products (its reference)."""
        if compiled:
            return self._apply_compiled(pv)
        flat_A = self.RA @ pv
        A_data = -flat_A[self.A_gather]  # cvxpy's A x + b in K  ->  Clarabel's A x + s = b
        b = np.zeros(self.m)
        b[self.b_rows] = flat_A[self.b_gather]
        P_data = (self.RP @ pv)[self.P_gather]
        q = (self.Q @ pv)[: self.n_var]
        return P_data, q, A_data, b

    def _apply_compiled(
        self, pv: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        rows = self._rows
        if rows is None:
            rows = self._rows = self._row_layout()
        (RA, A_rows, b_rows_A), (RP, P_rows), (Q, q_rows) = rows
        x = np.ascontiguousarray(pv, dtype=np.float64)
        A_data = np.empty(A_rows.size)
        _lk.csr_rows(*RA, x, A_rows, -1.0, A_data)
        b_vals = np.empty(b_rows_A.size)
        _lk.csr_rows(*RA, x, b_rows_A, 1.0, b_vals)
        b = np.zeros(self.m)
        b[self.b_rows] = b_vals
        P_data = np.empty(P_rows.size)
        _lk.csr_rows(*RP, x, P_rows, 1.0, P_data)
        q = np.empty(q_rows.size)
        _lk.csr_rows(*Q, x, q_rows, 1.0, q)
        return P_data, q, A_data, b

    def _row_layout(self) -> tuple[tuple, ...]:
        """For ``_apply_compiled``: each product's CSR arrays (int64 indices, float64 data)
        and the rows read from it."""
        def csr(mat: sp.csr_array) -> tuple[FloatArray, FloatArray, FloatArray]:
            mat = sp.csr_array(mat)
            return (mat.indptr.astype(np.int64), mat.indices.astype(np.int64),
                    np.ascontiguousarray(mat.data, dtype=np.float64))

        idx = lambda a: np.ascontiguousarray(a, dtype=np.int64)  # noqa: E731
        return ((csr(self.RA), idx(self.A_gather), idx(self.b_gather)),
                (csr(self.RP), idx(self.P_gather)),
                (csr(self.Q), np.arange(self.n_var, dtype=np.int64)))

    def matrices(
        self, pv: FloatArray
    ) -> tuple[sp.csc_matrix, FloatArray, sp.csc_matrix, FloatArray]:
        P_data, q, A_data, b = self.apply(pv)
        P = sp.csc_matrix((P_data, self.P_indices, self.P_indptr), shape=(self.n_var, self.n_var))
        A = sp.csc_matrix((A_data, self.A_indices, self.A_indptr), shape=(self.m, self.n_var))
        return P, q, A, b


class Subproblem:
    """See the module docstring; build through `get_subproblem` so it is compiled once."""

    def __init__(self, key: SubproblemKey) -> None:
        self.key = key
        n, dim = key.n_segments, key.dim
        if dim not in (2, 3):
            raise SubproblemSolveError(f"a subproblem is planar or 3-D, not dim = {dim}")
        self.dim = dim
        p = 2 * dim * n
        self.p = p
        self.ranks = list(key.ranks)
        is_qp = key.backend is Backend.OSQP
        F, inscribed = polyhedron_normals(dim)
        # the largest |B| / B_max every iterate may have: the OSQP polytope's inscribed ball
        self.field_bound = inscribed if is_qp else 1.0
        if len(self.ranks) != n or min(self.ranks) < 1:
            raise SubproblemSolveError("one stability block of size >= 1 per step is needed")

        p2 = dim * n
        n_tri = dim * (dim + 1) // 2
        self.tB = cp.Parameter(p2, name="tB")
        self.RB = cp.Parameter((n, n_tri), name="RB")
        self.S = cp.Parameter((p2, p2), name="S")
        self.tm = cp.Parameter(p2, name="tm")
        iu = np.triu_indices(p2)
        self._triu = iu
        self.Rm = cp.Parameter(len(iu[0]), name="Rm")  # the upper triangle, row by row
        # a constant selection makes the triangle's structural zeros visible to cvxpy
        select = sp.csc_matrix(
            (np.ones(len(iu[0])), (iu[0] * p2 + iu[1], np.arange(len(iu[0])))),
            shape=(p2 * p2, len(iu[0])),
        )
        Rm_mat = cp.reshape(select @ self.Rm, (p2, p2), order="C")
        # the state and the small data go in few, stacked parameters
        self.state = cp.Parameter((3 * n, dim), name="state")  # rows: mu, u = mu/|mu|, B
        self.c = cp.Parameter(n, name="c")
        self.free = cp.Parameter(n, nonneg=True, name="free_mu")
        self.sigma_max = cp.Parameter(n, nonneg=True, name="sigma_max")
        # knobs: trust radius, field-change bound, stability margin, and the weights of the
        # circle term, the stability slack and the step regulariser (all scaled, see solve)
        self.knobs = cp.Parameter(7, nonneg=True, name="knobs")
        delta, margin = self.knobs[1], self.knobs[2]  # knobs[0] is the trust radius
        w_t, w_s, w_d, w_c = self.knobs[3], self.knobs[4], self.knobs[5], self.knobs[6]
        mu0, U, B0 = self.state[:n], self.state[n : 2 * n], self.state[2 * n :]
        self.w_d = 1e-8

        d = cp.Variable(p, name="d")
        # plain variables with explicit sign constraints: cvxpy replaces variables that carry
        # attributes, and their columns in the compiled data are needed after the solve
        t = cp.Variable(n, name="t")
        sigma = cp.Variable(n, name="sigma")
        self.d, self.t, self.sigma = d, t, sigma
        dmu = cp.reshape(d[:p2], (n, dim), order="C")
        dB = cp.reshape(d[p2:], (n, dim), order="C")
        mu_new = mu0 + dmu
        B_new = B0 + dB

        cons = [cp.norm(d, "inf") <= self.knobs[0], t >= 0, sigma >= 0, sigma <= self.sigma_max]
        fixed = 1.0 - self.free  # a fixed segment's mu step is scaled by 1 and must vanish
        cons.append(cp.multiply(cp.hstack([fixed] * dim),
                                cp.hstack([dmu[:, i] for i in range(dim)])) == 0)
        cons.append(cp.sum(cp.multiply(U, dmu), axis=1) + self.c >= 1.0 - t)
        if is_qp:
            # F (m, dim) outward normals: circumscribed for mu, inscribed for B
            cons.append(mu_new @ F.T <= 1.0)
            cons.append(B_new @ F.T <= inscribed)
        else:
            cons.append(cp.norm(mu_new, 2, axis=1) <= 1.0)
            cons.append(cp.norm(B_new, 2, axis=1) <= 1.0)
        if key.has_field_change and n > 1:
            dBk = B_new[1:] - B_new[:-1]
            if is_qp:
                cons.append(dBk @ F.T <= delta * inscribed)
            else:
                cons.append(cp.norm(dBk, 2, axis=1) <= delta)

        # every step's reduced LMI, stacked: rows offs[k]:offs[k+1] hold step k's vec(M0)
        self.offs = np.concatenate([[0], np.cumsum([r * r for r in self.ranks])])
        self.M0all = cp.Parameter(int(self.offs[-1]), name="M0")
        # Step k's Hessian depends only on the moments of the k segments outside (the first
        # dim k entries of x) and on B_k: only those columns of its LMI Jacobian are stored
        # (dense full-width rows would make Clarabel's KKT system dense).
        self.a_blocks: list[tuple[int, int, int, int, int]] = []
        off = 0
        for k, r in enumerate(self.ranks):
            ncol = dim * (k + 1)
            mid, end = off + r * r * ncol, off + r * r * (ncol + dim)
            self.a_blocks.append((off, mid, end, ncol, p2 + dim * k))
            off = end
        self.Aflat = cp.Parameter(off, name="A")
        self._soc_gather: tuple[FloatArray, ...] | None = None  # _soc_values's indices
        self._lmi_gather: tuple[FloatArray, ...] | None = None  # _pack_lmi_jacobians's
        # _violation's gathers, and the violation of the data being solved (``solve``)
        self._m0_diag: tuple[FloatArray, FloatArray] | None = None
        self._solve_violation: tuple[SubproblemData, FloatArray] | None = None
        # parameters()'s columns and the LMI mask's positions (built on first use)
        self._planar_cols: FloatArray | None = None
        self._outside_flat: FloatArray | None = None
        # long chains: each 2x2 block as its cone's rows (SOC_ROWS_MIN_SEGMENTS)
        self.soc_rows = (not is_qp and n >= SOC_ROWS_MIN_SEGMENTS and dim == 2
                         and all(r == 2 for r in self.ranks[1:]) and self.ranks[0] <= 2)
        if self.soc_rows:
            cons += self._soc_rows(d, sigma, margin)
        for k, r in enumerate(self.ranks):
            if self.soc_rows:
                break
            lo, hi = int(self.offs[k]), int(self.offs[k + 1])
            M0 = cp.reshape(self.M0all[lo:hi], (r, r), order="C")
            a0, a1, a2, ncol, cb = self.a_blocks[k]
            A_mu = cp.reshape(self.Aflat[a0:a1], (r * r, ncol), order="C")
            A_B = cp.reshape(self.Aflat[a1:a2], (r * r, dim), order="C")
            S = M0 + cp.reshape(A_mu @ d[:ncol] + A_B @ d[cb : cb + dim], (r, r), order="C")
            shift = sigma[k] - margin
            if is_qp:
                cons.append(cp.diag(S) + shift >= 0)
            elif r == 1:
                cons.append(S[0, 0] + shift >= 0)
            elif r == 2:
                a, c, b = S[0, 0] + shift, S[1, 1] + shift, 0.5 * (S[0, 1] + S[1, 0])
                cons.append(cp.norm(cp.hstack([a - c, 2 * b]), 2) <= a + c)
            else:
                Sv = cp.Variable((r, r), symmetric=True, name=f"S_{k}")
                cons.append(S + shift * np.eye(r) == Sv)
                cons.append(Sv >> 0)

        dmu_flat = d[:p2]
        dBc = [d[p2 + b :: dim] for b in range(dim)]  # the fields' components, step by step
        # row a of every step's block: sum_{b >= a} R_B[a, b] dB_b + S[a] d_mu
        yB = []
        iu = _triu(dim)
        for a in range(dim):
            expr = None
            for c, (a_, b) in enumerate(zip(*iu, strict=True)):
                if a_ == a:
                    term = cp.multiply(self.RB[:, c], dBc[b])
                    expr = term if expr is None else expr + term
            yB.append(expr + self.S[a::dim, :] @ dmu_flat)
        rows = key.clearance_rows
        clearance_terms = []
        if rows:
            # step k's rows depend on the moments outside and on B_k only (as its LMI)
            self.c_offs = []
            off = 0
            for k in range(n):
                ncol = dim * (k + 1)
                self.c_offs.append((off, off + rows * ncol, off + rows * (ncol + dim), ncol,
                                    p2 + dim * k))
                off += rows * (ncol + dim)
            self.Gflat = cp.Parameter(off, name="G")
            self.gc = cp.Parameter(n * rows, name="g")
            xi = cp.Variable(n * rows, name="xi")
            self.xi = xi
            cons.append(xi >= 0)
            for k, (a0, a1, a2, ncol, cb) in enumerate(self.c_offs):
                G_mu = cp.reshape(self.Gflat[a0:a1], (rows, ncol), order="C")
                G_B = cp.reshape(self.Gflat[a1:a2], (rows, dim), order="C")
                lo = k * rows
                cons.append(
                    self.gc[lo : lo + rows] + G_mu @ d[:ncol] + G_B @ d[cb : cb + dim]
                    + xi[lo : lo + rows] >= 0
                )
            clearance_terms.append(w_c * cp.sum(xi))
        obj = cp.sum_squares(self.tB[0::dim] + yB[0])
        for a in range(1, dim):
            obj = obj + cp.sum_squares(self.tB[a::dim] + yB[a])
        obj = (
            obj
            + cp.sum_squares(self.tm + Rm_mat @ dmu_flat)
            + w_t * cp.sum(t)
            + w_s * cp.sum(sigma)
            + w_d * cp.sum_squares(d)
            + sum(clearance_terms)
        )
        self.problem = cp.Problem(cp.Minimize(obj), cons)
        if not self.problem.is_dcp(dpp=True):  # pragma: no cover - a construction bug
            raise SubproblemSolveError("subproblem is not DPP")
        self._params = {
            "tB": self.tB,
            "RB": self.RB,
            "S": self.S,
            "tm": self.tm,
            "Rm": self.Rm,
            "state": self.state,
            "c": self.c,
            "free": self.free,
            "sigma_max": self.sigma_max,
            "knobs": self.knobs,
            "M0": self.M0all,
            "A": self.Aflat,
        }
        if self.soc_rows:
            del self._params["M0"], self._params["A"]
            self._params.update(self.soc_params)
        if key.clearance_rows:
            self._params["G"] = self.Gflat
            self._params["g"] = self.gc
        self._map: ParameterMap | None = None
        self.last_fallback = False  # whether the last OSQP solve was Clarabel's (see solve)
        self._solvers: dict[Accuracy, clarabel.DefaultSolver] = {}
        self._compile()

    def _soc_rows(
        self, d: cp.Variable, sigma: cp.Variable, margin: cp.Expression
    ) -> list[cp.Constraint]:
        """Every step's stability block as cone rows, each row a parameter of its own.

        Step k's block S = M0 + A[d] (2x2; the first step's may be 1x1) is PSD with the
        shift sigma_k - margin iff ||(S00 - S11, S01 + S10)|| <= S00 + S11 + 2 shift; the
        rows (one per cone row, on the step's own columns: the moments outside and B_k) are
        formed from vec(M0) and A in ``values``. A 1x1 block is the row S00 + shift >= 0."""
        dim = self.dim
        sizes = [ncol + dim for (_, _, _, ncol, _) in self.a_blocks]
        offs = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
        total = int(offs[-1])
        n = len(self.ranks)
        self.soc_params = {
            "Sdiff": cp.Parameter(total, name="Sdiff"),
            "Soff": cp.Parameter(total, name="Soff"),
            "Ssum": cp.Parameter(total, name="Ssum"),
            "S0": cp.Parameter((n, 3), name="S0"),
        }
        self.soc_offs = offs
        P = self.soc_params
        # the cone acts on variables of its own, tied to the rows by equalities: a cone on
        # parameter-affine arguments is what cvxpy canonicalises at that memory cost
        z = cp.Variable((n, 3), name="soc_rows")
        cons: list[cp.Constraint] = [cp.SOC(z[:, 0], z[:, 1:], axis=1)]
        for k, (_, _, _, ncol, cb) in enumerate(self.a_blocks):
            lo, hi = int(offs[k]), int(offs[k + 1])
            xk = cp.hstack([d[:ncol], d[cb : cb + dim]])
            shift = sigma[k] - margin
            e_sum = P["S0"][k, 2] + P["Ssum"][lo:hi] @ xk
            if self.ranks[k] == 1:
                cons += [e_sum + shift >= 0, z[k, :] == 0]
                continue
            e_diff = P["S0"][k, 0] + P["Sdiff"][lo:hi] @ xk
            e_off = P["S0"][k, 1] + P["Soff"][lo:hi] @ xk
            cons += [z[k, 0] == e_sum + 2 * shift, z[k, 1] == e_diff, z[k, 2] == e_off]
        return cons

    def _soc_values(self, data: SubproblemData) -> dict[str, FloatArray]:
        """The cone rows of ``_soc_rows`` from vec(M0) and the LMI Jacobians (a 1x1 block:
        its one entry in the sum row, the others unused).

        All steps at once: the stored columns of every step's rows are gathered from the
        stacked Jacobians by indices fixed per subproblem (``_soc_gather``), and the rows'
        differences and sums taken in one operation each: the same entries and the same
        sums as step by step (tests/unit/test_soc_values_fast.py), at a fraction of the
        per-step calls (a 16-step subproblem made about 200 of them per solve)."""
        g = self._soc_gather
        if g is None:
            g = self._soc_gather = self._soc_gather_indices()
        i0, i3, i1, i2, two, offs, outside, row_start = g
        stacked = np.vstack(data.A)
        self._check_lmi_columns(stacked, outside, row_start)
        flat = stacked.ravel()
        total = len(i0)
        Sdiff = np.zeros(total)
        Soff = np.zeros(total)
        Ssum = flat[i0]
        first, last = flat[i0[two]], flat[i3]
        Sdiff[two] = first - last
        Soff[two] = flat[i1] + flat[i2]
        Ssum[two] = first + last
        m0 = np.concatenate([M.ravel() for M in data.M0])
        S0 = np.zeros((len(self.ranks), 3))
        e0 = m0[offs[:-1]]
        S0[:, 2] = e0
        r2 = np.array([r == 2 for r in self.ranks])
        b2 = offs[:-1][r2]
        S0[r2, 0] = e0[r2] - m0[b2 + 3]
        S0[r2, 1] = m0[b2 + 1] + m0[b2 + 2]
        S0[r2, 2] = e0[r2] + m0[b2 + 3]
        return {"Sdiff": Sdiff, "Soff": Soff, "Ssum": Ssum, "S0": S0}

    def _soc_gather_indices(self) -> tuple[FloatArray, ...]:
        """For ``_soc_values``: the flat positions in the stacked (sum r_k^2, p) Jacobians of
        every cone row's entries (row 0 of each step on its own columns, and rows 3, 1, 2
        of the 2x2 steps), the mask of the cone rows' entries of 2x2 steps, vec(M0)'s step
        offsets, the mask of the entries outside each step's columns and the steps' first
        rows."""
        dim, p = self.dim, self.p
        if any(r not in (1, 2) for r in self.ranks):  # pragma: no cover - _soc_rows's own rule
            raise SubproblemSolveError("cone rows are built for 1x1 and 2x2 blocks only")
        i0, i1, i2, i3, two = [], [], [], [], []
        row_start = np.concatenate([[0], np.cumsum([r * r for r in self.ranks])]).astype(int)
        outside = np.ones((int(row_start[-1]), p), dtype=bool)
        for k, (_, _, _, ncol, cb) in enumerate(self.a_blocks):
            cols = np.concatenate([np.arange(ncol), np.arange(cb, cb + dim)])
            base = int(row_start[k]) * p + cols
            i0.append(base)
            is_two = self.ranks[k] == 2
            two.append(np.full(len(cols), is_two))
            if is_two:
                i1.append(base + p)
                i2.append(base + 2 * p)
                i3.append(base + 3 * p)
            outside[row_start[k] : row_start[k + 1], cols] = False
        cat = lambda v: np.concatenate(v) if v else np.zeros(0, dtype=int)  # noqa: E731
        return (cat(i0), cat(i3), cat(i1), cat(i2), np.concatenate(two),
                row_start.copy(), outside, row_start[:-1].copy())

    def _check_lmi_columns(
        self, stacked: FloatArray, outside: FloatArray, row_start: FloatArray
    ) -> None:
        """``_pack_lmi_jacobians``'s guard on the stacked Jacobians: no step's stability may
        depend on segments not yet inserted or on another step's field (a bug, not data).
        The per-step sums are taken row first here: the same test up to round-off in a
        threshold that real data misses by orders of magnitude (the entries are exact
        zeros)."""
        if not np.any(stacked[outside]):
            return  # exact zeros outside (real data): the sums below cannot exceed the bound
        mag = np.abs(stacked)
        rest = np.add.reduceat(np.where(outside, mag, 0.0).sum(axis=1), row_start)
        whole = np.add.reduceat(mag.sum(axis=1), row_start)
        if np.any(rest > 1e-12 * (1.0 + whole)):
            raise SubproblemSolveError("stability Jacobian outside its step's columns")

    # ------------------------------------------------------------------ compilation
    def _compile(self) -> None:
        """cvxpy's canonicalisation, once per size and machine: the map is kept on disk
        (``cache_dir``), since canonicalising takes seconds at n = 32."""
        path = _cache_path(self.key)
        pmap = _load_map(path, self.problem) if path is not None else None
        if pmap is None:
            for param in self._params.values():  # canonicalisation needs values of each shape
                param.value = np.zeros(param.shape)
            solver = cp.OSQP if self.key.backend is Backend.OSQP else cp.CLARABEL
            pmap = ParameterMap.compile(self.problem, solver)
            if path is not None:
                try:
                    pmap.save(path, {"fingerprint": _fingerprint(), "key": _key_json(self.key)})
                except OSError as exc:  # a read-only or full cache costs speed, not a design
                    _log.info("subproblem cache not written (%s): %s", path, exc)
        self._map = pmap
        self._names = {k: prm.name() for k, prm in self._params.items()}
        offs = pmap.var_offset
        self._cols = (offs[self.d.name()], offs[self.t.name()], offs[self.sigma.name()])
        self._xi_col = offs[self.xi.name()] if self.key.clearance_rows else 0
        if self.key.backend is Backend.OSQP:
            zero, _, soc, psd = pmap.cones
            if soc or psd:  # pragma: no cover - construction bug
                raise SubproblemSolveError("the OSQP form of the subproblem has a cone")
            self._n_eq = zero
        else:
            self._cones = _clarabel_cones(pmap.cones)

    # ------------------------------------------------------------------ data
    def _knobs(self, data: SubproblemData, sc: float) -> tuple[float, ...]:
        """The ``knobs`` parameter's entries, in its order (trust radius, field-change bound,
        stability margin, then the weights over the objective's scale ``sc``)."""
        return (
            data.radius,
            data.field_change,
            max(data.margin, 0.0),
            data.w_circle / sc,
            data.w_stability / sc,
            self.regulariser_weight(sc) / sc,
            data.w_clearance / sc,
        )

    def values(self, data: SubproblemData) -> dict[str, FloatArray]:
        """The parameter values of one iteration (scaled, see the module docstring)."""
        sc = max(data.scale, 1e-30)
        rs = 1.0 / math.sqrt(sc)
        norms = np.linalg.norm(data.mu, axis=1, keepdims=True)
        U = data.mu / np.maximum(norms, 1e-12)
        # a fixed moment does not move (d_mu = 0) and may have any magnitude: the disk and
        # circle rows see its direction only, so they hold trivially and cost nothing
        mu_rows = np.where(data.free_mu[:, None] > 0, data.mu, U)
        m = data.model
        m0 = np.concatenate([M.ravel() for M in data.M0])
        violation = self._violation(data, m0)
        # solve's zero_value of this same data reads it (cleared when the solve ends)
        self._solve_violation = (data, violation)
        values = {
            "tB": m.tB * rs,
            "RB": m.RB * rs,
            "S": m.S * rs,
            "tm": m.tm * rs,
            "Rm": m.Rm[self._triu] * rs,
            "state": np.vstack([mu_rows, U, data.B]),
            "c": np.sum(U * mu_rows, axis=1),
            "free": np.asarray(data.free_mu, dtype=np.float64),
            "sigma_max": violation + 1e-12,
            "knobs": np.array(self._knobs(data, sc)),
        }
        if self.soc_rows:
            values.update(self._soc_values(data))
        else:
            values["M0"] = m0
            values["A"] = self._pack_lmi_jacobians(data.A)
        if self.key.clearance_rows:
            values["G"], values["g"] = self._pack_clearance(data)
        return values

    _PLANAR_ORDER = ("tB", "RB", "S", "tm", "Rm", "state", "c", "free", "M0", "A")

    def parameters(self, data: SubproblemData) -> FloatArray:
        """``ParameterMap.vector`` of ``values(data)``, the vector the solvers get. The planar
        LMI form (neither long chains' cone rows nor 3-D) is filled by one compiled call
        (``_linearize_kernels.planar_parameters``: the same entries, without the dictionary
        and a dozen small arrays); the others go through ``values``."""
        pmap = self._map
        assert pmap is not None
        A = data.A
        if self.dim != 2 or len(A) != len(self.ranks) or any(
                a.shape != (r * r, self.p) for a, r in zip(A, self.ranks, strict=True)):
            # (Jacobians not of this subproblem's ranks: values() raises their error)
            return pmap.vector({self._names[k]: v for k, v in self.values(data).items()})
        cols = self._planar_cols
        if cols is None:
            # long chains' cone rows have no M0 and A: their columns are never written
            order = self._PLANAR_ORDER[:-2] if self.soc_rows else self._PLANAR_ORDER
            cols = self._planar_cols = np.array(
                [pmap.columns[self._names[k]][0] for k in order] + [0] * (10 - len(order)),
                dtype=np.int64)
        sc = max(data.scale, 1e-30)
        m = data.model
        m0 = np.concatenate([M.ravel() for M in data.M0])
        violation = self._violation(data, m0)
        self._solve_violation = (data, violation)  # as values() keeps it
        pv = np.zeros(pmap.n_param + 1)
        c = np.ascontiguousarray  # (no copies of contiguous arrays: one compiled signature)
        common = (pv, cols, 1.0 / math.sqrt(sc), c(m.tB), c(m.RB), c(m.S), c(m.tm), c(m.Rm),
                  c(data.mu, dtype=np.float64), c(data.B, dtype=np.float64),
                  c(data.free_mu, dtype=np.float64))
        if self.soc_rows:
            # the kernel writes the rest (zero-sized M0 and A); the cone rows as values()
            # gives them (the same arrays), each written column-major as the map's vector
            _lk.planar_parameters(*common, _EMPTY_F, _EMPTY_F, _EMPTY_I, _EMPTY_I)
            for name, value in self._soc_values(data).items():
                col, size = pmap.columns[self._names[name]]
                pv[col : col + size] = value.ravel(order="F")
        else:
            g = self._lmi_gather
            if g is None:
                g = self._lmi_gather = self._lmi_gather_indices()
            stacked = np.vstack(A)
            if _lk.planar_parameters(*common, c(m0, dtype=np.float64), stacked.ravel(),
                                     g[0], self._outside_positions(g[1])):
                self._check_lmi_columns(stacked, g[1], g[2])  # an entry outside is nonzero
        col, size = pmap.columns[self._names["sigma_max"]]
        pv[col : col + size] = violation + 1e-12
        col, size = pmap.columns[self._names["knobs"]]
        pv[col : col + size] = self._knobs(data, sc)
        if self.key.clearance_rows:
            for name, value in zip(("G", "g"), self._pack_clearance(data), strict=True):
                col, size = pmap.columns[self._names[name]]
                pv[col : col + size] = value
        pv[pmap.const_col] = 1.0
        return pv

    def _outside_positions(self, outside: FloatArray) -> FloatArray:
        """The flat positions of ``_lmi_gather_indices``'s mask (cached)."""
        pos = self._outside_flat
        if pos is None:
            pos = self._outside_flat = np.flatnonzero(outside).astype(np.int64)
        return pos

    def _violation(self, data: SubproblemData, m0: FloatArray | None = None) -> FloatArray:
        """``stability_violation(data.M0, data.margin)``, by fixed gathers where the blocks
        have this subproblem's ranks."""
        M0 = data.M0
        if len(M0) != len(self.ranks) or any(
                M.shape != (r, r) for M, r in zip(M0, self.ranks, strict=True)):
            out = stability_violation(M0, data.margin)
        else:
            if m0 is None:
                m0 = np.concatenate([M.ravel() for M in M0])
            if self._m0_diag is None:
                diag = np.concatenate([o + np.arange(r) * (r + 1)
                                       for o, r in zip(self.offs[:-1], self.ranks, strict=True)])
                starts = np.concatenate([[0], np.cumsum(self.ranks)[:-1]])
                self._m0_diag = (diag.astype(np.int64), starts.astype(np.int64))
            out = _stability_violation_flat(m0, *self._m0_diag, data.margin)
        return out

    def _pack_clearance(self, data: SubproblemData) -> tuple[FloatArray, FloatArray]:
        """Each step's clearance rows on its own columns (like the LMI), and their values."""
        rows, n = self.key.clearance_rows, self.key.n_segments
        G = data.G if data.G is not None else [np.zeros((rows, self.p))] * n
        g = data.g if data.g is not None else [np.ones(rows)] * n
        parts = []
        for Gk, (_, _, _, ncol, cb) in zip(G, self.c_offs, strict=True):
            parts += [Gk[:, :ncol].ravel(), Gk[:, cb : cb + self.dim].ravel()]
        return np.concatenate(parts), np.concatenate(g)

    def _pack_lmi_jacobians(self, A: list[FloatArray]) -> FloatArray:
        """The stored columns of each step's (r^2, 4n) LMI Jacobian, flattened: every step's
        rows on its moment columns, then on its field's, gathered from the stacked
        Jacobians by indices fixed per subproblem (the entries ``_pack_lmi_jacobians_steps``
        copies step by step, in its order; its guard as ``_check_lmi_columns``)."""
        g = self._lmi_gather
        if g is None:
            g = self._lmi_gather = self._lmi_gather_indices()
        gather, outside, row_start = g
        if len(A) != len(self.ranks) or any(
                a.shape != (r * r, self.p) for a, r in zip(A, self.ranks, strict=True)):
            return self._pack_lmi_jacobians_steps(A)  # not this subproblem's ranks: its error
        stacked = np.vstack(A)
        self._check_lmi_columns(stacked, outside, row_start)
        return stacked.ravel()[gather]

    def _lmi_gather_indices(self) -> tuple[FloatArray, ...]:
        """For ``_pack_lmi_jacobians``: the flat positions in the stacked (sum r_k^2, p)
        Jacobians of the stored entries, the mask of the entries outside each step's
        columns and the steps' first rows."""
        p, dim = self.p, self.dim
        row_start = np.concatenate([[0], np.cumsum([r * r for r in self.ranks])]).astype(int)
        outside = np.ones((int(row_start[-1]), p), dtype=bool)
        parts = []
        for k, (_, _, _, ncol, cb) in enumerate(self.a_blocks):
            rows = np.arange(row_start[k], row_start[k + 1])[:, None] * p
            parts += [(rows + np.arange(ncol)).ravel(), (rows + np.arange(cb, cb + dim)).ravel()]
            outside[row_start[k] : row_start[k + 1], :ncol] = False
            outside[row_start[k] : row_start[k + 1], cb : cb + dim] = False
        gather = np.concatenate(parts).astype(np.int64)
        for a in (gather, outside):
            a.flags.writeable = False
        return gather, outside, row_start[:-1].copy()

    def _pack_lmi_jacobians_steps(self, A: list[FloatArray]) -> FloatArray:
        """``_pack_lmi_jacobians`` step by step (its reference, tests)."""
        parts = []
        for Ak, (_, _, _, ncol, cb) in zip(A, self.a_blocks, strict=True):
            rest = np.abs(Ak[:, ncol:cb]).sum() + np.abs(Ak[:, cb + self.dim :]).sum()
            if rest > 1e-12 * (1.0 + np.abs(Ak).sum()):
                # a residual model whose stability depends on segments not yet inserted, or
                # on another step's field, is a bug, not data
                raise SubproblemSolveError("stability Jacobian outside its step's columns")
            parts += [Ak[:, :ncol].ravel(), Ak[:, cb : cb + self.dim].ravel()]
        return np.concatenate(parts)

    # ------------------------------------------------------------------ solve
    def solve(
        self, data: SubproblemData, accuracy: Accuracy = Accuracy.FINE
    ) -> SubproblemSolution:
        """Assign the data and re-solve. Raises SubproblemSolveError if the solver crashes."""
        try:
            return self._solve(data, accuracy)
        finally:
            self._solve_violation = None

    def _solve(self, data: SubproblemData, accuracy: Accuracy) -> SubproblemSolution:
        pv = self.parameters(data)
        if self.key.backend is Backend.CLARABEL:
            status, d, t, sig = self._solve_clarabel(pv, accuracy)
        else:
            status, d, t, sig = self._solve_osqp(pv, accuracy)
        fallback = self.key.backend is Backend.OSQP and self.last_fallback
        if d is None:
            return SubproblemSolution(
                status=status, d=np.zeros(self.p), model_value=math.nan, zero_value=math.nan,
                fallback=fallback,
            )
        return SubproblemSolution(
            status=status,
            d=d,
            model_value=self._unscaled_value(d, t, sig, data),
            zero_value=self.zero_value(data),
            fallback=fallback,
        )

    def _solve_clarabel(
        self, pv: FloatArray, accuracy: Accuracy
    ) -> tuple[str, FloatArray | None, FloatArray, FloatArray]:
        pmap = self._map
        if pmap is None:  # pragma: no cover - compiled in __init__
            raise SubproblemSolveError("subproblem not compiled")
        try:
            solver = self._solvers.get(accuracy)
            if solver is None:
                P, q, A, b = pmap.matrices(pv)
                solver = clarabel.DefaultSolver(
                    P, q, A, b, self._cones, _clarabel_settings(accuracy)
                )
                self._solvers[accuracy] = solver
            else:
                P_data, q, A_data, b = pmap.apply(pv)
                solver.update(P=P_data, q=q, A=A_data, b=b)
            sol = solver.solve()
        except Exception as exc:  # Clarabel raises plain exceptions on numerical breakdown
            self._solvers.pop(accuracy, None)  # a broken instance is not reused
            raise SubproblemSolveError(f"CLARABEL failed: {exc}") from exc
        status = _CLARABEL_STATUS.get(str(sol.status), f"clarabel: {sol.status}")
        if status not in ("optimal", "optimal_inaccurate"):
            return status, None, np.zeros(0), np.zeros(0)
        return (status, *self._split(np.asarray(sol.x, dtype=np.float64)))

    def _solve_osqp(
        self, pv: FloatArray, accuracy: Accuracy
    ) -> tuple[str, FloatArray | None, FloatArray, FloatArray]:
        """The QP form through OSQP's own API on cvxpy's compiled map, as for Clarabel.

        A fresh OSQP instance per solve: OSQP keeps the scaling of its first data (and its
        adapted rho) through data updates, which would make a solve depend on what the
        process solved before; a set-up on this size costs less than a solve.
        """
        pmap = self._map
        if pmap is None:  # pragma: no cover - compiled in __init__
            raise SubproblemSolveError("subproblem not compiled")
        P, q, A, b = pmap.matrices(pv)
        # cvxpy's rows: equalities (A x = b) first, then inequalities (A x <= b)
        lower = np.full(pmap.m, -np.inf)
        lower[: self._n_eq] = b[: self._n_eq]
        tol = _OSQP_TOLERANCE[accuracy]
        try:
            solver = osqp.OSQP()
            solver.setup(P, q, A, lower, b, verbose=False, eps_abs=tol, eps_rel=tol,
                         max_iter=_OSQP_MAX_ITER, polishing=True, adaptive_rho=True)
            res = solver.solve(raise_error=False)
        except Exception as exc:  # OSQP raises plain exceptions on bad data
            raise SubproblemSolveError(f"OSQP failed: {exc}") from exc
        status = _OSQP_STATUS.get(int(res.info.status_val), f"osqp: {res.info.status}")
        self.last_fallback = False
        if status in ("max_iterations", "optimal_inaccurate"):
            # ADMM stalls on these ill-conditioned QPs exactly where it matters: near an
            # active clearance or stability row at a small trust radius, where its iterate
            # can sit inside an obstacle (issue 17, scenario E). The same QP, from the same
            # compiled data, goes to the interior-point method, which solves it to digits
            fallback = self._solve_qp_clarabel(P, q, A, b, accuracy)
            if fallback is not None:
                self.last_fallback = True
                return fallback
        if status == "max_iterations" and max(res.info.prim_res, res.info.dual_res) <= (
            _OSQP_TOLERANCE[Accuracy.ROUGH]
        ):
            # ADMM crawls on these ill-conditioned QPs near a solution: an iterate as good as a
            # rough solve is an inexact step (the ratio test judges it on the true merit), and
            # says so, so it never certifies stationarity alone
            status = "optimal_inaccurate"
        if status not in ("optimal", "optimal_inaccurate") or res.x is None:
            return status, None, np.zeros(0), np.zeros(0)
        return (status, *self._split(np.asarray(res.x, dtype=np.float64)))

    def _solve_qp_clarabel(
        self, P: sp.csc_matrix, q: FloatArray, A: sp.csc_matrix, b: FloatArray,
        accuracy: Accuracy,
    ) -> tuple[str, FloatArray, FloatArray, FloatArray] | None:
        """The OSQP form solved by Clarabel: its rows are equalities then ``A x <= b``, i.e.
        a zero cone and a nonnegative cone. A fresh instance each time (as for OSQP, so a
        solve depends on its own data only). None if Clarabel does not solve it either."""
        cones = [clarabel.ZeroConeT(self._n_eq)] if self._n_eq else []
        cones.append(clarabel.NonnegativeConeT(A.shape[0] - self._n_eq))
        try:
            sol = clarabel.DefaultSolver(
                P, q, A, b, cones, _clarabel_settings(accuracy)).solve()
        except Exception as exc:  # a breakdown here leaves OSQP's own answer to be judged
            _log.info("Clarabel fallback of an OSQP subproblem failed: %s", exc)
            return None
        status = _CLARABEL_STATUS.get(str(sol.status), f"clarabel: {sol.status}")
        if status not in ("optimal", "optimal_inaccurate"):
            return None
        return (status, *self._split(np.asarray(sol.x, dtype=np.float64)))

    def _split(self, x: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(d, t, sigma) from a solver's variable vector; the clearance slacks go to _xi."""
        n, p = self.key.n_segments, self.p
        cd, ct, cs = self._cols
        rows = n * self.key.clearance_rows
        self._xi = x[self._xi_col : self._xi_col + rows] if rows else np.zeros(0)
        return x[cd : cd + p], x[ct : ct + n], x[cs : cs + n]

    def solve_reference(self, data: SubproblemData) -> FloatArray | None:
        """The same subproblem solved by cvxpy's own Clarabel path (for tests)."""
        for name, value in self.values(data).items():
            self._params[name].value = value
        self.problem.solve(solver=cp.CLARABEL, enforce_dpp=True)
        return None if self.d.value is None else np.asarray(self.d.value, dtype=np.float64)

    def _unscaled_value(
        self, d: FloatArray, t: FloatArray, sig: FloatArray, data: SubproblemData
    ) -> float:
        """The objective at the solution in the merit's own units (for the ratio test)."""
        xi = getattr(self, "_xi", np.zeros(0))
        return float(
            data.model.value(d)
            + data.w_circle * t.sum()
            + data.w_stability * sig.sum()
            + data.w_clearance * float(np.sum(xi))
            + self.regulariser_weight(max(data.scale, 1e-30)) * d @ d
        )

    def regulariser_weight(self, scale: float) -> float:
        """w_d in the merit's units: 1e-8, but at most 1e2 once divided by the objective's
        scale (a tiny merit would otherwise make the regulariser dominate the model). The
        subproblem and the value handed to the ratio test use this same weight."""
        return min(self.w_d, 1e2 * scale)

    def zero_value(self, data: SubproblemData) -> float:
        """The subproblem objective at d = 0 (with the best t, sigma for it)."""
        norms = np.where(data.free_mu > 0, np.linalg.norm(data.mu, axis=1), 1.0)
        t0 = np.maximum(0.0, 1.0 - norms)
        kept = self._solve_violation
        sig0 = kept[1] if kept is not None and kept[0] is data else self._violation(data)
        xi0 = (
            sum(float(np.sum(np.maximum(0.0, -gk))) for gk in data.g)
            if (self.key.clearance_rows and data.g is not None)
            else 0.0
        )
        return float(
            data.model.zero_value()
            + data.w_circle * t0.sum()
            + data.w_stability * sig0.sum()
            + data.w_clearance * xi0
        )


_OSQP_STATUS = {  # OSQP's status values as cvxpy names them
    int(osqp.SolverStatus.OSQP_SOLVED): "optimal",
    int(osqp.SolverStatus.OSQP_SOLVED_INACCURATE): "optimal_inaccurate",
    int(osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE): "infeasible",
    int(osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE): "infeasible_inaccurate",
    int(osqp.SolverStatus.OSQP_DUAL_INFEASIBLE): "unbounded",
    int(osqp.SolverStatus.OSQP_DUAL_INFEASIBLE_INACCURATE): "unbounded_inaccurate",
    int(osqp.SolverStatus.OSQP_MAX_ITER_REACHED): "max_iterations",
    int(osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED): "time_limit",
}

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


def _clarabel_settings(accuracy: Accuracy) -> clarabel.DefaultSettings:
    """Clarabel's settings for a subproblem solved to ``accuracy`` (``_TOLERANCE``)."""
    tolerance = _TOLERANCE[accuracy]
    st = clarabel.DefaultSettings()
    st.verbose = False
    st.max_iter = 200
    # data updates need the problem exactly as given: no presolve, no dropped zeros
    st.presolve_enable = False
    # Clarabel keeps the equilibration of a solver's first data through its updates, which
    # would make a solve depend on the designs the process solved before (measured: the
    # same request, 1e-4 apart in its fields); the objective is scaled to O(1) anyway
    st.equilibrate_enable = False
    st.input_sparse_dropzeros = False
    st.chordal_decomposition_enable = False
    st.direct_solve_method = _DIRECT_SOLVER
    # the objective is scaled to O(1) (see values), so these are relative to the merit
    st.tol_gap_abs = tolerance
    st.tol_gap_rel = tolerance
    st.tol_feas = tolerance
    # Iterative refinement off for rough solves (docs/solver.md, "Clarabel's refinement").
    # Clarabel factorises its KKT matrix with a static regulariser (1e-8 on the diagonal)
    # and by default refines each of the 3 solves of an interior-point iteration until the
    # unregularised system's residual is below 1e-13 relative: the regulariser alone leaves
    # more, so every solve pays two more KKT mat-vecs and a triangular solve, and about
    # half of them a second round. With a factorisation this cheap (a KKT system of 174
    # rows at n = 4) that is 40-45 % of a solve, not a sign of ill-conditioning: raising
    # the w_d block of P (4.5e-8) to 1e-5, or dropping the all-zero equality rows, leaves
    # it as it is. Without it the interior point takes as many iterations (its stopping
    # test uses the true residuals), and a rough objective above the optimum (the side
    # that could end a run early, ROUGH_CERTIFICATE_SAFETY) errs by at most 1.3e-5
    # relative either way. Fine solves keep it: without it their objective moved by up to
    # 1e-5 relative, three orders above their tolerance, and they decide stationarity.
    if accuracy is Accuracy.ROUGH:
        st.iterative_refinement_enable = False
    return st


def _clarabel_cones(dims: tuple[int, int, tuple[int, ...], tuple[int, ...]]) -> list[object]:
    """cvxpy's cone sizes (zero, nonnegative, second-order, PSD) as Clarabel's cones."""
    zero, nonneg, soc, psd = dims
    cones: list[object] = []
    if zero:
        cones.append(clarabel.ZeroConeT(zero))
    if nonneg:
        cones.append(clarabel.NonnegativeConeT(nonneg))
    cones += [clarabel.SecondOrderConeT(k) for k in soc]
    cones += [clarabel.PSDTriangleConeT(k) for k in psd]
    return cones


# ---------------------------------------------------------------------- the disk cache
def cache_dir() -> Path | None:
    """Where compiled subproblem maps are kept: ``$TENTACLE_CACHE_DIR`` (``off`` disables
    it), else ``$XDG_CACHE_HOME/tentacle`` or ``~/.cache/tentacle``; a ``subproblems/``
    folder inside. Entries are named by a hash of the key, cvxpy's version and this
    module's source, so an upgrade never loads a stale map."""
    env = os.environ.get("TENTACLE_CACHE_DIR")
    if env is not None and env.strip().lower() in ("off", "0", "none", ""):
        return None
    root = Path(env) if env else Path(os.environ.get("XDG_CACHE_HOME") or
                                       Path.home() / ".cache") / "tentacle"
    return root / "subproblems"


@lru_cache(maxsize=1)
def _fingerprint() -> str:
    source = Path(__file__).read_bytes()
    return hashlib.sha256(source + cp.__version__.encode()).hexdigest()[:16]


def _cache_path(key: SubproblemKey) -> Path | None:
    root = cache_dir()
    if root is None:
        return None
    # a planar key's text is what it always was (dim is not in its repr); 3-D keys add it
    text = f"{_fingerprint()}|{key!r}" + ("" if key.dim == 2 else f"|dim={key.dim}")
    digest = hashlib.sha256(text.encode()).hexdigest()[:24]
    return root / f"{key.n_segments:02d}-{digest}.npz"


def _load_map(path: Path, problem: cp.Problem) -> ParameterMap | None:
    """The stored map if it is there and fits ``problem`` (same parameters and sizes)."""
    if not path.is_file():
        return None
    try:
        pmap = ParameterMap.load(path)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        _log.info("subproblem cache entry %s unreadable, recompiling: %s", path, exc)
        return None
    sizes = {prm.name(): int(prm.size) for prm in problem.parameters()}
    if {k: n for k, (_, n) in pmap.columns.items()} != sizes or not {
        var.name() for var in problem.variables()
    } <= pmap.var_offset.keys():
        _log.info("subproblem cache entry %s does not fit, recompiling", path)
        return None
    with contextlib.suppress(OSError):
        os.utime(path)  # most recently used first, for warm_up
    return pmap


def _key_json(key: SubproblemKey) -> dict[str, object]:
    return {
        "n_segments": key.n_segments,
        "ranks": list(key.ranks),
        "backend": str(key.backend),
        "has_field_change": key.has_field_change,
        "clearance_rows": key.clearance_rows,
        "dim": key.dim,
    }


def _key_of_entry(path: Path) -> SubproblemKey | None:
    """The key a cache entry was compiled for, or None if it is unreadable or stale (then
    it is removed: nothing would ever load it again)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            label = json.loads(str(z["meta"])).get("label", {})
        if label.get("fingerprint") != _fingerprint():
            with contextlib.suppress(OSError):
                path.unlink()
            return None
        k = label["key"]
        key = SubproblemKey(
            n_segments=int(k["n_segments"]),
            ranks=tuple(int(r) for r in k["ranks"]),
            backend=Backend(k["backend"]),
            has_field_change=bool(k["has_field_change"]),
            clearance_rows=int(k["clearance_rows"]),
            dim=int(k.get("dim", 2)),
        )
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return key if _cache_path(key) == path else None


def posed_clearance_rows() -> tuple[int, ...]:
    """The numbers of clearance rows a design poses: none without obstacles, else
    ``residuals.CLEARANCE_ROWS`` per step (``residuals.Context``)."""
    from .residuals import CLEARANCE_ROWS

    return (0, CLEARANCE_ROWS)


def precompile(
    n_segments: int,
    links_per_segment: int = 2,
    stability_rank: int = 2,
    backends: tuple[Backend, ...] = (Backend.CLARABEL,),
    dim: int = 2,
) -> list[SubproblemKey]:
    """Compile (into the disk cache) every subproblem a design of this size can pose with
    these backends: with no obstacles and with obstacles (``posed_clearance_rows``), with
    and without a field-change bound, planar (dim 2) or 3-D (dim 3). Returns the keys.
    Raises ValueError for sizes outside the model's range."""
    from .model import MAX_LINKS, MAX_LINKS_PER_SEGMENT

    if not (n_segments >= 1 and 1 <= links_per_segment <= MAX_LINKS_PER_SEGMENT
            and n_segments * links_per_segment <= MAX_LINKS and stability_rank >= 1
            and dim in (2, 3)):
        raise ValueError(
            f"no such size: {n_segments} segments of {links_per_segment} links "
            f"(at most {MAX_LINKS} links), stability rank {stability_rank}")
    ranks = ranks_for(n_segments, links_per_segment, stability_rank, dim)
    keys = [
        SubproblemKey(n_segments, ranks, Backend(backend), change, rows, dim)
        for backend in backends
        for rows in posed_clearance_rows()
        for change in (False, True)
    ]
    for key in keys:
        get_subproblem(key)
    return keys


def warm_up(limit: int = 24, budget_s: float = 10.0) -> int:
    """Build the subproblems of the sizes in use on this machine: those in the disk cache,
    most recently used first, at most ``limit`` of them and for about ``budget_s`` seconds.
    A worker calls this when it starts, so requests find their subproblems ready. Entries
    that no design poses (stale ones, or clearance rows the solver does not use) are
    removed rather than built. Returns how many were built."""
    root = cache_dir()
    if root is None or not root.is_dir():
        return 0
    t0 = time.perf_counter()
    built = 0
    posed = posed_clearance_rows()
    entries = sorted(root.glob("*.npz"), key=lambda q: q.stat().st_mtime, reverse=True)
    for entry in entries:
        if built >= limit:
            break
        key = _key_of_entry(entry)
        if key is not None and key.clearance_rows not in posed:
            # compiled by an older precompile: it would take a place in the limit and the
            # budget, and no request would ever load it
            with contextlib.suppress(OSError):
                entry.unlink()
            continue
        if key is not None:
            get_subproblem(key)
            built += 1
        if time.perf_counter() - t0 > budget_s:
            break
    return built


@lru_cache(maxsize=64)
def get_subproblem(key: SubproblemKey) -> Subproblem:
    """Compile once per key; later iterations, starts and designs of that size re-use it."""
    return Subproblem(key)


def ranks_for(
    n_segments: int, links_per_segment: int, stability_rank: int, dim: int = 2
) -> tuple[int, ...]:
    """Per step, the size of its stability block: min(modes of the chain outside,
    stability_rank); a link has one mode in the plane, three in 3-D (two bending, torsion)."""
    per_link = 1 if dim == 2 else 3
    return tuple(min(k * links_per_segment * per_link, stability_rank)
                 for k in range(1, n_segments + 1))
