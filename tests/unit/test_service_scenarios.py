"""``/v1/scenarios`` serves solvers' built-in scenarios as ready requests, and a design of
each through the API is the library's design of the same problem."""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from api_schemas import DesignRequest, DesignResponse, ScenarioSummary
from service import Settings, convert, create_app
from solvers import scenarios
from solvers.design import design

NAMES = list(scenarios.list_scenarios())


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    settings = Settings(db_path=tmp_path_factory.mktemp("scenarios") / "d.sqlite3", workers=2)
    with TestClient(create_app(settings)) as c:
        yield c


def test_listing_names_every_builtin_scenario(client: TestClient) -> None:
    r = client.get("/v1/scenarios")
    assert r.status_code == 200
    items = [ScenarioSummary.model_validate(x) for x in r.json()]
    assert [s.name for s in items] == NAMES and NAMES
    for s in items:
        assert s.href == f"/v1/scenarios/{s.name}"


@pytest.mark.parametrize("name", NAMES)
def test_each_scenario_is_a_ready_design_request(client: TestClient, name: str) -> None:
    r = client.get(f"/v1/scenarios/{name}")
    assert r.status_code == 200, r.text
    served = DesignRequest.model_validate_json(r.content)
    raw = {k: v for k, v in scenarios.load_scenario(name).items()
           if k not in ("name", "title", "description")}
    assert served == DesignRequest.model_validate_json(json.dumps(raw))


def test_unknown_scenario_is_404(client: TestClient) -> None:
    r = client.get("/v1/scenarios/no-such-scenario")
    assert r.status_code == 404
    assert r.headers["content-type"] == "application/problem+json"


def _quick(request: dict[str, Any], seed: int) -> dict[str, Any]:
    # few starts and iterations, and no time limit in practice, so that the run is short
    # and deterministic (a time limit would cut the two runs at different points)
    return {**request, "solver": {**request.get("solver", {}), "starts": 1,
                                  "max_iterations": 15, "time_limit_s": 600.0, "seed": seed}}


@pytest.mark.parametrize("name", NAMES)
def test_design_of_each_scenario_through_the_api_matches_the_library(
    client: TestClient, name: str
) -> None:
    body = _quick(client.get(f"/v1/scenarios/{name}").json(), seed=1)
    r = client.post("/v1/designs", json=body)
    assert r.status_code == 201, r.text
    served = DesignResponse.model_validate_json(r.content)

    request = DesignRequest.model_validate_json(json.dumps(body))
    problem = convert.to_problem(request, max_segments=64)
    options, _, _ = convert.to_options(request.solver, convert.SolverCaps(64, 10_000, 3600.0))
    library = design(problem, options)

    assert served.status == library.status.value
    np.testing.assert_allclose([m.vector_a_m2 for m in served.magnetization],
                               library.magnetization, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose([f.vector_t for f in served.fields], library.fields,
                               rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(served.metrics.shape_rms_x_m, library.metrics.shape_rms_x,
                               rtol=1e-9, atol=1e-15)
    for shape, ref in zip(served.shapes, library.shapes, strict=True):
        np.testing.assert_allclose(shape.points_m, ref.points, rtol=1e-9, atol=1e-15)
