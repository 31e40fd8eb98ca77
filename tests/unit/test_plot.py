"""client.plot.insertion: what is drawn, where, and in which units."""

from __future__ import annotations

import itertools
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


def _panels(fig: Any) -> list[Any]:
    return [ax for ax in fig.axes if ax.get_visible()]


def _texts(ax: Any, prefix: str) -> list[str]:
    return [t.get_text() for t in ax.texts if (t.get_gid() or "").startswith(prefix)]


def test_one_panel_per_step_each_with_its_shape_its_field_and_the_desired_path(
    design_result_json: dict[str, Any],
) -> None:
    fig = plot.insertion(design_result_json, obstacles=[OBSTACLE])
    panels = _panels(fig)
    assert len(panels) == 2 * 4  # a row of baseline steps, a row of design steps
    baseline_fig, design_fig = fig.subfigs
    assert "Tip-driven" in baseline_fig._suptitle.get_text()
    assert "Shape-forming" in design_fig._suptitle.get_text()
    desired_mm = 1e3 * np.asarray(design_result_json["desired"]["points_m"])
    for row, source in ((panels[:4], design_result_json["baseline"]),
                        (panels[4:], design_result_json)):
        for k, ax in enumerate(row, start=1):
            (line,) = _step_lines(ax)  # one shape per panel, in millimetres, point by point
            assert line.get_gid() == f"shape-step-{k}"
            points_mm = 1e3 * np.asarray(source["shapes"][k - 1]["points_m"])
            np.testing.assert_allclose(np.column_stack(line.get_data()), points_mm, rtol=1e-12)
            # the desired path in every panel, drawn over the tube
            (path,) = [ln for ln in ax.get_lines() if ln.get_gid() == "desired-path"]
            np.testing.assert_allclose(np.column_stack(path.get_data()), desired_mm)
            assert path.get_zorder() > line.get_zorder()
            # the field of step k in the corner: 10 mT at angle k rad for the made-up steps
            angle = math.degrees(math.atan2(math.sin(k), math.cos(k)))
            assert _texts(ax, "field-label-step-") == [f"|B| 10.0 mT, {angle:.0f}°"]
            assert len(_arrows(ax, "field-step-")) == 1
            # the k inserted segments' moments, numbered from the tip
            assert len(_arrows(ax, "magnetization-segment-")) == k
            assert sorted(_texts(ax, "segment-number-")) == [str(s) for s in range(1, k + 1)]
            (circle,) = [p for p in ax.patches if isinstance(p, Circle)]
            assert circle.get_radius() == pytest.approx(3.0)  # mm, to scale
            assert circle.center == pytest.approx((8.0, -30.0))
            assert ax.get_xlim() == panels[0].get_xlim()  # shared axes
            assert ax.get_ylim() == panels[0].get_ylim()
    # One legend for the figure.
    (legend,) = fig.legends
    assert "desired path" in [t.get_text() for t in legend.get_texts()]
    # Only the baseline touches an obstacle: one contact cross, at its step 4.
    crosses = [[ln for ln in ax.get_lines() if ln.get_label() == "contact"] for ax in panels]
    assert [len(c) for c in crosses] == [0, 0, 0, 1, 0, 0, 0, 0]


def test_titles_quote_the_2d_error_and_its_reduction(design_result_json: dict[str, Any]) -> None:
    result = {**design_result_json,
              "metrics": {**design_result_json["metrics"], "shape_rms_m": 3e-4},
              "baseline": {**design_result_json["baseline"],
                           "metrics": {**design_result_json["baseline"]["metrics"],
                                       "shape_rms_m": 1.5e-3}}}
    fig = plot.insertion(result)
    assert "full-shape RMS 1.50 mm" in fig.subfigs[0]._suptitle.get_text()
    assert "full-shape RMS 0.30 mm" in fig.subfigs[1]._suptitle.get_text()
    assert "80 % lower" in fig.get_suptitle()  # 1 - 0.3 / 1.5, not the x-only 0.8 given


def _distance_to_polyline(p: np.ndarray, polyline: np.ndarray) -> float:
    best = math.inf
    for a, b in itertools.pairwise(polyline):
        t = np.clip(np.dot(p - a, b - a) / np.dot(b - a, b - a), 0, 1)
        best = min(best, float(np.linalg.norm(p - (a + t * (b - a)))))
    return best


def test_the_tentacle_is_a_tube_of_its_radius_and_the_clearance_margin_is_drawn(
    design_result_json: dict[str, Any],
) -> None:
    from matplotlib.patches import Polygon

    request = {"path": {"points_m": [[0, 0]]}, "obstacles": [OBSTACLE],
               "tentacle": {"radius_m": 0.002}, "min_clearance_m": 0.0015}
    fig = plot.insertion(design_result_json, request=request, show_baseline=False)
    for k, ax in enumerate(_panels(fig), start=1):
        (body,) = [p for p in ax.patches if isinstance(p, Polygon)
                   and p.get_gid() == f"body-step-{k}"]
        axis = 1e3 * np.asarray(design_result_json["shapes"][k - 1]["points_m"])
        outline = body.get_xy()
        # every outline vertex is one radius (2 mm) from the centreline, to 1 %
        np.testing.assert_allclose([_distance_to_polyline(p, axis) for p in outline], 2.0,
                                   rtol=0.01)
        (margin,) = [p for p in ax.patches if p.get_gid() == "clearance-0"]
        assert margin.get_radius() == pytest.approx(3.0 + 1.5)


def test_a_contact_mark_sits_on_the_obstacle_not_on_the_axis() -> None:
    # a straight 14 mm link down from the origin; a 3 mm obstacle centred 3.5 mm to its right
    # overlaps the 1 mm tube by 0.5 mm: the surface point facing it is (1, -7) mm
    result = {"shapes": [{"step": 1, "joint_angles_rad": [0.0],
                          "points_m": [[0.0, 0.0], [0.0, -0.014]],
                          "contacts": [{"obstacle": 0, "link": 1, "clearance_m": -5e-4}]}],
              "fields": [{"step": 1, "vector_t": [0.0, 0.0]}], "magnetization": []}
    obstacle = {"center_m": [0.0035, -0.007], "radius_m": 0.003}
    fig = plot.insertion(result, obstacles=[obstacle])
    (ax,) = _panels(fig)
    (cross,) = [ln for ln in ax.get_lines() if ln.get_label() == "contact"]
    np.testing.assert_allclose(np.column_stack(cross.get_data())[0], [1.0, -7.0], atol=1e-9)
    # a zero field is said, not drawn as a dot
    assert _texts(ax, "field-label-step-") == ["|B| 0.0 mT"]
    assert not _arrows(ax, "field-step-")


def test_weak_fields_get_the_same_visible_arrow_as_strong_ones(
    design_result_json: dict[str, Any],
) -> None:
    fields = [{"step": k, "vector_t": [b, 0.0]} for k, b in
              enumerate([0.5e-3, 20e-3, 1e-3, 2e-3], start=1)]
    fig = plot.insertion({**design_result_json, "fields": fields}, show_baseline=False)
    lengths = []
    for k, ax in enumerate(_panels(fig), start=1):
        (arrow,) = _arrows(ax, "field-step-")
        dx, dy = arrow.xyann  # tail offset from the head [pt], along -B
        assert math.atan2(-dy, -dx) == pytest.approx(0.0)
        lengths.append(math.hypot(dx, dy))
        b_mt = fields[k - 1]["vector_t"][0] * 1e3
        assert _texts(ax, "field-label-step-") == [f"|B| {b_mt:.1f} mT, 0°"]
    assert lengths == pytest.approx([lengths[0]] * 4) and lengths[0] > 15  # points


def test_axial_moments_are_drawn_along_their_link_towards_the_tip() -> None:
    """Link position j at step k holds segment k - j + 1; mu_s is body-frame (docs/model.md).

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
    arrows = _arrows(_panels(fig)[3], "magnetization-segment-")  # baseline, step 4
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
    panels = _panels(fig)
    assert [len(_step_lines(ax)) for ax in panels] == [1] * 4
    assert [len([p for p in ax.patches if isinstance(p, Circle)]) for ax in panels] == [1] * 4


def test_walls_are_drawn_as_lines_beside_the_circles(design_result_json: dict[str, Any]) -> None:
    wall = {"polyline_m": [[-0.004, 0.0], [-0.004, -0.030], [-0.002, -0.060]]}
    fig = plot.insertion(design_result_json, obstacles=[OBSTACLE, wall])
    for ax in _panels(fig):
        # gids count obstacles in wire order, as contacts name them: the wall is obstacle 1
        (line,) = [ln for ln in ax.get_lines() if ln.get_gid() == "wall-1"]
        np.testing.assert_allclose(np.column_stack(line.get_data()),
                                   [[-4.0, 0.0], [-4.0, -30.0], [-2.0, -60.0]])  # mm
        assert len([p for p in ax.patches if isinstance(p, Circle)]) == 1
    (legend,) = fig.legends
    assert "wall" in [t.get_text() for t in legend.get_texts()]
    # walls given in the request draw the same
    request = {"path": {"points_m": [[0, 0]]}, "obstacles": [wall]}
    for ax in _panels(plot.insertion(design_result_json, request=request, show_baseline=False)):
        assert [ln.get_gid() for ln in ax.get_lines() if ln.get_label() == "wall"] == ["wall-0"]


def test_panel_titles_say_what_the_assessment_says(design_result_json: dict[str, Any]) -> None:
    good = {"admissible": True, "follows_path": True, "stable": True, "snap_free": True,
            "contact_free": True, "within_field_limit": True, "min_clearance_m": 1e-3,
            "summary": "Admissible and follows the path."}
    touching = {**good, "admissible": False, "contact_free": False, "summary": "Not."}
    result = {**design_result_json, "assessment": good,
              "baseline": {**design_result_json["baseline"], "assessment": touching}}
    baseline_fig, design_fig = plot.insertion(result).subfigs
    assert design_fig._suptitle.get_text().endswith("; admissible, follows the path")
    assert baseline_fig._suptitle.get_text().endswith("; not admissible: touches an obstacle")
    # without an assessment (an older service) the titles keep to the error
    title = plot.insertion(design_result_json).subfigs[1]._suptitle.get_text()
    assert title == "Shape-forming — full-shape RMS 0.20 mm"


def test_the_target_is_the_paths_end_not_the_extended_chains(
    design_result_json: dict[str, Any],
) -> None:
    # a path ending 6 mm before the desired chain's tip (the chain was extended)
    end = design_result_json["desired"]["points_m"][-1]
    request = {"path": {"points_m": [[0.0, 0.0], [end[0], end[1] + 0.006]]}}
    for ax in _panels(plot.insertion(design_result_json, request=request, show_baseline=False)):
        (target,) = [line for line in ax.get_lines() if line.get_label() == "target"]
        np.testing.assert_allclose(np.column_stack(target.get_data())[0],
                                   [1e3 * end[0], 1e3 * end[1] + 6.0])
    for ax in _panels(plot.insertion(design_result_json, show_baseline=False)):  # no request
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


def test_actuation_plots_the_field_per_step_and_the_magnetisation_per_segment(
    design_result_json: dict[str, Any], tmp_path: Path,
) -> None:
    request = {"path": {"points_m": [[0, 0]]}, "actuation": {"max_field_t": 0.02}}
    fig = plot.actuation(design_result_json, tmp_path / "act.png", request=request)
    assert (tmp_path / "act.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    lines = {ln.get_gid(): ln for ax in fig.axes for ln in ax.get_lines() if ln.get_gid()}
    # made-up fields: 10 mT at angle k rad for step k
    steps, b_mt = lines["field-magnitude"].get_data()
    assert list(steps) == [1, 2, 3, 4]
    np.testing.assert_allclose(b_mt, 10.0)
    _, angle = lines["field-angle"].get_data()
    np.testing.assert_allclose(angle, [math.degrees(math.atan2(math.sin(k), math.cos(k)))
                                       for k in range(1, 5)])
    segments, mu = lines["magnetization-angle"].get_data()
    assert list(segments) == [1, 2, 3, 4]
    np.testing.assert_allclose(mu, np.degrees([0.3, -1.2, 2.0, 0.5]))
    _, limit = lines["field-limit"].get_data()
    np.testing.assert_allclose(limit, 20.0)
    labels = [t.get_text() for t in fig.axes[2].texts]
    assert labels == ["17°", "-69°", "115°", "29°"]
    with pytest.raises(ValueError, match="neither"):
        plot.actuation({"fields": [], "magnetization": []})


def test_the_animation_has_one_frame_per_step_ending_on_the_final_shape(
    design_result_json: dict[str, Any], tmp_path: Path,
) -> None:
    from PIL import Image

    gif = tmp_path / "insertion.gif"
    fig = plot.animation(design_result_json, gif, obstacles=[OBSTACLE])
    with Image.open(gif) as movie:
        assert movie.n_frames == 4
        frames = []
        for k in range(4):
            movie.seek(k)
            frames.append(np.asarray(movie.convert("RGB")))
    assert all(not np.array_equal(a, b) for a, b in itertools.pairwise(frames))
    (ax,) = fig.axes
    (line,) = _step_lines(ax)  # the last frame: step 4, in mm
    np.testing.assert_allclose(np.column_stack(line.get_data()),
                               1e3 * np.asarray(design_result_json["shapes"][3]["points_m"]))
    assert _texts(ax, "field-label-step-") == [f"|B| 10.0 mT, {math.degrees(4 - 2 * math.pi):.0f}°"]
    with pytest.raises(ValueError, match=r"\.gif"):
        plot.animation(design_result_json, tmp_path / "insertion.mp4")


def test_many_steps_wrap_into_balanced_rows_and_a_simulation_draws_without_a_path(
    design_result_json: dict[str, Any],
) -> None:
    def chain(k: int) -> list[list[float]]:  # k links of 14 mm bending 0.05 rad each
        theta = 0.05 * np.arange(1, k + 1)
        steps = 0.014 * np.column_stack([np.sin(theta), -np.cos(theta)])
        return np.vstack([[0.0, 0.0], np.cumsum(steps, axis=0)]).tolist()

    shapes = [{"step": k, "joint_angles_rad": [0.05] * k, "points_m": chain(k),
               "contacts": []} for k in range(1, 9)]
    fields = [{"step": k, "vector_t": [0.0, -1e-3 * k]} for k in range(1, 9)]
    simulation = {"shapes": shapes, "fields": fields, "magnetization": []}
    fig = plot.insertion(simulation, max_columns=6)
    panels = _panels(fig)
    assert len(panels) == 8
    # 8 steps as two rows of four (not 6 + 2): panel k sits in row (k-1)//4, column (k-1)%4
    spec = [ax.get_subplotspec() for ax in panels]
    assert [(s.rowspan.start, s.colspan.start) for s in spec] == [
        (k // 4, k % 4) for k in range(8)]
    for k, ax in enumerate(panels, start=1):
        assert _texts(ax, "field-label-step-") == [f"|B| {k:.1f} mT, -90°"]
        assert not [ln for ln in ax.get_lines() if ln.get_gid() == "desired-path"]
    assert fig.subfigs[0]._suptitle.get_text() == "Predicted"
