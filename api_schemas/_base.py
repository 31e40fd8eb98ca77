"""Base classes and shared field types of the wire contract (SI units, DESIGN.md §6)."""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field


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


# A planar position in the insertion frame [m]; |x|, |y| <= 10 m keeps a unit mistake
# (millimetres sent as metres) from passing as a plausible anatomy.
# Pairs travel as two-element JSON arrays. They are lists, not tuples: strict validation of a
# parsed JSON body (what FastAPI does) would reject a list where a tuple is declared.
Coordinate = Annotated[float, Field(ge=-10.0, le=10.0)]
Point = Annotated[list[Coordinate], Field(min_length=2, max_length=2)]

# A planar field component [T]: 1 T is already far above what an actuator delivers
# homogeneously over a workspace.
FieldComponent = Annotated[float, Field(ge=-1.0, le=1.0)]
FieldVector = Annotated[list[FieldComponent], Field(min_length=2, max_length=2)]

# A magnetic moment component [A m^2]: the paper's segment carries 1.87e-3 A m^2; 1 A m^2 is
# a large permanent magnet, not a doped silicone segment.
MomentComponent = Annotated[float, Field(ge=-1.0, le=1.0)]
MomentVector = Annotated[list[MomentComponent], Field(min_length=2, max_length=2)]
