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


def plot_sweep(sweep: Sweep, path: Path) -> None:
    """A bar per solved item, best at the top: full-shape RMS error (mm, log scale),
    green when admissible, grey when not; the best admissible tentacle is marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    items = [i for i in ranked(sweep) if i.shape_rms_m is not None]
    if not items:
        raise ValueError("no item of the sweep has a design to plot")
    top = best(sweep)
    labels = [", ".join(f"{k.rsplit('.', 1)[-1]}={_value(v)}" for k, v in i.parameters.items())
              for i in items]
    # an exact design (error ~1e-18 m) still gets a visible bar on the log axis
    errors_mm = [max(i.shape_rms_m * MM, 1e-4) for i in items]  # type: ignore[operator]
    colours = ["tab:green" if i.admissible else "tab:gray" for i in items]
    fig, ax = plt.subplots(figsize=(8.0, max(2.5, 0.32 * len(items) + 1.2)))
    y = list(range(len(items)))[::-1]
    ax.barh(y, errors_mm, color=colours)
    ax.set_yticks(y, labels, fontsize=8)
    ax.set_xscale("log")
    ax.set_xlabel("full-shape RMS error, 2-D [mm] (log)")
    if top is not None:
        k = items.index(top)
        ax.barh([y[k]], [errors_mm[k]], color="tab:green", edgecolor="black", linewidth=2)
        ax.set_title(f"best admissible tentacle: {labels[k]} ({_rms(top) * MM:.3g} mm)",
                     fontsize=10)
    else:
        ax.set_title("no admissible tentacle in this sweep", fontsize=10)
    from matplotlib.patches import Patch

    ax.legend(handles=[Patch(color="tab:green", label="admissible"),
                       Patch(color="tab:gray", label="not admissible")], loc="lower right",
              fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
