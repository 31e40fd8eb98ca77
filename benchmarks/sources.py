"""Field sources: time of `at` / `command_jacobian` at 200 points, and the loop-gradient choice.

    python benchmarks/sources.py [--points 200] [--repeats 15]

Prints medians over the repeats and ratios to magpylib's bare field of the same loops in the
same run (timings on a shared machine are noisy; the ratios are what to compare), then the
accuracy of the two ways to get a loop's gradient: central differences of magpylib's field
versus the Biot-Savart quadrature this module uses (reference: the quadrature with twice the
nodes, which agrees with magpylib's B to ~1e-15).
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import magpylib as magpy
import numpy as np
from scipy.spatial.transform import Rotation

from solvers import _fields
from solvers.sources import (
    Coils,
    DipoleCoil,
    LoopCoil,
    Magnet,
    PermanentMagnets,
    Uniform,
    magnet_poses,
)


def eight_coils() -> list[LoopCoil]:
    out = []
    for k in range(8):
        theta = math.acos(1 - 2 * (k + 0.5) / 8)
        phi = k * math.pi * (3 - math.sqrt(5))
        n = np.array(
            [math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), math.cos(theta)]
        )
        out.append(LoopCoil(center_m=tuple(0.15 * n), normal=tuple(-n), radius_m=0.05, turns=200))
    return out


def median_s(fun, repeats: int) -> float:
    fun()  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fun()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=15)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    P = rng.uniform(-0.05, 0.05, size=(args.points, 3))

    loops = eight_coils()
    coils = Coils(loops)
    dipole_coils = Coils(
        [
            DipoleCoil(
                dipoles=tuple(
                    (
                        tuple(np.asarray(c.center_m) + 0.01 * rng.normal(size=3)),
                        tuple(200 * np.asarray(c.normal)),
                    )
                    for _ in range(3)
                )
            )
            for c in loops
        ]
    )
    mags = PermanentMagnets(
        [
            Magnet(shape="cylinder", dimensions_m=(0.05, 0.05), remanence_t=1.3),
            Magnet(shape="cuboid", dimensions_m=(0.04, 0.04, 0.04), remanence_t=1.3),
        ]
    )
    q = np.roll(Rotation.from_rotvec([0.3, 0.2, 0.1]).as_quat(), 1)
    pose = magnet_poses([[0.0, 0.0, 0.15], [0.15, 0.0, 0.0]], [q, q])
    current = rng.normal(size=8)
    bare = [
        magpy.current.Circle(
            current=1.0,
            diameter=2 * c.radius_m,
            position=c.center_m,
            orientation=Rotation.from_matrix(_fields.frame_from_normal(np.asarray(c.normal))),
        )
        for c in loops
    ]
    t_ref = median_s(lambda: magpy.getB(bare, P), args.repeats)
    bodies = [
        _fields.magnet_source(m.shape, np.asarray(m.dimensions_m), m.remanence_t, x[:3], x[3:])
        for m, x in zip(mags.magnets, pose, strict=True)
    ]
    t_obj = median_s(lambda: magpy.getB(bodies, P), args.repeats)
    shift = iter(range(10**9))

    def fresh() -> np.ndarray:
        return P + 1e-9 * next(shift)
    rows = [
        ("magpylib getB, 8 loops (reference)", t_ref),
        ("uniform at", median_s(lambda: Uniform().at(np.ones(3), P), args.repeats)),
        ("8 loop coils at (B, G, H)", median_s(lambda: coils.at(current, P), args.repeats)),
        (
            "8 loop coils at (B, G)",
            median_s(lambda: coils.at(current, P, curvature=False), args.repeats),
        ),
        (
            "8 loop coils command_jacobian",
            median_s(lambda: coils.command_jacobian(current, P), args.repeats),
        ),
        (
            "8 dipole coils (3 each) at (B, G, H)",
            median_s(lambda: dipole_coils.at(current, P), args.repeats),
        ),
        # (each call its own points: PermanentMagnets keeps its last evaluations)
        ("magpylib getB, 2 magnet objects (B only)", t_obj),
        ("2 magnets at (B, G, H)", median_s(lambda: mags.at(pose, fresh()), args.repeats)),
        (
            "2 magnets at (B, G)",
            median_s(lambda: mags.at(pose, fresh(), curvature=False), args.repeats),
        ),
        (
            "2 magnets command_jacobian",
            median_s(lambda: mags.command_jacobian(pose, fresh()), args.repeats),
        ),
    ]
    print(f"{args.points} points, median of {args.repeats}")
    print(f"{'what':42s} {'median [ms]':>12s} {'/ reference':>12s}")
    for name, t in rows:
        print(f"{name:42s} {1e3 * t:12.2f} {t / t_ref:12.2f}")

    print("\nloop gradient accuracy (max over points of |G - G_ref| / |G_ref|), 8 coils:")
    worst_q, worst_fd = 0.0, dict.fromkeys((1e-4, 1e-5, 1e-6, 1e-7), 0.0)
    for c in loops:
        center = np.asarray(c.center_m, dtype=np.float64)
        frame = _fields.frame_from_normal(np.asarray(c.normal))
        n = _fields.loop_nodes(center, frame, c.radius_m, P)
        _, G, _ = _fields.loop_field_quadrature(center, frame, c.radius_m, P, n)
        _, G_ref, _ = _fields.loop_field_quadrature(center, frame, c.radius_m, P, 2 * n)
        scale = np.linalg.norm(G_ref, axis=(1, 2))
        worst_q = max(worst_q, float(np.max(np.linalg.norm(G - G_ref, axis=(1, 2)) / scale)))
        for h in worst_fd:
            G_fd = np.stack(
                [
                    (
                        _fields.loop_field_magpylib(center, frame, c.radius_m, P + h * e)
                        - _fields.loop_field_magpylib(center, frame, c.radius_m, P - h * e)
                    )
                    / (2 * h)
                    for e in np.eye(3)
                ],
                axis=-1,
            )
            err = float(np.max(np.linalg.norm(G_fd - G_ref, axis=(1, 2)) / scale))
            worst_fd[h] = max(worst_fd[h], err)
    print(f"  Biot-Savart quadrature (this module): {worst_q:.1e}")
    for h, err in worst_fd.items():
        print(f"  central differences of magpylib, h = {h:.0e} m: {err:.1e}")


if __name__ == "__main__":
    main()
