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


def _pick(t: torch.Tensor, idx: torch.Tensor, whole: bool) -> torch.Tensor:
    """``t[idx]``, or ``t`` itself where ``idx`` is all of its rows in order (``whole``)."""
    return t if whole else t[idx]


def _put(dst: torch.Tensor, idx: torch.Tensor, src: torch.Tensor, whole: bool) -> torch.Tensor:
    """``dst`` with its rows ``idx`` set to ``src`` (in place), or ``src`` itself where ``idx``
    is all of them (``whole``: the caller rebinds, nothing is copied)."""
    if whole:
        return src
    dst[idx] = src
    return dst


def _flat(parts: list[torch.Tensor], like: torch.Tensor) -> torch.Tensor:
    """The non-empty ``parts`` (each ``(B, ...)``) flattened and joined: ``(B, Σ size)``."""
    b = like.shape[0]
    flat = [v.reshape(b, -1) for v in parts if v.numel() > 0]
    if not flat:
        return like.new_zeros(b, 0)
    return flat[0] if len(flat) == 1 else torch.cat(flat, 1)


def _amax(t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """Per scene the largest entry of ``t (B, k)`` (0 where ``k`` is 0)."""
    return t.amax(1) if t.shape[1] > 0 else like.new_zeros(like.shape[0])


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
        opts = self.opts
        rows: list[torch.Tensor] = []  # per iteration (4, B): what the history reports
        polished_at: list[list[int]] = []
        self.known: tuple[torch.Tensor, Evaluation] | None = None
        for _ in range(opts.max_iterations + 1):
            cur = torch.nonzero(~st.done).flatten()
            if cur.numel() == 0:
                break
            ev = self._evaluation(st, cur)
            keep, polished = self._check(st, cur, ev)
            if keep.numel() < cur.numel():
                cur, ev = cur[keep], sub_evaluation(ev, keep)
            if cur.numel() > 0 and int(st.iterations.max()) >= opts.max_iterations:
                out = st.iterations[cur] >= opts.max_iterations
                st.done[cur[out]] = True
                keep = torch.nonzero(~out).flatten()
                cur, ev = cur[keep], sub_evaluation(ev, keep)
            if cur.numel() > 0:
                self._iterate(st, cur, ev)
            rows.append(torch.stack([st.objective, st.violation, st.stationarity, st.mu]))
            polished_at.append(polished.tolist() if polished.numel() > 0 else [])
        table = torch.stack(rows).tolist() if rows else []
        keys = ("objective", "violation", "stationarity", "mu")
        return [
            {"outer": it, **dict(zip(keys, entry)), "polished": done}
            for it, (entry, done) in enumerate(zip(table, polished_at))
        ]

    def _evaluation(self, st: InteriorState, cur: torch.Tensor) -> Evaluation:
        """The evaluation (derivatives, exact Hessian) of the scenes ``cur`` at their iterates:
        that of the line search where it took the full step (``self.known``), new elsewhere."""
        known, self.known = self.known, None
        if known is None:
            return self.model.evaluate(st.x[cur], cur, derivatives=True, curvature=True)
        rows, ev_known = known
        if rows.numel() == cur.numel() and (
            cur.numel() == st.done.numel() or bool(torch.equal(rows, cur))
        ):
            return ev_known  # (both are sorted: the same scenes)
        where = torch.full((st.done.numel(),), -1, dtype=torch.long, device=cur.device)
        where[rows] = torch.arange(rows.numel(), device=cur.device)
        pos = where[cur]
        have = pos >= 0
        if bool(have.all()):
            return sub_evaluation(ev_known, pos)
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
        """``(stationarity, primal, violation, sz, scales)`` of the scenes ``cur``: ``‖∇L‖∞``,
        ``max(|h|, |g + s|)``, ``max(|h|, g⁺)``, ``s z (C, rows)`` (flat) and IPOPT's
        ``(s_d, s_c)`` divisors of the barrier error."""
        nc = cur.numel()
        whole = nc == st.done.numel()
        lam_h = [_pick(v, cur, whole) for v in st.lam_h]
        s = [_pick(v, cur, whole) for v in st.s]
        z = [_pick(v, cur, whole) for v in st.z]
        stat = lagrangian_gradient(ev, lam_h, z).abs().reshape(nc, -1).amax(1)
        like = ev.f
        h = _flat([v.values for v in ev.eq], like)
        g = _flat([v.values for v in ev.ineq], like)
        sf, zf = _flat(s, like), _flat(z, like)
        max_h = _amax(h.abs(), like)
        prim = torch.maximum(max_h, _amax((g + sf).abs(), like))
        viol = torch.maximum(max_h, _amax(g, like).clamp(min=0))
        sz = sf * zf
        count_h, count_z = float(h.shape[1]), float(sf.shape[1])
        size_h = _flat(lam_h, like).abs().sum(1)
        size_z = zf.abs().sum(1)
        s_d = ((size_h + size_z) / max(count_h + count_z, 1.0)).clamp(min=SCALE_MAX) / SCALE_MAX
        s_c = (size_z / max(count_z, 1.0)).clamp(min=SCALE_MAX) / SCALE_MAX
        return stat, prim, viol, sz, (s_d, s_c)

    def _check(self, st: InteriorState, cur: torch.Tensor, ev: Evaluation):
        """Mark the scenes ``cur`` that converged (or that the polish finished) done, lower
        ``μ`` where the barrier problem is solved; ``(keep, polished)``: positions into
        ``cur`` of the scenes that go on, and the scenes the polish finished."""
        opts = self.opts
        whole = cur.numel() == st.done.numel()
        stat, prim, viol, sz, (s_d, s_c) = self._errors(st, cur, ev)
        comp0 = _amax(sz, ev.f)
        if whole:
            st.objective, st.violation, st.stationarity = ev.f.clone(), viol, stat
        else:
            st.objective[cur] = ev.f
            st.violation[cur] = viol
            st.stationarity[cur] = stat
        tol_s, tol_v = opts.tol_stationarity, opts.tol_violation
        conv = (stat <= tol_s) & (viol <= tol_v) & (prim <= tol_v) & (comp0 <= tol_s)
        polished = cur[:0]
        ip = opts.interior
        # the barrier parameter: lowered while the barrier problem is solved (IPOPT's
        # monotone rule, several times in one iteration where it holds at once)
        mu = _pick(st.mu, cur, whole)
        e_fixed = torch.maximum(stat / s_d, prim)
        lower = self._lower(e_fixed, sz, s_c, mu)
        flags = torch.stack([conv.any(), lower.any()]).tolist()
        if flags[0]:
            polished = self._converged(st, cur, ev, conv)
        running = ~conv & ~st.done[cur] if flags[0] or not whole else ~conv
        lower &= running
        for _ in range(20):
            if not flags[1]:
                break
            new = torch.clamp(
                torch.minimum(ip.mu_linear * mu, mu.pow(ip.mu_power)), min=self.mu_min
            )
            mu = torch.where(lower, new, mu)
            st.mu[cur[lower]] = new[lower]
            st.reset_filter(cur[lower])
            lower = running & self._lower(e_fixed, sz, s_c, mu)
            flags[1] = bool(lower.any())
        if ip.polish and opts.polish:
            ask = running & (mu <= ip.polish_mu) & (mu < st.polished_mu[cur])
            if bool(ask.any()):
                pos = torch.nonzero(ask).flatten()
                done = self._polish(st, cur[pos], sub_evaluation(ev, pos))
                polished = torch.cat([polished, cur[pos[done]]])
                running[pos[done]] = False
        if whole and flags == [False, False] and not (ip.polish and opts.polish):
            return torch.arange(cur.numel(), device=cur.device), polished
        return torch.nonzero(running).flatten(), polished

    def _lower(self, e_fixed, sz, s_c, mu) -> torch.Tensor:
        """Where the barrier problem of ``μ`` is solved (its error at most ``barrier_tol μ``)
        and ``μ`` is above its floor."""
        comp = _amax((sz - mu[:, None]).abs(), mu)
        e_mu = torch.maximum(e_fixed, comp / s_c)
        return (e_mu <= self.opts.interior.barrier_tol * mu) & (mu > self.mu_min)

    def _converged(self, st: InteriorState, cur, ev: Evaluation, conv) -> torch.Tensor:
        """Finish the scenes ``cur[conv]`` (below float64 by the polish first, where it
        applies); returns the scenes the polish finished (``conv`` is cleared there)."""
        polished = cur[:0]
        # below float64 the barrier iterates stop at the raised tolerances, O(μ) inside the
        # active rows: the polish's active-set Newton steps end them on their active set
        low = torch.finfo(ev.f.dtype).eps > torch.finfo(torch.float64).eps
        if low and self.opts.polish:
            pos = torch.nonzero(conv).flatten()
            done = self._polish(st, cur[pos], sub_evaluation(ev, pos))
            polished = cur[pos[done]]
            conv[pos[done]] = False
            st.done[polished] = True
        if bool(conv.any()):
            self._finish(st, cur[conv], sub_evaluation(ev, torch.nonzero(conv).flatten()))
        return polished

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
        whole = cur.numel() == st.done.numel()
        x = _pick(st.x, cur, whole)
        lam_h = [_pick(v, cur, whole) for v in st.lam_h]
        s = [_pick(v, cur, whole) for v in st.s]
        z = [_pick(v, cur, whole) for v in st.z]
        mu = _pick(st.mu, cur, whole)
        system = barrier_system(self.model, ev, x, cur, lam_h, s, z, mu)
        damping = _pick(st.damping, cur, whole)
        delta, factored = factorize_system(self.backend, system, damping)
        damping = torch.where(factored & (delta > 0), delta, damping)
        st.damping = _put(st.damping, cur, damping, whole)
        step = barrier_step(system)
        tau = torch.clamp(1.0 - mu, min=self.opts.interior.tau_min)
        alpha_z = boundary_step(z, step.dz, tau)
        search = FilterSearch(
            self.model, st, cur, system, step, tau, self.opts.interior.max_backtracks, x
        )
        search.run()
        ok = search.accepted & step.ok
        if not bool(ok.all()):
            bad = ~ok
            st.failed[cur[bad]] = True
            st.done[cur[bad]] = True
            good = torch.nonzero(ok).flatten()
            if good.numel() == 0:
                return
            whole = False
        else:
            good = torch.arange(cur.numel(), device=cur.device)
        self._update(st, cur[good] if not whole else cur, good, whole, search, step, alpha_z)

    def _update(self, st: InteriorState, rows, good, whole: bool, search: FilterSearch,
                step, alpha_z) -> None:  # fmt: skip
        """The new iterates of the scenes ``rows`` (positions ``good`` in the search; ``whole``:
        all scenes), the filter's augmentation and resets, and the evaluation to reuse."""
        a3 = _pick(search.alpha, good, whole)[:, None, None]
        az = _pick(alpha_z, good, whole)[:, None, None]
        m3 = _pick(search.system.mu, good, whole)[:, None, None]
        x_new, s_new = search.x_new, search.s_new
        if x_new is None or s_new is None:  # (not reachable: every scene kept took a point)
            raise RuntimeError("interior point: an accepted scene without a trial point")
        st.x = _put(st.x, rows, _pick(x_new, good, whole), whole)
        system = search.system
        st.lam_h = [
            _put(
                dst,
                rows,
                _pick(old, good, whole) + a3 * (_pick(new, good, whole) - _pick(old, good, whole)),
                whole,
            )
            for dst, old, new in zip(st.lam_h, system.lam_h, step.lam_h)
        ]
        new_s, new_z = [], []
        for dst_s, dst_z, sn, zi, dzi in zip(st.s, st.z, s_new, system.z, step.dz):
            sg = _pick(sn, good, whole)
            z_new = _pick(zi, good, whole) + az * _pick(dzi, good, whole)
            q = m3 / sg
            z_new = torch.clamp(z_new, min=q / KAPPA_SIGMA, max=q * KAPPA_SIGMA)
            new_s.append(_put(dst_s, rows, sg, whole))
            new_z.append(_put(dst_z, rows, z_new, whole))
        st.s, st.z = new_s, new_z
        if whole:
            st.iterations = st.iterations + 1
        else:
            st.iterations[rows] += 1
        cur = search.cur
        self._filter_resets(st, cur, search.blocked)
        if search.full_ev is not None and search.full_rows.numel() > 0:
            ev = search.full_ev
            if search.full_pos.numel() < ev.f.shape[0]:
                ev = sub_evaluation(ev, search.full_pos)
            self.known = (cur[search.full_rows], ev)
        grow = ~_pick(search.ftype, good, whole)
        if bool(grow.any()):
            pos = good[grow]
            at = rows[grow]
            slot = st.filled[at] % FILTER_SIZE
            st.theta_f[at, slot] = (1.0 - GAMMA_THETA) * search.theta0[pos]
            st.phi_f[at, slot] = search.phi0[pos] - GAMMA_PHI * search.theta0[pos]
            st.filled[at] += 1

    @staticmethod
    def _filter_resets(st: InteriorState, cur: torch.Tensor, blocked: torch.Tensor) -> None:
        """Count the successive iterations the filter blocked a step; reset the filters of the
        scenes where that reached :data:`~torchikkt.plan.interior_search.FILTER_RESET_TRIGGER`
        (at most :data:`~torchikkt.plan.interior_search.FILTER_RESETS` times)."""
        whole = cur.numel() == st.done.numel()
        count = torch.where(blocked, _pick(st.blocked, cur, whole) + 1, 0)
        reset = (count >= FILTER_RESET_TRIGGER) & (_pick(st.resets, cur, whole) < FILTER_RESETS)
        st.blocked = _put(st.blocked, cur, torch.where(reset, 0, count), whole)
        if bool(reset.any()):
            st.resets[cur[reset]] += 1
            st.reset_filter(cur[reset])
