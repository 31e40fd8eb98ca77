"""Cost of the sourced field load (solvers/fieldload.py) per evaluation, and of an insertion.

    python benchmarks/field_load.py [--repeats 300] [--links 1,4]

For the built-in eight-coil system and dual-magnet pair, in the plane and in 3-D, on a
4-segment tentacle with 1 and 4 links per segment: the median time [us] of one
``PlanarFieldLoad.evaluate`` / ``SpatialFieldLoad.evaluate`` (energy, gradient and dense
Hessian, the call a Newton step makes), of the source's own ``at`` at the same link centres
(with curvature: the field evaluation inside it, the peer the ratio is taken to), and of a
whole forward insertion in that source's field (``forward.insert(source=)``, median of a few).
Timings on a shared machine are noisy: compare ``load/at`` ratios, or the same script run on
two trees back to back.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from solvers import actuators
from solvers.chain import Chain
from solvers.fieldload import PlanarFieldLoad, SpatialFieldLoad
from solvers.forward import insert
from solvers.model import Environment, Tentacle
from solvers.spatial import SpatialChain, SpatialEnvironment, so3_exp


def _median_us(fn, repeats: int) -> float:
    fn()  # compile / warm
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return 1e6 * statistics.median(out)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=300)
    ap.add_argument("--links", default="1,4")
    args = ap.parse_args()
    srcs = actuators.builtin()
    home = actuators.home_commands()
    rng = np.random.default_rng(0)
    cmds = {
        "eight_coil": rng.uniform(-6.0, 6.0, size=8),
        "dual_magnet": home["dual_magnet"],
    }
    print(
        f"{'source':<12} {'dim':>3} {'N':>3} {'load us':>9} {'at us':>8} {'load/at':>8} "
        f"{'insert ms':>10}"
    )
    for name, cmd in cmds.items():
        src = srcs[name][1]
        for dim in (2, 3):
            for L in (int(x) for x in args.links.split(",")):
                t = Tentacle(n_segments=4, links_per_segment=L)
                C = t.moment_magnitude
                mu = np.array([[0.0, -C], [C, 0.0], [0.0, C], [C, 0.0]])
                if dim == 2:
                    env = Environment()
                    chain = Chain(t, env, 4 * t.segment_length)
                    theta = 0.2 * rng.normal(size=chain.n_links)
                    d, p = chain.kinematics(theta)
                    load = PlanarFieldLoad(chain, mu, src, cmd)
                    _, centre = load._moments_centres(theta, d, p)
                    pts = np.column_stack([centre, np.zeros(len(centre))])

                    def ev(load=load, theta=theta, d=d, p=p):
                        return load.evaluate(theta, d, p)
                else:
                    env = SpatialEnvironment()
                    mu = np.column_stack([mu, np.zeros(4)])
                    chain = SpatialChain(t, env, 4 * t.segment_length)
                    R = np.array([so3_exp(0.2 * rng.normal(size=3)) for _ in range(chain.n_links)])
                    load = SpatialFieldLoad(chain, mu, src, cmd)
                    pts = load._moments_centres(R)[1]

                    def ev(load=load, R=R):
                        return load.evaluate(R)

                t_load = _median_us(ev, args.repeats)
                t_at = _median_us(
                    lambda s=src, c=cmd, x=pts: s.at(c, x, curvature=True), args.repeats
                )
                steps = (
                    np.array([cmd * (k + 1) / 4 for k in range(4)])
                    if name == "eight_coil"
                    else (np.array([cmd] * 4))
                )
                t_ins = 1e-3 * _median_us(
                    lambda t=t, e=env, m=mu, st=steps, s=src: insert(t, e, m, st, source=s), 3
                )
                print(
                    f"{name:<12} {dim:>3} {chain.n_links:>3} {t_load:>9.1f} {t_at:>8.1f} "
                    f"{t_load / t_at:>8.2f} {t_ins:>10.1f}"
                )


if __name__ == "__main__":
    main()
