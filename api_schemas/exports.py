"""The design as a fabrication and actuation sheet (``GET /v1/designs/{id}/export``).

One row per segment (how to magnetise it) and one row per insertion step (what field to
command), in the units a bench uses: A m^2 and degrees for the magnetisation, mT and degrees
for the field. Column names carry their unit (DESIGN.md §11). The sheet is derived from a
:class:`~api_schemas.DesignResponse` alone (:meth:`DesignExport.from_design`), so the service,
the client and the command line all produce the same sheet from the same design.

Conventions (also written into every sheet's ``conventions``):

- segment 1 is the tip, the first segment inserted; step k is the k-th insertion step;
- ``mx_a_m2``, ``my_a_m2``: the magnetisation in the segment's body frame, which is the
  world frame of the straight tentacle (the tentacle lying along the insertion direction);
  ``angle_deg`` of a segment: the angle of its magnetisation from the segment's distal axis
  (0 = pointing to the tip), counter-clockwise positive;
- ``bx_mt``, ``by_mt``: the homogeneous field of the step in the world frame;
  ``angle_deg`` of a step: its direction counter-clockwise from the world +x axis.

Columns that do not apply are absent (JSON: the key is left out; CSV: no column): a planar
design has no ``mz_a_m2``/``bz_mt``; a design without actuator commands has no command
columns. With coils a step carries ``currents_a`` (CSV ``i1_a``, ``i2_a``, ...), with
magnets their poses (CSV ``magnet1_x_m`` ... ``magnet1_qz``); ``bx_mt`` ... are then the field
at the tip link's centre. In 3-D a segment's ``angle_deg`` is unsigned (the angle between the
moment and the segment's axis).
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterable, Sequence
from typing import Any, Literal

from pydantic import BaseModel, Field

from ._base import ResponseModel
from .responses import CoilCommand, DesignResponse, MagnetPose, Provenance

ExportFormat = Literal["csv", "json"]
ExportTable = Literal["segments", "steps"]

MT_PER_T = 1e3

CONVENTIONS = {
    "segments": "segment 1 is the tip (inserted first)",
    "magnetization_frame": "mx_a_m2, my_a_m2: the segment's body frame, which is the world "
    "frame of the straight tentacle lying along the insertion direction",
    "magnetization_angle": "angle_deg: from the segment's distal axis (0 = towards the tip), "
    "counter-clockwise positive",
    "field_frame": "bx_mt, by_mt: world frame, homogeneous field of the step",
    "field_angle": "angle_deg: direction of the field, counter-clockwise from the world +x "
    "axis",
}


class SegmentRow(ResponseModel):
    """How to magnetise one segment."""

    segment: int = Field(description="Segment s, 1 = tip")
    mx_a_m2: float = Field(description="Magnetic moment, body-frame x [A m^2]")
    my_a_m2: float = Field(description="Magnetic moment, body-frame y [A m^2]")
    mz_a_m2: float | None = Field(default=None, description="Body-frame z [A m^2] (3-D only)")
    magnitude_a_m2: float = Field(description="|mu_s| [A m^2]")
    angle_deg: float = Field(
        description="Angle from the segment's distal axis [deg], counter-clockwise, "
        "0 = towards the tip"
    )


class StepRow(ResponseModel):
    """What to command at one insertion step."""

    step: int = Field(description="Insertion step k, 1-based")
    bx_mt: float = Field(description="Field, world x [mT]")
    by_mt: float = Field(description="Field, world y [mT]")
    bz_mt: float | None = Field(default=None, description="Field, world z [mT] (3-D only)")
    magnitude_mt: float = Field(description="|B(k)| [mT]")
    angle_deg: float = Field(
        description="Direction of B(k) [deg], counter-clockwise from the world +x axis"
    )
    currents_a: list[float] | None = Field(
        default=None,
        description="With coils: the current of each coil [A], in the request's order (CSV "
        "columns i1_a, i2_a, ...)",
    )
    magnets: list[MagnetPose] | None = Field(
        default=None,
        description="With permanent magnets: each magnet's pose (CSV columns magnet1_x_m, "
        "..., magnet1_qw, magnet1_qx, magnet1_qy, magnet1_qz, ...)",
    )


class DesignExport(ResponseModel):
    """``GET /v1/designs/{id}/export?format=json``: the fabrication and actuation sheet."""

    design_id: str
    status: str = Field(description="How the design run ended (the design's status)")
    admissible: bool | None = Field(
        default=None, description="The design's assessment: admissible (null if not assessed)"
    )
    n_segments: int
    conventions: dict[str, str] = Field(default_factory=lambda: dict(CONVENTIONS))
    segments: list[SegmentRow]
    steps: list[StepRow]
    provenance: Provenance | None = None

    @classmethod
    def from_design(cls, design: DesignResponse) -> DesignExport:
        """The sheet of a design: its magnetisation and fields, converted to A m^2/mT/deg."""
        segments = [
            SegmentRow(
                segment=m.segment,
                mx_a_m2=m.vector_a_m2[0],
                my_a_m2=m.vector_a_m2[1],
                mz_a_m2=_third(m.vector_a_m2),
                magnitude_a_m2=math.sqrt(sum(c * c for c in m.vector_a_m2)),
                angle_deg=math.degrees(m.angle_rad),
            )
            for m in design.magnetization
        ]
        commands = {c.step: c for c in design.actuation_commands or ()}
        steps = []
        for f in design.fields:
            b = [c * MT_PER_T for c in f.vector_t]
            command = commands.get(f.step)
            steps.append(
                StepRow(
                    step=f.step,
                    bx_mt=b[0],
                    by_mt=b[1],
                    bz_mt=_third(b),
                    magnitude_mt=math.sqrt(sum(c * c for c in b)),
                    angle_deg=math.degrees(math.atan2(b[1], b[0])),
                    currents_a=(
                        list(command.currents_a) if isinstance(command, CoilCommand) else None
                    ),
                    magnets=(
                        list(command.magnets)
                        if command is not None and not isinstance(command, CoilCommand)
                        else None
                    ),
                )
            )
        return cls(
            design_id=design.id,
            status=design.status,
            admissible=design.assessment.admissible if design.assessment else None,
            n_segments=len(segments),
            segments=segments,
            steps=steps,
            provenance=design.provenance,
        )

    def to_json(self) -> str:
        """The JSON form: columns that do not apply are left out."""
        return self.model_dump_json(indent=2, exclude_none=True) + "\n"

    def to_csv(self, table: ExportTable | None = None) -> str:
        """The CSV form (RFC 4180, comma-separated, ``\\r\\n`` line ends).

        ``table`` ``"segments"`` or ``"steps"``: that table alone, one header row then one
        row per segment/step (the form a fabrication jig or a coil controller reads).
        ``None``: both, the segments table, an empty line, then the steps table.
        """
        parts = []
        if table in (None, "segments"):
            parts.append(_csv_table(self.segments))
        if table in (None, "steps"):
            parts.append(_csv_table(self.steps))
        return "\r\n".join(parts)


def _third(v: Sequence[float]) -> float | None:
    return float(v[2]) if len(v) > 2 else None


def _flat(row: dict[str, Any]) -> dict[str, Any]:
    """A row with its command lists as one column per value (a CSV cell holds one number)."""
    out = {k: v for k, v in row.items() if k not in ("currents_a", "magnets")}
    for c, current in enumerate(row.get("currents_a") or (), start=1):
        out[f"i{c}_a"] = current
    for m, pose in enumerate(row.get("magnets") or (), start=1):
        for axis, value in zip("xyz", pose["position_m"], strict=True):
            out[f"magnet{m}_{axis}_m"] = value
        for part, value in zip(("qw", "qx", "qy", "qz"), pose["orientation"], strict=True):
            out[f"magnet{m}_{part}"] = value
    return out


def _csv_table(rows: Iterable[BaseModel]) -> str:
    dumped: list[dict[str, Any]] = [_flat(r.model_dump(exclude_none=True)) for r in rows]
    # a column applies when any row has it; the model's field order is the column order
    columns = [name for name in (dumped[0] if dumped else {}) if name]
    for row in dumped[1:]:
        columns += [k for k in row if k not in columns]
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=columns, lineterminator="\r\n")
    writer.writeheader()
    for row in dumped:
        writer.writerow({k: _cell(v) for k, v in row.items()})
    return out.getvalue()


def _cell(value: Any) -> Any:
    # repr of a float round-trips exactly: a reader gets the design's numbers, not a rounding
    return repr(value) if isinstance(value, float) else value
