"""Continuum model of the tentacle: a static, planar, inextensible Kirchhoff rod (elastica).

This is the reference the rigid-link model (model.py) is judged against: the same tentacle,
the same conventions (DESIGN.md §1-2), but discretised into many short elements with the
elastica's consistent bending energy and the real material layout of every segment (its
plain and its magnetic part, each with its own E, density and magnetisation).

Conventions (SI throughout)
---------------------------
* Insertion point at the origin, insertion direction ``e_ins``; absolute element angles
  ``theta`` are counter-clockwise from ``e_ins``, the element direction is
  ``d_j = R(theta_j) e_ins``. Arrays are *position-indexed*: element ``j = 0`` touches the
  insertion point, ``j = N - 1`` is the tip. ``q_j = theta_j - theta_{j-1}`` (``theta_{-1} = 0``,
  the introducer) are the relative angles, as the rigid-link model's joint angles.
* The material coordinate ``sigma`` [m] is the arclength from the tip, so with a length
  ``ell`` outside the introducer the material at arclength ``s`` from the insertion point is
  ``sigma = ell - s``. Segment ``i`` (1 = tip) occupies ``sigma in [(i-1) dl, i dl]``; its
  magnetic part (length ``l_mag``) is at its distal end when ``Tentacle.magnetic_distal``.
* The magnetic moment ``mu_s`` [A m^2] of segment s is given in the body frame (the world
  frame when the rod is straight along e_ins) and is spread uniformly over the segment's
  magnetic part: an element of length ``h`` in it carries ``b = (h / l_mag) mu_s``, whose world
  moment is ``R(theta) b``. The field ``B`` [T] is homogeneous (torque only).

Discretisation
--------------
The material is cut into elements (``elements_per_segment`` per segment, shared between the
plain and the magnetic part in proportion to their lengths), so every material interface
is a node. Each element is straight with its own angle; the energy at outside length ``ell``

    U = 1/2 sum_j k_j q_j^2  -  sum_j (R(theta_j) b_j) . B  -  sum_j m_j g . c_j  (+ U_dd)

has the bending stiffness ``1/k_j = h_{j-1} / (2 E_{j-1} I) + h_j / (2 E_j I)``: the exact
compliance of the rod between the two element midpoints when the bending moment is constant
there, which is the harmonic mean at a material interface (moment continuous, curvature
jumps) and the consistent clamp ``k_0 = 2 E_0 I / h_0`` at the insertion point (tangent =
e_ins; the introducer is rigid). Midpoint angles, midpoint moments and element centres make
the scheme second-order accurate in h (tests/unit/test_rod.py measures the order).

The structure that makes it fast (as in model.py): the magnetic and gravity energies are
sums of functions of single angles, ``e_j(theta_j) = -(alpha_j cos theta_j + beta_j sin theta_j)``
with ``alpha_j = b_j . B + w_j (e_ins . g)``, ``beta_j = b_j x B + w_j (e_ins x g)`` and the
gravity lever ``w_j = h_j (M_{>j} + m_j / 2)``; so in theta the Hessian is tridiagonal
(bending) plus diagonal (loads), and Newton steps cost O(N). The optional dipole-dipole
interaction ``U_dd`` (_rod_dipole.py) couples all angles and makes it dense.

Insertion (rod_simulate) follows DESIGN.md §2 with the continuum's follow-the-leader: the
outside length grows element by element (the material moving distally, each new element
emerging straight at the insertion point) under the previous field B(k-1) (B(0) = 0, as in
forward.py), then the field ramps to B(k) by predictor-corrector continuation. Loss of the
tracked equilibrium (a corrector that lands far away, or a Hessian that is no longer positive
definite) is a snap-through.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import scipy.linalg as sla
from numpy.typing import NDArray

from ._rod_dipole import DipoleTerm
from .errors import ProblemError
from .model import Environment, FloatArray, Tentacle, check_design_inputs, cross2
from .path import Obstacle, ObstacleLike, Wall, clearance
from .result import Shape

DEFAULT_ELEMENTS_PER_SEGMENT = 64  # shape error ~3 um on a strongly bent 4-segment design
MAX_ELEMENTS_PER_SEGMENT = 1024
MAX_ELEMENTS = 8192  # whole tentacle; above this a validation run stops being interactive
_DENSE_EIG_LIMIT = 48  # dense eigvalsh below, Sturm-count multisection above


# --------------------------------------------------------------------------- material mesh
@dataclass(frozen=True, slots=True)
class RodMesh:
    """The material elements of the whole tentacle, tip first (index 0 = distal-most element).

    node (M+1,) [m]  material coordinate sigma of the element ends (0 = tip)
    length (M,) [m]; young (M,) [Pa]; density (M,) [kg/m^3]
    segment (M,) 0-based segment index; moment_per_length (M,) [1/m]: an element of length h
    carries the share ``h * moment_per_length`` of its segment's moment (1 / l_mag in the
    magnetic part, 0 in the plain part).
    """

    node: FloatArray
    length: FloatArray
    young: FloatArray
    density: FloatArray
    segment: NDArray[np.int64]
    moment_per_length: FloatArray
    elements_per_segment: int

    @staticmethod
    def build(tentacle: Tentacle, elements_per_segment: int) -> RodMesh:
        t = tentacle
        E = elements_per_segment
        lm, dl = t.magnetic_length, t.segment_length
        lp = dl - lm
        mag = (lm, t.magnetic.young_modulus, t.magnetic.density, 1.0 / lm)
        plain = (lp, t.plain.young_modulus, t.plain.density, 0.0)
        parts = [mag, plain] if t.magnetic_distal else [plain, mag]
        # a part shorter than 1e-12 m is no part (magnetic_length == segment_length)
        parts = [p for p in parts if p[0] > 1e-12 * dl]
        if len(parts) == 2:
            # elements in proportion to the lengths, at least one per part, so that the
            # interface is a node whatever l_mag / dl is
            n_first = min(max(round(E * parts[0][0] / dl), 1), E - 1)
            counts = [n_first, E - n_first]
        else:
            counts = [E]
        lengths, young, rho, mpl = [], [], [], []
        for (plen, pE, prho, pm), c in zip(parts, counts, strict=True):
            lengths += [plen / c] * c
            young += [pE] * c
            rho += [prho] * c
            mpl += [pm] * c
        n = t.n_segments
        length = np.tile(np.array(lengths), n)
        node = np.concatenate([[0.0], np.cumsum(length)])
        # pin the segment boundaries exactly (the cumulative sum drifts by ulps)
        node[E::E] = dl * np.arange(1, n + 1)
        return RodMesh(
            node=node,
            length=np.diff(node),
            young=np.tile(np.array(young), n),
            density=np.tile(np.array(rho), n),
            segment=np.repeat(np.arange(n), E),
            moment_per_length=np.tile(np.array(mpl), n),
            elements_per_segment=E,
        )


@lru_cache(maxsize=64)
def _mesh(tentacle: Tentacle, elements_per_segment: int) -> RodMesh:
    return RodMesh.build(tentacle, elements_per_segment)


def _check_elements(tentacle: Tentacle, elements_per_segment: int) -> None:
    if (
        not isinstance(elements_per_segment, int | np.integer)
        or isinstance(elements_per_segment, bool)
        or not 2 <= elements_per_segment <= MAX_ELEMENTS_PER_SEGMENT
    ):
        raise ProblemError(
            f"elements_per_segment must be an integer in 2..{MAX_ELEMENTS_PER_SEGMENT}, "
            f"got {elements_per_segment!r}",
            ("rod", "elements_per_segment"),
        )
    if tentacle.n_segments * elements_per_segment > MAX_ELEMENTS:
        raise ProblemError(
            f"n_segments * elements_per_segment must not exceed {MAX_ELEMENTS}",
            ("rod", "elements_per_segment"),
        )


def _suffix_sum(a: FloatArray) -> FloatArray:
    """s_i = sum_{l >= i} a_l along axis 0 (T^T a)."""
    return np.cumsum(a[::-1], axis=0)[::-1]


def _congruence_T(A: FloatArray) -> FloatArray:
    """T^T A T for T lower-triangular ones: the theta-space -> q-space Hessian map."""
    return _suffix_sum(_suffix_sum(A).T).T


# --------------------------------------------------------------------------- Hessians
@dataclass(slots=True)
class _Hessian:
    """Hessian in theta: tridiagonal (diag, off) or dense (dipole interaction)."""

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
        """H^{-1} rhs by Cholesky, or None if H is not positive definite."""
        try:
            if self.dense is not None:
                c = sla.cho_factor(self.dense, check_finite=False)
                return sla.cho_solve(c, rhs, check_finite=False)
            if len(self.diag) == 1:
                return rhs / self.diag if self.diag[0] > 0.0 else None
            ab = np.empty((2, len(self.diag)))
            ab[0, 0] = 0.0
            ab[0, 1:] = self.off
            ab[1] = self.diag
            return sla.solveh_banded(ab, rhs, check_finite=False)
        except (np.linalg.LinAlgError, sla.LinAlgError):
            return None

    def lowest(self) -> tuple[float, FloatArray]:
        """Smallest eigenvalue and its unit eigenvector (in theta)."""
        if self.dense is not None:
            w, V = sla.eigh(self.dense, subset_by_index=[0, 0])
            return float(w[0]), V[:, 0]
        if len(self.diag) == 1:
            return float(self.diag[0]), np.ones(1)
        w, V = sla.eigh_tridiagonal(self.diag, self.off, select="i", select_range=(0, 0))
        return float(w[0]), V[:, 0]

    def shifted(self, shift: float) -> _Hessian:
        if self.dense is not None:
            return _Hessian(self.diag, self.off, self.dense + shift * np.eye(len(self.diag)))
        return _Hessian(self.diag + shift, self.off)


# --------------------------------------------------------------------------- step model
class RodStepModel:
    """The rod with a length ``length`` [m] of material outside the introducer.

    Parameters
    ----------
    tentacle, environment : as in model.py (segment 1 = tip, e_ins, gravity)
    length : float [m]
        Material in the plane, ``0 < length <= n_segments * segment_length``; ``k * dl`` is
        insertion step k. When ``length`` ends inside a material element, that element
        enters shortened (lengths below 1e-6 of an element are dropped: the clamp would make
        the problem ill-conditioned for a sub-nanometre piece of material).
    elements_per_segment : int, >= 2
    dipole_interaction : bool
        Include the magnetic dipole-dipole energy between the magnetic parts of different
        segments (_rod_dipole.py); the Hessian becomes dense.

    Attributes (position-indexed, 0 = at the insertion point, N = n_elements)
    ----------
    h (N,) [m] element lengths; young (N,) [Pa]; mass (N,) [kg]; fraction (N,) [-] share of
    the element's segment moment; segment (N,) 0-based; stiffness (N,) [N m/rad] joint
    springs k_j; lever (N,) [kg m] gravity levers w_j; material (N,) material element index.

    The q-space methods (energy, gradient, hessian, design_jacobians) mirror
    model.StepModel, with the element relative angles as joint angles; the theta_* methods
    are the same quantities in absolute angles.
    """

    def __init__(
        self,
        tentacle: Tentacle,
        environment: Environment,
        length: float,
        *,
        elements_per_segment: int = DEFAULT_ELEMENTS_PER_SEGMENT,
        dipole_interaction: bool = False,
    ) -> None:
        _check_elements(tentacle, elements_per_segment)
        total = tentacle.n_segments * tentacle.segment_length
        if not (math.isfinite(length) and 0.0 < length <= total * (1.0 + 1e-12)):
            raise ProblemError(f"rod length {length!r} m outside (0, {total}] m", ("rod", "length"))
        if dipole_interaction and tentacle.magnetic_length >= tentacle.segment_length * (1 - 1e-12):
            raise ProblemError(
                "dipole_interaction needs plain silicone between the magnetic parts "
                "(magnetic_length < segment_length): for touching parts the point-dipole sum "
                "diverges as the elements shrink",
                ("rod", "dipole_interaction"),
            )
        mesh = _mesh(tentacle, int(elements_per_segment))
        self.tentacle = tentacle
        self.environment = environment
        self.mesh = mesh
        self.length = float(min(length, total))
        self.dipole_interaction = bool(dipole_interaction)
        node = mesh.node
        h_min = float(mesh.length.min())
        # elements fully out, then the partly emerged one (if not negligible)
        n_full = int(np.searchsorted(node, self.length + 1e-9 * h_min, side="right")) - 1
        n_full = min(n_full, len(mesh.length))
        h_mat = mesh.length[:n_full].copy()
        rest = self.length - node[n_full]
        if n_full < len(mesh.length) and rest > 1e-6 * mesh.length[n_full]:
            h_mat = np.append(h_mat, rest)
        N = len(h_mat)
        if N == 0:
            raise ProblemError(
                f"rod length {length!r} m is shorter than any element", ("rod", "length")
            )
        m_idx = N - 1 - np.arange(N)  # material element at position j
        self.n_elements = N
        self.material = m_idx
        self.h = h_mat[m_idx]
        self.young = mesh.young[m_idx]
        self.segment = mesh.segment[m_idx]
        self.mass = tentacle.area * mesh.density[m_idx] * self.h
        self.fraction = mesh.moment_per_length[m_idx] * self.h
        EI = self.young * tentacle.second_moment
        compliance = self.h / (2.0 * EI)
        compliance[1:] += self.h[:-1] / (2.0 * EI[:-1])  # proximal neighbour of joint j is j-1
        self.stiffness = 1.0 / compliance
        self.lever = self.h * (_suffix_sum(self.mass) - 0.5 * self.mass)
        self.g = environment.g
        self.e_ins = environment.e_ins
        self.k_ref = tentacle.reference_stiffness
        self._dipole: tuple[int, DipoleTerm] | None = None

    @staticmethod
    def at_step(
        tentacle: Tentacle,
        environment: Environment,
        step: int,
        *,
        elements_per_segment: int = DEFAULT_ELEMENTS_PER_SEGMENT,
        dipole_interaction: bool = False,
    ) -> RodStepModel:
        """The rod at insertion step k (1-based): ``length = k * segment_length``."""
        if not (isinstance(step, int | np.integer) and 1 <= step <= tentacle.n_segments):
            raise ProblemError(f"step {step!r} outside 1..{tentacle.n_segments}", ("rod", "step"))
        return RodStepModel(
            tentacle,
            environment,
            step * tentacle.segment_length,
            elements_per_segment=elements_per_segment,
            dipole_interaction=dipole_interaction,
        )

    # ------------------------------------------------------------------ building blocks
    def _mu(self, mu: FloatArray) -> FloatArray:
        mu = np.asarray(mu, dtype=np.float64)
        n = self.tentacle.n_segments
        if mu.shape != (n, 2) or not np.all(np.isfinite(mu)):
            raise ProblemError(
                f"magnetization must be finite with shape ({n}, 2)", ("magnetization",)
            )
        return mu

    def body_moments(self, mu: FloatArray) -> FloatArray:
        """b_j = fraction_j mu_{segment(j)}, (N, 2) [A m^2], body frame."""
        return self.fraction[:, None] * self._mu(mu)[self.segment]

    def load_coefficients(self, mu: FloatArray, B: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(alpha, beta) (N,) [N m]: e_j(theta) = -(alpha_j cos theta_j + beta_j sin theta_j)."""
        b = self.body_moments(mu)
        B = np.asarray(B, dtype=np.float64)
        if B.shape != (2,) or not np.all(np.isfinite(B)):
            raise ProblemError("field must be two finite numbers [T]", ("fields",))
        e, g = self.e_ins, self.g
        alpha = b @ B + self.lever * float(e @ g)
        beta = cross2(b, B) + self.lever * float(cross2(e, g))
        return alpha, beta

    def kinematics(self, theta: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Unit directions d (N, 2) and node positions p (N+1, 2) [m], p[0] = 0, p[N] the tip."""
        c, s = np.cos(theta), np.sin(theta)
        e = self.e_ins
        d = np.stack([c * e[0] - s * e[1], s * e[0] + c * e[1]], -1)
        p = np.zeros((len(theta) + 1, 2))
        np.cumsum(self.h[:, None] * d, axis=0, out=p[1:])
        return d, p

    def _dipole_term(self, mu: FloatArray) -> DipoleTerm:
        key = hash(np.asarray(mu, dtype=np.float64).tobytes())
        if self._dipole is None or self._dipole[0] != key:
            self._dipole = (key, DipoleTerm(self.h, self.body_moments(mu), self.segment))
        return self._dipole[1]

    def _energy_gradient(
        self, theta: FloatArray, alpha: FloatArray, beta: FloatArray, dipole: DipoleTerm | None
    ) -> tuple[float, FloatArray]:
        """U [J] and dU/dtheta (N,) [N m] (no Hessian: line-search trials and residuals)."""
        c, s = np.cos(theta), np.sin(theta)
        q = np.diff(theta, prepend=0.0)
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

    def _evaluate(
        self, theta: FloatArray, alpha: FloatArray, beta: FloatArray, dipole: DipoleTerm | None
    ) -> tuple[float, FloatArray, _Hessian]:
        """U [J], dU/dtheta (N,) [N m] and the theta-space Hessian [N m/rad].

        H_theta = bending (tridiagonal: k_j + k_{j+1} on the diagonal, -k_{j+1} beside it)
        + diag(alpha_j cos theta_j + beta_j sin theta_j) (+ the dense dipole Hessian).
        """
        c, s = np.cos(theta), np.sin(theta)
        q = np.diff(theta, prepend=0.0)
        k = self.stiffness
        kq = k * q
        U = 0.5 * float(kq @ q) - float(alpha @ c + beta @ s)
        g = alpha * s - beta * c
        g += kq
        g[:-1] -= kq[1:]
        diag = alpha * c + beta * s + k
        diag[:-1] += k[1:]
        H = _Hessian(diag, -k[1:])
        if dipole is not None:
            d, p = self.kinematics(theta)
            Ud, gd, Hd = dipole.evaluate(theta, d, p, hessian=True)
            U += Ud
            g += gd
            if Hd is not None:
                H.dense = H.full() + Hd
        return U, g, H

    # ------------------------------------------------------------------ theta-space API
    def theta_energy(self, theta: FloatArray, mu: FloatArray, B: FloatArray) -> float:
        """U(theta) [J] for magnetisation mu (n, 2) [A m^2] and field B (2,) [T]."""
        alpha, beta = self.load_coefficients(mu, B)
        dip = self._dipole_term(mu) if self.dipole_interaction else None
        return self._energy_gradient(self._theta(theta), alpha, beta, dip)[0]

    def theta_gradient(self, theta: FloatArray, mu: FloatArray, B: FloatArray) -> FloatArray:
        """dU/dtheta (N,) [N m]."""
        alpha, beta = self.load_coefficients(mu, B)
        dip = self._dipole_term(mu) if self.dipole_interaction else None
        return self._energy_gradient(self._theta(theta), alpha, beta, dip)[1]

    def theta_hessian(self, theta: FloatArray, mu: FloatArray, B: FloatArray) -> FloatArray:
        """d^2U/dtheta^2 (N, N) [N m/rad], dense (tridiagonal without dipole interaction)."""
        alpha, beta = self.load_coefficients(mu, B)
        dip = self._dipole_term(mu) if self.dipole_interaction else None
        return self._evaluate(self._theta(theta), alpha, beta, dip)[2].full()

    def _theta(self, theta: FloatArray) -> FloatArray:
        theta = np.asarray(theta, dtype=np.float64)
        if theta.shape != (self.n_elements,) or not np.all(np.isfinite(theta)):
            raise ProblemError(
                f"angles must be finite with shape ({self.n_elements},)", ("rod", "angles")
            )
        return theta

    # ------------------------------------------------------------------ q-space API
    def energy(self, q: FloatArray, mu: FloatArray, B: FloatArray) -> float:
        """U(q) [J]; q (N,) [rad] element relative angles (the rod's joint angles)."""
        return self.theta_energy(np.cumsum(self._theta(q)), mu, B)

    def gradient(self, q: FloatArray, mu: FloatArray, B: FloatArray) -> FloatArray:
        """dU/dq (N,) [N m] = T^T dU/dtheta: joint torque residual, zero at equilibrium."""
        return _suffix_sum(self.theta_gradient(np.cumsum(self._theta(q)), mu, B))

    def hessian(self, q: FloatArray, mu: FloatArray, B: FloatArray) -> FloatArray:
        """d^2U/dq^2 (N, N) [N m/rad] = T^T H_theta T."""
        return _congruence_T(self.theta_hessian(np.cumsum(self._theta(q)), mu, B))

    def gradient_and_hessian(
        self, q: FloatArray, mu: FloatArray, B: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        alpha, beta = self.load_coefficients(mu, B)
        dip = self._dipole_term(mu) if self.dipole_interaction else None
        _, g, H = self._evaluate(np.cumsum(self._theta(q)), alpha, beta, dip)
        return _suffix_sum(g), _congruence_T(H.full())

    def points(self, q: FloatArray) -> FloatArray:
        """Node positions (N+1, 2) [m] from the insertion point to the tip."""
        return self.kinematics(np.cumsum(self._theta(q)))[1]

    def design_jacobians(
        self, q: FloatArray, mu: FloatArray, B: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Jacobians of the residual dU/dq and of the theta-curvatures w.r.t. mu and B.

        Same layout as model.StepModel.design_jacobians (for SCP linearisation):
        dr_dmu (N, n, 2) [N m per A m^2], dr_dB (N, 2) [N m/T], dh_dmu (N, n, 2), dh_dB (N, 2),
        with h_j = (R(theta_j) b_j) . B + w_j g . d_j the load part of the theta-Hessian's
        diagonal. The field terms are bilinear in (mu, B); the dipole-dipole energy is
        quadratic in mu and not part of this linearisation, so it is refused.

        Raises
        ------
        ProblemError
            With ``dipole_interaction``.
        """
        if self.dipole_interaction:
            raise ProblemError(
                "design_jacobians covers the field-linear model; build the model without "
                "dipole_interaction to linearise",
                ("rod", "dipole_interaction"),
            )
        mu = self._mu(mu)
        theta = np.cumsum(self._theta(q))
        B = np.asarray(B, dtype=np.float64)
        c, s = np.cos(theta), np.sin(theta)
        f = self.fraction
        # torque of element j: t_j = (R_j b_j) x B = perp(b_j) . (R_j^T B) = -b_j . R_j^T perp(B)
        # (R commutes with perp), and the diagonal load curvature h_j = b_j . R_j^T B
        RtB = np.stack([c * B[0] + s * B[1], -s * B[0] + c * B[1]], -1)  # R(theta)^T B
        Bp = np.array([-B[1], B[0]])  # perp(B)
        RtBp = np.stack([c * Bp[0] + s * Bp[1], -s * Bp[0] + c * Bp[1]], -1)  # R^T perp(B)
        dt_db = -RtBp  # (N, 2) d t_j / d b_j
        dh_db = RtB
        n = self.tentacle.n_segments
        N = self.n_elements
        onehot = np.zeros((N, n))
        onehot[np.arange(N), self.segment] = 1.0
        dt_dmu = onehot[:, :, None] * (f[:, None] * dt_db)[:, None, :]
        dh_dmu = onehot[:, :, None] * (f[:, None] * dh_db)[:, None, :]
        b = self.body_moments(mu)
        Rb = np.stack([c * b[:, 0] - s * b[:, 1], s * b[:, 0] + c * b[:, 1]], -1)
        dt_dB = np.stack([-Rb[:, 1], Rb[:, 0]], -1)  # t = perp(R b) . B
        # residual r = K q + T^T G with G = -t - (gravity, no mu/B): minus suffix sums
        return -_suffix_sum(dt_dmu), -_suffix_sum(dt_dB), dh_dmu, Rb

    # ------------------------------------------------------------------ equilibria
    def minimize(
        self,
        q0: FloatArray,
        mu: FloatArray,
        B: FloatArray,
        options: RodOptions | None = None,
    ) -> RodEquilibrium:
        """The energy minimum reached by descent from q0 (Newton, line search, see _minimize)."""
        opts = options or DEFAULT_ROD_OPTIONS
        alpha, beta = self.load_coefficients(mu, B)
        dip = self._dipole_term(mu) if self.dipole_interaction else None
        eq = _minimize(self, np.cumsum(self._theta(q0)), alpha, beta, dip, opts)
        return eq

    def min_hessian_eigenvalue(self, q: FloatArray, mu: FloatArray, B: FloatArray) -> float:
        """Smallest eigenvalue of d^2U/dq^2 [N m/rad] (what Shape reports)."""
        alpha, beta = self.load_coefficients(mu, B)
        dip = self._dipole_term(mu) if self.dipole_interaction else None
        return _min_eig_q(self._evaluate(np.cumsum(self._theta(q)), alpha, beta, dip)[2])

    def stability_margin(self, q: FloatArray, mu: FloatArray, B: FloatArray) -> float:
        """Mesh-independent stability margin [-]: min over v of (v^T H v) / (v^T K v).

        K is the bending part of the Hessian (the unloaded rod), so the margin is 1 for an
        unloaded rod, 0 at neutral stability and negative when unstable; unlike the raw
        eigenvalue (which grows like 1/h for a stiff chain) it converges as elements refine:
        it is the Rayleigh quotient int(EI v'^2 + h v^2) / int(EI v'^2) of the continuum.
        """
        H = self.hessian(q, mu, B)
        r = 1.0 / np.sqrt(self.stiffness)  # K = diag(k) in q: symmetric scaling K^-1/2 H K^-1/2
        return float(np.linalg.eigvalsh(H * r[:, None] * r[None, :])[0])


def _min_eig_q(H: _Hessian) -> float:
    """lambda_min [N m/rad] of the q-space Hessian T^T H_theta T.

    Its spectrum clusters around the joint stiffnesses k_j (in q the Hessian is K plus a
    small load term), which defeats Lanczos; so: dense eigvalsh up to _DENSE_EIG_LIMIT
    elements, and above it bisection by Sturm counts on the equivalent tridiagonal pencil
    (no dipole term), with a dense fallback.
    """
    N = len(H.diag)
    if N <= _DENSE_EIG_LIMIT or H.dense is not None:
        return float(np.linalg.eigvalsh(_congruence_T(H.full()))[0])
    return _min_eig_pencil(H.diag, H.off)


def _min_eig_pencil(a: FloatArray, b: FloatArray, shifts: int = 255) -> float:
    """Smallest eigenvalue of the pencil (A, M): A tridiagonal (a, b), M = D^T D.

    T^T A T v = lambda v is A w = lambda (D^T D) w with w = T v (D = T^{-1}, the difference
    matrix), and D^T D is tridiagonal (2 on the diagonal, 1 at the tip, -1 beside it). By
    Sylvester's law of inertia the number of eigenvalues below sigma is the number of
    negative pivots of the LDL^T factorisation of A - sigma D^T D: an O(N) recurrence,
    evaluated here for `shifts` values of sigma at once (multisection).
    """
    N = len(a)
    m = np.full(N, 2.0)
    m[-1] = 1.0
    # bracket: the smallest diagonal entry of T^T A T bounds lambda_min from above; below,
    # lambda_min(A) / lambda_max(D^T D) (>= lambda_min(A) / 4) or lambda_min(A) * N^2 if < 0
    Hq_diag = _suffix_sum(a + np.concatenate([2.0 * b, [0.0]]))  # (T^T A T)_ii
    hi = float(Hq_diag.min())
    gersh = float(
        np.min(a - np.abs(np.concatenate([[0.0], b])) - np.abs(np.concatenate([b, [0.0]])))
    )
    lo = gersh / 4.0 if gersh > 0 else gersh * (N + 1) ** 2
    lo = min(lo, hi - abs(hi) - 1e-300)

    def count_below(sig: FloatArray) -> NDArray[np.int64]:
        diag = a[:, None] - m[:, None] * sig[None, :]  # (N, S) diagonal of A - sigma M
        off2 = (b[:, None] + sig[None, :]) ** 2  # its off-diagonal (M_{i-1,i} = -1), squared
        d = diag[0].copy()
        cnt = (d < 0).astype(np.int64)
        for i in range(1, N):
            d[d == 0.0] = 1e-300  # a zero pivot: sigma hit an eigenvalue of a leading block
            d = diag[i] - off2[i - 1] / d
            cnt += d < 0
        return cnt

    for _ in range(30):
        if hi - lo <= 1e-13 * max(abs(hi), abs(lo)):
            break
        sig = np.linspace(lo, hi, shifts + 2)[1:-1]
        below = count_below(sig)
        k = int(np.searchsorted(below >= 1, True))  # first shift with an eigenvalue below
        lo = float(sig[k - 1]) if k > 0 else lo
        hi = float(sig[k]) if k < shifts else hi
    return 0.5 * (lo + hi)


# --------------------------------------------------------------------------- solver
@dataclass(frozen=True, slots=True, kw_only=True)
class RodOptions:
    """Tolerances and caps of the rod solver (defaults suit every problem in this project).

    gradient_tol [-]: Newton stops when ||dU/dq||_inf <= gradient_tol * k_ref (k_ref = the
        tentacle's reference joint stiffness E I / dl), or when a positive-definite Newton
        step is below step_tol [rad].
    max_newton: Newton iterations per equilibrium solve (then returned as not converged).
    max_step [rad]: largest angle change one Newton step may make.
    max_predicted_step [rad]: largest angle change a field-ramp predictor may predict.
    corrector_tol [rad]: a corrected point this far from the prediction is another branch.
    push_per_segment: push-out increments per segment (whole elements each, at least one).
    push_tol [rad]: the corrector bound for one push-out increment (zeroth-order predictor).
    max_push_refinement: an increment is halved up to max_push_refinement times before a
        lost branch counts as a snap-through.
    min_ramp_step [-]: below this share of the ramp a lost branch counts as a snap-through.
    max_continuation_steps: cap on accepted + rejected continuation steps per insertion step
        (pooled over the run: n_segments times this in all); once spent, every remaining step
        is relaxed once and reported as not converged.
    stability_tol [-]: stable means lambda_min(d^2U/dq^2) > stability_tol * k_ref.
    """

    gradient_tol: float = 1e-11
    step_tol: float = 1e-12
    max_newton: int = 60
    max_step: float = 0.5
    max_predicted_step: float = 0.15
    corrector_tol: float = 0.02
    push_per_segment: int = 16
    push_tol: float = 0.05
    max_push_refinement: int = 6
    min_ramp_step: float = 1.0 / 1024.0
    max_continuation_steps: int = 20_000
    stability_tol: float = 1e-9


DEFAULT_ROD_OPTIONS = RodOptions()


@dataclass(slots=True)
class RodEquilibrium:
    """A solver outcome at one rod layout: theta (N,) [rad] absolute angles, the q-space
    gradient norm [N m], whether Newton converged, whether the theta-Hessian is positive
    definite there, and the Newton iterations spent."""

    theta: FloatArray
    gradient_norm: float
    converged: bool
    positive_definite: bool
    iterations: int
    energy: float
    hessian: _Hessian

    @property
    def q(self) -> FloatArray:
        return np.diff(self.theta, prepend=0.0)


def _minimize(
    model: RodStepModel,
    theta0: FloatArray,
    alpha: FloatArray,
    beta: FloatArray,
    dipole: DipoleTerm | None,
    opts: RodOptions,
) -> RodEquilibrium:
    """Local minimum of U by descent from theta0: modified Newton with Armijo backtracking.

    The Newton system is solved in theta (tridiagonal: O(N)); convergence is judged on the
    q-space gradient (the joint torques, as forward.py). Where the Hessian is not positive
    definite it is shifted past its lowest eigenvalue, and at a saddle (tiny gradient) the
    step follows the negative-curvature direction downhill, as a perturbed real rod would.
    Never loops: at most opts.max_newton iterations, then ``converged=False``.
    """
    tol = opts.gradient_tol * model.k_ref
    theta = np.array(theta0, dtype=np.float64)
    U, g, H = model._evaluate(theta, alpha, beta, dipole)
    scale = float(np.mean(model.stiffness))
    converged = False
    pd = False
    it = 0
    for it in range(1, opts.max_newton + 1):  # noqa: B007  (it is reported)
        gq = _suffix_sum(g)
        gn = float(np.max(np.abs(gq)))
        p = H.solve(-g)
        pd = p is not None
        if pd and gn <= tol:
            converged = True
            break
        if p is None:
            lam, v = H.lowest()
            p = H.shifted(-lam + 1e-3 * scale).solve(-g)
            if p is None:  # numerically indefinite after the shift: plain gradient step
                p = -g / scale
            if gn <= 1e3 * tol:
                p = p + (0.1 if float(g @ v) <= 0.0 else -0.1) * v / float(np.max(np.abs(v)))
        pn = float(np.max(np.abs(p)))
        if pn > opts.max_step:
            p *= opts.max_step / pn
            pn = opts.max_step
        slope = float(g @ p)
        alpha_ls = 1.0
        accepted = False
        for _ls in range(40):
            th_try = theta + alpha_ls * p
            U_try, g_try, H_try = model._evaluate(th_try, alpha, beta, dipole)
            # Armijo, or (near the floor of double precision) no increase beyond roundoff
            if U_try <= U + 1e-4 * alpha_ls * min(slope, 0.0) or (
                gn <= 1e3 * tol and U_try <= U + 1e-13 * (abs(U) + scale)
            ):
                accepted = True
                break
            alpha_ls *= 0.5
        if not accepted:
            break  # no decrease possible at double precision
        theta, U, g, H = th_try, U_try, g_try, H_try
        if pd and pn * alpha_ls <= opts.step_tol:
            pd = H.solve(-g) is not None
            converged = pd
            break
    gq = _suffix_sum(g)
    gn = float(np.max(np.abs(gq)))
    if not converged:
        pd = H.solve(-g) is not None
        converged = pd and gn <= 1e3 * tol
    return RodEquilibrium(
        theta=theta,
        gradient_norm=gn,
        converged=converged,
        positive_definite=pd,
        iterations=it,
        energy=U,
        hessian=H,
    )


# --------------------------------------------------------------------------- insertion
@dataclass(frozen=True, slots=True, kw_only=True)
class RodSimulation:
    """Outcome of rod_insertion: the shapes plus what the solver went through.

    shapes: one Shape per insertion step (see rod_simulate); converged (n,) per step: the
    final equilibrium of the step met the Newton tolerance; newton_iterations and
    continuation_steps: totals; elements_per_segment used.
    """

    shapes: tuple[Shape, ...]
    converged: tuple[bool, ...]
    newton_iterations: int
    continuation_steps: int
    elements_per_segment: int

    @property
    def success(self) -> bool:
        return all(self.converged)


class _Counter:
    def __init__(self, cap: int) -> None:
        self.cap = cap
        self.steps = 0
        self.newton = 0

    def spend(self, eq: RodEquilibrium) -> RodEquilibrium:
        self.steps += 1
        self.newton += eq.iterations
        return eq

    @property
    def exhausted(self) -> bool:
        return self.steps >= self.cap


def _obstacles(obstacles: object) -> tuple[ObstacleLike, ...]:
    """The obstacles as solvers.path types (walls as they are; anything with ``.center`` and
    ``.radius`` as a circle), or ProblemError naming the offending one."""
    out: list[ObstacleLike] = []
    for i, o in enumerate(tuple(obstacles)):  # type: ignore[call-overload]
        if isinstance(o, Wall | Obstacle):
            out.append(o)
            continue
        try:
            c = np.asarray(o.center, dtype=np.float64)
            out.append(Obstacle(center=(float(c[0]), float(c[1])), radius=float(o.radius)))
        except ProblemError as exc:
            raise ProblemError(str(exc), ("obstacles", i)) from exc
        except (AttributeError, TypeError, ValueError, IndexError) as exc:
            raise ProblemError(
                "an obstacle needs .center (2,) [m] and .radius [m]", ("obstacles", i)
            ) from exc
    return tuple(out)


class _Insertion:
    """The follow-the-leader continuation of one rod_insertion call."""

    def __init__(
        self,
        tentacle: Tentacle,
        environment: Environment,
        mu: FloatArray,
        E: int,
        dipole: bool,
        opts: RodOptions,
    ) -> None:
        self.t, self.env, self.mu, self.E, self.dipole, self.opts = (
            tentacle,
            environment,
            mu,
            E,
            dipole,
            opts,
        )
        self.count = _Counter(opts.max_continuation_steps * tentacle.n_segments)

    def model(self, length: float) -> RodStepModel:
        return RodStepModel(
            self.t, self.env, length, elements_per_segment=self.E, dipole_interaction=self.dipole
        )

    def solve(self, m: RodStepModel, theta0: FloatArray, B: FloatArray) -> RodEquilibrium:
        alpha, beta = m.load_coefficients(self.mu, B)
        dip = m._dipole_term(self.mu) if self.dipole else None
        return self.count.spend(_minimize(m, theta0, alpha, beta, dip, self.opts))

    def gradient(self, m: RodStepModel, theta: FloatArray, B: FloatArray) -> FloatArray:
        alpha, beta = m.load_coefficients(self.mu, B)
        dip = m._dipole_term(self.mu) if self.dipole else None
        return m._energy_gradient(theta, alpha, beta, dip)[1]

    def _escape_saddle(self, m: RodStepModel, eq: RodEquilibrium, B: FloatArray) -> RodEquilibrium:
        """From an equilibrium that is not a minimum, descend along the softest mode."""
        _, v = eq.hessian.lowest()
        v = v / float(np.max(np.abs(v)))
        # deterministic: try both ways, keep a minimum (positive definite) of lower energy
        trials = [self.solve(m, eq.theta + sign * 0.05 * v, B) for sign in (1.0, -1.0)]
        return max(trials, key=lambda tr: (tr.positive_definite, -tr.energy))

    def push(
        self, theta: FloatArray, length_from: float, length_to: float, B: FloatArray
    ) -> tuple[RodEquilibrium, bool]:
        """Grow the outside length from length_from to length_to [m] under the field B.

        The emerging material is straight along e_ins at the insertion point; the rest keeps
        its absolute angles (it is carried distally). The growth is adaptive: an increment
        whose relaxed state lies further than push_tol from its start (or is not a minimum)
        is halved, down to (length_to - length_from) / 2**max_push_refinement; a jump that
        survives the finest increment is a lost branch, a snap-through, and the rod takes the
        minimum that descent finds. Returns (equilibrium at length_to, snapped).
        """
        opts = self.opts
        span = length_to - length_from
        min_piece = span / 2**opts.max_push_refinement
        ell, piece = length_from, span
        th = theta
        snapped = False
        eq: RodEquilibrium | None = None
        while ell < length_to and not self.count.exhausted:
            piece = min(piece, length_to - ell)
            # land exactly on length_to (no sliver of an element left for the next push)
            target = length_to if length_to - (ell + piece) < 1e-3 * min_piece else ell + piece
            m = self.model(target)
            start = np.concatenate([np.zeros(m.n_elements - len(th)), th])
            trial = self.solve(m, start, B)
            if (
                trial.converged
                and trial.positive_definite
                and float(np.max(np.abs(trial.theta - start))) <= opts.push_tol
            ):
                eq, th, ell = trial, trial.theta, target
                piece = 2.0 * piece
                continue
            if piece > min_piece * 1.0001:
                piece *= 0.5
                continue
            # the tracked branch ended inside the finest increment: the rod jumps
            snapped = True
            if not trial.positive_definite:
                trial = self._escape_saddle(m, trial, B)
            eq, th, ell = trial, trial.theta, target
            piece = span
        if eq is None or ell < length_to:  # budget spent: relax once at the full length
            m = self.model(length_to)
            eq = self.solve(m, np.concatenate([np.zeros(m.n_elements - len(th)), th]), B)
        return eq, snapped

    def ramp(
        self, m: RodStepModel, eq: RodEquilibrium, B_from: FloatArray, B_to: FloatArray
    ) -> tuple[RodEquilibrium, bool]:
        """Track the equilibrium while B moves linearly from B_from to B_to.

        Predictor: the tangent dtheta/ds = -H^{-1} d(dU/dtheta)/ds, capped at
        max_predicted_step; corrector: energy descent from the prediction, rejected (and the
        step halved) when it lands further than corrector_tol from the prediction or not on
        a minimum. Below min_ramp_step the branch is lost: the rod snaps to the minimum that
        descent finds. Returns (equilibrium at B_to, snapped).
        """
        opts = self.opts
        dB = np.asarray(B_to, dtype=np.float64) - np.asarray(B_from, dtype=np.float64)
        if not np.any(dB):
            return eq, False
        b = m.body_moments(self.mu)
        d_alpha = b @ dB  # the load coefficients are linear in B
        d_beta = cross2(b, dB)
        s, ds = 0.0, 1.0
        snapped = False
        while s < 1.0 and not self.count.exhausted:
            ds = min(ds, 1.0 - s)
            c, sn = np.cos(eq.theta), np.sin(eq.theta)
            dg_ds = d_alpha * sn - d_beta * c  # d(dU/dtheta)/ds at fixed theta
            tangent = eq.hessian.solve(-dg_ds) if eq.positive_definite else None
            if tangent is not None:
                tn = float(np.max(np.abs(tangent)))
                if tn * ds > opts.max_predicted_step:
                    ds = min(max(opts.max_predicted_step / tn, opts.min_ramp_step), 1.0 - s)
                pred = eq.theta + ds * tangent
            else:
                pred = eq.theta
            B_new = B_from + (s + ds) * dB
            trial = self.solve(m, pred, B_new)
            if (
                trial.converged
                and trial.positive_definite
                and float(np.max(np.abs(trial.theta - pred))) <= opts.corrector_tol
            ):
                eq, s = trial, s + ds
                ds = min(2.0 * ds, 1.0)
                continue
            if ds > opts.min_ramp_step * 1.0001:
                ds *= 0.5
                continue
            # the tracked branch ended inside the smallest ramp step: the rod jumps
            snapped = True
            eq = self.solve(m, eq.theta, B_new)
            if not eq.positive_definite:
                eq = self._escape_saddle(m, eq, B_new)
            s += ds
            ds = 1.0
        if s < 1.0:  # budget spent mid-ramp: at least relax at the final field (not converged)
            eq = self.solve(m, eq.theta, np.asarray(B_to, dtype=np.float64))
        return eq, snapped


def rod_insertion(
    tentacle: Tentacle,
    environment: Environment,
    magnetization: FloatArray,
    fields: FloatArray,
    obstacles: object = (),
    *,
    elements_per_segment: int = DEFAULT_ELEMENTS_PER_SEGMENT,
    dipole_interaction: bool = False,
    options: RodOptions | None = None,
) -> RodSimulation:
    """Quasi-static follow-the-leader insertion of the rod, with solver diagnostics.

    See rod_simulate for the physics and the arguments. Never raises for a hard case:
    a step whose final Newton solve did not converge (or whose continuation budget ran out)
    is reported in ``converged``; its Shape carries the residual.
    """
    opts = options or DEFAULT_ROD_OPTIONS
    _check_elements(tentacle, elements_per_segment)
    mu, Bs = check_design_inputs(tentacle, magnetization, fields)
    if not isinstance(environment, Environment):
        raise ProblemError("environment must be a solvers.model.Environment", ("environment",))
    obstacle_set = _obstacles(obstacles)
    if dipole_interaction and tentacle.magnetic_length >= tentacle.segment_length * (1 - 1e-12):
        # same check as RodStepModel, before any work is done
        RodStepModel(tentacle, environment, tentacle.segment_length, dipole_interaction=True)
    E = int(elements_per_segment)
    run = _Insertion(tentacle, environment, mu, E, bool(dipole_interaction), opts)
    mesh = _mesh(tentacle, E)
    k_ref = tentacle.reference_stiffness
    shapes: list[Shape] = []
    converged: list[bool] = []
    theta = np.zeros(0)
    B_prev = np.zeros(2)  # the field is off before the first segment emerges (as forward.py)
    for step in range(1, tentacle.n_segments + 1):
        snapped = False
        eq: RodEquilibrium | None = None
        # push the segment out, a few elements at a time, under the previous field
        chunk = max(1, E // max(1, opts.push_per_segment))  # elements per push increment
        for e in range((step - 1) * E, step * E, chunk):
            e_end = min(e + chunk, step * E)
            eq, jumped = run.push(theta, float(mesh.node[e]), float(mesh.node[e_end]), B_prev)
            snapped |= jumped
            theta = eq.theta
        if eq is None:  # unreachable: E >= 2 elements per segment
            raise ProblemError("no elements in a segment", ("rod", "elements_per_segment"))
        m = run.model(step * tentacle.segment_length)
        eq, jumped = run.ramp(m, eq, B_prev, Bs[step - 1])
        snapped |= jumped
        theta = eq.theta
        B_prev = Bs[step - 1]
        q = eq.q
        _, points = m.kinematics(theta)
        lam = _min_eig_q(eq.hessian)
        min_c, contacts = clearance(points, tentacle.radius, obstacle_set)
        shapes.append(
            Shape(
                step=step,
                joint_angles=q,
                points=points,
                stable=bool(lam > opts.stability_tol * k_ref),
                min_hessian_eigenvalue=lam,
                snap_through=bool(snapped),
                min_clearance=min_c,
                contacts=contacts,
                residual_norm=float(np.linalg.norm(_suffix_sum(run.gradient(m, theta, B_prev)))),
            )
        )
        converged.append(bool(eq.converged and not run.count.exhausted))
    return RodSimulation(
        shapes=tuple(shapes),
        converged=tuple(converged),
        newton_iterations=run.count.newton,
        continuation_steps=run.count.steps,
        elements_per_segment=E,
    )


def rod_simulate(
    tentacle: Tentacle,
    environment: Environment,
    magnetization: FloatArray,
    fields: FloatArray,
    obstacles: object = (),
    *,
    elements_per_segment: int = DEFAULT_ELEMENTS_PER_SEGMENT,
    dipole_interaction: bool = False,
) -> tuple[Shape, ...]:
    """Equilibrium shapes of the continuum rod along the insertion, one per step k = 1..n.

    Parameters
    ----------
    tentacle : Tentacle
        Geometry and materials; every segment's plain and magnetic parts are resolved
        (``links_per_segment`` and ``stiffness_rule`` are rigid-link settings, ignored here).
    environment : Environment
        gravity [m/s^2] and e_ins.
    magnetization : (n, 2) [A m^2]
        mu_s in each segment's body frame, row 0 = segment 1 (tip), spread uniformly over
        the segment's magnetic part.
    fields : (n, 2) [T]
        B(k) in the world frame, row k-1 applied at step k.
    obstacles : iterable of objects with ``.center`` (2,) [m] and ``.radius`` [m]
        For clearances and contacts only (no contact mechanics).
    elements_per_segment : int
        Rod elements per segment (>= 2), shared between the plain and magnetic part by length.
    dipole_interaction : bool
        Add the dipole-dipole energy between the magnetic parts of different segments.

    Returns
    -------
    tuple of Shape, one per step, as forward.simulate reports them: joint_angles (N,) [rad]
    the element relative angles from the insertion point (N = k * elements_per_segment);
    points (N+1, 2) [m] the node positions from the insertion point to the tip; stable if
    the smallest eigenvalue of d^2U/dq^2 (min_hessian_eigenvalue [N m/rad]; its magnitude
    scales like 1/h with the elements, its sign is what compares with the rigid-link model;
    RodStepModel.stability_margin is the mesh-independent form) exceeds 1e-9 k_ref;
    snap_through if the tracked equilibrium was lost during the step's push-out or field
    ramp; min_clearance [m] and contacts (element positions, 1-based) to the obstacles,
    tentacle radius included; residual_norm [N m] ||dU/dq||_2.

    Raises
    ------
    ProblemError
        Wrong shapes, non-finite values, bad obstacles, element counts out of range.

    Notes
    -----
    Follow-the-leader by continuation: step k grows the outside length from (k-1) dl to
    k dl element by element under B(k-1) (B(0) = 0), then ramps the field to B(k). The
    solver never loops: Newton iterations and continuation steps are capped; use
    rod_insertion to see whether every step converged.
    """
    return rod_insertion(
        tentacle,
        environment,
        magnetization,
        fields,
        obstacles,
        elements_per_segment=elements_per_segment,
        dipole_interaction=dipole_interaction,
    ).shapes


def rod_points_at(shape: Shape, tentacle: Tentacle, arclengths: FloatArray) -> FloatArray:
    """Positions (M, 2) [m] on a rod shape at arclengths (M,) [m] from the insertion point.

    The elements are straight, so linear interpolation between the nodes is exact. Use it to
    compare with the rigid-link model: its link centres at step k sit at arclengths
    ``(j - 1/2) * dl / L``, j = 1..k L.

    Raises
    ------
    ProblemError
        Arclengths outside [0, k dl] (k = shape.step) or not finite.
    """
    s = np.asarray(arclengths, dtype=np.float64)
    pts = np.asarray(shape.points, dtype=np.float64)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    node_s = np.concatenate([[0.0], np.cumsum(seg)])
    total = shape.step * tentacle.segment_length
    if abs(node_s[-1] - total) > 1e-9 * total:
        raise ProblemError(
            f"the shape is {node_s[-1]} m long, not step * segment_length = {total} m",
            ("shape",),
        )
    if (
        s.ndim != 1
        or not np.all(np.isfinite(s))
        or np.any(s < -1e-12 * total)
        or np.any(s > total * (1 + 1e-12))
    ):
        raise ProblemError(
            f"arclengths must be finite, 1-D and within [0, {total}] m", ("arclengths",)
        )
    s = np.clip(s, 0.0, node_s[-1])
    return np.stack([np.interp(s, node_s, pts[:, 0]), np.interp(s, node_s, pts[:, 1])], -1)
