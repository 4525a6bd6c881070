"""Fitting the nonparametric kernel cost (paper Sec. 4): the exact ``α`` and the width.

:class:`~torchikkt.costs.KernelCost` is an RBF expansion around the demonstrated windows,
``f(x, y) = Σ_t Σ_d α_{t,d} k_{t,d}``, whose gradient (Eq. 28) is linear in ``α``:
``∇ₓf⁽ᵉ⁾ = G_e α`` with column ``(t, d)`` of ``G_e`` equal to ``∂k_{t,d}/∂x`` at demo ``e``
(:meth:`~torchikkt.costs.KernelCost.gradient_matrix`). Projecting out the active constraints
of each demo (as in Eq. 15) gives the loss ``αᵀΩα`` with ``Ω = Σ_e G_eᵀ (I - P_e) G_e``
(Eq. 29-31, :func:`kernel_omega`), minimized under ``Σα = 1`` (Eq. 32) by :func:`fit_kernel`:

* without sign constraints the equality-constrained QP has the closed form
  ``α = Ω_r⁻¹ 1 / (1ᵀ Ω_r⁻¹ 1)`` with ``Ω_r = Ω + r I`` (one linear solve; the ridge
  ``r = reg · tr(Ω) / N`` makes ``Ω_r`` definite: ``Ω`` is singular whenever a demo sits on
  its own center, where ``∂k = 0``);
* with ``alpha_nonneg=True`` the QP with ``α ≥ 0`` is solved by PIQP, checked against an
  active-set (NNLS) solve of the same problem; the better answer is kept.

The KKT conditions hold at maxima as well as at minima; :func:`tangent_curvature` tells them
apart and :func:`fit_kernel` orients ``α`` by it.

The kernel width is chosen by leave-one-demo-out cross-validation
(:func:`cross_validate_width`): for every candidate width and every demo ``e`` the cost is
built on the other demos (centers and loss), fit exactly, and scored on demo ``e`` by

* ``criterion="kkt"``: the held-out *relative* KKT residual
  ``‖(I - P_e) ∇f(x̂_e)‖² / ‖∇f(x̂_e)‖²`` (scale free; the raw residual would favor flat,
  wide kernels whose gradients vanish), or
* ``criterion="trajectory"``: the RMS distance between the plan of the held-out scene
  (from its ``x_0``, with :meth:`~torchikkt.costs.KernelCost.initial_guess` as the start)
  and the demo.

The score of a width is the median over the held-out demos (robust to the occasional plan
that leaves the demos' region: far from all centers an RBF cost is flat, hence stationary).
The ``"kkt"`` criterion tends to prefer ever wider kernels (a wide RBF expansion with free
signs fits first-order conditions easily); ``"trajectory"`` measures what the cost is for
and is the default of :class:`~torchikkt.train.KernelCostModule`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np
import scipy.linalg
import torch
from qpsolvers import Problem as QPProblem
from qpsolvers import solve_problem
from scipy.optimize import nnls

from .._clock import own_seconds
from ..costs.base import Cost
from ..costs.kernel import KernelCost
from ..errors import ConfigError, DegenerateFeaturesError, QPSolveError
from ..fit_options import FitOptions
from ..plan import PlanOptions, plan
from ..problem.problem import Problem
from .multipliers import Projector, active_sets

__all__ = [
    "KernelFit",
    "WidthSearch",
    "cross_validate_width",
    "fit_kernel",
    "kernel_omega",
    "tangent_curvature",
]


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


def _solve_alpha(
    omega_r: torch.Tensor,
    gt: torch.Tensor,
    scale: float,
    alpha_nonneg: bool,
    reg: float,
    eps: float,
) -> tuple[torch.Tensor, str]:
    """``min αᵀ Ω_r α`` s.t. ``Σα = 1`` (and ``α ≥ 0``) for the scaled ``Ω_r``: ``α`` and
    the method (``"closed_form"`` or that of :func:`_solve_nonneg`)."""
    n_var = omega_r.shape[0]
    ones = torch.ones(n_var, dtype=omega_r.dtype)
    if alpha_nonneg:
        gt_s = (gt.reshape(-1, n_var) / math.sqrt(scale)).numpy()
        sol, method = _solve_nonneg(omega_r.numpy().copy(), gt_s, reg, eps)
        alpha = torch.as_tensor(sol, dtype=omega_r.dtype).clamp(min=0.0)
        return alpha / alpha.sum(), method
    # dense LAPACK through scipy: torch's CPU solve is orders of magnitude slower here
    om = omega_r.numpy()
    if reg > 0:
        sol = scipy.linalg.solve(om, ones.numpy(), assume_a="sym")
        return torch.as_tensor(sol / sol.sum(), dtype=omega_r.dtype), "closed_form"
    # KKT system [[2Ω, 1], [1ᵀ, 0]], minimum-norm least squares
    kkt = np.zeros((n_var + 1, n_var + 1))
    kkt[:n_var, :n_var] = 2.0 * om
    kkt[:n_var, n_var] = 1.0
    kkt[n_var, :n_var] = 1.0
    rhs = np.zeros(n_var + 1)
    rhs[-1] = 1.0
    sol = scipy.linalg.lstsq(kkt, rhs, lapack_driver="gelsd")[0]
    return torch.as_tensor(sol[:n_var], dtype=omega_r.dtype), "closed_form"


def fit_kernel(
    cost: KernelCost,
    problem: Problem,
    x: torch.Tensor | None = None,
    y: torch.Tensor | None = None,
    *,
    options: FitOptions | Mapping[str, Any] | None = None,
    tol: float | None = None,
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
        options: :class:`~torchikkt.kkt.FitOptions` (or a mapping of its keys): this fit
            uses its ``tol`` (the other fields belong to the fits of squared-feature costs;
            the kernel's QP has its own ``eps``).
        tol: activity tolerance of inequalities (None: ``options.tol``, default 1e-6).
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
    start = time.perf_counter()
    tol = FitOptions.resolve(options, {"tol": tol}, where="fit_kernel").tol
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
    alpha, method = _solve_alpha(omega_r, gt, scale, alpha_nonneg, reg, eps)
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
        seconds=own_seconds(start),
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
    y = x.new_zeros(x.shape[0], 0) if y is None else y
    x, y = x.detach(), y.detach()
    sets = active_sets(problem, x, y, tol) if problem.has_constraints else None
    total = 0.0
    for e in range(x.shape[0]):
        xe, ye = x[e : e + 1], y[e : e + 1]

        def f(z, xe=xe, ye=ye):
            return cost(torch.cat([xe[:, :1], z.reshape(1, -1, xe.shape[2])], 1), ye).sum()

        if hasattr(cost, "hessian"):  # an analytic Hessian (KernelCost has one)
            analytic = cast(Callable[..., torch.Tensor], cost.hessian)
            with torch.no_grad():
                hess = analytic(xe, ye)[0]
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
    options: FitOptions | Mapping[str, Any] | None = None,
    tol: float | None = None,
    alpha_nonneg: bool = False,
    reg: float = 1e-10,
    orient: str = "curvature",
    plan_options: PlanOptions | Mapping[str, Any] | None = None,
) -> WidthSearch:
    """Leave-one-demo-out choice of the kernel width (see the module docstring).

    Args:
        problem: the constraints.
        x: ``(D, T+1, n)`` demos (``D ≥ 2``).
        y: ``(D, p)`` scenes.
        widths: candidate widths (scalars, applied to every state coordinate).
        criterion: ``"kkt"`` (held-out relative KKT residual) or ``"trajectory"`` (RMS
            distance of the held-out plan to the demo).
        order: as for :class:`KernelCost`.
        scene_width: as for :class:`KernelCost`.
        options: as for :func:`fit_kernel`.
        tol: as for :func:`fit_kernel`.
        alpha_nonneg: as for :func:`fit_kernel`.
        reg: as for :func:`fit_kernel`.
        orient: as for :func:`fit_kernel`.
        plan_options: planner options for ``"trajectory"``: a
            :class:`~torchikkt.plan.PlanOptions` (used as given) or a mapping of its keys
            (``warn`` defaults to False there: a failed width just scores badly).

    Returns:
        :class:`WidthSearch`.
    """
    if criterion not in ("kkt", "trajectory"):
        raise ConfigError(f"criterion must be 'kkt' or 'trajectory', got {criterion!r}")
    tol = FitOptions.resolve(options, {"tol": tol}, where="cross_validate_width").tol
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
    opts = options if isinstance(options, PlanOptions) else {"warn": False, **(options or {})}
    init = cost.initial_guess(x[:, 0], y)
    res = plan(cost, problem, init, y, opts)  # warn=False: a failed width just scores badly
    err = (res.x - x).pow(2).sum(-1).mean().sqrt()
    return float(err) if torch.isfinite(err) else math.inf
