"""Planar desired paths shared by unit tests (a helper module, not tests)."""

from __future__ import annotations

import math

import numpy as np


def gentle_curve(n: int) -> np.ndarray:
    """A gently curving planar path (50 n + 1 points [m]) of n segments of 14 mm from the
    origin along (0, -1): its heading turns by up to 0.6 rad, sin-shaped along the length."""
    s = np.linspace(0.0, 0.014 * n, 50 * n + 1)
    theta = 0.6 * np.sin(math.pi * s / s[-1]) * s / s[-1]
    d = np.stack([np.sin(theta), -np.cos(theta)], 1)
    steps = 0.5 * (d[1:] + d[:-1]) * np.diff(s)[:, None]
    return np.concatenate([[[0.0, 0.0]], np.cumsum(steps, 0)])
