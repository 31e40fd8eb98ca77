"""The planar design of a 3-D problem that lies in the plane z = 0, lifted to 3-D.

A 3-D request whose path lies in a plane is a 3-D problem (DESIGN.md §8): its design must
be stable out of the plane, and where the planar design is itself stable in 3-D, at least
as close to the path. The 3-D SCP starts from other points than the planar one and can end
a little further off; so the lifted planar design is one more candidate of the 3-D design,
judged by the 3-D insertion and ranked like every other (admissible first, then error). The
guarantee then holds by construction: a planar design stable in 3-D is in the pool.

It is judged right after the 3-D starts' torque phase, before their reached-shape phase, so
that its work is not done twice: when it follows the path in 3-D, the 3-D starts it already
dominates are neither polished nor rescued (``dominated``). Where it is not admissible in
3-D (a planar design that twists away or leaves the plane at a bifurcation) it is dropped
and the 3-D design runs as it would without it; that planar design is then the lift's cost.

Only the plane z = 0 is recognised (every desired point, the insertion direction, gravity
and every obstacle in it): the wire's planar requests sent with 3-D vectors are in z = 0,
and a general plane would need a rotation of every vector in and out, for no request seen.
Only spheres map exactly to the plane (a sphere centred in z = 0 is, for a chain in z = 0,
the circle of the same radius); with a tube, lumen or mesh the lift is skipped.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import replace
from typing import Any

import numpy as np

from .geometry import Sphere
from .model import Environment, FloatArray
from .path import DesiredPath, Obstacle
from .problem import DesignOptions, DesignProblem
from .spatial import SpatialEnvironment

LIFTED = "planar design, lifted to 3-D"
# On: a 3-D design further from a planar path than the planar design that is stable in 3-D
# is a worse answer than the user already has (on 16 smooth planar paths, seeds 310-317,
# n = 4-5, the lifted design was chosen in 8, e.g. 0.211 -> 0.031 mm). It costs a whole
# planar design (3-D / 2-D time of a planar path 2.57x -> 3.61x median CPU when it was
# judged after the 3-D phases); judged before the reached-shape phase it saves the 3-D
# polishing it dominates (``dominated``). With fewer planar starts it would be cheaper (1
# start: 2.89x) but the lifted design would not be the 2-D request's: nothing guaranteed.
ENABLED = True
# the starts of the planar design run for the lift (None: the request's, so that the lifted
# design is the one a 2-D request of the same path gets)
LIFT_STARTS: int | None = None
# [m] / [rad]: how far out of z = 0 a coordinate may be and still count as in it
PLANE_TOLERANCE = 1e-12
# where `lifted_planar_design` also hands its lifted planar design back (None: nowhere);
# set by `keeping_planar_designs`
_KEPT: ContextVar[list[tuple[FloatArray, FloatArray]] | None] = ContextVar(
    "lift_kept", default=None)


@contextmanager
def keeping_planar_designs() -> Iterator[list[tuple[FloatArray, FloatArray]]]:
    """A list that receives every lifted planar design (mu (n, 3) [A m^2], B (n, 3) [T])
    `lifted_planar_design` makes inside the ``with`` block (in this thread or task), whether
    or not it turns out admissible in 3-D. A design over magnet poses of a 3-D problem in
    z = 0 starts its planar pose design from it (solvers/poses.py): without it, where the
    lifted design is not admissible in 3-D (scenario D) and so is not among the 3-D
    design's candidates, the planar uniform design would be made a second time."""
    kept: list[tuple[FloatArray, FloatArray]] = []
    token = _KEPT.set(kept)
    try:
        yield kept
    finally:
        _KEPT.reset(token)


def planar_problem(problem: DesignProblem) -> DesignProblem | None:
    """The planar DesignProblem of a 3-D one lying in z = 0, or None when it does not (or
    has something the plane cannot represent exactly: a tube, lumen or mesh, a field
    source, a fixed magnetisation)."""
    env = problem.environment
    if not isinstance(env, SpatialEnvironment) or problem.source is not None:
        return None
    if problem.magnetization_mode != "optimize":
        return None
    d = problem.desired
    scale = max(float(np.abs(d.points).max()), 1.0)
    tol = PLANE_TOLERANCE * scale
    if abs(env.e_ins[2]) > PLANE_TOLERANCE or abs(env.g[2]) > PLANE_TOLERANCE * max(
        float(np.linalg.norm(env.g)), 1.0
    ):
        return None
    if float(np.abs(d.points[:, 2]).max()) > tol:
        return None
    # in z = 0 every minimal-twist frame turns about z alone: phi = (0, 0, q)
    if float(np.abs(d.joint_angles[:, :2]).max(initial=0.0)) > PLANE_TOLERANCE:
        return None
    if problem.path is not None and float(np.abs(problem.path[:, 2]).max()) > tol:
        return None
    circles = []
    for ob in problem.obstacles:
        if not isinstance(ob, Sphere) or abs(float(ob.center[2])) > tol:
            return None
        circles.append(Obstacle(center=(float(ob.center[0]), float(ob.center[1])),
                                radius=float(ob.radius)))
    env2 = Environment(gravity=(float(env.g[0]), float(env.g[1])),
                       insertion_direction=(float(env.e_ins[0]), float(env.e_ins[1])))
    desired2 = DesiredPath(joint_angles=np.array(d.joint_angles[:, 2]),
                           points=np.array(d.points[:, :2]), notes=d.notes,
                           extension=d.extension)
    return replace(
        problem,
        environment=env2,
        desired=desired2,
        obstacles=tuple(circles),
        compare_baseline=False,  # its catheter is the 3-D design's own
        path=None if problem.path is None else np.array(problem.path[:, :2]),
    )


def lift(mu: FloatArray, B: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Planar (mu (n, 2), B (n, 2)) as 3-D (n, 3) in z = 0 (the planar body frame is the
    3-D one restricted to the plane)."""
    pad = np.zeros((len(mu), 1))
    return np.hstack([mu, pad]), np.hstack([B, pad])


def lifted_planar_design(
    problem: DesignProblem, options: DesignOptions, deadline: float
) -> tuple[FloatArray, FloatArray] | None:
    """(mu (n, 3) [A m^2], B (n, 3) [T]) of the planar design of ``problem`` lifted to z = 0,
    designed with ``options`` (LIFT_STARTS starts if set) and within what is left before
    ``deadline`` (time.perf_counter); None when the lift is off (ENABLED), the problem not
    planar or no time left."""
    if not ENABLED:
        return None
    planar = planar_problem(problem)
    left = deadline - time.perf_counter()
    if planar is None or left <= 0.0:
        return None
    from .design import design  # (design imports this module's hook lazily too)

    starts = options.starts if LIFT_STARTS is None else min(LIFT_STARTS, options.starts)
    opts = replace(options, starts=starts, time_limit_s=left,
                   certificate=False)
    res = design(planar, opts)
    out = lift(res.magnetization, res.fields)
    kept = _KEPT.get()
    if kept is not None:
        kept.append((out[0].copy(), out[1].copy()))
    return out


def lifted_candidate(job: Any, problem: DesignProblem, options: DesignOptions,
                     free: FloatArray) -> Any:
    """The lifted planar design as a candidate of the 3-D design ``job`` (design._Design),
    judged by the 3-D insertion: a design._Run when it is admissible in 3-D, else None (a
    faulty one would take the near-miss rescue from the 3-D starts' own near misses, and
    polishing it in 3-D, measured, cost up to 2.7x the 3-D design at n = 8 for nothing)."""
    lifted = lifted_planar_design(problem, options, job.deadline)
    if lifted is None:
        return None
    run = job.judge(LIFTED, 0, job.ctx.pack(*lifted), free)
    return run if run.bad == 0 else None


def dominated(rank: tuple[int, float], lifted: Any) -> bool:
    """Whether a 3-D candidate ranked ``rank`` ((faulty steps, error [m]): a design._Run's
    promise before its reached-shape phase, or its key after) is left unpolished and
    unrescued because of ``lifted`` (lifted_candidate's run): the lifted design follows the
    path (starts.follows: admissible in 3-D, within FOLLOW_TOLERANCE) and the candidate is
    not already ahead of it. Measured on 20 planar paths sent in 3-D (seeds 300-303 and
    310-317): in each of the 13 whose lifted design followed the path, no 3-D start's torque
    phase came within 1.4x of its error, and polishing them all improved on it by at most
    1.3 um (0.0165 -> 0.0152 mm), at about a third of the 3-D design's time. A lifted design
    that does not follow the path prunes nothing: polishing a start can take its error down
    several-fold (1.40 -> 0.30 mm on one path at n = 8)."""
    from .starts import follows

    return follows(lifted) and not rank < lifted.key


__all__ = ["ENABLED", "LIFTED", "dominated", "keeping_planar_designs", "lift",
           "lifted_candidate", "lifted_planar_design", "planar_problem"]
