"""Options and result of the planner, and its not-converged warning and error."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch

from ..errors import ConfigError, PlanNotConvergedError, PlanNotConvergedWarning  # old place
from .backends import backend_names

__all__ = [
    "STATUSES",
    "PlanNotConvergedError",
    "PlanNotConvergedWarning",
    "PlanOptions",
    "PlanResult",
]

STATUSES = ("converged", "max_iterations", "stalled")
"""Possible values of :attr:`PlanResult.status` entries."""


@dataclass(frozen=True)
class PlanOptions:
    """Options of :func:`plan`.

    Attributes:
        tol_stationarity: stop when ``‖∇ₓ L(x, λ)‖∞`` is at most this ...
        tol_violation: ... and ``max(|h|, max(g, 0))`` is at most this. For float32 (and
            lower) plans both are raised to what the dtype can reach, ``1e2 ε G`` and
            ``1e2 ε X`` (``ε`` its machine epsilon, ``G`` the cost's gradient scale, ``X`` the
            size of states and scenes; see ``PlanResult.tolerances``); float64 plans use them
            as given.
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
        polish_damped: a scene whose plain Newton polish fails starts the polish once more
            with damped steps where the reduced Hessian is indefinite (an inertia
            correction), before the augmented Lagrangian continues.
        second_order: the inner loop's matrix. ``True`` (the default): the Gauss-Newton
            matrix plus the second derivatives of nonlinear terms, ``Σ (λ + μ c) ∇²c`` of
            nonlinear constraints and ``2 w φ ∇²φ`` of nonlinear features of a
            :class:`~torchikkt.costs.SquaredFeatureCost` (Newton on the AL function, with
            Levenberg-Marquardt damping raised where that is indefinite). ``False``: pure
            Gauss-Newton everywhere (converges slowly on large-residual or strongly curved
            problems, and its long first steps may end in other local minima). ``"auto"``:
            per scene and step, the Newton matrix where it is positive definite at the
            current damping, else the Gauss-Newton matrix (positive semidefinite by
            construction) instead of raising the damping, its step at most 10 times the
            scene's last accepted one; only a scene's first step raises the damping until
            the Newton matrix is definite, and that raise is not carried on but remembered:
            a scene whose Gauss-Newton step left more than 0.7 of its gradient steps with the
            Newton matrix at that damping (decreasing per step) for the rest of the inner
            loop; after a failed attempt at the current damping a scene skips it for one
            step (fewer steps
            than ``True`` on the FK and door tasks, the same minima; faster where ``True``
            needs many inner steps, see the README). Affine terms have no second
            derivatives, so for them all three are plain Gauss-Newton. For costs without
            residuals the Newton matrix's second derivatives are the constraints' only.
        exact_polish_hessian: use second derivatives of nonlinear features (of a
            :class:`~torchikkt.costs.SquaredFeatureCost`) and constraints in the polish.
        general_hessian: for costs without residuals: ``"dense"`` (exact Hessian from
            ``T n`` Hessian-vector products), ``"banded"`` (exact if the cost couples states
            at most ``cost_order`` steps apart; ``(2 k + 1) n`` products) or ``"auto"``
            (dense up to ``T n = 1500``).
        cost_order: block bandwidth of a general cost's Hessian for ``"banded"`` (``None``:
            the largest window order of the problem).
        backend: banded solver (``"auto"``, ``"scipy"``, ``"torch"`` or ``"dense"``).
        qp: ``"auto"``: where every term is affine (:attr:`~torchikkt.problem.Term.affine`)
            and the cost is a :class:`~torchikkt.costs.SquaredFeatureCost` with
            scene-independent weights (a convex QP), solve it by the active-set QP path of
            :mod:`torchikkt.plan.convex` (one banded Cholesky factor per planner, one small dual QP
            per active-set step) instead of the augmented Lagrangian, which stays the fallback
            where that path fails; ``"off"``: always the augmented Lagrangian.
        qp_iterations: most active-set steps per scene of the QP path before it falls back.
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
    polish_damped: bool = True
    second_order: bool | str = True
    exact_polish_hessian: bool = True
    general_hessian: str = "auto"
    cost_order: int | None = None
    backend: str = "auto"
    qp: str = "auto"
    qp_iterations: int = 30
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
            "qp_iterations",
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
        if not (isinstance(self.second_order, bool) or self.second_order == "auto"):
            raise ConfigError(
                f"plan option second_order must be True, False or 'auto', got {self.second_order!r}"
            )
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
        if self.qp not in ("auto", "off"):
            raise ConfigError(f"plan option qp must be 'auto' or 'off', got {self.qp!r}")
        if self.backend not in backend_names():
            raise ConfigError(
                f"plan option backend must be one of {backend_names()}, got {self.backend!r}"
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
        iterations: ``(B,)`` Gauss-Newton (and polish Newton) steps taken per scene (on the
            QP path: its active-set steps, one KKT solve each).
        history: one dict per outer iteration with lists over scenes of ``objective``,
            ``violation``, ``stationarity`` and ``mu`` (and the ``outer`` index, and
            ``polished``: the scenes whose KKT polish succeeded in it). Plans of the QP path
            (``PlanOptions.qp``) have one dict per active-set step instead, with ``mu`` 0,
            ``polished`` the scenes that finished in it and ``active_set``: per scene the
            inequality rows with a positive multiplier.
        objective: ``(B,)`` cost ``f(x, y)``.
        stationarity: ``(B,)`` ``‖∇ₓ L‖∞`` at ``(x, multipliers)``.
        violation: ``(B,)`` ``max(|h|, max(g, 0))``.
        tolerances: ``(tol_stationarity, tol_violation)`` the plan was held to: those of the
            options, raised for low-precision dtypes (float32) to what they can reach.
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
    tolerances: tuple[float, float] = (math.nan, math.nan)

    @property
    def all_converged(self) -> bool:
        """Whether every scene converged."""
        return bool(self.converged.all())
