"""Stop 22's rules of the coil design (solvers/command_scp.py), where issue 19's halving
target applies (the uniform design misses by more than HOP_WHEN_UNIFORM_ABOVE):

* an SCP end over the field limit where it reaches is scaled into it and the SCP run again
  (``rescue_ends``): the design returned is then admissible and keeps the field limit at
  every link centre, the current box and the power limit, by magpylib ``Circle`` objects
  and a fresh insertion (independent of solvers/_fields.py and of the design's claims);
* where the best design misses the halving by more than OTHER_WHEN_MISSED_BY, the uniform
  design's other candidates (``other_designs``) run before the hops, and not where it is
  closer;
* below the target's size neither rule runs: the design is the one without them, to the bit.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from solvers import command_scp as cs
from solvers.actuators import builtin
from solvers.forward import insert
from solvers.metrics import compute_metrics
from solvers.model import Environment, Tentacle
from solvers.path import desired_from_angles

COILS = builtin()["eight_coil"][1]
MAX_FIELD = 0.01  # [T]


def _magpylib_field(currents: np.ndarray, points2: np.ndarray) -> np.ndarray:
    """B (N, 3) [T] of COILS carrying ``currents`` at planar points (z = 0), from magpylib
    Circle objects (turns x I each, the loop's axis turned onto the coil's normal):
    independent of solvers/_fields.py."""
    import magpylib as magpy
    from scipy.spatial.transform import Rotation

    pts = np.column_stack([points2, np.zeros(len(points2))])
    B = np.zeros((len(pts), 3))
    for coil, current in zip(COILS.coils, currents, strict=True):
        axis = np.asarray(coil.normal) / np.linalg.norm(coil.normal)
        turn = Rotation.align_vectors([axis], [[0.0, 0.0, 1.0]])[0]
        loop = magpy.current.Circle(
            current=coil.turns * float(current), diameter=2.0 * coil.radius_m,
            position=coil.center_m, orientation=turn,
        )
        B += np.asarray(loop.getB(pts)).reshape(-1, 3)
    return B


def _assert_kept_and_no_worse(t, desired, got, base):
    """``got`` admissible, within every limit by a fresh insertion and magpylib's field, its
    claimed RMS that insertion's, and no further from the path than ``base``."""
    assert got.assessment.admissible
    shapes, worst, kept = _within_by_hand(t, got.magnetization, got.commands, MAX_FIELD)
    assert worst <= 1.0 + 1e-9 and kept
    rms = compute_metrics(shapes, desired, t, 0.0).shape_rms
    assert rms == pytest.approx(got.metrics.shape_rms, rel=1e-9)
    assert rms <= base.metrics.shape_rms * (1 + 1e-12)


def _within_by_hand(t, mu, commands, max_field):
    """A fresh insertion of (mu, commands); every step's field at its link centres by
    magpylib, its current box and power limit: (largest |B| / limit, all limits kept)."""
    shapes = insert(t, Environment(), mu, commands, source=COILS).shapes
    worst = 0.0
    kept = True
    for s, current in zip(shapes, commands, strict=True):
        B = _magpylib_field(current, s.centres)
        worst = max(worst, float(np.linalg.norm(B, axis=1).max()) / max_field)
        power = sum(c.resistance_ohm * i**2 for c, i in zip(COILS.coils, current, strict=True))
        kept &= bool(np.abs(current).max() <= COILS.max_current_a * (1 + 1e-12))
        kept &= bool(power <= COILS.max_power_w * (1 + 1e-9))
    return shapes, worst, kept


@pytest.fixture(scope="module")
def case():
    from solvers.design import design
    from solvers.problem import DesignOptions, DesignProblem

    t = Tentacle(n_segments=2)
    desired, t = desired_from_angles(np.radians([5.0, -8.0]), t, Environment())
    uni = design(
        DesignProblem(tentacle=t, environment=Environment(), desired=desired, max_field=MAX_FIELD),
        DesignOptions(starts=1, seed=0),
    )
    kw = {
        "max_field_t": MAX_FIELD, "uniform_design": (uni.magnetization, uni.fields),
        "max_iterations": 3, "continuation_iterations": 2, "continuation_final_iterations": 2,
    }
    return t, desired, kw


def test_the_magpylib_reference_is_the_coils_own_field(case):
    """The hand check's field is the one the coils' insertion claims (so the check below
    judges the design by an independent evaluation of the same loops)."""
    t, desired, kw = case
    mu = kw["uniform_design"][0]
    from solvers.commands import CurrentTorqueModel, fit_fields

    model = CurrentTorqueModel(t, Environment(), desired, COILS, stability=False)
    cmd = fit_fields(model, np.asarray(kw["uniform_design"][1]), max_field_t=MAX_FIELD)
    for s, current in zip(insert(t, Environment(), mu, cmd, source=COILS).shapes, cmd,
                          strict=True):
        ref = _magpylib_field(current, s.centres)[:, :2]
        np.testing.assert_allclose(s.field_at_links, ref, rtol=1e-6, atol=1e-12)


def _pushed(prob, commands, centres_of, over: float) -> np.ndarray:
    """Each step's currents times the factor that makes their largest |B| at the link
    centres ``centres_of(k)`` ``over`` times the field limit."""
    out = np.array(commands, dtype=np.float64)
    for k in range(len(out)):
        B = np.einsum("jac,c->ja", cs.st_field(prob, centres_of(k)), out[k])
        out[k] *= over * prob.max_field_t / float(np.linalg.norm(B, axis=1).max())
    return out


def _over_the_limit(monkeypatch, t, desired, over: float = 1.3) -> None:
    """Every start and the first SCP's end pushed over the field limit: the starts'
    currents (the fitted fields, the torque phase) scaled to ``over`` times the limit at the
    desired link centres, and the first reached-shape SCP's end to ``over`` times it at the
    centres it reaches (judged by its exact insertion, so its RMS and assessment are that
    point's)."""
    import solvers.commands as commands

    prob = cs._Problem(
        t, Environment(), desired, COILS, max_field_t=MAX_FIELD, obstacles=(), min_clearance=0.0
    )
    fit, tpc, scp = commands.fit_fields, cs.torque_phase_currents, cs.reached_scp

    def desired_centres(k):
        return prob.want[k]

    monkeypatch.setattr(commands, "fit_fields", lambda *a, **k: _pushed(
        prob, fit(*a, **k), desired_centres, over))
    monkeypatch.setattr(cs, "torque_phase_currents", lambda *a, **k: _pushed(
        prob, tpc(*a, **k), desired_centres, over))
    calls = []

    def pushed(*args, **kwargs):
        out = scp(*args, **kwargs)
        calls.append(1)
        if len(calls) > 1:
            return out
        shapes = out.best.insertion.shapes
        cmd = _pushed(prob, out.best.commands, lambda k: shapes[k].centres, over)
        return replace(out, best=cs.judge(prob, out.best.mu, cmd, 0.0, None))

    monkeypatch.setattr(cs, "reached_scp", pushed)


def test_an_scp_end_over_the_field_limit_is_rescued_into_it(case, monkeypatch):
    """Starts and the first SCP's end over the field limit (the starts' own rescue off, no
    continuation): without ``rescue_ends`` the design returned exceeds the limit (not
    admissible); with it, the end scaled into the limit and the SCP again give an admissible
    design whose fresh insertion keeps the field limit at every link centre (magpylib), the
    current box and the power limit, and whose claimed RMS is that insertion's."""
    t, desired, kw = case
    kw = {**kw, "uniform_rms": 1.0, "scaled_starts": False, "continuation": (), "hops": 0}
    _over_the_limit(monkeypatch, t, desired)
    off = cs.design_coils_scp(t, Environment(), desired, COILS, rescue_ends=False, **kw)
    _, worst_off, _ = _within_by_hand(t, off.magnetization, off.commands, MAX_FIELD)
    assert not off.assessment.admissible and worst_off > 1.0 + 1e-6
    monkeypatch.undo()
    _over_the_limit(monkeypatch, t, desired)
    on = cs.design_coils_scp(t, Environment(), desired, COILS, **kw)
    assert on.assessment.admissible, on.selected
    assert "reached-shape SCP, scaled into the field limit, SCP again" in on.selected
    shapes, worst, kept = _within_by_hand(t, on.magnetization, on.commands, MAX_FIELD)
    assert worst <= 1.0 + 1e-9 and kept
    got = compute_metrics(shapes, desired, t, 0.0).shape_rms
    assert got == pytest.approx(on.metrics.shape_rms, rel=1e-9)
    np.testing.assert_allclose(
        np.linalg.norm(on.magnetization, axis=1), t.moment_magnitude, rtol=1e-12
    )


def test_no_rescue_of_an_scp_end_below_the_targets_size(case, monkeypatch):
    """The same over-the-limit case with a uniform error below HOP_WHEN_UNIFORM_ABOVE: the
    rule does not run, and the design is the one without it, to the bit."""
    t, desired, kw = case
    kw = {**kw, "uniform_rms": 0.5 * cs.HOP_WHEN_UNIFORM_ABOVE, "scaled_starts": False,
          "continuation": (), "hops": 0}
    _over_the_limit(monkeypatch, t, desired)
    on = cs.design_coils_scp(t, Environment(), desired, COILS, **kw)
    monkeypatch.undo()
    _over_the_limit(monkeypatch, t, desired)
    off = cs.design_coils_scp(t, Environment(), desired, COILS, rescue_ends=False, **kw)
    np.testing.assert_array_equal(on.commands, off.commands)
    np.testing.assert_array_equal(on.magnetization, off.magnetization)
    assert not on.assessment.admissible


def _other(kw):
    mu_u, fields_u = kw["uniform_design"]
    return (cs._rotate(mu_u, np.full(len(mu_u), np.pi / 2)), fields_u)


def _runs_of_others(monkeypatch):
    """A list that grows by one per call of commands.fit_fields: once for the first start,
    and once per other candidate's pipeline."""
    import solvers.commands as commands

    seen = []
    fit = commands.fit_fields

    def counted(*args, **kwargs):
        seen.append(1)
        return fit(*args, **kwargs)

    monkeypatch.setattr(commands, "fit_fields", counted)
    return seen


@pytest.mark.parametrize("missed_by", [2.0, 1.1])
def test_the_other_candidates_run_only_far_from_the_halving(case, monkeypatch, missed_by):
    """With the target's size lowered to apply here, a uniform error set so that the design
    without the rule misses the halving by ``missed_by``: far off (2x, over
    OTHER_WHEN_MISSED_BY) the other candidate's pipeline runs, and the design returned is
    admissible, within every limit by hand and no worse than without it; close (1.1x) it
    does not run, and the design is the one without it, to the bit."""
    t, desired, kw = case
    monkeypatch.setattr(cs, "HOP_WHEN_UNIFORM_ABOVE", 0.0)
    kw = {**kw, "hops": 0}
    plain = cs.design_coils_scp(t, Environment(), desired, COILS, **kw)
    r = float(plain.metrics.shape_rms)
    kw["uniform_rms"] = r / (cs.CONTINUATION_WHEN_ABOVE * missed_by)
    base = cs.design_coils_scp(t, Environment(), desired, COILS, **kw)
    seen = _runs_of_others(monkeypatch)
    got = cs.design_coils_scp(t, Environment(), desired, COILS, other_designs=(_other(kw),), **kw)
    far = missed_by > cs.OTHER_WHEN_MISSED_BY
    assert len(seen) == (2 if far else 1)
    if far:
        _assert_kept_and_no_worse(t, desired, got, base)
    else:
        np.testing.assert_array_equal(got.commands, base.commands)
        np.testing.assert_array_equal(got.magnetization, base.magnetization)


def test_no_other_candidate_below_the_targets_size(case, monkeypatch):
    """A uniform error below HOP_WHEN_UNIFORM_ABOVE (1e-12 m, which the coils have not
    halved): the other candidates are not run, the design is the one without them."""
    t, desired, kw = case
    kw = {**kw, "uniform_rms": 1e-12, "hops": 2}
    plain = cs.design_coils_scp(t, Environment(), desired, COILS, **kw)
    seen = _runs_of_others(monkeypatch)
    got = cs.design_coils_scp(t, Environment(), desired, COILS, other_designs=(_other(kw),), **kw)
    assert len(seen) == 1
    np.testing.assert_array_equal(got.commands, plain.commands)
