"""LASA's idea (issue 24): a tracking cost that follows the reference's *velocity* too.

The LASA cost of :mod:`torchikkt.kkt.tracking` pulls the motion towards the blend ``r``
position by position, so the learned part can only smooth the blend. This cost adds the
reference's velocities, with one more learned weight ``γ``:

.. math::

    c(x) = \\sum_{t=1}^{T-1} β_t \\lVert x_t - r_t \\rVert^2
         + γ \\sum_{t=1}^{T} \\lVert (x_t - x_{t-1}) - (r_t - r_{t-1}) \\rVert^2
         + \\sum_{t=1}^{T} \\lVert x_t - 2 x_{t-1} + x_{t-2} \\rVert^2

(``x_{-1} := x_0``, ends fixed: ``x_0`` given, ``x_T = g``). With ``β → 0`` and ``γ`` large
the plan keeps the reference's shape but not its positions (an offset that the acceleration
term spreads), a motion a blend of positions cannot make.

* **Inverse KKT** (:func:`fit_velocity_tracking`): at a free step ``t`` a demo is a KKT
  point when ``β_t e_t + γ (VᵀV e)_t + (DᵀD x)_t = 0`` (``e = x - r``, ``V`` the first and
  ``D`` the second difference operator), linear in ``(β, γ)``: non-negative least squares
  over all demos, steps and coordinates (``scipy.optimize.nnls``).
* **Planning** (:func:`plan_velocity_tracking`): the cost is quadratic with fixed ends; the
  interior solves ``Q_uu u = b_u - Q_ub x_b`` with ``Q = diag β + γ VᵀV + DᵀD`` and
  ``b = diag β r + γ VᵀV r``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.optimize import nnls

from ..errors import ConfigError, ShapeError
from ..kkt.tracking import acceleration_operator

__all__ = ["VelocityTrackingFit", "fit_velocity_tracking", "plan_velocity_tracking"]

DT = torch.float64


def velocity_operator(horizon: int) -> torch.Tensor:
    """``V (T, T+1)``: row ``t - 1`` is ``x_t - x_{t-1}``."""
    V = torch.zeros(horizon, horizon + 1, dtype=DT)
    rows = torch.arange(horizon)
    V[rows, rows + 1] = 1.0
    V[rows, rows] = -1.0
    return V


@dataclass(frozen=True)
class VelocityTrackingFit:
    """The fitted cost: ``beta (T-1,)`` on steps ``1 .. T-1``, ``gamma`` and the relative KKT
    residual per demo ``(D,)`` (``‖residual‖ / ‖DᵀD x‖`` over the free steps)."""

    beta: torch.Tensor
    gamma: float
    residual: torch.Tensor


def fit_velocity_tracking(x: torch.Tensor, reference: torch.Tensor) -> VelocityTrackingFit:
    """Exact Inverse KKT of ``β`` (per step) and ``γ`` on demos ``x (D, T+1, n)`` and their
    references (the same shape; built without the demo itself, as for
    :func:`~torchikkt.kkt.fit_tracking`).

    Raises:
        ShapeError: shapes that differ or are not ``(D, T+1, n)`` with ``T >= 2``.
    """
    x, ref = torch.as_tensor(x, dtype=DT), torch.as_tensor(reference, dtype=DT)
    if x.ndim != 3 or x.shape[1] < 3 or ref.shape != x.shape:
        raise ShapeError(
            f"demos (D, T+1, n) with T >= 2 and references of the same shape expected, got "
            f"{tuple(x.shape)} and {tuple(ref.shape)}"
        )
    T = x.shape[1] - 1
    D, V = acceleration_operator(T), velocity_operator(T)
    grad = torch.einsum("ij,djn->din", D.T @ D, x)[:, 1:T]  # (D, T-1, n)
    err = x - ref
    vel = torch.einsum("ij,djn->din", V.T @ V, err)[:, 1:T]
    err = err[:, 1:T]
    # columns: β_1 .. β_{T-1} (each on its own step's rows), then γ
    rows = err.shape[0] * (T - 1) * err.shape[2]
    A = np.zeros((rows, T), dtype=np.float64)
    e = err.permute(1, 0, 2).reshape(T - 1, -1).numpy()  # step-major rows
    for t in range(T - 1):
        width = e.shape[1]
        A[t * width : (t + 1) * width, t] = e[t]
    A[:, T - 1] = vel.permute(1, 0, 2).reshape(-1).numpy()
    b = -grad.permute(1, 0, 2).reshape(-1).numpy()
    sol, _ = nnls(A, b, maxiter=50 * T)
    beta, gamma = torch.as_tensor(sol[: T - 1], dtype=DT), float(sol[T - 1])
    res = beta[None, :, None] * err + gamma * vel + grad
    scale = grad.flatten(1).norm(dim=1)
    residual = res.flatten(1).norm(dim=1) / torch.where(scale > 0, scale, 1.0)
    return VelocityTrackingFit(beta=beta, gamma=gamma, residual=residual)


def plan_velocity_tracking(
    beta: torch.Tensor, gamma: float, reference: torch.Tensor, start, goal
) -> torch.Tensor:
    """The minimizer of the cost (module docstring) from starts ``(B, n)`` to goals
    ``(B, n)`` with references ``(B, T+1, n)``: ``(B, T+1, n)`` float64.

    Raises:
        ConfigError: negative or non-finite weights. ShapeError: inconsistent shapes.
    """
    beta = torch.as_tensor(beta, dtype=DT)
    if not (bool(torch.isfinite(beta).all()) and bool((beta >= 0).all()) and gamma >= 0):
        raise ConfigError("beta and gamma must be finite and non-negative")
    T = beta.shape[0] + 1
    ref = torch.as_tensor(reference, dtype=DT)
    start, goal = (
        torch.atleast_2d(torch.as_tensor(start, dtype=DT)),
        torch.atleast_2d(torch.as_tensor(goal, dtype=DT)),
    )
    if ref.ndim != 3 or ref.shape[1] != T + 1 or ref.shape[0] != start.shape[0]:
        raise ShapeError(f"references (B, T+1, n) with T = {T} expected, got {tuple(ref.shape)}")
    D, V = acceleration_operator(T), velocity_operator(T)
    weights = torch.cat([beta.new_zeros(1), beta, beta.new_zeros(1)])
    Q = torch.diag(weights) + gamma * (V.T @ V) + D.T @ D
    b = weights[None, :, None] * ref + gamma * torch.einsum("ij,bjn->bin", V.T @ V, ref)
    u, ends = slice(1, T), [0, T]
    fixed = torch.stack([start, goal], dim=1)  # (B, 2, n)
    rhs = b[:, u] - torch.einsum("ij,bjn->bin", Q[u][:, ends], fixed)
    inner = torch.linalg.solve(Q[u, u], rhs)
    return torch.cat([start[:, None], inner, goal[:, None]], dim=1)
