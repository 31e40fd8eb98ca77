"""How far other designs near a path get on the robust p95 target (a script).

    python benchmarks/robust_starts.py [--starts 16] [--samples 64] LABEL ...

LABEL as in benchmarks/robust_design.py ("scenario B", "smooth n=6 #1", ...). For each case:
the nominal design (the request's own starts) and its sampled report at the issue's
tolerances, then a design with ``--starts`` starts; every distinct candidate of both that
is admissible and within 2x the nominal error gets the full report, and the best by p95 are
printed with their ratios to the nominal design's p95 and error, their admissible share and
their first-order RMS. This is the search docs/robustness.md uses to say whether a p95
halving is within reach of the designs found near a path.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace

import numpy as np
from _paths import smooth_path  # benchmarks/, the script's folder

from api_schemas import DesignRequest
from service import convert
from solvers.design import design
from solvers.forward import compile_kernels
from solvers.robustness import Tolerances, _report

CAPS = convert.SolverCaps(max_starts=64, max_iterations=10_000, max_time_limit_s=120.0)


def _cases(seed: int) -> dict[str, DesignRequest]:
    """The planar cases of benchmarks/robust_design.py, by label (same paths, same seed)."""
    cases = {f"scenario {name}": convert.load_scenario(name).request
             for name in convert.scenario_names()}
    rng = np.random.default_rng(seed)
    for n in (4, 6, 8):
        for i in range(2):
            body = {"path": {"points_m": smooth_path(rng, n)}, "tentacle": {"n_segments": n}}
            cases[f"smooth n={n} #{i}"] = DesignRequest.model_validate(body)
    return cases


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("labels", nargs="+")
    parser.add_argument("--starts", type=int, default=16)
    parser.add_argument("--samples", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0, help="seed of the paths and the draws")
    parser.add_argument("--show", type=int, default=8, help="candidates printed per case")
    args = parser.parse_args()
    compile_kernels()
    tol = Tolerances(remanence_rel=0.1, young_modulus_rel=0.2,
                     magnetization_angle=np.radians(5.0), field_rel=0.0,
                     samples=args.samples, seed=args.seed)
    cases = _cases(args.seed)
    for label in args.labels:
        request = cases[label]
        problem = convert.to_problem(request, max_segments=64)
        options, _, _ = convert.to_options(request.solver, CAPS)
        nominal = design(problem, options)
        base = _report(problem, nominal.magnetization, nominal.fields, tol, float("inf"))
        t0 = time.perf_counter()
        many = design(problem, replace(options, starts=args.starts, time_limit_s=120.0))
        seen: list[tuple[np.ndarray, np.ndarray]] = []
        rows = []
        for c in (*nominal.candidates, *many.candidates):
            if any(np.array_equal(c.magnetization, m) and np.array_equal(c.fields, f)
                   for m, f in seen):
                continue
            seen.append((c.magnetization, c.fields))
            if (c.assessment is None or not c.assessment.admissible
                    or c.metrics.shape_rms > 2.0 * nominal.metrics.shape_rms):
                continue
            r = _report(problem, c.magnetization, c.fields, tol, float("inf"))
            rows.append((r.shape_rms.p95, r.admissible_fraction, c.metrics.shape_rms,
                         r.first_order_shape_rms, c.label))
        rows.sort(key=lambda row: row[0])
        fo = base.first_order_shape_rms
        print(f"{label}: nominal error {nominal.metrics.shape_rms * 1e3:.3f} mm, p95 "
              f"{base.shape_rms.p95 * 1e3:.3f} mm, {100 * base.admissible_fraction:.0f} % "
              f"admissible, first-order {fo * 1e3 if fo else float('nan'):.3f} mm; "
              f"{len(rows)} admissible candidates within 2x the error of {len(seen)} "
              f"({time.perf_counter() - t0:.0f} s)")
        for p95, adm, err, first, name in rows[: args.show]:
            print(f"   p95 {p95 * 1e3:.3f} ({p95 / base.shape_rms.p95:.2f}x), "
                  f"{100 * adm:.0f} % admissible, error {err * 1e3:.3f} "
                  f"({err / nominal.metrics.shape_rms:.2f}x), first-order "
                  f"{first * 1e3 if first else float('nan'):.3f}  {name}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
