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

import copy
import math
from dataclasses import dataclass, fields

import numpy as np
import scipy.linalg as sla

from . import _fieldload_kernels as _k
from . import _fields
from . import _sourced_kernels as _sk
from ._descend_kernels import add_block_tridiagonal
from ._descend_kernels import magnets_link_load as _magnets_link_load
from .chain import Chain, Equilibrium, NewtonOptions, Tridiagonal, minimize, suffix_sum
from .chains import PlanarFamily, SpatialFamily
from .errors import ProblemError
from .model import Environment, FloatArray, Tentacle
from .path import ObstacleLike, clearance
from .result import Shape
from .sources import Coils, FieldAtLinks, PermanentMagnets, Source, Uniform
from .spatial import (
    SpatialChain,
    SpatialEnvironment,
    SpatialEquilibrium,
    descend,
    quaternions,
)

__all__ = [
    "CommandPath",
    "DenseHessian",
    "PlanarFieldLoad",
    "SourcedPlanarFamily",
    "SourcedSpatialFamily",
    "SpatialFieldLoad",
    "compile_kernels",
    "field_at_centres",
    "initial_command",
    "interpolate_command",
    "is_nonuniform",
    "out_of_plane",
    "planar_equilibrium",
    "source_family",
    "sourced_shape",
    "spatial_equilibrium",
    "strongest_link_fields",
]


_DUMMY_H = np.zeros((1, 3, 3, 3))  # the kernels' H argument when no curvature is asked
_POTRF, _POTRS = sla.get_lapack_funcs(("potrf", "potrs"), (np.zeros((1, 1)),))


def _lever_weights(h: FloatArray, pos: np.ndarray) -> FloatArray:
    """W (M, N) [m]: dc_j / d(direction of link l) for the magnetic links j = pos."""
    N, M = len(h), len(pos)
    W = (np.arange(N)[None, :] < pos[:, None]) * h[None, :]
    W = W.astype(np.float64)
    W[np.arange(M), pos] = 0.5 * h[pos]
    return W


_LEVER_CACHE: dict[tuple[bytes, bytes], FloatArray] = {}  # `_load_geometry`'s W, shared


def _load_geometry(chain: Chain, mu: FloatArray) -> tuple[np.ndarray, FloatArray, FloatArray]:
    """(pos, body moments (M, 2) [A m^2], lever weights W (M, N) [m]) of the magnetic links
    of ``chain`` at moments ``mu``, shared (never written). Kept on the chain for its last
    ``mu``, as the chain keeps its dipole term: every equilibrium solve of an insertion
    builds a load with the same chain and moments, and rebuilding them cost a tenth of a
    solve."""
    key = mu.tobytes()
    kept = getattr(chain, "_field_load_geometry", None)
    if kept is not None and kept[0] == key:
        return kept[1]
    b = chain.body_moments(mu)
    pos = np.flatnonzero(np.any(b != 0.0, axis=1))
    # W depends on the link lengths and the magnetic links only, which every chain of a
    # step shares: kept across chains (a design builds thousands of them, and with rotated
    # trial moments most geometries are new to their chain)
    wkey = (chain.h.tobytes(), pos.tobytes())
    W = _LEVER_CACHE.get(wkey)
    if W is None:
        if len(_LEVER_CACHE) >= 512:
            _LEVER_CACHE.clear()
        W = _LEVER_CACHE[wkey] = _lever_weights(chain.h, pos)
    value = (pos, b[pos], W)
    chain._field_load_geometry = (key, value)  # type: ignore[attr-defined]
    return value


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
        self.pos, self.body, self.W = _load_geometry(chain, np.asarray(mu, dtype=np.float64))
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

    def _planar_at(self, centre: FloatArray, curvature: bool) -> FieldAtLinks:
        """The source at the magnetic links' centres (M, 3) [m] for `_k.planar_load`: coils
        compute only the in-plane derivatives it reads (`sources.Coils.per_ampere`)."""
        if isinstance(self.source, Coils):
            return self.source.at(self.command, centre, curvature=curvature, planar=True)
        return self.source.at(self.command, centre, curvature=curvature)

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
            # one compiled pass (solvers/_fieldload_kernels.py): the NumPy expression of
            # the same sums cost about a third of a Newton evaluation in overhead
            d = np.ascontiguousarray(d, dtype=np.float64)
            m, centre = _k.planar_moments_centres(
                np.ascontiguousarray(theta, dtype=np.float64),
                d,
                np.ascontiguousarray(p, dtype=np.float64),
                self.chain.h,
                self.pos,
                self.body,
            )
            fa = self._planar_at(centre, hessian)
            Hf = fa.curvature_t_per_m2 if hessian else None
            U, g, Hk = _k.planar_load(
                m,
                d,
                self.pos,
                self.W,
                np.ascontiguousarray(fa.field_t),
                np.ascontiguousarray(fa.gradient_t_per_m),
                _DUMMY_H if Hf is None else np.ascontiguousarray(Hf),
                Hf is not None,
            )
            if Hs is not None and Hf is not None:
                Hs = Hk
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

    def field_scale(self, theta: FloatArray, *, curvature: bool = False) -> float:
        """The largest |B| [T] at the magnetic links (for the solver's torque scale).
        ``curvature``: sample as `evaluate` does, the curvature too (the field is the same),
        so a source that keeps its last point sets (`sources.Coils`) serves the first Newton
        evaluation at ``theta`` from this one."""
        if not len(self.pos):
            return 0.0
        d, p = self.chain.kinematics(theta)
        _, centre = self._moments_centres(theta, d, p)
        if curvature:
            pts = np.column_stack([centre, np.zeros(len(centre))])
            field = self._planar_at(pts, True).field_t
        else:
            field = self.sample(centre, curvature=False).field_t
        return float(np.max(np.linalg.norm(field, axis=1)))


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
        """H^-1 rhs (rhs (N, 3) or (3N, k)) by Cholesky, or None if not positive definite.
        LAPACK's potrf and potrs called as scipy's cho_factor and cho_solve call them (upper
        factor, the same numbers), without their wrappers' checks: once or twice per Newton
        iteration of every 3-D equilibrium in a position-dependent field."""
        shape = rhs.shape
        n = len(self.matrix)
        r = rhs.reshape(n, -1)
        if n == 0:
            return np.zeros(shape)
        c, info = _POTRF(self.matrix, lower=0, overwrite_a=0, clean=0)
        if info != 0:  # > 0: not positive definite
            return None
        x, info = _POTRS(c, r, lower=0, overwrite_b=0)
        if info != 0:
            return None
        if not np.all(np.isfinite(x)):
            return None
        return x.reshape(shape)

    def lowest(self) -> tuple[float, FloatArray]:
        w, V = sla.eigh(self.matrix, subset_by_index=[0, 0])
        return float(w[0]), V[:, 0].reshape(-1, 3)

    def lowest_bound(self, rtol: float) -> float:  # noqa: ARG002  (exact here)
        return self.lowest()[0]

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
        self._last_field_t: FloatArray | None = None  # B at the magnetic links, last evaluate
        self._e_ins = np.ascontiguousarray(chain.e_ins, dtype=np.float64)

    @property
    def last_scale_t(self) -> float:
        """[T] the largest |B| at the magnetic links at the last evaluate (0 before): made
        when asked (once per equilibrium), not at every Newton iteration."""
        f = self._last_field_t
        return 0.0 if f is None else float(np.max(np.linalg.norm(f, axis=1)))

    def with_command(self, command: FloatArray) -> SpatialFieldLoad:
        out = object.__new__(SpatialFieldLoad)
        out.__dict__.update(self.__dict__)
        out.command = np.asarray(command, dtype=np.float64)
        out._last_field_t = None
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
        if not len(self.pos):
            return 0.0, np.zeros((N, 3)), (np.zeros((3 * N, 3 * N)) if hessian else None)
        R = np.ascontiguousarray(R, dtype=np.float64)
        # the centres alone (the kernel makes the moments): _moments_centres' expression
        d, p = self.chain.kinematics(R)
        pos = self.pos
        centre = p[pos] + 0.5 * self.chain.h[pos, None] * d[pos]
        src = self.source
        layout = src.cylinder_layout(self.command) if isinstance(src, PermanentMagnets) else None
        if layout is not None:
            # the magnets' field and this load in one compiled call, the same numbers as
            # source.at and the kernel below (solvers/_descend_kernels.py)
            ok, U, g, Hk, B = _magnets_link_load(
                centre, *layout, _fields.GRADIENT_STEP_REL,
                _fields.CURVATURE_STEP_REL, _fields._STENCIL_OFFSETS, hessian, _fields._SYM3,
                R, pos, self.body, self.W, self._e_ins, _DUMMY_H,
            )
            if ok:
                self._last_field_t = B
                return U, g, (Hk.reshape(3 * N, 3 * N) if hessian else None)
        fa = src.at(self.command, centre, curvature=hessian)
        self._last_field_t = fa.field_t
        Hf = fa.curvature_t_per_m2 if hessian else None
        # one compiled pass (solvers/_fieldload_kernels.py), as in the plane
        U, g, Hk = _k.spatial_load(
            R,
            self.pos,
            self.body,
            self.W,
            np.ascontiguousarray(self.chain.e_ins, dtype=np.float64),
            np.ascontiguousarray(fa.field_t),
            np.ascontiguousarray(fa.gradient_t_per_m),
            _DUMMY_H if Hf is None else np.ascontiguousarray(Hf),
            Hf is not None,
        )
        if Hf is None:
            return U, g, None
        return U, g, Hk.reshape(3 * N, 3 * N)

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


def compile_kernels(*, spatial: bool = True) -> None:
    """Compile the field-load kernels (solvers/_fieldload_kernels.py) through the loads' own
    evaluate, so the argument types are those of a real call: the first coil or magnet
    request of a fresh install otherwise pays several seconds for them (later processes
    load them from numba's disk cache). ``spatial`` as in forward.compile_kernels."""
    tentacle = Tentacle(n_segments=1)
    mu = np.array([[0.0, -tentacle.moment_magnitude]])
    field = np.array([1e-3, 0.0, 0.0])
    chain = Chain(tentacle, Environment(), tentacle.segment_length)
    theta = np.zeros(chain.n_links)
    d, p = chain.kinematics(theta)
    for hessian in (True, False):
        PlanarFieldLoad(chain, mu, Uniform(), field).evaluate(theta, d, p, hessian=hessian)
    # the magnets' compiled field (solvers/_magnet_kernels.py: ~8 s to compile), through a
    # built-in source at its home poses, with and without the curvature, and B alone
    from .actuators import builtin, home_commands

    magnets, home = builtin()["dual_magnet"][1], home_commands()["dual_magnet"]
    for curvature in (True, False):
        magnets.at(home, np.array([[0.0, -0.01, 0.0]]), curvature=curvature)
    magnets.field_only(home, np.array([[0.0, -0.01, 0.0]]))
    # the coils' per-ampere passes (solvers/_fields.py, solvers/_coil_kernels.py), whole
    # and in-plane, with and without the curvature
    coils = builtin()["eight_coil"][1]
    for curvature in (True, False):
        for planar in (True, False):
            Coils(coils.coils).at(np.ones(coils.n_coils), np.array([[0.0, -0.01, 0.0]]),
                                  curvature=curvature, planar=planar)
    # the compiled planar equilibrium in a coil set's and in magnets' field
    # (solvers/_sourced_kernels.py)
    planar_equilibrium(chain, theta, mu, coils, np.ones(coils.n_coils), NewtonOptions())
    planar_equilibrium(chain, theta, mu, magnets, home, NewtonOptions())
    # and the ramp predictor's load gradient (the same kernel without the Hessian)
    _compiled_load_gradient(chain, theta, mu, coils, np.ones(coils.n_coils))
    _compiled_load_gradient(chain, theta, mu, magnets, home)
    if not spatial:
        return
    sch = SpatialChain(tentacle, SpatialEnvironment(), tentacle.segment_length)
    mu3 = np.column_stack([mu, np.zeros(1)])
    load = SpatialFieldLoad(sch, mu3, Uniform(), field)
    R = np.tile(np.eye(3), (sch.n_links, 1, 1))
    for hessian in (True, False):
        load.evaluate(R, hessian=hessian)
    # the 3-D descent's compiled steps (solvers/_descend_kernels.py), in the magnets' field
    spatial_equilibrium(sch, R, mu3, magnets, home, NewtonOptions())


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


def is_nonuniform(source: object | None) -> bool:
    """True for a source the insertion must sample along the tentacle (not None/Uniform);
    ProblemError for something that is not a Source."""
    if source is None or isinstance(source, Uniform):
        return False
    if not isinstance(source, Source):
        raise ProblemError(
            "source must be a solvers.sources Source (Uniform, Coils, PermanentMagnets)",
            ("source",),
        )
    return True


class CommandPath:
    """The commands of an insertion as one path ``t`` in [0, n] (DESIGN §9).

    ``t = k`` is step k's command (row k-1 of ``commands``), ``t = 0`` the command before the
    first step (`initial_command`); between two steps the command follows
    `interpolate_command`. The insertion's continuation sees ``t`` (a (1,) vector) as its
    "field": ramping ``t`` linearly from k-1 to k is the commands' own ramp, so the
    continuation's rules apply unchanged.
    """

    def __init__(self, source: Source, commands: object) -> None:
        try:
            rows = [np.asarray(c, dtype=np.float64) for c in commands]  # type: ignore[attr-defined]
        except (TypeError, ValueError):
            raise ProblemError("fields must be one command per step", ("fields",)) from None
        if not rows:
            raise ProblemError("fields must hold one command per step", ("fields",))
        for k, c in enumerate(rows):
            if not np.all(np.isfinite(c)):
                raise ProblemError(f"the command of step {k + 1} must be finite", ("fields", k))
            try:  # the source's own check of a command's shape and values
                source.retract(c, np.zeros(source.tangent_size))
            except ProblemError as exc:
                raise ProblemError(
                    f"the command of step {k + 1} is not one of this source's: {exc}",
                    ("fields", k),
                ) from None
        self.source = source
        self.commands = [initial_command(source, rows[0]), *rows]

    @property
    def n_steps(self) -> int:
        return len(self.commands) - 1

    def at(self, t: float) -> FloatArray:
        i = min(max(math.floor(t), 0), self.n_steps - 1)
        return interpolate_command(self.source, self.commands[i], self.commands[i + 1], t - i)

    def rate(self, t: float, h: float = 1e-5) -> tuple[FloatArray, FloatArray]:
        """The commands a step h [-] either side of t along t's segment (for d/dt)."""
        i = min(max(math.floor(t), 0), self.n_steps - 1)
        c0, c1 = self.commands[i], self.commands[i + 1]
        return (
            interpolate_command(self.source, c0, c1, t - i - h),
            interpolate_command(self.source, c0, c1, t - i + h),
        )


# ============================================================================ equilibria
class _SourcedChain(Chain):
    """A planar chain whose extra energy term (the slot of the dipole interaction) is a
    field load: chain.minimize and chain.evaluate then take their dense path."""

    _field_load: PlanarFieldLoad

    def dipole(self, mu: FloatArray):  # type: ignore[override]  # noqa: ARG002
        return self._field_load


def _sourced_chain(chain: Chain, load: PlanarFieldLoad) -> _SourcedChain:
    out = copy.copy(chain)
    out.__class__ = _SourcedChain
    out._field_load = load  # type: ignore[attr-defined]
    return out  # type: ignore[return-value]


def planar_load(
    chain: Chain, mu: FloatArray, source: Source, command: FloatArray
) -> PlanarFieldLoad:
    """The field load on ``chain`` (with its own dipole interaction, if any, included)."""
    return PlanarFieldLoad(chain, mu, source, command, extra=chain.dipole(mu))


def planar_equilibrium(
    chain: Chain,
    theta0: FloatArray,
    mu: FloatArray,
    source: Source,
    command: FloatArray,
    opts: NewtonOptions,
    *,
    compiled: bool = True,
) -> Equilibrium:
    """chain.minimize (its dense NumPy path) with the field of ``source`` at ``command``
    sampled at every magnetic link: gravity and springs from the chain, the field from the
    load. The torque scale of the convergence test takes the largest |B| at the links.

    ``compiled``: for a coil set or axially magnetised cylinders on a chain without its own
    dipole interaction, the same iteration in one compiled call with the field evaluated
    inside it (solvers/_sourced_kernels.py; equal to round-off, not to the bit); False, or
    any other source (cuboid magnets, a uniform source), the NumPy iteration (the
    reference, tests/unit/test_sourced_kernels.py)."""
    if compiled:
        eq = _compiled_equilibrium(chain, theta0, mu, source, command, opts)
        if eq is not None:
            return eq
    load = planar_load(chain, mu, source, command)
    alpha, beta = chain.loads(mu, np.zeros(2))
    # with the curvature where the coils keep it: minimize's first evaluation at theta0
    # then reuses their per-ampere fields instead of computing them again
    B_scale = np.array([
        load.field_scale(np.asarray(theta0, dtype=np.float64),
                         curvature=isinstance(source, Coils)),
        0.0,
    ])
    return minimize(
        _sourced_chain(chain, load),
        theta0,
        mu,
        B_scale,
        opts,
        loads=(alpha, beta),
        compiled=False,
    )


_NO_COILS = (np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros(0), np.zeros(0),
             np.zeros(0, dtype=np.int64), np.zeros((0, 3)), np.zeros((0, 3)),
             np.zeros(0, dtype=np.int64), np.zeros(0))
_NO_MAGNETS = (np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros(0), np.zeros(0), np.zeros(0),
               _fields.GRADIENT_STEP_REL, _fields.CURVATURE_STEP_REL, _fields._STENCIL_OFFSETS,
               _fields._SYM3)


def _kernel_source(source: Source, command: FloatArray) -> tuple | None:
    """(kind, the coils' arguments, the magnets' arguments) of `_sk.evaluate` for ``source``
    at ``command``; None for a source the kernels do not evaluate (cuboid magnets, a
    uniform source)."""
    if isinstance(source, Coils):
        c = command
        # the solvers' own commands (float64, (n_coils,), contiguous, finite) as they are:
        # what the source's check returns for them, without its cost (a tenth of a hop's
        # Python time over some 30 000 solves); anything else is checked, and refused there
        if not (type(c) is np.ndarray and c.dtype == np.float64 and c.shape == (source.n_coils,)
                and c.flags.c_contiguous and math.isfinite(c.sum())):
            c = np.ascontiguousarray(source._currents(command))
        return (_sk.COILS, *source.kernel_layout(), c, *_NO_MAGNETS)
    if isinstance(source, PermanentMagnets):
        layout = source.cylinder_layout(command)
        if layout is not None:
            return (_sk.CYLINDERS, *_NO_COILS, *layout, *_NO_MAGNETS[5:])
    return None


def _kernel_chain(chain: Chain, mu: FloatArray) -> tuple:
    """The compiled equilibrium's inputs that depend on the chain and the moments only:
    (pos, body, W, alpha, beta (the gravity loads), e_ins, k_ref + the gravity scale,
    sum_j f_j |mu_s(j)| [A m^2], the mean joint stiffness). Kept on the chain for its last
    ``mu`` (`_load_geometry`'s rule): an insertion solves the same chain and moments at
    hundreds of commands, and building them per solve cost a tenth of the compiled solve."""
    key = mu.tobytes()
    kept = getattr(chain, "_field_kernel_inputs", None)
    if kept is not None and kept[0] == key:
        return kept[1]
    pos, body, W = _load_geometry(chain, mu)
    alpha, beta = chain.loads(mu, np.zeros(2))
    mu_norm = np.sqrt(mu[:, 0] ** 2 + mu[:, 1] ** 2)
    value = (pos, body, W, alpha, beta, np.ascontiguousarray(chain.e_ins, dtype=np.float64),
             chain.k_ref + chain._grav_scale, float(chain.fraction @ mu_norm[chain.segment]),
             float(np.mean(chain.stiffness)))
    chain._field_kernel_inputs = (key, value)  # type: ignore[attr-defined]
    return value


def _compiled_load_gradient(
    chain: Chain, theta: FloatArray, mu: FloatArray, source: Source, command: FloatArray
) -> FloatArray | None:
    """dE/dtheta (N,) [N m] of the field load alone at ``theta`` (`PlanarFieldLoad.evaluate`'s
    gradient) by the compiled evaluation (the chain's springs and gravity set to zero); None
    where the kernels do not serve (as `_compiled_equilibrium`)."""
    args = None if chain.dipole_interaction else _kernel_source(source, command)
    if args is None:
        return None
    pos, body, W, _, _, e, _, _, _ = _kernel_chain(chain, np.asarray(mu, dtype=np.float64))
    N = chain.n_links
    zero = np.zeros(N)
    g, H = np.empty(N), np.empty((N, N))
    ok, _, _ = _sk.evaluate(
        np.ascontiguousarray(theta, dtype=np.float64), zero, zero, zero, zero, zero[1:],
        chain.h, e, pos, body, W, *args, False, g, H,
    )
    return g if ok else None


def _compiled_equilibrium(
    chain: Chain,
    theta0: FloatArray,
    mu: FloatArray,
    source: Source,
    command: FloatArray,
    opts: NewtonOptions,
) -> Equilibrium | None:
    """planar_equilibrium's compiled path (`_sourced_kernels.sourced_newton`) for a coil set
    or all-cylinder magnets; None for another source, or where the field cannot be evaluated
    at some centre (on a wire, at a dipole, inside a magnet): the NumPy path then runs and
    the source raises saying where."""
    args = None if chain.dipole_interaction else _kernel_source(source, command)
    if args is None:
        return None
    pos, body, W, alpha, beta, e, torque_base, mag_per_t, scale = _kernel_chain(
        chain, np.asarray(mu, dtype=np.float64))
    theta, hd, Hd, out = _sk.sourced_newton(
        np.ascontiguousarray(theta0, dtype=np.float64),
        chain.stiffness, alpha, beta, chain._bend_diag, chain._bend_off, chain.h, e, pos,
        body, W, *args, opts.gradient_tol, torque_base, mag_per_t, scale,
        opts.max_newton, opts.max_step, opts.step_tol,
    )
    if out[_sk.OUT_OK] < 0.5:
        return None
    return Equilibrium(
        theta=theta,
        gradient_norm=float(out[_sk.OUT_GN]),
        converged=bool(out[_sk.OUT_CONV] > 0.5),
        positive_definite=bool(out[_sk.OUT_PD] > 0.5),
        iterations=int(out[_sk.OUT_IT]),
        energy=float(out[_sk.OUT_U]),
        hessian=Tridiagonal(hd, chain._bend_off, Hd),
        escaped_saddle=bool(out[_sk.OUT_SADDLE] > 0.5),
    )


def _spatial_total(
    chain: SpatialChain, R: FloatArray, mu: FloatArray, load: SpatialFieldLoad
) -> tuple[float, FloatArray, DenseHessian]:
    U0, g0, H0 = chain.evaluate(R, mu, np.zeros(3))
    U1, g1, H1 = load.evaluate(R)
    assert H1 is not None
    # H0.full() + H1, entry for entry, added into the kernel's fresh H1
    return U0 + U1, g0 + g1, DenseHessian(add_block_tridiagonal(H1, H0.diag, H0.off))


def spatial_equilibrium(
    chain: SpatialChain,
    R0: FloatArray,
    mu: FloatArray,
    source: Source,
    command: FloatArray,
    opts: NewtonOptions,
    *,
    compiled: bool = True,
    load: SpatialFieldLoad | None = None,
) -> SpatialEquilibrium:
    """The energy minimum reached by descent from R0 with the field of ``source`` at
    ``command``: the 3-D chain's modified Newton (spatial.equilibrium's NumPy iteration) with
    a dense Hessian in the link-local coordinates. Never raises for a hard case.
    ``compiled``: spatial.descend's compiled steps (the same numbers); False its NumPy ones.
    ``load``: this chain's SpatialFieldLoad for ``mu`` and ``source`` at ``command``, when the
    caller keeps one (its set-up is the same for every command of a push or a ramp)."""
    if load is None:
        load = SpatialFieldLoad(chain, mu, source, command)
    R = np.array(R0, dtype=np.float64)
    first = _spatial_total(chain, R, mu, load)  # sets the largest |B| at the links
    B_scale = np.array([load.last_scale_t, 0.0, 0.0])
    return descend(
        chain,
        R,
        lambda R: _spatial_total(chain, R, mu, load),
        tol=opts.gradient_tol * chain.torque_scale(mu, B_scale),
        max_newton=opts.max_newton,
        max_step=opts.max_step,
        step_tol=opts.step_tol,
        start=first,
        compiled=compiled,
    )


# ============================================================================ insertion
@dataclass(slots=True)
class _PlanarAt(Equilibrium):
    """An Equilibrium that remembers the command path parameter t it was solved at."""

    path_t: float = 0.0


@dataclass(slots=True)
class _SpatialAt(SpatialEquilibrium):
    path_t: float = 0.0


def _tagged(cls: type, eq: object, t: float) -> object:
    return cls(**{f.name: getattr(eq, f.name) for f in fields(eq)}, path_t=t)  # type: ignore[arg-type]


class SourcedPlanarFamily(PlanarFamily):
    """The planar chain family of solvers/chains.py with a field source: the insertion's
    "field" is the command path parameter t (`CommandPath`), each solve samples the source
    at the commanded pose/currents, and the ramp's predictor differentiates the load in t."""

    def __init__(
        self,
        tentacle: Tentacle,
        environment: Environment,
        mu: FloatArray,
        newton: NewtonOptions,
        path: CommandPath,
        *,
        dipole: bool = False,
    ) -> None:
        super().__init__(tentacle, environment, mu, newton, dipole=dipole, compiled=False)
        self.path = path

    def solve(self, chain: Chain, state: FloatArray, B: FloatArray) -> Equilibrium:
        t = float(np.asarray(B).reshape(-1)[0])
        eq = planar_equilibrium(
            chain, state, self.mu, self.path.source, self.path.at(t), self.newton
        )
        return _tagged(_PlanarAt, eq, t)  # type: ignore[return-value]

    def ramp_rate(self, chain: Chain, dB: FloatArray) -> tuple[Chain, float]:
        return chain, float(np.asarray(dB).reshape(-1)[0])

    def tangent(self, eq: Equilibrium, rate: tuple[Chain, float]) -> FloatArray | None:
        if not eq.positive_definite:
            return None
        chain, dt = rate
        t = float(eq.path_t)  # type: ignore[attr-defined]
        lo, hi = self.path.rate(t)
        h = 1e-5
        src = self.path.source
        # the compiled load where it serves (the same gradient to round-off), as the solves;
        # a coil set's load is linear in the currents: one evaluation at their difference
        if isinstance(src, Coils):
            dg = _compiled_load_gradient(chain, eq.theta, self.mu, src, hi - lo)
            if dg is not None:
                return eq.hessian.solve(-dg / (2 * h) * dt)
        g = [_compiled_load_gradient(chain, eq.theta, self.mu, src, c) for c in (lo, hi)]
        if g[0] is None or g[1] is None:
            d, p = chain.kinematics(eq.theta)
            g = [
                PlanarFieldLoad(chain, self.mu, src, c).evaluate(eq.theta, d, p, hessian=False)[1]
                for c in (lo, hi)
            ]
        return eq.hessian.solve(-(g[1] - g[0]) / (2 * h) * dt)


class SourcedSpatialFamily(SpatialFamily):
    """The 3-D chain family of solvers/chains.py with a field source (see
    SourcedPlanarFamily): dense Newton (`spatial_equilibrium`), dense stability."""

    def __init__(
        self,
        tentacle: Tentacle,
        environment: SpatialEnvironment,
        mu: FloatArray,
        newton: NewtonOptions,
        path: CommandPath,
    ) -> None:
        super().__init__(tentacle, environment, mu, newton, compiled=False)
        self.path = path
        self._kept: tuple[SpatialChain, SpatialFieldLoad] | None = None

    def _load(self, chain: SpatialChain, command: FloatArray) -> SpatialFieldLoad:
        """The field load on ``chain`` at ``command``: the last chain's set-up (moments,
        lever weights) re-used with the new command, as the continuation solves the same
        chain (a push's step, a ramp) at many commands."""
        kept = self._kept
        if kept is not None and kept[0] is chain:
            return kept[1].with_command(command)
        load = SpatialFieldLoad(chain, self.mu, self.path.source, command)
        self._kept = (chain, load)
        return load

    def solve(self, chain: SpatialChain, state: FloatArray, B: FloatArray) -> SpatialEquilibrium:
        t = float(np.asarray(B).reshape(-1)[0])
        command = self.path.at(t)
        eq = spatial_equilibrium(
            chain, state, self.mu, self.path.source, command, self.newton,
            load=self._load(chain, command),
        )
        return _tagged(_SpatialAt, eq, t)  # type: ignore[return-value]

    def ramp_rate(self, chain: SpatialChain, dB: FloatArray) -> tuple[SpatialChain, float]:
        return chain, float(np.asarray(dB).reshape(-1)[0])

    def tangent(
        self, eq: SpatialEquilibrium, rate: tuple[SpatialChain, float]
    ) -> FloatArray | None:
        if not eq.positive_definite:
            return None
        chain, dt = rate
        lo, hi = self.path.rate(float(eq.path_t))  # type: ignore[attr-defined]
        h = 1e-5
        g = [self._load(chain, c).evaluate(eq.R, hessian=False)[1] for c in (lo, hi)]
        return eq.hessian.solve(-(g[1] - g[0]) / (2 * h) * dt)

    def stability(self, chain: SpatialChain, eq: SpatialEquilibrium) -> tuple[float, float]:
        return chain.stability_dense(eq.R, eq.hessian)  # type: ignore[arg-type]


def source_family(
    tentacle: Tentacle,
    environment: Environment | SpatialEnvironment,
    mu: FloatArray,
    newton: NewtonOptions,
    source: Source,
    commands: object,
    *,
    dipole: bool = False,
) -> SourcedPlanarFamily | SourcedSpatialFamily:
    """The chain family the insertion runs with a non-uniform source (forward.insert's hook)."""
    path = CommandPath(source, commands)
    if path.n_steps != tentacle.n_segments:
        raise ProblemError(
            f"fields must hold one command per step ({tentacle.n_segments}), got {path.n_steps}",
            ("fields",),
        )
    if isinstance(environment, SpatialEnvironment):
        if dipole:
            raise ProblemError("dipole_interaction is not modelled in 3-D", ("dipole_interaction",))
        return SourcedSpatialFamily(tentacle, environment, mu, newton, path)
    return SourcedPlanarFamily(tentacle, environment, mu, newton, path, dipole=dipole)


def sourced_shape(
    step: int,
    family: SourcedPlanarFamily | SourcedSpatialFamily,
    chain: Chain | SpatialChain,
    eq: Equilibrium | SpatialEquilibrium,
    *,
    snapped: bool,
    obstacles: tuple[ObstacleLike, ...],
    min_clearance: float,
    stability_tol: float,
) -> tuple[Shape, float, float, FloatArray]:
    """The Shape of an equilibrium in a source's field (forward.make_shape's counterpart):
    with ``field_at_links`` (N, dim) [T], the residual norm of the joint torques [N m], the
    margin, lambda_min and the field at the tip link's centre (dim,) [T]."""
    command = family.path.commands[step]
    source, mu = family.path.source, family.mu
    margin, lam = family.stability(chain, eq)  # type: ignore[arg-type]
    if isinstance(chain, SpatialChain):
        R = eq.R  # type: ignore[union-attr]
        _, points = chain.kinematics(R)
        load = SpatialFieldLoad(chain, mu, source, command)
        _, g0, _ = chain.evaluate(R, mu, np.zeros(3))
        g = g0 + load.evaluate(R, hessian=False)[1]
        residual = float(np.linalg.norm(chain.joint_torques(R, g)))
        field = load.field_at_links(R)
        joint_angles, frames = eq.phi, quaternions(R)  # type: ignore[union-attr]
    else:
        theta = eq.theta  # type: ignore[union-attr]
        _, points = chain.kinematics(theta)
        load = planar_load(chain, mu, source, command)
        _, g, _ = chain.evaluate(theta, *chain.loads(mu, np.zeros(2)), load)
        residual = float(np.linalg.norm(suffix_sum(g)))
        field = load.field_at_links(theta)
        joint_angles, frames = np.diff(theta, prepend=0.0), None
    min_c, contacts = clearance(points, chain.tentacle.radius, obstacles, min_clearance)
    shape = Shape(
        step=step,
        joint_angles=joint_angles,
        points=points,
        stable=bool(margin > stability_tol),
        min_hessian_eigenvalue=lam,
        snap_through=snapped,
        min_clearance=min_c,
        contacts=contacts,
        residual_norm=residual,
        stability_margin=margin,
        converged=bool(eq.converged),
        frames=frames,
        field_at_links=field,
    )
    return shape, margin, lam, field[-1].copy()


def out_of_plane(
    tentacle: Tentacle,
    environment: Environment,
    mu: FloatArray,
    source: Source,
    commands: object,
    shapes: tuple[Shape, ...],
) -> tuple[float, float]:
    """(max |B_z| [T], max |F_z| [N]) over the steps of a planar insertion in ``source``'s
    field: what the plane z = 0 leaves out (DESIGN §9's warning)."""
    path = CommandPath(source, commands)
    bz = fz = 0.0
    for k, shape in enumerate(shapes, start=1):
        chain = Chain(tentacle, environment, k * tentacle.segment_length)
        theta = np.cumsum(shape.joint_angles)
        b, f = PlanarFieldLoad(chain, mu, source, path.commands[k]).out_of_plane(theta)
        bz, fz = max(bz, b), max(fz, f)
    return bz, fz


def strongest_link_fields(shapes: tuple[Shape, ...] | list[Shape]) -> FloatArray:
    """Per step, the field vector (n, dim) [T] at the link centre where |B| is largest.

    ``max_field_t`` binds at every link centre (DESIGN §9): handing these rows to
    `solvers.assessment.assess` as the step fields makes its field-limit test exactly that.
    Shapes without ``field_at_links`` (a uniform field) raise ProblemError.
    """
    rows = []
    for s in shapes:
        if s.field_at_links is None:
            raise ProblemError(
                f"shape {s.step} has no field_at_links (not from a field source)", ("shapes",)
            )
        f = np.asarray(s.field_at_links)
        rows.append(f[int(np.argmax(np.linalg.norm(f, axis=1)))])
    return np.array(rows)
