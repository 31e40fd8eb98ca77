"""Design over permanent-magnet poses in 3-D (solvers/poses.py with a SpatialEnvironment).

Truths independent of the code under test: central differences (of magpylib objects built
here from the magnets' description, of the 3-D field load, of the 3-D insertion itself);
distances, moves and turns measured directly from the returned poses (scipy rotations, a
cylinder's surface distance by hand); the insertion re-simulated with the returned poses;
the claimed link fields against magpylib objects at the claimed centres.
"""

from __future__ import annotations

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
from solvers.design import design
from solvers.errors import ProblemError
from solvers.fieldload import SpatialFieldLoad
from solvers.forward import insert
from solvers.metrics import desired_shape_points
from solvers.model import Tentacle
from solvers.path import desired_from_points
from solvers.problem import DesignOptions, DesignProblem
from solvers.spatial import SpatialChain, SpatialEnvironment

MAGNETS = builtin()["dual_magnet"][1]
MAX_FIELD = 0.01  # [T]
CHANGE = (0.005, 0.1)  # [m], [rad]: tight enough to bind in the design below




def _tilted() -> np.ndarray:
    """Two poses with axes out of the plane and off the workspace's centre height."""
    q0 = np.roll(Rotation.from_rotvec([0.4, 1.2, -0.3]).as_quat(), 1)
    q1 = np.roll(Rotation.from_rotvec([-0.9, -0.5, 0.7]).as_quat(), 1)
    return np.array([[0.12, -0.03, 0.02, *q0], [-0.14, -0.06, -0.015, *q1]])


@pytest.fixture(scope="module")
def case():
    env = SpatialEnvironment()
    t = Tentacle(n_segments=2)
    pts = np.array([[0.0, 0.0, 0.0], [0.001, -0.014, 0.001], [0.003, -0.028, 0.003]])
    desired, t = desired_from_points(pts, t, env)
    return t, env, desired


@pytest.fixture(scope="module")
def designed(case):
    t, env, desired = case
    problem = DesignProblem(tentacle=t, environment=env, desired=desired, max_field=MAX_FIELD,
                            source=MAGNETS, max_pose_change=CHANGE)
    return problem, design(problem, DesignOptions(starts=1, seed=0, max_iterations=20,
                                                  time_limit_s=600))


def _check_poses(tentacle, cmds, shapes_points, limits):
    """Every limit measured from the poses, at 9 points per link sampled here."""
    s = np.linspace(0.0, 1.0, 9)
    sampled = [(np.asarray(p)[:-1, None] * (1 - s)[None, :, None]
                + np.asarray(p)[1:, None] * s[None, :, None]).reshape(-1, 3)
               for p in shapes_points]
    check_pose_limits(MAGNETS, tentacle.radius, cmds, sampled, limits)


def test_the_3d_field_pose_jacobian_matches_central_differences():
    cmd = _tilted()
    pts = np.column_stack([np.linspace(-0.01, 0.01, 5), np.linspace(0, -0.05, 5),
                           np.linspace(0.004, -0.006, 5)])
    JB, fa = poses._field_pose_jacobian(MAGNETS, cmd, pts, 3)
    assert JB.shape == (5, 3, 12)
    ref = magpylib_field(MAGNETS, cmd, pts)
    np.testing.assert_allclose(fa.field_t, ref, rtol=1e-10, atol=1e-14 * np.max(np.abs(ref)))
    for t in range(12):
        x = np.zeros(12)
        x[t] = 1e-6
        up = magpylib_field(MAGNETS, poses._retract_planar(MAGNETS, cmd, x, 3), pts)
        dn = magpylib_field(MAGNETS, poses._retract_planar(MAGNETS, cmd, -x, 3), pts)
        fd = (up - dn) / 2e-6
        scale = np.max(np.abs(fd))
        assert scale > 0
        np.testing.assert_allclose(JB[:, :, t], fd, atol=1e-5 * scale)


def test_the_3d_load_pose_jacobian_matches_central_differences(case):
    t, env, desired = case
    chain = SpatialChain.at_step(t, env, 2)
    R = chain.orientations(desired.at_step(2, t.links_per_segment))
    mu = np.array([[0.0, -1.0, 0.0], [0.6, 0.0, 0.8]]) * t.moment_magnitude
    cmd = _tilted()
    J = poses.spatial_load_pose_jacobian(chain, mu, MAGNETS, cmd, R)

    def g(c):
        return SpatialFieldLoad(chain, mu, MAGNETS, c).evaluate(R, hessian=False)[1].ravel()

    for i in range(12):
        x = np.zeros(12)
        x[i] = 1e-6
        fd = (g(poses._retract_planar(MAGNETS, cmd, x, 3))
              - g(poses._retract_planar(MAGNETS, cmd, -x, 3))) / 2e-6
        assert np.max(np.abs(fd)) > 0
        np.testing.assert_allclose(J[:, i], fd, atol=1e-4 * np.max(np.abs(fd)))


def test_the_3d_reached_sensitivity_is_the_insertions_finite_difference(designed):
    # the refinement's linearisation of step 2's reached link centres in step 2's poses,
    # against the 3-D insertion re-run with those poses moved either way
    problem, result = designed
    t, env, desired = problem.tentacle, problem.environment, problem.desired
    mu, cmds = result.magnetization, result.commands
    ins = insert(t, env, mu, cmds, source=MAGNETS)
    rows = poses._spatial_reached_rows(t, desired, MAGNETS, mu, cmds[1], ins.states[1])
    assert rows is not None
    _, J, _, _ = rows
    for i, h in enumerate([1e-5] * 3 + [1e-4] * 3 + [1e-5] * 3 + [1e-4] * 3):
        x = np.zeros(12)
        x[i] = h
        c = []
        for sgn in (1.0, -1.0):
            moved = cmds.copy()
            moved[1] = poses._retract_planar(MAGNETS, cmds[1], sgn * x, 3)
            c.append(insert(t, env, mu, moved, source=MAGNETS).shapes[1].centres.ravel())
        fd = (c[0] - c[1]) / (2 * h)
        assert np.max(np.abs(fd)) > 0
        np.testing.assert_allclose(J[:, i], fd, atol=2e-3 * np.max(np.abs(J)))


def test_3d_fitted_poses_make_the_asked_field_within_every_limit(case):
    t, _, desired = case
    fields = np.array([[0.002, -0.004, 0.002], [-0.003, -0.006, -0.001]])
    limits = poses.PoseLimits(max_field_t=MAX_FIELD, radius_m=t.radius,
                              max_position_change_m=0.01, max_angle_change_rad=0.3)
    cmds = poses.fit_poses(MAGNETS, t, desired, fields, limits)
    shapes = [desired_shape_points(desired, t, k) for k in (1, 2)]
    _check_poses(t, cmds, shapes, limits)
    assert poses.pose_violations(MAGNETS, cmds, shapes, limits) == []
    # step 1 is free: its 3-D field at the link centres matches the target closely
    c = 0.5 * (shapes[0][:-1] + shapes[0][1:])
    B = magpylib_field(MAGNETS, cmds[0], c)
    assert np.max(np.linalg.norm(B - fields[0], axis=1)) < 0.01 * np.linalg.norm(fields[0])
    # the out-of-plane component is matched, not only the in-plane ones
    assert abs(B[-1, 2] - fields[0, 2]) < 0.01 * abs(fields[0, 2])
    # step 2's field reverses: the bounded move and turn stop it short, at a bound
    moved = np.linalg.norm(cmds[1, :, :3] - cmds[0, :, :3], axis=1)
    turned = [poses.rotation_angle(cmds[0, i, 3:], cmds[1, i, 3:]) for i in range(2)]
    assert max(moved.max() / 0.01, max(turned) / 0.3) > 0.9


def test_a_3d_magnet_design_reaches_its_claims_from_outside(designed):
    problem, result = designed
    t = problem.tentacle
    assert result.commands is not None and result.commands.shape == (2, 2, 7)
    assert result.magnetization.shape == (2, 3)
    np.testing.assert_allclose(np.linalg.norm(result.magnetization, axis=1),
                               t.moment_magnitude, rtol=1e-9)
    # the claimed link fields = magpylib's at the claimed (3-D) centres, to 1 %
    for s in result.shapes:
        assert s.points.shape[1] == 3 and s.field_at_links.shape == (len(s.centres), 3)
        ref = magpylib_field(MAGNETS, result.commands[s.step - 1], s.centres)
        rel = np.linalg.norm(s.field_at_links - ref, axis=1) / np.linalg.norm(ref, axis=1)
        assert rel.max() < 0.01
        np.testing.assert_allclose(result.fields[s.step - 1], s.field_at_links[-1])
        assert np.linalg.norm(ref, axis=1).max() <= MAX_FIELD * (1 + 1e-6)
    limits = poses.PoseLimits(max_field_t=MAX_FIELD, radius_m=t.radius,
                              max_position_change_m=CHANGE[0], max_angle_change_rad=CHANGE[1])
    _check_poses(t, result.commands, [s.points for s in result.shapes], limits)
    # the bounds bind here (the design is not trivially inside them)
    c = result.commands
    moved = np.linalg.norm(c[1, :, :3] - c[0, :, :3], axis=1)
    assert moved.max() > 0.9 * CHANGE[0]
    # the poses leave the plane: a 3-D design, not a planar one lifted
    assert np.abs(c[:, :, 2]).max() > 1e-4 or np.abs(
        [Rotation.from_quat(np.roll(q, -1)).as_matrix()[2, 2] for q in c.reshape(-1, 7)[:, 3:]]
    ).max() > 1e-3
    again = insert(t, problem.environment, result.magnetization, result.commands,
                   source=MAGNETS).shapes
    for claimed, redone in zip(result.shapes, again, strict=True):
        np.testing.assert_allclose(redone.points, claimed.points, atol=1e-5)
        assert redone.stable
    assert result.assessment.admissible
    # closer than the best the uniform field's poses made before the refinement
    assert result.metrics.shape_rms < 0.2e-3
    assert any("magnet poses in 3-D" in w for w in result.warnings)


def test_a_3d_pose_design_still_refuses_refine_on_rod(designed):
    problem, _ = designed
    with pytest.raises(ProblemError, match="refine_on_rod") as info:
        design(replace(problem), DesignOptions(starts=1, refine_on_rod=True))
    assert info.value.location == ("solver", "refine_on_rod")


def test_a_3d_design_of_a_planar_path_is_no_worse_than_the_planar_one_lifted():
    # DESIGN §8: the planar pose design of the same path (a 2-D request), its moments given a
    # zero z component and its poses kept, inserted in 3-D here; the 3-D design through
    # design() must be at least as close where that lifted design is admissible in 3-D
    from solvers.metrics import compute_metrics
    from solvers.model import Environment

    pts2 = np.array([[0.0, 0.0], [0.002, -0.0139], [0.005, -0.0277]])
    opts = DesignOptions(starts=1, seed=0, max_iterations=20, time_limit_s=600)
    env3 = SpatialEnvironment()
    t = Tentacle(n_segments=2)
    d3, t3 = desired_from_points(np.column_stack([pts2, np.zeros(3)]), t, env3)
    d2, t2 = desired_from_points(pts2, t, Environment())
    planar = design(DesignProblem(tentacle=t2, environment=Environment(), desired=d2,
                                  max_field=MAX_FIELD, source=MAGNETS), opts)
    mu3 = np.column_stack([planar.magnetization, np.zeros(2)])
    lifted = insert(t3, env3, mu3, planar.commands, source=MAGNETS).shapes
    rms_lifted = compute_metrics(lifted, d3, t3, 0.0).shape_rms
    assert all(s.stable and not s.snap_through for s in lifted)
    spatial = design(DesignProblem(tentacle=t3, environment=env3, desired=d3,
                                   max_field=MAX_FIELD, source=MAGNETS), opts)
    assert spatial.assessment.admissible
    assert spatial.metrics.shape_rms <= rms_lifted * (1 + 1e-9)
    assert spatial.magnetization.shape == (2, 3) and spatial.commands.shape == (2, 2, 7)


def test_the_off_plane_shift_moves_every_magnet_along_z_within_its_box():
    cmds = np.stack([_tilted(), _tilted()])
    cmds[1, :, :3] += [0.004, -0.003, 0.0]
    up = poses._shifted_z(MAGNETS, cmds, 0.02)
    np.testing.assert_allclose(up[:, :, 2] - cmds[:, :, 2], 0.02)
    np.testing.assert_array_equal(up[:, :, :2], cmds[:, :, :2])
    np.testing.assert_array_equal(up[:, :, 3:], cmds[:, :, 3:])
    np.testing.assert_allclose(np.diff(up[:, :, :3], axis=0), np.diff(cmds[:, :, :3], axis=0))
    far = poses._shifted_z(MAGNETS, cmds, 1.0)  # far past the boxes' top: clipped to it
    for i, magnet in enumerate(MAGNETS.magnets):
        assert np.all(far[:, i, 2] == magnet.workspace_max_m[2])


def test_the_lift_started_from_the_3d_designs_planar_candidate_is_the_planar_request():
    # the 3-D pose design takes the planar uniform design from the 3-D uniform design's own
    # lifted planar candidate instead of designing it again: what it lifts must still be the
    # pose design a 2-D request of the same path gets (designed here in full, through
    # design()). Scenario B sent in 3-D (path and circles in z = 0), where the 3-D uniform
    # design lifts its planar one (on easier paths it reaches the path itself and lifts none)
    import time

    from api_schemas import DesignRequest
    from service import convert
    from solvers import load_scenario
    from solvers.lift import LIFTED

    body = {k: v for k, v in load_scenario("B").items()
            if k not in ("name", "title", "description")}
    body["actuation"] = {**body.get("actuation", {}),
                         "source": {"kind": "builtin", "name": "dual_magnet"}}
    body3 = {**body, "path": {**body["path"],
                              "points_m": [[*p, 0.0] for p in body["path"]["points_m"]]},
             "obstacles": [{**o, "center_m": [*o["center_m"], 0.0]}
                           for o in body.get("obstacles", [])]}
    caps = convert.SolverCaps(64, 1000, 600.0)
    problems, options = [], None
    for b in (body, body3):
        request = DesignRequest.model_validate(b)
        problems.append(convert.to_problem(request, max_segments=64))
        options = replace(convert.to_options(request.solver, caps)[0], time_limit_s=600)
    planar = design(problems[0], options)
    problem3 = problems[1]
    uniform3 = design(replace(problem3, source=None, max_pose_change=None), options)
    cand = next(c for c in uniform3.candidates if c.label == LIFTED)
    mu3, cmds = poses.lifted_pose_design(problem3, options, time.perf_counter() + 600,
                                         uniform=(cand.magnetization, cand.fields))
    # the planar uniform design inside the 3-D one is run with its certificate off, so its
    # fields may differ in the solver's last digits (B: the poses then by < 1e-7)
    C = problem3.tentacle.moment_magnitude
    np.testing.assert_allclose(mu3[:, :2], planar.magnetization, rtol=0, atol=1e-9 * C)
    np.testing.assert_array_equal(mu3[:, 2], 0.0)
    np.testing.assert_allclose(cmds[..., :3], planar.commands[..., :3], rtol=0, atol=1e-6)
    np.testing.assert_allclose(cmds[..., 3:], planar.commands[..., 3:], rtol=0, atol=1e-6)


def test_the_lift_hands_back_its_planar_design_so_the_planar_uniform_design_runs_once(
    monkeypatch,
):
    # where the lifted planar design is not admissible in 3-D (scenario D) it is not among
    # the 3-D uniform design's candidates; the planar pose design must still start from it
    # (solvers.lift.keeping_planar_designs) and not design the planar problem again.
    # "Not admissible in 3-D" is forced here by dropping the lifted candidate after it is
    # made; every uniform design made is counted, and the planar pose design's start is
    # compared with the planar design made afresh
    from solvers import commands, lift
    from solvers.model import Environment

    pts3 = np.array([[0.0, 0.0, 0.0], [0.002, -0.0139, 0.0], [0.005, -0.0277, 0.0]])
    env3 = SpatialEnvironment()
    d3, t3 = desired_from_points(pts3, Tentacle(n_segments=2), env3)
    # 1 mT: too little to hold this path exactly, so the 3-D design lifts its planar one
    problem = DesignProblem(tentacle=t3, environment=env3, desired=d3, max_field=0.001,
                            source=MAGNETS)
    opts = DesignOptions(starts=1, seed=0, max_iterations=20, time_limit_s=600)

    made: list[str] = []
    uniform_first = commands.uniform_first

    def counted(inner, options, progress=None):
        made.append("3-D" if isinstance(inner.environment, SpatialEnvironment) else "planar")
        return uniform_first(inner, options, progress)

    lifted_candidate = lift.lifted_candidate
    starts: list[tuple[object, np.ndarray, np.ndarray]] = []
    design_poses = poses.design_poses

    def spy(tentacle, environment, desired, source, **kw):
        starts.append((environment, *kw["uniform_design"]))
        return design_poses(tentacle, environment, desired, source, **kw)

    monkeypatch.setattr(commands, "uniform_first", counted)
    monkeypatch.setattr(lift, "lifted_candidate", lambda *a: (lifted_candidate(*a), None)[1])
    monkeypatch.setattr(poses, "design_poses", spy)
    res = design(problem, opts)
    assert res.commands.shape == (2, 2, 7)
    assert made == ["3-D"]  # the planar uniform design is not made a second time
    planar_starts = [s for s in starts if isinstance(s[0], Environment)]
    assert len(planar_starts) == 1  # ... and the planar pose design ran from the lift's
    afresh = design(lift.planar_problem(replace(problem, source=None)),
                    replace(opts, certificate=False))
    np.testing.assert_array_equal(planar_starts[0][1], afresh.magnetization)
    np.testing.assert_array_equal(planar_starts[0][2], afresh.fields)
