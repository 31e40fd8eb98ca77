"""The paper's Table I for this project's designs, in the rigid-link model and the rod model.

Not a test: a script that prints tables. Run:

    OPENBLAS_NUM_THREADS=1 /work/venv/bin/python benchmarks/table1.py [--random 8] [--seed 0]

What it computes, for the built-in scenarios A-D (solvers/scenarios/*.json, built as the
service builds them: desired_from_points(points, Tentacle(), Environment(), n_segments=4),
the scenario's obstacles and solver settings) and A* (the tip-driven baseline on A):

* Table I (PAPER.md): rows tip RMS / full-shape RMS / final tip error, x axis, mm;
  per scenario Gd-G (the paper: FEA; here: the continuum rod model, solvers/rod.py, 64
  elements per segment) and Gd-Ga (the rigid-link model). Printed three times: the paper's
  numbers; this project's default design (rigid-link, one link per segment, the paper's
  spring rule; A* its tip-driven baseline); the same designs refined on the rod
  (solvers/refine.py; A*: the baseline's fields refined on the rod, magnetisation axial),
  whose Gd-Ga is the rigid-link model's forward simulation of the refined design.
* Variants: the rod model's full-shape RMS (x) of (i) the default design, (ii) designs with
  2 and 4 links per segment and the consistent spring rule, (iii) the rod-refined default
  design, and the tip-driven baseline as designed and rod-refined, for the scenarios and
  for random paths (4 chords of 14 mm, joint angles uniform in +-12 degrees from a seeded
  generator, the kind of path the scenarios are; no obstacles). Every variant is measured
  at the same points: the rod at the segment centres' arclengths against the desired
  segment centres (the desired joints of every variant lie on the same polyline).
* Timings (medians): design, rod refinement, and one rod validation (rod_simulate of the
  4-segment design, the service's ``validate: true``).
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import dataclass

import numpy as np

from solvers.design import DesignOptions, DesignProblem, design
from solvers.forward import simulate
from solvers.metrics import compute_metrics
from solvers.model import Environment, StiffnessRule, Tentacle
from solvers.path import Obstacle, desired_from_angles, desired_from_points
from solvers.refine import evaluate_on_rod, refine_on_rod
from solvers.result import Metrics
from solvers.rod import rod_simulate
from solvers.scenarios import load_scenario

ENV = Environment()
SCENARIOS = ("A*", "A", "B", "C", "D")
# PAPER.md Table I [mm]: (Gd - G (FEA), Gd - Ga (rigid link)) x (tip, full shape, final tip)
PAPER = {
    "A*": ((2.0, 2.5, 2.7), (1.4, 1.97, 2.34)),
    "A": ((2.0, 1.3, 1.7), (0.14, 0.19, 0.04)),
    "B": ((4.3, 2.2, 6.6), (0.10, 0.17, 0.10)),
    "C": ((4.0, 3.1, 6.4), (0.38, 0.23, 0.16)),
    "D": ((2.2, 1.2, 2.3), (0.02, 0.03, 0.01)),
}
ROWS = ("Tip deflection", "Full-shape deflection", "Final tip position")


@dataclass
class Case:
    name: str
    points: np.ndarray
    obstacles: tuple[Obstacle, ...]
    options: DesignOptions


def problem_for(case: Case, links_per_segment: int = 1) -> DesignProblem:
    rule = StiffnessRule.PAPER if links_per_segment == 1 else StiffnessRule.CONSISTENT
    t = Tentacle(links_per_segment=links_per_segment, stiffness_rule=rule)
    desired, t = desired_from_points(case.points, t, ENV, n_segments=4)
    return DesignProblem(tentacle=t, environment=ENV, desired=desired, obstacles=case.obstacles)


def scenario_case(name: str) -> Case:
    sc = load_scenario(name)
    solver = dict(sc.get("solver", {}))  # type: ignore[call-overload]
    return Case(
        name=name,
        points=np.asarray(sc["path"]["points_m"], dtype=float),  # type: ignore[index]
        obstacles=tuple(
            Obstacle(center=tuple(o["center_m"]), radius=o["radius_m"])
            for o in sc["obstacles"]  # type: ignore[union-attr]
        ),
        options=DesignOptions(starts=int(solver.get("starts", 4)), seed=int(solver.get("seed", 0))),
    )


def random_case(i: int, rng: np.random.Generator) -> Case:
    q = np.radians(rng.uniform(-12.0, 12.0, 4))
    desired, _ = desired_from_angles(q, Tentacle(), ENV)
    P = desired.points
    # 0.1 mm past the tip, so the chord walk finds all four chords despite rounding
    tail = P[-1] + 1e-4 * (P[-1] - P[-2]) / np.linalg.norm(P[-1] - P[-2])
    return Case(f"R{i}", np.vstack([P, tail]), (), DesignOptions(starts=8, seed=0))


def mm(m: Metrics) -> tuple[float, float, float]:
    return (m.tip_rms_x * 1e3, m.shape_rms_x * 1e3, m.final_tip_x * 1e3)


def print_table(title: str, cols: dict[str, tuple[tuple[float, ...], tuple[float, ...]]]) -> None:
    print(f"\n{title}")
    head = "".join(f"{'Scenario ' + s:>16}" for s in cols)
    print(f"{'':24}{head}")
    print(f"{'':24}" + "".join(f"{'Gd-G':>8}{'Gd-Ga':>8}" for _ in cols))
    for r, label in enumerate(ROWS):
        vals = "".join(f"{g[r]:8.2f}{ga[r]:8.2f}" for g, ga in cols.values())
        print(f"{label:24}{vals}")


def median(xs: list[float]) -> float:
    return statistics.median(xs) if xs else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--random", type=int, default=8, help="random paths for the variants")
    ap.add_argument("--seed", type=int, default=0, help="seed of the random paths")
    ap.add_argument("--no-variants", action="store_true", help="Table I only")
    args = ap.parse_args()

    t_design: list[float] = []
    t_refine: list[float] = []
    t_validate: list[float] = []
    ours: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {}
    refined_cols: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {}
    variants: list[tuple[str, dict[str, float]]] = []

    cases = [scenario_case(s) for s in "ABCD"]
    rng = np.random.default_rng(args.seed)
    cases += [random_case(i, rng) for i in range(0 if args.no_variants else args.random)]
    for case in cases:
        p = problem_for(case)
        t0 = time.perf_counter()
        res = design(p, case.options)
        t_design.append(time.perf_counter() - t0)
        # the service's validation: one rod insertion of the 4-segment design (median of 5)
        runs = []
        for _ in range(5):
            t0 = time.perf_counter()
            rod_simulate(p.tentacle, p.environment, res.magnetization, res.fields, p.obstacles)
            runs.append(time.perf_counter() - t0)
        t_validate.append(median(runs))
        rod = evaluate_on_rod(p, res.magnetization, res.fields)
        t0 = time.perf_counter()
        ref = refine_on_rod(p, res, case.options)
        t_refine.append(time.perf_counter() - t0)
        base = res.baseline
        base_rod = evaluate_on_rod(p, base.magnetization, base.fields) if base else None
        if case.name in SCENARIOS:
            ours[case.name] = (mm(rod.metrics), mm(res.metrics))
            rigid_of_refined = compute_metrics(
                simulate(p.tentacle, p.environment, ref.magnetization, ref.fields, p.obstacles),
                p.desired,
                p.tentacle,
                0.0,
            )
            refined_cols[case.name] = (mm(ref.metrics), mm(rigid_of_refined))
            if case.name == "A" and base is not None and base_rod is not None:
                ours["A*"] = (mm(base_rod.metrics), mm(base.metrics))
                b_ref = ref.baseline
                if b_ref is not None:
                    b_rigid = compute_metrics(
                        simulate(p.tentacle, p.environment, b_ref.magnetization, b_ref.fields),
                        p.desired,
                        p.tentacle,
                        0.0,
                    )
                    refined_cols["A*"] = (mm(b_ref.metrics), mm(b_rigid))
        if args.no_variants:
            continue
        row = {"L1": rod.metrics.shape_rms_x * 1e3, "refined": ref.metrics.shape_rms_x * 1e3}
        for L in (2, 4):
            pL = problem_for(case, L)
            rL = design(pL, case.options)
            # measured on the L = 1 problem: the rod at the segment centres, as for the rest
            row[f"L{L}c"] = (
                evaluate_on_rod(p, rL.magnetization, rL.fields).metrics.shape_rms_x * 1e3
            )
        if base_rod is not None and ref.baseline is not None:
            row["base"] = base_rod.metrics.shape_rms_x * 1e3
            row["base_ref"] = ref.baseline.metrics.shape_rms_x * 1e3
        row["tip_ref"] = ref.metrics.tip_rms_x * 1e3
        row["final_ref"] = ref.metrics.final_tip_x * 1e3
        variants.append((case.name, row))
        print(
            f"{case.name}: " + ", ".join(f"{k} {v:.3f}" for k, v in row.items()) + " mm", flush=True
        )

    print_table("PAPER.md Table I [mm] (Gd-G: FEA, Gd-Ga: rigid link)", PAPER)
    print_table(
        "This project, default design: rigid link, L = 1, paper springs [mm] "
        "(Gd-G: rod model, Gd-Ga: rigid link; A*: the tip-driven baseline)",
        {s: ours[s] for s in SCENARIOS},
    )
    print_table(
        "This project, rod-refined designs [mm] (Gd-G: rod model, Gd-Ga: rigid-link "
        "simulation of the refined design; A*: baseline fields refined on the rod)",
        {s: refined_cols[s] for s in SCENARIOS},
    )
    for label, cols in (("default design", ours), ("rod-refined", refined_cols)):
        red = 1.0 - cols["A"][0][1] / cols["A*"][0][1]
        print(f"Rod-model full-shape reduction A vs A*, {label}: {100 * red:.0f} %")
    print("(paper, FEA: 48 %)")

    if variants:
        keys = ["L1", "L2c", "L4c", "refined", "base", "base_ref"]
        print("\nRod-model full-shape RMS, x [mm] (rod at the segment centres vs desired)")
        print(f"{'path':8}" + "".join(f"{k:>10}" for k in keys) + f"{'red.':>8}{'red.ref':>8}")
        groups: dict[str, list[dict[str, float]]] = {"scenarios": [], "random": []}
        for name, row in variants:
            groups["scenarios" if name in "ABCD" else "random"].append(row)
            red = 1 - row["refined"] / row["base"]
            red_ref = 1 - row["refined"] / row["base_ref"]
            print(
                f"{name:8}"
                + "".join(f"{row[k]:10.3f}" for k in keys)
                + f"{100 * red:7.0f}%{100 * red_ref:7.0f}%"
            )
        for g, rows in groups.items():
            if not rows:
                continue
            means = {k: float(np.mean([r[k] for r in rows])) for k in keys}
            print(
                f"{'mean ' + g[:4]:8}"
                + "".join(f"{means[k]:10.3f}" for k in keys)
                + f"{100 * (1 - means['refined'] / means['base']):7.0f}%"
                + f"{100 * (1 - means['refined'] / means['base_ref']):7.0f}%"
            )
        reds = [1 - r["refined"] / r["base"] for _, r in variants]
        reds_ref = [1 - r["refined"] / r["base_ref"] for _, r in variants]
        print(
            f"per-path reduction, median: {100 * median(reds):.0f} % (baseline as designed), "
            f"{100 * median(reds_ref):.0f} % (baseline refined on the rod)"
        )
        print(
            "red. = 1 - refined / baseline as designed (rigid link, on the rod); red.ref = "
            "against the baseline refined on the rod too; mean rows: reduction of the means"
        )
        allr = [r for _, r in variants]
        print(
            "rod-refined tip RMS x: mean "
            f"{np.mean([r['tip_ref'] for r in allr]):.3f} mm, final tip x: mean "
            f"{np.mean([r['final_ref'] for r in allr]):.3f} mm"
        )

    print(
        f"\nTimings (medians over {len(cases)} paths): design {median(t_design):.2f} s, "
        f"rod refinement {median(t_refine):.2f} s (max {max(t_refine):.2f} s), "
        f"rod validation (rod_simulate, 4 segments) {1e3 * median(t_validate):.0f} ms "
        f"(max {1e3 * max(t_validate):.0f} ms)"
    )


if __name__ == "__main__":
    main()
