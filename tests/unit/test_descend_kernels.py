"""The compiled descent: its steps to the bit the NumPy ones, and the equilibria it finds in
a magnet field the NumPy iteration's and true minima.

Truths: the NumPy reference (`SpatialChain.retract`, `joint_torques`, `descend(...,
compiled=False)`, and `PermanentMagnets` through `solvers._fields.magnet_field`), and, for
the equilibria, central differences of the energy in magpylib's field (objects built in
tests/unit/magnet_truth.py): zero gradient and a positive definite Hessian.
"""

from __future__ import annotations

import numpy as np
import pytest
from magnet_truth import magpylib_field  # tests/unit/
from scipy.spatial.transform import Rotation

from solvers import _descend_kernels as dk
from solvers import _fields
from solvers._magnet_kernels import cylinders_field
from solvers.actuators import builtin
from solvers.fieldload import SpatialFieldLoad, spatial_equilibrium
from solvers.forward import DEFAULT_OPTIONS
from solvers.model import Tentacle
from solvers.spatial import SpatialChain, SpatialEnvironment, so3_exp

MAGNETS = builtin()["dual_magnet"][1]


def _chain(n_segments: int, length_share: float = 1.0) -> SpatialChain:
    t = Tentacle(n_segments=n_segments)
    return SpatialChain(t, SpatialEnvironment(), length_share * t.n_segments * t.segment_length)


def _frames(rng, N: int, scale: float) -> np.ndarray:
    R = np.empty((N, 3, 3))
    acc = np.eye(3)
    for j, E in enumerate(so3_exp(scale * rng.standard_normal((N, 3)))):
        acc = acc @ E
        R[j] = acc
    return R


@pytest.mark.parametrize("scale", [1e-7, 1e-5, 1e-3, 0.1, 1.0, 3.0])
def test_the_compiled_retraction_and_torque_norm_are_the_numpy_ones_bit_for_bit(scale):
    rng = np.random.default_rng(int(scale * 1e7) % 1000)
    for n in (1, 2, 4, 6):
        ch = _chain(n)
        for _ in range(10):
            R = _frames(rng, ch.n_links, 0.5)
            p = scale * rng.standard_normal((ch.n_links, 3))
            np.testing.assert_array_equal(dk.retract(R, p), ch.retract(R, p))
            g = rng.standard_normal((ch.n_links, 3)) * 1e-6
            assert dk.torque_max(R, g) == float(np.abs(ch.joint_torques(R, g)).max())
            g[-1, 1] = np.nan  # a NaN torque is reported as NumPy's max reports it
            assert np.isnan(dk.torque_max(R, g))


def _random_poses(rng) -> np.ndarray:
    q = Rotation.random(2, random_state=int(rng.integers(1 << 30))).as_quat()[:, [3, 0, 1, 2]]
    pos = np.array([[0.1, -0.05, 0.0], [-0.1, -0.05, 0.0]]) + 0.01 * rng.standard_normal((2, 3))
    return np.hstack([pos, q])


def test_the_compiled_cylinder_evaluation_is_the_numpy_one_bit_for_bit():
    rng = np.random.default_rng(3)
    for _ in range(40):
        poses = MAGNETS._poses(_random_poses(rng))
        pts = rng.uniform([-0.03, -0.1, -0.02], [0.03, 0.0, 0.02], (int(rng.integers(1, 30)), 3))
        frames = MAGNETS._frames(poses)
        d_ref = MAGNETS._distances(poses, frames, pts)
        for curvature in (True, False):
            ref = _fields.magnet_field(MAGNETS._shapes, MAGNETS._dims, MAGNETS._remanences,
                                       poses[:, :3], frames, d_ref, pts, curvature=curvature)
            d, B, G, H = cylinders_field(
                pts, np.ascontiguousarray(poses[:, :3]), frames, *MAGNETS._cylinders,
                MAGNETS._remanences, _fields.GRADIENT_STEP_REL, _fields.CURVATURE_STEP_REL,
                _fields._STENCIL_OFFSETS, curvature, _fields._SYM3)
            np.testing.assert_array_equal(d, d_ref)
            np.testing.assert_array_equal(B, ref[0])
            np.testing.assert_array_equal(G, ref[1])
            if curvature:
                np.testing.assert_array_equal(H, ref[2])
    # a point inside a magnet: the distances only, negative there (the source raises)
    poses = MAGNETS._poses(_random_poses(rng))
    d, B, _, _ = cylinders_field(
        np.ascontiguousarray(poses[:1, :3]), np.ascontiguousarray(poses[:, :3]),
        MAGNETS._frames(poses), *MAGNETS._cylinders, MAGNETS._remanences,
        _fields.GRADIENT_STEP_REL, _fields.CURVATURE_STEP_REL, _fields._STENCIL_OFFSETS, True,
        _fields._SYM3)
    assert d[0, 0] < 0 and len(B) == 0


def _magpylib_energy(chain, R, mu, cmd) -> float:
    U0 = chain.evaluate(R, mu, np.zeros(3))[0]  # elastic and gravity
    return float(U0 - np.sum(chain.world_moments(R, mu) * magpylib_field(MAGNETS, cmd,
                                                                          chain.centres(R))))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_compiled_descent_finds_the_numpy_descents_minimum(seed):
    """Random chains (2-4 segments, partly inserted), moments and magnet poses close enough
    for 1-15 mT: the compiled and the NumPy descent reach the same equilibrium to 1e-10 rad
    (here: to the bit, as every step is), and it is a minimum of the energy in magpylib's
    field (central differences: gradient ~ 0, Hessian positive definite)."""
    rng = np.random.default_rng(seed)
    ch = _chain(int(rng.integers(2, 5)), float(rng.uniform(0.5, 1.0)))
    n = int(ch.segment.max()) + 1
    mu = rng.standard_normal((n, 3))
    mu *= 0.01 / np.linalg.norm(mu, axis=1, keepdims=True)  # [A m^2], as the built-in magnets
    cmd = np.array([[0.07, -0.03, 0.01, 0.7071, 0.0, -0.7071, 0.0],
                    [-0.07, -0.04, -0.01, 0.7071, 0.0, 0.7071, 0.0]])
    cmd[:, :3] += 0.005 * rng.standard_normal((2, 3))
    R0 = _frames(rng, ch.n_links, 0.05)
    opts = DEFAULT_OPTIONS.newton
    fast = spatial_equilibrium(ch, R0, mu, MAGNETS, cmd, opts)
    ref = spatial_equilibrium(ch, R0, mu, MAGNETS, cmd, opts, compiled=False)
    assert fast.converged and ref.converged
    np.testing.assert_allclose(fast.phi, ref.phi, rtol=0, atol=1e-10)
    np.testing.assert_array_equal(fast.phi, ref.phi)
    assert fast.iterations == ref.iterations
    # a minimum in magpylib's field
    N3, h = 3 * ch.n_links, 2e-5
    E = np.eye(N3) * h

    def U(d):
        return _magpylib_energy(ch, fast.R @ so3_exp(d.reshape(-1, 3)), mu, cmd)

    g = np.array([(U(E[i]) - U(-E[i])) / (2 * h) for i in range(N3)])
    H = np.array([[(U(E[i] + E[j]) - U(E[i] - E[j]) - U(E[j] - E[i]) + U(-E[i] - E[j]))
                   / (4 * h * h) for j in range(N3)] for i in range(N3)])
    scale = np.abs(H).max()
    assert np.abs(g).max() < 1e-6 * scale
    assert np.linalg.eigvalsh(0.5 * (H + H.T))[0] > 0
    # and the field load's own Hessian there is the energy's (the curvature term included)
    load = SpatialFieldLoad(ch, mu, MAGNETS, cmd)
    H_model = ch.evaluate(fast.R, mu, np.zeros(3))[2].full() + load.evaluate(fast.R)[2]
    np.testing.assert_allclose(H_model, H, atol=1e-4 * scale)


def test_the_dense_hessian_solve_and_sum_are_scipys_and_numpys_bit_for_bit():
    import scipy.linalg as sla

    from solvers._descend_kernels import add_block_tridiagonal
    from solvers.fieldload import DenseHessian
    from solvers.spatial import BlockTridiagonal

    rng = np.random.default_rng(7)
    for n in (1, 2, 5, 9):
        A = rng.standard_normal((3 * n, 3 * n))
        spd = A @ A.T + 1e-3 * np.eye(3 * n)
        rhs = rng.standard_normal((n, 3))
        x = DenseHessian(spd).solve(rhs)
        ref = sla.cho_solve(sla.cho_factor(spd, check_finite=False), rhs.reshape(-1, 1),
                            check_finite=False).reshape(n, 3)
        np.testing.assert_array_equal(x, ref)
        # indefinite: None (the descent then shifts it), as cho_factor's LinAlgError gave
        assert DenseHessian(spd - 2 * np.abs(np.linalg.eigvalsh(spd)).max() * np.eye(3 * n)
                            ).solve(rhs) is None
        diag = rng.standard_normal((n, 3, 3))
        off = rng.standard_normal((max(n - 1, 0), 3, 3))
        H1 = rng.standard_normal((3 * n, 3 * n))
        ref = BlockTridiagonal(diag, off).full() + H1
        np.testing.assert_array_equal(add_block_tridiagonal(H1.copy(), diag, off), ref)


@pytest.mark.parametrize("seed", [0, 1])
def test_the_compiled_descent_is_the_numpy_one_with_coils_too(seed):
    """Any position-dependent source takes the dense descent: with the eight-coil built-in
    at random currents (a field of a few mT with gradients), the compiled and the NumPy
    descent give the same equilibrium to the bit (so to 1e-10 rad), converged and stable."""
    coils = builtin()["eight_coil"][1]
    rng = np.random.default_rng(10 + seed)
    ch = _chain(int(rng.integers(2, 5)), float(rng.uniform(0.5, 1.0)))
    n = int(ch.segment.max()) + 1
    mu = rng.standard_normal((n, 3))
    mu *= 0.01 / np.linalg.norm(mu, axis=1, keepdims=True)
    currents = rng.uniform(-10.0, 10.0, coils.n_coils)
    R0 = _frames(rng, ch.n_links, 0.05)
    opts = DEFAULT_OPTIONS.newton
    fast = spatial_equilibrium(ch, R0, mu, coils, currents, opts)
    ref = spatial_equilibrium(ch, R0, mu, coils, currents, opts, compiled=False)
    assert fast.converged and fast.positive_definite
    np.testing.assert_allclose(fast.phi, ref.phi, rtol=0, atol=1e-10)
    np.testing.assert_array_equal(fast.phi, ref.phi)
    assert fast.iterations == ref.iterations and fast.energy == ref.energy
    B = coils.at(currents, ch.centres(fast.R), curvature=False).field_t
    assert 1e-4 < np.linalg.norm(B, axis=1).max() < 0.1  # [T]: a real field, not a trivial one


def test_the_fused_magnet_load_is_the_sources_field_and_the_kernel_bit_for_bit():
    """SpatialFieldLoad.evaluate in the cylinders' field takes one compiled call; with the
    same magnets made to take the NumPy path (solvers._fields.magnet_field, then the load
    kernel) every number is the same, with and without the Hessian; a centre inside a
    magnet raises the source's ProblemError."""
    import copy

    from solvers.errors import ProblemError
    from solvers.sources import PermanentMagnets

    reference = copy.copy(MAGNETS)
    reference.__dict__.update(PermanentMagnets(MAGNETS.magnets).__dict__)
    reference._cylinders = None  # the NumPy evaluation of the same magnets
    rng = np.random.default_rng(5)
    for _ in range(20):
        ch = _chain(int(rng.integers(1, 5)), float(rng.uniform(0.3, 1.0)))
        n = int(ch.segment.max()) + 1
        mu = 0.01 * rng.standard_normal((n, 3))
        cmd = _random_poses(rng)
        R = _frames(rng, ch.n_links, 0.1)
        for hessian in (True, False):
            a = SpatialFieldLoad(ch, mu, MAGNETS, cmd).evaluate(R, hessian=hessian)
            b = SpatialFieldLoad(ch, mu, reference, cmd).evaluate(R, hessian=hessian)
            assert a[0] == b[0]
            np.testing.assert_array_equal(a[1], b[1])
            if hessian:
                np.testing.assert_array_equal(a[2], b[2])
            else:
                assert a[2] is None and b[2] is None
    ch = _chain(2)
    mu = np.tile([0.0, 0.01, 0.0], (2, 1))
    R = np.tile(np.eye(3), (ch.n_links, 1, 1))
    centre = ch.centres(R)[-1]
    inside = np.array([[*centre, 1.0, 0.0, 0.0, 0.0], [0.1, -0.05, 0.0, 1.0, 0.0, 0.0, 0.0]])
    with pytest.raises(ProblemError, match="inside magnet 0"):
        SpatialFieldLoad(ch, mu, MAGNETS, inside).evaluate(R)
