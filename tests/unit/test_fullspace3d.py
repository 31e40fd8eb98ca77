"""The full-space reached-shape model on the 3-D chain (solvers/fullspace.py through
residuals.spatial_follow): tracked equilibria against independent insertions, the fallback
of a trial that cannot be tracked, and a 3-D full-space design whose claimed shapes an
independent insertion reproduces, also after a branch mismatch."""

from __future__ import annotations

import importlib

import numpy as np
import pytest

from solvers import DesignOptions, DesignProblem
from solvers.forward import insert
from solvers.fullspace import FullSpaceResidual
from solvers.model import Tentacle
from solvers.path import DesiredPath
from solvers.residuals import Context, ReachedShapeResidual
from solvers.spatial import SpatialChain, SpatialEnvironment


def _ctx(n: int = 3, L: int = 2, seed: int = 9) -> Context:
    rng = np.random.default_rng(seed)
    t = Tentacle(n_segments=n, links_per_segment=L)
    env = SpatialEnvironment()
    phi = rng.uniform(-0.15, 0.15, (n * L, 3))
    chain = SpatialChain.at_step(t, env, n)
    _, pts = chain.kinematics(chain.orientations(phi))
    return Context(tentacle=t, environment=env, desired=DesiredPath(joint_angles=phi, points=pts),
                   obstacles=(), max_field=0.02, stability_rank=2)


def _stable_design(ctx: Context, seed: int) -> np.ndarray:
    """A random scaled design whose insertion is stable at every step without snap-through."""
    rng = np.random.default_rng(seed)
    for _ in range(50):
        mu = rng.normal(size=(ctx.n, 3))
        mu /= np.linalg.norm(mu, axis=1, keepdims=True)
        x = np.concatenate([mu.ravel(), rng.uniform(-0.35, 0.35, 3 * ctx.n)])
        ins = insert(ctx.tentacle, ctx.environment, *ctx.unpack(x))
        if all(s.stable and not s.snap_through and s.converged and s.stability_margin > 0.1
               for s in ins.shapes):
            return x
    raise AssertionError("no stable design")  # pragma: no cover


def test_3d_tracked_equilibria_are_the_inserted_ones_near_an_accepted_point() -> None:
    """A 3-D trial's tracked equilibria (link-local tangent + Newton, no insertion) are the
    shapes an independent insertion of the trial design reaches; acceptance inserts nothing
    and the branch check agrees."""
    ctx = _ctx()
    res = FullSpaceResidual(ctx)
    x = _stable_design(ctx, 10)
    ev = res.linearize(res.evaluate(x))
    assert ev.insertion is not None  # the first point is inserted
    dx = np.random.default_rng(11).normal(size=ctx.p) * 0.01
    before = res.full_insertions
    tracked = res.evaluate(x + dx, near=ev)
    assert tracked.insertion is None and not tracked.confirmed
    assert res.full_insertions == before and res.confirm(tracked) is tracked
    again = insert(ctx.tentacle, ctx.environment, *ctx.unpack(x + dx)).shapes
    for st, shape in zip(tracked.states, again, strict=True):
        _, pts = st.chain.kinematics(st.equilibrium.R)
        np.testing.assert_allclose(pts, shape.points, atol=1e-10)
        assert st.margin == pytest.approx(shape.stability_margin, rel=1e-6)
    verified, same = res.verify(tracked)
    assert same and verified.insertion is not None


def test_3d_followed_in_pieces_is_the_inserted_equilibrium() -> None:
    """Followed in 4 pieces, a step reaches the same equilibrium as the insertion."""
    from solvers.residuals import spatial_follow

    ctx = _ctx()
    res = FullSpaceResidual(ctx)
    x = _stable_design(ctx, 10)
    ev = res.linearize(res.evaluate(x))
    dx = np.random.default_rng(12).normal(size=ctx.p) * 0.03
    again = insert(ctx.tentacle, ctx.environment, *ctx.unpack(x + dx)).shapes
    for k, st in enumerate(ev.states):
        eq = spatial_follow(ctx, st, ev.sensitivities[k], x, x + dx, k, 4)
        assert eq is not None
        _, pts = st.chain.kinematics(eq.R)
        np.testing.assert_allclose(pts, again[k].points, atol=1e-10)


def test_a_3d_trial_that_cannot_be_tracked_is_inserted() -> None:
    """Far beyond the tangent's reach the 3-D trial is evaluated by the insertion (exact),
    not rejected: its residual is the independent insertion's."""
    ctx = _ctx()
    res = FullSpaceResidual(ctx)
    x = _stable_design(ctx, 10)
    ev = res.linearize(res.evaluate(x))
    far = x + np.random.default_rng(5).normal(size=ctx.p) * 0.5
    out = res.evaluate(far, near=ev)
    assert res.rejected == 1 and out.insertion is not None
    np.testing.assert_allclose(out.r, ReachedShapeResidual(ctx).evaluate(far).r, atol=1e-12)


def _problem3d(n: int = 4, seed: int = 2) -> DesignProblem:
    """A smooth bent 3-D path: the final shape of a random stable design's insertion."""
    from solvers.path import desired_from_points

    t = Tentacle(n_segments=n)
    env = SpatialEnvironment()
    ctx = Context(tentacle=t, environment=env,
                  desired=DesiredPath(joint_angles=np.zeros((n, 3)),
                                      points=np.zeros((n + 1, 3))),
                  obstacles=(), max_field=0.02, stability_rank=2)
    x = _stable_design(ctx, seed)
    pts = insert(t, env, *ctx.unpack(x)).shapes[-1].points
    desired, t = desired_from_points(pts, t, env, n_segments=n)
    return DesignProblem(tentacle=t, environment=env, desired=desired)


def _assert_resimulated(res, problem: DesignProblem) -> None:
    again = insert(problem.tentacle, problem.environment, res.magnetization, res.fields).shapes
    for a, b in zip(again, res.shapes, strict=True):
        assert np.max(np.abs(a.points - b.points)) <= 1e-8
        assert a.stable == b.stable and a.snap_through == b.snap_through


def test_a_3d_full_space_design_claims_what_an_insertion_reaches(monkeypatch) -> None:
    """A 3-D design with the full-space phase runs it (FullSpaceResidual) and returns the
    shapes an independent 3-D insertion of its inputs reaches."""
    design_module = importlib.import_module("solvers.design")
    real_run = design_module.run_scp
    kinds: list[str] = []

    def spy(residual, *args, **kwargs):
        kinds.append(type(residual).__name__)
        return real_run(residual, *args, **kwargs)

    monkeypatch.setattr(design_module, "run_scp", spy)
    problem = _problem3d()
    res = design_module.design(problem, DesignOptions(starts=1, full_space=True))
    assert "FullSpaceResidual" in kinds
    _assert_resimulated(res, problem)


def test_a_3d_branch_mismatch_resumes_nested_from_the_last_verified_point(monkeypatch) -> None:
    """Where the branch check fails, the nested method continues from the last point whose
    insertion did reach the tracked equilibria (here: the run's start), and what is
    returned is still what an insertion of it reaches."""
    import solvers.fullspace as fullspace

    design_module = importlib.import_module("solvers.design")
    real_verify = fullspace.FullSpaceResidual.verify
    real_run = design_module.run_scp
    runs: list[tuple[str, np.ndarray]] = []

    def never_same(self, ev):
        inserted, _ = real_verify(self, ev)
        return inserted, False

    def spy(residual, x0, *args, **kwargs):
        runs.append((type(residual).__name__, np.array(x0), kwargs.get("initial")))
        return real_run(residual, x0, *args, **kwargs)

    monkeypatch.setattr(fullspace.FullSpaceResidual, "verify", never_same)
    monkeypatch.setattr(design_module, "run_scp", spy)
    problem = _problem3d()
    res = design_module.design(problem, DesignOptions(starts=1, full_space=True))
    kinds = [kind for kind, _, _ in runs]
    i = kinds.index("FullSpaceResidual")
    assert kinds[i + 1] == "ReachedShapeResidual"
    # no verified point: resumed from the full-space run's own start
    np.testing.assert_array_equal(runs[i + 1][1], runs[i][1])
    assert runs[i + 1][2] is runs[i][2]
    _assert_resimulated(res, problem)
