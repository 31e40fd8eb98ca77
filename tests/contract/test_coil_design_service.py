"""A coil-system design through the service (TestClient, a real worker process), judged
from outside (issue 19's targets): the returned currents turned into fields by an
independent magpylib model of the listed coils give the claimed ``field_at_links_t`` at
the claimed link centres to 1 %; every current keeps the listed current and power limits;
the insertion re-simulated with the returned commands reaches the claimed shapes to
0.01 mm; what is not designed yet is a 422 saying so.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

import magpylib as magpy
import numpy as np
import pytest
from fastapi.testclient import TestClient
from scipy.spatial.transform import Rotation
from small_service import small_client  # tests/contract/, the shared small service

from api_schemas import DesignRequest, DesignResponse
from service import convert

PATH = [[0.0, 0.0], [0.001, -0.014], [0.003, -0.028]]
BODY: dict[str, Any] = {
    "path": {"points_m": PATH},
    "tentacle": {"n_segments": 2},
    "actuation": {"max_field_t": 0.01, "source": {"kind": "builtin", "name": "eight_coil"}},
    "solver": {"starts": 1, "max_iterations": 30, "time_limit_s": 60},
    "compare_baseline": False,
}


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    with small_client(tmp_path_factory.mktemp("coils"), 60.0) as c:
        yield c


def _listed_coils(client: TestClient, name: str) -> dict[str, Any]:
    listed = client.get("/v1/actuators").json()
    actuators = listed["actuators"] if isinstance(listed, dict) else listed
    return next(a["source"] for a in actuators if a["name"] == name)


def _magpylib_field(source: dict[str, Any], currents: list[float], points3: np.ndarray):
    """B (N, 3) [T] of the wire's loops carrying ``currents``, one magpylib Circle each."""
    B = np.zeros((len(points3), 3))
    for coil, current in zip(source["coils"], currents, strict=True):
        normal = np.asarray(coil["normal"], dtype=float)
        rot = Rotation.align_vectors([normal / np.linalg.norm(normal)], [[0.0, 0.0, 1.0]])[0]
        loop = magpy.current.Circle(
            current=coil["turns"] * current,
            diameter=2 * coil["radius_m"],
            position=coil["center_m"],
            orientation=rot,
        )
        B += np.asarray(loop.getB(points3)).reshape(-1, 3)
    return B


@pytest.fixture(scope="module")
def designed(client: TestClient) -> DesignResponse:
    response = client.post("/v1/designs", json=BODY)
    assert response.status_code == 201, response.text
    return DesignResponse.model_validate_json(response.content)


def test_the_claimed_fields_are_the_listed_coils_fields_of_the_returned_currents(
    client: TestClient, designed: DesignResponse
) -> None:
    coils = _listed_coils(client, "eight_coil")
    commands = designed.actuation_commands
    assert commands is not None and [c.step for c in commands] == [1, 2]
    for shape, command in zip(designed.shapes, commands, strict=True):
        points = np.asarray(shape.points_m)
        centres = 0.5 * (points[:-1] + points[1:])
        truth = _magpylib_field(coils, command.currents_a, np.column_stack(
            [centres, np.zeros(len(centres))]))[:, :2]
        claimed = np.asarray(shape.field_at_links_t)
        assert claimed.shape == truth.shape
        err = np.linalg.norm(claimed - truth, axis=1)
        assert np.all(err <= 0.01 * np.linalg.norm(truth, axis=1)), shape.step
    # fields[].vector_t: the field at the tip link's centre
    for f, shape in zip(designed.fields, designed.shapes, strict=True):
        np.testing.assert_allclose(f.vector_t, shape.field_at_links_t[-1], rtol=1e-12)
    assert any("solved in the plane z = 0" in w for w in designed.warnings)
    assert any("out-of-plane field of up to" in w for w in designed.warnings)


def test_every_current_keeps_the_listed_limits(
    client: TestClient, designed: DesignResponse
) -> None:
    coils = _listed_coils(client, "eight_coil")
    R = np.array([c["resistance_ohm"] for c in coils["coils"]])
    assert designed.actuation_commands is not None
    for command in designed.actuation_commands:
        currents = np.asarray(command.currents_a)
        assert np.abs(currents).max() <= coils["max_current_a"] * (1 + 1e-6)
        assert float(R @ currents**2) <= coils["max_power_w"] * (1 + 1e-6)


def test_the_returned_commands_reach_the_claimed_shapes(designed: DesignResponse) -> None:
    from solvers.forward import insert

    problem = convert.to_problem(
        DesignRequest.model_validate_json(json.dumps(BODY)), max_segments=4
    )
    mu = np.array([m.vector_a_m2 for m in designed.magnetization])
    assert designed.actuation_commands is not None
    currents = np.array([c.currents_a for c in designed.actuation_commands])
    again = insert(problem.tentacle, problem.environment, mu, currents,
                   source=problem.source).shapes
    for claimed, redone in zip(designed.shapes, again, strict=True):
        np.testing.assert_allclose(redone.points, claimed.points_m, atol=1e-5)
        assert redone.stable and claimed.stable
    assert designed.assessment is not None and designed.assessment.stable


@pytest.mark.parametrize(
    ("change", "loc", "sentence"),
    [
        ({"validate": True}, ["body", "validate"], "validate (the rod check) is not available"),
        ({"robustness": {"samples": 4}}, ["body", "robustness"],
         "robustness report is not available with a field source"),
        ({"solver": {"starts": 1, "refine_on_rod": True}}, ["body", "solver", "refine_on_rod"],
         "refine_on_rod is not available"),
    ],
    ids=["validate", "robustness", "refine_on_rod"],
)
def test_what_is_not_designed_yet_is_a_422_saying_so(
    client: TestClient, change: dict[str, Any], loc: list[Any], sentence: str
) -> None:
    body = {**BODY, **change}
    response = client.post("/v1/designs", json=body)
    assert response.status_code == 422, response.text
    problem = response.json()
    assert sentence in problem["detail"]
    assert problem["errors"][0]["loc"] == loc


PATH_3D = [[0.0, 0.0, 0.0], [0.001, -0.014, 0.001], [0.003, -0.028, 0.003]]


def test_a_3d_coil_design_reaches_the_claimed_fields_and_shapes(client: TestClient) -> None:
    """A 3-D request with a coil system is designed (it was a 422): the claimed fields are
    the listed coils' at the claimed 3-D link centres to 1 %, every current keeps the
    limits, and the insertion re-simulated with the returned commands is the claim."""
    from solvers.forward import insert

    body = {**BODY, "path": {"points_m": PATH_3D}}
    response = client.post("/v1/designs", json=body)
    assert response.status_code == 201, response.text
    designed = DesignResponse.model_validate_json(response.content)
    coils = _listed_coils(client, "eight_coil")
    assert designed.actuation_commands is not None
    R = np.array([c["resistance_ohm"] for c in coils["coils"]])
    for shape, command in zip(designed.shapes, designed.actuation_commands, strict=True):
        points = np.asarray(shape.points_m)
        assert points.shape[1] == 3
        truth = _magpylib_field(coils, command.currents_a, 0.5 * (points[:-1] + points[1:]))
        claimed = np.asarray(shape.field_at_links_t)
        assert claimed.shape == truth.shape
        err = np.linalg.norm(claimed - truth, axis=1)
        assert np.all(err <= 0.01 * np.linalg.norm(truth, axis=1)), shape.step
        currents = np.asarray(command.currents_a)
        assert np.abs(currents).max() <= coils["max_current_a"] * (1 + 1e-6)
        assert float(R @ currents**2) <= coils["max_power_w"] * (1 + 1e-6)
    problem = convert.to_problem(DesignRequest.model_validate_json(json.dumps(body)),
                                 max_segments=4)
    mu = np.array([m.vector_a_m2 for m in designed.magnetization])
    currents = np.array([c.currents_a for c in designed.actuation_commands])
    again = insert(problem.tentacle, problem.environment, mu, currents,
                   source=problem.source).shapes
    for claimed, redone in zip(designed.shapes, again, strict=True):
        np.testing.assert_allclose(redone.points, claimed.points_m, atol=1e-5)
        assert redone.stable and claimed.stable
