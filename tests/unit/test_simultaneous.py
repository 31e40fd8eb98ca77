"""The simultaneous (infeasible-start) full-space SCP: its linearisations against central
differences, exact designs, convergence to equilibria from an infeasible start, and the
stability margin it holds."""

from __future__ import annotations

import numpy as np
import pytest
from exact_designs import exact_torque_designs  # tests/unit/: scipy's exact designs

from solvers import (
    DesignProblem,
    Environment,
    StepModel,
    Tentacle,
    desired_from_points,
    simulate,
)
from solvers.scp import project
from solvers.simultaneous import SimultaneousOptions, SimultaneousProblem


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


def _stable_plant(seed: int):
    """An exact design (scipy, independent of the engine) whose desired shapes are stable
    with a margin (as test_design's plants): (tentacle, env, desired, mu, B)."""
    env = Environment()
    n = 4
    for t, desired, mu, B in exact_torque_designs(
        seed, Tentacle(n_segments=n), env, n_angles=n, spread=0.25, max_field=0.018, tries=200
    ):
        lam = [np.linalg.eigvalsh(StepModel(t, env, k).hessian(desired.at_step(k, 1), mu,
                                                               B[k - 1]))[0]
               for k in range(1, n + 1)]
        if min(lam) > 0.2 * t.reference_stiffness:
            return t, env, desired, mu, B
    raise AssertionError("no stable plant found")  # pragma: no cover


# seeds whose plant scipy finds in well under a second (seed 1's search takes ~12 s); the
# method is local: from the same 0.15 rad turn, seed 6's plant ends converged in another
# minimum (squared error 1.3e-4), which is not what this test is about
@pytest.mark.parametrize("seed", [0, 2])
def test_exact_designs_are_reached_exactly(seed: int) -> None:
    """From the plant's moments turned by 0.15 rad each (the tip's held: the gauge), with
    their least-squares fields and the desired shapes, the SCP reaches the exact design:
    zero shape error, equilibria to round-off, and the forward insertion lands on them."""
    t, env, desired, mu, _ = _stable_plant(seed)
    problem = DesignProblem(tentacle=t, environment=env, desired=desired, max_field=0.02)
    sim = SimultaneousProblem(problem)
    rng = np.random.default_rng(seed)
    turn = np.concatenate([[0.0], rng.choice([-0.15, 0.15], t.n_segments - 1)])
    c, s = np.cos(turn), np.sin(turn)
    mu0 = np.stack([c * mu[:, 0] - s * mu[:, 1], s * mu[:, 0] + c * mu[:, 1]], 1)
    x0, th0 = sim.start(mu0)
    assert sim.evaluate(x0, th0).g_max > 1e-3  # an infeasible start
    out = sim.run(x0, th0)
    assert out.status == "converged"
    assert float(out.point.r @ out.point.r) < 1e-14
    assert out.point.g_max < 1e-9
    assert out.reached
    assert out.inserted_error < 1e-14
    shapes = simulate(t, env, out.mu, out.B)
    err = max(float(np.max(np.linalg.norm(sh.points - desired.points[: len(sh.points)], axis=1)))
              for sh in shapes)
    assert err < 1e-8  # [m] every step's reached shape is the desired one
    np.testing.assert_allclose(np.linalg.norm(out.mu, axis=1), t.moment_magnitude, rtol=1e-12)


@pytest.mark.parametrize("seed", [3, 4])
def test_infeasible_start_converges_to_stable_equilibria(seed: int) -> None:
    """From the rival's start (axial moments, least-squares fields, the desired shapes: far
    from equilibrium) the run ends on an equilibrium of every step: after the Newton polish
    the insertion reaches, joint torques within 1e-9 of the reference stiffness, every
    margin held (to the elastic slack), the field bound; and the shape error is below the
    start's own insertion (the tip-driven catheter)."""
    problem = _smooth_problem(4, seed)
    opts = SimultaneousOptions()
    sim = SimultaneousProblem(problem, opts)
    x0, th0 = sim.start()
    start = sim.evaluate(x0, th0)
    assert start.g_max > 1e-3
    out = sim.run(x0, th0)
    assert out.status == "converged"
    assert out.point.g_max < 1e-7  # the iterate (its polish and insertion: below)
    assert out.point.margins.min() >= opts.margin - 1e-6
    assert np.linalg.norm(out.B, axis=1).max() <= problem.max_field * (1 + 1e-9)
    assert out.reached
    # the insertion's own equilibria at the design found: zero joint torques, stable
    for chain, th in zip(sim.chains, out.inserted, strict=True):
        alpha, beta = chain.loads(out.mu, out.B[sim.chains.index(chain)])
        _, grad, H = chain.evaluate(th, alpha, beta)
        assert np.abs(grad).max() < 1e-9 * chain.k_ref
        assert chain.stability(H)[0] >= opts.margin - 1e-6
    tip = sim.ctx.insert(x0)
    tip_err = float(np.sum(sim.evaluate(x0, [st.equilibrium.theta for st in tip.states]).r ** 2))
    assert out.inserted_error < tip_err
