"""Response bodies: the design result (docs/wire-format.md), simulations, listings, health.

SI units; every number is finite, and a quantity without a finite value is ``null``.
Segment 1 is the tip; shapes are position-indexed from the insertion point (joint 1 at the
introducer), one per insertion step k = 1..n.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Literal

from pydantic import Field

from ._base import ResponseModel
from .actuators import DescribedSource

Vector = tuple[float, float] | tuple[float, float, float]
"""A planar vector (2 components) or, in a 3-D design (DESIGN.md §8), a spatial one (3)."""
Vector3 = tuple[float, float, float]
Quaternion = tuple[float, float, float, float]


def _absent(value: object) -> bool:
    """Optional fields of the 3-D and actuator extensions are left out when null, so a planar
    response with a uniform field is byte for byte what it was before they existed."""
    return value is None

DesignStatus = Literal[
    "converged", "max_iterations", "time_limit", "subproblem_inaccurate", "subproblem_failed"
]
"""How a design run ended; mirrors ``solvers.DesignStatus`` (a contract test checks it)."""


class SegmentMagnetization(ResponseModel):
    """The magnetisation of one segment, what a fabricator needs."""

    segment: int = Field(description="Segment s, 1 = tip")
    vector_a_m2: Vector = Field(description="mu_s in the segment's body frame [A m^2]")
    angle_rad: float = Field(
        description="Angle of mu_s from the segment's distal axis [rad] (0 = towards the tip)"
    )


class StepField(ResponseModel):
    """The homogeneous field applied at one insertion step."""

    step: int = Field(description="Insertion step k, 1-based")
    vector_t: Vector = Field(description="B(k) in the world frame [T]")


class Contact(ResponseModel):
    """A link closer to an obstacle than the tentacle radius."""

    obstacle: int = Field(description="Index into the request's obstacles, 0-based")
    link: int = Field(description="Link position from the insertion point, 1-based")
    clearance_m: float = Field(description="Surface-to-surface distance [m] (< 0: overlap)")


class PredictedShape(ResponseModel):
    """The equilibrium the tentacle actually reaches at one insertion step."""

    step: int = Field(description="Insertion step k, 1-based")
    joint_angles_rad: list[float] = Field(
        description="Relative joint angles [rad], position-indexed from the insertion point; "
        "in 3-D the component of each joint rotation about the body z axis (the in-plane "
        "angle of a shape in z = 0; the whole rotation is joint_rotations_rad)"
    )
    points_m: list[Vector] = Field(
        description="Joint positions [m] from the insertion point to the tip (every link end)"
    )
    stable: bool = Field(description="Hessian of the energy positive definite")
    min_hessian_eigenvalue: float | None = Field(
        description="Smallest Hessian eigenvalue [N m/rad]: the stability margin"
    )
    snap_through: bool = Field(
        description="The tracked equilibrium lost stability on the way to this step"
    )
    min_clearance_m: float | None = Field(
        default=None,
        description="Smallest clearance to any obstacle [m]; null without obstacles",
    )
    contacts: list[Contact] = Field(default_factory=list)
    residual_norm_n_m: float | None = Field(
        default=None, description="|grad U| at the returned shape [N m] (solver accuracy)"
    )
    frames: list[Quaternion] | None = Field(
        default=None,
        exclude_if=_absent,
        description="3-D only: each link's orientation R_j as a unit quaternion [w, x, y, z] "
        "(body to world), position-indexed, so twist is visible",
    )
    joint_rotations_rad: list[Vector3] | None = Field(
        default=None,
        exclude_if=_absent,
        description="3-D only: joint rotation vectors phi_j [rad] in the body frame of link "
        "j-1 (R_j = R_{j-1} exp([phi_j]x)), position-indexed; the component along e_ins is "
        "torsion, the other two bending",
    )
    field_at_links_t: list[Vector] | None = Field(
        default=None,
        exclude_if=_absent,
        description="With a non-uniform actuation.source: B(c_j) [T] at every link centre, "
        "world frame, position order (j = 1 at the introducer)",
    )


class DesiredShape(ResponseModel):
    """The desired rigid-link chain at the final step (earlier steps are its prefixes)."""

    joint_angles_rad: list[float] = Field(
        description="q^d_1..q^d_N [rad]; in 3-D the component of each joint rotation about "
        "the body z axis (the in-plane angle of a path in z = 0)"
    )
    points_m: list[Vector] = Field(description="Desired joint positions [m]")
    joint_rotations_rad: list[Vector3] | None = Field(
        default=None,
        exclude_if=_absent,
        description="3-D only: the desired chain's joint rotation vectors [rad] "
        "(minimal-twist frames along the chords; the twist is free, errors are on positions)",
    )


class CoilCommand(ResponseModel):
    """The coil currents of one insertion step."""

    step: int = Field(description="Insertion step k, 1-based")
    currents_a: list[float] = Field(description="I_c per coil [A], in the request's order")


class MagnetPose(ResponseModel):
    """One permanent magnet's pose: centre and orientation (its axis is local +z)."""

    position_m: Vector3 = Field(description="Centre of the magnet [m], world frame")
    orientation: Quaternion = Field(description="Unit quaternion [w, x, y, z], body to world")


class MagnetCommand(ResponseModel):
    """The magnet poses of one insertion step."""

    step: int = Field(description="Insertion step k, 1-based")
    magnets: list[MagnetPose] = Field(description="One pose per magnet, in the request's order")


ActuationCommand = CoilCommand | MagnetCommand


class ShapeMetrics(ResponseModel):
    """The paper's Table I errors, predicted vs desired, x-only and 2-D [m]
    (docs/metrics.md). In 3-D the distances are 3-D and the x-only metrics are null."""

    tip_rms_x_m: float | None = Field(description="RMS over steps of the tip's x error [m]")
    shape_rms_x_m: float | None = Field(description="RMS over steps and link centres, x [m]")
    final_tip_x_m: float | None = Field(description="|x error| of the tip at the last step [m]")
    tip_rms_m: float | None = Field(
        description="As tip_rms_x_m with 2-D distances (3-D in a 3-D design) [m]"
    )
    shape_rms_m: float | None = Field(
        description="As shape_rms_x_m with 2-D distances (3-D in a 3-D design) [m]"
    )
    final_tip_m: float | None = Field(
        description="As final_tip_x_m with 2-D distance (3-D in a 3-D design) [m]"
    )
    residual_norm_n_m: float | None = Field(
        description="||lambda|| of the paper's objective at the desired shapes [N m]"
    )
    residual_relative: float | None = Field(
        default=None, description="residual_norm_n_m / reference joint stiffness [-]"
    )


class Baseline(ResponseModel):
    """The tip-driven catheter (axial magnetisation, fields optimised) on the same path."""

    magnetization: list[SegmentMagnetization] = Field(default_factory=list)
    fields: list[StepField]
    shapes: list[PredictedShape]
    metrics: ShapeMetrics
    assessment: Assessment | None = None
    shape_error_reduction: float | None = Field(
        description="1 - shape_rms_x_m / baseline shape_rms_x_m [-] (3-D: 1 - shape_rms_m / "
        "baseline shape_rms_m); null if undefined"
    )
    actuation_commands: list[ActuationCommand] | None = Field(
        default=None, exclude_if=_absent, description="With a coil or magnet source"
    )


class Assessment(ResponseModel):
    """What the design is worth, judged on its reached shapes (``status`` only says how the
    solver ended)."""

    admissible: bool = Field(
        description="Stable at every step, no snap-through, contact free and within the "
        "field limit"
    )
    follows_path: bool = Field(
        description="Full-shape RMS error (2-D; 3-D in a 3-D design) <= 0.1 mm"
    )
    stable: bool = Field(description="Every reached shape is a stable equilibrium")
    snap_free: bool = Field(default=True, description="No step snaps through")
    contact_free: bool = Field(
        description="Every reached shape keeps min_clearance_m from every obstacle"
    )
    within_field_limit: bool = Field(description="|B(k)| <= max_field_t at every step")
    min_clearance_m: float | None = Field(
        description="Least clearance to any obstacle over all steps [m]; null without obstacles"
    )
    summary: str = Field(description="One sentence a person can act on")


class IterationEntry(ResponseModel):
    """One SCP iteration (merit and decreases are in the solver's scaled units [-])."""

    start: int
    phase: str
    iteration: int
    merit: float | None
    predicted_decrease: float | None
    actual_decrease: float | None
    trust_radius: float | None
    accepted: bool
    subproblem_status: str
    time_s: float | None = Field(description="Time since the run began [s]")


StepFaultCause = Literal["not_converged", "unstable", "snap_through", "contact"]


class CandidateFault(ResponseModel):
    """One faulty insertion step of a candidate and why it counts as one."""

    step: int = Field(description="Insertion step k, 1-based")
    causes: list[StepFaultCause] = Field(
        description="not_converged: the equilibrium was not solved to tolerance; unstable: "
        "not a stable equilibrium; snap_through: the tentacle jumps on its way to this "
        "shape; contact: closer to an obstacle than min_clearance_m"
    )
    detail: str = Field(description="The same in words, with the obstacle and the depth")


class CandidateSummary(ResponseModel):
    """One candidate design that the selection compared (one per start, plus baselines).

    Candidates are listed in selection order: fewest faulty steps first, then least
    full-shape RMS error (2-D); the first is the one returned.
    """

    label: str
    score: float | None = Field(
        description="The error part of the selection key: full-shape RMS error (2-D) [m]; "
        "candidates rank by faulty_steps first, then by score"
    )
    shape_rms_x_m: float | None = None
    status: str | None = Field(
        default=None, description="How the run that produced this candidate ended, if known"
    )
    faulty_steps: int | None = Field(
        default=None,
        description="Steps that are unstable, snap through, touch or did not converge [-]: "
        "the first part of the selection key (0: admissible shapes)",
    )
    faults: list[CandidateFault] = Field(
        default_factory=list, description="Each faulty step and why"
    )
    admissible: bool | None = Field(default=None, description="The candidate's assessment")
    shape_rms_m: float | None = Field(default=None, description="Full-shape RMS error (2-D) [m]")


class EffectiveSolver(ResponseModel):
    """The solver settings actually used, after the server's caps."""

    starts: int
    seed: int
    max_iterations: int
    time_limit_s: float
    backend: str
    refine_on_rod: bool = False


class Certificate(ResponseModel):
    """What a convex (semidefinite) relaxation of the paper's objective proves about this
    path: a lower bound on the torque residual ||lambda|| (the torques of every step at the
    desired shapes) that *any* design within the actuation limits can reach."""

    lower_bound_n_m: float = Field(
        description="No design (|mu_s| = C, |B(k)| <= max_field_t, the field-change bound) "
        "has a smaller torque residual on this path [N m]"
    )
    verdict: Literal["impossible", "possible", "unknown"] = Field(
        description="'impossible': the bound exceeds tolerance_n_m, so no design reproduces "
        "the desired shapes exactly as equilibria; 'possible': a design extracted from the "
        "relaxation meets every constraint with a residual within tolerance_n_m; "
        "'unknown': neither is proven"
    )
    design_residual_n_m: float | None = Field(
        description="Torque residual of the design extracted from the relaxation [N m]"
    )
    tolerance_n_m: float = Field(
        description="What counts as zero residual: 1e-6 of the path's torque scale [N m]"
    )
    solver_status: str = Field(description="Status of the relaxation's solve (cvxpy)")
    solve_time_s: float = Field(description="Time of the relaxation (build and solve) [s]")


class Diagnostics(ResponseModel):
    """How the solve went."""

    iterations: int = Field(description="SCP iterations over all starts [-]")
    solve_time_s: float | None = Field(description="Wall-clock time of the design [s]")
    starts: int = Field(description="Number of starts run [-]")
    history: list[IterationEntry] | None = Field(
        default=None,
        description="The per-iteration log, only when asked for (solver.history, or "
        "?include=history); absent otherwise",
    )
    selected: str = Field(default="", description="Label of the winning candidate")
    optimized_on: str = Field(default="rigid_link", description="Model the design optimised")
    predicted_by: str = Field(
        default="rigid_link", description="Model that predicted shapes and metrics"
    )
    candidates: list[CandidateSummary] = Field(default_factory=list)
    solver: EffectiveSolver | None = None
    certificate: Certificate | None = Field(
        default=None,
        description="The relaxation's lower bound on the torque residual (solver.certificate); "
        "absent when it was not run",
    )


class RodStep(ResponseModel):
    """The continuum rod's equilibrium at one insertion step, for the same inputs."""

    step: int
    points_m: list[Vector] = Field(
        description="Rod positions [m] at the arclengths of the rigid-link joints (comparable "
        "point by point with the predicted shape)"
    )
    stable: bool
    snap_through: bool
    converged: bool = Field(description="The rod solver met its tolerance at this step")
    min_clearance_m: float | None = Field(
        default=None, description="Smallest clearance to any obstacle [m]; null without"
    )


class RodValidation(ResponseModel):
    """``validate: true``: the design's magnetisation and fields applied to a Kirchhoff-rod
    (elastica) model of the same tentacle, the reference the rigid-link model is judged by."""

    model: Literal["rod"] = "rod"
    elements_per_segment: int = Field(description="Rod elements per segment [-]")
    steps: list[RodStep]
    metrics: ShapeMetrics = Field(description="Rod shapes vs the desired path (Table I)")
    deviation_rms_m: float | None = Field(
        description="RMS distance between rod and rigid-link link centres over all steps [m]"
    )


class ErrorSpread(ResponseModel):
    """Distribution of an error over the sampled tentacles [m]."""

    mean: float | None
    p95: float | None = Field(description="95th percentile (linear interpolation) [m]")
    max: float | None


class RobustnessFailure(ResponseModel):
    """The share of sampled tentacles whose shape at ``step`` is not admissible for ``cause``."""

    step: int = Field(description="Insertion step k, 1-based")
    cause: Literal["unstable", "snap_through", "contact", "field_limit"] = Field(
        description="unstable: not a stable equilibrium; snap_through: jumps on the way; "
        "contact: closer than min_clearance_m to an obstacle; field_limit: the commanded "
        "field exceeds max_field_t (then in every sample)"
    )
    fraction: float = Field(description="Share of the samples [-]")


class ToleranceSensitivity(ResponseModel):
    """First-order effect of one tolerance on the reached shapes (docs/robustness.md)."""

    shape_rms_m: float | None = Field(
        description="RMS deviation of all link centres at all steps that this tolerance alone "
        "causes at its requested value, to first order [m]"
    )
    shape_rms_m_per_unit: float | None = Field(
        description="The same per unit of the tolerance [m per 1, or m per rad for the angle]: "
        "defined at a zero tolerance too"
    )
    share: float | None = Field(
        description="Share of the total first-order variance [-]; null if there is none"
    )
    parts_m_per_unit: list[float | None] = Field(
        description="shape_rms_m_per_unit of each segment's parameter alone (segment 1 = tip "
        "first), of each step's for field_rel, one entry for young_modulus_rel"
    )


class RobustnessSensitivity(ResponseModel):
    """Which tolerance drives the spread: linearised at the nominal reached shapes."""

    method: Literal["first_order"] = Field(
        default="first_order",
        description="Implicit derivatives of the nominal equilibria; uniform draws of "
        "variance t^2/3",
    )
    remanence_rel: ToleranceSensitivity
    young_modulus_rel: ToleranceSensitivity
    magnetization_angle_rad: ToleranceSensitivity
    field_rel: ToleranceSensitivity
    shape_rms_m: float | None = Field(
        description="All tolerances together, to first order [m]"
    )


class RobustnessTolerances(ResponseModel):
    """The tolerances the report sampled (the request's)."""

    remanence_rel: float
    young_modulus_rel: float
    magnetization_angle_rad: float
    field_rel: float
    samples: int
    seed: int


class RobustnessReport(ResponseModel):
    """How the returned design's reached shapes spread over tentacles sampled within the
    tolerances, each sample a full insertion judged as the design's assessment is."""

    samples: int = Field(description="Sampled tentacles inserted [-]")
    admissible_fraction: float = Field(description="Share of the samples admissible [-]")
    admissible_fraction_interval: tuple[float, float] = Field(
        description="95 % Wilson interval of admissible_fraction (its sampling error) [-]"
    )
    shape_rms_m: ErrorSpread = Field(
        description="Full-shape RMS error (2-D, all steps and link centres) over the samples"
    )
    final_tip_m: ErrorSpread = Field(description="Final tip error (2-D) over the samples")
    failures: list[RobustnessFailure] = Field(
        default_factory=list, description="Per step and cause, ordered by step"
    )
    sensitivity: RobustnessSensitivity | None = Field(
        default=None, description="null where a nominal shape is not a stable equilibrium"
    )
    reference: Literal["desired", "nominal"] = Field(
        description="What the errors are measured against: the desired shapes, or (a "
        "simulation without a path) the nominal reached shapes"
    )
    nominal_admissible: bool = Field(description="The nominal tentacle, judged alike")
    nominal_shape_rms_m: float | None = Field(description="The nominal tentacle's error [m]")
    tolerances: RobustnessTolerances
    warnings: list[str] = Field(default_factory=list)
    time_s: float | None = Field(default=None, description="Wall-clock time of the report [s]")


class Provenance(ResponseModel):
    """What made a design, so that it can be reproduced (DESIGN.md §11)."""

    version: str = Field(description="Version of the design tool that made it")
    solvers: dict[str, str] = Field(
        description="Versions of the numerical libraries that made it, by distribution name"
    )
    settings: dict[str, str | int | float | bool | None] = Field(
        description="The effective settings of the solve (the request's solver options "
        "after the server's caps, and the model resolution)"
    )


class DesignResponse(ResponseModel):
    """``201`` from ``POST /v1/designs`` and ``200`` from ``GET /v1/designs/{id}``.

    A run that did not converge is still a result: ``status`` says how it ended.
    """

    id: str = Field(description="Design id (time-sortable hex)")
    created_at: datetime = Field(description="When the design was stored (UTC)")
    status: DesignStatus
    message: str = Field(description="One sentence for humans; never parse it")
    magnetization: list[SegmentMagnetization]
    fields: list[StepField]
    shapes: list[PredictedShape] = Field(description="Predicted equilibria, one per step")
    desired: DesiredShape
    metrics: ShapeMetrics
    actuation_commands: list[ActuationCommand] | None = Field(
        default=None,
        exclude_if=_absent,
        description="With a coil or magnet actuation.source: what to command at every step "
        "(currents, or magnet poses); fields[].vector_t is then the field at the tip link's "
        "centre",
    )
    assessment: Assessment | None = Field(
        default=None, description="What the design is worth (admissible, follows the path)"
    )
    baseline: Baseline | None = None
    warnings: list[str] = Field(default_factory=list)
    diagnostics: Diagnostics
    validation: RodValidation | None = Field(
        default=None, description="With validate: true, the rod model's verdict"
    )
    request_sha256: str = Field(
        default="", description="sha256 of the request's canonical JSON (the cache key)"
    )
    robustness: RobustnessReport | None = Field(
        default=None, description="With robustness in the request: the spread over sampled "
        "tentacles (docs/robustness.md)"
    )
    provenance: Provenance | None = Field(
        default=None,
        description="Tool and solver versions and the effective settings (null only for "
        "designs stored before provenance was recorded)",
    )


class DesignSummary(ResponseModel):
    """One entry of the design listing; the full result is at ``href``."""

    id: str
    created_at: datetime
    status: DesignStatus
    n_segments: int
    shape_rms_x_m: float | None = None
    href: str = Field(description="Path of the full result")


class DesignList(ResponseModel):
    """``GET /v1/designs``: newest first; pass ``next_cursor`` as ``cursor`` for more."""

    items: list[DesignSummary]
    next_cursor: str | None = Field(description="Opaque cursor of the next page; null at the end")


class SimulationResponse(ResponseModel):
    """``POST /v1/simulations``: the predicted insertion for given inputs."""

    magnetization: list[SegmentMagnetization]
    fields: list[StepField]
    shapes: list[PredictedShape]
    desired: DesiredShape | None = Field(default=None, description="With a path only")
    metrics: ShapeMetrics | None = Field(default=None, description="With a path only")
    warnings: list[str] = Field(default_factory=list)
    robustness: RobustnessReport | None = Field(
        default=None, description="With robustness in the request: the spread over sampled "
        "tentacles (docs/robustness.md)"
    )


class ScenarioSummary(ResponseModel):
    """A built-in scenario; ``GET href`` returns it as a ready ``DesignRequest``."""

    name: str
    title: str = ""
    description: str = ""
    n_segments: int | None = None
    n_obstacles: int = 0
    href: str


class ActuatorSummary(ResponseModel):
    """A built-in actuator (``GET /v1/actuators``): put its ``source`` in a request's
    ``actuation.source``."""

    name: str
    description: str = Field(description="What it is and how it is built (geometry, units)")
    source: DescribedSource = Field(description="The actuator as an actuation.source")


class Health(ResponseModel):
    """``GET /healthz``: the process is alive."""

    status: Literal["ok"] = "ok"


class Readiness(ResponseModel):
    """``GET /readyz``: the store answers and the worker pool takes work, warmed up."""

    status: Literal["ready", "not_ready"]
    store: Literal["ok", "unavailable"]
    workers: int = Field(description="Size of the process pool [-]")
    busy: int = Field(description="Solves running [-]")
    queued: int = Field(description="Solves waiting for a worker [-]")
    capacity: int = Field(description="Solves that may run or wait at once [-]")
    warm_workers: int | None = Field(
        default=None,
        description="Workers whose numerical kernels and common subproblems are compiled [-] "
        "(ready needs one: a design then pays no compilation); null where the executor "
        "does not report it (a Dask cluster)",
    )


class FieldError(ResponseModel):
    """One offending input: where it is and what is wrong with it."""

    loc: list[str | int] = Field(
        description="Path to the value, e.g. ['body', 'path', 'points_m', 3]"
    )
    msg: str
    type: str = Field(description="Machine-readable error kind, e.g. 'greater_than'")


class Problem(ResponseModel):
    """RFC 9457 problem document, the body of every non-2xx response
    (``application/problem+json``)."""

    type: str = Field(default="about:blank", description="URI identifying the problem kind")
    title: str = Field(description="Short summary of the problem kind")
    status: int = Field(description="HTTP status code")
    detail: str | None = Field(default=None, description="This occurrence, for humans")
    instance: str | None = Field(default=None, description="Path of the request")
    errors: Annotated[
        list[FieldError] | None, Field(description="Validation errors, one per offending field")
    ] = None
