"""Field kernels of the field sources: point dipoles, circular loops, magnets (private).

Every kernel returns the field ``B`` (N, 3) [T], its gradient ``G`` (N, 3, 3) [T/m] with
``G[n, i, j] = dB_i / dx_j`` and its curvature ``H`` (N, 3, 3, 3) [T/m^2] with
``H[n, i, j, k] = d^2 B_i / dx_j dx_k`` at N points, in the world frame.

* Point dipoles: closed forms.
* Circular loops: ``B``, ``G`` and ``H`` from the trapezoidal rule of the Biot-Savart
  integral, differentiated under the integral sign, in one compiled pass. The integrand is
  periodic and analytic in the loop angle within a strip of half-width
  ``sigma = acosh((rho^2 + a^2 + z^2) / (2 a rho))`` (the complex angle where
  ``|p - l(theta)| = 0``), so the rule converges like ``exp(-sigma n)``: the node count is
  chosen from the smallest ``sigma`` over the points for round-off accuracy. magpylib's loop
  field (exact elliptic integrals, Ortner et al. 2023; `loops_field_magpylib`) is the
  independent check the tests and benchmarks hold the quadrature's ``B`` to (round-off).
* Magnets: ``B`` from magpylib's core functions (the cylinder's compiled, the same numbers to
  the bit: `solvers._magnet_kernels`); ``G`` and ``H`` by central differences of it in
  x and y, with steps set by the distance to the magnet, the z derivatives from the field
  being curl- and divergence-free (see `magnet_field`).

mu0 is scipy's (CODATA), the constant magpylib uses, so every kernel agrees with magpylib to
round-off.
"""

from __future__ import annotations

import math

import magpylib as magpy
import numpy as np
from numba import njit
from numpy.typing import NDArray
from scipy.constants import mu_0
from scipy.spatial.transform import Rotation

from ._magnet_kernels import cylinder_local_b, stencil_derivatives, stencil_points

FloatArray = NDArray[np.float64]

K_DIPOLE = mu_0 / (4.0 * math.pi)  # [T m / A]
_EYE = np.eye(3)


# ----------------------------------------------------------------------------- rotations
def quat_to_matrix(q: FloatArray) -> FloatArray:
    """Rotation matrix (..., 3, 3) of unit quaternions ``[w, x, y, z]`` (..., 4) (normalised
    here): the closed form, as scipy's Rotation gives it, without its per-call cost."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    R = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return R.reshape(*q.shape[:-1], 3, 3)


def quat_retract(q: FloatArray, rotvec: FloatArray) -> FloatArray:
    """``exp([rotvec]x) * R(q)`` as a quaternion ``[w, x, y, z]``: a rotation in the world frame."""
    r = Rotation.from_rotvec(rotvec) * Rotation.from_quat(np.roll(q, -1))
    out = np.roll(r.as_quat(), 1)
    return out if out[0] >= 0 else -out


def frame_from_normal(normal: FloatArray) -> FloatArray:
    """A rotation matrix whose third column is the unit ``normal`` (columns u, v, n)."""
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    helper = _EYE[int(np.argmin(np.abs(n)))]
    u = np.cross(helper, n)
    u /= np.linalg.norm(u)
    return np.column_stack([u, np.cross(n, u), n])


# ----------------------------------------------------------------------------- dipoles
def dipole_field(
    positions: FloatArray, moments: FloatArray, points: FloatArray, *, curvature: bool = True
) -> tuple[FloatArray, FloatArray, FloatArray | None]:
    """Summed field of point dipoles ``moments`` (D, 3) [A m^2] at ``positions`` (D, 3) [m].

    ``B = k (3 (m.r) r / r^5 - m / r^3)``, ``k = mu0 / 4 pi``, r = p - position; G and H are its
    exact derivatives (fully symmetric and trace-free away from the dipoles).
    """
    r = points[:, None, :] - positions[None, :, :]  # (N, D, 3)
    r2 = np.einsum("ndi,ndi->nd", r, r)
    inv = 1.0 / np.sqrt(r2)
    i3, i5, i7 = inv**3, inv**5, inv**7
    m = np.broadcast_to(moments[None], r.shape)
    s = np.einsum("ndi,ndi->nd", m, r)  # m . r
    B = K_DIPOLE * (3 * (s * i5)[..., None] * r - i3[..., None] * m).sum(axis=1)
    # sums over the dipoles as matrix products: [n, d] weights times per-dipole tensors
    rm = r[..., :, None] * m[..., None, :]  # (N, D, 3, 3) r_i m_j
    rr = r[..., :, None] * r[..., None, :]
    G = (
        3 * np.einsum("nd,ndij->nij", i5, rm + rm.transpose(0, 1, 3, 2))
        + 3 * np.einsum("nd->n", s * i5)[:, None, None] * _EYE
        - 15 * np.einsum("nd,ndij->nij", s * i7, rr)
    )
    G *= K_DIPOLE
    if not curvature:
        return B, G, None
    m5 = np.einsum("nd,ndi->ni", i5, m)  # sum_d m / r^5
    s7r = np.einsum("nd,ndi->ni", s * i7, r)  # sum_d (m.r) r / r^7
    mrr = np.einsum("nd,ndi,ndjk->nijk", i7, m, rr)  # sum_d m_i r_j r_k / r^7
    rrr = np.einsum("nd,ndi,ndjk->nijk", s * inv**9, r, rr)  # sum_d (m.r) r_i r_j r_k / r^9

    def sym(v: FloatArray) -> FloatArray:  # v_i d_jk + v_j d_ik + v_k d_ij
        t = v[:, :, None, None] * _EYE
        return t + t.transpose(0, 2, 1, 3) + t.transpose(0, 2, 3, 1)

    H = (
        3 * sym(m5)
        - 15 * (mrr + mrr.transpose(0, 2, 1, 3) + mrr.transpose(0, 3, 2, 1) + sym(s7r))
        + 105 * rrr
    )
    return B, G, K_DIPOLE * H


# ----------------------------------------------------------------------------- loops
_QUADRATURE_EXPONENT = 45.0  # exp(-45) ~ 3e-20: round-off dominates even near the wire
_MIN_NODES = 24
MAX_NODES = 1 << 16


def loop_nodes(center: FloatArray, frame: FloatArray, radius: float, points: FloatArray) -> int:
    """Trapezoidal node count for round-off accuracy at every point (see the module notes)."""
    local = (points - center) @ frame
    rho = np.hypot(local[:, 0], local[:, 1])
    with np.errstate(divide="ignore"):
        c = (rho**2 + radius**2 + local[:, 2] ** 2) / (2 * radius * rho)
    sigma = float(np.min(np.arccosh(np.maximum(c, 1.0))))
    if sigma <= 0.0:
        return MAX_NODES + 1  # a point on the wire: the caller reports it
    return max(_MIN_NODES, math.ceil(_QUADRATURE_EXPONENT / sigma) + 8)


def loops_nodes(
    centers: FloatArray, frames: FloatArray, radii: FloatArray, points: FloatArray
) -> np.ndarray:
    """`loop_nodes` of C loops at once (C,), compiled (a coil set's Python loop over its
    coils, or even one array pass, cost more than the quadrature itself)."""
    return _loops_nodes(
        np.ascontiguousarray(centers, dtype=np.float64),
        np.ascontiguousarray(frames, dtype=np.float64),
        np.ascontiguousarray(radii, dtype=np.float64),
        np.ascontiguousarray(points, dtype=np.float64),
    )


@njit(cache=True)
def _loops_nodes(centers, frames, radii, points):  # pragma: no cover - compiled
    C, N = centers.shape[0], points.shape[0]
    out = np.empty(C, dtype=np.int64)
    for c in range(C):
        a = radii[c]
        sigma = np.inf
        for n in range(N):
            x = y = z = 0.0
            for i in range(3):
                d = points[n, i] - centers[c, i]
                x += d * frames[c, i, 0]
                y += d * frames[c, i, 1]
                z += d * frames[c, i, 2]
            rho = math.sqrt(x * x + y * y)
            if rho == 0.0:
                continue  # on the axis: the integrand is constant in the angle
            v = (rho * rho + a * a + z * z) / (2.0 * a * rho)
            s = math.acosh(v) if v > 1.0 else 0.0
            sigma = min(sigma, s)
        if sigma <= 0.0:
            out[c] = MAX_NODES + 1  # a point on the wire: the caller reports it
        elif sigma == np.inf:
            out[c] = _MIN_NODES
        else:
            out[c] = max(_MIN_NODES, math.ceil(_QUADRATURE_EXPONENT / sigma) + 8)
    return out


def loop_field_quadrature(
    center: FloatArray,
    frame: FloatArray,
    radius: float,
    points: FloatArray,
    n_nodes: int,
    *,
    curvature: bool = True,
) -> tuple[FloatArray, FloatArray, FloatArray | None]:
    """B, G, H of one loop carrying 1 A (counter-clockwise about ``frame[:, 2]``).

    ``B(p) = mu0/(4 pi) sum_q dl_q x r_q / |r_q|^3``, ``r_q = p - l(theta_q)``, at equally
    spaced ``theta_q``; with ``u = dl x r`` and ``D = [dl]_x`` (so ``du_i/dr_j = D_ij``):
    ``dB_i/dx_j ~ D_ij / r^3 - 3 u_i r_j / r^5`` and
    ``d2B_i/dx_j dx_k ~ -3 (D_ij r_k + D_ik r_j + u_i delta_jk) / r^5 + 15 u_i r_j r_k / r^7``.
    """
    n_nodes = int(n_nodes)
    A = np.empty((len(points), 3, 1))
    GA = np.empty((len(points), 3, 3, 1))
    HA = np.empty((len(points), 3, 3, 3, 1)) if curvature else None
    loops_per_ampere(
        np.asarray(center, dtype=np.float64)[None],
        np.asarray(frame, dtype=np.float64)[None],
        np.array([radius], dtype=np.float64),
        np.ones(1),
        np.array([n_nodes]),
        np.asarray(points, dtype=np.float64),
        A,
        GA,
        HA,
        np.zeros(1, dtype=np.int64),
    )
    return A[..., 0], GA[..., 0], None if HA is None else HA[..., 0]


def loops_per_ampere(
    centers: FloatArray,
    frames: FloatArray,
    radii: FloatArray,
    weights: FloatArray,
    counts: np.ndarray,
    points: FloatArray,
    A: FloatArray,
    GA: FloatArray,
    HA: FloatArray | None,
    columns: np.ndarray,
) -> None:
    """`loop_field_quadrature` of C loops, each with its own node count ``counts`` (C,) and
    scaled by ``weights`` (C,) (turns), written straight into the coil-set layout: loop c
    into column ``columns[c]`` of A (N, 3, C') [T/A], GA (N, 3, 3, C') and HA (N, 3, 3, 3,
    C') (None: no curvature). One compiled pass, no intermediate arrays (`Coils.per_ampere`
    calls it once per Newton step)."""
    H = HA if HA is not None else np.zeros((0, 3, 3, 3, 1))
    _loops_per_ampere(
        np.ascontiguousarray(centers, dtype=np.float64),
        np.ascontiguousarray(frames, dtype=np.float64),
        np.ascontiguousarray(radii, dtype=np.float64),
        np.ascontiguousarray(weights, dtype=np.float64),
        np.ascontiguousarray(counts, dtype=np.int64),
        np.ascontiguousarray(points, dtype=np.float64),
        HA is not None,
        np.ascontiguousarray(columns, dtype=np.int64),
        A,
        GA,
        H,
    )


@njit(cache=True)
def _loops_per_ampere(
    centers, frames, radii, weights, counts, points, curvature, columns, A, GA, HA
):  # pragma: no cover - compiled
    """The Biot-Savart sums of `loop_field_quadrature` per loop with its own nodes, accumulated
    locally and stored once per point; H's symmetric pair (j, k) computed once (every entry:
    `loops_per_ampere_in` with dim 3)."""
    loops_per_ampere_in(centers, frames, radii, weights, counts, points, curvature, columns,
                        A, GA, HA, 3)


@njit(cache=True)
def loops_per_ampere_in(
    centers, frames, radii, weights, counts, points, curvature, columns, A, GA, HA, dim
):  # pragma: no cover - compiled
    """`_loops_per_ampere` with the gradient G[i, j] and curvature H[i, j, k] computed for
    i, j, k < ``dim`` only (2: the in-plane entries a planar chain reads,
    solvers/_coil_kernels.py; the others set to NaN, so a reader of them fails loudly); B is
    always whole. Each computed entry is the same expression accumulated over the same nodes
    in the same order whatever ``dim``, so the entries agree to the bit.

    Per node, with ``r = p - l``, ``u = dl x r`` and ``D = [dl]_x``:
    ``B_i += u_i / r^3``; ``G_ij += D_ij / r^3 - 3 u_i r_j / r^5``;
    ``H_ijk += -3 (D_ij r_k + D_ik r_j + u_i delta_jk) / r^5 + 15 u_i r_j r_k / r^7``.
    """
    N = points.shape[0]
    b = np.empty(3)
    g = np.empty((3, 3))
    h = np.empty((3, 3, 3))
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
                for i in range(dim):
                    for j in range(dim):
                        g[i, j] += D[i, j] * i3 - 3.0 * u[i] * r[j] * i5
                if curvature:
                    i7 = i5 * inv * inv
                    for i in range(dim):
                        ui5 = 3.0 * u[i] * i5
                        ui7 = 15.0 * u[i] * i7
                        for j in range(dim):
                            for k in range(j, dim):
                                v = -3.0 * (D[i, j] * r[k] + D[i, k] * r[j]) * i5
                                v += ui7 * r[j] * r[k]
                                if j == k:
                                    v -= ui5
                                h[i, j, k] += v
            for i in range(3):
                A[n, i, col] = b[i]
                for j in range(3):
                    GA[n, i, j, col] = g[i, j] if i < dim and j < dim else nan
                if curvature:
                    if dim < 3:
                        for j in range(3):
                            for k in range(3):
                                HA[n, i, j, k, col] = nan
                    if i < dim:
                        for j in range(dim):
                            for k in range(j, dim):
                                HA[n, i, j, k, col] = h[i, j, k]
                                HA[n, i, k, j, col] = h[i, j, k]


def loops_field_magpylib(
    centers: FloatArray, frames: FloatArray, radii: FloatArray, points: FloatArray
) -> FloatArray:
    """B (C, N, 3) [T] of C loops carrying 1 A each, by magpylib's vectorised loop field.

    ``magpylib.core.current_circle_Hfield`` (the function behind ``magpylib.current.Circle``,
    without building objects, 10x faster here) works in each loop's cylindrical coordinates:
    ``(rho, z)`` of the point in the frame ``(u, v, n)``, giving ``(H_rho, 0, H_z)``.
    """
    C, N = len(centers), len(points)
    local = np.einsum("cnj,cjk->cnk", points[None] - centers[:, None], frames)  # (C, N, 3)
    rho = np.hypot(local[..., 0], local[..., 1])
    H = magpy.core.current_circle_Hfield(
        r0=np.repeat(radii, N),
        r=rho.ravel(),
        z=local[..., 2].ravel(),
        i0=np.ones(C * N),
    ).reshape(3, C, N)
    safe = np.where(rho > 0, rho, 1.0)
    cos = np.where(rho > 0, local[..., 0] / safe, 1.0)
    sin = np.where(rho > 0, local[..., 1] / safe, 0.0)
    b_local = mu_0 * np.stack([H[0] * cos, H[0] * sin, H[2]], axis=-1)  # (C, N, 3)
    return np.einsum("cjk,cnk->cnj", frames, b_local)


def loop_field_magpylib(
    center: FloatArray, frame: FloatArray, radius: float, points: FloatArray
) -> FloatArray:
    """B (N, 3) [T] of one loop carrying 1 A through magpylib's object API (a reference)."""
    src = magpy.current.Circle(
        current=1.0,
        diameter=2 * radius,
        position=center,
        orientation=Rotation.from_matrix(frame),
    )
    return np.asarray(src.getB(points), dtype=np.float64).reshape(len(points), 3)


# ----------------------------------------------------------------------------- magnets
GRADIENT_STEP_REL = 2e-5  # central first differences: truncation ~ s^2, round-off ~ eps / s
CURVATURE_STEP_REL = 1e-3  # second differences: truncation ~ s^2, round-off ~ eps / s^2


def magnet_source(
    shape: str, dimensions: FloatArray, remanence: float, position: FloatArray, quat: FloatArray
) -> magpy.magnet.Cylinder | magpy.magnet.Cuboid:
    """A magpylib magnet magnetised along its own z axis, at a pose (quaternion w, x, y, z):
    magpylib's object API, kept as a reference for the core-function kernel below."""
    rot = Rotation.from_quat(np.roll(np.asarray(quat, dtype=np.float64), -1))
    pol = (0.0, 0.0, float(remanence))
    if shape == "cylinder":
        return magpy.magnet.Cylinder(
            polarization=pol, dimension=tuple(dimensions), position=position, orientation=rot
        )
    return magpy.magnet.Cuboid(
        polarization=pol, dimension=tuple(dimensions), position=position, orientation=rot
    )


def magnets_b(
    shapes: list[str],
    dimensions: list[FloatArray],
    remanences: FloatArray,
    positions: FloatArray,
    frames: FloatArray,
    points: FloatArray,
) -> FloatArray:
    """B (M, K, 3) [T] of M magnets (magnetised along their own z) at K points each.

    ``points`` (M, K, 3) (each magnet its own points) or (K, 3) (shared); ``frames`` (M, 3, 3)
    the rotation matrices (columns: the magnet's axes in the world). magpylib's core functions
    (``magnet_cylinder_axial_Bfield``, ``magnet_cuboid_Bfield``: what its ``Cylinder`` and
    ``Cuboid`` objects call, without building objects or checking inputs) in each magnet's
    frame, one call per shape for every magnet and point: the points must lie outside the
    magnets (the callers check), where no special case of the objects applies.
    """
    M = len(shapes)
    P = np.asarray(points, dtype=np.float64)
    if P.ndim == 2:
        P = np.broadcast_to(P, (M, *P.shape))
    K = P.shape[1]
    local = (P - positions[:, None]) @ frames  # R^T (p - x0), row-wise
    out = np.empty((M, K, 3))
    cyl = [m for m in range(M) if shapes[m] == "cylinder"]
    box = [m for m in range(M) if shapes[m] != "cylinder"]
    if cyl:
        loc = local[cyl].reshape(-1, 3)
        r0 = np.repeat([dimensions[m][0] / 2 for m in cyl], K)
        half = np.repeat([dimensions[m][1] / 2 for m in cyl], K)
        rem = np.repeat(np.asarray(remanences, dtype=np.float64)[cyl], K)
        # magpylib's core function and the step to Cartesian components around it, compiled
        # (the same numbers to the bit as magpylib's numpy form, several times faster)
        out[cyl] = cylinder_local_b(loc, r0, half, rem).reshape(len(cyl), K, 3)
    if box:
        loc = local[box].reshape(-1, 3)
        dims = np.repeat(np.array([dimensions[m] for m in box], dtype=np.float64), K, axis=0)
        pol = np.zeros((len(loc), 3))
        pol[:, 2] = np.repeat(np.asarray(remanences)[box], K)
        out[box] = magpy.core.magnet_cuboid_Bfield(
            observers=loc, dimensions=dims, polarizations=pol
        ).reshape(len(box), K, 3)
    return out @ np.swapaxes(frames, 1, 2)  # back to the world: R B_local, row-wise


# H_ijk's entry in the 10 index multisets (xxx, xxy, xxz, xyy, xyz, xzz, yyy, yyz, yzz, zzz)
_MULTISETS = [(0, 0, 0), (0, 0, 1), (0, 0, 2), (0, 1, 1), (0, 1, 2), (0, 2, 2), (1, 1, 1),
              (1, 1, 2), (1, 2, 2), (2, 2, 2)]
_SYM3 = np.array([_MULTISETS.index(tuple(sorted((i, j, k))))
                  for i in range(3) for j in range(3) for k in range(3)])
# the stencil's offsets from each point, in units of its step: four for the gradient, six
# for the curvature (`magnet_field`)
_STENCIL_OFFSETS = np.array([_EYE[0], -_EYE[0], _EYE[1], -_EYE[1],
                             _EYE[0], -_EYE[0], _EYE[1], -_EYE[1],
                             _EYE[0] + _EYE[1], -_EYE[0] - _EYE[1]])


def magnet_field(
    shapes: list[str],
    dimensions: list[FloatArray],
    remanences: FloatArray,
    positions: FloatArray,
    frames: FloatArray,
    surface_distances: FloatArray,
    points: FloatArray,
    *,
    curvature: bool = True,
) -> tuple[FloatArray, FloatArray, FloatArray | None]:
    """Per-magnet B (M, N, 3), G (M, N, 3, 3), H (M, N, 3, 3, 3) by magpylib and differences.

    Outside the magnets ``B = -mu0 grad phi`` with ``phi`` harmonic, so G (symmetric,
    trace-free) and H (fully symmetric, trace-free in every pair) are fixed by their x and y
    derivatives: G from central differences of B along x and y (``G_iz = dB_z/dx_i``,
    ``G_zz = -(G_xx + G_yy)``), H from the second differences ``d2B/dx2``, ``d2B/dy2`` and,
    by the diagonal points ``+-(h, h)``, ``d2B/dxdy`` (the rest by symmetry and
    ``H_izz = -(H_ixx + H_iyy)``). That is 5 stencil points (B, G) or 11 (B, G, H) per point
    instead of 7 and 25 for independent differences in all three directions; the z
    derivatives are tested against central differences along z.

    The field of a uniformly magnetised body varies on the length ``L`` = the distance from
    the point to the body's surface (``surface_distances`` (M, N) [m], > 0): its edges are
    the singularities. The steps are ``h = 2e-5 L`` for the gradient (central differences,
    relative error ~ (h/L)^2 + eps_B L/h ~ 1e-8) and ``h = 1e-3 L`` for the curvature
    (second differences, ~ (h/L)^2 + eps_B (L/h)^2 ~ 1e-6), eps_B ~ 1e-13 being magpylib's
    smoothness; docs/sources.md gives the measured accuracy. One call of magpylib's core
    function (`magnets_b`) evaluates every stencil point of every magnet.
    """
    M, N = len(shapes), len(points)
    L = np.asarray(surface_distances, dtype=np.float64)
    hg = GRADIENT_STEP_REL * L  # (M, N)
    hc = CURVATURE_STEP_REL * L
    P = np.ascontiguousarray(points, dtype=np.float64)
    # the stencil: P, P +- hg e_x, P +- hg e_y, then (curvature) P +- hc e_x, P +- hc e_y,
    # P +- hc (e_x + e_y); the differences below (compiled: `solvers._magnet_kernels`)
    # are G_ij = dB_i/dx_j along x and y (curl B = 0: dB_y/dx = dB_x/dy, dB_x/dz =
    # dB_z/dx; div B = 0: G_zz = -(G_xx + G_yy)) and the second differences d2B/dx2,
    # d2B/dy2, d2B/dxdy, the fully symmetric H by its index multiset (two estimates
    # averaged where there are two) and H_izz = -(H_ixx + H_iyy) (Laplace in each component)
    offsets = _STENCIL_OFFSETS if curvature else _STENCIL_OFFSETS[:4]
    S = 1 + len(offsets)
    obs = stencil_points(P, hg, hc, offsets, 4)  # (M, S N, 3)
    F = magnets_b(shapes, dimensions, remanences, positions, frames, obs).reshape(M, S, N, 3)
    B, G, H = stencil_derivatives(np.ascontiguousarray(F), hg, hc, curvature, _SYM3)
    return B, G, (H if curvature else None)


def box_distance_only(local: FloatArray, half: FloatArray) -> FloatArray:
    """`box_distance` without the gradient (N,)."""
    q = np.abs(local) - half
    return np.sqrt(np.sum(np.maximum(q, 0.0) ** 2, axis=1)) + np.minimum(q.max(axis=1), 0.0)


def cylinder_distance_only(local: FloatArray, radius: float, half_height: float) -> FloatArray:
    """`cylinder_distance` without the gradient (N,)."""
    a = np.hypot(local[:, 0], local[:, 1]) - radius
    b = np.abs(local[:, 2]) - half_height
    return np.hypot(np.maximum(a, 0.0), np.maximum(b, 0.0)) + np.minimum(np.maximum(a, b), 0.0)


def box_distance(local: FloatArray, half: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Signed distance (N,) from local points to a centred box, and its gradient (N, 3)."""
    q = np.abs(local) - half
    outside = np.maximum(q, 0.0)
    n_out = np.linalg.norm(outside, axis=1)
    inside = np.minimum(q.max(axis=1), 0.0)
    d = n_out + inside
    grad = np.zeros_like(local)
    out = n_out > 0
    grad[out] = outside[out] / n_out[out, None]
    ins = ~out
    axis = np.argmax(q[ins], axis=1)
    grad[np.flatnonzero(ins), axis] = 1.0
    return d, grad * np.sign(local + (local == 0))


def cylinder_distance(
    local: FloatArray, radius: float, half_height: float
) -> tuple[FloatArray, FloatArray]:
    """Signed distance (N,) from local points to a centred z-axis cylinder, and its gradient."""
    rho = np.hypot(local[:, 0], local[:, 1])
    two = np.column_stack([rho, np.abs(local[:, 2])])
    d2, g2 = box_distance(two, np.array([radius, half_height]))
    e_rho = np.zeros((len(local), 2))
    nz = rho > 0
    e_rho[nz] = local[nz, :2] / rho[nz, None]
    e_rho[~nz, 0] = 1.0
    grad = np.column_stack(
        [g2[:, 0:1] * e_rho, g2[:, 1] * np.sign(local[:, 2] + (local[:, 2] == 0))]
    )
    return d2, grad
