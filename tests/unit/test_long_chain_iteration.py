"""The long chains' cuts (stop 23, helper plin3): the compiled parameter path for the cone
rows' form (n >= SOC_ROWS_MIN_SEGMENTS, planar) against the dictionary path it replaces, to
the bit (the designs must not move), and its guard on the stability Jacobians."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from test_iteration_kernels import _bits  # tests/unit/

from solvers import Environment, Tentacle, desired_from_angles
from solvers.errors import SubproblemSolveError
from solvers.path import Obstacle
from solvers.residuals import Context, TorqueResidual
from solvers.scp import SCPOptions, run_scp
from solvers.subproblem import SOC_ROWS_MIN_SEGMENTS, Accuracy, Subproblem

N = SOC_ROWS_MIN_SEGMENTS


def _posed(obstacles: tuple = (), n: int = N) -> list[tuple[Subproblem, object]]:
    """The subproblems a short real SCP run poses (a gently bent long chain, random start)."""
    t = Tentacle(n_segments=n, links_per_segment=2)
    env = Environment(gravity=(1.0, -9.81))
    angles = np.radians(3.0 * np.sin(np.arange(2 * n) * 0.9) + 1.0)
    d, t = desired_from_angles(angles, t, env)
    ctx = Context(tentacle=t, environment=env, desired=d, obstacles=obstacles,
                  max_field=0.02, stability_rank=2)
    seen: list[tuple[Subproblem, object]] = []
    real = Subproblem.solve

    def spy(self, data, accuracy=Accuracy.FINE):
        seen.append((self, data))
        return real(self, data, accuracy)

    rng = np.random.default_rng(8)
    ang = rng.uniform(-np.pi, np.pi, n)
    x0 = np.concatenate([np.stack([np.cos(ang), np.sin(ang)], 1).ravel(),
                         rng.normal(size=2 * n) * 0.3])
    mp = pytest.MonkeyPatch()
    mp.setattr(Subproblem, "solve", spy)
    try:
        run_scp(TorqueResidual(ctx), x0, np.ones(n), SCPOptions(max_iterations=3),
                deadline=np.inf, max_field_change=0.3)
    finally:
        mp.undo()
    assert seen, "the SCP run posed no subproblem"
    return seen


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
