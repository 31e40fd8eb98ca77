"""The browser viewer and /docs in a real headless Chromium, against a real uvicorn server.

Driven by Playwright with Debian's ``/usr/bin/chromium`` (Playwright's own browser
downloads are not used). Locally the tests skip when Chromium or Playwright is missing; in
CI (``CI`` set) they fail instead, so a green CI run has really run them.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from collections.abc import Iterator
from typing import Any
from urllib.parse import urlsplit

import httpx
import pytest

from api_schemas import DesignRequest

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


def _number(text: str) -> float:
    """The first number in a cell's text ("12.34 mT", "-45.0°")."""
    return float(text.split()[0].rstrip("°,"))


def _assert_numbers_shown(p: Any, design: dict[str, Any]) -> None:
    """The step panel and the sheet show the design's field and magnetisation, in mT and deg.

    The expected values are worked out here from the response's SI vectors (|B| = hypot,
    angle = atan2 from +x), not read from the page's own code.
    """
    magnetization = sorted(design["magnetization"], key=lambda m: m["segment"])
    n = len(magnetization)
    # the sheet: one row per segment (1 = tip) and one per step
    rows = p.locator("#sheet table.segments tbody tr")
    assert rows.count() == n == len(design["shapes"])
    for i, m in enumerate(magnetization):
        row = rows.nth(i)
        assert row.get_attribute("data-segment") == str(m["segment"]) == str(i + 1)
        shown = _number(row.locator('[data-q="angle_deg"]').inner_text())
        assert shown == pytest.approx(math.degrees(m["angle_rad"]), abs=0.051)
        mx = _number(row.locator('[data-q="mx_ma_m2"]').inner_text())
        assert mx == pytest.approx(1e3 * m["vector_a_m2"][0], abs=5.1e-4)
    step_rows = p.locator("#sheet table.steps tbody tr")
    assert step_rows.count() == len(design["fields"])
    for field in design["fields"]:
        bx, by = field["vector_t"][:2]
        magnitude_mt = 1e3 * math.hypot(*field["vector_t"])
        angle_deg = math.degrees(math.atan2(by, bx))
        row = p.locator(f'#sheet table.steps tr[data-row-step="{field["step"]}"]')
        assert _number(row.locator('[data-q="field_mt"]').inner_text()) \
            == pytest.approx(magnitude_mt, abs=0.0051)
        assert _number(row.locator('[data-q="field_angle_deg"]').inner_text()) \
            == pytest.approx(angle_deg, abs=0.051)
        # the panel of the shown step, step by step through the slider
        p.fill("#step", str(field["step"]))
        p.dispatch_event("#step", "input")
        panel = p.locator("#step-panel")
        assert panel.get_attribute("data-shown-step") == str(field["step"])
        assert f"Step {field['step']} of {len(design['shapes'])}" in panel.inner_text()
        assert _number(panel.locator('[data-q="field_mt"]').inner_text()) \
            == pytest.approx(magnitude_mt, abs=0.0051)
        assert _number(panel.locator('[data-q="field_angle_deg"]').inner_text()) \
            == pytest.approx(angle_deg, abs=0.051)
        bx_shown, by_shown = (float(v) for v in panel.locator('[data-q="field_xy_mt"]')
                              .inner_text().replace("mT", "").split(","))
        assert (bx_shown, by_shown) == pytest.approx((1e3 * bx, 1e3 * by), abs=0.0051)
        # one segment per step: at step k the k distal-most segments (1..k) are out
        out = panel.locator("table.step-magnets tbody tr")
        assert out.count() == field["step"]
        for j in range(field["step"]):
            assert out.nth(j).get_attribute("data-segment") == str(j + 1)
            assert _number(out.nth(j).locator('[data-q="angle_deg"]').inner_text()) \
                == pytest.approx(math.degrees(magnetization[j]["angle_rad"]), abs=0.051)
        # the sheet marks the shown step
        assert "current" in (row.get_attribute("class") or "").split()
        # the drawing numbers the segments out, as the tables do
        numbers = p.locator("#labels [data-segment-label]").all_text_contents()
        assert numbers == [str(j + 1) for j in range(field["step"])]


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
    # the axes say their unit
    labels = p.locator("#labels text.axis-title").all_text_contents()
    assert labels == ["y [mm]", "x [mm]"]
    _assert_numbers_shown(p, design)
    # the shown step's tentacle is drawn with its diameter [mm], as the request sets it
    radius_m = DesignRequest.model_validate(scenario).tentacle.radius_m
    (body,) = p.locator("#body .body").all()
    assert body.get_attribute("data-body-step") == "4"
    assert float(body.get_attribute("stroke-width")) == pytest.approx(2e3 * radius_m)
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


def test_a_design_id_that_does_not_exist_is_said_where_the_design_would_be(page: Page) -> None:
    p = page.open("/viewer?design=nope")
    p.wait_for_selector("body[data-ready=true]")
    box = p.locator("#design-error")
    assert box.is_visible()
    text = box.inner_text()
    assert "nope" in text and "404" in text
    # in the stage, above the drawing, not at the foot of the controls
    stage = p.locator("#stage").bounding_box()
    shown = box.bounding_box()
    assert stage["x"] <= shown["x"] and shown["x"] + shown["width"] <= stage["x"] + stage["width"]
    assert shown["y"] < p.locator("#drawing").bounding_box()["y"]
    assert p.locator("#error").is_hidden()
    assert "No design yet" not in p.inner_text("#results")
    assert "nope" in p.inner_text("#summary-line")
    p.screenshot(path="/tmp/viewer-nope.png")
    # the browser logs the 404s of the fetches themselves; nothing else may go wrong
    assert page.errors and all("404" in e for e in page.errors), page.errors


@pytest.mark.parametrize("width", [900, 1200, 1400])  # 1200: where the layout switches
def test_the_viewer_fits_the_window_without_overlap(browser: Any, live_server: str,
                                                    width: int) -> None:
    scenario = httpx.get(f"{live_server}/v1/scenarios/A").json()
    r = httpx.post(f"{live_server}/v1/designs", json=scenario, timeout=180.0)
    assert r.status_code in (200, 201), r.text
    design = r.json()
    page = Page(browser, live_server)
    try:
        page.page.set_viewport_size({"width": width, "height": 900})
        p = page.open(f"/viewer?design={design['id']}")
        p.wait_for_selector("#assessment .summary")
        p.screenshot(path=f"/tmp/viewer-{width}.png", full_page=True)
        assert p.evaluate("document.documentElement.scrollWidth <= window.innerWidth")
        assert p.locator("#step-panel table.step-magnets").is_visible()
        # the three parts of the page do not lie on one another
        boxes = {name: p.locator(name).bounding_box()
                 for name in ("#controls", "#stage", "#results")}
        names = list(boxes)
        for i, a in enumerate(names):
            for b in names[i + 1:]:
                u, v = boxes[a], boxes[b]
                apart = (u["x"] + u["width"] <= v["x"] or v["x"] + v["width"] <= u["x"]
                         or u["y"] + u["height"] <= v["y"] or v["y"] + v["height"] <= u["y"])
                assert apart, (a, u, b, v)
        # each legend entry keeps its symbol on its line: one line high, the key inside it
        entries = p.locator("#legend li")
        assert entries.count() == 8
        for i in range(entries.count()):
            entry = entries.nth(i).bounding_box()
            key = entries.nth(i).locator(".key").bounding_box()
            assert entry["height"] < 2.2 * 0.78 * 16, entries.nth(i).inner_text()
            assert entry["y"] <= key["y"] and key["y"] + key["height"] <= entry["y"] \
                + entry["height"] + 1
        # no numbers table is wider than its panel
        panel = p.locator("#results").bounding_box()
        for t in p.locator("#results table").all():
            b = t.bounding_box()
            assert b["x"] + b["width"] <= panel["x"] + panel["width"] + 1
        page.assert_clean()
    finally:
        page.close()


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


# ------------------------------------------------------------------------------- 3-D
# A 3-D response (DESIGN.md §8-§9) of true 3-D equilibria, built in tests/response3d.py, is
# served to the page by intercepting its two fetches: the viewer is tested on the wire format,
# whatever the service answers today.

def _serve_design(p: Any, request: dict[str, Any], design: dict[str, Any]) -> None:
    base = f"**/v1/designs/{design['id']}"
    p.route(base, lambda route: route.fulfill(status=200, content_type="application/json",
                                              body=json.dumps(design)))
    p.route(f"{base}/request", lambda route: route.fulfill(
        status=200, content_type="application/json", body=json.dumps(request)))


def _open_3d(page: Page, request: dict[str, Any], design: dict[str, Any]) -> Any:
    p = page.page
    _serve_design(p, request, design)
    p.goto(f"{page.base}/viewer?design={design['id']}")
    p.wait_for_selector("body[data-ready=true]")
    p.wait_for_selector(f'#view3d[data-shown-step="{len(design["shapes"])}"]')
    p.evaluate("() => new Promise((r) => requestAnimationFrame(() => r()))")
    return p


def _drawn(p: Any) -> dict[str, dict[str, Any]]:
    return {o["name"]: o for o in p.evaluate("window.viewer3d.summary()")}


def _world_mm(vectors: list[list[float]]) -> list[float]:
    """Points [m] as one flat list of coordinates [mm] (pytest.approx takes no nesting)."""
    return [1e3 * v for p in vectors for v in p]


def _flat(points: list[list[float]]) -> list[float]:
    return [v for p in points for v in p]


def _rotate(q: list[float], v: list[float]) -> list[float]:
    """q (w, x, y, z) applied to v: v + 2 w (u x v) + 2 u x (u x v), worked out here."""
    w, u = q[0], q[1:]

    def cross(a: list[float], b: list[float]) -> list[float]:
        return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]

    t = [2 * c for c in cross(u, v)]
    return [v[i] + w * t[i] + cross(u, t)[i] for i in range(3)]


@pytest.mark.parametrize("links_per_segment", [1, 2])
def test_a_3d_design_is_drawn_in_3d_with_every_step_and_obstacle(
        page: Page, links_per_segment: int) -> None:
    from response3d import response3d

    request, design = response3d("uniform", links_per_segment=links_per_segment)
    p = _open_3d(page, request, design)
    assert p.get_attribute("body", "data-view") == "3d"
    assert p.locator("#drawing").is_hidden() and p.locator("#canvas3d").is_visible()
    assert p.locator("#legend3d").is_visible() and p.locator("#legend").is_hidden()
    drawn = _drawn(p)
    # every obstacle, as its kind
    kinds = {f"obstacle-{i}": k for i, k in enumerate(["sphere", "tube", "lumen", "mesh"])}
    assert {name: drawn[name]["kind"] for name in kinds} == kinds
    assert drawn["obstacle-3"]["triangles"] == len(request["obstacles"][3]["mesh"]["triangles"])
    centre = request["obstacles"][0]["center_m"]
    assert drawn["obstacle-0"]["position"] == pytest.approx([1e3 * c for c in centre])
    # every step, through its predicted joints [mm], and on screen
    n = len(design["shapes"])
    for shape in design["shapes"]:
        line = drawn[f"shape-{shape['step']}"]
        assert line["visible"]
        assert _flat(line["points"]) == pytest.approx(_world_mm(shape["points_m"]), abs=1e-4)
        ndc = p.evaluate(f"window.viewer3d.project('shape-{shape['step']}')")
        assert all(-1 <= x <= 1 and -1 <= y <= 1 for x, y, _ in ndc), ndc
        assert drawn[f"field-{shape['step']}"]["vector_t"] == pytest.approx(
            design["fields"][shape["step"] - 1]["vector_t"])
    assert drawn[f"body-{n}"]["kind"] == "body"
    # the magnetisation of each segment: mu (body frame) turned by its middle link's frame
    last = design["shapes"][-1]
    N = len(last["points_m"]) - 1
    for m in design["magnetization"]:
        distal = N - (m["segment"] - 1) * links_per_segment
        middle = (distal - links_per_segment + 1 + distal) // 2
        world = _rotate(last["frames"][middle - 1], m["vector_a_m2"])
        norm = math.sqrt(sum(c * c for c in world))
        assert drawn[f"magnet-{m['segment']}"]["world"] == pytest.approx(
            [c / norm for c in world], abs=1e-6)
    # the contact of the last step is marked
    assert sum(1 for o in drawn.values() if o["kind"] == "contact") == len(last["contacts"]) >= 1
    # the canvas is really drawn on (not a blank WebGL context)
    inked = p.evaluate("window.viewer3d.inkedPixels()")
    assert inked["inked"] > 0.01 * inked["total"], inked
    _assert_assessment_shown(p, design)
    # step back: the later steps are hidden, their field arrows gone
    p.fill("#step", "2")
    p.dispatch_event("#step", "input")
    p.wait_for_selector('#view3d[data-shown-step="2"]')
    drawn = _drawn(p)
    assert [drawn[f"shape-{k}"]["visible"] for k in range(1, n + 1)] \
        == [k <= 2 for k in range(1, n + 1)]
    assert sorted(o["step"] for o in drawn.values() if o["kind"] == "field") == [1, 2]
    assert sorted(o["segment"] for o in drawn.values() if o["kind"] == "magnet") == [1, 2]
    page.assert_clean()


def test_the_3d_view_rotates_zooms_and_shows_the_numbers(page: Page) -> None:
    from response3d import response3d

    request, design = response3d("uniform")
    p = _open_3d(page, request, design)
    tip = "window.viewer3d.project('shape-4').at(-1)"
    before = p.evaluate(tip)
    box = p.locator("#canvas3d").bounding_box()
    p.mouse.move(box["x"] + 0.5 * box["width"], box["y"] + 0.5 * box["height"])
    p.mouse.down()
    p.mouse.move(box["x"] + 0.7 * box["width"], box["y"] + 0.55 * box["height"], steps=5)
    p.mouse.up()
    rotated = p.evaluate(tip)
    assert math.dist(before[:2], rotated[:2]) > 0.05  # the drag turned the scene
    # the front view looks along -z: screen x grows with world x, screen y with world y
    p.click('#view3d-controls button[data-view="front"]')
    a, b = p.evaluate("window.viewer3d.project('shape-4')")[0:2]
    pa, pb = design["shapes"][3]["points_m"][0:2]
    assert (b[0] - a[0]) * (pb[0] - pa[0]) >= 0 and (b[1] - a[1]) * (pb[1] - pa[1]) > 0
    # the wheel zooms in: the shape spans more of the screen
    span = p.evaluate("(() => { const q = window.viewer3d.project('shape-4');"
                      " return Math.hypot(q[0][0] - q.at(-1)[0], q[0][1] - q.at(-1)[1]); })()")
    p.mouse.move(box["x"] + 0.5 * box["width"], box["y"] + 0.5 * box["height"])
    p.mouse.wheel(0, -400)
    p.evaluate("() => new Promise((r) => requestAnimationFrame(() => r()))")
    zoomed = p.evaluate("(() => { const q = window.viewer3d.project('shape-4');"
                        " return Math.hypot(q[0][0] - q.at(-1)[0], q[0][1] - q.at(-1)[1]); })()")
    assert zoomed > 1.2 * span
    # the tip-driven baseline on request, up to the shown step, through its own points
    assert not [o for o in _drawn(p).values() if o["kind"] == "baseline"]
    p.check("#show-baseline")
    p.wait_for_function("window.viewer3d.summary().some((o) => o.kind === 'baseline')")
    baseline = {o["step"]: o for o in _drawn(p).values() if o["kind"] == "baseline"}
    assert sorted(baseline) == [1, 2, 3, 4]
    for shape in design["baseline"]["shapes"]:
        assert _flat(baseline[shape["step"]]["points"]) == pytest.approx(
            _world_mm(shape["points_m"]), abs=1e-4)
    # the numbers: three field components per step and three magnetisation components
    for field in design["fields"]:
        row = p.locator(f'#sheet table.steps tr[data-row-step="{field["step"]}"]')
        shown = [_number(row.locator(f'[data-q="{q}"]').inner_text())
                 for q in ("bx_mt", "by_mt", "bz_mt")]
        assert shown == pytest.approx([1e3 * b for b in field["vector_t"]], abs=0.0051)
    for m in design["magnetization"]:
        row = p.locator(f'#sheet table.segments tr[data-segment="{m["segment"]}"]')
        assert _number(row.locator('[data-q="mz_ma_m2"]').inner_text()) \
            == pytest.approx(1e3 * m["vector_a_m2"][2], abs=5.1e-4)
    # x-only errors are null in 3-D: not listed; 3-D distances are
    metrics = p.inner_text("#metrics")
    assert "3-D" in metrics and ", x" not in metrics
    page.assert_clean()


@pytest.mark.parametrize("source", ["coils", "magnets"])
def test_the_actuator_is_drawn_with_the_tentacle_and_its_commands_listed(
        page: Page, source: str) -> None:
    from response3d import response3d

    request, design = response3d(source)
    p = _open_3d(page, request, design)
    p.check("#show-actuator")
    p.wait_for_function("window.viewer3d.summary().some((o) => o.kind === 'coil' ||"
                        " o.kind === 'magnet-body')")
    drawn = _drawn(p)
    n = len(design["shapes"])
    spec = request["actuation"]["source"]
    if source == "coils":
        coils = [o for o in drawn.values() if o["kind"] == "coil"]
        assert len(coils) == len(spec["coils"])
        for i, coil in enumerate(spec["coils"]):
            assert drawn[f"coil-{i}"]["position"] == pytest.approx(
                [1e3 * c for c in coil["center_m"]])
        rows = p.locator("#sheet table.commands tbody tr")
        assert rows.count() == n
        for command in design["actuation_commands"]:
            row = p.locator(f'#sheet table.commands tr[data-command-step="{command["step"]}"]')
            shown = [_number(row.locator(f'[data-q="current_{c + 1}_a"]').inner_text())
                     for c in range(len(spec["coils"]))]
            assert shown == pytest.approx(command["currents_a"], abs=0.051)
    else:
        for i in range(len(spec["magnets"])):
            body = drawn[f"magnet-body-{i}"]
            pose = design["actuation_commands"][-1]["magnets"][i]
            assert body["position"] == pytest.approx([1e3 * c for c in pose["position_m"]])
            path = _flat(drawn[f"magnet-path-{i}"]["points"])
            assert path == pytest.approx(_world_mm(
                [c["magnets"][i]["position_m"] for c in design["actuation_commands"]]), abs=1e-4)
        assert p.locator("#sheet table.commands tbody tr").count() == n * len(spec["magnets"])
    # the field at every link of the shown step, as the response gives it
    links = sorted((o for o in drawn.values() if o["kind"] == "link-field"),
                   key=lambda o: o["link"])
    assert _flat([o["vector_t"] for o in links]) \
        == pytest.approx(_flat(design["shapes"][-1]["field_at_links_t"]))
    p.screenshot(path=f"/tmp/viewer3d-{source}.png")
    # with the actuator in the fit, the whole set is on screen
    for name in (o["name"] for o in drawn.values()
                 if o["kind"] in ("coil", "magnet-body")):
        ndc = p.evaluate(f"window.viewer3d.project('{name}')")
        assert all(-1.05 <= x <= 1.05 and -1.05 <= y <= 1.05 for x, y, _ in ndc), name
    page.assert_clean()


@pytest.mark.parametrize("width", [900, 1400])
def test_the_3d_viewer_fits_the_window(browser: Any, live_server: str, width: int) -> None:
    from response3d import response3d

    request, design = response3d("coils")
    page = Page(browser, live_server)
    try:
        page.page.set_viewport_size({"width": width, "height": 900})
        p = _open_3d(page, request, design)
        p.screenshot(path=f"/tmp/viewer3d-{width}.png", full_page=True)
        assert p.evaluate("document.documentElement.scrollWidth <= window.innerWidth")
        boxes = {name: p.locator(name).bounding_box()
                 for name in ("#controls", "#stage", "#results")}
        names = list(boxes)
        for i, a in enumerate(names):
            for b in names[i + 1:]:
                u, v = boxes[a], boxes[b]
                apart = (u["x"] + u["width"] <= v["x"] or v["x"] + v["width"] <= u["x"]
                         or u["y"] + u["height"] <= v["y"] or v["y"] + v["height"] <= u["y"])
                assert apart, (a, u, b, v)
        canvas = p.locator("#canvas3d").bounding_box()
        stage = boxes["#stage"]
        assert canvas["width"] > 300 and canvas["height"] > 250
        assert canvas["x"] + canvas["width"] <= stage["x"] + stage["width"] + 1
        panel = p.locator("#results").bounding_box()
        for t in p.locator("#results table").all():
            b = t.bounding_box()
            assert b["x"] + b["width"] <= panel["x"] + panel["width"] + 1, t.get_attribute("class")
        page.assert_clean()
    finally:
        page.close()


def test_a_pasted_3d_request_is_drawn_in_3d_before_it_is_run(page: Page) -> None:
    from response3d import response3d

    request, _ = response3d("uniform")
    p = page.open("/viewer")
    p.wait_for_selector("body[data-ready=true]")
    assert p.get_attribute("body", "data-view") == "2d"
    # nothing of the 3-D view is loaded for a planar page
    assert not any("three" in u or "viewer3d" in u for u in page.requests)
    p.fill("#request", json.dumps(request))
    p.click("#apply-request")
    p.wait_for_function("window.viewer3d.summary() !== null")
    assert p.get_attribute("body", "data-view") == "3d"
    p.wait_for_function("window.viewer3d.summary().some((o) => o.name === 'obstacle-3')")
    drawn = _drawn(p)
    assert [drawn[f"obstacle-{i}"]["kind"] for i in range(4)] == ["sphere", "tube", "lumen",
                                                                   "mesh"]
    assert p.locator('input[name="tool"][value="path"]').is_disabled()
    # pasted 3-D points replace the path
    p.fill("#points", "0, 0, 0\n0.001, -0.014, 0.002\n0.003, -0.028, 0.004\n")
    p.click("#apply-points")
    assert _request_json(p)["path"]["points_m"][2] == [0.003, -0.028, 0.004]
    page.assert_clean()


@pytest.mark.parametrize("source", ["coils", "magnets"])
def test_a_planar_design_with_a_source_draws_its_actuator_projected_and_the_link_fields(
        page: Page, source: str) -> None:
    from response3d import response2d

    request, design = response2d(source)
    p = page.page
    _serve_design(p, request, design)
    p.goto(f"{page.base}/viewer?design={design['id']}")
    p.wait_for_selector("#assessment .summary")
    assert p.get_attribute("body", "data-view") == "2d"
    assert not any("three" in u for u in page.requests)  # the planar page stays planar
    n = len(design["shapes"])
    last = design["shapes"][-1]
    # the in-plane field at every link of the shown step
    assert p.locator("#fields .link-field").count() == len(last["points_m"]) - 1
    spec = request["actuation"]["source"]
    if source == "coils":
        coils = p.locator("#actuator .coil")
        assert coils.count() == len(spec["coils"])
        for i, coil in enumerate(spec["coils"]):
            pts = [tuple(map(float, q.split(","))) for q in
                   coils.nth(i).get_attribute("points").split()]
            # a loop of radius r about the unit normal n projects onto x-y with half-widths
            # r sqrt(1 - n_x^2) and r sqrt(1 - n_y^2) about its centre [mm]
            r = 1e3 * coil["radius_m"]
            nx, ny, _ = (c / math.hypot(*coil["normal"]) for c in coil["normal"])
            xs, ys = [q[0] for q in pts], [q[1] for q in pts]
            assert 0.5 * (max(xs) - min(xs)) == pytest.approx(r * math.sqrt(1 - nx**2),
                                                              rel=3e-3, abs=1e-6)
            assert 0.5 * (max(ys) - min(ys)) == pytest.approx(r * math.sqrt(1 - ny**2),
                                                              rel=3e-3, abs=1e-6)
            assert 0.5 * (max(xs) + min(xs)) == pytest.approx(1e3 * coil["center_m"][0],
                                                              abs=1e-3 * r)
        assert p.locator("#sheet table.commands tbody tr").count() == n
        currents = p.locator('#step-panel [data-q="currents_a"]').inner_text()
        assert len(currents.split(",")) == len(spec["coils"])
    else:
        for i in range(len(spec["magnets"])):
            path = p.locator(f'#actuator .magnet-path[data-magnet="{i}"]').get_attribute(
                "points").split()
            drawn = [tuple(map(float, q.split(","))) for q in path]
            for q, c in zip(drawn, design["actuation_commands"], strict=True):
                x, y = (1e3 * v for v in c["magnets"][i]["position_m"][:2])
                assert q == pytest.approx((x, y), abs=1e-6)
            body = p.locator(f'#actuator .magnet-body[data-magnet="{i}"]')
            corners = [tuple(map(float, q.split(","))) for q in
                       body.get_attribute("points").split()]
            x, y = (1e3 * v for v in design["actuation_commands"][-1]["magnets"][i]
                    ["position_m"][:2])
            assert min(q[0] for q in corners) < x < max(q[0] for q in corners)
            assert min(q[1] for q in corners) < y < max(q[1] for q in corners)
        assert p.locator("#sheet table.commands tbody tr").count() == n * len(spec["magnets"])
    page.assert_clean()


def test_without_webgl_the_3d_view_says_so_and_the_numbers_stay(browser: Any,
                                                                 live_server: str) -> None:
    from response3d import response3d

    request, design = response3d("uniform")
    no_gl = browser.browser_type.launch(executable_path=CHROMIUM,
                                        args=[*ARGS, "--disable-webgl", "--disable-3d-apis"])
    page = Page(no_gl, live_server)
    try:
        p = page.page
        _serve_design(p, request, design)
        p.goto(f"{live_server}/viewer?design={design['id']}")
        p.wait_for_selector("body[data-ready=true]")
        p.wait_for_selector('#view3d[data-error="no-webgl"]')
        assert "needs WebGL" in p.inner_text("#view3d")
        _assert_assessment_shown(p, design)
        assert p.locator("#sheet table.steps tbody tr").count() == len(design["fields"])
        # only three.js's own report of the missing context, nothing thrown at the page
        assert all("WebGL" in e for e in page.errors), page.errors
    finally:
        page.close()
        no_gl.close()


def _tube_mesh(centreline: list[list[float]], radius: float, around: int) -> dict[str, Any]:
    """A segmented-anatomy stand-in: a closed-around (open-ended) tube of triangles."""
    import numpy as np

    c = np.asarray(centreline)
    t = np.gradient(c, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    n = np.cross(t, [0.0, 0.0, 1.0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    b = np.cross(t, n)
    a = np.linspace(0, 2 * np.pi, around, endpoint=False)
    rings = c[:, None] + radius * (np.cos(a)[None, :, None] * n[:, None]
                                   + np.sin(a)[None, :, None] * b[:, None])
    triangles = []
    for i in range(len(c) - 1):
        for k in range(around):
            p, q = i * around + k, i * around + (k + 1) % around
            triangles += [[p, q, p + around], [q, q + around, p + around]]
    return {"mesh": {"vertices_m": rings.reshape(-1, 3).tolist(), "triangles": triangles}}


def test_a_large_anatomy_mesh_is_drawn_once_and_kept_while_stepping(page: Page) -> None:
    import numpy as np
    from response3d import response3d

    request, design = response3d("uniform")
    desired = np.asarray(design["desired"]["points_m"])
    # 60 rings of 64 around the desired chain, refined along it: 7552 triangles
    s = np.linspace(0, len(desired) - 1, 60)
    centreline = np.column_stack([np.interp(s, np.arange(len(desired)), desired[:, i])
                                  for i in range(3)])
    request["obstacles"].append(_tube_mesh(centreline.tolist(), 0.0075, 64))
    p = _open_3d(page, request, design)
    drawn = _drawn(p)
    mesh = drawn["obstacle-4"]
    assert mesh["kind"] == "mesh" and mesh["triangles"] == 59 * 64 * 2
    for step in (1, 3, 2):
        p.fill("#step", str(step))
        p.dispatch_event("#step", "input")
        p.wait_for_selector(f'#view3d[data-shown-step="{step}"]')
        again = _drawn(p)
        assert again["obstacle-4"]["uuid"] == mesh["uuid"]  # not rebuilt
        assert again[f"shape-{step}"]["visible"] and not again.get(f"body-{step + 1}")
    page.assert_clean()


def test_a_pasted_3d_request_is_designed_by_the_service_and_drawn(page: Page) -> None:
    """End to end: the viewer sends a 3-D request to the real service and draws its answer."""
    request = {
        "path": {"points_m": [[0.0, 0.0, 0.0], [0.001, -0.014, 0.0015],
                              [0.003, -0.028, 0.004]]},
        "obstacles": [
            {"center_m": [0.008, -0.02, 0.0], "radius_m": 0.002},
            {"lumen": {"centerline_m": [[0.0, 0.005, 0.0], [0.001, -0.014, 0.0015],
                                        [0.003, -0.028, 0.004], [0.004, -0.035, 0.005]],
                       "radius_m": 0.005}},
        ],
        "tentacle": {"n_segments": 2},
        "solver": {"starts": 1, "max_iterations": 15},
    }
    p = page.open("/viewer")
    p.wait_for_selector("body[data-ready=true]")
    p.fill("#request", json.dumps(request))
    p.click("#run")
    p.wait_for_selector("#assessment .summary", timeout=DESIGN_TIMEOUT_MS)
    design_id = p.url.split("design=")[1]
    design = httpx.get(f"{page.base}/v1/designs/{design_id}").json()
    assert len(design["shapes"][0]["points_m"][0]) == 3 and design["shapes"][0]["frames"]
    n = len(design["shapes"])
    p.wait_for_selector(f'#view3d[data-shown-step="{n}"]')
    drawn = _drawn(p)
    assert [drawn[f"obstacle-{i}"]["kind"] for i in range(2)] == ["sphere", "lumen"]
    for shape in design["shapes"]:
        line = drawn[f"shape-{shape['step']}"]
        assert _flat(line["points"]) == pytest.approx(_world_mm(shape["points_m"]), abs=1e-4)
    assert sorted(o["segment"] for o in drawn.values() if o["kind"] == "magnet") \
        == [m["segment"] for m in design["magnetization"]]
    _assert_assessment_shown(p, design)
    # the stored design reopens in 3-D with its request's obstacles
    p.goto(f"{page.base}/viewer?design={design_id}")
    p.wait_for_selector(f'#view3d[data-shown-step="{n}"]')
    assert _drawn(p)["obstacle-1"]["kind"] == "lumen"
    page.assert_clean()


def test_a_built_in_actuator_named_in_the_request_is_drawn_from_its_listing(page: Page) -> None:
    from response3d import response3d

    listing = {a["name"]: a for a in httpx.get(f"{page.base}/v1/actuators").json()}
    coils = listing["eight_coil"]["source"]["coils"]
    request, design = response3d("uniform")
    request["actuation"] = {"max_field_t": 0.02,
                            "source": {"kind": "builtin", "name": "eight_coil"}}
    p = _open_3d(page, request, design)
    p.check("#show-actuator")
    p.wait_for_function("window.viewer3d.summary().some((o) => o.kind === 'coil')")
    drawn = _drawn(p)
    assert sum(1 for o in drawn.values() if o["kind"] == "coil") == len(coils) == 8
    for i, coil in enumerate(coils):
        assert drawn[f"coil-{i}"]["position"] == pytest.approx([1e3 * c for c in coil["center_m"]])
    page.assert_clean()
