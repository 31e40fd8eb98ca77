"""``create_app()``: the FastAPI application, a thin adapter over ``solvers``.

Routers per resource under ``/v1`` (designs, jobs, sweeps, simulations, scenarios) plus health
checks at the root; exception handlers that turn every error into an RFC 9457 problem
document; the body size limit; stable operation ids (``{tag}-{function}``); an OpenAPI
document generated from ``api_schemas`` at ``/openapi.json`` with interactive docs at
``/docs``.
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI, Request
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse
from fastapi.routing import APIRoute
from fastapi_offline import FastAPIOffline

from service import convert
from service.middleware import BodySizeLimit
from service.problems import PROBLEM_MEDIA_TYPE, problem_response, register_handlers
from service.routes import (
    actuators,
    designs,
    exports,
    health,
    jobs,
    scenarios,
    simulations,
    sweeps,
    viewer,
)
from service.runtime import Runtime
from service.settings import Settings
from solvers.errors import ProblemError

API_VERSION = "1.0.0"


def _operation_id(route: APIRoute) -> str:
    # every API route has a tag; pages outside the schema (/docs, /viewer) may not
    return f"{route.tags[0] if route.tags else 'pages'}-{route.name}"


def _problem_media_types(schema: dict[str, Any]) -> dict[str, Any]:
    """Error responses are documented as what they are: ``application/problem+json``."""
    for path_item in schema.get("paths", {}).values():
        for operation in path_item.values():
            for code, response in operation.get("responses", {}).items():
                content = response.get("content")
                if code[:1] in ("4", "5") and content and "application/json" in content:
                    content[PROBLEM_MEDIA_TYPE] = content.pop("application/json")
    return schema


def create_app(settings: Settings | None = None) -> FastAPI:
    """The service application; ``settings`` default to the ``TENTACLE_*`` environment.

    The store and the worker pool are opened when the app starts (ASGI lifespan) and closed
    when it stops.
    """
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        runtime = Runtime.start(settings)
        app.state.runtime = runtime
        try:
            yield
        finally:
            await runtime.stop()

    # FastAPIOffline: /docs (Swagger UI) from assets shipped in that package, not from a CDN,
    # so the interactive docs work on a machine without internet access. No /redoc: ReDoc
    # still loads its logo from its CDN.
    app = FastAPIOffline(
        redoc_url=None,
        title="Magnetic tentacle design service",
        version=API_VERSION,
        summary="Design magnetisation and field sequences for soft magnetic continuum robots",
        description=(
            "SI units everywhere (field names carry the unit: metres, radians, tesla, A m^2). "
            "Errors are RFC 9457 `application/problem+json` documents that name the field "
            "and the fix. Segment 1 is the tip; joints and links are numbered from the "
            "insertion point. The repository's documentation explains every field: "
            "docs/wire-format.md (requests and responses, with units), docs/model.md "
            "(frames, numbering, the magnetisation's body frame), docs/metrics.md (the "
            "errors and the assessment) and docs/tutorial.md (from a planned path to a "
            "figure). A browser viewer is at [/viewer](/viewer)."
        ),
        lifespan=lifespan,
        generate_unique_id_function=_operation_id,
        # no spec validation badge: it would send the document to an online validator
        swagger_ui_parameters={"validatorUrl": None},
    )
    app.state.settings = settings

    for router in (designs.router, exports.router, jobs.router, sweeps.router, simulations.router,
                   scenarios.router, actuators.router):
        app.include_router(router, prefix="/v1")
    app.include_router(health.router)
    app.include_router(viewer.router)

    register_handlers(app, retry_after_s=settings.retry_after_s)

    async def _on_problem_error(request: Request, exc: Exception) -> JSONResponse:
        # a ProblemError that escaped the routes' own conversion is still the user's input
        assert isinstance(exc, ProblemError)
        p = convert.invalid_problem(exc)
        return problem_response(
            request, p.status, type=p.type, title=p.title, detail=p.detail, errors=p.errors
        )

    app.add_exception_handler(ProblemError, _on_problem_error)
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_body_bytes)

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = get_openapi(
                title=app.title,
                version=app.version,
                summary=app.summary,
                description=app.description,
                routes=app.routes,
            )
            app.openapi_schema = _problem_media_types(schema)
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app
