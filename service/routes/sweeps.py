"""``/v1/sweeps``: many designs at once, over a grid of parameters (DESIGN.md §7)."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Response

from api_schemas import Accepted, Sweep, SweepRequest
from service.jobs import sweep_path, sweep_state, sweep_view
from service.limits import require_json
from service.problems import ProblemException
from service.routes._docs import problem_responses
from service.runtime import RuntimeDep

router = APIRouter(prefix="/sweeps", tags=["sweeps"])

_LOCATION = {
    "Location": {"description": "Path of the sweep", "required": True,
                 "schema": {"type": "string"}},
}


@router.post(
    "",
    status_code=202,
    response_model=Accepted,
    dependencies=[Depends(require_json)],
    responses={202: {"description": "Accepted", "headers": _LOCATION},
               **problem_responses(400, 413, 415, 422, 503)},
)
async def create_sweep(body: SweepRequest, runtime: RuntimeDep, response: Response) -> Accepted:
    """Design every combination of the grid's values (with each of ``paths``, if given).

    Every item is validated as a design request first: a grid key that names nothing, or a
    value the contract or the server's limits reject, is a 422 naming it, and nothing is
    started. Items run in parallel on the executor; ``GET`` the sweep for progress and the
    items solved so far. Items the store already has are done at once.
    """
    sweep = await runtime.jobs.submit_sweep(body)
    found = await runtime.jobs.get_sweep(sweep.id)
    state = sweep_state(*found) if found else "queued"
    response.headers["Location"] = sweep_path(sweep.id)
    return Accepted(id=sweep.id, state=state, href=sweep_path(sweep.id))  # type: ignore[arg-type]


@router.get("/{sweep_id}", response_model=Sweep, responses=problem_responses(404, 422))
async def get_sweep(sweep_id: str, runtime: RuntimeDep) -> Sweep:
    """State, progress and the items of a sweep (solved items have their design's error
    and admissibility)."""
    found = await runtime.jobs.get_sweep(sweep_id)
    if found is None:
        raise ProblemException(404, detail=f"no sweep with id {sweep_id!r}")
    return sweep_view(*found)


@router.delete("/{sweep_id}", response_model=Sweep, responses=problem_responses(404, 422))
async def cancel_sweep(sweep_id: str, runtime: RuntimeDep) -> Sweep:
    """Cancel the items not finished yet; the designs already solved stay stored."""
    found = await runtime.jobs.cancel_sweep(sweep_id)
    if found is None:
        raise ProblemException(404, detail=f"no sweep with id {sweep_id!r}")
    return sweep_view(*found)
