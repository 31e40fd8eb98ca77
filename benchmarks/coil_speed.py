"""CPU of the coil design (`command_scp.design_coils_scp`) and digests of what it returns,
old code against new in the same run (issue 19, stop 21's "cheaper coil design").

    python benchmarks/coil_speed.py [--cases S,s6,A] [--hops 0,default] [--ref DIR] [--repeat 1]
                                    [--profile CASE]

Each case's uniform design (solvers.design.design of the request, the service's defaults) is
made once and kept in TENTACLE_CACHE_DIR (a pickle keyed by the case), so old and new code
start from the very same design; the coil design gets what the service gives it (the
uniform design's other candidates and the relaxation's start, where the code base has them).
``--ref DIR``: a checkout of the reference code (e.g.
``git archive <commit> | tar -x -C DIR``); each case then runs in a child process per code
base, interleaved (ref, new, ref, new ... with ``--repeat``), and the table prints the
median CPU [s] of each, their ratio, whether the digests (SHA-256 of mu, the commands and
every reached shape's points, joint angles, link fields and stability, bit for bit) are
equal, and (moved mm) the largest distance between any run's reached joint positions and
the reference's first run's [mm] (inf: the shapes differ in number, another design).
``--profile CASE[:HOPS]`` runs cProfile over one design in this process (HOPS as in
``--hops``, default 0) and prints the top functions by cumulative and by own time.
Cases: A-E (the built-in scenarios), S (tests/data/s_curve.json) and the direction-change
paths s6, s8, cu5, z6 (benchmarks/_direction_paths.py). ``--hops``: the
coil design with ``hops=0`` and/or with its default hops.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import pickle
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def _body(case: str) -> dict:
    if case == "S":
        return json.loads((ROOT / "tests/data/s_curve.json").read_text())
    if len(case) == 1:
        from solvers.scenarios import load_scenario

        return {k: v for k, v in load_scenario(case).items()
                if k not in ("name", "title", "description")}
    sys.path.insert(0, str(HERE))
    from _direction_paths import PATHS, path_request

    for kind, n, seed in PATHS:
        if f"{kind[:2]}{n}" == case:
            return path_request(kind, n, seed)[0]
    raise SystemExit(f"unknown case {case!r}")


def _setup(case: str):
    """(problem, kwargs of design_coils_scp, the coil system) with the uniform design cached."""
    from api_schemas import DesignRequest
    from service import convert
    from service.settings import Settings
    from solvers import actuators
    from solvers.design import design

    settings = Settings()
    caps = convert.SolverCaps(settings.max_starts, settings.max_iterations,
                              settings.max_time_limit_s)
    req = DesignRequest.model_validate(_body(case))
    problem = convert.to_problem(req, max_segments=settings.max_segments)
    options, _, _ = convert.to_options(req.solver, caps)
    from solvers import command_scp

    # v2: the uniform design's other candidates kept too (stop 24)
    cache = (Path(os.environ.get("TENTACLE_CACHE_DIR", "/tmp"))
             / f"coil_speed_uniform_v2_{case}.pkl")
    if cache.exists():
        mu, fields, rms, others = pickle.loads(cache.read_bytes())
    else:
        u = design(problem, options)
        mu, fields, rms = u.magnetization, u.fields, u.metrics.shape_rms
        # the other candidates as the service hands them over (a reference tree without
        # the rule gets none)
        others = (command_scp.other_designs_of(u)
                  if hasattr(command_scp, "other_designs_of") else ())
        cache.parent.mkdir(parents=True, exist_ok=True)
        cache.write_bytes(pickle.dumps((mu, fields, rms, others)))
    kw = {
        "max_field_t": problem.max_field,
        "obstacles": tuple(problem.obstacles),
        "min_clearance": problem.min_clearance,
        "uniform_design": (mu, fields),
        "uniform_rms": rms,
    }
    # what solvers.commands.design_for_source gives the coil design besides, where this code
    # base has it: the uniform design's other candidates and the relaxation's start (without
    # them the table timed less than the service runs)
    if others:
        kw["other_designs"] = others
    if hasattr(command_scp, "relaxation_start_of"):
        kw["relaxation_start"] = command_scp.relaxation_start_of(
            dataclasses.replace(problem, source=None, max_pose_change=None), options)
    return problem, kw, actuators.builtin()["eight_coil"][1]


def digest(res) -> str:
    h = hashlib.sha256()
    for a in (res.magnetization, res.commands):
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    for s in res.shapes:
        for a in (s.points, s.joint_angles, s.field_at_links):
            h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
        h.update(repr((s.stable, s.snap_through, s.stability_margin)).encode())
    return h.hexdigest()[:16]


def run_one(case: str, hops: str) -> dict:
    """One coil design in this process: CPU [s], RMS [mm], digest, selected."""
    from solvers.command_scp import design_coils_scp
    from solvers.fieldload import compile_kernels

    compile_kernels(spatial=False)
    problem, kw, src = _setup(case)
    # the coils' compiled passes loaded from numba's cache before the clock, in either code
    # base (the reference's compile_kernels does not load them)
    warm = type(src)(src.coils)
    for curvature in (True, False):
        warm.per_ampere(np.array([[0.0, -0.01, curvature * 1e-3]]), curvature=curvature)
    if hops != "default":
        kw["hops"] = int(hops)
    c0 = time.process_time()
    res = design_coils_scp(problem.tentacle, problem.environment, problem.desired, src, **kw)
    cpu = time.process_time() - c0
    return {"cpu": cpu, "rms": res.metrics.shape_rms * 1e3, "digest": digest(res),
            "selected": res.selected, "adm": bool(res.assessment.admissible),
            "points": [np.asarray(s.points, dtype=np.float64).tolist() for s in res.shapes]}


def moved_mm(a: dict, b: dict) -> float:
    """The largest distance [mm] between the two designs' reached joint positions (inf where
    the shapes differ in number or size: another design)."""
    pa, pb = a["points"], b["points"]
    if len(pa) != len(pb) or any(np.shape(x) != np.shape(y) for x, y in zip(pa, pb, strict=True)):
        return float("inf")
    return max((float(np.max(np.abs(np.subtract(x, y)))) for x, y in zip(pa, pb, strict=True)),
               default=0.0) * 1e3


def _child(code: Path, case: str, hops: str) -> dict:
    env = dict(os.environ, PYTHONPATH=str(code))
    out = subprocess.run(
        [sys.executable, str(HERE / "coil_speed.py"), "--child", case, hops],
        env=env, cwd=str(code), capture_output=True, text=True, check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", default="S,s6")
    ap.add_argument("--hops", default="0,default")
    ap.add_argument("--ref", default="")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--profile", default="")
    ap.add_argument("--callees", nargs="*", default=[],
                    help="with --profile: also print these functions' callees")
    ap.add_argument("--child", nargs=2, default=None)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(run_one(*args.child)))
        return
    if args.profile:
        import cProfile
        import pstats

        case, _, hops = args.profile.partition(":")
        from solvers.fieldload import compile_kernels

        compile_kernels(spatial=False)
        _setup(case)  # the uniform design outside the profile
        prof = cProfile.Profile()
        prof.enable()
        r = run_one(case, hops or "0")
        prof.disable()
        print({k: v for k, v in r.items() if k != "points"})
        st = pstats.Stats(prof)
        st.sort_stats("cumulative").print_stats(45)
        st.sort_stats("tottime").print_stats(30)
        for name in args.callees:
            st.sort_stats("cumulative").print_callees(name)
        return
    cases = [c for c in args.cases.split(",") if c]
    hopss = [h for h in args.hops.split(",") if h]
    for c in cases:  # uniform designs once, before any timing
        _setup(c)
    bases = [("new", ROOT)] + ([("ref", Path(args.ref))] if args.ref else [])
    print(f"{'case':<5} {'hops':<8} " + " ".join(
        f"{n + ' cpu':>8} {n + ' mm':>8} {n + ' digest':>17}" for n, _ in bases)
        + f" {'new/ref':>7} {'same':>5} {'moved mm':>9}", flush=True)
    for c in cases:
        for h in hopss:
            got: dict[str, list[dict]] = {n: [] for n, _ in bases}
            for _ in range(args.repeat):
                for n, code in reversed(bases):
                    got[n].append(_child(code, c, h))
            line = f"{c:<5} {h:<8} "
            for n, _ in bases:
                rs = got[n]
                line += (f" {statistics.median(r['cpu'] for r in rs):>8.2f} "
                         f"{rs[0]['rms']:>8.4f} {rs[0]['digest']:>17}")
            if args.ref:
                ratio = (statistics.median(r["cpu"] for r in got["new"])
                         / statistics.median(r["cpu"] for r in got["ref"]))
                same = all(r["digest"] == got["ref"][0]["digest"]
                           for n in got for r in got[n])
                moved = max(moved_mm(r, got["ref"][0]) for n in got for r in got[n])
                line += f" {ratio:>7.2f} {same!s:>5} {moved:>9.2e}"
            print(line, flush=True)


if __name__ == "__main__":
    main()
