"""Planar paths that change direction mid-length (issue 19: "scenario C and harder"), as
design requests, drawn from a seed (benchmarks/coil_designs.py --paths).

The curl and the Z are built from a curvature profile kappa(s) [1/m] along the arc length,
integrated from the insertion point along -y (heading 0 = the insertion direction); every
path is scaled so its largest curvature turns it ``turn`` degrees per segment (``turn``
drawn in 12-22 degrees; the S-curve of tests/data/s_curve.json turns 19). The kinds:

* ``s``: an S as tests/data/s_curve.json is built, the graph x = a sin(2 pi p y / length)
  about the insertion axis, ``p`` of 1 to 1.5 periods drawn (1.5: two direction changes)
  and the amplitude ``a`` from ``turn``;
* ``curl``: a reversing curl, a bend one way over the first share ``r`` of the length (drawn
  in 0.35-0.6) and back the other way over the rest, with a smooth sign change;
* ``z``: a Z, two opposite bends (Gaussian bumps of curvature at about a third and two thirds
  of the length, drawn) joined by straight runs, so the path ends parallel to its start.

The drawn numbers are the only choice made per path; nothing is tuned to any design's result.
The requests use the tentacle of tests/data/s_curve.json (14 mm segments of 4 mm magnetic
silicone), its 10 mT field limit, no obstacle, and the request's default solver settings.
"""

from __future__ import annotations

import math

import numpy as np

SEGMENT = 0.014  # [m] the request's default segment length
KINDS = ("s", "curl", "z")


def curvature(kind: str, rng: np.random.Generator, u: np.ndarray) -> tuple[np.ndarray, str]:
    """The unscaled curvature profile of ``kind`` at u = s / length in [0, 1], and a label
    with the drawn parameters."""
    if kind == "curl":
        r = float(rng.uniform(0.35, 0.6))
        # tanh edge: the sign change takes about a tenth of the length; the back bend is
        # weaker in proportion, so the tip heads roughly back along the start
        k = np.tanh((r - u) / 0.05)
        return np.where(k > 0, k, k * r / (1.0 - r)), f"reverses at {r:.2f}"
    if kind == "z":
        a = float(rng.uniform(0.25, 0.4))
        b = float(rng.uniform(0.6, 0.75))
        w = 0.08
        k = np.exp(-0.5 * ((u - a) / w) ** 2) - np.exp(-0.5 * ((u - b) / w) ** 2)
        return k, f"bends at {a:.2f}, {b:.2f}"
    raise ValueError(f"unknown kind {kind!r}: one of {KINDS}")


def direction_change_path(kind: str, n: int, seed: int) -> tuple[list[list[float]], str]:
    """The points [m] of an n-segment path of ``kind`` drawn from ``seed`` (module
    docstring), spaced 0.28 mm, and a description of what was drawn."""
    rng = np.random.default_rng(seed)
    length = n * SEGMENT
    if kind == "s":
        periods = float(rng.uniform(1.0, 1.5))
        turn = float(rng.uniform(12.0, 22.0))
        wave = 2.0 * math.pi * periods / length  # [1/m]
        a = math.radians(turn) / SEGMENT / wave**2  # [m] curvature a wave^2 at the peaks
        if rng.uniform() < 0.5:
            a = -a
        # fine in y, cut at the arc length the tentacle covers (1 % spare, as below)
        y = np.linspace(0.0, 1.2 * length, 4000)
        x = a * np.sin(wave * y)
        arc = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])
        keep = arc <= 1.01 * length
        p = np.stack([x[keep], -y[keep]], 1)[::10]
        label = f"periods {periods:.2f}, amplitude {abs(a) * 1e3:.1f} mm"
        return p.round(9).tolist(), f"s, n = {n}, {label}, {turn:.1f} deg per segment"
    s = np.linspace(0.0, length * 1.01, int(n * 50 * 1.01) + 1)
    shape, label = curvature(kind, rng, s / length)
    turn = float(rng.uniform(12.0, 22.0))  # [deg] the largest turn per segment
    kappa = shape / max(1e-12, float(np.max(np.abs(shape)))) * math.radians(turn) / SEGMENT
    if rng.uniform() < 0.5:
        kappa = -kappa  # to either side
    theta = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * np.diff(s))])
    d = np.stack([np.sin(theta), -np.cos(theta)], 1)
    p = np.concatenate([[[0.0, 0.0]], np.cumsum(0.5 * (d[1:] + d[:-1]) * np.diff(s)[:, None], 0)])
    return p.round(9).tolist(), f"{kind}, n = {n}, {label}, {turn:.1f} deg per segment"


def path_request(kind: str, n: int, seed: int) -> tuple[dict, str]:
    """A design request body of the path (module docstring) and its description."""
    points, label = direction_change_path(kind, n, seed)
    body = {
        "path": {"points_m": points},
        "tentacle": {"n_segments": n, "magnetic_length_m": 0.004},
        "actuation": {"max_field_t": 0.01},
        "compare_baseline": False,
    }
    return body, label


# the set benchmarks/coil_designs.py --paths runs: (kind, n, seed), n = 4-8
PATHS: tuple[tuple[str, int, int], ...] = (("s", 6, 1), ("s", 8, 2), ("curl", 5, 3), ("z", 6, 4))

# paths the coil design's stop-22 rules (the uniform design's other candidates, SCP ends
# rescued into the field limit) were not chosen on, to check them (coil_designs.py
# --check-paths): a 7-segment S and another 8-segment S, drawn from seeds not used before
CHECK_PATHS: tuple[tuple[str, int, int], ...] = (("s", 7, 5), ("s", 8, 6))

# paths drawn for stop 22's check of the halving target (coil_designs.py --fresh-paths), from
# seeds not used before, fixed before any design of them was run: a 5- and a 6-segment S (70
# and 84 mm, inside eight_coil's 60 mm workspace sphere) and a 6-segment reversing curl
FRESH_PATHS: tuple[tuple[str, int, int], ...] = (("s", 5, 7), ("s", 6, 8), ("curl", 6, 9))

# paths drawn for stop 23's check of the halving target after the currents' scale
# (coil_designs.py --fresh-paths-23), from seeds not used before, fixed before any design of
# them was run: a 6-, 7- and 8-segment S and a 6-segment reversing curl, every point inside
# eight_coil's 60 mm workspace sphere (50, 50, 58 and 50 mm from its centre at most)
FRESH_PATHS_23: tuple[tuple[str, int, int], ...] = (
    ("s", 6, 10), ("s", 7, 11), ("s", 8, 12), ("curl", 6, 13))

# paths drawn for stop 23's check of the relaxation's start as the coil design's 4th other
# basin (coil_designs.py --fresh-paths-23b), from seeds not used before, fixed and committed
# before any design of them was run (only their geometry was looked at): a 7-, 8- and
# 6-segment S, every point inside eight_coil's 60 mm workspace sphere (50, 59 and 50 mm from
# its centre at most). The 8-segment S took the first seed from 15 up whose path lies inside
# the sphere: seed 15 reaches 60.4 mm, seed 17 61.9 mm, seed 18 59.4 mm (16 is the 6-segment
# S's: an S's drawn numbers do not depend on n)
FRESH_PATHS_23B: tuple[tuple[str, int, int], ...] = (("s", 7, 14), ("s", 8, 18), ("s", 6, 16))
