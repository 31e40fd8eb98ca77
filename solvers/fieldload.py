"""The load of a position-dependent field source on the planar and the 3-D chain (DESIGN §9).

A `solvers.sources.Source` and its command make a field ``B(x)`` that varies along the
tentacle. Each magnetic link j carries the point dipole ``m_j = R_j b_j`` (world frame;
``b_j = f_j mu_s(j)`` its share of its segment's moment, body frame) at its centre ``c_j``,
and contributes the energy ``-m_j . B(c_j)``: a torque ``m x B(c)`` and the gradient force
``F = grad(m . B)(c)`` (``F_k = m_i G_ik``), which acts through the lever of ``c_j`` on every
proximal joint. The Hessian is dense (a link's position depends on every proximal link) and
carries the field's curvature ``H_ikl = d^2 B_i / dx_k dx_l``.

Coordinates are the chains' own (so the load adds to their elastic and gravity terms):

* planar (`solvers.chain.Chain`, plane z = 0): the absolute link angles ``theta`` (N,). The
  source is evaluated at ``(c_x, c_y, 0)`` and its in-plane components of B, grad B and the
  curvature are kept (§9); `PlanarFieldLoad.out_of_plane` reports what the plane leaves out.
  ``dm_j/dtheta_j = perp(m_j)``, ``dc_j/dtheta_l = W_jl perp(d_l)`` with the lever weight
  ``W_jl = h_l`` for ``l < j``, ``h_j / 2`` for ``l = j`` and 0 beyond.
* 3-D (`solvers.spatial.SpatialChain`): the link-local rotations ``delta`` (N, 3),
  ``R_j -> R_j exp([delta_j]x)``, with the exact second-order expansion in delta (the chain's
  own convention): ``dm_j/d delta_j = -R_j [b_j]x`` and ``dc_j/d delta_l = -W_jl R_l [e]x``
  (``e = e_ins``), plus the second-order terms of ``exp``.

With ``z = (m_j, c_j)`` functions of the coordinates, per link (`docs/sources.md`)::

    d2E = -(d2 m) . B - 2 sym((dm)^T G dc) - m_i H_ikl dc_k dc_l - F . d2 c

Links without magnetic material are skipped. SI units throughout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from .chain import Chain
from .errors import ProblemError
from .model import FloatArray, perp
from .sources import FieldAtLinks, PermanentMagnets, Source
from .spatial import SpatialChain, hat

__all__ = [
    "DenseHessian",
    "PlanarFieldLoad",
    "SpatialFieldLoad",
    "field_at_centres",
    "initial_command",
    "interpolate_command",
]


def _lever_weights(h: FloatArray, pos: np.ndarray) -> FloatArray:
    """W (M, N) [m]: dc_j / d(direction of link l) for the magnetic links j = pos."""
    N, M = len(h), len(pos)
    W = (np.arange(N)[None, :] < pos[:, None]) * h[None, :]
    W = W.astype(np.float64)
    W[np.arange(M), pos] = 0.5 * h[pos]
    return W


# ============================================================================ planar
class PlanarFieldLoad:
    """The field load of ``source`` at ``command`` on the planar chain with moments ``mu``.

    ``evaluate(theta, d, p, hessian=)`` has the signature of the chain's dipole term
    (`solvers._dipole.DipoleTerm`), so the chain adds it to its energy, gradient and (dense)
    Hessian in theta: energy [J], gradient (N,) [N m], Hessian (N, N) [N m/rad].
    ``extra`` (a DipoleTerm) is added as well: the links' own dipole interaction.
    """

    def __init__(
        self,
        chain: Chain,
        mu: FloatArray,
        source: Source,
        command: FloatArray,
        *,
        extra: object | None = None,
    ) -> None:
        self.chain, self.source = chain, source
        self.command = np.asarray(command, dtype=np.float64)
        b = chain.body_moments(np.asarray(mu, dtype=np.float64))
        self.pos = np.flatnonzero(np.any(b != 0.0, axis=1))
        self.body = b[self.pos]
        self.W = _lever_weights(chain.h, self.pos)
        self.extra = extra

    def with_command(self, command: FloatArray) -> PlanarFieldLoad:
        out = object.__new__(PlanarFieldLoad)
        out.__dict__.update(self.__dict__)
        out.command = np.asarray(command, dtype=np.float64)
        return out

    def _moments_centres(
        self, theta: FloatArray, d: FloatArray, p: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        pos, b = self.pos, self.body
        c_, s_ = np.cos(theta[pos]), np.sin(theta[pos])
        m = np.stack([c_ * b[:, 0] - s_ * b[:, 1], s_ * b[:, 0] + c_ * b[:, 1]], -1)
        centre = p[pos] + 0.5 * self.chain.h[pos, None] * d[pos]
        return m, centre

    def sample(self, centres: FloatArray, *, curvature: bool) -> FieldAtLinks:
        """The source at planar points (M, 2) [m], embedded in z = 0."""
        pts = np.column_stack([centres, np.zeros(len(centres))])
        return self.source.at(self.command, pts, curvature=curvature)

    def evaluate(
        self, theta: FloatArray, d: FloatArray, p: FloatArray, *, hessian: bool = True
    ) -> tuple[float, FloatArray, FloatArray | None]:
        N = len(theta)
        g = np.zeros(N)
        Hs = np.zeros((N, N)) if hessian else None
        U = 0.0
        if len(self.pos):
            pos, W = self.pos, self.W
            m, centre = self._moments_centres(theta, d, p)
            B, G, H = self.sample(centre, curvature=hessian).in_plane()
            mB = np.sum(m * B, axis=1)
            U = -float(np.sum(mB))
            mp = perp(m)
            dp = perp(d)
            F = np.einsum("mi,mik->mk", m, G)  # force (M, 2) [N]
            g[pos] -= np.sum(mp * B, axis=1)  # torque (m x B)_z, with the sign of dE
            g -= np.sum(W * (F @ dp.T), axis=0)  # the force through the levers
            if Hs is not None and H is not None:
                Hs[pos, pos] += mB  # -(d2 m) . B, d2 m / dtheta^2 = -m
                X = W * np.einsum("mi,mik,nk->mn", mp, G, dp)  # (dm)^T G dc, (M, N)
                Hs[pos, :] -= X
                Hs[:, pos] -= X.T
                C = W[:, :, None] * dp[None]  # dc_j / dtheta_l (M, N, 2)
                Hm = np.einsum("mi,mikl->mkl", m, H)
                A = np.einsum("mkl,mnl->mkn", Hm, C).reshape(-1, N)
                Hs -= np.swapaxes(C, 1, 2).reshape(-1, N).T @ A
                Hs[np.arange(N), np.arange(N)] += np.sum(W * (F @ d.T), axis=0)  # -F . d2c
        if self.extra is not None:
            Ue, ge, He = self.extra.evaluate(theta, d, p, hessian=hessian)  # type: ignore[attr-defined]
            U += Ue
            g += ge
            if Hs is not None and He is not None:
                Hs += He
        return U, g, Hs

    def field_at_links(self, theta: FloatArray) -> FloatArray:
        """B (N, 2) [T] in-plane at every link centre (magnetic or not), position order."""
        centres = self.chain.centres(theta)
        return self.sample(centres, curvature=False).field_t[:, :2]

    def out_of_plane(self, theta: FloatArray) -> tuple[float, float]:
        """(max |B_z| [T] at the link centres, max |F_z| [N] on the magnetic links): what the
        plane z = 0 leaves out (§9's warning)."""
        d, p = self.chain.kinematics(theta)
        if not len(self.pos):
            return float(
                np.max(
                    np.abs(self.sample(self.chain.centres(theta), curvature=False).field_t[:, 2])
                )
            ), 0.0
        m, centre = self._moments_centres(theta, d, p)
        fa = self.sample(self.chain.centres(theta), curvature=False)
        fm = self.sample(centre, curvature=False)
        bz = float(np.max(np.abs(fa.field_t[:, 2])))
        return bz, fm.out_of_plane(m)[1]

    def field_scale(self, theta: FloatArray) -> float:
        """The largest |B| [T] at the magnetic links (for the solver's torque scale)."""
        if not len(self.pos):
            return 0.0
        d, p = self.chain.kinematics(theta)
        _, centre = self._moments_centres(theta, d, p)
        return float(np.max(np.linalg.norm(self.sample(centre, curvature=False).field_t, axis=1)))


# ============================================================================ 3-D
@dataclass(slots=True)
class DenseHessian:
    """A symmetric (3N, 3N) Hessian in the link-local coordinates, stored dense (a
    position-dependent field couples every pair of links). Duck-types the parts of
    `solvers.spatial.BlockTridiagonal` the solvers use: full, solve, lowest."""

    matrix: FloatArray

    def full(self) -> FloatArray:
        return self.matrix

    def solve(self, rhs: FloatArray) -> FloatArray | None:
        """H^-1 rhs (rhs (N, 3) or (3N, k)) by Cholesky, or None if not positive definite."""
        shape = rhs.shape
        r = rhs.reshape(len(self.matrix), -1)
        try:
            c = sla.cho_factor(self.matrix, check_finite=False)
        except (np.linalg.LinAlgError, sla.LinAlgError, ValueError):
            return None
        x = sla.cho_solve(c, r, check_finite=False)
        if not np.all(np.isfinite(x)):
            return None
        return x.reshape(shape)

    def lowest(self) -> tuple[float, FloatArray]:
        w, V = sla.eigh(self.matrix, subset_by_index=[0, 0])
        return float(w[0]), V[:, 0].reshape(-1, 3)

    def shifted(self, shift: float) -> DenseHessian:
        return DenseHessian(self.matrix + shift * np.eye(len(self.matrix)))


class SpatialFieldLoad:
    """The field load of ``source`` at ``command`` on the 3-D chain with moments ``mu``.

    ``evaluate(R)`` returns the energy [J], the gradient (N, 3) [N m] and the dense Hessian
    (3N, 3N) [N m/rad] in the link-local coordinates delta: the exact second-order expansion
    of ``-sum_j m_j . B(c_j)`` at ``R exp([delta]x)``.
    """

    def __init__(
        self, chain: SpatialChain, mu: FloatArray, source: Source, command: FloatArray
    ) -> None:
        self.chain, self.source = chain, source
        self.command = np.asarray(command, dtype=np.float64)
        b = chain.body_moments(np.asarray(mu, dtype=np.float64))
        self.pos = np.flatnonzero(np.any(b != 0.0, axis=1))
        self.body = b[self.pos]
        self.W = _lever_weights(chain.h, self.pos)

    def with_command(self, command: FloatArray) -> SpatialFieldLoad:
        out = object.__new__(SpatialFieldLoad)
        out.__dict__.update(self.__dict__)
        out.command = np.asarray(command, dtype=np.float64)
        return out

    def _moments_centres(self, R: FloatArray) -> tuple[FloatArray, FloatArray]:
        d, p = self.chain.kinematics(R)
        pos = self.pos
        m = np.einsum("mab,mb->ma", R[pos], self.body)
        return m, p[pos] + 0.5 * self.chain.h[pos, None] * d[pos]

    def evaluate(
        self, R: FloatArray, *, hessian: bool = True
    ) -> tuple[float, FloatArray, FloatArray | None]:
        N = self.chain.n_links
        g = np.zeros((N, 3))
        Hs = np.zeros((N, 3, N, 3)) if hessian else None
        if not len(self.pos):
            return 0.0, g, (None if Hs is None else Hs.reshape(3 * N, 3 * N))
        pos, W, b, e = self.pos, self.W, self.body, self.chain.e_ins
        m, centre = self._moments_centres(R)
        fa = self.source.at(self.command, centre, curvature=hessian)
        B, G, H = fa.field_t, fa.gradient_t_per_m, fa.curvature_t_per_m2
        Rm = R[pos]
        beta = np.einsum("mab,ma->mb", Rm, B)  # R_j^T B(c_j)
        U = -float(np.sum(m * B))
        F = np.einsum("mi,mik->mk", m, G)
        g[pos] += np.cross(beta, b)
        u = np.einsum("aik,ai->ak", R, W.T @ F)  # R_a^T sum_j W_ja F_j
        g += np.cross(u, e)
        if Hs is None or H is None:
            return U, g, None
        M = len(pos)
        eye = np.eye(3)
        # -(d2 m) . B: (beta . b) I - sym(b beta^T), on the link's own block
        bb = np.sum(beta * b, axis=1)
        own = bb[:, None, None] * eye - 0.5 * (
            np.einsum("ma,mb->mab", b, beta) + np.einsum("ma,mb->mab", beta, b)
        )
        Hs[pos, :, pos, :] += own
        # -(dm)^T G dc - transpose: block (j, a) += W_ja [b_j]x R_j^T G_j R_a [e]x
        Re = R @ hat(e)  # (N, 3, 3): R_a [e]x
        P = hat(b) @ np.swapaxes(Rm, 1, 2) @ G  # (M, 3, 3)
        X = W[:, None, :, None] * np.einsum("mik,nkl->minl", P, Re)  # (M, 3, N, 3)
        Hs[pos] += X
        Hs[:, :, pos, :] += np.transpose(X, (2, 3, 0, 1))
        # -m_i H_ikl dc_k dc_l with dc_j / d delta_a = -W_ja R_a [e]x
        Hm = np.einsum("mi,mikl->mkl", m, H)
        C = (W[:, None, :, None] * np.swapaxes(Re, 0, 1)[None]).reshape(M, 3, 3 * N)
        A = np.einsum("mkl,mlA->mkA", Hm, C).reshape(3 * M, 3 * N)
        Hs -= (C.reshape(3 * M, 3 * N).T @ A).reshape(N, 3, N, 3)
        # -F . d2c: the second-order term of exp([delta_a]x) e in c_j
        ue = u @ e
        quad = 0.5 * (np.einsum("na,b->nab", u, e) + np.einsum("a,nb->nab", e, u))
        quad -= ue[:, None, None] * eye
        Hs[np.arange(N), :, np.arange(N), :] -= quad
        return U, g, Hs.reshape(3 * N, 3 * N)

    def field_at_links(self, R: FloatArray) -> FloatArray:
        """B (N, 3) [T] at every link centre, position order."""
        return self.source.at(self.command, self.chain.centres(R), curvature=False).field_t

    def field_scale(self, R: FloatArray) -> float:
        if not len(self.pos):
            return 0.0
        _, centre = self._moments_centres(R)
        fa = self.source.at(self.command, centre, curvature=False)
        return float(np.max(np.linalg.norm(fa.field_t, axis=1)))


def field_at_centres(source: Source, command: FloatArray, centres: FloatArray) -> FloatArray:
    """B (N, dim) [T] of ``source`` at link centres (N, 2) (plane z = 0) or (N, 3)."""
    c = np.asarray(centres, dtype=np.float64)
    if c.shape[1] == 2:
        return source.at(command, np.column_stack([c, np.zeros(len(c))]), curvature=False).field_t[
            :, :2
        ]
    return source.at(command, c, curvature=False).field_t


# ============================================================================ commands
def initial_command(source: Source, first: FloatArray) -> FloatArray:
    """The command before step 1: zero for a source that can be switched off (uniform field,
    coils), the first command for permanent magnets (DESIGN §8: they are never off)."""
    first = np.asarray(first, dtype=np.float64)
    if isinstance(source, PermanentMagnets):
        return first.copy()
    return np.zeros_like(first)


def interpolate_command(source: Source, c0: FloatArray, c1: FloatArray, s: float) -> FloatArray:
    """The command a share ``s`` in [0, 1] of the way from c0 to c1 (DESIGN §9): currents and
    uniform fields linearly; magnet poses linearly in position and by the shortest rotation
    (slerp) in orientation."""
    c0 = np.asarray(c0, dtype=np.float64)
    c1 = np.asarray(c1, dtype=np.float64)
    if not isinstance(source, PermanentMagnets):
        return c0 + s * (c1 - c0)
    out = np.empty_like(c1)
    out[:, :3] = c0[:, :3] + s * (c1[:, :3] - c0[:, :3])
    for k in range(len(c1)):
        q0 = c0[k, 3:] / np.linalg.norm(c0[k, 3:])
        q1 = c1[k, 3:] / np.linalg.norm(c1[k, 3:])
        dot = float(q0 @ q1)
        if dot < 0.0:  # the shortest rotation: q and -q are the same orientation
            q1, dot = -q1, -dot
        if dot > 1.0 - 1e-12:
            q = q0 + s * (q1 - q0)
        else:
            om = math.acos(min(dot, 1.0))
            q = (math.sin((1 - s) * om) * q0 + math.sin(s * om) * q1) / math.sin(om)
        out[k, 3:] = q / np.linalg.norm(q)
    return out


def _check_source(source: object) -> Source:
    if not isinstance(source, Source):
        raise ProblemError(
            "source must be a solvers.sources Source (Uniform, Coils, PermanentMagnets)",
            ("source",),
        )
    return source
