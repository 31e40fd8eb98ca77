"""Design over coil currents (solvers/commands.py).

Truths: the bilinear torque model equals the chain's torques with the field load of the
real source (an independent code path, itself checked against finite differences); the
Hessian model's margin equals chain.stability with the load; every designed current keeps
the source's limits and the field limit at every link; a uniform "source" gives today's
linear-in-B torque residual.
"""

from __future__ import annotations

import numpy as np
import pytest

from solvers.chain import Chain, suffix_sum
from solvers.commands import CurrentTorqueModel, design_currents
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


def test_design_with_source_returns_the_coil_design_and_its_commands():
    from solvers.commands import design_with_source
    from solvers.problem import DesignOptions, DesignProblem

    t = Tentacle(n_segments=2)
    desired, t = desired_from_angles(np.radians([4.0, -6.0]), t, Environment())
    problem = DesignProblem(tentacle=t, environment=Environment(), desired=desired, max_field=0.01)
    options = DesignOptions(starts=1, seed=0)
    plain, none = design_with_source(problem, options, None)
    assert none is None and plain.shapes[0].field_at_links is None
    result, commands = design_with_source(problem, options, COILS, refine=2)
    assert commands is not None and commands.shape == (2, COILS.n_coils)
    for s, row in zip(result.shapes, result.fields, strict=True):
        np.testing.assert_array_equal(row, s.field_at_links[-1])
    assert result.warnings[-1].startswith("Designed for the coil system")
    assert result.assessment is not None
