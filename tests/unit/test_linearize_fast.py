"""The fused planar linearisation terms (issue 16, stop 22): the same numbers, to the bit,
as the expressions they replace (load_jacobians with materialised rows, kinematics, loads),
and the load Jacobians against central differences of the load torque and curvature."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla

from solvers.chain import Chain
from solvers.model import Environment, Tentacle, cross2


def _chain(n: int, step: int, direction: tuple[float, float]) -> Chain:
    e = np.asarray(direction) / np.linalg.norm(direction)
    env = Environment(gravity=(0.3, -9.81), insertion_direction=(float(e[0]), float(e[1])))
    return Chain.at_step(Tentacle(n_segments=n), env, step)


def _old_load_jacobians(chain: Chain, theta, mu, B):
    """The expression load_jacobians used before stop 22 (broadcast rows, stacked perp)."""
    c, s = np.cos(theta), np.sin(theta)
    b = chain.body_moments(mu)
    dalpha_db = np.broadcast_to(B, (len(theta), 2))
    dbeta_db = np.broadcast_to(np.array([B[1], -B[0]]), (len(theta), 2))
    dG_db = dalpha_db * s[:, None] - dbeta_db * c[:, None]
    dh_db = dalpha_db * c[:, None] + dbeta_db * s[:, None]
    bperp = np.stack([-b[:, 1], b[:, 0]], -1)
    dG_dB = b * s[:, None] - bperp * c[:, None]
    dh_dB = b * c[:, None] + bperp * s[:, None]
    return dG_db, dG_dB, dh_db, dh_dB


def _old_kinematics(chain: Chain, theta):
    c, s = np.cos(theta), np.sin(theta)
    e = chain.e_ins
    d = np.empty((len(theta), 2))
    d[:, 0] = c * e[0] - s * e[1]
    d[:, 1] = s * e[0] + c * e[1]
    p = np.zeros((len(theta) + 1, 2))
    np.cumsum(chain.h[:, None] * d, axis=0, out=p[1:])
    return d, p


@pytest.mark.parametrize(("n", "step", "direction"),
                         [(4, 1, (0.0, -1.0)), (8, 5, (0.6, -0.8)), (16, 16, (1.0, 0.3))])
def test_linearization_terms_equal_the_separate_methods_to_the_bit(n, step, direction):
    rng = np.random.default_rng(n + step)
    chain = _chain(n, step, direction)
    N = chain.n_links
    for _ in range(5):
        theta = rng.normal(scale=1.5, size=N)
        mu = rng.normal(size=(n, 2)) * chain.tentacle.moment_magnitude
        B = rng.normal(size=2) * 20e-3
        terms = chain.linearization_terms(theta, mu, B)
        old = _old_load_jacobians(chain, theta, mu, B)
        new = chain.load_jacobians(theta, mu, B)
        d, p = _old_kinematics(chain, theta)
        alpha, beta = chain.loads(mu, B)
        c_, s_ = np.cos(theta), np.sin(theta)
        h = alpha * c_ + beta * s_
        G = alpha * s_ - beta * c_
        want = (*old, d, p, h, G)
        assert len(terms) == len(want)
        for got, ref in zip(terms, want, strict=True):
            assert got.shape == ref.shape
            assert got.tobytes() == ref.tobytes()
        for got, ref in zip(new, old, strict=True):
            assert got.tobytes() == ref.tobytes()
        kd, kp = chain.kinematics(theta)
        assert kd.tobytes() == d.tobytes() and kp.tobytes() == p.tobytes()
        # the curvature is the load part of the Hessian's diagonal, as load_curvature says
        np.testing.assert_allclose(h, chain.load_curvature(theta, alpha, beta), rtol=0, atol=0)


def test_load_jacobians_match_central_differences():
    """dG/db, dG/dB, dh/db, dh/dB of G = alpha sin - beta cos, h = alpha cos + beta sin with
    alpha = b . B, beta = b x B: bilinear, so central differences are exact up to round-off."""
    rng = np.random.default_rng(3)
    chain = _chain(6, 6, (0.0, -1.0))
    N = chain.n_links
    theta = rng.normal(size=N)
    b = rng.normal(size=(N, 2))
    B = rng.normal(size=2)
    c, s = np.cos(theta), np.sin(theta)

    def G_h(b_, B_):
        alpha = np.sum(b_ * B_, axis=-1)
        beta = cross2(b_, np.broadcast_to(B_, b_.shape))
        return alpha * s - beta * c, alpha * c + beta * s

    dG_db, dG_dB, dh_db, dh_dB = Chain._load_jacobians(c, s, b, B)
    eps = 1e-6
    for a in range(2):
        e = np.zeros(2)
        e[a] = eps
        Gp, hp = G_h(b + e, B)
        Gm, hm = G_h(b - e, B)
        np.testing.assert_allclose(dG_db[:, a], (Gp - Gm) / (2 * eps), atol=1e-8)
        np.testing.assert_allclose(dh_db[:, a], (hp - hm) / (2 * eps), atol=1e-8)
        Gp, hp = G_h(b, B + e)
        Gm, hm = G_h(b, B - e)
        np.testing.assert_allclose(dG_dB[:, a], (Gp - Gm) / (2 * eps), atol=1e-8)
        np.testing.assert_allclose(dh_dB[:, a], (hp - hm) / (2 * eps), atol=1e-8)


def test_torque_linearize_reuses_its_evaluation_to_the_bit():
    """TorqueResidual.linearize at the x just evaluated takes the soft modes, curvatures and
    dr/dB of that evaluation: the same J, M0 and A as a linearisation computing them anew,
    and a linearisation at another x computes them anew (no stale reuse)."""
    from solvers import desired_from_angles
    from solvers.residuals import Context, TorqueResidual

    n = 5
    t = Tentacle(n_segments=n, links_per_segment=1)
    env = Environment(gravity=(1.0, -9.81))
    d, t = desired_from_angles(np.radians([6.0, -4.0, 9.0, 3.0, -7.0]), t, env)
    ctx = Context(tentacle=t, environment=env, desired=d, obstacles=(), max_field=0.02,
                  stability_rank=2)
    res = TorqueResidual(ctx)
    rng = np.random.default_rng(4)
    ang = rng.uniform(-np.pi, np.pi, n)
    x = np.concatenate([np.stack([np.cos(ang), np.sin(ang)], 1).ravel(),
                        rng.uniform(-0.5, 0.5, 2 * n)])
    y = x + rng.normal(scale=0.05, size=x.shape)

    def same(a, b):
        assert a.J.tobytes() == b.J.tobytes()
        for u, v in zip(a.M0 + a.A, b.M0 + b.A, strict=True):
            assert u.tobytes() == v.tobytes()

    ev = res.evaluate(x)
    assert res._modes is not None and res._modes[0] == x.tobytes()
    warm = res.linearize(ev)
    res._modes = None  # nothing to reuse: everything computed at x
    cold = res.linearize(ev)
    same(warm, cold)
    res.evaluate(y)  # the cache now holds y: a linearisation at x must not use it
    same(res.linearize(ev), cold)
    # and the linearisation is the derivative of the evaluation (central differences)
    e = np.zeros_like(x)
    e[3] = 1e-6
    fd = (res.evaluate(x + e).r - res.evaluate(x - e).r) / 2e-6
    np.testing.assert_allclose(cold.J[:, 3], fd, rtol=1e-6, atol=1e-9)


def _old_soft_modes(stiffness, h, rank):
    """The dense bucketed construction of soft_modes before stop 22, step by step."""
    from solvers.model import suffix_sum
    from solvers.residuals import _EIG_BUCKET, _PAD, _outer_max

    sizes = [len(k) for k in stiffness]
    padded = [min(max(sizes), _EIG_BUCKET * -(-N // _EIG_BUCKET)) for N in sizes]
    out = [None] * len(sizes)
    for P in sorted(set(padded)):
        members = [i for i, p in enumerate(padded) if p == P]
        batch = np.zeros((len(members), P, P))
        for b, i in enumerate(members):
            k, hk, N = stiffness[i], h[i], sizes[i]
            s = suffix_sum(hk)
            idx, later = _outer_max(N)
            Hq = s[later]
            Hq[idx, idx] += k
            r = 1.0 / np.sqrt(k)
            batch[b, :N, :N] = Hq * r[:, None] * r[None, :]
            pad = np.arange(N, P)
            batch[b, pad, pad] = _PAD
        w, U = np.linalg.eigh(batch)
        for b, i in enumerate(members):
            N = sizes[i]
            r = min(rank, N)
            out[i] = (w[b, :r].copy(), U[b, :N, :r] / np.sqrt(stiffness[i])[:, None])
    return out


@pytest.mark.parametrize("sizes", [list(range(1, 17)), [2, 4, 6, 8, 10, 12], [3], [16, 16, 5]])
def test_dense_soft_modes_equal_the_step_by_step_construction_to_the_bit(sizes):
    from solvers.residuals import soft_modes

    rng = np.random.default_rng(len(sizes))
    K = [rng.uniform(0.5, 2.0, N) * 1e-2 for N in sizes]
    H = [rng.normal(size=N) * 3e-3 for N in sizes]
    got, want = soft_modes(K, H, 2), _old_soft_modes(K, H, 2)
    for (gw, gV), (ww, wV), k, hk in zip(got, want, K, H, strict=True):
        assert gw.tobytes() == ww.tobytes() and gV.tobytes() == wV.tobytes()
        # and they are the softest generalised modes of (K + T^T diag(h) T, K): V^T K V = I
        N = len(k)
        # T[l, a] = 1 for l >= a: (T^T diag(h) T)_ab = sum_{l >= max(a, b)} h_l
        T = np.tril(np.ones((N, N)))
        Hq = np.diag(k) + T.T @ np.diag(hk) @ T
        np.testing.assert_allclose(gV.T @ np.diag(k) @ gV, np.eye(len(gw)), atol=1e-9)
        np.testing.assert_allclose(gV.T @ Hq @ gV, np.diag(gw), atol=1e-9)
        lowest = sla.eigh(Hq, np.diag(k), eigvals_only=True)[: len(gw)]
        np.testing.assert_allclose(gw, lowest, rtol=1e-9, atol=1e-12)
