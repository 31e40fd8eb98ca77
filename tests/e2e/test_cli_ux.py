"""``tentacle design`` shows what a design is worth (the assessment) and asks for the
per-iteration log only with ``--history``, locally and against the live service."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from api_schemas import DesignResponse
from tentacle_cli.main import main

REQUEST = {
    "path": {"points_m": [[0.0, 0.0], [0.001, -0.014], [0.003, -0.028], [0.004, -0.042]]},
    "obstacles": [{"center_m": [0.009, -0.030], "radius_m": 0.002},
                  {"polyline_m": [[-0.005, 0.0], [-0.005, -0.045]]}],
    "solver": {"starts": 1, "max_iterations": 15, "time_limit_s": 20.0},
}


@pytest.mark.parametrize("where", ["local", "remote"])
def test_design_prints_the_assessment_and_history_only_on_request(
    where: str, live_server: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    request = tmp_path / "request.json"
    request.write_text(json.dumps(REQUEST), encoding="utf-8")
    args = ["--local"] if where == "local" else ["--url", live_server]
    out = tmp_path / "result.json"
    assert main(["design", str(request), *args, "-q", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    result = DesignResponse.model_validate_json(out.read_text())
    assert result.assessment is not None
    assert f"  assessment: {result.assessment.summary}" in printed
    flags = f"admissible {'yes' if result.assessment.admissible else 'NO'}, follows_path "
    assert flags in printed and "within_field_limit" in printed
    assert json.loads(out.read_text())["diagnostics"].get("history") is None  # not asked for

    assert main(["design", str(request), *args, "-q", "--out", str(out), "--history"]) == 0
    capsys.readouterr()
    logged = DesignResponse.model_validate_json(out.read_text())
    assert logged.diagnostics.history is not None
    assert len(logged.diagnostics.history) == logged.diagnostics.iterations >= 1
