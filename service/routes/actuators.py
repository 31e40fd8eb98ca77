"""``/v1/actuators``: the built-in actuators (coil systems, magnet arrangements) as ready
``actuation.source`` values (DESIGN.md §9)."""

from __future__ import annotations

from fastapi import APIRouter
from starlette.concurrency import run_in_threadpool

from api_schemas import ActuatorSummary
from service import convert

router = APIRouter(prefix="/actuators", tags=["actuators"])


@router.get("", response_model=list[ActuatorSummary])
async def list_actuators() -> list[ActuatorSummary]:
    """The built-in actuators: put one's ``source`` in a design request's
    ``actuation.source`` (its description gives the geometry)."""
    return await run_in_threadpool(convert.builtin_actuators)
