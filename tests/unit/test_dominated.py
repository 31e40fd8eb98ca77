"""A candidate whose reached-shape run stays far behind an admissible candidate already found
is stopped (solvers/design.py ``_Design.dominated``), and the design is unchanged.

tests/data/dominated_start_n6.json is benchmarks/designs.py's first n = 6 path (seed 0) as a
one-start request. The axial start's candidate is admissible at 0.17 mm; the relaxation's
start (solvers/starts.py) then gets a reached-shape phase that, polished to the end, stays
above 20 times the axial candidate's merit and is rescued to about 30 times it: it was
never going to be chosen. Independent truth: the same design with the rule off.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np

from api_schemas import DesignRequest
from service import convert
from solvers.design import design
from tentacle_cli._local import _NO_CAPS

DATA = Path(__file__).resolve().parents[1] / "data"
RELAXATION = "relaxation magnetisation"


def _request():
    body = json.loads((DATA / "dominated_start_n6.json").read_text())
    request = DesignRequest.model_validate(body)
    problem = convert.to_problem(request, max_segments=64)
    options, _, _ = convert.to_options(request.solver, _NO_CAPS)
    # the answer, not the time, is under test: no loaded machine reaches this limit
    return problem, dataclasses.replace(options, time_limit_s=600.0)


def _reached_iterations(res, start: int) -> int:
    return sum(1 for h in res.history
               if h.start == start and h.phase.startswith("reached_shape")
               and not h.phase.endswith("/endgame"))


def test_a_dominated_candidate_is_stopped_and_the_design_is_unchanged(monkeypatch) -> None:
    problem, options = _request()
    module = sys.modules[design.__module__]
    stopped = design(problem, options)
    monkeypatch.setattr(module, "DOMINATED_FACTOR", math.inf)
    full = design(problem, options)

    assert stopped.selected == full.selected and RELAXATION not in full.selected
    np.testing.assert_array_equal(stopped.magnetization, full.magnetization)
    np.testing.assert_array_equal(stopped.fields, full.fields)
    assert stopped.metrics.shape_rms == full.metrics.shape_rms
    assert stopped.status == full.status

    # fully polished, the relaxation's candidate ends far behind the one chosen ...
    extra = next(c for c in full.candidates if RELAXATION in c.label)
    chosen = next(c for c in full.candidates if c.label == full.selected)
    assert chosen.bad_steps == 0 and extra.score > 2 * chosen.score
    # ... and with the rule its reached-shape work stops early (a start of its own: the
    # axial start's runs are identical in both)
    start = int(extra.label.split()[1])
    assert _reached_iterations(stopped, start) < _reached_iterations(full, start) / 2
    assert _reached_iterations(stopped, 1) == _reached_iterations(full, 1)
    assert stopped.iterations < full.iterations
