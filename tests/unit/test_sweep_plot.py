"""tentacle sweep's figure: drawn from the sweep's items, in the units people use."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from api_schemas import Sweep
from tentacle_cli._sweep import display_name, display_value, plot_sweep

RADII = [0.0008, 0.001, 0.0012]  # [m]
FIELDS = [0.01, 0.02, 0.03]  # [T]


def _sweep(cells: dict[tuple[int, int], tuple[float | None, bool | None, str]]) -> Sweep:
    items = []
    for (r, c), (rms, ok, state) in cells.items():
        items.append({"parameters": {"tentacle.radius_m": RADII[r],
                                     "actuation.max_field_t": FIELDS[c]},
                      "state": state, "job_href": f"/v1/jobs/{r}{c}",
                      "shape_rms_m": rms, "admissible": ok})
    return Sweep.model_validate({"id": "s1", "state": "succeeded", "progress": 1.0,
                                 "total": len(items), "done": len(items),
                                 "created_at": "2025-01-01T00:00:00Z", "items": items})


def _grid() -> dict[tuple[int, int], tuple[float | None, bool | None, str]]:
    # errors 0.1 ... 2.5 mm, made up; (2, 2) failed; (0, 1) not admissible
    cells: dict[tuple[int, int], tuple[float | None, bool | None, str]] = {}
    for r, c in itertools.product(range(3), range(3)):
        cells[(r, c)] = (1e-4 * (1 + 3 * r + c) ** 1.4, (r, c) != (0, 1), "succeeded")
    cells[(2, 2)] = (None, None, "failed")
    return cells


def test_a_3x3_grid_is_a_heatmap_whose_cells_are_the_items_errors(tmp_path: Path) -> None:
    cells = _grid()
    fig = plot_sweep(_sweep(cells), tmp_path / "sweep.png")
    assert (tmp_path / "sweep.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    ax = fig.axes[0]
    (image,) = [im for im in ax.images if im.get_gid() == "sweep-heatmap"]
    values = np.ma.filled(image.get_array(), np.nan)
    for (r, c), (rms, ok, _) in cells.items():
        (text,) = [t.get_text() for t in ax.texts if t.get_gid() == f"cell-{r}-{c}"]
        if rms is None:
            assert math.isnan(values[r, c]) and text == "failed"
        else:
            assert values[r, c] == pytest.approx(rms * 1e3)
            assert text.startswith(f"{rms * 1e3:.3g} mm")
            assert ("not admissible" in text) == (not ok)
    # parameters in mm and mT, not SI
    assert [t.get_text() for t in ax.get_yticklabels()] == ["0.8", "1", "1.2"]
    assert [t.get_text() for t in ax.get_xticklabels()] == ["10", "20", "30"]
    assert (ax.get_ylabel(), ax.get_xlabel()) == ("radius [mm]", "max field [mT]")
    # the best admissible cell is (0, 0), outlined and named in the title
    (box,) = [p for p in ax.patches if p.get_gid() == "best-cell"]
    assert box.get_xy() == (-0.5, -0.5)
    assert "radius 0.8 mm, max field 10 mT" in fig.get_suptitle()


def test_the_title_fits_and_the_legend_covers_no_bar(tmp_path: Path) -> None:
    # one varying parameter: bars
    cells = {(r, 0): (1e-4 * 10 ** r, True, "succeeded") for r in range(3)}
    fig = plot_sweep(_sweep(cells), tmp_path / "bars.png")
    renderer = fig.canvas.get_renderer() if hasattr(fig.canvas, "get_renderer") \
        else fig._get_renderer()
    fig_box = fig.bbox
    title = fig._suptitle.get_window_extent(renderer)
    assert fig_box.x0 <= title.x0 and title.x1 <= fig_box.x1 and title.y1 <= fig_box.y1
    ax = fig.axes[0]
    (legend,) = fig.legends
    legend_box = legend.get_window_extent(renderer)
    for bar in ax.patches:
        assert not legend_box.overlaps(bar.get_window_extent(renderer))
    widths = sorted(bar.get_width() for bar in ax.containers[0])  # [1]: the best, outlined
    np.testing.assert_allclose(widths, [0.1, 1.0, 10.0])  # mm
    # log ticks read as plain numbers
    labels = [t.get_text() for t in ax.get_xticklabels() if t.get_text()]
    assert labels and all("10^" not in t and "times" not in t for t in labels)


def test_names_and_values_are_in_the_units_people_use() -> None:
    assert display_name("tentacle.young_modulus_pa") == "young modulus [kPa]"
    assert display_value("tentacle.young_modulus_pa", 30000.0) == "30"
    assert display_name("obstacles.0.radius_m") == "obstacle 1 radius [mm]"
    assert display_value("path", 0) == "1"
    assert display_value("magnetization.angle_rad", math.pi / 2) == "90"


