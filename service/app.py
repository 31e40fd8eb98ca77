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

from service import convert
from service.middleware import BodySizeLimit
from service.problems import PROBLEM_MEDIA_TYPE, problem_response, register_handlers
from service.routes import designs, health, jobs, scenarios, simulations, sweeps
from service.runtime import Runtime
from service.settings import Settings
from solvers.errors import ProblemError

API_VERSION = "1.0.0"


def _operation_id(route: APIRoute) -> str:
    return f"{route.tags[0]}-{route.name}"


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

    app = FastAPI(
        title="Magnetic tentacle design service",
        version=API_VERSION,
        summary="Design magnetisation and field sequences for soft magnetic continuum robots",
        description=(
            "SI units everywhere (field names carry the unit). Errors are RFC 9457 "
            "`application/problem+json` documents. See DESIGN.md §6 for the wire format."
        ),
        lifespan=lifespan,
        generate_unique_id_function=_operation_id,
    )
    app.state.settings = settings

    for router in (designs.router, jobs.router, sweeps.router, simulations.router,
                   scenarios.router):
        app.include_router(router, prefix="/v1")
    app.include_router(health.router)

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
