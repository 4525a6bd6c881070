"""Inverse KKT on noisy demos by correcting them to exact KKT points (trajectory misfit).

A noisy demo ``x̂_d = x_d + ε_d`` of an optimal motion ``x_d = x*(w; y_d)`` (the planner's
solution, warm-started near the demo) is fit by the weights whose optimal motions are
closest to the demos,

.. math::

    \\min_{ρ ≥ 0}\\; M(ρ) = \\sum_d \\| x^*(Aρ; y_d) - \\hat x_d \\|^2 ,

the maximum-likelihood estimate under i.i.d. Gaussian noise: each corrected trajectory
``x*(w; y_d)`` is an exact KKT point of the learned cost (its constraints hold exactly), and
there are no per-demo nuisance parameters (the corrected trajectory is a function of ``w``),
so the estimate is consistent and its first-order noise is unbiased. The Newton-step
estimator :func:`~torchikkt.kkt.fit_gls` is this misfit linearized at the demos; here it is
minimized by Gauss-Newton on ``ρ`` at the corrected trajectories themselves, so that its
error stays first order in ``σ`` where the linearization at the noisy demos breaks down.

Each Gauss-Newton step alternates a warm-started plan (the corrected trajectories and
their multipliers under the current weights) with a bounded least-squares step on ``ρ``.
The sensitivity of an exact KKT point follows from differentiating
``G(x*) w + J(x*)ᵀ λ = 0``, ``c(x*) = 0`` (active rows): with ``Z`` the tangent basis of the
active constraints and ``W = ∇²f + Σ λ_j ∇²c_j`` the Lagrangian Hessian,

.. math::

    \\frac{∂x^*}{∂ρ} = -Z (Z^\\top W Z)^{-1} Z^\\top G A ,

which annihilates ``ρ`` itself (the plan does not depend on the scale of ``w``); the scale
is fixed by the largest parameter and ``Σ w = 1`` is restored after each step. A
Levenberg-Marquardt damping keeps every accepted step a decrease of ``M``.

No noise scale is tuned: the estimate does not depend on ``σ``, which is estimated from the
final misfit as ``σ̂ = (M / (Σ_d T n - Q + 1))^½`` and reported.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from .._clock import own_seconds
from ..costs.curvature import DemoDerivatives
from ..costs.squared import SquaredFeatureCost
from ..errors import ConfigError, FitError, ShapeError
from ..fit_options import FitOptions
from ..plan import PlanOptions, PlanResult, plan
from ..problem.problem import Problem
from .gls import ConstraintCurvature, fit_gls, nonneg_lsq
from .multipliers import active_sets

__all__ = ["CorrectedFit", "fit_corrected", "plan_sensitivity"]


@dataclass
class CorrectedFit:
    """Result of :func:`fit_corrected`.

    Attributes:
        weights: ``(E,)`` slot weights with ``Σ w = 1`` (written into the cost).
        rho: ``(Q,)`` map parameters.
        x: ``(D, T+1, n)`` the corrected demos: the learned cost's plans, exact KKT points.
        misfit: ``M = Σ_d ‖x*_d - x̂_d‖²`` at the solution.
        noise_scale: ``σ̂ = (M / dof)^½`` with ``dof = D T n - Q + 1``.
        start: which start won (``"gls"``, ``"ikkt"`` or ``"uniform"``; ``+uniform`` when
            a flat start was curved by adding uniform weights).
        iterations: Gauss-Newton steps taken (accepted or not).
        converged: whether the relative decrease of ``M`` fell below the tolerance.
        history: ``M`` after each accepted step (the first entry: the start's).
        seconds: wall time.
    """

    weights: torch.Tensor
    rho: torch.Tensor
    x: torch.Tensor
    misfit: float
    noise_scale: float
    start: str
    iterations: int
    converged: bool
    history: list[float] = field(default_factory=list)
    seconds: float = 0.0


# Warnings about a starting candidate's own fit, not about the result fit_corrected returns.
def _misfit(xs: torch.Tensor, x: torch.Tensor) -> float:
    val = float((xs[:, 1:] - x[:, 1:]).pow(2).sum())
    return val if math.isfinite(val) else math.inf


def _sensitivity(
    cost: SquaredFeatureCost,
    problem: Problem,
    xs: torch.Tensor,
    y: torch.Tensor,
    A: torch.Tensor,
    rho: torch.Tensor,
    active_tol: float,
) -> tuple[torch.Tensor, float]:
    """``∂x*/∂ρ`` at exact KKT points ``xs`` of ``w = Aρ``, stacked over demos, ``(D T n, Q)``,
    and the smallest relative curvature ``min eig / max eig`` of the reduced Hessians
    ``ZᵀWZ`` (about 0 where the cost is flat, so that ``x*`` is not locally unique)."""
    obj = DemoDerivatives(cost, xs, y)
    w = A @ rho
    h = obj.hessians(w)
    ga = torch.einsum("dae,eq->daq", obj.gradient_columns, A)
    g = obj.gradients(w)
    blocks = []
    flat = math.inf
    if problem.has_constraints:
        sets = active_sets(problem, xs, y, active_tol)
        curvature = ConstraintCurvature(problem, xs, y)
    for d in range(xs.shape[0]):
        wd = h[d]
        z = None
        if problem.has_constraints and sets[d].size:
            s = sets[d]
            v_full, sv, uh = torch.linalg.svd(s.jacobian.T, full_matrices=True)
            rank = int((sv > 1e-10 * sv.max()).sum())
            v, u, z = v_full[:, :rank], uh[:rank].T, v_full[:, rank:]
            lam = -(u @ ((v.T @ g[d]) / sv[:rank]))
            wd = z.T @ (wd + curvature.weighted(d, s.labels, lam)) @ z
        wd = 0.5 * (wd + wd.T)
        eig = torch.linalg.eigvalsh(wd)
        flat = min(flat, float(eig[0]) / max(float(eig[-1]), 1e-300))
        if z is None:
            blocks.append(-_solve_psd(wd, ga[d]))
        else:
            blocks.append(-(z @ _solve_psd(wd, z.T @ ga[d])))
    return torch.cat(blocks, dim=0), flat


def plan_sensitivity(
    cost: SquaredFeatureCost,
    problem: Problem,
    x: torch.Tensor,
    y: torch.Tensor | None = None,
    *,
    active_tol: float = 1e-6,
) -> torch.Tensor:
    """``∂x*/∂ρ`` of the cost's optimal motions ``x`` (exact KKT points under its current
    parameters), stacked over demos: ``(D T n, Q)``.

    The Gauss-Newton matrix of :func:`fit_corrected`'s misfit. At the true parameters and
    exact demos it gives the noise's effect on the maximum-likelihood estimate to first
    order: with ``σ`` i.i.d. noise on ``x_{1:T}`` and the scale fixed by parameter ``k``, the
    other parameters have covariance ``σ² (S_{-k}ᵀ S_{-k})⁻¹`` (``S_{-k}``: ``S`` without
    column ``k``), which says how well any unbiased estimator can recover them.

    Args:
        cost: a :class:`~torchikkt.costs.SquaredFeatureCost` with linear maps.
        problem: the constraints ``x`` satisfies.
        x: ``(D, T+1, n)`` exact KKT points of ``cost``.
        y: ``(D, p)`` scenes.
        active_tol: activity tolerance of inequalities.
    """
    if not cost.linear:
        raise ConfigError("plan_sensitivity needs linear weight maps")
    y = x.new_zeros(x.shape[0], 0) if y is None else y
    x, y = x.detach().to(torch.float64), y.detach().to(torch.float64)
    problem.check_inputs(x, y)
    A = torch.as_tensor(cost.weight_matrix().toarray())
    rho = cost.parameter_vector().detach().to(torch.float64)
    return _sensitivity(cost, problem, x, y, A, rho, active_tol)[0]


def _solve_psd(m: torch.Tensor, rhs: torch.Tensor) -> torch.Tensor:
    """``m⁻¹ rhs`` for a symmetric ``m``, with a relative ``1e-10`` ridge.

    A cost that is flat along some direction (a start with all transition weights at zero)
    has a singular ``ZᵀWZ``; the ridge gives the minimum-norm response there, so the
    Gauss-Newton step can still move those weights off zero.
    """
    m = 0.5 * (m + m.T)
    ridge = 1e-10 * max(float(m.diagonal().abs().max()), 1e-300)
    return torch.linalg.solve(m + ridge * torch.eye(m.shape[0], dtype=m.dtype), rhs)


def _damped_step(
    s: np.ndarray, r: np.ndarray, rho: np.ndarray, pivot: int, mu: float
) -> np.ndarray:
    """``min ‖r + S ρ'‖² + μ ‖D(ρ' - ρ)‖²`` over ``ρ' ≥ 0`` with ``ρ'_pivot = ρ_pivot``.

    ``D`` is the column norms of ``S`` (Marquardt's scaling), so ``μ`` is relative.
    """
    q = s.shape[1]
    free = [i for i in range(q) if i != pivot]
    cols = s[:, free]
    norms = np.linalg.norm(cols, axis=0)
    norms[norms == 0] = max(float(norms.max()) if norms.size else 1.0, 1e-300)
    rhs = -(r + s[:, pivot] * rho[pivot])
    mat = np.vstack([cols / norms, math.sqrt(mu) * np.eye(len(free))])
    rhs = np.concatenate([rhs, math.sqrt(mu) * rho[free] * norms])
    sol = nonneg_lsq(mat, rhs, tol=1e-14)
    new = rho.copy()
    new[free] = sol.x / norms
    return new


@dataclass
class _Corrector:
    """The demos, the cost and the planner of :func:`fit_corrected`, and its three phases:
    the starting candidates, the choice of a curved start, the Gauss-Newton steps."""

    cost: SquaredFeatureCost
    problem: Problem
    x: torch.Tensor
    y: torch.Tensor
    opts: PlanOptions
    A_np: np.ndarray
    active_tol: float
    say: Callable[[str], None]

    def __post_init__(self) -> None:
        self.A = torch.as_tensor(self.A_np)

    def normalized(self, rho: np.ndarray) -> np.ndarray:
        return np.maximum(rho, 0.0) / max(float((self.A_np @ np.maximum(rho, 0.0)).sum()), 1e-300)

    def solve(self, rho: np.ndarray, init: torch.Tensor, lam=None):
        self.cost.set_parameter_vector(torch.as_tensor(rho))
        # a candidate that fails to plan scores inf (opts.warn is False: no warning)
        res = plan(self.cost, self.problem, init, self.y, self.opts, multipliers=lam)
        return res, (_misfit(res.x, self.x) if res.all_converged else math.inf)

    def sensitivity(self, res: PlanResult, rho: np.ndarray):
        return _sensitivity(
            self.cost, self.problem, res.x, self.y, self.A, torch.as_tensor(rho), self.active_tol
        )

    def candidates(self, starts: tuple[str, ...], fit_opts: FitOptions) -> list:
        """Each start's weights and plan: ``(misfit, name, ρ, plan)``, and the fallback
        ``uniform`` (not planned yet) when it is not among them."""
        cost, problem, x, y = self.cost, self.problem, self.x, self.y
        candidates: dict[str, np.ndarray] = {}
        for name in starts:
            if name == "gls":
                # a starting candidate: its warnings would not be about the result
                fit_gls(cost, problem, x, y, options=fit_opts.replace(warn=False))
                candidates[name] = self.normalized(cost.parameter_vector().numpy())
            elif name == "ikkt":
                from .exact import fit_linear

                # a starting candidate (no warnings); the demos are noisy here by design: no
                # feasibility check
                start_opts = fit_opts.replace(
                    check_minima=False, check_feasibility=False, warn=False
                )
                fit_linear(cost, problem, x, y, options=start_opts)
                candidates[name] = self.normalized(cost.parameter_vector().numpy())
            else:
                candidates[name] = self.normalized(np.ones(self.A_np.shape[1]))
        tried = []
        for name, rho in candidates.items():
            res, m = self.solve(rho, x)
            self.say(f"start {name}: misfit {m:.4g}")
            tried.append((m, name, rho, res))
        if "uniform" not in candidates:
            # the fallback start: all parameters equal (never flat where the features are not)
            tried.append((math.nan, "uniform", self.normalized(np.ones(self.A_np.shape[1])), None))
        return tried

    def curved_start(self, tried: list, flat_tol: float, blend: float):
        """The lowest misfit among the starts whose cost is not flat at its plan: a flat
        cost (all transition weights at zero, say) has no unique x*, and its sensitivities
        are meaningless, so Gauss-Newton cannot leave it. ``(misfit, name, ρ, plan,
        sensitivities)``.

        Raises:
            FitError: no start gives a converged plan.
        """
        tried.sort(key=lambda c: (math.isnan(c[0]), c[0]))
        sens = None
        uniform = self.normalized(np.ones(self.A_np.shape[1]))
        flat_best: tuple | None = None  # the lowest-misfit flat start, the last resort
        while tried:
            m, start, rho, res = tried.pop(0)
            if not isinstance(res, PlanResult):
                res, m = self.solve(rho, self.x if res is None else res)
                self.say(f"start {start}: misfit {m:.4g}")
                if tried and math.isfinite(m) and tried[0][0] < m:
                    # a start planned late (curved, or the fallback) competes with the planned
                    # ones on its misfit rather than replacing a better one
                    tried.append((m, start, rho, res))
                    tried.sort(key=lambda c: (math.isnan(c[0]), c[0]))
                    continue
            if not math.isfinite(m):
                continue
            sens, flat = self.sensitivity(res, rho)
            if flat > flat_tol:
                return m, start, rho, res, sens
            if flat_best is None or m < flat_best[0]:
                flat_best = (m, start, rho, res, sens)
            sens = None
            if start.endswith("+uniform"):
                self.say(
                    f"start {start}: the cost is flat at its plan (curvature {flat:.1e}); skipped"
                )
                continue
            # a flat start (the noise drove the transition weights to zero) is kept but
            # curved: a share of the uniform weights makes x* unique near the start's own
            # plan (which warm-starts the new plan)
            self.say(
                f"start {start}: the cost is flat at its plan (curvature {flat:.1e}); "
                f"adding uniform"
            )
            tried.insert(
                0, (math.nan, start + "+uniform", self.normalized(rho + blend * uniform), res.x)
            )
        if flat_best is not None:
            # every start is flat: Gauss-Newton from the best of them (the ridge of _solve_psd
            # keeps its steps finite; they are accepted only where they lower the misfit)
            self.say(
                f"every start is flat; continuing from {flat_best[1]} (misfit {flat_best[0]:.4g})"
            )
            return flat_best
        raise FitError(
            "fit_corrected: no start gives a converged plan; check the planner options "
            "(PlanResult.status, max_iterations) and that the features make the demos minima"
        )

    def gauss_newton(self, misfit, rho, res, sens, iterations: int, tol: float):
        """Damped Gauss-Newton steps from a start: ``(ρ, plan, misfit, steps, converged,
        history)``."""
        x = self.x
        history = [misfit]
        mu, its, converged = 1e-3, 0, False
        for its in range(1, iterations + 1):
            if sens is None:
                try:
                    sens, _ = self.sensitivity(res, rho)
                except RuntimeError:
                    break
            r = (res.x[:, 1:] - x[:, 1:]).reshape(-1).numpy()
            s = sens.numpy()
            pivot = int(rho.argmax())
            accepted = False
            for _ in range(6):
                trial = self.normalized(_damped_step(s, r, rho, pivot, mu))
                trial_res, m = self.solve(trial, res.x, res.multipliers)
                if m < misfit:
                    accepted = True
                    break
                mu *= 10.0
            if not accepted:
                converged = True  # no damped step decreases M: a (local) minimum to the step
                break
            decrease = (misfit - m) / max(misfit, 1e-300)
            rho, res, misfit, sens = trial, trial_res, m, None
            mu = max(mu / 10.0, 1e-8)
            history.append(misfit)
            self.say(f"step {its}: misfit {misfit:.6g} (decrease {decrease:.2e}, damping {mu:.0e})")
            if decrease < tol:
                converged = True
                break
        return rho, res, misfit, its, converged, history


def _checked_inputs(
    cost: SquaredFeatureCost,
    problem: Problem,
    x: torch.Tensor,
    y: torch.Tensor | None,
    starts: tuple[str, ...],
) -> tuple[np.ndarray, torch.Tensor, torch.Tensor]:
    """The cost's (non-negative) weight matrix and the demos and scenes in float64, checked
    against the problem and ``starts``."""
    if not cost.linear:
        raise ConfigError("fit_corrected needs linear weight maps")
    A_np = cost.weight_matrix().toarray()
    if not np.all(A_np >= 0):
        raise ConfigError("fit_corrected needs weight maps with non-negative matrices A")
    unknown = [s for s in starts if s not in ("gls", "ikkt", "uniform")]
    if unknown or not starts:
        raise ConfigError(
            f"starts must be a non-empty subset of ('gls', 'ikkt', 'uniform'), got {starts!r}"
        )
    y = x.new_zeros(x.shape[0], 0) if y is None else y
    x, y = x.detach().to(torch.float64), y.detach().to(torch.float64)
    problem.check_inputs(x, y)
    if x.shape[1] - 1 != cost.horizon:
        raise ShapeError(f"the cost has horizon {cost.horizon}, the demos {x.shape[1] - 1}")
    return A_np, x, y


def fit_corrected(
    cost: SquaredFeatureCost,
    problem: Problem,
    x: torch.Tensor,
    y: torch.Tensor | None = None,
    *,
    options: PlanOptions | Mapping[str, Any] | None = None,
    fit_options: FitOptions | Mapping[str, Any] | None = None,
    iterations: int = 15,
    tol: float = 1e-3,
    active_tol: float | None = None,
    starts: tuple[str, ...] = ("gls", "ikkt"),
    flat_tol: float = 1e-9,
    blend: float = 0.01,
    progress: Callable[[str], None] | None = None,
) -> CorrectedFit:
    """Fit weights whose optimal motions are closest to noisy demos (in place).

    Minimizes ``Σ_d ‖x*(Aρ; y_d) - x̂_d‖²`` over ``ρ ≥ 0`` by damped Gauss-Newton (the module
    docstring has the derivation): every step plans the demos' scenes warm-started at the
    last corrected trajectories and solves one bounded least-squares problem.

    Args:
        cost: a :class:`~torchikkt.costs.SquaredFeatureCost` with linear, non-negative maps.
        problem: the constraints the corrected trajectories satisfy exactly.
        x: ``(D, T+1, n)`` noisy demos (``x[:, 0]`` is the start of each plan).
        y: ``(D, p)`` scenes.
        options: planner options (:class:`~torchikkt.plan.PlanOptions` or a mapping).
        fit_options: :class:`~torchikkt.kkt.FitOptions` (or a mapping of its keys) of the
            exact fits that give the ``"gls"`` and ``"ikkt"`` starts (without their
            warnings, feasibility and minimum checks: noisy demos, starting points); its
            ``tol`` is ``active_tol``.
        iterations: most Gauss-Newton steps.
        tol: stop when a step lowers the misfit by less than ``tol`` relative (the misfit's
            own noise is about ``(2 / dof)^½`` relative, far above the default).
        active_tol: activity tolerance of inequalities at the (exact) corrected trajectories
            (None: ``fit_options.tol``, default 1e-6).
        starts: candidate starting weights, each planned once; the lowest misfit wins:
            ``"gls"`` (:func:`~torchikkt.kkt.fit_gls`), ``"ikkt"`` (the exact fit of the
            noisy demos) and ``"uniform"`` (all parameters equal; also tried when no other
            start gives a plan that converges).
        flat_tol: a start whose reduced Hessian ``ZᵀWZ`` has a relative curvature
            (smallest over largest eigenvalue) at or below this is flat: it is replaced by
            itself plus ``blend`` times the uniform weights (then skipped if still flat).
        blend: the share of uniform weights added to a flat start.
        progress: called with a line per step (``None``: silent).

    Returns:
        :class:`CorrectedFit`.

    Raises:
        ConfigError: for a nonlinear or negative map, or an unknown start.
        FitError: when no start gives a converged plan.
        ShapeError: for demos that do not fit the problem.
    """
    t0 = time.perf_counter()
    fit_opts = FitOptions.resolve(fit_options, {"tol": active_tol}, where="fit_corrected")
    fit_opts.check_unbounded("fit_corrected")
    A_np, x, y = _checked_inputs(cost, problem, x, y, starts)
    corrector = _Corrector(
        cost,
        problem,
        x,
        y,
        dataclasses.replace(PlanOptions.coerce(options), warn=False),
        A_np,
        fit_opts.tol,
        progress or (lambda _line: None),
    )
    candidates = corrector.candidates(starts, fit_opts)
    m, start, rho, res, sens = corrector.curved_start(candidates, flat_tol, blend)
    rho, res, misfit, its, converged, history = corrector.gauss_newton(
        m, rho, res, sens, iterations, tol
    )
    cost.set_parameter_vector(torch.as_tensor(rho))
    with torch.no_grad():
        weights = cost.slot_weights().detach().clone()
    dof = max(x.shape[0] * (x.shape[1] - 1) * x.shape[2] - (len(rho) - 1), 1)
    return CorrectedFit(
        weights=weights,
        rho=torch.as_tensor(rho),
        x=res.x.detach().clone(),
        misfit=misfit,
        noise_scale=math.sqrt(misfit / dof) if math.isfinite(misfit) else math.nan,
        start=start,
        iterations=its,
        converged=converged,
        history=history,
        seconds=own_seconds(t0),
    )
