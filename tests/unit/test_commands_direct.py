"""The coil starts' least-squares currents posed to Clarabel directly
(`commands._least_squares_currents`, used by `commands.fit_fields` and
`command_scp.torque_phase_currents`) against the same problems written in cvxpy.

The direct form claims to hand Clarabel cvxpy's very program, so the check is strict:
P, q, A (its sparsity too), b and the cones equal bit for bit to what
``cvxpy.Problem.get_problem_data(CLARABEL)`` gives, and hence the same currents to the
last bit; and the currents keep the limits (the current box, the power cone, the field at
every desired link centre), and minimise the objective (no
feasible point along random directions does better).
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest
import scipy.sparse as sp

from solvers import command_scp as cs
from solvers import commands
from solvers.actuators import builtin
from solvers.commands import CurrentTorqueModel, fit_fields
from solvers.model import Environment, Tentacle
from solvers.path import desired_from_angles
from solvers.sources import Coils

COILS = builtin()["eight_coil"][1]
# the limits change the program's rows: the box and the power cone, each alone, and none
SOURCES = {
    "box+power": COILS,
    "box": Coils(COILS.coils, max_current_a=COILS.max_current_a),
    "power": Coils(COILS.coils, max_power_w=COILS.max_power_w),
    "none": Coils(COILS.coils),
    "dipoles": builtin()["eight_coil_dipoles"][1],
}


def _cvxpy_limits(src, x):
    return commands._limit_constraints(src, x)


def _fit_cvxpy(model, fields, max_field_t):
    """fit_fields as it was written in cvxpy (the reference)."""
    src, C, dim = model.source, model.n_commands, model.dim
    probs = []
    for k in range(1, model.n + 1):
        x = cp.Variable(C)
        A = model.A_links[k - 1]
        target = np.asarray(fields[k - 1], dtype=np.float64)[:dim]
        err = cp.hstack([A[j][:dim] @ x - target for j in range(len(A))])
        cons = _cvxpy_limits(src, x) + [cp.norm(A[j] @ x, 2) <= max_field_t
                                        for j in range(len(A))]
        probs.append((cp.Problem(cp.Minimize(cp.sum_squares(err / max_field_t)), cons), x))
    return probs


def _torque_cvxpy(model, mu, max_field_t, smoothing, previous, k, regularization=1e-6):
    """torque_phase_currents' step k as it was written in cvxpy (the reference)."""
    src, C = model.source, model.n_commands
    scale = cs.current_scale(model.A_links[-1], max_field_t)  # the SCP's unit (stop 23)
    x = cp.Variable(C)
    J = model.current_jacobian(k, mu) / model.k_ref
    r = model.c[k - 1] / model.k_ref + J @ x
    A = model.A_links[k - 1]
    cons = _cvxpy_limits(src, x) + [cp.norm(A[j] @ x, 2) <= max_field_t for j in range(len(A))]
    objective = (
        cp.sum_squares(r)
        + regularization * cp.sum_squares(x / scale)
        + smoothing * cp.sum_squares((x - previous) / scale)
        * float(np.sum((J * scale) ** 2) + 1e-30)
    )
    return cp.Problem(cp.Minimize(objective), cons), x


def _same_csc(a, b) -> bool:
    a, b = sp.csc_matrix(a), sp.csc_matrix(b)
    a.sort_indices()
    b.sort_indices()
    return (a.shape == b.shape and np.array_equal(a.indptr, b.indptr)
            and np.array_equal(a.indices, b.indices) and np.array_equal(a.data, b.data))


def _assert_same_program(captured, problem):
    data, _, _ = problem.get_problem_data(cp.CLARABEL)
    P, A, b, soc, n_zero, n_leq = captured
    assert _same_csc(P, sp.triu(data["P"]))
    assert not np.any(data["c"])
    assert _same_csc(A, data["A"])
    assert np.array_equal(b, data["b"])
    dims = data["dims"]
    assert (dims.zero, dims.nonneg, list(dims.soc)) == (n_zero, n_leq, soc)


@pytest.fixture(scope="module", params=[(2, "box+power"), (4, "box+power"), (3, "box"),
                                        (3, "power"), (3, "none"), (2, "dipoles")])
def case(request):
    n, name = request.param
    rng = np.random.default_rng(n)
    t = Tentacle(n_segments=n)
    desired, t = desired_from_angles(np.radians(rng.uniform(-25, 25, n)), t, Environment())
    model = CurrentTorqueModel(t, Environment(), desired, SOURCES[name], stability=False)
    ang = rng.uniform(-np.pi, np.pi, n)
    mu = np.column_stack([np.cos(ang), np.sin(ang)]) * t.moment_magnitude
    fields = rng.normal(size=(n, 2)) * 4e-3
    return model, mu, fields


@pytest.mark.parametrize("max_field_t", [0.01, 0.003])  # 0.003: the field limit binds
def test_fit_fields_is_cvxpys_program(case, monkeypatch, max_field_t):
    model, _, fields = case
    captured = []
    monkeypatch.setattr(commands, "_CAPTURE", captured)
    got = fit_fields(model, fields, max_field_t=max_field_t)
    refs = _fit_cvxpy(model, fields, max_field_t)
    assert len(captured) == len(refs) == model.n
    for k, ((prob, x), cap) in enumerate(zip(refs, captured, strict=True)):
        _assert_same_program(cap, prob)
        prob.solve(solver=cp.CLARABEL)
        assert np.array_equal(got[k], x.value)
        _assert_limits(model, k, got[k], max_field_t)


@pytest.mark.parametrize("smoothing", [0.0, 10.0])
def test_torque_phase_currents_is_cvxpys_program(case, monkeypatch, smoothing):
    model, mu, _ = case
    captured = []
    monkeypatch.setattr(commands, "_CAPTURE", captured)
    got = cs.torque_phase_currents(model, mu, max_field_t=0.01, smoothing=smoothing)
    previous = np.zeros(model.n_commands)
    for k in range(1, model.n + 1):
        prob, x = _torque_cvxpy(model, mu, 0.01, smoothing, previous, k)
        _assert_same_program(captured[k - 1], prob)
        prob.solve(solver=cp.CLARABEL)
        assert np.array_equal(got[k - 1], x.value)
        _assert_limits(model, k - 1, got[k - 1], 0.01)
        previous = got[k - 1]


def _assert_limits(model, k, current, max_field_t, tol=1e-6):
    src = model.source
    if src.max_current_a is not None:
        assert np.all(np.abs(current) <= src.max_current_a * (1 + tol))
    for lim in src.limits(np.zeros(src.tangent_size)):
        assert lim.violation(current) <= tol * max(1.0, getattr(lim, "bound", 1.0))
    B = model.A_links[k] @ current  # (N, 3) [T], the coils' full field at the link centres
    assert np.all(np.linalg.norm(B, axis=1) <= max_field_t * (1 + tol))


def test_fit_fields_minimises(case):
    """No feasible point near the answer fits the fields better (convexity: local = global)."""
    model, _, fields = case
    got = fit_fields(model, fields, max_field_t=0.01)
    rng = np.random.default_rng(7)
    for k in range(model.n):
        A = model.A_links[k]

        def f(x, A=A, k=k):
            return float(np.sum((A[:, :2] @ x - fields[k]) ** 2))

        def feasible(x, A=A):
            src = model.source
            return (all(lim.violation(x) <= 0 for lim in src.limits(np.zeros(src.tangent_size)))
                    and np.all(np.linalg.norm(A @ x, axis=1) <= 0.01))

        best = f(got[k])
        for _ in range(200):
            y = got[k] + rng.normal(size=got.shape[1]) * 10 ** rng.uniform(-4, 0)
            if feasible(y):
                assert f(y) >= best * (1 - 1e-6) - 1e-12
