"""The one SCP design pipeline in 3-D: residual models against finite differences and the
spatial chain's own torques and stability, the dim-generic subproblem, and whole designs."""

from __future__ import annotations

import numpy as np
import pytest

from solvers.model import Tentacle
from solvers.path import DesiredPath
from solvers.residuals import Context, TorqueResidual
from solvers.spatial import SpatialChain, SpatialEnvironment


def _desired(tentacle: Tentacle, env: SpatialEnvironment, phi: np.ndarray) -> DesiredPath:
    """The desired chain of joint rotations phi (N, 3): points from the spatial chain's own
    kinematics (the test's stand-in for the 3-D walk of a polyline)."""
    chain = SpatialChain.at_step(tentacle, env, tentacle.n_segments)
    _, pts = chain.kinematics(chain.orientations(phi))
    return DesiredPath(joint_angles=phi, points=pts)


def _ctx(n: int = 3, L: int = 1, seed: int = 0, rank: int = 2) -> Context:
    rng = np.random.default_rng(seed)
    t = Tentacle(n_segments=n, links_per_segment=L)
    env = SpatialEnvironment()
    phi = rng.uniform(-0.15, 0.15, (n * L, 3))
    return Context(tentacle=t, environment=env, desired=_desired(t, env, phi), obstacles=(),
                   max_field=0.02, stability_rank=rank)


def _x(ctx: Context, rng: np.random.Generator) -> np.ndarray:
    mu = rng.normal(size=(ctx.n, 3))
    mu /= np.linalg.norm(mu, axis=1, keepdims=True)
    B = rng.uniform(-0.7, 0.7, (ctx.n, 3))
    return np.concatenate([mu.ravel(), B.ravel()])


@pytest.mark.parametrize("L", [1, 2])
def test_torque_residual_is_the_spatial_chains_torques(L: int) -> None:
    """r = tau(R_desired, mu, B_k) / k for every step, stacked (tau from SpatialChain)."""
    ctx = _ctx(3, L)
    x = _x(ctx, np.random.default_rng(1))
    res = TorqueResidual(ctx)
    ev = res.evaluate(x)
    mu, B = ctx.unpack(x)
    want = []
    for k, chain in enumerate(ctx.chains):
        R = chain.orientations(ctx.desired.at_step(k + 1, L))
        want.append(chain.torques(R, mu, B[k]).ravel() / ctx.k_ref)
    np.testing.assert_allclose(ev.r, np.concatenate(want), rtol=1e-10, atol=1e-13)
    assert ctx.dim == 3 and ctx.p == 6 * ctx.n and len(ev.margins) == ctx.n


def test_torque_residual_jacobian_and_lmi_match_finite_differences() -> None:
    ctx = _ctx(3, 2, seed=3, rank=3)
    rng = np.random.default_rng(4)
    x = _x(ctx, rng)
    res = TorqueResidual(ctx)
    ev = res.linearize(res.evaluate(x))
    h = 1e-6
    J_fd = np.zeros_like(ev.J)
    for i in range(ctx.p):
        e = np.zeros(ctx.p)
        e[i] = h
        J_fd[:, i] = (res.evaluate(x + e).r - res.evaluate(x - e).r) / (2 * h)
    np.testing.assert_allclose(ev.J, J_fd, atol=1e-8 * np.abs(J_fd).max())
    # the LMI: V^T Hq(x) V with the modes V held fixed, differentiated numerically
    sp = res.spatial
    mu, B = ctx.unpack(x)
    for k in range(ctx.n):
        lam, V = sp.modes(k, mu, B, ctx.ranks()[k])
        np.testing.assert_allclose(ev.M0[k], np.diag(lam), atol=1e-12)
        A_fd = np.zeros_like(ev.A[k])
        for i in range(ctx.p):
            e = np.zeros(ctx.p)
            e[i] = h
            Hp = sp.joint_hessian(k, *ctx.unpack(x + e))
            Hm = sp.joint_hessian(k, *ctx.unpack(x - e))
            A_fd[:, i] = (V.T @ (Hp - Hm) @ V).ravel() / (2 * h)
        np.testing.assert_allclose(ev.A[k], A_fd, atol=1e-7 * max(np.abs(A_fd).max(), 1e-3))


def test_torque_phase_margin_is_the_chains_stability_at_an_equilibrium() -> None:
    """Where the desired shape is an equilibrium, the torque phase's margin (soft mode of
    (T^T H T, blockdiag K)) is the spatial chain's own stability margin there."""
    from solvers.spatial import equilibrium

    t = Tentacle(n_segments=3)
    env = SpatialEnvironment()
    rng = np.random.default_rng(5)
    mu = rng.normal(size=(3, 3))
    mu *= t.moment_magnitude / np.linalg.norm(mu, axis=1, keepdims=True)
    B = np.array([0.004, -0.006, 0.003])
    chain = SpatialChain.at_step(t, env, 3)
    eq = equilibrium(chain, np.zeros((3, 3)), mu, B)
    assert eq.converged and eq.positive_definite
    ctx = Context(tentacle=t, environment=env, desired=_desired(t, env, eq.phi), obstacles=(),
                  max_field=0.02, stability_rank=2)
    res = TorqueResidual(ctx)
    Bs = np.tile(B, (3, 1))
    ev = res.evaluate(ctx.pack(mu, Bs))
    assert np.max(np.abs(ev.r[ev.bounds[2]:])) < 1e-8  # the final step is balanced
    margin, _ = chain.stability(eq.R, eq.hessian)
    assert ev.margins[2] == pytest.approx(margin, rel=1e-6)


def _stable_design(ctx: Context, seed: int) -> np.ndarray:
    """A random scaled design whose insertion is stable at every step without snap-through."""
    from solvers.forward import insert

    rng = np.random.default_rng(seed)
    for _ in range(50):
        x = _x(ctx, rng)
        x[3 * ctx.n :] *= 0.5
        ins = insert(ctx.tentacle, ctx.environment, *ctx.unpack(x))
        if all(s.stable and not s.snap_through and s.converged and s.stability_margin > 0.1
               for s in ins.shapes):
            return x
    raise AssertionError("no stable design")  # pragma: no cover


@pytest.mark.parametrize("L", [1, 2])
def test_reached_residual_jacobian_and_lmi_match_finite_differences(L: int) -> None:
    """J = d(centres)/dx through the link-local sensitivities, and the LMI's total
    derivative (the shape's motion included), against central differences of full
    insertions."""
    from solvers.residuals import ReachedShapeResidual

    ctx = _ctx(3, L, seed=7, rank=3)
    x = _stable_design(ctx, 8)
    res = ReachedShapeResidual(ctx)
    ev = res.linearize(res.evaluate(x))
    h = 1e-6
    plus, minus = [], []
    for i in range(ctx.p):
        e = np.zeros(ctx.p)
        e[i] = h
        plus.append(res.evaluate(x + e))
        minus.append(res.evaluate(x - e))
    J_fd = np.stack([(p.r - m.r) / (2 * h) for p, m in zip(plus, minus, strict=True)], axis=1)
    np.testing.assert_allclose(ev.J, J_fd, atol=2e-5 * np.abs(J_fd).max())
    from solvers.residuals import _k_inv_half, spatial_soft_modes

    for k, st in enumerate(ev.states):
        chain = st.chain
        lam, V = spatial_soft_modes(chain.joint_hessian(st.equilibrium.R, st.equilibrium.hessian),
                                    _k_inv_half(chain.K), ctx.ranks()[k])
        np.testing.assert_allclose(np.diag(ev.M0[k]), lam, atol=1e-12)
        assert lam[0] == pytest.approx(st.margin, rel=1e-6)

        def proj(e: object, k: int = k, V: np.ndarray = V) -> np.ndarray:
            s = e.states[k]
            return V.T @ s.chain.joint_hessian(s.equilibrium.R, s.equilibrium.hessian) @ V

        A_fd = np.stack([(proj(p) - proj(m)).ravel() / (2 * h)
                         for p, m in zip(plus, minus, strict=True)], axis=1)
        np.testing.assert_allclose(ev.A[k], A_fd, atol=2e-5 * np.abs(A_fd).max())


def test_reached_predictor_corrector_agrees_with_the_full_insertion() -> None:
    from solvers.residuals import ReachedShapeResidual

    ctx = _ctx(3, 2, seed=9)
    x = _stable_design(ctx, 10)
    res = ReachedShapeResidual(ctx)
    ev = res.linearize(res.evaluate(x))
    dx = np.random.default_rng(11).normal(size=ctx.p) * 0.01
    pred = res.evaluate(x + dx, near=ev)
    full = res.evaluate(x + dx)
    assert not pred.confirmed and full.confirmed
    np.testing.assert_allclose(pred.r, full.r, atol=1e-8)
    np.testing.assert_allclose(pred.margins, full.margins, rtol=1e-6)
