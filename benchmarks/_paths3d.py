"""3-D benchmark paths and the independent 3-D judge (benchmarks/designs3d.py).

The judge is this module's own quasi-static 3-D insertion, built on nothing but
``solvers.spatial.equilibrium`` (Newton on the 3-D chain): DESIGN.md sections 2 and 8's
rules written out again, independently of the library's forward insertion, so that a
design is worth what *this* re-simulation of its inputs reaches, not what its engine
claims. Step k: the outside length grows from (k-1) dl to k dl in pieces (the emerging
material straight along e_ins at the insertion point, the links outside carried distally)
under the previous field B(k-1) (B(0) = 0), each piece relaxed from the last state; then
the field moves linearly from B(k-1) to B(k) in ramp steps, each relaxed from the last. A
piece or a ramp step is accepted when the relaxed chain converged on a positive definite
Hessian, its descent did not have to leave a saddle on the way (the last state, at the new
length or field, is no longer a minimum: the tracked branch lost its stability, at a fold
or at a bifurcation such as out of the plane, where the shape leaves the branch smoothly and
a small step would otherwise pass for a fast but continuous swing; DESIGN.md section 8
counts both as a snap-through) and no link turned by more than ``tol`` [rad]; otherwise it
is halved; when the finest piece (dl / 2^16) or ramp step (2^-16) still fails, the tracked
branch is lost: the step *snaps through* (the chain goes to the minimum descent finds,
leaving a saddle along its softest mode). No predictor: every step is a plain relaxation,
which makes the judge slower than the library but keeps it simple and strict.

Paths (all from the insertion point at the origin, e_ins = (0, -1, 0), metres, as a
planning tool would send them: a smooth curve sampled 50 points per segment):

* ``known_design`` / ``design_path``: a path made by a design, so that a near-exact design
  is known: random magnetisations on the sphere, the last field raised along a random
  direction until the last shape turns 4-12 degrees at its most bent segment joint (that
  shape is the path), the earlier fields the least-squares fields that put each step on the
  path, then everything refitted together (kept where the judge finds it admissible and
  nearer). Its error is what the judge measures.
* ``helix_path``: constant curvature and torsion.
* ``lumen_case``: a known-design path as a lumen centreline (radius 3 mm) with a sphere
  inside it beside the path, placed so that the known design clears it by 0.3 mm.
* planar paths: benchmarks/_paths.py's smooth planar paths, sent with z = 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.optimize import least_squares

from solvers.model import StiffnessRule, Tentacle
from solvers.path import chord_walk
from solvers.spatial import SpatialChain, SpatialEnvironment, equilibrium, so3_log

SEGMENT = 0.014  # [m]
ENV = SpatialEnvironment()  # the 3-D defaults: e_ins (0, -1, 0), gravity (0, -9.81, 0)
# the finest push piece (dl / 2^16) and ramp step (2^-16 of the ramp): a fast but continuous
# swing (a stable branch that turns a link by a radian within a few per cent of a ramp,
# near a fold) must be resolved there, so that only a lost branch (a jump, or a descent that
# had to leave a saddle: a bifurcation) counts as a snap-through
FINEST = 16


def model(n: int) -> Tentacle:
    """The request's default chain: 2 links per segment, consistent springs, nu = 0.5."""
    return Tentacle(n_segments=n, links_per_segment=2, stiffness_rule=StiffnessRule.CONSISTENT)


def unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


# ---------------------------------------------------------------------------- obstacles
@dataclass(frozen=True)
class Sphere:
    center: np.ndarray  # (3,) [m]
    radius: float  # [m]

    def wire(self) -> dict:
        return {"center_m": [float(x) for x in self.center], "radius_m": self.radius}

    def clearance(self, p: np.ndarray, r: float) -> float:
        """Surface-to-surface clearance [m] of the capsule chain p (N+1, 3), radius r."""
        return float(np.min(segment_point_distance(p[:-1], p[1:], self.center))) - self.radius - r


@dataclass(frozen=True)
class Lumen:
    centerline: np.ndarray  # (M, 3) [m]
    radius: float  # [m]

    def wire(self) -> dict:
        return {"lumen": {"centerline_m": self.centerline.tolist(), "radius_m": self.radius}}

    def clearance(self, p: np.ndarray, r: float) -> float:
        """R - r - the largest distance of the chain from the centreline (each link sampled
        at 9 points: the distance to a smooth centreline varies slowly along a link)."""
        w = np.linspace(0.0, 1.0, 9)
        pts = (p[:-1, None, :] * (1 - w)[None, :, None] + p[1:, None, :] * w[None, :, None])
        pts = pts.reshape(-1, 3)
        c = self.centerline
        d = np.min(np.stack([segment_point_distance(c[i], c[i + 1], pts)
                             for i in range(len(c) - 1)]), axis=0)
        return self.radius - r - float(np.max(d))


def segment_point_distance(a: np.ndarray, b: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Distance of points to segments [a, b] (broadcast)."""
    ab = b - a
    t = np.clip(np.sum((x - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-300), 0.0, 1.0)
    return np.linalg.norm(x - (a + t[..., None] * ab), axis=-1)


# ------------------------------------------------------------------------------- judge
@dataclass
class Step:
    points: np.ndarray  # (N+1, 3) [m]
    R: np.ndarray  # (N, 3, 3)
    phi: np.ndarray  # (N, 3) [rad]
    stable: bool
    converged: bool
    snapped: bool


class Budget(Exception):
    """The judge's relaxation budget ran out (a design it cannot follow)."""


class Judge3D:
    """The independent quasi-static 3-D insertion (module docstring)."""

    def __init__(self, tentacle: Tentacle, env: SpatialEnvironment = ENV, *, tol: float = 0.05,
                 pieces: int = 16, max_solves: int = 40_000) -> None:
        self.t, self.env, self.tol, self.pieces = tentacle, env, tol, pieces
        self.max_solves = max_solves
        self._chains: dict[float, SpatialChain] = {}

    def chain(self, length: float) -> SpatialChain:
        key = round(length, 12)
        if key not in self._chains:
            self._chains[key] = SpatialChain(self.t, self.env, length)
        return self._chains[key]

    def _solve(self, chain, phi0, mu, B):
        self.solves += 1
        if self.solves > self.max_solves:
            raise Budget(f"more than {self.max_solves} relaxations")
        return equilibrium(chain, phi0, mu, B)

    def _escape(self, chain, eq, mu, B):
        """From a saddle, descend along its softest mode (both ways; the lower minimum)."""
        _, v = eq.hessian.lowest()
        v = v / float(np.max(np.abs(v)))
        trials = [self._solve(chain, chain.joint_rotations(chain.retract(eq.R, s * 0.05 * v)),
                              mu, B) for s in (1.0, -1.0)]
        return max(trials, key=lambda e: (e.positive_definite, -e.energy))

    @staticmethod
    def _turn(Ra: np.ndarray, Rb: np.ndarray) -> float:
        if len(Ra) == 0:
            return 0.0
        return float(np.max(np.linalg.norm(so3_log(np.swapaxes(Ra, 1, 2) @ Rb), axis=1)))

    def _ok(self, eq, R_before) -> bool:
        return (eq.converged and eq.positive_definite and not eq.escaped_saddle
                and self._turn(R_before, eq.R) <= self.tol)

    def insert(self, mu: np.ndarray, fields: np.ndarray) -> list[Step]:
        """The shapes reached at steps 1..n: mu (n, 3) [A m^2] body frame (row 0 the tip
        segment), fields (n, 3) [T] world (row k-1 at step k)."""
        mu = np.asarray(mu, dtype=float)
        fields = np.asarray(fields, dtype=float)
        self.solves = 0
        dl = self.t.segment_length
        phi = np.zeros((0, 3))
        R = np.zeros((0, 3, 3))
        B_prev = np.zeros(3)
        out: list[Step] = []
        for k in range(1, self.t.n_segments + 1):
            snapped = False
            # push-out under the previous field
            ell, end = (k - 1) * dl, k * dl
            piece = max(dl / self.pieces, self.t.link_length)
            finest = dl / 2**FINEST
            eq = None
            while ell < end - 1e-12 * dl:
                piece = min(piece, end - ell)
                target = end if end - (ell + piece) < 1e-3 * finest else ell + piece
                chain = self.chain(target)
                new = chain.n_links - len(phi)
                trial = self._solve(chain, np.concatenate([np.zeros((new, 3)), phi]), mu, B_prev)
                if self._ok_carried(trial, R, new):
                    eq, ell, piece = trial, target, piece * 2.0
                elif piece > finest * 1.0001:
                    piece *= 0.5
                    continue
                else:
                    snapped = True
                    if not trial.positive_definite:
                        trial = self._escape(chain, trial, mu, B_prev)
                    eq, ell, piece = trial, target, dl
                phi, R = eq.phi, eq.R
            chain = self.chain(end)
            # the field ramp B(k-1) -> B(k)
            dB = fields[k - 1] - B_prev
            s, ds = 0.0, 1.0
            while s < 1.0 - 1e-12 and np.any(dB):
                ds = min(ds, 1.0 - s)
                B = B_prev + (s + ds) * dB
                trial = self._solve(chain, phi, mu, B)
                if self._ok(trial, R):
                    eq, s, ds = trial, s + ds, min(2.0 * ds, 1.0)
                elif ds > 2.0**-FINEST * 1.0001:
                    ds *= 0.5
                    continue
                else:
                    snapped = True
                    if not trial.positive_definite:
                        trial = self._escape(chain, trial, mu, B)
                    eq, s, ds = trial, s + ds, 1.0
                phi, R = eq.phi, eq.R
            _, p = chain.kinematics(eq.R)
            out.append(Step(p, eq.R, eq.phi, eq.positive_definite, eq.converged, snapped))
            B_prev = fields[k - 1]
        return out

    def _ok_carried(self, eq, R_before, new: int) -> bool:
        """A push piece: the links already outside (carried distally by ``new``) stayed."""
        return (eq.converged and eq.positive_definite and not eq.escaped_saddle
                and self._turn(R_before, eq.R[new:]) <= self.tol)


# ----------------------------------------------------------------------------- metrics
@dataclass
class Judged:
    rms: float  # [m] full-shape RMS over every step's link centres (3-D distance)
    tip_rms: float  # [m]
    final_tip: float  # [m]
    unstable: int  # steps whose reached shape is not a stable equilibrium (or did not converge)
    snaps: int  # steps that snapped through
    within: bool  # every |B| <= B_max
    clearance: float  # [m] smallest clearance over every step (inf without obstacles)
    margin: float  # [m] the clearance asked for
    steps: list[Step]

    @property
    def admissible(self) -> bool:
        return (self.unstable == 0 and self.snaps == 0 and self.within
                and self.clearance >= self.margin * (1 - 1e-3))

    @property
    def key(self) -> tuple[int, float]:
        return (0 if self.admissible else 1, self.rms)


def desired_joints(points, tentacle: Tentacle) -> np.ndarray:
    """The desired chain's joints (n L + 1, 3): chords of one link length along the path."""
    P = np.asarray(points, dtype=float)
    J = chord_walk(P, tentacle.link_length, tentacle.n_links)
    if len(J) != tentacle.n_links + 1:
        raise ValueError(f"the path holds {len(J) - 1} chords, {tentacle.n_links} needed")
    return J


def judge(judge3d: Judge3D, desired: np.ndarray, mu, B, max_field: float,
          obstacles=(), margin: float = 0.0) -> Judged:
    """Forward-simulate (mu, B) with the independent insertion and measure it against the
    desired joints (desired_joints)."""
    t = judge3d.t
    L = t.links_per_segment
    try:
        steps = judge3d.insert(mu, B)
    except Budget:
        return Judged(math.inf, math.inf, math.inf, t.n_segments, 0, False, -math.inf, margin,
                      [])
    dc, dt = [], []
    for k, st in enumerate(steps, start=1):
        d = desired[: k * L + 1]
        dc.append(0.5 * (st.points[:-1] + st.points[1:]) - 0.5 * (d[:-1] + d[1:]))
        dt.append(st.points[-1] - d[-1])
    dc = np.concatenate(dc)
    dt = np.asarray(dt)
    clear = min((o.clearance(st.points, t.radius) for o in obstacles for st in steps),
                default=math.inf)
    within = bool(np.all(np.linalg.norm(np.asarray(B), axis=1) <= max_field * (1 + 1e-9)))
    return Judged(
        rms=float(np.sqrt(np.mean(np.sum(dc**2, 1)))),
        tip_rms=float(np.sqrt(np.mean(np.sum(dt**2, 1)))),
        final_tip=float(np.linalg.norm(dt[-1])),
        unstable=sum(not (s.stable and s.converged) for s in steps),
        snaps=sum(s.snapped for s in steps),
        within=within,
        clearance=clear,
        margin=margin,
        steps=steps,
    )


# ------------------------------------------------------------------------------- paths
def sampled(joints: np.ndarray, per_segment: int = 50, extend: float = 0.01) -> list[list[float]]:
    """A smooth curve through the joints (cubic spline in arclength), 50 points per segment,
    continued straight on by ``extend`` of its length (a planning tool's centreline)."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(joints, axis=0), axis=1))])
    # the straight start: the curve leaves the insertion point along e_ins
    cs = CubicSpline(s, joints, bc_type=((1, ENV.e_ins), "not-a-knot"))
    total = s[-1]
    m = round(per_segment * total / SEGMENT)
    u = np.linspace(0.0, total, m + 1)
    P = cs(u)
    tangent = unit(cs(total, 1))
    extra = P[-1] + tangent * total * extend
    P = np.vstack([P, extra])
    P[0] = 0.0
    return P.round(10).tolist()


def _step_shape(t: Tentacle, k: int, mu: np.ndarray, B: np.ndarray, phi0: np.ndarray):
    chain = SpatialChain.at_step(t, ENV, k)
    eq = equilibrium(chain, phi0, mu, B)
    _, p = chain.kinematics(eq.R)
    return eq, p


def _shapes(t: Tentacle, mu: np.ndarray, B: np.ndarray, phis: list[np.ndarray]):
    """Each step's static equilibrium (warm-started from phis, updated in place)."""
    out = []
    for k in range(1, t.n_segments + 1):
        e, p = _step_shape(t, k, mu, B[k - 1], phis[k - 1])
        if e.converged and e.positive_definite:
            phis[k - 1] = e.phi
        out.append(p)
    return out


def segment_bends(points: np.ndarray, t: Tentacle) -> np.ndarray:
    """The turn [rad] from one segment's chord to the next (from e_ins for the first)."""
    ends = points[:: t.links_per_segment]
    d = unit(np.diff(ends, axis=0))
    prev = np.vstack([ENV.e_ins, d[:-1]])
    return np.arccos(np.clip(np.sum(prev * d, 1), -1.0, 1.0))


def known_design(rng: np.random.Generator, n: int, max_field: float = 0.02,
                 bend_deg: tuple[float, float] = (4.0, 12.0)):
    """(mu, B) of a design whose last shape is a smooth out-of-plane path it nearly follows.

    mu: random directions on the sphere (|mu_s| = C). B(n): a random direction, its
    magnitude raised (by continuation from zero) until the last step's shape turns by a
    random 4-12 degrees at its most bent segment joint; that shape is the path
    (``design_path``). Each earlier field B(k): the least-squares field that puts the step-k
    shape on the path's first k segments (``|B| <= max_field``); then every magnetisation
    and field refitted together to the path (``polish``) where the judge finds that
    admissible and nearer. A near miss (DESIGN.md section 8:
    exact 3-D designs are not generic): how near is for the judge to say.
    """
    t = model(n)
    L = t.links_per_segment
    mu = t.moment_magnitude * unit(rng.normal(size=(n, 3)))
    direction = unit(rng.normal(size=3))
    goal = math.radians(rng.uniform(*bend_deg))
    chain = SpatialChain.at_step(t, ENV, n)
    phi = np.zeros((chain.n_links, 3))
    Bn = None
    for mag in np.arange(1, 161) * max_field / 160:
        eq = equilibrium(chain, phi, mu, mag * direction)
        if not (eq.converged and eq.positive_definite):
            break
        phi = eq.phi
        _, p = chain.kinematics(eq.R)
        Bn = mag * direction
        if segment_bends(p, t).max() >= goal:
            break
    B = np.tile(Bn, (n, 1))
    desired = desired_joints(design_path(t, mu, B), t)
    for k in range(n - 1, 0, -1):
        d = desired[: k * L + 1]
        state = {"phi": np.zeros((k * L, 3))}

        def residual(x, state=state, k=k, d=d):
            e, pp = _step_shape(t, k, mu, x * 1e-3, state["phi"])
            if e.converged and e.positive_definite:
                state["phi"] = e.phi
            over = max(0.0, float(np.linalg.norm(x)) - max_field * 1e3)
            return np.concatenate([(0.5 * (pp[1:] + pp[:-1] - d[1:] - d[:-1])).ravel() * 1e3,
                                   [10.0 * over]])

        sol = least_squares(residual, B[k] * 1e3, xtol=1e-12, ftol=1e-12, max_nfev=200)
        B[k - 1] = sol.x * 1e-3
        B[k - 1] *= min(1.0, max_field / float(np.linalg.norm(B[k - 1])))
    # the refit is static (no insertion history): kept only where the judge's insertion of
    # it is admissible and nearer
    mu2, B2 = polish(t, desired, mu, B, max_field)
    j = Judge3D(t)
    return min([(mu, B), (mu2, B2)],
               key=lambda d: judge(j, desired, d[0], d[1], max_field).key)


def polish(t: Tentacle, desired: np.ndarray, mu: np.ndarray, B: np.ndarray, max_field: float,
           max_nfev: int = 30):
    """Every magnetisation direction and field refitted together by least squares on every
    step's static shape against the desired joints (from the given design)."""
    n, C = t.n_segments, t.moment_magnitude
    phis = [np.zeros((k * t.links_per_segment, 3)) for k in range(1, n + 1)]

    def unpack(x):
        return C * unit(x[: 3 * n].reshape(-1, 3)), x[3 * n:].reshape(-1, 3) * 1e-3

    def residual(x):
        m, b = unpack(x)
        r = [0.5 * (p[1:] + p[:-1] - desired[1 : len(p)] - desired[: len(p) - 1]).ravel() * 1e3
             for p in _shapes(t, m, b, phis)]
        over = np.maximum(0.0, np.linalg.norm(b, axis=1) / max_field - 1.0)
        return np.concatenate([*r, np.linalg.norm(x[: 3 * n].reshape(-1, 3), axis=1) - 1.0,
                               10.0 * over])

    sol = least_squares(residual, np.concatenate([(mu / C).ravel(), (B * 1e3).ravel()]),
                        xtol=1e-12, ftol=1e-12, max_nfev=max_nfev)
    mu2, B2 = unpack(sol.x)
    B2 *= np.minimum(1.0, max_field / np.linalg.norm(B2, axis=1))[:, None]
    return mu2, B2


def design_path(t: Tentacle, mu: np.ndarray, B: np.ndarray) -> list[list[float]]:
    """The path a design makes: its last step's static shape (reached from straight by
    ramping the field in), as a sampled smooth curve."""
    chain = SpatialChain.at_step(t, ENV, t.n_segments)
    phi = np.zeros((chain.n_links, 3))
    for w in np.linspace(0.05, 1.0, 20):
        phi = equilibrium(chain, phi, mu, w * B[-1]).phi
    _, p = chain.kinematics(chain.orientations(phi))
    return sampled(p)


def helix_path(n: int, bend_deg: float, twist_ratio: float, ramp: float = 0.5):
    """A helix-like curve of n segments: curvature bend_deg per segment (ramped in over the
    first ``ramp`` segment), torsion twist_ratio * curvature; leaves the origin along e_ins
    with its first normal along +x."""
    kappa = math.radians(bend_deg) / SEGMENT
    tau = twist_ratio * kappa
    ds = SEGMENT / 400
    T, N, Bn = ENV.e_ins.copy(), np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
    Bn = np.cross(T, N)
    x = np.zeros(3)
    pts = [x.copy()]
    m = round(n * SEGMENT * 1.01 / ds)
    for i in range(m):
        s = (i + 0.5) * ds
        w = min(1.0, s / (ramp * SEGMENT))
        k_, t_ = kappa * w, tau * w
        # one Frenet-Serret step as a rotation of the frame about the Darboux vector
        omega = t_ * T + k_ * Bn
        ang = float(np.linalg.norm(omega)) * ds
        if ang > 0:
            a = omega / np.linalg.norm(omega)

            def rot(v, a=a, ang=ang):
                return (v * math.cos(ang) + np.cross(a, v) * math.sin(ang)
                        + a * (a @ v) * (1 - math.cos(ang)))

            T_new = rot(T)
        else:
            T_new = T
        x = x + 0.5 * (T + T_new) * ds
        if ang > 0:
            N, Bn = rot(N), rot(Bn)
        T = T_new
        pts.append(x.copy())
    P = np.asarray(pts)
    return P[:: 8].round(10).tolist()  # 50 points per segment


def lumen_case(rng: np.random.Generator, n: int, lumen_radius: float = 0.003,
               sphere_radius: float = 0.00075, known_clearance: float = 0.0003,
               max_field: float = 0.02):
    """(path, obstacles (Lumen, Sphere), mu, B): a known-design path as the centreline of a
    lumen, with a sphere inside it beside the path at 55 % of its length, moved out from the
    path until the known design (judged by Judge3D) clears it by ``known_clearance``. A
    known design that is not admissible or does not clear the lumen wall by as much is
    drawn again (up to 10 times): a design that clear must exist."""
    t = model(n)
    for _ in range(10):
        mu, B = known_design(rng, n, max_field)
        path = design_path(t, mu, B)
        P = np.asarray(path)
        lumen = Lumen(P[::10].copy(), lumen_radius)
        jd = judge(Judge3D(t), desired_joints(path, t), mu, B, max_field, (lumen,))
        if jd.admissible and jd.clearance >= known_clearance:
            break
    steps = jd.steps
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
    i = int(np.searchsorted(s, 0.55 * n * SEGMENT))
    tangent = unit(P[i + 1] - P[i - 1])
    side = unit(np.cross(tangent, unit(rng.normal(size=3))))

    def clear(d):
        sph = Sphere(P[i] + d * side, sphere_radius)
        return min(sph.clearance(st.points, t.radius) for st in steps)

    lo, hi = 0.0, lumen_radius  # clear(lo) < target < clear(hi)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if clear(mid) < known_clearance else (lo, mid)
    sphere = Sphere(P[i] + hi * side, sphere_radius)
    return path, (lumen, sphere), mu, B
