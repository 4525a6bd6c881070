"""Continuous inverse optimal control (CIOC, Levine & Koltun 2012) for squared-feature costs.

CIOC takes each demo to be a sample of ``p(x) ∝ exp(-f(x; w))`` and approximates the
likelihood by a Laplace expansion of ``f`` around the demo (the paper's Eq. 33, Sec. 5.1). With
``g`` and ``H`` the gradient and Hessian of ``f`` with respect to the free states ``x_{1:T}`` at
the demo, the negative log-likelihood is, up to a constant,

.. math::

    \\mathcal L(w) = \\sum_d \\tfrac12\\, g_d^\\top H_d^{-1} g_d - \\tfrac12 \\log |H_d|
                   \\;(+\\; \\gamma \\textstyle\\sum_e w_e),

minimized over the weights ``w`` (kept positive: linear map parameters are optimized as
``ρ = exp(θ)``, Gaussian maps through their own log-parameters). For
``f = Σ_e w_e ‖φ_e‖²``

.. math::

    g = 2 \\sum_e w_e J_e^\\top φ_e, \\qquad
    H = 2 \\sum_e w_e (J_e^\\top J_e + \\textstyle\\sum_i φ_{e,i} ∇^2 φ_{e,i}),

the Gauss-Newton part plus the exact second-order terms (``hessian="exact"``, computed with
``torch.func`` per window; zero for linear features) or the Gauss-Newton part only
(``hessian="gauss_newton"``). Both ``g`` and ``H`` are linear in ``w``, so they are assembled
once per demo (gradient columns and per-window Hessian blocks, by
:class:`~torchikkt.costs.DemoDerivatives`) and every evaluation of
``\\mathcal L`` is a weighted sum and one Cholesky factorization per demo. ``H`` is block
banded (bandwidth = the largest window order); it is factorized densely, which is cheap for
the problem sizes of the paper (``T n`` of a few hundred).

Unlike inverse KKT, CIOC has no constraints: contacts must be written as cost features (as in
Sec. 6.1 of the paper), and the planner then only trades them off against the other costs.
The overall scale of ``w`` is learned (it plays the role of a temperature). For demos that are
*exactly* optimal ``g`` can vanish along a ray ``s w`` and ``\\mathcal L → -∞`` as ``s → ∞``;
the optional ``weight_decay`` ``γ`` (an exponential prior on ``w``) keeps the scale finite.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypedDict

import numpy as np
import torch
from torch.func import functional_call

from ..costs.curvature import DemoDerivatives, check_hessian_mode
from ..costs.squared import SquaredFeatureCost
from ..costs.weights import Gaussian, WeightMap
from ..errors import ConfigError

__all__ = ["CIOCObjective", "CIOCResult", "fit_cioc"]

_LOG_BOUND = 250.0  # |log ρ| bound of the positive parametrization (keeps exp finite)
_REJECT = 1e300  # objective value of trial points where some H is not positive definite


class CIOCObjective(DemoDerivatives):
    """The CIOC negative log-likelihood of fixed demos as a function of the slot weights.

    Args:
        cost: a :class:`~torchikkt.costs.SquaredFeatureCost` (its features and layout).
        x: ``(D, T+1, n)`` demos.
        y: ``(D, p)`` scenes (``None``: ``p = 0``).
        hessian: ``"exact"`` (Gauss-Newton plus second-order terms of nonlinear features) or
            ``"gauss_newton"``.
        weight_decay: ``γ ≥ 0`` of the optional term ``γ Σ_e w_e``.

    Call ``objective(w)`` with slot weights ``w (E,)`` (the layout of
    :meth:`~torchikkt.costs.SquaredFeatureCost.slot_weights`); the value is differentiable
    in ``w``. It is ``+inf`` where some ``H_d`` is not positive definite. The gradients
    ``g_d`` and Hessians ``H_d`` (:attr:`gradient_columns`, :meth:`gradients`,
    :meth:`hessians`) come from :class:`~torchikkt.costs.DemoDerivatives`.
    """

    def __init__(
        self,
        cost: SquaredFeatureCost,
        x: torch.Tensor,
        y: torch.Tensor | None = None,
        *,
        hessian: str = "exact",
        weight_decay: float = 0.0,
    ) -> None:
        check_hessian_mode(hessian)
        if weight_decay < 0:
            raise ConfigError(f"weight_decay must be ≥ 0, got {weight_decay}")
        super().__init__(cost, x, y, hessian=hessian)
        self.weight_decay = float(weight_decay)

    def per_demo(self, w: torch.Tensor) -> torch.Tensor:
        """``½ gᵀH⁻¹g - ½ log|H|`` per demo, ``(D,)`` (``+inf`` where ``H`` is not PD)."""
        g = self.gradients(w)
        h = self.hessians(w)
        chol, info = torch.linalg.cholesky_ex(h)
        if bool((info != 0).any()):
            return (
                torch.where(
                    info != 0, torch.full_like(g[:, 0], math.inf), torch.zeros_like(g[:, 0])
                )
                + 0.0 * w.sum()
            )
        z = torch.linalg.solve_triangular(chol, g[:, :, None], upper=False)[:, :, 0]
        logdet = 2.0 * torch.log(torch.diagonal(chol, dim1=1, dim2=2)).sum(1)
        return 0.5 * z.pow(2).sum(1) - 0.5 * logdet

    def __call__(self, w: torch.Tensor) -> torch.Tensor:
        """The objective ``Σ_d (½ gᵀH⁻¹g - ½ log|H|) + γ Σ w`` (a scalar tensor)."""
        value = self.per_demo(w).sum()
        if self.weight_decay:
            value = value + self.weight_decay * w.sum()
        return value


# ------------------------------------------------------------------------------------------
# positive parametrization of the weight maps
# ------------------------------------------------------------------------------------------


class _Params:
    """Flat unconstrained parameters ``θ`` of all maps of a cost, and ``θ -> slot weights``.

    Linear maps: ``ρ = exp(θ)`` (their parameters must start positive). Nonlinear maps: their
    own parameters as they are (the Gaussian map is already log-parametrized).
    """

    def __init__(self, cost: SquaredFeatureCost) -> None:
        self.cost = cost
        self.entries: list[tuple[str, WeightMap, list[str], list[torch.Size], bool]] = []
        for f in cost.features:
            m = cost.weight_map(f.name)
            names = [k for k, _ in m.named_parameters()]
            shapes = [p.shape for _, p in m.named_parameters()]
            self.entries.append((f.name, m, names, shapes, bool(m.linear)))

    def initial(self, floor: float = 1e-6) -> torch.Tensor:
        parts = []
        for _, m, names, _, linear in self.entries:
            params = dict(m.named_parameters())
            for k in names:
                p = params[k].detach().reshape(-1).to(torch.float64)
                if linear:
                    top = float(p.abs().max()) if p.numel() else 1.0
                    p = torch.log(p.clamp(min=floor * max(top, 1e-300)))
                parts.append(p)
        return torch.cat(parts) if parts else torch.zeros(0, dtype=torch.float64)

    def weights(self, theta: torch.Tensor) -> torch.Tensor:
        out, k = [], 0
        for _, m, names, shapes, linear in self.entries:
            params = {}
            for name, shape in zip(names, shapes):
                size = int(np.prod(shape)) if len(shape) else 1
                v = theta[k : k + size].reshape(shape)
                params[name] = torch.exp(v.clamp(-_LOG_BOUND, _LOG_BOUND)) if linear else v
                k += size
            out.append(functional_call(m, params, ()))
        return torch.cat(out)

    def scaled(self, theta: torch.Tensor, log_s: float) -> torch.Tensor | None:
        """``θ`` of the weights times ``exp(log_s)`` (``None`` if a map cannot be scaled)."""
        theta = theta.clone()
        k = 0
        for _, m, names, shapes, linear in self.entries:
            for name, shape in zip(names, shapes):
                size = int(np.prod(shape)) if len(shape) else 1
                if linear:
                    theta[k : k + size] += log_s
                elif isinstance(m, Gaussian):
                    if name == "log_amplitude":
                        theta[k : k + size] += log_s
                else:
                    return None
                k += size
        return theta

    def write(self, theta: torch.Tensor, scale: float = 1.0) -> None:
        """Write ``θ`` into the cost, with all weights divided by ``scale``."""
        k = 0
        with torch.no_grad():
            for _, m, names, shapes, linear in self.entries:
                params = dict(m.named_parameters())
                for name, shape in zip(names, shapes):
                    size = int(np.prod(shape)) if len(shape) else 1
                    v = theta[k : k + size].reshape(shape).to(params[name])
                    if linear:
                        v = torch.exp(v) / scale
                    elif isinstance(m, Gaussian) and name == "log_amplitude":
                        v = v - math.log(scale)
                    params[name].copy_(v)
                    k += size


# ------------------------------------------------------------------------------------------
# the fit
# ------------------------------------------------------------------------------------------


@dataclass
class CIOCResult:
    """Result of :func:`fit_cioc`.

    Attributes:
        weights: ``(E,)`` slot weights normalized to ``Σ w = 1`` (as written into the cost).
        scale: ``Σ w`` of the maximum-likelihood weights (the learned temperature).
        feature_weights: feature name -> ``(R_i,)`` normalized weights over its steps.
        steps: feature name -> ``(R_i,)`` active steps.
        objective: the CIOC objective at the optimum (unnormalized weights).
        per_demo: ``(D,)`` its terms ``½ gᵀH⁻¹g - ½ log|H|``.
        gradient_norms: ``(D,)`` ``‖∇ₓf(x̂_d)‖`` under the normalized weights.
        theta_gradient: ``‖∂\\mathcal L/∂θ‖∞`` at the end.
        iterations: optimizer iterations.
        status: the optimizer's message.
        converged: whether the optimizer reported success.
        seconds: wall time.
    """

    weights: torch.Tensor
    scale: float
    feature_weights: dict[str, torch.Tensor]
    steps: dict[str, torch.Tensor]
    objective: float
    per_demo: torch.Tensor
    gradient_norms: torch.Tensor
    theta_gradient: float
    iterations: int
    status: str
    converged: bool
    seconds: float

    def table(self) -> str:
        """A small text table of the normalized weights per feature."""
        lines = [f"{'feature':<16} {'steps':>8} {'min w':>11} {'max w':>11} {'sum w':>11}"]
        for name, w in self.feature_weights.items():
            lines.append(
                f"{name:<16} {len(w):>8d} {float(w.min()):>11.4g} {float(w.max()):>11.4g} "
                f"{float(w.sum()):>11.4g}"
            )
        lines.append(
            f"CIOC objective {self.objective:.6g}, scale {self.scale:.4g}, "
            f"{self.iterations} iterations, {self.seconds:.3f} s ({self.status})"
        )
        return "\n".join(lines)

    def to_dict(self) -> dict:
        """JSON-ready summary."""
        return {
            "objective": self.objective,
            "scale": self.scale,
            "per_demo": self.per_demo.tolist(),
            "gradient_norms": self.gradient_norms.tolist(),
            "theta_gradient": self.theta_gradient,
            "iterations": self.iterations,
            "status": self.status,
            "converged": self.converged,
            "seconds": self.seconds,
            "feature_weights": {k: v.tolist() for k, v in self.feature_weights.items()},
            "steps": {k: v.tolist() for k, v in self.steps.items()},
        }


class _Best(TypedDict):
    """The best finite point seen by :func:`fit_cioc`'s optimizer."""

    value: float
    theta: torch.Tensor


def _rescaled(
    objective: CIOCObjective, params: _Params, theta0: torch.Tensor, n_total: int
) -> torch.Tensor:
    """``θ₀`` at the best overall scale (closed form ``s = N / (2 (Σ_d ½ gᵀH⁻¹g + γ Σ w))``;
    ``θ₀`` itself where that scale does not exist)."""
    w0 = params.weights(theta0)
    g = objective.gradients(w0)
    h = objective.hessians(w0)
    quad = 0.5 * float((g * torch.linalg.solve(h, g[:, :, None])[:, :, 0]).sum())
    denom = 2.0 * (quad + objective.weight_decay * float(w0.sum()))
    if denom > 0:
        log_s = math.log(n_total / denom)
        scaled = params.scaled(theta0, max(min(log_s, 200.0), -200.0))
        if scaled is not None:
            return scaled
    return theta0


def _minimize(
    value: Callable[[torch.Tensor], torch.Tensor], theta0: torch.Tensor, max_iter: int, tol: float
) -> tuple[torch.Tensor, int, bool]:
    """L-BFGS on ``value`` from ``θ₀``, restarted from the best finite point after a step
    left the finite region: ``(θ, iterations, whether the last run hit max_iter)``."""
    best: _Best = {"value": math.inf, "theta": theta0.clone()}
    iterations, hit_max = 0, False
    for _ in range(4):  # restart from the best point after a step left the finite region
        theta = best["theta"].clone().requires_grad_(True)
        opt = torch.optim.LBFGS(
            [theta],
            lr=1.0,
            max_iter=max_iter,
            max_eval=2 * max_iter,
            history_size=30,
            line_search_fn="strong_wolfe",
            tolerance_grad=tol,
            tolerance_change=1e-16,
        )

        def closure(theta=theta, opt=opt) -> torch.Tensor:
            opt.zero_grad()
            val = value(theta)
            if not torch.isfinite(val):  # H not positive definite (or overflow): reject
                val = (theta * 0.0).sum() + _REJECT
            elif float(val.detach()) < best["value"]:
                best["value"], best["theta"] = float(val.detach()), theta.detach().clone()
            val.backward()
            return val

        opt.step(closure)
        n_iter = int(opt.state[theta].get("n_iter", 0))
        iterations += n_iter
        hit_max = n_iter >= max_iter
        with torch.no_grad():
            end = theta.detach()
            ok = bool(torch.isfinite(end).all()) and math.isfinite(float(value(end)))
        if ok:
            break
    theta = theta.detach()
    with torch.no_grad():
        if not (bool(torch.isfinite(theta).all()) and float(value(theta)) <= best["value"]):
            theta = best["theta"]
    return theta, iterations, hit_max


def fit_cioc(
    cost: SquaredFeatureCost,
    x: torch.Tensor,
    y: torch.Tensor | None = None,
    *,
    hessian: str = "exact",
    weight_decay: float = 0.0,
    max_iter: int = 2000,
    tol: float = 1e-12,
    rescale_init: bool = True,
) -> CIOCResult:
    """Fit the weights of a squared-feature cost by CIOC (maximum Laplace likelihood); in place.

    The optimization runs over ``θ`` (``ρ = exp(θ)`` for linear maps) with L-BFGS (strong
    Wolfe line search, :class:`torch.optim.LBFGS`) and gradients from autograd, starting from
    the cost's current parameters (which must be positive for linear maps), first rescaled to
    the best overall scale (closed form: ``s = N / (2 (Σ_d ½ gᵀH⁻¹g + γ Σ w))`` with
    ``N = D T n``). The result is written into
    ``cost`` normalized to ``Σ w = 1`` (planning is invariant to the scale).

    Args:
        cost: the cost (updated in place).
        x: ``(D, T+1, n)`` demos.
        y: ``(D, p)`` scenes.
        hessian: ``"exact"`` or ``"gauss_newton"`` (see :class:`CIOCObjective`).
        weight_decay: ``γ`` of the term ``γ Σ w`` (needed only for exactly optimal demos).
        max_iter: most L-BFGS iterations.
        tol: stop when ``‖∂\\mathcal L/∂θ‖∞ ≤ tol`` (or the step stops changing ``θ``).
        rescale_init: rescale the start to the best overall scale.

    Returns:
        :class:`CIOCResult`.

    Raises:
        ConfigError: when the start gives a Hessian that is not positive definite at some
            demo (try ``hessian="gauss_newton"`` or other initial weights).
    """
    start = time.perf_counter()
    objective = CIOCObjective(cost, x, y, hessian=hessian, weight_decay=weight_decay)
    params = _Params(cost)
    theta0 = params.initial()
    n_total = objective.demos * objective.size

    def value(theta: torch.Tensor) -> torch.Tensor:
        return objective(params.weights(theta))

    with torch.no_grad():
        if not math.isfinite(float(value(theta0))):
            raise ConfigError(
                "CIOC: the Hessian of the cost is not positive definite at some demo for the "
                "initial weights; use hessian='gauss_newton' or start from other weights"
            )
        if rescale_init:
            theta0 = _rescaled(objective, params, theta0, n_total)
    theta, iterations, hit_max = _minimize(value, theta0, max_iter, tol)
    t_eval = theta.clone().requires_grad_(True)
    final = value(t_eval)
    (final_grad,) = torch.autograd.grad(final, t_eval)
    final_val = float(final.detach())
    grad_max = float(final_grad.abs().max()) if final_grad.numel() else 0.0
    converged = math.isfinite(final_val) and not hit_max
    with torch.no_grad():
        w_raw = params.weights(theta)
        scale = float(w_raw.sum())
        per_demo = objective.per_demo(w_raw)
    params.write(theta, scale)
    with torch.no_grad():
        fw = {f.name: w.detach().clone() for f, w in zip(cost.features, cost.feature_weights())}
        weights = torch.cat(list(fw.values()))
        gnorm = objective.gradients(weights).norm(dim=1)
    return CIOCResult(
        weights=weights,
        scale=scale,
        feature_weights=fw,
        steps={f.name: cost.weight_map(f.name).steps.long() for f in cost.features},
        objective=final_val,
        per_demo=per_demo,
        gradient_norms=gnorm,
        theta_gradient=grad_max,
        iterations=iterations,
        status="converged" if converged else "max_iter",
        converged=converged,
        seconds=time.perf_counter() - start,
    )
