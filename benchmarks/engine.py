"""The engine alone: whole designs in-process, this checkout against another (a script).

    python benchmarks/engine.py [--peer /work/main] [--sizes 4 6 8 16 32] [--per 3 3 3 1 1]
                                [--passages 2] [--starts 1]

Every case is a request as the service receives it (``service.convert``: the request's
problem and the options a worker gets, default solver settings), designed by
``solvers.design.design`` in this process; with ``--peer DIR`` the same cases are designed,
in the same run and interleaved case by case, by a child process whose PYTHONPATH is DIR
(another checkout's engine). Every design is judged by the forward simulation of the inputs
it returned (this checkout's ``simulate``, the same judge for both): the full-shape RMS
(2-D), and admissibility (stable, no snap-through, clear of the obstacles by the required
clearance, |B| <= B_max). Cases: smooth paths (benchmarks/_paths.py) of the given sizes,
and ``--passages`` passage and lumen cases of n = 6 (benchmarks/passages.py's generators);
``--starts k`` makes every case a k-start design without the tip-driven comparison (as
``benchmarks/designs.py``'s one-start POSTs: ``solver.starts = k``, ``compare_baseline:
false``); ``--exact-curvature MODE`` runs this checkout's planar full-space phase with the
exact-curvature model (solvers/curvature.py; off by default), ``--track-continuation``
with its untrackable trials followed by the Euler-Newton continuation (fullspace.py's
TRACK_CONTINUATION; off by default); the summary adds the iterations of all cases and
how many designs moved by more than 0.01 mm. Times are the design call
only (the subproblems of each size are compiled by a warm-up design first), wall clock and
CPU time of the process; the machine is shared (the wall
clock of a loaded machine is several times the CPU time, and time limits act on the wall
clock): medians, and CPU-time ratios measured in the same run.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
from _paths import smooth_path  # benchmarks/, the script's folder

from api_schemas import DesignRequest
from service import convert


def cases(sizes: list[int], per: list[int], passages: int) -> list[dict[str, Any]]:
    out = []
    for n, count in zip(sizes, per, strict=True):
        rng = np.random.default_rng(7000 + n)
        for i in range(count):
            out.append({"name": f"smooth n={n} #{i}",
                        "body": {"path": {"points_m": smooth_path(rng, n)},
                                 "tentacle": {"n_segments": n}, "solver": {"seed": 0}}})
    if passages:
        import passages as pg  # benchmarks/passages.py

        rng = np.random.default_rng(17)
        for i in range(passages):
            for kind in ("passage", "lumen"):
                body, _ = pg.case(rng, kind, 6)
                out.append({"name": f"{kind} n=6 #{i}", "body": body})
    return out


def solve(body: dict[str, Any], overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """One design as a worker makes it; its inputs, wall and CPU time."""
    from dataclasses import replace

    from solvers.design import design

    request = DesignRequest.model_validate(body)
    caps = convert.SolverCaps(max_starts=64, max_iterations=10_000, max_time_limit_s=3600.0)
    problem = convert.to_problem(request, max_segments=64)
    options, _, _ = convert.to_options(request.solver, caps)
    if overrides:
        options = replace(options, **overrides)
    t0, c0 = time.perf_counter(), time.process_time()
    result = design(problem, options)
    elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"time": elapsed, "cpu": cpu, "mu": np.asarray(result.magnetization).tolist(),
            "B": np.asarray(result.fields).tolist(), "status": str(result.status),
            "iterations": result.iterations}


def judge(body: dict[str, Any], mu: list, B: list) -> tuple[float, bool]:
    from solvers.forward import simulate
    from solvers.metrics import compute_metrics

    problem = convert.to_problem(DesignRequest.model_validate(body), max_segments=64)
    mu_a, B_a = np.asarray(mu), np.asarray(B)
    shapes = simulate(problem.tentacle, problem.environment, mu_a, B_a, problem.obstacles)
    rms = compute_metrics(shapes, problem.desired, problem.tentacle, 0.0).shape_rms
    within = bool(np.all(np.linalg.norm(B_a, axis=1) <= problem.max_field * (1 + 1e-9)))
    clear = min(s.min_clearance for s in shapes) >= problem.min_clearance
    ok = within and clear and all(s.stable and not s.snap_through for s in shapes)
    return rms, ok


def child() -> None:
    """Serve designs over stdin/stdout, one JSON line each (the peer's engine)."""
    for line in sys.stdin:
        body = json.loads(line)
        print(json.dumps(solve(body)), flush=True)


def warm(body: dict[str, Any]) -> dict[str, Any]:
    return {**body, "solver": {"starts": 1, "seed": 99}, "compare_baseline": False}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--peer", default=None, help="another checkout whose engine to compare")
    ap.add_argument("--sizes", type=int, nargs="+", default=[4, 6, 8, 16, 32])
    ap.add_argument("--per", type=int, nargs="+", default=[3, 3, 3, 1, 1])
    ap.add_argument("--passages", type=int, default=1)
    ap.add_argument("--time-limit", type=float, default=None,
                    help="solver.time_limit_s of every request [s] (default: the service's); a "
                         "loaded machine's wall clock cuts designs its CPU time would finish")
    ap.add_argument("--nested", action="store_true",
                    help="this checkout with the nested reached-shape phase (full_space off)")
    ap.add_argument("--starts", type=int, default=None,
                    help="every case with this many starts and no tip-driven comparison")
    ap.add_argument("--exact-curvature", choices=["clip", "gn+s+"], default=None,
                    help="this checkout's planar full-space phase with the exact curvature "
                         "model (solvers/curvature.py, off by default): each step's exact "
                         "Hessian clipped to PSD, or Gauss-Newton plus the PSD part of the rest")
    ap.add_argument("--track-continuation", action="store_true",
                    help="this checkout's planar full-space trials that one tangent step cannot "
                         "follow followed by the Euler-Newton continuation (fullspace."
                         "TRACK_CONTINUATION, off by default) instead of the iterate's tangent "
                         "in 2, 4, 8 pieces")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child()
        return
    if args.exact_curvature:
        import solvers.curvature
        import solvers.fullspace

        solvers.fullspace.EXACT_CURVATURE = True
        solvers.curvature.MODE = args.exact_curvature
    if args.track_continuation:
        import solvers.fullspace

        solvers.fullspace.TRACK_CONTINUATION = True
    todo = cases(args.sizes, args.per, args.passages)
    if args.time_limit is not None:
        for c in todo:
            c["body"]["solver"]["time_limit_s"] = args.time_limit
    if args.starts is not None:
        for c in todo:
            c["body"]["solver"]["starts"] = args.starts
            c["body"]["compare_baseline"] = False
    peer = None
    if args.peer:
        env = {**os.environ, "PYTHONPATH": args.peer}
        peer = subprocess.Popen([sys.executable, __file__, "--child"], env=env, text=True,
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE)

    def ask(body: dict[str, Any]) -> dict[str, Any]:
        assert peer is not None and peer.stdin is not None and peer.stdout is not None
        peer.stdin.write(json.dumps(body) + "\n")
        peer.stdin.flush()
        return json.loads(peer.stdout.readline())

    warmed: set[int] = set()
    rows = []
    for c in todo:
        n = c["body"]["tentacle"]["n_segments"]
        key = (n, bool(c["body"].get("obstacles")))
        if key not in warmed:
            warmed.add(key)
            solve(warm(c["body"]))
            if peer:
                ask(warm(c["body"]))
        ours = solve(c["body"], {"full_space": False} if args.nested else None)
        row = {"name": c["name"], "n": n, "ours": ours, "our_judge": judge(c["body"], ours["mu"],
                                                                           ours["B"])}
        if peer:
            theirs = ask(c["body"])
            row["peer"] = theirs
            row["peer_judge"] = judge(c["body"], theirs["mu"], theirs["B"])
        rows.append(row)
        _print_row(row)
    if peer and peer.stdin:
        peer.stdin.close()
        peer.wait(timeout=60)
    _summary(rows, bool(peer))


def _print_row(row: dict[str, Any]) -> None:
    o, (orms, ook) = row["ours"], row["our_judge"]
    text = (f"{row['name']:<18} ours {o['time']:7.3f} s ({o['cpu']:6.3f} cpu) "
            f"{orms * 1e3:8.4f} mm {'adm' if ook else 'NOT'} {o['status']:<14} "
            f"{o['iterations']:4d} it ")
    if "peer" in row:
        p, (prms, pok) = row["peer"], row["peer_judge"]
        text += (f"| peer {p['time']:7.3f} s ({p['cpu']:6.3f} cpu) {prms * 1e3:8.4f} mm "
                 f"{'adm' if pok else 'NOT'} {p['status']:<14} {p['iterations']:4d} it | cpu ratio "
                 f"{o['cpu'] / p['cpu']:5.2f}  d_rms {(orms - prms) * 1e3:+.4f} mm")
    print(text, flush=True)


def _summary(rows: list[dict[str, Any]], with_peer: bool) -> None:
    groups: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        kind = r["name"].split(" #")[0]
        groups.setdefault(kind, []).append(r)
    print("\ncase           | ours median wall / cpu [s] | peer median wall / cpu [s] |"
          " cpu ratio (median) | worse by > 0.01 mm | adm ours/peer")
    for kind, rs in groups.items():
        ot = statistics.median(r["ours"]["time"] for r in rs)
        oc = statistics.median(r["ours"]["cpu"] for r in rs)
        line = f"{kind:<14} | {ot:12.3f} / {oc:11.3f} |"
        if with_peer:
            pt = statistics.median(r["peer"]["time"] for r in rs)
            pc = statistics.median(r["peer"]["cpu"] for r in rs)
            ratio = statistics.median(r["ours"]["cpu"] / r["peer"]["cpu"] for r in rs)
            worse = sum(r["our_judge"][0] > r["peer_judge"][0] + 1e-5 for r in rs)
            adm = (f"{sum(r['our_judge'][1] for r in rs)}/{sum(r['peer_judge'][1] for r in rs)}"
                   f" of {len(rs)}")
            line += f" {pt:12.3f} / {pc:11.3f} | {ratio:18.2f} | {worse:18d} | {adm}"
        print(line)
    if with_peer:
        # the judge's RMS, ours minus the peer's [mm]: how many designs moved, and how far
        d = [(r["our_judge"][0] - r["peer_judge"][0]) * 1e3 for r in rows]
        print(f"\niterations ours / peer (all {len(rows)} cases): "
              f"{sum(r['ours']['iterations'] for r in rows)} / "
              f"{sum(r['peer']['iterations'] for r in rows)}; designs more than 0.01 mm "
              f"worse / closer: {sum(x > 0.01 for x in d)} / {sum(x < -0.01 for x in d)}; "
              f"largest change worse / closer: {max(0.0, *d):.3f} / "
              f"{max(0.0, *(-x for x in d)):.3f} mm")


if __name__ == "__main__":
    main()
