"""The POST's fast paths (issue 16: the cost around the design) serve the same bytes.

A design POST now makes the body it serves from the response model (``convert.
served_design_json``) instead of writing the full JSON, parsing it back and writing it
again without the iteration log (``convert.strip_history``), and ``store.put`` no longer
reads back the row it has just inserted. Each must give exactly what the slow path gives:
the same text, the same stored row.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from service import Settings, convert, create_app
from service.store import open_stores

PATH = [[0.0, 0.0], [0.001, -0.014], [0.003, -0.028], [0.004, -0.042], [0.004, -0.056]]


def body(seed: int, **solver: Any) -> dict[str, Any]:
    return {
        "path": {"points_m": PATH},
        "tentacle": {"n_segments": 2},
        "solver": {"starts": 1, "max_iterations": 30, "seed": seed, **solver},
        "compare_baseline": seed % 2 == 0,  # with and without a baseline design
    }


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    settings = Settings(db_path=tmp_path_factory.mktemp("fast") / "designs.sqlite3",
                        workers=1, max_time_limit_s=10.0)
    with TestClient(create_app(settings)) as c:
        deadline = time.monotonic() + 120
        while c.get("/readyz").status_code == 503:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        yield c


@pytest.mark.parametrize("seed", [1, 2])
def test_a_solved_post_serves_what_the_store_serves(client: TestClient, seed: int) -> None:
    # the POST that solved it takes the fast path; a GET of the id and a repeated POST (a
    # cache hit) strip the stored JSON as before: every byte the same
    first = client.post("/v1/designs", json=body(seed))
    assert first.status_code == 201, first.text
    design_id = first.json()["id"]
    assert first.json()["diagnostics"].get("history") is None
    got = client.get(f"/v1/designs/{design_id}")
    assert got.status_code == 200 and got.content == first.content
    again = client.post("/v1/designs", json=body(seed))
    assert again.status_code == 200 and again.headers["x-design-cache"] == "hit"
    assert again.content == first.content
    # the stored text itself (with its log) is what strip_history turns into that body
    full = client.get(f"/v1/designs/{design_id}?include=history")
    assert full.json()["diagnostics"]["history"]  # the log is there, and left out above
    assert convert.strip_history(full.text).encode() == first.content


def test_a_post_asking_for_the_history_gets_the_stored_text(client: TestClient) -> None:
    r = client.post("/v1/designs", json=body(3, history=True))
    assert r.status_code == 201, r.text
    assert r.json()["diagnostics"]["history"]
    full = client.get(f"/v1/designs/{r.json()['id']}?include=history")
    assert full.content == r.content


def test_served_design_json_is_strip_history_of_the_full_json(client: TestClient) -> None:
    from api_schemas import DesignResponse

    r = client.get(f"/v1/designs/{client.post('/v1/designs', json=body(4)).json()['id']}"
                   "?include=history")
    response = DesignResponse.model_validate_json(r.content)
    assert response.diagnostics.history  # a log to leave out
    assert convert.served_design_json(response) == \
        convert.strip_history(response.model_dump_json())


def test_put_returns_the_row_it_stored(tmp_path: Path) -> None:
    # put no longer reads an inserted row back: what it returns must be what get() reads
    store, _jobs = open_stores(Settings(db_path=tmp_path / "d.sqlite3"))
    created = datetime(2026, 12, 17, 18, 0, 0, 123456, tzinfo=UTC)
    for status, rms in (("converged", 1.25e-5), ("time_limit", None)):
        design_id = f"{len(status):032x}"
        stored, inserted = store.put(
            design_id=design_id, created_at=created, cache_key=f"key-{status}",
            request_json="{}", response_json='{"a":1}', status=status, n_segments=3,
            shape_rms_x_m=rms,
        )
        assert inserted
        assert stored == store.get(design_id)
    # a second answer of the same key is not written: the first one comes back
    twin, inserted = store.put(
        design_id="f" * 32, created_at=created, cache_key="key-converged",
        request_json="{}", response_json='{"b":2}', status="converged", n_segments=3,
        shape_rms_x_m=0.5,
    )
    assert not inserted and twin == store.get(f"{len('converged'):032x}")
