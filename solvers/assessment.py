"""What a design is worth, as opposed to how its solver ended (docs/wire-format.md).

A design is *admissible* when every reached shape is an equilibrium the solver converged to
(a shape off its tolerance is no prediction) and a stable one, no step snaps through, every
shape keeps the required clearance to every obstacle and every field is within the
actuator's limit. It *follows the path* when, in addition to whatever else, the
full-shape RMS error (2-D distances, 3-D ones in 3-D; all steps, all link centres) is at
most 0.1 mm.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from .model import FloatArray
from .result import Assessment, Metrics, Shape

FOLLOW_TOLERANCE = 1e-4  # [m] full-shape RMS (2-D) of a design that "follows the path"
FIELD_LIMIT_SLACK = 1e-9  # [-] relative: round-off on |B| = B_max is within the limit
AT_LIMIT = 0.99  # [-] a field of at least this share of B_max "sits at the limit"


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
    """The assessment of reached ``shapes`` under ``fields`` (n, dim) [T].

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
    # only a design that uses all the field it may have can be helped by more of it
    at_limit = [k + 1 for k in np.flatnonzero(norms >= AT_LIMIT * max_field)]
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
        problems.append(
            f"at step(s) {_steps(unstable)} the tentacle's shape is not stable (a small "
            "disturbance would make it spring to another shape)"
        )
    if snapping:
        problems.append(f"the tentacle snaps through at step(s) {_steps(snapping)}")
    if touching:
        worst = min(touching, key=lambda s: s.min_clearance)
        obs = sorted({c.obstacle for c in worst.contacts})
        names = ", ".join(f"obstacles[{i}]" for i in obs)
        if worst.min_clearance < 0.0:
            problems.append(
                f"at step {worst.step} the tentacle overlaps {names} by "
                f"{-worst.min_clearance * 1e3:.2f} mm"
            )
        else:
            problems.append(
                f"at step {worst.step} the tentacle comes within "
                f"{worst.min_clearance * 1e3:.2f} mm of {names} (required "
                f"{min_clearance * 1e3:.2f} mm)"
            )
    if over:
        problems.append(
            f"the field at step(s) {_steps(over)} exceeds {max_field * 1e3:.3g} mT "
            f"(largest {float(norms.max()) * 1e3:.3g} mT)"
        )
    rms_mm = metrics.shape_rms * 1e3
    tip = f"the tip ends {metrics.final_tip * 1e3:.2f} mm from its target"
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
                f"Admissible and follows the path (RMS {rms_mm:.3f} mm over every step and "
                f"segment): stable at every step, no snap-through, fields within "
                f"{max_field * 1e3:.3g} mT{where}."
            )
        else:
            summary = (
                f"Admissible but {rms_mm:.2f} mm off the path (RMS over every step and "
                f"segment, above the {FOLLOW_TOLERANCE * 1e3:.1f} mm tolerance; {tip}){where}."
                + _closer_advice(at_limit, max_field)
            )
    else:
        summary = (
            f"Not admissible: {'; '.join(problems)}; {rms_mm:.2f} mm off the path (RMS over "
            f"every step and segment). "
            + _advice(unstable or snapping or unconverged, bool(touching), bool(over),
                      bool(at_limit))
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


def _closer_advice(at_limit: Sequence[int], max_field: float) -> str:
    if not at_limit:
        # the field is not what holds it back: the tentacle's stiffness and segment count
        # against the path's curvature are, and no advice on the field would follow
        return ""
    return (
        f" The field sits at its {max_field * 1e3:.3g} mT limit at step(s) {_steps(at_limit)}: "
        "a stronger field (actuation.max_field_t) would let it follow the path more closely."
    )


def _advice(unstable: object, touching: bool, over: bool, at_limit: bool) -> str:
    # a stronger field is suggested only when the design already uses all it may have
    field = ["a stronger field (it sits at its limit)"] if at_limit else []
    if over:
        return "Lower the fields to the limit or raise actuation.max_field_t."
    if touching:
        return f"Move the path further from the obstacle, or try {_or(['more starts', *field])}."
    if unstable:
        return f"Try {_or(['more starts', 'a stiffer tentacle', *field])}."
    return ""


def _or(options: Sequence[str]) -> str:
    return options[0] if len(options) == 1 else ", ".join(options[:-1]) + " or " + options[-1]
