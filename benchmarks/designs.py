"""Whole designs as the service runs them, against IPOPT on the same problem (a script).

    python benchmarks/designs.py [--sizes 4 6 16 32] [--problems 8] [--seed 0]
                                 [--model default|paper] [--fullspace banded|dense]

Needs ``pip install ".[bench]"`` (IPOPT through CasADi). What it does:

* starts ``tentacle serve`` (one worker) on a free loopback port and, for every size, sends
  a warm-up design (the subproblem of that size compiles then, as a worker would at start);
* draws smooth desired paths (random curvature, up to 12 degrees of turn per segment,
  50 points per segment, in-plane gravity: the default environment) and, for each, POSTs
  a one-start design (``solver.starts = 1``, ``compare_baseline: false``) and a design with
  the default settings; the time is the wall clock of the POST (request to response);
* IPOPT (CasADi, exact derivatives) solves the paper's objective min ||lambda||^2 s.t.
  |mu_s| = C, |B_k| <= B_max on the same chain and desired shapes (the request's model,
  converted by the service's own code), from the same starting points the design uses:
  start 0 axial, starts 1-3 the design's random magnetisations for seed 0, each with its
  least-squares fields. Its time is the solver call only (the NLP is built beforehand);
  single start: start 0; "4 starts": the sum of the four;
* the full-space IPOPT of issue 16 (benchmarks/_fullspace_ipopt.py: magnetisation angles,
  fields and every step's joint angles as variables, equilibrium and a stability margin of
  0.1 per step as constraints, the link-centre error as objective), from the same starts
  (axial, then the design's random magnetisations; least-squares fields, desired shapes);
  one start and the sum of 4; its NLP is built beforehand, the time is IPOPT's call;
  ``--fullspace dense`` factors the margin as issue 16 writes it (K^-1/2 H_q K^-1/2 - 0.1 I
  = L L^T, L dense lower triangular), ``banded`` (default) the same condition in the
  absolute angles, a tridiagonal matrix with a bidiagonal factor: the same feasible set, 50x
  faster at n = 8 on two links per segment (the dense form takes minutes at n = 16);
* every IPOPT result, and the tip-driven least-squares design (axial magnets, least-
  squares fields), is inserted by the forward model: its reached shape is what it is worth.

``--model default`` is the request's default chain (2 links per segment, consistent
springs); ``--model paper`` the paper's one link per segment with k = E I / dl.

The second table is issue 16's success criterion: stable, snap-free, within the field limit
and within 0.05 mm full-shape RMS (2-D), every result forward-simulated by the same judge;
"worse": designs of ours more than 0.01 mm worse than the full-space best of 4.

Columns: median times and their ratio to IPOPT measured in the same run; the full-shape RMS
(2-D) of what is reached; "adm&follows": admissible (stable, no snap-through, within the
field limit) and within 0.1 mm; "adm": admissible, the default design and IPOPT's best of
4; "as good": the default design reaches a shape at least as good as the better of IPOPT's
best of 4 and the tip-driven least-squares design (admissible steps first, then RMS). Every
design, ours included, is judged by forward-simulating the inputs it returned. The machine
is shared: medians, and ratios within one run.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import httpx
import numpy as np
from _fullspace_ipopt import FullSpaceIpopt  # benchmarks/, the script's folder
from _paths import smooth_path

from api_schemas import DesignRequest, DesignResponse
from service import convert
from solvers.assessment import FOLLOW_TOLERANCE
from solvers.design import (
    _random_magnetization,
    bad_steps,
    least_squares_fields,
    tip_driven_design,
)
from solvers.forward import simulate
from solvers.metrics import compute_metrics
from solvers.model import axial_magnetization
from solvers.problem import DesignProblem
from solvers.residuals import Context, TorqueResidual

SUCCESS_TOL = 0.05e-3  # [m] issue 16: stable, snap-free, within 0.05 mm
WORSE_TOL = 0.01e-3  # [m] issue 16: no design worse than the full-space best of 4 by this
MODELS = {
    "default": {},
    "paper": {"links_per_segment": 1, "stiffness_rule": "paper"},
}


@dataclass
class Judged:
    rms: float  # [m] full-shape RMS (2-D)
    bad: int  # unstable, snapping or touching steps
    within: bool  # every |B| <= B_max

    @property
    def key(self) -> tuple[int, float]:
        return (self.bad + (0 if self.within else 1), self.rms)

    @property
    def follows(self) -> bool:
        return self.key[0] == 0 and self.rms <= FOLLOW_TOLERANCE

    @property
    def success(self) -> bool:
        return self.key[0] == 0 and self.rms <= SUCCESS_TOL


def judge(problem: DesignProblem, mu: np.ndarray, B: np.ndarray) -> Judged:
    shapes = simulate(problem.tentacle, problem.environment, mu, B, problem.obstacles)
    m = compute_metrics(shapes, problem.desired, problem.tentacle, 0.0)
    within = bool(np.all(np.linalg.norm(B, axis=1) <= problem.max_field * (1 + 1e-9)))
    return Judged(m.shape_rms, bad_steps(shapes), within)


class Ipopt:
    """The paper's objective on the problem's chain, as one CasADi NLP built once."""

    def __init__(self, problem: DesignProblem, ca) -> None:
        self.ctx = Context(tentacle=problem.tentacle, environment=problem.environment,
                           desired=problem.desired, obstacles=(), max_field=problem.max_field,
                           stability_rank=2)
        ctx, n = self.ctx, problem.tentacle.n_segments
        torque = TorqueResidual(ctx)
        x = ca.SX.sym("x", 4 * n)
        mu = ca.reshape(x[: 2 * n], 2, n).T
        Bs = ca.reshape(x[2 * n :], 2, n).T
        M = torque.M.reshape(-1, n, 2, 2) * (ctx.C * ctx.max_field)
        terms = []
        for i in range(len(torque.c)):
            k = int(torque.step[i])
            e = torque.c[i]
            for s in range(n):
                if np.any(M[i, s]):
                    e = e + ca.mtimes(ca.mtimes(mu[s, :], ca.DM(M[i, s])), Bs[k, :].T)
            terms.append(e / ctx.k_ref)
        g = ca.vertcat(*[ca.sumsqr(mu[s, :]) for s in range(n)],
                       *[ca.sumsqr(Bs[k, :]) for k in range(n)], x[0])
        self.n = n
        self.solver = ca.nlpsol("ipopt", "ipopt", {"x": x, "f": ca.sumsqr(ca.vertcat(*terms)),
                                                   "g": g},
                                {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes",
                                 "ipopt.tol": 1e-12, "ipopt.max_iter": 1000})

    def solve(self, mu0: np.ndarray, B0: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        ctx, n = self.ctx, self.n
        x0 = ctx.pack(mu0, B0)
        lbg = np.concatenate([np.ones(n), np.zeros(n), x0[:1]])
        ubg = np.concatenate([np.ones(n), np.ones(n), x0[:1]])
        t0 = time.perf_counter()
        sol = self.solver(x0=x0, lbg=lbg, ubg=ubg)
        elapsed = time.perf_counter() - t0
        mu, B = ctx.unpack(np.asarray(sol["x"]).ravel())
        mu = mu / np.linalg.norm(mu, axis=1, keepdims=True) * ctx.C
        scale = np.maximum(1.0, np.linalg.norm(B, axis=1) / ctx.max_field)
        return elapsed, mu, B / scale[:, None]


def starts(problem: DesignProblem, count: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """The design's own starting points: axial, then its random moments for seed 0."""
    ctx = Context(tentacle=problem.tentacle, environment=problem.environment,
                  desired=problem.desired, obstacles=(), max_field=problem.max_field,
                  stability_rank=2)
    L = problem.tentacle.links_per_segment
    q = [problem.desired.at_step(k, L) for k in range(1, ctx.n + 1)]
    rng = np.random.default_rng(0)
    out = []
    for s in range(count):
        mu = axial_magnetization(problem.tentacle, problem.environment) if s == 0 else (
            _random_magnetization(ctx, rng))
        out.append((mu, least_squares_fields(ctx, mu, q)))
    return out


@contextlib.contextmanager
def serve():
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    tmp = tempfile.mkdtemp(prefix="tentacle-bench-")
    proc = subprocess.Popen(
        [sys.executable, "-m", "tentacle_cli", "serve", "--port", str(port), "--workers", "1",
         "--db", os.path.join(tmp, "designs.sqlite3")],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}"
    try:
        # readiness compiles the small subproblems: minutes on a loaded machine, and a
        # request sent before it is refused
        for _ in range(6000):
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(f"{base}/readyz", timeout=1.0).status_code == 200:
                    break
            time.sleep(0.1)
        else:
            raise RuntimeError("the service did not become ready within 10 minutes")
        yield base
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def post(api: httpx.Client, body: dict) -> tuple[float, DesignResponse]:
    t0 = time.perf_counter()
    r = api.post("/v1/designs", json=body)
    elapsed = time.perf_counter() - t0
    r.raise_for_status()
    return elapsed, DesignResponse.model_validate_json(r.content)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[4, 6, 16, 32])
    ap.add_argument("--problems", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--model", choices=sorted(MODELS), default="default")
    ap.add_argument("--fullspace", choices=["banded", "dense"], default="banded")
    args = ap.parse_args()
    model = MODELS[args.model]
    import casadi as ca

    rows = []
    with serve() as base, httpx.Client(base_url=base, timeout=600.0) as api:
        for n in args.sizes:
            rng = np.random.default_rng(args.seed + 1000 * n)
            paths = [smooth_path(rng, n) for _ in range(args.problems + 1)]
            warm = {"path": {"points_m": paths[-1]}, "tentacle": {"n_segments": n, **model},
                    "solver": {"starts": 1, "seed": 99}, "compare_baseline": False}
            post(api, warm)  # the worker compiles this size's subproblems
            res = {k: [] for k in ("one", "default", "ip1", "ip4", "ok_one", "ok_def",
                                   "rms_one", "rms_def", "rms_ip", "rms_tip", "asgood",
                                   "ip_follows", "adm_def", "adm_ip", "fs1", "fs4",
                                   "s_one", "s_def", "s_fs1", "s_fs4", "s_ip4",
                                   "worse_one", "worse_def", "rms_fs")}
            for i, path in enumerate(paths[:-1]):
                body = {"path": {"points_m": path}, "tentacle": {"n_segments": n, **model},
                        "solver": {"seed": args.seed}}
                one = {**body, "solver": {"starts": 1, "seed": args.seed},
                       "compare_baseline": False}
                t_one, d_one = post(api, one)
                t_def, d_def = post(api, body)
                problem = convert.to_problem(DesignRequest.model_validate(body), max_segments=64)
                ip = Ipopt(problem, ca)
                times, judged = [], []
                for mu0, B0 in starts(problem, 4):
                    t, mu, B = ip.solve(mu0, B0)
                    times.append(t)
                    judged.append(judge(problem, mu, B))
                fs = FullSpaceIpopt(problem, ca, args.fullspace)
                fs_times, fs_judged = [], []
                for mu0, _ in starts(problem, 4):
                    t, mu, B, _status = fs.solve(mu0)
                    fs_times.append(t)
                    fs_judged.append(judge(problem, mu, B))
                best_fs = min(fs_judged, key=lambda j: j.key)
                tip = judge(problem, *tip_driven_design(problem))
                best_ip = min(judged, key=lambda j: j.key)
                # the returned inputs forward-simulated by the same judge as IPOPT's
                ours = judge(problem,
                             np.array([m.vector_a_m2 for m in d_def.magnetization]),
                             np.array([f.vector_t for f in d_def.fields]))
                ours_one = judge(problem,
                                 np.array([m.vector_a_m2 for m in d_one.magnetization]),
                                 np.array([f.vector_t for f in d_one.fields]))
                reference = min([best_ip, tip], key=lambda j: j.key)
                res["fs1"].append(fs_times[0])
                res["fs4"].append(sum(fs_times))
                res["rms_fs"].append(best_fs.rms)
                res["s_one"].append(ours_one.success)
                res["s_def"].append(ours.success)
                res["s_fs1"].append(fs_judged[0].success)
                res["s_fs4"].append(best_fs.success)
                res["s_ip4"].append(best_ip.success)
                res["worse_one"].append(ours_one.rms > best_fs.rms + WORSE_TOL)
                res["worse_def"].append(ours.rms > best_fs.rms + WORSE_TOL)
                res["one"].append(t_one)
                res["default"].append(t_def)
                res["ip1"].append(times[0])
                res["ip4"].append(sum(times))
                res["ok_one"].append(bool(d_one.assessment and d_one.assessment.admissible
                                          and d_one.assessment.follows_path))
                res["ok_def"].append(bool(d_def.assessment and d_def.assessment.admissible
                                          and d_def.assessment.follows_path))
                res["rms_one"].append(d_one.metrics.shape_rms_m)
                res["rms_def"].append(d_def.metrics.shape_rms_m)
                res["rms_ip"].append(best_ip.rms)
                res["rms_tip"].append(tip.rms)
                res["asgood"].append(ours.key <= (reference.key[0], reference.key[1] * 1.0001))
                res["ip_follows"].append(best_ip.follows)
                res["adm_def"].append(ours.key[0] == 0)
                res["adm_ip"].append(best_ip.key[0] == 0)
                print(f"n = {n} path {i}: POST {t_one * 1e3:.0f} / {t_def * 1e3:.0f} ms, "
                      f"IPOPT {times[0] * 1e3:.0f} / {sum(times) * 1e3:.0f} ms; RMS "
                      f"{d_def.metrics.shape_rms_m * 1e3:.3f} mm vs IPOPT "
                      f"{best_ip.rms * 1e3:.3f} (bad {best_ip.bad}), tip-driven "
                      f"{tip.rms * 1e3:.3f} (bad {tip.bad}); full-space "
                      f"{fs_times[0] * 1e3:.0f} / {sum(fs_times) * 1e3:.0f} ms, RMS "
                      f"{fs_judged[0].rms * 1e3:.3f} / best of 4 {best_fs.rms * 1e3:.3f} mm "
                      f"(bad {best_fs.bad})", flush=True)
            rows.append((n, res))
    med = statistics.median
    print()
    print(f"{'n':>3} {'1-start POST':>13} {'IPOPT 1':>9} {'ratio':>6} {'default POST':>13} "
          f"{'IPOPT x4':>9} {'ratio':>6} {'RMS 1-start':>12} {'RMS default':>12} "
          f"{'IPOPT best4':>12} {'tip LS':>9} {'adm&follows 1/def/IPOPT':>24} "
          f"{'adm def/IPOPT':>14} {'as good':>8}")
    for n, r in rows:
        print(f"{n:>3} {med(r['one']) * 1e3:>11.1f}ms {med(r['ip1']) * 1e3:>7.1f}ms "
              f"{med(r['one']) / med(r['ip1']):>6.2f} {med(r['default']) * 1e3:>11.1f}ms "
              f"{med(r['ip4']) * 1e3:>7.1f}ms {med(r['default']) / med(r['ip4']):>6.2f} "
              f"{med(r['rms_one']) * 1e3:>10.3f}mm {med(r['rms_def']) * 1e3:>10.3f}mm "
              f"{med(r['rms_ip']) * 1e3:>10.3f}mm {med(r['rms_tip']) * 1e3:>7.3f}mm "
              f"{sum(r['ok_one']):>9}/{sum(r['ok_def'])}/{sum(r['ip_follows'])} of {len(r['one'])}"
              f" {sum(r['adm_def']):>10}/{sum(r['adm_ip'])}"
              f" {sum(r['asgood']):>6}/{len(r['one'])}")
    print()
    print(f"model {args.model}, full-space {args.fullspace}; success = stable, snap-free, "
          f"within the field limit and within {SUCCESS_TOL * 1e3:g} mm (forward-simulated)")
    print(f"{'n':>3} {'1-start POST':>13} {'full-space 1':>13} {'ratio':>6} "
          f"{'default POST':>13} {'full-space x4':>14} {'ratio':>6} {'RMS default':>12} "
          f"{'RMS fs best4':>13} {'success 1/def':>14} {'fs 1/best4':>11} {'IPOPT-paper4':>13}"
          f" {'worse 1/def':>12}")
    for n, r in rows:
        k = len(r["one"])
        print(f"{n:>3} {med(r['one']) * 1e3:>11.1f}ms {med(r['fs1']) * 1e3:>11.1f}ms "
              f"{med(r['one']) / med(r['fs1']):>6.2f} {med(r['default']) * 1e3:>11.1f}ms "
              f"{med(r['fs4']) * 1e3:>12.1f}ms {med(r['default']) / med(r['fs4']):>6.2f} "
              f"{med(r['rms_def']) * 1e3:>10.3f}mm {med(r['rms_fs']) * 1e3:>11.3f}mm "
              f"{sum(r['s_one']):>7}/{sum(r['s_def'])} of {k} {sum(r['s_fs1']):>5}/"
              f"{sum(r['s_fs4'])} of {k} {sum(r['s_ip4']):>8} of {k}"
              f" {sum(r['worse_one']):>6}/{sum(r['worse_def'])} of {k}")


if __name__ == "__main__":
    main()
