// The design viewer: edit a design request (draw or paste a path, circles and walls), run it
// against this service, and watch the insertion step by step. Vanilla JS and SVG, no build.
//
// Units: the wire is SI (metres, tesla, A m^2); the drawing is in millimetres, y up, the
// insertion point at the origin. Hooks that tests and tools rely on: every reached shape is
// an SVG element with data-step="k", and the assessment is shown in #assessment. The numbers
// of the shown step are in #step-panel, those of all steps and segments in #sheet; each number
// cell carries data-q (the quantity and its unit) so a tool can read it back.
//
// A 3-D request or design (DESIGN.md §8: any vector with three components) is shown by
// viewer3d.js instead of the SVG (WebGL, three.js vendored next to this file), loaded only
// then: the planar page is what it was.

const SVG_NS = "http://www.w3.org/2000/svg";
const MM = 1000; // [mm/m], display only
const MT = 1000; // [mT/T], display only
const MAM2 = 1000; // [mA m^2 / A m^2], display only
const DEG = 180 / Math.PI; // [deg/rad], display only
const STEP_MS = 700; // playback: time per insertion step [ms]

const $ = (id) => document.getElementById(id);

const state = {
  request: { path: { points_m: [[0, 0]] }, obstacles: [] }, // the request being edited
  edits: [], // what Undo takes back: "path" or "obstacle", most recent last
  design: null, // the DesignResponse shown, or null
  step: 1, // the insertion step shown, 1-based
  draftCircle: null, // centre [m] of a circle being drawn
  draftWall: null, // points [m] of a wall being drawn
  pointer: null, // last pointer position [m]
  view: { x0: -30, y0: -70, w: 60, h: 80 }, // visible world box [mm]
  timer: null, // playback interval
  view3d: null, // the 3-D view (viewer3d.js), once loaded
  view3dLoading: null, // its import, while it loads
  view3dKey: null, // what the 3-D view was last fitted to
  actuators: null, // GET /v1/actuators, once a request names a built-in one
};

// ------------------------------------------------------------------ small helpers
function el(name, attrs = {}, parent = null) {
  const node = document.createElementNS(SVG_NS, name);
  for (const [key, value] of Object.entries(attrs)) node.setAttribute(key, value);
  if (parent) parent.appendChild(node);
  return node;
}

function clear(node) {
  while (node.firstChild) node.removeChild(node.firstChild);
}

function fmt(value, digits = 3) {
  return value === null || value === undefined ? "–" : Number(value).toFixed(digits);
}

function round5(value) {
  return Math.round(value * 1e5) / 1e5; // 0.01 mm: finer than anyone clicks
}

function rotate([x, y], angle) {
  const c = Math.cos(angle);
  const s = Math.sin(angle);
  return [c * x - s * y, s * x + c * y];
}

// viridis, as the CLI's figures use it: one colour per insertion step
const VIRIDIS = [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]];
function stepColour(index, count) {
  const t = (0.85 * index) / Math.max(count - 1, 1);
  const x = t * (VIRIDIS.length - 1);
  const i = Math.min(Math.floor(x), VIRIDIS.length - 2);
  const f = x - i;
  const rgb = VIRIDIS[i].map((c, k) => Math.round(c + f * (VIRIDIS[i + 1][k] - c)));
  return `rgb(${rgb.join(",")})`;
}

function pathPoints(request) {
  const path = request && request.path;
  return path && Array.isArray(path.points_m) ? path.points_m : null;
}

// a request or design is 3-D when any of its vectors has three components (DESIGN.md §8)
function requestIs3d(request) {
  if (!request || typeof request !== "object") return false;
  const three = (v) => Array.isArray(v) && v.length === 3 && v.every((x) => typeof x === "number");
  const points = pathPoints(request) || [];
  if (points.some(three)) return true;
  for (const o of request.obstacles || []) {
    if (!o || typeof o !== "object") continue;
    if (o.lumen || o.mesh || three(o.center_m)) return true;
    if (Array.isArray(o.polyline_m) && o.polyline_m.some(three)) return true;
  }
  const env = request.environment || {};
  if (three(env.gravity_m_per_s2) || three(env.insertion_direction)) return true;
  const m = request.magnetization || {};
  return Array.isArray(m.vectors_a_m2) && m.vectors_a_m2.some(three);
}

function designIs3d(design) {
  const shape = design && design.shapes && design.shapes[0];
  return Boolean(shape && shape.points_m.length && shape.points_m[0].length === 3);
}

function is3d() {
  return state.design ? designIs3d(state.design) : requestIs3d(state.request);
}

// ------------------------------------------------------------------ the API
async function api(method, url, body) {
  const init = { method, headers: { Accept: "application/json, application/problem+json" } };
  if (body !== undefined) {
    init.headers["Content-Type"] = "application/json";
    init.body = JSON.stringify(body);
  }
  let response;
  try {
    response = await fetch(url, init);
  } catch (error) {
    return { ok: false, status: 0, data: { title: "The service could not be reached",
                                           detail: String(error) } };
  }
  let data = null;
  try {
    data = await response.json();
  } catch {
    data = { title: `HTTP ${response.status}`, detail: "the answer was not JSON" };
  }
  return { ok: response.ok, status: response.status, data };
}

function problemText(problem, status) {
  const lines = [`${problem.title || "Error"}${status ? ` (${status})` : ""}`];
  if (problem.detail) lines.push(problem.detail);
  for (const e of problem.errors || []) {
    const loc = (e.loc || []).filter((part) => part !== "body").join(".");
    if (!problem.detail || !problem.detail.includes(e.msg)) lines.push(`• ${loc}: ${e.msg}`);
  }
  return lines.join("\n");
}

function showProblem(problem, status) {
  const box = $("error");
  box.textContent = problemText(problem, status);
  box.hidden = false;
}

function showDesignProblem(id, problem, status) {
  // in the drawing's place: the design asked for by the link is what is missing
  const box = $("design-error");
  clear(box);
  const h = document.createElement("h2");
  h.textContent = `Design ${id} could not be shown`;
  const pre = document.createElement("p");
  pre.className = "problem";
  pre.textContent = problemText(problem, status);
  const hint = document.createElement("p");
  hint.textContent = "Check the link, or draw or load a problem and run it.";
  box.append(h, pre, hint);
  box.hidden = false;
  document.body.dataset.designError = "true";
  $("summary-line").textContent = `Design ${id} could not be loaded (${status || "no answer"}).`;
}

function hideProblem() {
  $("error").hidden = true;
  $("error").textContent = "";
  $("design-error").hidden = true;
  clear($("design-error"));
  if (document.body.dataset.designError) {
    delete document.body.dataset.designError;
    renderResults();
  }
}

function setStatus(text) {
  $("status").textContent = text;
}

// ------------------------------------------------------------------ the request
function writeRequest() {
  $("request").value = JSON.stringify(state.request, null, 2);
}

function readRequest() {
  // the text box is the source of truth: a user may have typed into it
  let parsed;
  try {
    parsed = JSON.parse($("request").value);
  } catch (error) {
    showProblem({ title: "The request is not JSON", detail: String(error.message) });
    return null;
  }
  if (parsed === null || typeof parsed !== "object" || Array.isArray(parsed)) {
    showProblem({ title: "The request must be a JSON object" });
    return null;
  }
  return parsed;
}

function setRequest(request, { keepDesign = false } = {}) {
  state.request = request;
  if (!Array.isArray(state.request.obstacles)) state.request.obstacles = [];
  state.edits = [];
  if (!keepDesign) setDesign(null);
  writeRequest();
}

function changed() {
  // a changed problem is no longer the one the shown design answers
  if (state.design) {
    setDesign(null);
    history.replaceState(null, "", "/viewer");
  }
  writeRequest();
  render();
}

function edited(kind) {
  state.edits.push(kind);
  changed();
}

function parsePoints(text) {
  const trimmed = text.trim();
  if (!trimmed) throw new Error("no points");
  let points;
  if (trimmed.startsWith("[")) {
    points = JSON.parse(trimmed);
  } else {
    points = trimmed.split(/\n+/).filter((line) => line.trim())
      .map((line) => line.trim().split(/[\s,;]+/).map(Number));
  }
  if (!Array.isArray(points) || points.length < 2) throw new Error("at least two points");
  const dim = Array.isArray(points[0]) && points[0].length === 3 ? 3 : 2;
  for (const p of points) {
    if (!Array.isArray(p) || p.length !== dim || !p.every(Number.isFinite)) {
      throw new Error(dim === 2 ? `not an [x, y] pair of numbers: ${JSON.stringify(p)}`
        : `not an [x, y, z] triple of numbers like the first point: ${JSON.stringify(p)}`);
    }
  }
  return points;
}

// ------------------------------------------------------------------ the design
function setDesign(design) {
  stopPlayback();
  state.design = design;
  const n = design ? design.shapes.length : 1;
  state.step = n;
  const slider = $("step");
  slider.max = String(n);
  slider.value = String(n);
  slider.disabled = !design;
  $("play").disabled = !design;
  renderResults();
}

function linksPerSegment(shapes) {
  const first = shapes.reduce((a, b) => (a.step <= b.step ? a : b));
  return Math.max(1, Math.round((first.points_m.length - 1) / first.step));
}

function segmentLengthMm(design) {
  const first = design.shapes.reduce((a, b) => (a.step <= b.step ? a : b));
  const [a, b] = [first.points_m[0], first.points_m[first.points_m.length - 1]];
  return Math.hypot(...b.map((v, i) => v - a[i])) * MM;
}

// ------------------------------------------------------------------ drawing
function contentBounds() {
  const xs = [0];
  const ys = [0];
  const add = (p, pad = 0) => {
    xs.push(p[0] * MM - pad, p[0] * MM + pad);
    ys.push(p[1] * MM - pad, p[1] * MM + pad);
  };
  (pathPoints(state.request) || []).forEach((p) => add(p));
  for (const o of state.request.obstacles || []) {
    if (Array.isArray(o.polyline_m)) o.polyline_m.forEach((p) => add(p));
    else if (Array.isArray(o.center_m)) add(o.center_m, (o.radius_m || 0) * MM);
  }
  if (state.design) {
    state.design.desired.points_m.forEach((p) => add(p));
    for (const s of state.design.shapes) s.points_m.forEach((p) => add(p));
    if (state.design.baseline) {
      for (const s of state.design.baseline.shapes) s.points_m.forEach((p) => add(p));
    }
  }
  return { x0: Math.min(...xs), x1: Math.max(...xs), y0: Math.min(...ys), y1: Math.max(...ys) };
}

function fitView() {
  if (is3d()) {
    state.view3dKey = null; // refit on the next 3-D render
    render();
    return;
  }
  const b = contentBounds();
  const w = Math.max(b.x1 - b.x0, 20);
  const h = Math.max(b.y1 - b.y0, 20);
  const margin = 0.12;
  const cx = (b.x0 + b.x1) / 2;
  const cy = (b.y0 + b.y1) / 2;
  state.view = { x0: cx - (w * (1 + 2 * margin)) / 2, y0: cy - (h * (1 + 2 * margin)) / 2,
                 w: w * (1 + 2 * margin), h: h * (1 + 2 * margin) };
  render();
}

function visibleView() {
  // state.view widened to the drawing's aspect ratio: what is actually on screen [mm]
  const svg = $("drawing");
  const v = { ...state.view };
  const W = svg.clientWidth;
  const H = svg.clientHeight;
  if (W > 0 && H > 0) {
    if (v.w / v.h < W / H) {
      const w = (v.h * W) / H;
      v.x0 -= (w - v.w) / 2;
      v.w = w;
    } else {
      const h = (v.w * H) / W;
      v.y0 -= (h - v.h) / 2;
      v.h = h;
    }
  }
  return v;
}

function pxPerMm() {
  return $("drawing").clientWidth / visibleView().w || 1;
}

function arrow(parent, from, delta, colour, headMm, attrs = {}) {
  // from, delta in mm (world, y up); the head is a filled triangle of length headMm
  const g = el("g", attrs, parent);
  const len = Math.hypot(delta[0], delta[1]);
  if (len === 0) return g;
  const ux = delta[0] / len;
  const uy = delta[1] / len;
  const head = Math.min(headMm, 0.45 * len);
  const tip = [from[0] + delta[0], from[1] + delta[1]];
  const base = [tip[0] - head * ux, tip[1] - head * uy];
  el("line", { x1: from[0], y1: from[1], x2: base[0], y2: base[1], stroke: colour }, g);
  const side = [-uy * head * 0.45, ux * head * 0.45];
  el("polygon", {
    points: `${tip[0]},${tip[1]} ${base[0] + side[0]},${base[1] + side[1]} ` +
            `${base[0] - side[0]},${base[1] - side[1]}`,
    fill: colour,
  }, g);
  return g;
}

function label(text, xMm, yMm, cls = "", colour = null) {
  const size = 11 / pxPerMm(); // 11 screen pixels whatever the zoom
  const t = el("text", { x: xMm + 0.4 * size, y: -yMm - 0.3 * size, "font-size": size,
                         "stroke-width": (3 * size) / 11, class: cls }, $("labels"));
  if (colour) t.setAttribute("fill", colour);
  t.textContent = text;
  return t;
}

function drawGrid() {
  const g = $("grid");
  clear(g);
  const v = visibleView();
  const spacing = v.w > 150 || v.h > 150 ? 20 : v.w > 60 || v.h > 60 ? 10 : 5;
  const x0 = Math.floor(v.x0 / spacing) * spacing;
  const y0 = Math.floor(v.y0 / spacing) * spacing;
  const px = 1 / pxPerMm(); // [mm] per screen pixel
  const top = v.y0 + v.h - 12 * px; // the row of x tick labels, along the top edge
  // tick labels keep clear of the axis titles in the top corners
  for (let x = x0; x <= v.x0 + v.w; x += spacing) {
    el("line", { x1: x, y1: v.y0, x2: x, y2: v.y0 + v.h,
                 class: x === 0 ? "grid-axis" : "grid-line" }, g);
    if (x % (2 * spacing) === 0 && x > v.x0 + 60 * px && x < v.x0 + v.w - 64 * px) {
      label(`${x}`, x, top);
    }
  }
  for (let y = y0; y <= v.y0 + v.h; y += spacing) {
    el("line", { x1: v.x0, y1: y, x2: v.x0 + v.w, y2: y,
                 class: y === 0 ? "grid-axis" : "grid-line" }, g);
    if (y % (2 * spacing) === 0 && y < top - 16 * px && y > v.y0 + 6 * px) {
      label(`${y}`, v.x0, y);
    }
  }
  label("y [mm]", v.x0, top, "axis-title");
  label("x [mm]", v.x0 + v.w - 50 * px, top, "axis-title");
}

function drawObstacles() {
  const g = $("obstacles");
  clear(g);
  (state.request.obstacles || []).forEach((o, i) => {
    if (Array.isArray(o.polyline_m)) {
      el("polyline", { class: "obstacle wall", "data-obstacle": i,
                       points: o.polyline_m.map((p) => `${p[0] * MM},${p[1] * MM}`).join(" ") },
         g);
    } else if (Array.isArray(o.center_m)) {
      el("circle", { class: "obstacle circle", "data-obstacle": i, cx: o.center_m[0] * MM,
                     cy: o.center_m[1] * MM, r: Math.max(o.radius_m || 0, 0) * MM }, g);
    }
  });
}

function drawDesired() {
  const g = $("desired");
  clear(g);
  const input = pathPoints(state.request);
  if (input && input.length) {
    // the path as given (vertices), under the desired chain the design was made for
    el("polyline", { class: "input-path",
                     points: input.map((p) => `${p[0] * MM},${p[1] * MM}`).join(" ") }, g);
    for (const p of input) el("circle", { class: "input-point", cx: p[0] * MM, cy: p[1] * MM,
                                           r: 2.2 / pxPerMm() }, g);
  }
  const desired = state.design ? state.design.desired.points_m : input;
  if (desired && desired.length > 1) {
    el("polyline", { class: "desired-path",
                     points: desired.map((p) => `${p[0] * MM},${p[1] * MM}`).join(" ") }, g);
    // the target is the path's end: the desired chain may run on past it to a whole segment
    const end = input && input.length > 1 ? input[input.length - 1] : desired[desired.length - 1];
    el("circle", { class: "target", cx: end[0] * MM, cy: end[1] * MM, r: 8 / pxPerMm() }, g);
  }
  el("rect", { class: "insertion", x: -3 / pxPerMm(), y: -3 / pxPerMm(), width: 6 / pxPerMm(),
               height: 6 / pxPerMm() }, g);
}

function tentacleRadiusM() {
  // the request's radius, else the service's default (DESIGN.md §1: r = 1 mm)
  const t = state.request && state.request.tentacle;
  return t && Number.isFinite(t.radius_m) && t.radius_m > 0 ? t.radius_m : 0.001;
}

function stepClass(step) {
  if (step < state.step) return "earlier";
  if (step > state.step) return "later";
  return "current";
}

function drawInsertion() {
  for (const id of ["body", "shapes", "fields", "magnets", "contacts", "baseline"]) clear($(id));
  const design = state.design;
  if (!design) return;
  const shapes = [...design.shapes].sort((a, b) => a.step - b.step);
  const n = shapes.length;
  const segment = segmentLengthMm(design);
  const head = 0.12 * segment;
  const showBaseline = $("show-baseline").checked && design.baseline;
  // one field scale for everything drawn: the strongest field is half a segment long
  const sources = [design.fields, ...(showBaseline ? [design.baseline.fields] : [])];
  const bMax = Math.max(0, ...sources.flat().map((f) => Math.hypot(...f.vector_t)));
  const scale = bMax > 0 ? (0.5 * segment) / bMax : 0; // [mm/T]

  shapes.forEach((shape, index) => {
    const colour = stepColour(index, n);
    const cls = stepClass(shape.step);
    const pts = shape.points_m.map((p) => [p[0] * MM, p[1] * MM]);
    el("polyline", { class: `shape ${cls}`, "data-step": shape.step, stroke: colour,
                     points: pts.map((p) => p.join(",")).join(" ") }, $("shapes"));
    if (cls === "current") {
      // the tentacle to scale (its diameter in world units), so a contact visibly touches
      el("polyline", { class: "body", "data-body-step": shape.step, stroke: colour,
                       "stroke-width": 2 * tentacleRadiusM() * MM,
                       points: pts.map((p) => p.join(",")).join(" ") }, $("body"));
      for (const p of pts) el("circle", { class: "joint", cx: p[0], cy: p[1],
                                          r: 2.5 / pxPerMm(), fill: colour }, $("shapes"));
    }
    const field = design.fields.find((f) => f.step === shape.step);
    if (field && scale > 0) {
      const tip = pts[pts.length - 1];
      const delta = [field.vector_t[0] * scale, field.vector_t[1] * scale];
      const g = arrow($("fields"), tip, delta, colour, head,
                      { class: `field ${cls}`, "data-field-step": shape.step });
      g.setAttribute("stroke", colour);
      if (cls === "current") {
        // beyond the arrowhead, on the side it points to, so the label neither sits on the
        // arrow nor on the tentacle's tip (a weak field's arrow is short)
        const len = Math.hypot(...delta);
        const px = 1 / pxPerMm();
        const u = len > 0 ? [delta[0] / len, delta[1] / len] : [1, 0];
        const at = [tip[0] + delta[0] + 8 * px * u[0], tip[1] + delta[1] + 8 * px * u[1]];
        const t = label(`${fmt(Math.hypot(...field.vector_t) * MT, 1)} mT`, at[0],
                        at[1] + (u[1] < -0.3 ? -11 : 2) * px, "field-label", colour);
        t.setAttribute("x", String(at[0]));
        t.setAttribute("text-anchor", u[0] < -0.3 ? "end" : u[0] > 0.3 ? "start" : "middle");
      }
    }
  });

  const current = shapes.find((s) => s.step === state.step);
  if (current && scale > 0) {
    // a non-uniform source (DESIGN.md §9): the in-plane field at every link centre
    (current.field_at_links_t || []).forEach((b, j) => {
      const [a, c] = [current.points_m[j], current.points_m[j + 1]];
      const centre = [((a[0] + c[0]) / 2) * MM, ((a[1] + c[1]) / 2) * MM];
      const g = arrow($("fields"), centre, [b[0] * scale * 0.6, b[1] * scale * 0.6], "#17becf",
                      0.6 * head, { class: "link-field", "data-link": j + 1 });
      g.setAttribute("stroke", "#17becf");
    });
  }
  if (current) {
    drawMagnets(current, design.magnetization, linksPerSegment(shapes), segment);
    for (const c of current.contacts || []) {
      const [a, b] = [current.points_m[c.link - 1], current.points_m[c.link]];
      const m = [((a[0] + b[0]) / 2) * MM, ((a[1] + b[1]) / 2) * MM];
      const r = 5 / pxPerMm();
      const g = el("g", { class: "contact", "data-obstacle": c.obstacle, "data-link": c.link },
                   $("contacts"));
      el("line", { x1: m[0] - r, y1: m[1] - r, x2: m[0] + r, y2: m[1] + r }, g);
      el("line", { x1: m[0] - r, y1: m[1] + r, x2: m[0] + r, y2: m[1] - r }, g);
    }
  }
  if (showBaseline) {
    for (const shape of design.baseline.shapes) {
      el("polyline", { class: `baseline-shape ${stepClass(shape.step)}`,
                       "data-baseline-step": shape.step,
                       points: shape.points_m.map((p) => `${p[0] * MM},${p[1] * MM}`)
                         .join(" ") }, $("baseline"));
    }
  }
}

function drawMagnets(shape, magnetization, L, segment) {
  // link position j (1-based from the insertion point) of a shape with N links holds
  // segment s = (N - j) / L + 1 (segment 1 = the tip); mu_s is in the body frame, so it
  // turns with the absolute angle theta_j = q_1 + ... + q_j of the segment's middle link
  const thetas = [];
  let total = 0;
  for (const q of shape.joint_angles_rad) thetas.push((total += q));
  const N = shape.points_m.length - 1;
  for (const m of [...magnetization].sort((a, b) => a.segment - b.segment)) {
    const distal = N - (m.segment - 1) * L;
    const proximal = distal - L + 1;
    if (proximal < 1) break; // not inserted yet
    const a = shape.points_m[proximal - 1];
    const b = shape.points_m[distal];
    const middle = Math.floor((proximal + distal) / 2);
    const [wx, wy] = rotate(m.vector_a_m2, thetas[middle - 1]);
    const norm = Math.hypot(wx, wy) || 1;
    const len = 0.35 * segment;
    const centre = [((a[0] + b[0]) / 2) * MM, ((a[1] + b[1]) / 2) * MM];
    const u = [(wx / norm) * len, (wy / norm) * len];
    const g = arrow($("magnets"), [centre[0] - u[0] / 2, centre[1] - u[1] / 2], u, "#d62728",
                    0.3 * len, { class: "magnet", "data-segment": m.segment });
    g.setAttribute("stroke", "#d62728");
    // its number (1 = tip), beside the body on the left of the insertion direction
    const d = [(a[0] - b[0]) * MM, (a[1] - b[1]) * MM];
    const dl = Math.hypot(d[0], d[1]) || 1;
    const off = tentacleRadiusM() * MM + 9 / pxPerMm();
    const t = label(String(m.segment), centre[0] + (d[1] / dl) * off,
                    centre[1] - (d[0] / dl) * off - 4 / pxPerMm(), "segment-label");
    t.setAttribute("x", String(centre[0] + (d[1] / dl) * off));
    t.setAttribute("text-anchor", "middle");
    t.dataset.segmentLabel = String(m.segment);
  }
}

// the actuator in the plane: coils and magnets projected onto z = 0 (they lie outside it)
function convexHull(points) {
  const p = [...points].sort((a, b) => a[0] - b[0] || a[1] - b[1]);
  const cross = (o, a, b) => (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]);
  const half = (list) => {
    const out = [];
    for (const q of list) {
      while (out.length >= 2 && cross(out[out.length - 2], out[out.length - 1], q) <= 0) out.pop();
      out.push(q);
    }
    out.pop();
    return out;
  };
  return [...half(p), ...half([...p].reverse())];
}

function rotateByQuaternion([w, x, y, z], v) {
  // v + 2 w (u x v) + 2 u x (u x v), u = (x, y, z)
  const u = [x, y, z];
  const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                           a[0] * b[1] - a[1] * b[0]];
  const t = cross(u, v).map((c) => 2 * c);
  const ut = cross(u, t);
  return v.map((c, i) => c + w * t[i] + ut[i]);
}

// the request's field source in full: a built-in one (DESIGN.md §9, {"kind": "builtin",
// "name"}) is looked up in GET /v1/actuators, once, and drawn when the answer is in
function actuatorSource() {
  const source = state.request.actuation && state.request.actuation.source;
  if (!source || source.kind !== "builtin") return source || null;
  if (state.actuators === null) {
    state.actuators = "loading";
    api("GET", "/v1/actuators").then((answer) => {
      state.actuators = answer.ok ? answer.data : [];
      render();
    });
  }
  if (!Array.isArray(state.actuators)) return null;
  const known = state.actuators.find((a) => a.name === source.name);
  return known ? known.source : null;
}

function drawActuator2d() {
  const g = $("actuator");
  clear(g);
  const source = actuatorSource();
  if (!source) return;
  const mm = (p) => `${p[0] * MM},${p[1] * MM}`;
  if (source.kind === "coils") {
    (source.coils || []).forEach((coil, c) => {
      if (Array.isArray(coil.center_m) && Array.isArray(coil.normal)) {
        const n = coil.normal.map((v) => v / Math.hypot(...coil.normal));
        const ref = Math.abs(n[0]) < 0.9 ? [1, 0, 0] : [0, 1, 0];
        const dot = ref.reduce((acc, v, i) => acc + v * n[i], 0);
        let u = ref.map((v, i) => v - dot * n[i]);
        u = u.map((v) => v / Math.hypot(...u));
        const w = [n[1] * u[2] - n[2] * u[1], n[2] * u[0] - n[0] * u[2], n[0] * u[1] - n[1] * u[0]];
        const ring = Array.from({ length: 49 }, (_, k) => {
          const a = (2 * Math.PI * k) / 48;
          return coil.center_m.map((v, i) => v + coil.radius_m * (Math.cos(a) * u[i]
                                                                  + Math.sin(a) * w[i]));
        });
        el("polyline", { class: "actuator coil", "data-coil": c, points: ring.map(mm).join(" ") },
           g);
      } else if (Array.isArray(coil.dipoles)) {
        for (const d of coil.dipoles) {
          el("circle", { class: "actuator coil", "data-coil": c, cx: d.position_m[0] * MM,
                         cy: d.position_m[1] * MM, r: 3 / pxPerMm() }, g);
        }
      }
    });
  } else if (source.kind === "permanent_magnets" && state.design) {
    const commands = [...(state.design.actuation_commands || [])].sort((a, b) => a.step - b.step);
    (source.magnets || []).forEach((magnet, i) => {
      const path = commands.filter((c) => c.magnets && c.magnets[i])
        .map((c) => c.magnets[i].position_m);
      if (path.length > 1) {
        el("polyline", { class: "actuator magnet-path", "data-magnet": i,
                         points: path.map(mm).join(" ") }, g);
      }
      const now = commands.find((c) => c.step === state.step);
      const pose = now && now.magnets && now.magnets[i];
      if (!pose) return;
      const d = magnet.shape === "cylinder"
        ? [magnet.dimensions_m[0], magnet.dimensions_m[0], magnet.dimensions_m[1]]
        : magnet.dimensions_m;
      const corners = [];
      for (const sx of [-0.5, 0.5]) for (const sy of [-0.5, 0.5]) for (const sz of [-0.5, 0.5]) {
        const r = rotateByQuaternion(pose.orientation, [sx * d[0], sy * d[1], sz * d[2]]);
        corners.push([(pose.position_m[0] + r[0]) * MM, (pose.position_m[1] + r[1]) * MM]);
      }
      el("polygon", { class: "actuator magnet-body", "data-magnet": i,
                      points: convexHull(corners).map((p) => p.join(",")).join(" ") }, g);
    });
  }
}

function drawDraft() {
  const g = $("draft");
  clear(g);
  const p = state.pointer;
  if (state.draftCircle) {
    const c = state.draftCircle;
    const r = p ? Math.hypot(p[0] - c[0], p[1] - c[1]) : 0;
    el("circle", { class: "draft", cx: c[0] * MM, cy: c[1] * MM, r: r * MM }, g);
  }
  if (state.draftWall) {
    const pts = [...state.draftWall, ...(p ? [p] : [])];
    el("polyline", { class: "draft", points: pts.map((q) => `${q[0] * MM},${q[1] * MM}`)
      .join(" ") }, g);
  }
}

function render() {
  const three = is3d();
  document.body.dataset.view = three ? "3d" : "2d";
  $("drawing").toggleAttribute("hidden", three); // an SVG element has no .hidden
  $("view3d").hidden = !three;
  $("legend").hidden = three;
  $("legend3d").hidden = !three;
  $("view3d-controls").hidden = !three;
  $("tools").disabled = three;
  if (three) {
    render3d();
    renderStepPanel();
    $("step-label").textContent = state.design ? `${state.step} of ${state.design.shapes.length}`
      : "–";
    return;
  }
  const v = visibleView();
  $("drawing").setAttribute("viewBox", `${v.x0} ${-(v.y0 + v.h)} ${v.w} ${v.h}`);
  clear($("labels"));
  drawGrid();
  drawObstacles();
  drawActuator2d();
  drawDesired();
  drawInsertion();
  drawDraft();
  renderStepPanel();
  $("step-label").textContent = state.design ? `${state.step} of ${state.design.shapes.length}`
    : "–";
}

// ------------------------------------------------------------------ the 3-D view
function load3d() {
  if (!state.view3dLoading) {
    state.view3dLoading = import("/viewer/viewer3d.js").then((module) => {
      try {
        state.view3d = new module.View3d($("view3d"));
      } catch (error) {
        // no WebGL: say so where the drawing would be; the numbers stay in the panel
        $("view3d").dataset.error = "no-webgl";
        const p = document.createElement("p");
        p.className = "problem";
        p.textContent = `The 3-D view needs WebGL, which this browser does not offer (${error}).` +
          " The numbers of the design are in the panel on the right.";
        $("view3d").appendChild(p);
      }
      render();
    });
  }
  return state.view3dLoading;
}

function render3d() {
  const view = state.view3d;
  if (!view) {
    load3d();
    return;
  }
  const design = state.design;
  const shapes = design ? design.shapes : [];
  view.show(state.request, design, state.step, {
    radiusMm: tentacleRadiusM() * MM,
    stepColour,
    linksPerSegment: shapes.length ? linksPerSegment(shapes) : 1,
    segmentLengthMm: shapes.length ? segmentLengthMm(design) : 14,
    showLinkFields: $("show-link-fields").checked,
    showBaseline: $("show-baseline").checked,
    source: actuatorSource(),
    showActuator: $("show-actuator").checked,
  });
  // fit once per problem and whenever the actuator is shown or hidden (it is far larger)
  const key = `${design ? design.id : "request"}|${$("show-actuator").checked}`;
  if (state.view3dKey !== key) {
    state.view3dKey = key;
    view.fit();
  }
  $("view3d").dataset.shownStep = design ? String(state.step) : "";
}

// ------------------------------------------------------------------ the numbers
// What a fabricator and a coil controller need, in the units people use: field in mT and
// its angle in degrees from the world +x axis (counter-clockwise, as the drawing's axes);
// magnetisation angle in degrees from the segment's distal axis (0 = towards the tip), its
// vector in the segment's body frame in mA m^2. Segment 1 is the tip.
function fieldNumbers(field) {
  const b = field.vector_t;
  return { bx: b[0] * MT, by: b[1] * MT, bz: b.length > 2 ? b[2] * MT : null,
           magnitude: Math.hypot(...b) * MT, angle: Math.atan2(b[1], b[0]) * DEG };
}

function segmentsOut(design, step) {
  // the segments pushed out by step k: k L links, segment s spans links (s-1)L+1..sL from
  // the tip
  const shapes = design.shapes;
  const shape = shapes.find((s) => s.step === step);
  if (!shape) return [];
  const links = shape.points_m.length - 1;
  const L = linksPerSegment(shapes);
  return [...design.magnetization].sort((a, b) => a.segment - b.segment)
    .filter((m) => m.segment * L <= links);
}

function cell(row, text, quantity = null, tag = "td") {
  const c = document.createElement(tag);
  c.textContent = text;
  if (quantity) c.dataset.q = quantity;
  row.appendChild(c);
  return c;
}

function table(caption, headings, cls) {
  const t = document.createElement("table");
  t.className = `numbers ${cls}`;
  const cap = document.createElement("caption");
  cap.textContent = caption;
  t.appendChild(cap);
  const head = t.createTHead().insertRow();
  for (const h of headings) cell(head, h, null, "th");
  t.createTBody();
  return t;
}

function renderStepPanel() {
  const box = $("step-panel");
  clear(box);
  const design = state.design;
  box.hidden = !design;
  if (!design) return;
  box.dataset.shownStep = String(state.step);
  const h = document.createElement("h3");
  h.textContent = `Step ${state.step} of ${design.shapes.length}`;
  box.appendChild(h);
  const field = design.fields.find((f) => f.step === state.step);
  const dl = document.createElement("dl");
  dl.className = "readout";
  const item = (term, value, quantity) => {
    const dt = document.createElement("dt");
    dt.textContent = term;
    const dd = document.createElement("dd");
    dd.textContent = value;
    if (quantity) dd.dataset.q = quantity;
    dl.append(dt, dd);
  };
  const three = designIs3d(design);
  if (field && three) {
    // in 3-D an angle from +x says little: the three components, world frame
    const f = fieldNumbers(field);
    item(design.actuation_commands ? "field |B| at the tip" : "field |B|",
         `${fmt(f.magnitude, 2)} mT`, "field_mt");
    item("Bx, By, Bz", `${fmt(f.bx, 2)}, ${fmt(f.by, 2)}, ${fmt(f.bz, 2)} mT`, "field_xyz_mt");
  } else if (field) {
    const f = fieldNumbers(field);
    item("field |B|", `${fmt(f.magnitude, 2)} mT`, "field_mt");
    item("field angle", `${fmt(f.angle, 1)}°`, "field_angle_deg");
    item("Bx, By", `${fmt(f.bx, 2)}, ${fmt(f.by, 2)} mT`, "field_xy_mt");
    if (f.bz !== null) item("Bz", `${fmt(f.bz, 2)} mT`, "field_z_mt");
  } else {
    item("field", "none given for this step", null);
  }
  const shape = design.shapes.find((s) => s.step === state.step);
  if (shape && Number.isFinite(shape.min_hessian_eigenvalue)) {
    item("stable", shape.stable ? "yes" : "no", "stable");
  }
  if (shape && shape.min_clearance_m !== null && shape.min_clearance_m !== undefined) {
    item("least clearance", `${fmt(shape.min_clearance_m * MM, 2)} mm`, "clearance_mm");
  }
  const command = (design.actuation_commands || []).find((c) => c.step === state.step);
  if (command && Array.isArray(command.currents_a)) {
    item("coil currents", `${command.currents_a.map((i) => fmt(i, 2)).join(", ")} A`,
         "currents_a");
  } else if (command && Array.isArray(command.magnets)) {
    command.magnets.forEach((m, i) => {
      item(`magnet ${i + 1} at`, `${m.position_m.map((v) => fmt(v * MM, 1)).join(", ")} mm`,
           `magnet_${i + 1}_mm`);
    });
  }
  box.appendChild(dl);
  const out = segmentsOut(design, state.step);
  const t = table(`Magnetisation of the ${out.length} segment${out.length === 1 ? "" : "s"} ` +
                  "out (1 = tip)", ["segment", "angle from distal axis [deg]"], "step-magnets");
  for (const m of out) {
    const row = t.tBodies[0].insertRow();
    row.dataset.segment = String(m.segment);
    cell(row, String(m.segment));
    cell(row, fmt(m.angle_rad * DEG, 1), "angle_deg");
  }
  box.appendChild(t);
  for (const row of document.querySelectorAll("#sheet tr[data-row-step]")) {
    row.classList.toggle("current", Number(row.dataset.rowStep) === state.step);
  }
}

function commandsTable(design) {
  // what to command per step (DESIGN.md §9): coil currents, or each magnet's centre
  const commands = [...(design.actuation_commands || [])].sort((a, b) => a.step - b.step);
  if (!commands.length) return null;
  let t;
  if (Array.isArray(commands[0].currents_a)) {
    const n = commands[0].currents_a.length;
    t = table("Coil currents per step [A] (positive: counter-clockwise about the normal)",
              ["step", ...Array.from({ length: n }, (_, c) => `I${c + 1}`)],
              "commands compact");
    for (const c of commands) {
      const row = t.tBodies[0].insertRow();
      row.dataset.commandStep = String(c.step);
      cell(row, String(c.step));
      // 0.1 A on screen (eight coils fit the panel); the JSON has them in full
      c.currents_a.forEach((i, k) => cell(row, fmt(i, 1), `current_${k + 1}_a`));
    }
  } else {
    t = table("Magnet centres per step [mm] (orientation in the design JSON)",
              ["step", "magnet", "x", "y", "z"], "commands compact");
    for (const c of commands) {
      (c.magnets || []).forEach((m, i) => {
        const row = t.tBodies[0].insertRow();
        row.dataset.commandStep = String(c.step);
        cell(row, String(c.step));
        cell(row, String(i + 1));
        m.position_m.forEach((v, k) => cell(row, fmt(v * MM, 1), `magnet_${"xyz"[k]}_mm`));
      });
    }
  }
  return t;
}

function renderSheet() {
  const box = $("sheet");
  clear(box);
  const design = state.design;
  box.hidden = !design;
  if (!design) return;
  const h = document.createElement("h3");
  h.textContent = "All segments and steps";
  box.appendChild(h);
  const three = designIs3d(design);
  const segs = table("Magnetisation per segment (1 = tip): angle from its distal axis, " +
                     `vector ${three ? "mx, my, mz" : "mx, my"} in its own frame [mA m²]`,
                     ["segment", "angle [deg]", "mx", "my", ...(three ? ["mz"] : [])],
                     three ? "segments compact" : "segments");
  for (const m of [...design.magnetization].sort((a, b) => a.segment - b.segment)) {
    const row = segs.tBodies[0].insertRow();
    row.dataset.segment = String(m.segment);
    cell(row, String(m.segment));
    cell(row, fmt(m.angle_rad * DEG, 1), "angle_deg");
    cell(row, fmt(m.vector_a_m2[0] * MAM2, 3), "mx_ma_m2");
    cell(row, fmt(m.vector_a_m2[1] * MAM2, 3), "my_ma_m2");
    if (three) cell(row, fmt(m.vector_a_m2[2] * MAM2, 3), "mz_ma_m2");
  }
  box.appendChild(segs);
  const steps = three
    ? table(`Field per step${design.actuation_commands ? " at the tip link" : ""}: ` +
            "Bx, By, Bz in mT, world frame", ["step", "|B| [mT]", "Bx", "By", "Bz"],
            "steps compact")
    : table("Field per step: angle from +x, counter-clockwise; Bx, By in mT",
            ["step", "|B| [mT]", "angle [deg]", "Bx", "By"], "steps");
  for (const field of [...design.fields].sort((a, b) => a.step - b.step)) {
    const f = fieldNumbers(field);
    const row = steps.tBodies[0].insertRow();
    row.dataset.rowStep = String(field.step);
    row.title = "show this step";
    row.addEventListener("click", () => {
      stopPlayback();
      showStep(field.step);
    });
    cell(row, String(field.step));
    cell(row, fmt(f.magnitude, 2), "field_mt");
    if (!three) cell(row, fmt(f.angle, 1), "field_angle_deg");
    cell(row, fmt(f.bx, 2), "bx_mt");
    cell(row, fmt(f.by, 2), "by_mt");
    if (three) cell(row, fmt(f.bz, 2), "bz_mt");
  }
  box.appendChild(steps);
  const commands = commandsTable(design);
  if (commands) box.appendChild(commands);
  const p = document.createElement("p");
  p.className = "export";
  p.append("Export this sheet: ");
  for (const [text, format] of [["CSV", "csv"], ["JSON", "json"]]) {
    const a = document.createElement("a");
    a.href = `/v1/designs/${encodeURIComponent(design.id)}/export?format=${format}`;
    a.textContent = text;
    p.append(a, " ");
  }
  box.appendChild(p);
}

// ------------------------------------------------------------------ results panel
const FLAGS = [
  ["admissible", "admissible"],
  ["follows_path", "follows the path"],
  ["stable", "stable"],
  ["snap_free", "no snap-through"],
  ["contact_free", "contact-free"],
  ["within_field_limit", "within the field limit"],
];

const TABLE_I = [
  ["tip RMS, x", "tip_rms_x_m"], ["full-shape RMS, x", "shape_rms_x_m"],
  ["final tip, x", "final_tip_x_m"], ["tip RMS, 2-D", "tip_rms_m"],
  ["full-shape RMS, 2-D", "shape_rms_m"], ["final tip, 2-D", "final_tip_m"],
];

function renderResults() {
  const box = $("assessment");
  clear(box);
  box.className = "";
  for (const id of ["metrics", "warnings", "links"]) clear($(id));
  renderSheet();
  renderStepPanel();
  const design = state.design;
  if (!design) {
    $("summary-line").textContent = "No design yet: draw or load a problem and run it.";
    return;
  }
  $("summary-line").textContent = `${design.status}: ${design.message}`;
  const a = design.assessment;
  if (a) {
    box.className = a.admissible ? "admissible" : "not-admissible";
    const p = document.createElement("p");
    p.className = "summary";
    p.textContent = a.summary;
    box.appendChild(p);
    const ul = document.createElement("ul");
    ul.className = "flags";
    for (const [key, text] of FLAGS) {
      if (a[key] === undefined) continue;
      const li = document.createElement("li");
      li.dataset.flag = key;
      li.className = a[key] ? "ok" : "bad";
      li.textContent = `${a[key] ? "✓" : "✗"} ${text}`;
      ul.appendChild(li);
    }
    const clearance = document.createElement("li");
    clearance.dataset.flag = "min_clearance_m";
    clearance.textContent = a.min_clearance_m === null ? "no obstacles"
      : `least clearance ${fmt(a.min_clearance_m * MM, 2)} mm`;
    ul.appendChild(clearance);
    box.appendChild(ul);
  } else {
    box.textContent = "This design has no assessment (stored by an older service).";
  }

  const table = $("metrics");
  const base = design.baseline ? design.baseline.metrics : null;
  const head = table.insertRow();
  for (const text of ["error vs desired [mm]", "design", ...(base ? ["tip-driven"] : [])]) {
    const th = document.createElement("th");
    th.textContent = text;
    head.appendChild(th);
  }
  for (const [text, key] of TABLE_I) {
    const three = designIs3d(design);
    if (three && key.endsWith("_x_m")) continue; // x-only errors are null in 3-D (§8)
    const row = table.insertRow();
    row.insertCell().textContent = three ? text.replace("2-D", "3-D") : text;
    row.insertCell().textContent = fmt(design.metrics[key] === null ? null
      : design.metrics[key] * MM);
    if (base) row.insertCell().textContent = fmt(base[key] === null ? null : base[key] * MM);
  }
  for (const w of design.warnings || []) {
    const li = document.createElement("li");
    li.textContent = w;
    $("warnings").appendChild(li);
  }
  const links = $("links");
  const add = (text, href) => {
    const link = document.createElement("a");
    link.href = href;
    link.textContent = text;
    links.append(link, " ");
  };
  add("design JSON", `/v1/designs/${design.id}`);
  add("with history", `/v1/designs/${design.id}?include=history`);
  add("request", `/v1/designs/${design.id}/request`);
  add("link to this view", `/viewer?design=${design.id}`);
}

// ------------------------------------------------------------------ playback
function showStep(step) {
  if (!state.design) return;
  state.step = Math.min(Math.max(step, 1), state.design.shapes.length);
  $("step").value = String(state.step);
  render();
}

function stopPlayback() {
  if (state.timer !== null) clearInterval(state.timer);
  state.timer = null;
  $("play").textContent = "Play";
}

function togglePlayback() {
  if (state.timer !== null) {
    stopPlayback();
    return;
  }
  const n = state.design.shapes.length;
  showStep(state.step >= n ? 1 : state.step + 1);
  $("play").textContent = "Pause";
  state.timer = setInterval(() => {
    if (state.step >= n) stopPlayback();
    else showStep(state.step + 1);
  }, STEP_MS);
}

// ------------------------------------------------------------------ editing by pointer
function worldPoint(event) {
  const svg = $("drawing");
  const point = svg.createSVGPoint();
  point.x = event.clientX;
  point.y = event.clientY;
  const p = point.matrixTransform($("world").getScreenCTM().inverse());
  return [round5(p.x / MM), round5(p.y / MM)];
}

function tool() {
  return document.querySelector('input[name="tool"]:checked').value;
}

function onClick(event) {
  const p = worldPoint(event);
  hideProblem();
  if (tool() === "path") {
    let points = pathPoints(state.request);
    if (!points) {
      state.request.path = { points_m: [[0, 0]] };
      points = state.request.path.points_m;
    }
    points.push(p);
    edited("path");
  } else if (tool() === "circle") {
    if (!state.draftCircle) {
      state.draftCircle = p;
      setStatus("circle: now click on its edge (Esc cancels)");
      render();
    } else {
      const c = state.draftCircle;
      const r = round5(Math.hypot(p[0] - c[0], p[1] - c[1]));
      state.draftCircle = null;
      setStatus("");
      if (r > 0) {
        state.request.obstacles.push({ center_m: c, radius_m: r });
        edited("obstacle");
      } else {
        render();
      }
    }
  } else {
    state.draftWall = state.draftWall || [];
    const last = state.draftWall[state.draftWall.length - 1];
    if (!last || last[0] !== p[0] || last[1] !== p[1]) state.draftWall.push(p);
    setStatus("wall: click more points; Enter or double-click ends it, Esc cancels");
    render();
  }
}

function finishWall() {
  const wall = state.draftWall;
  state.draftWall = null;
  setStatus("");
  if (wall && wall.length >= 2) {
    state.request.obstacles.push({ polyline_m: wall });
    edited("obstacle");
  } else {
    render();
  }
}

function cancelDrafts() {
  state.draftCircle = null;
  state.draftWall = null;
  setStatus("");
  render();
}

function undo() {
  if (state.draftCircle || state.draftWall) {
    cancelDrafts();
    return;
  }
  // the last edit, or for a loaded request the last obstacle, then the last path point
  const kind = state.edits.pop() || (state.request.obstacles.length ? "obstacle" : "path");
  const points = pathPoints(state.request);
  if (kind === "obstacle") state.request.obstacles.pop();
  else if (points && points.length > 1) points.pop();
  changed();
}

// ------------------------------------------------------------------ loading
async function loadScenarios() {
  const answer = await api("GET", "/v1/scenarios");
  if (!answer.ok) return;
  const select = $("scenario");
  for (const s of answer.data) {
    const option = document.createElement("option");
    option.value = s.name;
    option.textContent = `${s.name}: ${s.title || s.description || ""}`;
    select.appendChild(option);
  }
}

async function loadScenario(name) {
  hideProblem();
  const answer = await api("GET", `/v1/scenarios/${encodeURIComponent(name)}`);
  if (!answer.ok) {
    showProblem(answer.data, answer.status);
    return;
  }
  setRequest(answer.data);
  $("scenario").value = name;
  setStatus(`scenario ${name} loaded: Run design to solve it`);
  fitView();
}

async function loadDesign(id) {
  hideProblem();
  setStatus(`loading design ${id}…`);
  const path = `/v1/designs/${encodeURIComponent(id)}`;
  const [design, request] = await Promise.all([api("GET", path), api("GET", `${path}/request`)]);
  if (!design.ok) {
    setStatus("");
    showDesignProblem(id, design.data, design.status);
    return;
  }
  // the stored request carries the obstacles (the response does not)
  setRequest(request.ok ? request.data : { path: { points_m: [] }, obstacles: [] });
  setDesign(design.data);
  setStatus(`design ${id}`);
  fitView();
}

async function runDesign() {
  hideProblem();
  const request = readRequest();
  if (!request) return;
  setRequest(request);
  render();
  const button = $("run");
  button.disabled = true;
  const started = performance.now();
  const tick = setInterval(() => {
    setStatus(`designing… ${((performance.now() - started) / 1000).toFixed(0)} s`);
  }, 500);
  setStatus("designing…");
  const answer = await api("POST", "/v1/designs", request);
  clearInterval(tick);
  button.disabled = false;
  if (!answer.ok) {
    setStatus("");
    showProblem(answer.data, answer.status);
    return;
  }
  setDesign(answer.data);
  history.replaceState(null, "", `/viewer?design=${answer.data.id}`);
  const seconds = ((performance.now() - started) / 1000).toFixed(1);
  setStatus(`design ${answer.data.id} (${answer.status === 201 ? "solved" : "stored"}, ` +
            `${seconds} s)`);
  fitView();
}

// ------------------------------------------------------------------ wiring
function wire() {
  const svg = $("drawing");
  svg.addEventListener("click", onClick);
  svg.addEventListener("dblclick", (event) => {
    event.preventDefault();
    if (state.draftWall) finishWall();
  });
  svg.addEventListener("mousemove", (event) => {
    state.pointer = worldPoint(event);
    $("cursor").textContent = `x ${fmt(state.pointer[0] * MM, 1)} mm, ` +
      `y ${fmt(state.pointer[1] * MM, 1)} mm`;
    if (state.draftCircle || state.draftWall) drawDraft();
  });
  document.addEventListener("keydown", (event) => {
    if (event.target instanceof HTMLTextAreaElement) return;
    if (event.key === "Enter" && state.draftWall) finishWall();
    else if (event.key === "Escape") cancelDrafts();
    else if (event.key === "ArrowLeft") showStep(state.step - 1);
    else if (event.key === "ArrowRight") showStep(state.step + 1);
  });
  $("undo").addEventListener("click", undo);
  $("clear-path").addEventListener("click", () => {
    state.request.path = { points_m: [[0, 0]] };
    state.edits = state.edits.filter((kind) => kind !== "path");
    changed();
  });
  $("clear-obstacles").addEventListener("click", () => {
    state.request.obstacles = [];
    state.edits = state.edits.filter((kind) => kind !== "obstacle");
    changed();
  });
  $("fit").addEventListener("click", fitView);
  $("apply-points").addEventListener("click", () => {
    hideProblem();
    try {
      state.request.path = { points_m: parsePoints($("points").value) };
    } catch (error) {
      showProblem({ title: "Those are not path points", detail: String(error.message) });
      return;
    }
    edited("path");
    fitView();
  });
  $("apply-request").addEventListener("click", () => {
    hideProblem();
    const request = readRequest();
    if (!request) return;
    setRequest(request);
    fitView();
  });
  $("run").addEventListener("click", runDesign);
  $("scenario").addEventListener("change", (event) => {
    if (event.target.value) loadScenario(event.target.value);
  });
  $("step").addEventListener("input", (event) => {
    stopPlayback();
    showStep(Number(event.target.value));
  });
  $("play").addEventListener("click", togglePlayback);
  $("show-baseline").addEventListener("change", render);
  $("show-link-fields").addEventListener("change", render);
  $("show-actuator").addEventListener("change", render);
  for (const button of document.querySelectorAll("#view3d-controls button[data-view]")) {
    button.addEventListener("click", () => {
      if (state.view3d) state.view3d.setView(button.dataset.view);
    });
  }
  window.addEventListener("resize", render);
}

async function main() {
  wire();
  writeRequest();
  render();
  const params = new URLSearchParams(window.location.search);
  await loadScenarios();
  if (params.get("design")) await loadDesign(params.get("design"));
  else if (params.get("scenario")) await loadScenario(params.get("scenario"));
  else fitView();
  if (is3d()) await load3d();
  document.body.dataset.ready = "true"; // for tools: the page has done its first load
  window.viewer3d = {
    // for tests and tools: what the 3-D view has drawn (see viewer3d.js)
    summary: () => (state.view3d ? state.view3d.summary() : null),
    project: (name) => (state.view3d ? state.view3d.project(name) : null),
    inkedPixels: () => (state.view3d ? state.view3d.inkedPixels() : null),
    setView: (name) => state.view3d && state.view3d.setView(name),
  };
}

main();
