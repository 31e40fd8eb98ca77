"""The reached-shape SCP over (mu, I) of a coil system (solvers/command_scp.py).

Its linearisation against finite differences of the exact insertion (the reached centres'
and the stability margin's sensitivity to the moments' angles and the currents); a run only
ever accepts points that lower the merit, each its commands' exact insertion, within the
current box, the power limit and the field limit at every link; a passed deadline leaves
the first start, assessed. The continuation in the limits and the starts scaled into them:
every limit kept where the design reaches, checked by hand with magpylib Circle objects; the
coil design never ranks below its starts' own insertions; a continuation the time left
would not hold is not started.
"""

from __future__ import annotations

import itertools
import time

import numpy as np
import pytest

from solvers import command_scp as cs
from solvers.actuators import builtin
from solvers.commands import CurrentTorqueModel, design_currents
from solvers.forward import insert
from solvers.metrics import compute_metrics
from solvers.model import Environment, Tentacle
from solvers.path import desired_from_angles

COILS = builtin()["eight_coil"][1]
MAX_FIELD = 0.01  # [T]


def two_segment_case():
    """(tentacle, desired, mu, currents) of a two-segment path and its torque-phase currents:
    the small case of these tests and of tests/unit/test_linearized_reuse.py."""
    t = Tentacle(n_segments=2)
    desired, t = desired_from_angles(np.radians([5.0, -8.0]), t, Environment())
    model = CurrentTorqueModel(t, Environment(), desired, COILS)
    mu = np.array([[0.0, -1.0], [1.0, 0.0]]) * t.moment_magnitude
    start = design_currents(model, mu, max_field_t=MAX_FIELD, stability_margin=0.3)
    return t, desired, mu, start


@pytest.fixture(scope="module")
def case():
    return two_segment_case()


def _problem(t, desired):
    return cs._Problem(
        t, Environment(), desired, COILS, max_field_t=MAX_FIELD, obstacles=(), min_clearance=0.0
    )


def test_the_reached_sensitivities_are_the_insertions_finite_differences(case):
    t, desired, mu, start = case
    prob = _problem(t, desired)
    free = np.ones(t.n_segments, dtype=bool)
    pt = cs.judge(prob, mu, start, 0.0, None)
    lin = cs._linearize(prob, pt, free)
    I_scale = prob.I_scale  # the SCP's unit of current (cs.current_scale)
    eps = 1e-5
    n_free = int(free.sum())
    for k, (e, J, *_rest) in enumerate(lin):
        assert J is not None
        fd = np.zeros_like(J)
        for i in range(J.shape[1]):
            cols = []
            for sgn in (1.0, -1.0):
                a = np.zeros(t.n_segments)
                cmds = start.copy()
                if i < n_free:
                    a[i] = sgn * eps
                else:
                    cmds[k, i - n_free] += sgn * eps * I_scale
                s = insert(t, Environment(), cs._rotate(mu, a), cmds, source=COILS).shapes[k]
                cols.append(s.centres.ravel() / prob.norm)
            fd[:, i] = (cols[0] - cols[1]) / (2 * eps)
        scale = np.abs(fd).max()
        assert scale > 0
        np.testing.assert_allclose(J, fd, rtol=0, atol=2e-4 * scale)
        # and the residual is the reached minus the desired link centres
        s = pt.insertion.shapes[k]
        np.testing.assert_allclose(e, (s.centres - prob.want[k]).ravel() / prob.norm)


def test_the_margin_gradient_is_the_insertions_finite_difference(case):
    t, desired, mu, start = case
    prob = _problem(t, desired)
    free = np.ones(t.n_segments, dtype=bool)
    pt = cs.judge(prob, mu, start, 0.0, None)
    k = t.n_segments - 1
    st = pt.insertion.states[k]
    item = cs._linearize(prob, pt, free)[k]
    dth = item[5]
    mg = cs._margin_gradient(prob, st.chain, st.equilibrium.theta, mu, start[k], dth, free)
    eps = 1e-5
    for i in range(len(mg)):
        vals = []
        for sgn in (1.0, -1.0):
            a = np.zeros(t.n_segments)
            cmds = start.copy()
            if i < t.n_segments:
                a[i] = sgn * eps
            else:
                cmds[k, i - t.n_segments] += sgn * eps * prob.I_scale
            ins = insert(t, Environment(), cs._rotate(mu, a), cmds, source=COILS)
            vals.append(ins.states[k].margin)
        fd = (vals[0] - vals[1]) / (2 * eps)
        assert mg[i] == pytest.approx(fd, rel=1e-3, abs=1e-4 * np.abs(mg).max())


def _assert_within_limits(shapes, commands):
    for s, current in zip(shapes, commands, strict=True):
        assert np.linalg.norm(s.field_at_links, axis=1).max() <= MAX_FIELD * (1 + 1e-6)
        for lim in COILS.limits(np.zeros(COILS.n_coils)):
            assert lim.violation(current) <= 1e-6, lim.name


def test_a_run_lowers_the_merit_and_returns_its_commands_insertion(case):
    t, desired, mu, start = case
    out = cs.reached_scp(
        t, Environment(), desired, COILS, mu, start, max_field_t=MAX_FIELD, max_iterations=5
    )
    assert out.iterations >= 1 and out.insertions >= 2
    assert all(b <= a for a, b in itertools.pairwise(out.history))
    assert out.history[-1] < out.history[0]
    best = out.best
    # points accepted on followed equilibria are verified before one is returned
    assert best.verified and best.insertion is not None
    again = insert(t, Environment(), best.mu, best.commands, source=COILS).shapes
    for claimed, redone in zip(best.insertion.shapes, again, strict=True):
        np.testing.assert_allclose(claimed.points, redone.points, rtol=0, atol=1e-9)
        assert redone.stable and not redone.snap_through
    assert compute_metrics(again, desired, t, 0.0).shape_rms == pytest.approx(best.rms)
    # |mu_s| = C is kept exactly: the moments turn, they never shrink
    np.testing.assert_allclose(
        np.linalg.norm(best.mu, axis=1), np.linalg.norm(mu, axis=1), rtol=1e-12
    )
    _assert_within_limits(again, best.commands)
    start_rms = compute_metrics(
        insert(t, Environment(), mu, start, source=COILS).shapes, desired, t, 0.0
    ).shape_rms
    assert best.rms < start_rms


def test_fixed_magnetisation_moves_the_currents_only(case):
    t, desired, mu, start = case
    out = cs.reached_scp(
        t, Environment(), desired, COILS, mu, start, max_field_t=MAX_FIELD,
        fixed_magnetization=True, max_iterations=2,
    )
    np.testing.assert_array_equal(out.best.mu, mu)


def test_a_passed_deadline_leaves_the_first_start_assessed(case):
    t, desired, _, _ = case
    from solvers.design import design
    from solvers.problem import DesignOptions, DesignProblem

    uni = design(
        DesignProblem(tentacle=t, environment=Environment(), desired=desired, max_field=MAX_FIELD),
        DesignOptions(starts=1, seed=0),
    )
    res = cs.design_coils_scp(
        t, Environment(), desired, COILS, max_field_t=MAX_FIELD,
        uniform_design=(uni.magnetization, uni.fields), deadline=time.perf_counter(),
    )
    assert res.timed_out and "reached-shape SCP not run" in res.cut
    assert res.selected == "the uniform design realised"
    again = insert(t, Environment(), res.magnetization, res.commands, source=COILS).shapes
    for claimed, redone in zip(res.shapes, again, strict=True):
        np.testing.assert_allclose(claimed.points, redone.points, rtol=0, atol=1e-9)
    full = cs.design_coils_scp(
        t, Environment(), desired, COILS, max_field_t=MAX_FIELD,
        uniform_design=(uni.magnetization, uni.fields), max_iterations=3,
    )
    assert not full.timed_out and full.cut == ""
    assert full.metrics.shape_rms <= min(c[1] for c in full.candidates if c[2]) + 1e-15
    _assert_within_limits(full.shapes, full.commands)


def _magpylib_field(currents: np.ndarray, points2: np.ndarray) -> np.ndarray:
    """B (N, 3) [T] of COILS carrying ``currents`` at planar points (z = 0), from magpylib
    Circle objects (turns x I each, the loop's axis turned onto the coil's normal):
    independent of solvers/_fields.py."""
    import magpylib as magpy
    from scipy.spatial.transform import Rotation

    pts = points2 if points2.shape[1] == 3 else np.column_stack([points2, np.zeros(len(points2))])
    B = np.zeros((len(pts), 3))
    for coil, current in zip(COILS.coils, currents, strict=True):
        axis = np.asarray(coil.normal) / np.linalg.norm(coil.normal)
        turn = Rotation.align_vectors([axis], [[0.0, 0.0, 1.0]])[0]
        loop = magpy.current.Circle(
            current=coil.turns * float(current), diameter=2.0 * coil.radius_m,
            position=coil.center_m, orientation=turn,
        )
        B += np.asarray(loop.getB(pts)).reshape(-1, 3)
    return B


def _assert_within_by_hand(shapes, commands, max_field):
    """Every step's current box, power and field limit at each link centre, by hand."""
    for s, current in zip(shapes, commands, strict=True):
        B = _magpylib_field(current, s.centres)
        assert np.linalg.norm(B, axis=1).max() <= max_field * (1 + 1e-9)
        assert np.abs(current).max() <= COILS.max_current_a * (1 + 1e-12)
        power = sum(c.resistance_ohm * i**2 for c, i in zip(COILS.coils, current, strict=True))
        assert power <= COILS.max_power_w * (1 + 1e-9)


def test_scaling_into_the_limits_keeps_them_and_each_steps_field_directions(case):
    t, desired, mu, start = case
    prob = _problem(t, desired)
    shapes = insert(t, Environment(), mu, start, source=COILS).shapes
    B0 = [np.linalg.norm(_magpylib_field(c, s.centres), axis=1).max() for s, c in
          zip(shapes, start, strict=True)]
    too_far = start * 3.0
    tight = 2.0 * max(B0)  # below step 2's field at three times its currents
    out = cs.scaled_into_limits(prob, shapes, too_far, COILS, tight)
    _assert_within_by_hand(shapes, out, tight)
    for k in range(len(out)):
        # a positive multiple of the step's currents: the field's direction at every point
        ratio = out[k] / too_far[k]
        assert np.all(ratio > 0) and np.ptp(ratio) < 1e-12
    # a step within every limit is left as it is
    same = cs.scaled_into_limits(prob, shapes, start, COILS, 10 * tight)
    np.testing.assert_array_equal(same, start)


def test_a_start_scaled_into_the_field_limit_keeps_it_where_it_reaches(case):
    t, desired, mu, start = case
    B0 = max(np.linalg.norm(s.field_at_links, axis=1).max() for s in
             insert(t, Environment(), mu, start, source=COILS).shapes)
    tight = 0.7 * B0  # the start is over this limit where it reaches
    prob = cs._Problem(
        t, Environment(), desired, COILS, max_field_t=tight, obstacles=(), min_clearance=0.0
    )
    over = cs.judge(prob, mu, start, 0.0, None)
    assert not over.assessment.within_field_limit
    scaled = cs.scaled_start(prob, over, COILS, tight, None)
    # the claim is its commands' insertion, and there (not on the start's shapes) every
    # link centre's field is within the limit, by magpylib
    again = insert(t, Environment(), mu, scaled.commands, source=COILS).shapes
    for claimed, redone in zip(scaled.insertion.shapes, again, strict=True):
        np.testing.assert_allclose(claimed.points, redone.points, rtol=0, atol=1e-9)
    _assert_within_by_hand(again, scaled.commands, tight)
    assert scaled.assessment.within_field_limit


def test_the_continuation_ends_exactly_within_the_requests_limits(case):
    t, desired, mu, start = case
    # a field limit below what the start's steps use, so the relaxed stage has room the
    # request does not give and the last stage must come back under it
    B0 = max(np.linalg.norm(s.field_at_links, axis=1).max() for s in
             insert(t, Environment(), mu, start, source=COILS).shapes)
    tight = 0.8 * B0
    prob = cs._Problem(
        t, Environment(), desired, COILS, max_field_t=tight, obstacles=(), min_clearance=0.0
    )
    first = cs.judge(prob, mu, cs.scaled_into_limits(
        prob, insert(t, Environment(), mu, start, source=COILS).shapes, start, COILS, tight
    ), 0.0, None)
    out = cs.limit_continuation(prob, first, (1.5, 1.0), max_iterations=4)
    assert out.status == "done" and out.stages == 2 and out.best is not None
    best = out.best
    again = insert(t, Environment(), best.mu, best.commands, source=COILS).shapes
    for claimed, redone in zip(best.insertion.shapes, again, strict=True):
        np.testing.assert_allclose(claimed.points, redone.points, rtol=0, atol=1e-9)
    _assert_within_by_hand(again, best.commands, tight)
    np.testing.assert_allclose(
        np.linalg.norm(best.mu, axis=1), np.linalg.norm(mu, axis=1), rtol=1e-12
    )
    with pytest.raises(ValueError, match="ends at factor 1"):
        cs.limit_continuation(prob, first, (1.5,))


def test_the_coil_design_never_ranks_below_its_starts_exact_insertions(case, monkeypatch):
    t, desired, _, _ = case
    ran = []
    real = cs.limit_continuation

    def counted(*args, **kwargs):
        ran.append(real(*args, **kwargs))
        return ran[-1]

    monkeypatch.setattr(cs, "limit_continuation", counted)
    from solvers.commands import CurrentTorqueModel, fit_fields
    from solvers.design import design
    from solvers.problem import DesignOptions, DesignProblem

    uni = design(
        DesignProblem(tentacle=t, environment=Environment(), desired=desired, max_field=MAX_FIELD),
        DesignOptions(starts=1, seed=0),
    )
    res = cs.design_coils_scp(
        t, Environment(), desired, COILS, max_field_t=MAX_FIELD,
        uniform_design=(uni.magnetization, uni.fields), max_iterations=3, hops=0,
    )
    # without the uniform design's error given, the continuation always runs after the SCP
    # (and the hops after it: left out here, tested below)
    assert len(ran) == 1 and ran[0].best is not None
    assert res.metrics.shape_rms <= ran[0].best.rms or not ran[0].best.admissible
    # the starts, inserted here: the returned design is at least as good as the best
    model = CurrentTorqueModel(t, Environment(), desired, COILS, stability=False)
    mu = uni.magnetization
    starts = [fit_fields(model, uni.fields, max_field_t=MAX_FIELD)] + [
        cs.torque_phase_currents(model, mu, max_field_t=MAX_FIELD, smoothing=sm)
        for sm in cs.START_SMOOTHING
    ]
    rms = []
    for cmd in starts:
        shapes = insert(t, Environment(), mu, cmd, source=COILS).shapes
        rms.append(compute_metrics(shapes, desired, t, 0.0).shape_rms)
    again = insert(t, Environment(), res.magnetization, res.commands, source=COILS).shapes
    got = compute_metrics(again, desired, t, 0.0).shape_rms
    assert res.assessment.admissible
    assert got == pytest.approx(res.metrics.shape_rms, rel=1e-9)
    assert got <= min(rms) * (1 + 1e-12)
    _assert_within_by_hand(again, res.commands, MAX_FIELD)


@pytest.fixture(scope="module")
def case3d():
    from solvers.path import desired_from_points
    from solvers.spatial import SpatialEnvironment

    env = SpatialEnvironment()
    t = Tentacle(n_segments=2)
    pts = np.array([[0.0, 0.0, 0.0], [0.001, -0.014, 0.001], [0.003, -0.028, 0.003]])
    desired, t = desired_from_points(pts, t, env)
    mu = np.array([[0.0, -1.0, 0.0], [0.6, 0.0, 0.8]]) * t.moment_magnitude
    currents = np.array(
        [[2.0, -1.0, 0.5, 1.5, -2.0, 1.0, 0.0, 0.5], [1.0, 2.0, -1.5, 0.5, 1.0, -1.0, 2.0, 0.0]]
    )
    return t, env, desired, mu, currents


def test_the_3d_reached_sensitivities_are_the_insertions_finite_differences(case3d):
    t, env, desired, mu, currents = case3d
    prob = cs._Problem(
        t, env, desired, COILS, max_field_t=MAX_FIELD, obstacles=(), min_clearance=0.0
    )
    free = np.ones(t.n_segments, dtype=bool)
    pt = cs.judge(prob, mu, currents, 0.0, None)
    lin = cs._linearize(prob, pt, free)
    eps = 1e-5
    n_ang = 2 * t.n_segments
    for k, (_e, J, *_rest) in enumerate(lin):
        assert J is not None and J.shape == (3 * (k + 1) * t.links_per_segment, n_ang + 8)
        fd = np.zeros_like(J)
        for i in range(J.shape[1]):
            cols = []
            for sgn in (1.0, -1.0):
                a = np.zeros((t.n_segments, 2))
                cmds = currents.copy()
                if i < n_ang:
                    a.flat[i] = sgn * eps
                else:
                    cmds[k, i - n_ang] += sgn * eps * prob.I_scale
                s = insert(t, env, cs._rotate(mu, a), cmds, source=COILS).shapes[k]
                cols.append(s.centres.ravel() / prob.norm)
            fd[:, i] = (cols[0] - cols[1]) / (2 * eps)
        scale = np.abs(fd).max()
        assert scale > 0
        np.testing.assert_allclose(J, fd, rtol=0, atol=2e-4 * scale)


def test_a_3d_coil_design_reaches_its_claims_within_the_limits(case3d):
    t, env, desired, mu, currents = case3d
    out = cs.reached_scp(
        t, env, desired, COILS, mu, currents, max_field_t=MAX_FIELD, max_iterations=4
    )
    best = out.best
    assert best.rms < cs.judge(
        cs._Problem(t, env, desired, COILS, max_field_t=MAX_FIELD, obstacles=(),
                    min_clearance=0.0), mu, currents, 0.0, None,
    ).rms
    again = insert(t, env, best.mu, best.commands, source=COILS).shapes
    for claimed, redone in zip(best.insertion.shapes, again, strict=True):
        np.testing.assert_allclose(claimed.points, redone.points, rtol=0, atol=1e-9)
        assert claimed.field_at_links.shape == (len(claimed.points) - 1, 3)
    np.testing.assert_allclose(
        np.linalg.norm(best.mu, axis=1), np.linalg.norm(mu, axis=1), rtol=1e-12
    )
    _assert_within_limits(again, best.commands)


def test_a_3d_continuation_ends_within_the_requests_limits(case3d):
    t, env, desired, mu, currents = case3d
    B0 = max(np.linalg.norm(s.field_at_links, axis=1).max() for s in
             insert(t, env, mu, currents, source=COILS).shapes)
    tight = 0.8 * B0
    prob = cs._Problem(t, env, desired, COILS, max_field_t=tight, obstacles=(), min_clearance=0.0)
    first = cs.scaled_start(prob, cs.judge(prob, mu, currents, 0.0, None), COILS, tight, None)
    out = cs.limit_continuation(prob, first, (1.5, 1.0), max_iterations=3)
    assert out.status == "done" and out.best is not None
    again = insert(t, env, out.best.mu, out.best.commands, source=COILS).shapes
    for claimed, redone in zip(out.best.insertion.shapes, again, strict=True):
        np.testing.assert_allclose(claimed.points, redone.points, rtol=0, atol=1e-9)
    _assert_within_by_hand(again, out.best.commands, tight)
    np.testing.assert_allclose(
        np.linalg.norm(out.best.mu, axis=1), np.linalg.norm(mu, axis=1), rtol=1e-12
    )


def _with_every_row_kind(lin, n_ang, C, rng):
    """The linearisation with a margin row, a ramp row and clearance rows added to every
    step that has a model (random but feasible at z = 0), so every constraint kind of the
    subproblem is exercised."""
    out = []
    for k, (e, J, A, G, g, dth, (margin, mg), ramp) in enumerate(lin):
        if J is not None:
            width = J.shape[1]
            mg = 0.02 * rng.normal(size=width)
            margin = 0.04
            ramp = (0.03, 0.02 * rng.normal(size=width), 0.02 * rng.normal(size=C) if k else None)
            G = 0.5 * rng.normal(size=(3, width))
            g = np.array([0.01, -0.002, 0.03])  # one row violated at z = 0: its slack works
        out.append((e, J, A, G, g, dth, (margin, mg), ramp))
    return out


@pytest.mark.parametrize("dim", [2, 3])
def test_the_direct_subproblem_equals_its_cvxpy_form(case, case3d, dim):
    # the step posed to Clarabel by hand and the same problem written in cvxpy (its own
    # canonicalisation) must give the same step and predicted decrease, with every row kind
    rng = np.random.default_rng(5)
    if dim == 2:
        t, desired, mu, cmds = case
        env = Environment()
    else:
        t, env, desired, mu, cmds = case3d
    prob = cs._Problem(t, env, desired, COILS, max_field_t=MAX_FIELD, obstacles=(),
                       min_clearance=0.0)
    free = np.ones(t.n_segments, dtype=bool)
    cmds = cmds + 0.5 * rng.normal(size=cmds.shape)  # off the optimum: a real step
    pt = cs.judge(prob, mu, cmds, 0.0, None)
    lin = _with_every_row_kind(cs._linearize(prob, pt, free), (dim - 1) * t.n_segments,
                               COILS.n_coils, rng)
    uneven = np.array([0.01, 0.2, 0.003])[: t.n_segments + 1]
    for radii in (np.full(t.n_segments + 1, 0.05), uneven):
        direct = cs._subproblem(prob, pt, lin, free, radii, 0.7)
        ref = cs._subproblem_cvxpy(prob, pt, lin, free, radii, 0.7)
        assert direct is not None and ref is not None
        # the optimum's value is unique (the step is not: the model is flat along some
        # current combinations), so compare values and check the direct step by hand
        assert direct[2] == pytest.approx(ref[2], rel=1e-6)
        assert direct[2] > 0
        da, dI, _ = direct
        scale = prob.I_scale
        assert np.abs(da).max() <= radii[0] * (1 + 1e-7)
        assert (np.abs(dI).max(axis=1) / scale <= radii[1:] * (1 + 1e-7)).all()
        zero = model = 0.0
        for k, (e, J, A, G, g, _, (margin, mg), ramp) in enumerate(lin):
            z = np.concatenate([da.ravel(), dI[k] / scale])
            new = pt.commands[k] + dI[k]
            for lim in COILS.limits(np.zeros(COILS.n_coils)):
                assert lim.violation(new) <= 1e-7, lim.name
            assert np.linalg.norm(A @ new, axis=1).max() <= MAX_FIELD * (1 + 1e-7)
            assert margin + mg @ z >= min(cs.MARGIN_TARGET, margin) - 1e-8
            m_mid, g_own, g_prev = ramp
            prev = g_prev @ dI[k - 1] / scale if g_prev is not None else 0.0
            assert m_mid + g_own @ z + prev >= min(cs.MARGIN_TARGET, m_mid) - 1e-8
            zero += float(e @ e) + 0.7 * float(np.sum(np.maximum(0.0, -g)))
            r = e + J @ z
            model += float(r @ r) + 0.7 * float(np.sum(np.maximum(0.0, -(g + G @ z))))
        assert direct[2] == pytest.approx(zero - model, rel=1e-6)


def test_the_continuation_is_not_started_where_the_time_left_would_not_hold_it(
    case, monkeypatch
):
    t, desired, _, _ = case
    from solvers.design import design
    from solvers.problem import DesignOptions, DesignProblem

    uni = design(
        DesignProblem(tentacle=t, environment=Environment(), desired=desired, max_field=MAX_FIELD),
        DesignOptions(starts=1, seed=0),
    )
    ran = []
    real = cs.limit_continuation
    monkeypatch.setattr(cs, "limit_continuation", lambda *a, **k: ran.append(1) or real(*a, **k))
    kw = {"max_field_t": MAX_FIELD, "uniform_design": (uni.magnetization, uni.fields),
          "max_iterations": 3, "continuation_iterations": 2, "hops": 0}
    far = time.perf_counter() + 1e4
    # a stage predicted to take 1e6 times the SCP's time does not fit in 1e4 s
    monkeypatch.setattr(cs, "CONTINUATION_TIME_SHARE", 1e6)
    cut = cs.design_coils_scp(t, Environment(), desired, COILS, deadline=far, **kw)
    assert ran == [] and not cut.timed_out
    plain = cs.design_coils_scp(t, Environment(), desired, COILS, continuation=(), **kw)
    np.testing.assert_array_equal(cut.commands, plain.commands)
    monkeypatch.setattr(cs, "CONTINUATION_TIME_SHARE", 0.0)
    cs.design_coils_scp(t, Environment(), desired, COILS, deadline=far, **kw)
    assert ran == [1]


def test_the_judged_commands_keep_the_power_and_current_limits_exactly(case):
    """A point the SCP judges can be the one returned, and a planner checks its currents
    against the limits exactly, not to the subproblem's tolerance: currents 1e-7 over the
    power bound (where an interior-point solution of the power cone ends) or over the box
    come back inside both, by hand, each step a positive multiple of what was asked."""
    t, desired, mu, start = case
    prob = _problem(t, desired)
    R = np.array([c.resistance_ohm for c in COILS.coils])
    over = np.array(start, dtype=np.float64)
    # step 1 just over the power bound, step 2 over the current box on one coil
    # (equal magnitudes: 14.4 A each at the power bound, inside the 20 A box)
    over[0] = np.where(over[0] < 0, -1.0, 1.0)
    over[0] *= np.sqrt(COILS.max_power_w / float(R @ over[0] ** 2)) * (1 + 1e-7)
    assert np.abs(over[0]).max() < COILS.max_current_a
    over[1] = over[1] * 0.0 + 1.0
    over[1][3] = COILS.max_current_a * (1 + 1e-7)
    assert float(R @ over[0] ** 2) > COILS.max_power_w
    judged = cs.judge(prob, mu, over, 0.0, None)
    for current in judged.commands:
        assert float(R @ current**2) <= COILS.max_power_w
        assert np.abs(current).max() <= COILS.max_current_a
    ratio = judged.commands[0] / over[0]
    assert np.all(ratio > 0) and np.ptp(ratio) < 1e-12 and ratio[0] > 1 - 1e-6
    # what it inserted is what it returns
    again = insert(t, Environment(), mu, judged.commands, source=COILS)
    for a, b in zip(again.shapes, judged.insertion.shapes, strict=True):
        np.testing.assert_array_equal(a.centres, b.centres)


def _hop_case(case):
    t, desired, _, _ = case
    from solvers.design import design
    from solvers.problem import DesignOptions, DesignProblem

    uni = design(
        DesignProblem(tentacle=t, environment=Environment(), desired=desired, max_field=MAX_FIELD),
        DesignOptions(starts=1, seed=0),
    )
    return t, desired, {
        "max_field_t": MAX_FIELD, "uniform_design": (uni.magnetization, uni.fields),
        "max_iterations": 3, "continuation_iterations": 2, "continuation_final_iterations": 2,
    }


def test_the_hops_never_return_worse_than_any_design_they_reached(case, monkeypatch):
    """Every SCP run at the request's own limits (the first, each stage-1 continuation's
    last stage, each hop's) ends on a point judged by its exact insertion: re-simulated
    here, the design returned is admissible, keeps every limit by hand and reaches no
    further off than the best admissible of them."""
    t, desired, kw = _hop_case(case)
    ends = []
    real = cs.reached_scp

    def recorded(*args, **kwargs):
        out = real(*args, **kwargs)
        if args[3] is COILS and kwargs["max_field_t"] == MAX_FIELD:  # the request's limits
            ends.append(out.best)
        return out

    monkeypatch.setattr(cs, "reached_scp", recorded)
    hops = 2
    # without the uniform design's error given, the continuation and every hop run
    res = cs.design_coils_scp(t, Environment(), desired, COILS, hops=hops, **kw)
    # the first SCP, the continuation's last stage, and per hop its SCP and continuation's
    assert len(ends) == 2 + 2 * hops
    again = insert(t, Environment(), res.magnetization, res.commands, source=COILS).shapes
    got = compute_metrics(again, desired, t, 0.0).shape_rms
    assert res.assessment.admissible
    assert got == pytest.approx(res.metrics.shape_rms, rel=1e-9)
    for end in ends:
        shapes = insert(t, Environment(), end.mu, end.commands, source=COILS).shapes
        rms = compute_metrics(shapes, desired, t, 0.0).shape_rms
        assert rms == pytest.approx(end.rms, rel=1e-9)
        if end.admissible:
            assert got <= rms * (1 + 1e-12)
    _assert_within_by_hand(again, res.commands, MAX_FIELD)
    R = np.array([c.resistance_ohm for c in COILS.coils])
    for current in res.commands:
        assert float(R @ current**2) <= COILS.max_power_w
        assert np.abs(current).max() <= COILS.max_current_a
    np.testing.assert_allclose(
        np.linalg.norm(res.magnetization, axis=1), t.moment_magnitude, rtol=1e-12
    )


def test_a_hop_is_not_started_where_the_time_left_would_not_hold_it(case, monkeypatch):
    t, desired, kw = _hop_case(case)
    far = time.perf_counter() + 1e4
    hopped = []
    real = cs.torque_phase_currents

    def counted(*args, **kwargs):  # called once per start, and once per hop
        hopped.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(cs, "torque_phase_currents", counted)
    monkeypatch.setattr(cs, "HOP_TIME_SHARE", 1e9)  # a hop predicted to take 1e9 x its time
    cut = cs.design_coils_scp(t, Environment(), desired, COILS, deadline=far, **kw)
    assert len(hopped) == len(cs.START_SMOOTHING) and not cut.timed_out
    plain = cs.design_coils_scp(t, Environment(), desired, COILS, hops=0, **kw)
    np.testing.assert_array_equal(cut.commands, plain.commands)
    hopped.clear()
    monkeypatch.setattr(cs, "HOP_TIME_SHARE", 0.0)
    cs.design_coils_scp(t, Environment(), desired, COILS, deadline=far, hops=2, **kw)
    assert len(hopped) == len(cs.START_SMOOTHING) + 2


def test_no_hop_where_the_uniform_design_misses_by_less_than_the_targets_size(case, monkeypatch):
    """Issue 19's target applies where the uniform design misses by more than 0.5 mm: a
    uniform error below that (here 1e-12 m, which the coils have not halved, so the
    continuation runs) starts no hop, and the design is the one without hops."""
    t, desired, kw = _hop_case(case)
    calls = []
    real = cs.torque_phase_currents
    monkeypatch.setattr(
        cs, "torque_phase_currents", lambda *a, **k: calls.append(1) or real(*a, **k)
    )
    ran = []
    cont = cs.limit_continuation
    monkeypatch.setattr(cs, "limit_continuation", lambda *a, **k: ran.append(1) or cont(*a, **k))
    small = cs.design_coils_scp(t, Environment(), desired, COILS, uniform_rms=1e-12, hops=2, **kw)
    assert ran == [1] and len(calls) == len(cs.START_SMOOTHING)
    plain = cs.design_coils_scp(t, Environment(), desired, COILS, uniform_rms=1e-12, hops=0, **kw)
    np.testing.assert_array_equal(small.commands, plain.commands)
