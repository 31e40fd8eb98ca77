"""3-D through the service (TestClient, real worker processes): the problem document of a
mixed-dimension request, GET /v1/actuators, POST /v1/simulations in 3-D checked against
kinematics and mechanics worked out here, and a 3-D design end to end."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from small_service import small_client  # tests/contract/, the shared small service

from api_schemas import DesignResponse, Problem, SimulationResponse

LINK_M = 0.007  # [m] default segment 14 mm at the default 2 links per segment


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    with small_client(tmp_path_factory.mktemp("wire3d"), 60.0) as c:
        yield c


def _rotation(phi: np.ndarray) -> np.ndarray:
    """exp([phi]x) by Rodrigues' formula (written out here, not the solvers')."""
    angle = float(np.linalg.norm(phi))
    if angle < 1e-300:
        return np.eye(3)
    k = phi / angle
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def test_mixed_dimensions_answer_a_problem_document_naming_the_vector(
    client: TestClient,
) -> None:
    body = {"path": {"points_m": [[0.0, 0.0, 0.0], [0.0, -0.014, 0.0], [0.0, -0.028, 0.0]]},
            "environment": {"gravity_m_per_s2": [0.0, -9.81]}}
    response = client.post("/v1/designs", json=body)
    assert response.status_code == 422
    assert response.headers["content-type"] == "application/problem+json"
    problem = Problem.model_validate_json(response.content)
    assert problem.errors is not None
    assert problem.errors[0].loc == ["body", "environment", "gravity_m_per_s2"]
    assert problem.errors[0].type == "dimension_mismatch"
    assert "environment.gravity_m_per_s2" in (problem.detail or "")


def test_actuators_are_listed(client: TestClient) -> None:
    response = client.get("/v1/actuators")
    assert response.status_code == 200, response.text
    listed = response.json()
    kinds = {a["source"]["kind"] for a in listed}
    assert {"coils", "permanent_magnets"} <= kinds
    for actuator in listed:  # each source is a valid actuation.source as it is
        body = {"path": {"points_m": [[0.0, 0.0], [0.0, -0.028]]},
                "actuation": {"source": actuator["source"]}, "tentacle": {"n_segments": 0}}
        r = client.post("/v1/designs", json=body)  # n_segments 0: a 422 of that field only
        errors = r.json()["errors"]
        assert [e["loc"] for e in errors] == [["body", "tentacle", "n_segments"]], errors


def _simulate(client: TestClient, body: dict[str, Any]) -> SimulationResponse:
    response = client.post("/v1/simulations", json=body)
    assert response.status_code == 200, response.text
    return SimulationResponse.model_validate_json(response.content)


def test_a_3d_simulation_is_consistent_kinematics(client: TestClient) -> None:
    """Frames compose the joint rotations (R_j = R_{j-1} exp([phi_j]x)), and each link runs
    one link length along R_j e_ins: the response's three descriptions of the shape agree."""
    result = _simulate(client, {
        "magnetization": {"mode": "fixed", "vectors_a_m2": [[0.0015, -0.001, 0.0005],
                                                            [0.0, -0.0018, 0.0004]]},
        "fields_t": [[0.004, 0.0, 0.003], [0.002, -0.001, -0.004]],
    })
    e_ins = np.array([0.0, -1.0, 0.0])
    assert len(result.shapes) == 2
    for shape in result.shapes:
        assert shape.frames is not None and shape.joint_rotations_rad is not None
        points = np.array(shape.points_m)
        assert points.shape[1] == 3
        R = np.eye(3)
        for j, (phi, q) in enumerate(zip(shape.joint_rotations_rad, shape.frames, strict=True)):
            R = R @ _rotation(np.array(phi))
            assert abs(np.linalg.norm(q) - 1.0) < 1e-12
            np.testing.assert_allclose(_matrix(np.array(q)), R, atol=1e-10)
            np.testing.assert_allclose(points[j + 1] - points[j], LINK_M * R @ e_ins, atol=1e-12)
        assert shape.joint_angles_rad == [p[2] for p in shape.joint_rotations_rad]
    assert result.shapes[-1].stable
    assert np.abs(np.array(result.shapes[-1].points_m)[:, 2]).max() > 1e-4  # out of the plane


def test_one_link_turns_in_the_plane_of_its_axis_and_the_field(client: TestClient) -> None:
    """Without gravity, an axially magnetised link feels the torque m x B about
    e_ins x B only: it bends in the plane of e_ins and B, towards B, and does not twist."""
    B = np.array([0.006, 0.0, 0.008])
    result = _simulate(client, {
        "magnetization": {"mode": "axial"}, "fields_t": [B.tolist()],
        "tentacle": {"links_per_segment": 1},
        "environment": {"gravity_m_per_s2": [0.0, 0.0, 0.0]},
    })
    (shape,) = result.shapes
    e_ins = np.array([0.0, -1.0, 0.0])
    d = np.diff(np.array(shape.points_m), axis=0)[0] / 0.014
    axis = np.cross(e_ins, B)
    assert abs(d @ axis) < 1e-10 * np.linalg.norm(axis)
    assert d @ B / np.linalg.norm(B) > e_ins @ B / np.linalg.norm(B) + 0.05
    phi = np.array(shape.joint_rotations_rad[0])
    assert abs(phi @ e_ins) < 1e-10  # no torsion
    np.testing.assert_allclose(np.cross(phi, axis), 0.0, atol=1e-12)


def test_a_3d_simulation_in_the_plane_is_the_planar_one(client: TestClient) -> None:
    """Sent with 3 components, a planar load gives the planar shapes (§8: the 3-D engine
    restricted to the plane is the planar engine), in joint_angles_rad and points."""
    planar = _simulate(client, {"magnetization": {"mode": "axial"},
                                "fields_t": [[0.004, 0.001], [0.006, -0.002]]})
    spatial = _simulate(client, {"magnetization": {"mode": "axial"},
                                 "fields_t": [[0.004, 0.001, 0.0], [0.006, -0.002, 0.0]]})
    for a, b in zip(planar.shapes, spatial.shapes, strict=True):
        np.testing.assert_allclose(b.joint_angles_rad, a.joint_angles_rad, atol=1e-9)
        pa, pb = np.array(a.points_m), np.array(b.points_m)
        np.testing.assert_allclose(pb[:, :2], pa, atol=1e-11)
        np.testing.assert_allclose(pb[:, 2], 0.0, atol=1e-12)
    assert planar.shapes[0].frames is None


def test_a_3d_design_end_to_end(client: TestClient) -> None:
    """A short out-of-plane path in a lumen: a 3-D response whose shapes re-simulated
    through /v1/simulations (the returned magnetisation and fields) are the claimed ones."""
    path = [[0.0, 0.0, 0.0], [0.0015, -0.0138, 0.001], [0.0045, -0.0272, 0.003]]
    body = {"path": {"points_m": path}, "tentacle": {"n_segments": 2},
            "obstacles": [{"lumen": {"centerline_m": path, "radius_m": 0.004}}],
            "solver": {"starts": 1, "max_iterations": 30, "time_limit_s": 60},
            "compare_baseline": False}
    response = client.post("/v1/designs", json=body)
    assert response.status_code == 201, response.text
    result = DesignResponse.model_validate_json(response.content)
    assert len(result.magnetization[0].vector_a_m2) == 3
    assert result.metrics.shape_rms_x_m is None and result.metrics.shape_rms_m is not None
    assert len(result.desired.points_m[0]) == 3 and result.desired.joint_rotations_rad
    again = _simulate(client, {
        "magnetization": {"mode": "fixed",
                          "vectors_a_m2": [list(m.vector_a_m2) for m in result.magnetization]},
        "fields_t": [list(f.vector_t) for f in result.fields],
        "tentacle": {"n_segments": 2},
        "obstacles": body["obstacles"],
    })
    for claimed, redone in zip(result.shapes, again.shapes, strict=True):
        assert claimed.frames is not None
        np.testing.assert_allclose(redone.points_m, claimed.points_m, atol=1e-8)


def test_the_client_speaks_3d(client: TestClient) -> None:
    """The Python client's typed models carry a 3-D simulation and the actuator list."""
    import client as api_client
    from api_schemas import SimulationRequest
    from client.geometry import points_path

    with api_client.DesignClient("http://testserver", http_client=client) as api:
        request = SimulationRequest.model_validate({
            "magnetization": {"mode": "axial"}, "fields_t": [[0.004, 0.0, 0.003]],
            "path": points_path([[0.0, 0.0, 0.0], [0.002, -0.0138, 0.0015]]).model_dump(),
            "tentacle": {"links_per_segment": 1},
        })
        result = api.simulate(request)
        assert result.shapes[0].frames is not None and len(result.shapes[0].points_m[0]) == 3
        assert result.metrics is not None and result.metrics.tip_rms_x_m is None
        assert result.desired is not None and result.desired.joint_rotations_rad is not None
        listed = api.actuators()
        assert {a.source.kind for a in listed} >= {"coils", "permanent_magnets"}
