"""The compiled kernels against their NumPy references and against dense linear algebra."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg as sla

from solvers import Environment, StiffnessRule, Tentacle
from solvers._kernels import joint_torque_norm, pencil_min, solve_tridiagonal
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
@pytest.mark.parametrize("max_newton", [2, 60])
def test_compiled_newton_equals_the_numpy_iteration(
    tentacle: Tentacle, step: int, seed: int, max_newton: int
):
    """Converged or cut short after two iterations, both report the same point and flags."""
    from solvers.chain import NewtonOptions

    rng = np.random.default_rng(seed)
    env = Environment(gravity=(1.0, -9.81))
    chain = Chain.at_step(tentacle, env, step)
    mu, B = _design(rng, tentacle, 0.01)
    theta0 = rng.normal(size=chain.n_links) * 0.2
    opts = NewtonOptions(max_newton=max_newton)
    fast = minimize(chain, theta0, mu, B, opts)
    slow = minimize(chain, theta0, mu, B, opts, compiled=False)
    assert fast.converged == slow.converged and fast.positive_definite == slow.positive_definite
    assert fast.iterations == slow.iterations
    assert fast.escaped_saddle == slow.escaped_saddle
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


def _random_case(seed: int):
    """A random tentacle, design and set of solver limits, tight enough that many steps do
    not converge (few Newton iterations, a small continuation budget)."""
    from solvers.chain import NewtonOptions
    from solvers.forward import ForwardOptions

    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 5))
    L = int(rng.choice([1, 1, 2, 3]))
    rule = StiffnessRule.CONSISTENT if rng.random() < 0.5 else StiffnessRule.PAPER
    t = Tentacle(n_segments=n, links_per_segment=L, stiffness_rule=rule)
    env = Environment(gravity=tuple(rng.normal(size=2) * 5.0))
    ang = rng.uniform(-math.pi, math.pi, n)
    mu = t.moment_magnitude * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    B = rng.normal(size=(n, 2)) * rng.choice([0.003, 0.01, 0.02])
    opts = ForwardOptions(
        newton=NewtonOptions(max_newton=int(rng.choice([3, 8, 60]))),
        max_continuation_steps=int(rng.choice([1, 5, 2000])),
    )
    return t, env, mu, B, opts


def test_compiled_and_reference_insertions_agree_on_random_cases_converged_or_not() -> None:
    """The compiled push-out, ramp and Newton against their NumPy reference (compiled=False)
    on random inputs, many of them cut short by the solver's limits: the same equilibria,
    the same converged and snap-through flags, the same work. A shape said to be converged
    is an equilibrium (its joint torques vanish, checked on the step's own model)."""
    from solvers.chain import StepModel, torque_scale
    from solvers.forward import insert

    flags = []
    for seed in range(40):
        t, env, mu, B, opts = _random_case(seed)
        fast = insert(t, env, mu, B, opts=opts)
        slow = insert(t, env, mu, B, opts=opts, compiled=False)
        assert fast.converged == slow.converged, seed
        assert [s.snap_through for s in fast.shapes] == [s.snap_through for s in slow.shapes]
        assert [s.stable for s in fast.shapes] == [s.stable for s in slow.shapes]
        assert fast.continuation_steps == slow.continuation_steps
        for a, b in zip(fast.shapes, slow.shapes, strict=True):
            np.testing.assert_allclose(a.joint_angles, b.joint_angles, rtol=0, atol=1e-8)
            if a.converged:
                sm = StepModel(t, env, a.step)
                tol = opts.newton.gradient_tol * torque_scale(sm, mu, B[a.step - 1])
                g = sm.gradient(a.joint_angles, mu, B[a.step - 1])
                assert np.max(np.abs(g)) <= 1e3 * tol, (seed, a.step)
        flags.extend(fast.converged)
    # the cases exercise both outcomes
    assert 0 < sum(flags) < len(flags)
    assert len(flags) - sum(flags) >= 10


@pytest.mark.parametrize("compiled", [None, False])
def test_an_insertion_out_of_budget_reports_its_remaining_steps_not_converged(compiled) -> None:
    """Once the continuation budget is spent every remaining step is relaxed once and said
    not converged, on the compiled path and on its NumPy reference alike."""
    from solvers.forward import ForwardOptions, insert

    t = Tentacle(n_segments=4)
    env = Environment()
    rng = np.random.default_rng(2)
    mu, _ = _design(rng, t, 0.0)
    B = rng.normal(size=(4, 2)) * 0.01
    full = insert(t, env, mu, B, compiled=compiled)
    assert full.success
    cut = insert(t, env, mu, B, opts=ForwardOptions(max_continuation_steps=1), compiled=compiled)
    # the budget (4 solves) is spent within the first steps
    assert cut.continuation_steps < full.continuation_steps
    assert not cut.shapes[-1].converged
    assert not cut.success


@pytest.mark.parametrize("compiled", [None, False])
def test_a_ramp_cut_by_its_budget_is_not_converged(compiled) -> None:
    """The fold ramp needs many corrector solves; with one allowed the ramp is relaxed at the
    final field and must say it did not converge (the NumPy reference said converged)."""
    from solvers.forward import ForwardOptions

    t = Tentacle(n_segments=1)
    env = Environment(gravity=(0.0, 0.0))
    chain = Chain.at_step(t, env, 1)
    mu = axial_magnetization(t, env)
    B0 = 0.01 * np.array([math.sin(3.0), -math.cos(3.0)])
    B1 = 0.01 * np.array([math.sin(4.0), -math.cos(4.0)])
    eq = minimize(chain, np.zeros(1), mu, B0)
    done, _ = ramp_field(chain, eq, mu, B0, B1, compiled=compiled)
    assert done.converged
    cut, _ = ramp_field(chain, eq, mu, B0, B1, ForwardOptions(max_continuation_steps=1),
                        compiled=compiled)
    assert not cut.converged


def test_compiled_chain_layout_is_the_chains() -> None:
    """The push-out kernel builds partly emerged chains itself: they must be chain.Chain's."""
    from solvers._kernels import chain_layout
    from solvers.chain import mesh_of

    rng = np.random.default_rng(7)
    env = Environment(gravity=(1.0, -9.81))
    for t in (
        Tentacle(n_segments=3),
        Tentacle(n_segments=3, links_per_segment=2),
        Tentacle(n_segments=2, links_per_segment=5, stiffness_rule=StiffnessRule.CONSISTENT,
                 magnetic_distal=False),
    ):
        m = mesh_of(t)
        total = t.n_segments * t.segment_length
        lengths = [*rng.uniform(0.02 * t.link_length, total, 20), t.link_length, total,
                   t.segment_length, t.segment_length + 1e-9 * t.link_length]
        for ell in lengths:
            ch = Chain(t, env, float(ell))
            frac, seg, k, bd, bo, lever, mass = chain_layout(
                float(ell), m.node, m.length, m.young, m.density, m.fraction, m.segment,
                t.area, t.second_moment, t.stiffness_rule is StiffnessRule.CONSISTENT,
            )
            assert len(k) == ch.n_links
            np.testing.assert_array_equal(seg, ch.segment)
            for got, want in ((frac, ch.fraction), (k, ch.stiffness), (bd, ch._bend_diag),
                              (bo, ch._bend_off), (lever, ch.lever)):
                np.testing.assert_allclose(got, want, rtol=1e-13, atol=0)
            assert mass == pytest.approx(float(np.sum(ch.mass)), rel=1e-13)


def test_compiled_shape_summary_is_the_chains_kinematics_and_torques() -> None:
    from solvers._kernels import shape_summary

    rng = np.random.default_rng(5)
    t = Tentacle(n_segments=3, links_per_segment=3)
    env = Environment(gravity=(2.0, -9.81), insertion_direction=(0.6, -0.8))
    ch = Chain.at_step(t, env, 3)
    mu, B = _design(rng, t, 0.01)
    theta = rng.normal(size=ch.n_links)
    p, r = shape_summary(theta, ch.stiffness, ch.body_moments(mu), ch.lever, ch._g_along,
                         ch._g_across, float(B[0]), float(B[1]), ch.h, *map(float, ch.e_ins))
    np.testing.assert_allclose(p, ch.kinematics(theta)[1], rtol=0, atol=1e-15)
    assert r == pytest.approx(float(np.linalg.norm(ch.torques(theta, mu, B))), rel=1e-12)


def test_joint_torque_norm_is_the_largest_joint_torque_and_never_hides_a_nan() -> None:
    """The joint torques of a theta-gradient are its suffix sums (joint j carries every link
    distal of it); the norm is their largest magnitude, and a NaN anywhere is a NaN norm (as
    NumPy's max), so a NaN gradient can pass no torque test in either Newton kernel."""
    rng = np.random.default_rng(3)
    g = rng.normal(size=9)
    torques = np.cumsum(g[::-1])[::-1]
    assert joint_torque_norm(g) == pytest.approx(np.max(np.abs(torques)), rel=1e-15)
    g[0] = np.nan  # the base joint's only: every other torque is finite
    assert np.isnan(joint_torque_norm(g))
