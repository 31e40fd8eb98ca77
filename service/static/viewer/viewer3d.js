// The 3-D view of the design viewer (DESIGN.md §8-§9), loaded by viewer.js only for a 3-D
// request or design, so the planar page loads nothing more than before.
//
// WebGL through three.js, vendored as one minified module (three.module.min.js, r160, MIT:
// three-LICENSE.txt) and served by this service: nothing comes from a CDN. The camera is
// orbited by this file's own few lines (drag: rotate, shift- or right-drag: pan, wheel: zoom),
// not three.js's add-on controls, so one vendored file is all there is.
//
// Units: the wire is SI; the scene is in millimetres, world axes as on the wire (y up, the
// insertion direction -y by default). Hooks for tests and tools: window.viewer3d.summary()
// lists every drawn object by name (obstacle-i, shape-k, body-k, field-k, magnet-s,
// link-field-j, contact-i, coil-c, magnet-body-i, magnet-path-i) with its kind, whether it
// is visible and its vertices [mm]; window.viewer3d.project(name) gives those vertices in
// normalised device coordinates (on screen when both lie in [-1, 1]).

import * as THREE from "/viewer/three.module.min.js";

const MM = 1000; // [mm/m], display only
const MAGNET_COLOUR = 0xd62728;
const OBSTACLE_COLOUR = 0x8c8c8c;
const LUMEN_COLOUR = 0x9ecae1;
const COIL_COLOUR = 0xb8860b;

const VIEWS = {
  // [azimuth, elevation] of the camera about the target [rad]
  perspective: [Math.PI / 4, Math.PI / 7],
  front: [0, 0], // looking along -z: the x-y plane, as the planar viewer shows it
  side: [Math.PI / 2, 0], // looking along -x: z-y
  top: [0, Math.PI / 2 - 1e-3], // looking down -y onto x-z
};

function vec(p) {
  return new THREE.Vector3(p[0] * MM, p[1] * MM, p[2] * MM);
}

function quaternion(q) {
  // the wire's [w, x, y, z], body to world
  return new THREE.Quaternion(q[1], q[2], q[3], q[0]).normalize();
}

function disposeAll(group) {
  group.traverse((o) => {
    if (o.geometry) o.geometry.dispose();
    if (o.material) o.material.dispose();
  });
  group.clear();
}

// a tube of per-point radius along a polyline, its rings in parallel-transported frames
function tubeGeometry(points, radii, radial = 16) {
  const n = points.length;
  const tangents = points.map((p, i) => {
    const a = points[Math.max(i - 1, 0)];
    const b = points[Math.min(i + 1, n - 1)];
    const t = new THREE.Vector3().subVectors(b, a);
    return t.lengthSq() > 0 ? t.normalize() : new THREE.Vector3(0, -1, 0);
  });
  const t0 = tangents[0];
  let normal = Math.abs(t0.x) < 0.9 ? new THREE.Vector3(1, 0, 0) : new THREE.Vector3(0, 1, 0);
  normal = normal.sub(t0.clone().multiplyScalar(normal.dot(t0))).normalize();
  const positions = [];
  for (let i = 0; i < n; i += 1) {
    if (i > 0) {
      // transport the normal by the rotation taking the last tangent to this one
      const q = new THREE.Quaternion().setFromUnitVectors(tangents[i - 1], tangents[i]);
      normal.applyQuaternion(q).normalize();
    }
    const binormal = new THREE.Vector3().crossVectors(tangents[i], normal);
    for (let k = 0; k < radial; k += 1) {
      const a = (2 * Math.PI * k) / radial;
      const r = radii[i];
      positions.push(points[i].x + r * (Math.cos(a) * normal.x + Math.sin(a) * binormal.x),
                     points[i].y + r * (Math.cos(a) * normal.y + Math.sin(a) * binormal.y),
                     points[i].z + r * (Math.cos(a) * normal.z + Math.sin(a) * binormal.z));
    }
  }
  const index = [];
  for (let i = 0; i + 1 < n; i += 1) {
    for (let k = 0; k < radial; k += 1) {
      const a = i * radial + k;
      const b = i * radial + ((k + 1) % radial);
      const c = (i + 1) * radial + k;
      const d = (i + 1) * radial + ((k + 1) % radial);
      index.push(a, c, b, b, c, d);
    }
  }
  const g = new THREE.BufferGeometry();
  g.setAttribute("position", new THREE.Float32BufferAttribute(positions, 3));
  g.setIndex(index);
  g.computeVertexNormals();
  return g;
}

function lineObject(points, colour, { dashed = false, width = 1, opacity = 1 } = {}) {
  const g = new THREE.BufferGeometry().setFromPoints(points);
  const material = dashed
    ? new THREE.LineDashedMaterial({ color: colour, dashSize: 1.2, gapSize: 0.8,
                                     transparent: opacity < 1, opacity })
    : new THREE.LineBasicMaterial({ color: colour, linewidth: width, transparent: opacity < 1,
                                    opacity });
  const line = new THREE.Line(g, material);
  if (dashed) line.computeLineDistances();
  return line;
}

function solid(colour, { opacity = 1, side = THREE.FrontSide } = {}) {
  return new THREE.MeshStandardMaterial({ color: colour, roughness: 0.6, metalness: 0.05,
                                          transparent: opacity < 1, opacity, side,
                                          depthWrite: opacity >= 1 });
}

function arrowObject(from, direction, length, colour, headFraction = 0.3) {
  const dir = direction.clone().normalize();
  const head = headFraction * length;
  return new THREE.ArrowHelper(dir, from, length, colour, head, 0.45 * head);
}

// a text label as a sprite that always faces the camera, drawn on a 2-D canvas
function textSprite(text, colour = "#1d232a", heightMm = 2.5) {
  const canvas = document.createElement("canvas");
  const ctx = canvas.getContext("2d");
  const px = 48;
  ctx.font = `600 ${px}px system-ui, sans-serif`;
  canvas.width = Math.ceil(ctx.measureText(text).width) + 16;
  canvas.height = px + 16;
  ctx.font = `600 ${px}px system-ui, sans-serif`;
  ctx.fillStyle = colour;
  ctx.textBaseline = "middle";
  ctx.fillText(text, 8, canvas.height / 2);
  const texture = new THREE.CanvasTexture(canvas);
  texture.colorSpace = THREE.SRGBColorSpace;
  const sprite = new THREE.Sprite(new THREE.SpriteMaterial({ map: texture, depthTest: false,
                                                             transparent: true }));
  sprite.scale.set((heightMm * canvas.width) / canvas.height, heightMm, 1);
  sprite.renderOrder = 10;
  return sprite;
}

function named(object, name, kind, extra = {}) {
  object.name = name;
  object.userData = { kind, ...extra };
  return object;
}

// ------------------------------------------------------------------------- the view
export class View3d {
  constructor(container) {
    this.container = container;
    this.renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
    this.renderer.setClearColor(0xffffff, 1);
    this.canvas = this.renderer.domElement;
    this.canvas.id = "canvas3d";
    this.canvas.setAttribute("aria-label", "3-D insertion view");
    container.appendChild(this.canvas);
    this.scene = new THREE.Scene();
    this.camera = new THREE.PerspectiveCamera(35, 1, 0.1, 5000);
    this.scene.add(new THREE.AmbientLight(0xffffff, 0.55));
    this.light = new THREE.DirectionalLight(0xffffff, 1.6);
    this.camera.add(this.light); // a head light: whatever side is seen is lit
    this.light.position.set(0.3, 0.6, 1);
    this.scene.add(this.camera);
    this.groups = {};
    for (const name of ["helpers", "obstacles", "desired", "shapes", "body", "fields",
                        "magnets", "contacts", "baseline", "actuator"]) {
      this.groups[name] = named(new THREE.Group(), name, "group");
      this.scene.add(this.groups[name]);
    }
    this.orbit = { target: new THREE.Vector3(0, -25, 0), azimuth: VIEWS.perspective[0],
                   elevation: VIEWS.perspective[1], distance: 150 };
    this.radiusMm = 20; // of the content, for fitting
    this.pending = false;
    this.wirePointer();
    this.resize();
    window.addEventListener("resize", () => this.resize());
  }

  // ------------------------------------------------------------------- camera
  wirePointer() {
    const c = this.canvas;
    let drag = null;
    c.addEventListener("contextmenu", (e) => e.preventDefault());
    c.addEventListener("pointerdown", (e) => {
      drag = { x: e.clientX, y: e.clientY, pan: e.shiftKey || e.button === 2 };
      c.setPointerCapture(e.pointerId);
    });
    c.addEventListener("pointerup", (e) => {
      drag = null;
      c.releasePointerCapture(e.pointerId);
    });
    c.addEventListener("pointermove", (e) => {
      if (!drag) return;
      const dx = e.clientX - drag.x;
      const dy = e.clientY - drag.y;
      drag.x = e.clientX;
      drag.y = e.clientY;
      if (drag.pan) this.pan(dx, dy);
      else this.rotate(-dx * 0.008, dy * 0.008);
    });
    c.addEventListener("wheel", (e) => {
      e.preventDefault();
      this.zoom(Math.exp(e.deltaY * 0.0015));
    }, { passive: false });
  }

  rotate(dAzimuth, dElevation) {
    const o = this.orbit;
    o.azimuth += dAzimuth;
    o.elevation = Math.max(-Math.PI / 2 + 1e-3, Math.min(Math.PI / 2 - 1e-3,
                                                          o.elevation + dElevation));
    this.requestRender();
  }

  zoom(factor) {
    this.orbit.distance = Math.max(1, Math.min(5000, this.orbit.distance * factor));
    this.requestRender();
  }

  pan(dx, dy) {
    const o = this.orbit;
    const perPixel = (2 * o.distance * Math.tan((this.camera.fov * Math.PI) / 360))
      / Math.max(this.canvas.clientHeight, 1);
    const right = new THREE.Vector3().setFromMatrixColumn(this.camera.matrix, 0);
    const up = new THREE.Vector3().setFromMatrixColumn(this.camera.matrix, 1);
    o.target.addScaledVector(right, -dx * perPixel).addScaledVector(up, dy * perPixel);
    this.requestRender();
  }

  setView(name) {
    const [azimuth, elevation] = VIEWS[name] || VIEWS.perspective;
    this.orbit.azimuth = azimuth;
    this.orbit.elevation = elevation;
    this.fit();
  }

  fit() {
    // the bounding sphere of what is drawn (the actuator only when asked for), whole in view
    const box = new THREE.Box3();
    for (const name of ["obstacles", "desired", "shapes", "body", "fields", "magnets"]) {
      box.expandByObject(this.groups[name]);
    }
    if (this.includeActuator) box.expandByObject(this.groups.actuator);
    if (box.isEmpty()) box.setFromCenterAndSize(new THREE.Vector3(0, -25, 0),
                                                new THREE.Vector3(40, 50, 40));
    const sphere = box.getBoundingSphere(new THREE.Sphere());
    this.orbit.target.copy(sphere.center);
    this.radiusMm = Math.max(sphere.radius, 5);
    const fov = (this.camera.fov * Math.PI) / 180;
    const aspect = this.camera.aspect || 1;
    const half = Math.min(fov / 2, Math.atan(Math.tan(fov / 2) * aspect));
    this.orbit.distance = (1.08 * this.radiusMm) / Math.sin(half);
    this.requestRender();
  }

  placeCamera() {
    const o = this.orbit;
    const ce = Math.cos(o.elevation);
    const offset = new THREE.Vector3(ce * Math.sin(o.azimuth), Math.sin(o.elevation),
                                     ce * Math.cos(o.azimuth)).multiplyScalar(o.distance);
    this.camera.position.copy(o.target).add(offset);
    this.camera.up.set(0, 1, 0);
    if (Math.abs(o.elevation) > Math.PI / 2 - 0.01) this.camera.up.set(0, 0, -1);
    this.camera.lookAt(o.target);
    this.camera.near = Math.max(0.05, o.distance - 4 * this.radiusMm - 500);
    this.camera.far = o.distance + 4 * this.radiusMm + 1000;
    this.camera.updateProjectionMatrix();
    this.camera.updateMatrixWorld();
  }

  resize() {
    const w = Math.max(this.container.clientWidth, 1);
    const h = Math.max(this.container.clientHeight, 1);
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.requestRender();
  }

  requestRender() {
    if (this.pending) return;
    this.pending = true;
    requestAnimationFrame(() => {
      this.pending = false;
      this.renderNow();
    });
  }

  renderNow() {
    this.placeCamera();
    this.renderer.render(this.scene, this.camera);
  }

  // ------------------------------------------------------------------- content
  // request: the design request (obstacles, path, tentacle, actuation.source); design: the
  // response or null; step: the shown step; options: {stepColour(i, n), showLinkFields,
  // showActuator}
  show(request, design, step, options) {
    // the obstacles are rebuilt only when they change: a segmented anatomy has thousands
    // of triangles, and stepping through the insertion must not rebuild it at every step
    const obstacles = request.obstacles || [];
    const rebuild = this.obstacleSource !== obstacles
      || this.obstacleCount !== obstacles.length;
    for (const [name, g] of Object.entries(this.groups)) {
      if (rebuild || (name !== "obstacles" && name !== "helpers")) disposeAll(g);
    }
    this.resize(); // the container may have been hidden when the view was made
    const radius = options.radiusMm;
    this.tentacleRadius = radius;
    if (rebuild) {
      this.drawHelpers(request, design);
      this.drawObstacles(obstacles);
      this.obstacleSource = obstacles;
      this.obstacleCount = obstacles.length;
    }
    this.drawDesired(request, design);
    if (design) this.drawInsertion(design, step, radius, options);
    if (design && design.baseline && options.showBaseline) this.drawBaseline(design, step);
    this.drawActuator(options.source, design, step);
    this.includeActuator = Boolean(options.showActuator);
    this.groups.actuator.visible = this.includeActuator;
    this.requestRender();
  }

  drawHelpers(request, design) {
    const g = this.groups.helpers;
    const axes = new THREE.AxesHelper(8);
    g.add(named(axes, "axes", "axes"));
    for (const [text, p, colour] of [["x", [9.5, 0, 0], "#d62728"], ["y", [0, 9.5, 0], "#2ca02c"],
                                     ["z", [0, 0, 9.5], "#1f77b4"]]) {
      const s = textSprite(text, colour, 2.4);
      s.position.set(...p);
      g.add(named(s, `axis-label-${text}`, "label"));
    }
    const insertion = new THREE.Mesh(new THREE.BoxGeometry(1.6, 1.6, 1.6), solid(0x333333));
    g.add(named(insertion, "insertion", "insertion"));
  }

  drawObstacles(obstacles) {
    const g = this.groups.obstacles;
    obstacles.forEach((o, i) => {
      let object = null;
      if (o.lumen && Array.isArray(o.lumen.centerline_m)) {
        const line = o.lumen.centerline_m.map(vec);
        const r = o.lumen.radius_m;
        const radii = line.map((_, k) => (Array.isArray(r) ? r[k] : r) * MM);
        object = new THREE.Group();
        object.add(new THREE.Mesh(tubeGeometry(line, radii, 32),
                                  solid(LUMEN_COLOUR, { opacity: 0.22, side: THREE.DoubleSide })));
        object.add(lineObject(line, 0x3182bd, { dashed: true, opacity: 0.8 }));
        named(object, `obstacle-${i}`, "lumen");
      } else if (o.mesh && Array.isArray(o.mesh.vertices_m)) {
        const geometry = new THREE.BufferGeometry();
        geometry.setAttribute("position", new THREE.Float32BufferAttribute(
          o.mesh.vertices_m.flatMap((p) => [p[0] * MM, p[1] * MM, p[2] * MM]), 3));
        geometry.setIndex(o.mesh.triangles.flat());
        geometry.computeVertexNormals();
        object = new THREE.Group();
        object.add(new THREE.Mesh(geometry, solid(0xc49c94, { opacity: 0.55,
                                                              side: THREE.DoubleSide })));
        if (o.mesh.triangles.length <= 20000) {
          // its creases (a dense, smooth anatomy has few): the shape reads better with them
          object.add(new THREE.LineSegments(new THREE.EdgesGeometry(geometry, 20),
                                            new THREE.LineBasicMaterial({ color: 0x8c564b })));
        }
        named(object, `obstacle-${i}`, "mesh", { triangles: o.mesh.triangles.length });
      } else if (Array.isArray(o.polyline_m)) {
        const line = o.polyline_m.map(vec);
        if (o.radius_m) {
          const r = o.radius_m * MM;
          object = new THREE.Group();
          object.add(new THREE.Mesh(tubeGeometry(line, line.map(() => r), 20),
                                    solid(OBSTACLE_COLOUR)));
          for (const p of [line[0], line[line.length - 1]]) {
            const cap = new THREE.Mesh(new THREE.SphereGeometry(r, 20, 12),
                                       solid(OBSTACLE_COLOUR));
            cap.position.copy(p);
            object.add(cap);
          }
          named(object, `obstacle-${i}`, "tube");
        } else {
          // a planar wall sent with 3-D points: a line
          object = named(lineObject(line, 0x4d4d4d), `obstacle-${i}`, "wall");
        }
      } else if (Array.isArray(o.center_m)) {
        const c = o.center_m.length === 3 ? o.center_m : [...o.center_m, 0];
        object = new THREE.Mesh(new THREE.SphereGeometry(Math.max(o.radius_m, 0) * MM, 32, 20),
                                solid(OBSTACLE_COLOUR, { opacity: 0.85 }));
        object.position.copy(vec(c));
        named(object, `obstacle-${i}`, "sphere");
      }
      if (object) g.add(object);
    });
  }

  drawDesired(request, design) {
    const g = this.groups.desired;
    const input = request.path && Array.isArray(request.path.points_m)
      ? request.path.points_m.filter((p) => p.length === 3) : [];
    for (const p of input) {
      const dot = new THREE.Mesh(new THREE.SphereGeometry(0.45, 10, 8), solid(0x888888));
      dot.position.copy(vec(p));
      g.add(named(dot, "input-point", "input-point"));
    }
    const desired = design ? design.desired.points_m : input;
    if (desired.length > 1) {
      g.add(named(lineObject(desired.map(vec), 0x000000, { dashed: true }), "desired",
                  "desired"));
      const end = vec(input.length > 1 ? input[input.length - 1] : desired[desired.length - 1]);
      const target = new THREE.Mesh(new THREE.TorusGeometry(1.6, 0.25, 8, 32),
                                    solid(0x2ca02c));
      target.position.copy(end);
      g.add(named(target, "target", "target"));
    }
  }

  drawInsertion(design, step, radius, options) {
    const shapes = [...design.shapes].sort((a, b) => a.step - b.step);
    const n = shapes.length;
    const L = options.linksPerSegment;
    const segmentMm = options.segmentLengthMm;
    const bMax = Math.max(0, ...design.fields.map((f) => Math.hypot(...f.vector_t)),
                          ...shapes.flatMap((s) => (s.field_at_links_t || [])
                            .map((b) => Math.hypot(...b))));
    const scale = bMax > 0 ? (0.6 * segmentMm) / bMax : 0; // [mm/T]
    shapes.forEach((shape, index) => {
      const colour = new THREE.Color(options.stepColour(index, n));
      const pts = shape.points_m.map(vec);
      const phase = shape.step < step ? "earlier" : shape.step > step ? "later" : "current";
      const line = lineObject(pts, colour, { opacity: phase === "earlier" ? 0.55 : 1 });
      line.visible = phase !== "later";
      this.groups.shapes.add(named(line, `shape-${shape.step}`, "shape",
                                   { step: shape.step, phase }));
      const field = design.fields.find((f) => f.step === shape.step);
      if (field && scale > 0 && phase !== "later") {
        const b = new THREE.Vector3(...field.vector_t);
        const arrow = arrowObject(pts[pts.length - 1], b, b.length() * scale, colour, 0.25);
        this.groups.fields.add(named(arrow, `field-${shape.step}`, "field",
                                     { step: shape.step, phase, vector_t: field.vector_t }));
      }
      if (phase !== "current") return;
      const body = new THREE.Mesh(tubeGeometry(pts, pts.map(() => radius), 20),
                                  solid(colour, { opacity: 0.6 }));
      this.groups.body.add(named(body, `body-${shape.step}`, "body", { step: shape.step }));
      for (const p of [pts[0], pts[pts.length - 1]]) {
        const cap = new THREE.Mesh(new THREE.SphereGeometry(radius, 16, 10),
                                   solid(colour, { opacity: 0.6 }));
        cap.position.copy(p);
        this.groups.body.add(cap);
      }
      this.drawMagnets(shape, design.magnetization, L, segmentMm);
      (shape.field_at_links_t || []).forEach((bj, j) => {
        if (!options.showLinkFields || scale === 0) return;
        const centre = pts[j].clone().add(pts[j + 1]).multiplyScalar(0.5);
        const b = new THREE.Vector3(...bj);
        const arrow = arrowObject(centre, b, b.length() * scale * 0.6, 0x17becf, 0.3);
        this.groups.fields.add(named(arrow, `link-field-${j + 1}`, "link-field",
                                     { link: j + 1, vector_t: bj }));
      });
      (shape.contacts || []).forEach((c, i) => {
        const centre = pts[c.link - 1].clone().add(pts[c.link]).multiplyScalar(0.5);
        const mark = new THREE.Mesh(new THREE.SphereGeometry(1.25 * radius, 16, 10),
                                    new THREE.MeshBasicMaterial({ color: 0xff0000,
                                                                  wireframe: true }));
        mark.position.copy(centre);
        this.groups.contacts.add(named(mark, `contact-${i}`, "contact",
                                       { link: c.link, obstacle: c.obstacle }));
      });
    });
  }

  drawBaseline(design, step) {
    // the tip-driven catheter's shapes, grey, up to the shown step
    for (const shape of design.baseline.shapes || []) {
      if (shape.step > step || !shape.points_m.length || shape.points_m[0].length !== 3) continue;
      const line = lineObject(shape.points_m.map(vec), 0x555555,
                              { dashed: true, opacity: shape.step === step ? 1 : 0.5 });
      this.groups.baseline.add(named(line, `baseline-${shape.step}`, "baseline",
                                     { step: shape.step }));
    }
  }

  drawMagnets(shape, magnetization, L, segmentMm) {
    // position j (1-based) of N links holds segment s = (N - j) / L + 1; mu_s is in the body
    // frame of its links: turned to the world by the frame of the segment's middle link
    const N = shape.points_m.length - 1;
    if (!Array.isArray(shape.frames)) return;
    for (const m of [...magnetization].sort((a, b) => a.segment - b.segment)) {
      const distal = N - (m.segment - 1) * L;
      const proximal = distal - L + 1;
      if (proximal < 1) break;
      const middle = Math.floor((proximal + distal) / 2);
      const world = new THREE.Vector3(...m.vector_a_m2).applyQuaternion(
        quaternion(shape.frames[middle - 1]));
      if (world.lengthSq() === 0) continue;
      const a = vec(shape.points_m[proximal - 1]);
      const b = vec(shape.points_m[distal]);
      const centre = a.clone().add(b).multiplyScalar(0.5);
      const len = 0.45 * segmentMm;
      const from = centre.clone().addScaledVector(world.clone().normalize(), -len / 2);
      const arrow = arrowObject(from, world, len, MAGNET_COLOUR, 0.3);
      this.groups.magnets.add(named(arrow, `magnet-${m.segment}`, "magnet",
                                    { segment: m.segment,
                                      world: world.clone().normalize().toArray() }));
      const label = textSprite(String(m.segment), "#1d232a", 2.2);
      label.position.copy(centre).add(new THREE.Vector3(this.tentacleRadius + 1.5, 0, 0));
      this.groups.magnets.add(named(label, `segment-label-${m.segment}`, "segment-label",
                                    { segment: m.segment }));
    }
  }

  drawActuator(source, design, step) {
    // source: the request's actuation.source in full (viewer.js resolves a built-in name)
    const g = this.groups.actuator;
    if (!source) return;
    if (source.kind === "coils") {
      (source.coils || []).forEach((coil, c) => {
        if (Array.isArray(coil.center_m)) {
          const r = coil.radius_m * MM;
          const torus = new THREE.Mesh(new THREE.TorusGeometry(r, Math.max(0.06 * r, 1), 12, 64),
                                       solid(COIL_COLOUR, { opacity: 0.8 }));
          torus.position.copy(vec(coil.center_m));
          // a torus lies in its x-y plane: its axis (z) turned onto the coil's normal
          torus.quaternion.setFromUnitVectors(new THREE.Vector3(0, 0, 1),
                                              new THREE.Vector3(...coil.normal).normalize());
          g.add(named(torus, `coil-${c}`, "coil"));
        } else if (Array.isArray(coil.dipoles)) {
          const group = named(new THREE.Group(), `coil-${c}`, "coil");
          for (const d of coil.dipoles) {
            const dot = new THREE.Mesh(new THREE.SphereGeometry(2, 12, 8), solid(COIL_COLOUR));
            dot.position.copy(vec(d.position_m));
            group.add(dot);
          }
          g.add(group);
        }
      });
    } else if (source.kind === "permanent_magnets") {
      const commands = (design && design.actuation_commands) || [];
      const now = commands.find((c) => c.step === step);
      (source.magnets || []).forEach((magnet, i) => {
        const path = commands.filter((c) => c.magnets && c.magnets[i])
          .map((c) => vec(c.magnets[i].position_m));
        if (path.length > 1) {
          g.add(named(lineObject(path, 0x7f7f7f, { dashed: true }), `magnet-path-${i}`,
                      "magnet-path", { magnet: i }));
        }
        const pose = now && now.magnets && now.magnets[i];
        if (!pose) return;
        const d = magnet.dimensions_m.map((v) => v * MM);
        const geometry = magnet.shape === "cylinder"
          ? new THREE.CylinderGeometry(d[0] / 2, d[0] / 2, d[1], 32).rotateX(Math.PI / 2)
          : new THREE.BoxGeometry(d[0], d[1], d[2]);
        const body = new THREE.Mesh(geometry, solid(0x6a51a3, { opacity: 0.85 }));
        body.position.copy(vec(pose.position_m));
        body.quaternion.copy(quaternion(pose.orientation));
        // its magnetisation axis (local +z), as an arrow out of the north face
        const axis = new THREE.Vector3(0, 0, 1).applyQuaternion(body.quaternion);
        const size = Math.max(...d);
        g.add(named(body, `magnet-body-${i}`, "magnet-body", { magnet: i, step }));
        g.add(arrowObject(body.position.clone(), axis, 0.9 * size, 0x6a51a3, 0.3));
      });
    }
  }

  // ------------------------------------------------------------------- test hooks
  vertices(object) {
    const out = [];
    object.updateWorldMatrix(true, true);
    object.traverse((o) => {
      if (!o.geometry || !o.geometry.attributes.position) return;
      const a = o.geometry.attributes.position;
      for (let i = 0; i < a.count; i += 1) {
        out.push(new THREE.Vector3().fromBufferAttribute(a, i).applyMatrix4(o.matrixWorld));
      }
    });
    return out;
  }

  summary() {
    const items = [];
    for (const group of Object.values(this.groups)) {
      for (const o of group.children) {
        if (!o.name) continue;
        const visible = o.visible && group.visible;
        const isLine = o.isLine && !o.isLineSegments;
        items.push({ name: o.name, kind: o.userData.kind, visible, uuid: o.uuid,
                     ...o.userData,
                     position: o.position.toArray(),
                     // a line's own vertices; for solids, only their count (large)
                     points: isLine ? this.vertices(o).map((v) => v.toArray()) : undefined,
                     vertex_count: this.vertices(o).length });
      }
    }
    return items;
  }

  project(name) {
    const object = this.scene.getObjectByName(name);
    if (!object) return null;
    this.placeCamera();
    return this.vertices(object).map((v) => v.project(this.camera).toArray());
  }

  inkedPixels() {
    // how many pixels differ from the white background, on the last rendered frame
    this.renderNow();
    const gl = this.renderer.getContext();
    const w = gl.drawingBufferWidth;
    const h = gl.drawingBufferHeight;
    const data = new Uint8Array(w * h * 4);
    gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, data);
    let count = 0;
    for (let i = 0; i < data.length; i += 4) {
      if (data[i] < 245 || data[i + 1] < 245 || data[i + 2] < 245) count += 1;
    }
    return { inked: count, total: w * h };
  }
}
