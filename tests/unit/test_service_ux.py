"""What a user of the service sees (issue 12): errors that name the field and the fix, paths
longer than the tentacle, responses of a sensible size, truthful caching and echoes.

Solves are tiny wherever only the answer's form is under test; they run through the real
solvers in real worker processes.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from api_schemas import DesignRequest, DesignResponse, Problem
from service import Settings, create_app

PATH_56MM = [[0.0, 0.0], [0.001, -0.014], [0.003, -0.028], [0.004, -0.042], [0.004, -0.056]]
QUICK = {"starts": 1, "max_iterations": 10}


def line(length_m: float) -> dict[str, Any]:
    return {"points_m": [[0.0, 0.0], [0.0, -length_m]]}


def problem_of(response: Any, status: int, type_: str | None = None) -> Problem:
    assert response.status_code == status, response.text
    assert response.headers["content-type"] == "application/problem+json"
    problem = Problem.model_validate_json(response.content)
    assert problem.status == status and problem.detail
    if type_ is not None:
        assert problem.type == type_
    return problem


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    settings = Settings(db_path=tmp_path_factory.mktemp("ux") / "designs.sqlite3", workers=2,
                        max_queue=8, max_time_limit_s=30.0, max_segments=16, max_links=64)
    with TestClient(create_app(settings)) as c:
        yield c


# ------------------------------------------------------------------- units: metres
def test_a_path_in_millimetres_is_one_422_that_says_metres(client: TestClient) -> None:
    body = {"path": {"points_m": [[0, 0], [1.2, -13.9], [3.1, -27.8], [1.0, -41.6]]}}
    p = problem_of(client.post("/v1/designs", json=body), 422,
                   "urn:tentacle:problem:invalid-request")
    assert p.errors is not None and len(p.errors) == 1  # not one per coordinate
    (error,) = p.errors
    assert error.loc == ["body", "path", "points_m"] and error.type == "not_metres"
    assert p.detail is not None and p.detail.startswith("path.points_m: lengths are in metres")
    assert "millimetres" in p.detail and "divide every length by 1000" in p.detail


def test_obstacles_in_millimetres_say_metres_too(client: TestClient) -> None:
    body = {"path": line(0.05),
            "obstacles": [{"center_m": [7.0, -20.0], "radius_m": 2.0},
                          {"polyline_m": [[4.0, 0.0], [4.0, -60.0]]}]}
    p = problem_of(client.post("/v1/designs", json=body), 422)
    assert p.errors is not None
    assert {tuple(e.loc): e.type for e in p.errors} == {
        ("body", "obstacles", 0, "center_m"): "not_metres",
        ("body", "obstacles", 0, "radius_m"): "not_metres",
        ("body", "obstacles", 1, "polyline_m"): "not_metres",
    }
    assert all("lengths are in metres" in e.msg for e in p.errors)


# ---------------------------------------------------------- zero fixed magnetisation
def test_a_zero_fixed_magnetisation_is_422_naming_the_segment(client: TestClient) -> None:
    body = {"path": line(0.028), "tentacle": {"n_segments": 2}, "solver": QUICK,
            "magnetization": {"mode": "fixed", "vectors_a_m2": [[0.0, -1.87e-3], [0.0, 0.0]]}}
    p = problem_of(client.post("/v1/designs", json=body), 422,
                   "urn:tentacle:problem:invalid-problem")
    assert p.errors and p.errors[0].loc == ["body", "magnetization", "vectors_a_m2", 1]
    assert "segment 2" in str(p.detail) and "zero" in str(p.detail)
    # nearly zero (a thousandth of the saturation moment is the floor) is refused as well
    body["magnetization"]["vectors_a_m2"] = [[1e-9, 0.0], [0.0, -1.87e-3]]
    p = problem_of(client.post("/v1/designs", json=body), 422)
    assert p.errors and p.errors[0].loc == ["body", "magnetization", "vectors_a_m2", 0]
    assert "nearly zero" in str(p.detail)


def test_a_zero_magnetisation_in_a_simulation_is_422_as_well(client: TestClient) -> None:
    body = {"magnetization": {"mode": "fixed", "vectors_a_m2": [[0.0, 0.0]]},
            "fields_t": [[0.005, 0.0]]}
    p = problem_of(client.post("/v1/simulations", json=body), 422)
    assert p.errors and p.errors[0].loc == ["body", "magnetization", "vectors_a_m2", 0]


# ---------------------------------------------------- paths longer than the tentacle
def test_a_path_between_whole_segments_is_followed_to_its_end(client: TestClient) -> None:
    body = {"path": line(0.050), "solver": QUICK, "compare_baseline": False}
    r = client.post("/v1/designs", json=body)
    assert r.status_code == 201, r.text
    design = DesignResponse.model_validate_json(r.content)
    assert len(design.magnetization) == 4
    assert design.desired.points_m[-1] == pytest.approx((0.0, -0.056), abs=1e-12)
    (note,) = [w for w in design.warnings if "straight on past the end" in w]
    assert "6.0 mm" in note and "n_segments = 3 would stop 8.0 mm short" in note


def test_given_n_segments_shorter_than_the_path_warns_of_the_rest(client: TestClient) -> None:
    body = {"path": line(0.050), "tentacle": {"n_segments": 3}, "solver": QUICK,
            "compare_baseline": False}
    r = client.post("/v1/designs", json=body)
    assert r.status_code == 201, r.text
    design = DesignResponse.model_validate_json(r.content)
    assert len(design.magnetization) == 3
    assert any("last 8.0 mm" in w and "not followed" in w for w in design.warnings)


def test_a_path_needing_more_segments_than_the_server_allows_is_422(
    client: TestClient,
) -> None:
    p = problem_of(client.post("/v1/designs", json={"path": line(0.5)}), 422,
                   "urn:tentacle:problem:limit-exceeded")
    assert p.errors and p.errors[0].loc == ["body", "path", "points_m"]
    assert "needs at least 36 segments" in str(p.detail) and "at most 16" in str(p.detail)


def test_simulation_warns_when_its_fields_cover_only_part_of_the_path(
    client: TestClient,
) -> None:
    body = {"magnetization": {"mode": "axial"}, "fields_t": [[0.0, -0.005]] * 2,
            "path": {"points_m": PATH_56MM}}
    r = client.post("/v1/simulations", json=body)
    assert r.status_code == 200, r.text
    assert any("not followed" in w for w in r.json()["warnings"])


# ----------------------------------------------------------- 404 and 405 in words
@pytest.mark.parametrize("path", ["/v1/nothing", "/v2/designs", "/v1/designs/" + "0" * 32,
                                  "/v1/designs/" + "0" * 32 + "/request", "/v1/jobs",
                                  "/v1/jobs/" + "0" * 32, "/v1/sweeps/" + "0" * 32])
def test_every_404_has_a_detail(client: TestClient, path: str) -> None:
    problem_of(client.get(path), 404)


def test_a_404_names_every_resource_root(client: TestClient) -> None:
    p = problem_of(client.get("/v1/nothing"), 404)
    for root in ("/v1/designs", "/v1/jobs", "/v1/sweeps", "/v1/simulations", "/v1/scenarios"):
        assert root in str(p.detail), p.detail


@pytest.mark.parametrize(("method", "path", "allowed"), [
    ("DELETE", "/v1/designs", {"GET", "HEAD", "POST"}),
    ("PUT", "/v1/designs/abc", {"GET", "HEAD"}),
    ("POST", "/v1/scenarios/A", {"GET", "HEAD"}),
    ("POST", "/healthz", {"GET", "HEAD"}),
    ("POST", "/docs", {"GET", "HEAD"}),
    ("POST", "/viewer", {"GET", "HEAD"}),
    ("PUT", "/v1/jobs/abc", {"DELETE", "GET", "HEAD"}),
    ("GET", "/v1/sweeps", {"POST"}),
])
def test_every_405_has_a_detail_and_allow(client: TestClient, method: str, path: str,
                                          allowed: set[str]) -> None:
    r = client.request(method, path)
    p = problem_of(r, 405)
    assert set(r.headers["allow"].split(", ")) == allowed
    assert method in str(p.detail) and "allowed" in str(p.detail)


def test_an_unknown_scenario_lists_the_names(client: TestClient) -> None:
    p = problem_of(client.get("/v1/scenarios/a"), 404)
    names = [s["name"] for s in client.get("/v1/scenarios").json()]
    assert names and all(name in str(p.detail) for name in names)
    assert "did you mean 'A'" in str(p.detail)


# ----------------------------------------------------- history only when asked for
def test_scenario_a_answers_under_15_kb_and_the_history_on_request(client: TestClient) -> None:
    request = client.get("/v1/scenarios/A").json()
    r = client.post("/v1/designs", json=request)
    assert r.status_code in (200, 201), r.text
    assert len(r.content) < 15_000, len(r.content)
    design = r.json()
    assert "history" not in design["diagnostics"]
    for always in ("iterations", "solve_time_s", "starts"):
        assert design["diagnostics"][always] is not None
    assert DesignResponse.model_validate(design).diagnostics.history is None

    full = client.get(f"/v1/designs/{design['id']}", params={"include": "history"}).json()
    assert len(full["diagnostics"]["history"]) >= 1
    assert {k: v for k, v in full["diagnostics"].items() if k != "history"} == \
        design["diagnostics"]
    # the default GET is the POST's answer again
    assert client.get(f"/v1/designs/{design['id']}").json() == design


def test_solver_history_in_the_request_includes_it_and_finds_the_same_design(
    client: TestClient,
) -> None:
    body = {"path": {"points_m": PATH_56MM}, "tentacle": {"n_segments": 2},
            "solver": {**QUICK, "seed": 11}, "compare_baseline": False}
    first = client.post("/v1/designs", json=body)
    assert first.status_code == 201 and "history" not in first.json()["diagnostics"]
    again = client.post("/v1/designs", json={**body, "solver": {**body["solver"],
                                                                 "history": True}})
    # a display option: the stored design is found, and served with its history
    assert again.status_code == 200 and again.headers["x-design-cache"] == "hit"
    assert again.json()["id"] == first.json()["id"]
    assert len(again.json()["diagnostics"]["history"]) == again.json()["diagnostics"][
        "iterations"]


def test_include_takes_only_history(client: TestClient) -> None:
    p = problem_of(client.get("/v1/designs/abc", params={"include": "everything"}), 422)
    assert p.errors and p.errors[0].loc == ["query", "include"]


# ------------------------------------------------------------ truthful caching, echo
def _slow(seed: int) -> dict[str, Any]:
    """A design that needs far longer than its 0.05 s time limit (a gravity-loaded arc)."""
    radius = 0.15
    arc = [[radius - radius * math.cos(s / radius), -radius * math.sin(s / radius)]
           for s in (0.002 * i for i in range(29))]
    return {"path": {"points_m": arc}, "tentacle": {"n_segments": 4},
            "solver": {"starts": 64, "max_iterations": 10_000, "seed": seed,
                       "time_limit_s": 0.05}}


def test_a_time_limited_design_is_never_replayed_for_the_same_request(
    client: TestClient,
) -> None:
    first = client.post("/v1/designs", json=_slow(3))
    assert first.status_code == 201, first.text
    assert first.json()["status"] == "time_limit"
    assert any("solved again" in w for w in first.json()["warnings"])
    again = client.post("/v1/designs", json=_slow(3))
    assert again.status_code == 201 and again.headers["x-design-cache"] == "miss"
    assert again.json()["id"] != first.json()["id"]
    # the first one is still there under its id, as it was answered
    assert client.get(f"/v1/designs/{first.json()['id']}").json() == first.json()


def test_the_echoed_solver_settings_are_the_requests_when_no_cap_applies(
    client: TestClient,
) -> None:
    solver = {"starts": 2, "seed": 5, "max_iterations": 37, "time_limit_s": 4.5,
              "backend": "clarabel", "refine_on_rod": False}
    body = {"path": {"points_m": PATH_56MM}, "tentacle": {"n_segments": 2},
            "solver": solver, "compare_baseline": False}
    r = client.post("/v1/designs", json=body)
    assert r.status_code == 201, r.text
    assert r.json()["diagnostics"]["solver"] == solver
    assert not any("capped" in w for w in r.json()["warnings"])


def test_capped_settings_are_echoed_as_used(client: TestClient) -> None:
    body = {"path": {"points_m": PATH_56MM}, "tentacle": {"n_segments": 2},
            "solver": {**QUICK, "time_limit_s": 100.0}, "compare_baseline": False}
    r = client.post("/v1/designs", json=body)
    assert r.status_code == 201, r.text
    assert r.json()["diagnostics"]["solver"]["time_limit_s"] == 30.0
    assert "solver.time_limit_s capped at 30 s by the server" in r.json()["warnings"]


# --------------------------------------------------------- the request of a design
def test_the_request_of_a_stored_design_comes_back_with_its_obstacles(
    client: TestClient,
) -> None:
    body = {"path": {"points_m": PATH_56MM}, "tentacle": {"n_segments": 2},
            "obstacles": [{"center_m": [0.01, -0.02], "radius_m": 0.002},
                          {"polyline_m": [[-0.004, 0.0], [-0.004, -0.06]]}],
            "solver": {**QUICK, "seed": 21, "history": True}, "compare_baseline": False}
    design = client.post("/v1/designs", json=body).json()
    r = client.get(f"/v1/designs/{design['id']}/request")
    assert r.status_code == 200, r.text
    request = DesignRequest.model_validate_json(r.content)
    assert request.model_dump(mode="json")["obstacles"] == body["obstacles"]
    assert request.solver.seed == 21 and request.tentacle.n_segments == 2
    # what identifies the design: the same as sent, less the display-only history flag
    assert request.solver.history is False
    # the stored form is canonical: defaults that do not change a planar problem (a uniform
    # source, poisson_ratio) are left out, so it is compared as the request it stands for
    sent = {**body, "solver": {k: v for k, v in body["solver"].items() if k != "history"}}
    assert request == DesignRequest.model_validate(sent)
    assert "source" not in json.loads(r.content)["actuation"]  # planar hashes unchanged


def test_the_docs_say_how_history_and_caching_work(tmp_path: Path) -> None:
    doc = create_app(Settings(db_path=tmp_path / "unused.sqlite3", workers=1)).openapi()
    post = doc["paths"]["/v1/designs"]["post"]["description"]
    assert "time_limit" in post and "solver.history" in post
    params = doc["paths"]["/v1/designs/{design_id}"]["get"]["parameters"]
    assert any(p["name"] == "include" for p in params)


# ------------------------------------------------------------ pages, all offline
def _references(html: str) -> list[str]:
    return re.findall(r'(?:src|href)="([^"]*)"', html)


@pytest.mark.parametrize("page", ["/docs", "/viewer"])
def test_pages_load_only_from_this_service(client: TestClient, page: str) -> None:
    r = client.get(page)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    references = _references(r.text)
    assert references, "the page loads its script and styles"
    for url in references:
        if url.startswith("data:"):
            continue
        assert url.startswith("/"), url  # same origin: no CDN
        asset = client.get(url)
        assert asset.status_code == 200 and asset.content, url
    assert "https://" not in r.text and "http://" not in r.text.replace(
        'xmlns="http://www.w3.org/2000/svg"', "")


def test_the_swagger_ui_is_the_packaged_one_without_the_online_validator(
    client: TestClient,
) -> None:
    html = client.get("/docs").text
    assert '"validatorUrl": null' in html
    (script,) = [u for u in _references(html) if u.endswith("swagger-ui-bundle.js")]
    assert "SwaggerUIBundle" in client.get(script).text
    assert client.get("/redoc").status_code == 404  # ReDoc would fetch its logo from a CDN


def test_the_viewer_carries_its_hooks_and_serves_only_its_own_files(
    client: TestClient,
) -> None:
    html = client.get("/viewer").text
    assert 'id="assessment"' in html
    script = client.get("/viewer/viewer.js")
    assert script.headers["content-type"].startswith("text/javascript")
    assert '"data-step": shape.step' in script.text  # each step's shape carries data-step
    problem_of(client.get("/viewer/../service/app.py"), 404)
    problem_of(client.get("/viewer/secrets.txt"), 404)
