"""The coil SCP's unit of current (solvers/command_scp.py `current_scale`), issue 19 at stop 23.

The trust region is a box in scaled currents, so the scale decides the SCP's path. It
must come from what the currents do, not from a limit the design never reaches:
- a current box (and a power limit) written wider where it does not bind, or left out,
  gives the same design: magnetisation, currents and reached shapes;
- every coil rewound with k times the turns (the same copper: k^2 the resistance) gives the
  same moments and reached shapes with every current over k, with a box scaled by 1/k and
  with no box at all (the field is linear in the ampere-turns: an independent truth);
- a box that binds still binds: the design keeps it.
A small case keeps it fast: three segments in eight_coil at a 3 mT field limit (the coils
miss the path by 0.3 mm, so the design is not one of the many exact ones), a short SCP and
its continuation. "The same" is to the SCP's own noise: Clarabel's solution moves at its
tolerance with the box rows and the current's unit, the currents' null space (eight coils,
fewer torques per step) lets them drift by 1e-2 A where the shapes agree to 4e-7 m;
before stop 23 the same changes moved the shapes by 0.2-0.5 mm.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from solvers import command_scp as cs
from solvers.actuators import builtin
from solvers.design import design
from solvers.forward import insert
from solvers.model import Environment, Tentacle
from solvers.path import desired_from_angles
from solvers.problem import DesignOptions, DesignProblem
from solvers.sources import Coils

COILS = builtin()["eight_coil"][1]
MAX_FIELD = 0.003  # [T]


@pytest.fixture(scope="module")
def case():
    t = Tentacle(n_segments=3)
    desired, t = desired_from_angles(np.radians([15.0, -25.0, 30.0]), t, Environment())
    uni = design(
        DesignProblem(tentacle=t, environment=Environment(), desired=desired, max_field=MAX_FIELD),
        DesignOptions(starts=1, seed=0),
    )
    return t, desired, (uni.magnetization, uni.fields)


def _design(case, source):
    t, desired, uniform = case
    return cs.design_coils_scp(
        t, Environment(), desired, source, max_field_t=MAX_FIELD, uniform_design=uniform,
        max_iterations=4, hops=0,
    )


@pytest.fixture(scope="module")
def reference(case):
    return _design(case, COILS)


def _assert_same(a, b, current_over: float = 1.0):
    """Design a is design b (its currents times ``current_over``) to the SCP's noise."""
    size = float(np.abs(b.magnetization).max())
    np.testing.assert_allclose(a.magnetization, b.magnetization, rtol=0, atol=1e-3 * size)
    np.testing.assert_allclose(
        a.commands, b.commands * current_over, rtol=0, atol=0.05 * current_over
    )
    for sa, sb in zip(a.shapes, b.shapes, strict=True):
        np.testing.assert_allclose(sa.points, sb.points, rtol=0, atol=2e-6)
        np.testing.assert_allclose(sa.field_at_links, sb.field_at_links, rtol=0,
                                   atol=5e-3 * MAX_FIELD)
    assert a.metrics.shape_rms == pytest.approx(b.metrics.shape_rms, rel=1e-4)


def test_the_reference_design_leaves_the_box_and_the_power_limit_unreached(reference):
    # the premise of the next test: neither limit binds (else widening them may move it)
    assert reference.assessment.admissible
    assert np.abs(reference.commands).max() < 0.9 * COILS.max_current_a
    assert max(COILS.power_w(c) for c in reference.commands) < 0.9 * COILS.max_power_w


@pytest.mark.parametrize(
    ("box", "power"), [(1.5, 1.5**2), (3.0, 9.0), (1.0, 3.0), (None, None)]
)
def test_an_unreached_limit_written_wider_gives_the_same_design(case, reference, box, power):
    wide = Coils(
        COILS.coils,
        max_current_a=None if box is None else COILS.max_current_a * box,
        max_power_w=None if power is None else COILS.max_power_w * power,
    )
    _assert_same(_design(case, wide), reference)


@pytest.mark.parametrize("k", [2.0, 0.5])
@pytest.mark.parametrize("boxed", [True, False])
def test_k_times_the_turns_gives_the_same_design_at_currents_over_k(case, reference, k, boxed):
    rewound = [
        replace(c, turns=round(c.turns * k), resistance_ohm=c.resistance_ohm * k * k)
        for c in COILS.coils
    ]
    assert all(c.turns == k * o.turns for c, o in zip(rewound, COILS.coils, strict=True))
    src = Coils(
        rewound,
        max_current_a=COILS.max_current_a / k if boxed else None,
        max_power_w=COILS.max_power_w if boxed else None,
    )
    got = _design(case, src)
    # the same ampere-turns: the moments, shapes and fields; each current over k
    _assert_same(got, reference, current_over=1.0 / k)


def test_a_box_that_binds_is_kept(case, reference):
    # half the reference's largest current: the reference does not fit, so the box binds
    # the design, which must keep it exactly (and claim its commands' own insertion)
    t, _, _ = case
    tight_a = 0.5 * float(np.abs(reference.commands).max())
    tight = Coils(COILS.coils, max_current_a=tight_a, max_power_w=COILS.max_power_w)
    got = _design(case, tight)
    assert np.abs(got.commands).max() <= tight_a
    again = insert(t, Environment(), got.magnetization, got.commands, source=tight).shapes
    for claimed, redone in zip(got.shapes, again, strict=True):
        np.testing.assert_allclose(claimed.points, redone.points, rtol=0, atol=1e-9)
    assert got.assessment.admissible


def test_the_scale_is_the_current_that_makes_the_field_limit_at_the_tentacle(case):
    # by hand, with magpylib Circle objects (independent of solvers/_fields.py): 1 A in one
    # coil at a time, its largest field over the desired link centres, the largest over
    # coils; the scale is the current that makes the field limit there
    import magpylib as magpy
    from scipy.spatial.transform import Rotation

    t, desired, _ = case
    prob = cs._Problem(t, Environment(), desired, COILS, max_field_t=MAX_FIELD, obstacles=(),
                       min_clearance=0.0)
    pts = np.column_stack([prob.want[-1], np.zeros(len(prob.want[-1]))])
    strongest = 0.0
    for coil in COILS.coils:
        axis = np.asarray(coil.normal) / np.linalg.norm(coil.normal)
        turn = Rotation.align_vectors([axis], [[0.0, 0.0, 1.0]])[0]
        loop = magpy.current.Circle(
            current=coil.turns * 1.0, diameter=2.0 * coil.radius_m, position=coil.center_m,
            orientation=turn,
        )
        B = np.asarray(loop.getB(pts)).reshape(-1, 3)
        strongest = max(strongest, float(np.linalg.norm(B, axis=1).max()))
    assert prob.I_scale == pytest.approx(MAX_FIELD / strongest, rel=1e-6)
    # it does not read the box
    boxless = cs._Problem(t, Environment(), desired, Coils(COILS.coils), max_field_t=MAX_FIELD,
                          obstacles=(), min_clearance=0.0)
    assert boxless.I_scale == prob.I_scale
