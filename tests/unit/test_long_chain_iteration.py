"""The long chains' cuts (stop 23, helper plin3): the compiled parameter path for the cone
rows' form (n >= SOC_ROWS_MIN_SEGMENTS, planar) against the dictionary path it replaces, to
the bit (the designs must not move), and its guard on the stability Jacobians."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from test_iteration_kernels import _bits  # tests/unit/
from test_iteration_kernels import _posed as _posed_short

import solvers.subproblem as sub_module
from solvers.errors import SubproblemSolveError
from solvers.path import Obstacle
from solvers.subproblem import SOC_ROWS_MIN_SEGMENTS, Subproblem

N = SOC_ROWS_MIN_SEGMENTS


def _posed(obstacles: tuple = (), n: int = N) -> list[tuple[Subproblem, object]]:
    """The subproblems a short real SCP run poses on a gently bent long chain."""
    return _posed_short(obstacles, n, 3.0 * np.sin(np.arange(2 * n) * 0.9) + 1.0,
                        iterations=3)


@pytest.fixture(scope="module")
def posed_long():
    return _posed()


def test_long_chain_parameter_vector_is_the_values_dictionarys_to_the_bit(posed_long) -> None:
    for sub, data in posed_long:
        assert sub.soc_rows  # the cone rows' form, not the LMI one the n < 9 test covers
        want = sub._map.vector({sub._names[k]: v for k, v in sub.values(data).items()})
        assert _bits(sub.parameters(data), want)
    sub, data = posed_long[-1]
    free = np.ones(len(data.free_mu))
    free[0] = 0.0
    data = replace(data, free_mu=free, mu=data.mu * 0.7)
    want = sub._map.vector({sub._names[k]: v for k, v in sub.values(data).items()})
    assert _bits(sub.parameters(data), want)


def test_long_chain_parameter_vector_with_clearance_rows_to_the_bit() -> None:
    posed = _posed((Obstacle(center=(0.004, 0.02), radius=0.002),))
    for sub, data in posed:
        assert sub.soc_rows and sub.key.clearance_rows
        want = sub._map.vector({sub._names[k]: v for k, v in sub.values(data).items()})
        assert _bits(sub.parameters(data), want)


def test_long_chain_parameter_vector_keeps_the_lmi_column_guard(posed_long) -> None:
    sub, data = posed_long[0]
    A = [a.copy() for a in data.A]
    A[0][:, -1] = 1.0  # step 1's stability made to depend on the last step's field
    with pytest.raises(SubproblemSolveError, match="outside its step's columns"):
        sub.parameters(replace(data, A=A))


def _reference_trimmed_qr(J, r, bounds, n, dim=2):
    """_block_qr_trimmed as written before (np.linalg.qr(mode="r") per step and once more)."""
    p2 = dim * n
    iu = np.triu_indices(dim)
    RB, S, tB, tails = np.zeros((n, len(iu[0]))), np.zeros((p2, p2)), np.zeros(p2), []
    for k in range(n):
        a, b = int(bounds[k]), int(bounds[k + 1])
        Jmu = J[a:b, :p2]
        used = np.flatnonzero(np.any(Jmu != 0.0, axis=0))
        c = int(used[-1]) + 1 if len(used) else 0
        block = np.zeros((max(b - a, dim), dim + c + 1))
        block[: b - a, :dim] = J[a:b, p2 + dim * k : p2 + dim * k + dim]
        block[: b - a, dim : dim + c] = Jmu[:, :c]
        block[: b - a, dim + c] = r[a:b]
        R = np.linalg.qr(block, mode="r")
        RB[k] = R[iu]
        S[dim * k : dim * k + dim, :c] = R[:dim, dim : dim + c]
        tB[dim * k : dim * k + dim] = R[:dim, dim + c]
        if R.shape[0] > dim:
            tail = np.zeros((R.shape[0] - dim, p2 + 1))
            tail[:, :c] = R[dim:, dim : dim + c]
            tail[:, p2] = R[dim:, dim + c]
            tails.append(tail)
    R2 = np.linalg.qr(np.vstack([*tails, np.zeros((p2, p2 + 1))]), mode="r")
    return tB, RB, S, R2[:p2, p2], R2[:p2, :p2]


@pytest.mark.parametrize("rows", [[2, 4, 6, 8, 10], [1, 1, 9, 30], [0, 4, 1], [3, 3]])
def test_trimmed_block_qr_is_the_per_step_numpy_qr_to_the_bit(rows) -> None:
    """The long chains' QR (n >= TRIMMED_QR_MIN_SEGMENTS; here on small n, the same code):
    step k's rows see the moments of the k + 1 segments outside and its own field only."""
    n = len(rows)
    rng = np.random.default_rng(3 + sum(rows))
    bounds = np.concatenate([[0], np.cumsum(rows)])
    J = np.zeros((bounds[-1], 4 * n))
    for k in range(n):
        a, b = bounds[k], bounds[k + 1]
        J[a:b, : 2 * (k + 1)] = rng.normal(size=(b - a, 2 * (k + 1)))
        J[a:b, 2 * n + 2 * k : 2 * n + 2 * k + 2] = rng.normal(size=(b - a, 2))
    r = rng.normal(size=bounds[-1])
    model = sub_module._block_qr_trimmed(J, r, bounds, n, 2)
    ref = _reference_trimmed_qr(J, r, bounds, n)
    for got, want in zip((model.tB, model.RB, model.S, model.tm, model.Rm), ref, strict=True):
        assert _bits(got, want)
    assert np.all(np.tril(model.Rm, -1) == 0.0)
