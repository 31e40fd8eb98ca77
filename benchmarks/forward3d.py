"""Cost of one whole insertion (forward.insert), 3-D against planar, and the 3-D rod sweep.

    python benchmarks/forward3d.py [--rounds 3] [--designs 4] [--rod]

Per (n, L): random in-plane designs (fields ~2 mT) run by the planar compiled path (the
push-out and ramp kernels, today's cost), the planar NumPy reference (the chain-interface
iteration, compiled=False), and the 3-D engine on the same design embedded in z = 0; then
random out-of-plane designs by the 3-D engine (compiled push-out and ramp). Medians over
rounds of process CPU time per insertion [ms], interleaved in one process, and the ratios
to the planar compiled path (the meaningful numbers on a shared machine). Also the
corrector solves per insertion: an in-plane design that stays stable in 3-D takes exactly
the planar solves; the 3-D engine takes more where the planar branch turns unstable out of
the plane (halved pieces and ramp steps, snap-throughs).

``--rod`` adds the slow sweep: a 3-D design on the rod at 8, 16, 32, 64 links per segment,
the largest point distance to 64 and the ratios (second order: 63/15 = 4.2, 15/3 = 5).
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np

from solvers import Environment, Tentacle
from solvers.forward import compile_kernels, insert
from solvers.rod import points_at, rod_insertion
from solvers.spatial import SpatialEnvironment


def _planar_designs(n: int, count: int):
    out = []
    for seed in range(count):
        rng = np.random.default_rng(seed)
        ang = rng.uniform(-math.pi, math.pi, n)
        out.append((np.stack([np.cos(ang), np.sin(ang)], 1), rng.normal(size=(n, 2)) * 0.002))
    return out


def _spatial_designs(n: int, count: int):
    out = []
    for seed in range(count):
        rng = np.random.default_rng(100 + seed)
        mu = rng.normal(size=(n, 3))
        mu /= np.linalg.norm(mu, axis=1, keepdims=True)
        out.append((mu, rng.normal(size=(n, 3)) * 0.003))
    return out


def _time(*args, **kwargs) -> tuple[float, int]:
    t0 = time.process_time()
    ins = insert(*args, **kwargs)
    return (time.process_time() - t0) * 1e3, ins.continuation_steps


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--designs", type=int, default=4)
    ap.add_argument("--rod", action="store_true")
    a = ap.parse_args()
    compile_kernels()
    env2, env3 = Environment(), SpatialEnvironment.from_planar(Environment())
    print(
        f"{'n':>2} {'L':>2}  {'2-D kernels':>11} {'2-D NumPy':>9} {'3-D plane':>9} "
        f"{'3-D out':>8}  {'ratio NumPy':>11} {'3-D plane':>9} {'3-D out':>8}  "
        f"{'solves 2-D':>10} {'3-D':>5}   [ms per insertion, medians]"
    )
    for n in (4, 8):
        for L in (1, 4):
            t = Tentacle(n_segments=n, links_per_segment=L)
            C = t.moment_magnitude
            rows: dict[str, list[float]] = {k: [] for k in ("k", "np", "3p", "3o")}
            solves: dict[str, list[int]] = {"k": [], "3p": []}
            for _ in range(a.rounds):
                for (mu, B), (mu3, B3) in zip(
                    _planar_designs(n, a.designs), _spatial_designs(n, a.designs), strict=True
                ):
                    mu = C * mu
                    ms, st = _time(t, env2, mu, B)
                    rows["k"].append(ms)
                    solves["k"].append(st)
                    rows["np"].append(_time(t, env2, mu, B, compiled=False)[0])
                    mz, Bz = np.c_[mu, np.zeros(n)], np.c_[B, np.zeros(n)]
                    ms, st = _time(t, env3, mz, Bz)
                    rows["3p"].append(ms)
                    solves["3p"].append(st)
                    rows["3o"].append(_time(t, env3, C * mu3, B3)[0])
            med = {k: statistics.median(v) for k, v in rows.items()}
            print(
                f"{n:>2} {L:>2}  {med['k']:>11.2f} {med['np']:>9.2f} {med['3p']:>9.2f} "
                f"{med['3o']:>8.2f}  {med['np'] / med['k']:>11.1f} {med['3p'] / med['k']:>9.1f} "
                f"{med['3o'] / med['k']:>8.1f}  {statistics.median(solves['k']):>10.0f} "
                f"{statistics.median(solves['3p']):>5.0f}"
            )
    if a.rod:
        rng = np.random.default_rng(3)
        t = Tentacle(n_segments=3)
        mu = rng.normal(size=(3, 3))
        mu *= t.moment_magnitude / np.linalg.norm(mu, axis=1, keepdims=True)
        B = rng.normal(size=(3, 3)) * 0.004
        env = SpatialEnvironment(gravity=(0.0, -9.81, 3.0))
        runs, cost = {}, {}
        for E in (8, 16, 32, 64):
            t0 = time.process_time()
            runs[E] = rod_insertion(t, env, mu, B, elements_per_segment=E)
            cost[E] = time.process_time() - t0
        dl = t.segment_length
        print("\n3-D rod, 3 segments: E, CPU [s], max distance to E = 64 [m], ratio")
        prev = None
        for E in (8, 16, 32, 64):
            err = 0.0
            for x, y in zip(runs[E].shapes, runs[64].shapes, strict=True):
                s = np.linspace(0.0, x.step * dl, 8 * x.step + 1)
                err = max(err, float(np.abs(points_at(x, dl, s) - points_at(y, dl, s)).max()))
            ratio = f"{prev / err:.2f}" if prev and err > 0 else ""
            print(f"{E:>3} {cost[E]:>7.2f} {err:>10.3e} {ratio}")
            prev = err


if __name__ == "__main__":
    main()
