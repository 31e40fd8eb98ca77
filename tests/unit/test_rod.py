"""Tests of the continuum rod model (solvers/rod.py) against independent references.

References: finite differences of the energy; Euler-Bernoulli for a gravity-loaded
cantilever; scipy's solve_bvp on the strong form of the planar elastica (magnetic torque
density, distal weight, piecewise materials) for large deflections; the buckling load of a
cantilever whose field is anti-parallel to its magnetisation (lambda L^2 = pi^2 / 4); and the
rigid-link model (solvers/model.py), which must approach the rod as links shrink.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.integrate import solve_bvp
from scipy.optimize import brentq

from solvers._dipole import dipole_energy_direct
from solvers.chain import Chain, StepModel, congruence_T, minimize, suffix_sum
from solvers.errors import ProblemError
from solvers.forward import ForwardOptions
from solvers.model import Environment, Material, StiffnessRule, Tentacle
from solvers.result import Shape
from solvers.rod import (
    DEFAULT_ELEMENTS_PER_SEGMENT,
    points_at,
    rod_insertion,
    rod_simulate,
    rod_tentacle,
)

NO_GRAVITY = Environment(gravity=(0.0, 0.0))


class RodStepModel:
    """The rod at one outside length, in joint coordinates: a thin view of the chain model
    at rod resolution (the API these physics checks are written against)."""

    def __init__(
        self,
        tentacle: Tentacle,
        environment: Environment,
        length: float,
        *,
        elements_per_segment: int = DEFAULT_ELEMENTS_PER_SEGMENT,
        dipole_interaction: bool = False,
    ) -> None:
        self.tentacle = tentacle
        self.chain = Chain(
            rod_tentacle(tentacle, elements_per_segment),
            environment,
            length,
            dipole_interaction=dipole_interaction,
        )
        c = self.chain
        self.n_elements, self.h, self.fraction, self.segment = c.n_links, c.h, c.fraction, c.segment
        self.stiffness, self.length = c.stiffness, c.length

    @staticmethod
    def at_step(tentacle, environment, step, **kw) -> RodStepModel:
        return RodStepModel(tentacle, environment, step * tentacle.segment_length, **kw)

    def _eval(self, theta, mu, B):
        alpha, beta = self.chain.loads(mu, B)
        return self.chain.evaluate(theta, alpha, beta, self.chain.dipole(mu))

    def theta_energy(self, theta, mu, B):
        return self._eval(theta, mu, B)[0]

    def theta_gradient(self, theta, mu, B):
        return self._eval(theta, mu, B)[1]

    def theta_hessian(self, theta, mu, B):
        return self._eval(theta, mu, B)[2].full()

    def energy(self, q, mu, B):
        return self.theta_energy(np.cumsum(q), mu, B)

    def gradient(self, q, mu, B):
        return suffix_sum(self.theta_gradient(np.cumsum(q), mu, B))

    def hessian(self, q, mu, B):
        return congruence_T(self.theta_hessian(np.cumsum(q), mu, B))

    def gradient_and_hessian(self, q, mu, B):
        return self.gradient(q, mu, B), self.hessian(q, mu, B)

    def kinematics(self, theta):
        return self.chain.kinematics(theta)

    def body_moments(self, mu):
        return self.chain.body_moments(mu)

    def design_jacobians(self, q, mu, B):
        return self.chain.design_jacobians(np.cumsum(q), mu, B)

    def minimize(self, q0, mu, B):
        return minimize(self.chain, np.cumsum(q0), mu, B)

    def stability_margin(self, q, mu, B):
        return self.chain.stability(self._eval(np.cumsum(q), mu, B)[2])[0]

    def min_hessian_eigenvalue(self, q, mu, B):
        return self.chain.stability(self._eval(np.cumsum(q), mu, B)[2])[1]


def rod_points_at(shape: Shape, tentacle: Tentacle, s: np.ndarray) -> np.ndarray:
    return points_at(shape, tentacle.segment_length, s)


def moments(tentacle: Tentacle, angles_deg: list[float], env: Environment) -> np.ndarray:
    """mu_s of magnitude C at the given angles from the distal axis e_ins (body frame)."""
    a = np.radians(angles_deg)
    e = env.e_ins
    rot = np.stack([np.cos(a) * e[0] - np.sin(a) * e[1], np.sin(a) * e[0] + np.cos(a) * e[1]], -1)
    return tentacle.moment_magnitude * rot


def uniform_tentacle(n: int, young: float, density: float = 1200.0, **kw: object) -> Tentacle:
    """A tentacle of one material, magnetised over its whole length."""
    mat = Material(young_modulus=young, density=density)
    return Tentacle(n_segments=n, magnetic_length=0.014, plain=mat, magnetic=mat, **kw)


def shape_of(model: RodStepModel, theta: np.ndarray) -> Shape:
    _, p = model.kinematics(theta)
    return Shape(
        step=round(model.length / model.tentacle.segment_length),
        joint_angles=np.diff(theta, prepend=0.0),
        points=p,
        stable=True,
        min_hessian_eigenvalue=1.0,
        snap_through=False,
    )


# ----------------------------------------------------------------- independent reference
def elastica_bvp(tentacle: Tentacle, env: Environment, mu: np.ndarray, B: np.ndarray):
    """Planar elastica at full insertion by scipy.integrate.solve_bvp; returns points(s).

    Strong form in the arclength s from the insertion point (theta from e_ins, CCW):
        theta' = M / EI(s),   M' = -tau(s, theta) - W(s) (d(theta) x g),   x' = d(theta),
    with the magnetic torque density tau = (R(theta) m(s)) x B, m(s) = mu_s / l_mag on the
    magnetic parts, and W(s) the mass distal of s (the internal force of a rod under uniform
    gravity is exactly the weight beyond s, whatever the shape).
    BCs: theta(0) = 0, x(0) = 0 (clamp), M(L) = 0 (free tip). Each piece of constant
    material gets its own copy of the state on tau in [0, 1], glued by continuity of
    (theta, M, x): the standard transformation of an interface problem into a two-point BVP.
    """
    lm, dl = tentacle.magnetic_length, tentacle.segment_length
    pieces = []  # (length, EI, rho A, moment density (2,)) from the insertion point out
    for seg in range(tentacle.n_segments - 1, -1, -1):
        parts = [("mag", lm), ("plain", dl - lm)]  # distal first
        if not tentacle.magnetic_distal:
            parts.reverse()
        for kind, ln in reversed(parts):
            if ln <= 0:
                continue
            mat = tentacle.magnetic if kind == "mag" else tentacle.plain
            m = mu[seg] / lm if kind == "mag" else np.zeros(2)
            pieces.append(
                (ln, mat.young_modulus * tentacle.second_moment, mat.density * tentacle.area, m)
            )
    n = len(pieces)
    lens = np.array([p[0] for p in pieces])
    EI = np.array([p[1] for p in pieces])
    rA = np.array([p[2] for p in pieces])
    mden = np.array([p[3] for p in pieces])
    s0 = np.concatenate([[0.0], np.cumsum(lens)])
    w_end = np.concatenate([np.cumsum((rA * lens)[::-1])[::-1][1:], [0.0]])  # mass beyond piece
    e, g = env.e_ins, env.g

    def rhs(tau, Y):
        Y = Y.reshape(n, 4, -1)
        out = np.empty_like(Y)
        for p in range(n):
            th, M = Y[p, 0], Y[p, 1]
            c, s = np.cos(th), np.sin(th)
            d = np.stack([c * e[0] - s * e[1], s * e[0] + c * e[1]])
            mw = np.stack([c * mden[p, 0] - s * mden[p, 1], s * mden[p, 0] + c * mden[p, 1]])
            torque = mw[0] * B[1] - mw[1] * B[0]
            W = w_end[p] + rA[p] * lens[p] * (1.0 - tau)
            out[p, 0] = lens[p] * M / EI[p]
            out[p, 1] = lens[p] * (-torque - W * (d[0] * g[1] - d[1] * g[0]))
            out[p, 2] = lens[p] * d[0]
            out[p, 3] = lens[p] * d[1]
        return out.reshape(4 * n, -1)

    def bc(ya, yb):
        ya, yb = ya.reshape(n, 4), yb.reshape(n, 4)
        r = [ya[0, 0], ya[0, 2], ya[0, 3]]
        for p in range(n - 1):
            r.extend(yb[p] - ya[p + 1])
        r.append(yb[-1, 1])
        return np.array(r)

    tau = np.linspace(0.0, 1.0, 41)
    Y0 = np.zeros((n, 4, tau.size))
    for p in range(n):  # straight initial guess: nothing borrowed from the rod model
        Y0[p, 2] = (s0[p] + tau * lens[p]) * e[0]
        Y0[p, 3] = (s0[p] + tau * lens[p]) * e[1]
    sol = solve_bvp(rhs, bc, tau, Y0.reshape(4 * n, -1), tol=1e-10, bc_tol=1e-12, max_nodes=100_000)
    assert sol.status == 0, sol.message

    def points(s: np.ndarray) -> np.ndarray:
        out = np.zeros((len(s), 2))
        for i, si in enumerate(s):
            p = min(int(np.searchsorted(s0, si, side="right")) - 1, n - 1)
            out[i] = sol.sol((si - s0[p]) / lens[p]).reshape(n, 4)[p, 2:]
        return out

    return points


def rod_equilibrium_points(
    tentacle: Tentacle, env: Environment, mu: np.ndarray, B: np.ndarray, E: int, s: np.ndarray
) -> np.ndarray:
    model = RodStepModel.at_step(tentacle, env, tentacle.n_segments, elements_per_segment=E)
    eq = model.minimize(np.zeros(model.n_elements), mu, B)
    assert eq.converged
    return rod_points_at(shape_of(model, eq.theta), tentacle, s)


# ----------------------------------------------------------------- derivatives
@pytest.mark.parametrize("dipole", [False, True])
def test_gradient_and_hessian_match_finite_differences(dipole: bool) -> None:
    rng = np.random.default_rng(3)
    t = Tentacle(n_segments=3, magnetic_distal=False)
    env = Environment(gravity=(3.0, -9.81), insertion_direction=(0.6, -0.8))
    mu = t.moment_magnitude * rng.normal(size=(3, 2))
    B = np.array([0.01, -0.004])
    # a length ending inside an element: the partial element must be consistent too
    m = RodStepModel(
        t, env, 2.37 * t.segment_length, elements_per_segment=6, dipole_interaction=dipole
    )
    N = m.n_elements
    q = 0.3 * rng.normal(size=N)
    eps = 1e-6
    g, H = m.gradient_and_hessian(q, mu, B)
    I = np.eye(N)
    g_fd = np.array(
        [(m.energy(q + eps * e, mu, B) - m.energy(q - eps * e, mu, B)) / (2 * eps) for e in I]
    )
    H_fd = np.array(
        [(m.gradient(q + eps * e, mu, B) - m.gradient(q - eps * e, mu, B)) / (2 * eps) for e in I]
    )
    np.testing.assert_allclose(g, g_fd, rtol=0, atol=1e-8 * np.max(np.abs(g)))
    np.testing.assert_allclose(H, H_fd, rtol=0, atol=1e-8 * np.max(np.abs(H)))
    np.testing.assert_allclose(H, H.T, rtol=0, atol=1e-14 * np.max(np.abs(H)))
    np.testing.assert_allclose(m.hessian(q, mu, B), H, rtol=1e-12, atol=0)


def test_dipole_term_alone_matches_finite_differences_and_direct_sum() -> None:
    rng = np.random.default_rng(4)
    t = Tentacle(n_segments=3)
    mu = t.moment_magnitude * rng.normal(size=(3, 2))
    B = np.zeros(2)
    length = 2.5 * t.segment_length
    with_dd = RodStepModel(t, NO_GRAVITY, length, elements_per_segment=6, dipole_interaction=True)
    without = RodStepModel(t, NO_GRAVITY, length, elements_per_segment=6)
    N = with_dd.n_elements
    th = 0.4 * rng.normal(size=N)

    def U(x):
        return with_dd.theta_energy(x, mu, B) - without.theta_energy(x, mu, B)

    def G(x):
        return with_dd.theta_gradient(x, mu, B) - without.theta_gradient(x, mu, B)

    H = with_dd.theta_hessian(th, mu, B) - without.theta_hessian(th, mu, B)
    eps = 1e-5
    I = np.eye(N)
    g_fd = np.array([(U(th + eps * e) - U(th - eps * e)) / (2 * eps) for e in I])
    H_fd = np.array([(G(th + eps * e) - G(th - eps * e)) / (2 * eps) for e in I])
    assert np.max(np.abs(H)) > 0
    np.testing.assert_allclose(G(th), g_fd, rtol=0, atol=1e-7 * np.max(np.abs(g_fd)))
    np.testing.assert_allclose(H, H_fd, rtol=0, atol=1e-6 * np.max(np.abs(H_fd)))
    # the energy itself against a plain double loop over point dipoles of distinct segments
    d, p = with_dd.kinematics(th)
    b = with_dd.body_moments(mu)
    c, s = np.cos(th), np.sin(th)
    world = np.stack([c * b[:, 0] - s * b[:, 1], s * b[:, 0] + c * b[:, 1]], -1)
    centres = p[:-1] + 0.5 * with_dd.h[:, None] * d
    mag = with_dd.fraction > 0
    ref = dipole_energy_direct(centres[mag], world[mag], with_dd.segment[mag])
    assert abs(ref) > 0
    np.testing.assert_allclose(U(th), ref, rtol=1e-12)


def test_design_jacobians_match_finite_differences() -> None:
    rng = np.random.default_rng(5)
    t = Tentacle(n_segments=3)
    env = Environment()
    C = t.moment_magnitude
    mu = C * rng.normal(size=(3, 2))
    B = np.array([0.01, -0.004])
    m = RodStepModel.at_step(t, env, 3, elements_per_segment=6)
    q = 0.3 * rng.normal(size=m.n_elements)
    dr_dmu, dr_dB, dh_dmu, dh_dB = m.design_jacobians(q, mu, B)
    fd = np.zeros_like(dr_dmu)
    for s in range(3):
        for i in range(2):
            d = np.zeros_like(mu)
            d[s, i] = 1e-6 * C
            fd[:, s, i] = (m.gradient(q, mu + d, B) - m.gradient(q, mu - d, B)) / (2e-6 * C)
    fd_B = np.stack(
        [
            (m.gradient(q, mu, B + 1e-7 * e) - m.gradient(q, mu, B - 1e-7 * e)) / 2e-7
            for e in np.eye(2)
        ],
        1,
    )
    np.testing.assert_allclose(dr_dmu, fd, rtol=0, atol=1e-7 * np.max(np.abs(dr_dmu)))
    np.testing.assert_allclose(dr_dB, fd_B, rtol=0, atol=1e-7 * np.max(np.abs(dr_dB)))
    # the load curvature h_j is bilinear: its mu- and B-Jacobians rebuild it exactly
    h_from_mu = np.einsum("jsi,si->j", dh_dmu, mu)
    h_from_B = dh_dB @ B
    np.testing.assert_allclose(h_from_mu, h_from_B, rtol=1e-12)


# ----------------------------------------------------------------- physics
def test_gravity_cantilever_matches_euler_bernoulli() -> None:
    # stiff enough that w / L ~ 3e-3: the geometric nonlinearity is ~1e-5 relative
    t = uniform_tentacle(2, young=1e8, density=1000.0, segment_length=0.02)
    env = Environment(gravity=(-9.81, 0.0))  # perpendicular to e_ins = (0, -1)
    shapes = rod_simulate(t, env, np.zeros((2, 2)), np.zeros((2, 2)))
    L = 2 * t.segment_length
    q_load = 1000.0 * t.area * 9.81  # [N/m]
    EI = 1e8 * t.second_moment
    w = q_load * L**4 / (8 * EI)
    tip = shapes[-1].points[-1]
    assert tip[0] < 0  # it sags towards gravity
    np.testing.assert_allclose(-tip[0], w, rtol=2e-4)
    # and the whole deflection line w(s) = q s^2 (6 L^2 - 4 L s + s^2) / (24 EI)
    s = np.linspace(0, L, 21)
    w_s = q_load * s**2 * (6 * L**2 - 4 * L * s + s**2) / (24 * EI)
    np.testing.assert_allclose(-rod_points_at(shapes[-1], t, s)[:, 0], w_s, rtol=0, atol=2e-4 * w)
    # a step with half the tentacle out deflects by the half-length formula
    np.testing.assert_allclose(-shapes[0].points[-1][0], w / 16, rtol=5e-4)  # h/L twice as big


def test_uniform_magnetic_cantilever_matches_solve_bvp_at_large_deflection() -> None:
    t = uniform_tentacle(2, young=80e3)  # 28 mm, magnetised along e_ins everywhere
    env = NO_GRAVITY
    mu = moments(t, [0.0, 0.0], env)
    # field perpendicular to the rod, lambda L^2 = m B L^2 / EI = 3: the tip turns ~60 deg
    m_per_length = t.moment_magnitude / t.magnetic_length
    L = 2 * t.segment_length
    Bmag = 3.0 * 80e3 * t.second_moment / (m_per_length * L**2)
    B = np.array([Bmag, 0.0])
    s = np.linspace(0.0, L, 57)
    ref = elastica_bvp(t, env, mu, B)(s)
    shapes = rod_simulate(t, env, mu, np.tile(B, (2, 1)))
    tip_angle = math.degrees(np.cumsum(shapes[-1].joint_angles)[-1])
    assert tip_angle > 55.0  # really large deflection (the tip turns towards B)
    err = np.max(np.linalg.norm(rod_points_at(shapes[-1], t, s) - ref, axis=1))
    assert err < 2e-6, err  # 2 um on 28 mm at the default discretisation


@pytest.mark.parametrize("magnetic_distal", [True, False])
def test_segmented_tentacle_with_gravity_matches_solve_bvp(magnetic_distal: bool) -> None:
    # the paper's tentacle: plain and magnetic parts, four different magnetisations, gravity
    t = Tentacle(n_segments=4, magnetic_distal=magnetic_distal)
    env = Environment(gravity=(-3.0, -9.81))
    mu = moments(t, [90.0, 0.0, -45.0, 30.0], env)
    B = np.array([0.003, 0.004])
    s = np.linspace(0.0, 4 * t.segment_length, 81)
    ref = elastica_bvp(t, env, mu, B)(s)
    shapes = rod_simulate(t, env, mu, np.tile(B, (4, 1)))
    assert np.linalg.norm(ref[-1] - 4 * t.segment_length * env.e_ins) > 0.004  # bent by mm
    err = np.max(np.linalg.norm(rod_points_at(shapes[-1], t, s) - ref, axis=1))
    assert err < 2e-6, err  # well under 0.01 mm at the default elements_per_segment
    assert shapes[-1].stable and not any(sh.snap_through for sh in shapes)


def test_discretisation_converges_at_second_order() -> None:
    t = Tentacle(n_segments=4)  # interfaces between plain and magnetic parts everywhere
    env = Environment(gravity=(-3.0, -9.81))
    mu = moments(t, [90.0, 0.0, -45.0, 30.0], env)
    B = np.array([0.003, 0.004])
    s = np.linspace(0.0, 4 * t.segment_length, 81)
    ref = elastica_bvp(t, env, mu, B)(s)
    errors = [
        np.max(np.linalg.norm(rod_equilibrium_points(t, env, mu, B, E, s) - ref, axis=1))
        for E in (8, 16, 32)
    ]
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert np.all((ratios > 3.6) & (ratios < 4.4)), (errors, ratios)


def test_antiparallel_field_buckles_at_lambda_l2_pi2_over_4() -> None:
    t = uniform_tentacle(2, young=80e3)
    env = NO_GRAVITY
    mu = moments(t, [0.0, 0.0], env)  # magnetised along e_ins
    L = 2 * t.segment_length
    EI = 80e3 * t.second_moment
    m_per_length = t.moment_magnitude / t.magnetic_length
    model = RodStepModel.at_step(t, env, 2)
    straight = np.zeros(model.n_elements)

    def margin(lam_L2: float) -> float:
        B = -(lam_L2 * EI / (m_per_length * L**2)) * env.e_ins  # anti-parallel to mu
        assert np.max(np.abs(model.gradient(straight, mu, B))) < 1e-18  # straight: equilibrium
        return model.stability_margin(straight, mu, B)

    critical = brentq(margin, 1.0, 4.0, xtol=1e-12)
    np.testing.assert_allclose(critical, math.pi**2 / 4, rtol=2e-4)
    # the raw eigenvalue that Shape reports changes sign at the same load
    for factor, sign in ((0.98, 1.0), (1.02, -1.0)):
        B = -(factor * math.pi**2 / 4 * EI / (m_per_length * L**2)) * env.e_ins
        assert sign * model.min_hessian_eigenvalue(straight, mu, B) > 0


def test_insertion_under_antiparallel_field_reports_the_buckling_as_snap_through() -> None:
    t = uniform_tentacle(2, young=80e3)
    env = NO_GRAVITY
    mu = moments(t, [0.0, 0.0], env)
    L = 2 * t.segment_length
    EI = 80e3 * t.second_moment
    m_per_length = t.moment_magnitude / t.magnetic_length
    for factor in (0.95, 1.05):
        B = -(factor * math.pi**2 / 4 * EI / (m_per_length * L**2)) * env.e_ins
        shapes = rod_simulate(t, env, mu, np.tile(B, (2, 1)), elements_per_segment=16)
        assert all(sh.stable for sh in shapes)
        assert not shapes[0].snap_through  # half the length: far below critical
        tip_offset = abs(float(shapes[-1].points[-1] @ np.array([1.0, 0.0])))
        if factor < 1:
            assert not shapes[1].snap_through
            assert tip_offset < 1e-12
        else:
            # straight became unstable while the second segment was pushed out: the rod
            # buckles off the axis, to a stable bent shape
            assert shapes[1].snap_through
            assert tip_offset > 1e-3


def test_field_swept_past_antiparallel_through_a_fold_is_a_snap_through() -> None:
    # tip-driven rod (axial magnets) under a field nearly anti-parallel to them, tilted to +x:
    # it bends to +x. Sweeping the tilt to -x through anti-parallel, the +x branch ends at a
    # fold and the rod jumps to the mirror shape (magnetic hysteresis). A weaker sweep (2 mT)
    # passes continuously: gravity keeps the near-straight shape stable there.
    t = Tentacle(n_segments=2)
    env = Environment()
    mu = moments(t, [0.0, 0.0], env)
    for mag, should_snap in ((0.004, True), (0.002, False)):
        B1, B2 = mag * np.array([0.5, 0.866]), mag * np.array([-0.5, 0.866])
        held = rod_simulate(t, env, mu, np.array([B1, B1]), elements_per_segment=16)
        assert not any(sh.snap_through for sh in held)
        swept = rod_simulate(t, env, mu, np.array([B1, B2]), elements_per_segment=16)
        assert not swept[0].snap_through and swept[1].snap_through is should_snap
        assert all(sh.stable for sh in swept)
        assert swept[0].points[-1][0] > 0.003 and swept[1].points[-1][0] < -0.01
        # the end state is the mirror image of holding B1
        np.testing.assert_allclose(swept[1].points[-1], held[1].points[-1] * [-1.0, 1.0], atol=1e-9)


def test_rod_with_even_elements_equals_consistent_rigid_link_chain() -> None:
    # with L = 2 links per segment every link is one material part: the consistent rigid-link
    # chain and the rod with 2 elements per segment are the same discrete system
    t = replace(Tentacle(), links_per_segment=2, stiffness_rule=StiffnessRule.CONSISTENT)
    env = Environment()
    mu = moments(t, [90.0, 0.0, -45.0, 30.0], env)
    B = np.array([0.002, 0.003])
    rod = RodStepModel.at_step(t, env, 4, elements_per_segment=2)
    rigid = StepModel(t, env, 4)
    np.testing.assert_allclose(rod.stiffness, rigid.stiffness, rtol=1e-12)
    q = np.random.default_rng(6).normal(scale=0.2, size=rod.n_elements)
    np.testing.assert_allclose(rod.energy(q, mu, B), rigid.energy(q, mu, B), rtol=1e-12)
    np.testing.assert_allclose(
        rod.gradient(q, mu, B), rigid.gradient(q, mu, B), rtol=1e-10, atol=1e-18
    )
    np.testing.assert_allclose(
        rod.hessian(q, mu, B), rigid.hessian(q, mu, B), rtol=1e-10, atol=1e-18
    )


def _rigid_link_centres(t: Tentacle, env: Environment, mu: np.ndarray, fields: np.ndarray):
    """Rigid-link follow-the-leader (push under B(k-1), then B(k)) by damped Newton."""

    def newton(sm: StepModel, q: np.ndarray, B: np.ndarray) -> np.ndarray:
        for _ in range(200):
            g, H = sm.gradient_and_hessian(q, mu, B)
            p = -np.linalg.solve(H, g)
            size = float(np.max(np.abs(p)))
            q = q + p * min(1.0, 0.2 / size) if size > 0 else q
            if size < 1e-13:
                return q
        raise AssertionError("rigid-link Newton did not converge")

    L = t.links_per_segment
    q, B_prev, centres = np.zeros(0), np.zeros(2), []
    for k in range(1, t.n_segments + 1):
        sm = StepModel(t, env, k)
        q = newton(sm, np.concatenate([np.zeros(L), q]), B_prev)
        q = newton(sm, q, fields[k - 1])
        B_prev = fields[k - 1]
        centres.append(sm.kin(q).c)
    return centres


def test_rigid_link_model_approaches_the_rod_as_links_shrink() -> None:
    base = Tentacle()
    env = Environment()
    mu = moments(base, [90.0, 0.0, -45.0, 30.0], env)
    fields = np.array([[0.001, 0.0015], [0.0015, 0.002], [0.002, 0.001], [0.001, 0.0025]])
    rod = rod_simulate(base, env, mu, fields)

    def gap(L: int, rule: StiffnessRule) -> float:
        t = replace(base, links_per_segment=L, stiffness_rule=rule)
        worst = 0.0
        for k, c in enumerate(_rigid_link_centres(t, env, mu, fields), start=1):
            s = (np.arange(k * L) + 0.5) * t.link_length
            worst = max(
                worst, float(np.max(np.linalg.norm(c - rod_points_at(rod[k - 1], t, s), axis=1)))
            )
        return worst

    gaps = [gap(1, StiffnessRule.PAPER)] + [gap(L, StiffnessRule.CONSISTENT) for L in (2, 4, 8)]
    assert all(a > b for a, b in itertools.pairwise(gaps)), gaps
    assert 0.3e-3 < gaps[0] < 5e-3  # the paper's chain is a millimetre off
    assert gaps[-1] < 0.05e-3, gaps  # eight links per segment: tens of micrometres
    assert 3.0 < gaps[-2] / gaps[-1] < 5.0  # and closing at second order


# ----------------------------------------------------------------- interface
def test_shapes_follow_the_conventions_of_forward_simulate() -> None:
    t = Tentacle(n_segments=3)
    env = Environment()
    mu = moments(t, [30.0, -20.0, 0.0], env)
    fields = np.array([[0.002, 0.0], [0.002, 0.001], [0.0, 0.002]])
    E = 8
    shapes = rod_simulate(t, env, mu, fields, elements_per_segment=E)
    assert [sh.step for sh in shapes] == [1, 2, 3]
    for k, sh in enumerate(shapes, start=1):
        assert sh.joint_angles.shape == (k * E,)
        assert sh.points.shape == (k * E + 1, 2)
        np.testing.assert_array_equal(sh.points[0], [0.0, 0.0])
        lengths = np.linalg.norm(np.diff(sh.points, axis=0), axis=1)
        np.testing.assert_allclose(lengths.sum(), k * t.segment_length, rtol=1e-12)
        # points follow from the relative angles (theta = cumsum q from e_ins)
        theta = np.cumsum(sh.joint_angles)
        d = np.stack([np.sin(theta), -np.cos(theta)], -1)  # R(theta) (0, -1)
        np.testing.assert_allclose(np.diff(sh.points, axis=0), lengths[:, None] * d, atol=1e-15)
        assert sh.stable and sh.min_hessian_eigenvalue > 0 and not sh.snap_through
        # the solver stops at 1e-11 of its torque scale
        assert sh.residual_norm < 1e-10 * t.reference_stiffness
        assert sh.min_clearance == math.inf and sh.contacts == ()
    # min_hessian_eigenvalue is lambda_min of d^2U/dq^2 (at the default size the solver
    # gets it from Sturm counts on the banded pencil, not from a dense eigensolver)
    dense_model = RodStepModel.at_step(t, env, 3)
    big = rod_simulate(t, env, mu, fields)[-1]
    H = dense_model.hessian(big.joint_angles, mu, fields[-1])
    assert big.joint_angles.size > 100
    np.testing.assert_allclose(big.min_hessian_eigenvalue, np.linalg.eigvalsh(H)[0], rtol=1e-10)
    # the equilibrium at the last step is stationary in the step model's own gradient
    model = RodStepModel.at_step(t, env, 3, elements_per_segment=E)
    assert (
        np.max(np.abs(model.gradient(shapes[-1].joint_angles, mu, fields[-1])))
        < 1e-12 * t.reference_stiffness
    )


def test_obstacle_clearance_and_contacts_use_capsules_with_the_tentacle_radius() -> None:
    class Obstacle:
        def __init__(self, center, radius):
            self.center, self.radius = center, radius

    t = uniform_tentacle(2, young=80e3)
    env = NO_GRAVITY  # no load: the rod stays straight along (0, -1)
    far = Obstacle((0.0045, -0.010), 0.002)  # clearance 4.5 - 2 - 1 = 1.5 mm
    touching = Obstacle((-0.0025, -0.020), 0.002)  # clearance -0.5 mm, near s = 20 mm
    E = 8
    shapes = rod_simulate(
        t, env, np.zeros((2, 2)), np.zeros((2, 2)), [far, touching], elements_per_segment=E
    )
    first, last = shapes
    np.testing.assert_allclose(first.min_clearance, 0.0045 - 0.003, rtol=1e-12)  # 14 mm out only
    assert first.contacts == ()
    np.testing.assert_allclose(last.min_clearance, -0.0005, rtol=1e-12)
    h = 2 * t.segment_length / (2 * E)
    hit = {c.link for c in last.contacts}
    # element j spans y in [-(j+1) h, -j h] on x = 0; it touches if its axis comes closer
    # to the obstacle centre than obstacle radius + tentacle radius = 3 mm
    expected = {
        j + 1
        for j in range(2 * E)
        if math.hypot(0.0025, max(0.0, j * h - 0.020, 0.020 - (j + 1) * h)) < 0.003
    }
    assert len(expected) >= 2
    assert hit == expected and all(c.obstacle == 1 and c.clearance < 0 for c in last.contacts)
    with pytest.raises(ProblemError):
        rod_simulate(t, env, np.zeros((2, 2)), np.zeros((2, 2)), [Obstacle((0.0, 0.0), -1.0)])
    with pytest.raises(ProblemError):
        rod_simulate(t, env, np.zeros((2, 2)), np.zeros((2, 2)), [object()])


def test_points_at_interpolates_exactly_along_the_elements() -> None:
    t = uniform_tentacle(2, young=80e3)
    shapes = rod_simulate(t, NO_GRAVITY, np.zeros((2, 2)), np.zeros((2, 2)), elements_per_segment=4)
    s = np.array([0.0, 0.001, 0.0137, 0.028])
    np.testing.assert_allclose(
        rod_points_at(shapes[-1], t, s), s[:, None] * [0.0, -1.0], atol=1e-15
    )
    # on a bent shape the interpolated point lies on the element joining its nodes
    env = Environment()
    bent = rod_simulate(
        t, env, moments(t, [0.0, 90.0], env), np.full((2, 2), 0.003), elements_per_segment=4
    )[-1]
    h = t.segment_length / 4
    mid = rod_points_at(bent, t, np.array([2.5 * h]))[0]
    np.testing.assert_allclose(mid, 0.5 * (bent.points[2] + bent.points[3]), atol=1e-15)
    for bad in (np.array([-0.001]), np.array([0.0281]), np.array([np.nan])):
        with pytest.raises(ProblemError):
            rod_points_at(shapes[-1], t, bad)


def test_partial_element_and_mesh_layout() -> None:
    t = Tentacle(n_segments=2, magnetic_length=0.005)  # 5 mm magnet, 9 mm plain
    env = Environment()
    m = RodStepModel(t, env, 0.0213, elements_per_segment=14)
    np.testing.assert_allclose(m.h.sum(), 0.0213, rtol=1e-14)
    assert m.n_elements == 14 + 7 + 1  # 14 + 5 magnetic elements of 1 mm + 2 plain ones + a piece
    # the magnetic part is distal: the tip elements carry the tip segment's moment
    tip_first = m.fraction[::-1]
    np.testing.assert_allclose(tip_first[:5], 0.2)  # 1 mm of a 5 mm magnet each
    np.testing.assert_allclose(tip_first[5:14], 0.0)
    np.testing.assert_allclose(m.fraction[m.segment == 0].sum(), 1.0)  # the whole moment is there
    proximal = RodStepModel(replace(t, magnetic_distal=False), env, 0.014, elements_per_segment=14)
    np.testing.assert_allclose(proximal.fraction[:5], 0.2)  # magnet next to the introducer
    np.testing.assert_allclose(proximal.fraction[5:], 0.0)


def test_bad_input_raises_problem_error() -> None:
    t = Tentacle(n_segments=2)
    env = Environment()
    ok = np.zeros((2, 2))
    for mu, B in (
        (np.zeros((3, 2)), ok),
        (ok, np.zeros((2, 3))),
        (np.full((2, 2), np.nan), ok),
        (ok, np.full((2, 2), np.inf)),
    ):
        with pytest.raises(ProblemError):
            rod_simulate(t, env, mu, B)
    for E in (1, 0, 2.5, 10_000):
        with pytest.raises(ProblemError):
            rod_simulate(t, env, ok, ok, elements_per_segment=E)  # type: ignore[arg-type]
    for length in (0.0, -0.01, 0.029, math.nan):
        with pytest.raises(ProblemError):
            RodStepModel(t, env, length)
    with pytest.raises(ProblemError):  # touching magnets: the dipole sum would diverge
        rod_simulate(uniform_tentacle(2, young=80e3), env, ok, ok, dipole_interaction=True)


def test_iteration_caps_return_a_flag_instead_of_looping() -> None:
    t = Tentacle(n_segments=2)
    env = Environment()
    mu = moments(t, [0.0, 60.0], env)
    fields = np.array([[0.004, 0.0], [0.004, 0.004]])
    full = rod_insertion(t, env, mu, fields, elements_per_segment=8)
    assert full.success and full.continuation_steps > 10
    capped = rod_insertion(
        t, env, mu, fields, elements_per_segment=8, options=ForwardOptions(max_continuation_steps=5)
    )
    assert not capped.success and len(capped.shapes) == 2
    assert capped.continuation_steps < full.continuation_steps


def test_dipole_interaction_is_a_small_correction_in_the_paper_design() -> None:
    t = Tentacle()
    env = Environment()
    mu = moments(t, [90.0, 0.0, -45.0, 30.0], env)
    fields = np.tile([0.002, 0.003], (4, 1))
    E = 16
    plain = rod_simulate(t, env, mu, fields, elements_per_segment=E)
    dd = rod_simulate(t, env, mu, fields, elements_per_segment=E, dipole_interaction=True)
    shift = np.max(np.linalg.norm(dd[-1].points - plain[-1].points, axis=1))
    # mu0 C^2 / (4 pi (14 mm)^3) ~ 1e-7 N m against magnetic torques ~ C B ~ 5e-6 N m
    assert 1e-6 < shift < 2e-3, shift
    assert dd[-1].stable and dd[-1].residual_norm < 1e-10 * t.reference_stiffness


def test_default_discretisation_is_the_documented_one() -> None:
    assert DEFAULT_ELEMENTS_PER_SEGMENT == 64
    shapes = rod_simulate(Tentacle(n_segments=1), Environment(), np.zeros((1, 2)), np.zeros((1, 2)))
    assert shapes[0].joint_angles.shape == (DEFAULT_ELEMENTS_PER_SEGMENT,)
