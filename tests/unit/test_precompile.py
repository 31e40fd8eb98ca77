"""``solvers.subproblem.precompile`` and ``warm_up`` build what the design then poses: after
a precompile of a size, a design of that size, with obstacles or without, compiles nothing."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

import solvers.subproblem as sub_module
from api_schemas import DesignRequest
from service import convert
from solvers.design import design
from solvers.problem import DesignOptions
from solvers.subproblem import Backend, ParameterMap, SubproblemKey, ranks_for

PATH = [[0.0, 0.0], [0.001, -0.014], [0.003, -0.028], [0.004, -0.042], [0.004, -0.056]]


@pytest.fixture
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    monkeypatch.setenv("TENTACLE_CACHE_DIR", str(tmp_path))
    sub_module.get_subproblem.cache_clear()
    yield tmp_path / "subproblems"
    sub_module.get_subproblem.cache_clear()


@pytest.fixture
def compiles(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    """Every compilation of a subproblem from here on (a cache load is none)."""
    calls: list[Any] = []
    original = ParameterMap.compile.__func__  # type: ignore[attr-defined]

    def counted(cls: type[ParameterMap], problem: Any, *args: Any, **kwargs: Any) -> Any:
        calls.append(problem)
        return original(cls, problem, *args, **kwargs)

    monkeypatch.setattr(ParameterMap, "compile", classmethod(counted))
    return calls


def _design(body: dict[str, Any], backend: str = "clarabel") -> None:
    request = DesignRequest.model_validate(body)
    problem = convert.to_problem(request, max_segments=64, max_links=512)
    design(problem, DesignOptions(starts=1, max_iterations=3, backend=Backend(backend)))


@pytest.mark.parametrize("obstacles", [[], [{"center_m": [0.006, -0.02], "radius_m": 0.002}]])
def test_a_design_after_precompile_compiles_no_subproblem(
    cache: Path, compiles: list[Any], obstacles: list[dict[str, Any]]
) -> None:
    sub_module.precompile(2, links_per_segment=2)
    sub_module.get_subproblem.cache_clear()  # a new worker: only the disk cache is left
    compiles.clear()
    _design({"path": {"points_m": PATH}, "tentacle": {"n_segments": 2},
             "obstacles": obstacles, "compare_baseline": False})
    assert compiles == [], "the design compiled a subproblem that precompile did not"


def test_precompile_covers_the_backends_asked_for(cache: Path, compiles: list[Any]) -> None:
    keys = sub_module.precompile(2, links_per_segment=2, backends=(Backend.OSQP,))
    assert {k.backend for k in keys} == {Backend.OSQP}
    sub_module.get_subproblem.cache_clear()
    compiles.clear()
    _design({"path": {"points_m": PATH}, "tentacle": {"n_segments": 2},
             "obstacles": [{"polyline_m": [[0.01, 0.0], [0.01, -0.06]]}],
             "compare_baseline": False}, backend="osqp")
    assert compiles == []


def test_warm_up_drops_entries_no_design_poses(cache: Path) -> None:
    ranks = ranks_for(2, 2, 2)
    unused = SubproblemKey(2, ranks, Backend.CLARABEL, False, 1)  # an older precompile's
    used = SubproblemKey(2, ranks, Backend.CLARABEL, False, sub_module.posed_clearance_rows()[1])
    for key in (unused, used):
        sub_module.get_subproblem(key)
    assert len(list(cache.glob("*.npz"))) == 2
    sub_module.get_subproblem.cache_clear()
    assert sub_module.warm_up() == 1
    assert sub_module.get_subproblem.cache_info().currsize == 1
    assert len(list(cache.glob("*.npz"))) == 1
