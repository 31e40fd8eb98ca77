"""The rest of the planar iteration (stop 23, helper plin2): the subproblem's QR without
``np.triu``'s per-call mask and its parameter map's gathered rows, each against the NumPy
expression it replaces, to the bit (the designs must not move)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

import solvers.subproblem as sub_module
from solvers import Environment, Tentacle, desired_from_angles
from solvers.errors import SubproblemSolveError
from solvers.path import Obstacle
from solvers.residuals import Context, TorqueResidual
from solvers.scp import SCPOptions, run_scp
from solvers.subproblem import Accuracy, Subproblem


def _bits(a: np.ndarray, b: np.ndarray) -> bool:
    """The same shape and the same doubles, signs of zeros included."""
    return a.shape == b.shape and np.array_equal(a, b) and np.array_equal(
        np.signbit(a), np.signbit(b))


@pytest.mark.parametrize("shape", [(5, 3), (3, 5), (4, 4), (1, 6), (7, 1), (3, 6, 9),
                                   (4, 2, 7), (2, 9, 3)])
def test_householder_triangle_is_numpys_r_factor(shape) -> None:
    rng = np.random.default_rng(11)
    a = rng.normal(size=shape)
    a[..., 0, :] = 0.0 if len(shape) == 3 else a[0]  # a zero row in the stacked cases
    h = sub_module._householder(a)
    mn = min(shape[-2:])
    assert _bits(sub_module._triangle(h[..., :mn, :]), np.linalg.qr(a, mode="r"))
    if shape == (5, 3):  # the reflectors sit below the diagonal: the mask is needed
        assert not np.array_equal(h[:mn], np.linalg.qr(a, mode="r"))


def _reference_block_qr(J, r, bounds, n, dim=2):
    """block_qr as written before (np.linalg.qr(mode="r") twice)."""
    p2 = dim * n
    sizes = np.diff(bounds).astype(np.int64)
    m_max = max(int(sizes.max()), dim)
    blocks = np.zeros((n, m_max, dim + 1 + p2))
    for k in range(n):
        a, b = int(bounds[k]), int(bounds[k + 1])
        blocks[k, : b - a, :dim] = J[a:b, p2 + dim * k : p2 + dim * k + dim]
        blocks[k, : b - a, dim : dim + p2] = J[a:b, :p2]
        blocks[k, : b - a, dim + p2] = r[a:b]
    R = np.linalg.qr(blocks, mode="r")
    iu = np.triu_indices(dim)
    RB = np.stack([R[:, a, b] for a, b in zip(*iu, strict=True)], axis=1)
    S = R[:, :dim, dim : dim + p2].reshape(p2, p2)
    tB = R[:, :dim, dim + p2].reshape(p2)
    tail = R[:, dim:, dim:]
    rest = np.vstack([tail.reshape(-1, p2 + 1), np.zeros((p2, p2 + 1))])
    R2 = np.linalg.qr(rest, mode="r")
    return tB, RB, S, R2[:p2, p2], R2[:p2, :p2]


@pytest.mark.parametrize("rows", [[1, 2, 3, 4], [2, 6, 12, 20], [1, 1, 9, 30], [3], [0, 4, 1]])
def test_block_qr_is_the_numpy_factorisation_to_the_bit(rows) -> None:
    n = len(rows)
    rng = np.random.default_rng(len(rows) + sum(rows))
    bounds = np.concatenate([[0], np.cumsum(rows)])
    J = rng.normal(size=(bounds[-1], 4 * n))
    for k in range(n):
        for j in range(n):
            if j != k:
                J[bounds[k] : bounds[k + 1], 2 * n + 2 * j : 2 * n + 2 * j + 2] = 0.0
    r = rng.normal(size=bounds[-1])
    model = sub_module.block_qr(J, r, bounds, n)
    ref = _reference_block_qr(J, r, bounds, n)
    for got, want in zip((model.tB, model.RB, model.S, model.tm, model.Rm), ref, strict=True):
        assert _bits(got, want)
    assert np.all(np.tril(model.Rm, -1) == 0.0)  # the model's R_mu is triangular


def _posed(
    obstacles: tuple = (), n: int = 3, angles_deg: np.ndarray | None = None,
    iterations: int = 4,
) -> list[tuple[Subproblem, object]]:
    """The subproblems a short real SCP run of ``iterations`` poses (a chain bent by
    ``angles_deg``, 2n desired link angles [deg], by default a fixed bend of n <= 3
    segments; a random start)."""
    t = Tentacle(n_segments=n, links_per_segment=2)
    env = Environment(gravity=(1.0, -9.81))
    if angles_deg is None:
        angles_deg = np.array([6.0, -4.0, 9.0, 3.0, -5.0, 2.0][: 2 * n])
    d, t = desired_from_angles(np.radians(angles_deg), t, env)
    ctx = Context(tentacle=t, environment=env, desired=d, obstacles=obstacles,
                  max_field=0.02, stability_rank=2)
    seen: list[tuple[Subproblem, object]] = []
    real = Subproblem.solve

    def spy(self, data, accuracy=Accuracy.FINE):
        seen.append((self, data))
        return real(self, data, accuracy)

    rng = np.random.default_rng(8)
    ang = rng.uniform(-np.pi, np.pi, n)
    x0 = np.concatenate([np.stack([np.cos(ang), np.sin(ang)], 1).ravel(),
                         rng.normal(size=2 * n) * 0.3])
    mp = pytest.MonkeyPatch()
    mp.setattr(Subproblem, "solve", spy)
    try:
        run_scp(TorqueResidual(ctx), x0, np.ones(n), SCPOptions(max_iterations=iterations),
                deadline=np.inf, max_field_change=0.3)
    finally:
        mp.undo()
    assert seen, "the SCP run posed no subproblem"
    return seen


@pytest.mark.parametrize("obstacles", [(), (Obstacle(center=(0.004, 0.02), radius=0.002),)])
def test_gathered_map_rows_are_the_sparse_products_to_the_bit(obstacles) -> None:
    rng = np.random.default_rng(2)
    for sub, data in _posed(obstacles):
        pmap = sub._map
        values = sub.values(data)
        pv = pmap.vector({sub._names[k]: v for k, v in values.items()})
        for v in (pv, rng.normal(size=pv.shape), np.zeros_like(pv)):
            got, want = pmap.apply(v), pmap.apply(v, compiled=False)
            for a, b in zip(got, want, strict=True):
                assert _bits(a, b)


@pytest.mark.parametrize("obstacles", [(), (Obstacle(center=(0.004, 0.02), radius=0.002),)])
def test_compiled_parameter_vector_is_the_values_dictionarys_to_the_bit(obstacles) -> None:
    posed = _posed(obstacles)
    for sub, data in posed:
        want = sub._map.vector({sub._names[k]: v for k, v in sub.values(data).items()})
        assert _bits(sub.parameters(data), want)
    # fixed moments (the gauge) and a design off its circles go the same way
    sub, data = posed[-1]
    free = np.ones(len(data.free_mu))
    free[0] = 0.0
    data = replace(data, free_mu=free, mu=data.mu * 0.7)
    want = sub._map.vector({sub._names[k]: v for k, v in sub.values(data).items()})
    assert _bits(sub.parameters(data), want)


def test_compiled_parameter_vector_keeps_the_lmi_column_guard() -> None:
    sub, data = _posed()[0]
    A = [a.copy() for a in data.A]
    A[0][:, -1] = 1.0  # step 1's stability made to depend on the last step's field
    with pytest.raises(SubproblemSolveError, match="outside its step's columns"):
        sub.parameters(replace(data, A=A))


def test_planar_model_residual_is_the_general_loops_to_the_bit() -> None:
    for _, data in _posed():
        m = data.model
        rng = np.random.default_rng(4)
        for d in (rng.normal(size=2 * m.tB.size), np.zeros(2 * m.tB.size)):
            yB, ym = m.residual(d)
            n, dim = len(m.RB), 2
            dmu, dB = d[: dim * n], d[dim * n :].reshape(n, dim)
            want = m.tB + m.S @ dmu
            iu = np.triu_indices(dim)
            for a in range(dim):
                terms = [m.RB[:, c] * dB[:, b] for c, (a_, b) in enumerate(zip(*iu, strict=True))
                         if a_ == a]
                total = terms[0]
                for t in terms[1:]:
                    total = total + t
                want[a::dim] += total
            assert _bits(yB, want) and _bits(ym, m.tm + m.Rm @ dmu)


def test_compiled_projection_is_the_numpy_one_to_the_bit() -> None:
    from solvers.scp import project

    rng = np.random.default_rng(6)
    for n in (1, 2, 4, 7):
        for _ in range(50):
            x = rng.normal(size=4 * n) * rng.choice([1e-12, 0.3, 1.0, 3.0], size=4 * n)
            x[rng.random(4 * n) < 0.1] = 0.0
            free = (rng.random(n) < 0.7).astype(float)
            for fm, bound in ((free, 1.0), (None, 1.0), (free, 0.98)):
                got = project(x, n, fm, bound)
                assert _bits(got, project(x, n, fm, bound, compiled=False))
                assert got is not x
    # the moments on their circles, the fields in their disks (an independent check)
    y = project(np.array([3.0, 4.0, 0.0, 0.0, 0.6, 0.8, 0.3, 0.4]), 2)
    np.testing.assert_allclose(y, [0.6, 0.8, 0.0, 0.0, 0.6, 0.8, 0.3, 0.4], rtol=0, atol=1e-15)
