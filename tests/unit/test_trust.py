"""What a design says is what it is (issue 17): the resolution a result carries, the rod check
on a refined design, statuses that belong to the returned x, time limits, unconverged shapes,
path validity and the bounds of a request's size."""

from __future__ import annotations

import dataclasses
import importlib
import json
import time
from collections.abc import Iterator
from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from api_schemas import DesignRequest, DesignResponse, EffectiveSolver
from service import Settings, convert, create_app
from solvers import (
    DesignOptions,
    DesignProblem,
    DesignStatus,
    DesiredPath,
    Environment,
    ProblemError,
    Tentacle,
    assess,
    compute_metrics,
    design,
    desired_from_points,
    load_scenario,
    simulate,
)
from solvers.design import bad_steps, faults
from solvers.model import axial_magnetization
from solvers.path import check_followable, segment_bends
from solvers.problem import design_warnings, estimate_memory
from solvers.scp import SCPOutcome, SCPStatus

DESIGN = importlib.import_module("solvers.design")  # the module (solvers.design is the function)
NO_CAPS = convert.SolverCaps(max_starts=64, max_iterations=10_000, max_time_limit_s=3600.0)
DATA = Path(__file__).resolve().parents[1] / "data"


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    settings = Settings(db_path=tmp_path_factory.mktemp("trust") / "designs.sqlite3", workers=1,
                        max_time_limit_s=60.0)
    with TestClient(create_app(settings)) as c:
        yield c


def test_validate_with_refine_on_rod_is_a_201_sampled_at_the_refined_resolution(
    client: TestClient,
) -> None:
    """The refined design's shapes are at 16 links per segment, not the request's one: the
    rod check must sample the rod there (it answered 500 by broadcasting (2,2) against
    (16,2))."""
    body = json.loads((DATA / "validate_refine.json").read_text())
    r = client.post("/v1/designs", json=body)
    assert r.status_code == 201, r.text
    design = DesignResponse.model_validate_json(r.content)
    rod = design.validation
    assert rod is not None
    for rod_step, shape in zip(rod.steps, design.shapes, strict=True):
        # point for point comparable with the design's own (refined) prediction
        assert len(rod_step.points_m) == len(shape.points_m) == 16 * rod_step.step + 1
    # the refined chain and the rod are the same physics at two resolutions: close
    assert rod.deviation_rms_m is not None and rod.deviation_rms_m < 1e-3


# ------------------------------------------------------------ unconverged shapes
def _straight_shapes() -> tuple[tuple, object]:
    """A 3-segment tentacle hanging straight along the insertion without field or gravity:
    every step is the unloaded straight chain, stable with margin 1 (an exact equilibrium)."""
    t = Tentacle(n_segments=3)
    env = Environment(gravity=(0.0, 0.0))
    shapes = simulate(t, env, axial_magnetization(t, env), np.zeros((3, 2)))
    desired = DesiredPath(joint_angles=np.zeros(3), points=shapes[-1].points)
    return shapes, compute_metrics(shapes, desired, t, 0.0)


def test_a_shape_the_equilibrium_solver_did_not_converge_on_is_not_admissible() -> None:
    shapes, metrics = _straight_shapes()
    assert all(s.converged and s.stable for s in shapes)
    ok = assess(shapes, np.zeros((3, 2)), metrics, max_field=0.02, has_obstacles=False)
    assert ok.admissible and bad_steps(shapes) == 0
    broken = (shapes[0], replace(shapes[1], converged=False), shapes[2])
    a = assess(broken, np.zeros((3, 2)), metrics, max_field=0.02, has_obstacles=False)
    assert not a.admissible
    assert "step(s) 2" in a.summary and "not solved to tolerance" in a.summary
    assert bad_steps(broken) == 1
    assert faults(broken[1]) == ("not_converged",)


# ------------------------------------------------------------ statuses that belong to x
def _open_problem(compare_baseline: bool = False) -> DesignProblem:
    """Scenario A's path without its obstacles: the torque phase lands near the path and the
    reached-shape phase polishes it (one keep-the-better run per candidate)."""
    sc = load_scenario("A")
    env = Environment()
    desired, t = desired_from_points(sc["path"]["points_m"], Tentacle(), env, n_segments=4)
    return DesignProblem(tentacle=t, environment=env, desired=desired,
                         max_field=sc["actuation"]["max_field_t"],
                         compare_baseline=compare_baseline)


def _patched_reached(monkeypatch: pytest.MonkeyPatch, status: SCPStatus, *,
                     worse: DesignProblem | None = None,
                     torque_status: SCPStatus | None = None, starts: tuple[int, ...] = ()):
    """run_scp as it is, except that the reached-shape runs, the rescue included (of the
    given starts; all when empty), end with ``status``, with ``worse`` at that problem's
    tip-driven design (on scenario A's path 29 mm off, against the torque phase's 4 mm);
    the torque runs' status is replaced by ``torque_status`` if given."""
    real = DESIGN.run_scp

    def run(residual, x0, free, opts, **kw):
        mine = str(kw.get("phase", "")).startswith("reached_shape") and not (
            starts and kw.get("start") not in starts)
        if mine and worse is not None:
            # not run at all: a run that accepted nothing and ended at the worse point
            x = residual.ctx.pack(*DESIGN.tip_driven_design(worse))
            # its evaluation is what the residual's own insertion says of x (an outcome
            # always carries one: the full-space phase verifies it)
            ev = residual.confirm(residual.evaluate(x))
            return SCPOutcome(x=x, evaluation=ev, merit=1.0, status=status,
                              reason="patched", iterations=1, radius=0.1)
        out = real(residual, x0, free, opts, **kw)
        if kw.get("phase") == "torque" and torque_status is not None:
            return dataclasses.replace(out, status=torque_status, reason="patched")
        return dataclasses.replace(out, status=status, reason="patched") if mine else out

    monkeypatch.setattr(DESIGN, "run_scp", run)


def test_a_dropped_reached_shape_run_does_not_give_the_result_its_status(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The reached-shape run ends worse and its x is dropped: the status and the message are
    those of the torque phase whose x is returned, not subproblem_failed."""
    p = _open_problem()
    plain = design(p, DesignOptions(starts=1, reached_shape_phase=False))
    _patched_reached(monkeypatch, SCPStatus.SUBPROBLEM_FAILED, worse=p)
    res = design(p, DesignOptions(starts=1))
    np.testing.assert_array_equal(res.fields, plain.fields)  # the torque phase's x
    assert res.status is plain.status is DesignStatus.CONVERGED
    # in words: the torque phase's fit, and nothing of the dropped reached-shape run
    assert "balanced equilibria" in res.message
    assert "actually reaches" not in res.message
    assert res.outcome.startswith("torque: converged")


def test_a_real_max_iterations_is_not_hidden_by_a_later_dropped_run(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    p = _open_problem()
    _patched_reached(monkeypatch, SCPStatus.CONVERGED, worse=p,
                     torque_status=SCPStatus.MAX_ITERATIONS)
    res = design(p, DesignOptions(starts=1))
    assert res.selected == "start 1 (axial magnetisation)"
    assert res.status is DesignStatus.MAX_ITERATIONS


def test_a_time_limit_inside_any_run_makes_the_design_time_limited(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The baseline's reached-shape run (start 0) is cut by the deadline: the design as a
    whole did not get the work it was meant to, whichever candidate wins."""
    p = _open_problem(compare_baseline=True)
    _patched_reached(monkeypatch, SCPStatus.TIME_LIMIT, starts=(0,))
    res = design(p, DesignOptions(starts=2))
    assert res.selected != "tip-driven"
    assert res.status is DesignStatus.TIME_LIMIT


def test_a_design_over_its_wall_time_is_time_limited(monkeypatch: pytest.MonkeyPatch) -> None:
    """Time spent after the last deadline check (here, a slow assessment of the candidates)
    still counts: solve_time_s > time_limit_s is never reported converged."""
    real = DESIGN.assess
    slept = []

    def slow(*a, **kw):
        if not slept:
            time.sleep(1.5)
            slept.append(1)
        return real(*a, **kw)

    p = _open_problem()
    fast = design(p, DesignOptions(starts=1))
    limit = fast.solve_time_s + 1.0
    monkeypatch.setattr(DESIGN, "assess", slow)
    res = design(p, DesignOptions(starts=1, time_limit_s=limit))
    assert res.solve_time_s > limit
    assert res.status is DesignStatus.TIME_LIMIT


# ------------------------------------------------------------ the S-curve (issue 17)
def _s_curve(seed: int) -> tuple[DesignProblem, DesignOptions]:
    body = json.loads((DATA / "s_curve.json").read_text())
    request = DesignRequest.model_validate(body)
    problem = convert.to_problem(request, max_segments=64)
    options, _, _ = convert.to_options(request.solver, NO_CAPS)
    return problem, dataclasses.replace(options, seed=seed)


def _check_candidates_explain_their_rank(res) -> None:
    """Each candidate's faults are its shapes' own flags, and the list is in selection
    order: faulty steps first, then error."""
    keys = [(c.bad_steps, c.score) for c in res.candidates]
    assert keys == sorted(keys)
    for c in res.candidates:
        flagged = {s.step for s in c.shapes
                   if s.snap_through or not s.stable or s.contacts or not s.converged}
        assert {f.step for f in c.faults} == flagged and c.bad_steps == len(flagged)
        for f in c.faults:
            s = c.shapes[f.step - 1]
            assert ("snap_through" in f.causes) == s.snap_through
            assert ("contact" in f.causes) == bool(s.contacts)
            assert f"step {f.step}" in f.detail


@pytest.mark.parametrize("seed", [0, 5])
def test_the_s_curve_design_is_near_the_path_whatever_the_seed(seed: int) -> None:
    """Seed 5 returned the tip-driven design 19.3 mm off the path, called admissible, while
    start 0 passes designs within 1.6 mm that are admissible: the engine must find one."""
    problem, options = _s_curve(seed)
    res = design(problem, options)
    assert res.assessment is not None and res.assessment.admissible
    assert res.metrics.shape_rms < 1.6e-3
    assert res.selected != "tip-driven"
    _check_candidates_explain_their_rank(res)


def test_a_design_further_off_than_the_tentacle_radius_is_not_called_usable() -> None:
    """Without the reached-shape phase, the S-curve's only admissible candidate is the
    tip-driven one, 19 mm off: the report must say that no admissible design was found near
    the path and name the nearest miss and its failing step."""
    problem, options = _s_curve(5)
    res = design(problem, dataclasses.replace(options, reached_shape_phase=False))
    assert res.metrics.shape_rms > problem.tentacle.radius
    summary = res.assessment.summary
    assert summary.startswith("No admissible design was found near the path")
    # the nearest miss: of the candidates closer to the path, the one with fewest faulty steps
    closer = [c for c in res.candidates if c.score < res.metrics.shape_rms]
    near = min(closer, key=lambda c: (c.bad_steps, c.score))
    assert near.bad_steps > 0
    assert near.label in summary and f"step {near.faults[0].step}" in summary
    assert "no admissible design was found near the path" in res.message
    assert any(w.startswith("No admissible design") for w in res.warnings)
    _check_candidates_explain_their_rank(res)
    # on the wire: the candidates carry their faulty steps and why
    wire = convert.to_design_response(
        res, environment=problem.environment, design_id="d", created_at=datetime.now(UTC),
        request_sha256="0" * 64, extra_warnings=[],
        solver=EffectiveSolver(starts=options.starts, seed=options.seed,
                               max_iterations=options.max_iterations,
                               time_limit_s=options.time_limit_s, backend="clarabel"),
    )
    by = {c.label: c for c in wire.diagnostics.candidates}
    assert by[near.label].faulty_steps == near.bad_steps == len(by[near.label].faults)
    assert by[near.label].faults[0].causes and by[near.label].admissible is False
    assert by[res.selected].faulty_steps == 0 and by[res.selected].admissible is True


# ------------------------------------------------------------ paths nothing can follow
def _problem_on(points: list[list[float]], L: int = 1) -> DesignProblem:
    env = Environment()
    desired, t = desired_from_points(np.array(points), Tentacle(links_per_segment=L), env)
    return DesignProblem(tentacle=t, environment=env, desired=desired)


def test_a_path_that_turns_back_behind_the_introducer_is_refused_naming_where() -> None:
    """Down 14 mm, then back up to 14 mm above the insertion point: the tentacle leaves the
    introducer downwards and cannot be laid behind it."""
    pts = [[0.0, 0.0], [0.0, -0.014], [0.006, -0.014], [0.006, 0.014]]
    with pytest.raises(ProblemError, match="behind the insertion point") as err:
        _problem_on(pts)
    assert err.value.location == ("path",)


def test_the_api_answers_422_for_a_path_behind_the_introducer(client: TestClient) -> None:
    body = {"path": {"points_m": [[0, 0], [0, -0.014], [0.006, -0.014], [0.006, 0.014]]},
            "solver": {"starts": 1}, "compare_baseline": False}
    r = client.post("/v1/designs", json=body)
    assert r.status_code == 422, r.text
    assert "behind the insertion point" in r.text


def test_a_u_turn_ahead_of_the_introducer_is_designed_with_a_warning() -> None:
    """A hairpin 40 mm down: it stays ahead of the insertion point, but its last segments
    point back up (against the insertion direction)."""
    a = np.linspace(0.0, np.pi, 60)
    bend = np.stack([0.008 - 0.008 * np.cos(a), -0.04 - 0.008 * np.sin(a)], 1)
    pts = np.vstack([[[0.0, 0.0]], bend, [[0.016, -0.015]]])
    p = _problem_on(pts.tolist())
    warnings = check_followable(p.desired, p.tentacle, p.environment)
    back = [w for w in warnings if "turns back against the insertion direction" in w]
    assert back
    # the chords that point up (+y) are the ones named
    ends = p.desired.points
    up = [s + 1 for s in range(len(ends) - 1) if ends[s + 1, 1] > ends[s, 1]]
    assert f"segment(s) {', '.join(map(str, up[:8]))}" in back[0]


@pytest.mark.parametrize("L", [1, 2])
def test_a_bend_past_15_degrees_per_joint_is_a_warning_naming_the_joint(L: int) -> None:
    """Straight down one segment, then turned by 20 degrees (a kink at segment joint 2), then
    two segments turned a further 10 degrees: only joint 2 is past the paper's 15."""
    dl = 0.014
    angles = np.radians([0.0, 20.0, 10.0, 0.0])
    theta = np.cumsum(angles)
    d = np.stack([np.sin(theta), -np.cos(theta)], 1) * dl
    pts = np.vstack([[0.0, 0.0], np.cumsum(d, axis=0)])
    p = _problem_on(pts.tolist(), L)
    np.testing.assert_allclose(segment_bends(p.desired, p.tentacle, p.environment.e_ins),
                               angles, atol=1e-9)
    (w,) = [w for w in check_followable(p.desired, p.tentacle, p.environment)
            if "15 degrees" in w]
    assert "joint(s) 2 " in w and "20.0 degrees at joint 2" in w
    res_w = design_warnings(p, (), stability_margin=0.05)
    assert w in res_w


# ------------------------------------------------------------ sizes a worker cannot hold
def _straight(n: int, L: int = 1) -> DesignProblem:
    env = Environment()
    dl = 0.014
    pts = [[0.0, 0.0], [0.0, -n * dl]]
    desired, t = desired_from_points(np.array(pts), Tentacle(links_per_segment=L), env,
                                     n_segments=n)
    return DesignProblem(tentacle=t, environment=env, desired=desired)


def test_a_design_that_would_need_more_memory_than_the_bound_is_refused_before_solving(
    monkeypatch,
) -> None:
    # (since the lean stability cones every planar size up to MAX_SEGMENTS fits the real
    # bound: a 60-segment design is estimated at about 1.4 GiB, so a lower bound is set)
    import solvers.problem as problem_module

    monkeypatch.setattr(problem_module, "MEMORY_LIMIT_BYTES", 2**30)
    big = _straight(60)
    assert estimate_memory(big, DesignOptions()) > problem_module.MEMORY_LIMIT_BYTES
    t = time.perf_counter()
    with pytest.raises(ProblemError, match="GiB") as err:
        design(big, DesignOptions(starts=1))
    assert time.perf_counter() - t < 5.0  # refused, not attempted
    assert err.value.location == ("tentacle", "n_segments")
    # the estimate grows with the size, and the sizes the service designs every day fit
    assert estimate_memory(_straight(8, 2), DesignOptions()) < 2**30


def test_more_links_than_the_design_model_allows_is_a_problem_error() -> None:
    p = _straight(4, 200)  # 800 links: a chain the rod may have, not a design model
    with pytest.raises(ProblemError, match="at most 512"):
        design(p, DesignOptions(starts=1))


def test_refine_on_rod_runs_inside_the_time_limit() -> None:
    """With no time left after the design-model phases, the refinement on the rod (a full
    insertion at 16 links per segment, then a reached-shape run) is not started: the result
    stays on its own model and says time_limit."""
    p = _open_problem()
    res = design(p, DesignOptions(starts=2, time_limit_s=0.01, refine_on_rod=True))
    assert res.status is DesignStatus.TIME_LIMIT
    assert res.tentacle is not None and res.tentacle.links_per_segment == 1
    assert res.predicted_by == "rigid_link"
