"""The evaluation model of the planner: cost and constraints of a batch of scenes.

:class:`Model` evaluates, for trajectories ``x`` of some of the scenes ``y`` of a planning
call, the cost ``f`` with its gradient and Gauss-Newton (or exact) Hessian in block-banded form,
and the constraint values with their window Jacobians. Affine terms keep their constant
Jacobian and per-scene offset (:class:`TermCache`); squared-feature costs are evaluated term by
term (skipping zero weights); other costs by autograd.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

from ..costs.base import Cost, Residual
from ..costs.squared import SquaredFeatureCost
from ..errors import ShapeError
from ..problem.problem import Problem
from ..problem.terms import Term, TermValue
from ..problem.windows import WindowJacobian, window_index
from .banded import BlockBandedMatrix
from .options import PlanOptions


@dataclass
class _Eval:
    f: torch.Tensor  # (B,)
    eq: list[TermValue]
    ineq: list[TermValue]
    grad_f: torch.Tensor | None = None  # (B, T, n)
    hess_f: BlockBandedMatrix | None = None


def _jac(tv: TermValue) -> WindowJacobian:
    """``tv.jacobian`` of an evaluation with derivatives (which always has one)."""
    assert tv.jacobian is not None
    return tv.jacobian


def _is_linear_term(term: Term) -> bool:
    """Whether ``term`` declares itself affine (:attr:`~torchikkt.problem.Term.affine`)."""
    return bool(term.affine)


def _window_hessian(
    term: Term,
    x: torch.Tensor,
    y: torch.Tensor,
    weights: torch.Tensor,
    keep: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``Σ_i ω_{r,i} ∇² term_i`` per window: ``(B, R, K, n, K, n)`` and the index ``(R, K)``.

    ``keep (R,)`` (bool) restricts it to some of the term's steps (``weights`` are given for
    all of them); the returned blocks and index are those of the kept steps.
    """
    steps = term.steps(x.shape[1] - 1).to(x.device)
    if keep is not None:
        steps, weights = steps[keep], weights[:, keep]
    index = window_index(steps, term.order)
    b, r, k1, n = x.shape[0], index.shape[0], index.shape[1], x.shape[2]
    windows = x[:, index].reshape(b * r, k1, n)
    t = steps.to(x.dtype)[None, :].expand(b, r).reshape(-1)
    yy = y[:, None, :].expand(b, r, y.shape[1]).reshape(b * r, -1)
    flat = term.window_hessian(windows, yy, t, weights.reshape(b * r, -1))
    hess = flat.reshape(b, r, k1, n, k1, n)
    return hess, index


_CURVATURE_RTOL = 1e-12
"""Windows whose weight is below this fraction of the cost's largest weight skip their
second-order Hessian terms (``Σ w φ ∇²φ``; a Hessian approximation of relative size below
1e-12, while the objective and its gradient stay exact, so the solution does not move)."""


class _TermCache:
    """Evaluates one term; affine terms reuse their constant Jacobian and per-scene offset."""

    def __init__(self, term: Term, x: torch.Tensor, y: torch.Tensor) -> None:
        self.term = term
        self.linear = _is_linear_term(term)
        self.y = y
        if self.linear:
            zero = torch.zeros_like(x)
            tv = term.evaluate(zero, y)
            self.steps = tv.steps
            self.offset = tv.values  # value at x = 0, (B_all, R, m)
            assert tv.jacobian is not None  # evaluate(jacobian=True) always returns one
            self.jac = tv.jacobian.values[:1].clone()  # (1, R, m, K, n), constant
            self.index = tv.jacobian.index
            self.horizon = tv.jacobian.horizon

    def evaluate(self, x: torch.Tensor, scenes: torch.Tensor, jacobian: bool) -> TermValue:
        if not self.linear:
            tv = self.term.evaluate(x, self.y[scenes], jacobian=jacobian)
            if tv.values.dtype != x.dtype:  # a user function promoted the dtype
                jac = tv.jacobian
                if jac is not None:
                    jac = dataclasses.replace(jac, values=jac.values.to(x.dtype))
                tv = TermValue(tv.term, tv.steps, tv.values.to(x.dtype), jac)
            return tv
        b = x.shape[0]
        if self.jac.shape[1] == 0:
            values = self.offset[scenes]
        else:
            values = torch.einsum("rmkn,brkn->brm", self.jac[0], x[:, self.index])
            values = values + self.offset[scenes]
        jac = None
        if jacobian:
            jac = WindowJacobian(self.jac.expand(b, *self.jac.shape[1:]), self.index, self.horizon)
        return TermValue(self.term, self.steps, values, jac)


class _Model:
    """Cost and constraints of one planning call over a batch of scenes ``y``.

    All evaluations take the indices ``scenes`` of the scenes that ``x`` belongs to.
    """

    def __init__(
        self, cost: Cost, problem: Problem, opts: PlanOptions, x: torch.Tensor, y: torch.Tensor
    ) -> None:
        self.cost = cost
        self.problem = problem
        self.opts = opts
        self.y = y
        self.horizon = x.shape[1] - 1
        self.n = x.shape[2]
        self.backend = opts.backend
        with torch.no_grad():
            blocks = cost.residuals(x[:1], y[:1])
            self.eq = [_TermCache(t, x, y) for t in problem.equalities]
            self.ineq = [_TermCache(t, x, y) for t in problem.inequalities]
            # squared-feature costs whose residuals we can evaluate ourselves (fast path)
            self.squared = (
                isinstance(cost, SquaredFeatureCost)
                and type(cost).residuals is SquaredFeatureCost.residuals
                and type(cost).forward is SquaredFeatureCost.forward
            )
            if self.squared:
                assert isinstance(cost, SquaredFeatureCost)  # checked just above
                # Features whose weights are all zero add nothing to f, ∇f or ∇²f: skip them
                # (learned costs keep many candidate features at exactly zero weight).
                pairs = [
                    (t, w.detach().to(x))
                    for t, w in zip(cost.features, cost.feature_weights())
                    if bool((w != 0).any())
                ]
                self.feature_terms = [t for t, _ in pairs]
                self.features = [_TermCache(t, x, y) for t, _ in pairs]
                self.weights = [w for _, w in pairs]
                top = max((float(w.abs().max()) for w in self.weights), default=0.0)
                self.curvature_floor = _CURVATURE_RTOL * top
        self.residual = blocks is not None
        orders = [t.order for t in problem.equalities + problem.inequalities]
        if self.residual:
            assert blocks is not None  # self.residual says so
            orders += [blk.jacobian.values.shape[3] - 1 for blk in blocks]
            self.cost_order = max(orders) if orders else 0
        else:
            mode = opts.general_hessian
            if mode == "auto":
                mode = "dense" if self.horizon * self.n <= 1500 else "banded"
            if mode == "dense":
                self.cost_order = self.horizon - 1
            else:
                base = max([t.order for t in problem.terms] + [0])
                self.cost_order = base if opts.cost_order is None else opts.cost_order
            orders.append(self.cost_order)
        self.order = min(max(orders), self.horizon - 1)
        self.curvature_features = self.squared

    def all_scenes(self) -> torch.Tensor:
        return torch.arange(self.y.shape[0], device=self.y.device)

    def penalty_scale(self, x: torch.Tensor) -> torch.Tensor:
        """Mean cost curvature over mean squared constraint-gradient norm, per scene ``(B,)``."""
        ev = self.evaluate(x, self.all_scenes(), derivatives=True)
        assert ev.hess_f is not None  # derivatives=True
        s_f = ev.hess_f.diagonal().abs().mean(1)
        rows = [
            _jac(v).values.pow(2).sum((3, 4)).flatten(1)
            for v in ev.eq + ev.ineq
            if v.values.shape[1] > 0
        ]
        s_c = torch.cat(rows, 1).mean(1) if rows else torch.ones_like(s_f)
        ratio = s_f / s_c
        return torch.where(torch.isfinite(ratio) & (ratio > 0), ratio, torch.ones_like(ratio))

    # --- values ---------------------------------------------------------------------------

    def objective(self, x: torch.Tensor, scenes: torch.Tensor) -> torch.Tensor:
        """``f(x, y)`` of the given scenes ``(B,)``."""
        with torch.no_grad():
            if self.squared:
                f = x.new_zeros(x.shape[0])
                for fc, w in zip(self.features, self.weights):
                    vals = fc.evaluate(x, scenes, jacobian=False).values
                    f = f + (vals.pow(2).sum(-1) * w).sum(-1)
                return f
            return self.cost(x, self.y[scenes]).detach().to(x.dtype)

    def evaluate(
        self, x: torch.Tensor, scenes: torch.Tensor, *, derivatives: bool, curvature: bool = False
    ) -> _Eval:
        """Cost, constraints and (optionally) cost gradient, GN/exact Hessian and Jacobians."""
        with torch.no_grad():
            eq = [c.evaluate(x, scenes, derivatives) for c in self.eq]
            ineq = [c.evaluate(x, scenes, derivatives) for c in self.ineq]
        if not derivatives:
            return _Eval(self.objective(x, scenes), eq, ineq)
        if self.residual:
            f, grad, hess = self._residual_parts(x, scenes, curvature)
        else:
            f, grad, hess = self._general_parts(x, self.y[scenes])
        return _Eval(f, eq, ineq, grad, hess)

    def _residual_blocks(self, x, scenes):
        if not self.squared:
            return self.cost.residuals(x, self.y[scenes])
        out = []
        for fc, w in zip(self.features, self.weights):
            tv = fc.evaluate(x, scenes, jacobian=True)
            out.append(Residual(tv.values, tv.jacobian, w))
        return out

    def _zeros_band(self, x: torch.Tensor) -> BlockBandedMatrix:
        return BlockBandedMatrix.zeros(
            x.shape[0], self.horizon, self.n, self.order, dtype=x.dtype, device=x.device
        )

    def _residual_parts(self, x, scenes, curvature):
        with torch.no_grad():
            blocks = self._residual_blocks(x, scenes)
            b = x.shape[0]
            f = x.new_zeros(b)
            grad = x.new_zeros(b, self.horizon, self.n)
            hess = self._zeros_band(x)
            for i, blk in enumerate(blocks):
                w = blk.weights.to(x)
                w = w.expand(b, -1) if w.ndim == 1 else w
                f = f + (blk.values.pow(2).sum(-1) * w).sum(-1)
                grad = grad + blk.jacobian.rmatvec(2.0 * w[..., None] * blk.values)
                hess.add_gram(blk.jacobian, 2.0 * w)
                if curvature and self.curvature_features:
                    term = self.feature_terms[i]
                    keep = (w.abs() > self.curvature_floor).any(0)  # (R,)
                    if not _is_linear_term(term) and bool(keep.any()):
                        h, index = _window_hessian(
                            term,
                            x,
                            self.y[scenes],
                            2.0 * w[..., None] * blk.values,
                            None if bool(keep.all()) else keep,
                        )
                        hess.add_window_blocks(h, index)
        return f, grad, hess

    def _general_parts(self, x, y):
        b, horizon, n = x.shape[0], self.horizon, self.n
        k = self.cost_order
        colors = min(2 * k + 1, horizon)
        with torch.enable_grad():
            free = x[:, 1:].detach().clone().requires_grad_(True)
            full = torch.cat([x[:, :1].detach(), free], dim=1)
            fval = self.cost(full, y)
            if fval.shape != (b,):
                raise ShapeError(f"the cost must return shape ({b},), got {tuple(fval.shape)}")
            (grad,) = torch.autograd.grad(fval.sum(), free, create_graph=True)
            probes = x.new_zeros(colors, n, b, horizon, n)
            s = torch.arange(horizon, device=x.device)
            for q in range(n):
                probes[s % colors, q, :, s, q] = 1.0
            probes = probes.reshape(colors * n, b, horizon, n)
            try:
                (hv,) = torch.autograd.grad(
                    grad, free, grad_outputs=probes, retain_graph=True, is_grads_batched=True
                )
            except RuntimeError:
                hv = torch.stack(
                    [
                        torch.autograd.grad(grad, free, grad_outputs=v, retain_graph=True)[0]
                        for v in probes
                    ]
                )
        hv = hv.detach().reshape(colors, n, b, horizon, n)
        order = self.order
        ss = torch.arange(horizon, device=x.device)[:, None]
        dd = torch.arange(order + 1, device=x.device)[None, :]
        col = ss - dd
        color = col % colors
        gathered = hv[color, :, :, ss.expand_as(col), :]  # (T, K, n_q, B, n_p)
        data = gathered.permute(3, 0, 1, 4, 2).contiguous()
        valid = (col >= 0) & (dd <= k)
        data = data * valid.to(data)[None, :, :, None, None]
        diag = data[:, :, 0]
        data[:, :, 0] = 0.5 * (diag + diag.transpose(-1, -2))
        dtype = x.dtype
        return fval.detach().to(dtype), grad.detach().to(dtype), BlockBandedMatrix(data.to(dtype))


# --- functions of an evaluation ------------------------------------------------------


def _bmax(values: list[torch.Tensor], b: int, like: torch.Tensor) -> torch.Tensor:
    parts = [v.reshape(b, -1) for v in values if v.numel() > 0]
    if not parts:
        return like.new_zeros(b)
    return torch.cat(parts, dim=1).amax(dim=1)


def _violation(ev: _Eval) -> torch.Tensor:
    b = ev.f.shape[0]
    return _bmax(
        [v.values.abs() for v in ev.eq] + [v.values.clamp(min=0) for v in ev.ineq], b, ev.f
    )


def _al_merit(ev: _Eval, lam_h, lam_g, mu) -> torch.Tensor:
    m = mu[:, None, None]
    out = ev.f.clone()
    for v, lam in zip(ev.eq, lam_h):
        out = out + (lam * v.values + 0.5 * m * v.values.pow(2)).flatten(1).sum(1)
    for v, lam in zip(ev.ineq, lam_g):
        shifted = (lam + m * v.values).clamp(min=0)
        out = out + ((shifted.pow(2) - lam.pow(2)) / (2.0 * m)).flatten(1).sum(1)
    return out


def _al_multipliers(ev: _Eval, lam_h, lam_g, mu):
    """First-order multiplier estimates ``λ_h + μ h`` and ``max(0, λ_g + μ g)``."""
    m = mu[:, None, None]
    new_h = [lam + m * v.values for v, lam in zip(ev.eq, lam_h)]
    new_g = [(lam + m * v.values).clamp(min=0) for v, lam in zip(ev.ineq, lam_g)]
    return new_h, new_g


def _lagrangian_gradient(ev: _Eval, nu_h, nu_g) -> torch.Tensor:
    assert ev.grad_f is not None  # an evaluation with derivatives
    grad = ev.grad_f.clone()
    for v, nu in zip(ev.eq + ev.ineq, list(nu_h) + list(nu_g)):
        if v.values.shape[1] > 0:
            grad = grad + _jac(v).rmatvec(nu)
    return grad


def _select(items, idx):
    return [t[idx] for t in items]


def _sub_eval(ev: _Eval, idx) -> _Eval:
    def sub_tv(tv: TermValue) -> TermValue:
        jac = tv.jacobian
        if jac is not None:
            jac = dataclasses.replace(jac, values=jac.values[idx])
        return TermValue(tv.term, tv.steps, tv.values[idx], jac)

    return _Eval(
        ev.f[idx],
        [sub_tv(v) for v in ev.eq],
        [sub_tv(v) for v in ev.ineq],
        None if ev.grad_f is None else ev.grad_f[idx],
        None if ev.hess_f is None else ev.hess_f.select(idx),
    )
