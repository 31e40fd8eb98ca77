"""Request bodies: the design problem (docs/wire-format.md) and the forward simulation.

All quantities are SI and every field name carries its unit. Defaults are the paper's
tentacle (docs/model.md): four 14 mm segments of radius 1 mm, each 7 mm Ecoflex 00-30 and
7 mm magnetic silicone (remanence 107 mT), gravity (0, -9.81) m/s^2, insertion along -y.
Bounds reject what cannot be a physical soft magnetic tentacle (a radius of 1 km, a field of
100 T) before any solver runs: radius 0.1-50 mm, segment 0.1-500 mm, Young modulus 1 kPa -
1 TPa, density 100-25000 kg/m^3, remanence up to 2 T, gravity components up to 100 m/s^2
(10 g), fields up to 1 T. Positions lie within 1 m of the insertion point and a path is at
most 2 m long: beyond these a length is taken for millimetres sent as metres, and the error
says so (type ``not_metres``). The service may apply tighter limits from its settings.
"""

from __future__ import annotations

import itertools
import math
from typing import Annotated, Any, Literal

from pydantic import (
    Discriminator,
    Field,
    ModelWrapValidatorHandler,
    Tag,
    ValidationError,
    field_validator,
    model_validator,
)
from pydantic_core import InitErrorDetails, PydanticCustomError

from ._base import (
    MAX_PATH_LENGTH_M,
    FieldVector,
    MomentVector,
    Point,
    Point3,
    RequestModel,
    at_most_metres,
    check_positions,
    key_discriminator,
    not_metres,
)
from .actuators import FieldSource, PoseChangeSpec, Position3, UniformSource

MAX_SEGMENTS = 64  # segments per tentacle (the dense per-step algebra stops being interactive)
MAX_LINKS_PER_SEGMENT = 16
MAX_LINKS = 512  # n_segments * links_per_segment
MAX_OBSTACLES = 256
MAX_PATH_POINTS = 10_000
MAX_WALL_POINTS = 1_000  # per wall: a segmented lumen boundary, resampled
MAX_LUMEN_POINTS = 10_000  # per lumen centreline (or solid tube)
# a segmented anatomy, decimated: tens of thousands of triangles (the body-size limit of the
# server, 1 MiB by default, binds first: ~20 000 triangles in JSON)
MAX_MESH_VERTICES = 100_000
MAX_MESH_TRIANGLES = 200_000
POISSON_RATIO_SILICONE = 0.5  # [-] silicone rubber is nearly incompressible


# --------------------------------------------------------------------------- path
class PointsPath(RequestModel):
    """The desired path as a polyline from the insertion point, in the insertion frame [m].

    It is resampled into the desired rigid-link chain: joints on the path, consecutive joints
    one link length apart (chords).
    """

    points_m: Annotated[
        list[Point],
        Field(
            min_length=2,
            max_length=MAX_PATH_POINTS,
            description="Polyline vertices [m], starting at the insertion point (0, 0); "
            "within 1 m of it and at most 2 m long in all",
        ),
    ]

    @field_validator("points_m")
    @classmethod
    def _check_metres(cls, points: list[list[float]]) -> list[list[float]]:
        if len({len(p) for p in points}) > 1:  # as the whole request would say (§8)
            first3 = next(i for i, p in enumerate(points) if len(p) == 3)
            i = next(i for i, p in enumerate(points) if len(p) != 3)
            raise _located(
                (i,), "dimension_mismatch",
                f"the path is 3-D (points_m[{first3}] has 3 components), so every point must "
                f"have 3: points_m[{i}] = {points[i]} has {len(points[i])}",
                points[i],
            )
        check_positions(points, "points_m")
        length = sum(math.dist(a, b) for a, b in itertools.pairwise(points))
        if length > MAX_PATH_LENGTH_M:
            raise not_metres(
                f"the path is {length:.6g} m long, more than the {MAX_PATH_LENGTH_M:g} m a "
                "tentacle's path may be",
                length,
            )
        return points


class AnglesPath(RequestModel):
    """The desired chain given directly as relative joint angles [rad], position-indexed
    from the insertion point (joint 1 at the introducer), counter-clockwise positive.

    Without ``tentacle.links_per_segment`` in the request there is one angle per segment
    (the paper's convention), and the chain they describe is the path the model's finer
    links follow; with it, there is one angle per link of that resolution."""

    joint_angles_rad: Annotated[
        list[Annotated[float, Field(ge=-math.pi, le=math.pi)]],
        Field(
            min_length=1,
            max_length=MAX_SEGMENTS * MAX_LINKS_PER_SEGMENT,
            description=(
                "Desired joint angles [rad]: one per segment, or one per link when "
                "tentacle.links_per_segment is given"
            ),
        ),
    ]


def _path_kind(value: Any) -> str | None:
    """Pick the path variant by the key present, so an error names one variant, not both."""
    if isinstance(value, dict):
        if "points_m" in value:
            return "points"
        if "joint_angles_rad" in value:
            return "angles"
        return None
    if isinstance(value, PointsPath):
        return "points"
    if isinstance(value, AnglesPath):
        return "angles"
    return None


PathSpec = Annotated[
    Annotated[PointsPath, Tag("points")] | Annotated[AnglesPath, Tag("angles")],
    Discriminator(
        _path_kind,
        custom_error_type="path_kind",
        custom_error_message="path needs exactly one of 'points_m' or 'joint_angles_rad'",
    ),
]


# ---------------------------------------------------------------------- obstacles
_RADIUS_M = Annotated[
    float,
    Field(gt=0.0, description="Radius [m]", json_schema_extra={"maximum": 1.0}),
    at_most_metres(1.0),
]


class Obstacle(RequestModel):
    """A circular obstacle in the plane, a sphere in 3-D (DESIGN.md §8: a circle sent with a
    3-D centre is a sphere); clearances include the tentacle radius."""

    center_m: Point = Field(description="Centre in the insertion frame [m]")
    radius_m: _RADIUS_M

    @field_validator("center_m")
    @classmethod
    def _check_metres(cls, center: list[float]) -> list[float]:
        check_positions([center], "center_m", indexed=False)
        return center


CircleObstacle = Obstacle
SphereObstacle = Obstacle


class WallObstacle(RequestModel):
    """A thin wall (a lumen boundary, say) as a polyline in the plane; the tentacle must stay
    on whichever side it starts. Its clearance is the distance from the tentacle's axis to the
    nearest wall segment minus the tentacle radius. Planar only: in 3-D a polyline is a solid
    tube (give ``radius_m``) and a wall is a surface (``mesh``)."""

    polyline_m: Annotated[
        list[Point],
        Field(
            min_length=2,
            max_length=MAX_WALL_POINTS,
            description="Wall vertices [m] in the insertion frame, at least two",
        ),
    ]

    @field_validator("polyline_m")
    @classmethod
    def _check_metres(cls, points: list[list[float]]) -> list[list[float]]:
        check_positions(points, "polyline_m")
        return points


class TubeObstacle(RequestModel):
    """A solid tube in 3-D (a vessel wall, a rod): every point within ``radius_m`` of the
    polyline. Clearance = distance to the polyline minus both radii."""

    polyline_m: Annotated[
        list[Point],
        Field(
            min_length=2,
            max_length=MAX_LUMEN_POINTS,
            description="Axis vertices [x, y, z] [m] in the insertion frame, at least two",
        ),
    ]
    radius_m: _RADIUS_M

    @field_validator("polyline_m")
    @classmethod
    def _check_metres(cls, points: list[list[float]]) -> list[list[float]]:
        check_positions(points, "polyline_m")
        _check_distinct(points, "polyline_m")
        return points


def _check_distinct(points: list[list[float]], name: str) -> None:
    """A ``repeated_point`` error at the first point equal to the one before it: an axis
    segment of zero length has no direction, and a tube or lumen of coinciding points is a
    ball nobody meant."""
    for i in range(1, len(points)):
        if points[i] == points[i - 1]:
            raise _located(
                (i,), "repeated_point",
                f"{name}[{i}] = {points[i]} repeats {name}[{i - 1}]: consecutive points "
                "must differ (remove the duplicate)",
                points[i],
            )


class LumenSpec(RequestModel):
    """A lumen (an airway, a vessel) by its centreline and radius; the tentacle stays inside.

    ``radius_m`` is one radius, or one per centreline point (linear in between, taken at the
    nearest point of the centreline)."""

    centerline_m: Annotated[
        list[Point3],
        Field(
            min_length=2,
            max_length=MAX_LUMEN_POINTS,
            description="Centreline vertices [x, y, z] [m] in the insertion frame",
        ),
    ]
    radius_m: float | list[float] = Field(
        description="Lumen radius [m]: one, or one per centreline point"
    )

    @field_validator("centerline_m")
    @classmethod
    def _check_metres(cls, points: list[list[float]]) -> list[list[float]]:
        check_positions(points, "centerline_m")
        _check_distinct(points, "centerline_m")
        return points

    @model_validator(mode="after")
    def _check_radii(self) -> LumenSpec:
        radii = self.radius_m if isinstance(self.radius_m, list) else [self.radius_m]
        if isinstance(self.radius_m, list) and len(radii) != len(self.centerline_m):
            raise ValueError(
                f"lumen.radius_m has {len(radii)} radii for {len(self.centerline_m)} "
                "centreline points: give one radius, or one per point"
            )
        for i, r in enumerate(radii):
            if not r > 0.0:
                where = f"radius_m[{i}]" if isinstance(self.radius_m, list) else "radius_m"
                raise ValueError(f"lumen.{where} must be positive ({r:.6g} m)")
            if r > 1.0:
                raise not_metres(f"a lumen radius of {r:.6g} m is more than 1 m", r)
        return self


class LumenObstacle(RequestModel):
    """``{"lumen": {...}}``: the tentacle must stay inside; clearance = R - tentacle radius -
    distance to the centreline."""

    lumen: LumenSpec


class MeshSpec(RequestModel):
    """A triangulated surface (a segmented anatomy). Triangles index ``vertices_m`` from 0;
    a closed mesh has outward-oriented triangles (counter-clockwise seen from outside)."""

    vertices_m: Annotated[
        list[Point3],
        Field(
            min_length=3,
            max_length=MAX_MESH_VERTICES,
            description="Vertices [x, y, z] [m] in the insertion frame",
        ),
    ]
    triangles: Annotated[
        list[Annotated[list[Annotated[int, Field(ge=0)]], Field(min_length=3, max_length=3)]],
        Field(
            min_length=1,
            max_length=MAX_MESH_TRIANGLES,
            description="Vertex indices [i, j, k] (0-based) of each triangle",
        ),
    ]

    @field_validator("vertices_m")
    @classmethod
    def _check_metres(cls, points: list[list[float]]) -> list[list[float]]:
        check_positions(points, "vertices_m")
        return points

    @model_validator(mode="after")
    def _check_indices(self) -> MeshSpec:
        n = len(self.vertices_m)
        for t, tri in enumerate(self.triangles):
            bad = [i for i in tri if i >= n]
            if bad:
                raise _located(
                    ("triangles", t),
                    "mesh_index",
                    f"triangles[{t}] = {tri} indexes vertex {bad[0]}, but there are only {n} "
                    f"vertices (0-based: at most {n - 1})",
                    tri,
                )
            if len(set(tri)) < 3:
                raise _located(
                    ("triangles", t),
                    "mesh_degenerate",
                    f"triangles[{t}] = {tri} repeats a vertex: a triangle needs three",
                    tri,
                )
        return self


class MeshObstacle(RequestModel):
    """``{"mesh": {...}}``: a surface the tentacle must not cross (outside a closed mesh with
    outward triangles, else on the side of its first link)."""

    mesh: MeshSpec


def _obstacle_kind(value: Any) -> str | None:
    """Pick the obstacle variant by the key present, so an error names one variant."""
    if isinstance(value, dict):
        if "lumen" in value:
            return "lumen"
        if "mesh" in value:
            return "mesh"
        if "polyline_m" in value:
            return "tube" if "radius_m" in value else "wall"
        if "center_m" in value or "radius_m" in value:
            return "circle"
        return None
    for kind, model in _OBSTACLE_MODELS.items():
        if isinstance(value, model):
            return kind
    return None


ObstacleSpec = Annotated[
    Annotated[Obstacle, Tag("circle")]
    | Annotated[WallObstacle, Tag("wall")]
    | Annotated[TubeObstacle, Tag("tube")]
    | Annotated[LumenObstacle, Tag("lumen")]
    | Annotated[MeshObstacle, Tag("mesh")],
    Discriminator(
        _obstacle_kind,
        custom_error_type="obstacle_kind",
        custom_error_message=(
            "an obstacle is a circle or sphere {'center_m', 'radius_m'}, a planar wall "
            "{'polyline_m'}, a solid tube {'polyline_m', 'radius_m'} (3-D), a lumen "
            "{'lumen': {'centerline_m', 'radius_m'}} (3-D) or a surface mesh "
            "{'mesh': {'vertices_m', 'triangles'}} (3-D)"
        ),
    ),
]
_OBSTACLE_MODELS: dict[str, type[RequestModel]] = {
    "lumen": LumenObstacle,
    "mesh": MeshObstacle,
    "tube": TubeObstacle,
    "wall": WallObstacle,
    "circle": Obstacle,
}


def _located(
    loc: tuple[str | int, ...], kind: str, message: str, value: Any
) -> ValidationError:
    """A validation error at ``loc`` (relative to the model raising it): pydantic prefixes the
    location of that model, so the problem document points at the offending value itself."""
    return ValidationError.from_exception_data(
        "request",
        [
            InitErrorDetails(
                type=PydanticCustomError(kind, message),  # no context: the text is as is
                loc=loc,
                input=value,
            )
        ],
    )


# ----------------------------------------------------------------------- tentacle
class PlainMaterial(RequestModel):
    """A non-magnetic silicone (default Ecoflex 00-30)."""

    young_modulus_pa: Annotated[
        float, Field(ge=1e3, le=1e12, description="Young modulus E [Pa]")
    ] = 69e3
    density_kg_per_m3: Annotated[
        float, Field(ge=100.0, le=25_000.0, description="Density rho [kg/m^3]")
    ] = 1070.0


class MagneticMaterial(RequestModel):
    """A magnetically doped silicone (default: the paper's, remanence 107 mT)."""

    young_modulus_pa: Annotated[
        float, Field(ge=1e3, le=1e12, description="Young modulus E [Pa]")
    ] = 80e3
    density_kg_per_m3: Annotated[
        float, Field(ge=100.0, le=25_000.0, description="Density rho [kg/m^3]")
    ] = 1400.0
    remanence_t: Annotated[
        float, Field(gt=0.0, le=2.0, description="Remanent flux density Br [T]")
    ] = 0.107


class TentacleSpec(RequestModel):
    """Geometry and materials; defaults are the paper's tentacle.

    Each segment of ``segment_length_m`` is ``magnetic_length_m`` of magnetic silicone and the
    rest plain silicone, the magnetic part towards the tip when ``magnetic_distal``.
    """

    n_segments: Annotated[
        int | None,
        Field(
            ge=1,
            le=MAX_SEGMENTS,
            description="Number of segments n; null: as many as follow the path to its end "
            "(the last one may continue straight on past it: a warning says by how much)",
        ),
    ] = None
    segment_length_m: Annotated[
        float,
        Field(ge=1e-4, description="Segment length dl [m]", json_schema_extra={"maximum": 0.5}),
        at_most_metres(0.5),
    ] = 0.014
    radius_m: Annotated[
        float,
        Field(ge=1e-4, description="Outer radius r [m]", json_schema_extra={"maximum": 0.05}),
        at_most_metres(0.05),
    ] = 0.001
    links_per_segment: Annotated[
        int,
        Field(
            ge=1,
            le=MAX_LINKS_PER_SEGMENT,
            description=(
                "Links per segment of the chain model [-]. The default 2 with the "
                "'consistent' rule is the elastica at the resolution where designs hold on "
                "a continuum rod; 1 with 'paper' is the paper's rigid-link model"
            ),
        ),
    ] = 2
    magnetic_length_m: Annotated[
        float,
        Field(
            gt=0.0,
            description="Magnetic part of each segment l_mag [m]",
            json_schema_extra={"maximum": 0.5},
        ),
        at_most_metres(0.5),
    ] = 0.007
    magnetic_distal: bool = Field(
        default=True, description="Magnetic part at the distal (tip) end of each segment"
    )
    plain: PlainMaterial = PlainMaterial()
    magnetic: MagneticMaterial = MagneticMaterial()
    stiffness_rule: Literal["paper", "consistent"] = Field(
        default="consistent",
        description=(
            "Joint springs: 'paper' k = E I / l per joint; 'consistent' the rod's compliance "
            "between neighbouring link midpoints (converges to the elastica)"
        ),
    )

    poisson_ratio: Annotated[
        float,
        Field(
            ge=0.0,
            le=0.5,
            description="Poisson ratio nu [-] of both materials: the torsion springs of the "
            "3-D chain, k_t = G J / l with G = E / (2 (1 + nu)); no effect in the plane",
        ),
    ] = POISSON_RATIO_SILICONE

    @model_validator(mode="after")
    def _check_lengths(self) -> TentacleSpec:
        if self.magnetic_length_m > self.segment_length_m:
            raise ValueError("magnetic_length_m must not exceed segment_length_m")
        if self.n_segments is not None and self.n_segments * self.links_per_segment > MAX_LINKS:
            raise ValueError(f"n_segments * links_per_segment must not exceed {MAX_LINKS}")
        return self


GRAVITY_2D = (0.0, -9.81)
INSERTION_2D = (0.0, -1.0)
GRAVITY_3D = (0.0, -9.81, 0.0)
INSERTION_3D = (0.0, -1.0, 0.0)


class EnvironmentSpec(RequestModel):
    """Gravity and insertion direction, both in the world (insertion) frame: 2 components in
    the plane, 3 in 3-D (defaults (0, -9.81, 0) and (0, -1, 0) there)."""

    gravity_m_per_s2: Annotated[
        list[Annotated[float, Field(ge=-100.0, le=100.0)]], Field(min_length=2, max_length=3)
    ] = Field(
        default_factory=lambda: list(GRAVITY_2D),
        description="Gravity g [m/s^2]; in the plane [0, 0] if it acts out of the plane; "
        "default [0, -9.81] (3-D: [0, -9.81, 0])",
    )
    insertion_direction: Annotated[
        list[Annotated[float, Field(ge=-1.0, le=1.0)]], Field(min_length=2, max_length=3)
    ] = Field(
        default_factory=lambda: list(INSERTION_2D),
        description="Unit insertion direction e_ins [-]; default [0, -1] (3-D: [0, -1, 0])",
    )

    @model_validator(mode="wrap")
    @classmethod
    def _fill_3d(
        cls, data: Any, handler: ModelWrapValidatorHandler[EnvironmentSpec]
    ) -> EnvironmentSpec:
        spec = handler(data)
        if 3 in (len(spec.gravity_m_per_s2), len(spec.insertion_direction)):
            spec = spec.in_3d()
        return spec

    def in_3d(self) -> EnvironmentSpec:
        """This environment with its defaults (the fields not given) in 3-D."""
        update: dict[str, list[float]] = {}
        if "gravity_m_per_s2" not in self.model_fields_set:
            update["gravity_m_per_s2"] = list(GRAVITY_3D)
        if "insertion_direction" not in self.model_fields_set:
            update["insertion_direction"] = list(INSERTION_3D)
        return self.model_copy(update=update) if update else self

    @model_validator(mode="after")
    def _check_unit(self) -> EnvironmentSpec:
        norm = math.sqrt(sum(v * v for v in self.insertion_direction))
        if abs(norm - 1.0) > 1e-6:
            raise ValueError(f"insertion_direction must be a unit vector (norm {norm:.6g})")
        return self


# ------------------------------------------------------------------ magnetisation
class OptimizeMagnetization(RequestModel):
    """Optimise the magnetisation of every segment (|mu_s| = C, the fabrication constraint)."""

    mode: Literal["optimize"] = "optimize"


class AxialMagnetization(RequestModel):
    """The conventional tip-driven catheter: every segment magnetised along its axis."""

    mode: Literal["axial"] = "axial"


class FixedMagnetization(RequestModel):
    """A given magnetisation; only the fields are optimised (or simulated)."""

    mode: Literal["fixed"] = "fixed"
    vectors_a_m2: Annotated[
        list[MomentVector],
        Field(
            min_length=1,
            max_length=MAX_SEGMENTS,
            description=(
                "mu_s per segment [A m^2] in the segment's body frame, segment 1 (tip) first"
            ),
        ),
    ]


Magnetization = Annotated[
    OptimizeMagnetization | AxialMagnetization | FixedMagnetization,
    Field(discriminator="mode"),
]
GivenMagnetization = Annotated[AxialMagnetization | FixedMagnetization, Field(discriminator="mode")]


# ------------------------------------------------------------------ actuation, solver
class ActuationSpec(RequestModel):
    """What the field generator can do."""

    max_field_t: Annotated[
        float, Field(gt=0.0, le=1.0, description="Bound on |B(k)| at every step [T]")
    ] = 0.02
    max_field_change_t: Annotated[
        float | None,
        Field(gt=0.0, le=2.0, description="Bound on |B(k) - B(k-1)| [T]; null: unbounded"),
    ] = None
    source: FieldSource = Field(
        default_factory=UniformSource,
        description="What makes the field (DESIGN.md §9): a homogeneous field designed per "
        "step (default), coils whose currents are designed, or permanent magnets whose "
        "poses are designed; given in 3-D coordinates [m] also for a planar request (solved "
        "in z = 0). GET /v1/actuators lists built-in ones, which may also be named: "
        "{\"kind\": \"builtin\", \"name\": ...}",
    )
    max_pose_change: PoseChangeSpec | None = Field(
        default=None,
        description="Permanent magnets: the largest move of a magnet between two steps",
    )

    @model_validator(mode="after")
    def _check_pose_change(self) -> ActuationSpec:
        # a built-in actuator is checked once resolved (the service knows what it is)
        if self.max_pose_change is not None and self.source.kind not in (
            "permanent_magnets", "builtin"
        ):
            raise ValueError(
                "max_pose_change bounds the moves of permanent magnets; the source is "
                f"{self.source.kind!r}"
            )
        return self


class SimulationActuationSpec(RequestModel):
    """What makes the field of a simulation (DESIGN.md §9): ``source`` as in a design's
    ``actuation.source``. With a source other than uniform the request gives its commands
    per step (``actuation_commands``) instead of ``fields_t``."""

    source: FieldSource = Field(
        default_factory=UniformSource,
        description="A homogeneous field (default: fields_t per step), coils or permanent "
        "magnets (actuation_commands per step), or a built-in actuator by name "
        "{\"kind\": \"builtin\", \"name\": ...} (GET /v1/actuators); 3-D coordinates [m]",
    )


Current = Annotated[float, Field(ge=-1e6, le=1e6)]
OrientationQuaternion = Annotated[
    list[Annotated[float, Field(ge=-1e6, le=1e6)]], Field(min_length=4, max_length=4)
]


class CoilCommandSpec(RequestModel):
    """The coil currents of one step: the form of a design's ``actuation_commands``."""

    step: Annotated[int, Field(ge=1, description="Insertion step k, 1-based")]
    currents_a: Annotated[
        list[Current],
        Field(min_length=1, max_length=64, description="I_c per coil [A], in the source's order"),
    ]


class MagnetPoseSpec(RequestModel):
    """One permanent magnet's pose: its centre and orientation (its axis is local +z)."""

    position_m: Position3 = Field(description="Centre of the magnet [m], world frame")
    orientation: OrientationQuaternion = Field(
        description="Quaternion [w, x, y, z], body to world (normalised; not zero)"
    )

    @model_validator(mode="after")
    def _check(self) -> MagnetPoseSpec:
        if math.hypot(*self.orientation) == 0.0:
            raise ValueError("orientation must be a non-zero quaternion [w, x, y, z]")
        return self


class MagnetCommandSpec(RequestModel):
    """The magnet poses of one step: the form of a design's ``actuation_commands``."""

    step: Annotated[int, Field(ge=1, description="Insertion step k, 1-based")]
    magnets: Annotated[
        list[MagnetPoseSpec],
        Field(min_length=1, max_length=8, description="One pose per magnet, the source's order"),
    ]


ActuationCommandSpec = Annotated[
    Annotated[CoilCommandSpec, Tag("currents")] | Annotated[MagnetCommandSpec, Tag("magnets")],
    Discriminator(
        key_discriminator(
            "magnets", ("magnets", MagnetCommandSpec), ("currents", CoilCommandSpec)
        ),
        custom_error_type="command_kind",
        custom_error_message=(
            "a command is {'step', 'currents_a': [...]} (coils) or "
            "{'step', 'magnets': [{'position_m', 'orientation'}, ...]} (permanent magnets)"
        ),
    ),
]


class SolverSpec(RequestModel):
    """SCP settings. The server may cap starts, iterations and the time limit."""

    starts: Annotated[int, Field(ge=1, le=64, description="Number of starts [-]")] = 4
    seed: Annotated[int, Field(ge=0, le=2**32 - 1, description="Seed of the starts [-]")] = 0
    max_iterations: Annotated[
        int, Field(ge=1, le=10_000, description="SCP iterations per start [-]")
    ] = 200
    time_limit_s: Annotated[
        float,
        Field(
            gt=0.0,
            le=3600.0,
            description="Wall-clock budget of the whole design [s]; capped by the server",
        ),
    ] = 20.0
    backend: Literal["clarabel", "osqp"] = Field(
        default="clarabel", description="Convex solver of the subproblems"
    )
    refine_on_rod: bool = Field(
        default=False,
        description=(
            "Finish by re-optimising the design on the continuum rod model: shapes and "
            "metrics are then the rod's (diagnostics.predicted_by = 'rod'); slower"
        ),
    )
    certificate: bool | Literal["auto"] = Field(
        default="auto",
        description=(
            "Also solve a semidefinite relaxation of the paper's objective for a lower bound "
            "on the torque residual any design can reach on this path "
            "(diagnostics.certificate); 'auto': only for n_segments <= 4, where it adds "
            "about 0.1 s (its cost grows steeply: 0.2 s at 6 segments, seconds at 12 to 16, "
            "minutes at 32)"
        ),
    )
    history: bool = Field(
        default=False,
        description=(
            "Include the per-iteration log (diagnostics.history) in the response; it is "
            "stored either way (GET /v1/designs/{id}?include=history). A display option: "
            "it does not change the design, nor which stored design a request finds"
        ),
    )


class RobustnessSpec(RequestModel):
    """Fabrication and actuation tolerances (docs/robustness.md): the response's
    ``robustness`` reports how the design's reached shapes spread over tentacles sampled
    within them. Each is the half-width of a uniform distribution: per segment a remanence
    factor 1 + u and a rotation of the magnetisation direction, one Young's modulus factor
    for the whole tentacle, per step a field magnitude factor; drawn from ``seed``."""

    remanence_rel: Annotated[
        float,
        Field(ge=0.0, le=0.5, description="Per-segment remanence tolerance |u| [-] (0.1: 10 %)"),
    ] = 0.1
    young_modulus_rel: Annotated[
        float,
        Field(ge=0.0, le=0.5, description="Young's modulus tolerance of the tentacle |u| [-]"),
    ] = 0.2
    magnetization_angle_rad: Annotated[
        float,
        Field(
            ge=0.0,
            le=0.5,
            description="Per-segment magnetisation direction tolerance |a| [rad] "
            "(0.087 rad = 5 degrees)",
        ),
    ] = 0.087
    field_rel: Annotated[
        float,
        Field(ge=0.0, le=0.5, description="Per-step field magnitude tolerance |u| [-]"),
    ] = 0.0
    samples: Annotated[
        int, Field(ge=1, le=1024, description="Sampled tentacles, each a full insertion [-]")
    ] = 64
    seed: Annotated[
        int, Field(ge=0, le=2**32 - 1, description="Seed of the draws: same seed, same report")
    ] = 0
    optimize: bool = Field(
        default=False,
        description="Robust design: re-optimise the reached shapes for a set of sampled "
        "tentacles (drawn apart from the report's samples) and return that design when the "
        "report ranks it better (nominal admissible, then the share of samples admissible, "
        "then their p95 error) than the nominal optimum; metrics and assessment stay nominal",
    )


# ------------------------------------------------------------------ dimension (§8)
Loc = tuple[str | int, ...]


# A group of vectors: where they are, the vectors, whether the location takes their index
# (a list of points) or not (one vector). Locations are made only for the one reported:
# building one per path point cost a fifth of a 5000-point request's validation.
Group = tuple[Loc, list[list[float]], bool]


def _obstacle_vectors(obstacles: list[Any]) -> list[Group]:
    out: list[Group] = []
    for i, o in enumerate(obstacles):
        if isinstance(o, Obstacle):
            out.append((("obstacles", i, "center_m"), [o.center_m], False))
        elif isinstance(o, WallObstacle | TubeObstacle):
            out.append((("obstacles", i, "polyline_m"), o.polyline_m, True))
    return out


def _first(groups: list[Group], test: Any) -> tuple[Loc, list[float]] | None:
    """The location and value of the first vector (document order) that passes ``test``."""
    for prefix, vectors, indexed in groups:
        for j, v in enumerate(vectors):
            if test(v):
                return ((*prefix, j) if indexed else prefix), v
    return None


def _spatial_only(obstacles: list[Any]) -> list[tuple[Loc, str]]:
    """Obstacles that exist only in 3-D, with what they are."""
    out: list[tuple[Loc, str]] = []
    for i, o in enumerate(obstacles):
        if isinstance(o, LumenObstacle):
            out.append((("obstacles", i, "lumen"), "a lumen"))
        elif isinstance(o, MeshObstacle):
            out.append((("obstacles", i, "mesh"), "a surface mesh"))
        elif isinstance(o, TubeObstacle):
            out.append((("obstacles", i), "a solid tube {'polyline_m', 'radius_m'}"))
    return out


def _dotted(loc: Loc) -> str:
    text = ""
    for part in loc:
        text += f"[{part}]" if isinstance(part, int) else (f".{part}" if text else part)
    return text


def resolve_dimension(
    groups: list[Group],
    obstacles: list[Any],
    environment: EnvironmentSpec,
    path: Any,
) -> int:
    """The request's dimension by DESIGN.md §8: 3 if any vector has 3 components (or an
    obstacle exists only in space), then every vector must have 3; else 2 (the planar
    problem). ``groups`` hold the vectors in document order, the environment's left out (it
    is 3-D by itself when any of its vectors is). Raises a ValidationError located at the
    first vector (or planar-only part) that does not fit."""
    every = groups + [
        (("environment", name), [getattr(environment, name)], False)
        for name in ("gravity_m_per_s2", "insertion_direction")
        if name in environment.model_fields_set
    ]
    three = _first(every, lambda v: len(v) == 3)
    if three is not None:
        why = f"{_dotted(three[0])} has 3 components"
    else:
        spatial = _spatial_only(obstacles)
        if not spatial:
            return 2
        why = f"{_dotted(spatial[0][0])} is {spatial[0][1]}, which is 3-D"
    reason = f"the request is 3-D ({why}), so every vector must have 3 components"
    misfit = _first(every, lambda v: len(v) != 3)
    if misfit is not None:
        loc, v = misfit
        raise _located(
            loc, "dimension_mismatch",
            f"{reason}: {_dotted(loc)} = {v} has {len(v)} (DESIGN.md §8: all vectors "
            "2 components for the planar problem, or all 3)",
            v,
        )
    for i, o in enumerate(obstacles):
        if isinstance(o, WallObstacle):
            raise _located(
                ("obstacles", i), "planar_only",
                f"{reason}: obstacles[{i}] is a wall {{'polyline_m'}}, which exists only in the "
                "plane; in 3-D give it a radius_m (a solid tube) or send a surface mesh",
                None,
            )
    if isinstance(path, AnglesPath):
        raise _located(
            ("path", "joint_angles_rad"), "planar_only",
            f"{reason}: a path of joint_angles_rad is planar; a 3-D path is "
            "{'points_m': [[x, y, z], ...]}",
            None,
        )
    return 3


def _with_environment(handler_result: Any, dimension: int) -> Any:
    """The request with its environment's defaults in its dimension (3-D: (0, -9.81, 0) and
    (0, -1, 0)), so that what is stored and echoed is a request of one dimension."""
    if dimension == 3 and len(handler_result.environment.insertion_direction) != 3:
        return handler_result.model_copy(
            update={"environment": handler_result.environment.in_3d()}
        )
    return handler_result


class DesignRequest(RequestModel):
    """``POST /v1/designs``: a desired path and everything else the design needs.

    The body is a pure description of the problem, so the same body (after defaults are
    filled in) always denotes the same design: the service answers a repeat from its store.
    """

    path: PathSpec
    obstacles: Annotated[list[ObstacleSpec], Field(max_length=MAX_OBSTACLES)] = Field(
        default_factory=list
    )
    min_clearance_m: Annotated[
        float,
        Field(
            ge=0.0,
            description=(
                "Clearance every reached shape must keep to every obstacle [m], surface to "
                "surface; less counts as a contact. A desired path closer than this is a 422"
            ),
            json_schema_extra={"maximum": 0.05},
        ),
        at_most_metres(0.05),
    ] = 0.0
    tentacle: TentacleSpec = TentacleSpec()
    environment: EnvironmentSpec = EnvironmentSpec()
    magnetization: Magnetization = OptimizeMagnetization()
    actuation: ActuationSpec = ActuationSpec()
    solver: SolverSpec = SolverSpec()
    compare_baseline: bool = Field(
        default=True, description="Also design the tip-driven catheter (axial magnets)"
    )
    validate_rod: bool = Field(
        default=False,
        alias="validate",
        description=(
            "Also apply the design to a Kirchhoff-rod (elastica) model of the tentacle and "
            "report how its shapes compare (response field 'validation')"
        ),
    )
    robustness: RobustnessSpec | None = Field(
        default=None,
        description="Tolerances of fabrication and actuation; with them the response carries "
        "the 'robustness' report of the returned design (absent: no report)",
    )

    @model_validator(mode="wrap")
    @classmethod
    def _one_dimension(
        cls, data: Any, handler: ModelWrapValidatorHandler[DesignRequest]
    ) -> DesignRequest:
        request = handler(data)
        groups: list[Group] = []
        if isinstance(request.path, PointsPath):
            groups.append((("path", "points_m"), request.path.points_m, True))
        groups += _obstacle_vectors(request.obstacles)
        if isinstance(request.magnetization, FixedMagnetization):
            groups.append(
                (("magnetization", "vectors_a_m2"), request.magnetization.vectors_a_m2, True)
            )
        dim = resolve_dimension(groups, request.obstacles, request.environment, request.path)
        return _with_environment(request, dim)

    @property
    def dimension(self) -> int:
        """2 (the planar problem) or 3 (DESIGN.md §8), from the request's vectors."""
        return len(self.environment.insertion_direction)

    @model_validator(mode="after")
    def _check_consistency(self) -> DesignRequest:
        n = self.tentacle.n_segments
        if (
            isinstance(self.magnetization, FixedMagnetization)
            and n is not None
            and len(self.magnetization.vectors_a_m2) != n
        ):
            raise ValueError(
                "magnetization.vectors_a_m2 needs one vector per segment "
                f"({len(self.magnetization.vectors_a_m2)} given, n_segments = {n})"
            )
        return self


class SimulationRequest(RequestModel):
    """``POST /v1/simulations``: the forward problem only.

    Given the magnetisation and one field per insertion step (or, with a coil or magnet
    ``actuation.source``, one command per step), predict the equilibrium shapes along the
    insertion (with stability, snap-through and clearances). With a ``path`` the response
    also compares them with the desired shapes (docs/metrics.md).
    """

    magnetization: GivenMagnetization
    fields_t: Annotated[
        list[FieldVector] | None,
        Field(
            min_length=1,
            max_length=MAX_SEGMENTS,
            description="B(k) [T] in the world frame, one per step k = 1..n (this fixes n); "
            "with a uniform (default) actuation.source only",
        ),
    ] = None
    actuation: SimulationActuationSpec = SimulationActuationSpec()
    actuation_commands: Annotated[
        list[ActuationCommandSpec] | None,
        Field(
            min_length=1,
            max_length=MAX_SEGMENTS,
            description="With a coil, magnet or built-in actuation.source: its command per "
            "step k = 1..n in order (this fixes n), as a design's actuation_commands: "
            "{'step', 'currents_a'} or {'step', 'magnets': [{'position_m', 'orientation'}]}",
        ),
    ] = None
    tentacle: TentacleSpec = TentacleSpec()
    environment: EnvironmentSpec = EnvironmentSpec()
    obstacles: Annotated[list[ObstacleSpec], Field(max_length=MAX_OBSTACLES)] = Field(
        default_factory=list
    )
    path: PathSpec | None = None
    robustness: RobustnessSpec | None = Field(
        default=None,
        description="Tolerances; with them the response carries the 'robustness' report "
        "(errors against the path, or without one against the nominal shapes)",
    )

    @model_validator(mode="wrap")
    @classmethod
    def _one_dimension(
        cls, data: Any, handler: ModelWrapValidatorHandler[SimulationRequest]
    ) -> SimulationRequest:
        request = handler(data)
        groups: list[Group] = []
        if isinstance(request.magnetization, FixedMagnetization):
            groups.append(
                (("magnetization", "vectors_a_m2"), request.magnetization.vectors_a_m2, True)
            )
        if request.fields_t is not None:
            groups.append((("fields_t",), request.fields_t, True))
        groups += _obstacle_vectors(request.obstacles)
        if isinstance(request.path, PointsPath):
            groups.append((("path", "points_m"), request.path.points_m, True))
        dim = resolve_dimension(groups, request.obstacles, request.environment, request.path)
        return _with_environment(request, dim)

    @model_validator(mode="wrap")
    @classmethod
    def _fields_or_commands(
        cls, data: Any, handler: ModelWrapValidatorHandler[SimulationRequest]
    ) -> SimulationRequest:
        """fields_t with a uniform source, actuation_commands (steps 1..n) with any other."""
        request = handler(data)
        kind = request.actuation.source.kind
        if kind == "uniform":
            if request.actuation_commands is not None:
                raise _located(
                    ("actuation_commands",), "commands_without_source",
                    "actuation_commands are the commands of a coil or magnet "
                    "actuation.source; with the uniform field (no actuation.source) give "
                    "fields_t, one field per step",
                    None,
                )
            if request.fields_t is None:
                raise _located(
                    ("fields_t",), "missing",
                    "fields_t is required: one field [T] per step (or give an "
                    "actuation.source and its actuation_commands)",
                    None,
                )
            return request
        if request.fields_t is not None:
            raise _located(
                ("fields_t",), "fields_with_source",
                f"actuation.source is {kind!r}, whose field is not uniform: give its commands "
                "per step as actuation_commands instead of fields_t (currents_a for coils, "
                "magnet poses for permanent magnets)",
                None,
            )
        if request.actuation_commands is None:
            raise _located(
                ("actuation_commands",), "missing",
                f"actuation.source is {kind!r}: give its commands per step as "
                "actuation_commands [{'step': 1, ...}, ...]",
                None,
            )
        for i, command in enumerate(request.actuation_commands):
            if command.step != i + 1:
                raise _located(
                    ("actuation_commands", i, "step"), "step_order",
                    f"actuation_commands[{i}] has step {command.step}; the commands are one "
                    f"per step in order, so it must be step {i + 1}",
                    command.step,
                )
        return request

    @property
    def n_steps(self) -> int:
        """n: the number of fields (uniform field) or of commands."""
        rows = self.fields_t if self.fields_t is not None else self.actuation_commands
        return len(rows or ())

    @property
    def dimension(self) -> int:
        """2 (the planar problem) or 3 (DESIGN.md §8), from the request's vectors."""
        return len(self.environment.insertion_direction)

    @model_validator(mode="after")
    def _check_counts(self) -> SimulationRequest:
        n = self.n_steps
        what = "fields" if self.fields_t is not None else "actuation_commands"
        if n == 0:
            return self  # neither given: _fields_or_commands says which is due
        if self.tentacle.n_segments is not None and self.tentacle.n_segments != n:
            raise ValueError(
                f"tentacle.n_segments = {self.tentacle.n_segments} but {n} {what} were given "
                "(one per insertion step)"
            )
        if self.tentacle.links_per_segment * n > MAX_LINKS:
            raise ValueError(f"n_segments * links_per_segment must not exceed {MAX_LINKS}")
        if (
            isinstance(self.magnetization, FixedMagnetization)
            and len(self.magnetization.vectors_a_m2) != n
        ):
            raise ValueError(
                "magnetization.vectors_a_m2 needs one vector per segment "
                f"({len(self.magnetization.vectors_a_m2)} given, {n} {what})"
            )
        return self
