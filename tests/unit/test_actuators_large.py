"""The clinical-scale built-in coil system ``eight_coil_large`` (solvers/actuators.py): what
docs/sources.md says it is, checked against truths built here: magpylib ``Circle`` loops
placed from the documented layout, the scale invariance of the Biot-Savart field, the
resistance of the documented wire, and the least-power currents of fields at the
workspace centre (numpy least squares on magpylib's fields, no design code).
"""

from __future__ import annotations

import math

import magpylib as magpy
import numpy as np
import pytest
from scipy.constants import mu_0
from scipy.spatial.transform import Rotation

from solvers import actuators
from solvers.sources import Coils, DipoleCoil, LoopCoil

# the documented geometry (docs/sources.md, "Built-in actuators"), typed here, not imported
CENTRE = np.array([0.0, -0.1, 0.0])  # [m]
DISTANCE, RADIUS, TURNS = 0.3, 0.1, 1000  # [m], [m], 1
WIRE_AREA, RHO_CU = 6e-6, 1.72e-8  # [m^2], [ohm m]
MAX_CURRENT, MAX_POWER = 45.0, 12000.0  # [A], [W]


def _large() -> Coils:
    src = actuators.builtin()["eight_coil_large"][1]
    assert isinstance(src, Coils)
    return src


def _documented_axes() -> np.ndarray:
    """Workspace centre to coil centre: four at elevation 0, azimuths 0-270 degrees about
    the vertical y, four at elevation 45 degrees (towards +y), azimuths 45-315."""
    axes = []
    for elevation, azimuths in ((0.0, (0, 90, 180, 270)), (45.0, (45, 135, 225, 315))):
        e = math.radians(elevation)
        for az in azimuths:
            a = math.radians(az)
            axes.append((math.cos(e) * math.cos(a), math.sin(e), math.cos(e) * math.sin(a)))
    return np.array(axes)


def _magpylib_coils() -> list[magpy.current.Circle]:
    """One magpylib Circle of 1 A-turn x TURNS per coil, axis towards the centre."""
    out = []
    for u in _documented_axes():
        rot, _ = Rotation.align_vectors([-u], [[0.0, 0.0, 1.0]])
        out.append(
            magpy.current.Circle(
                current=float(TURNS), diameter=2 * RADIUS, position=CENTRE + DISTANCE * u,
                orientation=rot,
            )
        )
    return out


def _per_ampere_magpylib(points: np.ndarray) -> np.ndarray:
    """(N, 3, 8) [T/A]: each coil's field per ampere at ``points`` by magpylib."""
    return np.stack(
        [np.asarray(c.getB(points)).reshape(-1, 3) for c in _magpylib_coils()], axis=2
    )


def _workspace_points(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` points uniformly in the 0.12 m workspace sphere."""
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return CENTRE + 0.12 * d * rng.uniform(size=(n, 1)) ** (1 / 3)


def test_the_fields_are_magpylib_circles_placed_as_documented():
    src = _large()
    rng = np.random.default_rng(3)
    points = _workspace_points(rng, 40)
    truth_per_ampere = _per_ampere_magpylib(points)
    for _ in range(3):
        currents = rng.uniform(-MAX_CURRENT, MAX_CURRENT, size=8)
        truth = truth_per_ampere @ currents
        got = src.at(currents, points, curvature=False).field_t
        scale = float(np.linalg.norm(truth, axis=1).max())
        np.testing.assert_allclose(got, truth, rtol=1e-12, atol=1e-12 * scale)


def test_the_geometry_holds_a_02_m_tentacle_and_keeps_the_coils_outside():
    src = _large()
    assert src.n_coils == 8
    assert (src.max_current_a, src.max_power_w) == (MAX_CURRENT, MAX_POWER)
    for coil, u in zip(src.coils, _documented_axes(), strict=True):
        assert isinstance(coil, LoopCoil)
        np.testing.assert_allclose(coil.center_m, CENTRE + DISTANCE * u, atol=1e-15)
        np.testing.assert_allclose(coil.normal, -u, atol=1e-15)
        assert (coil.radius_m, coil.turns) == (RADIUS, TURNS)
        # every winding point is DISTANCE along the axis from the centre: outside the sphere
        assert math.hypot(DISTANCE, RADIUS) > DISTANCE > actuators.LARGE_WORKSPACE_RADIUS_M
    # a straight 0.2 m tentacle hanging from the insertion point along -y, and the insertion
    # point itself, lie inside the workspace sphere with the same 20 mm to spare
    along = np.linspace(0.0, 0.2, 201)[:, None] * np.array([0.0, -1.0, 0.0])
    reach = np.linalg.norm(along - np.asarray(actuators.LARGE_WORKSPACE_CENTER_M), axis=1)
    assert reach.max() == pytest.approx(actuators.LARGE_WORKSPACE_RADIUS_M - 0.02)


def test_it_is_eight_coil_scaled_by_two_about_the_insertion_point():
    """The Biot-Savart field of a loop is homogeneous of degree -1 in length and linear in
    the current: doubling every length and the current gives the same field at the doubled
    points. Here the layouts' coil centres double, and B_large(2 p, 2 I) = B_small(p, I)."""
    small = actuators.builtin()["eight_coil"][1]
    large = _large()
    assert isinstance(small, Coils)
    for a, b in zip(small.coils, large.coils, strict=True):
        np.testing.assert_allclose(2 * np.asarray(a.center_m), b.center_m, atol=1e-15)
        assert 2 * a.radius_m == b.radius_m and a.turns == b.turns
    rng = np.random.default_rng(5)
    p = _workspace_points(rng, 30) / 2  # inside eight_coil's sphere
    current = rng.uniform(-20.0, 20.0, size=8)
    b_small = small.at(current, p, curvature=False).field_t
    b_large = large.at(2 * current, 2 * p, curvature=False).field_t
    np.testing.assert_allclose(b_large, b_small, rtol=1e-11, atol=1e-13)


def test_the_resistance_is_the_documented_copper_wire_and_the_centre_field_the_loop_formula():
    src = _large()
    wire = TURNS * 2 * math.pi * RADIUS  # [m]
    expected = RHO_CU * wire / WIRE_AREA
    centre_field = mu_0 * TURNS * RADIUS**2 / (2 * (RADIUS**2 + DISTANCE**2) ** 1.5)
    A, _, _ = src.per_ampere(CENTRE[None, :], curvature=False)
    for c, coil in enumerate(src.coils):
        assert coil.resistance_ohm == pytest.approx(expected, rel=0.01)
        np.testing.assert_allclose(
            A[0, :, c], centre_field * np.asarray(coil.normal), rtol=1e-12,
            atol=1e-14 * centre_field,
        )


@pytest.mark.parametrize("field_t", [0.01, 0.02])
def test_the_least_power_currents_make_the_benchmark_fields_at_the_centre_in_every_direction(
    field_t: float,
):
    """The field limits the benchmark paths use (10-20 mT) at the workspace centre: the
    least-power currents (equal resistances: the least-norm solution of A I = B, numpy's
    lstsq on magpylib's fields) keep both the current box and the power limit. Directions:
    random ones, the axes and diagonals, and the worst ones, so every direction is covered:
    coil i's least-norm current is p_i . B (p_i the pseudo-inverse's row i), largest along
    p_i; the power B' P' R P B is largest along the top eigenvector of P' R P."""
    A = _per_ampere_magpylib(CENTRE[None, :])[0]  # (3, 8)
    R = np.array([c.resistance_ohm for c in _large().coils])
    assert np.ptp(R) == 0  # equal resistances: least power = least 2-norm
    rng = np.random.default_rng(0)
    pinv = np.linalg.pinv(A)
    directions = [rng.normal(size=3) for _ in range(10)]
    directions += [np.array(v, float) - 1.0 for v in np.ndindex(3, 3, 3) if v != (1, 1, 1)]
    directions += list(pinv)  # each coil's worst direction
    directions.append(np.linalg.eigh(pinv.T @ np.diag(R) @ pinv)[1][:, -1])  # the power's
    for u in directions:
        u = u / np.linalg.norm(u)
        currents, *_ = np.linalg.lstsq(A, field_t * u, rcond=None)
        np.testing.assert_allclose(A @ currents, field_t * u, atol=1e-12)
        assert np.abs(currents).max() <= MAX_CURRENT, u
        assert float(R @ currents**2) <= MAX_POWER, u


def test_the_dipole_calibration_puts_n_pi_a2_per_ampere_at_each_coil_centre():
    src = actuators.builtin()["eight_coil_large_dipoles"][1]
    assert isinstance(src, Coils)
    assert (src.max_current_a, src.max_power_w) == (MAX_CURRENT, MAX_POWER)
    for coil, u in zip(src.coils, _documented_axes(), strict=True):
        assert isinstance(coil, DipoleCoil) and len(coil.dipoles) == 1
        position, moment = coil.dipoles[0]
        np.testing.assert_allclose(position, CENTRE + DISTANCE * u, atol=1e-15)
        np.testing.assert_allclose(moment, -TURNS * math.pi * RADIUS**2 * u, atol=1e-12)


def test_the_cli_table_keeps_the_longest_name_apart_from_its_kind():
    """`tentacle actuators` prints one row per built-in; eight_coil_large_dipoles (24
    characters) once ran into its kind column."""
    from service import convert
    from tentacle_cli._tables import actuators_table

    listed = convert.builtin_actuators()
    rows = actuators_table(listed).splitlines()[1:]
    for a, row in zip(listed, rows, strict=True):
        name, kind, parts = row.split()[:3]
        assert (name, kind, int(parts)) == (a.name, a.source.kind, 8 if "coil" in a.name else 2)
