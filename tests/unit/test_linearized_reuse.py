"""The reached-shape SCP's reuse of a linearisation (solvers/command_scp.py,
`_linearized_key`): two points with one key have the same linearisation to the bit, a key
tells apart commands one ulp apart, and a run that reuses linearisations is the run that
linearises every time (the code it replaces), to the bit: on a small case (no reuse
there) and on the S-curve's coil design, where the SCP returns to points it linearised."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from test_command_scp import COILS, MAX_FIELD, _problem, two_segment_case  # tests/unit/

from api_schemas import DesignRequest
from service import convert
from solvers import command_scp as cs
from solvers.design import design
from solvers.model import Environment
from tentacle_cli._local import _NO_CAPS


@pytest.fixture(scope="module")
def case():
    t, desired, mu, start = two_segment_case()
    return t, desired, mu, start, _problem(t, desired)


def _equal(a, b) -> bool:
    if isinstance(a, (tuple, list)):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b, strict=True))
    if a is None or b is None:
        return a is b
    return np.array_equal(np.asarray(a), np.asarray(b))


def test_one_key_one_linearisation_and_an_ulp_tells_keys_apart(case):
    t, _, mu, start, prob = case
    free = np.ones(t.n_segments, dtype=bool)
    p1 = cs.judge(prob, mu, start, 0.0, None)
    p2 = cs.judge(prob, mu.copy(), start.copy(), 0.0, None)  # an insertion of its own
    assert p1.states[0].equilibrium is not p2.states[0].equilibrium
    assert cs._linearized_key(prob, p1) == cs._linearized_key(prob, p2)
    assert _equal(cs._linearize(prob, p1, free), cs._linearize(prob, p2, free))
    nudged = start.copy()
    nudged[0, 0] = np.nextafter(nudged[0, 0], np.inf)
    p3 = cs.judge(prob, mu, nudged, 0.0, None)
    assert cs._linearized_key(prob, p3) != cs._linearized_key(prob, p1)


def test_a_run_with_reuse_is_the_run_without_to_the_bit(case, monkeypatch):
    t, desired, mu, start, _ = case

    def run():
        calls = []
        real = cs._linearize

        def counted(prob, pt, free):
            calls.append(1)
            return real(prob, pt, free)

        monkeypatch.setattr(cs, "_linearize", counted)
        out = cs.reached_scp(t, Environment(), desired, COILS, mu, start, max_field_t=MAX_FIELD)
        monkeypatch.undo()
        return out, len(calls)

    reused, n_reused = run()
    monkeypatch.setattr(cs, "_linearized_key", lambda prob, pt: None)
    fresh, n_fresh = run()
    assert n_reused <= n_fresh
    assert np.array_equal(reused.best.mu, fresh.best.mu)
    assert np.array_equal(reused.best.commands, fresh.best.commands)
    assert reused.history == fresh.history
    assert (reused.iterations, reused.status) == (fresh.iterations, fresh.status)
    for a, b in zip(reused.best.insertion.shapes, fresh.best.insertion.shapes, strict=True):
        assert np.array_equal(a.points, b.points)


def test_the_s_curves_coil_design_with_reuse_is_the_design_without(monkeypatch):
    body = json.loads((Path(__file__).parents[1] / "data" / "s_curve.json").read_text())
    request = DesignRequest.model_validate(body)
    problem = convert.to_problem(request, max_segments=64)
    options, _, _ = convert.to_options(request.solver, _NO_CAPS)
    u = design(problem, dataclasses.replace(options, time_limit_s=600.0))
    kw = {
        "max_field_t": problem.max_field,
        "obstacles": tuple(problem.obstacles),
        "min_clearance": problem.min_clearance,
        "uniform_design": (u.magnetization, u.fields),
        "uniform_rms": u.metrics.shape_rms,
        "hops": 0,
    }

    def run():
        calls = []
        real = cs._linearize
        monkeypatch.setattr(cs, "_linearize", lambda p, pt, f: (calls.append(1), real(p, pt, f))[1])
        out = cs.design_coils_scp(
            problem.tentacle, problem.environment, problem.desired, COILS, **kw
        )
        monkeypatch.undo()
        return out, len(calls)

    reused, n_reused = run()
    monkeypatch.setattr(cs, "_linearized_key", lambda prob, pt: None)
    fresh, n_fresh = run()
    assert n_reused < n_fresh  # the reuse is exercised here
    assert np.array_equal(reused.magnetization, fresh.magnetization)
    assert np.array_equal(reused.commands, fresh.commands)
    assert len(reused.shapes) == len(fresh.shapes)
    for a, b in zip(reused.shapes, fresh.shapes, strict=True):
        assert np.array_equal(a.points, b.points)
        assert a.stability_margin == b.stability_margin
