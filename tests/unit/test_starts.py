"""Where the torque phase starts (solvers/starts.py) and what it means for the answer.

The S-curve of issue 17 (tests/data/s_curve.json, 2 starts) answered 0.61-1.20 mm full-shape
RMS depending on the seed alone: its second start was a random direction. The deterministic
core (axial, then the relaxation's read-off) makes the answer a property of the request.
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
from solvers.design import _random_magnetization, design
from solvers.model import Environment, Tentacle, axial_magnetization
from solvers.path import desired_from_angles
from solvers.problem import DesignOptions, DesignProblem
from solvers.residuals import Context
from solvers.starts import StartPlan
from tentacle_cli._local import _NO_CAPS

DATA = Path(__file__).resolve().parents[1] / "data"


def _s_curve(seed: int) -> tuple[DesignProblem, DesignOptions]:
    body = json.loads((DATA / "s_curve.json").read_text())
    request = DesignRequest.model_validate(body)
    problem = convert.to_problem(request, max_segments=64)
    options, _, _ = convert.to_options(request.solver, _NO_CAPS)
    return problem, dataclasses.replace(options, seed=seed)


def test_the_s_curve_answer_does_not_depend_on_the_seed() -> None:
    """Seeds 0, 5 and 7 answered 0.87, 1.18 and 0.62 mm before the deterministic core: the
    designs must be admissible and agree within 0.1 mm full-shape RMS (2-D)."""
    rms = []
    for seed in (0, 5, 7):
        problem, options = _s_curve(seed)
        res = design(problem, options)
        assert res.assessment is not None and res.assessment.admissible, seed
        assert res.metrics.shape_rms < problem.tentacle.radius, seed  # it follows the path
        rms.append(res.metrics.shape_rms)
    assert max(rms) - min(rms) <= 0.1e-3, rms


def _problem(angles, L: int = 1) -> DesignProblem:
    n = len(angles)
    t = Tentacle(n_segments=n, links_per_segment=L)
    env = Environment()
    q = np.zeros(n * L)
    q[::L] = angles
    desired, t = desired_from_angles(q, t, env)
    return DesignProblem(tentacle=t, environment=env, desired=desired)


def _ctx(problem: DesignProblem) -> Context:
    return Context(tentacle=problem.tentacle, environment=problem.environment,
                   desired=problem.desired, obstacles=(), max_field=problem.max_field,
                   stability_rank=2)


def _plan(problem: DesignProblem, seed: int) -> StartPlan:
    return StartPlan(problem, _ctx(problem), seed)


def test_the_core_is_axial_then_the_relaxation_whatever_the_seed() -> None:
    problem = _problem(np.random.default_rng(3).uniform(-0.2, 0.2, 4))
    C = problem.tentacle.moment_magnitude
    a, b = _plan(problem, 0), _plan(problem, 11)
    mu0, kind0 = a.start(0)
    assert kind0 == "axial"
    np.testing.assert_array_equal(mu0, axial_magnetization(problem.tentacle, problem.environment))
    mu1, kind1 = a.start(1)
    assert kind1 == "relaxation"
    # a property of the path: another seed reads off the same magnetisation
    assert b.start(0)[1] == "axial"
    np.testing.assert_array_equal(b.start(1)[0], mu1)
    # the read-off of the relaxation (certificate.extract_design), a valid magnetisation
    X, _ = starts.solve_start_relaxation(problem)
    np.testing.assert_allclose(mu1, certificate.extract_design(problem, X)[0], atol=1e-12 * C)
    np.testing.assert_allclose(np.linalg.norm(mu1, axis=1), C, rtol=1e-12)
    np.testing.assert_allclose(mu1[0] / C, problem.environment.e_ins, atol=1e-6)


@pytest.mark.parametrize("change", [None, 0.002])
def test_the_start_relaxation_is_the_certificate_relaxation(change) -> None:
    """Posed to Clarabel directly, the start's relaxation has the optimum of certificate.py's
    (cvxpy, 1e-8), at a feasible X: PSD, X_00 = 1, unit moment traces, fields in the disk and
    within the change bound, the gauge; its objective is the norm of the lifted residual."""
    rng = np.random.default_rng(9)
    problem = dataclasses.replace(_problem(rng.uniform(-0.25, 0.25, 4), L=2),
                                  max_field_change=change)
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


def test_the_seed_draws_the_starts_beyond_the_core_as_it_did_before() -> None:
    """Starts 2, 3, ... (0-based) are the seed's random directions, in the order the seed's
    generator draws them, and another seed draws others."""
    problem = _problem(np.random.default_rng(4).uniform(-0.2, 0.2, 4))
    plan = _plan(problem, 7)
    rng = np.random.default_rng(7)
    drawn = [plan.start(s) for s in range(5)]
    assert [k for _, k in drawn] == ["axial", "relaxation", "random", "random", "random"]
    for mu, _ in drawn[2:]:
        np.testing.assert_array_equal(mu, _random_magnetization(_ctx(problem), rng))
    other = _plan(problem, 8)
    assert not np.allclose([other.start(s)[0] for s in range(3)][2], drawn[2][0])


def test_beyond_the_size_limit_the_second_start_is_random(monkeypatch) -> None:
    problem = _problem(np.random.default_rng(5).uniform(-0.2, 0.2, 4))
    monkeypatch.setattr(starts, "RELAXATION_START_MAX_SEGMENTS", 3)
    called = []
    monkeypatch.setattr(starts, "solve_start_relaxation", lambda *a, **k: called.append(1))
    mu, kind = _plan(problem, 2).start(1)
    assert kind == "random" and not called
    np.testing.assert_array_equal(
        mu, _random_magnetization(_ctx(problem), np.random.default_rng(2)))


class _Broken:
    """Clarabel standing in: raises, or returns a solution of NaN."""

    def __init__(self, *a, raise_: bool) -> None:
        self.raise_, self.size = raise_, a[1].size

    def solve(self):
        if self.raise_:
            raise RuntimeError("solver crashed")
        return type("Sol", (), {"x": np.full(self.size, np.nan)})()


@pytest.mark.parametrize("raise_", [True, False])
def test_a_failed_relaxation_falls_back_to_a_random_start(monkeypatch, raise_: bool) -> None:
    import clarabel

    problem = _problem(np.random.default_rng(6).uniform(-0.2, 0.2, 3))
    monkeypatch.setattr(clarabel, "DefaultSolver", lambda *a: _Broken(*a, raise_=raise_))
    assert starts.solve_start_relaxation(problem) is None
    plan = _plan(problem, 1)
    mu, kind = plan.start(1)
    assert kind == "random"
    np.testing.assert_array_equal(
        mu, _random_magnetization(_ctx(problem), np.random.default_rng(1)))


def test_a_design_whose_relaxation_fails_still_answers(monkeypatch) -> None:
    problem = _problem(np.random.default_rng(6).uniform(-0.2, 0.2, 3))
    monkeypatch.setattr(starts, "solve_start_relaxation", lambda *a, **k: None)
    res = design(problem, DesignOptions(starts=2, certificate=False))
    assert res.n_starts == 2
    assert "start 2 (random magnetisation)" in {c.label for c in res.candidates}


def test_the_relaxation_is_solved_only_when_its_start_is_run(monkeypatch) -> None:
    problem = _problem(np.random.default_rng(7).uniform(-0.2, 0.2, 3))
    real = starts.solve_start_relaxation
    calls = []

    def counted(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(starts, "solve_start_relaxation", counted)
    plan = _plan(problem, 0)
    plan.start(0)
    assert not calls
    plan.start(1)
    plan.start(1)
    assert len(calls) == 1  # once per design
    calls.clear()
    design(problem, DesignOptions(starts=1, certificate=False))
    assert not calls


@pytest.mark.parametrize("seed", [0, 3])
def test_a_design_labels_its_starts_by_what_they_started_from(seed: int) -> None:
    problem = _problem(np.random.default_rng(8).uniform(-0.2, 0.2, 3))
    res = design(problem, DesignOptions(starts=3, seed=seed, certificate=False))
    labels = {c.label for c in res.candidates}
    starts_ = {lab for lab in labels if lab.startswith("start ")}
    assert starts_ <= {"start 1 (axial magnetisation)", "start 2 (relaxation magnetisation)",
                       "start 3 (random magnetisation)"}
