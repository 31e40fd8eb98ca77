"""Robust design over a scenario set of sampled tentacles (solvers/robust_design.py).

The references are independent of the module: each sampled tentacle is built here by hand
(its Young's modulus, its moments rotated as complex numbers, its fields) and inserted with
``forward.insert``; the robust residual's Jacobian is checked against central differences
of those re-simulated tentacles, and the robust design's spread is measured by the report's
own Monte Carlo on draws the phase did not optimise for.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from solvers import Environment, Material, Tentacle
from solvers.design import tip_driven_design
from solvers.forward import insert
from solvers.path import desired_from_points
from solvers.problem import DesignOptions, DesignProblem
from solvers.robust_design import (
    ROBUST_LABEL,
    ScenarioSetResidual,
    context_of,
    scenario_draws,
)
from solvers.robustness import Tolerances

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


def _member_shapes(problem: DesignProblem, perts, x: np.ndarray, C: float) -> list:
    """The reached shapes of the nominal tentacle and the sampled ones, built by hand."""
    t, env = problem.tentacle, problem.environment
    n, L = t.n_segments, t.links_per_segment
    mu = C * x[: 2 * n].reshape(n, 2)
    B = problem.max_field * x[2 * n :].reshape(n, 2)
    members = []
    for pert in (None, *perts):
        if pert is None:
            tt, m, b = t, mu, B
        else:
            f = pert.young_modulus_factor
            tt = Tentacle(
                n_segments=n, segment_length=t.segment_length, radius=t.radius,
                links_per_segment=L, magnetic_length=t.magnetic_length,
                magnetic_distal=t.magnetic_distal, remanence=t.remanence,
                stiffness_rule=t.stiffness_rule,
                plain=Material(young_modulus=t.plain.young_modulus * f,
                               density=t.plain.density),
                magnetic=Material(young_modulus=t.magnetic.young_modulus * f,
                                  density=t.magnetic.density),
            )
            z = (mu[:, 0] + 1j * mu[:, 1]) * pert.remanence_factor * np.exp(1j * pert.rotation)
            m = np.stack([z.real, z.imag], 1)
            b = B * pert.field_factor[:, None]
        members.append(insert(tt, env, m, b).shapes)
    return members


def _sampled_residual(problem: DesignProblem, perts, x: np.ndarray, C: float) -> np.ndarray:
    """The stacked residual of the nominal tentacle and the sampled ones, by hand."""
    t, desired = problem.tentacle, problem.desired
    n, L = t.n_segments, t.links_per_segment
    members = _member_shapes(problem, perts, x, C)
    norm = t.segment_length * math.sqrt(L) * math.sqrt(len(members))
    rows = []
    for k in range(n):
        pts = desired.points[: (k + 1) * L + 1]
        want = 0.5 * (pts[:-1] + pts[1:])
        rows += [(shapes[k].centres - want).ravel() / norm for shapes in members]
    return np.concatenate(rows)


def test_the_robust_jacobian_matches_differences_of_resimulated_sampled_tentacles() -> None:
    n = 3
    env = Environment()
    pts = np.array(smooth_path(np.random.default_rng(7), n))
    desired, t = desired_from_points(pts, Tentacle(n_segments=n), env, n_segments=n)
    problem = DesignProblem(tentacle=t, environment=env, desired=desired, max_field=MAX_FIELD)
    mu, B = tip_driven_design(problem)
    tol = Tolerances(remanence_rel=0.1, young_modulus_rel=0.2,
                     magnetization_angle=math.radians(5.0), field_rel=0.05, seed=3)
    perts = scenario_draws(tol, n, 3)
    ctx = context_of(problem, DesignOptions())
    res = ScenarioSetResidual(ctx, perts)
    x = ctx.pack(mu, B)
    ev = res.linearize(res.confirm(res.evaluate(x)))
    # the values: the stacked residual of the hand-built sampled tentacles
    np.testing.assert_allclose(ev.r, _sampled_residual(problem, perts, x, ctx.C),
                               rtol=1e-9, atol=1e-12)
    h = 1e-6
    fd = np.zeros_like(ev.J)
    for i in range(ctx.p):
        e = np.zeros(ctx.p)
        e[i] = h
        fd[:, i] = (_sampled_residual(problem, perts, x + e, ctx.C)
                    - _sampled_residual(problem, perts, x - e, ctx.C)) / (2 * h)
    scale = float(np.max(np.abs(fd)))
    assert scale > 0.0
    np.testing.assert_allclose(ev.J, fd, rtol=0.0, atol=1e-5 * scale)
    # the margins are the worst member's per step: never above the nominal tentacle's
    assert np.all(ev.margins <= res.parts(ev)[0].margins)


def test_robust_design_shrinks_the_sampled_spread_of_a_fragile_design(monkeypatch) -> None:
    """A smooth n = 4 path whose nominal optimum snaps through for some sampled tentacles:
    the robust phase's design has a much smaller p95 on the report's own draws (which it was
    not optimised on), keeps the nominal tentacle admissible and its error within 2x; so the
    costly pick among the other candidates, a fallback for a phase that misses a target, is
    not run."""
    import solvers.robust_design as rd
    from api_schemas import DesignRequest
    from service import convert
    from solvers.design import design
    from solvers.robust_design import robust_optimization
    from solvers.robustness import design_robustness

    body = {"path": {"points_m": smooth_path(np.random.default_rng(0), 4).tolist()},
            "tentacle": {"n_segments": 4}}
    request = DesignRequest.model_validate(body)
    problem = convert.to_problem(request, max_segments=64)
    options, _, _ = convert.to_options(
        request.solver,
        convert.SolverCaps(max_starts=64, max_iterations=10_000, max_time_limit_s=120.0))
    tol = Tolerances(remanence_rel=0.1, young_modulus_rel=0.2,
                     magnetization_angle=math.radians(5.0), samples=64, seed=0)
    nominal = design(problem, options)
    before = design_robustness(problem, nominal, tol)

    def no_pick(*args, **kwargs):
        raise AssertionError("the pick ran although the phase's design meets the targets")

    monkeypatch.setattr(rd, "selection_pick", no_pick)
    robust, after = robust_optimization(problem, options, nominal, tol)
    assert robust.selected == ROBUST_LABEL, robust.warnings
    # the returned report is the returned design's, by a fresh Monte Carlo of it
    again = design_robustness(problem, robust, tol)
    assert again.shape_rms == after.shape_rms
    assert after.shape_rms.p95 < 0.5 * before.shape_rms.p95
    assert after.admissible_fraction >= before.admissible_fraction
    assert after.nominal_admissible
    assert robust.metrics.shape_rms <= 2.0 * nominal.metrics.shape_rms


def test_the_current_point_survives_many_rejected_trial_points() -> None:
    """The SCP loop predicts from its current point again and again while steps are
    rejected: the members behind that point must stay available however many trials."""
    n = 3
    env = Environment()
    pts = np.array(smooth_path(np.random.default_rng(7), n))
    desired, t = desired_from_points(pts, Tentacle(n_segments=n), env, n_segments=n)
    problem = DesignProblem(tentacle=t, environment=env, desired=desired, max_field=MAX_FIELD)
    mu, B = tip_driven_design(problem)
    ctx = context_of(problem, DesignOptions())
    res = ScenarioSetResidual(ctx, scenario_draws(Tolerances(), n, 1))
    x = ctx.pack(mu, B)
    ev = res.linearize(res.confirm(res.evaluate(x)))
    rng = np.random.default_rng(1)
    for _ in range(80):
        trial = res.evaluate(x + 1e-6 * rng.normal(size=ctx.p), near=ev)
        assert len(res.parts(trial)) == 2
    assert len(res.parts(ev)) == 2


def test_a_robust_result_counts_the_robust_phase_in_its_time_iterations_and_history() -> None:
    """The robust stage is part of the design: its time, its SCP iterations and its history
    are the result's, whether the robust design or the nominal one is returned."""
    import time

    from solvers.design import design
    from solvers.robust_design import robust_optimization

    n = 3
    env = Environment()
    pts = np.array(smooth_path(np.random.default_rng(7), n))
    desired, t = desired_from_points(pts, Tentacle(n_segments=n), env, n_segments=n)
    problem = DesignProblem(tentacle=t, environment=env, desired=desired, max_field=MAX_FIELD)
    options = DesignOptions(starts=2)
    nominal = design(problem, options)
    tol = Tolerances(samples=8, seed=1)
    t0 = time.perf_counter()
    robust, _ = robust_optimization(problem, options, nominal, tol)
    spent = time.perf_counter() - t0
    phase = [r for r in robust.history if r.phase == "reached_shape/robust"]
    assert phase, "the robust phase's iterations are missing from the history"
    assert robust.iterations >= nominal.iterations + len({r.iteration for r in phase})
    assert nominal.solve_time_s < robust.solve_time_s <= nominal.solve_time_s + spent
    # the phase's records continue the design's clock
    assert min(r.time_s for r in phase) >= max((r.time_s for r in nominal.history), default=0.0)


def test_the_cvar_objective_is_the_mean_of_the_worst_members_and_its_jacobian_is_exact() -> None:
    """With a CVaR tail of 1/2 over 4 members, ||r||^2 is the mean of the two largest
    members' squared residuals (hand-built sampled tentacles), and, away from a tie, the
    Jacobian matches central differences of those members' residuals weighted alike."""
    n = 3
    env = Environment()
    pts = np.array(smooth_path(np.random.default_rng(7), n))
    desired, t = desired_from_points(pts, Tentacle(n_segments=n), env, n_segments=n)
    problem = DesignProblem(tentacle=t, environment=env, desired=desired, max_field=MAX_FIELD)
    mu, B = tip_driven_design(problem)
    tol = Tolerances(remanence_rel=0.1, young_modulus_rel=0.2,
                     magnetization_angle=math.radians(5.0), field_rel=0.05, seed=3)
    perts = scenario_draws(tol, n, 3)
    ctx = context_of(problem, DesignOptions())
    res = ScenarioSetResidual(ctx, perts, tail=0.5)
    x = ctx.pack(mu, B)
    ev = res.linearize(res.confirm(res.evaluate(x)))
    m = 4

    def members(y: np.ndarray) -> list[np.ndarray]:
        """Each member's own rows, unscaled, from the hand-built stacked residual."""
        r = _sampled_residual(problem, perts, y, ctx.C) * math.sqrt(m)
        L = t.links_per_segment
        out: list[list[np.ndarray]] = [[] for _ in range(m)]
        at = 0
        for k in range(n):
            size = 2 * (k + 1) * L
            for j in range(m):
                out[j].append(r[at : at + size])
                at += size
        return [np.concatenate(o) for o in out]

    e = np.array([float(v @ v) for v in members(x)])
    worst = np.sort(e)[::-1]
    assert worst[1] - worst[2] > 1e-3 * worst[1]  # no tie at the CVaR's boundary
    np.testing.assert_allclose(float(ev.r @ ev.r), 0.5 * (worst[0] + worst[1]), rtol=1e-9)
    np.testing.assert_allclose(float(ev.r @ ev.r), float(e @ res.weights(res.parts(ev))),
                               rtol=1e-12)
    w = np.where(e >= worst[1], 0.5, 0.0)  # the two worst, each 1 / (tail m)

    def weighted(y: np.ndarray) -> np.ndarray:
        parts = members(y)
        return np.concatenate([math.sqrt(w[j]) * parts[j] for j in range(m)])

    h = 1e-6
    fd = np.zeros((len(weighted(x)), ctx.p))
    for i in range(ctx.p):
        d = np.zeros(ctx.p)
        d[i] = h
        fd[:, i] = (weighted(x + d) - weighted(x - d)) / (2 * h)
    # the same rows, ordered step by step in the module: compare the normal matrices
    scale = float(np.max(np.abs(fd.T @ fd)))
    assert scale > 0.0
    np.testing.assert_allclose(ev.J.T @ ev.J, fd.T @ fd, rtol=0.0, atol=1e-5 * scale)
    np.testing.assert_allclose(ev.J.T @ ev.r, fd.T @ weighted(x), rtol=0.0,
                               atol=1e-5 * float(np.max(np.abs(fd.T @ weighted(x)))))


def test_robust_selection_counts_its_time_in_the_result() -> None:
    """A design the robust phase does not re-optimise (refined on the rod) gets robust
    selection, whose time is part of the result's too."""
    from solvers.design import design
    from solvers.robust_design import robust_optimization

    n = 3
    env = Environment()
    pts = np.array(smooth_path(np.random.default_rng(7), n))
    desired, t = desired_from_points(pts, Tentacle(n_segments=n), env, n_segments=n)
    problem = DesignProblem(tentacle=t, environment=env, desired=desired, max_field=MAX_FIELD)
    options = DesignOptions(starts=2, refine_on_rod=True)
    nominal = design(problem, options)
    assert nominal.predicted_by == "rod"
    robust, _ = robust_optimization(problem, options, nominal, Tolerances(samples=4, seed=1))
    assert not any(r.phase == "reached_shape/robust" for r in robust.history)
    assert robust.solve_time_s > nominal.solve_time_s


def _walled_set(clearance_first: bool):
    """A 3-segment design near a wall that two of its three sampled tentacles cross or
    touch at the last step (the nominal one stays 0.6 mm clear)."""
    from solvers.path import Wall

    n = 3
    env = Environment()
    pts = np.array(smooth_path(np.random.default_rng(7), n))
    desired, t = desired_from_points(pts, Tentacle(n_segments=n), env, n_segments=n)
    wall = Wall(np.array([[-0.029, 0.01], [-0.029, -0.06]]))
    problem = DesignProblem(tentacle=t, environment=env, desired=desired, max_field=MAX_FIELD,
                            obstacles=(wall,))
    mu, B = tip_driven_design(replace(problem, obstacles=()))
    tol = Tolerances(remanence_rel=0.1, young_modulus_rel=0.2,
                     magnetization_angle=math.radians(5.0), field_rel=0.05, seed=3)
    perts = scenario_draws(tol, n, 3)
    ctx = context_of(problem, DesignOptions())
    res = ScenarioSetResidual(ctx, perts, clearance_first=clearance_first)
    return problem, perts, ctx, res, ctx.pack(mu, B)


def _violations(problem: DesignProblem, shapes) -> float:
    """A member's clearance violation, by hand: over steps, links and obstacles, the
    shortfall below the target clearance, in segment lengths."""
    from solvers.path import obstacle_clearances
    from solvers.residuals import CLEARANCE_BUFFER

    t = problem.tentacle
    target = problem.min_clearance + CLEARANCE_BUFFER
    return sum(float(np.sum(np.maximum(0.0, target - obstacle_clearances(
        s.points, t.radius, problem.obstacles)))) for s in shapes) / t.segment_length


def test_clearance_first_counts_every_sampled_tentacles_contact_in_the_merit() -> None:
    """Clearance first, the set's violation is the sum of every member's (hand-built
    tentacles, clearances measured by hand); otherwise it is the worst member's."""
    problem, perts, ctx, res, x = _walled_set(True)
    each = [_violations(problem, shapes) for shapes in _member_shapes(problem, perts, x, ctx.C)]
    assert each[0] == 0.0 and sum(v > 0.0 for v in each) == 2  # the case is as described
    ev = res.confirm(res.evaluate(x))
    np.testing.assert_allclose(ev.clearance_violation, sum(each), rtol=1e-9)
    _, _, _, worst, _ = _walled_set(False)
    np.testing.assert_allclose(worst.confirm(worst.evaluate(x)).clearance_violation,
                               max(each), rtol=1e-9)


def test_clearance_first_rows_sum_each_members_violations_and_match_differences() -> None:
    """Clearance first, the last step's rows are the nominal tentacle's two nearest pairs,
    then one row per sampled tentacle summing its violated pairs' margins; their values are
    the hand-built tentacles' clearances and their gradients central differences of those
    clearances over re-simulated tentacles."""
    from solvers.path import nearest_pairs, obstacle_clearances
    from solvers.residuals import CLEARANCE_BUFFER

    problem, perts, ctx, res, x = _walled_set(True)
    t = problem.tentacle
    dl, target = t.segment_length, problem.min_clearance + CLEARANCE_BUFFER
    ev = res.linearize(res.confirm(res.evaluate(x)))
    k = t.n_segments - 1
    G, g, groups = res.clearance_rows(res.parts(ev), k)
    assert G.shape == (ctx.clearance_rows, ctx.p)
    np.testing.assert_array_equal(ev.G[k], G)
    shapes = _member_shapes(problem, perts, x, ctx.C)
    pairs = [nearest_pairs(s[k].points, t.radius, problem.obstacles, 32) for s in shapes]

    def clearance(y: np.ndarray, grp) -> float:
        sh = _member_shapes(problem, perts, y, ctx.C)
        return sum(float(obstacle_clearances(sh[j][k].points, t.radius, problem.obstacles)[
            pairs[j][i].obstacle, pairs[j][i].link]) - target for j, i in grp) / dl

    assert [j for j, _ in groups[0] + groups[1]] == [0, 0]  # the nominal's two nearest
    violated = [j for j in range(1, len(shapes))
                if np.min(obstacle_clearances(shapes[j][k].points, t.radius,
                                              problem.obstacles)) < target]
    assert len(violated) == 2
    for j in violated:  # one row each, holding every violated pair of that member
        (grp,) = [grp for grp in groups if grp[0][0] == j]
        c = obstacle_clearances(shapes[j][k].points, t.radius, problem.obstacles)
        assert len(grp) == int(np.sum(c < target))
    h = 1e-6
    for r, grp in enumerate(groups):
        if any(i >= len(pairs[j]) for j, i in grp):
            # a member more than a segment clear everywhere: its least row is the residual's
            # inert padding (every link-wall pair is farther), which the model ignores alike
            assert len(grp) == 1 and g[r] == 1.0 and np.all(G[r] == 0.0)
            continue
        np.testing.assert_allclose(g[r], clearance(x, grp), rtol=1e-9, atol=1e-12)
        fd = np.array([(clearance(x + h * e, grp) - clearance(x - h * e, grp)) / (2 * h)
                       for e in np.eye(ctx.p)])
        np.testing.assert_allclose(G[r], fd, rtol=0.0, atol=1e-5 * max(1.0, np.abs(fd).max()))
    # the unused rows are inert: no gradient, a margin of one segment
    assert np.all(G[len(groups):] == 0.0) and np.all(g[len(groups):] == 1.0)


def _hand_spread(problem: DesignProblem, mu: np.ndarray, B: np.ndarray, perts) -> tuple:
    """By hand, over the given sampled tentacles: the share admissible (every shape stable,
    none snapping through, every commanded field within the limit) and the full-shape RMS
    of each against the desired centres (all steps, all link centres)."""
    t, desired = problem.tentacle, problem.desired
    C = t.moment_magnitude
    x = np.concatenate([(mu / C).ravel(), (B / problem.max_field).ravel()])
    fields_ok = bool(np.all(np.linalg.norm(B, axis=1) <= problem.max_field * (1 + 1e-9)))
    L, ok, rms = t.links_per_segment, [], []
    for shapes in _member_shapes(problem, perts, x, C)[1:]:
        ok.append(fields_ok and all(s.stable and not s.snap_through for s in shapes))
        sq = []
        for k, s in enumerate(shapes):
            pts = desired.points[: (k + 1) * L + 1]
            sq.append(np.sum((s.centres - 0.5 * (pts[:-1] + pts[1:])) ** 2, axis=1))
        rms.append(math.sqrt(float(np.mean(np.concatenate(sq)))))
    return float(np.mean(ok)), np.array(rms)


def test_robust_selections_pick_is_the_best_candidate_by_a_hand_monte_carlo() -> None:
    """The verdict's third candidate: of the design's other admissible candidates within
    twice its error (the best PICK_POOL by its own ranking), the one a hand Monte Carlo of
    the report's first 16 draws ranks best (admissible share, then p95), with its full
    report; and the verdict prefers a design within the error budget to a more robust one
    beyond it."""
    from dataclasses import replace as dc_replace

    from solvers.design import design
    from solvers.robust_design import (
        ERROR_FACTOR,
        PICK_POOL,
        SCREEN_SAMPLES,
        selection_pick,
        verdict_key,
    )
    from solvers.robustness import draw_perturbations

    n = 3
    env = Environment()
    pts = np.array(smooth_path(np.random.default_rng(7), n))
    desired, t = desired_from_points(pts, Tentacle(n_segments=n), env, n_segments=n)
    problem = DesignProblem(tentacle=t, environment=env, desired=desired, max_field=MAX_FIELD)
    found = design(problem, DesignOptions(starts=6))
    # this path is followed exactly (1e-13 m), so no other start is within 2x of it: the
    # result here is the design with a start whose error others come within 2x of (0.1 mm)
    ok = [c for c in found.candidates if c.assessment.admissible]
    base = min((c for c in ok if sum(o.metrics.shape_rms <= 2 * c.metrics.shape_rms
                                     for o in ok) >= 3), key=lambda c: c.metrics.shape_rms)
    nominal = dc_replace(found, magnetization=base.magnetization, fields=base.fields,
                         shapes=base.shapes, metrics=base.metrics, assessment=base.assessment,
                         selected=base.label)
    tol = Tolerances(remanence_rel=0.1, young_modulus_rel=0.2,
                     magnetization_angle=math.radians(5.0), samples=24, seed=2)
    e0 = nominal.metrics.shape_rms
    pool = []
    for c in sorted(nominal.candidates, key=lambda c: (c.bad_steps, c.score)):
        if (c.assessment.admissible and c.metrics.shape_rms <= ERROR_FACTOR * e0
                and not any(np.array_equal(c.magnetization, o.magnetization)
                            and np.array_equal(c.fields, o.fields)
                            for o in (*pool, nominal))):
            pool.append(c)
    pool = pool[:PICK_POOL]
    assert len(pool) >= 2, "the case needs a choice"
    screen = draw_perturbations(tol, n)[:SCREEN_SAMPLES]
    keys = []
    for c in pool:
        share, rms = _hand_spread(problem, c.magnetization, c.fields, screen)
        keys.append((-share, float(np.percentile(rms, 95))))
    want = pool[int(np.argmin([k[0] * 1e6 + k[1] for k in keys]))]
    got = selection_pick(problem, nominal, tol, math.inf)
    assert got is not None
    cand, report = got
    assert cand.label == want.label
    share, rms = _hand_spread(problem, cand.magnetization, cand.fields,
                              draw_perturbations(tol, n))
    assert report.samples == tol.samples
    np.testing.assert_allclose(report.admissible_fraction, share)
    np.testing.assert_allclose(report.shape_rms.p95, np.percentile(rms, 95), rtol=1e-6)
    # the error budget ranks before the p95: a tighter spread beyond 2x the error loses
    tighter = dc_replace(report, shape_rms=dc_replace(report.shape_rms,
                                                      p95=0.5 * report.shape_rms.p95))
    assert verdict_key(report, 1.5 * e0, e0) < verdict_key(tighter, 2.5 * e0, e0)
    assert verdict_key(tighter, 1.5 * e0, e0) < verdict_key(report, 1.5 * e0, e0)


def test_the_contact_share_that_sends_the_phase_clearance_first_is_a_hand_count() -> None:
    """The share of sampled tentacles touching an obstacle (what decides clearance first)
    is the share whose hand-built insertion comes closer to the wall than min_clearance at
    some step."""
    from solvers.path import obstacle_clearances
    from solvers.robust_design import contact_share
    from solvers.robustness import draw_perturbations, robustness_report

    problem, _, ctx, _, x = _walled_set(True)
    t = problem.tentacle
    mu, B = ctx.unpack(x)
    tol = Tolerances(remanence_rel=0.1, young_modulus_rel=0.2,
                     magnetization_angle=math.radians(5.0), field_rel=0.05, samples=12, seed=3)
    report = robustness_report(t, problem.environment, mu, B, tol,
                               obstacles=tuple(problem.obstacles), desired=problem.desired,
                               max_field=problem.max_field)
    perts = draw_perturbations(tol, t.n_segments)
    touching = [min(float(np.min(obstacle_clearances(s.points, t.radius, problem.obstacles)))
                    for s in shapes) < problem.min_clearance
                for shapes in _member_shapes(problem, perts, x, ctx.C)[1:]]
    assert 0 < sum(touching) < len(touching)  # the case has both
    assert contact_share(report) == sum(touching) / len(touching)
