"""The one SCP design pipeline in 3-D: residual models against finite differences and the
spatial chain's own torques and stability, the dim-generic subproblem, and whole designs."""

from __future__ import annotations

import numpy as np
import pytest

from solvers.model import Tentacle
from solvers.path import DesiredPath
from solvers.residuals import CLEARANCE_BUFFER, Context, TorqueResidual
from solvers.spatial import SpatialChain, SpatialEnvironment


def _desired(tentacle: Tentacle, env: SpatialEnvironment, phi: np.ndarray) -> DesiredPath:
    """The desired chain of joint rotations phi (N, 3): points from the spatial chain's own
    kinematics (the test's stand-in for the 3-D walk of a polyline)."""
    chain = SpatialChain.at_step(tentacle, env, tentacle.n_segments)
    _, pts = chain.kinematics(chain.orientations(phi))
    return DesiredPath(joint_angles=phi, points=pts)


def _ctx(n: int = 3, L: int = 1, seed: int = 0, rank: int = 2) -> Context:
    rng = np.random.default_rng(seed)
    t = Tentacle(n_segments=n, links_per_segment=L)
    env = SpatialEnvironment()
    phi = rng.uniform(-0.15, 0.15, (n * L, 3))
    return Context(tentacle=t, environment=env, desired=_desired(t, env, phi), obstacles=(),
                   max_field=0.02, stability_rank=rank)


def _x(ctx: Context, rng: np.random.Generator) -> np.ndarray:
    mu = rng.normal(size=(ctx.n, 3))
    mu /= np.linalg.norm(mu, axis=1, keepdims=True)
    B = rng.uniform(-0.7, 0.7, (ctx.n, 3))
    return np.concatenate([mu.ravel(), B.ravel()])


@pytest.mark.parametrize("L", [1, 2])
def test_torque_residual_is_the_spatial_chains_torques(L: int) -> None:
    """r = tau(R_desired, mu, B_k) / k for every step, stacked (tau from SpatialChain)."""
    ctx = _ctx(3, L)
    x = _x(ctx, np.random.default_rng(1))
    res = TorqueResidual(ctx)
    ev = res.evaluate(x)
    mu, B = ctx.unpack(x)
    want = []
    for k, chain in enumerate(ctx.chains):
        R = chain.orientations(ctx.desired.at_step(k + 1, L))
        want.append(chain.torques(R, mu, B[k]).ravel() / ctx.k_ref)
    np.testing.assert_allclose(ev.r, np.concatenate(want), rtol=1e-10, atol=1e-13)
    assert ctx.dim == 3 and ctx.p == 6 * ctx.n and len(ev.margins) == ctx.n


def test_torque_residual_jacobian_and_lmi_match_finite_differences() -> None:
    ctx = _ctx(3, 2, seed=3, rank=3)
    rng = np.random.default_rng(4)
    x = _x(ctx, rng)
    res = TorqueResidual(ctx)
    ev = res.linearize(res.evaluate(x))
    h = 1e-6
    J_fd = np.zeros_like(ev.J)
    for i in range(ctx.p):
        e = np.zeros(ctx.p)
        e[i] = h
        J_fd[:, i] = (res.evaluate(x + e).r - res.evaluate(x - e).r) / (2 * h)
    np.testing.assert_allclose(ev.J, J_fd, atol=1e-8 * np.abs(J_fd).max())
    # the LMI: V^T Hq(x) V with the modes V held fixed, differentiated numerically
    sp = res.spatial
    mu, B = ctx.unpack(x)
    for k in range(ctx.n):
        lam, V = sp.modes(k, mu, B, ctx.ranks()[k])
        np.testing.assert_allclose(ev.M0[k], np.diag(lam), atol=1e-12)
        A_fd = np.zeros_like(ev.A[k])
        for i in range(ctx.p):
            e = np.zeros(ctx.p)
            e[i] = h
            Hp = sp.joint_hessian(k, *ctx.unpack(x + e))
            Hm = sp.joint_hessian(k, *ctx.unpack(x - e))
            A_fd[:, i] = (V.T @ (Hp - Hm) @ V).ravel() / (2 * h)
        np.testing.assert_allclose(ev.A[k], A_fd, atol=1e-7 * max(np.abs(A_fd).max(), 1e-3))


def test_torque_phase_margin_is_the_chains_stability_at_an_equilibrium() -> None:
    """Where the desired shape is an equilibrium, the torque phase's margin (soft mode of
    (T^T H T, blockdiag K)) is the spatial chain's own stability margin there."""
    from solvers.spatial import equilibrium

    t = Tentacle(n_segments=3)
    env = SpatialEnvironment()
    rng = np.random.default_rng(5)
    mu = rng.normal(size=(3, 3))
    mu *= t.moment_magnitude / np.linalg.norm(mu, axis=1, keepdims=True)
    B = np.array([0.004, -0.006, 0.003])
    chain = SpatialChain.at_step(t, env, 3)
    eq = equilibrium(chain, np.zeros((3, 3)), mu, B)
    assert eq.converged and eq.positive_definite
    ctx = Context(tentacle=t, environment=env, desired=_desired(t, env, eq.phi), obstacles=(),
                  max_field=0.02, stability_rank=2)
    res = TorqueResidual(ctx)
    Bs = np.tile(B, (3, 1))
    ev = res.evaluate(ctx.pack(mu, Bs))
    assert np.max(np.abs(ev.r[ev.bounds[2]:])) < 1e-8  # the final step is balanced
    margin, _ = chain.stability(eq.R, eq.hessian)
    assert ev.margins[2] == pytest.approx(margin, rel=1e-6)


def _stable_design(ctx: Context, seed: int) -> np.ndarray:
    """A random scaled design whose insertion is stable at every step without snap-through."""
    from solvers.forward import insert

    rng = np.random.default_rng(seed)
    for _ in range(50):
        x = _x(ctx, rng)
        x[3 * ctx.n :] *= 0.5
        ins = insert(ctx.tentacle, ctx.environment, *ctx.unpack(x))
        if all(s.stable and not s.snap_through and s.converged and s.stability_margin > 0.1
               for s in ins.shapes):
            return x
    raise AssertionError("no stable design")  # pragma: no cover


@pytest.mark.parametrize("L", [1, 2])
def test_reached_residual_jacobian_and_lmi_match_finite_differences(L: int) -> None:
    """J = d(centres)/dx through the link-local sensitivities, and the LMI's total
    derivative (the shape's motion included), against central differences of full
    insertions."""
    from solvers.residuals import ReachedShapeResidual

    ctx = _ctx(3, L, seed=7, rank=3)
    x = _stable_design(ctx, 8)
    res = ReachedShapeResidual(ctx)
    ev = res.linearize(res.evaluate(x))
    h = 1e-6
    plus, minus = [], []
    for i in range(ctx.p):
        e = np.zeros(ctx.p)
        e[i] = h
        plus.append(res.evaluate(x + e))
        minus.append(res.evaluate(x - e))
    J_fd = np.stack([(p.r - m.r) / (2 * h) for p, m in zip(plus, minus, strict=True)], axis=1)
    np.testing.assert_allclose(ev.J, J_fd, atol=2e-5 * np.abs(J_fd).max())
    from solvers.residuals import _k_inv_half, spatial_soft_modes

    for k, st in enumerate(ev.states):
        chain = st.chain
        lam, V = spatial_soft_modes(chain.joint_hessian(st.equilibrium.R, st.equilibrium.hessian),
                                    _k_inv_half(chain.K), ctx.ranks()[k])
        np.testing.assert_allclose(np.diag(ev.M0[k]), lam, atol=1e-12)
        assert lam[0] == pytest.approx(st.margin, rel=1e-6)

        def proj(e: object, k: int = k, V: np.ndarray = V) -> np.ndarray:
            s = e.states[k]
            return V.T @ s.chain.joint_hessian(s.equilibrium.R, s.equilibrium.hessian) @ V

        A_fd = np.stack([(proj(p) - proj(m)).ravel() / (2 * h)
                         for p, m in zip(plus, minus, strict=True)], axis=1)
        np.testing.assert_allclose(ev.A[k], A_fd, atol=2e-5 * np.abs(A_fd).max())


def test_reached_predictor_corrector_agrees_with_the_full_insertion() -> None:
    from solvers.residuals import ReachedShapeResidual

    ctx = _ctx(3, 2, seed=9)
    x = _stable_design(ctx, 10)
    res = ReachedShapeResidual(ctx)
    ev = res.linearize(res.evaluate(x))
    dx = np.random.default_rng(11).normal(size=ctx.p) * 0.01
    pred = res.evaluate(x + dx, near=ev)
    full = res.evaluate(x + dx)
    assert not pred.confirmed and full.confirmed
    np.testing.assert_allclose(pred.r, full.r, atol=1e-8)
    np.testing.assert_allclose(pred.margins, full.margins, rtol=1e-6)
    # a predicted state leaves lambda_min out until read; read, it is its equilibrium's
    # (the dense eigenvalues) and the full insertion's
    for p_st, f_st in zip(pred.states, full.states, strict=True):
        assert p_st._min_eigenvalue is None
        eq = p_st.equilibrium
        dense = p_st.chain.stability_dense(eq.R, eq.hessian)
        assert p_st.min_eigenvalue == pytest.approx(dense[1], rel=1e-10)
        assert p_st.margin == pytest.approx(dense[0], rel=1e-10)
        assert p_st.min_eigenvalue == pytest.approx(f_st.min_eigenvalue, rel=1e-6)


# Known exact 3-D designs (scaled moments mu / C, fields [T]) at one link per segment,
# found offline by scipy's least squares on the 3-D torque equations at the desired shapes
# (joint rotations, fields and moment directions free, a small pull towards random bent
# shapes; the exact designs it lands on bend in one plane through the insertion axis, tilted
# out of x-y). Inputs only: the tests derive the desired path from their 3-D insertion and
# check that they are exact there.
_KNOWN = {
    3: (
        [[0.023673346075753613, 0.9955189556539246, -0.09155097825417736],
         [-0.17118579817912616, 0.7296745944831854, 0.6620199458230653],
         [-0.17717647500954203, 0.7064889639728898, 0.685187449160962]],
        [[7.3335032794804783e-05, -4.9003337668132765e-05, -2.8360562005820230e-04],
         [1.0333160752565530e-04, 2.2688211925137356e-04, -3.9961016593423202e-04],
         [1.4102411397842306e-04, 4.8510558325103910e-04, -5.4537687874113322e-04]],
    ),
    4: (
        [[0.20261035921712142, -0.8997590815856331, -0.3865005012184166],
         [0.3785504065814057, -0.5789953982363873, -0.7221245865487061],
         [0.45428558902166083, -0.20647898840597606, -0.8665973868839483],
         [0.18704472008497938, -0.9152610244702745, -0.3568074127228235]],
        [[9.4200152447852599e-05, 1.1520604420327732e-04, -1.7969666643219504e-04],
         [1.3707818113678282e-04, 1.9667502599526366e-04, -2.6149100134954182e-04],
         [1.7088269973780334e-04, 4.9353169975536776e-04, -3.2597666453688414e-04],
         [1.5404297883393070e-04, 1.0334876165927756e-03, -2.9385313149112149e-04]],
    ),
}


def _assert_resimulated(res, t, env, obstacles=()) -> None:
    """Every returned shape is what an independent insertion with the returned design reaches."""
    from solvers.forward import insert

    again = insert(t, env, res.magnetization, res.fields, obstacles).shapes
    assert len(again) == len(res.shapes)
    for a, b in zip(again, res.shapes, strict=True):
        assert np.max(np.abs(a.points - b.points)) <= 1e-8
        assert a.stable == b.stable and a.snap_through == b.snap_through


@pytest.mark.parametrize("n", [3, 4])
def test_3d_design_recovers_a_known_exact_design(n: int) -> None:
    """The desired path is the final shape a known design reaches in the 3-D insertion (its
    chain re-walked by the 3-D chord walk with minimal-twist frames); the known design
    follows it exactly, so the design must reach it within 0.1 mm, admissibly."""
    from solvers import DesignOptions, DesignProblem, design
    from solvers.forward import insert
    from solvers.metrics import compute_metrics
    from solvers.path import desired_from_points

    t = Tentacle(n_segments=n)
    env = SpatialEnvironment()
    mu_s, B = (np.array(v) for v in _KNOWN[n])
    mu = mu_s * t.moment_magnitude
    known = insert(t, env, mu, B).shapes
    P = known[-1].points
    # a bent path, millimetres off the insertion axis, and not in the x-y plane: these exact
    # designs bend in a plane through the axis tilted about it (with gravity along e_ins a
    # rotated planar design; the 3-D engine is not told the plane)
    assert np.max(np.linalg.norm(P[:, [0, 2]], axis=1)) > 1e-3
    assert np.max(np.abs(P[:, 2])) > 1e-4 and np.max(np.abs(P[:, 0])) > 1e-4
    desired, t = desired_from_points(P, t, env, n_segments=n)
    assert desired.joint_angles.shape == (n, 3)
    assert compute_metrics(known, desired, t, 0.0).shape_rms < 1e-6  # it is a known answer
    assert all(s.stable and not s.snap_through for s in known)
    res = design(DesignProblem(tentacle=t, environment=env, desired=desired),
                 DesignOptions(time_limit_s=120))
    assert res.magnetization.shape == (n, 3) and res.fields.shape == (n, 3)
    np.testing.assert_allclose(np.linalg.norm(res.magnetization, axis=1), t.moment_magnitude,
                               rtol=1e-9)
    assert res.metrics.shape_rms <= 1e-4
    assert res.metrics.shape_rms_x is None  # no x-only metric in 3-D
    assert res.assessment.admissible
    assert res.shapes[-1].frames is not None and res.shapes[-1].points.shape == (n + 1, 3)
    _assert_resimulated(res, t, env)


# An exact planar design of random desired joint angles [rad] (scaled moments, fields [T]),
# found offline by scipy's least squares on the planar torque equations (the tip moment
# along its axis, the planar gauge); one whose insertion is stable in 3-D too (the test
# checks both).
_PLANAR = (
    [0.040809503380786705, 0.029516287206507397, 0.008526662688161712, -0.07947379234180973],
    [[0.0, -1.0], [-0.9712863108557627, -0.2379136447205222],
     [-0.9999967329284022, -0.002556194930345117], [-0.9060147870169432, -0.42324603448425013]],
    [[0.0006934114010872229, -0.012757352181800699],
     [0.0002215826539045436, -0.0002160375701951762],
     [0.00020990406542330088, -0.000422854887061041],
     [-0.00017909743171804643, -0.0007617816707110824]],
)


# Another exact planar design (found the same way) that is NOT stable in 3-D: inserted in
# space it leaves the plane (the test checks that).
_PLANAR_TWISTING = (
    [0.18239879350829324, 0.1776512574660295, 0.15551169939217108, -0.1192768192917617],
    [[0.0, -1.0], [-0.9936981640398203, -0.1120890662994854],
     [-0.9965174673402523, -0.08338427481107755], [-0.42174147872392126, -0.9067161215748621]],
    [[0.0015007323407906711, -0.0038998680098190725],
     [0.0014397006809026567, -0.000706859740132225],
     [0.002248155096097853, -0.0012711805055460274],
     [0.0018296523707870744, -0.003070470709788678]],
)


def _embedded(data):
    """(tentacle, planar env, planar desired, 3-D env, 3-D desired in z = 0, mu3, B3)."""
    from solvers import Environment, desired_from_angles

    env = Environment()
    d2, t = desired_from_angles(np.array(data[0]), Tentacle(n_segments=4), env)
    mu, B = np.array(data[1]) * t.moment_magnitude, np.array(data[2])
    q = d2.joint_angles
    d3 = DesiredPath(joint_angles=np.stack([0 * q, 0 * q, q], axis=1),
                     points=np.hstack([d2.points, np.zeros((len(d2.points), 1))]))
    pad = np.zeros((4, 1))
    return (t, env, d2, SpatialEnvironment.from_planar(env), d3, mu, B,
            np.hstack([mu, pad]), np.hstack([B, pad]))


def test_planar_path_in_3d_gets_a_design_stable_out_of_the_plane() -> None:
    """A planar path whose exact planar design twists out of the plane in 3-D: the 3-D
    design of the same path (sent in 3-D) is admissible in 3-D and still on the path."""
    from solvers import DesignProblem, design
    from solvers.forward import insert
    from solvers.metrics import compute_metrics, paper_residual

    t, env, d2, env3, d3, mu, B, mu3, B3 = _embedded(_PLANAR_TWISTING)
    assert np.linalg.norm(paper_residual(t, env, d2, mu, B)) < 1e-9 * t.reference_stiffness
    assert all(s.stable and not s.snap_through for s in insert(t, env, mu, B).shapes)
    known3 = insert(t, env3, mu3, B3).shapes
    assert not all(s.stable and not s.snap_through for s in known3)  # it leaves the plane
    assert compute_metrics(known3, d3, t, 0.0).shape_rms > 1e-3
    res = design(DesignProblem(tentacle=t, environment=env3, desired=d3))
    assert res.assessment.admissible
    assert res.metrics.shape_rms <= 1e-4
    _assert_resimulated(res, t, env3)


def test_3d_engine_restricted_to_the_plane_reaches_a_planar_exact_design() -> None:
    """A 3-D problem whose path lies in z = 0 and whose exact planar design is stable in 3-D
    too (checked: many are not): the 3-D engine reaches that accuracy, as the planar engine
    does on the planar problem."""
    from solvers import DesignOptions, DesignProblem, design
    from solvers.forward import insert
    from solvers.metrics import compute_metrics, paper_residual

    t, env, d2, env3, d3, mu, B, mu3, B3 = _embedded(_PLANAR)
    assert np.linalg.norm(paper_residual(t, env, d2, mu, B)) < 1e-9 * t.reference_stiffness
    known = insert(t, env3, mu3, B3).shapes
    assert all(s.stable and not s.snap_through for s in known)  # stable out of the plane too
    assert compute_metrics(known, d3, t, 0.0).shape_rms < 1e-9
    planar = design(DesignProblem(tentacle=t, environment=env, desired=d2))
    spatial = design(DesignProblem(tentacle=t, environment=env3, desired=d3),
                     DesignOptions(time_limit_s=120))
    assert spatial.metrics.shape_rms <= max(planar.metrics.shape_rms, 1e-6)
    assert spatial.assessment.admissible
    _assert_resimulated(spatial, t, env3)


def test_reached_clearance_rows_match_finite_differences() -> None:
    """The 3-D clearance rows (nearest link-sphere pairs, 3-D normals, through the link-local
    sensitivities) against central differences of the inserted shapes' clearances."""
    from solvers.geometry import Sphere
    from solvers.path import obstacle_clearances
    from solvers.residuals import ReachedShapeResidual

    ctx0 = _ctx(3, 2, seed=12)
    x = _stable_design(ctx0, 13)
    res0 = ReachedShapeResidual(ctx0)
    P = res0.evaluate(x).states[-1]
    _, pts = P.chain.kinematics(P.equilibrium.R)
    c = 0.5 * (pts[-3] + pts[-2]) + np.array([0.0, 0.0, ctx0.tentacle.radius + 0.0023])
    sphere = Sphere(center=tuple(c), radius=0.002)
    ctx = Context(tentacle=ctx0.tentacle, environment=ctx0.environment, desired=ctx0.desired,
                  obstacles=(sphere,), max_field=ctx0.max_field, stability_rank=2,
                  min_clearance=1e-4)
    res = ReachedShapeResidual(ctx)
    ev = res.linearize(res.evaluate(x))
    h, dl = 1e-6, ctx.tentacle.segment_length
    shifted = []
    for i in range(ctx.p):
        e = np.zeros(ctx.p)
        e[i] = h
        shifted.append((res.evaluate(x + e), res.evaluate(x - e)))
    checked = 0
    for k, st in enumerate(ev.states):
        _, pts = st.chain.kinematics(st.equilibrium.R)
        clear = obstacle_clearances(pts, ctx.tentacle.radius, ctx.obstacles)[0]
        # the rows are the nearest pairs, nearest first: one per link here (one sphere)
        order = np.argsort(clear)[: ctx.clearance_rows]
        np.testing.assert_allclose(ev.g[k][: len(order)] * dl + ctx.min_clearance,
                                   clear[order] - CLEARANCE_BUFFER, atol=1e-12)
        fd = np.zeros((len(order), ctx.p))
        for i, pair in enumerate(shifted):
            vals = []
            for other in pair:
                s = other.states[k]
                _, q = s.chain.kinematics(s.equilibrium.R)
                vals.append(obstacle_clearances(q, ctx.tentacle.radius, ctx.obstacles)[0][order])
            fd[:, i] = (vals[0] - vals[1]) / (2 * h) / dl
        np.testing.assert_allclose(ev.G[k][: len(order)], fd, atol=1e-5 * np.abs(fd).max())
        checked += len(order)
    assert checked >= 6


def test_subproblem_key_of_the_plane_names_the_same_cache_entry() -> None:
    """dim is not in a planar key's text, so the disk cache keeps its planar entries' names;
    a 3-D key names its own entry."""
    import hashlib

    from solvers import subproblem as sub

    ranks = sub.ranks_for(3, 1, 2)
    planar = sub.SubproblemKey(3, ranks, sub.Backend.CLARABEL, False, 0)
    assert planar.dim == 2
    old_text = f"{sub._fingerprint()}|SubproblemKey(n_segments=3, ranks={ranks!r}, " \
        "backend=<Backend.CLARABEL: 'clarabel'>, has_field_change=False, clearance_rows=0)"
    path = sub._cache_path(planar)
    if path is not None:
        assert path.name.endswith(hashlib.sha256(old_text.encode()).hexdigest()[:24] + ".npz")
        spatial = sub.SubproblemKey(3, sub.ranks_for(3, 1, 2, 3), sub.Backend.CLARABEL, False,
                                    0, dim=3)
        assert sub._cache_path(spatial) != path
    assert sub.ranks_for(3, 1, 4, 3) == (3, 4, 4)  # three modes per link in 3-D


@pytest.mark.parametrize("backend", ["clarabel", "osqp"])
def test_3d_subproblem_keeps_the_balls_and_the_fixed_moments(backend: str) -> None:
    """One 3-D subproblem solve: the step keeps |mu_s + d| <= 1 (OSQP: the circumscribed
    polyhedron), |B_k + d| <= the field bound, fixed moments fixed, the trust region."""
    from solvers.residuals import TorqueResidual
    from solvers.scp import _tangential_blocks
    from solvers.subproblem import (
        Backend,
        SubproblemData,
        SubproblemKey,
        block_qr,
        get_subproblem,
        polyhedron_normals,
        tangential,
    )

    ctx = _ctx(3, 1, seed=14)
    rng = np.random.default_rng(15)
    x = _x(ctx, rng)
    x[3 * ctx.n :] *= 0.5  # |B_k| <= 0.61, |B_k+1 - B_k| <= 1.22: d = 0 is feasible
    res = TorqueResidual(ctx)
    ev = res.linearize(res.evaluate(x))
    n = ctx.n
    key = SubproblemKey(n, tuple(ctx.ranks()), Backend(backend), True, 0, dim=3)
    sub = get_subproblem(key)
    mu, B = x[: 3 * n].reshape(n, 3), x[3 * n :].reshape(n, 3)
    free = np.array([0.0, 1.0, 1.0])
    data = SubproblemData(
        model=block_qr(tangential(ev.J, mu, free), ev.r, ev.bounds, n, 3), mu=mu, B=B,
        free_mu=free, M0=ev.M0, A=_tangential_blocks(ev.A, mu, free), radius=0.3, margin=0.05,
        field_change=1.3, w_stability=10.0, w_circle=0.1, scale=float(ev.r @ ev.r))
    sol = sub.solve(data)
    assert sol.status in ("optimal", "optimal_inaccurate")
    d = sol.d
    slack = 1e-6 if backend == "clarabel" else 1e-4  # OSQP: a first-order method's tolerance
    assert np.max(np.abs(d)) <= 0.3 * (1 + slack)
    np.testing.assert_allclose(d[:3], 0.0, atol=slack)
    F, inscribed = polyhedron_normals(3)
    mu_new, B_new = mu + d[: 3 * n].reshape(n, 3), B + d[3 * n :].reshape(n, 3)
    tol = 1e-6
    if backend == "clarabel":
        assert np.all(np.linalg.norm(mu_new[1:], axis=1) <= 1 + tol)
        assert np.all(np.linalg.norm(B_new, axis=1) <= 1 + tol)
    else:
        assert np.all(mu_new[1:] @ F.T <= 1 + 1e-4)
        assert np.all(np.linalg.norm(B_new, axis=1) <= 1 + 1e-4)  # inside the ball
        assert sub.field_bound == pytest.approx(inscribed)
    assert np.all(np.linalg.norm(np.diff(B_new, axis=0), axis=1) <= 1.3 * (1 + 1e-4))
    assert sol.model_value <= sol.zero_value + 1e-9
