"""Fitting nonlinear weight maps (Gaussian time profiles) by minimizing the KKT loss."""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from typing_extensions import Unpack

from ..costs.squared import SquaredFeatureCost
from ..costs.weights import Gaussian
from ..errors import ConfigError, QPSolveError
from ..fit_options import FitKeywords, FitOptions, NonlinearKeywords
from ..problem.problem import Problem
from .exact import fit_linear
from .loss import KKTLoss
from .multipliers import Projector, active_sets
from .result import FitResult, fit_result


class _SlotResiduals:
    """The Lagrangian gradients of the demos as a linear map of the slot weights.

    ``∇ₓf⁽ᵈ⁾ = G_d w`` with ``G_d`` fixed by the demos (features are evaluated once), and the
    least-squares multipliers remove the component in the span of the active constraints:
    ``r_d = G_d w - B_d (B_dᵀ G_d) w`` with ``B_d`` an orthonormal basis of that span. The
    residual is formed as a vector (never as ``‖G w‖² - ‖Bᵀ G w‖²``, which would cancel to
    noise at an exact fit). Only for free multipliers (``nonneg=False``).
    """

    def __init__(self, cost: SquaredFeatureCost, problem: Problem, x, y, tol: float) -> None:
        gs = cost.gradient_matrices(x, y)
        sets = active_sets(problem, x, y, tol) if problem.has_constraints else [None] * len(gs)
        self.g: list[torch.Tensor] = []
        self.basis: list[torch.Tensor | None] = []
        self.coupling: list[torch.Tensor | None] = []
        for d, (g, s) in enumerate(zip(gs, sets)):
            coo = g.tocoo()
            idx = torch.as_tensor(np.vstack([coo.row, coo.col]), dtype=torch.long)
            gt = torch.sparse_coo_tensor(
                idx, torch.as_tensor(coo.data), g.shape, check_invariants=True
            ).coalesce()
            self.g.append(gt)
            if s is not None and s.size:
                b = Projector(s.jacobian, context=f"demo {d}: ").basis.to(torch.float64)
                self.basis.append(b)
                self.coupling.append(torch.as_tensor((g.T @ b.numpy()).T))  # (r, E)
            else:
                self.basis.append(None)
                self.coupling.append(None)

    def loss(self, w: torch.Tensor) -> torch.Tensor:
        """``Σ_d ‖r_d(w)‖²`` (differentiable in ``w``)."""
        total = w.new_zeros(())
        for g, b, c in zip(self.g, self.basis, self.coupling):
            r = torch.sparse.mm(g, w[:, None])[:, 0]
            if b is not None and c is not None:
                r = r - b @ (c @ w)
            total = total + r.pow(2).sum()
        return total


def _normalized_loss(loss_fn, cost: SquaredFeatureCost) -> torch.Tensor:
    """KKT loss of the weights scaled to ``Σ w = 1`` (the loss is quadratic in ``w``)."""
    w = cost.slot_weights()
    value = loss_fn.loss(w) if isinstance(loss_fn, _SlotResiduals) else loss_fn(cost).loss
    return value / w.sum().pow(2)


def _randomize(cost: SquaredFeatureCost, gen: torch.Generator) -> None:
    with torch.no_grad():
        for m in cost.weight_maps():
            if isinstance(m, Gaussian):
                lo, hi = float(m.steps.min()), float(m.steps.max())
                m.mean.fill_(lo + (hi - lo) * float(torch.rand((), generator=gen)))
                span = max(hi - lo, 1.0)
                m.log_std.fill_(math.log(1.0 + 0.25 * span * float(torch.rand((), generator=gen))))
                m.log_amplitude.fill_(math.log(0.1 + float(torch.rand((), generator=gen))))
            else:
                m.rho.copy_(0.1 + torch.rand(m.rho.shape, generator=gen, dtype=m.rho.dtype))


def _best_restart(
    cost: SquaredFeatureCost, objective: KKTLoss | _SlotResiduals, opts: FitOptions
) -> dict[str, torch.Tensor]:
    """L-BFGS from the cost's own parameters and ``opts.restarts - 1`` random ones; the
    state of the lowest normalized loss.

    Raises:
        QPSolveError: every restart failed.
    """
    gen = torch.Generator().manual_seed(opts.seed)
    best_state, best = None, math.inf
    for k in range(opts.restarts):
        if k > 0:
            _randomize(cost, gen)
        params = list(cost.parameters())
        opt = torch.optim.LBFGS(
            params,
            lr=1.0,
            max_iter=opts.max_iter,
            line_search_fn="strong_wolfe",
            tolerance_grad=1e-14,
            tolerance_change=1e-16,
        )

        def closure(opt=opt):
            opt.zero_grad()
            val = _normalized_loss(objective, cost)
            val.backward()
            return val

        try:
            opt.step(closure)
        except RuntimeError:
            continue
        with torch.no_grad():
            val = float(_normalized_loss(objective, cost))
        if math.isfinite(val) and val < best:
            best = val
            best_state = {k2: v.detach().clone() for k2, v in cost.state_dict().items()}
    if best_state is None:
        raise QPSolveError("every restart of the nonlinear fit failed (non-finite loss)")
    return best_state


def _normalize_scale(cost: SquaredFeatureCost) -> None:
    """Rescale so that ``Σ w = 1``: Gaussian amplitudes and linear ``ρ`` scale together."""
    with torch.no_grad():
        total = float(cost.slot_weights().sum())
        for m in cost.weight_maps():
            if isinstance(m, Gaussian):
                m.log_amplitude.sub_(math.log(total))
            else:
                m.rho.div_(total)


def fit_nonlinear(
    cost: SquaredFeatureCost,
    problem: Problem,
    x: torch.Tensor,
    y: torch.Tensor | None = None,
    *,
    options: FitOptions | Mapping[str, Any] | None = None,
    **keywords: Unpack[NonlinearKeywords],
) -> FitResult:
    """Minimize the normalized KKT loss over all map parameters with L-BFGS and restarts.

    Linear maps stay non-negative through the normalization only when their
    parameters do; use this for costs with at least one nonlinear map. The best
    restart is kept and written into ``cost``.

    Args:
        cost: the cost (updated in place).
        problem: constraints.
        x: ``(D, T+1, n)`` demos.
        y: ``(D, p)`` scenes.
        options: :class:`~torchikkt.kkt.FitOptions` (or a mapping of its keys): this fit
            uses ``tol`` (activity tolerance of inequalities), ``nonneg`` (``λ ≥ 0`` on
            active inequalities), ``restarts`` (random initializations, the first one is
            the cost's own), ``max_iter`` (L-BFGS iterations per restart), ``seed`` (of the
            restarts), ``relevance``, ``check_feasibility`` and ``feasibility_tol`` (see
            :func:`~torchikkt.kkt.fit_linear`).
        **keywords: those fields (:class:`~torchikkt.fit_options.NonlinearKeywords`);
            where given (not None) they override ``options``.

    Raises:
        NonFiniteError: NaN / inf in the demos.
        ConstraintViolationError: a demo violates a constraint (see ``check_feasibility``).
        QPSolveError: every restart failed.
        ConfigError: a bad option or a keyword of the exact fit.
    """
    start = time.perf_counter()
    allowed = FitOptions.SHARED + FitOptions.NONLINEAR
    opts = FitOptions.resolve(options, keywords, allowed, "fit_nonlinear")
    opts.check_unbounded("fit_nonlinear (L-BFGS over the maps' parameters)")
    tol, nonneg = opts.tol, opts.nonneg
    y = x.new_zeros(x.shape[0], 0) if y is None else y
    x, y = x.to(torch.float64), y.to(torch.float64)
    problem.check_cost(cost)
    problem.check_demos(
        x, y, check_feasibility=opts.check_feasibility, feasibility_tol=opts.feasibility_tol
    )
    loss_fn = KKTLoss(problem, x, y, tol=tol, nonneg=nonneg)
    # With free multipliers the residual is linear in the slot weights: evaluate the
    # features once instead of on every L-BFGS evaluation. λ ≥ 0 needs the KKT loss itself.
    objective: KKTLoss | _SlotResiduals = (
        loss_fn if nonneg else _SlotResiduals(cost, problem, x, y, tol)
    )
    cost.load_state_dict(_best_restart(cost, objective, opts))
    _normalize_scale(cost)
    with torch.no_grad():
        out = loss_fn(cost)
    flat = torch.cat([p.detach().reshape(-1) for p in cost.parameters()])
    return fit_result(
        cost,
        problem,
        flat,
        out.residuals.detach(),
        [m.detach() for m in out.multipliers],
        out.labels,
        "optimal",
        opts.relevance,
        start,
        "lbfgs",
        set_params=False,
    )


def fit(
    cost: SquaredFeatureCost,
    problem: Problem,
    x: torch.Tensor,
    y: torch.Tensor | None = None,
    *,
    options: FitOptions | Mapping[str, Any] | None = None,
    **keywords: Unpack[FitKeywords],
) -> FitResult:
    """Fit the weights of a squared-feature cost to demos (the cost is updated in place).

    Linear maps go to the exact QP (:func:`~torchikkt.kkt.fit_linear`), costs with a
    nonlinear map to :func:`fit_nonlinear` (L-BFGS with restarts). The result's weights are
    normalized to ``Σ w = 1`` and its multipliers belong to those weights.

    Args:
        cost: the cost whose weight maps are fit.
        problem: the constraints (its features are not used: the cost's are).
        x: ``(D, T+1, n)`` demos.
        y: ``(D, p)`` scenes (``None``: ``p = 0``).
        options: :class:`~torchikkt.kkt.FitOptions` (or a mapping of its keys): the fit
            uses its shared fields and those of its kind (the others are ignored).
        **keywords: fields of :class:`~torchikkt.kkt.FitOptions`
            (:class:`~torchikkt.fit_options.FitKeywords`, documented there); where given
            (not None) they override ``options``. The shared ones (``tol``, ``nonneg``,
            ``relevance``, ``check_feasibility``, ``feasibility_tol``, ``warn``) apply to
            both fits; ``method``, ``sparsity``, ``gamma``, ``p``, ``dca_iterations``,
            ``eps``, ``check_minima``, ``min_weight``, ``fixed_weights`` to linear maps
            only; ``restarts``, ``max_iter``, ``seed`` to nonlinear maps only.

    Returns:
        :class:`~torchikkt.kkt.FitResult`.

    Raises:
        ConfigError: an option of the other kind of fit (it names the fit it belongs to).
        QPSolveError, DegenerateFeaturesError: as :func:`~torchikkt.kkt.fit_linear`.
        NonFiniteError, ConstraintViolationError: NaN / inf or infeasible demos.
    """
    other = FitOptions.NONLINEAR if cost.linear else FitOptions.LINEAR
    wrong = sorted(k for k in other if keywords.get(k) is not None)
    if wrong:
        why = (
            "the nonlinear (L-BFGS) fit only; this cost's weight maps are all linear (exact QP)"
            if cost.linear
            else "the linear (exact QP) fit only; this cost has a nonlinear weight map (L-BFGS)"
        )
        raise ConfigError(f"fit options {wrong} apply to {why}")
    opts = FitOptions.resolve(options, keywords, None, "fit")
    if cost.linear:
        return fit_linear(cost, problem, x, y, options=opts)
    return fit_nonlinear(cost, problem, x, y, options=opts)


__all__ = ["fit", "fit_nonlinear"]
