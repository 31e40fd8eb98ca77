"""Design over coil currents vs the best homogeneous-field design, on scenarios A-E and
on paths that change direction mid-length.

    python benchmarks/coil_designs.py [--scenarios ABCDE] [--request FILE ...] [--paths]
                                      [--actuator eight_coil[,eight_coil_large]] [--seeds 0,5]
                                      [--uniform-starts 16] [--variants before,coils]
                                      [--service]

``--paths`` adds the direction-change set of benchmarks/_direction_paths.py (S-curves of
other lengths and amplitudes, a reversing curl, a Z; n = 4-8; each drawn from a seed);
``--check-paths`` its CHECK_PATHS (named ``s7/5``: kind, n, seed), which stop 22's coil
rules were not chosen on; ``--fresh-paths`` its FRESH_PATHS (drawn for the check of the
halving target, stop 22); ``--fresh-paths-23`` its FRESH_PATHS_23 (drawn for the same check
after stop 23's currents' scale); ``--fresh-paths-23b`` its FRESH_PATHS_23B (drawn for the
check of the relaxation's start as a 4th other basin, stop 23); ``--only s8,s7/5`` keeps
those of them. ``--per-step`` prints per design each step's centre RMS and the |B| range
over its links.
``--uniform-starts N`` also designs each path in a uniform field with N starts (the
request's seed) and keeps the better of that and the request's own starts as "the best
homogeneous-field design" the coil design starts from and is compared with.
``--actuator`` names the built-in coil systems (solvers/actuators.py), comma-separated: each
variant runs with each, against the same uniform design (rows labelled ``variant/actuator``
when there is more than one: ``8c`` eight_coil, ``8cL`` eight_coil_large, ``d`` the dipoles).
``--max-field-scale F`` multiplies every request's field limit (both designs: whether the
field limit binds the problem itself); ``--actuator eight_coil*k@f`` scales the coil system's
current box by k and power limit by k^2, and the coil design's field limit alone by f (what
limits the coil design: its rows then carry no verdict when f != 1).
``--variants`` names the coil designs to run in the same process (``VARIANTS``: "coils" the
service's, "before" without stop 20's continuation in the limits and scaled starts,
"nohops" stop 20's, "stop21" with the hops but without stop 22's other candidates and SCP
ends rescued into the field limit, "norelax" the service's without stop 23's relaxation's
start after the other candidates (stop 22's prototype "relax" is now the rule, "coils"),
"hops12" twice the hops, the prototype "wide" (12 hops of 0.3 rad), the others shorter
continuations; the coil designs get the uniform design's other candidates and the
relaxation's start, as design() gives them). The last lines say per
path whether issue 19's halving target applies (the best uniform design misses by more
than 0.5 mm) and whether each variant meets it (admissible, every limit kept by magpylib's
field, at most half the error); a row ending LIMIT EXCEEDED is a design over a limit by that check.

Per scenario (the request as the service converts it): the project's design in a uniform
field (solvers.design.design, the SCP with its defaults; with ``--seeds`` one design per
solver seed, the best kept: admissible first, then the full-shape RMS) and the coil design
of the service (`command_scp.design_coils_scp`: the reached-shape SCP over (mu, I)) with
the built-in eight-coil system, on the same desired path, obstacles, field limit (|B| at
every link centre) and stability default; the coil design starts from the uniform design
(its magnetisation, and its fields realised by the coils) and from smoothed torque-phase
currents. ``--service`` adds, per path and variant, the whole design as the service runs it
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
import contextlib
import json
import re
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

# benchmarks/, the script's folder
from _direction_paths import (
    CHECK_PATHS,
    FRESH_PATHS,
    FRESH_PATHS_23,
    FRESH_PATHS_23B,
    PATHS,
    path_request,
)
from actuators import magpylib_field

from api_schemas import DesignRequest
from api_schemas.requests import ActuationSpec
from service import convert
from service.settings import Settings
from solvers import actuators, command_scp
from solvers.command_scp import design_coils_scp
from solvers.design import design
from solvers.metrics import desired_shape_points
from solvers.scenarios import load_scenario
from solvers.sources import Coils

SETTINGS = Settings()
CAPS = convert.SolverCaps(SETTINGS.max_starts, SETTINGS.max_iterations, SETTINGS.max_time_limit_s)


# the coil designs --variants can name: design_coils_scp's keyword arguments
VARIANTS: dict[str, dict[str, Any]] = {
    "coils": {},  # the service's coil design (command_scp's defaults)
    # stop 19's: no continuation in the limits, no start scaled into the field limit
    "before": {"continuation": (), "scaled_starts": False},
    # stop 20's: the continuation and the scaled starts, no hops (stop 21), no other
    # candidates nor SCP ends scaled into the field limit (stop 22)
    "nohops": {"hops": 0, "other_designs": (), "rescue_ends": False, "relaxation_start": None},
    # stop 21's: the hops, without stop 22's other candidates and rescued SCP ends
    "stop21": {"other_designs": (), "rescue_ends": False, "relaxation_start": None},
    # the service's without the relaxation's start after the other candidates (stop 23's
    # rule; stop 22's prototype "relax" is now the service's "coils")
    "norelax": {"relaxation_start": None},
    "hops12": {"hops": 12},  # twice the hops (seeds HOP_SEED + 6..11 after the default's)
    # a prototype (stop 22): 12 hops of 0.3 rad instead of 6 of HOP_SIGMA (`_wide_hops`)
    "wide": {"hops": 12},
    "cont10": {"continuation_iterations": 10},  # shorter continuation stages
    "cont8": {"continuation_iterations": 8},
    "cont3": {"continuation": (1.5, 1.2, 1.0), "continuation_iterations": 8},
}


def scenario_body(name: str) -> dict[str, Any]:
    meta = ("name", "title", "description")
    return {k: v for k, v in load_scenario(name).items() if k not in meta}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenarios", default="ABCDE")
    ap.add_argument("--request", nargs="*", default=[], help="design request JSON files")
    ap.add_argument("--actuator", default="eight_coil",
                    help="built-in coil systems, comma-separated: " + ", ".join(
                        n for n, (_, s) in actuators.builtin().items()
                        if isinstance(s, Coils)))
    ap.add_argument("--seeds", default="", help="uniform designs at these seeds, best kept")
    ap.add_argument("--service", action="store_true", help="also the design as the service runs it")
    ap.add_argument("--paths", action="store_true", help="add the direction-change paths")
    ap.add_argument("--check-paths", action="store_true",
                    help="add the paths stop 22's rules were not chosen on (CHECK_PATHS)")
    ap.add_argument("--fresh-paths", action="store_true",
                    help="add FRESH_PATHS (drawn for stop 22's check of the target, not tuned on)")
    ap.add_argument("--fresh-paths-23", action="store_true",
                    help="add FRESH_PATHS_23 (drawn for stop 23's check after the currents' scale)")
    ap.add_argument("--fresh-paths-23b", action="store_true",
                    help="add FRESH_PATHS_23B (drawn for the check of the relaxation's start)")
    ap.add_argument("--only", default="", help="of those paths, only these names (s8,s7,...)")
    ap.add_argument("--per-step", action="store_true",
                    help="per design, each step's centre RMS and the |B| range along it")
    ap.add_argument("--max-field-scale", type=float, default=1.0,
                    help="every request's field limit times this (uniform and coil designs)")
    ap.add_argument("--variants", default="coils",
                    help="coil designs to compare, comma-separated: " + ", ".join(VARIANTS))
    ap.add_argument("--uniform-starts", type=int, default=0,
                    help="also a uniform design with this many starts, the better one kept")
    args = ap.parse_args()
    # the kernels compiled before any design's clock starts: on a cold numba cache they
    # compiled inside the first designs and cut their 20 s limits (a uniform design of
    # 17 mm instead of 0.8-1.0 in one run), so the table depended on the cache's warmth
    from solvers.forward import compile_kernels

    compile_kernels(spatial=False)
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    bodies = [(name, scenario_body(name)) for name in args.scenarios]
    bodies += [(Path(f).stem[:3], json.loads(Path(f).read_text())) for f in args.request]
    drawn = (PATHS if args.paths else ()) + (CHECK_PATHS if args.check_paths else ())
    drawn += FRESH_PATHS if args.fresh_paths else ()
    drawn += FRESH_PATHS_23 if args.fresh_paths_23 else ()
    drawn += FRESH_PATHS_23B if args.fresh_paths_23b else ()
    only = {o.strip() for o in args.only.split(",") if o.strip()}
    for kind, n, seed in drawn:
        body, label = path_request(kind, n, seed)
        name = f"{kind[:2]}{n}" + ("" if (kind, n, seed) in PATHS else f"/{seed}")
        if not only or name in only:
            print(f"{name}: {label} (seed {seed}); {_reach(body)}")
            bodies.append((name, body))
    names = [a.strip() for a in args.actuator.split(",") if a.strip()]
    sources = {n: _actuator(n) for n in names}
    # (label, variant, actuator): the label as before where one actuator is run
    runs_of = [
        (v if len(names) == 1 else f"{v}/{_short(a)}", v, a)
        for v in (v.strip() for v in args.variants.split(",") if v.strip())
        for a in names
    ]
    print(
        f"{'sc':<4} {'design':<10} {'rms mm':>8} {'adm':>5} {'time s':>7} {'cpu s':>6} "
        f"{'/unif':>6} {'max|B| mT':>9} {'max|I| A':>8} {'P W':>7} {'field err':>9} "
        f"{'realised':>8}  selected"
    )
    summary = []
    for name, body in bodies:
        if args.max_field_scale != 1.0:  # a diagnosis: does the field limit bind both designs?
            act = body.setdefault("actuation", {})
            # the request's default where it names none (api_schemas ActuationSpec)
            default = ActuationSpec.model_fields["max_field_t"].default
            act["max_field_t"] = act.get("max_field_t", default) * args.max_field_scale
        req = DesignRequest.model_validate(body)
        problem = convert.to_problem(req, max_segments=SETTINGS.max_segments)
        options, _, _ = convert.to_options(req.solver, CAPS)
        picks = [replace(options, seed=sd) for sd in seeds] or [options]
        if args.uniform_starts:
            picks += [replace(o, starts=args.uniform_starts) for o in picks]
        runs = []
        for o in picks:
            t0, c0 = time.perf_counter(), time.process_time()
            u = design(problem, o)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            runs.append((o, u))
            print(
                f"{name:<4} {'uniform':<10} {u.metrics.shape_rms * 1e3:>8.3f} "
                f"{_admissible(u)!s:>5} {wall:>7.1f} {cpu:>6.1f} {'':>6} "
                f"{float(np.linalg.norm(u.fields, axis=1).max()) * 1e3:>9.2f}"
                f"{'':>37}  seed {o.seed}, {o.starts} starts",
                flush=True,
            )
        best_o, uni = min(runs, key=lambda r: (not _admissible(r[1]), r[1].metrics.shape_rms))
        if args.per_step:
            _per_step(name, "uniform", uni.shapes, problem,
                      [np.repeat(f[None], len(s.centres), 0) for f, s in
                       zip(uni.fields, uni.shapes, strict=True)])
        rms_u = uni.metrics.shape_rms
        how = f"best of {len(runs)} (seed {best_o.seed}, {best_o.starts} starts)"
        kw = {
            "max_field_t": problem.max_field,  # each actuator's @f scales it (_field_scale)
            "obstacles": tuple(problem.obstacles),
            "min_clearance": problem.min_clearance,
            "uniform_design": (uni.magnetization, uni.fields),
            "uniform_rms": rms_u,
            "other_designs": command_scp.other_designs_of(uni),
            # as design() gives it: computed only where the coil design reaches it
            "relaxation_start": command_scp.relaxation_start_of(problem, options),
        }
        row = {"path": name, "uniform": rms_u, "uniform_adm": _admissible(uni), "how": how}
        for label, v, a in runs_of:
            c0 = time.process_time()
            extra = _wide_hops(kw) if v == "wide" else _same(kw)
            with extra as kw_v:
                res = design_coils_scp(
                    problem.tentacle, problem.environment, problem.desired, sources[a],
                    **{**kw_v, "max_field_t": problem.max_field * _field_scale(a),
                       **VARIANTS[v]},
                )
            row[label] = _row(name, label, res, sources[a], problem, rms_u,
                              time.process_time() - c0, _field_scale(a))
            if args.per_step:
                _per_step(name, label, res.shapes, problem,
                          [s.field_at_links for s in res.shapes])
        for label, v, a in runs_of if args.service else ():
            # the whole design as the service runs it, with the variant's coil design
            t0, c0 = time.perf_counter(), time.process_time()
            with _coil_design(VARIANTS[v]):
                out = design(replace(problem, source=sources[a]), options)
            print(
                f"{name:<4} {'service ' + label:<10} {out.metrics.shape_rms * 1e3:>8.3f} "
                f"{_admissible(out)!s:>5} {time.perf_counter() - t0:>7.1f} "
                f"{time.process_time() - c0:>6.1f} {out.metrics.shape_rms / rms_u:>6.2f}  "
                f"status {out.status.value} (time limit {options.time_limit_s:g} s)",
                flush=True,
            )
        summary.append(row)
    print("\nissue 19's halving target (applies where the best uniform design misses by > 0.5 mm;")
    print("met: the coil design admissible, within the same field limit, at most half the error)")
    for row in summary:
        applies = row["uniform"] > 0.5e-3
        parts = [f"{row['path']:<4} uniform {row['uniform'] * 1e3:.3f} mm ({row['how']})"]
        for v, _, a in runs_of:
            rms, adm, within = row[v]
            ratio = rms / row["uniform"]
            met = adm and within and ratio <= 0.5
            verdict = ("met" if met else "not met") if applies else "n/a"
            if _field_scale(a) != 1.0:  # not at the same maximum field: no verdict
                verdict = f"field limit x{_field_scale(a):g}, diagnosis only"
            parts.append(f"{v} {rms * 1e3:.3f} mm x{ratio:.2f} {verdict}")
        print("; ".join(parts) + ("" if applies else "  (target does not apply)"))


def _short(actuator: str) -> str:
    """A row label's short name of a built-in coil system (``eight_coil_large`` -> 8cL)."""
    return (actuator.replace("eight_coil", "8c").replace("_large", "L")
            .replace("_dipoles", "d"))


def _spec(actuator: str) -> tuple[str, float, float]:
    """``name[*k][@f]`` -> (built-in name, k, f): a diagnosis of what limits a design, the
    current box scaled by k and the power limit by k^2 (so k times every current fits), and
    the coil design's field limit by f (the uniform design keeps the request's)."""
    m = re.fullmatch(r"([a-z_0-9]+)(?:\*([0-9.]+))?(?:@([0-9.]+))?", actuator)
    if m is None or m[1] not in actuators.builtin():
        raise SystemExit(f"--actuator {actuator!r}: a built-in coil system, then *k, @f")
    return m[1], float(m[2] or 1.0), float(m[3] or 1.0)


def _actuator(actuator: str) -> Coils:
    """The coil system of an --actuator spec (`_spec`), its current and power limits scaled."""
    name, k, _ = _spec(actuator)
    src = actuators.builtin()[name][1]
    if not isinstance(src, Coils):
        raise SystemExit(f"--actuator {name!r} is not a coil system")
    if k == 1.0:
        return src
    return Coils(src.coils, max_current_a=src.max_current_a * k,
                 max_power_w=src.max_power_w * k * k)


def _field_scale(actuator: str) -> float:
    return _spec(actuator)[2]


def _reach(body: dict[str, Any]) -> str:
    """Where a path lies in eight_coil's workspace: its farthest point from the centre [mm]
    against the sphere's radius."""
    p = np.asarray(body["path"]["points_m"])
    c = np.asarray(actuators.WORKSPACE_CENTER_M[:2])
    far = float(np.linalg.norm(p - c, axis=1).max())
    return (f"farthest point {far * 1e3:.0f} mm from eight_coil's centre "
            f"(sphere {actuators.WORKSPACE_RADIUS_M * 1e3:.0f} mm)")


@contextlib.contextmanager
def _coil_design(kwargs: dict[str, Any]) -> Iterator[None]:
    """design() with `command_scp.design_coils_scp` given ``kwargs`` (solvers/commands.py
    imports it from the module at each call)."""
    saved = command_scp.design_coils_scp

    def variant(*args: Any, **given: Any) -> Any:  # the variant's keywords over design()'s
        return saved(*args, **{**given, **kwargs})

    command_scp.design_coils_scp = variant
    try:
        yield
    finally:
        command_scp.design_coils_scp = saved


def _per_step(name, label, shapes, problem, fields) -> None:
    """Print per insertion step the RMS [mm] of the reached link centres against the desired
    ones, and the smallest and largest |B| [mT] over the links (the field's in-plane part):
    where the error sits, and how much of the field limit a step's gradients leave unused."""
    cells = []
    for s, b in zip(shapes, fields, strict=True):
        d = desired_shape_points(problem.desired, problem.tentacle, s.step)
        err = np.sqrt(np.mean(np.sum((s.centres - 0.5 * (d[:-1] + d[1:])) ** 2, axis=1)))
        mag = np.linalg.norm(np.asarray(b), axis=1) * 1e3
        cells.append(f"{err * 1e3:.2f} ({mag.min():.1f}-{mag.max():.1f})")
    print(f"{name:<4} {label:<10} per step: mm (|B| mT) " + ", ".join(cells), flush=True)


@contextlib.contextmanager
def _same(kw: dict[str, Any]) -> Iterator[dict[str, Any]]:
    yield kw


@contextlib.contextmanager
def _wide_hops(kw: dict[str, Any]) -> Iterator[dict[str, Any]]:
    """``kw`` with command_scp.HOP_SIGMA 0.3 rad while it runs (the solver reads it at each
    call): coil_starts.py's chains of 0.3 rad turns found basins the 0.1 rad hops do not."""
    saved = command_scp.HOP_SIGMA
    command_scp.HOP_SIGMA = 0.3
    try:
        yield kw
    finally:
        command_scp.HOP_SIGMA = saved


def _admissible(result) -> bool:
    return bool(result.assessment.admissible) if result.assessment is not None else False


def _row(name, label, res, src, problem, rms_u, cpu, field_scale=1.0) -> tuple[float, bool, bool]:
    """Print a coil design's row; return (RMS [m], admissible, every limit kept): the field
    limit at every link centre (magpylib's 3-D field here), the current box, the power."""
    worst = bmax = 0.0
    for s in res.shapes:
        pts = np.column_stack(
            [s.centres, np.zeros(s.step * problem.tentacle.links_per_segment)]
        )
        ref3 = magpylib_field(src, res.commands[s.step - 1], pts)
        ref = ref3[:, :2]
        rel = np.linalg.norm(s.field_at_links - ref, axis=1) / np.linalg.norm(ref, axis=1)
        worst = max(worst, float(rel.max()))
        bmax = max(bmax, float(np.linalg.norm(ref3, axis=1).max()))
    power = max(src.power_w(c) for c in res.commands)
    imax = float(np.abs(res.commands).max())
    within = (
        bmax <= problem.max_field * field_scale * (1 + 1e-6)
        and (src.max_current_a is None or imax <= src.max_current_a * (1 + 1e-9))
        and (src.max_power_w is None or power <= src.max_power_w * (1 + 1e-6))
    )
    # the uniform design realised by the coils: what the field's non-uniformity costs
    realised = next(c[1] for c in res.candidates if c[0] == "the uniform design realised")
    rms_c = res.metrics.shape_rms
    print(
        f"{name:<4} {label:<10} {rms_c * 1e3:>8.3f} "
        f"{res.assessment.admissible!s:>5} {res.solve_time_s:>7.1f} {cpu:>6.1f} "
        f"{rms_c / rms_u:>6.2f} {bmax * 1e3:>9.2f} {imax:>8.2f} "
        f"{power:>7.0f} {worst:>9.1e} {realised * 1e3:>8.3f}  {res.selected}"
        + ("" if within else "  LIMIT EXCEEDED"),
        flush=True,
    )
    return rms_c, bool(res.assessment.admissible), within


if __name__ == "__main__":
    main()
