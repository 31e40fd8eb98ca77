"""What a design says is what it is (issue 17): the resolution a result carries, the rod check
on a refined design, statuses that belong to the returned x, time limits, unconverged shapes,
path validity and the bounds of a request's size."""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from api_schemas import DesignResponse
from service import Settings, create_app
from solvers import DesiredPath, Environment, Tentacle, assess, compute_metrics, simulate
from solvers.design import bad_steps, faults
from solvers.model import axial_magnetization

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
