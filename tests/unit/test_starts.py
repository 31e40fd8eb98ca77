"""The start that does not depend on the seed (solvers/starts.py) and what it means for the
answer.

The S-curve of issue 17 (tests/data/s_curve.json, 2 starts) answered 0.61-1.20 mm full-shape
RMS depending on the seed alone: its second start was a random direction. The relaxation's
start, run when the seed's starts miss the path, makes the answer a property of the request.
Independent truths: the start's relaxation has the optimum of certificate.py's (another
formulation, another solver interface, 1e-8), at a point that meets every constraint.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from api_schemas import DesignRequest
from service import convert
from solvers import certificate, starts
from solvers.assessment import FOLLOW_TOLERANCE
from solvers.design import design
from solvers.model import Environment, Tentacle
from solvers.path import desired_from_angles
from solvers.problem import DesignOptions, DesignProblem
from solvers.result import DesignStatus
from tentacle_cli._local import _NO_CAPS

DATA = Path(__file__).resolve().parents[1] / "data"
RELAXATION = "relaxation magnetisation"


def _s_curve(seed: int) -> tuple[DesignProblem, DesignOptions]:
    """The S-curve request with ``seed``, and a time limit no loaded machine reaches (the
    answer, not the time, is under test: a cut design runs fewer starts)."""
    body = json.loads((DATA / "s_curve.json").read_text())
    request = DesignRequest.model_validate(body)
    problem = convert.to_problem(request, max_segments=64)
    options, _, _ = convert.to_options(request.solver, _NO_CAPS)
    return problem, dataclasses.replace(options, seed=seed, time_limit_s=600.0)


def test_the_s_curve_answer_does_not_depend_on_the_seed() -> None:
    """Seeds 0, 5 and 7 answered 0.87, 1.18 and 0.62 mm before: the designs must be
    admissible, follow the path within the tentacle's radius and agree within 0.1 mm
    full-shape RMS (2-D)."""
    rms = []
    for seed in (0, 5, 7):
        problem, options = _s_curve(seed)
        res = design(problem, options)
        assert res.status is not DesignStatus.TIME_LIMIT, seed
        assert res.assessment is not None and res.assessment.admissible, seed
        assert res.metrics.shape_rms < problem.tentacle.radius, seed
        rms.append(res.metrics.shape_rms)
    assert max(rms) - min(rms) <= 0.1e-3, rms


def _problem(angles, L: int = 1, **kw) -> DesignProblem:
    n = len(angles)
    t = Tentacle(n_segments=n, links_per_segment=L)
    env = Environment()
    q = np.zeros(n * L)
    q[::L] = angles
    desired, t = desired_from_angles(q, t, env)
    return DesignProblem(tentacle=t, environment=env, desired=desired, **kw)


@pytest.mark.parametrize("change", [None, 0.002])
def test_the_start_relaxation_is_the_certificate_relaxation(change) -> None:
    """Posed to Clarabel directly, the start's relaxation has the optimum of certificate.py's
    (cvxpy, 1e-8), at a feasible X: PSD, X_00 = 1, unit moment traces, fields in the disk and
    within the change bound, the gauge; its objective is the norm of the lifted residual."""
    rng = np.random.default_rng(9)
    problem = _problem(rng.uniform(-0.25, 0.25, 4), L=2, max_field_change=change)
    X, value = starts.solve_start_relaxation(problem)
    ref = certificate.solve_relaxation(problem)
    assert value == pytest.approx(ref.value, rel=1e-4, abs=1e-6 * ref.scale)
    n, tol = problem.tentacle.n_segments, 1e-5
    assert np.linalg.eigvalsh(X).min() >= -tol
    assert X[0, 0] == pytest.approx(1.0, abs=tol)
    for s in range(n):
        assert X[1 + 2 * s, 1 + 2 * s] + X[2 + 2 * s, 2 + 2 * s] == pytest.approx(1.0, abs=tol)
    v = 1 + 2 * n
    tr = [X[v + 2 * k, v + 2 * k] + X[v + 2 * k + 1, v + 2 * k + 1] for k in range(n)]
    assert max(tr) <= 1.0 + tol
    if change is not None:
        for k in range(1, n):
            a, b = v + 2 * k, v + 2 * (k - 1)
            d = tr[k] + tr[k - 1] - 2 * (X[a, b] + X[a + 1, b + 1])
            assert d <= (change / problem.max_field) ** 2 + tol
    np.testing.assert_allclose(X[0, 1:3], problem.environment.e_ins, atol=tol)
    c, A, _ = certificate._affine_map(problem)
    assert value == pytest.approx(float(np.linalg.norm(c + A @ X.ravel(order="F"))), rel=1e-4)


def test_the_relaxation_magnetisation_is_a_valid_magnetisation_in_the_gauge() -> None:
    problem = _problem(np.random.default_rng(3).uniform(-0.2, 0.2, 4))
    C = problem.tentacle.moment_magnitude
    mu = starts.relaxation_magnetization(problem)
    X, _ = starts.solve_start_relaxation(problem)
    np.testing.assert_allclose(mu, certificate.extract_design(problem, X)[0], atol=1e-12 * C)
    np.testing.assert_allclose(np.linalg.norm(mu, axis=1), C, rtol=1e-12)
    np.testing.assert_allclose(mu[0] / C, problem.environment.e_ins, atol=1e-6)


class _Broken:
    """Clarabel standing in: raises, or returns a solution of NaN."""

    def __init__(self, *a, raise_: bool) -> None:
        self.raise_, self.size = raise_, a[1].size

    def solve(self):
        if self.raise_:
            raise RuntimeError("solver crashed")
        return type("Sol", (), {"x": np.full(self.size, np.nan)})()


@pytest.mark.parametrize("raise_", [True, False])
def test_a_failed_relaxation_gives_no_start(monkeypatch, raise_: bool) -> None:
    import clarabel

    problem = _problem(np.random.default_rng(6).uniform(-0.2, 0.2, 3))
    monkeypatch.setattr(clarabel, "DefaultSolver", lambda *a: _Broken(*a, raise_=raise_))
    assert starts.solve_start_relaxation(problem) is None
    assert starts.relaxation_magnetization(problem) is None


def _count_relaxations(monkeypatch) -> list[int]:
    real = starts.solve_start_relaxation
    calls: list[int] = []

    def counted(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(starts, "solve_start_relaxation", counted)
    return calls


def test_a_path_already_followed_gets_no_extra_start(monkeypatch) -> None:
    """A gentle 3-segment curve is followed by the seed's own starts: the relaxation is not
    even solved, and the design is the one its starts give."""
    calls = _count_relaxations(monkeypatch)
    problem = _problem(np.radians([4.0, -3.0, 5.0]))
    res = design(problem, DesignOptions(starts=2, certificate=False))
    assert res.metrics.shape_rms <= FOLLOW_TOLERANCE and res.assessment.admissible
    assert not calls and res.n_starts == 2
    assert not any(RELAXATION in c.label for c in res.candidates)


def test_a_missed_path_gets_the_relaxation_start_through_both_phases(monkeypatch) -> None:
    """On the S-curve the seed's starts miss (0.87 mm for seed 0): the relaxation's start is
    run once, labelled after the request's starts, polished, and the answer is no worse
    than every candidate the seed's starts gave."""
    calls = _count_relaxations(monkeypatch)
    problem, options = _s_curve(0)
    res = design(problem, options)
    assert len(calls) == 1 and res.n_starts == options.starts + 1
    extra = [c for c in res.candidates if RELAXATION in c.label]
    assert [c.label for c in extra] == [f"start {options.starts + 1} ({RELAXATION})"]
    assert any(h.phase.startswith("reached_shape") and h.start == options.starts + 1
               for h in res.history)
    others = [c for c in res.candidates if RELAXATION not in c.label]
    assert (0, res.metrics.shape_rms) <= min((c.bad_steps, c.score) for c in others)


def test_beyond_the_size_limit_there_is_no_extra_start(monkeypatch) -> None:
    calls = _count_relaxations(monkeypatch)
    monkeypatch.setattr(starts, "RELAXATION_START_MAX_SEGMENTS", 4)
    problem, options = _s_curve(0)  # 5 segments
    res = design(problem, options)
    assert not calls and res.n_starts == options.starts


def test_a_design_whose_relaxation_fails_still_answers(monkeypatch) -> None:
    monkeypatch.setattr(starts, "solve_start_relaxation", lambda *a, **k: None)
    problem, options = _s_curve(0)
    res = design(problem, options)
    assert res.n_starts == options.starts and res.assessment.admissible
    assert not any(RELAXATION in c.label for c in res.candidates)


@pytest.mark.parametrize("better", [0, 1, 2])
def test_the_relaxation_start_is_polished_only_where_it_would_have_ranked(better: int) -> None:
    """Ranked with the request's starts by the same promise, it gets the reached-shape phase
    only if fewer than reached_shape_starts (here 2) of them were more promising."""
    import time

    from solvers.design import _Design

    problem, options = _s_curve(0)
    job = _Design(problem, options.resolved(problem.tentacle.n_links), time.perf_counter())
    free = np.ones(problem.tentacle.n_segments)
    free[0] = 0.0
    ranked = [(0, 0.0)] * better + [(9, 1.0)] * 3  # more, then less promising than any run
    run = starts.relaxation_candidate(job, job, [], 3, free, ranked, 2)
    assert run is not None and run.label == f"start 3 ({RELAXATION})"
    phases = {h.phase.split("/")[0] for o in run.outcomes for h in o.history}
    assert ("reached_shape" in phases) == (better < 2), phases


def test_a_three_dimensional_problem_gets_no_relaxation_start(monkeypatch) -> None:
    """The relaxation is of the planar torque residual: a 3-D problem (scp3d) gets none,
    and it is not even solved."""
    from types import SimpleNamespace

    from solvers.spatial import SpatialEnvironment

    calls = _count_relaxations(monkeypatch)
    coarse = SimpleNamespace(ctx=SimpleNamespace(n=3),
                             problem=SimpleNamespace(environment=SpatialEnvironment()))
    assert starts.relaxation_candidate(coarse, coarse, [], 4, np.ones(3), [], 2) is None
    assert not calls
