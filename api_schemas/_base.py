"""Base classes and shared field types of the wire contract (SI units, docs/wire-format.md)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Annotated, Any

from pydantic import AfterValidator, BaseModel, ConfigDict, Field
from pydantic_core import PydanticCustomError


class RequestModel(BaseModel):
    """Base of every request body: strict, closed, immutable, finite.

    ``strict`` rejects ``"0.002"`` where a number is due (JSON ``2`` is still a float);
    ``allow_inf_nan=False`` rejects JSON ``NaN``/``Infinity``, which strict mode alone lets
    through; ``extra="forbid"`` turns a typo such as ``raduis_m`` into an error instead of a
    silently ignored field. Serialisation uses the wire names (aliases).
    """

    model_config = ConfigDict(
        strict=True,
        extra="forbid",
        frozen=True,
        allow_inf_nan=False,
        serialize_by_alias=True,
        validate_by_alias=True,
        validate_by_name=False,
    )


class ResponseModel(BaseModel):
    """Base of every response body: ignores unknown fields, so an older client keeps working
    when the server adds one. Numbers are always finite: a quantity that has no finite value
    (the clearance with no obstacles, say) is ``null``."""

    model_config = ConfigDict(extra="ignore", allow_inf_nan=False, serialize_by_alias=True)


def key_discriminator(
    key: str, present: tuple[str, type[BaseModel]], absent: tuple[str, type[BaseModel]]
) -> Callable[[Any], str | None]:
    """The discriminator of a union of two variants told apart by one key: a mapping with
    ``key`` gets ``present``'s tag, any other mapping ``absent``'s (so its errors name that
    one variant, not both); a model gets the tag of its class; anything else None."""

    def kind(value: Any) -> str | None:
        if isinstance(value, dict):
            return present[0] if key in value else absent[0]
        for tag, model in (present, absent):
            if isinstance(value, model):
                return tag
        return None

    return kind


# ------------------------------------------------------------------------ lengths
# Sending millimetres where metres are due is the most likely mistake a user makes, and
# the generic "less than or equal to" error of a range check does not say so. Lengths are
# therefore checked here, once per value or list, with one error that names the unit.
WORKSPACE_M = 1.0  # [m] every coordinate lies within 1 m of the insertion point
MAX_PATH_LENGTH_M = 2.0  # [m] no tentacle path is longer


def not_metres(problem: str, value: float) -> PydanticCustomError:
    """The one error of a length that is implausible in metres (type ``not_metres``)."""
    message = (
        f"lengths are in metres: {problem}; the numbers look like millimetres "
        f"({value:.6g} mm = {value / 1000:.6g} m): divide every length by 1000"
    )
    # the message is the template: escape what str.format would read
    return PydanticCustomError("not_metres", message.replace("{", "{{").replace("}", "}}"))


def at_most_metres(limit_m: float) -> AfterValidator:
    """Validator of one length [m]: above ``limit_m`` it is a ``not_metres`` error. Pair it
    with ``Field(json_schema_extra={"maximum": limit_m})`` so the schema shows the bound."""

    def check(value: float) -> float:
        if value > limit_m:
            raise not_metres(f"{value:.6g} m is more than the {limit_m:g} m allowed", value)
        return value

    return AfterValidator(check)


def check_positions(points: Sequence[Sequence[float]], name: str, *, indexed: bool = True) -> None:
    """Raise ``not_metres`` for the first coordinate of ``points`` [m] outside the workspace.

    ``name`` says where (``points_m``); ``indexed`` adds the point's index to it (a list of
    points rather than one).
    """
    for i, point in enumerate(points):
        for axis, value in zip("xyz", point, strict=False):
            if abs(value) > WORKSPACE_M:
                where = f"{name}[{i}]" if indexed else name
                box = "|x|, |y|, |z|" if len(point) == 3 else "|x|, |y|"
                raise not_metres(
                    f"{where} has {axis} = {value:.6g} m, outside {box} <= "
                    f"{WORKSPACE_M:g} m around the insertion point",
                    abs(value),
                )


# A position in the insertion frame [m], within the workspace (checked by the model that
# holds it, with check_positions: one error for a list, not one per coordinate). Vectors
# travel as JSON arrays of 2 components (the planar problem) or 3 (the 3-D problem, DESIGN.md
# §8); the request as a whole decides which (requests.py: one dimension for every vector).
# They are lists, not tuples: strict validation of a parsed JSON body (what FastAPI does)
# would reject a list where a tuple is declared.
Coordinate = Annotated[
    float, Field(json_schema_extra={"minimum": -WORKSPACE_M, "maximum": WORKSPACE_M})
]
Point = Annotated[
    list[Coordinate],
    Field(min_length=2, max_length=3, description="[x, y] (planar) or [x, y, z] (3-D) [m]"),
]
# Always 3-D: the parts of a request that only exist in space (a lumen, a mesh)
Point3 = Annotated[list[Coordinate], Field(min_length=3, max_length=3)]

# A field component [T]: 1 T is already far above what an actuator delivers homogeneously
# over a workspace.
FieldComponent = Annotated[float, Field(ge=-1.0, le=1.0)]
FieldVector = Annotated[list[FieldComponent], Field(min_length=2, max_length=3)]

# A magnetic moment component [A m^2]: the paper's segment carries 1.87e-3 A m^2; 1 A m^2 is
# a large permanent magnet, not a doped silicone segment.
MomentComponent = Annotated[float, Field(ge=-1.0, le=1.0)]
MomentVector = Annotated[list[MomentComponent], Field(min_length=2, max_length=3)]
