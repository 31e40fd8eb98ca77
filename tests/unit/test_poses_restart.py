"""The order of the magnet-pose design's restart (solvers/poses.py, issue 19 scenario E).

Where the uniform design's field reverses between steps (a turn of more than 90 degrees,
measured here from the fields), the field-change-bounded restart runs in place of this
start's fits (which run only where the restart makes no design); where it does not, the
pipeline makes exactly the calls it makes without a restart.
The calls are recorded by wrapping `poses.fit_poses` and the restart callable; the fields
each fit was asked for identify which uniform design it realises. The design's note is
checked to name the uniform design the chosen candidate came from, with that design's own
RMS (its shapes' RMS recomputed here from the desired path, not read from the note's code).
"""

from __future__ import annotations

import re
import time
from dataclasses import replace

import numpy as np
import pytest

from solvers import commands, poses
from solvers.actuators import builtin
from solvers.design import design
from solvers.metrics import desired_shape_points
from solvers.model import Environment, Tentacle
from solvers.path import Obstacle, desired_from_angles
from solvers.problem import DesignOptions, DesignProblem

MAGNETS = builtin()["dual_magnet"][1]
MAX_FIELD = 0.01  # [T]
OPTS = DesignOptions(starts=1, seed=0, max_iterations=20, time_limit_s=600)
REVERSING = np.array([[0.0015, -0.004], [-0.0015, 0.004]])  # [T] cosine -1 between steps
# a small circle 30 mm aside and a clearance of 100 mm to keep from it: no shape keeps it,
# so no candidate is admissible
ASIDE = (Obstacle(center=(0.03, -0.01), radius=0.001),)


@pytest.fixture(scope="module")
def problem() -> DesignProblem:
    t = Tentacle(n_segments=2)
    desired, t = desired_from_angles(np.radians([4.0, -6.0]), t, Environment())
    return DesignProblem(
        tentacle=t, environment=Environment(), desired=desired, max_field=MAX_FIELD,
        source=MAGNETS,
    )


@pytest.fixture(scope="module")
def uniform(problem):
    return design(replace(problem, source=None), OPTS)


@pytest.fixture(scope="module")
def bent_one_way() -> tuple[DesignProblem, object]:
    """A path whose coil design from its uniform design is admissible whatever exact uniform
    design the SCP returns (measured: 5 of 5 inputs perturbed by 0.3 mrad and 1 uT, as
    against 1-4 of 5 on ``problem``'s path, where either of two coil designs comes out, one
    admissible 8.5 mm off the path, the other snapping 1.9 mm off)."""
    t = Tentacle(n_segments=2)
    desired, t = desired_from_angles(np.radians([4.0, 6.0]), t, Environment())
    p = DesignProblem(tentacle=t, environment=Environment(), desired=desired,
                      max_field=MAX_FIELD, source=MAGNETS)
    return p, design(replace(p, source=None), OPTS)


def _recorded(monkeypatch):
    """Wrap poses.fit_poses: the list of (fields (n, 2) as a tuple, ramps) of every call."""
    calls: list = []
    real = poses.fit_poses

    def fit(source, tentacle, desired, fields, limits, **kw):
        calls.append(("fit", tuple(np.asarray(fields).ravel()), bool(kw.get("ramps", False))))
        return real(source, tentacle, desired, fields, limits, **kw)

    monkeypatch.setattr(poses, "fit_poses", fit)
    return calls


def _run(problem, uniform_design, **kw):
    return poses.design_poses(
        problem.tentacle, problem.environment, problem.desired, MAGNETS, max_field_t=MAX_FIELD,
        uniform_design=uniform_design, refine=1, **kw,
    )


def _cosines(fields):
    B = np.asarray(fields)
    return np.sum(B[1:] * B[:-1], axis=1) / (
        np.linalg.norm(B[1:], axis=1) * np.linalg.norm(B[:-1], axis=1))


def test_reverses_is_a_turn_of_more_than_90_degrees(uniform):
    assert _cosines(REVERSING).min() < 0.0 and poses.reverses(REVERSING)
    assert _cosines(uniform.fields).min() > 0.0 and not poses.reverses(uniform.fields)
    for angle, turned in ((1.6, True), (1.5, False)):  # 91.7 and 85.9 degrees
        B = np.array([[0.004, 0.0], [0.004 * np.cos(angle), 0.004 * np.sin(angle)]])
        assert poses.reverses(B) is turned


def test_a_non_reversing_design_makes_the_same_calls_as_without_a_restart(
        problem, uniform, monkeypatch):
    calls = _recorded(monkeypatch)
    asked: list = []

    def restart():
        asked.append(1)
        return uniform.magnetization, REVERSING

    ud = (uniform.magnetization, uniform.fields)
    for kw in ({}, {"obstacles": ASIDE, "min_clearance": 0.1}):  # admissible, and not
        calls.clear()
        plain = _run(problem, ud, **kw)
        before = list(calls)
        calls.clear()
        again = _run(problem, ud, restart=restart, **kw)
        assert asked == []
        assert calls == before and len(before) >= 1
        assert [c[0] for c in again.candidates] == [c[0] for c in plain.candidates]
        np.testing.assert_array_equal(again.commands, plain.commands)
        np.testing.assert_array_equal(again.magnetization, plain.magnetization)


def test_a_reversing_design_runs_the_restart_in_place_of_its_own_fits(
        bent_one_way, monkeypatch):
    problem, uniform = bent_one_way  # its admissible case must not hang on a knife edge
    calls = _recorded(monkeypatch)
    bounded = (uniform.magnetization, uniform.fields)  # the restart's design: no reversal

    def restart():
        calls.append(("restart",))
        return bounded

    reversing = (uniform.magnetization, REVERSING)
    theirs = tuple(np.asarray(bounded[1]).ravel())
    # nothing admissible (the circle's clearance), no time limit: the restart first, its
    # ramp fit first, and no fit of the reversing fields at all
    res = _run(problem, reversing, restart=restart, obstacles=ASIDE, min_clearance=0.1)
    assert not res.assessment.admissible
    assert calls[0] == ("restart",)
    assert calls[1] == ("fit", theirs, True)
    assert all(c[1] == theirs for c in calls[1:]) and len(calls) >= 2
    labels = [c[0] for c in res.candidates]
    assert labels[0] == f"{poses.BOUNDED}, fitted along the ramps"
    assert all(lab.startswith((poses.BOUNDED, poses.BOUNDED_MAGNETISATION)) for lab in labels)
    assert sum(lab.startswith(poses.BOUNDED_MAGNETISATION) for lab in labels) == 1
    # admissible: the same order, the restart's candidate chosen
    calls.clear()
    ok = _run(problem, reversing, restart=restart)
    assert ok.assessment.admissible
    assert calls[0] == ("restart",) and all(c[1] == theirs for c in calls[1:])
    assert ok.selected.startswith((poses.BOUNDED, poses.BOUNDED_MAGNETISATION))
    # a restart that makes no design (too little time left for it): this start as without
    # a restart, the same calls and design
    calls.clear()
    alone = _run(problem, reversing, obstacles=ASIDE, min_clearance=0.1)
    before = list(calls)
    calls.clear()
    none = _run(problem, reversing, restart=lambda: None, obstacles=ASIDE, min_clearance=0.1,
                deadline=time.perf_counter() + 300.0)
    assert calls == before and len(before) >= 2
    assert all(c[1] == tuple(REVERSING.ravel()) for c in before)
    np.testing.assert_array_equal(none.commands, alone.commands)
    assert [c[0] for c in none.candidates] == [c[0] for c in alone.candidates]


def _note(res) -> str:
    return next(w for w in res.warnings if w.startswith("Designed for the permanent magnets"))


def _rms_mm(res, problem) -> float:
    """Full-shape RMS [mm] of a result's shapes, recomputed here: every link centre of every
    step's shape against the desired shape's link centres of that step (DESIGN §4)."""
    d = []
    for s in res.shapes:
        ref = desired_shape_points(problem.desired, problem.tentacle, s.step)[:, :2]
        d.append(np.asarray(s.centres)[:, :2] - 0.5 * (ref[:-1] + ref[1:]))
    d = np.concatenate(d)
    return 1e3 * float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def test_the_note_names_the_uniform_design_the_chosen_candidate_came_from(
        problem, uniform, monkeypatch):
    made: dict = {}
    real = poses.design_poses

    def spy(*args, **kw):
        # the uniform design handed over reverses: the bounded restart (the real one, on this
        # problem) runs first and, admissible, is chosen
        kw["uniform_design"] = (kw["uniform_design"][0], REVERSING)
        res = real(*args, **kw)
        made["restart"] = kw["restart"]
        return res

    monkeypatch.setattr(commands, "uniform_first", lambda inner, options, progress=None: uniform)
    monkeypatch.setattr(poses, "design_poses", spy)
    res = poses.design_with_magnets(problem, OPTS, refine=1)
    bounded = made["restart"].made
    assert bounded is not None and res.selected.startswith(
        (poses.BOUNDED, poses.BOUNDED_MAGNETISATION))
    note = _note(res)
    delta_mT = 1e3 * poses.RESTART_FIELD_CHANGE_SHARE * MAX_FIELD
    began = re.search(r"started from (.*?) \(([0-9.]+) mm full-shape RMS\)", note)
    assert began is not None, note
    assert f"<= {delta_mT:.3g} mT" in began.group(1)
    assert float(began.group(2)) == pytest.approx(_rms_mm(bounded, problem), abs=1.5e-3)
    unbounded = re.search(r"without that bound \(([0-9.]+) mm\)", note)
    assert unbounded is not None, note
    assert float(unbounded.group(1)) == pytest.approx(_rms_mm(uniform, problem), abs=1.5e-3)
    # the field of the bounded design keeps its bound, measured here
    B = np.asarray(bounded.fields)
    assert np.linalg.norm(np.diff(B, axis=0), axis=1).max() <= 1e-3 * delta_mT * (1 + 1e-6)
    # a non-reversing uniform design: the note names it, as before
    monkeypatch.setattr(poses, "design_poses", real)
    plain = poses.design_with_magnets(problem, OPTS, refine=1)
    note = _note(plain)
    began = re.search(r"started from the uniform design \(([0-9.]+) mm full-shape RMS\)", note)
    assert began is not None, note
    assert float(began.group(1)) == pytest.approx(_rms_mm(uniform, problem), abs=1.5e-3)
    assert "without that bound" not in note
