"""A primal-dual interior-point method for the planner (``PlanOptions(method="interior")``).

Per scene, the method of IPOPT (Wächter & Biegler 2006) on the banded structure: every
inequality row gets a slack ``s > 0`` with ``g + s = 0`` and a log barrier ``-μ Σ log s``,
the equalities keep multipliers, and each iteration takes the Newton step of the barrier
problem's primal-dual equations with the exact Lagrangian Hessian (the condensed banded
system of :mod:`~torchikkt.plan.interior_kkt`, with an inertia correction where its reduced
Hessian is indefinite). The step sizes keep ``s`` and ``z`` inside by the fraction to the
boundary ``τ = max(τ_min, 1 - μ)``; a filter line search (on the constraint violation
``θ = ‖h‖₁ + ‖g + s‖₁`` and the barrier function ``φ = f - μ Σ log s``, with IPOPT's switching
condition and Armijo test) globalizes them. ``μ`` falls monotonically (IPOPT's
Fiacco-McCormick schedule, :class:`~torchikkt.plan.option_groups.InteriorOptions`) once the
barrier problem is solved to ``barrier_tol μ``; with ``interior.polish``, below
``polish_mu`` the KKT polish of :mod:`~torchikkt.plan.polish` is tried on the rows with
``z > s``.

A scene converges where the planner's tolerances hold (stationarity of the Lagrangian and
violation, with ``max s z`` at most the stationarity tolerance); its inequality multipliers
are ``z``, set to 0 on the rows with ``z < s`` where the stationarity still holds without
them. Joint limits and other affine inequalities that hold at the start stay satisfied at
every iterate (``g + s = 0`` holds exactly along the steps of an affine row): they are the
variable bounds of IPOPT. A scene whose system cannot be solved or whose line search fails
(IPOPT would enter its restoration phase) is marked ``failed``: the planner solves it again
with the augmented Lagrangian (which also certifies infeasible scenes).
"""

from __future__ import annotations

import math
from typing import Any

import torch

from .backends import LinearSolver
from .evaluation import (
    Evaluation,
    batch_max,
    lagrangian_gradient,
    merge_evaluations,
    sub_evaluation,
    violation,
)
from .interior_kkt import barrier_step, barrier_system, boundary_step, factorize_system
from .interior_search import (
    FILTER_RESET_TRIGGER,
    FILTER_RESETS,
    GAMMA_PHI,
    GAMMA_THETA,
    FilterSearch,
    barrier_theta,
)
from .model import Model
from .options import PlanOptions
from .polish import polish

__all__ = ["InteriorSolver", "InteriorState"]

FILTER_SIZE = 64
"""Entries kept per scene in the filter (the oldest is replaced when it is full)."""

KAPPA_SIGMA = 1e10
"""``z`` is kept within ``[μ / (κ s), κ μ / s]`` after each step."""

SCALE_MAX = 100.0
"""IPOPT's ``s_max``: the stationarity and complementarity of the barrier error are divided
by the mean multiplier size over this (where it is larger)."""


class InteriorState:
    """The interior-point iterates of ``B`` scenes (all tensors over the batch).

    Args:
        model: the evaluation model of the planning call.
        x: ``(B, T+1, n)`` the starts.
        lam_h: per equality term, the starting multipliers ``(B, R, m)``.
        lam_g: per inequality term, the starting multipliers (a warm start; ``z`` is at least
            ``interior.z_init``).
        opts: the options.
    """

    def __init__(self, model: Model, x: torch.Tensor, lam_h, lam_g, opts: PlanOptions):
        ip = opts.interior
        b = x.shape[0]
        like = x.new_zeros(b)
        ev = model.evaluate(x, model.all_scenes(), derivatives=False)
        self.x = x.clone()
        self.lam_h = [v.clone() for v in lam_h]
        self.s = [
            torch.maximum(-v.values, ip.bound_push * v.values.abs().clamp(min=1.0)) for v in ev.ineq
        ]
        self.mu = like + ip.mu_init
        self.z = [torch.clamp(lam.to(s), min=ip.z_init) for s, lam in zip(self.s, lam_g)]
        theta0 = barrier_theta(ev, self.s)
        self.theta_max = 1e4 * theta0.clamp(min=1.0)
        self.theta_min = 1e-4 * theta0.clamp(min=1.0)
        self.theta_f = x.new_full((b, FILTER_SIZE), math.inf)
        self.phi_f = x.new_full((b, FILTER_SIZE), math.inf)
        self.filled = torch.zeros(b, dtype=torch.long, device=x.device)
        self.blocked = torch.zeros_like(self.filled)  # successive iterations the filter blocked
        self.resets = torch.zeros_like(self.filled)  # filter resets (interior_search.py)
        self.damping = like.clone()
        self.iterations = torch.zeros(b, dtype=torch.long, device=x.device)
        self.done = torch.zeros(b, dtype=torch.bool, device=x.device)
        self.converged = torch.zeros_like(self.done)
        self.failed = torch.zeros_like(self.done)
        self.polished_mu = like + math.inf  # the μ of each scene's last polish attempt
        self.lam_g = [torch.zeros_like(z) for z in self.z]  # the reported multipliers
        self.objective = ev.f.clone()
        self.violation = violation(ev)
        self.stationarity = like + math.inf

    def reset_filter(self, rows: torch.Tensor) -> None:
        """Empty the filters of the scenes ``rows`` (after their ``μ`` changed)."""
        self.theta_f[rows] = math.inf
        self.phi_f[rows] = math.inf
        self.filled[rows] = 0


class InteriorSolver:
    """The interior-point iterations of one planning call (module docstring).

    Args:
        model: the evaluation model.
        opts: the options (with the tolerances of the plan's dtype).
        backend: the linear-algebra backend.
    """

    def __init__(self, model: Model, opts: PlanOptions, backend: LinearSolver) -> None:
        self.model, self.opts, self.backend = model, opts, backend
        self.mu_min = min(opts.tol_stationarity, opts.tol_violation) / 10.0

    def run(self, st: InteriorState) -> list[dict[str, Any]]:
        """Iterate until every scene converged, failed or ran out of steps.

        Returns:
            The history: one entry per iteration (``outer``, and per scene ``objective``,
            ``violation``, ``stationarity``, ``mu``; ``polished``: the scenes the polish
            finished in it).
        """
        opts, history = self.opts, []
        self.known: tuple[torch.Tensor, Evaluation] | None = None
        for it in range(opts.max_iterations + 1):
            cur = torch.nonzero(~st.done).flatten()
            if cur.numel() == 0:
                break
            ev = self._evaluation(st, cur)
            keep, polished = self._check(st, cur, ev)
            if keep.numel() < cur.numel():
                cur, ev = cur[keep], sub_evaluation(ev, keep)
            out = st.iterations[cur] >= opts.max_iterations
            st.done[cur[out]] = True
            if bool(out.any()):
                keep = torch.nonzero(~out).flatten()
                cur, ev = cur[keep], sub_evaluation(ev, keep)
            if cur.numel() > 0:
                self._iterate(st, cur, ev)
            history.append(self._record(st, it, polished))
        return history

    def _evaluation(self, st: InteriorState, cur: torch.Tensor) -> Evaluation:
        """The evaluation (derivatives, exact Hessian) of the scenes ``cur`` at their iterates:
        that of the line search where it took the full step (``self.known``), new elsewhere."""
        known, self.known = self.known, None
        if known is None:
            return self.model.evaluate(st.x[cur], cur, derivatives=True, curvature=True)
        rows, ev_known = known
        where = torch.full((st.done.numel(),), -1, dtype=torch.long, device=cur.device)
        where[rows] = torch.arange(rows.numel(), device=cur.device)
        pos = where[cur]
        have = pos >= 0
        if bool(have.all()):
            return (
                ev_known
                if pos.numel() == rows.numel()
                and bool((pos == torch.arange(pos.numel(), device=pos.device)).all())
                else sub_evaluation(ev_known, pos)
            )
        missing = torch.nonzero(~have).flatten()
        new = self.model.evaluate(
            st.x[cur[missing]], cur[missing], derivatives=True, curvature=True
        )
        if not bool(have.any()):
            return new
        base = sub_evaluation(ev_known, pos.clamp(min=0))
        return merge_evaluations(base, new, missing)

    # --- errors, convergence, barrier parameter ------------------------------------------

    def _errors(self, st: InteriorState, cur: torch.Tensor, ev: Evaluation):
        """``(stationarity, primal, scales)`` of the scenes ``cur``: ``‖∇L‖∞``,
        ``max(|h|, |g + s|)`` and IPOPT's ``(s_d, s_c)`` divisors of the barrier error."""
        lam_h = [v[cur] for v in st.lam_h]
        z = [v[cur] for v in st.z]
        stat = lagrangian_gradient(ev, lam_h, z).abs().flatten(1).amax(1)
        nc = cur.numel()
        prim = batch_max(
            [v.values.abs() for v in ev.eq]
            + [(v.values + si[cur]).abs() for v, si in zip(ev.ineq, st.s)],
            nc,
            ev.f,
        )
        size_h = sum([v.abs().flatten(1).sum(1) for v in lam_h], ev.f.new_zeros(nc))
        size_z = sum([v.abs().flatten(1).sum(1) for v in z], ev.f.new_zeros(nc))
        count_h = float(sum(v[0].numel() for v in lam_h))
        count_z = float(sum(v[0].numel() for v in z))
        s_d = ((size_h + size_z) / max(count_h + count_z, 1.0)).clamp(min=SCALE_MAX) / SCALE_MAX
        s_c = (size_z / max(count_z, 1.0)).clamp(min=SCALE_MAX) / SCALE_MAX
        return stat, prim, (s_d, s_c)

    @staticmethod
    def _complementarity(st: InteriorState, cur: torch.Tensor, mu: torch.Tensor | float):
        """``max |s z - μ|`` of the scenes ``cur``."""
        m = mu[:, None, None] if isinstance(mu, torch.Tensor) else mu
        like = st.mu[cur]
        return batch_max(
            [(s[cur] * z[cur] - m).abs() for s, z in zip(st.s, st.z)], cur.numel(), like
        )

    def _check(self, st: InteriorState, cur: torch.Tensor, ev: Evaluation):
        """Mark the scenes ``cur`` that converged (or that the polish finished) done, lower
        ``μ`` where the barrier problem is solved; ``(keep, polished)``: positions into
        ``cur`` of the scenes that go on, and the scenes the polish finished."""
        opts = self.opts
        stat, prim, (s_d, s_c) = self._errors(st, cur, ev)
        viol = violation(ev)
        comp0 = self._complementarity(st, cur, 0.0)
        st.objective[cur] = ev.f
        st.violation[cur] = viol
        st.stationarity[cur] = stat
        tol_s, tol_v = opts.tol_stationarity, opts.tol_violation
        conv = (stat <= tol_s) & (viol <= tol_v) & (prim <= tol_v) & (comp0 <= tol_s)
        polished = cur[:0]
        # below float64 the barrier iterates stop at the raised tolerances, O(μ) inside the
        # active rows: the polish's active-set Newton steps end them on their active set
        low = torch.finfo(ev.f.dtype).eps > torch.finfo(torch.float64).eps
        if low and opts.polish and bool(conv.any()):
            pos = torch.nonzero(conv).flatten()
            done = self._polish(st, cur[pos], sub_evaluation(ev, pos))
            polished = cur[pos[done]]
            conv[pos[done]] = False
            st.done[polished] = True
        if bool(conv.any()):
            self._finish(st, cur[conv], sub_evaluation(ev, torch.nonzero(conv).flatten()))
        running = ~conv & ~st.done[cur]
        # the barrier parameter: lowered while the barrier problem is solved (IPOPT's
        # monotone rule, several times in one iteration where it holds at once)
        ip = opts.interior
        for _ in range(20):
            mu = st.mu[cur]
            e_mu = torch.maximum(
                torch.maximum(stat / s_d, prim), self._complementarity(st, cur, mu) / s_c
            )
            lower = running & (e_mu <= ip.barrier_tol * mu) & (mu > self.mu_min)
            if not bool(lower.any()):
                break
            new = torch.clamp(
                torch.minimum(ip.mu_linear * mu, mu.pow(ip.mu_power)), min=self.mu_min
            )
            st.mu[cur[lower]] = new[lower]
            st.reset_filter(cur[lower])
        if ip.polish and opts.polish:
            ask = running & (st.mu[cur] <= ip.polish_mu) & (st.mu[cur] < st.polished_mu[cur])
            if bool(ask.any()):
                pos = torch.nonzero(ask).flatten()
                done = self._polish(st, cur[pos], sub_evaluation(ev, pos))
                polished = torch.cat([polished, cur[pos[done]]])
                running[pos[done]] = False
        return torch.nonzero(running).flatten(), polished

    def _finish(self, st: InteriorState, rows: torch.Tensor, ev: Evaluation) -> None:
        """The converged scenes ``rows``: ``λ_g = z``, 0 on the rows with ``z < s`` where the
        stationarity holds without them."""
        lam_h = [v[rows] for v in st.lam_h]
        z = [v[rows] for v in st.z]
        zeroed = [torch.where(zi < si[rows], torch.zeros_like(zi), zi) for zi, si in zip(z, st.s)]
        stat = lagrangian_gradient(ev, lam_h, zeroed).abs().flatten(1).amax(1)
        use = stat <= self.opts.tol_stationarity
        for dst, zi, zz in zip(st.lam_g, z, zeroed):
            dst[rows] = torch.where(use[:, None, None], zz, zi)
        st.stationarity[rows] = torch.where(use, stat, st.stationarity[rows])
        st.done[rows] = True
        st.converged[rows] = True

    def _polish(self, st: InteriorState, rows: torch.Tensor, ev: Evaluation) -> torch.Tensor:
        """The KKT polish of the scenes ``rows`` on the rows with ``z > s``; ``(k,)`` bool:
        where it finished them (converged, ``λ`` exact)."""
        st.polished_mu[rows] = st.mu[rows]
        active = [z[rows] > s[rows] for s, z in zip(st.s, st.z)]
        lam_g = [
            torch.where(a, z[rows], torch.zeros_like(a, dtype=z.dtype))
            for a, z in zip(active, st.z)
        ]
        ok, px, ph, pg, pstat, pviol, steps = polish(
            self.model, self.opts, self.backend, st.x[rows], rows,
            [v[rows] for v in st.lam_h], lam_g, active,
        )  # fmt: skip
        st.iterations[rows] += steps
        good = rows[ok]
        if good.numel() > 0:
            st.x[good] = px[ok]
            for dst, src in zip(st.lam_h, ph):
                dst[good] = src[ok]
            for dst, src in zip(st.lam_g, pg):
                dst[good] = src[ok]
            st.stationarity[good] = pstat[ok]
            st.violation[good] = pviol[ok]
            st.objective[good] = self.model.objective(px[ok], good)
            st.done[good] = True
            st.converged[good] = True
        return ok

    # --- one iteration --------------------------------------------------------------------

    def _iterate(self, st: InteriorState, cur: torch.Tensor, ev: Evaluation) -> None:
        """One primal-dual step of the scenes ``cur`` (evaluated in ``ev``)."""
        x = st.x[cur]
        lam_h = [v[cur] for v in st.lam_h]
        s = [v[cur] for v in st.s]
        z = [v[cur] for v in st.z]
        mu = st.mu[cur]
        system = barrier_system(self.model, ev, x, cur, lam_h, s, z, mu)
        delta, factored = factorize_system(self.backend, system, st.damping[cur])
        st.damping[cur] = torch.where(factored & (delta > 0), delta, st.damping[cur])
        step = barrier_step(system)
        tau = torch.clamp(1.0 - mu, min=self.opts.interior.tau_min)
        alpha_z = boundary_step(z, step.dz, tau)
        search = FilterSearch(
            self.model, st, cur, system, step, tau, self.opts.interior.max_backtracks
        )
        search.run()
        bad = ~search.accepted | ~step.ok
        st.failed[cur[bad]] = True
        st.done[cur[bad]] = True
        good = torch.nonzero(~bad).flatten()
        if good.numel() == 0:
            return
        rows = cur[good]
        a3 = search.alpha[good][:, None, None]
        az = alpha_z[good][:, None, None]
        st.x[rows] = search.x_new[good]
        for dst, old, new in zip(st.lam_h, lam_h, step.lam_h):
            dst[rows] = old[good] + a3 * (new[good] - old[good])
        m3 = mu[good][:, None, None]
        for dst_s, dst_z, s_new, zi, dzi in zip(st.s, st.z, search.s_new, z, step.dz):
            sg = s_new[good]
            dst_s[rows] = sg
            z_new = zi[good] + az * dzi[good]
            dst_z[rows] = torch.minimum(
                torch.maximum(z_new, m3 / (KAPPA_SIGMA * sg)), KAPPA_SIGMA * m3 / sg
            )
        st.iterations[rows] += 1
        self._filter_resets(st, cur, search.blocked)
        if search.full_ev is not None and search.full_rows.numel() > 0:
            self.known = (cur[search.full_rows], sub_evaluation(search.full_ev, search.full_pos))
        grow = ~search.ftype[good]
        if bool(grow.any()):
            pos = good[grow]
            slot = st.filled[rows[grow]] % FILTER_SIZE
            st.theta_f[rows[grow], slot] = (1.0 - GAMMA_THETA) * search.theta0[pos]
            st.phi_f[rows[grow], slot] = search.phi0[pos] - GAMMA_PHI * search.theta0[pos]
            st.filled[rows[grow]] += 1

    @staticmethod
    def _filter_resets(st: InteriorState, cur: torch.Tensor, blocked: torch.Tensor) -> None:
        """Count the successive iterations the filter blocked a step; reset the filters of the
        scenes where that reached :data:`~torchikkt.plan.interior_search.FILTER_RESET_TRIGGER`
        (at most :data:`~torchikkt.plan.interior_search.FILTER_RESETS` times)."""
        count = torch.where(blocked, st.blocked[cur] + 1, 0)
        reset = (count >= FILTER_RESET_TRIGGER) & (st.resets[cur] < FILTER_RESETS)
        st.blocked[cur] = torch.where(reset, 0, count)
        if bool(reset.any()):
            st.resets[cur[reset]] += 1
            st.reset_filter(cur[reset])

    @staticmethod
    def _record(st: InteriorState, it: int, polished: torch.Tensor) -> dict[str, Any]:
        """The history entry of one iteration."""
        return {
            "outer": it,
            "objective": st.objective.tolist(),
            "violation": st.violation.tolist(),
            "stationarity": st.stationarity.tolist(),
            "mu": st.mu.tolist(),
            "polished": polished.tolist(),
        }
