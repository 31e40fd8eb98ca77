"""The loops' per-ampere pass of `solvers._fields` restricted to what a planar chain reads.

A planar field load (solvers/fieldload.py, DESIGN §9) reads the field's in-plane gradient
``G[i, j]`` and curvature ``H[i, j, k]`` for i, j, k in {x, y} only: 4 of G's 9 entries and
(with H's symmetry in j, k) 6 of the 18 computed ones. This kernel is
`_fields._loops_per_ampere` with the other entries skipped (both are
`_fields.loops_per_ampere_in`, at dim 2 and 3): every entry it computes is the same
expression, accumulated over the same nodes in the same order, so it equals that kernel's
to the bit (tested with array_equal); the skipped entries are set to NaN, so a reader of
them fails loudly. ``B`` is computed whole (the field limit and the solver's torque scale
read |B| with its z part).
"""

from __future__ import annotations

from numba import njit

from ._fields import loops_per_ampere_in


@njit(cache=True)
def planar_loops_per_ampere(
    centers, frames, radii, weights, counts, points, curvature, columns, A, GA, HA
):  # pragma: no cover - compiled
    """`_fields._loops_per_ampere`'s arguments and layout; G's and H's out-of-plane entries
    NaN (module docstring)."""
    loops_per_ampere_in(centers, frames, radii, weights, counts, points, curvature, columns,
                        A, GA, HA, 2)
