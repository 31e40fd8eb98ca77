"""A small convex program handed to Clarabel directly.

``min 1/2 x'Px + q'x`` over x (n,) subject to equality rows ``A x = b``, inequality rows
``A x <= b`` and second-order cones ``||u + U x||_2 <= t``. The SCP subproblems (coil
currents in `command_scp`, magnet poses in `poses`) change structure from one iteration to
the next, so a cvxpy problem would be rebuilt each time, and its canonicalisation costs more
than the solve; this builder poses the same program in Clarabel's standard form
``A x + s = b, s in K`` without it.

Rows are emitted kind by kind (all equalities, then all inequalities, then the cones in the
order they were added), whatever the order of the calls: Clarabel's input, hence its
iterates, depend only on the rows of each kind and their order.
"""

from __future__ import annotations

import numpy as np

from .model import FloatArray


class ConicProgram:
    """The constraints of a convex program over n variables; `solve` adds the objective."""

    def __init__(self, n: int) -> None:
        self.n = int(n)
        self._eq: list[tuple[FloatArray, FloatArray]] = []
        self._leq: list[tuple[FloatArray, FloatArray]] = []
        self._soc: list[tuple[float, FloatArray, FloatArray]] = []

    def _rows(self, A: FloatArray, b: FloatArray) -> tuple[FloatArray, FloatArray]:
        A = np.atleast_2d(np.asarray(A, dtype=np.float64))
        b = np.atleast_1d(np.asarray(b, dtype=np.float64))
        if A.shape != (len(b), self.n):
            raise ValueError(f"rows of shape {A.shape} with {len(b)} right-hand sides "
                             f"over {self.n} variables")
        return A, b

    def eq(self, A: FloatArray, b: FloatArray) -> None:
        """``A x = b`` (A (k, n), b (k,))."""
        self._eq.append(self._rows(A, b))

    def leq(self, A: FloatArray, b: FloatArray) -> None:
        """``A x <= b`` (A (k, n), b (k,))."""
        self._leq.append(self._rows(A, b))

    def abs_leq(self, a: FloatArray, c: float, bound: float) -> None:
        """``|c + a . x| <= bound`` (a (n,)): two inequality rows."""
        a = np.asarray(a, dtype=np.float64)
        self.leq(np.vstack([a, -a]), np.array([bound - c, bound + c]))

    def soc(self, t: float, u: FloatArray, U: FloatArray) -> None:
        """``||u + U x||_2 <= t`` (u (k,), U (k, n))."""
        U, u = self._rows(U, u)
        self._soc.append((float(t), u, U))

    def solve(self, P, q: FloatArray) -> FloatArray | None:
        """The minimiser of ``1/2 x'Px + q'x`` (P (n, n) symmetric positive semidefinite,
        dense or sparse; q (n,)) under the constraints, or None when Clarabel reports no
        (almost) solved status, breaks down, or returns a non-finite x."""
        import clarabel
        import scipy.sparse as sp

        blocks: list[FloatArray] = []
        rhs: list[FloatArray] = []
        cones = []
        if self._eq:
            blocks += [A for A, _ in self._eq]
            rhs += [b for _, b in self._eq]
            cones.append(clarabel.ZeroConeT(sum(len(b) for _, b in self._eq)))
        if self._leq:
            blocks += [A for A, _ in self._leq]
            rhs += [b for _, b in self._leq]
            cones.append(clarabel.NonnegativeConeT(sum(len(b) for _, b in self._leq)))
        for t, u, U in self._soc:  # s = (t, u + U x) = b - A x
            blocks.append(np.vstack([np.zeros((1, self.n)), -U]))
            rhs.append(np.concatenate([[t], u]))
            cones.append(clarabel.SecondOrderConeT(1 + len(u)))
        A = sp.csc_matrix(np.vstack(blocks)) if blocks else sp.csc_matrix((0, self.n))
        b = np.concatenate(rhs) if rhs else np.zeros(0)
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        try:
            sol = clarabel.DefaultSolver(
                sp.triu(sp.csc_matrix(P), format="csc"),
                np.asarray(q, dtype=np.float64),
                A,
                b,
                cones,
                settings,
            ).solve()
        except Exception:  # a breakdown of the solver (e.g. a singular KKT system): no x
            return None
        if sol.status not in (clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved):
            return None
        x = np.asarray(sol.x, dtype=np.float64)
        return x if np.all(np.isfinite(x)) else None
