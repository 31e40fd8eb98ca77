"""The robustness report against the design it reports on (a script).

    python benchmarks/robustness.py [--sizes 4 6 8] [--paths 2] [--samples 64] [--seed 0]
                                    [--no-scenarios]

For every built-in scenario and ``--paths`` smooth desired paths per size (benchmarks/
_paths.py, the service's default model: two links per segment, in-plane gravity), in this
process as a worker runs them (``service.convert`` then ``solvers``):

* the design with the request's settings (scenarios) or the defaults (paths): its time;
* the robustness report of the returned design at the issue's tolerances (remanence +-10 %,
  Young's modulus +-20 %, magnetisation angle +-5 degrees, ``--samples`` sampled tentacles,
  each a full insertion): its time, and its ratio to the design's, measured in the same run;
* the report again from the same seed: "repro" says whether every number came out equal;
* with ``--robust``: robust design (``robustness.optimize``: the design's candidates ranked
  for the sampled tentacles, ``solvers.robustness.robust_selection``) on the same design,
  and in a second table its sampled admissible share, its p95 and nominal error against the
  nominal design's, and its time (design + selection) against the design's.

Columns: admissible share of the samples (the nominal design's own verdict beside it), the
full-shape RMS (2-D) of the nominal design and its mean / p95 / max over the samples [mm],
the failures (step:cause share), and the tolerance with the largest first-order share. The
machine is shared: read the ratios, and the medians at the end.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
from _paths import smooth_path  # benchmarks/, the script's folder

from api_schemas import DesignRequest
from service import convert
from solvers.design import design
from solvers.forward import compile_kernels
from solvers.robustness import (
    RobustnessReport,
    Tolerances,
    design_robustness,
    robust_selection,
)

CAPS = convert.SolverCaps(max_starts=64, max_iterations=10_000, max_time_limit_s=120.0)


def _same(a: RobustnessReport, b: RobustnessReport) -> bool:
    return (
        a.admissible_fraction == b.admissible_fraction
        and a.shape_rms == b.shape_rms
        and a.final_tip == b.final_tip
        and a.failures == b.failures
        and a.first_order_shape_rms == b.first_order_shape_rms
        and [o.metrics for o in a.outcomes] == [o.metrics for o in b.outcomes]
    )


def _cases(args: argparse.Namespace) -> list[tuple[str, DesignRequest]]:
    cases = []
    if args.scenarios:
        for name in convert.scenario_names():
            cases.append((f"scenario {name}", convert.load_scenario(name).request))
    rng = np.random.default_rng(args.seed)
    for n in args.sizes:
        for i in range(args.paths):
            body = {"path": {"points_m": smooth_path(rng, n)}, "tentacle": {"n_segments": n}}
            cases.append((f"smooth n={n} #{i}", DesignRequest.model_validate(body)))
    return cases


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[4, 6, 8])
    parser.add_argument("--paths", type=int, default=2, help="smooth paths per size")
    parser.add_argument("--samples", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0, help="seed of the paths and the draws")
    parser.add_argument("--no-scenarios", dest="scenarios", action="store_false")
    parser.add_argument("--robust", action="store_true", help="also robust design")
    args = parser.parse_args()
    compile_kernels()
    tol = Tolerances(remanence_rel=0.1, young_modulus_rel=0.2,
                     magnetization_angle=np.radians(5.0), field_rel=0.0,
                     samples=args.samples, seed=args.seed)
    print(f"tolerances: remanence +-10 %, E +-20 %, angle +-5 deg, {args.samples} samples\n")
    head = (f"{'case':<16}{'n':>3}{'L':>3}{'design s':>10}{'report s':>10}{'ratio':>7}"
            f"{'repro':>6}{'nominal':>9}{'adm.':>6}{'rms':>7}{'mean':>7}{'p95':>7}{'max':>7}"
            f"  failures; top sensitivity")
    print(head)
    print("-" * len(head))
    ratios, by_size, robust_rows = [], {}, []
    for label, request in _cases(args):
        problem = convert.to_problem(request, max_segments=64)
        options, _, _ = convert.to_options(request.solver, CAPS)
        t0 = time.perf_counter()
        result = design(problem, options)
        t_design = time.perf_counter() - t0
        t0 = time.perf_counter()
        rep = design_robustness(problem, result, tol)
        t_report = time.perf_counter() - t0
        again = design_robustness(problem, result, tol)
        ratio = t_report / t_design
        ratios.append(ratio)
        n = problem.tentacle.n_segments
        if label.startswith("smooth"):
            by_size.setdefault(n, []).append(ratio)
        fails = " ".join(f"{f.step}:{f.cause}={100 * f.fraction:.0f}%" for f in rep.failures)
        top = ""
        if rep.sensitivity is not None:
            name, s = max(rep.sensitivity.items(), key=lambda kv: kv[1].shape_rms)
            top = f"{name} {100 * (s.share or 0):.0f}%"
        print(
            f"{label:<16}{n:>3}{problem.tentacle.links_per_segment:>3}{t_design:>10.2f}"
            f"{t_report:>10.2f}{ratio:>7.2f}{'yes' if _same(rep, again) else 'NO':>6}"
            f"{'adm' if rep.nominal_admissible else 'NOT':>9}"
            f"{100 * rep.admissible_fraction:>5.0f}%{rep.nominal_shape_rms * 1e3:>7.3f}"
            f"{rep.shape_rms.mean * 1e3:>7.3f}{rep.shape_rms.p95 * 1e3:>7.3f}"
            f"{rep.shape_rms.max * 1e3:>7.3f}  {fails or '-'}; {top}",
            flush=True,
        )
        if args.robust:
            t0 = time.perf_counter()
            robust, rrep = robust_selection(problem, result, tol)
            t_robust = t_design + time.perf_counter() - t0
            robust_rows.append((label, rep, rrep, robust.selected != result.selected,
                                result.metrics.shape_rms, robust.metrics.shape_rms,
                                t_robust / t_design))
    if robust_rows:
        print(f"\nrobust design (selection among the design's candidates)\n"
              f"{'case':<16}{'switched':>9}{'adm. nom->rob':>15}{'p95 nom->rob mm':>18}"
              f"{'p95 ratio':>10}{'err ratio':>10}{'time x':>8}")
        for label, rep, rrep, switched, e0, e1, tx in robust_rows:
            print(f"{label:<16}{'yes' if switched else 'no':>9}"
                  f"{100 * rep.admissible_fraction:>7.0f}->{100 * rrep.admissible_fraction:>3.0f}%"
                  f"{rep.shape_rms.p95 * 1e3:>10.3f}->{rrep.shape_rms.p95 * 1e3:>6.3f}"
                  f"{rrep.shape_rms.p95 / rep.shape_rms.p95:>10.2f}"
                  f"{(e1 / e0 if e0 > 0 else float('nan')):>10.2f}{tx:>8.2f}")
        meets = sum(r.admissible_fraction >= 0.95 and r.shape_rms.p95 <= 0.5 * n.shape_rms.p95
                    and e1 <= 2 * e0 for _, n, r, _, e0, e1, _ in robust_rows)
        print(f"  issue's targets (>= 95 % admissible, p95 <= half, error <= 2x) met in "
              f"{meets} of {len(robust_rows)}; median time "
              f"{statistics.median(r[-1] for r in robust_rows):.2f}x the design")
    print(f"\nmedian report/design time ratio: {statistics.median(ratios):.2f} "
          f"(max {max(ratios):.2f}) over {len(ratios)} cases")
    for n, r in sorted(by_size.items()):
        print(f"  smooth paths n={n}: median ratio {statistics.median(r):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
