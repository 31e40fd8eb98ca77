"""The simultaneous (infeasible-start) full-space SCP: its linearisations against central
differences, exact designs, convergence to equilibria from an infeasible start, and the
stability margin it holds."""

from __future__ import annotations

import numpy as np
import pytest
from exact_designs import exact_torque_designs  # tests/unit/: scipy's exact designs

from solvers import DesignProblem, Environment, StepModel, Tentacle, desired_from_points
from solvers.scp import project
from solvers.simultaneous import SimultaneousOptions, SimultaneousProblem, simultaneous_design


def _smooth_problem(n: int, seed: int) -> DesignProblem:
    """A smooth planar path (a few degrees of turn per segment) on the default chain."""
    rng = np.random.default_rng(seed)
    t0 = Tentacle(n_segments=n, links_per_segment=2)
    env = Environment()
    length = n * t0.segment_length
    s = np.linspace(0.0, 1.01 * length, 50 * n + 1)
    kappa = sum(rng.normal() * np.sin(np.pi * (m + 1) * s / length + rng.uniform(0, np.pi))
                for m in range(3))
    kappa *= np.radians(8.0) / t0.segment_length / np.max(np.abs(kappa))
    theta = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * np.diff(s))])
    d = np.stack([np.sin(theta), -np.cos(theta)], 1)
    pts = np.concatenate([[[0.0, 0.0]],
                          np.cumsum(0.5 * (d[1:] + d[:-1]) * np.diff(s)[:, None], 0)])
    desired, t = desired_from_points(pts, t0, env, n_segments=n)
    return DesignProblem(tentacle=t, environment=env, desired=desired)


def _perturbed_point(sim: SimultaneousProblem, rng: np.random.Generator):
    """A generic infeasible point near the rival's start (moments on their circles)."""
    x0, th0 = sim.start()
    x = x0 + 0.2 * rng.normal(size=x0.shape)
    x[:2] = x0[:2]  # the gauge
    x = project(x, sim.n, sim.free_mu)
    return x, [t + 0.1 * rng.normal(size=t.shape) for t in th0]


def _tangent_direction(sim: SimultaneousProblem, x: np.ndarray, rng: np.random.Generator):
    """A random (dx, dtheta) whose moment parts are tangent to their circles (the gauge
    fixed), the directions the subproblem's tangential columns are exact along."""
    n = sim.n
    dx = rng.normal(size=x.shape)
    mu = x[: 2 * n].reshape(n, 2)
    for s in range(n):
        tau = np.array([-mu[s, 1], mu[s, 0]])
        dx[2 * s : 2 * s + 2] = (0.0 if s == 0 else rng.normal()) * tau
    dth = [rng.normal(size=N) for N in sim.sizes]
    return dx, dth


def _along(sim, x, th, dx, dth, t):
    """The point t along (dx, dtheta), its moments projected back onto their circles."""
    return (project(x + t * dx, sim.n, sim.free_mu),
            [a + t * b for a, b in zip(th, dth, strict=True)])


@pytest.fixture(scope="module")
def sim4():
    return SimultaneousProblem(_smooth_problem(4, 3))


def test_residual_and_equilibrium_rows_match_central_differences(sim4) -> None:
    sim = sim4
    rng = np.random.default_rng(0)
    x, th = _perturbed_point(sim, rng)
    pt = sim.evaluate(x, th)
    lin = sim.linearize(pt)
    dx, dth = _tangent_direction(sim, x, rng)
    eps = 1e-6
    plus = sim.evaluate(*_along(sim, x, th, dx, dth, eps))
    minus = sim.evaluate(*_along(sim, x, th, dx, dth, -eps))
    fd_r = (plus.r - minus.r) / (2 * eps)
    lin_r = np.concatenate([J @ d for J, d in zip(lin.J, dth, strict=True)])
    np.testing.assert_allclose(lin_r, fd_r, rtol=1e-6, atol=1e-9 * np.abs(fd_r).max())
    for k in range(sim.n):
        fd_g = (plus.g[k] - minus.g[k]) / (2 * eps)
        lin_g = lin.Gth[k] @ dth[k] + lin.Gx[k] @ dx
        np.testing.assert_allclose(lin_g, fd_g, rtol=1e-6, atol=1e-8 * np.abs(fd_g).max())


def test_lagrangian_curvature_matches_second_differences_along_the_circles(sim4) -> None:
    """d^T W d is the second derivative of sum_k lambda_k^T g_k along a curve whose moments
    move on their circles (the projection's own curvature included)."""
    sim = sim4
    rng = np.random.default_rng(1)
    x, th = _perturbed_point(sim, rng)
    pt = sim.evaluate(x, th)
    lin = sim.linearize(pt)
    assert lin.W_steps is not None and lin.lam is not None

    def lag(t: float, dx, dth) -> float:
        p = sim.evaluate(*_along(sim, x, th, dx, dth, t))
        return float(sum(lam @ g for lam, g in zip(lin.lam, p.g, strict=True)))

    for _ in range(3):
        dx, dth = _tangent_direction(sim, x, rng)
        # proj(mu + t a tau) turns by atan(t a): at t = 0 its second derivative is -a^2 u,
        # the arc's, which the circle term of W accounts for
        h = 1e-4
        fd = (lag(h, dx, dth) - 2 * lag(0.0, dx, dth) + lag(-h, dx, dth)) / h**2
        d = np.concatenate([dx, *dth])
        model = float(d @ sim.curvature(lin) @ d)
        assert model == pytest.approx(fd, rel=1e-4, abs=1e-7 * max(abs(fd), 1.0))


def test_stability_rows_match_the_softest_eigenvalues(sim4) -> None:
    """M0 + A d follows the two softest generalised eigenvalues of every step to first
    order (central differences of the true pencil's eigenvalues)."""
    sim = sim4
    rng = np.random.default_rng(2)
    x, th = _perturbed_point(sim, rng)
    pt = sim.evaluate(x, th)
    lin = sim.linearize(pt)
    dx, dth = _tangent_direction(sim, x, rng)
    eps = 1e-6

    def lowest(xx, tt, k):
        mu, B = sim.ctx.unpack(xx)
        chain = sim.chains[k]
        alpha, beta = chain.loads(mu, B[k])
        _, _, H = chain.evaluate(tt[k], alpha, beta)
        Kth = np.diag(chain._bend_diag) + np.diag(chain._bend_off, 1) + np.diag(
            chain._bend_off, -1)
        import scipy.linalg as sla

        return sla.eigh(H.full(), Kth, eigvals_only=True)[:2]

    for k in range(1, sim.n):  # steps with at least two links' modes
        lam0 = np.diag(lin.M0[k])
        np.testing.assert_allclose(lam0, lowest(x, th, k), rtol=1e-9, atol=1e-12)
        d = np.concatenate([dx, dth[k]])
        slope = lin.A[k] @ d
        fd = (lowest(*_along(sim, x, th, dx, dth, eps), k)
              - lowest(*_along(sim, x, th, dx, dth, -eps), k)) / (2 * eps)
        np.testing.assert_allclose([slope[0], slope[3]], fd, rtol=1e-5, atol=1e-7)
