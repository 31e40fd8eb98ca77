"""Quasi-static follow-the-leader insertion: the equilibrium shapes actually reached (DESIGN.md §2).

At step k the tentacle is pushed out by one segment: the state starts from
``(0, ..., 0, q^(k-1))`` (L new straight links at the insertion point, the earlier joints
moved L positions distally) under the previous field ``B(k-1)`` (``B(0) = 0``: the field is
off before the first segment emerges), relaxes to the nearest energy minimum, and then the
field ramps linearly from ``B(k-1)`` to ``B(k)`` while the equilibrium is tracked by
predictor-corrector continuation. If the tracked branch ends (a fold: the Hessian becomes
singular and no nearby equilibrium exists), the chain *snaps through* to another minimum;
this is reported on the step's shape.

Energy minimisation is Newton's method on U(q) with a Hessian shifted to positive
definiteness where needed, an Armijo backtracking line search on U, and a step along a
negative-curvature direction when the iterate sits at a saddle. Tolerances are relative to
the reference joint stiffness k = E I / dl, so they mean the same for any material.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .model import Environment, FloatArray, StepModel, Tentacle, check_design_inputs
from .path import ObstacleLike, clearance
from .result import Shape


@dataclass(frozen=True, slots=True, kw_only=True)
class ForwardOptions:
    """Tolerances of the forward solver; the defaults suit every problem in this project.

    gradient_tol [-]: stop Newton when ||grad U||_inf <= gradient_tol * (k + the largest
        gravity and magnetic torques).
    max_newton: Newton iterations per equilibrium solve.
    max_predicted_step [rad]: largest joint-angle change a continuation step may predict.
    max_ramp_solves: corrector solves allowed for one field ramp (bounds the work).
    corrector_tol [rad]: a corrected point this far from the prediction is another branch.
    min_ramp_step [-]: below this share of the ramp a lost branch counts as a snap-through.
    stability_tol [-]: stable means lambda_min(H) > stability_tol * k.
    """

    gradient_tol: float = 1e-11
    max_newton: int = 60
    max_predicted_step: float = 0.15
    corrector_tol: float = 0.02
    min_ramp_step: float = 1.0 / 1024.0
    stability_tol: float = 1e-9
    max_ramp_solves: int = 2000


DEFAULT_OPTIONS = ForwardOptions()


@dataclass(slots=True)
class Equilibrium:
    q: FloatArray
    converged: bool
    min_eigenvalue: float
    gradient_norm: float
    hessian: FloatArray


def torque_scale(sm: StepModel, mu: FloatArray, B: FloatArray) -> float:
    """Magnitude [N m] of the largest torques in the balance: spring, gravity, magnetic."""
    grav = float(np.sum(sm.mass)) * float(np.linalg.norm(sm.g)) * sm.h * sm.n_links
    mag = float(np.sum(sm.fraction * np.linalg.norm(mu[sm.segment], axis=1))) * float(
        np.linalg.norm(B)
    )
    return sm.tentacle.reference_stiffness + grav + mag


def _min_eig(H: FloatArray) -> float:
    return float(np.linalg.eigvalsh(H)[0])


def minimize_energy(
    sm: StepModel,
    q0: FloatArray,
    mu: FloatArray,
    B: FloatArray,
    opts: ForwardOptions = DEFAULT_OPTIONS,
) -> Equilibrium:
    """Local minimum of U reached by descent from q0 (modified Newton + Armijo line search)."""
    k_ref = sm.tentacle.reference_stiffness
    # the attainable accuracy of a torque balance is set by its largest terms, which for a
    # soft tentacle under strong loads can dwarf the spring k
    tol = opts.gradient_tol * torque_scale(sm, mu, B)
    q = np.array(q0, dtype=float)
    U = sm.energy(q, mu, B)
    g, H = sm.gradient_and_hessian(q, mu, B)
    converged = False
    for _ in range(opts.max_newton):
        gn = float(np.max(np.abs(g)))
        if not (np.isfinite(gn) and np.all(np.isfinite(H))):
            break  # overflow: reported as not converged, never as an exception
        w, V = np.linalg.eigh(H)
        if gn <= tol and w[0] > opts.stability_tol * k_ref:
            converged = True
            break
        if w[0] > 1e-8 * k_ref:
            p = -V @ ((V.T @ g) / w)
        else:
            # shift the spectrum to positive definiteness; at a saddle (tiny gradient) follow
            # the negative-curvature direction, downhill, as a perturbed real tentacle would
            shift = -w[0] + max(1e-3 * k_ref, 1e-9 * float(np.max(np.abs(w))))
            p = -V @ ((V.T @ g) / (w + shift))
            if gn <= 1e3 * tol:
                v = V[:, 0]
                p = p + (0.1 if float(g @ v) <= 0 else -0.1) * v
        # cap the step: a Newton step of more than half a radian is not trusted as one
        pn = float(np.max(np.abs(p)))
        if not np.isfinite(pn):
            break
        if pn > 0.5:
            p *= 0.5 / pn
        if w[0] > 1e-8 * k_ref and pn < 1e-4:
            # inside Newton's quadratic region energy differences drown in round-off: take
            # the full step (the gradient, not U, is then the honest convergence measure)
            q = q + p
            U = sm.energy(q, mu, B)
            g, H = sm.gradient_and_hessian(q, mu, B)
            continue
        slope = float(g @ p)
        alpha = 1.0
        accepted = False
        for _ls in range(40):
            q_try = q + alpha * p
            U_try = sm.energy(q_try, mu, B)
            if U_try <= U + 1e-4 * alpha * min(slope, 0.0) or (
                gn <= 1e2 * tol and U_try <= U + 1e-14 * abs(U) + 1e-300
            ):
                accepted = True
                break
            alpha *= 0.5
        if not accepted:
            # no decrease possible at double precision: we sit at the minimum's floor
            break
        q, U = q_try, U_try
        g, H = sm.gradient_and_hessian(q, mu, B)
    else:
        gn = float(np.max(np.abs(g)))
        converged = gn <= tol and _min_eig(H) > opts.stability_tol * k_ref
    gn = float(np.max(np.abs(g)))
    lam = _min_eig(H) if np.all(np.isfinite(H)) else -math.inf
    if not converged:
        converged = gn <= 1e3 * tol and lam > opts.stability_tol * k_ref
    return Equilibrium(q=q, converged=converged, min_eigenvalue=lam, gradient_norm=gn, hessian=H)


def ramp_field(
    sm: StepModel,
    eq: Equilibrium,
    mu: FloatArray,
    B_from: FloatArray,
    B_to: FloatArray,
    opts: ForwardOptions = DEFAULT_OPTIONS,
) -> tuple[Equilibrium, bool]:
    """Track the equilibrium while B moves linearly from B_from to B_to.

    Predictor: the tangent dq/ds = -H^{-1} d(grad U)/dB (B_to - B_from); corrector: energy
    descent from the prediction. A corrected point further than corrector_tol from the
    prediction, or unstable, is rejected and the ramp step halved; when the step falls below
    min_ramp_step the branch is lost: the chain snaps through to the minimum descent finds.

    Returns (equilibrium at B_to, snapped).
    """
    dB = np.asarray(B_to, float) - np.asarray(B_from, float)
    if not np.any(dB):
        return eq, False
    k_ref = sm.tentacle.reference_stiffness
    s, ds = 0.0, 1.0
    snapped = False
    dq_dB = None
    # bounded work: a ramp that needs more corrector solves than this is snapping through
    # again and again (or the problem is numerically hopeless); it ends where it is
    for _guard in range(opts.max_ramp_solves):
        if s >= 1.0:
            break
        ds = min(ds, 1.0 - s)
        _, dr_dB, _, _ = sm.design_jacobians(eq.q, mu, B_from + s * dB)
        dq_dB = None
        if eq.min_eigenvalue > 0:
            try:
                dq_dB = -np.linalg.solve(eq.hessian, dr_dB @ dB)
            except np.linalg.LinAlgError:
                dq_dB = None  # no predictor: the corrector starts from the last point
        if dq_dB is not None:
            tn = float(np.max(np.abs(dq_dB)))
            if tn * ds > opts.max_predicted_step:
                ds = max(opts.max_predicted_step / tn, opts.min_ramp_step)
                ds = min(ds, 1.0 - s)
        q_pred = eq.q + (dq_dB * ds if dq_dB is not None else 0.0)
        B_new = B_from + (s + ds) * dB
        trial = minimize_energy(sm, q_pred, mu, B_new, opts)
        same_branch = (
            trial.converged
            and trial.min_eigenvalue > opts.stability_tol * k_ref
            and float(np.max(np.abs(trial.q - q_pred))) <= opts.corrector_tol
        )
        if same_branch:
            eq, s = trial, s + ds
            ds = min(2.0 * ds, 1.0)
            continue
        if ds > opts.min_ramp_step * 1.0001:
            ds *= 0.5
            continue
        # the branch ended within the smallest ramp step: the chain jumps
        snapped = True
        eq = minimize_energy(sm, eq.q, mu, B_new, opts)
        s += ds
        ds = 1.0
    return eq, snapped


def simulate(
    tentacle: Tentacle,
    environment: Environment,
    magnetization: FloatArray,
    fields: FloatArray,
    obstacles: tuple[ObstacleLike, ...] | list[ObstacleLike] = (),
    opts: ForwardOptions = DEFAULT_OPTIONS,
    *,
    min_clearance: float = 0.0,
) -> tuple[Shape, ...]:
    """Predicted equilibrium shapes along the insertion, one per step k = 1..n.

    magnetization (n, 2) [A m^2], body frame, row 0 = segment 1 (tip); fields (n, 2) [T],
    row k-1 applied at step k (world frame). A link closer than ``min_clearance`` [m] to an
    obstacle is a contact. Raises ProblemError on wrong shapes or non-finite values.
    """
    n = tentacle.n_segments
    mu, Bs = check_design_inputs(tentacle, magnetization, fields)
    L = tentacle.links_per_segment
    k_ref = tentacle.reference_stiffness
    shapes: list[Shape] = []
    q_prev = np.zeros(0)
    B_prev = np.zeros(2)
    for step in range(1, n + 1):
        sm = StepModel(tentacle, environment, step)
        q0 = np.concatenate([np.zeros(L), q_prev])
        eq = minimize_energy(sm, q0, mu, B_prev, opts)
        eq, snapped = ramp_field(sm, eq, mu, B_prev, Bs[step - 1], opts)
        kin = sm.kin(eq.q)
        min_c, contacts = clearance(kin.p, tentacle.radius, tuple(obstacles), min_clearance)
        shapes.append(
            Shape(
                step=step,
                joint_angles=eq.q,
                points=kin.p,
                stable=bool(eq.min_eigenvalue > opts.stability_tol * k_ref),
                min_hessian_eigenvalue=eq.min_eigenvalue,
                snap_through=snapped,
                min_clearance=min_c,
                contacts=contacts,
                residual_norm=float(np.linalg.norm(sm.gradient(eq.q, mu, Bs[step - 1]))),
            )
        )
        q_prev, B_prev = eq.q, Bs[step - 1]
    return tuple(shapes)


def step_equilibrium_sensitivity(
    sm: StepModel, q: FloatArray, mu: FloatArray, B: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Implicit derivatives of an equilibrium q*(mu, B) at a stable point.

    From grad U(q*, mu, B) = 0:  dq*/dx = -H^{-1} d(grad U)/dx. Returns (H, dq_dmu (N, n, 2),
    dq_dB (N, 2)).
    """
    H = sm.hessian(q, mu, B)
    dr_dmu, dr_dB, _, _ = sm.design_jacobians(q, mu, B)
    N, n = dr_dmu.shape[0], dr_dmu.shape[1]
    rhs = np.concatenate([dr_dmu.reshape(N, 2 * n), dr_dB], axis=1)
    sol = -np.linalg.solve(H, rhs)
    return H, sol[:, : 2 * n].reshape(N, n, 2), sol[:, 2 * n :]
