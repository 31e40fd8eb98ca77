"""The reached-shape SCP over coil commands and magnetisation: x = (mu, I_k per step).

A coil field is linear in the currents, ``B(c) = A(c) I``, so at a reached equilibrium
theta_k of step k the field load's energy gradient is bilinear in (mu, I_k)
(`commands.planar_load_tensor`): the implicit function theorem gives the reached shape's
sensitivity to both at once,

    d theta_k = -H_k^-1 (dg/d alpha d alpha + dg/dI_k dI_k),

alpha the moments' angles (``mu_s = |mu_s| (cos alpha_s, sin alpha_s)``: the fabrication
constraint |mu_s| = C holds exactly, with no relaxation to pull back), H_k the equilibrium's
Hessian with the field's curvature. One SCP iteration solves the convex problem

    minimise   sum_k ||e_k + J_k z_k||^2 / norm^2 + w_c sum xi + w_d ||z||^2
    subject to ||z||_inf <= radius                      (scaled: rad, I / I_scale)
               I_k + dI_k within the source's limits    (current box, power cone)
               ||A(c_kj) (I_k + dI_k)|| <= max_field_t  (every link centre of the reached shape)
               g_k + G_k z_k + xi_k >= 0, xi >= 0       (the nearest obstacles, linearised)

(e_k: reached minus desired link centres; J_k through d theta_k; I_scale [A] the current
with which the coil strongest at the desired shape makes the field limit at one of its link
centres, `current_scale`: it reads no current box, so a limit that does not bind cannot
move the trust region), and the trial point is
judged by the exact insertion in the source's field (`forward.insert(source=)`) and its
assessment (`assessment.assess` with the field limit at every link centre and the
clearance): accepted when the ratio of actual to predicted decrease of the merit passes
``accept_ratio`` and it does not lose admissibility; the trust radius follows
solvers/scp.py's rules (its `SCPOptions` defaults). So every accepted point, and the one
returned, is its commands' exact insertion.

Why not `scp.run_scp` itself: its compiled subproblem (solvers/subproblem.py) is laid out
for x = (mu, B_k) with one field ball per step; here a step has C currents, a power cone
and one field cone per link, and the iterate is verified by an insertion that costs
far more than the subproblem. The subproblem is posed to Clarabel directly (`_subproblem`):
its rows change from one iteration to the next, and a cvxpy problem rebuilt per iteration
cost 0.19 s of canonicalisation per solve (scenario B: 4.2 of 14 s).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import cvxpy as cp
import numpy as np

from ._conic import ConicProgram
from .chain import Chain
from .commands import _least_squares_currents, _limit_constraints, planar_load_tensor
from .errors import OutOfTime, ProblemError
from .fieldload import _lever_weights, strongest_link_fields
from .model import Environment, FloatArray, Tentacle, perp
from .path import DesiredPath, nearest_pairs
from .scp import SCPOptions
from .sources import BoxLimit, Coils, ConeLimit

__all__ = [
    "Continuation",
    "ReachedOutcome",
    "current_scale",
    "design_coils_scp",
    "judge",
    "limit_continuation",
    "other_designs_of",
    "reached_scp",
    "relaxation_start_of",
    "torque_phase_currents",
]

_log = logging.getLogger(__name__)
MARGIN_WATCH = 0.3  # [-] steps with a stability margin below this get a linearised margin row
MARGIN_TARGET = 0.05  # [-] what that row keeps (DesignOptions' stability_margin default)
# accepted points judged on followed equilibria between two insertions (the insertion is
# most of an iteration's cost; the followed equilibria equal its own where it does not snap)
VERIFY_EVERY = 3
RAMP_SAMPLES = 7  # shares of each step's ramp where its stability is sampled
CLEARANCE_ROWS = 8  # linearised clearance rows per step (its nearest link-obstacle pairs)
CLEARANCE_BUFFER = 2e-6  # [m] aimed beyond min_clearance (residuals.py's reason)


@dataclass(frozen=True, slots=True, kw_only=True)
class Judged:
    """One point: its exact insertion and assessment (``verified``), or, provisionally, its
    equilibria followed from an earlier point's linearisation (insertion, metrics and
    assessment None; ``followed_ok``: every step stable, within the field limit at every
    link and clear of the obstacles)."""

    mu: FloatArray
    commands: FloatArray
    insertion: object
    metrics: object
    assessment: object
    merit: float  # ||e||^2 / norm^2 + w_c (clearance violation) [-]
    sq_error: float  # ||e||^2 / norm^2 [-]
    violation: float  # sum of clearance shortfalls / dl [-]
    states: tuple = ()  # per step: .chain, .equilibrium, .margin
    verified: bool = True
    followed_ok: bool = True

    @property
    def admissible(self) -> bool:
        if self.assessment is None:
            return self.followed_ok
        return bool(self.assessment.admissible)  # type: ignore[attr-defined]

    @property
    def rms(self) -> float:
        if self.metrics is None:
            return math.nan
        return float(self.metrics.shape_rms)  # type: ignore[attr-defined]


@dataclass(frozen=True, slots=True, kw_only=True)
class ReachedOutcome:
    """How a reached-shape run ended: the best point (Judged), the merit of the last point
    verified by its insertion after each iteration (never rising), the iterations run,
    status ("converged", "stalled", "max_iterations", "time_limit"), the number of
    insertions it cost and of trial steps refused on their followed equilibria alone."""

    best: Judged
    history: tuple[float, ...]
    iterations: int
    status: str
    insertions: int
    screened: int = 0


class _Problem:
    def __init__(
        self,
        tentacle: Tentacle,
        environment: Environment,
        desired: DesiredPath,
        source: Coils,
        *,
        max_field_t: float,
        obstacles: tuple,
        min_clearance: float,
    ) -> None:
        self.tentacle, self.environment, self.desired = tentacle, environment, desired
        self.source, self.max_field_t = source, max_field_t
        self.obstacles, self.min_clearance = tuple(obstacles), min_clearance
        from .spatial import SpatialEnvironment

        self.dim = 3 if isinstance(environment, SpatialEnvironment) else 2
        self.n = tentacle.n_segments
        self.L = tentacle.links_per_segment
        self.C = source.n_coils
        self.norm = tentacle.segment_length * math.sqrt(self.L)
        self.dl = tentacle.segment_length
        pts = desired.points
        self.want = [
            0.5 * (pts[: k * self.L] + pts[1 : k * self.L + 1]) for k in range(1, self.n + 1)
        ]
        # the currents' unit of the trust region and the linearisation (`current_scale`): set
        # by the coils' field at the desired shape and the field limit, never by the box
        self.I_scale = current_scale(st_field(self, self.want[-1]), max_field_t)
        self.insertions = 0

    def violation(self, shapes) -> float:
        from .path import obstacle_clearances

        if not self.obstacles:
            return 0.0
        total = 0.0
        for s in shapes:
            c = obstacle_clearances(s.points, self.tentacle.radius, self.obstacles)
            total += float(np.sum(np.maximum(0.0, self.min_clearance + CLEARANCE_BUFFER - c)))
        return total / self.dl


def current_scale(A: FloatArray, max_field_t: float) -> float:
    """[A] the coil SCP's unit of current: the current with which the coil that is strongest
    at the tentacle makes the field limit ``max_field_t`` [T] at one of the link centres,
    ``max_field_t / max_{j,c} |A_jc|``; A (N, 3, C) [T/A] the per-ampere field at the
    desired shape's link centres (linear in the currents, so this is exact).

    Why not the current box (`Coils.max_current_a`, which it was until stop 23): the trust
    region is a box in scaled currents, so a box written wider, even where it never binds,
    widened every trust radius and moved the SCP's path and the design (dirpaths: s7/5 at
    1.5x the box 0.477 mm against 0.706), and a coil set without a box had a scale of 10 A
    whatever its turns. This one depends only on what the currents do: turns times k give
    a scale over k, and the same design with every current over k. One scale for every
    coil, not one per coil: the trust region stays a cube in amperes, as before, and its
    radii keep the meaning they were measured with (a coil far from the tentacle would get
    a far larger radius per coil, turning the box into another shape nobody measured).
    Raises ProblemError where the coils make no field at the desired shape."""
    strongest = float(np.max(np.linalg.norm(np.asarray(A, dtype=np.float64), axis=1)))
    if not (math.isfinite(strongest) and strongest > 0.0):
        raise ProblemError("the coils make no field at the desired shape", ("source",))
    return max_field_t / strongest


def judge(
    prob: _Problem,
    mu: FloatArray,
    commands: FloatArray,
    w_c: float,
    deadline: float | None,
    reuse: Judged | None = None,
) -> Judged:
    """The exact insertion of (mu, commands) in the source's field and its assessment.
    Raises errors.OutOfTime when ``deadline`` cuts the insertion. ``reuse``: a point judged
    in the same coils' field (any limits: the insertion never reads them), same tentacle,
    environment and obstacles; where its moments and commands are these to the bit, its
    insertion is taken instead of inserting again (an insertion is deterministic) and only
    the assessment is made anew, with ``prob``'s limits."""
    from .assessment import assess
    from .forward import insert
    from .metrics import compute_metrics

    # every judged point can be the one returned (a start the SCP never leaves included)
    commands = _clip_limits(prob.source, commands)
    if (
        reuse is not None
        and np.array_equal(np.asarray(mu, dtype=np.float64), reuse.mu)
        and np.array_equal(commands, reuse.commands)
    ):
        ins = reuse.insertion
    else:
        ins = insert(
            prob.tentacle,
            prob.environment,
            mu,
            commands,
            prob.obstacles,
            min_clearance=prob.min_clearance,
            source=prob.source,
            deadline=deadline,
        )
        prob.insertions += 1
    metrics = compute_metrics(ins.shapes, prob.desired, prob.tentacle, 0.0)
    a = assess(
        ins.shapes,
        strongest_link_fields(ins.shapes),
        metrics,
        max_field=prob.max_field_t,
        min_clearance=prob.min_clearance,
        has_obstacles=bool(prob.obstacles),
        radius=prob.tentacle.radius,
    )
    e2 = 0.0
    for s, w in zip(ins.shapes, prob.want, strict=True):
        e2 += float(np.sum((s.centres - w) ** 2))
    e2 /= prob.norm**2
    v = prob.violation(ins.shapes)
    return Judged(
        mu=np.array(mu, dtype=np.float64),
        commands=np.array(commands, dtype=np.float64),
        insertion=ins,
        metrics=metrics,
        assessment=a,
        merit=e2 + w_c * v,
        sq_error=e2,
        violation=v,
        states=tuple(ins.states),
    )


def _clearance_weight(sq_error: float) -> float:
    """scp.clearance_weight's rule: ten times ||r|| with a floor."""
    return 10.0 * math.sqrt(max(sq_error, 0.0)) + 1e-3


def _linearize(prob: _Problem, pt: Judged, free: np.ndarray):
    """Per step: (e_k (2N,) scaled, J_k (2N, n_free + C) scaled, A (N, 3, C) at the reached
    centres, clearance rows G (rows, n_free + C), g (rows,), d theta / dz (N, n_free + C),
    (margin, d margin / dz or None), `_ramp_row`) with None for J, G, g and d theta where
    the step's equilibrium has no usable sensitivity (unstable, singular); the margin's
    gradient only for steps whose margin is below MARGIN_WATCH. z: the free moments' angles
    [rad] and the step's currents / I_scale."""
    if prob.dim == 3:
        return _linearize_spatial(prob, pt, free)
    out = []
    mu = pt.mu
    tang = perp(mu)  # d mu_s / d alpha_s
    I_scale = prob.I_scale
    for k, st in enumerate(pt.states):
        chain: Chain = st.chain
        eq = st.equilibrium
        theta = eq.theta
        N = chain.n_links
        _, M, A = planar_load_tensor(chain, theta, prob.source, prob.n)  # (N, n, 2, C)
        I_k = pt.commands[k]
        dg_dI = np.einsum("isac,sa->ic", M, mu) * I_scale
        dg_dalpha = np.einsum("isac,c,sa->is", M, I_k, tang)[:, free]
        X = np.column_stack([dg_dalpha, dg_dI])
        dth = eq.hessian.solve(-X) if st.margin > 0 else None
        d, p = chain.kinematics(theta)
        centres = p[:-1] + 0.5 * chain.h[:, None] * d
        e = (centres - prob.want[k]).ravel() / prob.norm
        if dth is None or not np.all(np.isfinite(dth)):
            out.append((e, None, A, None, None, None, (st.margin, None), None))
            continue
        W = _lever_weights(chain.h, np.arange(N))
        dc_dth = (W[:, None, :] * perp(d).T[None]).reshape(2 * N, N)
        J = dc_dth @ dth / prob.norm
        G = g = None
        if prob.obstacles:
            col = chain.h[:, None] * perp(d)  # (N, 2): d(h_l d_l)/d theta_l
            pairs = nearest_pairs(p, prob.tentacle.radius, prob.obstacles, CLEARANCE_ROWS)
            G = np.zeros((len(pairs), X.shape[1]))
            g = np.zeros(len(pairs))
            for i, pair in enumerate(pairs):
                w = np.zeros(N)
                w[: pair.link] = 1.0
                w[pair.link] = pair.t
                G[i] = pair.normal @ (w[:, None] * col).T @ dth / prob.dl
                g[i] = (pair.clearance - prob.min_clearance - CLEARANCE_BUFFER) / prob.dl
        mg = None
        if st.margin < MARGIN_WATCH:
            mg = _margin_gradient(prob, chain, theta, mu, I_k, dth, free)
        ramp = _ramp_row(prob, chain, theta, pt, k, free)
        out.append((e, J, A, G, g, dth, (st.margin, mg), ramp))
    return out


def _linearize_spatial(prob: _Problem, pt: Judged, free: np.ndarray):
    """`_linearize` in 3-D: the field load's link-local gradient (fieldload.SpatialFieldLoad,
    linear in the currents and in the moments) per unit current and per tangent move of each
    free moment, the reached equilibrium's sensitivity d delta / dz = -H^-1 dg/dz (H the
    dense link-local Hessian with the field's curvature), the centres through dc_j /
    d delta_i = -w_ji h_i R_i [e_ins]x, and the clearance rows; no margin or ramp rows (the
    insertion judges stability)."""
    from .fieldload import SpatialFieldLoad

    out = []
    mu = pt.mu
    T = _tangents(mu)  # (n, 3, 2)
    I_scale = prob.I_scale
    C = prob.C
    for k, st in enumerate(pt.states):
        chain, eq = st.chain, st.equilibrium
        R = eq.R
        N = chain.n_links
        I_k = pt.commands[k]
        cols = []
        for s in np.flatnonzero(free):
            for t in range(2):
                unit = np.zeros_like(mu)
                unit[s] = T[s, :, t]
                cols.append(SpatialFieldLoad(chain, unit, prob.source, I_k).evaluate(
                    R, hessian=False)[1].ravel())
        for c in range(C):
            cols.append(I_scale * SpatialFieldLoad(chain, mu, prob.source, np.eye(C)[c]).evaluate(
                R, hessian=False)[1].ravel())
        X = np.column_stack(cols)
        dth = eq.hessian.solve(-X) if st.margin > 0 else None
        d, p = chain.kinematics(R)
        centres = p[:-1] + 0.5 * chain.h[:, None] * d
        A = st_field(prob, centres)
        e = (centres - prob.want[k]).ravel() / prob.norm
        if dth is None or not np.all(np.isfinite(dth)):
            out.append((e, None, A, None, None, None, (st.margin, None), None))
            continue
        col, dc = chain.centre_jacobian(R)
        J = dc @ dth / prob.norm
        G = g = None
        if prob.obstacles:
            pairs = nearest_pairs(p, prob.tentacle.radius, prob.obstacles, CLEARANCE_ROWS)
            G = np.zeros((len(pairs), X.shape[1]))
            g = np.zeros(len(pairs))
            for i, pair in enumerate(pairs):
                w = np.zeros(N)
                w[: pair.link] = 1.0
                w[pair.link] = pair.t
                dP = (w[:, None, None] * col).transpose(1, 0, 2).reshape(3, -1)
                G[i] = pair.normal @ dP @ dth / prob.dl
                g[i] = (pair.clearance - prob.min_clearance - CLEARANCE_BUFFER) / prob.dl
        out.append((e, J, A, G, g, None, (st.margin, None), None))
    return out


def _margin_gradient(
    prob: _Problem,
    chain: Chain,
    theta: FloatArray,
    mu: FloatArray,
    current: FloatArray,
    dth: FloatArray,
    free: np.ndarray,
    eps: float = 1e-4,
    current_columns: FloatArray | None = None,
) -> FloatArray:
    """d margin / dz of an equilibrium theta of ``chain`` at (mu, current): the total
    derivative of its stability margin (chain.Chain.stability: the smallest generalised
    eigenvalue of the joint-space Hessian against the joint stiffnesses, the field's
    curvature included), the shape following the design through d theta / dz (N, n_free +
    m), by central differences. z: the free moments' angles [rad], then m current columns,
    column i moving the current by ``current_columns[i]`` [A] (default: I_scale times each
    coil in turn, m = C)."""
    from .fieldload import planar_load

    I_scale = prob.I_scale
    idx = np.flatnonzero(free)
    cols = I_scale * np.eye(prob.C) if current_columns is None else current_columns

    def margin_at(th: FloatArray, m: FloatArray, gravity, cur: FloatArray) -> float:
        load = planar_load(chain, m, prob.source, cur)
        H = chain.evaluate(th, *gravity, load)[2]
        return chain.margin(H)

    # the current columns' moments (mu turned by zero angles) and their gravity loads, the
    # same for every such column: computed once
    m0 = _rotate(mu, np.zeros(len(mu)))
    gravity0 = chain.loads(m0, np.zeros(2))
    out = np.zeros(dth.shape[1])
    for i in range(dth.shape[1]):
        vals = []
        for sgn in (1.0, -1.0):
            cur = np.array(current, dtype=np.float64)
            if i < len(idx):
                a = np.zeros(len(mu))
                a[idx[i]] = sgn * eps  # planar: one angle per free moment
                m = _rotate(mu, a)
                gravity = chain.loads(m, np.zeros(2))
            else:
                cur = cur + sgn * eps * cols[i - len(idx)]
                m, gravity = m0, gravity0
            vals.append(margin_at(theta + sgn * eps * dth[:, i], m, gravity, cur))
        out[i] = (vals[0] - vals[1]) / (2 * eps)
    return out


def _ramp_row(
    prob: _Problem, chain: Chain, theta: FloatArray, pt: Judged, k: int, free: np.ndarray
) -> tuple[float, FloatArray, FloatArray | None] | None:
    """The stability of step k's ramp (step k's chain from the previous step's currents to
    its own, linearly; before step 1 the coils are off), where an insertion whose endpoints
    are stable can still snap: the ramp is followed back from the reached equilibrium at
    RAMP_SAMPLES shares s, and at the least stable one (margin below MARGIN_WATCH) the row
    (margin, its gradient on (angles, dI_k / I_scale), on dI_{k-1} / I_scale or None for
    step 1); None when every sample is stable enough or the path is lost."""
    from .fieldload import planar_equilibrium
    from .forward import DEFAULT_OPTIONS

    I_k = pt.commands[k]
    I_prev = pt.commands[k - 1] if k > 0 else np.zeros_like(I_k)
    worst = None

    def sample(shares: FloatArray, th: FloatArray) -> None:
        nonlocal worst
        for s in shares:
            cur = I_prev + s * (I_k - I_prev)
            eq = planar_equilibrium(chain, th, pt.mu, prob.source, cur, DEFAULT_OPTIONS.newton)
            if not (eq.converged and eq.positive_definite):
                return
            th = eq.theta
            margin = chain.margin(eq.hessian)
            if worst is None or margin < worst[0]:
                worst = (margin, float(s), eq)

    h = 1.0 / (RAMP_SAMPLES + 1)
    sample(np.linspace(1.0, 0.0, RAMP_SAMPLES + 2)[1:-1], theta)
    if worst is None or worst[0] >= MARGIN_WATCH:
        return None
    # the dip is sharp near a fold (S-curve step 1: 0.016 at s = 0.85 between samples
    # of 0.04): refined around the worst sample, followed from it
    s0, eq0 = worst[1], worst[2]
    sample(np.clip(s0 + h * np.linspace(0.125, 0.5, 4), 0.0, 1.0), eq0.theta)
    sample(np.clip(s0 - h * np.linspace(0.125, 0.5, 4), 0.0, 1.0), eq0.theta)
    margin, s, eq = worst
    I_mid = I_prev + s * (I_k - I_prev)
    I_scale = prob.I_scale
    _, M, _ = planar_load_tensor(chain, eq.theta, prob.source, prob.n)
    mu = pt.mu
    dg_dI = np.einsum("isac,sa->ic", M, mu) * I_scale
    dg_dalpha = np.einsum("isac,c,sa->is", M, I_mid, perp(mu))[:, free]
    blocks = [dg_dalpha, s * dg_dI] + ([(1.0 - s) * dg_dI] if k > 0 else [])
    dth = eq.hessian.solve(-np.column_stack(blocks))
    if dth is None or not np.all(np.isfinite(dth)):
        return None
    C = prob.C
    cols = [s * I_scale * np.eye(C)] + ([(1.0 - s) * I_scale * np.eye(C)] if k > 0 else [])
    g = _margin_gradient(
        prob, chain, eq.theta, mu, I_mid, dth, free, current_columns=np.vstack(cols)
    )
    nf = int(free.sum())
    return margin, g[: nf + C], (g[nf + C :] if k > 0 else None)


def _subproblem(prob: _Problem, pt: Judged, lin, free: np.ndarray, radii: FloatArray, w_c: float):
    """The convex step (module docstring): (d_alpha (n_free,) [rad], dI (n, C) [A],
    predicted merit decrease) or None when the solver found none.

    Posed to Clarabel directly (`_conic.ConicProgram`) over x = (d_alpha, dI / I_scale row
    by row, clearance slacks, residuals): its structure (which steps have a model, margin,
    ramp and clearance rows) changes from one iteration to the next, so a cvxpy problem
    with parameters would be rebuilt as often, and its canonicalisation cost more than the
    solve (`_subproblem_cvxpy`, the same problem through cvxpy, is the tests' reference)."""
    nf, C, n = int(free.sum()) * (prob.dim - 1), prob.C, prob.n
    I_scale = prob.I_scale
    n_xi = sum(len(item[3]) for item in lin if item[1] is not None and item[3] is not None)
    # the residuals r_k = e_k + J_k z_k are variables of their own (as cvxpy poses a sum of
    # squares): P is then diagonal, where J'J made it dense and ill-conditioned near an optimum
    n_r = sum(len(item[0]) for item in lin if item[1] is not None)
    nx = nf + n * C + n_xi + n_r
    conic = ConicProgram(nx)

    def cols(k: int) -> np.ndarray:  # x's columns of z_k = (d_alpha, dI_k / I_scale)
        return np.concatenate([np.arange(nf), nf + k * C + np.arange(C)])

    P = np.zeros((nx, nx))
    q = np.zeros(nx)

    def rows_on(k: int, M: np.ndarray) -> np.ndarray:  # M (r, nf + C) on z_k as x rows
        out = np.zeros((len(M), nx))
        out[:, cols(k)] = M
        return out

    # trust region (inf-norms) and the current box
    if nf:
        eye = np.zeros((nf, nx))
        eye[:, :nf] = np.eye(nf)
        conic.leq(eye, np.full(nf, radii[0]))
        conic.leq(-eye, np.full(nf, radii[0]))
    eyeI = np.zeros((n * C, nx))
    eyeI[:, nf : nf + n * C] = np.eye(n * C)
    rI = np.repeat(np.asarray(radii[1:], dtype=np.float64), C)
    conic.leq(eyeI, rI)
    conic.leq(-eyeI, rI)
    zero_e = 0.0
    xi_at = nf + n * C
    r_at = nf + n * C + n_xi
    slack_g: list[np.ndarray] = []
    for k, (e, J, A, G, g, _, (margin, mg), ramp) in enumerate(lin):
        I_k = pt.commands[k]
        sel = np.zeros((C, nx))
        sel[:, nf + k * C + np.arange(C)] = I_scale * np.eye(C)  # x -> I_scale dI_k
        for limit in prob.source.limits(np.zeros(C)):
            if isinstance(limit, BoxLimit):
                S = sel[limit.indices]
                conic.leq(S, limit.upper - I_k[limit.indices])
                conic.leq(-S, I_k[limit.indices] - limit.lower)
            elif isinstance(limit, ConeLimit):
                conic.soc(limit.bound, limit.A @ I_k + limit.b, limit.A @ sel)
        for j in range(len(A)):  # every link's field cone
            conic.soc(prob.max_field_t, A[j] @ I_k, A[j] @ sel)
        zero_e += float(np.sum(e**2))
        if J is None:  # no model of this step: its currents stay
            conic.eq(sel / I_scale, np.zeros(C))
            continue
        rows = r_at + np.arange(len(e))
        P[rows, rows] = 2.0
        link = rows_on(k, J)  # J z - r = -e
        link[:, rows] = -np.eye(len(e))
        conic.eq(link, -e)
        r_at += len(e)
        if mg is not None:  # as in _subproblem_cvxpy: the margin row
            conic.leq(-rows_on(k, mg[None]), np.array([margin - min(MARGIN_TARGET, margin)]))
        if ramp is not None:
            m_mid, g_own, g_prev = ramp
            row = -rows_on(k, g_own[None])
            if g_prev is not None:
                row[0, nf + (k - 1) * C + np.arange(C)] -= g_prev
            conic.leq(row, np.array([m_mid - min(MARGIN_TARGET, m_mid)]))
        if G is not None and len(G):
            r = len(G)
            row = -rows_on(k, G)
            row[:, xi_at : xi_at + r] = -np.eye(r)
            conic.leq(row, np.asarray(g, dtype=np.float64))
            q[xi_at : xi_at + r] += w_c
            slack_g.append(np.asarray(g, dtype=np.float64))
            xi_at += r
    if n_xi:
        nonneg = np.zeros((n_xi, nx))
        nonneg[:, nf + n * C : nf + n * C + n_xi] = -np.eye(n_xi)
        conic.leq(nonneg, np.zeros(n_xi))
    reg = np.zeros(nx)
    reg[: nf + n * C] = 2e-8
    P += np.diag(reg)
    scale = max(pt.merit, 1e-12)
    # a breakdown of the solver or no solved status: no step (the caller shrinks the radii)
    x = conic.solve(P / scale, q / scale)
    if x is None:
        return None
    model = float(0.5 * x @ (P - np.diag(reg)) @ x + q @ x)  # sum ||e + J z||^2 + w_c xi
    zero = zero_e + w_c * sum(float(np.sum(np.maximum(0.0, -g))) for g in slack_g)
    a = np.zeros((n, prob.dim - 1))
    if nf:
        a[free] = x[:nf].reshape(-1, prob.dim - 1)
    return a, I_scale * x[nf : nf + n * C].reshape(n, C), zero - model


def _subproblem_cvxpy(
    prob: _Problem, pt: Judged, lin, free: np.ndarray, radii: FloatArray, w_c: float
):
    """`_subproblem` posed through cvxpy: the reference its direct form is tested against
    (tests/unit/test_command_scp.py)."""
    nf, C, n = int(free.sum()) * (prob.dim - 1), prob.C, prob.n
    I_scale = prob.I_scale
    da = cp.Variable(nf) if nf else None
    dI = cp.Variable((n, C))
    terms, cons, slack = [], [], []
    if da is not None:
        cons.append(cp.norm(da, "inf") <= radii[0])
    cons.append(cp.abs(dI) <= np.repeat(np.asarray(radii[1:])[:, None], C, axis=1))
    for k, (e, J, A, G, g, _, (margin, mg), ramp) in enumerate(lin):
        I_new = pt.commands[k] + I_scale * dI[k]
        cons += _limit_constraints(prob.source, I_new)
        # every link's field cone in one constraint (rows of A stacked: one cvxpy atom)
        B_links = cp.reshape(A.reshape(-1, C) @ I_new, (len(A), 3), order="C")
        cons.append(cp.norm(B_links, 2, axis=1) <= prob.max_field_t)
        if J is None:  # no model of this step: its currents stay
            cons.append(dI[k] == 0)
            terms.append(cp.sum_squares(e))
            continue
        z = cp.hstack([da, dI[k]]) if da is not None else dI[k]
        terms.append(cp.sum_squares(e + J @ z))
        if mg is not None:
            # the linearised margin may not fall below the target (nor below where it is):
            # the optimum of a near-snapping path lies on this boundary, and without it the
            # SCP crawls along it by rejected steps
            cons.append(margin + mg @ z >= min(MARGIN_TARGET, margin))
        if ramp is not None:
            m_mid, g_own, g_prev = ramp
            expr = m_mid + g_own @ z
            if g_prev is not None:
                expr = expr + g_prev @ dI[k - 1]
            cons.append(expr >= min(MARGIN_TARGET, m_mid))
        if G is not None and len(G):
            xi = cp.Variable(len(G), nonneg=True)
            cons.append(g + G @ z + xi >= 0)
            slack.append((xi, g))
    model = sum(terms)
    objective = model + w_c * sum(cp.sum(xi) for xi, _ in slack) if slack else model
    reg = 1e-8 * (cp.sum_squares(dI) + (cp.sum_squares(da) if da is not None else 0.0))
    scale = max(pt.merit, 1e-12)
    problem = cp.Problem(cp.Minimize((objective + reg) / scale), cons)
    try:
        problem.solve(solver=cp.CLARABEL)
    except cp.SolverError:
        return None
    if dI.value is None or problem.status not in ("optimal", "optimal_inaccurate"):
        return None
    zero = sum(float(np.sum(item[0] ** 2)) for item in lin) + w_c * sum(
        float(np.sum(np.maximum(0.0, -g))) for _, g in slack
    )
    predicted = zero - (float(objective.value) if objective.value is not None else zero)
    a = np.zeros((n, prob.dim - 1))
    if da is not None and da.value is not None:
        a[free] = np.asarray(da.value).reshape(-1, prob.dim - 1)
    return a, I_scale * np.asarray(dI.value), predicted


def _rotate(mu: FloatArray, alpha: FloatArray) -> FloatArray:
    """The moments turned by ``alpha``, keeping every |mu_s|: in the plane alpha (n,) or
    (n, 1) [rad] the rotation angles; in 3-D alpha (n, 2) [rad] the steps along the two
    tangent directions of `_tangents` (a retraction onto the sphere |mu_s|: its derivative
    at alpha = 0 is those tangents)."""
    alpha = np.asarray(alpha, dtype=np.float64)
    if mu.shape[1] == 2:
        a = alpha.reshape(len(mu))
        c, s = np.cos(a), np.sin(a)
        return np.stack([c * mu[:, 0] - s * mu[:, 1], s * mu[:, 0] + c * mu[:, 1]], -1)
    T = _tangents(mu)  # (n, 3, 2)
    moved = mu + np.einsum("sat,st->sa", T, alpha.reshape(len(mu), 2))
    nrm = np.linalg.norm(mu, axis=1, keepdims=True)
    return moved * nrm / np.maximum(np.linalg.norm(moved, axis=1, keepdims=True), 1e-300)


def _tangents(mu: FloatArray) -> FloatArray:
    """d mu_s / d alpha_s: (n, 2, 1) in the plane (perp(mu_s)); (n, 3, 2) in 3-D, two
    orthogonal tangents of length |mu_s| (scp's end-game basis)."""
    from .scp import _tangent_basis

    if mu.shape[1] == 2:
        return perp(mu)[:, :, None]
    return np.stack([_tangent_basis(m) for m in mu])


def _clip_limits(source: Coils, commands: FloatArray) -> FloatArray:
    """The currents pulled inside the box and, a step at a time, scaled into the power
    limit (the subproblem's solution keeps both to its tolerance only, and the power ended
    a few parts in 1e7 over its bound; a planner checks the returned commands exactly).
    ``commands`` (steps, coils) [A]; the scaling keeps each step's field direction."""
    lim = source.max_current_a
    out = np.clip(commands, -lim, lim) if lim else np.array(commands, dtype=np.float64)
    if source.max_power_w is not None:
        out = np.atleast_2d(out)
        for k in range(out.shape[0]):
            power = source.power_w(out[k])
            if power > source.max_power_w:
                # 1e-12 below the bound: sqrt and the square back are each rounded
                out[k] = out[k] * (math.sqrt(source.max_power_w / power) * (1.0 - 1e-12))
        out = out.reshape(np.shape(commands))
    return out


def _linearized_key(prob: _Problem, pt: Judged) -> bytes | None:
    """Everything of ``pt`` that `_linearize` reads, to the bit (within one problem: the
    source, the wanted path and the scales are the problem's): the moments, the commands
    and per step the chain's link lengths and stiffnesses, the equilibrium's angles, its
    Hessian and the margin. Two points with one key have the same linearisation. None in
    3-D (not kept)."""
    if prob.dim == 3:
        return None
    parts = [
        np.asarray(pt.mu, dtype=np.float64).tobytes(),
        np.asarray(pt.commands, dtype=np.float64).tobytes(),
    ]
    for st in pt.states:
        eq = st.equilibrium
        H = eq.hessian
        parts += [
            st.chain.h.tobytes(),
            st.chain.stiffness.tobytes(),
            np.asarray(eq.theta, dtype=np.float64).tobytes(),
            H.diag.tobytes(),
            H.off.tobytes(),
            b"-" if H.dense is None else H.dense.tobytes(),
            np.float64(st.margin).tobytes(),
        ]
    return b"|".join(len(x).to_bytes(8, "little") + x for x in parts)


def reached_scp(
    tentacle: Tentacle,
    environment: Environment,
    desired: DesiredPath,
    source: Coils,
    mu0: FloatArray,
    commands0: FloatArray,
    *,
    max_field_t: float,
    obstacles: tuple = (),
    min_clearance: float = 0.0,
    fixed_magnetization: bool = False,
    max_iterations: int = 20,
    options: SCPOptions | None = None,
    deadline: float | None = None,
    start: Judged | None = None,
) -> ReachedOutcome:
    """The reached-shape SCP over (mu, I) from (mu0, commands0) (module docstring).

    ``fixed_magnetization``: only the currents move. ``deadline`` (a time.perf_counter()
    instant): no iteration starts after it and an insertion it cuts is rejected; the best
    point judged is returned (status "time_limit"). ``start``: the start's judgement when
    the caller has it (it must be of mu0, commands0). Planar and 3-D (in 3-D without the
    margin and ramp rows and without the followed-equilibria screening)."""
    opts = options if options is not None else SCPOptions()
    prob = _Problem(
        tentacle,
        environment,
        desired,
        source,
        max_field_t=max_field_t,
        obstacles=obstacles,
        min_clearance=min_clearance,
    )
    n = tentacle.n_segments
    free = np.zeros(n, dtype=bool) if fixed_magnetization else np.ones(n, dtype=bool)
    cur = start if start is not None else judge(prob, mu0, commands0, 0.0, deadline)
    w_c = _clearance_weight(cur.sq_error) if obstacles else 0.0
    cur = _rejudged(cur, w_c)
    history = [cur.merit]
    screened_out = 0
    verified, pending = cur, 0  # the last point judged by its insertion; accepted since
    # trust radii (scaled): R[0] the moments' angles [rad], R[1 + k] step k's currents
    # [I / I_scale]; one per step, since a step near its fold (the S-curve's second) has a
    # far shorter linear range than the others, and one shared radius made them all crawl
    R = np.full(n + 1, opts.initial_radius)
    status, it = "max_iterations", 0
    lin = None
    # linearisations by what they read (`_linearized_key`): a provisional point the
    # insertion verifies to the same equilibria, and a verified point returned to after a
    # refused provisional one, are linearised once
    linearized: dict[bytes, list] = {}
    accepted_merits = [cur.merit]
    while it < max_iterations:
        if deadline is not None and time.perf_counter() >= deadline:
            status = "time_limit"
            break
        if cur.merit <= opts.tol_merit:
            status = "converged"
            break
        if float(R.max()) < opts.min_radius:
            status = "stalled"
            break
        it += 1
        if lin is None:
            key = _linearized_key(prob, cur)
            lin = linearized.get(key) if key is not None else None
            if lin is None:
                lin = _linearize(prob, cur, free)
                if key is not None:
                    linearized[key] = lin
        step = _subproblem(prob, cur, lin, free, R, w_c)
        if step is None:
            R *= 0.25
            history.append(verified.merit)
            continue
        da, dI, predicted = step
        if predicted <= opts.tol_decrease * cur.merit:
            status = "converged"
            break
        trial_cmds = _clip_limits(source, cur.commands + dI)
        mu_trial = _rotate(cur.mu, da)
        sizes = _step_sizes(da, dI, prob.I_scale)
        screened = _screen(prob, cur, lin, free, mu_trial, trial_cmds, da, w_c)
        refused = screened is not None and (
            (cur.merit - screened[0].merit) / predicted <= opts.accept_ratio
        )
        if refused:
            # the equilibria followed from the linearisation already refuse the step: no
            # insertion; the steps whose equilibria moved furthest from their prediction
            # (the linearisation's worst) get the smaller radius
            dev = screened[1]
            worst = dev >= 0.5 * dev.max()
            R[1:][worst] = 0.25 * np.minimum(R[1:][worst], np.maximum(sizes[1:][worst], 1e-12))
            R[0] = 0.5 * min(R[0], max(sizes[0], 1e-12))  # type: ignore[index]
            history.append(verified.merit)
            screened_out += 1
            continue
        provisional = (
            screened is not None
            and pending < VERIFY_EVERY - 1
            and (screened[0].admissible or not verified.admissible)
        )
        if provisional:
            trial = screened[0]  # type: ignore[index]
        else:
            try:
                trial = judge(prob, mu_trial, trial_cmds, w_c, deadline)
            except OutOfTime:  # a trial the deadline cut is never kept
                status = "time_limit"
                history.append(verified.merit)
                break
        ratio = (cur.merit - trial.merit) / predicted
        ok = (
            ratio > opts.accept_ratio
            and (provisional or all(s.converged for s in trial.insertion.shapes))  # type: ignore[attr-defined]
            and (trial.admissible or not verified.admissible)
        )
        _log.debug(
            "reached SCP it %d radii %s predicted %.3g actual %.3g admissible %s rms %.4g mm "
            "%s",
            it, np.array2string(R, precision=3), predicted, cur.merit - trial.merit,
            trial.admissible, 1e3 * trial.rms,
            "followed" if provisional else "snapped " + str(
                [s.step for s in trial.insertion.shapes if s.snap_through]  # type: ignore[attr-defined]
            ),
        )
        if not ok or ratio < opts.shrink_ratio:
            R = 0.25 * np.minimum(R, np.maximum(sizes, 1e-12))
        elif ratio > opts.expand_ratio:
            at_boundary = sizes >= 0.99 * R
            R[at_boundary] = np.minimum(2.0 * R[at_boundary], opts.max_radius)
        if not ok and not cur.verified:
            # the insertion refused a step from a provisional point: is that point itself
            # what its followed equilibria said?
            cur, lin, pending = _verify(prob, cur, verified, w_c, deadline), None, 0
            verified = cur
            history.append(verified.merit)
            continue
        if ok:
            cur, lin = trial, None
            if trial.verified:
                verified, pending = trial, 0
            else:
                pending += 1
            accepted_merits.append(cur.merit)
            w = opts.progress_window
            crawl = 0.0
            if len(accepted_merits) > w:  # scp's no-progress rule over the last w steps
                crawl = (1 - opts.tol_progress) * accepted_merits[-1 - w]
            if cur.merit >= crawl > 0:
                history.append(verified.merit)
                status = "converged"
                break
        history.append(verified.merit)
    if not cur.verified:
        cur = _verify(prob, cur, verified, w_c, deadline)
        if cur.merit < history[-1]:
            history.append(cur.merit)  # the provisional point the run ended on, verified
    return ReachedOutcome(
        best=cur,
        history=tuple(history),
        iterations=it,
        status=status,
        insertions=prob.insertions,
        screened=screened_out,
    )


def _verify(
    prob: _Problem, pt: Judged, fallback: Judged, w_c: float, deadline: float | None
) -> Judged:
    """A provisional point judged by its exact insertion: kept when it is admissible (or
    the fallback is not) and at least as good as ``fallback`` (the last verified point),
    else the fallback."""
    try:
        exact = judge(prob, pt.mu, pt.commands, w_c, deadline)
    except OutOfTime:
        return fallback
    good = all(s.converged for s in exact.insertion.shapes)  # type: ignore[attr-defined]
    if good and (exact.admissible or not fallback.admissible) and exact.merit <= fallback.merit:
        return exact
    return fallback


def _step_sizes(da: FloatArray, dI: FloatArray, I_scale: float) -> FloatArray:
    """The step's scaled inf-norms, as the trust radii: (angles, step 1's currents, ...),
    the currents in units of ``I_scale`` [A] (`current_scale`)."""
    return np.concatenate(
        [[float(np.max(np.abs(da), initial=0.0))], np.max(np.abs(dI), axis=1) / I_scale]
    )


def _screen(
    prob: _Problem,
    cur: Judged,
    lin,
    free: np.ndarray,
    mu: FloatArray,
    commands: FloatArray,
    da: FloatArray,
    w_c: float,
) -> tuple[Judged, FloatArray] | None:
    """(The trial point judged provisionally, each step's |theta - prediction|_inf [rad])
    from each step's equilibrium followed by Newton from the linearised prediction ``theta +
    dtheta/dz z`` (as residuals.ReachedShapeResidual predicts), or None where a step has no
    model or its corrector fails. A followed equilibrium is the insertion's unless the
    insertion's push or ramp snaps on the way: a provisional point is verified by the
    insertion before it can be returned (`reached_scp`)."""
    from .fieldload import planar_equilibrium
    from .forward import DEFAULT_OPTIONS
    from .path import obstacle_clearances

    if prob.dim == 3:
        return None  # 3-D: every trial is judged by its insertion
    I_scale = prob.I_scale
    opts = DEFAULT_OPTIONS
    e2, v = 0.0, 0.0
    dev = np.zeros(len(lin))
    followed = []
    ok = True
    tol = opts.stability_tol
    for k, (st, item) in enumerate(zip(cur.states, lin, strict=True)):
        dth = item[5]
        if dth is None:
            return None
        z = np.concatenate([da[free].ravel(), (commands[k] - cur.commands[k]) / I_scale])
        pred = st.equilibrium.theta + dth @ z
        eq = planar_equilibrium(st.chain, pred, mu, prob.source, commands[k], opts.newton)
        if not (eq.converged and eq.positive_definite):
            return None
        dev[k] = float(np.max(np.abs(eq.theta - pred)))
        d, p = st.chain.kinematics(eq.theta)
        centres = p[:-1] + 0.5 * st.chain.h[:, None] * d
        e2 += float(np.sum((centres - prob.want[k]) ** 2))
        margin = st.chain.margin(eq.hessian)
        followed.append(_Followed(st.chain, eq, margin))
        B = np.einsum("jac,c->ja", st_field(prob, centres), commands[k])
        ok = ok and margin > tol and float(np.linalg.norm(B, axis=1).max()) <= (
            prob.max_field_t * (1 + 1e-9)
        )
        if prob.obstacles:
            c = obstacle_clearances(p, prob.tentacle.radius, prob.obstacles)
            v += float(np.sum(np.maximum(0.0, prob.min_clearance + CLEARANCE_BUFFER - c)))
            ok = ok and float(c.min()) >= prob.min_clearance
    e2 /= prob.norm**2
    v /= prob.dl
    pt = Judged(
        mu=mu,
        commands=commands,
        insertion=None,
        metrics=None,
        assessment=None,
        merit=e2 + w_c * v,
        sq_error=e2,
        violation=v,
        states=tuple(followed),
        verified=False,
        followed_ok=ok,
    )
    return pt, dev


@dataclass(slots=True)
class _Followed:
    """A followed equilibrium, as forward.StepState carries it (what `_linearize` reads)."""

    chain: Chain
    equilibrium: object
    margin: float


def st_field(prob: _Problem, centres: FloatArray) -> FloatArray:
    """The per-ampere field (N, 3, C) [T/A] at link centres (planar ones in z = 0)."""
    from .commands import _per_command

    if centres.shape[1] == 2:
        centres = np.column_stack([centres, np.zeros(len(centres))])
    return _per_command(prob.source, centres)[0]


def _rejudged(pt: Judged, w_c: float) -> Judged:
    from dataclasses import replace

    return replace(pt, merit=pt.sq_error + w_c * pt.violation)


def torque_phase_currents(
    model: object,
    mu: FloatArray,
    *,
    max_field_t: float,
    smoothing: float = 1.0,
    regularization: float = 1e-6,
) -> FloatArray:
    """Per step, the currents that best balance the torques at the desired shape at fixed
    mu (`commands.CurrentTorqueModel` rows, no stability term: the reached-shape phase
    judges stability on the insertion), within the source's limits and ``|A(c_j) I_k| <=
    max_field_t`` at every desired link centre, ``smoothing`` [-] weighing the change from
    the previous step's currents against the torque residual: its weight is ``smoothing``
    times the residual's curvature (the trace of J^T J) in the unit of `current_scale`, so
    it reads no box and coils wound with k times the turns get every current over k.
    Returns (n, C)."""
    src = model.source  # type: ignore[attr-defined]
    C, n = model.n_commands, model.n  # type: ignore[attr-defined]
    scale = current_scale(model.A_links[-1], max_field_t)  # the SCP's unit (not the box)
    out = np.zeros((n, C))
    previous = np.zeros(C)
    eye = np.eye(C)
    for k in range(1, n + 1):
        J = model.current_jacobian(k, mu) / model.k_ref  # type: ignore[attr-defined]
        A = model.A_links[k - 1]  # type: ignore[attr-defined]
        # ||c_k / k_ref + J x||^2 + regularization ||x / scale||^2 + smoothing w ||(x -
        # previous) / scale||^2, w = ||J scale||_F^2 (until stop 23 ||J||_F^2 [1/A^2], which
        # made the weight grow as the turns squared), the terms as cvxpy forms them (its
        # program, bit for bit)
        terms = [
            (1.0, J, -(model.c[k - 1] / model.k_ref)),  # type: ignore[attr-defined]
            (regularization, eye / scale, np.zeros(C)),
            (smoothing * float(np.sum((J * scale) ** 2) + 1e-30), eye / scale,
             previous * (1.0 / scale)),
        ]
        x = _least_squares_currents(src, C, terms, [(A[j], max_field_t) for j in range(len(A))])
        if x is None:
            raise ProblemError(f"no currents found for step {k}", ("commands",))
        out[k - 1] = x
        previous = out[k - 1]
    return out


# the torque-phase starts' step-to-step smoothing [-]: without a stability term the
# unsmoothed currents jump and the ramps snap through (S-curve: 3.1 mm at 0 against 0.71 mm
# at 10, the realised uniform design 1.35 mm). Stop 23 made its weight dimensionless
# (`torque_phase_currents`: times the scale squared); 10 / (20 A)^2 = 0.025 keeps, at any
# scale, the weight in amperes that 10 had with eight_coil's 20 A box as the scale
START_SMOOTHING: tuple[float, ...] = (0.025,)
REACHED_ITERATIONS = 15
# the continuation in the limits (`limit_continuation`): the factors the field, current and
# power limits are relaxed by, stage after stage, ending at the request's own (S-curve, from
# the 0.344 mm design: 1.5 then 1.0 gave 0.320 mm in 11 s of CPU; 1.5, 1.25, 1.1, 1.0 gave
# 0.315 in 21 s; the 1.2, 1.1, 1.0 of the whole design 0.337)
CONTINUATION: tuple[float, ...] = (1.5, 1.0)
CONTINUATION_ITERATIONS = 15  # per relaxed stage
# the last stage, at the request's limits: its iterations past 8 cost 5 s of CPU on the
# S-curve for 0.320 -> 0.3195 mm; on the 6-segment S of --paths the same 0.3925 mm at 8 and 15
CONTINUATION_FINAL_ITERATIONS = 8
# the continuation runs where the coil design has not yet halved the uniform design's error
# (issue 19's target): elsewhere the coils already did what was asked, and the stages would
# double the design's time for a few percent
CONTINUATION_WHEN_ABOVE = 0.5  # [-] of the uniform design's full-shape RMS
# with a deadline, the continuation starts only when the time left holds this many times the
# SCP's own time per iteration times the continuation's iterations (measured 0.7 of it on the
# S-curve and the 6-segment S of --paths, 1.2 on the 8-segment S, whose continuation a share
# of 1 started and the deadline cut: its converged design came back time_limit)
CONTINUATION_TIME_SHARE = 1.3
# the hops (`design_coils_scp`): where the continuation has not halved the uniform error,
# the moments' angles of the best design turned by a seeded normal draw (HOP_SIGMA [rad],
# the draw of hop i from np.random.default_rng(HOP_SEED + i)) and the pipeline run again
# from there (its currents kept, and the torque-phase currents at the turned moments; the
# SCP; the continuation), each hop from the best design so far. On the S-curve every start
# that does not inherit the uniform design's magnetisation ended worse (axial 1.31 mm, the
# relaxation's 0.334, the uniform design's other candidates 0.76-1.09, random 0.42-0.70,
# a magnetisation re-fitted to the coil design's currents 0.54-0.86, one moment reversed
# 0.39-1.01: benchmarks/coil_starts.py); hops of 0.1 rad from the 0.320 mm design gave
# 0.309-0.323 each, in a chain 0.304 at the third and 0.297 at the fourth (seeds 300-303;
# seeds 400-405: 0.313, then 0.292 at the fifth), 0.2-0.3 rad 0.319-0.332 each. The seed
# was chosen after seeing the chain work on the S-curve: another path may need more hops
HOPS = 6
HOP_SIGMA = 0.1  # [rad]
HOP_SEED = 300
# the hops run only where the uniform design misses by more than this full-shape RMS [m]
# (issue 19's target applies there): a hop costs a whole coil design (on B 4.5 -> 8.7 s of
# CPU for 0.037 -> 0.032 mm, on the Z of --paths 5 -> 38 s for 0.188 -> 0.159), worth it
# where the coils have yet to halve an error of that size, not on paths followed to 0.1 mm
HOP_WHEN_UNIFORM_ABOVE = 0.5e-3
# before the hops, under the same rules and only where the best design still misses the
# halving by more than OTHER_WHEN_MISSED_BY times (far from it: another basin is wanted, not
# the hops' nearby designs), the pipeline from the first OTHER_STARTS of the uniform
# design's other candidates (``other_designs``, best first). Chosen after seeing s8 and the
# S-curve: s8's 16-start uniform design (1.063 mm) has its coil design at 1.986 after the
# continuation (3.7x the halving) and its third other candidate (start 2) reaches 0.527;
# the S-curve's is at 0.320 (1.05x the halving: the hops take it to 0.304) and its others
# end at 0.76 and 1.09, so there they would only cost time; 1.25 lies between (with the
# 4-start uniform design of design() at its defaults s8's is at 0.908, 1.51x)
OTHER_STARTS = 3
OTHER_WHEN_MISSED_BY = 1.25
# after those, under the same rules (far off at the start, each run only until one halves,
# the same time rule): the pipeline once more from the relaxation's magnetisation
# (`starts.relaxation_magnetization` of the planar problem without its source, a basin the
# seed's starts need not reach) with the uniform design's fields at that magnetisation (a
# "fixed" uniform design) and its torque-phase currents, computed only when reached
# (``relaxation_start``, `relaxation_start_of`: the relaxation costs like n^6). Chosen after
# seeing these very paths, so not checked by them: on s8/6 (stop 22) it reached 0.490 mm
# where the uniform design's other candidates ended at 0.71-1.26, and on all nine paths of
# stop 23 where the target applies (docs/sources.md "Fresh paths after the currents'
# scale") it met s7/5 (0.383, x0.48, where the rules before end at 0.578), improved s8/6
# 0.430 -> 0.371 and s8/12 1.248 -> 1.132, and changed nothing else; the check on paths
# drawn after it: docs/sources.md "The relaxation's start as a 4th basin (stop 23)"
RELAXATION_LABEL = "the relaxation's magnetisation"
# no relaxation's start above this many segments: the relaxation is a semidefinite program
# of side 1 + 4n that cannot be cut by the deadline once started (0.15-0.18 s at n = 8,
# solvers/starts.py; by its n^6 growth about 2 s at 12, not measured). A bound on its cost,
# not a choice made on any path (the paths measured have at most 8 segments)
RELAXATION_MAX_SEGMENTS = 12
# a hop starts only when the time left holds this many times the SCP's and the
# continuation's own time (a hop runs both again)
HOP_TIME_SHARE = CONTINUATION_TIME_SHARE
REACHED_RADIUS = 0.05  # [-] the first trust radius (rad; I / I_scale, `current_scale`): the
# linearised reached shapes hold to about 0.02 on the S-curve, a larger first step is
# rejected. Measured (stop 21) when I_scale was the 20 A box; kept at stop 23 in the new
# unit (eight_coil's I_scale: 14.3-14.5 A at 10 mT on the S-curve and the paths, 0.72 of
# the box; 28.7-28.9 A at A-D's 20 mT: docs/sources.md "The currents' scale (stop 23)")


def design_coils_scp(
    tentacle: Tentacle,
    environment: Environment,
    desired: DesiredPath,
    source: Coils,
    *,
    max_field_t: float,
    obstacles: tuple = (),
    min_clearance: float = 0.0,
    uniform_design: tuple[FloatArray, FloatArray],
    fixed_magnetization: bool = False,
    max_iterations: int = REACHED_ITERATIONS,
    smoothing: tuple[float, ...] = START_SMOOTHING,
    deadline: float | None = None,
    continuation: tuple[float, ...] = CONTINUATION,
    uniform_rms: float | None = None,
    scaled_starts: bool = True,
    continuation_iterations: int = CONTINUATION_ITERATIONS,
    continuation_final_iterations: int = CONTINUATION_FINAL_ITERATIONS,
    hops: int = HOPS,
    other_designs: tuple = (),
    rescue_ends: bool = True,
    relaxation_start: Callable[[float | None], tuple[FloatArray, FloatArray] | None]
    | None = None,
):
    """The coil design: starts, each judged by its exact insertion, then the reached-shape
    SCP over (mu, I) (`reached_scp`) from the best of them (admissible first, then the
    full-shape RMS). Starts: the uniform design (mu, fields) realised by the coils
    (`commands.fit_fields`) and the torque-phase currents at its mu for each ``smoothing``
    (`torque_phase_currents`: a coil set makes gradients, so each segment can see its own
    field). With ``scaled_starts``, where that gave nothing admissible, each start over the
    field limit at the link centres it reaches scaled into it (`scaled_start`) and the SCP
    from the best of those. Then, where the result has not halved
    ``uniform_rms`` [m] (the uniform design's full-shape RMS; None: always), the
    continuation in the limits from it (`limit_continuation` over the factors
    ``continuation``; () for none; ``continuation_iterations`` per relaxed stage,
    ``continuation_final_iterations`` in the last), kept when it is
    admissible and ranks better. Then, where that has still not halved ``uniform_rms``,
    ``uniform_rms`` exceeds HOP_WHEN_UNIFORM_ABOVE, the magnetisation is free and the
    continuation ran to its end: where the best design misses the halving by more than
    OTHER_WHEN_MISSED_BY times, the same pipeline from each of the first OTHER_STARTS of
    ``other_designs`` ((mu, fields) of the uniform design's other candidates, best first:
    `other_designs_of`), and, where none of them halved it, once more from
    ``relaxation_start(deadline)`` ((mu, fields) of the relaxation's magnetisation, computed
    only when reached: `relaxation_start_of`; None from it or no ``relaxation_start``: not
    run), its end listed in ``candidates`` as RELAXATION_LABEL's whether kept or not; then
    up to ``hops`` hops (HOP_SIGMA, HOP_SEED: each the
    pipeline from the best design's moments turned by a seeded draw); each kept where it is
    admissible and ranks better, until one halves it; each starts only when the time left
    holds HOP_TIME_SHARE times the SCP's and the continuation's time. With
    ``rescue_ends`` and where ``uniform_rms`` exceeds HOP_WHEN_UNIFORM_ABOVE (or is None),
    an SCP end (the first, an other candidate's, a hop's) that is not admissible and over
    the field limit where it reaches is scaled into it and the SCP run again from there.
    ``deadline`` (a time.perf_counter() instant): the first start is always judged; no
    other work starts after it. Returns a `commands.CoilDesign` (its shapes: the exact
    insertion of its commands; the best point judged, never one that ranks below a start's
    or the SCP's)."""
    from .commands import CoilDesign, CurrentTorqueModel, fit_fields

    t0 = time.perf_counter()
    prob = _Problem(
        tentacle,
        environment,
        desired,
        source,
        max_field_t=max_field_t,
        obstacles=obstacles,
        min_clearance=min_clearance,
    )
    model = CurrentTorqueModel(tentacle, environment, desired, source, stability=False)
    mu_u = np.asarray(uniform_design[0], dtype=np.float64)
    cut: list[str] = []

    def late() -> bool:
        return deadline is not None and time.perf_counter() >= deadline

    starts: list[tuple[str, Judged]] = []
    cmd_u = fit_fields(model, np.asarray(uniform_design[1]), max_field_t=max_field_t)
    # the first start is judged whatever the deadline: there is nothing to return without it
    starts.append(("the uniform design realised", judge(prob, mu_u, cmd_u, 0.0, None)))
    for i, sm in enumerate(smoothing):
        try:
            cmd = None if late() else torque_phase_currents(
                model, mu_u, max_field_t=max_field_t, smoothing=sm
            )
        except ProblemError:  # no torque-phase currents: the other starts remain
            continue
        try:
            if cmd is None:
                raise OutOfTime("the deadline passed")
            judged = judge(prob, mu_u, cmd, 0.0, deadline)
        except OutOfTime:
            cut.append(f"{len(smoothing) - i} of {len(smoothing)} torque-phase starts not tried")
            break
        starts.append((f"torque phase, smoothing {sm:g}", judged))
    tried = [(label, j.rms, j.admissible) for label, j in starts]

    def rank(j: Judged) -> tuple[bool, float]:
        return (not j.admissible, j.rms)

    def polish(start: Judged) -> ReachedOutcome:
        return reached_scp(
            tentacle,
            environment,
            desired,
            source,
            start.mu,
            start.commands,
            max_field_t=max_field_t,
            obstacles=obstacles,
            min_clearance=min_clearance,
            fixed_magnetization=fixed_magnetization,
            max_iterations=max_iterations,
            options=SCPOptions(initial_radius=REACHED_RADIUS),
            deadline=deadline,
            start=start,
        )

    label, best = min(starts, key=lambda s: rank(s[1]))

    def take(point: Judged, point_label: str) -> None:
        # a later stage's point replaces the best only where it ranks better
        nonlocal best, label
        if rank(point) < rank(best):
            best, label = point, point_label
            tried.append((label, best.rms, best.admissible))

    def halved() -> bool:
        return uniform_rms is not None and best.rms <= CONTINUATION_WHEN_ABOVE * uniform_rms

    def applies() -> bool:
        # issue 19's target applies where the uniform design misses by more than 0.5 mm:
        # only there do the rules below run (elsewhere the designs are stop 21's to the bit)
        return uniform_rms is None or uniform_rms > HOP_WHEN_UNIFORM_ABOVE

    def rescued(end: Judged, what: str) -> Judged:
        # an SCP end over the field limit where it reaches, scaled into it (`scaled_start`)
        # and the SCP again from there; the best of the three. Why: the SCP from a start
        # over the limit can end near the path still over it by a hair (s8's 16-start
        # uniform design's candidate start 2: 0.5274 mm with 10.006 mT in the plane at a 10
        # mT limit; scaled 0.5276 mm, then the SCP 0.5265, admissible), and only an
        # admissible point is ever kept (coil_starts.py rescued it so; the solver had not)
        if (
            end.admissible
            or end.assessment is None
            or end.assessment.within_field_limit  # type: ignore[attr-defined]
            or not rescue_ends
            or not applies()
            or late()
        ):
            return end
        try:
            scaled = scaled_start(prob, end, prob.source, max_field_t, deadline)
        except OutOfTime:
            cut.append(f"{what}: its end scaled into the field limit not tried")
            return end
        again = polish(scaled)
        if again.status == "time_limit":
            cut.append(f"{what}, scaled into the field limit: {again.iterations} iterations")
        return min((end, scaled, again.best), key=rank)

    def rerun(mu: FloatArray, commands: tuple, what: str, record: bool = False) -> bool:
        # the pipeline again from ``mu`` with each of ``commands`` (thunks: a ProblemError
        # drops that one), each judged; the SCP from the best, its end rescued into the
        # field limit, the continuation where that has not halved the uniform error; kept
        # where admissible and better (with ``record``, listed in ``tried`` even when not
        # kept). False when the time cut it
        cuts = len(cut)
        judged = []
        try:
            for make in commands:
                try:
                    cmd = make()
                except ProblemError:  # no such currents: the others remain
                    continue
                judged.append(judge(prob, mu, cmd, 0.0, deadline))
        except OutOfTime:
            cut.append(f"{what} not finished")
            return False
        if not judged:
            return True
        start = min(judged, key=rank)
        again = polish(start)
        point = again.best if rank(again.best) < rank(start) else start
        if again.status == "time_limit":
            cut.append(f"{what}: {again.iterations} iterations")
        else:
            saved = rescued(point, what)
            if saved is not point:
                point, what = saved, f"{what}, scaled into the field limit, SCP again"
            if len(cut) == cuts and (
                uniform_rms is None or point.rms > CONTINUATION_WHEN_ABOVE * uniform_rms
            ):
                cont = limit_continuation(
                    prob, point, continuation, fixed_magnetization, deadline,
                    continuation_iterations, continuation_final_iterations,
                )
                if cont.status == "time_limit":
                    cut.append(f"{what}'s continuation: {cont.stages} stages")
                if cont.best is not None and cont.best.admissible and rank(cont.best) < rank(
                    point
                ):
                    point = cont.best
        # only an admissible point replaces the best (a start turned from it need not be)
        kept = len(tried)
        if point.admissible:
            take(point, what)
        if record and len(tried) == kept:
            tried.append((what, point.rms, point.admissible))
        return len(cut) == cuts

    def torque_phase(mu: FloatArray):
        sm = smoothing[0] if smoothing else START_SMOOTHING[0]
        return lambda: torque_phase_currents(model, mu, max_field_t=max_field_t, smoothing=sm)

    def given(commands: FloatArray):
        return lambda: commands

    def fitted(fields: FloatArray):
        return lambda: fit_fields(model, np.asarray(fields), max_field_t=max_field_t)

    def no_time(need: float) -> bool:
        return deadline is not None and time.perf_counter() + need > deadline

    def far_off() -> bool:
        # the best design misses the halving by more than OTHER_WHEN_MISSED_BY: another
        # basin is wanted, not the hops' nearby designs
        return uniform_rms is None or best.rms > (
            OTHER_WHEN_MISSED_BY * CONTINUATION_WHEN_ABOVE * uniform_rms
        )

    def from_others(need: float) -> bool:
        # the uniform design's other candidates (best first): other basins of the
        # magnetisation, each the whole pipeline from its moments (its fields realised by
        # the coils, and its torque-phase currents)
        for j, (mu_o, fields_o) in enumerate(other_designs[:OTHER_STARTS]):
            if halved() or no_time(need):
                return True
            mu_o = np.asarray(mu_o, dtype=np.float64)
            if not rerun(mu_o, (fitted(fields_o), torque_phase(mu_o)),
                         f"the uniform design's candidate {j + 2}, reached-shape SCP"):
                return False
        return from_relaxation(need)

    def from_relaxation(need: float) -> bool:
        # the relaxation's magnetisation (RELAXATION_LABEL's comment), made only here: on
        # every path already halved, or not far off, it is never computed
        if relaxation_start is None or halved() or no_time(need):
            return True
        made = relaxation_start(deadline)
        if made is None:  # no relaxation (3-D, too many segments, its solver failed)
            return True
        mu_r = np.asarray(made[0], dtype=np.float64)
        return rerun(mu_r, (fitted(made[1]), torque_phase(mu_r)),
                     f"{RELAXATION_LABEL}, reached-shape SCP", record=True)

    def hop_from(count: int, need: float) -> None:
        # hops from the best design so far, each the whole pipeline from its moments turned
        # by a seeded draw: the local designs of one basin end where the SCP stops paying
        # (module constants: the S-curve's), and a turned start lands in a nearby one
        base = label
        for i in range(count):
            if halved() or no_time(need):
                return
            shape = (len(best.mu), best.mu.shape[1] - 1)
            turned = _rotate(best.mu, np.random.default_rng(HOP_SEED + i).normal(
                0.0, HOP_SIGMA, shape))
            if not rerun(turned, (given(best.commands), torque_phase(turned)),
                         f"{base}, hop {i + 1}"):
                return

    outcome = None
    scp_time = 0.0
    if late():
        cut.append("the reached-shape SCP not run")
    else:
        t_scp = time.perf_counter()
        outcome = polish(best)
        scp_time = time.perf_counter() - t_scp
        if outcome.status == "time_limit":
            cut.append(f"the reached-shape SCP: {outcome.iterations} iterations")
        start_label = label
        take(outcome.best, f"{start_label}, reached-shape SCP")
        if outcome.status != "time_limit" and not best.admissible:
            take(
                rescued(outcome.best, "the reached-shape SCP"),
                f"{start_label}, reached-shape SCP, scaled into the field limit, SCP again",
            )
    # a start whose currents were fitted at the desired link centres can exceed the field
    # limit at the centres it reaches (the 8-segment S of coil_designs.py --paths: 10.2 mT at
    # steps 5 and 8, and the SCP from either start ended on a snap): where nothing admissible
    # came out, such starts are tried scaled into it, and the SCP from the best of them
    rescue = []
    for s_label, j in starts if scaled_starts and not best.admissible else ():
        if j.assessment.within_field_limit or late():  # type: ignore[attr-defined]
            continue
        try:
            scaled = scaled_start(prob, j, prob.source, max_field_t, deadline)
        except OutOfTime:
            cut.append("a start scaled into the field limit not tried")
            break
        rescue.append((f"{s_label}, scaled into the field limit", scaled))
        tried.append((rescue[-1][0], scaled.rms, scaled.admissible))
    if rescue:
        r_label, r_best = min(rescue, key=lambda s: rank(s[1]))
        if rank(r_best) < rank(best):
            label, best = r_label, r_best
        if not late() and outcome is not None:
            again = polish(r_best)
            if again.status == "time_limit":
                cut.append(f"the SCP from a scaled start: {again.iterations} iterations")
            take(again.best, f"{r_label}, reached-shape SCP")
    if (
        continuation
        and outcome is not None
        and (uniform_rms is None or best.rms > CONTINUATION_WHEN_ABOVE * uniform_rms)
    ):
        stage_iterations = continuation_iterations * (len(continuation) - 1)
        stage_iterations += continuation_final_iterations
        need = CONTINUATION_TIME_SHARE * scp_time * stage_iterations / max(
            outcome.iterations, 1
        )
        # not started where it would not finish: a cut continuation would turn a converged
        # design into a time-limited one for nothing it could keep
        if deadline is None or time.perf_counter() + need <= deadline:
            t_cont = time.perf_counter()
            cont = limit_continuation(
                prob, best, continuation, fixed_magnetization, deadline,
                continuation_iterations, continuation_final_iterations,
            )
            cont_time = time.perf_counter() - t_cont
            if cont.status == "time_limit":
                cut.append(f"the continuation in the limits: {cont.stages} stages")
            # only an admissible result replaces the SCP's: a stage's start scaled into the
            # limits on its old shapes, never improved, could keep a field over the limit
            if cont.best is not None and cont.best.admissible:
                take(cont.best, f"{label}, continuation in the limits")
            if (
                not fixed_magnetization
                and cont.status == "done"
                and (uniform_rms is None or uniform_rms > HOP_WHEN_UNIFORM_ABOVE)
            ):
                hop_need = HOP_TIME_SHARE * (scp_time + cont_time)
                if not far_off() or from_others(hop_need):
                    hop_from(hops, hop_need)
    ins = best.insertion
    shapes = ins.shapes  # type: ignore[attr-defined]
    rn = float(np.linalg.norm(model.residual(best.mu, best.commands)))
    return CoilDesign(
        magnetization=best.mu,
        commands=best.commands,
        fields=np.array([s.field_at_links[-1] for s in shapes]),
        shapes=shapes,
        metrics=best.metrics,  # type: ignore[arg-type]
        assessment=best.assessment,  # type: ignore[arg-type]
        candidates=tuple(tried),
        selected=label,
        residual_norm=rn,
        solve_time_s=time.perf_counter() - t0,
        timed_out=bool(cut),
        cut="; ".join(cut),
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class Continuation:
    """How `limit_continuation` ended: its last stage's point (Judged at the request's own
    limits; None when that stage was not reached), the stages run, and "done" or
    "time_limit"."""

    best: Judged | None
    stages: int
    status: str


def relaxation_start_of(problem, options):
    """The ``relaxation_start`` of `design_coils_scp` for ``problem`` (a DesignProblem; its
    source is dropped) designed with ``options`` (a DesignOptions): a function of the
    deadline (a time.perf_counter() instant, or None) returning (mu (n, 2) [A m^2] body
    frame, fields (n, 2) [T] per step), the relaxation's magnetisation
    (`starts.relaxation_magnetization`) and the uniform design's fields with that
    magnetisation fixed (``magnetization_mode`` "fixed", within ``options.time_limit_s``
    and the time left), or None: a 3-D problem (the relaxation is planar), more than
    RELAXATION_MAX_SEGMENTS segments, no relaxation, or no time left. Nothing is computed
    before it is called."""
    from dataclasses import replace

    def make(deadline: float | None) -> tuple[FloatArray, FloatArray] | None:
        from . import starts
        from .design import design

        if (
            not isinstance(problem.environment, Environment)
            or problem.tentacle.n_segments > RELAXATION_MAX_SEGMENTS
        ):
            return None
        inner = replace(problem, source=None, max_pose_change=None)
        mu = starts.relaxation_magnetization(inner)
        if mu is None:
            return None
        opts = options
        if deadline is not None:
            left = deadline - time.perf_counter()
            if left <= 0.0:
                return None
            opts = replace(options, time_limit_s=min(options.time_limit_s, left))
        # only the fields are read: no tip-driven comparison (a request's default), whose
        # torque and reached-shape phases a fixed design would run and then never return
        fixed = replace(inner, magnetization_mode="fixed", fixed_magnetization=mu,
                        compare_baseline=False)
        return mu, np.asarray(design(fixed, opts).fields)

    return make


def other_designs_of(result) -> tuple[tuple[FloatArray, FloatArray], ...]:
    """The (magnetisation, fields) of a uniform DesignResult's candidates other than the
    one it selected, best first by their own rank (bad steps, then score): the
    ``other_designs`` of `design_coils_scp`."""
    others = [c for c in getattr(result, "candidates", ()) if c.label != result.selected]
    others.sort(key=lambda c: (c.bad_steps, c.score))
    return tuple((c.magnetization, c.fields) for c in others)


def relaxed_source(source: Coils, factor: float) -> Coils:
    """The same coils with the current bound times ``factor`` and the power bound times
    ``factor**2`` (a current ``factor`` times larger dissipates ``factor**2`` the power)."""
    return Coils(
        source.coils,
        max_current_a=None if source.max_current_a is None else source.max_current_a * factor,
        max_power_w=None if source.max_power_w is None else source.max_power_w * factor**2,
    )


def scaled_into_limits(
    prob: _Problem, shapes, commands: FloatArray, source: Coils, max_field_t: float
) -> FloatArray:
    """The commands with each step's currents scaled down (by one factor per step, so its
    field keeps its direction at every point) until the step keeps ``source``'s current box
    and power limit and ``|B| <= max_field_t`` at the link centres of its reached shape in
    ``shapes``, with 1e-4 to spare; steps already within are unchanged."""
    out = np.array(commands, dtype=np.float64)
    for k, s in enumerate(shapes):
        I_k = out[k]
        B = np.einsum("jac,c->ja", st_field(prob, s.centres), I_k)
        factor = max_field_t / max(float(np.linalg.norm(B, axis=1).max()), 1e-300)
        if source.max_current_a is not None:
            factor = min(factor, source.max_current_a / max(float(np.abs(I_k).max()), 1e-300))
        if source.max_power_w is not None:
            factor = min(factor, math.sqrt(source.max_power_w / max(source.power_w(I_k), 1e-300)))
        if factor < 1.0:
            out[k] = I_k * factor * (1.0 - 1e-4)
    return out


def scaled_start(
    prob: _Problem,
    pt: Judged,
    source: Coils,
    max_field_t: float,
    deadline: float | None,
    mu: FloatArray | None = None,
    commands: FloatArray | None = None,
) -> Judged:
    """``pt``'s commands (or ``commands`` at ``mu``, reaching ``pt``'s shapes) scaled into
    ``source``'s limits and ``max_field_t`` (`scaled_into_limits`) on the shapes they reach,
    judged by ``prob``: the scaled currents move the shapes, and the field at the moved link
    centres can still exceed the limit, so it is scaled again on those (at most three
    insertions). Raises OutOfTime when the deadline cuts an insertion."""
    mu = pt.mu if mu is None else mu
    commands = pt.commands if commands is None else commands
    shapes = pt.insertion.shapes  # type: ignore[attr-defined]
    out = pt
    for _ in range(3):
        cmds = scaled_into_limits(prob, shapes, commands, source, max_field_t)
        if out is not pt and np.array_equal(cmds, commands):
            break
        # pt's own insertion where nothing was scaled (a continuation stage whose start
        # keeps its limits: the S-curve's first), judged anew against prob's limits
        out = judge(prob, mu, cmds, 0.0, deadline, reuse=pt if out is pt else None)
        shapes, commands = out.insertion.shapes, cmds  # type: ignore[attr-defined]
    return out


def limit_continuation(
    prob: _Problem,
    start: Judged,
    factors: tuple[float, ...],
    fixed_magnetization: bool = False,
    deadline: float | None = None,
    max_iterations: int = CONTINUATION_ITERATIONS,
    final_iterations: int | None = None,
) -> Continuation:
    """A continuation in the limits from ``start``: per factor f, the reached-shape SCP with
    the field, current and power limits relaxed by f (`relaxed_source`; the field limit
    ``f max_field_t``), started from the previous stage's point scaled into the stage's
    limits (`scaled_into_limits`: a step whose currents a relaxed stage raised beyond them
    keeps its field directions, at the magnitude allowed). The last factor must be 1: the
    last stage designs at exactly the request's limits and is judged by the request's
    assessment, so what it returns keeps every limit as the SCP's own result does.

    Why: the SCP ends where its linearised steps stop paying (the S-curve: the ramp of step
    1 near its fold), and a stage with room in the limits moves the design off that point;
    tightening back lands in another local design, often a better one (the S-curve: 0.344
    -> 0.320 mm). Not guaranteed better: the caller keeps the better of the two.
    ``max_iterations`` per relaxed stage, ``final_iterations`` (None: the same) in the last."""
    if not factors or factors[-1] != 1.0:
        raise ValueError("a continuation in the limits ends at factor 1 (the request's limits)")
    mu, commands = start.mu, start.commands
    last = None
    for i, f in enumerate(factors):
        if deadline is not None and time.perf_counter() >= deadline:
            return Continuation(best=None, stages=i, status="time_limit")
        src = prob.source if f == 1.0 else relaxed_source(prob.source, f)
        field = prob.max_field_t * f
        stage = _Problem(
            prob.tentacle,
            prob.environment,
            prob.desired,
            src,
            max_field_t=field,
            obstacles=prob.obstacles,
            min_clearance=prob.min_clearance,
        )
        try:
            first = scaled_start(stage, last or start, src, field, deadline, mu, commands)
            out = reached_scp(
                prob.tentacle,
                prob.environment,
                prob.desired,
                src,
                first.mu,
                first.commands,
                max_field_t=field,
                obstacles=prob.obstacles,
                min_clearance=prob.min_clearance,
                fixed_magnetization=fixed_magnetization,
                max_iterations=(
                    max_iterations if f != 1.0 or final_iterations is None else final_iterations
                ),
                options=SCPOptions(initial_radius=REACHED_RADIUS),
                deadline=deadline,
                start=first,
            )
        except OutOfTime:  # the deadline cut one of the stage's insertions
            return Continuation(best=None, stages=i, status="time_limit")
        last = out.best
        mu, commands = last.mu, last.commands
        if out.status == "time_limit":
            done = i + 1
            return Continuation(best=last if f == 1.0 else None, stages=done, status="time_limit")
    return Continuation(best=last, stages=len(factors), status="done")
