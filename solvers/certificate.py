"""A lower bound on the paper's torque residual: a semidefinite (Shor) relaxation.

The paper's objective (docs/model.md, DESIGN.md section 3) is ``min ||lambda(mu, B)||_2``
subject to ``|mu_s| = C`` and ``|B(k)| <= B_max`` (and, if given, ``|B(k) - B(k-1)| <=
dB_max``), where ``lambda`` stacks the joint torques of every step at the desired shapes.
Every row is affine in the products ``mu_s B(k)^T`` (``TorqueResidual``'s tensors):

    lambda_i = c_i + sum_{s,a,b} M[i, (s,a), b] mu_{s,a} B_{k(i),b}        [N m]

In scaled variables ``z = (u_1..u_n, v_1..v_n)``, ``u_s = mu_s / C``, ``v_k = B(k) / B_max``,
lift ``X = [[1, z^T], [z, Z]]`` and keep only what is convex:

    minimise    || c + C B_max <M_i, Y_{., k(i)}> ||_2      (Y = the u-v block of Z)
    subject to  X >= 0 (PSD),  X_00 = 1,
                tr Z_{u_s u_s} = 1                (|mu_s| = C: a quadratic *equality*)
                tr Z_{v_k v_k} <= 1               (|B(k)| <= B_max)
                tr(Z_{v_k v_k} + Z_{v_{k-1} v_{k-1}} - 2 Z_{v_k v_{k-1}}) <= (dB_max/B_max)^2
                z_{u_1} = e_ins                    (the rotation gauge)

Any feasible design gives ``X = [1; z][1; z]^T`` with the same objective, so the optimum is
a lower bound on the residual of *every* design on this path (the gauge fix loses nothing:
rotating every mu_s and B(k) by one angle changes no torque). Where the relaxation is
tight, the leading eigenvector of X is a design; it is extracted (moments put on their
circle, fields refitted by least squares per step), polished by local least squares when
the bound leaves room for an exact design, and its *real* residual evaluated with
``paper_residual``: a claim that an exact design exists is proven by exhibiting one.

Verdicts: ``impossible`` (the bound exceeds the solver's accuracy: no design has zero
residual), ``possible`` (an extracted design meets every constraint with ~zero residual) or
``unknown``. The same extraction is offered as a start magnetisation (``relaxation_start``).

Cost: one SDP of side 1 + 4n with n L (n + 1) / 2 affine rows in the objective; see
docs/solver.md for measured times and the ``auto`` rule (``CERTIFICATE_AUTO_MAX_SEGMENTS``).
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .design import least_squares_fields
from .metrics import paper_residual
from .problem import DesignProblem
from .residuals import Context, TorqueResidual
from .result import Certificate, FloatArray

# relative accuracy [-] (of the path's natural torque scale) below which a bound or a
# residual counts as zero: Clarabel's own tolerances are 1e-8; two orders of margin
ZERO_TOLERANCE = 1e-6
# the auto rule: the SDP's cost grows steeply with its side 1 + 4n (docs/solver.md)
CERTIFICATE_AUTO_MAX_SEGMENTS = 4


@dataclass(frozen=True, slots=True)
class Relaxation:
    """The solved relaxation: ``X`` (1 + 4n, 1 + 4n) in scaled units, its objective
    ``value`` [-] (residual / k_ref), the torque ``scale`` [-] tolerances are taken from, the
    solver's status (cvxpy's words) and the solve time [s] (build and solve)."""

    X: FloatArray
    value: float
    scale: float
    status: str
    time_s: float


def _context(problem: DesignProblem) -> Context:
    return Context(
        tentacle=problem.tentacle,
        environment=problem.environment,
        desired=problem.desired,
        obstacles=(),
        max_field=problem.max_field,
        stability_rank=1,
    )


def _affine_map(
    problem: DesignProblem, torque: TorqueResidual | None = None
) -> tuple[FloatArray, sp.csr_matrix, int]:
    """(c [-], A, p): lambda / k_ref = c + A vec(X) (vec column-major, X of side p).
    ``torque``: the problem's TorqueResidual (on ``_context(problem)`` or a design's context
    of the same problem: the tensors do not depend on obstacles or ranks) if the caller has
    it. Built once per residual (kept as its ``relaxation_affine``): within a design the
    relaxation's start and the certificate pose the same map (do not modify it)."""
    if torque is not None and torque.relaxation_affine is not None:
        return torque.relaxation_affine
    torque = torque if torque is not None else TorqueResidual(_context(problem))
    ctx = torque.ctx
    n = ctx.n
    p = 1 + 4 * n
    m = len(torque.c)
    gain = ctx.C * ctx.max_field / ctx.k_ref
    # every row's nonzeros (i, (s, a), b), rows in order and each row's in C order: the
    # entries a loop over the rows appends, in its order (the same matrix to the bit)
    nz_i, nz_r, nz_b = np.nonzero(torque.M)
    v_idx = 1 + 2 * n + 2 * torque.step[nz_i].astype(np.int64) + nz_b
    A = sp.csr_matrix(
        (gain * torque.M[nz_i, nz_r, nz_b], (nz_i, (1 + nz_r) + v_idx * p)), shape=(m, p * p)
    )
    torque.relaxation_affine = (torque.c / ctx.k_ref, A, p)
    return torque.relaxation_affine


def torque_scale(problem: DesignProblem, torque: TorqueResidual | None = None) -> float:
    """The path's natural torque scale [-] (in units of k_ref): the larger of the torques
    at zero field (gravity and bending at the desired shapes) and one moment in the full
    field, C B_max / k_ref. ``torque`` as for ``_affine_map``."""
    torque = torque if torque is not None else TorqueResidual(_context(problem))
    ctx = torque.ctx
    c = torque.c / ctx.k_ref
    return max(float(np.linalg.norm(c)), ctx.C * ctx.max_field / ctx.k_ref)


# Clarabel's status -> the status word a certificate reports (cvxpy's words, which the
# certificate reported when it was solved through cvxpy)
_STATUS_WORDS = {
    "Solved": "optimal",
    "AlmostSolved": "optimal_inaccurate",
    "PrimalInfeasible": "infeasible",
    "AlmostPrimalInfeasible": "infeasible_inaccurate",
    "DualInfeasible": "unbounded",
    "AlmostDualInfeasible": "unbounded_inaccurate",
    "MaxIterations": "user_limit",
    "MaxTime": "user_limit",
}
SOLVER_ERROR = "solver_error"  # NumericalError, InsufficientProgress, ...: nothing usable
OPTIMAL = "optimal"


@functools.lru_cache(maxsize=16)
def _svec_layout(p: int) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Clarabel's svec of a symmetric (p, p) matrix: (index (p, p) of X_ij in svec, the scale
    (X_ij = scale * svec_k: 1 on the diagonal, 1/sqrt 2 off it), and the rows and columns
    (iu <= ju) of svec's entries: the upper triangle by columns)."""
    iu, ju = np.triu_indices(p)
    order = np.lexsort((iu, ju))  # by column, then row
    iu, ju = iu[order], ju[order]
    index = np.empty((p, p), dtype=np.int64)
    index[iu, ju] = np.arange(iu.size)
    index[ju, iu] = np.arange(iu.size)
    scale = np.where(iu == ju, 1.0, 1.0 / math.sqrt(2.0))
    for arr in (index, scale, iu, ju):
        arr.flags.writeable = False
    return index, scale, iu, ju


def solve_lifted(
    problem: DesignProblem,
    *,
    tolerance: float | None = None,
    fix_gauge: bool = True,
    affine: tuple[FloatArray, sp.csr_matrix, int] | None = None,
    eliminate_gauge: bool = False,
) -> tuple[FloatArray, float, str]:
    """The relaxation (module docstring) posed to Clarabel directly: (X (1 + 4n, 1 + 4n) in
    scaled units, its objective [-], the status word). ``tolerance`` sets Clarabel's gap and
    feasibility tolerances (None: its defaults, 1e-8); ``affine``: ``_affine_map(problem)``
    if the caller has it.

    Why not cvxpy: its canonicalisation costs several times the solve (at n = 4, 95 of the
    120 ms a certificate took); the program is small and fixed, so it is written out here.

    Variables: t and svec(X) (Clarabel's PSD triangle: upper triangle by columns,
    off-diagonal entries times sqrt 2); minimise t subject to (t, c + A vec X) in the
    second-order cone, X_00 = 1, the unit moment traces and the gauge (zero cone), the field
    bounds (non-negative cone) and svec(X) in the PSD triangle cone.

    ``eliminate_gauge`` (with ``fix_gauge``): the same program with the gauge's two rows
    and columns eliminated, X = T Y T^T with Y of side 4n - 1. With X_00 = 1, z_(u_1) = e and
    tr Z_(u_1 u_1) = 1 = |z_(u_1)|^2, the Schur complement Z - z z^T >= 0 has a zero-trace
    u_1 block, hence zero u_1 rows: X_(u_1, j) = e X_(0, j) for every j. So X = T Y T^T, T
    the identity but for the u_1 rows (e times row 0), is every feasible X, and every PSD Y
    gives a feasible one: the same optimum, on a PSD cone of side 4n - 1 instead of 4n + 1
    (the interior point's dense block shrinks by (1 - 2 / (4n + 1))^2; at n = 4 half the
    work). The X returned is T Y T^T.

    Raises ``SubproblemSolveError`` when Clarabel raises; every end is returned with its
    status (``SOLVER_ERROR`` for a numerical failure; the caller judges it)."""
    import clarabel

    from .errors import SubproblemSolveError

    n = problem.tentacle.n_segments
    c, A, p = affine if affine is not None else _affine_map(problem)
    u0, v0 = 1, 1 + 2 * n
    e = np.asarray(problem.environment.e_ins, dtype=np.float64)
    # X_ij = coef_i coef_j Y_(red_i, red_j): the identity, or the gauge eliminated
    reduced = eliminate_gauge and fix_gauge
    if reduced:
        red = np.concatenate([[0, 0, 0], np.arange(1, p - 2)])
        coef = np.concatenate([[1.0], e, np.ones(p - 3)])
    else:
        red, coef = np.arange(p), np.ones(p)
    pr = int(red.max()) + 1
    index, scale, iu, ju = _svec_layout(pr)
    nv = iu.size
    ua = u0 + 2 * np.arange(n)  # first entry of each moment block
    va = v0 + 2 * np.arange(n)  # ... of each field block
    # rows as (row, i, j, weight) of sum w X_ij: equalities (X_00, the unit moment traces,
    # the gauge), then inequalities (the field traces, the field changes); with the gauge
    # eliminated its rows and tr Z_(u_1 u_1) = 1 hold by construction
    terms = [(np.zeros(1, np.int64), np.zeros(1, np.int64), np.zeros(1, np.int64), np.ones(1))]
    rhs = [np.ones(1)]
    nr = 1

    def block(first: FloatArray, pairs: list[tuple[FloatArray, FloatArray, float]],
              value: float | FloatArray) -> None:
        nonlocal nr
        r = nr + np.arange(len(first))
        for i, j, w in pairs:
            terms.append((r, i, j, np.full(len(first), w)))
        rhs.append(np.broadcast_to(np.asarray(value, dtype=np.float64), (len(first),)))
        nr += len(first)

    traced = ua[1:] if reduced else ua
    block(traced, [(traced, traced, 1.0), (traced + 1, traced + 1, 1.0)], 1.0)
    if fix_gauge and not reduced:
        zero = np.zeros(2, np.int64)
        block(zero, [(zero, np.array([u0, u0 + 1]), 1.0)], e)
    n_eq = nr
    block(va, [(va, va, 1.0), (va + 1, va + 1, 1.0)], 1.0)
    if problem.max_field_change is not None and n > 1:
        bound = (problem.max_field_change / problem.max_field) ** 2
        a1, b1 = va[1:], va[:-1]
        block(a1, [(a1, a1, 1.0), (a1 + 1, a1 + 1, 1.0), (b1, b1, 1.0), (b1 + 1, b1 + 1, 1.0),
                   (a1, b1, -2.0), (a1 + 1, b1 + 1, -2.0)], bound)
    n_ineq = nr - n_eq
    rr, ii, jj, ww = (np.concatenate(t) for t in zip(*terms, strict=True))
    kk = index[red[ii], red[jj]]
    # A vec(X) (vec by columns) as a map of svec(Y) (duplicates, if any, are summed)
    Acoo = A.tocoo()
    ai, aj = Acoo.col % p, Acoo.col // p
    k = index[red[ai], red[aj]]
    m = A.shape[0]
    # the rows, stacked: the constraints above, -t (the cone's head), -(A vec X), -svec(Y);
    # one COO assembly (scipy's per-block construction cost more than the solve at n = 4)
    Aall = sp.csc_matrix((
        np.concatenate([ww * coef[ii] * coef[jj] * scale[kk], [-1.0],
                        -(Acoo.data * coef[ai] * coef[aj] * scale[k]), -np.ones(nv)]),
        (np.concatenate([rr, [nr], nr + 1 + Acoo.row, nr + 1 + m + np.arange(nv)]),
         np.concatenate([1 + kk, [0], 1 + k, 1 + np.arange(nv)])),
    ), shape=(nr + 1 + m + nv, 1 + nv))
    b = np.concatenate([*rhs, [0.0], c, np.zeros(nv)])
    q = np.zeros(1 + nv)
    q[0] = 1.0
    cones = [clarabel.ZeroConeT(n_eq), clarabel.NonnegativeConeT(n_ineq),
             clarabel.SecondOrderConeT(1 + len(c)), clarabel.PSDTriangleConeT(pr)]
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    # one thread: the same solution, and a fifth less CPU at n = 4-6 than with its default
    # (every core; a service worker shares them with the others)
    settings.max_threads = 1
    if tolerance is not None:
        settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = tolerance
    try:
        sol = clarabel.DefaultSolver(sp.csc_matrix((1 + nv, 1 + nv)), q, Aall, b, cones,
                                     settings).solve()
    except Exception as exc:  # a crash of the solver: no point to judge
        raise SubproblemSolveError(f"the certificate's relaxation failed: {exc}") from exc
    status = str(getattr(sol, "status", "Solved")).split(".")[-1]
    word = _STATUS_WORDS.get(status, SOLVER_ERROR)
    x = np.asarray(sol.x, dtype=np.float64)
    if x.size != 1 + nv:
        raise SubproblemSolveError("the certificate's relaxation returned no solution")
    Y = np.empty((pr, pr))
    Y[iu, ju] = x[1:] * scale
    Y[ju, iu] = x[1:] * scale
    X = Y if not reduced else coef[:, None] * Y[np.ix_(red, red)] * coef[None, :]
    return X, float(x[0]), word


def solve_relaxation(
    problem: DesignProblem, *, fix_gauge: bool = True, torque: TorqueResidual | None = None
) -> Relaxation:
    """Solve the Shor relaxation of the paper's objective (module docstring) by Clarabel, at
    its default tolerances (1e-8).

    Raises ``SubproblemSolveError`` if Clarabel fails outright; an inaccurate solve is
    returned with its status (the caller claims nothing from it)."""
    from .errors import SubproblemSolveError

    t0 = time.perf_counter()
    torque = torque if torque is not None else TorqueResidual(_context(problem))
    X, value, status = solve_lifted(problem, fix_gauge=fix_gauge, eliminate_gauge=True,
                                    affine=_affine_map(problem, torque))
    if status == SOLVER_ERROR:  # as cvxpy did: a failure, not an inaccurate answer
        raise SubproblemSolveError("the certificate's relaxation failed: Clarabel gave up")
    if status not in (OPTIMAL, "optimal_inaccurate"):  # infeasible/limits: no point, no value
        X, value = np.full_like(X, np.nan), math.nan
    return Relaxation(
        X=X,
        value=value,
        scale=torque_scale(problem, torque),
        status=status,
        time_s=time.perf_counter() - t0,
    )


def extract_design(problem: DesignProblem, X: FloatArray) -> tuple[FloatArray, FloatArray]:
    """A design from a relaxation's X: its leading eigenvector [1; z] (scaled so its first
    entry is 1, or z = X[1:, 0] if that entry vanishes), each moment put on its circle
    |mu_s| = C (axial where the relaxation leaves it at zero), each field into its disk.
    Returns (mu (n, 2) [A m^2] body frame, B (n, 2) [T])."""
    n = problem.tentacle.n_segments
    C = problem.tentacle.moment_magnitude
    w, V = np.linalg.eigh(0.5 * (X + X.T))
    lead = V[:, -1] * math.sqrt(max(w[-1], 0.0))
    z = lead[1:] / lead[0] if abs(lead[0]) > 1e-9 else X[1:, 0]
    u = z[: 2 * n].reshape(n, 2)
    v = z[2 * n :].reshape(n, 2)
    norms = np.linalg.norm(u, axis=1)
    axial = problem.environment.e_ins
    u = np.where(norms[:, None] > 1e-9, u / np.maximum(norms, 1e-300)[:, None], axial)
    v = v / np.maximum(1.0, np.linalg.norm(v, axis=1))[:, None]
    return C * u, problem.max_field * v


def _feasible(problem: DesignProblem, B: FloatArray) -> bool:
    slack = 1.0 + 1e-9
    if np.any(np.linalg.norm(B, axis=1) > problem.max_field * slack):
        return False
    if problem.max_field_change is not None and len(B) > 1:
        return bool(np.all(np.linalg.norm(np.diff(B, axis=0), axis=1)
                           <= problem.max_field_change * slack))
    return True


def best_extracted(
    problem: DesignProblem, X: FloatArray, torque: TorqueResidual | None = None
) -> tuple[FloatArray, FloatArray, float]:
    """The extracted design of least real residual among its own fields and the least-squares
    refit for its moments (that refit ignores a field-change bound: then only if it meets it).
    Returns (mu, B, ||lambda|| [N m]). ``torque`` as for ``_affine_map``."""
    mu, B = extract_design(problem, X)
    ctx = torque.ctx if torque is not None else _context(problem)
    L = problem.tentacle.links_per_segment
    q = [problem.desired.at_step(k, L) for k in range(1, ctx.n + 1)]
    options = [B, least_squares_fields(ctx, mu, q)]
    best: tuple[FloatArray, FloatArray, float] | None = None
    for Bc in options:
        if not _feasible(problem, Bc):
            continue
        res = float(np.linalg.norm(paper_residual(
            problem.tentacle, problem.environment, problem.desired, mu, Bc)))
        if best is None or res < best[2]:
            best = (mu, Bc, res)
    if best is None:  # only the projected fields can violate nothing: unreachable in practice
        best = (mu, B, math.inf)
    return best


def polish(
    problem: DesignProblem,
    mu: FloatArray,
    B: FloatArray,
    max_evaluations: int = 50,
    torque: TorqueResidual | None = None,
) -> tuple[FloatArray, FloatArray, float]:
    """Local least squares (scipy, trust-region reflective) on the paper's residual from a
    design, over the magnetisation angles (mu_1 fixed: the gauge) and the fields, written
    B(k) = B_max w_k / sqrt(1 + |w_k|^2) so they stay in the disk. Returns (mu, B,
    ||lambda|| [N m]) of the result, judged by ``paper_residual`` (inf if it breaks the
    field-change bound)."""
    from scipy.optimize import least_squares

    torque = torque if torque is not None else TorqueResidual(_context(problem))
    ctx = torque.ctx
    n, C, Bm = ctx.n, ctx.C, ctx.max_field
    e = problem.environment.e_ins
    ang0 = np.arctan2(e[0] * mu[:, 1] - e[1] * mu[:, 0], mu @ e)
    base = math.atan2(e[1], e[0]) + ang0[0]
    # w from B: |B| / B_max = |w| / sqrt(1 + |w|^2), a little inside the disk's edge
    rho = np.minimum(np.linalg.norm(B, axis=1) / Bm, 1.0 - 1e-6)
    w0 = (B / Bm) / np.sqrt(np.maximum(1.0 - rho**2, 1e-12))[:, None]

    def unpack(x: FloatArray) -> tuple[FloatArray, FloatArray]:
        ang = base + np.concatenate([[0.0], x[: n - 1]])
        m = C * np.stack([np.cos(ang), np.sin(ang)], 1)
        w = x[n - 1 :].reshape(n, 2)
        return m, Bm * w / np.sqrt(1.0 + np.sum(w**2, axis=1, keepdims=True))

    def residual(x: FloatArray) -> FloatArray:
        m, b = unpack(x)
        r = torque.c + np.einsum("ib,ib->i", torque.Mt @ m.ravel(), b[torque.step])
        return r / ctx.k_ref

    x0 = np.concatenate([ang0[1:] - ang0[0], w0.ravel()])
    sol = least_squares(residual, x0, xtol=1e-15, ftol=1e-15, gtol=1e-15,
                        max_nfev=max_evaluations)
    m, b = unpack(sol.x)
    if not _feasible(problem, b):
        return m, b, math.inf
    res = float(np.linalg.norm(paper_residual(
        problem.tentacle, problem.environment, problem.desired, m, b)))
    return m, b, res


def certify(problem: DesignProblem, torque: TorqueResidual | None = None) -> Certificate:
    """The certificate of a problem: lower bound [N m] on the paper's residual of any design,
    and the verdict on an exact (zero-residual) design (module docstring). ``torque``: the
    problem's planar TorqueResidual if the caller has one (its tensors at the desired shapes
    depend on the chain, the environment and the path only)."""
    torque = torque if torque is not None else TorqueResidual(_context(problem))
    relax = solve_relaxation(problem, torque=torque)
    k_ref = problem.tentacle.reference_stiffness
    tol = ZERO_TOLERANCE * relax.scale
    accurate = relax.status == OPTIMAL and math.isfinite(relax.value)
    if not accurate:
        return Certificate(
            lower_bound_n_m=0.0,
            verdict="unknown",
            design_residual_n_m=math.nan,
            tolerance_n_m=tol * k_ref,
            solver_status=relax.status,
            solve_time_s=relax.time_s,
        )
    # the interior-point objective is accurate to Clarabel's gap tolerances (1e-8 absolute
    # and relative); take them off so the bound stays a bound
    bound = max(0.0, relax.value - 1e-8 * (1.0 + abs(relax.value)))
    mu, B, res = best_extracted(problem, relax.X, torque)
    if bound <= tol and res > tol * k_ref:
        # the bound allows an exact design but the extraction is not one: look for it
        # locally from there (a proof only by exhibiting it)
        res = min(res, polish(problem, mu, B, torque=torque)[2])
    if bound > tol:
        verdict = "impossible"
    elif res <= tol * k_ref:
        verdict = "possible"
    else:
        verdict = "unknown"
    return Certificate(
        lower_bound_n_m=bound * k_ref,
        verdict=verdict,
        design_residual_n_m=res,
        tolerance_n_m=tol * k_ref,
        solver_status=relax.status,
        solve_time_s=relax.time_s,
    )


def certify_or_none(
    problem: DesignProblem, torque: TorqueResidual | None = None
) -> Certificate | None:
    """``certify``, or None if the relaxation's solver fails outright (the design does not
    depend on it, so a failed bound never fails a design)."""
    from .errors import SubproblemSolveError

    try:
        return certify(problem, torque)
    except SubproblemSolveError:
        return None


def relaxation_start(problem: DesignProblem) -> FloatArray:
    """A start magnetisation (n, 2) [A m^2] body frame: the relaxation's extracted design
    (mu_1 along the distal axis, the gauge)."""
    relax = solve_relaxation(problem)
    if not np.all(np.isfinite(relax.X)):
        from .model import axial_magnetization

        return axial_magnetization(problem.tentacle, problem.environment)
    return best_extracted(problem, relax.X)[0]


# measured cost of ``certify`` [s] by n (benchmarks/certificate_cost.py, loaded machine;
# n = 4-12 with the hand-posed program, 16 and 32 through cvxpy: upper estimates there)
_MEASURED_COST_S = ((4, 0.08), (8, 0.56), (12, 4.2), (16, 18.0), (32, 600.0))


def estimated_cost_s(n_segments: int) -> float:
    """The expected time of ``certify`` [s] at n segments: log-log interpolation of the
    measured costs (extrapolated with the last slope)."""
    n = np.log([c[0] for c in _MEASURED_COST_S])
    t = np.log([c[1] for c in _MEASURED_COST_S])
    x = math.log(max(n_segments, 1))
    if x >= n[-1]:
        return float(math.exp(t[-1] + (t[-1] - t[-2]) / (n[-1] - n[-2]) * (x - n[-1])))
    return float(math.exp(np.interp(x, n, t)))


def should_certify(setting: bool | None, n_segments: int) -> bool:
    """The ``certificate`` option: True/False as given, None (auto) for n <= the auto limit."""
    if setting is None:
        return n_segments <= CERTIFICATE_AUTO_MAX_SEGMENTS
    return bool(setting)


__all__ = [
    "CERTIFICATE_AUTO_MAX_SEGMENTS",
    "ZERO_TOLERANCE",
    "Relaxation",
    "best_extracted",
    "certify",
    "certify_or_none",
    "estimated_cost_s",
    "extract_design",
    "polish",
    "relaxation_start",
    "should_certify",
    "solve_relaxation",
    "torque_scale",
]
