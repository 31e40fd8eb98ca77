"""Field sources: fields against independent truths, every derivative against differences.

Truths used: the on-axis field of a loop and of an axially magnetised cylinder (closed
forms), a point dipole's field (closed form) against a small loop and a small magnet of the
same moment, magpylib's own dipole and magnet objects, Maxwell's equations away from sources
(curl B = 0 and div B = 0: a symmetric, trace-free gradient and a fully symmetric, trace-free
curvature; for coils, since a magnet's derivatives are completed by them), linearity in the
currents, and the invariance of a magnet's field under rigid motions.
"""

from __future__ import annotations

import math

import magpylib as magpy
import numpy as np
import pytest
from scipy.constants import mu_0
from scipy.spatial.transform import Rotation

from solvers import _fields
from solvers.errors import ProblemError
from solvers.sources import (
    BoxLimit,
    ClearanceLimit,
    Coils,
    ConeLimit,
    DipoleCoil,
    LoopCoil,
    Magnet,
    PermanentMagnets,
    Source,
    Uniform,
    magnet_poses,
)


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    """Largest per-point relative difference (Frobenius over the trailing axes)."""
    a2, b2 = a.reshape(len(a), -1), b.reshape(len(b), -1)
    return float(np.max(np.linalg.norm(a2 - b2, axis=1) / np.linalg.norm(b2, axis=1)))


def _shell(rng: np.random.Generator, n: int, r_min: float, r_max: float, center=(0, 0, 0)):
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.asarray(center) + d * rng.uniform(r_min, r_max, size=(n, 1))


def _eight_coils() -> Coils:
    """Eight loops on a sphere of radius 0.15 m pointing at its centre, plus one calibrated coil."""
    coils: list[LoopCoil | DipoleCoil] = []
    for k in range(8):
        theta = math.acos(1 - 2 * (k + 0.5) / 8)
        phi = k * math.pi * (3 - math.sqrt(5))
        n = np.array(
            [math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), math.cos(theta)]
        )
        coils.append(
            LoopCoil(
                center_m=tuple(0.15 * n),
                normal=tuple(-n),
                radius_m=0.05,
                turns=200,
                resistance_ohm=1.5 + 0.1 * k,
            )
        )
    return Coils(coils, max_current_a=10.0, max_power_w=500.0)


def _mixed_coils() -> Coils:
    return Coils(
        [
            LoopCoil(
                center_m=(0.02, -0.01, 0.12), normal=(0.2, -0.1, -1.0), radius_m=0.04, turns=50
            ),
            DipoleCoil(
                dipoles=(
                    ((0.13, 0.01, 0.0), (-0.3, 0.02, 0.01)),
                    ((0.15, -0.02, 0.01), (-0.2, 0.05, 0.0)),
                )
            ),
            LoopCoil(
                center_m=(-0.1, 0.05, -0.03), normal=(1.0, 0.0, 0.3), radius_m=0.06, turns=120
            ),
        ]
    )


def _magnets() -> PermanentMagnets:
    return PermanentMagnets(
        [
            Magnet(
                shape="cylinder",
                dimensions_m=(0.03, 0.02),
                remanence_t=1.3,
                workspace_min_m=(-0.3, -0.3, 0.05),
                workspace_max_m=(0.3, 0.3, 0.4),
                min_distance_m=0.02,
            ),
            Magnet(shape="cuboid", dimensions_m=(0.02, 0.03, 0.025), remanence_t=1.2),
        ]
    )


def _magnet_command() -> np.ndarray:
    q1 = np.roll(Rotation.from_rotvec([0.3, -0.2, 0.1]).as_quat(), 1)
    q2 = np.roll(Rotation.from_rotvec([-1.0, 0.4, 0.7]).as_quat(), 1)
    return magnet_poses([[0.01, -0.02, 0.12], [-0.1, 0.06, 0.0]], [q1, q2])


def _workspace_points(rng: np.random.Generator, n: int = 40) -> np.ndarray:
    return rng.uniform(-0.04, 0.04, size=(n, 3))


# ------------------------------------------------------------------ protocol
def test_every_source_implements_the_protocol():
    for s in (Uniform(), _eight_coils(), _magnets()):
        assert isinstance(s, Source)


# ------------------------------------------------------------------ uniform
def test_uniform_field_is_the_command_with_zero_gradient_and_identity_jacobian():
    rng = np.random.default_rng(0)
    P = rng.normal(size=(17, 3))
    b = np.array([0.01, -0.004, 0.002])
    src = Uniform(max_field_t=0.02)
    f = src.at(b, P)
    np.testing.assert_array_equal(f.field_t, np.tile(b, (17, 1)))
    assert not np.any(f.gradient_t_per_m) and not np.any(f.curvature_t_per_m2)
    np.testing.assert_array_equal(f.force_n(rng.normal(size=(17, 3))), np.zeros((17, 3)))
    J = src.command_jacobian(b, P)
    np.testing.assert_array_equal(J.field, np.tile(np.eye(3), (17, 1, 1)))
    assert not np.any(J.gradient)
    (cone,) = src.limits(b)
    assert isinstance(cone, ConeLimit)
    # the step that takes |B| to exactly 20 mT sits on the cone
    step = b * (0.02 / np.linalg.norm(b) - 1)
    assert abs(cone.violation(step)) < 1e-15
    assert cone.violation(2 * step) > 0 > cone.violation(0.5 * step)


# ------------------------------------------------------------------ loops: truths
def test_loop_on_axis_field_and_gradient_match_the_closed_form():
    radius, turns, current = 0.05, 30, 2.5
    n = np.array([0.3, -0.5, 0.8])
    n /= np.linalg.norm(n)
    center = np.array([0.01, 0.02, -0.03])
    coils = Coils([LoopCoil(center_m=tuple(center), normal=tuple(n), radius_m=radius, turns=turns)])
    z = np.linspace(-0.3, 0.3, 13)
    f = coils.at(np.array([current]), center + z[:, None] * n)
    NI = turns * current
    bz = mu_0 * NI * radius**2 / (2 * (radius**2 + z**2) ** 1.5)
    dbz = -3 * mu_0 * NI * radius**2 * z / (2 * (radius**2 + z**2) ** 2.5)
    np.testing.assert_allclose(f.field_t, bz[:, None] * n, rtol=1e-12, atol=1e-18)
    # on the axis, G = dBz/dz (n n^T - (I - n n^T) / 2): the axial derivative and div B = 0
    expected_G = dbz[:, None, None] * (1.5 * np.outer(n, n) - 0.5 * np.eye(3))
    np.testing.assert_allclose(
        f.gradient_t_per_m, expected_G, rtol=1e-11, atol=1e-14 * np.abs(dbz).max()
    )


def test_loop_quadrature_field_agrees_with_magpylib_to_round_off():
    # the quadrature's B is an independent implementation; its agreement with magpylib's
    # elliptic integrals at points near and far from the wire vouches for its G and H
    rng = np.random.default_rng(1)
    center, a = np.array([0.01, -0.02, 0.03]), 0.08
    frame = _fields.frame_from_normal(np.array([0.3, 0.2, 1.0]))
    P = center + rng.normal(size=(300, 3)) * 0.1
    n = _fields.loop_nodes(center, frame, a, P)
    B, _, _ = _fields.loop_field_quadrature(center, frame, a, P, n)
    assert _rel(B, _fields.loop_field_magpylib(center, frame, a, P)) < 1e-12


def test_loop_fields_from_magpylibs_core_function_equal_its_object_api():
    # Coils calls magpylib.core.current_circle_Hfield in each loop's cylindrical frame; the
    # object API (magpylib.current.Circle) does its own frames: they must agree, on the axes too
    rng = np.random.default_rng(17)
    centers = rng.normal(size=(3, 3)) * 0.1
    frames = np.array([_fields.frame_from_normal(rng.normal(size=3)) for _ in range(3)])
    radii = np.array([0.03, 0.05, 0.08])
    P = np.vstack([rng.normal(size=(40, 3)) * 0.1, centers[0] + 0.02 * frames[0][:, 2]])
    batched = _fields.loops_field_magpylib(centers, frames, radii, P)
    for c in range(3):
        ref = _fields.loop_field_magpylib(centers[c], frames[c], radii[c], P)
        np.testing.assert_allclose(batched[c], ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())


def test_loop_quadrature_is_converged_in_its_node_count():
    rng = np.random.default_rng(2)
    center, a = np.zeros(3), 0.05
    frame = np.eye(3)
    # includes points 1 mm from the wire, where the node count is largest
    P = np.vstack([_shell(rng, 50, 0.0, 0.2), [[0.051, 0.0, 0.0], [0.0, 0.05, 0.001]]])
    n = _fields.loop_nodes(center, frame, a, P)
    _, G1, H1 = _fields.loop_field_quadrature(center, frame, a, P, n)
    _, G2, H2 = _fields.loop_field_quadrature(center, frame, a, P, 2 * n)
    assert _rel(G1, G2) < 1e-12 and _rel(H1, H2) < 1e-12


def test_dipole_far_field_equals_a_small_loop_of_the_same_moment():
    a, current = 1e-3, 3.0
    n = np.array([0.0, 0.6, 0.8])
    loop = Coils([LoopCoil(center_m=(0, 0, 0), normal=tuple(n), radius_m=a)])
    dip = Coils([DipoleCoil(dipoles=(((0.0, 0.0, 0.0), tuple(math.pi * a**2 * n)),))])
    rng = np.random.default_rng(3)
    P = _shell(rng, 30, 0.2, 0.3)  # r / a >= 200: the loop's quadrupole-free correction ~ (a/r)^2
    fl, fd = loop.at(np.array([current]), P), dip.at(np.array([current]), P)
    assert _rel(fl.field_t, fd.field_t) < 1e-4
    assert _rel(fl.gradient_t_per_m, fd.gradient_t_per_m) < 1e-4
    assert _rel(fl.curvature_t_per_m2, fd.curvature_t_per_m2) < 1e-4


def test_calibrated_coil_field_agrees_with_magpylib_dipoles():
    rng = np.random.default_rng(4)
    pos, mom = rng.normal(size=(3, 3)) * 0.02, rng.normal(size=(3, 3))
    coil = Coils(
        [DipoleCoil(dipoles=tuple((tuple(p), tuple(m)) for p, m in zip(pos, mom, strict=True)))]
    )
    P = _shell(rng, 50, 0.08, 0.2)
    ref = sum(
        magpy.misc.Dipole(moment=m, position=p).getB(P) for p, m in zip(pos, mom, strict=True)
    )
    assert _rel(coil.at(np.array([1.0]), P).field_t, ref) < 1e-13


# ------------------------------------------------------------------ magnets: truths
def test_cylinder_on_axis_field_gradient_and_curvature_match_the_closed_form():
    R, h, Br = 0.01, 0.02, 1.3
    mags = PermanentMagnets([Magnet(shape="cylinder", dimensions_m=(2 * R, h), remanence_t=Br)])
    z = np.linspace(0.012, 0.2, 30)
    f = mags.at(magnet_poses([0, 0, 0], [1, 0, 0, 0]), np.c_[0 * z, 0 * z, z])
    a1, a2 = z + h / 2, z - h / 2
    bz = Br / 2 * (a1 / np.hypot(R, a1) - a2 / np.hypot(R, a2))
    dbz = Br / 2 * (R**2 / np.hypot(R, a1) ** 3 - R**2 / np.hypot(R, a2) ** 3)
    d2bz = Br / 2 * (-3 * a1 * R**2 / np.hypot(R, a1) ** 5 + 3 * a2 * R**2 / np.hypot(R, a2) ** 5)
    np.testing.assert_allclose(f.field_t[:, 2], bz, rtol=1e-10)
    np.testing.assert_allclose(f.gradient_t_per_m[:, 2, 2], dbz, rtol=1e-7)
    np.testing.assert_allclose(f.curvature_t_per_m2[:, 2, 2, 2], d2bz, rtol=1e-5)


@pytest.mark.parametrize(
    ("shape", "dims", "volume"),
    [
        ("cylinder", (0.004, 0.003), math.pi * 0.002**2 * 0.003),
        ("cuboid", (0.003, 0.004, 0.002), 2.4e-8),
    ],
)
def test_magnet_far_field_equals_a_dipole_of_its_moment(shape, dims, volume):
    Br = 1.4
    q = np.roll(Rotation.from_rotvec([0.4, 0.9, -0.3]).as_quat(), 1)
    x0 = np.array([0.01, 0.0, -0.02])
    mags = PermanentMagnets([Magnet(shape=shape, dimensions_m=dims, remanence_t=Br)])
    moment = Br * volume / mu_0 * _fields.quat_to_matrix(q)[:, 2]
    rng = np.random.default_rng(5)
    P = _shell(rng, 30, 0.25, 0.35, center=x0)  # r / size ~ 100: multipole terms ~ 1e-4
    f = mags.at(magnet_poses(x0, q), P)
    B, G, H = _fields.dipole_field(x0[None], moment[None], P)
    assert _rel(f.field_t, B) < 3e-4
    assert _rel(f.gradient_t_per_m, G) < 3e-4
    assert _rel(f.curvature_t_per_m2, H) < 1e-3


def test_magnet_field_moves_rigidly_with_its_pose():
    # B(p; x0, R) = R B0(R^T (p - x0)): checks the quaternion order [w, x, y, z] and the frames
    rng = np.random.default_rng(6)
    base = PermanentMagnets(
        [Magnet(shape="cuboid", dimensions_m=(0.02, 0.01, 0.03), remanence_t=1.0)]
    )
    rot = Rotation.from_rotvec([0.0, 0.0, 0.0]) * Rotation.from_euler("xyz", [0.5, -1.0, 2.0])
    x0 = np.array([0.02, -0.01, 0.05])
    P0 = _shell(rng, 20, 0.05, 0.1)
    f0 = base.at(magnet_poses([0, 0, 0], [1, 0, 0, 0]), P0)
    R = rot.as_matrix()
    f = base.at(magnet_poses(x0, np.roll(rot.as_quat(), 1)), x0 + P0 @ R.T)
    assert _rel(f.field_t, f0.field_t @ R.T) < 1e-12
    G_rot = np.einsum("ia,nab,jb->nij", R, f0.gradient_t_per_m, R)
    assert _rel(f.gradient_t_per_m, G_rot) < 1e-6


# ------------------------------------------------------------------ Maxwell away from sources
# (coils only: a magnet's G and H are built from their x and y derivatives *by* curl B = 0 and
# div B = 0, so for magnets the check could not fail; their z derivatives are checked against
# central differences along z below instead)
def test_curl_and_divergence_vanish_away_from_sources():
    rng = np.random.default_rng(7)
    P = _workspace_points(rng)
    src, command = _mixed_coils(), np.array([3.0, -2.0, 5.0])
    f = src.at(command, P)
    G, H = f.gradient_t_per_m, f.curvature_t_per_m2
    scale_g = np.linalg.norm(G.reshape(len(G), -1), axis=1)
    scale_h = np.linalg.norm(H.reshape(len(H), -1), axis=1)
    # curl B = 0: G symmetric; div B = 0: trace G = 0; and their derivatives for H
    assert np.max(np.linalg.norm(G - G.transpose(0, 2, 1), axis=(1, 2)) / scale_g) < 1e-12
    assert np.max(np.abs(np.trace(G, axis1=1, axis2=2)) / scale_g) < 1e-12
    for perm in ((0, 2, 1, 3), (0, 3, 2, 1), (0, 1, 3, 2)):
        asym = np.linalg.norm((H - H.transpose(perm)).reshape(len(H), -1), axis=1)
        assert np.max(asym / scale_h) < 1e-12
    assert np.max(np.linalg.norm(np.einsum("nijj->ni", H), axis=1) / scale_h) < 1e-12


def _object_field(magnet: Magnet, pose: np.ndarray, P: np.ndarray) -> np.ndarray:
    """B (N, 3) [T] of magpylib's own object for the magnet (not the core-function kernel)."""
    w, x, y, z = pose[3:] / np.linalg.norm(pose[3:])
    cls = magpy.magnet.Cylinder if magnet.shape == "cylinder" else magpy.magnet.Cuboid
    body = cls(
        polarization=(0.0, 0.0, magnet.remanence_t),
        dimension=tuple(magnet.dimensions_m),
        position=tuple(pose[:3]),
        orientation=Rotation.from_quat([x, y, z, w]),
    )
    return np.asarray(body.getB(P), dtype=np.float64).reshape(-1, 3)


def test_magnet_field_is_magpylibs_objects_field_and_z_derivatives_match_differences():
    # the kernel calls magpylib's core functions in each magnet's frame, differences only in
    # x and y and completes G, H by Maxwell: B against magpylib's objects, and every
    # derivative (z included) against central differences of the objects' field
    mags, command = _magnets(), _magnet_command()
    P = _workspace_points(np.random.default_rng(17), 30)
    ref = sum(_object_field(m, pose, P) for m, pose in zip(mags.magnets, command, strict=True))
    f = mags.at(command, P)
    assert _rel(f.field_t, ref) < 1e-12
    h = 1e-6
    G_fd = np.stack(
        [
            sum(
                _object_field(m, pose, P + h * e) - _object_field(m, pose, P - h * e)
                for m, pose in zip(mags.magnets, command, strict=True)
            )
            / (2 * h)
            for e in np.eye(3)
        ],
        axis=-1,
    )
    assert _rel(f.gradient_t_per_m[:, :, 2], G_fd[:, :, 2]) < 1e-7
    assert _rel(f.gradient_t_per_m, G_fd) < 1e-7


def test_magnet_derivatives_stay_accurate_next_to_an_edge():
    # the edges are where a magnet's field is singular: the difference steps scale with the
    # distance to the surface, so points 0.2-2 mm from an edge of a 4 cm magnet keep G and H
    # (z derivatives included) to central differences of magpylib's object with steps of
    # 1e-4 of that distance
    magnet = Magnet(shape="cuboid", dimensions_m=(0.04, 0.04, 0.01), remanence_t=1.3)
    mags = PermanentMagnets([magnet])
    pose = magnet_poses([0, 0, 0], [1, 0, 0, 0])
    rng = np.random.default_rng(14)
    P = np.c_[
        0.02 + rng.uniform(2e-4, 2e-3, 50),
        rng.uniform(-0.02, 0.02, 50),
        0.005 + rng.uniform(2e-4, 2e-3, 50),
    ]
    f = mags.at(pose, P)
    h = 1e-4 * mags.surface_distance(pose, P)[0][0][:, None]
    G_fd = np.stack(
        [(_object_field(magnet, pose[0], P + h * e) - _object_field(magnet, pose[0], P - h * e))
         / (2 * h) for e in np.eye(3)],
        axis=-1,
    )
    H_fd = np.stack(
        [(mags.at(pose, P + h * e, curvature=False).gradient_t_per_m
          - mags.at(pose, P - h * e, curvature=False).gradient_t_per_m) / (2 * h)[:, :, None]
         for e in np.eye(3)],
        axis=-1,
    )
    scale_g = np.linalg.norm(G_fd, axis=(1, 2))
    scale_h = np.linalg.norm(H_fd.reshape(len(P), -1), axis=1)
    err_g = np.linalg.norm(f.gradient_t_per_m - G_fd, axis=(1, 2)) / scale_g
    err_h = np.linalg.norm((f.curvature_t_per_m2 - H_fd).reshape(len(P), -1), axis=1) / scale_h
    assert np.max(err_g) < 1e-6
    assert np.max(err_h) < 1e-4


# ------------------------------------------------------------------ derivatives vs differences
def _central(fun, P: np.ndarray, h: float) -> np.ndarray:
    return np.stack([(fun(P + h * e) - fun(P - h * e)) / (2 * h) for e in np.eye(3)], axis=-1)


@pytest.mark.parametrize(
    ("name", "tol_g", "tol_h"), [("coils", 1e-8, 1e-7), ("magnets", 1e-7, 1e-4)]
)
def test_spatial_derivatives_match_central_differences(name, tol_g, tol_h):
    rng = np.random.default_rng(8)
    P = _workspace_points(rng)
    if name == "coils":
        src, command = _mixed_coils(), np.array([3.0, -2.0, 5.0])
    else:
        src, command = _magnets(), _magnet_command()
    f = src.at(command, P)
    h = 1e-6  # 1 um on fields that vary over ~ 5 cm
    G_fd = _central(lambda Q: src.at(command, Q, curvature=False).field_t, P, h)
    H_fd = _central(lambda Q: src.at(command, Q, curvature=False).gradient_t_per_m, P, h)
    assert _rel(f.gradient_t_per_m, G_fd) < tol_g
    assert _rel(f.curvature_t_per_m2, H_fd) < tol_h


def test_force_is_the_gradient_of_the_dipole_energy():
    # F = grad (m . B): what the model's gradient forces will use
    rng = np.random.default_rng(15)
    P = _workspace_points(rng, 10)
    m = rng.normal(size=(10, 3)) * 1e-3
    for src, command in (
        (_mixed_coils(), np.array([3.0, -2.0, 5.0])),
        (_magnets(), _magnet_command()),
    ):
        F = src.at(command, P, curvature=False).force_n(m)
        h = 1e-6
        F_fd = np.stack(
            [
                (
                    np.einsum("ni,ni->n", m, src.at(command, P + h * e, curvature=False).field_t)
                    - np.einsum("ni,ni->n", m, src.at(command, P - h * e, curvature=False).field_t)
                )
                / (2 * h)
                for e in np.eye(3)
            ],
            axis=1,
        )
        assert _rel(F, F_fd) < 1e-6


def test_planar_parts_and_what_the_plane_leaves_out():
    # a loop in the plane z = 0 about the z axis: in that plane its field is purely along z,
    # so the planar model sees nothing, and the warning must report all of it
    coils = Coils([LoopCoil(center_m=(0.0, 0.0, 0.0), normal=(0, 0, 1), radius_m=0.1, turns=10)])
    P = np.array([[0.02, 0.01, 0.0], [-0.03, 0.0, 0.0]])
    f = coils.at(np.array([5.0]), P)
    B2, G2, H2 = f.in_plane()
    assert B2.shape == (2, 2) and G2.shape == (2, 2, 2) and H2.shape == (2, 2, 2, 2)
    np.testing.assert_allclose(B2, 0.0, atol=1e-18)
    m = np.array([[1e-3, 0.0], [0.0, 2e-3]])
    bz, fz = f.out_of_plane(m)
    assert bz == pytest.approx(np.max(np.abs(f.field_t[:, 2])), rel=1e-15) and bz > 1e-5
    # in-plane moments feel F_z = m_x dB_x/dz + m_y dB_y/dz, which a loop makes off its axis
    expected = np.abs(np.einsum("ni,ni->n", m, f.gradient_t_per_m[:, :2, 2])).max()
    assert fz == pytest.approx(expected, rel=1e-12) and fz > 0


def test_energy_hessian_of_a_link_from_gradient_and_curvature_matches_differences():
    # docs/sources.md's Hessian of E(q) = -m(q) . B(c(q)) for one link pivoting by theta
    # about a pivot that slides by s along x: what the model will assemble per link
    L, mu, alpha = 0.014, 2e-3, 0.4
    coils, current = _mixed_coils(), np.array([3.0, -2.0, 5.0])

    def parts(q):
        th, s = q
        e = np.array([math.cos(th), math.sin(th), 0.0])
        n = np.array([-math.sin(th), math.cos(th), 0.0])
        c = np.array([s, 0.0, 0.0]) + 0.5 * L * e
        m = mu * np.array([math.cos(th + alpha), math.sin(th + alpha), 0.0])
        dm = [mu * np.array([-math.sin(th + alpha), math.cos(th + alpha), 0.0]), np.zeros(3)]
        dc = [0.5 * L * n, np.array([1.0, 0.0, 0.0])]
        ddm = np.zeros((2, 2, 3))
        ddm[0, 0] = -m
        ddc = np.zeros((2, 2, 3))
        ddc[0, 0] = -0.5 * L * e
        return c, m, dm, dc, ddm, ddc

    def energy(q):
        c, m, *_ = parts(q)
        return -float(m @ coils.at(current, c[None], curvature=False).field_t[0])

    q0 = np.array([0.3, 0.01])
    c, m, dm, dc, ddm, ddc = parts(q0)
    f = coils.at(current, c[None])
    B, G, H = f.field_t[0], f.gradient_t_per_m[0], f.curvature_t_per_m2[0]
    hess = np.empty((2, 2))
    for a in range(2):
        for b in range(2):
            hess[a, b] = -(
                ddm[a, b] @ B
                + dm[a] @ G @ dc[b]
                + dm[b] @ G @ dc[a]
                + np.einsum("i,ijk,j,k->", m, H, dc[a], dc[b])
                + m @ G @ ddc[a, b]
            )
    h = 1e-5
    fd = np.empty((2, 2))
    for a in range(2):
        for b in range(2):
            ea, eb = h * np.eye(2)[a], h * np.eye(2)[b]
            fd[a, b] = (
                energy(q0 + ea + eb)
                - energy(q0 + ea - eb)
                - energy(q0 - ea + eb)
                + energy(q0 - ea - eb)
            ) / (4 * h * h)
    np.testing.assert_allclose(hess, fd, rtol=1e-5, atol=1e-5 * np.abs(hess).max())


def test_coil_field_is_linear_in_the_currents_and_superposes():
    rng = np.random.default_rng(9)
    P = _workspace_points(rng)
    coils = _mixed_coils()
    I1, I2 = rng.normal(size=3) * 4, rng.normal(size=3) * 4
    f1, f2, f12 = coils.at(I1, P), coils.at(I2, P), coils.at(2 * I1 - 3 * I2, P)
    for a, b, c in (
        (f1.field_t, f2.field_t, f12.field_t),
        (f1.gradient_t_per_m, f2.gradient_t_per_m, f12.gradient_t_per_m),
        (f1.curvature_t_per_m2, f2.curvature_t_per_m2, f12.curvature_t_per_m2),
    ):
        np.testing.assert_allclose(c, 2 * a - 3 * b, rtol=1e-12, atol=1e-12 * np.abs(c).max())
    # the set's field is the sum of each coil alone
    alone = sum(Coils([coil]).at(I1[c : c + 1], P).field_t for c, coil in enumerate(coils.coils))
    np.testing.assert_allclose(f1.field_t, alone, rtol=1e-13, atol=1e-13 * np.abs(alone).max())
    J = coils.command_jacobian(I1, P)
    np.testing.assert_allclose(J.field @ I1, f1.field_t, rtol=1e-13, atol=1e-20)
    np.testing.assert_allclose(J.gradient @ I1, f1.gradient_t_per_m, rtol=1e-13, atol=1e-20)


def test_coil_command_jacobian_matches_differences_in_the_currents():
    rng = np.random.default_rng(10)
    P = _workspace_points(rng)
    coils = _mixed_coils()
    current = rng.normal(size=3)
    J = coils.command_jacobian(current, P)
    for c in range(3):
        e = np.eye(3)[c]
        dB = (coils.at(current + e, P).field_t - coils.at(current - e, P).field_t) / 2
        dG = (
            coils.at(current + e, P).gradient_t_per_m - coils.at(current - e, P).gradient_t_per_m
        ) / 2
        assert _rel(J.field[..., c], dB) < 1e-12
        assert _rel(J.gradient[..., c], dG) < 1e-12


def test_magnet_pose_jacobian_matches_differences_in_position_and_rotation():
    rng = np.random.default_rng(11)
    P = _workspace_points(rng)
    mags = _magnets()
    command = _magnet_command()
    J = mags.command_jacobian(command, P)

    def diff(t: int, h: float):
        e = np.zeros(mags.tangent_size)
        e[t] = h
        fp = mags.at(mags.retract(command, e), P, curvature=False)
        fm = mags.at(mags.retract(command, -e), P, curvature=False)
        return (fp.field_t - fm.field_t) / (2 * h), (fp.gradient_t_per_m - fm.gradient_t_per_m) / (
            2 * h
        )

    for t in range(mags.tangent_size):
        dB, _ = diff(t, 1e-6)  # [m] or [rad]
        # (relative to the largest entry: w x B and G (w x r) nearly cancel at some points)
        assert np.abs(J.field[..., t] - dB).max() / np.abs(dB).max() < 1e-6, t
        # G is itself a difference quotient (relative noise ~ 1e-9), so its pose derivative
        # is differenced with a larger step; the curvature behind dG is good to ~ 1e-5
        _, dG = diff(t, 1e-4)
        assert np.abs(J.gradient[..., t] - dG).max() / np.abs(dG).max() < 1e-4, t


def test_retract_composes_rotations_in_the_world_frame():
    mags = PermanentMagnets([Magnet(shape="cylinder", dimensions_m=(0.01, 0.01), remanence_t=1.0)])
    start = magnet_poses([0.0, 0.0, 0.1], [1, 0, 0, 0])
    turned = mags.retract(start, np.array([0.0, 0.01, 0.0, math.pi / 2, 0.0, 0.0]))
    np.testing.assert_allclose(turned[0, :3], [0.0, 0.01, 0.1])
    # a quarter turn about world x takes the magnet's axis from +z to -y
    np.testing.assert_allclose(_fields.quat_to_matrix(turned[0, 3:])[:, 2], [0, -1, 0], atol=1e-15)


# ------------------------------------------------------------------ limits
def test_coil_limits_are_the_current_box_and_the_power_cone():
    coils = _eight_coils()
    rng = np.random.default_rng(12)
    current = rng.uniform(-5, 5, size=8)
    box, cone = coils.limits(current)
    assert isinstance(box, BoxLimit) and isinstance(cone, ConeLimit)
    step = rng.normal(size=8)
    new = current + step
    assert math.isclose(box.violation(step), np.max(np.abs(new)) - 10.0, rel_tol=1e-12)
    # the cone's squared norm is the power at the new currents
    power = sum(c.resistance_ohm * i**2 for c, i in zip(coils.coils, new, strict=True))
    assert math.isclose((cone.violation(step) + cone.bound) ** 2, power, rel_tol=1e-12)
    assert math.isclose(coils.power_w(new), power, rel_tol=1e-12)


def test_coil_limits_become_cvxpy_constraints_that_the_solution_keeps():
    # how a subproblem uses them: delta is the variable, each limit one constraint
    cp = pytest.importorskip("cvxpy")
    coils = _eight_coils()
    rng = np.random.default_rng(16)
    P = _workspace_points(rng, 5)
    current = rng.uniform(-2, 2, size=8)
    A = coils.command_jacobian(current, P).field.reshape(-1, 8)  # [T/A]
    target = np.tile([0.0, 0.0, 0.05], 5)  # 50 mT everywhere: more than the limits allow
    delta = cp.Variable(8)
    constraints = []
    for lim in coils.limits(current):
        if isinstance(lim, BoxLimit):
            constraints += [delta[lim.indices] >= lim.lower, delta[lim.indices] <= lim.upper]
        else:
            constraints.append(cp.norm(lim.A @ delta + lim.b, 2) <= lim.bound)
    problem = cp.Problem(cp.Minimize(cp.sum_squares(A @ (current + delta) - target)), constraints)
    problem.solve(solver=cp.CLARABEL)
    assert problem.status == "optimal"
    step = np.asarray(delta.value)
    # the limits bind (the target is out of reach) and are kept, by the limits' own check
    assert max(lim.violation(step) for lim in coils.limits(current)) < 1e-6
    assert max(lim.violation(step) for lim in coils.limits(current)) > -1e-3
    # and the field the new currents make is what the linear model predicted, exactly
    f = coils.at(coils.retract(current, step), P)
    np.testing.assert_allclose(f.field_t.ravel(), A @ (current + step), rtol=1e-12, atol=1e-15)


def test_magnet_limits_box_the_centre_and_name_the_clearance():
    mags = _magnets()
    command = _magnet_command()
    limits = mags.limits(command)
    box = next(lim for lim in limits if isinstance(lim, BoxLimit))
    clear = [lim for lim in limits if isinstance(lim, ClearanceLimit)]
    assert [c.magnet for c in clear] == [0, 1] and clear[0].min_distance_m == 0.02
    step = np.zeros(12)
    step[2] = 0.4 - command[0, 2]  # centre moved exactly onto the box's top
    assert abs(box.violation(step)) < 1e-15
    step[2] += 1e-3
    assert math.isclose(box.violation(step), 1e-3, rel_tol=1e-9)


def test_surface_distance_and_its_pose_jacobian():
    mags = _magnets()
    command = magnet_poses([[0, 0, 0], [0.5, 0, 0]], [[1, 0, 0, 0], [1, 0, 0, 0]])
    # cylinder of radius 15 mm, half height 10 mm at the origin; cuboid half sides 10, 15, 12.5 mm
    P = np.array([[0.0, 0.0, 0.05], [0.03, 0.04, 0.0], [0.025, 0.0, 0.02], [0.5, 0.0, 0.1]])
    d, _ = mags.surface_distance(command, P)
    np.testing.assert_allclose(d[0, :3], [0.04, 0.035, math.hypot(0.01, 0.01)], rtol=1e-12)
    np.testing.assert_allclose(d[1, 3], 0.1 - 0.0125, rtol=1e-12)
    command = _magnet_command()
    rng = np.random.default_rng(13)
    P = _workspace_points(rng)
    d, jac = mags.surface_distance(command, P)
    h = 1e-7
    for t in range(12):
        e = np.zeros(12)
        e[t] = h
        fd = (
            mags.surface_distance(mags.retract(command, e), P)[0]
            - mags.surface_distance(mags.retract(command, -e), P)[0]
        ) / (2 * h)
        np.testing.assert_allclose(jac[..., t], fd, atol=1e-7)


# ------------------------------------------------------------------ bad input
def test_bad_input_raises_problem_errors_that_say_where():
    with pytest.raises(ProblemError, match="radius_m") as e:
        Coils([LoopCoil(center_m=(0, 0, 0), normal=(0, 0, 1), radius_m=-1.0)])
    assert e.value.location == ("coils", 0, "radius_m")
    with pytest.raises(ProblemError, match="resistance_ohm") as e:
        Coils([LoopCoil(center_m=(0, 0, 0), normal=(0, 0, 1), radius_m=0.1)], max_power_w=100.0)
    assert e.value.location == ("coils", 0, "resistance_ohm")
    with pytest.raises(ProblemError, match="normal"):
        Coils([LoopCoil(center_m=(0, 0, 0), normal=(0, 0, 0), radius_m=0.1)])
    coils = _mixed_coils()
    with pytest.raises(ProblemError, match=r"\(N, 3\)"):
        coils.at(np.zeros(3), np.zeros((4, 2)))
    with pytest.raises(ProblemError, match="currents"):
        coils.at(np.zeros(2), np.zeros((4, 3)))
    with pytest.raises(ProblemError, match="currents"):
        coils.at([1.0, [2.0], 3.0], np.zeros((4, 3)))
    with pytest.raises(ProblemError, match="points"):
        coils.at(np.zeros(3), [[0.0, 0.0, 0.0], [1.0]])
    with pytest.raises(ProblemError, match="finite"):
        coils.at(np.array([1.0, np.nan, 0.0]), np.zeros((4, 3)))
    with pytest.raises(ProblemError, match="wire"):
        Coils([LoopCoil(center_m=(0, 0, 0), normal=(0, 0, 1), radius_m=0.1)]).at(
            np.ones(1), np.array([[0.1, 0.0, 0.0]])
        )
    with pytest.raises(ProblemError, match="dimensions_m"):
        Magnet(shape="cylinder", dimensions_m=(0.01, 0.01, 0.01), remanence_t=1.0)
    mags = _magnets()
    with pytest.raises(ProblemError, match="inside magnet 0"):
        mags.at(_magnet_command(), np.array([[0.01, -0.02, 0.12]]))
    with pytest.raises(ProblemError, match="shape"):
        mags.at(np.zeros((2, 6)), np.zeros((1, 3)))


def test_coil_set_fields_equal_magpylib_circles_and_the_per_loop_quadrature():
    # Coils.per_ampere takes B, G and H from one compiled pass with a node count per loop:
    # B against magpylib's elliptic integrals (Circle objects, its turns as current), G and H
    # against the per-loop quadrature at its own node count, at points near and far
    rng = np.random.default_rng(21)
    specs = [
        ((0.01, -0.02, 0.03), (0.3, 0.2, 1.0), 0.08, 3),
        ((-0.05, 0.04, 0.0), (1.0, 0.0, 0.2), 0.03, 1),
        ((0.0, 0.0, -0.06), (0.0, 1.0, 1.0), 0.05, 250),
    ]
    coils = Coils([
        LoopCoil(center_m=c, normal=nv, radius_m=a, turns=t) for c, nv, a, t in specs
    ])
    u = _fields.frame_from_normal(np.array(specs[1][1]))[:, 0]
    near = np.array(specs[1][0]) + 0.0315 * u  # 1.5 mm from loop 1's wire, in its plane
    P = np.vstack([rng.normal(size=(60, 3)) * 0.08, near])
    A, GA, HA = coils.per_ampere(P)
    for c, (center, nv, a, t) in enumerate(specs):
        src = magpy.current.Circle(
            current=float(t), diameter=2 * a, position=center,
            orientation=Rotation.from_matrix(_fields.frame_from_normal(np.array(nv))),
        )
        assert _rel(A[..., c], np.asarray(src.getB(P))) < 1e-12
        frame = _fields.frame_from_normal(np.array(nv))
        n = _fields.loop_nodes(np.array(center), frame, a, P)
        _, G, H = _fields.loop_field_quadrature(np.array(center), frame, a, P, n)
        assert _rel(GA[..., c], t * G) < 1e-12 and _rel(HA[..., c], t * H) < 1e-12
    # the compiled node count equals the per-loop one, points on a loop's axis included
    on_axis = np.vstack([P, np.array(specs[0][0]) + 0.02 * _fields.frame_from_normal(
        np.array(specs[0][1]))[:, 2]])
    centers, frames, radii, _ = coils._loop_arrays
    expected = [_fields.loop_nodes(centers[c], frames[c], radii[c], on_axis) for c in range(3)]
    np.testing.assert_array_equal(_fields.loops_nodes(centers, frames, radii, on_axis), expected)


def test_coil_per_ampere_reuses_only_the_same_points_and_is_read_only():
    coils = _mixed_coils()
    rng = np.random.default_rng(22)
    P, Q = rng.normal(size=(5, 3)) * 0.05, rng.normal(size=(5, 3)) * 0.05
    fresh = Coils(coils.coils)  # no cache yet: the reference values
    a1 = coils.per_ampere(P, curvature=False)
    a2 = coils.per_ampere(P)  # curvature asked for: computed, not the cached entry
    assert a2[2] is not None
    a3 = coils.per_ampere(P, curvature=False)  # served by the curvature entry
    b = coils.per_ampere(Q)
    for x, y in zip(a3[:2], fresh.per_ampere(P)[:2], strict=True):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(a1[0], a2[0])
    np.testing.assert_array_equal(b[0], fresh.per_ampere(Q)[0])
    assert not np.array_equal(b[0], a2[0])
    with pytest.raises(ValueError):
        a2[0][0, 0, 0] = 1.0  # a caller cannot corrupt what later calls are served
