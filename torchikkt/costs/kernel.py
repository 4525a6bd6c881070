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
``∇ₓf⁽ᵉ⁾ = G_e α`` with column ``(t, d)`` of ``G_e`` equal to ``∂k_{t,d}/∂x`` at demo ``e``.
Projecting out the active constraints of each demo (as in Eq. 15) gives the loss
``αᵀΩα`` with ``Ω = Σ_e G_eᵀ (I - P_e) G_e`` (Eq. 29-31), minimized under ``Σα = 1``
(Eq. 32) by :func:`fit_kernel`:

* without sign constraints the equality-constrained QP has the closed form
  ``α = Ω_r⁻¹ 1 / (1ᵀ Ω_r⁻¹ 1)`` with ``Ω_r = Ω + r I`` (one linear solve; the ridge
  ``r = reg · tr(Ω) / N`` makes ``Ω_r`` definite: ``Ω`` is singular whenever a demo sits on
  its own center, where ``∂k = 0``);
* with ``alpha_nonneg=True`` the QP with ``α ≥ 0`` is solved by PIQP, checked against an
  active-set (NNLS) solve of the same problem; the better answer is kept.

The kernel width is chosen by leave-one-demo-out cross-validation
(:func:`cross_validate_width`): for every candidate width and every demo ``e`` the cost is
built on the other demos (centers and loss), fit exactly, and scored on demo ``e`` by

* ``criterion="kkt"``: the held-out *relative* KKT residual
  ``‖(I - P_e) ∇f(x̂_e)‖² / ‖∇f(x̂_e)‖²`` (scale free; the raw residual would favor flat,
  wide kernels whose gradients vanish), or
* ``criterion="trajectory"``: the RMS distance between the plan of the held-out scene
  (from its ``x_0``, with :meth:`KernelCost.initial_guess` as the start) and the demo.

The score of a width is the median over the held-out demos (robust to the occasional plan
that leaves the demos' region: far from all centers an RBF cost is flat, hence stationary).
The ``"kkt"`` criterion tends to prefer ever wider kernels (a wide RBF expansion with free
signs fits first-order conditions easily); ``"trajectory"`` measures what the cost is for
and is the default of :class:`~torchikkt.train.KernelCostModule`.

:class:`KernelCost` is an ordinary :class:`~torchikkt.costs.Cost`: ``forward`` and an
analytic ``gradient``; the planner handles it through autograd (exact Hessians).
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg
import torch
from torch import nn

from ..errors import ConfigError, QPSolveError, ShapeError
from ..problem.problem import Problem
from ..problem.windows import WindowJacobian, window_index
from .base import Cost

__all__ = [
    "KernelCost",
    "KernelFit",
    "WidthSearch",
    "cross_validate_width",
    "fit_kernel",
    "kernel_omega",
    "tangent_curvature",
]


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
        if order < 0:
            raise ConfigError(f"order must be ≥ 0, got {order}")
        d_count, t1, n = centers.shape
        self.horizon, self.state_dim, self.order = t1 - 1, n, int(order)
        dtype = centers.dtype if centers.is_floating_point() else torch.float64
        centers = centers.to(dtype)
        if scenes is None:
            scenes = centers.new_zeros(d_count, 0)
        scenes = torch.as_tensor(scenes).detach().to(centers)
        if scenes.ndim != 2 or scenes.shape[0] != d_count:
            raise ShapeError(f"scenes must have shape ({d_count}, p), got {tuple(scenes.shape)}")
        self.use_scene = scene_width is not None
        if self.use_scene and scenes.shape[1] == 0:
            raise ConfigError("scene_width is given but the centers have no scenes (p = 0)")
        index = window_index(torch.arange(1, self.horizon + 1), self.order)  # (T, K)
        self.register_buffer("index", index, persistent=False)
        self.register_buffer("centers", centers[:, index].transpose(0, 1).contiguous())
        self.register_buffer("center_scenes", scenes.clone())
        self.register_buffer("center_trajectories", centers.clone())
        self.register_buffer("width", _widths(width, n, "width").to(centers))
        sw = _widths(scene_width, scenes.shape[1], "scene_width") if self.use_scene else None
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

    def kernel(self, x: torch.Tensor, y: torch.Tensor | None = None):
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
        fade = torch.linspace(1.0, 0.0, self.horizon + 1, dtype=x0.dtype)[None, :, None]
        out = mean + fade * (x0 - mean[:, 0])[:, None, :]
        out[:, 0] = x0
        return out


# ------------------------------------------------------------------------------------------
# the exact fit of α
# ------------------------------------------------------------------------------------------


@dataclass
class KernelFit:
    """Result of :func:`fit_kernel`.

    Attributes:
        alpha: ``(T, D)`` the fitted ``α`` (``Σα = 1``).
        loss: ``αᵀΩα`` (equal to the KKT loss ``Σ_e ‖∇ₓL⁽ᵉ⁾‖²``, ridge excluded).
        residuals: ``(E,)`` per-demo ``‖(I - P_e) G_e α‖²``.
        omega: ``(N, N)`` the matrix ``Ω`` (``N = T D``).
        status: ``"optimal"``.
        method: ``"closed_form"``, or for ``α ≥ 0`` the solver whose answer was kept,
            ``"piqp"`` or ``"nnls"``.
        seconds: wall time.
        sign: ``-1`` when the solution was flipped to ``Σα = -1`` (see ``orient``), else 1.
        curvature: :func:`tangent_curvature` of the returned cost (NaN unless oriented).
    """

    alpha: torch.Tensor
    loss: float
    residuals: torch.Tensor
    omega: torch.Tensor
    status: str
    method: str
    seconds: float
    sign: float = 1.0
    curvature: float = float("nan")

    def to_dict(self) -> dict:
        return {
            "loss": self.loss,
            "residuals": self.residuals.tolist(),
            "status": self.status,
            "method": self.method,
            "seconds": self.seconds,
            "sign": self.sign,
            "curvature": self.curvature,
            "alpha_sum": float(self.alpha.sum()),
            "alpha_min": float(self.alpha.min()),
            "alpha_max": float(self.alpha.max()),
        }


def _projected_gradients(
    cost: KernelCost, problem: Problem, x: torch.Tensor, y: torch.Tensor, tol: float
) -> torch.Tensor:
    """``(I - P_e) G_e`` for every demo, ``(E, T n, N)``."""
    from ..kkt.multipliers import Projector, active_sets

    g = cost.gradient_matrix(x, y)
    if not problem.has_constraints:
        return g
    out = []
    for e, act in enumerate(active_sets(problem, x, y, tol)):
        proj = Projector(act.jacobian, context=f"demo {e}: ")
        ge = g[e]
        if proj.rank:
            b = proj.basis.to(ge)
            ge = ge - b @ (b.T @ ge)
        out.append(ge)
    return torch.stack(out)


def kernel_omega(
    cost: KernelCost,
    problem: Problem,
    x: torch.Tensor,
    y: torch.Tensor | None = None,
    *,
    tol: float = 1e-6,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``Ω = Σ_e G̃_eᵀ G̃_e`` and the projected gradient matrices ``G̃_e``.

    Args:
        cost: the kernel cost (its centers and widths).
        problem: the constraints.
        x: ``(E, T+1, n)`` demos on which the KKT conditions are imposed.
        y: ``(E, p)`` their scenes.
        tol: activity tolerance of inequalities.

    Returns:
        ``Ω (N, N)`` and ``G̃ (E, T n, N)`` with ``N = T D``.
    """
    y = x.new_zeros(x.shape[0], 0) if y is None else y
    problem.check_inputs(x, y)
    gt = _projected_gradients(cost, problem, x.detach(), y.detach(), tol)
    omega = torch.einsum("eai,eaj->ij", gt, gt)
    return 0.5 * (omega + omega.T), gt


def _solve_nonneg(omega: np.ndarray, gt: np.ndarray, reg: float, eps: float):
    """``min αᵀΩα`` s.t. ``Σα = 1, α ≥ 0``. Returns ``(α, method)``.

    PIQP (interior point) solves the QP; its answer is checked against an active-set solve
    of the same problem, Lawson-Hanson NNLS on ``‖[G̃; √r I; M 1ᵀ] α - [0; 0; M]‖²`` (the
    large ``M`` holds ``Σα = 1``; renormalized after), and the one with the lower objective
    is kept: the optimum of these nearly singular problems is often far below PIQP's
    stopping tolerance, which NNLS resolves exactly. NNLS alone serves when PIQP fails.
    """
    from qpsolvers import Problem as QPProblem
    from qpsolvers import solve_problem
    from scipy.optimize import nnls

    n = omega.shape[0]
    found = []
    qp = QPProblem(
        2.0 * omega, np.zeros(n), None, None, np.ones((1, n)), np.ones(1), np.zeros(n), None
    )
    sol = solve_problem(qp, solver="piqp", eps_abs=eps, eps_rel=eps, max_iter=1000, backend="dense")
    if sol.found and sol.x is not None and np.all(np.isfinite(sol.x)) and sol.x.sum() > 0:
        found.append((np.maximum(np.array(sol.x, dtype=np.float64), 0.0), "piqp"))
    big = 1e4
    a = np.vstack([gt, np.sqrt(max(reg, 0.0)) * np.eye(n), big * np.ones((1, n))])
    b = np.concatenate([np.zeros(a.shape[0] - 1), [big]])
    x, _ = nnls(a, b, maxiter=50 * n)
    if np.all(np.isfinite(x)) and x.sum() > 0:
        found.append((x, "nnls"))
    if not found:
        raise QPSolveError(f"neither PIQP nor NNLS solved the kernel QP with α ≥ 0 ({n} variables)")
    found = [(x / x.sum(), m) for x, m in found]
    return min(found, key=lambda c: (float(c[0] @ omega @ c[0]), c[1] != "piqp"))


def fit_kernel(
    cost: KernelCost,
    problem: Problem,
    x: torch.Tensor | None = None,
    y: torch.Tensor | None = None,
    *,
    tol: float = 1e-6,
    alpha_nonneg: bool = False,
    reg: float = 1e-10,
    eps: float = 1e-12,
    orient: str = "curvature",
) -> KernelFit:
    """Fit ``α`` exactly: ``min αᵀ(Ω + rI)α`` s.t. ``Σα = 1`` (and ``α ≥ 0``); in place.

    The KKT conditions are first order: they hold at maxima as well as at minima, and
    ``αᵀΩα`` does not change under ``α → -α``. ``Σα = 1`` fixes the scale but leaves the
    orientation to chance: with ``orient="curvature"`` (default) the solution is flipped to
    ``-α`` (``Σα = -1``) when the demos look like maxima of the cost, i.e. when
    :func:`tangent_curvature` is negative (a sum of bumps, ``α ≥ 0``, becomes a sum of
    wells). ``orient="none"`` keeps the paper's ``Σα = 1``.

    Args:
        cost: a :class:`KernelCost` (updated in place).
        problem: the constraints (its features are not used).
        x: ``(E, T+1, n)`` demos (default: the cost's centers).
        y: ``(E, p)`` scenes (default: the centers' scenes).
        tol: activity tolerance of inequalities.
        alpha_nonneg: add ``α ≥ 0`` (PIQP, checked against an active-set NNLS solve, see
            :func:`_solve_nonneg`); else the closed form.
        reg: relative ridge ``r = reg · tr(Ω) / N`` (``0``: none; then a singular ``Ω``
            gives the minimum-norm solution of the KKT system by least squares).
        eps: PIQP tolerance.
        orient: ``"curvature"`` or ``"none"`` (see above).

    Returns:
        :class:`KernelFit`.

    Raises:
        QPSolveError: when PIQP fails.
        DegenerateFeaturesError: when ``Ω = 0`` (no kernel gradient at any demo: the width
            is far below the spacing of the demos).
    """
    from ..errors import DegenerateFeaturesError

    start = time.perf_counter()
    if x is None:
        x, y = cost.center_trajectories, cost.center_scenes
    y = x.new_zeros(x.shape[0], 0) if y is None else y
    x, y = x.to(cost.alpha), y.to(cost.alpha)
    omega, gt = kernel_omega(cost, problem, x, y, tol=tol)
    n_var = omega.shape[0]
    scale = float(torch.trace(omega)) / n_var
    if not scale > 0:
        raise DegenerateFeaturesError(
            "the kernel gradients vanish at every demo (Ω = 0): the width is far below the "
            "distance between demos; choose a wider kernel"
        )
    # scaled to unit mean diagonal: the solution is invariant, PIQP's tolerances are not
    omega_r = omega / scale + reg * torch.eye(n_var, dtype=omega.dtype)
    ones = torch.ones(n_var, dtype=omega.dtype)
    if alpha_nonneg:
        gt_s = (gt.reshape(-1, n_var) / math.sqrt(scale)).numpy()
        sol, method = _solve_nonneg(omega_r.numpy().copy(), gt_s, reg, eps)
        alpha = torch.as_tensor(sol, dtype=omega.dtype).clamp(min=0.0)
        alpha = alpha / alpha.sum()
    else:
        # dense LAPACK through scipy: torch's CPU solve is orders of magnitude slower here
        method = "closed_form"
        om = omega_r.numpy()
        if reg > 0:
            sol = scipy.linalg.solve(om, ones.numpy(), assume_a="sym")
            alpha = torch.as_tensor(sol / sol.sum(), dtype=omega.dtype)
        else:  # KKT system [[2Ω, 1], [1ᵀ, 0]], minimum-norm least squares
            kkt = np.zeros((n_var + 1, n_var + 1))
            kkt[:n_var, :n_var] = 2.0 * om
            kkt[:n_var, n_var] = 1.0
            kkt[n_var, :n_var] = 1.0
            rhs = np.zeros(n_var + 1)
            rhs[-1] = 1.0
            sol = scipy.linalg.lstsq(kkt, rhs, lapack_driver="gelsd")[0]
            alpha = torch.as_tensor(sol[:n_var], dtype=omega.dtype)
    with torch.no_grad():
        cost.alpha.copy_(alpha.reshape(cost.alpha.shape))
    curv = float("nan")
    sign = 1.0
    if orient == "curvature":
        curv = tangent_curvature(cost, problem, x, y, tol=tol)
        if curv < 0:
            sign = -1.0
            with torch.no_grad():
                cost.alpha.neg_()
            alpha = -alpha
            curv = -curv
    elif orient != "none":
        raise ConfigError(f"orient must be 'curvature' or 'none', got {orient!r}")
    res = torch.einsum("eai,i->ea", gt, alpha).pow(2).sum(1)
    return KernelFit(
        alpha=cost.alpha.detach().clone(),
        loss=float(alpha @ omega @ alpha),
        residuals=res,
        omega=omega,
        status="optimal",
        method=method,
        seconds=time.perf_counter() - start,
        sign=sign,
        curvature=curv,
    )


def tangent_curvature(
    cost: Cost,
    problem: Problem,
    x: torch.Tensor,
    y: torch.Tensor | None = None,
    *,
    tol: float = 1e-6,
) -> float:
    """``Σ_e tr((I - P_e) ∇²ₓf(x̂_e) (I - P_e))``: the mean curvature of the cost along the
    directions the active constraints leave free, summed over demos (positive: the demos
    look like minima on average, negative: like maxima).

    Args:
        cost: any cost ``(B, T+1, n), (B, p) -> (B,)``.
        problem: the constraints.
        x: ``(E, T+1, n)`` demos.
        y: ``(E, p)`` scenes.
        tol: activity tolerance of inequalities.
    """
    from ..kkt.multipliers import Projector, active_sets

    y = x.new_zeros(x.shape[0], 0) if y is None else y
    x, y = x.detach(), y.detach()
    sets = active_sets(problem, x, y, tol) if problem.has_constraints else None
    total = 0.0
    for e in range(x.shape[0]):
        xe, ye = x[e : e + 1], y[e : e + 1]

        def f(z, xe=xe, ye=ye):
            return cost(torch.cat([xe[:, :1], z.reshape(1, -1, xe.shape[2])], 1), ye).sum()

        if hasattr(cost, "hessian"):
            with torch.no_grad():
                hess = cost.hessian(xe, ye)[0]
        else:
            hess = torch.autograd.functional.hessian(f, xe[0, 1:].reshape(-1)).detach()
        tr = float(torch.trace(hess))
        if sets is not None and sets[e].size:
            proj = Projector(sets[e].jacobian)
            if proj.rank:
                b = proj.basis.to(hess)
                tr -= float(torch.trace(b.T @ hess @ b))
        total += tr
    return total


# ------------------------------------------------------------------------------------------
# cross-validation of the width
# ------------------------------------------------------------------------------------------


@dataclass
class WidthSearch:
    """Result of :func:`cross_validate_width`.

    Attributes:
        widths: the candidates (scalars, in state units).
        scores: ``(W,)`` median over the held-out demos of the score, per width (lower is
            better; the median, because a single held-out plan can run off into the flat
            region far from all centers, where every RBF cost is stationary).
        folds: ``(W, D)`` the score of each held-out demo.
        best: the chosen width (lowest score; the wider on ties).
        criterion: ``"kkt"`` or ``"trajectory"``.
    """

    widths: list[float]
    scores: torch.Tensor
    folds: torch.Tensor
    best: float
    criterion: str
    extras: dict = field(default_factory=dict)

    def table(self) -> str:
        unit = "rel. KKT residual" if self.criterion == "kkt" else "trajectory RMSE"
        lines = [f"{'width':>10}  {'median held-out ' + unit:>32}"]
        for w, s in zip(self.widths, self.scores.tolist()):
            mark = "  <- chosen" if w == self.best else ""
            lines.append(f"{w:>10.4g}  {s:>32.4e}{mark}")
        return "\n".join(lines)

    def to_dict(self) -> dict:
        return {
            "criterion": self.criterion,
            "widths": self.widths,
            "scores": self.scores.tolist(),
            "best": self.best,
        }


def _relative_residual(cost: KernelCost, problem: Problem, x, y, tol: float) -> torch.Tensor:
    gt = _projected_gradients(cost, problem, x, y, tol)
    alpha = cost.alpha.detach().reshape(-1)
    full = cost.gradient(x, y).detach().reshape(x.shape[0], -1)
    proj = torch.einsum("eai,i->ea", gt, alpha)
    return proj.pow(2).sum(1) / full.pow(2).sum(1).clamp(min=1e-300)


def cross_validate_width(
    problem: Problem,
    x: torch.Tensor,
    y: torch.Tensor | None,
    widths: Sequence[float],
    *,
    criterion: str = "kkt",
    order: int = 0,
    scene_width: float | Sequence[float] | None = None,
    tol: float = 1e-6,
    alpha_nonneg: bool = False,
    reg: float = 1e-10,
    orient: str = "curvature",
    plan_options: Mapping[str, Any] | None = None,
) -> WidthSearch:
    """Leave-one-demo-out choice of the kernel width (see the module docstring).

    Args:
        problem: the constraints.
        x: ``(D, T+1, n)`` demos (``D ≥ 2``).
        y: ``(D, p)`` scenes.
        widths: candidate widths (scalars, applied to every state coordinate).
        criterion: ``"kkt"`` (held-out relative KKT residual) or ``"trajectory"`` (RMS
            distance of the held-out plan to the demo).
        order, scene_width, tol, alpha_nonneg, reg, orient: as for :class:`KernelCost`
            and :func:`fit_kernel`.
        plan_options: planner options for ``"trajectory"``.

    Returns:
        :class:`WidthSearch`.
    """
    if criterion not in ("kkt", "trajectory"):
        raise ConfigError(f"criterion must be 'kkt' or 'trajectory', got {criterion!r}")
    widths = [float(w) for w in widths]
    if not widths:
        raise ConfigError("cross_validate_width needs at least one candidate width")
    d_count = x.shape[0]
    if d_count < 2:
        raise ConfigError("leave-one-out cross-validation needs at least 2 demos")
    y = x.new_zeros(d_count, 0) if y is None else y
    folds = torch.full((len(widths), d_count), math.inf, dtype=torch.float64)
    for i, w in enumerate(widths):
        for e in range(d_count):
            keep = [d for d in range(d_count) if d != e]
            cost = KernelCost(x[keep], y[keep], w, order=order, scene_width=scene_width)
            try:
                fit_kernel(
                    cost, problem, tol=tol, alpha_nonneg=alpha_nonneg, reg=reg, orient=orient
                )
            except Exception:  # a degenerate width (Ω = 0) or a failed QP: score inf
                continue
            xe, ye = x[e : e + 1], y[e : e + 1]
            if criterion == "kkt":
                folds[i, e] = float(_relative_residual(cost, problem, xe, ye, tol)[0])
            else:
                folds[i, e] = _plan_error(cost, problem, xe, ye, plan_options)
    # the median over folds: one held-out plan that ran off into the flat region far from
    # all centers (a stationary point of any RBF cost) must not decide the width
    scores = folds.median(1).values
    best_i = min(range(len(widths)), key=lambda i: (float(scores[i]), -widths[i]))
    return WidthSearch(widths, scores, folds, widths[best_i], criterion)


def _plan_error(cost: KernelCost, problem: Problem, x, y, options) -> float:
    from ..plan import plan

    opts = {"warn": False, **dict(options or {})}
    init = cost.initial_guess(x[:, 0], y)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = plan(cost, problem, init, y, opts)
    err = (res.x - x).pow(2).sum(-1).mean().sqrt()
    return float(err) if torch.isfinite(err) else math.inf
