"""Pictures of an insertion sequence, in the style of the paper's Figs. 2-6.

matplotlib is an optional extra: ``pip install 'magnetic-tentacle-design[plot]'``. It is
imported inside the functions, so ``import client`` works without it.

Everything on the wire is SI; the figures show millimetres (positions) and millitesla
(fields) only. A 3-D result (DESIGN.md §8: points with three components) is drawn as three
orthographic projections and a perspective view (client/_plot3d.py); a planar one as before.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pydantic

from . import _plot3d

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["actuation", "animation", "insertion"]

_MM = 1e3  # [mm/m], display only
_MT = 1e3  # [mT/T], display only
_FORMATS = {".png": "png", ".svg": "svg"}


def _require_matplotlib() -> None:
    try:
        import matplotlib  # noqa: F401
    except ImportError as exc:  # pragma: no cover - covered in a subprocess
        raise ImportError(
            "client.plot needs matplotlib, an optional extra: "
            "pip install 'magnetic-tentacle-design[plot]'"
        ) from exc


def _as_dict(obj: Any, what: str) -> dict[str, Any]:
    if isinstance(obj, pydantic.BaseModel):
        return obj.model_dump(mode="json")
    if isinstance(obj, Mapping):
        return dict(obj)
    raise TypeError(f"{what} must be a response model or a mapping, got {type(obj).__name__}")


def _rotate(vector: Sequence[float], angle: float) -> tuple[float, float]:
    c, s = math.cos(angle), math.sin(angle)
    return c * vector[0] - s * vector[1], s * vector[0] + c * vector[1]


def _path_end(request: Mapping[str, Any] | None) -> tuple[float, float] | None:
    """The end point [m] of the request's path, if it is given as points."""
    points = ((request or {}).get("path") or {}).get("points_m")
    return (float(points[-1][0]), float(points[-1][1])) if points else None


def _verdict(assessment: Mapping[str, Any] | None) -> str:
    """The assessment in a few words: what a figure's panel title says of the design."""
    if not assessment:
        return ""
    if assessment.get("admissible"):
        return "admissible, " + ("follows the path" if assessment.get("follows_path")
                                 else "off the path")
    failed = [text for key, text in (("stable", "unstable"), ("snap_free", "snaps through"),
                                     ("contact_free", "touches an obstacle"),
                                     ("within_field_limit", "field over the limit"))
              if assessment.get(key) is False]
    return "not admissible" + (f": {', '.join(failed)}" if failed else "")


def _links_per_segment(shapes: Sequence[Mapping[str, Any]]) -> int:
    """Links per segment [-]: step 1 has one segment outside."""
    first = min(shapes, key=lambda s: s["step"])
    return max(1, (len(first["points_m"]) - 1) // int(first["step"]))


def _insertion_direction(shape: Mapping[str, Any]) -> tuple[float, float]:
    """e_ins recovered from a shape: link 1 points along R(theta_1) e_ins."""
    (x0, y0), (x1, y1) = shape["points_m"][0], shape["points_m"][1]
    length = math.hypot(x1 - x0, y1 - y0) or 1.0
    return _rotate(((x1 - x0) / length, (y1 - y0) / length), -shape["joint_angles_rad"][0])


def _segment_arrows(
    shape: Mapping[str, Any], moments: Sequence[Sequence[float]], links_per_segment: int
) -> tuple[list[float], list[float], list[float], list[float]]:
    """Centres [m] and world-frame unit directions of each segment's moment in ``shape``.

    Link position j (1-based, from the insertion point) of a shape with N links holds
    material link m = N - j (0-based, tip first) of segment s = m // L + 1; the body-frame
    moment mu_s is rotated by the absolute angle theta_j = q_1 + ... + q_j of the segment's
    middle link.
    """
    points = shape["points_m"]
    thetas = list(_cumsum(shape["joint_angles_rad"]))
    n_links = len(points) - 1
    xs, ys, us, vs = [], [], [], []
    for s, moment in enumerate(moments, start=1):
        distal_j = n_links - (s - 1) * links_per_segment  # link position of the segment's end
        proximal_j = distal_j - links_per_segment + 1
        if proximal_j < 1:
            break  # segment not inserted yet
        (xa, ya), (xb, yb) = points[proximal_j - 1], points[distal_j]
        middle_j = (proximal_j + distal_j) // 2
        wx, wy = _rotate(moment, thetas[middle_j - 1])
        norm = math.hypot(wx, wy) or 1.0
        xs.append(0.5 * (xa + xb))
        ys.append(0.5 * (ya + yb))
        us.append(wx / norm)
        vs.append(wy / norm)
    return xs, ys, us, vs


def _cumsum(values: Sequence[float]) -> list[float]:
    total, out = 0.0, []
    for v in values:
        total += v
        out.append(total)
    return out


class _Bounds:
    """Running bounding box [mm] of everything drawn, so that panels share one view."""

    def __init__(self) -> None:
        self.x0 = self.y0 = math.inf
        self.x1 = self.y1 = -math.inf

    def add(self, x: float, y: float, pad: float = 0.0) -> None:
        self.x0, self.x1 = min(self.x0, x - pad), max(self.x1, x + pad)
        self.y0, self.y1 = min(self.y0, y - pad), max(self.y1, y + pad)

    def limits(self, margin: float = 0.06, min_aspect: float = 0.6) -> tuple[tuple[float, float],
                                                                             tuple[float, float]]:
        """(xlim, ylim) with a margin, widened so neither side is below min_aspect of the other."""
        cx, cy = 0.5 * (self.x0 + self.x1), 0.5 * (self.y0 + self.y1)
        wx, wy = self.x1 - self.x0, self.y1 - self.y0
        wx, wy = max(wx, min_aspect * wy, 1.0), max(wy, min_aspect * wx, 1.0)
        wx, wy = wx * (1 + 2 * margin), wy * (1 + 2 * margin)
        return (cx - wx / 2, cx + wx / 2), (cy - wy / 2, cy + wy / 2)


_ARROW_PT = 22.0  # [pt] length of a field arrow, whatever the magnitude: fields of 0.5 mT show
_DEFAULT_RADIUS_M = 1e-3  # the contract's default tentacle radius, when no request is given


def _tube_outline(points_mm: Sequence[Sequence[float]], radius_mm: float,
                  cap: bool = True) -> list[tuple[float, float]]:
    """Outline [mm] of a tube of ``radius_mm`` around a polyline: both sides offset along the
    mean normal at each joint, a round cap at the tip (the far end)."""
    pts = [(float(x), float(y)) for x, y in points_mm]
    if len(pts) < 2:
        return pts
    normals = []
    for i in range(len(pts)):
        a, b = pts[max(i - 1, 0)], pts[min(i + 1, len(pts) - 1)]
        dx, dy = b[0] - a[0], b[1] - a[1]
        n = math.hypot(dx, dy) or 1.0
        normals.append((-dy / n, dx / n))
    left = [(x + radius_mm * nx, y + radius_mm * ny) for (x, y), (nx, ny) in zip(pts, normals,
                                                                                   strict=True)]
    right = [(x - radius_mm * nx, y - radius_mm * ny) for (x, y), (nx, ny) in zip(pts, normals,
                                                                                    strict=True)]
    (tx, ty), (nx, ny) = pts[-1], normals[-1]
    start = math.atan2(ny, nx)
    cap = [(tx + radius_mm * math.cos(start - math.pi * t / 8),
            ty + radius_mm * math.sin(start - math.pi * t / 8)) for t in range(1, 8)] if cap else []
    return [*left, *cap, *right[::-1]]


def _closest_on_segment(p: tuple[float, float], a: tuple[float, float],
                        b: tuple[float, float]) -> tuple[float, float]:
    dx, dy = b[0] - a[0], b[1] - a[1]
    length2 = dx * dx + dy * dy
    t = 0.0 if length2 == 0 else max(0.0, min(1.0, ((p[0] - a[0]) * dx + (p[1] - a[1]) * dy)
                                              / length2))
    return a[0] + t * dx, a[1] + t * dy


def _contact_point(link: tuple[tuple[float, float], tuple[float, float]], obstacle: Any,
                   radius: float) -> tuple[float, float]:
    """Where a link's surface [m] meets an obstacle: the point of the link's axis nearest the
    obstacle, moved ``radius`` towards it (so the mark sits on the obstacle's edge)."""
    a, b = link
    if obstacle is None:
        return 0.5 * (a[0] + b[0]), 0.5 * (a[1] + b[1])
    if obstacle[0] == "circle":
        target = obstacle[1]
        on_axis = _closest_on_segment(target, a, b)
    else:
        best = None
        for u, v in zip(obstacle[1][:-1], obstacle[1][1:], strict=True):
            # nearest pair between the link and this wall piece, sampled along the link
            for t in (i / 10 for i in range(11)):
                p = (a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]))
                q = _closest_on_segment(p, u, v)
                d = math.dist(p, q)
                if best is None or d < best[0]:
                    best = (d, p, q)
        assert best is not None
        on_axis, target = best[1], best[2]
    dx, dy = target[0] - on_axis[0], target[1] - on_axis[1]
    d = math.hypot(dx, dy) or 1.0
    return on_axis[0] + radius * dx / d, on_axis[1] + radius * dy / d


def _draw_step(
    ax: Axes,
    bounds: _Bounds,
    *,
    shape: Mapping[str, Any],
    colour: Any,
    field: Sequence[float] | None,
    moments: Sequence[Sequence[float]] | None,
    links_per_segment: int,
    desired: Mapping[str, Any] | None,
    obstacles: list[Any],
    clearance: float,
    radius: float,
    target: tuple[float, float] | None,
) -> None:
    """One panel: one step's shape (a tube of the tentacle's radius), its field, the path."""
    from matplotlib.patches import Circle, Polygon

    step = int(shape["step"])
    for index, obstacle in enumerate(obstacles):
        if obstacle[0] == "circle":
            (cx, cy), r = obstacle[1], obstacle[2]
            ax.add_patch(Circle((cx * _MM, cy * _MM), r * _MM, facecolor="0.65",
                                edgecolor="0.35", zorder=1, gid=f"obstacle-{index}"))
            if clearance > 0:
                ax.add_patch(Circle((cx * _MM, cy * _MM), (r + clearance) * _MM, fill=False,
                                    edgecolor="0.35", linestyle=":", linewidth=1.0, zorder=1,
                                    gid=f"clearance-{index}"))
            bounds.add(cx * _MM, cy * _MM, pad=(r + clearance) * _MM)
        else:
            xs = [x * _MM for x, _ in obstacle[1]]
            ys = [y * _MM for _, y in obstacle[1]]
            # thin: a channel is often barely wider than the tentacle drawn in it
            ax.plot(xs, ys, "-", color="0.35", linewidth=1.5, solid_capstyle="round", zorder=1,
                    gid=f"wall-{index}", label="wall")
            if clearance > 0:
                ax.add_patch(Polygon(_tube_outline(list(zip(xs, ys, strict=True)),
                                                   clearance * _MM, cap=False),
                                     closed=True, fill=False, edgecolor="0.35", linestyle=":",
                                     linewidth=1.0, zorder=1, gid=f"clearance-{index}"))
            for x, y in zip(xs, ys, strict=True):
                bounds.add(x, y, pad=clearance * _MM)

    points_mm = [(p[0] * _MM, p[1] * _MM) for p in shape["points_m"]]
    xs = [p[0] for p in points_mm]
    ys = [p[1] for p in points_mm]
    ax.add_patch(Polygon(_tube_outline(points_mm, radius * _MM), closed=True, facecolor=colour,
                         edgecolor="black", linewidth=0.6, alpha=0.55, zorder=4,
                         gid=f"body-step-{step}"))
    label = f"step {step}" + (" (snap-through)" if shape.get("snap_through") else "")
    ax.plot(xs, ys, "-", color=colour, linewidth=1.0, label=label, gid=f"shape-step-{step}",
            zorder=5)
    for x, y in points_mm:
        bounds.add(x, y, pad=radius * _MM)

    if desired is not None and desired.get("points_m"):
        dx = [p[0] * _MM for p in desired["points_m"]]
        dy = [p[1] * _MM for p in desired["points_m"]]
        # on top of the tube: the path must stay visible in every panel
        ax.plot(dx, dy, "--", color="black", linewidth=1.1, label="desired path", zorder=7,
                gid="desired-path")
        tx, ty = (target[0] * _MM, target[1] * _MM) if target is not None else (dx[-1], dy[-1])
        ax.plot(tx, ty, "o", markersize=9, markerfacecolor="none", markeredgecolor="tab:green",
                markeredgewidth=2, label="target", zorder=7)
        for x, y in zip([*dx, tx], [*dy, ty], strict=True):
            bounds.add(x, y)

    contact_x: list[float] = []
    contact_y: list[float] = []
    for contact in shape.get("contacts") or []:
        link = int(contact["link"])
        index = int(contact.get("obstacle", -1))
        obstacle = obstacles[index] if 0 <= index < len(obstacles) else None
        cx, cy = _contact_point((tuple(shape["points_m"][link - 1]),
                                 tuple(shape["points_m"][link])), obstacle, radius)
        contact_x.append(cx * _MM)
        contact_y.append(cy * _MM)
    if contact_x:
        ax.plot(contact_x, contact_y, "x", color="red", markersize=9, markeredgewidth=2.5,
                label="contact", zorder=9)

    if moments:
        mx, my, mu, mv = _segment_arrows(shape, moments, links_per_segment)
        length = 0.35 * _MM * math.dist(shape["points_m"][0],
                                        shape["points_m"][links_per_segment])
        for s, (x, y, u, v) in enumerate(zip(mx, my, mu, mv, strict=True), start=1):
            ax.annotate("", xy=(x * _MM + 0.5 * u * length, y * _MM + 0.5 * v * length),
                        xytext=(x * _MM - 0.5 * u * length, y * _MM - 0.5 * v * length),
                        gid=f"magnetization-segment-{s}", zorder=8,
                        arrowprops={"arrowstyle": "-|>,head_length=0.4,head_width=0.2",
                                    "color": "tab:red", "linewidth": 1.6, "shrinkA": 0,
                                    "shrinkB": 0})
            # the segment's number beside it, off the tube on the side away from the arrow
            off = radius * _MM + 0.12 * length + 1.0
            nx, ny = _segment_normal(shape, s, links_per_segment)
            # the side farther from any circle, so the number does not sit on an obstacle
            nx, ny = max(((nx, ny), (-nx, -ny)), key=lambda n: _room(
                (x * _MM + n[0] * off, y * _MM + n[1] * off), obstacles))
            ax.text(x * _MM + nx * off, y * _MM + ny * off, str(s), fontsize="x-small",
                    ha="center", va="center", zorder=10, gid=f"segment-number-{s}",
                    bbox={"boxstyle": "circle,pad=0.15", "facecolor": "white",
                          "edgecolor": "0.4", "linewidth": 0.5})
            bounds.add(x * _MM + nx * off, y * _MM + ny * off, pad=1.5)

    ax.plot(0.0, 0.0, "s", color="black", markersize=5, zorder=9, label="insertion point")
    bounds.add(0.0, 0.0)
    # The field as words in the corner, and an arrow of fixed length: its direction only.
    magnitude = math.hypot(*field) if field is not None else None
    words = "no field" if magnitude is None else (
        f"|B| {magnitude * _MT:.1f} mT, {math.degrees(math.atan2(field[1], field[0])):.0f}°"
        if magnitude > 0 else "|B| 0.0 mT")
    ax.set_title(f"step {step}", loc="left", fontsize="small")
    ax.text(0.03, 0.97, words, transform=ax.transAxes, ha="left", va="top", fontsize="x-small",
            zorder=11, gid=f"field-label-step-{step}",
            bbox={"boxstyle": "round,pad=0.2", "facecolor": "white", "edgecolor": "0.7",
                  "alpha": 0.9})
    if magnitude:
        u, v = field[0] / magnitude, field[1] / magnitude
        from matplotlib.transforms import ScaledTranslation

        # head half an arrow past the badge's centre, tail half an arrow before it
        head = ax.transAxes + ScaledTranslation(0.5 * _ARROW_PT * u / 72, 0.5 * _ARROW_PT * v / 72,
                                                ax.get_figure().dpi_scale_trans)
        ax.annotate("", xy=(0.86, 0.86), xycoords=head,
                    xytext=(-_ARROW_PT * u, -_ARROW_PT * v),
                    textcoords="offset points", gid=f"field-step-{step}", zorder=12,
                    arrowprops={"arrowstyle": "-|>,head_length=0.5,head_width=0.25",
                                "color": "tab:blue", "linewidth": 1.8, "shrinkA": 0,
                                "shrinkB": 0}, annotation_clip=False)
    ax.set_aspect("equal", adjustable="box")
    ax.grid(True, linewidth=0.4, alpha=0.5)


def _room(point_mm: tuple[float, float], obstacles: list[Any]) -> float:
    """Distance [mm] from a point to the nearest circle's surface (inf without circles)."""
    return min((math.dist(point_mm, (o[1][0] * _MM, o[1][1] * _MM)) - o[2] * _MM
                for o in obstacles if o[0] == "circle"), default=math.inf)


def _segment_normal(shape: Mapping[str, Any], s: int, links_per_segment: int) -> tuple[float,
                                                                                       float]:
    """Unit normal (left of the direction of insertion) at segment s's middle link."""
    points = shape["points_m"]
    n_links = len(points) - 1
    distal_j = n_links - (s - 1) * links_per_segment
    middle_j = max(1, distal_j - links_per_segment // 2)
    (xa, ya), (xb, yb) = points[middle_j - 1], points[middle_j]
    length = math.hypot(xb - xa, yb - ya) or 1.0
    return -(yb - ya) / length, (xb - xa) / length

def _step_colours(n_steps: int) -> Any:
    """One colour per insertion step (viridis, its bright end left out), (n, 4) RGBA."""
    from matplotlib import colormaps

    return colormaps["viridis"]([0.85 * i / max(n_steps - 1, 1) for i in range(n_steps)])


def _ordered_obstacles(
    obstacles: Sequence[Any] | None, request: dict[str, Any] | None, result: dict[str, Any]
) -> list[Any]:
    """The first source's obstacles in their wire order (a contact names one by index):
    ``("circle", centre, radius)`` or ``("wall", vertices)``, SI units."""
    for source in (obstacles, (request or {}).get("obstacles"), result.get("obstacles"),
                   (result.get("request") or {}).get("obstacles")):
        if source is not None:
            out: list[Any] = []
            for item in (_as_dict(o, "an obstacle") for o in source):
                if "polyline_m" in item:
                    out.append(("wall", [(float(x), float(y)) for x, y in item["polyline_m"]]))
                else:
                    out.append(("circle", (float(item["center_m"][0]),
                                           float(item["center_m"][1])), float(item["radius_m"])))
            return out
    return []


def _error_mm(metrics: Mapping[str, Any] | None) -> str:
    """The full-shape error the assessment quotes: 2-D (the x-only one for older results)."""
    if not metrics:
        return ""
    if metrics.get("shape_rms_m") is not None:
        return f"full-shape RMS {metrics['shape_rms_m'] * _MM:.2f} mm"
    if metrics.get("shape_rms_x_m") is not None:
        return f"full-shape RMS x {metrics['shape_rms_x_m'] * _MM:.2f} mm"
    return ""


def _panel_title(name: str, metrics: Mapping[str, Any] | None,
                 assessment: Mapping[str, Any] | None) -> str:
    first = " — ".join(filter(None, [name, _error_mm(metrics)]))
    verdict = _verdict(assessment)
    return f"{first}; {verdict}" if verdict else first


def _reduction(data: Mapping[str, Any], baseline: Mapping[str, Any]) -> float | None:
    """1 - design / baseline full-shape error, 2-D when both have it [-]."""
    mine = (data.get("metrics") or {}).get("shape_rms_m")
    theirs = (baseline.get("metrics") or {}).get("shape_rms_m")
    if mine is not None and theirs:
        return 1.0 - mine / theirs
    return baseline.get("shape_error_reduction")


def _radius_and_clearance(request: Mapping[str, Any] | None) -> tuple[float, float]:
    """Tentacle radius [m] and the requested clearance [m] (contract defaults without)."""
    request = request or {}
    radius = (request.get("tentacle") or {}).get("radius_m")
    return (float(radius) if radius is not None else _DEFAULT_RADIUS_M,
            float(request.get("min_clearance_m") or 0.0))


def insertion(
    result: Any,
    save_as: str | Path | None = None,
    *,
    request: Any = None,
    obstacles: Sequence[Any] | None = None,
    show_baseline: bool = True,
    title: str | None = None,
    dpi: int = 120,
    max_columns: int = 6,
) -> Figure:
    """Draw an insertion as small multiples: one panel per step, every panel on the same axes.

    Parameters
    ----------
    result : api_schemas.DesignResponse or mapping
        A design (or simulation) result shaped like docs/wire-format.md: ``shapes`` (one per
        step, ``points_m`` [m], ``contacts``), ``fields`` (``vector_t`` [T], world frame),
        ``magnetization`` (``vector_a_m2`` [A m^2], body frame, segment 1 = tip) and,
        when present, ``desired`` and ``baseline``. In 3-D (DESIGN.md §8) the shapes also
        carry ``frames`` (quaternions w, x, y, z of each link, body to world).
    save_as : path, optional
        Write the figure there; the suffix picks the format (``.png`` or ``.svg``).
    request : api_schemas.DesignRequest or mapping, optional
        The request the result answers: its ``obstacles`` and ``min_clearance_m`` are drawn,
        its ``tentacle.radius_m`` gives the tube's width (1 mm without a request), and the
        end of its path is the target marked.
    obstacles : sequence, optional
        Obstacles to draw instead of the request's: circles (``center_m`` [m],
        ``radius_m`` [m]) and walls (``polyline_m`` [m]).
    show_baseline : bool
        With a ``baseline`` in the result, a row of the tip-driven catheter's steps above the
        shape-forming design's (the paper's Figs. 2 and 3).
    title : str, optional
        Figure title; with a baseline, the full-shape (2-D) error reduction is appended.
    dpi : int
        Resolution of a PNG [dots per inch].
    max_columns : int
        Panels per row before a design's steps wrap onto another row.

    Returns
    -------
    matplotlib.figure.Figure
        Not attached to pyplot (no global state, safe in threads and servers). One
        subfigure per design (baseline first), titled with its 2-D full-shape error and the
        assessment in a few words; in it one panel per step (axes shared, millimetres,
        equal aspect) with: the step's shape as a tube of the tentacle's radius (``gid``
        ``body-step-k``) around its centreline (``Line2D`` labelled ``"step k..."``), the
        desired path dashed on top, obstacles to scale with their clearance margin dotted,
        walls as thick grey lines (``wall-i``), contacts as red crosses on the tube's surface,
        each inserted segment's magnetisation as a red arrow and its number (1 = tip), and
        the field as text in the top-left corner (``field-label-step-k``: |B| in mT, angle
        in degrees from +x) with an arrow of fixed length giving its direction.

        A 3-D result instead gets one figure of four views, every step overlaid in its
        colour: the front (x-y), side (z-y) and top (x-z) orthographic projections (axes
        ``gid`` ``view-front``, ``view-side``, ``view-top``; each step's centreline a
        ``Line2D`` ``shape-step-k`` holding the projected coordinates [mm]; obstacles
        ``obstacle-i`` to scale: spheres as circles, tubes and lumens as bands of their
        radius, meshes as their projected triangles; the desired path; the last step's tube,
        magnetisation arrows and contacts; each step's field as an arrow at its tip) and a
        perspective view (``view-perspective``, matplotlib's 3-D axes, y drawn up). The
        ``max_columns`` argument does not apply.

    Raises
    ------
    ImportError
        If matplotlib is not installed.
    ValueError
        If ``save_as`` has a suffix other than ``.png`` or ``.svg``, or the result has no
        shapes.
    """
    _require_matplotlib()
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    data = _as_dict(result, "result")
    request_data = _as_dict(request, "request") if request is not None else None
    if not data.get("shapes"):
        raise ValueError("the result has no shapes to draw")
    fmt = None
    if save_as is not None:
        fmt = _FORMATS.get(Path(save_as).suffix.lower())
        if fmt is None:
            raise ValueError(f"save_as must end in .png or .svg, got {str(save_as)!r}")
    if _plot3d.is_3d(data):
        radius, _ = _radius_and_clearance(request_data)
        fig = _plot3d.insertion3d(
            data, request_data,
            obstacles=[_as_dict(o, "an obstacle") for o in obstacles] if obstacles is not None
            else None, show_baseline=show_baseline, title=title, radius_m=radius,
            panel_title=_panel_title("Predicted", data.get("metrics"), data.get("assessment")))
        if save_as is not None:
            fig.savefig(save_as, format=fmt, dpi=dpi)
        return fig
    drawn_obstacles = _ordered_obstacles(obstacles, request_data, data)
    radius, clearance = _radius_and_clearance(request_data)
    target = _path_end(request_data)
    desired = data.get("desired")
    moments = [m["vector_a_m2"] for m in sorted(data.get("magnetization") or [],
                                                  key=lambda m: m["segment"])]
    baseline = data.get("baseline") if show_baseline else None
    if not (baseline and baseline.get("shapes")):
        baseline = None

    designs = []
    if baseline is not None:
        base_moments = [m["vector_a_m2"] for m in sorted(baseline.get("magnetization") or [],
                                                         key=lambda m: m["segment"])]
        if not base_moments and moments:
            # The tip-driven catheter is magnetised along each segment's distal axis, e_ins.
            e_ins = _insertion_direction(min(baseline["shapes"], key=lambda s: s["step"]))
            base_moments = [e_ins] * len(moments)
        designs.append((baseline, base_moments, _panel_title(
            "Tip-driven (baseline)", baseline.get("metrics"), baseline.get("assessment"))))
    designs.append((data, moments, _panel_title(
        "Shape-forming" if baseline is not None else "Predicted", data.get("metrics"),
        data.get("assessment"))))

    n_steps = max(len(source["shapes"]) for source, _, _ in designs)
    rows = math.ceil(n_steps / max(1, max_columns))
    columns = math.ceil(n_steps / rows)  # balanced rows: 8 steps as 4 + 4, not 6 + 2
    fig = Figure(layout="constrained")
    subfigs = fig.subfigures(len(designs), 1, squeeze=False)[:, 0]
    bounds = _Bounds()
    all_axes: list[Any] = []
    handles: dict[str, Any] = {}
    first_ax = None
    for subfig, (source, design_moments, design_title) in zip(subfigs, designs, strict=True):
        shapes = sorted(source["shapes"], key=lambda s: s["step"])
        links_per_segment = _links_per_segment(shapes)
        colours = _step_colours(len(shapes))
        fields = {int(f["step"]): f["vector_t"] for f in source.get("fields") or []}
        grid = subfig.subplots(rows, columns, squeeze=False)
        first_ax = first_ax or grid[0][0]
        for index, ax in enumerate(grid.flat):
            if index >= len(shapes):
                ax.set_visible(False)
                continue
            if ax is not first_ax:
                ax.sharex(first_ax)
                ax.sharey(first_ax)
            shape = shapes[index]
            _draw_step(ax, bounds, shape=shape, colour=colours[index],
                       field=fields.get(int(shape["step"])), moments=design_moments,
                       links_per_segment=links_per_segment, desired=desired,
                       obstacles=drawn_obstacles, clearance=clearance, radius=radius,
                       target=target)
            if index % columns == 0:
                ax.set_ylabel("y [mm]")
            if index >= len(shapes) - columns:
                ax.set_xlabel("x [mm]")
            all_axes.append(ax)
            for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
                if not label.startswith("step "):
                    handles.setdefault(label, handle)
        subfig.suptitle(design_title, fontsize="medium")
    if any(o[0] == "circle" for o in drawn_obstacles):
        handles["obstacle (to scale)"] = Patch(facecolor="0.65", edgecolor="0.35")
    if clearance > 0 and drawn_obstacles:
        handles[f"clearance margin ({clearance * _MM:.1f} mm)"] = Line2D(
            [], [], color="0.35", linestyle=":")
    handles[f"tentacle (radius {radius * _MM:.1f} mm), colour by step"] = Patch(
        facecolor=_step_colours(2)[0], edgecolor="black", alpha=0.55)
    if moments:
        handles["magnetisation, segment number (1 = tip)"] = Line2D(
            [], [], color="tab:red", marker=r"$\rightarrow$", linestyle="none", markersize=12)
    handles["field direction (fixed length; |B| in the corner)"] = Line2D(
        [], [], color="tab:blue", marker=r"$\rightarrow$", linestyle="none", markersize=12)
    fig.legend(handles=list(handles.values()), labels=list(handles), loc="outside lower center",
               ncols=3, fontsize="small", frameon=False)
    xlim, ylim = bounds.limits(margin=0.12)  # wide enough for the field text
    first_ax.set_xlim(*xlim)  # the axes are shared: one call sets every panel
    first_ax.set_ylim(*ylim)
    panel_height = 2.6
    panel_width = max(1.6, panel_height * (xlim[1] - xlim[0]) / (ylim[1] - ylim[0]))
    fig.set_size_inches(max(columns * (panel_width + 0.35) + 0.6, 7.0),
                        len(designs) * rows * (panel_height + 0.6) + 1.3)
    if baseline is not None:
        reduction = _reduction(data, baseline)
        if reduction is not None:
            sentence = f"full-shape error {100 * reduction:.0f} % lower than tip-driven"
            title = f"{title}: {sentence}" if title else sentence[0].upper() + sentence[1:]
    if title:
        fig.suptitle(title)
    if save_as is not None:
        fig.savefig(save_as, format=fmt, dpi=dpi)
    return fig


def actuation(
    result: Any,
    save_as: str | Path | None = None,
    *,
    request: Any = None,
    actuators: Sequence[Any] | None = None,
    dpi: int = 120,
) -> Figure:
    """What to command and what to mould: the field per step and the magnetisation per segment.

    Parameters
    ----------
    result : api_schemas.DesignResponse or mapping
        ``fields`` (``vector_t`` [T], world frame) and ``magnetization`` (``angle_rad`` from
        the segment's distal axis, 0 = towards the tip; segment 1 = tip).
    save_as : path, optional
        Write the figure there (``.png`` or ``.svg``).
    request : api_schemas.DesignRequest or mapping, optional
        With ``actuation.max_field_t``, the field limit is drawn on the |B| panel.
    actuators : sequence of api_schemas.ActuatorSummary or mappings, optional
        The built-in actuators (``Client.actuators()``, ``GET /v1/actuators``). A request
        that names one (``{"kind": "builtin", "name": ...}``) carries no current bound of its
        own: its ``max_current_a`` is read from here. Without them such a request's bounds
        cannot be drawn, and the commands panel says so.
    dpi : int
        Resolution of a PNG [dots per inch].

    Returns
    -------
    matplotlib.figure.Figure
        Three panels: |B| [mT] against the step (``gid`` ``field-magnitude``), the field's
        angle [deg] from +x against the step (``field-angle``), the magnetisation angle
        [deg] from the distal axis against the segment (``magnetization-angle``); each point
        labelled with its value. In 3-D (fields with three components) the angle panel
        gives the components Bx, By, Bz [mT] instead (``field-x``, ``field-y``,
        ``field-z``). With ``actuation_commands`` (a coil set or magnets, DESIGN.md §9) the
        |B| panel is the field at the tip link, with the largest over the links dashed when
        shapes carry ``field_at_links_t`` (``field-max-over-links``), and a fourth panel
        gives the commands: each coil's current [A] against the step (``current-coil-c``,
        c from 1, the source's ``max_current_a`` as dashed bounds), or each magnet's centre
        x, y, z [mm] against the step (``magnet-i-x`` ...), its path.

    Raises
    ------
    ImportError
        If matplotlib is not installed.
    ValueError
        If the result has neither fields nor a magnetisation, or ``save_as`` has a suffix
        other than ``.png`` or ``.svg``.
    """
    _require_matplotlib()
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    data = _as_dict(result, "result")
    request_data = _as_dict(request, "request") if request is not None else {}
    fields = sorted(data.get("fields") or [], key=lambda f: f["step"])
    magnetization = sorted(data.get("magnetization") or [], key=lambda m: m["segment"])
    if not fields and not magnetization:
        raise ValueError("the result has neither fields nor a magnetisation to draw")
    fmt = None
    if save_as is not None:
        fmt = _FORMATS.get(Path(save_as).suffix.lower())
        if fmt is None:
            raise ValueError(f"save_as must end in .png or .svg, got {str(save_as)!r}")

    three = bool(fields) and len(fields[0]["vector_t"]) == 3
    commands = sorted(data.get("actuation_commands") or [], key=lambda c: c["step"])
    if commands:
        fig = Figure(figsize=(13.2, 3.4), layout="constrained")
        ax_b, ax_angle, ax_mu, ax_cmd = fig.subplots(1, 4)
    else:
        fig = Figure(figsize=(10.0, 3.4), layout="constrained")
        ax_b, ax_angle, ax_mu = fig.subplots(1, 3)
    steps = [int(f["step"]) for f in fields]
    magnitudes = [math.hypot(*f["vector_t"]) * _MT for f in fields]
    angles = [math.degrees(math.atan2(f["vector_t"][1], f["vector_t"][0])) for f in fields]
    segments = [int(m["segment"]) for m in magnetization]
    mu_angles = [math.degrees(float(m["angle_rad"])) for m in magnetization]

    def points(ax: Axes, xs: list[int], ys: list[float], gid: str, fmt_value: str,
               colour: str, style: str = "-o") -> None:
        ax.plot(xs, ys, style, color=colour, gid=gid)
        for x, y in zip(xs, ys, strict=True):
            ax.annotate(fmt_value.format(y), (x, y), xytext=(0, 7), textcoords="offset points",
                        ha="center", fontsize="x-small", zorder=5,
                        bbox={"boxstyle": "round,pad=0.1", "facecolor": "white",
                              "edgecolor": "none", "alpha": 0.85})
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(True, linewidth=0.4, alpha=0.5)
        ax.margins(x=0.12, y=0.18)

    points(ax_b, steps, magnitudes, "field-magnitude", "{:.1f}", "tab:blue")
    link_fields = [(int(s["step"]), max(math.sqrt(sum(c * c for c in b))
                                        for b in s["field_at_links_t"]) * _MT)
                   for s in sorted(data.get("shapes") or [], key=lambda s: s["step"])
                   if s.get("field_at_links_t")]
    if link_fields:
        ax_b.plot(*zip(*link_fields, strict=True), "--", color="tab:cyan", linewidth=1,
                  label="largest over the links", gid="field-max-over-links")
    max_field = (request_data.get("actuation") or {}).get("max_field_t")
    if max_field is not None:
        ax_b.axhline(max_field * _MT, color="tab:red", linestyle="--", linewidth=1,
                     label=f"limit {max_field * _MT:.1f} mT", gid="field-limit")
    if max_field is not None or link_fields:
        ax_b.legend(fontsize="x-small", loc="best")
    ax_b.set_ylim(bottom=0)
    ax_b.set(xlabel="insertion step", ylabel="|B| [mT]",
             title="field at the tip link" if commands else "field magnitude")
    if three:
        for i, (axis, colour) in enumerate(zip("xyz", ("tab:red", "tab:green", "tab:blue"),
                                               strict=True)):
            ax_angle.plot(steps, [f["vector_t"][i] * _MT for f in fields], "-o", color=colour,
                          markersize=4, label=f"B{axis}", gid=f"field-{axis}")
        ax_angle.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax_angle.grid(True, linewidth=0.4, alpha=0.5)
        ax_angle.legend(fontsize="x-small", loc="best")
        ax_angle.set(xlabel="insertion step", ylabel="component of B [mT]",
                     title="field components (world frame)")
    else:
        points(ax_angle, steps, angles, "field-angle", "{:.0f}°", "tab:blue")
        ax_angle.set(xlabel="insertion step", ylabel="angle of B from +x [deg]",
                     title="field direction (world frame)")
    points(ax_mu, segments, mu_angles, "magnetization-angle", "{:.0f}°", "tab:red",
           style="o")  # segments are separate parts: no line between them
    ax_mu.set(xlabel="segment (1 = tip)", ylabel="angle from distal axis [deg]",
              title="magnetisation direction")
    for ax in (ax_angle, ax_mu):
        ax.axhline(0.0, color="0.5", linewidth=0.6)
    if commands:
        _draw_commands(ax_cmd, commands, _request_source(request_data, actuators))
    if save_as is not None:
        fig.savefig(save_as, format=fmt, dpi=dpi)
    return fig


def _request_source(request: Mapping[str, Any], actuators: Sequence[Any] | None
                    ) -> dict[str, Any]:
    """The request's ``actuation.source`` in full: a built-in one named in the request is
    looked up in ``actuators`` (``GET /v1/actuators``); not found, it stays the name."""
    source = dict((request.get("actuation") or {}).get("source") or {})
    if source.get("kind") != "builtin":
        return source
    for item in actuators or ():
        summary = _as_dict(item, "an actuator")
        if summary.get("name") == source.get("name"):
            return dict(summary["source"])
    return source


def _draw_commands(ax: Axes, commands: list[Mapping[str, Any]],
                   source: Mapping[str, Any]) -> None:
    """What to command per step (DESIGN.md §9): coil currents [A] or magnet centres [mm]."""
    from matplotlib import colormaps
    from matplotlib.ticker import MaxNLocator

    steps = [int(c["step"]) for c in commands]
    if commands[0].get("currents_a") is not None:
        n = len(commands[0]["currents_a"])
        colours = colormaps["tab10"]([c % 10 for c in range(n)])
        for c in range(n):
            ax.plot(steps, [float(cmd["currents_a"][c]) for cmd in commands], "-o",
                    markersize=3.5, color=colours[c], label=f"coil {c + 1}",
                    gid=f"current-coil-{c + 1}")
        bound = source.get("max_current_a")
        if bound is not None:
            for sign in (1, -1):
                ax.axhline(sign * bound, color="tab:red", linestyle="--", linewidth=1,
                           gid="current-limit")
        elif source.get("kind") == "builtin":  # better said than silently left out
            ax.text(0.5, 0.02, f"bounds of {source.get('name')!r}: pass actuators=",
                    transform=ax.transAxes, ha="center", va="bottom", fontsize="x-small",
                    color="tab:red", gid="current-limit-unknown")
        ax.axhline(0.0, color="0.5", linewidth=0.6)
        ax.set(xlabel="insertion step", ylabel="current [A]", title="coil currents")
        ax.legend(fontsize="xx-small", loc="best", ncols=2 if n > 4 else 1)
    else:
        n = len(commands[0].get("magnets") or [])
        colours = colormaps["tab10"]([i % 10 for i in range(n)])
        for i in range(n):
            for k, (axis, style) in enumerate(zip("xyz", ("-o", "--s", ":^"), strict=True)):
                ax.plot(steps, [float(cmd["magnets"][i]["position_m"][k]) * _MM
                                for cmd in commands], style, markersize=3.5,
                        color=colours[i], label=f"magnet {i + 1} {axis}",
                        gid=f"magnet-{i + 1}-{axis}")
        ax.set(xlabel="insertion step", ylabel="centre [mm]",
               title="magnet paths (centres, world frame)")
        ax.legend(fontsize="xx-small", loc="best", ncols=2)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.grid(True, linewidth=0.4, alpha=0.5)


def animation(
    result: Any,
    save_as: str | Path,
    *,
    request: Any = None,
    obstacles: Sequence[Any] | None = None,
    seconds_per_step: float = 0.8,
    dpi: int = 100,
) -> Figure:
    """The insertion as a GIF: one frame per step, drawn as a panel of :func:`insertion`.

    Parameters
    ----------
    result, request, obstacles
        As for :func:`insertion` (the design's steps; the baseline is not animated).
    save_as : path
        The ``.gif`` to write (matplotlib's PillowWriter: pillow comes with matplotlib).
    seconds_per_step : float
        How long each step is shown [s].
    dpi : int
        Resolution [dots per inch].

    Returns
    -------
    matplotlib.figure.Figure
        The figure as it stands after the last frame (the final step drawn). A 3-D result
        is animated as the four views of :func:`insertion`, frame k drawing steps 1..k in the
        box of the whole insertion.

    Raises
    ------
    ImportError
        If matplotlib (or pillow) is not installed.
    ValueError
        If ``save_as`` does not end in ``.gif`` or the result has no shapes.
    """
    _require_matplotlib()
    from matplotlib.animation import FuncAnimation, PillowWriter
    from matplotlib.figure import Figure

    if Path(save_as).suffix.lower() != ".gif":
        raise ValueError(f"save_as must end in .gif, got {str(save_as)!r}")
    data = _as_dict(result, "result")
    request_data = _as_dict(request, "request") if request is not None else None
    if not data.get("shapes"):
        raise ValueError("the result has no shapes to draw")
    if _plot3d.is_3d(data):
        return _animation3d(data, save_as, request_data, obstacles, seconds_per_step, dpi)
    drawn_obstacles = _ordered_obstacles(obstacles, request_data, data)
    radius, clearance = _radius_and_clearance(request_data)
    target = _path_end(request_data)
    moments = [m["vector_a_m2"] for m in sorted(data.get("magnetization") or [],
                                                  key=lambda m: m["segment"])]
    shapes = sorted(data["shapes"], key=lambda s: s["step"])
    colours = _step_colours(len(shapes))
    links_per_segment = _links_per_segment(shapes)
    fields = {int(f["step"]): f["vector_t"] for f in data.get("fields") or []}
    fig = Figure(layout="constrained")
    ax = fig.subplots()
    bounds = _Bounds()
    # two lines: a frame is narrow
    title = _panel_title("Insertion", data.get("metrics"), data.get("assessment")).replace(
        "; ", "\n", 1)

    def draw(index: int) -> list[Any]:
        ax.clear()
        shape = shapes[index]
        _draw_step(ax, bounds, shape=shape, colour=colours[index],
                   field=fields.get(int(shape["step"])), moments=moments,
                   links_per_segment=links_per_segment, desired=data.get("desired"),
                   obstacles=drawn_obstacles, clearance=clearance, radius=radius,
                   target=target)
        ax.set_title(f"step {shape['step']} of {len(shapes)}", loc="left", fontsize="small")
        ax.set_xlabel("x [mm]")
        ax.set_ylabel("y [mm]")
        xlim, ylim = bounds.limits(margin=0.12)
        ax.set_xlim(*xlim)
        ax.set_ylim(*ylim)
        return []

    for index in range(len(shapes)):  # a dry run: every frame on the same axes limits
        draw(index)
    xlim, ylim = bounds.limits(margin=0.12)
    height = 5.0
    fig.set_size_inches(max(4.5, (height - 1.0) * (xlim[1] - xlim[0]) / (ylim[1] - ylim[0])
                            + 1.2), height)
    fig.suptitle(title, fontsize="small")
    movie = FuncAnimation(fig, draw, frames=len(shapes), blit=False, repeat=False)
    movie.save(save_as, writer=PillowWriter(fps=1.0 / seconds_per_step), dpi=dpi)
    return fig


def _animation3d(data: dict[str, Any], save_as: str | Path, request: dict[str, Any] | None,
                 obstacles: Sequence[Any] | None, seconds_per_step: float, dpi: int) -> Figure:
    """A 3-D insertion as a GIF: each frame the four views up to its step (pillow writes it)."""
    import io

    from PIL import Image

    radius, _ = _radius_and_clearance(request)
    title = _panel_title("Insertion", data.get("metrics"), data.get("assessment"))
    frames, fig = [], None
    for shape in sorted(data["shapes"], key=lambda s: s["step"]):
        fig = _plot3d.insertion3d(
            data, request, obstacles=[_as_dict(o, "an obstacle") for o in obstacles]
            if obstacles is not None else None, show_baseline=False,
            title=f"step {shape['step']} of {len(data['shapes'])}", radius_m=radius,
            panel_title=title, up_to_step=int(shape["step"]))
        buffer = io.BytesIO()
        fig.savefig(buffer, format="png", dpi=dpi)
        buffer.seek(0)
        frames.append(Image.open(buffer).convert("RGB"))
    frames[0].save(save_as, save_all=True, append_images=frames[1:], loop=0,
                   duration=int(1000 * seconds_per_step))
    assert fig is not None
    return fig
