"""Forward insertion in a uniform field vs the built-in coil and magnet actuators.

    python benchmarks/actuators.py [--segments 5] [--repeats 3] [--no-3d]

For the default tentacle with a fixed magnetisation, one insertion per actuator and dimension:

* ``uniform``: axial moments (a tip-driven catheter) and a field of 10 mT turning away from
  the insertion direction by 18 degrees per step;
* ``eight_coil`` / ``eight_coil_dipoles``: per step the least-norm currents whose field at
  the uniform insertion's tip link centre is that step's uniform field (so the two differ by
  the coil field's variation along the tentacle and its gradient forces);
* ``dual_magnet``: the two magnets at their home poses, moved 10 mm closer per step and
  turned about the world z axis by 25 degrees per step.

Prints per row the median wall time over the repeats (the first, which compiles kernels, is
left out), the ratio to the uniform insertion in the same run, continuation solves, the tip
at the last step and its distance from the uniform insertion's, the largest |B| at any link
centre, and the largest relative error of the claimed ``field_at_links`` against an
independent evaluation with magpylib's own objects (``magpylib.current.Circle`` and
``magpylib.magnet.Cylinder`` built here from the documented geometry; dipoles by the closed
form). Planar rows also give what the plane leaves out (max |B_z|, |F_z|).
"""

from __future__ import annotations

import argparse
import statistics
import time

import magpylib as magpy
import numpy as np
from scipy.constants import mu_0
from scipy.spatial.transform import Rotation

from solvers import actuators
from solvers.fieldload import out_of_plane
from solvers.forward import insert
from solvers.model import Environment, Tentacle
from solvers.sources import Coils, DipoleCoil, LoopCoil, PermanentMagnets
from solvers.spatial import SpatialEnvironment


def magpylib_field(source, command, points: np.ndarray) -> np.ndarray:
    """B (N, 3) [T] by objects built here from the source's description (independent of
    solvers/_fields.py)."""
    total = np.zeros((len(points), 3))
    if isinstance(source, Coils):
        for coil, current in zip(source.coils, command, strict=True):
            if isinstance(coil, LoopCoil):
                obj = magpy.current.Circle(
                    current=float(current) * coil.turns, diameter=2 * coil.radius_m
                )
                n = np.asarray(coil.normal, dtype=float)
                n /= np.linalg.norm(n)
                rot, _ = Rotation.align_vectors([n], [[0.0, 0.0, 1.0]])
                obj.orientation = rot
                obj.position = coil.center_m
                total += obj.getB(points)
            else:
                assert isinstance(coil, DipoleCoil)
                for pos, mom in coil.dipoles:
                    m = float(current) * np.asarray(mom)
                    r = points - np.asarray(pos)
                    d = np.linalg.norm(r, axis=1)[:, None]
                    total += mu_0 / (4 * np.pi) * (3 * r * (r @ m)[:, None] / d**5 - m / d**3)
    else:
        assert isinstance(source, PermanentMagnets)
        for mag, pose in zip(source.magnets, command, strict=True):
            q = np.asarray(pose[3:], dtype=float)
            obj = magpy.magnet.Cylinder(
                polarization=(0.0, 0.0, mag.remanence_t),
                dimension=tuple(mag.dimensions_m),
                position=tuple(pose[:3]),
                orientation=Rotation.from_quat([q[1], q[2], q[3], q[0]]),
            )
            total += obj.getB(points)
    return total


def least_norm_currents(source: Coils, point: np.ndarray, B: np.ndarray) -> np.ndarray:
    A, _, _ = source.per_ampere(point[None], curvature=False)
    dim = len(B)
    return np.linalg.pinv(A[0, :dim]) @ B


def magnet_commands(n: int) -> np.ndarray:
    home = actuators.home_commands()["dual_magnet"]
    out = []
    for k in range(n):
        c = home.copy()
        c[:, 0] -= np.sign(c[:, 0]) * 0.01 * k  # 10 mm closer per step
        turn = Rotation.from_euler("z", 25.0 * k, degrees=True)
        for m in range(len(c)):
            q = c[m, 3:]
            r = turn * Rotation.from_quat([q[1], q[2], q[3], q[0]])
            x, y, z, w = r.as_quat()
            c[m, 3:] = [w, x, y, z]
        out.append(c)
    return np.array(out)


def timed(fun, repeats: int):
    out = fun()  # warm-up: compiles the kernels, fills the chain caches
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = fun()
        times.append(time.perf_counter() - t)
    return out, statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--segments", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-3d", action="store_true")
    args = ap.parse_args()
    n = args.segments
    t = Tentacle(n_segments=n)
    C = t.moment_magnitude
    # a tip-driven catheter (axial moments) whose field turns away from e_ins = -y
    mu2 = C * np.tile([0.0, -1.0], (n, 1))
    turn = np.radians(-90.0 + 18.0 * np.arange(1, n + 1))
    B2 = 0.01 * np.column_stack([np.cos(turn), np.sin(turn)])
    srcs = actuators.builtin()
    mags = magnet_commands(n)
    print(f"tentacle n={n}, repeats={args.repeats} (median; warm-up run left out)")
    header = (
        f"{'dim':>3} {'actuator':<19} {'time s':>8} {'/unif':>6} {'solves':>6} "
        f"{'tip x, y, z mm':>24} {'d tip mm':>8} {'max|B| mT':>9} {'field err':>9} "
        f"{'|Bz| mT':>8} {'|Fz| uN':>8}"
    )
    print(header)
    dims = (2,) if args.no_3d else (2, 3)
    for dim in dims:
        env = Environment() if dim == 2 else SpatialEnvironment()
        mu = mu2 if dim == 2 else np.column_stack([mu2, np.zeros(n)])
        B = B2 if dim == 2 else np.column_stack([B2, np.zeros(n)])
        uni, t_uni = timed(lambda env=env, mu=mu, B=B: insert(t, env, mu, B), args.repeats)
        tips_uni = [s.centres[-1] for s in uni.shapes]
        rows = [("uniform", uni, t_uni, None, None)]
        for name in ("eight_coil", "eight_coil_dipoles"):
            src = srcs[name][1]
            cmds = np.array(
                [
                    least_norm_currents(src, np.append(tips_uni[k], [0.0] * (3 - dim)), B[k])
                    for k in range(n)
                ]
            )
            ins, dt = timed(
                lambda env=env, mu=mu, cmds=cmds, src=src: insert(t, env, mu, cmds, source=src),
                args.repeats,
            )
            rows.append((name, ins, dt, src, cmds))
        src = srcs["dual_magnet"][1]
        ins, dt = timed(
            lambda env=env, mu=mu, src=src: insert(t, env, mu, mags, source=src), args.repeats
        )
        rows.append(("dual_magnet", ins, dt, src, mags))
        for name, ins, dt, src, cmds in rows:
            last = ins.shapes[-1]
            tip = np.append(last.points[-1], [0.0] * (3 - dim))
            d_tip = np.linalg.norm(last.points[-1] - uni.shapes[-1].points[-1])
            if src is None:
                bmax = max(np.linalg.norm(B, axis=1))
                err = "-"
                bz = fz = "-"
            else:
                worst, bmax = 0.0, 0.0
                for s in ins.shapes:
                    pts = s.centres if dim == 3 else np.column_stack([s.centres, np.zeros(s.step)])
                    ref = magpylib_field(src, cmds[s.step - 1], pts)[:, :dim]
                    rel = np.linalg.norm(s.field_at_links - ref, axis=1) / np.linalg.norm(
                        ref, axis=1
                    )
                    worst = max(worst, float(rel.max()))
                    bmax = max(bmax, float(np.linalg.norm(s.field_at_links, axis=1).max()))
                err = f"{worst:.1e}"
                if dim == 2:
                    b, f = out_of_plane(t, env, mu, src, cmds, ins.shapes)
                    bz, fz = f"{b * 1e3:.2f}", f"{f * 1e6:.2f}"
                else:
                    bz = fz = "-"
            flags = "" if all(s.stable and not s.snap_through for s in ins.shapes) else " (!)"
            print(
                f"{dim:>3} {name:<19} {dt:>8.3f} {dt / t_uni:>6.0f} {ins.continuation_steps:>6} "
                f"{np.array2string(tip * 1e3, precision=2, separator=','):>24} "
                f"{d_tip * 1e3:>8.2f} {bmax * 1e3:>9.2f} {err:>9} {bz:>8} {fz:>8}{flags}"
            )
    print("(!) a step unstable or snapping through; field err: max over links and steps of")
    print("|B_claimed - B_magpylib| / |B_magpylib|")


if __name__ == "__main__":
    main()
