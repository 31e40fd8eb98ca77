"""Request models of `actuation.source` (DESIGN.md §9): uniform field, coil sets, magnets.

`ActuationSpec.source` (requests.py) is a `FieldSource` (default `UniformSource()`),
`ActuationSpec.max_pose_change` a `PoseChangeSpec`. Sources are always given in 3-D world
coordinates [m]; `solvers.sources` holds the matching numerical types (service/convert.py
maps one to the other). Positions of coils and magnets may lie up to 2 m from the insertion
point (a coil system's frame is far larger than the tentacle's workspace); beyond that a
length is taken for millimetres sent as metres (error type ``not_metres``).
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import Discriminator, Field, Tag, model_validator

from ._base import RequestModel, at_most_metres, key_discriminator, not_metres

ACTUATOR_REACH_M = 2.0  # [m] every coil and magnet position within 2 m of the origin
MAX_COIL_RADIUS_M = 1.0  # [m] a whole-body MRI coil is ~0.35 m
MAX_MAGNET_SIZE_M = 0.5  # [m] per dimension: the arm-held magnets are 2-10 cm
MAX_COILS = 32
MAX_DIPOLES_PER_COIL = 64
MAX_MAGNETS = 8

Coordinate3 = Annotated[
    float, Field(json_schema_extra={"minimum": -ACTUATOR_REACH_M, "maximum": ACTUATOR_REACH_M})
]
Position3 = Annotated[list[Coordinate3], Field(min_length=3, max_length=3)]
Direction3 = Annotated[
    list[Annotated[float, Field(ge=-1e6, le=1e6)]], Field(min_length=3, max_length=3)
]
# A calibrated coil's dipole per ampere [A m^2 / A]: a 200-turn, 5 cm coil is ~1.6; 1e4 is
# far beyond any lab coil and catches unit slips (a moment in A cm^2)
MomentPerAmpere3 = Annotated[
    list[Annotated[float, Field(ge=-1e4, le=1e4)]], Field(min_length=3, max_length=3)
]


def _check_reach(point: list[float], name: str) -> None:
    for axis, value in zip("xyz", point, strict=True):
        if abs(value) > ACTUATOR_REACH_M:
            raise not_metres(
                f"{name} has {axis} = {value:.6g} m, more than {ACTUATOR_REACH_M:g} m from the "
                "origin",
                abs(value),
            )


def _check_direction(vector: list[float], name: str) -> None:
    if math.hypot(*vector) == 0.0:
        raise ValueError(f"{name} must be a non-zero vector")


# ------------------------------------------------------------------------ uniform
class UniformSource(RequestModel):
    """Today's homogeneous field (§2-§8): the design chooses the field vector per step."""

    kind: Literal["uniform"] = "uniform"


# -------------------------------------------------------------------------- coils
class LoopCoilSpec(RequestModel):
    """A circular coil: ``turns`` loops of ``radius_m`` around ``normal`` at ``center_m``.

    A positive current circulates counter-clockwise about ``normal`` (its field on the axis
    points along ``normal``).
    """

    center_m: Position3 = Field(description="Centre of the loop [m], world frame")
    normal: Direction3 = Field(description="Axis of the loop (any length, not zero) [-]")
    radius_m: Annotated[
        float,
        Field(
            gt=0.0,
            description="Radius of the loop [m]",
            json_schema_extra={"maximum": MAX_COIL_RADIUS_M},
        ),
        at_most_metres(MAX_COIL_RADIUS_M),
    ]
    turns: Annotated[int, Field(ge=1, le=1_000_000, description="Number of turns [-]")] = 1
    resistance_ohm: Annotated[
        float | None, Field(gt=0.0, le=1e6, description="Resistance [ohm]; null: unknown")
    ] = None

    @model_validator(mode="after")
    def _check(self) -> LoopCoilSpec:
        _check_reach(self.center_m, "center_m")
        _check_direction(self.normal, "normal")
        return self


class DipoleSpec(RequestModel):
    """One point dipole of a calibrated coil, per ampere of the coil's current."""

    position_m: Position3 = Field(description="Position of the dipole [m], world frame")
    moment_a_m2_per_a: MomentPerAmpere3 = Field(description="Moment per ampere [A m^2 / A]")

    @model_validator(mode="after")
    def _check(self) -> DipoleSpec:
        _check_reach(self.position_m, "position_m")
        return self


class DipoleCoilSpec(RequestModel):
    """A calibrated coil as a sum of point dipoles per ampere (published calibrations' form)."""

    dipoles: Annotated[list[DipoleSpec], Field(min_length=1, max_length=MAX_DIPOLES_PER_COIL)]
    resistance_ohm: Annotated[
        float | None, Field(gt=0.0, le=1e6, description="Resistance [ohm]; null: unknown")
    ] = None


CoilSpec = Annotated[
    Annotated[LoopCoilSpec, Tag("loop")] | Annotated[DipoleCoilSpec, Tag("dipoles")],
    Discriminator(
        key_discriminator("dipoles", ("dipoles", DipoleCoilSpec), ("loop", LoopCoilSpec)),
        custom_error_type="coil_kind",
        custom_error_message=(
            "a coil is a loop {'center_m', 'normal', 'radius_m', 'turns', 'resistance_ohm'} "
            "or a calibrated coil {'dipoles': [{'position_m', 'moment_a_m2_per_a'}, ...]}"
        ),
    ),
]


class CoilsSource(RequestModel):
    """Electromagnets: the design chooses the currents per step; ``B(p) = A(p) I``."""

    kind: Literal["coils"] = "coils"
    coils: Annotated[list[CoilSpec], Field(min_length=1, max_length=MAX_COILS)]
    max_current_a: Annotated[
        float | None, Field(gt=0.0, le=1e5, description="Bound on every |I_c| [A]; null: none")
    ] = 10.0
    max_power_w: Annotated[
        float | None,
        Field(gt=0.0, le=1e8, description="Bound on sum_c R_c I_c^2 [W]; null: none"),
    ] = None

    @model_validator(mode="after")
    def _check_power(self) -> CoilsSource:
        if self.max_power_w is not None:
            missing = [i for i, c in enumerate(self.coils) if c.resistance_ohm is None]
            if missing:
                raise ValueError(
                    f"max_power_w needs resistance_ohm on every coil; coils {missing} have none"
                )
        return self


# ------------------------------------------------------------------------ magnets
class WorkspaceBox(RequestModel):
    """An axis-aligned box [m] in which a magnet's centre must stay."""

    min_m: Position3
    max_m: Position3

    @model_validator(mode="after")
    def _check(self) -> WorkspaceBox:
        _check_reach(self.min_m, "min_m")
        _check_reach(self.max_m, "max_m")
        if any(lo > hi for lo, hi in zip(self.min_m, self.max_m, strict=True)):
            raise ValueError("workspace min_m must not exceed max_m in any coordinate")
        return self


class MagnetSpec(RequestModel):
    """An arm-held permanent magnet, magnetised along its own axis (local +z).

    ``dimensions_m``: ``[diameter, height]`` for a cylinder, ``[a, b, c]`` (sides along the
    magnet's x, y, z) for a cuboid.
    """

    shape: Literal["cylinder", "cuboid"]
    dimensions_m: Annotated[
        list[
            Annotated[
                float,
                Field(gt=0.0, json_schema_extra={"maximum": MAX_MAGNET_SIZE_M}),
                at_most_metres(MAX_MAGNET_SIZE_M),
            ]
        ],
        Field(min_length=2, max_length=3, description="Dimensions [m] (see the shape)"),
    ]
    remanence_t: Annotated[
        float, Field(gt=0.0, le=2.0, description="Remanent flux density along the axis [T]")
    ]
    workspace: WorkspaceBox | None = Field(
        default=None, description="Box of the magnet's centre [m]; null: unbounded"
    )
    min_distance_m: Annotated[
        float,
        Field(
            ge=0.0,
            description="Least distance from its surface to the tentacle's [m]",
            json_schema_extra={"maximum": ACTUATOR_REACH_M},
        ),
        at_most_metres(ACTUATOR_REACH_M),
    ] = 0.0

    @model_validator(mode="after")
    def _check_dimensions(self) -> MagnetSpec:
        want = 2 if self.shape == "cylinder" else 3
        if len(self.dimensions_m) != want:
            what = "[diameter, height]" if want == 2 else "[a, b, c]"
            raise ValueError(f"a {self.shape}'s dimensions_m are {what}: {want} numbers")
        return self


class PermanentMagnetsSource(RequestModel):
    """Permanent magnets moved by robot arms: the design chooses their poses per step."""

    kind: Literal["permanent_magnets"] = "permanent_magnets"
    magnets: Annotated[list[MagnetSpec], Field(min_length=1, max_length=MAX_MAGNETS)]


class BuiltinSource(RequestModel):
    """A built-in actuator by name (``GET /v1/actuators`` lists them with their geometry):
    the same as sending its ``source`` in full."""

    kind: Literal["builtin"] = "builtin"
    name: Annotated[
        str,
        Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$",
              description="Name of a built-in actuator, e.g. 'eight_coil'"),
    ]


FieldSource = Annotated[
    UniformSource | CoilsSource | PermanentMagnetsSource | BuiltinSource,
    Field(discriminator="kind"),
]
# what GET /v1/actuators gives: a source in full, never a name
DescribedSource = Annotated[
    UniformSource | CoilsSource | PermanentMagnetsSource, Field(discriminator="kind")
]


class PoseChangeSpec(RequestModel):
    """``actuation.max_pose_change``: a magnet's largest move between two steps."""

    position_m: Annotated[
        float | None,
        Field(
            gt=0.0,
            description="Largest translation of a centre [m]; null: none",
            json_schema_extra={"maximum": ACTUATOR_REACH_M},
        ),
    ] = None
    angle_rad: Annotated[
        float | None, Field(gt=0.0, le=math.pi, description="Largest rotation [rad]; null: none")
    ] = None

    @model_validator(mode="after")
    def _check(self) -> PoseChangeSpec:
        if self.position_m is not None and self.position_m > ACTUATOR_REACH_M:
            raise not_metres(
                f"position_m = {self.position_m:.6g} m is more than allowed", self.position_m
            )
        return self


__all__ = [
    "BuiltinSource",
    "CoilSpec",
    "CoilsSource",
    "DescribedSource",
    "DipoleCoilSpec",
    "DipoleSpec",
    "FieldSource",
    "LoopCoilSpec",
    "MagnetSpec",
    "PermanentMagnetsSource",
    "PoseChangeSpec",
    "UniformSource",
    "WorkspaceBox",
]
