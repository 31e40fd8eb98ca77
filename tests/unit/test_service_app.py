"""The service in-process (TestClient): every route, every error class, the store, the pool.

Solves are tiny (two segments, one start, few iterations) wherever only the plumbing is
under test; they still run through the real solvers in real worker processes.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from api_schemas import DesignList, DesignResponse, Problem, Readiness, SimulationResponse
from service import Settings, create_app
from service.runtime import get_runtime

PATH = [[0.0, 0.0], [0.001, -0.014], [0.003, -0.028], [0.004, -0.042], [0.004, -0.056]]


def tiny(seed: int = 0, **extra: Any) -> dict[str, Any]:
    """A two-segment design that solves in milliseconds; distinct per seed (no cache hit)."""
    body: dict[str, Any] = {
        "path": {"points_m": PATH},
        "tentacle": {"n_segments": 2},
        "solver": {"starts": 1, "max_iterations": 10, "seed": seed},
        "compare_baseline": False,
    }
    body.update(extra)
    return body


def slow(seed: int, time_limit_s: float, n_segments: int = 6) -> dict[str, Any]:
    """A design that needs far longer than ``time_limit_s`` (a gravity-loaded arc, many
    starts), so it ends by its time limit."""
    radius = 0.15
    arc = [[radius - radius * math.cos(s / radius), -radius * math.sin(s / radius)]
           for s in (0.002 * i for i in range(51))]
    return {
        "path": {"points_m": arc},
        "tentacle": {"n_segments": n_segments},
        # far less field than the arc needs: no start reaches it, none ends the design early
        "actuation": {"max_field_t": 0.001},
        "solver": {"starts": 64, "max_iterations": 10_000, "seed": seed,
                   "time_limit_s": time_limit_s},
    }


def assert_problem(response: Any, status: int, type_: str | None = None) -> Problem:
    assert response.status_code == status, response.text
    assert response.headers["content-type"] == "application/problem+json"
    problem = Problem.model_validate_json(response.content)
    assert problem.status == status and problem.title
    assert problem.instance == response.request.url.path
    assert "Traceback" not in response.text
    if type_ is not None:
        assert problem.type == type_
    return problem


@pytest.fixture(scope="module")
def settings(tmp_path_factory: pytest.TempPathFactory) -> Settings:
    return Settings(
        db_path=tmp_path_factory.mktemp("app") / "designs.sqlite3",
        workers=2,
        max_queue=8,
        max_time_limit_s=5.0,
        max_starts=2,
        max_iterations=50,
        max_obstacles=8,
        max_links=64,
        max_body_bytes=64 * 1024,
    )


@pytest.fixture(scope="module")
def client(settings: Settings) -> Iterator[TestClient]:
    with TestClient(create_app(settings)) as c:
        yield c


# ------------------------------------------------------------------------- health
def test_health_and_readiness(client: TestClient) -> None:
    assert client.get("/healthz").json() == {"status": "ok"}
    deadline = time.monotonic() + 120
    while (r := client.get("/readyz")).status_code == 503:  # the workers are warming up
        assert time.monotonic() < deadline, r.text
        time.sleep(0.05)
    ready = Readiness.model_validate_json(r.content)
    assert ready.status == "ready" and ready.store == "ok"
    assert ready.workers == 2 and ready.capacity == 10


# ------------------------------------------------------------------------ designs
def test_design_is_solved_stored_and_served_again(client: TestClient) -> None:
    r = client.post("/v1/designs", json=tiny(1))
    assert r.status_code == 201, r.text
    assert r.headers["x-design-cache"] == "miss"
    design = DesignResponse.model_validate_json(r.content)
    assert r.headers["location"] == f"/v1/designs/{design.id}"
    assert [s.step for s in design.shapes] == [1, 2]
    assert [m.segment for m in design.magnetization] == [1, 2]
    assert [f.step for f in design.fields] == [1, 2]
    L = 2  # the default model's links per segment
    assert all(len(s.points_m) == s.step * L + 1 for s in design.shapes)
    assert len(design.desired.joint_angles_rad) == 2 * L
    assert all(s.min_clearance_m is None for s in design.shapes)  # no obstacles: null
    assert design.baseline is None  # compare_baseline false
    assert design.diagnostics.solver is not None and design.diagnostics.solver.starts == 1
    assert len(design.request_sha256) == 64

    got = client.get(f"/v1/designs/{design.id}")
    assert got.status_code == 200 and got.json() == r.json()


def test_same_body_returns_the_stored_design_without_solving(client: TestClient) -> None:
    first = client.post("/v1/designs", json=tiny(2))
    assert first.status_code == 201
    again = client.post("/v1/designs", json=tiny(2))
    assert again.status_code == 200 and again.headers["x-design-cache"] == "hit"
    assert again.json() == first.json()
    # the same request spelled differently (explicit defaults, other key order) is the same
    explicit = tiny(2, environment={"insertion_direction": [0.0, -1.0]}, validate=False)
    spelled = client.post("/v1/designs", content=json.dumps(dict(reversed(explicit.items()))),
                          headers={"content-type": "application/json"})
    assert spelled.status_code == 200 and spelled.json()["id"] == first.json()["id"]


def test_identical_concurrent_posts_share_one_solve(client: TestClient) -> None:
    body = tiny(3, tentacle={"n_segments": 3})
    results: list[Any] = []
    threads = [threading.Thread(target=lambda: results.append(client.post("/v1/designs",
                                                                           json=body)))
               for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    codes = sorted(r.status_code for r in results)
    assert codes == [200, 200, 200, 201]
    assert len({r.json()["id"] for r in results}) == 1


def test_design_with_obstacles_reports_clearances(client: TestClient) -> None:
    # a circle beside the path and a wall along it, both clear of the desired chain
    body = tiny(4, obstacles=[{"center_m": [0.0065, -0.020], "radius_m": 0.002},
                              {"polyline_m": [[-0.003, -0.005], [-0.002, -0.030]]}])
    design = DesignResponse.model_validate_json(client.post("/v1/designs", json=body).content)
    for shape in design.shapes:
        assert shape.min_clearance_m is not None
        for c in shape.contacts:
            assert c.obstacle in (0, 1) and 1 <= c.link <= shape.step and c.clearance_m < 0
    assert design.assessment is not None
    assert design.assessment.contact_free == all(not s.contacts for s in design.shapes)
    least = min(s.min_clearance_m for s in design.shapes if s.min_clearance_m is not None)
    assert design.assessment.min_clearance_m == pytest.approx(least)


def test_desired_path_through_an_obstacle_is_422_naming_it(client: TestClient) -> None:
    body = tiny(4, obstacles=[{"center_m": [0.0065, -0.020], "radius_m": 0.002},
                              {"center_m": [0.002, -0.021], "radius_m": 0.001}])
    p = assert_problem(client.post("/v1/designs", json=body), 422,
                       "urn:tentacle:problem:invalid-problem")
    assert p.errors and p.errors[0].loc == ["body", "obstacles", 1]
    assert "obstacle 1" in (p.detail or "")


def test_path_closer_than_min_clearance_is_422(client: TestClient) -> None:
    # 6.5 - 2 - 1 - (path x ~ 2.1 mm at y = -20 mm) leaves ~1.4 mm: fine at 1 mm, not at 2 mm
    obstacle = [{"center_m": [0.0065, -0.020], "radius_m": 0.002}]
    ok = client.post("/v1/designs", json=tiny(5, obstacles=obstacle, min_clearance_m=0.001))
    assert ok.status_code == 201
    p = assert_problem(
        client.post("/v1/designs", json=tiny(5, obstacles=obstacle, min_clearance_m=0.002)),
        422, "urn:tentacle:problem:invalid-problem")
    assert "min_clearance_m" in (p.detail or "")


def test_baseline_and_shape_error_reduction(client: TestClient) -> None:
    body = tiny(5, tentacle={"n_segments": 3}, compare_baseline=True)
    design = DesignResponse.model_validate_json(client.post("/v1/designs", json=body).content)
    assert design.baseline is not None
    assert len(design.baseline.shapes) == 3 and len(design.baseline.fields) == 3
    base, own = design.baseline.metrics.shape_rms_x_m, design.metrics.shape_rms_x_m
    assert base is not None and own is not None
    if base > 0:
        assert design.baseline.shape_error_reduction == pytest.approx(1 - own / base)


def test_server_caps_the_solver_settings_and_says_so(client: TestClient) -> None:
    body = tiny(6, solver={"starts": 10, "max_iterations": 500, "time_limit_s": 60,
                           "seed": 6})
    design = DesignResponse.model_validate_json(client.post("/v1/designs", json=body).content)
    used = design.diagnostics.solver
    assert used is not None
    assert (used.starts, used.max_iterations, used.time_limit_s) == (2, 50, 5.0)
    joined = " ".join(design.warnings)
    assert "starts capped at 2" in joined and "time_limit_s capped at 5" in joined


def test_validate_applies_the_design_to_the_rod_model(client: TestClient) -> None:
    plain = DesignResponse.model_validate_json(
        client.post("/v1/designs", json=tiny(7, tentacle={"n_segments": 3})).content)
    assert plain.validation is None
    r = client.post("/v1/designs", json=tiny(7, tentacle={"n_segments": 3}, validate=True))
    assert r.status_code == 201, r.text  # a different request: solved again, not a hit
    design = DesignResponse.model_validate_json(r.content)
    rod = design.validation
    assert rod is not None and rod.model == "rod" and rod.elements_per_segment >= 2
    assert [s.step for s in rod.steps] == [1, 2, 3]
    for rod_step, shape in zip(rod.steps, design.shapes, strict=True):
        # sampled at the rigid-link joints: point for point comparable, same base point
        assert len(rod_step.points_m) == len(shape.points_m)
        assert rod_step.points_m[0] == (0.0, 0.0)
    # a gently bent 42 mm tentacle: rod and rigid-link chain agree to well under a millimetre
    assert rod.deviation_rms_m is not None and rod.deviation_rms_m < 1e-3
    assert rod.metrics.shape_rms_m is not None


def test_a_solve_that_hits_its_time_limit_is_a_201_with_status_time_limit(
    client: TestClient,
) -> None:
    t0 = time.monotonic()
    r = client.post("/v1/designs", json=slow(8, time_limit_s=0.05, n_segments=4))
    assert r.status_code == 201, r.text
    design = DesignResponse.model_validate_json(r.content)
    assert design.status == "time_limit"
    assert len(design.shapes) == len(design.fields) == 4  # the best design so far, complete
    assert time.monotonic() - t0 < 30


def test_listing_is_newest_first_and_paginated(client: TestClient) -> None:
    ids = [client.post("/v1/designs", json=tiny(100 + i)).json()["id"] for i in range(3)]
    page = DesignList.model_validate_json(client.get("/v1/designs?limit=2").content)
    assert [item.id for item in page.items] == ids[::-1][:2]
    assert page.items[0].href == f"/v1/designs/{ids[-1]}" and page.next_cursor
    nxt = DesignList.model_validate_json(
        client.get("/v1/designs", params={"limit": 1, "cursor": page.next_cursor}).content)
    assert [item.id for item in nxt.items] == [ids[0]]
    every = client.get("/v1/designs", params={"limit": 100}).json()["items"]
    assert [d["created_at"] for d in every] == sorted((d["created_at"] for d in every),
                                                      reverse=True)


def test_listing_rejects_bad_parameters(client: TestClient) -> None:
    p = assert_problem(client.get("/v1/designs?cursor=not-a-cursor"), 422)
    assert p.errors and p.errors[0].loc == ["query", "cursor"]
    p = assert_problem(client.get("/v1/designs?limit=0"), 422)
    assert p.errors and p.errors[0].loc == ["query", "limit"]
    assert_problem(client.get("/v1/designs?limit=abc"), 422)


# ------------------------------------------------------------------ error classes
def test_unknown_design_and_unknown_route_are_404(client: TestClient) -> None:
    assert_problem(client.get("/v1/designs/" + "0" * 32), 404)
    assert_problem(client.get("/v1/nothing"), 404)


def test_wrong_method_is_405_with_allow(client: TestClient) -> None:
    r = client.delete("/v1/designs")
    assert_problem(r, 405)
    assert set(r.headers["allow"].split(", ")) >= {"GET", "POST"}
    assert_problem(client.put("/v1/designs/abc"), 405)


@pytest.mark.parametrize(
    "headers",
    [{"content-type": "text/plain"}, {"content-type": "application/x-www-form-urlencoded"},
     {"content-type": "application/xml"}],
)
def test_non_json_body_is_415(client: TestClient, headers: dict[str, str]) -> None:
    r = client.post("/v1/designs", content=json.dumps(tiny()), headers=headers)
    assert_problem(r, 415, "urn:tentacle:problem:unsupported-media-type")
    r = client.post("/v1/simulations", content=b"x", headers=headers)
    assert_problem(r, 415)


def test_json_with_parameters_and_plus_json_are_accepted(client: TestClient) -> None:
    for media in ("application/json; charset=utf-8", "application/vnd.tentacle+json"):
        r = client.post("/v1/designs", content=json.dumps(tiny(9)), headers={
            "content-type": media})
        assert r.status_code in (200, 201), r.text


def test_body_over_the_limit_is_413_by_header_and_by_stream(
    client: TestClient, settings: Settings
) -> None:
    big = json.dumps({"path": {"points_m": [[0.0, -1e-5 * i] for i in range(5000)]}})
    assert len(big) > settings.max_body_bytes
    r = client.post("/v1/designs", content=big, headers={"content-type": "application/json"})
    assert_problem(r, 413, "urn:tentacle:problem:body-too-large")

    def chunks() -> Iterator[bytes]:  # no Content-Length: the stream itself is counted
        data = big.encode()
        for i in range(0, len(data), 4096):
            yield data[i : i + 4096]

    r = client.post("/v1/designs", content=chunks(), headers={"content-type": "application/json"})
    assert "content-length" not in r.request.headers
    assert_problem(r, 413, "urn:tentacle:problem:body-too-large")


def test_invalid_json_is_422(client: TestClient) -> None:
    r = client.post("/v1/designs", content=b"{not json",
                    headers={"content-type": "application/json"})
    p = assert_problem(r, 422, "urn:tentacle:problem:invalid-request")
    assert p.errors and p.errors[0].type == "json_invalid"


def test_schema_violations_list_every_field(client: TestClient) -> None:
    body = {"path": {"points_m": [[0, 0], [0, "-0.014"]]},
            "tentacle": {"radius_m": 1000.0, "raduis_m": 0.001},
            "actuation": {"max_field_t": 100.0}}
    p = assert_problem(client.post("/v1/designs", json=body), 422,
                       "urn:tentacle:problem:invalid-request")
    assert p.errors is not None
    locs = {tuple(e.loc): e.type for e in p.errors}
    assert locs == {
        ("body", "path", "points_m", 1, 1): "float_type",
        ("body", "tentacle", "radius_m"): "not_metres",
        ("body", "tentacle", "raduis_m"): "extra_forbidden",
        ("body", "actuation", "max_field_t"): "less_than_equal",
    }
    assert all(e.msg for e in p.errors)


def test_non_finite_numbers_are_422(client: TestClient) -> None:
    text = '{"path": {"points_m": [[0, 0], [0, NaN]]}}'
    r = client.post("/v1/designs", content=text, headers={"content-type": "application/json"})
    p = assert_problem(r, 422)
    assert p.errors and p.errors[0].type == "finite_number"


def test_impossible_problem_is_422_with_its_location(client: TestClient) -> None:
    r = client.post("/v1/designs", json={"path": {"points_m": [[0.0, 0.0], [0.0, -0.005]]}})
    p = assert_problem(r, 422, "urn:tentacle:problem:invalid-problem")
    assert p.errors and p.errors[0].loc == ["body", "path", "points_m"]
    assert "shorter than one segment" in (p.detail or "")
    r = client.post("/v1/designs", json={"path": {"points_m": [[0.01, 0.0], [0.0, -0.05]]}})
    p = assert_problem(r, 422, "urn:tentacle:problem:invalid-problem")
    assert p.errors and p.errors[0].loc == ["body", "path", "points_m", 0]
    r = client.post("/v1/designs", json=tiny(tentacle={"n_segments": 9}))
    p = assert_problem(r, 422, "urn:tentacle:problem:invalid-problem")
    assert p.errors and p.errors[0].loc == ["body", "tentacle", "n_segments"]


def test_server_limits_are_422_with_the_field(client: TestClient) -> None:
    obstacles = [{"center_m": [0.05, -0.01 * i], "radius_m": 0.001} for i in range(9)]
    p = assert_problem(client.post("/v1/designs", json=tiny(obstacles=obstacles)), 422,
                       "urn:tentacle:problem:limit-exceeded")
    assert p.errors and p.errors[0].loc == ["body", "obstacles"]
    many_links = tiny(tentacle={"n_segments": 8, "links_per_segment": 16})
    p = assert_problem(client.post("/v1/designs", json=many_links), 422,
                       "urn:tentacle:problem:limit-exceeded")
    assert p.errors and p.errors[0].loc == ["body", "tentacle", "links_per_segment"]
    # the same limit when the path, not the request, sets the segment count (100 mm: 7)
    derived = tiny(path={"points_m": [[0.0, 0.0], [0.0, -0.1]]},
                   tentacle={"links_per_segment": 16})
    p = assert_problem(client.post("/v1/designs", json=derived), 422,
                       "urn:tentacle:problem:limit-exceeded")
    assert p.errors and p.errors[0].loc == ["body", "tentacle", "links_per_segment"]


def test_nothing_is_stored_for_a_refused_request(client: TestClient) -> None:
    before = client.get("/v1/designs?limit=100").json()["items"]
    client.post("/v1/designs", json={"path": {"points_m": [[0.0, 0.0], [0.0, -0.005]]}})
    client.post("/v1/designs", json={"path": {"points_m": [[0, 0], [0, "x"]]}})
    assert client.get("/v1/designs?limit=100").json()["items"] == before


def test_an_unexpected_error_is_a_500_problem_without_traceback(settings: Settings) -> None:
    app = create_app(settings.model_copy(update={"workers": 1}))

    def broken() -> Any:
        raise RuntimeError("secret internal detail")

    app.dependency_overrides[get_runtime] = broken
    with TestClient(app, raise_server_exceptions=False) as c:
        r = c.get("/readyz")
    assert_problem(r, 500)
    assert "secret internal detail" not in r.text


# -------------------------------------------------------------------- simulations
def test_simulation_of_a_designs_inputs_reproduces_its_shapes(client: TestClient) -> None:
    design = DesignResponse.model_validate_json(
        client.post("/v1/designs", json=tiny(10, tentacle={"n_segments": 3})).content)
    body = {
        "magnetization": {"mode": "fixed",
                          "vectors_a_m2": [list(m.vector_a_m2) for m in design.magnetization]},
        "fields_t": [list(f.vector_t) for f in design.fields],
        "path": {"points_m": PATH},
    }
    r = client.post("/v1/simulations", json=body)
    assert r.status_code == 200, r.text
    sim = SimulationResponse.model_validate_json(r.content)
    for a, b in zip(sim.shapes, design.shapes, strict=True):
        assert a.step == b.step
        np.testing.assert_allclose(a.points_m, b.points_m, rtol=0, atol=1e-9)
    assert sim.metrics is not None and sim.desired is not None
    assert sim.metrics.shape_rms_x_m == pytest.approx(design.metrics.shape_rms_x_m, abs=1e-9)


def test_simulation_without_path_has_no_metrics(client: TestClient) -> None:
    r = client.post("/v1/simulations", json={"magnetization": {"mode": "axial"},
                                             "fields_t": [[0.005, 0.0], [0.005, 0.0]]})
    sim = SimulationResponse.model_validate_json(r.content)
    assert len(sim.shapes) == 2 and sim.metrics is None and sim.desired is None
    # an axial tip magnet in a field along +x turns the tip towards +x
    assert sim.shapes[0].points_m[-1][0] > 0
    assert all(m.angle_rad == pytest.approx(0.0) for m in sim.magnetization)


def test_simulation_errors(client: TestClient) -> None:
    p = assert_problem(client.post("/v1/simulations", json={
        "magnetization": {"mode": "axial"}, "fields_t": [[0.005, 0.0]],
        "path": {"points_m": [[0.0, 0.0], [0.0, -0.005]]}}), 422,
        "urn:tentacle:problem:invalid-problem")
    assert p.errors and p.errors[0].loc[:2] == ["body", "path"]
    assert_problem(client.post("/v1/simulations", json={
        "magnetization": {"mode": "optimize"}, "fields_t": [[0.005, 0.0]]}), 422,
        "urn:tentacle:problem:invalid-request")


# ------------------------------------------------------------------------ openapi
def test_openapi_documents_problem_json_and_stable_operation_ids(client: TestClient) -> None:
    doc = client.get("/openapi.json").json()
    ops = {op["operationId"] for item in doc["paths"].values() for op in item.values()}
    assert {"designs-create_design", "designs-get_design", "designs-list_designs",
            "simulations-simulate", "scenarios-list_scenarios", "scenarios-get_scenario",
            "health-healthz", "health-readyz"} <= ops
    post = doc["paths"]["/v1/designs"]["post"]["responses"]
    for code in ("413", "415", "422", "503"):
        assert list(post[code]["content"]) == ["application/problem+json"]
    assert "Retry-After" in post["503"]["headers"]
    # every documented error body is the Problem document, none FastAPI's default 422 body
    assert "HTTPValidationError" not in doc["components"]["schemas"]
    for item in doc["paths"].values():
        for op in item.values():
            for code, response in op["responses"].items():
                if code.startswith(("4", "5")):
                    (media,) = response["content"]
                    assert media == "application/problem+json"
                    assert response["content"][media]["schema"] == {
                        "$ref": "#/components/schemas/Problem"}
    assert "X-Design-Cache" in post["201"]["headers"]
    assert client.get("/docs").status_code == 200


# ----------------------------------------------------------- saturation, restart
def test_saturated_pool_answers_503_with_retry_after_while_health_answers(
    tmp_path: Path,
) -> None:
    settings = Settings(db_path=tmp_path / "d.sqlite3", workers=1, max_queue=0,
                        retry_after_s=7, max_time_limit_s=10.0)
    with TestClient(create_app(settings)) as c:
        slow_response: list[Any] = []
        worker = threading.Thread(
            target=lambda: slow_response.append(c.post("/v1/designs", json=slow(1, 3.0))))
        worker.start()
        deadline = time.monotonic() + 120  # the worker warms up first (readyz 503 until then)
        while c.get("/readyz").json().get("busy", 0) < 1:
            assert time.monotonic() < deadline
            time.sleep(0.02)
        t0 = time.monotonic()
        r = c.post("/v1/designs", json=tiny(1))
        p = assert_problem(r, 503, "urn:tentacle:problem:saturated")
        assert r.headers["retry-after"] == "7" and p.detail
        assert c.get("/healthz").status_code == 200
        ready = c.get("/readyz").json()
        assert ready["busy"] == 1 and ready["status"] == "ready"
        assert_problem(c.post("/v1/simulations", json={
            "magnetization": {"mode": "axial"}, "fields_t": [[0.005, 0.0]]}), 503)
        assert time.monotonic() - t0 < 1.0  # none of these waited for the solve
        worker.join()
        assert slow_response[0].status_code == 201
        # nothing was stored for the refused request
        assert [d["id"] for d in c.get("/v1/designs").json()["items"]] == [
            slow_response[0].json()["id"]]


def test_designs_survive_an_app_restart(tmp_path: Path) -> None:
    settings = Settings(db_path=tmp_path / "d.sqlite3", workers=1)
    with TestClient(create_app(settings)) as c:
        created = c.post("/v1/designs", json=tiny(11))
        assert created.status_code == 201
    with TestClient(create_app(settings)) as c:
        got = c.get(created.headers["location"])
        assert got.status_code == 200 and got.json() == created.json()
        again = c.post("/v1/designs", json=tiny(11))
        assert again.status_code == 200 and again.headers["x-design-cache"] == "hit"
        assert [d["id"] for d in c.get("/v1/designs").json()["items"]] == [created.json()["id"]]
