"""Desired path -> desired chain, obstacles and clearance, metrics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from solvers import (
    Environment,
    Obstacle,
    ProblemError,
    Tentacle,
    clearance,
    compute_metrics,
    desired_from_angles,
    desired_from_points,
)
from solvers.path import SegmentLimitError
from solvers.result import Shape


def test_circle_arc_path_gives_equal_joint_angles_on_the_arc() -> None:
    """Chords of length dl on a circle of radius R turn by 2 asin(dl / 2R) each."""
    R, dl = 0.08, 0.014
    # 56.5 mm of arc: four chords take 56.1 mm of it, the rest is within END_TOLERANCE
    s = np.linspace(0, 0.0565, 2000)
    # an arc starting at the origin tangent to (0, -1), bending towards +x
    pts = np.stack([R - R * np.cos(s / R), -R * np.sin(s / R)], axis=1)
    desired, t = desired_from_points(pts, Tentacle(), Environment())
    assert t.n_segments == 4 and desired.notes == () and desired.extension == 0.0
    turn = 2 * math.asin(dl / (2 * R))
    # the polyline of 2000 points is itself an approximation of the arc at ~1e-6
    np.testing.assert_allclose(desired.joint_angles[1:], turn, rtol=1e-5)
    assert desired.joint_angles[0] == pytest.approx(turn / 2, rel=1e-5)
    # every joint lies on the circle, consecutive joints exactly dl apart
    P = desired.points
    np.testing.assert_allclose(np.linalg.norm(P - [R, 0.0], axis=1), R, rtol=1e-7)
    np.testing.assert_allclose(np.linalg.norm(np.diff(P, axis=0), axis=1), dl, rtol=1e-9)


def test_angles_round_trip_through_points() -> None:
    q = np.radians([5.0, -8.0, 12.0])
    d1, _t = desired_from_angles(q, Tentacle(), Environment())
    d2, _ = desired_from_points(d1.points, Tentacle(), Environment(), n_segments=3)
    np.testing.assert_allclose(d2.joint_angles, q, atol=1e-9)


@pytest.mark.parametrize(
    ("points", "where"),
    [
        ([[0, 0], [0, -0.01]], ("path", "points_m")),  # shorter than one segment
        ([[0.001, 0], [0, -0.05]], ("path", "points_m", 0)),  # not at the insertion point
        ([[0, 0], [0, float("nan")]], ("path", "points_m", 1)),
        ([[0, 0]], ("path", "points_m")),
        ([[0, 0], [0, 0], [0, 0]], ("path", "points_m")),  # no length, no direction
        ([[0, 0, 0], [1, 1, 1]], ("path", "points_m")),
    ],
)
def test_bad_paths_say_what_and_where(points, where) -> None:
    with pytest.raises(ProblemError) as info:
        desired_from_points(points, Tentacle(), Environment())
    assert info.value.location == where


def test_too_many_segments_for_the_path_is_an_error() -> None:
    with pytest.raises(ProblemError) as info:
        desired_from_points([[0, 0], [0, -0.03]], Tentacle(), Environment(), n_segments=3)
    assert info.value.location == ("tentacle", "n_segments")


def _line(length_m: float) -> list[list[float]]:
    return [[0.0, 0.0], [0.0, -length_m]]


def test_a_path_between_whole_segments_is_followed_to_its_end_and_extended_straight() -> None:
    # 50 mm is 3.57 segments: four, the last 6 mm of the chain straight on past the end
    desired, t = desired_from_points(_line(0.050), Tentacle(), Environment())
    assert t.n_segments == 4
    assert desired.extension == pytest.approx(0.006, abs=1e-12)
    np.testing.assert_allclose(desired.points[-1], [0.0, -0.056], atol=1e-12)
    (note,) = desired.notes
    assert "50.0 mm" in note and "6.0 mm straight on" in note
    assert "tentacle.n_segments = 3 would stop 8.0 mm short" in note


def test_the_extension_continues_along_the_paths_final_direction() -> None:
    # 28 mm down, then 8 mm towards +x: the third segment's joint lies on the +x ray
    points = [[0.0, 0.0], [0.0, -0.028], [0.008, -0.028]]
    desired, t = desired_from_points(points, Tentacle(), Environment())
    assert t.n_segments == 3
    tip = desired.points[-1]
    assert tip[1] == pytest.approx(-0.028, abs=1e-12) and tip[0] == pytest.approx(0.014)
    assert desired.extension == pytest.approx(0.006, abs=1e-12)


def test_extension_with_several_links_per_segment() -> None:
    desired, t = desired_from_points(_line(0.050), Tentacle(links_per_segment=2), Environment())
    assert t.n_segments == 4 and len(desired.points) == 9
    np.testing.assert_allclose(np.diff(desired.points[:, 1]), -0.007, atol=1e-12)


def test_given_n_segments_shorter_than_the_path_say_how_much_is_not_followed() -> None:
    desired, t = desired_from_points(_line(0.050), Tentacle(), Environment(), n_segments=3)
    assert t.n_segments == 3 and desired.extension == 0.0
    (note,) = desired.notes
    assert note.startswith("3 segments follow the first 42.0 mm of the 50.0 mm path")
    assert "last 8.0 mm" in note and "not followed" in note and "4 segments would" in note


@pytest.mark.parametrize(("length_m", "n_segments"), [(0.057, None), (0.057, 4), (0.0559, 4),
                                                       (0.0559, None), (0.0139, None)])
def test_a_remainder_within_a_tenth_of_a_segment_is_the_paths_end(length_m, n_segments) -> None:
    desired, t = desired_from_points(_line(length_m), Tentacle(), Environment(),
                                     n_segments=n_segments)
    assert t.n_segments == round(length_m / 0.014)
    assert desired.notes == ()
    assert desired.extension < 0.1 * 0.014


def test_a_path_needing_more_segments_than_allowed_is_a_segment_limit_error() -> None:
    with pytest.raises(SegmentLimitError) as info:
        desired_from_points(_line(0.2), Tentacle(), Environment(), max_segments=10)
    assert info.value.location == ("path", "points_m")
    assert "at least 15 segments" in str(info.value) and "at most 10" in str(info.value)
    assert "metres" in str(info.value)
    # with n_segments given the same path is designed, and the rest reported
    desired, t = desired_from_points(_line(0.2), Tentacle(), Environment(), n_segments=4,
                                     max_segments=10)
    assert t.n_segments == 4 and "more than 10 segments" in desired.notes[0]


def test_clearance_of_a_capsule_to_a_circle() -> None:
    pts = np.array([[0.0, 0.0], [0.0, -0.014]])
    obs = [Obstacle((0.004, -0.007), 0.002), Obstacle((0.0, -0.0165), 0.001)]
    c, contacts = clearance(pts, 0.001, obs)
    # first: 4 mm to the axis - 1 mm tentacle - 2 mm obstacle = 1 mm; second: 2.5 - 1 - 1
    assert c == pytest.approx(0.0005)
    assert contacts == ()
    c2, contacts2 = clearance(pts, 0.001, [Obstacle((0.0025, -0.007), 0.002)])
    assert c2 == pytest.approx(-0.0005)
    assert [(ct.obstacle, ct.link) for ct in contacts2] == [(0, 1)]
    assert clearance(pts, 0.001, [])[0] == math.inf


def _shape(step: int, points: np.ndarray) -> Shape:
    return Shape(
        step=step,
        joint_angles=np.zeros(step),
        points=points,
        stable=True,
        min_hessian_eigenvalue=1.0,
        snap_through=False,
    )


def test_metrics_follow_the_papers_definitions() -> None:
    """A predicted chain shifted by (dx, dy) everywhere has every error equal to the shift."""
    q = np.radians([4.0, -3.0])
    desired, t = desired_from_angles(q, Tentacle(), Environment())
    shift = np.array([0.0003, -0.0004])
    shapes = [_shape(k, desired.points[: k + 1] + shift) for k in (1, 2)]
    m = compute_metrics(shapes, desired, t, residual_norm=2 * t.reference_stiffness)
    assert m.tip_rms_x == pytest.approx(3e-4)
    assert m.shape_rms_x == pytest.approx(3e-4)
    assert m.final_tip_x == pytest.approx(3e-4)
    assert m.shape_rms == pytest.approx(5e-4)
    assert m.final_tip == pytest.approx(5e-4)
    assert m.residual_relative == pytest.approx(2.0)
    # only the tip of step 2 off by 1 mm in x: tip RMS over T = 2 steps is 1/sqrt(2) mm
    P2 = desired.points[:3].copy()
    P2[2, 0] += 0.001
    shapes = [_shape(1, desired.points[:2]), _shape(2, P2)]
    m = compute_metrics(shapes, desired, t, 0.0)
    assert m.tip_rms_x == pytest.approx(0.001 / math.sqrt(2))
    # centres: only the second link's centre moves, by 0.5 mm, out of 3 centres
    assert m.shape_rms_x == pytest.approx(math.sqrt(0.0005**2 / 3))
