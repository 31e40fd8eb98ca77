"""Cost of one energy + gradient + Hessian evaluation and of one equilibrium, 3-D vs planar.

    python benchmarks/spatial_eval.py [--n 8] [--L 2] [--repeats 300] [--rounds 5]

At insertion step n of an n-segment tentacle (n L links), random configurations and designs:
the planar chain's evaluate (NumPy) and its compiled energy/gradient/Hessian kernels, the
3-D chain's NumPy reference and its compiled kernel, and one equilibrium from straight by
each engine (planar: chain.minimize, compiled Newton; 3-D: spatial.equilibrium, compiled
Newton, and its NumPy reference). Medians over rounds of process CPU time per call [us],
measured in one process and interleaved, so the ratios are the meaningful numbers on a
shared machine.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from solvers import Environment, StiffnessRule, Tentacle, _kernels
from solvers.chain import Chain, minimize
from solvers.spatial import SpatialChain, SpatialEnvironment, equilibrium


def per_call(fn, repeats: int) -> float:
    t0 = time.process_time()
    for _ in range(repeats):
        fn()
    return (time.process_time() - t0) / repeats * 1e6


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=8)
    ap.add_argument("--L", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=300)
    ap.add_argument("--rounds", type=int, default=5)
    a = ap.parse_args()
    t = Tentacle(n_segments=a.n, links_per_segment=a.L, stiffness_rule=StiffnessRule.CONSISTENT)
    env2 = Environment()
    pc = Chain.at_step(t, env2, a.n)
    sc = SpatialChain.at_step(t, SpatialEnvironment.from_planar(env2), a.n)
    N = pc.n_links
    rng = np.random.default_rng(0)
    ang = rng.uniform(-np.pi, np.pi, a.n)
    mu2 = t.moment_magnitude * np.stack([np.cos(ang), np.sin(ang)], 1)
    B2 = np.array([0.002, -0.001])
    mu3 = rng.normal(size=(a.n, 3))
    mu3 *= t.moment_magnitude / np.linalg.norm(mu3, axis=1, keepdims=True)
    B3 = np.array([0.002, -0.001, 0.0015])
    theta = rng.normal(size=N) * 0.3
    R = sc.orientations(rng.normal(size=(N, 3)) * 0.3)
    alpha, beta = pc.loads(mu2, B2)
    g = np.empty(N)
    hd = np.empty(N)

    def planar_kernel() -> None:
        _kernels.energy_gradient(theta, pc.stiffness, alpha, beta, g)
        _kernels.hessian_diagonal(theta, alpha, beta, pc._bend_diag, hd)

    cases = {
        "planar evaluate (NumPy)": lambda: pc.evaluate(theta, alpha, beta),
        "planar E+g+H kernels": planar_kernel,
        "3-D evaluate (NumPy)": lambda: sc.evaluate(R, mu3, B3, compiled=False),
        "3-D evaluate (compiled)": lambda: sc.evaluate(R, mu3, B3),
        "planar equilibrium": lambda: minimize(pc, np.zeros(N), mu2, B2),
        "3-D equilibrium": lambda: equilibrium(sc, np.zeros((N, 3)), mu3, B3),
        "3-D equilibrium (NumPy)": lambda: equilibrium(
            sc, np.zeros((N, 3)), mu3, B3, compiled=False
        ),
    }
    reps = {k: (a.repeats if "equilibrium" not in k else max(a.repeats // 30, 3)) for k in cases}
    for fn in cases.values():  # compile and warm
        fn()
    times: dict[str, list[float]] = {k: [] for k in cases}
    for _ in range(a.rounds):
        for k, fn in cases.items():
            times[k].append(per_call(fn, reps[k]))
    med = {k: statistics.median(v) for k, v in times.items()}
    eq = equilibrium(sc, np.zeros((N, 3)), mu3, B3)
    print(f"n = {a.n}, L = {a.L}: {N} links ({3 * N} rotation unknowns in 3-D)")
    print(f"{'case':28s} {'us/call':>10s} {'vs planar NumPy evaluate':>26s}")
    base = med["planar evaluate (NumPy)"]
    for k, v in med.items():
        print(f"{k:28s} {v:10.1f} {v / base:26.2f}")
    print(f"3-D equilibrium: {eq.iterations} Newton iterations, converged {eq.converged}")
    print(
        "ratios: 3-D NumPy / compiled evaluate "
        f"{med['3-D evaluate (NumPy)'] / med['3-D evaluate (compiled)']:.1f}x; "
        f"3-D / planar equilibrium {med['3-D equilibrium'] / med['planar equilibrium']:.1f}x"
    )


if __name__ == "__main__":
    main()
