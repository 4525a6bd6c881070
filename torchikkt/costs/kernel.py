"""Nonparametric inverse KKT (paper Sec. 4): an RBF-kernel cost centered on the demos.

The cost of a trajectory is a sum over steps of kernel expansions around the demonstrated
windows (Eq. 20-24),

.. math::

    f(x, y) = \\sum_{t=1}^T c_t(\\tilde x_t, y), \\qquad
    c_t(z, y) = \\sum_{d=1}^D \\alpha_{t,d}\\, k\\big((\\hat z^{(d)}_t, \\hat y^{(d)}), (z, y)\\big)

with the RBF kernel of Eq. 25 and a diagonal ``Σ`` given by per-coordinate widths,

.. math::

    k = \\exp\\Big(-\\sum_{j,q} \\frac{(z_{j,q} - \\hat z_{j,q})^2}{w_q^2}
                  - \\sum_{i} \\frac{(y_i - \\hat y_i)^2}{s_i^2}\\Big).

``z = x̃_t`` is the k-order window ``(x_{t-k}, …, x_t)`` (``order=0``: the paper's ``x_t``); the
scene term is used only when ``scene_width`` is given (the kernel is then "augmented with
``y``": demos of similar scenes count more). The gradient (Eq. 28) is linear in ``α``:
``∇ₓf⁽ᵉ⁾ = G_e α`` with column ``(t, d)`` of ``G_e`` equal to ``∂k_{t,d}/∂x`` at demo ``e``
(:meth:`KernelCost.gradient_matrix`).

Fitting is the inverse KKT side's business (this module depends on no fitting code): the exact
``α`` under ``Σα = 1`` (Eq. 29-32) is ``fit_kernel`` and the leave-one-demo-out choice of the
width ``cross_validate_width``, both in the ``kkt`` package.

:class:`KernelCost` is an ordinary :class:`~torchikkt.costs.Cost`: ``forward`` and an
analytic ``gradient``; the planner handles it through autograd (exact Hessians).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from .._checks import as_int, require_finite
from ..errors import ConfigError, ShapeError
from ..problem.windows import WindowJacobian, window_index
from .base import Cost

__all__ = ["KernelCost"]


def _widths(value: float | Sequence[float] | torch.Tensor, size: int, what: str) -> torch.Tensor:
    w = torch.as_tensor(value, dtype=torch.float64).reshape(-1)
    if w.numel() == 1:
        w = w.expand(size).clone()
    if w.numel() != size:
        raise ShapeError(f"{what} must be one value or {size} values, got {w.numel()}")
    if not bool(torch.isfinite(w).all()) or bool((w <= 0).any()):
        raise ConfigError(f"{what} must be positive and finite, got {w.tolist()}")
    return w


class KernelCost(Cost):
    """RBF-kernel cost centered on demonstrated windows (paper Eq. 20-25).

    Args:
        centers: ``(D, T+1, n)`` demonstrations whose windows are the kernel centers.
        scenes: ``(D, p)`` their scenes (needed when ``scene_width`` is given).
        width: state widths ``w`` (one value or one per state coordinate), ``Σ = diag(w²)``.
        order: window order ``k`` of the kernel input ``x̃_t`` (0: the paper's ``x_t``).
        scene_width: scene widths ``s`` (one or ``p`` values); ``None``: the kernel ignores
            ``y``.

    Attributes:
        alpha: ``(T, D)`` parameter ``α_{t,d}`` (initially ``1 / (T D)``, so ``Σα = 1``).
        centers: ``(T, D, k+1, n)`` buffer of center windows ``ẑ_{t,d}``.
        center_scenes: ``(D, p)`` buffer.
        width, scene_width: buffers (the cross-validated width is stored in checkpoints).
    """

    alpha: nn.Parameter
    #: ``(T, K)`` trajectory index of every step's window (a non-persistent buffer).
    index: torch.Tensor
    centers: torch.Tensor
    center_scenes: torch.Tensor
    #: ``(D, T+1, n)`` the demonstrations themselves.
    center_trajectories: torch.Tensor
    width: torch.Tensor
    scene_width: torch.Tensor

    def __init__(
        self,
        centers: torch.Tensor,
        scenes: torch.Tensor | None = None,
        width: float | Sequence[float] | torch.Tensor = 1.0,
        *,
        order: int = 0,
        scene_width: float | Sequence[float] | torch.Tensor | None = None,
    ) -> None:
        super().__init__()
        centers = torch.as_tensor(centers).detach()
        if centers.ndim != 3 or centers.shape[1] < 2:
            raise ShapeError(f"centers must have shape (D, T+1, n), got {tuple(centers.shape)}")
        order = as_int(order, "KernelCost order")
        if order < 0:
            raise ConfigError(f"order must be ≥ 0, got {order}")
        require_finite(
            centers,
            "KernelCost centers (D, T+1, n)",
            "kernel centres are demo windows and must be finite; repair or drop that demo",
            axes=("demo", "step", "coordinate"),
        )
        d_count, t1, n = centers.shape
        self.horizon, self.state_dim, self.order = t1 - 1, n, int(order)
        dtype = centers.dtype if centers.is_floating_point() else torch.float64
        centers = centers.to(dtype)
        if scenes is None:
            scenes = centers.new_zeros(d_count, 0)
        scenes = torch.as_tensor(scenes).detach().to(centers)
        if scenes.ndim != 2 or scenes.shape[0] != d_count:
            raise ShapeError(f"scenes must have shape ({d_count}, p), got {tuple(scenes.shape)}")
        require_finite(scenes, "KernelCost scenes (D, p)", axes=("demo", "entry"))
        self.use_scene = scene_width is not None
        if self.use_scene and scenes.shape[1] == 0:
            raise ConfigError("scene_width is given but the centers have no scenes (p = 0)")
        index = window_index(torch.arange(1, self.horizon + 1), self.order)  # (T, K)
        self.register_buffer("index", index, persistent=False)
        self.register_buffer("centers", centers[:, index].transpose(0, 1).contiguous())
        self.register_buffer("center_scenes", scenes.clone())
        self.register_buffer("center_trajectories", centers.clone())
        self.register_buffer("width", _widths(width, n, "width").to(centers))
        sw = None
        if scene_width is not None:  # i.e. self.use_scene
            sw = _widths(scene_width, scenes.shape[1], "scene_width")
        self.register_buffer(
            "scene_width", (sw if sw is not None else scenes.new_ones(0)).to(scenes)
        )
        init = torch.full((self.horizon, d_count), 1.0 / (self.horizon * d_count), dtype=dtype)
        self.alpha = nn.Parameter(init)

    # --- kernel evaluation --------------------------------------------------------------

    @property
    def num_centers(self) -> int:
        return self.centers.shape[1]

    def set_width(self, width: float | Sequence[float] | torch.Tensor) -> None:
        """Set the state widths (one value or ``n``)."""
        with torch.no_grad():
            self.width.copy_(_widths(width, self.state_dim, "width").to(self.width))

    def _check(self, x: torch.Tensor, y: torch.Tensor | None) -> torch.Tensor:
        want = (self.horizon + 1, self.state_dim)
        if x.ndim != 3 or tuple(x.shape[1:]) != want:
            raise ShapeError(f"expected x of shape (B, {want[0]}, {want[1]}), got {tuple(x.shape)}")
        if y is None:
            y = x.new_zeros(x.shape[0], 0)
        if self.use_scene and (y.ndim != 2 or y.shape[1] != self.center_scenes.shape[1]):
            raise ShapeError(
                f"expected scenes y of shape (B, {self.center_scenes.shape[1]}), got "
                f"{tuple(y.shape)}"
            )
        return y

    def _scene_factor(self, y: torch.Tensor) -> torch.Tensor:
        """``exp(-Σ ((y - ŷ_d)/s)²)`` of shape ``(B, D)`` (ones without the scene term)."""
        if not self.use_scene:
            return y.new_ones(y.shape[0], self.num_centers)
        dy = (y[:, None, :] - self.center_scenes[None].to(y)) / self.scene_width.to(y)
        return torch.exp(-dy.pow(2).sum(-1))

    def _padded(self, x: torch.Tensor) -> torch.Tensor:
        """``x`` with ``k`` copies of ``x_0`` in front, ``(B, T+1+k, n)``.

        Slot ``j`` of the window of step ``t`` is ``padded[:, t + j]`` (the clamped
        ``x_{t-k+j}``); slices batch well under autograd's ``vmap``, gathers do not.
        """
        if self.order == 0:
            return x
        return torch.cat([x[:, :1].expand(-1, self.order, -1), x], dim=1)

    def log_kernel(self, x: torch.Tensor, y: torch.Tensor | None = None) -> torch.Tensor:
        """``log k`` of every step and center, ``(B, T, D)``."""
        y = self._check(x, y)
        pad = self._padded(x)
        w = self.width.to(x)
        centers = self.centers.to(x)
        horizon = self.horizon
        sq = x.new_zeros(())
        for j in range(self.order + 1):
            d = pad[:, j + 1 : j + 1 + horizon, None, :] - centers[None, :, :, j, :]
            sq = sq + (d / w).pow(2).sum(-1)
        if self.use_scene:
            dy = (y[:, None, :] - self.center_scenes[None].to(y)) / self.scene_width.to(y)
            sq = sq + dy.pow(2).sum(-1)[:, None, :]
        return -sq

    def kernel(
        self, x: torch.Tensor, y: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Kernel values and window differences.

        Args:
            x: ``(B, T+1, n)``.
            y: ``(B, p)``.

        Returns:
            ``k (B, T, D)`` and the scaled differences ``(z - ẑ) / w²`` of shape
            ``(B, T, D, k+1, n)``.
        """
        k = torch.exp(self.log_kernel(x, y))
        windows = x[:, self.index]  # (B, T, K, n)
        w = self.width.to(x)
        diff = windows[:, :, None] - self.centers[None].to(x)  # (B, T, D, K, n)
        return k, diff / w.pow(2)

    def forward(self, x: torch.Tensor, y: torch.Tensor | None = None) -> torch.Tensor:
        """``f(x, y) = Σ_t Σ_d α_{t,d} k_{t,d}``, shape ``(B,)``."""
        k = torch.exp(self.log_kernel(x, y))
        return (k * self.alpha.to(x)[None]).sum((1, 2))

    def window_jacobian(self, x: torch.Tensor, y: torch.Tensor | None = None) -> WindowJacobian:
        """``∂k_{t,d} / ∂x̃_t`` as a :class:`WindowJacobian` with ``R = T`` rows of ``m = D``."""
        k, scaled = self.kernel(x, y)
        values = -2.0 * k[..., None, None] * scaled  # (B, T, D, K, n)
        return WindowJacobian(values, self.index, self.horizon)

    def gradient(
        self, x: torch.Tensor, y: torch.Tensor | None = None, *, create_graph: bool = False
    ) -> torch.Tensor:
        """Analytic ``∇_{x_{1:T}} f = Σ_{t,d} α_{t,d} ∂k_{t,d}`` (Eq. 28), ``(B, T, n)``.

        Differentiable in ``α`` (always; ``create_graph`` is accepted for the interface).
        """
        jac = self.window_jacobian(x, y)
        return jac.rmatvec(self.alpha.to(x)[None].expand(x.shape[0], -1, -1))

    def hessian(self, x: torch.Tensor, y: torch.Tensor | None = None) -> torch.Tensor:
        """Dense ``∇²_{x_{1:T}} f`` of shape ``(B, T n, T n)`` (analytic; small problems).

        Per step and center ``∂²k = k (4 u uᵀ - 2 diag(1/w²))`` with ``u = (z - ẑ) / w²``
        over the window ``z``; the window blocks are summed into the trajectory's Hessian.
        """
        k, u = self.kernel(x, y)
        b, t, d, kk, n = u.shape
        ak = k * self.alpha.to(x)[None]  # (B, T, D)
        uf = u.reshape(b, t, d, kk * n)
        blocks = 4.0 * torch.einsum("btd,btdi,btdj->btij", ak, uf, uf)
        inv = (1.0 / self.width.to(x).pow(2)).repeat(kk)
        blocks = blocks - 2.0 * ak.sum(2)[..., None, None] * torch.diag(inv)
        blocks = blocks.reshape(b, t, kk, n, kk, n)
        onehot = torch.nn.functional.one_hot(self.index, self.horizon + 1).to(x)[..., 1:]
        full = torch.einsum("tks,btkqlr,tlu->bsqur", onehot, blocks, onehot)
        return full.reshape(b, self.horizon * n, self.horizon * n)

    def gradient_matrix(self, x: torch.Tensor, y: torch.Tensor | None = None) -> torch.Tensor:
        """``G (B, T n, T D)`` with ``∇ₓf = G vec(α)`` (``α`` flattened step-major)."""
        with torch.no_grad():
            return self.window_jacobian(x, y).to_dense().transpose(1, 2)

    def initial_guess(self, x0: torch.Tensor, y: torch.Tensor | None = None) -> torch.Tensor:
        """A start for the planner: the centers' trajectories averaged, ``(B, T+1, n)``.

        With the scene term the average is weighted by the scene kernel (demos of similar
        scenes count more); ``x_0`` is replaced by the given start and the offset
        ``x0 - x̄_0`` fades out linearly over the horizon.
        """
        x0 = torch.as_tensor(x0).to(self.center_trajectories)
        if x0.ndim != 2 or x0.shape[1] != self.state_dim:
            raise ShapeError(f"x0 must have shape (B, {self.state_dim}), got {tuple(x0.shape)}")
        if y is None:
            y = x0.new_zeros(x0.shape[0], self.center_scenes.shape[1])
        wgt = self._scene_factor(torch.as_tensor(y).to(x0)) + 1e-300
        wgt = wgt / wgt.sum(1, keepdim=True)
        mean = torch.einsum("bd,dtn->btn", wgt, self.center_trajectories)
        fade = torch.linspace(1.0, 0.0, self.horizon + 1, dtype=x0.dtype, device=x0.device)
        fade = fade[None, :, None]
        out = mean + fade * (x0 - mean[:, 0])[:, None, :]
        out[:, 0] = x0
        return out
