"""The compiled planar equilibrium in a coil set's field (solvers/_sourced_kernels.py).

Against its reference, the NumPy iteration of chain.minimize on the sourced chain
(`planar_equilibrium(..., compiled=False)`): the same equilibria to round-off, the same
flags and iteration counts, on random chains, coil sets and currents, on a stable start, a
start that needs the line search, and the unstable start a snap leaves behind (a moment
against the field: the saddle escape). Independent truths: the kernel's energy, gradient
and Hessian against central differences of the chain energy assembled here with magpylib's
own `Circle` and `Dipole` objects, and its field against `Coils.at`.
"""

from __future__ import annotations

import magpylib as magpy
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from solvers import _fields
from solvers import _sourced_kernels as sk
from solvers.actuators import builtin
from solvers.chain import Chain, NewtonOptions, torque_scale
from solvers.errors import ProblemError
from solvers.fieldload import _NO_MAGNETS, _load_geometry, planar_equilibrium, planar_load
from solvers.model import Environment, StiffnessRule, Tentacle
from solvers.sources import Coils, DipoleCoil, LoopCoil

MIXED = Coils(
    [
        LoopCoil(center_m=(0.05, -0.03, 0.02), normal=(1, 0.2, 0.3), radius_m=0.04, turns=100),
        LoopCoil(center_m=(-0.04, -0.06, -0.03), normal=(0.1, 1, 0.3), radius_m=0.03, turns=80),
        DipoleCoil(
            dipoles=(
                ((0.07, -0.02, 0.01), (-0.3, 0.02, 0.01)),
                ((0.06, -0.05, -0.02), (-0.2, 0.05, 0.1)),
            )
        ),
        DipoleCoil(dipoles=(((-0.05, -0.01, 0.02), (0.1, -0.25, 0.05)),)),
    ]
)
EIGHT = builtin()["eight_coil"][1]
EIGHT_DIPOLES = builtin()["eight_coil_dipoles"][1]
COIL_SETS = {"mixed": MIXED, "eight_coil": EIGHT, "eight_coil_dipoles": EIGHT_DIPOLES}
TENTACLES = [
    Tentacle(n_segments=4),
    Tentacle(n_segments=3, links_per_segment=2),
    Tentacle(n_segments=2, links_per_segment=6, stiffness_rule=StiffnessRule.CONSISTENT),
]


def _moments(rng: np.random.Generator, t: Tentacle) -> np.ndarray:
    ang = rng.uniform(-np.pi, np.pi, t.n_segments)
    return t.moment_magnitude * np.stack([np.cos(ang), np.sin(ang)], axis=1)


def _currents(rng: np.random.Generator, coils: Coils, size: float) -> np.ndarray:
    return rng.normal(size=coils.n_coils) * size


def _assert_same(fast, slow, *, atol: float = 1e-10) -> None:
    assert fast.converged == slow.converged
    assert fast.positive_definite == slow.positive_definite
    assert fast.escaped_saddle == slow.escaped_saddle
    assert fast.iterations == slow.iterations
    np.testing.assert_allclose(fast.theta, slow.theta, rtol=0, atol=atol)
    assert abs(fast.energy - slow.energy) <= 1e-12 * max(abs(slow.energy), 1e-12)
    Hf, Hs = fast.hessian.full(), slow.hessian.full()
    np.testing.assert_allclose(Hf, Hs, rtol=0, atol=1e-9 * np.abs(Hs).max())
    # the diagonal without the field, as the NumPy path's Tridiagonal carries it
    np.testing.assert_allclose(fast.hessian.diag, slow.hessian.diag, rtol=0,
                               atol=1e-12 * np.abs(slow.hessian.diag).max())
    np.testing.assert_array_equal(fast.hessian.off, slow.hessian.off)


@pytest.mark.parametrize("name", sorted(COIL_SETS))
@pytest.mark.parametrize("ti", range(len(TENTACLES)))
@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("max_newton", [2, 60])
def test_compiled_equals_the_numpy_iteration(name: str, ti: int, seed: int, max_newton: int):
    """Random moments, currents and starts (converged, or cut short after two iterations):
    the same point, flags and iterations; converged points are equilibria of the chain."""
    coils, t = COIL_SETS[name], TENTACLES[ti]
    rng = np.random.default_rng(100 * seed + 10 * ti + len(name))
    env = Environment(gravity=(1.0, -9.81))
    step = int(rng.integers(1, t.n_segments + 1))
    chain = Chain.at_step(t, env, step)
    mu = _moments(rng, t)
    # currents giving fields of ~1-20 mT at the links (the coil sets differ in strength)
    probe = coils.at(np.ones(coils.n_coils), np.array([[0.0, -0.02, 0.0]])).field_t
    size = rng.uniform(1e-3, 2e-2) / max(float(np.linalg.norm(probe)), 1e-12)
    current = _currents(rng, coils, size)
    theta0 = rng.normal(size=chain.n_links) * 0.4
    opts = NewtonOptions(max_newton=max_newton)
    fast = planar_equilibrium(chain, theta0, mu, coils, current, opts)
    slow = planar_equilibrium(chain, theta0, mu, coils, current, opts, compiled=False)
    _assert_same(fast, slow)
    if fast.converged:
        _, g, _ = _evaluate(chain, fast.theta, mu, coils, current)
        tau = np.cumsum(g[::-1])[::-1]
        assert np.max(np.abs(tau)) < 1e-9 * chain.k_ref


def test_a_stable_start_converges_at_once_alike():
    """From an equilibrium (the reference's), both stop at the first iteration."""
    rng = np.random.default_rng(7)
    t = Tentacle(n_segments=4, links_per_segment=2)
    chain = Chain.at_step(t, Environment(), 4)
    mu, current = _moments(rng, t), _currents(rng, EIGHT, 2.0)
    eq = planar_equilibrium(chain, np.zeros(chain.n_links), mu, EIGHT, current,
                            NewtonOptions(), compiled=False)
    assert eq.converged and eq.positive_definite
    fast = planar_equilibrium(chain, eq.theta, mu, EIGHT, current, NewtonOptions())
    slow = planar_equilibrium(chain, eq.theta, mu, EIGHT, current, NewtonOptions(),
                              compiled=False)
    _assert_same(fast, slow, atol=0.0)
    assert fast.iterations == 1 and fast.converged and fast.positive_definite


def test_a_far_start_takes_the_line_search_alike(monkeypatch: pytest.MonkeyPatch):
    """From angles far from any equilibrium and with long steps allowed, the reference
    rejects line-search trials (more energy evaluations than iterations): the kernel
    follows it step for step."""
    from solvers import fieldload

    rng = np.random.default_rng(7)
    t = Tentacle(n_segments=3, links_per_segment=2)
    chain = Chain.at_step(t, Environment(), 3)
    ang = rng.uniform(-np.pi, np.pi, 3)
    mu = t.moment_magnitude * np.stack([np.cos(ang), np.sin(ang)], 1)
    current = rng.normal(size=EIGHT.n_coils) * rng.choice([2.0, 5.0, 10.0])
    theta0 = rng.uniform(-3, 3, chain.n_links)
    opts = NewtonOptions(max_step=3.0)
    calls = []
    original = Chain.evaluate

    def counted(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        calls.append(1)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(fieldload._SourcedChain, "evaluate", counted, raising=False)
    slow = planar_equilibrium(chain, theta0, mu, EIGHT, current, opts, compiled=False)
    # one evaluation at the start and one per accepted step: any more were rejected trials
    assert len(calls) > slow.iterations
    n_slow = len(calls)
    fast = planar_equilibrium(chain, theta0, mu, EIGHT, current, opts)
    assert len(calls) == n_slow  # the compiled path ran: it never evaluates in Python
    _assert_same(fast, slow)
    assert fast.converged


@pytest.mark.parametrize("gravity", [(0.0, 0.0), (9.81, 0.0)])
@pytest.mark.parametrize("L", [1, 3])
def test_a_moment_against_the_field_turns_round_alike(gravity, L: int):
    """A straight axial tentacle on the axis of a loop whose field points against its
    moments (what a snap leaves behind): theta = 0 has a negative curvature. Without
    gravity it is an equilibrium, a saddle both leave along the softest mode; with gravity
    across the axis both take the shifted Newton steps. Both end at the same stable
    equilibrium, turned away from the reversed field."""
    t = Tentacle(n_segments=1, links_per_segment=L)
    env = Environment(gravity=gravity)
    chain = Chain.at_step(t, env, 1)
    e = np.asarray(env.e_ins)
    coil = Coils([LoopCoil(center_m=(*(0.06 * e), 0.0), normal=(*e, 0.0), radius_m=0.03,
                           turns=200)])
    mu = t.moment_magnitude * e[None]  # axial: along e_ins on the straight chain
    current = np.array([-20.0])  # the field at the links points against the moment
    B = coil.at(current, np.array([[*(0.5 * t.segment_length * e), 0.0]])).field_t[0, :2]
    assert float(B @ e) < 0
    theta0 = np.zeros(chain.n_links)
    fast = planar_equilibrium(chain, theta0, mu, coil, current, NewtonOptions())
    slow = planar_equilibrium(chain, theta0, mu, coil, current, NewtonOptions(),
                              compiled=False)
    _assert_same(fast, slow)
    assert fast.converged and fast.positive_definite
    assert fast.escaped_saddle == (gravity == (0.0, 0.0))
    assert np.max(np.abs(fast.theta)) > 0.5


def test_a_centre_on_a_wire_raises_as_the_source_does():
    """The kernel cannot evaluate the field on a wire; the source then says where."""
    t = Tentacle(n_segments=1)
    chain = Chain.at_step(t, Environment(), 1)
    c = chain.centres(np.zeros(1))[0]
    coil = Coils([LoopCoil(center_m=(c[0], c[1] + 0.02, 0.0), normal=(0, 0, 1),
                           radius_m=0.02)])
    mu = np.array([[0.0, -t.moment_magnitude]])
    with pytest.raises(ProblemError, match="wire"):
        planar_equilibrium(chain, np.zeros(1), mu, coil, np.array([1.0]), NewtonOptions())


# ------------------------------------------------------------------ independent truths
def _evaluate(chain: Chain, theta, mu, coils: Coils, current):
    """The kernel's (U, g, H) at theta (the chain's gravity, the coils' field)."""
    alpha, beta = chain.loads(mu, np.zeros(2))
    pos, body, W = _load_geometry(chain, np.asarray(mu, dtype=np.float64))
    N = chain.n_links
    g, H = np.empty(N), np.empty((N, N))
    ok, U, _ = sk.evaluate(
        np.asarray(theta, dtype=np.float64), chain.stiffness, alpha, beta, chain._bend_diag,
        chain._bend_off, chain.h, np.asarray(chain.e_ins, dtype=np.float64), pos, body, W,
        sk.COILS, *coils.kernel_layout(), np.asarray(current, dtype=np.float64),
        *_NO_MAGNETS, True, g, H,
    )
    assert ok
    return U, g, H


def _magpylib_field(coils: Coils, current, points: np.ndarray) -> np.ndarray:
    """B (N, 3) [T] of the coil set by magpylib's Circle and Dipole objects, built here
    from the coils' description (not from the solver's internals)."""
    objs = []
    for coil, i in zip(coils.coils, current, strict=True):
        if isinstance(coil, LoopCoil):
            frame = _fields.frame_from_normal(np.asarray(coil.normal, dtype=np.float64))
            objs.append(magpy.current.Circle(
                current=float(i) * coil.turns, diameter=2 * coil.radius_m,
                position=coil.center_m, orientation=Rotation.from_matrix(frame)))
        else:
            for p, m in coil.dipoles:
                objs.append(magpy.misc.Dipole(moment=float(i) * np.asarray(m), position=p))
    return np.asarray(magpy.getB(objs, points, sumup=True), dtype=np.float64).reshape(-1, 3)


def _rot2(a: float) -> np.ndarray:
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def _truth_energy(chain: Chain, theta, mu, coils: Coils, current) -> float:
    """1/2 sum k q^2 - sum m_j . B(c_j) - sum m_j g . c_j, link by link, B from magpylib."""
    e = chain.e_ins
    d = np.array([_rot2(t) @ e for t in theta])
    p = np.vstack([np.zeros(2), np.cumsum(chain.h[:, None] * d, axis=0)])
    c = p[:-1] + 0.5 * chain.h[:, None] * d
    q = np.diff(theta, prepend=0.0)
    U = 0.5 * float(np.sum(chain.stiffness * q * q))
    U -= float(np.sum(chain.mass[:, None] * chain.g[None] * c))
    B = _magpylib_field(coils, current, np.column_stack([c, np.zeros(len(c))]))[:, :2]
    for j in range(chain.n_links):
        m = _rot2(theta[j]) @ (chain.fraction[j] * mu[chain.segment[j]])
        U -= float(m @ B[j])
    return U


@pytest.mark.parametrize("name", ["mixed", "eight_coil"])
@pytest.mark.parametrize("L", [1, 2])
def test_kernel_energy_gradient_hessian_match_magpylib_differences(name: str, L: int):
    coils = COIL_SETS[name]
    rng = np.random.default_rng(3 + L)
    t = Tentacle(n_segments=3, links_per_segment=L)
    chain = Chain(t, Environment(gravity=(0.5, -9.81)), 3 * t.segment_length)
    mu = _moments(rng, t)
    probe = coils.at(np.ones(coils.n_coils), np.array([[0.0, -0.02, 0.0]])).field_t
    current = _currents(rng, coils, 1e-2 / float(np.linalg.norm(probe)))
    theta = 0.3 * rng.normal(size=chain.n_links)
    U, g, H = _evaluate(chain, theta, mu, coils, current)
    assert pytest.approx(_truth_energy(chain, theta, mu, coils, current), rel=1e-11) == U
    N, h = chain.n_links, 1e-4
    E = np.eye(N)

    def energy(th):
        return _truth_energy(chain, th, mu, coils, current)

    g_fd = np.array([(energy(theta + h * a) - energy(theta - h * a)) / (2 * h) for a in E])
    np.testing.assert_allclose(g, g_fd, rtol=0, atol=1e-7 * np.abs(g_fd).max())
    H_fd = np.empty((N, N))
    for i in range(N):
        for j in range(i, N):
            a, b = h * E[i], h * E[j]
            H_fd[i, j] = H_fd[j, i] = (
                energy(theta + a + b) - energy(theta + a - b)
                - energy(theta - a + b) + energy(theta - a - b)
            ) / (4 * h * h)
    np.testing.assert_allclose(H, H_fd, rtol=0, atol=1e-5 * np.abs(H_fd).max())
    np.testing.assert_allclose(H, H.T, rtol=0, atol=1e-14 * np.abs(H).max())


@pytest.mark.parametrize("name", sorted(COIL_SETS))
def test_kernel_field_matches_the_sources_planar_field(name: str):
    """coils_field against Coils.at (the per-ampere pass times the currents): B whole,
    G's and H's in-plane entries, to round-off."""
    coils = COIL_SETS[name]
    rng = np.random.default_rng(9)
    pts = np.column_stack([rng.uniform(-0.03, 0.03, 7), rng.uniform(-0.06, 0.0, 7),
                           np.zeros(7)])
    current = _currents(rng, coils, 3.0)
    ok, B, G, H = sk.coils_field(pts, *coils.kernel_layout(), current, True)
    assert ok
    ref = coils.at(current, pts, curvature=True)
    tol = 1e-13 * np.abs(ref.field_t).max()
    np.testing.assert_allclose(B, ref.field_t, rtol=0, atol=tol)
    np.testing.assert_allclose(G[:, :2, :2], ref.gradient_t_per_m[:, :2, :2], rtol=0,
                               atol=1e-12 * np.abs(ref.gradient_t_per_m).max())
    np.testing.assert_allclose(H[:, :2, :2, :2], ref.curvature_t_per_m2[:, :2, :2, :2],
                               rtol=0, atol=1e-12 * np.abs(ref.curvature_t_per_m2).max())


# ------------------------------------------------------------------ permanent magnets
def test_compiled_equals_the_numpy_iteration_in_magnets_field():
    """Two arm-held cylinders (the built-in dual magnet, moved about its home poses): the
    same flags and the same equilibria to the solvers' own accuracy. Not the same iteration
    counts: the magnets' gradient and curvature are finite differences of their field
    (docs/sources.md: ~1e-8 and ~2e-6 relative), so near convergence the gradient is not
    exactly the energy's and the last steps' acceptance turns on round-off, in either
    path. Both stop within the joint-torque tolerance, which fixes theta only to ~1e-10."""
    from solvers.actuators import home_commands

    magnets, home = builtin()["dual_magnet"][1], home_commands()["dual_magnet"]
    rng = np.random.default_rng(21)
    for trial in range(8):
        t = TENTACLES[trial % len(TENTACLES)]
        chain = Chain.at_step(t, Environment(gravity=(1.0, -9.81)),
                              int(rng.integers(1, t.n_segments + 1)))
        mu = _moments(rng, t)
        cmd = home.copy()
        cmd[:, :3] += rng.normal(size=(len(cmd), 3)) * 0.01
        theta0 = rng.normal(size=chain.n_links) * 0.3
        fast = planar_equilibrium(chain, theta0, mu, magnets, cmd, NewtonOptions())
        slow = planar_equilibrium(chain, theta0, mu, magnets, cmd, NewtonOptions(),
                                  compiled=False)
        assert fast.converged == slow.converged
        assert fast.positive_definite == slow.positive_definite
        assert fast.escaped_saddle == slow.escaped_saddle
        np.testing.assert_allclose(fast.theta, slow.theta, rtol=0, atol=2e-9)
        Hs = slow.hessian.full()
        # at nearby points the Hessians differ by the curvature times the distance
        np.testing.assert_allclose(fast.hessian.full(), Hs, rtol=0, atol=1e-6 * np.abs(Hs).max())
        # the kernel's point is an equilibrium by the NumPy load's own torques, to the
        # solver's acceptance (1e3 times the tolerance, as minimize's last test)
        load = planar_load(chain, mu, magnets, cmd)
        tol = NewtonOptions().gradient_tol * torque_scale(
            chain, mu, np.array([load.field_scale(theta0), 0.0]))
        _, g, _ = chain.evaluate(fast.theta, *chain.loads(mu, np.zeros(2)), load)
        assert fast.converged and np.max(np.abs(np.cumsum(g[::-1]))) <= 1e3 * tol


def test_magnets_kernel_field_matches_the_source():
    from solvers.actuators import home_commands

    magnets, home = builtin()["dual_magnet"][1], home_commands()["dual_magnet"]
    rng = np.random.default_rng(4)
    pts = np.column_stack([rng.uniform(-0.03, 0.03, 5), rng.uniform(-0.06, 0.0, 5),
                           np.zeros(5)])
    ok, B, G, H = sk.magnets_field(pts, *magnets.cylinder_layout(home),
                                   _fields.GRADIENT_STEP_REL, _fields.CURVATURE_STEP_REL,
                                   _fields._STENCIL_OFFSETS, _fields._SYM3, True)
    assert ok
    ref = magnets.at(home, pts, curvature=True)
    np.testing.assert_array_equal(B, ref.field_t)
    np.testing.assert_array_equal(G, ref.gradient_t_per_m)
    np.testing.assert_array_equal(H, ref.curvature_t_per_m2)


def test_a_centre_inside_a_magnet_raises_as_the_source_does():
    from solvers.sources import Magnet, PermanentMagnets, magnet_poses

    t = Tentacle(n_segments=1)
    chain = Chain.at_step(t, Environment(), 1)
    c = chain.centres(np.zeros(1))[0]
    magnets = PermanentMagnets([Magnet(shape="cylinder", dimensions_m=(0.02, 0.02),
                                       remanence_t=1.3)])
    mu = np.array([[0.0, -t.moment_magnitude]])
    with pytest.raises(ProblemError, match="inside magnet"):
        planar_equilibrium(chain, np.zeros(1), mu, magnets,
                           magnet_poses([[c[0], c[1], 0.0]], [[1.0, 0, 0, 0]]), NewtonOptions())


@pytest.mark.parametrize("which", ["mixed", "dual_magnet"])
def test_compiled_load_gradient_equals_the_numpy_load(which: str):
    """The ramp predictor's load gradient (`_compiled_load_gradient`) is the NumPy load's."""
    from solvers.actuators import home_commands
    from solvers.fieldload import PlanarFieldLoad, _compiled_load_gradient

    if which == "dual_magnet":
        source, command = builtin()["dual_magnet"][1], home_commands()["dual_magnet"]
    else:
        source, command = MIXED, np.array([3.0, -2.0, 40.0, -25.0])
    rng = np.random.default_rng(5)
    t = Tentacle(n_segments=3, links_per_segment=2)
    chain = Chain.at_step(t, Environment(), 3)
    mu = _moments(rng, t)
    theta = 0.3 * rng.normal(size=chain.n_links)
    d, p = chain.kinematics(theta)
    ref = PlanarFieldLoad(chain, mu, source, command).evaluate(theta, d, p, hessian=False)[1]
    got = _compiled_load_gradient(chain, theta, mu, source, command)
    assert got is not None
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-13 * np.abs(ref).max())
    if which == "mixed":
        # linear in the currents (the ramp predictor's shortcut): at twice and at none
        twice = _compiled_load_gradient(chain, theta, mu, source, 2 * command)
        none = _compiled_load_gradient(chain, theta, mu, source, 0 * command)
        np.testing.assert_allclose(twice, 2 * ref, rtol=0, atol=1e-13 * np.abs(ref).max())
        np.testing.assert_array_equal(none, np.zeros_like(ref))
