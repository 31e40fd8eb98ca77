"""solvers._conic.ConicProgram against closed-form minimisers: projections of a point onto
a hyperplane, a box and a ball (min 1/2 ||x - c||^2 is P = I, q = -c), and programs with
no solution (-> None)."""

from __future__ import annotations

import numpy as np
import pytest

from solvers._conic import ConicProgram
from solvers.poses import _least_squares

C = np.array([3.0, -1.0, 2.0])


def _project(prob: ConicProgram, c: np.ndarray = C) -> np.ndarray | None:
    return prob.solve(np.eye(len(c)), -c)


def test_unconstrained_quadratic_is_its_stationary_point():
    P = np.array([[4.0, 1.0], [1.0, 3.0]])
    q = np.array([1.0, -2.0])
    x = ConicProgram(2).solve(P, q)
    assert np.allclose(x, np.linalg.solve(P, -q), atol=1e-7)


def test_equality_is_the_projection_onto_the_hyperplane():
    a, b = np.array([1.0, 2.0, -1.0]), 0.5
    prob = ConicProgram(3)
    prob.eq(a[None], [b])
    want = C - a * (a @ C - b) / (a @ a)
    assert np.allclose(_project(prob), want, atol=1e-7)


def test_inequalities_are_the_projection_onto_a_box():
    prob = ConicProgram(3)
    prob.leq(np.eye(3), [1.0, 0.0, 5.0])  # x <= upper
    prob.leq(-np.eye(3), [2.0, 0.5, 2.0])  # x >= lower
    want = np.clip(C, [-2.0, -0.5, -2.0], [1.0, 0.0, 5.0])
    assert np.allclose(_project(prob), want, atol=1e-7)


def test_abs_leq_bounds_an_affine_function_on_both_sides():
    a = np.array([0.0, 1.0, 0.0])
    prob = ConicProgram(3)
    prob.abs_leq(a, 0.25, 0.5)  # |0.25 + x1| <= 0.5: x1 in [-0.75, 0.25]
    assert np.allclose(_project(prob), [3.0, -0.75, 2.0], atol=1e-7)
    prob = ConicProgram(3)
    prob.abs_leq(a, -2.0, 0.5)  # x1 in [1.5, 2.5]
    assert np.allclose(_project(prob), [3.0, 1.5, 2.0], atol=1e-7)


def test_cone_is_the_projection_onto_a_ball():
    centre, radius = np.array([1.0, 0.0, 1.0]), 0.8
    prob = ConicProgram(3)
    prob.soc(radius, -centre, np.eye(3))  # ||x - centre|| <= radius
    d = C - centre
    want = centre + radius * d / np.linalg.norm(d)
    assert np.allclose(_project(prob), want, atol=1e-6)


def test_cone_on_a_subspace_with_an_offset():
    # ||(x0 + x1) - 1|| <= 0.5 on a 1-row U: x0 + x1 in [0.5, 1.5]; C's sum is 2 -> 1.5,
    # the projection moves x0 and x1 equally
    prob = ConicProgram(3)
    prob.soc(0.5, np.array([-1.0]), np.array([[1.0, 1.0, 0.0]]))
    assert np.allclose(_project(prob), [2.75, -1.25, 2.0], atol=1e-6)


def test_all_kinds_together_and_call_order_does_not_matter():
    a, b = np.array([1.0, 1.0, 1.0]), 1.0
    def build(order: str) -> ConicProgram:
        prob = ConicProgram(3)
        for kind in order:
            if kind == "e":
                prob.eq(a[None], [b])
            elif kind == "l":
                prob.leq(np.array([[0.0, 0.0, 1.0]]), [0.2])
            else:
                prob.soc(10.0, np.zeros(3), np.eye(3))  # inactive
        return prob
    # x2 <= 0.2 active; then the projection of (3, -1) onto x0 + x1 = 0.8
    want = np.array([3.0 - 0.6, -1.0 - 0.6, 0.2])
    x1, x2 = _project(build("els")), _project(build("sle"))
    assert np.allclose(x1, want, atol=1e-6)
    assert np.array_equal(x1, x2)  # the same input to Clarabel, row for row


def test_infeasible_program_is_none():
    prob = ConicProgram(2)
    prob.leq(np.array([[1.0, 0.0]]), [-1.0])  # x0 <= -1
    prob.leq(np.array([[-1.0, 0.0]]), [-1.0])  # x0 >= 1
    assert prob.solve(np.eye(2), np.zeros(2)) is None
    prob = ConicProgram(2)
    prob.soc(-1.0, np.zeros(2), np.eye(2))  # ||x|| <= -1
    assert prob.solve(np.eye(2), np.zeros(2)) is None


def test_unbounded_program_is_none():
    prob = ConicProgram(2)
    prob.leq(np.array([[1.0, 0.0]]), [0.0])  # x0 <= 0, min x0 (no quadratic term)
    assert prob.solve(np.zeros((2, 2)), np.array([1.0, 0.0])) is None


def test_non_finite_data_is_none_not_a_crash():
    prob = ConicProgram(2)
    prob.leq(np.eye(2), [1.0, 1.0])
    assert prob.solve(np.eye(2), np.array([np.nan, 0.0])) is None


def test_rows_of_the_wrong_shape_are_refused():
    prob = ConicProgram(3)
    with pytest.raises(ValueError, match="over 3 variables"):
        prob.leq(np.ones((2, 2)), [1.0, 1.0])
    with pytest.raises(ValueError, match="right-hand sides"):
        prob.eq(np.ones((2, 3)), [1.0])
    with pytest.raises(ValueError):
        prob.soc(1.0, np.zeros(2), np.ones((3, 3)))


def test_least_squares_is_the_normal_equations_solution():
    rng = np.random.default_rng(3)
    J, e = rng.normal(size=(6, 3)), rng.normal(size=6)
    reg = np.array([0.1, 0.0, 0.3])
    x = _least_squares(ConicProgram(3), e, J, reg)
    want = np.linalg.solve(J.T @ J + np.diag(reg), -J.T @ e)
    assert np.allclose(x, want, atol=1e-6)
