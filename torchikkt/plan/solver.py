"""The forward problem: constrained trajectory optimization by augmented Lagrangian.

.. math::

    \\min_{x_{1:T}} f(x, y) \\quad \\text{s.t.}\\quad h(x, y) = 0,\\; g(x, y) \\le 0

:func:`plan` minimizes, per scene, the augmented Lagrangian (Nocedal & Wright 2006, Sec. 17.4;
Toussaint 2017)

.. math::

    L_A(x) = f + \\sum (λ_h h + \\tfrac{μ}{2} h^2)
             + \\sum \\tfrac{1}{2μ}(\\max(0, λ_g + μ g)^2 - λ_g^2)

with a Gauss-Newton inner loop (``H = 2 Jᵀ diag(w) J + μ J_cᵀ J_c`` over the equality rows and
the inequality rows with ``λ_g + μ g > 0``, assembled and factorized in block-banded form, see
:mod:`torchikkt.plan.banded`; by default plus the second derivatives of nonlinear terms, see
``PlanOptions.second_order``), Levenberg-Marquardt damping and an Armijo backtracking line
search. After each inner solve ``λ_h ← λ_h + μ h`` and ``λ_g ← max(0, λ_g + μ g)``; ``μ`` grows
when the violation did not drop enough. Costs without :meth:`~torchikkt.costs.Cost.residuals`
use autograd: the gradient and the exact Hessian from Hessian-vector products (dense for small
problems, column-compressed to a band otherwise).

After each outer iteration a *KKT polish* may run (once the violation is small or the active
set stopped changing): Newton's method on the KKT conditions of the equalities plus a working
set of inequality rows (those with ``λ_g > 0``). Each step solves the KKT system through the
banded Cholesky factor of ``H + ρ A_Wᵀ A_W`` and the small dense Schur complement, keeping
``λ_g ≥ 0`` by a bound-constrained dual QP, so rows that should leave the working set leave in
one step (a sparse LU of the whole KKT matrix is the fallback for indefinite ``H`` or many
rows); inactive rows that become violated join it (primal-dual active set). The polish is
accepted only if all KKT conditions hold: stationarity and violation within tolerance,
``λ_g ≥ 0`` on the working set and ``g ≤ tol`` elsewhere (whose multipliers are then exactly
0). It gives machine-precision ``x`` and multipliers; otherwise the AL iterations continue.

All scenes of a batch are solved together; each keeps its own ``μ``, damping and multipliers
and is frozen once it has converged (or stalled).
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg
import scipy.optimize
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch
from torch.func import hessian, vmap

from ..costs.base import Cost, Residual
from ..costs.squared import SquaredFeatureCost
from ..errors import ConfigError, IKKTError, ShapeError
from ..problem.problem import Problem
from ..problem.terms import Acceleration, Linear, StateTarget, Term, TermValue, Velocity
from ..problem.windows import WindowJacobian, window_index
from .banded import BACKENDS, BlockBandedMatrix, lapack_band_to_scipy

__all__ = [
    "PlanNotConvergedError",
    "PlanNotConvergedWarning",
    "PlanOptions",
    "PlanResult",
    "STATUSES",
    "kkt_residuals",
    "plan",
]

STATUSES = ("converged", "max_iterations", "stalled")
"""Possible values of :attr:`PlanResult.status` entries."""

_LINEAR_WINDOWS = {Linear.window, StateTarget.window, Velocity.window, Acceleration.window}


class PlanNotConvergedWarning(UserWarning):
    """:func:`plan` stopped before reaching its tolerances on some scene."""


class PlanNotConvergedError(IKKTError, RuntimeError):
    """Planning did not converge where a converged plan was required."""


# ------------------------------------------------------------------------------------------
# options and result
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PlanOptions:
    """Options of :func:`plan`.

    Attributes:
        tol_stationarity: stop when ``‖∇ₓ L(x, λ)‖∞`` is at most this ...
        tol_violation: ... and ``max(|h|, max(g, 0))`` is at most this.
        max_outer: most augmented-Lagrangian (multiplier update) iterations.
        max_inner: most Gauss-Newton steps per outer iteration.
        max_iterations: most Gauss-Newton (and polish Newton) steps per scene in all.
        mu_init: initial penalty ``μ`` (with ``mu_relative``, in units of the ratio of the
            mean diagonal of the cost's Gauss-Newton matrix to the mean squared norm of the
            constraint gradients at the initial guess, which makes it scale-free). The
            default 10 is within 1.7x of the best value on smooth problems (``bench plan``:
            1e3 is best there) and on contact-rich robot tasks (0.1-10 are best; 1e3 takes
            4.6x longer on the door task).
        mu_relative: scale ``mu_init`` as described there.
        mu_factor: factor by which ``μ`` grows.
        mu_max: largest ``μ`` (relative like ``mu_init``).
        violation_decrease: ``μ`` grows unless the violation dropped below this fraction of
            its previous value.
        inner_tol_init: initial inner tolerance on ``‖∇ L_A‖∞`` (tightened by
            ``inner_tol_factor`` per outer iteration, down to ``tol_stationarity``).
        inner_tol_factor: see ``inner_tol_init``.
        inner_rtol: the inner loop also stops once ``‖∇ L_A‖∞`` dropped by this factor from
            its value at the start of the outer iteration.
        damping_init: initial Levenberg-Marquardt damping, relative to the mean diagonal of
            the Gauss-Newton matrix.
        damping_min: smallest relative damping.
        damping_max: largest relative damping (beyond it the inner loop of a scene stops).
        damping_increase: factor on a failed step (indefinite matrix, failed line search or
            a step size below 0.1).
        damping_decrease: factor on a full step.
        armijo: sufficient-decrease constant of the backtracking line search.
        backtrack: step-size factor of the line search.
        max_backtracks: most step halvings per line search.
        polish: run the KKT polish (needed for machine-precision multipliers).
        polish_start: try the polish once the violation is at most this (or the active set
            did not change in an outer iteration).
        polish_iterations: most Newton steps per polish.
        polish_active_tol: inequality rows with ``λ > 0`` after the multiplier update, or
            with ``g > -polish_active_tol``, start the polish in the working set.
        polish_active_set_changes: most working-set corrections (rows joining because they
            became violated, or leaving with a negative multiplier) per polish.
        second_order: add the second derivatives of nonlinear terms to the inner
            Gauss-Newton matrix: ``Σ (λ + μ c) ∇²c`` of nonlinear constraints and
            ``2 w φ ∇²φ`` of nonlinear features of a
            :class:`~torchikkt.costs.SquaredFeatureCost` (Newton on the AL function, with
            Levenberg-Marquardt damping where that is indefinite). Affine terms have none, so
            for them this is plain Gauss-Newton; off: pure Gauss-Newton everywhere, which
            converges slowly on large-residual or strongly curved problems.
        exact_polish_hessian: use second derivatives of nonlinear features (of a
            :class:`~torchikkt.costs.SquaredFeatureCost`) and constraints in the polish.
        general_hessian: for costs without residuals: ``"dense"`` (exact Hessian from
            ``T n`` Hessian-vector products), ``"banded"`` (exact if the cost couples states
            at most ``cost_order`` steps apart; ``(2 k + 1) n`` products) or ``"auto"``
            (dense up to ``T n = 1500``).
        cost_order: block bandwidth of a general cost's Hessian for ``"banded"`` (``None``:
            the largest window order of the problem).
        backend: banded solver (``"auto"``, ``"scipy"``, ``"torch"`` or ``"dense"``).
        stall_outer: a scene is "stalled" after this many outer iterations without progress
            at the largest ``μ`` or largest damping.
        warn: emit :class:`PlanNotConvergedWarning` when a scene did not converge.
    """

    tol_stationarity: float = 1e-9
    tol_violation: float = 1e-10
    max_outer: int = 60
    max_inner: int = 50
    max_iterations: int = 1000
    mu_init: float = 10.0
    mu_relative: bool = True
    mu_factor: float = 10.0
    mu_max: float = 1e9
    violation_decrease: float = 0.25
    inner_tol_init: float = 1e-3
    inner_tol_factor: float = 0.1
    inner_rtol: float = 1e-3
    damping_init: float = 1e-9
    damping_min: float = 1e-12
    damping_max: float = 1e8
    damping_increase: float = 10.0
    damping_decrease: float = 0.3
    armijo: float = 1e-4
    backtrack: float = 0.5
    max_backtracks: int = 30
    polish: bool = True
    polish_start: float = 1e-2
    polish_iterations: int = 30
    polish_active_tol: float = 0.0
    polish_active_set_changes: int = 20
    second_order: bool = True
    exact_polish_hessian: bool = True
    general_hessian: str = "auto"
    cost_order: int | None = None
    backend: str = "auto"
    stall_outer: int = 6
    warn: bool = True

    def __post_init__(self) -> None:
        positive = (
            "tol_stationarity",
            "tol_violation",
            "mu_init",
            "mu_max",
            "damping_init",
            "damping_min",
            "damping_max",
            "inner_tol_init",
            "polish_start",
        )
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0):
                raise ConfigError(f"plan option {name} must be a positive number, got {v!r}")
        counts = (
            "max_outer",
            "max_inner",
            "max_iterations",
            "max_backtracks",
            "stall_outer",
        )
        for name in counts:
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
                raise ConfigError(f"plan option {name} must be an int ≥ 1, got {v!r}")
        for name in ("polish_iterations", "polish_active_set_changes"):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 0):
                raise ConfigError(f"plan option {name} must be an int ≥ 0, got {v!r}")
        for name, lo, hi in (
            ("violation_decrease", 0.0, 1.0),
            ("inner_tol_factor", 0.0, 1.0),
            ("inner_rtol", 0.0, 1.0),
            ("armijo", 0.0, 0.5),
            ("backtrack", 0.0, 1.0),
            ("damping_decrease", 0.0, 1.0),
        ):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and lo < v < hi):
                raise ConfigError(f"plan option {name} must lie in ({lo}, {hi}), got {v!r}")
        if not (self.mu_factor > 1 and self.damping_increase > 1):
            raise ConfigError("plan options mu_factor and damping_increase must be > 1")
        if self.polish_active_tol < 0:
            raise ConfigError("plan option polish_active_tol must be ≥ 0")
        if self.general_hessian not in ("auto", "dense", "banded"):
            raise ConfigError(
                f"plan option general_hessian must be 'auto', 'dense' or 'banded', got "
                f"{self.general_hessian!r}"
            )
        if self.cost_order is not None and not (
            isinstance(self.cost_order, int) and self.cost_order >= 0
        ):
            raise ConfigError(
                f"plan option cost_order must be an int ≥ 0 or None, got {self.cost_order!r}"
            )
        if self.backend not in BACKENDS:
            raise ConfigError(
                f"plan option backend must be one of {BACKENDS}, got {self.backend!r}"
            )

    @classmethod
    def from_dict(cls, options: Mapping[str, Any] | None) -> PlanOptions:
        """Options from a mapping (e.g. a config file section).

        Raises:
            ConfigError: for unknown keys (the message lists the known ones) or bad values.
        """
        if options is None:
            return cls()
        if not isinstance(options, Mapping):
            raise ConfigError(f"plan options must be a mapping, got {type(options).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise ConfigError(f"unknown plan options {unknown}; known options: {sorted(known)}")
        values = dict(options)
        for f in dataclasses.fields(cls):
            if (
                f.name in values
                and isinstance(f.default, float)
                and isinstance(values[f.name], int)
                and not isinstance(values[f.name], bool)
            ):
                values[f.name] = float(values[f.name])
        return cls(**values)

    @classmethod
    def coerce(cls, options: PlanOptions | Mapping[str, Any] | None) -> PlanOptions:
        """``options`` itself, :meth:`from_dict` of a mapping, or the defaults for ``None``."""
        return options if isinstance(options, PlanOptions) else cls.from_dict(options)

    def to_dict(self) -> dict[str, Any]:
        """The options as a plain dict (``from_dict`` reads it back)."""
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class PlanResult:
    """The result of :func:`plan` for a batch of ``B`` scenes.

    Attributes:
        x: ``(B, T+1, n)`` planned trajectories (``x[:, 0]`` is the given start).
        multipliers: constraint name -> ``(B, R, m)`` Lagrange multipliers: ``λ_h`` for
            equalities, ``λ_g ≥ 0`` for inequalities (exactly 0 on inactive rows), such that
            ``∇f + J_hᵀ λ_h + J_gᵀ λ_g ≈ 0``.
        status: one of :data:`STATUSES` per scene.
        converged: ``(B,)`` bool, ``status == "converged"``.
        iterations: ``(B,)`` Gauss-Newton (and polish Newton) steps taken per scene.
        history: one dict per outer iteration with lists over scenes of ``objective``,
            ``violation``, ``stationarity`` and ``mu`` (and the ``outer`` index, and
            ``polished``: the scenes whose KKT polish succeeded in it).
        objective: ``(B,)`` cost ``f(x, y)``.
        stationarity: ``(B,)`` ``‖∇ₓ L‖∞`` at ``(x, multipliers)``.
        violation: ``(B,)`` ``max(|h|, max(g, 0))``.
    """

    x: torch.Tensor
    multipliers: dict[str, torch.Tensor]
    status: tuple[str, ...]
    converged: torch.Tensor
    iterations: torch.Tensor
    history: list[dict[str, Any]] = field(repr=False)
    objective: torch.Tensor
    stationarity: torch.Tensor
    violation: torch.Tensor

    @property
    def all_converged(self) -> bool:
        """Whether every scene converged."""
        return bool(self.converged.all())


# ------------------------------------------------------------------------------------------
# evaluation of cost and constraints
# ------------------------------------------------------------------------------------------


@dataclass
class _Eval:
    f: torch.Tensor  # (B,)
    eq: list[TermValue]
    ineq: list[TermValue]
    grad_f: torch.Tensor | None = None  # (B, T, n)
    hess_f: BlockBandedMatrix | None = None


def _jac(tv: TermValue) -> WindowJacobian:
    """``tv.jacobian`` of an evaluation with derivatives (which always has one)."""
    assert tv.jacobian is not None
    return tv.jacobian


def _is_linear_term(term: Term) -> bool:
    return type(term).window in _LINEAR_WINDOWS


def _window_hessian(
    term: Term,
    x: torch.Tensor,
    y: torch.Tensor,
    weights: torch.Tensor,
    keep: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``Σ_i ω_{r,i} ∇² term_i`` per window: ``(B, R, K, n, K, n)`` and the index ``(R, K)``.

    ``keep (R,)`` (bool) restricts it to some of the term's steps (``weights`` are given for
    all of them); the returned blocks and index are those of the kept steps.
    """
    steps = term.steps(x.shape[1] - 1).to(x.device)
    if keep is not None:
        steps, weights = steps[keep], weights[:, keep]
    index = window_index(steps, term.order)
    windows = x[:, index]
    t = steps.to(x.dtype)

    def scalar(xw, yy, tt, ww):
        return (term.window(xw, yy, tt).reshape(-1) * ww).sum()

    hess = vmap(vmap(hessian(scalar), in_dims=(0, None, 0, 0)), in_dims=(0, 0, None, 0))(
        windows, y, t, weights
    )
    return hess, index


_CURVATURE_RTOL = 1e-12
"""Windows whose weight is below this fraction of the cost's largest weight skip their
second-order Hessian terms (``Σ w φ ∇²φ``; a Hessian approximation of relative size below
1e-12, while the objective and its gradient stay exact, so the solution does not move)."""


class _TermCache:
    """Evaluates one term; affine terms reuse their constant Jacobian and per-scene offset."""

    def __init__(self, term: Term, x: torch.Tensor, y: torch.Tensor) -> None:
        self.term = term
        self.linear = _is_linear_term(term)
        self.y = y
        if self.linear:
            zero = torch.zeros_like(x)
            tv = term.evaluate(zero, y)
            self.steps = tv.steps
            self.offset = tv.values  # value at x = 0, (B_all, R, m)
            assert tv.jacobian is not None  # evaluate(jacobian=True) always returns one
            self.jac = tv.jacobian.values[:1].clone()  # (1, R, m, K, n), constant
            self.index = tv.jacobian.index
            self.horizon = tv.jacobian.horizon

    def evaluate(self, x: torch.Tensor, scenes: torch.Tensor, jacobian: bool) -> TermValue:
        if not self.linear:
            tv = self.term.evaluate(x, self.y[scenes], jacobian=jacobian)
            if tv.values.dtype != x.dtype:  # a user function promoted the dtype
                jac = tv.jacobian
                if jac is not None:
                    jac = dataclasses.replace(jac, values=jac.values.to(x.dtype))
                tv = TermValue(tv.term, tv.steps, tv.values.to(x.dtype), jac)
            return tv
        b = x.shape[0]
        if self.jac.shape[1] == 0:
            values = self.offset[scenes]
        else:
            values = torch.einsum("rmkn,brkn->brm", self.jac[0], x[:, self.index])
            values = values + self.offset[scenes]
        jac = None
        if jacobian:
            jac = WindowJacobian(self.jac.expand(b, *self.jac.shape[1:]), self.index, self.horizon)
        return TermValue(self.term, self.steps, values, jac)


class _Model:
    """Cost and constraints of one planning call over a batch of scenes ``y``.

    All evaluations take the indices ``scenes`` of the scenes that ``x`` belongs to.
    """

    def __init__(
        self, cost: Cost, problem: Problem, opts: PlanOptions, x: torch.Tensor, y: torch.Tensor
    ) -> None:
        self.cost = cost
        self.problem = problem
        self.opts = opts
        self.y = y
        self.horizon = x.shape[1] - 1
        self.n = x.shape[2]
        self.backend = opts.backend
        with torch.no_grad():
            blocks = cost.residuals(x[:1], y[:1])
            self.eq = [_TermCache(t, x, y) for t in problem.equalities]
            self.ineq = [_TermCache(t, x, y) for t in problem.inequalities]
            # squared-feature costs whose residuals we can evaluate ourselves (fast path)
            self.squared = (
                isinstance(cost, SquaredFeatureCost)
                and type(cost).residuals is SquaredFeatureCost.residuals
                and type(cost).forward is SquaredFeatureCost.forward
            )
            if self.squared:
                assert isinstance(cost, SquaredFeatureCost)  # checked just above
                # Features whose weights are all zero add nothing to f, ∇f or ∇²f: skip them
                # (learned costs keep many candidate features at exactly zero weight).
                pairs = [
                    (t, w.detach().to(x))
                    for t, w in zip(cost.features, cost.feature_weights())
                    if bool((w != 0).any())
                ]
                self.feature_terms = [t for t, _ in pairs]
                self.features = [_TermCache(t, x, y) for t, _ in pairs]
                self.weights = [w for _, w in pairs]
                top = max((float(w.abs().max()) for w in self.weights), default=0.0)
                self.curvature_floor = _CURVATURE_RTOL * top
        self.residual = blocks is not None
        orders = [t.order for t in problem.equalities + problem.inequalities]
        if self.residual:
            assert blocks is not None  # self.residual says so
            orders += [blk.jacobian.values.shape[3] - 1 for blk in blocks]
            self.cost_order = max(orders) if orders else 0
        else:
            mode = opts.general_hessian
            if mode == "auto":
                mode = "dense" if self.horizon * self.n <= 1500 else "banded"
            if mode == "dense":
                self.cost_order = self.horizon - 1
            else:
                base = max([t.order for t in problem.terms] + [0])
                self.cost_order = base if opts.cost_order is None else opts.cost_order
            orders.append(self.cost_order)
        self.order = min(max(orders), self.horizon - 1)
        self.curvature_features = self.squared

    def all_scenes(self) -> torch.Tensor:
        return torch.arange(self.y.shape[0], device=self.y.device)

    def penalty_scale(self, x: torch.Tensor) -> torch.Tensor:
        """Mean cost curvature over mean squared constraint-gradient norm, per scene ``(B,)``."""
        ev = self.evaluate(x, self.all_scenes(), derivatives=True)
        assert ev.hess_f is not None  # derivatives=True
        s_f = ev.hess_f.diagonal().abs().mean(1)
        rows = [
            _jac(v).values.pow(2).sum((3, 4)).flatten(1)
            for v in ev.eq + ev.ineq
            if v.values.shape[1] > 0
        ]
        s_c = torch.cat(rows, 1).mean(1) if rows else torch.ones_like(s_f)
        ratio = s_f / s_c
        return torch.where(torch.isfinite(ratio) & (ratio > 0), ratio, torch.ones_like(ratio))

    # --- values ---------------------------------------------------------------------------

    def objective(self, x: torch.Tensor, scenes: torch.Tensor) -> torch.Tensor:
        """``f(x, y)`` of the given scenes ``(B,)``."""
        with torch.no_grad():
            if self.squared:
                f = x.new_zeros(x.shape[0])
                for fc, w in zip(self.features, self.weights):
                    vals = fc.evaluate(x, scenes, jacobian=False).values
                    f = f + (vals.pow(2).sum(-1) * w).sum(-1)
                return f
            return self.cost(x, self.y[scenes]).detach().to(x.dtype)

    def evaluate(
        self, x: torch.Tensor, scenes: torch.Tensor, *, derivatives: bool, curvature: bool = False
    ) -> _Eval:
        """Cost, constraints and (optionally) cost gradient, GN/exact Hessian and Jacobians."""
        with torch.no_grad():
            eq = [c.evaluate(x, scenes, derivatives) for c in self.eq]
            ineq = [c.evaluate(x, scenes, derivatives) for c in self.ineq]
        if not derivatives:
            return _Eval(self.objective(x, scenes), eq, ineq)
        if self.residual:
            f, grad, hess = self._residual_parts(x, scenes, curvature)
        else:
            f, grad, hess = self._general_parts(x, self.y[scenes])
        return _Eval(f, eq, ineq, grad, hess)

    def _residual_blocks(self, x, scenes):
        if not self.squared:
            return self.cost.residuals(x, self.y[scenes])
        out = []
        for fc, w in zip(self.features, self.weights):
            tv = fc.evaluate(x, scenes, jacobian=True)
            out.append(Residual(tv.values, tv.jacobian, w))
        return out

    def _zeros_band(self, x: torch.Tensor) -> BlockBandedMatrix:
        return BlockBandedMatrix.zeros(
            x.shape[0], self.horizon, self.n, self.order, dtype=x.dtype, device=x.device
        )

    def _residual_parts(self, x, scenes, curvature):
        with torch.no_grad():
            blocks = self._residual_blocks(x, scenes)
            b = x.shape[0]
            f = x.new_zeros(b)
            grad = x.new_zeros(b, self.horizon, self.n)
            hess = self._zeros_band(x)
            for i, blk in enumerate(blocks):
                w = blk.weights.to(x)
                w = w.expand(b, -1) if w.ndim == 1 else w
                f = f + (blk.values.pow(2).sum(-1) * w).sum(-1)
                grad = grad + blk.jacobian.rmatvec(2.0 * w[..., None] * blk.values)
                hess.add_gram(blk.jacobian, 2.0 * w)
                if curvature and self.curvature_features:
                    term = self.feature_terms[i]
                    keep = (w.abs() > self.curvature_floor).any(0)  # (R,)
                    if not _is_linear_term(term) and bool(keep.any()):
                        h, index = _window_hessian(
                            term,
                            x,
                            self.y[scenes],
                            2.0 * w[..., None] * blk.values,
                            None if bool(keep.all()) else keep,
                        )
                        hess.add_window_blocks(h, index)
        return f, grad, hess

    def _general_parts(self, x, y):
        b, horizon, n = x.shape[0], self.horizon, self.n
        k = self.cost_order
        colors = min(2 * k + 1, horizon)
        with torch.enable_grad():
            free = x[:, 1:].detach().clone().requires_grad_(True)
            full = torch.cat([x[:, :1].detach(), free], dim=1)
            fval = self.cost(full, y)
            if fval.shape != (b,):
                raise ShapeError(f"the cost must return shape ({b},), got {tuple(fval.shape)}")
            (grad,) = torch.autograd.grad(fval.sum(), free, create_graph=True)
            probes = x.new_zeros(colors, n, b, horizon, n)
            s = torch.arange(horizon, device=x.device)
            for q in range(n):
                probes[s % colors, q, :, s, q] = 1.0
            probes = probes.reshape(colors * n, b, horizon, n)
            try:
                (hv,) = torch.autograd.grad(
                    grad, free, grad_outputs=probes, retain_graph=True, is_grads_batched=True
                )
            except RuntimeError:
                hv = torch.stack(
                    [
                        torch.autograd.grad(grad, free, grad_outputs=v, retain_graph=True)[0]
                        for v in probes
                    ]
                )
        hv = hv.detach().reshape(colors, n, b, horizon, n)
        order = self.order
        ss = torch.arange(horizon, device=x.device)[:, None]
        dd = torch.arange(order + 1, device=x.device)[None, :]
        col = ss - dd
        color = col % colors
        gathered = hv[color, :, :, ss.expand_as(col), :]  # (T, K, n_q, B, n_p)
        data = gathered.permute(3, 0, 1, 4, 2).contiguous()
        valid = (col >= 0) & (dd <= k)
        data = data * valid.to(data)[None, :, :, None, None]
        diag = data[:, :, 0]
        data[:, :, 0] = 0.5 * (diag + diag.transpose(-1, -2))
        dtype = x.dtype
        return fval.detach().to(dtype), grad.detach().to(dtype), BlockBandedMatrix(data.to(dtype))


# ------------------------------------------------------------------------------------------
# augmented Lagrangian pieces
# ------------------------------------------------------------------------------------------


def _bmax(values: list[torch.Tensor], b: int, like: torch.Tensor) -> torch.Tensor:
    parts = [v.reshape(b, -1) for v in values if v.numel() > 0]
    if not parts:
        return like.new_zeros(b)
    return torch.cat(parts, dim=1).amax(dim=1)


def _violation(ev: _Eval) -> torch.Tensor:
    b = ev.f.shape[0]
    return _bmax(
        [v.values.abs() for v in ev.eq] + [v.values.clamp(min=0) for v in ev.ineq], b, ev.f
    )


def _al_merit(ev: _Eval, lam_h, lam_g, mu) -> torch.Tensor:
    m = mu[:, None, None]
    out = ev.f.clone()
    for v, lam in zip(ev.eq, lam_h):
        out = out + (lam * v.values + 0.5 * m * v.values.pow(2)).flatten(1).sum(1)
    for v, lam in zip(ev.ineq, lam_g):
        shifted = (lam + m * v.values).clamp(min=0)
        out = out + ((shifted.pow(2) - lam.pow(2)) / (2.0 * m)).flatten(1).sum(1)
    return out


def _al_multipliers(ev: _Eval, lam_h, lam_g, mu):
    """First-order multiplier estimates ``λ_h + μ h`` and ``max(0, λ_g + μ g)``."""
    m = mu[:, None, None]
    new_h = [lam + m * v.values for v, lam in zip(ev.eq, lam_h)]
    new_g = [(lam + m * v.values).clamp(min=0) for v, lam in zip(ev.ineq, lam_g)]
    return new_h, new_g


def _lagrangian_gradient(ev: _Eval, nu_h, nu_g) -> torch.Tensor:
    assert ev.grad_f is not None  # an evaluation with derivatives
    grad = ev.grad_f.clone()
    for v, nu in zip(ev.eq + ev.ineq, list(nu_h) + list(nu_g)):
        if v.values.shape[1] > 0:
            grad = grad + _jac(v).rmatvec(nu)
    return grad


def _select(items, idx):
    return [t[idx] for t in items]


def _sub_eval(ev: _Eval, idx) -> _Eval:
    def sub_tv(tv: TermValue) -> TermValue:
        jac = tv.jacobian
        if jac is not None:
            jac = dataclasses.replace(jac, values=jac.values[idx])
        return TermValue(tv.term, tv.steps, tv.values[idx], jac)

    return _Eval(
        ev.f[idx],
        [sub_tv(v) for v in ev.eq],
        [sub_tv(v) for v in ev.ineq],
        None if ev.grad_f is None else ev.grad_f[idx],
        None if ev.hess_f is None else ev.hess_f.select(idx),
    )


# ------------------------------------------------------------------------------------------
# KKT linear algebra of the polish
# ------------------------------------------------------------------------------------------

_SCHUR_MAX_ROWS = 400
"""Most constraint rows for which the polish uses the dense Schur complement."""


def _dense_rows(jac: WindowJacobian, b: int, mask: np.ndarray | None) -> np.ndarray:
    """Rows of a window Jacobian of scene ``b`` as a dense ``(rows, T n)`` array."""
    vals = jac.values[b].detach().cpu().numpy()  # (R, m, K, n)
    idx = jac.index.cpu().numpy()  # (R, K)
    r, m, k, n = vals.shape
    rows = vals.reshape(r * m, k, n)
    ridx = np.repeat(idx, m, axis=0)
    if mask is not None:
        rows, ridx = rows[mask], ridx[mask]
    out = np.zeros((rows.shape[0], jac.horizon + 1, n), dtype=np.float64)
    np.add.at(out, (np.arange(rows.shape[0])[:, None], ridx), rows)
    return out[:, 1:].reshape(rows.shape[0], -1)


def _sparse_rows(jac: WindowJacobian, b: int, mask: np.ndarray | None) -> sp.csr_matrix:
    rows = jac.to_scipy(b)
    return rows if mask is None else rows[np.nonzero(mask)[0]]


def _dual_qp(schur: np.ndarray, r: np.ndarray, nu_old: np.ndarray, bounded: np.ndarray):
    """``min ½ νᵀ(S + εI)ν - (r + ε ν_old)ᵀν`` s.t. ``ν ≥ 0`` on ``bounded`` rows.

    The proximal term ``ε‖ν - ν_old‖²/2`` makes dependent constraint rows harmless without
    moving the fixed point. Bound-constrained rows are solved exactly by BVLS on the Cholesky
    factor, then the free rows are re-solved for full precision.
    """
    m = schur.shape[0]
    eps = 1e-12 * max(float(np.trace(schur)) / m, 1e-300)
    mat = schur + eps * np.eye(m)
    q = r + eps * nu_old
    try:
        chol = scipy.linalg.cho_factor(mat, lower=False, check_finite=False)
    except np.linalg.LinAlgError:
        return None
    nu = scipy.linalg.cho_solve(chol, q, check_finite=False)
    if not bounded.any() or bool((nu[bounded] >= 0).all()):
        return nu
    upper = np.triu(chol[0])
    b = scipy.linalg.solve_triangular(upper, q, trans="T", lower=False, check_finite=False)
    lb = np.where(bounded, 0.0, -np.inf)
    res = scipy.optimize.lsq_linear(upper, b, bounds=(lb, np.inf), method="bvls", tol=1e-15)
    nu = np.where(bounded, np.maximum(res.x, 0.0), res.x)
    free = ~bounded | (nu > 0)
    if free.any():
        sub = mat[np.ix_(free, free)]
        try:
            refined = scipy.linalg.solve(sub, q[free], assume_a="pos", check_finite=False)
        except (np.linalg.LinAlgError, ValueError):
            refined = None
        if refined is not None and bool((refined[bounded[free]] >= 0).all()):
            nu = np.zeros(m)
            nu[free] = refined
    nu[bounded & ~free] = 0.0
    return nu


def _band_add_rank_one(ab: np.ndarray, a: np.ndarray, scale: float) -> None:
    """``ab += scale · a aᵀ`` in LAPACK lower band storage, in place (``a`` sparse in fact)."""
    idx = np.nonzero(a)[0]
    p, q = np.meshgrid(idx, idx, indexing="ij")
    keep = p >= q
    p, q = p[keep], q[keep]
    np.add.at(ab, (p - q, q), scale * a[p] * a[q])


def _schur_solve(ab, blocks, b, grad_f, c, nu_old, bounded, rho, rounds=10):
    """KKT step by the banded Cholesky of ``Ĥ`` and the dense Schur complement ``A Ĥ⁻¹ Aᵀ``.

    ``ab`` and ``grad_f`` carry ``ρ A_Wᵀ A_W`` and ``ρ A_Wᵀ c_W`` of the working set ``W``
    (which leaves the solution unchanged and conditions ``Ĥ``). Inequality rows keep
    ``ν ≥ 0`` (a small dual QP); rows it releases are taken out of ``W`` (a rank-one
    downdate of the band each) and the step is recomputed, so the returned step is the
    exact equality-constrained step of the final working set.

    Returns:
        ``(dx, ν_new)`` (released rows have ``ν = 0``) or ``None`` (``Ĥ`` not positive
        definite, or a failed solve).
    """
    ab = ab.astype(np.float64, copy=True)
    grad_f = grad_f.copy()
    m = c.shape[0]
    amat = (
        np.concatenate([_dense_rows(jac, b, mask) for jac, mask in blocks])
        if m
        else np.zeros((0, ab.shape[1]))
    )
    work = np.ones(m, dtype=bool)
    nu_full = np.zeros(m)
    for _ in range(rounds):
        try:
            chol = scipy.linalg.cholesky_banded(ab, lower=True, check_finite=False)
        except np.linalg.LinAlgError:
            return None
        u = scipy.linalg.cho_solve_banded((chol, True), grad_f, check_finite=False)
        if not work.any():
            return -u, np.zeros(m)
        aw = amat[work]
        y = scipy.linalg.cho_solve_banded((chol, True), aw.T, check_finite=False)
        schur = aw @ y
        schur = 0.5 * (schur + schur.T)
        nu = _dual_qp(schur, c[work] - aw @ u, nu_old[work], bounded[work])
        if nu is None:
            return None
        released = bounded[work] & (nu == 0)
        if not released.any():
            dx = -(u + y @ nu)
            nu_full[:] = 0.0
            nu_full[work] = nu
            if not (np.all(np.isfinite(dx)) and np.all(np.isfinite(nu_full))):
                return None
            return dx, nu_full
        for i in np.nonzero(work)[0][released]:
            _band_add_rank_one(ab, amat[i], -rho)
            grad_f -= rho * c[i] * amat[i]
            work[i] = False
    return None


def _sparse_kkt_solve(ab, blocks, b, grad_l, c, nu_old):
    """KKT step by a sparse LU factorization of ``[H Aᵀ; A -εI]`` (any symmetric ``H``).

    Returns:
        ``(dx, ν_new)`` or ``None``.
    """
    hmat = lapack_band_to_scipy(ab.astype(np.float64, copy=False))
    n_x, m = hmat.shape[0], c.shape[0]
    amat = (
        sp.vstack([_sparse_rows(jac, b, mask) for jac, mask in blocks], format="csr")
        if blocks
        else sp.csr_matrix((0, n_x))
    )
    scale = max(float(np.abs(hmat.diagonal()).mean()), 1e-300)
    row_sq = float(amat.multiply(amat).sum()) / max(m, 1)
    for eps in (1e-12 * row_sq / scale, 1e-8 * row_sq / scale):
        kkt = sp.bmat([[hmat, amat.T], [amat, -eps * sp.identity(m)]], format="csc")
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error")
                sol = spla.splu(kkt).solve(np.concatenate([-grad_l, -c]))
        except (RuntimeError, Warning):
            continue
        if np.all(np.isfinite(sol)):
            return sol[:n_x], nu_old + sol[n_x:]
    return None


# ------------------------------------------------------------------------------------------
# the planner
# ------------------------------------------------------------------------------------------


class _State:
    """Per-scene state of the AL iterations (all tensors over the batch ``B``)."""

    def __init__(self, x, lam_h, lam_g, opts: PlanOptions):
        b = x.shape[0]
        like = x.new_zeros(b)
        self.x = x
        self.lam_h = lam_h
        self.lam_g = lam_g
        self.mu = like + opts.mu_init
        self.mu_max = like + opts.mu_max
        self.damping = like + opts.damping_init
        self.omega = like + max(opts.inner_tol_init, opts.tol_stationarity)
        self.iterations = torch.zeros(b, dtype=torch.long, device=x.device)
        self.done = torch.zeros(b, dtype=torch.bool, device=x.device)
        self.stalled = torch.zeros(b, dtype=torch.bool, device=x.device)
        self.stall_count = torch.zeros(b, dtype=torch.long, device=x.device)
        self.inner_stuck = torch.zeros(b, dtype=torch.bool, device=x.device)
        self.prev_violation = like + math.inf
        self.prev_stationarity = like + math.inf
        self.prev_active: list[torch.Tensor] | None = None
        self.objective = like.clone()
        self.violation = like + math.inf
        self.stationarity = like + math.inf


class _Planner:
    def __init__(self, model: _Model, y: torch.Tensor, opts: PlanOptions) -> None:
        self.model = model
        self.y = y
        self.opts = opts

    # --- inner loop -------------------------------------------------------------------

    def inner(self, st: _State, scenes: torch.Tensor) -> None:
        """Minimize the AL function for the given scenes (indices), in place on ``st``."""
        opts, model = self.opts, self.model
        x = st.x[scenes]
        lam_h, lam_g = _select(st.lam_h, scenes), _select(st.lam_g, scenes)
        mu, damping, omega = st.mu[scenes], st.damping[scenes].clone(), st.omega[scenes]
        iters = st.iterations[scenes].clone()
        b = x.shape[0]
        running = torch.ones(b, dtype=torch.bool, device=x.device)
        stuck = torch.zeros(b, dtype=torch.bool, device=x.device)
        ev_all = model.evaluate(x, scenes, derivatives=True, curvature=opts.second_order)
        merit = _al_merit(ev_all, lam_h, lam_g, mu)
        g0 = torch.zeros_like(merit)
        first = True
        for _ in range(opts.max_inner):
            cur = torch.nonzero(running).flatten()
            if cur.numel() == 0:
                break
            ev = _sub_eval(ev_all, cur) if cur.numel() < b else ev_all
            lh, lg, m_c = _select(lam_h, cur), _select(lam_g, cur), mu[cur]
            nu_h, nu_g = _al_multipliers(ev, lh, lg, m_c)
            grad = _lagrangian_gradient(ev, nu_h, nu_g)
            gnorm = grad.abs().flatten(1).amax(1)
            budget = iters[cur] < opts.max_iterations
            if first:
                g0[cur] = gnorm
                first = False
            target = torch.maximum(omega[cur], opts.inner_rtol * g0[cur])
            go = (gnorm > target) & budget
            running[cur[~go]] = False
            if not bool(go.any()):
                break
            keep = torch.nonzero(go).flatten()
            cur, grad = cur[keep], grad[keep]
            ev = _sub_eval(ev, keep)
            lh, lg, m_c = _select(lh, keep), _select(lg, keep), m_c[keep]
            nu_h, nu_g = _select(nu_h, keep), _select(nu_g, keep)
            assert ev.hess_f is not None  # an evaluation with derivatives
            hess = ev.hess_f.clone()
            mrow = m_c[:, None, None]
            for v in ev.eq:
                hess.add_gram(_jac(v), mrow.expand_as(v.values))
            for v, nu in zip(ev.ineq, nu_g):
                hess.add_gram(_jac(v), mrow * (nu > 0).to(nu))
            if opts.second_order:
                xc = x[cur]
                for v, nu in zip(ev.eq + ev.ineq, nu_h + nu_g):
                    if v.values.shape[1] > 0 and not _is_linear_term(v.term):
                        h, index = _window_hessian(v.term, xc, self.y[scenes[cur]], nu)
                        hess.add_window_blocks(h, index)
            scale = hess.diagonal().abs().mean(1).clamp(min=1e-300)
            step = torch.zeros_like(grad)
            solved = torch.zeros(cur.numel(), dtype=torch.bool, device=x.device)
            for _attempt in range(30):
                pending = torch.nonzero(~solved).flatten()
                if pending.numel() == 0:
                    break
                trial = hess.select(pending).clone()
                trial.add_diagonal(damping[cur[pending]] * scale[pending])
                z, ok = trial.solve(-grad[pending], model.backend)
                step[pending[ok]] = z[ok]
                solved[pending[ok]] = True
                bad = pending[~ok]
                damping[cur[bad]] *= opts.damping_increase
                too_big = damping[cur] > opts.damping_max
                if bool((too_big & ~solved).any()):
                    break
            # line search on the AL merit
            dd = (grad * step).flatten(1).sum(1)
            m0 = merit[cur]
            tiny = (-dd <= 1e-15 * (1.0 + m0.abs())) & solved
            alpha = torch.ones_like(m0)
            accepted = torch.zeros_like(solved)
            new_merit = m0.clone()
            search = solved & (dd < 0) & ~tiny
            for _ls in range(opts.max_backtracks):
                idx = torch.nonzero(search & ~accepted).flatten()
                if idx.numel() == 0:
                    break
                xt = x[cur[idx]].clone()
                xt[:, 1:] += alpha[idx, None, None] * step[idx]
                evt = model.evaluate(xt, scenes[cur[idx]], derivatives=False)
                mt = _al_merit(evt, _select(lh, idx), _select(lg, idx), m_c[idx])
                slack = 1e-13 * (1.0 + m0[idx].abs())
                good = torch.isfinite(mt) & (
                    mt <= m0[idx] + opts.armijo * alpha[idx] * dd[idx] + slack
                )
                accepted[idx[good]] = True
                new_merit[idx[good]] = mt[good]
                alpha[idx[~good]] *= opts.backtrack
            # apply
            acc = torch.nonzero(accepted).flatten()
            if acc.numel() > 0:
                xa = x[cur[acc]].clone()
                xa[:, 1:] += alpha[acc, None, None] * step[acc]
                x[cur[acc]] = xa
                merit[cur[acc]] = new_merit[acc]
                full = alpha[acc] == 1.0
                dmp = damping[cur[acc]]
                short = alpha[acc] < 0.1
                damping[cur[acc]] = torch.where(
                    full,
                    (dmp * opts.damping_decrease).clamp(min=opts.damping_min),
                    torch.where(short, dmp * opts.damping_increase, dmp),
                )
            failed = torch.nonzero(~accepted & ~tiny).flatten()
            damping[cur[failed]] *= opts.damping_increase
            iters[cur] += 1
            # scenes that cannot progress any more stop their inner loop
            done_now = tiny | (damping[cur] > opts.damping_max)
            stuck[cur[done_now]] = True
            running[cur[done_now]] = False
            damping.clamp_(max=opts.damping_max)
            if acc.numel() > 0:
                # re-evaluate only where x changed; other scenes keep their evaluation
                ev_all = self._refresh(ev_all, x, scenes, cur[acc])
        st.x[scenes] = x
        st.damping[scenes] = damping
        st.iterations[scenes] = iters
        st.inner_stuck[scenes] = stuck

    def _refresh(self, ev_all: _Eval, x, scenes, changed) -> _Eval:
        if changed.numel() == x.shape[0]:
            return self.model.evaluate(
                x, scenes, derivatives=True, curvature=self.opts.second_order
            )
        new = self.model.evaluate(
            x[changed], scenes[changed], derivatives=True, curvature=self.opts.second_order
        )
        # both evaluations have derivatives
        assert ev_all.grad_f is not None and new.grad_f is not None
        assert ev_all.hess_f is not None and new.hess_f is not None
        f = ev_all.f.clone()
        f[changed] = new.f
        grad = ev_all.grad_f.clone()
        grad[changed] = new.grad_f
        hess = ev_all.hess_f.clone()
        hess.data[changed] = new.hess_f.data

        def merge(old: TermValue, upd: TermValue) -> TermValue:
            vals = old.values.clone()
            vals[changed] = upd.values
            jv = _jac(old).values.clone()
            jv[changed] = _jac(upd).values
            return TermValue(old.term, old.steps, vals, dataclasses.replace(_jac(old), values=jv))

        return _Eval(
            f,
            [merge(o, u) for o, u in zip(ev_all.eq, new.eq)],
            [merge(o, u) for o, u in zip(ev_all.ineq, new.ineq)],
            grad,
            hess,
        )

    # --- KKT polish -------------------------------------------------------------------

    def polish(self, x, scenes, lam_h, lam_g, active_g):
        """Newton's method on the KKT conditions with primal-dual active-set corrections.

        Starting from the AL iterate, each step solves the KKT system of the equalities and
        the active inequality rows (treated as equalities). Once a scene satisfies them, rows
        of the active set with a negative multiplier are dropped and inactive rows with
        ``g > 0`` are added (the primal-dual active-set rule) and Newton continues. A scene
        succeeds when all KKT conditions hold; the best such iterate is returned (Newton keeps
        iterating while it still gains a factor ten, for machine-precision multipliers).

        Returns:
            ``ok (B,)``, ``x``, ``λ_h``, ``λ_g`` (inactive rows exactly 0), stationarity
            ``(B,)``, violation ``(B,)`` and the Newton steps taken ``(B,)``.
        """
        opts, model = self.opts, self.model
        b = x.shape[0]
        dev = x.device
        tol_s, tol_v = opts.tol_stationarity, opts.tol_violation
        xp = x.clone()
        active = [a.clone() for a in active_g]
        nu_h = [v.clone() for v in lam_h]
        nu_g = [torch.where(a, v, torch.zeros_like(v)) for v, a in zip(lam_g, active)]
        failed = torch.zeros(b, dtype=torch.bool, device=dev)
        finished = torch.zeros_like(failed)
        changes = torch.zeros(b, dtype=torch.long, device=dev)
        nsteps = torch.zeros(b, dtype=torch.long, device=dev)
        best_res = x.new_full((b,), math.inf)
        best_x = xp.clone()
        best_h = [v.clone() for v in nu_h]
        best_g = [v.clone() for v in nu_g]
        first_res = None
        prev_res = x.new_full((b,), math.inf)
        for it in range(opts.polish_iterations + 1):
            ev = model.evaluate(xp, scenes, derivatives=True, curvature=opts.exact_polish_hessian)
            grad_l = _lagrangian_gradient(ev, nu_h, nu_g)
            stat = grad_l.abs().flatten(1).amax(1)
            c_act = _bmax(
                [v.values.abs() for v in ev.eq]
                + [
                    torch.where(a, v.values.abs(), torch.zeros_like(v.values))
                    for v, a in zip(ev.ineq, active)
                ],
                b,
                ev.f,
            )
            res = torch.maximum(stat / tol_s, c_act / tol_v)  # in units of the tolerances
            if first_res is None:
                first_res = res.clone()
            failed |= (~torch.isfinite(res) | (res > 1e8 * (1.0 + first_res))) & ~finished
            solved_a = (stat <= 0.5 * tol_s) & (c_act <= 0.5 * tol_v) & ~failed & ~finished
            # primal-dual active-set check where the equality-constrained problem is solved
            wrong = torch.zeros_like(solved_a)
            drops, adds = [], []
            for nu, a, v in zip(nu_g, active, ev.ineq):
                if nu.shape[1] == 0:
                    drops.append(a)
                    adds.append(a)
                    continue
                big = nu.abs().flatten(1).amax(1)[:, None, None]
                neg_tol = torch.clamp(1e-10 * (1 + big), min=1e-2 * tol_s)
                drop = a & (nu < -neg_tol) & solved_a[:, None, None]
                add = ~a & (v.values > 0.5 * tol_v) & solved_a[:, None, None]
                drops.append(drop)
                adds.append(add)
                wrong |= (drop | add).flatten(1).any(1)
            good = solved_a & ~wrong
            better = good & (res < best_res)
            bi_ = torch.nonzero(better).flatten()
            if bi_.numel() > 0:
                best_res[bi_] = res[bi_]
                best_x[bi_] = xp[bi_]
                for dst, src in zip(best_h + best_g, nu_h + nu_g):
                    dst[bi_] = src[bi_]
            finished |= good & ((res <= 1e-3) | (res > 0.1 * prev_res))
            finished |= ~good & torch.isfinite(best_res) & ~failed  # got worse again
            if bool(wrong.any()):
                changes += wrong.long()
                failed |= changes > opts.polish_active_set_changes
                for j, (drop, add) in enumerate(zip(drops, adds)):
                    active[j] = (active[j] & ~drop) | add
                    nu_g[j] = torch.where(active[j], nu_g[j], torch.zeros_like(nu_g[j]))
                grad_l = _lagrangian_gradient(ev, nu_h, nu_g)
                prev_res = torch.where(wrong, math.inf, prev_res)
            prev_res = torch.where(finished | failed | wrong, prev_res, res)
            todo = torch.nonzero(~finished & ~failed).flatten()
            if todo.numel() == 0 or it == opts.polish_iterations:
                break
            hess = ev.hess_f.clone()
            if opts.exact_polish_hessian:
                for v, nu in zip(ev.eq + ev.ineq, nu_h + nu_g):
                    if v.values.shape[1] > 0 and not _is_linear_term(v.term):
                        h, index = _window_hessian(v.term, xp, self.y[scenes], nu)
                        hess.add_window_blocks(h, index)
            # H + ρ A_Wᵀ A_W and ∇ + ρ A_Wᵀ c_W: the same KKT solution (A_W dx = -c_W), but
            # well conditioned where only the constraints pin the trajectory
            rows_sq = [v.jacobian.values.pow(2).sum((3, 4)) for v in ev.eq] + [
                v.jacobian.values.pow(2).sum((3, 4)) * a for v, a in zip(ev.ineq, active)
            ]
            counts = sum(
                [torch.ones_like(r).flatten(1).sum(1) for r in rows_sq[: len(ev.eq)]]
                + [a.flatten(1).sum(1).to(xp) for a in active],
                xp.new_zeros(b),
            )
            total = sum([r.flatten(1).sum(1) for r in rows_sq], xp.new_zeros(b))
            rho = hess.diagonal().abs().mean(1) * counts.clamp(min=1) / total.clamp(min=1e-300)
            rho3 = rho[:, None, None]
            grad_f = ev.grad_f.clone()
            grad_aug = grad_l.clone()
            for v in ev.eq:
                if v.values.shape[1] > 0:
                    hess.add_gram(v.jacobian, rho3.expand_as(v.values))
                    shift = v.jacobian.rmatvec(rho3 * v.values)
                    grad_f += shift
                    grad_aug += shift
            for v, a in zip(ev.ineq, active):
                if v.values.shape[1] > 0:
                    w = rho3 * a.to(v.values)
                    hess.add_gram(v.jacobian, w)
                    shift = v.jacobian.rmatvec(w * v.values)
                    grad_f += shift
                    grad_aug += shift
            ab_all = hess.select(todo).to_lapack().detach().cpu().numpy()
            for j, bi in enumerate(todo.tolist()):
                sol = self._kkt_solve(ab_all[j], ev, active, nu_h, nu_g, grad_aug, grad_f, rho, bi)
                if sol is None:
                    failed[bi] = True
                    continue
                dx, nu_new = sol
                xp[bi, 1:] += dx
                k = 0
                for v, nu in zip(ev.eq, nu_h):
                    if v.values.shape[1] == 0:
                        continue
                    size = nu[bi].numel()
                    nu[bi] = nu_new[k : k + size].reshape(nu[bi].shape)
                    k += size
                for v, nu, a in zip(ev.ineq, nu_g, active):
                    mask = a[bi]
                    cnt = int(mask.sum())
                    if v.values.shape[1] == 0 or cnt == 0:
                        continue
                    nu[bi][mask] = nu_new[k : k + cnt]
                    # rows the dual step released (ν = 0 exactly) leave the active set
                    a[bi] &= nu[bi] != 0
                    k += cnt
                nsteps[bi] += 1
        ok = torch.isfinite(best_res)
        stat_out = x.new_full((b,), math.inf)
        viol_out = x.new_full((b,), math.inf)
        final_g = [nu.clamp(min=0) for nu in best_g]
        if bool(ok.any()):
            ev = model.evaluate(best_x, scenes, derivatives=True)
            stat_out = _lagrangian_gradient(ev, best_h, final_g).abs().flatten(1).amax(1)
            viol_out = _violation(ev)
            ok &= (stat_out <= tol_s) & (viol_out <= tol_v)
        return ok, best_x, best_h, final_g, stat_out, viol_out, nsteps

    def _kkt_solve(self, ab: np.ndarray, ev: _Eval, active, nu_h, nu_g, grad_l, grad_f, rho, bi):
        """One Newton step on the KKT system of scene ``bi``.

        Solves ``H dx + Aᵀ ν = -∇f``, ``A dx = -c`` for the equalities and the active
        inequality rows ``A``. With a positive definite ``H`` and at most
        ``_SCHUR_MAX_ROWS`` rows it uses the banded Cholesky factor of ``H`` and the dense
        Schur complement (keeping ``ν ≥ 0`` on inequality rows); otherwise a sparse LU
        factorization of the KKT matrix.

        Args:
            ab: LAPACK lower band of ``H`` of this scene, ``(L+1, T n)``.
            ev: the evaluation (gradient, constraint values and Jacobians).
            active: per inequality term, ``(B, R, m)`` bool.
            nu_h: current equality multipliers.
            nu_g: current inequality multipliers (zero off the active rows).
            grad_l: ``(B, T, n)`` gradient of the Lagrangian at the current multipliers.
            grad_f: ``(B, T, n)`` gradient of the cost (both may carry the same
                ``ρ A_Wᵀ c_W`` shift as ``H`` carries ``ρ A_Wᵀ A_W``).
            rho: ``(B,)`` that ``ρ``.
            bi: the scene.

        Returns:
            ``(dx (T, n), ν_new (m_A,))`` (equality rows first, then the active rows of each
            inequality term) or ``None`` when the system could not be solved.
        """
        shape = grad_l[bi].shape
        blocks, rhs_c, nus, bounded = [], [], [], []
        for v, nu in zip(ev.eq, nu_h):
            if v.values.shape[1] > 0:
                blocks.append((v.jacobian, None))
                rhs_c.append(v.values[bi].reshape(-1).detach().cpu().numpy())
                nus.append(nu[bi].reshape(-1).detach().cpu().numpy())
                bounded.append(np.zeros(rhs_c[-1].shape[0], dtype=bool))
        for v, a, nu in zip(ev.ineq, active, nu_g):
            mask = a[bi].reshape(-1).cpu().numpy()
            if v.values.shape[1] > 0 and mask.any():
                blocks.append((v.jacobian, mask))
                rhs_c.append(v.values[bi].reshape(-1).detach().cpu().numpy()[mask])
                nus.append(nu[bi].reshape(-1).detach().cpu().numpy()[mask])
                bounded.append(np.ones(rhs_c[-1].shape[0], dtype=bool))

        def cat(xs: list[np.ndarray]) -> np.ndarray:
            return np.concatenate(xs).astype(np.float64)

        c = cat(rhs_c) if rhs_c else np.zeros(0)
        nu_old = cat(nus) if nus else np.zeros(0)
        bnd = np.concatenate(bounded) if bounded else np.zeros(0, dtype=bool)
        sol = None
        if c.shape[0] <= _SCHUR_MAX_ROWS:
            gf = grad_f[bi].reshape(-1).detach().cpu().numpy().astype(np.float64)
            sol = _schur_solve(ab, blocks, bi, gf, c, nu_old, bnd, float(rho[bi]))
        if sol is None:
            g = grad_l[bi].reshape(-1).detach().cpu().numpy().astype(np.float64)
            sol = _sparse_kkt_solve(ab, blocks, bi, g, c, nu_old)
        if sol is None:
            return None
        dx, nu = sol
        dev, dt = grad_l.device, grad_l.dtype
        return (
            torch.as_tensor(dx, dtype=dt, device=dev).reshape(shape),
            torch.as_tensor(nu, dtype=dt, device=dev),
        )

    # --- outer loop -------------------------------------------------------------------

    def run(self, st: _State) -> list[dict[str, Any]]:
        opts, model = self.opts, self.model
        history: list[dict[str, Any]] = []
        for outer in range(opts.max_outer):
            scenes = torch.nonzero(~st.done).flatten()
            if scenes.numel() == 0:
                break
            self.inner(st, scenes)
            x = st.x[scenes]
            ev = model.evaluate(x, scenes, derivatives=True)
            lh, lg, mu = _select(st.lam_h, scenes), _select(st.lam_g, scenes), st.mu[scenes]
            new_h, new_g = _al_multipliers(ev, lh, lg, mu)
            viol = _violation(ev)
            stat = _lagrangian_gradient(ev, new_h, new_g).abs().flatten(1).amax(1)
            for tgt, src in zip(st.lam_h + st.lam_g, new_h + new_g):
                tgt[scenes] = src
            st.objective[scenes] = ev.f
            st.violation[scenes] = viol
            st.stationarity[scenes] = stat
            conv = (viol <= opts.tol_violation) & (stat <= opts.tol_stationarity)
            polished = torch.zeros_like(conv)
            active_now = [(g > 0) for g in new_g]
            if opts.polish and not bool(conv.all()):
                same = torch.ones_like(conv)
                if st.prev_active is not None:
                    for a_now, a_prev in zip(active_now, st.prev_active):
                        same &= (a_now == a_prev[scenes]).flatten(1).all(1)
                else:
                    same &= False
                tryit = ~conv & ((viol <= opts.polish_start) | same)
                idx = torch.nonzero(tryit).flatten()
                if idx.numel() > 0:
                    act = [
                        (g[idx] > 0) | (v.values[idx] > -opts.polish_active_tol)
                        for g, v in zip(new_g, ev.ineq)
                    ]
                    res = self.polish(
                        x[idx], scenes[idx], _select(new_h, idx), _select(new_g, idx), act
                    )
                    pok, px, ph, pg, pstat, pviol, psteps = res
                    tgt = scenes[idx]
                    st.iterations[tgt] += psteps
                    good = torch.nonzero(pok).flatten()
                    tg = tgt[good]
                    st.x[tg] = px[good]
                    for dst, src in zip(st.lam_h + st.lam_g, ph + pg):
                        dst[tg] = src[good]
                    st.stationarity[tg] = pstat[good]
                    st.violation[tg] = pviol[good]
                    if tg.numel() > 0:
                        st.objective[tg] = model.objective(px[good], tg)
                    polished[idx[good]] = True
                    conv = conv | polished
            # bookkeeping, penalty update, stall detection
            st.done[scenes[conv]] = True
            if st.prev_active is None:
                st.prev_active = [a.clone() for a in active_now]
            for dst, a in zip(st.prev_active, active_now):
                dst[scenes] = a
            prev_v, prev_s = st.prev_violation[scenes], st.prev_stationarity[scenes]
            grow = (viol > opts.violation_decrease * prev_v) & (viol > opts.tol_violation)
            st.mu[scenes] = torch.where(
                grow, torch.minimum(mu * opts.mu_factor, st.mu_max[scenes]), mu
            )
            no_progress = (viol >= 0.99 * prev_v) & (stat >= 0.99 * prev_s)
            limited = (mu >= st.mu_max[scenes]) | st.inner_stuck[scenes]
            count = torch.where(no_progress & limited, st.stall_count[scenes] + 1, 0)
            st.stall_count[scenes] = count
            stall = (count >= opts.stall_outer) & ~conv
            st.stalled[scenes[stall]] = True
            st.done[scenes[stall]] = True
            st.prev_violation[scenes] = torch.minimum(viol, prev_v)
            st.prev_stationarity[scenes] = torch.minimum(stat, prev_s)
            st.omega[scenes] = (st.omega[scenes] * opts.inner_tol_factor).clamp(
                min=opts.tol_stationarity
            )
            out_budget = st.iterations[scenes] >= opts.max_iterations
            st.done[scenes[out_budget & ~conv]] = True
            history.append(
                {
                    "outer": outer,
                    "objective": st.objective.tolist(),
                    "violation": st.violation.tolist(),
                    "stationarity": st.stationarity.tolist(),
                    "mu": st.mu.tolist(),
                    "polished": scenes[polished].tolist(),
                }
            )
        return history


# ------------------------------------------------------------------------------------------
# public API
# ------------------------------------------------------------------------------------------


def _initial_trajectory(problem: Problem, x0: torch.Tensor) -> torch.Tensor:
    x0 = torch.as_tensor(x0)
    if not torch.is_floating_point(x0):
        x0 = x0.to(torch.float64)
    if x0.ndim == 2:
        if x0.shape[1] != problem.state_dim:
            raise ShapeError(
                f"x0 must have shape (B, n={problem.state_dim}) or (B, T+1, n), got "
                f"{tuple(x0.shape)}"
            )
        return x0[:, None, :].expand(-1, problem.horizon + 1, -1).clone()
    if x0.ndim == 3:
        want = (problem.horizon + 1, problem.state_dim)
        if tuple(x0.shape[1:]) != want:
            raise ShapeError(
                f"an initial trajectory must have shape (B, {want[0]}, {want[1]}) for "
                f"T={problem.horizon}, n={problem.state_dim}; got {tuple(x0.shape)}"
            )
        return x0.detach().clone()
    raise ShapeError(
        f"x0 must be start states (B, n) or initial trajectories (B, T+1, n), got {tuple(x0.shape)}"
    )


def plan(
    cost: Cost,
    problem: Problem,
    x0: torch.Tensor,
    y: torch.Tensor | None = None,
    options: PlanOptions | Mapping[str, Any] | None = None,
    *,
    multipliers: Mapping[str, torch.Tensor] | None = None,
) -> PlanResult:
    """Plan optimal trajectories for a batch of scenes.

    Args:
        cost: the cost ``f(x, y)``; squared-feature costs (with
            :meth:`~torchikkt.costs.Cost.residuals`) use Gauss-Newton, others autograd.
        problem: horizon, state size and constraints (its features are not used; the cost
            carries its own).
        x0: start states ``(B, n)`` (the initial guess repeats them) or initial trajectories
            ``(B, T+1, n)`` (a warm start; ``x0[:, 0]`` is the fixed start).
        y: scenes ``(B, p)`` (``None``: ``p = 0``).
        options: :class:`PlanOptions` or a mapping for :meth:`PlanOptions.from_dict`.
        multipliers: optional warm start of the multipliers, name -> ``(B, R, m)``.

    Returns:
        A :class:`PlanResult`; ``dtype`` and device follow ``x0``.

    Warns:
        PlanNotConvergedWarning: when some scene did not converge (unless ``warn=False``).

    Raises:
        ShapeError: for inputs that do not fit the problem.
        ConfigError: for bad options.
    """
    opts = PlanOptions.coerce(options)
    x = _initial_trajectory(problem, x0)
    b = x.shape[0]
    if y is None:
        y = x.new_zeros(b, 0)
    y = torch.as_tensor(y).to(device=x.device, dtype=x.dtype).detach()
    problem.check_inputs(x, y)
    model = _Model(cost, problem, opts, x, y)
    with torch.no_grad():
        cons = problem.evaluate_constraints(x, y, jacobian=False)
    lam_h = [torch.zeros_like(v.values, dtype=x.dtype) for v in cons.equalities]
    lam_g = [torch.zeros_like(v.values, dtype=x.dtype) for v in cons.inequalities]
    if multipliers is not None:
        known = {v.term.name: v for v in cons.equalities + cons.inequalities}
        unknown = sorted(set(multipliers) - set(known))
        if unknown:
            raise ConfigError(f"multipliers given for unknown constraints {unknown}")
        for lst, vals in ((lam_h, cons.equalities), (lam_g, cons.inequalities)):
            for i, v in enumerate(vals):
                if v.term.name in multipliers:
                    lam = torch.as_tensor(multipliers[v.term.name]).to(x)
                    if lam.shape != v.values.shape:
                        raise ShapeError(
                            f"multipliers[{v.term.name!r}] must have shape "
                            f"{tuple(v.values.shape)}, got {tuple(lam.shape)}"
                        )
                    lst[i] = lam.clone() if lst is lam_h else lam.clamp(min=0)
    st = _State(x, lam_h, lam_g, opts)
    if opts.mu_relative and problem.has_constraints:
        scale = model.penalty_scale(x)
        st.mu = st.mu * scale
        st.mu_max = st.mu_max * scale
    history = _Planner(model, y, opts).run(st)

    converged = (st.violation <= opts.tol_violation) & (st.stationarity <= opts.tol_stationarity)
    status = tuple(
        "converged" if c else ("stalled" if s else "max_iterations")
        for c, s in zip(converged.tolist(), st.stalled.tolist())
    )
    names = [t.name for t in problem.equalities + problem.inequalities]
    result = PlanResult(
        x=st.x,
        multipliers=dict(zip(names, st.lam_h + st.lam_g)),
        status=status,
        converged=converged,
        iterations=st.iterations,
        history=history,
        objective=model.objective(st.x, model.all_scenes()),
        stationarity=st.stationarity,
        violation=st.violation,
    )
    if opts.warn and not bool(converged.all()):
        bad = [i for i, c in enumerate(converged.tolist()) if not c]
        warnings.warn(
            f"plan did not converge for {len(bad)} of {b} scenes (first: scene {bad[0]}, "
            f"status {status[bad[0]]!r}, stationarity {float(st.stationarity[bad[0]]):.3g}, "
            f"violation {float(st.violation[bad[0]]):.3g}); raise max_outer / max_iterations, "
            "loosen the tolerances or check that the constraints are feasible",
            PlanNotConvergedWarning,
            stacklevel=2,
        )
    return result


def kkt_residuals(
    cost: Cost,
    problem: Problem,
    x: torch.Tensor,
    y: torch.Tensor,
    multipliers: Mapping[str, torch.Tensor],
) -> tuple[torch.Tensor, torch.Tensor]:
    """Stationarity ``‖∇f + J_hᵀλ_h + J_gᵀλ_g‖∞`` and violation per scene.

    Args:
        cost: the cost.
        problem: the constraints.
        x: ``(B, T+1, n)``.
        y: ``(B, p)``.
        multipliers: name -> ``(B, R, m)`` for every constraint.

    Returns:
        ``(B,)`` stationarity and ``(B,)`` violation.
    """
    with torch.no_grad():
        grad = cost.gradient(x, y).detach()
        cons = problem.evaluate_constraints(x, y)
        for v in cons.equalities + cons.inequalities:
            if v.values.shape[1] > 0:
                grad = grad + _jac(v).rmatvec(multipliers[v.term.name].to(v.values))
        viol = cons.max_violation().to(x)
    return grad.abs().flatten(1).amax(1), viol
