"""``/v1/simulations``: the forward problem only (no optimisation, nothing stored)."""

from __future__ import annotations

from fastapi import APIRouter, Depends

from api_schemas import SimulationRequest, SimulationResponse
from service.limits import check_limits, require_json
from service.routes._docs import problem_responses
from service.runtime import RuntimeDep
from service.settings import SettingsDep

router = APIRouter(prefix="/simulations", tags=["simulations"])


@router.post(
    "",
    response_model=SimulationResponse,
    dependencies=[Depends(require_json)],
    responses=problem_responses(400, 413, 415, 422, 503),
)
async def simulate(
    body: SimulationRequest, settings: SettingsDep, runtime: RuntimeDep
) -> SimulationResponse:
    """Predict the insertion for a given magnetisation and one field per step.

    Returns the equilibrium reached at every step (stability margin, snap-through,
    clearances to the obstacles) and, with a ``path``, the Table I errors against it.
    Runs in the worker pool like a design; 503 with ``Retry-After`` when saturated.
    """
    check_limits(body, settings)
    return await runtime.simulate(body)
