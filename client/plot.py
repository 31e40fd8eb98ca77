"""Pictures of an insertion sequence, in the style of the paper's Figs. 2-6.

matplotlib is an optional extra: ``pip install 'magnetic-tentacle-design[plot]'``. It is
imported inside the functions, so ``import client`` works without it.

Everything on the wire is SI; the figures show millimetres (positions) and millitesla
(fields) only.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pydantic

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["insertion"]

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


Circle_ = tuple[tuple[float, float], float]  # centre [m], radius [m]
Wall_ = list[tuple[float, float]]  # polyline vertices [m]


def _obstacles(
    obstacles: Sequence[Any] | None, request: dict[str, Any] | None, result: dict[str, Any]
) -> tuple[list[Circle_], list[Wall_]]:
    """The circles and the walls of the first source that has obstacles (SI units)."""
    for source in (obstacles, (request or {}).get("obstacles"), result.get("obstacles"),
                   (result.get("request") or {}).get("obstacles")):
        if source is not None:
            circles: list[Circle_] = []
            walls: list[Wall_] = []
            for item in (_as_dict(o, "an obstacle") for o in source):
                if "polyline_m" in item:
                    walls.append([(float(x), float(y)) for x, y in item["polyline_m"]])
                else:
                    circles.append(((float(item["center_m"][0]), float(item["center_m"][1])),
                                    float(item["radius_m"])))
            return circles, walls
    return [], []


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


def _arrow(ax: Axes, start: tuple[float, float], delta: tuple[float, float], colour: Any,
           gid: str, bounds: _Bounds, width: float = 1.5) -> None:
    end = (start[0] + delta[0], start[1] + delta[1])
    ax.annotate("", xy=end, xytext=start, gid=gid, zorder=6, annotation_clip=False,
                arrowprops={"arrowstyle": "-|>,head_length=0.5,head_width=0.25",
                            "color": colour, "linewidth": width, "shrinkA": 0, "shrinkB": 0})
    bounds.add(*end)


def _draw_panel(
    ax: Axes,
    bounds: _Bounds,
    *,
    shapes: Sequence[Mapping[str, Any]],
    fields: Sequence[Mapping[str, Any]],
    moments: Sequence[Sequence[float]] | None,
    desired: Mapping[str, Any] | None,
    obstacles: tuple[list[Circle_], list[Wall_]],
    target: tuple[float, float] | None,
    title: str,
    field_scale: float,
) -> list[Any]:
    """Draw one insertion into ``ax``; returns legend handles that have no artist in it.

    ``field_scale`` [mm/T] turns a field into an arrow length, the same in every panel.
    """
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle

    shapes = sorted(shapes, key=lambda s: s["step"])
    n_steps = len(shapes)
    colours = _step_colours(n_steps)
    links_per_segment = _links_per_segment(shapes)
    final = shapes[-1]
    extra_handles: list[Any] = []

    circles, walls = obstacles
    for (cx, cy), radius in circles:
        ax.add_patch(Circle((cx * _MM, cy * _MM), radius * _MM, facecolor="0.65",
                            edgecolor="0.35", zorder=1))
        bounds.add(cx * _MM, cy * _MM, pad=radius * _MM)
    if circles:
        extra_handles.append(Line2D([], [], marker="o", linestyle="none", color="0.65",
                                    markersize=9, label="obstacle (to scale)"))
    for index, wall in enumerate(walls):
        xs = [x * _MM for x, _ in wall]
        ys = [y * _MM for _, y in wall]
        # a wall has no thickness: a line, under the shapes
        ax.plot(xs, ys, "-", color="0.3", linewidth=3, solid_capstyle="round", zorder=1,
                gid=f"wall-{index}", label="wall")
        for x, y in zip(xs, ys, strict=True):
            bounds.add(x, y)

    if desired is not None and desired.get("points_m"):
        dx = [p[0] * _MM for p in desired["points_m"]]
        dy = [p[1] * _MM for p in desired["points_m"]]
        ax.plot(dx, dy, "--", color="black", linewidth=1.2, label="desired path", zorder=3)
        # the target is the requested path's end: the desired chain may run on past it to
        # make a whole last segment (a warning of the result says by how much)
        tx, ty = (target[0] * _MM, target[1] * _MM) if target is not None else (dx[-1], dy[-1])
        ax.plot(tx, ty, "o", markersize=11, markerfacecolor="none",
                markeredgecolor="tab:green", markeredgewidth=2, label="target", zorder=3)
        for x, y in zip([*dx, tx], [*dy, ty], strict=True):
            bounds.add(x, y)

    field_by_step = {int(f["step"]): f["vector_t"] for f in fields}
    contact_x: list[float] = []
    contact_y: list[float] = []
    for index, (shape, colour) in enumerate(zip(shapes, colours, strict=True)):
        step = int(shape["step"])
        xs = [p[0] * _MM for p in shape["points_m"]]
        ys = [p[1] * _MM for p in shape["points_m"]]
        field = field_by_step.get(step)
        label = f"step {step}"
        if shape.get("snap_through"):
            label += " (snap-through)"
        # Follow-the-leader shapes overlap: later (longer) steps go underneath, wider.
        ax.plot(xs, ys, "-o", color=colour, linewidth=1.4 + 2.0 * index / max(n_steps - 1, 1),
                markersize=3, label=label, gid=f"shape-step-{step}", zorder=5 - index / n_steps)
        for x, y in zip(xs, ys, strict=True):
            bounds.add(x, y)
        # The field of this step, at its tip, with its magnitude at the arrow head.
        if field is not None and field_scale > 0:
            dx, dy = field[0] * field_scale, field[1] * field_scale
            _arrow(ax, (xs[-1], ys[-1]), (dx, dy), colour, f"field-step-{step}", bounds)
            ax.annotate(f"{math.hypot(*field) * _MT:.1f} mT", (xs[-1] + dx, ys[-1] + dy),
                        xytext=(3, 3), textcoords="offset points", fontsize="x-small",
                        color=colour, gid=f"field-label-step-{step}", zorder=10,
                        bbox={"boxstyle": "round,pad=0.1", "facecolor": "white",
                              "edgecolor": "none", "alpha": 0.75})
        for contact in shape.get("contacts") or []:
            link = int(contact["link"])
            (xa, ya), (xb, yb) = shape["points_m"][link - 1], shape["points_m"][link]
            contact_x.append(0.5 * (xa + xb) * _MM)
            contact_y.append(0.5 * (ya + yb) * _MM)
    if contact_x:
        ax.plot(contact_x, contact_y, "x", color="red", markersize=10, markeredgewidth=2.5,
                label="contact", zorder=8)
    if moments:
        mx, my, mu, mv = _segment_arrows(final, moments, links_per_segment)
        length = 0.35 * _MM * math.dist(final["points_m"][0],
                                        final["points_m"][links_per_segment])
        for s, (x, y, u, v) in enumerate(zip(mx, my, mu, mv, strict=True), start=1):
            _arrow(ax, (x * _MM - 0.5 * u * length, y * _MM - 0.5 * v * length),
                   (u * length, v * length), "tab:red", f"magnetization-segment-{s}", bounds,
                   width=2.0)
        extra_handles.append(Line2D([], [], color="tab:red", marker=r"$\rightarrow$",
                                    linestyle="none", markersize=14,
                                    label="magnetisation of each segment (final step)"))

    ax.plot(0.0, 0.0, "s", color="black", markersize=6, zorder=9, label="insertion point")
    bounds.add(0.0, 0.0)
    ax.set_title(title, fontsize="medium")
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.set_aspect("equal", adjustable="box")
    ax.grid(True, linewidth=0.4, alpha=0.5)
    return extra_handles


def _step_colours(n_steps: int) -> Any:
    """One colour per insertion step (viridis, its bright end left out), (n, 4) RGBA."""
    from matplotlib import colormaps

    return colormaps["viridis"]([0.85 * i / max(n_steps - 1, 1) for i in range(n_steps)])


def _error_mm(metrics: Mapping[str, Any] | None) -> str:
    if not metrics or metrics.get("shape_rms_x_m") is None:
        return ""
    return f"full-shape RMS x {metrics['shape_rms_x_m'] * _MM:.2f} mm"


def _panel_title(name: str, metrics: Mapping[str, Any] | None,
                 assessment: Mapping[str, Any] | None) -> str:
    first = " — ".join(filter(None, [name, _error_mm(metrics)]))
    verdict = _verdict(assessment)
    return f"{first}\n{verdict}" if verdict else first


def insertion(
    result: Any,
    save_as: str | Path | None = None,
    *,
    request: Any = None,
    obstacles: Sequence[Any] | None = None,
    show_baseline: bool = True,
    title: str | None = None,
    dpi: int = 120,
) -> Figure:
    """Draw an insertion: every step's predicted shape, its field, the magnetisation.

    Parameters
    ----------
    result : api_schemas.DesignResponse or mapping
        A design (or simulation) result shaped like docs/wire-format.md: ``shapes`` (one per
        step, ``points_m`` [m], ``contacts``), ``fields`` (``vector_t`` [T], world frame),
        ``magnetization`` (``vector_a_m2`` [A m^2], body frame, segment 1 = tip) and,
        when present, ``desired`` and ``baseline``.
    save_as : path, optional
        Write the figure there; the suffix picks the format (``.png`` or ``.svg``).
    request : api_schemas.DesignRequest or mapping, optional
        The request the result answers; its ``obstacles`` are drawn, and the end of its
        path is the target marked.
    obstacles : sequence, optional
        Obstacles to draw instead of the request's: circles (``center_m`` [m],
        ``radius_m`` [m]) and walls (``polyline_m`` [m]).
    show_baseline : bool
        With a ``baseline`` in the result, draw the tip-driven catheter on the left and the
        shape-forming design on the right, on the same axes limits (the paper's Figs. 2
        and 3).
    title : str, optional
        Figure title; with a baseline, the full-shape error reduction is appended.
    dpi : int
        Resolution of a PNG [dots per inch].

    Returns
    -------
    matplotlib.figure.Figure
        Not attached to pyplot (no global state, safe in threads and servers). Each step's
        shape is a ``Line2D`` labelled ``"step k..."``; its field is an arrow at the tip,
        scaled so the strongest field is about half a segment long; the magnetisation is
        drawn at the segment centres of the final shape; contacts are red crosses; axes in
        millimetres, equal aspect, circles to scale, walls as thick grey lines (``gid``
        ``wall-i``). Each panel's title gives the full-shape error and, when the result
        has one, the assessment in a few words (admissible, follows the path, or what
        fails).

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

    data = _as_dict(result, "result")
    request_data = _as_dict(request, "request") if request is not None else None
    if not data.get("shapes"):
        raise ValueError("the result has no shapes to draw")
    fmt = None
    if save_as is not None:
        fmt = _FORMATS.get(Path(save_as).suffix.lower())
        if fmt is None:
            raise ValueError(f"save_as must end in .png or .svg, got {str(save_as)!r}")
    drawn_obstacles = _obstacles(obstacles, request_data, data)
    target = _path_end(request_data)
    desired = data.get("desired")
    moments = [m["vector_a_m2"] for m in sorted(data.get("magnetization") or [],
                                                  key=lambda m: m["segment"])]
    baseline = data.get("baseline") if show_baseline else None
    if not (baseline and baseline.get("shapes")):
        baseline = None
    has_baseline = baseline is not None

    fig = Figure(layout="constrained")
    axes = fig.subplots(1, 2 if has_baseline else 1, sharex=True, sharey=True, squeeze=False)[0]
    panels = []
    if baseline is not None:
        base_moments = [m["vector_a_m2"] for m in sorted(baseline.get("magnetization") or [],
                                                         key=lambda m: m["segment"])]
        if not base_moments and moments:
            # The tip-driven catheter is magnetised along each segment's distal axis, e_ins.
            e_ins = _insertion_direction(min(baseline["shapes"], key=lambda s: s["step"]))
            base_moments = [e_ins] * len(moments)
        panels.append((baseline, base_moments, _panel_title(
            "Tip-driven (baseline)", baseline.get("metrics"), baseline.get("assessment"))))
    panels.append((data, moments, _panel_title(
        "Shape-forming" if has_baseline else "Predicted", data.get("metrics"),
        data.get("assessment"))))
    # One field scale for all panels: the strongest field is half a segment long.
    b_max = max((math.hypot(*f["vector_t"]) for source, _, _ in panels
                 for f in source.get("fields") or []), default=0.0)
    first = min(data["shapes"], key=lambda s: s["step"])
    segment_mm = _MM * math.dist(first["points_m"][0], first["points_m"][-1])
    field_scale = 0.5 * segment_mm / b_max if b_max > 0 else 0.0
    bounds = _Bounds()
    handles: dict[str, Any] = {}
    for ax, (source, panel_moments, panel_title) in zip(axes, panels, strict=True):
        extra = _draw_panel(ax, bounds, shapes=source["shapes"],
                            fields=source.get("fields") or [], moments=panel_moments,
                            desired=desired, obstacles=drawn_obstacles, target=target,
                            title=panel_title,
                            field_scale=field_scale)
        for handle in [*ax.get_legend_handles_labels()[0], *extra]:
            handles.setdefault(handle.get_label(), handle)
    if field_scale > 0:
        from matplotlib.lines import Line2D

        # the arrows take their step's colour: so does their legend entry, one per step
        label = f"field B(k) at the tip, colour of step k ({b_max * _MT:.1f} mT: half a segment)"
        handles[label] = tuple(
            Line2D([], [], color=colour, marker=r"$\rightarrow$", linestyle="none",
                   markersize=12)
            for colour in _step_colours(len(data["shapes"]))
        )
    from matplotlib.legend_handler import HandlerTuple

    fig.legend(handles=list(handles.values()), labels=list(handles), loc="outside lower center",
               ncols=3, fontsize="small", frameon=False,
               handler_map={tuple: HandlerTuple(ndivide=None, pad=0.0)})
    xlim, ylim = bounds.limits()
    axes[0].set_xlim(*xlim)  # the axes are shared: one call sets every panel
    axes[0].set_ylim(*ylim)
    # Size the figure to the data: equal aspect, panels no wider than they need to be.
    height = 6.5
    panel_width = max(2.8, (xlim[1] - xlim[0]) / (ylim[1] - ylim[0]) * (height - 2.2)) + 1.0
    fig.set_size_inches(max(len(axes) * panel_width, 7.0), height)
    reduction = baseline.get("shape_error_reduction") if baseline is not None else None
    if reduction is not None:
        sentence = f"full-shape error {100 * reduction:.0f} % lower than tip-driven"
        title = f"{title}: {sentence}" if title else sentence[0].upper() + sentence[1:]
    if title:
        fig.suptitle(title)
    if save_as is not None:
        fig.savefig(save_as, format=fmt, dpi=dpi)
    return fig
