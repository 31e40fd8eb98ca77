"""The rigid-link model against finite differences, closed forms and invariants."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq, minimize

from solvers import Environment, ProblemError, StepModel, StiffnessRule, Tentacle
from solvers.chain import mesh_of
from solvers.model import MU0, axial_magnetization, magnetization_angles
from solvers.spatial import SpatialEnvironment


def _random_state(rng: np.random.Generator, t: Tentacle, step: int):
    mu = rng.normal(size=(t.n_segments, 2)) * t.moment_magnitude
    B = rng.normal(size=2) * 0.01
    q = rng.normal(size=step * t.links_per_segment) * 0.3
    return q, mu, B


CASES = [
    (Tentacle(), 3),
    (Tentacle(links_per_segment=3, stiffness_rule=StiffnessRule.CONSISTENT), 2),
    (Tentacle(links_per_segment=2, magnetic_distal=False), 4),
]


@pytest.mark.parametrize(("tentacle", "step"), CASES)
def test_gradient_and_hessian_match_finite_differences(tentacle: Tentacle, step: int) -> None:
    rng = np.random.default_rng(1)
    env = Environment(gravity=(2.0, -9.81))
    sm = StepModel(tentacle, env, step)
    q, mu, B = _random_state(rng, tentacle, step)
    eps = 1e-6
    E = np.eye(len(q))
    g_fd = np.array(
        [(sm.energy(q + eps * e, mu, B) - sm.energy(q - eps * e, mu, B)) / (2 * eps) for e in E]
    )
    H_fd = np.array(
        [(sm.gradient(q + eps * e, mu, B) - sm.gradient(q - eps * e, mu, B)) / (2 * eps) for e in E]
    )
    g, H = sm.gradient_and_hessian(q, mu, B)
    np.testing.assert_allclose(g, g_fd, rtol=1e-6, atol=1e-9 * np.abs(g).max())
    np.testing.assert_allclose(H, H_fd, rtol=1e-6, atol=1e-8 * np.abs(H).max())
    np.testing.assert_allclose(H, H.T, rtol=0, atol=1e-15 * np.abs(H).max())


@pytest.mark.parametrize(("tentacle", "step"), CASES)
def test_design_jacobians_match_finite_differences(tentacle: Tentacle, step: int) -> None:
    rng = np.random.default_rng(2)
    env = Environment()
    sm = StepModel(tentacle, env, step)
    q, mu, B = _random_state(rng, tentacle, step)
    dr_dmu, dr_dB, dh_dmu, dh_dB = sm.design_jacobians(q, mu, B)
    eps_mu, eps_B = 1e-7, 1e-6

    def curv(mu_, B_):
        k = sm.kin(q)
        return sm.theta_curvature(k, sm.world_moments(k.theta, mu_), B_)

    for s in range(tentacle.n_segments):
        for c in range(2):
            d = np.zeros_like(mu)
            d[s, c] = eps_mu
            fd = (sm.gradient(q, mu + d, B) - sm.gradient(q, mu - d, B)) / (2 * eps_mu)
            np.testing.assert_allclose(dr_dmu[:, s, c], fd, rtol=1e-6, atol=1e-12)
            fdh = (curv(mu + d, B) - curv(mu - d, B)) / (2 * eps_mu)
            np.testing.assert_allclose(dh_dmu[:, s, c], fdh, rtol=1e-6, atol=1e-12)
    for c in range(2):
        e = np.zeros(2)
        e[c] = eps_B
        fd = (sm.gradient(q, mu, B + e) - sm.gradient(q, mu, B - e)) / (2 * eps_B)
        np.testing.assert_allclose(dr_dB[:, c], fd, rtol=1e-6, atol=1e-12)
        fdh = (curv(mu, B + e) - curv(mu, B - e)) / (2 * eps_B)
        np.testing.assert_allclose(dh_dB[:, c], fdh, rtol=1e-6, atol=1e-12)


def test_energy_matches_an_independent_position_based_formula() -> None:
    """U from explicit link positions and world moments, written here from docs/model.md."""
    t = Tentacle(n_segments=3)
    env = Environment(gravity=(1.0, -9.81), insertion_direction=(math.sqrt(0.5), -math.sqrt(0.5)))
    rng = np.random.default_rng(3)
    q, mu, B = _random_state(rng, t, 3)
    dl = t.segment_length
    rho = 0.5 * (1070 + 1400)
    m = rho * math.pi * t.radius**2 * dl
    k = t.homogenised_young_modulus * math.pi * t.radius**4 / 4 / dl
    e0 = np.array(env.insertion_direction)
    U, p, theta = 0.5 * k * np.sum(q**2), np.zeros(2), 0.0
    for j in range(3):
        theta += q[j]
        R = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
        d = R @ e0
        c = p + 0.5 * dl * d
        s = 3 - (j + 1) + 1  # segment held at position j+1 at step 3
        U -= (R @ mu[s - 1]) @ B + m * (np.array(env.gravity) @ c)
        p = p + dl * d
    assert StepModel(t, env, 3).energy(q, mu, B) == pytest.approx(U, rel=1e-12)


def test_single_magnetic_link_matches_closed_form() -> None:
    """One link, no gravity: k q = C |B| sin(phi - q), with phi the field's angle from mu."""
    t = Tentacle(n_segments=1)
    env = Environment(gravity=(0.0, 0.0))
    C, k = t.moment_magnitude, t.reference_stiffness
    assert pytest.approx(0.107 / MU0 * math.pi * 1e-6 * 0.007) == C
    from solvers import simulate

    for phi_deg, Bm in [(60.0, 0.005), (-120.0, 0.012), (170.0, 0.02)]:
        phi = math.radians(phi_deg)
        B = Bm * np.array([[math.sin(phi), -math.cos(phi)]])
        shape = simulate(t, env, axial_magnetization(t, env), B)[0]
        lo, hi = sorted((0.0, phi))
        q_exact = brentq(lambda q, p=phi, b=Bm: k * q - C * b * math.sin(p - q), lo, hi)
        assert shape.joint_angles[0] == pytest.approx(q_exact, abs=1e-10)
        tip = shape.points[-1]
        assert tip == pytest.approx(
            t.segment_length * np.array([math.sin(q_exact), -math.cos(q_exact)]), abs=1e-12
        )


def test_zero_field_gives_the_gravity_only_minimum() -> None:
    """Without field the shape minimises spring + gravity energy, found here by scipy."""
    from solvers import simulate

    t = Tentacle(n_segments=3)
    env = Environment(gravity=(4.0, -9.0))
    shapes = simulate(t, env, axial_magnetization(t, env), np.zeros((3, 2)))
    dl, k = t.segment_length, t.reference_stiffness
    m = t.area * dl * 1235.0

    def U(q):
        theta = np.cumsum(q)
        d = np.stack([np.sin(theta), -np.cos(theta)], 1)
        p = np.vstack([[0, 0], np.cumsum(dl * d, 0)])
        c = p[:-1] + 0.5 * dl * d
        return 0.5 * k * np.sum(q**2) - m * np.sum(c @ np.array(env.gravity))

    for s in shapes:
        ref = minimize(U, s.joint_angles * 0, method="BFGS", options={"gtol": 1e-16})
        assert U(s.joint_angles) <= ref.fun + 1e-15
        np.testing.assert_allclose(s.joint_angles, ref.x, atol=1e-5)
        assert s.stable
        # gravity alone only ever bends the chain towards +x for a +x gravity component
        assert np.all(s.points[1:, 0] > 0)


def test_common_rotation_of_magnetisation_and_field_changes_nothing() -> None:
    t = Tentacle(n_segments=4)
    env = Environment()
    rng = np.random.default_rng(5)
    q, mu, B = _random_state(rng, t, 4)
    a = 0.7
    R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    sm = StepModel(t, env, 4)
    g1, H1 = sm.gradient_and_hessian(q, mu, B)
    g2, H2 = sm.gradient_and_hessian(q, mu @ R.T, R @ B)
    np.testing.assert_allclose(g1, g2, rtol=1e-12, atol=1e-20)
    np.testing.assert_allclose(H1, H2, rtol=1e-12, atol=1e-20)


def test_paper_defaults() -> None:
    t = Tentacle()
    assert t.homogenised_young_modulus == pytest.approx(74.5e3)
    assert t.moment_magnitude == pytest.approx(1.87e-3, rel=2e-3)
    mesh = mesh_of(t)
    mass = (mesh.density * mesh.length).sum() * t.area
    assert mass == pytest.approx(1235 * math.pi * 1e-6 * 0.014 * 4)
    assert mesh.fraction.sum() == pytest.approx(4.0)
    # two links per segment: the distal one holds the whole magnet, each is one material
    t2 = Tentacle(links_per_segment=2)
    m2 = mesh_of(t2)
    np.testing.assert_allclose(m2.fraction[:2], [1.0, 0.0])
    np.testing.assert_allclose(m2.young[:2], [80e3, 69e3])


def test_axial_magnetisation_has_zero_angle() -> None:
    env = Environment(insertion_direction=(1.0, 0.0))
    t = Tentacle()
    np.testing.assert_allclose(magnetization_angles(axial_magnetization(t, env), env), 0.0)


@pytest.mark.parametrize(
    ("kwargs", "where"),
    [
        ({"radius": -1e-3}, "radius"),
        ({"segment_length": float("nan")}, "segment_length"),
        ({"n_segments": 65}, "n_segments"),
        ({"magnetic_length": 0.02}, "magnetic_length"),
        ({"links_per_segment": 0}, "links_per_segment"),
    ],
)
def test_bad_tentacle_raises_problem_error_with_location(kwargs, where) -> None:
    with pytest.raises(ProblemError) as info:
        Tentacle(**kwargs)
    assert info.value.location[-1] == where


def test_bad_environment_is_rejected() -> None:
    with pytest.raises(ProblemError):
        Environment(insertion_direction=(1.0, 1.0))
    with pytest.raises(ProblemError):
        Environment(gravity=(float("inf"), 0.0))


def test_problem_error_keeps_its_location_across_processes() -> None:
    import pickle

    err = pickle.loads(pickle.dumps(ProblemError("bad radius", ("tentacle", "radius_m"))))
    assert isinstance(err, ProblemError)
    assert str(err) == "bad radius"
    assert err.location == ("tentacle", "radius_m")


@pytest.mark.parametrize(
    ("make", "where"),
    [
        (lambda: Environment(gravity=(0.0, float("nan"))), "gravity_m_per_s2"),
        (lambda: Environment(gravity=(0.0, -9810.0)), "gravity_m_per_s2"),  # mm/s^2 sent
        (lambda: Environment(insertion_direction=(0.0, -2.0)), "insertion_direction"),
        (lambda: Environment(gravity=(0.0, -9.81, 0.0)), "gravity_m_per_s2"),
        (lambda: SpatialEnvironment(gravity=(0.0, -9.81)), "gravity_m_per_s2"),
        (lambda: SpatialEnvironment(insertion_direction=(0.0, 0.0, 0.0)), "insertion_direction"),
    ],
)
def test_a_bad_environment_is_a_problem_error_naming_the_field(make, where) -> None:
    with pytest.raises(ProblemError) as info:
        make()
    assert info.value.location == ("environment", where)
