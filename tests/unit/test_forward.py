"""The quasi-static insertion: equilibria, stability flags and snap-through."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from solvers import Environment, ProblemError, StepModel, StiffnessRule, Tentacle, simulate
from solvers.chain import Chain, minimize
from solvers.forward import insert, ramp_field
from solvers.model import axial_magnetization


def _random_design(seed: int, n: int = 4, field: float = 0.008):
    rng = np.random.default_rng(seed)
    t = Tentacle(n_segments=n)
    ang = rng.uniform(-math.pi, math.pi, n)
    mu = t.moment_magnitude * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    return t, mu, rng.normal(size=(n, 2)) * field


@pytest.mark.parametrize("seed", range(6))
def test_forward_shapes_are_equilibria_and_flags_agree_with_the_hessian(seed: int) -> None:
    t, mu, B = _random_design(seed)
    env = Environment()
    shapes = simulate(t, env, mu, B)
    assert [s.step for s in shapes] == [1, 2, 3, 4]
    for s in shapes:
        sm = StepModel(t, env, s.step)
        g = sm.gradient(s.joint_angles, mu, B[s.step - 1])
        assert np.max(np.abs(g)) < 1e-9 * t.reference_stiffness
        # an independent Hessian: central differences of the gradient
        q, eps = s.joint_angles, 1e-6
        H = np.array(
            [
                (
                    sm.gradient(q + eps * e, mu, B[s.step - 1])
                    - sm.gradient(q - eps * e, mu, B[s.step - 1])
                )
                / (2 * eps)
                for e in np.eye(len(q))
            ]
        )
        lam = np.linalg.eigvalsh(0.5 * (H + H.T))[0]
        assert s.min_hessian_eigenvalue == pytest.approx(
            lam, rel=1e-5, abs=1e-6 * t.reference_stiffness
        )
        assert s.stable == (lam > 0)
        # the margin is the least Rayleigh quotient against the joint springs
        K = np.diag(sm.stiffness)
        margin = np.linalg.eigvalsh(np.linalg.solve(np.sqrt(K), np.linalg.solve(np.sqrt(K), H).T))
        assert s.stability_margin == pytest.approx(margin[0], rel=1e-5, abs=1e-6)
        # a stable equilibrium is a local minimum: random small perturbations raise U
        if s.stable:
            U0 = sm.energy(q, mu, B[s.step - 1])
            rng = np.random.default_rng(seed)
            for _ in range(5):
                dq = rng.normal(size=len(q)) * 1e-4
                assert sm.energy(q + dq, mu, B[s.step - 1]) > U0


def test_axial_magnets_in_a_lateral_field_bend_most_at_the_tip() -> None:
    """Zero gravity, every magnet axial, one lateral field: the absolute angle grows to the tip."""
    t = Tentacle(n_segments=3)
    env = Environment(gravity=(0.0, 0.0))
    mu = axial_magnetization(t, env)
    B = np.tile([0.004, 0.0], (3, 1))
    shapes = simulate(t, env, mu, B)
    # in zero gravity, with axial magnets, the tip (segment 1) is always the most deflected
    for s in shapes:
        theta = np.cumsum(s.joint_angles)
        assert theta[-1] == pytest.approx(theta.max())
        assert s.points.shape == (s.step + 1, 2)


def test_snap_through_is_detected_at_the_analytic_fold() -> None:
    """One axial magnet, no gravity, a strong field rotated past the fold: it must snap.

    Equilibria satisfy q / rho = sin(alpha - q) with rho = C |B| / k; the branch followed
    from alpha = 3 ends at a fold where rho cos(alpha - q) = -1.
    """
    t = Tentacle(n_segments=1)
    env = Environment(gravity=(0.0, 0.0))
    chain = Chain.at_step(t, env, 1)
    mu = axial_magnetization(t, env)
    mag = 0.01
    rho = t.moment_magnitude * mag / t.reference_stiffness
    delta = math.acos(-1.0 / rho)
    alpha_fold = rho * math.sin(delta) + delta

    def B(alpha: float) -> np.ndarray:
        return mag * np.array([math.sin(alpha), -math.cos(alpha)])

    alphas = np.arange(3.0, 7.0, 0.05)
    eq = minimize(chain, np.zeros(1), mu, B(alphas[0]))
    snaps = []
    for a, b in itertools.pairwise(alphas):
        eq, snapped = ramp_field(chain, eq, mu, B(a), B(b))
        if snapped:
            snaps.append((a, b, float(eq.q[0])))
    assert len(snaps) == 1
    a, b, q_after = snaps[0]
    # the chord between two field directions is slightly shorter than |B|: allow one step
    assert a - 0.05 <= alpha_fold <= b + 0.05
    assert abs(q_after) < 1.0  # it jumped to the other branch, near straight


def test_smooth_field_changes_do_not_snap() -> None:
    t, mu, B = _random_design(11, field=0.002)
    shapes = simulate(t, Environment(), mu, B)
    assert not any(s.snap_through for s in shapes)
    assert all(s.stable for s in shapes)


def test_wrong_shapes_and_non_finite_inputs_are_problem_errors() -> None:
    t = Tentacle(n_segments=2)
    env = Environment()
    mu = axial_magnetization(t, env)
    with pytest.raises(ProblemError):
        simulate(t, env, mu, np.zeros((3, 2)))
    with pytest.raises(ProblemError):
        simulate(t, env, mu, np.array([[0.0, np.nan], [0.0, 0.0]]))


def test_buckling_during_push_out_is_a_snap_through_on_a_fine_chain() -> None:
    """A magnet held anti-parallel to a strong axial field buckles once the free length
    exceeds the critical one (the elastica's pi^2 / 4 load): pushed out under that field, a
    finely resolved chain reports the jump, and ends on the bent branch."""
    mat_len = 0.014
    t = Tentacle(n_segments=2, magnetic_length=mat_len, links_per_segment=8,
                 stiffness_rule=StiffnessRule.CONSISTENT)
    env = Environment(gravity=(0.0, 0.0))
    mu = -axial_magnetization(t, env)  # pointing back into the introducer
    # the load of a uniformly magnetised rod: m B / EI per length; critical at pi^2/(4 l^2)
    EI = t.magnetic.young_modulus * t.second_moment
    m_per_length = t.moment_magnitude / mat_len
    for B_mag, buckles in ((0.25 * EI * math.pi**2 / (4 * (0.028**2) * m_per_length), False),
                           (4.0 * EI * math.pi**2 / (4 * (0.014**2) * m_per_length), True)):
        B = np.tile([0.0, -B_mag], (2, 1))
        # a tiny lateral field breaks the symmetry so the buckled branch has a direction
        B[:, 0] = 1e-6 * B_mag
        ins = insert(t, env, mu, B)
        assert any(s.snap_through for s in ins.shapes) is buckles
        assert all(s.stable for s in ins.shapes)
        tip_x = abs(ins.shapes[-1].points[-1][0])
        assert bool(tip_x > 1e-3) == buckles


def _fd_hessian(sm: StepModel, q: np.ndarray, mu: np.ndarray, B: np.ndarray) -> np.ndarray:
    """d^2U/dq^2 by central differences of the step model's energy (no solver involved)."""
    eps = 1e-4
    N = len(q)
    H = np.empty((N, N))
    E = np.eye(N) * eps
    for a in range(N):
        for b in range(N):
            H[a, b] = (
                sm.energy(q + E[a] + E[b], mu, B) - sm.energy(q + E[a] - E[b], mu, B)
                - sm.energy(q - E[a] + E[b], mu, B) + sm.energy(q - E[a] - E[b], mu, B)
            ) / (4 * eps * eps)
    return 0.5 * (H + H.T)


@pytest.mark.parametrize("links", [1, 2])
def test_push_out_that_loses_stability_is_a_snap_through_at_every_resolution(links: int) -> None:
    """The tip's magnet along a strong axial field, the next segment's magnet against it, no
    gravity. By symmetry the straight tentacle is an equilibrium at every emerged length. It
    is stable with the tip alone out (step 1) and, for a field strong enough, unstable once
    the second segment is fully out (both from the energy's finite-difference Hessian, no
    solver): the straight branch that the push-out tracks loses its stability on the way
    (a bifurcation), so step 2 must report a snap-through, at one link per segment as at
    two, on the compiled path and its reference. Below that field the straight branch
    stays stable and nothing snaps."""
    t = Tentacle(n_segments=2, links_per_segment=links)
    env = Environment(gravity=(0.0, 0.0))
    C, k = t.moment_magnitude, t.reference_stiffness
    mu = np.array([[0.0, -C], [0.0, C]])  # e_ins = (0, -1): segment 1 along it, 2 against
    seen = set()
    for x in (1.2, 1.5, 1.8, 2.2, 3.0):
        B = np.tile([0.0, -x * k / C], (2, 1))
        sm1, sm2 = StepModel(t, env, 1), StepModel(t, env, 2)
        zero1, zero2 = np.zeros(sm1.n_links), np.zeros(sm2.n_links)
        assert np.max(np.abs(sm1.gradient(zero1, mu, B[0]))) == 0.0  # straight: equilibrium
        assert np.max(np.abs(sm2.gradient(zero2, mu, B[0]))) == 0.0
        lam_start = np.linalg.eigvalsh(_fd_hessian(sm1, zero1, mu, B[0]))[0]
        lam_end = np.linalg.eigvalsh(_fd_hessian(sm2, zero2, mu, B[0]))[0]
        assert lam_start > 0.1 * k
        assert abs(lam_end) > 0.005 * k  # clear of the critical field
        loses = bool(lam_end < 0.0)
        seen.add(loses)
        for compiled in (None, False):
            ins = insert(t, env, mu, B, compiled=compiled)
            assert not ins.shapes[0].snap_through
            assert ins.shapes[1].snap_through is loses
            assert ins.success and all(s.stable for s in ins.shapes)
            # where it snapped it left the straight branch; elsewhere it stayed on it
            tip_x = abs(ins.shapes[1].points[-1][0])
            assert (tip_x > 1e-3) if loses else (tip_x < 1e-9)
    assert seen == {False, True}


def _track_push_out(t: Tentacle, env: Environment, mu, B, theta0, increments: int):
    """An independent continuation of segment 2's push-out: the emerged length in equal
    increments, each equilibrium by scipy's BFGS on the chain's energy from the last one (the
    emerging piece straight), and the smallest eigenvalue of a finite-difference Hessian
    there. Returns [(largest change of the links already out, lambda_min / k_ref)]."""
    from scipy.optimize import minimize as sp_minimize

    dl = t.segment_length
    th = np.asarray(theta0, dtype=float)
    out = []
    for ell in np.linspace(dl, 2 * dl, increments + 1)[1:]:
        ch = Chain(t, env, float(ell))
        alpha, beta = ch.loads(mu, B)

        def f(x, ch=ch, alpha=alpha, beta=beta):
            return ch.energy_gradient(x, alpha, beta)

        new = ch.n_links - len(th)
        r = sp_minimize(f, np.concatenate([np.zeros(new), th]), jac=True, method="BFGS",
                        options={"gtol": 1e-13 * ch.k_ref, "maxiter": 5000})
        eps = 1e-7
        H = np.array([(f(r.x + eps * e)[1] - f(r.x - eps * e)[1]) / (2 * eps)
                      for e in np.eye(len(r.x))])
        lam = float(np.linalg.eigvalsh(0.5 * (H + H.T))[0]) / ch.k_ref
        out.append((float(np.max(np.abs(r.x[new:] - th))), lam))
        th = r.x
    return out


@pytest.mark.parametrize("links", [1, 2])
def test_push_out_through_a_fold_is_a_snap_through_at_every_resolution(links: int) -> None:
    """No symmetry this time: two oblique magnets in a fixed field (found by a random search),
    no gravity. While segment 2 emerges, an independent continuation sees the tracked
    minimum soften (its smallest Hessian eigenvalue falls towards zero) and then the chain
    jump by radians within one small increment: a fold. The insertion must report a
    snap-through at step 2 (the field does not change: it happens in the push-out), at one
    link per segment as at two; with half the field the same continuation is smooth and
    nothing snaps."""
    t = Tentacle(n_segments=2, links_per_segment=links)
    env = Environment(gravity=(0.0, 0.0))
    C, k = t.moment_magnitude, t.reference_stiffness
    ang = np.array([-0.43, 1.80])
    mu = C * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    for scale, folds in ((1.0, True), (0.5, False)):
        B = scale * np.array([-0.86, 0.26]) * k / C
        Bs = np.array([B, B])
        ref = insert(t, env, mu, Bs)
        assert ref.shapes[0].stable and not ref.shapes[0].snap_through
        track = _track_push_out(t, env, mu, B, ref.states[0].equilibrium.theta, 100)
        jumps = [j for j, _ in track]
        i = int(np.argmax(jumps))
        lam = [v for _, v in track]
        if folds:
            assert jumps[i] > 0.5  # radians, within 1 % of the segment's length
            assert min(lam[:i]) > 0.0 and lam[i - 1] < 0.25 * lam[0]  # a minimum that softens
        else:
            assert jumps[i] < 0.05 and min(lam) > 0.1
        for compiled in (None, False):
            ins = insert(t, env, mu, Bs, compiled=compiled)
            assert ins.shapes[1].snap_through is folds
            assert ins.success and all(s.stable for s in ins.shapes)
