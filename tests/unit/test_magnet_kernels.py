"""The compiled axial-cylinder field against magpylib's own core function, to the bit."""

from __future__ import annotations

import warnings

import magpylib as magpy
import numpy as np
import pytest

from solvers._magnet_kernels import CEL_SCALAR_THRESHOLD, cylinder_axial_b


def _points(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    z0 = rng.uniform(0.2, 2.0, n)
    r = rng.uniform(0.0, 8.0, n)
    z = rng.uniform(-8.0, 8.0, n)
    return z0, r, z


@pytest.mark.parametrize("n", [1, 3, CEL_SCALAR_THRESHOLD - 1, CEL_SCALAR_THRESHOLD, 11, 400])
def test_equals_magpylib_bit_for_bit(n: int) -> None:
    # both size regimes of magpylib's cel (entry by entry below the threshold, one shared
    # iteration count at and above it), near and far points
    rng = np.random.default_rng(n)
    for _ in range(5):
        z0, r, z = _points(n, rng)
        want = magpy.core.magnet_cylinder_axial_Bfield(z0=z0, r=r, z=z)
        got = cylinder_axial_b(z0, r, z)
        assert got.shape == want.shape == (3, n)
        assert np.array_equal(got, want)


def test_special_points_bit_for_bit() -> None:
    # on the axis (r = 0), on the radius (r = 1: Bulirsch's p <= 0 branch), on an edge
    # (r = 1, z = z0: kc = 0, NaN in both), far away, mixed in one batch
    z0 = np.full(12, 0.5)
    r = np.array([0.0, 1.0, 1.0, 1.0, 0.0, 50.0, 2.0, 1e-9, 0.999, 1.001, 3.0, 1.0])
    z = np.array([2.0, 0.3, 0.5, -0.5, -3.0, 40.0, 0.0, 1.0, 0.5, 0.5, -0.7, 2.0])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # magpylib's own, at the edges
        want = magpy.core.magnet_cylinder_axial_Bfield(z0=z0, r=r, z=z)
    got = cylinder_axial_b(z0, r, z)
    assert np.isnan(want).any()  # the edge points are there
    assert np.array_equal(got, want, equal_nan=True)


def test_against_a_magpylib_cylinder_object() -> None:
    # the kernel in the field's own units: a 40 x 40 mm cylinder of 1.4 T polarisation
    # built as a magpylib object, its field at points off and on the axis
    mag = magpy.magnet.Cylinder(polarization=(0, 0, 1.4), dimension=(0.04, 0.04))
    pts = np.array([[0.05, 0.0, 0.01], [0.0, 0.0, 0.08], [0.03, 0.04, -0.05]])
    want = mag.getB(pts)
    rho = np.hypot(pts[:, 0], pts[:, 1])
    a = 0.02
    Bc = cylinder_axial_b(np.full(3, 0.02 / a), rho / a, pts[:, 2] / a) * 1.4
    cos = np.where(rho > 0, pts[:, 0] / np.where(rho > 0, rho, 1.0), 1.0)
    sin = np.where(rho > 0, pts[:, 1] / np.where(rho > 0, rho, 1.0), 0.0)
    got = np.column_stack([Bc[0] * cos, Bc[0] * sin, Bc[2]])
    assert np.allclose(got, want, rtol=1e-12, atol=1e-15)


def test_the_compiled_stencil_gives_magpylibs_field_and_its_derivatives():
    # solvers._fields.magnet_field (the compiled stencil and differences) against a magpylib
    # Cylinder object turned to a pose, its field and its central differences in x, y and z
    # taken here with magpylib's object API
    from scipy.spatial.transform import Rotation

    from solvers import _fields

    rot = Rotation.from_rotvec([0.3, -1.1, 0.4])
    centre = np.array([0.09, -0.02, 0.01])
    mag = magpy.magnet.Cylinder(polarization=(0, 0, 1.4), dimension=(0.04, 0.04),
                                position=centre, orientation=rot)
    pts = np.array([[0.0, 0.0, 0.0], [0.01, -0.05, 0.004], [-0.02, 0.03, -0.01]])
    d = np.linalg.norm(pts - centre, axis=1) - 0.03  # a lower bound of the surface distance
    B, G, H = _fields.magnet_field(["cylinder"], [np.array([0.04, 0.04])], np.array([1.4]),
                                   centre[None], rot.as_matrix()[None], d[None], pts)
    np.testing.assert_allclose(B[0], mag.getB(pts), rtol=1e-12, atol=1e-16)
    h = 1e-5
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        dB = (mag.getB(pts + e) - mag.getB(pts - e)) / (2 * h)
        scale = np.abs(dB).max()
        np.testing.assert_allclose(G[0][:, :, j], dB, rtol=0, atol=1e-6 * scale)
        hh = 1e-3
        e[j] = hh
        f = [hh * np.eye(3)[k] for k in range(3)]
        dG = np.stack([(mag.getB(pts + e + f[k]) - mag.getB(pts + e - f[k])
                        - mag.getB(pts - e + f[k]) + mag.getB(pts - e - f[k])) / (4 * hh * hh)
                       for k in range(3)], axis=-1)
        np.testing.assert_allclose(H[0][:, :, j, :], dG, rtol=0, atol=2e-3 * np.abs(dG).max())
    np.testing.assert_allclose(G[0], np.swapaxes(G[0], 1, 2), atol=0)  # curl-free
    np.testing.assert_allclose(np.trace(G[0], axis1=1, axis2=2), 0.0, atol=1e-12 * np.abs(G).max())


def test_the_warm_up_compiles_what_a_magnet_insertion_then_calls():
    # solvers.fieldload.compile_kernels (the service's worker warm-up) must leave nothing
    # for the first magnet request to compile: an insertion in the built-in magnets' field
    # afterwards adds no signature to any of the compiled kernels
    from solvers import _magnet_kernels as mk
    from solvers.actuators import builtin, home_commands
    from solvers.fieldload import compile_kernels
    from solvers.forward import insert
    from solvers.model import Environment, Tentacle

    compile_kernels(spatial=False)
    # the entry points called from Python: the cylinders' whole evaluation (the stencil, the
    # cel and the differences compiled inside it) and the cylinder field of B alone
    # (PermanentMagnets.field_only through solvers._fields.magnets_b)
    kernels = [mk.cylinders_field, mk.cylinder_local_b]
    before = [list(k.signatures) for k in kernels]
    assert all(before)
    t = Tentacle(n_segments=2)
    home = home_commands()["dual_magnet"]
    mu = np.tile([0.0, t.moment_magnitude], (2, 1))
    insert(t, Environment(), mu, np.stack([home, home]), source=builtin()["dual_magnet"][1])
    assert [list(k.signatures) for k in kernels] == before


def test_the_warm_up_compiles_what_a_3d_magnet_insertion_then_calls():
    # the same in 3-D: after compile_kernels() a 3-D insertion in the magnets' field adds no
    # signature to the cylinders' evaluation nor to the 3-D descent's compiled steps
    from solvers import _descend_kernels as dk
    from solvers import _magnet_kernels as mk
    from solvers.actuators import builtin, home_commands
    from solvers.fieldload import compile_kernels
    from solvers.forward import insert
    from solvers.model import Tentacle
    from solvers.spatial import SpatialEnvironment

    compile_kernels()
    kernels = [mk.cylinders_field, dk.retract, dk.torque_max, dk.add_block_tridiagonal,
               dk.magnets_link_load]
    before = [list(k.signatures) for k in kernels]
    assert all(before)
    t = Tentacle(n_segments=2)
    home = home_commands()["dual_magnet"]
    mu = np.tile([0.0, t.moment_magnitude, 0.0], (2, 1))
    insert(t, SpatialEnvironment(), mu, np.stack([home, home]),
           source=builtin()["dual_magnet"][1])
    assert [list(k.signatures) for k in kernels] == before
