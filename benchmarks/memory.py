"""Peak memory of one design by size, to set the bound of solvers.problem.estimate_memory.

Each size runs in its own process (peak RSS is per process): a straight-ish path, one start,
two iterations per phase, refine_on_rod optional. Prints links, the estimate and the measured
growth of the peak RSS over the process after imports [MiB].

    python benchmarks/memory.py [--rod] [SEGMENTSxLINKS ...]
"""

from __future__ import annotations

import json
import subprocess
import sys

CHILD = r"""
import resource, sys, json
import numpy as np
from solvers import design, DesignOptions, DesignProblem, Tentacle, Environment
from solvers.path import desired_from_points
from solvers.problem import estimate_memory
n, L, rod = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3] == "1"
t = Tentacle(n_segments=n, links_per_segment=L, segment_length=0.014)
env = Environment()
s = np.linspace(0, n * 0.014 * 1.2, 400)
pts = np.stack([0.003 * np.sin(s / 0.03), -s], 1)
desired, t = desired_from_points(pts, t, env, n_segments=n)
p = DesignProblem(tentacle=t, environment=env, desired=desired, compare_baseline=False)
o = DesignOptions(starts=1, max_iterations=2, time_limit_s=600, refine_on_rod=rod)
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
design(p, o)
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"est": estimate_memory(p, o), "grow": (peak - base) * 1024, "peak": peak * 1024}))
"""


def main() -> None:
    rod = "--rod" in sys.argv
    sizes = [a for a in sys.argv[1:] if "x" in a] or ["8x4", "16x4", "16x16", "32x8", "32x16"]
    print(f"{'size':>8} {'links':>6} {'estimate MiB':>13} {'measured MiB':>13} {'peak MiB':>9}")
    for size in sizes:
        n, L = map(int, size.split("x"))
        out = subprocess.run([sys.executable, "-c", CHILD, str(n), str(L), "1" if rod else "0"],
                             capture_output=True, text=True, timeout=900)
        if out.returncode:
            print(size, "failed:", out.stderr.strip().splitlines()[-1:])
            continue
        r = json.loads(out.stdout.strip().splitlines()[-1])
        print(f"{size:>8} {n * L:>6} {r['est'] / 2**20:13.1f} {r['grow'] / 2**20:13.1f} "
              f"{r['peak'] / 2**20:9.1f}", flush=True)


if __name__ == "__main__":
    main()
