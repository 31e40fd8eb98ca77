"""The compiled subproblem: cvxpy's own path as the reference, and the on-disk map cache."""

from __future__ import annotations

from dataclasses import replace

import cvxpy as cp
import numpy as np
import pytest
import scipy.sparse as sp

import solvers.subproblem as sub_module
from solvers import Environment, Tentacle, desired_from_angles
from solvers.path import Obstacle
from solvers.residuals import Context, TorqueResidual
from solvers.scp import SCPOptions, run_scp
from solvers.subproblem import (
    Accuracy,
    Backend,
    ParameterMap,
    Subproblem,
    SubproblemData,
    SubproblemKey,
    ranks_for,
)


def _captured_data(n: int = 3, obstacles: tuple = ()) -> tuple[SubproblemKey, SubproblemData]:
    """The data of the first subproblem a real SCP run poses (a mildly bent chain)."""
    t = Tentacle(n_segments=n, links_per_segment=1)
    env = Environment(gravity=(1.0, -9.81))
    d, t = desired_from_angles(np.radians([6.0, -4.0, 9.0, 3.0][:n]), t, env)
    ctx = Context(tentacle=t, environment=env, desired=d, obstacles=obstacles,
                  max_field=0.02, stability_rank=2)
    residual = TorqueResidual(ctx)
    seen: list[tuple[SubproblemKey, SubproblemData]] = []
    real = Subproblem.solve

    def spy(self, data, accuracy=Accuracy.FINE):
        seen.append((self.key, data))
        return real(self, data, accuracy)

    rng = np.random.default_rng(3)
    ang = rng.uniform(-np.pi, np.pi, n)
    x0 = np.concatenate([np.stack([np.cos(ang), np.sin(ang)], 1).ravel(),
                         rng.normal(size=2 * n) * 0.3])
    mp = pytest.MonkeyPatch()
    mp.setattr(Subproblem, "solve", spy)
    try:
        run_scp(residual, x0, np.ones(n), SCPOptions(max_iterations=1), deadline=np.inf,
                max_field_change=None)
    finally:
        mp.undo()
    assert seen, "the SCP run posed no subproblem"
    return seen[0]


def test_parameter_map_reproduces_cvxpys_problem_data() -> None:
    key, data = _captured_data()
    subp = Subproblem(key)
    values = subp.values(data)
    for name, value in values.items():
        subp._params[name].value = value
    ref, _, _ = subp.problem.get_problem_data(cp.CLARABEL, enforce_dpp=True)
    P, q, A, b = subp._map.matrices(subp._map.vector(
        {subp._names[k]: v for k, v in values.items()}))
    P_ref = sp.triu(sp.csc_matrix(ref["P"]))
    assert abs(P - P_ref).max() < 1e-12
    np.testing.assert_allclose(q, ref["c"], atol=1e-12)
    # cvxpy's cone program is A x + s = b with s in the cones, as Clarabel's
    assert abs(A - sp.csc_matrix(ref["A"])).max() < 1e-12
    np.testing.assert_allclose(b, ref["b"], atol=1e-12)


def test_our_clarabel_path_solves_what_cvxpy_would() -> None:
    key, data = _captured_data()
    subp = Subproblem(key)
    ours = subp.solve(data, Accuracy.FINE)
    reference = subp.solve_reference(data)
    assert ours.status == "optimal" and reference is not None
    # the minimiser need not be unique (step 1 has one link: one equation for two field
    # components), its value is
    ref_value = subp._unscaled_value(
        reference, np.asarray(subp.t.value), np.asarray(subp.sigma.value), data)
    assert ours.model_value == pytest.approx(ref_value, rel=1e-5, abs=1e-12)
    assert ours.model_value < ours.zero_value
    # a second solve on the same instance (data update, kept factorisation) agrees too
    again = subp.solve(data, Accuracy.FINE)
    np.testing.assert_allclose(again.d, ours.d, atol=1e-9)


def test_our_osqp_path_solves_what_cvxpy_would() -> None:
    """The QP form through OSQP's own API against the same cvxpy problem solved by cvxpy
    with Clarabel (an interior-point method, which does not share OSQP's inexactness)."""
    key, data = _captured_data()
    qp_key = SubproblemKey(key.n_segments, key.ranks, Backend.OSQP, key.has_field_change,
                           key.clearance_rows)
    subp = Subproblem(qp_key)
    ours = subp.solve(data, Accuracy.FINE)
    for name, value in subp.values(data).items():
        subp._params[name].value = value
    subp.problem.solve(solver=cp.CLARABEL)
    assert ours.status in ("optimal", "optimal_inaccurate")
    ref_value = subp._unscaled_value(np.asarray(subp.d.value), np.asarray(subp.t.value),
                                     np.asarray(subp.sigma.value), data)
    assert ours.model_value == pytest.approx(ref_value, rel=1e-3, abs=1e-9)
    assert ours.model_value < ours.zero_value
    # the polygon's field bound holds at the step (an inscribed polygon of the disk)
    B_new = data.B + ours.d[2 * key.n_segments :].reshape(-1, 2)
    assert np.all(np.linalg.norm(B_new, axis=1) <= 1.0 + 1e-6)
    # a solve depends on its own data only: the same again after another problem's solve
    other = SubproblemData(**{**{f: getattr(data, f) for f in data.__dataclass_fields__},
                              "radius": 0.5 * data.radius})
    subp.solve(other, Accuracy.FINE)
    again = subp.solve(data, Accuracy.FINE)
    np.testing.assert_array_equal(again.d, ours.d)



def _osqp_data_with_an_active_clearance_row() -> tuple[Subproblem, SubproblemData]:
    """The QP form of a real first subproblem whose step-3 clearance row is made to bind:
    a margin of -0.2 that only the third field's step can restore, against the residual's
    wish (unconstrained, that row's value is about 0.1 short of what it needs)."""
    key, data = _captured_data(obstacles=(Obstacle((0.03, -0.03), 0.002),))
    n = key.n_segments
    assert key.clearance_rows
    G = [np.zeros_like(Gk) for Gk in data.G]
    g = [np.ones_like(gk) for gk in data.g]
    G[2][0, 2 * n + 4], G[2][0, 2 * n + 5], g[2][0] = 1.0, 0.5, -0.2
    data = replace(data, G=G, g=g, w_clearance=100.0 * data.scale)
    qp_key = SubproblemKey(n, key.ranks, Backend.OSQP, key.has_field_change, key.clearance_rows)
    return Subproblem(qp_key), data


def test_osqp_stopped_at_its_cap_hands_the_same_qp_to_clarabel(monkeypatch) -> None:
    """OSQP capped at 5 iterations cannot solve this QP; the fallback solves the same QP
    (same compiled data) with Clarabel, and its optimum is the one cvxpy's own
    canonicalisation of the QP reaches with Clarabel, the binding row held."""
    subp, data = _osqp_data_with_an_active_clearance_row()
    monkeypatch.setattr(sub_module, "_OSQP_MAX_ITER", 5)
    # without the fallback the capped solve gives no step at all
    with monkeypatch.context() as m:
        m.setattr(Subproblem, "_solve_qp_clarabel", lambda self, *a: None)
        alone = subp.solve(data, Accuracy.FINE)
    assert alone.status == "max_iterations" and not alone.fallback
    ours = subp.solve(data, Accuracy.FINE)
    assert ours.fallback and ours.status == "optimal"
    for name, value in subp.values(data).items():
        subp._params[name].value = value
    subp.problem.solve(solver=cp.CLARABEL)
    assert subp.problem.status == "optimal"
    # the objective is divided by the merit (data.scale) in the compiled problem
    assert ours.model_value == pytest.approx(subp.problem.value * data.scale, rel=1e-6)
    row = data.G[2][0]
    assert float(row @ np.asarray(subp.d.value)) + data.g[2][0] == pytest.approx(0.0, abs=1e-8)
    assert float(row @ ours.d) + data.g[2][0] == pytest.approx(0.0, abs=1e-8)  # it binds
    assert np.max(np.abs(ours.d)) <= data.radius * (1 + 1e-8)
    # a solve that OSQP finishes is OSQP's own (no fallback)
    monkeypatch.setattr(sub_module, "_OSQP_MAX_ITER", 4_000)
    key, plain = _captured_data()
    qp = Subproblem(SubproblemKey(key.n_segments, key.ranks, Backend.OSQP,
                                  key.has_field_change, key.clearance_rows))
    sol = qp.solve(plain, Accuracy.ROUGH)
    assert sol.status == "optimal" and not sol.fallback


def test_the_scp_history_says_which_subproblems_clarabel_solved(monkeypatch) -> None:
    """With OSQP capped at 5 iterations every subproblem falls back, and each iteration's
    record says so; without the fallback the same run takes no step."""
    n = 3
    t = Tentacle(n_segments=n, links_per_segment=1)
    env = Environment(gravity=(1.0, -9.81))
    d, t = desired_from_angles(np.radians([6.0, -4.0, 9.0]), t, env)
    ctx = Context(tentacle=t, environment=env, desired=d, obstacles=(), max_field=0.02,
                  stability_rank=2)
    rng = np.random.default_rng(3)
    ang = rng.uniform(-np.pi, np.pi, n)
    x0 = np.concatenate([np.stack([np.cos(ang), np.sin(ang)], 1).ravel(),
                         rng.normal(size=2 * n) * 0.3])
    opts = SCPOptions(max_iterations=6, backend=Backend.OSQP, endgame_steps=0)
    monkeypatch.setattr(sub_module, "_OSQP_MAX_ITER", 5)

    def run():
        return run_scp(TorqueResidual(ctx), x0, np.ones(n), opts, deadline=np.inf,
                       max_field_change=None)

    with monkeypatch.context() as m:
        m.setattr(Subproblem, "_solve_qp_clarabel", lambda self, *a: None)
        alone = run()
    assert not any(r.accepted for r in alone.history)
    assert all(r.subproblem_status == "max_iterations" for r in alone.history)
    res = run()
    assert any(r.accepted for r in res.history)
    assert res.history and all(r.subproblem_status.endswith("(clarabel fallback)")
                               for r in res.history)
    assert res.history[-1].merit < res.history[0].merit

@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("TENTACLE_CACHE_DIR", str(tmp_path))
    sub_module.get_subproblem.cache_clear()
    yield tmp_path / "subproblems"
    sub_module.get_subproblem.cache_clear()


def test_a_stored_map_is_loaded_by_a_new_problem_and_solves_identically(
    cache, monkeypatch
) -> None:
    key, data = _captured_data()
    first = Subproblem(key)
    entries = list(cache.glob("*.npz"))
    assert len(entries) == 1
    d_first = first.solve(data).d

    def no_compile(problem):
        raise AssertionError("compiled although a stored map was there")

    monkeypatch.setattr(ParameterMap, "compile", staticmethod(no_compile))
    second = Subproblem(key)  # new cvxpy objects: other parameter ids, same names
    np.testing.assert_array_equal(second.solve(data).d, d_first)


def test_a_corrupt_entry_is_recompiled_and_overwritten(cache) -> None:
    key, data = _captured_data()
    Subproblem(key)
    (entry,) = cache.glob("*.npz")
    entry.write_bytes(b"not a map")
    d = Subproblem(key).solve(data).d
    assert np.all(np.isfinite(d))
    assert ParameterMap.load(entry).n_var > 0  # rewritten whole


def test_warm_up_builds_the_stored_sizes_and_drops_stale_entries(cache, monkeypatch) -> None:
    keys = [SubproblemKey(n, ranks_for(n, 1, 2), Backend.CLARABEL, False) for n in (2, 3)]
    for key in keys:
        sub_module.get_subproblem(key)
    assert len(list(cache.glob("*.npz"))) == 2
    sub_module.get_subproblem.cache_clear()
    assert sub_module.warm_up() == 2
    assert sub_module.get_subproblem.cache_info().currsize == 2
    # another version of the module: the entries can never be loaded again, so they go
    sub_module.get_subproblem.cache_clear()
    monkeypatch.setattr(sub_module, "_fingerprint", lambda: "another-version")
    assert sub_module.warm_up() == 0
    assert not list(cache.glob("*.npz"))


def test_the_cache_can_be_switched_off(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("TENTACLE_CACHE_DIR", "off")
    assert sub_module.cache_dir() is None
    key, data = _captured_data(n=2)
    assert np.all(np.isfinite(Subproblem(key).solve(data).d))
    assert sub_module.warm_up() == 0


def test_model_value_carries_the_regulariser_weight_the_solver_used() -> None:
    """At a tiny merit the step regulariser's weight is capped in the subproblem (its
    objective is divided by the merit). The value handed to the ratio test must use the same
    weight: d = 0 is feasible, so the solver's optimum can never be worse than it, and a
    negative predicted decrease would read as stationarity (a converged that is not)."""
    key, data = _captured_data()
    subp = Subproblem(key)
    f = 1e-6  # ||r|| ~ 1e-6: a merit of ~1e-12, well below the cap's knee
    m = data.model
    small = replace(
        data,
        model=replace(m, tB=m.tB * f, RB=m.RB * f, S=m.S * f, tm=m.tm * f, Rm=m.Rm * f),
        w_circle=data.w_circle * f * f,
        w_stability=data.w_stability * f * f,
        scale=data.scale * f * f,
    )
    sol = subp.solve(small, Accuracy.FINE)
    assert sol.status == "optimal"
    assert float(np.max(np.abs(sol.d))) > 1e-3  # a real step, which the regulariser prices
    predicted = sol.zero_value - sol.model_value
    assert predicted >= -1e-6 * sol.zero_value


@pytest.mark.parametrize("rows", [[1, 2, 3, 4], [2, 6, 12, 20], [1, 1, 9, 30],
                                  [1] + [2 * (k + 1) for k in range(1, 33)]])
def test_block_factorisation_is_the_least_squares_model_up_to_a_constant(rows) -> None:
    """||r + J d||^2 - ||r + J d'||^2 from the structured factors equals the same computed
    directly, for random data of the loop's structure (step k's rows free of the other
    steps' field columns), tall and short steps alike; the long case (33 steps, beyond
    TRIMMED_QR_MIN_SEGMENTS) also has step k free of the moments not yet inserted, which
    the trimmed factorisation skips."""
    n = len(rows)
    rng = np.random.default_rng(5)
    bounds = np.concatenate([[0], np.cumsum(rows)])
    J = rng.normal(size=(bounds[-1], 4 * n))
    for k in range(n):
        for j in range(n):
            if j != k:
                J[bounds[k] : bounds[k + 1], 2 * n + 2 * j : 2 * n + 2 * j + 2] = 0.0
            if j > k and n >= sub_module.TRIMMED_QR_MIN_SEGMENTS:
                J[bounds[k] : bounds[k + 1], 2 * j : 2 * j + 2] = 0.0
    r = rng.normal(size=bounds[-1])
    model = sub_module.block_qr(J, r, bounds, n)
    for _ in range(5):
        d1, d2 = rng.normal(size=4 * n), rng.normal(size=4 * n)
        direct = np.sum((r + J @ d1) ** 2) - np.sum((r + J @ d2) ** 2)
        assert model.value(d1) - model.value(d2) == pytest.approx(direct, rel=1e-10, abs=1e-10)
    # and d = 0 is the residual itself, less what no step can remove
    assert model.zero_value() <= float(r @ r) + 1e-10


def _long_data(n: int) -> tuple[SubproblemKey, SubproblemData]:
    """The first subproblem of a real SCP run on a long chain (n segments, 2 links each),
    from random moments: unstable steps, so the stability rows are active."""
    t = Tentacle(n_segments=n, links_per_segment=2)
    env = Environment(gravity=(1.0, -9.81))
    rng = np.random.default_rng(4)
    d, t = desired_from_angles(np.radians(rng.uniform(-6.0, 6.0, 2 * n)), t, env)
    ctx = Context(tentacle=t, environment=env, desired=d, obstacles=(), max_field=0.02,
                  stability_rank=2)
    seen: list[tuple[SubproblemKey, SubproblemData]] = []
    real = Subproblem.solve

    def spy(self, data, accuracy=Accuracy.FINE):
        seen.append((self.key, data))
        return real(self, data, accuracy)

    ang = rng.uniform(-np.pi, np.pi, n)
    x0 = np.concatenate([np.stack([np.cos(ang), np.sin(ang)], 1).ravel(),
                         rng.normal(size=2 * n) * 0.3])
    mp = pytest.MonkeyPatch()
    mp.setattr(Subproblem, "solve", spy)
    try:
        run_scp(TorqueResidual(ctx), x0, np.ones(n), SCPOptions(max_iterations=1),
                deadline=np.inf, max_field_change=0.3)
    finally:
        mp.undo()
    return seen[0]


def test_long_chains_cone_rows_solve_the_same_subproblem_as_the_2x2_blocks(
    tmp_path, monkeypatch
) -> None:
    """From SOC_ROWS_MIN_SEGMENTS segments every 2x2 stability block enters as its cone's
    rows (a form cvxpy compiles in a fraction of the memory): the same convex problem, so
    the same optimum as the 2x2 form, and at it every block S + (sigma - margin) I is
    positive semidefinite (checked on the matrix itself, from the data)."""
    monkeypatch.setenv("TENTACLE_CACHE_DIR", "off")
    key, data = _long_data(10)
    rows = Subproblem(key)
    assert rows.soc_rows
    monkeypatch.setattr(sub_module, "SOC_ROWS_MIN_SEGMENTS", 10**6)
    blocks = Subproblem(key)
    assert not blocks.soc_rows
    a = rows.solve(data, Accuracy.FINE)
    b = blocks.solve(data, Accuracy.FINE)
    assert a.status == b.status == "optimal"
    assert a.model_value == pytest.approx(b.model_value, rel=1e-6, abs=1e-12)
    assert a.model_value < a.zero_value
    # (the minimiser itself need not be unique: step 1's field is nearly free here)
    violation = sub_module.stability_violation(data.M0, data.margin)
    assert violation.max() > 0.0  # the stability rows matter in this subproblem
    for d in (a.d, b.d):
        for k, (M0, A) in enumerate(zip(data.M0, data.A, strict=True)):
            r = M0.shape[0]
            S = M0 + (A @ d).reshape(r, r)
            # sigma_k <= its bound: the block's least eigenvalue is at least margin - bound
            lam = float(np.linalg.eigvalsh(0.5 * (S + S.T))[0])
            assert lam >= data.margin - violation[k] - 1e-6 * (1.0 + abs(lam)), (k, lam)
