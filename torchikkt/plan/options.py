"""Options and result of the planner, and its not-converged warning and error."""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

import torch

from ..errors import ConfigError, PlanNotConvergedError, PlanNotConvergedWarning  # old place
from .backends import backend_names
from .option_groups import (
    FLAT_NAMES,
    GROUPS,
    ConvexOptions,
    InnerSolver,
    InteriorOptions,
    LineSearch,
    PenaltySchedule,
    PolishOptions,
    Tolerances,
    coerce_number,
)

__all__ = [
    "METHODS",
    "STATUSES",
    "ConvexOptions",
    "InnerSolver",
    "InteriorOptions",
    "LineSearch",
    "PenaltySchedule",
    "PolishOptions",
    "Tolerances",
    "PlanNotConvergedError",
    "PlanNotConvergedWarning",
    "PlanOptions",
    "PlanResult",
    "precision_statuses",
]

METHODS = ("augmented", "interior")
"""Values of :attr:`PlanOptions.method`."""

STATUSES = ("converged", "max_iterations", "stalled", "infeasible", "precision_limited")
"""Possible values of :attr:`PlanResult.status` entries (see the planner guide's statuses):
``"converged"`` the tolerances hold; ``"infeasible"`` the constraints cannot hold together
(a certificate, :mod:`torchikkt.plan.feasibility`; :attr:`PlanResult.messages` names the
conflicting constraints); ``"stalled"`` no progress at the largest penalty or damping;
``"max_iterations"`` the step or outer-iteration budget ran out; ``"precision_limited"`` a
low-precision (float32) plan that holds only the tolerances its dtype can reach
(:attr:`PlanResult.tolerances`), not the requested ones: it stopped early and may lie far
from the float64 optimum on an ill-conditioned problem (plan in float64, or ask for
tolerances it can reach)."""


@dataclass(frozen=True, init=False)
class PlanOptions:
    """Options of :func:`plan`, in groups (:mod:`torchikkt.plan.option_groups`).

    Every option lives in one frozen group: ``tolerances`` (:class:`Tolerances`), ``penalty``
    (the augmented-Lagrangian schedule, :class:`PenaltySchedule`), ``inner`` (the inner
    solver, :class:`InnerSolver`), ``line_search`` (:class:`LineSearch`), ``kkt_polish``
    (:class:`PolishOptions`), ``convex`` (the convex-QP path, :class:`ConvexOptions`) and
    ``interior`` (the interior-point method, :class:`InteriorOptions`); ``method``,
    ``max_iterations``, ``backend`` and ``warn`` stand alone. The flat names of earlier
    versions stay: ``PlanOptions(mu_init=0.1, max_iterations=400)``, ``opts.mu_init`` and a
    recipe's ``plan: {mu_init: 0.1}`` set and read ``opts.penalty.mu_init`` (the map is
    :data:`~torchikkt.plan.option_groups.FLAT_NAMES`; the flat names are documented on their
    group's field). A group is given as an instance or a mapping
    (``PlanOptions(line_search={"armijo": 1e-3})``); flat names given beside it win.

    Attributes:
        tolerances: when a plan has converged (``tol_stationarity``, ``tol_violation``, the
            float32 floors).
        penalty: the outer loop (``max_outer``, ``mu_*``, ``inner_tol_*``, ``inner_rtol``,
            ``violation_decrease``, ``stall_outer``).
        inner: the inner loop (``max_inner``, ``damping_*``, ``second_order``,
            ``general_hessian``, ``cost_order`` and the ``"auto"`` step controls).
        line_search: ``armijo``, ``backtrack``, ``max_backtracks``.
        kkt_polish: the KKT polish (``polish``, ``polish_*``, ``exact_polish_hessian``).
        convex: the convex-QP path (``qp``, ``qp_iterations``, its row and cache limits).
        interior: the interior-point method (its barrier schedule and line search).
        method: the solver of problems off the convex-QP path: ``"augmented"`` (the
            augmented Lagrangian with its KKT polish, :mod:`torchikkt.plan.augmented`) or
            ``"interior"`` (a primal-dual interior-point method with a filter line search,
            :mod:`torchikkt.plan.interior`; scenes it cannot finish go on with the
            augmented Lagrangian).
        max_iterations: most Gauss-Newton (and polish Newton) steps per scene in all (with
            ``method="interior"``: its primal-dual steps).
        backend: banded solver (``"auto"``, ``"scipy"``, ``"torch"`` or ``"dense"``).
        warn: emit :class:`PlanNotConvergedWarning` when a scene did not converge.

    Raises:
        ConfigError: for bad values; ``TypeError`` for unknown keywords (as any dataclass).
    """

    tolerances: Tolerances = field(default_factory=Tolerances)
    penalty: PenaltySchedule = field(default_factory=PenaltySchedule)
    inner: InnerSolver = field(default_factory=InnerSolver)
    line_search: LineSearch = field(default_factory=LineSearch)
    kkt_polish: PolishOptions = field(default_factory=PolishOptions)
    convex: ConvexOptions = field(default_factory=ConvexOptions)
    interior: InteriorOptions = field(default_factory=InteriorOptions)
    method: str = "augmented"
    max_iterations: int = 1000
    backend: str = "auto"
    warn: bool = True

    if TYPE_CHECKING:  # the flat names: read-only properties made below from FLAT_NAMES
        tol_stationarity: ClassVar[float]
        tol_violation: ClassVar[float]
        max_outer: ClassVar[int]
        mu_init: ClassVar[float]
        mu_relative: ClassVar[bool]
        mu_factor: ClassVar[float]
        mu_max: ClassVar[float]
        violation_decrease: ClassVar[float]
        inner_tol_init: ClassVar[float]
        inner_tol_factor: ClassVar[float]
        inner_rtol: ClassVar[float]
        stall_outer: ClassVar[int]
        max_inner: ClassVar[int]
        damping_init: ClassVar[float]
        damping_min: ClassVar[float]
        damping_max: ClassVar[float]
        damping_increase: ClassVar[float]
        damping_decrease: ClassVar[float]
        second_order: ClassVar[bool | str]
        general_hessian: ClassVar[str]
        cost_order: ClassVar[int | None]
        armijo: ClassVar[float]
        backtrack: ClassVar[float]
        max_backtracks: ClassVar[int]
        polish: ClassVar[bool]
        polish_start: ClassVar[float]
        polish_iterations: ClassVar[int]
        polish_active_tol: ClassVar[float]
        polish_active_set_changes: ClassVar[int]
        polish_damped: ClassVar[bool]
        exact_polish_hessian: ClassVar[bool]
        qp: ClassVar[str]
        qp_iterations: ClassVar[int]

    def __init__(
        self,
        *,
        tolerances: Tolerances | Mapping[str, Any] | None = None,
        penalty: PenaltySchedule | Mapping[str, Any] | None = None,
        inner: InnerSolver | Mapping[str, Any] | None = None,
        line_search: LineSearch | Mapping[str, Any] | None = None,
        kkt_polish: PolishOptions | Mapping[str, Any] | None = None,
        convex: ConvexOptions | Mapping[str, Any] | None = None,
        interior: InteriorOptions | Mapping[str, Any] | None = None,
        method: str = "augmented",
        max_iterations: int = 1000,
        backend: str = "auto",
        warn: bool = True,
        **flat: Any,
    ) -> None:
        unknown = sorted(set(flat) - set(FLAT_NAMES))
        if unknown:
            raise TypeError(f"PlanOptions got unexpected keyword arguments {unknown}")
        given = {
            "tolerances": tolerances,
            "penalty": penalty,
            "inner": inner,
            "line_search": line_search,
            "kkt_polish": kkt_polish,
            "convex": convex,
            "interior": interior,
        }
        changes: dict[str, dict[str, Any]] = {}
        for name, value in flat.items():
            group, key = FLAT_NAMES[name]
            changes.setdefault(group, {})[key] = value
        for kind in GROUPS:
            value = given[kind.key]
            if value is None:
                value = kind()
            elif isinstance(value, Mapping):
                value = kind.from_dict(value)
            elif not isinstance(value, kind):
                raise ConfigError(
                    f"plan option {kind.key} must be a {kind.__name__} or a mapping, got "
                    f"{type(value).__name__}"
                )
            if kind.key in changes:
                value = dataclasses.replace(value, **changes[kind.key])
            object.__setattr__(self, kind.key, value)
        object.__setattr__(self, "method", method)
        object.__setattr__(self, "max_iterations", max_iterations)
        object.__setattr__(self, "backend", backend)
        object.__setattr__(self, "warn", warn)
        self.__post_init__()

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
        if self.method not in METHODS:
            raise ConfigError(f"plan option method must be one of {METHODS}, got {self.method!r}")
        if self.qp not in ("auto", "off"):
            raise ConfigError(f"plan option qp must be 'auto' or 'off', got {self.qp!r}")
        self._check_tuning()
        if self.backend not in backend_names():
            raise ConfigError(
                f"plan option backend must be one of {backend_names()}, got {self.backend!r}"
            )

    def _check_tuning(self) -> None:
        """The checks of the group fields without a flat name."""
        inner, conv, tol = self.inner, self.convex, self.tolerances
        pol = self.kkt_polish
        checks = (
            ("inner.gn_step_growth", inner.gn_step_growth, "positive"),
            ("inner.gn_slow", inner.gn_slow, "positive"),
            ("inner.curvature_rtol", inner.curvature_rtol, "non-negative"),
            ("line_search.tiny_decrease", self.line_search.tiny_decrease, "non-negative"),
            ("line_search.merit_slack", self.line_search.merit_slack, "non-negative"),
            ("tolerances.stationarity_floor", tol.stationarity_floor, "non-negative"),
            ("tolerances.violation_floor", tol.violation_floor, "non-negative"),
            ("tolerances.infeasible_radius", tol.infeasible_radius, "positive"),
            ("tolerances.infeasible_damping", tol.infeasible_damping, "positive"),
            ("kkt_polish.diverged", pol.diverged, "positive"),
            ("kkt_polish.diverged_first", pol.diverged_first, "positive"),
        )
        for name, v, kind in checks:
            ok = isinstance(v, (int, float)) and not isinstance(v, bool)
            if not (ok and (v > 0 if kind == "positive" else v >= 0)):
                raise ConfigError(f"plan option {name} must be a {kind} number, got {v!r}")
        for name, v, lo in (
            ("inner.newton_skip", inner.newton_skip, 0),
            ("tolerances.infeasible_steps", tol.infeasible_steps, 0),
            ("tolerances.infeasible_tries", tol.infeasible_tries, 0),
            ("inner.damping_tries", inner.damping_tries, 1),
            ("line_search.trials", self.line_search.trials, 1),
            ("inner.dense_hessian_size", inner.dense_hessian_size, 0),
            ("convex.max_rows", conv.max_rows, 0),
            ("convex.cache_entries", conv.cache_entries, 0),
            ("convex.refinements", conv.refinements, 0),
        ):
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= lo):
                raise ConfigError(f"plan option {name} must be an int ≥ {lo}, got {v!r}")
        self._check_interior()

    def _check_interior(self) -> None:
        """The checks of the ``interior`` group."""
        ip = self.interior
        for name, v, lo, hi in (
            ("interior.mu_init", ip.mu_init, 0.0, float("inf")),
            ("interior.mu_linear", ip.mu_linear, 0.0, 1.0),
            ("interior.mu_power", ip.mu_power, 1.0, 2.0),
            ("interior.barrier_tol", ip.barrier_tol, 0.0, float("inf")),
            ("interior.tau_min", ip.tau_min, 0.0, 1.0),
            ("interior.bound_push", ip.bound_push, 0.0, float("inf")),
            ("interior.z_init", ip.z_init, 0.0, float("inf")),
            ("interior.polish_mu", ip.polish_mu, 0.0, float("inf")),
        ):
            ok = isinstance(v, (int, float)) and not isinstance(v, bool)
            if not (ok and lo < v < hi):
                raise ConfigError(f"plan option {name} must lie in ({lo}, {hi}), got {v!r}")
        v = ip.max_backtracks
        if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
            raise ConfigError(f"plan option interior.max_backtracks must be an int ≥ 1, got {v!r}")

    @classmethod
    def from_dict(cls, options: Mapping[str, Any] | None) -> PlanOptions:
        """Options from a mapping (e.g. a config file section): flat names, group names with a
        mapping of their fields (``{"line_search": {"armijo": 1e-3}}``), or both (flat names
        win over their group's entry).

        Raises:
            ConfigError: for unknown keys (the message lists the known ones) or bad values.
        """
        if options is None:
            return cls()
        if not isinstance(options, Mapping):
            raise ConfigError(f"plan options must be a mapping, got {type(options).__name__}")
        known = set(FLAT_NAMES) | {g.key for g in GROUPS} | set(_STANDALONE)
        unknown = sorted(set(options) - known)
        if unknown:
            raise ConfigError(f"unknown plan options {unknown}; known options: {sorted(known)}")
        values = {}
        for k, v in options.items():
            if k in FLAT_NAMES:
                group, key = FLAT_NAMES[k]
                kind = next(g for g in GROUPS if g.key == group)
                v = coerce_number(getattr(kind, key), v)
            values[k] = v
        return cls(**values)

    @classmethod
    def key_types(cls) -> dict[str, Any]:
        """The type of each flat and standalone key (a recipe's ``plan`` section checks its
        values against them; a group's mapping is checked by its ``from_dict``)."""
        out: dict[str, Any] = {k: v for k, v in _STANDALONE.items()}
        for name, (group, key) in FLAT_NAMES.items():
            kind = next(g for g in GROUPS if g.key == group)
            out[name] = typing.get_type_hints(kind)[key]
        return out

    @classmethod
    def coerce(cls, options: PlanOptions | Mapping[str, Any] | None) -> PlanOptions:
        """``options`` itself, :meth:`from_dict` of a mapping, or the defaults for ``None``
        (one shared instance: the options are frozen, and building them costs more than a
        small plan)."""
        if isinstance(options, PlanOptions):
            return options
        if options is None and cls is PlanOptions:
            if not _DEFAULTS:
                _DEFAULTS.append(cls())
            return _DEFAULTS[0]
        return cls.from_dict(options)

    def to_dict(self) -> dict[str, Any]:
        """The options as a plain dict of the groups' dicts and the standalone options
        (``from_dict`` reads it back)."""
        out: dict[str, Any] = {g.key: getattr(self, g.key).to_dict() for g in GROUPS}
        out.update({k: getattr(self, k) for k in _STANDALONE})
        return out


_DEFAULTS: list[PlanOptions] = []
"""The default options of :meth:`PlanOptions.coerce` (built on first use)."""

_STANDALONE: dict[str, Any] = {
    "method": str,
    "max_iterations": int,
    "backend": str,
    "warn": bool,
}
"""The options outside the groups, with their types."""


def _flat_property(group: str, key: str) -> property:
    def get(self: PlanOptions) -> Any:
        return getattr(getattr(self, group), key)

    return property(get, doc=f"``{group}.{key}`` (the flat name of earlier versions).")


for _name, (_group, _key) in FLAT_NAMES.items():
    setattr(PlanOptions, _name, _flat_property(_group, _key))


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
        messages: per scene, why it stopped where the status alone does not say (for
            ``"infeasible"``: the conflicting constraints, term names and steps, and the
            least violation found); ``""`` elsewhere.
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
    messages: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not self.messages:  # one (empty) message per scene
            object.__setattr__(self, "messages", ("",) * len(self.status))

    @property
    def all_converged(self) -> bool:
        """Whether every scene converged."""
        return bool(self.converged.all())


def precision_statuses(result: PlanResult, requested: tuple[float, float]) -> PlanResult:
    """``result`` with ``"precision_limited"`` where a converged scene holds only the raised
    tolerances of its dtype (``result.tolerances``), not the ``requested`` ``(stationarity,
    violation)`` ones; ``converged`` is False there and the message says why."""
    tol_s, tol_v = requested
    if result.tolerances[0] <= tol_s and result.tolerances[1] <= tol_v:
        return result  # float64, or tolerances the dtype can reach: nothing was raised
    short = result.converged & ((result.stationarity > tol_s) | (result.violation > tol_v))
    if not bool(short.any()):
        return result
    status, messages = list(result.status), list(result.messages)
    dtype = str(result.x.dtype).replace("torch.", "")
    for i in torch.nonzero(short).flatten().tolist():
        status[i] = "precision_limited"
        messages[i] = (
            f"precision-limited: a {dtype} plan holds only the tolerances {dtype} can reach "
            f"(stationarity {result.tolerances[0]:.3g}, violation {result.tolerances[1]:.3g}), "
            f"not the requested ({tol_s:.3g}, {tol_v:.3g}): it stopped early and may be far "
            "from the float64 optimum; plan in float64 (x0.double(), y.double()) for the "
            "requested accuracy, or pass tolerances at least those to accept it"
        )
    return dataclasses.replace(
        result,
        status=tuple(status),
        converged=result.converged & ~short,
        messages=tuple(messages),
    )
