"""Long tentacles (issue 16, n = 16-64): default designs against the paper-objective IPOPT.

    python benchmarks/long_tentacles.py [--sizes 16 32 64] [--problems 3] [--seed 0]
                                        [--time-limit 20]

Needs ``pip install ".[bench]"`` (IPOPT through CasADi). In this process, as a worker solves
a request (``service.convert`` then ``solvers.design.design``), on the paths
benchmarks/designs.py draws for the same size and seed (a path the service refuses, one
that turns back behind the insertion point, is skipped and the next drawn; at n = 16 and
32 none is); the size's subproblem is compiled by a warm-up design first. Per path:

* the default design (4 starts, the request's defaults, ``solver.time_limit_s``): its wall
  clock and its CPU time (process time: what the design costs, whatever the machine's
  load), its status, and its returned inputs forward-simulated;
* the paper-objective IPOPT of benchmarks/designs.py (``Ipopt``), from the same 4 starts,
  the sum of its 4 solver calls (wall), the best of the 4 forward-simulated;
* the tip-driven least-squares design, forward-simulated;
* "as good": the default design reaches a shape at least as good as the better of IPOPT's
  best of 4 and the tip-driven design (admissible steps first, then RMS), as in designs.py.

The table gives medians and the ratios of the default design to IPOPT x4, wall to wall and
CPU to CPU (process time around IPOPT's calls): on a loaded machine the wall clock of both
measures the load as much as the work. No full-space IPOPT here: at n = 32 its
4 starts take minutes (benchmarks/designs.py has it). The machine is shared: ratios within
one run; run it on two code versions at once (PYTHONPATH) to compare them under one load.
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
from designs import Ipopt, judge, starts

from api_schemas import DesignRequest
from service import convert
from solvers.design import design, tip_driven_design
from solvers.errors import ProblemError

CAPS = convert.SolverCaps(max_starts=64, max_iterations=10_000, max_time_limit_s=600.0)


def problems(n: int, count: int, seed: int, time_limit: float) -> list[tuple]:
    """count + 1 valid (request, problem) pairs (the last one for the warm-up)."""
    rng = np.random.default_rng(seed + 1000 * n)
    out: list[tuple] = []
    for _ in range(10 * (count + 1)):
        if len(out) == count + 1:
            break
        body = {"path": {"points_m": smooth_path(rng, n)}, "tentacle": {"n_segments": n},
                "solver": {"seed": seed, "time_limit_s": time_limit}}
        try:
            request = DesignRequest.model_validate(body)
            out.append((request, convert.to_problem(request, max_segments=64)))
        except Exception as exc:  # a path the service refuses: the next one
            print(f"n = {n}: path skipped ({str(exc)[:70]})", flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[16, 32, 64])
    ap.add_argument("--problems", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--time-limit", type=float, default=20.0)
    args = ap.parse_args()
    import casadi as ca

    import solvers

    print(f"solvers from {os.path.dirname(solvers.__file__)}", flush=True)
    med = statistics.median
    rows = []
    for n in args.sizes:
        pairs = problems(n, args.problems, args.seed, args.time_limit)
        request, problem = pairs[-1]
        warm, _, _ = convert.to_options(
            request.solver.model_copy(update={"starts": 1, "max_iterations": 2}), CAPS)
        try:
            design(problem, warm)
        except ProblemError as exc:
            print(f"n = {n}: refused: {exc}", flush=True)
            continue
        res: dict[str, list] = {k: [] for k in ("wall", "cpu", "ip4", "rms", "rms_ip", "rms_tip",
                                                "asgood", "limit", "adm", "ipc4")}
        for i, (request, problem) in enumerate(pairs[:-1]):
            options, _, _ = convert.to_options(request.solver, CAPS)
            t0, c0 = time.perf_counter(), time.process_time()
            result = design(problem, options)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            ours = judge(problem, result.magnetization, result.fields)
            ip = Ipopt(problem, ca)
            times, judged = [], []
            ip_cpu = 0.0
            for mu0, B0 in starts(problem, 4):
                c1 = time.process_time()
                t, mu, B = ip.solve(mu0, B0)
                ip_cpu += time.process_time() - c1
                times.append(t)
                judged.append(judge(problem, mu, B))
            best_ip = min(judged, key=lambda j: j.key)
            tip = judge(problem, *tip_driven_design(problem))
            reference = min([best_ip, tip], key=lambda j: j.key)
            asgood = ours.key <= (reference.key[0], reference.key[1] * 1.0001)
            res["wall"].append(wall)
            res["cpu"].append(cpu)
            res["ip4"].append(sum(times))
            res["ipc4"].append(ip_cpu)
            res["rms"].append(ours.rms)
            res["rms_ip"].append(best_ip.rms)
            res["rms_tip"].append(tip.rms)
            res["asgood"].append(asgood)
            res["limit"].append(result.status.value == "time_limit")
            res["adm"].append(ours.key[0] == 0)
            print(f"n = {n} path {i}: default {wall:.2f} s wall, {cpu:.2f} s CPU, "
                  f"{result.status.value}; IPOPT x4 {sum(times):.2f} s ({ip_cpu:.2f} s CPU); "
                  f"RMS {ours.rms * 1e3:.3f} mm (bad {ours.bad}) vs IPOPT best4 "
                  f"{best_ip.rms * 1e3:.3f} (bad {best_ip.bad}), tip-driven "
                  f"{tip.rms * 1e3:.3f} (bad {tip.bad}); as good {asgood}", flush=True)
        rows.append((n, res))
    print()
    print(f"{'n':>3} {'default wall':>13} {'CPU':>8} {'IPOPT x4':>9} {'CPU':>7} {'wall/x4':>8} "
          f"{'CPU/CPU':>7} {'RMS default':>12} {'IPOPT best4':>12} {'tip LS':>9} {'adm':>5} "
          f"{'as good':>8} {'time_limit':>11}")
    for n, r in rows:
        k = len(r["wall"])
        print(f"{n:>3} {med(r['wall']):>12.2f}s {med(r['cpu']):>7.2f}s {med(r['ip4']):>8.2f}s "
              f"{med(r['ipc4']):>6.2f}s {med(r['wall']) / med(r['ip4']):>8.2f} "
              f"{med(r['cpu']) / med(r['ipc4']):>7.2f} "
              f"{med(r['rms']) * 1e3:>10.3f}mm {med(r['rms_ip']) * 1e3:>10.3f}mm "
              f"{med(r['rms_tip']) * 1e3:>7.3f}mm {sum(r['adm']):>3}/{k} "
              f"{sum(r['asgood']):>6}/{k} {sum(r['limit']):>9}/{k}")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
