"""The cheaper coil design's faster paths (stop 21, issue 19) equal their references.

* the in-plane per-ampere pass (solvers/_coil_kernels.py) against the whole pass of
  solvers/_fields.py, to the bit on every entry a planar chain reads, NaN on the others;
  its in-plane gradient and curvature also against central differences of magpylib Circles
  (an independent field);
* `sources.Coils.per_ampere`'s cache never serves an in-plane-only entry to a whole request;
* `fieldload.PlanarFieldLoad.evaluate` through the in-plane pass equals the same load fed
  with the whole pass, and its geometry kept on the chain follows a change of moments.
"""

from __future__ import annotations

import magpylib as magpy
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from solvers import _fieldload_kernels as _k
from solvers import actuators
from solvers.chain import Chain
from solvers.fieldload import PlanarFieldLoad, strongest_link_fields
from solvers.model import Environment, Tentacle
from solvers.sources import Coils, LoopCoil

INPLANE = np.zeros((3, 3), dtype=bool)
INPLANE[:2, :2] = True


def _coils() -> Coils:
    return actuators.builtin()["eight_coil"][1]


def _points(rng: np.random.Generator, n: int, z: float = 0.0) -> np.ndarray:
    p = rng.uniform(-0.04, 0.04, size=(n, 3))
    p[:, 2] = z
    return p


@pytest.mark.parametrize("z", [0.0, 0.007])  # in the plane and off it
@pytest.mark.parametrize("curvature", [True, False])
def test_inplane_pass_equals_the_whole_pass_bit_for_bit(z, curvature):
    coils = _coils()
    p = _points(np.random.default_rng(3), 9, z)
    A, G, H = Coils(coils.coils).per_ampere(p, curvature=curvature)
    Ap, Gp, Hp = Coils(coils.coils).per_ampere(p, curvature=curvature, planar=True)
    np.testing.assert_array_equal(Ap, A)
    np.testing.assert_array_equal(Gp[:, :2, :2], G[:, :2, :2])
    assert np.isnan(Gp[:, ~INPLANE]).all()
    if not curvature:
        assert H is None and Hp is None
        return
    np.testing.assert_array_equal(Hp[:, :2, :2, :2], H[:, :2, :2, :2])
    outside = np.ones((3, 3, 3), dtype=bool)
    outside[:2, :2, :2] = False
    assert np.isnan(Hp[:, outside]).all()


def _circles_field(coils: Coils, current: np.ndarray, p: np.ndarray) -> np.ndarray:
    total = np.zeros((len(p), 3))
    for coil, i in zip(coils.coils, current, strict=True):
        assert isinstance(coil, LoopCoil)
        obj = magpy.current.Circle(current=float(i) * coil.turns, diameter=2 * coil.radius_m)
        n = np.asarray(coil.normal, dtype=float)
        obj.orientation = Rotation.align_vectors([n / np.linalg.norm(n)], [[0.0, 0.0, 1.0]])[0]
        obj.position = coil.center_m
        total += obj.getB(p)
    return total


def test_inplane_gradient_and_curvature_match_differences_of_magpylib_circles():
    coils = _coils()
    rng = np.random.default_rng(5)
    p = _points(rng, 4, 0.003)
    current = rng.uniform(-5.0, 5.0, coils.n_coils)
    fa = coils.at(current, p, planar=True)
    h = 1e-5  # [m]: truncation ~h^2 of the coils' few-cm scale, round-off well below
    for j in range(2):
        e = np.zeros(3)
        e[j] = h
        dB = (_circles_field(coils, current, p + e) - _circles_field(coils, current, p - e)) / (
            2 * h
        )
        scale = np.abs(fa.gradient_t_per_m[:, :2, :2]).max()
        np.testing.assert_allclose(fa.gradient_t_per_m[:, :2, j], dB[:, :2], rtol=0,
                                   atol=1e-6 * scale)
        for k in range(2):
            f = np.zeros(3)
            f[k] = h
            b = [_circles_field(coils, current, p + s * e + t * f)
                 for s, t in ((1, 1), (1, -1), (-1, 1), (-1, -1))]
            d2 = (b[0] - b[1] - b[2] + b[3]) / (4 * h * h)
            hs = np.abs(fa.curvature_t_per_m2[:, :2, :2, :2]).max()
            np.testing.assert_allclose(fa.curvature_t_per_m2[:, :2, j, k], d2[:, :2], rtol=0,
                                       atol=1e-4 * hs)


def test_cache_never_serves_an_inplane_entry_to_a_whole_request():
    coils = Coils(_coils().coils)
    p = _points(np.random.default_rng(7), 5, 0.002)
    part = coils.per_ampere(p, planar=True)
    whole = coils.per_ampere(p)  # computed, not the in-plane entry
    assert not np.isnan(whole[1]).any() and not np.isnan(whole[2]).any()
    again = coils.per_ampere(p, planar=True)  # the whole entry serves an in-plane request
    assert again[2] is whole[2]
    assert part[2] is not whole[2]


def _chain_mu(rng: np.random.Generator):
    t = Tentacle(n_segments=4, links_per_segment=2)
    chain = Chain(t, Environment(), 4 * t.segment_length)
    v = rng.normal(size=(4, 2))
    mu = t.moment_magnitude * v / np.linalg.norm(v, axis=1, keepdims=True)
    theta = 0.3 * rng.normal(size=chain.n_links)
    return chain, mu, theta


def test_planar_load_through_the_inplane_pass_equals_the_whole_pass():
    rng = np.random.default_rng(11)
    chain, mu, theta = _chain_mu(rng)
    coils = Coils(_coils().coils)
    command = rng.uniform(-8.0, 8.0, coils.n_coils)
    load = PlanarFieldLoad(chain, mu, coils, command)
    d, p = chain.kinematics(theta)
    for hessian in (True, False):
        U, g, H = load.evaluate(theta, d, p, hessian=hessian)
        # the reference: the compiled load fed with the whole per-ampere pass
        m, centre = _k.planar_moments_centres(theta, d, p, chain.h, load.pos, load.body)
        fa = Coils(coils.coils).at(command, centre, curvature=hessian)
        U0, g0, H0 = _k.planar_load(
            m, d, load.pos, load.W, np.ascontiguousarray(fa.field_t),
            np.ascontiguousarray(fa.gradient_t_per_m),
            np.ascontiguousarray(fa.curvature_t_per_m2) if hessian else np.zeros((1, 3, 3, 3)),
            hessian,
        )
        assert U == U0
        np.testing.assert_array_equal(g, g0)
        if hessian:
            np.testing.assert_array_equal(H, H0)
    # the torque scale through the in-plane pass is the whole field's
    whole = Coils(coils.coils).at(command, centre, curvature=False).field_t
    assert load.field_scale(theta, curvature=True) == float(
        np.max(np.linalg.norm(whole, axis=1)))
    assert load.field_scale(theta) == load.field_scale(theta, curvature=True)


def test_load_geometry_kept_on_the_chain_follows_the_moments():
    rng = np.random.default_rng(13)
    chain, mu, _ = _chain_mu(rng)
    coils = _coils()
    cmd = np.ones(coils.n_coils)
    first = PlanarFieldLoad(chain, mu, coils, cmd)
    mu2 = mu.copy()
    mu2[1] = 0.0  # a segment made non-magnetic: fewer magnetic links
    second = PlanarFieldLoad(chain, mu2, coils, cmd)
    t = Tentacle(n_segments=4, links_per_segment=2)
    fresh = PlanarFieldLoad(Chain(t, Environment(), 4 * t.segment_length), mu2, coils, cmd)
    assert len(second.pos) < len(first.pos)
    for a, b in ((second.pos, fresh.pos), (second.body, fresh.body), (second.W, fresh.W)):
        np.testing.assert_array_equal(a, b)
    back = PlanarFieldLoad(chain, mu, coils, cmd)
    np.testing.assert_array_equal(back.body, first.body)


def test_judge_reuses_an_insertion_only_for_the_same_point_and_assesses_it_anew():
    from solvers import command_scp as cs
    from solvers.commands import CurrentTorqueModel, design_currents
    from solvers.path import desired_from_angles

    coils = _coils()
    t = Tentacle(n_segments=2)
    desired, t = desired_from_angles(np.radians([5.0, -8.0]), t, Environment())
    mu = np.array([[0.0, -1.0], [1.0, 0.0]]) * t.moment_magnitude
    model = CurrentTorqueModel(t, Environment(), desired, coils)
    cmds = design_currents(model, mu, max_field_t=0.01, stability_margin=0.3)

    def prob(src, field):
        return cs._Problem(t, Environment(), desired, src, max_field_t=field, obstacles=(),
                           min_clearance=0.0)

    relaxed = cs.relaxed_source(coils, 1.5)
    first = cs.judge(prob(relaxed, 0.015), mu, cmds, 0.0, None)
    strongest = float(np.linalg.norm(strongest_link_fields(first.insertion.shapes), axis=1).max())
    strict = prob(coils, 0.5 * strongest)  # a limit the point breaks
    fresh = cs.judge(strict, mu, cmds, 0.0, None)
    reused = cs.judge(strict, mu, cmds, 0.0, None, reuse=first)
    assert reused.insertion is first.insertion and strict.insertions == 1
    assert reused.assessment == fresh.assessment  # the strict limit's, not the relaxed one's
    assert not fresh.assessment.within_field_limit and first.assessment.within_field_limit
    assert reused.merit == fresh.merit and reused.metrics == fresh.metrics
    other = cs.judge(strict, mu, 0.9 * cmds, 0.0, None, reuse=first)
    assert other.insertion is not first.insertion and strict.insertions == 2
