"""client.plot in 3-D (DESIGN.md §8-§9): what the views draw, checked against the response.

The response is tests/response3d.py's: true 3-D equilibria of the rigid-link chain. The
expected projections and arrow directions are worked out here (scipy's rotations for the
frames), not read back from client/_plot3d.py.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from matplotlib.collections import PatchCollection, PolyCollection
from matplotlib.patches import Circle
from matplotlib.text import Annotation
from PIL import Image
from response3d import response3d
from scipy.spatial.transform import Rotation

from client import plot

VIEWS = {"view-front": (0, 1), "view-side": (2, 1), "view-top": (0, 2)}


@pytest.fixture(scope="module", params=[1, 2], ids=["L1", "L2"])
def case(request: pytest.FixtureRequest) -> tuple[dict[str, Any], dict[str, Any], int]:
    rq, rs = response3d("uniform", links_per_segment=request.param)
    return rq, rs, request.param


def _axes(fig: Any) -> dict[str, Any]:
    return {ax.get_gid(): ax for ax in fig.axes if ax.get_gid()}


def _line(ax: Any, gid: str) -> Any:
    (line,) = [ln for ln in ax.get_lines() if ln.get_gid() == gid]
    return line


def _arrow(ax: Any, gid: str) -> np.ndarray:
    (a,) = [t for t in ax.texts if isinstance(t, Annotation) and t.get_gid() == gid]
    return np.subtract(a.xy, a.xyann)


def _world_moments(shape: dict[str, Any], magnetization: list[dict[str, Any]],
                   links_per_segment: int) -> dict[int, np.ndarray]:
    """Each inserted segment's moment in the world: mu (body) turned by its middle link."""
    frames = np.asarray(shape["frames"])  # (w, x, y, z)
    n_links = len(shape["points_m"]) - 1
    out = {}
    for m in magnetization:
        distal = n_links - (m["segment"] - 1) * links_per_segment
        proximal = distal - links_per_segment + 1
        if proximal < 1:
            continue
        w, x, y, z = frames[(proximal + distal) // 2 - 1]
        out[m["segment"]] = Rotation.from_quat([x, y, z, w]).apply(m["vector_a_m2"])
    return out


def test_three_projections_and_a_perspective_draw_every_step_at_its_coordinates(
        case: tuple[dict[str, Any], dict[str, Any], int]) -> None:
    rq, rs, _ = case
    fig = plot.insertion(rs, request=rq)
    axes = _axes(fig)
    assert set(axes) == {*VIEWS, "view-perspective"}
    for gid, (h, v) in VIEWS.items():
        ax = axes[gid]
        assert ax.get_xlabel() == f"{'xyz'[h]} [mm]" and ax.get_ylabel() == f"{'xyz'[v]} [mm]"
        for shape in rs["shapes"]:
            mm = 1e3 * np.asarray(shape["points_m"])
            line = _line(ax, f"shape-step-{shape['step']}")
            np.testing.assert_allclose(np.column_stack(line.get_data()), mm[:, [h, v]],
                                       rtol=1e-12, atol=1e-12)
            # inside the view
            (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
            assert np.all((x0 < mm[:, h]) & (mm[:, h] < x1) & (y0 < mm[:, v]) & (mm[:, v] < y1))
        desired = 1e3 * np.asarray(rs["desired"]["points_m"])
        np.testing.assert_allclose(np.column_stack(_line(ax, "desired-path").get_data()),
                                   desired[:, [h, v]])
    # one scale everywhere: the shared axes carry the same world range, square in data
    front, side, top = axes["view-front"], axes["view-side"], axes["view-top"]
    assert front.get_xlim() == top.get_xlim() and front.get_ylim() == side.get_ylim()
    for ax in (front, side, top):
        assert ax.get_aspect() == 1.0
    # the perspective draws world (x, y, z) as the axes' (x, z, y): y up
    persp = axes["view-perspective"]
    for shape in rs["shapes"]:
        mm = 1e3 * np.asarray(shape["points_m"])
        line = _line(persp, f"shape-step-{shape['step']}")
        np.testing.assert_allclose(np.column_stack(line.get_data_3d()), mm[:, [0, 2, 1]])
    # z reversed on the axes' y: (x, -z, y) is a rotation of the world, not a mirror image
    m = np.zeros((3, 3))
    m[0, 0], m[1, 2], m[2, 1] = 1.0, -1.0, 1.0
    assert np.linalg.det(m) == pytest.approx(1.0)
    assert persp.get_ylim()[0] > persp.get_ylim()[1]


def test_obstacles_are_projected_to_scale(
        case: tuple[dict[str, Any], dict[str, Any], int]) -> None:
    rq, rs, _ = case
    fig = plot.insertion(rs, request=rq)
    sphere, tube, lumen, mesh = rq["obstacles"]
    for gid, (h, v) in VIEWS.items():
        ax = _axes(fig)[gid]
        (circle,) = [p for p in ax.patches if p.get_gid() == "obstacle-0"]
        assert isinstance(circle, Circle)
        assert circle.center == pytest.approx(1e3 * np.asarray(sphere["center_m"])[[h, v]])
        assert circle.get_radius() == pytest.approx(1e3 * sphere["radius_m"])
        collections = {c.get_gid(): c for c in ax.collections}
        # a tube and a lumen: a disc of their radius at every centreline point (+ strips)
        for gid_o, line, radius in (("obstacle-1", tube["polyline_m"], tube["radius_m"]),
                                    ("obstacle-2", lumen["lumen"]["centerline_m"],
                                     lumen["lumen"]["radius_m"])):
            c = collections[gid_o]
            assert isinstance(c, PatchCollection)
            discs = list(c.get_paths()[: len(line)])
            radii = np.broadcast_to(radius, (len(line),))  # the lumen's: one per point
            for disc, point, r in zip(discs, line, radii, strict=True):
                ext = disc.get_extents()
                centre = 1e3 * np.asarray(point)[[h, v]]
                assert (0.5 * (ext.x0 + ext.x1), 0.5 * (ext.y0 + ext.y1)) \
                    == pytest.approx(tuple(centre), abs=1e-9)
                assert 0.5 * ext.width == pytest.approx(1e3 * r)
        # the mesh: its triangles, projected
        poly = collections["obstacle-3"]
        assert isinstance(poly, PolyCollection)
        verts = 1e3 * np.asarray(mesh["mesh"]["vertices_m"])
        paths = poly.get_paths()
        assert len(paths) == len(mesh["mesh"]["triangles"])
        for path, tri in zip(paths, mesh["mesh"]["triangles"], strict=True):
            np.testing.assert_allclose(path.vertices[:3], verts[tri][:, [h, v]])


def test_the_magnetisation_arrows_follow_the_link_frames_and_the_fields_the_steps(
        case: tuple[dict[str, Any], dict[str, Any], int]) -> None:
    rq, rs, links_per_segment = case
    fig = plot.insertion(rs, request=rq)
    last = rs["shapes"][-1]
    world = _world_moments(last, rs["magnetization"], links_per_segment)
    assert sorted(world) == [1, 2, 3, 4]
    for gid, (h, v) in VIEWS.items():
        ax = _axes(fig)[gid]
        lengths = []
        for s, mu in world.items():
            drawn = _arrow(ax, f"magnetization-segment-{s}")
            unit = mu / np.linalg.norm(mu)
            # the projection of one fixed 3-D length along the moment
            scale = np.linalg.norm(drawn) / max(np.linalg.norm(unit[[h, v]]), 1e-12)
            np.testing.assert_allclose(drawn, scale * unit[[h, v]], atol=1e-9)
            lengths.append(scale)
        assert np.ptp(lengths) < 1e-9
        # each step's field from its tip, projected, one scale [mm/T] for all
        scales = []
        for f in rs["fields"]:
            drawn = _arrow(ax, f"field-step-{f['step']}")
            b = np.asarray(f["vector_t"])
            scale = np.linalg.norm(drawn) / np.linalg.norm(b[[h, v]])
            np.testing.assert_allclose(drawn, scale * b[[h, v]], atol=1e-9)
            scales.append(scale)
        assert np.ptp(scales) < 1e-6 * scales[0]
        # the contact of the last step, at the link's middle
        (link,) = [c["link"] for c in last["contacts"]]
        p = 1e3 * np.asarray(last["points_m"])
        np.testing.assert_allclose(np.column_stack(_line(ax, "contacts").get_data())[0],
                                   (0.5 * (p[link - 1] + p[link]))[[h, v]])


def test_the_3d_actuation_figure_gives_the_components_currents_and_magnet_paths() -> None:
    rq, rs = response3d("coils")
    fig = plot.actuation(rs, request=rq)
    ax_b, ax_components, _, ax_cmd = fig.axes
    steps = [f["step"] for f in rs["fields"]]
    for i, axis in enumerate("xyz"):
        line = _line(ax_components, f"field-{axis}")
        np.testing.assert_allclose(line.get_data(), [steps, [1e3 * f["vector_t"][i]
                                                             for f in rs["fields"]]])
    # the limit binds at every link: the largest |B(c_j)| per step, from the shapes
    largest = [1e3 * np.linalg.norm(s["field_at_links_t"], axis=1).max() for s in rs["shapes"]]
    np.testing.assert_allclose(_line(ax_b, "field-max-over-links").get_data()[1], largest)
    for c in range(6):
        line = _line(ax_cmd, f"current-coil-{c + 1}")
        np.testing.assert_allclose(line.get_data()[1],
                                   [cmd["currents_a"][c] for cmd in rs["actuation_commands"]])
    assert {ln.get_ydata()[0] for ln in ax_cmd.get_lines() if ln.get_gid() == "current-limit"} \
        == {20.0, -20.0}

    rq, rs = response3d("magnets")
    fig = plot.actuation(rs, request=rq)
    ax_cmd = fig.axes[3]
    for i in range(2):
        for k, axis in enumerate("xyz"):
            line = _line(ax_cmd, f"magnet-{i + 1}-{axis}")
            np.testing.assert_allclose(line.get_data()[1], [
                1e3 * c["magnets"][i]["position_m"][k] for c in rs["actuation_commands"]])


def test_a_builtin_actuator_named_in_the_request_gets_its_current_bounds() -> None:
    """A request naming a built-in actuator carries no bound itself: the listing of the
    built-in ones (GET /v1/actuators, here the service's own) gives it; without the listing
    the panel says the bounds are missing instead of leaving them out silently."""
    from service.convert import builtin_actuators

    listing = builtin_actuators()
    (eight,) = [a for a in listing if a.name == "eight_coil"]
    bound = eight.source.max_current_a
    assert bound is not None and bound > 0.0
    rq, rs = response3d("coils")
    rq = {**rq, "actuation": {**rq["actuation"],
                              "source": {"kind": "builtin", "name": "eight_coil"}}}
    for actuators in (listing, [a.model_dump(mode="json") for a in listing]):
        ax_cmd = plot.actuation(rs, request=rq, actuators=actuators).axes[3]
        limits = {ln.get_ydata()[0] for ln in ax_cmd.get_lines()
                  if ln.get_gid() == "current-limit"}
        assert limits == {bound, -bound}
    ax_cmd = plot.actuation(rs, request=rq).axes[3]
    assert not [ln for ln in ax_cmd.get_lines() if ln.get_gid() == "current-limit"]
    (note,) = [t for t in ax_cmd.texts if t.get_gid() == "current-limit-unknown"]
    assert "eight_coil" in note.get_text() and "actuators=" in note.get_text()


def test_a_planar_result_still_gets_the_planar_figures(design_result_json: dict[str, Any]) -> None:
    fig = plot.insertion(design_result_json)
    assert not any(ax.get_gid() for ax in fig.axes)  # no 3-D views
    fig = plot.actuation(design_result_json)
    assert [ax.get_title() for ax in fig.axes] == ["field magnitude",
                                                   "field direction (world frame)",
                                                   "magnetisation direction"]


def test_3d_files_are_written(tmp_path: Path) -> None:
    rq, rs = response3d("magnets")
    for suffix in (".png", ".svg"):
        plot.insertion(rs, tmp_path / f"a{suffix}", request=rq, dpi=40)
        assert (tmp_path / f"a{suffix}").stat().st_size > 1000
    plot.actuation(rs, tmp_path / "b.png", request=rq, dpi=40)
    plot.animation(rs, tmp_path / "c.gif", request=rq, dpi=30)
    with Image.open(tmp_path / "c.gif") as gif:
        assert gif.n_frames == len(rs["shapes"])


def test_the_tip_driven_baseline_is_drawn_in_every_projection() -> None:
    rq, rs = response3d("uniform")
    final = rs["baseline"]["shapes"][-1]
    mm = 1e3 * np.asarray(final["points_m"])
    fig = plot.insertion(rs, request=rq)
    for gid, (h, v) in VIEWS.items():
        ax = _axes(fig)[gid]
        line = _line(ax, f"baseline-step-{final['step']}")
        np.testing.assert_allclose(np.column_stack(line.get_data()), mm[:, [h, v]])
        (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
        assert np.all((x0 < mm[:, h]) & (mm[:, h] < x1) & (y0 < mm[:, v]) & (mm[:, v] < y1))
    fig = plot.insertion(rs, request=rq, show_baseline=False)
    assert not any((ln.get_gid() or "").startswith("baseline")
                   for ax in fig.axes for ln in ax.get_lines())


def test_a_3d_response_model_draws_like_its_dict() -> None:
    from api_schemas import DesignRequest, DesignResponse

    rq, rs = response3d("coils")
    from_dict = plot.insertion(rs, request=rq)
    from_model = plot.insertion(DesignResponse.model_validate(rs),
                                request=DesignRequest.model_validate(rq))
    for gid in VIEWS:
        a, b = _axes(from_dict)[gid], _axes(from_model)[gid]
        assert [ln.get_gid() for ln in a.get_lines()] == [ln.get_gid() for ln in b.get_lines()]
        for la, lb in zip(a.get_lines(), b.get_lines(), strict=True):
            np.testing.assert_allclose(np.column_stack(la.get_data()),
                                       np.column_stack(lb.get_data()))
