"""The seams of the wire contract: names fixed by docs/wire-format.md, the status values shared with
solvers, the import boundary of api_schemas, and the OpenAPI document as a snapshot."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import get_args

from pydantic import BaseModel

from api_schemas import (
    ActuationSpec,
    Baseline,
    DesignRequest,
    DesignResponse,
    DesignStatus,
    EnvironmentSpec,
    MagneticMaterial,
    PredictedShape,
    ShapeMetrics,
    SolverSpec,
    TentacleSpec,
)
from service import Settings, create_app
from solvers.result import DesignStatus as SolverStatus

SNAPSHOT = Path(__file__).with_name("openapi.snapshot.json")


def _fields(model: type[BaseModel]) -> set[str]:
    return {f.alias or name for name, f in model.model_fields.items()}


def test_design_md_wire_names_are_all_present() -> None:
    assert {"path", "obstacles", "tentacle", "environment", "magnetization", "actuation",
            "solver", "compare_baseline"} <= _fields(DesignRequest)
    assert {"n_segments", "segment_length_m", "radius_m", "links_per_segment",
            "magnetic_length_m", "magnetic_distal", "plain", "magnetic"} <= _fields(TentacleSpec)
    assert {"young_modulus_pa", "density_kg_per_m3", "remanence_t"} <= _fields(MagneticMaterial)
    assert {"gravity_m_per_s2", "insertion_direction"} <= _fields(EnvironmentSpec)
    assert {"max_field_t", "max_field_change_t"} <= _fields(ActuationSpec)
    assert {"starts", "seed", "max_iterations", "time_limit_s", "backend"} <= _fields(SolverSpec)
    assert {"id", "status", "message", "magnetization", "fields", "shapes", "desired",
            "metrics", "baseline", "warnings", "diagnostics"} <= _fields(DesignResponse)
    assert {"step", "joint_angles_rad", "points_m", "stable", "min_hessian_eigenvalue",
            "snap_through", "min_clearance_m", "contacts"} <= _fields(PredictedShape)
    assert {"tip_rms_x_m", "shape_rms_x_m", "final_tip_x_m", "tip_rms_m", "shape_rms_m",
            "final_tip_m", "residual_norm_n_m"} <= _fields(ShapeMetrics)
    assert {"shapes", "fields", "metrics", "shape_error_reduction"} <= _fields(Baseline)


def test_status_values_are_the_solvers_statuses() -> None:
    assert set(get_args(DesignStatus)) == {s.value for s in SolverStatus}


def test_api_schemas_imports_only_pydantic_and_the_standard_library() -> None:
    code = (
        "import sys, api_schemas\n"
        "bad = {'numpy', 'scipy', 'cvxpy', 'solvers', 'service', 'fastapi', 'starlette',"
        " 'httpx', 'client'}\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "[]"


def test_openapi_document_matches_the_snapshot(tmp_path: Path) -> None:
    """A change to the contract shows up here as a diff to review. After an intended change:
    TENTACLE_UPDATE_OPENAPI_SNAPSHOT=1 pytest tests/contract/test_service_contract.py"""
    doc = create_app(Settings(db_path=tmp_path / "unused.sqlite3", workers=1)).openapi()
    text = json.dumps(doc, indent=1, sort_keys=True) + "\n"
    if os.environ.get("TENTACLE_UPDATE_OPENAPI_SNAPSHOT") == "1":
        SNAPSHOT.write_text(text)
    assert SNAPSHOT.exists(), "no snapshot: run once with TENTACLE_UPDATE_OPENAPI_SNAPSHOT=1"
    assert json.loads(SNAPSHOT.read_text()) == doc
