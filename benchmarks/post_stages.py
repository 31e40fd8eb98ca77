"""Where a design POST's wall time goes outside the design itself (a script).

    python benchmarks/post_stages.py [--sizes 4 6] [--problems 6] [--starts 1] [--http]

The service runs in this process (the real app with one worker process, its store in a
temporary folder), so the adapter's steps can be timed one by one: each is wrapped with a
timer before the app starts. By default it is driven through ``fastapi.testclient``; with
``--http`` it is served by uvicorn on a loopback port (a thread of this process) and driven
by an httpx client over real HTTP, as ``tentacle serve`` is by benchmarks/designs.py.
For every size, after the warm-up, it POSTs ``--problems`` smooth paths
(benchmarks/_paths.py, the paths of ``benchmarks/designs.py`` for seed 0) with
``solver.starts = --starts`` and ``compare_baseline: false`` and prints the medians of:

* the POST (request to response) and the design as the worker timed it
  (``diagnostics.solve_time_s``); "outside" is their difference;
* the adapter's steps: ``convert.canonical_request``, the store lookup
  (``Runtime.find_answer``), ``convert.to_problem``, the pool round trip (``pool.run`` less
  the design), ``convert.to_design_response`` and ``store.put``; "rest" is what "outside"
  leaves (HTTP, request validation, routing, thread hand-offs); and, apart, the calls of
  ``convert.cache_key`` a POST makes (inside the lookup, or in the rest);
* inside the worker (benchmarks/_stage_probe.py, in place of ``_worker.run_design``): the
  worker's whole call, the SCP runs (``run_scp``), the certificate, the result's assembly
  (``design._result``), what is left of the design ("design, other": starts, phases'
  bookkeeping, insertions outside the SCP) and the result's pickled size and time; the pool
  round trip is then split into the worker's call beyond the design and the transport
  (``pool.run`` less the worker's call);
* the pool's round trip on a no-op call (dispatch, pickling, the worker's wake-up).

Wall clock on a shared machine: medians, and compare within one run.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import functools
import json
import os
import socket
import statistics
import tempfile
import threading
import time
from collections.abc import Iterator
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
from _paths import smooth_path  # benchmarks/, the script's folder

_times: dict[str, list[float]] = collections.defaultdict(list)


_epochs: dict[str, list[tuple[float, float]]] = collections.defaultdict(list)


def _timed(owner: Any, name: str, label: str) -> None:
    f = getattr(owner, name)
    if asyncio.iscoroutinefunction(f):
        @functools.wraps(f)
        async def wrapper(*args: Any, **kwargs: Any) -> Any:
            t0, e0 = time.perf_counter(), time.time()
            try:
                return await f(*args, **kwargs)
            finally:
                _times[label].append(time.perf_counter() - t0)
                _epochs[label].append((e0, time.time()))
    else:
        @functools.wraps(f)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return f(*args, **kwargs)
            finally:
                _times[label].append(time.perf_counter() - t0)
    setattr(owner, name, wrapper)


@contextlib.contextmanager
def _served(app: Any) -> Iterator[Any]:
    """An httpx client of ``app`` served by uvicorn on a free loopback port (this process)."""
    import httpx
    import uvicorn

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port,
                                           log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    while not server.started:
        time.sleep(0.05)
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=120.0) as client:
            yield client
    finally:
        server.should_exit = True
        thread.join(timeout=30)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[4, 6])
    ap.add_argument("--problems", type=int, default=6)
    ap.add_argument("--starts", type=int, default=1)
    ap.add_argument("--http", action="store_true", help="serve over HTTP (uvicorn)")
    args = ap.parse_args()

    import _stage_probe
    from fastapi.testclient import TestClient

    from service import _worker, convert, pool, runtime, store
    from service.app import create_app
    from service.settings import Settings

    _timed(convert, "canonical_request", "canonical_request")
    _timed(runtime.Runtime, "find_answer", "find_answer")
    _timed(convert, "to_problem", "to_problem")
    _timed(pool.WorkerPool, "run", "pool.run")
    _timed(convert, "to_design_response", "to_design_response")
    _timed(convert, "cache_key", "cache_key")  # (counted apart: called inside other steps)
    for cls in vars(store).values():  # every store class the settings may open
        if isinstance(cls, type) and callable(getattr(cls, "put", None)) and cls.__module__ \
                == store.__name__:
            _timed(cls, "put", "store.put")

    tmp = tempfile.mkdtemp(prefix="tentacle-stages-")
    probe = os.path.join(tmp, "worker-stages.jsonl")
    os.environ["TENTACLE_STAGE_PROBE"] = probe  # before the workers start: they inherit it
    _worker.run_design = _stage_probe.run_design  # runtime.py looks it up at each call
    settings = Settings(workers=1, db_path=os.path.join(tmp, "designs.sqlite3"),
                        warm_segments=tuple(args.sizes))
    app = create_app(settings)
    med = statistics.median
    if args.http:
        served: Any = _served(app)
    else:
        served = TestClient(app)
    with served as client:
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
            _epochs.clear()
            with open(probe, "w"):  # emptied: the records of this size's POSTs only
                pass
            posts, solves = [], []
            for path in paths[:-1]:
                t0 = time.perf_counter()
                r = client.post("/v1/designs", json=body(path))
                posts.append(time.perf_counter() - t0)
                r.raise_for_status()
                solves.append(float(r.json()["diagnostics"]["solve_time_s"]))
            outside = [p - s for p, s in zip(posts, solves, strict=True)]
            trip = [t - s for t, s in zip(_times["pool.run"], solves, strict=True)]
            keys = _times.pop("cache_key", [])
            steps = {k: med(v) for k, v in _times.items() if k != "pool.run"}
            with open(probe, encoding="utf-8") as f:
                inside = [json.loads(line) for line in f]
            worker = [r["run_design"] for r in inside]
            steps["pool round trip"] = med(trip)
            transport = [t - w for t, w in zip(_times["pool.run"], worker, strict=True)]
            print(f"n = {n}, {args.starts} start(s), {len(posts)} POSTs: POST "
                  f"{med(posts) * 1e3:.1f} ms, design {med(solves) * 1e3:.1f} ms, outside "
                  f"{med(outside) * 1e3:.1f} ms")
            for k, v in steps.items():
                print(f"  {k:>20}: {v * 1e3:7.1f} ms")
            print(f"  {'rest':>20}: {(med(outside) - sum(steps.values())) * 1e3:7.1f} ms")
            if keys:
                print(f"  convert.cache_key: {len(keys) / len(posts):.0f} call(s) a POST, "
                      f"{med(keys) * 1e3:.2f} ms each (within the steps above or the rest)")
            trips = [(e, r) for e, r in zip(_epochs["pool.run"], inside, strict=True)
                     if "entered" in r]
            print(f"  pool round trip: transport (pool.run less the worker's call) "
                  f"{med(transport) * 1e3:.1f} ms (to the worker "
                  f"{med([r['entered'] - e[0] for e, r in trips]) * 1e3:.1f}, back "
                  f"{med([e[1] - r['left'] for e, r in trips]) * 1e3:.1f} ms), the worker's "
                  f"call beyond the design "
                  f"{med([w - s for w, s in zip(worker, solves, strict=True)]) * 1e3:.1f} ms")
            other = [r["design"] - r.get("run_scp", 0.0) - r.get("certificate", 0.0)
                     - r.get("result assembly", 0.0) for r in inside]
            print(f"  inside the worker: call {med(worker) * 1e3:.1f} ms, design "
                  f"{med([r['design'] for r in inside]) * 1e3:.1f} ms: run_scp "
                  f"{med([r.get('run_scp', 0.0) for r in inside]) * 1e3:.1f}, certificate "
                  f"{med([r.get('certificate', 0.0) for r in inside]) * 1e3:.1f}, result "
                  f"assembly {med([r.get('result assembly', 0.0) for r in inside]) * 1e3:.1f},"
                  f" design, other {med(other) * 1e3:.1f} ms; result pickled "
                  f"{med([r['result_bytes'] for r in inside]) / 1e3:.1f} kB in "
                  f"{med([r['result pickle'] for r in inside]) * 1e3:.2f} ms")

        async def noop_trips() -> list[float]:
            out = []
            for _ in range(20):
                t0 = time.perf_counter()
                await app.state.runtime.pool.run(pool._noop, timeout_s=60.0)
                out.append(time.perf_counter() - t0)
            return out

        if args.http:  # on the server's own loop (the pool's), from this thread
            loop = app.state.runtime.pool._loop
            trips = asyncio.run_coroutine_threadsafe(noop_trips(), loop).result()
        else:
            trips = client.portal.call(noop_trips)
        print(f"pool round trip of a no-op: {med(trips) * 1e3:.1f} ms median, "
              f"{min(trips) * 1e3:.1f} ms min")


if __name__ == "__main__":
    main()
