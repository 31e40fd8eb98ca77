"""What a caller asks for: ``design(problem, options) -> DesignResult``.

1. The tip-driven least-squares design: every segment magnetised along its axis (the
   conventional catheter, the paper's A*) and, per step, the field of least torque residual
   at the desired shape within |B| <= B_max (exact: the residual is affine in B). It is
   always a candidate, so no design is returned that reaches a worse shape than it.
2. The torque phase, per start (deterministic from ``seed``; start 0 is axial, the others
   random directions, each with its least-squares fields): SCP on the paper's torque
   residual at the desired shapes, with the stability LMI at every step, so the desired
   shapes become stable equilibria with a margin.
3. Every torque-phase result is inserted (the full follow-the-leader continuation) and
   judged by the shape it reaches. Once a candidate is admissible and reaches the desired
   shapes to the forward solver's tolerance, the answer is known: nothing else is run.
4. The reached-shape phase: SCP on the error of the shapes actually reached, for the most
   promising ``reached_shape_starts`` candidates (fewest unstable or snapping steps, then
   error plus contact depth) and the tip-driven design, when it is reported as the
   baseline; it stops as soon as one reaches the desired shapes. With obstacles it runs in
   two stages: towards the desired shapes alone, then, if that touches, from there with the
   clearance penalty (``_Design.polish``). The best admissible point a run accepts on its
   way is kept (``_Design.polished``). When no candidate then follows the path, one more
   start, read off the relaxation of the paper's objective and so the same for every
   seed, goes through both phases (solvers/starts.py).
5. The rescue (``_Design.rescue``): a near miss (less error than every admissible candidate,
   at most RESCUE_MAX_FAULTY faulty steps), and each of the best candidates still further
   off the path than the tentacle's radius, gets one more reached-shape run with a larger
   stability margin from a fresh trust radius. A design still further off than the radius
   is reported as "no admissible design near the path", with the nearest miss.

Candidates are ranked by admissibility first (the number of steps that are unstable, snap
through, come closer to an obstacle than ``min_clearance`` or did not converge), then by
the full-shape RMS error (2-D). The trust radius carries from one phase to the next
(a start's torque phase begins at the radius the previous start's torque phase ended
with), except that each candidate's reached-shape phase starts from the radius its own
torque phase ended with (so its polish does not depend on the polishes before it). Start
0's torque phase begins at the initial radius, so start 0 is the same for every seed.

Gauge: rotating every mu_s and B(k) by one angle changes nothing, so mu_1 (the tip
segment) is fixed along its distal axis; the other 3n - 2 unknowns are free.

3-D (the environment a ``SpatialEnvironment``): the same phases on the 3-D chain (the
residual models and the subproblem take the dimension from the context); there is no gauge
(rotating all of them together is no symmetry of a 3-D path), so every magnetisation is
free, random starts are uniform on the sphere, and the full-space phase and the certificate,
planar only, are skipped (the design says so in its warnings).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from .assessment import assess
from .errors import ProblemError
from .forward import insert, prepare_kernels
from .fullspace import BranchWatch, FullSpaceResidual
from .metrics import compute_metrics, paper_residual, validity_warnings
from .model import Environment, FloatArray, StiffnessRule, Tentacle, axial_magnetization
from .path import DesiredPath, ObstacleLike
from .problem import (
    ROD_RESOLUTION,
    DesignOptions,
    DesignProblem,
    at_resolution,
    check_size,
    design_warnings,
    shape_warnings,
)
from .residuals import Context, Evaluation, ReachedShapeResidual, TorqueResidual
from .result import (
    Candidate,
    DesignResult,
    DesignStatus,
    Metrics,
    Shape,
    StepFault,
    status_message,
)
from .scp import SCPOptions, SCPOutcome, SCPStatus, clearance_weight, merit, run_scp
from .sources import Uniform

EXACT_TOLERANCE = 1e-6  # [m] reached-shape RMS at which the design reaches the desired shapes
# A near miss (less error than every admissible candidate, at most this many faulty steps)
# gets one more reached-shape run, with a larger stability margin: a snap-through on the way
# to a shape comes from a margin that reaches zero along the ramp, so a larger margin at the
# shapes themselves moves the ramp away from it
RESCUE_MAX_FAULTY = 2
RESCUE_STABILITY_MARGIN = 0.2  # [-]
# The torque phase only has to find the basin the reached-shape phase polishes: it stops
# once a unit trust radius would win it less than this share of its merit.
TORQUE_TOL_DECREASE = 1e-2
REACHED_TOL_DECREASE = 1e-4
# a candidate's reached-shape run that still has this many times the merit of an admissible
# candidate already found, this many iterations in, is stopped (_Design.dominated). Measured
# on the 32 one-start and default designs of benchmarks/designs.py's n = 4 and 6 paths: the
# runs that went on to beat the incumbent were within 5x of it after 6 iterations, and those
# over 20x there ended 7-320x above it
DOMINATED_AFTER = 6
DOMINATED_FACTOR = 20.0
# the full-space phase checks by one insertion, every this many accepted points, that the
# insertion still reaches the equilibria it tracks
VERIFY_EVERY = 4
# the reached-shape phase runs in the full space up to this many links (DesignOptions.
# full_space = None). Measured (benchmarks/engine.py, CPU time against the nested method, same
# run; the service's chains have 2 links per segment): the same shapes and time at n = 4-8
# (8-16 links); at n = 16 (32 links) shapes 0.004-0.02 mm closer but up to 1.5x the time; at
# n = 32 (64 links) 0.03-0.4 mm further in 2 of 3 paths and 10 % slower
FULL_SPACE_MAX_LINKS = 16
# how many torque-phase results the reached-shape phase polishes when the request leaves it
# open (DesignOptions.reached_shape_starts = None). Measured on benchmarks/designs.py's 24
# paths of n = 4, 6, 8 (default designs, against the full-space IPOPT's best of 4): with 2
# the design was more than 0.01 mm worse than that IPOPT on 2 / 1 / 1 of 8 paths, with 3 on
# 0 / 1 / 0, with all 4 on none (7 designs 0.015-0.09 mm closer, none further), for 1.3 /
# 1.4 / 1.6 times the CPU (the dominated-run stop cuts the hopeless ones after 6
# iterations). Which start's basin is the best one is not predictable from the torque phase:
# the winners ranked 3rd or 4th by promise on 7 of the 24 paths. The nested method (long
# tentacles, 3-D) keeps 2: there a reached-shape run costs an insertion per step
FULL_SPACE_REACHED_STARTS = 4
NESTED_REACHED_STARTS = 2
# the 3-D reached-shape phase in the full space by default (DesignOptions.full_space = None);
# off: on the planar paths of benchmarks/designs3d.py it saved 5-11 of 43-69 insertions per
# design but no CPU beyond the noise (a branch mismatch costs a nested continuation), and one
# design came out 0.575 -> 0.637 mm (docs/solver.md "3-D design time")
SPATIAL_FULL_SPACE = False
ProgressCallback = Callable[[float], None]

_STATUS = {
    SCPStatus.CONVERGED: DesignStatus.CONVERGED,
    SCPStatus.MAX_ITERATIONS: DesignStatus.MAX_ITERATIONS,
    SCPStatus.STALLED: DesignStatus.MAX_ITERATIONS,
    SCPStatus.TIME_LIMIT: DesignStatus.TIME_LIMIT,
    SCPStatus.SUBPROBLEM_INACCURATE: DesignStatus.SUBPROBLEM_INACCURATE,
    SCPStatus.SUBPROBLEM_FAILED: DesignStatus.SUBPROBLEM_FAILED,
    # (a dominated run is never the chosen one's source: an admissible candidate far better
    # than it is known; should it end best anyway, it ended as its loop did, unfinished)
    SCPStatus.DOMINATED: DesignStatus.MAX_ITERATIONS,
}


def disk_least_squares(A: FloatArray, r0: FloatArray, radius: float) -> FloatArray:
    """argmin ||r0 + A B|| over |B| <= radius, B (2,) or (3,): exact (a trust-region problem).

    Inside the disk it is the least-squares solution of least norm: a rank-deficient A (one
    joint out, or moments all along one axis: one torque equation for two field components)
    leaves a line of minimisers, and the shortest is the field a user would apply. Otherwise
    it lies on the boundary, (A^T A + lam I) B = -A^T r0 with the lam > 0 that puts B on the
    circle, found by bisection on the secular equation in the eigenbasis of A^T A.
    """
    G = A.T @ A
    g = A.T @ r0
    w, V = np.linalg.eigh(G)
    gv = V.T @ g
    # directions A does not see (numerically): A^T r0 has no component there but round-off,
    # which a division by a vanishing eigenvalue would blow up to the whole disk
    seen = w > 1e-12 * max(float(w[-1]), 1e-300)
    gv = np.where(seen, gv, 0.0)
    z = np.zeros(len(w))
    z[seen] = -gv[seen] / w[seen]
    if float(np.linalg.norm(z)) <= radius:
        return V @ z

    def norm_at(lam: float) -> float:
        return float(np.linalg.norm(gv / (w + lam)))

    lo, hi = 0.0, max(float(w[-1]), 1e-300)
    while norm_at(hi) > radius:
        hi *= 4.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if norm_at(mid) > radius:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-15 * hi:
            break
    B = -V @ (gv / (w + hi))
    return B * (radius / max(float(np.linalg.norm(B)), 1e-300))


def least_squares_fields(ctx: Context, mu: FloatArray, q_steps: list[FloatArray]) -> FloatArray:
    """Per step, the B (dim,) [T] minimising ||lambda_k|| at shape q_k (3-D: the joint
    rotations phi_k) for magnetisation mu, within |B| <= B_max (lambda_k is affine in B(k):
    an exact trust-region problem)."""
    out = np.zeros((ctx.n, ctx.dim))
    if ctx.dim == 3:
        for k, chain in enumerate(ctx.chains):
            R = chain.orientations(q_steps[k])
            r0 = chain.torques(R, mu, np.zeros(3)).ravel()
            dr_dB = chain.design_jacobians(R, mu, np.zeros(3))[3].reshape(-1, 3)
            out[k] = disk_least_squares(dr_dB, r0, ctx.max_field)
        return out
    for k, chain in enumerate(ctx.chains):
        theta = np.cumsum(q_steps[k])
        r0 = chain.torques(theta, mu, np.zeros(2))
        _, dr_dB, _, _ = chain.design_jacobians(theta, mu, np.zeros(2))
        out[k] = disk_least_squares(dr_dB, r0, ctx.max_field)
    return out


def tip_driven_design(problem: DesignProblem) -> tuple[FloatArray, FloatArray]:
    """The conventional catheter, nothing optimised for the shape it reaches: every segment
    magnetised along its axis, each step's field the least-squares fit of the torques at the
    desired shape (within the field limit and the field-change bound). Returns (mu (n, dim)
    [A m^2] body frame, B (n, dim) [T]); the design starts its baseline from the same."""
    ctx = Context(tentacle=problem.tentacle, environment=problem.environment,
                  desired=problem.desired, obstacles=(), max_field=problem.max_field,
                  stability_rank=2)
    L = problem.tentacle.links_per_segment
    q = [problem.desired.at_step(k, L) for k in range(1, ctx.n + 1)]
    mu = axial_magnetization(problem.tentacle, problem.environment)
    return mu, limit_field_changes(least_squares_fields(ctx, mu, q), problem.max_field_change)


def limit_field_changes(B: FloatArray, max_change: float | None) -> FloatArray:
    """Fields (n, dim) [T] moved, step by step, towards their predecessor until no change
    exceeds ``max_change`` [T] (each stays in the disk: it moves along a chord of it)."""
    if max_change is None:
        return B
    out = np.array(B, dtype=np.float64)
    for k in range(1, len(out)):
        step = out[k] - out[k - 1]
        size = float(np.linalg.norm(step))
        if size > max_change:
            out[k] = out[k - 1] + step * (max_change / size)
    return out


def _random_magnetization(ctx: Context, rng: np.random.Generator) -> FloatArray:
    if ctx.dim == 3:
        # uniform on the sphere, no gauge in 3-D
        v = rng.normal(size=(ctx.n, 3))
        return ctx.C * v / np.linalg.norm(v, axis=1, keepdims=True)
    ang = rng.uniform(-math.pi, math.pi, ctx.n)
    ang[0] = 0.0  # the gauge: tip segment along its distal axis
    e = ctx.environment.e_ins
    base = math.atan2(e[1], e[0])
    return ctx.C * np.stack([np.cos(base + ang), np.sin(base + ang)], axis=1)


def bad_steps(shapes: tuple[Shape, ...]) -> int:
    """Steps that are unstable, snap through, touch (closer than the required clearance) or
    whose equilibrium was not solved to tolerance (no reliable prediction)."""
    return sum(bool(faults(s)) for s in shapes)


def faults(shape: Shape) -> tuple[str, ...]:
    """Why a step counts as faulty (empty: it does not), in words for the candidate list:
    "not_converged", "unstable", "snap_through", "contact"."""
    out = []
    if not shape.converged:
        out.append("not_converged")
    if not shape.stable:
        out.append("unstable")
    if shape.snap_through:
        out.append("snap_through")
    if shape.contacts:
        out.append("contact")
    return tuple(out)


@dataclass(slots=True)
class _Run:
    """One candidate as it goes through the phases."""

    label: str
    start: int
    x: FloatArray
    free: FloatArray
    evaluation: Evaluation  # reached-shape model at x, confirmed (full insertion)
    bad: int
    rms: float  # [m] full-shape RMS (2-D, or 3-D distances in 3-D)
    depth: float = 0.0  # [m] the deepest shortfall of clearance at any step (0: none)
    # every SCP run this candidate went through, kept or not (for the history and the time
    # limit), and the one whose end point is x (None: x is in closed form)
    outcomes: list[SCPOutcome] = field(default_factory=list)
    source: SCPOutcome | None = None
    radius: float | None = None  # the trust radius its own torque phase ended with

    @property
    def key(self) -> tuple[int, float]:
        """The ranking of finished candidates: admissibility (bad steps), then error."""
        return (self.bad, self.rms)

    @property
    def promise(self) -> tuple[int, float]:
        """The ranking of candidates still to be polished: unstable or snapping steps, then
        error plus contact depth. The reached-shape phase removes a shallow contact far more
        easily than a large error, so a count of touching steps would mislead."""
        unsound = sum((not s.stable) or s.snap_through or not s.converged for s in self.shapes)
        return (unsound, self.rms + self.depth)

    @property
    def shapes(self) -> tuple[Shape, ...]:
        return self.evaluation.shapes or ()

    @property
    def exact(self) -> bool:
        return self.bad == 0 and self.rms <= EXACT_TOLERANCE


class _Design:
    """The state of one design(): context, residual models, budget, candidates."""

    def __init__(self, problem: DesignProblem, options: DesignOptions, t0: float) -> None:
        self.problem, self.options, self.t0 = problem, options, t0
        self.deadline = t0 + options.time_limit_s
        self.ctx = Context(
            tentacle=problem.tentacle,
            environment=problem.environment,
            desired=problem.desired,
            obstacles=tuple(problem.obstacles),
            max_field=problem.max_field,
            stability_rank=options.stability_rank or 4,
            min_clearance=problem.min_clearance,
        )
        self.torque = TorqueResidual(self.ctx)
        self.reached = ReachedShapeResidual(self.ctx)
        self.full = FullSpaceResidual(self.ctx)
        self.full_space = (
            options.full_space
            if options.full_space is not None
            else problem.tentacle.n_links <= FULL_SPACE_MAX_LINKS
            and (self.ctx.dim == 2 or SPATIAL_FULL_SPACE)
        )
        self.scp = options.scp_options()
        n_centres = problem.tentacle.links_per_segment * self.ctx.n * (self.ctx.n + 1) // 2
        # ||r||^2 of the reached-shape residual at an RMS of EXACT_TOLERANCE
        self.reached_tol = EXACT_TOLERANCE**2 * n_centres / self.reached.norm**2
        self.radius = self.scp.initial_radius
        self.timed_out = False
        # the least merit of an admissible candidate a reached-shape run has ended on: later
        # candidates' runs that stay far above it are stopped (``dominated``); planar only
        self.incumbent = math.inf
        # the candidate being polished and the best admissible point any of its reached-shape
        # runs accepted on the way (a run that goes on to a lower error can end on a faulty
        # step: the admissible point it passed is a candidate too)
        self.current: _Run | None = None
        self.seen: _Run | None = None

    def dominated(self, it: int, phi: float) -> bool:
        """A candidate's reached-shape run that, DOMINATED_AFTER iterations in, still has
        more than DOMINATED_FACTOR times the merit of an admissible candidate already found
        is not worth finishing (measured on 32 paths of n = 4 and 6: such runs never ended
        below it)."""
        return (self.ctx.dim == 2 and it >= DOMINATED_AFTER
                and phi > DOMINATED_FACTOR * self.incumbent)

    def record(self, run: _Run, out: SCPOutcome) -> None:
        """An admissible end of a reached-shape run: the incumbent for ``dominated``."""
        if run.bad == 0 and math.isfinite(out.merit):
            self.incumbent = min(self.incumbent, out.merit)

    def out_of_time(self) -> bool:
        if time.perf_counter() > self.deadline:
            self.timed_out = True
        return self.timed_out

    def judge(
        self, label: str, start: int, x: FloatArray, free: FloatArray, ev: Evaluation | None = None
    ) -> _Run:
        """A candidate at x, judged by the full insertion."""
        if ev is None or not ev.confirmed or ev.insertion is None:
            ev = self.reached.confirm(self.reached.evaluate(x))
        shapes = ev.shapes or ()
        m = compute_metrics(shapes, self.ctx.desired, self.ctx.tentacle, 0.0)
        depth = max((self.ctx.min_clearance - s.min_clearance for s in shapes), default=0.0)
        return _Run(label, start, ev.x, free, ev, bad_steps(shapes), m.shape_rms,
                    max(0.0, depth))

    def move(self, run: _Run) -> _Run:
        """A candidate of another resolution judged on this one (x does not depend on it)."""
        if run.evaluation.insertion is not None and run.evaluation.states is not None and (
            run.evaluation.states[0].chain.tentacle == self.ctx.tentacle
        ):
            return run
        moved = self.judge(run.label, run.start, run.x, run.free)
        moved.outcomes = list(run.outcomes)
        moved.source = run.source
        moved.radius = run.radius
        return moved

    def reached_stop(self, ev: Evaluation) -> bool:
        """The answer is known: admissible and on the desired shapes. Records the best
        admissible point accepted on the way (``seen``) for the candidate being polished."""
        if ev.insertion is None:
            return False
        shapes = ev.insertion.shapes
        if bad_steps(shapes):
            return False
        m = compute_metrics(shapes, self.ctx.desired, self.ctx.tentacle, 0.0)
        cur = self.current
        if cur is not None and (self.seen is None or m.shape_rms < self.seen.rms):
            self.seen = _Run(cur.label, cur.start, ev.x, cur.free, ev, 0, m.shape_rms)
        return m.shape_rms <= EXACT_TOLERANCE

    def polished(self, run: _Run, polish: Callable[[_Run], _Run]) -> _Run:
        """``polish(run)``, or the best admissible point its runs passed when that is better
        by key than where they ended (x is then an accepted iterate of the last run)."""
        self.current, self.seen = run, None
        try:
            out = polish(run)
        finally:
            seen, self.current, self.seen = self.seen, None, None
        if seen is not None and seen.key < out.key:
            seen.outcomes = list(out.outcomes)
            seen.source = out.outcomes[-1] if out.outcomes else out.source
            return seen
        return out

    def rescue(self, run: _Run) -> _Run:
        """A near miss driven towards admissibility: one more reached-shape run with the
        clearance penalty and RESCUE_STABILITY_MARGIN, from a fresh trust radius; the better
        by key of the start, its end and the best admissible point it passed."""
        if not self.options.reached_shape_phase or run.exact or self.out_of_time():
            return run
        opts = replace(
            self.scp,
            tol_merit=self.reached_tol,
            tol_decrease=REACHED_TOL_DECREASE,
            stability_margin=max(self.scp.stability_margin, RESCUE_STABILITY_MARGIN),
            clearance=bool(self.ctx.obstacles),
        )

        def attempt(r: _Run) -> _Run:
            out = run_scp(
                self.reached, r.x, r.free, opts,
                max_field_change=self.problem.max_field_change,
                deadline=self.deadline,
                start=r.start,
                phase="reached_shape/rescue",
                radius=self.scp.initial_radius,
                stop=self.reached_stop,
                t0=self.t0,
                dominated=self.dominated,
            )
            new = self.judge(r.label, r.start, out.x, r.free, out.evaluation)
            self.record(new, out)
            new.outcomes = [*r.outcomes, out]
            if new.key <= r.key:
                new.source = out
                return new
            r.outcomes = new.outcomes
            return r

        return self.polished(run, attempt)

    def carry(self, outcome: SCPOutcome) -> None:
        """The next phase starts from this phase's trust radius (kept within sane bounds:
        a collapsed radius would cripple the next model, a huge one waste its first steps)."""
        self.radius = float(np.clip(outcome.radius, 1e-2, self.scp.initial_radius))

    def torque_phase(self, label: str, start: int, mu0: FloatArray, free: FloatArray) -> _Run:
        ctx = self.ctx
        L = ctx.tentacle.links_per_segment
        q_d = [ctx.desired.at_step(k, L) for k in range(1, ctx.n + 1)]
        B0 = limit_field_changes(least_squares_fields(ctx, mu0, q_d), self.problem.max_field_change)
        out = run_scp(
            self.torque,
            ctx.pack(mu0, B0),
            free,
            replace(self.scp, tol_decrease=TORQUE_TOL_DECREASE),
            max_field_change=self.problem.max_field_change,
            deadline=self.deadline,
            start=start,
            phase="torque",
            radius=self.radius,
            t0=self.t0,
        )
        self.carry(out)
        run = self.judge(label, start, out.x, free)
        run.outcomes.append(out)
        run.source = out
        run.radius = self.radius
        return run

    def reached_phase(
        self, run: _Run, *, keep_better: bool = True, obstacles: bool = True, race: bool = True
    ) -> _Run:
        """The reached-shape phase from ``run``; the better of the two by key (or the new one
        with ``keep_better=False``). ``obstacles=False`` ignores them (the catheter).
        ``race``: a candidate's run, stopped when it is ``dominated`` (not the catheter's,
        which is a reference, nor the rod's refinement of the chosen design)."""
        if not self.options.reached_shape_phase or run.exact or self.out_of_time():
            return run
        opts = replace(
            self.scp,
            tol_merit=self.reached_tol,
            tol_decrease=REACHED_TOL_DECREASE,
            clearance=obstacles,
        )
        out = self.reached_run(run, opts, race=race)
        self.carry(out)
        new = self.judge(run.label, run.start, out.x, run.free, out.evaluation)
        if race:
            self.record(new, out)
        outcomes = [*run.outcomes, out]
        if new.key <= run.key or not keep_better:
            new.outcomes = outcomes
            new.source = out
            return new
        run.outcomes = outcomes  # the run is recorded; its x is not the one returned
        return run

    def reached_run(self, run: _Run, opts: SCPOptions, *, race: bool = True) -> SCPOutcome:
        """One reached-shape SCP run from ``run``: in the full space (the default), its
        result verified by one insertion, and continued by the nested method from the
        inserted states where the insertion lands on another branch; or nested throughout."""
        common = {
            "max_field_change": self.problem.max_field_change,
            "deadline": self.deadline,
            "start": run.start,
            "phase": "reached_shape",
            "t0": self.t0,
            "dominated": self.dominated if race else None,
        }
        if not self.full_space:
            return run_scp(self.reached, run.x, run.free, opts, radius=self.radius,
                           stop=self.reached_stop, initial=run.evaluation, **common)
        watch = BranchWatch(self.full, self.full_stop, VERIFY_EVERY)
        out = run_scp(self.full, run.x, run.free, opts, radius=self.radius,
                      stop=watch, initial=run.evaluation, **common)
        if watch.elsewhere is not None:
            # the watch ended the run: not an answer, whatever the loop's status says
            ev, same = watch.elsewhere, False
        else:
            ev, same = self.full.verify(out.evaluation)
        if not same and out.status is SCPStatus.DOMINATED:
            # not worth continuing from what is reached either: judged where it stopped
            same = True
        if not same and (out.status is SCPStatus.TIME_LIMIT or self.out_of_time()):
            # no time to continue: what is returned is what the insertion reaches, and the
            # run's own certificate (about the tracked equilibria) does not hold for it
            out.status = SCPStatus.TIME_LIMIT
            out.reason = "time limit; the insertion reaches another branch than the one tracked"
            same = True
        if same:
            w_c = clearance_weight(float(ev.r @ ev.r)) if opts.clearance else 0.0
            out.x, out.evaluation = ev.x, ev
            out.merit = merit(ev, opts.stability_margin, opts.stability_weight, w_c)
            return out
        # the insertion reaches another equilibrium than the one tracked: the nested method
        # takes over from what is reached (in 3-D: from the last point whose insertion
        # reached the tracked equilibria, see SPATIAL_FULL_SPACE)
        if self.ctx.dim == 3:
            ev = watch.good if watch.good is not None else run.evaluation
        nested = run_scp(self.reached, ev.x, run.free, opts, radius=out.radius,
                         stop=self.reached_stop, initial=ev, **common)
        nested.history = [*out.history, *nested.history]
        nested.iterations += out.iterations
        nested.endgame_steps += out.endgame_steps
        nested.reason += " (after a full-space run whose insertion reached another branch)"
        return nested

    def full_stop(self, ev: Evaluation) -> bool:
        """``reached_stop`` for tracked equilibria: verified by an insertion once the tracked
        shapes are the desired ones, stable and clear."""
        if ev.insertion is not None:
            return self.reached_stop(ev)
        if not (
            np.all(np.isfinite(ev.r))
            and float(ev.r @ ev.r) <= self.reached_tol
            and float(ev.margins.min()) > self.ctx.forward.stability_tol
            and ev.clearance_violation <= 0.0
        ):
            return False
        verified, same = self.full.verify(ev)
        return same and self.reached_stop(verified)

    def polish(self, run: _Run) -> _Run:
        """The reached-shape phase, with obstacles in two stages: first towards the desired
        shapes alone, then, if that touches, clear of the obstacles from there. Started far
        from the path, a chain overlaps many obstacles at once and the linearised clearance
        of its nearest pairs says too little; near the path only a few pairs are active.
        Returns the best by key of the start and both stages."""
        if not self.ctx.obstacles:
            return self.reached_phase(run)
        blind = self.reached_phase(run, keep_better=False, obstacles=False)
        best = min(run, blind, key=lambda r: r.key)
        if blind.depth <= 0.0 or blind.exact or self.out_of_time():
            return best
        clear = self.reached_phase(blind, keep_better=False)
        return min(best, clear, key=lambda r: r.key)


class _Progress:
    """Calls the caller's progress callback with a non-decreasing share in [0, 1]."""

    def __init__(self, callback: ProgressCallback | None) -> None:
        self.callback = callback
        self.done = 0.0

    def __call__(self, share: float) -> None:
        if self.callback is None:
            return
        self.done = max(self.done, min(1.0, share))
        self.callback(self.done)


def design(
    problem: DesignProblem,
    options: DesignOptions | None = None,
    *,
    progress: ProgressCallback | None = None,
) -> DesignResult:
    """Design magnetisation and fields so the *reached* shapes follow the desired path.

    ``progress``, if given, is called with the share of the work done [-], non-decreasing
    in [0, 1] (1 once, when the result is ready); it must be cheap and must not raise.
    Returns a DesignResult for every outcome of a well-posed problem (status says how it
    ended); raises ProblemError for an invalid one.
    The numba kernels it calls are compiled (or loaded from their disk cache) before its
    time limit's clock starts (forward.prepare_kernels).
    """
    prepare_kernels(spatial=problem.dim == 3,
                    fields=problem.source is not None and not isinstance(problem.source, Uniform))
    if problem.source is not None:  # --- field-source hook: coil currents (solvers/commands.py)
        from .commands import design_for_source

        if (sourced := design_for_source(problem, options, progress)) is not None:
            return sourced  # type: ignore[no-any-return]
    report = _Progress(progress)
    t0 = time.perf_counter()
    options = (options or DesignOptions()).resolved(problem.tentacle.n_links)
    check_size(problem, options)
    L = problem.tentacle.links_per_segment
    coarse_problem = at_resolution(problem, 1) if (options.cascade and L > 1) else problem
    coarse = _Design(coarse_problem, options, t0)
    job = coarse if coarse_problem is problem else _Design(problem, options, t0)
    at_problem = job  # the _Design of ``problem`` itself (job may become the rod's below)
    ctx = coarse.ctx
    n = ctx.n
    mode = problem.magnetization_mode
    polish_count = options.reached_shape_starts
    if polish_count is None:
        polish_count = FULL_SPACE_REACHED_STARTS if job.full_space else NESTED_REACHED_STARTS
    axial = axial_magnetization(problem.tentacle, problem.environment)
    fixed_all = np.zeros(n)
    q_d = [ctx.desired.at_step(k, 1 if coarse is not job else L) for k in range(1, n + 1)]
    spatial = ctx.dim == 3
    notes: list[str] = []  # warnings: what the caller asked for and did not get
    skipped: list[str] = []  # diagnostics: parts of the method not run here

    baseline: _Run | None = None
    variants: list[_Run] = []  # every tip-driven design tried: all are candidates
    if problem.compare_baseline or mode in ("optimize", "axial"):
        B_ls = limit_field_changes(least_squares_fields(ctx, axial, q_d), problem.max_field_change)
        baseline = job.judge(TIP_LEAST_SQUARES, 0, ctx.pack(axial, B_ls), fixed_all)
        variants.append(baseline)
        if problem.compare_baseline or mode == "axial":
            # the catheter the design is compared with gets the same treatment: its fields
            # through the torque phase (stable desired shapes), then the reached-shape phase
            variants.append(job.move(coarse.torque_phase(TIP_DESIRED, 0, axial, fixed_all)))
            baseline = min(variants, key=lambda r: r.key)
    report(0.05)

    runs: list[_Run] = []
    if mode == "optimize":
        rng = np.random.default_rng(options.seed)
        free = np.ones(n)
        if not spatial:
            free[0] = 0.0  # the gauge (in 3-D there is none)
        for s in range(options.starts):
            if s > 0 and coarse.out_of_time():
                break
            mu0 = axial if s == 0 else _random_magnetization(ctx, rng)
            run = coarse.torque_phase(_start_label(s), s + 1, mu0, free)
            runs.append(job.move(run))
            report(0.05 + 0.5 * (s + 1) / options.starts)
            if runs[-1].exact:
                break  # the answer is known
    elif mode == "fixed":
        mu_fixed = np.asarray(problem.fixed_magnetization, dtype=np.float64)
        runs.append(job.move(coarse.torque_phase("fixed magnetization", 1, mu_fixed, fixed_all)))
    report(0.55)
    job.radius = coarse.radius

    # --- lift hook (solvers/lift.py): a 3-D problem lying in z = 0 gets its planar design,
    # lifted, as one more candidate, so the 3-D design is never further off than a planar
    # design that is stable in 3-D; judged before the reached-shape phase, so that the 3-D
    # work it already dominates is not done
    lifted: _Run | None = None
    if spatial and mode == "optimize" and not any(r.exact for r in runs) \
            and not job.out_of_time():
        from .lift import dominated, lifted_candidate

        lifted = lifted_candidate(job, problem, options, free)
    # --- end of the lift hook

    # the reached-shape phase is the expensive one: the most promising candidates only, and
    # none once one of them reaches the desired shapes
    runs.sort(key=lambda r: r.promise)
    ranked = [r.promise for r in runs]  # as ranked for it (solvers/starts.py ranks by it)
    for i in range(min(polish_count, len(runs))):
        if any(r.exact for r in runs) or job.out_of_time():
            break
        if lifted is not None and dominated(runs[i].promise, lifted):
            break  # (ranked by promise: every later one is dominated too)
        # each candidate is polished from the radius of its own torque phase, not from
        # whichever run went before: what a start becomes must not depend on the others
        # (start 0 is the same for every seed, so its candidate must be too)
        if runs[i].radius is not None:
            job.radius = runs[i].radius
        runs[i] = job.polished(runs[i], job.polish)
        report(0.55 + 0.3 * (i + 1) / max(1, polish_count))
        runs[i + 1 :] = sorted(runs[i + 1 :], key=lambda r: r.promise)

    if lifted is not None:
        runs.append(lifted)

    # no candidate follows the path yet: one more start, from the relaxation of the paper's
    # objective, the same whatever the seed (solvers/starts.py)
    if mode == "optimize" and not job.out_of_time():
        from .starts import relaxation_candidate

        extra = relaxation_candidate(coarse, job, [*runs, *variants], options.starts + 1, free,
                                     ranked, polish_count)
        if extra is not None:
            runs.append(extra)

    # a near miss (less error than every admissible candidate, few faulty steps) gets driven
    # towards admissibility before the design falls back on a worse admissible one
    near = _near_miss(runs)
    if near is not None and not job.out_of_time():
        i = runs.index(near)
        runs[i] = job.rescue(near)
    for i in sorted(range(len(runs)), key=lambda i: runs[i].key)[:polish_count]:
        if lifted is not None and runs[i] is not lifted and dominated(runs[i].key, lifted):
            continue
        if runs[i].rms > job.ctx.tentacle.radius and not job.out_of_time():
            runs[i] = job.rescue(runs[i])

    # the catheter it is compared with gets its fields optimised for the reached shape too
    if (
        baseline is not None
        and (problem.compare_baseline or mode == "axial")
        and not job.out_of_time()
    ):
        closest = min(variants, key=lambda r: (r.rms, r.bad))
        variants.append(job.reached_phase(closest, keep_better=False, obstacles=False,
                                          race=False))
        if variants[-1] is not closest:  # (unchanged when the phase had nothing to do)
            variants[-1].label = TIP_REACHED
    if variants:
        # the catheter it is compared with: the tip-driven design of least error, contacts
        # and all (the conventional catheter does touch); every variant competes as a
        # candidate, ranked by admissibility first
        baseline = min(variants, key=lambda r: (r.rms, r.bad))
    report(0.9)

    # the refinement runs inside the design's time: with none left, the design stays on its
    # own model (and says time_limit)
    if options.refine_on_rod and not job.out_of_time():
        rod = _Design(at_resolution(problem, ROD_RESOLUTION, StiffnessRule.CONSISTENT), options, t0)
        rod.radius = job.radius
        runs = [rod.move(r) for r in sorted(runs, key=lambda r: r.key)[:1]]
        if runs and not rod.out_of_time():
            runs[0] = rod.reached_phase(runs[0], race=False)
        if baseline is not None:
            baseline = rod.move(baseline)
            if problem.compare_baseline and not rod.out_of_time():
                baseline = rod.reached_phase(baseline, race=False)
            variants = [baseline]
        job = rod

    pool = list(runs)
    if mode in ("optimize", "axial"):
        pool += variants  # the guarantee: never worse than a tip-driven design
    best = min(pool, key=lambda r: r.key)
    result = _result(job, best, pool, baseline, runs, timed_out=coarse.timed_out or job.timed_out)
    # --- certificate hook (solvers/certificate.py): a lower bound on the paper's residual of
    # any design on this path; it neither changes nor delays the choice of the design above
    from .certificate import certify_or_none, estimated_cost_s, should_certify

    if spatial:
        if options.certificate or should_certify(options.certificate, n):
            skipped.append("certificate: its relaxation is planar only")
        if options.certificate:
            notes.append("certificate skipped: its relaxation is planar only")
    elif should_certify(options.certificate, n):
        left = options.time_limit_s - (time.perf_counter() - t0)
        if estimated_cost_s(n) <= max(left, 0.0) or options.certificate is None:
            cert = certify_or_none(problem, at_problem.torque)
            result = replace(result, certificate=cert, solve_time_s=time.perf_counter() - t0)
        else:
            result = replace(result, warnings=(*result.warnings, (
                f"certificate skipped: its relaxation would take about "
                f"{estimated_cost_s(n):.3g} s at {n} segments, more than the "
                f"{max(left, 0.0):.3g} s left of solver.time_limit_s")))
    # --- end of the certificate hook
    if notes or skipped:
        result = replace(result, warnings=(*result.warnings, *notes), skipped=tuple(skipped))
    report(1.0)
    return result


def _near_miss(runs: list[_Run]) -> _Run | None:
    """The candidate of least error among those with 1..RESCUE_MAX_FAULTY faulty steps, if
    it has less error than every admissible one."""
    faulty = [r for r in runs if 0 < r.bad <= RESCUE_MAX_FAULTY]
    if not faulty:
        return None
    near = min(faulty, key=lambda r: r.rms)
    admissible = [r.rms for r in runs if r.bad == 0]
    return near if not admissible or near.rms < min(admissible) else None


def step_faults(shapes: tuple[Shape, ...], min_clearance: float) -> tuple[StepFault, ...]:
    """The faulty steps of a candidate, each with its causes and a sentence saying them."""
    out = []
    for s in shapes:
        causes = faults(s)
        if not causes:
            continue
        words = []
        if "not_converged" in causes:
            words.append(f"the equilibrium was not solved to tolerance (residual "
                         f"{s.residual_norm:.2e} N m)")
        if "unstable" in causes:
            words.append("the shape is not a stable equilibrium")
        if "snap_through" in causes:
            words.append("the tentacle snaps through on its way to this shape")
        if "contact" in causes:
            obs = ", ".join(str(o) for o in sorted({c.obstacle for c in s.contacts}))
            if s.min_clearance < 0.0:
                words.append(f"it overlaps obstacle(s) {obs} by {-s.min_clearance * 1e3:.2f} mm")
            else:
                words.append(f"it comes within {s.min_clearance * 1e3:.2f} mm of obstacle(s) "
                             f"{obs} (required {min_clearance * 1e3:.2f} mm)")
        out.append(StepFault(step=s.step, causes=causes,
                             detail=f"step {s.step}: " + " and ".join(words)))
    return tuple(out)


def _run_status(run: _Run) -> DesignStatus:
    return DesignStatus.CONVERGED if run.source is None else _STATUS[run.source.status]


def _candidate(job: _Design, run: _Run) -> Candidate:
    ctx = job.ctx
    mu, B = ctx.unpack(run.x)
    res = float(np.linalg.norm(paper_residual(ctx.tentacle, ctx.environment, ctx.desired, mu, B)))
    metrics = compute_metrics(run.shapes, ctx.desired, ctx.tentacle, res)
    return Candidate(
        label=run.label,
        magnetization=mu,
        fields=B,
        shapes=run.shapes,
        metrics=metrics,
        assessment=assess(
            run.shapes,
            B,
            metrics,
            max_field=ctx.max_field,
            min_clearance=ctx.min_clearance,
            has_obstacles=bool(ctx.obstacles),
            radius=ctx.tentacle.radius,
        ),
        bad_steps=run.bad,
        score=run.rms,
        faults=step_faults(run.shapes, ctx.min_clearance),
        status=_run_status(run).value,
    )


# what each candidate is (diagnostics.selected, .candidates[].label): the tip-driven catheter
# in its three forms, and the shape-forming design of each start (counted from 1)
TIP_LEAST_SQUARES = "tip-driven, least-squares fields"
TIP_DESIRED = "tip-driven, fields optimised for the desired shape"
TIP_REACHED = "tip-driven, fields optimised for the reached shape"

# the phases in a researcher's words (the iteration log keeps the phase names)
_PHASE_WORDS = {
    "torque": "fitted so that the desired shapes are balanced equilibria",
    "reached_shape": "refined on the shapes the tentacle actually reaches",
}


def _start_label(s: int) -> str:
    """Start s (0-based) as a person counts it, with what it started from."""
    return f"start {s + 1} ({'axial' if s == 0 else 'random'} magnetisation)"


def _status(job: _Design, best: _Run) -> tuple[DesignStatus, str]:
    """The status of the run that produced the returned x (not of a later run from it that
    ended worse and was dropped), or time_limit when the design as a whole was cut short."""
    src = best.source
    if src is None:
        # the closed-form tip-driven design: nothing iterative was needed for it
        status = DesignStatus.TIME_LIMIT if job.timed_out else DesignStatus.CONVERGED
        return status, f"chose {best.label}, computed in closed form"
    status = _STATUS[src.status]
    if job.timed_out:
        # work the design meant to do (starts, phases) was cut short: the design as a whole
        # ended by its time limit, however the selected candidate's own run ended
        status = DesignStatus.TIME_LIMIT
    upto = best.outcomes[: next(i for i, o in enumerate(best.outcomes) if o is src) + 1] \
        if any(o is src for o in best.outcomes) else [src]
    phases = " then ".join(
        _PHASE_WORDS.get(o.history[0].phase.split("/")[0], "refined") if o.history else "refined"
        for o in upto
    )
    return status, f"chose {best.label}, {phases}; it stopped because {src.reason}"


def _not_near_the_path(job: _Design, best: _Run, pool: list[_Run]) -> str:
    """When the selected design misses the path by more than the tentacle's radius (full-shape
    RMS, 2-D): a sentence saying that no admissible design was found near the path, with the
    nearest miss and what fails in it; "" otherwise."""
    radius = job.ctx.tentacle.radius
    if best.rms <= radius:
        return ""
    mm = 1e3
    if best.bad == 0:
        head = (
            f"No admissible design was found near the path: the best admissible one, "
            f"{best.label}, is {best.rms * mm:.2f} mm off it (full-shape RMS), more than the "
            f"tentacle's radius ({radius * mm:.2f} mm), so it does not follow the path"
        )
    else:
        head = (
            f"No admissible design was found near the path: the selected one, {best.label}, "
            f"has faulty steps and is {best.rms * mm:.2f} mm off it (full-shape RMS), more "
            f"than the tentacle's radius ({radius * mm:.2f} mm)"
        )
    closer = [r for r in pool if r is not best and r.rms < best.rms]
    if not closer:
        return head + "; no candidate came closer."
    near = min(closer, key=lambda r: (r.bad, r.rms))
    what = "; ".join(f.detail for f in step_faults(near.shapes, job.ctx.min_clearance))
    return (
        f"{head}; the nearest miss is {near.label}, {near.rms * mm:.2f} mm off, which fails "
        f"at {what or 'no step'}."
    )


def _outcome(src: SCPOutcome | None) -> str:
    if src is None:
        return ""
    phase = src.history[0].phase if src.history else "?"
    return f"{phase}: {src.status.value} ({src.reason})"


def _result(
    job: _Design,
    best: _Run,
    pool: list[_Run],
    baseline: _Run | None,
    runs: list[_Run],
    *,
    timed_out: bool,
) -> DesignResult:
    problem = job.problem
    made: dict[int, Candidate] = {}  # each run's Candidate once (best and baseline are in pool)

    def candidate(run: _Run) -> Candidate:
        if id(run) not in made:
            made[id(run)] = _candidate(job, run)
        return made[id(run)]

    cand = candidate(best)
    base_cand = candidate(baseline) if (baseline and problem.compare_baseline) else None
    everything = [*runs, *([baseline] if baseline is not None else [])]
    outcomes = [o for r in everything for o in r.outcomes]
    history = tuple(sorted((rec for o in outcomes for rec in o.history), key=lambda r: r.time_s))
    # everything the result needs is built before the clock is read (the candidates' metrics
    # and assessments are 2-5 ms of a design): solve_time_s is the design's whole time, and
    # the time limit below judges all of it
    candidates = tuple(candidate(r) for r in sorted(pool, key=lambda r: r.key))
    warnings = design_warnings(problem, cand.shapes, stability_margin=job.options.stability_margin)
    far = _not_near_the_path(job, best, pool)
    solve_time = time.perf_counter() - job.t0
    # cut short anywhere (a phase's own SCP run that hit the deadline, a start or phase not
    # run) or over its limit at all: the work meant for this request did not fit its time,
    # and the answer may depend on the machine's load, so it is not final
    job.timed_out = (
        timed_out
        or any(o.status is SCPStatus.TIME_LIMIT for r in pool for o in r.outcomes)
        or any(o.status is SCPStatus.TIME_LIMIT for o in outcomes)
        or solve_time > job.options.time_limit_s
    )
    status, detail = _status(job, best)
    assessment = cand.assessment
    if far:
        detail = f"{detail}; {far[0].lower()}{far[1:].rstrip('.')}"
        warnings.insert(0, far)
        if assessment is not None:
            assessment = replace(assessment, summary=far)
    return DesignResult(
        status=status,
        message=status_message(status, detail),
        magnetization=cand.magnetization,
        fields=cand.fields,
        shapes=cand.shapes,
        desired_joint_angles=problem.desired.joint_angles,
        desired_points=problem.desired.points,
        metrics=cand.metrics,
        baseline=base_cand,
        warnings=tuple(warnings),
        iterations=sum(o.iterations + o.endgame_steps for o in outcomes),
        n_starts=len(runs) or 1,
        solve_time_s=solve_time,
        history=history,
        selected=best.label,
        optimized_on=model_name(job.ctx.tentacle),
        predicted_by=model_name(job.ctx.tentacle),
        candidates=candidates,
        assessment=assessment,
        tentacle=job.ctx.tentacle,
        outcome=_outcome(best.source),
    )


def model_name(tentacle: Tentacle) -> str:
    """"rigid_link" for the paper's one link per segment, "rod" at the rod's resolution,
    else "chain(L=...)"."""
    L = tentacle.links_per_segment
    if L == 1:
        return "rigid_link"
    if L >= ROD_RESOLUTION and tentacle.stiffness_rule is StiffnessRule.CONSISTENT:
        return "rod"
    return f"chain(L={L})"


def simulate_design(
    tentacle: Tentacle,
    environment: Environment,
    magnetization: FloatArray,
    fields: FloatArray,
    obstacles: tuple[ObstacleLike, ...] = (),
    desired: DesiredPath | None = None,
    *,
    min_clearance: float = 0.0,
    source: object | None = None,
) -> tuple[tuple[Shape, ...], Metrics | None, list[str]]:
    """Forward only: shapes, metrics (when a desired path is given) and warnings.

    ``source``: None (uniform: ``fields`` are the fields) or a solvers.sources Source whose
    commands per step are the rows of ``fields`` (forward.insert); the shapes then carry
    ``field_at_links``. The paper's residual at the desired shapes is defined for the uniform
    field only: with a non-uniform source the metrics' residual_norm is NaN."""
    shapes = insert(
        tentacle, environment, magnetization, fields, obstacles, min_clearance=min_clearance,
        source=source,
    ).shapes
    metrics = None
    if desired is not None:
        if desired.joint_angles.shape[0] != tentacle.n_links:
            raise ProblemError(
                "the path and the tentacle have different numbers of links", ("path",)
            )
        nonuniform = shapes[-1].field_at_links is not None
        res = math.nan if nonuniform else float(
            np.linalg.norm(paper_residual(tentacle, environment, desired, magnetization, fields))
        )
        metrics = compute_metrics(shapes, desired, tentacle, res)
    warnings = shape_warnings(shapes)
    if tentacle.links_per_segment == 1:
        warnings += validity_warnings("final shape", shapes[-1].joint_angles)
    return shapes, metrics, warnings


__all__ = [
    "EXACT_TOLERANCE",
    "DesignOptions",
    "DesignProblem",
    "bad_steps",
    "design",
    "disk_least_squares",
    "least_squares_fields",
    "simulate_design",
    "tip_driven_design",
]
