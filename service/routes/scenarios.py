"""``/v1/scenarios``: the built-in scenarios of ``solvers.scenarios`` as ready requests."""

from __future__ import annotations

from fastapi import APIRouter
from starlette.concurrency import run_in_threadpool

from api_schemas import DesignRequest, ScenarioSummary
from service import convert
from service.problems import ProblemException
from service.routes._docs import problem_responses

router = APIRouter(prefix="/scenarios", tags=["scenarios"])


def _summary(name: str) -> ScenarioSummary:
    scenario = convert.load_scenario(name)
    return ScenarioSummary(
        name=name,
        title=scenario.title,
        description=scenario.description,
        n_segments=scenario.n_segments,
        n_obstacles=len(scenario.request.obstacles),
        href=f"/v1/scenarios/{name}",
    )


@router.get("", response_model=list[ScenarioSummary])
async def list_scenarios() -> list[ScenarioSummary]:
    """The built-in scenarios (the paper's); GET ``href`` for one as a ``DesignRequest``."""
    names = await run_in_threadpool(convert.scenario_names)
    return [await run_in_threadpool(_summary, name) for name in names]


@router.get("/{name}", response_model=DesignRequest, responses=problem_responses(404, 422))
async def get_scenario(name: str) -> DesignRequest:
    """One built-in scenario as a ready ``POST /v1/designs`` body."""
    names = await run_in_threadpool(convert.scenario_names)
    if name not in names:
        similar = [n for n in names if n.lower() == name.lower()]
        hint = f" (names are case-sensitive: did you mean {similar[0]!r}?)" if similar else ""
        raise ProblemException(
            404,
            detail=f"no scenario named {name!r}; the built-in scenarios are "
            f"{', '.join(names)}{hint}",
        )
    scenario = await run_in_threadpool(convert.load_scenario, name)
    return scenario.request
