"""A fresh service's life (issue 21): time to ready, the first design, Ctrl-C.

    python benchmarks/lifecycle.py [--workers 2] [--rounds 2] [--warm "[2,3,4,5,6,7,8]"]

Starts ``tentacle serve`` in its own process group (a fresh SQLite file, the machine's
subproblem cache as it is), polls ``/readyz`` until 200, posts one scenario-A-sized design
(n = 4, one start) and compares its wall time with its own ``solve_time_s``: when ready
means ready, the two differ by the HTTP and storage overhead only, not by a compilation.
Then sends SIGINT to the whole group (what Ctrl-C in a terminal does) and times the exit,
and counts the lines of the log that are tracebacks or leaked-resource warnings. The first
round on a machine with an empty cache compiles the warm sizes; later rounds load them.
The machine is shared and noisy: read the ratios of one run, not the absolute seconds.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

TENTACLE = str(Path(sys.executable).with_name("tentacle"))
BODY = {
    "path": {"points_m": [[0.0, 0.0], [0.001, -0.014], [0.003, -0.028], [0.004, -0.042],
                          [0.004, -0.056]]},
    "tentacle": {"n_segments": 4},
    "solver": {"starts": 1},
}


def _port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def one_round(workers: int, warm: str | None, seed: int) -> dict[str, float]:
    port, tmp = _port(), Path(tempfile.mkdtemp(prefix="tentacle-lifecycle-"))
    env = dict(os.environ)
    if warm is not None:
        env["TENTACLE_WARM_SEGMENTS"] = warm
    log = (tmp / "serve.log").open("w")
    t0 = time.monotonic()
    proc = subprocess.Popen(
        [TENTACLE, "serve", "--port", str(port), "--db", str(tmp / "d.sqlite3"),
         "--workers", str(workers)],
        stdout=log, stderr=subprocess.STDOUT, start_new_session=True, env=env,
    )
    base = f"http://127.0.0.1:{port}"
    try:
        while True:
            try:
                if httpx.get(f"{base}/readyz", timeout=2.0).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if proc.poll() is not None or time.monotonic() - t0 > 600:
                raise RuntimeError((tmp / "serve.log").read_text())
            time.sleep(0.1)
        ready_s = time.monotonic() - t0
        body = {**BODY, "solver": {**BODY["solver"], "seed": seed}}
        t1 = time.monotonic()
        r = httpx.post(f"{base}/v1/designs", json=body, timeout=300.0)
        wall_s = time.monotonic() - t1
        r.raise_for_status()
        solve_s = float(r.json()["diagnostics"]["solve_time_s"])
        t2 = time.monotonic()
        os.killpg(proc.pid, signal.SIGINT)
        proc.wait(timeout=120)
        stop_s = time.monotonic() - t2
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        log.close()
    text = (tmp / "serve.log").read_text()
    noise = sum(("Traceback" in line or "leaked" in line) for line in text.splitlines())
    return {"ready_s": ready_s, "wall_s": wall_s, "solve_s": solve_s, "stop_s": stop_s,
            "noise": float(noise), "rc": float(proc.returncode)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--warm", default=None,
                        help="TENTACLE_WARM_SEGMENTS for the service (default: its own)")
    args = parser.parse_args()
    rows = [one_round(args.workers, args.warm, seed) for seed in range(args.rounds)]
    print(f"{'round':>5} {'ready [s]':>10} {'first design [s]':>17} {'of it solving [s]':>18} "
          f"{'wall/solve':>11} {'Ctrl-C exit [s]':>16} {'tracebacks':>11} {'rc':>4}")
    for i, r in enumerate(rows, 1):
        print(f"{i:>5} {r['ready_s']:>10.1f} {r['wall_s']:>17.2f} {r['solve_s']:>18.2f} "
              f"{r['wall_s'] / r['solve_s']:>11.2f} {r['stop_s']:>16.2f} {int(r['noise']):>11} "
              f"{int(r['rc']):>4}")
    print(f"median wall/solve {statistics.median(r['wall_s'] / r['solve_s'] for r in rows):.2f}, "
          f"median Ctrl-C exit {statistics.median(r['stop_s'] for r in rows):.2f} s")


if __name__ == "__main__":
    main()
