"""The Dask worker plugin that sets up each worker as the local pool's initializer does
(``service.pool._warm_up``): build the subproblems of the sizes in use on this machine
(``solvers.subproblem.warm_up``), so a solve pays for neither the imports nor the build.

In a module of its own because it subclasses ``distributed``'s ``WorkerPlugin``: only the
Dask executor imports it, so ``distributed`` stays the optional ``[dask]`` extra.
"""

from __future__ import annotations

import asyncio
from typing import Any

from distributed.diagnostics.plugin import WorkerPlugin

PLUGIN_NAME = "tentacle-warm-up"


def _warm_up() -> int:
    from solvers.forward import compile_kernels
    from solvers.subproblem import warm_up

    compile_kernels()
    return warm_up()


class WarmUp(WorkerPlugin):
    """Runs on every worker of the cluster: those there when it is registered, and every
    worker started later (a restarted one too)."""

    name = PLUGIN_NAME

    async def setup(self, worker: Any) -> None:  # noqa: ARG002 (the plugin interface)
        # in a thread: the worker's event loop keeps answering the scheduler meanwhile
        await asyncio.to_thread(_warm_up)
