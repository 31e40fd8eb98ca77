"""The spread of a design over sampled tentacles (solvers/robustness.py).

The references here are built by hand, independently of the module: the sampled tentacle
from the documented draw layout, its Tentacle, moments (complex rotation) and fields made
here and inserted with ``forward.insert``; admissibility and the full-shape RMS counted from
the shapes; the sensitivity against central differences of whole insertions.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from solvers import Environment, Material, ProblemError, StiffnessRule, Tentacle
from solvers.assessment import assess
from solvers.design import simulate_design, tip_driven_design
from solvers.forward import insert
from solvers.path import Obstacle, desired_from_points
from solvers.problem import DesignProblem
from solvers.robustness import (
    Tolerances,
    draw_perturbations,
    robustness_report,
    rotate_moments,
    shape_jacobian,
)

MAX_FIELD = 0.02  # [T]
SEGMENT = 0.014  # [m]


def smooth_path(rng: np.random.Generator, n: int) -> np.ndarray:
    """A smooth path of n segments from the origin along (0, -1) [m] (benchmarks/_paths.py's
    recipe: curvature a sum of three random sine modes, 4-12 degrees of turn per segment)."""
    length = n * SEGMENT
    s = np.linspace(0.0, length * 1.01, int(n * 50 * 1.01) + 1)
    u = s / length
    kappa = sum(rng.normal() * np.sin(math.pi * (m + 1) * u + rng.uniform(0, math.pi))
                for m in range(3))
    kappa = kappa / max(1e-9, float(np.max(np.abs(kappa)))) * math.radians(
        rng.uniform(4.0, 12.0)) / SEGMENT
    theta = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * np.diff(s))])
    d = np.stack([np.sin(theta), -np.cos(theta)], 1)
    steps = 0.5 * (d[1:] + d[:-1]) * np.diff(s)[:, None]
    return np.concatenate([[[0.0, 0.0]], np.cumsum(steps, 0)]).round(9)


def _case(seed: int, n: int = 3, links: int = 1):
    """A tip-driven least-squares design on a smooth path (closed form, deterministic):
    (tentacle, environment, desired, mu, B)."""
    rule = StiffnessRule.PAPER if links == 1 else StiffnessRule.CONSISTENT
    pts = np.array(smooth_path(np.random.default_rng(100 + seed), n))
    env = Environment()
    desired, t = desired_from_points(
        pts, Tentacle(n_segments=n, links_per_segment=links, stiffness_rule=rule), env,
        n_segments=n,
    )
    mu, B = tip_driven_design(DesignProblem(tentacle=t, environment=env, desired=desired))
    return t, env, desired, mu, B


def _by_hand(t: Tentacle, env: Environment, desired, mu, B, row: np.ndarray, tol: Tolerances,
             obstacles=()):
    """One sampled tentacle built and judged without the module: (admissible, rms [m])."""
    n = t.n_segments
    u_rem, u_ang, u_e, u_field = row[:n], row[n : 2 * n], row[3 * n], row[3 * n + 1 :]
    f = 1.0 + tol.young_modulus_rel * u_e
    sampled = Tentacle(
        n_segments=n, segment_length=t.segment_length, radius=t.radius,
        links_per_segment=t.links_per_segment, magnetic_length=t.magnetic_length,
        magnetic_distal=t.magnetic_distal, remanence=t.remanence,
        stiffness_rule=t.stiffness_rule,
        plain=Material(young_modulus=t.plain.young_modulus * f, density=t.plain.density),
        magnetic=Material(young_modulus=t.magnetic.young_modulus * f,
                          density=t.magnetic.density),
    )
    z = (mu[:, 0] + 1j * mu[:, 1]) * (1.0 + tol.remanence_rel * u_rem)
    z = z * np.exp(1j * tol.magnetization_angle * u_ang)
    mu_s = np.stack([z.real, z.imag], axis=1)
    B_s = B * (1.0 + tol.field_rel * u_field)[:, None]
    shapes = insert(sampled, env, mu_s, B_s, obstacles).shapes
    ok = all(s.stable and not s.snap_through and not s.contacts for s in shapes)
    ok = ok and bool(np.all(np.hypot(B[:, 0], B[:, 1]) <= MAX_FIELD * (1 + 1e-9)))
    sq, count = 0.0, 0
    L = t.links_per_segment
    for s in shapes:
        d = desired.points[: s.step * L + 1]
        c_d = 0.5 * (d[1:] + d[:-1])
        c = 0.5 * (s.points[1:] + s.points[:-1])
        sq += float(np.sum((c - c_d) ** 2))
        count += len(c)
    return ok, math.sqrt(sq / count)


def test_every_number_is_reproducible_from_the_seed_and_samples_extend_a_prefix() -> None:
    t, env, desired, mu, B = _case(1)
    a = robustness_report(t, env, mu, B, Tolerances(samples=24, seed=7), desired=desired,
                          max_field=MAX_FIELD)
    b = robustness_report(t, env, mu, B, Tolerances(samples=24, seed=7), desired=desired,
                          max_field=MAX_FIELD)
    for name in ("admissible_fraction", "shape_rms", "final_tip", "failures",
                 "first_order_shape_rms", "nominal_shape_rms"):
        assert getattr(a, name) == getattr(b, name), name
    assert [o.metrics for o in a.outcomes] == [o.metrics for o in b.outcomes]
    # the first 12 samples of a 24-sample report are the 12 samples of a smaller one
    small = robustness_report(t, env, mu, B, Tolerances(samples=12, seed=7), desired=desired,
                              max_field=MAX_FIELD)
    assert [o.metrics for o in small.outcomes] == [o.metrics for o in a.outcomes[:12]]
    other = robustness_report(t, env, mu, B, Tolerances(samples=24, seed=8), desired=desired,
                              max_field=MAX_FIELD)
    assert [o.metrics for o in other.outcomes] != [o.metrics for o in a.outcomes]


def test_each_sample_is_the_documented_draw_inserted_by_hand() -> None:
    """Sample i is row i of default_rng(seed).uniform(-1, 1, (samples, 4n + 1)), built and
    inserted here without the module: the same admissibility, the same error."""
    t, env, desired, mu, B = _case(1)
    tol = Tolerances(remanence_rel=0.1, young_modulus_rel=0.2, magnetization_angle=0.087,
                     field_rel=0.05, samples=16, seed=3)
    rep = robustness_report(t, env, mu, B, tol, desired=desired, max_field=MAX_FIELD)
    rows = np.random.default_rng(3).uniform(-1.0, 1.0, (16, 4 * t.n_segments + 1))
    for row, outcome in zip(rows, rep.outcomes, strict=True):
        ok, rms = _by_hand(t, env, desired, mu, B, row, tol)
        assert outcome.admissible == ok
        assert outcome.metrics.shape_rms == pytest.approx(rms, rel=1e-12, abs=1e-15)
    assert rep.admissible_fraction == pytest.approx(np.mean([o.admissible for o in rep.outcomes]))


@pytest.mark.parametrize("links", [1, 2])
def test_report_matches_an_independent_monte_carlo_run_to_the_sampling_error(links: int) -> None:
    """The hand-made Monte-Carlo run draws its own tentacles (another generator, another
    seed); the admissible fraction and the mean error agree to four standard errors."""
    t, env, desired, mu, B = _case(1, n=3 if links == 1 else 4, links=links)
    samples = 192 if links == 1 else 64
    tol = Tolerances(samples=samples, seed=0)
    rep = robustness_report(t, env, mu, B, tol, desired=desired, max_field=MAX_FIELD)
    rng = np.random.Generator(np.random.PCG64DXSM(12345))
    hand = [_by_hand(t, env, desired, mu, B, rng.uniform(-1, 1, 4 * t.n_segments + 1), tol)
            for _ in range(samples)]
    ok = np.array([h[0] for h in hand], dtype=float)
    rms = np.array([h[1] for h in hand])
    p_rep, p_hand = rep.admissible_fraction, float(ok.mean())
    # both fractions are strictly between 0 and 1 here: the test has something to compare
    assert 0.05 < p_hand < 0.95
    p = 0.5 * (p_rep + p_hand)
    assert abs(p_rep - p_hand) <= 4.0 * math.sqrt(2 * p * (1 - p) / samples)
    rep_rms = np.array([o.metrics.shape_rms for o in rep.outcomes])
    se = math.sqrt(rep_rms.var(ddof=1) / samples + rms.var(ddof=1) / samples)
    assert abs(rep.shape_rms.mean - rms.mean()) <= 4.0 * se
    assert rep.shape_rms.max == pytest.approx(rep_rms.max())
    assert rep.shape_rms.p95 == pytest.approx(float(np.percentile(rep_rms, 95)))
    # the failures are counted per step and cause over the same samples
    by_hand = {}
    for o in rep.outcomes:
        for s in o.shapes:
            if s.snap_through:
                by_hand[(s.step, "snap_through")] = by_hand.get((s.step, "snap_through"), 0) + 1
            if not s.stable:
                by_hand[(s.step, "unstable")] = by_hand.get((s.step, "unstable"), 0) + 1
    assert {(f.step, f.cause): f.fraction for f in rep.failures} == {
        k: v / samples for k, v in by_hand.items()
    }


@pytest.mark.parametrize("seed", [0, 1])
def test_zero_tolerances_give_the_nominal_admissibility_and_no_spread(seed: int) -> None:
    t, env, desired, mu, B = _case(seed)
    shapes, metrics, _ = simulate_design(t, env, mu, B, desired=desired)
    assert metrics is not None
    nominal = assess(shapes, B, metrics, max_field=MAX_FIELD, has_obstacles=False)
    zero = Tolerances(remanence_rel=0.0, young_modulus_rel=0.0, magnetization_angle=0.0,
                      field_rel=0.0, samples=8)
    rep = robustness_report(t, env, mu, B, zero, desired=desired, max_field=MAX_FIELD)
    assert rep.admissible_fraction == (1.0 if nominal.admissible else 0.0)
    assert rep.nominal_admissible == nominal.admissible
    assert rep.shape_rms.mean == rep.shape_rms.p95 == rep.shape_rms.max == metrics.shape_rms
    assert rep.sensitivity is not None
    assert all(s.shape_rms == 0.0 for s in rep.sensitivity.values())
    # the two cases cover both answers
    assert nominal.admissible == (seed == 0)


def test_contact_and_field_limit_are_failure_causes() -> None:
    t, env, desired, mu, B = _case(0)
    shapes, _, _ = simulate_design(t, env, mu, B, desired=desired)
    tip = shapes[-1].points[-1]
    # an obstacle 0.2 mm clear of the nominal tip: some sampled tentacles touch it
    obstacle = Obstacle(center=(float(tip[0]) + 0.0032, float(tip[1])), radius=0.002)
    norms = np.hypot(B[:, 0], B[:, 1])
    limit = float(np.sort(norms)[-1]) * 0.999  # the strongest step's field is over it
    rep = robustness_report(t, env, mu, B, Tolerances(samples=32), desired=desired,
                            obstacles=(obstacle,), max_field=limit)
    causes = {(f.step, f.cause): f.fraction for f in rep.failures}
    k = int(np.argmax(norms)) + 1
    assert causes[(k, "field_limit")] == 1.0  # commanded fields are judged, every sample
    touching = [f for f in rep.failures if f.cause == "contact"]
    assert touching and all(0.0 < f.fraction <= 1.0 for f in touching)
    assert rep.admissible_fraction == 0.0
    count = sum(any(s.contacts for s in o.shapes if s.step == t.n_segments) for o in rep.outcomes)
    assert causes[(t.n_segments, "contact")] == count / 32


def test_sensitivity_matches_central_differences_of_whole_insertions() -> None:
    t, env, _, mu, B = _case(0, n=3, links=2)
    nominal = insert(t, env, mu, B)
    J = shape_jacobian(nominal, mu, B)
    assert J is not None
    n, eps = t.n_segments, 1e-5

    def centres(tt, m, b):
        return np.concatenate([s.centres for s in insert(tt, env, m, b).shapes])

    def scaled_e(f):
        return Tentacle(
            n_segments=n, links_per_segment=t.links_per_segment, stiffness_rule=t.stiffness_rule,
            plain=Material(young_modulus=t.plain.young_modulus * f, density=t.plain.density),
            magnetic=Material(young_modulus=t.magnetic.young_modulus * f,
                              density=t.magnetic.density),
        )

    for col in range(3 * n + 1):
        out = []
        for sign in (1.0, -1.0):
            e = sign * eps
            m, b, tt = mu.copy(), B.copy(), t
            if col < n:
                m[col] *= 1.0 + e
            elif col < 2 * n:
                c, s = math.cos(e), math.sin(e)
                x, y = m[col - n]
                m[col - n] = (c * x - s * y, s * x + c * y)
            elif col == 2 * n:
                tt = scaled_e(1.0 + e)
            else:
                b[col - 2 * n - 1] *= 1.0 + e
            out.append(centres(tt, m, b))
        fd = (out[0] - out[1]) / (2 * eps)
        scale = max(float(np.max(np.abs(fd))), 1e-12)
        np.testing.assert_allclose(J[:, :, col], fd, rtol=0, atol=1e-5 * scale + 1e-12)


def test_first_order_spread_matches_sampled_spread_at_small_tolerances() -> None:
    """Without a path the error is the deviation from the nominal shapes; at a tenth of the
    default tolerances its mean square is the first-order variance."""
    t, env, _, mu, B = _case(0)
    tol = Tolerances(remanence_rel=0.01, young_modulus_rel=0.02, magnetization_angle=0.0087,
                     field_rel=0.01, samples=256, seed=1)
    rep = robustness_report(t, env, mu, B, tol)
    assert rep.reference == "nominal" and rep.first_order_shape_rms is not None
    ms = np.array([o.metrics.shape_rms for o in rep.outcomes]) ** 2
    se = ms.std(ddof=1) / math.sqrt(len(ms))
    assert abs(ms.mean() - rep.first_order_shape_rms**2) <= 4 * se + 0.02 * ms.mean()
    assert rep.sensitivity is not None
    shares = [s.share for s in rep.sensitivity.values()]
    assert sum(shares) == pytest.approx(1.0)


def test_draws_are_uniform_within_each_tolerance() -> None:
    tol = Tolerances(remanence_rel=0.1, young_modulus_rel=0.2, magnetization_angle=0.087,
                     field_rel=0.05, samples=4096, seed=11)
    draws = draw_perturbations(tol, 3)
    for values, half in (
        (np.array([d.remanence_factor - 1 for d in draws]).ravel(), 0.1),
        (np.array([d.rotation for d in draws]).ravel(), 0.087),
        (np.array([d.young_modulus_factor - 1 for d in draws]), 0.2),
        (np.array([d.field_factor - 1 for d in draws]).ravel(), 0.05),
    ):
        assert np.max(np.abs(values)) <= half
        se = half / math.sqrt(3 * len(values))
        assert abs(values.mean()) <= 4 * se
        assert values.var() == pytest.approx(half**2 / 3, rel=0.08)
    phases = np.array([d.axis_phase for d in draws]).ravel()
    assert phases.min() >= 0.0 and phases.max() <= 2 * math.pi


def test_rotations_keep_the_moment_and_turn_it_by_the_angle() -> None:
    rng = np.random.default_rng(2)
    mu3 = rng.normal(size=(50, 3))
    a = rng.uniform(-0.5, 0.5, 50)
    phi = rng.uniform(0, 2 * math.pi, 50)
    out = rotate_moments(mu3, a, phi)
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), np.linalg.norm(mu3, axis=1))
    cos = np.sum(out * mu3, axis=1) / np.linalg.norm(mu3, axis=1) ** 2
    np.testing.assert_allclose(np.arccos(np.clip(cos, -1, 1)), np.abs(a), atol=1e-7)
    # the axes are spread around the moment: the images do not all lie on one side
    mu2 = rng.normal(size=(20, 2))
    z = (mu2[:, 0] + 1j * mu2[:, 1]) * np.exp(1j * a[:20])
    np.testing.assert_allclose(rotate_moments(mu2, a[:20], phi[:20]),
                               np.stack([z.real, z.imag], 1), atol=1e-15)


def test_rotation_axes_in_3d_are_perpendicular_and_cover_the_circle() -> None:
    m = np.tile([[0.0, 0.0, 1.0]], (400, 1))
    phi = np.linspace(0, 2 * math.pi, 400, endpoint=False)
    out = rotate_moments(m, np.full(400, 0.1), phi)
    # images lie on a cone of half-angle 0.1 about m, spread all the way round
    xy = out[:, :2]
    np.testing.assert_allclose(np.hypot(xy[:, 0], xy[:, 1]), math.sin(0.1), rtol=1e-12)
    assert abs(xy.mean(axis=0)).max() < 1e-3


@pytest.mark.parametrize(
    ("kwargs", "where"),
    [
        ({"remanence_rel": -0.1}, "remanence_rel"),
        ({"young_modulus_rel": 1.5}, "young_modulus_rel"),
        ({"field_rel": float("nan")}, "field_rel"),
        ({"magnetization_angle": 2.0}, "magnetization_angle_rad"),
        ({"samples": 0}, "samples"),
        ({"seed": -1}, "seed"),
    ],
)
def test_invalid_tolerances_raise_a_located_problem_error(kwargs, where) -> None:
    with pytest.raises(ProblemError) as info:
        Tolerances(**kwargs)
    assert info.value.location == ("robustness", where)


def test_a_spent_time_budget_stops_after_one_sample_and_says_so() -> None:
    t, env, desired, mu, B = _case(0)
    rep = robustness_report(t, env, mu, B, Tolerances(samples=64), desired=desired,
                            time_limit_s=0.0)
    assert rep.samples == 1 and len(rep.outcomes) == 1
    assert any("1 of 64 samples" in w for w in rep.warnings)


def _result_with_candidates(seed: int, factors: list[float]):
    """A DesignResult built by hand whose candidates are the tip-driven design with its
    fields scaled by each factor (the first one is the selected design)."""
    from solvers.metrics import compute_metrics
    from solvers.result import Candidate, DesignResult, DesignStatus

    t, env, desired, mu, B = _case(seed)
    problem = DesignProblem(tentacle=t, environment=env, desired=desired, max_field=MAX_FIELD)
    cands = []
    for i, f in enumerate(factors):
        shapes = insert(t, env, mu, B * f).shapes
        m = compute_metrics(shapes, desired, t, 0.0)
        cands.append(Candidate(label=f"candidate {i}", magnetization=mu, fields=B * f,
                               shapes=shapes, metrics=m,
                               assessment=assess(shapes, B * f, m, max_field=MAX_FIELD),
                               score=m.shape_rms))
    c0 = cands[0]
    result = DesignResult(
        status=DesignStatus.CONVERGED, message="", magnetization=c0.magnetization,
        fields=c0.fields, shapes=c0.shapes, desired_joint_angles=desired.joint_angles,
        desired_points=desired.points, metrics=c0.metrics, baseline=None, warnings=(),
        iterations=0, n_starts=1, solve_time_s=0.0, selected=c0.label,
        candidates=tuple(cands), assessment=c0.assessment,
    )
    return problem, result


def test_robust_selection_returns_the_candidate_best_for_the_sampled_tentacles() -> None:
    from solvers.robustness import robust_key, robust_selection

    factors = [1.0, 0.8, 0.6, 1.2]
    problem, result = _result_with_candidates(1, factors)
    tol = Tolerances(samples=32, seed=4)
    # every candidate's full report, here: the selection must be their best by the key
    keys = []
    for c in result.candidates:
        rep = robustness_report(problem.tentacle, problem.environment, c.magnetization,
                                c.fields, tol, desired=problem.desired, max_field=MAX_FIELD)
        keys.append(robust_key(rep))
    best = min(range(len(keys)), key=keys.__getitem__)
    assert best != 0  # the nominal selection is not the robust one here: a real choice
    robust, report = robust_selection(problem, result, tol, finalists=len(factors))
    assert robust.selected == f"candidate {best}"
    np.testing.assert_array_equal(robust.fields, result.candidates[best].fields)
    assert robust.metrics == result.candidates[best].metrics  # nominal metrics of the choice
    assert robust_key(report) == keys[best]
    assert "robust design: selected candidate" in robust.warnings[0]
    # with screening (16 draws, two finalists) the report is still the choice's full one
    screened, rep2 = robust_selection(problem, result, tol)
    chosen = next(c for c in result.candidates if c.label == screened.selected)
    again = robustness_report(problem.tentacle, problem.environment, chosen.magnetization,
                              chosen.fields, tol, desired=problem.desired, max_field=MAX_FIELD)
    assert rep2.shape_rms == again.shape_rms and rep2.samples == 32
    assert robust_key(rep2) <= keys[0]  # never worse than the nominal selection


def test_robust_selection_keeps_the_nominal_design_on_a_tie() -> None:
    from solvers.robustness import robust_selection

    problem, result = _result_with_candidates(0, [1.0, 1.0])
    robust, _ = robust_selection(problem, result, Tolerances(samples=8))
    assert robust is result
