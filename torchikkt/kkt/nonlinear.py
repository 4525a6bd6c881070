"""Fitting nonlinear weight maps (Gaussian time profiles) by minimizing the KKT loss."""

from __future__ import annotations

import math
import time

import torch

from ..costs.squared import SquaredFeatureCost
from ..costs.weights import Gaussian
from ..problem.problem import Problem
from .loss import KKTLoss
from .qp import FitResult, _finish, fit_linear


def _normalized_loss(loss_fn: KKTLoss, cost: SquaredFeatureCost) -> torch.Tensor:
    """KKT loss of the weights scaled to ``Σ w = 1`` (the loss is quadratic in ``w``)."""
    out = loss_fn(cost)
    total = cost.slot_weights().sum()
    return out.loss / total.pow(2)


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
    tol: float = 1e-6,
    nonneg: bool = False,
    restarts: int = 8,
    max_iter: int = 200,
    seed: int = 0,
    relevance: float = 1e-6,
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
        tol: activity tolerance of inequalities.
        nonneg: ``λ ≥ 0`` on active inequalities.
        restarts: random initializations (the first one is the cost's own).
        max_iter: L-BFGS iterations per restart.
        seed: seed of the restarts.
        relevance: threshold of relevant features.
    """
    start = time.perf_counter()
    y = x.new_zeros(x.shape[0], 0) if y is None else y
    loss_fn = KKTLoss(problem, x.to(torch.float64), y.to(torch.float64), tol=tol, nonneg=nonneg)
    gen = torch.Generator().manual_seed(seed)
    best_state, best = None, math.inf
    for k in range(restarts):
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
            val = _normalized_loss(loss_fn, cost)
            val.backward()
            return val

        try:
            opt.step(closure)
        except RuntimeError:
            continue
        with torch.no_grad():
            val = float(_normalized_loss(loss_fn, cost))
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
    return _finish(
        cost,
        flat,
        out.residuals.detach(),
        [m.detach() for m in out.multipliers],
        out.labels,
        "optimal",
        relevance,
        start,
        "lbfgs",
        set_params=False,
    )


def fit(
    cost: SquaredFeatureCost,
    problem: Problem,
    x: torch.Tensor,
    y: torch.Tensor | None = None,
    **options,
) -> FitResult:
    """Fit the weights of a squared-feature cost to demos.

    Linear maps go to the exact QP (:func:`fit_linear`), costs with a nonlinear
    map to :func:`fit_nonlinear`. Options are passed on.
    """
    if cost.linear:
        return fit_linear(cost, problem, x, y, **options)
    return fit_nonlinear(cost, problem, x, y, **options)


__all__ = ["fit", "fit_nonlinear"]
