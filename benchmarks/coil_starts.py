"""Coil designs from starts that do not inherit the uniform design's magnetisation (issue 19).

Every coil design the service makes (`command_scp.design_coils_scp`) starts from the best
uniform design's magnetisation; on the S-curve those designs cluster at 0.315-0.33 mm where
0.306 mm would halve the uniform error. This script asks whether another magnetisation
(another basin of the coil problem) does better. Per path and per start it runs the coil
design's own pipeline from that start: the start's commands judged by their exact insertion,
the reached-shape SCP over (mu, I) (`reached_scp`, the service's iterations and first
radius), then, where that has not halved the uniform design's error, the continuation in
the limits (`limit_continuation`, the service's stages), kept when admissible and better.
Where the SCP's end is not admissible, this script scales it into the limits and runs the
SCP again from it (whether or not it was over the field limit: within it the scaling changes
nothing and the second SCP starts with fresh trust radii). The solver did not until stop 22
(it scaled the starts, not the SCP's end), which is why this script's 0.527 mm on s8 (the
16-start uniform design's third other candidate, start 2: its SCP ends at 0.527 over the
field limit, scaled 0.528, then 0.527 admissible) was not reproduced there; the solver now
rescues an end over the field limit the same way (`design_coils_scp`, ``rescue_ends``).
A start is a magnetisation and its commands, both judged; with a magnetisation alone the
commands are the better (admissible first, then RMS) of

* the fields of the uniform design at that magnetisation (solvers.design.design with
  ``magnetization_mode`` "fixed": its torque and reached-shape phases), fitted by the coils
  (`commands.fit_fields`), and
* the torque-phase currents at that magnetisation (`torque_phase_currents`, the solver's
  START_SMOOTHING: 10 before stop 23, 0.025 in its dimensionless weight since, the same).

Starts (``--starts``, comma-separated):

``today``     the service's: the uniform design's magnetisation and fields
``cands``     the uniform design's other candidates (their magnetisation and fields)
``axial``     every moment along the segment's axis (the planar design's start 0)
``lsq``       the axial magnetisation with the least-squares fields (the tip-driven
              baseline the uniform design judges)
``relax``     the magnetisation read off the Shor relaxation (solvers/starts.py)
``refit``     alternation from today's coil design: its currents kept, the magnetisation
              that best balances the torques at the desired shapes in that field
              (multi-start least squares over the moments' angles), then the pipeline
              from that magnetisation with the kept currents and with its own
``random``    ``--random N`` seeded random magnetisations (seed 100 + i)
``flips``     today's coil design with one segment's moment reversed (each segment in
              turn), its currents kept and its own torque-phase currents
``chain``     ``--random N`` hops as ``hops`` (seed 300 + i), each from the best
              admissible design so far (monotonic basin hopping)
``hops``      ``--random N`` perturbations of today's coil design's moment angles (normal,
              ``--sigma`` rad, seed 200 + i), the same commands as ``flips``

Prints per start: the start's RMS, the SCP's, the final (after the continuation where it
ran), admissible, and this process's CPU time [s]; every final design's commands checked
to keep the current box and power limit. Paths: ``--paths S,s6,s8`` (the S-curve request
tests/data/s_curve.json and benchmarks/_direction_paths.py's; ``s7/5`` etc. its CHECK_PATHS and
FRESH_PATHS); the uniform design is the
request's own, or with ``--uniform-starts N`` the better of it and one with N starts.

    python benchmarks/coil_starts.py [--paths S,s6,s8] [--starts today,axial,...]
                                     [--random 3] [--uniform-starts 16]
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from _direction_paths import (  # benchmarks/, the script's folder
    CHECK_PATHS,
    FRESH_PATHS,
    path_request,
)
from scipy.optimize import least_squares

from api_schemas import DesignRequest
from service import convert
from service.settings import Settings
from solvers import actuators, command_scp
from solvers.command_scp import (
    CONTINUATION,
    CONTINUATION_FINAL_ITERATIONS,
    CONTINUATION_ITERATIONS,
    CONTINUATION_WHEN_ABOVE,
    REACHED_ITERATIONS,
    REACHED_RADIUS,
    START_SMOOTHING,
    _Problem,
    judge,
    limit_continuation,
    reached_scp,
    scaled_start,
    torque_phase_currents,
)
from solvers.commands import CurrentTorqueModel, fit_fields
from solvers.design import design
from solvers.errors import ProblemError
from solvers.model import axial_magnetization
from solvers.scp import SCPOptions
from solvers.starts import relaxation_magnetization

HERE = Path(__file__).resolve().parent
S_CURVE = HERE.parent / "tests" / "data" / "s_curve.json"
SETTINGS = Settings()
CAPS = convert.SolverCaps(SETTINGS.max_starts, SETTINGS.max_iterations, SETTINGS.max_time_limit_s)
PATH_ARGS = {"s6": ("s", 6, 1), "s8": ("s", 8, 2), "cu5": ("curl", 5, 3), "z6": ("z", 6, 4)}
# coil_designs.py's names of the check and fresh paths: kind[:2], n, /seed
PATH_ARGS |= {f"{k[:2]}{n}/{sd}": (k, n, sd) for k, n, sd in CHECK_PATHS + FRESH_PATHS}


def rank(j) -> tuple[bool, float]:
    return (not j.admissible, j.rms)


class Case:
    """One path: its problem, the uniform design, the coil system and the judging problem."""

    def __init__(self, name: str, uniform_starts: int | None = None) -> None:
        if name == "S":
            body = json.loads(S_CURVE.read_text())
        else:
            body, _ = path_request(*PATH_ARGS[name])
        req = DesignRequest.model_validate(body)
        self.name = name
        self.problem = convert.to_problem(req, max_segments=SETTINGS.max_segments)
        self.options, _, _ = convert.to_options(req.solver, CAPS)
        self.source = actuators.builtin()["eight_coil"][1]
        p = self.problem
        self.uniform = design(p, self.options)
        if uniform_starts:  # the better of the request's own starts and these
            more = design(p, replace(self.options, starts=uniform_starts))
            if (not more.assessment.admissible, more.metrics.shape_rms) < (
                not self.uniform.assessment.admissible, self.uniform.metrics.shape_rms
            ):
                self.uniform = more
        self.uniform_rms = float(self.uniform.metrics.shape_rms)
        self.prob = _Problem(
            p.tentacle, p.environment, p.desired, self.source, max_field_t=p.max_field,
            obstacles=tuple(p.obstacles), min_clearance=p.min_clearance,
        )
        self.model = CurrentTorqueModel(
            p.tentacle, p.environment, p.desired, self.source, stability=False
        )

    def commands_for(self, mu: np.ndarray, fields: np.ndarray | None) -> list[tuple[str, object]]:
        """Judged starts at ``mu``: its fields fitted by the coils (the fixed-magnetisation
        uniform design's when ``fields`` is None) and its torque-phase currents."""
        p = self.problem
        if fields is None:
            fixed = replace(p, magnetization_mode="fixed", fixed_magnetization=mu)
            fields = design(fixed, self.options).fields
        out = []
        cmd = fit_fields(self.model, np.asarray(fields), max_field_t=p.max_field)
        out.append(("fields fitted", judge(self.prob, mu, cmd, 0.0, None)))
        try:
            cmd = torque_phase_currents(
                self.model, mu, max_field_t=p.max_field, smoothing=START_SMOOTHING[0]
            )
            out.append(("torque phase", judge(self.prob, mu, cmd, 0.0, None)))
        except ProblemError:
            pass
        return out

    def hop_starts(self, mu: np.ndarray, pt) -> list[tuple[str, object]]:
        """Judged starts at ``mu``: ``pt``'s currents kept, and mu's torque-phase currents."""
        out = [("kept currents", judge(self.prob, mu, pt.commands, 0.0, None))]
        try:
            cmd = torque_phase_currents(
                self.model, mu, max_field_t=self.problem.max_field, smoothing=START_SMOOTHING[0]
            )
            out.append(("torque phase", judge(self.prob, mu, cmd, 0.0, None)))
        except ProblemError:
            pass
        return out

    def pipeline(self, judged: list[tuple[str, object]]):
        """The coil design's pipeline from the best of ``judged``: (start, SCP, final)."""
        p = self.problem
        _, start = min(judged, key=lambda s: rank(s[1]))
        out = reached_scp(
            p.tentacle, p.environment, p.desired, self.source, start.mu, start.commands,
            max_field_t=p.max_field, obstacles=tuple(p.obstacles), min_clearance=p.min_clearance,
            max_iterations=REACHED_ITERATIONS, options=SCPOptions(initial_radius=REACHED_RADIUS),
            start=start,
        )
        best = out.best if rank(out.best) < rank(start) else start
        if not best.admissible:  # the service's rescue: scaled into the field limit, the SCP
            scaled = scaled_start(self.prob, best, self.source, p.max_field, None)
            again = reached_scp(
                p.tentacle, p.environment, p.desired, self.source, scaled.mu, scaled.commands,
                max_field_t=p.max_field, obstacles=tuple(p.obstacles),
                min_clearance=p.min_clearance, max_iterations=REACHED_ITERATIONS,
                options=SCPOptions(initial_radius=REACHED_RADIUS), start=scaled,
            )
            for pt in (scaled, again.best):
                if rank(pt) < rank(best):
                    best = pt
        scp = best
        if best.rms > CONTINUATION_WHEN_ABOVE * self.uniform_rms:
            cont = limit_continuation(
                self.prob, best, CONTINUATION, False, None,
                CONTINUATION_ITERATIONS, CONTINUATION_FINAL_ITERATIONS,
            )
            if cont.best is not None and cont.best.admissible and rank(cont.best) < rank(best):
                best = cont.best
        return start, scp, best


def refit_magnetization(case: Case, mu0: np.ndarray, currents: np.ndarray, tries: int = 24):
    """The magnetisation (|mu_s| = C, in-plane) minimising the torque residual at the desired
    shapes with ``currents`` fixed (affine in mu: least squares over the moments' angles,
    from ``mu0``'s angles and ``tries`` seeded random ones; the best kept)."""
    model, C = case.model, case.problem.tentacle.moment_magnitude
    n = model.n
    c_all = np.concatenate(model.c) / model.k_ref
    J_all = np.vstack([model.moment_jacobian(k, currents[k - 1]) for k in range(1, n + 1)])
    J_all = J_all / model.k_ref

    def res(a: np.ndarray) -> np.ndarray:
        mu = C * np.column_stack([np.cos(a), np.sin(a)])
        return c_all + J_all @ mu.ravel()

    rng = np.random.default_rng(7)
    best = None
    a0 = np.arctan2(mu0[:, 1], mu0[:, 0])
    for i in range(tries + 1):
        a = a0 if i == 0 else rng.uniform(-np.pi, np.pi, n)
        sol = least_squares(res, a, method="lm")
        if best is None or sol.cost < best.cost:
            best = sol
    a = best.x
    return C * np.column_stack([np.cos(a), np.sin(a)]), float(np.linalg.norm(res(a0))), float(
        np.linalg.norm(res(a))
    )


def limits_kept(case: Case, commands: np.ndarray) -> bool:
    src = case.source
    box = src.max_current_a is None or float(np.abs(commands).max()) <= src.max_current_a
    power = src.max_power_w is None or max(src.power_w(c) for c in commands) <= src.max_power_w
    return bool(box and power)


def row(case: Case, label: str, result, cpu: float) -> None:
    start, scp, best = result
    print(
        f"{case.name:<4} {label:<44} {start.rms * 1e3:>7.3f} {scp.rms * 1e3:>7.3f} "
        f"{best.rms * 1e3:>7.3f} {best.admissible!s:>5} {limits_kept(case, best.commands)!s:>6} "
        f"{cpu:>6.1f}",
        flush=True,
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--paths", default="S")
    ap.add_argument("--starts", default="today,axial,lsq,relax,cands,refit")
    ap.add_argument("--random", type=int, default=0)
    ap.add_argument("--max-candidates", type=int, default=4)
    ap.add_argument("--sigma", type=float, default=0.3)
    ap.add_argument("--uniform-starts", type=int, default=None,
                    help="also a uniform design with this many starts, the better one kept")
    ap.add_argument("--seed-base", type=int, default=None, help="hops' and chains' first seed")
    args = ap.parse_args()
    # the kernels compiled before any design's clock starts: on a cold numba cache they
    # compiled inside the first designs and cut their 20 s limits (a uniform design of
    # 17 mm instead of 0.8-1.0 in one run), so the table depended on the cache's warmth
    from solvers.forward import compile_kernels

    compile_kernels(spatial=False)
    hop0 = 200 if args.seed_base is None else args.seed_base
    chain0 = 300 if args.seed_base is None else args.seed_base
    wanted = [s.strip() for s in args.starts.split(",") if s.strip()]
    print(f"{'path':<4} {'start':<44} {'start':>7} {'scp':>7} {'final':>7} {'adm':>5} "
          f"{'limits':>6} {'cpu s':>6}   (RMS mm)")
    for name in args.paths.split(","):
        c0 = time.process_time()
        case = Case(name, args.uniform_starts)
        u = case.uniform
        print(f"{name:<4} uniform design {case.uniform_rms * 1e3:.3f} mm "
              f"(CPU {time.process_time() - c0:.1f} s, {len(u.candidates)} candidates)", flush=True)
        today = None
        for what in wanted:
            jobs: list[tuple[str, object]] = []
            if what == "today":
                jobs.append(("today: the uniform design", (u.magnetization, u.fields)))
            elif what == "cands":
                others = [c for c in u.candidates if c.label != u.selected]
                others.sort(key=lambda c: (c.bad_steps, c.score))
                for c in others[: args.max_candidates]:
                    jobs.append((f"cand: {c.label[:38]}", (c.magnetization, c.fields)))
            elif what == "axial":
                mu = axial_magnetization(case.problem.tentacle, case.problem.environment)
                jobs.append(("axial", (mu, None)))
            elif what == "lsq":
                lsq = [c for c in u.candidates if "least" in c.label.lower()]
                for c in lsq[:1]:
                    jobs.append((f"lsq: {c.label[:38]}", (c.magnetization, c.fields)))
            elif what == "relax":
                mu = relaxation_magnetization(case.problem)
                if mu is not None:
                    jobs.append(("relaxation magnetisation", (mu, None)))
            elif what == "random":
                C, n = case.problem.tentacle.moment_magnitude, case.problem.tentacle.n_segments
                for i in range(args.random):
                    a = np.random.default_rng(100 + i).uniform(-np.pi, np.pi, n)
                    jobs.append((f"random {100 + i}",
                                 (C * np.column_stack([np.cos(a), np.sin(a)]), None)))
            elif what in ("flips", "hops", "chain"):
                if today is None:
                    c0 = time.process_time()
                    today = case.pipeline(case.commands_for(u.magnetization, u.fields))
                    row(case, "today (for hops)", today, time.process_time() - c0)
                pt = today[2]
                n = case.problem.tentacle.n_segments
                variants = []
                if what == "chain":  # monotonic basin hopping: hop from the best so far
                    for i in range(args.random):
                        c0 = time.process_time()
                        d = np.random.default_rng(chain0 + i).normal(0.0, args.sigma, n)
                        res = case.pipeline(case.hop_starts(command_scp._rotate(pt.mu, d), pt))
                        row(case, f"chain hop {chain0 + i} from {pt.rms * 1e3:.3f}", res,
                            time.process_time() - c0)
                        if res[2].admissible and res[2].rms < pt.rms:
                            pt = res[2]
                    continue
                if what == "flips":
                    for s_ in range(n):
                        mu = pt.mu.copy()
                        mu[s_] *= -1.0
                        variants.append((f"flip segment {s_ + 1}", mu))
                else:
                    for i in range(args.random):
                        d = np.random.default_rng(hop0 + i).normal(0.0, args.sigma, n)
                        variants.append((f"hop {hop0 + i} (sigma {args.sigma:g})",
                                         command_scp._rotate(pt.mu, d)))
                for label, mu in variants:
                    c0 = time.process_time()
                    row(case, label, case.pipeline(case.hop_starts(mu, pt)),
                        time.process_time() - c0)
                continue
            elif what == "refit":
                if today is None:
                    c0 = time.process_time()
                    today = case.pipeline(case.commands_for(u.magnetization, u.fields))
                    row(case, "today (for refit)", today, time.process_time() - c0)
                for src_label, pt in (("SCP", today[1]), ("final", today[2])):
                    c0 = time.process_time()
                    mu, r0, r1 = refit_magnetization(case, pt.mu, pt.commands)
                    kept = [("kept currents", judge(case.prob, mu, pt.commands, 0.0, None))]
                    judged = kept + case.commands_for(mu, None)
                    label = f"refit of {src_label} (torque res {r0:.3g} -> {r1:.3g})"
                    row(case, label, case.pipeline(judged), time.process_time() - c0)
                continue
            for label, (mu, fields) in jobs:
                c0 = time.process_time()
                result = case.pipeline(case.commands_for(np.asarray(mu), fields))
                if what == "today":
                    today = result
                row(case, label, result, time.process_time() - c0)


if __name__ == "__main__":
    main()
