"""Rebuild the built-in scenarios (solvers/scenarios/*.json). Run: python scripts/make_scenarios.py

The paper gives no coordinates, so the scenarios are constructed: a 4 x 14 mm desired chain
with |q| <= 15 degrees (angles below, chosen among random paths for which a stable design
within the 20 mT limit exists), and circular obstacles the path threads between, each
placed at a set surface clearance from the desired chain. On A one more obstacle sits on the
side to which the tip-driven catheter deviates most, closer than that deviation, so the
baseline touches it (the paper's Fig. 2) while the desired path stays clear.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from solvers.design import DesignOptions, DesignProblem, design
from solvers.model import Environment, Tentacle, cross2
from solvers.path import Obstacle, clearance, desired_from_angles

OUT = Path(__file__).resolve().parents[1] / "solvers" / "scenarios"
OBSTACLE_RADIUS = 0.002  # [m]
CLEARANCE = 0.0012  # [m] surface gap between desired chain and the threading obstacles

SCENARIOS = {
    "A": ("Scenario A", "A bend between obstacles; the tip-driven catheter touches the one "
          "on the outside of the bend (the paper's Figs. 2-3).", []),
    "B": ("Scenario B", "An alternative arrangement of obstacles.", []),
    "C": ("Scenario C", "A path that changes direction mid-length.", []),
    "D": ("Scenario D", "A fourth arrangement of obstacles.", []),
}
ANGLES_DEG = {
    "A": [10.0, -7.0, -12.0, -6.0],
    "B": [4.0, 9.0, -2.0, -8.0],
    "C": [8.0, 6.0, -1.0, -6.0],
    "D": [-9.0, 0.0, -10.0, 5.0],
}


def _normal(d: np.ndarray) -> np.ndarray:
    return np.array([-d[1], d[0]])


def obstacle_beside(points: np.ndarray, link: int, side: float, gap: float) -> Obstacle:
    """An obstacle beside the middle of link `link` (0-based) at surface gap `gap` [m]."""
    a, b = points[link], points[link + 1]
    d = (b - a) / np.linalg.norm(b - a)
    c = 0.5 * (a + b) + side * _normal(d) * (0.001 + gap + OBSTACLE_RADIUS)
    return Obstacle(center=(float(c[0]), float(c[1])), radius=OBSTACLE_RADIUS)


def build(name: str) -> dict[str, object]:
    env = Environment()
    desired, t = desired_from_angles(np.radians(ANGLES_DEG[name]), Tentacle(), env)
    P = desired.points
    obstacles = [
        obstacle_beside(P, 1, +1.0, CLEARANCE),
        obstacle_beside(P, 1, -1.0, CLEARANCE),
        obstacle_beside(P, 3, +1.0, CLEARANCE),
        obstacle_beside(P, 3, -1.0, CLEARANCE),
    ]
    if name == "A":
        res = design(DesignProblem(tentacle=t, environment=env, desired=desired),
                     DesignOptions(starts=8))
        assert res.baseline is not None
        # the baseline's largest sideways deviation from the desired chain, with its side
        best = (0.0, 0, 1.0)
        for s in res.baseline.shapes:
            for j in range(s.step):
                dev_vec = s.centres[j] - 0.5 * (P[j] + P[j + 1])
                dvec = P[j + 1] - P[j]
                side = math.copysign(1.0, float(cross2(dvec, dev_vec)))
                dev = float(np.linalg.norm(dev_vec))
                if dev > best[0]:
                    best = (dev, j, side)
        dev, j, side = best
        gap = 0.5 * dev
        obstacles = [o for o in obstacles if abs(o.center[1] - 0.5 * (P[j] + P[j + 1])[1]) > 0.006
                     or np.sign(cross2(P[j + 1] - P[j], np.array(o.center) - P[j])) != side]
        obstacles.append(obstacle_beside(P, j, side, gap))
    c, contacts = clearance(P, t.radius, obstacles)
    assert not contacts and c > 0.0003, (name, c)
    return {
        "name": name,
        "title": SCENARIOS[name][0],
        "description": SCENARIOS[name][1],
        # the polyline runs 1 mm past the tip so the last chord is found robustly
        "path": {"points_m": [[float(x), float(y)] for x, y in
                              np.vstack([P, P[-1] + 0.001 * (P[-1] - P[-2]) / 0.014])]},
        "obstacles": [{"center_m": list(o.center), "radius_m": o.radius} for o in obstacles],
        "tentacle": {"n_segments": 4},
        "magnetization": {"mode": "optimize"},
        "actuation": {"max_field_t": 0.02},
        "solver": {"starts": 8, "seed": 0},
        "compare_baseline": True,
    }


if __name__ == "__main__":
    for name in SCENARIOS:
        data = build(name)
        (OUT / f"{name}.json").write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
        print(f"wrote {name}.json with {len(data['obstacles'])} obstacles")  # noqa: T201
