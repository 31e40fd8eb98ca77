"""The relaxation's set-up shared within a design (stop 23, helper plin3): the certificate and
the relaxation's start pose one lifted map per problem. The map built from the stacked
tensors is the row-by-row one it replaces, to the bit; a design's torque residual (its
obstacles, ranks and clearance) gives the same map as the certificate's own context; and in a
design where both relax, both solves get that one map (and the start's relaxation is the same
to the bit as when it builds its own)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.sparse as sp
from test_starts import _problem, _s_curve  # tests/unit/

from solvers import certificate, starts
from solvers.design import design
from solvers.path import Obstacle
from solvers.residuals import Context, TorqueResidual


def _reference_affine_map(problem):
    """certificate._affine_map as written before: a loop over the rows."""
    torque = TorqueResidual(certificate._context(problem))
    ctx = torque.ctx
    n = ctx.n
    p = 1 + 4 * n
    m = len(torque.c)
    gain = ctx.C * ctx.max_field / ctx.k_ref
    rows, cols, vals = [], [], []
    r_idx = 1 + np.arange(2 * n)
    for i in range(m):
        k = int(torque.step[i])
        Mi = torque.M[i]
        nz_r, nz_b = np.nonzero(Mi)
        if not nz_r.size:
            continue
        v_idx = 1 + 2 * n + 2 * k + nz_b
        rows.append(np.full(nz_r.size, i))
        cols.append(r_idx[nz_r] + v_idx * p)
        vals.append(gain * Mi[nz_r, nz_b])
    A = sp.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(m, p * p))
    return torque.c / ctx.k_ref, A, p


def _same_map(a, b) -> bool:
    (ca, Aa, pa), (cb, Ab, pb) = a, b
    return (pa == pb and Aa.shape == Ab.shape and np.array_equal(ca, cb)
            and all(np.array_equal(getattr(Aa, f), getattr(Ab, f))
                    and getattr(Aa, f).dtype == getattr(Ab, f).dtype
                    for f in ("data", "indices", "indptr")))


@pytest.mark.parametrize("L", [1, 2])
def test_the_stacked_map_is_the_row_by_row_one_to_the_bit(L: int) -> None:
    problem = _problem(np.random.default_rng(4).uniform(-0.3, 0.3, 5), L=L)
    got = certificate._affine_map(problem)
    assert got[1].nnz > 0
    assert _same_map(got, _reference_affine_map(problem))


def test_a_designs_torque_residual_gives_the_certificates_map() -> None:
    problem = _problem(np.random.default_rng(5).uniform(-0.3, 0.3, 4), L=2)
    ctx = Context(tentacle=problem.tentacle, environment=problem.environment,
                  desired=problem.desired, obstacles=(Obstacle(center=(0.01, 0.02), radius=0.003),),
                  max_field=problem.max_field, stability_rank=4, min_clearance=1e-4)
    torque = TorqueResidual(ctx)
    shared = certificate._affine_map(problem, torque)
    assert certificate._affine_map(problem, torque) is shared  # built once per residual
    assert _same_map(shared, _reference_affine_map(problem))
    # and the start's relaxation on it is the one it solves on its own map, to the bit
    X_own, v_own = starts.solve_start_relaxation(problem)
    X, v = starts.solve_start_relaxation(problem, torque)
    assert v == v_own and np.array_equal(X, X_own)


def test_the_start_and_the_certificate_of_one_design_share_one_map(monkeypatch) -> None:
    """The S-curve (seed 0) is missed by its starts: the relaxation's start and then the
    certificate relax the same problem, on one map."""
    seen = []
    real = certificate.solve_lifted

    def spy(problem, **kw):
        seen.append(kw.get("affine"))
        return real(problem, **kw)

    monkeypatch.setattr(certificate, "solve_lifted", spy)
    problem, options = _s_curve(0)
    res = design(problem, dataclasses.replace(options, certificate=True))
    assert res.certificate is not None and len(seen) == 2
    assert seen[0] is not None and seen[1] is seen[0]
