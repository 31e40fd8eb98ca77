"""Design over magnet poses (dual arm-held magnets) vs the best homogeneous-field design.

    python benchmarks/magnet_designs.py [--scenarios ABCDE] [--request FILE ...]
                                        [--max-pose-change POS_M ANGLE_RAD]
                                        [--uniform-time-limit S]
                                        [--3d] [--helix N ...]

Per scenario (the request as the service converts it): the project's design in a uniform
field (solvers.design.design with the request's solver options) and `poses.design_poses`
with the built-in ``dual_magnet`` actuator started from it, on the same path, obstacles,
field limit (|B| at every link centre) and (optionally) ``max_pose_change``, and (planar, as
``design()`` gives it) the restart from a field-change-bounded uniform design
(`poses.bounded_uniform_design`, made first where the uniform field reverses between
steps: E); no time limit on the pose design
(``--uniform-time-limit``: the uniform design's, default the request's; on a loaded machine
the request's 20 s can cut it far from its converged design). Each
row: full-shape RMS of the reached shapes [mm] (DESIGN §4's 2-D shape_rms), admissible,
wall time [s] (for the magnets also the pose design's CPU time, ``cpu s``, what to compare
on a shared machine); for the magnets the ratio of RMS to the uniform
design's, the candidate chosen, the largest |B| at any link, and, from outside the design:

* ``field err``: the largest relative error of the claimed ``field_at_links`` against
  magpylib ``Cylinder`` objects built here (benchmarks/actuators.py, not solvers/_fields.py)
  at the claimed link centres (target 1 %);
* ``dipole err``: the same for a point-dipole model of each magnet (``Br V / mu0``), what an
  analytic dipole model of the field would be off by at these poses;
* ``resim mm``: the largest distance between the claimed shapes and a fresh insertion with
  the returned poses and magnetisation (target 0.01 mm);
* ``viol``: pose limits broken (workspace, clearance, step-to-step), counted from the poses
  by `poses.pose_violations`; ``gap mm``: the least magnet-surface to tentacle-surface
  distance over every step (the built-in's minimum is 20 mm).

``--3d``: every scenario is sent in 3-D (its path and circles with z = 0: a 3-D problem on a
planar path, circles as spheres; E's walls have no 3-D counterpart and are skipped), the
uniform design and the pose design are the 3-D ones (the magnets' full 6-DOF poses), and a
``lifted`` row inserts the planar pose design (its poses, its moments with a zero z
component) in 3-D, for DESIGN §8's "no worse than the planar design where it holds in 3-D".
The 3-D pose design gets the lifted planar design as a candidate (as ``design()`` gives it;
``--no-lift``: the 3-D fit alone); its time excludes the planar design's.
``--through-design``: each request (with the ``dual_magnet`` source and its own
``solver.time_limit_s``, default 20 s) goes through ``solvers.design.design`` as the service
sends it instead (the uniform design, the lifted planar pose design, the pose design, all
inside that limit); a row per request: RMS, admissible, wall and CPU time [s], status and
the candidate chosen, and a hash of the design (magnetisation, poses, shapes: equal hashes,
bit-identical designs); ``--seeds S ...``: one row per ``solver.seed``, ``--time-limit S``:
that ``solver.time_limit_s``. ``--helix N``: also an out-of-plane path of N segments
(benchmarks/_paths3d.helix_path, 8 deg per segment, torsion ratio 0.5) in 3-D. ``field err``
and ``gap`` are then 3-D (all three field components at the 3-D link centres).

The machine is shared: compare times within one run, not across runs.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from actuators import magpylib_field  # benchmarks/, the script's folder
from scipy.constants import mu_0

from api_schemas import DesignRequest
from service import convert
from service.settings import Settings
from solvers import actuators, poses
from solvers.design import design
from solvers.forward import insert
from solvers.scenarios import load_scenario

SETTINGS = Settings()
CAPS = convert.SolverCaps(SETTINGS.max_starts, SETTINGS.max_iterations, SETTINGS.max_time_limit_s)


def scenario_body(name: str) -> dict[str, Any]:
    meta = ("name", "title", "description")
    return {k: v for k, v in load_scenario(name).items() if k not in meta}


def dipole_field(source, command, points: np.ndarray) -> np.ndarray:
    """B (N, 3) [T] of each magnet as a point dipole ``Br V / mu0`` along its axis."""
    from scipy.spatial.transform import Rotation

    total = np.zeros((len(points), 3))
    for mag, pose in zip(source.magnets, command, strict=True):
        d, h = mag.dimensions_m
        m = mag.remanence_t * np.pi * (d / 2) ** 2 * h / mu_0
        q = np.asarray(pose[3:], dtype=float)
        axis = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()[:, 2]
        r = points - pose[:3]
        dist = np.linalg.norm(r, axis=1)[:, None]
        rh = r / dist
        total += mu_0 / (4 * np.pi) * (3 * rh * (rh @ (m * axis))[:, None] - m * axis) / dist**3
    return total


def lift_body(body: dict[str, Any]) -> dict[str, Any] | None:
    """The request with its path and circles in 3-D (z = 0); None if it has walls."""
    out = dict(body)
    if any("center_m" not in o for o in body.get("obstacles", [])):
        return None
    out["path"] = {**body["path"], "points_m": [[*p, 0.0] for p in body["path"]["points_m"]]}
    out["obstacles"] = [{**o, "center_m": [*o["center_m"], 0.0]} for o in body.get("obstacles", [])]
    return out


def helix_body(n: int) -> dict[str, Any]:
    from _paths3d import helix_path  # benchmarks/

    pts = helix_path(n, 8.0, 0.5)
    return {"path": {"points_m": np.asarray(pts).tolist()}, "tentacle": {"n_segments": n},
            "compare_baseline": False}


def lifted_rms(problem, src, mu2, cmds) -> tuple[float, bool]:
    """The planar pose design (mu (n, 2), poses) inserted in the 3-D problem: (RMS [m],
    admissible), poses kept."""
    limits = poses.PoseLimits(max_field_t=problem.max_field, radius_m=problem.tentacle.radius)
    mu3 = np.column_stack([mu2, np.zeros(len(mu2))])
    _, rms, ok = poses._run(problem.tentacle, problem.environment, problem.desired, src, mu3,
                            cmds, limits, tuple(problem.obstacles), problem.min_clearance)
    return rms, ok


def design_hash(res) -> str:
    """12 hex digits of a SHA-256 over the design's magnetisation, commands and every reached
    shape's points: equal hashes, bit-identical designs (to compare runs of one path)."""
    h = hashlib.sha256()
    for a in (res.magnetization, res.commands, *(s.points for s in res.shapes)):
        h.update(np.ascontiguousarray(np.asarray(a, dtype=np.float64)).tobytes())
    return h.hexdigest()[:12]


def through_design(bodies: list[tuple[str, dict[str, Any]]],
                   seeds: list[int] | None = None, time_limit_s: float | None = None) -> None:
    """Each request with the built-in dual magnets through solvers.design.design (the
    service's path) at its own time limit: one row per request (per ``solver.seed`` of
    ``seeds``, None: the request's own), with a hash of the design (`design_hash`)."""
    print(f"{'sc':<3} {'seed':>4} {'rms mm':>7} {'adm':>5} {'wall s':>7} {'cpu s':>6} "
          f"{'limit s':>7} {'status':<11} {'hash':<12} selected", flush=True)
    runs = [(name, body, seed) for name, body in bodies for seed in (seeds or [None])]
    for name, body, seed in runs:
        body = {**body, "actuation": {**body.get("actuation", {}),
                                      "source": {"kind": "builtin", "name": "dual_magnet"}}}
        if seed is not None:
            body["solver"] = {**body.get("solver", {}), "seed": seed}
        if time_limit_s is not None:
            body["solver"] = {**body.get("solver", {}), "time_limit_s": time_limit_s}
        request = DesignRequest.model_validate(body)
        problem = convert.to_problem(request, max_segments=SETTINGS.max_segments)
        options, _, _ = convert.to_options(request.solver, CAPS)
        t0, c0 = time.perf_counter(), time.process_time()
        res = design(problem, options)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        adm = bool(res.assessment.admissible) if res.assessment is not None else False
        print(f"{name:<3} {options.seed:>4} {res.metrics.shape_rms * 1e3:>7.3f} {adm!s:>5} "
              f"{wall:>7.1f} {cpu:>6.1f} {options.time_limit_s:>7.0f} "
              f"{res.status.value:<11} {design_hash(res):<12} {res.selected}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenarios", default="ABCDE")
    ap.add_argument("--request", nargs="*", default=[], help="design request JSON files")
    ap.add_argument("--max-pose-change", nargs=2, type=float, default=None)
    ap.add_argument("--uniform-time-limit", type=float, default=None)
    ap.add_argument("--3d", dest="three_d", action="store_true")
    ap.add_argument("--helix", nargs="*", type=int, default=[])
    ap.add_argument("--no-lift", action="store_true",
                    help="3-D: the 3-D fit alone (no lifted planar candidate)")
    ap.add_argument("--through-design", action="store_true",
                    help="each request through solvers.design.design at its time limit")
    ap.add_argument("--seeds", nargs="*", type=int, default=None,
                    help="--through-design: one row per solver.seed (default the request's)")
    ap.add_argument("--time-limit", type=float, default=None,
                    help="--through-design: solver.time_limit_s (default the request's)")
    args = ap.parse_args()
    # the kernels compiled before any design's clock starts: on a cold numba cache they
    # compiled inside the first designs and cut their 20 s limits (a uniform design of
    # 17 mm instead of 0.8-1.0 in one run), so the table depended on the cache's warmth
    from solvers.forward import compile_kernels

    compile_kernels(spatial=args.three_d or bool(args.helix))
    bodies = [(name, scenario_body(name)) for name in args.scenarios]
    bodies += [(Path(f).stem[:3], json.loads(Path(f).read_text())) for f in args.request]
    planar_bodies = dict(bodies)
    if args.three_d:
        lifted = [(name, lift_body(b)) for name, b in bodies]
        for name, b in lifted:
            if b is None:
                print(f"{name}: walls have no 3-D counterpart; skipped in 3-D", flush=True)
        bodies = [(name, b) for name, b in lifted if b is not None]
    bodies += [(f"H{n}", helix_body(n)) for n in args.helix]
    src = actuators.builtin()["dual_magnet"][1]
    if args.through_design:
        through_design(bodies, args.seeds, args.time_limit)
        return
    print(
        f"{'sc':<3} {'design':<8} {'rms mm':>7} {'adm':>5} {'time s':>7} {'/unif':>6} "
        f"{'max|B| mT':>9} {'field err':>9} {'dipole err':>10} {'resim mm':>8} {'viol':>4} "
        f"{'gap mm':>6} {'cpu s':>6}  selected",
        flush=True,
    )
    for name, body in bodies:
        request = DesignRequest.model_validate(body)
        problem = convert.to_problem(request, max_segments=SETTINGS.max_segments)
        options, _, _ = convert.to_options(request.solver, CAPS)
        if args.uniform_time_limit is not None:
            options = replace(options, time_limit_s=args.uniform_time_limit)
        t0 = time.perf_counter()
        uni = design(problem, options)
        t_uni = time.perf_counter() - t0
        rms_u = uni.metrics.shape_rms
        adm_u = bool(uni.assessment.admissible) if uni.assessment is not None else False
        print(
            f"{name:<3} {'uniform':<8} {rms_u * 1e3:>7.3f} {adm_u!s:>5} {t_uni:>7.1f} {'':>6} "
            f"{float(np.linalg.norm(uni.fields, axis=1).max()) * 1e3:>9.2f}",
            flush=True,
        )
        change = tuple(args.max_pose_change) if args.max_pose_change else None
        lifted = extra = None
        if args.three_d and name in planar_bodies:
            # the planar pose design of the same path (its own uniform start), lifted: one
            # more candidate of the 3-D design, as design() gives it (poses.lifted_pose_design)
            preq = DesignRequest.model_validate(planar_bodies[name])
            pprob = convert.to_problem(preq, max_segments=SETTINGS.max_segments)
            t0 = time.perf_counter()
            puni = design(pprob, options)
            pres = poses.design_poses(
                pprob.tentacle, pprob.environment, pprob.desired, src,
                max_field_t=pprob.max_field, uniform_design=(puni.magnetization, puni.fields),
                obstacles=tuple(pprob.obstacles), min_clearance=pprob.min_clearance,
                max_pose_change=change,
            )
            t_p = time.perf_counter() - t0
            mu3 = np.column_stack([pres.magnetization, np.zeros(len(pres.magnetization))])
            rms_l, ok_l = lifted_rms(problem, src, pres.magnetization, pres.commands)
            lifted = (pres, t_p, rms_l, ok_l)
            if not args.no_lift:
                extra = ((poses.LIFTED_POSES, mu3, pres.commands),)
        c0 = time.process_time()
        res = poses.design_poses(
            problem.tentacle,
            problem.environment,
            problem.desired,
            src,
            max_field_t=problem.max_field,
            uniform_design=(uni.magnetization, uni.fields),
            obstacles=tuple(problem.obstacles),
            min_clearance=problem.min_clearance,
            max_pose_change=change,
            extra=extra or (),
            # as design() gives a planar request: a field-change-bounded uniform design
            # as a second start where nothing from the first is admissible
            restart=None if args.three_d else poses.bounded_uniform_design(problem, options),
        )
        cpu_m = time.process_time() - c0
        worst = worst_dip = bmax = 0.0
        gap = np.inf
        for s in res.shapes:
            pts = s.centres if s.centres.shape[1] == 3 else np.column_stack(
                [s.centres, np.zeros(len(s.centres))])
            ref = magpylib_field(src, res.commands[s.step - 1], pts)
            norm = np.linalg.norm(ref, axis=1)
            dim = s.field_at_links.shape[1]
            worst = max(worst, float((np.linalg.norm(s.field_at_links - ref[:, :dim], axis=1)
                                      / norm).max()))
            dip = dipole_field(src, res.commands[s.step - 1], pts)
            worst_dip = max(worst_dip, float((np.linalg.norm(dip - ref, axis=1) / norm).max()))
            bmax = max(bmax, float(norm.max()))
            g, _ = poses.clearance_m(src, res.commands[s.step - 1], poses.link_points(s.points),
                                     problem.tentacle.radius)
            gap = min(gap, float(g.min()))
        again = insert(problem.tentacle, problem.environment, res.magnetization, res.commands,
                       tuple(problem.obstacles), min_clearance=problem.min_clearance,
                       source=src).shapes
        resim = max(float(np.linalg.norm(a.points - b.points, axis=1).max())
                    for a, b in zip(again, res.shapes, strict=True))
        limits = poses.PoseLimits(
            max_field_t=problem.max_field, radius_m=problem.tentacle.radius,
            max_position_change_m=None if change is None else change[0],
            max_angle_change_rad=None if change is None else change[1],
        )
        viol = len(poses.pose_violations(src, res.commands, [s.points for s in res.shapes],
                                         limits))
        rms_m = res.metrics.shape_rms
        print(
            f"{name:<3} {'magnets':<8} {rms_m * 1e3:>7.3f} {res.assessment.admissible!s:>5} "
            f"{res.solve_time_s:>7.1f} {rms_m / rms_u:>6.2f} {bmax * 1e3:>9.2f} {worst:>9.1e} "
            f"{worst_dip:>10.1e} {resim * 1e3:>8.1e} {viol:>4} {gap * 1e3:>6.1f} {cpu_m:>6.1f}  "
            f"{res.selected}",
            flush=True,
        )
        if lifted is not None:
            pres, t_p, rms_l, ok_l = lifted
            print(
                f"{name:<3} {'planar':<8} {pres.metrics.shape_rms * 1e3:>7.3f} "
                f"{pres.assessment.admissible!s:>5} {t_p:>7.1f}  (2-D, uniform + poses)",
                flush=True,
            )
            print(
                f"{name:<3} {'lifted':<8} {rms_l * 1e3:>7.3f} {ok_l!s:>5} {'':>7} "
                f"{rms_l / rms_u:>6.2f}  the planar pose design inserted in 3-D; 3-D design / "
                f"lifted = {rms_m / rms_l:.2f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
