"""Sequential convex programming: linearise -> solve the convex subproblem -> accept/reject -> stop.

The loop works on any residual model of ``residuals.py`` (the torques at the desired
shapes, the reached shapes) and on the compiled subproblem of ``subproblem.py``.

The subproblem's step may leave the circle |mu_s| = C for its relaxation |mu_s| <= C (its
tightening term pulls it back); every trial point is projected exactly onto the circle and
the true merit is evaluated there:

    phi_w(x) = ||r(x)||^2 + w sum_k max(0, margin - lambda_k(x)),

lambda_k the stability margin of step k. The subproblem's objective is the model of the same
phi_w (the same weight w in both, so a predicted decrease means what the merit will see).
A step is accepted when the ratio rho of actual to predicted decrease exceeds
``accept_ratio``; the trust radius (||.||_inf, scaled units) doubles when rho >
``expand_ratio`` and the step reached the boundary, and shrinks to a quarter of the step when
rho < ``shrink_ratio``. The trust radius a run ends with is handed to the next one.

Stopping rules:

* ``converged``, exact: phi <= ``tol_merit``;
* ``converged``, stationary: the model decrease at a unit trust radius is at most
  ``tol_decrease * phi``. The subproblem's model is convex, so its decrease at radius Delta
  is at least min(Delta, 1) times its decrease at radius 1: predicted / min(Delta, 1) bounds
  the unit-radius decrease from above, a test that does not depend on how far the radius has
  shrunk. It is only taken on an accurately solved subproblem, or on a rough one whose
  decrease stays below the threshold with ten times its error bound added;
* ``converged``, answer known: the caller's ``stop`` predicate holds (e.g. the reached shape
  is the desired one to the forward solver's tolerance);
* ``converged``, no further progress: the merit fell by less than ``tol_progress`` of itself
  over the last ``progress_window`` accepted steps (a crawl along a curved valley, or the
  noise floor of the forward solver, is not worth the time);
* ``stalled``: the trust radius fell below ``min_radius`` before a stationarity certificate
  (a collapsed radius is not convergence);
* ``max_iterations``, ``time_limit``; ``subproblem_failed``: no subproblem could be solved
  even at the smallest radius; ``subproblem_inaccurate``: the run stopped on a certificate
  (or a point) that only an inaccurately solved subproblem vouches for.

Early iterations solve the subproblem roughly (``Accuracy.ROUGH``: the step only has to
pass the ratio test); once the predicted decrease is small against the merit the loop
switches to fine solves, and it re-solves finely before it declares stationarity unless the
rough solve's decrease is below the threshold by far more than its accuracy.
When the loop stops the end-game takes Gauss-Newton steps on the circle (``endgame``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Protocol

import numpy as np

from . import _linearize_kernels as _lk
from .curvature import curvature_rows
from .errors import SubproblemSolveError
from .model import FloatArray
from .residuals import Context, Evaluation
from .result import IterationRecord
from .subproblem import (
    Accuracy,
    Backend,
    LeastSquaresModel,
    SubproblemData,
    SubproblemKey,
    SubproblemSolution,
    block_qr,
    get_subproblem,
    rough_tolerance,
    tangential,
)

CIRCLE_WEIGHT = 0.1  # [-] the pull back to the circle, relative to the merit
ENDGAME_EXACTNESS = 1e-3  # [-] Gauss-Newton must predict ||r||^2 down by all but this share
# a rough solve certifies stationarity by itself when its decrease stays below the threshold
# with this many times its own error bound (twice the gap tolerance, of the merit) added
ROUGH_CERTIFICATE_SAFETY = 10.0


def auto_stability_rank(n_links: int) -> int:  # noqa: ARG001  (a function of the size by design)
    """Size of the per-step stability LMI when the caller does not choose one: the 2 softest
    modes, at every size.

    A 2x2 block is exactly a second-order cone, so the subproblem stays an SOCP (measured at
    n = 4: 0.35 ms per Clarabel solve against 0.8-1.4 ms with 3x3 and 4x4 PSD blocks, for
    the same designs); the softest modes are the ones that lose stability, and every
    reached shape is still checked on its whole spectrum.
    """
    return 2


class SCPStatus(StrEnum):
    CONVERGED = "converged"
    MAX_ITERATIONS = "max_iterations"
    TIME_LIMIT = "time_limit"
    STALLED = "stalled"
    SUBPROBLEM_INACCURATE = "subproblem_inaccurate"
    SUBPROBLEM_FAILED = "subproblem_failed"
    DOMINATED = "dominated"


@dataclass(frozen=True, slots=True, kw_only=True)
class SCPOptions:
    """Parameters of the SCP loop (scaled units [-] unless stated).

    max_iterations: SCP iterations of one run (the end-game's steps are counted apart).
    stability_margin: required margin of every step (chain.Chain.stability).
    stability_weight: w, the exact (L1) penalty on a margin shortfall in the merit.
    stability_rank: size of the per-step LMI (the softest modes); exact for kL <= rank.
    tol_merit: stop when phi <= tol_merit.
    tol_decrease: stop when the unit-radius model decrease <= tol_decrease * phi.
    rough_until: solve roughly while the predicted decrease exceeds this share of phi.
    endgame_steps: Gauss-Newton steps on the circle after the loop.
    tol_progress, progress_window: stop when the merit fell by less than tol_progress (a
        share of it) over the last progress_window accepted steps: the run is crawling.
    clearance: penalise a shortfall of clearance to the obstacles (an exact penalty); off,
        the run ignores obstacles (the conventional catheter it is compared with).
    """

    max_iterations: int = 60
    initial_radius: float = 0.3
    min_radius: float = 1e-8
    max_radius: float = 2.0
    accept_ratio: float = 0.05
    shrink_ratio: float = 0.25
    expand_ratio: float = 0.75
    stability_margin: float = 0.05
    stability_weight: float = 10.0
    stability_rank: int = 4
    tol_merit: float = 1e-20
    tol_decrease: float = 1e-4
    rough_until: float = 1e-2
    endgame_steps: int = 12
    tol_progress: float = 0.02
    progress_window: int = 3
    clearance: bool = True
    backend: Backend = Backend.CLARABEL


class Residual(Protocol):
    """A residual model: values at x (cheaply near an accepted point), full confirmation,
    and the linearisation at an accepted point (residuals.py)."""

    ctx: Context

    def evaluate(self, x: FloatArray, near: Evaluation | None = None) -> Evaluation: ...

    def confirm(self, ev: Evaluation) -> Evaluation: ...

    def linearize(self, ev: Evaluation) -> Evaluation: ...


@dataclass(slots=True)
class SCPOutcome:
    """How one run ended: the final (confirmed, linearised) evaluation and its merit."""

    x: FloatArray
    evaluation: Evaluation
    merit: float
    status: SCPStatus
    reason: str
    iterations: int
    radius: float
    history: list[IterationRecord] = field(default_factory=list)
    endgame_steps: int = 0

    @property
    def converged(self) -> bool:
        return self.status is SCPStatus.CONVERGED


def project(
    x: FloatArray, n: int, free_mu: FloatArray | None = None, field_bound: float = 1.0,
    *, compiled: bool = True,
) -> FloatArray:
    """Exact projection: |mu_s| = 1 (scaled) for every free segment, |B_k| <= field_bound.

    x has 2 dim n entries (dim 2 or 3, from its length). Fixed moments (free_mu = 0, e.g. a
    user's fixed magnetisation) keep their magnitude. ``field_bound`` is 1 (|B| <= B_max)
    for Clarabel; the OSQP subproblem bounds B by an inscribed polygon (polyhedron), so its
    iterates stay in that polytope's inscribed ball. In the plane by a compiled kernel
    (``_linearize_kernels.project_planar``: the same numbers); ``compiled=False`` the NumPy
    code below (its reference).
    """
    y = np.array(x, dtype=np.float64)  # a copy
    dim = len(y) // (2 * n)
    if compiled and dim == 2 and y.ndim == 1:
        has_free = free_mu is not None
        free = (np.ascontiguousarray(free_mu, dtype=np.float64) if has_free
                else np.ones(0))
        _lk.project_planar(y, n, free, has_free, float(field_bound))
        return y
    mu = y[: dim * n].reshape(n, dim)
    nrm = np.linalg.norm(mu, axis=1)
    ok = nrm > 1e-9
    if free_mu is not None:
        ok &= free_mu > 0
    mu[ok] /= nrm[ok, None]
    B = y[dim * n :].reshape(n, dim)
    bn = np.linalg.norm(B, axis=1)
    big = bn > field_bound
    B[big] *= field_bound / bn[big, None]
    return y


def _tangential_blocks(
    blocks: list[FloatArray], mu: FloatArray, free_mu: FloatArray
) -> list[FloatArray]:
    """``tangential`` of every step's LMI Jacobian at once (one stacked call, then split)."""
    sizes = np.cumsum([len(b) for b in blocks])[:-1]
    return np.split(tangential(np.vstack(blocks), mu, free_mu), sizes)


def _least_squares_model(
    ev: Evaluation, mu: FloatArray, free_mu: FloatArray, n: int, dim: int
) -> LeastSquaresModel:
    """The structured factorisation of the iteration's least-squares model: Gauss-Newton
    along the circles, or, where the evaluation carries the exact curvature (the planar
    full-space reached shapes with ``fullspace.EXACT_CURVATURE``), each step's exact
    quadratic model made convex (``curvature.curvature_rows``, its ``MODE``: the same
    structure, so the same compiled subproblem)."""
    assert ev.J is not None
    if ev.curvature is not None and dim == 2:
        J, r, bounds = curvature_rows(ev.J, ev.r, ev.bounds, ev.curvature, mu, free_mu)
        return block_qr(J, r, bounds, n, dim)
    return block_qr(tangential(ev.J, mu, free_mu), ev.r, ev.bounds, n, dim)


def _hold_fixed(d: FloatArray, free_mu: FloatArray) -> FloatArray:
    """The step with the fixed moments' entries exactly zero (the subproblem's equality
    holds them only to its tolerance, and a fixed moment is never re-normalised)."""
    out = d.copy()
    dim = len(d) // (2 * len(free_mu))
    for s in np.flatnonzero(free_mu <= 0):
        out[dim * s : dim * s + dim] = 0.0
    return out


def merit(ev: Evaluation, margin: float, weight: float, clearance_weight: float = 0.0) -> float:
    """phi = ||r||^2 + w sum_k max(0, margin - lambda_k) + w_c (clearance violation)."""
    return float(
        ev.r @ ev.r
        + weight * np.sum(np.maximum(0.0, margin - ev.margins))
        + clearance_weight * ev.clearance_violation
    )


def clearance_weight(phi: float) -> float:
    """The exact penalty on a clearance shortfall (scaled by dl), in merit units.

    Moving the shape by delta / dl changes the least-squares part by about 2 ||r|| delta / dl;
    ten times ||r|| outweighs that, so the model never trades clearance for error, with a
    floor that keeps contact out of even an exact design's merit.
    """
    return 10.0 * math.sqrt(max(phi, 0.0)) + 1e-3


def effective_weight(opts: SCPOptions, phi: float) -> float:
    """The stability weight of an iteration: w, but at most 1e4 times the merit's scale.

    The subproblem's objective is divided by the merit; a slack weight far above the rest
    makes the interior-point method fail. The cap applies to the model *and* the merit of
    the iteration alike, so the ratio test compares like with like.
    """
    return min(opts.stability_weight, 1e4 * max(phi, 1e-6))


def feasible(
    ctx: Context, x: FloatArray, max_field_change: float | None, field_bound: float = 1.0
) -> bool:
    """|B_k| <= B_max (and the field-change bound) hold at scaled x, up to round-off."""
    n, dim = ctx.n, ctx.dim
    B = x[dim * n :].reshape(n, dim)
    if np.any(np.linalg.norm(B, axis=1) > field_bound * (1.0 + 1e-12)):
        return False
    if max_field_change is not None and n > 1:
        lim = max_field_change / ctx.max_field
        if np.any(np.linalg.norm(np.diff(B, axis=0), axis=1) > lim * (1 + 1e-12)):
            return False
    return True


@dataclass(slots=True)
class _Recorder:
    start: int
    phase: str
    t0: float
    records: list[IterationRecord] = field(default_factory=list)

    def __call__(
        self,
        it: int,
        phi: float,
        radius: float,
        status: str,
        predicted: float,
        actual: float,
        accepted: bool,
        step_length: float = 1.0,
        phase: str | None = None,
    ) -> None:
        self.records.append(
            IterationRecord(
                start=self.start,
                phase=phase or self.phase,
                iteration=it,
                merit=phi,
                predicted_decrease=predicted,
                actual_decrease=actual,
                trust_radius=radius,
                accepted=accepted,
                subproblem_status=status,
                time_s=time.perf_counter() - self.t0,
                step_length=step_length,
            )
        )


def run_scp(
    residual: Residual,
    x0: FloatArray,
    free_mu: FloatArray,
    opts: SCPOptions,
    *,
    max_field_change: float | None,
    deadline: float,
    start: int = 0,
    phase: str = "",
    radius: float | None = None,
    stop: Callable[[Evaluation], bool] | None = None,
    t0: float | None = None,
    initial: Evaluation | None = None,
    dominated: Callable[[int, float], bool] | None = None,
) -> SCPOutcome:
    """Run the SCP loop from x0 (scaled). Never raises for non-convergence.

    ``initial``: the evaluation at x0 when the caller has it (confirmed); ``radius``: the
    trust radius to begin with (the last run's); ``stop``: a predicate on accepted
    evaluations that ends the run as converged ("the answer is known"); ``dominated``: a
    predicate on (iterations done, merit) that ends the run as ``dominated`` (another
    candidate is known to be far better, so this one is not worth finishing).
    """
    ctx = residual.ctx
    n, dim = ctx.n, ctx.dim
    key = SubproblemKey(
        n_segments=n,
        ranks=tuple(ctx.ranks()),
        backend=opts.backend,
        has_field_change=max_field_change is not None,
        clearance_rows=ctx.clearance_rows,
        dim=dim,
    )
    sub = get_subproblem(key)
    bound = sub.field_bound

    def proj(y: FloatArray) -> FloatArray:
        return project(y, n, free_mu, bound)

    delta = (max_field_change / ctx.max_field) if max_field_change is not None else 0.0
    record = _Recorder(start, phase, t0 if t0 is not None else time.perf_counter())
    margin = opts.stability_margin
    if initial is not None and np.array_equal(initial.x, proj(x0)):
        ev = initial if initial.linearized else residual.linearize(residual.confirm(initial))
    else:
        ev = residual.linearize(residual.confirm(residual.evaluate(proj(x0))))
    w_c = clearance_weight(float(ev.r @ ev.r)) if opts.clearance else 0.0
    memo: dict[tuple[int, float, float], tuple[Evaluation, float]] = {}

    def phi_of(e: Evaluation, weight: float, wc: float) -> float:
        """``merit(e, margin, weight, wc)``, once per evaluation and weights: the loop asks
        it again of the same point after every rejected trial and in the progress test."""
        key = (id(e), weight, wc)
        hit = memo.get(key)
        if hit is not None and hit[0] is e:
            return hit[1]
        if len(memo) > 32:  # the points of the last few iterations are all it asks about
            memo.clear()
        value = merit(e, margin, weight, wc)
        memo[key] = (e, value)
        return value

    phi = phi_of(ev, opts.stability_weight, w_c)
    radius = min(opts.max_radius, radius if radius is not None else opts.initial_radius)
    accuracy = Accuracy.ROUGH
    status, reason = SCPStatus.MAX_ITERATIONS, "the iteration limit was reached"
    inaccurate_point = False
    accepted_evs = [ev]  # the accepted points, for the no-progress rule
    factored: tuple[Evaluation, LeastSquaresModel, list[FloatArray]] | None = None
    it = 0
    while it < opts.max_iterations:
        if phi <= opts.tol_merit:
            status, reason = SCPStatus.CONVERGED, "it meets its target exactly"
            break
        if stop is not None and stop(ev):
            status, reason = SCPStatus.CONVERGED, "the reached shapes are the desired ones"
            break
        if time.perf_counter() > deadline:
            status, reason = SCPStatus.TIME_LIMIT, "the time limit was reached"
            break
        if dominated is not None and dominated(it, phi):
            status = SCPStatus.DOMINATED
            reason = "it stayed far behind a better candidate found before it"
            break
        it += 1
        w = effective_weight(opts, phi)
        w_c = clearance_weight(float(ev.r @ ev.r)) if opts.clearance else 0.0
        phi_w = phi_of(ev, w, w_c)
        mu_now = ev.x[: dim * n].reshape(n, dim)
        if factored is None or factored[0] is not ev:
            # the model's factorisation and the LMI's tangential Jacobians depend on the
            # iterate alone: after a rejected trial (a third or more of all iterations) the
            # next subproblem differs only in its radius or accuracy, and reuses them
            factored = (ev, _least_squares_model(ev, mu_now, free_mu, n, dim),
                        _tangential_blocks(ev.A, mu_now, free_mu))
        data = SubproblemData(
            model=factored[1],
            mu=ev.x[: dim * n].reshape(n, dim),
            B=ev.x[dim * n :].reshape(n, dim),
            free_mu=free_mu,
            M0=ev.M0,
            A=factored[2],
            radius=radius,
            margin=margin,
            field_change=delta,
            w_stability=w,
            w_circle=CIRCLE_WEIGHT * max(phi_w, 1e-6),
            G=ev.G,
            g=ev.g,
            w_clearance=w_c,
            scale=max(phi_w, 1e-6),
        )
        try:
            sol = sub.solve(data, accuracy)
        except SubproblemSolveError as exc:
            # a breakdown of the interior-point method on one subproblem is treated like an
            # unusable step: a smaller trust region gives it better-conditioned data
            sol = SubproblemSolution(f"solver_error: {exc}", np.zeros(sub.p), math.nan, math.nan)
        # the history says when OSQP stopped short and Clarabel solved the same QP
        label = f"{sol.status} (clarabel fallback)" if sol.fallback else sol.status
        if sol.status not in ("optimal", "optimal_inaccurate"):
            if accuracy is Accuracy.ROUGH:
                accuracy = Accuracy.FINE  # a rough solve that fails gets a fine one first
            else:
                radius *= 0.25
            record(it, phi_w, radius, label, 0.0, 0.0, False)
            if radius < opts.min_radius:
                status, reason = SCPStatus.SUBPROBLEM_FAILED, f"no step computable ({sol.status})"
                break
            continue
        predicted = sol.zero_value - sol.model_value
        step_scaled = float(np.max(np.abs(sol.d)))
        # a step inside the trust region is the model's own minimum, so its decrease is the
        # unit-radius decrease; a step on the boundary bounds it by predicted / radius
        interior = step_scaled < 0.99 * radius
        unit_decrease = predicted if interior else predicted / min(radius, 1.0)
        if unit_decrease <= opts.tol_decrease * phi_w + 1e-30:
            record(it, phi_w, radius, label, predicted, 0.0, False)
            # a certificate needs an accurate solve, unless the rough one's own accuracy
            # (ROUGH_CERTIFICATE_SAFETY times its gap, per unit radius) cannot lift its
            # decrease over the threshold: then a fine solve would only say the same again
            # (in the torque phase, whose threshold is 1e-2, that is most of its ends)
            slack = ROUGH_CERTIFICATE_SAFETY * 2.0 * rough_tolerance(opts.backend) * phi_w
            if accuracy is Accuracy.ROUGH and not (
                sol.status == "optimal"
                and not sol.fallback
                and unit_decrease + slack / (1.0 if interior else min(radius, 1.0))
                <= opts.tol_decrease * phi_w
            ):
                accuracy = Accuracy.FINE
                continue
            if sol.status == "optimal_inaccurate":
                status = SCPStatus.SUBPROBLEM_INACCURATE
                reason = "no small change improves it any further (an approximate judgement)"
            else:
                status, reason = SCPStatus.CONVERGED, "no small change improves it any further"
            break
        if accuracy is Accuracy.ROUGH and predicted < opts.rough_until * phi_w:
            accuracy = Accuracy.FINE
        x_new = proj(ev.x + _hold_fixed(sol.d, free_mu))
        ev_new = residual.evaluate(x_new, near=ev)
        phi_new = phi_of(ev_new, w, w_c)
        ratio = (phi_w - phi_new) / predicted
        if ratio > opts.accept_ratio and not ev_new.confirmed:
            # the prediction passed: only the full model (continuation, snap-through) decides
            ev_new = residual.confirm(ev_new)
            phi_new = phi_of(ev_new, w, w_c)
            ratio = (phi_w - phi_new) / predicted
        accepted = bool(ratio > opts.accept_ratio and math.isfinite(phi_new))
        step_inf = float(np.max(np.abs(x_new - ev.x)))
        if ratio < opts.shrink_ratio or not math.isfinite(ratio):
            radius = 0.25 * min(radius, max(step_inf, 1e-12))
        elif ratio > opts.expand_ratio and not interior:
            # the subproblem's step reached the trust boundary (the projected step is
            # shorter wherever a moment moved along its circle: judged by it, the radius of
            # a run whose moments move never grew, and the run crawled)
            radius = min(2.0 * radius, opts.max_radius)
        record(it, phi_w, radius, label, predicted, phi_w - phi_new, accepted)
        window = opts.progress_window
        if accepted:
            ev = residual.linearize(ev_new)
            w_c = clearance_weight(float(ev.r @ ev.r)) if opts.clearance else 0.0
            phi = phi_of(ev, opts.stability_weight, w_c)
            inaccurate_point = sol.status == "optimal_inaccurate"
            accepted_evs = [*accepted_evs[-window:], ev]
        if accepted and len(accepted_evs) > window and _no_progress(
            accepted_evs[0], ev, opts, w_c, phi_of
        ):
            status = SCPStatus.CONVERGED
            reason = (
                f"refining stopped paying: its last {window} improvements together removed "
                f"less than {100 * opts.tol_progress:g} % of the remaining mismatch"
            )
            break
        if radius < opts.min_radius:
            status, reason = SCPStatus.STALLED, "its steps shrank to nothing before it settled"
            break
    if inaccurate_point and status is SCPStatus.CONVERGED and phi > opts.tol_merit:
        status = SCPStatus.SUBPROBLEM_INACCURATE
        reason += "; its last refinement was computed only approximately"
    n_end = 0
    if status not in (SCPStatus.TIME_LIMIT, SCPStatus.SUBPROBLEM_FAILED, SCPStatus.DOMINATED) \
            and opts.endgame_steps:
        ev, phi, n_end = endgame(
            residual,
            ev,
            free_mu,
            opts,
            max_field_change,
            deadline,
            record,
            stop=stop,
            field_bound=bound,
        )
        if phi <= opts.tol_merit and status is not SCPStatus.CONVERGED:
            status, reason = SCPStatus.CONVERGED, reason + "; fine-tuning met its target exactly"
        elif phi <= opts.tol_merit:
            reason += "; fine-tuning met its target exactly"
    return SCPOutcome(
        x=ev.x,
        evaluation=ev,
        merit=phi,
        status=status,
        reason=reason,
        iterations=it,
        radius=radius,
        history=record.records,
        endgame_steps=n_end,
    )


def _no_progress(
    old: Evaluation, new: Evaluation, opts: SCPOptions, w_c: float,
    phi_of: Callable[[Evaluation, float, float], float] | None = None,
) -> bool:
    """The merit fell by less than ``tol_progress`` of itself from ``old`` to ``new``, both
    measured with the newest point's clearance weight: the weight follows ||r||, and merits
    carrying different weights can seem to stall (or to progress) when the other cannot."""
    margin, w = opts.stability_margin, opts.stability_weight
    if phi_of is None:  # (else run_scp's memo of merit at this margin)
        def phi_of(e: Evaluation, weight: float, wc: float) -> float:
            return merit(e, margin, weight, wc)
    return phi_of(new, w, w_c) >= (1.0 - opts.tol_progress) * phi_of(old, w, w_c)


def endgame(
    residual: Residual,
    ev: Evaluation,
    free_mu: FloatArray,
    opts: SCPOptions,
    max_field_change: float | None,
    deadline: float,
    record: _Recorder,
    *,
    stop: Callable[[Evaluation], bool] | None = None,
    field_bound: float = 1.0,
) -> tuple[Evaluation, float, int]:
    """Gauss-Newton on the circle, after the SCP loop.

    An interior-point solve resolves the subproblem to about its tolerance of the data's
    scale, which stalls the SCP once ||r||^2 is far below that. Where no inequality is
    active, the constrained problem is locally the unconstrained least squares on the
    manifold |mu_s| = C, so the minimum-norm Gauss-Newton step in the tangent coordinates
    (the angles of the free moments, and the fields) converges quadratically to an exact
    design. A step is kept only if it lowers the merit and keeps every constraint (|B| <=
    B_max, the field-change bound, the stability margin).
    """
    ctx = residual.ctx
    n, dim = ctx.n, ctx.dim
    margin = opts.stability_margin
    w_c = clearance_weight(float(ev.r @ ev.r)) if opts.clearance else 0.0
    phi = merit(ev, margin, opts.stability_weight, w_c)
    free_idx = np.flatnonzero(free_mu > 0)
    steps = 0
    for steps in range(1, opts.endgame_steps + 1):
        if phi <= opts.tol_merit or time.perf_counter() > deadline or (stop and stop(ev)):
            steps -= 1
            break
        mu = ev.x[: dim * n].reshape(n, dim)
        # tangent directions of the free moments (perp(mu_s) in the plane, two orthonormal
        # ones of the sphere's tangent plane in 3-D), then all field components
        nt = (dim - 1) * len(free_idx)
        T = np.zeros((2 * dim * n, nt + dim * n))
        for c, s in enumerate(free_idx):
            if dim == 2:
                T[2 * s : 2 * s + 2, c] = (-mu[s, 1], mu[s, 0])
            else:
                T[3 * s : 3 * s + 3, 2 * c : 2 * c + 2] = _tangent_basis(mu[s])
        T[dim * n :, nt:] = np.eye(dim * n)
        Jt = ev.J @ T
        dz, *_ = np.linalg.lstsq(Jt, -ev.r, rcond=None)
        predicted = float(ev.r @ ev.r - np.sum((ev.r + Jt @ dz) ** 2))
        if predicted < (1.0 - ENDGAME_EXACTNESS) * float(ev.r @ ev.r):
            # the end-game is for designs that can be exact: where Gauss-Newton itself
            # predicts a residual left, the SCP's stationary point is the answer
            steps -= 1
            break
        accepted = False
        alpha = 1.0
        phi_new = phi
        for _ in range(6):
            x_new = project(ev.x + alpha * (T @ dz), n, free_mu, field_bound)
            if feasible(ctx, x_new, max_field_change, field_bound):
                cand = residual.evaluate(x_new, near=ev)
                if _endgame_keeps(cand, ev, phi, opts, w_c):
                    cand = residual.confirm(cand)
                    if _endgame_keeps(cand, ev, phi, opts, w_c):
                        phi_new = merit(cand, margin, opts.stability_weight, w_c)
                        accepted = True
                        break
            alpha *= 0.25
        record(
            steps,
            phi,
            0.0,
            "gauss_newton",
            predicted,
            (phi - phi_new) if accepted else 0.0,
            accepted,
            step_length=alpha if accepted else 0.0,
            phase=f"{record.phase}/endgame",
        )
        if not accepted:
            break
        ev, phi = residual.linearize(cand), phi_new
    return ev, phi, steps


def _tangent_basis(u: FloatArray) -> FloatArray:
    """(3, 2): two orthonormal vectors perpendicular to u (3,), scaled by |u|."""
    nrm = float(np.linalg.norm(u))
    e = u / max(nrm, 1e-300)
    a = np.eye(3)[int(np.argmin(np.abs(e)))]
    t1 = np.cross(e, a)
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(e, t1)
    return nrm * np.stack([t1, t2], axis=1)


def _endgame_keeps(
    cand: Evaluation, ev: Evaluation, phi: float, opts: SCPOptions, w_c: float
) -> bool:
    phi_new = merit(cand, opts.stability_margin, opts.stability_weight, w_c)
    floor = min(opts.stability_margin, float(ev.margins.min()))
    return bool(
        phi_new < phi
        and np.all(cand.margins >= floor)
        and (not w_c or cand.clearance_violation <= ev.clearance_violation + 1e-15)
    )


__all__ = [
    "SCPOptions",
    "SCPOutcome",
    "SCPStatus",
    "auto_stability_rank",
    "effective_weight",
    "merit",
    "project",
    "run_scp",
]
