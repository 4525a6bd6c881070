"""The augmented Lagrangian: its merit, multiplier updates, inner and outer loops.

See :mod:`torchikkt.plan.solver` for the method. :class:`ALSolver` runs the outer loop
(multiplier and penalty updates, stall detection, the KKT polish of
:mod:`torchikkt.plan.polish`) around a damped Gauss-Newton / Newton inner loop with an Armijo
line search; every scene keeps its own ``μ``, damping and multipliers.
"""

from __future__ import annotations

import math
from typing import Any

import torch

from ..progress import report, watched
from .backends import LinearSolver
from .banded import BlockBandedMatrix
from .evaluation import (
    Evaluation,
    al_merit,
    al_multipliers,
    is_affine,
    lagrangian_gradient,
    merge_evaluations,
    select,
    sub_evaluation,
    term_jacobian,
    violation,
    window_hessian,
)
from .feasibility import certify
from .line_search import LineSearch, SceneSubset
from .model import Model
from .options import PlanOptions
from .polish import polish
from .stalls import slow_scenes, stop_slow
from .steps import StepSolver

GROW_STATIONARITY = 1e3
"""μ grows only where the stationarity is within this factor of the inner tolerance ω, or after
three outer iterations in a row without the violation falling (issue 22): μ raised after inner
loops that stopped far from their minimizers only worsens their conditioning (iiwa7 wide, T = 30,
B = 64: scene 30's μ went 1.8e2 → 1.8e10, its stationarity 1e-2..1e1, to max_iterations)."""


class ALState:
    """Per-scene state of the AL iterations (all tensors over the batch ``B``)."""

    def __init__(self, x, lam_h, lam_g, opts: PlanOptions):
        b = x.shape[0]
        like = x.new_zeros(b)
        self.x = x
        self.lam_h = lam_h
        self.lam_g = lam_g
        self.mu = like + opts.mu_init
        self.mu_max = like + opts.mu_max
        self.damping = like + opts.damping_init
        self.radius = like + math.inf
        self.newton_damping = like.clone()
        self.omega = like + max(opts.inner_tol_init, opts.tol_stationarity)
        self.iterations = torch.zeros(b, dtype=torch.long, device=x.device)
        self.done = torch.zeros(b, dtype=torch.bool, device=x.device)
        self.stalled = torch.zeros(b, dtype=torch.bool, device=x.device)
        self.stall_count = torch.zeros(b, dtype=torch.long, device=x.device)
        self.mark_step = torch.zeros(b, dtype=torch.long, device=x.device)  # plan/stalls.py
        self.mark_stationarity, self.mark_violation = like + math.inf, like + math.inf
        self.inner_stuck = torch.zeros(b, dtype=torch.bool, device=x.device)
        self.infeasible = torch.zeros(b, dtype=torch.bool, device=x.device)
        self.grow_count = torch.zeros(b, dtype=torch.long, device=x.device)
        self.feasibility_tries = torch.zeros(b, dtype=torch.long, device=x.device)
        self.messages: dict[int, str] = {}  # scene -> why it stopped (infeasible ones)
        self.prev_violation = like + math.inf
        self.prev_stationarity = like + math.inf
        self.prev_active: list[torch.Tensor] | None = None
        self.objective = like.clone()
        self.violation = like + math.inf
        self.stationarity = like + math.inf


class _InnerLoop:
    """The state of one inner loop over some scenes (copies of :class:`ALState`'s entries)."""

    def __init__(self, st: ALState, scenes: torch.Tensor, skip: int) -> None:
        x = st.x[scenes]
        self.x = x
        self.lam_h, self.lam_g = select(st.lam_h, scenes), select(st.lam_g, scenes)
        self.mu, self.damping, self.omega = (
            st.mu[scenes],
            st.damping[scenes].clone(),
            st.omega[scenes],
        )
        self.iters = st.iterations[scenes].clone()
        self.radius = st.radius[scenes].clone()
        self.ndamp = st.newton_damping[scenes].clone()
        b = x.shape[0]
        self.slow = torch.zeros(b, dtype=torch.bool, device=x.device)
        self.gn_gnorm = x.new_full((b,), math.inf)
        self.since_fail = torch.full((b,), skip, dtype=torch.long, device=x.device)
        self.running = torch.ones(b, dtype=torch.bool, device=x.device)
        self.stuck = torch.zeros(b, dtype=torch.bool, device=x.device)
        self.g0: torch.Tensor | None = None
        self.ev_all: Evaluation
        self.merit: torch.Tensor


class ALSolver:
    """The augmented-Lagrangian iterations of one planning call.

    Args:
        model: the evaluation model of the call's scenes.
        y: ``(B, p)`` the scenes.
        opts: the options.
        backend: the linear-algebra backend.
    """

    def __init__(
        self, model: Model, y: torch.Tensor, opts: PlanOptions, backend: LinearSolver
    ) -> None:
        self.model = model
        self.y = y
        self.opts = opts
        self.backend = backend
        self.steps = StepSolver(opts, backend)
        self.line_search = LineSearch(model, opts)

    # --- inner loop -------------------------------------------------------------------

    def inner(self, st: ALState, scenes: torch.Tensor) -> Evaluation:
        """Minimize the AL function for the given scenes (indices), in place on ``st``.

        Per-scene quantities are indexed only where some scenes stopped (:class:`SceneSubset`): in
        the common case that all of them go on, a step is a few dozen tensor operations.

        Returns:
            The evaluation (with derivatives) at the final iterates of ``scenes``.
        """
        ekw = self._eval_options()
        s = _InnerLoop(st, scenes, self.opts.inner.newton_skip)
        s.ev_all = self.model.evaluate(s.x, scenes, derivatives=True, **ekw)
        s.merit = al_merit(s.ev_all, s.lam_h, s.lam_g, s.mu)
        for _ in range(self.opts.max_inner):
            if not self._inner_step(s, scenes, ekw):
                break
        st.x[scenes] = s.x
        st.damping[scenes] = s.damping
        st.radius[scenes] = s.radius
        st.newton_damping[scenes] = s.ndamp
        st.iterations[scenes] = s.iters
        st.inner_stuck[scenes] = s.stuck
        return s.ev_all

    def _inner_step(self, s: _InnerLoop, scenes: torch.Tensor, ekw: dict[str, bool]) -> bool:
        """One step of the inner loop for its running scenes; ``False`` once none runs."""
        opts = self.opts
        cur = SceneSubset.of(s.running)
        if cur.empty:
            return False
        ev = cur.eval(s.ev_all)
        lh, lg, m_c = cur.take_all(s.lam_h), cur.take_all(s.lam_g), cur.take(s.mu)
        nu_h, nu_g = al_multipliers(ev, lh, lg, m_c)
        grad = lagrangian_gradient(ev, nu_h, nu_g)
        gnorm = grad.abs().flatten(1).amax(1)
        if s.g0 is None:  # the first step: every scene runs
            s.g0 = gnorm.clone()
        target = torch.maximum(cur.take(s.omega), opts.inner_rtol * cur.take(s.g0))
        go = (gnorm > target) & (cur.take(s.iters) < opts.max_iterations)
        if not bool(go.all()):
            s.running[cur.index(~go)] = False
            if not bool(go.any()):
                return False
            keep = torch.nonzero(go).flatten()
            cur = cur.sub(keep)
            grad, ev, gnorm = grad[keep], sub_evaluation(ev, keep), gnorm[keep]
            lh, lg, m_c = select(lh, keep), select(lg, keep), m_c[keep]
            nu_h, nu_g = select(nu_h, keep), select(nu_g, keep)
        hess = self._al_hessian(ev, m_c, nu_g)
        step, solved, dmp = self._direction(s, cur, scenes, ev, hess, grad, gnorm, nu_h + nu_g, ekw)
        found = self.line_search.search(
            cur.take(s.x),
            cur.take(scenes),
            cur.take(s.merit),
            grad,
            step,
            solved,
            (lh, lg, m_c),
            ekw,
        )
        self._apply(s, cur, scenes, step, dmp, *found)
        return True

    def _al_hessian(self, ev: Evaluation, m_c: torch.Tensor, nu_g: list[torch.Tensor]):
        """The Gauss-Newton matrix of the AL function: the cost's plus ``μ Jᵀ J`` of the
        equality rows and of the inequality rows with ``λ_g + μ g > 0``."""
        prep = self.model.prepared
        hess = ev.derivatives()[1].clone()
        mrow = m_c[:, None, None]
        if prep.eq_gram is not None:  # μ Σ J_hᵀ J_h of the affine equalities, constant
            hess.data += m_c[:, None, None, None, None] * prep.eq_gram.data
        for i, v in enumerate(ev.eq):
            if i not in prep.const_eq:
                hess.add_gram(term_jacobian(v), mrow.expand_as(v.values))
        fused = prep.fused
        if fused.ineq is not None:  # the stacked affine inequalities: one product
            act = fused.flat(nu_g, fused.ineq_pos) > 0
            hess.data.view(act.shape[0], -1).add_(fused.ineq.gram(m_c[:, None] * act.to(m_c)))
        for i, (v, nu) in enumerate(zip(ev.ineq, nu_g)):
            if i not in fused.ineq_pos:
                hess.add_gram(term_jacobian(v), mrow * (nu > 0).to(nu))
        return hess

    def _direction(self, s, cur, scenes, ev, hess, grad, gnorm, nus, ekw):
        """The step of the running scenes ``cur``: ``(step, solved, dampings)``.

        With ``second_order`` True the Newton matrix (``hess`` plus the second derivatives),
        with False the Gauss-Newton one, with ``"auto"`` the per-scene choice of
        :meth:`~torchikkt.plan.steps.StepSolver.chosen_step`.
        """
        opts, split = self.opts, ekw["split_curvature"]
        # second_order="auto": which scenes try the Newton matrix at their damping (the
        # first step; after a failed attempt, once inner.newton_skip steps went without) and
        # which fall back on it at their remembered damping (slow Gauss-Newton progress)
        try_newton: torch.Tensor | None = None
        sl: torch.Tensor | None = None
        first: torch.Tensor | None = None
        with_curv = True
        if split:
            first = cur.take(s.iters) == 0
            sl = cur.take(s.slow) | (gnorm > opts.inner.gn_slow * cur.take(s.gn_gnorm))
            cur.put(s.slow, sl)
            try_newton = first | (cur.take(s.since_fail) >= opts.inner.newton_skip)
            with_curv = bool((try_newton | sl).any())
        # the second derivatives: into ``hess`` (Newton), or kept apart in ``curv`` for the
        # per-scene choice of second_order="auto"
        # (``curv`` is the evaluation's own until window blocks are added: copied then)
        curv = ev.curv_f if split else None
        if ekw["curvature"] and with_curv:
            xc = cur.take(s.x)
            for v, nu in zip(ev.eq + ev.ineq, nus):
                if v.values.shape[1] > 0 and not is_affine(v.term):
                    h, index = window_hessian(v.term, xc, self.y[cur.take(scenes)], nu)
                    if not split:
                        hess.add_window_blocks(h, index)
                    else:
                        if curv is None:
                            curv = BlockBandedMatrix(torch.zeros_like(hess.data))
                        elif curv is ev.curv_f:
                            curv = curv.clone()
                        curv.add_window_blocks(h, index)
        if first is None or sl is None or try_newton is None or curv is None:
            return self.steps.damped_step(hess, grad, cur.take(s.damping).clone())
        if not with_curv:  # every scene takes a Gauss-Newton step
            out = self.steps.gn_step(hess, grad, cur.take(s.damping).clone(), cur.take(s.radius))
            cur.put(s.gn_gnorm, gnorm)
            cur.add(s.since_fail, 1)
            return out
        step, solved, dmp, nd, used_gn, failed_n = self.steps.chosen_step(
            hess,
            curv,
            grad,
            cur.take(s.damping).clone(),
            first,
            cur.take(s.radius),
            cur.take(s.ndamp).clone(),
            sl,
            try_newton,
        )
        cur.put(s.ndamp, (nd * opts.damping_decrease).clamp(min=opts.damping_min))
        cur.put(s.gn_gnorm, torch.where(used_gn, gnorm, math.inf))
        cur.put(s.since_fail, torch.where(failed_n, 0, cur.take(s.since_fail) + 1))
        return step, solved, dmp

    def _apply(self, s, cur, scenes, step, dmp, tiny, alpha, accepted, new_merit, full_ev, first):
        """Take the accepted steps, update the dampings, stop the scenes that cannot go on.

        ``full_ev``, ``first``: the line search's evaluation with derivatives of some full
        steps and each running scene's row there (``-1``: it did not take a full step
        evaluated so), see :meth:`~torchikkt.plan.line_search.LineSearch.search`.
        """
        opts = self.opts
        x = s.x
        if full_ev is not None and cur.all and bool((first >= 0).all()):
            # every scene took its full step: the evaluation there is the new one
            x[:, 1:] += step  # the same arithmetic as the trial point
            cur.put(s.radius, opts.inner.gn_step_growth * step.flatten(1).norm(dim=1))
            s.merit = new_merit.clone()
            dmp = (dmp * opts.damping_decrease).clamp(min=opts.damping_min)
            cur.put(s.damping, dmp.clamp(max=opts.damping_max))
            cur.add(s.iters, 1)
            s.ev_all = full_ev
            return
        acc = torch.nonzero(accepted).flatten()
        if acc.numel() > 0:
            ca = cur.index(accepted)
            xa = x[ca].clone()
            xa[:, 1:] += alpha[acc, None, None] * step[acc]
            x[ca] = xa
            s.radius[ca] = opts.inner.gn_step_growth * alpha[acc] * step[acc].flatten(1).norm(dim=1)
            s.merit[ca] = new_merit[acc]
            full = alpha[acc] == 1.0
            short = alpha[acc] < 0.1
            da = dmp[acc]
            dmp[acc] = torch.where(
                full,
                (da * opts.damping_decrease).clamp(min=opts.damping_min),
                torch.where(short, da * opts.damping_increase, da),
            )
        failed = ~accepted & ~tiny
        dmp = torch.where(failed, dmp * opts.damping_increase, dmp)
        cur.add(s.iters, 1)
        # scenes that cannot progress any more stop their inner loop
        done_now = tiny | (dmp > opts.damping_max)
        di = cur.index(done_now)
        s.stuck[di] = True
        s.running[di] = False
        cur.put(s.damping, dmp.clamp(max=opts.damping_max))
        if acc.numel() > 0:
            # re-evaluate only where x changed (other scenes keep their evaluation), and
            # there only where the line search has no evaluation with derivatives
            ev = s.ev_all
            known = accepted & (first >= 0) if full_ev is not None else accepted & False
            if bool(known.any()):
                rows = first[known]
                ev = merge_evaluations(ev, sub_evaluation(full_ev, rows), cur.index(known))
            rest = accepted & ~known
            if bool(rest.any()):
                ev = self._refresh(ev, x, scenes, cur.index(rest))
            s.ev_all = ev

    def _eval_options(self) -> dict[str, bool]:
        """The inner loop's evaluation: with second derivatives (``second_order`` True or
        ``"auto"``), and those of the cost apart from its Gauss-Newton matrix (``"auto"``)."""
        mode = self.opts.second_order
        return {"curvature": mode is not False, "split_curvature": mode == "auto"}

    def _refresh(self, ev_all: Evaluation, x, scenes, changed) -> Evaluation:
        """``ev_all`` with the scenes ``changed`` evaluated anew at ``x``."""
        ekw = self._eval_options()
        if changed.numel() == x.shape[0]:
            return self.model.evaluate(x, scenes, derivatives=True, **ekw)
        new = self.model.evaluate(x[changed], scenes[changed], derivatives=True, **ekw)
        return merge_evaluations(ev_all, new, changed)

    # --- outer loop -------------------------------------------------------------------

    def run(self, st: ALState) -> list[dict[str, Any]]:
        opts, problem = self.opts, self.model.problem
        history: list[dict[str, Any]] = []
        # affine constraints: the infeasibility check is exact and cheap, so it runs after the
        # first outer iteration already (elsewhere where the violation stops falling)
        affine = all(is_affine(t) for t in problem.equalities + problem.inequalities)
        for outer in range(opts.max_outer):
            scenes = torch.nonzero(~st.done).flatten()
            if scenes.numel() == 0:
                break
            sub = SceneSubset(None if scenes.numel() == st.done.numel() else scenes, scenes.numel())
            # the inner loop's evaluation is at the final iterates already
            ev = self.inner(st, scenes)
            lh, lg = sub.take_all(st.lam_h), sub.take_all(st.lam_g)
            mu = sub.take(st.mu).clone()  # the penalty of this iteration (st.mu is updated)
            new_h, new_g = al_multipliers(ev, lh, lg, mu)
            viol = violation(ev)
            stat = lagrangian_gradient(ev, new_h, new_g).abs().flatten(1).amax(1)
            for tgt, src in zip(st.lam_h + st.lam_g, new_h + new_g):
                sub.put(tgt, src)
            sub.put(st.objective, ev.f)
            sub.put(st.violation, viol)
            sub.put(st.stationarity, stat)
            conv = (viol <= opts.tol_violation) & (stat <= opts.tol_stationarity)
            polished = self._polish(st, sub, scenes, ev, (new_h, new_g), viol, conv)
            conv = conv | polished
            active_now = [(g > 0) for g in new_g]
            # bookkeeping, penalty update, stall detection
            st.done[scenes[conv]] = True
            if st.prev_active is None:
                st.prev_active = [a.clone() for a in active_now]
            for dst, a in zip(st.prev_active, active_now):
                sub.put(dst, a)
            prev_v, prev_s = sub.take(st.prev_violation), sub.take(st.prev_stationarity)
            # μ grows where the violation stays although the subproblem was solved (near ω)
            stays = (viol > opts.violation_decrease * prev_v) & (viol > opts.tol_violation)
            solved = stat <= GROW_STATIONARITY * sub.take(st.omega)
            grow = stays & (solved | (sub.take(st.grow_count) >= 2))
            mu_max = sub.take(st.mu_max)
            sub.put(st.mu, torch.where(grow, torch.minimum(mu * opts.mu_factor, mu_max), mu))
            no_progress = (viol >= 0.99 * prev_v) & (stat >= 0.99 * prev_s)
            limited = (mu >= mu_max) | sub.take(st.inner_stuck)
            count = torch.where(no_progress & limited, sub.take(st.stall_count) + 1, 0)
            sub.put(st.stall_count, count)
            stall = (count >= opts.stall_outer) & ~conv
            st.stalled[scenes[stall]] = True
            st.done[scenes[stall]] = True
            slow = slow_scenes(self.model, opts, st, sub, viol, stat) & ~conv & ~stall
            stop_slow(self.model, opts, st, scenes[slow])
            stall |= slow
            count = torch.where(stays, sub.take(st.grow_count) + 1, 0)
            sub.put(st.grow_count, count)
            ask = ~conv & ~stall & ((count >= 1) | (outer == 0 and affine))
            certify(self.model, opts, self.backend, st, scenes[ask], self.y, viol[ask])
            sub.put(st.prev_violation, torch.minimum(viol, prev_v))
            sub.put(st.prev_stationarity, torch.minimum(stat, prev_s))
            sub.put(
                st.omega,
                (sub.take(st.omega) * opts.inner_tol_factor).clamp(min=opts.tol_stationarity),
            )
            out_budget = sub.take(st.iterations) >= opts.max_iterations
            st.done[scenes[out_budget & ~conv]] = True
            history.append(self.record(st, outer, scenes[polished], viol, stat))
        return history

    def _polish(self, st, sub, scenes, ev, new, viol, conv) -> torch.Tensor:
        """The KKT polish of the scenes ``sub`` that did not converge, where their violation is
        small or their active set did not change; ``(k,)`` bool: the scenes it solved."""
        opts, model = self.opts, self.model
        new_h, new_g = new
        polished = torch.zeros_like(conv)
        if not opts.polish or bool(conv.all()):
            return polished
        same = torch.zeros_like(conv) if st.prev_active is None else torch.ones_like(conv)
        if st.prev_active is not None:
            for g, a_prev in zip(new_g, st.prev_active):
                same &= ((g > 0) == sub.take(a_prev)).flatten(1).all(1)
        idx = torch.nonzero(~conv & ((viol <= opts.polish_start) | same)).flatten()
        if idx.numel() == 0:
            return polished
        act = [
            (g[idx] > 0) | (v.values[idx] > -opts.polish_active_tol) for g, v in zip(new_g, ev.ineq)
        ]
        x = sub.take(st.x)[idx]
        res = polish(
            model, opts, self.backend, x, scenes[idx], select(new_h, idx), select(new_g, idx), act
        )
        pok, px, ph, pg, pstat, pviol, psteps = res
        tgt = scenes[idx]
        st.iterations[tgt] += psteps
        good = torch.nonzero(pok).flatten()
        tg = tgt[good]
        st.x[tg] = px[good]
        for dst, src in zip(st.lam_h + st.lam_g, ph + pg):
            dst[tg] = src[good]
        st.stationarity[tg] = pstat[good]
        st.violation[tg] = pviol[good]
        if tg.numel() > 0:
            st.objective[tg] = model.objective(px[good], tg)
        polished[idx[good]] = True
        return polished

    @staticmethod
    def record(
        st: ALState, outer: int, polished: torch.Tensor, viol: torch.Tensor, stat: torch.Tensor
    ) -> dict[str, Any]:
        """The history entry of one outer iteration, and its progress report (if watched)."""
        if watched("plan.progress"):  # a progress bar (torchikkt.progress); else no syncs
            report(
                "plan.progress",
                outer=outer,
                done=int(st.done.sum()),
                total=int(st.done.numel()),
                violation=float(viol.max()),
                stationarity=float(stat.max()),
            )
        return {
            "outer": outer,
            "objective": st.objective.tolist(),
            "violation": st.violation.tolist(),
            "stationarity": st.stationarity.tolist(),
            "mu": st.mu.tolist(),
            "polished": polished.tolist(),
        }
