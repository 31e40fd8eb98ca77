"""The loops' per-ampere pass of `solvers._fields` restricted to what a planar chain reads.

A planar field load (solvers/fieldload.py, DESIGN §9) reads the field's in-plane gradient
``G[i, j]`` and curvature ``H[i, j, k]`` for i, j, k in {x, y} only: 4 of G's 9 entries and
(with H's symmetry in j, k) 6 of the 18 computed ones. This kernel is `_fields._loops_per_ampere`
with the other entries skipped: every entry it computes is the same expression, accumulated
over the same nodes in the same order, so it equals that kernel's to the bit (tested with
array_equal); the skipped entries are set to NaN, so a reader of them fails loudly. ``B`` is
computed whole (the field limit and the solver's torque scale read |B| with its z part).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ._fields import K_DIPOLE


@njit(cache=True)
def planar_loops_per_ampere(
    centers, frames, radii, weights, counts, points, curvature, columns, A, GA, HA
):  # pragma: no cover - compiled
    """`_fields._loops_per_ampere`'s arguments and layout; G's and H's out-of-plane entries
    NaN (module docstring)."""
    N = points.shape[0]
    b = np.empty(3)
    g = np.empty((2, 2))
    h = np.empty((2, 2, 2))
    r = np.empty(3)
    u = np.empty(3)
    D = np.empty((3, 3))
    nodes = np.empty((counts.max(), 3))
    dls = np.empty((counts.max(), 3))
    nan = np.nan
    for c in range(centers.shape[0]):
        Q = counts[c]
        col = columns[c]
        a = radii[c]
        k_dl = K_DIPOLE * 2.0 * math.pi / Q * a * weights[c]
        for q in range(Q):
            th = 2.0 * math.pi * (q + 0.5) / Q
            ct, st = math.cos(th), math.sin(th)
            for i in range(3):
                nodes[q, i] = centers[c, i] + a * (ct * frames[c, i, 0] + st * frames[c, i, 1])
                dls[q, i] = k_dl * (-st * frames[c, i, 0] + ct * frames[c, i, 1])
        for n in range(N):
            b[:] = 0.0
            g[:, :] = 0.0
            if curvature:
                h[:, :, :] = 0.0
            for q in range(Q):
                a0, a1, a2 = dls[q, 0], dls[q, 1], dls[q, 2]
                for i in range(3):
                    r[i] = points[n, i] - nodes[q, i]
                D[0, 0], D[0, 1], D[0, 2] = 0.0, -a2, a1
                D[1, 0], D[1, 1], D[1, 2] = a2, 0.0, -a0
                D[2, 0], D[2, 1], D[2, 2] = -a1, a0, 0.0
                u[0] = a1 * r[2] - a2 * r[1]
                u[1] = a2 * r[0] - a0 * r[2]
                u[2] = a0 * r[1] - a1 * r[0]
                inv = 1.0 / math.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
                i3 = inv * inv * inv
                i5 = i3 * inv * inv
                for i in range(3):
                    b[i] += u[i] * i3
                for i in range(2):
                    for j in range(2):
                        g[i, j] += D[i, j] * i3 - 3.0 * u[i] * r[j] * i5
                if curvature:
                    i7 = i5 * inv * inv
                    for i in range(2):
                        ui5 = 3.0 * u[i] * i5
                        ui7 = 15.0 * u[i] * i7
                        for j in range(2):
                            for k in range(j, 2):
                                v = -3.0 * (D[i, j] * r[k] + D[i, k] * r[j]) * i5
                                v += ui7 * r[j] * r[k]
                                if j == k:
                                    v -= ui5
                                h[i, j, k] += v
            for i in range(3):
                A[n, i, col] = b[i]
                for j in range(3):
                    GA[n, i, j, col] = g[i, j] if i < 2 and j < 2 else nan
                if curvature:
                    for j in range(3):
                        for k in range(3):
                            HA[n, i, j, k, col] = nan
                    if i < 2:
                        for j in range(2):
                            for k in range(j, 2):
                                HA[n, i, j, k, col] = h[i, j, k]
                                HA[n, i, k, j, col] = h[i, j, k]
