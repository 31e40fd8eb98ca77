"""Where the torque phase starts: a deterministic core, then directions drawn from the seed.

A design's starts (``DesignOptions.starts``) are, in order:

- start 0, the axial magnetisation (every segment along its own axis: the conventional
  catheter's magnetisation);
- start 1, the magnetisation read off the semidefinite (Shor) relaxation of the paper's
  torque residual (certificate.py's relaxation, solved here by ``solve_start_relaxation``;
  its leading eigenvector, moments put on their circles, the gauge mu_1 along the distal
  axis), on paths of at most ``RELAXATION_START_MAX_SEGMENTS`` segments;
- the others, random directions from ``seed`` (``design._random_magnetization``).

Why the relaxation: the paper's objective is bilinear in the moments and the fields, and
its landscape over the moments' angles has many local minima; which of them a random
start falls into is a lottery, and the reached-shape phase polishes whatever basin it is
given (on the S-curve of issue 17, 40 random starts ended at 0.60-2.6 mm full-shape RMS).
The relaxation sees every basin at once (its optimum bounds every design's residual from
below), and its read-off is a property of the path alone: the same for every seed, and so
is everything the deterministic core leads to. The seed only draws the starts beyond it,
so a request's answer depends on the seed only where an extra start finds a better basin.

The relaxation is a semidefinite program of side 1 + 4n (its cost grows like n^6:
docs/solver.md "A lower bound"); beyond the size limit, or when its solver fails or
returns no finite solution, start 1 is a random direction as the others (the design never
fails for its start).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from .model import FloatArray, axial_magnetization
from .problem import DesignProblem
from .residuals import Context

# The start's relaxation costs (solve_start_relaxation, one process, CPU): 15 ms at n = 4,
# 37 ms at 6, 0.15-0.18 s at 8, growing like n^6 (docs/solver.md "A lower bound"), against
# 0.25-0.6 s for a whole default design at n = 4-6 and 0.45-0.9 s at 8
# (benchmarks/s_curve_seeds.py --peers): up to 6 segments it stays under a tenth of the
# design; beyond, start 1 is random as the others
RELAXATION_START_MAX_SEGMENTS = 6
RELAXATION_START = 1  # the start (0-based) the relaxation's read-off takes
# Clarabel's gap and feasibility tolerances for the start's relaxation [-]: a start uses only
# the leading eigenvector. Measured against certificate.py's solve (1e-8): the same optimum
# to 1e-5, the read-off within 5 degrees on scenarios B-D, the S-curve and smooth paths of
# n = 4 and 6, 17-28 degrees apart on scenario A, E and an n = 8 path
START_TOLERANCE = 1e-5


@dataclass(slots=True)
class StartPlan:
    """The start magnetisations of one design, computed when asked for (a design that stops
    after its first start never solves the relaxation).

    ``problem`` is the problem the torque phase runs on (for a cascade, the coarse one);
    ``ctx`` its context; ``seed`` draws the random starts.
    """

    problem: DesignProblem
    ctx: Context
    seed: int
    _rng: np.random.Generator = field(init=False)
    _relaxed: FloatArray | None = field(init=False, default=None)
    _tried: bool = field(init=False, default=False)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)

    def uses_relaxation(self, s: int) -> bool:
        """Whether start s (0-based) is the relaxation's read-off (if it can be computed)."""
        return s == RELAXATION_START and self.ctx.n <= RELAXATION_START_MAX_SEGMENTS

    def start(self, s: int) -> tuple[FloatArray, str]:
        """Start s (0-based) of the torque phase, asked for in order 0, 1, 2, ...: (mu0 (n, 2)
        [A m^2] body frame, what it is in words: "axial", "relaxation" or "random")."""
        if s == 0:
            return axial_magnetization(self.problem.tentacle, self.problem.environment), "axial"
        if self.uses_relaxation(s):
            mu = self.relaxed()
            if mu is not None:
                return mu, "relaxation"
        from .design import _random_magnetization

        return _random_magnetization(self.ctx, self._rng), "random"

    def relaxed(self) -> FloatArray | None:
        """The relaxation's read-off magnetisation (solved once), or None if its solver
        failed or gave no finite solution."""
        if not self._tried:
            self._tried = True
            self._relaxed = relaxation_magnetization(self.problem)
        return self._relaxed


def relaxation_magnetization(problem: DesignProblem) -> FloatArray | None:
    """The magnetisation (n, 2) [A m^2] body frame read off the Shor relaxation of the
    paper's objective on ``problem`` (certificate.py: leading eigenvector, moments on their
    circles, mu_1 along the distal axis), or None when the relaxation's solver fails or its
    solution is not finite. Deterministic: a function of the problem alone."""
    from .certificate import extract_design

    solved = solve_start_relaxation(problem)
    if solved is None:
        return None
    mu, _ = extract_design(problem, solved[0])
    return mu


def solve_start_relaxation(problem: DesignProblem) -> tuple[FloatArray, float] | None:
    """certificate.py's relaxation (the same lifted map, constraints and gauge), posed to
    Clarabel directly and to START_TOLERANCE: (X (1 + 4n, 1 + 4n) scaled units, its
    objective [-]), or None if Clarabel ends without a finite solution.

    Why not ``certificate.solve_relaxation``: a start needs the relaxation's leading
    eigenvector, not a bound to 1e-8, and through cvxpy the build costs as much as the
    solve at n = 4 (about 30 ms, as much as a tenth of a whole design there).

    Variables: t and svec(X) (Clarabel's PSD triangle: upper triangle by columns,
    off-diagonal entries times sqrt 2); minimise t subject to (t, c + A vec X) in the
    second-order cone, the trace equalities and the gauge (zero cone), the field bounds
    (non-negative cone) and svec(X) in the PSD triangle cone.
    """
    import clarabel

    from .certificate import _affine_map

    n = problem.tentacle.n_segments
    c, A, p = _affine_map(problem)
    # svec index of X[i, j] (i <= j), column by column, and the scale of that entry
    iu, ju = np.triu_indices(p)
    order = np.lexsort((iu, ju))  # by column, then row
    iu, ju = iu[order], ju[order]
    nv = iu.size
    index = np.empty((p, p), dtype=np.int64)
    index[iu, ju] = np.arange(nv)
    index[ju, iu] = np.arange(nv)
    scale = np.where(iu == ju, 1.0, 1.0 / math.sqrt(2.0))  # X_ij = scale * svec_k

    def entry(i: int, j: int) -> tuple[int, float]:
        k = index[i, j]
        return 1 + int(k), float(scale[k])  # (column in x = [t, svec], coefficient)

    # A vec(X) (vec by columns) as a map of svec(X)
    Acoo = A.tocoo()
    flat_i, flat_j = Acoo.col % p, Acoo.col // p
    k = index[flat_i, flat_j]
    lifted = sp.csc_matrix((Acoo.data * scale[k], (Acoo.row, 1 + k)), shape=(A.shape[0], 1 + nv))

    def row(terms: list[tuple[int, int, float]]) -> sp.csr_matrix:
        cols, vals = [], []
        for i, j, w in terms:
            col, s = entry(i, j)
            cols.append(col)
            vals.append(w * s)
        return sp.csr_matrix((vals, ([0] * len(cols), cols)), shape=(1, 1 + nv))

    u0, v0 = 1, 1 + 2 * n
    eq_rows, eq_b = [row([(0, 0, 1.0)])], [1.0]
    for s in range(n):
        a = u0 + 2 * s
        eq_rows.append(row([(a, a, 1.0), (a + 1, a + 1, 1.0)]))
        eq_b.append(1.0)
    e = problem.environment.e_ins
    eq_rows += [row([(0, u0, 1.0)]), row([(0, u0 + 1, 1.0)])]
    eq_b += [float(e[0]), float(e[1])]
    in_rows, in_b = [], []
    for kk in range(n):
        a = v0 + 2 * kk
        in_rows.append(row([(a, a, 1.0), (a + 1, a + 1, 1.0)]))
        in_b.append(1.0)
    if problem.max_field_change is not None:
        bound = (problem.max_field_change / problem.max_field) ** 2
        for kk in range(1, n):
            a, b = v0 + 2 * kk, v0 + 2 * (kk - 1)
            in_rows.append(row([(a, a, 1.0), (a + 1, a + 1, 1.0), (b, b, 1.0),
                                (b + 1, b + 1, 1.0), (a, b, -2.0), (a + 1, b + 1, -2.0)]))
            in_b.append(bound)
    t_row = sp.csr_matrix(([-1.0], ([0], [0])), shape=(1, 1 + nv))
    psd = sp.hstack([sp.csr_matrix((nv, 1)), -sp.identity(nv, format="csr")])
    Aall = sp.vstack([*eq_rows, *in_rows, t_row, -lifted, psd], format="csc")
    b = np.concatenate([eq_b, in_b, [0.0], c, np.zeros(nv)])
    q = np.zeros(1 + nv)
    q[0] = 1.0
    cones = [clarabel.ZeroConeT(len(eq_rows)), clarabel.NonnegativeConeT(len(in_rows)),
             clarabel.SecondOrderConeT(1 + len(c)), clarabel.PSDTriangleConeT(p)]
    st = clarabel.DefaultSettings()
    st.verbose = False
    st.tol_gap_abs = st.tol_gap_rel = st.tol_feas = START_TOLERANCE
    try:
        sol = clarabel.DefaultSolver(sp.csc_matrix((1 + nv, 1 + nv)), q, Aall, b, cones,
                                     st).solve()
    except Exception:  # a crash of the solver only loses this start: it falls back
        return None
    x = np.asarray(sol.x, dtype=np.float64)
    if x.size != 1 + nv or not np.all(np.isfinite(x)):
        return None
    X = np.empty((p, p))
    X[iu, ju] = x[1:] * scale
    X[ju, iu] = x[1:] * scale
    return X, float(x[0])


__all__ = [
    "RELAXATION_START",
    "RELAXATION_START_MAX_SEGMENTS",
    "START_TOLERANCE",
    "StartPlan",
    "relaxation_magnetization",
    "solve_start_relaxation",
]
