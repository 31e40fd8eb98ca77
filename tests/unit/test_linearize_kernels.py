"""The compiled planar reached-shape iteration (issue 16, stop 23; solvers/_linearize_kernels):
the linearisation and the tracked trials against the NumPy code they replace (kept as the
reference: ``residual.compiled = False``) on random chains, fields and magnetisations, to
round-off; and the kernel's derivatives against central differences of re-solved
equilibria (an independent truth: Newton at perturbed designs)."""

from __future__ import annotations

import numpy as np
import pytest

from solvers import Environment, Tentacle, desired_from_angles
from solvers.chain import minimize
from solvers.fullspace import FullSpaceResidual
from solvers.residuals import Context, ReachedShapeResidual

RTOL = 1e-12


def _ctx(n: int, links: int, seed: int, obstacles: tuple = (),
         min_clearance: float = 0.0) -> Context:
    rng = np.random.default_rng(seed)
    t = Tentacle(n_segments=n, links_per_segment=links)
    g = rng.normal(size=2)
    g = 9.81 * g / np.linalg.norm(g)
    e = rng.normal(size=2)
    e /= np.linalg.norm(e)
    env = Environment(gravity=(float(g[0]), float(g[1])),
                      insertion_direction=(float(e[0]), float(e[1])))
    q = rng.normal(scale=0.08, size=n * links)
    d, t = desired_from_angles(q, t, env)
    return Context(tentacle=t, environment=env, desired=d, obstacles=obstacles,
                   max_field=0.02, stability_rank=3, min_clearance=min_clearance)


def _x(rng: np.random.Generator, n: int, field: float = 0.3) -> np.ndarray:
    ang = rng.uniform(-np.pi, np.pi, n)
    mag = rng.uniform(0.5, 1.0, n)
    mu = (mag[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)).ravel()
    return np.concatenate([mu, rng.normal(size=2 * n) * field])


def _close(got, want, what: str) -> None:
    got, want = np.asarray(got), np.asarray(want)
    assert got.shape == want.shape, what
    if not want.size:
        return
    scale = max(float(np.max(np.abs(want))), 1e-300)
    err = float(np.max(np.abs(got - want)))
    assert err <= RTOL * scale, f"{what}: {err:.3g} against {scale:.3g}"


CASES = [(4, 1, 0), (6, 1, 1), (8, 1, 2), (3, 2, 3), (5, 2, 4)]


@pytest.mark.parametrize(("n", "links", "seed"), CASES)
def test_compiled_linearisation_equals_the_numpy_one(n, links, seed):
    rng = np.random.default_rng(100 + seed)
    ctx = _ctx(n, links, seed)
    fast, ref = ReachedShapeResidual(ctx), ReachedShapeResidual(ctx)
    ref.compiled = False
    checked = 0
    for _ in range(4):
        ev = fast.evaluate(_x(rng, n))
        a, b = fast.linearize(ev), ref.linearize(ev)
        checked += sum(st.margin > 0 for st in ev.states)
        _close(a.J, b.J, "J")
        for k in range(n):
            _close(a.sensitivities[k], b.sensitivities[k], f"dtheta/dx step {k}")
            _close(a.M0[k], b.M0[k], f"M0 step {k}")
            _close(a.A[k], b.A[k], f"A step {k}")
            _close(a.G[k], b.G[k], f"G step {k}")
            _close(a.g[k], b.g[k], f"g step {k}")
    assert checked > 0  # some steps had an implicit derivative to compare


def test_compiled_linearisation_with_obstacles_equals_the_numpy_one():
    """The clearance rows read the kernel's joints and h_i perp(d_i), and a tracked trial's
    clearance violation its joints."""
    from solvers.path import Circle

    n = 4
    rng = np.random.default_rng(8)
    xs = [_x(rng, n, 0.1) for _ in range(3)]
    violated = 0
    for x0 in xs:
        # an obstacle beside the reached tip of x0, closer than the required clearance
        tip = ReachedShapeResidual(_ctx(n, 1, 7)).evaluate(x0).insertion.shapes[-1].points[-1]
        obstacles = (Circle(center=(float(tip[0]) + 0.004, float(tip[1])), radius=0.002),)
        ctx = _ctx(n, 1, 7, obstacles, min_clearance=0.003)
        assert ctx.clearance_rows > 0
        fast, ref = ReachedShapeResidual(ctx), ReachedShapeResidual(ctx)
        ref.compiled = False
        ev = fast.evaluate(x0)
        a, b = fast.linearize(ev), ref.linearize(ev)
        for k in range(n):
            _close(a.G[k], b.G[k], f"G step {k}")
            _close(a.g[k], b.g[k], f"g step {k}")
        assert any(np.any(G != 0) for G in a.G)
        x = a.x + rng.normal(size=ctx.p) * 1e-4
        ta, tb = fast.evaluate(x, near=a), ref.evaluate(x, near=b)
        assert ta.confirmed == tb.confirmed
        _close(ta.clearance_violation, tb.clearance_violation, "clearance violation")
        violated += (tb.clearance_violation > 0) and not tb.confirmed
    assert violated > 0, "the test needs tracked trials that touch the obstacle"


@pytest.mark.parametrize(("n", "links", "seed"), CASES)
@pytest.mark.parametrize("model", [ReachedShapeResidual, FullSpaceResidual])
def test_compiled_trials_equal_the_numpy_ones(n, links, seed, model):
    """Tracked trial points (tangent + Newton per step; in pieces for the full-space model):
    the same equilibria, residuals and margins as the NumPy loop, and the same verdicts."""
    rng = np.random.default_rng(200 + seed)
    ctx = _ctx(n, links, seed)
    fast, ref = model(ctx), model(ctx)
    ref.compiled = False
    tracked = 0
    for _ in range(3):
        ev = fast.linearize(fast.evaluate(_x(rng, n)))
        for scale in (1e-3, 1e-2, 0.1, 0.4):
            x = ev.x + rng.normal(size=ctx.p) * scale
            a, b = fast.evaluate(x, near=ev), ref.evaluate(x, near=ev)
            assert a.confirmed == b.confirmed
            finite = np.all(np.isfinite(b.r))
            assert bool(np.all(np.isfinite(a.r))) == bool(finite)
            if not finite:
                continue
            if not a.confirmed:
                tracked += 1
            _close(a.r, b.r, "r")
            _close(a.margins, b.margins, "margins")
            for sa, sb in zip(a.states, b.states, strict=True):
                _close(sa.equilibrium.theta, sb.equilibrium.theta, "theta")
                _close(sa.equilibrium.hessian.diag, sb.equilibrium.hessian.diag, "Hessian")
                assert sa.equilibrium.converged == sb.equilibrium.converged
                _close(sa.min_eigenvalue, sb.min_eigenvalue, "lambda_min")
    assert tracked > 0


def _equilibria(ctx: Context, x: np.ndarray, theta0: list[np.ndarray]) -> list[np.ndarray]:
    mu, B = ctx.unpack(x)
    out = []
    for k, chain in enumerate(ctx.chains):
        eq = minimize(chain, theta0[k], mu, B[k], ctx.forward.newton, compiled=False)
        assert eq.converged and eq.positive_definite
        out.append(eq.theta)
    return out


@pytest.mark.parametrize(("n", "links", "seed"), [(4, 1, 0), (3, 2, 3)])
def test_compiled_derivatives_match_central_differences(n, links, seed):
    """dtheta/dx, the centres' Jacobian and the load curvature's total derivative (through
    A = (W (x) W)^T dh/dx at fixed modes) of the kernel against central differences of
    equilibria re-solved by the NumPy Newton at x +- eps e_i."""
    rng = np.random.default_rng(300 + seed)
    ctx = _ctx(n, links, seed)
    res = ReachedShapeResidual(ctx)
    ev = res.linearize(res.evaluate(_x(rng, n, 0.15)))
    assert all(st.margin > 0 for st in ev.states)
    theta0 = [st.equilibrium.theta for st in ev.states]
    eps = 1e-6
    for i in range(ctx.p):
        e = np.zeros(ctx.p)
        e[i] = eps
        tp = _equilibria(ctx, ev.x + e, theta0)
        tm = _equilibria(ctx, ev.x - e, theta0)
        cp = np.concatenate([ch.centres(t).ravel() for ch, t in zip(ctx.chains, tp, strict=True)])
        cm = np.concatenate([ch.centres(t).ravel() for ch, t in zip(ctx.chains, tm, strict=True)])
        np.testing.assert_allclose(ev.J[:, i], (cp - cm) / (2 * eps) / res.norm,
                                   rtol=1e-5, atol=1e-6 * np.abs(ev.J).max())
        mup, Bp = ctx.unpack(ev.x + e)
        mum, Bm = ctx.unpack(ev.x - e)
        for k, chain in enumerate(ctx.chains):
            fd = (tp[k] - tm[k]) / (2 * eps)
            np.testing.assert_allclose(ev.sensitivities[k][:, i], fd, rtol=1e-5,
                                       atol=1e-6 * np.abs(ev.sensitivities[k]).max())
            # the load curvature at the re-solved equilibria, through the soft modes
            hp = chain.load_curvature(tp[k], *chain.loads(mup, Bp[k]))
            hm = chain.load_curvature(tm[k], *chain.loads(mum, Bm[k]))
            W = _modes_theta(res, ev, k)
            r = W.shape[1]
            # the rows (a, a) of A: free of the modes' arbitrary signs
            diag = np.arange(r) * (r + 1)
            np.testing.assert_allclose(ev.A[k][diag, i], (W**2).T @ (hp - hm) / (2 * eps),
                                       rtol=1e-5, atol=1e-6 * np.abs(ev.A[k]).max())


def _modes_theta(res: ReachedShapeResidual, ev, k: int) -> np.ndarray:
    """W = T V of step k's soft modes at ev (the generalised eigenvectors of (H_q, K))."""
    import scipy.linalg as sla

    chain = ev.states[k].chain
    eq = ev.states[k].equilibrium
    from solvers.chain import congruence_T

    Hq = congruence_T(eq.hessian.full())
    r = min(res.ctx.stability_rank, chain.n_links)
    w, V = sla.eigh(Hq, np.diag(chain.stiffness), subset_by_index=[0, r - 1])
    np.testing.assert_allclose(np.diag(ev.M0[k]), w, rtol=1e-9)
    return np.cumsum(V, axis=0)


def test_compiled_trials_in_pieces_equal_the_numpy_ones():
    """Trials one tangent step cannot follow, followed in 2, 4, 8 pieces: the pieces'
    designs x0 + (j / pieces) dx and the re-used tangent as in ``_follow_pieces``."""
    pieced = 0
    for seed in range(6):
        rng = np.random.default_rng(400 + seed)
        ctx = _ctx(4, 1, seed)
        fast, ref = FullSpaceResidual(ctx), FullSpaceResidual(ctx)
        ref.compiled = False
        ev = fast.linearize(fast.evaluate(_x(rng, 4)))
        for scale in (0.05, 0.1, 0.2):
            dx = rng.normal(size=ctx.p) * scale
            one = [ref._follow_pieces(ev.states[k], ev.sensitivities[k], ev.x, dx, k, 1,
                                      ctx.forward) for k in range(ctx.n)]
            a, b = fast.evaluate(ev.x + dx, near=ev), ref.evaluate(ev.x + dx, near=ev)
            assert bool(np.all(np.isfinite(a.r))) == bool(np.all(np.isfinite(b.r)))
            if not np.all(np.isfinite(b.r)):
                continue
            pieced += any(eq is None for eq in one)
            _close(a.r, b.r, "r")
            _close(a.margins, b.margins, "margins")
            for sa, sb in zip(a.states, b.states, strict=True):
                _close(sa.equilibrium.theta, sb.equilibrium.theta, "theta")
    assert pieced > 0, "the test needs trials one piece cannot follow"


def test_compiled_tangential_projection_equals_the_numpy_one():
    """subproblem.tangential's kernel: the free moments' columns on the circle's tangent,
    the fixed ones and the fields untouched; and a projected row is orthogonal to mu_s."""
    from solvers.subproblem import tangential

    rng = np.random.default_rng(9)
    for n in (1, 4, 8):
        M = rng.normal(size=(37, 4 * n))
        mu = rng.normal(size=(n, 2))
        mu[0] = 0.0  # the guarded norm
        free = (rng.random(n) > 0.3).astype(float)
        got = tangential(M, mu, free)
        want = tangential(M, mu, free, compiled=False)
        np.testing.assert_allclose(got, want, rtol=RTOL, atol=0)
        for s in range(n):
            block = got[:, 2 * s : 2 * s + 2]
            if free[s] > 0:
                np.testing.assert_allclose(block @ mu[s], 0.0, atol=1e-12 * np.abs(M).max())
            else:
                np.testing.assert_array_equal(block, M[:, 2 * s : 2 * s + 2])
        np.testing.assert_array_equal(got[:, 2 * n :], M[:, 2 * n :])


def test_gathered_lmi_jacobians_equal_the_step_by_step_packing():
    """Subproblem._pack_lmi_jacobians by fixed gathers: the same entries in the same order
    as the step-by-step copy, and the same error for a Jacobian outside its columns."""
    from solvers.errors import SubproblemSolveError
    from solvers.subproblem import Backend, SubproblemKey, get_subproblem

    n = 4
    ranks = (1, 2, 2, 2)
    sub = get_subproblem(SubproblemKey(n_segments=n, ranks=ranks, backend=Backend.CLARABEL,
                                       has_field_change=False))
    rng = np.random.default_rng(10)
    A = []
    for k, r in enumerate(ranks):
        Ak = np.zeros((r * r, 4 * n))
        _, _, _, ncol, cb = sub.a_blocks[k]
        Ak[:, :ncol] = rng.normal(size=(r * r, ncol))
        Ak[:, cb : cb + 2] = rng.normal(size=(r * r, 2))
        A.append(Ak)
    np.testing.assert_array_equal(sub._pack_lmi_jacobians(A), sub._pack_lmi_jacobians_steps(A))
    bad = [a.copy() for a in A]
    bad[1][0, sub.a_blocks[1][3]] = 1.0  # step 2 depending on segment 3's moment
    with pytest.raises(SubproblemSolveError):
        sub._pack_lmi_jacobians_steps(bad)
    with pytest.raises(SubproblemSolveError):
        sub._pack_lmi_jacobians(bad)


@pytest.mark.parametrize(("n", "links"), [(4, 1), (8, 1), (16, 1), (6, 2)])
def test_compiled_soft_mode_batches_equal_the_numpy_ones(n, links):
    """residuals.soft_modes with its batches built by the kernel: the NumPy gathers' modes,
    and the softest generalised eigenpairs of (K + T^T diag(h) T, K) (scipy, unbatched)."""
    import scipy.linalg as sla

    from solvers.chain import Chain
    from solvers.residuals import TRIDIAGONAL_MODES_MIN_LINKS, soft_modes

    rng = np.random.default_rng(11 + n)
    t = Tentacle(n_segments=n, links_per_segment=links)
    chains = [Chain.at_step(t, Environment(), k) for k in range(1, n + 1)]
    if chains[-1].n_links >= TRIDIAGONAL_MODES_MIN_LINKS:
        pytest.skip("the tridiagonal pencil path, not the batches")
    K = [c.stiffness for c in chains]
    h = [rng.normal(size=c.n_links) * 0.3 * float(c.stiffness.mean()) for c in chains]
    got = soft_modes(K, h, 3)
    want = soft_modes(K, h, 3, compiled=False)
    for (wg, Vg), (ww, Vw), k, hk in zip(got, want, K, h, strict=True):
        _close(wg, ww, "lambda")
        _close(Vg, Vw, "V")
        N = len(k)
        T = np.tril(np.ones((N, N)))
        Hq = np.diag(k) + T.T @ np.diag(hk) @ T
        ref = sla.eigh(Hq, np.diag(k), eigvals_only=True)[: len(wg)]
        np.testing.assert_allclose(wg, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())
        np.testing.assert_allclose(Vg.T @ np.diag(k) @ Vg, np.eye(len(wg)), atol=1e-9)


def test_compiled_lmi_rows_equal_the_numpy_ones():
    """lmi_data's (W (x) W) rows by the kernel: the NumPy expression's A, and A's rows are
    the bilinear forms W_a^T diag(dh/dx_i) W_b (an independent contraction)."""
    from solvers.residuals import lmi_data

    rng = np.random.default_rng(12)
    for N, r in ((1, 1), (3, 2), (7, 3)):
        w = rng.normal(size=r)
        V = rng.normal(size=(N, r))
        dh = rng.normal(size=(N, 10))
        M0, A = lmi_data((w, V), dh)
        M0r, Ar = lmi_data((w, V), dh, compiled=False)
        np.testing.assert_array_equal(M0, M0r)
        _close(A, Ar, "A")
        W = np.cumsum(V, axis=0)
        want = np.einsum("ja,jb,ji->abi", W, W, dh).reshape(r * r, 10)
        np.testing.assert_allclose(A, want, rtol=1e-12, atol=1e-12 * np.abs(want).max())


def test_gathered_stability_violation_equals_the_step_by_step_one():
    """Subproblem._violation by fixed gathers: stability_violation's max(0, margin -
    lambda_min) per step, NaN and a violation of exactly zero included."""
    from solvers.subproblem import Backend, SubproblemKey, get_subproblem, stability_violation

    ranks = (1, 2, 2, 2)
    sub = get_subproblem(SubproblemKey(n_segments=4, ranks=ranks, backend=Backend.CLARABEL,
                                       has_field_change=False))
    rng = np.random.default_rng(13)

    class Data:  # the two fields _violation reads
        def __init__(self, M0, margin):
            self.M0, self.margin = M0, margin

    for trial in range(20):
        w = [rng.normal(size=r) * 0.2 + 0.1 for r in ranks]
        if trial == 1:
            w[2][1] = np.nan
        if trial == 2:
            w[3][0] = 0.1  # margin - lambda = 0 exactly
        M0 = [np.diag(x) for x in w]
        d = Data(M0, 0.1)
        want = stability_violation(M0, 0.1)
        got = sub._violation(d)
        assert got.tobytes() == want.tobytes()
    # blocks of other sizes than the subproblem's ranks: the step-by-step answer
    M0 = [np.diag(rng.normal(size=2)) for _ in range(4)]
    assert sub._violation(Data(M0, 0.1)).tobytes() == stability_violation(M0, 0.1).tobytes()


@pytest.mark.parametrize(("n", "links", "seed"), [(4, 1, 0), (6, 2, 1)])
def test_torque_lmi_jacobians_equal_the_step_by_step_ones(n, links, seed):
    """TorqueResidual.linearize scales every row's curvature derivative at once: the same
    A, to the bit, as scaled_columns step by step (elementwise products either way)."""
    from solvers.residuals import TorqueResidual, lmi_data

    ctx = _ctx(n, links, seed)
    tq = TorqueResidual(ctx)
    rng = np.random.default_rng(seed)
    for _ in range(3):
        x = _x(rng, n)
        lin = tq.linearize(tq.evaluate(x))
        mu, B = ctx.unpack(x)
        _, dh_dmu = tq._curvatures(mu, B)
        dh_dB = tq.Nct @ mu.ravel()
        modes = tq._modes[1]
        for k, (a, b) in enumerate(zip(tq.bounds[:-1], tq.bounds[1:], strict=True)):
            dh = ctx.scaled_columns(k, dh_dmu[a:b], dh_dB[a:b])
            assert lmi_data(modes[k], dh)[1].tobytes() == lin.A[k].tobytes()
