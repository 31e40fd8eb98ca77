"""The field load of a position-dependent source on both chains (solvers/fieldload.py).

Truths: finite differences of the chain's energy assembled here from scratch (springs,
gravity, and each magnetic link's -m . B(c) with B sampled from the source at the link
centre); a uniform source reproduces the chains' own uniform-field loads exactly; the force
on a point dipole in a dipole's field is the closed-form dipole-dipole force.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.constants import mu_0

from solvers.chain import Chain
from solvers.errors import ProblemError
from solvers.fieldload import PlanarFieldLoad, SpatialFieldLoad, interpolate_command
from solvers.model import Environment, Tentacle
from solvers.sources import (
    Coils,
    DipoleCoil,
    LoopCoil,
    Magnet,
    PermanentMagnets,
    Uniform,
    magnet_poses,
)
from solvers.spatial import SpatialChain, SpatialEnvironment, so3_exp, so3_log

MU0_4PI = mu_0 / (4 * np.pi)  # CODATA, the value magpylib uses

COILS = Coils(
    [
        LoopCoil(center_m=(0.05, -0.03, 0.02), normal=(1, 0.2, 0.3), radius_m=0.04, turns=100),
        LoopCoil(center_m=(-0.04, -0.06, -0.03), normal=(0.1, 1, 0.3), radius_m=0.03, turns=80),
    ]
)
COIL_CMD = np.array([3.0, -2.0])
MAGNET = PermanentMagnets([Magnet(shape="cylinder", dimensions_m=(0.02, 0.02), remanence_t=1.3)])
MAGNET_CMD = magnet_poses([[0.03, -0.07, 0.04]], [[0.9, 0.3, -0.2, 0.1]])
SOURCES = [(COILS, COIL_CMD), (MAGNET, MAGNET_CMD)]
# relative accuracy of a finite difference of the gradient: for magnets the field's own
# gradient and curvature are differences of magpylib's B (docs/sources.md: ~1e-8, ~2e-6)
FD_TOL = {id(COILS): 1e-7, id(MAGNET): 3e-6}


def _unit_rows(rng: np.random.Generator, n: int, dim: int, size: float) -> np.ndarray:
    v = rng.normal(size=(n, dim))
    return size * v / np.linalg.norm(v, axis=1, keepdims=True)


def _rot2(a: float) -> np.ndarray:
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


# ------------------------------------------------------------------ planar
def _planar_energy(chain: Chain, theta, mu, source, command) -> float:
    """1/2 sum k q^2 - sum m_j . B(c_j) - sum m_j g . c_j, assembled link by link."""
    e = chain.e_ins
    d = np.array([_rot2(t) @ e for t in theta])
    p = np.vstack([np.zeros(2), np.cumsum(chain.h[:, None] * d, axis=0)])
    c = p[:-1] + 0.5 * chain.h[:, None] * d
    q = np.diff(theta, prepend=0.0)
    U = 0.5 * float(np.sum(chain.stiffness * q * q))
    U -= float(np.sum(chain.mass[:, None] * chain.g[None] * c))
    for j in range(chain.n_links):
        m = _rot2(theta[j]) @ (chain.fraction[j] * mu[chain.segment[j]])
        B = source.at(command, np.array([[c[j, 0], c[j, 1], 0.0]])).field_t[0, :2]
        U -= float(m @ B)
    return U


@pytest.mark.parametrize("source,command", SOURCES)
@pytest.mark.parametrize("L", [1, 2])
def test_planar_load_matches_finite_differences_of_the_chain_energy(source, command, L):
    rng = np.random.default_rng(1 + L)
    t = Tentacle(n_segments=3, links_per_segment=L)
    chain = Chain(t, Environment(), 3 * t.segment_length)
    mu = _unit_rows(rng, 3, 2, t.moment_magnitude)
    theta = 0.3 * rng.normal(size=chain.n_links)
    load = PlanarFieldLoad(chain, mu, source, command)
    alpha, beta = chain.loads(mu, np.zeros(2))  # gravity only: the field is the load's
    U, g, H = chain.evaluate(theta, alpha, beta, load)
    assert pytest.approx(_planar_energy(chain, theta, mu, source, command), rel=1e-12) == U
    N, h = chain.n_links, 1e-5
    E = np.eye(N)
    g_fd = np.array(
        [
            (
                _planar_energy(chain, theta + h * e, mu, source, command)
                - _planar_energy(chain, theta - h * e, mu, source, command)
            )
            / (2 * h)
            for e in E
        ]
    )
    np.testing.assert_allclose(g, g_fd, rtol=0, atol=1e-7 * np.abs(g_fd).max())

    def grad(th):
        return chain.evaluate(th, alpha, beta, load)[1]

    H_fd = np.array([(grad(theta + h * e) - grad(theta - h * e)) / (2 * h) for e in E])
    Hf = H.full()
    tol = FD_TOL[id(source)]
    np.testing.assert_allclose(Hf, H_fd, rtol=0, atol=tol * np.abs(H_fd).max())
    np.testing.assert_allclose(Hf, Hf.T, rtol=0, atol=1e-14 * np.abs(Hf).max())


def test_planar_uniform_source_gives_the_chains_uniform_loads():
    rng = np.random.default_rng(5)
    t = Tentacle(n_segments=4, links_per_segment=2)
    chain = Chain(t, Environment(), 4 * t.segment_length)
    mu = _unit_rows(rng, 4, 2, t.moment_magnitude)
    theta = 0.4 * rng.normal(size=chain.n_links)
    B = np.array([0.012, -0.007])
    U0, g0, H0 = chain.evaluate(theta, *chain.loads(mu, B))
    load = PlanarFieldLoad(chain, mu, Uniform(), np.array([*B, 0.0]))
    U1, g1, H1 = chain.evaluate(theta, *chain.loads(mu, np.zeros(2)), load)
    scale = np.abs(H0.full()).max()
    assert pytest.approx(U0, rel=1e-13, abs=1e-20) == U1
    np.testing.assert_allclose(g1, g0, rtol=0, atol=1e-14 * np.abs(g0).max())
    np.testing.assert_allclose(H1.full(), H0.full(), rtol=0, atol=1e-14 * scale)


def _dipole_force(m_src, r_src, m, r):
    """Force [N] on the dipole m at r from the dipole m_src at r_src (closed form)."""
    x = r - r_src
    d = np.linalg.norm(x)
    return (
        3
        * MU0_4PI
        / d**5
        * (
            (m_src @ x) * m
            + (m @ x) * m_src
            + (m_src @ m) * x
            - 5 * (m_src @ x) * (m @ x) * x / d**2
        )
    )


def test_planar_force_on_a_point_dipole_is_the_dipole_dipole_force():
    # one segment of two links, the magnetic half distal: the proximal link carries no
    # moment, so its angle moves the magnet only through the lever (the force alone)
    t = Tentacle(n_segments=1, links_per_segment=2)
    chain = Chain(t, Environment(), t.segment_length)
    assert chain.fraction[0] == 0.0 and chain.fraction[1] > 0.0
    m_src, r_src = np.array([0.3, -0.8, 0.0]), np.array([0.01, -0.05, 0.0])
    source = Coils([DipoleCoil(dipoles=((tuple(r_src), tuple(m_src)),))])
    mu = np.array([[0.6, -1.1]]) * 1e-3
    for theta in ([0.2, -0.3], [-0.5, 0.9], [1.0, 0.1]):
        theta = np.array(theta)
        load = PlanarFieldLoad(chain, mu, source, np.array([2.0]))
        d, p = chain.kinematics(theta)
        _, g, _ = load.evaluate(theta, d, p, hessian=False)
        c = p[1] + 0.5 * chain.h[1] * d[1]
        m = _rot2(theta[1]) @ (chain.fraction[1] * mu[0])
        F = _dipole_force(2.0 * m_src, r_src, np.append(m, 0.0), np.append(c, 0.0))
        lever = chain.h[0] * np.array([-d[0, 1], d[0, 0]])  # dc/dtheta_0
        assert g[0] == pytest.approx(-F[:2] @ lever, rel=1e-10)


def test_planar_out_of_plane_report_vanishes_for_a_source_symmetric_about_the_plane():
    t = Tentacle(n_segments=2)
    chain = Chain(t, Environment(), 2 * t.segment_length)
    mu = np.array([[0.0, -1.0], [1.0, 0.0]]) * t.moment_magnitude
    theta = np.array([0.3, -0.2])
    sym = Coils([LoopCoil(center_m=(0.06, -0.02, 0.0), normal=(1, 0.3, 0), radius_m=0.04)])
    tilt = Coils([LoopCoil(center_m=(0.06, -0.02, 0.03), normal=(1, 0.3, 0.5), radius_m=0.04)])
    bz, fz = PlanarFieldLoad(chain, mu, sym, np.array([5.0])).out_of_plane(theta)
    assert bz < 1e-18 and fz < 1e-18
    bz, fz = PlanarFieldLoad(chain, mu, tilt, np.array([5.0])).out_of_plane(theta)
    assert bz > 1e-6 and fz > 1e-9


# ------------------------------------------------------------------ 3-D
def _spatial_energy(chain: SpatialChain, R, mu, source, command) -> float:
    phi = so3_log(np.concatenate([R[:1], np.swapaxes(R[:-1], 1, 2) @ R[1:]]))
    U = 0.5 * float(np.einsum("ja,jab,jb->", phi, chain.K, phi))
    d = R @ chain.e_ins
    p = np.vstack([np.zeros(3), np.cumsum(chain.h[:, None] * d, axis=0)])
    c = p[:-1] + 0.5 * chain.h[:, None] * d
    U -= float(np.sum(chain.mass[:, None] * chain.g[None] * c))
    for j in range(chain.n_links):
        m = R[j] @ (chain.fraction[j] * mu[chain.segment[j]])
        U -= float(m @ source.at(command, c[j : j + 1]).field_t[0])
    return U


def _spatial_total(chain, R, mu, load):
    U0, g0, H0 = chain.evaluate(R, mu, np.zeros(3))
    U1, g1, H1 = load.evaluate(R)
    return U0 + U1, g0 + g1, H0.full() + H1


def _chart_differences(E, n: int, h: float = 1e-5, h2: float = 1e-4):
    """Central first and second differences of ``E(delta)`` at ``delta = 0`` (n,): the
    gradient and the Hessian of the exponential chart, independent of any analytic form."""
    eye = np.eye(n)
    g_fd = np.array([(E(h * e) - E(-h * e)) / (2 * h) for e in eye])
    H_fd = np.empty((n, n))
    for a in range(n):
        for b in range(a, n):
            ea, eb = eye[a], eye[b]
            H_fd[a, b] = H_fd[b, a] = (
                E(h2 * (ea + eb)) - E(h2 * (ea - eb)) - E(h2 * (eb - ea)) + E(-h2 * (ea + eb))
            ) / (4 * h2 * h2)
    return g_fd, H_fd


@pytest.mark.parametrize("source,command", SOURCES)
def test_spatial_load_matches_finite_differences_of_the_chain_energy(source, command):
    rng = np.random.default_rng(7)
    t = Tentacle(n_segments=2, links_per_segment=2)
    chain = SpatialChain(t, SpatialEnvironment(), 2 * t.segment_length)
    mu = _unit_rows(rng, 2, 3, t.moment_magnitude)
    R = chain.orientations(0.3 * rng.normal(size=(chain.n_links, 3)))
    load = SpatialFieldLoad(chain, mu, source, command)
    U, g, H = _spatial_total(chain, R, mu, load)
    assert pytest.approx(_spatial_energy(chain, R, mu, source, command), rel=1e-12) == U
    N = chain.n_links

    def E(delta):
        return _spatial_energy(chain, R @ so3_exp(delta.reshape(N, 3)), mu, source, command)

    g_fd, H_fd = _chart_differences(E, 3 * N)
    np.testing.assert_allclose(g.reshape(-1), g_fd, rtol=0, atol=1e-7 * np.abs(g_fd).max())
    np.testing.assert_allclose(
        H, H_fd, rtol=0, atol=max(3e-6, FD_TOL[id(source)]) * np.abs(H_fd).max()
    )
    np.testing.assert_allclose(H, H.T, rtol=0, atol=1e-14 * np.abs(H).max())


def test_spatial_uniform_source_gives_the_chains_uniform_loads():
    rng = np.random.default_rng(9)
    t = Tentacle(n_segments=3, links_per_segment=2)
    chain = SpatialChain(t, SpatialEnvironment(), 3 * t.segment_length)
    mu = _unit_rows(rng, 3, 3, t.moment_magnitude)
    R = chain.orientations(0.4 * rng.normal(size=(chain.n_links, 3)))
    B = np.array([0.012, -0.007, 0.004])
    U0, g0, H0 = chain.evaluate(R, mu, B)
    U1, g1, H1 = _spatial_total(chain, R, mu, SpatialFieldLoad(chain, mu, Uniform(), B))
    assert pytest.approx(U0, rel=1e-13, abs=1e-20) == U1
    np.testing.assert_allclose(g1, g0, rtol=0, atol=1e-13 * np.abs(g0).max())
    np.testing.assert_allclose(H1, H0.full(), rtol=0, atol=1e-13 * np.abs(H1).max())


def test_spatial_force_on_a_point_dipole_is_the_dipole_dipole_force():
    t = Tentacle(n_segments=1, links_per_segment=2)
    chain = SpatialChain(t, SpatialEnvironment(), t.segment_length)
    m_src, r_src = np.array([0.3, -0.8, 0.4]), np.array([0.01, -0.05, 0.02])
    source = Coils([DipoleCoil(dipoles=((tuple(r_src), tuple(m_src)),))])
    mu = np.array([[0.6, -1.1, 0.5]]) * 1e-3
    rng = np.random.default_rng(3)
    e = chain.e_ins
    for _ in range(3):
        R = chain.orientations(0.5 * rng.normal(size=(2, 3)))
        load = SpatialFieldLoad(chain, mu, source, np.array([1.5]))
        _, g, _ = load.evaluate(R, hessian=False)
        d = R @ e
        c = chain.h[0] * d[0] + 0.5 * chain.h[1] * d[1]
        F = _dipole_force(1.5 * m_src, r_src, R[1] @ (chain.fraction[1] * mu[0]), c)
        # rotating link 0 by delta moves c by h_0 R_0 (delta x e): dE = -F . that
        expected = chain.h[0] * np.cross(R[0].T @ F, e)
        np.testing.assert_allclose(g[0], expected, rtol=1e-10, atol=0)


# ------------------------------------------------------------------ commands
def test_magnet_poses_ramp_by_the_shortest_rotation():
    a = magnet_poses([[0.0, 0.0, 0.1]], [[1.0, 0.0, 0.0, 0.0]])
    # the same 90 degree turn about z written with the quaternion's other sign
    b = magnet_poses([[0.1, 0.0, 0.1]], [[-np.cos(np.pi / 4), 0, 0, -np.sin(np.pi / 4)]])
    mid = interpolate_command(MAGNET, a, b, 0.5)
    np.testing.assert_allclose(mid[0, :3], [0.05, 0.0, 0.1])
    w, z = mid[0, 3], mid[0, 6]
    assert np.degrees(2 * np.arctan2(abs(z), abs(w))) == pytest.approx(45.0)
    np.testing.assert_allclose(interpolate_command(COILS, [0.0, 2.0], [4.0, -2.0], 0.25), [1, 1])


def test_command_path_starts_coils_at_zero_and_magnets_at_their_first_pose():
    from solvers.fieldload import CommandPath

    path = CommandPath(COILS, [[1.0, 2.0], [3.0, -1.0]])
    np.testing.assert_array_equal(path.at(0.0), [0.0, 0.0])
    np.testing.assert_array_equal(path.at(1.0), [1.0, 2.0])
    np.testing.assert_array_equal(path.at(2.0), [3.0, -1.0])
    np.testing.assert_allclose(path.at(1.5), [2.0, 0.5])
    second = magnet_poses([[0.05, -0.07, 0.04]], [[0.8, 0.0, 0.6, 0.0]])
    mpath = CommandPath(MAGNET, [MAGNET_CMD, second])
    np.testing.assert_array_equal(mpath.at(0.0), mpath.at(1.0))  # never switched off
    np.testing.assert_allclose(mpath.at(2.0), second)
    with pytest.raises(ProblemError, match="step 2"):
        CommandPath(COILS, [[1.0, 2.0], [np.nan, 0.0]])
