"""The continuum rod: the one chain model (chain.py) at fine resolution, for validation.

A planar, inextensible Kirchhoff rod (the elastica) discretised by its midpoint rule is the
chain with many links per segment and the ``consistent`` stiffness rule: the compliance of
the rod between neighbouring link midpoints, the clamp at the insertion point, and (for the
default tentacle, whose plain/magnetic interface falls on a link end at every even
resolution) links of one material each. It converges at second order in the link length
(tests/unit/test_rod.py measures it) and agrees with PyElastica
(benchmarks/crosscheck_pyelastica.py). Everything else, the energy, the insertion with its
continuation and snap-through detection, the clearances, is the same code as for the
paper's one link per segment.

In 3-D (a ``SpatialEnvironment``) the rod is the 3-D chain (spatial.py) at the same
resolution: bending about both axes across the tentacle and torsion (k_t = k_b / (1 + nu)),
the geometrically exact discretisation of a Kirchhoff rod with circular cross-section,
second order as in the plane (tests/unit/test_forward3d.py); the same insertion rules.

The optional magnetic dipole-dipole interaction between the magnetic parts of different
segments (_dipole.py) makes the Hessian dense; the equilibrium solver then takes its dense
path.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .errors import ProblemError
from .forward import DEFAULT_OPTIONS, ForwardOptions, Insertion, insert
from .metrics import centres_of, compute_metrics_from_centres, desired_shape_points
from .model import (
    MAX_CHAIN_LINKS,
    MAX_LINKS_PER_SEGMENT,
    Environment,
    FloatArray,
    StiffnessRule,
    Tentacle,
)
from .path import ObstacleLike
from .problem import DesignProblem, at_resolution, require_uniform_field
from .result import DesignResult, Metrics, Shape
from .spatial import SpatialEnvironment

DEFAULT_ELEMENTS_PER_SEGMENT = 64  # shape error ~3 um on a strongly bent 4-segment design
# the rod's continuation budget per insertion step: pushing out 64 links per segment takes
# far more corrector solves than the paper's one link does
ROD_OPTIONS = replace(DEFAULT_OPTIONS, max_continuation_steps=20_000)


def rod_tentacle(
    tentacle: Tentacle, elements_per_segment: int = DEFAULT_ELEMENTS_PER_SEGMENT
) -> Tentacle:
    """The tentacle as a rod: ``elements_per_segment`` links per segment, consistent rule.

    Raises ProblemError for a resolution outside 2..MAX_LINKS_PER_SEGMENT, or more than
    MAX_CHAIN_LINKS links in all.
    """
    E = elements_per_segment
    if (
        not isinstance(E, int | np.integer)
        or isinstance(E, bool)
        or not 2 <= E <= MAX_LINKS_PER_SEGMENT
    ):
        raise ProblemError(
            f"elements_per_segment must be an integer in 2..{MAX_LINKS_PER_SEGMENT}, "
            f"got {E!r}",
            ("rod", "elements_per_segment"),
        )
    if tentacle.n_segments * E > MAX_CHAIN_LINKS:
        raise ProblemError(
            f"n_segments * elements_per_segment must not exceed {MAX_CHAIN_LINKS}",
            ("rod", "elements_per_segment"),
        )
    return replace(tentacle, links_per_segment=int(E), stiffness_rule=StiffnessRule.CONSISTENT)


def rod_insertion(
    tentacle: Tentacle,
    environment: Environment | SpatialEnvironment,
    magnetization: FloatArray,
    fields: FloatArray,
    obstacles: tuple[ObstacleLike, ...] | list[ObstacleLike] = (),
    *,
    elements_per_segment: int = DEFAULT_ELEMENTS_PER_SEGMENT,
    dipole_interaction: bool = False,
    options: ForwardOptions = ROD_OPTIONS,
    min_clearance: float = 0.0,
    deadline: float | None = None,
) -> Insertion:
    """The follow-the-leader insertion of the rod (forward.insert on ``rod_tentacle``).

    ``tentacle``'s own links_per_segment and stiffness_rule are replaced; its geometry and
    materials are the rod's. Shapes are position-indexed link by link (N = k E at step k);
    with a SpatialEnvironment magnetization and fields are (n, 3) and the shapes 3-D.
    """
    rod = rod_tentacle(tentacle, elements_per_segment)
    return insert(
        rod,
        environment,
        magnetization,
        fields,
        obstacles,
        options,
        min_clearance=min_clearance,
        dipole_interaction=dipole_interaction,
        deadline=deadline,
    )


def rod_simulate(
    tentacle: Tentacle,
    environment: Environment | SpatialEnvironment,
    magnetization: FloatArray,
    fields: FloatArray,
    obstacles: tuple[ObstacleLike, ...] | list[ObstacleLike] = (),
    *,
    elements_per_segment: int = DEFAULT_ELEMENTS_PER_SEGMENT,
    dipole_interaction: bool = False,
) -> tuple[Shape, ...]:
    """The rod's shapes along the insertion (see rod_insertion and forward.simulate)."""
    return rod_insertion(
        tentacle,
        environment,
        magnetization,
        fields,
        obstacles,
        elements_per_segment=elements_per_segment,
        dipole_interaction=dipole_interaction,
    ).shapes


def points_at(shape: Shape, segment_length: float, arclengths: FloatArray) -> FloatArray:
    """Positions (M, dim) [m] on a shape at arclengths (M,) [m] from the insertion point
    (dim = 2 in the plane, 3 in 3-D: the shape's own).

    The links are straight, so linear interpolation between the joints is exact. A chain's
    link centres at step k of a model with L links per segment sit at arclengths
    ``(j - 1/2) dl / L``, j = 1..k L: that is how shapes of different resolutions compare.

    Raises ProblemError for arclengths outside [0, k dl] (k = shape.step) or not finite.
    """
    s = np.asarray(arclengths, dtype=np.float64)
    pts = np.asarray(shape.points, dtype=np.float64)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    node_s = np.concatenate([[0.0], np.cumsum(seg)])
    total = shape.step * segment_length
    if abs(node_s[-1] - total) > 1e-9 * total:
        raise ProblemError(
            f"the shape is {node_s[-1]} m long, not step * segment_length = {total} m",
            ("shape",),
        )
    if (
        s.ndim != 1
        or not np.all(np.isfinite(s))
        or np.any(s < -1e-12 * total)
        or np.any(s > total * (1 + 1e-12))
    ):
        raise ProblemError(
            f"arclengths must be finite, 1-D and within [0, {total}] m", ("arclengths",)
        )
    s = np.clip(s, 0.0, node_s[-1])
    return np.stack([np.interp(s, node_s, pts[:, a]) for a in range(pts.shape[1])], -1)


@dataclass(frozen=True, slots=True)
class RodCheck:
    """A design applied to the rod, sampled at the design model's joints and link centres.

    points: per step, rod positions (kL+1, dim) [m] at arclengths j dl/L, j = 0..kL;
    metrics: Table I errors of the rod against the desired path [m];
    deviation_rms: RMS distance of rod and design-model link centres over all steps [m].
    """

    elements_per_segment: int
    shapes: tuple[Shape, ...]
    converged: tuple[bool, ...]
    points: tuple[FloatArray, ...]
    metrics: Metrics
    deviation_rms: float


def check_on_rod(
    problem: DesignProblem,
    result: DesignResult,
    elements_per_segment: int = DEFAULT_ELEMENTS_PER_SEGMENT,
    *,
    deadline: float | None = None,
) -> RodCheck:
    """Apply a design's magnetisation and fields to the rod and compare point by point.

    The rod is sampled at the design model's joints (arclength j dl/L) and link centres
    ((j - 1/2) dl/L) of every step, so it compares with the desired path (Table I) and with
    the design's own prediction, at the resolution of the chain that predicted the result's
    shapes (``result.tentacle``: after refine_on_rod it is not the problem's). Raises
    ProblemError if the rod rejects the inputs, OutOfTime past ``deadline`` (a
    ``time.perf_counter()`` value); ProblemError for a problem with a non-uniform field
    source (the rod gets the design's fields as uniform ones).
    """
    require_uniform_field(problem, "the rod check (check_on_rod)")
    own_tentacle = result.tentacle or problem.tentacle
    if own_tentacle != problem.tentacle:
        problem = at_resolution(
            problem, own_tentacle.links_per_segment, own_tentacle.stiffness_rule
        )
    t = problem.tentacle
    sim = rod_insertion(
        t,
        problem.environment,
        result.magnetization,
        result.fields,
        problem.obstacles,
        elements_per_segment=elements_per_segment,
        min_clearance=problem.min_clearance,
        deadline=deadline,
    )
    L, h, dl = t.links_per_segment, t.link_length, t.segment_length
    joints, centres, tips, desired_centres, desired_tips, gaps = [], [], [], [], [], []
    for rod_shape, own in zip(sim.shapes, result.shapes, strict=True):
        k = rod_shape.step
        at_joints = points_at(rod_shape, dl, h * np.arange(k * L + 1))
        at_centres = points_at(rod_shape, dl, h * (np.arange(k * L) + 0.5))
        desired = desired_shape_points(problem.desired, t, k)
        joints.append(at_joints)
        centres.append(at_centres)
        tips.append(at_joints[-1])
        desired_centres.append(centres_of(desired))
        desired_tips.append(desired[-1])
        gaps.append(at_centres - own.centres)
    metrics = compute_metrics_from_centres(
        centres,
        tips,
        desired_centres,
        desired_tips,
        result.metrics.residual_norm,
        t.reference_stiffness,
    )
    gap = np.concatenate(gaps)
    return RodCheck(
        elements_per_segment=elements_per_segment,
        shapes=sim.shapes,
        converged=sim.converged,
        points=tuple(joints),
        metrics=metrics,
        deviation_rms=float(np.sqrt(np.mean(np.sum(gap**2, axis=1)))),
    )


__all__ = [
    "DEFAULT_ELEMENTS_PER_SEGMENT",
    "ROD_OPTIONS",
    "RodCheck",
    "check_on_rod",
    "points_at",
    "rod_insertion",
    "rod_simulate",
    "rod_tentacle",
]
