"""Cost of one forward insertion (solvers.forward.insert), this tree against another.

    python benchmarks/forward_speed.py [--against DIR] [--rounds 5] [--designs 40]

Each design is a random magnetisation (|mu| = C) and random fields per step (normal, s.d.
``--field`` T per component), the paper's tentacle at n = 4 and 8 and one or two links per
segment: the kind of inputs the design engine hands the forward solver, snap-throughs and
all. ``--against DIR`` names a directory holding another ``solvers`` package (e.g. the
previous commit: ``git archive HEAD~1 solvers | tar -x -C DIR``); the two are timed in
separate processes, interleaved in rounds so that the load of other users of a shared
machine falls on both. The table gives the median insertions per second over the rounds
and the ratio (this tree / other), per second of this process's CPU time (less sensitive than
the wall clock to other processes on a shared machine). Kernels are compiled (and cached)
before timing.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

CASES = [(4, 1), (8, 1), (4, 2), (8, 2)]

CHILD = r"""
import json, sys, time
import numpy as np
from solvers import Environment, Tentacle
from solvers.forward import compile_kernels, insert
compile_kernels()
n_designs, field = int(sys.argv[1]), float(sys.argv[2])
cases = json.loads(sys.argv[3])
env = Environment()
out = {}
for n, L in cases:
    t = Tentacle(n_segments=n, links_per_segment=L)
    rng = np.random.default_rng(1000 * n + L)
    designs = []
    for _ in range(n_designs):
        ang = rng.uniform(-np.pi, np.pi, n)
        mu = t.moment_magnitude * np.stack([np.cos(ang), np.sin(ang)], axis=1)
        designs.append((mu, rng.normal(size=(n, 2)) * field))
    insert(t, env, *designs[0])  # warm the chain cache of this layout
    t0 = time.process_time()
    for mu, B in designs:
        insert(t, env, mu, B)
    out[f"{n},{L}"] = n_designs / (time.process_time() - t0)
print(json.dumps(out))
"""


def run(tree: Path, n_designs: int, field: float) -> dict[str, float]:
    env = {**os.environ, "PYTHONPATH": str(tree), "OPENBLAS_NUM_THREADS": "1"}
    res = subprocess.run(
        # cwd too: ``python -c`` puts the working directory before PYTHONPATH on sys.path
        [sys.executable, "-c", CHILD, str(n_designs), str(field), json.dumps(CASES)],
        env=env, cwd=tree, capture_output=True, text=True, check=True,
    )
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--against", type=Path, default=None)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--designs", type=int, default=40)
    ap.add_argument("--field", type=float, default=0.008)
    args = ap.parse_args()
    here = Path(__file__).resolve().parents[1]
    trees = {"this": here} | ({"other": args.against.resolve()} if args.against else {})
    rates: dict[str, dict[str, list[float]]] = {name: {} for name in trees}
    for _ in range(args.rounds):
        for name, tree in trees.items():
            for case, r in run(tree, args.designs, args.field).items():
                rates[name].setdefault(case, []).append(r)
    print(f"insertions/s, median of {args.rounds} rounds of {args.designs} random designs "
          f"(fields {args.field * 1e3:g} mT s.d.)")
    head = f"{'n':>3} {'L':>2} {'this':>9}"
    print(head + (f" {'other':>9} {'ratio':>6}" if args.against else ""))
    for n, L in CASES:
        key = f"{n},{L}"
        a = statistics.median(rates["this"][key])
        line = f"{n:>3} {L:>2} {a:9.1f}"
        if args.against:
            b = statistics.median(rates["other"][key])
            line += f" {b:9.1f} {a / b:6.2f}"
        print(line)


if __name__ == "__main__":
    main()
