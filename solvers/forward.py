"""Quasi-static follow-the-leader insertion: the shapes actually reached, at any resolution.

One continuation engine for every chain (chain.py): the paper's one link per segment and
the finely resolved rod alike.

At step k the tentacle is pushed out by one segment under the previous field ``B(k-1)``
(``B(0) = 0``: the field is off before the first segment emerges); then the field ramps
linearly from ``B(k-1)`` to ``B(k)`` while the equilibrium is tracked by predictor-corrector
continuation. The push-out follows one rule at every resolution: the outside length grows a
piece at a time (the emerging material straight along e_ins), each piece relaxed from the
last state. The first piece is max(one link, the segment / ``push_per_segment``): with one
link per segment (the paper's model) that is the paper's push, the whole segment appearing
straight at the insertion point with the earlier links carried one position distally, then
relaxed. A piece after which the links already outside lie further than ``push_tol`` from
where they were, that does not land on a minimum, or whose descent had to leave a saddle, is
halved (a partly emerged link), and a piece that still fails at the finest size is a
snap-through: the tracked equilibrium lost its stability while the segment emerged, at one
link per segment as at many. It either ends at a fold (a jump), or turns unstable at a
bifurcation (a magnet pushed out straight against an axial field: by symmetry the straight
shape stays an equilibrium, an unstable one, which the descent has to leave).

During the ramp a corrector that lands further than ``corrector_tol`` from its prediction,
on a point that is not a minimum, or only after leaving a saddle, halves the ramp step; below
``min_ramp_step`` the branch is lost and the chain *snaps through* to the minimum that
descent finds. Snap-through is reported on the step's shape. The work is bounded: the solver
never loops and never raises for a hard case (a step whose budget ran out is relaxed once and
reported as not converged, ``Shape.converged``).

The rules are written once, against the chain interface of chains.py (the planar chain's
absolute angles, the 3-D chain's link rotations in SO(3): DESIGN.md §8), and run for a
``SpatialEnvironment`` as for the plane. The push-out, the ramp and Newton run in compiled
kernels (_kernels.py for the plane, _spatial_kernels.py in 3-D); the iteration here over the
chain interface (``compiled=False``) is their reference, follows the same rules, reports the
same flags, and solves the chains with dipole interaction (dense Hessians) that the kernels
do not.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import _kernels, _spatial_kernels
from .chain import (
    DEFAULT_NEWTON,
    Chain,
    Equilibrium,
    NewtonOptions,
    Tridiagonal,
    mesh_of,
)
from .chains import ChainFamily, PlanarFamily, SpatialFamily, chain_at, spatial_chain_at
from .errors import OutOfTime, ProblemError
from .model import (
    Environment,
    FloatArray,
    StiffnessRule,
    Tentacle,
    check_design_inputs,
)
from .path import ObstacleLike, as_obstacles, clearance
from .result import Shape
from .spatial import (
    BlockTridiagonal,
    SpatialChain,
    SpatialEnvironment,
    SpatialEquilibrium,
    check_spatial_inputs,
    quaternions,
)


@dataclass(frozen=True, slots=True, kw_only=True)
class ForwardOptions:
    """Tolerances and caps of the insertion (defaults suit every problem in this project).

    newton: the equilibrium solver's tolerances (chain.NewtonOptions).
    max_predicted_step [rad]: the largest angle change a ramp predictor may predict.
    corrector_tol [rad]: a corrected point this far from the prediction is another branch.
    push_per_segment: push-out pieces per segment for chains of several links per segment.
    push_tol [rad]: the corrector bound of one push-out piece.
    max_push_refinement: a piece is halved up to this many times before a lost branch
        counts as a snap-through. Near (not through) a fold the links move fast as the
        tentacle emerges: ten halvings (14 um of a 14 mm segment) tell that from a jump;
        six flagged jumps that finer pieces showed to be continuous.
    min_ramp_step [-]: below this share of the ramp a lost branch counts as a snap-through.
    max_continuation_steps: cap on corrector solves per insertion step (pooled over the
        insertion); once spent, every remaining step is relaxed once, not converged.
    stability_tol [-]: stable means margin > stability_tol (margin: chain.Chain.stability).
    """

    newton: NewtonOptions = DEFAULT_NEWTON
    max_predicted_step: float = 0.15
    corrector_tol: float = 0.02
    push_per_segment: int = 16
    push_tol: float = 0.05
    max_push_refinement: int = 10
    min_ramp_step: float = 1.0 / 1024.0
    max_continuation_steps: int = 2000
    stability_tol: float = 1e-9


DEFAULT_OPTIONS = ForwardOptions()

# the 3-D push-out and ramp in the compiled kernels (_spatial_kernels.push, .ramp); False runs
# their reference, the chain-interface iteration here around the compiled Newton (tests)
_SPATIAL_KERNELS = True


@dataclass(slots=True)
class StepState:
    """The reached equilibrium of one insertion step, what design sensitivities start from
    (planar: Chain and Equilibrium; 3-D: SpatialChain and SpatialEquilibrium)."""

    chain: Chain | SpatialChain
    equilibrium: Equilibrium | SpatialEquilibrium
    field: FloatArray  # (dim,) [T] B(k)
    snapped: bool
    margin: float
    # [N m/rad] lambda_min of the joint Hessian; None until read: a predicted 3-D state
    # (residuals' tracked evaluation) leaves it out, as nothing on the design path reads it
    # and it costs one block-tridiagonal bisection per step
    _min_eigenvalue: float | None = None

    @property
    def min_eigenvalue(self) -> float:
        """lambda_min [N m/rad] of the joint-space Hessian at this equilibrium (computed on
        the first read where the state was made without it)."""
        if self._min_eigenvalue is None:
            eq = self.equilibrium
            if isinstance(self.chain, SpatialChain):
                self._min_eigenvalue = self.chain.min_eigenvalue(eq.R, eq.hessian)
            else:
                self._min_eigenvalue = self.chain.stability(eq.hessian)[1]
        return self._min_eigenvalue


@dataclass(frozen=True, slots=True, kw_only=True)
class Insertion:
    """Outcome of ``insert``: one Shape and one StepState per step, with solver totals."""

    shapes: tuple[Shape, ...]
    states: tuple[StepState, ...] = field(repr=False)
    newton_iterations: int
    continuation_steps: int

    @property
    def converged(self) -> tuple[bool, ...]:
        return tuple(s.converged for s in self.shapes)

    @property
    def success(self) -> bool:
        return all(self.converged)


class _Run:
    """The continuation of one insertion: a chain family (chains.py), the budget, the moments.

    The push-out and the ramp are written once against the chain interface of chains.py
    (``push``, ``ramp``): the planar chain's NumPy reference and the 3-D chain alike. For the
    planar chain ``compiled`` None runs them in the compiled kernels (_kernels.push,
    _kernels.ramp) unless the chain has a dipole term (a dense Hessian); False runs the
    interface's iteration, which is the kernels' reference (tests/unit/test_kernels.py) and
    the dipole chains' solver. Both follow the same rules and report the same flags. For
    the 3-D chain ``compiled`` None runs them in _spatial_kernels.push and .ramp
    (bit-identical to the interface iteration around the compiled Newton, which
    ``_SPATIAL_KERNELS = False`` selects); False runs the interface iteration around
    spatial.equilibrium's NumPy reference.
    """

    def __init__(
        self,
        tentacle: Tentacle,
        environment: Environment | SpatialEnvironment,
        mu: FloatArray,
        opts: ForwardOptions,
        dipole_interaction: bool,
        compiled: bool | None = None,
    ) -> None:
        self.t, self.env, self.opts = tentacle, environment, opts
        self.mu = mu = np.ascontiguousarray(mu, dtype=np.float64)
        self.dipole = dipole_interaction
        self.family: ChainFamily
        self.spatial_kernels = False
        if isinstance(environment, SpatialEnvironment):
            self.family = SpatialFamily(
                tentacle, environment, mu, opts.newton, compiled=compiled is not False
            )
            self.compiled = False  # the planar kernels
            self.spatial_kernels = compiled is not False and _SPATIAL_KERNELS
            self.mesh = mesh_of(tentacle)
            self.g_norm = float(np.linalg.norm(environment.g))
        else:
            self.compiled = compiled is not False and not dipole_interaction
            self.family = PlanarFamily(
                tentacle,
                environment,
                mu,
                opts.newton,
                dipole=dipole_interaction,
                compiled=self.compiled,
            )
            self.mesh = mesh_of(tentacle)
            self.g_norm = float(np.linalg.norm(environment.g))
            self.mu_norm = np.sqrt(mu[:, 0] ** 2 + mu[:, 1] ** 2)
        self.cap = opts.max_continuation_steps * tentacle.n_segments
        self.steps = 0
        self.newton = 0

    @property
    def exhausted(self) -> bool:
        return self.steps >= self.cap

    def chain(self, length: float) -> Any:
        return self.family.chain(length)

    def solve(self, chain: Any, state: Any, B: FloatArray) -> Any:
        eq = self.family.solve(chain, state, B)
        self.steps += 1
        self.newton += eq.iterations
        return eq

    def escape_saddle(self, chain: Any, eq: Any, B: FloatArray) -> Any:
        """From an equilibrium that is not a minimum, descend along the softest mode."""
        fam = self.family
        v = fam.softest(eq)
        here = fam.state(eq)
        # deterministic: both ways, keep a minimum (positive definite) of lower energy
        trials = [self.solve(chain, fam.advance(here, v, sign * 0.05), B) for sign in (1.0, -1.0)]
        return max(trials, key=lambda tr: (tr.positive_definite, -tr.energy))

    def push(
        self, state: Any, length_from: float, length_to: float, B: FloatArray
    ) -> tuple[Any, Any, bool]:
        """Grow the outside length from length_from to length_to [m] under the field B.

        The same rule at every resolution: the first piece is max(one link, the segment /
        push_per_segment), so with one link per segment it is the paper's push (the whole
        segment straight, then relax), kept when the links already outside stay within
        push_tol of where they were; otherwise the piece is halved (a partly emerged link)
        until the branch is tracked or the finest piece shows a jump (a snap-through).
        """
        if self.compiled:
            return self._push_compiled(state, length_from, length_to, B)
        if self.spatial_kernels:
            return self._push_spatial(state, length_from, length_to, B)
        opts, fam = self.opts, self.family
        span = length_to - length_from
        min_piece = span / 2**opts.max_push_refinement
        ell, piece = length_from, span / max(1, opts.push_per_segment)
        piece = max(piece, self.t.link_length)  # at least a whole link per piece
        th = state
        snapped = False
        eq: Any = None
        chain: Any = None
        while ell < length_to and not self.exhausted:
            piece = min(piece, length_to - ell)
            # land exactly on length_to (no sliver of a link left for the next push)
            target = length_to if length_to - (ell + piece) < 1e-3 * min_piece else ell + piece
            chain = self.chain(target)
            new = chain.n_links - fam.size(th)
            trial = self.solve(chain, fam.emerge(th, new), B)
            # the emerging links leave the introducer straight and swing to their place: the
            # branch test is on the links that were already out (carried distally)
            moved = fam.carried_distance(fam.state(trial), th, new)
            if (
                trial.converged
                and trial.positive_definite
                and not trial.escaped_saddle
                and moved <= opts.push_tol
            ):
                eq, th, ell = trial, fam.state(trial), target
                piece *= 2.0
                continue
            if piece > min_piece * 1.0001:
                piece *= 0.5
                continue
            # the tracked branch ended inside the finest piece: the chain jumps
            snapped = True
            if not trial.positive_definite:
                trial = self.escape_saddle(chain, trial, B)
            eq, th, ell = trial, fam.state(trial), target
            piece = span
        if eq is None or chain is None or ell < length_to:
            # budget spent: relax once at the full length, and say it did not converge
            chain = self.chain(length_to)
            eq = self.solve(chain, fam.emerge(th, chain.n_links - fam.size(th)), B)
            eq.converged = False
        return chain, eq, snapped

    def _push_compiled(
        self, theta: FloatArray, length_from: float, length_to: float, B: FloatArray
    ) -> tuple[Chain, Equilibrium, bool]:
        """The push of ``push`` in the compiled kernel (chain models without dipole terms)."""
        opts, t, mesh = self.opts, self.t, self.mesh
        chain = self.chain(length_to)
        th, hd, res = _kernels.push(
            np.ascontiguousarray(theta, dtype=np.float64),
            float(length_from),
            float(length_to),
            float(B[0]),
            float(B[1]),
            self.mu,
            mesh.node,
            mesh.length,
            mesh.young,
            mesh.density,
            mesh.fraction,
            mesh.segment,
            t.area,
            t.second_moment,
            t.stiffness_rule is StiffnessRule.CONSISTENT,
            chain._g_along,
            chain._g_across,
            self.g_norm,
            chain.k_ref,
            opts.newton.gradient_tol,
            opts.newton.max_newton,
            opts.newton.max_step,
            opts.newton.step_tol,
            opts.push_per_segment,
            opts.push_tol,
            opts.max_push_refinement,
            t.link_length,
            self.cap - self.steps,
        )
        return chain, self._settle(chain, th, hd, res), bool(res[4] > 0.5)

    def _settle(
        self, chain: Chain, theta: FloatArray, hd: FloatArray, res: FloatArray
    ) -> Equilibrium:
        """The Equilibrium a compiled push or ramp ended on (its summary ``res``: energy,
        gradient norm, converged, positive definite, snapped, solves, Newton iterations),
        its solves and iterations counted against this insertion's budget."""
        self.steps += int(res[5])
        self.newton += int(res[6])
        return Equilibrium(
            theta=theta,
            gradient_norm=float(res[1]),
            converged=bool(res[2] > 0.5),
            positive_definite=bool(res[3] > 0.5),
            iterations=int(res[6]),
            energy=float(res[0]),
            hessian=Tridiagonal(hd, chain._bend_off),
        )

    def _push_spatial(
        self, R: FloatArray, length_from: float, length_to: float, B: FloatArray
    ) -> tuple[SpatialChain, SpatialEquilibrium, bool]:
        """The push of ``push`` on the 3-D chain in the compiled kernel."""
        opts, t, mesh = self.opts, self.t, self.mesh
        env = self.env
        R, D, off, res = _spatial_kernels.push(
            np.ascontiguousarray(R, dtype=np.float64),
            float(length_from),
            float(length_to),
            np.ascontiguousarray(B, dtype=np.float64),
            self.mu,
            mesh.node,
            mesh.length,
            mesh.young,
            mesh.density,
            mesh.fraction,
            mesh.segment,
            t.area,
            t.second_moment,
            t.stiffness_rule is StiffnessRule.CONSISTENT,
            float(getattr(t, "poisson_ratio", 0.5)),
            env.e_ins,
            env.g,
            self.g_norm,
            t.reference_stiffness,
            opts.newton.gradient_tol,
            opts.newton.max_newton,
            opts.newton.max_step,
            opts.push_per_segment,
            opts.push_tol,
            opts.max_push_refinement,
            t.link_length,
            self.cap - self.steps,
        )
        chain = self.chain(length_to)
        return chain, self._settle_spatial(R, D, off, res), bool(res[4] > 0.5)

    def _settle_spatial(
        self, R: FloatArray, D: FloatArray, off: FloatArray, res: FloatArray
    ) -> SpatialEquilibrium:
        """The SpatialEquilibrium a compiled 3-D push or ramp ended on (``res`` as in
        _settle), its solves and iterations counted against the budget."""
        self.steps += int(res[5])
        self.newton += int(res[6])
        phi = np.empty((len(R), 3))
        _spatial_kernels.joint_rotations(R, phi)
        return SpatialEquilibrium(
            R=R,
            phi=phi,
            torque_norm=float(res[1]),
            converged=bool(res[2] > 0.5),
            positive_definite=bool(res[3] > 0.5),
            iterations=int(res[6]),
            energy=float(res[0]),
            hessian=BlockTridiagonal(D, off),
        )

    def _ramp_spatial(
        self, chain: SpatialChain, eq: SpatialEquilibrium, B_from: FloatArray, B_to: FloatArray
    ) -> tuple[SpatialEquilibrium, bool]:
        """The ramp of ``ramp`` on the 3-D chain in the compiled kernel."""
        opts = self.opts
        b, we, fixed, mag, scale = self.family.kernel_inputs(chain)  # type: ignore[attr-defined]
        R, D, off, res = _spatial_kernels.ramp(
            np.ascontiguousarray(eq.R, dtype=np.float64),
            np.ascontiguousarray(eq.hessian.diag),
            np.ascontiguousarray(eq.hessian.off),
            bool(eq.positive_definite),
            chain.K,
            b,
            we,
            chain.g,
            np.ascontiguousarray(B_from, dtype=np.float64),
            np.ascontiguousarray(B_to, dtype=np.float64),
            fixed,
            mag,
            scale,
            opts.newton.gradient_tol,
            opts.newton.max_newton,
            opts.newton.max_step,
            opts.max_predicted_step,
            opts.corrector_tol,
            opts.min_ramp_step,
            self.cap - self.steps,
        )
        return self._settle_spatial(R, D, off, res), bool(res[4] > 0.5)

    def ramp(
        self,
        chain: Any,
        eq: Any,
        B_from: FloatArray,
        B_to: FloatArray,
    ) -> tuple[Any, bool]:
        """Track the equilibrium while B moves linearly from B_from to B_to.

        Predictor: the tangent d state/ds = -H^-1 d(gradient)/ds (link-local coordinates),
        capped at max_predicted_step; corrector: energy descent from the prediction.
        Returns (equilibrium at B_to, snapped). Once the budget is spent the chain is relaxed
        once at B_to and reported not converged.
        """
        opts, fam = self.opts, self.family
        dB = np.asarray(B_to, dtype=np.float64) - np.asarray(B_from, dtype=np.float64)
        if not np.any(dB):
            return eq, False
        if self.compiled:
            return self._ramp_compiled(chain, eq, B_from, B_to)
        if self.spatial_kernels:
            return self._ramp_spatial(chain, eq, B_from, B_to)
        rate = fam.ramp_rate(chain, dB)
        s, ds = 0.0, 1.0
        snapped = False
        while s < 1.0 and not self.exhausted:
            ds = min(ds, 1.0 - s)
            here = fam.state(eq)
            tangent = fam.tangent(eq, rate)
            if tangent is not None:
                tn = fam.magnitude(tangent)
                if tn * ds > opts.max_predicted_step:
                    ds = min(max(opts.max_predicted_step / tn, opts.min_ramp_step), 1.0 - s)
                pred = fam.advance(here, tangent, ds)
            else:
                pred = here
            B_new = B_from + (s + ds) * dB
            trial = self.solve(chain, pred, B_new)
            if (
                trial.converged
                and trial.positive_definite
                and not trial.escaped_saddle
                and fam.distance(fam.state(trial), pred) <= opts.corrector_tol
            ):
                eq, s = trial, s + ds
                ds = min(2.0 * ds, 1.0)
                continue
            if ds > opts.min_ramp_step * 1.0001:
                ds *= 0.5
                continue
            # the tracked branch ended inside the smallest ramp step: the chain jumps
            snapped = True
            eq = self.solve(chain, here, B_new)
            if not eq.positive_definite:
                eq = self.escape_saddle(chain, eq, B_new)
            s += ds
            ds = 1.0
        if s < 1.0:  # budget spent mid-ramp: relax at the final field, not converged
            eq = self.solve(chain, fam.state(eq), np.asarray(B_to, dtype=np.float64))
            eq.converged = False
        return eq, snapped

    def _ramp_compiled(
        self, chain: Chain, eq: Equilibrium, B_from: FloatArray, B_to: FloatArray
    ) -> tuple[Equilibrium, bool]:
        """The ramp of ``ramp`` in the compiled kernel (chain models without dipole terms)."""
        opts = self.opts
        mu = self.mu
        mu_norm = self.mu_norm
        theta, hd, res = _kernels.ramp(
            eq.theta,
            eq.hessian.diag,
            bool(eq.positive_definite),
            chain.stiffness,
            chain._bend_diag,
            chain._bend_off,
            chain.body_moments(mu),
            chain.lever,
            chain._g_along,
            chain._g_across,
            np.asarray(B_from, dtype=np.float64),
            np.asarray(B_to, dtype=np.float64),
            chain.k_ref + chain._grav_scale,
            float(chain.fraction @ mu_norm[chain.segment]),
            opts.newton.gradient_tol,
            opts.newton.max_newton,
            opts.newton.max_step,
            opts.newton.step_tol,
            opts.max_predicted_step,
            opts.corrector_tol,
            opts.min_ramp_step,
            self.cap - self.steps,
        )
        return self._settle(chain, theta, hd, res), bool(res[4] > 0.5)


def ramp_field(
    chain: Chain | SpatialChain,
    eq: Equilibrium | SpatialEquilibrium,
    mu: FloatArray,
    B_from: FloatArray,
    B_to: FloatArray,
    opts: ForwardOptions = DEFAULT_OPTIONS,
    *,
    compiled: bool | None = None,
) -> tuple[Any, bool]:
    """Track ``eq`` while the field moves linearly from B_from to B_to [T] (the insertion's
    ramp, on its own): returns (equilibrium at B_to, snapped). ``compiled=False`` runs the
    NumPy reference of the compiled kernel. A SpatialChain takes (3,) fields."""
    dipole = bool(getattr(chain, "dipole_interaction", False))
    run = _Run(chain.tentacle, chain.environment, np.asarray(mu, dtype=np.float64), opts,
               dipole, compiled)
    return run.ramp(chain, eq, np.asarray(B_from, float), np.asarray(B_to, float))


def make_shape(
    step: int,
    chain: Chain | SpatialChain,
    eq: Equilibrium | SpatialEquilibrium,
    mu: FloatArray,
    B: FloatArray,
    *,
    snapped: bool,
    obstacles: tuple[ObstacleLike, ...],
    min_clearance: float,
    stability_tol: float,
) -> tuple[Shape, float, float]:
    """The Shape of an equilibrium (with stability, clearance and residual), its margin and
    the smallest joint-space Hessian eigenvalue. A SpatialChain's shape carries points
    (N+1, 3), joint_angles = phi (N, 3) and frames (N, 4)."""
    if isinstance(chain, SpatialChain):
        return _spatial_shape(
            step, chain, eq, mu, B, snapped=snapped, obstacles=obstacles,
            min_clearance=min_clearance, stability_tol=stability_tol,
        )
    margin, lam = chain.stability(eq.hessian)
    if chain.dipole_interaction:
        _, points = chain.kinematics(eq.theta)
        residual = float(np.linalg.norm(chain.torques(eq.theta, mu, B)))
    else:  # the same kinematics and torques in one compiled pass (most of a step's cost)
        e = chain.e_ins
        points, residual = _kernels.shape_summary(
            eq.theta, chain.stiffness, chain.body_moments(mu), chain.lever, chain._g_along,
            chain._g_across, float(B[0]), float(B[1]), chain.h, float(e[0]), float(e[1]),
        )
    min_c, contacts = clearance(points, chain.tentacle.radius, obstacles, min_clearance)
    q = eq.theta.copy()
    q[1:] -= eq.theta[:-1]
    shape = Shape(
        step=step,
        joint_angles=q,
        points=points,
        stable=bool(margin > stability_tol),
        min_hessian_eigenvalue=lam,
        snap_through=snapped,
        min_clearance=min_c,
        contacts=contacts,
        residual_norm=residual,
        stability_margin=margin,
        converged=bool(eq.converged),
    )
    return shape, margin, lam


def _spatial_shape(
    step: int,
    chain: SpatialChain,
    eq: SpatialEquilibrium,
    mu: FloatArray,
    B: FloatArray,
    *,
    snapped: bool,
    obstacles: tuple[ObstacleLike, ...],
    min_clearance: float,
    stability_tol: float,
) -> tuple[Shape, float, float]:
    margin, lam = chain.stability(eq.R, eq.hessian)
    _, points = chain.kinematics(eq.R)
    _, g, _ = chain.evaluate(eq.R, mu, B)
    residual = float(np.linalg.norm(chain.joint_torques(eq.R, g)))
    min_c, contacts = clearance(points, chain.tentacle.radius, obstacles, min_clearance)
    shape = Shape(
        step=step,
        joint_angles=eq.phi,
        points=points,
        frames=quaternions(eq.R),
        stable=bool(margin > stability_tol),
        min_hessian_eigenvalue=lam,
        snap_through=snapped,
        min_clearance=min_c,
        contacts=contacts,
        residual_norm=residual,
        stability_margin=margin,
        converged=bool(eq.converged),
    )
    return shape, margin, lam


def insert(
    tentacle: Tentacle,
    environment: Environment | SpatialEnvironment,
    magnetization: FloatArray,
    fields: FloatArray,
    obstacles: tuple[ObstacleLike, ...] | list[ObstacleLike] = (),
    opts: ForwardOptions = DEFAULT_OPTIONS,
    *,
    min_clearance: float = 0.0,
    dipole_interaction: bool = False,
    compiled: bool | None = None,
    deadline: float | None = None,
    source: object | None = None,
) -> Insertion:
    """The follow-the-leader insertion with everything the design solver needs.

    Planar (``environment`` a model.Environment): magnetization (n, 2) [A m^2], body frame,
    row 0 = segment 1 (tip); fields (n, 2) [T], row k-1 applied at step k (world frame).
    3-D (a spatial.SpatialEnvironment): magnetization (n, 3), fields (n, 3); the same rules
    (DESIGN.md §8), shapes with points (N+1, 3), joint_angles = phi (N, 3) and frames (N, 4),
    states holding SpatialChain and SpatialEquilibrium. A link closer than ``min_clearance``
    [m] to an obstacle is a contact. ``compiled=False`` runs the NumPy reference of the
    compiled kernels (push-out, ramp and Newton; see _Run). ``source``: None or a
    sources.Uniform (the rows of ``fields`` are the field itself), or another sources.Source
    (Coils, PermanentMagnets): then the rows of ``fields`` are its commands per step, the
    field is sampled at every magnetic link (torques, gradient forces, the field's curvature
    in the Hessian; solvers/fieldload.py), the commands ramp as DESIGN.md §9 says and every
    shape carries ``field_at_links``. Raises ProblemError on wrong shapes or
    non-finite values; with ``deadline`` (a ``time.perf_counter()`` value) raises OutOfTime
    when a step would start after it (a rod check must end within its design's time limit).
    """
    commands = None
    if source is not None:
        # the field-source hook, imported only with a source (it loads magpylib)
        from . import fieldload

        if fieldload.is_nonuniform(source):
            commands, fields = fields, np.zeros((tentacle.n_segments, _dim_of(environment)))
    if isinstance(environment, SpatialEnvironment):
        if dipole_interaction:
            raise ProblemError(
                "dipole_interaction is not modelled in 3-D", ("dipole_interaction",)
            )
        mu, Bs = check_spatial_inputs(tentacle, magnetization, fields)
    elif isinstance(environment, Environment):
        mu, Bs = check_design_inputs(tentacle, magnetization, fields)
    else:
        raise ProblemError(
            "environment must be a solvers.model.Environment or a "
            "solvers.spatial.SpatialEnvironment",
            ("environment",),
        )
    dim = mu.shape[1]
    obstacles = as_obstacles(obstacles)
    run = _Run(tentacle, environment, mu, opts, dipole_interaction, compiled)
    if commands is not None:
        # the continuation ramps the command path parameter t = 0..n (fieldload.CommandPath)
        run.family = fieldload.source_family(
            tentacle, environment, mu, opts.newton, source, commands,  # type: ignore[arg-type]
            dipole=dipole_interaction,
        )
        run.compiled = run.spatial_kernels = False  # the kernels know only uniform fields
        Bs, dim = np.arange(1.0, tentacle.n_segments + 1.0)[:, None], 1
    dl = tentacle.segment_length
    shapes: list[Shape] = []
    states: list[StepState] = []
    state = run.family.empty()
    B_prev = np.zeros(dim)
    for step in range(1, tentacle.n_segments + 1):
        if deadline is not None and time.perf_counter() > deadline:
            raise OutOfTime(f"the insertion reached its deadline before step {step}")
        chain, eq, pushed_snap = run.push(state, (step - 1) * dl, step * dl, B_prev)
        if deadline is not None and time.perf_counter() > deadline:
            raise OutOfTime(f"the insertion reached its deadline at step {step}")
        eq, ramp_snap = run.ramp(chain, eq, B_prev, Bs[step - 1])
        snapped = pushed_snap or ramp_snap
        if commands is not None:
            shape, margin, lam, tip_field = fieldload.sourced_shape(
                step, run.family, chain, eq, snapped=snapped,  # type: ignore[arg-type]
                obstacles=obstacles, min_clearance=min_clearance,
                stability_tol=opts.stability_tol,
            )
            shapes.append(shape)
            states.append(StepState(chain, eq, tip_field, snapped, margin, lam))
            state, B_prev = run.family.state(eq), Bs[step - 1]
            continue
        shape, margin, lam = make_shape(
            step,
            chain,
            eq,
            mu,
            Bs[step - 1],
            snapped=snapped,
            obstacles=obstacles,
            min_clearance=min_clearance,
            stability_tol=opts.stability_tol,
        )
        shapes.append(shape)
        states.append(StepState(chain, eq, Bs[step - 1].copy(), snapped, margin, lam))
        state, B_prev = run.family.state(eq), Bs[step - 1]
    return Insertion(
        shapes=tuple(shapes),
        states=tuple(states),
        newton_iterations=run.newton,
        continuation_steps=run.steps,
    )


def _dim_of(environment: object) -> int:
    return 3 if isinstance(environment, SpatialEnvironment) else 2


def simulate(
    tentacle: Tentacle,
    environment: Environment | SpatialEnvironment,
    magnetization: FloatArray,
    fields: FloatArray,
    obstacles: tuple[ObstacleLike, ...] | list[ObstacleLike] = (),
    opts: ForwardOptions = DEFAULT_OPTIONS,
    *,
    min_clearance: float = 0.0,
    dipole_interaction: bool = False,
    source: object | None = None,
) -> tuple[Shape, ...]:
    """Predicted equilibrium shapes along the insertion, one per step k = 1..n (see insert).

    Each Shape: joint_angles (N,) [rad] position-indexed (N = k * links_per_segment; in 3-D
    the joint rotation vectors phi (N, 3) [rad]); points (N+1, dim) [m] from the insertion
    point to the tip; frames (N, 4) unit quaternions (w, x, y, z) body to world in 3-D, None
    in the plane; stable (the margin exceeds ``opts.stability_tol``),
    min_hessian_eigenvalue [N m/rad], stability_margin [-]; snap_through; min_clearance [m]
    and contacts; residual_norm [N m] ||dU/dq||_2 (3-D: the joint torques);
    converged (the step's equilibrium met the solver's tolerance).
    """
    return insert(
        tentacle,
        environment,
        magnetization,
        fields,
        obstacles,
        opts,
        min_clearance=min_clearance,
        dipole_interaction=dipole_interaction,
        source=source,
    ).shapes


def equilibrium_sensitivity(
    chain: Chain | SpatialChain,
    eq: Equilibrium | SpatialEquilibrium,
    mu: FloatArray,
    B: FloatArray,
) -> tuple[FloatArray, FloatArray] | None:
    """Implicit derivatives of a stable equilibrium (mu, B) -> its orientations.

    From dU/dtheta (theta*, mu, B) = 0: dtheta*/dx = -H^-1 d(dU/dtheta)/dx. Returns
    (dtheta_dmu (N, n, 2) [rad per A m^2], dtheta_dB (N, 2) [rad/T]), or None where the
    Hessian is not positive definite (no implicit derivative there). For a SpatialChain the
    derivatives are in the link-local coordinates (R_j -> R_j exp([delta_j]x)):
    (ddelta_dmu (N, 3, n, 3) [rad per A m^2], ddelta_dB (N, 3, 3) [rad/T]).
    """
    if isinstance(chain, SpatialChain):
        if not eq.positive_definite:
            return None
        mu_a, B_a = chain.check(mu, B)
        try:
            dmu, dB = chain.equilibrium_jacobians(eq.R, eq.hessian, mu_a, B_a)
        except ProblemError:
            return None
        if not (np.all(np.isfinite(dmu)) and np.all(np.isfinite(dB))):
            return None
        return dmu, dB
    dG_db, dG_dB, _, _ = chain.load_jacobians(eq.theta, mu, B)
    return planar_sensitivity(chain, eq, dG_db, dG_dB)


def planar_sensitivity(
    chain: Chain, eq: Equilibrium, dG_db: FloatArray, dG_dB: FloatArray
) -> tuple[FloatArray, FloatArray] | None:
    """`equilibrium_sensitivity` of a planar chain from its load Jacobians ``dG_db`` (N, 2)
    and ``dG_dB`` (N, 2) (`Chain.load_jacobians`; a caller that already has them for other
    derivatives passes them instead of recomputing): (dtheta_dmu (N, n, 2), dtheta_dB
    (N, 2)), or None where the Hessian solve fails."""
    n = chain.tentacle.n_segments
    N = chain.n_links
    # d(dU/dtheta_j)/d mu_s = f_j dG_db_j on the segment of link j: only the segments
    # outside have columns
    rhs = np.zeros((N, 2 * n + 2))
    cols = 2 * chain.segment
    f = chain.fraction
    rows = np.arange(N)
    rhs[rows, cols] = f * dG_db[:, 0]
    rhs[rows, cols + 1] = f * dG_db[:, 1]
    rhs[:, 2 * n :] = dG_dB
    sol = eq.hessian.solve(-rhs)
    if sol is None or not np.all(np.isfinite(sol)):
        return None
    return sol[:, : 2 * n].reshape(N, n, 2), sol[:, 2 * n :]


# which of compile_kernels' groups this process has compiled or loaded: (spatial, fields)
_PREPARED: set[tuple[bool, bool]] = set()


def prepare_kernels(*, spatial: bool, fields: bool) -> None:
    """compile_kernels once per process for what a design needs: a no-op when the same or a
    wider group was prepared before. solvers.design.design calls it before its clock starts,
    so that a library user's first design on a fresh install (tens of seconds of compilation,
    about a minute more for the field loads) does not spend its time limit on numba and come
    back cut short (measured by the CLI: a coil design started from a 0.310 mm uniform
    design where a warm one starts from 0.070)."""
    if any((s or not spatial) and (f or not fields) for s, f in _PREPARED):
        return
    compile_kernels(spatial=spatial, fields=fields)


def compile_kernels(*, spatial: bool = True, fields: bool = True) -> None:
    """Compile the equilibrium kernels (numba: the planar Newton, push-out and field ramp,
    and with ``spatial`` the 3-D Newton, Hessian solve and stability pencils) with tiny
    insertions, so that a worker's first request does not pay for it (several seconds on a
    fresh install, over a minute for the 3-D kernels on a loaded machine; later processes
    load the compiled code from numba's on-disk cache). The service's fork server compiles
    the planar kernels only: it blocks the service's start, and the workers compile the 3-D
    ones while they warm up. ``fields``: also the coil and magnet field loads'
    (fieldload.compile_kernels; about a minute of CPU on a cold cache), which a design in a
    uniform field never calls."""
    tentacle = Tentacle(n_segments=1)
    environment = Environment()
    mu = np.array([[0.0, -tentacle.moment_magnitude]])
    simulate(tentacle, environment, mu, np.array([[1e-3, 0.0]]))
    # the walls' segment-pair distances (solvers/_path_kernels.py), as a wall asks them
    from .path import segment_distances

    segment_distances(np.zeros((1, 2)), np.ones((1, 2)), np.zeros((2, 2)), np.ones((2, 2)))
    # the planar reached-shape iteration's linearisation and trial tracking
    # (solvers/_linearize_kernels.py), through the residual that calls them
    _compile_planar_iteration()
    if spatial:
        simulate(
            tentacle,
            SpatialEnvironment(),
            np.array([[0.0, -tentacle.moment_magnitude, 0.0]]),
            np.array([[1e-3, 0.0, 5e-4]]),
        )
    if fields:
        from . import fieldload  # (lazy, as in insert) the coil and magnet field loads

        fieldload.compile_kernels(spatial=spatial)
    _PREPARED.add((spatial, fields))


def _compile_planar_iteration() -> None:
    """One linearisation and one tracked trial of a two-segment reached-shape model, and
    one tangential projection: the argument types of the design path, so its kernels
    (solvers/_linearize_kernels.py) are compiled (or loaded) here."""
    from .fullspace import FullSpaceResidual  # (lazy: both import this module)
    from .path import desired_from_angles
    from .residuals import Context

    tentacle = Tentacle(n_segments=2)
    environment = Environment()
    desired, tentacle = desired_from_angles(np.radians([3.0, -2.0]), tentacle, environment)
    ctx = Context(tentacle=tentacle, environment=environment, desired=desired, obstacles=(),
                  max_field=0.02, stability_rank=2)
    residual = FullSpaceResidual(ctx)
    x = np.array([0.0, -1.0, 0.0, -1.0, 0.1, 0.0, 0.1, 0.0])
    ev = residual.linearize(residual.evaluate(x))
    residual.evaluate(x + 1e-4, near=ev)
    from . import _linearize_kernels  # subproblem.tangential's kernel, without cvxpy

    _linearize_kernels.tangential(np.ones((2, 8)), np.ones((2, 2)), np.ones(2),
                                  np.empty((2, 8)))
    # the subproblem parameter map's gathered rows (subproblem.ParameterMap.apply)
    one, idx = np.ones(1), np.zeros(1, dtype=np.int64)
    _linearize_kernels.csr_rows(np.array([0, 1]), idx, one, one, idx, 1.0, np.empty(1))
    # the SCP's projection (scp.project) and the parameter vector (Subproblem.parameters)
    _linearize_kernels.project_planar(np.ones(4), 1, one, True, 1.0)
    v, m = np.zeros(2), np.zeros((1, 2))
    gather = np.zeros(1, dtype=np.int64)
    gather.flags.writeable = False  # as the subproblem keeps its gathers
    _linearize_kernels.planar_parameters(np.zeros(64), np.zeros(10, dtype=np.int64), 1.0, v,
                                         np.zeros((1, 3)), np.zeros((2, 2)), v,
                                         np.zeros((2, 2)), m, m, one, one, one, gather, idx)


__all__ = [
    "DEFAULT_OPTIONS",
    "ForwardOptions",
    "Insertion",
    "StepState",
    "chain_at",
    "compile_kernels",
    "equilibrium_sensitivity",
    "insert",
    "make_shape",
    "planar_sensitivity",
    "prepare_kernels",
    "ramp_field",
    "simulate",
    "spatial_chain_at",
]
