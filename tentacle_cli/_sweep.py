"""``tentacle sweep``: the sweep's table (parameters against error and admissibility), its CSV
and a figure that shows which tentacle is best."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

from api_schemas import Sweep, SweepItem

MM = 1e3  # [mm/m]


def parameter_names(sweep: Sweep) -> list[str]:
    """The grid's keys in their order (``path`` first when the sweep has paths)."""
    names: list[str] = []
    for item in sweep.items:
        for key in item.parameters:
            if key not in names:
                names.append(key)
    return names


def _value(value: Any) -> str:
    return value if isinstance(value, str) else json.dumps(value)


def _rms(item: SweepItem) -> float:
    return item.shape_rms_m if item.shape_rms_m is not None else math.inf


def ranked(sweep: Sweep) -> list[SweepItem]:
    """Items best first: admissible ones before the rest, then by full-shape error."""
    return sorted(sweep.items, key=lambda i: (i.admissible is not True, _rms(i)))


def best(sweep: Sweep) -> SweepItem | None:
    """The admissible item with the smallest full-shape error, if any is admissible."""
    top = ranked(sweep)
    return top[0] if top and top[0].admissible else None


def sweep_table(sweep: Sweep) -> str:
    """Parameters, full-shape RMS (2-D, mm) and admissibility per item, best first."""
    names = parameter_names(sweep)
    header = [*names, "shape RMS [mm]", "admissible", "state"]
    rows = []
    for item in ranked(sweep):
        rms = "" if item.shape_rms_m is None else f"{item.shape_rms_m * MM:.3f}"
        ok = "" if item.admissible is None else ("yes" if item.admissible else "no")
        rows.append([*(_value(item.parameters.get(n, "")) for n in names), rms, ok, item.state])
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h)
              for i, h in enumerate(header)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True)),
             "  ".join("-" * w for w in widths)]
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    top = best(sweep)
    failed = sum(i.state == "failed" for i in sweep.items)
    summary = f"{sweep.done}/{sweep.total} items, {failed} failed; "
    if top is None:
        summary += "no admissible design"
    else:
        summary += "best admissible: " + ", ".join(
            f"{k} = {_value(v)}" for k, v in top.parameters.items()
        ) + f" ({_rms(top) * MM:.3f} mm)"
    return "\n".join([f"sweep {sweep.id}: {sweep.state}", *lines, summary])


def write_csv(sweep: Sweep, path: Path) -> None:
    """One row per item in grid order: parameters (JSON for non-strings), shape_rms_m [m],
    admissible, state, design_href."""
    names = parameter_names(sweep)
    with path.open("w", newline="", encoding="utf-8") as out:
        writer = csv.writer(out)
        writer.writerow([*names, "shape_rms_m", "admissible", "state", "design_href"])
        for item in sweep.items:
            writer.writerow([
                *(_value(item.parameters.get(n, "")) for n in names),
                "" if item.shape_rms_m is None else repr(item.shape_rms_m),
                "" if item.admissible is None else str(item.admissible).lower(),
                item.state,
                item.design_href or "",
            ])


# wire-name suffix -> (unit shown, factor from SI): the units people quote
_UNITS = {"_m": ("mm", 1e3), "_t": ("mT", 1e3), "_pa": ("kPa", 1e-3),
          "_rad": ("deg", 180 / math.pi), "_s": ("s", 1.0)}
_GROUPS = {"tentacle", "actuation", "solver", "environment", "magnetization", "robustness"}


def display_name(key: str) -> str:
    """A grid key as a person reads it: ``tentacle.radius_m`` -> ``radius [mm]``,
    ``obstacles.0.radius_m`` -> ``obstacle 1 radius [mm]`` (counted from 1)."""
    parts = key.split(".")
    if parts[0] in _GROUPS and len(parts) > 1:
        parts = parts[1:]
    words = []
    for index, part in enumerate(parts):
        if part.isdigit() and index > 0:
            words[-1] = words[-1].rstrip("s") + f" {int(part) + 1}"
        else:
            words.append(part)
    name, unit = " ".join(words), ""
    for suffix, (shown, _) in _UNITS.items():
        if name.endswith(suffix):
            name, unit = name[: -len(suffix)], f" [{shown}]"
            break
    if key == "path":
        return "path"
    return name.replace("_", " ") + unit


def display_value(key: str, value: Any) -> str:
    """A grid value in the unit of :func:`display_name` (paths counted from 1)."""
    if key == "path" and isinstance(value, int):
        return str(value + 1)
    if isinstance(value, int | float) and not isinstance(value, bool):
        for suffix, (_, factor) in _UNITS.items():
            if key.endswith(suffix):
                return f"{value * factor:.4g}"
        return f"{value:.4g}"
    return _value(value)


def display_pair(key: str, value: Any) -> str:
    """``radius 0.8 mm``: a parameter and its value as said aloud."""
    name = display_name(key)
    if name.endswith("]"):
        name, unit = name[:-1].rsplit(" [", 1)
        return f"{name} {display_value(key, value)} {unit}"
    return f"{name} {display_value(key, value)}"


def _varying(sweep: Sweep) -> list[str]:
    """The grid keys that take more than one value over the items."""
    return [n for n in parameter_names(sweep)
            if len({_value(i.parameters.get(n)) for i in sweep.items}) > 1]


def plot_sweep(sweep: Sweep, path: Path) -> Any:
    """The sweep's full-shape RMS error (2-D, mm), drawn for the grid's shape.

    Two varying parameters: a heatmap (rows the first, columns the second; each cell
    annotated with its error, "not admissible" or "failed"); otherwise a bar per solved item,
    best at the top, green when admissible. Parameters are shown in mm, mT, kPa and degrees;
    the best admissible tentacle is outlined and named in the title. Returns the Figure.
    """
    import matplotlib

    matplotlib.use("Agg")

    items = [i for i in ranked(sweep) if i.shape_rms_m is not None]
    if not items:
        raise ValueError("no item of the sweep has a design to plot")
    top = best(sweep)
    varying = _varying(sweep)
    if top is not None:
        named = ", ".join(display_pair(k, v) for k, v in top.parameters.items()
                          if k in varying or not varying)
        title = f"best admissible tentacle: {named}\n({_rms(top) * MM:.3g} mm full-shape RMS)"
    else:
        title = "no admissible tentacle in this sweep"
    if len(varying) == 2:
        fig = _heatmap(sweep, varying, top)
    else:
        fig = _bars(items, varying or parameter_names(sweep), top)
    fig.suptitle(title, fontsize=10)
    fig.savefig(path)
    return fig


def _heatmap(sweep: Sweep, keys: list[str], top: SweepItem | None) -> Any:
    import numpy as np
    from matplotlib import colormaps
    from matplotlib.colors import LogNorm
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

    row_key, col_key = keys
    raw = {key: {_value(i.parameters.get(key)): i.parameters.get(key) for i in sweep.items}
           for key in keys}
    rows = _distinct(sweep, row_key)
    cols = _distinct(sweep, col_key)
    errors = np.full((len(rows), len(cols)), np.nan)
    notes = [["" for _ in cols] for _ in rows]
    best_cell = None
    for item in sweep.items:
        r = rows.index(_value(item.parameters.get(row_key)))
        c = cols.index(_value(item.parameters.get(col_key)))
        if item.shape_rms_m is not None:
            errors[r, c] = item.shape_rms_m * MM
            notes[r][c] = f"{item.shape_rms_m * MM:.3g} mm" + (
                "" if item.admissible else "\nnot admissible")
        else:
            notes[r][c] = item.state
        if item is top:
            best_cell = (r, c)
    fig = Figure(figsize=(max(5.0, 1.4 * len(cols) + 2.6), max(3.5, 0.8 * len(rows) + 2.2)),
                 layout="constrained")
    ax = fig.subplots()
    finite = errors[np.isfinite(errors)]
    low, high = max(float(finite.min()), 1e-4), max(float(finite.max()), 1e-4)
    norm = LogNorm(low, high if high > low else low * 10)
    cmap = colormaps["viridis_r"].with_extremes(bad="0.85")  # a cell without a design: grey
    image = ax.imshow(np.clip(errors, 1e-4, None), cmap=cmap, norm=norm, aspect="auto",
                      gid="sweep-heatmap")
    for r in range(len(rows)):
        for c in range(len(cols)):
            value = errors[r, c]
            dark = np.isfinite(value) and norm(max(value, 1e-4)) > 0.6
            ax.text(c, r, notes[r][c], ha="center", va="center", fontsize=8,
                    color="white" if dark else "black", gid=f"cell-{r}-{c}")
    if best_cell is not None:
        r, c = best_cell
        ax.add_patch(Rectangle((c - 0.5, r - 0.5), 1, 1, fill=False, edgecolor="red",
                               linewidth=2.5, gid="best-cell"))
    ax.set_xticks(range(len(cols)), [display_value(col_key, raw[col_key][v]) for v in cols])
    ax.set_yticks(range(len(rows)), [display_value(row_key, raw[row_key][v]) for v in rows])
    ax.set_xlabel(display_name(col_key))
    ax.set_ylabel(display_name(row_key))
    bar = fig.colorbar(image, ax=ax)
    bar.set_label("full-shape RMS error, 2-D [mm]")
    _readable_log_ticks(bar.ax.yaxis)
    return fig


def _distinct(sweep: Sweep, key: str) -> list[str]:
    """The key's values (as JSON) in grid order, numbers sorted ascending."""
    values: list[str] = []
    for item in sweep.items:
        v = _value(item.parameters.get(key))
        if v not in values:
            values.append(v)
    raw = [item.parameters.get(key) for item in sweep.items]
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in raw):
        values.sort(key=float)
    return values


def _readable_log_ticks(axis: Any) -> None:
    """Plain numbers (0.2, 0.5, 1, 2) on a log axis, not 1.1x10^0."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    axis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
    axis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    axis.set_minor_formatter(NullFormatter())


def _bars(items: list[SweepItem], keys: list[str], top: SweepItem | None) -> Any:
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    labels = [", ".join(display_pair(k, i.parameters.get(k)) for k in keys if k in i.parameters)
              for i in items]
    # an exact design (error ~1e-18 m) still gets a visible bar on the log axis
    errors_mm = [max(i.shape_rms_m * MM, 1e-4) for i in items]  # type: ignore[operator]
    colours = ["tab:green" if i.admissible else "tab:gray" for i in items]
    fig = Figure(figsize=(8.0, max(2.8, 0.32 * len(items) + 1.8)), layout="constrained")
    ax = fig.subplots()
    y = list(range(len(items)))[::-1]
    ax.barh(y, errors_mm, color=colours, gid="sweep-bars")
    ax.set_yticks(y, labels, fontsize=8)
    if max(errors_mm) / min(errors_mm) > 20:
        ax.set_xscale("log")
        _readable_log_ticks(ax.xaxis)
        ax.set_xlabel("full-shape RMS error, 2-D [mm] (log scale)")
    else:
        ax.set_xlabel("full-shape RMS error, 2-D [mm]")
    if top is not None:
        k = items.index(top)
        ax.barh([y[k]], [errors_mm[k]], color="tab:green", edgecolor="black", linewidth=2)
    # below the axes: a legend inside would cover a bar
    fig.legend(handles=[Patch(color="tab:green", label="admissible"),
                        Patch(color="tab:gray", label="not admissible")],
               loc="outside lower center", ncols=2, fontsize=8, frameon=False)
    return fig
