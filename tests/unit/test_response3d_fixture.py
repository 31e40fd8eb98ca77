"""tests/response3d.py's responses are what the wire says (DESIGN.md §8-§9): they validate
against the response and request models, so the viewer's and the figures' tests exercise the
real format, and the shapes are what the chain says they are."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from response3d import response2d, response3d
from scipy.spatial.transform import Rotation

from api_schemas import DesignRequest, DesignResponse

CASES = [("3d", "uniform", 1), ("3d", "uniform", 2), ("3d", "coils", 1), ("3d", "magnets", 1),
         ("2d", "coils", 1), ("2d", "magnets", 1)]


def _make(kind: str, source: str, links: int) -> tuple[dict[str, Any], dict[str, Any]]:
    return response3d(source, links_per_segment=links) if kind == "3d" else response2d(source)


@pytest.mark.parametrize(("kind", "source", "links"), CASES)
def test_the_fixtures_are_valid_requests_and_responses(kind: str, source: str,
                                                       links: int) -> None:
    request, response = _make(kind, source, links)
    DesignRequest.model_validate(request)
    parsed = DesignResponse.model_validate(response)
    assert len(parsed.shapes[0].points_m[0]) == (3 if kind == "3d" else 2)


@pytest.mark.parametrize("links", [1, 2])
def test_the_3d_fixture_points_follow_from_its_frames(links: int) -> None:
    """p_{j} - p_{j-1} = h R_j e_ins with R_j from the quaternions (scipy) and h the link
    length: the frames and the points describe one chain."""
    _, response = response3d("uniform", links_per_segment=links)
    e_ins = np.array([0.0, -1.0, 0.0])
    for shape in response["shapes"]:
        p = np.asarray(shape["points_m"])
        w, x, y, z = np.asarray(shape["frames"]).T
        d = Rotation.from_quat(np.column_stack([x, y, z, w])).apply(e_ins)
        h = np.linalg.norm(np.diff(p, axis=0), axis=1)
        np.testing.assert_allclose(np.diff(p, axis=0), h[:, None] * d, atol=1e-12)
        np.testing.assert_allclose(h, 0.014 / links, rtol=1e-12)
