"""Designs that hold: refine a rigid-link design against the continuum rod model itself.

The rigid-link model (model.py) that ``design()`` optimises is a coarse stand-in for the
tentacle: with one link per segment and the paper's spring ``E I / dl`` a design that is
exact in the rigid-link model lands 0.4-0.7 mm off the path in the rod model (rod.py, the
elastica with the real plain/magnetic layout, which agrees with PyElastica within microns).
This module runs the *same* SCP machinery (scp.run_scp, the same compiled subproblem, trust
region, stability LMI, ratio test and Gauss-Newton polish) with a residual evaluated on the
rod, starting from the rigid-link design.

The residual (RodReachedShapeResidual)
--------------------------------------
First ReachedShapeResidual's layout (the subproblem works on a QR of [J r], so any row count
uses the compiled subproblem of the design's size): for every step k = 1..n and link
position j = 1..kL (L = links_per_segment of the problem),

    r_(k, j) = (p_rod^(k)(s_j) - c^d_(k, j)) / l,    s_j = (j - 1/2) l,  l = dl / L,

2-D, stacked step by step; ``p_rod^(k)(s)`` is the point of the rod at arclength s [m] from
the insertion point (rod_points_at) after the quasi-static follow-the-leader insertion
(rod_insertion), ``c^d`` the desired link centres. Then, with ``tip_weight`` w > 0, n more
2-D rows ``w (p_rod^(k)(k dl) - p^d_k) / l``: the tips. Without them the half segment beyond
the last centre is free, and the rod-optimal design lets it swing (built-in scenarios, one
start: tip RMS 0.8-2.1 mm and final tip 0.2-1.6 mm at tip_weight 0, against 0.03-0.16 mm
and 0.0-0.25 mm at 1, for full-shape errors 0.04-0.08 mm lower at 0). Scaled unknowns x
are Context's (mu / C, B / B_max).

Jacobian, by the implicit function theorem on each step's rod equilibrium
``grad_q U(q*, x) = 0`` (q the element relative angles, RodStepModel's q-space):

    dq*/dx = -H_q^{-1} d(grad_q U)/dx     (H_q = RodStepModel.hessian, the right-hand side
                                            RodStepModel.design_jacobians; B(k) enters step k)
    dp(s)/dtheta_e = w_e(s) h_e perp(d_e),  theta = cumsum(q)

with ``w_e(s)`` the share of element e lying before arclength s. It is the derivative of the
equilibrium the insertion ends on, *not* of the insertion path: where the rod snaps through
on the way, the derivative of the branch it lands on is what the ratio test then judges.
At a step whose end state is not a minimum the step's rows are zero (no implicit derivative).

Stability data: honest to the rod
---------------------------------
The rigid-link LMI of Context.stability_data is a statement about the rigid-link Hessian,
which is not the Hessian of the shape being optimised here; so the LMI is built on the rod's
own Hessian instead. The rod's raw eigenvalues scale like 1/h with the elements and are not
comparable with the rigid-link ``lambda_min / k_ref``; the mesh-independent measure is the
generalised eigenproblem of the loaded against the unloaded rod (RodStepModel.stability_margin)

    H_q v = lambda K v,     K = diag(k_e)  (the bending springs),

whose lambda is 1 for the unloaded rod, 0 at neutral stability and negative when unstable,
exactly as ``lambda_min(H) / k_ref`` is for the rigid-link chain with uniform springs (a
load that stiffens the rod leaves lambda_min near 1: its short-wavelength modes hardly feel
the load, where the rigid-link chain, lacking them, reports lambda / k_ref > 1). With
V the K-orthonormal eigenvectors of the ``r_k = min(kL, stability_rank)`` smallest lambdas
(the size the compiled subproblem expects), the data are

    M0_k = V^T H_q V = diag(lambda_1..r),   A_k = d vec(V^T H_q V) / dx
                                                = (W (x) W)^T dh/dx,   W = T V,

with h the load part of the theta-space Hessian diagonal (design_jacobians' dh_dmu, dh_dB);
the SCP's ``stability_margin`` then means the same on both models. As for long rigid chains
the LMI holds the softest r_k modes; the merit's lam_min is the rod's full smallest lambda.

refine_on_rod
-------------
Starts from a DesignResult. Its design and its rigid-link candidates (every start of the
rigid-link design) are ranked on the rod, and the best ``refine_starts`` are refined with
run_scp and this residual (gauge as design.py: mu_1 fixed; every moment fixed in the axial
and fixed modes): the rigid-link optimum is not always the best rod start. The result is
the best of the refined designs *and the input design* by (number of unstable, snapping or
touching steps; then the SCP merit ||r||^2 + stability penalty), so it is never worse on the
rod than the input. The tip-driven baseline's fields are refined the same way (so the
reduction compares two designs optimised on the same model). It returns a DesignResult
whose ``shapes`` and ``metrics`` are the *rod model's*:

* a Shape per step with ``points`` the rod sampled at the rigid-link joint arclengths
  ``j l`` (j = 0..kL, so the wire format is unchanged), ``joint_angles`` the relative chord
  angles of those points, ``stable`` / ``snap_through`` / ``residual_norm`` from the rod,
  ``min_hessian_eigenvalue`` = lambda_min(H_q, K) * k_ref [N m/rad] (the rigid-link units:
  equal to the rigid-link eigenvalue for a uniform chain), clearance and contacts from the
  rod's own elements (capsules of the tentacle radius), each contact on the rigid link that
  contains the element;
* metrics the Table I errors of the rod at the link centres' arclengths against the desired
  link centres (metrics.compute_metrics_from_centres); residual_norm remains the paper's
  ||lambda|| at the desired shapes (rigid-link, as DESIGN.md defines it);
* ``optimized_on = "rod"`` when the refined design is kept, ``"rigid_link"`` (with a
  warning) when the input design was better on the rod and is returned, rod-evaluated.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np
import scipy.linalg as sla

from .assessment import assess
from .design import DesignOptions, DesignProblem, design_warnings
from .errors import ProblemError
from .metrics import (
    centres_of,
    compute_metrics_from_centres,
    desired_shape_points,
    paper_residual,
    validity_warnings,
)
from .model import FloatArray, cross2
from .path import ObstacleLike, clearance
from .result import (
    Candidate,
    Contact,
    DesignResult,
    DesignStatus,
    Metrics,
    Shape,
    status_message,
)
from .rod import (
    DEFAULT_ELEMENTS_PER_SEGMENT,
    RodOptions,
    RodSimulation,
    RodStepModel,
    rod_insertion,
    rod_points_at,
)
from .scp import Context, Evaluation, SCPOutcome, merit, project, run_scp
from .subproblem import SubproblemKey, get_subproblem

DEFAULT_REFINE_ITERATIONS = 30  # SCP iterations per refined start (each costs an insertion)
DEFAULT_REFINE_STARTS = 2  # rod-ranked starts refined (the design and its candidates)
DEFAULT_TIP_WEIGHT = 1.0  # the tip rows: without them the last half segment flaps freely
_CACHE_SIZE = 32  # every start and its refinement are evaluated more than once


# --------------------------------------------------------------------------- the residual
class RodReachedShapeResidual:
    """r(x) = (rod at the desired link centres' arclengths - desired centres) / link length.

    Parameters
    ----------
    ctx : scp.Context
        The problem (tentacle, environment, desired chain, obstacles, max_field) and the
        scaling of x; ``ctx.stability_rank`` sizes the per-step LMI.
    elements_per_segment : int
        Rod elements per segment (rod.py; >= 2). The same count must be used wherever the
        result is judged (validation uses DEFAULT_ELEMENTS_PER_SEGMENT).
    rod_options : rod.RodOptions, optional
        Solver settings of the insertion.
    tip_weight : float [-]
        Weight w of the n tip rows appended after the centre rows (0: none, exactly
        ReachedShapeResidual's layout).
    reject_bad_steps : bool
        Report a step that snaps through on the way or touches an obstacle with
        ``lam_min = -inf``: an infinite merit, which run_scp's ratio test and polish reject.
        The merit sees neither otherwise (the end state of a snap is a stable minimum, and
        contacts are no term of it), and the SCP walks up to the fold and over it. Meant
        for starts that have neither; settable between runs (attribute of that name).

    Calling it with scaled x (4n,) [-] returns a scp.Evaluation: r (sum_k 2 k L + 2 n
    [w > 0],) [-], J (len(r), 4n) [-], per step M0 (r_k, r_k) and A (r_k^2, 4n) [-] on the
    rod Hessian (module docstring), lam_min (n,) [-] = lambda_min(H_q, K), and the raw rod
    shapes (element resolution). The last evaluations are cached by x: run_scp, the polish
    and refine_on_rod's ranking evaluate the same points more than once.

    Raises
    ------
    ProblemError
        Bad element count (from rod.py), or a tentacle/desired chain that do not match.
    """

    def __init__(
        self,
        ctx: Context,
        *,
        elements_per_segment: int = DEFAULT_ELEMENTS_PER_SEGMENT,
        rod_options: RodOptions | None = None,
        tip_weight: float = 0.0,
        reject_bad_steps: bool = False,
    ) -> None:
        t = ctx.tentacle
        if not (math.isfinite(tip_weight) and tip_weight >= 0.0):
            raise ProblemError(
                f"tip_weight must be finite and >= 0, got {tip_weight!r}", ("rod", "tip_weight")
            )
        L = t.links_per_segment
        if ctx.desired.joint_angles.shape != (t.n_links,):
            raise ProblemError(
                f"desired chain has {ctx.desired.joint_angles.size} links, the tentacle "
                f"{t.n_links}",
                ("path",),
            )
        self.ctx = ctx
        self.elements_per_segment = elements_per_segment
        self.rod_options = rod_options
        self.tip_weight = float(tip_weight)
        self.reject_bad_steps = bool(reject_bad_steps)
        # one rod layout per step (raises ProblemError for a bad element count)
        self.models = [
            RodStepModel.at_step(t, ctx.environment, k, elements_per_segment=elements_per_segment)
            for k in range(1, ctx.n + 1)
        ]
        h = t.link_length
        self.centre_s = [h * (np.arange(k * L) + 0.5) for k in range(1, ctx.n + 1)]
        self.desired_centres = [
            centres_of(desired_shape_points(ctx.desired, t, k)) for k in range(1, ctx.n + 1)
        ]
        if self.tip_weight > 0.0:  # the tip is sampled after the centres, in the same pass
            self.centre_s = [
                np.append(s, k * t.segment_length) for k, s in enumerate(self.centre_s, 1)
            ]
            self.desired_centres = [
                np.vstack([c, desired_shape_points(ctx.desired, t, k)[-1]])
                for k, c in enumerate(self.desired_centres, 1)
            ]
        # w_e(s): share of element e before arclength s, per step (fixed by the mesh)
        self.weights = []
        for m, s in zip(self.models, self.centre_s, strict=True):
            node = np.concatenate([[0.0], np.cumsum(m.h)])
            self.weights.append(np.clip((s[:, None] - node[None, :-1]) / m.h[None, :], 0.0, 1.0))
        self._cache: list[tuple[bytes, Evaluation, RodSimulation]] = []

    def simulate(self, x: FloatArray) -> RodSimulation:
        """The rod insertion for scaled x (cached with the evaluation)."""
        return self._evaluate(x)[1]

    def __call__(self, x: FloatArray) -> Evaluation:
        ev, sim = self._evaluate(x)
        if not self.reject_bad_steps:
            return ev
        bad = np.array([s.snap_through or bool(s.contacts) for s in sim.shapes])
        if not bad.any():
            return ev
        return replace(ev, lam_min=np.where(bad, -math.inf, ev.lam_min))

    def _evaluate(self, x: FloatArray) -> tuple[Evaluation, RodSimulation]:
        x = np.asarray(x, dtype=np.float64)
        key = x.tobytes()
        for k_, ev_, sim_ in self._cache:
            if k_ == key:
                return ev_, sim_
        ctx = self.ctx
        t, n = ctx.tentacle, ctx.n
        mu, B = ctx.unpack(x)
        sim = rod_insertion(
            t,
            ctx.environment,
            mu,
            B,
            ctx.obstacles,
            elements_per_segment=self.elements_per_segment,
            options=self.rod_options,
        )
        h = t.link_length
        rs, Js, M0s, As, lams = [], [], [], [], []
        for k, (m, shape) in enumerate(zip(self.models, sim.shapes, strict=True)):
            q = shape.joint_angles
            pos = rod_points_at(shape, t, self.centre_s[k])
            rs.append(((pos - self.desired_centres[k]) / h).ravel())
            Hq = m.hessian(q, mu, B[k])
            dr_dmu, dr_dB, dh_dmu, dh_dB = m.design_jacobians(q, mu, B[k])
            N = len(q)
            # derivative of grad_q U w.r.t. scaled x: mu (all segments), B(k) (this step only)
            dg = np.zeros((N, 4 * n))
            dg[:, : 2 * n] = dr_dmu.reshape(N, 2 * n) * ctx.C
            dg[:, 2 * n + 2 * k : 2 * n + 2 * k + 2] = dr_dB * ctx.max_field
            dh = np.zeros((N, 4 * n))
            dh[:, : 2 * n] = dh_dmu.reshape(N, 2 * n) * ctx.C
            dh[:, 2 * n + 2 * k : 2 * n + 2 * k + 2] = dh_dB * ctx.max_field
            w, V = self._soft_modes(m, Hq, k)
            dtheta = self._equilibrium_sensitivity(Hq, dg, float(w[0]))
            theta = np.cumsum(q)
            if dtheta is not None:
                # the shape moves with x too: h_e = alpha_e cos(theta_e) + beta_e sin(theta_e)
                alpha, beta = m.load_coefficients(mu, B[k])
                dh += (beta * np.cos(theta) - alpha * np.sin(theta))[:, None] * dtheta
                Js.append(self._position_jacobian(m, theta, dtheta, k) / h)
            else:  # no implicit derivative at a saddle: the ratio test decides
                Js.append(np.zeros((2 * len(self.centre_s[k]), 4 * n)))
            W = np.cumsum(V, axis=0)  # theta-space image T V of the soft modes
            r = W.shape[1]
            outer = (W[:, :, None] * W[:, None, :]).reshape(N, r * r)
            # V^T H_q V = diag(w) already carries K's scale: dimensionless, like H / k_ref
            M0s.append(np.diag(w))
            As.append(outer.T @ dh)
            lams.append(float(w[0]))
        r_all, J_all = np.concatenate(rs), np.vstack(Js)
        if self.tip_weight > 0.0:
            # centre rows first (ReachedShapeResidual's layout), then the n weighted tip rows
            is_tip = np.concatenate(
                [np.repeat(np.arange(len(s)) == len(s) - 1, 2) for s in self.centre_s]
            )
            r_all = np.concatenate([r_all[~is_tip], self.tip_weight * r_all[is_tip]])
            J_all = np.vstack([J_all[~is_tip], self.tip_weight * J_all[is_tip]])
        ev = Evaluation(
            r=r_all,
            J=J_all,
            M0=M0s,
            A=As,
            lam_min=np.array(lams),
            shapes=sim.shapes,
        )
        self._cache = [*self._cache[-(_CACHE_SIZE - 1) :], (key, ev, sim)]
        return ev, sim

    def _soft_modes(self, m: RodStepModel, Hq: FloatArray, k: int) -> tuple[FloatArray, FloatArray]:
        """The r_k smallest lambdas of H_q v = lambda K v and K-orthonormal V (N, r_k)."""
        r = min((k + 1) * self.ctx.tentacle.links_per_segment, self.ctx.stability_rank)
        scale = 1.0 / np.sqrt(m.stiffness)  # K^{-1/2}: the pencil as a standard problem
        S = Hq * scale[:, None] * scale[None, :]
        w, U = sla.eigh(S, subset_by_index=[0, r - 1], check_finite=False)
        return w, U * scale[:, None]

    @staticmethod
    def _equilibrium_sensitivity(
        Hq: FloatArray, dg: FloatArray, lam_min: float
    ) -> FloatArray | None:
        """dtheta*/dx (N, 4n) = T (-H_q^{-1} d(grad_q U)/dx), or None off a minimum."""
        if not lam_min > 0.0:
            return None
        try:
            dq = -sla.cho_solve(sla.cho_factor(Hq, check_finite=False), dg, check_finite=False)
        except sla.LinAlgError:  # positive by the eigenvalue but not numerically
            return None
        return np.cumsum(dq, axis=0)

    def _position_jacobian(
        self, m: RodStepModel, theta: FloatArray, dtheta: FloatArray, k: int
    ) -> FloatArray:
        """d(rod points at the centre arclengths)/dx (2 kL, 4n) [m], rows (j, xy)."""
        d, _ = m.kinematics(theta)
        lever = self.weights[k] * m.h[None, :]  # (M, N) w_e(s) h_e
        # dp/dtheta_e = w_e h_e perp(d_e), perp(d) = (-d_y, d_x)
        out = np.empty((2 * lever.shape[0], dtheta.shape[1]))
        out[0::2] = (lever * -d[None, :, 1]) @ dtheta
        out[1::2] = (lever * d[None, :, 0]) @ dtheta
        return out


# --------------------------------------------------------------------------- rod evaluation
@dataclass(frozen=True, slots=True, kw_only=True)
class RodEvaluation:
    """A design applied to the rod model, in the rigid-link's wire layout.

    simulation: the rod insertion (element resolution); shapes: per step, the rod sampled
    at the rigid-link joints (module docstring); margins (n,) [-] lambda_min(H_q, K) per step;
    metrics: Table I errors [m] of the rod against the desired link centres.
    """

    simulation: RodSimulation
    shapes: tuple[Shape, ...]
    margins: FloatArray
    metrics: Metrics

    @property
    def badness(self) -> int:
        """Steps that are unstable, snap through or touch an obstacle (design.py's count)."""
        return sum((not s.stable) + s.snap_through + bool(s.contacts) for s in self.shapes)

    @property
    def score(self) -> tuple[int, float]:
        """What refinement ranks by (lower is better): (badness, full-shape 2-D RMS [m])."""
        return (self.badness, self.metrics.shape_rms)


def _chord_angles(points: FloatArray, e_ins: FloatArray) -> FloatArray:
    """Relative angles [rad] of the chords through points, the first from e_ins (CCW +)."""
    d = np.diff(points, axis=0)
    prev = np.vstack([e_ins[None, :], d[:-1]])
    return np.arctan2(cross2(prev, d), np.einsum("ij,ij->i", prev, d))


def evaluate_on_rod(
    problem: DesignProblem,
    magnetization: FloatArray,
    fields: FloatArray,
    *,
    elements_per_segment: int = DEFAULT_ELEMENTS_PER_SEGMENT,
    margins: FloatArray | None = None,
    simulation: RodSimulation | None = None,
) -> RodEvaluation:
    """Apply (magnetization (n, 2) [A m^2], fields (n, 2) [T]) to the rod model.

    Only the rod's inputs matter: ``links_per_segment`` of ``problem.tentacle`` decides where
    the rod is sampled and compared (its joints and link centres), ``stiffness_rule`` nothing.
    ``simulation`` and ``margins`` may be passed when already computed (refine_on_rod).

    Raises
    ------
    ProblemError
        Wrong shapes or non-finite inputs (from rod.py).
    """
    t, env = problem.tentacle, problem.environment
    if simulation is None:
        simulation = rod_insertion(
            t,
            env,
            magnetization,
            fields,
            problem.obstacles,
            elements_per_segment=elements_per_segment,
        )
    if margins is None:
        mu = np.asarray(magnetization, dtype=np.float64)
        B = np.asarray(fields, dtype=np.float64)
        margins = np.array(
            [
                RodStepModel.at_step(
                    t, env, s.step, elements_per_segment=simulation.elements_per_segment
                ).stability_margin(s.joint_angles, mu, B[s.step - 1])
                for s in simulation.shapes
            ]
        )
    L, h = t.links_per_segment, t.link_length
    shapes, centres, tips, d_centres, d_tips = [], [], [], [], []
    for s, margin in zip(simulation.shapes, margins, strict=True):
        k = s.step
        joints = rod_points_at(s, t, h * np.arange(k * L + 1))
        centres.append(rod_points_at(s, t, h * (np.arange(k * L) + 0.5)))
        tips.append(joints[-1])
        d = desired_shape_points(problem.desired, t, k)
        d_centres.append(centres_of(d))
        d_tips.append(d[-1])
        min_c, contacts = _link_contacts(
            s, h, t.radius, problem.obstacles, problem.min_clearance
        )
        shapes.append(
            Shape(
                step=k,
                joint_angles=_chord_angles(joints, env.e_ins),
                points=joints,
                stable=s.stable,
                min_hessian_eigenvalue=float(margin) * t.reference_stiffness,
                snap_through=s.snap_through,
                min_clearance=min_c,
                contacts=contacts,
                residual_norm=s.residual_norm,
            )
        )
    res = float(np.linalg.norm(paper_residual(t, env, problem.desired, magnetization, fields)))
    metrics = compute_metrics_from_centres(
        centres, tips, d_centres, d_tips, res, t.reference_stiffness
    )
    return RodEvaluation(
        simulation=simulation,
        shapes=tuple(shapes),
        margins=np.asarray(margins, dtype=np.float64),
        metrics=metrics,
    )


def _link_contacts(
    shape: Shape,
    link_length: float,
    radius: float,
    obstacles: tuple[ObstacleLike, ...],
    margin: float,
) -> tuple[float, tuple[Contact, ...]]:
    """Rod element clearances [m], contacts reported on the rigid link holding the element."""
    min_c, contacts = clearance(shape.points, radius, obstacles, margin)
    if not contacts:
        return min_c, ()
    node = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(shape.points, axis=0), axis=1))])
    mid = 0.5 * (node[:-1] + node[1:])  # element midpoint arclengths
    worst: dict[tuple[int, int], float] = {}
    for c in contacts:
        link = int(mid[c.link - 1] // link_length) + 1
        key = (c.obstacle, link)
        worst[key] = min(worst.get(key, math.inf), c.clearance)
    out = tuple(Contact(obstacle=o, link=j, clearance=v) for (o, j), v in sorted(worst.items()))
    return min_c, out


# --------------------------------------------------------------------------- refinement
def _status(outcome: SCPOutcome, before: DesignStatus) -> DesignStatus:
    if outcome.timed_out:
        return DesignStatus.TIME_LIMIT
    if outcome.failed:
        return DesignStatus.SUBPROBLEM_FAILED
    if outcome.converged:
        return before
    if outcome.inaccurate:
        return DesignStatus.SUBPROBLEM_INACCURATE
    return DesignStatus.MAX_ITERATIONS


@dataclass(slots=True)
class _Point:
    """A design on the rod: scaled x, its label, and what refinement ranks it by."""

    label: str
    x: FloatArray
    objective: tuple[int, float]  # (unstable + snapping + touching steps, SCP merit [-])
    outcome: SCPOutcome | None = None  # the SCP run that produced it (None: a start point)


class _Refiner:
    """The rod residual of one problem, its merit weights, and the starts it refines."""

    def __init__(
        self,
        problem: DesignProblem,
        options: DesignOptions,
        elements_per_segment: int,
        tip_weight: float,
    ) -> None:
        self.problem = problem
        self.options = options
        self.scp = options.scp_options()
        self.ctx = Context(
            tentacle=problem.tentacle,
            environment=problem.environment,
            desired=problem.desired,
            obstacles=tuple(problem.obstacles),
            max_field=problem.max_field,
            stability_rank=options.stability_rank,
        )
        self.residual = RodReachedShapeResidual(
            self.ctx, elements_per_segment=elements_per_segment, tip_weight=tip_weight
        )
        key = SubproblemKey(
            n_segments=self.ctx.n,
            links_per_segment=problem.tentacle.links_per_segment,
            stability_rank=self.scp.stability_rank,
            backend=self.scp.backend,
            has_field_change=problem.max_field_change is not None,
        )
        self.w_s = get_subproblem(key).w_s  # the merit's stability weight, as run_scp's

    def point(
        self,
        label: str,
        mu: FloatArray,
        B: FloatArray,
        free: FloatArray | None = None,
        *,
        exact: bool = False,
    ) -> _Point:
        """A start, ranked: projected as run_scp will project it (|mu_s| = C for the free
        moments ``free`` (n,), |B| <= B_max), or ``exact``: the input design as given."""
        x = self.ctx.pack(np.asarray(mu, dtype=np.float64), np.asarray(B, dtype=np.float64))
        if not exact:
            x = project(x, self.ctx.n, free)
        return _Point(label, x, self.objective(x))

    def objective(self, x: FloatArray) -> tuple[int, float]:
        ev, sim = self.residual._evaluate(x)
        bad = sum((not s.stable) + s.snap_through + bool(s.contacts) for s in sim.shapes)
        return bad, merit(ev, self.scp.stability_margin, self.w_s)

    def refine(
        self, start: _Point, free: FloatArray, max_iterations: int, deadline: float, idx: int
    ) -> _Point:
        phase = "rod" if idx == 0 else f"rod/{start.label}"
        # a start without snap-through or contact keeps them out of every accepted step
        self.residual.reject_bad_steps = start.objective[0] == 0
        out = run_scp(
            self.ctx,
            self.residual,
            start.x,
            free,
            self.scp,
            max_field_change=self.problem.max_field_change,
            deadline=deadline,
            start=idx,
            phase=phase,
            max_iterations=max_iterations,
        )
        self.residual.reject_bad_steps = False
        return _Point(f"{start.label} (rod-refined)", out.x, self.objective(out.x), out)

    def rod(self, p: _Point) -> RodEvaluation:
        ev, sim = self.residual._evaluate(p.x)
        mu, B = self.ctx.unpack(p.x)
        return evaluate_on_rod(
            self.problem,
            mu,
            B,
            elements_per_segment=self.residual.elements_per_segment,
            margins=ev.lam_min,
            simulation=sim,
        )

    def candidate(self, p: _Point) -> Candidate:
        rod = self.rod(p)
        mu, B = self.ctx.unpack(p.x)
        return Candidate(
            label=p.label,
            magnetization=mu,
            fields=B,
            shapes=rod.shapes,
            metrics=rod.metrics,
            score=rod.score[1] + rod.score[0],  # as design.py: badness in whole metres dominates
        )


def _distinct_starts(
    refiner: _Refiner, given: _Point, others: list[Candidate], free: FloatArray
) -> list[_Point]:
    """The given design and the other candidates as rod-ranked starts, best first
    (duplicates, the same projected x, dropped)."""
    out = [given]
    for c in others:
        p = refiner.point(c.label, c.magnetization, c.fields, free)
        if not any(np.array_equal(p.x, s.x) for s in out):
            out.append(p)
    return sorted(out, key=lambda p: p.objective)


def refine_on_rod(
    problem: DesignProblem,
    result: DesignResult,
    options: DesignOptions | None = None,
    *,
    elements_per_segment: int = DEFAULT_ELEMENTS_PER_SEGMENT,
    max_iterations: int = DEFAULT_REFINE_ITERATIONS,
    refine_starts: int = DEFAULT_REFINE_STARTS,
    tip_weight: float = DEFAULT_TIP_WEIGHT,
    refine_baseline: bool = True,
) -> DesignResult:
    """Refine a (rigid-link) design so that the *rod model* reaches the desired shapes.

    Parameters
    ----------
    problem : DesignProblem
        The problem ``result`` was designed for (path, obstacles, field limits, mode).
    result : DesignResult
        Its design (usually design(problem)); magnetization (n, 2) [A m^2] body frame,
        fields (n, 2) [T]; its ``candidates`` (every start of the rigid-link design) are
        further start points.
    options : DesignOptions, optional
        SCP settings (stability margin and rank, backend) and ``time_limit_s`` [s], the
        wall-clock budget of this refinement (baseline included).
    elements_per_segment : int
        Rod discretisation, used for the residual and for every reported rod quantity.
    max_iterations : int
        SCP iterations per refined start (the Gauss-Newton polish comes on top).
    refine_starts : int
        How many of the start points (the design and its candidates, ranked by their rod
        objective) are refined; the rigid-link optimum is often not the best rod start.
    tip_weight : float [-]
        Weight of the tip rows of the residual (0: exactly ReachedShapeResidual's layout).
    refine_baseline : bool
        Also refine the tip-driven baseline's fields on the rod (mu fixed), so the
        reported shape_error_reduction compares two designs optimised on the same model;
        without it the baseline is the input's, evaluated on the rod.

    Returns
    -------
    DesignResult
        ``dataclasses.replace`` of ``result``: refined magnetization and fields, shapes and
        metrics of the rod model (module docstring), ``baseline`` and ``candidates``
        evaluated on the rod, history / iterations / solve_time_s extended by the rod
        phase, optimized_on "rod" (or "rigid_link" when the input design is kept because
        no refinement improved it on the rod). Never worse on the rod than the input by the
        refinement's objective: first the number of unstable, snapping or touching steps,
        then the SCP merit (with ``tip_weight = 0`` and no stability deficit that is the
        full-shape 2-D RMS).

    Raises
    ------
    ProblemError
        ``result`` does not fit ``problem`` (array shapes, non-finite values), bad element
        count, iteration or start count, or tip weight.
    """
    # the automatic choices (the LMI rank) made as design() makes them for this chain
    options = (options or DesignOptions()).resolved(problem.tentacle.n_links)
    t0 = time.perf_counter()
    n = problem.tentacle.n_segments
    mu0 = np.asarray(result.magnetization, dtype=np.float64)
    B0 = np.asarray(result.fields, dtype=np.float64)
    if mu0.shape != (n, 2) or B0.shape != (n, 2):
        raise ProblemError(
            f"the design has magnetization {mu0.shape} and fields {B0.shape}; the problem "
            f"needs ({n}, 2) each",
            ("result",),
        )
    if not (np.all(np.isfinite(mu0)) and np.all(np.isfinite(B0))):
        raise ProblemError("the design's magnetization and fields must be finite", ("result",))
    for name, value, hi in (
        ("max_iterations", max_iterations, 10_000),
        ("refine_starts", refine_starts, 64),
    ):
        if not isinstance(value, int) or isinstance(value, bool) or not 1 <= value <= hi:
            raise ProblemError(
                f"{name} must be an integer in 1..{hi}, got {value!r}", ("solver", name)
            )
    refiner = _Refiner(problem, options, elements_per_segment, tip_weight)
    deadline = t0 + options.time_limit_s
    # gauge as design.py: the tip moment stays along its distal axis; nothing moves for the
    # tip-driven catheter or a user-fixed magnetisation
    free = np.zeros(n)
    if problem.magnetization_mode == "optimize":
        free[1:] = 1.0
    given = refiner.point(result.selected or "design", mu0, B0, exact=True)
    # every rigid-link start is a start here too (their gauge is the same: mu_1 along e_ins)
    others = list(result.candidates) if problem.magnetization_mode == "optimize" else []
    starts = _distinct_starts(refiner, given, others, free)
    refined = []
    for i, s in enumerate(starts[:refine_starts]):
        if i > 0 and time.perf_counter() > deadline:
            break
        refined.append(refiner.refine(s, free, max_iterations, deadline, i))
    # the input design competes too: never return something worse on the rod than it
    best = min([*refined, given], key=lambda p: p.objective)
    kept = best is not given

    baseline = result.baseline
    base_refined: _Point | None = None
    if baseline is not None:
        b0 = refiner.point(baseline.label, baseline.magnetization, baseline.fields, np.zeros(n))
        b_best = b0
        if refine_baseline and time.perf_counter() < deadline:
            base_refined = refiner.refine(b0, np.zeros(n), max_iterations, deadline, len(refined))
            b_best = min([base_refined, b0], key=lambda p: p.objective)
        baseline = refiner.candidate(b_best)

    outcomes = [p.outcome for p in [*refined, base_refined] if p is not None and p.outcome]
    history = result.history + tuple(rec for o in outcomes for rec in o.history)
    status = result.status
    if best.outcome is not None:
        status = _status(best.outcome, result.status)
    if any(o.timed_out for o in outcomes):
        status = DesignStatus.TIME_LIMIT
    rod_best, rod_given = refiner.rod(best), refiner.rod(given)
    # the input design kept: its arrays as given (unpack(pack(.)) may differ by an ulp)
    mu, B = refiner.ctx.unpack(best.x) if kept else (mu0, B0)
    # the rigid-link validity limit (15 degrees) says nothing about rod shapes: dropped
    rigid_only = set(validity_warnings("predicted final shape", rod_best.shapes[-1].joint_angles))
    warnings = [w for w in design_warnings(problem, mu, B, rod_best.shapes) if w not in rigid_only]
    if not kept:
        warnings.append(
            "rod refinement did not improve the design on the rod model; the rigid-link "
            "design is returned, with rod-model shapes and metrics"
        )
    if not rod_best.simulation.success:
        bad = [i + 1 for i, c in enumerate(rod_best.simulation.converged) if not c]
        warnings.append(f"rod model: the equilibrium solve did not converge at step(s) {bad}")
    detail = (
        f"{best.label} on the rod model ({refiner.residual.elements_per_segment} elements per "
        f"segment{'; ' + best.outcome.reason if best.outcome else ''}); rod full-shape RMS x "
        f"{rod_given.metrics.shape_rms_x * 1e3:.3f} mm as designed, "
        f"{rod_best.metrics.shape_rms_x * 1e3:.3f} mm returned"
    )
    cands = [refiner.candidate(p) for p in sorted([given, *refined], key=lambda p: p.objective)]
    return replace(
        result,
        status=status,
        message=status_message(status, detail),
        magnetization=mu,
        fields=B,
        shapes=rod_best.shapes,
        metrics=rod_best.metrics,
        baseline=baseline,
        warnings=tuple(warnings),
        iterations=result.iterations + sum(o.iterations for o in outcomes),
        solve_time_s=result.solve_time_s + (time.perf_counter() - t0),
        history=history,
        selected=best.label,
        optimized_on="rod" if kept else "rigid_link",
        predicted_by="rod",
        candidates=(*cands, *((baseline,) if baseline is not None else ())),
        assessment=assess(
            rod_best.shapes,
            B,
            rod_best.metrics,
            max_field=problem.max_field,
            min_clearance=problem.min_clearance,
            has_obstacles=bool(problem.obstacles),
        ),
    )


__all__ = [
    "DEFAULT_REFINE_ITERATIONS",
    "DEFAULT_REFINE_STARTS",
    "DEFAULT_TIP_WEIGHT",
    "RodEvaluation",
    "RodReachedShapeResidual",
    "evaluate_on_rod",
    "refine_on_rod",
]
