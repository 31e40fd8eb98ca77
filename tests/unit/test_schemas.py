"""The wire contract (api_schemas): what a request may be, and what a response carries."""

from __future__ import annotations

import json
import math
from typing import Any

import pytest
from pydantic import ValidationError

from api_schemas import (
    AnglesPath,
    DesignRequest,
    DesignResponse,
    FixedMagnetization,
    PointsPath,
    PredictedShape,
    Problem,
    SimulationRequest,
)

PATH = {"points_m": [[0.0, 0.0], [0.001, -0.014], [0.003, -0.028]]}


def _errors(body: dict[str, Any], model: type = DesignRequest) -> list[dict[str, Any]]:
    with pytest.raises(ValidationError) as info:
        model.model_validate_json(json.dumps(body))
    return info.value.errors(include_url=False)


def test_defaults_are_the_papers_tentacle_on_the_rod_consistent_chain() -> None:
    r = DesignRequest.model_validate_json(json.dumps({"path": PATH}))
    t = r.tentacle
    assert t.n_segments is None  # from the path's length
    assert (t.segment_length_m, t.radius_m, t.magnetic_length_m) == (0.014, 0.001, 0.007)
    # the model: the elastica at two links per segment (designs hold on the rod there)
    assert t.links_per_segment == 2 and t.magnetic_distal and t.stiffness_rule == "consistent"
    assert (t.plain.young_modulus_pa, t.plain.density_kg_per_m3) == (69e3, 1070)
    assert (t.magnetic.young_modulus_pa, t.magnetic.density_kg_per_m3) == (80e3, 1400)
    assert t.magnetic.remanence_t == 0.107
    assert r.environment.gravity_m_per_s2 == [0.0, -9.81]
    assert r.environment.insertion_direction == [0.0, -1.0]
    assert r.magnetization.mode == "optimize"
    assert r.actuation.max_field_t == 0.02 and r.actuation.max_field_change_t is None
    s = r.solver
    assert (s.starts, s.seed, s.max_iterations, s.time_limit_s, s.backend) == (
        4, 0, 200, 20.0, "clarabel")
    assert r.compare_baseline is True and r.validate_rod is False
    assert r.obstacles == []


def test_design_md_example_request_validates() -> None:
    body = {
        "path": {"points_m": [[0.0, 0.0], [0.0012, -0.0139]]},
        "obstacles": [{"center_m": [0.004, -0.020], "radius_m": 0.002}],
        "tentacle": {"n_segments": 4, "segment_length_m": 0.014, "radius_m": 0.001,
                     "links_per_segment": 1, "magnetic_length_m": 0.007,
                     "magnetic_distal": True,
                     "plain": {"young_modulus_pa": 69e3, "density_kg_per_m3": 1070},
                     "magnetic": {"young_modulus_pa": 80e3, "density_kg_per_m3": 1400,
                                  "remanence_t": 0.107}},
        "environment": {"gravity_m_per_s2": [0.0, -9.81], "insertion_direction": [0.0, -1.0]},
        "magnetization": {"mode": "optimize"},
        "actuation": {"max_field_t": 0.02, "max_field_change_t": None},
        "solver": {"starts": 4, "seed": 0, "max_iterations": 200, "time_limit_s": 20,
                   "backend": "clarabel"},
        "compare_baseline": True,
        "validate": False,
    }
    r = DesignRequest.model_validate_json(json.dumps(body))
    assert r.obstacles[0].center_m == [0.004, -0.020]
    # the wire name of the reserved flag is "validate", both ways
    assert "validate" in r.model_dump(mode="json")


def test_path_is_points_or_angles_and_errors_name_one_variant() -> None:
    assert isinstance(DesignRequest.model_validate({"path": PATH}).path, PointsPath)
    angles = DesignRequest.model_validate({"path": {"joint_angles_rad": [0.1, -0.2]}})
    assert isinstance(angles.path, AnglesPath)
    (err,) = _errors({"path": {}})
    assert err["loc"] == ("path",) and err["type"] == "path_kind"
    both = _errors({"path": {**PATH, "joint_angles_rad": [0.1]}})
    assert [e["type"] for e in both] == ["extra_forbidden"]


def test_magnetization_is_discriminated_on_mode() -> None:
    fixed = {"mode": "fixed", "vectors_a_m2": [[0.0, -1.8e-3], [1.8e-3, 0.0]]}
    r = DesignRequest.model_validate({"path": PATH, "magnetization": fixed})
    assert isinstance(r.magnetization, FixedMagnetization)
    (err,) = _errors({"path": PATH, "magnetization": {"mode": "spiral"}})
    assert err["type"] == "union_tag_invalid"
    (err,) = _errors({"path": PATH, "magnetization": {"mode": "fixed"}})
    assert err["type"] == "missing" and err["loc"][-1] == "vectors_a_m2"


@pytest.mark.parametrize(
    ("body", "loc", "kind"),
    [
        ({"tentacle": {"radius_m": 1000.0}}, ("tentacle", "radius_m"), "not_metres"),
        ({"actuation": {"max_field_t": 100.0}}, ("actuation", "max_field_t"), "less_than_equal"),
        ({"actuation": {"max_field_t": 0.0}}, ("actuation", "max_field_t"), "greater_than"),
        ({"tentacle": {"radius_m": "0.002"}}, ("tentacle", "radius_m"), "float_type"),
        ({"tentacle": {"raduis_m": 0.002}}, ("tentacle", "raduis_m"), "extra_forbidden"),
        ({"tentacle": {"n_segments": 65}}, ("tentacle", "n_segments"), "less_than_equal"),
        ({"tentacle": {"n_segments": 2.5}}, ("tentacle", "n_segments"), "int_type"),
        ({"tentacle": {"links_per_segment": 17}}, ("tentacle", "links_per_segment"),
         "less_than_equal"),
        ({"tentacle": {"young_modulus_pa": 1e5}}, ("tentacle", "young_modulus_pa"),
         "extra_forbidden"),
        ({"tentacle": {"magnetic": {"remanence_t": -0.1}}},
         ("tentacle", "magnetic", "remanence_t"), "greater_than"),
        ({"tentacle": {"stiffness_rule": "stiff"}}, ("tentacle", "stiffness_rule"),
         "literal_error"),
        ({"solver": {"backend": "ipopt"}}, ("solver", "backend"), "literal_error"),
        ({"solver": {"time_limit_s": -1}}, ("solver", "time_limit_s"), "greater_than"),
        ({"solver": {"starts": 0}}, ("solver", "starts"), "greater_than_equal"),
        ({"obstacles": [{"center_m": [0.0], "radius_m": 0.001}]},
         ("obstacles", 0, "circle", "center_m"), "too_short"),
        ({"obstacles": [{"polyline_m": [[0.0, 0.0]]}]}, ("obstacles", 0, "wall", "polyline_m"),
         "too_short"),
        ({"obstacles": [{"centre_m": [0.0, 0.0]}]}, ("obstacles", 0), "obstacle_kind"),
        ({"min_clearance_m": -0.001}, ("min_clearance_m",), "greater_than_equal"),
        ({"obstacles": [{"center_m": [0.0, 0.0], "radius_m": 0.001}] * 257}, ("obstacles",),
         "too_long"),
        ({"compare_baseline": "yes"}, ("compare_baseline",), "bool_type"),
        ({"tentacle": {"plain": {"young_modulus_pa": 10.0}}},
         ("tentacle", "plain", "young_modulus_pa"), "greater_than_equal"),
        ({"environment": {"gravity_m_per_s2": [0.0, -981.0]}},
         ("environment", "gravity_m_per_s2", 1), "greater_than_equal"),
    ],
)
def test_invalid_values_are_rejected_with_their_location(
    body: dict[str, Any], loc: tuple[Any, ...], kind: str
) -> None:
    errors = _errors({"path": PATH, **body})
    assert (loc, kind) in [(e["loc"], e["type"]) for e in errors]


def test_a_path_in_millimetres_is_one_error_that_says_lengths_are_in_metres() -> None:
    mm = {"points_m": [[0, 0], [2, -14], [3, -28], [4, -42], [4, -56], [5, -60]]}
    (err,) = _errors({"path": mm})
    assert err["type"] == "not_metres" and err["loc"] == ("path", "points", "points_m")
    assert "lengths are in metres" in err["msg"] and "millimetres" in err["msg"]
    assert "points_m[1] has x = 2 m" in err["msg"] and "(2 mm = 0.002 m)" in err["msg"]


def test_a_path_longer_than_two_metres_is_not_metres() -> None:
    # every point within the 1 m workspace, but 3.6 m of zig-zag in all
    zigzag = {"points_m": [[0, 0], [0, -0.9], [0.9, -0.9], [0.9, 0.0], [0.0, 0.0]]}
    (err,) = _errors({"path": zigzag})
    assert err["type"] == "not_metres" and "3.6 m long" in err["msg"]
    # just inside both limits: valid
    DesignRequest.model_validate({"path": {"points_m": [[0, 0], [0, -1.0], [0.9, -1.0]]}})


@pytest.mark.parametrize(
    ("obstacle", "loc"),
    [
        ({"center_m": [5.0, -20.0], "radius_m": 0.002}, ("obstacles", 0, "circle", "center_m")),
        ({"center_m": [0.005, -0.02], "radius_m": 2.0}, ("obstacles", 0, "circle", "radius_m")),
        ({"polyline_m": [[0.003, 0.0], [3.0, -50.0]]}, ("obstacles", 0, "wall", "polyline_m")),
    ],
)
def test_obstacles_in_millimetres_say_lengths_are_in_metres(obstacle, loc) -> None:
    (err,) = _errors({"path": PATH, "obstacles": [obstacle]})
    assert (err["loc"], err["type"]) == (loc, "not_metres")
    assert err["msg"].startswith("lengths are in metres")


def test_the_schema_still_shows_the_metre_bounds() -> None:
    schema = DesignRequest.model_json_schema()
    point = schema["$defs"]["PointsPath"]["properties"]["points_m"]["items"]["items"]
    assert (point["minimum"], point["maximum"]) == (-1.0, 1.0)
    tentacle = schema["$defs"]["TentacleSpec"]["properties"]
    assert tentacle["radius_m"]["maximum"] == 0.05 and tentacle["radius_m"]["minimum"] == 1e-4


def test_non_finite_numbers_are_rejected_even_in_json() -> None:
    for token in ("NaN", "Infinity", "-Infinity"):
        text = '{"path": {"points_m": [[0, 0], [0, TOKEN]]}}'.replace("TOKEN", token)
        with pytest.raises(ValidationError) as info:
            DesignRequest.model_validate_json(text)
        assert info.value.errors()[0]["type"] == "finite_number"


def test_path_point_count_is_bounded() -> None:
    points = [[0.0, -1e-4 * i] for i in range(10_001)]
    (err,) = _errors({"path": {"points_m": points}})
    assert err["type"] == "too_long"


def test_cross_field_checks() -> None:
    (err,) = _errors({"path": PATH, "tentacle": {"magnetic_length_m": 0.02}})
    assert "magnetic_length_m" in err["msg"]
    (err,) = _errors({"path": PATH, "tentacle": {"n_segments": 64, "links_per_segment": 16}})
    assert "512" in err["msg"]
    (err,) = _errors({"path": PATH, "environment": {"insertion_direction": [0.5, -0.5]}})
    assert "unit vector" in err["msg"]
    (err,) = _errors({"path": PATH, "tentacle": {"n_segments": 3},
                      "magnetization": {"mode": "fixed", "vectors_a_m2": [[0.0, 1e-3]]}})
    assert "one vector per segment" in err["msg"]


def test_request_models_are_frozen() -> None:
    r = DesignRequest.model_validate({"path": PATH})
    with pytest.raises(ValidationError):
        r.compare_baseline = False  # type: ignore[misc]


def test_simulation_request_counts_steps_from_the_fields() -> None:
    ok = SimulationRequest.model_validate_json(json.dumps(
        {"magnetization": {"mode": "axial"}, "fields_t": [[0.01, 0.0], [0.0, 0.01]]}))
    assert len(ok.fields_t) == 2 and ok.path is None
    (err,) = _errors({"magnetization": {"mode": "axial"}, "fields_t": [[0.01, 0.0]],
                      "tentacle": {"n_segments": 2}}, SimulationRequest)
    assert "one per insertion step" in err["msg"]
    (err,) = _errors({"magnetization": {"mode": "optimize"}, "fields_t": [[0.01, 0.0]]},
                     SimulationRequest)
    assert err["type"] == "union_tag_invalid"
    (err,) = _errors({"magnetization": {"mode": "axial"}, "fields_t": [[2.0, 0.0]]},
                     SimulationRequest)
    assert err["loc"] == ("fields_t", 0, 0)


def test_canonical_dump_is_the_same_for_explicit_defaults() -> None:
    implicit = DesignRequest.model_validate({"path": PATH})
    explicit = DesignRequest.model_validate_json(json.dumps(
        {"path": PATH, "solver": {"starts": 4}, "tentacle": {"radius_m": 1e-3},
         "validate": False}))

    def canon(r: DesignRequest) -> str:
        return json.dumps(r.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))

    assert canon(implicit) == canon(explicit)


def test_response_ignores_unknown_fields_and_has_null_for_no_clearance(
    design_result_json: dict[str, Any],
) -> None:
    body = {**design_result_json, "added_in_a_later_version": 1}
    r = DesignResponse.model_validate_json(json.dumps(body))
    assert not hasattr(r, "added_in_a_later_version")
    shape = PredictedShape.model_validate(
        {"step": 1, "joint_angles_rad": [0.1], "points_m": [[0, 0], [0, -0.014]],
         "stable": True, "min_hessian_eigenvalue": 1e-4, "snap_through": False,
         "min_clearance_m": None})
    assert shape.min_clearance_m is None
    assert json.loads(shape.model_dump_json())["min_clearance_m"] is None
    with pytest.raises(ValidationError):  # a response never carries infinity
        PredictedShape.model_validate({**shape.model_dump(), "min_clearance_m": math.inf})


def test_problem_document_fields() -> None:
    p = Problem.model_validate({"title": "Not Found", "status": 404})
    assert p.type == "about:blank" and p.errors is None
    schema = Problem.model_json_schema()
    assert {"type", "title", "status", "detail", "instance", "errors"} <= set(schema["properties"])
