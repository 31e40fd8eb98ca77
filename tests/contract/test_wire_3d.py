"""The 3-D wire format and actuation sources (DESIGN.md §8-§9): dimension detection, the
422 that names the first vector of the wrong length, every 3-D obstacle kind, response
shapes, the canonical form of planar requests, and the built-in actuators."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest
from pydantic import ValidationError

from api_schemas import (
    ActuatorSummary,
    DesignRequest,
    PredictedShape,
    SimulationRequest,
)
from service import convert
from service.problems import clean_location

PLANAR = [[0.0, 0.0], [0.001, -0.014], [0.003, -0.028]]
SPATIAL = [[0.0, 0.0, 0.0], [0.001, -0.014, 0.001], [0.003, -0.028, 0.003]]


def validate(body: dict[str, Any]) -> DesignRequest:
    # as the service does: strict JSON mode
    return DesignRequest.model_validate_json(json.dumps(body))


def first_error(body: dict[str, Any], model: type = DesignRequest) -> dict[str, Any]:
    """The first validation error, its location as the problem document gives it (union
    tags dropped, without the leading 'body')."""
    with pytest.raises(ValidationError) as info:
        model.model_validate_json(json.dumps(body))
    error = info.value.errors()[0]
    return {**error, "loc": tuple(clean_location(error["loc"]))}


# -------------------------------------------------------------------- detection
def test_a_request_of_two_component_vectors_is_the_planar_problem() -> None:
    request = validate({"path": {"points_m": PLANAR},
                        "obstacles": [{"center_m": [0.004, -0.02], "radius_m": 0.002}]})
    assert request.dimension == 2
    assert request.environment.gravity_m_per_s2 == [0.0, -9.81]
    assert request.environment.insertion_direction == [0.0, -1.0]


@pytest.mark.parametrize(
    "extra",
    [
        {"path": {"points_m": SPATIAL}},
        {"path": {"points_m": PLANAR}, "environment": {"gravity_m_per_s2": [0.0, 0.0, 0.0]}},
        {"path": {"points_m": PLANAR},
         "obstacles": [{"lumen": {"centerline_m": SPATIAL, "radius_m": 0.004}}]},
        {"path": {"points_m": PLANAR},
         "magnetization": {"mode": "fixed", "vectors_a_m2": [[0.0, 0.001, 0.0]]}},
    ],
    ids=["path", "gravity", "lumen", "magnetization"],
)
def test_any_three_component_vector_makes_the_request_3d(extra: dict[str, Any]) -> None:
    """Every vector counts, and so does an obstacle that exists only in space; the request
    is then 3-D throughout, so its 2-component vectors are the 422 (the path here)."""
    body = {"tentacle": {"n_segments": 1}, **extra}
    if body["path"]["points_m"] is SPATIAL:
        assert validate(body).dimension == 3
    else:
        error = first_error(body)
        assert error["type"] == "dimension_mismatch"
        assert error["loc"] == ("path", "points_m", 0)


def test_3d_defaults_are_filled_into_the_request() -> None:
    """e_ins (0, -1, 0), gravity (0, -9.81, 0): in the request itself, so that what is
    stored and echoed (GET /v1/designs/{id}/request) is a request of one dimension."""
    request = validate({"path": {"points_m": SPATIAL}})
    assert request.dimension == 3
    assert request.environment.gravity_m_per_s2 == [0.0, -9.81, 0.0]
    assert request.environment.insertion_direction == [0.0, -1.0, 0.0]
    echoed = validate(json.loads(request.model_dump_json()))
    assert echoed == request
    # one environment vector given in 3-D: the other's default is the 3-D one
    request = validate({"path": {"points_m": SPATIAL},
                        "environment": {"insertion_direction": [1.0, 0.0, 0.0]}})
    assert request.environment.gravity_m_per_s2 == [0.0, -9.81, 0.0]


@pytest.mark.parametrize(
    ("body", "loc"),
    [
        ({"path": {"points_m": [[0.0, 0.0, 0.0], [0.0, -0.014], [0.0, -0.028, 0.0]]}},
         ("path", "points_m", 1)),
        ({"path": {"points_m": [[0.0, 0.0], [0.0, -0.014, 0.0]]}},
         ("path", "points_m", 0)),
        ({"path": {"points_m": SPATIAL}, "obstacles": [
            {"center_m": [0.004, -0.02, 0.0], "radius_m": 0.001},
            {"center_m": [0.004, -0.02], "radius_m": 0.002}]},
         ("obstacles", 1, "center_m")),
        ({"path": {"points_m": SPATIAL}, "environment": {"gravity_m_per_s2": [0.0, -9.81]}},
         ("environment", "gravity_m_per_s2")),
        ({"path": {"points_m": SPATIAL},
          "magnetization": {"mode": "fixed", "vectors_a_m2": [[0.0, 0.001, 0.0], [0.001, 0.0]]},
          "tentacle": {"n_segments": 2}},
         ("magnetization", "vectors_a_m2", 1)),
        ({"path": {"points_m": SPATIAL},
          "obstacles": [{"polyline_m": [[0.0, 0.0, 0.0], [0.0, -0.05]], "radius_m": 0.001}]},
         ("obstacles", 0, "polyline_m", 1)),
    ],
    ids=["path-middle", "path-first", "sphere", "gravity", "magnetization", "tube"],
)
def test_mixed_dimensions_are_a_422_located_at_the_first_misfit(
    body: dict[str, Any], loc: tuple[Any, ...]
) -> None:
    error = first_error(body)
    assert error["type"] == "dimension_mismatch", error
    assert error["loc"] == loc
    assert "has 2" in error["msg"] and "3-D" in error["msg"]


def test_simulation_requests_detect_their_dimension_too() -> None:
    body = {"magnetization": {"mode": "axial"}, "fields_t": [[0.01, 0.0, 0.0], [0.01, 0.0]]}
    error = first_error(body, SimulationRequest)
    assert error["type"] == "dimension_mismatch" and error["loc"] == ("fields_t", 1)
    ok = SimulationRequest.model_validate_json(json.dumps(
        {"magnetization": {"mode": "axial"}, "fields_t": [[0.01, 0.0, 0.0]]}))
    assert ok.dimension == 3 and ok.environment.insertion_direction == [0.0, -1.0, 0.0]


# -------------------------------------------------------------------- obstacles
def test_each_3d_obstacle_kind_validates() -> None:
    request = validate({"path": {"points_m": SPATIAL}, "obstacles": [
        {"center_m": [0.004, -0.02, 0.001], "radius_m": 0.001},
        {"polyline_m": [[0.01, 0.0, 0.0], [0.01, -0.05, 0.0]], "radius_m": 0.002},
        {"lumen": {"centerline_m": SPATIAL, "radius_m": 0.004}},
        {"lumen": {"centerline_m": SPATIAL, "radius_m": [0.004, 0.005, 0.004]}},
        {"mesh": {"vertices_m": [[0.02, 0, 0], [0.02, -0.05, 0], [0.02, 0, 0.05]],
                  "triangles": [[0, 1, 2]]}},
    ]})
    kinds = [type(o).__name__ for o in request.obstacles]
    assert kinds == ["Obstacle", "TubeObstacle", "LumenObstacle", "LumenObstacle",
                     "MeshObstacle"]


@pytest.mark.parametrize(
    ("obstacle", "loc_tail", "kind"),
    [
        ({"polyline_m": [[0.0, 0.0, 0.0], [0.0, -0.05, 0.0]]}, ("obstacles", 0), "planar_only"),
        ({"lumen": {"centerline_m": SPATIAL, "radius_m": [0.004, 0.004]}},
         ("obstacles", 0, "lumen"), "value_error"),
        ({"lumen": {"centerline_m": SPATIAL, "radius_m": -0.004}},
         ("obstacles", 0, "lumen"), "value_error"),
        ({"lumen": {"centerline_m": SPATIAL, "radius_m": 4.0}},
         ("obstacles", 0, "lumen"), "not_metres"),
        ({"lumen": {"centerline_m": [[0.0, 0.0], [0.0, -0.05]], "radius_m": 0.004}},
         ("obstacles", 0, "lumen", "centerline_m", 0), "too_short"),
        ({"lumen": {"centerline_m": [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]], "radius_m": 0.004}},
         ("obstacles", 0, "lumen", "centerline_m", 1), "repeated_point"),
        ({"lumen": {"centerline_m": [SPATIAL[0], SPATIAL[1], SPATIAL[1], SPATIAL[2]],
                    "radius_m": 0.004}},
         ("obstacles", 0, "lumen", "centerline_m", 2), "repeated_point"),
        ({"polyline_m": [[0.01, 0.0, 0.0], [0.01, 0.0, 0.0]], "radius_m": 0.002},
         ("obstacles", 0, "polyline_m", 1), "repeated_point"),
        ({"polyline_m": [[0.01, 0.0, 0.0], [0.01, -0.05, 0.0]], "radius_m": 0.0},
         ("obstacles", 0, "radius_m"), "greater_than"),
        ({"lumen": {"centerline_m": SPATIAL, "radius_m": [0.004, 0.0, 0.004]}},
         ("obstacles", 0, "lumen"), "value_error"),
        ({"mesh": {"vertices_m": [[0, 0, 0], [0, -1e-2, 0], [1e-2, 0, 0]],
                   "triangles": [[0, 1, 2], [0, 1, 3]]}},
         ("obstacles", 0, "mesh", "triangles", 1), "mesh_index"),
        ({"mesh": {"vertices_m": [[0, 0, 0], [0, -1e-2, 0], [1e-2, 0, 0]],
                   "triangles": [[0, 1, 1]]}},
         ("obstacles", 0, "mesh", "triangles", 0), "mesh_degenerate"),
        ({"mesh": {"vertices_m": [[0, 0, 0], [0, -1e-2, 0], [1e-2, 0, 0]],
                   "triangles": [[0, 1, -2]]}},
         ("obstacles", 0, "mesh", "triangles", 0, 2), "greater_than_equal"),
        ({"mesh": {"vertices_m": [[0, 0, 0], [0, -1e-2, 0], [10.0, 0, 0]],
                   "triangles": [[0, 1, 2]]}},
         ("obstacles", 0, "mesh", "vertices_m"), "not_metres"),
    ],
    ids=["wall-in-3d", "lumen-radii-count", "lumen-radius-negative", "lumen-mm",
         "lumen-planar", "lumen-two-identical-points", "lumen-repeated-point",
         "tube-identical-points", "tube-radius-zero", "lumen-radius-zero-in-list", "mesh-index",
         "mesh-degenerate", "mesh-negative", "mesh-mm"],
)
def test_bad_3d_obstacles_are_located_422s(
    obstacle: dict[str, Any], loc_tail: tuple[Any, ...], kind: str
) -> None:
    error = first_error({"path": {"points_m": SPATIAL}, "obstacles": [obstacle]})
    assert error["type"] == kind, error
    assert error["loc"] == loc_tail


def test_a_solid_tube_in_a_planar_request_makes_it_3d() -> None:
    """A tube exists only in space: the planar path is then the misfit."""
    error = first_error({"path": {"points_m": PLANAR}, "obstacles": [
        {"polyline_m": [[0.01, 0.0], [0.01, -0.05]], "radius_m": 0.001}]})
    assert error["type"] == "dimension_mismatch"
    assert "solid tube" in error["msg"]


# ------------------------------------------------------------------ the problem
def test_convert_builds_the_spatial_environment_and_3d_obstacles() -> None:
    from solvers.spatial import SpatialEnvironment

    request = validate({"path": {"points_m": SPATIAL}})
    env = convert.to_environment(request.environment)
    assert isinstance(env, SpatialEnvironment)
    assert env.insertion_direction == (0.0, -1.0, 0.0) and env.gravity == (0.0, -9.81, 0.0)
    planar = convert.to_environment(validate({"path": {"points_m": PLANAR}}).environment)
    assert not isinstance(planar, SpatialEnvironment)


def test_planar_canonical_form_has_no_3d_or_source_fields() -> None:
    """poisson_ratio cannot change a planar design (no torsion), a uniform source is
    today's field: left out, a planar request keeps the hash and stored designs it had."""
    base = {"path": {"points_m": PLANAR}}
    canonical = json.loads(convert.canonical_request(validate(base)))
    assert "poisson_ratio" not in canonical["tentacle"]
    assert "source" not in canonical["actuation"]
    assert "max_pose_change" not in canonical["actuation"]
    other_nu = validate({**base, "tentacle": {"poisson_ratio": 0.3}})
    assert convert.canonical_request(other_nu) == convert.canonical_request(validate(base))
    # in 3-D the Poisson ratio sets the torsion springs: part of the problem
    a = validate({"path": {"points_m": SPATIAL}})
    b = validate({"path": {"points_m": SPATIAL}, "tentacle": {"poisson_ratio": 0.3}})
    assert convert.canonical_request(a) != convert.canonical_request(b)
    coils = {"kind": "coils", "coils": [{"center_m": [0.1, 0.0, 0.0], "normal": [1, 0, 0],
                                         "radius_m": 0.05, "turns": 100}]}
    with_source = validate({**base, "actuation": {"source": coils}})
    assert "source" in json.loads(convert.canonical_request(with_source))["actuation"]


def test_planar_shapes_carry_no_3d_fields_on_the_wire() -> None:
    shape = PredictedShape(step=1, joint_angles_rad=[0.1], points_m=[(0.0, 0.0), (0.0, -0.01)],
                           stable=True, min_hessian_eigenvalue=1e-5, snap_through=False)
    data = json.loads(shape.model_dump_json())
    assert not {"frames", "joint_rotations_rad", "field_at_links_t"} & set(data)


def test_max_pose_change_needs_magnets() -> None:
    error = first_error({"path": {"points_m": PLANAR},
                         "actuation": {"max_pose_change": {"angle_rad": 0.1}}})
    assert "permanent magnets" in error["msg"]


# -------------------------------------------------------------------- actuators
def _builtin() -> dict[str, Any]:
    from solvers import actuators

    return actuators.builtin()


def test_builtin_actuators_are_listed_as_ready_sources() -> None:
    """Each listed source goes into a request as it is, and turned back into a solvers
    source it makes the same field as the built-in one (the wire form loses nothing)."""
    builtin = _builtin()
    listed = convert.builtin_actuators()
    assert {a.name for a in listed} == set(builtin) and len(listed) >= 2
    assert {a.source.kind for a in listed} >= {"coils", "permanent_magnets"}
    points = np.array([[0.0, -0.02, 0.0], [0.005, -0.04, 0.003], [-0.01, -0.06, 0.01]])
    for summary in listed:
        ActuatorSummary.model_validate_json(summary.model_dump_json())
        request = validate({"path": {"points_m": SPATIAL},
                            "actuation": {"source": summary.source.model_dump(mode="json")}})
        again = convert.to_source(request.actuation.source)
        original = builtin[summary.name][1]
        if summary.source.kind == "coils":
            command = np.linspace(-1.0, 1.0, len(original.coils))
        else:
            command = np.array([[0.15 * (-1) ** i, -0.03, 0.0, 1.0, 0.0, 0.0, 0.0]
                                for i in range(original.n_magnets)])
        b0 = original.at(command, points, curvature=False).field_t
        b1 = again.at(command, points, curvature=False).field_t
        assert np.abs(b0).max() > 0
        np.testing.assert_allclose(b1, b0, rtol=1e-12, atol=1e-15)


# ---------------------------------------------------------------- commands sheet
def _response_with(commands: list[dict[str, Any]]) -> Any:
    from api_schemas import DesignResponse

    shape = {"step": 1, "joint_angles_rad": [0.0], "points_m": [[0, 0, 0], [0, -0.014, 0]],
             "stable": True, "min_hessian_eigenvalue": 1e-5, "snap_through": False}
    return DesignResponse.model_validate({
        "id": "x", "created_at": "2026-01-01T00:00:00Z", "status": "converged", "message": "",
        "magnetization": [{"segment": 1, "vector_a_m2": [0.0, -0.001, 0.0005], "angle_rad": 0.4}],
        "fields": [{"step": 1, "vector_t": [0.001, 0.002, -0.003]}],
        "shapes": [shape], "desired": {"joint_angles_rad": [0.0], "points_m": [[0, 0, 0]]},
        "metrics": dict.fromkeys(("tip_rms_x_m", "shape_rms_x_m", "final_tip_x_m", "tip_rms_m",
                                  "shape_rms_m", "final_tip_m", "residual_norm_n_m")),
        "diagnostics": {"iterations": 0, "solve_time_s": None, "starts": 1},
        "actuation_commands": commands,
    })


def test_the_sheet_lists_the_commands_per_step() -> None:
    import csv
    import io

    from api_schemas import DesignExport, MagnetCommand

    coils = DesignExport.from_design(_response_with([{"step": 1, "currents_a": [1.5, -2.25]}]))
    (row,) = csv.DictReader(io.StringIO(coils.to_csv("steps")))
    assert (float(row["i1_a"]), float(row["i2_a"])) == (1.5, -2.25)
    assert float(row["bz_mt"]) == pytest.approx(-3.0)
    pose = {"position_m": [0.12, -0.03, 0.05], "orientation": [0.5, 0.5, 0.5, 0.5]}
    design = _response_with([{"step": 1, "magnets": [pose]}])
    assert isinstance(design.actuation_commands[0], MagnetCommand)
    (row,) = csv.DictReader(io.StringIO(DesignExport.from_design(design).to_csv("steps")))
    assert [float(row[f"magnet1_{a}_m"]) for a in "xyz"] == pose["position_m"]
    assert [float(row[f"magnet1_{q}"]) for q in ("qw", "qx", "qy", "qz")] == pose["orientation"]


def test_a_sweep_of_3d_and_planar_paths_gives_each_item_its_dimension() -> None:
    """A base without a path leaves the environment's defaults to each path's dimension
    (before: the planar defaults met a 3-D path as a mixed request, a 422)."""
    from api_schemas import SweepRequest
    from service import Settings, sweeps

    request = SweepRequest.model_validate_json(json.dumps({
        "base": {"tentacle": {"n_segments": 2}},
        "paths": [{"points_m": PLANAR}, {"points_m": SPATIAL}],
    }))
    items = sweeps.expand(request, Settings())
    assert [e.body.dimension for e in items] == [2, 3]
    assert items[1].body.environment.gravity_m_per_s2 == [0.0, -9.81, 0.0]


def test_a_planar_design_in_a_coil_field_warns_what_the_plane_leaves_out() -> None:
    """§9: a planar request with a non-uniform source is solved in z = 0; the warning gives
    the largest out-of-plane field, here checked against the coils' field evaluated
    directly at the reached shapes' link centres."""
    import re
    from types import SimpleNamespace

    from solvers import actuators
    from solvers.forward import insert
    from solvers.model import Environment, Tentacle, axial_magnetization

    coils = actuators.builtin()["eight_coil"][1]
    tentacle = Tentacle(n_segments=2, links_per_segment=1)
    environment = Environment()
    mu = axial_magnetization(tentacle, environment)
    commands = np.array([[0.3, -0.2, 0.1, 0.0, 0.4, -0.1, 0.2, 0.1],
                         [0.5, -0.3, 0.2, 0.1, 0.6, -0.2, 0.3, 0.0]])
    shapes = insert(tentacle, environment, mu, commands, source=coils).shapes
    result = SimpleNamespace(tentacle=tentacle, commands=commands, magnetization=mu,
                             shapes=shapes)
    text = convert.planar_source_warning(result, environment, coils)
    claimed_mt = float(re.search(r"field of up to ([0-9.e+-]+) mT", text).group(1))
    bz = 0.0
    for k, shape in enumerate(shapes):
        p = np.asarray(shape.points)
        centres = np.column_stack([0.5 * (p[:-1] + p[1:]), np.zeros(len(p) - 1)])
        bz = max(bz, float(np.abs(coils.at(commands[k], centres).field_t[:, 2]).max()))
    assert bz > 1e-6  # the test means something: the coils do have a z field here
    assert claimed_mt == pytest.approx(bz * 1e3, rel=2e-3)


def test_a_builtin_actuator_may_be_named() -> None:
    from solvers import sources
    from solvers.errors import ProblemError

    named = validate({"path": {"points_m": SPATIAL},
                      "actuation": {"source": {"kind": "builtin", "name": "eight_coil"}}})
    source = convert.to_source(named.actuation.source)
    assert source is _builtin()["eight_coil"][1] and isinstance(source, sources.Coils)
    unknown = validate({"path": {"points_m": SPATIAL},
                        "actuation": {"source": {"kind": "builtin", "name": "octomag"}}})
    with pytest.raises(ProblemError) as info:
        convert.to_source(unknown.actuation.source)
    assert info.value.location == ("actuation", "source", "name")
    assert "eight_coil" in str(info.value) and "dual_magnet" in str(info.value)
    error = first_error({"path": {"points_m": SPATIAL},
                         "actuation": {"source": {"kind": "builtin", "name": "a b"}}})
    assert error["loc"] == ("actuation", "source", "name")


@pytest.mark.parametrize(
    ("extra", "loc"),
    [
        ({"obstacles": [{"mesh": {"vertices_m": [[0.02, 0, 0], [0.02, -0.01, 0], [0.02, -0.02, 0]],
                                  "triangles": [[0, 1, 2]]}}]},
         ["body", "obstacles", 0, "mesh", "triangles", 0]),
        ({"obstacles": [{"lumen": {"centerline_m": [[0.05, 0, 0], [0.05, -0.05, 0]],
                                   "radius_m": 0.002}}]},
         ["body", "obstacles", 0]),
        ({"path": {"points_m": [[0.01, 0, 0], [0.01, -0.03, 0]]}},
         ["body", "path", "points_m", 0]),
    ],
    ids=["collinear-triangle", "path-outside-the-lumen", "path-off-the-insertion-point"],
)
def test_impossible_3d_problems_are_located_422s(extra: dict[str, Any], loc: list[Any]) -> None:
    """Valid JSON, no physical problem: the solvers' refusal reaches the wire located."""
    from service.problems import ProblemException

    request = validate({"path": {"points_m": SPATIAL}, **extra})
    with pytest.raises(ProblemException) as info:
        convert.to_problem(request, max_segments=16)
    assert info.value.status == 422
    assert info.value.errors is not None and info.value.errors[0].loc == loc


def test_robust_design_in_3d_converts_like_the_report() -> None:
    """Robust design (robustness.optimize) runs in 3-D too: the request converts."""
    for spec in ({"samples": 4, "optimize": True}, {"samples": 4}):
        request = validate({"path": {"points_m": SPATIAL}, "robustness": spec})
        assert convert.to_problem(request, max_segments=16).environment.e_ins.shape == (3,)


def test_a_closed_mesh_facing_outward_around_the_path_is_a_422_that_says_so() -> None:
    """A lumen's wall from an STL file faces outward: the tentacle would have to stay
    outside it. The 422 names that cause and the fix; the same mesh facing inward is the
    lumen the user meant and is accepted."""
    from service.problems import ProblemException
    from solvers.geometry import tube_mesh

    wall = tube_mesh([[0.0, 0.005, 0.0], [0.0015, -0.035, 0.0015]], 0.006, sides=12, caps=True)
    inward = wall.triangles.tolist()
    outward = [[i, k, j] for i, j, k in inward]
    obstacles: list[Any] = [{"center_m": [0.03, -0.02, 0.0], "radius_m": 0.001}]
    for triangles in (outward, inward):
        obstacles.append({"mesh": {"vertices_m": wall.vertices.tolist(),
                                   "triangles": triangles}})
    request = validate({"path": {"points_m": SPATIAL}, "obstacles": obstacles[:2]})
    with pytest.raises(ProblemException) as info:
        convert.to_problem(request, max_segments=16)
    assert info.value.status == 422
    assert info.value.errors is not None
    assert info.value.errors[0].loc == ["body", "obstacles", 1]
    detail = info.value.detail or ""
    assert "inside obstacle 1, a closed surface mesh whose triangles face outward" in detail
    assert "the insertion point and 4 of the desired chain's other 4 joints" in detail
    assert "[i, j, k] -> [i, k, j]" in detail
    accepted = validate({"path": {"points_m": SPATIAL}, "obstacles": [obstacles[0],
                                                                      obstacles[2]]})
    convert.to_problem(accepted, max_segments=16)


def test_the_cli_tables_read_a_3d_design_with_its_rod_check() -> None:
    """3-D: no x-only rows, 3-D distances, z columns, commands per step, the rod's 3-D
    errors (the x-only ones are null)."""
    from api_schemas import DesignResponse
    from tentacle_cli._tables import design_table

    data = json.loads(_response_with([{"step": 1, "currents_a": [1.5, -2.25]}]).model_dump_json())
    data["metrics"].update(tip_rms_m=1e-4, shape_rms_m=2e-4, final_tip_m=3e-4)
    metrics = dict(data["metrics"], shape_rms_m=4.5e-4, final_tip_m=5.5e-4)
    data["validation"] = {"elements_per_segment": 64, "steps": [], "metrics": metrics,
                          "deviation_rms_m": 1e-4}
    text = design_table(DesignResponse.model_validate(data))
    assert "full-shape RMS, 3-D [mm]" in text and "RMS, x" not in text
    assert "rod model:     full-shape RMS 0.450 mm, final tip 0.550 mm" in text
    assert "mz [A m^2]" in text and "Bz [mT]" in text and "currents [A]" in text


def test_a_design_with_coils_reaches_the_problem_or_is_refused_clearly() -> None:
    """The coils of a request become the DesignProblem's source; in a build whose
    DesignProblem takes no source the request is a 422 naming actuation.source, never a
    design in a homogeneous field that the request did not ask for."""
    from dataclasses import fields as dataclass_fields

    from service.problems import ProblemException
    from solvers import sources
    from solvers.problem import DesignProblem

    request = validate({"path": {"points_m": SPATIAL},
                        "actuation": {"source": {"kind": "builtin", "name": "eight_coil"}}})
    if "source" in {f.name for f in dataclass_fields(DesignProblem)}:
        problem = convert.to_problem(request, max_segments=16)
        assert isinstance(problem.source, sources.Coils)  # type: ignore[attr-defined]
    else:
        with pytest.raises(ProblemException) as info:
            convert.to_problem(request, max_segments=16)
        assert info.value.errors is not None
        assert info.value.errors[0].loc == ["body", "actuation", "source"]
