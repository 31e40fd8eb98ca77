"""Cross-check of the continuum rod model (solvers/rod.py) against PyElastica.

Not run in CI. Needs the optional extra ``crosscheck`` (pyproject.toml):
``pip install "pyelastica>=0.3.2"`` (pulls numba; the first run spends ~20 s compiling).

The case: the paper's 4-segment tentacle (plain and magnetic halves, E 69/80 kPa, rho
1070/1400 kg/m^3), four different magnetisations, one uniform field, the paper's gravity.
PyElastica is a dynamic Cosserat rod (it shears and stretches); we

* build its rod with the same per-element density and bending stiffness (harmonic mean at
  the material interfaces, as the continuum demands), and stiffen shear and stretch by
  ``--stiffen`` (default 1000) so that it approaches the inextensible elastica;
* clamp node 0 and the first element's directors (OneEndFixedBC) at the insertion point;
* apply gravity (GravityForces) and the magnetic torque of the uniform field through the
  forcing interface: with the directors Q (lab -> material frame), the torque on element i
  in its material frame is ``m_i x (Q_i B)``, m_i its constant material-frame moment;
* ramp the field in over the first tenth of the run and let AnalyticalLinearDamper settle
  the rod to its static equilibrium.

The rod model solves the same static problem directly: solvers.chain.minimize on the chain
at rod resolution (``Chain.at_step(rod_tentacle(t, E), env, n)``, ``--rod-elements`` E per
segment, default solvers.rod.DEFAULT_ELEMENTS_PER_SEGMENT), full length, no insertion
history (PyElastica has none); its positions at PyElastica's node arclengths come from
solvers.rod.points_at. The script reports the position difference along the rod, the tip
difference, PyElastica's stretch and how far its run was from rest, and how far the rod's
follow-the-leader insertion (solvers.rod.rod_simulate, the field held at every step) ends
from the direct solve.

Run:  /work/venv/bin/python benchmarks/crosscheck_pyelastica.py [--elements-per-part 16]

Measured (PyElastica 1.0.0, this case, tip deflection 25.8 mm): with 16 elements per part
(128), shear/stretch x100: tip 0.0019 mm, max along the rod 0.0026 mm (73 s wall); 8 per
part: 0.0028 / 0.0073 mm; x1000 instead of x100: 0.0039 / 0.0084 mm (the gap is PyElastica's
discretisation, not its stretch); PyElastica's own OneEndFixedBC (--native-clamp), whose
first bending joint sits one element out, a first-order clamp: 0.077 / 0.082 mm.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from solvers.chain import Chain, minimize
from solvers.model import Environment, Tentacle
from solvers.result import Shape
from solvers.rod import DEFAULT_ELEMENTS_PER_SEGMENT, points_at, rod_simulate, rod_tentacle


def case() -> tuple[Tentacle, Environment, np.ndarray, np.ndarray]:
    t = Tentacle(n_segments=4)
    env = Environment()  # gravity (0, -9.81) along e_ins = (0, -1)
    a = np.radians([90.0, 0.0, -45.0, 30.0])  # mu_s from the distal axis, body frame
    mu = t.moment_magnitude * np.stack([np.sin(a), -np.cos(a)], -1)
    B = np.array([0.003, 0.004])  # [T]
    return t, env, mu, B


def element_layout(t: Tentacle, per_part: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per element from the insertion point: length [m], E [Pa], rho [kg/m^3], moment (2,)."""
    lengths, young, rho, seg_of = [], [], [], []
    for seg in range(t.n_segments - 1, -1, -1):  # proximal segment first
        parts = [("magnetic", t.magnetic_length), ("plain", t.segment_length - t.magnetic_length)]
        if not t.magnetic_distal:
            parts.reverse()
        for kind, ln in reversed(parts):  # proximal part first
            mat = t.magnetic if kind == "magnetic" else t.plain
            lengths += [ln / per_part] * per_part
            young += [mat.young_modulus] * per_part
            rho += [mat.density] * per_part
            seg_of += [seg if kind == "magnetic" else -1] * per_part
    return np.array(lengths), np.array(young), np.array(rho), np.array(seg_of)


def run_pyelastica(
    t: Tentacle,
    env: Environment,
    mu: np.ndarray,
    B: np.ndarray,
    per_part: int,
    stiffen: float,
    final_time: float,
    dt: float,
    damping: float = 2.0,
    verbose: bool = False,
    native_clamp: bool = False,
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Node positions (n+1, 2) at final_time, rest arclengths, max stretch, last-10% drift."""
    import elastica as ea  # optional extra

    h, young, rho, seg_of = element_layout(t, per_part)
    L = float(h.sum())
    e3 = np.array([*env.e_ins, 0.0])
    normal = np.array([0.0, 0.0, 1.0])  # d1 = z: bending happens in the x-y plane
    if not native_clamp:
        # a rigid ghost element inside the introducer, s in [-h, 0], held fixed: the first
        # bending joint then sits at the insertion point itself (a second-order clamp)
        h = np.concatenate([[h[0]], h])
        young = np.concatenate([[young[0]], young])
        rho = np.concatenate([[rho[0]], rho])
        seg_of = np.concatenate([[-1], seg_of])
    n = len(h)
    s_nodes = np.concatenate([[0.0], np.cumsum(h)]) - (0.0 if native_clamp else h[0])
    position = s_nodes[None, :] * e3[:, None]

    class Sim(ea.BaseSystemCollection, ea.Constraints, ea.Forcing, ea.Damping, ea.CallBacks):
        pass

    sim = Sim()
    rod = ea.CosseratRod.straight_rod(
        n,
        position[:, 0],
        e3,
        normal,
        float(h.sum()),
        t.radius,
        rho,  # per-element density
        youngs_modulus=float(young.mean()),
        shear_modulus=float(young.mean()) / 3.0,
        position=position,
    )
    # material per element: stretch/shear (stiffened), and bending on the Voronoi domains
    # between element centres with the harmonic mean (the moment is continuous there)
    A, I = t.area, t.second_moment
    G = young / 3.0  # incompressible silicone
    alpha_c = 27.0 / 28.0
    rod.shear_matrix[0, 0, :] = stiffen * alpha_c * G * A
    rod.shear_matrix[1, 1, :] = stiffen * alpha_c * G * A
    rod.shear_matrix[2, 2, :] = stiffen * young * A
    EI = young * I
    compliance = h[:-1] / (2 * EI[:-1]) + h[1:] / (2 * EI[1:])
    if not native_clamp:
        compliance[0] = h[1] / (2 * EI[1])  # only the rod outside the introducer bends
    voronoi = 0.5 * (h[:-1] + h[1:])
    rod.bend_matrix[0, 0, :] = voronoi / compliance
    rod.bend_matrix[1, 1, :] = voronoi / compliance
    GJ = G * 2 * I
    rod.bend_matrix[2, 2, :] = voronoi / (h[:-1] / (2 * GJ[:-1]) + h[1:] / (2 * GJ[1:]))
    sim.append(rod)
    if native_clamp:  # PyElastica's cantilever: node 0 and the first element's directors
        sim.constrain(rod).using(
            ea.OneEndFixedBC, constrained_position_idx=(0,), constrained_director_idx=(0,)
        )
    else:  # the ghost element is the introducer: both its nodes and its directors fixed
        sim.constrain(rod).using(
            ea.FixedConstraint, constrained_position_idx=(0, 1), constrained_director_idx=(0,)
        )
    sim.add_forcing_to(rod).using(ea.GravityForces, acc_gravity=np.array([*env.g, 0.0]))

    # material-frame moments: at rest the directors are (d1, d2, d3) = (z, d3 x z, e_ins)
    Q0 = rod.director_collection[..., 0].copy()
    m_local = np.zeros((3, n))
    for i in range(n):
        if seg_of[i] >= 0:
            m_lab = np.array([*mu[seg_of[i]], 0.0]) * h[i] / t.magnetic_length
            m_local[:, i] = Q0 @ m_lab
    B3 = np.array([*B, 0.0])
    ramp = 0.1 * final_time

    class UniformFieldTorque(ea.NoForces):
        """Torque of a homogeneous field on the material-frame moments: m x (Q B)."""

        def apply_torques(self, system, time: float = 0.0) -> None:
            Bt = B3 * min(1.0, float(time) / ramp)  # ramped in: a gentle start
            QB = np.einsum("ijk,j->ik", system.director_collection, Bt)
            system.external_torques += np.cross(m_local, QB, axis=0)

    sim.add_forcing_to(rod).using(UniformFieldTorque)
    # bending period ~ 2 pi / (3.5 sqrt(EI / (rho A L^4))): damp at about twice that rate
    omega = 3.516 * np.sqrt(EI.mean() / (rho.mean() * A * L**4))
    sim.dampen(rod).using(
        ea.AnalyticalLinearDamper, uniform_damping_constant=damping * omega, time_step=dt
    )

    snapshots: list[np.ndarray] = []

    class Snap(ea.CallBackBaseClass):
        def make_callback(self, system, time, current_step: int) -> None:  # noqa: ARG002
            if current_step % max(1, int(0.1 * final_time / dt)) == 0:
                snapshots.append(system.position_collection[:2].T.copy())

    sim.collect_diagnostics(rod).using(Snap)
    sim.finalize()
    stepper = ea.PositionVerlet()
    ea.integrate(stepper, sim, final_time, round(final_time / dt), progress_bar=False)
    pos = rod.position_collection[:2].T.copy()
    stretch = float(np.max(np.abs(np.linalg.norm(np.diff(pos, axis=0), axis=1) / h - 1.0)))
    drift = (
        float(np.max(np.linalg.norm(pos - snapshots[-2], axis=1))) if len(snapshots) > 1 else np.nan
    )
    if verbose:
        for i, snap in enumerate(snapshots):
            tip = 1e3 * snap[-1]
            print(f"  t = {i * 0.1 * final_time:.3f} s: tip ({tip[0]:.4f}, {tip[1]:.4f}) mm")
    keep = slice(None) if native_clamp else slice(1, None)  # drop the ghost's inner node
    return pos[keep], s_nodes[keep], stretch, drift


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--elements-per-part", type=int, default=16, help="PyElastica elements per 7 mm part"
    )
    ap.add_argument(
        "--stiffen", type=float, default=100.0, help="factor on shear and stretch stiffness"
    )
    ap.add_argument("--final-time", type=float, default=3.0, help="simulated time [s]")
    ap.add_argument(
        "--dt", type=float, default=None, help="time step [s] (default: from the wave speed)"
    )
    ap.add_argument(
        "--damping", type=float, default=2.0, help="damping rate / first bending frequency"
    )
    ap.add_argument(
        "--rod-elements",
        type=int,
        default=DEFAULT_ELEMENTS_PER_SEGMENT,
        help="elements per segment of our rod model",
    )
    ap.add_argument("--verbose", action="store_true", help="print the tip every 10 %% of the run")
    ap.add_argument(
        "--native-clamp",
        action="store_true",
        help="PyElastica's OneEndFixedBC (first element clamped: a first-order clamp)",
    )
    args = ap.parse_args()
    try:
        import elastica  # noqa: F401
    except ImportError:
        print(
            'PyElastica is not installed: `pip install "pyelastica>=0.3.2"` (the optional '
            "extra `crosscheck`). No cross-check was run."
        )
        return 2
    t, env, mu, B = case()
    per_part = args.elements_per_part
    h = t.magnetic_length / per_part
    # explicit stepping: the stiffened axial wave must cross an element in more than one step
    c = np.sqrt(
        args.stiffen
        * max(t.plain.young_modulus, t.magnetic.young_modulus)
        / min(t.plain.density, t.magnetic.density)
    )
    dt = args.dt if args.dt else 0.5 * h / c
    print(
        f"PyElastica: {8 * per_part} elements, shear/stretch x{args.stiffen:g}, dt = {dt:.2e} s, "
        f"{args.final_time} s simulated ({round(args.final_time / dt)} steps)"
    )
    t0 = time.perf_counter()
    pos, s_nodes, stretch, drift = run_pyelastica(
        t,
        env,
        mu,
        B,
        per_part,
        args.stiffen,
        args.final_time,
        dt,
        args.damping,
        args.verbose,
        args.native_clamp,
    )
    t_pe = time.perf_counter() - t0
    t0 = time.perf_counter()
    E = args.rod_elements
    chain = Chain.at_step(rod_tentacle(t, E), env, t.n_segments)
    eq = minimize(chain, np.zeros(chain.n_links), mu, B)
    _, p = chain.kinematics(eq.theta)
    shape = Shape(
        step=t.n_segments,
        joint_angles=eq.q,
        points=p,
        stable=eq.positive_definite,
        min_hessian_eigenvalue=0.0,
        snap_through=False,
    )
    t_rod = time.perf_counter() - t0
    L = t.n_segments * t.segment_length
    ours = points_at(shape, t.segment_length, np.clip(s_nodes, 0.0, L))
    ff = rod_simulate(t, env, mu, np.tile(B, (t.n_segments, 1)), elements_per_segment=E)[-1]
    ff_gap = float(np.max(np.linalg.norm(ff.points - p, axis=1)))
    d = np.linalg.norm(pos - ours, axis=1)
    print(
        f"PyElastica wall time {t_pe:.1f} s (incl. numba compilation on a first run); "
        f"rod model {1e3 * t_rod:.1f} ms"
    )
    print(
        f"rod model ({E} elements/segment): converged={eq.converged}, "
        f"tip at ({1e3 * p[-1, 0]:.3f}, {1e3 * p[-1, 1]:.3f}) mm; "
        f"follow-the-leader insertion lands within {1e3 * ff_gap:.2e} mm of it"
    )
    print(
        f"PyElastica: tip at ({1e3 * pos[-1, 0]:.3f}, {1e3 * pos[-1, 1]:.3f}) mm, "
        f"max stretch {stretch:.1e}, "
        f"movement over the last 10 % of the run {1e3 * drift:.2e} mm"
    )
    print(
        f"difference: tip {1e3 * d[-1]:.4f} mm, max along the rod {1e3 * d.max():.4f} mm, "
        f"RMS {1e3 * np.sqrt(np.mean(d**2)):.4f} mm (tip deflection from straight "
        f"{1e3 * np.linalg.norm(p[-1] - L * env.e_ins):.2f} mm)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
