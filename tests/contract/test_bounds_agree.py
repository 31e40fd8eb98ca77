"""Limits that the contract and the numerical core each state (they may not import each
other): the same numbers on both sides, and dependency bounds the code really runs on."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import osqp
from packaging.requirements import Requirement

import api_schemas
import solvers.model

ROOT = Path(__file__).resolve().parents[2]


def test_max_links_of_the_wire_is_the_solvers_max_links() -> None:
    assert api_schemas.MAX_LINKS == solvers.model.MAX_LINKS


def test_osqp_lower_bound_admits_only_the_api_the_code_uses() -> None:
    """subproblem.py uses osqp.SolverStatus and setup(..., polishing=...), osqp 1.x API that
    0.6 does not have: the declared bound must exclude every 0.x release."""
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    (req,) = [Requirement(d) for d in deps if re.match(r"osqp\b", d)]
    assert hasattr(osqp, "SolverStatus")
    assert not req.specifier.contains("0.6.5") and not req.specifier.contains("0.6.7")
    assert req.specifier.contains("1.0.0") and req.specifier.contains(osqp.__version__)


def test_3d_obstacle_sizes_of_the_wire_fit_the_solvers() -> None:
    """What the wire admits the geometry takes: a size error never surfaces from inside."""
    import solvers.geometry

    assert api_schemas.MAX_LUMEN_POINTS <= solvers.geometry.MAX_POLYLINE_POINTS
    assert api_schemas.MAX_MESH_TRIANGLES <= solvers.geometry.MAX_MESH_TRIANGLES
