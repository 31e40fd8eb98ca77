"""A design problem, the options of its solver, and the warnings a design carries.

The problem is in SI units (docs/model.md): the tentacle, its environment,
the desired chain (from the path), obstacles (circles and walls), the magnetisation mode and
the actuator's limits. ``DesignOptions`` are the solver's settings; ``design_warnings`` the
sentences a person can act on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Literal

import numpy as np

from . import geometry
from .errors import ProblemError
from .metrics import validity_warnings
from .model import MAX_LINKS, Environment, FloatArray, StiffnessRule, Tentacle
from .path import (
    DesiredPath,
    ObstacleLike,
    Wall,
    check_followable,
    desired_from_points,
    obstacle_clearances,
)
from .result import Shape
from .scp import SCPOptions, auto_stability_rank
from .spatial import SpatialEnvironment
from .subproblem import SOC_ROWS_MIN_SEGMENTS, Backend

if TYPE_CHECKING:  # solvers.sources loads magpylib: only a problem with a source needs it
    from .sources import Source

MagnetizationMode = Literal["optimize", "axial", "fixed"]
MAX_FIELD_LIMIT = 1.0  # [T] beyond any electromagnetic navigation system
ROD_RESOLUTION = 16  # links per segment of the rod a design is refined on (refine_on_rod)
# [B] what one design may hold at once: a third of a 24 GiB machine, so that two of the
# largest and the service's other workers still fit
MEMORY_LIMIT_BYTES = 8 * 2**30
# [-] live copies of the per-step arrays (evaluations kept, trial points, the linearisation's
# work arrays)
_MEMORY_COPIES = 4.0
# compiling a size's subproblem (cvxpy's canonicalisation, once per size and process when
# it is not in the disk cache) dominates: measured peak growth by benchmarks/memory.py on
# this machine, 475 / 1334 / 3030 MiB at 24 / 32 / 40 segments, grows as n^3.6
_COMPILE_BYTES_AT_40 = 3030 * 2**20
_COMPILE_EXPONENT = 3.6
# from subproblem.SOC_ROWS_MIN_SEGMENTS segments the stability cones are compiled in their
# lean form: measured peak growth (one compile, this machine) 100 / 395 / 1535 MiB at
# 24 / 40 / 64 segments, grows as n^2.9
_COMPILE_ROWS_BYTES_AT_64 = 1600 * 2**20
_COMPILE_ROWS_EXPONENT = 2.9
_MEMORY_BASE_BYTES = 64 * 2**20  # [B] the subproblems and the per-design constant state


@dataclass(frozen=True, slots=True, kw_only=True)
class DesignProblem:
    """A design problem in SI units.

    environment: a planar ``Environment`` (the problem of DESIGN.md §1-§7) or a
    ``spatial.SpatialEnvironment`` (3-D, §8: the desired chain's joint_angles are then the
    joint rotations phi (N, 3) and its points (N+1, 3)); dim = 2 or 3 below.
    max_field [T] bounds |B(k)|; max_field_change [T] optionally bounds |B(k+1) - B(k)|.
    fixed_magnetization (n, dim) [A m^2] body frame, used with magnetization_mode "fixed".
    path (M, dim) [m]: the polyline the desired chain was walked on, if it came from one (the
    design re-walks it at other resolutions; without it the desired chain's own joints are
    the path).
    source: what makes the field (a solvers.sources Source; DESIGN §9). None or a Uniform
    source is today's homogeneous field, exactly; a Coils source makes the design one over
    the coil currents per step (solvers/commands.py). max_pose_change (position [m], angle
    [rad]): the step-to-step bound on a permanent magnet's move (magnet sources only).
    """

    tentacle: Tentacle
    environment: Environment | SpatialEnvironment
    desired: DesiredPath
    obstacles: tuple[ObstacleLike, ...] = ()
    magnetization_mode: MagnetizationMode = "optimize"
    fixed_magnetization: FloatArray | None = None
    max_field: float = 0.02
    max_field_change: float | None = None
    compare_baseline: bool = True
    min_clearance: float = 0.0  # [m] every reached shape must keep this from every obstacle
    path: FloatArray | None = None
    source: Source | None = None
    max_pose_change: tuple[float, float] | None = None

    @property
    def dim(self) -> int:
        """2 for the planar problem, 3 for the 3-D one."""
        return 3 if isinstance(self.environment, SpatialEnvironment) else 2

    def __post_init__(self) -> None:
        n, L = self.tentacle.n_segments, self.tentacle.links_per_segment
        if not isinstance(self.environment, Environment | SpatialEnvironment):
            raise ProblemError(
                "environment must be a solvers.model.Environment (planar) or a "
                "solvers.spatial.SpatialEnvironment (3-D)", ("environment",))
        dim = self.dim
        want = (n * L,) if dim == 2 else (n * L, 3)
        if self.desired.joint_angles.shape != want:
            got = self.desired.joint_angles.shape
            raise ProblemError(
                f"desired chain has {got[0] if got else 0} links"
                f"{'' if dim == 2 else ' of 3-D joint rotations'}, shape {got}; the tentacle "
                f"needs {want}",
                ("path",),
            )
        if self.desired.points.shape != (n * L + 1, dim):
            raise ProblemError(
                f"desired chain points must be ({n * L + 1}, {dim}) in {dim}-D, got "
                f"{self.desired.points.shape}", ("path",))
        if not (math.isfinite(self.max_field) and 0 < self.max_field <= MAX_FIELD_LIMIT):
            raise ProblemError(
                f"max_field must be in (0, {MAX_FIELD_LIMIT}] T, got {self.max_field!r}",
                ("actuation", "max_field_t"),
            )
        if self.max_field_change is not None and not (
            math.isfinite(self.max_field_change) and self.max_field_change > 0
        ):
            raise ProblemError(
                "max_field_change must be positive", ("actuation", "max_field_change_t")
            )
        if not (math.isfinite(self.min_clearance) and 0.0 <= self.min_clearance <= 1.0):
            raise ProblemError(
                f"min_clearance must be in [0, 1] m, got {self.min_clearance!r}",
                ("min_clearance_m",),
            )
        _check_source(self.source, self.max_pose_change)
        check_followable(self.desired, self.tentacle, self.environment)
        check_path_clearance(self.desired, self.tentacle, self.obstacles, self.min_clearance)
        if self.magnetization_mode not in ("optimize", "axial", "fixed"):
            raise ProblemError(
                f"unknown magnetization mode {self.magnetization_mode!r}", ("magnetization", "mode")
            )
        if self.magnetization_mode == "fixed":
            m = self.fixed_magnetization
            if m is None:
                raise ProblemError(
                    "fixed magnetization needs vectors", ("magnetization", "vectors_a_m2")
                )
            m = np.asarray(m, dtype=float)
            if m.shape != (n, dim) or not np.all(np.isfinite(m)):
                what = "[mx, my] pairs" if dim == 2 else "[mx, my, mz] vectors"
                raise ProblemError(
                    f"fixed magnetization must be {n} finite {what}",
                    ("magnetization", "vectors_a_m2"),
                )
            C = self.tentacle.moment_magnitude
            norms = np.linalg.norm(m, axis=1)
            if np.any(norms > 10 * C):
                s = int(np.argmax(norms > 10 * C))
                raise ProblemError(
                    f"the moment of segment {s + 1} exceeds 10 x the segment's saturation "
                    f"moment {C:.3g} A m^2",
                    ("magnetization", "vectors_a_m2", s),
                )
            if np.any(norms < 1e-6 * C):
                s = int(np.argmax(norms < 1e-6 * C))
                raise ProblemError(
                    f"the moment of segment {s + 1} is zero: a segment without magnetisation "
                    f"cannot be steered (|mu| = C = {C:.3g} A m^2 for the given remanence)",
                    ("magnetization", "vectors_a_m2", s),
                )


def _check_source(source: object, max_pose_change: object) -> None:
    """Raise ProblemError for a source that is not a field source, or a pose-change bound
    that is not (position [m] > 0, angle [rad] > 0) on a permanent-magnet source."""
    if source is not None:
        from .sources import Coils, PermanentMagnets, Uniform

        if not isinstance(source, Uniform | Coils | PermanentMagnets):
            raise ProblemError(
                f"source must be a solvers.sources Uniform, Coils or PermanentMagnets, got "
                f"{type(source).__name__}",
                ("actuation", "source"),
            )
    if max_pose_change is None:
        return
    from .sources import PermanentMagnets

    if not isinstance(source, PermanentMagnets):
        raise ProblemError(
            "max_pose_change bounds the moves of permanent magnets; this source has none",
            ("actuation", "max_pose_change"),
        )
    try:
        position, angle = (float(v) for v in max_pose_change)  # type: ignore[attr-defined]
    except (TypeError, ValueError):
        raise ProblemError(
            "max_pose_change must be (position [m], angle [rad])", ("actuation", "max_pose_change")
        ) from None
    for name, v in (("position_m", position), ("angle_rad", angle)):
        if not (math.isfinite(v) and v > 0):
            raise ProblemError(
                f"max_pose_change.{name} must be positive and finite, got {v!r}",
                ("actuation", "max_pose_change", name),
            )


def require_uniform_field(problem: DesignProblem, what: str) -> None:
    """Raise ProblemError (at ``actuation.source``) when ``problem`` has a field source other
    than the uniform field: ``what`` applies the design's fields as uniform ones, so with
    coils or magnets it would answer another problem without saying so. A problem-like
    object without a ``source`` (duck-typed, as tests build them) is the uniform field."""
    source = getattr(problem, "source", None)
    if source is None:
        return
    from .sources import Uniform

    if not isinstance(source, Uniform):
        raise ProblemError(
            f"{what} is not available with a field source other than the uniform field (this "
            f"problem's is {type(source).__name__}): it applies the design's fields as a "
            "uniform field",
            ("actuation", "source"),
        )


def at_resolution(
    problem: DesignProblem, links_per_segment: int, rule: StiffnessRule | None = None
) -> DesignProblem:
    """The same problem on a chain of ``links_per_segment`` links per segment (and stiffness
    rule), its desired chain re-walked along the path at that resolution."""
    t = replace(
        problem.tentacle,
        links_per_segment=links_per_segment,
        stiffness_rule=rule or problem.tentacle.stiffness_rule,
    )
    if t == problem.tentacle:
        return problem
    polyline = problem.path if problem.path is not None else problem.desired.points
    if problem.desired.extension > 0.0:
        # the chain runs straight on past the path's end: that straight piece is path too
        d = problem.desired.points
        end = d[-1] if problem.path is None else problem.path[-1]
        polyline = np.vstack([polyline, end + (d[-1] - d[-2]) / np.linalg.norm(d[-1] - d[-2])
                              * problem.desired.extension * 1.000001])
    desired, t = desired_from_points(
        polyline, t, problem.environment, n_segments=problem.tentacle.n_segments
    )
    return replace(problem, tentacle=t, desired=replace(desired, notes=problem.desired.notes))


def check_path_clearance(
    desired: DesiredPath,
    tentacle: Tentacle,
    obstacles: tuple[ObstacleLike, ...],
    min_clearance: float,
) -> None:
    """Raise ProblemError if the desired chain itself comes closer than ``min_clearance`` [m]
    to an obstacle: no design can then be both on the path and clear of it."""
    if not obstacles:
        return
    geometry.check_not_enclosed(desired.points, obstacles)  # the cause, not just "in contact"
    dist = obstacle_clearances(desired.points, tentacle.radius, obstacles)
    o, j = np.unravel_index(int(np.argmin(dist)), dist.shape)
    if dist[o, j] < min_clearance:
        a, b = desired.points[j], desired.points[j + 1]
        mid = 0.5 * (a + b)
        name = type(obstacles[o]).__name__
        kind = "wall" if isinstance(obstacles[o], Wall) else (
            "circle" if name == "Obstacle" else name.lower())
        at = ", ".join(f"{v:.4g}" for v in mid)
        raise ProblemError(
            f"the desired path comes within {dist[o, j] * 1e3:.3f} mm of obstacle {o} ({kind}) "
            f"near ({at}) m (link {j + 1}), closer than the required "
            f"min_clearance_m = {min_clearance * 1e3:.3f} mm (the tentacle radius "
            f"{tentacle.radius * 1e3:.3g} mm included): move the path or the obstacle",
            ("obstacles", int(o)),
        )


@dataclass(frozen=True, slots=True, kw_only=True)
class DesignOptions:
    """Settings of ``design`` (counts [-], times [s]).

    starts: initial points of the torque phase (start 0 is the axial magnetisation, the
        others random directions from ``seed``);
    max_iterations: SCP iterations per start and phase (exactly; nothing caps it further);
    time_limit_s: wall-clock budget of the whole design;
    stability_margin: required margin of every desired and reached shape (chain.py);
    stability_rank: size of the per-step stability LMI (None: automatic);
    reached_shape_phase: optimise the shapes actually reached after the torque phase;
    reached_shape_starts: how many of the best torque-phase results get that phase; None:
        automatic (design.FULL_SPACE_REACHED_STARTS where that phase runs in the full space,
        design.NESTED_REACHED_STARTS where it is nested);
    cascade: on a chain of several links per segment, run the torque phase's starts on one
        link per segment (same stiffness rule) and move the candidates to the problem's own
        resolution for judging and the reached-shape phase (a warm start of the fine model);
    refine_on_rod: finish with a reached-shape phase on the rod (ROD_RESOLUTION links per
        segment, consistent rule) and report the rod's shapes;
    full_space: the reached-shape phase iterates on (design, every step's equilibrium) and
        inserts only to check the branch (solvers/fullspace.py); False: every accepted step
        is an inserted one (the nested method); None: the full space up to
        design.FULL_SPACE_MAX_LINKS links, nested beyond (where it was measured better).
    certificate: also solve the semidefinite relaxation of the paper's objective for a lower
        bound on any design's torque residual (certificate.py); None: automatic (small n).
    """

    starts: int = 4
    seed: int = 0
    max_iterations: int = 60
    time_limit_s: float = 20.0
    backend: Backend = Backend.CLARABEL
    stability_margin: float = 0.05
    stability_rank: int | None = None
    reached_shape_phase: bool = True
    reached_shape_starts: int | None = None
    cascade: bool = False
    refine_on_rod: bool = False
    full_space: bool | None = None
    certificate: bool | None = None

    def __post_init__(self) -> None:
        if not 1 <= self.starts <= 64:
            raise ProblemError("starts must be in 1..64", ("solver", "starts"))
        if self.max_iterations < 1:
            raise ProblemError("max_iterations must be positive", ("solver", "max_iterations"))
        if not (math.isfinite(self.time_limit_s) and self.time_limit_s > 0):
            raise ProblemError("time_limit_s must be positive", ("solver", "time_limit_s"))
        if not (math.isfinite(self.stability_margin) and 0.0 <= self.stability_margin < 1.0):
            raise ProblemError(
                "stability_margin must be in [0, 1)", ("solver", "stability_margin")
            )

    def resolved(self, n_links: int) -> DesignOptions:
        """These options with the automatic choices made for a chain of n_links links."""
        if self.stability_rank is not None:
            return self
        return replace(self, stability_rank=auto_stability_rank(n_links))

    def scp_options(self) -> SCPOptions:
        return SCPOptions(
            max_iterations=self.max_iterations,
            stability_margin=self.stability_margin,
            stability_rank=self.stability_rank or 4,
            backend=Backend(self.backend),
        )


def _chain_bytes(n: int, links_per_segment: int, dim: int = 2) -> float:
    """[B] the per-step arrays of one evaluation of the reached-shape model on a chain of n
    segments of ``links_per_segment`` links: the residual's Jacobian (dim rows per link
    centre of every step, 2 dim n columns), the shape sensitivities (one row per joint
    coordinate of every step: 1 in the plane, 3 in 3-D) and the dense Hessians of every
    step. The planar expression is the one measured (benchmarks/memory.py)."""
    L = links_per_segment
    joints = L * n * (n + 1) / 2  # joints of all steps together
    if dim == 2:
        hessians = sum((k * L) ** 2 for k in range(1, n + 1))
        return 8.0 * (3.0 * joints * 4 * n + hessians)
    hessians = sum((3 * k * L) ** 2 for k in range(1, n + 1))
    return 8.0 * (3.0 * 3 * joints * 6 * n + hessians)


def estimate_memory(problem: DesignProblem, options: DesignOptions) -> float:
    """[B] an estimate of the peak memory of ``design(problem, options)``, for refusing a
    request before it is solved (benchmarks/memory.py compares it with measured peaks).

    Two parts: compiling the convex subproblem of n segments (as if it were not cached: a
    fresh worker must), measured to grow as n^3.6, and the reached-shape phase's per-step
    arrays, L n^3 (Jacobian and sensitivities) and L^2 n^3 (Hessians); refine_on_rod adds
    the latter at ROD_RESOLUTION. A conservative estimate: 40 segments measured 3.0 GiB.
    """
    n, L = problem.tentacle.n_segments, problem.tentacle.links_per_segment
    chain = _chain_bytes(n, L, problem.dim)
    if options.refine_on_rod:
        chain = max(chain, _chain_bytes(n, ROD_RESOLUTION, problem.dim))
    compile_ = _COMPILE_BYTES_AT_40 * (n / 40.0) ** _COMPILE_EXPONENT
    lean = (options.stability_rank or auto_stability_rank(problem.tentacle.n_links)) <= 2
    if n >= SOC_ROWS_MIN_SEGMENTS and problem.dim == 2 and lean:
        # (larger stability blocks are PSD cones, compiled in the old form)
        compile_ = _COMPILE_ROWS_BYTES_AT_64 * (n / 64.0) ** _COMPILE_ROWS_EXPONENT
    return _MEMORY_BASE_BYTES + compile_ + _MEMORY_COPIES * chain


def check_size(problem: DesignProblem, options: DesignOptions) -> None:
    """Raise ProblemError for a design larger than the design model allows (MAX_LINKS) or
    than a worker's memory bound (MEMORY_LIMIT_BYTES), naming the size and the bound."""
    t = problem.tentacle
    if t.n_links > MAX_LINKS:
        raise ProblemError(
            f"the design model has {t.n_segments} x {t.links_per_segment} = {t.n_links} "
            f"links; at most {MAX_LINKS} can be designed on",
            ("tentacle", "links_per_segment"),
        )
    need = estimate_memory(problem, options)
    if need > MEMORY_LIMIT_BYTES:
        rod = " with refine_on_rod" if options.refine_on_rod else ""
        raise ProblemError(
            f"a design of {t.n_segments} segments at {t.links_per_segment} links per "
            f"segment{rod} would need about {need / 2**30:.1f} GiB, more than the "
            f"{MEMORY_LIMIT_BYTES / 2**30:.0f} GiB a design may use: fewer segments or "
            "links per segment",
            ("tentacle", "n_segments"),
        )


def design_warnings(
    problem: DesignProblem,
    shapes: tuple[Shape, ...],
    *,
    stability_margin: float,
) -> list[str]:
    """Warnings a person can act on: validity of the rigid-link model, the reached shapes.

    Each names the step and what to do. A shape that is stable but below the design's
    stability margin is named too: the design could not keep the margin there, and a
    small disturbance (or a model error) may make the tentacle jump.
    """
    # the path itself, at any resolution: turning back, bending past the model's validity
    out = check_followable(problem.desired, problem.tentacle, problem.environment)
    if problem.tentacle.links_per_segment == 1 and shapes:
        # the paper saw the one-link-per-segment model break down beyond 15 degrees
        out += validity_warnings("predicted final shape", shapes[-1].joint_angles)
    out += shape_warnings(shapes)
    thin = [
        s
        for s in shapes
        if s.stable and math.isfinite(s.stability_margin) and s.stability_margin < stability_margin
    ]
    if thin:
        worst = min(thin, key=lambda s: s.stability_margin)
        steps = ", ".join(str(s.step) for s in thin[:6])
        out.append(
            f"step(s) {steps}: stable, but only just: against its softest deflection the "
            f"tentacle keeps {100 * worst.stability_margin:.1f} % of its unloaded stiffness at "
            f"step {worst.step} (the design aims for {100 * stability_margin:g} %); a "
            "disturbance there may make it jump: a stiffer tentacle or a gentler path would "
            "hold it more firmly"
        )
    return out


def shape_warnings(shapes: tuple[Shape, ...]) -> list[str]:
    """One sentence per step that snaps through, is unstable, touches or did not converge."""
    out = []
    for s in shapes:
        if s.snap_through:
            out.append(f"step {s.step}: the tentacle snaps through on its way to this shape")
        if not s.stable:
            out.append(f"step {s.step}: the predicted shape is not stable (a small "
                       "disturbance would make the tentacle spring to another shape)")
        if s.contacts:
            obs = sorted({c.obstacle for c in s.contacts})
            out.append(
                f"step {s.step}: the tentacle comes within the required clearance of "
                f"{', '.join(f'obstacles[{i}]' for i in obs)} (clearance "
                f"{s.min_clearance * 1e3:.3f} mm)"
            )
        if not s.converged:
            out.append(
                f"step {s.step}: the predicted shape is approximate (its torques balance only "
                f"to {s.residual_norm:.2e} N m)"
            )
    return out


__all__ = [
    "MAX_FIELD_LIMIT",
    "MEMORY_LIMIT_BYTES",
    "ROD_RESOLUTION",
    "DesignOptions",
    "DesignProblem",
    "MagnetizationMode",
    "at_resolution",
    "check_path_clearance",
    "check_size",
    "design_warnings",
    "estimate_memory",
    "require_uniform_field",
    "shape_warnings",
]
