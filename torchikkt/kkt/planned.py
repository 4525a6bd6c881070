"""The planned error of a candidate feature set on held-out training demos.

A KKT residual measures how nearly the demos are stationary for a cost, not whether the
cost's planner reproduces them: with per-step weights, a feature that is a proxy of the
teacher's (the clearance of the link next to the tool standing in for the tool's hover and
orientation) can drive the residual of the demos it was fitted on to 1e-10 while its plans
of a new scene are far from the teacher's. :func:`planned_error` scores a set the way it
will be used: the training demos are split into ``folds``; the set is fitted exactly on all
but one fold and the scenes of that fold are *planned* with the fitted cost (from the demo's
start, the planner's default initialization), and each planned motion is compared with its
demo (joint RMSE). The score is the median over the demos (one demo planned into another
local minimum, as the teacher's own cost may do, does not decide it).

Only training demos are used: a test demo cannot reach the choice of features.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch

from ..costs import SquaredFeatureCost
from ..errors import ConfigError, IKKTError
from ..plan import PlanOptions, plan
from ..problem import Problem

__all__ = ["PlannedScore", "PlannedValidation", "fold_indices", "planned_error"]


def _default_plan_options() -> PlanOptions:
    return PlanOptions(warn=False, max_iterations=200)


@dataclass(frozen=True)
class PlannedValidation:
    """How :func:`~torchikkt.kkt.select_features` compares its searches' sets by planning.

    Attributes:
        folds: the training demos are split into this many folds (demo ``d`` in fold
            ``d mod folds``; capped at the number of demos, which is leave-one-demo-out).
        atol: planned errors (rad, or the state's unit) at or below this count as exact
            (equal): the KKT loss and the size decide between such sets.
        options: the planner's options for the held-out scenes.
    """

    folds: int = 3
    atol: float = 1e-6
    options: PlanOptions = field(default_factory=_default_plan_options)

    def __post_init__(self) -> None:
        folds = self.folds
        if isinstance(folds, bool) or not isinstance(folds, int) or folds < 2:
            raise ConfigError(f"PlannedValidation.folds must be an int >= 2, got {folds!r}")
        if not self.atol >= 0:
            raise ConfigError(f"PlannedValidation.atol must be >= 0, got {self.atol!r}")
        if not isinstance(self.options, PlanOptions):
            raise ConfigError("PlannedValidation.options must be a torchikkt.plan.PlanOptions")


@dataclass(frozen=True)
class PlannedScore:
    """A candidate set's held-out planned errors.

    Attributes:
        median: the median over the training demos of each demo's joint RMSE to its plan
            (the score; ``inf`` when a fold's fit failed).
        errors: per training demo, its plan's RMSE to it (planned with the cost fitted
            without its fold).
        converged: per training demo, whether its plan converged.
    """

    median: float
    errors: tuple[float, ...]
    converged: tuple[bool, ...]

    @property
    def mean(self) -> float:
        return sum(self.errors) / len(self.errors) if self.errors else math.inf


def fold_indices(count: int, folds: int) -> list[list[int]]:
    """Demo indices of each fold: demo ``d`` in fold ``d mod k``, ``k = min(folds, count)``."""
    if count < 2:
        raise ConfigError(f"a planned validation needs at least 2 training demos, got {count}")
    k = min(folds, count)
    return [[d for d in range(count) if d % k == j] for j in range(k)]


FitOn = Callable[[Sequence[str], list[int]], tuple[SquaredFeatureCost, Problem]]
"""``fit_on(names, demos) -> (fitted cost, problem)``: the set ``names`` fitted exactly on
the training demos ``demos`` (indices)."""


def planned_error(
    names: Sequence[str],
    fit_on: FitOn,
    x: torch.Tensor,
    y: torch.Tensor,
    spec: PlannedValidation,
) -> PlannedScore:
    """The held-out planned error of the feature set ``names`` (see the module docstring).

    Args:
        names: the set's feature names.
        fit_on: fits the set on a subset of the training demos (see :data:`FitOn`).
        x: ``(D, T+1, n)`` the training demos.
        y: ``(D, p)`` their scenes.
        spec: folds and planner options.

    Returns:
        The :class:`PlannedScore`; a fold whose fit fails (a library error: no weight the
        demos inform, a QP failure) counts its demos' errors as ``inf``.
    """
    count = x.shape[0]
    errors = [math.inf] * count
    converged = [False] * count
    for held in fold_indices(count, spec.folds):
        rest = [d for d in range(count) if d not in held]
        try:
            cost, problem = fit_on(names, rest)
        except IKKTError:
            continue
        idx = torch.tensor(held)
        res = plan(cost, problem, x[idx, 0], y[idx], spec.options)
        rmse = (res.x - x[idx]).pow(2).mean(dim=(1, 2)).sqrt()
        for j, d in enumerate(held):
            value = float(rmse[j])
            errors[d] = value if math.isfinite(value) else math.inf
            converged[d] = bool(res.converged[j])
    ordered = sorted(errors)
    mid = len(ordered) // 2
    median = ordered[mid] if len(ordered) % 2 else 0.5 * (ordered[mid - 1] + ordered[mid])
    return PlannedScore(float(median), tuple(errors), tuple(converged))
