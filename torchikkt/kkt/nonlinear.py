"""Fitting nonlinear weight maps (Gaussian time profiles) by minimizing the KKT loss."""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from ..costs.squared import SquaredFeatureCost
from ..costs.weights import Gaussian
from ..errors import ConfigError
from ..fit_options import FitOptions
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


def fit_nonlinear(
    cost: SquaredFeatureCost,
    problem: Problem,
    x: torch.Tensor,
    y: torch.Tensor | None = None,
    *,
    options: FitOptions | Mapping[str, Any] | None = None,
    tol: float | None = None,
    nonneg: bool | None = None,
    restarts: int | None = None,
    max_iter: int | None = None,
    seed: int | None = None,
    relevance: float | None = None,
    check_feasibility: bool | None = None,
    feasibility_tol: float | None = None,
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
        options: :class:`~torchikkt.kkt.FitOptions` (or a mapping of its keys); the
            keywords below, where given (not None), override its fields of the same name
            (their defaults are its defaults).
        tol: activity tolerance of inequalities.
        nonneg: ``λ ≥ 0`` on active inequalities.
        restarts: random initializations (the first one is the cost's own).
        max_iter: L-BFGS iterations per restart.
        seed: seed of the restarts.
        relevance: threshold of relevant features.
        check_feasibility: check that the demos satisfy the constraints first (False: the
            explicit opt-out); see :func:`~torchikkt.kkt.fit_linear`.
        feasibility_tol: largest accepted constraint violation of the demos.

    Raises:
        NonFiniteError: NaN / inf in the demos.
        ConstraintViolationError: a demo violates a constraint (see ``check_feasibility``).
        QPSolveError: every restart failed.
    """
    start = time.perf_counter()
    opts = FitOptions.coerce(options).with_keywords(
        tol=tol,
        nonneg=nonneg,
        restarts=restarts,
        max_iter=max_iter,
        seed=seed,
        relevance=relevance,
        check_feasibility=check_feasibility,
        feasibility_tol=feasibility_tol,
    )
    tol, nonneg, max_iter = opts.tol, opts.nonneg, opts.max_iter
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
    gen = torch.Generator().manual_seed(opts.seed)
    best_state, best = None, math.inf
    for k in range(opts.restarts):
        if k > 0:
            _randomize(cost, gen)
        params = list(cost.parameters())
        opt = torch.optim.LBFGS(
            params,
            lr=1.0,
            max_iter=max_iter,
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
        from ..errors import QPSolveError

        raise QPSolveError("every restart of the nonlinear fit failed (non-finite loss)")
    cost.load_state_dict(best_state)
    # Rescale so that Σ w = 1: Gaussian amplitudes and linear ρ scale together.
    with torch.no_grad():
        total = float(cost.slot_weights().sum())
        for m in cost.weight_maps():
            if isinstance(m, Gaussian):
                m.log_amplitude.sub_(math.log(total))
            else:
                m.rho.div_(total)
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
    tol: float | None = None,
    nonneg: bool | None = None,
    relevance: float | None = None,
    check_feasibility: bool | None = None,
    feasibility_tol: float | None = None,
    method: str | None = None,
    sparsity: str | None = None,
    gamma: float | None = None,
    p: float | None = None,
    dca_iterations: int | None = None,
    eps: float | None = None,
    check_minima: bool | None = None,
    restarts: int | None = None,
    max_iter: int | None = None,
    seed: int | None = None,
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
            uses its shared fields and those of its kind (the others are ignored); the
            keywords below, where given (not None), override the same fields (their
            defaults are its defaults).
        tol: activity tolerance ``|g| ≤ tol`` of inequalities.
        nonneg: bound the multipliers of active inequalities below by 0.
        relevance: threshold (relative to the largest weight) of relevant features.
        check_feasibility: first check that every demo satisfies the constraints within
            ``feasibility_tol`` (raises :class:`~torchikkt.errors.ConstraintViolationError`
            with the worst violation); False is the explicit opt-out for noisy demos.
        feasibility_tol: largest accepted ``|h|`` and ``max(g, 0)`` on the demos, relative
            to each demo's magnitude ``max(1, max|x|, max|y|)`` (:meth:`Problem.check_feasible`).
        method: linear maps only: ``"joint"`` (default) or ``"projected"``.
        sparsity: linear maps only: ``None``, ``"l2"`` or ``"lp"``.
        gamma: linear maps only: strength of the ``l2`` sparsity term (default 0).
        p: linear maps only: exponent of the ``lp`` variant (default 3).
        dca_iterations: linear maps only: iterations of the sparsity variants (default 50).
        eps: linear maps only: PIQP tolerance (default 1e-10).
        check_minima: linear maps only: check that the demos are isolated minima (default
            True).
        restarts: nonlinear maps only: random initializations (default 8).
        max_iter: nonlinear maps only: L-BFGS iterations per restart (default 200).
        seed: nonlinear maps only: seed of the restarts (default 0).

    Returns:
        :class:`~torchikkt.kkt.FitResult`.

    Raises:
        ConfigError: an option of the other kind of fit (it names the fit it belongs to).
        QPSolveError, DegenerateFeaturesError: as :func:`~torchikkt.kkt.fit_linear`.
        NonFiniteError, ConstraintViolationError: NaN / inf or infeasible demos.
    """
    linear: dict[str, Any] = {
        "method": method,
        "sparsity": sparsity,
        "gamma": gamma,
        "p": p,
        "dca_iterations": dca_iterations,
        "eps": eps,
        "check_minima": check_minima,
    }
    nonlinear: dict[str, Any] = {"restarts": restarts, "max_iter": max_iter, "seed": seed}
    chosen, other = (linear, nonlinear) if cost.linear else (nonlinear, linear)
    wrong = sorted(k for k, v in other.items() if v is not None)
    if wrong:
        why = (
            "the nonlinear (L-BFGS) fit only; this cost's weight maps are all linear (exact QP)"
            if cost.linear
            else "the linear (exact QP) fit only; this cost has a nonlinear weight map (L-BFGS)"
        )
        raise ConfigError(f"fit options {wrong} apply to {why}")
    opts = FitOptions.coerce(options).with_keywords(
        tol=tol,
        nonneg=nonneg,
        relevance=relevance,
        check_feasibility=check_feasibility,
        feasibility_tol=feasibility_tol,
        **chosen,
    )
    if cost.linear:
        return fit_linear(cost, problem, x, y, options=opts)
    return fit_nonlinear(cost, problem, x, y, options=opts)


__all__ = ["fit", "fit_nonlinear"]
