"""The reached-shape phase in the full space: the iterate carries every step's equilibrium.

The nested reached-shape model (``residuals.ReachedShapeResidual``) makes every accepted
point a *reached* one: before the loop accepts a step it inserts the design in full (push-out,
field ramp by continuation, snap-through check). Here the iterate is the pair (x, q_1..q_n):
the design and one equilibrium per step, tracked along the design's own path rather than
along the insertion.

* Linearisation (condensed): each step's equilibrium residual dU/dq(q_k, mu, B_k) = 0 is
  smooth in q_k and bilinear in (mu, B_k); its linearisation dq_k = -H_k^-1 (g_k + G_k dx)
  with g_k = 0 (the iterate's q_k is an equilibrium, see below) and H_k positive definite
  (a stable iterate) eliminates every dq_k, so the subproblem is the (mu, B)-sized one the
  loop already solves: the Gauss-Newton model of the centre error in (q, mu, B) together,
  the stability LMI on the linearised Hessian (the shape's own sensitivity included), the
  clearance rows, the trust region and the relaxed |mu| <= C. The per-step blocks couple
  only through (mu, B); condensing them is what makes the subproblem small.
* Trial points: each step's q_k is predicted by the same tangent and corrected by Newton
  (a few links per step: cheap), which puts the equilibrium residual back to zero; the merit
  (the reached-shape error, the exact stability and clearance penalties) is evaluated there.
  A trial whose corrector fails, leaves its branch or lands on an unstable equilibrium is
  rejected (its merit is infinite), never repaired by an insertion.
* Acceptance needs no insertion: the corrected equilibria are exact equilibria of the
  trial design, stable, on the branch the iterate was on.

Whether the insertion reaches those equilibria (and not another branch, by a snap-through
or a push-out that lands elsewhere) is decided once, at the end, by ``verify``: the exact
forward insertion of the final design. Where it lands elsewhere, the caller continues with
the nested method from the inserted states.

The chain is the planar or the 3-D one (``Context.dim``; a 3-D step is followed by
``residuals.spatial_follow``: each link rotated by its link-local tangent, then Newton). On
the 3-D chain a trial that cannot be followed in one piece is inserted, not rejected
(INSERT_UNTRACKED_3D), and ``BranchWatch.good`` keeps the last verified point, from which
the caller resumes the nested method after a mismatch.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np

from .chain import Equilibrium, minimize
from .forward import ForwardOptions, StepState, planar_sensitivity
from .model import FloatArray
from .residuals import Context, Evaluation, ReachedShapeResidual, spatial_follow

# [m] the tracked and the inserted centres agree to this: the same equilibrium (the
# forward solver's Newton converges far below it; another branch is millimetres away)
SAME_BRANCH_TOLERANCE = 1e-6
# A planar trial's step is followed in 1, 2, 4 and 8 pieces along the iterate's tangent;
# with TRACK_CONTINUATION, in one piece and then by a continuation in the design whose
# tangent is re-computed at every equilibrium it passes and whose piece halves on a miss and
# doubles on a hit (an Euler-Newton continuation, ``_continue``). Of the 669 trials tracked
# in the 24 one-start designs of benchmarks/engine.py, 69 could not be followed in 8 pieces
# (47 of them a run's first): every one a corrector landing just beyond corrector_tol of the
# stale tangent's prediction (never a failed or indefinite Newton); the continuation follows
# 66 of them to the trial design, and 56 of those the ratio test accepts. Measured (stop 21,
# docs/solver.md "Untrackable trials"): 0.90x the iterations of one-start designs, CPU
# 0.87-1.02x (within noise), 0.96x the iterations of default designs, but the one-start
# designs moved both ways (on 48 paths 5 more than 0.01 mm worse, up to 0.24 mm, and 5
# closer, up to 0.12 mm), so it is off
TRACK_CONTINUATION = False
TRACK_PIECES = (1,)  # with the continuation
STALE_TRACK_PIECES = (1, 2, 4, 8)  # without it
TRACK_MIN_PIECE = 1.0 / 64  # [fraction of the step] the continuation gives up below it
TRACK_MAX_PIECES = 32  # corrector solves per step of one trial, hits and misses together
# On the 3-D chain a trial the tangent cannot follow in one piece is inserted instead of
# rejected, as the nested method does: rejected, and followed in up to 8 pieces, the 3-D
# runs took up to twice the iterations and ended on worse designs (0.296 -> 0.463 mm on a
# planar-set path; docs/solver.md "3-D design time")
INSERT_UNTRACKED_3D = True
SPATIAL_TRACK_PIECES = (1,)
# the planar model carries each step's exact curvature (curvature.py), not Gauss-Newton alone
EXACT_CURVATURE = False


class FullSpaceResidual(ReachedShapeResidual):
    """The reached-shape residual of the full-space iterate (see the module docstring).

    ``evaluate(x, near)`` tracks ``near``'s equilibria to x (tangent + Newton per step) and
    never inserts: a trial that cannot be tracked gets an infinite residual. ``confirm`` is
    the identity (acceptance needs no insertion); ``verify`` inserts.
    """

    def __init__(self, ctx: Context) -> None:
        super().__init__(ctx)
        self.rejected = 0  # trial points that could not be tracked
        # such a trial is inserted instead of rejected (INSERT_UNTRACKED_3D on the 3-D chain)
        self.insert_untracked = ctx.dim == 3 and INSERT_UNTRACKED_3D
        self.continuation = ctx.dim == 2 and TRACK_CONTINUATION
        self.pieces = (SPATIAL_TRACK_PIECES if ctx.dim == 3
                       else TRACK_PIECES if self.continuation else STALE_TRACK_PIECES)
        self.curvature = ctx.dim == 2 and EXACT_CURVATURE
        self._verified: tuple[bytes, Evaluation, bool] | None = None

    def evaluate(self, x: FloatArray, near: Evaluation | None = None) -> Evaluation:
        if near is None or near.states is None or near.sensitivities is None:
            return self._full(x)
        ev = self._track(x, near)
        if ev is not None:
            return ev
        self.rejected += 1
        if self.insert_untracked:
            return self._full(x)
        return Evaluation(
            x=x,
            r=np.full(len(self.desired_flat), np.inf),
            margins=np.full(self.ctx.n, -np.inf),
            bounds=self.bounds,
            confirmed=False,
        )

    def confirm(self, ev: Evaluation) -> Evaluation:
        return ev

    def _track(self, x: FloatArray, near: Evaluation) -> Evaluation | None:
        """Every step's equilibrium followed from ``near`` to x: the tangent predicts, Newton
        corrects; a planar step the corrector cannot follow in one piece is followed in 2, 4,
        8 pieces of that tangent, or with TRACK_CONTINUATION by the adaptive continuation
        ``_continue`` (a few links per step: cheap). None where a step cannot be followed
        (the trial is then rejected)."""
        opts = self.ctx.forward
        dx = x - near.x
        followed = []
        self.predictions += 1
        if not self.continuation and self._compiled_states(near):
            # every step at once in the compiled kernel, the same pieces; the last piece's
            # design is x0 + (pieces / pieces) dx as in _follow_pieces
            return self._follow_compiled(x, near, self.pieces, near.x + dx)
        for k, (st, dth) in enumerate(zip(near.states, near.sensitivities, strict=True)):
            eq = None
            for pieces in self.pieces:
                eq = self._follow(st, dth, near.x, dx, k, pieces, opts)
                if eq is not None:
                    break
            if eq is None:
                return None
            followed.append((st, eq))
        return self._tracked_evaluation(x, followed)

    def _follow(
        self,
        st: StepState,
        dth: FloatArray,
        x0: FloatArray,
        dx: FloatArray,
        k: int,
        pieces: int,
        opts: ForwardOptions,
    ) -> Equilibrium | None:
        if self.ctx.dim == 3:
            return spatial_follow(self.ctx, st, dth, x0, x0 + dx, k, pieces)
        eq = self._follow_pieces(st, dth, x0, dx, k, pieces, opts)
        if eq is None and self.continuation and pieces == self.pieces[-1]:
            eq = self._continue(st, dth, x0, dx, k, opts)[0]
        return eq

    def _follow_pieces(
        self,
        st: StepState,
        dth: FloatArray,
        x0: FloatArray,
        dx: FloatArray,
        k: int,
        pieces: int,
        opts: ForwardOptions,
    ) -> Equilibrium | None:
        """Step k's equilibrium followed in ``pieces`` equal pieces, every one predicted by
        the tangent at x0 (dth) and corrected by Newton."""
        theta = st.equilibrium.theta
        eq = None
        for j in range(1, pieces + 1):
            mu, B = self.ctx.unpack(x0 + (j / pieces) * dx)
            pred = theta + dth @ (dx / pieces)
            if not np.all(np.isfinite(pred)):
                return None
            eq = minimize(st.chain, pred, mu, B[k], opts.newton)
            if not (
                eq.converged
                and eq.positive_definite
                and float(np.max(np.abs(eq.theta - pred))) <= opts.corrector_tol
            ):
                return None
            theta = eq.theta
        return eq

    def _continue(
        self,
        st: StepState,
        dth: FloatArray,
        x0: FloatArray,
        dx: FloatArray,
        k: int,
        opts: ForwardOptions,
    ) -> tuple[Equilibrium | None, float]:
        """Step k's equilibrium followed from x0 to x0 + dx by an adaptive Euler-Newton
        continuation: each piece predicted by the tangent at the last equilibrium reached
        (implicit function theorem), corrected by Newton, kept only where the corrector
        converges to a stable equilibrium within corrector_tol [rad] of the prediction (the
        insertion's own rule for staying on a branch); a miss halves the piece, a hit doubles
        the next. Returns (the equilibrium at x0 + dx or None, the fraction of the step
        followed). The criterion is per piece, so the equilibria passed form a continuous
        branch from the iterate's: a fold (the branch ends) or a jump to another branch is a
        miss at every piece length, down to TRACK_MIN_PIECE."""
        chain = st.chain
        theta, tangent, eq = st.equilibrium.theta, dth, None
        done, piece, solves = 0.0, 0.5, 0
        while solves < TRACK_MAX_PIECES:
            piece = min(piece, 1.0 - done)
            mu, B = self.ctx.unpack(x0 + (done + piece) * dx)
            pred = theta + tangent @ (piece * dx)
            if not np.all(np.isfinite(pred)):
                break
            trial = minimize(chain, pred, mu, B[k], opts.newton)
            solves += 1
            if (
                trial.converged
                and trial.positive_definite
                and float(np.max(np.abs(trial.theta - pred))) <= opts.corrector_tol
            ):
                done, theta, eq = done + piece, trial.theta, trial
                if done >= 1.0 - 1e-12:
                    return eq, 1.0
                dG_db, dG_dB, _, _ = chain.load_jacobians(theta, mu, B[k])
                s = planar_sensitivity(chain, trial, dG_db, dG_dB)
                if s is None:
                    break
                tangent = self.ctx.scaled_columns(k, s[0], s[1])
                piece *= 2.0
            else:
                piece *= 0.5
                if piece < TRACK_MIN_PIECE:
                    break
        return None, done

    def verify(self, ev: Evaluation) -> tuple[Evaluation, bool]:
        """The exact insertion of ev's design, and whether it reaches ev's equilibria."""
        if ev.insertion is not None:
            return ev, True
        key = ev.x.tobytes() + ev.r.tobytes()
        if self._verified is not None and self._verified[0] == key:
            return self._verified[1], self._verified[2]
        full = self._full(ev.x)
        same = bool(
            len(full.r) == len(ev.r)
            and np.all(np.isfinite(ev.r))
            and float(np.max(np.abs(full.r - ev.r))) * self.norm <= SAME_BRANCH_TOLERANCE
        )
        if same and ev.linearized:
            # the linearisation belongs to these equilibria: keep it on the inserted states
            full = replace(
                ev,
                r=full.r,
                margins=full.margins,
                clearance_violation=full.clearance_violation,
                confirmed=True,
                insertion=full.insertion,
                states=full.insertion.states if full.insertion is not None else ev.states,
            )
        self._verified = (key, full, same)
        return full, same


class BranchWatch:
    """A full-space run's stop predicate: ``done`` (the answer is known), or the tracked
    equilibria are no longer what the insertion reaches. Every ``every`` accepted points one
    insertion checks the branch, so a run that follows equilibria the insertion never
    reaches (a push-out that lands elsewhere) stops early; ``elsewhere`` is then the
    inserted evaluation, from which the caller continues."""

    def __init__(
        self, residual: FullSpaceResidual, done: Callable[[Evaluation], bool], every: int
    ) -> None:
        self.residual, self.done, self.every = residual, done, every
        self.accepted = 0
        self.last: Evaluation | None = None
        self.elsewhere: Evaluation | None = None
        # the last accepted point whose insertion reached the tracked equilibria (inserted
        # and linearised): where the 3-D phase resumes, nested, after a branch mismatch
        self.good: Evaluation | None = None

    def __call__(self, ev: Evaluation) -> bool:
        if self.done(ev):
            return True
        if ev is self.last or ev.insertion is not None:
            return False  # the loop asks again after a rejected trial: nothing new
        self.last = ev
        self.accepted += 1
        if self.accepted % self.every:
            return False
        inserted, same = self.residual.verify(ev)
        if not same:
            self.elsewhere = inserted
        elif inserted.linearized:
            self.good = inserted
        return not same


__all__ = ["SAME_BRANCH_TOLERANCE", "BranchWatch", "FullSpaceResidual"]
