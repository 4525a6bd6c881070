"""Inverse KKT with the KKT residual measured in trajectory space (feasible GLS).

The plain inverse KKT loss ``Σ_d ‖∇ₓf(x̂_d; w)‖²`` is biased when the demos are noisy: to first
order ``∇f(x̂) = ∇f(x) + H ε``, so ``E‖∇f(x̂; w)‖² = ‖∇f(x; w)‖² + σ² tr(H(w)ᵀ H(w))``, and the
noise term grows with the weights of high-curvature features (an acceleration term, whose
gradient is a 4th difference of the noisy trajectory), which the fit therefore shrinks (an
errors-in-variables bias). The Newton-step residual ``H⁻¹∇f(x̂) ≈ H⁻¹∇f(x) + ε`` carries noise
that does not depend on ``w`` to first order: it is generalized least squares with the
residual's covariance ``σ² H Hᵀ``, and the linearization of the trajectory misfit
``‖x*(w) - x̂‖²``. :func:`fit_gls` minimizes

.. math::

    J(ρ) = \\sum_d \\big\\| H_d(Aρ)^{-1}\\, ∇_x f(\\hat x_d; Aρ) \\big\\|^2

over ``ρ ≥ 0`` for a :class:`~torchikkt.costs.SquaredFeatureCost` with linear weight maps
``w = Aρ``, with ``H_d`` the exact (or Gauss-Newton) Hessian of ``f`` at demo ``d`` from
:class:`~torchikkt.costs.DemoDerivatives`: ``H_d`` is frozen at the current estimate, the
resulting linear problem is solved exactly by bounded least squares, and the estimate is
iterated to its fixed point. Unconstrained problems only. :mod:`torchikkt.reproduce.noise`
(paper Sec. 6.3) compares it with the plain inverse KKT fit.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch
from scipy.optimize import lsq_linear

from ..costs.curvature import DemoDerivatives
from ..costs.squared import SquaredFeatureCost
from ..errors import ConfigError
from ..problem.problem import Problem
from .qp import fit_linear

__all__ = ["GLSResult", "fit_gls", "gls_objective"]


@dataclass
class GLSResult:
    """Result of :func:`fit_gls`.

    Attributes:
        weights: ``(E,)`` slot weights with ``Σ w = 1`` (written into the cost).
        rho: ``(Q,)`` map parameters.
        objective: ``Σ_d ‖H_d⁻¹ ∇f_d‖²`` at the solution (scale free).
        iterations: reweighting steps of the winning start.
        start: ``"ikkt"`` or ``"uniform"``, the start whose fixed point won, or
            ``"ikkt-only"`` when the plain inverse KKT fit had the lowest ``J``.
        seconds: wall time.
    """

    weights: torch.Tensor
    rho: torch.Tensor
    objective: float
    iterations: int
    start: str
    seconds: float


def gls_objective(objective: DemoDerivatives, A: torch.Tensor, rho: torch.Tensor) -> float:
    """``Σ_d ‖H_d(w)⁻¹ ∇ₓf(x̂_d; w)‖²`` for ``w = A ρ`` (``inf`` where ``H_d`` is singular).

    Args:
        objective: the :class:`~torchikkt.costs.DemoDerivatives` of the cost at the demos
            (gradient columns and Hessian blocks).
        A: ``(E, Q)`` weight matrix of the cost.
        rho: ``(Q,)`` parameters.
    """
    w = A @ rho
    h = objective.hessians(w)
    g = objective.gradients(w)
    try:
        step = torch.linalg.solve(h, g[:, :, None])
    except RuntimeError:
        return math.inf
    val = float(step.pow(2).sum())
    return val if math.isfinite(val) else math.inf


def _nonneg_homogeneous_lsq(m: np.ndarray, pivot: int) -> np.ndarray:
    """``min ‖Mρ‖²`` over ``ρ ≥ 0`` with ``ρ_pivot = 1`` (bounded least squares, BVLS).

    The loss is homogeneous in ``ρ``, so fixing one positive parameter fixes the scale; the
    pivot's column moves to the right-hand side. BVLS works on ``M`` itself (never ``MᵀM``,
    which would square the condition number and lose the small singular values that identify
    the solution).
    """
    q = m.shape[1]
    free = [i for i in range(q) if i != pivot]
    cols = m[:, free]
    norms = np.linalg.norm(cols, axis=0)
    norms[norms == 0] = 1.0
    sol = lsq_linear(
        cols / norms,
        -m[:, pivot],
        bounds=(0.0, np.inf),
        method="bvls",
        tol=1e-15,
        lsmr_tol=None,
    )
    rho = np.ones(q)
    rho[free] = sol.x / norms
    return rho


def fit_gls(
    cost: SquaredFeatureCost,
    problem: Problem,
    x: torch.Tensor,
    y: torch.Tensor | None = None,
    *,
    iterations: int = 30,
    hessian: str = "exact",
    tol: float = 1e-10,
) -> GLSResult:
    """Inverse KKT with the KKT residual measured as a Newton step (feasible GLS); in place.

    The residual ``r_d = ∇ₓf(x̂_d; w)`` of a noisy demo has covariance ``σ² H_d H_dᵀ`` to first
    order, so the generalized least-squares loss is ``Σ_d ‖H_d⁻¹ ∇ₓf(x̂_d; w)‖²``. With ``H_d``
    evaluated at the current estimate it is the inverse KKT QP of the transformed gradient
    matrices ``H_d⁻¹ G_d A`` over ``ρ ≥ 0`` (the same as ``w ≥ 0`` for direct and shared
    maps), solved exactly by bounded least squares with the scale fixed by the largest
    parameter (then ``Σ w = 1``); the estimate is iterated to its fixed point (feasible GLS).
    Two starts are iterated, the exact inverse KKT fit and uniform parameters; of the two
    fixed points and the inverse KKT fit itself the one with the lowest
    ``J(ρ) = Σ_d ‖H_d(Aρ)⁻¹ G_d A ρ‖²`` wins. For unconstrained problems only.

    Args:
        cost: a :class:`~torchikkt.costs.SquaredFeatureCost` with linear maps (in place).
        problem: the problem (must have no constraints).
        x: ``(D, T+1, n)`` demos.
        y: ``(D, p)`` scenes.
        iterations: most reweighting steps per start.
        hessian: ``"exact"`` or ``"gauss_newton"`` Hessians ``H_d``.
        tol: stop when no parameter moves by more than ``tol`` times the largest one.

    Returns:
        :class:`GLSResult`.

    Raises:
        ConfigError: for a problem with constraints or a nonlinear map.
    """
    start_time = time.perf_counter()
    if problem.has_constraints:
        raise ConfigError(
            "fit_gls handles unconstrained problems only (the constrained version needs the "
            "projected Newton step of the KKT system)"
        )
    if not cost.linear:
        raise ConfigError("fit_gls needs linear weight maps")
    if not np.all(cost.weight_matrix().toarray() >= 0):
        raise ConfigError("fit_gls needs weight maps with non-negative matrices A")
    objective = DemoDerivatives(cost, x, y, hessian=hessian)
    A_np = cost.weight_matrix().toarray()
    A = torch.as_tensor(A_np)
    ga = torch.einsum("dae,eq->daq", objective.gradient_columns, A)

    def fixed_point(rho: np.ndarray) -> tuple[np.ndarray, float, int]:
        rho = np.array(rho / max(float((A_np @ rho).sum()), 1e-300))  # a writable copy
        done = 0
        for _ in range(iterations):
            h = objective.hessians(A @ torch.as_tensor(rho))
            try:
                m = torch.linalg.solve(h, ga)  # (D, T n, Q)
            except RuntimeError:
                break
            new = _nonneg_homogeneous_lsq(m.reshape(-1, m.shape[2]).numpy(), int(rho.argmax()))
            new = new / max(float((A_np @ new).sum()), 1e-300)
            moved = float(np.abs(new - rho).max()) / max(float(np.abs(new).max()), 1e-300)
            rho, done = new, done + 1
            if moved <= tol:
                break
        return rho, gls_objective(objective, A, torch.as_tensor(rho)), done

    fit_linear(cost, problem, x, y)
    ikkt = np.maximum(cost.parameter_vector().numpy(), 0.0)
    # the inverse KKT fit itself is the fallback when both fixed points are degenerate
    rho_k = ikkt / max(float((A_np @ ikkt).sum()), 1e-300)
    best = (rho_k, gls_objective(objective, A, torch.as_tensor(rho_k)), 0, "ikkt-only")
    for name, rho0 in (("ikkt", ikkt), ("uniform", np.ones_like(ikkt))):
        rho, j_val, its = fixed_point(rho0)
        if j_val < best[1] or not math.isfinite(best[1]):
            best = (rho, j_val, its, name)
    rho, j_val, its, name = best
    cost.set_parameter_vector(torch.as_tensor(rho))
    with torch.no_grad():
        weights = cost.slot_weights().detach().clone()
    return GLSResult(
        weights=weights,
        rho=torch.as_tensor(rho),
        objective=j_val,
        iterations=its,
        start=name,
        seconds=time.perf_counter() - start_time,
    )
