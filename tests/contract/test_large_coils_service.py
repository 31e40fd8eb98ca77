"""The clinical-scale built-in coil system ``eight_coil_large`` through the service: listed
at ``GET /v1/actuators`` with its description and geometry, and a design request naming it
answers 201 with currents whose fields (an independent magpylib model of the listed coils)
are the claimed ones to 1 % and keep the listed limits.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from small_service import small_client  # tests/contract/, the shared small service
from test_coil_design_service import BODY, _listed_coils, _magpylib_field

from api_schemas import DesignResponse
from solvers import actuators

LARGE = "eight_coil_large"


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    with small_client(tmp_path_factory.mktemp("large_coils"), 60.0) as c:
        yield c


def test_the_large_system_is_listed_with_its_description_and_geometry(client: TestClient):
    response = client.get("/v1/actuators")
    assert response.status_code == 200, response.text
    listed = {a["name"]: a for a in response.json()}
    assert {LARGE, LARGE + "_dipoles", "eight_coil"} <= set(listed)
    entry = listed[LARGE]
    assert entry["description"] == actuators.builtin()[LARGE][0]
    assert "0.2 m" in entry["description"] and "300 mm" in entry["description"]
    source = entry["source"]
    assert source["kind"] == "coils" and len(source["coils"]) == 8
    assert (source["max_current_a"], source["max_power_w"]) == (45.0, 12000.0)
    centre = np.array([0.0, -0.1, 0.0])  # docs/sources.md: 100 mm below the insertion point
    for coil in source["coils"]:
        r = np.asarray(coil["center_m"]) - centre
        assert np.linalg.norm(r) == pytest.approx(0.3, abs=1e-12)
        np.testing.assert_allclose(coil["normal"], -r / np.linalg.norm(r), atol=1e-12)
        assert (coil["radius_m"], coil["turns"]) == (0.1, 1000)


def test_a_design_naming_it_keeps_its_limits_and_claims_its_fields(client: TestClient):
    body: dict[str, Any] = {
        **BODY, "actuation": {"max_field_t": 0.01, "source": {"kind": "builtin", "name": LARGE}},
    }
    response = client.post("/v1/designs", json=body)
    assert response.status_code == 201, response.text
    designed = DesignResponse.model_validate_json(response.content)
    coils = _listed_coils(client, LARGE)
    R = np.array([c["resistance_ohm"] for c in coils["coils"]])
    assert designed.actuation_commands is not None
    assert len(designed.actuation_commands) == len(designed.shapes) == 2
    for shape, command in zip(designed.shapes, designed.actuation_commands, strict=True):
        points = np.asarray(shape.points_m)
        centres = 0.5 * (points[:-1] + points[1:])
        truth = _magpylib_field(coils, command.currents_a,
                                np.column_stack([centres, np.zeros(len(centres))]))
        claimed = np.asarray(shape.field_at_links_t)
        err = np.linalg.norm(claimed - truth[:, :2], axis=1)
        assert np.all(err <= 0.01 * np.linalg.norm(truth[:, :2], axis=1)), shape.step
        # the request's field limit, on the whole 3-D field at every link centre
        assert np.linalg.norm(truth, axis=1).max() <= 0.01 * (1 + 1e-6)
        currents = np.asarray(command.currents_a)
        assert np.abs(currents).max() <= coils["max_current_a"] * (1 + 1e-6)
        assert float(R @ currents**2) <= coils["max_power_w"] * (1 + 1e-6)
    assert designed.assessment is not None and designed.assessment.stable
