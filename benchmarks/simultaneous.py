"""The simultaneous reached-shape SCP against the full-space IPOPT and today's one start (a script).

    python benchmarks/simultaneous.py [--sizes 4 6 8] [--problems 8] [--seed 0]

On benchmarks/designs.py's paths (the same generator and seeds, the request's default
chain), in one process and interleaved case by case:

* (a) ``solvers.simultaneous``: the simultaneous (infeasible-start) SCP from the rival's
  start (axial magnets, least-squares fields, the desired shapes), then the Newton polish
  and the forward insertion that checks the branch;
* (b) ``FullSpaceIpopt`` (benchmarks/_fullspace_ipopt.py, banded margin) from the same start,
  its NLP built beforehand; the time is its solver call;
* (a') with ``--after-torque``: today's torque phase of start 0 (as the one-start design
  runs it), then the simultaneous SCP from its design and inserted equilibria;
* (c) today's one-start design (``solvers.design.design`` with the options a worker gets for
  ``solver.starts = 1, compare_baseline: false``, as designs.py's one-start POST), in-process.

Per case: CPU time (process time of the call), iterations (SCP iterations, summed over
(a)'s restarts from the insertion after a branch mismatch; IPOPT's), the judged error
(designs.judge: the forward insertion of the returned (mu, B), full-shape RMS), admissible
(stable, snap-free, within the field limit), and whether (a)'s insertion reached the
equilibria it found. Medians and ratios per size (the medians of each column apart), how
many of (a)'s designs are within 0.01 mm of (c)'s and (b)'s or better, how many needed a
restart, and Clarabel's share of (a)'s CPU time; the load average is printed.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
from _fullspace_ipopt import FullSpaceIpopt  # benchmarks/, the script's folder
from _paths import smooth_path
from designs import judge

from api_schemas import DesignRequest
from service import convert
from solvers.design import design
from solvers.model import axial_magnetization
from solvers.simultaneous import SimultaneousOptions, SimultaneousProblem


def today(body: dict) -> tuple[float, np.ndarray, np.ndarray, int]:
    """(c): one-start design as a worker runs it: (CPU [s], mu, B, SCP iterations)."""
    one = {**body, "solver": {**body["solver"], "starts": 1}, "compare_baseline": False}
    request = DesignRequest.model_validate(one)
    caps = convert.SolverCaps(max_starts=64, max_iterations=10_000, max_time_limit_s=3600.0)
    problem = convert.to_problem(request, max_segments=64)
    options, _, _ = convert.to_options(request.solver, caps)
    c0 = time.process_time()
    res = design(problem, options)
    return time.process_time() - c0, np.asarray(res.magnetization), np.asarray(res.fields), \
        int(res.iterations)


def simultaneous(problem, opts: SimultaneousOptions):
    """(a): (CPU [s] of solve + verify, outcome)."""
    c0 = time.process_time()
    sim = SimultaneousProblem(problem, opts)
    x0, th0 = sim.start()
    out = sim.run(x0, th0)
    return time.process_time() - c0, out


def after_torque(body: dict, opts: SimultaneousOptions):
    """(a'): today's torque phase of start 0 exactly as the one-start design runs it (the
    coarse chain first where the design cascades, then moved to the problem's chain and
    inserted), then the simultaneous SCP from that design and its inserted equilibria (a
    feasible start). (CPU [s] of both, outcome, the torque phase's share [s])."""
    from solvers.design import _Design
    from solvers.problem import at_resolution

    one = {**body, "solver": {**body["solver"], "starts": 1}, "compare_baseline": False}
    request = DesignRequest.model_validate(one)
    caps = convert.SolverCaps(max_starts=64, max_iterations=10_000, max_time_limit_s=3600.0)
    problem = convert.to_problem(request, max_segments=64)
    options, _, _ = convert.to_options(request.solver, caps)
    c0 = time.process_time()
    options = options.resolved(problem.tentacle.n_links)
    L = problem.tentacle.links_per_segment
    t0 = time.perf_counter()
    coarse_problem = at_resolution(problem, 1) if (options.cascade and L > 1) else problem
    coarse = _Design(coarse_problem, options, t0)
    job = coarse if coarse_problem is problem else _Design(problem, options, t0)
    free = np.ones(problem.tentacle.n_segments)
    free[0] = 0.0
    mu0 = axial_magnetization(problem.tentacle, problem.environment)
    run = job.move(coarse.torque_phase("start 1", 1, mu0, free))
    t_torque = time.process_time() - c0
    sim = SimultaneousProblem(problem, opts)
    states = run.evaluation.states or ()
    out = sim.run(run.x, [st.equilibrium.theta for st in states])
    return time.process_time() - c0, out, t_torque


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[4, 6, 8])
    ap.add_argument("--problems", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip-today", action="store_true", help="leave (c) out (quick runs)")
    ap.add_argument("--after-torque", action="store_true",
                    help="also (a'): the simultaneous SCP from today's torque phase")
    args = ap.parse_args()
    import casadi as ca

    opts = SimultaneousOptions()
    print(f"load average at start: {os.getloadavg()}")
    rows = []
    for n in args.sizes:
        rng = np.random.default_rng(args.seed + 1000 * n)
        paths = [smooth_path(rng, n) for _ in range(args.problems + 1)]
        warm = {"path": {"points_m": paths[-1]}, "tentacle": {"n_segments": n},
                "solver": {"seed": 99}}
        wp = convert.to_problem(DesignRequest.model_validate(warm), max_segments=64)
        simultaneous(wp, opts)  # compiled kernels, imports
        if not args.skip_today:
            today(warm)  # this size's compiled subproblems
        for i, path in enumerate(paths[:-1]):
            body = {"path": {"points_m": path}, "tentacle": {"n_segments": n},
                    "solver": {"seed": args.seed}}
            problem = convert.to_problem(DesignRequest.model_validate(body), max_segments=64)
            t_a, out = simultaneous(problem, opts)
            j_a = judge(problem, out.mu, out.B)
            if args.after_torque:
                t_t, out_t, t_tq = after_torque(body, opts)
                row_t = (t_t, out_t.iterations, judge(problem, out_t.mu, out_t.B),
                         out_t.reached, t_tq)
            fs = FullSpaceIpopt(problem, ca, "banded")
            mu0 = axial_magnetization(problem.tentacle, problem.environment)
            c0 = time.process_time()
            _, mu_b, B_b, status_b = fs.solve(mu0)
            t_b = time.process_time() - c0
            j_b = judge(problem, mu_b, B_b)
            row = {"n": n, "i": i, "a": (t_a, out.iterations, j_a, out.reached, out.status,
                                         out.branch_gap, out.solve_time, out.runs),
                   "b": (t_b, fs.iterations, j_b, status_b)}
            if not args.skip_today:
                t_c, mu_c, B_c, it_c = today(body)
                row["c"] = (t_c, it_c, judge(problem, mu_c, B_c))
            if args.after_torque:
                row["t"] = row_t
            rows.append(row)
            a, b = row["a"], row["b"]
            text = (f"n = {n} path {i}: (a) {a[0] * 1e3:6.0f} ms {a[1]:3d} it "
                    f"{a[2].rms * 1e3:7.4f} mm bad {a[2].bad} reached {a[3]} ({a[4]}, "
                    f"{a[7]} run(s), Clarabel {a[6] * 1e3:.0f} ms) | "
                    f"(b) {b[0] * 1e3:6.0f} ms {b[1]:3d} it "
                    f"{b[2].rms * 1e3:7.4f} mm bad {b[2].bad}")
            if "c" in row:
                c = row["c"]
                text += f" | (c) {c[0] * 1e3:6.0f} ms {c[1]:3d} it {c[2].rms * 1e3:7.4f} mm " \
                        f"bad {c[2].bad}"
            if "t" in row:
                t = row["t"]
                text += (f" | (a') {t[0] * 1e3:6.0f} ms (torque {t[4] * 1e3:.0f}) {t[1]:3d} it "
                         f"{t[2].rms * 1e3:7.4f} mm bad {t[2].bad} reached {t[3]}")
            print(text, flush=True)
    med = statistics.median
    print()
    print(f"load average at end: {os.getloadavg()}")
    print(f"{'n':>3} {'(a) CPU':>9} {'(b) CPU':>9} {'(c) CPU':>9} {'a/b':>6} {'a/c':>6} "
          f"{'it a/b/c':>13} {'RMS a':>8} {'RMS b':>8} {'RMS c':>8} {'adm a/b/c':>10} "
          f"{'reached':>8} {'a<=c+0.01':>10} {'a<=b+0.01':>10} {'restarted':>9} {'Clarabel':>9}")
    for n in args.sizes:
        rs = [r for r in rows if r["n"] == n]
        k = len(rs)
        ta = med(r["a"][0] for r in rs)
        tb = med(r["b"][0] for r in rs)
        has_c = all("c" in r for r in rs)
        tc = med(r["c"][0] for r in rs) if has_c else math_nan()
        its = (f"{med(r['a'][1] for r in rs):.0f}/{med(r['b'][1] for r in rs):.0f}/"
               + (f"{med(r['c'][1] for r in rs):.0f}" if has_c else "-"))
        rms_c = med(r["c"][2].rms for r in rs) * 1e3 if has_c else math_nan()
        adm = (f"{sum(r['a'][2].key[0] == 0 for r in rs)}/{sum(r['b'][2].key[0] == 0 for r in rs)}"
               f"/{sum(r['c'][2].key[0] == 0 for r in rs) if has_c else '-'}")
        vs_c = sum(r["a"][2].rms <= r["c"][2].rms + 1e-5 for r in rs) if has_c else "-"
        vs_b = sum(r["a"][2].rms <= r["b"][2].rms + 1e-5 for r in rs)
        print(f"{n:>3} {ta * 1e3:>7.1f}ms {tb * 1e3:>7.1f}ms {tc * 1e3:>7.1f}ms {ta / tb:>6.2f} "
              f"{ta / tc:>6.2f} {its:>13} {med(r['a'][2].rms for r in rs) * 1e3:>6.4f} "
              f"{med(r['b'][2].rms for r in rs) * 1e3:>6.4f} {rms_c:>6.4f} {adm:>10} "
              f"{sum(bool(r['a'][3]) for r in rs):>5}/{k} {vs_c!s:>7}/{k} {vs_b:>7}/{k}"
              f" {sum(r['a'][7] > 1 for r in rs):>6}/{k}"
              f" {sum(r['a'][6] for r in rs) / sum(r['a'][0] for r in rs):>8.0%}")
        if all("t" in r for r in rs) and has_c:
            tt = med(r["t"][0] for r in rs)
            rms_t = med(r["t"][2].rms for r in rs) * 1e3
            print(f"    (a') torque phase + simultaneous: {tt * 1e3:.1f} ms CPU "
                  f"({tt / tc:.2f}x c), {med(r['t'][1] for r in rs):.0f} it, RMS {rms_t:.4f}"
                  f" mm, adm {sum(r['t'][2].key[0] == 0 for r in rs)}/{k}, reached "
                  f"{sum(bool(r['t'][3]) for r in rs)}/{k}, within 0.01 mm of c "
                  f"{sum(r['t'][2].rms <= r['c'][2].rms + 1e-5 for r in rs)}/{k}")


def math_nan() -> float:
    return float("nan")


if __name__ == "__main__":
    main()
