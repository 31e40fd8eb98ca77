"""Robust design (``robustness.optimize``) against the nominal design (a script).

    python benchmarks/robust_design.py [--sizes 4 6 8] [--paths 2] [--samples 64]
                                       [--seed 0] [--no-scenarios] [--scenarios-set 8]
                                       [--tail 0.25 [--blend 1]] [--dim 3] [--only LABEL ...]
                                       [--no-pick] [--clearance-first auto|on|off]

For every built-in scenario and ``--paths`` smooth desired paths per size (benchmarks/
_paths.py, the service's default model), in this process as a worker runs them:

* the nominal design (``solvers.design.design``): its time, and its sampled report at the
  issue's tolerances (remanence +-10 %, Young's modulus +-20 %, magnetisation angle +-5
  degrees, ``--samples`` sampled tentacles, each a full insertion);
* robust design on it (``solvers.robust_design.robust_optimization``: the reached-shape
  phase over ``--scenarios-set`` sampled tentacles and the nominal one, from a seed other
  than the report's, clearance first when the nominal design's samples touch walls; when
  its design misses a target, robust selection's pick among the design's other
  candidates; all judged by the report and the best kept): its time (design + the whole
  robust stage: phase, pick, every report) against the design's, and the returned design's
  report.

With ``--dim 3`` the cases are 3-D (benchmarks/_paths3d.py: two helices and two paths a
known design makes) and the errors 3-D full-shape RMS.

Columns: admissible share of the samples, p95 of their full-shape RMS (2-D) [mm], the
nominal full-shape RMS [mm], for the nominal design and the robust one; "kept" says which
design the verdict returned (the robust phase's, robust selection's pick among the
design's other candidates, or the nominal one: "no"); the ratios the issue's targets are on
(p95 at most 0.5x, nominal error at most 2x, time at most 5x, at least 95 % admissible);
"digest" a hash of the returned design and its report's numbers (``_digest``: two runs,
or two versions of the code, with equal digests returned bit-identical designs and reports).
The machine is shared: read the ratios, and the medians at the end.
"""

from __future__ import annotations

import argparse
import hashlib
import statistics
import sys
import time

import numpy as np
from _paths import smooth_path  # benchmarks/, the script's folder

from api_schemas import DesignRequest
from service import convert
from solvers.design import design
from solvers.forward import compile_kernels
from solvers.robust_design import ROBUST_LABEL, robust_optimization
from solvers.robustness import Tolerances, design_robustness

CAPS = convert.SolverCaps(max_starts=64, max_iterations=10_000, max_time_limit_s=120.0)


def _cases3d(args: argparse.Namespace) -> list[tuple[str, DesignRequest]]:
    """3-D paths of benchmarks/_paths3d.py: two helices and two paths a known design makes."""
    from _paths3d import design_path, helix_path, known_design, model

    paths = [(f"helix n={n}", n, helix_path(n, bend, ratio))
             for n, bend, ratio in [(6, 8.0, 1.0), (8, 6.0, -0.6)]]
    for i, n in enumerate(args.sizes[:2]):
        mu, B = known_design(np.random.default_rng(100 + i), n, 0.02)
        paths.append((f"smooth3d n={n}", n, design_path(model(n), mu, B)))
    return [(label, DesignRequest.model_validate(
        {"path": {"points_m": pts}, "tentacle": {"n_segments": n}}))
        for label, n, pts in paths]


def _cases(args: argparse.Namespace) -> list[tuple[str, DesignRequest]]:
    if args.dim == 3:
        return _cases3d(args)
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


def _kept(nominal, robust) -> str:
    """Which design the verdict returned: the robust phase's, robust selection's pick among
    the design's other candidates, or the nominal one."""
    if robust.selected == ROBUST_LABEL:
        return "phase"
    return "no" if robust.selected == nominal.selected else "pick"


def _digest(result, report) -> str:
    """A short hash of a returned design (magnetisation, fields) and of its report's numbers
    (every sample's error and admissibility, the spread): equal digests before and after a
    change say the design and its report are bit-identical."""
    h = hashlib.sha256()
    for a in (result.magnetization, result.fields,
              [o.metrics.shape_rms for o in report.outcomes],
              [o.metrics.final_tip for o in report.outcomes],
              [o.admissible for o in report.outcomes],
              [report.admissible_fraction, report.shape_rms.p95, report.shape_rms.mean,
               report.shape_rms.max, report.nominal_shape_rms]):
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    return h.hexdigest()[:10]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[4, 6, 8])
    parser.add_argument("--paths", type=int, default=2, help="smooth paths per size")
    parser.add_argument("--samples", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0, help="seed of the paths and the draws")
    parser.add_argument("--no-scenarios", dest="scenarios", action="store_false")
    parser.add_argument("--scenarios-set", type=int, default=8,
                        help="sampled tentacles the robust phase optimises for")
    parser.add_argument("--tail", type=float, default=None,
                        help="optimise the CVaR of this worst share of the scenario set "
                             "(default: the mean)")
    parser.add_argument("--blend", type=float, default=1.0,
                        help="weight of the CVaR against the mean (with --tail)")
    parser.add_argument("--dim", type=int, choices=(2, 3), default=2,
                        help="3: 3-D paths (helices, known-design paths of the first two "
                             "--sizes) instead of the planar set")
    parser.add_argument("--only", nargs="*", default=None, help="run only these case labels")
    parser.add_argument("--clearance-first", choices=("auto", "on", "off"), default="auto",
                        help="the robust phase's clearance-first objective: when the nominal "
                             "design's samples touch walls (auto), always, never")
    parser.add_argument("--no-pick", dest="pick", action="store_false",
                        help="judge the robust phase's design alone against the nominal one "
                             "(no robust-selection pick as a third candidate)")
    args = parser.parse_args()
    compile_kernels()
    tol = Tolerances(remanence_rel=0.1, young_modulus_rel=0.2,
                     magnetization_angle=np.radians(5.0), field_rel=0.0,
                     samples=args.samples, seed=args.seed)
    print(f"tolerances: remanence +-10 %, E +-20 %, angle +-5 deg, {args.samples} samples; "
          f"robust phase over {args.scenarios_set} other draws + the nominal tentacle, "
          + (f"CVaR of the worst {args.tail:g} (blend {args.blend:g})\n" if args.tail
             else "their mean\n"))
    head = (f"{'case':<15}{'adm nom':>8}{'rob':>5}{'p95 nom':>9}{'rob':>7}{'err nom':>9}"
            f"{'rob':>7}{'kept':>6}{'p95 x':>7}{'err x':>7}{'time x':>7}{'digest':>12}  targets")
    print(head)
    print("-" * len(head))
    rows = []
    for label, request in _cases(args):
        if args.only and label not in args.only:
            continue
        problem = convert.to_problem(request, max_segments=64)
        options, _, _ = convert.to_options(request.solver, CAPS)
        t0 = time.perf_counter()
        nominal = design(problem, options)
        t_design = time.perf_counter() - t0
        before = design_robustness(problem, nominal, tol)
        t0 = time.perf_counter()
        robust, after = robust_optimization(problem, options, nominal, tol,
                                            scenarios=args.scenarios_set,
                                            tail=args.tail, blend=args.blend,
                                            pick=args.pick,
                                            clearance_first={"auto": None, "on": True,
                                                             "off": False}[args.clearance_first])
        t_robust = t_design + time.perf_counter() - t0
        e0, e1 = nominal.metrics.shape_rms, robust.metrics.shape_rms
        p_ratio = after.shape_rms.p95 / before.shape_rms.p95
        e_ratio = e1 / e0 if e0 > 0 else float("nan")
        t_ratio = t_robust / t_design
        checks = {
            "adm": after.admissible_fraction >= 0.95,
            "p95": p_ratio <= 0.5,
            "err": e_ratio <= 2.0,
            "time": t_ratio <= 5.0,
        }
        rows.append((label, checks, t_ratio, p_ratio))
        missed = [k for k, ok in checks.items() if not ok]
        print(
            f"{label:<15}{100 * before.admissible_fraction:>7.0f}%"
            f"{100 * after.admissible_fraction:>4.0f}%"
            f"{before.shape_rms.p95 * 1e3:>9.3f}{after.shape_rms.p95 * 1e3:>7.3f}"
            f"{e0 * 1e3:>9.3f}{e1 * 1e3:>7.3f}"
            f"{_kept(nominal, robust):>6}"
            f"{p_ratio:>7.2f}{e_ratio:>7.2f}{t_ratio:>7.2f}{_digest(robust, after):>12}  "
            f"{'all met' if not missed else 'missed: ' + ', '.join(missed)}",
            flush=True,
        )
    met = sum(all(c.values()) for _, c, _, _ in rows)
    print(f"\nall four targets met in {met} of {len(rows)} cases")
    for key in ("adm", "p95", "err", "time"):
        print(f"  {key:<5} met in {sum(c[key] for _, c, _, _ in rows)} of {len(rows)}")
    print(f"median time {statistics.median(r[2] for r in rows):.2f}x the design "
          f"(max {max(r[2] for r in rows):.2f}); median p95 ratio "
          f"{statistics.median(r[3] for r in rows):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
