"""Magnetic dipole-dipole interaction between the magnetic parts of the rod (optional term).

Every magnetic element ``a`` of the discretised rod carries the point dipole
``m_a = R(theta_a) b_a`` [A m^2] (``b_a`` its share of its segment's moment, body frame) at
its centre ``c_a`` [m]. Elements of *different* segments interact with the energy

    phi_ab = mu0 / (4 pi) * [ (m_a . m_b) / |r|^3 - 3 (m_a . r)(m_b . r) / |r|^5 ],
    r = c_b - c_a,

the midpoint rule of the double integral over the two magnetic parts. Pairs inside one
magnetic part are left out on purpose: the self-interaction of a uniformly magnetised part is
part of its measured remanence, and its point-dipole sum diverges like 1/h as the elements
shrink. Distinct parts are separated by plain silicone, so the kernel is smooth there and the
sum converges at second order like the rest of the discretisation.

Derivatives in the absolute element angles ``theta`` (position-indexed, proximal first) use
the chain rule through z = (c_a, m_a):  dz/dtheta is the Jacobian J and
``H_theta = J^T (d^2 phi / dz^2) J + sum_z (d phi / dz) d^2 z / dtheta^2``; the last term is
diagonal in theta because every centre and moment is a sum of functions of single angles.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

_K_DIPOLE = 1e-7  # [T m / A] mu0 / (4 pi)


def _perp(a: FloatArray) -> FloatArray:
    return np.stack([-a[..., 1], a[..., 0]], -1)


def _suffix_sum(a: FloatArray) -> FloatArray:
    return np.cumsum(a[::-1], axis=0)[::-1]


class DipoleTerm:
    """The interaction energy of the magnetic elements at one rod layout.

    Parameters
    ----------
    length : (N,) [m] element lengths, position-indexed (0 = at the insertion point)
    body_moment : (N, 2) [A m^2] body-frame moment of each element (zero if not magnetic)
    segment : (N,) 0-based segment of each element
    """

    def __init__(self, length: FloatArray, body_moment: FloatArray, segment: NDArray[np.int64]):
        self.h = np.asarray(length, dtype=np.float64)
        self.n = len(self.h)
        mag = np.flatnonzero(np.any(body_moment != 0.0, axis=1))
        self.pos = mag  # positions of the magnetic elements, ascending
        self.body = np.asarray(body_moment, dtype=np.float64)[mag]
        ia, ib = np.triu_indices(len(mag), 1)
        keep = segment[mag][ia] != segment[mag][ib]
        self.ia, self.ib = ia[keep], ib[keep]
        M = len(mag)
        # W[a, l] = d c_a / d(h_l perp(d_l)): 1 for elements proximal of a, 1/2 for a itself
        W = (np.arange(self.n)[None, :] < mag[:, None]).astype(np.float64)
        W[np.arange(M), mag] = 0.5
        self.W = W

    @property
    def n_pairs(self) -> int:
        return len(self.ia)

    def evaluate(
        self, theta: FloatArray, d: FloatArray, p: FloatArray, *, hessian: bool = True
    ) -> tuple[float, FloatArray, FloatArray | None]:
        """Energy [J], gradient (N,) [N m] and dense Hessian (N, N) [N m] in theta.

        d (N, 2) are the unit element directions and p (N+1, 2) the node positions at theta.
        """
        N = self.n
        g = np.zeros(N)
        if self.n_pairs == 0:
            return 0.0, g, (np.zeros((N, N)) if hessian else None)
        pos, ia, ib = self.pos, self.ia, self.ib
        M = len(pos)
        c_, s_ = np.cos(theta[pos]), np.sin(theta[pos])
        b = self.body
        m = np.stack([c_ * b[:, 0] - s_ * b[:, 1], s_ * b[:, 0] + c_ * b[:, 1]], -1)  # world
        centre = p[pos] + 0.5 * self.h[pos, None] * d[pos]
        r = centre[ib] - centre[ia]
        ma, mb = m[ia], m[ib]
        rho2 = np.einsum("pi,pi->p", r, r)
        inv2 = 1.0 / rho2
        inv3 = inv2 / np.sqrt(rho2)
        inv5 = inv3 * inv2
        inv7 = inv5 * inv2
        A = np.einsum("pi,pi->p", ma, mb)
        a = np.einsum("pi,pi->p", ma, r)
        bb = np.einsum("pi,pi->p", mb, r)
        k = _K_DIPOLE
        U = float(k * np.sum(A * inv3 - 3.0 * a * bb * inv5))
        dma = k * (mb * inv3[:, None] - 3.0 * (bb * inv5)[:, None] * r)
        dmb = k * (ma * inv3[:, None] - 3.0 * (a * inv5)[:, None] * r)
        dr = k * (
            -3.0 * (A * inv5)[:, None] * r
            - 3.0 * inv5[:, None] * (ma * bb[:, None] + mb * a[:, None])
            + 15.0 * (a * bb * inv7)[:, None] * r
        )
        Fm = np.zeros((M, 2))
        np.add.at(Fm, ia, dma)
        np.add.at(Fm, ib, dmb)
        Fc = np.zeros((M, 2))
        np.add.at(Fc, ia, -dr)
        np.add.at(Fc, ib, dr)
        # gradient: moments rotate with their own angle, centres move with every proximal angle
        g[pos] += np.einsum("ai,ai->a", Fm, _perp(m))
        Fc_full = np.zeros((N, 2))
        Fc_full[pos] = Fc
        lever_force = _suffix_sum(Fc_full) - 0.5 * Fc_full  # sum_{a > l} Fc_a + Fc_l / 2
        hp = self.h[:, None] * _perp(d)
        g += np.einsum("li,li->l", hp, lever_force)
        if not hessian:
            return U, g, None
        # ---- Hessian: J^T Hz J + diagonal second-derivative terms
        diag = np.zeros(N)
        diag[pos] -= np.einsum("ai,ai->a", Fm, m)
        diag -= np.einsum("li,li->l", self.h[:, None] * d, lever_force)
        eye = np.eye(2)
        rr = np.einsum("pi,pj->pij", r, r)
        H_mamb = k * (eye * inv3[:, None, None] - 3.0 * inv5[:, None, None] * rr)
        H_mar = k * (
            -3.0
            * inv5[:, None, None]
            * (np.einsum("pi,pj->pij", mb, r) + np.einsum("pi,pj->pij", r, mb))
            - 3.0 * (bb * inv5)[:, None, None] * eye
            + 15.0 * (bb * inv7)[:, None, None] * rr
        )
        H_mbr = k * (
            -3.0
            * inv5[:, None, None]
            * (np.einsum("pi,pj->pij", ma, r) + np.einsum("pi,pj->pij", r, ma))
            - 3.0 * (a * inv5)[:, None, None] * eye
            + 15.0 * (a * inv7)[:, None, None] * rr
        )
        s_ab = ma * bb[:, None] + mb * a[:, None]
        H_rr = k * (
            -3.0 * A[:, None, None] * (eye * inv5[:, None, None] - 5.0 * inv7[:, None, None] * rr)
            - 3.0
            * inv5[:, None, None]
            * (np.einsum("pi,pj->pij", ma, mb) + np.einsum("pi,pj->pij", mb, ma))
            + 15.0
            * inv7[:, None, None]
            * (np.einsum("pi,pj->pij", s_ab, r) + np.einsum("pi,pj->pij", r, s_ab))
            + 15.0 * (a * bb * inv7)[:, None, None] * eye
            - 105.0 * (a * bb * inv7 * inv2)[:, None, None] * rr
        )
        # z blocks: 0..M-1 centres, M..2M-1 moments; r = c_b - c_a
        ca, cb, qa, qb = ia, ib, ia + M, ib + M
        H_rma = np.transpose(H_mar, (0, 2, 1))  # [r_i, ma_j]
        H_rmb = np.transpose(H_mbr, (0, 2, 1))
        H_mbma = np.transpose(H_mamb, (0, 2, 1))
        Hz = np.zeros((2 * M, 2 * M, 2, 2))
        for rr_idx, cc_idx, blk in (
            (ca, ca, H_rr),
            (cb, cb, H_rr),
            (ca, cb, -H_rr),
            (cb, ca, -H_rr),
            (ca, qa, -H_rma),
            (cb, qa, H_rma),
            (ca, qb, -H_rmb),
            (cb, qb, H_rmb),
            (qa, ca, -H_mar),
            (qa, cb, H_mar),
            (qb, ca, -H_mbr),
            (qb, cb, H_mbr),
            (qa, qb, H_mamb),
            (qb, qa, H_mbma),
        ):
            np.add.at(Hz, (rr_idx, cc_idx), blk)
        Hz = Hz.transpose(0, 2, 1, 3).reshape(4 * M, 4 * M)
        J = np.zeros((2 * M, 2, N))
        J[:M] = self.W[:, None, :] * hp.T[None, :, :]
        J[M + np.arange(M), :, pos] = _perp(m)
        J = J.reshape(4 * M, N)
        H = J.T @ Hz @ J
        H[np.arange(N), np.arange(N)] += diag
        return U, g, H


def dipole_energy_direct(
    centres: FloatArray, moments: FloatArray, segment: NDArray[np.int64]
) -> float:
    """Reference double loop of the same energy (for tests): point dipoles, distinct segments."""
    U = 0.0
    for i in range(len(centres)):
        for j in range(i + 1, len(centres)):
            if segment[i] == segment[j]:
                continue
            r = centres[j] - centres[i]
            rho = math.hypot(r[0], r[1])
            U += _K_DIPOLE * (
                moments[i] @ moments[j] / rho**3
                - 3.0 * (moments[i] @ r) * (moments[j] @ r) / rho**5
            )
    return U
