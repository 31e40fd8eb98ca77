"""Where the torque phase starts: a deterministic core, then directions drawn from the seed.

A design's starts (``DesignOptions.starts``) are, in order:

- start 0, the axial magnetisation (every segment along its own axis: the conventional
  catheter's magnetisation);
- start 1, the magnetisation read off the semidefinite (Shor) relaxation of the paper's
  torque residual (``certificate.solve_relaxation``: its leading eigenvector, moments put
  on their circles, the gauge mu_1 along the distal axis), on paths of at most
  ``RELAXATION_START_MAX_SEGMENTS`` segments;
- the others, random directions from ``seed`` (``design._random_magnetization``).

Why the relaxation: the paper's objective is bilinear in the moments and the fields, and
its landscape over the moments' angles has many local minima; which of them a random
start falls into is a lottery, and the reached-shape phase polishes whatever basin it is
given (on the S-curve of issue 17, 40 random starts ended at 0.60-2.6 mm full-shape RMS).
The relaxation sees every basin at once (its optimum bounds every design's residual from
below), and its read-off is a property of the path alone: the same for every seed, and so
is everything the deterministic core leads to. The seed only draws the starts beyond it,
so a request's answer depends on the seed only where an extra start finds a better basin.

The relaxation is a semidefinite program of side 1 + 4n (its cost grows like n^6:
docs/solver.md "A lower bound"); beyond the size limit, or when its solver fails or
returns no finite solution, start 1 is a random direction as the others (the design never
fails for its start).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .model import FloatArray, axial_magnetization
from .problem import DesignProblem
from .residuals import Context

# The relaxation's cost at n segments (one process, best of 3, default and paper chains:
# docs/solver.md) against a whole default design there (benchmarks/s_curve_seeds.py --peers):
# below 10 % of the design up to 8 segments; at 12 it costs seconds
RELAXATION_START_MAX_SEGMENTS = 8
RELAXATION_START = 1  # the start (0-based) the relaxation's read-off takes


@dataclass(slots=True)
class StartPlan:
    """The start magnetisations of one design, computed when asked for (a design that stops
    after its first start never solves the relaxation).

    ``problem`` is the problem the torque phase runs on (for a cascade, the coarse one);
    ``ctx`` its context; ``seed`` draws the random starts.
    """

    problem: DesignProblem
    ctx: Context
    seed: int
    _rng: np.random.Generator = field(init=False)
    _relaxed: FloatArray | None = field(init=False, default=None)
    _tried: bool = field(init=False, default=False)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)

    def uses_relaxation(self, s: int) -> bool:
        """Whether start s (0-based) is the relaxation's read-off (if it can be computed)."""
        return s == RELAXATION_START and self.ctx.n <= RELAXATION_START_MAX_SEGMENTS

    def start(self, s: int) -> tuple[FloatArray, str]:
        """Start s (0-based) of the torque phase, asked for in order 0, 1, 2, ...: (mu0 (n, 2)
        [A m^2] body frame, what it is in words: "axial", "relaxation" or "random")."""
        if s == 0:
            return axial_magnetization(self.problem.tentacle, self.problem.environment), "axial"
        if self.uses_relaxation(s):
            mu = self.relaxed()
            if mu is not None:
                return mu, "relaxation"
        from .design import _random_magnetization

        return _random_magnetization(self.ctx, self._rng), "random"

    def relaxed(self) -> FloatArray | None:
        """The relaxation's read-off magnetisation (solved once), or None if its solver
        failed or gave no finite solution."""
        if not self._tried:
            self._tried = True
            self._relaxed = relaxation_magnetization(self.problem)
        return self._relaxed


def relaxation_magnetization(problem: DesignProblem) -> FloatArray | None:
    """The magnetisation (n, 2) [A m^2] body frame read off the Shor relaxation of the
    paper's objective on ``problem`` (certificate.py: leading eigenvector, moments on their
    circles, mu_1 along the distal axis), or None when the relaxation's solver fails or its
    solution is not finite. Deterministic: a function of the problem alone."""
    from .certificate import extract_design, solve_relaxation
    from .errors import SubproblemSolveError

    try:
        relax = solve_relaxation(problem)
    except SubproblemSolveError:
        return None
    if not (np.all(np.isfinite(relax.X)) and math.isfinite(relax.value)):
        return None
    mu, _ = extract_design(problem, relax.X)
    return mu


__all__ = [
    "RELAXATION_START",
    "RELAXATION_START_MAX_SEGMENTS",
    "StartPlan",
    "relaxation_magnetization",
]
