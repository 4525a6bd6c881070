"""The augmented Lagrangian: its merit, multiplier updates, inner and outer loops.

See :mod:`torchikkt.plan.solver` for the method. :class:`ALSolver` runs the outer loop
(multiplier and penalty updates, stall detection, the KKT polish of
:mod:`torchikkt.plan.polish`) around a damped Gauss-Newton / Newton inner loop with an Armijo
line search; every scene keeps its own ``μ``, damping and multipliers.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import torch

from ..problem.terms import TermValue
from .backends import LinearSolver
from .banded import BlockBandedMatrix
from .evaluation import (
    Evaluation,
    al_merit,
    al_multipliers,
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
from .polish import polish

_GN_STEP_GROWTH = 10.0
"""With ``second_order="auto"``, a Gauss-Newton step (taken where the Newton matrix is
indefinite) is at most this many times as long as the scene's last accepted step. Where the
Newton matrix is indefinite, the Gauss-Newton model ignores the negative curvature and its
step can be very long: on a 1-D reach of ``sin(x) = 0.3`` from starts near ``π/2`` it jumps a
period away into a worse local minimum (3 of 9 starts uncapped, 0 with 4 or 10, 1 with 30,
where Newton finds the near one on all 9). A factor of 4 kept the door's minima too but took
683 steps on its 8 scenes (10: 354, uncapped: 363, Newton: 414); FK bench rows at T = 20 / 30,
B = 4 / 8: 70 / 116 steps with 10 and without a cap (Newton: 145 / 170)."""


_GN_SLOW = 0.7
"""With ``second_order="auto"``, a scene whose Gauss-Newton step left more than this fraction
of its gradient (``‖∇ L_A‖∞``) falls back on the Newton matrix at its remembered damping (the
one its first step needed, decreasing by ``damping_decrease`` per step, raised by
``damping_increase`` where that is indefinite) for the rest of the inner loop, instead of
Gauss-Newton: Gauss-Newton converges linearly where the constraints' and the cost's second
derivatives matter. FK bench rows T = 30 / 20 / 50, B = 8 / 4 / 8: 113 / 75 / 97 steps with
0.7, 117 / 75 / 105 with 0.5, 180 / 75 / 153 with 0.3, 110 / 78 / 98 with 0.9 and 112 / 71 /
109 without the fall-back (Newton: 147 / 82 / 177)."""

_NEWTON_SKIP = 1
"""With ``second_order="auto"``, after a failed attempt at the Newton matrix at a scene's
current damping (indefinite), the scene skips that attempt on this many steps, saving a
factorization, and the second derivatives where no scene of the step needs them. FK bench
rows (T = 30 / 20 / 50, with ``_GN_SLOW`` 0.5): 117 / 75 / 105 steps with 1, 128 / 87 / 106
with 2, 127 / 91 / 105 with no retry, 126 / 80 / 108 with 0 (an attempt on every step); CPU
time lowest with 1."""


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
        self.inner_stuck = torch.zeros(b, dtype=torch.bool, device=x.device)
        self.prev_violation = like + math.inf
        self.prev_stationarity = like + math.inf
        self.prev_active: list[torch.Tensor] | None = None
        self.objective = like.clone()
        self.violation = like + math.inf
        self.stationarity = like + math.inf


class _Subset:
    """Some of the scenes of a batch: their indices, or all of them (then nothing is indexed).

    Nested subsets (:meth:`sub`) keep the indices into the outermost batch.
    """

    __slots__ = ("all", "idx", "size")

    def __init__(self, idx: torch.Tensor | None, size: int) -> None:
        self.idx = idx
        self.all = idx is None
        self.size = size

    @classmethod
    def of(cls, mask: torch.Tensor) -> _Subset:
        """The scenes where ``mask (B,)`` holds."""
        if bool(mask.all()):
            return cls(None, mask.numel())
        idx = torch.nonzero(mask).flatten()
        return cls(idx, idx.numel())

    @property
    def empty(self) -> bool:
        return self.size == 0

    def index_all(self) -> torch.Tensor:
        """The indices of these scenes (also where they are all of them)."""
        return torch.arange(self.size) if self.idx is None else self.idx

    def take(self, t: torch.Tensor) -> torch.Tensor:
        """``t`` of these scenes (``t`` itself, not a copy, when they are all)."""
        return t if self.idx is None else t[self.idx]

    def take_all(self, items: list[torch.Tensor]) -> list[torch.Tensor]:
        return items if self.idx is None else select(items, self.idx)

    def eval(self, ev: Evaluation) -> Evaluation:
        return ev if self.idx is None else sub_evaluation(ev, self.idx)

    def index(self, mask: torch.Tensor) -> torch.Tensor:
        """Outer indices of the scenes of this subset where ``mask`` (over the subset) holds."""
        inner = torch.nonzero(mask).flatten()
        return inner if self.idx is None else self.idx[inner]

    def sub(self, keep: torch.Tensor) -> _Subset:
        """The subset of these scenes at positions ``keep``."""
        return _Subset(keep if self.idx is None else self.idx[keep], keep.numel())

    def put(self, dst: torch.Tensor, src: torch.Tensor) -> None:
        if self.idx is None:
            dst.copy_(src)
        else:
            dst[self.idx] = src

    def add(self, dst: torch.Tensor, value) -> None:
        if self.idx is None:
            dst += value
        else:
            dst[self.idx] += value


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

    # --- inner loop -------------------------------------------------------------------

    def inner(self, st: ALState, scenes: torch.Tensor) -> Evaluation:
        """Minimize the AL function for the given scenes (indices), in place on ``st``.

        Per-scene quantities are indexed only where some scenes stopped (:class:`_Subset`): in
        the common case that all of them go on, a step is a few dozen tensor operations.

        Returns:
            The evaluation (with derivatives) at the final iterates of ``scenes``.
        """
        opts, model = self.opts, self.model
        x = st.x[scenes]
        lam_h, lam_g = select(st.lam_h, scenes), select(st.lam_g, scenes)
        mu, damping, omega = st.mu[scenes], st.damping[scenes].clone(), st.omega[scenes]
        iters = st.iterations[scenes].clone()
        radius = st.radius[scenes].clone()
        ndamp = st.newton_damping[scenes].clone()
        b = x.shape[0]
        slow = torch.zeros(b, dtype=torch.bool, device=x.device)
        gn_gnorm = x.new_full((b,), math.inf)
        since_fail = torch.full((b,), _NEWTON_SKIP, dtype=torch.long, device=x.device)
        running = torch.ones(b, dtype=torch.bool, device=x.device)
        stuck = torch.zeros(b, dtype=torch.bool, device=x.device)
        ekw = self._eval_options()
        split = ekw["split_curvature"]
        ev_all = model.evaluate(x, scenes, derivatives=True, **ekw)
        merit = al_merit(ev_all, lam_h, lam_g, mu)
        g0: torch.Tensor | None = None
        # derivatives cost no more than values (every term affine, constant Hessian): the line
        # search evaluates them at its trial points, and an accepted one needs no re-evaluation
        cheap = model.affine
        prep = model.prepared
        for _ in range(opts.max_inner):
            cur = _Subset.of(running)
            if cur.empty:
                break
            ev = cur.eval(ev_all)
            lh, lg, m_c = cur.take_all(lam_h), cur.take_all(lam_g), cur.take(mu)
            nu_h, nu_g = al_multipliers(ev, lh, lg, m_c)
            grad = lagrangian_gradient(ev, nu_h, nu_g)
            gnorm = grad.abs().flatten(1).amax(1)
            if g0 is None:  # the first step: every scene runs
                g0 = gnorm.clone()
            target = torch.maximum(cur.take(omega), opts.inner_rtol * cur.take(g0))
            go = (gnorm > target) & (cur.take(iters) < opts.max_iterations)
            if not bool(go.all()):
                running[cur.index(~go)] = False
                if not bool(go.any()):
                    break
                keep = torch.nonzero(go).flatten()
                cur = cur.sub(keep)
                grad, ev, gnorm = grad[keep], sub_evaluation(ev, keep), gnorm[keep]
                lh, lg, m_c = select(lh, keep), select(lg, keep), m_c[keep]
                nu_h, nu_g = select(nu_h, keep), select(nu_g, keep)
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
            # second_order="auto": which scenes try the Newton matrix at their damping (the
            # first step; after a failed attempt, once _NEWTON_SKIP steps went without) and
            # which fall back on it at their remembered damping (slow Gauss-Newton progress)
            try_newton: torch.Tensor | None = None
            sl: torch.Tensor | None = None
            first: torch.Tensor | None = None
            with_curv = True
            if split:
                first = cur.take(iters) == 0
                sl = cur.take(slow) | (gnorm > _GN_SLOW * cur.take(gn_gnorm))
                cur.put(slow, sl)
                try_newton = first | (cur.take(since_fail) >= _NEWTON_SKIP)
                with_curv = bool((try_newton | sl).any())
            # the second derivatives: into ``hess`` (Newton), or kept apart in ``curv`` for the
            # per-scene choice of second_order="auto"
            curv = ev.curv_f.clone() if split and ev.curv_f is not None else None
            if ekw["curvature"] and with_curv:
                xc = cur.take(x)
                for v, nu in zip(ev.eq + ev.ineq, nu_h + nu_g):
                    if v.values.shape[1] > 0 and not is_affine(v.term):
                        h, index = window_hessian(v.term, xc, self.y[cur.take(scenes)], nu)
                        if not split:
                            hess.add_window_blocks(h, index)
                        else:
                            if curv is None:
                                curv = BlockBandedMatrix(torch.zeros_like(hess.data))
                            curv.add_window_blocks(h, index)
            if not split or curv is None:
                step, solved, dmp = self._damped_step(hess, grad, cur.take(damping).clone())
            elif not with_curv:  # every scene takes a Gauss-Newton step
                step, solved, dmp = self._gn_step(
                    hess, grad, cur.take(damping).clone(), cur.take(radius)
                )
                cur.put(gn_gnorm, gnorm)
                cur.add(since_fail, 1)
            else:
                assert first is not None and sl is not None and try_newton is not None
                step, solved, dmp, nd, used_gn, failed_n = self._chosen_step(
                    hess,
                    curv,
                    grad,
                    cur.take(damping).clone(),
                    first,
                    cur.take(radius),
                    cur.take(ndamp).clone(),
                    sl,
                    try_newton,
                )
                cur.put(ndamp, (nd * opts.damping_decrease).clamp(min=opts.damping_min))
                cur.put(gn_gnorm, torch.where(used_gn, gnorm, math.inf))
                cur.put(since_fail, torch.where(failed_n, 0, cur.take(since_fail) + 1))
            # line search on the AL merit
            dd = (grad * step).flatten(1).sum(1)
            m0 = cur.take(merit)
            tiny = (-dd <= 1e-15 * (1.0 + m0.abs())) & solved
            alpha = torch.ones_like(m0)
            accepted = torch.zeros_like(solved)
            new_merit = m0.clone()
            search = solved & (dd < 0) & ~tiny
            xs = cur.take(x)
            trial_ev: Evaluation | None = None  # an evaluation at the accepted points of all scenes
            for ls_round in range(opts.max_backtracks):
                ls = _Subset.of(search & ~accepted)
                if ls.empty:
                    break
                xt = ls.take(xs).clone()
                xt[:, 1:] += ls.take(alpha)[:, None, None] * ls.take(step)
                evt = model.evaluate(
                    xt,
                    cur.take(scenes) if ls.all else cur.take(scenes)[ls.index_all()],
                    derivatives=cheap,
                    **ekw,
                )
                mt = al_merit(evt, ls.take_all(lh), ls.take_all(lg), ls.take(m_c))
                m0l, al = ls.take(m0), ls.take(alpha)
                slack = 1e-13 * (1.0 + m0l.abs())
                good = torch.isfinite(mt) & (mt <= m0l + opts.armijo * al * ls.take(dd) + slack)
                if ls_round == 0 and ls.all and cur.all and cheap and bool(good.all()):
                    trial_ev = evt
                    accepted[:] = True
                    new_merit = mt
                    break
                gi = ls.index(good)
                accepted[gi] = True
                new_merit[gi] = mt[good]
                alpha[ls.index(~good)] *= opts.backtrack
            # apply
            if trial_ev is not None:  # every scene took its full step
                x[:, 1:] += step  # the same arithmetic as the trial point
                cur.put(radius, _GN_STEP_GROWTH * step.flatten(1).norm(dim=1))
                merit = new_merit.clone()
                dmp = (dmp * opts.damping_decrease).clamp(min=opts.damping_min)
                cur.put(damping, dmp.clamp(max=opts.damping_max))
                cur.add(iters, 1)
                ev_all = trial_ev
                continue
            acc = torch.nonzero(accepted).flatten()
            if acc.numel() > 0:
                ca = cur.index(accepted)
                xa = x[ca].clone()
                xa[:, 1:] += alpha[acc, None, None] * step[acc]
                x[ca] = xa
                radius[ca] = _GN_STEP_GROWTH * alpha[acc] * step[acc].flatten(1).norm(dim=1)
                merit[ca] = new_merit[acc]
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
            cur.add(iters, 1)
            # scenes that cannot progress any more stop their inner loop
            done_now = tiny | (dmp > opts.damping_max)
            di = cur.index(done_now)
            stuck[di] = True
            running[di] = False
            cur.put(damping, dmp.clamp(max=opts.damping_max))
            if acc.numel() > 0:
                # re-evaluate only where x changed; other scenes keep their evaluation
                ev_all = self._refresh(ev_all, x, scenes, cur.index(accepted))
        st.x[scenes] = x
        st.damping[scenes] = damping
        st.radius[scenes] = radius
        st.newton_damping[scenes] = ndamp
        st.iterations[scenes] = iters
        st.inner_stuck[scenes] = stuck
        return ev_all

    def _eval_options(self) -> dict[str, bool]:
        """The inner loop's evaluation: with second derivatives (``second_order`` True or
        ``"auto"``), and those of the cost apart from its Gauss-Newton matrix (``"auto"``)."""
        mode = self.opts.second_order
        return {"curvature": mode is not False, "split_curvature": mode == "auto"}

    def _chosen_step(self, gn, curv, grad, damping, first, radius, ndamp, slow, try_newton):
        """The step of ``second_order="auto"``: the matrix is chosen per scene.

        With ``G`` the Gauss-Newton matrix and ``C`` the second derivatives, a scene that
        tries it (``try_newton``) steps with the Newton matrix ``G + C + δ s I`` where that is
        positive definite at its current damping ``δ``. On its first step (``first``) ``δ``
        is raised until ``G + C + δ s I`` is definite, as for ``second_order=True``, but not
        carried on to later steps; that raised damping is remembered (``ndamp``). A scene
        whose Gauss-Newton progress was slow (``slow``, see ``_GN_SLOW``) tries the Newton
        matrix at ``ndamp`` next (raising ``ndamp`` where it is indefinite). Elsewhere the
        step is with ``G + δ s_G I`` (``G`` is positive semidefinite by construction; damped
        further only where even that factorization fails), at most ``radius`` long
        (``_GN_STEP_GROWTH`` times the scene's last accepted step).

        Raising ``δ`` until the Newton matrix is definite and carrying it on (``True``)
        shrinks a scene's steps for many iterations, since ``δ`` falls by
        ``damping_decrease`` per full step only. The damped Newton first step keeps a start
        far from any minimizer from jumping by a long Gauss-Newton step into another
        basin (measured on the learned door cost, see the README).

        Args:
            gn: the Gauss-Newton matrices ``G``.
            curv: the second derivatives ``C`` (same band).
            grad: ``(B, T, n)`` the gradients.
            damping: ``(B,)`` the current relative dampings.
            first: ``(B,)`` bool, the scenes taking their first step.
            radius: ``(B,)`` the longest Gauss-Newton step (Euclidean norm over ``x``).
            ndamp: ``(B,)`` the remembered Newton dampings.
            slow: ``(B,)`` bool, the scenes with slow Gauss-Newton progress.
            try_newton: ``(B,)`` bool, the scenes that try the Newton matrix at ``δ``.

        Returns:
            ``step``, ``solved (B,)`` and the new dampings, as :meth:`_damped_step`, then
            the remembered Newton dampings, the scenes that took a Gauss-Newton step and
            those whose attempt at the Newton matrix at ``δ`` failed.
        """
        opts = self.opts
        newton = BlockBandedMatrix(gn.data + curv.data)
        scale = newton.diagonal().abs().mean(1).clamp(min=1e-300)
        ndamp = torch.where(first, damping, ndamp)
        b = grad.shape[0]
        step = torch.zeros_like(grad)
        solved = torch.zeros(b, dtype=torch.bool, device=grad.device)
        att = torch.nonzero(try_newton).flatten()
        if att.numel() == b:
            trial = newton.clone()
            trial.add_diagonal(damping * scale)
            z, ok = self.backend.solve(trial, -grad)
            if bool(ok.all()):
                none = torch.zeros_like(ok)
                return z, ok, damping, ndamp, none, none
            step[ok] = z[ok]
            solved |= ok
        elif att.numel() > 0:
            self._solve_rows(newton, att, damping[att] * scale[att], grad, step, solved)
        failed_n = try_newton & ~solved
        damping = damping.clone()
        # the first step: the damped Newton step; its raised damping is not kept
        search = torch.nonzero(~solved & first).flatten()
        if search.numel() > 0:
            z, ok, d = self._damped_step(newton.select(search), grad[search], damping[search])
            step[search] = z
            solved[search] = ok
            ndamp[search] = d
        # slow Gauss-Newton progress: the Newton matrix at the scene's remembered damping
        retry = torch.nonzero(~solved & ~first & slow & (ndamp > damping)).flatten()
        if retry.numel() > 0:
            ok = self._solve_rows(newton, retry, ndamp[retry] * scale[retry], grad, step, solved)
            bad = retry[~ok]
            ndamp[bad] = (ndamp[bad] * opts.damping_increase).clamp(max=opts.damping_max)
        # the others: the Gauss-Newton matrix
        used_gn = ~solved & ~first
        fall = torch.nonzero(used_gn).flatten()
        if fall.numel() > 0:
            z, ok, dmp = self._gn_step(gn.select(fall), grad[fall], damping[fall], radius[fall])
            step[fall] = z
            solved[fall] = ok
            damping[fall] = dmp
        return step, solved, damping, ndamp, used_gn, failed_n

    def _solve_rows(self, matrix, rows, shift, grad, step, solved) -> torch.Tensor:
        """Solve ``(M + shift I) z = -∇`` for the scenes ``rows`` of ``matrix``; write ``z``
        into ``step`` and mark ``solved`` where the factorization succeeded.

        Returns:
            ``ok``: bool over ``rows``.
        """
        trial = matrix.select(rows)  # advanced indexing: already a copy
        trial.add_diagonal(shift)
        z, ok = self.backend.solve(trial, -grad[rows])
        step[rows[ok]] = z[ok]
        solved[rows[ok]] = True
        return ok

    def _gn_step(self, gn, grad, damping, radius):
        """The damped Gauss-Newton step, at most ``radius (B,)`` long (where that is > 0)."""
        z, ok, dmp = self._damped_step(gn, grad, damping)
        zn = z.flatten(1).norm(dim=1)
        cap = (zn > radius) & (radius > 0)
        z = z * torch.where(cap, radius / zn, torch.ones_like(zn))[:, None, None]
        return z, ok, dmp

    def _damped_step(self, hess, grad, damping):
        """Solve ``(H + δ s I) z = -∇`` per scene, raising ``δ`` where ``H + δ s I`` is not
        positive definite (at most 30 tries, or until ``δ`` passes ``damping_max``).

        Returns:
            ``step``, ``solved (B,)`` and the (raised) dampings.
        """
        opts = self.opts
        scale = hess.diagonal().abs().mean(1).clamp(min=1e-300)
        trial = hess.clone()
        trial.add_diagonal(damping * scale)
        step, solved = self.backend.solve(trial, -grad)
        if bool(solved.all()):
            return step, solved, damping
        step = torch.where(solved[:, None, None], step, torch.zeros_like(step))
        for _attempt in range(29):
            damping = torch.where(solved, damping, damping * opts.damping_increase)
            if bool(((damping > opts.damping_max) & ~solved).any()):
                break
            pending = torch.nonzero(~solved).flatten()
            self._solve_rows(hess, pending, damping[pending] * scale[pending], grad, step, solved)
            if bool(solved.all()):
                break
        return step, solved, damping

    def _refresh(self, ev_all: Evaluation, x, scenes, changed) -> Evaluation:
        ekw = self._eval_options()
        if changed.numel() == x.shape[0]:
            return self.model.evaluate(x, scenes, derivatives=True, **ekw)
        new = self.model.evaluate(x[changed], scenes[changed], derivatives=True, **ekw)
        (old_grad, old_hess), (new_grad, new_hess) = ev_all.derivatives(), new.derivatives()
        f = ev_all.f.clone()
        f[changed] = new.f
        grad = old_grad.clone()
        grad[changed] = new_grad
        hess = old_hess.clone()
        hess.data[changed] = new_hess.data
        curv = None  # the split second-order part (second_order="auto"), where there is one
        if ev_all.curv_f is not None or new.curv_f is not None:
            if ev_all.curv_f is not None:
                curv = ev_all.curv_f.clone()
            else:
                curv = BlockBandedMatrix(torch.zeros_like(hess.data))
            curv.data[changed] = 0.0 if new.curv_f is None else new.curv_f.data

        def merge(old: TermValue, upd: TermValue) -> TermValue:
            vals = old.values.clone()
            vals[changed] = upd.values
            if is_affine(old.term):  # the same constant Jacobian
                return TermValue(old.term, old.steps, vals, old.jacobian)
            jv = term_jacobian(old).values.clone()
            jv[changed] = term_jacobian(upd).values
            return TermValue(
                old.term, old.steps, vals, dataclasses.replace(term_jacobian(old), values=jv)
            )

        return Evaluation(
            f,
            [merge(o, u) for o, u in zip(ev_all.eq, new.eq)],
            [merge(o, u) for o, u in zip(ev_all.ineq, new.ineq)],
            grad,
            hess,
            ev_all.fused,
            curv,
        )

    # --- outer loop -------------------------------------------------------------------

    def run(self, st: ALState) -> list[dict[str, Any]]:
        opts, model = self.opts, self.model
        history: list[dict[str, Any]] = []
        for outer in range(opts.max_outer):
            scenes = torch.nonzero(~st.done).flatten()
            if scenes.numel() == 0:
                break
            sub = _Subset(None if scenes.numel() == st.done.numel() else scenes, scenes.numel())
            # the inner loop's evaluation is at the final iterates already
            ev = self.inner(st, scenes)
            x = sub.take(st.x)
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
            polished = torch.zeros_like(conv)
            active_now = [(g > 0) for g in new_g]
            if opts.polish and not bool(conv.all()):
                same = torch.ones_like(conv)
                if st.prev_active is not None:
                    for a_now, a_prev in zip(active_now, st.prev_active):
                        same &= (a_now == sub.take(a_prev)).flatten(1).all(1)
                else:
                    same &= False
                tryit = ~conv & ((viol <= opts.polish_start) | same)
                idx = torch.nonzero(tryit).flatten()
                if idx.numel() > 0:
                    act = [
                        (g[idx] > 0) | (v.values[idx] > -opts.polish_active_tol)
                        for g, v in zip(new_g, ev.ineq)
                    ]
                    res = polish(
                        model,
                        opts,
                        self.backend,
                        x[idx],
                        scenes[idx],
                        select(new_h, idx),
                        select(new_g, idx),
                        act,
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
                    conv = conv | polished
            # bookkeeping, penalty update, stall detection
            st.done[scenes[conv]] = True
            if st.prev_active is None:
                st.prev_active = [a.clone() for a in active_now]
            for dst, a in zip(st.prev_active, active_now):
                sub.put(dst, a)
            prev_v, prev_s = sub.take(st.prev_violation), sub.take(st.prev_stationarity)
            grow = (viol > opts.violation_decrease * prev_v) & (viol > opts.tol_violation)
            mu_max = sub.take(st.mu_max)
            sub.put(st.mu, torch.where(grow, torch.minimum(mu * opts.mu_factor, mu_max), mu))
            no_progress = (viol >= 0.99 * prev_v) & (stat >= 0.99 * prev_s)
            limited = (mu >= mu_max) | sub.take(st.inner_stuck)
            count = torch.where(no_progress & limited, sub.take(st.stall_count) + 1, 0)
            sub.put(st.stall_count, count)
            stall = (count >= opts.stall_outer) & ~conv
            st.stalled[scenes[stall]] = True
            st.done[scenes[stall]] = True
            sub.put(st.prev_violation, torch.minimum(viol, prev_v))
            sub.put(st.prev_stationarity, torch.minimum(stat, prev_s))
            sub.put(
                st.omega,
                (sub.take(st.omega) * opts.inner_tol_factor).clamp(min=opts.tol_stationarity),
            )
            out_budget = sub.take(st.iterations) >= opts.max_iterations
            st.done[scenes[out_budget & ~conv]] = True
            history.append(
                {
                    "outer": outer,
                    "objective": st.objective.tolist(),
                    "violation": st.violation.tolist(),
                    "stationarity": st.stationarity.tolist(),
                    "mu": st.mu.tolist(),
                    "polished": scenes[polished].tolist(),
                }
            )
        return history
