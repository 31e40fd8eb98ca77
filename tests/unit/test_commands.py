"""Design over coil currents (solvers/commands.py).

Truths: the bilinear torque model equals the chain's torques with the field load of the
real source (an independent code path, itself checked against finite differences); the
Hessian model's margin equals chain.stability with the load; every designed current keeps
the source's limits and the field limit at every link; a uniform "source" gives today's
linear-in-B torque residual.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from solvers.chain import Chain, suffix_sum
from solvers.commands import CurrentTorqueModel, co_design, design_currents
from solvers.fieldload import SpatialFieldLoad, planar_load
from solvers.model import Environment, Tentacle
from solvers.path import desired_from_angles
from solvers.sources import Coils, LoopCoil, Uniform
from solvers.spatial import SpatialChain, SpatialEnvironment

COILS = Coils(
    [
        LoopCoil(
            center_m=(0.12 * np.cos(a), -0.04 + 0.1 * np.sin(a), 0.05 * (-1) ** i),
            normal=(-np.cos(a), -np.sin(a), 0.3 * (-1) ** (i + 1)),
            radius_m=0.04,
            turns=500,
            resistance_ohm=2.0,
        )
        for i, a in enumerate(np.linspace(0, 2 * np.pi, 6, endpoint=False))
    ],
    max_current_a=15.0,
    max_power_w=1500.0,
)


class _Desired:
    def __init__(self, phi):
        self.phi = phi

    def at_step(self, k, L):
        return self.phi[: k * L]


def _unit_rows(rng, n, dim, size):
    v = rng.normal(size=(n, dim))
    return size * v / np.linalg.norm(v, axis=1, keepdims=True)


@pytest.fixture(scope="module")
def planar():
    t = Tentacle(n_segments=3, links_per_segment=2)
    rng = np.random.default_rng(4)
    desired, t = desired_from_angles(0.15 * rng.normal(size=6), t, Environment())
    return t, desired, CurrentTorqueModel(t, Environment(), desired, COILS)


def test_planar_torques_and_margins_are_the_chains_with_the_field_load(planar):
    t, desired, model = planar
    rng = np.random.default_rng(5)
    mu = _unit_rows(rng, 3, 2, t.moment_magnitude)
    currents = rng.uniform(-10, 10, size=(3, COILS.n_coils))
    for k in (1, 2, 3):
        chain = Chain.at_step(t, Environment(), k)
        theta = np.cumsum(desired.at_step(k, 2))
        load = planar_load(chain, mu, COILS, currents[k - 1])
        _, g, H = chain.evaluate(theta, *chain.loads(mu, np.zeros(2)), load)
        ref = suffix_sum(g)
        got = model.torques(k, mu, currents[k - 1])
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * np.abs(ref).max())
        margin, _ = chain.stability(H)
        assert model.margin(k, mu, currents[k - 1]) == pytest.approx(margin, rel=1e-9, abs=1e-12)
    # bilinear: doubling the currents doubles the field part of the torques
    k = 3
    field_part = model.torques(k, mu, currents[k - 1]) - model.c[k - 1]
    np.testing.assert_allclose(
        model.torques(k, mu, 2 * currents[k - 1]) - model.c[k - 1], 2 * field_part, rtol=1e-13
    )


def test_spatial_torques_and_margins_are_the_chains_with_the_field_load():
    t = Tentacle(n_segments=2, links_per_segment=2)
    rng = np.random.default_rng(6)
    phi = 0.15 * rng.normal(size=(4, 3))
    env = SpatialEnvironment()
    model = CurrentTorqueModel(t, env, _Desired(phi), COILS)
    mu = _unit_rows(rng, 2, 3, t.moment_magnitude)
    currents = rng.uniform(-10, 10, size=(2, COILS.n_coils))
    for k in (1, 2):
        chain = SpatialChain.at_step(t, env, k)
        R = chain.orientations(phi[: 2 * k])
        load = SpatialFieldLoad(chain, mu, COILS, currents[k - 1])
        _, g0, H0 = chain.evaluate(R, mu, np.zeros(3))
        _, g1, H1 = load.evaluate(R)
        ref = chain.joint_torques(R, g0 + g1).ravel()
        got = model.torques(k, mu, currents[k - 1])
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * np.abs(ref).max())
        from solvers.fieldload import DenseHessian

        margin, _ = chain.stability_dense(R, DenseHessian(H0.full() + H1))
        assert model.margin(k, mu, currents[k - 1]) == pytest.approx(margin, rel=1e-8, abs=1e-12)


def test_a_uniform_source_gives_the_linear_in_B_torques_of_today(planar):
    t, desired, _ = planar
    model = CurrentTorqueModel(t, Environment(), desired, Uniform())
    rng = np.random.default_rng(7)
    mu = _unit_rows(rng, 3, 2, t.moment_magnitude)
    B = np.array([0.01, -0.004, 0.0])
    for k in (1, 3):
        chain = Chain.at_step(t, Environment(), k)
        theta = np.cumsum(desired.at_step(k, 2))
        ref = chain.torques(theta, mu, B[:2])
        np.testing.assert_allclose(
            model.torques(k, mu, B), ref, rtol=0, atol=1e-14 * abs(ref).max()
        )


def test_designed_currents_keep_every_limit_and_lower_the_residual(planar):
    t, _, model = planar
    rng = np.random.default_rng(8)
    mu = _unit_rows(rng, 3, 2, t.moment_magnitude)
    max_field = 0.004
    currents = design_currents(model, mu, max_field_t=max_field)
    for k in range(1, 4):
        for lim in COILS.limits(np.zeros(COILS.n_coils)):
            assert lim.violation(currents[k - 1]) <= 1e-6 * 15.0, lim.name
        link_fields = model.A_links[k - 1] @ currents[k - 1]
        assert np.linalg.norm(link_fields, axis=1).max() <= max_field * (1 + 1e-6)
    zero = np.linalg.norm(model.residual(mu, np.zeros_like(currents)))
    assert np.linalg.norm(model.residual(mu, currents)) < zero
    d = co_design(model, mu, max_field_t=max_field, rounds=3)
    assert d.residual_norm <= d.history[0] + 1e-12
    np.testing.assert_allclose(
        np.linalg.norm(d.magnetization, axis=1), t.moment_magnitude, rtol=1e-9
    )


def test_design_coils_selects_by_the_reached_shapes_and_keeps_the_limits():
    from solvers.commands import design_coils

    t = Tentacle(n_segments=2)
    desired, t = desired_from_angles(np.radians([4.0, -6.0]), t, Environment())
    max_field = 0.01
    res = design_coils(
        t,
        Environment(),
        desired,
        COILS,
        max_field_t=max_field,
        rounds=2,
        candidates=((0.05, 0.0), (0.3, 1.0)),
    )
    tried = [c for c in res.candidates if not c[0].endswith("refined")]
    assert len(tried) == 2 and res.selected in [c[0] for c in res.candidates]
    admissible = [c for c in tried if c[2]]
    pool = admissible or tried
    # the refinement on the reached shapes only ever keeps an improvement
    assert res.metrics.shape_rms <= min(c[1] for c in pool)
    if res.selected.endswith("refined"):
        assert res.metrics.shape_rms < min(c[1] for c in pool)
    for s, current in zip(res.shapes, res.commands, strict=True):
        assert s.field_at_links is not None
        # the reached links may sit a little off the desired ones the cones were put on
        assert np.linalg.norm(s.field_at_links, axis=1).max() <= max_field * 1.05
        for lim in COILS.limits(np.zeros(COILS.n_coils)):
            assert lim.violation(current) <= 1e-5, lim.name
    np.testing.assert_array_equal(res.fields, [s.field_at_links[-1] for s in res.shapes])


def test_refine_reached_lowers_the_reached_error_within_the_limits():
    from solvers.commands import refine_reached
    from solvers.forward import insert
    from solvers.metrics import compute_metrics

    t = Tentacle(n_segments=2)
    desired, t = desired_from_angles(np.radians([5.0, -8.0]), t, Environment())
    model = CurrentTorqueModel(t, Environment(), desired, COILS)
    mu = np.array([[0.0, -1.0], [1.0, 0.0]]) * t.moment_magnitude
    start = design_currents(model, mu, max_field_t=0.01, stability_margin=0.3)
    cmds, rms, history = refine_reached(
        t, Environment(), desired, COILS, mu, start, max_field_t=0.01, iterations=4
    )
    assert history[0] > 0 and rms < history[0]
    assert all(b <= a for a, b in itertools.pairwise(history))
    ins = insert(t, Environment(), mu, cmds, source=COILS)
    assert compute_metrics(ins.shapes, desired, t, 0.0).shape_rms == pytest.approx(rms)
    for s, current in zip(ins.shapes, cmds, strict=True):
        assert s.stable and not s.snap_through
        assert np.linalg.norm(s.field_at_links, axis=1).max() <= 0.01 * (1 + 1e-6)
        for lim in COILS.limits(np.zeros(COILS.n_coils)):
            assert lim.violation(current) <= 1e-5, lim.name
