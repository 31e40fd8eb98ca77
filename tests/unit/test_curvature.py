"""The exact curvature of the planar reached-shape error (solvers/curvature.py): against
central differences of the tracked gradient J^T r, the circle's own curvature against the
true error along the circle, the augmented least-squares rows against the quadratic they
encode, and an SCP run with it that reaches a known exact design."""

from __future__ import annotations

import time

import numpy as np
import pytest
from exact_designs import exact_torque_designs  # tests/unit/: scipy's exact designs

from solvers import (
    DesignOptions,
    DesignProblem,
    Environment,
    Tentacle,
    design,
    desired_from_angles,
)
from solvers.curvature import EIGENVALUE_FLOOR, curvature_rows, step_hessian
from solvers.forward import simulate
from solvers.fullspace import FullSpaceResidual
from solvers.residuals import Context, ReachedShapeResidual
from solvers.scp import SCPOptions, run_scp
from solvers.subproblem import tangential


def _ctx(links: int, n: int = 3, desired_q: np.ndarray | None = None) -> Context:
    t = Tentacle(n_segments=n, links_per_segment=links)
    env = Environment(gravity=(1.0, -9.81))
    q = np.radians([3.0, 5.0, -4.0, 2.0, 7.0, -1.0, 2.0, 4.0])[: n * links]
    if desired_q is not None:
        q = desired_q
    d, t = desired_from_angles(q, t, env)
    return Context(
        tentacle=t, environment=env, desired=d, obstacles=(), max_field=0.02, stability_rank=2
    )


def _point(seed: int, n: int = 3, field: float = 0.3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    ang = rng.uniform(-np.pi, np.pi, n)
    return np.concatenate([np.stack([np.cos(ang), np.sin(ang)], 1).ravel(),
                           rng.normal(size=2 * n) * field])


def _residual(ctx: Context) -> FullSpaceResidual:
    res = FullSpaceResidual(ctx)
    res.curvature = True
    return res


def _step_gradients(ev) -> list[np.ndarray]:
    return [ev.J[a:b].T @ ev.r[a:b] for a, b in zip(ev.bounds[:-1], ev.bounds[1:], strict=True)]


@pytest.mark.parametrize(("links", "seed"), [(1, 4), (2, 4), (2, 11)])
def test_exact_curvature_is_the_derivative_of_the_tracked_gradient(links: int, seed: int) -> None:
    """J_k^T J_k + S_k is the Hessian of 0.5 ||r_k||^2: central differences of J_k^T r_k at
    tracked equilibria (each a converged Newton solve, a different computation from the
    closed forms), every block (moments, the step's field, their coupling)."""
    ctx = _ctx(links)
    res = _residual(ctx)
    x = _point(seed)
    ev = res.linearize(res.evaluate(x))
    assert ev.curvature is not None
    p, eps = len(x), 1e-5
    fd = [np.zeros((p, p)) for _ in range(ctx.n)]
    for i in range(p):
        e = np.zeros(p)
        e[i] = eps
        gp = _step_gradients(res.linearize(res.evaluate(x + e, near=ev)))
        gm = _step_gradients(res.linearize(res.evaluate(x - e, near=ev)))
        for k in range(ctx.n):
            fd[k][:, i] = (gp[k] - gm[k]) / (2 * eps)
    n = ctx.n
    for k in range(ctx.n):
        a, b = ev.bounds[k], ev.bounds[k + 1]
        Jk = ev.J[a:b]
        exact = Jk.T @ Jk + ev.curvature[k]
        S_fd = fd[k] - Jk.T @ Jk
        scale = np.abs(fd[k]).max()
        # the dropped term is not small here (a point far from the path)
        assert np.abs(S_fd).max() > 0.1 * scale
        cols_B = slice(2 * n + 2 * k, 2 * n + 2 * k + 2)
        for rows, cols in [(slice(0, 2 * n), slice(0, 2 * n)), (slice(0, 2 * n), cols_B),
                           (cols_B, cols_B)]:
            np.testing.assert_allclose(exact[rows, cols], fd[k][rows, cols], rtol=0,
                                       atol=1e-6 * scale)
        # and nothing outside the moments and B_k
        others = np.ones(p, bool)
        others[: 2 * n] = False
        others[cols_B] = False
        assert np.all(ev.curvature[k][others] == 0.0)


def test_the_circle_curvature_is_that_of_the_error_along_the_circle() -> None:
    """Along mu_s(t) = rot(t a_s) mu_s (exactly on the circle) and B + t dB, the second
    derivative of the true 0.5 ||r||^2 (central differences of tracked evaluations) is
    y^T H y summed over the steps, H from ``step_hessian`` (circle term included); without
    the circle term it is not."""
    ctx = _ctx(2)
    res = _residual(ctx)
    x = _point(7)
    ev = res.linearize(res.evaluate(x))
    n = ctx.n
    rng = np.random.default_rng(3)
    a = rng.normal(size=n)
    dB = rng.normal(size=2 * n) * 0.5
    free = np.ones(n)
    mu = x[: 2 * n].reshape(n, 2)

    def at(t: float) -> np.ndarray:
        y = x.copy()
        c, s = np.cos(t * a), np.sin(t * a)
        y[: 2 * n] = np.stack([c * mu[:, 0] - s * mu[:, 1], s * mu[:, 0] + c * mu[:, 1]],
                              1).ravel()
        y[2 * n :] += t * dB
        return y

    def f(t: float) -> float:
        e = res.evaluate(at(t), near=ev)
        return 0.5 * float(e.r @ e.r)

    def slope(t: float) -> float:
        """d/dt 0.5 ||r(x(t))||^2 from the tracked gradient J^T r and x'(t)."""
        e = res.linearize(res.evaluate(at(t), near=ev))
        m = at(t)[: 2 * n].reshape(n, 2)
        dx = np.concatenate([(a[:, None] * np.stack([-m[:, 1], m[:, 0]], 1)).ravel(), dB])
        return float((e.J.T @ e.r) @ dx)

    h = 1e-4
    second = (slope(h) - slope(-h)) / (2 * h)
    first = (f(h) - f(-h)) / (2 * h)
    d = np.concatenate([(a[:, None] * np.stack([-mu[:, 1], mu[:, 0]], 1)).ravel(), dB])
    quad, lin, plain = 0.0, 0.0, 0.0
    for k in range(n):
        lo, hi = ev.bounds[k], ev.bounds[k + 1]
        E, H, g = step_hessian(ev.J[lo:hi], ev.r[lo:hi], ev.curvature[k], mu, free, k)
        y = E.T @ d
        np.testing.assert_allclose(E @ y, _restricted(d, E), atol=1e-14)  # d is in E's span
        quad += y @ H @ y
        lin += g @ y
        Jk = ev.J[lo:hi]
        plain += d @ (Jk.T @ Jk + ev.curvature[k]) @ d
    assert first == pytest.approx(lin, rel=1e-6)
    assert second == pytest.approx(quad, rel=1e-6)
    assert abs(plain - second) > 1e-2 * abs(second)  # the circle term matters


def _restricted(d: np.ndarray, E: np.ndarray) -> np.ndarray:
    return E @ (E.T @ d)


def test_curvature_rows_encode_the_clipped_quadratic_with_the_block_structure() -> None:
    """||r' + J' d||^2 - ||r'||^2 = ||r + J_t d||^2 - ||r||^2 + d^T (H_+ - J_t^T J_t) d for d
    along the circles (H_+ each step's Hessian with eigenvalues clipped at the floor); step
    k's rows touch the moments and B_k only, and a PSD step Hessian is kept exactly."""
    ctx = _ctx(2)
    res = _residual(ctx)
    x = _point(4)
    ev = res.linearize(res.evaluate(x))
    n, p = ctx.n, len(x)
    mu = x[: 2 * n].reshape(n, 2)
    free = np.ones(n)
    free[0] = 0.0  # a fixed moment keeps both its axes
    Jp, rp, bp = curvature_rows(ev.J, ev.r, ev.bounds, ev.curvature, mu, free)
    Jt = tangential(ev.J, mu, free)
    rng = np.random.default_rng(1)
    saw_clip = False
    for trial in range(5):
        d = rng.normal(size=p) * 0.05 * (trial > 0)
        d[:2] = 0.0  # the fixed moment does not move
        for s_ in range(1, n):  # the free ones along their circles
            u = mu[s_] / np.linalg.norm(mu[s_])
            d[2 * s_ : 2 * s_ + 2] -= (d[2 * s_ : 2 * s_ + 2] @ u) * u
        lhs = np.sum((rp + Jp @ d) ** 2) - rp @ rp
        rhs = np.sum((ev.r + Jt @ d) ** 2) - ev.r @ ev.r
        for k in range(n):
            lo, hi = ev.bounds[k], ev.bounds[k + 1]
            E, H, _ = step_hessian(ev.J[lo:hi], ev.r[lo:hi], ev.curvature[k], mu, free, k)
            w, V = np.linalg.eigh(H)
            saw_clip |= bool(w[0] < 0)
            Hp = (V * np.maximum(w, EIGENVALUE_FLOOR * w[-1])) @ V.T
            y = E.T @ d
            JE = Jt[lo:hi] @ E
            rhs += y @ (Hp - JE.T @ JE) @ y
        # (the rows' constant ||r'||^2 is large where a direction is clipped to the floor)
        assert lhs == pytest.approx(rhs, rel=1e-9, abs=1e-13 * (rp @ rp))
    assert saw_clip  # the point has negative curvature somewhere: the clip was exercised
    for k in range(n):
        rows = Jp[bp[k] : bp[k + 1]]
        other_B = np.ones(n, bool)
        other_B[k] = False
        assert np.all(rows[:, 2 * n :].reshape(len(rows), n, 2)[:, other_B] == 0.0)


def test_appended_rows_add_the_psd_part_of_the_dropped_term_to_gauss_newton(monkeypatch) -> None:
    """MODE "gn+s+": Gauss-Newton's own rows plus rows of zero residual L^T with L L^T the
    PSD part of (exact Hessian - J_t^T J_t) per step: the model is the Gauss-Newton model
    plus d^T S_+ d exactly (no constant), and never below it."""
    import solvers.curvature as cv

    monkeypatch.setattr(cv, "MODE", "gn+s+")
    ctx = _ctx(2)
    res = _residual(ctx)
    x = _point(4)
    ev = res.linearize(res.evaluate(x))
    n, p = ctx.n, len(x)
    mu = x[: 2 * n].reshape(n, 2)
    free = np.ones(n)
    Jp, rp, _ = cv.curvature_rows(ev.J, ev.r, ev.bounds, ev.curvature, mu, free)
    Jt = tangential(ev.J, mu, free)
    assert rp @ rp == pytest.approx(ev.r @ ev.r, rel=1e-14)
    rng = np.random.default_rng(8)
    for _ in range(4):
        d = rng.normal(size=p) * 0.05
        for s_ in range(n):
            u = mu[s_] / np.linalg.norm(mu[s_])
            d[2 * s_ : 2 * s_ + 2] -= (d[2 * s_ : 2 * s_ + 2] @ u) * u
        gn = np.sum((ev.r + Jt @ d) ** 2)
        extra = 0.0
        for k in range(n):
            lo, hi = ev.bounds[k], ev.bounds[k + 1]
            E, H, _ = cv.step_hessian(ev.J[lo:hi], ev.r[lo:hi], ev.curvature[k], mu, free, k)
            JE = ev.J[lo:hi] @ E
            w, V = np.linalg.eigh(H - JE.T @ JE)
            y = V.T @ (E.T @ d)
            extra += float(np.sum(np.maximum(w, 0.0) * y**2))
        value = np.sum((rp + Jp @ d) ** 2)
        assert value == pytest.approx(gn + extra, rel=1e-10)
        assert value >= gn - 1e-12


def _plant(seed: int, n: int = 3) -> tuple[Context, np.ndarray]:
    """Desired angles and a design whose torque residual is zero there (scipy's least
    squares on the paper's residual, independent of the engine), its desired shapes
    stable: the exact reached-shape design of its path. (context, scaled design)"""
    env = Environment()
    t0 = Tentacle(n_segments=n)
    Bmax = 0.02
    for t, desired, mu, B in exact_torque_designs(
        seed, t0, env, n_angles=n * t0.links_per_segment, spread=0.2, max_field=0.9 * Bmax,
        tries=100,
    ):
        ctx = Context(tentacle=t, environment=env, desired=desired, obstacles=(),
                      max_field=Bmax, stability_rank=2)
        x = ctx.pack(mu, B)
        ev = FullSpaceResidual(ctx).evaluate(x)
        if np.linalg.norm(ev.r) < 1e-8 and ev.margins.min() > 0.2:
            return ctx, x
    raise AssertionError("no stable plant found")  # pragma: no cover


@pytest.mark.parametrize("seed", [0, 1])
def test_an_scp_run_with_the_exact_curvature_reaches_a_known_exact_design(seed: int) -> None:
    """A path with a known exact design (``_plant``): the full-space run with the
    exact-curvature model, from a perturbed design, drives the reached-shape error to zero,
    and the insertion of what it returns reaches the desired shapes, stable."""
    ctx, x_true = _plant(seed)
    n = ctx.n
    res = _residual(ctx)
    free = np.ones(n)
    free[0] = 0.0  # the gauge
    rng = np.random.default_rng(seed + 2)
    a = rng.normal(size=n) * 0.03
    a[0] = 0.0
    x0 = x_true.copy()
    mu = x0[: 2 * n].reshape(n, 2)
    c, s = np.cos(a), np.sin(a)
    x0[: 2 * n] = np.stack([c * mu[:, 0] - s * mu[:, 1], s * mu[:, 0] + c * mu[:, 1]], 1).ravel()
    x0[2 * n :] += rng.normal(size=2 * n) * 0.01
    start = res.linearize(res.evaluate(x0))
    assert start.curvature is not None and float(start.r @ start.r) > 1e-6
    out = run_scp(res, x0, free, SCPOptions(stability_rank=2), max_field_change=None,
                  deadline=time.perf_counter() + 60, initial=start)
    assert any(h.accepted for h in out.history)
    assert float(out.evaluation.r @ out.evaluation.r) < 1e-14
    # what a full insertion of the design returned reaches (the path has more than one
    # exact design: the run need not return to x_true)
    inserted = ReachedShapeResidual(ctx).evaluate(out.x)
    assert inserted.confirmed and float(inserted.r @ inserted.r) < 1e-14
    assert inserted.margins.min() > 0.05


@pytest.mark.parametrize("mode", ["clip", "gn+s+"])
def test_a_design_with_the_exact_curvature_claims_what_an_insertion_reaches(
    monkeypatch, mode: str
) -> None:
    """With the option on, a whole design runs its full-space phase on the exact-curvature
    model (the subproblem sees the curvature rows), and the shapes it claims are those an
    independent forward insertion of its inputs reaches."""
    import solvers.curvature as cv
    import solvers.fullspace as fs
    import solvers.scp as scp

    monkeypatch.setattr(fs, "EXACT_CURVATURE", True)
    monkeypatch.setattr(cv, "MODE", mode)
    used = []
    real = scp.curvature_rows

    def spy(*args, **kwargs):
        used.append(True)
        return real(*args, **kwargs)

    monkeypatch.setattr(scp, "curvature_rows", spy)
    rng = np.random.default_rng(3)
    env = Environment()
    desired, t = desired_from_angles(np.radians(rng.uniform(-9.0, 9.0, 4)),
                                     Tentacle(n_segments=4), env)
    problem = DesignProblem(tentacle=t, environment=env, desired=desired, compare_baseline=False)
    res = design(problem, DesignOptions(starts=1, full_space=True))
    assert used
    again = simulate(problem.tentacle, problem.environment, res.magnetization, res.fields)
    for a, b in zip(res.shapes, again, strict=True):
        np.testing.assert_allclose(a.points, b.points, atol=1e-9)
        assert a.stable == b.stable and a.snap_through == b.snap_through


def test_a_run_without_the_option_uses_gauss_newton() -> None:
    """The option is off by default: the full-space residual carries no curvature."""
    res = FullSpaceResidual(_ctx(2))
    ev = res.linearize(res.evaluate(_point(4)))
    assert ev.curvature is None
