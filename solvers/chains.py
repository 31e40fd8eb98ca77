"""One chain interface for the continuation: the planar chain (chain.py) and the 3-D chain
(spatial.py) as the forward insertion (forward.py) sees them.

The insertion's rules (DESIGN.md §2 and §8: push-out by pieces, the field ramp by
predictor-corrector continuation, snap-through at a fold or a bifurcation, the budget) are
written once, in forward.py, against the few operations a chain family supplies here:

* a *state*: the link orientations (planar: the absolute angles theta (N,) [rad]; 3-D: the
  rotations R (N, 3, 3), body to world);
* ``emerge``: the state after ``new`` links left the introducer, straight along e_ins
  (theta = 0, R = I) at the insertion point, the links already outside carried one position
  distally with their absolute orientation;
* ``solve``: Newton to the energy minimum reached by descent (planar: chain.minimize; 3-D:
  spatial.equilibrium, compiled);
* ``distance``: the largest link rotation [rad] between two states (planar max |dtheta|,
  3-D the largest rotation angle of R_a^T R_b), what the push and the ramp bound;
* ``ramp_rate`` / ``tangent``: the field-ramp predictor, d state/ds = -H^-1 d(gradient)/ds
  (link-local coordinates: the planar dtheta, the 3-D delta of R_j exp([delta_j]x));
  ``advance`` applies a direction (theta + t v; on SO(3) R_j exp([t v_j]x), re-built from
  the joint rotations so that R stays orthonormal);
* ``softest``: the Hessian's softest mode, scaled to a largest link rotation of 1, along
  which a saddle is left;
* ``stability``: (margin [-], lambda_min [N m/rad]) in joint coordinates.

The planar operations are the exact arithmetic of the NumPy reference the compiled planar
kernels (_kernels.push, _kernels.ramp) follow, so rewriting that reference against this
interface changed none of its results.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any, Protocol

import numpy as np

from . import _spatial_kernels
from .chain import Chain, Equilibrium, NewtonOptions, minimize
from .model import Environment, FloatArray, Tentacle, cross2
from .spatial import (
    BlockTridiagonal,
    SpatialChain,
    SpatialEnvironment,
    SpatialEquilibrium,
    equilibrium,
)

State = Any  # FloatArray: theta (N,) planar, R (N, 3, 3) in 3-D
Direction = Any  # FloatArray: (N,) planar, (N, 3) in 3-D (link-local)


class ChainFamily(Protocol):
    """What the forward insertion needs of a chain (see the module docstring)."""

    dim: int

    def chain(self, length: float) -> Any: ...

    def empty(self) -> State: ...

    def size(self, state: State) -> int: ...

    def emerge(self, state: State, new: int) -> State: ...

    def state(self, eq: Any) -> State: ...

    def solve(self, chain: Any, state: State, B: FloatArray) -> Any: ...

    def carried_distance(self, trial: State, before: State, new: int) -> float: ...

    def distance(self, a: State, b: State) -> float: ...

    def ramp_rate(self, chain: Any, dB: FloatArray) -> Any: ...

    def tangent(self, eq: Any, rate: Any) -> Direction | None: ...

    def magnitude(self, direction: Direction) -> float: ...

    def advance(self, state: State, direction: Direction, t: float) -> State: ...

    def softest(self, eq: Any) -> Direction: ...

    def stability(self, chain: Any, eq: Any) -> tuple[float, float]: ...


@lru_cache(maxsize=4096)
def chain_at(tentacle: Tentacle, environment: Environment, length: float, dipole: bool) -> Chain:
    """The planar chain with ``length`` [m] outside, built once: insertions revisit them."""
    return Chain(tentacle, environment, length, dipole_interaction=dipole)


@lru_cache(maxsize=4096)
def spatial_chain_at(
    tentacle: Tentacle, environment: SpatialEnvironment, length: float
) -> SpatialChain:
    """The 3-D chain with ``length`` [m] outside, built once."""
    return SpatialChain(tentacle, environment, length)


class PlanarFamily:
    """The planar chain: state theta (N,) [rad], absolute link angles from e_ins."""

    dim = 2

    def __init__(
        self,
        tentacle: Tentacle,
        environment: Environment,
        mu: FloatArray,
        newton: NewtonOptions,
        *,
        dipole: bool = False,
        compiled: bool = True,
    ) -> None:
        self.t, self.env, self.mu, self.newton = tentacle, environment, mu, newton
        self.dipole = dipole
        self.compiled = compiled

    def chain(self, length: float) -> Chain:
        return chain_at(self.t, self.env, length, self.dipole)

    def empty(self) -> FloatArray:
        return np.zeros(0)

    def size(self, state: FloatArray) -> int:
        return len(state)

    def emerge(self, state: FloatArray, new: int) -> FloatArray:
        return np.concatenate([np.zeros(new), state])

    def state(self, eq: Equilibrium) -> FloatArray:
        return eq.theta

    def solve(self, chain: Chain, state: FloatArray, B: FloatArray) -> Equilibrium:
        return minimize(chain, state, self.mu, B, self.newton, compiled=self.compiled)

    def carried_distance(self, trial: FloatArray, before: FloatArray, new: int) -> float:
        return float(np.max(np.abs(trial[new:] - before))) if len(before) else 0.0

    def distance(self, a: FloatArray, b: FloatArray) -> float:
        return float(np.max(np.abs(a - b)))

    def ramp_rate(self, chain: Chain, dB: FloatArray) -> tuple[FloatArray, FloatArray]:
        b = chain.body_moments(self.mu)
        return b @ dB, cross2(b, dB)  # the loads are linear in B

    def tangent(
        self, eq: Equilibrium, rate: tuple[FloatArray, FloatArray]
    ) -> FloatArray | None:
        if not eq.positive_definite:
            return None
        d_alpha, d_beta = rate
        c, sn = np.cos(eq.theta), np.sin(eq.theta)
        dg_ds = d_alpha * sn - d_beta * c  # d(dU/dtheta)/ds at fixed theta
        return eq.hessian.solve(-dg_ds)

    def magnitude(self, direction: FloatArray) -> float:
        return float(np.max(np.abs(direction)))

    def advance(self, state: FloatArray, direction: FloatArray, t: float) -> FloatArray:
        return state + t * direction

    def softest(self, eq: Equilibrium) -> FloatArray:
        _, v = eq.hessian.lowest()
        return v / float(np.max(np.abs(v)))

    def stability(self, chain: Chain, eq: Equilibrium) -> tuple[float, float]:
        return chain.stability(eq.hessian)


class SpatialFamily:
    """The 3-D chain: state R (N, 3, 3), link orientations body to world."""

    dim = 3

    def __init__(
        self,
        tentacle: Tentacle,
        environment: SpatialEnvironment,
        mu: FloatArray,
        newton: NewtonOptions,
        *,
        compiled: bool = True,
    ) -> None:
        self.t, self.env, self.mu, self.newton = tentacle, environment, mu, newton
        self.compiled = compiled
        self._per_chain: dict[SpatialChain, tuple[Any, ...]] = {}
        self._mu_norm = np.sqrt(np.sum(mu * mu, axis=1))

    def chain(self, length: float) -> SpatialChain:
        return spatial_chain_at(self.t, self.env, length)

    def empty(self) -> FloatArray:
        return np.zeros((0, 3, 3))

    def size(self, state: FloatArray) -> int:
        return len(state)

    def emerge(self, state: FloatArray, new: int) -> FloatArray:
        out = np.zeros((new + len(state), 3, 3))
        out[:new, 0, 0] = out[:new, 1, 1] = out[:new, 2, 2] = 1.0
        out[new:] = state
        return out

    def state(self, eq: SpatialEquilibrium) -> FloatArray:
        return eq.R

    def kernel_inputs(self, chain: SpatialChain) -> tuple[Any, ...]:
        """The compiled Newton's per-chain inputs, built once per chain of the run (mu is
        fixed): body moments b (N, 3) [A m^2], gravity levers times e_ins (N, 3) [kg m],
        k_ref plus the gravity scale [N m], the moments' magnitude [A m^2] (the tolerance
        scales with it times |B|) and the mean bending spring [N m/rad]."""
        data = self._per_chain.get(chain)
        if data is None:
            f = chain.fraction
            data = (
                f[:, None] * self.mu[chain.segment],  # chain.body_moments(mu)
                chain.lever[:, None] * chain.e_ins,
                chain.k_ref + chain._grav_scale,
                float(f @ self._mu_norm[chain.segment]),
                float(np.sum(chain.stiffness)) / len(f),
            )
            self._per_chain[chain] = data
        return data

    def solve(self, chain: SpatialChain, state: FloatArray, B: FloatArray) -> SpatialEquilibrium:
        phi = np.empty((len(state), 3))
        _spatial_kernels.joint_rotations(np.ascontiguousarray(state), phi)
        opts = self.newton
        if not self.compiled:
            return equilibrium(
                chain,
                phi,
                self.mu,
                B,
                gradient_tol=opts.gradient_tol,
                max_newton=opts.max_newton,
                max_step=opts.max_step,
                compiled=False,
            )
        # spatial.equilibrium's compiled call, its checks and scales hoisted out of the loop
        b, we, fixed, mag, scale = self.kernel_inputs(chain)
        B = np.ascontiguousarray(B, dtype=np.float64)
        tol = opts.gradient_tol * (fixed + mag * float(np.linalg.norm(B)))
        R, _, D, off, out = _spatial_kernels.newton(
            phi, chain.K, b, B, we, chain.g, tol, opts.max_newton, opts.max_step, scale
        )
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

    def carried_distance(self, trial: FloatArray, before: FloatArray, new: int) -> float:
        return self.distance(trial[new:], before) if len(before) else 0.0

    def distance(self, a: FloatArray, b: FloatArray) -> float:
        return float(
            _spatial_kernels.max_rotation(np.ascontiguousarray(a), np.ascontiguousarray(b))
        )

    def ramp_rate(self, chain: SpatialChain, dB: FloatArray) -> tuple[FloatArray, FloatArray]:
        return self.kernel_inputs(chain)[0], np.ascontiguousarray(dB, dtype=np.float64)

    def tangent(
        self, eq: SpatialEquilibrium, rate: tuple[FloatArray, FloatArray]
    ) -> FloatArray | None:
        if not eq.positive_definite:
            return None
        b, dB = rate
        # the magnetic part of link j's gradient is (R_j^T B) x b_j: linear in B
        return eq.hessian.solve(_spatial_kernels.ramp_rhs(np.ascontiguousarray(eq.R), dB, b))

    def magnitude(self, direction: FloatArray) -> float:
        return float(_spatial_kernels.max_norm(np.ascontiguousarray(direction)))

    def advance(self, state: FloatArray, direction: FloatArray, t: float) -> FloatArray:
        # R_j exp([t v_j]x), re-built from the joint rotations: stays on SO(3)
        return _spatial_kernels.advance(
            np.ascontiguousarray(state), np.ascontiguousarray(direction, dtype=np.float64),
            float(t),
        )

    def softest(self, eq: SpatialEquilibrium) -> FloatArray:
        _, v = eq.hessian.lowest()
        return v / float(np.max(np.linalg.norm(v, axis=1)))

    def stability(self, chain: SpatialChain, eq: SpatialEquilibrium) -> tuple[float, float]:
        return chain.stability(eq.R, eq.hessian)


__all__ = [
    "ChainFamily",
    "PlanarFamily",
    "SpatialFamily",
    "chain_at",
    "spatial_chain_at",
]
