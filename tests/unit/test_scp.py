"""The SCP: residual models against finite differences, and the loop's rules one by one."""

from __future__ import annotations

import itertools
import time
from dataclasses import replace

import numpy as np
import pytest

import solvers.subproblem as subproblem_module
from solvers import Environment, StepModel, Tentacle, desired_from_angles, paper_residual
from solvers.residuals import Context, Evaluation, ReachedShapeResidual, TorqueResidual
from solvers.scp import SCPOptions, SCPStatus, effective_weight, merit, project, run_scp


def _ctx(links: int = 1, n: int = 3) -> Context:
    t = Tentacle(n_segments=n, links_per_segment=links)
    env = Environment(gravity=(1.0, -9.81))
    q = np.radians([3.0, 5.0, -4.0, 2.0, 7.0, -1.0, 2.0, 4.0])[: n * links]
    d, t = desired_from_angles(q, t, env)
    return Context(
        tentacle=t, environment=env, desired=d, obstacles=(), max_field=0.02, stability_rank=2
    )


def _fd_jacobian(f, x: np.ndarray, eps: float) -> np.ndarray:
    return np.array([(f(x + eps * e) - f(x - eps * e)) / (2 * eps) for e in np.eye(len(x))]).T


def _unit_moments(rng: np.random.Generator, n: int, field: float) -> np.ndarray:
    ang = rng.uniform(-np.pi, np.pi, n)
    return np.concatenate([np.stack([np.cos(ang), np.sin(ang)], 1).ravel(),
                           rng.normal(size=2 * n) * field])


# ----------------------------------------------------------------- the residual models
@pytest.mark.parametrize("links", [1, 2])
def test_torque_residual_is_the_papers_lambda_with_exact_jacobian(links: int) -> None:
    ctx = _ctx(links)
    res = TorqueResidual(ctx)
    x = np.random.default_rng(0).normal(size=12) * 0.5
    ev = res.linearize(res.evaluate(x))
    mu, B = ctx.unpack(x)
    lam = paper_residual(ctx.tentacle, ctx.environment, ctx.desired, mu, B) / ctx.k_ref
    np.testing.assert_allclose(ev.r, lam, rtol=1e-12, atol=1e-14)
    J = _fd_jacobian(lambda y: res.evaluate(y).r, x, 1e-6)
    np.testing.assert_allclose(ev.J, J, rtol=1e-6, atol=1e-8)
    for k in range(3):
        sm = StepModel(ctx.tentacle, ctx.environment, k + 1)
        H = sm.hessian(ctx.desired.at_step(k + 1, links), mu, B[k])
        # the margin: the least Rayleigh quotient v^T H v / v^T K v
        r = 1.0 / np.sqrt(sm.stiffness)
        expected = np.linalg.eigvalsh(H * r[:, None] * r[None, :])[0]
        assert ev.margins[k] == pytest.approx(expected, rel=1e-9)


def test_stability_lmi_data_is_the_derivative_of_the_reduced_hessian() -> None:
    ctx = _ctx(1)
    res = TorqueResidual(ctx)
    x = np.random.default_rng(1).normal(size=12) * 0.4
    ev = res.linearize(res.evaluate(x))
    k = 2
    sm = StepModel(ctx.tentacle, ctx.environment, k + 1)
    q = ctx.desired.at_step(k + 1, 1)
    mu0, B0 = ctx.unpack(x)
    K = np.diag(sm.stiffness)
    from scipy.linalg import eigh

    w, V = eigh(sm.hessian(q, mu0, B0[k]), K, subset_by_index=[0, 1])  # held fixed

    def reduced(y: np.ndarray) -> np.ndarray:
        mu, B = ctx.unpack(y)
        return (V.T @ sm.hessian(q, mu, B[k]) @ V).ravel()

    A = _fd_jacobian(reduced, x, 1e-6)
    # a mode's sign is arbitrary: the diagonal rows (v_i^T dH v_i) are sign-free, the
    # off-diagonal ones agree up to the product of the two modes' signs
    diag_rows = [0, 3]
    np.testing.assert_allclose(ev.A[k][diag_rows], A[diag_rows], rtol=1e-6,
                               atol=1e-8 * np.abs(A).max())
    for row in (1, 2):
        sign = np.sign(ev.A[k][row] @ A[row])
        np.testing.assert_allclose(ev.A[k][row], sign * A[row], rtol=1e-6,
                                   atol=1e-8 * np.abs(A).max())
    np.testing.assert_allclose(np.diag(ev.M0[k]), w, rtol=1e-10)
    np.testing.assert_allclose(np.diag(ev.M0[k]), np.diag(reduced(x).reshape(2, 2)), rtol=1e-9)


@pytest.mark.parametrize("links", [1, 2])
def test_reached_shape_jacobian_and_lmi_are_total_derivatives_of_the_insertion(links: int):
    """The Jacobian of the reached centres, and the LMI data at the reached shapes, against
    central differences of full insertions: the shape's own sensitivity included."""
    ctx = _ctx(links)
    res = ReachedShapeResidual(ctx)
    x = _unit_moments(np.random.default_rng(3), 3, 0.25)  # bends the chain by ~15 degrees
    ev = res.linearize(res.evaluate(x))
    assert ev.shapes is not None and all(s.stable and not s.snap_through for s in ev.shapes)
    J = _fd_jacobian(lambda y: res.evaluate(y).r, x, 1e-6)
    np.testing.assert_allclose(ev.J, J, rtol=1e-5, atol=1e-6 * np.abs(J).max())
    # the softest mode's eigenvalue moves with the first diagonal entry of the LMI data
    # (Hellmann-Feynman); at large deflections the partial derivative (shape held) is far off
    dmargin = _fd_jacobian(lambda y: res.evaluate(y).margins, x, 1e-6)
    lmi = np.array([A.reshape(M0.shape[0], M0.shape[0], -1)[0, 0]
                    for M0, A in zip(ev.M0, ev.A, strict=True)])
    np.testing.assert_allclose(lmi, dmargin, rtol=1e-5, atol=1e-6 * np.abs(dmargin).max())


def test_predicted_trial_points_equal_the_full_insertion_near_an_accepted_point() -> None:
    ctx = _ctx(1)
    res = ReachedShapeResidual(ctx)
    x = _unit_moments(np.random.default_rng(4), 3, 0.3)
    ev = res.linearize(res.evaluate(x))
    step = np.random.default_rng(5).normal(size=12) * 1e-3
    predicted = res.evaluate(x + step, near=ev)
    assert not predicted.confirmed
    full = res.confirm(predicted)
    assert full.confirmed and full.insertion is not None
    np.testing.assert_allclose(predicted.r, full.r, atol=1e-10)
    np.testing.assert_allclose(predicted.margins, full.margins, rtol=1e-9)


# ----------------------------------------------------------------- the loop
class Quadratic:
    """r(x) = S (x - x*) + c (x - x*)^2 elementwise: a residual whose curvature sets how
    well the linear model predicts it. Stability is far from binding (margins 1)."""

    def __init__(self, ctx: Context, x_star: np.ndarray, curvature: float = 0.0) -> None:
        self.ctx = ctx
        self.x_star = x_star
        rng = np.random.default_rng(7)
        n = ctx.n
        m = 2 * n * (n + 1) // 2 + 4 * n
        self.S = rng.normal(size=(m, 4 * n))
        # the loop's block factorisation needs step k's rows free of other steps' fields
        bounds = np.linspace(0, m, n + 1).astype(int)
        for k in range(n):
            a, b = bounds[k], bounds[k + 1]
            for j in range(n):
                if j != k:
                    self.S[a:b, 2 * n + 2 * j : 2 * n + 2 * j + 2] = 0.0
        self.bounds = bounds
        self.c = curvature
        self.evaluations = 0

    def _r(self, x: np.ndarray) -> np.ndarray:
        z = x - self.x_star
        return self.S @ z + self.c * (self.S @ (z * z))

    def evaluate(self, x: np.ndarray, near: Evaluation | None = None) -> Evaluation:
        self.evaluations += 1
        n = self.ctx.n
        return Evaluation(x=x, r=self._r(x), margins=np.ones(n), bounds=self.bounds)

    def confirm(self, ev: Evaluation) -> Evaluation:
        return ev

    def linearize(self, ev: Evaluation) -> Evaluation:
        z = ev.x - self.x_star
        J = self.S + self.c * 2.0 * self.S * z[None, :]
        n = self.ctx.n
        M0 = [np.eye(min(k + 1, 2)) for k in range(n)]
        A = [np.zeros((M.shape[0] ** 2, 4 * n)) for M in M0]
        return replace(ev, J=J, M0=M0, A=A)


def _x_star(ctx: Context) -> np.ndarray:
    rng = np.random.default_rng(8)
    return project(_unit_moments(rng, ctx.n, 0.3), ctx.n)


def _start(ctx: Context, x_star: np.ndarray, offset: float) -> np.ndarray:
    x0 = x_star.copy()
    x0[2 * ctx.n :] += offset  # fields off the optimum; moments exact
    return x0


def test_an_exact_linear_problem_converges_to_its_solution() -> None:
    ctx = _ctx(1)
    xs = _x_star(ctx)
    res = Quadratic(ctx, xs)
    free = np.ones(3)
    out = run_scp(res, _start(ctx, xs, 0.1), free, SCPOptions(), max_field_change=None,
                  deadline=time.perf_counter() + 30)
    assert out.status is SCPStatus.CONVERGED
    assert out.merit <= 1e-20 or "no small change improves" in out.reason
    np.testing.assert_allclose(out.x, xs, atol=1e-6)


def test_accepted_steps_on_the_boundary_grow_the_trust_region() -> None:
    ctx = _ctx(1)
    xs = _x_star(ctx)
    opts = SCPOptions(initial_radius=1e-3, endgame_steps=0)
    out = run_scp(Quadratic(ctx, xs), _start(ctx, xs, 0.1), np.ones(3), opts,
                  max_field_change=None, deadline=time.perf_counter() + 30)
    radii = [h.trust_radius for h in out.history]
    # a linear model is exact: every step is accepted and the radius doubles until the
    # solution is inside it
    assert radii[:3] == pytest.approx([2e-3, 4e-3, 8e-3])
    assert all(h.accepted for h in out.history[:3])
    np.testing.assert_allclose(out.x, xs, atol=1e-6)


def test_ratio_test_rejects_a_step_the_model_overpromises_and_shrinks_the_radius() -> None:
    ctx = _ctx(1)
    xs = _x_star(ctx)
    res = Quadratic(ctx, xs, curvature=40.0)  # strongly nonlinear: big steps fail
    opts = SCPOptions(initial_radius=1.0, max_iterations=40, endgame_steps=0)
    out = run_scp(res, _start(ctx, xs, 0.3), np.ones(3), opts, max_field_change=None,
                  deadline=time.perf_counter() + 30)
    rejected = [h for h in out.history if not h.accepted and h.predicted_decrease > 0]
    assert rejected, "a strongly curved residual must see rejected steps"
    for h in rejected:
        ratio = h.actual_decrease / h.predicted_decrease
        assert ratio <= opts.accept_ratio
    # a step with ratio below shrink_ratio leaves at most a quarter of the radius it had
    hist = [h for h in out.history if h.phase == ""]
    for prev, cur in itertools.pairwise(hist):
        if cur.predicted_decrease > 0 and (
            cur.actual_decrease < opts.shrink_ratio * cur.predicted_decrease
        ):
            assert cur.trust_radius <= 0.25 * prev.trust_radius * (1 + 1e-12)
        if not cur.accepted:
            assert cur.merit == prev.merit or prev.accepted  # a rejected step does not move
    merits = [h.merit for h in out.history]
    assert merits == sorted(merits, reverse=True)  # the merit never increases
    assert out.merit < merits[0]


def test_iteration_limit_is_a_status_not_an_exception() -> None:
    ctx = _ctx(1)
    xs = _x_star(ctx)
    res = Quadratic(ctx, xs, curvature=40.0)
    opts = SCPOptions(max_iterations=2, endgame_steps=0, tol_progress=0.0)
    out = run_scp(res, _start(ctx, xs, 0.3), np.ones(3), opts, max_field_change=None,
                  deadline=time.perf_counter() + 30)
    assert out.status is SCPStatus.MAX_ITERATIONS and out.iterations == 2
    assert not out.converged


def test_time_limit_stops_before_the_first_iteration() -> None:
    ctx = _ctx(1)
    xs = _x_star(ctx)
    out = run_scp(Quadratic(ctx, xs), _start(ctx, xs, 0.3), np.ones(3), SCPOptions(),
                  max_field_change=None, deadline=time.perf_counter() - 1.0)
    assert out.status is SCPStatus.TIME_LIMIT and out.iterations == 0


def test_collapsed_trust_region_is_stalled_not_converged(monkeypatch) -> None:
    """A model that always overpromises: every step is rejected until the radius is gone."""
    ctx = _ctx(1)
    xs = _x_star(ctx)
    res = Quadratic(ctx, xs)
    real = res.evaluate

    def spoiled(x, near=None):
        ev = real(x, near)
        if near is not None:  # every trial point is worse than the model says
            return replace(ev, r=ev.r + 1.0)
        return ev

    monkeypatch.setattr(res, "evaluate", spoiled)
    opts = SCPOptions(max_iterations=200, endgame_steps=0, min_radius=1e-6)
    out = run_scp(res, _start(ctx, xs, 0.3), np.ones(3), opts, max_field_change=None,
                  deadline=time.perf_counter() + 30)
    assert out.status is SCPStatus.STALLED and not out.converged
    assert out.radius < opts.min_radius


@pytest.mark.parametrize(
    ("status", "expected"),
    [("infeasible", SCPStatus.SUBPROBLEM_FAILED), ("numerical_error", SCPStatus.SUBPROBLEM_FAILED)],
)
def test_a_subproblem_that_cannot_be_solved_ends_as_subproblem_failed(
    monkeypatch, status: str, expected: SCPStatus
) -> None:
    ctx = _ctx(1)
    xs = _x_star(ctx)

    def failing(self, data, accuracy=None):
        return subproblem_module.SubproblemSolution(status, np.zeros(self.p), np.nan, np.nan)

    monkeypatch.setattr(subproblem_module.Subproblem, "solve", failing)
    opts = SCPOptions(min_radius=1e-3)
    out = run_scp(Quadratic(ctx, xs), _start(ctx, xs, 0.3), np.ones(3), opts,
                  max_field_change=None, deadline=time.perf_counter() + 30)
    assert out.status is expected
    assert all(not h.accepted for h in out.history)


def test_stationarity_on_an_inaccurate_subproblem_is_subproblem_inaccurate(monkeypatch) -> None:
    """At the solution the model promises nothing; if only an inaccurate solve says so, the
    run does not claim convergence."""
    ctx = _ctx(1)
    xs = _x_star(ctx)
    real = subproblem_module.Subproblem.solve

    def inaccurate(self, data, accuracy=None):
        sol = real(self, data, subproblem_module.Accuracy.FINE)
        return replace(sol, status="optimal_inaccurate")

    monkeypatch.setattr(subproblem_module.Subproblem, "solve", inaccurate)
    res = Quadratic(ctx, xs)
    # any decrease is "too small" with tol_decrease = 2: the first fine solve certifies
    opts = SCPOptions(tol_decrease=2.0, endgame_steps=0)
    x0 = _start(ctx, xs, 0.01)
    out = run_scp(res, x0, np.ones(3), opts, max_field_change=None,
                  deadline=time.perf_counter() + 30)
    assert out.status is SCPStatus.SUBPROBLEM_INACCURATE
    assert not out.converged


def test_stop_predicate_ends_the_run_as_converged() -> None:
    ctx = _ctx(1)
    xs = _x_star(ctx)
    out = run_scp(Quadratic(ctx, xs), _start(ctx, xs, 0.3), np.ones(3), SCPOptions(),
                  max_field_change=None, deadline=time.perf_counter() + 30,
                  stop=lambda ev: True)
    assert out.status is SCPStatus.CONVERGED and out.iterations == 0
    assert "desired" in out.reason


def test_trust_radius_is_handed_on_and_records_keep_the_start_index() -> None:
    ctx = _ctx(1)
    xs = _x_star(ctx)
    out = run_scp(Quadratic(ctx, xs, curvature=5.0), _start(ctx, xs, 0.3), np.ones(3),
                  SCPOptions(), max_field_change=None, deadline=time.perf_counter() + 30,
                  start=3, phase="torque", radius=0.01)
    first = next(h for h in out.history if h.phase == "torque")
    assert first.trust_radius <= 0.02  # began from the radius it was given
    assert all(h.start == 3 for h in out.history)
    assert out.radius == out.history[[h.phase for h in out.history].index("torque")].trust_radius \
        or out.radius > 0


def test_slack_weight_in_the_ratio_is_the_weight_the_subproblem_used() -> None:
    """Below a merit of 1e-3 the subproblem's stability weight is capped; the merit of the
    ratio test must use the same cap (else slack would look 1000x cheaper to the model)."""
    opts = SCPOptions()
    assert effective_weight(opts, 1.0) == opts.stability_weight
    assert effective_weight(opts, 1e-6) == pytest.approx(1e-2)
    ev = Evaluation(x=np.zeros(12), r=np.zeros(3), margins=np.array([0.0, 0.05, 0.1]),
                    bounds=np.array([0, 1, 2, 3]))
    assert merit(ev, 0.05, 2.0) == pytest.approx(2.0 * 0.05)


# ----------------------------------------------------------------- model and merit agree
class TradingClearance(Quadratic):
    """A linear residual exact at x* and one clearance row per step that x* violates: the
    penalised optimum trades error for clearance, so ||r|| *grows* along the accepted steps
    while the violation falls (what a design near an obstacle does)."""

    def __init__(self, ctx: Context, x_star: np.ndarray) -> None:
        super().__init__(ctx, x_star)
        n = ctx.n
        rng = np.random.default_rng(11)
        self.a = np.full(n, -0.05)  # [-] every step short of clearance at x*
        self.b = np.zeros((n, 4 * n))
        for k in range(n):
            cols = [*range(2 * (k + 1)), 2 * n + 2 * k, 2 * n + 2 * k + 1]
            self.b[k, cols] = rng.normal(size=len(cols))
        self.b[:, : 2 * n] = 0.0  # through the fields only: the moments stay on the circle

    def _g(self, x: np.ndarray) -> np.ndarray:
        return self.a + self.b @ (x - self.x_star)

    def evaluate(self, x: np.ndarray, near: Evaluation | None = None) -> Evaluation:
        ev = super().evaluate(x, near)
        return replace(ev, clearance_violation=float(np.sum(np.maximum(0.0, -self._g(x)))))

    def linearize(self, ev: Evaluation) -> Evaluation:
        ev = super().linearize(ev)
        g = self._g(ev.x)
        return replace(ev, G=[self.b[k : k + 1] for k in range(self.ctx.n)],
                       g=[g[k : k + 1] for k in range(self.ctx.n)])


def test_no_progress_is_judged_at_one_clearance_weight() -> None:
    """The clearance weight follows ||r||, so along a run that trades error for clearance
    the merits of successive accepted points carry different weights. Judged like that the
    merit seems to stall (it grows with the weight) while at any one weight every step
    lowers it; a run must not stop as converged with the clearance still short while the
    exact penalty could remove it."""
    ctx = replace(_ctx(1), clearance_rows=1)
    xs = _x_star(ctx)
    res = TradingClearance(ctx, xs)
    opts = SCPOptions(initial_radius=0.01, max_iterations=60, endgame_steps=0)
    out = run_scp(res, xs.copy(), np.ones(3), opts, max_field_change=None,
                  deadline=time.perf_counter() + 30)
    # before the weights were made equal, the run stopped on "no further progress" after
    # three accepted steps with the clearance still short by 0.05 dl at every step
    assert out.converged, out.reason
    assert out.evaluation.clearance_violation < 1e-6, out.reason


def test_soft_modes_are_the_softest_generalised_eigenpairs_at_every_size() -> None:
    """Against scipy's generalised symmetric eigensolver on the dense pencil (H_q, K),
    H_q = K + T^T diag(h) T, for steps of many sizes (several padding buckets at once)."""
    from scipy.linalg import eigh

    from solvers.residuals import soft_modes

    rng = np.random.default_rng(2)
    sizes = [1, 2, 3, 7, 8, 9, 16, 17, 30]
    K = [rng.uniform(0.5, 1.5, N) * 1e-2 for N in sizes]
    h = [rng.normal(size=N) * 2e-3 for N in sizes]
    modes = soft_modes(K, h, 2)
    for k, hk, (lam, V) in zip(K, h, modes, strict=True):
        N = len(k)
        T = np.tril(np.ones((N, N)))  # theta = T q
        Hq = np.diag(k) + T.T @ np.diag(hk) @ T
        w, _ = eigh(Hq, np.diag(k))
        r = min(2, N)
        np.testing.assert_allclose(lam, w[:r], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(V.T @ np.diag(k) @ V, np.eye(r), atol=1e-10)
        np.testing.assert_allclose(Hq @ V, np.diag(k) @ V * lam[None, :],
                                   atol=1e-10 * np.abs(Hq).max())


def test_a_rough_stationarity_certificate_ends_where_a_fine_one_would() -> None:
    """A rough solve that certifies stationarity by a wide margin ends the run where the
    fine re-solve would have: the same point, status and merit, with fewer subproblems
    (torque-phase threshold, several random starts); with the safety factor made infinite
    every certificate is re-solved finely, as before."""
    import solvers.scp as scp_module

    ctx = _ctx(2, n=4)
    res = TorqueResidual(ctx)
    free = np.ones(4)
    free[0] = 0.0
    opts = SCPOptions(tol_decrease=1e-2, endgame_steps=0)
    rng = np.random.default_rng(5)
    fewer = 0
    for _ in range(4):
        x0 = _unit_moments(rng, 4, 0.3)
        x0[:2] = (0.0, -1.0)  # the gauge, as the design holds it
        quick = run_scp(res, x0, free, opts, max_field_change=None,
                        deadline=time.perf_counter() + 60)
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(scp_module, "ROUGH_CERTIFICATE_SAFETY", float("inf"))
            fine = run_scp(res, x0, free, opts, max_field_change=None,
                           deadline=time.perf_counter() + 60)
        assert quick.status is fine.status
        np.testing.assert_array_equal(quick.x, fine.x)
        assert quick.merit == fine.merit
        assert len(quick.history) <= len(fine.history)
        fewer += len(quick.history) < len(fine.history)
    assert fewer >= 1  # the rule did take effect somewhere


def test_tridiagonal_soft_modes_match_the_dense_pencil_in_hard_cases() -> None:
    """The O(N) soft modes of long chains (the tridiagonal pencil in theta) against scipy's
    dense generalised eigensolver on (H_q, K): unstable steps (negative curvature), no load
    at all (every value 1: a fully degenerate pencil, any K-orthonormal basis is right),
    a single link, the longest chains, and values in a tight cluster (tiny loads)."""
    from scipy.linalg import eigh

    from solvers.residuals import TRIDIAGONAL_MODES_MIN_LINKS, soft_modes, tridiagonal_soft_modes

    rng = np.random.default_rng(5)
    cases = []
    for N in (1, 2, 17, 40, 64, 128):
        k = rng.uniform(0.5, 1.5, N) * 1e-3
        cases += [(k, rng.normal(size=N) * 2e-4), (k, -np.abs(rng.normal(size=N)) * 5e-3),
                  (k, np.zeros(N)), (k, rng.normal(size=N) * 1e-12)]
    for rank in (1, 2, 3):
        modes = tridiagonal_soft_modes([c[0] for c in cases], [c[1] for c in cases], rank)
        for (k, hk), (lam, V) in zip(cases, modes, strict=True):
            N = len(k)
            T = np.tril(np.ones((N, N)))
            Hq = np.diag(k) + T.T @ np.diag(hk) @ T
            w = eigh(Hq, np.diag(k), eigvals_only=True)
            r = min(rank, N)
            np.testing.assert_allclose(lam, w[:r], rtol=1e-10, atol=1e-12)
            np.testing.assert_allclose(V.T @ np.diag(k) @ V, np.eye(r), atol=1e-9)
            # (V^T K V = I: the scale of V^T H_q V is that of the values)
            np.testing.assert_allclose(V.T @ Hq @ V, np.diag(lam),
                                       atol=1e-10 * max(1.0, float(np.abs(w).max())))
    # the dispatch: below the threshold the dense path (the numbers small designs were
    # tested on), from it on the tridiagonal one; both the same modes up to sign
    small = [rng.uniform(0.5, 1.5, N) * 1e-3 for N in (3, TRIDIAGONAL_MODES_MIN_LINKS - 1)]
    hs = [rng.normal(size=len(k)) * 2e-4 for k in small]
    for (l1, V1), (l2, V2) in zip(soft_modes(small, hs, 2), tridiagonal_soft_modes(small, hs, 2),
                                  strict=True):
        np.testing.assert_allclose(l1, l2, rtol=1e-10)
        np.testing.assert_allclose(np.abs(V1.T @ np.diag(small[-1] if len(V1) > 3 else small[0])
                                          @ V2), np.eye(2), atol=1e-8)


def test_a_dominated_run_stops_where_the_predicate_says_without_its_endgame() -> None:
    ctx = _ctx(1)
    xs = _x_star(ctx)
    seen: list[tuple[int, float]] = []

    def dominated(it: int, phi: float) -> bool:
        seen.append((it, phi))
        return it >= 3

    opts = SCPOptions(initial_radius=1e-3, tol_progress=0.0)  # slow: far from done at 3
    out = run_scp(Quadratic(ctx, xs), _start(ctx, xs, 0.3), np.ones(3), opts,
                  max_field_change=None, deadline=time.perf_counter() + 30,
                  dominated=dominated)
    assert out.status is SCPStatus.DOMINATED and not out.converged
    assert out.iterations == 3 and out.endgame_steps == 0
    assert not any("endgame" in h.phase for h in out.history)
    # the predicate sees the iterations done and the merit of the point it would go on from
    assert [it for it, _ in seen] == [0, 1, 2, 3]
    assert seen[-1][1] == pytest.approx(out.merit)
    assert seen[-1][1] < seen[0][1]
