"""The paper's Table I for this project's designs, in the design's own model and on the rod.

Not a test: a script that prints tables. Run:

    OPENBLAS_NUM_THREADS=1 /work/venv/bin/python benchmarks/table1.py [--random 8] [--seed 0]

Every design is made as the service makes it: a DesignRequest (a built-in scenario,
solvers/scenarios/*.json, or a random path), converted by service.convert.to_problem /
to_options under the default server caps, then solvers.design.design. So the default design
is the service's default: its tentacle (today 2 links per segment, consistent springs), its
solver settings (the scenario's starts and seed, the request's default iterations and time
limit) and the tip-driven baseline it is compared with.

Every error is measured at the same points, the paper's: per insertion step k, the k
segment centres (arclength (j - 1/2) dl) and the tip, against the desired chain of one link
per segment (all desired chains have their joints on the same path polyline). A shape of
any resolution (the design's chain, the rod) is sampled there by solvers.rod.points_at.

* Table I (the paper): rows tip RMS / full-shape RMS / final tip error, x axis, mm, for
  A-D and A* (the tip-driven baseline of the design of A). Per scenario Gd-G (the paper:
  FEA; here the continuum rod, solvers/rod.py, 64 elements per segment, applied to the
  design's magnetisation and fields) and Gd-Ga (the design's own chain model).
* Variants: the rod's full-shape RMS, x and 2-D, of the default design, designs with one
  link per segment and the paper's springs (the paper's model), with 4 links per segment
  (consistent), with ``solver.refine_on_rod``, the tip-driven baselines of the default
  and the refined design (fields optimised for the shape they reach: the strong catheter
  the service compares with), and the plain tip-driven catheter "tip LS" (axial magnets,
  per-step least-squares fields at the desired shapes: what a catheter without this tool
  gets); for the scenarios and ``--random N`` random paths (4 chords of
  14 mm, joint angles uniform in +-12 degrees from a seeded generator, no obstacles,
  otherwise the default request: kinked at every joint, which no rod follows exactly) and
  ``--smooth N`` smooth ones (benchmarks/_paths.py: a curvature of three sine modes, 4-12
  degrees of turn per segment, 50 points per segment, as a planning tool sends a spline).
* Below them: designs that ended at their time limit, rod insertions that did not converge
  and designs that on the rod are not admissible (a step unstable, snapping through or
  touching an obstacle: a number in the tables is then not the whole story).
* Timings (medians over all paths): the whole default design, and one rod validation
  (solvers.rod.check_on_rod, what the service runs for ``validate: true``).
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

import numpy as np
from _paths import smooth_path  # benchmarks/, the script's folder

from api_schemas import DesignRequest
from service import convert
from service.settings import Settings
from solvers.design import bad_steps, design, tip_driven_design
from solvers.metrics import compute_metrics_from_centres, desired_shape_points
from solvers.model import Environment, kinematics
from solvers.problem import DesignProblem, at_resolution
from solvers.result import DesignStatus, Metrics, Shape
from solvers.rod import check_on_rod, points_at, rod_insertion
from solvers.scenarios import load_scenario

SCENARIOS = ("A*", "A", "B", "C", "D")
# the paper's Table I [mm]: (Gd - G (FEA), Gd - Ga (rigid link)) x (tip, full shape, final tip)
PAPER = {
    "A*": ((2.0, 2.5, 2.7), (1.4, 1.97, 2.34)),
    "A": ((2.0, 1.3, 1.7), (0.14, 0.19, 0.04)),
    "B": ((4.3, 2.2, 6.6), (0.10, 0.17, 0.10)),
    "C": ((4.0, 3.1, 6.4), (0.38, 0.23, 0.16)),
    "D": ((2.2, 1.2, 2.3), (0.02, 0.03, 0.01)),
}
ROWS = ("Tip deflection", "Full-shape deflection", "Final tip position")
VARIANTS = {  # name: request changes (tentacle, solver)
    "default": ({}, {}),
    "L1 paper": ({"links_per_segment": 1, "stiffness_rule": "paper"}, {}),
    "L4 cons": ({"links_per_segment": 4, "stiffness_rule": "consistent"}, {}),
    "refined": ({}, {"refine_on_rod": True}),
}
COLUMNS = ("default", "L1 paper", "L4 cons", "refined", "base", "base ref", "tip LS")
SETTINGS = Settings()
CAPS = convert.SolverCaps(SETTINGS.max_starts, SETTINGS.max_iterations, SETTINGS.max_time_limit_s)


def scenario_body(name: str) -> dict[str, Any]:
    meta = ("name", "title", "description")
    return {k: v for k, v in load_scenario(name).items() if k not in meta}


def random_body(rng: np.random.Generator) -> dict[str, Any]:
    q = np.radians(rng.uniform(-12.0, 12.0, 4))
    joints = kinematics(q, 0.014, Environment().e_ins).p
    return {"path": {"points_m": joints.tolist()}, "tentacle": {"n_segments": 4}}


def smooth_body(rng: np.random.Generator) -> dict[str, Any]:
    """A smooth 4-segment path sampled densely, as a planning tool sends a spline."""
    return {"path": {"points_m": smooth_path(rng, 4)}, "tentacle": {"n_segments": 4}}


def service_design(body: dict[str, Any], tentacle: dict, solver: dict):
    """(problem, result, wall time [s]) of the request with these changes, as the service
    converts and designs it."""
    body = {
        **body,
        "tentacle": {**body.get("tentacle", {}), **tentacle},
        "solver": {**body.get("solver", {}), **solver},
    }
    request = DesignRequest.model_validate(body)
    problem = convert.to_problem(request, max_segments=SETTINGS.max_segments)
    options, _, _ = convert.to_options(request.solver, CAPS)
    t0 = time.perf_counter()
    result = design(problem, options)
    return problem, result, time.perf_counter() - t0


def at_paper_points(shapes: tuple[Shape, ...], paper: DesignProblem) -> Metrics:
    """Table I errors of shapes of any resolution at the segment centres and tips."""
    dl = paper.tentacle.segment_length
    pc, pt, dc, dt = [], [], [], []
    for s in shapes:
        k = s.step
        pc.append(points_at(s, dl, dl * (np.arange(k) + 0.5)))
        pt.append(points_at(s, dl, np.array([k * dl]))[0])
        d = desired_shape_points(paper.desired, paper.tentacle, k)
        dc.append(0.5 * (d[:-1] + d[1:]))
        dt.append(d[-1])
    return compute_metrics_from_centres(pc, pt, dc, dt, 0.0, paper.tentacle.reference_stiffness)


def on_rod(problem: DesignProblem, paper: DesignProblem, mu, B, notes: dict, tag: str):
    """The rod's Table I errors; notes what did not converge or is not admissible."""
    ins = rod_insertion(problem.tentacle, problem.environment, mu, B, problem.obstacles)
    if not ins.success:
        notes["rod insertions that did not converge everywhere"].append(tag)
    if bad_steps(ins.shapes):
        notes["on the rod unstable, snapping through or touching"].append(tag)
    return at_paper_points(ins.shapes, paper)


def mm(m: Metrics) -> tuple[float, float, float]:
    return (m.tip_rms_x * 1e3, m.shape_rms_x * 1e3, m.final_tip_x * 1e3)


def print_table(title: str, cols: dict[str, tuple[tuple[float, ...], tuple[float, ...]]]) -> None:
    print(f"\n{title}")
    print(f"{'':24}" + "".join(f"{'Scenario ' + s:>16}" for s in cols))
    print(f"{'':24}" + "".join(f"{'Gd-G':>8}{'Gd-Ga':>8}" for _ in cols))
    for r, label in enumerate(ROWS):
        print(f"{label:24}" + "".join(f"{g[r]:8.2f}{ga[r]:8.2f}" for g, ga in cols.values()))


def median(xs: list[float]) -> float:
    return statistics.median(xs) if xs else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--random", type=int, default=8, help="random paths for the variants")
    ap.add_argument("--smooth", type=int, default=8, help="smooth random paths for the variants")
    ap.add_argument("--seed", type=int, default=0, help="seed of the random paths")
    ap.add_argument("--no-variants", action="store_true", help="Table I only")
    args = ap.parse_args()

    rng = np.random.default_rng(args.seed)
    cases = [(s, scenario_body(s)) for s in "ABCD"]
    cases += [(f"R{i}", random_body(rng)) for i in range(0 if args.no_variants else args.random)]
    cases += [(f"S{i}", smooth_body(rng)) for i in range(0 if args.no_variants else args.smooth)]
    t_design: list[float] = []
    t_validate: list[float] = []
    table: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {}
    service_view: list[str] = []
    rows: list[tuple[str, dict[str, Metrics]]] = []
    notes: dict[str, list[str]] = {
        "rod insertions that did not converge everywhere": [],
        "on the rod unstable, snapping through or touching": [],
    }
    time_limited: list[str] = []

    for name, body in cases:
        row: dict[str, Metrics] = {}
        for variant, (tentacle, solver) in VARIANTS.items():
            if args.no_variants and variant != "default":
                continue
            p, res, dt = service_design(body, tentacle, solver)
            if res.status is DesignStatus.TIME_LIMIT:
                time_limited.append(f"{name} {variant}")
            paper = at_resolution(p, 1)
            tag = f"{name} {variant}"
            row[variant] = on_rod(p, paper, res.magnetization, res.fields, notes, tag)
            base = res.baseline
            if base is not None and variant in ("default", "refined"):
                key = "base" if variant == "default" else "base ref"
                tag = f"{name} {key}"
                row[key] = on_rod(p, paper, base.magnetization, base.fields, notes, tag)
            if variant != "default":
                continue
            t_design.append(dt)
            row["tip LS"] = on_rod(p, paper, *tip_driven_design(p), notes, f"{name} tip LS")
            runs = []
            for _ in range(3):
                t0 = time.perf_counter()
                check = check_on_rod(p, res)
                runs.append(time.perf_counter() - t0)
            t_validate.append(median(runs))
            if name in SCENARIOS:
                table[name] = (mm(row["default"]), mm(at_paper_points(res.shapes, paper)))
                own, rod = res.metrics.shape_rms_x, check.metrics.shape_rms_x
                service_view.append(f"{name} {1e3 * own:.3f}/{1e3 * rod:.3f}")
                if name == "A" and base is not None:
                    table["A*"] = (mm(row["base"]), mm(at_paper_points(base.shapes, paper)))
        rows.append((name, row))
        if not args.no_variants:
            print(f"{name}: " + ", ".join(f"{k} {1e3 * row[k].shape_rms_x:.3f}" for k in COLUMNS
                                          if k in row) + " mm (rod, full shape, x)", flush=True)

    print_table("the paper's Table I [mm] (Gd-G: FEA, Gd-Ga: rigid link)", PAPER)
    print_table(
        "This project, default design as the service makes it [mm] (Gd-G: rod model, 64 "
        "elements/segment; Gd-Ga: the design's own chain model; A*: its tip-driven baseline)",
        {s: table[s] for s in SCENARIOS},
    )
    red = 1.0 - table["A"][0][1] / table["A*"][0][1]
    print(f"Rod full-shape reduction A vs A*: {100 * red:.0f} % (paper, FEA: 48 %)")
    print("As the service reports them (own link centres), full-shape RMS x, design model/rod "
          "[mm]: " + ", ".join(service_view))

    if not args.no_variants:
        for label, attr in (("x", "shape_rms_x"), ("2-D", "shape_rms")):
            print(f"\nRod full-shape RMS, {label} [mm] (rod at the segment centres vs desired)")
            print(f"{'path':8}" + "".join(f"{k:>10}" for k in COLUMNS) + f"{'red.':>7}"
                  + f"{'red.LS':>7}")
            groups: dict[str, list[dict[str, float]]] = {"scen": [], "rand": [], "smooth": []}
            for name, row in rows:
                v = {k: 1e3 * getattr(row[k], attr) for k in COLUMNS if k in row}
                group = "scen" if name in "ABCD" else "rand" if name[0] == "R" else "smooth"
                groups[group].append(v)
                cells = "".join(f"{v[k]:10.3f}" if k in v else f"{'-':>10}" for k in COLUMNS)
                print(f"{name:8}{cells}{100 * (1 - v['default'] / v['base']):6.0f}%"
                      f"{100 * (1 - v['default'] / v['tip LS']):6.0f}%")
            for g, vals in groups.items():
                if vals:
                    means = {k: float(np.mean([v[k] for v in vals if k in v])) for k in COLUMNS}
                    print(f"{'mean ' + g:8}" + "".join(f"{means[k]:10.3f}" for k in COLUMNS)
                          + f"{100 * (1 - means['default'] / means['base']):6.0f}%"
                          + f"{100 * (1 - means['default'] / means['tip LS']):6.0f}%")
        print("default = the service's default request (L = 2, consistent springs); base = its "
              "tip-driven baseline; base ref = the baseline of the refine_on_rod design; "
              "tip LS = the plain tip-driven catheter (axial magnets, least-squares fields at "
              "the desired shapes); red. = 1 - default / base; red.LS = 1 - default / tip LS")
    if time_limited:
        print(f"designs that ended at their time limit: {', '.join(time_limited)}")
    for what, tags in notes.items():
        if tags:
            print(f"{what}: {', '.join(tags)}")
    print(
        f"\nTimings (medians over {len(cases)} paths): default design {median(t_design):.2f} s "
        f"(max {max(t_design):.2f} s); rod validation (check_on_rod, 64 elements/segment) "
        f"{1e3 * median(t_validate):.0f} ms (max {1e3 * max(t_validate):.0f} ms)"
    )


if __name__ == "__main__":
    main()
