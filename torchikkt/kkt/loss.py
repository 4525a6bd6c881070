"""The inverse KKT loss as a drop-in ``nn.Module`` loss."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn

from ..errors import ShapeError
from ..problem.problem import Problem
from .multipliers import ActiveSet, Projector, active_sets, nonneg_multipliers


@dataclass(frozen=True)
class KKTOutput:
    """What :class:`KKTLoss` returns.

    Attributes:
        loss: scalar ``Σ_d ‖∇ₓL⁽ᵈ⁾‖²`` (or its mean with ``reduction="mean"``).
        residuals: ``(D,)`` per-demo ``‖∇ₓL⁽ᵈ⁾‖²``.
        stationarity: ``(D, T, n)`` the Lagrangian gradients ``∇ₓL⁽ᵈ⁾``.
        multipliers: per demo, ``λ (C_d,)`` of the active rows.
        labels: per demo, ``(term, step, component)`` of each active row.
    """

    loss: torch.Tensor
    residuals: torch.Tensor
    stationarity: torch.Tensor
    multipliers: list[torch.Tensor]
    labels: list[list[tuple[str, int, int]]]


class KKTLoss(nn.Module):
    """Inverse KKT loss ``ℓ(θ) = Σ_d ‖∇ₓf(x̂⁽ᵈ⁾, ŷ⁽ᵈ⁾; θ) + J̃cᵀ λ⁽ᵈ⁾(θ)‖²``.

    The multipliers of the active constraints are eliminated by least squares
    (see :mod:`torchikkt.kkt.multipliers`); the loss is differentiable with
    respect to the cost's parameters.

    .. math::

        \\ell^{(d)}(\\theta) = \\| (I - \\tilde J_c^\\top (\\tilde J_c \\tilde J_c^\\top)^{+}
        \\tilde J_c)\\, \\nabla_x f \\|^2

    Args:
        problem: constraints (and horizon / state size) of the skill.
        x: optional ``(D, T+1, n)`` demos whose active sets are precomputed.
        y: optional ``(D, p)`` scenes for ``x``.
        tol: activity tolerance ``|g| ≤ tol`` of inequalities.
        nonneg: enforce ``λ ≥ 0`` on active inequalities.
        reduction: ``"sum"`` (the paper's loss) or ``"mean"`` over demos.
        rtol: relative singular-value cutoff for rank detection.

    Call ``loss(cost)`` with precomputed demos, or ``loss(cost, x, y)`` for a
    new batch. ``cost`` is any module or callable ``cost(x, y) -> (B,)``.
    """

    def __init__(
        self,
        problem: Problem,
        x: torch.Tensor | None = None,
        y: torch.Tensor | None = None,
        *,
        tol: float = 1e-6,
        nonneg: bool = False,
        reduction: str = "sum",
        rtol: float = 1e-10,
    ) -> None:
        super().__init__()
        if reduction not in ("sum", "mean"):
            raise ValueError(f"reduction must be 'sum' or 'mean', got {reduction!r}")
        self.problem = problem
        self.tol, self.nonneg, self.reduction, self.rtol = tol, nonneg, reduction, rtol
        self._x: torch.Tensor | None = None
        self._y: torch.Tensor | None = None
        self._cache: tuple[list[ActiveSet], list[Projector]] | None = None
        if x is not None:
            y = x.new_zeros(x.shape[0], 0) if y is None else y
            problem.check_inputs(x, y)
            self._x, self._y = x, y
            self._cache = self._prepare(x, y)

    def _prepare(self, x, y):
        sets = (
            active_sets(self.problem, x, y, self.tol)
            if self.problem.has_constraints
            else [
                ActiveSet(
                    x.new_zeros(0, (x.shape[1] - 1) * x.shape[2]),
                    [],
                    torch.zeros(0, dtype=torch.bool),
                )
                for _ in range(x.shape[0])
            ]
        )
        projs = [Projector(a.jacobian, self.rtol, f"demo {d}: ") for d, a in enumerate(sets)]
        return sets, projs

    def forward(
        self,
        cost: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        x: torch.Tensor | None = None,
        y: torch.Tensor | None = None,
    ) -> KKTOutput:
        if x is None:
            if self._x is None:
                raise ShapeError("KKTLoss has no demos: pass x (and y) here or to the constructor")
            # __init__ sets _x, _y and _cache together.
            assert self._y is not None and self._cache is not None
            x, y, (sets, projs) = self._x, self._y, self._cache
        else:
            y = x.new_zeros(x.shape[0], 0) if y is None else y
            self.problem.check_inputs(x, y)
            sets, projs = self._prepare(x, y)
        grad = _cost_gradient(cost, x, y)  # (D, T, n), differentiable in θ
        d_count, shape = grad.shape[0], grad.shape[1:]
        res, lams, stat = [], [], []
        for d in range(d_count):
            g = grad[d].reshape(-1)
            proj = projs[d]
            if self.nonneg and bool(sets[d].inequality.any()):
                lam0 = nonneg_multipliers(sets[d], g)
                keep = ~sets[d].inequality | (lam0 > 0)
                proj_d = Projector(sets[d].jacobian[keep], self.rtol, f"demo {d}: ")
                r = proj_d.residual(g)
                lam = g.new_zeros(sets[d].size)
                lam = lam.index_put((keep.nonzero().flatten(),), proj_d.multipliers(g))
            else:
                r = proj.residual(g)
                lam = proj.multipliers(g)
            res.append(r.pow(2).sum())
            stat.append(r.reshape(shape))
            lams.append(lam)
        residuals = torch.stack(res)
        loss = residuals.sum() if self.reduction == "sum" else residuals.mean()
        return KKTOutput(loss, residuals, torch.stack(stat), lams, [s.labels for s in sets])


def _cost_gradient(cost, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``∇ₓ f`` on ``x_{1:T}``, differentiable with respect to the cost's parameters."""
    if hasattr(cost, "gradient"):
        return cost.gradient(x, y, create_graph=True)
    with torch.enable_grad():
        free = x[:, 1:].detach().requires_grad_(True)
        full = torch.cat([x[:, :1].detach(), free], dim=1)
        out = cost(full, y)
        if out.ndim != 1 or out.shape[0] != x.shape[0]:
            raise ShapeError(
                f"a cost must return one value per trajectory, shape ({x.shape[0]},); "
                f"got {tuple(out.shape)}"
            )
        (g,) = torch.autograd.grad(out.sum(), free, create_graph=True)
    return g
