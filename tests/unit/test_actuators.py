"""The built-in actuators (solvers/actuators.py): what docs/sources.md says they are."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest
from scipy.constants import mu_0

from solvers import actuators
from solvers.sources import BoxLimit, Coils, ConeLimit, PermanentMagnets, Source


def test_builtin_names_describe_valid_sources():
    b = actuators.builtin()
    assert {"eight_coil", "eight_coil_dipoles", "dual_magnet"} <= set(b)
    home = actuators.home_commands()
    for name, (desc, src) in b.items():
        assert isinstance(src, Source) and desc
        fa = src.at(home[name], np.array([actuators.WORKSPACE_CENTER_M]))
        assert np.all(np.isfinite(fa.field_t))


def test_eight_coils_sit_on_a_sphere_outside_the_workspace_facing_its_centre():
    _, src = actuators.builtin()["eight_coil"]
    assert isinstance(src, Coils) and src.n_coils == 8
    c0 = np.asarray(actuators.WORKSPACE_CENTER_M)
    elevations = []
    for coil in src.coils:
        r = np.asarray(coil.center_m) - c0
        assert np.linalg.norm(r) == pytest.approx(actuators.COIL_DISTANCE_M)
        np.testing.assert_allclose(np.asarray(coil.normal), -r / np.linalg.norm(r), atol=1e-15)
        # the winding's nearest point stays outside the workspace sphere
        inner = np.hypot(actuators.COIL_DISTANCE_M, actuators.COIL_RADIUS_M)
        assert inner > actuators.WORKSPACE_RADIUS_M
        elevations.append(np.degrees(np.arcsin(r[1] / np.linalg.norm(r))))
    np.testing.assert_allclose(sorted(elevations), [0] * 4 + [45] * 4, atol=1e-12)


def test_each_coil_gives_the_on_axis_loop_field_at_the_centre():
    _, src = actuators.builtin()["eight_coil"]
    A, _, _ = src.per_ampere(np.array([actuators.WORKSPACE_CENTER_M]), curvature=False)
    a, d, N = actuators.COIL_RADIUS_M, actuators.COIL_DISTANCE_M, actuators.COIL_TURNS
    expected = mu_0 * N * a**2 / (2 * (a**2 + d**2) ** 1.5)  # [T/A] on the axis
    for c, coil in enumerate(src.coils):
        # components the symmetry makes zero hold to round-off of the field's magnitude
        np.testing.assert_allclose(
            A[0, :, c], expected * np.asarray(coil.normal), rtol=1e-12, atol=1e-14 * expected
        )


def test_eight_coils_make_20_mT_in_every_direction_within_their_limits():
    _, src = actuators.builtin()["eight_coil"]
    A, _, _ = src.per_ampere(np.array([actuators.WORKSPACE_CENTER_M]), curvature=False)
    rng = np.random.default_rng(0)
    for u in rng.normal(size=(20, 3)):
        u /= np.linalg.norm(u)
        # the currents of least peak for 20 mT along u, a small convex problem
        current_var = cp.Variable(8)
        cp.Problem(
            cp.Minimize(cp.norm(current_var, "inf")), [A[0] @ current_var == 0.02 * u]
        ).solve()
        current = current_var.value
        for lim in src.limits(np.zeros(8)):
            assert isinstance(lim, BoxLimit | ConeLimit)
            assert lim.violation(current) <= 1e-6, (lim.name, u)  # solver tolerance
        np.testing.assert_allclose(A[0] @ current, 0.02 * u, atol=1e-9)


def test_dual_magnet_home_poses_lie_in_their_boxes_and_add_up_along_minus_x():
    _, src = actuators.builtin()["dual_magnet"]
    assert isinstance(src, PermanentMagnets) and src.n_magnets == 2
    home = actuators.home_commands()["dual_magnet"]
    for lim in src.limits(home):
        if isinstance(lim, BoxLimit):
            assert lim.violation(np.zeros(12)) <= 0.0
    B = src.at(home, np.array([actuators.WORKSPACE_CENTER_M])).field_t[0]
    assert B[0] < -1e-3 and abs(B[1]) < 1e-12 * abs(B[0]) + 1e-15
    one = PermanentMagnets(src.magnets[:1]).at(home[:1], np.array([actuators.WORKSPACE_CENTER_M]))
    # mirror-symmetric pair (the components that vanish by symmetry are round-off)
    np.testing.assert_allclose(B, 2 * one.field_t[0], rtol=1e-9, atol=1e-12 * abs(B[0]))
