"""Result types of the numerical core (SI units throughout)."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray

from .model import Tentacle

FloatArray = NDArray[np.float64]


class DesignStatus(StrEnum):
    """How a design run ended. Values go over the wire: never rename them."""

    CONVERGED = "converged"
    MAX_ITERATIONS = "max_iterations"
    TIME_LIMIT = "time_limit"
    SUBPROBLEM_INACCURATE = "subproblem_inaccurate"
    SUBPROBLEM_FAILED = "subproblem_failed"


_MESSAGES = {
    DesignStatus.CONVERGED: "Design complete",
    DesignStatus.MAX_ITERATIONS: "Design stopped at its iteration limit (solver.max_iterations) "
    "before it settled; the best design found is returned",
    DesignStatus.TIME_LIMIT: "Design stopped at its time limit (solver.time_limit_s); the best "
    "design found so far is returned",
    DesignStatus.SUBPROBLEM_INACCURATE: "Design complete, but its last refinement was computed "
    "only approximately",
    DesignStatus.SUBPROBLEM_FAILED: "Design stopped: a refinement of the magnetisation and "
    "fields could not be computed; the best design found is returned",
}


def status_message(status: DesignStatus, detail: str = "") -> str:
    base = _MESSAGES[status]
    return f"{base}: {detail}." if detail else f"{base}."


@dataclass(frozen=True, slots=True, kw_only=True)
class Contact:
    """A link closer to an obstacle than the tentacle radius (capsule overlap).

    link is the 1-based link position from the insertion point; clearance [m] is the
    surface-to-surface distance (negative = penetration).
    """

    obstacle: int  # 0-based index into the problem's obstacles
    link: int
    clearance: float


@dataclass(frozen=True, slots=True, kw_only=True)
class Shape:
    """An equilibrium of the chain at one insertion step.

    joint_angles (N,) [rad] position-indexed; points (N+1, 2) [m] joint positions from the
    insertion point to the tip. stable: Hessian positive definite (stability_margin [-] > 0);
    min_hessian_eigenvalue [N m/rad]; snap_through: the tracked equilibrium lost stability on
    the way to this step and the chain jumped. min_clearance [m] to any obstacle (inf
    without obstacles). In 3-D points are (N+1, 3), joint_angles the joint rotation vectors
    phi (N, 3) [rad] (body frame of the proximal link; the e_ins component is torsion) and
    frames (N, 4) the links' unit quaternions (w, x, y, z), body to world; frames is None in
    the plane. field_at_links (N, dim) [T]: the field at each link's centre, set when a
    non-uniform field source is used (None for a uniform field).
    """

    step: int
    joint_angles: FloatArray
    points: FloatArray
    stable: bool
    min_hessian_eigenvalue: float
    snap_through: bool
    min_clearance: float = float("inf")
    contacts: tuple[Contact, ...] = ()
    residual_norm: float = 0.0  # [N m] |grad U| at the returned shape (solver accuracy)
    # [-] least Rayleigh quotient v^T H v / v^T K v: 1 unloaded, 0 neutral, resolution-free
    stability_margin: float = float("nan")
    converged: bool = True  # the equilibrium solve met its tolerance
    frames: FloatArray | None = None  # (N, 4) unit quaternions (w, x, y, z), 3-D only
    field_at_links: FloatArray | None = None  # (N, dim) [T], with a non-uniform source

    @property
    def centres(self) -> FloatArray:
        return 0.5 * (self.points[:-1] + self.points[1:])


@dataclass(frozen=True, slots=True, kw_only=True)
class Metrics:
    """The paper's Table I errors (docs/metrics.md) [m], x-only and 2-D (3-D distances in
    3-D, where the x-only forms are None), and the residual.

    residual_norm [N m] is ||lambda|| of the paper objective at the desired shapes;
    residual_relative [-] is that divided by the reference joint stiffness k.
    """

    tip_rms_x: float | None
    shape_rms_x: float | None
    final_tip_x: float | None
    tip_rms: float
    shape_rms: float
    final_tip: float
    residual_norm: float
    residual_relative: float


@dataclass(frozen=True, slots=True, kw_only=True)
class Assessment:
    """What a design is worth (``solvers.assessment.assess``), independent of the solver's status.

    admissible: stable at every step, no snap-through, contact free (every shape at least
    the required clearance from every obstacle) and within the field limit. follows_path:
    full-shape RMS (2-D) <= 0.1 mm. min_clearance [m]: the least clearance over all steps
    (inf without obstacles). summary: one sentence a person can act on.
    """

    admissible: bool
    follows_path: bool
    stable: bool
    snap_free: bool
    contact_free: bool
    within_field_limit: bool
    min_clearance: float
    summary: str


@dataclass(frozen=True, slots=True, kw_only=True)
class IterationRecord:
    """One SCP iteration (scaled units [-]).

    start: the index of the start the run belongs to (0 for the tip-driven baseline, s + 1
    for start s), in every phase; phase: "torque", "reached_shape" (with a "/endgame" suffix
    for the Gauss-Newton end-game); merit before the iteration, predicted and actual
    decrease; trust_radius after the iteration's update; step_length: 1 for an SCP step, the
    line-search factor of an end-game step; time_s since the design began.
    """

    start: int
    phase: str
    iteration: int
    merit: float
    predicted_decrease: float
    actual_decrease: float
    trust_radius: float
    accepted: bool
    subproblem_status: str
    time_s: float
    step_length: float = 1.0


@dataclass(frozen=True, slots=True, kw_only=True)
class StepFault:
    """Why one insertion step of a candidate counts as faulty: causes, each of
    "not_converged" (the equilibrium was not solved to tolerance), "unstable", "snap_through"
    and "contact" (closer to an obstacle than required); detail: the same in words."""

    step: int
    causes: tuple[str, ...]
    detail: str


@dataclass(frozen=True, slots=True, kw_only=True)
class Candidate:
    """A (magnetisation, fields) pair with its predicted shapes and scores."""

    label: str
    magnetization: FloatArray  # (n, 2) [A m^2], body frame, row 0 = segment 1 (tip)
    fields: FloatArray  # (n, 2) [T], row k-1 applied at step k
    shapes: tuple[Shape, ...]
    metrics: Metrics
    assessment: Assessment | None = None
    # selection ranks by (bad_steps, score), lower is better: first the number of steps that
    # are unstable, snap through or come closer to an obstacle than required, then the 2-D
    # full-shape RMS error score [m]
    bad_steps: int = 0
    score: float
    faults: tuple[StepFault, ...] = ()  # the faulty steps counted by bad_steps, and why
    status: str = ""  # how the run that produced this candidate's x ended (DesignStatus value)


@dataclass(frozen=True, slots=True, kw_only=True)
class Certificate:
    """What a convex relaxation proves about the paper's residual on a path (certificate.py).

    lower_bound_n_m [N m]: no design (|mu_s| = C, |B(k)| <= B_max, the field-change bound)
    has a smaller torque residual ||lambda|| on this path. verdict: "impossible" (the bound
    exceeds tolerance_n_m: no exact design exists), "possible" (a design extracted from the
    relaxation meets every constraint with a residual within tolerance_n_m) or "unknown".
    design_residual_n_m [N m]: the real residual of that extracted design (nan if none).
    """

    lower_bound_n_m: float
    verdict: str  # "impossible" | "possible" | "unknown"
    design_residual_n_m: float
    tolerance_n_m: float
    solver_status: str
    solve_time_s: float


@dataclass(frozen=True, slots=True, kw_only=True)
class DesignResult:
    """Outcome of one design run, in the spirit of scipy's OptimizeResult.

    Not converging is a status, not an exception. magnetization (n, dim) [A m^2] in each
    segment's body frame, segment 1 = tip; fields (n, dim) [T], row k-1 applied at step k
    (dim 2 in the plane, 3 in 3-D);
    shapes the *predicted* equilibria along the insertion (forward simulation).
    tentacle: the chain that predicted ``shapes`` (its resolution and stiffness rule), which
    is not the request's after ``refine_on_rod``; desired_* are at that resolution too.
    """

    status: DesignStatus
    message: str
    magnetization: FloatArray
    fields: FloatArray
    shapes: tuple[Shape, ...]
    desired_joint_angles: FloatArray
    desired_points: FloatArray
    metrics: Metrics
    baseline: Candidate | None
    warnings: tuple[str, ...]
    iterations: int
    n_starts: int
    solve_time_s: float
    history: tuple[IterationRecord, ...] = ()
    selected: str = ""  # label of the winning candidate
    optimized_on: str = "rigid_link"  # the model the design was optimised on
    predicted_by: str = "rigid_link"  # the model that predicted `shapes` and `metrics`
    candidates: tuple[Candidate, ...] = field(default=(), repr=False)
    assessment: Assessment | None = None
    certificate: Certificate | None = None  # the relaxation's bound, when it was run
    tentacle: Tentacle | None = None  # None: the problem's own
    # how the SCP run that produced the returned x ended, "<phase>: <status> (<reason>)"
    # ("" for the closed-form tip-driven design); ``status`` rests on it and on the clock
    outcome: str = ""
    # parts of the method not run on this problem, each "<part>: <why>" (diagnostics: in
    # 3-D the planar-only full-space phase and certificate)
    skipped: tuple[str, ...] = ()

    @property
    def success(self) -> bool:
        return self.status is DesignStatus.CONVERGED

    @property
    def shape_error_reduction(self) -> float | None:
        """1 - shape_rms_x / baseline shape_rms_x (in 3-D, where there is no x-only error,
        of the 3-D shape_rms), or None without a baseline."""
        if self.baseline is None:
            return None
        own, base = self.metrics.shape_rms_x, self.baseline.metrics.shape_rms_x
        if own is None or base is None:
            own, base = self.metrics.shape_rms, self.baseline.metrics.shape_rms
        if base <= 0:
            return None
        return 1.0 - own / base
