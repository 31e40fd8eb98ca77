"""Robust design: the reached-shape phase optimised for a set of sampled tentacles (planar
and 3-D).

The design's reached-shape residual (``residuals.ReachedShapeResidual``) is evaluated for
the nominal tentacle and for S sampled ones (``SCENARIOS`` fixed draws of the request's
tolerances, from a seed other than the report's), and the SCP minimises the mean of their
squared residuals, with every member's reached shapes kept stable and clear (the worst
member's LMI and clearance rows per step). Each member's moments and fields are linear in
the design's (a per-segment scale-rotation, a per-step factor: ``member_map``) and its
Young's modulus is its own tentacle's, so the stacked Jacobian is exact (Gauss-Newton on
the true sampled residuals) and keeps the per-step block structure the compiled subproblem
factorises: no new subproblem shape, no change to the nominal phases.

Why not the first-order approach (a variance term sum_p var_p ||dr/dp||^2 with dr/dp held
linear in the step, and constraint rows tightened by their first-order worst case): it was
built and measured first (docs/robustness.md). Holding the sensitivities at the iterate, the
model cannot see that moving away from a knife edge is what shrinks them; its accepted steps
made the true variance term grow twenty-fold, and the tightened rows asked for decreases the
merit could not register (the run stalled at its start). The scenario set sees the
sensitivities' change through the members' own Jacobians.

The objective is the mean over the set; a CVaR of its worst share (``tail``) is an option,
measured worse than the mean on the benchmark's robust-already scenarios (docs/robustness.md:
9 members estimate a tail poorly, and the max-type objective moves one member at a time).
In 3-D a member's magnetisation error is a rotation fixed in the body frame, taken about an
axis perpendicular to the moment the phase starts from (``member_map``), so that members
stay linear in the design.

Clearance first (``clearance_first``, chosen when more than ``CONTACT_SHARE`` of the
nominal design's samples touch an obstacle): the merit counts every member's clearance
violation, not the worst member's, and each step's clearance rows are the nominal
tentacle's nearest pairs and one row per sampled member summing its violated pairs' rows,
so that the model sees every member it pushes into a wall.

The result is judged afterwards by the sampled report (``robustness.robustness_report``,
on the report's own draws), with robust selection's pick among the design's other
candidates (``selection_pick``), and the best by ``verdict_key`` replaces the nominal
design.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from .assessment import assess
from .design import _STATUS, bad_steps, model_name, step_faults
from .errors import ProblemError
from .metrics import compute_metrics, paper_residual
from .model import Environment, Tentacle
from .path import obstacle_clearances
from .problem import DesignOptions, DesignProblem, FloatArray, design_warnings
from .residuals import CLEARANCE_BUFFER, Context, Evaluation, ReachedShapeResidual
from .result import Candidate, DesignResult
from .robustness import (
    GiveUp,
    Perturbation,
    RobustnessReport,
    Sampled,
    SampleOutcome,
    Tolerances,
    _report,
    _sampled,
    _verdict,
    draw_perturbations,
    perpendicular_basis,
    robust_key,
    robust_selection,
)
from .scp import SCPOptions, SCPOutcome, run_scp
from .spatial import SpatialEnvironment, hat

_MEMO = 64  # combined evaluations whose members are remembered (least recently used out)
SCENARIOS = 8  # sampled tentacles the robust phase optimises for (plus the nominal one)
SCENARIO_SEED_OFFSET = 7919  # the phase's draws are not the report's (an honest check)
# clearance first when more sampled tentacles of the nominal design touch a wall than the
# issue's 95 % admissible target leaves room for
CONTACT_SHARE = 0.05
MEMBER_ROWS = 32  # clearance first: nearest pairs per step each member linearises
NOMINAL_ROWS = 2  # clearance first: rows per step kept for the nominal tentacle's nearest pairs


def member_map(ctx: Context, member_ctx: Context, pert: Perturbation | None,
               anchor: FloatArray | None = None) -> FloatArray:
    """T (p, p): the member's scaled x is T x. Linear: per segment a scale-rotation of mu_s,
    per step a factor on B_k (``Perturbation``); the identity for the nominal member.

    In 3-D the sampled rotation turns mu_s about an axis perpendicular to it, which is not
    linear in mu_s: here each segment's rotation is the matrix of that axis and angle taken
    perpendicular to ``anchor[s]`` (the moments the phase starts from, (n, 3)), and held
    fixed in the body frame as the design moves (a jig that turns the magnet by a fixed
    rotation). At the anchor it is the report's sampled moment exactly.
    """
    p = ctx.p
    if pert is None:
        return np.eye(p)
    if ctx.dim == 3:
        if anchor is None:
            raise ProblemError("a 3-D scenario set needs the moments it starts from")
        R = np.stack([_rotation(a, c, phi) for a, c, phi in
                      zip(pert.rotation, np.asarray(anchor, dtype=np.float64),
                          pert.axis_phase, strict=True)])
    T = np.zeros((p, p))
    for i in range(p):
        e = np.zeros(p)
        e[i] = 1.0
        mu, B = ctx.unpack(e)
        if ctx.dim == 3:
            m = np.einsum("sij,sj->si", R, mu) * pert.remanence_factor[:, None]
        else:
            m = pert.magnetization(mu)
        T[:, i] = member_ctx.pack(m, pert.fields(B))
    return T


def _rotation(angle: float, m: FloatArray, axis_phase: float) -> FloatArray:
    """The rotation (3, 3) by ``angle`` [rad] about ``cos(phi) e1 + sin(phi) e2``, (e1, e2)
    ``perpendicular_basis(m)`` (Rodrigues; robustness.rotate_moments turns m alike)."""
    if float(np.linalg.norm(m)) == 0.0:
        return np.eye(3)
    e1, e2 = perpendicular_basis(m)
    k = math.cos(axis_phase) * e1 + math.sin(axis_phase) * e2
    K = hat(k)
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)


class _ClearanceFirstMember(ReachedShapeResidual):
    """A clearance-first member's residual whose linearisation fills only the clearance rows
    ``ScenarioSetResidual.clearance_rows`` reads of it (planar), the rest left unread.

    Of a member's rows (its ``clearance_rows`` nearest pairs, nearest first) that method
    reads, for the nominal tentacle (``nominal_rows`` set), the ``nominal_rows`` smallest;
    for a sampled one, the rows whose margin g < 0 (a prefix: g is the clearance less a
    constant over dl, monotone in the order the pairs are sorted by) or, with none, the
    argmin of g. Rows past that prefix are filled with g = +inf and no gradient: they sort
    after every row read and are never negative, so the method picks the same pairs with
    the same G and g and the model is bit-identical; rows past the chain's pairs keep the
    unused-row value g = 1 they always had. Each row costs a nearest-pair geometry in
    Python (``path.nearest_pairs``); with 8 links and 4 circles every member linearised
    32 of them per step and read one or two.
    """

    def __init__(self, ctx: Context, nominal_rows: int | None) -> None:
        super().__init__(ctx)
        self.nominal_rows = nominal_rows

    def _clearance_rows(self, points: FloatArray, col: FloatArray, dth: FloatArray,
                        count: int | None = None) -> tuple[FloatArray, FloatArray]:
        ctx = self.ctx
        if ctx.dim == 3 or not ctx.obstacles or count is not None:
            # 3-D pairs are ordered by their own distances (path._spatial_terms)
            return super()._clearance_rows(points, col, dth, count)
        dist = np.sort(obstacle_clearances(points, ctx.tentacle.radius, ctx.obstacles),
                       axis=None, kind="stable")[:ctx.clearance_rows]
        if self.nominal_rows is not None:
            need = self.nominal_rows
        else:
            # the same arithmetic as the rows' g (residuals._clearance_rows)
            g = (dist - ctx.min_clearance - CLEARANCE_BUFFER) / ctx.tentacle.segment_length
            need = max(1, int(np.count_nonzero(g < 0.0)))
        G, g = super()._clearance_rows(points, col, dth, count=need)
        g[need:len(dist)] = np.inf
        return G, g


class ScenarioSetResidual:
    """The reached-shape residual of a set of tentacles: the nominal one and S sampled ones
    (fixed draws, common to every iteration), stacked step by step and scaled by
    1/sqrt(S + 1), so that ||r||^2 is the mean over the set of the nominal residual's
    ||r_j||^2 (the mean square full-shape error, up to the residual's scale).

    Member j sees the scaled design T_j x (``member_map``) on its own tentacle (its Young's
    modulus), so its rows' Jacobian is J_j(T_j x) T_j. The margins are the worst member's
    per step and the stability LMI and clearance rows are those of the worst member per
    step (re-chosen at each linearisation), so the compiled subproblem keeps its shape.
    The clearance violation is the worst member's; with ``clearance_first`` it is the sum
    of every member's, and the clearance rows are pooled from every member
    (``clearance_rows``).
    """

    def __init__(self, ctx: Context, perturbations: tuple[Perturbation, ...], *,
                 tail: float | None = None, blend: float = 1.0,
                 anchor: FloatArray | None = None, clearance_first: bool = False) -> None:
        self.ctx = ctx
        self.clearance_first = clearance_first
        # clearance first, each member linearises more of its nearest pairs than the
        # subproblem has rows: its violated ones are summed into one row (clearance_rows)
        rows = max(ctx.clearance_rows, MEMBER_ROWS) if clearance_first and ctx.obstacles \
            else ctx.clearance_rows
        own = replace_context(ctx, ctx.tentacle, clearance_rows=rows)

        def member(c: Context, nominal_rows: int | None) -> ReachedShapeResidual:
            return _ClearanceFirstMember(c, nominal_rows) if clearance_first \
                else ReachedShapeResidual(c)

        self.members: list[tuple[ReachedShapeResidual, FloatArray]] = [
            (member(own, min(NOMINAL_ROWS, ctx.clearance_rows)), np.eye(ctx.p))
        ]
        for pert in perturbations:
            mctx = replace_context(ctx, pert.tentacle(ctx.tentacle), clearance_rows=rows)
            self.members.append((member(mctx, None), member_map(ctx, mctx, pert, anchor)))
        if tail is not None and not 0.0 < tail <= 1.0:
            raise ProblemError(f"the CVaR tail must be in (0, 1], got {tail!r}")
        if not 0.0 <= blend <= 1.0:
            raise ProblemError(f"the CVaR blend must be in [0, 1], got {blend!r}")
        self.tail = tail
        self.blend = blend if tail is not None else 0.0
        self._memo: dict[int, tuple[Evaluation, list[Evaluation]]] = {}

    @property
    def nominal_residual(self) -> ReachedShapeResidual:
        return self.members[0][0]

    def parts(self, ev: Evaluation) -> list[Evaluation]:
        """The members' evaluations behind a combined one."""
        got = self._memo.pop(id(ev), None)
        if got is None or got[0] is not ev:
            raise ProblemError("an evaluation this scenario set did not make")
        self._memo[id(ev)] = got  # the most recently used: the loop's current point stays
        return got[1]

    def weights(self, evs: list[Evaluation]) -> FloatArray:
        """Each member's weight in ||r||^2 = sum_j w_j ||r_j||^2 (they sum to 1).

        The mean: 1 / m each. With a CVaR ``tail`` beta: (1 - blend) / m + blend w_cvar, w_cvar
        the maximiser of sum_j w_j ||r_j||^2 over 0 <= w_j <= 1 / (beta m), sum w_j = 1 (the
        dual form of the CVaR: the mean of the worst beta share of the members, the boundary
        member counted in part). At a point it is that CVaR exactly; the SCP's model holds it
        fixed at the linearisation point, which bounds the CVaR's model from below (a max
        over w), so the ratio test judges a step that reorders the members.
        """
        m = len(evs)
        w = np.full(m, 1.0 / m)
        if self.tail is None or self.blend == 0.0:
            return w
        e = np.array([float(ev.r @ ev.r) for ev in evs])
        cap = 1.0 / (self.tail * m)
        cvar = np.zeros(m)
        left = 1.0
        for j in np.argsort(-e, kind="stable"):  # ties: the lower index first, reproducibly
            cvar[j] = min(cap, left)
            left -= cvar[j]
            if left <= 0.0:
                break
        return (1.0 - self.blend) * w + self.blend * cvar

    def _scales(self, evs: list[Evaluation]) -> FloatArray:
        if self.tail is None or self.blend == 0.0:
            return np.full(len(evs), 1.0 / math.sqrt(len(evs)))  # the mean, as it always was
        return np.sqrt(self.weights(evs))

    def _violation(self, evs: list[Evaluation]) -> float:
        """The set's clearance violation: the worst member's, or, clearance first, the sum
        of every member's (each counted as a lone design counts its own, so the merit's
        clearance weight never trades one member's contact for the others' error)."""
        if self.clearance_first:
            return float(sum(e.clearance_violation for e in evs))
        return max(e.clearance_violation for e in evs)

    def clearance_rows(self, evs: list[Evaluation], k: int
                       ) -> tuple[FloatArray, FloatArray, list[tuple[tuple[int, int], ...]]]:
        """Step k's linearised clearance rows in the design's x, G (rows, p) and g (rows,),
        from the members' linearised evaluations, and which (member, member's row) pairs
        each row sums.

        The worst member's rows (the one with the least margin), one pair each. Clearance
        first: the nominal tentacle's ``NOMINAL_ROWS`` nearest pairs (the verdict needs it
        clear), then per sampled member, worst first, the sum of its violated pairs' rows
        (the linearisation of its violation, which the merit sums over every pair; a member
        that is clear gives its nearest pair); the members beyond the subproblem's row count
        share its last row. So the model sees every member it pushes into a wall and how
        deep, in the compiled subproblem's own row count.
        """
        if not self.clearance_first:
            clear = int(np.argmin([float(np.min(e.g[k], initial=np.inf))  # type: ignore[index]
                                   for e in evs]))
            groups = [((clear, i),) for i in range(len(evs[clear].g[k]))]  # type: ignore[index]
        else:
            rows = self.ctx.clearance_rows
            own = [int(i) for i in np.argsort(evs[0].g[k], kind="stable")  # type: ignore[index]
                   [:min(NOMINAL_ROWS, rows)]]
            groups = [((0, i),) for i in own]
            per: list[tuple[float, tuple[tuple[int, int], ...]]] = []
            for j, e in enumerate(evs[1:], start=1):
                gk = e.g[k]  # type: ignore[index]
                bad = tuple((j, int(i)) for i in np.flatnonzero(gk < 0.0))
                if bad:
                    per.append((float(np.sum(gk[gk < 0.0])), bad))
                else:
                    per.append((float(np.min(gk, initial=np.inf)), ((j, int(np.argmin(gk))),)))
            per.sort(key=lambda v: v[0])
            room = rows - len(groups)
            if len(per) <= room:
                groups += [grp for _, grp in per]
            else:
                groups += [grp for _, grp in per[:room - 1]]
                rest = tuple(pair for _, grp in per[room - 1:] for pair in grp
                             if evs[pair[0]].g[k][pair[1]] < 0.0)  # type: ignore[index]
                groups.append(rest or per[room - 1][1])
        G = np.zeros((self.ctx.clearance_rows, self.ctx.p))
        g = np.ones(self.ctx.clearance_rows)  # unused rows: a margin of one segment, no gradient
        g[:len(groups)] = 0.0
        for r, grp in enumerate(groups):
            for j, i in grp:
                G[r] += evs[j].G[k][i] @ self.members[j][1]  # type: ignore[index]
                g[r] += evs[j].g[k][i]  # type: ignore[index]
        return G, g, groups

    def _combine(self, x: FloatArray, evs: list[Evaluation]) -> Evaluation:
        n = self.ctx.n
        scales = self._scales(evs)
        rows, bounds = [], [0]
        for k in range(n):
            for ev, scale in zip(evs, scales, strict=True):
                a, b = int(ev.bounds[k]), int(ev.bounds[k + 1])
                rows.append(scale * ev.r[a:b])
            bounds.append(bounds[-1] + sum(int(e.bounds[k + 1] - e.bounds[k]) for e in evs))
        margins = np.min(np.stack([e.margins for e in evs]), axis=0)
        nom = evs[0]
        out = Evaluation(
            x=x,
            r=np.concatenate(rows),
            margins=margins,
            bounds=np.array(bounds),
            clearance_violation=self._violation(evs),
            confirmed=all(e.confirmed for e in evs),
            insertion=nom.insertion,
            states=nom.states,
        )
        if len(self._memo) > _MEMO:
            self._memo.pop(next(iter(self._memo)))
        self._memo[id(out)] = (out, evs)
        return out

    def evaluate(self, x: FloatArray, near: Evaluation | None = None) -> Evaluation:
        nears = self.parts(near) if near is not None else [None] * len(self.members)
        return self._combine(x, [res.evaluate(T @ x, nr)
                                 for (res, T), nr in zip(self.members, nears, strict=True)])

    def confirm(self, ev: Evaluation) -> Evaluation:
        evs = self.parts(ev)
        done = [res.confirm(e) for (res, _), e in zip(self.members, evs, strict=True)]
        if all(a is b for a, b in zip(done, evs, strict=True)):
            return ev
        return self._combine(ev.x, done)

    def shapes_of(self, ev: Evaluation):
        return self.nominal_residual.shapes_of(self.parts(ev)[0])

    def linearize(self, ev: Evaluation) -> Evaluation:
        evs = [res.linearize(e) for (res, _), e in
               zip(self.members, self.parts(self.confirm(ev)), strict=True)]
        out = self._combine(ev.x, evs)
        scales = self._scales(evs)
        n = self.ctx.n
        J_rows, M0s, As, Gs, gs = [], [], [], [], []
        for k in range(n):
            for (_, T), e, scale in zip(self.members, evs, scales, strict=True):
                a, b = int(e.bounds[k]), int(e.bounds[k + 1])
                J_rows.append(scale * (e.J[a:b] @ T))  # type: ignore[index]
            worst = int(np.argmin([e.margins[k] for e in evs]))
            T = self.members[worst][1]
            M0s.append(evs[worst].M0[k])  # type: ignore[index]
            As.append(evs[worst].A[k] @ T)  # type: ignore[index]
            if evs[0].G is not None:
                Gk, gk, _ = self.clearance_rows(evs, k)
                Gs.append(Gk)
                gs.append(gk)
        lin = replace(out, J=np.vstack(J_rows), M0=M0s, A=As,
                      G=Gs if evs[0].G is not None else None,
                      g=gs if evs[0].G is not None else None)
        self._memo[id(lin)] = (lin, evs)
        return lin


def replace_context(ctx: Context, tentacle: Tentacle, *,
                    clearance_rows: int | None = None) -> Context:
    """The context of another tentacle (same scaling, desired shapes and obstacles; the
    same linearised clearance rows per step unless ``clearance_rows`` is given)."""
    rows = ctx.clearance_rows if clearance_rows is None else clearance_rows
    if tentacle is ctx.tentacle and rows == ctx.clearance_rows:
        return ctx
    return Context(
        tentacle=tentacle,
        environment=ctx.environment,
        desired=ctx.desired,
        obstacles=ctx.obstacles,
        max_field=ctx.max_field,
        stability_rank=ctx.stability_rank,
        min_clearance=ctx.min_clearance,
        forward=ctx.forward,
        clearance_rows=rows,
    )


def context_of(problem: DesignProblem, options: DesignOptions) -> Context:
    """The residual context ``design`` builds for ``problem`` (same scaling)."""
    return Context(
        tentacle=problem.tentacle,
        environment=problem.environment,
        desired=problem.desired,
        obstacles=tuple(problem.obstacles),
        max_field=problem.max_field,
        stability_rank=options.stability_rank or 4,
        min_clearance=problem.min_clearance,
    )


def free_moments(problem: DesignProblem) -> FloatArray:
    """Which moments the robust phase may move: as ``design`` (in the plane the tip
    segment's is fixed by the gauge), none when the magnetisation is given."""
    n = problem.tentacle.n_segments
    free = np.zeros(n)
    if problem.magnetization_mode == "optimize":
        free[:] = 1.0
        if not isinstance(problem.environment, SpatialEnvironment):
            free[0] = 0.0  # the gauge (in 3-D there is none)
    return free


def scenario_draws(tolerances: Tolerances, n_segments: int,
                   scenarios: int = SCENARIOS) -> tuple[Perturbation, ...]:
    """The phase's sampled tentacles: the first ``scenarios`` draws of the tolerances at
    seed + ``SCENARIO_SEED_OFFSET`` (so the report's samples are not the ones optimised)."""
    t = replace(tolerances, samples=scenarios, seed=tolerances.seed + SCENARIO_SEED_OFFSET)
    return draw_perturbations(t, n_segments)


def robust_phase(
    problem: DesignProblem,
    options: DesignOptions,
    magnetization: FloatArray,
    fields: FloatArray,
    tolerances: Tolerances,
    *,
    deadline: float,
    scenarios: int = SCENARIOS,
    scp: SCPOptions | None = None,
    t0: float | None = None,
    tail: float | None = None,
    blend: float = 1.0,
    clearance_first: bool = False,
) -> tuple[SCPOutcome, ScenarioSetResidual]:
    """The robust reached-shape phase from a design's (magnetisation, fields); ``t0``: the
    perf_counter its history's times count from (default: its own start); ``tail``,
    ``blend``: the objective (``ScenarioSetResidual.weights``; None: the mean);
    ``clearance_first``: every member's clearance in the merit and the model
    (``ScenarioSetResidual``), not the worst member's alone."""
    ctx = context_of(problem, options)
    residual = ScenarioSetResidual(ctx, scenario_draws(tolerances, ctx.n, scenarios),
                                   tail=tail, blend=blend, anchor=magnetization,
                                   clearance_first=clearance_first)
    opts = scp if scp is not None else options.scp_options()
    out = run_scp(
        residual,
        ctx.pack(magnetization, fields),
        free_moments(problem),
        opts,
        max_field_change=problem.max_field_change,
        deadline=deadline,
        phase="reached_shape/robust",
        t0=t0,
    )
    return out, residual


ROBUST_LABEL = "robust (sampled tentacles)"


def robust_candidate(residual: ScenarioSetResidual, out: SCPOutcome) -> Candidate:
    """The Candidate of a robust phase's end point, judged nominally as ``design`` judges."""
    ctx = residual.ctx
    mu, B = ctx.unpack(out.x)
    shapes = residual.shapes_of(out.evaluation)
    res = float(np.linalg.norm(paper_residual(ctx.tentacle, ctx.environment, ctx.desired, mu, B)))
    metrics = compute_metrics(shapes, ctx.desired, ctx.tentacle, res)
    return Candidate(
        label=ROBUST_LABEL,
        magnetization=mu,
        fields=B,
        shapes=shapes,
        metrics=metrics,
        assessment=assess(shapes, B, metrics, max_field=ctx.max_field,
                          min_clearance=ctx.min_clearance, has_obstacles=bool(ctx.obstacles),
                          radius=ctx.tentacle.radius),
        bad_steps=bad_steps(shapes),
        score=metrics.shape_rms,
        faults=step_faults(shapes, ctx.min_clearance),
        status=_STATUS[out.status].value,
    )


def contact_share(report: RobustnessReport) -> float:
    """The share of a report's sampled tentacles that touch an obstacle at some step."""
    return sum(any(c == "contact" for _, c in o.failures)
               for o in report.outcomes) / max(len(report.outcomes), 1)


# the budget for robust design: a nominal error at most this many times the nominal
# design's (the verdict prefers candidates within it, and the pick is drawn from them)
ERROR_FACTOR = 2.0
# the other robust targets: the pick runs only when the phase's design misses one
ADMISSIBLE_TARGET = 0.95  # share of sampled tentacles admissible
P95_TARGET = 0.5  # p95 error over the nominal design's
PICK_POOL = 4  # the design's best other candidates screened for the robust pick
SCREEN_SAMPLES = 16  # draws each of them is screened on (the report's first ones)


def verdict_key(report: RobustnessReport, error: float, nominal_error: float
                ) -> tuple[bool, float, bool, float]:
    """How the verdict ranks designs, lower is better: ``robust_key`` (the nominal tentacle
    admissible, then the share of samples admissible) with, before the p95, whether the
    nominal error ``error`` [m] exceeds ``ERROR_FACTOR`` times the nominal design's
    ``nominal_error`` [m] (a robust design is asked to cost at most that)."""
    first, share, p95 = robust_key(report)
    return (first, share, error > ERROR_FACTOR * nominal_error, p95)


def selection_pick(problem: DesignProblem, result: DesignResult, tolerances: Tolerances,
                   time_limit_s: float) -> tuple[Candidate, RobustnessReport] | None:
    """Robust selection's pick among the design's other candidates: of the ``PICK_POOL``
    best by the design's own ranking that are admissible, differ from its choice and are
    within ``ERROR_FACTOR`` times its error, the best by ``robust_key`` on the report's
    first ``SCREEN_SAMPLES`` draws (common to all; ties: the earlier), with its full report;
    None when there is none. A different branch than the robust phase, which stays on the
    nominal optimum's.

    Two savings that cannot change the pick or its report. A screen stops as soon as it
    cannot beat the best screen so far (``_screen_lost``): the pick is that best one or a
    later strictly better one, so a screen already worse on ``robust_key``'s first two
    entries, whatever its remaining draws give, is never picked. The pick's full report
    reuses its screen's insertions (the nominal one and its first draws: the same draws of
    the same design, ``robustness.sampled_report``).
    """
    t0 = time.perf_counter()
    pool: list[Candidate] = []
    for c in sorted(result.candidates, key=lambda c: (c.bad_steps, c.score)):
        same = [o for o in (*pool, result) if np.array_equal(c.magnetization, o.magnetization)
                and np.array_equal(c.fields, o.fields)]
        if (same or c.label == ROBUST_LABEL or c.assessment is None
                or not c.assessment.admissible
                or c.metrics.shape_rms > ERROR_FACTOR * result.metrics.shape_rms):
            continue
        pool.append(c)
        if len(pool) == PICK_POOL:
            break
    if not pool:
        return None

    def left() -> float:
        return max(0.0, time_limit_s - (time.perf_counter() - t0))

    screen = replace(tolerances, samples=min(SCREEN_SAMPLES, tolerances.samples))
    best: tuple[int, RobustnessReport, Sampled] | None = None
    for i, c in enumerate(pool):
        give_up = None if best is None else _screen_lost(best[1], screen.samples)
        rep, done = _sampled(problem, c.magnetization, c.fields, screen, left(),
                             give_up=give_up)
        # the first strictly smaller key wins, as min over (key, index) picks
        if rep is not None and (best is None or robust_key(rep) < robust_key(best[1])):
            best = (i, rep, done)
    assert best is not None  # the first screen never gives up
    chosen = pool[best[0]]
    report, _ = _sampled(problem, chosen.magnetization, chosen.fields, tolerances, left(),
                         reuse=best[2])
    assert report is not None
    return chosen, report


def _screen_lost(incumbent: RobustnessReport, samples: int) -> GiveUp | None:
    """When a later screen is decided to lose to ``incumbent`` (a full screen of ``samples``
    draws), whatever its remaining draws: its nominal tentacle is inadmissible where the
    incumbent's is admissible (``robust_key``'s first entry), or it has more inadmissible
    samples than the incumbent (so its admissible share, over at most ``samples`` draws, is
    below the incumbent's: the second entry). None when the incumbent's screen was cut
    short by the time budget (its share is then over fewer draws)."""
    if incumbent.samples != samples:
        return None
    failed = sum(not o.admissible for o in incumbent.outcomes)

    def lost(nominal_admissible: bool, outcomes: Sequence[SampleOutcome]) -> bool:
        if incumbent.nominal_admissible and not nominal_admissible:
            return True
        if nominal_admissible and not incumbent.nominal_admissible:
            return False  # it beats the incumbent on the first entry: screen it all
        return sum(not o.admissible for o in outcomes) > failed

    return lost


def robust_optimization(
    problem: DesignProblem,
    options: DesignOptions,
    result: DesignResult,
    tolerances: Tolerances,
    *,
    time_limit_s: float = math.inf,
    scenarios: int = SCENARIOS,
    tail: float | None = None,
    blend: float = 1.0,
    pick: bool = True,
    clearance_first: bool | None = None,
) -> tuple[DesignResult, RobustnessReport]:
    """Robust design of a finished nominal design: the robust phase from its optimum
    (``clearance_first``; None: when more than ``CONTACT_SHARE`` of the nominal design's
    samples touch an obstacle), and, with ``pick`` and when the phase's design misses one of
    the issue's targets (``ADMISSIBLE_TARGET``, ``P95_TARGET``, ``ERROR_FACTOR``), robust
    selection's pick among the design's other candidates (``selection_pick``); all judged by
    the sampled report (the report's own draws) and the best by ``verdict_key`` returned
    (ties: the nominal design, then the phase's), with its report.

    A design whose shapes come from the rod (``refine_on_rod``) is not re-optimised here: it
    gets robust selection among its candidates instead. The result's ``solve_time_s``,
    ``iterations`` and ``history`` include the robust stage (the phase, the pick and every
    report), whichever design is returned.
    """
    t0 = time.perf_counter()
    if (problem.environment.__class__ not in (Environment, SpatialEnvironment)
            or result.predicted_by != model_name(problem.tentacle)):
        chosen, report = robust_selection(problem, result, tolerances,
                                          time_limit_s=time_limit_s,
                                          stability_margin=options.stability_margin)
        return replace(chosen, solve_time_s=result.solve_time_s + time.perf_counter() - t0), \
            report

    def left() -> float:
        return max(0.0, time_limit_s - (time.perf_counter() - t0))

    before = _report(problem, result.magnetization, result.fields, tolerances, left())
    first = bool(problem.obstacles) and (
        contact_share(before) > CONTACT_SHARE if clearance_first is None else clearance_first)
    # the phase gets the design's own time limit from its start, as before the nominal
    # report was moved ahead of it (a report that ate into it made the phase load-dependent)
    out, residual = robust_phase(problem, options, result.magnetization, result.fields,
                                 tolerances, scenarios=scenarios, tail=tail, blend=blend,
                                 deadline=time.perf_counter() + min(options.time_limit_s,
                                                                    left()),
                                 t0=t0 - result.solve_time_s, clearance_first=first)
    cand = robust_candidate(residual, out)
    after = _report(problem, cand.magnetization, cand.fields, tolerances, left())
    e0 = result.metrics.shape_rms
    # the pick costs up to four screens and a full report (in 3-D more than the phase): it
    # is a fallback for a phase whose design misses one of the robust targets
    met = (after.nominal_admissible and after.admissible_fraction >= ADMISSIBLE_TARGET
           and after.shape_rms.p95 <= P95_TARGET * before.shape_rms.p95
           and cand.metrics.shape_rms <= ERROR_FACTOR * e0)
    picked = selection_pick(problem, result, tolerances, left()) if pick and not met else None
    # the robust stage is part of the design whichever design is returned: its time (phase,
    # pick and every report), its iterations and its history count in the result's (the
    # history's times continue the design's clock)
    spent = {
        "candidates": (*result.candidates, cand),
        "iterations": result.iterations + out.iterations + out.endgame_steps,
        "history": (*result.history, *out.history),
        "solve_time_s": result.solve_time_s + time.perf_counter() - t0,
    }
    entries: list[tuple[Candidate | None, RobustnessReport]] = [(None, before), (cand, after)]
    if picked is not None:
        entries.append(picked)
    best = min(range(len(entries)), key=lambda i: (verdict_key(
        entries[i][1], e0 if i == 0 else entries[i][0].metrics.shape_rms, e0), i))  # type: ignore[union-attr]
    if best == 0:
        note = (f"robust design: neither the robust phase ({_verdict(after)})"
                + (f" nor robust selection's pick ({_verdict(picked[1])})" if picked else "")
                + f" improved on the nominal optimum ({_verdict(before)}), which is kept")
        return replace(result, warnings=(*result.warnings, note), **spent), before
    chosen, report = entries[best]
    assert chosen is not None
    how = (f"optimised for {len(residual.members) - 1} sampled tentacles and the nominal one"
           + (", clearance first" if first else "") if best == 1
           else f"selected {chosen.label} for the sampled tentacles")
    note = (
        f"robust design: {how} ({_verdict(report)}, against {_verdict(before)} for the "
        f"nominal optimum; nominal full-shape RMS {chosen.metrics.shape_rms * 1e3:.3f} mm "
        f"against {e0 * 1e3:.3f} mm)"
    )
    warnings = design_warnings(problem, chosen.shapes,
                               stability_margin=options.stability_margin)
    robust = replace(
        result,
        magnetization=chosen.magnetization,
        fields=chosen.fields,
        shapes=chosen.shapes,
        metrics=chosen.metrics,
        assessment=chosen.assessment,
        selected=chosen.label,
        warnings=(note, *warnings),
        outcome=(f"reached_shape/robust: {out.status.value} ({out.reason})" if best == 1
                 else result.outcome),
        **spent,
    )
    return robust, report


__all__ = [
    "ERROR_FACTOR",
    "ROBUST_LABEL",
    "SCENARIOS",
    "ScenarioSetResidual",
    "contact_share",
    "context_of",
    "free_moments",
    "member_map",
    "replace_context",
    "robust_candidate",
    "robust_optimization",
    "robust_phase",
    "scenario_draws",
    "selection_pick",
    "verdict_key",
]
