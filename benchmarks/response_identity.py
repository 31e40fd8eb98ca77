"""Are the service's responses the same bytes as another checkout's? (a script)

    python benchmarks/response_identity.py OUT.json [--sizes 4 6 8] [--problems 8]
    python benchmarks/response_identity.py --compare A.json B.json

Runs the app of the code on ``PYTHONPATH`` in this process (``fastapi.testclient``, one
worker, a fresh store) and POSTs the paths of ``benchmarks/designs.py`` (seed 0: the same
smooth paths, sizes and bodies), each as a one-start design and with the default settings.
For each it keeps the body served by the POST (without the iteration log) and the stored
one (``GET /v1/designs/{id}?include=history``), with only what differs from run to run
masked: the id, ``created_at``, the Location header, and every wall-clock time
(``solve_time_s``, ``time_s``). ``--compare`` reports every response that differs. Run it
once from each checkout (``PYTHONPATH=/path/to/checkout``) and compare the two files.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import tempfile
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
from _paths import smooth_path  # benchmarks/, the script's folder

_MASKS = (
    (re.compile(r'"id":"[0-9a-f]{32}"'), '"id":"ID"'),
    (re.compile(r'"created_at":"[^"]*"'), '"created_at":"T"'),
    (re.compile(r'"(solve_time_s|time_s)":(-?[0-9.eE+-]+|null)'), r'"\1":0'),
)


def mask(text: str) -> str:
    for pattern, repl in _MASKS:
        text = pattern.sub(repl, text)
    return text


def collect(out: str, sizes: list[int], problems: int) -> None:
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.settings import Settings

    tmp = tempfile.mkdtemp(prefix="tentacle-identity-")
    app = create_app(Settings(workers=1, db_path=os.path.join(tmp, "designs.sqlite3"),
                              warm_segments=tuple(sizes)))
    records = []
    with TestClient(app) as client:
        while client.get("/readyz").status_code != 200:
            time.sleep(0.5)
        for n in sizes:
            rng = np.random.default_rng(1000 * n)  # designs.py's paths for seed 0
            paths = [smooth_path(rng, n) for _ in range(problems + 1)]
            for i, path in enumerate(paths[:-1]):
                body = {"path": {"points_m": path}, "tentacle": {"n_segments": n},
                        "solver": {"seed": 0}}
                one = {**body, "solver": {"starts": 1, "seed": 0}, "compare_baseline": False}
                for kind, b in (("one", one), ("default", body)):
                    r = client.post("/v1/designs", json=b)
                    r.raise_for_status()
                    design_id = r.json()["id"]
                    full = client.get(f"/v1/designs/{design_id}?include=history")
                    records.append({"n": n, "path": i, "kind": kind, "status": r.status_code,
                                    "served": mask(r.text), "stored": mask(full.text)})
                    print(f"n = {n} path {i} {kind}: {r.status_code}", flush=True)
    with open(out, "w", encoding="utf-8") as f:
        json.dump(records, f)


def compare(a: str, b: str) -> int:
    with open(a, encoding="utf-8") as f:
        ra = json.load(f)
    with open(b, encoding="utf-8") as f:
        rb = json.load(f)
    if len(ra) != len(rb):
        print(f"{len(ra)} responses against {len(rb)}")
        return 1
    bad = 0
    for x, y in zip(ra, rb, strict=True):
        for part in ("status", "served", "stored"):
            if x[part] != y[part]:
                bad += 1
                sx, sy = str(x[part]), str(y[part])
                where = next((i for i, (p, q) in enumerate(zip(sx, sy, strict=False))
                              if p != q), None)
                context = str(x[part])[max(0, (where or 0) - 80):(where or 0) + 80]
                print(f"n = {x['n']} path {x['path']} {x['kind']} {part}: differ at {where}:"
                      f" ...{context}...")
    print(f"{len(ra)} responses, {bad} parts differ")
    return 1 if bad else 0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", nargs="?")
    ap.add_argument("--compare", nargs=2, metavar=("A", "B"))
    ap.add_argument("--sizes", type=int, nargs="+", default=[4, 6, 8])
    ap.add_argument("--problems", type=int, default=8)
    args = ap.parse_args()
    if args.compare:
        sys.exit(compare(*args.compare))
    if not args.out:
        ap.error("give OUT.json, or --compare A B")
    collect(args.out, args.sizes, args.problems)


if __name__ == "__main__":
    main()
