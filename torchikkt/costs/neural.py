"""A neural squared-feature cost: an MLP over ``(window, y, t)`` whose outputs are squared.

.. math::

    f(x, y) = \\sum_{t=1}^T \\|\\phi_\\theta(\\tilde x_t, y, t)\\|^2
              + \\sum_i w_i \\sum_{t \\in S_i} \\|\\psi_i(\\tilde x_t, y)\\|^2

``φ_θ`` is an MLP on the k-order window ``x̃_t`` (flattened), the scene ``y`` and the time
``2t/T - 1``; its ``m`` outputs are learned features. Because the cost is a sum of squares,
:meth:`NeuralCost.residuals` gives the planner Gauss-Newton blocks: the MLP is wrapped as a
window function and :func:`~torchikkt.problem.windows.evaluate_windows` computes its
per-window Jacobians with ``torch.func`` (``vmap`` of ``jacrev``), which stay differentiable
with respect to ``θ`` (the KKT loss needs ``∂/∂θ`` of ``2 Jᵀφ``).

**No trivial zero cost.** The KKT loss is zero for ``f ≡ 0``; an MLP alone would shrink to
it. The second sum holds *fixed, known* terms ``ψ_i`` with fixed weights ``w_i`` (by default
a unit acceleration term, the paper's "transition" feature): they are not learned, so they
fix the scale of the cost, and ``φ_θ = 0`` leaves the KKT residual of the fixed terms
alone, which is not zero for demos that do anything but move with constant velocity. The
MLP's last layer starts small (``init_scale``), so training starts from that residual.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import cast

import torch
from torch import nn

from ..errors import ConfigError, ShapeError
from ..problem.terms import Acceleration, Term, Times, resolve_times
from ..problem.windows import WindowJacobian, evaluate_windows, window_index
from .base import Cost, Residual

__all__ = ["NeuralCost"]

_ACTIVATIONS = {"tanh": nn.Tanh, "softplus": nn.Softplus, "silu": nn.SiLU, "gelu": nn.GELU}


class NeuralCost(Cost):
    """MLP features ``φ_θ(x̃_t, y, t)`` squared, plus fixed known terms.

    Args:
        horizon: ``T``.
        state_dim: ``n``.
        scene_dim: ``p`` (0 when there are no scenes).
        hidden: widths of the hidden layers.
        features: number ``m`` of learned features per step.
        order: window order ``k`` of the MLP input.
        times: steps where the learned features are active (default all).
        fixed: fixed known terms ``ψ_i`` (default: ``[Acceleration(from_rest=True)]``;
            pass ``[]`` for none, at the risk of the trivial zero cost).
        fixed_weights: their weights ``w_i`` (one value for all, or one per term).
        activation: ``"tanh"``, ``"softplus"``, ``"silu"`` or ``"gelu"`` (smooth: the KKT
            loss differentiates the MLP's Jacobian).
        structure: ``"mlp"``: ``φ_θ = MLP(x̃_t, y, t)``; ``"affine"``:
            ``φ_θ = A_θ(y, t) vec(x̃_t) + b_θ(y, t)`` with ``A_θ, b_θ`` the outputs of an MLP
            over ``(y, t)``, so that the cost is a convex quadratic in ``x`` for every scene
            (see the module docstring).
        scene_inputs: feed ``y`` to the MLP (off: ``φ_θ(x̃_t, t)``; fixed terms still see
            ``y``).
        init_scale: factor on the initial weights of the last layer.
        seed: seed of the initialization (``None``: torch's global generator).
        dtype: parameter dtype.

    Attributes:
        mlp: the ``nn.Sequential``.
        input_shift, input_scale: buffers standardizing the MLP input (see
            :meth:`standardize`).
    """

    steps: torch.Tensor
    fixed_weights: torch.Tensor
    input_shift: torch.Tensor
    input_scale: torch.Tensor

    def __init__(
        self,
        horizon: int,
        state_dim: int,
        scene_dim: int = 0,
        *,
        hidden: Sequence[int] = (64, 64),
        features: int = 4,
        order: int = 1,
        times: Times = "all",
        fixed: Sequence[Term] | None = None,
        fixed_weights: float | Sequence[float] = 1.0,
        activation: str = "tanh",
        structure: str = "mlp",
        scene_inputs: bool = True,
        init_scale: float = 0.1,
        seed: int | None = None,
        dtype: torch.dtype = torch.float64,
    ) -> None:
        super().__init__()
        if activation not in _ACTIVATIONS:
            raise ConfigError(
                f"unknown activation {activation!r}; choose one of {sorted(_ACTIVATIONS)}"
            )
        if features < 1 or order < 0 or horizon < 1:
            raise ConfigError("NeuralCost needs features ≥ 1, order ≥ 0 and horizon ≥ 1")
        self.horizon, self.state_dim, self.scene_dim = int(horizon), int(state_dim), int(scene_dim)
        self.order, self.num_features = int(order), int(features)
        self.register_buffer("steps", resolve_times(times, self.horizon), persistent=False)
        self.fixed = list([Acceleration(from_rest=True)] if fixed is None else fixed)
        fw = torch.as_tensor(fixed_weights, dtype=torch.float64).reshape(-1)
        if fw.numel() == 1:
            fw = fw.expand(len(self.fixed)).clone()
        if fw.numel() != len(self.fixed):
            raise ConfigError(
                f"fixed_weights: {fw.numel()} values for {len(self.fixed)} fixed terms"
            )
        if bool((fw < 0).any()):
            raise ConfigError(f"fixed_weights must be ≥ 0, got {fw.tolist()}")
        self.register_buffer("fixed_weights", fw.to(dtype))
        for term in self.fixed:
            term.output_dim(self.state_dim)
        if structure not in ("mlp", "affine"):
            raise ConfigError(f"structure must be 'mlp' or 'affine', got {structure!r}")
        self.structure = structure
        self.scene_inputs = bool(scene_inputs)
        win_dim = (self.order + 1) * self.state_dim
        self.window_size = win_dim
        in_dim = win_dim + self.scene_dim * self.scene_inputs + 1
        out_dim = self.num_features
        if structure == "affine":
            out_dim = self.num_features * (win_dim + 1)
        gen = torch.Generator().manual_seed(seed) if seed is not None else None
        layers: list[nn.Module] = []
        width = in_dim
        for h in hidden:
            layers += [nn.Linear(width, int(h), dtype=dtype), _ACTIVATIONS[activation]()]
            width = int(h)
        layers.append(nn.Linear(width, out_dim, dtype=dtype))
        self.mlp = nn.Sequential(*layers)
        with torch.no_grad():
            for mod in self.mlp:
                if isinstance(mod, nn.Linear):
                    bound = 1.0 / mod.in_features**0.5
                    mod.weight.copy_(_uniform(mod.weight.shape, bound, gen, dtype))
                    mod.bias.copy_(_uniform(mod.bias.shape, bound, gen, dtype))
            last = cast(nn.Linear, self.mlp[-1])  # the MLP ends with its output layer
            last.weight.mul_(init_scale)
            last.bias.mul_(init_scale)
        self.register_buffer("input_shift", torch.zeros(in_dim, dtype=dtype))
        self.register_buffer("input_scale", torch.ones(in_dim, dtype=dtype))

    # --- the MLP as a window function ---------------------------------------------------

    def _inputs(self, xw: torch.Tensor, y: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        tt = (2.0 * t / self.horizon - 1.0).reshape(1).to(xw)
        if not self.scene_inputs:
            return torch.cat([xw.reshape(-1), tt])
        return torch.cat([xw.reshape(-1), y.reshape(-1).to(xw), tt])

    def window(self, xw: torch.Tensor, y: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``φ_θ`` of one window: ``xw (k+1, n)``, ``y (p,)``, scalar ``t`` -> ``(m,)``."""
        z = (self._inputs(xw, y, t) - self.input_shift) / self.input_scale
        if self.structure == "mlp":
            return self.mlp(z)
        # affine in the (standardized) window: the MLP reads only (y, t)
        w = self.window_size
        zc = torch.cat([torch.zeros_like(z[:w]), z[w:]])
        out = self.mlp(zc).reshape(self.num_features, w + 1)
        return out[:, :w] @ z[:w] + out[:, w]

    @torch.no_grad()
    def standardize(self, x: torch.Tensor, y: torch.Tensor | None = None) -> None:
        """Set the input standardization to the mean / std of the demos' windows.

        Args:
            x: ``(D, T+1, n)`` demos.
            y: ``(D, p)`` scenes.
        """
        y = self._scenes(x, y)
        idx = window_index(self.steps, self.order)
        win = x[:, idx].reshape(x.shape[0], len(self.steps), -1)  # (D, R, (k+1) n)
        tt = (2.0 * self.steps.to(x) / self.horizon - 1.0)[None, :, None].expand(x.shape[0], -1, 1)
        yy = y[:, None, :].expand(-1, len(self.steps), -1)
        parts = [win, yy, tt] if self.scene_inputs else [win, tt]
        inp = torch.cat(parts, dim=2).reshape(-1, self.input_shift.numel())
        self.input_shift.copy_(inp.mean(0))
        std = inp.std(0) if inp.shape[0] > 1 else torch.ones_like(self.input_scale)
        self.input_scale.copy_(torch.where(std > 1e-8, std, torch.ones_like(std)))

    # --- the Cost interface ---------------------------------------------------------------

    def _scenes(self, x: torch.Tensor, y: torch.Tensor | None) -> torch.Tensor:
        if x.ndim != 3 or x.shape[1] != self.horizon + 1 or x.shape[2] != self.state_dim:
            raise ShapeError(
                f"expected x of shape (B, {self.horizon + 1}, {self.state_dim}), got "
                f"{tuple(x.shape)}"
            )
        if y is None:
            y = x.new_zeros(x.shape[0], 0)
        if y.ndim != 2 or y.shape[1] != self.scene_dim:
            raise ShapeError(
                f"expected scenes y of shape (B, {self.scene_dim}), got {tuple(y.shape)}"
            )
        return y

    def learned_features(
        self, x: torch.Tensor, y: torch.Tensor | None = None, *, jacobian: bool = True
    ) -> tuple[torch.Tensor, WindowJacobian | None]:
        """``φ_θ`` on every active window: values ``(B, R, m)`` and their Jacobian."""
        y = self._scenes(x, y)
        if x.shape[0] == 0:  # vmap cannot map over an empty batch
            r, k1 = len(self.steps), self.order + 1
            jac = WindowJacobian(
                x.new_zeros(0, r, self.num_features, k1, self.state_dim),
                window_index(self.steps, self.order),
                self.horizon,
            )
            return x.new_zeros(0, r, self.num_features), (jac if jacobian else None)
        return evaluate_windows(
            self.window, x, y, self.steps, self.order, self.num_features, jacobian=jacobian
        )

    def residuals(self, x: torch.Tensor, y: torch.Tensor | None = None) -> list[Residual]:
        """Gauss-Newton blocks: the learned features (weight 1) and the fixed terms."""
        values, jac = self.learned_features(x, y)
        jac = cast(WindowJacobian, jac)  # jacobian=True gives one
        y = self._scenes(x, y)
        out = [Residual(values, jac, values.new_ones(values.shape[1]))]
        for term, w in zip(self.fixed, self.fixed_weights):
            tv = term.evaluate(x, y)
            jac_t = tv.required_jacobian()
            out.append(Residual(tv.values, jac_t, w.to(x).expand(tv.values.shape[1])))
        return out

    def forward(self, x: torch.Tensor, y: torch.Tensor | None = None) -> torch.Tensor:
        """``(B,)`` cost."""
        values, _ = self.learned_features(x, y, jacobian=False)
        y = self._scenes(x, y)
        total = values.pow(2).sum((1, 2))
        for term, w in zip(self.fixed, self.fixed_weights):
            tv = term.evaluate(x, y, jacobian=False)
            total = total + w.to(x) * tv.values.pow(2).sum((1, 2))
        return total

    def step_costs(self, x: torch.Tensor, y: torch.Tensor | None = None) -> torch.Tensor:
        """Learned part per active step, ``‖φ_θ(x̃_t, y, t)‖²`` of shape ``(B, R)``."""
        values, _ = self.learned_features(x, y, jacobian=False)
        return values.pow(2).sum(-1)


def _uniform(shape, bound: float, gen: torch.Generator | None, dtype) -> torch.Tensor:
    return (torch.rand(shape, generator=gen, dtype=dtype) * 2.0 - 1.0) * bound
