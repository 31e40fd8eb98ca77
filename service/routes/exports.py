"""``/v1/designs/{id}/export``: a stored design as a fabrication and actuation sheet."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Response
from starlette.concurrency import run_in_threadpool

from api_schemas import DesignExport, DesignResponse, ExportFormat, ExportTable
from service.problems import ProblemException
from service.routes._docs import problem_responses
from service.runtime import RuntimeDep

router = APIRouter(prefix="/designs", tags=["designs"])

CSV_MEDIA_TYPE = "text/csv"

FormatQuery = Annotated[
    ExportFormat,
    Query(description="'json' (the sheet with its conventions and provenance) or 'csv'"),
]
TableQuery = Annotated[
    ExportTable | None,
    Query(
        description="CSV only: 'segments' or 'steps' for that table alone (one header row); "
        "omitted, both tables separated by an empty line"
    ),
]


@router.get(
    "/{design_id}/export",
    response_model=DesignExport,
    response_model_exclude_none=True,
    responses={
        200: {
            "description": "The sheet: JSON (DesignExport) or CSV",
            "content": {CSV_MEDIA_TYPE: {"schema": {"type": "string"}}},
        },
        **problem_responses(404, 422),
    },
)
async def export_design(
    design_id: str,
    runtime: RuntimeDep,
    format: FormatQuery = "json",
    table: TableQuery = None,
) -> Response:
    """A stored design as a fabrication and actuation sheet (docs/export.md): per segment
    the magnetisation (A m^2, angle from the distal axis in degrees), per step the field
    (mT, magnitude, angle from world +x in degrees). Column names carry their units;
    columns that do not apply (z components of a planar design) are absent."""
    stored = await run_in_threadpool(runtime.store.get, design_id)
    if stored is None:
        raise ProblemException(404, detail=f"no design with id {design_id!r}")
    sheet = DesignExport.from_design(DesignResponse.model_validate_json(stored.response_json))
    if format == "csv":
        filename = f"design-{design_id}{'-' + table if table else ''}.csv"
        return Response(
            content=sheet.to_csv(table),
            media_type=CSV_MEDIA_TYPE,
            headers={"Content-Disposition": f'attachment; filename="{filename}"'},
        )
    return Response(content=sheet.to_json(), media_type="application/json")
