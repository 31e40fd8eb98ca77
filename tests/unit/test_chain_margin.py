"""`Chain.margin` (the stability margin alone, what the coil design's margin gradients
read) against `Chain.stability`, the code it stands in for: equal to the bit on dense
Hessians (a coil set's field load) and tridiagonal ones (gravity only); and, as an
independent truth, the smallest generalised eigenvalue of the joint-space Hessian
against the joint stiffnesses (scipy's generalised solver, to round-off)."""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla
from test_commands import COILS  # tests/unit/: six loops around the tentacle

from solvers.chain import Chain, congruence_T
from solvers.fieldload import planar_load
from solvers.model import Environment, Tentacle


def _hessians():
    t = Tentacle(n_segments=3, links_per_segment=3)
    rng = np.random.default_rng(11)
    for k in (1, 2, 3):
        chain = Chain.at_step(t, Environment(), k)
        for _ in range(4):
            theta = np.cumsum(0.3 * rng.normal(size=chain.n_links))
            v = rng.normal(size=(3, 2))
            mu = t.moment_magnitude * v / np.linalg.norm(v, axis=1, keepdims=True)
            gravity = chain.loads(mu, np.zeros(2))
            load = planar_load(chain, mu, COILS, rng.uniform(-15, 15, COILS.n_coils))
            yield chain, chain.evaluate(theta, *gravity, load)[2]  # dense
            yield chain, chain.evaluate(theta, *gravity)[2]  # tridiagonal


def test_margin_is_stabilitys_first_value_to_the_bit():
    kinds = set()
    for chain, H in _hessians():
        kinds.add(H.dense is not None)
        assert chain.margin(H) == chain.stability(H)[0]
    assert kinds == {True, False}


def test_margin_is_the_smallest_generalised_eigenvalue_against_the_stiffnesses():
    for chain, H in _hessians():
        Hq = congruence_T(H.full())
        ref = sla.eigh(Hq, np.diag(chain.stiffness), eigvals_only=True)[0]
        assert abs(chain.margin(H) - ref) <= 1e-9 * max(1.0, abs(ref))
