"""The robustness report of 3-D requests on the wire (in-process app, real worker
processes): POST /v1/designs and /v1/simulations with a ``robustness`` block."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from api_schemas import DesignRequest, DesignResponse, SimulationResponse
from service import Settings, convert, create_app
from solvers.robustness import Tolerances, robustness_report

PATH3 = [[0.0, 0.0, 0.0], [0.001, -0.014, 0.001], [0.003, -0.028, 0.002]]
SPEC = {"remanence_rel": 0.1, "young_modulus_rel": 0.2, "magnetization_angle_rad": 0.087,
        "field_rel": 0.02, "samples": 4, "seed": 3}


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    settings = Settings(
        db_path=tmp_path_factory.mktemp("robustness3d") / "designs.sqlite3",
        workers=1, max_queue=4, max_time_limit_s=60.0, max_starts=1, max_iterations=20,
    )
    with TestClient(create_app(settings)) as c:
        yield c


def test_a_3d_design_carries_the_report_the_library_gives_for_its_inputs(
    client: TestClient,
) -> None:
    r = client.post("/v1/designs", json={
        "path": {"points_m": PATH3}, "tentacle": {"n_segments": 2},
        "solver": {"starts": 1, "max_iterations": 10, "seed": 0}, "compare_baseline": False,
        "robustness": SPEC,
    })
    assert r.status_code == 201, r.text
    design = DesignResponse.model_validate_json(r.content)
    rep = design.robustness
    assert rep is not None and rep.samples == 4 and rep.reference == "desired"
    assert len(design.magnetization[0].vector_a_m2) == 3
    assert rep.nominal_shape_rms_m == pytest.approx(design.metrics.shape_rms_m, rel=1e-9)
    request = DesignRequest.model_validate_json(r.request.content)
    problem = convert.to_problem(request, max_segments=64)
    mu = np.array([m.vector_a_m2 for m in design.magnetization])
    B = np.array([f.vector_t for f in design.fields])
    here = robustness_report(
        problem.tentacle, problem.environment, mu, B,
        Tolerances(field_rel=0.02, samples=4, seed=3),
        obstacles=problem.obstacles, desired=problem.desired, max_field=problem.max_field,
    )
    assert rep.admissible_fraction == here.admissible_fraction
    assert rep.shape_rms_m.mean == pytest.approx(here.shape_rms.mean, rel=1e-9)
    assert rep.shape_rms_m.max == pytest.approx(here.shape_rms.max, rel=1e-9)
    assert rep.sensitivity is not None and here.sensitivity is not None
    assert rep.sensitivity.magnetization_angle_rad.shape_rms_m == pytest.approx(
        here.sensitivity["magnetization_angle"].shape_rms, rel=1e-9)


def test_a_3d_simulation_reports_the_spread_around_its_nominal_shapes(
    client: TestClient,
) -> None:
    sim: dict[str, Any] = {"magnetization": {"mode": "axial"},
                           "fields_t": [[0.004, 0.0, 0.002], [0.004, 0.0, 0.002]]}
    r = client.post("/v1/simulations", json={**sim, "robustness": {"samples": 3}})
    assert r.status_code == 200, r.text
    out = SimulationResponse.model_validate_json(r.content)
    assert len(out.shapes[0].points_m[0]) == 3
    rep = out.robustness
    assert rep is not None and rep.reference == "nominal" and rep.samples == 3
    assert rep.nominal_shape_rms_m == 0.0
    assert rep.shape_rms_m.max is not None and rep.shape_rms_m.max > 0.0


def test_a_3d_robust_design_carries_the_report_of_the_design_it_returns(
    client: TestClient,
) -> None:
    """Robust design in 3-D: the robust phase's candidate is listed and the report is the
    library's for the returned inputs, whichever design the verdict kept."""
    r = client.post("/v1/designs", json={
        "path": {"points_m": PATH3}, "tentacle": {"n_segments": 2},
        "solver": {"starts": 1, "max_iterations": 10, "seed": 0}, "compare_baseline": False,
        "robustness": {**SPEC, "optimize": True},
    })
    assert r.status_code == 201, r.text
    design = DesignResponse.model_validate_json(r.content)
    labels = [c.label for c in design.diagnostics.candidates]
    assert "robust (sampled tentacles)" in labels
    rep = design.robustness
    assert rep is not None and rep.samples == 4
    request = DesignRequest.model_validate_json(r.request.content)
    problem = convert.to_problem(request, max_segments=64)
    mu = np.array([m.vector_a_m2 for m in design.magnetization])
    B = np.array([f.vector_t for f in design.fields])
    here = robustness_report(
        problem.tentacle, problem.environment, mu, B,
        Tolerances(field_rel=0.02, samples=4, seed=3),
        obstacles=problem.obstacles, desired=problem.desired, max_field=problem.max_field,
    )
    assert rep.admissible_fraction == here.admissible_fraction
    assert rep.shape_rms_m.p95 == pytest.approx(here.shape_rms.p95, rel=1e-9)
