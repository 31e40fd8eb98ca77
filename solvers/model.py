"""The planar magneto-mechanical rigid-link model of a magnetic tentacle (DESIGN.md §1-2).

Conventions (SI throughout)
---------------------------
* The insertion point is the origin; ``e_ins`` is the insertion direction (default (0, -1)).
  Angles are counter-clockwise positive, absolute link angles ``theta`` are measured from
  ``e_ins``: the direction of link j is ``d_j = R(theta_j) e_ins``.
* Material segment ``s = 1`` is the tip (inserted first). At insertion step ``k`` there are
  ``k`` segments outside, i.e. ``N_k = k L`` links with ``L = links_per_segment``.
* Positions are counted from the insertion point: joint ``j`` sits at the proximal end of
  link ``j`` (joint 1 at the insertion point), ``q_j`` is a relative angle and
  ``theta_j = q_1 + ... + q_j``. Link position j at step k holds material link
  ``m = N_k - j`` (0-based, tip first), which belongs to segment ``s = m // L + 1``:
  with ``L = 1`` this is DESIGN.md's ``s = k - j + 1``.
* ``mu_s`` is given in the segment's body frame (equal to the world frame when the chain is
  straight), so at link position j the world moment is ``mubar_j = f_j R(theta_j) mu_s`` with
  ``f_j`` the fraction of the segment's magnetic material in that link.
* Energy at step k:  ``U(q) = 1/2 sum k_j q_j^2 - sum_j mubar_j . B - sum_j m_j g . c_j``;
  its gradient is the torque residual of DESIGN.md eq. (3) and is zero at an equilibrium.

The structure that makes everything cheap: with ``theta = T q`` (T lower-triangular ones),
the magnetic and gravity energies depend on each ``theta_l`` separately, so their Hessian
in theta is *diagonal*: ``h_l = mubar_l . B + w_l (g . d_l)`` with the gravity lever
``w_l = dl_link (M_{>l} + m_l / 2)``. Hence ``grad_q U = K q + T^T G`` and
``hess_q U = K + T^T diag(h) T``, i.e. ``H_ab = k_a delta_ab + sum_{l >= max(a,b)} h_l``.
Both ``G`` and ``h`` are bilinear in (mu, B), which the design solver exploits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from .errors import ProblemError

FloatArray = NDArray[np.float64]

MU0 = 4e-7 * math.pi  # [T m / A] vacuum permeability
MAX_SEGMENTS = 64  # above this the dense per-step algebra stops being interactive


def _rot(theta: FloatArray) -> FloatArray:
    """Rotation matrices R(theta), shape (..., 2, 2)."""
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def cross2(a: FloatArray, b: FloatArray) -> FloatArray:
    """z-component of a x b for planar vectors, broadcasting over leading axes."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def perp(a: FloatArray) -> FloatArray:
    """Rotate planar vectors by +90 degrees: (x, y) -> (-y, x). Note a x b = perp(a) . b."""
    return np.stack([-a[..., 1], a[..., 0]], -1)


class StiffnessRule(StrEnum):
    """How joint springs are assigned.

    ``paper``: every joint has ``k = E I / l`` of the link distal to it (DESIGN.md §2, with
    ``l = dl / L`` the link length): the paper's pseudo-rigid-body spring.
    ``consistent``: each joint carries the bending compliance of the rod between the link
    midpoints either side of it, ``1/k = l / (2 E_prox I) + l / (2 E_dist I)``; the clamp
    joint at the insertion point sees only the half link distal to it (``k = 2 E I / l``).
    This is the midpoint-rule discretisation of the elastica, converging to the rod as L grows.
    """

    PAPER = "paper"
    CONSISTENT = "consistent"


@dataclass(frozen=True, slots=True, kw_only=True)
class Material:
    """A silicone: Young modulus [Pa], density [kg/m^3]."""

    young_modulus: float
    density: float


@dataclass(frozen=True, slots=True, kw_only=True)
class Tentacle:
    """Geometry and materials of the tentacle; defaults are the paper's (PAPER.md §IV).

    Each segment of length ``segment_length`` [m] is ``magnetic_length`` [m] of magnetic
    silicone (remanence ``remanence`` [T]) and the rest plain silicone; the magnetic part is
    distal (towards the tip) when ``magnetic_distal``. The rigid-link model splits every
    segment into ``links_per_segment`` links; with one link the two parts are homogenised
    by length-weighted means (E = 74.5 kPa, rho = 1235 kg/m^3 for the defaults).
    """

    n_segments: int = 4
    segment_length: float = 0.014  # [m]
    radius: float = 0.001  # [m]
    links_per_segment: int = 1
    magnetic_length: float = 0.007  # [m]
    magnetic_distal: bool = True
    plain: Material = field(default_factory=lambda: Material(young_modulus=69e3, density=1070.0))
    magnetic: Material = field(default_factory=lambda: Material(young_modulus=80e3, density=1400.0))
    remanence: float = 0.107  # [T]
    stiffness_rule: StiffnessRule = StiffnessRule.PAPER

    def __post_init__(self) -> None:
        validate_tentacle(self)

    @property
    def area(self) -> float:
        """Cross-section [m^2]."""
        return math.pi * self.radius**2

    @property
    def second_moment(self) -> float:
        """Second moment of area I = pi r^4 / 4 [m^4]."""
        return math.pi * self.radius**4 / 4.0

    @property
    def moment_magnitude(self) -> float:
        """C = Br / mu0 * pi r^2 * l_mag [A m^2]: |mu_s| of every segment."""
        return self.remanence / MU0 * self.area * self.magnetic_length

    @property
    def link_length(self) -> float:
        """Rigid-link length dl / L [m]."""
        return self.segment_length / self.links_per_segment

    @property
    def n_links(self) -> int:
        return self.n_segments * self.links_per_segment

    @property
    def homogenised_young_modulus(self) -> float:
        """Length-weighted mean E of one segment [Pa]."""
        f = self.magnetic_length / self.segment_length
        return f * self.magnetic.young_modulus + (1 - f) * self.plain.young_modulus

    @property
    def reference_stiffness(self) -> float:
        """k = E_hom I / dl [N m / rad]: the paper's joint spring, used to scale residuals."""
        return self.homogenised_young_modulus * self.second_moment / self.segment_length

    @property
    def links(self) -> LinkTable:
        return _link_table(self)


def validate_tentacle(t: Tentacle) -> None:
    """Raise ProblemError for a tentacle that is not physical or not tractable."""
    loc = ("tentacle",)
    if not isinstance(t.n_segments, int) or t.n_segments < 1:
        raise ProblemError("n_segments must be a positive integer", (*loc, "n_segments"))
    if t.n_segments > MAX_SEGMENTS:
        raise ProblemError(
            f"n_segments = {t.n_segments} exceeds the limit of {MAX_SEGMENTS}",
            (*loc, "n_segments"),
        )
    if not isinstance(t.links_per_segment, int) or not 1 <= t.links_per_segment <= 16:
        raise ProblemError(
            "links_per_segment must be an integer in 1..16", (*loc, "links_per_segment")
        )
    for name in ("segment_length", "radius", "remanence"):
        v = getattr(t, name)
        if not (math.isfinite(v) and v > 0):
            raise ProblemError(f"{name} must be a positive finite number, got {v!r}", (*loc, name))
    if not (math.isfinite(t.magnetic_length) and 0 <= t.magnetic_length <= t.segment_length):
        raise ProblemError(
            "magnetic_length must lie in [0, segment_length]", (*loc, "magnetic_length")
        )
    if t.magnetic_length == 0:
        raise ProblemError(
            "magnetic_length must be positive: a segment without magnet cannot be steered",
            (*loc, "magnetic_length"),
        )
    for part in ("plain", "magnetic"):
        mat = getattr(t, part)
        for name in ("young_modulus", "density"):
            v = getattr(mat, name)
            if not (math.isfinite(v) and v > 0):
                raise ProblemError(
                    f"{part}.{name} must be a positive finite number", (*loc, part, name)
                )
    if t.n_links > 512:
        raise ProblemError(
            "n_segments * links_per_segment must not exceed 512", (*loc, "links_per_segment")
        )


@dataclass(frozen=True, slots=True)
class LinkTable:
    """Per material link (index m = 0 is the tip link, tip first): properties fixed to the material.

    segment : (N,) int   0-based segment index (segment s = segment + 1)
    young   : (N,) [Pa]  length-weighted E of the link
    mass    : (N,) [kg]
    fraction: (N,) [-]   share of its segment's magnetic moment carried by the link
    """

    segment: NDArray[np.int64]
    young: FloatArray
    mass: FloatArray
    fraction: FloatArray

    @staticmethod
    def build(t: Tentacle) -> LinkTable:
        n, L, dl, lm = t.n_segments, t.links_per_segment, t.segment_length, t.magnetic_length
        h = dl / L
        # magnetic interval measured from the segment's distal end
        mag_lo, mag_hi = (0.0, lm) if t.magnetic_distal else (dl - lm, dl)
        young, mass, frac = [], [], []
        for i in range(L):  # i = 0 is the distal-most link of the segment
            lo, hi = i * h, (i + 1) * h
            overlap = max(0.0, min(hi, mag_hi) - max(lo, mag_lo))
            a = overlap / h
            young.append(a * t.magnetic.young_modulus + (1 - a) * t.plain.young_modulus)
            mass.append(t.area * h * (a * t.magnetic.density + (1 - a) * t.plain.density))
            frac.append(overlap / lm)
        return LinkTable(
            segment=np.repeat(np.arange(n), L),
            young=np.tile(young, n),
            mass=np.tile(mass, n),
            fraction=np.tile(frac, n),
        )


@lru_cache(maxsize=64)
def _link_table(t: Tentacle) -> LinkTable:
    return LinkTable.build(t)


@dataclass(frozen=True, slots=True, kw_only=True)
class Environment:
    """gravity [m/s^2] (world frame) and unit insertion direction e_ins."""

    gravity: tuple[float, float] = (0.0, -9.81)
    insertion_direction: tuple[float, float] = (0.0, -1.0)

    def __post_init__(self) -> None:
        g = np.asarray(self.gravity, dtype=float)
        e = np.asarray(self.insertion_direction, dtype=float)
        if g.shape != (2,) or not np.all(np.isfinite(g)):
            raise ProblemError(
                "gravity must be two finite numbers", ("environment", "gravity_m_per_s2")
            )
        if float(np.linalg.norm(g)) > 1000.0:
            raise ProblemError(
                "gravity above 1000 m/s^2 is not a plausible load",
                ("environment", "gravity_m_per_s2"),
            )
        if e.shape != (2,) or not np.all(np.isfinite(e)) or abs(np.linalg.norm(e) - 1.0) > 1e-6:
            raise ProblemError(
                "insertion_direction must be a unit vector", ("environment", "insertion_direction")
            )

    @property
    def g(self) -> FloatArray:
        return np.asarray(self.gravity, dtype=float)

    @property
    def e_ins(self) -> FloatArray:
        return np.asarray(self.insertion_direction, dtype=float)


@dataclass(frozen=True, slots=True)
class Kinematics:
    """Planar chain kinematics for joint angles q (N,).

    theta (N,) absolute angles; d (N, 2) unit link directions; p (N+1, 2) joint positions,
    p[0] = 0 at the insertion point, p[N] the tip; c (N, 2) link centres. [rad, m]
    """

    theta: FloatArray
    d: FloatArray
    p: FloatArray
    c: FloatArray


def rotate(theta: FloatArray, v: FloatArray) -> FloatArray:
    """R(theta_j) v_j for each row (v broadcast to (N, 2)), without forming matrices."""
    c, s = np.cos(theta), np.sin(theta)
    v = np.broadcast_to(v, (len(theta), 2))
    out = np.empty((len(theta), 2))
    out[:, 0] = c * v[:, 0] - s * v[:, 1]
    out[:, 1] = s * v[:, 0] + c * v[:, 1]
    return out


def kinematics(q: FloatArray, link_length: float, e_ins: FloatArray) -> Kinematics:
    theta = np.cumsum(q)
    d = rotate(theta, e_ins)
    p = np.vstack([np.zeros((1, 2)), np.cumsum(link_length * d, axis=0)])
    c = p[:-1] + 0.5 * link_length * d
    return Kinematics(theta=theta, d=d, p=p, c=c)


def suffix_sum(a: FloatArray) -> FloatArray:
    """s_i = sum_{l >= i} a_l along axis 0 (i.e. T^T a)."""
    return np.cumsum(a[::-1], axis=0)[::-1]


class StepModel:
    """The chain at insertion step k (1-based): N = k L links, all arrays position-indexed.

    Attributes
    ----------
    stiffness (N,) [N m/rad]  joint springs k_j
    mass (N,) [kg]; fraction (N,) [-]; segment (N,) 0-based segment held at position j
    """

    def __init__(self, tentacle: Tentacle, environment: Environment, step: int) -> None:
        if not 1 <= step <= tentacle.n_segments:
            raise ProblemError(f"step {step} outside 1..{tentacle.n_segments}")
        self.tentacle = tentacle
        self.environment = environment
        self.step = step
        L = tentacle.links_per_segment
        N = step * L
        self.n_links = N
        self.h = tentacle.link_length
        table = tentacle.links
        m_idx = N - 1 - np.arange(N)  # material link at position j = 1..N (0-based arrays)
        self.material = m_idx
        self.segment = table.segment[m_idx]
        self.mass = table.mass[m_idx]
        self.fraction = table.fraction[m_idx]
        young = table.young[m_idx]
        EI = young * tentacle.second_moment
        if tentacle.stiffness_rule is StiffnessRule.PAPER:
            self.stiffness = EI / self.h
        else:
            compliance = self.h / (2 * EI)
            compliance[1:] += self.h / (2 * EI[:-1])  # proximal neighbour of joint j is link j-1
            self.stiffness = 1.0 / compliance
        # gravity lever w_l = h (M_{>l} + m_l / 2): d/dtheta_l of the links' heights
        self.lever = self.h * (suffix_sum(self.mass) - 0.5 * self.mass)
        self.g = environment.g
        self.e_ins = environment.e_ins

    # ------------------------------------------------------------------ state quantities
    def kin(self, q: FloatArray) -> Kinematics:
        return kinematics(q, self.h, self.e_ins)

    def world_moments(self, theta: FloatArray, mu: FloatArray) -> FloatArray:
        """mubar_j = f_j R(theta_j) mu_{segment(j)}, (N, 2) [A m^2]; mu is (n, 2) body frame."""
        return self.fraction[:, None] * rotate(theta, mu[self.segment])

    def energy(self, q: FloatArray, mu: FloatArray, B: FloatArray) -> float:
        """U(q) [J] at this step for magnetisation mu (n, 2) and field B (2,)."""
        k = self.kin(q)
        mb = self.world_moments(k.theta, mu)
        return float(0.5 * (self.stiffness @ (q * q)) - (mb @ B).sum() - self.mass @ (k.c @ self.g))

    def theta_gradient(self, k: Kinematics, mb: FloatArray, B: FloatArray) -> FloatArray:
        """G_l = dU_ext/dtheta_l = -(mubar_l x B) - w_l (d_l x g), (N,) [N m]."""
        return -cross2(mb, B) - self.lever * cross2(k.d, self.g)

    def theta_curvature(self, k: Kinematics, mb: FloatArray, B: FloatArray) -> FloatArray:
        """h_l = d^2 U_ext / dtheta_l^2 = mubar_l . B + w_l (g . d_l), (N,) [N m]."""
        return mb @ B + self.lever * (k.d @ self.g)

    def gradient(self, q: FloatArray, mu: FloatArray, B: FloatArray) -> FloatArray:
        """dU/dq = K q + T^T G: the torque residual lambda of DESIGN.md eq. (3), (N,) [N m]."""
        k = self.kin(q)
        mb = self.world_moments(k.theta, mu)
        return self.stiffness * q + suffix_sum(self.theta_gradient(k, mb, B))

    def hessian(self, q: FloatArray, mu: FloatArray, B: FloatArray) -> FloatArray:
        """d^2U/dq^2 = K + T^T diag(h) T, (N, N) [N m/rad]."""
        k = self.kin(q)
        mb = self.world_moments(k.theta, mu)
        return hessian_from_curvature(self.stiffness, self.theta_curvature(k, mb, B))

    def gradient_and_hessian(
        self, q: FloatArray, mu: FloatArray, B: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        k = self.kin(q)
        mb = self.world_moments(k.theta, mu)
        g = self.stiffness * q + suffix_sum(self.theta_gradient(k, mb, B))
        return g, hessian_from_curvature(self.stiffness, self.theta_curvature(k, mb, B))

    # ------------------------------------------------------- sensitivities w.r.t. (mu, B)
    def design_jacobians(
        self, q: FloatArray, mu: FloatArray, B: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Jacobians of the residual and of the theta-curvatures w.r.t. mu and B at shape q.

        Returns
        -------
        dr_dmu : (N, n, 2)  d lambda_i / d mu_s   [N m per A m^2]
        dr_dB  : (N, 2)     d lambda_i / d B      [N m per T]
        dh_dmu : (N, n, 2)  d h_l / d mu_s
        dh_dB  : (N, 2)     d h_l / d B
        Notes: lambda_i = k_i q_i - sum_{l>=i} [f_l (R_l mu) x B + gravity], bilinear in
        (mu, B); h_l = f_l (R_l mu) . B + gravity, likewise.
        """
        n = self.tentacle.n_segments
        k = self.kin(q)
        R = _rot(k.theta)  # (N, 2, 2)
        f = self.fraction
        # torque t_l = f_l (R_l mu) x B = -f_l (R_l mu) . perp(B),
        # so d t_l / d mu = -f_l R_l^T perp(B)
        dt_dmu_l = -f[:, None] * np.einsum("nji,j->ni", R, perp(B))  # (N, 2)
        mb_unit = np.einsum("nij,nj->ni", R, mu[self.segment])  # R_l mu_seg (without f)
        dt_dB_l = f[:, None] * perp(mb_unit)  # t = perp(f R mu) . B
        # curvature h_l = f_l (R_l mu) . B
        dh_dmu_l = f[:, None] * np.einsum("nji,j->ni", R, B)
        dh_dB_l = f[:, None] * mb_unit
        N = self.n_links
        onehot = np.zeros((N, n))
        onehot[np.arange(N), self.segment] = 1.0
        dh_dmu = onehot[:, :, None] * dh_dmu_l[:, None, :]
        # residual = ... - suffix_sum(t): derivatives are minus suffix sums over links
        dr_dmu = -suffix_sum(onehot[:, :, None] * dt_dmu_l[:, None, :])
        dr_dB = -suffix_sum(dt_dB_l)
        return dr_dmu, dr_dB, dh_dmu, dh_dB_l


def hessian_from_curvature(stiffness: FloatArray, h: FloatArray) -> FloatArray:
    """K + T^T diag(h) T: entry (a, b) is k_a delta_ab + sum_{l >= max(a, b)} h_l."""
    s = suffix_sum(h)
    idx = np.arange(len(h))
    H = s[np.maximum.outer(idx, idx)]
    H[idx, idx] += stiffness
    return H


def check_design_inputs(
    tentacle: Tentacle, magnetization: object, fields: object
) -> tuple[FloatArray, FloatArray]:
    """(mu (n, 2) [A m^2], B (n, 2) [T]) as float64, or ProblemError saying what and where."""
    if not isinstance(tentacle, Tentacle):
        raise ProblemError("tentacle must be a solvers.model.Tentacle", ("tentacle",))
    n = tentacle.n_segments
    mu = np.asarray(magnetization, dtype=np.float64)
    Bs = np.asarray(fields, dtype=np.float64)
    if mu.shape != (n, 2):
        raise ProblemError(
            f"magnetization must have shape ({n}, 2), got {mu.shape}", ("magnetization",)
        )
    if Bs.shape != (n, 2):
        raise ProblemError(f"fields must have shape ({n}, 2), got {Bs.shape}", ("fields",))
    if not np.all(np.isfinite(mu)):
        raise ProblemError("magnetization must be finite", ("magnetization",))
    if not np.all(np.isfinite(Bs)):
        raise ProblemError("fields must be finite", ("fields",))
    return mu, Bs


def axial_magnetization(tentacle: Tentacle, environment: Environment) -> FloatArray:
    """The tip-driven catheter: every mu_s = C e_ins, (n, 2) [A m^2]."""
    return np.tile(tentacle.moment_magnitude * environment.e_ins, (tentacle.n_segments, 1))


def magnetization_angles(mu: FloatArray, environment: Environment) -> FloatArray:
    """Angle of each mu_s from the segment's distal axis e_ins [rad], in (-pi, pi]."""
    e = environment.e_ins
    return np.arctan2(cross2(np.broadcast_to(e, mu.shape), mu), mu @ e)
