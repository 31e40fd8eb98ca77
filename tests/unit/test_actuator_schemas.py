"""api_schemas.actuators: the §9 `actuation.source` variants as strict request models."""

from __future__ import annotations

import json

import pytest
from pydantic import TypeAdapter, ValidationError

from api_schemas.actuators import (
    CoilsSource,
    DipoleCoilSpec,
    FieldSource,
    LoopCoilSpec,
    PermanentMagnetsSource,
    PoseChangeSpec,
    UniformSource,
)

SOURCE = TypeAdapter(FieldSource)

COILS = {
    "kind": "coils",
    "coils": [
        {
            "center_m": [0, 0, 0.15],
            "normal": [0, 0, -1],
            "radius_m": 0.05,
            "turns": 200,
            "resistance_ohm": 1.5,
        },
        {
            "dipoles": [{"position_m": [0.15, 0, 0], "moment_a_m2_per_a": [-1.6, 0, 0]}],
            "resistance_ohm": 2.0,
        },
    ],
    "max_current_a": 10.0,
    "max_power_w": 500.0,
}
MAGNETS = {
    "kind": "permanent_magnets",
    "magnets": [
        {
            "shape": "cylinder",
            "dimensions_m": [0.05, 0.05],
            "remanence_t": 1.3,
            "workspace": {"min_m": [-0.2, -0.2, 0.08], "max_m": [0.2, 0.2, 0.3]},
            "min_distance_m": 0.02,
        },
        {"shape": "cuboid", "dimensions_m": [0.04, 0.04, 0.02], "remanence_t": 1.2},
    ],
}


def _one_error(body: object) -> dict:
    with pytest.raises(ValidationError) as e:
        SOURCE.validate_json(json.dumps(body))
    errors = e.value.errors()
    assert len(errors) == 1, errors
    return errors[0]


def test_the_design_md_variants_validate_from_json():
    assert isinstance(SOURCE.validate_json('{"kind": "uniform"}'), UniformSource)
    coils = SOURCE.validate_json(json.dumps(COILS))
    assert isinstance(coils, CoilsSource)
    assert isinstance(coils.coils[0], LoopCoilSpec) and isinstance(coils.coils[1], DipoleCoilSpec)
    magnets = SOURCE.validate_json(json.dumps(MAGNETS))
    assert isinstance(magnets, PermanentMagnetsSource) and magnets.magnets[0].min_distance_m == 0.02
    # round trip
    assert SOURCE.validate_json(SOURCE.dump_json(coils)) == coils


def test_a_typo_in_a_coil_is_rejected_not_ignored():
    body = json.loads(json.dumps(COILS))
    body["coils"][0]["raduis_m"] = body["coils"][0].pop("radius_m")
    with pytest.raises(ValidationError) as e:
        SOURCE.validate_json(json.dumps(body))
    types = {(err["type"], err["loc"][-1]) for err in e.value.errors()}
    assert ("extra_forbidden", "raduis_m") in types and ("missing", "radius_m") in types


def test_a_coil_radius_in_millimetres_says_lengths_are_in_metres():
    body = json.loads(json.dumps(COILS))
    body["coils"][0]["radius_m"] = 50.0
    err = _one_error(body)
    assert err["type"] == "not_metres" and err["loc"][-1] == "radius_m"
    body = json.loads(json.dumps(COILS))
    body["coils"][0]["center_m"] = [0, 0, 150.0]
    assert _one_error(body)["type"] == "not_metres"


def test_power_limit_needs_every_resistance():
    body = json.loads(json.dumps(COILS))
    del body["coils"][1]["resistance_ohm"]
    err = _one_error(body)
    assert "resistance_ohm" in err["msg"] and "[1]" in err["msg"]


def test_magnet_dimensions_follow_the_shape_and_workspace_is_ordered():
    body = json.loads(json.dumps(MAGNETS))
    body["magnets"][0]["dimensions_m"] = [0.05, 0.05, 0.05]
    assert "[diameter, height]" in _one_error(body)["msg"]
    body = json.loads(json.dumps(MAGNETS))
    body["magnets"][0]["workspace"]["min_m"] = [0.3, -0.2, 0.08]
    assert "min_m must not exceed max_m" in _one_error(body)["msg"]


@pytest.mark.parametrize(
    ("patch", "error_type"),
    [
        ({"kind": "coil"}, "union_tag_invalid"),
        ({"coils": []}, "too_short"),
        ({"max_current_a": -1.0}, "greater_than"),
        ({"max_current_a": "10"}, "float_type"),  # strict: a string is not a number
        (
            {"coils": [{"center_m": [0, 0, 0.1], "normal": [0, 0, 0], "radius_m": 0.05}]},
            "value_error",
        ),
        ({"coils": [{"center_m": [0, 0], "normal": [0, 0, 1], "radius_m": 0.05}]}, "too_short"),
    ],
)
def test_invalid_coil_sets_are_rejected(patch, error_type):
    # without the power limit, so that a coil lacking a resistance is not what fails
    body = {**json.loads(json.dumps(COILS)), "max_power_w": None, **patch}
    assert _one_error(body)["type"] == error_type


def test_non_finite_numbers_are_rejected():
    text = json.dumps(MAGNETS).replace("1.3", "NaN")
    with pytest.raises(ValidationError):
        SOURCE.validate_json(text)


def test_pose_change_bounds():
    assert (
        PoseChangeSpec.model_validate_json('{"position_m": 0.01, "angle_rad": 0.2}').angle_rad
        == 0.2
    )
    with pytest.raises(ValidationError) as e:
        PoseChangeSpec.model_validate_json('{"position_m": 10.0}')
    assert e.value.errors()[0]["type"] == "not_metres"
    with pytest.raises(ValidationError):
        PoseChangeSpec.model_validate_json('{"angle_rad": 4.0}')
