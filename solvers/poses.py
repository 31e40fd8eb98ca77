"""Design over the poses of arm-held permanent magnets (planar and 3-D; DESIGN.md §8, §9).

The command of a `sources.PermanentMagnets` source is each magnet's pose per step. A planar
request is solved in the plane z = 0; its magnets are moved *in* that plane: each keeps its
height z and turns only about the world z axis (a yaw), so a magnet whose axis lies in the
plane at z = 0 makes, by the mirror symmetry of an axially magnetised body about a plane
holding its axis, no out-of-plane field at the tentacle. The design variables per magnet are
the planar part ``(dx, dy, wz)`` of the source's tangent step ``(dx, dy, dz, wx, wy, wz)``.
A 3-D request (a `spatial.SpatialEnvironment`) runs the same pipeline on the 3-D chain over
the whole step (`_dof`): all three field components are fitted, the turn between steps is
the relative rotation's angle (linearised with SO(3)'s left Jacobian, re-checked exactly),
the moments are (n, 3) and the refinement linearises the 3-D equilibria through the
`fieldload.SpatialFieldLoad`. A 3-D problem lying in z = 0 also gets the planar pose design
lifted as a candidate (`lifted_pose_design`).

Pipeline (`design_poses`), started from the uniform-field design (mu, B_k per step):

1. **Field fit** (`fit_poses`): per step in insertion order, the poses whose field at the
   desired shape's link centres is closest, in least squares, to the uniform design's field
   ``B_k``: Gauss-Newton with a trust region on the linearised field (`command_jacobian`,
   exact given magpylib's B and its differenced G and H), each subproblem convex (CLARABEL):
   the workspace box (exact), every magnet's surface at least ``min_distance_m`` from the
   tentacle's surface (the signed distance to points along every link, linearised; the
   step is kept only if the exact distance holds), ``|B| <= max_field_t`` at every link
   centre (linearised, re-checked), and the step-to-step limits to the previous step's poses
   (position: a cone, exact; yaw: a box, exact for rotations about one axis). Step 1's
   start is the best of a grid of symmetric and opposed placements either side.
   A second fit (``ramps=True``) also matches the field at 1/3 and 2/3 of every step's ramp
   (the poses interpolated as the insertion does) to the uniform design's linear ramp,
   when the plain fit's insertion snaps through; both are inserted, the better goes on.
2. **Magnetisation** at the better fit's poses: the torque residual at the desired shapes
   is linear in mu (the field and its gradient at the fixed link centres are fixed), so one
   convex least squares with ``|mu_s| <= C`` gives a second candidate (scaled to ``C``).
0. **Restart first** (planar requests, `bounded_uniform_design`): where the uniform
   design's field reverses between steps (`reverses`), the uniform design is made again
   with the field-change bound ``|B_{k+1} - B_k| <= 0.5 max_field`` and 1-2 run from it
   first (the ramp fit first, the plain one where it snaps; labelled `BOUNDED`): two
   magnets cannot ramp a field through zero as the uniform insertion does (scenario E).
   They replace steps 1-2 from the given uniform design, which run only where the restart
   gave no candidate. Where the field does not reverse, the restart is never made.
3. **Refinement on the reached shapes** (`refine_poses`): Gauss-Newton over the poses at
   fixed mu. At step k's reached equilibrium the implicit function theorem gives
   ``dtheta/d delta = -H^-1 dg/d delta``; ``dg/d delta`` is the field load's gradient with
   (B, G) replaced by the pose Jacobian's columns (the load is linear in them). The same
   constraints as the fit, at the reached shape; a round is kept when the re-run insertion's
   full-shape RMS drops and it stays admissible where it was; the rounds stop after two
   rejections in a row or a gain under 0.1 % of the RMS (each round costs an insertion).

Every candidate is inserted (forward.insert with the source) and assessed; the admissible
one closest to the path wins. SI units: positions [m], angles [rad], fields [T].
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass

import cvxpy as cp
import numpy as np

from . import _fields
from ._conic import ConicProgram
from .chain import Chain, suffix_sum
from .errors import ProblemError
from .fieldload import PlanarFieldLoad, SpatialFieldLoad, _lever_weights
from .model import Environment, FloatArray, Tentacle, perp
from .path import DesiredPath
from .sources import BoxLimit, FieldAtLinks, PermanentMagnets
from .spatial import SpatialEnvironment

__all__ = [
    "BOUNDED",
    "BOUNDED_MAGNETISATION",
    "LINK_SAMPLES",
    "RESTART_FIELD_CHANGE_SHARE",
    "PoseLimits",
    "bounded_uniform_design",
    "clearance_m",
    "design_poses",
    "fit_poses",
    "link_points",
    "load_pose_jacobian",
    "planar_start",
    "pose_violations",
    "refine_poses",
    "reverses",
    "yaw_between",
]

LINK_SAMPLES = 5  # points along each link (ends included) where the clearance is measured
FIELD_MARGIN = 1e-3  # [-] the linearised field cones aim this share below max_field_t
CLEARANCE_MARGIN_M = 2e-4  # [m] the linearised clearance aims this far beyond its minimum
PLANAR_DOF = (0, 1, 5)  # (dx, dy, wz) within a magnet's tangent step
SPATIAL_DOF = (0, 1, 2, 3, 4, 5)  # the whole step (dx, dy, dz, wx, wy, wz) in 3-D
ANGLE_MARGIN = 1e-2  # [-] the linearised 3-D turn limit aims this share below its bound
_MAGNETS_TAG = PermanentMagnets.__new__(PermanentMagnets)  # interpolate_command's pose rule


@dataclass(frozen=True, slots=True, kw_only=True)
class PoseLimits:
    """What every pose of a design must keep (besides each magnet's workspace box).

    max_field_t [T]: ``|B|`` at every link centre; radius_m [m]: the tentacle's radius (the
    clearance is magnet surface to tentacle surface); max_position_change_m [m] and
    max_angle_change_rad [rad]: DESIGN §9's ``max_pose_change`` between consecutive steps
    (None: unbounded).
    """

    max_field_t: float
    radius_m: float
    max_position_change_m: float | None = None
    max_angle_change_rad: float | None = None


# ============================================================================ geometry
def link_points(points: FloatArray, samples: int = LINK_SAMPLES) -> FloatArray:
    """Points (samples per link, 3) [m] along every link of a shape's joints (N+1, dim) (a
    planar shape lies in z = 0): where the clearance to the magnets is measured."""
    p = np.asarray(points, dtype=np.float64)
    s = np.linspace(0.0, 1.0, samples)
    pts = (p[:-1, None, :] * (1 - s)[None, :, None] + p[1:, None, :] * s[None, :, None]).reshape(
        -1, p.shape[1]
    )
    return _as3(pts)


def _as3(points: FloatArray) -> FloatArray:
    """Points (N, 3) [m]: planar points (N, 2) put in z = 0, 3-D points unchanged."""
    p = np.asarray(points, dtype=np.float64)
    return p if p.shape[1] == 3 else np.column_stack([p, np.zeros(len(p))])


def clearance_m(
    source: PermanentMagnets,
    command: FloatArray,
    points3: FloatArray,
    radius_m: float,
    dim: int = 2,
) -> tuple[FloatArray, FloatArray]:
    """Per magnet, the least distance [m] from its surface to the tentacle's surface over the
    points (M,), and its derivative in the design step (M, 3 M planar, 6 M in 3-D) (at the
    nearest point)."""
    d, J = source.surface_distance(command, points3)
    near = np.argmin(d, axis=1)
    M = source.n_magnets
    return d[np.arange(M), near] - radius_m, J[np.arange(M), near][:, _dof_index(M, dim)]


def _dof(dim: int) -> tuple[int, ...]:
    """Which entries of a magnet's tangent step (dx, dy, dz, wx, wy, wz) a design moves: in the
    plane (dx, dy, wz), in 3-D all six."""
    return PLANAR_DOF if dim == 2 else SPATIAL_DOF


def _dof_index(M: int, dim: int = 2) -> np.ndarray:
    return np.array([6 * k + i for k in range(M) for i in _dof(dim)])


def _planar_index(M: int) -> np.ndarray:
    return _dof_index(M, 2)


def _full_step(M: int, x: FloatArray, dim: int = 2) -> FloatArray:
    delta = np.zeros(6 * M)
    delta[_dof_index(M, dim)] = x
    return delta


def yaw_between(q0: FloatArray, q1: FloatArray) -> float:
    """The signed angle [rad] about world z of the rotation from q0 to q1 (R1 R0^T), and
    ProblemError-free for any pair: the rotation's angle when its axis is not z."""
    R = _fields.quat_to_matrix(np.asarray(q1)) @ _fields.quat_to_matrix(np.asarray(q0)).T
    return math.atan2(R[1, 0] - R[0, 1], R[0, 0] + R[1, 1])


def rotation_angle(q0: FloatArray, q1: FloatArray) -> float:
    """The angle [rad] of the shortest rotation from q0 to q1 (unit quaternions)."""
    a = np.asarray(q0, dtype=np.float64)
    b = np.asarray(q1, dtype=np.float64)
    dot = abs(float(a @ b)) / (np.linalg.norm(a) * np.linalg.norm(b))
    return 2.0 * math.acos(min(1.0, dot))


def pose_violations(
    source: PermanentMagnets,
    commands: FloatArray,
    shapes_points: list[FloatArray],
    limits: PoseLimits,
) -> list[str]:
    """What a sequence of poses (n, M, 7) breaks, in words (empty: every pose keeps its
    workspace box, its clearance to the shape of its step (joints (N+1, dim) each) and the
    step-to-step limits). The field limit is the assessment's (at the reached shapes)."""
    out: list[str] = []
    cmds = np.asarray(commands, dtype=np.float64)
    for k, cmd in enumerate(cmds):
        for i, m in enumerate(source.magnets):
            if m.workspace_min_m is not None:
                lo = np.asarray(m.workspace_min_m) - 1e-9
                hi = np.asarray(m.workspace_max_m) + 1e-9
                if np.any(cmd[i, :3] < lo) or np.any(cmd[i, :3] > hi):
                    out.append(f"step {k + 1}: magnet {i} outside its workspace box")
        gap, _ = clearance_m(source, cmd, link_points(shapes_points[k]), limits.radius_m)
        for i, m in enumerate(source.magnets):
            if gap[i] < m.min_distance_m - 1e-7:
                out.append(
                    f"step {k + 1}: magnet {i} {gap[i] * 1e3:.2f} mm from the tentacle "
                    f"(min_distance_m {m.min_distance_m * 1e3:.2f} mm)"
                )
        if k == 0:
            continue
        for i in range(source.n_magnets):
            dp = float(np.linalg.norm(cmd[i, :3] - cmds[k - 1, i, :3]))
            da = rotation_angle(cmds[k - 1, i, 3:], cmd[i, 3:])
            if limits.max_position_change_m is not None and dp > limits.max_position_change_m * (
                1 + 1e-6
            ):
                out.append(f"step {k + 1}: magnet {i} moved {dp * 1e3:.2f} mm")
            if limits.max_angle_change_rad is not None and da > limits.max_angle_change_rad * (
                1 + 1e-6
            ):
                out.append(f"step {k + 1}: magnet {i} turned {math.degrees(da):.2f} deg")
    return out



# ============================================================================ the subproblem
# A step's subproblem is a small convex program in the planar step x (3 M,), handed to
# Clarabel directly (`_conic.ConicProgram`): ``min ||e + J x||^2 + sum_i r_i x_i^2`` subject
# to linear rows and cones. (Built through cvxpy, each subproblem cost ~0.1-0.3 s of
# canonicalisation for a solve of ~1 ms: a third of a pose design's time.)
def _unit(n: int, i: int) -> FloatArray:
    e = np.zeros(n)
    e[i] = 1.0
    return e


def _least_squares(
    prob: ConicProgram, e: FloatArray, J: FloatArray, reg: FloatArray | None = None
) -> FloatArray | None:
    """The minimiser x of ``||e + J x||^2 + sum_i reg_i x_i^2`` under ``prob``'s constraints,
    or None when Clarabel finds none."""
    P = 2.0 * (J.T @ J + (np.diag(reg) if reg is not None else 0.0))
    return prob.solve(P, 2.0 * (J.T @ e))


# ============================================================================ the fit
def _b_only(source: PermanentMagnets, command: FloatArray, points3: FloatArray) -> FloatArray:
    """B (N, 3) [T] alone (no differenced derivatives): for scanning many starts cheaply.
    Unchecked: a point inside a magnet gets a finite number, and the clearance test that
    every caller applies rejects that placement."""
    poses = source._poses(command)
    return _fields.magnets_b(
        source._shapes, source._dims, source._remanences, poses[:, :3],
        _fields.quat_to_matrix(poses[:, 3:]), np.asarray(points3, dtype=np.float64),
    ).sum(axis=0)


def _yaw_quat(yaw: float) -> FloatArray:
    """The orientation whose magnet axis (local z) points along (cos yaw, sin yaw, 0)."""
    # first turn local z onto world x (+90 deg about y), then yaw about world z
    qy = np.array([math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0])
    qz = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
    w1, x1, y1, z1 = qz
    w2, x2, y2, z2 = qy
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def _axis_quat(u: FloatArray) -> FloatArray:
    """An orientation whose magnet axis (local z) points along the unit vector u: an axis in
    the plane z = 0 gets `_yaw_quat`'s (the planar designs' own), any other the shortest
    rotation from world z."""
    u = np.asarray(u, dtype=np.float64) / np.linalg.norm(u)
    if abs(u[2]) < 1e-12:
        return _yaw_quat(math.atan2(u[1], u[0]))
    axis = np.cross([0.0, 0.0, 1.0], u)
    s = np.linalg.norm(axis)
    angle = math.atan2(s, u[2])
    if s < 1e-12:  # along -z: half a turn about x
        return np.array([0.0, 1.0, 0.0, 0.0])
    return np.array([math.cos(angle / 2), *(math.sin(angle / 2) * axis / s)])


def _start_orientations(dim: int, n_yaw: int) -> list[FloatArray]:
    """Orientations a first step's placements try: ``n_yaw`` yaws in the plane (the planar
    grid), and in 3-D also the axis along +-z and at +-45 deg elevation at four azimuths, so
    that a 3-D design starts from the planar placements as well as from ones out of the
    plane."""
    yaws = np.linspace(0.0, 2 * math.pi, n_yaw, endpoint=False)
    out = [_yaw_quat(y) for y in yaws]
    if dim == 3:
        r = math.sqrt(0.5)
        axes = [np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -1.0])]
        for a in np.linspace(0.0, 2 * math.pi, 4, endpoint=False):
            for z in (r, -r):
                axes.append(np.array([r * math.cos(a), r * math.sin(a), z]))
        out += [_axis_quat(u) for u in axes]
    return out


def planar_start(
    source: PermanentMagnets,
    centres: FloatArray,
    target: FloatArray,
    limits: PoseLimits,
    shape_points: FloatArray,
    *,
    n_yaw: int = 12,
) -> FloatArray:
    """Poses (M, 7) for a first step: each magnet at the height z = 0 (or its box's nearest
    height), level with the desired shape's mid-point in y, at one of three distances in its
    box; its axis in the plane at one of ``n_yaw`` yaws (in 3-D, also out of the plane:
    `_start_axes`). The placement (over all distance levels and axis combinations) whose
    field at ``centres`` (N, dim) is closest to ``target`` (dim,) [T] in least squares and
    which keeps the clearance and the field limit is returned (the closest of all when none
    keeps them). A 3-D request puts its magnets level with the path's mid-point in z."""
    M = source.n_magnets
    dim = np.asarray(centres).shape[1]
    c3 = _as3(centres)
    pts = link_points(shape_points)
    mid = np.mean(c3, axis=0)
    if dim == 2:
        mid[2] = 0.0
    base = []
    for i, m in enumerate(source.magnets):
        if m.workspace_min_m is not None:
            base.append((np.asarray(m.workspace_min_m), np.asarray(m.workspace_max_m)))
            continue
        # no box: 60-300 mm from the path's mid-point, alternately either side along x
        side = 1.0 if i % 2 == 0 else -1.0
        a, b = mid[0] + side * 0.06, mid[0] + side * 0.3
        base.append((np.array([min(a, b), mid[1] - 0.1, mid[2] - 0.1]),
                     np.array([max(a, b), mid[1] + 0.1, mid[2] + 0.1])))
    if M > 2:
        n_yaw = min(n_yaw, 6)  # the grid grows as n_yaw^M
    levels = (0.0, 0.35, 1.0)  # the share of the way from the nearest face to the farthest
    # more than two magnets: the in-plane grid only (the grid grows as its size^M)
    quats = _start_orientations(dim if M <= 2 else 2, n_yaw)
    n_ax = len(quats)
    bound = np.array([m.min_distance_m for m in source.magnets])
    best = (math.inf, None)
    best_any = (math.inf, None)
    for level in levels:
        pos = []
        for lo, hi in base:
            p = np.clip(mid, lo, hi)
            # along x: from the face nearest the tentacle towards the far one
            near_x = lo[0] if abs(lo[0] - mid[0]) < abs(hi[0] - mid[0]) else hi[0]
            far_x = hi[0] if near_x == lo[0] else lo[0]
            p[0] = near_x + level * (far_x - near_x)
            pos.append(p)
        # each magnet's field per yaw, once (the field of a placement is their sum)
        single = [
            [
                _b_only(
                    PermanentMagnets([source.magnets[i]]),
                    np.concatenate([pos[i], q])[None],
                    c3,
                )
                for q in quats
            ]
            for i in range(M)
        ]
        for combo in np.ndindex(*(n_ax,) * M):
            B = sum(single[i][combo[i]] for i in range(M))
            cost = float(np.sum((B[:, :dim] - target[None]) ** 2))
            if cost >= best_any[0] and cost >= best[0]:
                continue
            cmd = np.array([np.concatenate([pos[i], quats[combo[i]]]) for i in range(M)])
            if cost < best_any[0]:
                best_any = (cost, cmd)
            if cost >= best[0]:
                continue
            gap, _ = clearance_m(source, cmd, pts, limits.radius_m)
            if np.any(gap < bound):
                continue
            if np.max(np.linalg.norm(B, axis=1)) > limits.max_field_t:
                continue
            best = (cost, cmd)
    out = best[1] if best[1] is not None else best_any[1]
    assert out is not None
    return out


RAMP_SHARES = (1 / 3, 2 / 3)  # where along a step's ramp the fit also compares the fields
RAMP_WEIGHT = 0.5  # [-] the weight of each ramp point's residual against the step's own


def _ramp_targets(
    previous: FloatArray, cmd: FloatArray, prev_target: FloatArray, target: FloatArray
) -> list[tuple[float, FloatArray, FloatArray]]:
    """(share s, the poses s of the way from previous to cmd, the uniform ramp's field there)."""
    from .fieldload import interpolate_command

    return [
        (t, interpolate_command(_MAGNETS_TAG, previous, cmd, t),
         (1 - t) * prev_target + t * target)
        for t in RAMP_SHARES
    ]


def _fit_objective(
    source: PermanentMagnets,
    cmd: FloatArray,
    c3: FloatArray,
    target: FloatArray,
    scale: float,
    ramp: tuple[FloatArray, FloatArray] | None = None,
) -> float:
    """The field misfit at the step's link centres, plus (``ramp``: the previous step's poses
    and field) the weighted misfit at `RAMP_SHARES` of the ramp from the previous poses,
    against the uniform design's linear ramp: poses whose ramp makes a very different field
    on the way (a jump, a half turn the wrong way) send the tentacle onto another branch."""
    dim = len(target)  # the plane compares (Bx, By), 3-D all three
    B = _b_only(source, cmd, c3)
    out = float(np.sum(((B[:, :dim] - target[None]) / scale) ** 2))
    if ramp is not None:
        for _, mid, want in _ramp_targets(ramp[0], cmd, ramp[1], target):
            Bm = _b_only(source, mid, c3)
            out += RAMP_WEIGHT * float(np.sum(((Bm[:, :dim] - want[None]) / scale) ** 2))
    return out


def _feasible(
    source: PermanentMagnets,
    cmd: FloatArray,
    pts: FloatArray,
    c3: FloatArray,
    limits: PoseLimits,
) -> bool:
    gap, _ = clearance_m(source, cmd, pts, limits.radius_m)
    if np.any(gap < np.array([m.min_distance_m for m in source.magnets]) - 1e-9):
        return False
    B = _b_only(source, cmd, c3)
    return bool(np.max(np.linalg.norm(B, axis=1)) <= limits.max_field_t * (1 + 1e-9))


def _step_constraints(
    source: PermanentMagnets,
    cmd: FloatArray,
    prob: ConicProgram,
    pts: FloatArray,
    c3: FloatArray,
    limits: PoseLimits,
    previous: FloatArray | None,
    trust: tuple[float, float],
    dim: int = 2,
) -> tuple[FloatArray, FloatArray]:
    """Add the convex constraints on the step x (3 M planar, 6 M in 3-D: `_dof`) about cmd to
    ``prob``; returns the pose Jacobian of B at c3 in x (N, 3, 3 M | 6 M) and B (N, 3) [T]."""
    M = source.n_magnets
    idx = _dof_index(M, dim)
    nx = len(idx)
    rows, lower, upper = [], [], []
    for lim in source.limits(cmd):
        if isinstance(lim, BoxLimit):
            # only the planar entries move: x, y of the box (z is kept where it is)
            for row, i in enumerate(lim.indices):
                where = np.flatnonzero(idx == i)
                if len(where):
                    rows.append(int(where[0]))
                    lower.append(lim.lower[row])
                    upper.append(lim.upper[row])
    if rows:
        E = np.eye(nx)[rows]
        prob.leq(E, np.array(upper))
        prob.leq(-E, -np.array(lower))
    gap, _ = clearance_m(source, cmd, pts, limits.radius_m)
    d_all, J_all = source.surface_distance(cmd, pts)
    for i, m in enumerate(source.magnets):
        # every point within reach of the trust region, not only the nearest one
        close = np.flatnonzero(d_all[i] - limits.radius_m < gap[i] + 2 * trust[0] + 0.01)
        A = J_all[i][close][:, idx]
        # d - radius + A x >= min_distance + margin
        prob.leq(-A, d_all[i][close] - limits.radius_m - m.min_distance_m - CLEARANCE_MARGIN_M)
    JB, fa = _field_pose_jacobian(source, cmd, c3, dim)
    bound = limits.max_field_t * (1 - FIELD_MARGIN)
    for j in range(len(c3)):
        prob.soc(bound, fa.field_t[j], JB[j])
    if dim == 3:
        _spatial_step_rows(cmd, prob, limits, previous, trust)
        return JB, fa.field_t
    for i in range(M):
        for a in (3 * i, 3 * i + 1):
            prob.abs_leq(_unit(3 * M, a), 0.0, trust[0])
        prob.abs_leq(_unit(3 * M, 3 * i + 2), 0.0, trust[1])
        if previous is None:
            continue
        if limits.max_position_change_m is not None:
            d0 = cmd[i, :2] - previous[i, :2]
            dz = float(cmd[i, 2] - previous[i, 2])
            U = np.zeros((3, 3 * M))
            U[0, 3 * i] = U[1, 3 * i + 1] = 1.0
            prob.soc(limits.max_position_change_m, np.array([*d0, dz]), U)
        if limits.max_angle_change_rad is not None:
            yaw = yaw_between(previous[i, 3:], cmd[i, 3:])
            prob.abs_leq(_unit(3 * M, 3 * i + 2), yaw, limits.max_angle_change_rad)
    return JB, fa.field_t


def _field_pose_jacobian(
    source: PermanentMagnets, cmd: FloatArray, c3: FloatArray, dim: int = 2
) -> tuple[FloatArray, FieldAtLinks]:
    """dB/dx (N, 3, 3 M) in the planar step (dim 3: (N, 3, 6 M) in the whole step) and the
    field itself, from B and G alone: the source's pose Jacobian
    ``dB = -G dx + w x B - G (w x r)`` needs no curvature, and the fit needs no dG
    (sources.PermanentMagnets.command_jacobian has both)."""
    poses = source._poses(cmd)
    B, G, _ = source._per_magnet(poses, c3, False)
    M = source.n_magnets
    if dim == 3:
        JB = np.zeros((len(c3), 3, 6 * M))
        for k in range(M):
            r = c3 - poses[k, :3]
            JB[:, :, 6 * k : 6 * k + 3] = -G[k]
            for a in range(3):  # w = e_a: w x B - G (w x r)
                e = np.zeros(3)
                e[a] = 1.0
                JB[:, :, 6 * k + 3 + a] = np.cross(e, B[k]) - np.einsum(
                    "nij,nj->ni", G[k], np.cross(e, r)
                )
        fa = FieldAtLinks(field_t=B.sum(axis=0), gradient_t_per_m=G.sum(axis=0),
                          curvature_t_per_m2=None)
        return JB, fa
    JB = np.zeros((len(c3), 3, 3 * M))
    for k in range(M):
        r = c3 - poses[k, :3]
        JB[:, :, 3 * k] = -G[k][:, :, 0]
        JB[:, :, 3 * k + 1] = -G[k][:, :, 1]
        # w = wz e_z: w x B = (-B_y, B_x, 0), w x r = (-r_y, r_x, 0)
        wxb = np.column_stack([-B[k][:, 1], B[k][:, 0], np.zeros(len(c3))])
        wxr = np.column_stack([-r[:, 1], r[:, 0], np.zeros(len(c3))])
        JB[:, :, 3 * k + 2] = wxb - np.einsum("nij,nj->ni", G[k], wxr)
    fa = FieldAtLinks(field_t=B.sum(axis=0), gradient_t_per_m=G.sum(axis=0),
                      curvature_t_per_m2=None)
    return JB, fa


def _within_steps(cmd: FloatArray, previous: FloatArray | None, limits: PoseLimits) -> bool:
    if previous is None:
        return True
    for i in range(len(cmd)):
        if limits.max_position_change_m is not None and np.linalg.norm(
            cmd[i, :3] - previous[i, :3]
        ) > limits.max_position_change_m * (1 + 1e-6):
            return False
        if limits.max_angle_change_rad is not None and rotation_angle(
            previous[i, 3:], cmd[i, 3:]
        ) > limits.max_angle_change_rad * (1 + 1e-6):
            return False
    return True


def _retract_planar(
    source: PermanentMagnets, cmd: FloatArray, x: FloatArray, dim: int = 2
) -> FloatArray:
    return source.retract(cmd, _full_step(source.n_magnets, x, dim))


def _relative_rotvec(q0: FloatArray, q1: FloatArray) -> FloatArray:
    """The world-frame rotation vector r [rad] of R1 R0^T (exp([r]x) R0 = R1), |r| <= pi."""
    from .spatial import so3_log

    R = _fields.quat_to_matrix(np.asarray(q1)) @ _fields.quat_to_matrix(np.asarray(q0)).T
    return so3_log(R[None])[0]


def _spatial_step_rows(
    cmd: FloatArray,
    prob: ConicProgram,
    limits: PoseLimits,
    previous: FloatArray | None,
    trust: tuple[float, float],
) -> None:
    """The trust region and the step-to-step limits on the 3-D step x (6 M: per magnet dx
    [m], then the world rotation vector w [rad], R <- exp([w]x) R): the move from the
    previous poses is a cone (exact); the turn ``|log(exp([w]x) R R_prev^T)|`` is linearised
    as ``|r + J_l(r)^-1 w|`` (r the turn so far, J_l the left Jacobian of SO(3)) and aimed
    ANGLE_MARGIN below the bound; the caller re-checks the exact turn."""
    from .spatial import right_jacobian_inverse

    M = len(cmd)
    n = 6 * M
    for i in range(M):
        for a in range(3):
            prob.abs_leq(_unit(n, 6 * i + a), 0.0, trust[0])
            prob.abs_leq(_unit(n, 6 * i + 3 + a), 0.0, trust[1])
        if previous is None:
            continue
        if limits.max_position_change_m is not None:
            U = np.zeros((3, n))
            U[:, 6 * i : 6 * i + 3] = np.eye(3)
            prob.soc(limits.max_position_change_m, cmd[i, :3] - previous[i, :3], U)
        if limits.max_angle_change_rad is not None:
            r = _relative_rotvec(previous[i, 3:], cmd[i, 3:])
            U = np.zeros((3, n))
            # J_l(r)^-1 = J_r(-r)^-1
            U[:, 6 * i + 3 : 6 * i + 6] = right_jacobian_inverse(-r[None])[0]
            prob.soc(limits.max_angle_change_rad * (1 - ANGLE_MARGIN), r, U)


def _fit_step(
    source: PermanentMagnets,
    start: FloatArray,
    centres: FloatArray,
    target: FloatArray,
    shape_points: FloatArray,
    limits: PoseLimits,
    previous: FloatArray | None,
    *,
    iterations: int = 25,
    prev_target: FloatArray | None = None,
) -> tuple[FloatArray, float]:
    """Gauss-Newton with a trust region for one step's field fit (see the module);
    ``prev_target`` (dim,) [T]: the previous step's field, for the ramp terms
    (`_fit_objective`). The dimension is the centres' (N, 2 | 3)."""
    dim = np.asarray(centres).shape[1]
    c3 = _as3(centres)
    pts = link_points(shape_points)
    scale = limits.max_field_t
    cmd = np.asarray(start, dtype=np.float64).copy()
    ramp = None if previous is None or prev_target is None else (previous, prev_target)
    obj = _fit_objective(source, cmd, c3, target, scale, ramp)
    # an infeasible start (the previous step's poses, now too close to the longer tentacle)
    # takes any feasible step; from then on only steps that fit better
    feasible = _feasible(source, cmd, pts, c3, limits) and _within_steps(cmd, previous, limits)
    trust = [0.02, 0.5]
    M = source.n_magnets
    nx = len(_dof(dim)) * M
    for _ in range(iterations):
        prob = ConicProgram(nx)
        JB, B = _step_constraints(source, cmd, prob, pts, c3, limits, previous, tuple(trust),
                                  dim)
        N = len(c3)
        e = (B[:, :dim] - target[None]).ravel() / scale
        J = JB[:, :dim].reshape(dim * N, nx) / scale
        if ramp is not None:
            es, Js = [e], [J]
            w = math.sqrt(RAMP_WEIGHT)
            for t, mid, want in _ramp_targets(ramp[0], cmd, ramp[1], target):
                try:
                    JBm, fam = _field_pose_jacobian(source, mid, c3, dim)
                except ProblemError:  # the ramp passes a magnet through a link centre
                    continue
                # a share t of the way: its pose moves t times the step's (yaw: slerp about z;
                # in 3-D to first order)
                es.append(w * (fam.field_t[:, :dim] - want[None]).ravel() / scale)
                Js.append(w * t * JBm[:, :dim].reshape(dim * N, nx) / scale)
            e, J = np.concatenate(es), np.vstack(Js)
        # a slight pull to short moves keeps the step well posed where the fit is flat; in
        # 3-D also to short turns: the spin about an axially magnetised magnet's own axis
        # changes no field and would otherwise be free
        reg = (np.tile([1e-6 / 0.01**2, 1e-6 / 0.01**2, 0.0], M) if dim == 2 else
               np.tile([1e-6 / 0.01**2] * 3 + [1e-6 / 0.5**2] * 3, M))
        x = _least_squares(prob, e, J, reg)
        if x is None:
            trust = [0.5 * trust[0], 0.5 * trust[1]]
            if trust[0] < 1e-6:
                break
            continue
        new = _retract_planar(source, cmd, x, dim)
        new_obj = _fit_objective(source, new, c3, target, scale, ramp)
        if (
            (new_obj < obj or not feasible)
            and _feasible(source, new, pts, c3, limits)
            and _within_steps(new, previous, limits)
        ):
            gain = obj - new_obj
            cmd, obj, feasible = new, new_obj, True
            # the fit is a start for the refinement on the reached shapes: 0.1 % will do
            if 0 <= gain < 1e-3 * (obj + gain) or obj < 1e-8:
                break
        else:
            trust = [0.5 * trust[0], 0.5 * trust[1]]
            if trust[0] < 1e-6:
                break
    return cmd, obj


def fit_poses(
    source: PermanentMagnets,
    tentacle: Tentacle,
    desired: DesiredPath,
    fields: FloatArray,
    limits: PoseLimits,
    *,
    start: FloatArray | None = None,
    deadline: float | None = None,
    ramps: bool = False,
) -> FloatArray:
    """Per step, the poses (n, M, 7) whose field at the desired shape's link centres is closest
    to the uniform field ``fields[k]`` (n, dim) [T], within every limit (see the module).
    ``ramps``: also fit the field along each step's ramp to the uniform design's linear ramp
    (`_fit_objective`).
    ``start`` (M, 7): step 1's first guess (default `planar_start`). Past ``deadline`` (a
    time.perf_counter() instant) each remaining step gets three Gauss-Newton iterations
    from the previous step's poses only: every step still gets poses within the limits."""
    from .metrics import desired_shape_points

    n = tentacle.n_segments
    out = np.zeros((n, source.n_magnets, 7))
    previous: FloatArray | None = None
    prev_target: FloatArray | None = None
    for k in range(1, n + 1):
        pts = desired_shape_points(desired, tentacle, k)
        centres = 0.5 * (pts[:-1] + pts[1:])
        target = np.asarray(fields[k - 1], dtype=np.float64)[: pts.shape[1]]
        starts = []
        if previous is not None:
            starts.append(previous)
        late = _late(deadline)
        if previous is None or (
            not late
            and limits.max_position_change_m is None
            and limits.max_angle_change_rad is None
        ):
            starts.append(
                planar_start(source, centres, target, limits, pts) if start is None or k > 1
                else np.asarray(start, dtype=np.float64)
            )
        best = None
        for s in starts:
            # the previous poses are kept even when they no longer fit this step's shape:
            # the fit then moves them out of the way
            if s is not previous and not _feasible(
                source, s, link_points(pts), _as3(centres), limits
            ):
                continue
            cmd, obj = _fit_step(source, s, centres, target, pts, limits, previous,
                                 iterations=3 if late else 25,
                                 prev_target=prev_target if ramps else None)
            # prefer continuity: a fresh placement must fit clearly better to be taken
            key = obj if s is previous else 2.0 * obj
            if best is None or key < best[0]:
                best = (key, cmd)
        if best is None:
            raise ProblemError(
                f"no magnet placement keeps the clearance and field limits at step {k}",
                ("actuation", "source"),
            )
        out[k - 1] = best[1]
        previous = best[1]
        prev_target = target
    return out


# ============================================================================ magnetisation
def _spatial_torque_rows(
    tentacle: Tentacle,
    environment: SpatialEnvironment,
    desired: DesiredPath,
    source: PermanentMagnets,
    commands: FloatArray,
) -> tuple[list[FloatArray], list[FloatArray]]:
    """Per step, the joint torques (3 N,) [N m] at the desired 3-D shape without magnetic
    load (springs, gravity) and their derivative in mu (3 N, 3 n) [N m per A m^2]: the field
    load (fieldload.SpatialFieldLoad) is linear in the body moments, the joint torques
    (SpatialChain.joint_torques) linear in the link-local gradient."""
    from .spatial import SpatialChain

    n, L = tentacle.n_segments, tentacle.links_per_segment
    rows, consts = [], []
    zero = np.zeros((n, 3))
    for k in range(1, n + 1):
        chain = SpatialChain.at_step(tentacle, environment, k)
        R = chain.orientations(desired.at_step(k, L))
        consts.append(chain.torques(R, zero, np.zeros(3)).ravel())
        J = np.zeros((3 * len(R), 3 * n))
        for s in range(n):
            for a in range(3):
                mu = zero.copy()
                mu[s, a] = 1.0
                g = SpatialFieldLoad(chain, mu, source, commands[k - 1]).evaluate(
                    R, hessian=False)[1]
                J[:, 3 * s + a] = chain.joint_torques(R, g).ravel()
        rows.append(J)
    return rows, consts


def moment_design(
    tentacle: Tentacle,
    environment: Environment | SpatialEnvironment,
    desired: DesiredPath,
    source: PermanentMagnets,
    commands: FloatArray,
) -> FloatArray:
    """mu (n, dim) minimising the stacked joint torques at the desired shapes at fixed poses,
    ``|mu_s| <= C`` (convex; the load is linear in mu), scaled back to ``|mu_s| = C``."""
    n, L = tentacle.n_segments, tentacle.links_per_segment
    if isinstance(environment, SpatialEnvironment):
        rows, consts = _spatial_torque_rows(tentacle, environment, desired, source, commands)
        return _moments_least_squares(tentacle, rows, consts, 3)
    rows, consts = [], []
    zero = np.zeros((n, 2))
    for k in range(1, n + 1):
        chain = Chain.at_step(tentacle, environment, k)
        theta = np.cumsum(desired.at_step(k, L))
        d, p = chain.kinematics(theta)
        c = chain.torques(theta, zero, np.zeros(2))
        J = np.zeros((len(theta), 2 * n))
        for s in range(n):
            for a in range(2):
                mu = zero.copy()
                mu[s, a] = 1.0
                g = PlanarFieldLoad(chain, mu, source, commands[k - 1]).evaluate(
                    theta, d, p, hessian=False
                )[1]
                J[:, 2 * s + a] = suffix_sum(g)
        rows.append(J)
        consts.append(c)
    return _moments_least_squares(tentacle, rows, consts, 2)


def _moments_least_squares(
    tentacle: Tentacle, rows: list[FloatArray], consts: list[FloatArray], dim: int
) -> FloatArray:
    """mu (n, dim) minimising ``|c + J mu|^2`` (the stacked torques) with ``|mu_s| <= C``,
    scaled back to ``|mu_s| = C`` (a zero moment gets C along the second axis)."""
    n, C = tentacle.n_segments, tentacle.moment_magnitude
    J = np.vstack(rows) / tentacle.reference_stiffness
    c = np.concatenate(consts) / tentacle.reference_stiffness
    x = cp.Variable(dim * n)
    cons = [cp.norm(x[dim * s : dim * s + dim], 2) <= C for s in range(n)]
    cp.Problem(cp.Minimize(cp.sum_squares(c + J @ x)), cons).solve(solver=cp.CLARABEL)
    if x.value is None:
        raise ProblemError("no magnetisation found for the magnet poses", ("magnetization",))
    mu = np.asarray(x.value).reshape(n, dim)
    norms = np.linalg.norm(mu, axis=1, keepdims=True)
    return np.where(norms > 1e-12 * C, mu * (C / np.maximum(norms, 1e-300)),
                    C * np.eye(dim)[1])


# ============================================================================ refinement
class _Columns:
    """A stand-in source whose "field" at the load's points is one column t of the pose
    Jacobian (dB/d delta_t, dG/d delta_t): the field load is linear in (B, G), so its
    gradient with this source is d g / d delta_t (`load_pose_jacobian`)."""

    def __init__(self, JB: FloatArray, JG: FloatArray) -> None:
        self.JB, self.JG = JB, JG

    def at(self, command: FloatArray, points: FloatArray, *, curvature: bool = True):  # noqa: ARG002
        t = int(command[0])
        return FieldAtLinks(
            field_t=self.JB[:, :, t], gradient_t_per_m=self.JG[:, :, :, t], curvature_t_per_m2=None
        )


def load_pose_jacobian(
    chain: Chain,
    mu: FloatArray,
    source: PermanentMagnets,
    command: FloatArray,
    theta: FloatArray,
) -> FloatArray:
    """d g / d x (N, 3 M) [N m per unit step]: the field load's energy gradient in the link
    angles theta (PlanarFieldLoad's) differentiated in the planar pose step x (dx [m], dy
    [m], wz [rad] per magnet), from the source's analytic pose Jacobian."""
    load = PlanarFieldLoad(chain, mu, source, command)
    d, p = chain.kinematics(theta)
    M = source.n_magnets
    out = np.zeros((len(theta), 3 * M))
    if not len(load.pos):
        return out
    _, centre = load._moments_centres(theta, d, p)
    jac = source.command_jacobian(command, np.column_stack([centre, np.zeros(len(centre))]))
    idx = _planar_index(M)
    cols = _Columns(jac.field[:, :, idx], jac.gradient[:, :, :, idx])
    for t in range(3 * M):
        part = load.with_command(np.array([float(t)]))
        part.source = cols  # type: ignore[assignment]
        out[:, t] = part.evaluate(theta, d, p, hessian=False)[1]
    return out


def spatial_load_pose_jacobian(
    chain: object,
    mu: FloatArray,
    source: PermanentMagnets,
    command: FloatArray,
    R: FloatArray,
) -> FloatArray:
    """`load_pose_jacobian` on the 3-D chain (a solvers.spatial.SpatialChain at orientations
    R (N, 3, 3)): d g / d x (3 N, 6 M) [N m per unit step], g the SpatialFieldLoad's
    link-local gradient (N, 3) raveled, x the whole pose step (dx [m], w [rad]) per
    magnet."""
    load = SpatialFieldLoad(chain, mu, source, command)  # type: ignore[arg-type]
    M = source.n_magnets
    N = len(R)
    out = np.zeros((3 * N, 6 * M))
    if not len(load.pos):
        return out
    _, centre = load._moments_centres(R)
    jac = source.command_jacobian(command, centre)
    cols = _Columns(jac.field, jac.gradient)
    for t in range(6 * M):
        part = load.with_command(np.array([float(t)]))
        part.source = cols  # type: ignore[assignment]
        out[:, t] = part.evaluate(R, hessian=False)[1].ravel()
    return out


def _spatial_reached_rows(
    tentacle: Tentacle,
    desired: DesiredPath,
    source: PermanentMagnets,
    mu: FloatArray,
    command: FloatArray,
    st: object,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray] | None:
    """At a 3-D step's reached equilibrium: the centres' error to the desired ones (3 N,) [m]
    and its derivative in the pose step (3 N, 6 M) (d delta = -H^-1 dg/dx, H the link-local
    Hessian with the field's curvature; the centres through SpatialChain.centre_jacobian),
    the joints (N+1, 3) and the centres (N, 3); None where the Hessian gives no
    sensitivity."""
    from .metrics import desired_shape_points

    chain, eq = st.chain, st.equilibrium  # type: ignore[attr-defined]
    R = eq.R
    N = chain.n_links
    k = N // tentacle.links_per_segment
    dg = spatial_load_pose_jacobian(chain, mu, source, command, R)
    dth = eq.hessian.solve(-dg)
    if dth is None or not np.all(np.isfinite(dth)):
        return None
    d, p = chain.kinematics(R)
    J = chain.centre_jacobian(R)[1] @ dth
    centres = p[:-1] + 0.5 * chain.h[:, None] * d
    want = desired_shape_points(desired, tentacle, k)
    err = (centres - 0.5 * (want[:-1] + want[1:])).ravel()
    return err, J, p, centres


def _planar_reached_rows(
    tentacle: Tentacle,
    desired: DesiredPath,
    source: PermanentMagnets,
    mu: FloatArray,
    command: FloatArray,
    st: object,
) -> tuple[FloatArray, FloatArray | None, FloatArray, FloatArray]:
    """`_spatial_reached_rows` in the plane: the centres' error (2 N,) [m], its derivative in
    the planar step (2 N, 3 M) (None where the Hessian gives no sensitivity), the joints
    (N+1, 2) and the centres in z = 0 (N, 3)."""
    from .metrics import desired_shape_points

    chain, eq = st.chain, st.equilibrium  # type: ignore[attr-defined]
    k = len(eq.theta) // tentacle.links_per_segment
    theta = eq.theta
    d, p = chain.kinematics(theta)
    N = chain.n_links
    M = source.n_magnets
    centres = p[:-1] + 0.5 * chain.h[:, None] * d
    want = desired_shape_points(desired, tentacle, k)
    err = (centres - 0.5 * (want[:-1] + want[1:])).ravel()
    c3 = np.column_stack([centres, np.zeros(N)])
    dg = load_pose_jacobian(chain, mu, source, command, theta)
    dtheta = eq.hessian.solve(-dg)
    if dtheta is None:
        return err, None, p, c3
    W = _lever_weights(chain.h, np.arange(N))
    dc_dtheta = W[:, None, :] * perp(d).T[None]  # (N, 2, N)
    J = np.einsum("jal,lc->jac", dc_dtheta, dtheta).reshape(2 * N, 3 * M)
    return err, J, p, c3


def refine_poses(
    tentacle: Tentacle,
    environment: Environment,
    desired: DesiredPath,
    source: PermanentMagnets,
    mu: FloatArray,
    commands: FloatArray,
    limits: PoseLimits,
    *,
    obstacles: tuple = (),
    min_clearance: float = 0.0,
    iterations: int = 6,
    deadline: float | None = None,
    start: tuple | None = None,
):
    """Gauss-Newton on the reached shapes over the poses at fixed mu (see the module).
    ``start``: (insertion, rms, admissible) of ``commands`` when the caller has inserted them
    already (each insertion is most of a round's cost).

    Returns (commands, rms [m], history, (insertion, rms, admissible) of the commands, cut):
    ``cut`` when the deadline stopped rounds (a half-built round is never evaluated nor kept)."""

    L = tentacle.links_per_segment
    M = source.n_magnets
    dim = 3 if isinstance(environment, SpatialEnvironment) else 2
    nx = len(_dof(dim)) * M
    trust = [0.01, 0.2]
    cmds = np.array(commands, dtype=np.float64)
    if start is not None:
        ins, rms, ok = start
    else:
        ins, rms, ok = _run(tentacle, environment, desired, source, mu, cmds, limits, obstacles,
                            min_clearance)
    history = [rms]
    cut = False
    rejected = 0
    if ins is None:  # nothing reached to linearise about
        return cmds, rms, tuple(history), (ins, rms, ok), cut
    for _ in range(iterations):
        if _late(deadline):
            cut = True
            break
        proposal = cmds.copy()
        for st in ins.states:
            if _late(deadline):
                cut = True
                break
            if dim == 3:
                k = st.chain.n_links // L
                rows = _spatial_reached_rows(tentacle, desired, source, mu, proposal[k - 1], st)
                if rows is None:
                    continue
                err, J, p, c3 = rows
            else:
                k = len(st.equilibrium.theta) // L
                err, J, p, c3 = _planar_reached_rows(tentacle, desired, source, mu,
                                                     proposal[k - 1], st)
                if J is None:
                    continue
            previous = proposal[k - 2] if k > 1 else None
            prob = ConicProgram(nx)
            _step_constraints(
                source, proposal[k - 1], prob, link_points(p), c3, limits, previous, tuple(trust),
                dim,
            )
            if k < tentacle.n_segments:  # the next step's pose must stay within reach
                _next_step_constraints(proposal[k - 1], proposal[k], prob, limits, dim)
            x = _least_squares(prob, err / tentacle.segment_length, J / tentacle.segment_length)
            if x is not None:
                proposal[k - 1] = _retract_planar(source, proposal[k - 1], x, dim)
        if cut:
            break
        ins_new, rms_new, ok_new = _run(tentacle, environment, desired, source, mu, proposal,
                                        limits, obstacles, min_clearance)
        if rms_new < rms and (ok_new or not ok):
            gain = rms - rms_new
            cmds, ins, rms, ok = proposal, ins_new, rms_new, ok_new
            rejected = 0
        else:
            gain = math.inf
            trust = [0.5 * trust[0], 0.5 * trust[1]]
            rejected += 1
        history.append(rms)
        # each round is an insertion in the magnets' field: stop when rounds stop paying
        if rejected >= 2 or gain < 1e-3 * rms:
            break
    return cmds, rms, tuple(history), (ins, rms, ok), cut


def _next_step_constraints(
    cmd: FloatArray, nxt: FloatArray, prob: ConicProgram, limits: PoseLimits, dim: int = 2
) -> None:
    """The next step's (fixed) poses within the step-to-step limits of cmd moved by x."""
    M = len(cmd)
    if dim == 3:
        from .spatial import right_jacobian_inverse

        n = 6 * M
        for i in range(M):
            if limits.max_position_change_m is not None:
                U = np.zeros((3, n))
                U[:, 6 * i : 6 * i + 3] = -np.eye(3)
                prob.soc(limits.max_position_change_m, nxt[i, :3] - cmd[i, :3], U)
            if limits.max_angle_change_rad is not None:
                # log(R_next R^T exp(-[w]x)) ~ r - J_r(r)^-1 w
                r = _relative_rotvec(cmd[i, 3:], nxt[i, 3:])
                U = np.zeros((3, n))
                U[:, 6 * i + 3 : 6 * i + 6] = -right_jacobian_inverse(r[None])[0]
                prob.soc(limits.max_angle_change_rad * (1 - ANGLE_MARGIN), r, U)
        return
    for i in range(M):
        if limits.max_position_change_m is not None:
            d0 = nxt[i, :2] - cmd[i, :2]
            dz = float(nxt[i, 2] - cmd[i, 2])
            U = np.zeros((3, 3 * M))
            U[0, 3 * i] = U[1, 3 * i + 1] = -1.0
            prob.soc(limits.max_position_change_m, np.array([*d0, dz]), U)
        if limits.max_angle_change_rad is not None:
            yaw = yaw_between(cmd[i, 3:], nxt[i, 3:])
            prob.abs_leq(-_unit(3 * M, 3 * i + 2), yaw, limits.max_angle_change_rad)


def _late(deadline: float | None) -> bool:
    return deadline is not None and time.perf_counter() >= deadline


def _run(tentacle, environment, desired, source, mu, cmds, limits, obstacles, min_clearance):
    """Insert, assess (the field limit at every link centre, the obstacles' clearance) and
    check the poses' own limits: (insertion, full-shape RMS [m], admissible)."""
    from .assessment import assess
    from .fieldload import strongest_link_fields
    from .forward import insert
    from .metrics import compute_metrics

    try:
        ins = insert(tentacle, environment, mu, cmds, tuple(obstacles),
                     min_clearance=min_clearance, source=source)
    except ProblemError:
        # the tentacle (or a ramp's magnet) reached a link into a magnet: no shape to assess,
        # and no design with these poses
        return None, math.inf, False
    metrics = compute_metrics(ins.shapes, desired, tentacle, 0.0)
    a = assess(
        ins.shapes,
        strongest_link_fields(ins.shapes),
        metrics,
        max_field=limits.max_field_t,
        min_clearance=min_clearance,
        has_obstacles=bool(obstacles),
        radius=tentacle.radius,
    )
    poses_ok = not pose_violations(source, cmds, [s.points for s in ins.shapes], limits)
    return ins, float(metrics.shape_rms), bool(a.admissible) and poses_ok


# ============================================================================ the design
# [m] 3-D: when no candidate is admissible, the two closest that snap through are tried with
# every magnet moved this far along z (in order, until one is admissible; the refinement then
# moves every coordinate, z too). A path in z = 0 with magnets in z = 0 is mirror-symmetric,
# and its equilibrium can lose stability out of the plane (a pitchfork) although the planar
# insertion of the same poses does not. Scenario D in 3-D (the lifted planar design): at step
# 3's ramp the in-plane equilibrium's lowest Hessian eigenvalue falls from 6e-7 to 2.5e-10 N m/
# rad along an out-of-plane mode on segment 2's magnetic link, whose moment points against
# the field there (m . B -4.6e-6 J): the torque term m . B (-5.0e-7 of the mode's Rayleigh
# quotient) beats the elastic and gravity +4.3e-7; the field's gradient (+7e-8) and
# curvature (+2.5e-9) terms are small. Moved off the plane, the magnets break the symmetry
# and the tentacle follows the out-of-plane branch smoothly (no snap-through) instead.
# The smallest shift that is admissible refines best (the ramp fit of the uniform design,
# refined, measured: +10 mm 0.201, +12 0.295, +15 0.405, +20 0.645, -10 0.216, -20 0.604 mm;
# +5 and +7 mm not admissible unrefined), hence 10 mm between 5 and 20.
OFF_PLANE_SHIFTS_M = (0.005, 0.01, 0.02)


def _shifted_z(source: PermanentMagnets, cmds: FloatArray, dz: float) -> FloatArray:
    """The poses (n, M, 7) with every magnet's centre moved by dz [m] along z, within its
    workspace box (the step-to-step moves unchanged where the box does not clip)."""
    out = np.array(cmds, dtype=np.float64, copy=True)
    out[:, :, 2] += dz
    for i, m in enumerate(source.magnets):
        if m.workspace_min_m is not None:
            out[:, i, 2] = np.clip(out[:, i, 2], m.workspace_min_m[2], m.workspace_max_m[2])
    return out


BOUNDED = "the field-change-bounded uniform design realised"
BOUNDED_MAGNETISATION = "magnetisation for the poses of the field-change-bounded uniform design"
# [-] the restart's bound on the uniform design's field change between steps, as a share of
# the field limit. Scenario E (12 mT): its uniform design reverses the field twice (9.6 mT
# from step 3 to 4), and two magnets cannot ramp through zero as a uniform field does;
# bounded at 6 mT its fields no longer reverse, and the pose design from it is admissible
# at 0.186 mm (from the unbounded one: 4.93 mm, not admissible). Refined pose designs from
# other bounds, measured: 2 mT 1.96 mm, 3 mT 0.70, 4 mT 0.25, 5 mT 0.82, 8 mT 0.44 mm, none
# admissible (each touching a wall by 0.1-1.8 mm at a step or more).
RESTART_FIELD_CHANGE_SHARE = 0.5
# [-] the restart starts only with at least this share of solver.time_limit_s left: it is a
# second uniform design, its fits and insertions (scenario E: 6 + 3.8 s of CPU) before the
# refinement (3.8 s); begun with less, it was cut and took the refinement's time with it, so
# E at the default 20 s came back 11.5 mm unrefined instead of the first start's 4.93 mm.
RESTART_MIN_LEFT_SHARE = 0.5


def reverses(fields: FloatArray) -> bool:
    """Whether a uniform design's field (n, dim) [T] turns by more than 90 degrees from one
    step to the next somewhere: what two magnets cannot ramp as the uniform insertion does
    (through zero), and so when `design_poses` restarts. Scenario E's does twice (cosines
    -0.93 and -0.94); A-D's do not (the least cosine 0.22, B), so their designs are the
    same as without the restart. (Made on every nothing-admissible first start, the restart
    also ran on A, B and C, costing up to 4x the pose design's time, and changed only C,
    0.071 -> 0.049 mm, by its second uniform design being another local optimum.)"""
    B = np.asarray(fields, dtype=np.float64)
    return bool(np.any(np.sum(B[1:] * B[:-1], axis=1) < 0.0))


def bounded_uniform_design(problem, options, deadline: float | None = None):
    """A `design_poses` restart: a callable making the uniform design of ``problem`` (its
    source and pose limits dropped) with ``|B_{k+1} - B_k| <= RESTART_FIELD_CHANGE_SHARE
    max_field`` (the SCP's field-change bound, DesignProblem.max_field_change) and returning
    (mu (n, dim) [A m^2], fields (n, dim) [T]), or None once ``deadline``
    (time.perf_counter) is less than RESTART_MIN_LEFT_SHARE of the time limit away. None
    (no restart) where the problem bounds the field change as tightly already, or has one
    segment (nothing to change between)."""
    from dataclasses import replace as _replace

    delta = RESTART_FIELD_CHANGE_SHARE * float(problem.max_field)
    if problem.tentacle.n_segments < 2 or (
        problem.max_field_change is not None and problem.max_field_change <= delta
    ):
        return None

    def make():
        from .design import design

        left = options.time_limit_s if deadline is None else deadline - time.perf_counter()
        if left <= 0.0 or left < RESTART_MIN_LEFT_SHARE * options.time_limit_s:
            return None
        res = design(_replace(problem, source=None, max_pose_change=None,
                              max_field_change=delta), _replace(options, time_limit_s=left))
        make.made = res
        return res.magnetization, res.fields

    make.made = None  # the bounded uniform design (a DesignResult) once made: for the note
    make.field_change_t = delta
    return make


def _from_bounded(bounded, consider, tried, source, tentacle, environment, desired, limits,
                  deadline, fixed_magnetization) -> None:
    """The candidates of `design_poses`'s restart, from the bounded uniform design
    ``bounded`` (mu, fields): its ramp fit, the plain fit where the ramp one snaps (or runs
    into a magnet), and the magnetisation for the better of the two's poses, each judged by
    ``consider`` (which records it in ``tried``)."""
    mu_b = np.asarray(bounded[0], dtype=np.float64)
    fields_b = np.asarray(bounded[1], dtype=np.float64)
    own: list[tuple[tuple[bool, float], str, FloatArray]] = []

    def judge(label, mu, cmds):
        ins = consider(label, mu, cmds)
        _, rms, ok = tried[-1]
        if ins is not None:
            own.append(((not ok, rms), label, cmds))
        return ins

    # (a ProblemError of a fit: no placement keeps the limits for these fields, so no
    # candidate from it). The ramp fit first, the plain one only where its insertion snaps
    # (or runs into a magnet): the reversing uniform field's ramps are why the restart runs.
    # (E: the plain fit's insertion runs into a magnet; skipped, it leaves the refinement
    # its 2.2 s at the default 20 s.)
    try:
        ramp = judge(f"{BOUNDED}, fitted along the ramps", mu_b,
                     fit_poses(source, tentacle, desired, fields_b, limits, deadline=deadline,
                               ramps=True))
    except ProblemError:
        ramp = None
    if (ramp is None or any(sh.snap_through for sh in ramp.shapes)) and not _late(deadline):
        with contextlib.suppress(ProblemError):
            judge(BOUNDED, mu_b, fit_poses(source, tentacle, desired, fields_b, limits,
                                           deadline=deadline))
    if own and not fixed_magnetization and not _late(deadline):
        _, label, cmds = min(own, key=lambda c: c[0])
        mu_m = moment_design(tentacle, environment, desired, source, cmds)
        consider(f"{BOUNDED_MAGNETISATION}{label.removeprefix(BOUNDED)}", mu_m, cmds)


def design_poses(
    tentacle: Tentacle,
    environment: Environment | SpatialEnvironment,
    desired: DesiredPath,
    source: PermanentMagnets,
    *,
    max_field_t: float,
    uniform_design: tuple[FloatArray, FloatArray],
    obstacles: tuple = (),
    min_clearance: float = 0.0,
    max_pose_change: tuple[float, float] | None = None,
    fixed_magnetization: bool = False,
    refine: int = 6,
    deadline: float | None = None,
    extra: tuple[tuple[str, FloatArray, FloatArray], ...] = (),
    restart=None,
):
    """The magnet poses per step and the magnetisation, judged by the reached shapes.

    ``uniform_design`` (mu (n, dim) [A m^2], fields (n, dim) [T]): the uniform-field design to
    start from. Returns a `solvers.commands.CoilDesign` (the one result type of a design
    over commands): commands (n, M, 7) the poses ``[x, y, z, qw, qx, qy, qz]`` per magnet,
    fields the field at the tip link's centre, the shapes with field_at_links, metrics and
    assessment (admissible also requires every pose limit), candidates (label, RMS [m],
    admissible). ``fixed_magnetization``: keep the uniform design's mu (only poses).
    ``extra``: (label, mu (n, dim), poses (n, M, 7)) candidates made elsewhere (the planar
    pose design of a 3-D problem in z = 0, lifted: `lifted_pose_design`), judged first and
    ranked like the others; the magnetisation and the refinement start from the best one.
    ``restart``: a callable returning another uniform design (mu, fields) or None
    (`bounded_uniform_design`), called first (before any fit of ``uniform_design``) where
    its fields reverse between steps (`reverses`), never elsewhere; its ramp fit, plain fit
    (where the ramp fit snaps) and magnetisation become candidates (labelled `BOUNDED`,
    `BOUNDED_MAGNETISATION`), in place of ``uniform_design``'s own fits, which run only
    where the restart gave no candidate (it made no design: too little time left); then
    the refinement of the best of all.
    """
    from .assessment import assess
    from .commands import CoilDesign
    from .fieldload import strongest_link_fields
    from .metrics import compute_metrics

    t0 = time.perf_counter()
    dim3 = isinstance(environment, SpatialEnvironment)
    limits = PoseLimits(
        max_field_t=float(max_field_t),
        radius_m=float(tentacle.radius),
        max_position_change_m=None if max_pose_change is None else float(max_pose_change[0]),
        max_angle_change_rad=None if max_pose_change is None else float(max_pose_change[1]),
    )
    mu_u = np.asarray(uniform_design[0], dtype=np.float64)
    fields = np.asarray(uniform_design[1], dtype=np.float64)
    tried: list[tuple[str, float, bool]] = []
    cut: list[str] = []
    best = None
    snapped: list[tuple[float, str, FloatArray, FloatArray]] = []  # 3-D: for OFF_PLANE_SHIFTS_M

    def consider(label, mu, cmds, ins=None):
        nonlocal best
        if ins is None:
            ins, rms, ok = _run(tentacle, environment, desired, source, mu, cmds, limits,
                                obstacles, min_clearance)
        else:
            rms, ok = ins[1], ins[2]
            ins = ins[0]
        tried.append((label, rms, ok))
        if ins is None:  # the insertion ran a link into a magnet
            return None
        key = (not ok, rms)
        if not ok and any(sh.snap_through for sh in ins.shapes):
            snapped.append((rms, label, mu, cmds))
        if best is None or key < best[0]:
            best = (key, label, mu, cmds, ins)
        return ins

    for label, mu_x, cmds_x in extra:
        consider(label, np.asarray(mu_x, dtype=np.float64), np.asarray(cmds_x, dtype=np.float64))
    # an admissible candidate made elsewhere (the lifted planar pose design) is refined
    # directly: the fit and the magnetisation would only add candidates that start further
    # off (3-D A, B, C: the fit alone 11.2, 0.053, 0.111 mm against the lifted 0.160, 0.050,
    # 0.071 mm), each costing a 3-D insertion (seconds) the refinement needs
    given = best is not None and not best[0][0]
    # where the uniform field reverses between steps, the restart's candidates go first: they
    # are the ones two magnets can realise (E), and made after this start's fits they left
    # the refinement no time at the default 20 s (E 4.93 mm, not admissible)
    first = False  # whether the restart's candidates were made
    if restart is not None and not given and reverses(fields) and not _late(deadline):
        bounded = restart()
        if bounded is not None and not _late(deadline):
            first = True
            _from_bounded(bounded, consider, tried, source, tentacle, environment, desired,
                          limits, deadline, fixed_magnetization)
    # this start (the fits of ``uniform_design``'s fields, the magnetisation): not after the
    # restart's candidates, unless it gave none. Its reversing fields are what two magnets
    # cannot follow; on E (seeds 0 and 1, 120 s) its candidates changed no design and took
    # 5-9 s of CPU, and run where time was left they made the result depend on the limit
    run = not first or best is None
    mine: list[tuple[tuple[bool, float], str, FloatArray]] = []  # this start's, after a restart

    def consider_mine(label, mu, cmds):
        ins = consider(label, mu, cmds)
        if ins is not None:
            mine.append(((not tried[-1][2], tried[-1][1]), label, cmds))
        return ins

    if not run:
        jumped = False
    elif best is not None and _late(deadline):
        # a candidate made elsewhere and no time left: the fit's insertion (seconds in 3-D)
        # would only run past the limit
        cut.append("the field fit not run")
        jumped = False
    elif given:
        jumped = False
    else:
        cmds_fit = fit_poses(source, tentacle, desired, fields, limits, deadline=deadline)
        if _late(deadline):
            cut.append("the field fit reached the time limit (later steps shortened)")
        plain = consider_mine("the uniform design realised", mu_u, cmds_fit)
        jumped = plain is None or any(sh.snap_through for sh in plain.shapes)
    if not _late(deadline) and tentacle.n_segments > 1 and jumped:
        # the same fit with the ramps' fields, when the plain fit's insertion snaps (or runs
        # into a magnet): its ramps sent the tentacle onto another branch (E's field
        # reversals). Where they are harmless it costs closeness (A: 2.8 against 1.0 mm
        # realised, 0.214 against 0.160 mm refined), so it is only tried then.
        cmds_ramp = fit_poses(source, tentacle, desired, fields, limits, deadline=deadline,
                              ramps=True)
        consider_mine("the uniform design realised, fitted along the ramps", mu_u, cmds_ramp)
    # the magnetisation for the poses of the best candidate so far (after a restart: of this
    # start's best, the restart's own having had theirs)
    pick = (min(mine, key=lambda c: c[0])[1:] if mine else None) if first else (
        best[1:4:2] if best is not None else None)
    if (run and not fixed_magnetization and not _late(deadline) and pick is not None
            and not given):
        label, cmds_best = pick
        mu_m = moment_design(tentacle, environment, desired, source, cmds_best)
        prefix = "the uniform design realised"
        tail = label.removeprefix(prefix) if label.startswith(prefix) else f" of {label}"
        consider(f"magnetisation for the poses{tail}", mu_m, cmds_best)
    if dim3 and best is not None and best[0][0]:
        # the two closest candidates that snap through, shifted off the plane
        for _, label, mu_b, cmds_b in sorted(snapped, key=lambda c: c[0])[:2]:
            for dz in OFF_PLANE_SHIFTS_M:
                if _late(deadline):
                    break
                consider(f"{label}, the magnets {dz * 1e3:+.0f} mm in z", mu_b,
                         _shifted_z(source, cmds_b, dz))
                if tried[-1][2]:
                    break
            if not best[0][0]:
                break
    if refine > 0 and best is not None:
        if _late(deadline):
            cut.append("the refinement on the reached shapes not run")
        else:
            (bad, rms_b), label, mu, cmds, ins_b = best
            new, _, history, ins_r, refine_cut = refine_poses(
                tentacle, environment, desired, source, mu, cmds, limits,
                obstacles=tuple(obstacles), min_clearance=min_clearance,
                iterations=refine, deadline=deadline, start=(ins_b, rms_b, not bad),
            )
            if refine_cut:
                cut.append(f"the refinement: {len(history) - 1} of {refine} rounds")
            if not np.array_equal(new, cmds):
                consider(f"{label}, refined", mu, new, ins_r)
    if best is None:
        raise ProblemError(
            "every magnet-pose candidate's insertion runs the tentacle into a magnet: no "
            "design keeps the magnets clear of the tentacle along the insertion",
            ("actuation", "source"),
        )
    _, label, mu, cmds, ins = best
    metrics = compute_metrics(ins.shapes, desired, tentacle, 0.0)
    a = assess(
        ins.shapes,
        strongest_link_fields(ins.shapes),
        metrics,
        max_field=max_field_t,
        min_clearance=min_clearance,
        has_obstacles=bool(obstacles),
        radius=tentacle.radius,
    )
    violations = pose_violations(source, cmds, [s.points for s in ins.shapes], limits)
    if violations:
        from dataclasses import replace

        a = replace(a, admissible=False)
    return CoilDesign(
        magnetization=mu,
        commands=cmds,
        fields=np.array([s.field_at_links[-1] for s in ins.shapes]),
        shapes=ins.shapes,
        metrics=metrics,
        assessment=a,
        candidates=tuple(tried),
        selected=label,
        residual_norm=float("nan"),
        solve_time_s=time.perf_counter() - t0,
        timed_out=bool(cut),
        cut="; ".join(cut),
    )


def check_pose_design(problem: object, options: object) -> None:  # noqa: ARG001
    """Raise ProblemError for a magnet-pose design not available yet: refine_on_rod (the rod's
    shapes would not be the design's). Planar and 3-D requests are both designed."""
    from .commands import refuse_rod_refinement

    refuse_rod_refinement(options, "pose")


LIFTED_POSES = "the planar pose design, lifted to 3-D"
LIFT_SHARE = 0.75  # [-] the lifted planar pose design ends by this share of the time limit


def lifted_pose_design(problem, options, deadline: float, *, refine: int = 6, uniform=None):
    """(mu (n, 3) [A m^2], poses (n, M, 7)) of the planar pose design of a 3-D problem lying
    in z = 0 (solvers.lift.planar_problem: path, insertion direction, gravity and spheres in
    the plane), its moments with a zero z component and its poses as they are; None where
    the problem is not planar (or fixes its magnetisation) or no time is left before
    ``deadline`` (time.perf_counter). DESIGN §8: a 3-D design of a planar path must be at
    least as close as the planar design where that holds in 3-D, and the 3-D fit alone does
    not guarantee it (scenario A lifted: 0.160 mm against 11.2 mm from the 3-D fit).

    ``uniform`` (mu (n, 2|3), fields (n, 2|3)): the planar uniform design when the caller
    has it (the 3-D uniform design's own lifted planar candidate, solvers.lift: the design
    the planar request starts from, made without its certificate, so equal up to the
    solver's last digits), so it is not designed a second time; None: the
    planar request's pose design in full (`design_with_magnets`)."""
    from dataclasses import replace as _replace

    from .lift import planar_problem

    planar = planar_problem(_replace(problem, source=None, max_pose_change=None))
    left = deadline - time.perf_counter()
    if planar is None or left <= 0.0:
        return None
    planar = _replace(planar, source=problem.source, max_pose_change=problem.max_pose_change)
    try:
        if uniform is None:
            res = design_with_magnets(planar, _replace(options, time_limit_s=left),
                                      refine=refine)
        else:
            res = design_poses(
                planar.tentacle, planar.environment, planar.desired, planar.source,
                max_field_t=planar.max_field,
                uniform_design=(np.asarray(uniform[0])[:, :2], np.asarray(uniform[1])[:, :2]),
                obstacles=tuple(planar.obstacles), min_clearance=planar.min_clearance,
                max_pose_change=planar.max_pose_change,
                fixed_magnetization=planar.magnetization_mode != "optimize",
                refine=refine, deadline=deadline,
            )
    except ProblemError:  # e.g. no planar placement keeps the clearance: the 3-D fit may
        return None
    mu = np.column_stack([res.magnetization, np.zeros(len(res.magnetization))])
    return mu, np.asarray(res.commands, dtype=np.float64)


def design_with_magnets(problem, options=None, *, refine: int = 6, progress=None):
    """A design request with permanent magnets (solvers.design.design's hook): the uniform
    design of the same problem without its source (half of ``options.time_limit_s``), then
    `design_poses` from it, stopping at the whole limit counted from this call's start.

    Returns a DesignResult carrying the pose design's magnetization, ``commands`` (n, M, 7)
    the poses per step, ``fields`` (the field at the tip link's centre per step), shapes
    (with ``field_at_links``), metrics, assessment, ``selected`` and warnings (one saying
    how it was designed, naming the field-change-bounded uniform design and its RMS where the
    chosen candidate came from the restart); history, candidates and the baseline are the
    (unbounded) uniform design's.
    The status is the uniform design's, or time_limit when either part was cut. A 3-D
    problem lying in z = 0 also gets the planar pose design lifted (`lifted_pose_design`,
    until LIFT_SHARE of the limit, started from the planar uniform design the 3-D uniform
    design lifted, admissible in 3-D or not: `lift.keeping_planar_designs`) as a candidate
    of its 3-D pose design."""
    from dataclasses import replace as _replace

    from .commands import source_design_result, uniform_first
    from .problem import DesignOptions

    t0 = time.perf_counter()
    options = options if options is not None else DesignOptions()
    check_pose_design(problem, options)
    source = problem.source
    deadline = t0 + options.time_limit_s
    inner = _replace(problem, source=None, max_pose_change=None)

    from .lift import LIFTED, keeping_planar_designs

    with keeping_planar_designs() as kept:
        result = uniform_first(inner, options, progress)
    extra: tuple = ()
    if isinstance(problem.environment, SpatialEnvironment):
        # the planar uniform design the 3-D uniform design lifted: one of its candidates
        # where admissible in 3-D, else the one the lift handed back (scenario D), so that
        # the planar pose design does not design it a second time
        planar_uniform = next(((c.magnetization, c.fields) for c in result.candidates
                               if c.label == LIFTED), kept[-1] if kept else None)
        lifted = lifted_pose_design(problem, options, t0 + LIFT_SHARE * options.time_limit_s,
                                    refine=refine, uniform=planar_uniform)
        if lifted is not None:
            extra = ((LIFTED_POSES, *lifted),)
    restart = None if isinstance(problem.environment, SpatialEnvironment) else (
        bounded_uniform_design(problem, options, deadline))
    pose = design_poses(
        problem.tentacle,
        problem.environment,
        problem.desired,
        source,
        max_field_t=problem.max_field,
        uniform_design=(result.magnetization, result.fields),
        obstacles=tuple(problem.obstacles),
        min_clearance=problem.min_clearance,
        max_pose_change=problem.max_pose_change,
        fixed_magnetization=problem.magnetization_mode != "optimize",
        refine=refine,
        deadline=deadline,
        extra=extra,
        restart=restart,
    )
    start = None
    if restart is not None and restart.made is not None and pose.selected.startswith(
            (BOUNDED, BOUNDED_MAGNETISATION)):
        # the field reverses between steps unbounded, which two magnets cannot ramp
        start = (f"the uniform design bounded to |B_k+1 - B_k| <= "
                 f"{1e3 * restart.field_change_t:.3g} mT", restart.made)
    return source_design_result(
        problem, options, result, pose, t0=t0, actuator="the permanent magnets", start=start,
        how=("its fields fitted by magnet poses in 3-D, "
             if isinstance(problem.environment, SpatialEnvironment)
             else "its fields fitted by magnet poses in the plane z = 0, "),
        what="pose",
        progress=progress,
    )
