"""The exact fit of linear weight maps: a sparse convex QP solved by PIQP.

With ``w = A ρ`` and ``∇ₓf⁽ᵈ⁾ = G_d w`` the inverse KKT problem is

.. math::

    \\min_{\\rho, \\lambda}\\; \\sum_d \\| G_d A \\rho + \\tilde J_{c,d}^\\top \\lambda_d \\|^2
    \\quad\\text{s.t.}\\quad A\\rho \\ge 0,\\; \\mathbf 1^\\top A \\rho = 1

Minimizing over each free ``λ_d`` first gives the paper's ``ρᵀ Aᵀ Λ A ρ`` with the
projected ``Λ``; keeping ``λ_d`` as variables keeps every matrix sparse
(``G_d`` columns touch one window each; ``J̃c`` rows too) and lets ``λ ≥ 0``
on active inequalities be plain bounds (``nonneg=True``). ``method="projected"``
builds the dense ``Λ`` instead (a reference for small problems).

Sparsity (Sec. 3.2): ``sparsity="l2"`` subtracts ``γ wᵀw`` from the loss;
``sparsity="lp"`` replaces ``Σw = 1`` by ``Σ w^p = 1`` (solved as the scale-free
ratio ``wᵀΛw / ‖w‖_p²``). Both are concave-convex and are solved by a sequence
of convex QPs that linearize the concave part (DCA), each solved exactly.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
import torch
from qpsolvers import Problem as QPProblem
from qpsolvers import solve_problem
from typing_extensions import Unpack

from ..costs.curvature import gauss_newton_hessians
from ..costs.squared import SquaredFeatureCost
from ..errors import ConfigError, DegenerateFeaturesError, PoorFitWarning, QPSolveError
from ..fit_options import FitOptions, LinearKeywords
from ..problem.problem import Problem
from .identifiability import minimum_norm_optimum
from .minima import check_isolated_minima
from .multipliers import ActiveSet, Projector, active_sets
from .result import FitResult, fit_result  # FitResult: re-exported (old place)
from .weight_bounds import WeightBounds, flat_cost_advice, normalization_rows, weight_bounds


def fit_linear(
    cost: SquaredFeatureCost,
    problem: Problem,
    x: torch.Tensor,
    y: torch.Tensor | None = None,
    *,
    options: FitOptions | Mapping[str, Any] | None = None,
    **keywords: Unpack[LinearKeywords],
) -> FitResult:
    """Fit the linear weight maps of ``cost`` to demos exactly (the cost is updated in place).

    Every option is a field of :class:`~torchikkt.kkt.FitOptions` (its defaults are the
    defaults here); a keyword given (not None) overrides the same field of ``options``.

    The keywords (:class:`~torchikkt.fit_options.LinearKeywords`) are ``tol``, ``nonneg``,
    ``method``, ``sparsity``, ``gamma``, ``p``, ``dca_iterations``, ``relevance``, ``eps``,
    ``check_minima``, ``min_weight``, ``fixed_weights``, ``normalize``,
    ``check_feasibility``, ``feasibility_tol`` and ``warn``, the fields of
    :class:`~torchikkt.kkt.FitOptions` (documented there): the activity tolerance,
    ``λ ≥ 0`` on active inequalities, ``"joint"`` (sparse, λ as variables) or
    ``"projected"`` (dense Λ), the sparsity variant (``"l2"``: subtract ``gamma wᵀw``;
    ``"lp"``: ``Σ w^p = 1``) and its iterations, the relevance threshold, PIQP's tolerance,
    the isolated-minimum check (``FitResult.curvature``,
    :class:`~torchikkt.errors.FlatCostWarning`), weight floors and fixed weights (exact
    bounds and equalities in the QP, :mod:`torchikkt.kkt.weight_bounds`), the features
    whose weights sum to one (default all: ``Σ w = 1``), the demos'
    feasibility check (False is the explicit opt-out for noisy demos) and the fit's
    warnings.

    Args:
        cost: a :class:`SquaredFeatureCost` with linear maps only.
        problem: the constraints (its features are not used: the cost's are).
        x: ``(D, T+1, n)`` demos.
        y: ``(D, p)`` scenes.
        options: :class:`~torchikkt.kkt.FitOptions` (or a mapping of its keys).
        **keywords: fields of :class:`~torchikkt.kkt.FitOptions` (see above).

    Returns:
        :class:`FitResult`.

    Raises:
        QPSolveError: when PIQP fails or the solution does not pass its checks.
        NonFiniteError: NaN / inf in the demos.
        ConstraintViolationError: a demo violates a constraint (see ``check_feasibility``).
        DegenerateFeaturesError: when all feature gradients vanish on all demos.
        ConfigError: for a nonlinear map, a bad option or a keyword of the L-BFGS fit.
    """
    start = time.perf_counter()
    if not cost.linear:
        raise ConfigError("fit_linear needs linear weight maps; use fit() for Gaussian maps")
    allowed = FitOptions.SHARED + FitOptions.LINEAR
    opts = FitOptions.resolve(options, keywords, allowed, "fit_linear")
    return fit_linear_with(cost, problem, x, y, opts, start)


def fit_linear_with(
    cost: SquaredFeatureCost,
    problem: Problem,
    x: torch.Tensor,
    y: torch.Tensor | None,
    opts: FitOptions,
    start: float | None = None,
) -> FitResult:
    """:func:`fit_linear` with its options as one :class:`~torchikkt.kkt.FitOptions`
    (``start``: the ``time.perf_counter()`` the fit's time counts from; None: now)."""
    start = time.perf_counter() if start is None else start
    if not cost.linear:
        raise ConfigError("fit_linear needs linear weight maps; use fit() for Gaussian maps")
    if opts.method == "projected" and opts.nonneg:
        raise ConfigError("nonneg=True needs method='joint' (multipliers are variables there)")
    y = x.new_zeros(x.shape[0], 0) if y is None else y
    x, y = x.to(torch.float64), y.to(torch.float64)
    problem.check_cost(cost)
    problem.check_demos(
        x, y, check_feasibility=opts.check_feasibility, feasibility_tol=opts.feasibility_tol
    )
    A = cost.weight_matrix().tocsc()
    jacobians: list = []
    gs = cost.gradient_matrices(x, y, jacobians=jacobians)
    if all(abs(g).max() == 0 for g in gs if g.nnz) or all(g.nnz == 0 for g in gs):
        raise DegenerateFeaturesError(
            "all feature gradients are zero on all demos: the demos are stationary for every "
            "weight; check the features (e.g. targets equal to the demos everywhere)"
        )
    sets: list[ActiveSet | None] = (
        list(active_sets(problem, x, y, opts.tol))
        if problem.has_constraints
        else [None] * x.shape[0]
    )
    norm = normalization_rows(cost, opts)  # before the bounds: they are in Σ w = 1 units
    bounds = weight_bounds(cost, opts)
    qp = _InverseQP.build(gs, A, sets, opts, bounds, norm)
    sol, z, polished = qp.solve(np.zeros(qp.n_var), opts.eps)
    if opts.sparsity is not None:
        sol, z, polished = qp.sparsity_iterations(sol, z, polished, opts)
    checks = qp.check(sol, opts.eps)
    # Weights the demos do not identify: the minimum-norm ones among the optimal (canonical,
    # so the same demos give the same weights on every machine; not for the DCA variants,
    # whose objective is not the QP's).
    canon = (
        minimum_norm_optimum(qp.M, qp.A_s, qp.Aeq, z, qp.lb, qp.q_count, w_floor=qp.w_floor)
        if opts.sparsity is None
        else None
    )
    if canon is not None:
        z = canon.z
    if qp.lb is not None:
        # multipliers bounded below by 0 (scaled lb is 0 there): exactly >= 0 on any machine
        z = np.where(qp.lb > -1e30, np.maximum(z, qp.lb), z)
    z = z / qp.col
    rho = z[: qp.q_count].copy()
    if A.nnz == 0 or A.data.min() >= 0:
        # Weights the polish pinned at their bound come out as ±1e-31: with a non-negative
        # A, round-off below the bound is snapped to it so that every reported w is ≥ 0.
        rho[(rho < 0) & (rho >= -1e-9 * max(float(np.abs(rho).max()), 1e-300))] = 0.0
    if bounds is not None:
        rho = bounds.snap(A, rho)  # floors and fixed weights exact, not to round-off
    w = A @ rho
    residuals, lams = _demo_residuals(gs, w, z, sets, qp.q_count, opts.method)
    if opts.warn:
        _warn_if_poor(gs, w, residuals)
    curvature: list[float] = []
    if opts.check_minima:
        sizes_e = [j.index.shape[0] for j in jacobians]
        w_t = torch.as_tensor(np.asarray(w, dtype=float))
        hessians = gauss_newton_hessians(jacobians, list(torch.split(w_t, sizes_e)))
        cons = [s.jacobian.numpy() if s is not None and s.size else None for s in sets]
        curvature = check_isolated_minima(
            hessians, cons, warn=opts.warn, advice=flat_cost_advice(cost, w, opts.relevance)
        )
    return fit_result(
        cost,
        problem,
        rho,
        torch.stack(residuals),
        lams,
        [s.labels if s is not None else [] for s in sets],
        "optimal",
        opts.relevance,
        start,
        opts.method,
        checks,
        polished,
        curvature=curvature,
        free_directions=None if canon is None else canon.weight_directions,
        implied=[s.implied if s is not None else [] for s in sets],
    )


@dataclass
class _InverseQP:
    """The inverse KKT QP of :func:`fit_linear` in scaled variables ``z_s = z * col``:
    ``min ½ zᵀ P z + q_linᵀ z`` s.t. ``-A_s ρ ≤ -w_floor``, ``Aeq z = beq`` (``1ᵀ A_s ρ = 1``
    and the fixed weights' rows), ``z ≥ lb``."""

    M: sp.csc_matrix  # stacked per-demo blocks (the residual is M z)
    A_s: sp.csc_matrix  # the weight matrix in scaled variables
    col: np.ndarray  # column scale of M
    P: sp.csc_matrix
    lb: np.ndarray | None
    G: sp.csc_matrix
    Aeq: sp.csc_matrix
    q_count: int
    n_var: int
    beq: np.ndarray  # the right-hand sides of Aeq
    w_floor: np.ndarray | None  # floors of w (None: 0)

    @classmethod
    def build(
        cls,
        gs,
        A,
        sets: list[ActiveSet | None],
        opts: FitOptions,
        bounds: WeightBounds | None = None,
        norm: np.ndarray | None = None,
    ) -> _InverseQP:
        q_count = A.shape[1]
        ga = [sp.csc_matrix(g @ A) for g in gs]
        sizes = [s.size if s is not None else 0 for s in sets]
        blocks = []
        if opts.method == "projected":
            for d, m in enumerate(ga):
                dense_m = m.toarray()
                s = sets[d]
                if s is not None and sizes[d]:
                    proj = Projector(s.jacobian, context=f"demo {d}: ", warn=opts.warn)
                    b = proj.basis.numpy()
                    dense_m = dense_m - b @ (b.T @ dense_m)
                blocks.append(sp.csc_matrix(dense_m))
            n_var = q_count
        else:
            n_var = q_count + sum(sizes)
            offset = q_count
            for d, m in enumerate(ga):
                parts = [m, sp.csc_matrix((m.shape[0], offset - q_count))]
                s = sets[d]
                if s is not None and sizes[d]:
                    parts.append(sp.csc_matrix(s.jacobian.T.numpy()))
                parts.append(sp.csc_matrix((m.shape[0], n_var - offset - sizes[d])))
                blocks.append(sp.hstack(parts, format="csc"))
                offset += sizes[d]
        M = sp.vstack(blocks, format="csc")
        # Column equilibration: solve for z_s = z * col, so every variable's curvature is
        # O(1). Gradient magnitudes differ by orders between features (and from the
        # multipliers' columns), and PIQP's tolerances are absolute: unscaled, the weights of
        # weakly curved features are found only to the tolerance's square root.
        # w = A ρ = A_s ρ_s is unchanged.
        col = _column_scale(M)
        M = (M @ sp.diags(1.0 / col)).tocsc()
        A_s = (A @ sp.diags(1.0 / col[:q_count])).tocsc()
        lb = _multiplier_bounds(sets, q_count, n_var, col) if opts.nonneg else None
        pad = sp.csc_matrix((A.shape[0], n_var - q_count))
        # the normalization row: Σ w = 1, or the sum over the features opts.normalize names
        ones_a = np.asarray(A_s.sum(axis=0) if norm is None else norm @ A_s).ravel()
        Aeq = sp.csc_matrix(np.concatenate([ones_a, np.zeros(n_var - q_count)])[None, :])
        beq = np.ones(1)
        if bounds is not None:
            a_f, b_f = bounds.equalities(A_s)
            a_f = sp.hstack([a_f, sp.csc_matrix((a_f.shape[0], n_var - q_count))])
            Aeq, beq = sp.vstack([Aeq, a_f], format="csc"), np.concatenate([beq, b_f])
        return cls(
            M=M,
            A_s=A_s,
            col=col,
            P=2.0 * (M.T @ M).tocsc(),
            lb=lb,
            G=sp.hstack([-A_s, pad], format="csc"),
            Aeq=Aeq,
            q_count=q_count,
            n_var=n_var,
            beq=beq,
            w_floor=None if bounds is None else bounds.floor,
        )

    def solve(self, q_lin: np.ndarray, eps: float):
        """PIQP's solution and the polished ``z`` (and whether the polish refined it)."""
        h = np.zeros(self.G.shape[0]) if self.w_floor is None else -self.w_floor
        qp = QPProblem(self.P, q_lin, self.G, h, self.Aeq, self.beq, self.lb, None)
        sol = solve_problem(
            qp,
            solver="piqp",
            eps_abs=eps,
            eps_rel=eps,
            eps_duality_gap_abs=eps,
            eps_duality_gap_rel=eps,
            check_duality_gap=True,
            max_iter=500,
            backend="sparse",
        )
        if not sol.found or sol.x is None:
            status = sol.extras["info"].status if sol.extras.get("info") is not None else "?"
            raise QPSolveError(
                f"PIQP did not solve the inverse KKT QP ({self.n_var} variables): {status}; "
                f"check for features that are zero on every demo or contradictory constraints"
            )
        z_pol = _polish(self, q_lin, sol)
        return sol, (z_pol if z_pol is not None else sol.x), z_pol is not None

    def sparsity_iterations(self, sol, z: np.ndarray, polished: bool, opts: FitOptions):
        """The sparsity variants by DCA: convex QPs that linearize the concave part."""
        q_count, n_var, p = self.q_count, self.n_var, opts.p
        for _ in range(opts.dca_iterations):
            w = np.maximum(self.A_s @ z[:q_count], 0.0)
            if opts.sparsity == "l2":
                grad_r = 2.0 * opts.gamma * w
            else:
                norm = np.sum(w**p) ** (1.0 / p)
                ratio = float(z @ (self.P @ z)) / 2.0 / max(norm**2, 1e-300)
                grad_r = ratio * 2.0 * norm ** (2.0 - p) * w ** (p - 1.0)
            q_lin = np.concatenate([-(self.A_s.T @ grad_r), np.zeros(n_var - q_count)])
            sol, new, polished = self.solve(q_lin, opts.eps)
            moved = np.abs(new - z).max()
            z = new
            if moved < 1e-12:
                break
        return sol, z, polished

    def check(self, sol, eps: float) -> tuple[float, float, float]:
        """Primal and dual residual and duality gap of ``sol`` (raises if they fail)."""
        primal = float(sol.primal_residual())
        dual = float(sol.dual_residual())
        gap = float(sol.duality_gap())
        scale = max(1.0, float(np.abs(self.P).max()))
        if primal > 1e3 * eps or dual > 1e3 * eps * scale:
            raise QPSolveError(
                f"the inverse KKT QP solution fails its checks: primal residual {primal:.2e}, "
                f"dual residual {dual:.2e} (tolerance {1e3 * eps:.1e}); the problem may be "
                f"badly scaled: rescale the features"
            )
        return primal, dual, gap


def _multiplier_bounds(sets, q_count: int, n_var: int, col: np.ndarray) -> np.ndarray | None:
    """Lower bounds 0 on the (scaled) multipliers of active inequalities (None: none)."""
    lb = np.full(n_var, -1e30)
    k = q_count
    for s in sets:
        if s is not None and s.size:
            lb[k : k + s.size] = np.where(s.inequality.numpy(), 0.0, -1e30)
            k += s.size
    if not (lb > -1e30).any():
        return None
    return np.where(lb > -1e30, lb * col, lb)


def _demo_residuals(gs, w, z, sets, q_count: int, method: str):
    """Per-demo residual and multipliers from the least-squares elimination (or the QP's λ)."""
    residuals, lams = [], []
    k = q_count
    for d, g in enumerate(gs):
        grad = torch.as_tensor(g @ w)
        s = sets[d]
        if s is None or s.size == 0:
            residuals.append(grad.pow(2).sum())
            lams.append(torch.zeros(0, dtype=torch.float64))
            continue
        if method == "joint":
            lam = torch.tensor(z[k : k + s.size])
            k += s.size
        else:
            lam = Projector(s.jacobian).multipliers(grad)
        r = grad + s.jacobian.T @ lam
        residuals.append(r.pow(2).sum())
        lams.append(lam)
    return residuals, lams


POOR_FIT_RATIO = 0.1
"""Above this cancellation ratio (see :class:`PoorFitWarning`) the fit warns."""


def _warn_if_poor(gs, w: np.ndarray, residuals: list[torch.Tensor]) -> None:
    import warnings

    bound = 0.0
    for g in gs:
        norms = np.sqrt(np.asarray(g.multiply(g).sum(axis=0), dtype=float).ravel())
        bound += float(np.abs(w) @ norms) ** 2
    if bound <= 0.0:
        return
    ratio = math.sqrt(float(sum(float(r) for r in residuals)) / bound)
    if ratio > POOR_FIT_RATIO:
        warnings.warn(
            f"the fit is optimal for its QP, but the demos are far from stationary for any "
            f"weights of these features: the KKT residual is {ratio:.0%} of the weighted "
            f"feature gradients (exact demos give ~0%, pure noise ~50%); check for noisy demos "
            f"(fit_gls), a missing feature or wrong constraints",
            PoorFitWarning,
            stacklevel=4,  # _warn_if_poor, fit_linear_with, fit_linear, the caller
        )


def _column_scale(M: sp.csc_matrix) -> np.ndarray:
    """Euclidean column norms of ``M`` (1 for columns that vanish or are negligibly small)."""
    col = np.sqrt(np.asarray(M.multiply(M).sum(axis=0), dtype=float).ravel())
    top = float(col.max()) if col.size else 0.0
    return np.where(col > 1e-12 * top, col, 1.0) if top > 0 else np.ones_like(col)


def _polish(qp: _InverseQP, q_lin, sol, iterations: int = 6):
    r"""Refine an interior-point solution on its active set to machine precision.

    Candidate sets of weights at their floor ``w_i = f_i`` (0 without ``min_weight``), and
    of multipliers at their bound,
    are read off the PIQP solution (by complementarity, by size, and the empty
    set); for each, the equality-constrained least
    squares that remains is solved through the sparse augmented system

    .. math::

        \begin{bmatrix} -I & \sqrt2 M & 0 \\ \sqrt2 M^\top & \delta I & C^\top \\
        0 & C & 0 \end{bmatrix}
        \begin{bmatrix} p \\ z \\ \nu \end{bmatrix} =
        \begin{bmatrix} 0 \\ -q + \delta z_k \\ e \end{bmatrix}

    (no normal equations, so the conditioning is not squared) with a few
    proximal iterations, which converge even when the solution is not unique.
    The best feasible refined point is returned, or ``None`` when none is
    feasible and at least as good as PIQP's.
    """
    M, A, Aeq, lb, q_count = qp.M, qp.A_s, qp.Aeq, qp.lb, qp.q_count
    z0 = sol.x
    w = A @ z0[:q_count]
    # the weights above their floors (the floors are 0 without min_weight: w itself)
    above = w if qp.w_floor is None else w - qp.w_floor
    dual = np.maximum(np.asarray(sol.z, dtype=float), 0.0)
    w_scale = max(float(np.abs(w).max()), 1e-300)
    d_scale = max(float(dual.max()) if dual.size else 0.0, 1e-300)
    candidates = [
        # complementarity: the larger of (scaled) weight and dual decides
        (np.maximum(above, 0.0) / w_scale < dual / d_scale, "comp"),
        # small weights only
        (above < 1e-7 * w_scale, "small"),
        # nothing at its bound
        (np.zeros(len(w), dtype=bool), "none"),
    ]
    fixed_sets = {
        "comp": np.zeros(0, dtype=int),
        "small": np.zeros(0, dtype=int),
        "none": np.zeros(0, dtype=int),
    }
    if lb is not None:
        bound = lb > -1e30
        zb = -np.minimum(np.asarray(sol.z_box, dtype=float), 0.0)
        lam = z0 - np.where(bound, lb, 0.0)
        l_scale = max(float(np.abs(lam[bound]).max()) if bound.any() else 0.0, 1e-300)
        b_scale = max(float(zb[bound].max()) if bound.any() else 0.0, 1e-300)
        fixed_sets["comp"] = np.nonzero(bound & (np.maximum(lam, 0.0) / l_scale < zb / b_scale))[0]
        fixed_sets["small"] = np.nonzero(bound & (lam < 1e-7 * l_scale))[0]

    def objective(v):
        mv = M @ v
        return float(mv @ mv) + float(q_lin @ v)

    best, best_obj, seen = None, objective(z0) + 1e-14 * max(1.0, abs(objective(z0))), set()
    for mask, kind in candidates:
        active_w, fixed = np.nonzero(mask)[0], fixed_sets[kind]
        key = (tuple(active_w), tuple(fixed))
        if key in seen:
            continue
        seen.add(key)
        # A primal active-set step: weights (multipliers) that the refined point pushes below
        # their bound join the active set and the system is solved again. Without it a
        # non-unique optimum is often left a hair (1e-11) outside the feasible set.
        for _ in range(4):
            solved = _solve_on_active(qp, q_lin, z0, active_w, fixed, iterations)
            if solved is None:
                break
            z, nu = solved
            w_new = A @ z[:q_count]
            above_new = w_new if qp.w_floor is None else w_new - qp.w_floor
            low_w = np.nonzero(above_new < -1e-12 * max(float(np.abs(w_new).max()), 1.0))[0]
            low_b = (
                np.nonzero((lb > -1e30) & (z < lb - 1e-12))[0]
                if lb is not None
                else np.zeros(0, dtype=int)
            )
            if not len(low_w) and not len(low_b):
                if objective(z) <= best_obj:
                    best, best_obj = z, objective(z)
                    # KKT certificate: ∇f = -Cᵀν, so the bounds' multipliers are -ν[k:] (k
                    # the equality rows); all of them >= 0 make this feasible point the QP's
                    # optimum: stop here.
                    k = Aeq.shape[0]
                    if nu.size <= k or nu[k:].max() <= 1e-9 * max(1.0, float(np.abs(nu).max())):
                        return best
                break
            active_w = np.union1d(active_w, low_w)
            fixed = np.union1d(fixed, low_b)
    return best


def _solve_on_active(qp: _InverseQP, q_lin, z0, active_w, fixed, iterations):
    """The equality-constrained least squares of one active set (see :func:`_polish`).

    Returns:
        ``(z, ν)``, the refined point and the multipliers of the rows ``[Aeq z = beq (Σw = 1,
        the fixed weights), w_i = f_i for active_w, z_j = lb_j for fixed]``, or ``None`` when
        the system cannot be solved.
    """
    from scipy.sparse.linalg import splu

    M, A, lb, q_count = qp.M, qp.A_s, qp.lb, qp.q_count
    n_var = len(z0)
    C_parts = [qp.Aeq]
    e_parts = [qp.beq]
    if len(active_w):
        C_parts.append(sp.hstack([A[active_w], sp.csc_matrix((len(active_w), n_var - q_count))]))
        floor = np.zeros(len(active_w)) if qp.w_floor is None else qp.w_floor[active_w]
        e_parts.append(floor)
    if len(fixed):
        C_parts.append(
            sp.csc_matrix(
                (np.ones(len(fixed)), (np.arange(len(fixed)), fixed)), shape=(len(fixed), n_var)
            )
        )
        e_parts.append(lb[fixed] if lb is not None else np.zeros(len(fixed)))
    C = sp.vstack(C_parts, format="csc")
    e = np.concatenate(e_parts)
    # Dependent rows (a shared weight is zero on all its steps at once, say) are fine: the
    # multiplier block is regularized by -eps I and the multipliers are iterated (proximal
    # method of multipliers), which converges to the exact constrained solution.
    m_rows, c_rows = M.shape[0], C.shape[0]
    scale = max(float(abs(M).max()) ** 2, 1e-300)
    delta = 1e-12 * scale
    eps = 1e-12
    r2 = np.sqrt(2.0)
    K = sp.bmat(
        [
            [-sp.identity(m_rows), r2 * M, None],
            [r2 * M.T, delta * sp.identity(n_var), C.T],
            [None, C, -eps * sp.identity(c_rows)],
        ],
        format="csc",
    )
    try:
        lu = splu(K, permc_spec="MMD_AT_PLUS_A")
    except RuntimeError:
        return None
    z, nu = z0.copy(), np.zeros(c_rows)
    for _ in range(iterations):
        rhs = np.concatenate([np.zeros(m_rows), -q_lin + delta * z, e - eps * nu])
        sol_k = lu.solve(rhs)
        if not np.all(np.isfinite(sol_k)):
            return None
        z, nu = sol_k[m_rows : m_rows + n_var], sol_k[m_rows + n_var :]
    if np.abs(C @ z - e).max() > 1e-12:
        return None
    return z, nu
