"""What a caller asks for: ``design(problem, options) -> DesignResult``.

Per start (deterministic from ``seed``):
  1. an initial magnetisation (start 0: axial, the tip-driven catheter; others: random
     directions) with the least-squares fields for it, clipped to |B| <= B_max;
  2. the *torque phase*: SCP on the paper's residual at the desired shapes, with the
     stability LMI at every step (so the desired shapes are stable equilibria, margin m);
  3. the *reached-shape phase*: SCP on the error of the forward-simulated shapes (the shape
     actually reached along the insertion), stability at the reached shapes.
The tip-driven baseline (mu_s = C e_ins for all s, only the fields optimised, same phases)
is itself a candidate, so a returned design never reaches a worse shape than the baseline.
Candidates are ranked by the shape they reach: first by the number of steps that are
unstable, snap through or touch an obstacle, then by the full-shape RMS error (2-D).

Gauge: rotating every mu_s and B(k) by one angle changes nothing (DESIGN.md §2), so mu_1 (the
tip segment) is fixed along its distal axis; the other 3n - 2 unknowns are free.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from .assessment import assess
from .errors import ProblemError
from .forward import simulate
from .metrics import compute_metrics, paper_residual, validity_warnings
from .model import Environment, FloatArray, StepModel, Tentacle, axial_magnetization, cross2
from .path import DesiredPath, ObstacleLike, Wall, obstacle_clearances
from .result import (
    Candidate,
    DesignResult,
    DesignStatus,
    IterationRecord,
    Metrics,
    Shape,
    status_message,
)
from .scp import (
    Context,
    ReachedShapeResidual,
    SCPOptions,
    SCPOutcome,
    TorqueResidual,
    auto_stability_rank,
    run_scp,
)
from .subproblem import Backend

MagnetizationMode = Literal["optimize", "axial", "fixed"]
MAX_FIELD_LIMIT = 1.0  # [T] beyond any electromagnetic navigation system


@dataclass(frozen=True, slots=True, kw_only=True)
class DesignProblem:
    """A design problem in SI units.

    max_field [T] bounds |B(k)|; max_field_change [T] optionally bounds |B(k+1) - B(k)|.
    fixed_magnetization (n, 2) [A m^2] body frame, used with magnetization_mode "fixed".
    """

    tentacle: Tentacle
    environment: Environment
    desired: DesiredPath
    obstacles: tuple[ObstacleLike, ...] = ()
    magnetization_mode: MagnetizationMode = "optimize"
    fixed_magnetization: FloatArray | None = None
    max_field: float = 0.02
    max_field_change: float | None = None
    compare_baseline: bool = True
    min_clearance: float = 0.0  # [m] every reached shape must keep this from every obstacle

    def __post_init__(self) -> None:
        n, L = self.tentacle.n_segments, self.tentacle.links_per_segment
        if self.desired.joint_angles.shape != (n * L,):
            raise ProblemError(
                f"desired chain has {self.desired.joint_angles.size} links, the tentacle {n * L}",
                ("path",),
            )
        if not (math.isfinite(self.max_field) and 0 < self.max_field <= MAX_FIELD_LIMIT):
            raise ProblemError(
                f"max_field must be in (0, {MAX_FIELD_LIMIT}] T, got {self.max_field!r}",
                ("actuation", "max_field_t"),
            )
        if self.max_field_change is not None and not (
            math.isfinite(self.max_field_change) and self.max_field_change > 0
        ):
            raise ProblemError(
                "max_field_change must be positive", ("actuation", "max_field_change_t")
            )
        if not (math.isfinite(self.min_clearance) and 0.0 <= self.min_clearance <= 1.0):
            raise ProblemError(
                f"min_clearance must be in [0, 1] m, got {self.min_clearance!r}",
                ("min_clearance_m",),
            )
        check_path_clearance(self.desired, self.tentacle, self.obstacles, self.min_clearance)
        if self.magnetization_mode not in ("optimize", "axial", "fixed"):
            raise ProblemError(
                f"unknown magnetization mode {self.magnetization_mode!r}", ("magnetization", "mode")
            )
        if self.magnetization_mode == "fixed":
            m = self.fixed_magnetization
            if m is None:
                raise ProblemError(
                    "fixed magnetization needs vectors", ("magnetization", "vectors_a_m2")
                )
            m = np.asarray(m, dtype=float)
            if m.shape != (n, 2) or not np.all(np.isfinite(m)):
                raise ProblemError(
                    f"fixed magnetization must be {n} finite [mx, my] pairs",
                    ("magnetization", "vectors_a_m2"),
                )
            C = self.tentacle.moment_magnitude
            if np.any(np.linalg.norm(m, axis=1) > 10 * C):
                raise ProblemError(
                    f"a magnetic moment exceeds 10 x the segment's saturation moment {C:.3g} A m^2",
                    ("magnetization", "vectors_a_m2"),
                )


def check_path_clearance(
    desired: DesiredPath,
    tentacle: Tentacle,
    obstacles: tuple[ObstacleLike, ...],
    min_clearance: float,
) -> None:
    """Raise ProblemError if the desired chain itself comes closer than ``min_clearance`` [m]
    to an obstacle: no design can then be both on the path and clear of it."""
    if not obstacles:
        return
    dist = obstacle_clearances(desired.points, tentacle.radius, obstacles)
    o, j = np.unravel_index(int(np.argmin(dist)), dist.shape)
    if dist[o, j] < min_clearance:
        a, b = desired.points[j], desired.points[j + 1]
        mid = 0.5 * (a + b)
        kind = "wall" if isinstance(obstacles[o], Wall) else "circle"
        raise ProblemError(
            f"the desired path comes within {dist[o, j] * 1e3:.3f} mm of obstacle {o} ({kind}) "
            f"near ({mid[0]:.4g}, {mid[1]:.4g}) m (link {j + 1}), closer than the required "
            f"min_clearance_m = {min_clearance * 1e3:.3f} mm (the tentacle radius "
            f"{tentacle.radius * 1e3:.3g} mm included): move the path or the obstacle",
            ("obstacles", int(o)),
        )


@dataclass(frozen=True, slots=True, kw_only=True)
class DesignOptions:
    """starts: initial points (start 0 is axial); time_limit_s: wall-clock budget [s];
    polish_starts: how many of the best torque-stage results get the reached-shape phase."""

    starts: int = 4
    seed: int = 0
    max_iterations: int = 200
    time_limit_s: float = 20.0
    backend: Backend = Backend.CLARABEL
    stability_margin: float = 0.05
    stability_rank: int | None = None  # None: auto_stability_rank(n * links_per_segment)
    reached_shape_phase: bool = True
    polish_starts: int = 2
    # finish with solvers.refine.refine_on_rod: the design re-optimised on the continuum rod,
    # shapes and metrics then predicted by the rod model
    refine_on_rod: bool = False
    scp: SCPOptions | None = field(default=None)

    def __post_init__(self) -> None:
        if not 1 <= self.starts <= 64:
            raise ProblemError("starts must be in 1..64", ("solver", "starts"))
        if self.max_iterations < 1:
            raise ProblemError("max_iterations must be positive", ("solver", "max_iterations"))
        if not (math.isfinite(self.time_limit_s) and self.time_limit_s > 0):
            raise ProblemError("time_limit_s must be positive", ("solver", "time_limit_s"))

    def resolved(self, n_links: int) -> DesignOptions:
        """These options with the automatic choices made for a chain of n_links links."""
        if self.stability_rank is not None:
            return self
        return replace(self, stability_rank=auto_stability_rank(n_links))

    def scp_options(self) -> SCPOptions:
        base = self.scp or SCPOptions()
        return replace(
            base,
            max_iterations=min(base.max_iterations, self.max_iterations),
            stability_margin=self.stability_margin,
            stability_rank=self.stability_rank
            if self.stability_rank is not None
            else base.stability_rank,
            backend=Backend(self.backend),
        )


def least_squares_fields(ctx: Context, mu: FloatArray, q_steps: list[FloatArray]) -> FloatArray:
    """Per step, the B (2,) [T] minimising ||lambda_k|| at shape q_k for magnetisation mu,
    then shrunk onto |B| <= B_max (lambda_k is affine in B(k): exact least squares)."""
    out = np.zeros((ctx.n, 2))
    for k, sm in enumerate(ctx.steps):
        q = q_steps[k]
        r0 = sm.gradient(q, mu, np.zeros(2))
        _, dr_dB, _, _ = sm.design_jacobians(q, mu, np.zeros(2))
        B, *_ = np.linalg.lstsq(dr_dB, -r0, rcond=None)
        nb = float(np.linalg.norm(B))
        if nb > ctx.max_field:
            B *= ctx.max_field / nb
        out[k] = B
    return out


def _random_magnetization(ctx: Context, rng: np.random.Generator) -> FloatArray:
    ang = rng.uniform(-math.pi, math.pi, ctx.n)
    ang[0] = 0.0  # the gauge: tip segment along its distal axis
    e = ctx.environment.e_ins
    base = math.atan2(e[1], e[0])
    return ctx.C * np.stack([np.cos(base + ang), np.sin(base + ang)], axis=1)


def _badness(shapes: tuple[Shape, ...]) -> int:
    return sum((not s.stable) + s.snap_through + bool(s.contacts) for s in shapes)


@dataclass(slots=True)
class _Run:
    label: str
    mu: FloatArray
    B: FloatArray
    shapes: tuple[Shape, ...]
    outcomes: list[SCPOutcome]
    score: tuple[int, float]
    free: FloatArray


def _torque_stage(
    ctx: Context,
    label: str,
    mu0: FloatArray,
    free: FloatArray,
    problem: DesignProblem,
    options: DesignOptions,
    deadline: float,
    start: int,
) -> _Run:
    """Initial fields by least squares, then SCP on the paper residual with stability."""
    opts = options.scp_options()
    L = ctx.tentacle.links_per_segment
    q_d = [ctx.desired.at_step(k, L) for k in range(1, ctx.n + 1)]
    B0 = least_squares_fields(ctx, mu0, q_d)
    out = run_scp(
        ctx,
        TorqueResidual(ctx),
        ctx.pack(mu0, B0),
        free,
        opts,
        max_field_change=problem.max_field_change,
        deadline=deadline,
        start=start,
        phase="torque",
    )
    mu, B = ctx.unpack(out.x)
    shapes = simulate(
        ctx.tentacle, ctx.environment, mu, B, ctx.obstacles, min_clearance=ctx.min_clearance
    )
    return _Run(label, mu, B, shapes, [out], _score(ctx, shapes), free)


def _shape_stage(
    ctx: Context,
    run: _Run,
    problem: DesignProblem,
    options: DesignOptions,
    deadline: float,
    start: int,
) -> _Run:
    """SCP on the reached shapes from a torque-stage result; keeps whichever reaches better."""
    if not options.reached_shape_phase or time.perf_counter() >= deadline:
        return run
    out = run_scp(
        ctx,
        ReachedShapeResidual(ctx),
        ctx.pack(run.mu, run.B),
        run.free,
        options.scp_options(),
        max_field_change=problem.max_field_change,
        deadline=deadline,
        start=start,
        phase="reached_shape",
    )
    mu, B = ctx.unpack(out.x)
    shapes = out.evaluation.shapes or simulate(
        ctx.tentacle, ctx.environment, mu, B, ctx.obstacles, min_clearance=ctx.min_clearance
    )
    score = _score(ctx, shapes)
    if score <= run.score:
        return _Run(run.label, mu, B, shapes, [*run.outcomes, out], score, run.free)
    return _Run(run.label, run.mu, run.B, run.shapes, [*run.outcomes, out], run.score, run.free)


def _score(ctx: Context, shapes: tuple[Shape, ...]) -> tuple[int, float]:
    m = compute_metrics(shapes, ctx.desired, ctx.tentacle, 0.0)
    return (_badness(shapes), m.shape_rms)


def _candidate(ctx: Context, run: _Run) -> Candidate:
    res = float(
        np.linalg.norm(paper_residual(ctx.tentacle, ctx.environment, ctx.desired, run.mu, run.B))
    )
    metrics = compute_metrics(run.shapes, ctx.desired, ctx.tentacle, res)
    return Candidate(
        label=run.label,
        magnetization=run.mu,
        fields=run.B,
        shapes=run.shapes,
        metrics=metrics,
        assessment=assess(
            run.shapes,
            run.B,
            metrics,
            max_field=ctx.max_field,
            min_clearance=ctx.min_clearance,
            has_obstacles=bool(ctx.obstacles),
        ),
        score=run.score[1] + run.score[0],
    )


ProgressCallback = Callable[[float], None]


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
    """
    report = _Progress(progress)
    options = (options or DesignOptions()).resolved(problem.tentacle.n_links)
    t0 = time.perf_counter()
    deadline = t0 + options.time_limit_s
    ctx = Context(
        tentacle=problem.tentacle,
        environment=problem.environment,
        desired=problem.desired,
        obstacles=tuple(problem.obstacles),
        max_field=problem.max_field,
        stability_rank=options.stability_rank,
        min_clearance=problem.min_clearance,
    )
    n = ctx.n
    rng = np.random.default_rng(options.seed)
    runs: list[_Run] = []
    baseline_run: _Run | None = None
    axial = axial_magnetization(problem.tentacle, problem.environment)
    fixed_all = np.zeros(n)
    need_baseline = problem.compare_baseline or problem.magnetization_mode in ("optimize", "axial")
    if need_baseline:
        # first, and fully polished: the guarantee that no returned design reaches a worse
        # shape than the tip-driven catheter must survive a tight time limit
        baseline_run = _torque_stage(
            ctx, "tip-driven", axial, fixed_all, problem, options, deadline, 0
        )
        baseline_run = _shape_stage(ctx, baseline_run, problem, options, deadline, 0)
    if problem.magnetization_mode == "optimize":
        free = np.ones(n)
        free[0] = 0.0  # gauge
        report(0.1)
        for s in range(options.starts):
            if s > 0 and time.perf_counter() > deadline:
                break
            mu0 = axial if s == 0 else _random_magnetization(ctx, rng)
            runs.append(
                _torque_stage(ctx, f"start {s}", mu0, free, problem, options, deadline, s + 1)
            )
            report(0.1 + 0.4 * (s + 1) / options.starts)
    elif problem.magnetization_mode == "fixed":
        mu_fixed = np.asarray(problem.fixed_magnetization, dtype=float)
        runs.append(
            _torque_stage(
                ctx, "fixed magnetization", mu_fixed, fixed_all, problem, options, deadline, 1
            )
        )
    # the reached-shape phase is the expensive one (a forward insertion per iteration): it
    # polishes only the most promising torque-stage results, ranked by the shape they reach
    runs.sort(key=lambda r: r.score)
    n_polish = options.polish_starts
    polished = []
    for i, r in enumerate(runs):
        if i < n_polish:
            r = _shape_stage(ctx, r, problem, options, deadline, i + 1)
        polished.append(r)
        report(0.5 + 0.45 * (i + 1) / max(1, len(runs)))
    runs = polished
    if baseline_run is not None and problem.magnetization_mode in ("optimize", "axial"):
        runs.append(baseline_run)

    best = min(runs, key=lambda r: r.score)
    all_outcomes = [o for r in runs for o in r.outcomes]
    if baseline_run is not None and not any(r is baseline_run for r in runs):
        all_outcomes += baseline_run.outcomes
    history = tuple(rec for o in all_outcomes for rec in o.history)
    iterations = sum(o.iterations for o in all_outcomes)
    timed_out = time.perf_counter() > deadline or any(o.timed_out for o in all_outcomes)
    if timed_out:
        status = DesignStatus.TIME_LIMIT
    elif any(o.failed for o in best.outcomes):
        status = DesignStatus.SUBPROBLEM_FAILED
    elif all(o.converged for o in best.outcomes):
        status = DesignStatus.CONVERGED
    elif any(o.inaccurate for o in best.outcomes):
        status = DesignStatus.SUBPROBLEM_INACCURATE
    else:
        status = DesignStatus.MAX_ITERATIONS
    cand = _candidate(ctx, best)
    base_cand = (
        _candidate(ctx, baseline_run) if (baseline_run and problem.compare_baseline) else None
    )
    warnings = design_warnings(problem, best.mu, best.B, best.shapes)
    detail = f"selected {best.label}; " + "; ".join(o.reason for o in best.outcomes)
    result = DesignResult(
        status=status,
        message=status_message(status, detail),
        magnetization=best.mu,
        fields=best.B,
        shapes=best.shapes,
        desired_joint_angles=problem.desired.joint_angles,
        desired_points=problem.desired.points,
        metrics=cand.metrics,
        baseline=base_cand,
        warnings=tuple(warnings),
        iterations=iterations,
        n_starts=len([r for r in runs if r is not baseline_run]) or 1,
        solve_time_s=time.perf_counter() - t0,
        history=history,
        selected=best.label,
        optimized_on="rigid_link",
        candidates=tuple(_candidate(ctx, r) for r in runs),
        assessment=cand.assessment,
    )
    if not options.refine_on_rod:
        report(1.0)
        return result
    from .refine import refine_on_rod  # refine builds on this module: a top import would cycle

    remaining = deadline - time.perf_counter()
    if remaining <= 0.0:
        return replace(
            result,
            warnings=(*result.warnings, "no time left to refine the design on the rod model"),
        )
    refined = refine_on_rod(problem, result, replace(options, time_limit_s=remaining))
    report(1.0)
    return refined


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


def design_warnings(
    problem: DesignProblem, mu: FloatArray, B: FloatArray, shapes: tuple[Shape, ...]
) -> list[str]:
    """Human-readable warnings about validity, safety and the path itself."""
    t, env = problem.tentacle, problem.environment
    out = validity_warnings("desired path", problem.desired.joint_angles)
    if shapes:
        out += validity_warnings("predicted final shape", shapes[-1].joint_angles)
    out += list(shape_warnings(shapes))
    # a field more than 90 degrees from a magnet pushes it towards anti-parallel (destabilising)
    for s in shapes:
        sm = StepModel(t, env, s.step)
        k = sm.kin(s.joint_angles)
        mb = sm.world_moments(k.theta, mu)
        Bk = B[s.step - 1]
        if np.linalg.norm(Bk) == 0:
            continue
        ang = np.degrees(np.abs(np.arctan2(cross2(mb, np.broadcast_to(Bk, mb.shape)), mb @ Bk)))
        bad = np.flatnonzero((ang > 90.0) & (sm.fraction > 0))
        if bad.size:
            segs = sorted({int(sm.segment[j]) + 1 for j in bad})
            out.append(
                f"step {s.step}: the field is more than 90 degrees from the magnetisation of "
                f"segment(s) {segs} (max {ang[bad].max():.0f} deg): held against its own torque"
            )
            break
    return out


def shape_warnings(shapes: tuple[Shape, ...]) -> list[str]:
    out = []
    for s in shapes:
        if s.snap_through:
            out.append(f"step {s.step}: the tentacle snaps through while the field ramps")
        if not s.stable:
            out.append(f"step {s.step}: the predicted shape is not a stable equilibrium")
        if s.contacts:
            obs = sorted({c.obstacle for c in s.contacts})
            out.append(
                f"step {s.step}: contact with obstacle(s) {obs} "
                f"(clearance {s.min_clearance * 1e3:.3f} mm)"
            )
    return out


def simulate_design(
    tentacle: Tentacle,
    environment: Environment,
    magnetization: FloatArray,
    fields: FloatArray,
    obstacles: tuple[ObstacleLike, ...] = (),
    desired: DesiredPath | None = None,
) -> tuple[tuple[Shape, ...], Metrics | None, list[str]]:
    """Forward only: shapes, metrics (when a desired path is given) and warnings."""
    shapes = simulate(tentacle, environment, magnetization, fields, obstacles)
    metrics = None
    if desired is not None:
        if desired.joint_angles.size != tentacle.n_links:
            raise ProblemError(
                "the path and the tentacle have different numbers of links", ("path",)
            )
        res = float(
            np.linalg.norm(paper_residual(tentacle, environment, desired, magnetization, fields))
        )
        metrics = compute_metrics(shapes, desired, tentacle, res)
    warnings = shape_warnings(shapes) + validity_warnings("final shape", shapes[-1].joint_angles)
    return shapes, metrics, warnings


__all__ = [
    "DesignOptions",
    "DesignProblem",
    "IterationRecord",
    "design",
    "least_squares_fields",
    "simulate_design",
]
