"""3-D designs as the service runs them, judged by an independent 3-D re-simulation (a script).

    python benchmarks/designs3d.py [--quick] [--sets smooth helix lumen planar] [--no-ipopt]
                                   [--time-limit S]

Issue 18's benchmark set (its "Targets"), every path sent as a planning tool would send it
(a smooth centreline, 50 points per segment, metres, 3-D vectors):

* smooth: out-of-plane paths, n = 4-8, each the path of a known design (benchmarks/
  _paths3d.py ``known_design``: random magnetisations on the sphere, fields within
  max_field_t, the path its last shape, the earlier fields and then everything refitted):
  a near-exact design exists, and its error is reported;
* helix: constant curvature and torsion (6-8 degrees per segment);
* lumen: a known-design path as the centreline of a 3 mm lumen with a 0.75 mm sphere inside
  it beside the path, placed so that the known design clears it by 0.3 mm;
  ``min_clearance_m`` = 0.1 mm;
* planar: benchmarks/_paths.py's smooth planar paths sent with 3-D vectors (z = 0), and the
  same path sent in 2-D (today's planar design) at the same n.

For every path: the design as the service makes it, in process (tentacle_cli's ``--local``
backend: the contract's request validation, service.convert, solvers, the response model),
timed from request to response (process CPU time, and wall clock: the machine may be
shared); the planar design of the planar paths the same way;
IPOPT on the paper's objective in 3-D (benchmarks/_ipopt3d.py; from axial magnets and
three random magnetisations, each with its least-squares fields; the time is IPOPT's calls,
the NLP built beforehand; the best of 4 by the judge) and the tip-driven catheter (axial
magnets, each step's least-squares field of the same torque model kept stable: the
energy's Hessian at the desired shape at least 0.1 of the springs', a small SDP).
Before the timed designs, one untimed design per size and dimension compiles that size's
subproblems, as a service worker does. Every design (ours too) is judged
by forward-simulating the inputs it returned with benchmarks/_paths3d.py's own quasi-static
3-D insertion (built on solvers.spatial.equilibrium only, not on the library's insertion),
on the request's default chain (2 links per segment, consistent springs): full-shape RMS
over every step (3-D distances of the link centres to the desired chain's), admissible =
stable at every step, no snap-through, |B| <= max_field_t, clear of every obstacle by
min_clearance_m. "claimed": the largest distance between the shapes the engine returned and
the judge's re-simulation of its inputs; "status" the design's own (``time_limit``: cut by
``solver.time_limit_s``, 20 s of wall clock by default; ``--time-limit`` sets it in every
request: on a shared, loaded machine the wall clock cuts designs whose CPU time is well
inside the limit, and a cut design's time and error then say more about the load than
about the engine). Until the 3-D engine is merged,
a 3-D request is refused and its columns say n/a.

Known designs are cached in $TENTACLE_CACHE_DIR (or the system's temporary directory):
generating them takes ~10 s a path.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass, field

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
from _ipopt3d import Ipopt3D, TorqueModel
from _paths import smooth_path
from _paths3d import (
    ENV,
    Judge3D,
    Judged,
    design_path,
    desired_joints,
    helix_path,
    judge,
    known_design,
    lumen_case,
    model,
    unit,
)

MAX_FIELD = 0.02  # [T] the request's default max_field_t
MARGIN = 1e-4  # [m] min_clearance_m of the lumen cases
FOLLOW = 1e-4  # [m] issue 18: within 0.1 mm of the path ...
NEAR_KNOWN = 0.05e-3  # [m] ... or no more than 0.05 mm further than the known design
CACHE_VERSION = 2


@dataclass
class Case:
    kind: str
    n: int
    path: list  # (M, 3) [m]
    obstacles: tuple = ()
    margin: float = 0.0
    known: tuple[np.ndarray, np.ndarray] | None = None
    path2d: list | None = None  # the same path in 2-D (planar set)
    results: dict = field(default_factory=dict)


def _cache_path() -> str:
    root = os.environ.get("TENTACLE_CACHE_DIR") or tempfile.gettempdir()
    os.makedirs(root, exist_ok=True)
    return os.path.join(root, f"designs3d-known-v{CACHE_VERSION}.json")


def _known(kind: str, seed: int, n: int, cache: dict):
    """A known design (and for lumens its sphere), cached."""
    key = f"{kind}-{seed}-{n}"
    if key not in cache:
        rng = np.random.default_rng(seed)
        if kind == "smooth":
            mu, B = known_design(rng, n, MAX_FIELD)
            cache[key] = {"mu": mu.tolist(), "B": B.tolist()}
        else:
            _path, (lumen, sphere), mu, B = lumen_case(rng, n, max_field=MAX_FIELD)
            cache[key] = {"mu": mu.tolist(), "B": B.tolist(), "lumen_radius": lumen.radius,
                          "sphere_center": sphere.center.tolist(),
                          "sphere_radius": sphere.radius}
    return cache[key]


def cases(quick: bool, sets: list[str]) -> list[Case]:
    from _paths3d import Lumen, Sphere

    out: list[Case] = []
    try:
        with open(_cache_path()) as fh:
            cache = json.load(fh)
    except (OSError, ValueError):
        cache = {}
    if "smooth" in sets:
        sizes = [4, 5, 6, 7, 8, 4, 6, 8]
        for i, n in enumerate(sizes):
            if quick and i not in (0, 2):  # the quick set is part of the full one
                continue
            d = _known("smooth", 100 + i, n, cache)
            mu, B = np.array(d["mu"]), np.array(d["B"])
            out.append(Case("smooth", n, design_path(model(n), mu, B), known=(mu, B)))
    if "helix" in sets:
        for n, bend, ratio in [(6, 8.0, 1.0), (8, 6.0, -0.6)][: 1 if quick else 2]:
            out.append(Case("helix", n, helix_path(n, bend, ratio)))
    if "lumen" in sets:
        for i, n in enumerate([5, 6] if quick else [5, 6, 6, 7]):
            d = _known("lumen", 200 + i, n, cache)
            mu, B = np.array(d["mu"]), np.array(d["B"])
            path = design_path(model(n), mu, B)
            P = np.asarray(path)
            obstacles = (Lumen(P[::10].copy(), d["lumen_radius"]),
                         Sphere(np.array(d["sphere_center"]), d["sphere_radius"]))
            out.append(Case("lumen", n, path, obstacles, MARGIN, known=(mu, B)))
    if "planar" in sets:
        for i, n in enumerate([4, 6] if quick else [4, 6, 8, 8]):
            p2 = smooth_path(np.random.default_rng(300 + i), n)
            out.append(Case("planar", n, [[x, y, 0.0] for x, y in p2], path2d=p2))
    with open(_cache_path(), "w") as fh:
        json.dump(cache, fh)
    return out


TIME_LIMIT: float | None = None  # [s] solver.time_limit_s of every request (None: default)


def request(case: Case, planar: bool = False) -> dict:
    solver: dict = {"seed": 0}
    if TIME_LIMIT is not None:
        solver["time_limit_s"] = TIME_LIMIT
    body = {"path": {"points_m": case.path2d if planar else case.path},
            "tentacle": {"n_segments": case.n}, "solver": solver}
    if case.obstacles:
        body["obstacles"] = [o.wire() for o in case.obstacles]
        body["min_clearance_m"] = case.margin
    return body


def run_engine(local, body: dict):
    """((wall, CPU) seconds, mu (n, dim), B (n, dim), claimed points per step, the design's
    status) or the reason it could not be had (str)."""
    from tentacle_cli._errors import CommandError

    t0, c0 = time.perf_counter(), time.process_time()
    try:
        r = local.design(body)
    except CommandError as exc:
        return str(exc).strip().splitlines()[0][:100]
    except Exception as exc:  # a benchmark reports, it does not crash
        return f"{type(exc).__name__}: {exc}"[:100]
    elapsed = (time.perf_counter() - t0, time.process_time() - c0)
    mu = np.array([m.vector_a_m2 for m in r.magnetization])
    B = np.array([f.vector_t for f in r.fields])
    claimed = [np.array(s.points_m) for s in r.shapes]
    return elapsed, mu, B, claimed, str(getattr(r.status, "value", r.status))


def to3(v: np.ndarray) -> np.ndarray:
    return np.concatenate([v, np.zeros((len(v), 1))], 1) if v.shape[1] == 2 else v


def claimed_gap(claimed: list[np.ndarray], judged: Judged) -> float:
    """Largest distance [m] between the engine's shapes and the judge's (inf if they differ
    in number or size)."""
    if len(claimed) != len(judged.steps):
        return math.inf
    gaps = [float(np.max(np.linalg.norm(to3(c) - s.points, axis=1))) if len(c) == len(s.points)
            else math.inf for c, s in zip(claimed, judged.steps, strict=True)]
    return max(gaps)


def fmt_mm(x: float | None, width: int = 8) -> str:
    if x is None or not math.isfinite(x):
        return f"{'n/a':>{width}}"
    return f"{x * 1e3:>{width}.3f}"


def fmt_um(x: float | None, width: int = 8) -> str:
    if x is None or not math.isfinite(x):
        return f"{'n/a':>{width}}"
    return f"{x * 1e6:>{width}.3f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="2 paths per set (1 helix)")
    ap.add_argument("--sets", nargs="+", default=["smooth", "helix", "lumen", "planar"],
                    choices=["smooth", "helix", "lumen", "planar"])
    ap.add_argument("--no-ipopt", action="store_true", help="skip the IPOPT rival")
    ap.add_argument("--time-limit", type=float, default=None, metavar="S",
                    help="solver.time_limit_s of every request [s] (default: the request's)")
    args = ap.parse_args()
    global TIME_LIMIT
    TIME_LIMIT = args.time_limit
    from tentacle_cli._local import Local

    try:
        import casadi as ca
    except ImportError:
        ca = None
        print('CasADi is missing (pip install ".[bench]"): no IPOPT column')
    local = Local()
    t0 = time.perf_counter()
    todo = cases(args.quick, args.sets)
    print(f"{len(todo)} paths ({time.perf_counter() - t0:.1f} s to make them)", flush=True)
    # as a service worker would, compile each size's subproblems before the timed designs
    # (a one-start design of another planar path, in 2-D and in 3-D; untimed)
    for n in sorted({c.n for c in todo}):
        warm = smooth_path(np.random.default_rng(999), n)
        for pts in (warm, [[x, y, 0.0] for x, y in warm]):
            warm_solver = {"starts": 1, "seed": 99}
            if TIME_LIMIT is not None:
                warm_solver["time_limit_s"] = TIME_LIMIT
            run_engine(local, {"path": {"points_m": pts}, "tentacle": {"n_segments": n},
                               "solver": warm_solver, "compare_baseline": False})
    print(f"warm-up done ({time.perf_counter() - t0:.1f} s)", flush=True)
    for case in todo:
        t = model(case.n)
        j3 = Judge3D(t, ENV)
        desired = desired_joints(case.path, t)
        res = case.results

        def judged(mu, B, j3=j3, desired=desired, case=case):
            return judge(j3, desired, to3(np.asarray(mu)), to3(np.asarray(B)), MAX_FIELD,
                         case.obstacles, case.margin)

        if case.known is not None:
            res["known"] = judged(*case.known)
        tm = TorqueModel(t, ENV, desired)
        C = t.moment_magnitude
        axial = np.tile(C * ENV.e_ins, (case.n, 1))
        res["tip"] = judged(axial, tm.stable_fields(axial, MAX_FIELD))
        if ca is not None and not args.no_ipopt:
            ip = Ipopt3D(tm, MAX_FIELD, ca)
            rng = np.random.default_rng(0)
            times, trials = [], []
            for s in range(4):
                mu0 = axial if s == 0 else C * unit(rng.normal(size=(case.n, 3)))
                el, mu, B = ip.solve(mu0, tm.least_squares_fields(mu0, MAX_FIELD))
                times.append(el)
                trials.append(judged(mu, B))
            res["ipopt"] = min(trials, key=lambda r: r.key)
            res["t_ipopt"] = sum(times)
        eng = run_engine(local, request(case))
        if isinstance(eng, str):
            res["engine_error"] = eng
        else:
            el, mu, B, claimed, status = eng
            res["t_engine"] = el
            res["status"] = status
            res["engine"] = jd = judged(mu, B)
            res["claimed"] = claimed_gap(claimed, jd)
        if case.path2d is not None:
            eng2 = run_engine(local, request(case, planar=True))
            if isinstance(eng2, str):
                res["planar_error"] = eng2
            else:
                el, mu, B, _claimed, status2 = eng2
                res["t_planar"] = el
                res["status_planar"] = status2
                res["planar"] = judged(mu, B)  # the planar design, judged in 3-D
        line = [f"{case.kind} n={case.n}:"]
        for key in ("known", "engine", "planar", "ipopt", "tip"):
            if key in res:
                r = res[key]
                line.append(f"{key} {fmt_mm(r.rms, 0)} mm ({'adm' if r.admissible else 'NOT'})")
        if "engine_error" in res:
            line.append(f"engine n/a: {res['engine_error']}")
        print(" ".join(line), flush=True)
    report(todo)
    return 0


def cell(r: Judged | None) -> str:
    if r is None:
        return f"{'n/a':>13}"
    flag = "" if r.admissible else ("*" if r.unstable or r.snaps else "c")
    return f"{fmt_mm(r.rms, 9)}{flag:<1}   "


def report(todo: list[Case]) -> None:
    print()
    print("full-shape RMS [mm] of what the independent 3-D re-simulation reaches; * = unstable "
          "or snapping, c = too close to an obstacle")
    print(f"{'set':>7} {'n':>2} {'known':>13} {'engine':>13} {'planar':>13} {'IPOPT best4':>13}"
          f" {'tip-driven':>13} {'t engine':>13} {'t planar':>13} {'t IPOPT4':>13} "
          f"{'claimed':>9} {'clear eng':>9} {'clear known':>11}  status 3-D / 2-D")
    print(f"{'':>77} {'CPU/wall [s]':>13} {'CPU/wall [s]':>13} {'[s]':>13} {'[um]':>9}"
          f" {'[mm]':>9} {'[mm]':>11}")
    for c in todo:
        r = c.results
        eng = r.get("engine")
        kn = r.get("known")

        def sec(key, r=r):
            if key not in r:
                return f"{'n/a':>13}"
            wall, cpu = r[key] if isinstance(r[key], tuple) else (r[key], r[key])
            return f"{cpu:>6.2f}/{wall:<6.2f}"

        print(f"{c.kind:>7} {c.n:>2} {cell(kn)} {cell(eng)} {cell(r.get('planar'))} "
              f"{cell(r.get('ipopt'))} {cell(r.get('tip'))} {sec('t_engine')} "
              f"{sec('t_planar')} {sec('t_ipopt')} "
              f"{fmt_um(r.get('claimed'), 9)} "
              f"{fmt_mm(eng.clearance if eng and c.obstacles else None, 9)} "
              f"{fmt_mm(kn.clearance if kn and c.obstacles else None, 11)}  "
              f"{r.get('status', 'n/a')} / {r.get('status_planar', '-')}")
    print()
    print("issue 18's targets (n/a: the 3-D engine answered no 3-D request):")
    smooth = [c for c in todo if c.kind == "smooth"]
    if smooth:
        ok = [c for c in smooth if "engine" in c.results and c.results["engine"].admissible
              and (c.results["engine"].rms <= FOLLOW
                   or c.results["engine"].rms <= c.results["known"].rms + NEAR_KNOWN)]
        kn_ok = sum(c.results["known"].admissible for c in smooth)
        near = sum(c.results["known"].rms <= 0.06e-3 for c in smooth)
        print(f"- smooth: known designs admissible {kn_ok}/{len(smooth)}, within 0.06 mm "
              f"{near}/{len(smooth)} (median {_med([c.results['known'].rms for c in smooth])});"
              f" engine admissible and within 0.1 mm or 0.05 mm of the known design: "
              f"{_count(ok, smooth)} (target 7 of 8)")
    lum = [c for c in todo if c.kind == "lumen"]
    if lum:
        print(f"- lumen: known designs' clearance "
              f"{', '.join(fmt_mm(c.results['known'].clearance, 0) for c in lum)} mm; engine "
              f"admissible {_count([c for c in lum if _adm(c)], lum)} (target 3 of 4)")
    pl = [c for c in todo if c.kind == "planar"]
    if pl:
        stable2 = [c for c in pl if "planar" in c.results and c.results["planar"].admissible]
        no_worse = [c for c in stable2 if "engine" in c.results and c.results["engine"].rms
                    <= c.results["planar"].rms + 1e-6]
        adm3 = _count([c for c in pl if _adm(c)], pl)
        print(f"- planar sent in 3-D: engine admissible in 3-D {adm3}; planar designs "
              f"admissible in 3-D {len(stable2)}/{len(pl)}, where they are the 3-D design no "
              f"worse (+1 um) {_count(no_worse, stable2)}")
    eng_all = [c for c in todo if "engine" in c.results]
    if eng_all:
        e = statistics.mean(c.results["engine"].rms for c in eng_all)
        tip = statistics.mean(c.results["tip"].rms for c in eng_all)
        print(f"- mean error vs the tip-driven catheter: {100 * (1 - e / tip):.0f} % below "
              f"(target 75 %)")
        gap = max(c.results["claimed"] for c in eng_all)
        print(f"- claimed shapes vs re-simulation: largest gap {fmt_um(gap, 0)} um "
              f"(target 10 um)")
    else:
        tip = statistics.mean(c.results["tip"].rms for c in todo)
        print(f"- mean error vs the tip-driven catheter: n/a (the catheter's mean "
              f"{fmt_mm(tip, 0)} mm)")
        print("- claimed shapes vs re-simulation: n/a")
    both = [c for c in pl if "t_engine" in c.results and "t_planar" in c.results]
    ratios = [c.results["t_engine"][1] / c.results["t_planar"][1] for c in both]
    ratios_w = [c.results["t_engine"][0] / c.results["t_planar"][0] for c in both]
    t8 = [c.results["t_engine"] for c in todo if c.n == 8 and "t_engine" in c.results]
    rtxt = ("n/a" if not ratios else f"median {statistics.median(ratios):.2f}x CPU, "
            f"{statistics.median(ratios_w):.2f}x wall, per path "
            + ", ".join(f"{x:.1f}" for x in ratios))
    t8txt = ("n/a" if not t8 else f"up to {max(x[1] for x in t8):.1f} s CPU, "
             f"{max(x[0] for x in t8):.1f} s wall")
    print(f"- time: 3-D / planar design of the same planar path {rtxt} (target 3x); 3-D "
          f"designs at n = 8 {t8txt} (target 10 s)")
    tp = [c.results["t_planar"][1] for c in pl if "t_planar" in c.results]
    if tp:
        print(f"  planar designs of those paths: median {statistics.median(tp):.2f} s CPU")
    te = [c.results["t_engine"][1] for c in todo if "t_engine" in c.results]
    if te:
        print(f"  3-D designs: median {statistics.median(te):.2f} s CPU")
    ti = [c.results["t_ipopt"] for c in todo if "t_ipopt" in c.results]
    if ti:
        print(f"  IPOPT, 4 starts: median {statistics.median(ti):.2f} s")


def _adm(c: Case) -> bool:
    return "engine" in c.results and c.results["engine"].admissible


def _count(hits: list, of: list) -> str:
    if of and not any("engine" in c.results for c in of):
        return "n/a"
    return f"{len(hits)}/{len(of)}"


def _med(xs: list[float]) -> str:
    return fmt_mm(statistics.median(xs), 0) + " mm" if xs else "n/a"


if __name__ == "__main__":
    sys.exit(main())
