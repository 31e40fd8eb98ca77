"""The 3-D insertion (forward.insert with a SpatialEnvironment) against the planar engine,
closed forms, finite differences of an independent energy, and the rod's convergence.

The independent energy here is built from SciPy's rotations (not solvers.spatial's SO(3)
code): U = 1/2 sum phi_j^T K_j phi_j - sum (R_j b_j) . B - sum m_j g . c_j, with the
chain's per-link data (lengths, masses, springs, moment shares) taken from the chain.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.optimize import brentq
from scipy.spatial.transform import Rotation

from solvers import Environment, ProblemError, Tentacle
from solvers.forward import equilibrium_sensitivity, insert, simulate
from solvers.path import DesiredPath
from solvers.rod import check_on_rod, points_at, rod_insertion
from solvers.sources import Uniform
from solvers.spatial import SpatialChain, SpatialEnvironment, equilibrium

ZERO_G = SpatialEnvironment(gravity=(0.0, 0.0, 0.0))


# ------------------------------------------------------------------ independent model
def _rotations_of(shape) -> np.ndarray:
    """R (N, 3, 3) from the shape's unit quaternions (w, x, y, z)."""
    q = shape.frames
    return Rotation.from_quat(np.column_stack([q[:, 1:], q[:, :1]])).as_matrix()


def _energy(ch: SpatialChain, Q: np.ndarray, mu: np.ndarray, B: np.ndarray) -> float:
    """U [J] of the chain whose joints are the relative rotations Q (N, 3, 3)."""
    R = np.empty_like(Q)
    acc = np.eye(3)
    for j, Qj in enumerate(Q):
        acc = acc @ Qj
        R[j] = acc
    phi = Rotation.from_matrix(Q).as_rotvec()
    e = ch.e_ins
    kb, kt = ch.stiffness, ch.stiffness / (1.0 + ch.poisson_ratio)
    along = phi @ e
    elastic = 0.5 * float(np.sum(kb * (np.sum(phi * phi, 1) - along**2) + kt * along**2))
    b = ch.fraction[:, None] * mu[ch.segment]
    magnetic = float(np.sum(np.einsum("jab,jb->ja", R, b) @ B))
    d = R @ e
    p = np.vstack([np.zeros(3), np.cumsum(ch.h[:, None] * d, axis=0)])
    c = p[:-1] + 0.5 * ch.h[:, None] * d
    gravity = float(np.sum(ch.mass * (c @ ch.g)))
    return elastic - magnetic - gravity


def _relative(R: np.ndarray) -> np.ndarray:
    Q = R.copy()
    Q[1:] = np.swapaxes(R[:-1], 1, 2) @ R[1:]
    return Q


def _perturbed(Q: np.ndarray, eps: np.ndarray) -> np.ndarray:
    """The joint-local chart: Q_i -> Q_i exp([eps_i]x) (rotate link i and all distal)."""
    return Q @ Rotation.from_rotvec(eps.reshape(-1, 3)).as_matrix()


def _fd_gradient_hessian(ch, Q, mu, B, h=1e-4):
    n = 3 * len(Q)
    E = np.eye(n)

    def U(x):
        return _energy(ch, _perturbed(Q, x), mu, B)

    g = np.array([(U(h * E[i]) - U(-h * E[i])) / (2 * h) for i in range(n)])
    H = np.empty((n, n))
    for i in range(n):
        for j in range(i, n):
            H[i, j] = H[j, i] = (
                U(h * (E[i] + E[j])) - U(h * (E[i] - E[j])) - U(h * (E[j] - E[i]))
                + U(-h * (E[i] + E[j]))
            ) / (4 * h * h)
    return g, H


def _random_3d(seed: int, n: int = 3, L: int = 2, field: float = 0.004):
    rng = np.random.default_rng(seed)
    t = Tentacle(n_segments=n, links_per_segment=L)
    mu = rng.normal(size=(n, 3))
    mu *= t.moment_magnitude / np.linalg.norm(mu, axis=1, keepdims=True)
    B = rng.normal(size=(n, 3)) * field
    env = SpatialEnvironment(gravity=tuple(rng.normal(size=3) * 5.0))
    return t, env, mu, B


# ---------------------------------------------------------------- the plane, exactly
@pytest.mark.parametrize("L", [1, 4])
@pytest.mark.parametrize("seed", [6, 27])
def test_the_3d_insertion_in_the_plane_is_the_planar_insertion(seed: int, L: int) -> None:
    """In-plane moments, fields and gravity: where the planar branch stays stable in 3-D
    (these designs, bent 20-40 degrees, do; many planar designs lose stability out of the
    plane on the way, e.g. seed 23 at one link per segment while a segment is pushed out),
    the 3-D engine follows the planar one."""
    rng = np.random.default_rng(seed)
    n = 4
    fm = rng.choice([0.001, 0.0015, 0.002, 0.003])
    ang = rng.uniform(-math.pi, math.pi, n)
    B = rng.normal(size=(n, 2)) * fm
    t = Tentacle(n_segments=n, links_per_segment=L)
    mu = t.moment_magnitude * np.stack([np.cos(ang), np.sin(ang)], 1)
    env = Environment()
    planar = insert(t, env, mu, B)
    spatial = insert(
        t, SpatialEnvironment.from_planar(env), np.c_[mu, np.zeros(n)], np.c_[B, np.zeros(n)]
    )
    assert max(abs(np.sum(s.joint_angles)) for s in planar.shapes) > math.radians(20)
    for a, b in zip(planar.shapes, spatial.shapes, strict=True):
        N = a.step * L
        assert b.points.shape == (N + 1, 3) and b.joint_angles.shape == (N, 3)
        assert b.frames.shape == (N, 4) and a.frames is None
        assert np.abs(b.points[:, :2] - a.points).max() < 1e-9 * t.segment_length
        assert np.abs(b.points[:, 2]).max() < 1e-12
        assert np.abs(b.joint_angles[:, 2] - a.joint_angles).max() < 1e-9
        assert np.abs(b.joint_angles[:, :2]).max() < 1e-12
        # the frames are rotations about z by the absolute angles
        theta = np.cumsum(a.joint_angles)
        expected = Rotation.from_rotvec(np.c_[np.zeros((N, 2)), theta]).as_matrix()
        assert np.abs(_rotations_of(b) - expected).max() < 1e-9
        assert (b.stable, b.snap_through, b.converged) == (a.stable, a.snap_through, a.converged)
        # the 3-D margin also counts the out-of-plane modes: never above the planar one
        assert b.stability_margin <= a.stability_margin + 1e-9


# ------------------------------------------------------------------ closed forms in 3-D
def test_one_axial_magnet_bends_towards_an_out_of_plane_field_by_the_analytic_angle() -> None:
    """One link, axial moment C e_ins, no gravity, a field at angle psi from e_ins out of
    any coordinate plane: it bends in the plane of e_ins and B by theta with
    k theta = C |B| sin(psi - theta), and nothing twists."""
    t = Tentacle(n_segments=1)
    e = np.array(ZERO_G.insertion_direction)
    mu = t.moment_magnitude * e[None, :]
    B_dir = np.array([0.6, 0.2, 0.75])
    B_dir /= np.linalg.norm(B_dir)
    psi = math.acos(float(B_dir @ e))
    ch = SpatialChain.at_step(t, ZERO_G, 1)
    k = float(ch.stiffness[0])
    b = 1.4 * k / t.moment_magnitude
    (shape,) = simulate(t, ZERO_G, mu, b * B_dir[None, :])
    theta = brentq(lambda x: k * x - t.moment_magnitude * b * math.sin(psi - x), 0.0, psi)
    axis = np.cross(e, B_dir)
    axis /= np.linalg.norm(axis)
    assert shape.stable and not shape.snap_through and shape.converged
    assert np.abs(shape.joint_angles[0] - theta * axis).max() < 1e-9
    tip = Rotation.from_rotvec(theta * axis).apply(e) * t.segment_length
    assert np.abs(shape.points[-1] - tip).max() < 1e-12
    # the lowest Hessian eigenvalue of the bending mode: k + C |B| cos(psi - theta)
    lam_bend = k + t.moment_magnitude * b * math.cos(psi - theta)
    assert shape.min_hessian_eigenvalue <= lam_bend * (1 + 1e-8)


def test_a_transverse_magnet_against_the_field_twists_out_of_a_planar_stable_shape() -> None:
    """One link, moment C e_x across e_ins, field -|B| e_x with k_t < C |B| < k_b: straight is
    an equilibrium throughout the ramp and stable in the plane (k_b - C |B| > 0), but the
    torsion mode (k_t - C |B|) turns unstable on the way. The 3-D insertion must report the
    loss of stability and end twisted by psi with k_t psi = C |B| sin psi (torque balance
    about e_ins), the link still straight."""
    t = Tentacle(n_segments=1)
    C = t.moment_magnitude
    ch = SpatialChain.at_step(t, ZERO_G, 1)
    kb, kt = float(ch.stiffness[0]), float(ch.torsion[0])
    assert kt < kb
    b = 0.85 * kb / C
    planar = insert(t, Environment(gravity=(0.0, 0.0)), [[C, 0.0]], [[-b, 0.0]])
    (p,) = planar.shapes
    assert p.stable and not p.snap_through and abs(p.joint_angles[0]) < 1e-12
    assert p.min_hessian_eigenvalue == pytest.approx(kb - C * b, rel=1e-9)
    # the planar equilibrium is unstable in 3-D: lambda_min < 0 there
    mu3, B3 = np.array([[C, 0.0, 0.0]]), np.array([-b, 0.0, 0.0])
    _, _, H = ch.evaluate(np.eye(3)[None], mu3, B3)
    _, lam = ch.stability(np.eye(3)[None], H)
    assert lam == pytest.approx(kt - C * b, rel=1e-9) and lam < 0.0 < p.min_hessian_eigenvalue
    # the 3-D insertion sees the bifurcation and lands on the twisted minimum
    ins = insert(t, ZERO_G, mu3, B3[None, :])
    (s,) = ins.shapes
    assert s.snap_through and s.stable and s.converged
    psi = brentq(lambda x: kt * x - C * b * math.sin(x), 0.5, math.pi)
    e = ch.e_ins
    twist = float(s.joint_angles[0] @ e)
    assert abs(twist) == pytest.approx(psi, rel=1e-9)
    assert np.abs(s.joint_angles[0] - twist * e).max() < 1e-9  # pure torsion
    assert np.abs(s.points[-1] - t.segment_length * e).max() < 1e-12  # still straight
    R = _rotations_of(s)[0]
    torque = np.cross(R @ mu3[0], B3)
    assert float(torque @ e) == pytest.approx(kt * twist, rel=1e-9)
    # the twisted minimum: the torsion stiffness k_t - C |B| cos psi
    assert s.min_hessian_eigenvalue == pytest.approx(
        min(kt - C * b * math.cos(psi), kb), rel=1e-6
    )


# ----------------------------------------------------- finite differences of the energy
@pytest.mark.parametrize("seed", [0, 1])
def test_3d_shapes_are_stationary_points_of_an_independent_energy(seed: int) -> None:
    t, env, mu, B = _random_3d(seed)
    ins = insert(t, env, mu, B)
    k = t.reference_stiffness
    twisted = 0.0
    for s, st in zip(ins.shapes, ins.states, strict=True):
        ch = st.chain
        R = _rotations_of(s)
        assert np.abs(R - st.equilibrium.R).max() < 1e-12
        Q = _relative(R)
        assert np.abs(Rotation.from_matrix(Q).as_rotvec() - s.joint_angles).max() < 1e-12
        g, H = _fd_gradient_hessian(ch, Q, mu, B[s.step - 1])
        assert np.abs(g).max() < 1e-7 * k
        lam = float(np.linalg.eigvalsh(H)[0])
        assert s.min_hessian_eigenvalue == pytest.approx(lam, rel=1e-4, abs=1e-5 * k)
        assert s.stable == (lam > 0.0)
        twisted = max(twisted, float(np.abs(s.joint_angles @ ch.e_ins).max()))
        # the points are the chain of the frames
        d = R @ ch.e_ins
        p = np.vstack([np.zeros(3), np.cumsum(ch.h[:, None] * d, axis=0)])
        assert np.abs(p - s.points).max() < 1e-14
    assert twisted > 1e-3  # an out-of-plane design twists


def test_torque_balance_about_the_link_axis_with_twist() -> None:
    """At every joint the loads' moment about the joint, along the link axis, balances the
    elastic moment (a derivative of the elastic energy alone under the distal part's rigid
    rotation about that axis): torsion carries load."""
    t, env, mu, B = _random_3d(4, n=2, L=2, field=0.006)
    ins = insert(t, env, mu, B)
    s, st = ins.shapes[-1], ins.states[-1]
    assert s.stable
    ch = st.chain
    R = _rotations_of(s)
    Q = _relative(R)
    b = ch.fraction[:, None] * mu[ch.segment]
    d = R @ ch.e_ins
    c = s.points[:-1] + 0.5 * ch.h[:, None] * d
    free = SpatialChain(t, ZERO_G, ch.length)  # the elastic energy alone (no loads)
    zero_mu = np.zeros_like(mu)
    h = 1e-5
    carried = []
    for i in range(ch.n_links):
        axis_body = ch.e_ins  # link i's axis in its own frame: rotate Q_i about it
        Up = _energy(free, _perturbed(Q, _at(i, h * axis_body, len(Q))), zero_mu, B[-1])
        Um = _energy(free, _perturbed(Q, _at(i, -h * axis_body, len(Q))), zero_mu, B[-1])
        elastic = (Up - Um) / (2 * h)
        loads = np.cross(np.einsum("jab,jb->ja", R[i:], b[i:]), B[-1]).sum(0)
        loads += np.cross(c[i:] - s.points[i], ch.mass[i:, None] * ch.g).sum(0)
        assert elastic == pytest.approx(float(loads @ d[i]), rel=1e-6, abs=1e-9 * ch.k_ref)
        carried.append(abs(elastic))
    assert max(carried) > 1e-3 * ch.k_ref  # the twisting moments are not trivially zero


def _at(i: int, v: np.ndarray, N: int) -> np.ndarray:
    eps = np.zeros((N, 3))
    eps[i] = v
    return eps


def test_stable_3d_shapes_are_local_minima() -> None:
    t, env, mu, B = _random_3d(1)
    ins = insert(t, env, mu, B)
    rng = np.random.default_rng(0)
    for s, st in zip(ins.shapes, ins.states, strict=True):
        if not s.stable:
            continue
        Q = _relative(_rotations_of(s))
        U0 = _energy(st.chain, Q, mu, B[s.step - 1])
        for _ in range(5):
            eps = rng.normal(size=Q.shape[0] * 3) * 1e-4
            assert _energy(st.chain, _perturbed(Q, eps), mu, B[s.step - 1]) > U0


# ------------------------------------------------------------------------- sensitivities
def test_equilibrium_sensitivity_in_3d_matches_re_solved_equilibria() -> None:
    t, env, mu, B = _random_3d(2)
    ins = insert(t, env, mu, B)
    st = ins.states[-1]
    assert st.equilibrium.positive_definite
    ch, eq, Bk = st.chain, st.equilibrium, B[-1]
    sens = equilibrium_sensitivity(ch, eq, mu, Bk)
    assert sens is not None
    dmu, dB = sens
    assert dmu.shape == (ch.n_links, 3, t.n_segments, 3) and dB.shape == (ch.n_links, 3, 3)

    def moved(mu_x, B_x):
        e = equilibrium(ch, eq.phi, mu_x, B_x)
        assert e.converged
        return Rotation.from_matrix(np.swapaxes(eq.R, 1, 2) @ e.R).as_rotvec()

    hm = 1e-4 * t.moment_magnitude
    for seg in range(t.n_segments):
        for a in range(3):
            E = np.zeros_like(mu)
            E[seg, a] = hm
            fd = (moved(mu + E, Bk) - moved(mu - E, Bk)) / (2 * hm)
            assert np.abs(fd - dmu[:, :, seg, a]).max() < 1e-5 * np.abs(dmu).max()
    hB = 1e-7
    for a in range(3):
        E = np.zeros(3)
        E[a] = hB
        fd = (moved(mu, Bk + E) - moved(mu, Bk - E)) / (2 * hB)
        assert np.abs(fd - dB[:, :, a]).max() < 1e-5 * np.abs(dB).max()


def test_no_sensitivity_on_an_unstable_3d_equilibrium() -> None:
    t = Tentacle(n_segments=1)
    ch = SpatialChain.at_step(t, ZERO_G, 1)
    C = t.moment_magnitude
    mu, B = np.array([[C, 0.0, 0.0]]), np.array([-0.85 * ch.stiffness[0] / C, 0.0, 0.0])
    eq = equilibrium(ch, np.zeros((1, 3)), mu, B, max_newton=0)  # the straight saddle
    assert not eq.positive_definite
    assert equilibrium_sensitivity(ch, eq, mu, B) is None


# --------------------------------------------------------------------------- interface
def test_3d_inputs_are_checked_and_a_uniform_source_is_the_field() -> None:
    t = Tentacle(n_segments=2)
    env = SpatialEnvironment()
    mu = np.tile([0.0, -t.moment_magnitude, 0.0], (2, 1))
    B = np.array([[0.003, 0.0, 0.002], [0.0, 0.002, -0.003]])
    with pytest.raises(ProblemError) as err:
        insert(t, env, mu[:, :2], B)
    assert err.value.location == ("magnetization",)
    with pytest.raises(ProblemError) as err:
        insert(t, env, mu, B[:, :2])
    assert err.value.location == ("fields",)
    with pytest.raises(ProblemError):
        insert(t, Environment(), mu, B)  # 3-D vectors in a planar environment
    plain = simulate(t, env, mu, B)
    with_source = simulate(t, env, mu, B, source=Uniform())
    for a, b in zip(plain, with_source, strict=True):
        assert np.array_equal(a.points, b.points) and a.field_at_links is None


# ------------------------------------------------------------------------------- the rod
def test_the_3d_rod_converges_at_second_order() -> None:
    """Errors at 8, 16, 32 links per segment against 64: with e(E) = c (E^-2 - 64^-2) the
    ratios are 63/15 = 4.2 and 15/3 = 5."""
    t, env, mu, B = _random_3d(3, n=2, L=1, field=0.004)
    runs = {E: rod_insertion(t, env, mu, B, elements_per_segment=E) for E in (8, 16, 32, 64)}
    dl = t.segment_length
    err = {}
    for E in (8, 16, 32):
        worst = 0.0
        for a, b in zip(runs[E].shapes, runs[64].shapes, strict=True):
            assert a.converged and not a.snap_through
            s = np.linspace(0.0, a.step * dl, 4 * a.step + 1)
            worst = max(worst, float(np.abs(points_at(a, dl, s) - points_at(b, dl, s)).max()))
        err[E] = worst
    assert err[8] > 1e-6  # the design bends the rod: the errors are not round-off
    assert 4.2 * 0.85 < err[8] / err[16] < 4.2 * 1.15
    assert 5.0 * 0.85 < err[16] / err[32] < 5.0 * 1.15


def test_check_on_rod_takes_a_3d_design() -> None:
    """The rod check of a 3-D design: its shapes are the chain at 64 links per segment,
    sampled at the design chain's joints, in 3-D."""
    t, env, mu, B = _random_3d(3, n=2, L=1, field=0.004)
    own = insert(t, env, mu, B)
    assert not any(s.snap_through for s in own.shapes)
    final = own.shapes[-1]
    desired = DesiredPath(joint_angles=final.joint_angles, points=final.points)
    problem = SimpleNamespace(
        tentacle=t, environment=env, obstacles=(), min_clearance=0.0, desired=desired
    )
    result = SimpleNamespace(
        tentacle=t, magnetization=mu, fields=B, shapes=own.shapes,
        metrics=SimpleNamespace(residual_norm=0.0),
    )
    check = check_on_rod(problem, result, elements_per_segment=16)
    assert all(check.converged)
    assert [p.shape for p in check.points] == [(2, 3), (3, 3)]
    rod = rod_insertion(t, env, mu, B, elements_per_segment=16)
    for pts, shape in zip(check.points, rod.shapes, strict=True):
        # the design chain's joints (every dl) are every 16th node of the rod
        assert np.abs(pts - shape.points[::16]).max() < 1e-15
    # the paper's one link per segment and the rod differ by millimetres on a bent design
    assert 1e-5 < check.deviation_rms < 1e-2
    assert check.metrics.final_tip == pytest.approx(
        float(np.linalg.norm(rod.shapes[-1].points[-1] - final.points[-1])), rel=1e-12
    )


def test_the_compiled_softest_mode_is_the_dense_eigensolvers() -> None:
    """BlockTridiagonal.lowest (bisection on the inertia count, inverse iteration, Rayleigh
    quotient; what the 3-D Newton and the saddle escape use) against LAPACK's eigh."""
    from solvers.spatial import BlockTridiagonal

    rng = np.random.default_rng(7)
    for N in (1, 2, 5, 24):
        for _ in range(3):
            D = rng.normal(size=(N, 3, 3))
            D = D + np.swapaxes(D, 1, 2)
            H = BlockTridiagonal(D, rng.normal(size=(N - 1, 3, 3)))
            w, V = np.linalg.eigh(H.full())
            lam, v = H.lowest()
            assert lam == pytest.approx(w[0], rel=1e-12, abs=1e-12)
            assert abs(abs(float(v.reshape(-1) @ V[:, 0])) - 1.0) < 1e-12
            flat = v.reshape(-1)
            assert flat[np.argmax(np.abs(flat))] > 0.0  # the sign convention


def test_the_3d_ramp_predictor_is_the_equilibrium_tangent() -> None:
    """The predictor direction (SpatialFamily.tangent: H^-1 of d(gradient)/ds) against
    finite differences of equilibria re-solved along the field ramp B + s dB."""
    from solvers.chains import SpatialFamily
    from solvers.forward import DEFAULT_OPTIONS

    t, env, mu, B = _random_3d(2)
    st = insert(t, env, mu, B).states[-1]
    ch, eq = st.chain, st.equilibrium
    dB = np.array([0.002, -0.001, 0.0015])
    fam = SpatialFamily(t, env, mu, DEFAULT_OPTIONS.newton)
    v = fam.tangent(eq, fam.ramp_rate(ch, dB))
    h = 1e-5

    def at(s):
        e = equilibrium(ch, eq.phi, mu, B[-1] + s * dB)
        return Rotation.from_matrix(np.swapaxes(eq.R, 1, 2) @ e.R).as_rotvec()

    fd = (at(h) - at(-h)) / (2 * h)
    assert np.abs(fd - v).max() < 1e-6 * np.abs(v).max()
    # and the predicted point, retracted on SO(3), is first-order accurate
    pred = fam.advance(eq.R, v, 1e-3)
    e = equilibrium(ch, eq.phi, mu, B[-1] + 1e-3 * dB)
    assert fam.distance(pred, e.R) < 1e-3 * fam.magnitude(v) * 1e-2


def test_3d_ramp_field_deadline_and_budget() -> None:
    from dataclasses import replace

    from solvers.errors import OutOfTime
    from solvers.forward import DEFAULT_OPTIONS, ramp_field

    t, env, mu, B = _random_3d(0)
    ins = insert(t, env, mu, B)
    st = ins.states[-1]
    # ramping back to where the run started from (B(n-1)) and forth reaches the same shape
    back, _ = ramp_field(st.chain, st.equilibrium, mu, B[-1], B[-2])
    forth, snapped = ramp_field(st.chain, back, mu, B[-2], B[-1])
    assert not snapped
    assert np.abs(forth.phi - st.equilibrium.phi).max() < 1e-8
    with pytest.raises(OutOfTime):
        insert(t, env, mu, B, deadline=0.0)
    starved = insert(t, env, mu, B, (), replace(DEFAULT_OPTIONS, max_continuation_steps=1))
    assert not starved.success and starved.continuation_steps <= 3 * t.n_segments + 3
    for s in starved.shapes:
        assert np.all(np.isfinite(s.points)) and s.frames.shape == (len(s.joint_angles), 4)


def test_a_planar_insertion_that_loses_stability_out_of_the_plane_snaps_in_3d() -> None:
    """Found by search (seed 23 of the in-plane family above, one link per segment): the
    planar insertion is smooth and stable, but at the end of the second push-out (under
    B(1)) its equilibrium is unstable out of the plane (lambda_min < 0 in 3-D, > 0 in 2-D):
    the 3-D insertion must report a snap-through at step 2."""
    from solvers.chain import Chain, minimize

    rng = np.random.default_rng(23)
    n = 4
    fm = rng.choice([0.001, 0.0015, 0.002, 0.003])
    ang = rng.uniform(-math.pi, math.pi, n)
    B = rng.normal(size=(n, 2)) * fm
    t = Tentacle(n_segments=n)
    mu = t.moment_magnitude * np.stack([np.cos(ang), np.sin(ang)], 1)
    env = Environment()
    senv = SpatialEnvironment.from_planar(env)
    planar = insert(t, env, mu, B)
    assert all(s.stable and not s.snap_through for s in planar.shapes)
    # the planar equilibrium just pushed out to two segments, still under B(1)
    ch = Chain.at_step(t, env, 2)
    eq = minimize(ch, np.r_[0.0, np.cumsum(planar.shapes[0].joint_angles)], mu, B[0])
    assert eq.converged and ch.stability(eq.hessian)[1] > 0.0
    sch = SpatialChain.at_step(t, senv, 2)
    R = Rotation.from_rotvec(np.c_[np.zeros((2, 2)), eq.theta]).as_matrix()
    mu3 = np.c_[mu, np.zeros(n)]
    g, H_fd = _fd_gradient_hessian(sch, _relative(R), mu3, np.r_[B[0], 0.0])
    assert np.abs(g).max() < 1e-9 * t.reference_stiffness  # an equilibrium in 3-D too
    assert np.linalg.eigvalsh(H_fd)[0] < 0.0  # ... but not a minimum
    spatial = insert(t, senv, mu3, np.c_[B, np.zeros(n)])
    assert spatial.shapes[1].snap_through and not spatial.shapes[0].snap_through


@pytest.mark.parametrize("L", [1, 4])
def test_the_compiled_3d_push_and_ramp_follow_the_interface_iteration(
    L: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """_spatial_kernels.push/ramp against their reference, forward._Run's iteration over
    chains.SpatialFamily (both around the compiled Newton): the same shapes, flags and
    solve counts, snap-throughs included."""
    import solvers.forward as fw

    cases = [_random_3d(seed, n=4, L=L) for seed in (0, 5)]
    t = Tentacle(n_segments=1)
    C = t.moment_magnitude
    kb = float(SpatialChain.at_step(t, ZERO_G, 1).stiffness[0])
    cases.append((t, ZERO_G, np.array([[C, 0.0, 0.0]]), np.array([[-0.85 * kb / C, 0, 0]])))
    snaps = 0
    for t, env, mu, B in cases:
        monkeypatch.setattr(fw, "_SPATIAL_KERNELS", True)
        a = insert(t, env, mu, B)
        monkeypatch.setattr(fw, "_SPATIAL_KERNELS", False)
        b = insert(t, env, mu, B)
        assert (a.continuation_steps, a.newton_iterations) == (
            b.continuation_steps, b.newton_iterations
        )
        for x, y in zip(a.shapes, b.shapes, strict=True):
            assert np.abs(x.points - y.points).max() < 1e-15
            assert np.abs(x.frames - y.frames).max() < 1e-13
            assert (x.snap_through, x.stable, x.converged) == (
                y.snap_through, y.stable, y.converged
            )
            snaps += x.snap_through
    assert snaps >= 2  # the snap-through paths are compared too


# The planar design of benchmarks/designs3d.py's n = 6 planar path (benchmarks/_paths.py,
# seed 301), rounded to 9 digits (the magnetisations rescaled to |mu| = C): inputs, not answers.
_PLANAR6_MU = np.array([
    [0.0, -1.87250000e-03], [-4.89353563e-04, -1.80742616e-03],
    [-9.10725851e-04, -1.63610350e-03], [-6.16562569e-04, 1.76807999e-03],
    [-3.56949327e-04, 1.83816306e-03], [-1.08513725e-04, 1.86935310e-03]])
_PLANAR6_B = np.array([
    [2.94126274e-05, 9.44096459e-04], [1.76282933e-04, 9.35123853e-04],
    [3.55965189e-04, 4.49112831e-04], [5.71809278e-04, -1.36847816e-03],
    [5.48366161e-04, -3.59171502e-03], [5.83542550e-05, -4.58400755e-03]])


def test_a_push_out_that_leaves_the_plane_at_a_bifurcation_snaps_for_engine_and_judge() -> None:
    """Issue 18's open question (a planar design whose 3-D insertion the engine sees snap at
    step 6 and the benchmark's judge, resolving to 2^-16, saw as continuous): while segment 6
    is pushed out under B(5) the planar branch, stable in the plane all the way, stops being a
    minimum in 3-D (the lowest eigenvalue of an independent energy's finite-difference Hessian
    changes sign near 5.59 segments): a bifurcation out of the plane, which DESIGN.md §8 calls
    a snap-through however smoothly the shape then leaves the plane. The engine says so; the
    judge (benchmarks/_paths3d.py) must too: it took the descent's escape from the saddle,
    a small move at its finest piece, for a continuous swing."""
    import sys
    from pathlib import Path

    from solvers.chain import Chain, minimize
    from solvers.model import StiffnessRule

    t = Tentacle(n_segments=6, links_per_segment=2, stiffness_rule=StiffnessRule.CONSISTENT)
    mu = t.moment_magnitude * _PLANAR6_MU / np.linalg.norm(_PLANAR6_MU, axis=1, keepdims=True)
    env = Environment()
    senv = SpatialEnvironment.from_planar(env)
    planar = insert(t, env, mu, _PLANAR6_B)
    assert all(s.stable and not s.snap_through and s.converged for s in planar.shapes)
    # the planar branch while segment 6 emerges, from the planar insertion's step 5
    theta5 = planar.states[4].equilibrium.theta
    mu3, B5 = np.c_[mu, np.zeros(6)], np.r_[_PLANAR6_B[4], 0.0]
    lowest = []
    for pushed in (5.5, 5.58, 5.61, 6.0):  # [segments outside]
        ch = Chain(t, env, pushed * t.segment_length)
        new = ch.n_links - len(theta5)
        eq = minimize(ch, np.r_[np.zeros(new), theta5], mu, _PLANAR6_B[4])
        assert eq.converged and ch.stability(eq.hessian)[0] > 0.5  # well stable in the plane
        assert np.abs(eq.theta[new:] - theta5).max() < 0.01  # the branch, carried on
        sch = SpatialChain(t, senv, pushed * t.segment_length)
        R = Rotation.from_rotvec(np.c_[np.zeros((ch.n_links, 2)), eq.theta]).as_matrix()
        g, H_fd = _fd_gradient_hessian(sch, _relative(R), mu3, B5)
        assert np.abs(g).max() < 1e-9 * t.reference_stiffness  # an equilibrium in 3-D too
        lowest.append(float(np.linalg.eigvalsh(H_fd)[0]))
    assert lowest[0] > 0.0 and lowest[1] > 0.0 and lowest[2] < 0.0 and lowest[3] < 0.0
    # the engine: step 6 snaps, nothing before it
    spatial = insert(t, senv, mu3, np.c_[_PLANAR6_B, np.zeros(6)])
    assert [s.snap_through for s in spatial.shapes] == [False] * 5 + [True]
    # the benchmark's independent judge: the same
    bench = str(Path(__file__).resolve().parents[2] / "benchmarks")
    sys.path.insert(0, bench)
    try:
        from _paths3d import Judge3D
    finally:
        sys.path.remove(bench)
    steps = Judge3D(t, senv).insert(mu3, np.c_[_PLANAR6_B, np.zeros(6)])
    assert [s.snapped for s in steps] == [False] * 5 + [True]
