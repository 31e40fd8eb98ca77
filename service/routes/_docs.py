"""OpenAPI documentation of the error responses every route shares."""

from __future__ import annotations

from typing import Any

from api_schemas import Problem

RETRY_AFTER_HEADER = {
    "Retry-After": {
        "description": "Seconds to wait before retrying",
        "required": True,
        "schema": {"type": "integer", "minimum": 0},
    }
}

_DESCRIPTIONS = {
    400: "The body could not be read (not UTF-8 text)",
    404: "Not found",
    409: "Conflicts with the resource's state (a finished job cannot be cancelled)",
    413: "Request body over the server's limit",
    415: "Body is not application/json",
    422: "Invalid request, impossible problem, or over a server limit (errors lists the fields)",
    503: "Saturated (every worker busy, queue full) or the solve's worker was lost",
}


def problem_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """``responses=`` entries for these error codes; app.py moves their schema under
    ``application/problem+json``."""
    out: dict[int | str, dict[str, Any]] = {}
    for code in codes:
        entry: dict[str, Any] = {"model": Problem, "description": _DESCRIPTIONS[code]}
        if code == 503:
            entry["headers"] = RETRY_AFTER_HEADER
        out[code] = entry
    return out
