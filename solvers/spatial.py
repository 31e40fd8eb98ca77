"""The 3-D chain: the planar chain's links, free to bend out of the plane and to twist.

Conventions (SI; DESIGN.md section 8, docs/model.md "3-D chain")
--------------------------------------------------------------
* Position-indexed as the planar chain: j = 0 is the link at the insertion point, j = N - 1
  the tip; link j holds material segment ``segment[j]`` (0-based, tip first) and the share
  ``fraction[j]`` of its moment. The per-link data (lengths, masses, bending springs under
  either stiffness rule, gravity levers, shares) are the planar ``Chain``'s, taken from it.
* ``R_j`` in SO(3) is link j's orientation, body to world; the straight tentacle has every
  ``R_j = I`` and points along ``e_ins`` (default (0, -1, 0)); link j points along
  ``d_j = R_j e_ins``. The introducer is the fixed frame ``R_{-1} = I``.
* Joint j is the relative rotation ``Q_j = R_{j-1}^T R_j = exp([phi_j]x)``; ``phi_j`` (N, 3)
  [rad] in link j-1's body frame: its component along e_ins is torsion, the rest bending.
* ``mu_s`` (n, 3) [A m^2] in the body frame, the field ``B`` (3,) [T] and gravity in the world.

Energy::

    U = 1/2 sum_j phi_j^T K_j phi_j - sum_j (R_j b_j) . B - sum_j w_j (R_j e_ins) . g

with ``K_j = k_b I + (k_t - k_b) e_ins e_ins^T`` (diag(k_b, k_b, k_t) in a basis whose third
axis is e_ins), ``b_j = f_j mu_s(j)`` and ``w_j`` the planar chain's gravity lever (so the
gravity term is exactly -sum_j m_j g . c_j). The torsion spring is ``k_t = G J / l`` with
``J = 2 I`` and ``G = E / (2 (1 + nu))``: ``G J = E I / (1 + nu)`` link by link, so under
either stiffness rule (each is linear in the moduli of the links it combines)
``k_t = k_b / (1 + nu)`` exactly.

Coordinates. The Newton step and the Hessian use the *link-local* exponential coordinates
``R_j -> R_j exp([delta_j]x)`` (delta (N, 3), body frame): every load depends on one link's
orientation, so the Hessian is block tridiagonal (the 3-D form of the planar chain's
tridiagonal Hessian in theta) and a Newton step is O(N). ``evaluate`` returns the exact
second-order expansion of U in delta (second derivatives of the SO(3) logarithm included).
The joint torques and ``min_hessian_eigenvalue`` are reported in the *joint-local*
coordinates ``eps`` (rotate link i and everything distal to it about link i's body frame:
``Q_i -> Q_i exp([eps_i]x)``), the 3-D form of the planar joint angles q: ``delta = T eps``
with ``T_ji = R_j^T R_i`` (j >= i), torques ``T^T g`` and Hessian ``T^T H T`` (the Hessian
of the eps chart at an equilibrium, where the two charts' Hessians are congruent and have
the same inertia). Restricted to the plane (rotations about z) delta_z is theta and eps_z is
q, so the in-plane blocks are the planar chain's theta- and q-space Hessians.

Limits: joint rotations are taken on the principal branch, |phi_j| <= pi (a joint bent by
more than half a turn is outside the model anyway); no dipole-dipole interaction between
the links (the planar chain's ``dipole_interaction``) in 3-D yet.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg as sla

from . import _spatial_kernels
from .chain import Chain
from .errors import ProblemError
from .model import Environment, FloatArray, Tentacle, check_design_inputs, check_environment

_SMALL = 0.1  # [rad] below this the SO(3) coefficient functions use their Taylor series


# ------------------------------------------------------------------------------ SO(3)
def hat(v: FloatArray) -> FloatArray:
    """[v]x (..., 3, 3): hat(v) @ u = v x u."""
    v = np.asarray(v, dtype=np.float64)
    out = np.zeros((*v.shape[:-1], 3, 3))
    out[..., 0, 1] = -v[..., 2]
    out[..., 0, 2] = v[..., 1]
    out[..., 1, 0] = v[..., 2]
    out[..., 1, 2] = -v[..., 0]
    out[..., 2, 0] = -v[..., 1]
    out[..., 2, 1] = v[..., 0]
    return out


def so3_exp(phi: FloatArray) -> FloatArray:
    """exp([phi]x) (..., 3, 3) by Rodrigues' formula (series near zero)."""
    phi = np.asarray(phi, dtype=np.float64)
    th2 = np.sum(phi * phi, axis=-1)
    th = np.sqrt(th2)
    small = th < 1e-4
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(ths)) / ths**2)
    P = hat(phi)
    return np.eye(3) + a[..., None, None] * P + b[..., None, None] * (P @ P)


def quaternions(R: FloatArray, *, compiled: bool = True) -> FloatArray:
    """Unit quaternions (w, x, y, z) (..., 4) of rotation matrices, w >= 0 (Shepperd).

    ``compiled`` runs the numba kernel (the same arithmetic, one loop: this is on the path
    of every so3_log); False the NumPy code below, its reference (tests/unit/test_spatial.py
    checks the two agree bit for bit)."""
    R = np.asarray(R, dtype=np.float64)
    if compiled and R.ndim >= 2 and R.shape[-2:] == (3, 3) and np.all(np.isfinite(R)):
        flat = np.ascontiguousarray(R.reshape(-1, 3, 3))
        q = np.empty((flat.shape[0], 4))
        _spatial_kernels.quaternions(flat, q)
        return q.reshape(*R.shape[:-2], 4)
    tr = np.trace(R, axis1=-2, axis2=-1)
    cand = np.stack(
        [
            1.0 + tr,
            1.0 + 2.0 * R[..., 0, 0] - tr,
            1.0 + 2.0 * R[..., 1, 1] - tr,
            1.0 + 2.0 * R[..., 2, 2] - tr,
        ],
        -1,
    )  # 4 w^2, 4 x^2, 4 y^2, 4 z^2: divide by the largest for accuracy
    k = np.argmax(cand, axis=-1)
    q = np.empty((*R.shape[:-2], 4))
    r = 0.5 * np.sqrt(np.maximum(np.take_along_axis(cand, k[..., None], -1)[..., 0], 0.0))
    s = 0.25 / r
    w_ = (R[..., 2, 1] - R[..., 1, 2]) * s
    x_ = (R[..., 0, 2] - R[..., 2, 0]) * s
    y_ = (R[..., 1, 0] - R[..., 0, 1]) * s
    xy = (R[..., 0, 1] + R[..., 1, 0]) * s
    xz = (R[..., 0, 2] + R[..., 2, 0]) * s
    yz = (R[..., 1, 2] + R[..., 2, 1]) * s
    q[...] = np.where(
        (k == 0)[..., None],
        np.stack([r, w_, x_, y_], -1),
        np.where(
            (k == 1)[..., None],
            np.stack([w_, r, xy, xz], -1),
            np.where(
                (k == 2)[..., None],
                np.stack([x_, xy, r, yz], -1),
                np.stack([y_, xz, yz, r], -1),
            ),
        ),
    )
    q *= np.where(q[..., :1] < 0.0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def so3_log(R: FloatArray) -> FloatArray:
    """The rotation vector (..., 3) of R, |phi| <= pi (via the quaternion: robust at 0 and pi)."""
    q = quaternions(R)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1)
    th = 2.0 * np.arctan2(s, q[..., 0])
    small = s < 1e-12
    scale = np.where(small, 2.0 / np.maximum(q[..., 0], 1e-300), th / np.where(small, 1.0, s))
    return scale[..., None] * v


def _jr_inv_coeffs(th: FloatArray) -> tuple[FloatArray, FloatArray]:
    """c(theta) = 1/theta^2 - (1 + cos theta) / (2 theta sin theta) and c'(theta) / theta.

    J_r^{-1}(phi) = I + [phi]x / 2 + c [phi]x^2 is the inverse right Jacobian of SO(3)."""
    small = th < _SMALL
    t = np.where(small, 1.0, th)
    half = 0.5 * t
    cot = np.cos(half) / np.sin(half)
    c_big = 1.0 / t**2 - cot / (2.0 * t)
    c1_big = (-2.0 / t**3 + 1.0 / (4.0 * t * np.sin(half) ** 2) + cot / (2.0 * t**2)) / t
    t2 = th * th
    c_small = 1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0 + t2**3 / 1209600.0
    c1_small = 1.0 / 360.0 + t2 / 7560.0 + t2 * t2 / 201600.0
    return np.where(small, c_small, c_big), np.where(small, c1_small, c1_big)


def right_jacobian_inverse(phi: FloatArray) -> FloatArray:
    """J_r^{-1}(phi) (..., 3, 3): d log(exp(phi) exp(w)) / dw at w = 0."""
    th = np.linalg.norm(phi, axis=-1)
    c, _ = _jr_inv_coeffs(th)
    P = hat(phi)
    return np.eye(3) + 0.5 * P + c[..., None, None] * (P @ P)


# ------------------------------------------------------------------------- environment
@dataclass(frozen=True, slots=True, kw_only=True)
class SpatialEnvironment:
    """gravity [m/s^2] (world frame, default (0, -9.81, 0)) and unit insertion direction."""

    gravity: tuple[float, float, float] = (0.0, -9.81, 0.0)
    insertion_direction: tuple[float, float, float] = (0.0, -1.0, 0.0)

    def __post_init__(self) -> None:
        check_environment(self.gravity, self.insertion_direction, 3)

    @property
    def g(self) -> FloatArray:
        return np.asarray(self.gravity, dtype=float)

    @property
    def e_ins(self) -> FloatArray:
        return np.asarray(self.insertion_direction, dtype=float)

    @staticmethod
    def from_planar(env: Environment) -> SpatialEnvironment:
        """The planar environment embedded in z = 0."""
        gx, gy = (float(v) for v in env.gravity)
        ex, ey = (float(v) for v in env.insertion_direction)
        return SpatialEnvironment(gravity=(gx, gy, 0.0), insertion_direction=(ex, ey, 0.0))


def check_spatial_inputs(
    tentacle: Tentacle, magnetization: object, fields: object
) -> tuple[FloatArray, FloatArray]:
    """(mu (n, 3) [A m^2], B (n, 3) [T]) as float64, or ProblemError saying what and where."""
    return check_design_inputs(tentacle, magnetization, fields, dim=3)


# --------------------------------------------------------------------------- Hessian
@dataclass(slots=True)
class BlockTridiagonal:
    """A symmetric (3N, 3N) matrix of 3x3 blocks: diag (N, 3, 3), off (N-1, 3, 3) with
    off[j] the block (j, j+1) (its transpose is (j+1, j))."""

    diag: FloatArray
    off: FloatArray

    def full(self) -> FloatArray:
        N = len(self.diag)
        H = np.zeros((N, 3, N, 3))
        j = np.arange(N)
        H[j, :, j, :] = self.diag
        if N > 1:
            i = np.arange(N - 1)
            H[i, :, i + 1, :] = self.off
            H[i + 1, :, i, :] = np.swapaxes(self.off, 1, 2)
        return H.reshape(3 * N, 3 * N)

    def banded(self) -> FloatArray:
        """Upper banded storage (6, 3N) for scipy's cholesky_banded (5 super-diagonals)."""
        A = self.full()
        n, u = A.shape[0], 5
        ab = np.zeros((u + 1, n))
        for d in range(u + 1):
            ab[u - d, d:] = np.diagonal(A, d)
        return ab

    def solve(self, rhs: FloatArray) -> FloatArray | None:
        """H^-1 rhs (rhs (N, 3)) by banded Cholesky (compiled, O(N)), or None if H is not
        positive definite."""
        n = rhs.size
        x = np.empty(n)
        ok = _spatial_kernels.solve_spd(
            np.ascontiguousarray(self.diag),
            np.ascontiguousarray(self.off),
            np.ascontiguousarray(rhs, dtype=np.float64).reshape(-1),
            x,
            np.zeros((n, 6)),
        )
        return x.reshape(-1, 3) if ok else None

    def solve_reference(self, rhs: FloatArray) -> FloatArray | None:
        """As solve, by SciPy's banded Cholesky (the compiled solve's reference)."""
        try:
            c = sla.cholesky_banded(self.banded(), lower=False, check_finite=False)
        except (np.linalg.LinAlgError, sla.LinAlgError, ValueError):
            return None
        x = sla.cho_solve_banded((c, False), rhs.reshape(-1), check_finite=False)
        if not np.all(np.isfinite(x)):
            return None
        return x.reshape(-1, 3)

    def lowest(self) -> tuple[float, FloatArray]:
        """Smallest eigenvalue and its unit eigenvector (N, 3), the vector's largest
        component positive (compiled, O(N): _spatial_kernels.lowest_mode)."""
        v = np.empty(3 * len(self.diag))
        lam = _spatial_kernels.lowest_mode(
            np.ascontiguousarray(self.diag), np.ascontiguousarray(self.off), v
        )
        return float(lam), v.reshape(-1, 3)

    def lowest_bound(self, rtol: float) -> float:
        """A lower bound of the smallest eigenvalue within ``rtol`` of it (relative):
        H - lowest_bound I is positive semi-definite (compiled inertia bisection)."""
        lo, _ = _spatial_kernels.lowest_bound(
            np.ascontiguousarray(self.diag), np.ascontiguousarray(self.off), float(rtol)
        )
        return float(lo)

    def shifted(self, shift: float) -> BlockTridiagonal:
        """H + shift I."""
        return BlockTridiagonal(self.diag + shift * np.eye(3), self.off)

    def lowest_dense(self) -> tuple[float, FloatArray]:
        """As lowest, by a dense symmetric eigensolver (its reference)."""
        w, V = sla.eigh(self.full(), subset_by_index=[0, 0])
        v = V[:, 0]
        k = int(np.argmax(np.abs(v)))
        return float(w[0]), (v if v[k] >= 0.0 else -v).reshape(-1, 3)


# ------------------------------------------------------------------------------ chain
class SpatialChain:
    """The tentacle in 3-D with a length ``length`` [m] of material outside the introducer.

    ``SpatialChain.at_step(tentacle, environment, k)`` is insertion step k (k whole segments,
    k L links). Per-link data come from the planar ``Chain`` at the same length (one mesh,
    one set of stiffness rules): h (N,) [m], mass (N,) [kg], fraction (N,) [-], segment (N,)
    0-based, material (N,), stiffness (N,) the bending springs k_b [N m/rad], torsion (N,)
    k_t [N m/rad], lever (N,) [kg m], k_ref [N m/rad], and K (N, 3, 3) the joint stiffness
    matrices in the body frame.

    Every method takes the link orientations R (N, 3, 3) (``orientations(phi)`` builds them
    from the joint rotation vectors), mu (n, 3) [A m^2] body frame and B (3,) [T] world.
    """

    def __init__(self, tentacle: Tentacle, environment: SpatialEnvironment, length: float):
        if not isinstance(environment, SpatialEnvironment):
            raise ProblemError(
                "environment must be a solvers.spatial.SpatialEnvironment", ("environment",)
            )
        nu = float(getattr(tentacle, "poisson_ratio", 0.5))
        if not (math.isfinite(nu) and -1.0 < nu <= 0.5):
            raise ProblemError(
                f"poisson_ratio must lie in (-1, 0.5], got {nu!r}", ("tentacle", "poisson_ratio")
            )
        # the planar chain supplies the per-link data; its (planar) environment affects none
        # of the quantities taken from it
        planar = Chain(tentacle, Environment(), length)
        self.tentacle = tentacle
        self.environment = environment
        self.length = planar.length
        self.n_links = planar.n_links
        self.material = planar.material
        self.h = planar.h
        self.young = planar.young
        self.segment = planar.segment
        self.mass = planar.mass
        self.fraction = planar.fraction
        self.stiffness = planar.stiffness
        self.lever = planar.lever
        self.k_ref = planar.k_ref
        self.poisson_ratio = nu
        self.torsion = self.stiffness / (1.0 + nu)
        self.e_ins = environment.e_ins
        self.g = environment.g
        ee = np.outer(self.e_ins, self.e_ins)
        self.K = (
            self.stiffness[:, None, None] * np.eye(3)
            + (self.torsion - self.stiffness)[:, None, None] * ee
        )
        self._grav_scale = float(np.sum(self.mass)) * float(np.linalg.norm(self.g)) * self.length
        self._k_inv_half: FloatArray | None = None
        # w_j e_ins (N, 3): the gravity levers along e_ins, an input of every compiled call
        self._lever_e = np.ascontiguousarray(self.lever[:, None] * self.e_ins)

    @property
    def k_inv_half(self) -> FloatArray:
        """K_j^-1/2 (N, 3, 3): the blocks of blockdiag(K)^-1/2 (the soft modes' metric),
        computed once per chain (chains are cached per length, and the reached-shape
        linearisation asks for them at every step of every accepted point)."""
        if self._k_inv_half is None:
            w, U = np.linalg.eigh(self.K)
            self._k_inv_half = np.einsum("jab,jb,jcb->jac", U, 1.0 / np.sqrt(w), U)
            self._k_inv_half.setflags(write=False)
        return self._k_inv_half

    @staticmethod
    def at_step(tentacle: Tentacle, environment: SpatialEnvironment, step: int) -> SpatialChain:
        """The chain at insertion step k (1-based): k whole segments outside."""
        if not (isinstance(step, int | np.integer) and 1 <= step <= tentacle.n_segments):
            raise ProblemError(f"step {step!r} outside 1..{tentacle.n_segments}", ("step",))
        return SpatialChain(tentacle, environment, int(step) * tentacle.segment_length)

    # ------------------------------------------------------------ inputs and kinematics
    def check(self, mu: object, B: object) -> tuple[FloatArray, FloatArray]:
        """(mu (n, 3), B (3,)) as float64, or ProblemError saying what is wrong."""
        n = self.tentacle.n_segments
        mu_a = np.asarray(mu, dtype=np.float64)
        B_a = np.asarray(B, dtype=np.float64)
        if mu_a.shape != (n, 3) or not np.all(np.isfinite(mu_a)):
            raise ProblemError(
                f"magnetization must be finite with shape ({n}, 3), got {mu_a.shape}",
                ("magnetization",),
            )
        if B_a.shape != (3,) or not np.all(np.isfinite(B_a)):
            raise ProblemError(f"field must be 3 finite numbers, got {B_a.shape}", ("fields",))
        return mu_a, B_a

    def check_rotations(self, phi: object) -> FloatArray:
        """phi (N, 3) as float64, or ProblemError."""
        phi_a = np.asarray(phi, dtype=np.float64)
        if phi_a.shape != (self.n_links, 3) or not np.all(np.isfinite(phi_a)):
            raise ProblemError(
                f"joint rotations must be finite with shape ({self.n_links}, 3), got {phi_a.shape}",
                ("joint_rotations_rad",),
            )
        return phi_a

    def orientations(self, phi: FloatArray) -> FloatArray:
        """R (N, 3, 3) from the joint rotation vectors phi (N, 3): R_j = R_{j-1} exp(phi_j)."""
        phi = self.check_rotations(phi)
        Q = so3_exp(phi)
        R = np.empty_like(Q)
        acc = np.eye(3)
        for j in range(self.n_links):
            acc = acc @ Q[j]
            R[j] = acc
        return R

    def joint_rotations(self, R: FloatArray) -> FloatArray:
        """phi (N, 3) [rad]: log(R_{j-1}^T R_j), R_{-1} = I, each |phi_j| <= pi."""
        return so3_log(self.relative(R))

    @staticmethod
    def relative(R: FloatArray) -> FloatArray:
        """Q (N, 3, 3): Q_j = R_{j-1}^T R_j, R_{-1} = I."""
        Q = np.empty_like(R)
        Q[0] = R[0]
        Q[1:] = np.swapaxes(R[:-1], 1, 2) @ R[1:]
        return Q

    def kinematics(self, R: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Unit directions d (N, 3) and joint positions p (N+1, 3) [m], p[0] = 0, p[N] the tip."""
        d = R @ self.e_ins
        p = np.zeros((self.n_links + 1, 3))
        np.cumsum(self.h[:, None] * d, axis=0, out=p[1:])
        return d, p

    def centres(self, R: FloatArray) -> FloatArray:
        d, p = self.kinematics(R)
        return p[:-1] + 0.5 * self.h[:, None] * d

    def centre_jacobian(self, R: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(col, J) at orientations R: col (N, 3, 3) [m/rad] = d(h_i d_i)/d delta_i =
        -h_i R_i [e_ins]x (delta_i the link-local rotation of link i), and J (3 N, 3 N) the
        link centres' derivative dc_j / d delta_i = w_ji col_i (w 1 for i < j, 1/2 for
        i = j), rows (j, xyz), columns (i, a). The reached-shape linearisations (uniform
        field, coils, magnets) map it through their own d delta / d x."""
        N = self.n_links
        col = -self.h[:, None, None] * (R @ hat(self.e_ins))
        tri = np.tril(np.ones((N, N)), -1) + 0.5 * np.eye(N)
        dc = tri[:, None, :, None] * col.transpose(1, 0, 2)[None]  # (j, xyz, i, a)
        return col, dc.reshape(3 * N, 3 * N)

    def body_moments(self, mu: FloatArray) -> FloatArray:
        """b_j = f_j mu_{segment(j)} (N, 3) [A m^2], body frame."""
        return self.fraction[:, None] * mu[self.segment]

    def world_moments(self, R: FloatArray, mu: FloatArray) -> FloatArray:
        """R_j b_j (N, 3) [A m^2]."""
        return np.einsum("jab,jb->ja", R, self.body_moments(mu))

    # ---------------------------------------------------------------- energy
    def _loads(
        self, R: FloatArray, mu: FloatArray, B: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """b (N, 3), beta = R^T B, w e_ins, gamma = R^T g: the link loads in the body frame."""
        b = self.body_moments(mu)
        Rt = np.swapaxes(R, 1, 2)
        beta = Rt @ B
        gamma = Rt @ self.g
        we = self.lever[:, None] * self.e_ins
        return b, beta, we, gamma

    def energy(self, R: FloatArray, mu: FloatArray, B: FloatArray) -> float:
        """U [J]."""
        phi = self.joint_rotations(R)
        elastic = 0.5 * float(np.einsum("ja,jab,jb->", phi, self.K, phi))
        b, beta, we, gamma = self._loads(R, mu, B)
        return elastic - float(np.sum(b * beta) + np.sum(we * gamma))

    def evaluate(
        self, R: FloatArray, mu: FloatArray, B: FloatArray, *, compiled: bool = True
    ) -> tuple[float, FloatArray, BlockTridiagonal]:
        """U [J], the gradient g (N, 3) [N m] and the Hessian [N m/rad] in the link-local
        coordinates delta (R_j -> R_j exp([delta_j]x)): the exact second-order expansion
        U(R exp(delta)) = U + g . delta + 1/2 delta^T H delta + O(|delta|^3).

        ``compiled`` runs the numba kernel (solvers/_spatial_kernels.py); False the NumPy
        code below, which is its reference (tests/unit/test_spatial.py checks both)."""
        N = self.n_links
        if compiled:
            g_out = np.empty((N, 3))
            D_out = np.empty((N, 3, 3))
            off_out = np.zeros((max(N - 1, 0), 3, 3))
            U = _spatial_kernels.evaluate(
                np.ascontiguousarray(R, dtype=np.float64),
                self.K,
                self.body_moments(mu),
                np.ascontiguousarray(B, dtype=np.float64),
                self._lever_e,
                self.g,
                g_out,
                D_out,
                off_out,
            )
            return float(U), g_out, BlockTridiagonal(D_out, off_out)
        Q = self.relative(R)
        phi = so3_log(Q)
        K = self.K
        lam = np.einsum("jab,jb->ja", K, phi)  # K phi
        th = np.linalg.norm(phi, axis=-1)
        c, c1 = _jr_inv_coeffs(th)
        P = hat(phi)
        Ji = np.eye(3) + 0.5 * P + c[:, None, None] * (P @ P)  # J_r^{-1}(phi)
        JiT = np.swapaxes(Ji, 1, 2)
        gw = np.einsum("jba,jb->ja", Ji, lam)  # J^{-T} K phi: gradient in w
        # Hessian of lam . log(exp(phi) exp(w)) at w = 0 (second derivative of the logarithm)
        lp = np.sum(lam * phi, axis=-1)
        G = 0.5 * hat(lam) @ Ji
        G += c1[:, None, None] * np.einsum(
            "ja,jb->jab", lp[:, None] * phi - (th * th)[:, None] * lam, phi
        )
        G += c[:, None, None] * np.einsum("ja,jb->jab", phi, np.einsum("jab,jb->ja", JiT, lam))
        G += (c * lp)[:, None, None] * Ji
        G -= 2.0 * c[:, None, None] * np.einsum("ja,jb->jab", lam, phi)
        Hw = JiT @ K @ Ji + 0.5 * (G + np.swapaxes(G, 1, 2))

        U = 0.5 * float(np.sum(lam * phi))
        g = gw.copy()
        D = Hw.copy()
        off = np.zeros((max(N - 1, 0), 3, 3))
        if N > 1:
            # joint j (>= 1) also moves with link j-1: log(Q exp(u) exp(v)), u = -Q^T delta_{j-1}
            Qj = Q[1:]
            g[:-1] -= np.einsum("jab,jb->ja", Qj, gw[1:])
            D[:-1] += Qj @ Hw[1:] @ np.swapaxes(Qj, 1, 2)
            off[:] = -Qj @ (Hw[1:] - 0.5 * hat(gw[1:]))
        # loads: -(b . beta + w e . gamma), one link each
        b, beta, we, gamma = self._loads(R, mu, B)
        U -= float(np.sum(b * beta) + np.sum(we * gamma))
        g += np.cross(beta, b) + np.cross(gamma, we)
        Pl = np.einsum("ja,jb->jab", b, beta) + np.einsum("ja,jb->jab", we, gamma)
        trace = np.trace(Pl, axis1=1, axis2=2)
        D += trace[:, None, None] * np.eye(3) - 0.5 * (Pl + np.swapaxes(Pl, 1, 2))
        return U, g, BlockTridiagonal(D, off)

    def projected_hessian(
        self, R: FloatArray, mu: FloatArray, B: FloatArray, V: FloatArray
    ) -> FloatArray:
        """V^T T^T H T V (r, r) [N m/rad]: the Hessian in joint coordinates eps (delta =
        T eps, see ``transport``) on the modes V (3N, r), in one compiled O(N r^2) pass."""
        return _spatial_kernels.projected_hessian(
            np.ascontiguousarray(R, dtype=np.float64), self.K,
            np.ascontiguousarray(self.body_moments(mu)),
            np.ascontiguousarray(B, dtype=np.float64), self._lever_e, self.g,
            np.ascontiguousarray(V, dtype=np.float64))

    def projected_hessian_shape_derivative(
        self, R: FloatArray, mu: FloatArray, B: FloatArray, V: FloatArray, step: float = 1e-6
    ) -> FloatArray:
        """d vec(V^T T^T H T V) / d delta (r^2, 3N) [N m/rad^2] at fixed design and modes V:
        central differences along each link-local rotation R_i -> R_i exp(+-step [e_a]x)
        [rad], all 6N evaluations in one compiled call (the SCP's stability LMI moves with
        the shape; a Python loop over them was a quarter of a 3-D design)."""
        E = np.ascontiguousarray(so3_exp(step * np.eye(3)))
        return _spatial_kernels.projected_hessian_shape_derivative(
            np.ascontiguousarray(R, dtype=np.float64), self.K,
            np.ascontiguousarray(self.body_moments(mu)),
            np.ascontiguousarray(B, dtype=np.float64), self._lever_e, self.g,
            np.ascontiguousarray(V, dtype=np.float64), E, float(step))

    def retract(self, R: FloatArray, delta: FloatArray) -> FloatArray:
        """R_j exp([delta_j]x), re-built from the joint rotations so that R stays in SO(3)."""
        Rn = R @ so3_exp(delta)
        return self.orientations(self.joint_rotations(Rn))

    # ---------------------------------------------------------------- joint coordinates
    def transport(self, R: FloatArray) -> FloatArray:
        """T (3N, 3N): delta = T eps, block (j, i) = R_j^T R_i for j >= i, else 0."""
        N = self.n_links
        T = np.einsum("jba,ibc->jaic", R, R)  # R_j^T R_i
        mask = np.tril(np.ones((N, N), dtype=bool))
        T *= mask[:, None, :, None]
        return T.reshape(3 * N, 3 * N)

    def joint_torques(self, R: FloatArray, g: FloatArray) -> FloatArray:
        """tau = T^T g (N, 3) [N m]: dU/d eps, the joint torques (joint i's in link i's body
        frame: the load torque on links i..N-1 less the spring's), zero at an equilibrium;
        the 3-D torque residual. tau_i = g_i + Q_{i+1} tau_{i+1}."""
        Q = self.relative(R)
        tau = np.array(g, dtype=np.float64, copy=True)
        for i in range(self.n_links - 2, -1, -1):
            tau[i] += Q[i + 1] @ tau[i + 1]
        return tau

    def torques(self, R: FloatArray, mu: FloatArray, B: FloatArray) -> FloatArray:
        """The joint torque residual tau (N, 3) [N m] at R."""
        return self.joint_torques(R, self.evaluate(R, mu, B)[1])

    def joint_hessian(self, R: FloatArray, H: BlockTridiagonal) -> FloatArray:
        """T^T H T (3N, 3N) [N m/rad]: the Hessian in the joint-local coordinates eps."""
        T = self.transport(R)
        return T.T @ H.full() @ T

    def joint_metric(self, R: FloatArray, M: FloatArray) -> BlockTridiagonal:
        """D^T blockdiag(M) D (block tridiagonal), D = T^-1 (eps = D delta: identity blocks,
        -Q_j^T below them): the form eps^T M eps in the link-local coordinates."""
        Q = self.relative(R)
        diag = np.array(M, dtype=np.float64, copy=True)
        diag[:-1] += Q[1:] @ M[1:] @ np.swapaxes(Q[1:], 1, 2)
        return BlockTridiagonal(diag, -Q[1:] @ M[1:])

    def stability(self, R: FloatArray, H: BlockTridiagonal) -> tuple[float, float]:
        """(margin [-], lambda_min [N m/rad]) at an equilibrium, in joint coordinates.

        As stability_dense, in O(N) per inertia count: eps^T A eps over eps^T M eps is
        delta^T H delta over delta^T (D^T M D) delta, so both numbers are the smallest
        eigenvalues of block-tridiagonal pencils (H, D^T K D) and (H, D^T D), found by
        bisection on Sylvester's inertia count as in the planar chain."""
        return self.stability_margin(R, H), self.min_eigenvalue(R, H)

    def stability_margin(self, R: FloatArray, H: BlockTridiagonal) -> float:
        """The margin [-] of ``stability`` alone: one of its two bisections, for callers that
        need no lambda_min (a predicted equilibrium's state, whose lambda_min nobody reads)."""
        Kd = self.joint_metric(R, self.K)
        return float(_spatial_kernels.pencil_min(H.diag, H.off, Kd.diag, Kd.off))

    def min_eigenvalue(self, R: FloatArray, H: BlockTridiagonal) -> float:
        """lambda_min [N m/rad] of ``stability`` alone (the smallest eigenvalue of the joint
        Hessian T^T H T, as the pencil (H, D^T D))."""
        Id = self.joint_metric(R, np.broadcast_to(np.eye(3), (self.n_links, 3, 3)))
        return float(_spatial_kernels.pencil_min(H.diag, H.off, Id.diag, Id.off))

    def stability_dense(self, R: FloatArray, H: BlockTridiagonal) -> tuple[float, float]:
        """(margin [-], lambda_min [N m/rad]) at an equilibrium, in joint coordinates.

        margin: the smallest generalised eigenvalue of (T^T H T, blockdiag K): 1 for the
        unloaded straight chain (whose joint Hessian is K itself), 0 at neutral stability;
        lambda_min: the smallest eigenvalue of T^T H T, what a shape reports as
        ``min_hessian_eigenvalue``. Both have the sign of the smallest eigenvalue of H
        (congruence). Dense, O(N^3): the reference of ``stability``.
        """
        Hq = self.joint_hessian(R, H)
        Kb = sla.block_diag(*self.K)
        margin = float(sla.eigh(Hq, Kb, eigvals_only=True, subset_by_index=[0, 0])[0])
        lam = float(np.linalg.eigvalsh(Hq)[0])
        return margin, lam

    # ---------------------------------------------------------------- design Jacobians
    def design_jacobians(
        self, R: FloatArray, mu: FloatArray, B: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Jacobians of the link gradient g and of the joint torques tau w.r.t. mu and B.

        Returns dg_dmu (N, 3, n, 3) [N m per A m^2], dg_dB (N, 3, 3) [N m/T],
        dtau_dmu (N, 3, n, 3), dtau_dB (N, 3, 3). The magnetic part of g_j is
        ``beta_j x b_j`` with ``beta_j = R_j^T B``: linear in mu at fixed B and in B at fixed
        mu (bilinear), so these are exact; gravity and elasticity do not depend on either.
        """
        N = self.n_links
        dg_dmu, dg_dB = self.gradient_design_jacobians(R, mu, B)
        Q = self.relative(R)
        dtau_dmu = dg_dmu.copy()
        dtau_dB = dg_dB.copy()
        for i in range(N - 2, -1, -1):
            dtau_dmu[i] += np.einsum("ab,bsc->asc", Q[i + 1], dtau_dmu[i + 1])
            dtau_dB[i] += Q[i + 1] @ dtau_dB[i + 1]
        return dg_dmu, dg_dB, dtau_dmu, dtau_dB

    def gradient_design_jacobians(
        self, R: FloatArray, mu: FloatArray, B: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """The first half of ``design_jacobians``: dg_dmu (N, 3, n, 3) [N m per A m^2] and
        dg_dB (N, 3, 3) [N m/T] of the link gradient alone (what the equilibrium's derivative
        needs; the joint torques' recursion is most of ``design_jacobians``' cost)."""
        n, N = self.tentacle.n_segments, self.n_links
        b, beta, _, _ = self._loads(R, mu, B)
        dg_db = hat(beta)  # d(beta x b)/db
        dg_dB = -hat(b) @ np.swapaxes(R, 1, 2)  # d(beta x b)/dB = -[b]x R^T
        dg_dmu = np.zeros((N, 3, n, 3))
        rows = np.arange(N)
        dg_dmu[rows, :, self.segment, :] = self.fraction[:, None, None] * dg_db
        return dg_dmu, dg_dB

    def hessian_design_jacobians(
        self, R: FloatArray, mu: FloatArray, B: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Jacobians of the Hessian's diagonal blocks w.r.t. mu and B (for the stability LMI).

        Only the magnetic load enters them: block j gains ``(b_j . beta_j) I - sym(b_j
        beta_j^T)`` with ``beta_j = R_j^T B``, bilinear in (b_j, B); the off-diagonal blocks
        and the springs do not depend on the design. Returns dD_dmu (N, 3, 3, n, 3)
        [N m/rad per A m^2] and dD_dB (N, 3, 3, 3) [N m/rad per T]."""
        n, N = self.tentacle.n_segments, self.n_links
        b, beta, _, _ = self._loads(R, mu, B)
        eye = np.eye(3)
        # d/db_c: beta_c I - (e_c beta^T + beta e_c^T) / 2
        dD_db = beta[:, None, None, :] * eye[None, :, :, None]
        dD_db -= 0.5 * (
            eye[None, :, None, :] * beta[:, None, :, None]
            + beta[:, :, None, None] * eye[None, None, :, :]
        )
        # d/dB_k: with r_k = R^T e_k (row k of R): (b . r_k) I - (b r_k^T + r_k b^T) / 2
        r = R  # r[j, k, :] = R_j^T e_k
        br = np.einsum("ja,jka->jk", b, r)
        dD_dB = br[:, None, None, :] * eye[None, :, :, None]
        dD_dB -= 0.5 * (
            b[:, :, None, None] * np.swapaxes(r, 1, 2)[:, None, :, :]
            + np.swapaxes(r, 1, 2)[:, :, None, :] * b[:, None, :, None]
        )
        dD_dmu = np.zeros((N, 3, 3, n, 3))
        dD_dmu[np.arange(N), :, :, self.segment, :] = self.fraction[:, None, None, None] * dD_db
        return dD_dmu, dD_dB

    def equilibrium_jacobians(
        self, R: FloatArray, H: BlockTridiagonal, mu: FloatArray, B: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Total derivatives of an equilibrium w.r.t. the design (implicit function theorem).

        At an equilibrium R with positive definite H, the equilibrium moves by the link-local
        rotations ``ddelta_dmu`` (N, 3, n, 3) [rad per A m^2] and ``ddelta_dB`` (N, 3, 3)
        [rad/T]: ``H ddelta = -dg``; at a stationary point the chart's Hessian is the
        covariant one, so this is exact to first order. ProblemError if H is not
        positive definite (no such derivative on an unstable branch)."""
        n, N = self.tentacle.n_segments, self.n_links
        dg_dmu, dg_dB = self.gradient_design_jacobians(R, mu, B)
        rhs = np.concatenate([dg_dmu.reshape(3 * N, 3 * n), dg_dB.reshape(3 * N, 3)], axis=1)
        try:
            c = sla.cholesky_banded(H.banded(), lower=False, check_finite=False)
        except (np.linalg.LinAlgError, sla.LinAlgError, ValueError) as exc:
            raise ProblemError(
                "the Hessian is not positive definite: no equilibrium derivative", ("hessian",)
            ) from exc
        x = -sla.cho_solve_banded((c, False), rhs, check_finite=False)
        return x[:, : 3 * n].reshape(N, 3, n, 3), x[:, 3 * n :].reshape(N, 3, 3)

    def torque_scale(self, mu: FloatArray, B: FloatArray) -> float:
        """The magnitude [N m] of the largest torques in a balance (spring, gravity, magnetic)."""
        mag = float(self.fraction @ np.linalg.norm(mu, axis=1)[self.segment]) * float(
            np.linalg.norm(B)
        )
        return self.k_ref + self._grav_scale + mag


# --------------------------------------------------------------------------- equilibria
@dataclass(slots=True)
class SpatialEquilibrium:
    """A solver outcome: orientations R (N, 3, 3), joint rotations phi (N, 3) [rad], the
    largest joint torque [N m], whether Newton converged, whether the Hessian (link-local
    coordinates) is positive definite there, the iterations, the energy [J] and the Hessian.
    escaped_saddle: the descent had to leave an equilibrium that is not a minimum (where it
    started from a tracked branch, that branch lost its stability)."""

    R: FloatArray
    phi: FloatArray
    torque_norm: float
    converged: bool
    positive_definite: bool
    iterations: int
    energy: float
    hessian: BlockTridiagonal
    escaped_saddle: bool = False


def equilibrium(
    chain: SpatialChain,
    phi0: FloatArray,
    mu: FloatArray,
    B: FloatArray,
    *,
    gradient_tol: float = 1e-11,
    max_newton: int = 100,
    max_step: float = 0.5,
    compiled: bool = True,
) -> SpatialEquilibrium:
    """The energy minimum reached by descent from phi0: modified Newton in the link-local
    coordinates with Armijo backtracking along R_j exp(t delta_j).

    Converged when the joint torques are below gradient_tol * chain.torque_scale on a
    positive definite Hessian. Where the Hessian is indefinite it is shifted past its lowest
    eigenvalue, and near a saddle the step follows the negative-curvature direction downhill.
    Never raises for a hard case: at most max_newton iterations, then converged=False.
    ``max_step`` [rad] caps the largest link rotation of one step. ``compiled`` runs the
    numba kernel (_spatial_kernels.newton); False this function's NumPy iteration, its
    reference.
    """
    mu, B = chain.check(mu, B)
    phi0 = chain.check_rotations(phi0)
    tol = gradient_tol * chain.torque_scale(mu, B)
    scale = float(np.mean(chain.stiffness))
    if compiled:
        R, _, D, off, out = _spatial_kernels.newton(
            phi0,
            chain.K,
            chain.body_moments(mu),
            B,
            chain.lever[:, None] * chain.e_ins,
            chain.g,
            tol,
            max_newton,
            max_step,
            scale,
        )
        phi = np.empty((chain.n_links, 3))
        _spatial_kernels.joint_rotations(R, phi)
        return SpatialEquilibrium(
            R=R,
            phi=phi,
            torque_norm=float(out[1]),
            converged=bool(out[2] > 0.5),
            positive_definite=bool(out[3] > 0.5),
            iterations=int(out[4]),
            energy=float(out[0]),
            hessian=BlockTridiagonal(D, off),
            escaped_saddle=bool(out[5] > 0.5),
        )
    return descend(
        chain,
        chain.orientations(phi0),
        lambda R: chain.evaluate(R, mu, B),
        tol=tol,
        max_newton=max_newton,
        max_step=max_step,
        compiled=False,
    )


def descend(
    chain: SpatialChain,
    R: FloatArray,
    evaluate: Callable[[FloatArray], tuple[float, FloatArray, Any]],
    *,
    tol: float,
    max_newton: int,
    max_step: float,
    step_tol: float | None = None,
    start: tuple[float, FloatArray, Any] | None = None,
    compiled: bool = True,
) -> SpatialEquilibrium:
    """The modified Newton iteration of ``equilibrium`` in NumPy, from the orientations R,
    for any energy: ``evaluate(R)`` gives (U [J], g (N, 3) [N m], H) in the link-local
    coordinates, H a Hessian with ``solve``, ``lowest``, ``lowest_bound`` and ``shifted``
    (the chain's BlockTridiagonal, or a dense one where a position-dependent field couples
    every link: solvers/fieldload.py). Converged when the joint torques are below ``tol``
    [N m] on a positive definite Hessian, or (with ``step_tol`` [rad]) when a positive
    definite step is that short. ``start``: evaluate(R), when the caller has it already.
    ``compiled``: the retraction and the torque norm by solvers/_descend_kernels.py (the
    same numbers to the bit, one call each instead of a dozen NumPy ones); False: NumPy's."""
    if compiled:
        from ._descend_kernels import retract as _retract
        from ._descend_kernels import torque_max

        def retract(R: FloatArray, p: FloatArray) -> FloatArray:
            return _retract(R, np.ascontiguousarray(p, dtype=np.float64))

        def torque_norm(R: FloatArray, g: FloatArray) -> float:
            return float(torque_max(R, np.ascontiguousarray(g, dtype=np.float64)))
    else:
        retract = chain.retract

        def torque_norm(R: FloatArray, g: FloatArray) -> float:
            return float(np.abs(chain.joint_torques(R, g)).max())

    R = np.ascontiguousarray(R, dtype=np.float64)
    scale = float(np.mean(chain.stiffness))
    U, g, H = evaluate(R) if start is None else start
    converged = pd = saddle = False
    it = 0
    for it in range(1, max_newton + 1):  # noqa: B007  (it is reported)
        gn = torque_norm(R, g)
        if not (math.isfinite(gn) and math.isfinite(U)):
            break
        p = H.solve(-g)
        pd = p is not None
        if pd and gn <= tol:
            converged = True
            break
        if p is None:
            lam = H.lowest_bound(1e-2)  # a shift past the lowest eigenvalue
            p = H.shifted(-lam + 1e-3 * scale).solve(-g)
            if p is None:
                p = -g / scale
            if gn <= 1e3 * tol:  # at a saddle: leave it downhill along the soft mode
                saddle = True
                _, v = H.lowest()
                sgn = 0.1 if float(np.sum(g * v)) <= 0.0 else -0.1
                p = p + sgn * v / float(np.max(np.abs(v)))
        pn = float(np.linalg.norm(p, axis=1).max())
        if not math.isfinite(pn):
            break
        if pn > max_step:
            p *= max_step / pn
            pn = max_step
        if pd and pn < 1e-4:
            # in Newton's quadratic region energy differences drown in round-off: take the
            # full step when it lowers the torques
            R_try = retract(R, p)
            U_try, g_try, H_try = evaluate(R_try)
            if torque_norm(R_try, g_try) < gn:
                R, U, g, H = R_try, U_try, g_try, H_try
                continue
        slope = float(np.sum(g * p))
        t = 1.0
        accepted = False
        for _ls in range(40):
            R_try = retract(R, t * p)
            U_try, g_try, H_try = evaluate(R_try)
            if U_try <= U + 1e-4 * t * min(slope, 0.0) or (
                gn <= 1e3 * tol and U_try <= U + 1e-13 * (abs(U) + scale)
            ):
                accepted = True
                break
            t *= 0.5
        if not accepted:
            break
        R, U, g, H = R_try, U_try, g_try, H_try
        if step_tol is not None and pd and pn * t <= step_tol:
            pd = H.solve(-g) is not None
            converged = pd
            break
    gn = torque_norm(R, g)
    if not converged:
        pd = H.solve(-g) is not None
        converged = pd and gn <= 1e3 * tol
    return SpatialEquilibrium(
        R=R,
        phi=chain.joint_rotations(R),
        torque_norm=gn,
        converged=converged,
        positive_definite=pd,
        iterations=it,
        energy=U,
        hessian=H,
        escaped_saddle=saddle,
    )


__all__ = [
    "BlockTridiagonal",
    "SpatialChain",
    "SpatialEnvironment",
    "SpatialEquilibrium",
    "check_spatial_inputs",
    "descend",
    "equilibrium",
    "hat",
    "quaternions",
    "right_jacobian_inverse",
    "so3_exp",
    "so3_log",
]
