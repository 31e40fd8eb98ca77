"""Timers inside a worker process, for benchmarks/post_stages.py (not used by the service).

``run_design`` is ``service._worker.run_design`` with the worker's own stages timed: the
whole call, the design, every ``run_scp`` (the SCP proper), the certificate, the result's
assembly (``solvers.design._result``: candidates, metrics, assessment, warnings) and the
pickling of what goes back (its size and time; the pool pickles it once more), and when
the call entered and left this process (epoch seconds, to split the transport). Each call
appends one JSON line to the file named by ``TENTACLE_STAGE_PROBE`` (the workers inherit the
environment), which post_stages.py reads after each POST.
"""

from __future__ import annotations

import collections
import functools
import json
import os
import pickle
import time
from typing import Any

_times: dict[str, float] = collections.defaultdict(float)
_installed = False


def _wrap(owner: Any, name: str, label: str) -> None:
    f = getattr(owner, name)

    @functools.wraps(f)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return f(*args, **kwargs)
        finally:
            _times[label] += time.perf_counter() - t0

    setattr(owner, name, wrapper)


def _install() -> None:
    global _installed
    if _installed:
        return
    import importlib

    from service import _worker

    design = importlib.import_module("solvers.design")  # (solvers.design is also a function)
    certificate = importlib.import_module("solvers.certificate")
    _wrap(design, "run_scp", "run_scp")  # design.py's own name of it (from .scp import)
    _wrap(design, "_result", "result assembly")
    _wrap(_worker, "design", "design")  # the worker's own name of it
    # design() imports it at call time from the module: the module's attribute is timed
    _wrap(certificate, "certify_or_none", "certificate")
    _installed = True


def run_design(*args: Any, **kwargs: Any) -> Any:
    from service import _worker

    _install()
    _times.clear()
    entered = time.time()  # the epoch: comparable with the service process's clock
    t0 = time.perf_counter()
    out = _worker.run_design(*args, **kwargs)
    _times["run_design"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    blob = pickle.dumps(out, protocol=pickle.HIGHEST_PROTOCOL)
    _times["result pickle"] = time.perf_counter() - t1
    record = {**_times, "result_bytes": len(blob), "entered": entered, "left": time.time()}
    path = os.environ.get("TENTACLE_STAGE_PROBE")
    if path:
        with open(path, "a", encoding="utf-8") as f:
            f.write(json.dumps(record) + "\n")
    return out
