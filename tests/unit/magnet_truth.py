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
