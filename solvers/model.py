"""The tentacle, its materials and its environment (docs/model.md).

Conventions (SI throughout)
---------------------------
* The insertion point is the origin; ``e_ins`` is the insertion direction (default (0, -1)).
  Angles are counter-clockwise positive, absolute link angles ``theta`` are measured from
  ``e_ins``.
* Material segment ``s = 1`` is the tip (inserted first); row 0 of every per-segment array.
  At insertion step ``k`` there are ``k`` segments outside.
* ``mu_s`` is given in the segment's body frame (equal to the world frame when the chain is
  straight along e_ins).

The mechanics (energy, torques, Hessians, at any resolution) live in ``chain.py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray

from .errors import ProblemError

FloatArray = NDArray[np.float64]

MU0 = 4e-7 * math.pi  # [T m / A] vacuum permeability
MAX_SEGMENTS = 64  # above this the dense per-step algebra stops being interactive
# the finest chains are the rod used to validate designs (64 links per segment by default)
MAX_LINKS_PER_SEGMENT = 1024
MAX_CHAIN_LINKS = 8192  # any chain, the validating rod included
# the chain a design is optimised on (n_segments * links_per_segment): the wire's limit too
# (api_schemas.MAX_LINKS; tests/contract/test_bounds_agree.py holds them equal)
MAX_LINKS = 512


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

    ``paper``: every joint has ``k = E I / l`` of the link distal to it (docs/model.md, with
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
    """Geometry and materials of the tentacle; defaults are the paper's (the paper, Section IV).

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
    # torsion springs of the 3-D chain (solvers/spatial.py): G = E / (2 (1 + nu)); silicone
    poisson_ratio: float = 0.5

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
    L = t.links_per_segment
    if not isinstance(L, int) or not 1 <= L <= MAX_LINKS_PER_SEGMENT:
        raise ProblemError(
            f"links_per_segment must be an integer in 1..{MAX_LINKS_PER_SEGMENT}",
            (*loc, "links_per_segment"),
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
    if t.n_links > MAX_CHAIN_LINKS:
        raise ProblemError(
            f"n_segments * links_per_segment must not exceed {MAX_CHAIN_LINKS}",
            (*loc, "links_per_segment"),
        )


def check_environment(gravity: object, insertion_direction: object, dim: int) -> None:
    """Raise ProblemError unless gravity [m/s^2] is ``dim`` finite numbers of a plausible size
    and insertion_direction a unit ``dim``-vector (the planar and the 3-D environment alike)."""
    g = np.asarray(gravity, dtype=float)
    e = np.asarray(insertion_direction, dtype=float)
    count = {2: "two", 3: "three"}[dim]
    if g.shape != (dim,) or not np.all(np.isfinite(g)):
        raise ProblemError(
            f"gravity must be {count} finite numbers", ("environment", "gravity_m_per_s2")
        )
    if float(np.linalg.norm(g)) > 1000.0:
        raise ProblemError(
            "gravity above 1000 m/s^2 is not a plausible load",
            ("environment", "gravity_m_per_s2"),
        )
    if e.shape != (dim,) or not np.all(np.isfinite(e)) or abs(np.linalg.norm(e) - 1.0) > 1e-6:
        raise ProblemError(
            f"insertion_direction must be a unit vector of {count} components",
            ("environment", "insertion_direction"),
        )


@dataclass(frozen=True, slots=True, kw_only=True)
class Environment:
    """gravity [m/s^2] (world frame) and unit insertion direction e_ins."""

    gravity: tuple[float, float] = (0.0, -9.81)
    insertion_direction: tuple[float, float] = (0.0, -1.0)

    def __post_init__(self) -> None:
        check_environment(self.gravity, self.insertion_direction, 2)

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


def hessian_from_curvature(stiffness: FloatArray, h: FloatArray) -> FloatArray:
    """K + T^T diag(h) T: entry (a, b) is k_a delta_ab + sum_{l >= max(a, b)} h_l."""
    s = suffix_sum(h)
    idx = np.arange(len(h))
    H = s[np.maximum.outer(idx, idx)]
    H[idx, idx] += stiffness
    return H


def check_design_inputs(
    tentacle: Tentacle, magnetization: object, fields: object, dim: int = 2
) -> tuple[FloatArray, FloatArray]:
    """(mu (n, dim) [A m^2], B (n, dim) [T]) as float64, or ProblemError saying what and
    where (dim 2: the plane; 3: the 3-D chain)."""
    if not isinstance(tentacle, Tentacle):
        raise ProblemError("tentacle must be a solvers.model.Tentacle", ("tentacle",))
    n = tentacle.n_segments
    mu = np.asarray(magnetization, dtype=np.float64)
    Bs = np.asarray(fields, dtype=np.float64)
    where = "" if dim == 2 else f" in {dim}-D"
    if mu.shape != (n, dim):
        raise ProblemError(
            f"magnetization must have shape ({n}, {dim}){where}, got {mu.shape}",
            ("magnetization",),
        )
    if Bs.shape != (n, dim):
        raise ProblemError(
            f"fields must have shape ({n}, {dim}){where}, got {Bs.shape}", ("fields",)
        )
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
