"""Cross-check of the 3-D rod (solvers.spatial at 64 links per segment) against PyElastica.

    python benchmarks/elastica3d.py [--quick] [--elements-per-part 8] [--cases bend torsion ...]

Not run in CI. Needs PyElastica (the optional extra ``crosscheck``: ``pip install
"pyelastica>=0.3.2"``; PyElastica 1.0.0 installs into the project's environment without
changing its numpy or numba, so both models run in this one process). The first run
spends ~20 s compiling PyElastica's numba kernels.

The 3-D rod of DESIGN.md section 8 is the 3-D chain (solvers.spatial.SpatialChain) at rod
resolution (``solvers.rod.rod_tentacle``: 64 links per segment, consistent springs): bending
springs ``k_b`` from the compliance of the rod between link midpoints and torsion springs
``k_t = k_b / (1 + nu)`` (G J = E I / (1 + nu)). Its static equilibrium is found by
``solvers.spatial.equilibrium`` (Newton in link-local rotation coordinates), the field
ramped in by continuation from the straight rod (gravity on from the start, as in the
dynamic run), full length, no insertion history.

PyElastica's Cosserat rod (dynamic; it shears and stretches) gets the same tentacle:

* per-element density; bending stiffness on the Voronoi domains between element centres by
  the harmonic mean (the bending moment is continuous there), the twist stiffness G J with
  G = E / (2 (1 + nu)), J = 2 I the same way; shear and stretch stiffened by ``--stiffen``
  (default 100) towards the inextensible, unshearable rod of the chain;
* clamped through a rigid ghost element inside the introducer (its two nodes and its
  directors fixed), so that the first bending and twisting joint sits at the insertion
  point, as the chain's first joint does;
* gravity (GravityForces, lumped at the nodes) and the magnetic torque: element i carries
  the constant material-frame moment ``m_i = Q0_i b_i`` (b_i its share of the segment's
  body-frame magnetisation mu_s, as the chain's links carry it; Q0 the rest directors, lab
  to material) and feels the torque ``m_i x (Q_i B)`` in its material frame: DESIGN.md
  section 8's ``(R_j mu) x B`` with the chain's body-to-world R_j = Q_i^T Q0_i;
* the field ramped in over the first tenth of the run, AnalyticalLinearDamper (translation
  and rotation) at about twice the first bending frequency, so that the run ends at rest.

Cases (4 segments, the paper's materials): "bend", mixed in-plane magnetisations in an
oblique field (an out-of-plane bend); "torsion", every segment magnetised across the axis
(body x) in a field rotated about the axis by 60 degrees with an axial component, the
insertion horizontal (gravity across the axis): the segments twist to meet the field and
the twist decides where they bend and sag; "helix", the magnetisation turning 90 degrees
about the axis from segment to segment in an oblique field (a helix-like curve); "random",
random magnetisation directions on the sphere and a random 5 mT field.

Reported per case: the tip's deflection from straight, the tip difference, the largest and
RMS position difference along the rod (at PyElastica's nodes; the chain's points there by
interpolation along its straight links, exact), the total twist of each model (sum of the
torsion components of the joint rotations, degrees), the angle between the two tip frames
(degrees; it includes the twist), PyElastica's largest stretch and how far its nodes moved
over the last tenth of the run (it must be at rest).

Measured: see docs/validation.md "3-D validation".
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass

import numpy as np
from crosscheck_pyelastica import element_layout  # benchmarks/, the 2-D cross-check

from solvers.model import Tentacle
from solvers.rod import DEFAULT_ELEMENTS_PER_SEGMENT, rod_tentacle
from solvers.spatial import SpatialChain, SpatialEnvironment, equilibrium, so3_exp, so3_log


@dataclass(frozen=True)
class Case:
    name: str
    mu: np.ndarray  # (n, 3) [A m^2] body frame, row 0 the tip segment
    B: np.ndarray  # (3,) [T] world
    env: SpatialEnvironment


def unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def cases(t: Tentacle) -> list[Case]:
    C = t.moment_magnitude
    n = t.n_segments
    down = SpatialEnvironment()  # e_ins (0, -1, 0), gravity along it
    horizontal = SpatialEnvironment(gravity=(0.0, 0.0, -9.81))  # gravity across the axis
    a = np.radians([90.0, 0.0, -45.0, 30.0])  # from the distal axis in the body x-y plane
    bend = C * np.stack([np.sin(a), -np.cos(a), np.zeros(n)], -1)
    twist = C * np.tile([1.0, 0.0, 0.0], (n, 1))
    ang = np.radians(60.0)
    psi = np.radians(90.0) * np.arange(n)
    helix = C * unit(np.stack([np.cos(psi), -0.5 * np.ones(n), np.sin(psi)], -1))
    rng = np.random.default_rng(7)
    rand = C * unit(rng.normal(size=(n, 3)))
    return [
        Case("bend", bend, np.array([0.003, 0.002, 0.003]), down),
        Case("torsion", twist, 0.004 * unit([math.cos(ang), -0.6, math.sin(ang)]), horizontal),
        Case("helix", helix, np.array([0.002, 0.002, 0.005]), down),
        Case("random", rand, 0.005 * unit(rng.normal(size=3)), down),
    ]


# ------------------------------------------------------------------------------ ours
def run_chain(t: Tentacle, case: Case, elements: int, ramp: int = 20):
    """The chain at rod resolution: (points (N+1, 3), R (N, 3, 3), converged, stable)."""
    chain = SpatialChain.at_step(rod_tentacle(t, elements), case.env, t.n_segments)
    phi = np.zeros((chain.n_links, 3))
    eq = None
    for s in np.linspace(0.0, 1.0, ramp + 1):  # continuation: the branch the dynamics follows
        eq = equilibrium(chain, phi, case.mu, s * case.B)
        phi = eq.phi
    _, p = chain.kinematics(eq.R)
    return p, eq.R, eq.converged, eq.positive_definite


def interp_polyline(points: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Positions at arclengths s along a polyline (exact for straight links)."""
    node_s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    s = np.clip(s, 0.0, node_s[-1])
    return np.stack([np.interp(s, node_s, points[:, i]) for i in range(3)], -1)


def frame_at(R: np.ndarray, h: float, s: float) -> np.ndarray:
    """The orientation at arclength s of a chain of links of length h: the geodesic
    interpolation between the two nearest link centres (at (j + 1/2) h)."""
    x = min(max(s / h - 0.5, 0.0), len(R) - 1.0)
    i = min(int(x), len(R) - 2)
    w = x - i
    return R[i] @ so3_exp(w * so3_log(R[i].T @ R[i + 1]))


def frame_angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """The rotation angle [rad] between two orientations."""
    return float(np.linalg.norm(so3_log(Ra.T @ Rb)))


def total_twist(R: np.ndarray, e_ins: np.ndarray) -> float:
    """Sum of the torsion components of the joint rotations log(R_{j-1}^T R_j) [rad]."""
    Q = np.concatenate([R[:1], np.swapaxes(R[:-1], 1, 2) @ R[1:]])
    return float(np.sum(so3_log(Q) @ e_ins))


# ------------------------------------------------------------------------ PyElastica
def run_pyelastica(t: Tentacle, case: Case, per_part: int, stiffen: float, final_time: float,
                   dt: float, damping: float):
    """(node positions (M, 3), node arclengths (M,), R (E, 3, 3) body to world per element,
    max stretch, movement over the last 10 % of the run [m]); the ghost element dropped."""
    import elastica as ea  # optional extra

    nu = t.poisson_ratio
    env = case.env
    h, young, rho, seg_of = element_layout(t, per_part)
    L = float(h.sum())
    e3 = env.e_ins
    normal = unit(np.cross(e3, [1.0, 0.0, 0.0]) if abs(e3[0]) < 0.9 else np.cross(e3, [0, 0, 1]))
    # the ghost element inside the introducer, s in [-h, 0], held fixed (a second-order clamp)
    h = np.concatenate([[h[0]], h])
    young = np.concatenate([[young[0]], young])
    rho = np.concatenate([[rho[0]], rho])
    seg_of = np.concatenate([[-1], seg_of])
    n = len(h)
    s_nodes = np.concatenate([[0.0], np.cumsum(h)]) - h[0]
    position = s_nodes[None, :] * e3[:, None]

    class Sim(ea.BaseSystemCollection, ea.Constraints, ea.Forcing, ea.Damping, ea.CallBacks):
        pass

    sim = Sim()
    G = young / (2.0 * (1.0 + nu))
    rod = ea.CosseratRod.straight_rod(
        n, position[:, 0], e3, normal, float(h.sum()), t.radius, rho,
        youngs_modulus=float(young.mean()), shear_modulus=float(G.mean()), position=position,
    )
    A, I = t.area, t.second_moment
    alpha_c = 27.0 / 28.0
    rod.shear_matrix[0, 0, :] = stiffen * alpha_c * G * A
    rod.shear_matrix[1, 1, :] = stiffen * alpha_c * G * A
    rod.shear_matrix[2, 2, :] = stiffen * young * A
    voronoi = 0.5 * (h[:-1] + h[1:])

    def on_voronoi(stiff: np.ndarray) -> np.ndarray:
        compliance = h[:-1] / (2 * stiff[:-1]) + h[1:] / (2 * stiff[1:])
        compliance[0] = h[1] / (2 * stiff[1])  # only the rod outside the introducer deforms
        return voronoi / compliance

    rod.bend_matrix[0, 0, :] = on_voronoi(young * I)
    rod.bend_matrix[1, 1, :] = on_voronoi(young * I)
    rod.bend_matrix[2, 2, :] = on_voronoi(G * 2 * I)
    sim.append(rod)
    sim.constrain(rod).using(
        ea.FixedConstraint, constrained_position_idx=(0, 1), constrained_director_idx=(0,)
    )
    sim.add_forcing_to(rod).using(ea.GravityForces, acc_gravity=env.g.copy())

    Q0 = rod.director_collection.copy()  # (3, 3, n) lab -> material at rest
    m_local = np.zeros((3, n))
    for i in range(n):
        if seg_of[i] >= 0:
            m_local[:, i] = Q0[..., i] @ (case.mu[seg_of[i]] * h[i] / t.magnetic_length)
    B = case.B.copy()
    ramp = 0.1 * final_time

    class UniformFieldTorque(ea.NoForces):
        """m x (Q B) in each element's material frame, the field ramped in."""

        def apply_torques(self, system, time: float = 0.0) -> None:
            Bt = B * min(1.0, float(time) / ramp)
            QB = np.einsum("ijk,j->ik", system.director_collection, Bt)
            system.external_torques += np.cross(m_local, QB, axis=0)

    sim.add_forcing_to(rod).using(UniformFieldTorque)
    EI = young * I
    omega = 3.516 * np.sqrt(EI.mean() / (rho.mean() * A * L**4))
    sim.dampen(rod).using(
        ea.AnalyticalLinearDamper, uniform_damping_constant=damping * omega, time_step=dt
    )
    snapshots: list[np.ndarray] = []
    every = max(1, round(0.1 * final_time / dt))

    class Snap(ea.CallBackBaseClass):
        def make_callback(self, system, time, current_step: int) -> None:  # noqa: ARG002
            if current_step % every == 0:
                snapshots.append(system.position_collection.T.copy())

    sim.collect_diagnostics(rod).using(Snap)
    sim.finalize()
    ea.integrate(ea.PositionVerlet(), sim, final_time, round(final_time / dt),
                 progress_bar=False)
    pos = rod.position_collection.T.copy()
    stretch = float(np.max(np.abs(np.linalg.norm(np.diff(pos, axis=0), axis=1) / h - 1.0)))
    drift = float(np.max(np.linalg.norm(pos - snapshots[-2], axis=1)))
    Q = rod.director_collection
    R = np.einsum("jik,jlk->kil", Q, Q0)  # R_k = Q_k^T Q0_k
    return pos[1:], s_nodes[1:], R[1:], stretch, drift


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true",
                    help="4 elements per 7 mm part (about a minute a case)")
    ap.add_argument("--elements-per-part", type=int, default=None,
                    help="PyElastica elements per 7 mm part (default 8; 4 with --quick)")
    ap.add_argument("--stiffen", type=float, default=100.0,
                    help="factor on PyElastica's shear and stretch stiffness")
    ap.add_argument("--final-time", type=float, default=None,
                    help="simulated time [s] (default 3)")
    ap.add_argument("--damping", type=float, default=2.0,
                    help="damping rate / first bending frequency")
    ap.add_argument("--rod-elements", type=int, default=DEFAULT_ELEMENTS_PER_SEGMENT,
                    help="links per segment of our 3-D rod")
    ap.add_argument("--cases", nargs="+", default=None, help="a subset of the cases, by name")
    args = ap.parse_args()
    try:
        import elastica  # noqa: F401
    except ImportError:
        print('PyElastica is not installed: `pip install "pyelastica>=0.3.2"` (the optional '
              "extra `crosscheck`). No cross-check was run.")
        return 2
    per_part = args.elements_per_part or (4 if args.quick else 8)
    final_time = args.final_time or 3.0
    t = Tentacle(n_segments=4)
    h = t.magnetic_length / per_part
    c = np.sqrt(args.stiffen * max(t.plain.young_modulus, t.magnetic.young_modulus)
                / min(t.plain.density, t.magnetic.density))
    dt = 0.5 * h / c  # explicit stepping: the stiffened axial wave crosses an element in 2 steps
    todo = [k for k in cases(t) if args.cases is None or k.name in args.cases]
    print(f"PyElastica: {8 * per_part} elements (+1 ghost), shear/stretch x{args.stiffen:g}, "
          f"dt = {dt:.2e} s, {final_time} s simulated; ours: the 3-D chain at "
          f"{args.rod_elements} links per segment, field ramped in 20 steps")
    rows = []
    for case in todo:
        t0 = time.perf_counter()
        p, R, conv, stable = run_chain(t, case, args.rod_elements)
        t_ours = time.perf_counter() - t0
        t0 = time.perf_counter()
        pos, s_nodes, R_pe, stretch, drift = run_pyelastica(
            t, case, per_part, args.stiffen, final_time, dt, args.damping)
        t_pe = time.perf_counter() - t0
        L = t.n_segments * t.segment_length
        ours = interp_polyline(p, np.clip(s_nodes, 0.0, L))
        d = np.linalg.norm(pos - ours, axis=1)
        e_ins = case.env.e_ins
        tw_ours = total_twist(R, e_ins)
        tw_pe = total_twist(R_pe, e_ins)
        # the tip frames compared at PyElastica's tip element centre, ours interpolated there
        h_pe = t.magnetic_length / per_part
        frame = frame_angle(frame_at(R, t.segment_length / args.rod_elements, L - 0.5 * h_pe),
                            R_pe[-1])
        deflection = float(np.linalg.norm(p[-1] - L * e_ins))
        rows.append((case.name, deflection, d[-1], d.max(), math.sqrt(float(np.mean(d**2))),
                     math.degrees(tw_ours), math.degrees(tw_pe), math.degrees(frame), stretch,
                     drift, conv and stable, t_ours, t_pe))
        print(f"{case.name}: ours {t_ours:.1f} s (converged and stable: {conv and stable}), "
              f"PyElastica {t_pe:.1f} s; tip ours {np.round(1e3 * p[-1], 3)} mm, "
              f"PyElastica {np.round(1e3 * pos[-1], 3)} mm", flush=True)
    print()
    print(f"{'case':>8} {'tip defl':>9} {'tip diff':>9} {'max diff':>9} {'RMS diff':>9} "
          f"{'twist ours':>11} {'twist PE':>9} {'tip frame':>10} {'PE stretch':>11} "
          f"{'PE drift':>9}")
    for r in rows:
        print(f"{r[0]:>8} {1e3 * r[1]:>7.2f}mm {1e3 * r[2]:>7.4f}mm {1e3 * r[3]:>7.4f}mm "
              f"{1e3 * r[4]:>7.4f}mm {r[5]:>9.2f}deg {r[6]:>7.2f}deg {r[7]:>8.3f}deg "
              f"{r[8]:>11.1e} {1e3 * r[9]:>7.1e}mm")
    ok = all(r[10] for r in rows)
    print(f"\nevery equilibrium of ours converged and stable: {ok}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
