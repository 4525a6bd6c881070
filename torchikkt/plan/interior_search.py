"""The interior-point method's filter line search, with second-order corrections.

IPOPT's line search (Wächter & Biegler 2006, Sec. 2-3) per scene, batched: a trial point
must lie below ``θ_max`` and be acceptable to the scene's filter (pairs ``(θ, φ)`` it may not
be worse than in both); where the switching condition ``α (-∇φᵀd)^{s_φ} > δ θ^{s_θ}`` holds
at a nearly feasible iterate (``θ ≤ θ_min``) it must pass the Armijo test on ``φ`` (a
``φ``-type step, which leaves the filter as it is), elsewhere reduce ``θ`` or ``φ`` by the
filter's margins. Where the full step is rejected with a larger violation, up to
:data:`SOC_MAX` second-order corrections (the same factors, the constraint residuals of the
trial point added) are tried before backtracking: on the FK tasks the contact equality's
curvature rejects full Newton steps near the solution otherwise (the Maratos effect), and
the plan zig-zags for dozens of iterations at one ``μ``. Steps below rounding are taken as
they are.
"""

from __future__ import annotations

from typing import Any

import torch

from .evaluation import Evaluation
from .interior_kkt import BarrierSystem, InteriorStep, barrier_step, boundary_step

__all__ = [
    "ETA_PHI",
    "FILTER_RESETS",
    "FILTER_RESET_TRIGGER",
    "FilterSearch",
    "GAMMA_PHI",
    "GAMMA_THETA",
    "SOC_MAX",
    "TRIALS",
    "barrier_phi",
    "barrier_theta",
]

GAMMA_THETA, GAMMA_PHI = 1e-5, 1e-8
"""The filter's margins in ``θ`` and ``φ`` (IPOPT's ``γ_θ``, ``γ_φ``)."""

SWITCH_DELTA, SWITCH_S_THETA, SWITCH_S_PHI = 1.0, 1.1, 2.3
"""IPOPT's switching condition ``α (-∇φᵀd)^{s_φ} > δ θ^{s_θ}``."""

ETA_PHI = 1e-8
"""The Armijo constant of the ``φ``-type steps."""

GAMMA_ALPHA = 0.05
"""The smallest step size is this times IPOPT's estimate of where the filter must reject."""

FILTER_RESET_TRIGGER, FILTER_RESETS = 5, 5
"""A scene whose filter alone rejected a trial point in this many successive iterations
gets an empty filter, at most ``FILTER_RESETS`` times per plan (IPOPT's
``filter_reset_trigger`` and ``max_filter_resets``): after a zig-zag through a nonconvex
region the filter's entries can block the steps that descend, leaving only tiny ones (on
the iiwa7 FK task, dozens of iterations at step sizes below 1e-4)."""

TRIALS = 4
"""Step sizes tried per evaluation once the full step (and its corrections) failed."""

SOC_MAX, SOC_KAPPA = 4, 0.99
"""Most second-order corrections per line search; they stop once one does not reduce the
violation below ``SOC_KAPPA`` times the last (IPOPT's ``p_max``, ``κ_soc``)."""


def barrier_theta(ev: Evaluation, s: list[torch.Tensor]) -> torch.Tensor:
    """``θ = ‖h‖₁ + ‖g + s‖₁`` per scene ``(B,)``."""
    parts = [v.values.abs().sum((1, 2)) for v in ev.eq if v.values.numel() > 0]
    parts += [
        (v.values + si).abs().sum((1, 2)) for v, si in zip(ev.ineq, s) if v.values.numel() > 0
    ]
    if not parts:
        return ev.f.new_zeros(ev.f.shape[0])
    out = parts[0]
    for p in parts[1:]:
        out = out + p
    return out


def barrier_phi(ev: Evaluation, s: list[torch.Tensor], mu: torch.Tensor) -> torch.Tensor:
    """The barrier function ``φ = f - μ Σ log s`` per scene ``(B,)``."""
    logs = [si.log().sum((1, 2)) for si in s if si.numel() > 0]
    if not logs:
        return ev.f.clone()
    total = logs[0]
    for p in logs[1:]:
        total = total + p
    return ev.f - mu * total


def _pick(t: torch.Tensor, idx: torch.Tensor, whole: bool) -> torch.Tensor:
    """``t[idx]``, or ``t`` itself where ``idx`` is all of its rows in order (``whole``)."""
    return t if whole else t[idx]


class FilterSearch:
    """The line search of one iteration over the scenes ``cur`` (module docstring).

    After :meth:`run`: ``accepted (C,)``, ``alpha (C,)`` (the step size of the multipliers
    ``λ``), ``ftype (C,)`` (a ``φ``-type step), the accepted points ``x_new``, ``s_new``,
    ``theta0``, ``phi0`` of the iterates (for the filter's augmentation), and ``full_ev``
    (the evaluation, with derivatives, of the full steps), ``full_rows`` (the positions of
    the scenes that took their full step), ``full_pos`` (their rows in ``full_ev``) and
    ``blocked`` (a trial point was rejected by the filter alone).

    The tests of a trial point are those of IPOPT with everything that does not depend on
    the trial point computed once per search (``_limits``): a trial is a few comparisons.

    Args:
        model: the evaluation model.
        st: the :class:`~torchikkt.plan.interior.InteriorState`.
        cur: ``(C,)`` the scenes.
        system: their condensed systems (:func:`~torchikkt.plan.interior_kkt.barrier_system`).
        step: their steps.
        tau: ``(C,)`` the fractions to the boundary.
        max_backtracks: most step halvings.
        x: ``(C, T+1, n)`` their iterates.
    """

    def __init__(self, model, st: Any, cur, system: BarrierSystem, step: InteriorStep,
                 tau: torch.Tensor, max_backtracks: int, x: torch.Tensor) -> None:  # fmt: skip
        self.model, self.st, self.cur = model, st, cur
        self.system, self.step, self.tau = system, step, tau
        self.max_backtracks = max_backtracks
        self.count = cur.numel()
        whole = self.count == st.done.numel()
        ev, s, mu = system.ev, system.s, system.mu
        self.x = x
        self.theta0 = barrier_theta(ev, s)
        self.phi0 = barrier_phi(ev, s, mu)
        c = self.count
        dphi = (ev.gradient() * step.dx).reshape(c, -1).sum(1)
        for si, dsi in zip(s, step.ds):
            if si.numel() > 0:
                dphi = dphi - mu * (dsi / si).reshape(c, -1).sum(1)
        self.dphi = dphi
        self.alpha = boundary_step(s, step.ds, tau)
        self.accepted = torch.zeros_like(step.ok)
        self.blocked = torch.zeros_like(step.ok)  # a trial passed all but the filter
        self.ftype = torch.zeros_like(step.ok)
        self.x_new: torch.Tensor | None = None  # (made on the first partial take)
        self.s_new: list[torch.Tensor] | None = None
        eps = torch.finfo(x.dtype).eps
        size = (step.dx.abs() / (1.0 + x[:, 1:].abs())).reshape(c, -1).amax(1)
        self.tiny = step.ok & (size <= 10.0 * eps)
        self.filt = (_pick(st.theta_f, cur, whole), _pick(st.phi_f, cur, whole))
        self.limits = self._limits(
            _pick(st.theta_max, cur, whole), _pick(st.theta_min, cur, whole), eps
        )
        self.full_ev: Evaluation | None = None  # the evaluation of the full steps, with
        self.full_rows = cur[:0]  # derivatives; the scenes (positions into cur) that took them
        self.full_pos = cur[:0]  # and their rows in it

    def _limits(self, theta_max, theta_min, eps: float) -> torch.Tensor:
        """``(C, 8)``: per scene what the tests of a trial point compare with (``θ_max``,
        the switching condition's factor and bound, the Armijo bound and slope, the filter
        margins' bounds on ``θ`` and ``φ``, and whether the iterate is nearly feasible)."""
        t0, p0, d0 = self.theta0, self.phi0, self.dphi
        slack = 10.0 * eps * p0.abs()  # rounding in φ
        down = d0 < 0
        return torch.stack([
            theta_max,
            torch.where(down, (-d0).clamp(min=0).pow(SWITCH_S_PHI), 0.0),
            SWITCH_DELTA * t0.pow(SWITCH_S_THETA),
            p0 + slack,
            ETA_PHI * d0,
            (1.0 - GAMMA_THETA) * t0,
            p0 - GAMMA_PHI * t0 + slack,
            (down & (t0 <= theta_min)).to(t0.dtype),
        ], 1)  # fmt: skip

    def run(self) -> None:
        """Search (results in the attributes)."""
        step = self.step
        tiny = torch.nonzero(self.tiny).flatten()
        if tiny.numel() > 0:
            xt, s_t = self._trial(tiny, self.alpha[tiny], step.dx, step.ds)
            self._take(tiny, xt, s_t, torch.zeros_like(self.tiny[tiny]))
        searching = step.ok & ~self.tiny
        alpha_min = self._alpha_min()
        idx = torch.nonzero(searching).flatten()
        if idx.numel() > 0:
            left = self._full_steps(idx, searching)
            if not left:
                return
            self.alpha[searching] *= 0.5
            searching &= self.alpha >= alpha_min
        tried = 1
        while tried < self.max_backtracks:
            idx = torch.nonzero(searching).flatten()
            if idx.numel() == 0:
                break
            width = min(TRIALS, self.max_backtracks - tried)
            tried += width
            self._backtrack(idx, width, alpha_min, searching)

    def _full_steps(self, idx, searching) -> bool:
        """The full steps of the scenes ``idx`` (with derivatives: most are taken, and their
        evaluation is then the next iteration's; the values cost nearly as much as the
        derivatives here), and the second-order corrections of those rejected with a larger
        violation; ``searching`` is cleared where one was taken. Returns whether any scene
        still searches."""
        step = self.step
        whole = idx.numel() == self.count
        a = _pick(self.alpha, idx, whole)
        xt, s_t = self._trial(idx, a, step.dx, step.ds, whole)
        scenes = _pick(self.cur, idx, whole)
        evt = self.model.evaluate(xt, scenes, derivatives=True, curvature=True)
        good, f_type, blocked, th = self._acceptable(idx, evt, s_t, a, whole)
        flags = torch.stack([good.all(), blocked.any()]).tolist()
        if flags[1]:
            self.blocked[idx[blocked]] = True
        self.full_ev = evt
        if flags[0]:  # every full step taken (the usual case)
            self.full_rows, self.full_pos = idx, torch.arange(idx.numel(), device=idx.device)
            self._take(idx, xt, s_t, f_type)
            return False  # (the scenes not searched: tiny steps or no step)
        self.full_rows = idx[good]
        self.full_pos = torch.nonzero(good).flatten()
        self._take(idx[good], xt[good], [v[good] for v in s_t], f_type[good])
        searching[idx[good]] = False
        soc = torch.nonzero(~good & (th >= self.theta0[idx])).flatten()
        if soc.numel() > 0:
            done = self._correct(idx[soc], evt, soc, s_t, th[soc])
            searching[done] = False
        return True

    def _backtrack(self, idx, width: int, alpha_min, searching) -> None:
        """One round of backtracking for the scenes ``idx``: the step sizes ``α, α/2, …``
        (``width`` of them) in one evaluation, the largest acceptable one taken (the choice of
        one-at-a-time backtracking: an evaluation's cost hardly depends on how many
        trajectories it holds at these sizes)."""
        step = self.step
        c = idx.numel()
        halves = 0.5 ** torch.arange(width, dtype=self.alpha.dtype, device=idx.device)
        sizes = self.alpha[idx][None, :] * halves[:, None]  # (W, C)
        rep = idx.repeat(width)
        a = sizes.reshape(-1)
        xt, s_t = self._trial(rep, a, step.dx, step.ds)
        evt = self.model.evaluate(xt, self.cur[rep], derivatives=False)
        good, f_type, blocked, _ = self._acceptable(rep, evt, s_t, a)
        good = (good & (a >= alpha_min[rep])).reshape(width, c)
        hit = good.any(0)
        cols = torch.arange(c, device=idx.device)
        j = torch.where(hit, good.to(torch.int8).argmax(0), width - 1)
        upto = torch.arange(width, device=idx.device)[:, None] <= j[None, :]
        self.blocked[idx[(blocked.reshape(width, c) & upto).any(0)]] = True
        pos = (j * c + cols)[hit]
        self._take(idx[hit], xt[pos], [v[pos] for v in s_t], f_type[pos])
        self.alpha[idx] = torch.where(hit, sizes[j, cols], sizes[width - 1] * 0.5)
        searching[idx[hit]] = False
        miss = idx[~hit]
        searching[miss[self.alpha[miss] < alpha_min[miss]]] = False

    def _trial(self, idx, a, dx, ds, whole: bool = False):
        """The trial points ``x + α dx``, ``s + α ds`` of the scenes ``idx`` (``whole``: they
        are all the scenes, in order)."""
        a3 = a[:, None, None]
        x = _pick(self.x, idx, whole)
        xt = torch.cat([x[:, :1], x[:, 1:] + a3 * _pick(dx, idx, whole)], 1)
        s_t = [
            _pick(si, idx, whole) + a3 * _pick(dsi, idx, whole)
            for si, dsi in zip(self.system.s, ds)
        ]
        return xt, s_t

    def _take(self, idx, xt, s_t, f_type) -> None:
        """Accept the trial points of the scenes ``idx``."""
        if idx.numel() == self.count:  # all of them: the trial points are the new points
            self.accepted = torch.ones_like(self.accepted)
            self.ftype = f_type
            self.x_new, self.s_new = xt, list(s_t)
            return
        if self.x_new is None or self.s_new is None:
            self.x_new = self.x.clone()
            self.s_new = [v.clone() for v in self.system.s]
        self.accepted[idx] = True
        self.ftype[idx] = f_type
        self.x_new[idx] = xt
        for dst, src in zip(self.s_new, s_t):
            dst[idx] = src

    def _acceptable(self, idx, evt: Evaluation, s_t, a, whole: bool = False):
        """``(good, φ-type, blocked, θ)`` of the trial points of the scenes ``idx`` (step sizes
        ``a``; ``whole``: all the scenes, in order); ``blocked``: the filter alone rejected it."""
        th, ph = barrier_theta(evt, s_t), barrier_phi(evt, s_t, _pick(self.system.mu, idx, whole))
        lim = _pick(self.limits, idx, whole).unbind(1)
        theta_f, phi_f = (_pick(f, idx, whole) for f in self.filt)
        in_filter = ((th[:, None] < theta_f) | (ph[:, None] < phi_f)).all(1)
        admissible = torch.isfinite(th + ph) & (th <= lim[0])
        f_type = (lim[7] > 0) & (a * lim[1] > lim[2])
        armijo = ph <= lim[3] + lim[4] * a
        decrease = (th <= lim[5]) | (ph <= lim[6])
        passes = admissible & torch.where(f_type, armijo, decrease)
        return passes & in_filter, f_type, passes & ~in_filter, th

    def _correct(self, idx, evt: Evaluation, pos, s_t, theta_t) -> torch.Tensor:
        """Second-order corrections of the full steps of the scenes ``idx`` (their first
        trials are rows ``pos`` of ``evt`` and ``s_t``); returns the scenes they finished.

        Each correction is a solve with the iteration's factors and Schur complements (no
        factorization) and an evaluation of values only."""
        whole = idx.numel() == self.count
        sys_c = self.system if whole else self.system.select(idx)
        a3 = self.alpha[idx][:, None, None]
        ev = sys_c.ev
        c_h = [a3 * v.values + vt.values[pos] for v, vt in zip(ev.eq, evt.eq)]
        c_g = [
            a3 * (v.values + si) + (vt.values[pos] + sti[pos])
            for v, si, vt, sti in zip(ev.ineq, sys_c.s, evt.ineq, s_t)
        ]
        done = idx[:0]
        live = torch.arange(idx.numel(), device=idx.device)
        tau = self.tau[idx]
        x = self.x[idx]
        alpha = self.alpha[idx]
        for _ in range(SOC_MAX):
            all_live = live.numel() == idx.numel()
            sub = sys_c if all_live else sys_c.select(live)
            res = (c_h, c_g) if all_live else ([c[live] for c in c_h], [c[live] for c in c_g])
            soc = barrier_step(sub, res)
            a_soc = boundary_step(sub.s, soc.ds, _pick(tau, live, all_live))
            a_s3 = a_soc[:, None, None]
            xl = _pick(x, live, all_live)
            xs = torch.cat([xl[:, :1], xl[:, 1:] + a_s3 * soc.dx], 1)
            ss = [si + a_s3 * dsi for si, dsi in zip(sub.s, soc.ds)]
            rows = idx[live]
            whole_rows = rows.numel() == self.count
            evs = self.model.evaluate(xs, _pick(self.cur, rows, whole_rows), derivatives=False)
            good, f_type, blocked, th = self._acceptable(
                rows, evs, ss, _pick(alpha, live, all_live), whole_rows
            )
            good &= soc.ok
            going = ~good & soc.ok & (th <= SOC_KAPPA * _pick(theta_t, live, all_live))
            flags = torch.stack([blocked.any(), good.any(), going.any()]).tolist()
            if flags[0]:
                self.blocked[rows[blocked]] = True
            if flags[1]:
                self._take(rows[good], xs[good], [v[good] for v in ss], f_type[good])
                done = torch.cat([done, rows[good]])
            if not flags[2]:
                break
            keep = torch.nonzero(going).flatten()
            for j, vs in enumerate(evs.eq):
                c_h[j][live] = a_s3 * _pick(c_h[j], live, all_live) + vs.values
            for j, (vs, sj) in enumerate(zip(evs.ineq, ss)):
                c_g[j][live] = a_s3 * _pick(c_g[j], live, all_live) + vs.values + sj
            theta_t = theta_t.clone()
            theta_t[live] = th
            live = live[keep]
        return done

    def _alpha_min(self) -> torch.Tensor:
        """IPOPT's smallest step size before the filter must reject (times ``γ_α``)."""
        lim, dphi = self.limits, self.dphi
        down = (-dphi).clamp(min=1e-300)
        est = (GAMMA_PHI * self.theta0 / down).clamp(max=GAMMA_THETA)
        # nearly feasible with descent (limits 7): also the switching condition's bound
        est = torch.where(lim[:, 7] > 0, torch.minimum(est, lim[:, 2] / lim[:, 1]), est)
        return GAMMA_ALPHA * torch.where(dphi < 0, est, GAMMA_THETA)
