"""Where a design POST's wall time goes outside the design itself (a script).

    python benchmarks/post_stages.py [--sizes 4 6] [--problems 6] [--starts 1]

The service runs in this process (``fastapi.testclient``, the real app with one worker
process, its store in a temporary folder), so the adapter's steps can be timed one by one:
each is wrapped with a timer before the app starts. For every size, after the warm-up, it
POSTs ``--problems`` smooth paths (benchmarks/_paths.py, the paths of
``benchmarks/designs.py`` for seed 0) with ``solver.starts = --starts`` and
``compare_baseline: false`` and prints the medians of:

* the POST (request to response) and the design as the worker timed it
  (``diagnostics.solve_time_s``); "outside" is their difference;
* the adapter's steps: ``convert.canonical_request``, the store lookup
  (``Runtime.find_answer``), ``convert.to_problem``, the pool round trip (``pool.run`` less
  the design), ``convert.to_design_response`` and ``store.put``; "rest" is what "outside"
  leaves (HTTP, request validation, routing, thread hand-offs);
* the pool's round trip on a no-op call (dispatch, pickling, the worker's wake-up).

Wall clock on a shared machine: medians, and compare within one run.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import functools
import os
import statistics
import tempfile
import time
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
from _paths import smooth_path  # benchmarks/, the script's folder

_times: dict[str, list[float]] = collections.defaultdict(list)


def _timed(owner: Any, name: str, label: str) -> None:
    f = getattr(owner, name)
    if asyncio.iscoroutinefunction(f):
        @functools.wraps(f)
        async def wrapper(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return await f(*args, **kwargs)
            finally:
                _times[label].append(time.perf_counter() - t0)
    else:
        @functools.wraps(f)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return f(*args, **kwargs)
            finally:
                _times[label].append(time.perf_counter() - t0)
    setattr(owner, name, wrapper)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[4, 6])
    ap.add_argument("--problems", type=int, default=6)
    ap.add_argument("--starts", type=int, default=1)
    args = ap.parse_args()

    from fastapi.testclient import TestClient

    from service import convert, pool, runtime, store
    from service.app import create_app
    from service.settings import Settings

    _timed(convert, "canonical_request", "canonical_request")
    _timed(runtime.Runtime, "find_answer", "find_answer")
    _timed(convert, "to_problem", "to_problem")
    _timed(pool.WorkerPool, "run", "pool.run")
    _timed(convert, "to_design_response", "to_design_response")
    for cls in vars(store).values():  # every store class the settings may open
        if isinstance(cls, type) and callable(getattr(cls, "put", None)) and cls.__module__ \
                == store.__name__:
            _timed(cls, "put", "store.put")

    tmp = tempfile.mkdtemp(prefix="tentacle-stages-")
    settings = Settings(workers=1, db_path=os.path.join(tmp, "designs.sqlite3"),
                        warm_segments=tuple(args.sizes))
    app = create_app(settings)
    med = statistics.median
    with TestClient(app) as client:
        while client.get("/readyz").status_code != 200:
            time.sleep(0.5)
        for n in args.sizes:
            rng = np.random.default_rng(1000 * n)
            paths = [smooth_path(rng, n) for _ in range(args.problems + 1)]

            def body(path: list[list[float]], n: int = n) -> dict[str, Any]:
                return {"path": {"points_m": path}, "tentacle": {"n_segments": n},
                        "solver": {"starts": args.starts, "seed": 0},
                        "compare_baseline": False}

            client.post("/v1/designs", json=body(paths[-1]))  # warm-up of this size
            _times.clear()
            posts, solves = [], []
            for path in paths[:-1]:
                t0 = time.perf_counter()
                r = client.post("/v1/designs", json=body(path))
                posts.append(time.perf_counter() - t0)
                r.raise_for_status()
                solves.append(float(r.json()["diagnostics"]["solve_time_s"]))
            outside = [p - s for p, s in zip(posts, solves, strict=True)]
            trip = [t - s for t, s in zip(_times["pool.run"], solves, strict=True)]
            steps = {k: med(v) for k, v in _times.items() if k != "pool.run"}
            steps["pool round trip"] = med(trip)
            print(f"n = {n}, {args.starts} start(s), {len(posts)} POSTs: POST "
                  f"{med(posts) * 1e3:.1f} ms, design {med(solves) * 1e3:.1f} ms, outside "
                  f"{med(outside) * 1e3:.1f} ms")
            for k, v in steps.items():
                print(f"  {k:>20}: {v * 1e3:7.1f} ms")
            print(f"  {'rest':>20}: {(med(outside) - sum(steps.values())) * 1e3:7.1f} ms")

        async def noop_trips() -> list[float]:
            out = []
            for _ in range(20):
                t0 = time.perf_counter()
                await app.state.runtime.pool.run(pool._noop, timeout_s=60.0)
                out.append(time.perf_counter() - t0)
            return out

        trips = client.portal.call(noop_trips)
        print(f"pool round trip of a no-op: {med(trips) * 1e3:.1f} ms median, "
              f"{min(trips) * 1e3:.1f} ms min")


if __name__ == "__main__":
    main()
