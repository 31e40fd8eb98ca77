"""The stacked cone rows of a long chain's subproblem (issue 16, stop 22): ``_soc_values``
gathers every step's rows at once; they must be the numbers the step-by-step expression
gave, to the bit, and its guard must still refuse a Jacobian outside its step's columns."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from solvers.errors import SubproblemSolveError
from solvers.subproblem import Backend, SubproblemKey, get_subproblem, ranks_for


def _old_soc_values(sub, data):
    """The step-by-step expression ``_soc_values`` was before stop 22."""
    dim = sub.dim
    parts = {"Sdiff": [], "Soff": [], "Ssum": []}
    S0 = np.zeros((len(sub.ranks), 3))
    packed = sub._pack_lmi_jacobians(data.A)
    for k, (a0, a1, a2, ncol, _) in enumerate(sub.a_blocks):
        r = sub.ranks[k]
        rows = np.hstack([packed[a0:a1].reshape(r * r, ncol), packed[a1:a2].reshape(r * r, dim)])
        m0 = data.M0[k].ravel()
        if r == 1:
            S0[k] = (0.0, 0.0, m0[0])
            zero = np.zeros(ncol + dim)
            parts["Sdiff"].append(zero)
            parts["Soff"].append(zero)
            parts["Ssum"].append(rows[0])
            continue
        S0[k] = (m0[0] - m0[3], m0[1] + m0[2], m0[0] + m0[3])
        parts["Sdiff"].append(rows[0] - rows[3])
        parts["Soff"].append(rows[1] + rows[2])
        parts["Ssum"].append(rows[0] + rows[3])
    out = {name: np.concatenate(v) for name, v in parts.items()}
    out["S0"] = S0
    return out


@pytest.fixture(scope="module")
def sub():
    n = 10
    key = SubproblemKey(n_segments=n, ranks=ranks_for(n, 1, 2), backend=Backend.CLARABEL,
                        has_field_change=True)
    s = get_subproblem(key)
    assert s.soc_rows and s.ranks[0] == 1 and s.ranks[-1] == 2
    return s


def _data(sub, rng):
    """Random LMI data with each step's Jacobian zero outside its own columns."""
    A, M0 = [], []
    for k, (_, _, _, ncol, cb) in enumerate(sub.a_blocks):
        r = sub.ranks[k]
        Ak = np.zeros((r * r, sub.p))
        Ak[:, :ncol] = rng.normal(size=(r * r, ncol))
        Ak[:, cb : cb + sub.dim] = rng.normal(size=(r * r, sub.dim))
        if r == 2:  # symmetric blocks, as V^T H V is
            Ak[2] = Ak[1]
        A.append(Ak)
        w = rng.normal(size=r)
        M0.append(np.diag(w))
    return SimpleNamespace(A=A, M0=M0)


def test_soc_values_equal_the_step_by_step_expression_to_the_bit(sub):
    rng = np.random.default_rng(7)
    for _ in range(5):
        data = _data(sub, rng)
        got, want = sub._soc_values(data), _old_soc_values(sub, data)
        assert set(got) == set(want)
        for name in want:
            assert got[name].shape == want[name].shape, name
            assert got[name].tobytes() == want[name].tobytes(), name
    # the cone rows have one entry per stored column of each step
    assert len(got["Ssum"]) == sub.soc_offs[-1]


@pytest.mark.parametrize("where", ["later_moment", "other_field"])
def test_soc_values_refuse_a_jacobian_outside_its_step(sub, where):
    rng = np.random.default_rng(8)
    data = _data(sub, rng)
    _, _, _, ncol, cb = sub.a_blocks[3]
    col = ncol + 1 if where == "later_moment" else cb + sub.dim + 1
    data.A[3][0, col] = 1e-3
    with pytest.raises(SubproblemSolveError, match="outside its step"):
        _old_soc_values(sub, data)
    with pytest.raises(SubproblemSolveError, match="outside its step"):
        sub._soc_values(data)
