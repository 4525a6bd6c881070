"""The cost base class: any differentiable ``f(x, y) -> (B,)`` as an ``nn.Module``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import nn

from ..problem.windows import WindowJacobian


@dataclass(frozen=True)
class Residual:
    """One block of a sum-of-squares cost ``Σ_r w_r ‖φ_r‖²``.

    Attributes:
        values: ``(B, R, m)`` feature values ``φ``.
        jacobian: their block-sparse Jacobian.
        weights: ``(B, R)`` or ``(R,)`` non-negative weights ``w``.
    """

    values: torch.Tensor
    jacobian: WindowJacobian
    weights: torch.Tensor


class Cost(nn.Module):
    """Base class of trajectory costs.

    Subclasses implement :meth:`forward`. Costs that are weighted sums of
    squared features also implement :meth:`residuals`, which lets the planner
    use Gauss-Newton and the exact fit use the linear structure.

    Attributes:
        sums_squared_features: a capability the cost states: ``True`` where its value is
            exactly ``Σ_i Σ_r w_{i,r} ‖φ_i(x, y)_r‖²`` over its ``features`` with the weights
            ``feature_weights()`` (as :class:`~torchikkt.costs.SquaredFeatureCost` computes
            it), so that the planner may evaluate the features itself (skipping zero
            weights, stacking affine features) instead of calling :meth:`forward` and
            :meth:`residuals`. ``False`` for other costs.
    """

    sums_squared_features: ClassVar[bool] = False

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:  # pragma: no cover
        """Cost per trajectory.

        Args:
            x: ``(B, T+1, n)`` trajectories (``x_0`` included, held fixed).
            y: ``(B, p)`` scenes.

        Returns:
            ``(B,)``.
        """
        raise NotImplementedError

    def residuals(self, x: torch.Tensor, y: torch.Tensor) -> list[Residual] | None:
        """Sum-of-squares blocks with Jacobians, or ``None`` for a general cost."""
        return None

    def gradient(
        self, x: torch.Tensor, y: torch.Tensor, *, create_graph: bool = False
    ) -> torch.Tensor:
        """``∇_{x_{1:T}} f`` of shape ``(B, T, n)``.

        Uses :meth:`residuals` when available (``2 Jᵀ diag(w) φ``), else autograd.
        With ``create_graph=True`` the result is differentiable with respect to
        the cost's parameters (that is what the KKT loss needs).
        """
        blocks = self.residuals(x, y)
        if blocks is not None:
            grad = x.new_zeros(x.shape[0], x.shape[1] - 1, x.shape[2])
            for blk in blocks:
                w = blk.weights if blk.weights.ndim == 2 else blk.weights.expand(x.shape[0], -1)
                grad = grad + blk.jacobian.rmatvec(2.0 * w[..., None] * blk.values)
            return grad
        with torch.enable_grad():
            free = x[:, 1:].detach().requires_grad_(True)
            full = torch.cat([x[:, :1].detach(), free], dim=1)
            total = self.forward(full, y).sum()
            (grad,) = torch.autograd.grad(total, free, create_graph=create_graph)
        return grad
