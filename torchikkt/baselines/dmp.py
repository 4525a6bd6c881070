"""A discrete dynamic movement primitive (DMP), the classic baseline for learning from demos.

The formulation follows Ijspeert, Nakanishi, Hoffmann, Pastor & Schaal, "Dynamical Movement
Primitives: Learning Attractor Models for Motor Behaviors", Neural Computation 25 (2013),
per state dimension, with a movement duration ``τ``:

.. math::

    τ \\dot z = α_z (β_z (g - x) - z) + f(s), \\qquad τ \\dot x = z, \\qquad
    τ \\dot s = -α_s s, \\quad s(0) = 1

with the forcing term a normalized mixture of ``K`` Gaussian basis functions of the phase,

.. math::

    f(s) = \\frac{\\sum_i ψ_i(s) w_i}{\\sum_i ψ_i(s)}\\, s\\, ξ, \\qquad
    ψ_i(s) = \\exp\\!\\big(-(s - c_i)^2 / (2 σ_i^2)\\big),

where ``ξ = g - x_0`` (``scaling="goal"``, the spatial scaling of the 2013 paper) or
``ξ = 1`` (``scaling="none"``). The centers ``c_i = exp(-α_s i / (K - 1))`` are evenly spaced
in time; ``σ_i`` is the distance to the next center (the last one reuses its neighbour's).

:meth:`DMP.fit` takes one demonstration (or the average of several, in normalized time), its
velocity and acceleration by second-order finite differences, the target forcing term
``f_k = τ² ẍ_k - α_z (β_z (g - x_k) - τ ẋ_k)`` and solves one weighted least-squares problem
per basis function (locally weighted regression):
``w_i = Σ_k ξ s_k ψ_i(s_k) f_k / Σ_k (ξ s_k)² ψ_i(s_k)``.
:meth:`DMP.rollout` integrates the system from a new start (at rest) towards a goal
(by default the demo's), with semi-implicit Euler sub-steps, and samples it at the demo's
``T + 1`` times.

Everything is float64 numpy inside; the public methods take array-likes or tensors and
return ``torch.float64`` tensors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from ..errors import ConfigError, NonFiniteError, ShapeError

__all__ = ["DMP"]


def _as_array(value, name: str) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    arr = np.asarray(value, dtype=np.float64)
    if not np.isfinite(arr).all():
        raise NonFiniteError(f"DMP: {name} must be finite; it holds NaN or inf.")
    return arr


@dataclass
class DMP:
    """A discrete DMP over ``n`` independent state dimensions.

    Args:
        n_basis: Number ``K`` of Gaussian basis functions of the forcing term.
        alpha_z: Spring gain ``α_z`` of the transformation system.
        beta_z: Damper gain ``β_z``; ``None`` means ``α_z / 4`` (critically damped).
        alpha_s: Decay rate ``α_s`` of the canonical system; ``None`` means ``-ln 0.01``
            (the phase falls to 1 % at the end of the movement).
        scaling: ``"goal"`` (forcing term scaled by ``g - x_0`` per dimension, as in the 2013
            paper; a coordinate whose ``g - x_0`` is near zero in the fitted demo gets huge
            weights, and rollouts from other starts then diverge) or ``"none"`` (the shape is
            only translated to the new start and goal).
        regularization: Added to each LWR denominator (guards empty basis functions).

    Attributes:
        weights: ``(K, n)`` forcing-term weights after :meth:`fit`.
        start: ``(n,)`` start of the fitted demo.
        goal: ``(n,)`` goal (last state) of the fitted demo.
        tau: Duration ``τ`` of the fitted demo (seconds, or 1 in normalized time).
        horizon: ``T`` of the fitted demo (it has ``T + 1`` samples).

    Raises:
        ConfigError: for non-positive gains, ``n_basis < 2`` or an unknown ``scaling``.
    """

    n_basis: int = 50
    alpha_z: float = 25.0
    beta_z: float | None = None
    alpha_s: float | None = None
    scaling: str = "goal"
    regularization: float = 1e-10
    weights: np.ndarray | None = field(default=None, repr=False)
    start: np.ndarray | None = field(default=None, repr=False)
    goal: np.ndarray | None = field(default=None, repr=False)
    tau: float = 1.0
    horizon: int = 0

    def __post_init__(self) -> None:
        if int(self.n_basis) != self.n_basis or self.n_basis < 2:
            raise ConfigError(f"DMP: n_basis must be an int >= 2, got {self.n_basis!r}")
        if self.beta_z is None:
            self.beta_z = self.alpha_z / 4.0
        if self.alpha_s is None:
            self.alpha_s = -math.log(0.01)
        for name in ("alpha_z", "beta_z", "alpha_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"DMP: {name} must be a positive number, got {v!r}")
        self._az, self._bz, self._as = float(self.alpha_z), float(self.beta_z), float(self.alpha_s)
        if self.scaling not in ("goal", "none"):
            raise ConfigError(f"DMP: scaling must be 'goal' or 'none', got {self.scaling!r}")
        k = np.arange(self.n_basis)
        self._centers = np.exp(-self._as * k / (self.n_basis - 1))
        gaps = np.abs(np.diff(self._centers))
        self._widths = np.append(gaps, gaps[-1])

    # ---------------------------------------------------------------- pieces

    def phase(self, t: np.ndarray) -> np.ndarray:
        """Canonical system ``s(t) = exp(-α_s t / τ)``.

        Args:
            t: ``(L,)`` times.

        Returns:
            ``(L,)`` phase values in ``(0, 1]``.
        """
        return np.exp(-self._as * np.asarray(t, dtype=np.float64) / self.tau)

    def basis(self, s: np.ndarray) -> np.ndarray:
        """Gaussian basis functions ``ψ_i(s)``.

        Args:
            s: ``(L,)`` phase values.

        Returns:
            ``(L, K)``.
        """
        s = np.asarray(s, dtype=np.float64)
        return np.exp(-((s[:, None] - self._centers[None, :]) ** 2) / (2.0 * self._widths**2))

    def _xi(self, start: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return goal - start if self.scaling == "goal" else np.ones_like(goal)

    def forcing(self, s: np.ndarray, start: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Forcing term ``f(s)`` of the fitted weights for a start and goal.

        Args:
            s: ``(L,)`` phase values.
            start: ``(B, n)`` starts (``ξ = g - x_0`` with ``scaling="goal"``).
            goal: ``(B, n)`` goals.

        Returns:
            ``(B, L, n)``.
        """
        weights = self._check_fitted()
        psi = self.basis(s)
        mix = (psi @ weights) / (psi.sum(axis=1, keepdims=True) + 1e-300)  # (L, n)
        xi = self._xi(start, goal)  # (B, n)
        return mix[None] * np.asarray(s)[None, :, None] * xi[:, None, :]

    def _check_fitted(self) -> np.ndarray:
        if self.weights is None:
            raise ConfigError("DMP: call fit() before forcing() or rollout()")
        return self.weights

    # ---------------------------------------------------------------- fit / rollout

    def fit(self, demos, dt: float | None = None) -> DMP:
        """Fit the forcing term to one demo, or to the average of several.

        Args:
            demos: ``(T+1, n)`` one demo or ``(D, T+1, n)`` demos sampled at the same times;
                several are averaged sample by sample (their normalized-time mean) first.
            dt: Time step in seconds; ``None`` fits in normalized time (``τ = 1``).

        Returns:
            ``self``, with :attr:`weights`, :attr:`start`, :attr:`goal`, :attr:`tau` set.

        Raises:
            ShapeError: ``demos`` is not 2-D or 3-D, or has fewer than 3 samples.
            NonFiniteError: ``demos`` holds NaN or inf.
        """
        x = _as_array(demos, "demos")
        if x.ndim == 3:
            x = x.mean(axis=0)
        if x.ndim != 2 or x.shape[0] < 3 or x.shape[1] < 1:
            raise ShapeError(
                f"DMP.fit takes demos of shape (T+1, n) or (D, T+1, n) with T+1 >= 3, got "
                f"{tuple(np.shape(demos))}"
            )
        horizon = x.shape[0] - 1
        step = 1.0 / horizon if dt is None else float(dt)
        if not (math.isfinite(step) and step > 0):
            raise ConfigError(f"DMP.fit: dt must be a positive number or None, got {dt!r}")
        self.tau = step * horizon
        self.horizon = horizon
        self.start, self.goal = x[0].copy(), x[-1].copy()
        t = np.arange(horizon + 1) * step
        vel = np.gradient(x, step, axis=0, edge_order=2)
        acc = np.gradient(vel, step, axis=0, edge_order=2)
        tau = self.tau
        target = tau**2 * acc - self._az * (self._bz * (self.goal - x) - tau * vel)
        s = self.phase(t)
        psi = self.basis(s)  # (L, K)
        reg = s[:, None] * self._xi(self.start, self.goal)[None, :]  # (L, n)
        num = psi.T @ (reg * target)  # (K, n)
        den = psi.T @ (reg**2) + self.regularization  # (K, n)
        self.weights = num / den
        return self

    def rollout(
        self,
        start,
        goal=None,
        horizon: int | None = None,
        substeps: int = 20,
    ) -> torch.Tensor:
        """Integrate the DMP from new starts (at rest) and sample it ``T + 1`` times.

        Args:
            start: ``(n,)`` or ``(B, n)`` start states.
            goal: ``(n,)`` or ``(B, n)`` goals; ``None`` uses the fitted demo's goal.
            horizon: ``T`` of the output (``None``: the fitted demo's); the movement always
                lasts ``τ``, so a different ``T`` only changes the sampling.
            substeps: Semi-implicit Euler steps per output step.

        Returns:
            ``(B, T+1, n)`` float64 tensor; ``[:, 0]`` is ``start``.

        Raises:
            ConfigError: the DMP is not fitted or ``substeps < 1``.
            ShapeError: ``start`` / ``goal`` do not have ``n`` columns.
        """
        psi_w = self._check_fitted()
        n = psi_w.shape[1]
        x0 = np.atleast_2d(_as_array(start, "start"))
        goal_arr = np.asarray(self.goal) if goal is None else _as_array(goal, "goal")
        if x0.ndim != 2 or x0.shape[1] != n:
            raise ShapeError(f"DMP.rollout: start must have shape (n,) or (B, n) with n = {n}")
        try:
            g = np.broadcast_to(np.atleast_2d(goal_arr), x0.shape).copy()
        except ValueError:
            raise ShapeError(
                f"DMP.rollout: goal must have shape (n,) or (B, n) like start, n = {n}"
            ) from None
        if int(substeps) != substeps or substeps < 1:
            raise ConfigError(f"DMP.rollout: substeps must be an int >= 1, got {substeps!r}")
        horizon = self.horizon if horizon is None else int(horizon)
        if horizon < 1:
            raise ConfigError(f"DMP.rollout: horizon must be >= 1, got {horizon}")
        h = self.tau / (horizon * substeps)
        xi = self._xi(x0, g)
        out = np.empty((x0.shape[0], horizon + 1, n))
        # The forcing term depends on time only (through the exact phase): tabulate it.
        s = self.phase(np.arange(horizon * substeps) * h)
        psi = self.basis(s)
        mix = (psi @ psi_w) / (psi.sum(axis=1, keepdims=True) + 1e-300) * s[:, None]  # (L, n)
        pos, z = x0.copy(), np.zeros_like(x0)
        out[:, 0] = pos
        for k in range(horizon * substeps):
            zdot = (self._az * (self._bz * (g - pos) - z) + mix[k] * xi) / self.tau
            z = z + h * zdot
            pos = pos + h * z / self.tau
            if (k + 1) % substeps == 0:
                out[:, (k + 1) // substeps] = pos
        return torch.from_numpy(out)
