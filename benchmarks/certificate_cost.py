"""What the certificate costs and proves, by size (a script).

    python benchmarks/certificate_cost.py [--sizes 4 8 12 16] [--problems 3] [--model default]

For smooth desired paths (benchmarks/_paths.py, the request's default tentacle or the
paper's one-link chain) it solves the relaxation of solvers/certificate.py and prints the
median time (build and solve), the verdicts, and how close the bound comes to the residual
of the design it extracts (bound / extracted residual: 1 means the relaxation is tight).
n = 32 takes minutes (measured once: 560 s); pass it explicitly.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
from _paths import smooth_path  # benchmarks/, the script's folder

from api_schemas import DesignRequest
from service import convert
from solvers.certificate import certify

MODELS = {"default": {}, "paper": {"links_per_segment": 1, "stiffness_rule": "paper"}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[4, 8, 12, 16])
    ap.add_argument("--problems", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--model", choices=sorted(MODELS), default="default")
    args = ap.parse_args()
    print(f"{'n':>3} {'time':>9} {'verdicts':>28} {'bound/extracted':>16}")
    for n in args.sizes:
        rng = np.random.default_rng(args.seed + 1000 * n)
        times, verdicts, ratios = [], [], []
        for _ in range(args.problems):
            body = {"path": {"points_m": smooth_path(rng, n)},
                    "tentacle": {"n_segments": n, **MODELS[args.model]}}
            problem = convert.to_problem(DesignRequest.model_validate(body), max_segments=64)
            t0 = time.perf_counter()
            cert = certify(problem)
            times.append(time.perf_counter() - t0)
            verdicts.append(cert.verdict)
            if cert.design_residual_n_m > 0:
                ratios.append(cert.lower_bound_n_m / cert.design_residual_n_m)
        counts = ", ".join(f"{v} {verdicts.count(v)}" for v in sorted(set(verdicts)))
        ratio = f"{statistics.median(ratios):.3f}" if ratios else "-"
        print(f"{n:>3} {statistics.median(times):>8.2f}s {counts:>28} {ratio:>16}", flush=True)


if __name__ == "__main__":
    main()
