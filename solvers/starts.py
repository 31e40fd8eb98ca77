"""A start that does not depend on the seed: the relaxation's, when the seed's starts miss.

The design's starts (``DesignOptions.starts``: axial, then random directions from
``seed``) go through the torque phase, and the most promising of them through the
reached-shape phase. When no candidate then follows the path (admissible and within
``FOLLOW_TOLERANCE`` full-shape RMS), ``relaxation_candidate`` runs one more start: the
magnetisation read off the semidefinite (Shor) relaxation of the paper's torque residual
(certificate.py's relaxation, solved by ``solve_start_relaxation``; its leading
eigenvector, moments put on their circles, mu_1 along the distal axis). It goes through
the torque phase, and through the reached-shape phase if it would have ranked among the
``reached_shape_starts`` most promising starts, in addition to them.

Why: the paper's objective is bilinear in the moments and the fields, and over the
moments' angles it has many local minima; which of them a random start falls into is a
lottery, and the reached-shape phase polishes whatever basin it is given. On the S-curve
of issue 17 (tests/data/s_curve.json, 2 starts), 40 random starts end anywhere from 0.60 to
2.6 mm, and seeds 0-9 answered 0.61-1.20 mm. The relaxation sees every basin at once (its
optimum bounds every design's residual from below), and its read-off is a property of the
path alone: the same for every seed. Its torque phase, though, starts from the trust
radius the seed's last torque phase ended with (the radius carries from phase to phase,
solvers/design.py), so the candidate it becomes can differ a little between seeds; a fresh
radius for it was measured (stop 21, one-start designs of `benchmarks/engine.py`: 3 more
than 0.01 mm worse, none closer) and not kept. So an answer either follows the path
(every seed's answers then agree within FOLLOW_TOLERANCE) or, where the relaxation's
candidate ranks to be polished, is at least as good as this seed's polish of the
relaxation's start. With more starts
than ``reached_shape_starts`` the seed's own starts can rank ahead of it, and the answer
still depends on the seed (the S-curve with 4 starts: 0.61-0.85 mm).
Its reached-shape run is stopped, like any candidate's, when it is dominated
(``design._Design.dominated``: 6 iterations in, still over 20 times the merit of an
admissible candidate already found); the answer is then better than that candidate by far.

It is an extra start, not in place of a random one: in place of the second start it
changed the answers of other paths both ways (measured on 25: 5 better, 3 worse) and on
scenario B (paper chain, 2 starts) it took the place of the random start that reaches
the desired shapes exactly. Run only where the seed's starts missed, and polished in
addition to them, it makes nothing worse (the candidates are a superset) and costs
nothing on paths already followed.

The relaxation is a semidefinite program of side 1 + 4n (its cost grows like n^6:
docs/solver.md "A lower bound"); beyond RELAXATION_START_MAX_SEGMENTS, or when its solver
fails or returns no finite solution, there is no extra start (the design never fails for
it).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from .assessment import FOLLOW_TOLERANCE
from .model import Environment, FloatArray
from .problem import DesignProblem

if TYPE_CHECKING:
    from .design import _Design, _Run
    from .residuals import TorqueResidual

# The start's relaxation costs (solve_start_relaxation, one process, CPU): 15 ms at n = 4,
# 37 ms at 6, 0.15-0.18 s at 8, growing like n^6 (docs/solver.md "A lower bound"), against
# 0.25-0.6 s for a whole default design at n = 4-6 and 0.45-0.9 s at 8
# (benchmarks/s_curve_seeds.py --peers): up to 6 segments it stays under a tenth of the
# design
RELAXATION_START_MAX_SEGMENTS = 6
# Clarabel's gap and feasibility tolerances for the start's relaxation [-]: a start uses only
# the leading eigenvector. Measured against certificate.py's solve (1e-8): the same optimum
# to 1e-5, the read-off within 5 degrees on scenarios B-D, the S-curve and smooth paths of
# n = 4 and 6, 17-28 degrees apart on scenario A, E and an n = 8 path
START_TOLERANCE = 1e-5


def follows(run: _Run) -> bool:
    """A candidate that is admissible and within FOLLOW_TOLERANCE of the path (the
    assessment's "follows the path")."""
    return run.bad == 0 and run.rms <= FOLLOW_TOLERANCE


def relaxation_candidate(
    coarse: _Design,
    job: _Design,
    pool: list[_Run],
    start: int,
    free: FloatArray,
    ranked: list[tuple[int, float]],
    polish_count: int,
) -> _Run | None:
    """The relaxation's start as one more start: its torque phase (on ``coarse``, the
    problem the other starts ran on), judged on ``job``, and the reached-shape phase if it
    would have been among the ``polish_count`` most promising of the starts (``ranked``:
    their ``_Run.promise`` as ranked before that phase), in addition to them. Labelled as
    start ``start`` (1-based). None when a candidate of ``pool`` already follows the path,
    the problem has more than RELAXATION_START_MAX_SEGMENTS segments, or the relaxation
    gives nothing."""
    if (
        any(follows(r) for r in pool)
        or coarse.ctx.n > RELAXATION_START_MAX_SEGMENTS
        or not isinstance(coarse.problem.environment, Environment)  # the relaxation is planar
    ):
        return None
    mu0 = relaxation_magnetization(coarse.problem, coarse.torque)
    if mu0 is None or job.out_of_time():
        return None
    run = job.move(coarse.torque_phase(
        f"start {start} (relaxation magnetisation)", start, mu0, free))
    # the same rule as for every start: where it is less promising than the candidates that
    # were polished (scenarios A, C, D: 3.3-4.0 mm against 0.3-1.4 mm), polishing it would
    # cost as much again for a worse answer (measured on A: 69 iterations, 0.58 mm)
    if run.exact or job.out_of_time() or sum(p < run.promise for p in ranked) >= polish_count:
        return run
    if run.radius is not None:  # polished from its own torque phase's radius, as the others
        job.radius = run.radius
    return job.polished(run, job.polish)


def relaxation_magnetization(
    problem: DesignProblem, torque: TorqueResidual | None = None
) -> FloatArray | None:
    """The magnetisation (n, 2) [A m^2] body frame read off the Shor relaxation of the
    paper's objective on ``problem`` (certificate.py: leading eigenvector, moments on their
    circles, mu_1 along the distal axis), or None when the relaxation's solver fails or its
    solution is not finite. Deterministic: a function of the problem alone. ``torque``: the
    problem's planar TorqueResidual if the caller has one (as ``solve_start_relaxation``)."""
    from .certificate import extract_design

    solved = solve_start_relaxation(problem, torque)
    if solved is None:
        return None
    mu, _ = extract_design(problem, solved[0])
    return mu


def solve_start_relaxation(
    problem: DesignProblem, torque: TorqueResidual | None = None
) -> tuple[FloatArray, float] | None:
    """certificate.py's relaxation (the same lifted map, constraints and gauge), posed to
    Clarabel directly and to START_TOLERANCE: (X (1 + 4n, 1 + 4n) scaled units, its
    objective [-]), or None if Clarabel ends without a finite solution.

    Why not ``certificate.solve_relaxation``: a start needs the relaxation's leading
    eigenvector, not a bound to 1e-8 (``certificate.solve_lifted`` poses the program). The
    gauge stays a constraint here rather than eliminated as the certificate does: the
    relaxation's optimal X is not unique (measured: the two forms' X 1e-3 to 4e-2 apart at
    the same optimum), so the other form would read off another start.

    ``torque``: the problem's planar TorqueResidual if the caller has one (a design's: its
    relaxation map, ``certificate._affine_map``, is then built once for this start and the
    design's certificate).
    """
    from .certificate import _affine_map, solve_lifted
    from .errors import SubproblemSolveError

    try:
        X, value, _status = solve_lifted(problem, tolerance=START_TOLERANCE,
                                         affine=_affine_map(problem, torque))
    except SubproblemSolveError:  # a crash of the solver only loses this start
        return None
    if not (np.all(np.isfinite(X)) and math.isfinite(value)):
        return None
    return X, value


__all__ = [
    "RELAXATION_START_MAX_SEGMENTS",
    "START_TOLERANCE",
    "follows",
    "relaxation_candidate",
    "relaxation_magnetization",
    "solve_start_relaxation",
]
