"""The compiled segment-pair distances equal the NumPy reference bit for bit, and are
distances: checked against a dense sampling of the segments."""

from __future__ import annotations

import numpy as np
import pytest

from solvers import path


def _cases(seed: int):
    rng = np.random.default_rng(seed)
    N, M = int(rng.integers(1, 9)), int(rng.integers(1, 12))
    a, b = rng.normal(size=(N, 2)) * 1e-2, rng.normal(size=(N, 2)) * 1e-2
    c, d = rng.normal(size=(M, 2)) * 1e-2, rng.normal(size=(M, 2)) * 1e-2
    return a, b, c, d


@pytest.mark.parametrize("seed", range(40))
def test_the_compiled_pairs_are_the_numpy_ones_bit_for_bit(seed: int) -> None:
    a, b, c, d = _cases(seed)
    if seed % 4 == 1:
        b[0] = a[0]  # a zero-length link
    if seed % 4 == 2:
        c[-1] = a[0]  # touching at an end point
        d[-1] = b[0]  # and collinear with it
    if seed % 4 == 3:
        a[0, 1] = np.nan  # NaN passes through as in NumPy
    got = path._segment_pairs(a, b, c, d)
    ref = path._segment_pairs_numpy(a, b, c, d)
    assert np.array_equal(got[0], ref[0], equal_nan=True)
    assert np.array_equal(got[1], ref[1])


def test_the_pairs_give_the_segments_distance_and_their_crossings() -> None:
    # an independent truth: the least distance over dense samples of both segments
    rng = np.random.default_rng(7)
    a, b = rng.normal(size=(5, 2)), rng.normal(size=(5, 2))
    c, d = rng.normal(size=(6, 2)), rng.normal(size=(6, 2))
    exact = path.segment_distances(a, b, c, d)
    s = np.linspace(0.0, 1.0, 2001)
    crossings = 0
    for i in range(5):
        P = a[i] + s[:, None] * (b[i] - a[i])
        for j in range(6):
            # the least distance from the samples of one to the other segment (exact on it)
            u = d[j] - c[j]
            t = np.clip((P - c[j]) @ u / (u @ u), 0.0, 1.0)
            sampled = np.linalg.norm(P - (c[j] + t[:, None] * u), axis=1).min()
            assert exact[i, j] == pytest.approx(sampled, abs=2e-3 * np.linalg.norm(b[i] - a[i]))
            crossings += exact[i, j] == 0.0
    assert crossings > 0  # the draw has crossing pairs, whose distance is 0
