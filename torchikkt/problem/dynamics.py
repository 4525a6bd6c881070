"""Discrete dynamics as an equality constraint, with learnable parameters.

The trajectory's state holds the control that led to it: ``z_t = (x_t, u_{t−1})`` with
``x_t ∈ R^{n_x}``, ``u_{t−1} ∈ R^{n_u}``, so ``n = n_x + n_u``; ``z_0 = (x_0, ·)`` is given
(its control part is never read). The dynamics are the order-1 equality

.. math::

    h_t(z_{t-1}, z_t) = x_t - F(x_{t-1}, u_{t-1}; \\theta) = 0, \\qquad t = 1, …, T,

with ``F`` a user step function, or explicit Euler ``F = x + Δt f(x, u; θ)`` of a continuous
model ``f``. ``θ`` is an ``nn.Parameter`` of the term (the term is an ``nn.Module``): the
KKT loss is differentiable with respect to it and :func:`torchikkt.kkt.fit_joint` learns it
with the cost weights.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Sequence
from typing import cast

import torch
from torch import nn

from .._clock import load_transforms
from ..errors import ConfigError, ShapeError
from .terms import Term, Times


class DiscreteDynamics(Term, nn.Module):
    """``x_t = F(x_{t−1}, u_{t−1}; θ)`` on the state ``z_t = (x_t, u_{t−1})`` (order 1).

    Args:
        f: continuous dynamics ``f(x (n_x,), u (n_u,)[, θ (p,)]) -> ẋ (n_x,)``, integrated
            by explicit Euler with ``dt``. Give ``f`` or ``step``.
        state_dim: ``n_x``.
        control_dim: ``n_u``.
        dt: the Euler time step (with ``f`` only).
        step: a discrete step ``step(x, u[, θ]) -> x_next (n_x,)`` instead of ``f``.
        params: ``θ``, the values of the model's parameters (``None``: ``f``/``step`` take no
            ``θ``). Stored as the ``nn.Parameter`` ``theta`` (float64 unless a tensor of
            another floating dtype is given).
        param_names: a name per entry of ``θ`` (default ``theta[i]``), for reports.
        learn: whether ``θ`` requires grad (a learnable constraint parameter).
        name: term name.
        times: steps where the dynamics hold (default all: ``t = 1 … T``).

    Raises:
        ConfigError: neither or both of ``f`` and ``step``, ``f`` without ``dt``, a function
            whose arguments do not match ``params``, names that do not match ``θ``.
    """

    def __init__(
        self,
        f: Callable[..., torch.Tensor] | None = None,
        *,
        state_dim: int,
        control_dim: int,
        dt: float | None = None,
        step: Callable[..., torch.Tensor] | None = None,
        params: Sequence[float] | torch.Tensor | None = None,
        param_names: Sequence[str] | None = None,
        learn: bool = True,
        name: str = "dynamics",
        times: Times = "all",
    ) -> None:
        nn.Module.__init__(self)
        Term.__init__(self, name, order=1, dim=int(state_dim), times=times)
        if (f is None) == (step is None):
            raise ConfigError(
                f"{name}: give exactly one of f (continuous dynamics, integrated by explicit "
                f"Euler with dt) or step (a discrete step function)"
            )
        if f is not None and (dt is None or not float(dt) > 0):
            raise ConfigError(f"{name}: explicit Euler of f needs a time step dt > 0, got {dt!r}")
        if state_dim < 1 or control_dim < 0:
            raise ConfigError(
                f"{name}: need state_dim ≥ 1 and control_dim ≥ 0, got {state_dim}, {control_dim}"
            )
        self.state_dim, self.control_dim = int(state_dim), int(control_dim)
        self.dt = None if dt is None else float(dt)
        self.fn: Callable[..., torch.Tensor] = cast(
            Callable[..., torch.Tensor], f if f is not None else step
        )  # exactly one of f / step, checked above
        self.euler = f is not None
        if params is None:
            self.theta: nn.Parameter | None = None
            self.param_names: list[str] = []
        else:
            values = (
                params
                if isinstance(params, torch.Tensor)
                else torch.tensor(params, dtype=torch.float64)
            )
            if not values.is_floating_point():
                values = values.to(torch.float64)
            values = values.detach().clone().reshape(-1)
            self.theta = nn.Parameter(values, requires_grad=learn)
            self.param_names = (
                [f"theta[{i}]" for i in range(values.numel())]
                if param_names is None
                else [str(v) for v in param_names]
            )
            if len(self.param_names) != values.numel():
                raise ConfigError(
                    f"{name}: {len(self.param_names)} param_names for {values.numel()} params"
                )
        want = 2 if self.theta is None else 3
        try:
            got = len(inspect.signature(self.fn).parameters)
        except (TypeError, ValueError):
            got = want
        if got != want:
            kind = "f" if self.euler else "step"
            args = "(x, u)" if want == 2 else "(x, u, theta)"
            raise ConfigError(
                f"{name}: {kind} must take {args}{' since params are given' if want == 3 else ''}"
                f", it takes {got} arguments"
            )

    def output_dim(self, n: int) -> int:
        if n != self.state_dim + self.control_dim:
            raise ShapeError(
                f"{self.name}: the trajectory's state must be z_t = (x_t, u_(t-1)) of size "
                f"state_dim + control_dim = {self.state_dim} + {self.control_dim}, got n={n}"
            )
        return self.state_dim

    def next_state(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``F(x, u; θ)`` for one state ``x (n_x,)`` and control ``u (n_u,)``."""
        args = (x, u) if self.theta is None else (x, u, self.theta.to(x))
        out = self.fn(*args).reshape(-1)
        if self.euler and self.dt is not None:  # euler: dt > 0 was checked in __init__
            return x + self.dt * out
        return out

    def window(self, xw, y, t):
        nx = self.state_dim
        return xw[1, :nx] - self.next_state(xw[0, :nx], xw[1, nx:])

    def rollout(self, x0: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Simulate from ``x0 (B, n_x)`` with controls ``u (B, T, n_u)``.

        Returns:
            ``(B, T+1, n)`` trajectories ``z_t = (x_t, u_{t−1})`` (``z_0``'s control is 0),
            feasible for this term.
        """
        if x0.ndim != 2 or x0.shape[1] != self.state_dim:
            raise ShapeError(
                f"{self.name}: x0 must be (B, {self.state_dim}), got {tuple(x0.shape)}"
            )
        if u.ndim != 3 or u.shape[0] != x0.shape[0] or u.shape[2] != self.control_dim:
            raise ShapeError(
                f"{self.name}: u must be (B, T, {self.control_dim}) with B={x0.shape[0]}, "
                f"got {tuple(u.shape)}"
            )
        load_transforms()
        step = torch.func.vmap(self.next_state)
        xs, x = [x0], x0
        for t in range(u.shape[1]):
            x = step(x, u[:, t])
            xs.append(x)
        states = torch.stack(xs, dim=1)
        controls = torch.cat([u.new_zeros(u.shape[0], 1, self.control_dim), u], dim=1)
        return torch.cat([states, controls], dim=2)

    def parameter_dict(self) -> dict[str, float]:
        """``θ`` by name."""
        if self.theta is None:
            return {}
        return dict(zip(self.param_names, self.theta.detach().tolist()))

    def __repr__(self) -> str:
        return (
            f"DiscreteDynamics(name={self.name!r}, state_dim={self.state_dim}, "
            f"control_dim={self.control_dim}, {'dt=' + repr(self.dt) if self.euler else 'step'}"
            f", params={self.parameter_dict()})"
        )
