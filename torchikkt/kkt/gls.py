"""Inverse KKT with the KKT residual measured in trajectory space (feasible GLS).

The plain inverse KKT loss ``Σ_d ‖∇ₓf(x̂_d; w)‖²`` is biased when the demos are noisy: to first
order ``∇f(x̂) = ∇f(x) + H ε``, so ``E‖∇f(x̂; w)‖² = ‖∇f(x; w)‖² + σ² tr(H(w)ᵀ H(w))``, and the
noise term grows with the weights of high-curvature features (an acceleration term, whose
gradient is a 4th difference of the noisy trajectory), which the fit therefore shrinks (an
errors-in-variables bias). The Newton-step residual ``H⁻¹∇f(x̂) ≈ H⁻¹∇f(x) + ε`` carries noise
that does not depend on ``w`` to first order: it is generalized least squares with the
residual's covariance ``σ² H Hᵀ``, and the linearization of the trajectory misfit
``‖x*(w) - x̂‖²``.

**With constraints** the residual is the tangential part of the Newton step of the KKT
system. Let ``J = U S Vᵀ`` be the Jacobian of the demo's active constraints (values ``c``),
``Z`` an orthonormal basis of its null space (the tangent space) and
``W(w) = ∇²f + Σ_j λ_j(w) ∇²c_j`` the Hessian of the Lagrangian with the least-squares
multipliers ``λ(w) = -U S⁻¹ Vᵀ ∇f``. The Newton step ``(Δx, Δλ)`` of
``∇f + Jᵀλ = 0, c = 0`` splits into the normal part ``Δx_n = -V S⁻¹ Uᵀ c`` (fixed by the
data: it does not depend on ``w``) and the tangential part

.. math::

    Δx_t = -Z\\,(Z^\\top W Z)^{-1} Z^\\top \\big(∇f(\\hat x; w) + W Δx_n\\big).

At a noisy demo ``x̂ = x + ε`` of the true weights, ``Δx_n ≈ -V Vᵀ ε`` and
``Zᵀ(∇f + W Δx_n) ≈ ZᵀWZ Zᵀε`` to first order (``Zᵀ∇f(x̂)`` picks up ``ZᵀWε``, the
constraint curvature included, because ``∇f(x) = -J(x)ᵀλ``), so ``Δx_t ≈ -Z Zᵀ ε``: white
noise of covariance ``σ² I`` on the tangent space, whatever ``w``. :func:`fit_gls` minimizes

.. math::

    J(ρ) = \\sum_d \\big\\| (Z_d^\\top W_d Z_d)^{-1} Z_d^\\top \\big(G_d + [H_e Δx_{n,d}]_e
        + [∇^2 c_j Δx_{n,d}]_j L_d\\big) A ρ \\big\\|^2

over ``ρ ≥ 0`` for a :class:`~torchikkt.costs.SquaredFeatureCost` with linear weight maps
``w = Aρ``: ``G_d`` are the gradient columns (``∇f = G w``), ``H_e`` the Hessian of slot
``e`` and ``L_d = -U S⁻¹ Vᵀ G_d`` the multipliers' map (``λ = L w``), so the bracket is linear
in ``w``; ``W_d`` is frozen at the current estimate, the linear problem is solved exactly
by bounded least squares and the estimate is iterated to its fixed point. Without
constraints ``Z = I`` and ``Δx_n = 0``: the unconstrained estimator ``‖H⁻¹∇f‖²``.

No noise scale enters the estimate (the weights are scale free and the residual's
covariance is isotropic); it is estimated from the data and reported:
``noise_scale = (J / dof)^½`` from the residual and, where there are active constraints,
``constraint_noise_scale``, the RMS of ``S⁻¹Uᵀc = Vᵀε``. :mod:`torchikkt.experiments.noise`
(paper Sec. 6.3) compares it with the plain inverse KKT fit.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from scipy.optimize import lsq_linear
from torch.func import hessian as func_hessian
from torch.func import vmap

from .._clock import load_transforms, own_seconds
from ..costs.curvature import DemoDerivatives
from ..costs.squared import SquaredFeatureCost
from ..errors import ConfigError
from ..fit_options import FitOptions
from ..problem.problem import Problem
from ..problem.windows import window_index
from .exact import fit_linear
from .multipliers import ActiveSet, active_sets

__all__ = ["GLSResult", "fit_gls", "gls_objective"]


@dataclass
class GLSResult:
    """Result of :func:`fit_gls`.

    Attributes:
        weights: ``(E,)`` slot weights with ``Σ w = 1`` (written into the cost).
        rho: ``(Q,)`` map parameters.
        objective: ``J(ρ) = Σ_d ‖(ZᵀWZ)⁻¹Zᵀ(…)w‖²`` at the solution (scale free).
        iterations: reweighting steps of the winning start.
        start: ``"ikkt"`` or ``"uniform"``, the start whose fixed point won, or
            ``"ikkt-only"`` when the plain inverse KKT fit had the lowest ``J``.
        seconds: wall time.
        noise_scale: ``(J / dof)^½`` with ``dof`` the tangent dimensions of all demos less
            ``Q - 1``: the noise standard deviation the fit's residual implies (it is the
            tangential Newton step, ``≈ -Zᵀε``).
        constraint_noise_scale: the RMS of the normal noise components ``S⁻¹Uᵀc = Vᵀε`` read
            from the active constraints' values at the demos (``nan`` without any).
        tangent_dim: ``Σ_d (T n - rank J_d)``, the residual's size.
    """

    weights: torch.Tensor
    rho: torch.Tensor
    objective: float
    iterations: int
    start: str
    seconds: float
    noise_scale: float = math.nan
    constraint_noise_scale: float = math.nan
    tangent_dim: int = 0


def gls_objective(objective: DemoDerivatives, A: torch.Tensor, rho: torch.Tensor) -> float:
    """``Σ_d ‖H_d(w)⁻¹ ∇ₓf(x̂_d; w)‖²`` for ``w = A ρ`` (``inf`` where ``H_d`` is singular).

    The unconstrained objective; :attr:`GLSResult.objective` reports the constrained one.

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


def nonneg_lsq(a: np.ndarray, b: np.ndarray, tol: float = 1e-14):
    """``min ‖a x - b‖²`` over ``x ≥ 0`` by BVLS on the QR-compressed system.

    With more rows than columns, ``a = Q R`` (reduced) turns the problem into
    ``min ‖R x - Qᵀb‖²`` (the same minimizer; the objectives differ by a constant):
    BVLS then does its many small least-squares solves on a ``q × q`` matrix instead of
    ``N × q``. ``R`` has the singular values of ``a``, so nothing is squared (unlike the
    normal equations ``aᵀa``).

    BVLS's last step is an unconstrained least squares on the free variables, so a
    component it leaves at its bound can come out as ``-1e-14`` on one CPU and ``0`` on
    another (the order of the sums in the BLAS differs). ``x`` is projected onto ``x ≥ 0``
    at the end, so it is non-negative exactly on every machine; the projection moves it
    by that round-off only (``fun`` and ``cost`` are recomputed at the projected ``x``).

    Returns:
        scipy's ``OptimizeResult`` (``x`` the minimizer, ``≥ 0`` exactly).
    """
    if a.shape[0] > a.shape[1]:
        q, r = np.linalg.qr(a, mode="reduced")
        a, b = r, q.T @ b
    sol = lsq_linear(a, b, bounds=(0.0, np.inf), method="bvls", tol=tol, lsmr_tol=None)
    sol.x = np.maximum(sol.x, 0.0)
    sol.fun = a @ sol.x - b
    sol.cost = 0.5 * float(sol.fun @ sol.fun)
    return sol


def _nonneg_homogeneous_lsq(m: np.ndarray, pivot: int) -> np.ndarray:
    """``min ‖Mρ‖²`` over ``ρ ≥ 0`` with ``ρ_pivot = 1`` (bounded least squares, BVLS).

    The loss is homogeneous in ``ρ``, so fixing one positive parameter fixes the scale; the
    pivot's column moves to the right-hand side. BVLS works on ``M``'s QR factor
    (:func:`nonneg_lsq`; never on ``MᵀM``, which would square the condition number and lose
    the small singular values that identify the solution).
    """
    q = m.shape[1]
    free = [i for i in range(q) if i != pivot]
    cols = m[:, free]
    norms = np.linalg.norm(cols, axis=0)
    norms[norms == 0] = 1.0
    sol = nonneg_lsq(cols / norms, -m[:, pivot], tol=1e-15)
    rho = np.ones(q)
    rho[free] = sol.x / norms
    return rho


class ConstraintCurvature:
    """Second derivatives of the nonlinear constraint rows at fixed demos.

    Per nonlinear constraint term (affine ones have none) the per-window Hessians
    ``∇²c_{r,i}`` of every active step ``r`` and component ``i`` are computed once with
    ``torch.func``; :meth:`weighted` assembles ``Σ_j λ_j ∇²c_j`` and :meth:`apply` the
    columns ``∇²c_j v`` for the active rows of one demo.

    Args:
        problem: the problem (its equalities and inequalities).
        x: ``(D, T+1, n)`` demos.
        y: ``(D, p)`` scenes.
    """

    def __init__(self, problem: Problem, x: torch.Tensor, y: torch.Tensor) -> None:
        d_count, t1, n = x.shape
        self._n, self._full = n, t1 * n
        self._terms: dict[str, tuple[dict[int, int], torch.Tensor, torch.Tensor]] = {}
        x, y = x.detach().to(torch.float64), y.detach().to(torch.float64)
        for term in problem.equalities + problem.inequalities:
            if term.affine:
                continue
            steps = term.steps(t1 - 1)
            if steps.numel() == 0:
                continue
            index = window_index(steps, term.order)  # (R, K)
            pos = (index[:, :, None] * n + torch.arange(n)).reshape(index.shape[0], -1)

            def fn(xw, yy, tt, term=term):
                return term.window(xw, yy, tt).reshape(-1)

            load_transforms()
            per_window = vmap(func_hessian(fn), in_dims=(0, None, 0))
            with torch.no_grad():
                hess = vmap(per_window, in_dims=(0, 0, None))(x[:, index], y, steps.to(x))
            r, m = index.shape[0], hess.shape[2]
            kn = pos.shape[1]
            where = {int(s): k for k, s in enumerate(steps.tolist())}
            self._terms[term.name] = (where, pos, hess.reshape(d_count, r, m, kn, kn))

    def _rows(self, labels: list[tuple[str, int, int]]):
        """Per nonlinear term: (its rows among ``labels``, window rows, components)."""
        groups: dict[str, tuple[list[int], list[int], list[int]]] = {}
        for j, (name, step, comp) in enumerate(labels):
            if name in self._terms:
                g = groups.setdefault(name, ([], [], []))
                g[0].append(j)
                g[1].append(self._terms[name][0][step])
                g[2].append(comp)
        return groups

    def weighted(
        self, d: int, labels: list[tuple[str, int, int]], lam: torch.Tensor
    ) -> torch.Tensor:
        """``Σ_j λ_j ∇²c_j`` over the active rows ``labels`` of demo ``d``, ``(T n, T n)``."""
        out = lam.new_zeros(self._full, self._full)
        for name, (js, rs, cs) in self._rows(labels).items():
            _, pos, hess = self._terms[name]
            blocks = hess[d, rs, cs] * lam[js][:, None, None]  # (J, Kn, Kn)
            p = pos[rs]  # (J, Kn)
            kn = p.shape[1]
            out.index_put_(
                (p[:, :, None].expand(-1, -1, kn), p[:, None, :].expand(-1, kn, -1)),
                blocks,
                accumulate=True,
            )
        return out[self._n :, self._n :]

    def apply(self, d: int, labels: list[tuple[str, int, int]], v: torch.Tensor) -> torch.Tensor:
        """``[∇²c_j v]_j``, ``(T n, C)``, for the active rows ``labels`` of demo ``d``."""
        vfull = torch.cat([v.new_zeros(self._n), v])
        out = v.new_zeros(len(labels), self._full)
        for name, (js, rs, cs) in self._rows(labels).items():
            _, pos, hess = self._terms[name]
            p = pos[rs]
            prod = torch.einsum("jpq,jq->jp", hess[d, rs, cs], vfull[p])
            out[js] = out[js].scatter_add(1, p, prod)
        return out[:, self._n :].T


@dataclass
class _DemoSystem:
    """The constrained residual's pieces of one demo (see the module docstring).

    ``zb = Zᵀ(G + [H_e Δx_n] + [∇²c_j Δx_n] L) A``; ``lam_a = L A`` maps ``ρ`` to ``λ``.
    """

    z: torch.Tensor | None  # (T n, T n - r) tangent basis; None: unconstrained
    zb: torch.Tensor  # (T n - r, Q)
    lam_a: torch.Tensor  # (C, Q)
    labels: list[tuple[str, int, int]]


def _constraint_values(problem: Problem, x, y, sets: list[ActiveSet]) -> list[torch.Tensor]:
    """The values of each demo's active rows, in the order of its labels."""
    with torch.no_grad():
        cons = problem.evaluate_constraints(x, y, jacobian=False)
    table: dict[str, tuple[dict[int, int], torch.Tensor]] = {}
    for v in cons.equalities + cons.inequalities:
        table[v.term.name] = ({int(s): k for k, s in enumerate(v.steps.tolist())}, v.values)
    out = []
    for d, s in enumerate(sets):
        vals = [table[name][1][d, table[name][0][step], comp] for name, step, comp in s.labels]
        out.append(torch.stack(vals) if vals else x.new_zeros(0))
    return out


def _systems(
    objective: DemoDerivatives,
    problem: Problem,
    x: torch.Tensor,
    y: torch.Tensor,
    A: torch.Tensor,
    tol: float,
) -> tuple[list[_DemoSystem], ConstraintCurvature | None, float, int]:
    """Per demo :class:`_DemoSystem`, the constraint curvature, the normal-noise RMS and the
    total tangent dimension."""
    ga = torch.einsum("dae,eq->daq", objective.gradient_columns, A)
    if not problem.has_constraints:
        systems = [_DemoSystem(None, ga[d], ga.new_zeros(0, A.shape[1]), []) for d in range(len(x))]
        return systems, None, math.nan, objective.size * len(x)
    sets = active_sets(problem, x, y, tol)
    values = _constraint_values(problem, x, y, sets)
    curvature = ConstraintCurvature(problem, x, y)
    size = objective.size
    dx_n = x.new_zeros(len(x), size)
    bases: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor] | None] = []
    normal_sq, normal_dim = 0.0, 0
    for d, s in enumerate(sets):
        if s.size == 0:
            bases.append(None)
            continue
        v_full, sv, uh = torch.linalg.svd(s.jacobian.T, full_matrices=True)
        rank = int((sv > 1e-10 * sv.max()).sum()) if sv.numel() else 0
        v, u, sv = v_full[:, :rank], uh[:rank].T, sv[:rank]
        coeff = (u.T @ values[d]) / sv  # = Vᵀε to first order
        dx_n[d] = -(v @ coeff)
        normal_sq += float(coeff.pow(2).sum())
        normal_dim += rank
        bases.append((v_full[:, rank:], v, u, sv))
    hcols = objective.hessian_columns(dx_n)  # (D, T n, E)
    systems = []
    tangent = 0
    for d, s in enumerate(sets):
        g = objective.gradient_columns[d]
        basis = bases[d]
        if basis is None:  # no active row
            systems.append(_DemoSystem(None, ga[d], ga.new_zeros(0, A.shape[1]), []))
            tangent += size
            continue
        z, v, u, sv = basis
        lam = -(u @ ((v.T @ g) / sv[:, None]))  # (C, E): λ = L w
        b = g + hcols[d] + curvature.apply(d, s.labels, dx_n[d]) @ lam
        systems.append(_DemoSystem(z, z.T @ (b @ A), lam @ A, list(s.labels)))
        tangent += z.shape[1]
    rms = math.sqrt(normal_sq / normal_dim) if normal_dim else math.nan
    return systems, curvature, rms, tangent


def _residual_matrices(
    objective: DemoDerivatives,
    systems: list[_DemoSystem],
    curvature: ConstraintCurvature | None,
    A: torch.Tensor,
    rho: torch.Tensor,
) -> list[torch.Tensor]:
    """Per demo ``(ZᵀW(ρ)Z)⁻¹ Zᵀ B A``, ``(T n - r, Q)`` (raises ``RuntimeError`` when
    ``ZᵀWZ`` is singular)."""
    h = objective.hessians(A @ rho)
    out = []
    for d, sysd in enumerate(systems):
        w = h[d]
        if sysd.z is None:
            out.append(torch.linalg.solve(w, sysd.zb))
            continue
        if curvature is not None and sysd.labels:
            w = w + curvature.weighted(d, sysd.labels, sysd.lam_a @ rho)
        reduced = sysd.z.T @ w @ sysd.z
        out.append(torch.linalg.solve(0.5 * (reduced + reduced.T), sysd.zb))
    return out


def _objective(objective, systems, curvature, A, rho) -> float:
    try:
        mats = _residual_matrices(objective, systems, curvature, A, rho)
    except RuntimeError:
        return math.inf
    val = float(sum(float((m @ rho).pow(2).sum()) for m in mats))
    return val if math.isfinite(val) else math.inf


@dataclass
class _Reweighting:
    """The feasible-GLS objective ``J(ρ)`` of fixed demos and its fixed-point iteration."""

    objective: DemoDerivatives
    systems: list[_DemoSystem]
    curvature: ConstraintCurvature | None
    A_np: np.ndarray
    A: torch.Tensor

    def value(self, rho: np.ndarray) -> float:
        return _objective(
            self.objective, self.systems, self.curvature, self.A, torch.as_tensor(rho)
        )

    def fixed_point(self, rho: np.ndarray, iterations: int, tol: float):
        """Reweight from ``rho`` to the fixed point: ``(ρ, J(ρ), steps)``."""
        A_np = self.A_np
        rho = np.array(rho / max(float((A_np @ rho).sum()), 1e-300))  # a writable copy
        done = 0
        for _ in range(iterations):
            try:
                mats = _residual_matrices(
                    self.objective, self.systems, self.curvature, self.A, torch.as_tensor(rho)
                )
            except RuntimeError:
                break
            m = torch.cat(mats, dim=0).numpy()
            new = _nonneg_homogeneous_lsq(m, int(rho.argmax()))
            new = new / max(float((A_np @ new).sum()), 1e-300)
            moved = float(np.abs(new - rho).max()) / max(float(np.abs(new).max()), 1e-300)
            rho, done = new, done + 1
            if moved <= tol:
                break
        return rho, self.value(rho), done

    def best_start(self, ikkt: np.ndarray, iterations: int, tol: float):
        """The lowest ``J`` of the fixed points from the inverse KKT fit ``ikkt`` and from
        uniform parameters, and of ``ikkt`` itself: ``(ρ, J, steps, start name)``."""
        # the inverse KKT fit itself is the fallback when both fixed points are degenerate
        rho_k = ikkt / max(float((self.A_np @ ikkt).sum()), 1e-300)
        best = (rho_k, self.value(rho_k), 0, "ikkt-only")
        for name, rho0 in (("ikkt", ikkt), ("uniform", np.ones_like(ikkt))):
            rho, j_val, its = self.fixed_point(rho0, iterations, tol)
            if j_val < best[1] or not math.isfinite(best[1]):
                best = (rho, j_val, its, name)
        return best


def fit_gls(
    cost: SquaredFeatureCost,
    problem: Problem,
    x: torch.Tensor,
    y: torch.Tensor | None = None,
    *,
    options: FitOptions | Mapping[str, Any] | None = None,
    iterations: int = 30,
    hessian: str = "exact",
    tol: float = 1e-10,
    active_tol: float | None = None,
    warn: bool | None = None,
) -> GLSResult:
    """Inverse KKT with the KKT residual measured as a Newton step (feasible GLS); in place.

    Unconstrained, the residual ``r_d = ∇ₓf(x̂_d; w)`` of a noisy demo has covariance
    ``σ² H_d H_dᵀ`` to first order, so the generalized least-squares loss is
    ``Σ_d ‖H_d⁻¹ ∇ₓf(x̂_d; w)‖²``. With constraints the residual is the tangential part of
    the KKT Newton step (the module docstring derives it): the projected Lagrangian Hessian
    ``ZᵀWZ`` replaces ``H`` and the gradient is corrected by the curvature along the normal
    step that puts the demo back on its active constraints. With ``W`` evaluated at the
    current estimate it is a least-squares problem in ``ρ ≥ 0`` (the same as ``w ≥ 0`` for
    direct and shared maps), solved exactly by bounded least squares with the scale fixed by
    the largest parameter (then ``Σ w = 1``); the estimate is iterated to its fixed point
    (feasible GLS). Two starts are iterated, the exact inverse KKT fit and uniform
    parameters; of the two fixed points and the inverse KKT fit itself the one with the
    lowest ``J(ρ)`` wins.

    Args:
        cost: a :class:`~torchikkt.costs.SquaredFeatureCost` with linear maps (in place).
        problem: the problem: all equalities and the inequalities with ``|g| ≤ active_tol``
            at a demo are its active constraints.
        x: ``(D, T+1, n)`` demos.
        y: ``(D, p)`` scenes.
        options: :class:`~torchikkt.kkt.FitOptions` (or a mapping of its keys) of the exact
            fit that gives the first start; its ``tol`` is the activity tolerance here too
            (``active_tol``), and the demos' feasibility and minimum checks are off (noisy
            demos are the input).
        iterations: most reweighting steps per start.
        hessian: ``"exact"`` or ``"gauss_newton"`` Hessians of the cost.
        tol: stop when no parameter moves by more than ``tol`` times the largest one.
        active_tol: activity tolerance of inequalities (for noisy demos a few times the
            noise's effect on ``g``; equalities are always active); None: ``options.tol``
            (default 1e-6).
        warn: let the inner exact fit (the first start) issue its warnings (False where
            the result is only a starting point, as in :func:`~torchikkt.kkt.fit_corrected`);
            None: ``options.warn`` (default True).

    Returns:
        :class:`GLSResult`.

    Raises:
        ConfigError: for a nonlinear map or a map with negative entries.
    """
    start_time = time.perf_counter()
    opts = FitOptions.resolve(options, {"tol": active_tol, "warn": warn}, where="fit_gls")
    opts.check_unbounded("fit_gls")
    active_tol = opts.tol
    if not cost.linear:
        raise ConfigError("fit_gls needs linear weight maps")
    if not np.all(cost.weight_matrix().toarray() >= 0):
        raise ConfigError("fit_gls needs weight maps with non-negative matrices A")
    y = x.new_zeros(x.shape[0], 0) if y is None else y
    x, y = x.detach().to(torch.float64), y.detach().to(torch.float64)
    problem.check_inputs(x, y)
    objective = DemoDerivatives(cost, x, y, hessian=hessian)
    A_np = cost.weight_matrix().toarray()
    A = torch.as_tensor(A_np)
    systems, curvature, normal_rms, tangent = _systems(objective, problem, x, y, A, active_tol)
    gls = _Reweighting(objective, systems, curvature, A_np, A)
    # noisy demos are the input: no feasibility check
    fit_linear(
        cost, problem, x, y, options=opts.replace(check_minima=False, check_feasibility=False)
    )
    ikkt = np.maximum(cost.parameter_vector().numpy(), 0.0)
    rho, j_val, its, name = gls.best_start(ikkt, iterations, tol)
    cost.set_parameter_vector(torch.as_tensor(rho))
    with torch.no_grad():
        weights = cost.slot_weights().detach().clone()
    dof = max(tangent - (len(rho) - 1), 1)
    return GLSResult(
        weights=weights,
        rho=torch.as_tensor(rho),
        objective=j_val,
        iterations=its,
        start=name,
        seconds=own_seconds(start_time),
        noise_scale=math.sqrt(j_val / dof) if math.isfinite(j_val) else math.nan,
        constraint_noise_scale=normal_rms,
        tangent_dim=tangent,
    )
