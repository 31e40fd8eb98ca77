"""Field sources behind one interface: uniform field, coil sets, permanent magnets.

A `Source` turns a *command* (the field vector, the coil currents, the magnet poses) into the
field at many points at once, with the derivatives the rigid-link model needs:

* ``at(command, points) -> FieldAtLinks``: ``B`` (N, 3) [T], ``G = grad B`` (N, 3, 3) [T/m]
  with ``G[n, i, j] = dB_i/dx_j``, and the curvature ``H`` (N, 3, 3, 3) [T/m^2] with
  ``H[n, i, j, k] = d^2 B_i / dx_j dx_k``. A magnetic link with moment ``m`` at centre ``c``
  has energy ``-m . B(c)``, force ``F_j = m_i G_ij`` and energy Hessian in ``c``
  ``-m_i H_ijk``; with a rotating moment the mixed term is ``-(dm/dtheta)_i G_ij``.
* ``command_jacobian(command, points) -> FieldJacobian``: ``d(B, G) / d delta`` for a step
  ``delta`` in the command's tangent space (`tangent_size` components), where the new command
  is ``retract(command, delta)``. For the uniform field and coils this is plain addition and
  the field is linear, so the Jacobian is exact and constant. For magnets, ``delta`` holds per
  magnet ``(dx, dy, dz, wx, wy, wz)``: a translation [m] and a rotation vector [rad] applied in
  the world frame on the left, ``R <- exp([w]x) R``.
* ``limits(command)``: the convex limits of the command as data (`BoxLimit`, `ConeLimit`) in
  the step ``delta`` about ``command``, plus `ClearanceLimit` (not convex: to be linearised
  with `PermanentMagnets.surface_distance`).

All points, positions and vectors are in the 3-D world frame [m]; a planar model uses the
plane z = 0. SI units throughout. See docs/sources.md for how each derivative is computed and
its measured accuracy.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from . import _coil_kernels, _fields
from .errors import ProblemError

FloatArray = NDArray[np.float64]

__all__ = [
    "BoxLimit",
    "ClearanceLimit",
    "Coil",
    "Coils",
    "ConeLimit",
    "DipoleCoil",
    "FieldAtLinks",
    "FieldJacobian",
    "Limit",
    "LoopCoil",
    "Magnet",
    "PermanentMagnets",
    "Source",
    "Uniform",
    "magnet_poses",
]


# ============================================================================ results
@dataclass(frozen=True, slots=True, kw_only=True)
class FieldAtLinks:
    """The field of a source at N points (world frame).

    field_t : (N, 3) [T] ``B``
    gradient_t_per_m : (N, 3, 3) [T/m] ``G[n, i, j] = dB_i / dx_j`` (symmetric, trace-free
        away from sources: curl B = 0 and div B = 0)
    curvature_t_per_m2 : (N, 3, 3, 3) [T/m^2] ``H[n, i, j, k] = d^2 B_i / dx_j dx_k``, or None
        when not asked for
    """

    field_t: FloatArray
    gradient_t_per_m: FloatArray
    curvature_t_per_m2: FloatArray | None

    def force_n(self, moments_a_m2: FloatArray) -> FloatArray:
        """Force on point dipoles ``m`` (N, 3) [A m^2] at the points: ``F_j = m_i G_ij`` [N]."""
        return np.einsum("ni,nij->nj", moments_a_m2, self.gradient_t_per_m)

    def torque_n_m(self, moments_a_m2: FloatArray) -> FloatArray:
        """Torque ``m x B`` (N, 3) [N m] on point dipoles at the points."""
        return np.cross(moments_a_m2, self.field_t)

    def in_plane(self) -> tuple[FloatArray, FloatArray, FloatArray | None]:
        """The x-y parts for a planar model in z = 0 (DESIGN.md §9).

        Returns B (N, 2) [T], G (N, 2, 2) [T/m] and H (N, 2, 2, 2) [T/m^2] (or None): the
        in-plane components differentiated along in-plane directions.
        """
        H = self.curvature_t_per_m2
        return (
            self.field_t[:, :2],
            self.gradient_t_per_m[:, :2, :2],
            None if H is None else H[:, :2, :2, :2],
        )

    def out_of_plane(self, moments_a_m2: FloatArray) -> tuple[float, float]:
        """What a planar model leaves out, for its warning: max ``|B_z|`` [T], max ``|F_z|`` [N].

        ``moments_a_m2`` (N, 3) or (N, 2) (in-plane moments, z = 0) [A m^2].
        """
        m = np.asarray(moments_a_m2, dtype=np.float64)
        if m.shape[1] == 2:
            m = np.column_stack([m, np.zeros(len(m))])
        force_z = self.force_n(m)[:, 2]
        return float(np.max(np.abs(self.field_t[:, 2]))), float(np.max(np.abs(force_z)))


@dataclass(frozen=True, slots=True, kw_only=True)
class FieldJacobian:
    """Derivatives of the field with respect to a command step ``delta`` (T components).

    field : (N, 3, T) [T per command unit] ``dB_i / d delta_t``
    gradient : (N, 3, 3, T) [T/m per command unit] ``dG_ij / d delta_t``
    """

    field: FloatArray
    gradient: FloatArray


# ============================================================================ limits
@dataclass(frozen=True, slots=True, kw_only=True)
class BoxLimit:
    """``lower <= delta[indices] <= upper`` (linear; exact)."""

    name: str
    indices: NDArray[np.int64]
    lower: FloatArray
    upper: FloatArray

    def violation(self, delta: FloatArray) -> float:
        """Largest excess over the bounds (<= 0 when kept), in the bounded quantity's unit."""
        x = np.asarray(delta, dtype=np.float64)[self.indices]
        return float(np.max(np.maximum(self.lower - x, x - self.upper)))


@dataclass(frozen=True, slots=True, kw_only=True)
class ConeLimit:
    """Second-order cone ``||A delta + b||_2 <= bound`` (convex; exact)."""

    name: str
    A: FloatArray
    b: FloatArray
    bound: float

    def violation(self, delta: FloatArray) -> float:
        return float(
            np.linalg.norm(self.A @ np.asarray(delta, dtype=np.float64) + self.b) - self.bound
        )


@dataclass(frozen=True, slots=True, kw_only=True)
class ClearanceLimit:
    """Magnet ``magnet``'s surface at least ``min_distance_m`` from the tentacle's surface.

    Not convex in the pose: a design linearises
    ``surface_distance(command, centres)[magnet] - radius_of_tentacle >= min_distance_m``
    with the Jacobian `PermanentMagnets.surface_distance` returns, and re-checks the result.
    """

    name: str
    magnet: int
    min_distance_m: float


Limit = BoxLimit | ConeLimit | ClearanceLimit


# ============================================================================ protocol
@runtime_checkable
class Source(Protocol):
    """What makes the field: the chain, the forward insertion and the SCP see only this."""

    @property
    def tangent_size(self) -> int:
        """Number of components of a command step ``delta``."""
        ...

    def at(
        self, command: FloatArray, points: FloatArray, *, curvature: bool = True
    ) -> FieldAtLinks: ...

    def command_jacobian(self, command: FloatArray, points: FloatArray) -> FieldJacobian: ...

    def retract(self, command: FloatArray, delta: FloatArray) -> FloatArray: ...

    def limits(self, command: FloatArray) -> list[Limit]: ...


def _points(points: FloatArray) -> FloatArray:
    try:
        p = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        raise ProblemError("points must be an (N, 3) array of numbers [m]", ("points",)) from None
    if p.ndim == 1 and p.shape == (3,):
        p = p[None]
    if p.ndim != 2 or p.shape[1] != 3:
        raise ProblemError(f"points must have shape (N, 3) [m], got {p.shape}", ("points",))
    if not np.isfinite(p).all():
        raise ProblemError("points must be finite", ("points",))
    return p


def _vector(x: object, n: int, what: str, location: tuple[str | int, ...]) -> FloatArray:
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise ProblemError(f"{what} must be {n} finite numbers, got {x!r:.80}", location) from None
    if a.shape != (n,) or not np.isfinite(a).all():
        raise ProblemError(f"{what} must be {n} finite numbers, got shape {a.shape}", location)
    return a


# ============================================================================ uniform
@dataclass(frozen=True, slots=True, kw_only=True)
class Uniform:
    """Today's homogeneous field: the command is the field vector ``B`` (3,) [T] itself.

    ``at`` returns ``B`` at every point with zero gradient and curvature; the Jacobian is the
    identity. ``max_field_t`` (optional) bounds ``||B||_2`` as a cone.
    """

    max_field_t: float | None = None

    @property
    def tangent_size(self) -> int:
        return 3

    def at(
        self, command: FloatArray, points: FloatArray, *, curvature: bool = True
    ) -> FieldAtLinks:
        p = _points(points)
        b = _vector(command, 3, "a uniform field command", ("command",))
        N = len(p)
        return FieldAtLinks(
            field_t=np.tile(b, (N, 1)),
            gradient_t_per_m=np.zeros((N, 3, 3)),
            curvature_t_per_m2=np.zeros((N, 3, 3, 3)) if curvature else None,
        )

    def command_jacobian(self, command: FloatArray, points: FloatArray) -> FieldJacobian:
        _vector(command, 3, "a uniform field command", ("command",))
        N = len(_points(points))
        return FieldJacobian(field=np.tile(np.eye(3), (N, 1, 1)), gradient=np.zeros((N, 3, 3, 3)))

    def retract(self, command: FloatArray, delta: FloatArray) -> FloatArray:
        return _vector(command, 3, "command", ("command",)) + _vector(delta, 3, "step", ("delta",))

    def limits(self, command: FloatArray) -> list[Limit]:
        b = _vector(command, 3, "a uniform field command", ("command",))
        if self.max_field_t is None:
            return []
        return [ConeLimit(name="max_field_t", A=np.eye(3), b=b, bound=float(self.max_field_t))]


# ============================================================================ coils
@dataclass(frozen=True, slots=True, kw_only=True)
class LoopCoil:
    """A circular coil of ``turns`` loops of radius ``radius_m`` [m] at ``center_m`` [m].

    A positive current circulates counter-clockwise about ``normal`` (right-hand rule: the
    field on the axis points along ``normal``). ``resistance_ohm`` [ohm] enters the power limit.
    """

    center_m: tuple[float, float, float]
    normal: tuple[float, float, float]
    radius_m: float
    turns: int = 1
    resistance_ohm: float | None = None


@dataclass(frozen=True, slots=True, kw_only=True)
class DipoleCoil:
    """A calibrated coil: point dipoles per ampere, ``{(position_m, moment_a_m2_per_a)}``."""

    dipoles: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...]
    resistance_ohm: float | None = None


Coil = LoopCoil | DipoleCoil


@dataclass(frozen=True, slots=True)
class _LoopData:
    center: FloatArray
    frame: FloatArray
    radius: float
    turns: float


_PER_AMPERE_CACHE = 8  # point sets whose per-ampere fields a Coils keeps
_NO_CURVATURE = np.zeros((0, 3, 3, 3, 1))  # the compiled pass's curvature slot when unused


class Coils:
    """A set of electromagnets; the command is the current vector ``I`` (n_coils,) [A].

    ``B(p) = A(p) I`` and ``G(p) = sum_c I_c G_c(p)``: linear, so `command_jacobian` is exact
    and independent of ``I``. Loop fields, their gradient and curvature come from the converged
    Biot-Savart quadrature (`solvers._fields`; magpylib's loop field is the tests' check);
    dipole coils are closed forms.

    Parameters
    ----------
    coils : the coils, in command order
    max_current_a : [A] bound on every ``|I_c|`` (None: unbounded)
    max_power_w : [W] bound on ``sum_c R_c I_c^2`` (every coil then needs ``resistance_ohm``)
    """

    def __init__(
        self,
        coils: Sequence[Coil],
        *,
        max_current_a: float | None = None,
        max_power_w: float | None = None,
    ) -> None:
        if len(coils) == 0:
            raise ProblemError("a coil set needs at least one coil", ("coils",))
        self.coils = tuple(coils)
        self._loops: list[_LoopData | None] = []
        self._dipoles: list[tuple[FloatArray, FloatArray] | None] = []
        for c, coil in enumerate(self.coils):
            loc: tuple[str | int, ...] = ("coils", c)
            if isinstance(coil, LoopCoil):
                center = _vector(coil.center_m, 3, "center_m", (*loc, "center_m"))
                normal = _vector(coil.normal, 3, "normal", (*loc, "normal"))
                if np.linalg.norm(normal) == 0:
                    raise ProblemError("a coil's normal must be non-zero", (*loc, "normal"))
                if not (math.isfinite(coil.radius_m) and coil.radius_m > 0):
                    raise ProblemError("radius_m must be positive [m]", (*loc, "radius_m"))
                if coil.turns < 1:
                    raise ProblemError("turns must be at least 1", (*loc, "turns"))
                self._loops.append(
                    _LoopData(
                        center,
                        _fields.frame_from_normal(normal),
                        float(coil.radius_m),
                        float(coil.turns),
                    )
                )
                self._dipoles.append(None)
            else:
                if len(coil.dipoles) == 0:
                    raise ProblemError(
                        "a calibrated coil needs at least one dipole", (*loc, "dipoles")
                    )
                pos = np.array(
                    [
                        _vector(p, 3, "position_m", (*loc, "dipoles", d, "position_m"))
                        for d, (p, _) in enumerate(coil.dipoles)
                    ]
                )
                mom = np.array(
                    [
                        _vector(
                            m, 3, "moment_a_m2_per_a", (*loc, "dipoles", d, "moment_a_m2_per_a")
                        )
                        for d, (_, m) in enumerate(coil.dipoles)
                    ]
                )
                self._loops.append(None)
                self._dipoles.append((pos, mom))
            if coil.resistance_ohm is not None and not (
                math.isfinite(coil.resistance_ohm) and coil.resistance_ohm > 0
            ):
                raise ProblemError(
                    "resistance_ohm must be positive [ohm]", (*loc, "resistance_ohm")
                )
        if max_current_a is not None and not (math.isfinite(max_current_a) and max_current_a > 0):
            raise ProblemError("max_current_a must be positive [A]", ("max_current_a",))
        if max_power_w is not None:
            if not (math.isfinite(max_power_w) and max_power_w > 0):
                raise ProblemError("max_power_w must be positive [W]", ("max_power_w",))
            missing = [c for c, coil in enumerate(self.coils) if coil.resistance_ohm is None]
            if missing:
                raise ProblemError(
                    f"max_power_w needs resistance_ohm on every coil; missing on coils {missing}",
                    ("coils", missing[0], "resistance_ohm"),
                )
        self.max_current_a = max_current_a
        self.max_power_w = max_power_w
        self._loop_ids = [c for c in range(self.n_coils) if self._loops[c] is not None]
        loops = [lp for lp in self._loops if lp is not None]
        self._loop_arrays = (
            np.array([lp.center for lp in loops]).reshape(-1, 3),
            np.array([lp.frame for lp in loops]).reshape(-1, 3, 3),
            np.array([lp.radius for lp in loops], dtype=np.float64),
            np.array([lp.turns for lp in loops], dtype=np.float64),
        )
        # the per-ampere pass's fixed inputs, laid out once (each Newton evaluation of a
        # chain in the coils' field calls it: rebuilding them per call was a fifth of it)
        self._loop_columns = np.asarray(self._loop_ids, dtype=np.int64)
        self._dipole_ids = [c for c in range(self.n_coils) if self._loops[c] is None]
        self._loop_arrays = tuple(np.ascontiguousarray(a) for a in self._loop_arrays)
        # the last few point sets' per-ampere fields: a Newton line search, the torque scale
        # and the step's Hessian evaluate the same link centres again (read-only arrays;
        # replaced whole, so concurrent designs sharing a built-in coil set only miss)
        self._cache: tuple[tuple[bytes, bool, bool, tuple], ...] = ()

    @property
    def n_coils(self) -> int:
        return len(self.coils)

    @property
    def tangent_size(self) -> int:
        return self.n_coils

    def per_ampere(
        self, points: FloatArray, *, curvature: bool = True, planar: bool = False
    ) -> tuple[FloatArray, FloatArray, FloatArray | None]:
        """Each coil's field per ampere and its derivatives.

        Returns A (N, 3, C) [T/A], dA/dx (N, 3, 3, C) [T/(A m)] and d2A/dx2 (N, 3, 3, 3, C)
        [T/(A m^2)] (None unless ``curvature``); column c is coil c carrying 1 A. The arrays
        are read-only: the last few point sets' values are kept and served again.
        ``planar``: only the in-plane derivatives (dA_i/dx_j, d2A_i/dx_j dx_k for i, j, k in
        {x, y}; A whole) are computed, the same numbers to the bit, the others NaN (what a
        planar chain reads, DESIGN §9: `solvers._coil_kernels`).
        """
        p = np.ascontiguousarray(_points(points))
        key = p.tobytes()
        for k, has_curvature, partial, value in self._cache:
            # a whole entry serves a planar request, never the other way round
            if k == key and (has_curvature or not curvature) and (planar or not partial):
                return value if curvature else (value[0], value[1], None)
        value = self._per_ampere(p, curvature, planar)
        for a in value:
            if a is not None:
                a.flags.writeable = False
        self._cache = (
            (key, curvature, planar, value), *self._cache[: _PER_AMPERE_CACHE - 1]
        )
        return value

    def _per_ampere(
        self, p: FloatArray, curvature: bool, planar: bool = False
    ) -> tuple[FloatArray, FloatArray, FloatArray | None]:
        N, C = len(p), self.n_coils
        A = np.empty((N, 3, C))
        GA = np.empty((N, 3, 3, C))
        HA = np.empty((N, 3, 3, 3, C)) if curvature else None
        loop_ids = self._loop_ids
        if loop_ids:
            centers, frames, radii, turns = self._loop_arrays
            counts = _fields._loops_nodes(centers, frames, radii, p)
            if counts.max() > _fields.MAX_NODES:
                bad = np.flatnonzero(counts > _fields.MAX_NODES)
                c = loop_ids[int(bad[0])]
                raise ProblemError(
                    f"a point lies on the wire of coil {c} or within "
                    f"{7e-4 * radii[bad[0]]:.2g} m of it",
                    ("points",),
                )
            # B from the same converged quadrature as G and H (magpylib's elliptic integrals,
            # the independent check of tests/unit/test_sources.py and the benchmarks, agree to
            # round-off): one compiled pass instead of a second field library per call
            # the compiled pass itself (`_fields.loops_per_ampere` checks its inputs' layout;
            # these are laid out at construction and by _points)
            kernel = _coil_kernels.planar_loops_per_ampere if planar else (
                _fields._loops_per_ampere
            )
            kernel(
                centers, frames, radii, turns, counts, p, HA is not None, self._loop_columns,
                A, GA, _NO_CURVATURE if HA is None else HA,
            )
        for c in self._dipole_ids:
            pos, mom = self._dipoles[c]  # type: ignore[misc]
            if np.min(np.linalg.norm(p[:, None] - pos[None], axis=-1)) == 0.0:
                raise ProblemError(f"a point coincides with a dipole of coil {c}", ("points",))
            Bd, Gd, Hd = _fields.dipole_field(pos, mom, p, curvature=curvature)
            A[:, :, c] = Bd
            GA[:, :, :, c] = Gd
            if HA is not None and Hd is not None:
                HA[..., c] = Hd
        return A, GA, HA

    def kernel_layout(self) -> tuple[FloatArray, ...]:
        """The coil set as the compiled planar equilibrium reads it
        (solvers/_sourced_kernels.py): the loops' centres (L, 3) [m], frames (L, 3, 3), radii
        (L,) [m], turns (L,) and command columns (L,), then every calibrated coil's dipoles
        stacked: positions (D, 3) [m], moments per ampere (D, 3) [A m^2/A] and command
        columns (D,). Laid out once per coil set, shared: callers only read them."""
        kept = getattr(self, "_kernel_layout", None)
        if kept is None:
            ids = self._dipole_ids
            rows = [self._dipoles[c] for c in ids]
            pos = np.concatenate([r[0] for r in rows]) if rows else np.zeros((0, 3))  # type: ignore[index]
            mom = np.concatenate([r[1] for r in rows]) if rows else np.zeros((0, 3))  # type: ignore[index]
            col = np.concatenate(
                [np.full(len(r[0]), c, dtype=np.int64) for c, r in zip(ids, rows, strict=True)]  # type: ignore[index]
            ) if rows else np.zeros(0, dtype=np.int64)
            kept = (*self._loop_arrays, self._loop_columns,
                    *(np.ascontiguousarray(a) for a in (pos, mom, col)))
            self._kernel_layout = kept
        return kept

    def _currents(self, command: FloatArray) -> FloatArray:
        return _vector(command, self.n_coils, "the coil currents [A]", ("command",))

    def at(
        self, command: FloatArray, points: FloatArray, *, curvature: bool = True,
        planar: bool = False,
    ) -> FieldAtLinks:
        """The field at ``points`` (N, 3) [m] for the currents ``command`` [A]; ``planar``:
        the gradient's and curvature's out-of-plane entries NaN (`per_ampere`)."""
        current = self._currents(command)
        A, GA, HA = self.per_ampere(points, curvature=curvature, planar=planar)
        return FieldAtLinks(
            field_t=A @ current,
            gradient_t_per_m=GA @ current,
            curvature_t_per_m2=None if HA is None else HA @ current,
        )

    def command_jacobian(self, command: FloatArray, points: FloatArray) -> FieldJacobian:
        self._currents(command)
        A, GA, _ = self.per_ampere(points, curvature=False)
        return FieldJacobian(field=A, gradient=GA)

    def retract(self, command: FloatArray, delta: FloatArray) -> FloatArray:
        return self._currents(command) + _vector(delta, self.n_coils, "step", ("delta",))

    def limits(self, command: FloatArray) -> list[Limit]:
        """``|I_c + d_c| <= max_current_a`` (a box) and ``||sqrt(R) (I + d)||_2 <= sqrt(P)``."""
        current = self._currents(command)
        out: list[Limit] = []
        C = self.n_coils
        if self.max_current_a is not None:
            out.append(
                BoxLimit(
                    name="max_current_a",
                    indices=np.arange(C),
                    lower=-self.max_current_a - current,
                    upper=self.max_current_a - current,
                )
            )
        if self.max_power_w is not None:
            root_r = np.sqrt([float(c.resistance_ohm) for c in self.coils])  # type: ignore[arg-type]
            out.append(
                ConeLimit(
                    name="max_power_w",
                    A=np.diag(root_r),
                    b=root_r * current,
                    bound=math.sqrt(self.max_power_w),
                )
            )
        return out

    def power_w(self, command: FloatArray) -> float:
        """Dissipated power ``sum_c R_c I_c^2`` [W] (needs every resistance)."""
        current = self._currents(command)
        return float(
            sum(float(c.resistance_ohm) * i * i for c, i in zip(self.coils, current, strict=True))
        )  # type: ignore[arg-type]


# ============================================================================ magnets
@dataclass(frozen=True, slots=True, kw_only=True)
class Magnet:
    """A permanent magnet magnetised along its own z axis (an arm-held external magnet).

    shape : "cylinder" (dimensions_m = (diameter, height)) or "cuboid" ((a, b, c) side lengths
        along the magnet's x, y, z)
    remanence_t : [T] remanent flux density (magpylib's polarization), along local +z
    workspace_min_m, workspace_max_m : [m] box that the magnet's centre must stay in
    min_distance_m : [m] least distance from its surface to the tentacle's surface
    bounding_radius_m : [m] (derived) radius of the smallest centred sphere holding the
        magnet: a cheap, conservative first test of clearance
    """

    shape: Literal["cylinder", "cuboid"]
    dimensions_m: tuple[float, ...]
    remanence_t: float
    workspace_min_m: tuple[float, float, float] | None = None
    workspace_max_m: tuple[float, float, float] | None = None
    min_distance_m: float = 0.0
    bounding_radius_m: float = field(init=False, default=0.0)

    def __post_init__(self) -> None:
        dims = np.asarray(self.dimensions_m, dtype=np.float64)
        if self.shape == "cylinder":
            if dims.shape != (2,):
                raise ProblemError(
                    "a cylinder's dimensions_m are (diameter, height) [m]", ("dimensions_m",)
                )
            radius = math.hypot(dims[0] / 2, dims[1] / 2)
        elif self.shape == "cuboid":
            if dims.shape != (3,):
                raise ProblemError(
                    "a cuboid's dimensions_m are three side lengths [m]", ("dimensions_m",)
                )
            radius = float(np.linalg.norm(dims / 2))
        else:
            raise ProblemError(f"unknown magnet shape {self.shape!r}", ("shape",))
        if not (np.all(np.isfinite(dims)) and np.all(dims > 0)):
            raise ProblemError("dimensions_m must be positive [m]", ("dimensions_m",))
        if not math.isfinite(self.remanence_t):
            raise ProblemError("remanence_t must be finite [T]", ("remanence_t",))
        if (self.workspace_min_m is None) != (self.workspace_max_m is None):
            raise ProblemError(
                "give both workspace_min_m and workspace_max_m, or neither", ("workspace",)
            )
        if self.workspace_min_m is not None and np.any(
            np.asarray(self.workspace_min_m) > np.asarray(self.workspace_max_m)
        ):
            raise ProblemError("workspace_min_m must not exceed workspace_max_m", ("workspace",))
        if not (math.isfinite(self.min_distance_m) and self.min_distance_m >= 0):
            raise ProblemError("min_distance_m must be >= 0 [m]", ("min_distance_m",))
        object.__setattr__(self, "bounding_radius_m", radius)


def magnet_poses(positions_m: FloatArray, orientations: FloatArray) -> FloatArray:
    """Pack poses into a command (M, 7): position [m] then unit quaternion [w, x, y, z]."""
    p = np.asarray(positions_m, dtype=np.float64).reshape(-1, 3)
    q = np.asarray(orientations, dtype=np.float64).reshape(-1, 4)
    return np.hstack([p, q / np.linalg.norm(q, axis=1, keepdims=True)])


_RECENT = 8  # evaluations (and checked commands) PermanentMagnets keeps (see _per_magnet)


def _trim(kept: dict) -> None:
    """Drop the oldest entries beyond _RECENT (insertion order)."""
    while len(kept) > _RECENT:
        try:
            kept.pop(next(iter(kept)))
        except (KeyError, StopIteration, RuntimeError):  # another thread trimmed it
            break


class PermanentMagnets:
    """Permanent magnets at poses; the command is (M, 7): ``[x, y, z, qw, qx, qy, qz]`` each.

    A magnet at pose (x0, R) gives ``B(p) = R B0(R^T (p - x0))`` (B0: the magnet at the
    origin, axis z), so with ``r = p - x0``, for the step ``(dx, w)`` (``R <- exp([w]x) R``):
    ``dB = -G dx + w x B - G (w x r)``  and
    ``dG = -H[dx] + [w]x G - G [w]x - H[w x r]``  (``H[v]_ij = H_ijk v_k``),
    exact given B, G, H. B is magpylib's (its core functions); G and H are central differences
    of it in x and y, completed by curl B = 0 and div B = 0 (`solvers._fields.magnet_field`).
    """

    def __init__(self, magnets: Sequence[Magnet]) -> None:
        if len(magnets) == 0:
            raise ProblemError("give at least one magnet", ("magnets",))
        self.magnets = tuple(magnets)
        self._shapes = [m.shape for m in self.magnets]
        self._dims = [np.asarray(m.dimensions_m, dtype=np.float64) for m in self.magnets]
        self._remanences = np.array([m.remanence_t for m in self.magnets], dtype=np.float64)
        # all cylinders: the whole evaluation in one compiled call, to the bit the NumPy one
        # (solvers._magnet_kernels.cylinders_field); (radius, half height) [m] per magnet
        self._cylinders = None if any(s != "cylinder" for s in self._shapes) else (
            np.array([d[0] / 2 for d in self._dims]), np.array([d[1] / 2 for d in self._dims]))
        self._recent: dict[tuple[bytes, bytes], tuple] = {}
        self._checked: dict[bytes, tuple[FloatArray, FloatArray]] = {}  # command: poses, frames

    def __getstate__(self) -> dict:
        return {"magnets": self.magnets}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["magnets"])  # type: ignore[misc]

    @property
    def n_magnets(self) -> int:
        return len(self.magnets)

    @property
    def tangent_size(self) -> int:
        return 6 * self.n_magnets

    def _poses(self, command: FloatArray) -> FloatArray:
        c = np.asarray(command, dtype=np.float64)
        key = c.tobytes()
        hit = self._checked.get(key)
        if hit is not None and hit[0].shape == c.shape:
            return hit[0].copy()
        poses = self._check_poses(c)
        entry = (poses, _fields.quat_to_matrix(poses[:, 3:]))
        self._checked[key] = entry
        self._checked[poses.tobytes()] = entry  # what _frames looks up (normalised)
        _trim(self._checked)
        return poses.copy()

    def cylinder_layout(
        self, command: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray] | None:
        """For all-cylinder magnets at the poses ``command``: (centres (M, 3) [m], frames
        (M, 3, 3), radii (M,) [m], half heights (M,) [m], remanences (M,) [T]), the arguments
        of the compiled cylinder field (solvers/_magnet_kernels.py) that a load evaluating
        the field with its own compiled pass hands on; None when any magnet is not a
        cylinder (the NumPy field `at` then serves)."""
        if self._cylinders is None:
            return None
        poses = self._poses(command)
        return (np.ascontiguousarray(poses[:, :3]), self._frames(poses), *self._cylinders,
                self._remanences)

    def _frames(self, poses: FloatArray) -> FloatArray:
        """The magnets' rotation matrices (M, 3, 3) of checked poses (kept, as `_poses`)."""
        hit = self._checked.get(poses.tobytes())
        return hit[1] if hit is not None else _fields.quat_to_matrix(poses[:, 3:])

    def _check_poses(self, c: FloatArray) -> FloatArray:
        if c.shape != (self.n_magnets, 7) or not np.all(np.isfinite(c)):
            raise ProblemError(
                f"magnet poses must be finite, shape ({self.n_magnets}, 7): "
                f"[x, y, z, qw, qx, qy, qz] per magnet; got {c.shape}",
                ("command",),
            )
        norms = np.linalg.norm(c[:, 3:], axis=1)
        if np.any(norms == 0):
            raise ProblemError("a magnet's orientation quaternion is zero", ("command",))
        return np.hstack([c[:, :3], c[:, 3:] / norms[:, None]])

    def _per_magnet(
        self, poses: FloatArray, points: FloatArray, curvature: bool
    ) -> tuple[FloatArray, FloatArray, FloatArray | None]:
        # a Newton step, its line search, the stability check and the field report evaluate
        # the same pose at the same points again (a third of the calls in a pose design):
        # the last few results are kept, an entry with curvature also serving one without.
        # The arrays returned are shared, so callers only read them (at() sums copies).
        key = (poses.tobytes(), points.tobytes())
        hit = self._recent.get(key)
        if hit is not None and (hit[2] is not None or not curvature):
            return hit[0], hit[1], hit[2] if curvature else None
        out = self._evaluate(poses, points, curvature)
        self._recent[key] = out
        _trim(self._recent)
        return out

    def _evaluate(
        self, poses: FloatArray, points: FloatArray, curvature: bool
    ) -> tuple[FloatArray, FloatArray, FloatArray | None]:
        frames = self._frames(poses)
        if self._cylinders is not None:
            from ._magnet_kernels import cylinders_field

            d, B, G, H = cylinders_field(
                np.ascontiguousarray(points), np.ascontiguousarray(poses[:, :3]),
                np.ascontiguousarray(frames), *self._cylinders, self._remanences,
                _fields.GRADIENT_STEP_REL, _fields.CURVATURE_STEP_REL,
                _fields._STENCIL_OFFSETS, curvature, _fields._SYM3,
            )
        else:
            d = self._distances(poses, frames, points)
        if np.any(d <= 0):
            k, n = np.argwhere(d <= 0)[0]
            raise ProblemError(f"point {n} lies on or inside magnet {k}", ("points", int(n)))
        if self._cylinders is not None:
            if len(B) == 0:  # the kernel stops at a distance that is not > 0 (not finite)
                raise ProblemError("the magnets' distances to the points are not finite",
                                   ("points",))
            return B, G, (H if curvature else None)
        return _fields.magnet_field(
            self._shapes, self._dims, self._remanences, poses[:, :3], frames, d, points,
            curvature=curvature,
        )

    def field_only(self, command: FloatArray, points: FloatArray) -> FloatArray:
        """B (N, 3) [T] alone, summed over the magnets (no derivatives): one core call."""
        poses, p = self._poses(command), _points(points)
        frames = self._frames(poses)
        d = self._distances(poses, frames, p)
        if np.any(d <= 0):
            k, n = np.argwhere(d <= 0)[0]
            raise ProblemError(f"point {n} lies on or inside magnet {k}", ("points", int(n)))
        return _fields.magnets_b(
            self._shapes, self._dims, self._remanences, poses[:, :3], frames, p
        ).sum(axis=0)

    def at(
        self, command: FloatArray, points: FloatArray, *, curvature: bool = True
    ) -> FieldAtLinks:
        poses, p = self._poses(command), _points(points)
        B, G, H = self._per_magnet(poses, p, curvature)
        return FieldAtLinks(
            field_t=B.sum(axis=0),
            gradient_t_per_m=G.sum(axis=0),
            curvature_t_per_m2=None if H is None else H.sum(axis=0),
        )

    def command_jacobian(self, command: FloatArray, points: FloatArray) -> FieldJacobian:
        poses, p = self._poses(command), _points(points)
        B, G, H = self._per_magnet(poses, p, True)
        assert H is not None
        N, M = len(p), self.n_magnets
        JB = np.zeros((N, 3, 6 * M))
        JG = np.zeros((N, 3, 3, 6 * M))
        eps = np.zeros((3, 3, 3))  # Levi-Civita: (w x v)_i = eps_ijk w_j v_k
        eps[0, 1, 2] = eps[1, 2, 0] = eps[2, 0, 1] = 1.0
        eps[0, 2, 1] = eps[2, 1, 0] = eps[1, 0, 2] = -1.0
        for k in range(M):
            r = p - poses[k, :3]
            JB[:, :, 6 * k : 6 * k + 3] = -G[k]
            JG[:, :, :, 6 * k : 6 * k + 3] = -H[k]
            # d/dw_a of (w x v) = eps_iak v_k ; w x B and G (w x r)
            cross_r = np.einsum("iak,nk->nia", eps, r)  # (N, 3, 3): d(w x r)_i / dw_a
            JB[:, :, 6 * k + 3 : 6 * k + 6] = np.einsum("iak,nk->nia", eps, B[k]) - np.einsum(
                "nij,nja->nia", G[k], cross_r
            )
            # [w]x G - G [w]x - H[w x r]; ([w]x)_il = eps_ial w_a
            JG[:, :, :, 6 * k + 3 : 6 * k + 6] = (
                np.einsum("ial,nlj->nija", eps, G[k])
                - np.einsum("nil,laj->nija", G[k], eps)
                - np.einsum("nijl,nla->nija", H[k], cross_r)
            )
        return FieldJacobian(field=JB, gradient=JG)

    def retract(self, command: FloatArray, delta: FloatArray) -> FloatArray:
        poses = self._poses(command)
        d = _vector(delta, self.tangent_size, "step", ("delta",)).reshape(-1, 6)
        out = poses.copy()
        out[:, :3] += d[:, :3]
        for k in range(self.n_magnets):
            out[k, 3:] = _fields.quat_retract(poses[k, 3:], d[k, 3:])
        return out

    def limits(self, command: FloatArray) -> list[Limit]:
        """Each magnet's centre in its workspace box (exact) and its clearance (nonconvex)."""
        poses = self._poses(command)
        out: list[Limit] = []
        for k, m in enumerate(self.magnets):
            if m.workspace_min_m is not None:
                out.append(
                    BoxLimit(
                        name=f"magnet {k} workspace",
                        indices=np.arange(6 * k, 6 * k + 3),
                        lower=np.asarray(m.workspace_min_m, dtype=np.float64) - poses[k, :3],
                        upper=np.asarray(m.workspace_max_m, dtype=np.float64) - poses[k, :3],
                    )
                )
            out.append(
                ClearanceLimit(
                    name=f"magnet {k} clearance", magnet=k, min_distance_m=m.min_distance_m
                )
            )
        return out

    def _distances(self, poses: FloatArray, frames: FloatArray, p: FloatArray) -> FloatArray:
        """Signed surface distances (M, N) [m] alone (`surface_distance` without its Jacobian)."""
        dist = np.empty((self.n_magnets, len(p)))
        for k, m in enumerate(self.magnets):
            local = (p - poses[k, :3]) @ frames[k]
            dims = self._dims[k]
            if m.shape == "cylinder":
                dist[k] = _fields.cylinder_distance_only(local, dims[0] / 2, dims[1] / 2)
            else:
                dist[k] = _fields.box_distance_only(local, dims / 2)
        return dist

    def surface_distance(
        self, command: FloatArray, points: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Signed distance (M, N) [m] from each magnet's surface to the points (< 0 inside).

        Also returns its derivative (M, N, 6 M) in the pose step: translation invariance gives
        ``-grad_p d`` for the position and ``-(r x grad_p d)`` for the rotation vector.
        """
        poses, p = self._poses(command), _points(points)
        M, N = self.n_magnets, len(p)
        dist = np.empty((M, N))
        jac = np.zeros((M, N, 6 * M))
        frames = self._frames(poses)
        for k, m in enumerate(self.magnets):
            R = frames[k]
            r = p - poses[k, :3]
            local = r @ R
            dims = self._dims[k]
            if m.shape == "cylinder":
                d, g_local = _fields.cylinder_distance(local, dims[0] / 2, dims[1] / 2)
            else:
                d, g_local = _fields.box_distance(local, dims / 2)
            g = g_local @ R.T
            dist[k] = d
            jac[k, :, 6 * k : 6 * k + 3] = -g
            jac[k, :, 6 * k + 3 : 6 * k + 6] = -np.cross(r, g)
        return dist, jac
