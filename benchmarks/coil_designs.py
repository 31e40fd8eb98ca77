"""Design over coil currents vs the best homogeneous-field design, on scenarios A-E.

    python benchmarks/coil_designs.py [--scenarios ABCDE] [--request FILE ...]
                                      [--actuator eight_coil] [--seeds 0,5] [--service]

Per scenario (the request as the service converts it): the project's design in a uniform
field (solvers.design.design, the SCP with its defaults; with ``--seeds`` one design per
solver seed, the best kept: admissible first, then the full-shape RMS) and the coil design
of the service (`command_scp.design_coils_scp`: the reached-shape SCP over (mu, I)) with
the built-in eight-coil system, on the same desired path, obstacles, field limit (|B| at
every link centre) and stability default; the coil design starts from the uniform design
(its magnetisation, and its fields realised by the coils) and from smoothed torque-phase
currents. ``--service`` adds, per path, the whole design as the service runs it
(solvers.design.design of the request with the coil system as its source, the request's own
``solver.time_limit_s``, default 20 s: the uniform design in half of it, then the coil
design to the whole), its status, RMS and times. Times: wall clock and this process's CPU
time (the shared machine's load inflates the wall clock, not the CPU time). Each row:
full-shape RMS of the reached shapes [mm] (DESIGN §4's 2-D shape_rms), whether the design
is admissible, wall and CPU time [s], and for the
coils the ratio of RMS to the uniform design's, the candidate chosen, the largest |B| at any
link, the peak current and power, and the largest relative error of the claimed
``field_at_links`` against magpylib ``Circle`` objects built here (independent of
solvers/_fields.py). The targets of issue 19: on paths where the homogeneous design misses
by more than 0.5 mm a coil design halves the error at the same maximum field; claimed fields
within 1 %. ``realised``: the RMS [mm] the uniform design reaches when its fields are made
by the coils (`commands.fit_fields`), i.e. what the coil field's variation along the
tentacle costs it.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from actuators import magpylib_field  # benchmarks/, the script's folder

from api_schemas import DesignRequest
from service import convert
from service.settings import Settings
from solvers import actuators
from solvers.command_scp import design_coils_scp
from solvers.design import design
from solvers.scenarios import load_scenario

SETTINGS = Settings()
CAPS = convert.SolverCaps(SETTINGS.max_starts, SETTINGS.max_iterations, SETTINGS.max_time_limit_s)


def scenario_body(name: str) -> dict[str, Any]:
    meta = ("name", "title", "description")
    return {k: v for k, v in load_scenario(name).items() if k not in meta}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenarios", default="ABCDE")
    ap.add_argument("--request", nargs="*", default=[], help="design request JSON files")
    ap.add_argument("--actuator", default="eight_coil")
    ap.add_argument("--seeds", default="", help="uniform designs at these seeds, best kept")
    ap.add_argument("--service", action="store_true", help="also the design as the service runs it")
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    bodies = [(name, scenario_body(name)) for name in args.scenarios]
    bodies += [(Path(f).stem[:3], json.loads(Path(f).read_text())) for f in args.request]
    src = actuators.builtin()[args.actuator][1]
    print(
        f"{'sc':<3} {'design':<9} {'rms mm':>8} {'adm':>4} {'time s':>7} {'cpu s':>6} {'/unif':>6} "
        f"{'max|B| mT':>9} {'max|I| A':>8} {'P W':>7} {'field err':>9} {'realised':>8}  selected"
    )
    for name, body in bodies:
        request = DesignRequest.model_validate(body)
        problem = convert.to_problem(request, max_segments=SETTINGS.max_segments)
        options, _, _ = convert.to_options(request.solver, CAPS)
        t0, c0 = time.perf_counter(), time.process_time()
        picks = [replace(options, seed=sd) for sd in seeds] or [options]
        runs = [(o.seed, design(problem, o)) for o in picks]
        t_uni = (time.perf_counter() - t0) / len(runs)  # per uniform design
        c_uni = (time.process_time() - c0) / len(runs)
        seed, uni = min(runs, key=lambda r: (not _admissible(r[1]), r[1].metrics.shape_rms))
        rms_u = uni.metrics.shape_rms
        adm_u = _admissible(uni)
        bmax_u = float(np.linalg.norm(uni.fields, axis=1).max())
        print(
            f"{name:<3} {'uniform':<9} {rms_u * 1e3:>8.3f} {adm_u!s:>4} {t_uni:>7.1f} "
            f"{c_uni:>6.1f} {'':>6} {bmax_u * 1e3:>9.2f}"
            + (f"  best of seeds {seeds}: seed {seed}" if len(runs) > 1 else ""),
            flush=True,
        )
        kw = {
            "max_field_t": problem.max_field,
            "obstacles": tuple(problem.obstacles),
            "min_clearance": problem.min_clearance,
            "uniform_design": (uni.magnetization, uni.fields),
        }
        c0 = time.process_time()
        res = design_coils_scp(problem.tentacle, problem.environment, problem.desired, src, **kw)
        _row(name, f"{args.actuator[:5]} scp", res, src, problem, rms_u, time.process_time() - c0)
        if args.service:
            t0, c0 = time.perf_counter(), time.process_time()
            out = design(replace(problem, source=src), options)
            print(
                f"{name:<3} {'service':<9} {out.metrics.shape_rms * 1e3:>8.3f} "
                f"{_admissible(out)!s:>4} {time.perf_counter() - t0:>7.1f} "
                f"{time.process_time() - c0:>6.1f} {out.metrics.shape_rms / rms_u:>6.2f}  "
                f"status {out.status.value} (time limit {options.time_limit_s:g} s)",
                flush=True,
            )


def _admissible(result) -> bool:
    return bool(result.assessment.admissible) if result.assessment is not None else False


def _row(name, label, res, src, problem, rms_u, cpu) -> None:
    worst = bmax = 0.0
    for s in res.shapes:
        pts = np.column_stack(
            [s.centres, np.zeros(s.step * problem.tentacle.links_per_segment)]
        )
        ref = magpylib_field(src, res.commands[s.step - 1], pts)[:, :2]
        rel = np.linalg.norm(s.field_at_links - ref, axis=1) / np.linalg.norm(ref, axis=1)
        worst = max(worst, float(rel.max()))
        bmax = max(bmax, float(np.linalg.norm(s.field_at_links, axis=1).max()))
    power = max(src.power_w(c) for c in res.commands)
    # the uniform design realised by the coils: what the field's non-uniformity costs
    realised = next(c[1] for c in res.candidates if c[0] == "the uniform design realised")
    rms_c = res.metrics.shape_rms
    print(
        f"{name:<3} {label:<9} {rms_c * 1e3:>8.3f} "
        f"{res.assessment.admissible!s:>4} {res.solve_time_s:>7.1f} {cpu:>6.1f} "
        f"{rms_c / rms_u:>6.2f} {bmax * 1e3:>9.2f} {np.abs(res.commands).max():>8.2f} "
        f"{power:>7.0f} {worst:>9.1e} {realised * 1e3:>8.3f}  {res.selected}",
        flush=True,
    )


if __name__ == "__main__":
    main()
