"""Design over coil currents: the torque residual at the desired shapes, bilinear in (mu, I).

A source whose field is linear in its command (coils, ``B(p) = A(p) I``; the uniform field,
``A = identity``) keeps the paper's structure: at a fixed desired shape every link centre
``c_j`` is fixed, so the field ``B(c_j) = A(c_j) I_k`` and its gradient ``G(c_j) =
dA(c_j) I_k`` are linear in step k's currents, and every joint torque is

    tau_k = c_k + sum_{s, a, c} M_k[:, s, a, c] mu_sa I_kc

(c_k: springs and gravity at the desired shape; M_k from the per-ampere fields, torque and
gradient force through the levers, solvers/fieldload.py). With mu fixed, step k's currents
enter only step k, linearly: the current design is one convex problem per step (current
bounds as a box, the power limit and ``|A(c_j) I_k| <= max_field_t`` at every link centre as
second-order cones). With the currents fixed the residual is linear in mu (``|mu_s| <= C``
a cone). The coil design itself is the reached-shape SCP over (mu, I) of
solvers/command_scp.py, which starts from `fit_fields` and takes its linearisation from
`planar_load_tensor`; `design_with_source` is the service's entry.

Rows and units as solvers/residuals.TorqueResidual: joint torques / k_ref [-], steps stacked,
position-indexed; 3-D rows are the three joint-local components of every joint torque.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cvxpy as cp
import numpy as np

from .chain import Chain, congruence_T
from .errors import ProblemError
from .fieldload import PlanarFieldLoad, SpatialFieldLoad, _lever_weights
from .model import Environment, FloatArray, Tentacle, perp, suffix_sum
from .path import DesiredPath
from .sources import BoxLimit, Coils, ConeLimit, Source, Uniform
from .spatial import SpatialChain, SpatialEnvironment, hat

if TYPE_CHECKING:
    from .problem import DesignOptions, DesignProblem
    from .result import Assessment, DesignResult, Metrics, Shape

__all__ = [
    "CoilDesign",
    "CurrentTorqueModel",
    "check_source_design",
    "design_currents",
    "design_for_source",
    "design_with_source",
    "fit_fields",
    "refuse_rod_refinement",
]


def _per_command(source: Coils | Uniform, points3: FloatArray) -> tuple[FloatArray, FloatArray]:
    """A (N, 3, C) [T per unit] and dA/dx (N, 3, 3, C) at the points."""
    if isinstance(source, Coils):
        A, GA, _ = source.per_ampere(points3, curvature=False)
        return A, GA
    if isinstance(source, Uniform):
        N = len(points3)
        return np.tile(np.eye(3), (N, 1, 1)), np.zeros((N, 3, 3, 3))
    raise ProblemError(
        "design over commands takes a source linear in its command (Coils or Uniform)",
        ("source",),
    )


def planar_load_tensor(
    chain: Chain, theta: FloatArray, source: Coils | Uniform, n: int
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """At the planar chain's shape theta (absolute link angles): c (N,) [N m] the joint
    torques of springs and gravity (chain.torques), M (N, n, 2, C) [N m per (A m^2 A)] the
    field load's energy gradient in theta per unit (mu_sa, I_c) (torque and gradient force
    through the levers; exact: bilinear; its suffix sums are the joint torques), and
    A (N, 3, C) [T/A] the per-ampere field at every link centre."""
    N = chain.n_links
    zero = np.zeros((n, 2))
    c = chain.torques(theta, zero, np.zeros(2))
    d, p = chain.kinematics(theta)
    centres = p[:-1] + 0.5 * chain.h[:, None] * d
    A, GA = _per_command(source, np.column_stack([centres, np.zeros(N)]))
    A2, G2 = A[:, :2], GA[:, :2, :2]  # the in-plane parts (DESIGN §9)
    W = _lever_weights(chain.h, np.arange(N))  # (N links j, N levers l)
    dp = perp(d)
    C = A.shape[-1]
    # K[j, l, a, c]: d g_l / d m_j,a per unit command c (m_j world moment of link j)
    K = -W[:, :, None, None] * np.einsum("jabc,lb->jlac", G2, dp)
    K[np.arange(N), np.arange(N)] += perp(np.moveaxis(A2, 1, 2)).transpose(0, 2, 1)
    # m_j = R(theta_j) f_j mu_s(j): d g / d mu_s = sum_j f_j K_j R(theta_j)
    ct, st = np.cos(theta), np.sin(theta)
    Rm = np.stack([np.stack([ct, -st], -1), np.stack([st, ct], -1)], -2)  # (N, 2, 2)
    Kb = np.einsum("jlac,jab->jlbc", K, Rm) * chain.fraction[:, None, None, None]
    M = np.zeros((N, n, 2, C))
    for j in range(N):
        M[:, chain.segment[j]] += Kb[j]
    return c, M, A


class CurrentTorqueModel:
    """The joint torques at the desired shapes of every step as ``c_k + M_k[mu, I_k]``.

    tentacle, environment (planar Environment or SpatialEnvironment), desired (its
    ``at_step(k, L)`` gives step k's desired joint angles q (N,) or rotations phi (N, 3)),
    source (Coils or Uniform). Attributes per step k (0-based lists): ``c[k]`` (m_k,) [N m],
    ``M[k]`` (m_k, n, dim, C) [N m per (A m^2 A)], ``A_links[k]`` (N_k, 3, C) [T/A] the
    per-ampere field at every link centre of the desired shape (for the field limit).
    ``stability=False`` leaves out the margins' data (H0, Hb: the costly part), for uses
    that judge stability on the reached shapes instead.
    """

    def __init__(
        self,
        tentacle: Tentacle,
        environment: Environment | SpatialEnvironment,
        desired: DesiredPath,
        source: Coils | Uniform,
        *,
        stability: bool = True,
    ) -> None:
        self.tentacle, self.environment, self.source = tentacle, environment, source
        self.dim = 3 if isinstance(environment, SpatialEnvironment) else 2
        self.n = tentacle.n_segments
        self.k_ref = tentacle.reference_stiffness
        L = tentacle.links_per_segment
        self.c: list[FloatArray] = []
        self.M: list[FloatArray] = []
        self.A_links: list[FloatArray] = []
        self.H0: list[FloatArray] = []
        self.Hb: list[FloatArray] = []
        for k in range(1, self.n + 1):
            if self.dim == 2:
                chain = Chain.at_step(tentacle, environment, k)  # type: ignore[arg-type]
                theta = np.cumsum(desired.at_step(k, L))
                c, M, A = self._planar(chain, theta)
                if stability:
                    H0, Hb = self._planar_hessians(chain, theta, M.shape[-1])
            else:
                chain3 = SpatialChain.at_step(tentacle, environment, k)  # type: ignore[arg-type]
                R = chain3.orientations(desired.at_step(k, L))
                c, M, A = self._spatial(chain3, R)
                if stability:
                    H0, Hb = self._spatial_hessians(chain3, R, M.shape[-1])
            self.c.append(c)
            self.M.append(M)
            self.A_links.append(A)
            if stability:
                self.H0.append(H0)
                self.Hb.append(Hb)
        self.n_commands = self.M[0].shape[-1]
        self.bounds = np.concatenate([[0], np.cumsum([len(c) for c in self.c])])

    # ------------------------------------------------------------------ extraction
    def _planar(self, chain: Chain, theta: FloatArray) -> tuple[FloatArray, ...]:
        c, M, A = planar_load_tensor(chain, theta, self.source, self.n)
        return c, suffix_sum(M), A  # dU/dq = suffix sums of dU/dtheta

    def _spatial(self, chain: SpatialChain, R: FloatArray) -> tuple[FloatArray, ...]:
        n, N = self.n, chain.n_links
        zero = np.zeros((n, 3))
        c = chain.torques(R, zero, np.zeros(3)).ravel()
        centres = chain.centres(R)
        A, GA = _per_command(self.source, centres)
        W = _lever_weights(chain.h, np.arange(N))
        e = chain.e_ins
        C = A.shape[-1]
        # K[j, l, :, :, c]: d g_l / d b_j per unit command c (b_j body moment of link j):
        # own torque hat(R_j^T B_j), and -W_jl [e]x R_l^T G_j^T R_j from the force
        beta = np.einsum("jai,jac->jic", R, A)  # R_j^T A_j  (N, 3, C)
        K = np.zeros((N, N, 3, 3, C))
        Gt = np.einsum("jiac,jib->jabc", GA, R)  # G_j^T R_j : (N, 3, 3, C)
        RtG = np.einsum("lia,jibc->jlabc", R, Gt)  # R_l^T G_j^T R_j
        K -= W[:, :, None, None, None] * np.einsum("ai,jlibc->jlabc", hat(e), RtG)
        for c_ in range(C):
            K[np.arange(N), np.arange(N), :, :, c_] += hat(beta[:, :, c_])
        K *= chain.fraction[:, None, None, None, None]
        g = np.zeros((N, 3, n, 3, C))  # d g_l / d mu_s
        for j in range(N):
            g[:, :, chain.segment[j]] += K[j]
        # joint torques tau_i = g_i + Q_{i+1} tau_{i+1}
        Q = chain.relative(R)
        tau = g.copy()
        for i in range(N - 2, -1, -1):
            tau[i] += np.einsum("ab,bsdc->asdc", Q[i + 1], tau[i + 1])
        return c, tau.reshape(3 * N, n, 3, C), A

    # ------------------------------------------------------------------ stability
    def _unit_commands(self, C: int) -> list[FloatArray]:
        return [np.eye(C)[c] if isinstance(self.source, Coils) else np.eye(3)[c] for c in range(C)]

    def _planar_hessians(
        self, chain: Chain, theta: FloatArray, C: int
    ) -> tuple[FloatArray, FloatArray]:
        """The joint-space Hessian at the desired shape, scaled by K^-1/2 on both sides (so
        that ``H >= margin I`` is the margin of chain.Chain.stability): the springs and
        gravity H0 (N, N) and the field's part per unit (mu_sa, I_c), Hb (N, N, n, 2, C),
        from the field load (torque, force, curvature of the field; exact: bilinear)."""
        n, N = self.n, chain.n_links
        zero = np.zeros((n, 2))
        _, _, H = chain.evaluate(theta, *chain.loads(zero, np.zeros(2)))
        r = 1.0 / np.sqrt(chain.stiffness)
        scale = r[:, None] * r[None, :]
        H0 = congruence_T(H.full()) * scale
        d, p = chain.kinematics(theta)
        Hb = np.zeros((N, N, n, 2, C))
        for s_ in range(n):
            for a in range(2):
                mu = np.zeros((n, 2))
                mu[s_, a] = 1.0
                for c, unit in enumerate(self._unit_commands(C)):
                    load = PlanarFieldLoad(chain, mu, self.source, unit)
                    Hf = load.evaluate(theta, d, p, hessian=True)[2]
                    Hb[:, :, s_, a, c] = congruence_T(Hf) * scale  # type: ignore[arg-type]
        return H0, Hb

    def _spatial_hessians(
        self, chain: SpatialChain, R: FloatArray, C: int
    ) -> tuple[FloatArray, FloatArray]:
        """As _planar_hessians in 3-D: T^T H T scaled by blockdiag(K^-1/2) (3N, 3N)."""
        n, N = self.n, chain.n_links
        T = chain.transport(R)
        w, U = np.linalg.eigh(chain.K)
        Kih = np.einsum("jab,jb,jcb->jac", U, 1.0 / np.sqrt(w), U)
        S = np.zeros((N, 3, N, 3))
        S[np.arange(N), :, np.arange(N), :] = Kih
        S = S.reshape(3 * N, 3 * N) @ np.eye(3 * N)
        ST = T @ S
        H = chain.evaluate(R, np.zeros((n, 3)), np.zeros(3))[2].full()
        H0 = ST.T @ H @ ST
        Hb = np.zeros((3 * N, 3 * N, n, 3, C))
        for s_ in range(n):
            for a in range(3):
                mu = np.zeros((n, 3))
                mu[s_, a] = 1.0
                for c, unit in enumerate(self._unit_commands(C)):
                    Hf = SpatialFieldLoad(chain, mu, self.source, unit).evaluate(R)[2]
                    Hb[:, :, s_, a, c] = ST.T @ Hf @ ST
        return H0, Hb

    def margin(self, k: int, mu: FloatArray, current: FloatArray) -> float:
        """Step k's stability margin at its desired shape (chain.Chain.stability's)."""
        H = self.H0[k - 1] + np.einsum("ijsac,sa,c->ij", self.Hb[k - 1], mu, current)
        return float(np.linalg.eigvalsh(0.5 * (H + H.T))[0])

    # ------------------------------------------------------------------ evaluation
    def torques(self, k: int, mu: FloatArray, current: FloatArray) -> FloatArray:
        """Step k's (1-based) joint torques [N m] at its desired shape."""
        return self.c[k - 1] + np.einsum("isac,sa,c->i", self.M[k - 1], mu, current)

    def residual(self, mu: FloatArray, currents: FloatArray) -> FloatArray:
        """All steps' torques / k_ref [-], stacked (currents (n, C))."""
        return (
            np.concatenate([self.torques(k, mu, currents[k - 1]) for k in range(1, self.n + 1)])
            / self.k_ref
        )

    def current_jacobian(self, k: int, mu: FloatArray) -> FloatArray:
        """d torques_k / d I_k (m_k, C) [N m/A] (exact: linear)."""
        return np.einsum("isac,sa->ic", self.M[k - 1], mu)

    def moment_jacobian(self, k: int, current: FloatArray) -> FloatArray:
        """d torques_k / d mu (m_k, n * dim) [N m per A m^2] (exact: linear)."""
        J = np.einsum("isac,c->isa", self.M[k - 1], current)
        return J.reshape(len(J), -1)

    def link_fields(self, k: int, current: FloatArray) -> FloatArray:
        """B (N_k, dim) [T] at the desired shape's link centres (in-plane in 2-D)."""
        return (self.A_links[k - 1] @ current)[:, : self.dim]


def _limit_constraints(source: Coils | Uniform, x: cp.Variable) -> list[cp.Constraint]:
    out: list[cp.Constraint] = []
    for lim in source.limits(np.zeros(source.tangent_size)):
        if isinstance(lim, BoxLimit):
            out += [x[lim.indices] >= lim.lower, x[lim.indices] <= lim.upper]
        elif isinstance(lim, ConeLimit):
            out.append(cp.norm(lim.A @ x + lim.b, 2) <= lim.bound)
    return out


def _least_squares_currents(
    source: Coils | Uniform,
    C: int,
    terms: list[tuple[float, FloatArray, FloatArray]],
    cones: list[tuple[FloatArray, float]],
) -> FloatArray | None:
    """The minimiser x (C,) of ``sum_i w_i ||D_i x - d_i||^2`` (terms (w_i, D_i (m_i, C),
    d_i (m_i,))) under the source's limits (`_limit_constraints`) and ``||G_j x|| <= t_j``
    (cones (G_j (3, C), t_j)), posed to Clarabel directly; None where Clarabel finds none.

    The very program cvxpy hands Clarabel for that problem written as `fit_fields` and
    `command_scp.torque_phase_currents` wrote it (variables: one residual vector per term,
    then x, then one epigraph variable per norm; rows: the residuals' definitions, the
    boxes' lower then upper rows, the epigraph bounds, the cones), entry for entry and bit
    for bit, so Clarabel's iterates and the designs are those of the cvxpy form; what is
    saved is cvxpy's canonicalisation, rebuilt per step since the rows change (the reason of
    `_conic`). tests/unit/test_commands_direct.py compares the two programs' data."""
    import clarabel
    import scipy.sparse as sp

    limits = source.limits(np.zeros(source.tangent_size))
    norms = [(lim.A, lim.b, float(lim.bound)) for lim in limits if isinstance(lim, ConeLimit)]
    norms += [(np.asarray(G, dtype=np.float64), np.zeros(len(G)), float(t)) for G, t in cones]
    m = [len(d) for _, _, d in terms]
    n_aux = sum(m)
    x0 = n_aux
    t0 = x0 + C
    nv = t0 + len(norms)
    eq_A = np.zeros((n_aux, nv))
    eq_b = np.zeros(n_aux)
    P = np.zeros(nv)
    r = 0
    for (w, D, d), mi in zip(terms, m, strict=True):
        eq_A[r : r + mi, r : r + mi] = -np.eye(mi)
        eq_A[r : r + mi, x0:t0] = D
        eq_b[r : r + mi] = d
        P[r : r + mi] = 2.0 * w
        r += mi
    # the inequality rows in cvxpy's order: each limit's own (a box: its lower then its
    # upper rows; a norm: its epigraph bound t <= bound), then the cones' bounds
    leq_A, leq_b = [], []
    j = 0
    for lim in limits:
        if isinstance(lim, BoxLimit):
            for side, bound in ((-1.0, -np.asarray(lim.lower, dtype=np.float64)),
                                (1.0, np.asarray(lim.upper, dtype=np.float64))):
                rows = np.zeros((len(lim.indices), nv))
                rows[np.arange(len(lim.indices)), x0 + np.asarray(lim.indices)] = side
                leq_A.append(rows)
                leq_b.append(np.broadcast_to(bound, (len(lim.indices),)))
        elif isinstance(lim, ConeLimit):
            leq_A.append(np.eye(1, nv, t0 + j))
            leq_b.append(np.array([float(lim.bound)]))
            j += 1
    for i in range(j, len(norms)):
        leq_A.append(np.eye(1, nv, t0 + i))
        leq_b.append(np.array([norms[i][2]]))
    soc_A, soc_b, soc_k = [], [], []
    for j, (G, g, _) in enumerate(norms):
        rows = np.zeros((1 + len(G), nv))
        rows[0, t0 + j] = -1.0
        rows[1:, x0:t0] = -G
        soc_A.append(rows)
        soc_b.append(np.concatenate([[0.0], g]))
        soc_k.append(1 + len(G))
    A = sp.csc_matrix(np.vstack([eq_A, *leq_A, *soc_A]))
    b = np.concatenate([eq_b, *leq_b, *soc_b])
    n_leq = sum(len(v) for v in leq_b)
    cone_list = [clarabel.ZeroConeT(n_aux), clarabel.NonnegativeConeT(n_leq)]
    cone_list += [clarabel.SecondOrderConeT(k) for k in soc_k]
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    if _CAPTURE is not None:
        _CAPTURE.append((sp.triu(sp.diags(P)).tocsc(), A, b, soc_k, n_aux, n_leq))
    try:
        sol = clarabel.DefaultSolver(sp.triu(sp.diags(P)).tocsc(), np.zeros(nv), A, b, cone_list,
                                     settings).solve()
    except Exception:  # a breakdown of the solver: no currents
        return None
    # cvxpy's statuses with a solution (OPTIMAL, OPTIMAL_INACCURATE, USER_LIMIT)
    if str(sol.status) not in ("Solved", "AlmostSolved", "MaxIterations", "MaxTime"):
        return None
    return np.array(sol.x[x0:t0], dtype=np.float64)


_CAPTURE: list | None = None  # tests: the Clarabel data of each direct solve, when a list


def _psd(M: cp.Expression) -> cp.Expression:
    return 0.5 * (M + M.T)


STABILITY_WEIGHT = 1e3  # [-] the penalty on the margin's shortfall (a soft LMI: always feasible)


def design_currents(
    model: CurrentTorqueModel,
    mu: FloatArray,
    *,
    max_field_t: float,
    regularization: float = 1e-6,
    stability_margin: float = 0.05,
    smoothing: float = 0.0,
) -> FloatArray:
    """Per step, the commands minimising the step's torque residual at fixed mu (convex).

    Constraints: the source's own limits (current box, power cone) and ``|B(c_j)| <=
    max_field_t`` at every link centre of the desired shape (the full 3-D field, also in the
    plane: the limit is on what the coils make). ``regularization`` [-] weighs
    ``||I / I_scale||^2`` against the residual (picks one of the many exact solutions where
    the coils have more freedom than the step has torques). The desired shape's stability
    margin (the smallest eigenvalue of K^-1/2 H_q K^-1/2, affine in the currents at fixed mu)
    should reach ``stability_margin``: an LMI with a penalised shortfall. ``smoothing`` [-]
    weighs ``||(I_k - I_{k-1}) / I_scale||^2`` (steps designed in turn, I_0 = 0): the ramp
    between two steps' currents then stays short, where a large jump can leave the tracked
    equilibrium even between two stable shapes. Returns (n, C)."""
    src = model.source
    C = model.n_commands
    # the command's natural unit: the current limit, or the field limit for a uniform field
    scale = (getattr(src, "max_current_a", None) if isinstance(src, Coils) else None) or (
        max_field_t if isinstance(src, Uniform) else 1.0
    )
    out = np.zeros((model.n, C))
    previous = np.zeros(C)
    for k in range(1, model.n + 1):
        x = cp.Variable(C)
        J = model.current_jacobian(k, mu) / model.k_ref
        r = model.c[k - 1] / model.k_ref + J @ x
        A = model.A_links[k - 1]
        cons = _limit_constraints(src, x)
        cons += [cp.norm(A[j] @ x, 2) <= max_field_t for j in range(len(A))]
        Hc = np.einsum("ijsac,sa->cij", model.Hb[k - 1], mu)
        H = model.H0[k - 1] + sum(x[c] * Hc[c] for c in range(C))
        short = cp.Variable(nonneg=True)
        m_size = len(model.H0[k - 1])
        cons.append(_psd(H) - (stability_margin - short) * np.eye(m_size) >> 0)
        prob = cp.Problem(
            cp.Minimize(
                cp.sum_squares(r)
                + regularization * cp.sum_squares(x / scale)
                + STABILITY_WEIGHT * short
                + smoothing * cp.sum_squares((x - previous) / scale)
            ),
            cons,
        )
        prob.solve(solver=cp.CLARABEL)
        if x.value is None:
            raise ProblemError(f"no currents found for step {k}: {prob.status}", ("commands",))
        out[k - 1] = x.value
        previous = out[k - 1]
    return out


def fit_fields(model: CurrentTorqueModel, fields: FloatArray, *, max_field_t: float) -> FloatArray:
    """Per step, the commands whose field at the desired shape's link centres is closest
    (least squares over the links) to the uniform field ``fields[k]`` (n, dim) [T], within
    the source's limits and the field limit at every link: a uniform design realised by the
    coils. Returns (n, C)."""
    src, C, dim = model.source, model.n_commands, model.dim
    out = np.zeros((model.n, C))
    for k in range(1, model.n + 1):
        A = model.A_links[k - 1]
        target = np.asarray(fields[k - 1], dtype=np.float64)[:dim]
        # sum_j ||(A_j x - target) / max_field_t||^2, scaled as cvxpy scales it (by the
        # reciprocal): `_least_squares_currents` poses cvxpy's very program
        inv = 1.0 / max_field_t
        D = np.vstack([A[j][:dim] for j in range(len(A))]) * inv
        d = np.concatenate([target] * len(A)) * inv
        cones = [(A[j], max_field_t) for j in range(len(A))]
        x = _least_squares_currents(src, C, [(1.0, D, d)], cones)
        if x is None:
            raise ProblemError(f"no currents fit step {k}'s field", ("commands",))
        out[k - 1] = x
    return out


@dataclass(frozen=True, slots=True, kw_only=True)
class CoilDesign:
    """A design over commands judged by the shapes it reaches.

    magnetization (n, dim) [A m^2]; commands (n, C); fields (n, dim) [T] the field at the
    tip link's centre per step (DESIGN §9); shapes: the forward insertion in the source's
    field (with field_at_links); metrics, assessment as for a uniform design (the field
    limit at every link centre); candidates: (label, shape_rms [m], admissible) of every
    candidate tried; selected: the winner's label; solve_time_s [s]. timed_out: work the
    design meant to do (starts, SCP iterations) was left out at its deadline; ``cut`` then
    says what, in words ("" otherwise)."""

    magnetization: FloatArray
    commands: FloatArray
    fields: FloatArray
    shapes: tuple[Shape, ...]
    metrics: Metrics
    assessment: Assessment
    candidates: tuple[tuple[str, float, bool], ...]
    selected: str
    residual_norm: float
    solve_time_s: float
    timed_out: bool = False
    cut: str = ""


def design_with_source(
    problem: DesignProblem,
    options: DesignOptions | None = None,
    source: Coils | Uniform | None = None,
    *,
    refine: int | None = None,
    progress: Callable[[float], None] | None = None,
) -> tuple[DesignResult, FloatArray | None]:
    """A design request with a coil system: the uniform design (solvers.design.design of the
    same problem without its source), then `command_scp.design_coils_scp` started from it
    (its magnetisation; its fields realised by the coils, and torque-phase currents), whose
    reached-shape SCP over (mu, I) runs at most ``refine`` iterations (None: its default).

    ``source`` defaults to the problem's own. Returns (DesignResult, commands (n, C)) where
    the result carries the coil design's magnetization, ``commands`` (the currents per step
    [A]), ``fields`` (the field at the tip link's centre per step, DESIGN §9), shapes (with
    ``field_at_links``), metrics, assessment, ``selected`` and warnings (of those shapes,
    and one saying how it was designed); history, candidates and the baseline are the
    uniform design's (the baseline: the tip-driven catheter in a uniform field). The
    uniform design gets half of ``options.time_limit_s``; the coil design stops at the
    whole limit, counted from this call's start. The status is the uniform design's, except
    time_limit (its message saying what was cut) when the uniform design or the coil
    design was cut by its time limit or the whole took longer than the limit. A None or
    Uniform source returns design()'s result unchanged and None. Raises ProblemError for
    what is not designed yet (magnet poses, refine_on_rod with a source)."""
    from dataclasses import replace as _replace

    from .command_scp import design_coils_scp, other_designs_of, relaxation_start_of
    from .design import design
    from .problem import DesignOptions

    t0 = time.perf_counter()
    p = problem
    src: Source | None = source if source is not None else p.source
    options = options if options is not None else DesignOptions()
    deadline = t0 + options.time_limit_s
    inner = _replace(p, source=None, max_pose_change=None)
    if src is None or isinstance(src, Uniform):
        return design(inner, options, progress=progress), None
    check_source_design(options, src)
    assert isinstance(src, Coils)

    result = uniform_first(inner, options, progress)
    coil = design_coils_scp(
        p.tentacle,
        p.environment,
        p.desired,
        src,
        max_field_t=p.max_field,
        obstacles=tuple(p.obstacles),
        min_clearance=p.min_clearance,
        uniform_design=(result.magnetization, result.fields),
        # "fixed" and "axial": the uniform design's magnetisation, kept (only currents)
        fixed_magnetization=p.magnetization_mode != "optimize",
        deadline=deadline,
        uniform_rms=float(result.metrics.shape_rms),
        other_designs=other_designs_of(result),
        # a function: the relaxation (O(n^6)) runs only where the coil design reaches it
        relaxation_start=relaxation_start_of(inner, options),
        **({} if refine is None else {"max_iterations": refine}),
    )
    out = source_design_result(
        p, options, result, coil, t0=t0, actuator="the coil system", how="", what="coil",
        progress=progress,
    )
    return out, coil.commands


def uniform_first(inner, options, progress=None):
    """The uniform design a command design starts from: ``inner`` (the problem without its
    source) designed in half of ``options.time_limit_s``, reporting the first half of the
    whole design's progress."""
    from dataclasses import replace as _replace

    from .design import design

    def share(x: float) -> None:
        if progress is not None and x < 1.0:
            progress(0.5 * x)

    return design(inner, _replace(options, time_limit_s=0.5 * options.time_limit_s),
                  progress=share)


def source_design_result(
    problem, options, result, made, *, t0: float, actuator: str, how: str, what: str,
    progress=None, start=None,
):
    """The DesignResult of a design over a source's commands, shared by the coil design
    and the magnet-pose design (solvers/poses.py).

    ``result`` is the uniform design it started from; ``made`` the command design (a
    CoilDesign: magnetization, fields, commands, shapes, metrics, assessment, selected,
    timed_out, cut); ``t0`` [s, perf_counter] when the whole design started; ``actuator``
    and ``how`` word the note, ``what`` ("coil", "pose") the time-limit message. The status
    is the uniform design's, except time_limit (its message saying what was cut) when the
    uniform design or the command design was cut by its time limit or the whole took longer
    than ``options.time_limit_s``: the answer then depends on the machine's load, so it is
    not final (as solvers.design says of a uniform design). ``start``: (words, DesignResult)
    of another uniform design the chosen candidate was made from (the magnets' bounded
    restart), which the note then names instead of ``result``."""
    from dataclasses import replace as _replace

    from .problem import design_warnings
    from .result import DesignStatus, status_message

    began = "the uniform design" if start is None else start[0]
    rms_began = result.metrics.shape_rms if start is None else start[1].metrics.shape_rms
    note = (
        f"Designed for {actuator}: started from {began} "
        f"({1e3 * rms_began:.3f} mm full-shape RMS), {how}"
        f"{made.selected} ({1e3 * made.metrics.shape_rms:.3f} mm); fields are the field at "
        "the tip link's centre, every link's field in field_at_links; the baseline and the "
        + ("candidates are the uniform-field design's." if start is None else
           f"candidates are those of the uniform design without that bound "
           f"({1e3 * result.metrics.shape_rms:.3f} mm).")
    )
    warnings = design_warnings(problem, made.shapes, stability_margin=options.stability_margin)
    solve_time = time.perf_counter() - t0
    status, message = result.status, result.message
    why = []
    if made.timed_out:
        why.append(f"the {what} design stopped at the time limit ({made.cut})")
    if result.status is DesignStatus.TIME_LIMIT:
        why.append("the uniform design it started from stopped at its share of the time limit")
    if solve_time > options.time_limit_s and not why:
        why.append(
            f"the {what} design stopped at the time limit: it ended at {solve_time:.3g} s, "
            f"past the {options.time_limit_s:.3g} s of solver.time_limit_s"
        )
    if why:
        status = DesignStatus.TIME_LIMIT
        message = status_message(status, f"{'; '.join(why)}; chose {made.selected}")
    out = _replace(
        result,
        status=status,
        message=message,
        magnetization=made.magnetization,
        fields=made.fields,
        commands=made.commands,
        shapes=made.shapes,
        metrics=made.metrics,
        assessment=made.assessment,
        selected=made.selected,
        certificate=None,  # its relaxation bounds uniform-field designs only
        warnings=(*warnings, note),
        solve_time_s=solve_time,
    )
    if progress is not None:
        progress(1.0)
    return out


def refuse_rod_refinement(options: object, what: str) -> None:
    """Raise ProblemError at solver.refine_on_rod when it is asked of a design over commands
    (``what``: "coil", "pose"): the rod's shapes would not be that design's, which runs on the
    request's own chain."""
    if getattr(options, "refine_on_rod", False):
        raise ProblemError(
            "solver.refine_on_rod is not available with a field source other than the uniform "
            f"field in this version (the {what} design runs on the request's own chain)",
            ("solver", "refine_on_rod"),
        )


def check_source_design(options: object, source: object) -> None:
    """Raise ProblemError for a design over coil currents that is not available yet (magnet
    poses are solvers/poses.py's): a source other than coils, refine_on_rod."""
    if not isinstance(source, Coils):
        raise ProblemError(
            f"design over commands takes coils, not {type(source).__name__}",
            ("actuation", "source"),
        )
    refuse_rod_refinement(options, "coil")


def design_for_source(problem: object, options: object | None, progress: object | None):
    """solvers.design.design's field-source hook: the design of a problem whose source is not
    the uniform field (`design_with_source`'s result), or None to design it as today."""
    from .sources import Uniform as _Uniform

    source = getattr(problem, "source", None)
    if source is None or isinstance(source, _Uniform):
        return None
    from .sources import PermanentMagnets

    if isinstance(source, PermanentMagnets):  # magnet poses: solvers/poses.py
        from .poses import design_with_magnets

        return design_with_magnets(problem, options, progress=progress)
    return design_with_source(problem, options, source, progress=progress)[0]
