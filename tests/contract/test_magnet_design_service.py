"""A design with the built-in arm-held magnets through the service (TestClient, a real worker
process), judged from outside (issue 19's targets): the returned poses turned into fields by
magpylib cylinders built here from ``GET /v1/actuators``'s description give the claimed
``field_at_links_t`` at the claimed link centres to 1 %; every pose lies in its listed
workspace box and keeps ``max_pose_change``; the insertion re-simulated by
``POST /v1/simulations`` with the returned poses reaches the claimed shapes to 0.01 mm; a
3-D request is designed in 3-D and judged the same way; refine_on_rod is a 422 saying so.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import magpylib as magpy
import numpy as np
import pytest
from fastapi.testclient import TestClient
from scipy.spatial.transform import Rotation
from small_service import small_client  # tests/contract/, the shared small service

from api_schemas import DesignResponse, SimulationResponse

PATH = [[0.0, 0.0], [0.001, -0.014], [0.003, -0.028]]
CHANGE = {"position_m": 0.02, "angle_rad": 0.5}
SOURCE = {"kind": "builtin", "name": "dual_magnet"}
BODY: dict[str, Any] = {
    "path": {"points_m": PATH},
    "tentacle": {"n_segments": 2},
    "actuation": {"max_field_t": 0.01, "source": SOURCE, "max_pose_change": CHANGE},
    "solver": {"starts": 1, "max_iterations": 20, "time_limit_s": 120},
    "compare_baseline": False,
}


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    with small_client(tmp_path_factory.mktemp("magnets"), 120.0) as c:
        yield c


@pytest.fixture(scope="module")
def designed(client: TestClient) -> DesignResponse:
    response = client.post("/v1/designs", json=BODY)
    assert response.status_code == 201, response.text
    return DesignResponse.model_validate_json(response.content)


def _listed_magnets(client: TestClient) -> list[dict[str, Any]]:
    listed = client.get("/v1/actuators").json()
    actuators = listed["actuators"] if isinstance(listed, dict) else listed
    return next(a["source"] for a in actuators if a["name"] == "dual_magnet")["magnets"]


def _magpylib_field(magnets: list[dict[str, Any]], poses: list[Any], points3: np.ndarray):
    B = np.zeros((len(points3), 3))
    for magnet, pose in zip(magnets, poses, strict=True):
        assert magnet["shape"] == "cylinder"
        w, x, y, z = pose.orientation
        body = magpy.magnet.Cylinder(
            polarization=(0.0, 0.0, magnet["remanence_t"]),
            dimension=tuple(magnet["dimensions_m"]),
            position=tuple(pose.position_m),
            orientation=Rotation.from_quat([x, y, z, w]),
        )
        B += np.asarray(body.getB(points3)).reshape(-1, 3)
    return B


def _assert_within_limits(commands: list[Any], magnets: list[dict[str, Any]]) -> None:
    """Every returned pose inside its magnet's listed workspace box, and every step's move
    and turn within CHANGE, measured from the poses (scipy rotations)."""
    for k, command in enumerate(commands):
        for i, (pose, magnet) in enumerate(zip(command.magnets, magnets, strict=True)):
            p = np.asarray(pose.position_m)
            assert np.all(p >= np.asarray(magnet["workspace"]["min_m"]) - 1e-9)
            assert np.all(p <= np.asarray(magnet["workspace"]["max_m"]) + 1e-9)
            if k == 0:
                continue
            before = commands[k - 1].magnets[i]
            assert np.linalg.norm(p - np.asarray(before.position_m)) <= CHANGE["position_m"] + 1e-9
            q0, q1 = (np.roll(np.asarray(q), -1) for q in (before.orientation, pose.orientation))
            turn = (Rotation.from_quat(q1) * Rotation.from_quat(q0).inv()).magnitude()
            assert turn <= CHANGE["angle_rad"] + 1e-6


def test_the_claimed_fields_are_the_listed_magnets_fields_at_the_returned_poses(
    client: TestClient, designed: DesignResponse
) -> None:
    magnets = _listed_magnets(client)
    commands = designed.actuation_commands
    assert commands is not None and [c.step for c in commands] == [1, 2]
    for shape, command in zip(designed.shapes, commands, strict=True):
        points = np.asarray(shape.points_m)
        centres = 0.5 * (points[:-1] + points[1:])
        truth = _magpylib_field(magnets, command.magnets,
                                np.column_stack([centres, np.zeros(len(centres))]))
        claimed = np.asarray(shape.field_at_links_t)
        err = np.linalg.norm(claimed - truth[:, :2], axis=1)
        assert np.all(err <= 0.01 * np.linalg.norm(truth, axis=1)), shape.step
        assert np.linalg.norm(truth, axis=1).max() <= 0.01 * (1 + 1e-6)
    for f, shape in zip(designed.fields, designed.shapes, strict=True):
        np.testing.assert_allclose(f.vector_t, shape.field_at_links_t[-1], rtol=1e-12)
    assert any(w.startswith("Designed for the permanent magnets") for w in designed.warnings)


def test_every_pose_keeps_its_box_and_the_step_limits(
    client: TestClient, designed: DesignResponse
) -> None:
    commands = designed.actuation_commands
    assert commands is not None
    _assert_within_limits(commands, _listed_magnets(client))


def test_the_returned_poses_reach_the_claimed_shapes(
    client: TestClient, designed: DesignResponse
) -> None:
    assert designed.actuation_commands is not None
    body = {
        "tentacle": BODY["tentacle"],
        "magnetization": {
            "mode": "fixed", "vectors_a_m2": [m.vector_a_m2 for m in designed.magnetization]
        },
        "actuation": {"source": SOURCE},
        "actuation_commands": [c.model_dump(mode="json") for c in designed.actuation_commands],
    }
    r = client.post("/v1/simulations", json=body)
    assert r.status_code == 200, r.text
    sim = SimulationResponse.model_validate_json(r.content)
    for claimed, redone in zip(designed.shapes, sim.shapes, strict=True):
        np.testing.assert_allclose(redone.points_m, claimed.points_m, atol=1e-5)
        assert redone.stable and claimed.stable
    assert designed.assessment is not None and designed.assessment.admissible


PATH_3D = [[0.0, 0.0, 0.0], [0.001, -0.014, 0.001], [0.003, -0.028, 0.003]]


@pytest.fixture(scope="module")
def designed_3d(client: TestClient) -> DesignResponse:
    response = client.post("/v1/designs", json={**BODY, "path": {"points_m": PATH_3D}})
    assert response.status_code == 201, response.text
    return DesignResponse.model_validate_json(response.content)


def test_a_3d_magnet_design_reaches_its_claims_from_outside(
    client: TestClient, designed_3d: DesignResponse
) -> None:
    # was a 422 at actuation.source ("3-D magnet-pose designs are not available yet")
    magnets = _listed_magnets(client)
    commands = designed_3d.actuation_commands
    assert commands is not None and [c.step for c in commands] == [1, 2]
    for shape, command in zip(designed_3d.shapes, commands, strict=True):
        points = np.asarray(shape.points_m)
        assert points.shape[1] == 3 and shape.frames is not None
        truth = _magpylib_field(magnets, command.magnets, 0.5 * (points[:-1] + points[1:]))
        claimed = np.asarray(shape.field_at_links_t)
        assert claimed.shape == truth.shape
        err = np.linalg.norm(claimed - truth, axis=1)
        assert np.all(err <= 0.01 * np.linalg.norm(truth, axis=1)), shape.step
        assert np.linalg.norm(truth, axis=1).max() <= 0.01 * (1 + 1e-6)
    _assert_within_limits(commands, magnets)
    assert len(designed_3d.magnetization[0].vector_a_m2) == 3
    body = {
        "tentacle": BODY["tentacle"],
        "magnetization": {
            "mode": "fixed", "vectors_a_m2": [m.vector_a_m2 for m in designed_3d.magnetization]
        },
        "actuation": {"source": SOURCE},
        "actuation_commands": [c.model_dump(mode="json") for c in commands],
    }
    r = client.post("/v1/simulations", json=body)
    assert r.status_code == 200, r.text
    sim = SimulationResponse.model_validate_json(r.content)
    for claimed, redone in zip(designed_3d.shapes, sim.shapes, strict=True):
        np.testing.assert_allclose(redone.points_m, claimed.points_m, atol=1e-5)
        assert redone.stable and claimed.stable
    assert designed_3d.assessment is not None and designed_3d.assessment.admissible


def test_a_3d_magnet_design_on_the_rod_is_a_422_saying_so(client: TestClient) -> None:
    body = {**BODY, "path": {"points_m": PATH_3D},
            "solver": {**BODY["solver"], "refine_on_rod": True}}
    response = client.post("/v1/designs", json=body)
    assert response.status_code == 422, response.text
    problem = response.json()
    assert "refine_on_rod" in problem["detail"]
    assert problem["errors"][0]["loc"] == ["body", "solver", "refine_on_rod"]
