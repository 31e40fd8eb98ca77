"""The planar chain: the tentacle's one mechanical model, at any resolution.

``Tentacle.links_per_segment`` (L) sets the resolution: every segment is L equal straight
links. L = 1 is the paper's rigid-link model (one link per segment with the length-weighted
mean material of its plain and magnetic parts). With the ``consistent`` stiffness rule and
the plain/magnetic interface on a link end (the default tentacle with even L), the chain is
the midpoint discretisation of the planar inextensible Kirchhoff rod (the elastica),
second-order accurate in the link length; with many links per segment it *is* the rod the
designs are judged on.

Conventions (SI throughout; docs/model.md)
-----------------------------------------------------------------
* The insertion point is the origin; absolute link angles ``theta`` are counter-clockwise
  from the insertion direction ``e_ins``, link j points along ``d_j = R(theta_j) e_ins``.
* Arrays are *position-indexed*: j = 0 is the link at the insertion point, j = N - 1 the
  tip. ``q_j = theta_j - theta_{j-1}`` (``theta_{-1} = 0``: the introducer is rigid) are the
  joint angles; joint j sits at the proximal end of link j.
* The material is indexed tip first: segment 1 (row 0 of every per-segment array) is the
  tip, inserted first. With a length ``ell`` outside, the material at arclength s from the
  insertion point has material coordinate ``sigma = ell - s`` from the tip.
* ``mu_s`` [A m^2] is segment s's moment in its body frame (the world frame when the chain is
  straight along e_ins). A link holding the share ``f_j`` of its segment's magnetic material
  carries the body moment ``b_j = f_j mu_s`` and the world moment ``R(theta_j) b_j``.

Energy, with ``w_j = h_j (M_{>j} + m_j / 2)`` the gravity lever (mass distal of the link's
proximal end, its own at its centre)::

    U(theta) = 1/2 sum_j k_j q_j^2 - sum_j [ (R(theta_j) b_j) . B + m_j g . c_j ]
             = 1/2 sum_j k_j q_j^2 - sum_j ( alpha_j cos theta_j + beta_j sin theta_j )

with ``alpha_j = b_j . B + w_j (e_ins . g)`` and ``beta_j = b_j x B + w_j (e_ins x g)``: every
load is a function of one angle, so the Hessian in theta is the tridiagonal bending matrix
``D^T K D`` plus ``diag(alpha cos theta + beta sin theta)``, and a Newton step costs O(N).
The joint torques (the paper's torque residual, eq. 3) are ``dU/dq = T^T dU/dtheta`` (suffix
sums, T the lower-triangular matrix of ones), and both the loads and the Hessian's diagonal
are bilinear in (mu, B), which the design solver exploits.

Stability: a shape is a stable equilibrium when the Hessian is positive definite. Its
*margin* is the smallest generalised eigenvalue of (d^2U/dq^2, K), i.e. the least Rayleigh
quotient ``v^T H v / v^T K v``: 1 for an unloaded chain, 0 at neutral stability, and
independent of the resolution (for the paper's homogeneous chain it is lambda_min(H) / k).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import scipy.linalg as sla
from numpy.typing import NDArray
from scipy.linalg import lapack

from . import _kernels
from ._dipole import DipoleTerm
from .errors import ProblemError
from .model import (
    Environment,
    FloatArray,
    Kinematics,
    StiffnessRule,
    Tentacle,
    cross2,
    rotate,
    suffix_sum,
)

DENSE_EIG_LIMIT = 48  # dense symmetric eigensolvers up to this many links, pencil counts above


# ------------------------------------------------------------------------------- mesh
@dataclass(frozen=True, slots=True)
class Mesh:
    """The tentacle's material links, tip first (index 0 = the distal-most link).

    node (M+1,) [m] material coordinate of the link ends (0 = tip); length (M,) [m];
    young (M,) [Pa]; density (M,) [kg/m^3]; segment (M,) 0-based; fraction (M,) [-] the
    share of its segment's moment a link carries (sums to 1 over a segment).
    """

    node: FloatArray
    length: FloatArray
    young: FloatArray
    density: FloatArray
    segment: NDArray[np.int64]
    fraction: FloatArray
    links_per_segment: int


def build_mesh(t: Tentacle) -> Mesh:
    """The material links of ``t``: L = links_per_segment equal links per segment.

    A link's Young modulus and density are the length-weighted means of the materials it
    covers, and it carries the share (its overlap with the magnetic part) / l_mag of its
    segment's moment. With L = 1 this is the paper's homogenised link (E 74.5 kPa, rho
    1235 kg/m^3 by default); when the plain/magnetic interface falls on a link end (the
    default tentacle with any even L) every link is one material and the chain is the
    midpoint discretisation of the elastica.
    """
    L, dl, n = t.links_per_segment, t.segment_length, t.n_segments
    lm, h = t.magnetic_length, dl / L
    mag_lo, mag_hi = (0.0, lm) if t.magnetic_distal else (dl - lm, dl)  # from the distal end
    young, density, fraction = [], [], []
    for i in range(L):  # i = 0 is the distal-most link of the segment
        lo, hi = i * h, (i + 1) * h
        overlap = max(0.0, min(hi, mag_hi) - max(lo, mag_lo))
        a = overlap / h
        young.append(a * t.magnetic.young_modulus + (1 - a) * t.plain.young_modulus)
        density.append(a * t.magnetic.density + (1 - a) * t.plain.density)
        fraction.append(overlap / lm)
    node = h * np.arange(n * L + 1, dtype=np.float64)
    node[L::L] = dl * np.arange(1, n + 1)  # segment ends exactly
    return Mesh(
        node=node,
        length=np.diff(node),
        young=np.tile(np.array(young), n),
        density=np.tile(np.array(density), n),
        segment=np.repeat(np.arange(n), L),
        fraction=np.tile(np.array(fraction), n),
        links_per_segment=L,
    )


@lru_cache(maxsize=128)
def mesh_of(t: Tentacle) -> Mesh:
    return build_mesh(t)


def congruence_T(A: FloatArray) -> FloatArray:
    """T^T A T for T lower-triangular ones: the theta-space -> q-space map of Hessians."""
    return suffix_sum(suffix_sum(A).T).T


# --------------------------------------------------------------------------- Hessians
@dataclass(slots=True)
class Tridiagonal:
    """A symmetric Hessian in theta: tridiagonal (diag, off), or dense (dipole interaction)."""

    diag: FloatArray
    off: FloatArray  # (N-1,) super-diagonal
    dense: FloatArray | None = None

    def full(self) -> FloatArray:
        if self.dense is not None:
            return self.dense
        H = np.diag(self.diag)
        if len(self.off):
            i = np.arange(len(self.off))
            H[i, i + 1] = self.off
            H[i + 1, i] = self.off
        return H

    def solve(self, rhs: FloatArray) -> FloatArray | None:
        """H^-1 rhs by Cholesky (LDL^T), or None if H is not positive definite."""
        if self.dense is not None:
            try:
                c = sla.cho_factor(self.dense, check_finite=False)
                return sla.cho_solve(c, rhs, check_finite=False)
            except (np.linalg.LinAlgError, sla.LinAlgError, ValueError):
                return None
        if len(self.diag) == 1:
            return rhs / self.diag[0] if self.diag[0] > 0.0 else None
        # LAPACK's positive-definite tridiagonal solver: info > 0 is a non-positive pivot.
        # Called directly, it costs a microsecond where the generic banded wrapper costs 15.
        _, _, x, info = lapack.dptsv(self.diag, self.off, rhs)
        if info != 0 or not np.all(np.isfinite(x)):
            return None
        return x

    def lowest(self) -> tuple[float, FloatArray]:
        """Smallest eigenvalue and its unit eigenvector (plain, in theta)."""
        if self.dense is not None:
            w, V = sla.eigh(self.dense, subset_by_index=[0, 0])
            return float(w[0]), V[:, 0]
        if len(self.diag) == 1:
            return float(self.diag[0]), np.ones(1)
        w, V = sla.eigh_tridiagonal(self.diag, self.off, select="i", select_range=(0, 0))
        return float(w[0]), V[:, 0]

    def shifted(self, shift: float) -> Tridiagonal:
        if self.dense is not None:
            return Tridiagonal(self.diag, self.off, self.dense + shift * np.eye(len(self.diag)))
        return Tridiagonal(self.diag + shift, self.off)


def min_eig_pencil(
    a: FloatArray, b: FloatArray, m: FloatArray, c: FloatArray, shifts: int = 127
) -> float:
    """Smallest eigenvalue of the tridiagonal pencil A w = lambda M w, M positive definite.

    A = tridiag(b, a, b), M = tridiag(c, m, c). By Sylvester's law of inertia the number of
    eigenvalues below sigma is the number of negative pivots of the LDL^T factorisation of
    A - sigma M, an O(N) recurrence evaluated for ``shifts`` values of sigma at once
    (multisection) until the bracket is at round-off.
    """
    N = len(a)
    # upper bound: any Rayleigh quotient (unit vectors); lower: Gershgorin over a lower
    # bound of lambda_min(M) >= min(m - 2|c|) or, for the bending pencil, k_min / (N+1)^2
    hi = float(np.min(a / m))
    abs_b = np.abs(np.concatenate([[0.0], b])) + np.abs(np.concatenate([b, [0.0]]))
    abs_c = np.abs(np.concatenate([[0.0], c])) + np.abs(np.concatenate([c, [0.0]]))
    gersh_a = float(np.min(a - abs_b))
    m_lo = max(float(np.min(m - abs_c)), float(np.min(m)) / (4.0 * (N + 1) ** 2))
    m_hi = float(np.max(m + abs_c))
    lo = gersh_a / m_hi if gersh_a >= 0 else gersh_a / m_lo
    lo = min(lo, hi - abs(hi) - 1e-300)

    def count_below(sig: FloatArray) -> NDArray[np.int64]:
        diag = a[:, None] - m[:, None] * sig[None, :]
        off2 = (b[:, None] - c[:, None] * sig[None, :]) ** 2
        d = diag[0].copy()
        cnt = (d < 0).astype(np.int64)
        for i in range(1, N):
            d[d == 0.0] = 1e-300  # sigma hit an eigenvalue of a leading block
            d = diag[i] - off2[i - 1] / d
            cnt += d < 0
        return cnt

    for _ in range(40):
        if hi - lo <= 1e-12 * max(abs(hi), abs(lo), 1e-300):
            break
        sig = np.linspace(lo, hi, shifts + 2)[1:-1]
        below = count_below(sig)
        k = int(np.searchsorted(below >= 1, True))  # first shift with an eigenvalue below
        lo = float(sig[k - 1]) if k > 0 else lo
        hi = float(sig[k]) if k < shifts else hi
    return 0.5 * (lo + hi)


# ------------------------------------------------------------------------------ chain
class Chain:
    """The tentacle with a length ``length`` [m] of material outside the introducer.

    Build with ``Chain.at_step(tentacle, environment, k)`` for insertion step k (k whole
    segments out), or ``Chain(tentacle, environment, length)`` for a partly emerged link
    (the push-out of a finely resolved chain). A link emerged by less than 1e-6 of its length
    is left out (the clamp would be ill-conditioned for a sub-nanometre piece).

    Attributes (position-indexed, N = n_links)
    ------------------------------------------
    h (N,) [m] link lengths; young (N,) [Pa]; mass (N,) [kg]; fraction (N,) [-];
    segment (N,) 0-based segment held at position j; material (N,) material link index
    (tip first); stiffness (N,) [N m/rad] joint springs k_j; lever (N,) [kg m] w_j;
    k_ref [N m/rad] the tentacle's reference joint stiffness E I / dl (scales residuals).
    """

    def __init__(
        self,
        tentacle: Tentacle,
        environment: Environment,
        length: float,
        *,
        dipole_interaction: bool = False,
    ) -> None:
        total = tentacle.n_segments * tentacle.segment_length
        if not (math.isfinite(length) and 0.0 < length <= total * (1.0 + 1e-12)):
            raise ProblemError(f"length {length!r} m outside (0, {total}] m", ("length",))
        if dipole_interaction and tentacle.magnetic_length >= tentacle.segment_length * (1 - 1e-12):
            raise ProblemError(
                "dipole_interaction needs plain silicone between the magnetic parts "
                "(magnetic_length < segment_length): for touching parts the point-dipole sum "
                "diverges as the links shrink",
                ("dipole_interaction",),
            )
        mesh = mesh_of(tentacle)
        self.tentacle = tentacle
        self.environment = environment
        self.mesh = mesh
        self.length = float(min(length, total))
        self.dipole_interaction = bool(dipole_interaction)
        node = mesh.node
        h_min = float(mesh.length.min())
        n_full = int(np.searchsorted(node, self.length + 1e-9 * h_min, side="right")) - 1
        n_full = min(n_full, len(mesh.length))
        h_mat = mesh.length[:n_full].copy()
        rest = self.length - node[n_full]
        if n_full < len(mesh.length) and rest > 1e-6 * mesh.length[n_full]:
            h_mat = np.append(h_mat, rest)
        N = len(h_mat)
        if N == 0:
            raise ProblemError(f"length {length!r} m is shorter than any link", ("length",))
        m_idx = N - 1 - np.arange(N)  # material link at position j
        self.n_links = N
        self.material = m_idx
        self.h = h_mat[m_idx]
        self.young = mesh.young[m_idx]
        self.segment = mesh.segment[m_idx]
        self.mass = tentacle.area * mesh.density[m_idx] * self.h
        # a partly emerged link carries its share of the moment in proportion to its length
        self.fraction = mesh.fraction[m_idx] * (self.h / mesh.length[m_idx])
        EI = self.young * tentacle.second_moment
        if tentacle.stiffness_rule is StiffnessRule.PAPER:
            self.stiffness = EI / self.h
        else:
            compliance = self.h / (2.0 * EI)
            compliance[1:] += self.h[:-1] / (2.0 * EI[:-1])  # proximal neighbour of joint j
            self.stiffness = 1.0 / compliance
        self.lever = self.h * (suffix_sum(self.mass) - 0.5 * self.mass)
        self._bend_diag, self._bend_off = self.bending()
        self._dtd_diag = np.full(N, 2.0)
        self._dtd_diag[-1] = 1.0
        self._dtd_off = -np.ones(max(N - 1, 0))
        self._grav_scale = float(np.sum(self.mass)) * float(np.linalg.norm(environment.g)) * (
            self.length
        )
        self.g = environment.g
        self.e_ins = environment.e_ins
        self.k_ref = tentacle.reference_stiffness
        self._g_along = float(self.e_ins @ self.g)
        self._g_across = float(cross2(self.e_ins, self.g))
        self._dipole: tuple[bytes, DipoleTerm] | None = None

    @staticmethod
    def at_step(
        tentacle: Tentacle,
        environment: Environment,
        step: int,
        *,
        dipole_interaction: bool = False,
    ) -> Chain:
        """The chain at insertion step k (1-based): k whole segments outside."""
        if not (isinstance(step, int | np.integer) and 1 <= step <= tentacle.n_segments):
            raise ProblemError(f"step {step!r} outside 1..{tentacle.n_segments}", ("step",))
        return Chain(
            tentacle,
            environment,
            int(step) * tentacle.segment_length,
            dipole_interaction=dipole_interaction,
        )

    # ---------------------------------------------------------------- loads and geometry
    def body_moments(self, mu: FloatArray) -> FloatArray:
        """b_j = f_j mu_{segment(j)}, (N, 2) [A m^2], body frame."""
        return self.fraction[:, None] * mu[self.segment]

    def loads(self, mu: FloatArray, B: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(alpha, beta) (N,) [N m]: the load energy of link j is
        -(alpha_j cos theta_j + beta_j sin theta_j)."""
        b = self.body_moments(mu)
        alpha = b @ B + self.lever * self._g_along
        beta = cross2(b, B) + self.lever * self._g_across
        return alpha, beta

    def kinematics(self, theta: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Unit directions d (N, 2) and joint positions p (N+1, 2) [m], p[0] = 0, p[N] the tip."""
        return self._kinematics(np.cos(theta), np.sin(theta))

    def _kinematics(self, c: FloatArray, s: FloatArray) -> tuple[FloatArray, FloatArray]:
        """``kinematics`` from cos theta and sin theta (N,)."""
        e = self.e_ins
        d = np.empty((len(c), 2))
        d[:, 0] = c * e[0] - s * e[1]
        d[:, 1] = s * e[0] + c * e[1]
        p = np.zeros((len(c) + 1, 2))
        np.cumsum(self.h[:, None] * d, axis=0, out=p[1:])
        return d, p

    def centres(self, theta: FloatArray) -> FloatArray:
        d, p = self.kinematics(theta)
        return p[:-1] + 0.5 * self.h[:, None] * d

    def dipole(self, mu: FloatArray) -> DipoleTerm | None:
        if not self.dipole_interaction:
            return None
        key = np.asarray(mu, dtype=np.float64).tobytes()
        if self._dipole is None or self._dipole[0] != key:
            self._dipole = (key, DipoleTerm(self.h, self.body_moments(mu), self.segment))
        return self._dipole[1]

    # ---------------------------------------------------------------- energy in theta
    def energy_gradient(
        self,
        theta: FloatArray,
        alpha: FloatArray,
        beta: FloatArray,
        dipole: DipoleTerm | None = None,
    ) -> tuple[float, FloatArray]:
        """U [J] and dU/dtheta (N,) [N m]."""
        c, s = np.cos(theta), np.sin(theta)
        q = theta.copy()
        q[1:] -= theta[:-1]
        kq = self.stiffness * q
        U = 0.5 * float(kq @ q) - float(alpha @ c + beta @ s)
        g = alpha * s - beta * c
        g += kq
        g[:-1] -= kq[1:]  # theta_j also enters q_{j+1} = theta_{j+1} - theta_j
        if dipole is not None:
            d, p = self.kinematics(theta)
            Ud, gd, _ = dipole.evaluate(theta, d, p, hessian=False)
            U += Ud
            g += gd
        return U, g

    def evaluate(
        self,
        theta: FloatArray,
        alpha: FloatArray,
        beta: FloatArray,
        dipole: DipoleTerm | None = None,
    ) -> tuple[float, FloatArray, Tridiagonal]:
        """U [J], dU/dtheta (N,) [N m] and the theta-space Hessian [N m/rad]:
        bending (k_j + k_{j+1} on the diagonal, -k_{j+1} beside it) + diag(alpha cos + beta sin)."""
        c, s = np.cos(theta), np.sin(theta)
        q = theta.copy()
        q[1:] -= theta[:-1]
        k = self.stiffness
        kq = k * q
        U = 0.5 * float(kq @ q) - float(alpha @ c + beta @ s)
        g = alpha * s - beta * c
        g += kq
        g[:-1] -= kq[1:]
        diag = alpha * c + beta * s + self._bend_diag
        H = Tridiagonal(diag, self._bend_off)
        if dipole is not None:
            d, p = self.kinematics(theta)
            Ud, gd, Hd = dipole.evaluate(theta, d, p, hessian=True)
            U += Ud
            g += gd
            if Hd is not None:
                H.dense = H.full() + Hd
        return U, g, H

    def load_curvature(self, theta: FloatArray, alpha: FloatArray, beta: FloatArray) -> FloatArray:
        """h_j = d^2 U_load / d theta_j^2 = alpha_j cos theta_j + beta_j sin theta_j [N m]."""
        return alpha * np.cos(theta) + beta * np.sin(theta)

    def bending(self) -> tuple[FloatArray, FloatArray]:
        """The bending matrix D^T K D in theta: (diag, off)."""
        k = self.stiffness
        diag = k.copy()
        diag[:-1] += k[1:]
        return diag, -k[1:]

    # ---------------------------------------------------------------- stability
    def stability(self, H: Tridiagonal) -> tuple[float, float]:
        """(margin [-], lambda_min(d^2U/dq^2) [N m/rad]) of a theta-space Hessian.

        margin: the smallest generalised eigenvalue of (H_q, K), resolution independent (see
        the module docstring); lambda_min: the plain smallest eigenvalue of the joint-space
        Hessian, what a shape reports as ``min_hessian_eigenvalue``.
        """
        if H.dense is not None:
            Hq = congruence_T(H.full())
            return self._dense_margin(Hq), float(np.linalg.eigvalsh(Hq)[0])
        # both are pencils of tridiagonal matrices in theta (w = T v): (H, D^T K D) for the
        # margin and (H, D^T D) for lambda_min, D^T D = tridiag(-1, [2, ..., 2, 1], -1)
        lam = _kernels.pencil_min(H.diag, H.off, self._dtd_diag, self._dtd_off)
        return self.margin(H), float(lam)

    def margin(self, H: Tridiagonal) -> float:
        """``stability(H)[0]`` alone, by the same calls: callers that read only the margin
        (the coil design's margin gradients, thousands per design) skip lambda_min's
        eigenproblem."""
        if H.dense is not None:
            return self._dense_margin(congruence_T(H.full()))
        return float(_kernels.pencil_min(H.diag, H.off, self._bend_diag, self._bend_off))

    def _dense_margin(self, Hq: FloatArray) -> float:
        r = 1.0 / np.sqrt(self.stiffness)
        return float(np.linalg.eigvalsh(Hq * r[:, None] * r[None, :])[0])

    def soft_modes(self, H: Tridiagonal, rank: int) -> tuple[FloatArray, FloatArray]:
        """The ``rank`` softest generalised modes of (H_q, K): values (r,) [-] and vectors
        V (N, r) in q, K-orthonormal (V^T K V = I), so V^T H_q V = diag(values)."""
        Hq = congruence_T(H.full())
        r = min(rank, self.n_links)
        w, V = sla.eigh(Hq, np.diag(self.stiffness), subset_by_index=[0, r - 1])
        return w, V

    # ---------------------------------------------------------------- joint space
    def torques(self, theta: FloatArray, mu: FloatArray, B: FloatArray) -> FloatArray:
        """dU/dq (N,) [N m]: the joint torque residual, zero at an equilibrium (eq. 3)."""
        alpha, beta = self.loads(mu, B)
        return suffix_sum(self.energy_gradient(theta, alpha, beta, self.dipole(mu))[1])

    def load_jacobians(
        self, theta: FloatArray, mu: FloatArray, B: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Derivatives of the per-link load torque and curvature w.r.t. the moments and B.

        The load torque of link j is ``G_j = alpha_j sin theta_j - beta_j cos theta_j``
        (its contribution to dU/dtheta_j) and its curvature ``h_j`` as in load_curvature;
        both are bilinear in (b_j, B) with b_j = f_j mu_{segment(j)}. Returns
        dG_db (N, 2) [N m per A m^2], dG_dB (N, 2) [N m/T], dh_db (N, 2), dh_dB (N, 2);
        the mu derivatives are f_j times the b ones on the segment of link j.
        """
        c, s = np.cos(theta), np.sin(theta)
        return self._load_jacobians(c, s, self.body_moments(mu), B)

    @staticmethod
    def _load_jacobians(
        c: FloatArray, s: FloatArray, b: FloatArray, B: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """``load_jacobians`` from cos theta, sin theta (N,) and the body moments b (N, 2)."""
        # alpha = b . B, beta = b x B = b_x B_y - b_y B_x;
        # G = alpha s - beta c, h = alpha c + beta s. B and its rotation broadcast along the
        # links (the same products as materialised rows, without the copies)
        sc, cc = s[:, None], c[:, None]
        dbeta_db = np.array([B[1], -B[0]])
        dG_db = B * sc - dbeta_db * cc
        dh_db = B * cc + dbeta_db * sc
        bperp = np.empty_like(b)  # d beta / dB
        bperp[:, 0] = -b[:, 1]
        bperp[:, 1] = b[:, 0]
        dG_dB = b * sc - bperp * cc
        dh_dB = b * cc + bperp * sc
        return dG_db, dG_dB, dh_db, dh_dB

    def linearization_terms(
        self, theta: FloatArray, mu: FloatArray, B: FloatArray
    ) -> tuple[FloatArray, ...]:
        """What a planar reached-shape linearisation needs of one step, cos and sin of theta
        taken once: (dG_db, dG_dB, dh_db, dh_dB) as ``load_jacobians``, the directions d
        (N, 2) and joints p (N+1, 2) as ``kinematics``, and the load curvature h and torque
        G (N,) [N m] (h_j = alpha_j cos + beta_j sin, G_j = alpha_j sin - beta_j cos, with
        ``loads``); the same numbers as those methods, to the bit."""
        c, s = np.cos(theta), np.sin(theta)
        b = self.body_moments(mu)
        jac = self._load_jacobians(c, s, b, B)
        d, p = self._kinematics(c, s)
        alpha = b @ B + self.lever * self._g_along
        beta = cross2(b, B) + self.lever * self._g_across
        return (*jac, d, p, alpha * c + beta * s, alpha * s - beta * c)

    def design_jacobians(
        self, theta: FloatArray, mu: FloatArray, B: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Jacobians of the joint torques and of the load curvatures w.r.t. mu and B.

        Returns dr_dmu (N, n, 2), dr_dB (N, 2) of dU/dq [N m per A m^2, N m per T], and
        dh_dmu (N, n, 2), dh_dB (N, 2) of h (load_curvature). Without dipole interaction
        all four are exact and bilinear (the residual is exactly linear in B at fixed mu).
        """
        n = self.tentacle.n_segments
        N = self.n_links
        dG_db, dG_dB, dh_db, dh_dB = self.load_jacobians(theta, mu, B)
        f = self.fraction[:, None]
        dG_dmu = np.zeros((N, n, 2))
        dh_dmu = np.zeros((N, n, 2))
        rows = np.arange(N)
        dG_dmu[rows, self.segment] = f * dG_db
        dh_dmu[rows, self.segment] = f * dh_db
        return suffix_sum(dG_dmu), suffix_sum(dG_dB), dh_dmu, dh_dB


class StepModel(Chain):
    """The chain at insertion step k in joint coordinates q (the paper's view).

    ``StepModel(tentacle, environment, step)``; every method takes the joint angles q (N,)
    [rad], position-indexed from the insertion point, and the design (mu (n, 2) [A m^2],
    B (2,) [T]). Energy U [J], gradient dU/dq [N m] (the torque residual of eq. 3),
    Hessian d^2U/dq^2 = T^T H_theta T [N m/rad].
    """

    def __init__(self, tentacle: Tentacle, environment: Environment, step: int) -> None:
        if not (isinstance(step, int | np.integer) and 1 <= step <= tentacle.n_segments):
            raise ProblemError(f"step {step!r} outside 1..{tentacle.n_segments}", ("step",))
        super().__init__(tentacle, environment, int(step) * tentacle.segment_length)
        self.step = int(step)

    def kin(self, q: FloatArray) -> Kinematics:
        theta = np.cumsum(q)
        d, p = self.kinematics(theta)
        return Kinematics(theta=theta, d=d, p=p, c=p[:-1] + 0.5 * self.h[:, None] * d)

    def world_moments(self, theta: FloatArray, mu: FloatArray) -> FloatArray:
        """R(theta_j) b_j, (N, 2) [A m^2]."""
        return self.fraction[:, None] * rotate(theta, mu[self.segment])

    def theta_curvature(self, k: Kinematics, mb: FloatArray, B: FloatArray) -> FloatArray:
        """h_j = (R_j b_j) . B + w_j (g . d_j) [N m] (the load part of the theta Hessian)."""
        return mb @ B + self.lever * (k.d @ self.g)

    def energy(self, q: FloatArray, mu: FloatArray, B: FloatArray) -> float:
        alpha, beta = self.loads(mu, B)
        return self.energy_gradient(np.cumsum(q), alpha, beta, self.dipole(mu))[0]

    def gradient(self, q: FloatArray, mu: FloatArray, B: FloatArray) -> FloatArray:
        return self.torques(np.cumsum(q), mu, B)

    def hessian(self, q: FloatArray, mu: FloatArray, B: FloatArray) -> FloatArray:
        return self.gradient_and_hessian(q, mu, B)[1]

    def gradient_and_hessian(
        self, q: FloatArray, mu: FloatArray, B: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        alpha, beta = self.loads(mu, B)
        _, g, H = self.evaluate(np.cumsum(q), alpha, beta, self.dipole(mu))
        return suffix_sum(g), congruence_T(H.full())

    def design_jacobians(  # type: ignore[override]
        self, q: FloatArray, mu: FloatArray, B: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """As Chain.design_jacobians, at joint angles q."""
        return super().design_jacobians(np.cumsum(q), mu, B)


# --------------------------------------------------------------------------- equilibria
@dataclass(frozen=True, slots=True, kw_only=True)
class NewtonOptions:
    """Tolerances of the equilibrium solver (relative to the step's largest torques).

    gradient_tol [-]: converged when ||dU/dq||_inf <= gradient_tol * (k_ref + the largest
        gravity and magnetic torques) on a positive definite Hessian, or when such a
        Newton step is below step_tol [rad] (the floor of double precision).
    max_newton: iterations per solve (then returned as not converged).
    max_step [rad]: the largest angle change of one Newton step.
    """

    gradient_tol: float = 1e-11
    step_tol: float = 1e-12
    max_newton: int = 60
    max_step: float = 0.5


DEFAULT_NEWTON = NewtonOptions()


@dataclass(slots=True)
class Equilibrium:
    """A solver outcome: theta (N,) [rad], the joint-torque norm [N m] (inf-norm), whether
    Newton converged, whether the Hessian is positive definite there, the Newton iterations,
    the energy [J] and the Hessian."""

    theta: FloatArray
    gradient_norm: float
    converged: bool
    positive_definite: bool
    iterations: int
    energy: float
    hessian: Tridiagonal
    # the descent had to leave an equilibrium that is not a minimum (a saddle with a tiny
    # gradient): where it started from a tracked branch, that branch lost its stability
    escaped_saddle: bool = False

    @property
    def q(self) -> FloatArray:
        return np.diff(self.theta, prepend=0.0)


def torque_scale(chain: Chain, mu: FloatArray, B: FloatArray) -> float:
    """The magnitude [N m] of the largest torques in a balance: spring, gravity, magnetic.

    The attainable accuracy of a torque balance is set by its largest terms, which for a
    soft tentacle under strong loads can dwarf the spring constant.
    """
    mu_norm = np.sqrt(mu[:, 0] ** 2 + mu[:, 1] ** 2)
    mag = float(chain.fraction @ mu_norm[chain.segment]) * math.hypot(B[0], B[1])
    return chain.k_ref + chain._grav_scale + mag


def minimize(
    chain: Chain,
    theta0: FloatArray,
    mu: FloatArray,
    B: FloatArray,
    opts: NewtonOptions = DEFAULT_NEWTON,
    *,
    loads: tuple[FloatArray, FloatArray] | None = None,
    compiled: bool | None = None,
) -> Equilibrium:
    """The energy minimum reached by descent from theta0: modified Newton, Armijo backtracking.

    The Newton system is solved in theta (tridiagonal, O(N)); convergence is judged on the
    joint torques. Where the Hessian is not positive definite it is shifted past its lowest
    eigenvalue, and at a saddle (tiny gradient) the step follows the negative-curvature
    direction downhill, as a perturbed real tentacle would. Never loops and never raises for
    a hard case: at most ``opts.max_newton`` iterations, then ``converged=False``.

    ``compiled``: None runs the compiled kernel (_kernels.newton) unless the chain has a
    dipole term (a dense Hessian), which takes this function's NumPy iteration; False forces
    the NumPy iteration (the kernel's reference, tests/unit/test_kernels.py).
    """
    alpha, beta = loads if loads is not None else chain.loads(mu, B)
    dip = chain.dipole(mu)
    tol = opts.gradient_tol * torque_scale(chain, mu, B)
    if dip is None and compiled is not False:
        # the compiled kernel: the same iteration, without the interpreter's overhead
        theta, hd, out = _kernels.newton(
            np.ascontiguousarray(theta0, dtype=np.float64),
            chain.stiffness,
            chain._bend_diag,
            chain._bend_off,
            alpha,
            beta,
            tol,
            opts.max_newton,
            opts.max_step,
            opts.step_tol,
        )
        return Equilibrium(
            theta=theta,
            gradient_norm=float(out[1]),
            converged=bool(out[2] > 0.5),
            positive_definite=bool(out[3] > 0.5),
            iterations=int(out[4]),
            energy=float(out[0]),
            hessian=Tridiagonal(hd, chain._bend_off),
            escaped_saddle=bool(out[5] > 0.5),
        )
    theta = np.array(theta0, dtype=np.float64)
    U, g, H = chain.evaluate(theta, alpha, beta, dip)
    scale = float(np.mean(chain.stiffness))
    converged = False
    pd = False
    saddle = False
    it = 0
    for it in range(1, opts.max_newton + 1):  # noqa: B007  (it is reported)
        gn = float(np.abs(np.cumsum(g[::-1])).max())  # the joint torques' largest
        if not (math.isfinite(gn) and math.isfinite(U)):
            break  # overflow: reported as not converged, never as an exception
        p = H.solve(-g)
        pd = p is not None
        if pd and gn <= tol:
            converged = True
            break
        if p is None:
            lam, v = H.lowest()
            p = H.shifted(-lam + 1e-3 * scale).solve(-g)
            if p is None:  # numerically indefinite after the shift: a plain gradient step
                p = -g / scale
            if gn <= 1e3 * tol:
                saddle = True
                p = p + (0.1 if float(g @ v) <= 0.0 else -0.1) * v / float(np.max(np.abs(v)))
        pn = float(np.abs(p).max())
        if not math.isfinite(pn):
            break
        if pn > opts.max_step:
            p *= opts.max_step / pn
            pn = opts.max_step
        if pd and pn < 1e-4:
            # inside Newton's quadratic region energy differences drown in round-off: take
            # the full step when it lowers the torques (the honest convergence measure)
            th_try = theta + p
            U_try, g_try, H_try = chain.evaluate(th_try, alpha, beta, dip)
            if float(np.abs(np.cumsum(g_try[::-1])).max()) < gn:
                theta, U, g, H = th_try, U_try, g_try, H_try
                continue
        slope = float(g @ p)
        step = 1.0
        accepted = False
        for _ls in range(40):
            th_try = theta + step * p
            U_try, g_try, H_try = chain.evaluate(th_try, alpha, beta, dip)
            # Armijo, or (near the floor of double precision) no increase beyond round-off
            if U_try <= U + 1e-4 * step * min(slope, 0.0) or (
                gn <= 1e3 * tol and U_try <= U + 1e-13 * (abs(U) + scale)
            ):
                accepted = True
                break
            step *= 0.5
        if not accepted:
            break  # no decrease possible at double precision
        theta, U, g, H = th_try, U_try, g_try, H_try
        if pd and pn * step <= opts.step_tol:
            pd = H.solve(-g) is not None
            converged = pd
            break
    gn = float(np.abs(np.cumsum(g[::-1])).max())
    if not converged:
        pd = H.solve(-g) is not None
        converged = pd and gn <= 1e3 * tol
    return Equilibrium(
        theta=theta,
        gradient_norm=gn,
        converged=converged,
        positive_definite=pd,
        iterations=it,
        energy=U,
        hessian=H,
        escaped_saddle=saddle,
    )


__all__ = [
    "DEFAULT_NEWTON",
    "Chain",
    "Equilibrium",
    "Mesh",
    "NewtonOptions",
    "StepModel",
    "Tridiagonal",
    "build_mesh",
    "congruence_T",
    "mesh_of",
    "min_eig_pencil",
    "minimize",
    "suffix_sum",
    "torque_scale",
]
