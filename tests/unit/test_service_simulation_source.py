"""POST /v1/simulations with an actuation.source (DESIGN.md §9): commands per step in, the
field at every link out, checked against an independent magpylib evaluation of the coils."""

from __future__ import annotations

from collections.abc import Iterator

import magpylib
import numpy as np
import pytest
from fastapi.testclient import TestClient
from scipy.spatial.transform import Rotation

from api_schemas import EnvironmentSpec, Problem, SimulationResponse, TentacleSpec
from service import Settings, create_app
from service.convert import to_environment, to_tentacle
from solvers.forward import insert
from solvers.model import axial_magnetization
from solvers.sources import Coils, LoopCoil

# two loops beside the tentacle (it hangs from the origin along -y, 2 x 14 mm): their field
# varies by tens of per cent along it, so gradients matter
COILS = [
    {"center_m": [0.04, -0.02, 0.0], "normal": [-1.0, 0.0, 0.0], "radius_m": 0.02,
     "turns": 200, "resistance_ohm": 2.0},
    {"center_m": [0.0, -0.06, 0.0], "normal": [0.0, 1.0, 0.0], "radius_m": 0.025,
     "turns": 150, "resistance_ohm": 3.0},
]
CURRENTS = [[2.0, -1.0], [4.0, -3.0]]


def coil_source(**extra: object) -> dict[str, object]:
    return {"kind": "coils", "coils": COILS, "max_current_a": 10.0, **extra}


def body(source: dict[str, object], commands: list[dict[str, object]], **extra: object) -> dict:
    return {
        "magnetization": {"mode": "axial"},
        "actuation": {"source": source},
        "actuation_commands": commands,
        **extra,
    }


def coil_commands(currents: list[list[float]]) -> list[dict[str, object]]:
    return [{"step": k + 1, "currents_a": c} for k, c in enumerate(currents)]


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    settings = Settings(db_path=tmp_path_factory.mktemp("sim") / "d.sqlite3", workers=1,
                        max_queue=4, max_time_limit_s=5.0)
    with TestClient(create_app(settings)) as c:
        yield c


def magpylib_field(points: np.ndarray, currents: list[float]) -> np.ndarray:
    """B (M, 3) [T] of COILS at ``currents`` built here from the request's geometry."""
    loops = []
    for coil, current in zip(COILS, currents, strict=True):
        normal = np.asarray(coil["normal"]) / np.linalg.norm(coil["normal"])
        # a Circle's axis is its local z: rotate z onto the coil's normal
        rot, _ = Rotation.align_vectors([normal], [[0.0, 0.0, 1.0]])
        loops.append(magpylib.current.Circle(
            current=current * coil["turns"], diameter=2 * coil["radius_m"],
            position=coil["center_m"], orientation=rot))
    return np.asarray(magpylib.getB(loops, points, sumup=True)).reshape(-1, 3)


def test_coil_simulation_fields_match_magpylib_and_shapes_are_insert_equilibria(
    client: TestClient,
) -> None:
    r = client.post("/v1/simulations", json=body(coil_source(), coil_commands(CURRENTS)))
    assert r.status_code == 200, r.text
    sim = SimulationResponse.model_validate_json(r.content)
    assert len(sim.shapes) == 2
    for shape, currents, field in zip(sim.shapes, CURRENTS, sim.fields, strict=True):
        p = np.asarray(shape.points_m)
        centres = 0.5 * (p[1:] + p[:-1])
        expected = magpylib_field(np.column_stack([centres, np.zeros(len(centres))]), currents)
        got = np.asarray(shape.field_at_links_t)
        assert got.shape == (len(centres), 2)
        scale = np.linalg.norm(expected[:, :2], axis=1)
        assert np.all(scale > 1e-4)  # a real field, not zeros matching zeros
        assert np.all(np.linalg.norm(got - expected[:, :2], axis=1) <= 0.01 * scale)
        # fields[].vector_t is the field at the tip link's centre (the last link)
        np.testing.assert_allclose(field.vector_t, got[-1], rtol=1e-12)
    # the field is not uniform along the tentacle: the gradients are in play
    last = np.asarray(sim.shapes[-1].field_at_links_t)
    assert np.linalg.norm(last[0] - last[-1]) > 0.1 * np.linalg.norm(last[-1])
    # the planar request says what the plane z = 0 leaves out
    assert any("plane z = 0" in w and "mT" in w for w in sim.warnings), sim.warnings

    # the same insertion run directly in the solvers with the coils built here
    tentacle = to_tentacle(TentacleSpec(), n_segments=2)
    environment = to_environment(EnvironmentSpec())
    source = Coils(
        [LoopCoil(center_m=tuple(c["center_m"]), normal=tuple(c["normal"]),
                  radius_m=c["radius_m"], turns=c["turns"], resistance_ohm=c["resistance_ohm"])
         for c in COILS],
        max_current_a=10.0,
    )
    mu = axial_magnetization(tentacle, environment)
    direct = insert(tentacle, environment, mu, np.asarray(CURRENTS), source=source).shapes
    for a, b in zip(sim.shapes, direct, strict=True):
        np.testing.assert_allclose(a.points_m, b.points, rtol=0, atol=1e-12)
        assert a.stable == b.stable


def test_builtin_actuator_by_name(client: TestClient) -> None:
    commands = coil_commands([[1.0] + [0.0] * 7, [2.0, -1.0] + [0.0] * 6])
    r = client.post("/v1/simulations",
                    json=body({"kind": "builtin", "name": "eight_coil"}, commands))
    assert r.status_code == 200, r.text
    sim = SimulationResponse.model_validate_json(r.content)
    assert len(sim.shapes) == 2
    for shape, field in zip(sim.shapes, sim.fields, strict=True):
        assert shape.field_at_links_t is not None
        assert len(shape.field_at_links_t) == len(shape.points_m) - 1
        np.testing.assert_allclose(field.vector_t, shape.field_at_links_t[-1])
        assert np.linalg.norm(field.vector_t) > 0


def problem_of(r: object) -> Problem:
    assert r.status_code == 422, r.text  # type: ignore[attr-defined]
    return Problem.model_validate_json(r.content)  # type: ignore[attr-defined]


def located(problem: Problem) -> list[list[str | int]]:
    return [list(e.loc) for e in problem.errors]


MAGNET = {
    "shape": "cylinder", "dimensions_m": [0.02, 0.02], "remanence_t": 1.3,
    "workspace": {"min_m": [0.05, -0.1, -0.05], "max_m": [0.15, 0.0, 0.05]},
}


@pytest.mark.parametrize(
    ("request_body", "loc", "words"),
    [
        (body(coil_source(), coil_commands([[1.0, 1.0], [1.0, 1.0, 1.0]])),
         ["body", "actuation_commands", 1, "currents_a"], ["step 2", "3 currents", "2 coils"]),
        (body(coil_source(), coil_commands([[1.0, 1.0], [1.0, -12.0]])),
         ["body", "actuation_commands", 1, "currents_a", 1], ["step 2", "max_current_a"]),
        (body(coil_source(max_power_w=10.0), coil_commands([[1.0, 1.0], [2.0, 1.0]])),
         ["body", "actuation_commands", 1, "currents_a"], ["step 2", "11 W", "max_power_w"]),
        (body({"kind": "permanent_magnets", "magnets": [MAGNET]},
              [{"step": 1, "magnets": [{"position_m": [0.1, -0.05, 0.0],
                                         "orientation": [1.0, 0.0, 0.0, 0.0]}]},
               {"step": 2, "magnets": [{"position_m": [0.2, -0.05, 0.0],
                                         "orientation": [1.0, 0.0, 0.0, 0.0]}]}]),
         ["body", "actuation_commands", 1, "magnets", 0, "position_m"], ["step 2", "workspace"]),
        (body({"kind": "permanent_magnets", "magnets": [MAGNET]}, coil_commands([[1.0]] * 2)),
         ["body", "actuation_commands", 0], ["step 1", "permanent_magnets"]),
        ({**body(coil_source(), coil_commands(CURRENTS)), "fields_t": [[0.01, 0.0]] * 2},
         ["body", "fields_t"], ["actuation_commands instead", "coils"]),
        ({"magnetization": {"mode": "axial"}, "fields_t": [[0.01, 0.0]] * 2,
          "actuation": {"source": {"kind": "builtin", "name": "eight_coil"}}},
         ["body", "fields_t"], ["actuation_commands instead"]),
        (body(coil_source(), [{"step": 2, "currents_a": [1.0, 1.0]}]),
         ["body", "actuation_commands", 0, "step"], ["must be step 1"]),
        (body({"kind": "builtin", "name": "no_such"}, coil_commands(CURRENTS)),
         ["body", "actuation", "source", "name"], ["no built-in actuator"]),
    ],
    ids=["count", "current", "power", "workspace", "kind", "fields", "fields-builtin", "step",
         "unknown-builtin"],
)
def test_bad_commands_are_422_naming_the_field_and_step(
    client: TestClient, request_body: dict, loc: list[str | int], words: list[str]
) -> None:
    problem = problem_of(client.post("/v1/simulations", json=request_body))
    assert loc in located(problem), (located(problem), problem.detail)
    text = problem.detail or ""
    for word in words:
        assert word in text, text


def test_uniform_simulation_is_unchanged_and_commands_need_a_source(client: TestClient) -> None:
    r = client.post("/v1/simulations", json={"magnetization": {"mode": "axial"},
                                             "fields_t": [[0.005, 0.0], [0.005, 0.0]]})
    assert r.status_code == 200, r.text
    sim = SimulationResponse.model_validate_json(r.content)
    assert all(s.field_at_links_t is None for s in sim.shapes)
    assert [f.vector_t for f in sim.fields] == [(0.005, 0.0), (0.005, 0.0)]
    problem = problem_of(client.post("/v1/simulations", json={
        "magnetization": {"mode": "axial"}, "actuation_commands": coil_commands(CURRENTS)}))
    assert ["body", "actuation_commands"] in located(problem)


def test_local_cli_simulation_gives_the_services_answer(client: TestClient) -> None:
    from tentacle_cli._local import Local

    request = body(coil_source(), coil_commands(CURRENTS))
    local = Local().simulate(request)
    served = SimulationResponse.model_validate_json(
        client.post("/v1/simulations", json=request).content)
    assert local.warnings == served.warnings
    for a, b in zip(local.shapes, served.shapes, strict=True):
        np.testing.assert_allclose(a.field_at_links_t, b.field_at_links_t, rtol=1e-12)
        np.testing.assert_allclose(a.points_m, b.points_m, rtol=0, atol=1e-12)


def test_3d_coil_simulation_fields_match_magpylib_without_the_planar_warning(
    client: TestClient,
) -> None:
    request = body(coil_source(), coil_commands(CURRENTS))
    request["magnetization"] = {"mode": "fixed",
                                "vectors_a_m2": [[0.0, -0.002, 0.001], [0.001, 0.0, 0.0]]}
    r = client.post("/v1/simulations", json=request)
    assert r.status_code == 200, r.text
    sim = SimulationResponse.model_validate_json(r.content)
    assert not any("plane z = 0" in w for w in sim.warnings)
    for shape, currents in zip(sim.shapes, CURRENTS, strict=True):
        p = np.asarray(shape.points_m)
        assert p.shape[1] == 3 and shape.frames is not None
        centres = 0.5 * (p[1:] + p[:-1])
        expected = magpylib_field(centres, currents)
        got = np.asarray(shape.field_at_links_t)
        scale = np.linalg.norm(expected, axis=1)
        assert np.all(np.linalg.norm(got - expected, axis=1) <= 0.01 * scale)


def test_builtin_dual_magnet_poses_posted_back(client: TestClient) -> None:
    from solvers import actuators

    home = actuators.home_commands()["dual_magnet"]
    commands = [
        {"step": k + 1, "magnets": [{"position_m": list(row[:3]), "orientation": list(row[3:])}
                                    for row in home]}
        for k in range(2)
    ]
    r = client.post("/v1/simulations",
                    json=body({"kind": "builtin", "name": "dual_magnet"}, commands))
    assert r.status_code == 200, r.text
    sim = SimulationResponse.model_validate_json(r.content)
    _, source = actuators.builtin()["dual_magnet"]
    for shape, field in zip(sim.shapes, sim.fields, strict=True):
        p = np.asarray(shape.points_m)
        centres = np.column_stack([0.5 * (p[1:] + p[:-1]), np.zeros(len(p) - 1)])
        expected = source.at(home, centres, curvature=False).field_t[:, :2]
        np.testing.assert_allclose(shape.field_at_links_t, expected, rtol=1e-9)
        np.testing.assert_allclose(field.vector_t, expected[-1], rtol=1e-9)
