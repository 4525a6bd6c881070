"""The result of an inverse KKT fit, and how a fit builds it from its solution."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from .._clock import own_seconds
from ..costs.squared import SquaredFeatureCost
from ..errors import ConfigError
from ..problem.problem import Problem
from .multipliers import multipliers_by_constraint

__all__ = ["FitResult", "fit_result"]


@dataclass
class FitResult:
    """Result of an inverse KKT fit.

    Attributes:
        weights: ``(E,)`` slot weights ``w`` (``Σ w = 1``).
        rho: ``(Q,)`` map parameters (for nonlinear maps: their flat values).
        feature_weights: feature name -> ``(R_i,)`` weights over its active steps.
        steps: feature name -> ``(R_i,)`` active steps.
        residuals: ``(D,)`` per-demo ``‖∇ₓL⁽ᵈ⁾‖²`` at the solution.
        loss: ``Σ_d residuals``.
        multipliers: constraint name -> ``(D, R, m)`` Lagrange multipliers over the
            constraint's active steps, the layout of
            :attr:`~torchikkt.plan.PlanResult.multipliers` (``λ_h``; ``λ_g ≥ 0`` with
            ``nonneg``, exactly 0 on inactive rows). They belong to the returned weights,
            normalized to ``Σ w = 1``: planning the demo scenes with the fitted cost gives
            these multipliers back (demos made with weights ``c·w`` have ``c`` times them).
        active_multipliers: per demo, ``λ (C_d,)`` of its active rows only, in the order
            of ``labels`` (the same numbers).
        labels: per demo, ``(term, step, component)`` of each active row.
        relevant_features: features with a weight above ``relevance * max w``.
        status: solver status (``"optimal"`` when checks passed).
        primal_residual, dual_residual, duality_gap: the QP solution's checks.
        seconds: wall time of the fit.
        method: ``"joint"``, ``"projected"`` or ``"lbfgs"``.
        polished: the active-set polish refined PIQP's solution.
        curvature: per demo, the learned cost's smallest relative Gauss-Newton curvature on
            the tangent space of the active constraints (:mod:`torchikkt.kkt.minima`); about
            0 where a demo is stationary but not an isolated minimum (then a
            :class:`~torchikkt.kkt.minima.FlatCostWarning` was issued). Empty when not
            checked.
        free_directions: number of weight directions the demos do not identify (0: the
            weights are determined). Where there are some, :func:`~torchikkt.kkt.fit_linear`
            returns the minimum-norm weights among the optimal ones
            (:func:`~torchikkt.kkt.identifiability.minimum_norm_optimum`), so the same demos
            give the same weights on every machine. ``None``: not computed (the sparsity
            variants, other fits, or more than ``NULL_MAX_COLUMNS`` QP variables).
            Large fits find the free directions on the fit's sparse matrix
            (:func:`~torchikkt.kkt.identifiability.null_space`).
        implied: per demo, ``(term, step, component)`` of the active inequality rows left
            out of its active set because its equalities imply them (an inequality on the
            same steps as an equality; :class:`~torchikkt.kkt.multipliers.ActiveSet`); their
            multipliers are 0 (the equalities' multipliers take their part). Empty lists
            where none.
    """

    weights: torch.Tensor
    rho: torch.Tensor
    feature_weights: dict[str, torch.Tensor]
    steps: dict[str, torch.Tensor]
    residuals: torch.Tensor
    loss: float
    multipliers: dict[str, torch.Tensor]
    active_multipliers: list[torch.Tensor]
    labels: list[list[tuple[str, int, int]]]
    relevant_features: list[str]
    status: str
    primal_residual: float = float("nan")
    dual_residual: float = float("nan")
    duality_gap: float = float("nan")
    seconds: float = 0.0
    method: str = "joint"
    polished: bool = False
    curvature: list[float] = field(default_factory=list)
    free_directions: int | None = None
    extras: dict = field(default_factory=dict)
    implied: list[list[tuple[str, int, int]]] = field(default_factory=list)

    def table(self) -> str:
        """A text table: feature, steps, total / max weight, relevant."""
        lines = [f"{'feature':<24} {'steps':>6} {'sum w':>12} {'max w':>12}  relevant"]
        for name, w in self.feature_weights.items():
            lines.append(
                f"{name:<24} {len(w):>6} {float(w.sum()):>12.6g} {float(w.max()):>12.6g}  "
                f"{'yes' if name in self.relevant_features else 'no'}"
            )
        lines.append(
            f"status {self.status}{' (polished)' if self.polished else ''}, loss {self.loss:.3e}, "
            f"{self.seconds:.3f} s ({self.method})"
        )
        if self.free_directions:
            lines.append(
                f"{self.free_directions} weight direction(s) not identifiable from the demos: "
                f"the minimum-norm weights among the optimal ones are reported"
            )
        dropped = sorted({(t, step) for rows in self.implied for t, step, _ in rows})
        if dropped:
            names = sorted({t for t, _ in dropped})
            lines.append(
                f"{len(dropped)} active inequality step(s) of {', '.join(names)} left out: "
                "the equalities on those steps imply them (their multipliers are 0)"
            )
        return "\n".join(lines)

    def compare(self, weights: Mapping[str, Any] | torch.Tensor) -> float:
        """The relative error ``‖w − w*‖ / ‖w*‖`` of the learned slot weights to known ones
        ``w*``, both normalized to ``Σ w = 1`` (the ``truth_rel_error`` of a recipe's
        ``truth`` section in ``report.json``)::

            result = torchikkt.fit(cost, problem, demos.x, demos.y)
            result.compare({"acceleration": 1.0, "goal": 100.0})   # 0 for an exact recovery

        Args:
            weights: feature name -> one weight (every active step) or one per active step
                (features not named weigh 0), as a recipe's ``truth``; or the slot weights
                ``(E,)`` in the order of :attr:`weights`.

        Raises:
            ConfigError: unknown feature names, a wrong number of values, weights that sum
                to 0 or are not finite.
        """
        if isinstance(weights, Mapping):
            unknown = sorted(set(weights) - set(self.feature_weights))
            if unknown:
                raise ConfigError(
                    f"compare: unknown features {unknown}; the fit has {list(self.feature_weights)}"
                )
            parts = []
            for name, learned in self.feature_weights.items():
                v = torch.as_tensor(weights.get(name, 0.0), dtype=torch.float64).reshape(-1)
                if v.numel() == 1:
                    v = v.expand(len(learned))
                if v.numel() != len(learned):
                    raise ConfigError(
                        f"compare: {name!r} has {v.numel()} values, the feature is active on "
                        f"{len(learned)} steps (give one value or one per step)"
                    )
                parts.append(v)
            true = torch.cat(parts) if parts else torch.zeros(0, dtype=torch.float64)
        else:
            true = torch.as_tensor(weights, dtype=torch.float64).reshape(-1)
            if true.numel() != self.weights.numel():
                raise ConfigError(
                    f"compare: {true.numel()} slot weights given, the fit has "
                    f"{self.weights.numel()} (give a mapping feature -> weights instead)"
                )
        total = float(true.sum())
        if not torch.isfinite(true).all() or total == 0:
            raise ConfigError("compare: the known weights must be finite with a nonzero sum")
        t = true / total
        w = self.weights.detach().to(t)
        w = w / w.sum()
        return float((w - t).norm() / t.norm())

    def to_dict(self) -> dict:
        """JSON-ready summary."""
        return {
            "status": self.status,
            "method": self.method,
            "loss": self.loss,
            "seconds": self.seconds,
            "residuals": self.residuals.tolist(),
            "relevant_features": self.relevant_features,
            "primal_residual": self.primal_residual,
            "dual_residual": self.dual_residual,
            "duality_gap": self.duality_gap,
            "polished": self.polished,
            "curvature": list(self.curvature),
            "free_directions": self.free_directions,
            "implied": [[list(r) for r in rows] for rows in self.implied],
            "rho": self.rho.tolist(),
            "feature_weights": {k: v.tolist() for k, v in self.feature_weights.items()},
            "steps": {k: v.tolist() for k, v in self.steps.items()},
        }


def fit_result(
    cost: SquaredFeatureCost,
    problem: Problem,
    rho: np.ndarray | torch.Tensor,
    residuals: torch.Tensor,
    lams: list[torch.Tensor],
    labels,
    status: str,
    relevance: float,
    start: float,
    method: str,
    checks: tuple[float, float, float] = (float("nan"),) * 3,
    polished: bool = False,
    set_params: bool = True,
    curvature: list[float] | None = None,
    free_directions: int | None = None,
    implied: list[list[tuple[str, int, int]]] | None = None,
) -> FitResult:
    """The :class:`FitResult` of a solution ``rho`` (written into ``cost`` when ``set_params``).

    Shared by the fits that end with slot weights of a :class:`SquaredFeatureCost`
    (:func:`~torchikkt.kkt.fit_linear`, :func:`~torchikkt.kkt.fit_nonlinear`).

    Args:
        cost: the fitted cost; its feature weights are read after ``rho`` is set.
        problem: the problem of the demos (names the multipliers' constraints).
        rho: ``(Q,)`` map parameters.
        residuals: ``(D,)`` per-demo residuals.
        lams: per demo, ``(C_d,)`` multipliers of its active rows.
        labels: per demo, ``(term, step, component)`` of each active row.
        status: the solver's status.
        relevance: features with a weight above ``relevance * max w`` are relevant.
        start: ``time.perf_counter()`` at the start of the fit.
        method: the fit's method name.
        checks: primal residual, dual residual and duality gap of the QP solution.
        polished: whether the active-set polish refined the solution.
        set_params: write ``rho`` into ``cost``.
        curvature: per demo, the tangent curvature ratio (empty: not checked).
        free_directions: weight directions the demos leave free (``None``: not counted).
        implied: per demo, the active inequality rows its equalities imply (left out).

    Returns:
        The :class:`FitResult`.
    """
    rho = torch.as_tensor(rho, dtype=torch.float64).detach().clone()
    if set_params:
        cost.set_parameter_vector(rho)
    with torch.no_grad():
        fw = {f.name: w.detach().clone() for f, w in zip(cost.features, cost.feature_weights())}
    weights = torch.cat(list(fw.values()))
    top = float(weights.max())
    relevant = [k for k, v in fw.items() if float(v.max()) > relevance * top]
    return FitResult(
        weights=weights,
        rho=rho,
        feature_weights=fw,
        steps={f.name: cost.weight_map(f.name).steps.long() for f in cost.features},
        residuals=residuals,
        loss=float(residuals.sum()),
        multipliers=multipliers_by_constraint(problem, labels, lams),
        active_multipliers=lams,
        labels=labels,
        relevant_features=relevant,
        status=status,
        primal_residual=checks[0],
        dual_residual=checks[1],
        duality_gap=checks[2],
        seconds=own_seconds(start),
        method=method,
        polished=polished,
        curvature=list(curvature or []),
        free_directions=free_directions,
        implied=list(implied or []),
    )
