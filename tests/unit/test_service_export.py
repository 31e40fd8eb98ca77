"""``GET /v1/designs/{id}/export``: the fabrication and actuation sheet.

The sheet is checked against the design's own SI vectors converted by hand here (mT, A m^2,
degrees from the distal axis / from world +x, computed with atan2 from the vectors and the
insertion direction, not from the design's ``angle_rad``), so a wrong unit, frame or sign in
the export fails whichever code path produced it.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Iterator
from importlib import metadata
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from api_schemas import DesignExport, DesignResponse, Problem
from service import Settings, create_app

PATH = [[0.0, 0.0], [0.002, -0.014], [0.006, -0.027], [0.011, -0.040]]
INSERTION = (0.6, -0.8)  # not an axis: a frame mix-up changes every angle


def body(seed: int = 0) -> dict[str, Any]:
    return {
        "path": {"points_m": PATH},
        "tentacle": {"n_segments": 3},
        "environment": {"insertion_direction": list(INSERTION)},
        "solver": {"starts": 2, "max_iterations": 20, "seed": seed},
        "compare_baseline": False,
    }


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    settings = Settings(db_path=tmp_path_factory.mktemp("export") / "d.sqlite3", workers=1,
                        max_time_limit_s=10.0)
    with TestClient(create_app(settings)) as c:
        yield c


@pytest.fixture(scope="module")
def design(client: TestClient) -> DesignResponse:
    r = client.post("/v1/designs", json=body())
    assert r.status_code == 201, r.text
    return DesignResponse.model_validate_json(r.content)


def _angle_deg(reference: tuple[float, float], v: tuple[float, float]) -> float:
    """Counter-clockwise angle of v from reference [deg], in (-180, 180]."""
    cross = reference[0] * v[1] - reference[1] * v[0]
    dot = reference[0] * v[0] + reference[1] * v[1]
    return math.degrees(math.atan2(cross, dot))


def _tables(text: str) -> list[list[dict[str, str]]]:
    """The CSV's tables (separated by an empty line), each as rows keyed by its header."""
    blocks = [b for b in text.replace("\r\n", "\n").split("\n\n") if b.strip()]
    return [list(csv.DictReader(io.StringIO(b))) for b in blocks]


def _expected_segments(design: DesignResponse) -> list[dict[str, float]]:
    e = (INSERTION[0] / math.hypot(*INSERTION), INSERTION[1] / math.hypot(*INSERTION))
    return [
        {"segment": m.segment, "mx_a_m2": m.vector_a_m2[0], "my_a_m2": m.vector_a_m2[1],
         "magnitude_a_m2": math.hypot(*m.vector_a_m2), "angle_deg": _angle_deg(e, m.vector_a_m2)}
        for m in design.magnetization
    ]


def _expected_steps(design: DesignResponse) -> list[dict[str, float]]:
    return [
        {"step": f.step, "bx_mt": 1000 * f.vector_t[0], "by_mt": 1000 * f.vector_t[1],
         "magnitude_mt": 1000 * math.hypot(*f.vector_t),
         "angle_deg": _angle_deg((1.0, 0.0), f.vector_t)}
        for f in design.fields
    ]


def _assert_rows(got: list[dict[str, Any]], want: list[dict[str, float]]) -> None:
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        assert list(g) == list(w)  # the columns, in order, and no others
        for key, value in w.items():
            assert float(g[key]) == pytest.approx(value, rel=1e-12, abs=1e-12), key


def test_csv_sheet_is_the_designs_vectors_in_bench_units(
    client: TestClient, design: DesignResponse
) -> None:
    assert any(abs(m.angle_rad) > 0.05 for m in design.magnetization)  # a non-trivial design
    r = client.get(f"/v1/designs/{design.id}/export", params={"format": "csv"})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].startswith("text/csv")
    assert design.id in r.headers["content-disposition"]
    segments, steps = _tables(r.text)
    _assert_rows(segments, _expected_segments(design))
    _assert_rows(steps, _expected_steps(design))
    # a planar design has no z columns at all (they appear only when they apply)
    assert "mz_a_m2" not in r.text and "bz_mt" not in r.text


def test_csv_single_table_is_what_a_coil_controller_reads(
    client: TestClient, design: DesignResponse
) -> None:
    r = client.get(f"/v1/designs/{design.id}/export", params={"format": "csv", "table": "steps"})
    assert r.status_code == 200
    (steps,) = _tables(r.text)
    _assert_rows(steps, _expected_steps(design))
    r = client.get(f"/v1/designs/{design.id}/export?format=csv&table=segments")
    (segments,) = _tables(r.text)
    _assert_rows(segments, _expected_segments(design))


def test_json_sheet(client: TestClient, design: DesignResponse) -> None:
    r = client.get(f"/v1/designs/{design.id}/export")  # json is the default
    assert r.status_code == 200 and r.headers["content-type"] == "application/json"
    raw = r.json()
    assert all("mz_a_m2" not in row for row in raw["segments"])
    assert all("bz_mt" not in row for row in raw["steps"])
    sheet = DesignExport.model_validate(raw)
    assert sheet.design_id == design.id and sheet.n_segments == 3
    _assert_rows([row.model_dump(exclude_none=True) for row in sheet.segments],
                 _expected_segments(design))
    _assert_rows([row.model_dump(exclude_none=True) for row in sheet.steps],
                 _expected_steps(design))
    assert sheet.provenance is not None
    assert sheet.provenance.version == metadata.version("magnetic-tentacle-design")
    assert "angle_deg" in sheet.conventions["magnetization_angle"]


def test_bad_id_and_bad_format_are_problem_documents(
    client: TestClient, design: DesignResponse
) -> None:
    r = client.get("/v1/designs/nope/export?format=csv")
    assert r.status_code == 404 and r.headers["content-type"] == "application/problem+json"
    assert "nope" in (Problem.model_validate_json(r.content).detail or "")
    for query in ("format=xlsx", "format=csv&table=fields"):
        r = client.get(f"/v1/designs/{design.id}/export?{query}")
        assert r.status_code == 422, r.text
        problem = Problem.model_validate_json(r.content)
        assert problem.errors and problem.errors[0].loc[0] == "query"


def test_design_carries_provenance(design: DesignResponse) -> None:
    p = design.provenance
    assert p is not None
    assert p.version == metadata.version("magnetic-tentacle-design")
    for name in ("numpy", "scipy", "cvxpy", "clarabel", "osqp", "numba"):
        assert p.solvers[name] == metadata.version(name)
    assert design.diagnostics.solver is not None
    assert p.settings["starts"] == design.diagnostics.solver.starts == 2
    assert p.settings["max_iterations"] == 20 and p.settings["backend"] == "clarabel"


def test_sheet_round_trips_through_a_file(design: DesignResponse, tmp_path: Path) -> None:
    # what `tentacle export result.json` reads: a design saved with --out
    saved = tmp_path / "result.json"
    saved.write_text(design.model_dump_json(), encoding="utf-8")
    again = DesignResponse.model_validate(json.loads(saved.read_text(encoding="utf-8")))
    segments, steps = _tables(DesignExport.from_design(again).to_csv())
    _assert_rows(segments, _expected_segments(design))
    _assert_rows(steps, _expected_steps(design))


def test_clients_export(client: TestClient, design: DesignResponse) -> None:
    import asyncio

    import httpx

    import client as tentacle_client

    with tentacle_client.DesignClient("http://testserver", http_client=client) as api:
        sheet = api.export(design.id)
        assert isinstance(sheet, DesignExport)
        _assert_rows([r.model_dump(exclude_none=True) for r in sheet.steps],
                     _expected_steps(design))
        text = api.export(design.id, "csv", table="segments")
        (segments,) = _tables(text)
        _assert_rows(segments, _expected_segments(design))
        with pytest.raises(tentacle_client.NotFoundError):
            api.export("missing", "csv")
        with pytest.raises(ValueError, match="format"):
            api.export(design.id, "xlsx")  # type: ignore[call-overload]

    async def run_async() -> str:
        transport = httpx.ASGITransport(app=client.app)
        async with httpx.AsyncClient(transport=transport) as http, \
                tentacle_client.AsyncDesignClient("http://testserver", http_client=http) as api:
            return await api.export(design.id, "csv", table="steps")

    (steps,) = _tables(asyncio.run(run_async()))
    _assert_rows(steps, _expected_steps(design))
