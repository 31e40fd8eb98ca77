"""Cost of the 3-D clearance queries against their peers (a script).

    python benchmarks/geometry3d.py [--links 64] [--triangles 10000] [--repeat 15]

One chain of ``--links`` links (8 segments of the default tentacle along a smooth
out-of-plane path) queried against each 3-D obstacle: a sphere, a solid tube and a lumen
(constant and varying radius) along a 200-point centreline, and a lumen's wall as a
SurfaceMesh of about ``--triangles`` triangles (``solvers.geometry.tube_mesh``). Rows:
``obstacle_clearances`` (every link), ``nearest_pairs`` (the 8 nearest links, with normals),
and, for the mesh, two peers that answer the same question without the spatial index:
the compiled kernel over every triangle, and the NumPy kernel over every triangle (brute
force). A chain pushed halfway through the wall (every link crossing it: the depth search)
is timed too, and the planar circle of the same chain in the plane for scale.

Medians over ``--repeat`` calls after one warm-up (which also loads the compiled kernels);
ratios are to the planar circle in the same run. The answers of the indexed query and of
brute force are compared (max |difference|), so the speed is of the same result.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

import solvers.path as path_module
from solvers import _geometry_kernels as gk
from solvers.geometry import Lumen, Sphere, Tube, segment_triangle, tube_mesh
from solvers.model import Tentacle
from solvers.path import Obstacle, desired_from_points, nearest_pairs, obstacle_clearances
from solvers.spatial import SpatialEnvironment

RADIUS = Tentacle().radius


def _median(fn, repeat: int) -> float:
    """Median time of fn over ``repeat`` calls after a warm-up, each answered anew (the
    3-D queries keep their last answers: a repeated shape would be a cache hit)."""
    fn()
    times = []
    for _ in range(repeat):
        path_module._TERMS_CACHE.clear()
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--links", type=int, default=64)
    ap.add_argument("--triangles", type=int, default=10_000)
    ap.add_argument("--repeat", type=int, default=15)
    args = ap.parse_args()

    s = np.linspace(0.0, 0.13, 200)
    C = np.stack([0.01 * np.sin(s * 20.0), -s, 0.008 * (1.0 - np.cos(s * 15.0))], axis=1)
    lps = max(1, args.links // 8)
    tent = Tentacle(n_segments=8, links_per_segment=lps)
    desired, _ = desired_from_points(C, tent, SpatialEnvironment(), n_segments=8)
    P = desired.points
    n_links = len(P) - 1
    sides = max(3, round(args.triangles / (2 * (len(C) - 1))))
    t0 = time.perf_counter()
    mesh = tube_mesh(C, 0.003, sides=sides)
    build = time.perf_counter() - t0
    # the planar peer: the same number of links in the plane, one circle
    planar = np.c_[P[:, 0], P[:, 1]]
    circle = [Obstacle(center=(0.01, -0.05), radius=0.003)]

    rows: list[tuple[str, float, str]] = []
    base = _median(lambda: obstacle_clearances(planar, RADIUS, circle), args.repeat)
    rows.append(("planar circle, obstacle_clearances", base, ""))
    mesh_name = f"mesh ({len(mesh.triangles)} triangles)"
    obstacles = {
        "sphere": Sphere((0.01, -0.05, 0.0), 0.003),
        "tube (200-point polyline)": Tube(np.add(C, [0.006, 0.0, 0.0]), 0.001),
        "lumen (200 points, one radius)": Lumen(C, 0.003),
        "lumen (200 points, radius per point)": Lumen(C, np.linspace(0.004, 0.002, len(C))),
        mesh_name: mesh,
    }
    for name, o in obstacles.items():
        rows.append(
            (f"{name}, obstacle_clearances",
             _median(lambda o=o: obstacle_clearances(P, RADIUS, [o]), args.repeat), "")
        )  # fmt: skip
        rows.append(
            (f"{name}, nearest_pairs (8)",
             _median(lambda o=o: nearest_pairs(P, RADIUS, [o], 8), args.repeat), "")
        )  # fmt: skip

    # what a design does: a shape's clearances, then its nearest pairs (the second answered
    # from the first's kept terms)
    rows.append(
        (f"{mesh_name}, clearances then nearest_pairs (8)",
         _median(lambda: (obstacle_clearances(P, RADIUS, [mesh]),
                          nearest_pairs(P, RADIUS, [mesh], 8)), args.repeat), "pairs from cache")
    )  # fmt: skip

    # the mesh's peers: every triangle, compiled and NumPy
    a, b = np.ascontiguousarray(P[:-1]), np.ascontiguousarray(P[1:])
    T = len(mesh.triangles)
    v0, v1, v2 = mesh._v
    ctr, rad = mesh._index.centres, mesh._index.radii

    def compiled_all() -> np.ndarray:
        out = (np.empty(n_links, np.int64), np.empty(n_links), np.empty((n_links, 3)),
               np.empty(n_links))  # fmt: skip
        starts = np.arange(0, n_links * T + 1, T)
        cand = np.tile(np.arange(T), n_links)
        gk.nearest_triangle_to_segments(a, b, v0, v1, v2, ctr, rad, starts, cand,
                                        np.full(n_links, np.inf), *out)  # fmt: skip
        return out[3]

    def numpy_all() -> np.ndarray:
        return np.array([
            segment_triangle(np.repeat(a[i:i + 1], T, 0), np.repeat(b[i:i + 1], T, 0),
                             v0, v1, v2)[2].min()
            for i in range(n_links)
        ])  # fmt: skip

    indexed = obstacle_clearances(P, RADIUS, [mesh])[0] + RADIUS
    brute = numpy_all()
    diff_c = np.abs(compiled_all() - indexed).max()
    diff_b = np.abs(brute - indexed).max()
    rows.append(("mesh, compiled kernel over every triangle",
                 _median(compiled_all, max(3, args.repeat // 3)),
                 f"max |diff| to indexed {diff_c:.1e} m"))  # fmt: skip
    rows.append(("mesh, NumPy kernel over every triangle (brute force)",
                 _median(numpy_all, 3), f"max |diff| to indexed {diff_b:.1e} m"))  # fmt: skip
    # every link across the wall (joints alternately 2 and 4 mm off the 3 mm lumen's
    # centreline): the depth search along each link
    off = np.cross(np.diff(P, axis=0), [0.0, 0.0, 1.0])
    off /= np.linalg.norm(off, axis=1, keepdims=True)
    across = P.copy()
    across[1:] += np.where(np.arange(n_links)[:, None] % 2 == 0, 0.002, 0.004) * off
    crossing = int(np.sum(obstacle_clearances(across, RADIUS, [mesh])[0] < -RADIUS))
    t_across = _median(
        lambda: obstacle_clearances(across, RADIUS, [mesh]), max(3, args.repeat // 3)
    )
    rows.append(("mesh, chain zigzagging through the wall (depth search)", t_across,
                 f"{crossing} links crossing"))  # fmt: skip

    print(f"{n_links} links; mesh of {T} triangles ({sides} sides x {len(C) - 1} rings) built in "
          f"{build * 1e3:.0f} ms")  # fmt: skip
    print(f"{'query':<62} {'median':>10} {'x planar':>9}  note")
    for name, t, note in rows:
        print(f"{name:<62} {t * 1e3:>8.2f}ms {t / base:>9.1f}  {note}")


if __name__ == "__main__":
    main()
