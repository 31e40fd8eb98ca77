"""Cost of a 3-D design against the planar one, measured in the same run (a script).

    python benchmarks/speed3d.py [--runs 3] [--sizes 4 8] [--profile] [--top 20]

Issue 18's time targets: a 3-D design of a planar path within 3x the 2-D design of it
(measured in the same run), under 10 s at n = 8. For each n: one smooth planar path
(benchmarks/_paths.py) sent as a 2-D request and as a 3-D one (the same points with z = 0,
3-D vectors: a SpatialEnvironment), and one out-of-plane path (a helix, benchmarks/
_paths3d.py). Every design is made as the service makes it: the request model
(api_schemas), service.convert's problem and options (the request's default solver settings
under generous caps), ``solvers.design``. Before the timed runs one untimed design per size
and dimension compiles that size's kernels and subproblems (as a service worker does).
Reported: median wall clock and process CPU over ``--runs`` runs, the design's status, its
reached error (the engine's own, RMS over steps [mm]) and the candidate it selected (for the
planar path in 3-D, "planar design, lifted to 3-D" where the planar design holds in 3-D and
wins: solvers/lift.py), and the 3-D / 2-D ratio of the planar path (medians of the same
run). ``--profile``: a cProfile top-N (cumulative time)
of one 3-D design of the planar path at the largest n.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import os
import pstats
import statistics
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
from _paths import smooth_path
from _paths3d import helix_path

from api_schemas.requests import DesignRequest
from service.convert import SolverCaps, to_options, to_problem
from solvers import design

CAPS = SolverCaps(max_starts=64, max_iterations=1000, max_time_limit_s=600.0)


def request(points: list[list[float]], n: int) -> DesignRequest:
    return DesignRequest.model_validate(
        {"path": {"points_m": points}, "tentacle": {"n_segments": n}})


def cases(n: int) -> list[tuple[str, DesignRequest]]:
    p2 = smooth_path(np.random.default_rng(300 + n), n)
    p3 = [[x, y, 0.0] for x, y in p2]
    return [
        ("planar 2-D", request(p2, n)),
        ("planar 3-D", request(p3, n)),
        ("helix 3-D", request(helix_path(n, 7.0, 0.5), n)),
    ]


def run(req: DesignRequest):
    problem = to_problem(req, max_segments=64)
    options, _, _ = to_options(req.solver, CAPS)
    w0, c0 = time.perf_counter(), time.process_time()
    result = design(problem, options)
    return time.perf_counter() - w0, time.process_time() - c0, result


def error_mm(result) -> float:
    """The design's own full-shape RMS error over the steps [mm]."""
    return 1e3 * float(result.metrics.shape_rms)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--sizes", type=int, nargs="+", default=[4, 8])
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--top", type=int, default=20)
    ap.add_argument("--only", nargs="*", default=None, help="case labels to run")
    args = ap.parse_args(argv)

    rows = []
    for n in args.sizes:
        todo = [(lab, r, False) for lab, r in cases(n) if not args.only or lab in args.only]
        for lab, r, _ in todo:
            if lab == "planar 2-D" or lab == "planar 3-D":
                run(r)  # compile this size and dimension
        med = {}
        for lab, r, _ in todo:
            walls, cpus = [], []
            for _ in range(args.runs):
                w, c, res = run(r)
                walls.append(w)
                cpus.append(c)
            med[lab] = statistics.median(walls), statistics.median(cpus)
            rows.append((n, lab, med[lab][0], med[lab][1], res.status, res))
            print(f"n={n} {lab:<11} wall {med[lab][0]:7.2f} s  cpu {med[lab][1]:7.2f} s  "
                  f"status {res.status}", flush=True)
        for lab in ("planar 3-D",):
            if "planar 2-D" in med and lab in med:
                rows.append((n, f"ratio {lab}/2-D", med[lab][0] / med["planar 2-D"][0],
                             med[lab][1] / med["planar 2-D"][1], "", None))

    print(f"\n| n | case | wall median [s] | cpu median [s] | status | error [mm] | selected |"
          f"  (runs = {args.runs})")
    print("|---|---|---|---|---|---|---|")
    for n, lab, w, c, st, res in rows:
        if res is None:
            print(f"| {n} | **{lab}** | {w:.2f}x | {c:.2f}x | | | |")
        else:
            print(f"| {n} | {lab} | {w:.2f} | {c:.2f} | {st} | {error_mm(res):.3f} | "
                  f"{res.selected} |")

    if args.profile:
        n = max(args.sizes)
        req = dict(cases(n))["planar 3-D"]
        problem = to_problem(req, max_segments=64)
        options, _, _ = to_options(req.solver, CAPS)
        design(problem, options)
        prof = cProfile.Profile()
        prof.enable()
        design(problem, options)
        prof.disable()
        out = io.StringIO()
        pstats.Stats(prof, stream=out).sort_stats("cumulative").print_stats(args.top)
        print(f"\ncProfile, 3-D design of the planar path at n = {n} (cumulative):")
        print(out.getvalue())
        out = io.StringIO()
        pstats.Stats(prof, stream=out).sort_stats("tottime").print_stats(args.top)
        print("cProfile, same design (own time):")
        print(out.getvalue())
    return 0


if __name__ == "__main__":
    sys.exit(main())
