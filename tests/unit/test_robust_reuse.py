"""The robust stage's reuse of insertions and its early exit change no number
(solvers/robustness.py ``sampled_report``, solvers/robust_design.py ``selection_pick``).

The reference each time is the same computation without the saving: a report that inserts
every sample itself, a screen run to its end, a pick made with neither saving.
"""

from __future__ import annotations

import math
from dataclasses import fields as dc_fields
from dataclasses import is_dataclass, replace

import numpy as np
import pytest
from planar_paths import gentle_curve  # tests/unit/

import solvers.robust_design as rd
import solvers.robustness as rb
from solvers import Environment, Tentacle
from solvers.design import design, tip_driven_design
from solvers.errors import ProblemError
from solvers.path import Wall, desired_from_points
from solvers.problem import DesignOptions, DesignProblem
from solvers.robustness import Tolerances, robust_key, robustness_report, sampled_report

MAX_FIELD = 0.02  # [T]
TOL = Tolerances(remanence_rel=0.1, young_modulus_rel=0.2,
                 magnetization_angle=math.radians(5.0), samples=24, seed=3)


def _walled(n: int = 3, gap: float = 0.4e-3):
    """A design whose tip passes ``gap`` from a wall beside its last reached shape: some
    sampled tentacles touch it."""
    env = Environment()
    desired, t = desired_from_points(gentle_curve(n), Tentacle(n_segments=n), env, n_segments=n)
    free = DesignProblem(tentacle=t, environment=env, desired=desired, max_field=MAX_FIELD)
    mu, B = tip_driven_design(free)
    tip = desired.points[-1]
    x = tip[0] + t.radius + gap
    wall = Wall(np.array([[x, tip[1] + 0.03], [x, tip[1] - 0.01]]))
    return replace(free, obstacles=(wall,)), mu, B


def _args(problem: DesignProblem) -> dict:
    return {"obstacles": tuple(problem.obstacles), "desired": problem.desired,
            "max_field": problem.max_field, "min_clearance": problem.min_clearance}


def _same(a, b) -> bool:
    """Equal bit for bit, through dataclasses, dicts, sequences and arrays."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(a, b)
    if is_dataclass(a) and not isinstance(a, type):
        return type(a) is type(b) and all(_same(getattr(a, f.name), getattr(b, f.name))
                                          for f in dc_fields(a))
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, tuple | list):
        return len(a) == len(b) and all(_same(u, v) for u, v in zip(a, b, strict=True))
    return a == b


def _assert_same_report(a, b) -> None:
    """Every number of two reports equal but the time they took."""
    for f in dc_fields(a):
        if f.name != "time_s":
            assert _same(getattr(a, f.name), getattr(b, f.name)), f.name


def test_a_report_reusing_a_screens_insertions_equals_one_that_inserts_them(monkeypatch) -> None:
    problem, mu, B = _walled()
    t, env = problem.tentacle, problem.environment
    fresh = robustness_report(t, env, mu, B, TOL, **_args(problem))
    assert 0.0 < fresh.admissible_fraction < 1.0  # the case has both kinds of samples
    screen, done = sampled_report(t, env, mu, B, replace(TOL, samples=8), **_args(problem))
    calls = []
    real = rb.insert
    monkeypatch.setattr(rb, "insert", lambda *a, **k: calls.append(1) or real(*a, **k))
    again, _ = sampled_report(t, env, mu, B, TOL, reuse=done, **_args(problem))
    assert len(calls) == TOL.samples - 8  # neither the nominal nor the first 8 again
    assert all(a is b for a, b in zip(again.outcomes[:8], done.outcomes, strict=True))
    _assert_same_report(again, fresh)
    # a smaller report from a larger one's insertions is that smaller report
    small, _ = sampled_report(t, env, mu, B, replace(TOL, samples=8),
                              reuse=sampled_report(t, env, mu, B, TOL, **_args(problem))[1],
                              **_args(problem))
    _assert_same_report(small, screen)
    # insertions of other draws are refused, not silently mixed in
    with pytest.raises(ProblemError, match="first draws"):
        sampled_report(t, env, mu, B, replace(TOL, seed=4), reuse=done, **_args(problem))


def _variants(problem, mu, B):
    """Designs of differing fragility near the wall: the fields scaled, one beyond the
    actuator's limit (its nominal tentacle is inadmissible)."""
    out = [(mu, B * f) for f in (1.0, 0.97, 1.03, 0.9, 1.08)]
    over = B * (1.2 * problem.max_field / float(np.max(np.linalg.norm(B, axis=1))))
    return [*out, (mu, over)]


def test_a_screen_gives_up_only_when_its_full_screen_loses_to_the_incumbent() -> None:
    problem, mu, B = _walled()
    t, env = problem.tentacle, problem.environment
    screen = replace(TOL, samples=16)
    full = [robustness_report(t, env, m, b, screen, **_args(problem))
            for m, b in _variants(problem, mu, B)]
    gave_up = immediately = 0
    for inc in full:
        lost = rd._screen_lost(inc, screen.samples)
        assert lost is not None
        for (m, b), ref in zip(_variants(problem, mu, B), full, strict=True):
            rep, done = sampled_report(t, env, m, b, screen, give_up=lost, **_args(problem))
            if rep is None:
                gave_up += 1
                immediately += not done.outcomes
                assert robust_key(ref) > robust_key(inc)  # it could not have been picked
                assert len(done.outcomes) <= screen.samples
            else:
                _assert_same_report(rep, ref)
    assert gave_up >= 3 and immediately >= 1  # both rules fired in this case


def test_selection_pick_is_the_same_with_and_without_the_savings(monkeypatch) -> None:
    n = 3
    env = Environment()
    desired, t = desired_from_points(gentle_curve(n), Tentacle(n_segments=n), env, n_segments=n)
    problem = DesignProblem(tentacle=t, environment=env, desired=desired, max_field=MAX_FIELD)
    found = design(problem, DesignOptions(starts=6))
    # judge it against the worst admissible start, so that every other is in the pool
    ok = [c for c in found.candidates if c.assessment.admissible]
    base = max(ok, key=lambda c: c.metrics.shape_rms)
    nominal = replace(found, magnetization=base.magnetization, fields=base.fields,
                      shapes=base.shapes, metrics=base.metrics, assessment=base.assessment,
                      selected=base.label)
    with_savings = rd.selection_pick(problem, nominal, TOL, math.inf)
    assert with_savings is not None
    real = rd._sampled
    monkeypatch.setattr(rd, "_screen_lost", lambda *a: None)
    monkeypatch.setattr(rd, "_sampled", lambda *a, reuse=None, give_up=None:
                        real(*a, reuse=None, give_up=give_up))
    without = rd.selection_pick(problem, nominal, TOL, math.inf)
    assert without is not None
    assert with_savings[0].label == without[0].label
    _assert_same_report(with_savings[1], without[1])
