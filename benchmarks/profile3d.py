"""Where the CPU time of a 3-D design of a planar path goes, against its planar design (a script).

    python benchmarks/profile3d.py [--paths 0 1 2 3] [--full-space] [--cprofile N]

The paths are designs3d.py's planar set (benchmarks/_paths.py smooth planar paths, seeds
300-303, n = 4, 6, 8, 8), each designed in process as the service would (the contract's
request, service.convert, solvers.design.design) in 2-D and sent with 3-D vectors (z = 0),
with ``solver.time_limit_s`` = 600 s so that a loaded machine's wall clock cuts nothing.
Before the timed designs one untimed design of each path and dimension compiles the
subproblems (as a service worker's warm-up does).

Per path the table gives the process CPU time [s] of the planar design and of the 3-D
design, and the 3-D design split by phase: its torque-phase runs (the starts' and the
tip-driven catheter's), the lifted planar design (solvers/lift.py: a whole planar design,
run before the reached-shape phase so that the 3-D starts it dominates are skipped), its
reached-shape runs (polish and rescue, the catheter's included) and the rest (candidate
insertions, least-squares fields, result assembly). The phases are timed by wrapping
``solvers.design.run_scp`` and ``solvers.lift.lifted_planar_design``; SCP runs inside the
lifted planar design count towards the lift alone. ``confirm`` (a part of ``reached``): the
full 3-D insertions that confirm a predicted point (``ReachedShapeResidual.confirm``), their
count in brackets; ``ins``: every 3-D insertion of the design outside the lift (candidates
judged, trials the predictor could not follow, confirmations, full-space branch checks).
``--full-space`` runs the 3-D reached-shape phase in the full space (solvers/fullspace.py;
off by default in 3-D, see docs/solver.md "3-D design time"). ``--cprofile N`` prints the N
costliest functions (own time, CPU clock) of the 3-D reached-shape runs of all paths.
"""

from __future__ import annotations

import argparse
import cProfile
import importlib
import os
import pstats
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
from _paths import smooth_path

SIZES = (4, 6, 8, 8)  # designs3d.py's planar set, seeds 300 + i


class PhaseClock:
    """CPU seconds per phase of the 3-D design being timed (``on``), by wrapping run_scp and
    the lift; SCP runs nested in the lift are not counted twice."""

    def __init__(self, design_mod, lift_mod, residuals_mod,
                 profile: cProfile.Profile | None) -> None:
        self.on = False
        self.depth = 0  # > 0 inside the lifted planar design
        self.split: dict[str, float] = {}
        self.profile = profile
        run_scp, lifted = design_mod.run_scp, lift_mod.lifted_planar_design
        confirm = residuals_mod.ReachedShapeResidual.confirm
        full = residuals_mod.ReachedShapeResidual._full

        def counted_full(residual, x):
            if self.on and not self.depth and residual.ctx.dim == 3:
                self.add("insertions", 1.0)
            return full(residual, x)

        def timed_confirm(residual, ev):
            if not self.on or self.depth or ev.confirmed or residual.ctx.dim != 3:
                return confirm(residual, ev)
            c0 = time.process_time()
            try:
                return confirm(residual, ev)
            finally:
                self.add("confirm", time.process_time() - c0)
                self.add("confirms", 1.0)

        def timed_scp(residual, *args, **kwargs):
            phase = str(kwargs.get("phase", "")).split("/")[0]
            if not self.on or self.depth:
                return run_scp(residual, *args, **kwargs)
            prof = self.profile if phase == "reached_shape" else None
            c0 = time.process_time()
            if prof is not None:
                prof.enable()
            try:
                return run_scp(residual, *args, **kwargs)
            finally:
                if prof is not None:
                    prof.disable()
                self.add(phase, time.process_time() - c0)

        def timed_lift(*args, **kwargs):
            c0 = time.process_time()
            self.depth += 1
            try:
                return lifted(*args, **kwargs)
            finally:
                self.depth -= 1
                if self.on:
                    self.add("lift", time.process_time() - c0)

        design_mod.run_scp = timed_scp
        lift_mod.lifted_planar_design = timed_lift
        residuals_mod.ReachedShapeResidual.confirm = timed_confirm
        residuals_mod.ReachedShapeResidual._full = counted_full

    def add(self, key: str, seconds: float) -> None:
        self.split[key] = self.split.get(key, 0.0) + seconds


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--paths", nargs="+", type=int, default=[0, 1, 2, 3], choices=range(4))
    ap.add_argument("--cprofile", type=int, default=0, metavar="N",
                    help="print the N costliest functions of the 3-D reached-shape runs")
    ap.add_argument("--full-space", action="store_true",
                    help="the 3-D reached-shape phase in the full space (design."
                         "SPATIAL_FULL_SPACE; off by default)")
    args = ap.parse_args()
    from api_schemas import MAX_SEGMENTS, DesignRequest
    from service import convert
    from tentacle_cli._local import _NO_CAPS

    design_mod = importlib.import_module("solvers.design")
    design_mod.SPATIAL_FULL_SPACE = args.full_space
    lift_mod = importlib.import_module("solvers.lift")
    residuals_mod = importlib.import_module("solvers.residuals")
    profile = cProfile.Profile(time.process_time) if args.cprofile else None
    clock = PhaseClock(design_mod, lift_mod, residuals_mod, profile)

    def problem(points: list, n: int):
        req = DesignRequest.model_validate({
            "path": {"points_m": points}, "tentacle": {"n_segments": n},
            "solver": {"seed": 0, "time_limit_s": 600.0}})
        return (convert.to_problem(req, max_segments=MAX_SEGMENTS),
                convert.to_options(req.solver, _NO_CAPS)[0])

    rows = []
    for i in args.paths:
        n = SIZES[i]
        p2 = smooth_path(np.random.default_rng(300 + i), n)
        p3 = [[x, y, 0.0] for x, y in p2]
        for pts in (p2, p3):  # warm-up: this size's subproblems, both dimensions
            design_mod.design(*problem(pts, n))
        c0 = time.process_time()
        r2 = design_mod.design(*problem(p2, n))
        t2 = time.process_time() - c0
        clock.split, clock.on = {}, True
        c0 = time.process_time()
        r3 = design_mod.design(*problem(p3, n))
        t3 = time.process_time() - c0
        clock.on = False
        split = dict(clock.split)
        rows.append((i, n, t2, t3, split, r2, r3))
        print(f"path {i} (n = {n}) done", flush=True)

    print()
    print("CPU [s] of the planar (2-D) and the 3-D design of each planar path, and the 3-D "
          "design by phase")
    print(f"{'path':>4} {'n':>2} {'2-D':>7} {'3-D':>7} {'3-D/2-D':>8} {'torque':>7} "
          f"{'lift':>7} {'reached':>8} {'confirm':>11} {'ins':>4} {'rest':>7}  "
          "3-D selected, RMS [mm] (2-D RMS [mm])")
    for i, n, t2, t3, split, r2, r3 in rows:
        torque = split.get("torque", 0.0)
        lift = split.get("lift", 0.0)
        reached = split.get("reached_shape", 0.0)
        rest = t3 - torque - lift - reached
        confirm = f"{split.get('confirm', 0.0):.2f} ({int(split.get('confirms', 0))})"
        print(f"{i:>4} {n:>2} {t2:>7.2f} {t3:>7.2f} {t3 / t2:>7.2f}x {torque:>7.2f} "
              f"{lift:>7.2f} {reached:>8.2f} {confirm:>11} {int(split.get('insertions', 0)):>4} "
              f"{rest:>7.2f}  {r3.selected}, "
              f"{r3.metrics.shape_rms * 1e3:.4f} ({r2.metrics.shape_rms * 1e3:.4f})")
    if rows:
        shares = {k: sum(r[4].get(k, 0.0) for r in rows) / sum(r[3] for r in rows)
                  for k in ("torque", "lift", "reached_shape")}
        print("share of all 3-D CPU: " + ", ".join(f"{k} {100 * v:.0f} %"
                                                   for k, v in shares.items()))
    if profile is not None:
        print()
        print(f"the {args.cprofile} costliest functions of the 3-D reached-shape runs "
              "(own CPU time, under the profiler)")
        pstats.Stats(profile, stream=sys.stdout).sort_stats("tottime").print_stats(
            args.cprofile)
    return 0


if __name__ == "__main__":
    sys.exit(main())
