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
from .model import Model
from .options import PlanOptions

__all__ = ["polish"]

_DIVERGED = 1e3
"""A scene's polish fails once its KKT residual exceeds this multiple of its first one: plain
Newton on the KKT conditions may raise the residual by a factor of ~100 on its way to a
solution, but beyond 1e3 it has left the region where it converges (measured on the iiwa7
FK task, 5 seeds x 8 scenes at T = 30 and 50: 1e8 took 3017 steps in all, 1e3 2657; on the
bench's 8 scenes at T = 30, 1e2 took 191 steps against 1e3's 170: it gives up a scene that
would have converged); where those fail too the augmented Lagrangian continues instead. This
limit serves the damped attempt of ``PlanOptions.polish_damped`` too (on the FK task, with
1e3 for the Newton attempt, 1e1 and 1e2 there took 1830 and 1304 batched evaluations over 4
seeds at T = 30, B = 8 and T = 20, B = 4, against 1e3's 1139)."""

_DIVERGED_FIRST = 1e1
"""The same limit for the plain Newton attempt where a damped one follows
(``PlanOptions.polish_damped``): a 10-fold rise already marks the zig-zag of Newton steps
through an indefinite region, and the damped attempt is the better bet from there (FK task,
the 80 scenes of ``bench plan --seeds 5``: 2153 steps with 1e3 here, 1876 with 1e1, 0 worse
than IPOPT either way; 4 seeds at T = 30, B = 8 and T = 20, B = 4: 1139 and 1018 batched
evaluations)."""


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
    iterate (the residual grew :data:`_DIVERGED_FIRST`-fold, or ``polish_iterations`` steps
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
    b = x.shape[0]
    dev = x.device
    tol_s, tol_v = opts.tol_stationarity, opts.tol_violation
    xp = x.clone()
    active = [a.clone() for a in active_g]
    nu_h = [v.clone() for v in lam_h]
    nu_g = [torch.where(a, v, torch.zeros_like(v)) for v, a in zip(lam_g, active)]
    failed = torch.zeros(b, dtype=torch.bool, device=dev)
    finished = torch.zeros_like(failed)
    changes = torch.zeros(b, dtype=torch.long, device=dev)
    nsteps = torch.zeros(b, dtype=torch.long, device=dev)
    best_res = x.new_full((b,), math.inf)
    best_x = xp.clone()
    best_h = [v.clone() for v in nu_h]
    best_g = [v.clone() for v in nu_g]
    # stationarity (at the multipliers returned: λ_g clamped at 0) and violation of the best
    # iterates, taken from the evaluation of the step that found them (no evaluation at the end)
    best_stat = x.new_full((b,), math.inf)
    best_viol = x.new_full((b,), math.inf)
    first_res = x.new_full((b,), math.inf)
    prev_res = x.new_full((b,), math.inf)
    # a scene whose plain Newton steps fail (no iterate passed the checks) starts once more
    # from its first iterate, now with damped steps where the reduced Hessian is indefinite
    # (``damped``, see the backend's kkt_step); ``attempt``: its steps since it (re)started
    damped = torch.zeros_like(failed)
    attempt = torch.zeros_like(nsteps)
    # per scene the relative δ of its last damped step: the next search for δ starts there
    damping = x.new_zeros(b)
    for _ in range(2 * opts.polish_iterations + 2):
        # only the scenes still iterating are evaluated and stepped (``cur``: their indices)
        cur = torch.nonzero(~finished & ~failed).flatten()
        if cur.numel() == 0:
            break
        nc = cur.numel()
        xs = xp[cur]
        nh = [v[cur] for v in nu_h]
        ng = [v[cur] for v in nu_g]
        act = [a[cur] for a in active]
        ev = model.evaluate(xs, scenes[cur], derivatives=True, curvature=opts.exact_polish_hessian)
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
        first_res[cur] = torch.where(torch.isinf(first_res[cur]), res, first_res[cur])
        limit = torch.where(damped[cur] | (not opts.polish_damped), _DIVERGED, _DIVERGED_FIRST)
        fail_c = ~torch.isfinite(res) | (res > limit * (1.0 + first_res[cur]))
        solved_a = (stat <= 0.5 * tol_s) & (c_act <= 0.5 * tol_v) & ~fail_c
        # no scene solved (most sweeps): no active-set change, no new best iterate
        any_solved = bool(solved_a.any())
        # primal-dual active-set check where the equality-constrained problem is solved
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
        good = solved_a & ~wrong
        better = good & (res < best_res[cur])
        if any_solved and bool(better.any()):
            bi_ = cur[better]
            best_res[bi_] = res[better]
            best_x[bi_] = xs[better]
            for dst, src in zip(best_h + best_g, nh + ng):
                dst[bi_] = src[better]
            stat_r = stat
            if any(bool((v < 0).any()) for v in ng):
                clamped = [v.clamp(min=0) for v in ng]
                stat_r = lagrangian_gradient(ev, nh, clamped).abs().flatten(1).amax(1)
            best_stat[bi_] = stat_r[better]
            best_viol[bi_] = violation(ev)[better]
        fin_c = good & ((res <= 1e-3) | (res > 0.1 * prev_res[cur]))
        fin_c |= ~good & torch.isfinite(best_res[cur]) & ~fail_c  # got worse again
        prev_c = prev_res[cur]
        if any_solved and bool(wrong.any()):
            changes[cur] += wrong.long()
            fail_c |= changes[cur] > opts.polish_active_set_changes
            for j, (drop, add) in enumerate(zip(drops, adds)):
                act[j] = (act[j] & ~drop) | add
                ng[j] = torch.where(act[j], ng[j], torch.zeros_like(ng[j]))
                active[j][cur] = act[j]
                nu_g[j][cur] = ng[j]
            live = [v.values.shape[1] > 0 and bool(a.any()) for v, a in zip(ev.ineq, act)]
            grad_l = lagrangian_gradient(ev, nh, ng)
            prev_c = torch.where(wrong, math.inf, prev_c)
        prev_res[cur] = torch.where(fin_c | fail_c | wrong, prev_c, res)
        # an attempt ends after ``polish_iterations`` steps: with its best iterate if any
        out_c = (attempt[cur] >= opts.polish_iterations) & ~fin_c & ~fail_c
        has_best = torch.isfinite(best_res[cur])
        fin_c |= out_c & has_best
        fail_c |= out_c & ~has_best
        finished[cur] |= fin_c
        failed[cur] |= fail_c
        again = cur[fail_c & ~has_best & ~damped[cur]] if opts.polish_damped else cur[:0]
        if again.numel() > 0:
            _restart(again, x, xp, lam_h, nu_h, lam_g, nu_g, active_g, active)
            failed[again] = False
            damped[again] = True
            changes[again] = 0
            attempt[again] = 0
            prev_res[again] = math.inf
            first_res[again] = math.inf
            damping[again] = 0.0
        todo = torch.nonzero(~fin_c & ~fail_c).flatten()  # into cur
        if todo.numel() == 0:
            continue
        if todo.numel() < nc:
            ev = sub_evaluation(ev, todo)
            xs, grad_l = xs[todo], grad_l[todo]
            nh, ng, act = select(nh, todo), select(ng, todo), select(act, todo)
        nt = todo.numel()
        ev_grad, ev_hess = ev.derivatives()
        hess = ev_hess.clone()
        if opts.exact_polish_hessian:
            for v, nu in zip(ev.eq + ev.ineq, nh + ng):
                if v.values.shape[1] > 0 and not is_affine(v.term):
                    h, index = window_hessian(v.term, xs, model.y[scenes[cur[todo]]], nu)
                    hess.add_window_blocks(h, index)
        # H + ρ A_Wᵀ A_W and ∇ + ρ A_Wᵀ c_W: the same KKT solution (A_W dx = -c_W), but
        # well conditioned where only the constraints pin the trajectory
        # (terms without a working-set row add exact zeros to both sums: skipped)
        rows_sq = [term_jacobian(v).values.pow(2).sum((3, 4)) for v in ev.eq] + [
            term_jacobian(v).values.pow(2).sum((3, 4)) * a
            for v, a, on in zip(ev.ineq, act, live)
            if on
        ]
        counts = sum(
            [xs.new_full((nt,), float(v.values[0].numel())) for v in ev.eq]
            + [a.flatten(1).sum(1).to(xs) for a, on in zip(act, live) if on],
            xs.new_zeros(nt),
        )
        total = sum([r.flatten(1).sum(1) for r in rows_sq], xs.new_zeros(nt))
        rho = hess.diagonal().abs().mean(1) * counts.clamp(min=1) / total.clamp(min=1e-300)
        rho3 = rho[:, None, None]
        grad_f = ev_grad.clone()
        grad_aug = grad_l.clone()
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

        system = KKTSystem(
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
            damped=damped[cur[todo]],
            damping=damping[cur[todo]],
        )
        step = backend.kkt_step(system)
        if step.damping is not None:
            entered = step.ok & (step.damping > 0)
            damping[cur[todo[entered]]] = step.damping[entered].to(damping)
        failed[cur[todo[~step.ok]]] = True
        good_t = torch.nonzero(step.ok).flatten()
        done_t = cur[todo[good_t]]
        if done_t.numel() > 0:
            xp[done_t, 1:] += step.dx[good_t]
            for v, nu, new in zip(ev.eq, nu_h, step.nu_h):
                if v.values.shape[1] > 0:
                    nu[done_t] = new[good_t]
            for nu, a, new, on in zip(nu_g, active, step.nu_g, live):
                if on:  # (a term without working-set rows keeps ν = 0 and no rows)
                    nu[done_t] = new[good_t]
                    # rows the dual step released (ν = 0 exactly) leave the active set
                    a[done_t] &= new[good_t] != 0
            nsteps[done_t] += 1
            attempt[done_t] += 1
    final_g = [nu.clamp(min=0) for nu in best_g]
    ok = torch.isfinite(best_res) & (best_stat <= tol_s) & (best_viol <= tol_v)
    return ok, best_x, best_h, final_g, best_stat, best_viol, nsteps


def _restart(idx, x, xp, lam_h, nu_h, lam_g, nu_g, active_g, active) -> None:
    """Scenes ``idx`` back to the polish's first iterate (in place on ``xp``, ``ν``, ``W``)."""
    xp[idx] = x[idx]
    for dst, src in zip(nu_h, lam_h):
        dst[idx] = src[idx]
    for dst, src, a_dst, a_src in zip(nu_g, lam_g, active, active_g):
        a_dst[idx] = a_src[idx]
        dst[idx] = torch.where(a_src[idx], src[idx], torch.zeros_like(src[idx]))
