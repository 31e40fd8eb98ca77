"""The compiled field-load kernels (solvers/_fieldload_kernels.py) where the finite-difference
tests of tests/unit/test_fieldload.py leave gaps: a tentacle whose middle segment carries no
magnetic material (so the magnetic links are a strict, non-contiguous subset and the lever
loops must still reach every proximal link), and the gradient-only call the insertion's
predictor makes (``hessian=False``), which must give the same energy and gradient."""

from __future__ import annotations

import numpy as np
import pytest
from test_fieldload import (  # tests/unit/, the same independent link-by-link energies
    FD_TOL,
    SOURCES,
    _chart_differences,
    _planar_energy,
    _spatial_energy,
    _unit_rows,
)

from solvers.chain import Chain
from solvers.fieldload import PlanarFieldLoad, SpatialFieldLoad
from solvers.model import Environment, Tentacle
from solvers.spatial import SpatialChain, SpatialEnvironment, so3_exp


@pytest.mark.parametrize("source,command", SOURCES)
def test_planar_load_with_a_non_magnetic_segment_matches_finite_differences(source, command):
    rng = np.random.default_rng(21)
    t = Tentacle(n_segments=4, links_per_segment=2)
    chain = Chain(t, Environment(), 4 * t.segment_length)
    mu = _unit_rows(rng, 4, 2, t.moment_magnitude)
    mu[1] = 0.0  # a plain silicone segment between magnetic ones
    theta = 0.3 * rng.normal(size=chain.n_links)
    load = PlanarFieldLoad(chain, mu, source, command)
    assert 0 < len(load.pos) < chain.n_links
    alpha, beta = chain.loads(mu, np.zeros(2))
    U, g, H = chain.evaluate(theta, alpha, beta, load)
    assert pytest.approx(_planar_energy(chain, theta, mu, source, command), rel=1e-12) == U
    N, h = chain.n_links, 1e-5
    E = np.eye(N)

    def energy(th):
        return _planar_energy(chain, th, mu, source, command)

    g_fd = np.array([(energy(theta + h * e) - energy(theta - h * e)) / (2 * h) for e in E])
    np.testing.assert_allclose(g, g_fd, rtol=0, atol=1e-7 * np.abs(g_fd).max())
    H_fd = np.array(
        [
            (
                chain.evaluate(theta + h * e, alpha, beta, load)[1]
                - chain.evaluate(theta - h * e, alpha, beta, load)[1]
            )
            / (2 * h)
            for e in E
        ]
    )
    Hf = H.full()
    np.testing.assert_allclose(Hf, H_fd, rtol=0, atol=FD_TOL[id(source)] * np.abs(H_fd).max())
    d, p = chain.kinematics(theta)
    U1, g1, H1 = load.evaluate(theta, d, p)
    U0, g0, H0 = load.evaluate(theta, d, p, hessian=False)
    assert H0 is None and H1 is not None
    assert U0 == U1
    np.testing.assert_array_equal(g0, g1)


@pytest.mark.parametrize("source,command", SOURCES)
def test_spatial_load_with_a_non_magnetic_segment_matches_finite_differences(source, command):
    rng = np.random.default_rng(23)
    t = Tentacle(n_segments=3, links_per_segment=2)
    chain = SpatialChain(t, SpatialEnvironment(), 3 * t.segment_length)
    mu = _unit_rows(rng, 3, 3, t.moment_magnitude)
    mu[1] = 0.0
    R = chain.orientations(0.3 * rng.normal(size=(chain.n_links, 3)))
    load = SpatialFieldLoad(chain, mu, source, command)
    assert 0 < len(load.pos) < chain.n_links
    U, g, H = load.evaluate(R)
    U0, g0, H0 = load.evaluate(R, hessian=False)
    assert H0 is None and U0 == U
    np.testing.assert_array_equal(g0, g)
    N = chain.n_links
    elastic = _spatial_energy(chain, R, mu, source, command) - U

    def E(delta):  # the field's share: the link-by-link energy less the chain's own terms
        Rd = R @ so3_exp(delta.reshape(N, 3))
        return (
            _spatial_energy(chain, Rd, mu, source, command) - chain.evaluate(Rd, mu, np.zeros(3))[0]
        )

    assert pytest.approx(chain.evaluate(R, mu, np.zeros(3))[0], rel=1e-12) == elastic
    g_fd, H_fd = _chart_differences(E, 3 * N)
    np.testing.assert_allclose(g.reshape(-1), g_fd, rtol=0, atol=1e-7 * np.abs(g_fd).max())
    # the chain's own Hessian is not in H: compare the field's share only
    np.testing.assert_allclose(
        H, H_fd, rtol=0, atol=max(3e-6, FD_TOL[id(source)]) * np.abs(H_fd).max()
    )
    np.testing.assert_allclose(H, H.T, rtol=0, atol=1e-14 * np.abs(H).max())
