"""Shared fixtures. Keep this small: only fixtures that several test folders need."""

from __future__ import annotations

import os

# before numpy loads: threaded BLAS makes the small dense solves of this project 10-100x
# slower on a shared 2-core machine
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import atexit
import shutil
import tempfile

# compiled subproblems go to a cache of this run (shared by the services the tests start),
# not into the user's home
if "TENTACLE_CACHE_DIR" not in os.environ:
    os.environ["TENTACLE_CACHE_DIR"] = tempfile.mkdtemp(prefix="tentacle-test-cache-")
    atexit.register(shutil.rmtree, os.environ["TENTACLE_CACHE_DIR"], True)

# the services the tests start warm up no tentacle sizes unless a test asks (Settings(
# warm_segments=...)): each start would otherwise build the subproblems of n = 2-8
os.environ.setdefault("TENTACLE_WARM_SEGMENTS", "[]")

import math
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest


def _chain(joint_angles: list[float], link_m: float = 0.014) -> list[list[float]]:
    """Joint positions [m] of a chain inserted along (0, -1) (docs/model.md)."""
    points, theta = [[0.0, 0.0]], 0.0
    for q in joint_angles:
        theta += q
        x, y = points[-1]
        points.append([x + link_m * math.sin(theta), y - link_m * math.cos(theta)])
    return points


@pytest.fixture
def design_result_json() -> dict[str, Any]:
    """A four-step design result shaped like docs/wire-format.md (made-up numbers, SI units).

    The shape-forming design has no contact; the tip-driven baseline touches obstacle 0 with
    its tip at step 4. For client and plot tests that need no solver.
    """
    desired = [0.10, -0.15, 0.20, -0.10]
    angles = [0.3, -1.2, 2.0, 0.5]

    def shapes(gain: float, contact_step: int | None) -> list[dict[str, Any]]:
        return [
            {
                "step": k,
                "joint_angles_rad": [gain * q for q in desired[:k]],
                "points_m": _chain([gain * q for q in desired[:k]]),
                "stable": True,
                "min_hessian_eigenvalue": 1e-4,
                "snap_through": False,
                "min_clearance_m": -1e-4 if k == contact_step else 1e-3,
                "contacts": (
                    [{"obstacle": 0, "link": k, "clearance_m": -1e-4}] if k == contact_step else []
                ),
            }
            for k in range(1, 5)
        ]

    fields = [{"step": k, "vector_t": [0.01 * math.cos(k), 0.01 * math.sin(k)]}
              for k in range(1, 5)]
    metrics = {"tip_rms_x_m": 1e-4, "shape_rms_x_m": 2e-4, "final_tip_x_m": 5e-5,
               "tip_rms_m": 1e-4, "shape_rms_m": 2e-4, "final_tip_m": 6e-5,
               "residual_norm_n_m": 1e-6}
    return {
        "id": "0190a1b2c3d4",
        "created_at": "2025-01-01T00:00:00Z",
        "status": "converged",
        "message": "The design converged.",
        "magnetization": [
            {"segment": s, "vector_a_m2": [1.87e-3 * math.cos(a), 1.87e-3 * math.sin(a)],
             "angle_rad": a}
            for s, a in enumerate(angles, start=1)
        ],
        "fields": fields,
        "shapes": shapes(1.02, None),
        "desired": {"joint_angles_rad": desired, "points_m": _chain(desired)},
        "metrics": metrics,
        "baseline": {
            "magnetization": [],
            "fields": fields,
            "shapes": shapes(0.5, 4),
            "metrics": {**metrics, "shape_rms_x_m": 1e-3},
            "shape_error_reduction": 0.8,
        },
        "warnings": ["joint 3 bends 16 degrees at step 4 (rigid-link validity ~15 degrees)"],
        "diagnostics": {"iterations": 3, "solve_time_s": 0.5, "starts": 1, "history": []},
    }


@pytest.fixture(scope="session")
def live_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """The real service under uvicorn on a free loopback port; yields its base URL.

    One solver process and a throw-away SQLite file; the socket is bound here (port 0) and
    handed to uvicorn, so no other process can take the port in between.
    """
    import uvicorn

    from service import Settings, create_app

    settings = Settings(db_path=tmp_path_factory.mktemp("service") / "designs.sqlite3",
                        workers=1, max_time_limit_s=60.0)
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    config = uvicorn.Config(create_app(settings), log_level="warning", ws="none",
                            lifespan="on", timeout_graceful_shutdown=5)
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 60.0
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("the service did not start")
        time.sleep(0.05)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=30.0)
        sock.close()
