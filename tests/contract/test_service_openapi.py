"""Schemathesis against the app's own OpenAPI document: every operation, generated inputs.

Checks: no 5xx, every status code, content type, header and body as documented, and every
error body an RFC 9457 problem document. Bounded for CI: few examples per operation, and a
server that caps solves hard (one start, a few iterations, 1 s) and allows small problems
only, so a generated design that happens to be valid is still quick.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.python import asgi
from schemathesis.specs.openapi.checks import (
    negative_data_rejection,
    positive_data_acceptance,
)

from api_schemas import Problem
from service import Settings, create_app

_DB = Path(tempfile.mkdtemp(prefix="tentacle-contract-")) / "designs.sqlite3"
APP = create_app(
    Settings(
        db_path=_DB,
        workers=2,
        max_queue=32,
        max_time_limit_s=1.0,
        max_starts=1,
        max_iterations=5,
        max_segments=4,
        max_links=16,
        # a generated design may be the first of its size: its subproblem compiles in the
        # request (seconds on a slow machine), past the 1 s limit, and must not be killed
        solve_grace_s=15.0,
    )
)
schema = schemathesis.openapi.from_asgi("/openapi.json", APP)


@pytest.fixture(scope="module", autouse=True)
def _stop_app() -> Iterator[None]:
    """Schemathesis starts the app's lifespan on first use; stop it (the worker pool) after."""
    yield
    asgi.shutdown_lifespans()


@schemathesis.check
def problem_json_on_errors(ctx: schemathesis.CheckContext, response: schemathesis.Response,
                           case: schemathesis.Case) -> bool | None:
    """Every 4xx/5xx is application/problem+json with a consistent status."""
    if response.status_code < 400:
        return None
    content_type = response.headers.get("content-type", [""])[0]
    assert content_type == "application/problem+json", content_type
    problem = Problem.model_validate_json(response.content)
    assert problem.status == response.status_code
    assert problem.title
    assert "Traceback" not in response.text
    return True


@schema.parametrize()
@settings(
    max_examples=25,
    deadline=None,
    database=None,
    suppress_health_check=list(HealthCheck),
)
def test_every_operation_conforms_to_its_documentation(case: schemathesis.Case) -> None:
    # positive_data_acceptance is left out on purpose: a schema-valid request may still be an
    # impossible problem (a path shorter than one segment, or one not starting at the
    # insertion point), which JSON Schema cannot express and the service answers with 422
    response = case.call()
    deadline = time.monotonic() + 120
    while case.path == "/readyz" and response.status_code == 503 and time.monotonic() < deadline:
        # documented: not ready while the workers warm up; then the ready answer is checked
        time.sleep(0.2)
        response = case.call()
    excluded = [positive_data_acceptance]
    if response.status_code == 413:
        # a body over the server's size limit is rejected before it is read, which is a
        # rejection of negative data too (schemathesis does not count 413 as one)
        excluded.append(negative_data_rejection)
    case.validate_response(
        response, additional_checks=[problem_json_on_errors], excluded_checks=excluded
    )
