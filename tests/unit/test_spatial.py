"""The 3-D chain against finite differences, closed forms, the planar chain and invariants."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from solvers import Environment, ProblemError, StiffnessRule, Tentacle
from solvers.chain import Chain, congruence_T, minimize
from solvers.spatial import (
    BlockTridiagonal,
    SpatialChain,
    SpatialEnvironment,
    equilibrium,
    quaternions,
    so3_exp,
    so3_log,
)

RULES = [StiffnessRule.PAPER, StiffnessRule.CONSISTENT]


def _random_problem(rng: np.random.Generator, L: int, rule: StiffnessRule, step: int = 2):
    t = Tentacle(n_segments=3, links_per_segment=L, stiffness_rule=rule)
    env = SpatialEnvironment(gravity=tuple(rng.normal(size=3) * 6.0))
    ch = SpatialChain.at_step(t, env, step)
    phi = rng.normal(size=(ch.n_links, 3)) * 0.6
    mu = rng.normal(size=(3, 3)) * t.moment_magnitude
    B = rng.normal(size=3) * 0.005
    return ch, ch.orientations(phi), mu, B


def _energy_at(ch: SpatialChain, R: np.ndarray, mu, B, delta: np.ndarray) -> float:
    return ch.energy(R @ so3_exp(delta.reshape(-1, 3)), mu, B)


# ------------------------------------------------------------------------------ SO(3)
def test_exp_log_round_trip_including_small_and_near_pi_angles() -> None:
    rng = np.random.default_rng(0)
    axes = rng.normal(size=(40, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate(
        [[0.0, 1e-13, 1e-7, 1e-3, 0.099, 0.101, 1.0], np.pi - np.logspace(-9, -1, 7)]
    )
    for a in angles:
        phi = a * axes
        R = so3_exp(phi)
        assert np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-14)
        assert np.allclose(np.linalg.det(R), 1.0)
        assert np.abs(so3_log(R) - phi).max() < 1e-9 * max(a, 1e-3)
    # the quaternion rotates vectors as R does: v' = q v q*
    phi = axes[:5] * 2.0
    q = quaternions(so3_exp(phi))
    w, v = q[:, 0], q[:, 1:]
    x = np.array([0.3, -1.0, 0.5])
    rotated = (
        (w**2 - np.sum(v * v, 1))[:, None] * x
        + 2.0 * np.sum(v * x, 1)[:, None] * v
        + 2.0 * w[:, None] * np.cross(v, x)
    )
    assert np.allclose(rotated, so3_exp(phi) @ x, atol=1e-13)


def test_orientations_and_joint_rotations_are_inverse() -> None:
    rng = np.random.default_rng(1)
    ch = SpatialChain.at_step(Tentacle(n_segments=3, links_per_segment=2), SpatialEnvironment(), 3)
    phi = rng.normal(size=(ch.n_links, 3)) * 0.8
    R = ch.orientations(phi)
    assert np.allclose(R[0], so3_exp(phi[0]))
    assert np.allclose(R[2], so3_exp(phi[0]) @ so3_exp(phi[1]) @ so3_exp(phi[2]))
    assert np.abs(ch.joint_rotations(R) - phi).max() < 1e-13
    d, p = ch.kinematics(R)
    assert np.allclose(d, R @ np.array([0.0, -1.0, 0.0]))
    assert np.allclose(np.linalg.norm(np.diff(p, axis=0), axis=1), ch.h)
    assert np.allclose(ch.centres(R), 0.5 * (p[:-1] + p[1:]))
    mu = rng.normal(size=(3, 3))
    m = ch.world_moments(R, mu)
    assert np.allclose(m, ch.fraction[:, None] * np.einsum("jab,jb->ja", R, mu[ch.segment]))
    # the magnetic energy is -sum m_j . B (gravity off, springs subtracted)
    chg = SpatialChain.at_step(ch.tentacle, SpatialEnvironment(gravity=(0.0, 0.0, 0.0)), 3)
    B = np.array([0.01, -0.02, 0.005])
    springs = 0.5 * float(np.einsum("ja,jab,jb->", phi, chg.K, phi))
    assert chg.energy(R, mu, B) == pytest.approx(springs - float(np.sum(m @ B)), rel=1e-12)


# ------------------------------------------------------------------ finite differences
@pytest.mark.parametrize("compiled", [False, True])
@pytest.mark.parametrize("L", [1, 2])
@pytest.mark.parametrize("rule", RULES)
def test_gradient_and_hessian_match_finite_differences(
    L: int, rule: StiffnessRule, compiled: bool
) -> None:
    rng = np.random.default_rng(10 + L)
    ch, R, mu, B = _random_problem(rng, L, rule)
    U, g, H = ch.evaluate(R, mu, B, compiled=compiled)
    assert ch.energy(R, mu, B) == pytest.approx(U, rel=1e-14)
    n3 = 3 * ch.n_links
    I3 = np.eye(n3)
    e = 1e-5
    g_fd = np.array(
        [
            (_energy_at(ch, R, mu, B, e * I3[a]) - _energy_at(ch, R, mu, B, -e * I3[a])) / (2 * e)
            for a in range(n3)
        ]
    )
    assert np.abs(g_fd - g.ravel()).max() <= 1e-8 * np.abs(g).max()
    e = 1e-4
    Hfd = np.empty((n3, n3))
    for a in range(n3):
        for b in range(a, n3):
            pp = _energy_at(ch, R, mu, B, e * (I3[a] + I3[b]))
            pm = _energy_at(ch, R, mu, B, e * (I3[a] - I3[b]))
            mp = _energy_at(ch, R, mu, B, e * (I3[b] - I3[a]))
            mm = _energy_at(ch, R, mu, B, -e * (I3[a] + I3[b]))
            Hfd[a, b] = Hfd[b, a] = (pp - pm - mp + mm) / (4 * e * e)
    Hf = H.full()
    assert np.allclose(Hf, Hf.T)
    assert np.abs(Hfd - Hf).max() <= 1e-6 * np.abs(Hf).max()
    # block tridiagonal: links two apart do not interact
    for i in range(ch.n_links):
        for j in range(i + 2, ch.n_links):
            assert np.all(Hf[3 * i : 3 * i + 3, 3 * j : 3 * j + 3] == 0.0)


def test_compiled_kernel_equals_the_numpy_reference_at_all_angle_scales() -> None:
    rng = np.random.default_rng(5)
    t = Tentacle(n_segments=4, links_per_segment=2, stiffness_rule=StiffnessRule.CONSISTENT)
    ch = SpatialChain.at_step(t, SpatialEnvironment(gravity=(1.0, -9.81, 2.0)), 4)
    for scale in (0.0, 1e-9, 0.02, 0.099, 0.3, 1.5):  # both sides of the series switch
        phi = rng.normal(size=(ch.n_links, 3)) * scale
        R = ch.orientations(phi)
        mu = rng.normal(size=(4, 3)) * t.moment_magnitude
        B = rng.normal(size=3) * 0.005
        Ua, ga, Ha = ch.evaluate(R, mu, B, compiled=False)
        Ub, gb, Hb = ch.evaluate(R, mu, B, compiled=True)
        assert abs(Ua - Ub) <= 1e-14 * abs(Ua)
        assert np.abs(ga - gb).max() <= 1e-14 * np.abs(ga).max()
        assert np.abs(Ha.full() - Hb.full()).max() <= 1e-14 * np.abs(Ha.full()).max()


@pytest.mark.parametrize("L", [1, 2])
def test_joint_torques_are_the_energy_gradient_in_joint_coordinates(L: int) -> None:
    """tau_i = dU/d eps_i with eps_i rotating links i.. about link i's body frame."""
    rng = np.random.default_rng(20 + L)
    ch, R, mu, B = _random_problem(rng, L, StiffnessRule.CONSISTENT)
    tau = ch.torques(R, mu, B)

    def moved(i: int, eps: np.ndarray) -> np.ndarray:
        R2 = R.copy()
        M = R[i] @ so3_exp(eps) @ R[i].T
        R2[i:] = M @ R[i:]
        return R2

    e = 1e-6
    for i in range(ch.n_links):
        for a in range(3):
            v = e * np.eye(3)[a]
            fd = (ch.energy(moved(i, v), mu, B) - ch.energy(moved(i, -v), mu, B)) / (2 * e)
            assert fd == pytest.approx(tau[i, a], abs=1e-8 * np.abs(tau).max())


@pytest.mark.parametrize("L", [1, 2])
def test_design_jacobians_match_finite_differences(L: int) -> None:
    rng = np.random.default_rng(30 + L)
    ch, R, mu, B = _random_problem(rng, L, StiffnessRule.CONSISTENT)
    dg_dmu, dg_dB, dtau_dmu, dtau_dB = ch.design_jacobians(R, mu, B)
    n = ch.tentacle.n_segments

    def both(mu_, B_):
        g = ch.evaluate(R, mu_, B_)[1]
        return g, ch.joint_torques(R, g)

    em, eb = 1e-3 * ch.tentacle.moment_magnitude, 1e-5
    for s in range(n):
        for c in range(3):
            dm = np.zeros_like(mu)
            dm[s, c] = em
            gp, tp = both(mu + dm, B)
            gm, tm = both(mu - dm, B)
            assert np.allclose((gp - gm) / (2 * em), dg_dmu[:, :, s, c], rtol=1e-7, atol=1e-12)
            assert np.allclose((tp - tm) / (2 * em), dtau_dmu[:, :, s, c], rtol=1e-7, atol=1e-12)
    for c in range(3):
        db = eb * np.eye(3)[c]
        gp, tp = both(mu, B + db)
        gm, tm = both(mu, B - db)
        assert np.allclose((gp - gm) / (2 * eb), dg_dB[:, :, c], rtol=1e-7, atol=1e-10)
        assert np.allclose((tp - tm) / (2 * eb), dtau_dB[:, :, c], rtol=1e-7, atol=1e-10)
    # segments not outside at this step carry no torque
    assert np.all(dg_dmu[:, :, 2, :] == 0.0)
    # the Hessian's diagonal blocks (the stability LMI's design dependence); nothing else moves
    dD_dmu, dD_dB = ch.hessian_design_jacobians(R, mu, B)
    H0 = ch.evaluate(R, mu, B)[2]
    for s in range(n):
        for c in range(3):
            dm = np.zeros_like(mu)
            dm[s, c] = em
            Hp, Hm = ch.evaluate(R, mu + dm, B)[2], ch.evaluate(R, mu - dm, B)[2]
            fd = (Hp.diag - Hm.diag) / (2 * em)
            assert np.allclose(fd, dD_dmu[:, :, :, s, c], rtol=1e-7, atol=1e-12)
            assert np.array_equal(Hp.off, H0.off)
    for c in range(3):
        db = eb * np.eye(3)[c]
        Hp, Hm = ch.evaluate(R, mu, B + db)[2], ch.evaluate(R, mu, B - db)[2]
        assert np.allclose((Hp.diag - Hm.diag) / (2 * eb), dD_dB[:, :, :, c], rtol=1e-7, atol=1e-10)
        assert np.array_equal(Hp.off, H0.off)


# --------------------------------------------------------------------------- equilibria
@pytest.mark.parametrize("L", [1, 2])
def test_newton_reaches_a_stable_equilibrium_and_its_design_derivatives(L: int) -> None:
    rng = np.random.default_rng(40 + L)
    t = Tentacle(n_segments=4, links_per_segment=L, stiffness_rule=StiffnessRule.CONSISTENT)
    env = SpatialEnvironment(gravity=(0.0, -9.81, 3.0))
    ch = SpatialChain.at_step(t, env, 4)
    mu = rng.normal(size=(4, 3))
    mu *= t.moment_magnitude / np.linalg.norm(mu, axis=1, keepdims=True)
    B = np.array([0.004, -0.001, 0.003])
    eq = equilibrium(ch, np.zeros((ch.n_links, 3)), mu, B)
    assert eq.converged and eq.positive_definite
    tau = ch.torques(eq.R, mu, B)
    assert np.abs(tau).max() <= 1e-9 * ch.torque_scale(mu, B)
    assert np.abs(tau).max() == pytest.approx(eq.torque_norm, abs=1e-18)
    assert np.linalg.eigvalsh(eq.hessian.full())[0] > 0.0
    margin, lam = ch.stability(eq.R, eq.hessian)
    assert margin > 0.0 and lam > 0.0
    assert np.abs(eq.phi).max() > 0.1  # it did bend (and twist) out of the plane
    assert np.abs(eq.phi[:, 0]).max() > 1e-3 and np.abs(eq.phi[:, 2]).max() > 1e-3
    # total derivative of the equilibrium w.r.t. the field, against re-solved equilibria
    ddelta_dmu, ddelta_dB = ch.equilibrium_jacobians(eq.R, eq.hessian, mu, B)

    def moved(mu_, B_):
        return so3_log(np.swapaxes(eq.R, 1, 2) @ equilibrium(ch, eq.phi, mu_, B_).R)

    e = 1e-6
    for c in range(3):
        db = e * np.eye(3)[c]
        fd = (moved(mu, B + db) - moved(mu, B - db)) / (2 * e)
        assert np.abs(fd - ddelta_dB[:, :, c]).max() <= 1e-5 * np.abs(ddelta_dB).max()
    em = 1e-6 * t.moment_magnitude
    for s, c in ((0, 0), (1, 2), (3, 1)):
        dm = np.zeros_like(mu)
        dm[s, c] = em
        fd = (moved(mu + dm, B) - moved(mu - dm, B)) / (2 * em)
        assert np.abs(fd - ddelta_dmu[:, :, s, c]).max() <= 1e-5 * np.abs(ddelta_dmu).max()


def _single_link(**kw) -> tuple[Tentacle, SpatialChain]:
    t = Tentacle(n_segments=1, links_per_segment=1, **kw)
    return t, SpatialChain.at_step(t, SpatialEnvironment(gravity=(0.0, 0.0, 0.0)), 1)


def test_single_link_bends_by_the_closed_form_angle_in_any_perpendicular_field() -> None:
    """mu = C e_ins, B perpendicular to it: k theta = C |B| cos theta, about e_ins x B."""
    t, ch = _single_link()
    e = np.array([0.0, -1.0, 0.0])
    C = t.moment_magnitude
    k = t.homogenised_young_modulus * t.second_moment / t.segment_length  # paper rule, L = 1
    assert ch.stiffness[0] == pytest.approx(k, rel=1e-14)
    mu = (C * e)[None, :]
    for alpha in (0.0, 0.7, 2.0):  # direction of B in the plane perpendicular to e_ins
        for Bn in (0.001, 0.004):
            n_hat = np.array([math.cos(alpha), 0.0, math.sin(alpha)])
            B = Bn * n_hat
            theta = brentq(lambda th, Bn=Bn: k * th - C * Bn * math.cos(th), 0.0, math.pi / 2)
            eq = equilibrium(ch, np.zeros((1, 3)), mu, B)
            assert eq.converged and eq.positive_definite
            axis = np.cross(e, n_hat)
            assert np.allclose(eq.phi[0], theta * axis, atol=1e-10)
            d = eq.R[0] @ e
            assert d @ n_hat == pytest.approx(math.sin(theta), abs=1e-10)


def test_pure_torsion_twists_by_the_closed_form_angle_with_the_torsion_spring() -> None:
    """mu perpendicular to the axis, B perpendicular to the axis at angle a from mu:
    k_t psi = C |B| sin(a - psi) with k_t = G J / l = k_b / (1 + nu)."""
    for nu in (0.5, 0.3):
        t, ch = _single_link(poisson_ratio=nu)
        C = t.moment_magnitude
        E, I, ell = t.homogenised_young_modulus, t.second_moment, t.segment_length
        k_t = (E / (2 * (1 + nu))) * (2 * I) / ell
        assert ch.torsion[0] == pytest.approx(k_t, rel=1e-14)
        mu = np.array([[C, 0.0, 0.0]])
        e = np.array([0.0, -1.0, 0.0])
        for a in (0.5, 1.2):
            Bn = 0.003
            # rotating x about e = -y by a: (cos a, 0, sin a)
            B = Bn * (so3_exp(a * e) @ np.array([1.0, 0.0, 0.0]))
            psi = brentq(lambda p, a=a, k=k_t, cb=C * Bn: k * p - cb * math.sin(a - p), 0.0, a)
            eq = equilibrium(ch, np.zeros((1, 3)), mu, B)
            assert eq.converged and eq.positive_definite
            assert np.allclose(eq.phi[0], psi * e, atol=1e-10)


# ------------------------------------------------------------------ the planar special case
@pytest.mark.parametrize("L", [1, 2])
@pytest.mark.parametrize("rule", RULES)
def test_restricted_to_the_plane_it_is_the_planar_chain(L: int, rule: StiffnessRule) -> None:
    rng = np.random.default_rng(50 + L)
    t = Tentacle(n_segments=4, links_per_segment=L, stiffness_rule=rule)
    env2 = Environment(gravity=(1.5, -9.81))
    env3 = SpatialEnvironment.from_planar(env2)
    outcomes = {"stays": 0, "twists away": 0}
    for step in (1, 3, 4, 4, 4):
        pc = Chain.at_step(t, env2, step)
        ch = SpatialChain.at_step(t, env3, step)
        N = ch.n_links
        assert N == pc.n_links == step * L
        mu2 = rng.normal(size=(4, 2)) * t.moment_magnitude
        B2 = rng.normal(size=2) * 0.003
        mu3, B3 = np.c_[mu2, np.zeros(4)], np.r_[B2, 0.0]
        # any planar configuration: energy, in-plane gradient, in-plane Hessian
        q = rng.normal(size=N) * 0.4
        phi = np.zeros((N, 3))
        phi[:, 2] = q
        R = ch.orientations(phi)
        theta = np.cumsum(q)
        alpha, beta = pc.loads(mu2, B2)
        U2, g2, H2 = pc.evaluate(theta, alpha, beta)
        U3, g3, H3 = ch.evaluate(R, mu3, B3)
        scale = abs(U2) + pc.k_ref
        assert abs(U3 - U2) <= 1e-13 * scale
        assert np.abs(g3[:, 2] - g2).max() <= 1e-13 * scale
        assert np.abs(g3[:, :2]).max() <= 1e-13 * scale  # no out-of-plane torque
        assert np.abs(H3.full()[2::3, 2::3] - H2.full()).max() <= 1e-12 * scale
        tau = ch.torques(R, mu3, B3)
        assert np.abs(tau[:, 2] - pc.torques(theta, mu2, B2)).max() <= 1e-13 * scale
        # the planar equilibrium is a 3-D equilibrium; where it is stable out of the plane
        # too the 3-D descent started near it (an in-plane perturbation) returns to it,
        # where it is not the descent leaves the plane to a lower, stable equilibrium
        eq2 = minimize(pc, np.zeros(N), mu2, B2)
        assert eq2.converged and eq2.positive_definite
        phi2 = np.zeros((N, 3))
        phi2[:, 2] = eq2.q
        R2 = ch.orientations(phi2)
        tau2 = ch.torques(R2, mu3, B3)
        assert np.abs(tau2).max() <= 1e-9 * ch.torque_scale(mu3, B3)
        Hq = ch.joint_hessian(R2, ch.evaluate(R2, mu3, B3)[2])
        Hq2 = congruence_T(eq2.hessian.full())
        # the joint Hessian's in-plane block is the planar q-Hessian, decoupled from the rest
        assert np.abs(Hq[2::3, 2::3] - Hq2).max() <= 1e-12 * np.abs(Hq2).max()
        ip = np.arange(2, 3 * N, 3)
        op = np.setdiff1d(np.arange(3 * N), ip)
        assert np.abs(Hq[np.ix_(ip, op)]).max() <= 1e-12 * np.abs(Hq2).max()
        lam_in = float(np.linalg.eigvalsh(Hq2)[0])
        lam_out = float(np.linalg.eigvalsh(Hq[np.ix_(op, op)])[0])
        assert pc.stability(eq2.hessian)[1] == pytest.approx(lam_in, rel=1e-8)
        phi2[:, 2] += 0.02 * rng.normal(size=N)
        eq3 = equilibrium(ch, phi2, mu3, B3)
        assert eq3.converged and eq3.positive_definite
        if lam_out > 0.0:
            outcomes["stays"] += 1
            assert np.abs(eq3.phi[:, 2] - eq2.q).max() <= 1e-9
            assert np.abs(eq3.phi[:, :2]).max() <= 1e-12
            assert eq3.energy == pytest.approx(eq2.energy, abs=1e-12 * scale)
            assert ch.stability(eq3.R, eq3.hessian)[1] == pytest.approx(min(lam_in, lam_out))
        else:
            outcomes["twists away"] += 1
            assert eq3.energy < eq2.energy
            assert np.abs(eq3.phi[:, :2]).max() > 1e-3
        # from straight, under fields weak enough for one in-plane equilibrium branch: the
        # same equilibrium wherever the planar one is stable in 3-D
        weak = minimize(pc, np.zeros(N), mu2, 0.3 * B2)
        weak3 = equilibrium(ch, np.zeros((N, 3)), mu3, 0.3 * B3)
        assert weak.converged and weak3.converged
        if _out_of_plane_min_eig(ch, weak.q, mu3, 0.3 * B3) > 0.0:
            outcomes["stays"] += 1
            assert np.abs(weak3.phi[:, 2] - weak.q).max() <= 1e-9
            assert np.abs(weak3.phi[:, :2]).max() <= 1e-12
        else:
            assert weak3.energy < weak.energy
    assert outcomes["stays"] >= 2


def _out_of_plane_min_eig(ch: SpatialChain, q: np.ndarray, mu3, B3) -> float:
    N = ch.n_links
    phi = np.zeros((N, 3))
    phi[:, 2] = q
    R = ch.orientations(phi)
    Hq = ch.joint_hessian(R, ch.evaluate(R, mu3, B3)[2])
    op = np.setdiff1d(np.arange(3 * N), np.arange(2, 3 * N, 3))
    return float(np.linalg.eigvalsh(Hq[np.ix_(op, op)])[0])


# -------------------------------------------------------------------------- invariance
@pytest.mark.parametrize("L", [1, 2])
def test_frame_objectivity_under_rotation_about_the_insertion_axis(L: int) -> None:
    """Rotating B, g and every mu_s about e_ins by Q maps the solution to Q R Q^T."""
    rng = np.random.default_rng(60 + L)
    t = Tentacle(n_segments=3, links_per_segment=L, stiffness_rule=StiffnessRule.CONSISTENT)
    g = np.array([2.0, -9.81, 1.0])
    e = np.array([0.0, -1.0, 0.0])
    Q = so3_exp(0.9 * e)
    ch = SpatialChain.at_step(t, SpatialEnvironment(gravity=tuple(g)), 3)
    chq = SpatialChain.at_step(t, SpatialEnvironment(gravity=tuple(Q @ g)), 3)
    mu = rng.normal(size=(3, 3)) * t.moment_magnitude
    B = np.array([0.003, 0.001, -0.002])
    muq, Bq = mu @ Q.T, Q @ B
    R = ch.orientations(rng.normal(size=(ch.n_links, 3)) * 0.5)
    Rq = Q @ R @ Q.T
    U, gr, H = ch.evaluate(R, mu, B)
    Uq, grq, Hq = chq.evaluate(Rq, muq, Bq)
    assert Uq == pytest.approx(U, rel=1e-12)
    assert np.allclose(grq, gr @ Q.T, rtol=0, atol=1e-12 * np.abs(gr).max())
    Qb = np.kron(np.eye(ch.n_links), Q)
    assert np.allclose(Hq.full(), Qb @ H.full() @ Qb.T, rtol=0, atol=1e-11 * np.abs(H.full()).max())
    eq = equilibrium(ch, np.zeros((ch.n_links, 3)), mu, B)
    eqq = equilibrium(chq, np.zeros((ch.n_links, 3)), muq, Bq)
    assert eq.converged and eqq.converged
    assert np.abs(eqq.R - Q @ eq.R @ Q.T).max() <= 1e-9
    assert np.allclose(eqq.phi, eq.phi @ Q.T, atol=1e-9)
    assert chq.stability(eqq.R, eqq.hessian)[1] == pytest.approx(
        ch.stability(eq.R, eq.hessian)[1], rel=1e-8
    )
    # a rotation about another axis is no symmetry: the torsion axis is the body's e_ins
    P = so3_exp(0.9 * np.array([1.0, 0.0, 0.0]))
    R_bad = P @ R @ P.T
    chp = SpatialChain.at_step(t, SpatialEnvironment(gravity=tuple(P @ g)), 3)
    assert abs(chp.evaluate(R_bad, mu @ P.T, P @ B)[0] - U) > 1e-6 * abs(U)


# ------------------------------------------------------------------------------ inputs
def test_bad_inputs_raise_problem_errors_saying_where() -> None:
    t = Tentacle(n_segments=2)
    ch = SpatialChain.at_step(t, SpatialEnvironment(), 2)
    with pytest.raises(ProblemError) as err:
        equilibrium(ch, np.zeros((2, 3)), np.zeros((2, 2)), np.zeros(3))
    assert err.value.location == ("magnetization",)
    with pytest.raises(ProblemError) as err:
        equilibrium(ch, np.zeros((2, 3)), np.zeros((2, 3)), np.array([0.0, np.nan, 0.0]))
    assert err.value.location == ("fields",)
    with pytest.raises(ProblemError) as err:
        ch.orientations(np.zeros((3, 3)))
    assert err.value.location == ("joint_rotations_rad",)
    with pytest.raises(ProblemError) as err:
        SpatialChain.at_step(Tentacle(poisson_ratio=0.7), SpatialEnvironment(), 1)
    assert err.value.location == ("tentacle", "poisson_ratio")
    with pytest.raises(ProblemError):
        SpatialEnvironment(gravity=(0.0, -9.81))  # type: ignore[arg-type]
    with pytest.raises(ProblemError):
        SpatialEnvironment(insertion_direction=(0.0, -2.0, 0.0))
    with pytest.raises(ProblemError):
        SpatialChain.at_step(t, SpatialEnvironment(), 3)
    with pytest.raises(ProblemError):
        SpatialChain(t, Environment(), 0.01)  # type: ignore[arg-type]


def test_partly_emerged_chain_uses_the_planar_per_link_data() -> None:
    """A length between steps (the push-out): the last link is partly out, as in the plane."""
    rng = np.random.default_rng(70)
    t = Tentacle(n_segments=3, links_per_segment=2, stiffness_rule=StiffnessRule.CONSISTENT)
    env2 = Environment(gravity=(0.5, -9.81))
    length = 1.7 * t.segment_length
    pc = Chain(t, env2, length)
    ch = SpatialChain(t, SpatialEnvironment.from_planar(env2), length)
    assert ch.n_links == pc.n_links == 4
    assert ch.h.sum() == pytest.approx(length, rel=1e-14)
    assert np.allclose(ch.torsion, ch.stiffness / 1.5)
    q = rng.normal(size=4) * 0.3
    phi = np.zeros((4, 3))
    phi[:, 2] = q
    mu2 = rng.normal(size=(3, 2)) * t.moment_magnitude
    B2 = np.array([0.002, 0.001])
    alpha, beta = pc.loads(mu2, B2)
    U2, g2, _ = pc.evaluate(np.cumsum(q), alpha, beta)
    U3, g3, _ = ch.evaluate(ch.orientations(phi), np.c_[mu2, np.zeros(3)], np.r_[B2, 0.0])
    assert abs(U3 - U2) <= 1e-13 * (abs(U2) + pc.k_ref)
    assert np.abs(g3[:, 2] - g2).max() <= 1e-13 * (abs(U2) + pc.k_ref)


def test_block_tridiagonal_solve_is_the_dense_solve_and_refuses_indefinite_matrices() -> None:
    rng = np.random.default_rng(80)
    for N in (1, 2, 5, 16):
        D = rng.normal(size=(N, 3, 3))
        D = D @ np.swapaxes(D, 1, 2) + 8.0 * np.eye(3)
        H = BlockTridiagonal(D, rng.normal(size=(max(N - 1, 0), 3, 3)))
        assert np.linalg.eigvalsh(H.full())[0] > 0.0
        rhs = rng.normal(size=(N, 3))
        x = H.solve(rhs)
        assert x is not None
        assert np.allclose(H.full() @ x.ravel(), rhs.ravel(), rtol=0, atol=1e-12)
        xr = H.solve_reference(rhs)
        assert xr is not None and np.allclose(x, xr, rtol=0, atol=1e-13)
        bad = BlockTridiagonal(D - 20.0 * np.eye(3), H.off)
        assert np.linalg.eigvalsh(bad.full())[0] < 0.0
        assert bad.solve(rhs) is None and bad.solve_reference(rhs) is None


def test_compiled_newton_follows_the_numpy_iteration() -> None:
    """Same iterates (to round-off), including the escape from a saddle."""
    rng = np.random.default_rng(90)
    for L in (1, 2):
        t = Tentacle(n_segments=5, links_per_segment=L, stiffness_rule=StiffnessRule.CONSISTENT)
        ch = SpatialChain.at_step(t, SpatialEnvironment(gravity=(1.0, -9.81, 2.0)), 5)
        N = ch.n_links
        for _ in range(4):
            mu = rng.normal(size=(5, 3))
            mu *= t.moment_magnitude / np.linalg.norm(mu, axis=1, keepdims=True)
            B = rng.normal(size=3) * 0.003
            phi0 = rng.normal(size=(N, 3)) * 0.2
            a = equilibrium(ch, phi0, mu, B, compiled=False)
            b = equilibrium(ch, phi0, mu, B)
            assert a.converged and b.converged and a.iterations == b.iterations
            assert np.abs(a.phi - b.phi).max() <= 1e-10
            assert b.energy == pytest.approx(a.energy, rel=1e-12)
    # straight in a field opposing an axial moment: a saddle with zero gradient, whose
    # softest modes (bending about any axis across e_ins) are degenerate; both engines
    # leave it to a bent, stable shape, the same up to a rotation about e_ins
    t = Tentacle(n_segments=2, links_per_segment=2)
    ch = SpatialChain.at_step(t, SpatialEnvironment(gravity=(0.0, 0.0, 0.0)), 2)
    mu = np.tile([0.0, -t.moment_magnitude, 0.0], (2, 1))
    B = np.array([0.0, 0.01, 0.0])
    a = equilibrium(ch, np.zeros((4, 3)), mu, B, compiled=False)
    b = equilibrium(ch, np.zeros((4, 3)), mu, B)
    assert a.converged and b.converged and a.positive_definite and b.positive_definite
    assert np.abs(a.phi).max() > 0.1
    assert b.energy == pytest.approx(a.energy, rel=1e-10)
    assert np.allclose(np.linalg.norm(a.phi, axis=1), np.linalg.norm(b.phi, axis=1), atol=1e-9)
    assert np.allclose(a.phi[:, 1], b.phi[:, 1], atol=1e-9)  # the torsion component


@pytest.mark.parametrize("L", [1, 2])
def test_stability_by_inertia_counting_equals_the_dense_eigenvalues(L: int) -> None:
    rng = np.random.default_rng(100 + L)
    t = Tentacle(n_segments=4, links_per_segment=L, stiffness_rule=StiffnessRule.CONSISTENT)
    ch = SpatialChain.at_step(t, SpatialEnvironment(gravity=(1.0, -9.81, 2.0)), 4)
    N = ch.n_links
    for _ in range(3):  # arbitrary (mostly indefinite) configurations and equilibria
        R = ch.orientations(rng.normal(size=(N, 3)) * 0.4)
        mu = rng.normal(size=(4, 3)) * t.moment_magnitude
        B = rng.normal(size=3) * 0.004
        H = ch.evaluate(R, mu, B)[2]
        assert ch.stability(R, H) == pytest.approx(ch.stability_dense(R, H), rel=1e-10)
        eq = equilibrium(ch, np.zeros((N, 3)), mu, B)
        assert eq.converged
        fast, dense = ch.stability(eq.R, eq.hessian), ch.stability_dense(eq.R, eq.hessian)
        assert fast == pytest.approx(dense, rel=1e-10)
        assert fast[0] > 0.0 and fast[1] > 0.0
    # the unloaded straight chain: the joint Hessian is the springs themselves
    free = SpatialChain.at_step(t, SpatialEnvironment(gravity=(0.0, 0.0, 0.0)), 4)
    R0 = free.orientations(np.zeros((N, 3)))
    H0 = free.evaluate(R0, np.zeros((4, 3)), np.zeros(3))[2]
    margin, lam = free.stability(R0, H0)
    assert margin == pytest.approx(1.0, rel=1e-12)
    assert lam == pytest.approx(float(free.torsion.min()), rel=1e-12)


@pytest.mark.parametrize("L", [1, 2])
def test_compiled_projected_hessian_and_its_shape_derivative(L: int) -> None:
    """The joint-coordinate Hessian on modes V is V^T T^T H T V with the dense transport and
    the NumPy reference Hessian; its compiled shape derivative (one coordinate at a time)
    contracted with a direction is the directional central difference of that dense form."""
    rng = np.random.default_rng(40 + L)
    ch, R, mu, B = _random_problem(rng, L, StiffnessRule.CONSISTENT, step=3)
    N = ch.n_links
    V = rng.normal(size=(3 * N, 4))

    def dense(Rx: np.ndarray) -> np.ndarray:
        T = ch.transport(Rx)
        _, _, H = ch.evaluate(Rx, mu, B, compiled=False)
        return V.T @ T.T @ H.full() @ T @ V

    P = dense(R)
    assert np.abs(ch.projected_hessian(R, mu, B, V) - P).max() <= 1e-12 * np.abs(P).max()
    dP = ch.projected_hessian_shape_derivative(R, mu, B, V)
    assert dP.shape == (16, 3 * N)
    for _ in range(3):
        dd = rng.normal(size=(N, 3))
        h = 1e-5
        fd = (dense(R @ so3_exp(h * dd)) - dense(R @ so3_exp(-h * dd))) / (2 * h)
        scale = np.abs(fd).max()
        assert scale > 0
        assert np.abs(dP @ dd.ravel() - fd.ravel()).max() <= 1e-6 * scale


def test_compiled_quaternions_equal_the_numpy_reference_bit_for_bit() -> None:
    """Every branch of Shepperd's method (w, x, y or z largest), near 0 and near pi, any
    batch shape: the compiled quaternions are the reference's exactly, and they are the
    rotations (R e = q e q*)."""
    rng = np.random.default_rng(11)
    axes = rng.normal(size=(400, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([rng.uniform(0, math.pi, 300), [0.0, 1e-12, math.pi] * 33,
                             [math.pi - 1e-9]])
    R = so3_exp(axes * angles[:, None]).reshape(20, 20, 3, 3)
    R[0, 0] = np.diag([1.0, -1.0, -1.0])  # exactly pi about x: the x branch
    R[0, 1] = np.diag([-1.0, -1.0, 1.0])  # exactly pi about z
    q = quaternions(R)
    assert q.shape == (20, 20, 4)
    assert np.array_equal(q, quaternions(R, compiled=False))
    w, v = q[..., :1], q[..., 1:]
    e = rng.normal(size=3)
    rotated = (w * w - np.sum(v * v, -1, keepdims=True)) * e + 2 * v * (v @ e)[..., None] \
        + 2 * w * np.cross(v, e)
    assert np.abs(rotated - R @ e).max() <= 1e-14 * np.linalg.norm(e) * 10


@pytest.mark.parametrize("rule", RULES)
def test_k_inv_half_is_the_inverse_square_root_of_every_spring_block(rule) -> None:
    """K_j^-1/2 K_j K_j^-1/2 = I and K_j^-1/2 symmetric (poisson_ratio makes the torsion
    spring differ from the bending one, so the blocks are not multiples of I); computed
    once per chain and read-only, so no caller can alter the cached blocks."""
    ch, _, _, _ = _random_problem(np.random.default_rng(7), 2, rule)
    S = ch.k_inv_half
    eye = np.broadcast_to(np.eye(3), S.shape)
    assert np.allclose(S @ ch.K @ S, eye, rtol=0.0, atol=1e-12)
    assert np.allclose(S, np.swapaxes(S, 1, 2), rtol=0.0, atol=1e-12 * np.abs(S).max())
    assert not np.allclose(ch.K[0], ch.K[0, 0, 0] * np.eye(3))
    assert ch.k_inv_half is S and not S.flags.writeable
