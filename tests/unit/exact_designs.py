"""Exact designs found independently of the engine, for tests that need a path with one.

Desired joint angles are drawn; scipy's trust-region least squares then solves the paper's
torque equations (``paper_residual``) at the desired shapes for the magnetisation angles
(the first one fixed: the rotation gauge) and the fields. Only the residual and the field
bound are checked here; each test applies its own stability filter to what it draws.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
from scipy.optimize import least_squares

from solvers import DesiredPath, Environment, Tentacle, desired_from_angles, paper_residual


def exact_torque_designs(
    seed: int, t0: Tentacle, env: Environment, *, n_angles: int, spread: float,
    max_field: float, tries: int,
) -> Iterator[tuple[Tentacle, DesiredPath, np.ndarray, np.ndarray]]:
    """(tentacle, desired path, mu (n, 2) [A m^2], B (n, 2) [T]) with a zero torque residual
    (to 1e-11 of the reference stiffness) and ``|B_k| <= max_field`` [T], for desired angles
    drawn uniformly in +-``spread`` [rad] (``n_angles`` of them), over ``tries`` draws of
    one random stream (the same draws, seed for seed, whatever the caller keeps)."""
    rng = np.random.default_rng(seed)
    n = t0.n_segments
    C = t0.moment_magnitude
    for _ in range(tries):
        q = rng.uniform(-spread, spread, n_angles)
        desired, t = desired_from_angles(q, t0, env)

        def unpack(z):
            a = np.concatenate([[0.0], z[: n - 1]])
            return C * np.stack([np.sin(a), -np.cos(a)], 1), z[n - 1 :].reshape(n, 2) * 0.01

        def res(z, d=desired, t=t):
            mu, B = unpack(z)
            return paper_residual(t, env, d, mu, B) / t.reference_stiffness

        z0 = np.concatenate([rng.uniform(-np.pi, np.pi, n - 1), rng.normal(size=2 * n) * 0.8])
        # a start that converges does so in under 200 evaluations (seeds 0-2: at most 165);
        # one that does not used to spend scipy's default 1100 to end where it would have
        # ended at 300, rejected on its residual (0.1-0.2) either way
        sol = least_squares(res, z0, method="trf", xtol=1e-15, ftol=1e-15, gtol=1e-15,
                            max_nfev=300)
        mu, B = unpack(sol.x)
        if np.linalg.norm(res(sol.x)) > 1e-11 or np.linalg.norm(B, axis=1).max() > max_field:
            continue
        yield t, desired, mu, B
