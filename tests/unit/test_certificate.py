"""The relaxation's lower bound on the paper's residual (solvers/certificate.py).

Independent truths: the residual of any design (paper_residual) can never be below the
bound; a path built so that an exact design exists (the zero residual shown by that design
itself) gets a bound of ~0 and never "impossible"; the lifted map at X = z z^T is the
residual of z.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq, least_squares

from solvers.certificate import (
    _affine_map,
    certify,
    relaxation_start,
    should_certify,
    solve_lifted,
    solve_relaxation,
)
from solvers.chain import Chain
from solvers.design import least_squares_fields
from solvers.metrics import paper_residual
from solvers.model import Environment, StiffnessRule, Tentacle
from solvers.path import desired_from_angles
from solvers.problem import DesignProblem
from solvers.residuals import Context, TorqueResidual


def _problem(angles, *, L=1, rule=StiffnessRule.PAPER, gravity=(0.0, -9.81), max_field=0.02,
             max_field_change=None) -> DesignProblem:
    n = len(angles)
    t = Tentacle(n_segments=n, links_per_segment=L, stiffness_rule=rule)
    env = Environment(gravity=tuple(gravity))
    # one angle per segment, at the link resolution: the segment's angle at its first link
    q = np.zeros(n * L)
    q[::L] = angles
    desired, t = desired_from_angles(q, t, env)
    return DesignProblem(tentacle=t, environment=env, desired=desired, max_field=max_field,
                         max_field_change=max_field_change)


def _residual(problem: DesignProblem, mu, B) -> float:
    return float(np.linalg.norm(paper_residual(problem.tentacle, problem.environment,
                                               problem.desired, mu, B)))


def _ctx(problem: DesignProblem) -> Context:
    return Context(tentacle=problem.tentacle, environment=problem.environment,
                   desired=problem.desired, obstacles=(), max_field=problem.max_field,
                   stability_rank=1)


def _best_of_starts(problem: DesignProblem, rng: np.random.Generator, starts: int) -> float:
    """Least paper residual found by local least squares (scipy) over the magnetisation
    angles and the fields, B(k) = B_max w_k / sqrt(1 + |w_k|^2) (inside the disk), from many
    random starts; judged by paper_residual."""
    ctx = _ctx(problem)
    torque = TorqueResidual(ctx)
    n, C, Bm = ctx.n, ctx.C, ctx.max_field
    e = problem.environment.e_ins
    base = math.atan2(e[1], e[0])

    def design(x):
        ang = base + np.concatenate([[0.0], x[: n - 1]])
        mu = C * np.stack([np.cos(ang), np.sin(ang)], 1)
        w = x[n - 1 :].reshape(n, 2)
        return mu, Bm * w / np.sqrt(1.0 + np.sum(w**2, axis=1, keepdims=True))

    def r(x):
        mu, B = design(x)
        return torque.c + np.einsum("ib,ib->i", torque.Mt @ mu.ravel(), B[torque.step])

    best = math.inf
    for _ in range(starts):
        x0 = np.concatenate([rng.uniform(-math.pi, math.pi, n - 1), rng.normal(size=2 * n)])
        sol = least_squares(r, x0, xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=400)
        best = min(best, _residual(problem, *design(sol.x)))
    return best


def test_lifted_map_at_rank_one_equals_paper_residual():
    rng = np.random.default_rng(3)
    for L, rule in ((1, StiffnessRule.PAPER), (2, StiffnessRule.CONSISTENT)):
        problem = _problem(rng.uniform(-0.2, 0.2, 4), L=L, rule=rule)
        c, A, _p = _affine_map(problem)
        C, Bm = problem.tentacle.moment_magnitude, problem.max_field
        mu = rng.normal(size=(4, 2))
        mu *= C / np.linalg.norm(mu, axis=1, keepdims=True)
        B = rng.uniform(-1, 1, size=(4, 2)) * Bm
        z = np.concatenate([[1.0], (mu / C).ravel(), (B / Bm).ravel()])
        lam = (c + A @ np.outer(z, z).ravel(order="F")) * problem.tentacle.reference_stiffness
        ref = paper_residual(problem.tentacle, problem.environment, problem.desired, mu, B)
        np.testing.assert_allclose(lam, ref, rtol=1e-10, atol=1e-12 * np.max(np.abs(ref)))


@pytest.mark.parametrize("n", [2, 3, 4, 5])
def test_bound_never_exceeds_the_best_residual_found_by_many_starts(n):
    rng = np.random.default_rng(10 + n)
    for L, rule in ((1, StiffnessRule.PAPER), (2, StiffnessRule.CONSISTENT)):
        problem = _problem(rng.uniform(-0.25, 0.25, n), L=L, rule=rule)
        cert = certify(problem)
        assert cert.solver_status == "optimal"
        best = _best_of_starts(problem, rng, starts=12)
        assert cert.lower_bound_n_m <= best * (1 + 1e-7) + 1e-15, (n, L, cert, best)
        # the extracted design is a design: its residual is no better than the bound either
        assert cert.lower_bound_n_m <= cert.design_residual_n_m * (1 + 1e-7) + 1e-15


def _cvxpy_relaxation(problem: DesignProblem) -> float:
    """The relaxation written independently, in cvxpy's modelling language (a full PSD
    variable X, no svec), solved by Clarabel at 1e-8: its optimal value [-]."""
    import cvxpy as cp

    n = problem.tentacle.n_segments
    c, A, p = _affine_map(problem)
    X = cp.Variable((p, p), PSD=True)
    u0, v0 = 1, 1 + 2 * n
    cons = [X[0, 0] == 1, X[0, u0] == problem.environment.e_ins[0],
            X[0, u0 + 1] == problem.environment.e_ins[1]]
    cons += [X[u0 + 2 * s, u0 + 2 * s] + X[u0 + 2 * s + 1, u0 + 2 * s + 1] == 1
             for s in range(n)]
    tr = [X[v0 + 2 * k, v0 + 2 * k] + X[v0 + 2 * k + 1, v0 + 2 * k + 1] for k in range(n)]
    cons += [t <= 1 for t in tr]
    if problem.max_field_change is not None:
        for k in range(1, n):
            a, b = v0 + 2 * k, v0 + 2 * (k - 1)
            cons.append(tr[k] + tr[k - 1] - 2 * (X[a, b] + X[a + 1, b + 1])
                        <= (problem.max_field_change / problem.max_field) ** 2)
    prob = cp.Problem(cp.Minimize(cp.norm(c + A @ cp.vec(X, order="F"), 2)), cons)
    prob.solve(solver=cp.CLARABEL)
    assert prob.status == cp.OPTIMAL
    return float(prob.value)


@pytest.mark.parametrize("change", [None, 0.002])
def test_the_directly_posed_relaxation_is_the_modelled_one(change):
    """solve_relaxation poses the SDP to Clarabel by hand (svec, cones, the gauge's rows
    eliminated): its optimum equals the same relaxation written in cvxpy, and so does the
    hand-posed program without the elimination; its X is feasible (PSD, X_00 = 1, unit moment
    traces, fields in the disk and within the change bound, the gauge) with the objective
    its lifted residual."""
    rng = np.random.default_rng(21)
    problem = _problem(rng.uniform(-0.25, 0.25, 4), L=2, rule=StiffnessRule.CONSISTENT,
                       max_field_change=change)
    relax = solve_relaxation(problem)
    assert relax.status == "optimal"
    reference = _cvxpy_relaxation(problem)
    assert relax.value == pytest.approx(reference, rel=1e-6, abs=1e-8 * relax.scale)
    # the certificate solves it with the gauge's rows eliminated; the full program agrees
    _, full_value, full_status = solve_lifted(problem, eliminate_gauge=False)
    assert full_status.startswith("optimal")
    assert full_value == pytest.approx(reference, rel=1e-6, abs=1e-8 * relax.scale)
    X, n, tol = relax.X, problem.tentacle.n_segments, 1e-7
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
            assert tr[k] + tr[k - 1] - 2 * (X[a, b] + X[a + 1, b + 1]) \
                <= (change / problem.max_field) ** 2 + tol
    np.testing.assert_allclose(X[0, 1:3], problem.environment.e_ins, atol=tol)
    c, A, _ = _affine_map(problem)
    assert relax.value == pytest.approx(float(np.linalg.norm(c + A @ X.ravel(order="F"))),
                                        rel=1e-6)


def test_bound_respects_the_field_change_bound():
    """A tighter actuator can only raise the bound, and it stays below a feasible design."""
    rng = np.random.default_rng(5)
    angles = rng.uniform(-0.25, 0.25, 4)
    free = certify(_problem(angles))
    tight = certify(_problem(angles, max_field_change=0.002))
    assert tight.lower_bound_n_m >= free.lower_bound_n_m * (1 - 1e-6)
    # constant fields meet any change bound: the best constant-field design for axial magnets
    problem = _problem(angles, max_field_change=0.002)
    mu = np.tile(problem.tentacle.moment_magnitude * problem.environment.e_ins, (4, 1))
    best = min(
        _residual(problem, mu, np.tile(b, (4, 1)))
        for b in problem.max_field * rng.uniform(-0.7, 0.7, size=(200, 2))
    )
    assert tight.lower_bound_n_m <= best


def _exact_three_segment_path(rng: np.random.Generator) -> tuple[DesignProblem, float]:
    """n = 3, one link per segment: for a random magnetisation, q1, q2 are free (steps 1 and 2
    have 1 and 2 equations, linear in the step's field) and q3 is a root of step 3's
    consistency condition (3 equations in B(3)): a path on which an exact design exists.
    Returns the problem and the residual of that design."""
    t = Tentacle(n_segments=3, links_per_segment=1, stiffness_rule=StiffnessRule.PAPER)
    env = Environment()
    C = t.moment_magnitude
    ang = rng.uniform(-1.0, 1.0, 3)
    ang[0] = 0.0
    base = math.atan2(env.e_ins[1], env.e_ins[0])
    mu = C * np.stack([np.cos(base + ang), np.sin(base + ang)], 1)
    chain = Chain.at_step(t, env, 3)
    q12 = rng.uniform(-0.15, 0.15, 2)

    def consistency(q3):
        theta = np.cumsum(np.concatenate([q12, [q3]]))
        r0 = chain.torques(theta, mu, np.zeros(2))
        _, A, _, _ = chain.design_jacobians(theta, mu, np.zeros(2))
        return float(np.cross(A[:, 0], A[:, 1]) @ r0)

    grid = np.linspace(-0.6, 0.6, 121)
    vals = [consistency(g) for g in grid]
    i = next(i for i in range(len(grid) - 1) if vals[i] * vals[i + 1] < 0)
    q3 = brentq(consistency, grid[i], grid[i + 1], xtol=1e-15)
    desired, t = desired_from_angles(np.concatenate([q12, [q3]]), t, env)
    problem = DesignProblem(tentacle=t, environment=env, desired=desired, max_field=1.0)
    ctx = _ctx(problem)
    q = [desired.at_step(k, 1) for k in (1, 2, 3)]
    B = least_squares_fields(ctx, mu, q)
    return problem, _residual(problem, mu, B)


def test_exact_design_exists_bound_is_zero_and_never_impossible():
    rng = np.random.default_rng(7)
    verdicts = []
    for _ in range(3):
        problem, exact = _exact_three_segment_path(rng)
        scale = problem.tentacle.reference_stiffness
        assert exact < 1e-10 * scale  # the construction works: an exact design exists
        cert = certify(problem)
        assert cert.verdict != "impossible", cert
        assert cert.lower_bound_n_m <= cert.tolerance_n_m
        verdicts.append(cert.verdict)
    # and it finds such a design itself (the claim is its residual, within the tolerance)
    assert verdicts.count("possible") >= 2, verdicts


def test_straight_path_without_gravity_is_proven_possible():
    """No load at all: B = 0 is exact; the relaxation must find and exhibit such a design."""
    problem = _problem(np.zeros(4), L=2, rule=StiffnessRule.CONSISTENT, gravity=(0.0, 0.0))
    cert = certify(problem)
    assert cert.verdict == "possible"
    assert cert.design_residual_n_m <= cert.tolerance_n_m


def test_overdetermined_curved_path_is_proven_impossible_and_the_claim_holds():
    """n = 5 with two links per segment: 30 equations for 19 unknowns under 20 mT. The claim
    'impossible' is checked against the best residual many starts find."""
    rng = np.random.default_rng(11)
    problem = _problem(rng.uniform(-0.25, 0.25, 5), L=2, rule=StiffnessRule.CONSISTENT)
    cert = certify(problem)
    assert cert.verdict == "impossible"
    assert _best_of_starts(problem, rng, starts=4) > cert.tolerance_n_m


def test_gauge_fix_does_not_change_the_bound():
    rng = np.random.default_rng(2)
    problem = _problem(rng.uniform(-0.25, 0.25, 4))
    fixed = solve_relaxation(problem, fix_gauge=True)
    free = solve_relaxation(problem, fix_gauge=False)
    assert fixed.value == pytest.approx(free.value, rel=1e-5, abs=1e-9 * fixed.scale)


def test_relaxation_start_is_a_valid_magnetisation():
    rng = np.random.default_rng(4)
    problem = _problem(rng.uniform(-0.25, 0.25, 4))
    mu = relaxation_start(problem)
    np.testing.assert_allclose(np.linalg.norm(mu, axis=1), problem.tentacle.moment_magnitude,
                               rtol=1e-12)
    np.testing.assert_allclose(mu[0] / np.linalg.norm(mu[0]), problem.environment.e_ins,
                               atol=1e-6)


def test_auto_rule():
    assert should_certify(None, 4) and not should_certify(None, 5)
    assert should_certify(True, 32) and not should_certify(False, 4)


def test_design_reports_the_certificate_on_the_wire():
    """solver.certificate on a request reaches the design, whose bound is below the residual
    of the design it returns, and travels in diagnostics.certificate."""
    from datetime import UTC, datetime

    from api_schemas import DesignRequest
    from service import convert
    from service.convert import SolverCaps
    from solvers.design import design

    rng = np.random.default_rng(1)
    angles = rng.uniform(-0.15, 0.15, 3)
    points = np.concatenate([[[0.0, 0.0]], np.cumsum(
        0.014 * np.stack([np.sin(np.cumsum(angles)), -np.cos(np.cumsum(angles))], 1), 0)])
    caps = SolverCaps(max_starts=4, max_iterations=200, max_time_limit_s=20.0)
    for setting, expected in ((True, True), (False, False), ("auto", True)):
        body = {"path": {"points_m": points.tolist()}, "tentacle": {"n_segments": 3},
                "solver": {"starts": 1, "certificate": setting}, "compare_baseline": False}
        request = DesignRequest.model_validate(body)
        problem = convert.to_problem(request, max_segments=64)
        options, used, _ = convert.to_options(request.solver, caps)
        result = design(problem, options)
        assert (result.certificate is not None) == expected
        wire = convert.to_design_response(
            result, environment=problem.environment, design_id="x",
            created_at=datetime.now(UTC), request_sha256="0" * 64, solver=used)
        if not expected:
            assert wire.diagnostics.certificate is None
            continue
        cert = wire.diagnostics.certificate
        assert cert is not None and cert.verdict == result.certificate.verdict
        assert cert.lower_bound_n_m == result.certificate.lower_bound_n_m
        assert cert.lower_bound_n_m <= wire.metrics.residual_norm_n_m * (1 + 1e-7)


def test_a_forced_certificate_never_overruns_the_time_limit_by_its_cost():
    """solver.certificate = true at a size whose relaxation takes minutes, with a short time
    limit: the design says it skipped it rather than running past the limit."""
    from solvers.certificate import estimated_cost_s
    from solvers.design import design
    from solvers.problem import DesignOptions

    assert estimated_cost_s(4) < 1.0 < estimated_cost_s(16) < estimated_cost_s(32)
    problem = _problem(np.full(20, 0.02), L=1)
    result = design(problem, DesignOptions(starts=1, certificate=True, time_limit_s=5.0,
                                           reached_shape_phase=False))
    assert result.certificate is None
    assert any("certificate skipped" in w for w in result.warnings)
