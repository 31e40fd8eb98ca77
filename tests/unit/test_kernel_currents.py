"""The compiled equilibrium's coil currents (`fieldload._kernel_source`): the solvers' own
float64 arrays are taken as they are, every other form goes through the source's check.
So currents given as a list, as integers, or as a strided view reach the very same
equilibrium as their float64 copy, bit for bit; and non-finite or wrongly sized currents
are refused with the source's ProblemError, as before."""

from __future__ import annotations

import numpy as np
import pytest

from solvers.actuators import builtin
from solvers.chain import Chain, NewtonOptions
from solvers.errors import ProblemError
from solvers.fieldload import planar_equilibrium
from solvers.model import Environment, Tentacle

EIGHT = builtin()["eight_coil"][1]


@pytest.fixture(scope="module")
def case():
    t = Tentacle(n_segments=3, links_per_segment=2)
    chain = Chain.at_step(t, Environment(), 3)
    ang = np.array([0.3, -1.2, 2.0])
    mu = t.moment_magnitude * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    return chain, mu


def _eq(case, current):
    chain, mu = case
    return planar_equilibrium(chain, np.zeros(chain.n_links), mu, EIGHT, current, NewtonOptions())


@pytest.mark.parametrize("form", ["list", "int", "strided"])
def test_other_forms_reach_the_same_equilibrium(case, form):
    ints = np.array([3, -2, 0, 5, -4, 1, 2, -1])
    ref = _eq(case, ints.astype(np.float64))
    given = {"list": ints.astype(np.float64).tolist(), "int": ints,
             "strided": np.repeat(ints.astype(np.float64), 2)[::2]}[form]
    got = _eq(case, given)
    assert ref.converged and ref.iterations > 1  # a real solve, not the start
    assert np.array_equal(got.theta, ref.theta) and got.iterations == ref.iterations


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_currents_are_refused(case, bad):
    current = np.ones(8)
    current[3] = bad
    with pytest.raises(ProblemError, match="coil currents"):
        _eq(case, current)


def test_wrongly_sized_currents_are_refused(case):
    with pytest.raises(ProblemError, match="coil currents"):
        _eq(case, np.ones(7))
