"""The browser viewer and /docs in a real headless Chromium, against a real uvicorn server.

Driven by Playwright with Debian's ``/usr/bin/chromium`` (Playwright's own browser
downloads are not used). Locally the tests skip when Chromium or Playwright is missing; in
CI (``CI`` set) they fail instead, so a green CI run has really run them.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterator
from typing import Any
from urllib.parse import urlsplit

import httpx
import pytest

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
DESIGN_TIMEOUT_MS = 180_000  # scenario A takes seconds; a loaded CI machine, longer


def _unavailable(reason: str) -> None:
    if os.environ.get("CI"):
        pytest.fail(f"{reason}: CI must run the browser tests (.ci/run installs them)")
    pytest.skip(reason)


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        _unavailable("playwright is not installed (it is in the [dev] extra)")
    if not os.path.exists(CHROMIUM):
        _unavailable("chromium is not installed (apt-get install -y chromium)")
    with sync_playwright() as playwright:
        # a fresh temporary profile per launch: no state from earlier runs
        browser = playwright.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        try:
            yield browser
        finally:
            browser.close()


class Page:
    """A page that records console errors, page errors and every URL it requests."""

    def __init__(self, browser: Any, base: str) -> None:
        self.base = base
        self.page = browser.new_page(viewport={"width": 1400, "height": 900})
        self.errors: list[str] = []
        self.requests: list[str] = []
        self.page.on("console", lambda m: m.type == "error" and self.errors.append(m.text))
        self.page.on("pageerror", lambda e: self.errors.append(str(e)))
        self.page.on("request", lambda r: self.requests.append(r.url))

    def open(self, path: str) -> Any:
        self.page.goto(self.base + path)
        return self.page

    def assert_clean(self) -> None:
        assert self.errors == [], self.errors
        host = urlsplit(self.base).netloc
        outside = [u for u in self.requests
                   if urlsplit(u).scheme in ("http", "https") and urlsplit(u).netloc != host]
        assert outside == [], outside  # nothing from a CDN or anywhere else

    def close(self) -> None:
        self.page.close()


@pytest.fixture
def page(browser: Any, live_server: str) -> Iterator[Page]:
    p = Page(browser, live_server)
    try:
        yield p
    finally:
        p.close()


def _request_json(page: Any) -> dict[str, Any]:
    return json.loads(page.input_value("#request"))


def _assert_assessment_shown(page: Any, design: dict[str, Any]) -> None:
    box = page.locator("#assessment")
    assert design["assessment"]["summary"] in box.inner_text()
    for flag in ("admissible", "follows_path", "stable", "snap_free", "contact_free",
                 "within_field_limit"):
        item = box.locator(f'[data-flag="{flag}"]')
        assert item.count() == 1
        expected = "ok" if design["assessment"][flag] else "bad"
        assert expected in (item.get_attribute("class") or "").split()


def test_the_viewer_designs_scenario_a_and_draws_every_step(page: Page) -> None:
    scenario = httpx.get(f"{page.base}/v1/scenarios/A").json()
    p = page.open("/viewer?scenario=A")
    p.wait_for_selector("body[data-ready=true]")
    # the scenario's request is what the page will send, obstacles drawn to scale
    assert _request_json(p) == scenario
    assert p.locator("#obstacles .obstacle.circle").count() == len(scenario["obstacles"])
    p.click("#run")
    p.wait_for_selector("#assessment .summary", timeout=DESIGN_TIMEOUT_MS)
    design_id = p.url.split("design=")[1]
    design = httpx.get(f"{page.base}/v1/designs/{design_id}").json()
    steps = p.locator("[data-step]")
    assert sorted(int(steps.nth(i).get_attribute("data-step")) for i in range(steps.count())) \
        == [s["step"] for s in design["shapes"]] == [1, 2, 3, 4]
    # each step's shape is drawn through its predicted joints [mm]
    last = p.locator('[data-step="4"]').get_attribute("points").split()
    assert len(last) == len(design["shapes"][3]["points_m"])
    x, y = map(float, last[-1].split(","))
    assert (x, y) == pytest.approx([1e3 * v for v in design["shapes"][3]["points_m"][-1]])
    # one field arrow per step, the magnetisation of the four segments at the shown step
    assert p.locator("#fields [data-field-step]").count() == 4
    assert p.locator("#magnets [data-segment]").count() == 4
    _assert_assessment_shown(p, design)
    # step by step: the slider hides the later steps
    p.fill("#step", "2")
    p.dispatch_event("#step", "input")
    assert p.locator("#shapes .shape.later").count() == 2
    assert p.locator("#magnets [data-segment]").count() == 2
    page.assert_clean()


def test_a_stored_design_opens_with_its_walls_circles_and_contacts(page: Page) -> None:
    body = {
        "path": {"points_m": [[0.0, 0.0], [0.001, -0.014], [0.003, -0.028], [0.004, -0.042]]},
        "obstacles": [
            {"polyline_m": [[-0.004, 0.0], [-0.004, -0.045]]},
            {"polyline_m": [[0.006, 0.0], [0.008, -0.045]]},
            {"center_m": [0.009, -0.035], "radius_m": 0.0015},
        ],
        "solver": {"starts": 1, "max_iterations": 15},
    }
    r = httpx.post(f"{page.base}/v1/designs", json=body, timeout=120.0)
    assert r.status_code in (200, 201), r.text
    design = r.json()
    p = page.open(f"/viewer?design={design['id']}")
    p.wait_for_selector("#assessment .summary")
    assert p.locator("#obstacles .obstacle.wall").count() == 2
    assert p.locator("#obstacles .obstacle.circle").count() == 1
    assert p.locator("[data-step]").count() == len(design["shapes"]) == 3
    contacts = sum(len(s["contacts"]) for s in design["shapes"] if s["step"] == 3)
    assert p.locator("#contacts .contact").count() == contacts
    _assert_assessment_shown(p, design)
    page.assert_clean()


def test_a_person_can_draw_and_paste_a_problem_and_run_it(page: Page) -> None:
    p = page.open("/viewer")
    p.wait_for_selector("body[data-ready=true]")
    box = p.locator("#drawing").bounding_box()
    # three clicks with the path tool add three points after the insertion point
    for dy in (0.3, 0.5, 0.7):
        p.mouse.click(box["x"] + box["width"] * 0.5, box["y"] + box["height"] * dy)
    assert len(_request_json(p)["path"]["points_m"]) == 4
    # a wall: two clicks and Enter
    p.check('input[name="tool"][value="wall"]')
    p.mouse.click(box["x"] + box["width"] * 0.2, box["y"] + box["height"] * 0.2)
    p.mouse.click(box["x"] + box["width"] * 0.25, box["y"] + box["height"] * 0.8)
    p.keyboard.press("Enter")
    (wall,) = _request_json(p)["obstacles"]
    assert len(wall["polyline_m"]) == 2
    assert p.locator("#obstacles .obstacle.wall").count() == 1
    # a circle: centre, then a point on its edge
    p.check('input[name="tool"][value="circle"]')
    p.mouse.click(box["x"] + box["width"] * 0.8, box["y"] + box["height"] * 0.5)
    p.mouse.click(box["x"] + box["width"] * 0.82, box["y"] + box["height"] * 0.5)
    assert p.locator("#obstacles .obstacle.circle").count() == 1
    p.click("#undo")  # takes the circle back
    assert p.locator("#obstacles .obstacle.circle").count() == 0
    # pasted points (metres, one pair per line) replace the drawn path
    p.fill("#points", "0, 0\n0.001, -0.014\n0.003, -0.028\n")
    p.click("#apply-points")
    assert _request_json(p)["path"]["points_m"] == [[0, 0], [0.001, -0.014], [0.003, -0.028]]
    request = _request_json(p)
    request["obstacles"] = []  # the clicked wall may cross the path
    request["solver"] = {"starts": 1, "max_iterations": 15}
    p.fill("#request", json.dumps(request))
    p.click("#run")
    p.wait_for_selector("#assessment .summary", timeout=DESIGN_TIMEOUT_MS)
    assert p.locator("[data-step]").count() == 2
    page.assert_clean()


def test_a_refused_request_shows_the_problem(page: Page) -> None:
    p = page.open("/viewer")
    p.wait_for_selector("body[data-ready=true]")
    p.fill("#request", json.dumps({"path": {"points_m": [[0, 0], [2, -14], [3, -28]]}}))
    p.click("#run")
    p.wait_for_selector("#error:not([hidden])")
    text = p.inner_text("#error")
    assert "lengths are in metres" in text and "422" in text
    # the browser logs the 422 of the fetch itself; nothing else may go wrong
    assert all("422" in e for e in page.errors), page.errors


def test_the_interactive_docs_load_without_the_internet(page: Page) -> None:
    p = page.open("/docs")
    title = p.wait_for_selector(".swagger-ui .info .title", timeout=30_000)
    assert "Magnetic tentacle design service" in title.inner_text()
    # the operations are rendered from the OpenAPI 3.1 document
    p.wait_for_selector("#operations-designs-designs-create_design", timeout=30_000)
    page.assert_clean()
