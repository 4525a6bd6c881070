"""Exact Inverse KKT and planning for a tracking cost: a reference attractor plus acceleration.

The cost, for a trajectory ``x (T+1, n)`` with ``x_0`` given and the goal equality
``x_T = g``, is

.. math::

    c(x) = \\sum_{t=1}^{T-1} β_t \\lVert x_t - r_t \\rVert^2
         + \\sum_{t=1}^{T} \\lVert x_t - 2 x_{t-1} + x_{t-2} \\rVert^2, \\qquad x_{-1} := x_0,

with a reference ``r (T+1, n)`` that the scene provides (e.g. a trajectory predicted from
the start and goal) and non-negative per-step weights ``β``. The acceleration weight is 1:
that fixes the scale of the cost (the minimizer only depends on ``β`` relative to it). It is
the cost of :class:`~torchikkt.problem.ReferenceTracking` (steps ``1 .. T-1``, ``"direct"``
weights) beside :class:`~torchikkt.problem.Acceleration` (``from_rest=True``, one shared
weight) with :class:`~torchikkt.problem.FinalState` as the goal equality, and the two code
paths agree (tested against :func:`torchikkt.kkt.fit` and :func:`torchikkt.plan.plan`).
This module computes both directions in closed form, which is what makes cross-validation
over many candidate references cheap:

* **Inverse KKT** (:func:`fit_tracking`). Steps ``1 .. T-1`` are free, so a demo is a KKT
  point when ``β_t e_t + (DᵀD x)_t = 0`` there, with ``e_t = x_t - r_t`` and ``D`` the
  acceleration operator (step ``T`` is absorbed by the multiplier of ``x_T = g``). The
  squared KKT residual over the demos separates per step: ``β_t = max(0, -Σ_d e·a / Σ_d e·e)``
  with ``a = (DᵀD x)_t`` (``"direct"``), or one ``β`` shared by all steps (``"shared"``).
* **Planning** (:func:`plan_tracking`). The cost is quadratic with fixed ends: the interior
  ``u = x_{1..T-1}`` solves ``(diag β + D_uᵀ D_u) u = β ⊙ r_u - D_uᵀ D_b (x_0, g)``, one
  symmetric positive definite system shared by every coordinate (dense; ``T`` up to a few
  hundred).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..errors import ConfigError, NonFiniteError, ShapeError

__all__ = ["TrackingFit", "acceleration_operator", "fit_tracking", "plan_tracking"]

DT = torch.float64


def acceleration_operator(horizon: int, dtype=DT, device=None) -> torch.Tensor:
    """``D (T, T+1)``: row ``t - 1`` is ``x_t - 2 x_{t-1} + x_{t-2}`` (row 0: ``x_1 - x_0``).

    Raises:
        ConfigError: ``horizon < 2``.
    """
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 2:
        raise ConfigError(f"the horizon T must be an int >= 2, got {horizon!r}")
    D = torch.zeros(horizon, horizon + 1, dtype=dtype, device=device)
    D[0, 0], D[0, 1] = -1.0, 1.0
    rows = torch.arange(1, horizon)
    D[rows, rows + 1] = 1.0
    D[rows, rows] = -2.0
    D[rows, rows - 1] = 1.0
    return D


@dataclass(frozen=True)
class TrackingFit:
    """The fitted tracking cost.

    Attributes:
        beta: ``(T-1,)`` weights of the reference attractor on steps ``1 .. T-1``
            (acceleration weight 1).
        residual: ``(D,)`` relative KKT residual per demo,
            ``‖β ⊙ e + DᵀD x‖ / ‖DᵀD x‖`` over steps ``1 .. T-1`` (0: an exact KKT point).
        weights: ``"direct"`` or ``"shared"``.
    """

    beta: torch.Tensor
    residual: torch.Tensor
    weights: str

    @property
    def horizon(self) -> int:
        """``T``."""
        return int(self.beta.shape[0]) + 1

    def plan(self, reference, start, goal) -> torch.Tensor:
        """:func:`plan_tracking` with these weights."""
        return plan_tracking(self.beta, reference, start, goal)


def _trajectories(value, name: str) -> torch.Tensor:
    x = torch.as_tensor(value, dtype=DT) if not isinstance(value, torch.Tensor) else value.to(DT)
    if x.ndim == 2:
        x = x[None]
    if x.ndim != 3 or x.shape[1] < 3:
        raise ShapeError(f"{name} must have shape (D, T+1, n) with T >= 2, got {tuple(x.shape)}")
    if not bool(torch.isfinite(x).all()):
        raise NonFiniteError(f"{name} holds NaN or inf")
    return x


def fit_tracking(x, reference, weights: str = "direct") -> TrackingFit:
    """Exact Inverse KKT fit of ``β`` (module docstring) on demos and their references.

    Args:
        x: ``(D, T+1, n)`` demos.
        reference: ``(D, T+1, n)`` the reference of each demo's scene. A reference built
            from the demos themselves should leave the demo out (a demo is trivially a KKT
            point of a cost that tracks it exactly, and the fit would learn nothing else).
        weights: ``"direct"`` (one ``β_t`` per step) or ``"shared"`` (one for all steps).

    Returns:
        The :class:`TrackingFit`.

    Raises:
        ShapeError: ``x`` and ``reference`` differ in shape or are not ``(D, T+1, n)``.
        ConfigError: unknown ``weights``.
    """
    if weights not in ("direct", "shared"):
        raise ConfigError(f"weights must be 'direct' or 'shared', got {weights!r}")
    x = _trajectories(x, "x")
    ref = _trajectories(reference, "reference").to(x)
    if ref.shape != x.shape:
        raise ShapeError(
            f"reference must have the demos' shape {tuple(x.shape)}, got {tuple(ref.shape)}"
        )
    T = x.shape[1] - 1
    D = acceleration_operator(T, x.dtype, x.device)
    grad = torch.einsum("ij,djn->din", D.T @ D, x)[:, 1:T]  # (D, T-1, n)
    err = (x - ref)[:, 1:T]
    num = -(err * grad).sum(dim=(0, 2))  # (T-1,)
    den = (err * err).sum(dim=(0, 2))
    if weights == "shared":
        total = den.sum()
        value = (num.sum() / total).clamp(min=0.0) if total > 0 else x.new_zeros(())
        beta = value.expand(T - 1).clone()
    else:
        beta = torch.where(den > 0, num / torch.where(den > 0, den, 1.0), 0.0).clamp(min=0.0)
    res = beta[None, :, None] * err + grad
    scale = grad.flatten(1).norm(dim=1)
    residual = res.flatten(1).norm(dim=1) / torch.where(scale > 0, scale, 1.0)
    return TrackingFit(beta=beta, residual=residual, weights=weights)


def plan_tracking(beta, reference, start, goal) -> torch.Tensor:
    """The minimizer of the tracking cost (module docstring) from starts to goals.

    Args:
        beta: ``(T-1,)`` non-negative weights (acceleration weight 1).
        reference: ``(B, T+1, n)`` references (or one ``(T+1, n)`` for every start).
        start: ``(B, n)`` starts ``x_0``.
        goal: ``(B, n)`` goals ``x_T``.

    Returns:
        ``(B, T+1, n)`` float64 plans; ``[:, 0]`` is ``start``, ``[:, -1]`` is ``goal``.

    Raises:
        ShapeError: inconsistent shapes. ConfigError: negative or non-finite ``beta``.
    """
    beta = torch.as_tensor(beta, dtype=DT)
    if beta.ndim != 1 or beta.shape[0] < 1:
        raise ShapeError(f"beta must have shape (T-1,) with T >= 2, got {tuple(beta.shape)}")
    if not bool(torch.isfinite(beta).all()) or bool((beta < 0).any()):
        raise ConfigError("beta must be finite and non-negative")
    T = beta.shape[0] + 1
    ref = _trajectories(reference, "reference")
    start = torch.as_tensor(start, dtype=DT)
    goal = torch.as_tensor(goal, dtype=DT)
    start, goal = torch.atleast_2d(start), torch.atleast_2d(goal)
    B, n = start.shape
    if ref.shape[0] == 1 and B > 1:
        ref = ref.expand(B, -1, -1)
    if ref.shape != (B, T + 1, n) or goal.shape != (B, n):
        raise ShapeError(
            f"expected reference (B, T+1, n) = {(B, T + 1, n)} and goal (B, n) = {(B, n)} "
            f"for beta of length T-1 = {T - 1} and start {tuple(start.shape)}, got "
            f"{tuple(ref.shape)} and {tuple(goal.shape)}"
        )
    beta = beta.to(ref)
    D = acceleration_operator(T, ref.dtype, ref.device)
    Du, Db = D[:, 1:T], D[:, [0, T]]
    H = torch.diag(beta) + Du.T @ Du  # (T-1, T-1), positive definite (Du has full column rank)
    ends = torch.stack([start, goal], dim=1)  # (B, 2, n)
    rhs = beta[None, :, None] * ref[:, 1:T] - torch.einsum("ij,jk,bkn->bin", Du.T, Db, ends)
    u = torch.linalg.solve(H, rhs.permute(1, 0, 2).reshape(T - 1, B * n))
    u = u.reshape(T - 1, B, n).permute(1, 0, 2)
    return torch.cat([start[:, None], u, goal[:, None]], dim=1)
