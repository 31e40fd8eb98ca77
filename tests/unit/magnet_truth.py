"""The independent field of the built-in magnets for the pose-design tests (planar and 3-D).

magpylib objects built here from the magnets' description, not through solvers/_fields.py,
so a test comparing a design's claimed fields with them checks the code under test against
the library's own evaluation.
"""

from __future__ import annotations

import magpylib as magpy
import numpy as np
from scipy.spatial.transform import Rotation

from solvers.sources import PermanentMagnets


def magpylib_field(source: PermanentMagnets, command: np.ndarray, points3: np.ndarray):
    """B (N, 3) [T] at points3 (N, 3) [m]: one magpylib Cylinder per magnet, polarised along
    its local z, at the pose command[i] = (position [m], quaternion w, x, y, z)."""
    B = np.zeros((len(points3), 3))
    for magnet, pose in zip(source.magnets, command, strict=True):
        w, x, y, z = pose[3:] / np.linalg.norm(pose[3:])
        body = magpy.magnet.Cylinder(
            polarization=(0.0, 0.0, magnet.remanence_t),
            dimension=tuple(magnet.dimensions_m),
            position=tuple(pose[:3]),
            orientation=Rotation.from_quat([x, y, z, w]),
        )
        B += np.asarray(body.getB(points3)).reshape(-1, 3)
    return B


def check_pose_limits(source: PermanentMagnets, radius_m: float, cmds, sampled_points, limits):
    """Every pose limit measured directly from the poses (not through poses.pose_violations):
    each magnet inside its workspace box, its surface (a cylinder's, by hand in its axis
    frame) at least min_distance_m from the tentacle's surface at the points
    ``sampled_points[k]`` (P, 3) [m] of step k, and each step's move [m] and turn [rad]
    within ``limits`` (a poses.PoseLimits; None: unlimited)."""
    for k, cmd in enumerate(cmds):
        pts = np.asarray(sampled_points[k])
        for i, magnet in enumerate(source.magnets):
            lo, hi = np.asarray(magnet.workspace_min_m), np.asarray(magnet.workspace_max_m)
            assert np.all(cmd[i, :3] >= lo - 1e-9) and np.all(cmd[i, :3] <= hi + 1e-9)
            R = Rotation.from_quat(np.roll(cmd[i, 3:], -1)).as_matrix()
            local = (pts - cmd[i, :3]) @ R
            radial = np.hypot(local[:, 0], local[:, 1]) - magnet.dimensions_m[0] / 2
            axial = np.abs(local[:, 2]) - magnet.dimensions_m[1] / 2
            outside = np.hypot(np.maximum(radial, 0), np.maximum(axial, 0))
            dist = np.where((radial > 0) | (axial > 0), outside, np.maximum(radial, axial))
            assert dist.min() - radius_m >= magnet.min_distance_m - 1e-6
        if k and limits.max_position_change_m is not None:
            moved = np.linalg.norm(cmd[:, :3] - cmds[k - 1][:, :3], axis=1)
            assert np.all(moved <= limits.max_position_change_m * (1 + 1e-6))
        if k and limits.max_angle_change_rad is not None:
            for i in range(len(cmd)):
                r = Rotation.from_quat(np.roll(cmd[i, 3:], -1)) * Rotation.from_quat(
                    np.roll(cmds[k - 1][i, 3:], -1)
                ).inv()
                assert r.magnitude() <= limits.max_angle_change_rad * (1 + 1e-6)
