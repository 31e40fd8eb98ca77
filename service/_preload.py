"""Imported once by the worker pool's fork server (start method ``forkserver``): the
numerical core is imported and its kernels compiled there, so that every worker forked from
it (a replacement for a cancelled or overrun one among them) starts without paying for
either: about two seconds of CPU per replacement otherwise, taken from the solves in flight.
Only the planar kernels: the service's start waits for this, and the 3-D kernels (a minute
to compile on a cold cache) are compiled by each worker's warm-up instead.

The fork server runs no threads (it is a fresh process that only forks), so forking after
these imports is safe; nothing here starts a thread.
"""

from __future__ import annotations

import contextlib

import service._worker  # noqa: F401  (imports the numerical core and the service's half)
from solvers.forward import compile_kernels

# a failure here must not stop the fork server: each worker compiles again when it starts
with contextlib.suppress(Exception):
    compile_kernels(spatial=False)
