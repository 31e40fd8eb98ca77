"""The robustness report on the wire: POST /v1/designs and /v1/simulations (in-process app,
real worker processes)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from api_schemas import DesignRequest, DesignResponse, Problem, SimulationResponse
from service import Settings, convert, create_app
from solvers.robustness import Tolerances, robustness_report

PATH = [[0.0, 0.0], [0.001, -0.014], [0.003, -0.028], [0.004, -0.042], [0.004, -0.056]]


def body(seed: int = 0, **extra: Any) -> dict[str, Any]:
    out: dict[str, Any] = {
        "path": {"points_m": PATH},
        "tentacle": {"n_segments": 3},
        "solver": {"starts": 1, "max_iterations": 10, "seed": seed},
        "compare_baseline": False,
    }
    out.update(extra)
    return out


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    settings = Settings(
        db_path=tmp_path_factory.mktemp("robustness") / "designs.sqlite3",
        workers=1, max_queue=4, max_time_limit_s=20.0, max_starts=2, max_iterations=50,
    )
    with TestClient(create_app(settings)) as c:
        yield c


def _problem(response: Any, status: int) -> Problem:
    assert response.status_code == status, response.text
    assert response.headers["content-type"] == "application/problem+json"
    return Problem.model_validate_json(response.content)


def test_a_design_with_tolerances_carries_the_report_reproducible_from_its_seed(
    client: TestClient,
) -> None:
    spec = {"remanence_rel": 0.1, "young_modulus_rel": 0.2, "magnetization_angle_rad": 0.087,
            "field_rel": 0.02, "samples": 16, "seed": 5}
    r = client.post("/v1/designs", json=body(1, robustness=spec))
    assert r.status_code == 201, r.text
    design = DesignResponse.model_validate_json(r.content)
    rep = design.robustness
    assert rep is not None and rep.samples == 16 and rep.reference == "desired"
    assert rep.tolerances.model_dump() == spec
    lo, hi = rep.admissible_fraction_interval
    assert lo <= rep.admissible_fraction <= hi
    assert rep.nominal_admissible == design.assessment.admissible  # type: ignore[union-attr]
    assert rep.nominal_shape_rms_m == pytest.approx(design.metrics.shape_rms_m, rel=1e-12)
    # the same numbers from the library, in this process, on the design's returned inputs
    request = DesignRequest.model_validate_json(r.request.content)
    problem = convert.to_problem(request, max_segments=64)
    mu = np.array([m.vector_a_m2 for m in design.magnetization])
    B = np.array([f.vector_t for f in design.fields])
    here = robustness_report(
        problem.tentacle, problem.environment, mu, B,
        Tolerances(field_rel=0.02, samples=16, seed=5),
        obstacles=problem.obstacles, desired=problem.desired, max_field=problem.max_field,
    )
    assert rep.admissible_fraction == here.admissible_fraction
    assert rep.shape_rms_m.mean == pytest.approx(here.shape_rms.mean, rel=1e-9)
    assert rep.shape_rms_m.p95 == pytest.approx(here.shape_rms.p95, rel=1e-9)
    assert [(f.step, f.cause, f.fraction) for f in rep.failures] == [
        (f.step, f.cause, f.fraction) for f in here.failures
    ]
    assert rep.sensitivity is not None and here.sensitivity is not None
    assert rep.sensitivity.magnetization_angle_rad.shape_rms_m == pytest.approx(
        here.sensitivity["magnetization_angle"].shape_rms, rel=1e-9)
    assert len(rep.sensitivity.remanence_rel.parts_m_per_unit) == 3
    assert len(rep.sensitivity.young_modulus_rel.parts_m_per_unit) == 1
    # stored with the design
    got = client.get(f"/v1/designs/{design.id}").json()
    assert got["robustness"] == r.json()["robustness"]


def test_without_tolerances_there_is_no_report_and_tolerances_are_another_request(
    client: TestClient,
) -> None:
    plain = DesignRequest.model_validate(body(2))
    r = client.post("/v1/designs", json=body(2))
    assert r.status_code == 201 and r.json()["robustness"] is None
    asked = DesignRequest.model_validate(body(2, robustness={}))
    assert convert.canonical_request(asked) != convert.canonical_request(plain)
    with_report = client.post("/v1/designs", json=body(2, robustness={"samples": 4}))
    assert with_report.status_code == 201  # another request: solved, not the stored one
    assert with_report.json()["robustness"]["samples"] == 4


def test_robust_design_returns_a_candidate_of_the_design_with_its_report(
    client: TestClient,
) -> None:
    r = client.post("/v1/designs", json=body(3, robustness={"optimize": True, "samples": 8}))
    assert r.status_code == 201, r.text
    design = DesignResponse.model_validate_json(r.content)
    assert design.robustness is not None and design.robustness.samples == 8
    labels = {c.label for c in design.diagnostics.candidates}
    assert design.diagnostics.selected in labels
    # the report is the returned design's: its nominal verdict is the design's assessment
    assert design.robustness.nominal_admissible == design.assessment.admissible  # type: ignore[union-attr]
    assert design.robustness.nominal_shape_rms_m == pytest.approx(
        design.metrics.shape_rms_m, rel=1e-12)


def test_an_angle_in_degrees_is_a_located_422(client: TestClient) -> None:
    p = _problem(client.post("/v1/designs",
                             json=body(4, robustness={"magnetization_angle_rad": 5.0})), 422)
    assert p.errors and p.errors[0].loc == ["body", "robustness", "magnetization_angle_rad"]
    p = _problem(client.post("/v1/designs", json=body(4, robustness={"samples": 0})), 422)
    assert p.errors and p.errors[0].loc == ["body", "robustness", "samples"]


def test_a_simulation_reports_the_spread_around_its_nominal_shapes(client: TestClient) -> None:
    sim = {"magnetization": {"mode": "axial"}, "fields_t": [[0.004, 0.0], [0.004, 0.0]]}
    r = client.post("/v1/simulations", json={**sim, "robustness": {"samples": 8}})
    assert r.status_code == 200, r.text
    out = SimulationResponse.model_validate_json(r.content)
    rep = out.robustness
    assert rep is not None and rep.reference == "nominal" and rep.samples == 8
    assert rep.nominal_shape_rms_m == 0.0  # the nominal shapes are their own reference
    assert rep.shape_rms_m.max is not None and rep.shape_rms_m.max > 0.0
    zero = {"remanence_rel": 0.0, "young_modulus_rel": 0.0, "magnetization_angle_rad": 0.0,
            "samples": 3}
    flat = SimulationResponse.model_validate_json(
        client.post("/v1/simulations", json={**sim, "robustness": zero}).content).robustness
    assert flat is not None
    assert flat.shape_rms_m.max == 0.0 and flat.admissible_fraction == 1.0
    assert client.post("/v1/simulations", json=sim).json()["robustness"] is None


def test_the_cli_asks_for_the_default_tolerances_and_prints_the_report(
    tmp_path: Any, capsys: pytest.CaptureFixture[str]
) -> None:
    import json

    from tentacle_cli.main import main

    request = tmp_path / "design.json"
    request.write_text(json.dumps(body(6)))
    out = tmp_path / "result.json"
    assert main(["design", str(request), "--local", "--robust", "-q", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "robustness: 64 sampled tentacles (remanence +-10 %, Young's modulus +-20 %, " \
           "magnetisation +-5.0 deg" in printed
    saved = DesignResponse.model_validate_json(out.read_text())
    assert saved.robustness is not None and saved.robustness.samples == 64
    mean_mm = f"{saved.robustness.shape_rms_m.mean * 1e3:.3f}"  # type: ignore[operator]
    lines = printed.splitlines()
    report = next(i for i, line in enumerate(lines) if line.startswith("robustness:"))
    assert any(line.strip().startswith("full-shape RMS, 2-D [mm]") and mean_mm in line
               for line in lines[report : report + 6])
    # without the flag: no report
    assert main(["design", str(request), "--local", "-q", "--out", str(out)]) == 0
    assert DesignResponse.model_validate_json(out.read_text()).robustness is None
