"""The compiled kernels against their NumPy references and against dense linear algebra."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg as sla

from solvers import Environment, StiffnessRule, Tentacle
from solvers._kernels import pencil_min, solve_tridiagonal
from solvers.chain import Chain, minimize
from solvers.forward import ramp_field
from solvers.model import axial_magnetization


def _design(rng: np.random.Generator, t: Tentacle, field: float):
    ang = rng.uniform(-math.pi, math.pi, t.n_segments)
    mu = t.moment_magnitude * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    return mu, rng.normal(size=2) * field


@pytest.mark.parametrize(
    ("tentacle", "step"),
    [
        (Tentacle(n_segments=4), 4),
        (Tentacle(n_segments=3, links_per_segment=4, stiffness_rule=StiffnessRule.CONSISTENT), 3),
        (Tentacle(n_segments=2, links_per_segment=16, stiffness_rule=StiffnessRule.CONSISTENT), 2),
    ],
)
@pytest.mark.parametrize("seed", range(4))
def test_compiled_newton_equals_the_numpy_iteration(tentacle: Tentacle, step: int, seed: int):
    rng = np.random.default_rng(seed)
    env = Environment(gravity=(1.0, -9.81))
    chain = Chain.at_step(tentacle, env, step)
    mu, B = _design(rng, tentacle, 0.01)
    theta0 = rng.normal(size=chain.n_links) * 0.2
    fast = minimize(chain, theta0, mu, B)
    slow = minimize(chain, theta0, mu, B, compiled=False)
    assert fast.converged == slow.converged and fast.positive_definite == slow.positive_definite
    np.testing.assert_allclose(fast.theta, slow.theta, rtol=0, atol=1e-9)
    if fast.converged:
        # an equilibrium: the joint torques vanish to the solver's tolerance
        assert np.max(np.abs(chain.torques(fast.theta, mu, B))) < 1e-9 * chain.k_ref


def test_compiled_ramp_equals_the_numpy_ramp_through_a_fold() -> None:
    """One axial magnet rotated past its fold by a strong field: both ramps snap alike."""
    t = Tentacle(n_segments=1)
    env = Environment(gravity=(0.0, 0.0))
    chain = Chain.at_step(t, env, 1)
    mu = axial_magnetization(t, env)

    def B(alpha: float) -> np.ndarray:
        return 0.01 * np.array([math.sin(alpha), -math.cos(alpha)])

    eq_fast = eq_slow = minimize(chain, np.zeros(1), mu, B(3.0))
    for a in np.arange(3.0, 7.0, 0.25):
        eq_fast, snap_fast = ramp_field(chain, eq_fast, mu, B(a), B(a + 0.25))
        eq_slow, snap_slow = ramp_field(chain, eq_slow, mu, B(a), B(a + 0.25), compiled=False)
        assert snap_fast == snap_slow
        np.testing.assert_allclose(eq_fast.theta, eq_slow.theta, atol=1e-9)


def test_tridiagonal_solve_matches_dense_and_refuses_an_indefinite_matrix() -> None:
    rng = np.random.default_rng(3)
    N = 9
    d = rng.uniform(2.0, 3.0, N)
    e = rng.uniform(-0.9, 0.9, N - 1)
    H = np.diag(d) + np.diag(e, 1) + np.diag(e, -1)
    b = rng.normal(size=N)
    x = np.empty(N)
    assert solve_tridiagonal(d, e, b, x, np.empty(N), np.empty(N - 1))
    np.testing.assert_allclose(H @ x, b, atol=1e-12)
    d[4] = -1.0
    assert not solve_tridiagonal(d, e, b, x, np.empty(N), np.empty(N - 1))


@pytest.mark.parametrize("N", [1, 2, 7, 40, 200])
def test_pencil_eigenvalue_matches_scipys_generalised_eigensolver(N: int) -> None:
    rng = np.random.default_rng(N)
    a = rng.normal(size=N) * 0.5 + 1.0
    b = rng.normal(size=N - 1) * 0.5
    k = rng.uniform(0.5, 2.0, size=N)
    m = k.copy()
    m[:-1] += k[1:]
    c = -k[1:]  # the bending matrix D^T K D: positive definite
    A = np.diag(a) + np.diag(b, 1) + np.diag(b, -1)
    M = np.diag(m) + np.diag(c, 1) + np.diag(c, -1)
    ref = sla.eigh(A, M, eigvals_only=True)[0]
    assert pencil_min(a, b, m, c) == pytest.approx(ref, rel=1e-11, abs=1e-13)


def test_stability_margin_is_resolution_free_and_one_unloaded() -> None:
    env = Environment(gravity=(0.0, 0.0))
    for L in (1, 4, 32):
        t = Tentacle(n_segments=2, links_per_segment=L, stiffness_rule=StiffnessRule.CONSISTENT)
        chain = Chain.at_step(t, env, 2)
        eq = minimize(chain, np.zeros(chain.n_links), np.zeros((2, 2)), np.zeros(2))
        margin, lam = chain.stability(eq.hessian)
        assert margin == pytest.approx(1.0, rel=1e-12)
        # the joint-space eigenvalue of the unloaded chain is its softest spring
        assert lam == pytest.approx(np.linalg.eigvalsh(np.diag(chain.stiffness))[0], rel=1e-9)
