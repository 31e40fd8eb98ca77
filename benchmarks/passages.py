"""Designs through narrow passages and lumens, judged by re-simulating what they return (a script).

    python benchmarks/passages.py [--cases 14] [--seed 0] [--no-blind]

What a planning tool sends when the anatomy is tight. Each case is a smooth desired path
(benchmarks/_paths.py, 4-12 degrees of turn per segment), n = 6 or 8 segments alternately,
12 mT, the default tentacle and solver, and either

* a **passage**: two or three pairs of circles (radius 1-3 mm) facing each other across the
  path between 30 % and 95 % of its length, each 0.1-0.5 mm from the desired surface
  (the path offset by the tentacle's radius); or
* a **lumen**: two walls (polylines) that follow the path at 0.9 mm from its surface and
  narrow to 0.1-0.5 mm at one place between 45 % and 80 % of its length.

A case is kept only if the desired chain (the design's own links along the path) clears
every obstacle by ``min_clearance_m`` (0) plus 0.1 mm; otherwise it is drawn again. Each is
designed as the service designs it (service.convert, then solvers.design), and the returned
magnetisation and fields are inserted again by the forward model with the obstacles: a
design counts as admissible if every step is stable, free of snap-through, clear of every
obstacle and within the field limit. "blind" is the same request without obstacles (the
obstacle-blind optimum), inserted among them: how tight the case is.

Columns: the desired chain's least clearance, the design's time, its full-shape RMS (2-D)
and least clearance when re-simulated, admissible or not, and the same for the blind design.
Below: the count of admissible designs and the median error of the admissible ones.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
from _paths import smooth_path  # benchmarks/, the script's folder

from api_schemas import DesignRequest
from service import convert
from service.problems import ProblemException
from service.settings import Settings
from solvers.design import design
from solvers.errors import ProblemError
from solvers.forward import simulate
from solvers.metrics import compute_metrics
from solvers.model import Tentacle
from solvers.path import obstacle_clearances
from solvers.problem import DesignProblem

MAX_FIELD = 0.012  # [T]
DESIRED_MARGIN = 1e-4  # [m] the desired chain clears every obstacle by at least this
SETTINGS = Settings()
CAPS = convert.SolverCaps(SETTINGS.max_starts, SETTINGS.max_iterations, SETTINGS.max_time_limit_s)
RADIUS = Tentacle().radius


def _frame(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Arclength, unit tangents and left normals of a polyline."""
    d = np.gradient(points, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    return s, d, np.stack([-d[:, 1], d[:, 0]], 1)


def passage(rng: np.random.Generator, points: np.ndarray) -> list[dict[str, Any]]:
    s, _, normal = _frame(points)
    out = []
    for where in np.sort(rng.uniform(0.3, 0.95, rng.integers(2, 4))):
        i = int(np.searchsorted(s, where * s[-1]))
        for side in (1.0, -1.0):
            r = float(rng.uniform(1e-3, 3e-3))
            gap = float(rng.uniform(1e-4, 5e-4))
            c = points[i] + side * (RADIUS + gap + r) * normal[i]
            out.append({"center_m": [round(float(c[0]), 9), round(float(c[1]), 9)],
                        "radius_m": r})
    return out


def lumen(rng: np.random.Generator, points: np.ndarray) -> list[dict[str, Any]]:
    s, _, normal = _frame(points)
    u = s / s[-1]
    narrow, where = float(rng.uniform(1e-4, 5e-4)), float(rng.uniform(0.45, 0.8))
    gap = 9e-4 - (9e-4 - narrow) * np.exp(-(((u - where) / 0.06) ** 2))
    offset = (RADIUS + gap)[:, None] * normal
    keep = np.linspace(0, len(points) - 1, 60).astype(int)
    return [{"polyline_m": np.round(points + sign * offset, 9)[keep].tolist()}
            for sign in (1.0, -1.0)]


def desired_clearance(problem: DesignProblem) -> float:
    """The least clearance [m] of the desired chain (every link at full insertion)."""
    if not problem.obstacles:
        return math.inf
    c = obstacle_clearances(problem.desired.points, problem.tentacle.radius, problem.obstacles)
    return float(c.min())


def judged(problem: DesignProblem, mu: np.ndarray, B: np.ndarray) -> tuple[float, float, bool]:
    """(full-shape RMS 2-D [m], least clearance [m], admissible) of the inputs re-inserted."""
    shapes = simulate(problem.tentacle, problem.environment, mu, B, problem.obstacles)
    rms = compute_metrics(shapes, problem.desired, problem.tentacle, 0.0).shape_rms
    clearance = min(s.min_clearance for s in shapes)
    within = bool(np.all(np.linalg.norm(B, axis=1) <= problem.max_field * (1 + 1e-9)))
    ok = within and all(s.stable and not s.snap_through for s in shapes) and (
        clearance >= problem.min_clearance)
    return rms, clearance, ok


def case(rng: np.random.Generator, kind: str, n: int) -> tuple[dict[str, Any], DesignProblem]:
    for _ in range(100):
        path = smooth_path(rng, n)
        obstacles = (passage if kind == "passage" else lumen)(rng, np.asarray(path))
        body = {"path": {"points_m": path}, "obstacles": obstacles,
                "tentacle": {"n_segments": n}, "actuation": {"max_field_t": MAX_FIELD},
                "solver": {"seed": 0}}
        try:
            problem = convert.to_problem(DesignRequest.model_validate(body),
                                         max_segments=SETTINGS.max_segments)
        except (ProblemException, ProblemError):
            continue  # the path itself touches: draw again
        if desired_clearance(problem) >= problem.min_clearance + DESIRED_MARGIN:
            return body, problem
    raise RuntimeError(f"no {kind} case with a clear desired path in 100 draws")


def solve(body: dict[str, Any]) -> tuple[DesignProblem, np.ndarray, np.ndarray, float]:
    request = DesignRequest.model_validate(body)
    problem = convert.to_problem(request, max_segments=SETTINGS.max_segments)
    options, _, _ = convert.to_options(request.solver, CAPS)
    t0 = time.perf_counter()
    result = design(problem, options)
    return problem, result.magnetization, result.fields, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=14)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-blind", action="store_true", help="skip the obstacle-blind designs")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)

    print(f"{'case':10}{'n':>3}{'desired clr':>12}{'time':>8}{'RMS':>9}{'clr':>9}{'adm':>5}"
          + ("" if args.no_blind else f"{'blind RMS':>11}{'blind clr':>11}{'adm':>5}"))
    rows = []
    for i in range(args.cases):
        kind = "passage" if i < (args.cases + 1) // 2 else "lumen"
        n = 6 if i % 2 == 0 else 8
        body, problem = case(rng, kind, n)
        _, mu, B, dt = solve(body)
        rms, clr, ok = judged(problem, mu, B)
        line = (f"{kind[:3]} {i:<6}{n:3d}{desired_clearance(problem) * 1e3:10.3f}mm"
                f"{dt:7.1f}s{rms * 1e3:7.3f}mm{clr * 1e3:7.3f}mm{'yes' if ok else 'NO':>5}")
        if not args.no_blind:
            _, mu_b, B_b, _ = solve({**body, "obstacles": []})
            rms_b, clr_b, ok_b = judged(problem, mu_b, B_b)
            line += f"{rms_b * 1e3:9.3f}mm{clr_b * 1e3:9.3f}mm{'yes' if ok_b else 'NO':>5}"
        print(line, flush=True)
        rows.append((ok, rms, dt))

    admissible = [r for r in rows if r[0]]
    print(f"\nadmissible: {len(admissible)} of {len(rows)}; median full-shape RMS (2-D) of the "
          f"admissible: {1e3 * statistics.median([r[1] for r in admissible]):.3f} mm"
          if admissible else f"\nadmissible: 0 of {len(rows)}")
    print(f"median design time {statistics.median([r[2] for r in rows]):.1f} s "
          f"(max {max(r[2] for r in rows):.1f} s)")


if __name__ == "__main__":
    main()
