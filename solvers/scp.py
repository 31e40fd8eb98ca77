"""Sequential convex programming: linearise -> solve the convex subproblem -> accept/reject -> stop.

Two residual models share the loop (and the compiled subproblem):

* ``TorqueResidual``: the paper's objective, lambda(x) / k at the *desired* shapes (exactly
  bilinear in (mu, B)), with the stability LMI at the desired shapes.
* ``ReachedShapeResidual``: the shape actually reached: (centres of the forward-simulated
  equilibria - desired centres) / link length, linearised through the implicit function
  theorem ``dq*/dx = -H^{-1} d(grad U)/dx``, with the stability LMI at the reached shapes.

The subproblem's step may leave the circle |mu_s| = C for its relaxation |mu_s| <= C (the
tightening term pulls it back); every trial point is then projected exactly onto the circle
and the true merit is evaluated there:
    phi(x) = ||r(x)||^2 + w_s sum_k max(0, margin - lambda_min(H_k) / k)
so the ratio test judges the projected point, and every iterate is feasible. When the loop
stops the fields are polished with mu fixed (then the subproblem is exact: the residual and
the Hessian are affine in B).
A step is accepted when the ratio rho of actual to predicted decrease exceeds
``accept_ratio``; the trust radius (||.||_inf, scaled units) grows by 2 when rho >
``expand_ratio`` and the step reached the boundary, and shrinks by 4 when rho < ``shrink_ratio``.

Stopping rules (documented in SCPOptions): merit below ``tol_merit`` (an exact, stable design);
predicted decrease below ``tol_decrease * phi`` (a stationary point of the model);
trust radius below ``min_radius``; the iteration limit; the deadline. The first three count
as converged.
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from .errors import SubproblemSolveError
from .forward import simulate, step_equilibrium_sensitivity
from .metrics import shape_error_vector
from .model import Environment, FloatArray, StepModel, Tentacle, hessian_from_curvature
from .path import DesiredPath, ObstacleLike
from .result import IterationRecord, Shape
from .subproblem import (
    Backend,
    SubproblemData,
    SubproblemKey,
    SubproblemSolution,
    get_subproblem,
)


def auto_stability_rank(n_links: int) -> int:
    """Size of the per-step stability LMI when the caller does not choose one.

    The full LMI (every mode of a step with up to 4 links) for short chains; for long chains
    the 2 softest modes: Clarabel's cost grows steeply with the PSD blocks' size (at n = 32,
    a rank-4 subproblem takes about 5x as long as a rank-2 one for the same progress), and
    the softest modes are the ones that lose stability.
    """
    return 4 if n_links <= 8 else 2


@dataclass(frozen=True, slots=True, kw_only=True)
class SCPOptions:
    """Parameters of the SCP loop (scaled units [-] unless stated).

    stability_margin: required lambda_min(H_k) / k at every step (k = E I / dl).
    stability_rank: size of the per-step LMI (the softest modes); exact for kL <= rank.
    tol_merit: stop when phi <= tol_merit (torque phase: ||lambda|| / k <= 1e-10).
    tol_decrease: stop when the predicted decrease <= tol_decrease * phi (+ 1e-26).
    """

    max_iterations: int = 60
    initial_radius: float = 0.3
    min_radius: float = 1e-8
    max_radius: float = 2.0
    accept_ratio: float = 0.05
    shrink_ratio: float = 0.25
    expand_ratio: float = 0.75
    stability_margin: float = 0.05
    stability_rank: int = 4
    tol_merit: float = 1e-20
    tol_decrease: float = 1e-4
    backend: Backend = Backend.CLARABEL


@dataclass(slots=True)
class Evaluation:
    """The residual model evaluated at x: r (m,), J (m, p), stability data per step."""

    r: FloatArray
    J: FloatArray
    M0: list[FloatArray]
    A: list[FloatArray]
    lam_min: FloatArray  # (n,) smallest Hessian eigenvalue / k per step
    shapes: tuple[Shape, ...] | None = None


class Residual(Protocol):
    """Anything run_scp can linearise: scaled x (4n,) -> Evaluation."""

    def __call__(self, x: FloatArray) -> Evaluation: ...


@dataclass(slots=True)
class Context:
    """Everything the residual models need, with the scaling of x."""

    tentacle: Tentacle
    environment: Environment
    desired: DesiredPath
    obstacles: tuple[ObstacleLike, ...]
    max_field: float  # [T]
    stability_rank: int
    min_clearance: float = 0.0  # [m] a link closer than this to an obstacle is a contact
    C: float = field(init=False)
    k_ref: float = field(init=False)
    steps: list[StepModel] = field(init=False)

    def __post_init__(self) -> None:
        self.C = self.tentacle.moment_magnitude
        self.k_ref = self.tentacle.reference_stiffness
        n = self.tentacle.n_segments
        self.steps = [StepModel(self.tentacle, self.environment, k) for k in range(1, n + 1)]

    @property
    def n(self) -> int:
        return self.tentacle.n_segments

    def unpack(self, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Scaled x -> (mu (n, 2) [A m^2], B (n, 2) [T])."""
        n = self.n
        return self.C * x[: 2 * n].reshape(n, 2), self.max_field * x[2 * n :].reshape(n, 2)

    def pack(self, mu: FloatArray, B: FloatArray) -> FloatArray:
        return np.concatenate([(mu / self.C).ravel(), (B / self.max_field).ravel()])

    def stability_data(
        self, k: int, q: FloatArray, mu: FloatArray, B: FloatArray
    ) -> tuple[FloatArray, FloatArray, float]:
        """(V^T H V / k_ref, d vec(V^T H V)/dx / k_ref, lambda_min / k_ref) at step k (0-based)."""
        sm = self.steps[k]
        kin = sm.kin(q)
        mb = sm.world_moments(kin.theta, mu)
        h = sm.theta_curvature(kin, mb, B)
        _, _, dh_dmu, dh_dB = sm.design_jacobians(q, mu, B)
        return self.stability_from_curvature(k, h, dh_dmu, dh_dB)

    def stability_from_curvature(
        self, k: int, h: FloatArray, dh_dmu: FloatArray, dh_dB: FloatArray
    ) -> tuple[FloatArray, FloatArray, float]:
        """The LMI data from the theta-curvatures h (N,) and their design derivatives.

        H = K + T^T diag(h) T, so V^T dH V = W^T diag(dh) W with W = T V: the reduced LMI's
        Jacobian is a (r^2, N) matrix of mode products times dh/dx.
        """
        sm = self.steps[k]
        H = hessian_from_curvature(sm.stiffness, h)
        w, V = np.linalg.eigh(H)
        r = min(len(h), self.stability_rank)
        W = np.cumsum(V[:, :r], axis=0)  # (T V)_l: the theta-space image of the soft modes
        N, n = len(h), self.n
        dh = np.zeros((N, 4 * n))
        dh[:, : 2 * n] = dh_dmu.reshape(N, 2 * n) * self.C
        dh[:, 2 * n + 2 * k : 2 * n + 2 * k + 2] = dh_dB * self.max_field
        outer = (W[:, :, None] * W[:, None, :]).reshape(N, r * r)
        A = outer.T @ dh / self.k_ref
        M0 = np.diag(w[:r]) / self.k_ref
        return M0, A, float(w[0] / self.k_ref)


class TorqueResidual:
    """The paper's lambda / k at the desired shapes, exactly bilinear in (mu, B).

    At a fixed shape every torque and theta-curvature is ``c + sum_s mu_s^T M_s B``, so the
    tensors M (residual) and Nc (curvature) are extracted once from the model's Jacobians
    (which are linear in B) and each evaluation is a few tensor contractions.
    """

    def __init__(self, ctx: Context) -> None:
        self.ctx = ctx
        L = ctx.tentacle.links_per_segment
        n = ctx.n
        zero = np.zeros((n, 2))
        self.steps = []
        for k, sm in enumerate(ctx.steps):
            q = ctx.desired.at_step(k + 1, L)
            kin = sm.kin(q)
            c = sm.gradient(q, zero, np.zeros(2))
            h0 = sm.theta_curvature(kin, np.zeros((len(q), 2)), np.zeros(2))
            jac = [sm.design_jacobians(q, zero, e) for e in np.eye(2)]
            M = np.stack([j[0] for j in jac], axis=-1)  # (N, n, 2, 2): [i, s, a, b]
            Nc = np.stack([j[2] for j in jac], axis=-1)
            self.steps.append((c, h0, M, Nc))

    def __call__(self, x: FloatArray) -> Evaluation:
        ctx = self.ctx
        mu, B = ctx.unpack(x)
        n = ctx.n
        rs, Js, M0s, As, lams = [], [], [], [], []
        for k, (c, h0, M, Nc) in enumerate(self.steps):
            Bk = B[k]
            dr_dmu = M @ Bk  # (N, n, 2)
            dr_dB = np.einsum("isab,sa->ib", M, mu)
            rs.append((c + np.einsum("isa,sa->i", dr_dmu, mu)) / ctx.k_ref)
            N = len(c)
            J = np.zeros((N, 4 * n))
            J[:, : 2 * n] = dr_dmu.reshape(N, 2 * n) * (ctx.C / ctx.k_ref)
            J[:, 2 * n + 2 * k : 2 * n + 2 * k + 2] = dr_dB * (ctx.max_field / ctx.k_ref)
            Js.append(J)
            dh_dmu = Nc @ Bk
            dh_dB = np.einsum("isab,sa->ib", Nc, mu)
            h = h0 + np.einsum("isa,sa->i", dh_dmu, mu)
            M0, A, lam = ctx.stability_from_curvature(k, h, dh_dmu, dh_dB)
            M0s.append(M0)
            As.append(A)
            lams.append(lam)
        return Evaluation(np.concatenate(rs), np.vstack(Js), M0s, As, np.array(lams))


class ReachedShapeResidual:
    """(centres of the forward-simulated shapes - desired centres) / link length."""

    def __init__(self, ctx: Context) -> None:
        self.ctx = ctx

    def __call__(self, x: FloatArray) -> Evaluation:
        ctx = self.ctx
        mu, B = ctx.unpack(x)
        n = ctx.n
        h = ctx.tentacle.link_length
        shapes = simulate(
            ctx.tentacle, ctx.environment, mu, B, ctx.obstacles, min_clearance=ctx.min_clearance
        )
        r = shape_error_vector(shapes, ctx.desired, ctx.tentacle) / h
        Js, M0s, As, lams = [], [], [], []
        for k, (sm, s) in enumerate(zip(ctx.steps, shapes, strict=True)):
            q = s.joint_angles
            N = len(q)
            dq_dmu, dq_dB = np.zeros((N, n, 2)), np.zeros((N, 2))
            if s.min_hessian_eigenvalue > 0:
                # no implicit derivative at an unstable or singular point: the ratio test
                # then judges the step on the true insertion alone
                with contextlib.suppress(np.linalg.LinAlgError):
                    _, dq_dmu, dq_dB = step_equilibrium_sensitivity(sm, q, mu, B[k])
            dq = np.zeros((N, 4 * n))
            dq[:, : 2 * n] = dq_dmu.reshape(N, 2 * n) * ctx.C
            dq[:, 2 * n + 2 * k : 2 * n + 2 * k + 2] = dq_dB * ctx.max_field
            kin = sm.kin(q)
            # d c_j / d q_i = perp(c_j - p_{i-1}) for i <= j
            rel = kin.c[:, None, :] - kin.p[None, :-1, :]  # (j, i, 2)
            dc = np.stack([-rel[..., 1], rel[..., 0]], axis=-1)
            dc *= np.tril(np.ones((N, N)))[:, :, None]
            dc_dq = dc.transpose(0, 2, 1).reshape(2 * N, N)  # rows (j, xy)
            Js.append(dc_dq @ dq / h)
            M0, A, lam = ctx.stability_data(k, q, mu, B[k])
            M0s.append(M0)
            As.append(A)
            lams.append(lam)
        return Evaluation(r, np.vstack(Js), M0s, As, np.array(lams), shapes)


@dataclass(slots=True)
class SCPOutcome:
    x: FloatArray
    evaluation: Evaluation
    merit: float
    converged: bool
    reason: str
    iterations: int
    history: list[IterationRecord]
    inaccurate: bool = False
    failed: bool = False
    timed_out: bool = False


def project(x: FloatArray, n: int, free_mu: FloatArray | None = None) -> FloatArray:
    """Exact projection: |mu_s| = 1 (scaled) for every free segment, |B_k| <= 1.

    Fixed moments (free_mu = 0, e.g. a user's fixed magnetisation) keep their magnitude.
    """
    y = x.copy()
    mu = y[: 2 * n].reshape(n, 2)
    nrm = np.linalg.norm(mu, axis=1)
    ok = nrm > 1e-9
    if free_mu is not None:
        ok &= free_mu > 0
    mu[ok] /= nrm[ok, None]
    B = y[2 * n :].reshape(n, 2)
    bn = np.linalg.norm(B, axis=1)
    big = bn > 1.0
    B[big] /= bn[big, None]
    return y


def merit(ev: Evaluation, margin: float, w_s: float) -> float:
    return float(ev.r @ ev.r + w_s * np.sum(np.maximum(0.0, margin - ev.lam_min)))


def _qr_data(J: FloatArray, r: FloatArray, p: int) -> tuple[FloatArray, FloatArray]:
    if J.shape[0] < p:
        J = np.vstack([J, np.zeros((p - J.shape[0], p))])
        r = np.concatenate([r, np.zeros(p - len(r))])
    Q, R = np.linalg.qr(J, mode="reduced")
    return R, Q.T @ r


def _feasible(ctx: Context, x: FloatArray, max_field_change: float | None) -> bool:
    n = ctx.n
    B = x[2 * n :].reshape(n, 2)
    if np.any(np.linalg.norm(B, axis=1) > 1.0 + 1e-12):
        return False
    if max_field_change is not None and n > 1:
        lim = max_field_change / ctx.max_field
        if np.any(np.linalg.norm(np.diff(B, axis=0), axis=1) > lim * (1 + 1e-12)):
            return False
    return True


def polish(
    ctx: Context,
    residual: Residual,
    x: FloatArray,
    ev: Evaluation,
    free_mu: FloatArray,
    opts: SCPOptions,
    w_s: float,
    max_field_change: float | None,
    deadline: float,
    *,
    start: int,
    phase: str,
    max_steps: int = 12,
) -> tuple[FloatArray, Evaluation, float, int, list[IterationRecord]]:
    """Gauss-Newton on the circle, the end-game after the SCP loop.

    An interior-point solve resolves the subproblem to about 1e-9 of its data's scale, which
    stalls the SCP once ||r||^2 is far below that. Where no inequality is active, the
    constrained problem is locally the unconstrained least squares on the manifold
    |mu_s| = C, so the minimum-norm Gauss-Newton step in the tangent coordinates
    (the angles of the free moments, and the fields) converges quadratically to an exact
    design. Each step is kept only if it lowers the merit and keeps every constraint
    (|B| <= B_max, the field-change bound, the stability margin).
    """
    n = ctx.n
    phi = merit(ev, opts.stability_margin, w_s)
    recs: list[IterationRecord] = []
    steps = 0
    free_idx = np.flatnonzero(free_mu > 0)
    for steps in range(1, max_steps + 1):
        if phi <= opts.tol_merit or time.perf_counter() > deadline:
            steps -= 1
            break
        t_it = time.perf_counter()
        mu = x[: 2 * n].reshape(n, 2)
        # tangent directions perp(mu_s) of the free moments, then all field components
        T = np.zeros((4 * n, len(free_idx) + 2 * n))
        for c, s in enumerate(free_idx):
            T[2 * s : 2 * s + 2, c] = (-mu[s, 1], mu[s, 0])
        T[2 * n :, len(free_idx) :] = np.eye(2 * n)
        Jt = ev.J @ T
        dz, *_ = np.linalg.lstsq(Jt, -ev.r, rcond=None)
        predicted = float(ev.r @ ev.r - np.sum((ev.r + Jt @ dz) ** 2))
        accepted = False
        alpha = 1.0
        for _ in range(6):
            x_new = project(x + alpha * (T @ dz), n, free_mu)
            if _feasible(ctx, x_new, max_field_change):
                ev_new = residual(x_new)
                phi_new = merit(ev_new, opts.stability_margin, w_s)
                if phi_new < phi and np.all(
                    ev_new.lam_min >= min(opts.stability_margin, float(ev.lam_min.min()))
                ):
                    accepted = True
                    break
            alpha *= 0.25
        recs.append(
            IterationRecord(
                start=start,
                phase=phase,
                iteration=steps,
                merit=phi,
                predicted_decrease=predicted,
                actual_decrease=(phi - phi_new) if accepted else 0.0,
                trust_radius=alpha,
                accepted=accepted,
                subproblem_status="gauss_newton",
                time_s=time.perf_counter() - t_it,
            )
        )
        if not accepted:
            break
        x, ev, phi = x_new, ev_new, phi_new
    return x, ev, phi, steps, recs


def _record(
    start: int,
    phase: str,
    it: int,
    phi: float,
    radius: float,
    status: str,
    t0: float,
    predicted: float,
    actual: float,
    accepted: bool,
) -> IterationRecord:
    return IterationRecord(
        start=start,
        phase=phase,
        iteration=it,
        merit=phi,
        predicted_decrease=predicted,
        actual_decrease=actual,
        trust_radius=radius,
        accepted=accepted,
        subproblem_status=status,
        time_s=time.perf_counter() - t0,
    )


def run_scp(
    ctx: Context,
    residual: Residual,
    x0: FloatArray,
    free_mu: FloatArray,
    opts: SCPOptions,
    *,
    max_field_change: float | None,
    deadline: float,
    start: int = 0,
    phase: str = "",
    max_iterations: int | None = None,
) -> SCPOutcome:
    """Run the SCP loop from x0 (scaled). Never raises for non-convergence."""
    n = ctx.n
    key = SubproblemKey(
        n_segments=n,
        links_per_segment=ctx.tentacle.links_per_segment,
        stability_rank=opts.stability_rank,
        backend=opts.backend,
        has_field_change=max_field_change is not None,
    )
    sub = get_subproblem(key)
    delta = (max_field_change / ctx.max_field) if max_field_change is not None else 0.0
    x = project(x0, n, free_mu)
    ev = residual(x)
    phi = merit(ev, opts.stability_margin, sub.w_s)
    radius = opts.initial_radius
    history: list[IterationRecord] = []
    it_max = opts.max_iterations if max_iterations is None else max_iterations
    reason, converged, inaccurate, failed, timed_out = "iteration limit", False, False, False, False
    it = 0
    for it in range(1, it_max + 1):
        t_it = time.perf_counter()

        if phi <= opts.tol_merit:
            reason, converged = "merit below tolerance", True
            it -= 1
            break
        if time.perf_counter() > deadline:
            reason, timed_out = "time limit", True
            it -= 1
            break
        R, rt = _qr_data(ev.J, ev.r, sub.p)
        const = float(ev.r @ ev.r - rt @ rt)
        data = SubproblemData(
            R=R,
            rt=rt,
            mu=x[: 2 * n].reshape(n, 2),
            B=x[2 * n :].reshape(n, 2),
            free_mu=free_mu,
            M0=ev.M0,
            A=ev.A,
            radius=radius,
            margin=opts.stability_margin,
            field_change=delta,
            scale=max(phi, 1e-6),
        )
        try:
            sol = sub.solve(data)
        except SubproblemSolveError as exc:
            # a crash of the interior-point method on one subproblem is treated like an
            # unusable step: a smaller trust region gives it better-conditioned data
            sol = SubproblemSolution(
                status=f"solver_error: {exc}",
                d=np.zeros(sub.p),
                model_value=math.nan,
                zero_value=math.nan,
            )
        if sol.status not in ("optimal", "optimal_inaccurate"):
            radius *= 0.25
            history.append(
                _record(start, phase, it, phi, radius, sol.status, t_it, 0.0, 0.0, False)
            )
            if radius < opts.min_radius:
                reason, failed = f"subproblem {sol.status}", True
                break
            continue
        if sol.status == "optimal_inaccurate":
            inaccurate = True
        model_phi_d = sol.model_value + const
        model_phi_0 = sol.zero_value + const
        predicted = model_phi_0 - model_phi_d
        if predicted <= opts.tol_decrease * phi + 1e-26:
            history.append(
                _record(start, phase, it, phi, radius, sol.status, t_it, predicted, 0.0, False)
            )
            reason, converged = "stationary: predicted decrease below tolerance", True
            break
        x_new = project(x + sol.d, n, free_mu)
        ev_new = residual(x_new)
        phi_new = merit(ev_new, opts.stability_margin, sub.w_s)
        actual = phi - phi_new
        ratio = actual / predicted if predicted > 0 else -math.inf
        accepted = bool(ratio > opts.accept_ratio and math.isfinite(phi_new))
        step_inf = float(np.max(np.abs(sol.d)))
        if ratio < opts.shrink_ratio:
            radius = 0.25 * min(radius, max(step_inf, 1e-12))
        elif ratio > opts.expand_ratio and step_inf >= 0.99 * radius:
            radius = min(2.0 * radius, opts.max_radius)
        history.append(
            _record(start, phase, it, phi, radius, sol.status, t_it, predicted, actual, accepted)
        )
        if accepted:
            x, ev, phi = x_new, ev_new, phi_new
        if radius < opts.min_radius:
            reason, converged = "trust region collapsed", True
            break
    if not timed_out and not failed:
        x, ev, phi, n_pol, recs = polish(
            ctx,
            residual,
            x,
            ev,
            free_mu,
            opts,
            sub.w_s,
            max_field_change,
            deadline,
            start=start,
            phase=f"{phase}/polish",
        )
        history += recs
        it += n_pol
        if phi <= opts.tol_merit:
            converged, reason = True, reason + "; polished to an exact design"
    return SCPOutcome(
        x=x,
        evaluation=ev,
        merit=phi,
        converged=converged,
        reason=reason,
        iterations=it,
        history=history,
        inaccurate=inaccurate,
        failed=failed,
        timed_out=timed_out,
    )
