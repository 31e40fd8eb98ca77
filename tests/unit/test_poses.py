"""Design over permanent-magnet poses (solvers/poses.py).

Truths independent of the code under test: central differences of the field and of the field
load in the pose; the mirror symmetry of an axially magnetised cylinder about a plane holding
its axis (no field across that plane); the returned poses turned into fields by magpylib
objects built here from the magnets' description (not through solvers/_fields.py); distances,
moves and turns measured directly from the returned poses; the insertion re-simulated with
the returned poses.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np
import pytest
from magnet_truth import (  # tests/unit/: the magnets' independent field
    check_pose_limits,
    magpylib_field,
)
from scipy.spatial.transform import Rotation

from solvers import poses
from solvers.actuators import builtin
from solvers.chain import Chain
from solvers.design import design
from solvers.errors import ProblemError
from solvers.fieldload import PlanarFieldLoad
from solvers.forward import insert
from solvers.metrics import desired_shape_points
from solvers.model import Environment, Tentacle
from solvers.path import desired_from_angles
from solvers.problem import DesignOptions, DesignProblem

MAGNETS = builtin()["dual_magnet"][1]
MAX_FIELD = 0.01  # [T]




def _home(yaw0: float = 0.3, yaw1: float = 2.0) -> np.ndarray:
    return np.array(
        [
            [0.12, -0.03, 0.0, *poses._yaw_quat(yaw0)],
            [-0.14, -0.06, 0.0, *poses._yaw_quat(yaw1)],
        ]
    )


@pytest.fixture(scope="module")
def problem() -> DesignProblem:
    t = Tentacle(n_segments=2)
    desired, t = desired_from_angles(np.radians([4.0, -6.0]), t, Environment())
    return DesignProblem(
        tentacle=t, environment=Environment(), desired=desired, max_field=MAX_FIELD,
        source=MAGNETS,
    )


def test_yaw_orientation_points_the_axis_in_the_plane():
    for yaw in (0.0, 0.7, -2.5):
        R = Rotation.from_quat(np.roll(poses._yaw_quat(yaw), -1)).as_matrix()
        np.testing.assert_allclose(R[:, 2], [math.cos(yaw), math.sin(yaw), 0.0], atol=1e-15)
    q0, q1 = poses._yaw_quat(0.2), poses._yaw_quat(0.5)
    assert poses.yaw_between(q0, q1) == pytest.approx(0.3, abs=1e-12)
    assert poses.rotation_angle(q0, q1) == pytest.approx(0.3, abs=1e-7)


def test_a_magnet_in_the_plane_makes_no_field_across_it():
    # mirror symmetry: a cylinder at z = 0 with its axis in the plane
    pts = np.column_stack([np.linspace(-0.02, 0.02, 7), np.linspace(0, -0.06, 7), np.zeros(7)])
    B = magpylib_field(MAGNETS, _home(), pts)
    assert np.max(np.abs(B[:, 2])) < 1e-12 * np.max(np.abs(B))


def test_the_field_pose_jacobian_matches_central_differences():
    cmd = _home()
    pts = np.column_stack([np.linspace(-0.01, 0.01, 5), np.linspace(0, -0.05, 5), np.zeros(5)])
    JB, fa = poses._field_pose_jacobian(MAGNETS, cmd, pts)
    ref = magpylib_field(MAGNETS, cmd, pts)  # B_z is 0 by symmetry: round-off of |B| there
    np.testing.assert_allclose(fa.field_t, ref, rtol=1e-12, atol=1e-14 * np.max(np.abs(ref)))
    for t, h in enumerate([1e-6, 1e-6, 1e-6] * 2):
        x = np.zeros(6)
        x[t] = h
        up = magpylib_field(MAGNETS, poses._retract_planar(MAGNETS, cmd, x), pts)
        dn = magpylib_field(MAGNETS, poses._retract_planar(MAGNETS, cmd, -x), pts)
        fd = (up - dn) / (2 * h)
        scale = np.max(np.abs(fd))
        assert scale > 0
        np.testing.assert_allclose(JB[:, :, t], fd, atol=1e-5 * scale)


def test_the_load_pose_jacobian_matches_central_differences(problem):
    chain = Chain.at_step(problem.tentacle, problem.environment, 2)
    theta = np.cumsum(problem.desired.at_step(2, problem.tentacle.links_per_segment))
    mu = np.array([[0.0, 0.02], [0.015, 0.01]]) * problem.tentacle.moment_magnitude / 0.02
    cmd = _home()
    d, p = chain.kinematics(theta)
    J = poses.load_pose_jacobian(chain, mu, MAGNETS, cmd, theta)

    def g(c):
        return PlanarFieldLoad(chain, mu, MAGNETS, c).evaluate(theta, d, p, hessian=False)[1]

    for t in range(6):
        x = np.zeros(6)
        x[t] = 1e-6
        fd = (g(poses._retract_planar(MAGNETS, cmd, x))
              - g(poses._retract_planar(MAGNETS, cmd, -x))) / 2e-6
        assert np.max(np.abs(fd)) > 0
        np.testing.assert_allclose(J[:, t], fd, atol=1e-4 * np.max(np.abs(fd)))


def _check_poses(problem, cmds, shapes_points, limits):
    """Every limit measured from the poses, at the clearance's own sample points."""
    check_pose_limits(MAGNETS, problem.tentacle.radius, cmds,
                      [poses.link_points(p) for p in shapes_points], limits)


def test_fitted_poses_make_the_asked_field_within_every_limit(problem):
    fields = np.array([[0.002, -0.004], [-0.003, -0.006]])
    limits = poses.PoseLimits(
        max_field_t=MAX_FIELD, radius_m=problem.tentacle.radius,
        max_position_change_m=0.01, max_angle_change_rad=0.3,
    )
    cmds = poses.fit_poses(MAGNETS, problem.tentacle, problem.desired, fields, limits)
    shapes = [desired_shape_points(problem.desired, problem.tentacle, k) for k in (1, 2)]
    _check_poses(problem, cmds, shapes, limits)
    assert poses.pose_violations(MAGNETS, cmds, shapes, limits) == []
    # step 1 is free: its field at the link centres matches the target closely
    c = 0.5 * (shapes[0][:-1] + shapes[0][1:])
    B = magpylib_field(MAGNETS, cmds[0], np.column_stack([c, np.zeros(len(c))]))
    assert np.max(np.linalg.norm(B[:, :2] - fields[0], axis=1)) < 0.05 * np.linalg.norm(fields[0])
    assert np.max(np.abs(B[:, 2])) < 1e-9  # poses stay in the plane


def test_a_magnet_design_reaches_its_claims_from_outside(problem):
    options = DesignOptions(starts=1, seed=0, max_iterations=20, time_limit_s=600)
    result = design(replace(problem, max_pose_change=(0.02, 0.5)), options)
    assert result.commands is not None and result.commands.shape == (2, 2, 7)
    # the claimed link fields = magpylib's at the claimed centres, to 1 %
    for s in result.shapes:
        c3 = np.column_stack([s.centres, np.zeros(len(s.centres))])
        ref = magpylib_field(MAGNETS, result.commands[s.step - 1], c3)
        rel = np.linalg.norm(s.field_at_links - ref[:, :2], axis=1) / np.linalg.norm(ref, axis=1)
        assert rel.max() < 0.01
        np.testing.assert_allclose(result.fields[s.step - 1], s.field_at_links[-1])
        assert np.linalg.norm(ref, axis=1).max() <= MAX_FIELD * (1 + 1e-6)
    limits = poses.PoseLimits(max_field_t=MAX_FIELD, radius_m=problem.tentacle.radius,
                              max_position_change_m=0.02, max_angle_change_rad=0.5)
    _check_poses(problem, result.commands, [s.points for s in result.shapes], limits)
    again = insert(problem.tentacle, problem.environment, result.magnetization,
                   result.commands, source=MAGNETS).shapes
    for claimed, redone in zip(result.shapes, again, strict=True):
        np.testing.assert_allclose(redone.points, claimed.points, atol=1e-5)
    assert result.assessment.admissible
    assert any(w.startswith("Designed for the permanent magnets") for w in result.warnings)


def test_what_is_not_designed_yet_is_refused(problem):
    with pytest.raises(ProblemError, match="refine_on_rod") as info:
        design(problem, DesignOptions(starts=1, refine_on_rod=True))
    assert info.value.location == ("solver", "refine_on_rod")


def test_pose_violations_names_each_broken_limit(problem):
    shape = desired_shape_points(problem.desired, problem.tentacle, 2)
    limits = poses.PoseLimits(max_field_t=MAX_FIELD, radius_m=problem.tentacle.radius,
                              max_position_change_m=0.01, max_angle_change_rad=0.2)
    first = _home()
    moved = first.copy()
    moved[0, 0] += 0.03  # 30 mm, over 10 mm
    moved[1, 3:] = poses._yaw_quat(2.5)  # 0.5 rad, over 0.2
    assert poses.pose_violations(MAGNETS, np.stack([first, first]), [shape, shape], limits) == []
    found = poses.pose_violations(MAGNETS, np.stack([first, moved]), [shape, shape], limits)
    assert any("magnet 0 moved 30.00 mm" in v for v in found)
    assert any("magnet 1 turned 28.65 deg" in v for v in found)
    # magnet 0 (a 40 mm cylinder) centred 30 mm from the path: outside its box (x >= 90 mm)
    # and its surface within 10 mm of the tentacle, under the 20 mm minimum
    close = first.copy()
    close[0, :3] = [0.03, -0.02, 0.0]
    found = poses.pose_violations(MAGNETS, close[None], [shape], limits)
    assert any("magnet 0 outside its workspace box" in v for v in found)
    assert any("magnet 0" in v and "from the tentacle" in v for v in found)


def test_past_its_deadline_a_pose_design_still_keeps_every_limit(problem):
    fields = np.array([[0.002, -0.004], [-0.003, -0.006]])
    mu = np.tile([0.0, problem.tentacle.moment_magnitude], (2, 1))
    res = poses.design_poses(
        problem.tentacle, problem.environment, problem.desired, MAGNETS,
        max_field_t=MAX_FIELD, uniform_design=(mu, fields), max_pose_change=(0.01, 0.3),
        deadline=0.0,  # long past
    )
    assert res.timed_out and "field fit" in res.cut and "refinement" in res.cut
    assert [c[0] for c in res.candidates] == ["the uniform design realised"]
    limits = poses.PoseLimits(max_field_t=MAX_FIELD, radius_m=problem.tentacle.radius,
                              max_position_change_m=0.01, max_angle_change_rad=0.3)
    _check_poses(problem, res.commands, [s.points for s in res.shapes], limits)


def test_an_insertion_that_runs_into_a_magnet_is_a_failed_candidate_not_a_crash(problem):
    # a magnet placed over the path: the links emerge inside it, so the insertion cannot
    # evaluate the field there; the design loop must score that candidate as failed (a
    # refinement proposal like this used to abort the whole design with a ProblemError)
    inside = _home()
    inside[0, :3] = [0.0, -0.02, 0.0]
    mu = np.tile([0.0, problem.tentacle.moment_magnitude], (2, 1))
    cmds = np.stack([inside, inside])
    with pytest.raises(ProblemError):
        insert(problem.tentacle, problem.environment, mu, cmds, source=MAGNETS)
    limits = poses.PoseLimits(max_field_t=MAX_FIELD, radius_m=problem.tentacle.radius)
    ins, rms, ok = poses._run(problem.tentacle, problem.environment, problem.desired, MAGNETS,
                              mu, cmds, limits, (), 0.0)
    assert ins is None and rms == math.inf and not ok
    _, rms_r, history, _, _ = poses.refine_poses(
        problem.tentacle, problem.environment, problem.desired, MAGNETS, mu, cmds, limits
    )
    assert rms_r == math.inf and history == (math.inf,)


def test_the_ramp_fit_follows_the_uniform_ramp_where_the_field_reverses(problem):
    # a field that reverses between the steps: the uniform insertion ramps it linearly
    # through zero; the plain fit only matches the steps' fields, the ramp fit also 1/3 and
    # 2/3 of the way. Judged at the half-way pose (a share neither fit uses), by magpylib
    # objects built here, at the step's desired link centres
    from solvers.fieldload import interpolate_command

    fields = np.array([[0.0015, -0.004], [-0.0015, 0.004]])
    limits = poses.PoseLimits(max_field_t=MAX_FIELD, radius_m=problem.tentacle.radius)
    shape = desired_shape_points(problem.desired, problem.tentacle, 2)
    c = 0.5 * (shape[:-1] + shape[1:])
    c3 = np.column_stack([c, np.zeros(len(c))])
    misfit = {}
    for ramps in (False, True):
        cmds = poses.fit_poses(MAGNETS, problem.tentacle, problem.desired, fields, limits,
                               ramps=ramps)
        half = interpolate_command(MAGNETS, cmds[0], cmds[1], 0.5)
        B = magpylib_field(MAGNETS, half, c3)[:, :2]
        misfit[ramps] = float(np.sqrt(np.mean(np.sum((B - fields.mean(axis=0)) ** 2, axis=1))))
        # and each step's own field still close to its target at the tip link
        B2 = magpylib_field(MAGNETS, cmds[1], c3)[-1, :2]
        assert np.linalg.norm(B2 - fields[1]) < 0.25 * np.linalg.norm(fields[1])
    assert misfit[True] < 0.5 * misfit[False], misfit


def test_the_bounded_restart_keeps_every_field_change_within_its_bound(problem):
    # the restart's uniform design: |B_{k+1} - B_k| <= share * max_field and |B_k| <=
    # max_field, measured on its fields here; none where the problem bounds the change as
    # tightly already or has nothing to change between
    opts = DesignOptions(starts=1, seed=0, max_iterations=20, time_limit_s=600)
    make = poses.bounded_uniform_design(problem, opts)
    mu, B = make()
    delta = poses.RESTART_FIELD_CHANGE_SHARE * MAX_FIELD
    assert np.linalg.norm(B[1] - B[0]) <= delta * (1 + 1e-6)
    assert np.linalg.norm(B, axis=1).max() <= MAX_FIELD * (1 + 1e-6)
    assert np.allclose(np.linalg.norm(mu, axis=1), problem.tentacle.moment_magnitude)
    assert poses.bounded_uniform_design(replace(problem, max_field_change=delta), opts) is None
    one = Tentacle(n_segments=1)
    d1, one = desired_from_angles(np.radians([4.0]), one, Environment())
    assert poses.bounded_uniform_design(replace(problem, tentacle=one, desired=d1), opts) is None
    assert poses.bounded_uniform_design(problem, opts, deadline=0.0)() is None  # past it
    # not begun with less than its share of the limit left (here 1 % of 600 s): cut, it
    # would take the refinement's time from the first start's best candidate
    soon = time.perf_counter() + 6.0
    assert poses.bounded_uniform_design(problem, opts, deadline=soon)() is None


def test_the_restart_runs_only_when_nothing_is_admissible_and_keeps_every_limit():
    from solvers.path import Obstacle

    # a path bent one way: on the module's (4, -6) degree path the coil design from the
    # uniform design is either of two (admissible 8.5 mm off the path, or snapping 1.9 mm
    # off) as its input moves by 0.3 mrad and 1 uT, so which exact uniform design the SCP
    # returns decided the admissible case; here it is admissible for every such input
    t = Tentacle(n_segments=2)
    desired, t = desired_from_angles(np.radians([4.0, 6.0]), t, Environment())
    problem = DesignProblem(tentacle=t, environment=Environment(), desired=desired,
                            max_field=MAX_FIELD, source=MAGNETS)
    opts = DesignOptions(starts=1, seed=0, max_iterations=20, time_limit_s=600)
    uni = design(replace(problem, source=None), opts)
    calls: list[int] = []
    other = (uni.magnetization, np.array([[0.001, -0.003], [0.0015, -0.004]]))

    def restart():
        calls.append(1)
        return other

    kw = {"max_field_t": MAX_FIELD, "uniform_design": (uni.magnetization, uni.fields),
          "refine": 1}
    args = (problem.tentacle, problem.environment, problem.desired, MAGNETS)
    plain = poses.design_poses(*args, **kw)
    assert plain.assessment.admissible
    again = poses.design_poses(*args, **kw, restart=restart)
    assert calls == []  # an admissible candidate from the first start: never called
    np.testing.assert_array_equal(again.commands, plain.commands)
    # a small circle 30 mm aside and a clearance of 100 mm to keep from it: no shape keeps
    # it, so nothing is admissible; the restart runs only where the field reverses between
    # the steps, and its candidates are then judged too
    aside = (Obstacle(center=(0.03, -0.01), radius=0.001),)
    assert not poses.reverses(uni.fields)
    blocked = poses.design_poses(*args, **kw, obstacles=aside, min_clearance=0.1,
                                 restart=restart)
    assert calls == [] and not blocked.assessment.admissible
    reversing = np.array([[0.0015, -0.004], [-0.0015, 0.004]])
    assert poses.reverses(reversing)
    kw["uniform_design"] = (uni.magnetization, reversing)
    res = poses.design_poses(*args, **kw, obstacles=aside, min_clearance=0.1, restart=restart)
    assert calls == [1]
    labels = [c[0] for c in res.candidates]
    # the restart's ramp fit (its plain fit only where that one snaps: tests/unit/
    # test_poses_restart.py has the order)
    assert any(lab.startswith(poses.BOUNDED) for lab in labels)
    assert not res.assessment.admissible
    # whichever candidate won: its poses keep every limit, its fields are magpylib's
    limits = poses.PoseLimits(max_field_t=MAX_FIELD, radius_m=problem.tentacle.radius)
    _check_poses(problem, res.commands, [s.points for s in res.shapes], limits)
    for s in res.shapes:
        c3 = np.column_stack([s.centres, np.zeros(len(s.centres))])
        ref = magpylib_field(MAGNETS, res.commands[s.step - 1], c3)
        rel = np.linalg.norm(s.field_at_links - ref[:, :2], axis=1) / np.linalg.norm(ref, axis=1)
        assert rel.max() < 0.01
