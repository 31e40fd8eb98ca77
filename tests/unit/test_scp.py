"""The SCP's residual models and their linearisations against finite differences."""

from __future__ import annotations

import numpy as np
import pytest

from solvers import Environment, StepModel, Tentacle, desired_from_angles, paper_residual
from solvers.scp import Context, ReachedShapeResidual, TorqueResidual


def _ctx(links: int = 1) -> Context:
    t = Tentacle(n_segments=3, links_per_segment=links)
    env = Environment(gravity=(1.0, -9.81))
    q = np.radians([3.0, 5.0, -4.0, 2.0, 7.0, -1.0])[: 3 * links]
    d, t = desired_from_angles(q, t, env)
    return Context(
        tentacle=t, environment=env, desired=d, obstacles=(), max_field=0.02, stability_rank=4
    )


def _fd_jacobian(f, x: np.ndarray, eps: float) -> np.ndarray:
    return np.array([(f(x + eps * e) - f(x - eps * e)) / (2 * eps) for e in np.eye(len(x))]).T


@pytest.mark.parametrize("links", [1, 2])
def test_torque_residual_is_the_papers_lambda_with_exact_jacobian(links: int) -> None:
    ctx = _ctx(links)
    res = TorqueResidual(ctx)
    x = np.random.default_rng(0).normal(size=12) * 0.5
    ev = res(x)
    mu, B = ctx.unpack(x)
    lam = paper_residual(ctx.tentacle, ctx.environment, ctx.desired, mu, B) / ctx.k_ref
    np.testing.assert_allclose(ev.r, lam, rtol=1e-12, atol=1e-14)
    J = _fd_jacobian(lambda y: res(y).r, x, 1e-6)
    np.testing.assert_allclose(ev.J, J, rtol=1e-6, atol=1e-8)
    for k in range(3):
        H = StepModel(ctx.tentacle, ctx.environment, k + 1).hessian(
            ctx.desired.at_step(k + 1, links), mu, B[k]
        )
        assert ev.lam_min[k] == pytest.approx(np.linalg.eigvalsh(H)[0] / ctx.k_ref, rel=1e-10)


def test_stability_lmi_data_is_the_derivative_of_the_reduced_hessian() -> None:
    ctx = _ctx(1)
    res = TorqueResidual(ctx)
    x = np.random.default_rng(1).normal(size=12) * 0.4
    ev = res(x)
    k = 2
    sm = StepModel(ctx.tentacle, ctx.environment, k + 1)
    q = ctx.desired.at_step(k + 1, 1)
    mu0, B0 = ctx.unpack(x)
    V = np.linalg.eigh(sm.hessian(q, mu0, B0[k]))[1]  # the soft modes, held fixed

    def reduced(y: np.ndarray) -> np.ndarray:
        mu, B = ctx.unpack(y)
        return (V.T @ sm.hessian(q, mu, B[k]) @ V / ctx.k_ref).ravel()

    A = _fd_jacobian(reduced, x, 1e-6)
    np.testing.assert_allclose(ev.A[k], A, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(ev.M0[k], reduced(x).reshape(3, 3), atol=1e-10)


def test_reached_shape_jacobian_matches_finite_differences_of_the_insertion() -> None:
    ctx = _ctx(1)
    res = ReachedShapeResidual(ctx)
    rng = np.random.default_rng(2)
    ang = rng.uniform(-np.pi, np.pi, 3)
    x = np.concatenate([np.stack([np.cos(ang), np.sin(ang)], 1).ravel(), rng.normal(size=6) * 0.2])
    ev = res(x)
    assert ev.shapes is not None and all(s.stable and not s.snap_through for s in ev.shapes)
    J = _fd_jacobian(lambda y: res(y).r, x, 1e-6)
    np.testing.assert_allclose(ev.J, J, rtol=1e-4, atol=1e-6 * np.abs(J).max())
