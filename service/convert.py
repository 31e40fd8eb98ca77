"""The one module that knows both the wire contract (api_schemas) and the numerical core.

``to_*`` functions turn validated request models into solvers' types (SI, float64 arrays),
and solvers' results into response models. Non-finite numbers never reach the wire: a
quantity without a finite value (the clearance with no obstacles is ``inf`` in solvers)
becomes ``null``.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from datetime import datetime
from functools import lru_cache
from importlib import metadata
from pathlib import Path

import numpy as np

import solvers
from api_schemas import (
    MAX_LINKS,
    AnglesPath,
    Assessment,
    AxialMagnetization,
    Baseline,
    CandidateFault,
    CandidateSummary,
    Contact,
    DesignRequest,
    DesignResponse,
    DesiredShape,
    Diagnostics,
    EffectiveSolver,
    EnvironmentSpec,
    FieldError,
    FixedMagnetization,
    IterationEntry,
    Obstacle,
    PathSpec,
    PointsPath,
    PredictedShape,
    RobustnessFailure,
    RobustnessReport,
    RobustnessSensitivity,
    RobustnessSpec,
    RobustnessTolerances,
    RodStep,
    RodValidation,
    SegmentMagnetization,
    ShapeMetrics,
    SimulationRequest,
    SimulationResponse,
    SolverSpec,
    StepField,
    TentacleSpec,
    ToleranceSensitivity,
    WallObstacle,
)
from api_schemas import ErrorSpread as WireSpread
from api_schemas.responses import Certificate
from service.problems import INVALID_PROBLEM, LIMIT_EXCEEDED, SOLVER_FAILED, ProblemException
from service.provenance import design_provenance
from service.store import canonical_json, request_hash
from solvers import scenarios
from solvers.errors import ProblemError
from solvers.model import (
    Environment,
    FloatArray,
    Material,
    StiffnessRule,
    Tentacle,
    axial_magnetization,
    magnetization_angles,
)
from solvers.path import (
    DesiredPath,
    SegmentLimitError,
    Wall,
    desired_from_angles,
    desired_from_points,
)
from solvers.path import Obstacle as SolverObstacle
from solvers.problem import DesignOptions, DesignProblem
from solvers.result import Assessment as SolverAssessment
from solvers.result import Candidate, DesignResult, IterationRecord, Metrics, Shape
from solvers.result import Certificate as SolverCertificate
from solvers.robustness import RobustnessReport as SolverRobustnessReport
from solvers.robustness import Sensitivity, Spread, Tolerances
from solvers.rod import RodCheck
from solvers.subproblem import Backend


# ----------------------------------------------------------------------------- errors
def invalid_problem(exc: ProblemError) -> ProblemException:
    """A solvers ProblemError as a 422 problem document, located in the request body."""
    loc: list[str | int] = ["body", *exc.location]
    return ProblemException(
        422,
        type=INVALID_PROBLEM,
        title="Invalid design problem",
        detail=str(exc),
        errors=[FieldError(loc=loc, msg=str(exc), type="invalid_problem")],
    )


def solver_failed(message: str) -> ProblemException:
    """A numerical failure as a 422: deterministic for this input, so not worth a retry,
    and the user can act on it (another ``solver.backend`` or seed, a gentler problem)."""
    return ProblemException(
        422,
        type=SOLVER_FAILED,
        title="The numerical solver failed on this problem",
        detail=f"{message} (try another solver.backend or seed, or less extreme parameters)",
    )


def _limit(loc: Sequence[str | int], msg: str) -> ProblemException:
    return ProblemException(
        422,
        type=LIMIT_EXCEEDED,
        title="Server limit exceeded",
        detail=msg,
        errors=[FieldError(loc=["body", *loc], msg=msg, type="limit_exceeded")],
    )


# ------------------------------------------------------------------------ requests
# Request fields that say how to answer, not what to design: they are left out of the
# canonical request, so they neither split the store's cache nor change request_sha256.
_DISPLAY_ONLY = {"solver": {"history"}}


def canonical_request(request: DesignRequest) -> str:
    """The canonical JSON of a design request (defaults filled in, display options left
    out): the text whose sha256 identifies the design in the store."""
    return canonical_json(request.model_dump(mode="json", exclude=_DISPLAY_ONLY))


def strip_history(response_json: str) -> str:
    """A stored DesignResponse JSON without ``diagnostics.history``, the per-iteration log
    that makes up most of a full response (docs/wire-format.md: it is sent only when asked for)."""
    data = json.loads(response_json)
    diagnostics = data.get("diagnostics")
    if isinstance(diagnostics, dict):
        diagnostics.pop("history", None)
    return json.dumps(data, separators=(",", ":"), allow_nan=False)


# ----------------------------------------------------------------------------- inputs
def to_tentacle(spec: TentacleSpec, n_segments: int | None = None) -> Tentacle:
    """The solvers Tentacle of a spec; ``n_segments`` overrides the spec's (1 if neither is
    given: the path sets the real count later)."""
    n = n_segments if n_segments is not None else (spec.n_segments or 1)
    return Tentacle(
        n_segments=n,
        segment_length=spec.segment_length_m,
        radius=spec.radius_m,
        links_per_segment=spec.links_per_segment,
        magnetic_length=spec.magnetic_length_m,
        magnetic_distal=spec.magnetic_distal,
        plain=Material(
            young_modulus=spec.plain.young_modulus_pa, density=spec.plain.density_kg_per_m3
        ),
        magnetic=Material(
            young_modulus=spec.magnetic.young_modulus_pa,
            density=spec.magnetic.density_kg_per_m3,
        ),
        remanence=spec.magnetic.remanence_t,
        stiffness_rule=StiffnessRule(spec.stiffness_rule),
    )


def to_environment(spec: EnvironmentSpec) -> Environment:
    return Environment(
        gravity=tuple(map(float, spec.gravity_m_per_s2)),  # type: ignore[arg-type]
        insertion_direction=tuple(map(float, spec.insertion_direction)),  # type: ignore[arg-type]
    )


def to_obstacles(
    obstacles: Sequence[Obstacle | WallObstacle],
) -> tuple[SolverObstacle | Wall, ...]:
    out: list[SolverObstacle | Wall] = []
    for i, o in enumerate(obstacles):
        try:
            if isinstance(o, WallObstacle):
                out.append(Wall(points=np.asarray(o.polyline_m, dtype=np.float64)))
            else:
                out.append(
                    SolverObstacle(center=(o.center_m[0], o.center_m[1]), radius=o.radius_m)
                )
        except ProblemError as exc:  # locate the offending obstacle, not just the list
            raise ProblemError(str(exc), ("obstacles", i)) from exc
    return tuple(out)


def to_desired(
    path: PathSpec,
    spec: TentacleSpec,
    environment: Environment,
    *,
    max_segments: int,
    max_links: int = MAX_LINKS,
) -> tuple[DesiredPath, Tentacle]:
    """The desired rigid-link chain and the tentacle with its segment count set.

    ``n_segments`` comes from the spec when given, else from the path (points: as many as
    follow it to its end, see ``solvers.path.desired_from_points``; angles: their count /
    links_per_segment). ``DesiredPath.notes`` tell what the user should hear about it.
    Raises ProblemError for a path the solvers reject, ProblemException when the resulting
    count exceeds the server's ``max_segments`` or the links ``max_links``.
    """
    base = to_tentacle(spec)
    if isinstance(path, AnglesPath) and "links_per_segment" not in spec.model_fields_set:
        # the paper's convention: one desired joint angle per segment. The chain they
        # describe is the path, walked at the model's own resolution.
        per_segment, coarse = desired_from_angles(
            np.asarray(path.joint_angles_rad, dtype=np.float64),
            replace(base, links_per_segment=1),
            environment,
        )
        if spec.n_segments is not None and spec.n_segments != coarse.n_segments:
            raise ProblemError(
                f"{len(path.joint_angles_rad)} joint angles (one per segment) make "
                f"{coarse.n_segments} segments, but n_segments = {spec.n_segments}",
                ("tentacle", "n_segments"),
            )
        desired, tentacle = desired_from_points(
            per_segment.points, base, environment, n_segments=coarse.n_segments
        )
    elif isinstance(path, AnglesPath):
        desired, tentacle = desired_from_angles(
            np.asarray(path.joint_angles_rad, dtype=np.float64), base, environment
        )
        if spec.n_segments is not None and spec.n_segments != tentacle.n_segments:
            raise ProblemError(
                f"{len(path.joint_angles_rad)} joint angles make {tentacle.n_segments} segments "
                f"of {spec.links_per_segment} links, but n_segments = {spec.n_segments}",
                ("tentacle", "n_segments"),
            )
    else:
        try:
            desired, tentacle = desired_from_points(
                np.asarray(path.points_m, dtype=np.float64),
                base,
                environment,
                n_segments=spec.n_segments,
                max_segments=max_segments,
            )
        except SegmentLimitError as exc:
            raise _limit(exc.location, str(exc)) from None
    if tentacle.n_segments > max_segments:
        raise _limit(
            ("tentacle", "n_segments"),
            f"the path makes {tentacle.n_segments} segments; this server allows at most "
            f"{max_segments} (set tentacle.n_segments or shorten the path)",
        )
    if tentacle.n_links > max_links:
        raise _limit(
            ("tentacle", "links_per_segment"),
            f"{tentacle.n_segments} segments of {tentacle.links_per_segment} links make "
            f"{tentacle.n_links} links; this server allows at most {max_links}",
        )
    return desired, tentacle


def to_problem(
    request: DesignRequest, *, max_segments: int, max_links: int = MAX_LINKS
) -> DesignProblem:
    """The solvers DesignProblem of a design request.

    Raises ProblemException (422) for a problem the solvers reject or one over the server's
    limits.
    """
    try:
        return _to_problem(request, max_segments=max_segments, max_links=max_links)
    except ProblemError as exc:
        raise invalid_problem(exc) from None


def _to_problem(request: DesignRequest, *, max_segments: int, max_links: int) -> DesignProblem:
    environment = to_environment(request.environment)
    desired, tentacle = to_desired(
        request.path, request.tentacle, environment, max_segments=max_segments, max_links=max_links
    )
    fixed = None
    if isinstance(request.magnetization, FixedMagnetization):
        fixed = np.asarray(request.magnetization.vectors_a_m2, dtype=np.float64)
        check_moments(fixed, tentacle)
    try:
        return DesignProblem(
            tentacle=tentacle,
            environment=environment,
            desired=desired,
            obstacles=to_obstacles(request.obstacles),
            magnetization_mode=request.magnetization.mode,
            fixed_magnetization=fixed,
            max_field=request.actuation.max_field_t,
            max_field_change=request.actuation.max_field_change_t,
            compare_baseline=request.compare_baseline,
            min_clearance=request.min_clearance_m,
            path=(
                np.asarray(request.path.points_m, dtype=np.float64)
                if isinstance(request.path, PointsPath)
                else None
            ),
        )
    except ProblemError as exc:
        if desired.extension > 0.0 and exc.location[:1] == ("obstacles",):
            # the desired chain runs on past the path's end; the user's path may be clear
            raise ProblemError(
                f"{exc} (the desired shape includes {desired.extension * 1e3:.1f} mm straight "
                "on past the path's end, to make a whole last segment: set "
                f"tentacle.n_segments = {tentacle.n_segments - 1} to stop short of the end "
                "instead, or extend the path yourself)",
                exc.location,
            ) from exc
        raise


# A moment below this share of the segment's saturation moment C is no magnetisation at all:
# its direction (what a fabricator needs) is noise, and the design "converges" to nothing.
MIN_MOMENT_FRACTION = 1e-3  # [-]


def check_moments(vectors: FloatArray, tentacle: Tentacle) -> None:
    """Raise ProblemError naming the first segment whose given moment (n, 2) [A m^2] is zero
    or below ``MIN_MOMENT_FRACTION`` of the segment's saturation moment."""
    C = tentacle.moment_magnitude
    norms = np.linalg.norm(vectors, axis=1)
    weak = np.flatnonzero(norms < MIN_MOMENT_FRACTION * C)
    if weak.size:
        i = int(weak[0])
        raise ProblemError(
            f"magnetization.vectors_a_m2[{i}] (segment {i + 1}, 1 = tip) is "
            f"{'zero' if norms[i] == 0.0 else f'{norms[i]:.3g} A m^2, nearly zero'}: a fixed "
            f"magnetisation needs a moment of every segment, here of about {C:.3g} A m^2 "
            "(the segment's saturation moment) in the direction it is magnetised; use "
            '{"mode": "optimize"} to have it designed',
            ("magnetization", "vectors_a_m2", i),
        )


@dataclass(frozen=True, slots=True)
class SolverCaps:
    """The server's caps on a request's solver settings."""

    max_starts: int
    max_iterations: int
    max_time_limit_s: float  # [s]


def to_options(
    spec: SolverSpec, caps: SolverCaps
) -> tuple[DesignOptions, EffectiveSolver, list[str]]:
    """DesignOptions after the server's caps, the settings actually used, and a warning for
    every value that was capped."""
    warnings = []
    starts = min(spec.starts, caps.max_starts)
    iterations = min(spec.max_iterations, caps.max_iterations)
    time_limit = min(spec.time_limit_s, caps.max_time_limit_s)
    if starts < spec.starts:
        warnings.append(f"solver.starts capped at {starts} by the server")
    if iterations < spec.max_iterations:
        warnings.append(f"solver.max_iterations capped at {iterations} by the server")
    if time_limit < spec.time_limit_s:
        warnings.append(f"solver.time_limit_s capped at {time_limit:g} s by the server")
    options = DesignOptions(
        starts=starts,
        seed=spec.seed,
        max_iterations=iterations,
        time_limit_s=time_limit,
        backend=Backend(spec.backend),
        refine_on_rod=spec.refine_on_rod,
        certificate=None if spec.certificate == "auto" else bool(spec.certificate),
    )
    effective = EffectiveSolver(
        starts=starts,
        seed=spec.seed,
        max_iterations=iterations,
        time_limit_s=time_limit,
        backend=spec.backend,
        refine_on_rod=spec.refine_on_rod,
    )
    return options, effective, warnings


def to_tolerances(spec: RobustnessSpec | None) -> Tolerances | None:
    """The solvers Tolerances of a request's ``robustness`` block (None without one); raises
    ProblemException (422) for tolerances the solvers reject."""
    if spec is None:
        return None
    try:
        return Tolerances(
            remanence_rel=spec.remanence_rel,
            young_modulus_rel=spec.young_modulus_rel,
            magnetization_angle=spec.magnetization_angle_rad,
            field_rel=spec.field_rel,
            samples=spec.samples,
            seed=spec.seed,
            optimize=spec.optimize,
        )
    except ProblemError as exc:
        raise invalid_problem(exc) from None
# what the numbers of a design depend on besides its request: these distributions' versions
_NUMERICAL_DISTRIBUTIONS = ("magnetic-tentacle-design", "numpy", "scipy", "cvxpy", "clarabel",
                            "osqp", "numba")


@lru_cache(maxsize=1)
def solver_version() -> str:
    """An identifier of the code that computes a design: the versions of this project and
    of its numerical dependencies, and a digest of the sources of ``solvers``, of this
    module (the translation into and out of it) and of ``service._worker`` (what a worker
    runs for a design).

    Any change to them (a new release, a local edit, an upgraded solver) gives a new value,
    so a design computed by other code is never replayed for a request (``cache_key``).
    """
    parts = []
    for name in _NUMERICAL_DISTRIBUTIONS:
        try:
            parts.append(f"{name}={metadata.version(name)}")
        except metadata.PackageNotFoundError:
            parts.append(f"{name}=?")
    digest = hashlib.sha256()
    root = Path(solvers.__file__).parent
    here = Path(__file__).parent
    for source in [*sorted(root.rglob("*.py")), here / "convert.py", here / "_worker.py"]:
        digest.update(source.name.encode())
        digest.update(source.read_bytes())
    parts.append(f"source={digest.hexdigest()[:16]}")
    return ";".join(parts)


def cache_key(canonical: str, effective: EffectiveSolver) -> str:
    """The key of a request's design in the store: sha256 of the canonical request with its
    solver settings replaced by those actually used (``to_options``: after the server's
    caps), together with ``solver_version()``.

    Two requests get one key exactly when the same code solves the same problem with the
    same settings: a design solved under another server's cap, or by other code, is not
    the answer to this one. (``request_sha256`` in a response stays the hash of the request
    as sent, defaults filled in.)
    """
    request = json.loads(canonical)
    request["solver"] = {**request.get("solver", {}), **effective.model_dump(mode="json")}
    return request_hash(canonical_json({"request": request, "solver_version": solver_version()}))


@dataclass(frozen=True, slots=True)
class SimulationJob:
    """A forward simulation in solvers' types: what a worker process needs."""

    tentacle: Tentacle
    environment: Environment
    magnetization: FloatArray  # (n, 2) [A m^2], body frame, row 0 = segment 1 (tip)
    fields: FloatArray  # (n, 2) [T], row k-1 at step k
    obstacles: tuple[SolverObstacle | Wall, ...]
    desired: DesiredPath | None
    tolerances: Tolerances | None = None  # with them, the robustness report is computed too


def to_simulation(
    request: SimulationRequest, *, max_segments: int, max_links: int = MAX_LINKS
) -> SimulationJob:
    """Solvers inputs of a simulation request; raises ProblemException (422) like to_problem."""
    try:
        return _to_simulation(request, max_segments=max_segments, max_links=max_links)
    except ProblemError as exc:
        raise invalid_problem(exc) from None


def _to_simulation(
    request: SimulationRequest, *, max_segments: int, max_links: int
) -> SimulationJob:
    n = len(request.fields_t)
    if n > max_segments:
        raise _limit(("fields_t",), f"at most {max_segments} steps on this server")
    if n * request.tentacle.links_per_segment > max_links:
        raise _limit(("tentacle", "links_per_segment"), f"at most {max_links} links on this server")
    environment = to_environment(request.environment)
    tentacle = to_tentacle(request.tentacle, n_segments=n)
    desired = None
    if request.path is not None:
        spec = request.tentacle.model_copy(update={"n_segments": n})
        desired, tentacle = to_desired(
            request.path, spec, environment, max_segments=max_segments, max_links=max_links
        )
    if isinstance(request.magnetization, AxialMagnetization):
        mu = axial_magnetization(tentacle, environment)
    else:
        mu = np.asarray(request.magnetization.vectors_a_m2, dtype=np.float64)
        check_moments(mu, tentacle)
    return SimulationJob(
        tentacle=tentacle,
        environment=environment,
        magnetization=mu,
        fields=np.asarray(request.fields_t, dtype=np.float64),
        obstacles=to_obstacles(request.obstacles),
        desired=desired,
        tolerances=to_tolerances(request.robustness),
    )


# ---------------------------------------------------------------------------- outputs
def _finite(x: float | None) -> float | None:
    """A float for the wire: None for None, inf and NaN (JSON has no infinity)."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _vec(v: FloatArray) -> tuple[float, float]:
    return (float(v[0]), float(v[1]))


def to_magnetization(mu: FloatArray, environment: Environment) -> list[SegmentMagnetization]:
    angles = magnetization_angles(mu, environment)
    return [
        SegmentMagnetization(segment=s + 1, vector_a_m2=_vec(mu[s]), angle_rad=float(angles[s]))
        for s in range(len(mu))
    ]


def to_fields(fields: FloatArray) -> list[StepField]:
    return [StepField(step=k + 1, vector_t=_vec(fields[k])) for k in range(len(fields))]


def to_shape(shape: Shape) -> PredictedShape:
    return PredictedShape(
        step=shape.step,
        joint_angles_rad=[float(q) for q in shape.joint_angles],
        points_m=[_vec(p) for p in shape.points],
        stable=bool(shape.stable),
        min_hessian_eigenvalue=_finite(shape.min_hessian_eigenvalue),
        snap_through=bool(shape.snap_through),
        min_clearance_m=_finite(shape.min_clearance),
        contacts=[
            Contact(obstacle=c.obstacle, link=c.link, clearance_m=float(c.clearance))
            for c in shape.contacts
        ],
        residual_norm_n_m=_finite(shape.residual_norm),
    )


def to_metrics(m: Metrics) -> ShapeMetrics:
    return ShapeMetrics(
        tip_rms_x_m=_finite(m.tip_rms_x),
        shape_rms_x_m=_finite(m.shape_rms_x),
        final_tip_x_m=_finite(m.final_tip_x),
        tip_rms_m=_finite(m.tip_rms),
        shape_rms_m=_finite(m.shape_rms),
        final_tip_m=_finite(m.final_tip),
        residual_norm_n_m=_finite(m.residual_norm),
        residual_relative=_finite(m.residual_relative),
    )


def to_desired_shape(joint_angles: FloatArray, points: FloatArray) -> DesiredShape:
    return DesiredShape(
        joint_angles_rad=[float(q) for q in joint_angles], points_m=[_vec(p) for p in points]
    )


def _iteration(r: IterationRecord) -> IterationEntry:
    return IterationEntry(
        start=r.start,
        phase=r.phase,
        iteration=r.iteration,
        merit=_finite(r.merit),
        predicted_decrease=_finite(r.predicted_decrease),
        actual_decrease=_finite(r.actual_decrease),
        trust_radius=_finite(r.trust_radius),
        accepted=bool(r.accepted),
        subproblem_status=str(r.subproblem_status),
        time_s=_finite(r.time_s),
    )


def to_assessment(a: SolverAssessment | None) -> Assessment | None:
    if a is None:
        return None
    return Assessment(
        admissible=a.admissible,
        follows_path=a.follows_path,
        stable=a.stable,
        snap_free=a.snap_free,
        contact_free=a.contact_free,
        within_field_limit=a.within_field_limit,
        min_clearance_m=_finite(a.min_clearance),
        summary=a.summary,
    )


def _baseline(c: Candidate, reduction: float | None, environment: Environment) -> Baseline:
    return Baseline(
        magnetization=to_magnetization(c.magnetization, environment),
        fields=to_fields(c.fields),
        shapes=[to_shape(s) for s in c.shapes],
        metrics=to_metrics(c.metrics),
        assessment=to_assessment(c.assessment),
        shape_error_reduction=_finite(reduction),
    )


def to_design_response(
    result: DesignResult,
    *,
    environment: Environment,
    design_id: str,
    created_at: datetime,
    request_sha256: str,
    solver: EffectiveSolver,
    extra_warnings: Sequence[str] = (),
    rod: RodCheck | None = None,
    robustness: SolverRobustnessReport | None = None,
) -> DesignResponse:
    """The wire form of a design result (docs/wire-format.md), with any rod check and
    robustness report."""
    return DesignResponse(
        id=design_id,
        created_at=created_at,
        status=result.status.value,  # type: ignore[arg-type]
        message=result.message,
        magnetization=to_magnetization(result.magnetization, environment),
        fields=to_fields(result.fields),
        shapes=[to_shape(s) for s in result.shapes],
        desired=to_desired_shape(result.desired_joint_angles, result.desired_points),
        metrics=to_metrics(result.metrics),
        assessment=to_assessment(result.assessment),
        baseline=(
            _baseline(result.baseline, result.shape_error_reduction, environment)
            if result.baseline is not None
            else None
        ),
        warnings=[*extra_warnings, *result.warnings],
        diagnostics=Diagnostics(
            iterations=result.iterations,
            solve_time_s=_finite(result.solve_time_s),
            starts=result.n_starts,
            history=[_iteration(r) for r in result.history],
            selected=result.selected,
            optimized_on=result.optimized_on,
            predicted_by=result.predicted_by,
            candidates=[
                CandidateSummary(
                    label=c.label,
                    score=_finite(c.score),
                    shape_rms_x_m=_finite(c.metrics.shape_rms_x),
                    status=c.status or None,
                    faulty_steps=c.bad_steps,
                    faults=[
                        CandidateFault(
                            step=f.step,
                            causes=list(f.causes),  # type: ignore[arg-type]
                            detail=f.detail,
                        )
                        for f in c.faults
                    ],
                    admissible=c.assessment.admissible if c.assessment is not None else None,
                    shape_rms_m=_finite(c.metrics.shape_rms),
                )
                for c in result.candidates
            ],
            solver=solver,
            certificate=_certificate(result.certificate),
        ),
        validation=to_rod_validation(rod) if rod is not None else None,
        request_sha256=request_sha256,
        robustness=to_robustness(robustness) if robustness is not None else None,
        provenance=design_provenance(solver),
    )


def _certificate(cert: SolverCertificate | None) -> Certificate | None:
    if cert is None:
        return None
    return Certificate(
        lower_bound_n_m=cert.lower_bound_n_m,
        verdict=cert.verdict,  # type: ignore[arg-type]
        design_residual_n_m=_finite(cert.design_residual_n_m),
        tolerance_n_m=cert.tolerance_n_m,
        solver_status=cert.solver_status,
        solve_time_s=cert.solve_time_s,
    )


def to_rod_validation(rod: RodCheck) -> RodValidation:
    return RodValidation(
        elements_per_segment=rod.elements_per_segment,
        steps=[
            RodStep(
                step=shape.step,
                points_m=[_vec(p) for p in points],
                stable=bool(shape.stable),
                snap_through=bool(shape.snap_through),
                converged=bool(converged),
                min_clearance_m=_finite(shape.min_clearance),
            )
            for shape, points, converged in zip(rod.shapes, rod.points, rod.converged, strict=True)
        ],
        metrics=to_metrics(rod.metrics),
        deviation_rms_m=_finite(rod.deviation_rms),
    )


def to_simulation_response(
    job: SimulationJob,
    shapes: Sequence[Shape],
    metrics: Metrics | None,
    warnings: Sequence[str],
    robustness: SolverRobustnessReport | None = None,
) -> SimulationResponse:
    return SimulationResponse(
        magnetization=to_magnetization(job.magnetization, job.environment),
        fields=to_fields(job.fields),
        shapes=[to_shape(s) for s in shapes],
        desired=(
            to_desired_shape(job.desired.joint_angles, job.desired.points)
            if job.desired is not None
            else None
        ),
        metrics=to_metrics(metrics) if metrics is not None else None,
        warnings=[*(job.desired.notes if job.desired is not None else ()), *warnings],
        robustness=to_robustness(robustness) if robustness is not None else None,
    )


def _spread(s: Spread) -> WireSpread:
    return WireSpread(mean=_finite(s.mean), p95=_finite(s.p95), max=_finite(s.max))


def _sensitivity(s: Sensitivity) -> ToleranceSensitivity:
    return ToleranceSensitivity(
        shape_rms_m=_finite(s.shape_rms),
        shape_rms_m_per_unit=_finite(s.per_unit),
        share=_finite(s.share),
        parts_m_per_unit=[_finite(float(v)) for v in s.parts],
    )


def to_robustness(report: SolverRobustnessReport) -> RobustnessReport:
    """The wire form of a robustness report (docs/robustness.md)."""
    t = report.tolerances
    sens = report.sensitivity
    return RobustnessReport(
        samples=report.samples,
        admissible_fraction=report.admissible_fraction,
        admissible_fraction_interval=report.admissible_interval,
        shape_rms_m=_spread(report.shape_rms),
        final_tip_m=_spread(report.final_tip),
        failures=[
            RobustnessFailure(step=f.step, cause=f.cause, fraction=f.fraction)
            for f in report.failures
        ],
        sensitivity=(
            RobustnessSensitivity(
                remanence_rel=_sensitivity(sens["remanence_rel"]),
                young_modulus_rel=_sensitivity(sens["young_modulus_rel"]),
                magnetization_angle_rad=_sensitivity(sens["magnetization_angle"]),
                field_rel=_sensitivity(sens["field_rel"]),
                shape_rms_m=_finite(report.first_order_shape_rms),
            )
            if sens is not None
            else None
        ),
        reference=report.reference,
        nominal_admissible=report.nominal_admissible,
        nominal_shape_rms_m=_finite(report.nominal_shape_rms),
        tolerances=RobustnessTolerances(
            remanence_rel=t.remanence_rel,
            young_modulus_rel=t.young_modulus_rel,
            magnetization_angle_rad=t.magnetization_angle,
            field_rel=t.field_rel,
            samples=t.samples,
            seed=t.seed,
        ),
        warnings=list(report.warnings),
        time_s=_finite(report.time_s),
    )


# -------------------------------------------------------------------------- scenarios
_SCENARIO_METADATA = ("name", "title", "description")


@dataclass(frozen=True, slots=True)
class Scenario:
    """A built-in scenario: its design request and what a listing shows of it."""

    request: DesignRequest
    title: str
    description: str
    n_segments: int | None


def scenario_names() -> list[str]:
    """Names of the built-in scenarios, in the solvers' order."""
    return list(scenarios.list_scenarios())


def load_scenario(name: str) -> Scenario:
    """A built-in scenario as a validated DesignRequest (its metadata keys set aside).

    A scenario file that does not validate is a bug in the package, not user input: the
    ValidationError propagates (500).
    """
    raw = dict(scenarios.load_scenario(name))
    meta = {k: raw.pop(k) for k in _SCENARIO_METADATA if k in raw}
    # JSON round trip: strict models take JSON arrays for tuples only in JSON mode
    request = DesignRequest.model_validate_json(json.dumps(raw))
    return Scenario(
        request=request,
        title=str(meta.get("title", meta.get("name", name))),
        description=str(meta.get("description", "")),
        n_segments=request.tentacle.n_segments,
    )
