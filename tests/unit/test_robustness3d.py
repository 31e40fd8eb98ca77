"""The robustness report in 3-D (solvers/robustness.py with a SpatialEnvironment).

References built by hand, independently of the module: each sampled tentacle from the
documented draw layout (DESIGN.md section 10, the module docstring), its moments turned by
scipy's rotation-vector map about an axis built here, inserted with ``forward.insert``, and
its admissibility and 3-D full-shape RMS counted from the shapes; the 3-D sensitivity
against central differences of whole 3-D insertions.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from solvers import Material, StiffnessRule, Tentacle
from solvers.design import tip_driven_design
from solvers.forward import insert
from solvers.path import desired_from_points
from solvers.problem import DesignProblem
from solvers.robustness import (
    Tolerances,
    perpendicular_basis,
    robustness_report,
    rotate_moments,
    spatial_shape_jacobian,
)
from solvers.spatial import SpatialEnvironment

MAX_FIELD = 0.02  # [T]


def _case(n: int = 2, links: int = 2):
    """A tip-driven design on a smooth out-of-plane path (closed form, deterministic):
    (tentacle, environment, desired, mu (n, 3), B (n, 3))."""
    env = SpatialEnvironment()
    length = n * 0.014
    s = np.linspace(0.0, length, 30 * n)
    pts = np.stack([0.15 * s**2 / length, -s, 0.1 * s**2 / length], axis=1)
    spec = Tentacle(n_segments=n, links_per_segment=links, stiffness_rule=StiffnessRule.CONSISTENT)
    desired, t = desired_from_points(pts, spec, env, n_segments=n)
    mu, B = tip_driven_design(DesignProblem(tentacle=t, environment=env, desired=desired))
    assert mu.shape == (n, 3) and B.shape == (n, 3)
    return t, env, desired, mu, B


def _scaled(t: Tentacle, f: float) -> Tentacle:
    return Tentacle(
        n_segments=t.n_segments, segment_length=t.segment_length, radius=t.radius,
        links_per_segment=t.links_per_segment, magnetic_length=t.magnetic_length,
        magnetic_distal=t.magnetic_distal, remanence=t.remanence,
        stiffness_rule=t.stiffness_rule,
        plain=Material(young_modulus=t.plain.young_modulus * f, density=t.plain.density),
        magnetic=Material(young_modulus=t.magnetic.young_modulus * f,
                          density=t.magnetic.density),
    )


def _axis(m: np.ndarray, phi: float) -> np.ndarray:
    """The documented axis: cos(phi) e1 + sin(phi) e2, e1 = e x (the unit vector along the
    smallest component of e), e2 = e x e1."""
    e = m / np.linalg.norm(m)
    e1 = np.cross(e, np.eye(3)[int(np.argmin(np.abs(e)))])
    e1 /= np.linalg.norm(e1)
    return math.cos(phi) * e1 + math.sin(phi) * np.cross(e, e1)


def _by_hand(t, env, desired, mu, B, row, tol):
    """One sampled 3-D tentacle built and judged without the module: (admissible, rms [m])."""
    n = t.n_segments
    u_rem, u_ang, u_axis = row[:n], row[n : 2 * n], row[2 * n : 3 * n]
    u_e, u_field = row[3 * n], row[3 * n + 1 :]
    mu_s = np.empty_like(mu)
    for s in range(n):
        m = mu[s] * (1.0 + tol.remanence_rel * u_rem[s])
        k = _axis(m, math.pi * (u_axis[s] + 1.0))
        mu_s[s] = Rotation.from_rotvec(tol.magnetization_angle * u_ang[s] * k).apply(m)
    B_s = B * (1.0 + tol.field_rel * u_field)[:, None]
    shapes = insert(_scaled(t, 1.0 + tol.young_modulus_rel * u_e), env, mu_s, B_s).shapes
    ok = all(s.stable and not s.snap_through and not s.contacts for s in shapes)
    ok = ok and bool(np.all(np.linalg.norm(B, axis=1) <= MAX_FIELD * (1 + 1e-9)))
    sq, count = 0.0, 0
    L = t.links_per_segment
    for s in shapes:
        assert s.points.shape[1] == 3
        d = desired.points[: s.step * L + 1]
        c = 0.5 * (s.points[1:] + s.points[:-1])
        sq += float(np.sum((c - 0.5 * (d[1:] + d[:-1])) ** 2))
        count += len(c)
    return ok, math.sqrt(sq / count)


def test_3d_report_is_a_hand_written_monte_carlo_of_3d_insertions() -> None:
    t, env, desired, mu, B = _case()
    tol = Tolerances(remanence_rel=0.1, young_modulus_rel=0.2, magnetization_angle=0.087,
                     field_rel=0.05, samples=12, seed=5)
    rep = robustness_report(t, env, mu, B, tol, desired=desired, max_field=MAX_FIELD)
    n = t.n_segments
    U = np.random.default_rng(tol.seed).uniform(-1.0, 1.0, (tol.samples, 4 * n + 1))
    hand = [_by_hand(t, env, desired, mu, B, row, tol) for row in U]
    ok = np.array([h[0] for h in hand])
    rms = np.array([h[1] for h in hand])
    assert rep.samples == tol.samples and rep.reference == "desired"
    assert rep.admissible_fraction == ok.mean()
    np.testing.assert_allclose(
        [rep.shape_rms.mean, rep.shape_rms.p95, rep.shape_rms.max],
        [rms.mean(), np.percentile(rms, 95.0), rms.max()], rtol=1e-9,
    )
    # the tolerances do move the 3-D shapes: the spread is not the nominal error
    assert rep.shape_rms.max > 1.5 * rep.nominal_shape_rms
    # and the same seed gives the same numbers
    again = robustness_report(t, env, mu, B, tol, desired=desired, max_field=MAX_FIELD)
    assert again.shape_rms == rep.shape_rms and again.sensitivity is not None
    assert rep.sensitivity is not None
    for name, sens in rep.sensitivity.items():
        assert again.sensitivity[name].shape_rms == sens.shape_rms


def test_3d_sensitivity_matches_central_differences_of_whole_insertions() -> None:
    t, env, _, mu, B = _case()
    n, eps = t.n_segments, 1e-5
    J = spatial_shape_jacobian(insert(t, env, mu, B), mu, B)
    assert J is not None and J.shape[1:] == (3, 4 * n + 1)

    def centres(tt, m, b):
        return np.concatenate([s.centres for s in insert(tt, env, m, b).shapes])

    for col in range(4 * n + 1):
        out = []
        for sign in (1.0, -1.0):
            e = sign * eps
            m, b, tt = mu.copy(), B.copy(), t
            if col < n:
                m[col] *= 1.0 + e
            elif col < 3 * n:
                s = (col - n) % n
                phi = 0.0 if col < 2 * n else math.pi / 2  # about e1, then about e2
                m[s] = Rotation.from_rotvec(e * _axis(mu[s], phi)).apply(mu[s])
            elif col == 3 * n:
                tt = _scaled(t, 1.0 + e)
            else:
                b[col - 3 * n - 1] *= 1.0 + e
            out.append(centres(tt, m, b))
        fd = (out[0] - out[1]) / (2 * eps)
        scale = max(float(np.max(np.abs(fd))), 1e-12)
        np.testing.assert_allclose(J[:, :, col], fd, rtol=0, atol=1e-5 * scale + 1e-12)


def test_3d_first_order_spread_matches_the_sampled_spread_at_small_tolerances() -> None:
    """Without a path the error is the deviation from the nominal 3-D shapes; at a tenth of
    the default tolerances its mean square is the first-order variance (which averages the
    angle over the random perpendicular axis)."""
    t, env, _, mu, B = _case()
    tol = Tolerances(remanence_rel=0.0, young_modulus_rel=0.0, magnetization_angle=0.0087,
                     field_rel=0.0, samples=96, seed=3)
    rep = robustness_report(t, env, mu, B, tol)
    assert rep.reference == "nominal" and rep.first_order_shape_rms is not None
    ms = np.array([o.metrics.shape_rms for o in rep.outcomes]) ** 2
    se = ms.std(ddof=1) / math.sqrt(len(ms))
    assert abs(ms.mean() - rep.first_order_shape_rms**2) <= 4 * se + 0.02 * ms.mean()
    assert rep.sensitivity is not None
    assert rep.sensitivity["magnetization_angle"].share == pytest.approx(1.0)


def test_the_rotation_axis_is_perpendicular_and_the_turn_is_the_drawn_angle() -> None:
    rng = np.random.default_rng(8)
    mu = rng.normal(size=(200, 3))
    a = rng.uniform(-0.6, 0.6, 200)
    phi = rng.uniform(0.0, 2 * math.pi, 200)
    out = rotate_moments(mu, a, phi)
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), np.linalg.norm(mu, axis=1),
                               rtol=1e-13)
    # mu x out = |mu|^2 sin(a) k: the axis is perpendicular to mu, of unit length, signed by a
    k = np.cross(mu, out) / (np.linalg.norm(mu, axis=1) ** 2 * np.sin(a))[:, None]
    np.testing.assert_allclose(np.linalg.norm(k, axis=1), 1.0, rtol=1e-9)
    np.testing.assert_allclose(np.sum(k * mu, axis=1), 0.0, atol=1e-12)
    cos = np.sum(out * mu, axis=1) / np.linalg.norm(mu, axis=1) ** 2
    np.testing.assert_allclose(cos, np.cos(a), atol=1e-13)
    for m, p, kk in zip(mu[:20], phi[:20], k[:20], strict=True):
        np.testing.assert_allclose(kk, _axis(m, p), atol=1e-9)
        e1, e2 = perpendicular_basis(m)
        np.testing.assert_allclose(np.array([e1 @ m, e2 @ m, e1 @ e2]), 0.0, atol=1e-12)
