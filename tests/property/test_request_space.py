"""The whole request space of ``POST /v1/designs``: every valid combination of options answers
a 2xx with a design that the contract (``api_schemas``) accepts, or a deliberate 4xx problem
document; never a 5xx.

Hypothesis draws requests over the options a user combines: validate, refine_on_rod,
backend, links_per_segment, stiffness rule, magnetisation mode (optimize, axial, fixed),
compare_baseline, circles and walls, min_clearance_m, history, max_field_change_t, and
``Prefer: respond-async`` (a job: its design, or its problem, is checked the same way). The
solves are kept small (2-4 segments, one start, a few iterations, seconds of time limit)
so the file runs in CI.

Requests that failed once, and hand-picked corners of the space, are kept in
``tests/data/request_space/*.json`` (``{"request": ..., "async": ..., "xfail": reason}``) and
replayed by ``test_a_recorded_request_answers_within_the_contract``; a file with an ``xfail``
reason is a known defect outside the service (strict: the test says so when it is fixed,
and the reason is then removed). The examples
are drawn deterministically (``derandomize``) so that CI is the same on every machine; set
``TENTACLE_REQUEST_SPACE_EXAMPLES`` (and ``TENTACLE_REQUEST_SPACE_RANDOM=1``) to search more
widely, and record what it finds.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, event, example, given, settings
from hypothesis import strategies as st

from api_schemas import DesignRequest, DesignResponse, Job, Problem
from service import Settings, create_app
from service.problems import SOLVER_FAILED

DATA = Path(__file__).parents[1] / "data" / "request_space"
LINK_M = 0.014  # the default segment length [m]
MOMENT_A_M2 = 1.87e-3  # about the default segment's saturation moment [A m^2]
EXAMPLES = int(os.environ.get("TENTACLE_REQUEST_SPACE_EXAMPLES", "40"))
FINAL = ("succeeded", "failed", "cancelled")


def _chain(angles: list[float]) -> list[list[float]]:
    """Joint positions [m] of a chain of LINK_M links inserted along (0, -1)."""
    points, theta = [[0.0, 0.0]], 0.0
    for q in angles:
        theta += q
        x, y = points[-1]
        points.append([x + LINK_M * math.sin(theta), y - LINK_M * math.cos(theta)])
    return points


@st.composite
def design_cases(draw: st.DrawFn) -> dict[str, Any]:
    """A valid design request (as JSON) and whether it is sent with respond-async."""
    n = draw(st.integers(2, 4), label="n_segments")
    links = draw(st.sampled_from([1, 2, 3]), label="links_per_segment")
    bends = draw(st.lists(st.floats(-0.5, 0.5), min_size=n, max_size=n), label="bends")
    tentacle: dict[str, Any] = {
        "n_segments": n,
        "links_per_segment": links,
        "stiffness_rule": draw(st.sampled_from(["paper", "consistent"])),
    }
    if draw(st.booleans(), label="path as points"):
        # one link more than the tentacle: its last segment ends on the path
        path: dict[str, Any] = {"points_m": _chain([*bends, bends[-1]])}
        if draw(st.booleans(), label="n_segments from the path"):
            # as many segments as the path holds: n + 1 here, and what follows is sized for
            # n, so the extra segment meets obstacles drawn for a shorter chain
            del tentacle["n_segments"]
    else:  # one angle per link at the request's resolution
        path = {"joint_angles_rad": [b / links for b in bends for _ in range(links)]}

    points = _chain(bends)
    obstacles: list[dict[str, Any]] = []
    for _ in range(draw(st.integers(0, 2), label="obstacles")):
        side = draw(st.sampled_from([-1.0, 1.0]))
        gap = draw(st.floats(0.0, 0.012))  # [m] from the path's centre line
        if draw(st.booleans(), label="circle"):
            x, y = points[draw(st.integers(1, n))]
            radius = draw(st.floats(0.001, 0.004))
            obstacles.append({"center_m": [x + side * (gap + radius), y], "radius_m": radius})
        else:
            x = side * (gap + max(abs(p[0]) for p in points))
            obstacles.append({"polyline_m": [[x, 0.005], [x, -LINK_M * (n + 1)]]})

    magnetization: dict[str, Any] = {"mode": draw(st.sampled_from(["optimize", "axial", "fixed"]))}
    if magnetization["mode"] == "fixed":
        angles = draw(st.lists(st.floats(-math.pi, math.pi), min_size=n, max_size=n))
        magnetization["vectors_a_m2"] = [
            [MOMENT_A_M2 * math.cos(a), MOMENT_A_M2 * math.sin(a)] for a in angles
        ]
    validate = draw(st.booleans(), label="validate")
    # validate with refine_on_rod is the recorded defect (tests/data/request_space): drawn
    # here, it would only find that one again
    refine = False if validate else draw(st.booleans(), label="refine_on_rod")
    tentacle["magnetic_distal"] = draw(st.booleans(), label="magnetic_distal")
    request = {
        "path": path,
        "obstacles": obstacles,
        "min_clearance_m": draw(st.sampled_from([0.0, 0.0005, 0.002])),
        "tentacle": tentacle,
        "magnetization": magnetization,
        # in-plane gravity (the default), or a workspace where it is out of the plane
        "environment": {"gravity_m_per_s2": draw(st.sampled_from([[0.0, -9.81], [0.0, 0.0]]))},
        "actuation": {
            "max_field_t": draw(st.sampled_from([0.001, 0.01, 0.02, 0.1])),
            "max_field_change_t": draw(st.none() | st.sampled_from([1e-4, 0.002, 0.005, 0.02])),
        },
        "solver": {
            "starts": 1,
            "seed": draw(st.integers(0, 3)),
            "max_iterations": draw(st.integers(1, 6)),
            # a tiny limit with validate: the rod check must end within it too (it is
            # skipped with a warning rather than overrun)
            "time_limit_s": draw(st.sampled_from([0.2, 3.0])),
            "backend": draw(st.sampled_from(["clarabel", "osqp"])),
            "refine_on_rod": refine,
            "history": draw(st.booleans(), label="history"),
        },
        "compare_baseline": draw(st.booleans(), label="compare_baseline"),
        "validate": validate,
    }
    return {"request": request, "async": draw(st.booleans(), label="async")}


@pytest.fixture(scope="module")
def api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    settings_ = Settings(db_path=tmp_path_factory.mktemp("space") / "designs.sqlite3",
                         workers=2, max_queue=16, max_time_limit_s=4.0, solve_grace_s=30.0)
    # a 5xx is an answer to check, not an exception in the test
    with TestClient(create_app(settings_), raise_server_exceptions=False) as client:
        yield client


# 4xx problems that blame the request for the service's failure: a numerical crash on a
# valid request is the engine's fault, and a solve that overruns the time limit it was given
# broke its own promise (a time limit ends a design with status time_limit, not an error)
NOT_DELIBERATE = (SOLVER_FAILED, "urn:tentacle:problem:solve-overrun")


def _deliberate(problem: Problem) -> None:
    """A 4xx that names what is wrong with the request (not one of NOT_DELIBERATE)."""
    assert 400 <= problem.status < 500, problem
    assert problem.type.startswith("urn:tentacle:problem:"), problem
    assert problem.type not in NOT_DELIBERATE, problem
    assert problem.title and problem.detail, problem


def _problem(answer: Any) -> Problem:
    """A deliberate client error: an RFC 9457 document with a 4xx status."""
    assert answer.headers["content-type"] == "application/problem+json", answer.text
    problem = Problem.model_validate_json(answer.content)
    assert problem.status == answer.status_code, answer.text
    _deliberate(problem)
    return problem


def _design(body: bytes, request: dict[str, Any]) -> DesignResponse:
    """The design passes the contract, and answers this request."""
    design = DesignResponse.model_validate_json(body)
    n = request["tentacle"].get("n_segments", len(design.magnetization))
    assert len(design.magnetization) == n and len(design.fields) == n
    assert [s.step for s in design.shapes] == list(range(1, n + 1))
    # the rod check was made when asked for (a failed one is only a warning), unless the
    # design left it no time within the time limit, which a warning then says
    if request.get("validate"):
        assert design.validation is not None or any(
            "rod model" in w and "time limit" in w for w in design.warnings), design.warnings
    else:
        assert design.validation is None
    if request.get("magnetization", {}).get("mode") == "fixed":
        given_ = request["magnetization"]["vectors_a_m2"]
        got = [m.vector_a_m2 for m in design.magnetization]
        assert all(math.dist(a, b) <= 1e-12 for a, b in zip(got, given_, strict=True))
    return design


def check(api: TestClient, case: dict[str, Any], *, drawn: bool = False) -> None:
    """POST the case and check what comes back (for a job: its design or its problem)."""
    request = case["request"]
    DesignRequest.model_validate_json(json.dumps(request))  # the space: valid requests only
    headers = {"Prefer": "respond-async"} if case["async"] else {}
    answer = api.post("/v1/designs", json=request, headers=headers)
    if drawn:  # what the examples covered: --hypothesis-show-statistics
        event(f"answer {answer.status_code}")
    assert answer.status_code < 500, answer.text
    if answer.status_code >= 400:
        problem = _problem(answer)
        if drawn:
            event(f"problem {problem.type.rsplit(':', 1)[-1]}")
        return
    if answer.status_code in (200, 201):
        design = _design(answer.content, request)
        assert (design.diagnostics.history is not None) == request["solver"].get("history", False)
        return
    assert answer.status_code == 202 and case["async"], answer.text
    href = answer.json()["href"]
    deadline = time.monotonic() + 120.0
    while True:
        job = Job.model_validate_json(api.get(href).content)
        if job.state in FINAL:
            break
        assert time.monotonic() < deadline, job
        time.sleep(0.05)
    assert job.state != "cancelled", job
    if drawn:
        event(f"job {job.state}")
    if job.state == "failed":
        assert job.problem is not None, job
        _deliberate(job.problem)
        return
    assert job.design_href is not None
    stored = api.get(job.design_href)
    assert stored.status_code == 200, stored.text
    _design(stored.content, request)


def _recorded() -> list[Any]:
    cases = []
    for path in sorted(DATA.glob("*.json")):
        case = json.loads(path.read_text())
        marks = ([pytest.mark.xfail(strict=True, raises=AssertionError, reason=case["xfail"])]
                 if case.get("xfail") else [])
        cases.append(pytest.param(case, id=path.stem, marks=marks))
    return cases


@pytest.mark.parametrize("case", _recorded())
def test_a_recorded_request_answers_within_the_contract(
    api: TestClient, case: dict[str, Any]
) -> None:
    check(api, case)


@settings(
    max_examples=EXAMPLES,
    deadline=None,
    derandomize=os.environ.get("TENTACLE_REQUEST_SPACE_RANDOM") != "1",
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(case=design_cases())
@example(case=json.loads((DATA / "fixed_magnetization_with_walls.json").read_text()))
def test_every_valid_request_answers_within_the_contract(
    api: TestClient, case: dict[str, Any]
) -> None:
    check(api, case, drawn=True)
