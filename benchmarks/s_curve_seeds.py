"""The S-curve of issue 17 over solver seeds: is the answer the same whatever the seed?

Runs the request tests/data/s_curve.json (a 5-segment S-curve past one obstacle, 2 starts)
in this process for each seed and prints the selected candidate, its full-shape RMS (2-D),
its faulty steps, whether it is admissible, the status and the wall time, then the spread
of the RMS over the seeds (the target: within 0.1 mm).

    python benchmarks/s_curve_seeds.py [--seeds 0-9] [--request FILE]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from api_schemas import DesignRequest
from service import convert
from solvers import design
from tentacle_cli._local import _NO_CAPS

HERE = Path(__file__).resolve().parent
DEFAULT = HERE.parent / "tests" / "data" / "s_curve.json"


def run(body: dict, seed: int):
    body = json.loads(json.dumps(body))
    body.setdefault("solver", {})["seed"] = seed
    request = DesignRequest.model_validate(body)
    problem = convert.to_problem(request, max_segments=64)
    options, _, _ = convert.to_options(request.solver, _NO_CAPS)
    t = time.perf_counter()
    res = design(problem, options)
    return res, time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="0-9")
    ap.add_argument("--request", default=str(DEFAULT))
    a = ap.parse_args()
    lo, _, hi = a.seeds.partition("-")
    seeds = range(int(lo), int(hi or lo) + 1)
    body = json.loads(Path(a.request).read_text())
    rows = []
    print(f"{'seed':>4} {'selected':<12} {'rms mm':>8} {'bad':>3} {'adm':>4} "
          f"{'status':<15} {'s':>6}")
    for s in seeds:
        res, wall = run(body, s)
        best = next(c for c in res.candidates if c.label == res.selected)
        rows.append(res.metrics.shape_rms)
        print(f"{s:>4} {res.selected:<12} {res.metrics.shape_rms * 1e3:8.3f} "
              f"{best.bad_steps:>3} {str(res.assessment.admissible)[0]:>4} "
              f"{res.status.value:<15} {wall:6.1f}", flush=True)
    print(f"spread of the full-shape RMS over seeds: {(max(rows) - min(rows)) * 1e3:.3f} mm "
          f"(min {min(rows) * 1e3:.3f}, max {max(rows) * 1e3:.3f})")


if __name__ == "__main__":
    main()
