"""The service at scale (issue 11): sweep throughput, job polling latency, killed workers.

    python benchmarks/scale.py [--items 100] [--workers 2]

1. **Back to back**: the sweep's designs solved one after the other in this process, exactly
   as a worker solves them (``service.convert`` then ``service._worker.run_design``).
2. **Sweep**: the same designs as ``POST /v1/sweeps`` to ``python -m service --workers W``
   (its own process, a fresh SQLite file), timed by the service's clock from acceptance to
   the last item. Target: sweep time <= 1.2 x back-to-back time / W. Beside it, the same
   designs on a bare process pool of W (no service): what the machine's cores deliver, so
   the service's own cost is the ratio of the two. The three runs are interleaved in
   chunks (``--rounds``), so that the load of other users of a shared machine falls on all.
3. **Polling while saturated**: during a second sweep, ``GET /v1/jobs/{id}`` every 50 ms.
   Target: p99 < 50 ms.
4. **Killed workers**: async jobs while every worker process of the service is killed
   (SIGKILL) once; every job must end succeeded (retried once) or failed with a problem.

Items are scenario A at n = 4 with one start and no baseline comparison (small and fast, so
this runs in minutes); each item has its own ``solver.seed``, which changes the request (no
cache hit) but not the work (start 0 is the axial guess). The machine is shared and noisy:
the table quotes medians and ratios measured in the same run.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from datetime import datetime
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import httpx

from service import _worker, convert

FINAL = ("succeeded", "failed", "cancelled")


def base_request() -> dict[str, Any]:
    request = convert.load_scenario("A").request.model_dump(mode="json")
    request["tentacle"]["n_segments"] = 4
    request["solver"] = {**request["solver"], "starts": 1}
    request["compare_baseline"] = False
    return request


def solve_item(seed: int) -> float:
    """Solve item ``seed`` as a worker does; its time [s]."""
    from api_schemas import DesignRequest

    caps = convert.SolverCaps(max_starts=64, max_iterations=10_000, max_time_limit_s=120.0)
    body = base_request()
    body["solver"]["seed"] = seed
    request = DesignRequest.model_validate(body)
    t0 = time.perf_counter()
    problem = convert.to_problem(request, max_segments=64)
    options, _, _ = convert.to_options(request.solver, caps)
    _worker.run_design(problem, options, False)
    return time.perf_counter() - t0


def back_to_back(seeds: range) -> list[float]:
    """Solve these items in this process, one after another; the time of each [s]."""
    return [solve_item(seed) for seed in seeds]


def bare_pool(pool: Any, seeds: range) -> float:
    """The same items on a bare process pool (no service): what this machine's cores deliver
    in parallel [s]. A shared or throttled machine gives less than ``workers`` times the
    back-to-back speed, and no service can beat its own cores."""
    t0 = time.perf_counter()
    list(pool.map(solve_item, seeds))
    return time.perf_counter() - t0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_service(workers: int, db: Path) -> tuple[subprocess.Popen[bytes], str]:
    port = _free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "service", "--host", "127.0.0.1", "--port", str(port),
         "--db", str(db), "--workers", str(workers), "--log-level", "warning"],
        env={**os.environ, "TENTACLE_MAX_SWEEP_ITEMS": "10000"},
    )
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while True:
        try:
            if httpx.get(f"{base}/readyz", timeout=1).status_code == 200:
                break
        except httpx.TransportError:
            pass
        if time.monotonic() > deadline:
            raise RuntimeError("the service did not start")
        time.sleep(0.1)
    time.sleep(2.0)  # let the worker processes finish importing the solvers
    return proc, base


def _utc(text: str) -> float:
    return datetime.fromisoformat(text.replace("Z", "+00:00")).timestamp()


def sweep(base: str, items: int, *, seed0: int = 0, poll_job_s: float | None = None
          ) -> tuple[float, list[float], dict[str, Any]]:
    """Run a sweep of ``items``; its time [s] by the service's clock (accepted to the last
    item finished), the GET /v1/jobs latencies [s] measured meanwhile, and the result.

    The sweep itself is polled once a second, as a client that backs off would (a poll of
    a 100-item sweep costs the server a few ms: polled often, it would slow what it watches);
    with ``poll_job_s``, one item's job is polled that often to measure the latency.
    """
    request = {"base": base_request(),
               "grid": {"solver.seed": list(range(seed0, seed0 + items))}}
    latencies: list[float] = []
    stop = threading.Event()
    with httpx.Client(base_url=base, timeout=60) as api:
        accepted = api.post("/v1/sweeps", json=request).json()
        first = api.get(accepted["href"]).json()["items"][0]["job_href"]

        def poll_job() -> None:
            with httpx.Client(base_url=base, timeout=10) as poller:
                while not stop.is_set():
                    s = time.perf_counter()
                    poller.get(first).raise_for_status()
                    latencies.append(time.perf_counter() - s)
                    time.sleep(poll_job_s or 0.0)

        thread = threading.Thread(target=poll_job, daemon=True)
        if poll_job_s is not None:
            thread.start()
        while True:
            state = api.get(accepted["href"]).json()
            if state["state"] in FINAL:
                break
            time.sleep(1.0)
        stop.set()
        if poll_job_s is not None:
            thread.join()
    elapsed = max(_utc(i["updated_at"]) for i in
                  (httpx.get(f"{base}{i['job_href']}").json() for i in state["items"]))
    return elapsed - _utc(state["created_at"]), latencies, state


def children(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True,
                         text=True, check=False).stdout
    return [int(p) for p in out.split()]


def killed_workers(base: str, proc: subprocess.Popen[bytes], jobs: int) -> dict[str, int]:
    """Submit jobs, kill every worker process once while they run; count how they end."""
    body = base_request()
    with httpx.Client(base_url=base, timeout=60) as api:
        hrefs = []
        for seed in range(jobs):
            b = {**body, "solver": {**body["solver"], "seed": 10_000 + seed}}
            hrefs.append(api.post("/v1/designs", json=b,
                                  headers={"Prefer": "respond-async"}).json()["href"])
        while not any(api.get(h).json()["state"] == "running" for h in hrefs):
            time.sleep(0.02)
        victims = [p for p in children(proc.pid) if p != proc.pid]
        for pid in victims:
            # the pool's processes (resource trackers ignore SIGKILL-less signals; skip them)
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes()
            if b"multiprocessing.spawn" in cmd or b"spawn_main" in cmd:
                os.kill(pid, signal.SIGKILL)
        outcome: dict[str, int] = {}
        for h in hrefs:
            while (job := api.get(h).json())["state"] not in FINAL:
                time.sleep(0.05)
            key = job["state"] + (" (retried)" if job["attempts"] > 1 else "")
            if job["state"] == "failed" and not job.get("problem"):
                key = "failed without a problem"
            outcome[key] = outcome.get(key, 0) + 1
    return outcome


def main() -> None:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--items", type=int, default=100)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=4,
                        help="interleave the three runs in this many chunks, so that the "
                        "load of other users of a shared machine biases none of them")
    parser.add_argument("--kill-jobs", type=int, default=10)
    args = parser.parse_args()

    times: list[float] = []
    pooled = elapsed = 0.0
    items: list[dict[str, Any]] = []
    chunk = args.items // args.rounds
    context = multiprocessing.get_context("spawn")
    with tempfile.TemporaryDirectory() as tmp, \
            ProcessPoolExecutor(args.workers, mp_context=context) as pool:
        list(pool.map(solve_item, [10**6 + i for i in range(args.workers)]))  # warm up
        proc, base = start_service(args.workers, Path(tmp) / "designs.sqlite3")
        try:
            for r in range(args.rounds):
                seeds = range(r * chunk, (r + 1) * chunk)
                print(f"round {r + 1}/{args.rounds}: {chunk} designs back to back, on a bare "
                      f"pool of {args.workers}, as a sweep ...", flush=True)
                times += back_to_back(seeds)
                pooled += bare_pool(pool, seeds)
                took, _, state = sweep(base, chunk, seed0=seeds.start)
                elapsed += took
                items += state["items"]
            print("polling a job while the workers are saturated ...", flush=True)
            _, latencies, _ = sweep(base, 10 * args.workers, seed0=10**5, poll_job_s=0.05)
            print("killing the workers under load ...", flush=True)
            outcome = killed_workers(base, proc, args.kill_jobs)
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=60)
    n = chunk * args.rounds
    sequential = sum(times)
    ideal = sequential / args.workers
    ms = sorted(1e3 * x for x in latencies)
    p99 = ms[min(len(ms) - 1, int(0.99 * len(ms)))] if ms else float("nan")
    succeeded = sum(i["state"] == "succeeded" for i in items)
    print()
    print("| measure | value | target |")
    print("|---|---:|---|")
    print(f"| design, back to back: median | {1e3 * statistics.median(times):.0f} ms | |")
    print(f"| {n} designs back to back | {sequential:.1f} s | |")
    print(f"| the same on a bare pool of {args.workers}, no service | {pooled:.1f} s "
          f"(speed-up {sequential / pooled:.2f} of {args.workers}) | |")
    print(f"| the same as sweeps, {args.workers} workers | {elapsed:.1f} s "
          f"({succeeded}/{n} succeeded) | |")
    print(f"| sweep / (back to back / workers) | {elapsed / ideal:.2f} | <= 1.2 |")
    print(f"| sweep / bare pool (the service's own cost) | {elapsed / pooled:.2f} | |")
    print(f"| GET /v1/jobs/{{id}} while saturated: median | {statistics.median(ms):.1f} ms "
          f"({len(ms)} requests) | |")
    print(f"| GET /v1/jobs/{{id}} while saturated: p99 | {p99:.1f} ms | < 50 ms |")
    print(f"| {args.kill_jobs} jobs, every worker killed once | "
          + ", ".join(f"{n} {k}" for k, n in sorted(outcome.items())) + " | none lost |")


if __name__ == "__main__":
    main()
