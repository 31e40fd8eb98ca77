"""Does a cancel cost the other solves in flight anything? (issue 17, isolation)

    python benchmarks/isolation.py [--repeats 2] [--methods spawn,forkserver] [--run-s 0.5]

On a :class:`service.pool.WorkerPool` of five workers, exactly as the service runs designs
(``service.convert`` then ``service._worker.run_design`` in the pool), the time from
submitting four designs at once to the last one's result:

- **alone**: nothing else runs;
- **5th ends**: a fifth design (on the fifth worker) runs five times one after the other,
  each stopping at its own time limit of ``--run-s`` [s]: no process is killed;
- **5th cancelled**: the same fifth design five times, each cancelled ``--run-s`` after it
  started in its process (its process is killed; the next one runs in the fresh process
  that replaced it).

Targets: cancelled / alone <= 1.2 (the issue's), and no design of the four interrupted
(before issue 17 each cancel restarted every worker, and all four started again). The
fifth design takes CPU whether it is cancelled or not, which the four share on a machine
with fewer cores than workers; cancelled / ends is what the cancelling itself costs (the
kill, and the start of a replacement process: imports and kernels, which the
``forkserver`` start method does once, in the fork server). Runs are interleaved (alone,
ends, cancelled, alone, ...) so that the load of other users of a shared machine falls on
all three; medians.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import os
import statistics
import time
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from api_schemas import DesignRequest
from service import _worker, convert
from service.pool import Cancelled, WorkerLost, WorkerPool

_CAPS = convert.SolverCaps(max_starts=64, max_iterations=10_000, max_time_limit_s=120.0)


def design_job(n_segments: int, starts: int, seed: int, time_limit_s: float = 100.0
               ) -> tuple[Any, Any]:
    """(problem, options) of a gravity-loaded arc, as the service converts a request."""
    radius = 0.15  # [m]
    arc = [[radius - radius * math.cos(s / radius), -radius * math.sin(s / radius)]
           for s in (0.002 * i for i in range(51))]
    body = DesignRequest.model_validate({
        "path": {"points_m": arc}, "tentacle": {"n_segments": n_segments},
        "solver": {"starts": starts, "seed": seed, "time_limit_s": time_limit_s},
        "compare_baseline": False,
    })
    problem = convert.to_problem(body, max_segments=64, max_links=8192)
    options, _, _ = convert.to_options(body.solver, _CAPS)
    return problem, options


def victim_design(problem: Any, options: Any, *, progress: Any) -> Any:
    """A design that says at once that it runs (so it is stopped a known time into it)."""
    progress(0.0)
    return _worker.run_design(problem, options, False, progress=progress)


async def four_designs(pool: WorkerPool, jobs: list[tuple[Any, Any]], *, fifth: str,
                       run_s: float) -> tuple[float, int]:
    """Seconds from submitting the four designs to their last result, while a fifth design
    runs five times one after the other (``fifth``: ``"none"``; ``"ends"``, stopping at its
    own time limit of ``run_s``; ``"cancel"``, cancelled ``run_s`` after its start); and how
    many of the four failed (were interrupted)."""
    t0 = time.perf_counter()
    done_at: list[float] = []
    designs = [asyncio.create_task(pool.run(_worker.run_design, p, o, False)) for p, o in jobs]
    for task in designs:
        task.add_done_callback(lambda _: done_at.append(time.perf_counter()))
    for _ in range(0 if fifth == "none" else 5):
        if fifth == "ends":
            await pool.run(victim_design, *design_job(6, 64, 99, time_limit_s=run_s),
                           progress=lambda _: None)
            continue
        started, stop = asyncio.Event(), asyncio.Event()
        call = asyncio.create_task(pool.run(
            victim_design, *design_job(6, 64, 99), progress=lambda _, s=started: s.set(),
            cancel=stop))
        await asyncio.wait_for(started.wait(), timeout=120.0)
        await asyncio.sleep(run_s)
        stop.set()
        with contextlib.suppress(Cancelled):
            await call
    failed = 0
    for outcome in await asyncio.gather(*designs, return_exceptions=True):
        if isinstance(outcome, WorkerLost):
            failed += 1
        elif isinstance(outcome, BaseException):
            raise outcome
    return max(done_at) - t0, failed


SCENARIOS = ("none", "ends", "cancel")


async def measure(method: str, repeats: int, run_s: float) -> dict[str, Any]:
    pool = WorkerPool(workers=5, max_queue=0, start_method=method)
    t_start = time.perf_counter()
    pool.start()
    jobs = [design_job(5, 4, seed) for seed in range(4)]
    try:
        await asyncio.gather(*(pool.run(math.sqrt, 1.0) for _ in range(5)))  # all warm
        ready_s = time.perf_counter() - t_start
        times: dict[str, list[float]] = {k: [] for k in SCENARIOS}
        interrupted = 0
        for _ in range(repeats):
            for fifth in SCENARIOS:  # interleaved: the machine's load falls on all three
                t, failed = await four_designs(pool, jobs, fifth=fifth, run_s=run_s)
                times[fifth].append(t)
                interrupted += failed
        return {"method": method, "ready_s": ready_s, "times": times,
                "interrupted": interrupted, "restarts": pool.restarts}
    finally:
        pool.shutdown(kill=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--methods", default="spawn,forkserver")
    parser.add_argument("--run-s", type=float, default=0.5,
                        help="seconds each run of the fifth design lasts [s]")
    args = parser.parse_args()
    rows = [asyncio.run(measure(m, args.repeats, args.run_s)) for m in args.methods.split(",")]
    print(f"\n4 designs (n=5, 4 starts) on a pool of 5 workers; a fifth design run 5 times for "
          f"{args.run_s:g} s each; {args.repeats} runs of each, medians [s]; "
          f"{os.cpu_count()} CPUs")
    print(f"{'start method':>13} {'ready':>6} {'alone':>7} {'5th ends':>9} {'5th cancelled':>14}"
          f" {'cancelled/alone':>16} {'cancelled/ends':>15} {'interrupted':>12} "
          f"{'restarts':>9}")
    for r in rows:
        a, e, c = (statistics.median(r["times"][k]) for k in SCENARIOS)
        print(f"{r['method']:>13} {r['ready_s']:>6.1f} {a:>7.2f} {e:>9.2f} {c:>14.2f} "
              f"{c / a:>16.2f} {c / e:>15.2f} {r['interrupted']:>12d} {r['restarts']:>9d}")
    print("target: cancelled/alone <= 1.2; interrupted must be 0 (restarts: one per cancel)")
    print("5th ends: the fifth stops at its own time limit (no process killed), the CPU the")
    print("cancelled one takes without the cost of stopping it: cancelled/ends is that cost")
    for r in rows:
        print(f"  {r['method']}: " + "; ".join(
            f"{k} {[round(x, 2) for x in r['times'][k]]}" for k in SCENARIOS))


if __name__ == "__main__":
    main()
