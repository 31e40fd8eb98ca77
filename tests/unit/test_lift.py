"""The planar design of a 3-D problem lying in z = 0, lifted to 3-D (solvers/lift.py)."""

from __future__ import annotations

import math

import numpy as np

from solvers import DesignProblem, Environment, design
from solvers.forward import insert
from solvers.geometry import Lumen, Sphere
from solvers.metrics import compute_metrics
from solvers.model import StiffnessRule, Tentacle
from solvers.path import Obstacle, desired_from_points
from solvers.spatial import SpatialEnvironment

SEGMENT = 0.014  # [m] the default segment length


def _smooth_path(seed: int, n: int) -> np.ndarray:
    """A smooth planar path of n segments from the origin along (0, -1) [m] (benchmarks/
    _paths.py's, 50 points per segment, the curvature a sum of three random sine modes)."""
    rng = np.random.default_rng(seed)
    length = n * SEGMENT
    s = np.linspace(0.0, length * 1.01, int(n * 50 * 1.01) + 1)
    u = s / length
    kappa = sum(rng.normal() * np.sin(math.pi * (m + 1) * u + rng.uniform(0, math.pi))
                for m in range(3))
    kappa = kappa / max(1e-9, float(np.max(np.abs(kappa)))) * math.radians(
        rng.uniform(4.0, 12.0)) / SEGMENT
    theta = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * np.diff(s))])
    d = np.stack([np.sin(theta), -np.cos(theta)], 1)
    return np.concatenate([[[0.0, 0.0]], np.cumsum(0.5 * (d[1:] + d[:-1]) * np.diff(s)[:, None],
                                                   0)]).round(9)


def _problems(seed: int, n: int, obstacles3=()):
    """(tentacle, planar problem, 3-D problem) of one planar path, as the service builds them
    (2 links per segment, consistent springs), the 3-D one from the path sent with z = 0."""
    p2 = _smooth_path(seed, n)
    p3 = np.hstack([p2, np.zeros((len(p2), 1))])
    t0 = Tentacle(n_segments=n, links_per_segment=2, stiffness_rule=StiffnessRule.CONSISTENT)
    env2, env3 = Environment(), SpatialEnvironment()
    d2, t = desired_from_points(p2, t0, env2, n_segments=n)
    d3, _ = desired_from_points(p3, t0, env3, n_segments=n)
    return (t, DesignProblem(tentacle=t, environment=env2, desired=d2, path=p2),
            DesignProblem(tentacle=t, environment=env3, desired=d3, path=p3,
                          obstacles=tuple(obstacles3)))


def _admissible(shapes) -> bool:
    return all(s.stable and not s.snap_through and s.converged for s in shapes)


def test_planar_problem_is_the_2d_problem_of_the_same_path() -> None:
    from solvers.lift import planar_problem

    _, p2, p3 = _problems(313, 4)
    pp = planar_problem(p3)
    assert pp is not None and isinstance(pp.environment, Environment)
    assert np.allclose(pp.desired.points, p2.desired.points, atol=1e-15)
    assert np.allclose(pp.desired.joint_angles, p2.desired.joint_angles, atol=1e-14)
    # a sphere centred in the plane is the circle of its radius
    _, _, p3s = _problems(313, 4, [Sphere((0.004, -0.02, 0.0), 0.001)])
    pps = planar_problem(p3s)
    assert pps is not None and pps.obstacles == (Obstacle((0.004, -0.02), 0.001),)
    # what the plane cannot hold exactly: no lift
    assert planar_problem(_problems(313, 4, [Sphere((0.004, -0.02, 0.001), 0.001)])[2]) is None
    lumen = Lumen(np.hstack([p2.path, np.zeros((len(p2.path), 1))])[::20], 0.003)
    assert planar_problem(_problems(313, 4, [lumen])[2]) is None
    bent = p3.path.copy()
    bent[:, 2] = 1e-3 * bent[:, 1] ** 2 / SEGMENT
    d3, _ = desired_from_points(bent, p3.tentacle, p3.environment, n_segments=4)
    from dataclasses import replace

    assert planar_problem(replace(p3, desired=d3, path=bent)) is None
    tilted = SpatialEnvironment(gravity=(0.0, -9.81, 0.5))
    assert planar_problem(replace(p3, environment=tilted)) is None
    assert planar_problem(p2) is None


def test_planar_path_in_3d_is_no_worse_than_its_planar_design_stable_in_3d(monkeypatch) -> None:
    """A planar path sent in 3-D whose planar design (designed in 2-D, lifted to z = 0) is
    stable in 3-D: the 3-D design, re-simulated by the 3-D insertion, is admissible and at
    least as close to the path (without the lift: 0.18 mm against the planar 0.042 mm)."""
    from solvers import lift

    monkeypatch.setattr(lift, "ENABLED", True)
    t, p2, p3 = _problems(313, 4)
    planar = design(p2)
    pad = np.zeros((t.n_segments, 1))
    lifted = insert(t, p3.environment, np.hstack([planar.magnetization, pad]),
                    np.hstack([planar.fields, pad])).shapes
    assert _admissible(lifted)  # the planar design is stable in 3-D
    rms_planar = compute_metrics(lifted, p3.desired, t, 0.0).shape_rms
    res = design(p3)
    again = insert(t, p3.environment, res.magnetization, res.fields).shapes
    assert _admissible(again)
    assert compute_metrics(again, p3.desired, t, 0.0).shape_rms <= rms_planar + 1e-9
    assert res.assessment.admissible


def test_only_a_lifted_design_that_follows_the_path_leaves_3d_starts_unpolished() -> None:
    """The pruning rule (lift.dominated): a 3-D start is skipped only when the lifted design
    follows the path (admissible, within FOLLOW_TOLERANCE) and the start is not ahead of it
    by (faulty steps, error); a lifted design that misses the path by more prunes nothing."""
    from types import SimpleNamespace

    from solvers.assessment import FOLLOW_TOLERANCE as F
    from solvers.lift import dominated

    def run(bad: int, rms: float) -> SimpleNamespace:
        return SimpleNamespace(bad=bad, rms=rms, key=(bad, rms))

    near = run(0, 0.3 * F)
    assert dominated((0, 0.5 * F), near) and dominated((1, 0.1 * F), near)
    assert not dominated((0, 0.2 * F), near)
    far = run(0, 2.0 * F)
    assert not dominated((0, 5.0 * F), far) and not dominated((3, 9.0 * F), far)
    assert not dominated((0, 0.5 * F), run(1, 0.3 * F))  # (never a candidate: not admissible)
