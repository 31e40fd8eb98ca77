"""Rebuild built-in scenarios (solvers/scenarios/*.json).

    python scripts/make_scenarios.py [NAME ...]     (default: all)

The paper gives no coordinates, so the scenarios are constructed: a 4 x 14 mm desired chain
with |q| <= 15 degrees (angles below, chosen among random paths for which a stable design
within the 20 mT limit exists), and circular obstacles the path threads between, each
placed at a set surface clearance from the desired chain. On A one more obstacle sits on the
side to which the tip-driven catheter deviates most, closer than that deviation, so the
baseline touches it (the paper's Fig. 2) while the desired path stays clear. A's obstacle
depends on the design solver of the day: rebuilding A moves it.

E is a lumen: an 8-segment smooth centreline (curvature a sum of three sine modes from a
seeded generator, at most 10 degrees of turn per segment), two walls 0.9 mm outside the
tentacle's surface on either side, narrowing to 0.35 mm at a tight passage (a Gaussian dip
in the gap), and a 12 mT field limit: too little field to hold the path exactly, so the
reached shape must be steered clear of the walls.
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
    "E": ("Scenario E: a lumen", "A curved lumen (two walls) with a tight passage, 12 mT: "
          "the field cannot hold the path exactly, and the obstacle-blind optimum touches the "
          "wall.", []),
}
LUMEN = {"n_segments": 8, "seed": 105, "gap": 0.0009, "passage_gap": 0.00035, "width": 0.06,
         "max_turn_deg": 10.0, "max_field_t": 0.012}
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


def build_lumen(name: str) -> dict[str, object]:
    """The lumen scenario (see the module docstring)."""
    p = LUMEN
    n, seg = p["n_segments"], 0.014
    rng = np.random.default_rng(p["seed"])
    length = n * seg
    s = np.linspace(0.0, length * 1.02, int(n * 50 * 1.02) + 1)
    u = s / length
    kappa = sum(rng.normal() * np.sin(math.pi * (m + 1) * u + rng.uniform(0, math.pi))
                for m in range(3))
    kappa *= math.radians(rng.uniform(4.0, p["max_turn_deg"])) / seg / np.max(np.abs(kappa))
    theta = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * np.diff(s))])
    d = np.stack([np.sin(theta), -np.cos(theta)], 1)
    P = np.concatenate([[[0.0, 0.0]], np.cumsum(0.5 * (d[1:] + d[:-1]) * np.diff(s)[:, None], 0)])
    normal = np.stack([-d[:, 1], d[:, 0]], 1)
    where = rng.uniform(0.45, 0.8)
    gap = p["gap"] - (p["gap"] - p["passage_gap"]) * np.exp(-(((u - where) / p["width"]) ** 2))
    offset = (Tentacle().radius + gap)[:, None] * normal
    keep = np.linspace(0, len(s) - 1, 60).astype(int)
    walls = [np.round(P + offset, 9)[keep], np.round(P - offset, 9)[keep]]
    return {
        "name": name,
        "title": SCENARIOS[name][0],
        "description": SCENARIOS[name][1],
        "path": {"points_m": np.round(P, 9).tolist()},
        "obstacles": [{"polyline_m": w.tolist()} for w in walls],
        "tentacle": {"n_segments": n},
        "magnetization": {"mode": "optimize"},
        "actuation": {"max_field_t": p["max_field_t"]},
        "solver": {"starts": 4, "seed": 0},
        "compare_baseline": True,
    }


def build(name: str) -> dict[str, object]:
    if name in ("E",):
        return build_lumen(name)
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
    import sys

    for name in sys.argv[1:] or list(SCENARIOS):
        data = build(name)
        (OUT / f"{name}.json").write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
        print(f"wrote {name}.json with {len(data['obstacles'])} obstacles")  # noqa: T201
