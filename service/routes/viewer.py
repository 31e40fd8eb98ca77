"""``/viewer``: the browser viewer, static HTML, JavaScript and CSS shipped in the package.

No build step and nothing from a CDN: the page talks to this service's own API (``POST
/v1/designs``, ``GET /v1/designs/{id}`` and ``/request``, ``GET /v1/scenarios``) and draws
with SVG, a 3-D problem with WebGL (three.js, vendored as one file). ``/viewer?design={id}``
opens a stored design, ``/viewer?scenario={name}`` loads a built-in scenario's request. Not
part of the API's schema.
"""

from __future__ import annotations

from importlib import resources
from typing import Final

from fastapi import APIRouter
from fastapi.responses import Response

from service.problems import ProblemException

router = APIRouter(tags=["viewer"], include_in_schema=False)

# The files of the page, by name: only these are served (no directory listing, no paths).
_ASSETS: Final = {
    "viewer.js": "text/javascript; charset=utf-8",
    "viewer.css": "text/css; charset=utf-8",
    # the 3-D view and the kept library it draws with (three.js r160, MIT), vendored: offline
    "viewer3d.js": "text/javascript; charset=utf-8",
    "three.module.min.js": "text/javascript; charset=utf-8",
    "three-LICENSE.txt": "text/plain; charset=utf-8",
}
# the page is small and changes with the package: revalidate rather than cache for long
_CACHE: Final = {"Cache-Control": "no-cache"}


def _read(name: str) -> bytes:
    return (resources.files("service") / "static" / "viewer" / name).read_bytes()


@router.get("/viewer")
async def viewer_page() -> Response:
    """The viewer: draw or paste a path and obstacles, design, watch the insertion."""
    return Response(_read("index.html"), media_type="text/html; charset=utf-8", headers=_CACHE)


@router.get("/viewer/{asset}")
async def viewer_asset(asset: str) -> Response:
    """A script or style sheet of the viewer page."""
    media_type = _ASSETS.get(asset)
    if media_type is None:
        raise ProblemException(
            404, detail=f"no viewer file {asset!r}; the viewer is at /viewer"
        )
    return Response(_read(asset), media_type=media_type, headers=_CACHE)
