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
    out = ev.f.new_zeros(ev.f.shape[0])
    for v in ev.eq:
        out = out + v.values.abs().flatten(1).sum(1)
    for v, si in zip(ev.ineq, s):
        out = out + (v.values + si).abs().flatten(1).sum(1)
    return out


def barrier_phi(ev: Evaluation, s: list[torch.Tensor], mu: torch.Tensor) -> torch.Tensor:
    """The barrier function ``φ = f - μ Σ log s`` per scene ``(B,)``."""
    logs = [si.log().flatten(1).sum(1) for si in s if si.numel() > 0]
    return ev.f - mu * sum(logs, torch.zeros_like(ev.f))


class FilterSearch:
    """The line search of one iteration over the scenes ``cur`` (module docstring).

    After :meth:`run`: ``accepted (C,)``, ``alpha (C,)`` (the step size of the multipliers
    ``λ``), ``ftype (C,)`` (a ``φ``-type step), the accepted points ``x_new``, ``s_new``,
    ``theta0``, ``phi0`` of the iterates (for the filter's augmentation), and ``full_ev``
    (the evaluation, with derivatives, of the full steps), ``full_rows`` (the positions of
    the scenes that took their full step), ``full_pos`` (their rows in ``full_ev``) and
    ``blocked`` (a trial point was rejected by the filter alone).

    Args:
        model: the evaluation model.
        st: the :class:`~torchikkt.plan.interior.InteriorState`.
        cur: ``(C,)`` the scenes.
        system: their condensed systems (:func:`~torchikkt.plan.interior_kkt.barrier_system`).
        step: their steps.
        tau: ``(C,)`` the fractions to the boundary.
        max_backtracks: most step halvings.
    """

    def __init__(self, model, st: Any, cur, system: BarrierSystem, step: InteriorStep,
                 tau: torch.Tensor, max_backtracks: int) -> None:  # fmt: skip
        self.model, self.st, self.cur = model, st, cur
        self.system, self.step, self.tau = system, step, tau
        self.max_backtracks = max_backtracks
        ev, s, mu = system.ev, system.s, system.mu
        self.x = st.x[cur]
        self.theta0 = barrier_theta(ev, s)
        self.phi0 = barrier_phi(ev, s, mu)
        dphi = (ev.gradient() * step.dx).flatten(1).sum(1)
        for si, dsi in zip(s, step.ds):
            if si.numel() > 0:
                dphi = dphi - mu * (dsi / si).flatten(1).sum(1)
        self.dphi = dphi
        self.alpha = boundary_step(s, step.ds, tau)
        self.accepted = torch.zeros_like(step.ok)
        self.blocked = torch.zeros_like(step.ok)  # a trial passed all but the filter
        self.ftype = torch.zeros_like(step.ok)
        self.x_new = self.x.clone()
        self.s_new = [v.clone() for v in s]
        eps = torch.finfo(self.x.dtype).eps
        self.slack = 10.0 * eps * self.phi0.abs()
        size = (step.dx.abs() / (1.0 + self.x[:, 1:].abs())).flatten(1).amax(1)
        self.tiny = step.ok & (size <= 10.0 * eps)
        self.full_ev: Evaluation | None = None  # the evaluation of the full steps, with
        self.full_rows = cur[:0]  # derivatives; the scenes (positions into cur) that took them
        self.full_pos = cur[:0]  # and their rows in it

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
            self._full_steps(idx, searching)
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

    def _full_steps(self, idx, searching) -> None:
        """The full steps of the scenes ``idx`` (with derivatives: most are taken, and their
        evaluation is then the next iteration's; the values cost nearly as much as the
        derivatives here), and the second-order corrections of those rejected with a larger
        violation; ``searching`` is cleared where one was taken."""
        step = self.step
        a = self.alpha[idx]
        xt, s_t = self._trial(idx, a, step.dx, step.ds)
        evt = self.model.evaluate(xt, self.cur[idx], derivatives=True, curvature=True)
        th = barrier_theta(evt, s_t)
        good, f_type, blocked = self._acceptable(idx, evt, s_t, a)
        self.blocked[idx[blocked]] = True
        self.full_ev = evt
        self.full_rows = idx[good]
        self.full_pos = torch.nonzero(good).flatten()
        self._take(idx[good], xt[good], [v[good] for v in s_t], f_type[good])
        searching[idx[good]] = False
        soc = torch.nonzero(~good & (th >= self.theta0[idx])).flatten()
        if soc.numel() > 0:
            done = self._correct(idx[soc], evt, soc, s_t, th[soc])
            searching[done] = False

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
        good, f_type, blocked = self._acceptable(rep, evt, s_t, a)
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

    def _trial(self, idx, a, dx, ds):
        """The trial points ``x + α dx``, ``s + α ds`` of the scenes ``idx``."""
        a3 = a[:, None, None]
        xt = self.x[idx].clone()
        xt[:, 1:] += a3 * dx[idx]
        s_t = [si[idx] + a3 * dsi[idx] for si, dsi in zip(self.system.s, ds)]
        return xt, s_t

    def _take(self, idx, xt, s_t, f_type) -> None:
        """Accept the trial points of the scenes ``idx``."""
        self.accepted[idx] = True
        self.ftype[idx] = f_type
        self.x_new[idx] = xt
        for dst, src in zip(self.s_new, s_t):
            dst[idx] = src

    def _acceptable(self, idx, evt: Evaluation, s_t, a):
        """``(good, φ-type, blocked)`` of the trial points of the scenes ``idx`` (step sizes
        ``a``); ``blocked``: the filter alone rejected it."""
        st, rows = self.st, self.cur[idx]
        th, ph = barrier_theta(evt, s_t), barrier_phi(evt, s_t, self.system.mu[idx])
        t0, p0, d0 = self.theta0[idx], self.phi0[idx], self.dphi[idx]
        slack = self.slack[idx]
        in_filter = ((th[:, None] < st.theta_f[rows]) | (ph[:, None] < st.phi_f[rows])).all(1)
        admissible = torch.isfinite(th) & torch.isfinite(ph) & (th <= st.theta_max[rows])
        switching = (d0 < 0) & (
            a * (-d0).clamp(min=0).pow(SWITCH_S_PHI) > SWITCH_DELTA * t0.pow(SWITCH_S_THETA)
        )
        f_type = switching & (t0 <= st.theta_min[rows])
        armijo = ph <= p0 + ETA_PHI * a * d0 + slack
        decrease = (th <= (1.0 - GAMMA_THETA) * t0) | (ph <= p0 - GAMMA_PHI * t0 + slack)
        passes = admissible & torch.where(f_type, armijo, decrease)
        return passes & in_filter, f_type, passes & ~in_filter

    def _correct(self, idx, evt: Evaluation, pos, s_t, theta_t) -> torch.Tensor:
        """Second-order corrections of the full steps of the scenes ``idx`` (their first
        trials are rows ``pos`` of ``evt`` and ``s_t``); returns the scenes they finished."""
        sys_c = self.system.select(idx)
        a3 = self.alpha[idx][:, None, None]
        ev = sys_c.ev
        c_h = [a3 * v.values + vt.values[pos] for v, vt in zip(ev.eq, evt.eq)]
        c_g = [
            a3 * (v.values + si) + (vt.values[pos] + sti[pos])
            for v, si, vt, sti in zip(ev.ineq, sys_c.s, evt.ineq, s_t)
        ]
        done = idx[:0]
        live = torch.arange(idx.numel(), device=idx.device)
        for _ in range(SOC_MAX):
            sub = sys_c.select(live)
            soc = barrier_step(sub, ([c[live] for c in c_h], [c[live] for c in c_g]))
            a_soc = boundary_step(sub.s, soc.ds, self.tau[idx[live]])
            xs = self.x[idx[live]].clone()
            xs[:, 1:] += a_soc[:, None, None] * soc.dx
            ss = [si + a_soc[:, None, None] * dsi for si, dsi in zip(sub.s, soc.ds)]
            evs = self.model.evaluate(xs, self.cur[idx[live]], derivatives=False)
            good, f_type, blocked = self._acceptable(idx[live], evs, ss, self.alpha[idx[live]])
            self.blocked[idx[live[blocked]]] = True
            good &= soc.ok
            self._take(idx[live[good]], xs[good], [v[good] for v in ss], f_type[good])
            done = torch.cat([done, idx[live[good]]])
            th = barrier_theta(evs, ss)
            going = ~good & soc.ok & (th <= SOC_KAPPA * theta_t[live])
            if not bool(going.any()):
                break
            a_s3 = a_soc[:, None, None]
            keep = torch.nonzero(going).flatten()
            for j, vs in enumerate(evs.eq):
                c_h[j][live] = a_s3 * c_h[j][live] + vs.values
            for j, (vs, sj) in enumerate(zip(evs.ineq, ss)):
                c_g[j][live] = a_s3 * c_g[j][live] + vs.values + sj
            theta_t = theta_t.clone()
            theta_t[live] = th
            live = live[keep]
        return done

    def _alpha_min(self) -> torch.Tensor:
        """IPOPT's smallest step size before the filter must reject (times ``γ_α``)."""
        theta0, dphi = self.theta0, self.dphi
        down = (-dphi).clamp(min=1e-300)
        est = torch.minimum(torch.full_like(theta0, GAMMA_THETA), GAMMA_PHI * theta0 / down)
        near = theta0 <= self.st.theta_min[self.cur]
        est = torch.where(
            near,
            torch.minimum(est, SWITCH_DELTA * theta0.pow(SWITCH_S_THETA) / down.pow(SWITCH_S_PHI)),
            est,
        )
        est = torch.where(dphi < 0, est, torch.full_like(theta0, GAMMA_THETA))
        return GAMMA_ALPHA * est
