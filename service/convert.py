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
from dataclasses import dataclass, fields, replace
from datetime import datetime
from functools import lru_cache
from importlib import metadata
from pathlib import Path

import numpy as np

import solvers
from api_schemas import (
    MAX_LINKS,
    ActuationCommand,
    ActuatorSummary,
    AnglesPath,
    Assessment,
    AxialMagnetization,
    Baseline,
    BuiltinSource,
    CandidateFault,
    CandidateSummary,
    CoilCommand,
    CoilCommandSpec,
    CoilsSource,
    Contact,
    DesignRequest,
    DesignResponse,
    DesiredShape,
    Diagnostics,
    EffectiveSolver,
    EnvironmentSpec,
    FieldError,
    FieldSource,
    FixedMagnetization,
    IterationEntry,
    LoopCoilSpec,
    LumenObstacle,
    MagnetCommand,
    MagnetCommandSpec,
    MagnetPose,
    MagnetSpec,
    MeshObstacle,
    Obstacle,
    PathSpec,
    PermanentMagnetsSource,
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
    TubeObstacle,
    UniformSource,
    WallObstacle,
)
from api_schemas import ErrorSpread as WireSpread
from api_schemas.actuators import DescribedSource, DipoleCoilSpec, DipoleSpec, WorkspaceBox
from api_schemas.responses import Certificate
from service.problems import INVALID_PROBLEM, LIMIT_EXCEEDED, SOLVER_FAILED, ProblemException
from service.provenance import design_provenance
from service.store import canonical_json, request_hash
from solvers import scenarios
from solvers import sources as field_sources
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
from solvers.spatial import SpatialEnvironment, quaternions, so3_exp
from solvers.subproblem import Backend

AnyEnvironment = Environment | SpatialEnvironment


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
    out): the text whose sha256 identifies the design in the store.

    The fields that arrived with 3-D and actuators are left out where they cannot change
    the design: ``tentacle.poisson_ratio`` in the plane (there is no torsion), and a uniform
    ``actuation.source`` without ``max_pose_change`` (today's field). A planar request thus
    keeps the hash, and the stored designs, it had before they existed.
    """
    data = request.model_dump(mode="json", exclude=_DISPLAY_ONLY)
    if request.dimension == 2:
        data["tentacle"].pop("poisson_ratio", None)
    actuation = data["actuation"]
    if actuation.get("source") == {"kind": "uniform"}:
        actuation.pop("source")
    if actuation.get("max_pose_change", 0) is None:
        actuation.pop("max_pose_change")
    return canonical_json(data)


def strip_history(response_json: str) -> str:
    """A stored DesignResponse JSON without ``diagnostics.history``, the per-iteration log
    that makes up most of a full response (docs/wire-format.md: it is sent only when asked for)."""
    data = json.loads(response_json)
    diagnostics = data.get("diagnostics")
    if isinstance(diagnostics, dict):
        diagnostics.pop("history", None)
    return json.dumps(data, separators=(",", ":"), allow_nan=False)


def served_design_json(response: DesignResponse) -> str:
    """``strip_history(response.model_dump_json())``, the body a POST serves, without
    writing and re-reading the iteration log it leaves out: the same text (the same JSON
    written by the same ``json.dumps``; tests/unit/test_service_fastpath.py)."""
    data = json.loads(response.model_dump_json(exclude={"diagnostics": {"history"}}))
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
        poisson_ratio=spec.poisson_ratio,
    )


def to_environment(spec: EnvironmentSpec) -> AnyEnvironment:
    """The planar Environment of a 2-D spec, the SpatialEnvironment of a 3-D one (§8: the
    problem is 3-D exactly when its environment is)."""
    gravity = tuple(map(float, spec.gravity_m_per_s2))
    direction = tuple(map(float, spec.insertion_direction))
    if len(direction) == 3:
        return SpatialEnvironment(
            gravity=gravity,  # type: ignore[arg-type]
            insertion_direction=direction,  # type: ignore[arg-type]
        )
    return Environment(
        gravity=gravity,  # type: ignore[arg-type]
        insertion_direction=direction,  # type: ignore[arg-type]
    )


def is_spatial(environment: object) -> bool:
    return isinstance(environment, SpatialEnvironment)


def _spatial_obstacle(o: object) -> object:
    """A 3-D obstacle of solvers.geometry (sphere, solid tube, lumen, surface mesh)."""
    from solvers import geometry

    if isinstance(o, Obstacle):
        return geometry.Sphere(
            center=tuple(map(float, o.center_m)), radius=o.radius_m  # type: ignore[arg-type]
        )
    if isinstance(o, TubeObstacle):
        return geometry.Tube(
            polyline=np.asarray(o.polyline_m, dtype=np.float64), radius=o.radius_m
        )
    if isinstance(o, LumenObstacle):
        radius = o.lumen.radius_m
        return geometry.Lumen(
            centerline=np.asarray(o.lumen.centerline_m, dtype=np.float64),
            radius=np.asarray(radius, dtype=np.float64) if isinstance(radius, list) else radius,
        )
    if isinstance(o, MeshObstacle):
        return geometry.SurfaceMesh(
            vertices=np.asarray(o.mesh.vertices_m, dtype=np.float64),
            triangles=np.asarray(o.mesh.triangles, dtype=np.int64),
        )
    raise ProblemError("a planar wall has no 3-D counterpart; use a tube or a mesh", ())


def to_obstacles(obstacles: Sequence[object], dimension: int = 2) -> tuple[object, ...]:
    """solvers obstacles of the request's: circles and walls in the plane; spheres, solid
    tubes, lumens and surface meshes (solvers.geometry) in 3-D. A ProblemError is located at
    the offending obstacle."""
    out: list[object] = []
    for i, o in enumerate(obstacles):
        try:
            if dimension == 3:
                out.append(_spatial_obstacle(o))
            elif isinstance(o, WallObstacle):
                out.append(Wall(points=np.asarray(o.polyline_m, dtype=np.float64)))
            elif isinstance(o, Obstacle):
                out.append(
                    SolverObstacle(center=(o.center_m[0], o.center_m[1]), radius=o.radius_m)
                )
            else:  # the request's validation keeps 3-D kinds out of planar requests
                raise ProblemError("a 3-D obstacle in a planar request", ())
        except ProblemError as exc:  # locate the offending obstacle, not just the list
            tail = exc.location[1:] if exc.location[:1] == ("obstacles",) else exc.location
            raise ProblemError(str(exc), ("obstacles", i, *tail) if dimension == 3
                               else ("obstacles", i)) from exc
    return tuple(out)


# ------------------------------------------------------------------------- sources
def to_source(spec: FieldSource) -> field_sources.Source | None:
    """The solvers field source of ``actuation.source``; None for the uniform field (the
    solvers' default, so a uniform request is exactly today's problem)."""
    if isinstance(spec, UniformSource):
        return None
    if isinstance(spec, BuiltinSource):
        builtin = _builtin_sources()
        if spec.name not in builtin:
            raise ProblemError(
                f"no built-in actuator named {spec.name!r}; the built-in ones are "
                f"{', '.join(sorted(builtin)) or 'none'} (GET /v1/actuators)",
                ("actuation", "source", "name"),
            )
        return builtin[spec.name][1]  # type: ignore[return-value]
    try:
        if isinstance(spec, CoilsSource):
            coils: list[field_sources.Coil] = []
            for coil in spec.coils:
                if isinstance(coil, LoopCoilSpec):
                    coils.append(
                        field_sources.LoopCoil(
                            center_m=tuple(coil.center_m),  # type: ignore[arg-type]
                            normal=tuple(coil.normal),  # type: ignore[arg-type]
                            radius_m=coil.radius_m,
                            turns=coil.turns,
                            resistance_ohm=coil.resistance_ohm,
                        )
                    )
                else:
                    coils.append(
                        field_sources.DipoleCoil(
                            dipoles=tuple(
                                (tuple(d.position_m), tuple(d.moment_a_m2_per_a))
                                for d in coil.dipoles
                            ),  # type: ignore[arg-type]
                            resistance_ohm=coil.resistance_ohm,
                        )
                    )
            return field_sources.Coils(
                coils, max_current_a=spec.max_current_a, max_power_w=spec.max_power_w
            )
        return field_sources.PermanentMagnets(
            [
                field_sources.Magnet(
                    shape=m.shape,
                    dimensions_m=tuple(m.dimensions_m),
                    remanence_t=m.remanence_t,
                    workspace_min_m=(
                        tuple(m.workspace.min_m) if m.workspace else None  # type: ignore[arg-type]
                    ),
                    workspace_max_m=(
                        tuple(m.workspace.max_m) if m.workspace else None  # type: ignore[arg-type]
                    ),
                    min_distance_m=m.min_distance_m,
                )
                for m in spec.magnets
            ]
        )
    except ProblemError as exc:
        raise ProblemError(str(exc), ("actuation", "source", *exc.location)) from exc


def from_source(source: object) -> DescribedSource:
    """The wire form of a solvers source (the built-in actuators of ``GET /v1/actuators``)."""
    if isinstance(source, field_sources.Coils):
        coils: list[LoopCoilSpec | DipoleCoilSpec] = []
        for c in source.coils:
            if isinstance(c, field_sources.LoopCoil):
                coils.append(
                    LoopCoilSpec(
                        center_m=[float(v) for v in c.center_m],
                        normal=[float(v) for v in c.normal],
                        radius_m=float(c.radius_m),
                        turns=int(c.turns),
                        resistance_ohm=c.resistance_ohm,
                    )
                )
            else:
                coils.append(
                    DipoleCoilSpec(
                        dipoles=[
                            DipoleSpec(
                                position_m=[float(v) for v in p],
                                moment_a_m2_per_a=[float(v) for v in m],
                            )
                            for p, m in c.dipoles
                        ],
                        resistance_ohm=c.resistance_ohm,
                    )
                )
        return CoilsSource(
            coils=coils,
            max_current_a=getattr(source, "max_current_a", None),
            max_power_w=getattr(source, "max_power_w", None),
        )
    if isinstance(source, field_sources.PermanentMagnets):
        return PermanentMagnetsSource(
            magnets=[
                MagnetSpec(
                    shape=m.shape,
                    dimensions_m=[float(v) for v in m.dimensions_m],
                    remanence_t=float(m.remanence_t),
                    workspace=(
                        WorkspaceBox(
                            min_m=[float(v) for v in m.workspace_min_m],
                            max_m=[float(v) for v in m.workspace_max_m],  # type: ignore[union-attr]
                        )
                        if m.workspace_min_m is not None
                        else None
                    ),
                    min_distance_m=float(m.min_distance_m),
                )
                for m in source.magnets
            ]
        )
    return UniformSource()


def _builtin_sources() -> dict[str, tuple[str, object]]:
    """``solvers.actuators.builtin()`` (empty in a build without that module)."""
    try:
        from solvers import actuators
    except ModuleNotFoundError as exc:
        if exc.name != "solvers.actuators":
            raise
        return {}
    return actuators.builtin()  # type: ignore[return-value]


def builtin_actuators() -> list[ActuatorSummary]:
    """The built-in actuators of ``solvers.actuators.builtin()`` in their wire form."""
    return [
        ActuatorSummary(name=name, description=description, source=from_source(source))
        for name, (description, source) in _builtin_sources().items()
    ]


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


def _source_kwargs(request: DesignRequest) -> dict[str, object]:
    """``source=`` for DesignProblem when the request names a non-uniform one (a uniform
    source is the solvers' default: the request is then exactly today's problem)."""
    source = to_source(request.actuation.source)
    if source is None:
        return {}
    if "source" not in {f.name for f in fields(DesignProblem)}:
        raise ProblemError(
            f"actuation.source {request.actuation.source.kind!r}: designs with field sources "
            "other than the uniform field are not available in this version",
            ("actuation", "source"),
        )
    if request.actuation.max_pose_change is not None and not isinstance(
        source, field_sources.PermanentMagnets
    ):
        raise ProblemError(
            "max_pose_change bounds the moves of permanent magnets; this source has none",
            ("actuation", "max_pose_change"),
        )
    extra: dict[str, object] = {"source": source}
    if request.actuation.max_pose_change is not None and "max_pose_change" in {
        f.name for f in fields(DesignProblem)
    }:
        change = request.actuation.max_pose_change
        extra["max_pose_change"] = (change.position_m, change.angle_rad)
    return extra


def _out_of_plane(
    result: object, environment: object, source: object
) -> tuple[float | None, float | None]:
    """(max |B_z| [T], max |F_z| [N]) of a planar design's insertion in its source's field
    (solvers.fieldload.out_of_plane), or (None, None) where the result lacks what it needs."""
    tentacle = getattr(result, "tentacle", None)
    commands = getattr(result, "commands", None)
    if tentacle is None or commands is None:
        return None, None
    from solvers import fieldload

    bz, fz = fieldload.out_of_plane(
        tentacle, environment, result.magnetization, source, commands, result.shapes  # type: ignore[attr-defined]
    )
    return bz, fz


def planar_source_warning(
    result: object, environment: object = None, source: object = None
) -> str:
    """§9: a planar request with a non-uniform source is solved in z = 0 with the in-plane
    components of the field and its gradient; the warning says what the plane leaves out.

    Hook: the solvers report the largest out-of-plane field [T] and force [N] on a result
    as ``out_of_plane_field_t`` / ``out_of_plane_force_n`` (None until they do)."""
    field_t = getattr(result, "out_of_plane_field_t", None)
    force_n = getattr(result, "out_of_plane_force_n", None)
    if field_t is None and source is not None:
        field_t, force_n = _out_of_plane(result, environment, source)
    return out_of_plane_warning(field_t, force_n)


def out_of_plane_warning(field_t: float | None, force_n: float | None) -> str:
    """§9's warning of a planar request with a non-uniform source, with the largest
    out-of-plane field [T] and force [N] on a link (None: not known)."""
    text = (
        "a planar request with a non-uniform actuation.source is solved in the plane z = 0, "
        "with the in-plane components of the field and its gradient"
    )
    if field_t is None or force_n is None:
        return text + "; the out-of-plane field and force it leaves out are not reported"
    return (
        f"{text}; the plane leaves out an out-of-plane field of up to {field_t * 1e3:.3g} mT "
        f"and a force of up to {force_n * 1e3:.3g} mN on a link"
    )


def simulation_source_warnings(job: SimulationJob, shapes: Sequence[Shape]) -> list[str]:
    """§9's out-of-plane warning of a planar simulation with a non-uniform source (none in
    3-D or with the uniform field)."""
    if job.source is None or is_spatial(job.environment):
        return []
    from solvers import fieldload  # with a source only (it loads magpylib)

    bz, fz = fieldload.out_of_plane(
        job.tentacle, job.environment, job.magnetization, job.source, job.fields, tuple(shapes)
    )
    return [out_of_plane_warning(bz, fz)]


def check_source_options(request: DesignRequest) -> None:
    """Raise ProblemError for what a design with a non-uniform field source does not do yet
    (a clear 422): the rod check and the robustness report, which apply the design's
    fields as a uniform field."""
    if isinstance(request.actuation.source, UniformSource):
        return
    if request.validate_rod:
        raise ProblemError(
            "validate (the rod check) is not available with a field source other than the "
            "uniform field in this version (it applies uniform fields); leave it out",
            ("validate",),
        )
    if request.robustness is not None:
        raise ProblemError(
            "the robustness report is not available with a field source other than the "
            "uniform field in this version; leave out 'robustness'",
            ("robustness",),
        )


def _to_problem(request: DesignRequest, *, max_segments: int, max_links: int) -> DesignProblem:
    check_source_options(request)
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
            obstacles=to_obstacles(request.obstacles, request.dimension),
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
            **_source_kwargs(request),  # type: ignore[arg-type]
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
    """Raise ProblemError naming the first segment whose given moment (n, dim) [A m^2] is zero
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
    environment: AnyEnvironment  # SpatialEnvironment: the 3-D insertion
    magnetization: FloatArray  # (n, dim) [A m^2], body frame, row 0 = segment 1 (tip)
    fields: FloatArray  # (n, dim) [T], row k-1 at step k; with a source (n, n_cmd) commands
    obstacles: tuple[object, ...]
    desired: DesiredPath | None
    tolerances: Tolerances | None = None  # with them, the robustness report is computed too
    source: field_sources.Source | None = None  # None: uniform (fields are the fields)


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
    n = request.n_steps
    if n > max_segments:
        rows = "fields_t" if request.fields_t is not None else "actuation_commands"
        raise _limit((rows,), f"at most {max_segments} steps on this server")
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
    source = to_source(request.actuation.source)
    if source is not None and request.robustness is not None:
        raise ProblemError(
            "the robustness report (sampled tolerances) is available for the uniform field "
            "only in this version; leave out 'robustness' with a coil or magnet "
            "actuation.source",
            ("robustness",),
        )
    rows = (
        np.asarray(request.fields_t, dtype=np.float64)
        if source is None
        else to_command_rows(request.actuation_commands or [], source)
    )
    return SimulationJob(
        tentacle=tentacle,
        environment=environment,
        magnetization=mu,
        fields=rows,
        obstacles=to_obstacles(request.obstacles, request.dimension),
        desired=desired,
        tolerances=to_tolerances(request.robustness),
        source=source,
    )


def to_command_rows(
    commands: Sequence[CoilCommandSpec | MagnetCommandSpec], source: field_sources.Source
) -> FloatArray:
    """The commands (n, n_cmd) of ``actuation_commands`` for ``source`` (forward.insert's
    rows): currents [A] per coil, or per magnet [x, y, z, qw, qx, qy, qz] flattened.

    Raises ProblemError located at the first command that does not fit the source: a wrong
    kind or count, a current over max_current_a, a power over max_power_w, a magnet centre
    outside its workspace box."""
    out: list[FloatArray] = []
    if isinstance(source, field_sources.Coils):
        C = source.n_coils
        for i, cmd in enumerate(commands):
            where = ("actuation_commands", i)
            if not isinstance(cmd, CoilCommandSpec):
                raise ProblemError(
                    f"actuation_commands[{i}] (step {cmd.step}) gives magnet poses, but "
                    "actuation.source is coils: give {'step', 'currents_a': [...]}",
                    where,
                )
            current = np.asarray(cmd.currents_a, dtype=np.float64)
            if len(current) != C:
                raise ProblemError(
                    f"actuation_commands[{i}].currents_a (step {cmd.step}) has "
                    f"{len(current)} currents; the source has {C} coils (one current each, "
                    "in the source's order)",
                    (*where, "currents_a"),
                )
            limit = source.max_current_a
            if limit is not None and np.any(np.abs(current) > limit):
                c = int(np.argmax(np.abs(current)))
                raise ProblemError(
                    f"actuation_commands[{i}].currents_a[{c}] (step {cmd.step}) = "
                    f"{current[c]:.6g} A exceeds actuation.source.max_current_a = {limit:g} A",
                    (*where, "currents_a", c),
                )
            if source.max_power_w is not None:
                power = source.power_w(current)
                if power > source.max_power_w:
                    raise ProblemError(
                        f"actuation_commands[{i}].currents_a (step {cmd.step}) dissipate "
                        f"{power:.6g} W (sum_c R_c I_c^2), more than "
                        f"actuation.source.max_power_w = {source.max_power_w:g} W",
                        (*where, "currents_a"),
                    )
            out.append(current)
    elif isinstance(source, field_sources.PermanentMagnets):
        M = source.n_magnets
        for i, cmd in enumerate(commands):
            where = ("actuation_commands", i)
            if not isinstance(cmd, MagnetCommandSpec):
                raise ProblemError(
                    f"actuation_commands[{i}] (step {cmd.step}) gives currents, but "
                    "actuation.source is permanent_magnets: give {'step', 'magnets': "
                    "[{'position_m', 'orientation'}, ...]}",
                    where,
                )
            if len(cmd.magnets) != M:
                raise ProblemError(
                    f"actuation_commands[{i}].magnets (step {cmd.step}) has "
                    f"{len(cmd.magnets)} poses; the source has {M} magnets (one pose each, "
                    "in the source's order)",
                    (*where, "magnets"),
                )
            for k, (pose, magnet) in enumerate(zip(cmd.magnets, source.magnets, strict=True)):
                lo, hi = magnet.workspace_min_m, magnet.workspace_max_m
                p = np.asarray(pose.position_m, dtype=np.float64)
                if lo is not None and hi is not None and (
                    np.any(p < np.asarray(lo)) or np.any(p > np.asarray(hi))
                ):
                    raise ProblemError(
                        f"actuation_commands[{i}].magnets[{k}].position_m (step {cmd.step}) "
                        f"= {list(pose.position_m)} m lies outside magnet {k}'s workspace box "
                        f"min_m {list(lo)}, max_m {list(hi)}",
                        (*where, "magnets", k, "position_m"),
                    )
            out.append(
                np.array([[*pose.position_m, *pose.orientation] for pose in cmd.magnets])
            )
    else:
        raise ProblemError(
            f"actuation.source of type {type(source).__name__} takes no actuation_commands",
            ("actuation", "source"),
        )
    return np.asarray(out, dtype=np.float64)


# ---------------------------------------------------------------------------- outputs
def _finite(x: float | None) -> float | None:
    """A float for the wire: None for None, inf and NaN (JSON has no infinity)."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _vec(v: FloatArray) -> tuple[float, ...]:
    """A vector for the wire: 2 components in the plane, 3 in 3-D."""
    return tuple(float(x) for x in v)


def _e_ins(environment: AnyEnvironment) -> FloatArray:
    return np.asarray(environment.insertion_direction, dtype=np.float64)


def to_magnetization(mu: FloatArray, environment: AnyEnvironment) -> list[SegmentMagnetization]:
    """In 3-D ``angle_rad`` is the unsigned angle between mu_s and the distal axis e_ins (in
    the plane it is signed, counter-clockwise positive)."""
    if is_spatial(environment):
        e = _e_ins(environment)
        norms = np.linalg.norm(mu, axis=1)
        cosines = np.divide(mu @ e, norms, out=np.ones(len(mu)), where=norms > 0)
        angles = np.arccos(np.clip(cosines, -1.0, 1.0))
    else:
        angles = magnetization_angles(mu, environment)  # type: ignore[arg-type]
    return [
        SegmentMagnetization(segment=s + 1, vector_a_m2=_vec(mu[s]), angle_rad=float(angles[s]))
        for s in range(len(mu))
    ]


def to_fields(fields: FloatArray) -> list[StepField]:
    return [StepField(step=k + 1, vector_t=_vec(fields[k])) for k in range(len(fields))]


def frames_of(phi: FloatArray) -> FloatArray:
    """Unit quaternions (N, 4) [w, x, y, z] of the links from the joint rotation vectors
    phi (N, 3) [rad]: R_j = R_{j-1} exp([phi_j]x), R_0 = I (§8)."""
    R = np.eye(3)
    out = np.empty((len(phi), 4))
    for j, p in enumerate(np.asarray(phi, dtype=np.float64)):
        R = R @ so3_exp(p)
        out[j] = quaternions(R)
    return out


def _in_plane_angles(joint_angles: FloatArray) -> list[float]:
    """``joint_angles_rad``: the planar angles, or in 3-D each rotation's body-z component
    (the in-plane angle of a shape in z = 0: rotations about one axis add)."""
    q = np.asarray(joint_angles, dtype=np.float64)
    return [float(v) for v in (q[:, 2] if q.ndim == 2 else q)]


def to_shape(shape: Shape) -> PredictedShape:
    spatial = np.asarray(shape.points).shape[1] == 3
    extra: dict[str, object] = {}
    if spatial:
        phi = np.asarray(shape.joint_angles, dtype=np.float64).reshape(-1, 3)
        frames = getattr(shape, "frames", None)
        extra["frames"] = [_vec(f) for f in (frames if frames is not None else frames_of(phi))]
        extra["joint_rotations_rad"] = [_vec(p) for p in phi]
    field_at_links = getattr(shape, "field_at_links", None)
    if field_at_links is not None:
        extra["field_at_links_t"] = [_vec(b) for b in field_at_links]
    return PredictedShape(
        step=shape.step,
        joint_angles_rad=_in_plane_angles(shape.joint_angles),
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
        **extra,  # type: ignore[arg-type]
    )


def to_metrics(m: Metrics, *, spatial: bool = False) -> ShapeMetrics:
    """Table I metrics; in 3-D the x-only ones are null (§8: distances are 3-D)."""
    return ShapeMetrics(
        tip_rms_x_m=None if spatial else _finite(m.tip_rms_x),
        shape_rms_x_m=None if spatial else _finite(m.shape_rms_x),
        final_tip_x_m=None if spatial else _finite(m.final_tip_x),
        tip_rms_m=_finite(m.tip_rms),
        shape_rms_m=_finite(m.shape_rms),
        final_tip_m=_finite(m.final_tip),
        residual_norm_n_m=_finite(m.residual_norm),
        residual_relative=_finite(m.residual_relative),
    )


def to_desired_shape(joint_angles: FloatArray, points: FloatArray) -> DesiredShape:
    q = np.asarray(joint_angles, dtype=np.float64)
    return DesiredShape(
        joint_angles_rad=_in_plane_angles(q),
        points_m=[_vec(p) for p in points],
        joint_rotations_rad=[_vec(p) for p in q] if q.ndim == 2 else None,
    )


def to_commands(commands: FloatArray | None, source: object) -> list[ActuationCommand] | None:
    """``actuation_commands`` (§9) of a design's commands (n, n_cmd): currents per coil, or
    per magnet a pose [x, y, z, qw, qx, qy, qz]; None for the uniform field."""
    if commands is None or source is None or isinstance(source, field_sources.Uniform):
        return None
    rows = np.asarray(commands, dtype=np.float64)
    if isinstance(source, field_sources.PermanentMagnets):
        return [
            MagnetCommand(
                step=k + 1,
                magnets=[
                    MagnetPose(position_m=_vec(pose[:3]), orientation=_vec(pose[3:]))
                    for pose in row.reshape(-1, 7)
                ],
            )
            for k, row in enumerate(rows)
        ]
    return [
        CoilCommand(step=k + 1, currents_a=[float(i) for i in row]) for k, row in enumerate(rows)
    ]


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


def _baseline(
    c: Candidate, reduction: float | None, environment: AnyEnvironment, source: object
) -> Baseline:
    return Baseline(
        magnetization=to_magnetization(c.magnetization, environment),
        fields=to_fields(c.fields),
        shapes=[to_shape(s) for s in c.shapes],
        metrics=to_metrics(c.metrics, spatial=is_spatial(environment)),
        assessment=to_assessment(c.assessment),
        shape_error_reduction=_finite(reduction),
        actuation_commands=to_commands(getattr(c, "commands", None), source),
    )


def _reduction(result: DesignResult, spatial: bool) -> float | None:
    """1 - error / the baseline's: x-only in the plane (the paper's), 3-D distance in 3-D."""
    if not spatial:
        return result.shape_error_reduction
    if result.baseline is None or not result.baseline.metrics.shape_rms > 0:
        return None
    return 1.0 - result.metrics.shape_rms / result.baseline.metrics.shape_rms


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
    source: object | None = None,
) -> DesignResponse:
    """The wire form of a design result (docs/wire-format.md), with any rod check and
    robustness report. ``source``: the problem's field source (None: uniform)."""
    spatial = is_spatial(environment)
    source = source if source is not None else getattr(result, "source", None)
    if isinstance(source, field_sources.Uniform):
        source = None
    if source is not None and not spatial:
        extra_warnings = [*extra_warnings, planar_source_warning(result, environment, source)]
    return DesignResponse(
        id=design_id,
        created_at=created_at,
        status=result.status.value,  # type: ignore[arg-type]
        message=result.message,
        magnetization=to_magnetization(result.magnetization, environment),
        fields=to_fields(result.fields),
        shapes=[to_shape(s) for s in result.shapes],
        desired=to_desired_shape(result.desired_joint_angles, result.desired_points),
        metrics=to_metrics(result.metrics, spatial=spatial),
        actuation_commands=to_commands(getattr(result, "commands", None), source),
        assessment=to_assessment(result.assessment),
        baseline=(
            _baseline(result.baseline, _reduction(result, spatial), environment, source)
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
                    shape_rms_x_m=None if spatial else _finite(c.metrics.shape_rms_x),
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
        metrics=to_metrics(
            rod.metrics, spatial=bool(rod.points) and np.asarray(rod.points[0]).shape[1] == 3
        ),
        deviation_rms_m=_finite(rod.deviation_rms),
    )


def to_simulation_response(
    job: SimulationJob,
    shapes: Sequence[Shape],
    metrics: Metrics | None,
    warnings: Sequence[str],
    robustness: SolverRobustnessReport | None = None,
) -> SimulationResponse:
    if job.source is not None:
        # §9: with a source, fields[].vector_t is the field at the tip link's centre (the
        # last link in position order)
        fields = np.array([np.asarray(s.field_at_links)[-1] for s in shapes])
    else:
        fields = job.fields
    return SimulationResponse(
        magnetization=to_magnetization(job.magnetization, job.environment),
        fields=to_fields(fields),
        shapes=[to_shape(s) for s in shapes],
        desired=(
            to_desired_shape(job.desired.joint_angles, job.desired.points)
            if job.desired is not None
            else None
        ),
        metrics=(
            to_metrics(metrics, spatial=is_spatial(job.environment))
            if metrics is not None
            else None
        ),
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
