"""The server's configurable limits on request sizes (settings; tighter than the contract's).

The contract (``api_schemas``) already bounds every list; these checks apply the server's
own, possibly smaller, limits and answer 422 with the offending field's location.
"""

from __future__ import annotations

from fastapi import Request

from api_schemas import (
    MAX_LINKS_PER_SEGMENT,
    AnglesPath,
    DesignRequest,
    FieldError,
    PathSpec,
    SimulationRequest,
)
from service.problems import LIMIT_EXCEEDED, UNSUPPORTED_MEDIA_TYPE, ProblemException
from service.settings import Settings


def _check_path(path: PathSpec | None, settings: Settings, errors: list[FieldError]) -> None:
    if path is None:
        return
    if isinstance(path, AnglesPath):
        limit = min(settings.max_segments * MAX_LINKS_PER_SEGMENT, settings.max_links)
        if len(path.joint_angles_rad) > limit:
            errors.append(
                FieldError(
                    loc=["body", "path", "joint_angles_rad"],
                    msg=f"at most {limit} joint angles on this server",
                    type="limit_exceeded",
                )
            )
    elif len(path.points_m) > settings.max_path_points:
        errors.append(
            FieldError(
                loc=["body", "path", "points_m"],
                msg=f"at most {settings.max_path_points} path points on this server",
                type="limit_exceeded",
            )
        )


def check_limits(body: DesignRequest | SimulationRequest, settings: Settings) -> None:
    """Raise ProblemException (422, every violation listed) if the body exceeds a limit."""
    errors: list[FieldError] = []
    _check_path(body.path, settings, errors)
    if len(body.obstacles) > settings.max_obstacles:
        errors.append(
            FieldError(
                loc=["body", "obstacles"],
                msg=f"at most {settings.max_obstacles} obstacles on this server",
                type="limit_exceeded",
            )
        )
    n = body.tentacle.n_segments
    if n is not None and n > settings.max_segments:
        errors.append(
            FieldError(
                loc=["body", "tentacle", "n_segments"],
                msg=f"at most {settings.max_segments} segments on this server",
                type="limit_exceeded",
            )
        )
    if n is not None and n * body.tentacle.links_per_segment > settings.max_links:
        errors.append(
            FieldError(
                loc=["body", "tentacle", "links_per_segment"],
                msg=f"at most {settings.max_links} links (n_segments * links_per_segment) "
                "on this server",
                type="limit_exceeded",
            )
        )
    if errors:
        raise ProblemException(
            422,
            type=LIMIT_EXCEEDED,
            title="Server limit exceeded",
            detail="; ".join(f"{'.'.join(map(str, e.loc[1:]))}: {e.msg}" for e in errors),
            errors=errors,
        )


def require_json(request: Request) -> None:
    """Dependency of every route with a body: the body must be JSON (415 otherwise).

    FastAPI would read a form or a text body as bytes and fail schema validation with a
    confusing 422; a wrong media type deserves its own answer.
    """
    content_type = request.headers.get("content-type", "")
    media = content_type.split(";", 1)[0].strip().lower()
    if media == "application/json" or (
        media.startswith("application/") and media.endswith("+json")
    ):
        return
    raise ProblemException(
        415,
        type=UNSUPPORTED_MEDIA_TYPE,
        title="Unsupported Media Type",
        detail=(
            f"send the body as JSON with Content-Type: application/json (got "
            f"{content_type or 'no Content-Type'})"
        ),
    )
