"""Fabrication and actuation tolerances, and the spread of the shapes they cause.

A design is exact for the nominal tentacle; the one that comes out of the mould is not. A
*sampled tentacle* draws, independently and uniformly within +-its tolerance
(docs/robustness.md, DESIGN.md section 10):

* per segment s, a remanence factor ``1 + u_s``, ``|u_s| <= remanence_rel`` (the moment
  ``mu_s`` scales with it: the doping of each segment varies);
* per segment s, a rotation of the magnetisation direction by ``a_s``,
  ``|a_s| <= magnetization_angle`` [rad] (the jig holds each segment a few degrees off);
  in the plane a signed rotation, in 3-D about the axis ``cos(phi_s) e1 + sin(phi_s) e2``
  perpendicular to ``mu_s`` (``phi_s`` uniform in [0, 2 pi));
* one Young's modulus factor ``1 + u_E`` for the whole tentacle, ``|u_E| <=
  young_modulus_rel`` (one batch of silicone), applied to both of its materials;
* per step k, a field magnitude factor ``1 + u_k``, ``|u_k| <= field_rel`` (the actuator's
  calibration): the tentacle feels ``(1 + u_k) B(k)`` where ``B(k)`` is commanded.

Draws: ``numpy.random.default_rng(seed)``; sample i is row i of
``rng.uniform(-1, 1, (samples, 4 n + 1))``, laid out as
``[u_rem (n) | u_angle (n) | u_axis (n) | u_E (1) | u_field (n)]`` and scaled by the
tolerances (``phi = pi (u_axis + 1)``). Every number is drawn whatever the tolerances, so
the first m samples of a report are the m samples of a smaller one, and two reports that
differ in one tolerance share the draws of the others (common random numbers).

Each sample's reached shapes are the full follow-the-leader insertion (``forward.insert``:
push-out, field ramp, snap-through) of the sampled tentacle under the design's commanded
fields, judged as a design is judged (``assessment.assess``): admissible when every shape is
stable, none snaps through, every shape keeps ``min_clearance`` and every *commanded* field
is within the actuator's limit (the calibration error changes what the tentacle feels, not
what the actuator is asked for). The error is the full-shape RMS (metrics.py; 3-D distances
in 3-D) against the desired shapes, or, without a desired path, against the nominal reached
shapes.

Sensitivity (``sensitivity``): first order, from implicit derivatives of every nominal
reached equilibrium (no extra insertion). With ``dtheta/dp = -H^-1 d(dU/dtheta)/dp`` at each
step and the link centres' Jacobian, the centre deviations are ``dc = sum_i J_i u_i``; for
independent uniform ``u_i`` (variance ``t_i^2 / 3``) their mean square over all steps and
centres is ``sum_i t_i^2 ||J_i||^2 / (3 N_c)``. A tolerance's ``shape_rms`` is the square
root of its terms (the RMS deviation it alone causes, to first order), ``per_unit`` the same
per unit of tolerance (``shape_rms / t``, defined at ``t = 0`` too), ``share`` its part of
the total variance. It is a local statement: it says nothing about snap-through, contact or
loss of stability, which the samples report.

In 3-D (a SpatialEnvironment) each sample is the 3-D insertion and the derivatives are in the
chain's link-local rotations (``spatial_shape_jacobian``); a segment's angle has a column per
axis of ``perpendicular_basis``, and, the axis being uniform on their circle, its mean square
is half their sum.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from .assessment import FIELD_LIMIT_SLACK, assess
from .chain import Chain
from .design import ProgressCallback, design, model_name
from .errors import ProblemError
from .forward import Insertion, equilibrium_sensitivity, insert
from .metrics import compute_metrics_from_centres, desired_shape_points
from .model import (
    Environment,
    FloatArray,
    Material,
    StiffnessRule,
    Tentacle,
    check_design_inputs,
)
from .path import DesiredPath, ObstacleLike
from .problem import (
    ROD_RESOLUTION,
    DesignOptions,
    DesignProblem,
    at_resolution,
    design_warnings,
    require_uniform_field,
)
from .result import Candidate, DesignResult, Metrics, Shape
from .spatial import SpatialChain, SpatialEnvironment, check_spatial_inputs, hat

MAX_SAMPLES = 4096
MAX_RELATIVE_TOLERANCE = 0.9  # [-] a factor 1 + u must stay positive, with room to spare
MAX_ANGLE_TOLERANCE = math.pi / 2  # [rad]

FailureCause = Literal["unstable", "snap_through", "contact", "field_limit"]
FAILURE_CAUSES: tuple[FailureCause, ...] = ("unstable", "snap_through", "contact", "field_limit")
TOLERANCE_NAMES = ("remanence_rel", "young_modulus_rel", "magnetization_angle", "field_rel")
Reference = Literal["desired", "nominal"]


@dataclass(frozen=True, slots=True, kw_only=True)
class Tolerances:
    """Half-widths of the uniform distributions of a sampled tentacle (module docstring).

    remanence_rel [-], young_modulus_rel [-], field_rel [-]: relative, in [0, 0.9];
    magnetization_angle [rad] in [0, pi/2]; samples [-] in 1..MAX_SAMPLES; seed [-] >= 0;
    optimize: ``robust_design`` picks the design for the sampled tentacles.
    """

    remanence_rel: float = 0.1
    young_modulus_rel: float = 0.2
    magnetization_angle: float = 0.087
    field_rel: float = 0.0
    samples: int = 64
    seed: int = 0
    optimize: bool = False  # robust design (``robust_design``): select for the samples

    def __post_init__(self) -> None:
        loc = ("robustness",)
        for name in ("remanence_rel", "young_modulus_rel", "field_rel"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= MAX_RELATIVE_TOLERANCE):
                raise ProblemError(
                    f"{name} must be in [0, {MAX_RELATIVE_TOLERANCE}], got {v!r}", (*loc, name)
                )
        a = self.magnetization_angle
        if not (math.isfinite(a) and 0.0 <= a <= MAX_ANGLE_TOLERANCE):
            raise ProblemError(
                f"magnetization_angle must be in [0, pi/2] rad, got {a!r}",
                (*loc, "magnetization_angle_rad"),
            )
        if not (isinstance(self.samples, int) and 1 <= self.samples <= MAX_SAMPLES):
            raise ProblemError(f"samples must be in 1..{MAX_SAMPLES}", (*loc, "samples"))
        if not (isinstance(self.seed, int) and self.seed >= 0):
            raise ProblemError("seed must be a non-negative integer", (*loc, "seed"))

    def value(self, name: str) -> float:
        return float(getattr(self, name))


# ----------------------------------------------------------------------------- sampling
@dataclass(frozen=True, slots=True, kw_only=True)
class Perturbation:
    """One sampled tentacle and actuator (module docstring).

    remanence_factor (n,) [-] per segment (row 0 = tip); rotation (n,) [rad] of each
    segment's magnetisation (counter-clockwise in the plane); axis_phase (n,) [rad] the
    rotation axis in 3-D (unused in the plane); young_modulus_factor [-]; field_factor (n,)
    [-] per step (row k-1 = step k).
    """

    remanence_factor: FloatArray
    rotation: FloatArray
    axis_phase: FloatArray
    young_modulus_factor: float
    field_factor: FloatArray

    def tentacle(self, tentacle: Tentacle) -> Tentacle:
        """The tentacle with both materials' Young's modulus scaled (the nominal one itself
        for a factor of exactly 1, so a zero tolerance reuses its chains)."""
        f = self.young_modulus_factor
        if f == 1.0:
            return tentacle
        return replace(
            tentacle,
            plain=Material(young_modulus=tentacle.plain.young_modulus * f,
                           density=tentacle.plain.density),
            magnetic=Material(young_modulus=tentacle.magnetic.young_modulus * f,
                              density=tentacle.magnetic.density),
        )

    def magnetization(self, mu: FloatArray) -> FloatArray:
        """Sampled moments (n, d) [A m^2], body frame: each scaled, then rotated."""
        scaled = np.asarray(mu, dtype=np.float64) * self.remanence_factor[:, None]
        return rotate_moments(scaled, self.rotation, self.axis_phase)

    def fields(self, fields: FloatArray) -> FloatArray:
        """The fields (n, d) [T] the sampled tentacle feels."""
        return np.asarray(fields, dtype=np.float64) * self.field_factor[:, None]


def draw_perturbations(tolerances: Tolerances, n_segments: int) -> tuple[Perturbation, ...]:
    """The ``tolerances.samples`` sampled tentacles of ``n_segments`` segments, from the seed
    (layout in the module docstring)."""
    n = n_segments
    rng = np.random.default_rng(tolerances.seed)
    U = rng.uniform(-1.0, 1.0, (tolerances.samples, 4 * n + 1))
    t = tolerances
    return tuple(
        Perturbation(
            remanence_factor=1.0 + t.remanence_rel * row[:n],
            rotation=t.magnetization_angle * row[n : 2 * n],
            axis_phase=math.pi * (row[2 * n : 3 * n] + 1.0),
            young_modulus_factor=float(1.0 + t.young_modulus_rel * row[3 * n]),
            field_factor=1.0 + t.field_rel * row[3 * n + 1 :],
        )
        for row in U
    )


def _same_draw(a: Perturbation, b: Perturbation) -> bool:
    """Whether two sampled tentacles are the same draw, bit for bit."""
    return a.young_modulus_factor == b.young_modulus_factor and all(
        np.array_equal(getattr(a, f), getattr(b, f))
        for f in ("remanence_factor", "rotation", "axis_phase", "field_factor"))


def rotate_moments(mu: FloatArray, angle: FloatArray, axis_phase: FloatArray) -> FloatArray:
    """Each row of ``mu`` (n, 2) or (n, 3) rotated by ``angle`` (n,) [rad].

    Planar: counter-clockwise by the signed angle. 3-D: about the unit axis
    ``cos(phi) e1 + sin(phi) e2`` perpendicular to the row (``phi = axis_phase``; e1, e2 an
    orthonormal basis of the plane normal to it), by Rodrigues' formula; the angle between
    a row and its image is then exactly ``|angle|``.
    """
    mu = np.asarray(mu, dtype=np.float64)
    a = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    if mu.shape[1] == 2:
        out = np.empty_like(mu)
        out[:, 0] = c * mu[:, 0] - s * mu[:, 1]
        out[:, 1] = s * mu[:, 0] + c * mu[:, 1]
        return out
    if mu.shape[1] != 3:
        raise ProblemError(f"moments must have 2 or 3 components, got {mu.shape[1]}",
                           ("magnetization",))
    out = np.empty_like(mu)
    for i, (m, ci, si, phi) in enumerate(zip(mu, c, s, axis_phase, strict=True)):
        norm = float(np.linalg.norm(m))
        if norm == 0.0:
            out[i] = m
            continue
        e1, e2 = perpendicular_basis(m)
        k = math.cos(phi) * e1 + math.sin(phi) * e2
        # Rodrigues with k perpendicular to m: k . m = 0
        out[i] = m * ci + np.cross(k, m) * si
    return out


# ------------------------------------------------------------------------------ results
@dataclass(frozen=True, slots=True, kw_only=True)
class Spread:
    """Distribution of one error over the samples [m]: mean, 95th percentile (linear
    interpolation between order statistics, numpy's default), maximum."""

    mean: float
    p95: float
    max: float

    @staticmethod
    def of(values: Sequence[float]) -> Spread:
        v = np.asarray(values, dtype=np.float64)
        return Spread(mean=float(v.mean()), p95=float(np.percentile(v, 95.0)), max=float(v.max()))


@dataclass(frozen=True, slots=True, kw_only=True)
class Failure:
    """The share of samples [-] whose shape at ``step`` is inadmissible for ``cause``."""

    step: int
    cause: FailureCause
    fraction: float


@dataclass(frozen=True, slots=True, kw_only=True)
class Sensitivity:
    """First-order effect of one tolerance on the reached shapes (module docstring).

    shape_rms [m]: RMS deviation of all centres at all steps caused by this tolerance alone at
    its value; per_unit [m per unit of the tolerance: 1 for relative ones, rad for the
    angle]; share [-] of the total first-order variance (None when there is none);
    parts (n,) [m per unit]: per_unit of each segment's (or, for the field, each step's)
    parameter alone (one entry for Young's modulus).
    """

    shape_rms: float
    per_unit: float
    share: float | None
    parts: FloatArray


@dataclass(frozen=True, slots=True, kw_only=True)
class SampleOutcome:
    """One sampled tentacle's insertion, judged: shape_rms, final_tip [m] against the
    reference; failures: (step, cause) of every inadmissible shape."""

    perturbation: Perturbation
    shapes: tuple[Shape, ...]
    metrics: Metrics
    admissible: bool
    failures: tuple[tuple[int, FailureCause], ...]
    converged: bool


@dataclass(frozen=True, slots=True, kw_only=True)
class RobustnessReport:
    """The spread of a design over sampled tentacles.

    samples: insertions done (fewer than requested only when the time budget ran out, with a
    warning); admissible_fraction [-] and its 95 % Wilson interval; shape_rms and final_tip
    [m] spreads; failures per step and cause; sensitivity per tolerance name (None where the
    nominal shapes have no first-order derivative: an unstable step); reference: what the
    errors are measured against; nominal_*: the nominal tentacle's insertion, judged alike.
    """

    tolerances: Tolerances
    samples: int
    admissible_fraction: float
    admissible_interval: tuple[float, float]
    shape_rms: Spread
    final_tip: Spread
    failures: tuple[Failure, ...]
    sensitivity: dict[str, Sensitivity] | None
    first_order_shape_rms: float | None  # [m] sqrt of the total first-order variance
    reference: Reference
    nominal_admissible: bool
    nominal_shape_rms: float
    outcomes: tuple[SampleOutcome, ...]
    warnings: tuple[str, ...]
    time_s: float


# ------------------------------------------------------------------------------- judging
@dataclass(frozen=True, slots=True)
class _Judge:
    """Reference centres and tips per step, and the admissibility rules of assess."""

    tentacle: Tentacle
    fields: FloatArray  # commanded (n, 2) [T]
    max_field: float
    min_clearance: float
    has_obstacles: bool
    centres: tuple[FloatArray, ...]
    tips: tuple[FloatArray, ...]

    def __call__(self, shapes: tuple[Shape, ...]) -> tuple[Metrics, bool, list[tuple[int, str]]]:
        metrics = compute_metrics_from_centres(
            [s.centres for s in shapes], [s.points[-1] for s in shapes],
            self.centres, self.tips, 0.0, self.tentacle.reference_stiffness,
        )
        a = assess(shapes, self.fields, metrics, max_field=self.max_field,
                   min_clearance=self.min_clearance, has_obstacles=self.has_obstacles)
        norms = np.linalg.norm(self.fields, axis=1)
        failures: list[tuple[int, str]] = []
        for s in shapes:
            if not s.stable:
                failures.append((s.step, "unstable"))
            if s.snap_through:
                failures.append((s.step, "snap_through"))
            if s.contacts:
                failures.append((s.step, "contact"))
            if norms[s.step - 1] > self.max_field * (1 + FIELD_LIMIT_SLACK):
                failures.append((s.step, "field_limit"))
        return metrics, a.admissible, failures


def _reference(
    desired: DesiredPath | None, tentacle: Tentacle, nominal: tuple[Shape, ...]
) -> tuple[tuple[FloatArray, ...], tuple[FloatArray, ...]]:
    if desired is None:
        return tuple(s.centres for s in nominal), tuple(s.points[-1] for s in nominal)
    centres, tips = [], []
    for k in range(1, tentacle.n_segments + 1):
        d = desired_shape_points(desired, tentacle, k)
        centres.append(0.5 * (d[:-1] + d[1:]))
        tips.append(d[-1])
    return tuple(centres), tuple(tips)


# --------------------------------------------------------------------------- sensitivity
def centre_jacobian(chain: Chain, theta: FloatArray, dtheta: FloatArray) -> FloatArray:
    """Centre deviations (N, P, 2) [m per unit] of link angle deviations dtheta (N, P).

    c_j = sum_{i<j} h_i d_i + h_j d_j / 2 and d d_i / d theta_i = perp(d_i), so
    dc_j = sum_{i<j} h_i perp(d_i) dtheta_i + h_j perp(d_j) dtheta_j / 2.
    """
    d, _ = chain.kinematics(theta)
    hp = chain.h[:, None] * np.stack([-d[:, 1], d[:, 0]], axis=1)  # (N, 2)
    w = dtheta[:, :, None] * hp[:, None, :]  # (N, P, 2)
    before = np.cumsum(w, axis=0) - w
    return before + 0.5 * w


def elastic_gradient(chain: Chain, theta: FloatArray) -> FloatArray:
    """The elastic part of dU/dtheta (N,) [N m]: the derivative of the gradient with respect
    to a factor on every joint stiffness (Young's modulus scales them all)."""
    q = theta.copy()
    q[1:] -= theta[:-1]
    kq = chain.stiffness * q
    g = kq.copy()
    g[:-1] -= kq[1:]
    return g


def shape_jacobian(insertion: Insertion, mu: FloatArray, fields: FloatArray) -> FloatArray | None:
    """d(centres of every step) / d(parameters): (N_c, 2, 3n + 1) [m per unit], columns
    ``[u_rem (n) | a (n) | u_E | u_field (n)]`` (the factors' deviations and the rotation
    angles, at zero), rows the centres of steps 1..n stacked. None if a step's equilibrium
    is not a minimum (no implicit derivative)."""
    n = len(mu)
    mu_perp = np.stack([-mu[:, 1], mu[:, 0]], axis=1)
    blocks = []
    for k, state in enumerate(insertion.states):
        chain, eq = state.chain, state.equilibrium
        sens = equilibrium_sensitivity(chain, eq, mu, state.field)
        d_el = eq.hessian.solve(-elastic_gradient(chain, eq.theta))
        if sens is None or d_el is None:
            return None
        d_mu, d_B = sens
        cols = np.zeros((chain.n_links, 3 * n + 1))
        cols[:, :n] = np.einsum("jsc,sc->js", d_mu, mu)
        cols[:, n : 2 * n] = np.einsum("jsc,sc->js", d_mu, mu_perp)
        cols[:, 2 * n] = d_el
        cols[:, 2 * n + 1 + k] = d_B @ fields[k]
        blocks.append(centre_jacobian(chain, eq.theta, cols))
    J = np.concatenate(blocks, axis=0)  # (N_c, P, 2)
    return np.transpose(J, (0, 2, 1))


def perpendicular_basis(m: FloatArray) -> tuple[FloatArray, FloatArray]:
    """An orthonormal basis (e1, e2) of the plane normal to the nonzero 3-vector ``m`` (the
    one ``rotate_moments`` draws its rotation axes in)."""
    e = m / float(np.linalg.norm(m))
    # any vector not parallel to e seeds the perpendicular basis
    seed = np.eye(3)[int(np.argmin(np.abs(e)))]
    e1 = np.cross(e, seed)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(e, e1)


def spatial_centre_jacobian(chain: SpatialChain, R: FloatArray, delta: FloatArray) -> FloatArray:
    """Centre deviations (N, 3, P) [m per unit] of link-local rotations delta (N, 3, P)
    (R_j -> R_j exp([delta_j]x)).

    d_i = R_i e_ins moves by R_i (delta_i x e_ins) = -R_i [e_ins]x delta_i, and
    c_j = sum_{i<j} h_i d_i + h_j d_j / 2 as in the plane."""
    A = -chain.h[:, None, None] * (R @ hat(chain.e_ins))  # (N, 3, 3)
    w = np.einsum("jab,jbp->jap", A, delta)
    before = np.cumsum(w, axis=0) - w
    return before + 0.5 * w


def spatial_elastic_gradient(chain: SpatialChain, R: FloatArray) -> FloatArray:
    """The elastic part of the link-local gradient (N, 3) [N m] at R: the derivative of the
    gradient with respect to a factor on every joint stiffness matrix. The gradient is
    affine in K, so the difference with K doubled is exactly that part."""
    stiffer = copy.copy(chain)
    stiffer.K = 2.0 * chain.K
    zero_mu = np.zeros((chain.tentacle.n_segments, 3))
    zero_B = np.zeros(3)
    _, g2, _ = stiffer.evaluate(R, zero_mu, zero_B)
    _, g1, _ = chain.evaluate(R, zero_mu, zero_B)
    return g2 - g1


def spatial_shape_jacobian(
    insertion: Insertion, mu: FloatArray, fields: FloatArray
) -> FloatArray | None:
    """The 3-D form of ``shape_jacobian``: (N_c, 3, 4n + 1) [m per unit], columns
    ``[u_rem (n) | a e1 (n) | a e2 (n) | u_E | u_field (n)]``, where ``a e1``, ``a e2`` are
    the rotation of segment s's moment by a unit angle about each of the two axes of
    ``perpendicular_basis(mu_s)`` (a moment of zero has zero columns). ``sensitivities``
    averages the two (the axis is uniform on the circle they span). None if a step's
    equilibrium is not a minimum."""
    n = len(mu)
    turned = np.zeros((2, n, 3))  # d mu_s / d a about e1 and e2: e_i x mu_s
    for s in range(n):
        if np.any(mu[s] != 0.0):
            e1, e2 = perpendicular_basis(mu[s])
            turned[0, s] = np.cross(e1, mu[s])
            turned[1, s] = np.cross(e2, mu[s])
    blocks = []
    for k, state in enumerate(insertion.states):
        chain, eq = state.chain, state.equilibrium
        sens = equilibrium_sensitivity(chain, eq, mu, state.field)
        if sens is None:
            return None
        d_el = eq.hessian.solve(-spatial_elastic_gradient(chain, eq.R))
        if d_el is None:
            return None
        d_mu, d_B = sens  # (N, 3, n, 3), (N, 3, 3)
        cols = np.zeros((chain.n_links, 3, 4 * n + 1))
        cols[:, :, :n] = np.einsum("jasc,sc->jas", d_mu, mu)
        cols[:, :, n : 2 * n] = np.einsum("jasc,sc->jas", d_mu, turned[0])
        cols[:, :, 2 * n : 3 * n] = np.einsum("jasc,sc->jas", d_mu, turned[1])
        cols[:, :, 3 * n] = np.asarray(d_el).reshape(chain.n_links, 3)
        cols[:, :, 3 * n + 1 + k] = d_B @ fields[k]
        blocks.append(spatial_centre_jacobian(chain, eq.R, cols))
    return np.concatenate(blocks, axis=0)  # (N_c, 3, 4n + 1)


def sensitivities(
    J: FloatArray, tolerances: Tolerances
) -> tuple[dict[str, Sensitivity], float]:
    """Per tolerance, the first-order RMS deviation of the centres (module docstring), and
    the total [m]."""
    n_c = J.shape[0]
    # ||J_i||^2 / (3 N_c): mean square centre deviation per unit^2 of parameter i
    unit = np.sum(J**2, axis=(0, 1)) / (3.0 * n_c)
    if J.shape[1] == 3:
        # 3-D (spatial_shape_jacobian): the axis cos(phi) e1 + sin(phi) e2 with phi uniform
        # gives E[(cos(phi) x + sin(phi) y)^2] = (x^2 + y^2) / 2 for each segment's angle
        n = (J.shape[2] - 1) // 4
        unit = np.concatenate([unit[:n], 0.5 * (unit[n : 2 * n] + unit[2 * n : 3 * n]),
                               unit[3 * n :]])
    n = (unit.size - 1) // 3
    groups = {
        "remanence_rel": slice(0, n),
        "magnetization_angle": slice(n, 2 * n),
        "young_modulus_rel": slice(2 * n, 2 * n + 1),
        "field_rel": slice(2 * n + 1, 3 * n + 1),
    }
    var = {name: tolerances.value(name) ** 2 * float(np.sum(unit[sl]))
           for name, sl in groups.items()}
    total = sum(var.values())
    out = {
        name: Sensitivity(
            shape_rms=math.sqrt(var[name]),
            per_unit=math.sqrt(float(np.sum(unit[sl]))),
            share=(var[name] / total) if total > 0.0 else None,
            parts=np.sqrt(unit[sl]),
        )
        for name, sl in groups.items()
    }
    return {name: out[name] for name in TOLERANCE_NAMES}, math.sqrt(total)


def wilson_interval(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion."""
    p = successes / trials
    denom = 1.0 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


# --------------------------------------------------------------------------------- report
def robustness_report(
    tentacle: Tentacle,
    environment: Environment | SpatialEnvironment,
    magnetization: FloatArray,
    fields: FloatArray,
    tolerances: Tolerances,
    *,
    obstacles: tuple[ObstacleLike, ...] = (),
    desired: DesiredPath | None = None,
    max_field: float = math.inf,
    min_clearance: float = 0.0,
    time_limit_s: float = math.inf,
) -> RobustnessReport:
    """The spread of a design (magnetization (n, dim) [A m^2] body frame, fields (n, dim)
    [T] commanded, row k-1 at step k) over ``tolerances.samples`` sampled tentacles; 3-D
    exactly when ``environment`` is a SpatialEnvironment (the 3-D insertion, 3-D errors).

    ``desired``: errors against the desired shapes (else against the nominal reached ones);
    ``max_field`` [T] and ``min_clearance`` [m] as in ``assessment.assess``. Sampling stops
    once ``time_limit_s`` [s] is spent (at least one sample is always run), with a warning.
    Raises ProblemError for invalid inputs.
    """
    report, _ = sampled_report(
        tentacle, environment, magnetization, fields, tolerances, obstacles=obstacles,
        desired=desired, max_field=max_field, min_clearance=min_clearance,
        time_limit_s=time_limit_s,
    )
    assert report is not None  # no give_up: always a report
    return report


@dataclass(frozen=True, slots=True)
class Sampled:
    """The insertions behind a report of one design: the nominal tentacle's and the judged
    outcomes of the first ``len(outcomes)`` draws (any report of that design at tolerances
    differing only in ``samples`` draws the same first samples: common random numbers)."""

    nominal: Insertion
    outcomes: tuple[SampleOutcome, ...]


GiveUp = Callable[[bool, Sequence[SampleOutcome]], bool]


def sampled_report(
    tentacle: Tentacle,
    environment: Environment | SpatialEnvironment,
    magnetization: FloatArray,
    fields: FloatArray,
    tolerances: Tolerances,
    *,
    obstacles: tuple[ObstacleLike, ...] = (),
    desired: DesiredPath | None = None,
    max_field: float = math.inf,
    min_clearance: float = 0.0,
    time_limit_s: float = math.inf,
    reuse: Sampled | None = None,
    give_up: GiveUp | None = None,
) -> tuple[RobustnessReport | None, Sampled]:
    """``robustness_report`` with the insertions it did (``Sampled``), reusing ``reuse``'s.

    ``reuse``: insertions of this same design (the same tentacle, environment, obstacles,
    magnetization and fields, bit for bit; the caller's promise) at tolerances equal to
    ``tolerances`` but for ``samples``: its nominal insertion and its outcomes stand for
    this report's first ones (they are the same insertions of the same draws, so the report
    is equal to one that inserts them again). ``give_up(nominal_admissible, outcomes so
    far)``: asked after the nominal insertion and after each sample; when it says True the
    sampling stops and the report is None (a screen that is decided: see
    ``robust_design.selection_pick``). Raises ProblemError for invalid inputs, or a
    ``reuse`` whose draws are not this report's first ones.
    """
    t0 = time.perf_counter()
    spatial = isinstance(environment, SpatialEnvironment)
    check = check_spatial_inputs if spatial else check_design_inputs
    mu, B = check(tentacle, magnetization, fields)
    if desired is not None and len(desired.joint_angles) != tentacle.n_links:
        raise ProblemError("the path and the tentacle have different numbers of links", ("path",))
    obstacles = tuple(obstacles)

    def run(t: Tentacle, m: FloatArray, b: FloatArray) -> Insertion:
        return insert(t, environment, m, b, obstacles, min_clearance=min_clearance)

    draws = draw_perturbations(tolerances, tentacle.n_segments)
    outcomes: list[SampleOutcome] = []
    if reuse is not None:
        done = reuse.outcomes[:len(draws)]
        if any(not _same_draw(o.perturbation, p) for o, p in zip(done, draws, strict=False)):
            raise ProblemError("the reused samples are not this report's first draws")
        nominal = reuse.nominal
        outcomes.extend(done)
    else:
        nominal = run(tentacle, mu, B)
    centres, tips = _reference(desired, tentacle, nominal.shapes)
    judge = _Judge(tentacle, B, max_field, min_clearance, bool(obstacles), centres, tips)
    nominal_metrics, nominal_ok, _ = judge(nominal.shapes)

    if give_up is not None and give_up(nominal_ok, outcomes):
        return None, Sampled(nominal, tuple(outcomes))
    for p in draws[len(outcomes):]:
        if outcomes and time.perf_counter() - t0 > time_limit_s:
            break
        ins = run(p.tentacle(tentacle), p.magnetization(mu), p.fields(B))
        metrics, ok, failures = judge(ins.shapes)
        outcomes.append(SampleOutcome(
            perturbation=p, shapes=ins.shapes, metrics=metrics, admissible=ok,
            failures=tuple(failures),  # type: ignore[arg-type]
            converged=ins.success,
        ))
        if give_up is not None and give_up(nominal_ok, outcomes):
            return None, Sampled(nominal, tuple(outcomes))

    m = len(outcomes)
    admissible = sum(o.admissible for o in outcomes)
    counts: dict[tuple[int, str], int] = {}
    for o in outcomes:
        for key in o.failures:
            counts[key] = counts.get(key, 0) + 1
    order = {c: i for i, c in enumerate(FAILURE_CAUSES)}
    failures = tuple(
        Failure(step=k, cause=c, fraction=counts[(k, c)] / m)  # type: ignore[arg-type]
        for k, c in sorted(counts, key=lambda kc: (kc[0], order[kc[1]]))
    )

    warnings: list[str] = []
    if m < tolerances.samples:
        warnings.append(
            f"robustness: {m} of {tolerances.samples} samples done within the time budget "
            f"({time_limit_s:g} s); the spread is from those"
        )
    unconverged = sum(not o.converged for o in outcomes)
    if unconverged:
        warnings.append(
            f"robustness: in {unconverged} of {m} samples the equilibrium solver did not meet "
            "its tolerance at some step; those shapes are approximate"
        )
    if not nominal_ok:
        warnings.append(
            "robustness: the nominal tentacle's own insertion is not admissible (see the "
            "design's assessment); the samples say how often the fabricated one is"
        )
    J = (spatial_shape_jacobian if spatial else shape_jacobian)(nominal, mu, B)
    if J is None:
        sens, first = None, None
        warnings.append(
            "robustness: no sensitivity, a nominal shape is not a stable equilibrium (no "
            "first-order derivative there)"
        )
    else:
        sens, first = sensitivities(J, tolerances)
    return RobustnessReport(
        tolerances=tolerances,
        samples=m,
        admissible_fraction=admissible / m,
        admissible_interval=wilson_interval(admissible, m),
        shape_rms=Spread.of([o.metrics.shape_rms for o in outcomes]),
        final_tip=Spread.of([o.metrics.final_tip for o in outcomes]),
        failures=failures,
        sensitivity=sens,
        first_order_shape_rms=first,
        reference="nominal" if desired is None else "desired",
        nominal_admissible=nominal_ok,
        nominal_shape_rms=nominal_metrics.shape_rms,
        outcomes=tuple(outcomes),
        warnings=tuple(warnings),
        time_s=time.perf_counter() - t0,
    ), Sampled(nominal, tuple(outcomes))


def _judged_problem(problem: DesignProblem, result: DesignResult) -> DesignProblem:
    """The problem on the model that predicted the result's shapes (the rod when the design
    was refined on it)."""
    if not isinstance(problem, DesignProblem) or not isinstance(result, DesignResult):
        raise ProblemError("a robustness report needs a DesignProblem and its DesignResult")
    if result.predicted_by == model_name(problem.tentacle):
        return problem
    rod = at_resolution(problem, ROD_RESOLUTION, StiffnessRule.CONSISTENT)
    if result.predicted_by != model_name(rod.tentacle):
        raise ProblemError(
            f"the design's shapes come from {result.predicted_by!r}, a model this problem "
            "does not describe"
        )
    return rod


def _report(
    problem: DesignProblem,
    magnetization: FloatArray,
    fields: FloatArray,
    tolerances: Tolerances,
    time_limit_s: float,
) -> RobustnessReport:
    """The report of a design of ``problem`` (``robustness_report`` with its fields)."""
    report, _ = _sampled(problem, magnetization, fields, tolerances, time_limit_s)
    assert report is not None  # no give_up: always a report
    return report


def _sampled(
    problem: DesignProblem,
    magnetization: FloatArray,
    fields: FloatArray,
    tolerances: Tolerances,
    time_limit_s: float,
    *,
    reuse: Sampled | None = None,
    give_up: GiveUp | None = None,
) -> tuple[RobustnessReport | None, Sampled]:
    """``_report`` with its insertions, reusing ``reuse``'s (``sampled_report``)."""
    return sampled_report(
        problem.tentacle,
        problem.environment,
        magnetization,
        fields,
        tolerances,
        obstacles=tuple(problem.obstacles),
        desired=problem.desired,
        max_field=problem.max_field,
        min_clearance=problem.min_clearance,
        time_limit_s=time_limit_s,
        reuse=reuse,
        give_up=give_up,
    )


def design_robustness(
    problem: DesignProblem,
    result: DesignResult,
    tolerances: Tolerances,
    *,
    time_limit_s: float = math.inf,
) -> RobustnessReport:
    """The report of a finished design (``design.design``'s result for ``problem``), on the
    model its shapes were predicted by (the rod when it was refined on the rod). Raises
    ProblemError for a problem with a non-uniform field source (the samples get the design's
    fields as uniform ones)."""
    judged = _judged_problem(problem, result)
    require_uniform_field(judged, "the robustness report")
    return _report(judged, result.magnetization, result.fields, tolerances, time_limit_s)


def robust_key(report: RobustnessReport) -> tuple[bool, float, float]:
    """How robust selection ranks designs, lower is better: the nominal tentacle admissible
    first, then the share of sampled tentacles admissible, then the p95 of their error (which
    counts the nominal error too: it is measured against the desired shapes)."""
    return (not report.nominal_admissible, -report.admissible_fraction, report.shape_rms.p95)


def robust_selection(
    problem: DesignProblem,
    result: DesignResult,
    tolerances: Tolerances,
    *,
    screen_samples: int = 16,
    finalists: int = 2,
    stability_margin: float = DesignOptions().stability_margin,
    time_limit_s: float = math.inf,
) -> tuple[DesignResult, RobustnessReport]:
    """Robust design by selection: of the design's candidates (every start's result and the
    tip-driven variants, ``DesignResult.candidates``), the one that is best for the sampled
    tentacles (``robust_key``), with its report.

    Every candidate is screened on the first ``screen_samples`` draws (common random
    numbers: the same sampled tentacles for all), the best ``finalists`` get the full report,
    and the best of those by ``robust_key`` is returned (the nominal selection on a tie).
    The result is the design's, with the selected candidate's magnetisation, fields, shapes,
    metrics and assessment, and a warning naming both choices. It does not optimise for
    the samples: a design no candidate makes robust stays as robust as its best candidate.
    """
    t0 = time.perf_counter()
    judged = _judged_problem(problem, result)
    pool: list[Candidate] = []
    for c in result.candidates:
        if not any(np.array_equal(c.magnetization, o.magnetization)
                   and np.array_equal(c.fields, o.fields) for o in pool):
            pool.append(c)
    chosen = next((c for c in pool if np.array_equal(c.magnetization, result.magnetization)
                   and np.array_equal(c.fields, result.fields)), None)

    def left() -> float:
        return max(0.0, time_limit_s - (time.perf_counter() - t0))

    if len(pool) <= 1 or chosen is None:
        return result, _report(judged, result.magnetization, result.fields, tolerances,
                               left())
    screen = replace(tolerances, samples=min(screen_samples, tolerances.samples))
    screened = [(robust_key(_report(judged, c.magnetization, c.fields, screen, left())), i)
                for i, c in enumerate(pool)]
    order = [i for _, i in sorted(screened)]
    finals = order[:finalists]
    nominal = pool.index(chosen)
    if nominal not in finals:
        finals.append(nominal)  # the nominal selection is always a finalist: ties go to it
    full = {i: _report(judged, pool[i].magnetization, pool[i].fields, tolerances, left())
            for i in finals}
    best = min(finals, key=lambda i: (robust_key(full[i]), i != nominal))
    report = full[best]
    if best == nominal:
        return result, report
    c, before = pool[best], full[nominal]
    note = (
        f"robust design: selected {c.label} for the sampled tentacles ({_verdict(report)}) "
        f"over {chosen.label}, the nominal optimum ({_verdict(before)}; nominal full-shape "
        f"RMS {c.metrics.shape_rms * 1e3:.3f} mm against {chosen.metrics.shape_rms * 1e3:.3f} "
        "mm)"
    )
    warnings = design_warnings(judged, c.shapes, stability_margin=stability_margin)
    robust = replace(
        result,
        magnetization=c.magnetization,
        fields=c.fields,
        shapes=c.shapes,
        metrics=c.metrics,
        assessment=c.assessment,
        selected=c.label,
        warnings=(note, *warnings),
    )
    return robust, report


def _verdict(report: RobustnessReport) -> str:
    return (f"{100 * report.admissible_fraction:.0f} % of {report.samples} admissible, p95 "
            f"{report.shape_rms.p95 * 1e3:.3f} mm")


def robust_design(
    problem: DesignProblem,
    options: DesignOptions,
    tolerances: Tolerances,
    *,
    progress: ProgressCallback | None = None,
    time_limit_s: float = math.inf,
) -> tuple[DesignResult, RobustnessReport]:
    """``design`` then robust design (``robust_design.robust_optimization``: the
    reached-shape phase re-run for a set of sampled tentacles, kept when the report says it
    is better; robust selection for the rod); the robust phase and the reports get
    ``time_limit_s`` [s] after the design. Raises ProblemError for a problem with a
    non-uniform field source, before designing."""
    from .robust_design import robust_optimization  # it builds on this module

    require_uniform_field(problem, "robust design")

    result = design(problem, options, progress=progress)
    return robust_optimization(problem, options, result, tolerances, time_limit_s=time_limit_s)


__all__ = [
    "FAILURE_CAUSES",
    "TOLERANCE_NAMES",
    "Failure",
    "Perturbation",
    "RobustnessReport",
    "SampleOutcome",
    "Sampled",
    "Sensitivity",
    "Spread",
    "Tolerances",
    "centre_jacobian",
    "design_robustness",
    "draw_perturbations",
    "perpendicular_basis",
    "robust_design",
    "robust_key",
    "robust_selection",
    "robustness_report",
    "rotate_moments",
    "sampled_report",
    "shape_jacobian",
    "spatial_shape_jacobian",
    "wilson_interval",
]
