"""client.plot.insertion: what is drawn, where, and in which units."""

from __future__ import annotations

import math
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from matplotlib.patches import Circle  # matplotlib is in the dev extra
from matplotlib.text import Annotation

from api_schemas import DesignResponse
from client import plot

OBSTACLE = {"center_m": [0.008, -0.030], "radius_m": 0.003}


def _step_lines(ax: Any) -> list[Any]:
    return [line for line in ax.get_lines() if line.get_label().startswith("step ")]


def _arrows(ax: Any, prefix: str) -> list[Annotation]:
    return [a for a in ax.texts if isinstance(a, Annotation) and (a.get_gid() or "").startswith(
        prefix)]


def test_side_by_side_panels_draw_one_shape_and_one_field_per_step(
    design_result_json: dict[str, Any],
) -> None:
    fig = plot.insertion(design_result_json, obstacles=[OBSTACLE])
    baseline_ax, design_ax = fig.axes[:2]
    assert "Tip-driven" in baseline_ax.get_title() and "Shape-forming" in design_ax.get_title()
    for ax in (baseline_ax, design_ax):
        lines = _step_lines(ax)
        assert [line.get_gid() for line in lines] == [f"shape-step-{k}" for k in range(1, 5)]
        assert len(_arrows(ax, "field-step-")) == 4
        assert len(_arrows(ax, "magnetization-segment-")) == 4
        assert (ax.get_xlabel(), ax.get_ylabel()) == ("x [mm]", "y [mm]")
        (circle,) = [p for p in ax.patches if isinstance(p, Circle)]
        assert circle.get_radius() == pytest.approx(3.0)  # mm, to scale
        assert circle.center == pytest.approx((8.0, -30.0))
    # The step-4 shape is drawn in millimetres, point by point.
    points_mm = 1e3 * np.asarray(design_result_json["shapes"][3]["points_m"])
    line4 = _step_lines(design_ax)[3]
    np.testing.assert_allclose(np.column_stack(line4.get_data()), points_mm, rtol=1e-12)
    # Each field arrow is labelled with |B| in mT: 10 mT for every made-up step.
    labels = [t.get_text() for t in design_ax.texts if (t.get_gid() or "").startswith(
        "field-label-step-")]
    assert labels == ["10.0 mT"] * 4
    # One legend for the figure, naming each step once.
    (legend,) = fig.legends
    texts = [t.get_text() for t in legend.get_texts()]
    assert [t for t in texts if t.startswith("step ")] == [f"step {k}" for k in range(1, 5)]
    # Only the baseline touches an obstacle: one contact cross, on its tip link at step 4.
    (cross,) = [line for line in baseline_ax.get_lines() if line.get_label() == "contact"]
    tip_link = 1e3 * np.asarray(design_result_json["baseline"]["shapes"][3]["points_m"][3:5])
    np.testing.assert_allclose(np.column_stack(cross.get_data())[0], tip_link.mean(axis=0))
    assert not [line for line in design_ax.get_lines() if line.get_label() == "contact"]
    assert "80 %" in fig.get_suptitle()


def test_field_arrows_point_along_each_steps_field(design_result_json: dict[str, Any]) -> None:
    fig = plot.insertion(design_result_json, show_baseline=False)
    (ax,) = fig.axes
    for arrow, field in zip(_arrows(ax, "field-step-"), design_result_json["fields"], strict=True):
        (x0, y0), (x1, y1) = arrow.xyann, arrow.xy
        direction = math.atan2(y1 - y0, x1 - x0)
        assert direction == pytest.approx(math.atan2(field["vector_t"][1], field["vector_t"][0]))


def test_axial_moments_are_drawn_along_their_link_towards_the_tip() -> None:
    """Link position j at step k holds segment k - j + 1; mu_s is body-frame (DESIGN.md §1-2).

    An axial moment (along e_ins in the body frame) must therefore be drawn along its link's
    direction p_j - p_{j-1}, whatever the bend, and the arrows must sit at the link centres.
    """
    angles = [0.4, -0.9, 0.3]
    theta = np.cumsum(angles)
    points = np.vstack([[0, 0], np.cumsum(0.014 * np.column_stack([np.sin(theta),
                                                                   -np.cos(theta)]), axis=0)])
    shape = {"step": 3, "points_m": points.tolist(), "joint_angles_rad": angles}
    xs, ys, us, vs = plot._segment_arrows(shape, [(0.0, -1.87e-3)] * 3, links_per_segment=1)
    for s in range(1, 4):
        j = 3 - s + 1
        link = points[j] - points[j - 1]
        np.testing.assert_allclose([us[s - 1], vs[s - 1]], link / np.linalg.norm(link),
                                   atol=1e-12)
        np.testing.assert_allclose([xs[s - 1], ys[s - 1]], 0.5 * (points[j] + points[j - 1]))


def test_baseline_without_moments_is_drawn_axial(design_result_json: dict[str, Any]) -> None:
    assert design_result_json["baseline"]["magnetization"] == []
    fig = plot.insertion(design_result_json)
    final = design_result_json["baseline"]["shapes"][3]["points_m"]
    arrows = _arrows(fig.axes[0], "magnetization-segment-")
    for s, arrow in enumerate(arrows, start=1):
        j = 4 - s + 1
        (x0, y0), (x1, y1) = arrow.xyann, arrow.xy
        link = np.subtract(final[j], final[j - 1])
        assert math.atan2(y1 - y0, x1 - x0) == pytest.approx(math.atan2(link[1], link[0]))


def test_a_response_model_and_its_request_obstacles_draw_like_the_dict(
    design_result_json: dict[str, Any],
) -> None:
    model = DesignResponse.model_validate(design_result_json)
    fig = plot.insertion(model, request={"path": {"points_m": [[0, 0]]}, "obstacles": [OBSTACLE]},
                         show_baseline=False)
    (ax,) = fig.axes
    assert len(_step_lines(ax)) == 4
    assert len([p for p in ax.patches if isinstance(p, Circle)]) == 1


def test_walls_are_drawn_as_lines_beside_the_circles(design_result_json: dict[str, Any]) -> None:
    wall = {"polyline_m": [[-0.004, 0.0], [-0.004, -0.030], [-0.002, -0.060]]}
    fig = plot.insertion(design_result_json, obstacles=[OBSTACLE, wall])
    for ax in fig.axes[:2]:
        (line,) = [ln for ln in ax.get_lines() if ln.get_gid() == "wall-0"]
        np.testing.assert_allclose(np.column_stack(line.get_data()),
                                   [[-4.0, 0.0], [-4.0, -30.0], [-2.0, -60.0]])  # mm
        assert len([p for p in ax.patches if isinstance(p, Circle)]) == 1
    (legend,) = fig.legends
    assert "wall" in [t.get_text() for t in legend.get_texts()]
    # walls given in the request draw the same
    request = {"path": {"points_m": [[0, 0]]}, "obstacles": [wall]}
    (ax,) = plot.insertion(design_result_json, request=request, show_baseline=False).axes
    assert [ln.get_gid() for ln in ax.get_lines() if ln.get_label() == "wall"] == ["wall-0"]


def test_the_field_legend_shows_the_colours_the_arrows_are_drawn_in(
    design_result_json: dict[str, Any],
) -> None:
    from matplotlib.colors import to_rgba
    from matplotlib.lines import Line2D

    fig = plot.insertion(design_result_json, show_baseline=False)
    (ax,) = fig.axes
    step_colours = [to_rgba(line.get_color()) for line in _step_lines(ax)]
    arrow_colours = [to_rgba(a.arrow_patch.get_edgecolor()) for a in _arrows(ax, "field-step-")]
    assert arrow_colours == step_colours  # each field arrow in its step's colour
    (legend,) = fig.legends
    (label,) = [t.get_text() for t in legend.get_texts() if t.get_text().startswith("field")]
    assert "colour of step k" in label
    arrows_in_legend = [to_rgba(line.get_color()) for line in legend.findobj(Line2D)
                        if line.get_marker() == r"$\rightarrow$"]
    assert all(colour in arrows_in_legend for colour in step_colours)


def test_panel_titles_say_what_the_assessment_says(design_result_json: dict[str, Any]) -> None:
    good = {"admissible": True, "follows_path": True, "stable": True, "snap_free": True,
            "contact_free": True, "within_field_limit": True, "min_clearance_m": 1e-3,
            "summary": "Admissible and follows the path."}
    touching = {**good, "admissible": False, "contact_free": False, "summary": "Not."}
    result = {**design_result_json, "assessment": good,
              "baseline": {**design_result_json["baseline"], "assessment": touching}}
    baseline_ax, design_ax = plot.insertion(result).axes[:2]
    assert design_ax.get_title().endswith("\nadmissible, follows the path")
    assert baseline_ax.get_title().endswith("\nnot admissible: touches an obstacle")
    # without an assessment (an older service) the titles keep to the error
    assert "\n" not in plot.insertion(design_result_json).axes[1].get_title()


def test_the_target_is_the_paths_end_not_the_extended_chains(
    design_result_json: dict[str, Any],
) -> None:
    # a path ending 6 mm before the desired chain's tip (the chain was extended)
    end = design_result_json["desired"]["points_m"][-1]
    request = {"path": {"points_m": [[0.0, 0.0], [end[0], end[1] + 0.006]]}}
    (ax,) = plot.insertion(design_result_json, request=request, show_baseline=False).axes
    (target,) = [line for line in ax.get_lines() if line.get_label() == "target"]
    np.testing.assert_allclose(np.column_stack(target.get_data())[0],
                               [1e3 * end[0], 1e3 * end[1] + 6.0])
    (ax,) = plot.insertion(design_result_json, show_baseline=False).axes  # no request
    (target,) = [line for line in ax.get_lines() if line.get_label() == "target"]
    np.testing.assert_allclose(np.column_stack(target.get_data())[0], np.multiply(1e3, end))


def test_png_and_svg_files_are_written_and_the_svg_has_one_shape_per_step(
    design_result_json: dict[str, Any], tmp_path: Path
) -> None:
    png, svg = tmp_path / "fig.png", tmp_path / "fig.svg"
    plot.insertion(design_result_json, png)
    plot.insertion(design_result_json, svg, show_baseline=False)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert png.stat().st_size < 200_000
    ids = [el.get("id") for el in ET.parse(svg).iter() if el.get("id")]
    assert sorted(i for i in ids if i.startswith("shape-step-")) == [
        f"shape-step-{k}" for k in range(1, 5)
    ]


def test_bad_inputs_are_rejected(design_result_json: dict[str, Any], tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"\.png or \.svg"):
        plot.insertion(design_result_json, tmp_path / "fig.jpg")
    with pytest.raises(ValueError, match="no shapes"):
        plot.insertion({**design_result_json, "shapes": []})
    with pytest.raises(TypeError):
        plot.insertion([1, 2, 3])


def test_client_imports_without_matplotlib_and_plot_says_how_to_get_it() -> None:
    code = (
        "import sys; sys.modules['matplotlib'] = None\n"
        "import client, client.plot\n"
        "try:\n"
        "    client.plot.insertion({'shapes': [{}]})\n"
        "except ImportError as e:\n"
        "    print(e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "[plot]" in out.stdout
