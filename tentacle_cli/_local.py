"""In-process backend for ``--local``: the route's path without HTTP, store or worker pool.

validate the JSON with the contract's request model -> ``service.convert`` (the only module
that knows both sides) -> ``solvers`` -> ``service.convert`` back to the response model. The
answer is the same model a service would send, so everything downstream (tables, ``--out``,
``--plot``) is shared with the remote backend.
"""

from __future__ import annotations

import json
from datetime import UTC, datetime
from typing import Any

import pydantic

from api_schemas import (
    MAX_SEGMENTS,
    ActuatorSummary,
    DesignRequest,
    DesignResponse,
    FieldError,
    Problem,
    ScenarioSummary,
    SimulationRequest,
    SimulationResponse,
)
from client.errors import format_problem
from service import convert
from service._worker import rod_check
from service.problems import ProblemException, clean_location
from service.store import new_design_id, request_hash
from solvers.design import design, simulate_design
from solvers.errors import ProblemError
from solvers.result import Metrics
from solvers.robustness import design_robustness, robust_design, robustness_report

from ._errors import CommandError

# No server, so no server caps: only the contract's own bounds apply.
_NO_CAPS = convert.SolverCaps(max_starts=64, max_iterations=10_000, max_time_limit_s=3600.0)


def _validate(model: type[pydantic.BaseModel], body: dict[str, Any]) -> Any:
    """``model`` of ``body`` as the service validates it: strict JSON mode, body locations."""
    try:
        return model.model_validate_json(json.dumps(body))
    except pydantic.ValidationError as exc:
        errors = [FieldError(loc=clean_location(["body", *e["loc"]]), msg=e["msg"],
                             type=e["type"]) for e in exc.errors()]
        raise CommandError(format_problem(Problem(
            title="Invalid request", status=422, detail=f"{len(errors)} invalid field(s)",
            errors=errors))) from None


def _refused(exc: ProblemException | ProblemError) -> CommandError:
    if isinstance(exc, ProblemError):
        exc = convert.invalid_problem(exc)
    return CommandError(format_problem(Problem(title=exc.title, status=exc.status, type=exc.type,
                                               detail=exc.detail, errors=exc.errors)))


class Local:
    """Run designs and simulations in this process (no service needed)."""

    where = "in this process"

    def design(self, body: dict[str, Any]) -> DesignResponse:
        request: DesignRequest = _validate(DesignRequest, body)
        try:
            problem = convert.to_problem(request, max_segments=MAX_SEGMENTS)
            options, effective, warnings = convert.to_options(request.solver, _NO_CAPS)
            warnings = [*problem.desired.notes, *warnings]
            tolerances = convert.to_tolerances(request.robustness)
            report = None
            if tolerances is not None and tolerances.optimize:
                result, report = robust_design(problem, options, tolerances)
            else:
                result = design(problem, options)
            # the same rod check the service makes for "validate": true
            rod = rod_check(problem, result) if request.validate_rod else None
            if tolerances is not None and report is None:
                report = design_robustness(problem, result, tolerances)
        except (ProblemException, ProblemError) as exc:
            raise _refused(exc) from None
        created_at = datetime.now(UTC)
        response = convert.to_design_response(
            result,
            environment=problem.environment,
            design_id=new_design_id(created_at.timestamp()),
            created_at=created_at,
            request_sha256=request_hash(convert.canonical_request(request)),
            solver=effective,
            extra_warnings=warnings,
            rod=rod,
            robustness=report,
            source=getattr(problem, "source", None),
        )
        if request.solver.history:
            return response
        # as the service answers: the per-iteration log only when asked for
        diagnostics = response.diagnostics.model_copy(update={"history": None})
        return response.model_copy(update={"diagnostics": diagnostics})

    def simulate(self, body: dict[str, Any]) -> SimulationResponse:
        request: SimulationRequest = _validate(SimulationRequest, body)
        try:
            job = convert.to_simulation(request, max_segments=MAX_SEGMENTS)
            shapes, metrics, warnings = simulate_design(
                job.tentacle, job.environment, job.magnetization, job.fields, job.obstacles,
                job.desired, source=job.source,
            )
            warnings = [*warnings, *convert.simulation_source_warnings(job, shapes)]
            report = (
                robustness_report(job.tentacle, job.environment, job.magnetization, job.fields,
                                  job.tolerances, obstacles=job.obstacles, desired=job.desired)
                if job.tolerances is not None else None
            )
        except (ProblemException, ProblemError) as exc:
            raise _refused(exc) from None
        return convert.to_simulation_response(
            job, shapes, metrics if isinstance(metrics, Metrics) else None, list(warnings),
            report,
        )

    def scenarios(self) -> list[ScenarioSummary]:
        """What ``GET /v1/scenarios`` lists, from the package's scenario files."""
        out = []
        for name in convert.scenario_names():
            scenario = convert.load_scenario(name)
            out.append(ScenarioSummary(
                name=name, title=scenario.title, description=scenario.description,
                n_segments=scenario.n_segments, n_obstacles=len(scenario.request.obstacles),
                href=f"/v1/scenarios/{name}",
            ))
        return out

    def scenario(self, name: str) -> dict[str, Any]:
        """A built-in scenario as a request body (JSON-shaped, ready for overrides)."""
        names = convert.scenario_names()
        if name not in names:
            raise CommandError(f"404 Not Found: no scenario named {name!r} "
                               f"(built-in: {', '.join(names)})")
        return convert.load_scenario(name).request.model_dump(mode="json")

    def actuators(self) -> list[ActuatorSummary]:
        """What ``GET /v1/actuators`` lists."""
        return convert.builtin_actuators()

    def close(self) -> None:
        pass
