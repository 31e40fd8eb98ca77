"""The service's own words: a malformed body is described by line and column."""

from __future__ import annotations

import json
from collections.abc import Iterator

import pytest
from fastapi.testclient import TestClient

from api_schemas import Problem
from service import Settings, create_app

BROKEN = [
    b'{\n  "path": {\n    "points_m" [[0, 0], [0, -0.03]]}}',  # a missing colon
    b'{"path": {"points_m": [[0, 0], [0, -0.03]]},\n "tentacle": {"n_segments": 2,}}',
    b"{not json",
]


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    settings = Settings(db_path=tmp_path_factory.mktemp("words") / "d.sqlite3", workers=1)
    with TestClient(create_app(settings)) as c:
        yield c


@pytest.mark.parametrize("body", BROKEN)
def test_malformed_json_names_line_column_and_character(client: TestClient, body: bytes) -> None:
    with pytest.raises(json.JSONDecodeError) as info:
        json.loads(body)
    truth = info.value  # the standard library's own reading of where the body breaks
    r = client.post("/v1/designs", content=body, headers={"content-type": "application/json"})
    assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json"
    problem = Problem.model_validate_json(r.content)
    assert problem.detail == (
        f"the body is not valid JSON: {truth.msg} at line {truth.lineno}, column "
        f"{truth.colno} (character {truth.pos})"
    )
    assert problem.errors is not None
    assert [(e.loc, e.type) for e in problem.errors] == [(["body"], "json_invalid")]
