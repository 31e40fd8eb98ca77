"""Provenance of a design (DESIGN.md §11): what made it, so that it can be reproduced.

One place computes it, so that every design response and anything keyed on "what made this
design" (the store's cache key) agree: the tool's version from the installed package's
metadata, the versions of the numerical libraries the solve ran on, and the effective
solver settings (the request's, after the server's caps).
"""

from __future__ import annotations

import functools
from importlib import metadata
from typing import Any

from api_schemas import EffectiveSolver, Provenance

DISTRIBUTION = "magnetic-tentacle-design"
"""The tool's distribution name (pyproject.toml ``[project] name``)."""

SOLVER_DISTRIBUTIONS = ("numpy", "scipy", "cvxpy", "clarabel", "osqp", "numba")
"""The numerical libraries whose versions can change a design's numbers."""


@functools.cache
def tool_version() -> str:
    """The installed tool's version, ``"unknown"`` when it runs from an uninstalled tree."""
    try:
        return metadata.version(DISTRIBUTION)
    except metadata.PackageNotFoundError:
        return "unknown"


@functools.cache
def _solver_versions() -> tuple[tuple[str, str], ...]:
    found = []
    for name in SOLVER_DISTRIBUTIONS:
        try:
            found.append((name, metadata.version(name)))
        except metadata.PackageNotFoundError:  # an optional backend that is not installed
            continue
    return tuple(found)


def solver_versions() -> dict[str, str]:
    """``{distribution: version}`` of the installed numerical libraries."""
    return dict(_solver_versions())


def effective_settings(solver: EffectiveSolver) -> dict[str, Any]:
    """The settings a solve actually ran with, as plain JSON values (sorted keys)."""
    return dict(sorted(solver.model_dump(mode="json").items()))


def design_provenance(solver: EffectiveSolver) -> Provenance:
    """The provenance block of a design solved with the effective settings ``solver``."""
    return Provenance(
        version=tool_version(),
        solvers=solver_versions(),
        settings=effective_settings(solver),
    )
