"""Stop 23's rule of the coil design (solvers/command_scp.py): where the best design misses
the halving by more than OTHER_WHEN_MISSED_BY after the continuation and the uniform
design's other candidates did not halve it, the pipeline runs once more from the
relaxation's magnetisation (``relaxation_start``, `command_scp.relaxation_start_of`),
computed only when reached:

* far off and not halved by the other candidates: the relaxation's start is tried (its
  label in ``candidates``), and the design returned is admissible, keeps the field limit at
  every link centre (magpylib ``Circle`` objects and a fresh insertion, independent of
  solvers/_fields.py), the current box and the power limit, and is no worse than without it;
* halved before, or not far off, or through design() where the target does not apply: the
  relaxation is never computed (`starts.relaxation_magnetization` not called);
* no relaxation (None): the design is the one without the rule, to the bit.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_coil_other_basins import COILS, MAX_FIELD, _assert_kept_and_no_worse, _other

from solvers import command_scp as cs
from solvers import starts
from solvers.model import Environment, Tentacle
from solvers.path import desired_from_angles
from solvers.problem import DesignOptions, DesignProblem

OPTIONS = DesignOptions(starts=1, seed=0)


@pytest.fixture(scope="module")
def case():
    from solvers.design import design

    t = Tentacle(n_segments=2)
    desired, t = desired_from_angles(np.radians([5.0, -8.0]), t, Environment())
    problem = DesignProblem(tentacle=t, environment=Environment(), desired=desired,
                            max_field=MAX_FIELD)
    uni = design(problem, OPTIONS)
    kw = {
        "max_field_t": MAX_FIELD, "uniform_design": (uni.magnetization, uni.fields),
        "max_iterations": 3, "continuation_iterations": 2, "continuation_final_iterations": 2,
        "hops": 0,
    }
    return t, desired, problem, kw


def _counted(monkeypatch, result=None):
    """Calls of starts.relaxation_magnetization (what `relaxation_start_of` calls), its
    answer replaced by ``result`` when given."""
    calls = []
    real = starts.relaxation_magnetization

    def counted(problem):
        calls.append(problem)
        return real(problem) if result is None else result(problem)

    monkeypatch.setattr(starts, "relaxation_magnetization", counted)
    return calls


def _uniform_rms(t, desired, kw, missed_by: float) -> float:
    """The uniform error at which the design without the rules (no other candidates, no
    relaxation) misses the halving by ``missed_by``."""
    plain = cs.design_coils_scp(t, Environment(), desired, COILS, **kw)
    return float(plain.metrics.shape_rms) / (cs.CONTINUATION_WHEN_ABOVE * missed_by)


def test_the_relaxations_start_is_tried_where_the_others_do_not_halve(case, monkeypatch):
    """Far off (the design without the rule misses the halving 1000x, so neither the other
    candidate nor the relaxation halves it): the relaxation is computed once, its start's
    end is listed under RELAXATION_LABEL, and the design returned is admissible, within
    every limit by hand, its RMS that of its fresh insertion, and no worse than the design
    with the other candidate alone."""
    t, desired, problem, kw = case
    monkeypatch.setattr(cs, "HOP_WHEN_UNIFORM_ABOVE", 0.0)
    kw = {**kw, "uniform_rms": _uniform_rms(t, desired, kw, 1000.0)}
    others = (_other(kw),)
    base = cs.design_coils_scp(t, Environment(), desired, COILS, other_designs=others, **kw)
    calls = _counted(monkeypatch)
    got = cs.design_coils_scp(
        t, Environment(), desired, COILS, other_designs=others,
        relaxation_start=cs.relaxation_start_of(problem, OPTIONS), **kw,
    )
    assert len(calls) == 1
    assert calls[0].source is None
    labels = [c[0] for c in got.candidates]
    assert any(lab.startswith(cs.RELAXATION_LABEL) for lab in labels), labels
    assert not any(lab.startswith(cs.RELAXATION_LABEL) for lab in (c[0] for c in base.candidates))
    _assert_kept_and_no_worse(t, desired, got, base)


@pytest.mark.parametrize("missed_by", [0.9, 1.1])
def test_no_relaxation_where_halved_or_not_far_off(case, monkeypatch, missed_by):
    """Halved by the design without the rules (0.9x the halving) or close to it (1.1x, under
    OTHER_WHEN_MISSED_BY): the relaxation is never computed, and the design is the one
    without the rule, to the bit."""
    t, desired, problem, kw = case
    monkeypatch.setattr(cs, "HOP_WHEN_UNIFORM_ABOVE", 0.0)
    kw = {**kw, "uniform_rms": _uniform_rms(t, desired, kw, missed_by),
          "other_designs": (_other(kw),)}
    base = cs.design_coils_scp(t, Environment(), desired, COILS, **kw)
    calls = _counted(monkeypatch)
    got = cs.design_coils_scp(t, Environment(), desired, COILS,
                              relaxation_start=cs.relaxation_start_of(problem, OPTIONS), **kw)
    assert calls == []
    np.testing.assert_array_equal(got.commands, base.commands)
    np.testing.assert_array_equal(got.magnetization, base.magnetization)


def test_design_with_coils_computes_no_relaxation_where_the_target_does_not_apply(monkeypatch):
    """The whole design with a coil source (design() -> commands.design_with_source) on a
    small case whose uniform design misses by less than HOP_WHEN_UNIFORM_ABOVE: the
    relaxation's start is passed to the coil design, never computed."""
    from dataclasses import replace

    from solvers.design import design

    t = Tentacle(n_segments=2)
    desired, t = desired_from_angles(np.radians([5.0, -8.0]), t, Environment())
    problem = DesignProblem(tentacle=t, environment=Environment(), desired=desired,
                            max_field=MAX_FIELD, source=COILS)
    seen = []
    real = cs.design_coils_scp

    def spy(*args, **kwargs):
        seen.append(kwargs.get("relaxation_start"))
        return real(*args, **kwargs)

    monkeypatch.setattr(cs, "design_coils_scp", spy)
    calls = _counted(monkeypatch)
    out = design(problem, replace(OPTIONS, time_limit_s=60.0))
    assert len(seen) == 1 and callable(seen[0])
    assert out.metrics.shape_rms < cs.HOP_WHEN_UNIFORM_ABOVE
    assert calls == []


def test_no_relaxation_no_change(case, monkeypatch):
    """The relaxation gives nothing (None): far off as above, the design is the one without
    the rule, to the bit, and no candidate carries its label."""
    t, desired, problem, kw = case
    monkeypatch.setattr(cs, "HOP_WHEN_UNIFORM_ABOVE", 0.0)
    kw = {**kw, "uniform_rms": _uniform_rms(t, desired, kw, 1000.0),
          "other_designs": (_other(kw),)}
    base = cs.design_coils_scp(t, Environment(), desired, COILS, **kw)
    calls = _counted(monkeypatch, result=lambda p: None)
    got = cs.design_coils_scp(t, Environment(), desired, COILS,
                              relaxation_start=cs.relaxation_start_of(problem, OPTIONS), **kw)
    assert len(calls) == 1
    np.testing.assert_array_equal(got.commands, base.commands)
    np.testing.assert_array_equal(got.magnetization, base.magnetization)
    assert not any(c[0].startswith(cs.RELAXATION_LABEL) for c in got.candidates)


def test_no_relaxation_in_3d(case):
    """The relaxation is planar: a 3-D problem gets None without computing it."""
    from solvers.spatial import SpatialEnvironment

    _, _, problem, _ = case
    spatial = type("P", (), {"environment": SpatialEnvironment(), "tentacle": problem.tentacle})
    assert cs.relaxation_start_of(spatial, OPTIONS)(None) is None


def test_the_relaxations_fields_come_from_a_fixed_design_without_the_tip_driven_comparison(
    case, monkeypatch
):
    """The start's fields are a fixed-magnetisation uniform design's at the relaxation's
    moments; only they are read, so the design runs without the request's (default)
    tip-driven comparison, whose phases it would run and never return."""
    import importlib
    from dataclasses import replace

    design_module = importlib.import_module("solvers.design")  # (solvers.design: the function)

    _, _, problem, _ = case
    assert problem.compare_baseline  # the request's default
    asked = []
    real = design_module.design

    def spy(p, options=None, **kw):
        asked.append(p)
        return real(p, options, **kw)

    monkeypatch.setattr(design_module, "design", spy)
    mu, fields = cs.relaxation_start_of(problem, OPTIONS)(None)
    assert len(asked) == 1
    fixed = asked[0]
    assert fixed.magnetization_mode == "fixed" and not fixed.compare_baseline
    np.testing.assert_array_equal(fixed.fixed_magnetization, mu)
    alone = real(replace(problem, magnetization_mode="fixed", fixed_magnetization=mu,
                         compare_baseline=False), OPTIONS)
    np.testing.assert_array_equal(fields, alone.fields)
    np.testing.assert_array_equal(alone.magnetization, mu)  # the moments kept as given


def test_coils_that_make_no_field_at_the_tentacle_are_a_problem_error():
    from solvers.errors import ProblemError

    with pytest.raises(ProblemError, match="no field at the desired shape"):
        cs.current_scale(np.zeros((4, 3, 8)), MAX_FIELD)
    with pytest.raises(ProblemError):
        cs.current_scale(np.full((4, 3, 8), np.nan), MAX_FIELD)
    # and a field: the limit over the strongest per-ampere field at any link centre
    A = np.zeros((2, 3, 2))
    A[1, :, 0] = (3e-4, 4e-4, 0.0)  # 5e-4 T/A
    assert cs.current_scale(A, MAX_FIELD) == pytest.approx(MAX_FIELD / 5e-4)
