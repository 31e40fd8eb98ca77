"""The S-curve of issue 17 over solver seeds: is the answer the same whatever the seed?

Runs the request tests/data/s_curve.json (a 5-segment S-curve past one obstacle, 2 starts)
in this process for each seed and prints the selected candidate, its full-shape RMS (2-D),
its faulty steps, whether it is admissible, the status and the wall time, then the spread
of the RMS over the seeds (the target: within 0.1 mm).

``--compare`` runs every seed twice in the same process: "before", the engine without the
relaxation's start (solvers/starts.py with RELAXATION_START_MAX_SEGMENTS = 0: the request's
starts only, as before the change), and "after", the default (the relaxation's start added
when no candidate follows the path). ``--peers`` then measures what
the change does to other designs: the built-in scenarios and ``--paths`` smooth paths
(benchmarks/_paths.py) of each of ``--sizes`` segments (the default request: 4 starts,
seed 0, the default tentacle; a scenario has its own settings); per problem both engines
in the same process, in alternating order, after one warm-up design of each size (the
subproblems compile then).
It prints each design's full-shape RMS, admissibility and CPU time, then the medians and
the median of the per-problem CPU-time ratios (after / before).

    python benchmarks/s_curve_seeds.py [--seeds 0-9] [--request FILE] [--starts N]
                                       [--compare] [--peers] [--paths 3] [--sizes 4 5 6 8]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from _paths import smooth_path  # benchmarks/, the script's folder

from api_schemas import DesignRequest
from service import convert
from solvers import design, starts
from tentacle_cli._local import _NO_CAPS

HERE = Path(__file__).resolve().parent
DEFAULT = HERE.parent / "tests" / "data" / "s_curve.json"


@contextlib.contextmanager
def engine(name: str) -> Iterator[None]:
    """"after": the default starts; "before": every start after the first random."""
    saved = starts.RELAXATION_START_MAX_SEGMENTS
    if name == "before":
        starts.RELAXATION_START_MAX_SEGMENTS = 0
    try:
        yield
    finally:
        starts.RELAXATION_START_MAX_SEGMENTS = saved


def run(body: dict, seed: int | None = None, n_starts: int | None = None):
    """(result, wall [s], CPU [s]) of the request ``body`` with its seed and starts set."""
    body = json.loads(json.dumps(body))
    if seed is not None:
        body.setdefault("solver", {})["seed"] = seed
    if n_starts is not None:
        body.setdefault("solver", {})["starts"] = n_starts
    request = DesignRequest.model_validate(body)
    problem = convert.to_problem(request, max_segments=64)
    options, _, _ = convert.to_options(request.solver, _NO_CAPS)
    t, c = time.perf_counter(), time.process_time()
    res = design(problem, options)
    return res, time.perf_counter() - t, time.process_time() - c


def seeds_table(body: dict, seeds: range, n_starts: int | None, engines: list[str]) -> None:
    print(f"{'engine':<7} {'seed':>4} {'selected':<38} {'rms mm':>8} {'bad':>3} {'adm':>4} "
          f"{'status':<15} {'s':>6}")
    rms: dict[str, list[float]] = {e: [] for e in engines}
    cpu: dict[str, list[float]] = {e: [] for e in engines}
    for s in seeds:
        for e in engines:
            with engine(e):
                res, wall, used = run(body, s, n_starts)
            cpu[e].append(used)
            best = next(c for c in res.candidates if c.label == res.selected)
            rms[e].append(res.metrics.shape_rms)
            print(f"{e:<7} {s:>4} {res.selected:<38} {res.metrics.shape_rms * 1e3:8.3f} "
                  f"{best.bad_steps:>3} {str(res.assessment.admissible)[0]:>4} "
                  f"{res.status.value:<15} {wall:6.1f}", flush=True)
    for e in engines:
        r = rms[e]
        print(f"{e}: spread of the full-shape RMS over seeds: {(max(r) - min(r)) * 1e3:.3f} mm "
              f"(min {min(r) * 1e3:.3f}, max {max(r) * 1e3:.3f}); median CPU "
              f"{statistics.median(cpu[e]):.2f} s")


def peer_bodies(sizes: list[int], paths: int) -> list[tuple[str, dict]]:
    out = []
    for name in convert.scenario_names():
        out.append((f"scenario {name}",
                    convert.load_scenario(name).request.model_dump(mode="json")))
    for n in sizes:
        rng = np.random.default_rng(1000 * n)  # the same paths in every run
        for i in range(paths):
            out.append((f"smooth n={n} #{i}",
                        {"path": {"points_m": smooth_path(rng, n)},
                         "tentacle": {"n_segments": n}, "solver": {"seed": 0}}))
    return out


def peers(sizes: list[int], paths: int) -> None:
    bodies = peer_bodies(sizes, paths)
    warmed = set()
    for _, body in bodies:  # one design per size first: its subproblems compile then
        n = DesignRequest.model_validate(body).tentacle.n_segments
        if n not in warmed:
            warmed.add(n)
            run(body, n_starts=1)
    print(f"\n{'problem':<16} {'rms before':>10} {'after':>8} {'adm b/a':>8} "
          f"{'cpu b s':>8} {'cpu a s':>8} {'ratio':>6}  selected after")
    rows = []
    for i, (label, body) in enumerate(bodies):
        order = ["before", "after"] if i % 2 == 0 else ["after", "before"]
        got = {}
        for e in order:
            with engine(e):
                got[e] = run(body)
        (rb, _, cb), (ra, _, ca) = got["before"], got["after"]
        rows.append((rb.metrics.shape_rms, ra.metrics.shape_rms, cb, ca,
                     rb.assessment.admissible, ra.assessment.admissible))
        print(f"{label:<16} {rb.metrics.shape_rms * 1e3:10.3f} {ra.metrics.shape_rms * 1e3:8.3f} "
              f"{str(rb.assessment.admissible)[0]:>4}/{str(ra.assessment.admissible)[0]:<3} "
              f"{cb:8.2f} {ca:8.2f} {ca / cb:6.2f}  {ra.selected}", flush=True)
    med = statistics.median
    b, a = [r[0] for r in rows], [r[1] for r in rows]
    better = sum(y < x - 1e-5 for x, y in zip(b, a, strict=True))
    worse = sum(y > x + 1e-5 for x, y in zip(b, a, strict=True))
    print(f"median full-shape RMS: before {med(b) * 1e3:.3f} mm, after {med(a) * 1e3:.3f} mm; "
          f"after better by > 0.01 um in {better}, worse in {worse} of {len(rows)}; "
          f"admissible {sum(r[4] for r in rows)} -> {sum(r[5] for r in rows)}")
    print(f"median CPU time: before {med([r[2] for r in rows]):.2f} s, after "
          f"{med([r[3] for r in rows]):.2f} s; median ratio after/before "
          f"{med([r[3] / r[2] for r in rows]):.3f}, total "
          f"{sum(r[3] for r in rows) / sum(r[2] for r in rows):.3f}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="0-9")
    ap.add_argument("--request", default=str(DEFAULT))
    ap.add_argument("--starts", type=int, default=None, help="override the request's starts")
    ap.add_argument("--compare", action="store_true", help="also the engine before the change")
    ap.add_argument("--peers", action="store_true", help="scenarios and smooth paths too")
    ap.add_argument("--paths", type=int, default=3)
    ap.add_argument("--sizes", type=int, nargs="+", default=[4, 5, 6, 8])
    a = ap.parse_args()
    lo, _, hi = a.seeds.partition("-")
    body = json.loads(Path(a.request).read_text())
    engines = ["before", "after"] if a.compare else ["after"]
    seeds_table(body, range(int(lo), int(hi or lo) + 1), a.starts, engines)
    if a.peers:
        peers(a.sizes, a.paths)


if __name__ == "__main__":
    main()
