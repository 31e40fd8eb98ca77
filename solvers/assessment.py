"""What a design is worth, as opposed to how its solver ended (docs/wire-format.md).

A design is *admissible* when every reached shape is an equilibrium the solver converged to
(a shape off its tolerance is no prediction) and a stable one, no step snaps through, every
shape keeps the required clearance to every obstacle and every field is within the
actuator's limit. It *follows the path* when, in addition to whatever else, the
full-shape RMS error (2-D, all steps, all link centres) is at most 0.1 mm.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from .model import FloatArray
from .result import Assessment, Metrics, Shape

FOLLOW_TOLERANCE = 1e-4  # [m] full-shape RMS (2-D) of a design that "follows the path"
FIELD_LIMIT_SLACK = 1e-9  # [-] relative: round-off on |B| = B_max is within the limit


def assess(
    shapes: Sequence[Shape],
    fields: FloatArray,
    metrics: Metrics,
    *,
    max_field: float,
    min_clearance: float = 0.0,
    has_obstacles: bool = True,
    radius: float | None = None,
) -> Assessment:
    """The assessment of reached ``shapes`` under ``fields`` (n, 2) [T].

    ``max_field`` [T] is the actuator's limit on |B(k)|; ``min_clearance`` [m] the clearance
    every shape must keep (contacts on the shapes are pairs closer than it). ``radius`` [m],
    the tentacle's: an admissible design whose full-shape RMS (2-D) exceeds it does not
    follow the path at all, and its summary says so (it is no answer a planner can use).
    """
    unconverged = [s.step for s in shapes if not s.converged]
    unstable = [s.step for s in shapes if not s.stable]
    snapping = [s.step for s in shapes if s.snap_through]
    touching = [s for s in shapes if s.contacts]
    norms = np.linalg.norm(np.asarray(fields, dtype=float), axis=1)
    over = [k + 1 for k in np.flatnonzero(norms > max_field * (1 + FIELD_LIMIT_SLACK))]
    clear = min((s.min_clearance for s in shapes), default=math.inf)
    follows = bool(metrics.shape_rms <= FOLLOW_TOLERANCE)
    admissible = not (unconverged or unstable or snapping or touching or over)

    problems: list[str] = []
    if unconverged:
        problems.append(
            f"the equilibrium at step(s) {_steps(unconverged)} was not solved to tolerance "
            "(the predicted shape there is not reliable)"
        )
    if unstable:
        problems.append(f"the shape at step(s) {_steps(unstable)} is not a stable equilibrium")
    if snapping:
        problems.append(f"the tentacle snaps through at step(s) {_steps(snapping)}")
    if touching:
        worst = min(touching, key=lambda s: s.min_clearance)
        obs = sorted({c.obstacle for c in worst.contacts})
        names = ", ".join(map(str, obs))
        if worst.min_clearance < 0.0:
            problems.append(
                f"at step {worst.step} the tentacle overlaps obstacle(s) {names} by "
                f"{-worst.min_clearance * 1e3:.2f} mm"
            )
        else:
            problems.append(
                f"at step {worst.step} the tentacle comes within "
                f"{worst.min_clearance * 1e3:.2f} mm of obstacle(s) {names} (required "
                f"{min_clearance * 1e3:.2f} mm)"
            )
    if over:
        problems.append(
            f"the field at step(s) {_steps(over)} exceeds {max_field * 1e3:.3g} mT "
            f"(largest {float(norms.max()) * 1e3:.3g} mT)"
        )
    rms_mm = metrics.shape_rms * 1e3
    if admissible:
        where = (
            f", at least {clear * 1e3:.2f} mm clear of every obstacle"
            if has_obstacles and math.isfinite(clear)
            else ""
        )
        if radius is not None and metrics.shape_rms > radius:
            summary = (
                f"Admissible (stable at every step, no snap-through, fields within "
                f"{max_field * 1e3:.3g} mT{where}) but {rms_mm:.2f} mm off the path, more than "
                f"the tentacle's radius ({radius * 1e3:.2f} mm): it does not follow the path "
                "and is not a usable design."
            )
        elif follows:
            summary = (
                f"Admissible and follows the path (full-shape RMS {rms_mm:.3f} mm): stable at "
                f"every step, no snap-through, fields within {max_field * 1e3:.3g} mT{where}."
            )
        else:
            summary = (
                f"Admissible but {rms_mm:.2f} mm off the path (RMS over all steps, above the "
                f"{FOLLOW_TOLERANCE * 1e3:.1f} mm tolerance){where}; a stronger field limit, "
                "stiffer material or a gentler path would follow it more closely."
            )
    else:
        summary = (
            f"Not admissible: {'; '.join(problems)}; full-shape RMS {rms_mm:.2f} mm. "
            + _advice(unstable or snapping or unconverged, bool(touching), bool(over))
        )
    return Assessment(
        admissible=admissible,
        follows_path=follows,
        stable=not unstable,
        snap_free=not snapping,
        contact_free=not touching,
        within_field_limit=not over,
        min_clearance=clear,
        summary=summary,
    )


def _steps(steps: Sequence[int]) -> str:
    s = ", ".join(str(int(k)) for k in steps[:6])
    return s + (", ..." if len(steps) > 6 else "")


def _advice(unstable: object, touching: bool, over: bool) -> str:
    if touching:
        return "Move the path further from the obstacle, or allow more field or starts."
    if unstable:
        return "Try more starts, a higher field limit or a stiffer tentacle."
    if over:
        return "Raise max_field_t or design for a gentler path."
    return ""
