"""3-D figures of an insertion (DESIGN.md §8): three orthographic projections and a perspective.

Used by :func:`client.plot.insertion` when a result's points have three components. Laid out as
an engineering drawing, so a person can read positions off it: the front view (x-y, looking
along -z) top left, the side view (z-y, looking along -x) beside it sharing its height axis,
the top view (x-z, looking down -y) below the front view sharing its x axis, and a
perspective view (matplotlib's 3-D axes) bottom right. Every step's shape is drawn in each, in
the colour of its step, over the obstacles: spheres (circles in a projection), solid tubes and
lumens (bands of their radius around the projected centreline: exactly the outline of a tube's
orthographic projection), surface meshes (their projected triangles), the desired path dashed.
The shown step (the last) carries the tentacle to scale, each segment's magnetisation as an
arrow (body-frame moment turned to the world by its middle link's frame) and the contacts.

matplotlib only (and its numpy); SI on the wire, millimetres and millitesla in the figure.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

_MM = 1e3  # [mm/m], display only
_MT = 1e3  # [mT/T], display only
# the projections: (name, title, horizontal axis, vertical axis), world axes 0 = x, 1 = y, 2 = z
VIEWS = (
    ("front", "front view (x-y), looking along -z", 0, 1),
    ("side", "side view (z-y), looking along -x", 2, 1),
    ("top", "top view (x-z), looking down -y", 0, 2),
)
_AXIS = "xyz"


def is_3d(data: Mapping[str, Any]) -> bool:
    """True when the result's shapes have 3-D points (a 3-D response, §8)."""
    shapes = data.get("shapes") or []
    return bool(shapes and shapes[0]["points_m"] and len(shapes[0]["points_m"][0]) == 3)


def rotate(q: Sequence[float], v: Sequence[float]) -> tuple[float, float, float]:
    """The unit quaternion q = (w, x, y, z) applied to v: v + 2 w (u x v) + 2 u x (u x v)."""
    w, u = q[0], q[1:]

    def cross(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float]:
        return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])

    t = tuple(2.0 * c for c in cross(u, v))
    ut = cross(u, t)
    return (v[0] + w * t[0] + ut[0], v[1] + w * t[1] + ut[1], v[2] + w * t[2] + ut[2])


Arrow = tuple[int, tuple[float, ...], tuple[float, ...]]  # segment, centre [m], unit direction


def segment_arrows(shape: Mapping[str, Any], moments: Sequence[Sequence[float]],
                   links_per_segment: int) -> list[Arrow]:
    """(segment, centre [m], world unit direction) of each inserted segment's moment.

    Link position j (1-based) of N links holds segment s = (N - j) // L + 1; mu_s (body frame)
    is turned to the world by the frame (quaternion) of the segment's middle link.
    """
    points, frames = shape["points_m"], shape.get("frames")
    if not frames:
        return []
    n_links = len(points) - 1
    out = []
    for s, moment in enumerate(moments, start=1):
        distal = n_links - (s - 1) * links_per_segment
        proximal = distal - links_per_segment + 1
        if proximal < 1:
            break
        world = rotate(frames[(proximal + distal) // 2 - 1], moment)
        norm = math.sqrt(sum(c * c for c in world)) or 1.0
        a, b = points[proximal - 1], points[distal]
        out.append((s, tuple(0.5 * (a[i] + b[i]) for i in range(3)),
                    tuple(c / norm for c in world)))
    return out


def _capsules(line: Sequence[Sequence[float]], radii: Sequence[float], *, gid: str,
              zorder: float, **style: Any) -> Any:
    """The orthographic projection of a tube of per-point radius around a 3-D polyline, as
    drawn from its projected points ``line`` (mm): a disc at every point and a strip between
    neighbours, one opaque collection (their union). Exact for a constant radius, whatever
    the angle between the tube and the view (a tube seen end-on is its disc)."""
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Circle, Polygon

    patches: list[Any] = [Circle((p[0], p[1]), r) for p, r in zip(line, radii, strict=True)]
    for (a, ra), (b, rb) in zip(zip(line[:-1], radii[:-1], strict=True),
                                zip(line[1:], radii[1:], strict=True), strict=True):
        dx, dy = b[0] - a[0], b[1] - a[1]
        length = math.hypot(dx, dy)
        if length <= 1e-9:
            continue
        nx, ny = -dy / length, dx / length
        patches.append(Polygon([(a[0] + ra * nx, a[1] + ra * ny), (b[0] + rb * nx, b[1] + rb * ny),
                                (b[0] - rb * nx, b[1] - rb * ny), (a[0] - ra * nx, a[1] - ra * ny)],
                               closed=True))
    return PatchCollection(patches, match_original=False, gid=gid, zorder=zorder, **style)


def _pale(colour: Any, amount: float) -> tuple[float, float, float]:
    """colour mixed with white (opaque: overlapping pieces of one tube do not darken)."""
    from matplotlib.colors import to_rgb

    return tuple(1.0 - amount * (1.0 - c) for c in to_rgb(colour))  # type: ignore[return-value]


def _obstacles(items: Sequence[Mapping[str, Any]]) -> list[tuple[str, dict[str, Any]]]:
    """(kind, data in mm) per obstacle, wire order (contacts name them by index)."""
    out: list[tuple[str, dict[str, Any]]] = []
    for o in items:
        if "lumen" in o:
            line = [[c * _MM for c in p] for p in o["lumen"]["centerline_m"]]
            r = o["lumen"]["radius_m"]
            radii = [v * _MM for v in r] if isinstance(r, list) else [r * _MM] * len(line)
            out.append(("lumen", {"line": line, "radii": radii}))
        elif "mesh" in o:
            out.append(("mesh", {"vertices": [[c * _MM for c in p]
                                              for p in o["mesh"]["vertices_m"]],
                                 "triangles": o["mesh"]["triangles"]}))
        elif "polyline_m" in o:
            line = [[c * _MM for c in [*p, 0.0][:3]] for p in o["polyline_m"]]
            out.append(("tube", {"line": line, "radius": (o.get("radius_m") or 0.0) * _MM}))
        elif "center_m" in o:
            c = [*o["center_m"], 0.0][:3]
            out.append(("sphere", {"centre": [v * _MM for v in c],
                                   "radius": o["radius_m"] * _MM}))
    return out


def _mm(points: Sequence[Sequence[float]]) -> list[list[float]]:
    return [[c * _MM for c in p] for p in points]


def _extent(shapes: list[Mapping[str, Any]], desired: Mapping[str, Any] | None,
            obstacles: list[tuple[str, dict[str, Any]]],
            radius_mm: float) -> tuple[list[float], list[float]]:
    """Lower and upper corners [mm] of everything the projections draw."""
    points: list[tuple[Sequence[float], float]] = [((0.0, 0.0, 0.0), 0.0)]
    for shape in shapes:
        points += [(p, radius_mm) for p in _mm(shape["points_m"])]
    if desired is not None and desired.get("points_m"):
        points += [(p, 0.0) for p in _mm(desired["points_m"])]
    for kind, o in obstacles:
        if kind == "sphere":
            points.append((o["centre"], o["radius"]))
        elif kind == "tube":
            points += [(p, o["radius"]) for p in o["line"]]
        elif kind == "lumen":
            points += list(zip(o["line"], o["radii"], strict=True))
        else:
            points += [(p, 0.0) for p in o["vertices"]]
    lo = [min(p[i] - r for p, r in points) for i in range(3)]
    hi = [max(p[i] + r for p, r in points) for i in range(3)]
    return lo, hi


def _draw_projection(ax: Axes, h: int, v: int, *, shapes: list[Mapping[str, Any]],
                     colours: Any, obstacles: list[tuple[str, dict[str, Any]]],
                     desired: Mapping[str, Any] | None, radius_mm: float,
                     arrows: list[Arrow],
                     arrow_mm: float, fields: dict[int, Sequence[float]],
                     field_scale: float) -> None:
    from matplotlib.collections import PolyCollection
    from matplotlib.patches import Circle

    for index, (kind, o) in enumerate(obstacles):
        gid = f"obstacle-{index}"
        if kind == "sphere":
            ax.add_patch(Circle((o["centre"][h], o["centre"][v]), o["radius"], facecolor="0.65",
                                edgecolor="0.35", zorder=1, gid=gid))
        elif kind == "tube":
            line = [(p[h], p[v]) for p in o["line"]]
            if o["radius"] > 0:
                ax.add_collection(_capsules(line, [o["radius"]] * len(line), gid=gid, zorder=1,
                                            facecolor="0.65", edgecolor="none"))
            ax.plot(*zip(*line, strict=True), "-", color="0.35",
                    linewidth=0.8 if o["radius"] > 0 else 1.5, zorder=1, gid=f"{gid}-axis")
        elif kind == "lumen":
            line = [(p[h], p[v]) for p in o["line"]]
            ax.add_collection(_capsules(line, o["radii"], gid=gid, zorder=0,
                                        facecolor="#deebf7", edgecolor="none"))
            ax.plot(*zip(*line, strict=True), ":", color="#3182bd", linewidth=0.8, zorder=0,
                    gid=f"{gid}-centreline")
        else:
            verts = o["vertices"]
            polys = [[(verts[i][h], verts[i][v]) for i in tri] for tri in o["triangles"]]
            ax.add_collection(PolyCollection(polys, facecolor="#c49c94", edgecolor="#8c564b",
                                             linewidth=0.2, alpha=0.35, zorder=1, gid=gid))

    last = shapes[-1]
    for shape, colour in zip(shapes, colours, strict=True):
        pts = _mm(shape["points_m"])
        step = int(shape["step"])
        line = [(p[h], p[v]) for p in pts]
        if shape is last:
            ax.add_collection(_capsules(line, [radius_mm] * len(line), gid=f"body-step-{step}",
                                        zorder=4, facecolor=_pale(colour, 0.55),
                                        edgecolor="none"))
        label = f"step {step}" + (" (snap-through)" if shape.get("snap_through") else "")
        ax.plot([p[0] for p in line], [p[1] for p in line], "-", color=colour, linewidth=1.1,
                label=label, gid=f"shape-step-{step}", zorder=5)
        b = fields.get(step)
        if b is not None and field_scale > 0:
            tip = pts[-1]
            ax.annotate("", xy=(tip[h] + b[h] * field_scale, tip[v] + b[v] * field_scale),
                        xytext=(tip[h], tip[v]), gid=f"field-step-{step}", zorder=6,
                        arrowprops={"arrowstyle": "-|>,head_length=0.4,head_width=0.2",
                                    "color": colour, "linewidth": 1.2, "shrinkA": 0,
                                    "shrinkB": 0})
    if desired is not None and desired.get("points_m"):
        d = _mm(desired["points_m"])
        ax.plot([p[h] for p in d], [p[v] for p in d], "--", color="black", linewidth=1.0,
                label="desired path", zorder=7, gid="desired-path")
    for s, centre, u in arrows:
        c = [x * _MM for x in centre]
        ax.annotate("", xy=(c[h] + 0.5 * arrow_mm * u[h], c[v] + 0.5 * arrow_mm * u[v]),
                    xytext=(c[h] - 0.5 * arrow_mm * u[h], c[v] - 0.5 * arrow_mm * u[v]),
                    gid=f"magnetization-segment-{s}", zorder=8,
                    arrowprops={"arrowstyle": "-|>,head_length=0.35,head_width=0.18",
                                "color": "tab:red", "linewidth": 1.4, "shrinkA": 0,
                                "shrinkB": 0})
    contacts = []
    for contact in last.get("contacts") or []:
        a, b = last["points_m"][contact["link"] - 1], last["points_m"][contact["link"]]
        contacts.append((0.5 * (a[h] + b[h]) * _MM, 0.5 * (a[v] + b[v]) * _MM))
    if contacts:
        ax.plot(*zip(*contacts, strict=True), "x", color="red", markersize=8,
                markeredgewidth=2.2, label="contact", zorder=9, gid="contacts")
    ax.plot(0.0, 0.0, "s", color="black", markersize=4, zorder=9, label="insertion point")
    ax.set_xlabel(f"{_AXIS[h]} [mm]")
    ax.set_ylabel(f"{_AXIS[v]} [mm]")
    ax.grid(True, linewidth=0.4, alpha=0.5)


def _tube_surface(line: Sequence[Sequence[float]], radii: Sequence[float],
                  around: int = 14) -> tuple[Any, Any, Any]:
    """(X, Y, Z) grids [mm] of a tube's surface around a 3-D polyline (rings at its points)."""
    import numpy as np

    p = np.asarray(line, dtype=float)
    t = np.gradient(p, axis=0)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
    ref = np.array([1.0, 0.0, 0.0]) if abs(t[0, 0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    n = np.cross(t, ref)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    b = np.cross(t, n)
    a = np.linspace(0.0, 2.0 * math.pi, around)
    r = np.asarray(radii, dtype=float)[:, None, None]
    ring = np.cos(a)[None, :, None] * n[:, None] + np.sin(a)[None, :, None] * b[:, None]
    surface = p[:, None] + r * ring
    return surface[..., 0], surface[..., 1], surface[..., 2]


def _draw_perspective(ax: Any, *, shapes: list[Mapping[str, Any]], colours: Any,
                      obstacles: list[tuple[str, dict[str, Any]]],
                      desired: Mapping[str, Any] | None, radius_mm: float,
                      arrows: list[Arrow],
                      arrow_mm: float) -> list[list[float]]:
    """matplotlib's 3-D axes, world y drawn upwards: data (x, z, y) with the z axis (the
    axes' y) reversed, which is a rotation of the world, not a mirror image."""
    import numpy as np
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    drawn: list[list[float]] = [[0.0, 0.0, 0.0]]

    def xyz(p: Sequence[float]) -> tuple[float, float, float]:
        return p[0], p[2], p[1]

    for index, (kind, o) in enumerate(obstacles):
        gid = f"obstacle-{index}"
        if kind == "sphere":
            u, w = np.meshgrid(np.linspace(0, 2 * math.pi, 24), np.linspace(0, math.pi, 12))
            c, r = o["centre"], o["radius"]
            x, y, z = (c[0] + r * np.cos(u) * np.sin(w), c[1] + r * np.cos(w),
                       c[2] + r * np.sin(u) * np.sin(w))
            ax.plot_surface(x, z, y, color="0.6", alpha=0.7, linewidth=0, gid=gid)
            drawn += [[c[0] - r, c[1] - r, c[2] - r], [c[0] + r, c[1] + r, c[2] + r]]
        elif kind in ("tube", "lumen") and len(o["line"]) > 1:
            radii = o["radii"] if kind == "lumen" else [o["radius"]] * len(o["line"])
            x, y, z = _tube_surface(o["line"], radii)
            if kind == "lumen":
                ax.plot_wireframe(x, z, y, color="#3182bd", alpha=0.25, linewidth=0.4, gid=gid)
            elif o["radius"] > 0:
                ax.plot_surface(x, z, y, color="0.6", alpha=0.8, linewidth=0, gid=gid)
            else:
                ax.plot(*zip(*(xyz(p) for p in o["line"]), strict=True), color="0.35", gid=gid)
            drawn += [list(q) for q in np.stack([x, y, z], -1).reshape(-1, 3)]
        elif kind == "mesh":
            verts = o["vertices"]
            polys = [[xyz(verts[i]) for i in tri] for tri in o["triangles"]]
            ax.add_collection3d(Poly3DCollection(polys, facecolor="#c49c94", edgecolor="#8c564b",
                                                 linewidth=0.2, alpha=0.35, gid=gid))
            drawn += verts
    last = shapes[-1]
    for shape, colour in zip(shapes, colours, strict=True):
        pts = _mm(shape["points_m"])
        ax.plot(*zip(*(xyz(p) for p in pts), strict=True), "-", color=colour, linewidth=1.2,
                gid=f"shape-step-{shape['step']}")
        drawn += pts
        if shape is last and len(pts) > 1:
            x, y, z = _tube_surface(pts, [radius_mm] * len(pts), around=10)
            ax.plot_surface(x, z, y, color=colour, alpha=0.45, linewidth=0,
                            gid=f"body-step-{shape['step']}")
    if desired is not None and desired.get("points_m"):
        d = _mm(desired["points_m"])
        ax.plot(*zip(*(xyz(p) for p in d), strict=True), "--", color="black", linewidth=1.0,
                gid="desired-path")
        drawn += d
    for s, centre, u in arrows:
        c = [x * _MM - 0.5 * arrow_mm * ui for x, ui in zip(centre, u, strict=True)]
        ax.quiver(*xyz(c), *xyz([arrow_mm * ui for ui in u]), color="tab:red", linewidth=1.4,
                  arrow_length_ratio=0.3, gid=f"magnetization-segment-{s}")
    ax.scatter([0.0], [0.0], [0.0], marker="s", color="black", s=12)
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("z [mm]")
    ax.set_zlabel("y [mm]")
    return drawn


def insertion3d(data: Mapping[str, Any], request: Mapping[str, Any] | None, *,
                obstacles: Sequence[Mapping[str, Any]] | None, show_baseline: bool,
                title: str | None, radius_m: float, panel_title: str,
                up_to_step: int | None = None) -> Figure:
    """The figure :func:`client.plot.insertion` draws for a 3-D result (see the module).

    ``up_to_step``: draw the steps up to this one only (an animation's frame), on the axes
    limits of the whole insertion, so that every frame shows the same box.
    """
    import numpy as np
    from matplotlib import colormaps
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    every = sorted(data["shapes"], key=lambda s: s["step"])
    colours = colormaps["viridis"]([0.85 * i / max(len(every) - 1, 1) for i in range(len(every))])
    shapes = [s for s in every if up_to_step is None or int(s["step"]) <= up_to_step]
    colours = colours[: len(shapes)]
    source = obstacles if obstacles is not None else (request or {}).get("obstacles") or []
    drawn_obstacles = _obstacles(source)
    first = every[0]
    links_per_segment = max(1, (len(first["points_m"]) - 1) // int(first["step"]))
    segment_mm = _MM * math.dist(first["points_m"][0], first["points_m"][-1])
    moments = [m["vector_a_m2"] for m in sorted(data.get("magnetization") or [],
                                                  key=lambda m: m["segment"])]
    arrows = segment_arrows(shapes[-1], moments, links_per_segment)
    all_fields = {int(f["step"]): f["vector_t"] for f in data.get("fields") or []}
    fields = {k: b for k, b in all_fields.items() if up_to_step is None or k <= up_to_step}
    b_max = max((math.sqrt(sum(c * c for c in b)) for b in all_fields.values()), default=0.0)
    field_scale = 0.6 * segment_mm / b_max if b_max > 0 else 0.0  # [mm/T]
    desired = data.get("desired")
    radius_mm = radius_m * _MM

    # one scale in every view: each world axis gets one range [mm], the panels sized by them
    baseline = data.get("baseline") if show_baseline else None
    if not (baseline and baseline.get("shapes")):
        baseline = None
    base_final = max(baseline["shapes"], key=lambda s: s["step"]) if baseline else None
    lo, hi = _extent(every + ([base_final] if base_final else []), desired, drawn_obstacles,
                     radius_mm)
    span = [hi[i] - lo[i] for i in range(3)]
    widest = max(span)
    span = [max(w, 0.45 * widest) * 1.12 for w in span]  # a thin view still gets room
    limits = [(0.5 * (lo[i] + hi[i]) - 0.5 * span[i], 0.5 * (lo[i] + hi[i]) + 0.5 * span[i])
              for i in range(3)]
    # the drawing's height fixed, its width following the views' ranges (x and z across)
    per_mm = 8.2 / (span[1] + span[2])  # [in/mm]
    fig = Figure(figsize=(max(8.0, per_mm * (span[0] + span[2]) + 2.2), 10.8),
                 layout="constrained")
    grid = fig.add_gridspec(2, 2, width_ratios=(span[0], span[2]),
                            height_ratios=(span[1], span[2]))
    front = fig.add_subplot(grid[0, 0])
    side = fig.add_subplot(grid[0, 1], sharey=front)
    top = fig.add_subplot(grid[1, 0], sharex=front)
    perspective = fig.add_subplot(grid[1, 1], projection="3d")
    for ax, (name, text, h, v) in zip((front, side, top), VIEWS, strict=True):
        _draw_projection(ax, h, v, shapes=shapes, colours=colours, obstacles=drawn_obstacles,
                         desired=desired, radius_mm=radius_mm, arrows=arrows,
                         arrow_mm=0.45 * segment_mm, fields=fields, field_scale=field_scale)
        ax.set_title(text, loc="left", fontsize="small")
        ax.set_gid(f"view-{name}")
        ax.set_xlim(*limits[h])
        ax.set_ylim(*limits[v])
        ax.set_aspect("equal", adjustable="box")
    if base_final is not None:
        final = base_final
        pts = _mm(final["points_m"])
        for ax, (_, _, h, v) in zip((front, side, top), VIEWS, strict=True):
            ax.plot([p[h] for p in pts], [p[v] for p in pts], ":", color="0.3", linewidth=1.2,
                    label="tip-driven baseline (last step)", gid=f"baseline-step-{final['step']}",
                    zorder=6)
    drawn = _draw_perspective(perspective, shapes=shapes, colours=colours,
                              obstacles=drawn_obstacles, desired=desired, radius_mm=radius_mm,
                              arrows=arrows, arrow_mm=0.45 * segment_mm)
    # one scale on the three axes of the perspective: a cube around what is drawn
    drawn += [[lo[0], lo[1], lo[2]], [hi[0], hi[1], hi[2]]]  # the same cube in every frame
    box = np.asarray(drawn, dtype=float)
    lo, hi = box.min(axis=0), box.max(axis=0)
    centre, half = 0.5 * (lo + hi), 0.5 * float(np.max(hi - lo)) * 1.05 + 1.0
    perspective.set_xlim(centre[0] - half, centre[0] + half)
    perspective.set_ylim(centre[2] + half, centre[2] - half)  # reversed: a rotation (above)
    perspective.set_zlim(centre[1] - half, centre[1] + half)
    perspective.set_box_aspect((1.0, 1.0, 1.0))
    perspective.view_init(elev=20, azim=-60)
    perspective.set_title("perspective (drawn with y up)", loc="left", fontsize="small")
    perspective.set_gid("view-perspective")

    handles: dict[str, Any] = {}
    for index, (shape, colour) in enumerate(zip(shapes, colours, strict=True)):
        if index in (0, len(shapes) - 1) or len(shapes) <= 8:
            handles[f"step {shape['step']}"] = Line2D([], [], color=colour, linewidth=1.5)
    handles["desired path"] = Line2D([], [], color="black", linestyle="--")
    handles[f"tentacle at step {shapes[-1]['step']} (radius {radius_mm:.1f} mm)"] = Patch(
        facecolor=colours[-1], edgecolor="black", alpha=0.5)
    if arrows:
        handles["magnetisation of each segment (last step)"] = Line2D(
            [], [], color="tab:red", marker=r"$\rightarrow$", linestyle="none", markersize=12)
    if field_scale:
        handles["field B at the tip, colour of its step (projected)"] = Line2D(
            [], [], color=colours[-1], marker=r"$\rightarrow$", linestyle="none", markersize=12)
    kinds = {k for k, _ in drawn_obstacles}
    if kinds & {"sphere", "tube"}:
        handles["sphere, tube (to scale)"] = Patch(facecolor="0.65", edgecolor="0.35")
    if "lumen" in kinds:
        handles["lumen (stay inside), centreline dotted"] = Patch(facecolor="#deebf7",
                                                                  edgecolor="none")
    if "mesh" in kinds:
        handles["surface mesh"] = Patch(facecolor="#c49c94", edgecolor="#8c564b", alpha=0.5)
    if any(shapes[-1].get("contacts") or []):
        handles["contact"] = Line2D([], [], color="red", marker="x", linestyle="none")
    fig.legend(handles=list(handles.values()), labels=list(handles), loc="outside lower center",
               ncols=3, fontsize="small", frameon=False)
    words = [panel_title]
    steps = ", ".join(f"{k}: {math.sqrt(sum(c * c for c in b)) * _MT:.1f}"
                      for k, b in sorted(fields.items()))
    if steps:
        words.append(f"|B| per step [mT] {steps}")
    fig.suptitle("\n".join(filter(None, [title, *words])), fontsize="medium")
    return fig
