"""Desired paths for the benchmarks, as a planning tool would send them."""

from __future__ import annotations

import math

import numpy as np

SEGMENT = 0.014  # [m]


def smooth_path(rng: np.random.Generator, n: int) -> list[list[float]]:
    """A smooth planar path of n segments from the origin along (0, -1) [m]: curvature a sum
    of three random sine modes, scaled to at most 4-12 degrees of turn per segment."""
    length = n * SEGMENT
    s = np.linspace(0.0, length * 1.01, int(n * 50 * 1.01) + 1)
    u = s / length
    kappa = sum(rng.normal() * np.sin(math.pi * (m + 1) * u + rng.uniform(0, math.pi))
                for m in range(3))
    kappa = kappa / max(1e-9, float(np.max(np.abs(kappa)))) * math.radians(
        rng.uniform(4.0, 12.0)) / SEGMENT
    theta = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * np.diff(s))])
    d = np.stack([np.sin(theta), -np.cos(theta)], 1)
    p = np.concatenate([[[0.0, 0.0]], np.cumsum(0.5 * (d[1:] + d[:-1]) * np.diff(s)[:, None], 0)])
    return p.round(9).tolist()
