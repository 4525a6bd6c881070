"""A probabilistic movement primitive (ProMP, Paraschos, Daniel, Peters & Neumann, NIPS 2013)
conditioned on a new start and goal.

Each state coordinate ``j`` of a motion ``x (T+1, n)`` is a weighted sum of ``K`` normalized
Gaussian basis functions of the phase ``s_t = t / T``:

.. math::

    x_{t,j} = \\phi(s_t)^\\top w_j, \\qquad
    \\phi_k(s) = \\frac{b_k(s)}{\\sum_l b_l(s)}, \\quad
    b_k(s) = \\exp\\!\\big(-(s - c_k)^2 / (2 h^2)\\big),

with centers ``c_k`` evenly spaced over ``[0, 1]`` and ``h`` their spacing. The weights of
all coordinates ``w = (w_1, …, w_n) ∈ R^{K n}`` have one Gaussian distribution
``N(μ_w, Σ_w)`` over the demos, so that a coordinate's goal informs the others. :meth:`ProMP.fit`
takes each demo's ridge least-squares weights
``w^i = (Φ^\\top Φ + λ I)^{-1} Φ^\\top x^i``, their mean ``μ_w`` and their covariance plus a
prior ``σ_w^2 I`` (with few demos the sample covariance has rank ``D - 1``).

Conditioning on observed states ``o = (x_0, x_T)`` (or the start alone), with ``Ψ`` the rows
of the basis at those steps and observation noise ``Σ_o = σ_o^2 I``, is the Gaussian
conditional

.. math::

    L = Σ_w Ψ^\\top (Σ_o + Ψ Σ_w Ψ^\\top)^{-1}, \\qquad
    μ_w' = μ_w + L (o - Ψ μ_w), \\qquad Σ_w' = Σ_w - L Ψ Σ_w,

and :meth:`ProMP.rollout` returns the conditioned mean motion ``Φ μ_w'``. It passes through
the start and goal up to ``σ_o`` (a small default: hard conditioning), and conditioned on the
demos' own mean start and goal ``Ψ μ_w`` it is the mean of the demos' basis fits ``Φ μ_w``
(the innovation is zero). Inputs are tensors or array-likes; outputs are ``torch.float64``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from ..errors import ConfigError, ShapeError
from .demo_blend import as_demos, as_points, ik_goal
from .task_goal import TaskGoal

__all__ = ["ProMP"]

DT = torch.float64


def _positive(value, name: str, strict: bool = True) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or (value <= 0 if strict else value < 0):
        bound = "positive" if strict else "non-negative"
        raise ConfigError(f"ProMP: {name} must be a {bound} number, got {value!r}")
    return float(value)


@dataclass
class ProMP:
    """A ProMP over the joint state with one Gaussian over all coordinates' basis weights.

    Args:
        n_basis: Number ``K`` of basis functions per coordinate (``≥ 2``).
        ridge: ``λ`` of the per-demo least-squares fits.
        prior: ``σ_w^2`` added to the diagonal of the weights' covariance (``> 0``).
        noise: ``σ_o^2`` of the conditioning observations (``> 0``; small: the rollout
            passes through the start and goal).
        ik: a :class:`~torchikkt.baselines.TaskGoal`, so that :meth:`rollout` takes a
            task-space ``target``.

    Attributes:
        mean: ``(K n,)`` ``μ_w`` after :meth:`fit` (coordinate-major: ``w_1`` first).
        cov: ``(K n, K n)`` ``Σ_w`` after :meth:`fit`.
        horizon: ``T`` of the demos.

    Raises:
        ConfigError: a bad setting.
    """

    n_basis: int = 15
    ridge: float = 1e-8
    prior: float = 1e-4
    noise: float = 1e-10
    mean: torch.Tensor | None = field(default=None, repr=False)
    cov: torch.Tensor | None = field(default=None, repr=False)
    horizon: int = 0
    ik: TaskGoal | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        k = self.n_basis
        if isinstance(k, bool) or not isinstance(k, int) or k < 2:
            raise ConfigError(f"ProMP: n_basis must be an int >= 2, got {k!r}")
        self.ridge = _positive(self.ridge, "ridge", strict=False)
        self.prior = _positive(self.prior, "prior")
        self.noise = _positive(self.noise, "noise")

    def basis(self, horizon: int) -> torch.Tensor:
        """``Φ (T+1, K)``: the normalized basis at ``s_t = t / T`` (rows sum to 1)."""
        s = torch.linspace(0.0, 1.0, horizon + 1, dtype=DT)[:, None]
        c = torch.linspace(0.0, 1.0, self.n_basis, dtype=DT)[None, :]
        h = 1.0 / (self.n_basis - 1)
        b = torch.exp(-0.5 * ((s - c) / h) ** 2)
        return b / b.sum(dim=1, keepdim=True)

    def fit(self, demos) -> ProMP:
        """Fit ``μ_w`` and ``Σ_w`` to demos ``(D, T+1, n)`` (or one ``(T+1, n)``).

        Returns:
            ``self``.

        Raises:
            ShapeError: a wrong shape. NonFiniteError: NaN or inf.
        """
        x = as_demos(demos).detach().to(DT)
        D, T1, n = x.shape
        self.horizon, self._n = T1 - 1, n
        phi = self.basis(T1 - 1)
        gram = phi.T @ phi + self.ridge * torch.eye(self.n_basis, dtype=DT)
        w = torch.linalg.solve(gram, phi.T @ x)  # (D, K, n)
        w = w.transpose(1, 2).reshape(D, -1)  # coordinate-major (D, K n)
        self.mean = w.mean(dim=0)
        centred = w - self.mean
        sample = centred.T @ centred / max(D - 1, 1)
        self.cov = sample + self.prior * torch.eye(w.shape[1], dtype=DT)
        return self

    def _rows(self, steps: list[int]) -> torch.Tensor:
        """``Ψ (len(steps) n, K n)``: the states at ``steps``, coordinate-major within a step."""
        phi = self.basis(self.horizon)[steps]  # (S, K)
        eye = torch.eye(self._n, dtype=DT)
        return torch.einsum("sk,jl->sjlk", phi, eye).reshape(len(steps) * self._n, -1)

    def condition(self, start, goal=None) -> tuple[torch.Tensor, torch.Tensor]:
        """The weights' distribution given starts (and goals).

        Args:
            start: ``(n,)`` or ``(B, n)``.
            goal: ``(n,)`` or ``(B, n)``; ``None``: conditioned on the start only.

        Returns:
            ``μ_w' (B, K n)`` and ``Σ_w' (K n, K n)`` (the same for every start: the
            conditional covariance does not depend on the observed values).

        Raises:
            ConfigError: not fitted. ShapeError: a start or goal without ``n`` columns, or
                goals whose rows do not match the starts'.
        """
        if self.mean is None or self.cov is None:
            raise ConfigError("ProMP: call fit(demos) before condition() or rollout()")
        like = self.mean
        start = as_points(start, self._n, "start", like)
        obs, steps = [start], [0]
        if goal is not None:
            goal = as_points(goal, self._n, "goal", like)
            if goal.shape[0] == 1 and start.shape[0] > 1:
                goal = goal.expand(start.shape[0], self._n)
            if goal.shape[0] != start.shape[0]:
                raise ShapeError(
                    f"ProMP: goal must have one row or as many rows as start "
                    f"({start.shape[0]}), got {goal.shape[0]}"
                )
            obs.append(goal)
            steps.append(self.horizon)
        psi = self._rows(steps)
        o = torch.cat(obs, dim=1)  # (B, S n), the same step-major order as psi
        s_psi = self.cov @ psi.T  # (K n, S n)
        inner = psi @ s_psi + self.noise * torch.eye(psi.shape[0], dtype=DT)
        gain = torch.linalg.solve(inner, s_psi.T).T  # Σ Ψᵀ (Σ_o + Ψ Σ Ψᵀ)⁻¹
        mean = self.mean + (o - psi @ self.mean) @ gain.T
        cov = self.cov - gain @ psi @ self.cov
        return mean, 0.5 * (cov + cov.T)

    def trajectory(self, weights: torch.Tensor) -> torch.Tensor:
        """Motions ``(B, T+1, n)`` of weights ``(B, K n)``."""
        w = weights.reshape(weights.shape[0], self._n, self.n_basis)
        return torch.einsum("tk,bjk->btj", self.basis(self.horizon), w)

    def rollout(self, start, goal=None, *, target=None) -> torch.Tensor:
        """The conditioned mean motion ``Φ μ_w'`` (module docstring), ``(B, T+1, n)``.

        Args:
            start: ``(n,)`` or ``(B, n)``.
            goal: ``(n,)`` or ``(B, n)``; ``None``: conditioned on the start only.
            target: ``(3,)`` or ``(B, 3)`` task-space targets in place of ``goal`` (needs
                ``ik``): the goal is :attr:`ik`'s joint state for the target, seeded with
                the final state of the motion conditioned on the start alone.

        Raises:
            ConfigError: not fitted; a target without ``ik`` or with a goal.
            ShapeError: as :meth:`condition`.
        """
        if target is not None:
            free = self.trajectory(self.condition(start)[0])[:, -1]
            goal = ik_goal("ProMP", self.ik, goal, target, free)
        mean, _ = self.condition(start, goal)
        return self.trajectory(mean)
