"""The KKT polish: Newton's method on the KKT conditions with a primal-dual active set.

After an outer iteration of the augmented Lagrangian, Newton's method on the KKT conditions of
the equalities plus a working set of inequality rows (those with ``λ_g > 0``) gives
machine-precision ``x`` and multipliers. Each step solves the KKT system through the backend's
:meth:`~torchikkt.plan.backends.LinearSolver.kkt_step` (by default the banded Cholesky factor of
``H + ρ A_Wᵀ A_W`` and the small dense Schur complement, keeping ``λ_g ≥ 0`` by a
bound-constrained dual QP, so rows that should leave the working set leave in one step;
where the reduced Hessian is indefinite, the step of a damped ``Ĥ + δ s I`` instead of Newton's
step toward a saddle); inactive rows that become violated join it. The polish is accepted only
if all KKT conditions hold.
"""

from __future__ import annotations

import math

import torch

from .backends import KKTSystem, LinearSolver
from .evaluation import (
    batch_max,
    is_affine,
    lagrangian_gradient,
    select,
    sub_evaluation,
    term_jacobian,
    violation,
    window_hessian,
)
from .line_search import SceneSubset
from .model import Model
from .options import PlanOptions

__all__ = ["STAGNATION_FLOOR", "STAGNATION_STEPS", "polish"]

STAGNATION_STEPS = 4
"""An attempt of the polish ends once this many steps in a row did not halve its smallest KKT
residual so far, that residual within :data:`STAGNATION_FLOOR` of the tolerances (issue 22):
Newton at its rounding floor just above a tight tolerance (the point2d kernel plans at
``tol_stationarity=1e-12``: the residual 2.8e-12 for 27 more steps, then 30 steps of the
damped attempt from the start, in each of 8 outer iterations; 480 of the scene's 588 steps)
or on a plateau of a flat cost makes no progress there, and the AL iterations take the scene
closer for the next polish at a fraction of the steps. Quadratically convergent Newton
halves the residual in every step."""

STAGNATION_FLOOR = 1e3
"""The stagnation test of :data:`STAGNATION_STEPS` applies once the attempt's KKT residual came
within this factor of the tolerances: farther out, undamped Newton on the FK tasks zig-zags
for up to ~40 steps before it converges (iiwa7 wide, T = 30, B = 64: ending those attempts
after 4 flat steps raised the median scene from 108 to 157 steps)."""


def polish(
    model: Model,
    opts: PlanOptions,
    backend: LinearSolver,
    x: torch.Tensor,
    scenes: torch.Tensor,
    lam_h: list[torch.Tensor],
    lam_g: list[torch.Tensor],
    active_g: list[torch.Tensor],
):
    """Newton's method on the KKT conditions with primal-dual active-set corrections.

    Starting from the AL iterate, each step solves the KKT system of the equalities and
    the active inequality rows (treated as equalities). Once a scene satisfies them, rows
    of the active set with a negative multiplier are dropped and inactive rows with
    ``g > 0`` are added (the primal-dual active-set rule) and Newton continues. A scene
    succeeds when all KKT conditions hold; the best such iterate is returned (Newton keeps
    iterating while it still gains a factor ten, for machine-precision multipliers).

    With ``opts.polish_damped``, a scene whose plain Newton steps fail without any such
    iterate (the residual grew ``kkt_polish.diverged_first``-fold, or ``polish_iterations`` steps
    passed) starts once more from its first iterate with the damped steps of the KKT system
    (``KKTSystem.damped``): where the reduced Hessian is indefinite, the step of
    ``Ĥ + δ s I`` (an inertia correction) instead of Newton's. Plain Newton first because it
    also converges to the KKT points that are not minima (a learned cost may make its
    demonstrations saddles: stationary is all an inverse KKT fit asks), where damped steps
    leave them; the damped attempt is for the scenes where Newton wandered off instead (the
    iiwa7 FK task: 2 of 8 scenes at T = 30 diverge even 1e3-fold).

    Returns:
        ``ok (B,)``, ``x``, ``λ_h``, ``λ_g`` (inactive rows exactly 0), stationarity
        ``(B,)``, violation ``(B,)`` and the steps taken ``(B,)`` (both attempts).

    Args:
        model: the evaluation model.
        opts: the options.
        backend: solves the KKT systems (:meth:`LinearSolver.kkt_step`).
        x: ``(B, T+1, n)`` the AL iterates of the scenes.
        scenes: ``(B,)`` their indices into ``model``'s scenes.
        lam_h: per equality term, the AL multiplier estimates ``(B, R, m)``.
        lam_g: per inequality term, the same.
        active_g: per inequality term, ``(B, R, m)`` bool: the initial working set.
    """
    return _Polish(model, opts, scenes, x, lam_h, lam_g, active_g).run(backend)


class _Polish:
    """The state of one polish over ``B`` scenes (see :func:`polish`), per scene."""

    def __init__(self, model: Model, opts: PlanOptions, scenes, x, lam_h, lam_g, active_g) -> None:
        self.model, self.opts, self.scenes = model, opts, scenes
        self.y = model.y[scenes]  # the scenes' rows (window Hessians), indexed once
        self.x, self.lam_h, self.lam_g, self.active_g = x, lam_h, lam_g, active_g
        b = x.shape[0]
        dev = x.device
        self.xp = x.clone()
        self.active = [a.clone() for a in active_g]
        self.nu_h = [v.clone() for v in lam_h]
        self.nu_g = [torch.where(a, v, torch.zeros_like(v)) for v, a in zip(lam_g, self.active)]
        self.failed = torch.zeros(b, dtype=torch.bool, device=dev)
        self.finished = torch.zeros_like(self.failed)
        self.changes = torch.zeros(b, dtype=torch.long, device=dev)
        self.nsteps = torch.zeros(b, dtype=torch.long, device=dev)
        self.best_res = x.new_full((b,), math.inf)
        self.best_x = self.xp.clone()
        self.best_h = [v.clone() for v in self.nu_h]
        self.best_g = [v.clone() for v in self.nu_g]
        # stationarity (at the multipliers returned: λ_g clamped at 0) and violation of the
        # best iterates, taken from the evaluation of the step that found them (no evaluation
        # at the end)
        self.best_stat = x.new_full((b,), math.inf)
        self.best_viol = x.new_full((b,), math.inf)
        self.first_res = x.new_full((b,), math.inf)
        self.prev_res = x.new_full((b,), math.inf)
        # per scene the smallest residual of its attempt and its steps since it last halved
        self.low_res = x.new_full((b,), math.inf)
        self.flat_steps = torch.zeros_like(self.nsteps)
        # a scene whose plain Newton steps fail (no iterate passed the checks) starts once more
        # from its first iterate, now with damped steps where the reduced Hessian is indefinite
        # (``damped``, see the backend's kkt_step); ``attempt``: its steps since it (re)started
        self.damped = torch.zeros_like(self.failed)
        self.attempt = torch.zeros_like(self.nsteps)
        # per scene the relative δ of its last damped step: the next search for δ starts there
        self.damping = x.new_zeros(b)

    def run(self, backend: LinearSolver):
        opts = self.opts
        tol_s, tol_v = opts.tol_stationarity, opts.tol_violation
        for _ in range(2 * opts.polish_iterations + 2):
            # only the scenes still iterating are evaluated and stepped (``cur``: a subset
            # that indexes nothing where they all go on, as at B = 1)
            cur = SceneSubset.of(~self.finished & ~self.failed)
            if cur.empty:
                break
            self._sweep(cur, backend)
        final_g = [nu.clamp(min=0) for nu in self.best_g]
        ok = torch.isfinite(self.best_res) & (self.best_stat <= tol_s) & (self.best_viol <= tol_v)
        return ok, self.best_x, self.best_h, final_g, self.best_stat, self.best_viol, self.nsteps

    def _sweep(self, cur: SceneSubset, backend: LinearSolver) -> None:
        """Check the scenes ``cur`` (KKT conditions, working set), then step those going on.

        ``xs``, ``nh``, ``ng`` and ``act`` are the state's own tensors where ``cur`` is every
        scene (:meth:`SceneSubset.take`): they are read until the step, which is applied
        last (:meth:`_take_step`)."""
        opts = self.opts
        tol_s, tol_v = opts.tol_stationarity, opts.tol_violation
        nc = cur.size
        xs = cur.take(self.xp)
        nh, ng = list(cur.take_all(self.nu_h)), list(cur.take_all(self.nu_g))
        act = list(cur.take_all(self.active))
        ev = self.model.evaluate(
            xs, cur.take(self.scenes), derivatives=True, curvature=opts.exact_polish_hessian
        )
        # which inequality terms have a working-set row in some scene: the others add exact
        # zeros to the residual, the band and the gradient, so they are skipped there
        live = [v.values.shape[1] > 0 and bool(a.any()) for v, a in zip(ev.ineq, act)]
        grad_l = lagrangian_gradient(ev, nh, ng)
        stat = grad_l.abs().flatten(1).amax(1)
        c_act = batch_max(
            [v.values.abs() for v in ev.eq]
            + [
                torch.where(a, v.values.abs(), torch.zeros_like(v.values))
                for v, a, on in zip(ev.ineq, act, live)
                if on
            ],
            nc,
            ev.f,
        )
        res = torch.maximum(stat / tol_s, c_act / tol_v)  # in units of the tolerances
        first_res = cur.take(self.first_res)
        first_res = torch.where(torch.isinf(first_res), res, first_res)
        cur.put(self.first_res, first_res)
        lim = opts.kkt_polish
        if opts.polish_damped:
            limit = torch.where(cur.take(self.damped), lim.diverged, lim.diverged_first)
            fail_c = ~torch.isfinite(res) | (res > limit * (1.0 + first_res))
        else:
            fail_c = ~torch.isfinite(res) | (res > lim.diverged * (1.0 + first_res))
        solved_a = (stat <= 0.5 * tol_s) & (c_act <= 0.5 * tol_v) & ~fail_c
        # no scene solved (most sweeps): no active-set change, no new best iterate
        any_solved = bool(solved_a.any())
        wrong, drops, adds = self._active_set_check(ng, act, ev, solved_a, any_solved)
        good = solved_a & ~wrong
        best_res = cur.take(self.best_res)
        better = good & (res < best_res)
        if any_solved and bool(better.any()):
            self._keep_best(cur.index(better), better, res, xs, nh, ng, ev, stat)
            best_res = cur.take(self.best_res)
        prev_c = cur.take(self.prev_res)
        fin_c = good & ((res <= 1e-3) | (res > 0.1 * prev_c))
        fin_c |= ~good & torch.isfinite(best_res) & ~fail_c  # got worse again
        stuck_c = self._stagnated(cur, res) & ~good & ~fin_c & ~fail_c
        if any_solved and bool(wrong.any()):
            cur.add(self.changes, wrong.long())
            fail_c |= cur.take(self.changes) > opts.polish_active_set_changes
            for j, (drop, add) in enumerate(zip(drops, adds)):
                act[j] = (act[j] & ~drop) | add
                ng[j] = torch.where(act[j], ng[j], torch.zeros_like(ng[j]))
                self.active[j] = _put(self.active[j], cur, act[j])
                self.nu_g[j] = _put(self.nu_g[j], cur, ng[j])
            live = [v.values.shape[1] > 0 and bool(a.any()) for v, a in zip(ev.ineq, act)]
            grad_l = lagrangian_gradient(ev, nh, ng)
            prev_c = torch.where(wrong, math.inf, prev_c)
            # a new working set: a new equality-constrained problem, its own progress
            changed = cur.index(wrong)
            self.low_res[changed] = math.inf
            self.flat_steps[changed] = 0
        cur.put(self.prev_res, torch.where(fin_c | fail_c | wrong, prev_c, res))
        self._end_attempts(cur, fin_c, fail_c, stuck_c & ~wrong)
        go = ~fin_c & ~fail_c
        step_sub = cur
        if not bool(go.all()):
            todo = torch.nonzero(go).flatten()  # into cur
            if todo.numel() == 0:
                return
            step_sub = cur.sub(todo)
            ev = sub_evaluation(ev, todo)
            xs, grad_l = xs[todo], grad_l[todo]
            nh, ng, act = select(nh, todo), select(ng, todo), select(act, todo)
        system = self._kkt_system(step_sub, ev, xs, grad_l, nh, ng, act, live)
        self._take_step(step_sub, backend.kkt_step(system), ev, live)

    def _active_set_check(self, ng, act, ev, solved_a, any_solved):
        """The primal-dual active-set check where the equality-constrained problem is solved:
        ``(wrong, drops, adds)``, the scenes whose working set changes and, per term, the rows
        leaving (negative multiplier) and joining (violated)."""
        tol_s, tol_v = self.opts.tol_stationarity, self.opts.tol_violation
        wrong = torch.zeros_like(solved_a)
        drops, adds = [], []
        for nu, a, v in zip(ng, act, ev.ineq) if any_solved else ():
            if nu.shape[1] == 0:
                drops.append(a)
                adds.append(a)
                continue
            big = nu.abs().flatten(1).amax(1)[:, None, None]
            neg_tol = torch.clamp(1e-10 * (1 + big), min=1e-2 * tol_s)
            drop = a & (nu < -neg_tol) & solved_a[:, None, None]
            add = ~a & (v.values > 0.5 * tol_v) & solved_a[:, None, None]
            drops.append(drop)
            adds.append(add)
            wrong |= (drop | add).flatten(1).any(1)
        return wrong, drops, adds

    def _keep_best(self, bi_, better, res, xs, nh, ng, ev, stat) -> None:
        """Keep the iterates of the scenes ``bi_`` (``better`` over the sweep's scenes)."""
        self.best_res[bi_] = res[better]
        self.best_x[bi_] = xs[better]
        for dst, src in zip(self.best_h + self.best_g, nh + ng):
            dst[bi_] = src[better]
        stat_r = stat
        if any(bool((v < 0).any()) for v in ng):
            clamped = [v.clamp(min=0) for v in ng]
            stat_r = lagrangian_gradient(ev, nh, clamped).abs().flatten(1).amax(1)
        self.best_stat[bi_] = stat_r[better]
        self.best_viol[bi_] = violation(ev)[better]

    def _stagnated(self, cur: SceneSubset, res) -> torch.Tensor:
        """Update the scenes' smallest residuals; ``(k,)`` bool: those whose last
        :data:`STAGNATION_STEPS` steps did not halve it."""
        low = cur.take(self.low_res)
        halved = res <= 0.5 * low
        low = torch.minimum(low, res)
        cur.put(self.low_res, low)
        flat = torch.where(halved, 0, cur.take(self.flat_steps) + 1)
        cur.put(self.flat_steps, flat)
        return (flat >= STAGNATION_STEPS) & (low <= STAGNATION_FLOOR)

    def _end_attempts(self, cur: SceneSubset, fin_c, fail_c, stuck_c) -> None:
        """Mark finished and failed scenes; failed plain attempts restart damped (in place on
        ``fin_c`` and ``fail_c``).

        ``stuck_c``: the scenes whose attempt stagnated (:data:`STAGNATION_STEPS`). It ends
        there; a plain attempt that stagnated 100-fold below its first residual (Newton
        converged, to a floor above the tolerance) does not restart damped: the damped steps
        go from the same start to the same floor."""
        opts = self.opts
        # an attempt ends after ``polish_iterations`` steps: with its best iterate if any
        out_c = (cur.take(self.attempt) >= opts.polish_iterations) & ~fin_c & ~fail_c
        out_c |= stuck_c
        has_best = torch.isfinite(cur.take(self.best_res))
        fin_c |= out_c & has_best
        fail_c |= out_c & ~has_best
        cur.put(self.finished, cur.take(self.finished) | fin_c)
        cur.put(self.failed, cur.take(self.failed) | fail_c)
        if not opts.polish_damped or not bool(fail_c.any()):
            return  # (no attempt restarts)
        converged_c = stuck_c & (cur.take(self.low_res) <= 1e-2 * cur.take(self.first_res))
        again = cur.index(fail_c & ~has_best & ~cur.take(self.damped) & ~converged_c)
        if again.numel() > 0:
            self._restart(again)
            self.failed[again] = False
            self.damped = self.damped.index_fill(0, again, True)
            self.changes[again] = 0
            self.attempt[again] = 0
            self.prev_res[again] = math.inf
            self.first_res[again] = math.inf
            self.low_res[again] = math.inf
            self.flat_steps[again] = 0
            self.damping = self.damping.index_fill(0, again, 0.0)

    def _restart(self, idx: torch.Tensor) -> None:
        """Scenes ``idx`` back to the polish's first iterate (new tensors for ``ν`` and ``W``,
        see :func:`_put`)."""
        self.xp[idx] = self.x[idx]
        self.nu_h = [dst.index_put((idx,), src[idx]) for dst, src in zip(self.nu_h, self.lam_h)]
        self.active = [a.index_put((idx,), a0[idx]) for a, a0 in zip(self.active, self.active_g)]
        self.nu_g = [
            dst.index_put((idx,), torch.where(a0[idx], src[idx], torch.zeros_like(src[idx])))
            for dst, src, a0 in zip(self.nu_g, self.lam_g, self.active_g)
        ]

    def _kkt_system(self, idx: SceneSubset, ev, xs, grad_l, nh, ng, act, live) -> KKTSystem:
        """The KKT systems of the scenes ``idx``, shifted by ``ρ A_Wᵀ A_W``."""
        nt = idx.size
        ev_grad, ev_hess = ev.derivatives()
        hess = ev_hess.clone()
        if self.opts.exact_polish_hessian:
            for v, nu in zip(ev.eq + ev.ineq, nh + ng):
                if v.values.shape[1] > 0 and not is_affine(v.term):
                    h, index = window_hessian(v.term, xs, idx.take(self.y), nu)
                    hess.add_window_blocks(h, index)
        # H + ρ A_Wᵀ A_W and ∇ + ρ A_Wᵀ c_W: the same KKT solution (A_W dx = -c_W), but
        # well conditioned where only the constraints pin the trajectory
        # (terms without a working-set row add exact zeros to both sums: skipped)
        rows_sq = [term_jacobian(v).values.pow(2).sum((3, 4)) for v in ev.eq] + [
            term_jacobian(v).values.pow(2).sum((3, 4)) * a
            for v, a, on in zip(ev.ineq, act, live)
            if on
        ]
        counts = _summed(
            [xs.new_full((nt,), float(v.values[0].numel())) for v in ev.eq]
            + [a.flatten(1).sum(1).to(xs) for a, on in zip(act, live) if on],
            xs,
        )
        total = _summed([r.flatten(1).sum(1) for r in rows_sq], xs)
        rho = hess.diagonal().abs().mean(1) * counts.clamp(min=1) / total.clamp(min=1e-300)
        rho3 = rho[:, None, None]
        grad_f = ev_grad.clone()
        grad_aug = grad_l  # (the sweep's own: _sweep computes it for this system)
        for v in ev.eq:
            if v.values.shape[1] > 0:
                hess.add_gram(term_jacobian(v), rho3.expand_as(v.values))
                shift = term_jacobian(v).rmatvec(rho3 * v.values)
                grad_f += shift
                grad_aug += shift
        for v, a, on in zip(ev.ineq, act, live):
            if on:
                w = rho3 * a.to(v.values)
                hess.add_gram(term_jacobian(v), w)
                shift = term_jacobian(v).rmatvec(w * v.values)
                grad_f += shift
                grad_aug += shift
        return KKTSystem(
            hessian=hess,
            grad_f=grad_f,
            grad_l=grad_aug,
            eq_jac=[term_jacobian(v) for v in ev.eq],
            eq_values=[v.values for v in ev.eq],
            nu_h=nh,
            ineq_jac=[term_jacobian(v) for v in ev.ineq],
            ineq_values=[v.values for v in ev.ineq],
            nu_g=ng,
            active=act,
            rho=rho,
            damped=idx.take(self.damped),
            damping=idx.take(self.damping),
        )

    def _take_step(self, idx: SceneSubset, step, ev, live) -> None:
        """Apply the KKT step of the scenes ``idx`` where it succeeded; fail the others."""
        if step.damping is not None:
            entered = step.ok & (step.damping > 0)
            damping = idx.take(self.damping)
            new = torch.where(entered, step.damping.to(damping), damping)
            self.damping = _put(self.damping, idx, new)
        all_ok = bool(step.ok.all())
        if all_ok and idx.all:  # every scene steps (as at B = 1): nothing to index
            self._step_all(step, ev, live)
            return
        if not all_ok:
            self.failed[idx.index(~step.ok)] = True
        good_t = torch.nonzero(step.ok).flatten()
        done_t = idx.index(step.ok)
        if done_t.numel() > 0:
            self.xp[done_t, 1:] += step.dx[good_t]
            for j, (v, new) in enumerate(zip(ev.eq, step.nu_h)):
                if v.values.shape[1] > 0:
                    self.nu_h[j] = self.nu_h[j].index_put((done_t,), new[good_t])
            for j, (new, on) in enumerate(zip(step.nu_g, live)):
                if on:  # (a term without working-set rows keeps ν = 0 and no rows)
                    self.nu_g[j] = self.nu_g[j].index_put((done_t,), new[good_t])
                    # rows the dual step released (ν = 0 exactly) leave the active set
                    a = self.active[j]
                    self.active[j] = a.index_put((done_t,), a[done_t] & (new[good_t] != 0))
            self.nsteps[done_t] += 1
            self.attempt[done_t] += 1

    def _step_all(self, step, ev, live) -> None:
        """:meth:`_take_step` where every scene of the polish steps (the same sums)."""
        self.xp[:, 1:] += step.dx
        for j, (v, new) in enumerate(zip(ev.eq, step.nu_h)):
            if v.values.shape[1] > 0:
                self.nu_h[j] = new
        for j, (new, on) in enumerate(zip(step.nu_g, live)):
            if on:
                self.nu_g[j] = new
                self.active[j] = self.active[j] & (new != 0)
        self.nsteps += 1
        self.attempt += 1


def _put(dst: torch.Tensor, sub: SceneSubset, src: torch.Tensor) -> torch.Tensor:
    """``dst`` with the rows of the scenes ``sub`` replaced by ``src``: a new tensor (``src``
    itself where ``sub`` is every scene). The polish's multipliers, working sets and
    dampings are never written in place: the KKT systems of earlier steps hold them (and,
    where every scene steps, hold the state's own tensors, see :meth:`_Polish._sweep`)."""
    return src if sub.all else dst.index_put((sub.index_all(),), src)


def _summed(parts: list[torch.Tensor], like: torch.Tensor) -> torch.Tensor:
    """``Σ parts`` in order, ``(B,)`` zeros for none (``0 + p = p``: the first part is not
    added to a zero)."""
    if not parts:
        return like.new_zeros(like.shape[0])
    return sum(parts[1:], parts[0])
