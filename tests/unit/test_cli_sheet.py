"""The command line without a service: help texts, ``--version``, ``serve --help``'s settings,
``tentacle export`` of a result file and the fabrication sheet in ``tentacle design``'s table.

The design used here is written by hand with known angles (segment s magnetised at
``ANGLES_DEG[s - 1]`` from its axis, the field of step k at ``FIELD_DEG[k - 1]`` from +x), so
the sheet is checked against numbers chosen before the code saw them.
"""

from __future__ import annotations

import csv
import io
import json
import math
from importlib import metadata
from pathlib import Path
from typing import Any

import pytest

from api_schemas import DesignResponse
from service.settings import Settings
from tentacle_cli._tables import design_table
from tentacle_cli.main import build_parser, main

C = 1.87e-3  # [A m^2] the default segment's moment
ANGLES_DEG = [0.0, 90.0, -135.0]  # from the distal axis (0, -1), counter-clockwise
FIELD_DEG = [30.0, 180.0, -60.0]  # from world +x
FIELD_MT = [5.0, 12.5, 20.0]


def _rot(deg: float, v: tuple[float, float]) -> tuple[float, float]:
    a = math.radians(deg)
    return (math.cos(a) * v[0] - math.sin(a) * v[1], math.sin(a) * v[0] + math.cos(a) * v[1])


def hand_design() -> dict[str, Any]:
    n = len(ANGLES_DEG)
    shape = {"step": 1, "joint_angles_rad": [0.0], "points_m": [[0.0, 0.0], [0.0, -0.014]],
             "stable": True, "min_hessian_eigenvalue": 1e-4, "snap_through": False}
    metrics = dict.fromkeys(("tip_rms_x_m", "shape_rms_x_m", "final_tip_x_m", "tip_rms_m",
                             "shape_rms_m", "final_tip_m", "residual_norm_n_m"), 1e-4)
    return {
        "id": "0123abcd", "created_at": "2026-01-01T00:00:00Z", "status": "converged",
        "message": "hand-made",
        "magnetization": [
            {"segment": s + 1, "vector_a_m2": list(_rot(a, (0.0, -C))),
             "angle_rad": math.radians(a)} for s, a in enumerate(ANGLES_DEG)
        ],
        "fields": [
            {"step": k + 1, "vector_t": [b * 1e-3 * math.cos(math.radians(a)),
                                         b * 1e-3 * math.sin(math.radians(a))]}
            for k, (a, b) in enumerate(zip(FIELD_DEG, FIELD_MT, strict=True))
        ],
        "shapes": [{**shape, "step": k + 1} for k in range(n)],
        "desired": {"joint_angles_rad": [0.0], "points_m": [[0.0, 0.0], [0.0, -0.014]]},
        "metrics": metrics,
        "diagnostics": {"iterations": 3, "solve_time_s": 0.1, "starts": 1},
    }


@pytest.fixture
def result_file(tmp_path: Path) -> Path:
    path = tmp_path / "result.json"
    path.write_text(json.dumps(hand_design()), encoding="utf-8")
    return path


def test_every_subcommand_has_help_and_a_description() -> None:
    parser = build_parser()
    (commands,) = [a for a in parser._actions if a.dest == "command"]
    assert set(commands.choices) >= {"serve", "design", "simulate", "sweep", "export",
                                     "scenarios"}
    helps = {a.dest: a.help for a in commands._choices_actions}
    for name, sub in commands.choices.items():
        assert helps.get(name), f"{name} has no help line"
        assert sub.description, f"{name} has no description"


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0
    assert metadata.version("magnetic-tentacle-design") in capsys.readouterr().out


def test_serve_help_lists_every_setting_and_the_db_default(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with pytest.raises(SystemExit):
        main(["serve", "--help"])
    out = capsys.readouterr().out
    for name in Settings.model_fields:
        assert f"TENTACLE_{name.upper()} = " in out, name
    assert str(Settings.model_fields["db_path"].default) in out.split("settings")[0]
    assert "TENTACLE_MAX_QUEUE = 64" in out  # the default, as Settings has it
    assert Settings.model_fields["max_queue"].default == 64


def _rows(text: str) -> list[list[dict[str, str]]]:
    blocks = [b for b in text.replace("\r\n", "\n").split("\n\n") if b.strip()]
    return [list(csv.DictReader(io.StringIO(b))) for b in blocks]


def test_export_of_a_result_file_gives_the_chosen_angles(
    result_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["export", str(result_file)]) == 0
    segments, steps = _rows(capsys.readouterr().out)
    assert [float(r["angle_deg"]) for r in segments] == pytest.approx(ANGLES_DEG, abs=1e-9)
    assert [float(r["magnitude_a_m2"]) for r in segments] == pytest.approx([C] * 3)
    assert [float(r["angle_deg"]) for r in steps] == pytest.approx(FIELD_DEG, abs=1e-9)
    assert [float(r["magnitude_mt"]) for r in steps] == pytest.approx(FIELD_MT)
    assert float(steps[0]["bx_mt"]) == pytest.approx(5.0 * math.cos(math.radians(30)))

    out = tmp_path / "steps.csv"
    assert main(["export", str(result_file), "--table", "steps", "--out", str(out)]) == 0
    (only,) = _rows(out.read_text(encoding="utf-8"))
    assert list(only[0]) == ["step", "bx_mt", "by_mt", "magnitude_mt", "angle_deg"]

    out = tmp_path / "sheet.json"
    assert main(["export", str(result_file), "--format", "json", "--out", str(out)]) == 0
    sheet = json.loads(out.read_text(encoding="utf-8"))
    assert [r["segment"] for r in sheet["segments"]] == [1, 2, 3]
    assert sheet["steps"][2]["magnitude_mt"] == pytest.approx(20.0)


def test_export_refuses_what_is_not_a_design(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "request.json"
    bad.write_text(json.dumps({"path": {"points_m": [[0, 0], [0, -0.03]]}}), encoding="utf-8")
    assert main(["export", str(bad)]) == 2
    assert "is not a design result" in capsys.readouterr().err
    assert main(["export", str(bad), "--format", "json", "--table", "steps"]) == 2


def test_design_table_shows_angle_per_segment_and_field_per_step() -> None:
    text = design_table(DesignResponse.model_validate(hand_design()))
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("magnetisation"))
    seg_rows = [line.split() for line in lines[start + 2 : start + 5]]
    assert [int(r[0]) for r in seg_rows] == [1, 2, 3]
    assert [float(r[1]) for r in seg_rows] == pytest.approx(ANGLES_DEG, abs=0.05)
    start = next(i for i, line in enumerate(lines) if line.startswith("field per"))
    step_rows = [line.split() for line in lines[start + 2 : start + 5]]
    assert [float(r[1]) for r in step_rows] == pytest.approx(FIELD_MT, abs=0.005)
    assert [float(r[2]) for r in step_rows] == pytest.approx(FIELD_DEG, abs=0.05)
