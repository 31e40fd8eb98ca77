"""SCP against general NLP solvers on the paper's design problem (a script, not a test).

    python benchmarks/peers.py [--sizes 4 8 16 32] [--problems 20] [--seed 0]

Same problems, same starting points for every solver: random smooth desired paths; the
start is a random magnetisation (tip segment axial: the gauge) with the least-squares fields
for it. Peers solve the paper's objective, min ||lambda||^2 s.t. |mu_s| = C, |B_k| <= B_max:
scipy SLSQP (the stand-in for the paper's fmincon) and IPOPT through CasADi (exact
derivatives of the bilinear residual). SCP is this project's torque phase: the same
objective plus the linearised stability LMI per step, then its Gauss-Newton end-game.
Each design is then forward-simulated along the insertion: "follows" means every predicted
shape is stable, nothing snaps through, and the full-shape RMS error is under 0.1 mm.

Chains of n >= 8 use a workspace with gravity out of the plane (DESIGN.md §5): with the
paper's material and in-plane gravity, long chains are too floppy to hold any path.
Times are medians over the problems (wall clock, one BLAS thread); ratios are against IPOPT
measured in the same run. The cvxpy compile of each subproblem size happens once, before
timing, and is reported separately.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time
from dataclasses import dataclass

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
from scipy.optimize import minimize

from solvers import Environment, Tentacle, desired_from_angles, simulate
from solvers.design import least_squares_fields
from solvers.metrics import compute_metrics, paper_residual
from solvers.scp import Context, SCPOptions, TorqueResidual, auto_stability_rank, run_scp
from solvers.subproblem import SubproblemKey, get_subproblem

B_MAX = 0.02  # [T]
FOLLOW_TOL = 0.1e-3  # [m]


@dataclass
class Outcome:
    solver: str
    time_s: float
    success: bool
    residual_rel: float
    follows: bool


def random_path(rng: np.random.Generator, n: int) -> np.ndarray:
    """Smooth relative angles [rad]: a few low-frequency curvature modes, |q| <= 12 deg."""
    s = (np.arange(n) + 0.5) / n
    kappa = sum(rng.normal() * np.sin(math.pi * (m + 1) * s + rng.uniform(0, math.pi))
                for m in range(3))
    q = kappa / max(1e-9, np.max(np.abs(kappa))) * math.radians(rng.uniform(4.0, 12.0))
    return q


def make_problem(rng: np.random.Generator, n: int):
    env = Environment() if n <= 4 else Environment(gravity=(0.0, 0.0))
    desired, t = desired_from_angles(random_path(rng, n), Tentacle(n_segments=n), env)
    ctx = Context(tentacle=t, environment=env, desired=desired, obstacles=(), max_field=B_MAX,
                  stability_rank=auto_stability_rank(n))
    ang = rng.uniform(-math.pi, math.pi, n)
    ang[0] = 0.0
    C = t.moment_magnitude
    mu0 = C * np.stack([np.sin(ang), -np.cos(ang)], axis=1)
    B0 = least_squares_fields(ctx, mu0, [desired.at_step(k, 1) for k in range(1, n + 1)])
    return ctx, mu0, B0


def judge(ctx: Context, name: str, mu: np.ndarray, B: np.ndarray, elapsed: float,
          success: bool) -> Outcome:
    t, env, d = ctx.tentacle, ctx.environment, ctx.desired
    res = float(np.linalg.norm(paper_residual(t, env, d, mu, B))) / t.reference_stiffness
    shapes = simulate(t, env, mu, B)
    m = compute_metrics(shapes, d, t, 0.0)
    follows = all(s.stable and not s.snap_through for s in shapes) and m.shape_rms < FOLLOW_TOL
    return Outcome(name, elapsed, success, res, follows)


def run_scp_solver(ctx: Context, mu0: np.ndarray, B0: np.ndarray) -> Outcome:
    free = np.ones(ctx.n)
    free[0] = 0.0
    t0 = time.perf_counter()
    opts = SCPOptions(stability_rank=ctx.stability_rank)
    out = run_scp(ctx, TorqueResidual(ctx), ctx.pack(mu0, B0), free, opts,
                  max_field_change=None, deadline=t0 + 60.0)
    elapsed = time.perf_counter() - t0
    mu, B = ctx.unpack(out.x)
    return judge(ctx, "SCP", mu, B, elapsed, out.converged)


class BilinearResidual:
    """lambda(x) / k = c + sum_s mu_s^T M_s B_k per row, extracted exactly from the model."""

    def __init__(self, ctx: Context) -> None:
        n = ctx.n
        self.ctx = ctx
        self.rows = []  # (step k, c (N,), M (N, n, 2, 2))
        for k, sm in enumerate(ctx.steps):
            q = ctx.desired.at_step(k + 1, 1)
            zero = np.zeros((n, 2))
            c = sm.gradient(q, zero, np.zeros(2))
            M = np.stack([sm.design_jacobians(q, zero, e)[0] for e in np.eye(2)], axis=-1)
            self.rows.append((k, c, M))

    def unscale(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.ctx.unpack(x)

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Scaled residual (m,) and its Jacobian (m, 4n) w.r.t. scaled x."""
        ctx = self.ctx
        n, C, Bm, k_ref = ctx.n, ctx.C, ctx.max_field, ctx.k_ref
        mu, B = ctx.unpack(x)
        rs, Js = [], []
        for k, c, M in self.rows:
            r = c + np.einsum("isab,sa,b->i", M, mu, B[k])
            J = np.zeros((len(c), 4 * n))
            J[:, : 2 * n] = np.einsum("isab,b->isa", M, B[k]).reshape(len(c), 2 * n) * C
            J[:, 2 * n + 2 * k: 2 * n + 2 * k + 2] = np.einsum("isab,sa->ib", M, mu) * Bm
            rs.append(r / k_ref)
            Js.append(J / k_ref)
        return np.concatenate(rs), np.vstack(Js)


def run_slsqp(ctx: Context, mu0: np.ndarray, B0: np.ndarray) -> Outcome:
    res_fn = BilinearResidual(ctx)
    n = ctx.n

    def f(x):
        r, J = res_fn(x)
        return float(r @ r), 2 * J.T @ r

    def circle(x):
        mu = x[: 2 * n].reshape(n, 2)
        return np.sum(mu**2, axis=1) - 1.0

    def circle_jac(x):
        out = np.zeros((n, 4 * n))
        for s in range(n):
            out[s, 2 * s: 2 * s + 2] = 2 * x[2 * s: 2 * s + 2]
        return out

    def field(x):
        return 1.0 - np.sum(x[2 * n:].reshape(n, 2) ** 2, axis=1)

    def field_jac(x):
        out = np.zeros((n, 4 * n))
        for k in range(n):
            out[k, 2 * n + 2 * k: 2 * n + 2 * k + 2] = -2 * x[2 * n + 2 * k: 2 * n + 2 * k + 2]
        return out

    def gauge(x):
        # the tip moment's tangential component only: the circle fixes the rest
        return x[:1] - x0[:1]

    x0 = ctx.pack(mu0, B0)
    cons = [{"type": "eq", "fun": circle, "jac": circle_jac},
            {"type": "ineq", "fun": field, "jac": field_jac},
            {"type": "eq", "fun": gauge, "jac": lambda _x: np.eye(4 * n)[:1]}]
    t0 = time.perf_counter()
    sol = minimize(f, x0, jac=True, method="SLSQP", constraints=cons,
                   options={"maxiter": 500, "ftol": 1e-20})
    elapsed = time.perf_counter() - t0
    mu, B = ctx.unpack(sol.x)
    mu = mu / np.linalg.norm(mu, axis=1, keepdims=True) * ctx.C
    return judge(ctx, "SLSQP", mu, B, elapsed, bool(sol.success))


def run_ipopt(ctx: Context, mu0: np.ndarray, B0: np.ndarray, ca) -> Outcome:
    res_fn = BilinearResidual(ctx)
    n = ctx.n
    x = ca.SX.sym("x", 4 * n)
    mu = ca.reshape(x[: 2 * n], 2, n).T
    Bs = ca.reshape(x[2 * n:], 2, n).T
    terms = []
    for k, c, M in res_fn.rows:
        for i in range(len(c)):
            e = c[i]
            for s in range(n):
                Ms = M[i, s] * (ctx.C * ctx.max_field)
                if not np.any(Ms):
                    continue
                e = e + ca.mtimes(ca.mtimes(mu[s, :], ca.DM(Ms)), Bs[k, :].T)
            terms.append(e / ctx.k_ref)
    r = ca.vertcat(*terms)
    g = ca.vertcat(*[ca.sumsqr(mu[s, :]) for s in range(n)],
                   *[ca.sumsqr(Bs[k, :]) for k in range(n)], x[0])
    x0 = ctx.pack(mu0, B0)
    nlp = {"x": x, "f": ca.sumsqr(r), "g": g}
    solver = ca.nlpsol("ipopt", "ipopt", nlp, {
        "ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes",
        "ipopt.tol": 1e-14, "ipopt.max_iter": 1000})
    lbg = np.concatenate([np.ones(n), np.zeros(n), x0[:1]])
    ubg = np.concatenate([np.ones(n), np.ones(n), x0[:1]])
    t0 = time.perf_counter()
    sol = solver(x0=x0, lbg=lbg, ubg=ubg)
    elapsed = time.perf_counter() - t0
    xs = np.asarray(sol["x"]).ravel()
    mu_, B_ = ctx.unpack(xs)
    mu_ = mu_ / np.linalg.norm(mu_, axis=1, keepdims=True) * ctx.C
    return judge(ctx, "IPOPT", mu_, B_, elapsed, bool(solver.stats()["success"]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[4, 8, 16, 32])
    ap.add_argument("--problems", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip-slsqp-above", type=int, default=32)
    ap.add_argument("--solvers", nargs="+", default=["SCP", "SLSQP", "IPOPT"])
    args = ap.parse_args()
    try:
        import casadi as ca
    except ImportError:
        ca = None
        print("casadi is not installed (pip install '.[bench]'): IPOPT is skipped")
    rows = []
    for n in args.sizes:
        rng = np.random.default_rng(args.seed + n)
        t0 = time.perf_counter()
        get_subproblem(SubproblemKey(n_segments=n, links_per_segment=1,
                                     stability_rank=auto_stability_rank(n),
                                     backend=SCPOptions().backend, has_field_change=False))
        compile_s = time.perf_counter() - t0
        results: dict[str, list[Outcome]] = {}
        for _ in range(args.problems):
            ctx, mu0, B0 = make_problem(rng, n)
            outs = []
            if "SCP" in args.solvers:
                outs.append(run_scp_solver(ctx, mu0, B0))
            if "SLSQP" in args.solvers and n <= args.skip_slsqp_above:
                outs.append(run_slsqp(ctx, mu0, B0))
            if ca is not None and "IPOPT" in args.solvers:
                outs.append(run_ipopt(ctx, mu0, B0, ca))
            for o in outs:
                results.setdefault(o.solver, []).append(o)
        ipopt = results.get("IPOPT")
        ipopt_t = statistics.median(o.time_s for o in ipopt) if ipopt else None
        for name, outs in results.items():
            med_t = statistics.median(o.time_s for o in outs)
            rows.append((
                n, name, med_t, sum(o.success for o in outs) / len(outs),
                statistics.median(o.residual_rel for o in outs),
                sum(o.follows for o in outs) / len(outs),
                med_t / ipopt_t if ipopt_t else math.nan,
                compile_s if name == "SCP" else 0.0,
            ))
        print(f"n = {n}: done", flush=True)
    print()
    print(f"{'n':>3} {'solver':<7} {'median time':>12} {'success':>8} {'median |lambda|/k':>18} "
          f"{'stable & follows':>17} {'time / IPOPT':>13} {'compile':>8}")
    for n, name, t, succ, res, fol, ratio, comp in rows:
        comp_s = f"{comp:7.2f}s" if comp else ""
        print(f"{n:>3} {name:<7} {t * 1e3:>10.1f}ms {succ:>8.0%} {res:>18.2e} {fol:>17.0%} "
              f"{ratio:>13.2f} {comp_s:>8}")


if __name__ == "__main__":
    main()
