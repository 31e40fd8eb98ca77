"""The paper's Table I errors (docs/metrics.md), their 2-D forms, and the paper's residual.

All errors are in metres. Desired and predicted shapes are compared link centre by link
centre at every step (follow-the-leader: at step k the desired shape is the path's first
k segments), x-only as in the paper and with full 2-D distances. In 3-D the distances are
3-D and the x-only forms are None (they only make sense for a planar path running along y).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import lru_cache

import numpy as np

from .chain import StepModel
from .model import Environment, FloatArray, Tentacle
from .path import VALIDITY_LIMIT_RAD, DesiredPath
from .result import Metrics, Shape
from .spatial import SpatialChain, SpatialEnvironment


def desired_shape_points(desired: DesiredPath, tentacle: Tentacle, step: int) -> FloatArray:
    """Joint positions (kL+1, dim) [m] of the desired shape at step k."""
    q = desired.at_step(step, tentacle.links_per_segment)
    return desired.points[: len(q) + 1]


def paper_residual(
    tentacle: Tentacle,
    environment: Environment | SpatialEnvironment,
    desired: DesiredPath,
    magnetization: FloatArray,
    fields: FloatArray,
) -> FloatArray:
    """lambda of the paper: torque residuals of all steps at the desired shapes, stacked [N m]
    (in 3-D the three components of every joint torque, joint-local frames, at the desired
    joint rotations)."""
    L = tentacle.links_per_segment
    parts = []
    if isinstance(environment, SpatialEnvironment):
        mu = np.asarray(magnetization, dtype=np.float64)
        for step in range(1, tentacle.n_segments + 1):
            chain = SpatialChain.at_step(tentacle, environment, step)
            R = chain.orientations(desired.at_step(step, L))
            parts.append(chain.torques(R, mu, np.asarray(fields[step - 1], float)).ravel())
        return np.concatenate(parts)
    for step in range(1, tentacle.n_segments + 1):
        sm = _step_model(tentacle, environment, step)
        parts.append(sm.gradient(desired.at_step(step, L), magnetization, fields[step - 1]))
    return np.concatenate(parts)


@lru_cache(maxsize=1024)
def _step_model(tentacle: Tentacle, environment: Environment, step: int) -> StepModel:
    """The planar step model, built once per (tentacle, environment, step): a design judges
    its candidates and its certificate's on the same steps (chains.chain_at's rule)."""
    return StepModel(tentacle, environment, step)


def compute_metrics_from_centres(
    predicted_centres: Sequence[FloatArray],
    predicted_tips: Sequence[FloatArray],
    desired_centres: Sequence[FloatArray],
    desired_tips: Sequence[FloatArray],
    residual_norm: float,
    reference_stiffness: float,
) -> Metrics:
    """Table I errors from per-step centre and tip positions (any model, e.g. the rod's);
    with 3-D positions the x-only errors are None."""
    dc = np.concatenate([p - d for p, d in zip(predicted_centres, desired_centres, strict=True)])
    dt = np.array([p - d for p, d in zip(predicted_tips, desired_tips, strict=True)])
    planar = dc.shape[1] == 2
    return Metrics(
        tip_rms_x=float(np.sqrt(np.mean(dt[:, 0] ** 2))) if planar else None,
        shape_rms_x=float(np.sqrt(np.mean(dc[:, 0] ** 2))) if planar else None,
        final_tip_x=float(abs(dt[-1, 0])) if planar else None,
        tip_rms=float(np.sqrt(np.mean(np.sum(dt**2, axis=1)))),
        shape_rms=float(np.sqrt(np.mean(np.sum(dc**2, axis=1)))),
        final_tip=float(np.linalg.norm(dt[-1])),
        residual_norm=float(residual_norm),
        residual_relative=float(residual_norm / reference_stiffness),
    )


def compute_metrics(
    shapes: Sequence[Shape], desired: DesiredPath, tentacle: Tentacle, residual_norm: float
) -> Metrics:
    """Table I errors of predicted rigid-link shapes against the desired ones [m]."""
    pc, pt, dc, dt = [], [], [], []
    for s in shapes:
        d = desired_shape_points(desired, tentacle, s.step)
        pc.append(s.centres)
        pt.append(s.points[-1])
        dc.append(0.5 * (d[:-1] + d[1:]))
        dt.append(d[-1])
    return compute_metrics_from_centres(pc, pt, dc, dt, residual_norm, tentacle.reference_stiffness)


def shape_error_vector(
    shapes: Sequence[Shape], desired: DesiredPath, tentacle: Tentacle
) -> FloatArray:
    """Stacked centre errors (predicted - desired, 2-D or 3-D) of all steps [m]; its RMS is
    shape_rms."""
    out = []
    for s in shapes:
        d = desired_shape_points(desired, tentacle, s.step)
        out.append((s.centres - 0.5 * (d[:-1] + d[1:])).ravel())
    return np.concatenate(out)


def validity_warnings(
    label: str, angles: FloatArray, limit_rad: float = VALIDITY_LIMIT_RAD
) -> list[str]:
    """Warn where |q| exceeds the rigid-link model's validity (the paper saw 15 degrees); in
    3-D (angles (N, 3), joint rotation vectors) the rotation angle |phi_j| of each joint."""
    limit_deg = math.degrees(limit_rad)
    angles = np.asarray(angles, dtype=np.float64)
    if angles.ndim == 2:
        angles = np.linalg.norm(angles, axis=1)
    big = np.flatnonzero(np.abs(angles) > limit_rad)
    if not big.size:
        return []
    worst = float(np.degrees(np.max(np.abs(angles))))
    joints = ", ".join(str(int(j) + 1) for j in big[:8])
    return [
        f"{label}: joint(s) {joints} bend by more than {limit_deg:g} degrees (up to "
        f"{worst:.1f} deg); the rigid-link model is less accurate there"
    ]


def centres_of(points: FloatArray) -> FloatArray:
    return 0.5 * (points[:-1] + points[1:])
