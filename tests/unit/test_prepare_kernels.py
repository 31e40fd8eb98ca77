"""design() compiles its numba kernels before its time limit's clock starts.

On a fresh install the kernels take tens of seconds to compile; inside the clock they ate a
library user's first design's time limit. The compilation is replaced here by a stand-in
that records what was asked, compiles, and then waits longer than the time limit: a design
that counted it would come back ``time_limit``.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from solvers import (
    DesignOptions,
    DesignProblem,
    DesignStatus,
    Environment,
    Tentacle,
    design,
    forward,
)
from solvers.path import desired_from_points

STAND_IN_S = 1.5  # [s] longer than the design's time limit below


@pytest.fixture
def slow_compile(monkeypatch: pytest.MonkeyPatch) -> list[tuple[bool, bool]]:
    asked: list[tuple[bool, bool]] = []
    real = forward.compile_kernels

    def stand_in(*, spatial: bool = True, fields: bool = True) -> None:
        asked.append((spatial, fields))
        # the real compilation too (loading the kernels from numba's cache takes about a
        # second itself), then a delay longer than the time limit: only the delay is known
        real(spatial=spatial, fields=fields)
        time.sleep(STAND_IN_S)

    monkeypatch.setattr(forward, "_PREPARED", set())  # a fresh process
    monkeypatch.setattr(forward, "compile_kernels", stand_in)
    return asked


def _problem() -> DesignProblem:
    s = np.linspace(0.0, 1.0, 60)
    points = np.column_stack([0.004 * np.sin(2.0 * s), -0.04 * s])  # 40 mm, gently curved
    env = Environment()
    desired, t = desired_from_points(points, Tentacle(), env, n_segments=2)
    return DesignProblem(tentacle=t, environment=env, desired=desired)


def test_the_first_design_compiles_before_its_clock(slow_compile: list) -> None:
    res = design(_problem(), DesignOptions(starts=1, time_limit_s=1.0))
    assert slow_compile == [(False, False)]  # planar, uniform field: no 3-D, no field loads
    assert res.status is not DesignStatus.TIME_LIMIT
    assert res.solve_time_s < STAND_IN_S


def test_later_designs_do_not_compile_again(slow_compile: list) -> None:
    design(_problem(), DesignOptions(starts=1, time_limit_s=10.0))
    design(_problem(), DesignOptions(starts=1, time_limit_s=10.0))
    assert slow_compile == [(False, False)]


def test_a_wider_group_covers_a_narrower_one(monkeypatch: pytest.MonkeyPatch) -> None:
    slow_compile: list[tuple[bool, bool]] = []  # what was asked (nothing is compiled here)

    def stand_in(*, spatial: bool = True, fields: bool = True) -> None:
        slow_compile.append((spatial, fields))
        forward._PREPARED.add((spatial, fields))

    monkeypatch.setattr(forward, "_PREPARED", set())
    monkeypatch.setattr(forward, "compile_kernels", stand_in)
    forward.prepare_kernels(spatial=True, fields=True)
    forward.prepare_kernels(spatial=False, fields=False)
    forward.prepare_kernels(spatial=True, fields=False)
    assert slow_compile == [(True, True)]
    forward._PREPARED.clear()
    forward.prepare_kernels(spatial=False, fields=True)
    forward.prepare_kernels(spatial=True, fields=False)  # not covered: 3-D was not compiled
    assert slow_compile == [(True, True), (False, True), (True, False)]
