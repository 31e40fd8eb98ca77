"""The full-space reached-shape model: tracked equilibria against the insertion, its
Jacobians against finite differences of the tracked equilibria, and designs whose claimed
shapes an independent forward insertion reproduces."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from solvers import DesignOptions, DesignProblem, Environment, Tentacle, design, desired_from_angles
from solvers.forward import simulate
from solvers.fullspace import SAME_BRANCH_TOLERANCE, FullSpaceResidual
from solvers.residuals import Context, ReachedShapeResidual


def _ctx(links: int = 1, n: int = 3) -> Context:
    t = Tentacle(n_segments=n, links_per_segment=links)
    env = Environment(gravity=(1.0, -9.81))
    q = np.radians([3.0, 5.0, -4.0, 2.0, 7.0, -1.0, 2.0, 4.0])[: n * links]
    d, t = desired_from_angles(q, t, env)
    return Context(
        tentacle=t, environment=env, desired=d, obstacles=(), max_field=0.02, stability_rank=2
    )


def _design_point(seed: int, n: int = 3, field: float = 0.3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    ang = rng.uniform(-np.pi, np.pi, n)
    return np.concatenate([np.stack([np.cos(ang), np.sin(ang)], 1).ravel(),
                           rng.normal(size=2 * n) * field])


@pytest.mark.parametrize("links", [1, 2])
def test_tracked_equilibria_are_the_inserted_ones_near_an_accepted_point(links: int) -> None:
    """A trial point's tracked equilibria (tangent + Newton, no insertion) are the shapes
    the full insertion of the trial design reaches, to the solver's tolerance."""
    ctx = _ctx(links)
    res = FullSpaceResidual(ctx)
    x = _design_point(4)
    ev = res.linearize(res.evaluate(x))
    assert ev.insertion is not None  # the first point is inserted
    step = np.random.default_rng(5).normal(size=12) * 3e-3
    tracked = res.evaluate(x + step, near=ev)
    assert tracked.insertion is None and not tracked.confirmed
    assert res.confirm(tracked) is tracked  # acceptance inserts nothing
    full = ReachedShapeResidual(ctx).evaluate(x + step)
    np.testing.assert_allclose(tracked.r, full.r, atol=1e-10)
    np.testing.assert_allclose(tracked.margins, full.margins, rtol=1e-9)
    verified, same = res.verify(tracked)
    assert same and verified.insertion is not None
    np.testing.assert_allclose(verified.r, full.r, atol=1e-12)


def test_a_step_too_long_for_the_tangent_is_followed_in_pieces() -> None:
    """Where one predictor-corrector step loses the equilibrium, the continuation in pieces
    follows it; the result is still the inserted equilibrium."""
    ctx = _ctx(1)
    res = FullSpaceResidual(ctx)
    x = _design_point(3)
    ev = res.linearize(res.evaluate(x))
    step = np.random.default_rng(5).normal(size=12) * 0.15
    one_piece = [res._follow_pieces(ev.states[k], ev.sensitivities[k], x, step, k, 1, ctx.forward)
                 for k in range(3)]
    tracked = res.evaluate(x + step, near=ev)
    assert all(eq is None for eq in one_piece), "the test needs steps one piece cannot follow"
    assert np.all(np.isfinite(tracked.r))
    full = ReachedShapeResidual(ctx).evaluate(x + step)
    np.testing.assert_allclose(tracked.r, full.r, atol=1e-9)


@pytest.mark.parametrize("continuation", [False, True])
def test_a_trial_that_cannot_be_followed_is_rejected_not_inserted(
    monkeypatch, continuation: bool
) -> None:
    import solvers.fullspace as fs

    monkeypatch.setattr(fs, "TRACK_CONTINUATION", continuation)
    ctx = _ctx(1)
    res = FullSpaceResidual(ctx)
    x = _design_point(4)
    ev = res.linearize(res.evaluate(x))
    before = res.full_insertions
    step = np.random.default_rng(5).normal(size=12) * 0.3  # far beyond the tangent's reach
    tracked = res.evaluate(x + step, near=ev)
    assert not np.all(np.isfinite(tracked.r))  # an infinite merit: the ratio test rejects it
    assert res.full_insertions == before
    assert res.rejected == 1


@pytest.mark.parametrize("links", [1, 2])
def test_full_space_jacobian_is_the_derivative_of_the_tracked_equilibria(links: int) -> None:
    """The condensed Jacobian (dq_k = -H_k^-1 G_k dx eliminated) against central
    differences of the tracked residual (every trial tracked from the same point)."""
    ctx = _ctx(links)
    res = FullSpaceResidual(ctx)
    x = _design_point(3, field=0.25)
    ev = res.linearize(res.evaluate(x))
    eps = 1e-6
    cols = []
    for e in np.eye(len(x)):
        plus = res.evaluate(x + eps * e, near=ev).r
        minus = res.evaluate(x - eps * e, near=ev).r
        cols.append((plus - minus) / (2 * eps))
    J = np.array(cols).T
    np.testing.assert_allclose(ev.J, J, rtol=1e-5, atol=1e-6 * np.abs(J).max())
    # and the clearance-free LMI's first entry moves as the tracked softest eigenvalue
    dm = np.array([(res.evaluate(x + eps * e, near=ev).margins
                    - res.evaluate(x - eps * e, near=ev).margins) / (2 * eps)
                   for e in np.eye(len(x))]).T
    lmi = np.array([A.reshape(M0.shape[0], M0.shape[0], -1)[0, 0]
                    for M0, A in zip(ev.M0, ev.A, strict=True)])
    np.testing.assert_allclose(lmi, dm, rtol=1e-5, atol=1e-6 * np.abs(dm).max())


def test_verification_tells_another_branch_apart() -> None:
    ctx = _ctx(1)
    res = FullSpaceResidual(ctx)
    x = _design_point(4)
    ev = res.linearize(res.evaluate(x))
    tracked = res.evaluate(x + 1e-3, near=ev)
    # the same design claimed at equilibria 10 tolerances away: not what is reached
    moved = replace(tracked, r=tracked.r + 10 * SAME_BRANCH_TOLERANCE / res.norm)
    _, same = res.verify(moved)
    assert not same


def _path_problem(n: int, seed: int) -> DesignProblem:
    rng = np.random.default_rng(seed)
    q = np.radians(rng.uniform(-9.0, 9.0, n))
    env = Environment()
    desired, t = desired_from_angles(q, Tentacle(n_segments=n), env)
    return DesignProblem(tentacle=t, environment=env, desired=desired)


@pytest.mark.parametrize("seed", [0, 1])
def test_a_full_space_design_claims_the_shapes_an_insertion_reaches(seed: int) -> None:
    """The design's shapes are those of an independent forward insertion of the inputs it
    returned, and so is every candidate's."""
    problem = _path_problem(5, seed)
    res = design(problem, DesignOptions(starts=2, full_space=True))
    again = simulate(problem.tentacle, problem.environment, res.magnetization, res.fields)
    for a, b in zip(res.shapes, again, strict=True):
        np.testing.assert_allclose(a.points, b.points, atol=1e-9)
        assert a.stable == b.stable and a.snap_through == b.snap_through
    for cand in res.candidates:
        shapes = simulate(problem.tentacle, problem.environment, cand.magnetization,
                          cand.fields)
        np.testing.assert_allclose(cand.shapes[-1].points, shapes[-1].points, atol=1e-9)


def test_where_the_insertion_lands_elsewhere_the_nested_method_continues(monkeypatch) -> None:
    """A branch check that fails hands the run to the nested method from the inserted
    states; what is returned is still what an insertion of it reaches."""
    import importlib

    import solvers.fullspace as fullspace

    design_module = importlib.import_module("solvers.design")
    real_verify = fullspace.FullSpaceResidual.verify
    real_run = design_module.run_scp
    calls = {"verify": 0}
    runs: list[tuple[str, np.ndarray]] = []

    def first_elsewhere(self, ev):
        inserted, same = real_verify(self, ev)
        calls["verify"] += 1
        return inserted, same and calls["verify"] > 1

    def spy(residual, x0, *args, **kwargs):
        runs.append((type(residual).__name__, np.array(x0)))
        return real_run(residual, x0, *args, **kwargs)

    monkeypatch.setattr(fullspace.FullSpaceResidual, "verify", first_elsewhere)
    monkeypatch.setattr(design_module, "run_scp", spy)
    problem = _path_problem(5, 0)
    res = design(problem, DesignOptions(starts=1, full_space=True))
    kinds = [kind for kind, _ in runs]
    first_full = kinds.index("FullSpaceResidual")
    # the run after the first full-space one is the nested continuation
    assert kinds[first_full + 1] == "ReachedShapeResidual"
    again = simulate(problem.tentacle, problem.environment, res.magnetization, res.fields)
    for a, b in zip(res.shapes, again, strict=True):
        np.testing.assert_allclose(a.points, b.points, atol=1e-9)


def _polished_starts(res) -> set[int]:
    """The request's starts (1..starts) that went through the reached-shape phase."""
    return {h.start for h in res.history
            if h.phase.startswith("reached_shape") and 1 <= h.start <= 4}


@pytest.mark.parametrize("seed", [0, 2])
def test_the_full_space_phase_polishes_every_start_and_the_nested_two(seed: int) -> None:
    """With reached_shape_starts left open, every one of the 4 starts is polished where the
    reached-shape phase runs in the full space (the better basin is often the 3rd or 4th by
    promise), 2 where it is nested; an explicit count is obeyed. Polishing more starts only
    adds candidates: the design is never worse by (admissibility, RMS) than with 2."""
    problem = _path_problem(5, seed)
    auto = design(problem, DesignOptions(starts=4, full_space=True))
    two = design(problem, DesignOptions(starts=4, full_space=True, reached_shape_starts=2))
    nested = design(problem, DesignOptions(starts=4, full_space=False))
    assert DesignOptions().reached_shape_starts is None
    assert len(_polished_starts(auto)) == 4
    assert len(_polished_starts(two)) == 2
    assert len(_polished_starts(nested)) == 2
    assert _polished_starts(two) < _polished_starts(auto)

    def key(res):
        return (sum(not (s.stable and not s.snap_through) for s in res.shapes),
                res.metrics.shape_rms)

    assert key(auto)[0] <= key(two)[0]
    if key(auto)[0] == key(two)[0]:
        assert key(auto)[1] <= key(two)[1] + 1e-12


def _rotated_field_step(ctx: Context, x: np.ndarray, k: int, angle: float) -> np.ndarray:
    """The design step that turns step k's field by ``angle`` [rad] and makes it 2.5 times
    as strong (scaled units): a long step along which the equilibrium turns far."""
    n = ctx.n
    c, s = np.cos(angle), np.sin(angle)
    x1 = x.copy()
    sl = slice(2 * n + 2 * k, 2 * n + 2 * k + 2)
    x1[sl] = 2.5 * np.array([[c, -s], [s, c]]) @ x[sl]
    return x1 - x


def _natural_continuation(ctx: Context, st, x: np.ndarray, dx: np.ndarray, k: int,
                          pieces: int = 4000) -> tuple[np.ndarray, float, float]:
    """An independent follower: step k's equilibrium from x to x + dx in many tiny pieces,
    each a descent from the last equilibrium (no tangent). Returns the end equilibrium's
    angles, the largest move of one piece [rad] and the fraction of the step it is at."""
    from solvers.chain import minimize

    theta, jump, where = st.equilibrium.theta, 0.0, 0.0
    for j in range(1, pieces + 1):
        mu, B = ctx.unpack(x + (j / pieces) * dx)
        eq = minimize(st.chain, theta, mu, B[k], ctx.forward.newton)
        move = float(np.max(np.abs(eq.theta - theta)))
        if move > jump:
            jump, where = move, j / pieces
        theta = eq.theta
    return theta, jump, where


def test_an_untrackable_step_is_followed_by_the_tangent_updated_continuation(
    monkeypatch,
) -> None:
    """A step whose stale-tangent pieces (the iterate's tangent, 8 pieces) lose the
    equilibrium: the Euler-Newton continuation reaches the equilibrium an independent
    fine descent continuation reaches, to 1e-9 rad, stable, with zero joint torques."""
    import solvers.fullspace as fs
    from solvers.chain import torque_scale

    monkeypatch.setattr(fs, "TRACK_CONTINUATION", True)
    ctx = _ctx(2)
    res = FullSpaceResidual(ctx)
    x = _design_point(4)
    ev = res.linearize(res.evaluate(x))
    k = ctx.n - 1
    st, dth = ev.states[k], ev.sensitivities[k]
    dx = _rotated_field_step(ctx, x, k, 1.2)
    assert res._follow_pieces(st, dth, x, dx, k, 8, ctx.forward) is None, \
        "the test needs a step the stale tangent cannot follow"
    eq, done = res._continue(st, dth, x, dx, k, ctx.forward)
    assert eq is not None and done == 1.0
    truth, jump, _ = _natural_continuation(ctx, st, x, dx, k)
    assert jump < 0.01  # the branch is continuous along the step
    assert float(np.max(np.abs(truth - st.equilibrium.theta))) > 0.5  # and it turns far
    np.testing.assert_allclose(eq.theta, truth, atol=1e-9, rtol=0)
    mu, B = ctx.unpack(x + dx)
    alpha, beta = st.chain.loads(mu, B[k])
    _, g, H = st.chain.evaluate(eq.theta, alpha, beta, None)
    torques = np.cumsum(g[::-1])
    assert float(np.max(np.abs(torques))) <= 1e-9 * torque_scale(st.chain, mu, B[k])
    margin, _ = st.chain.stability(H)
    assert margin > 0
    # and the whole trial is tracked (the merit is finite) with this step's equilibrium
    tracked = res.evaluate(x + dx, near=ev)
    assert np.all(np.isfinite(tracked.r))
    np.testing.assert_allclose(tracked.states[k].equilibrium.theta, truth, atol=1e-9, rtol=0)


def test_the_continuation_stops_at_a_fold_and_never_takes_another_branch(monkeypatch) -> None:
    """Unbudgeted (so that only the branch decides): where the branch folds (a fine descent
    continuation snaps by radians at one point of the step) the continuation stops short of
    that point and the trial is rejected; where a direct descent from the iterate's
    equilibrium lands on another branch, the continuation still reaches the connected one."""
    import solvers.fullspace as fs

    monkeypatch.setattr(fs, "TRACK_CONTINUATION", True)
    monkeypatch.setattr(fs, "TRACK_MAX_PIECES", 100_000)
    monkeypatch.setattr(fs, "TRACK_MIN_PIECE", 1e-4)
    from solvers.chain import minimize

    ctx = _ctx(2)
    res = FullSpaceResidual(ctx)
    x = _design_point(4)
    ev = res.linearize(res.evaluate(x))
    k = ctx.n - 1
    st, dth = ev.states[k], ev.sensitivities[k]
    dx = _rotated_field_step(ctx, x, k, 2.6)
    _, jump, fold = _natural_continuation(ctx, st, x, dx, k)
    assert jump > 1.0, "the test needs a step across a fold"
    eq, done = res._continue(st, dth, x, dx, k, ctx.forward)
    assert eq is None
    assert fold - 0.01 <= done <= fold
    assert not np.all(np.isfinite(res.evaluate(x + dx, near=ev).r))  # the trial is rejected
    dx = _rotated_field_step(ctx, x, k, 2.4)
    truth, jump, _ = _natural_continuation(ctx, st, x, dx, k)
    assert jump < 0.01
    mu, B = ctx.unpack(x + dx)
    direct = minimize(st.chain, st.equilibrium.theta, mu, B[k], ctx.forward.newton)
    assert direct.converged and float(np.max(np.abs(direct.theta - truth))) > 1.0
    eq, done = res._continue(st, dth, x, dx, k, ctx.forward)
    assert eq is not None and done == 1.0
    np.testing.assert_allclose(eq.theta, truth, atol=1e-9, rtol=0)
