"""The REST service: a thin FastAPI adapter over ``solvers`` speaking ``api_schemas``.

``create_app(settings)`` builds the ASGI app; ``run(host, port, db, workers)`` serves it
with uvicorn (``serve`` and ``cli_serve`` are the same function; ``tentacle serve``
calls it).
"""

from service.app import create_app
from service.server import cli_serve, run, serve
from service.settings import Settings

__all__ = ["Settings", "cli_serve", "create_app", "run", "serve"]
