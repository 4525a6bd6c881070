"""Weight floors and fixed weights of the exact fit (``FitOptions.min_weight``,
``FitOptions.fixed_weights``), as bounds and equalities on the slot weights ``w = A ρ``.

With weights normalized to ``Σ w = 1`` an inexact fit may put nearly all weight on a term
whose gradient vanishes at the demos (a goal-reaching term that the demos reach exactly):
the KKT residual is then ~0 whatever the demos do between start and goal, and the learned
cost is flat along them (:class:`~torchikkt.errors.FlatCostWarning`). A floor under a
transition feature's weights (``min_weight={"velocity": 0.05}``), or a weight fixed at a
value (``fixed_weights={"acceleration": 0.1}``), rules that out: the exact fit solves its QP
with ``A ρ ≥ floor`` and ``A_f ρ = value`` for the fixed features' rows, so the result is the
smallest KKT residual among the weights that respect them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.optimize import linprog

from ..costs.squared import SquaredFeatureCost
from ..errors import ConfigError
from ..fit_options import FitOptions

__all__ = ["WeightBounds", "flat_cost_advice", "normalization_rows", "weight_bounds"]


@dataclass(frozen=True)
class WeightBounds:
    """Per slot weight (the rows of ``A``, feature by feature): its floor and, where fixed,
    its value.

    Attributes:
        floor: ``(E,)`` lower bounds of ``w`` (0 where none is given).
        fixed: ``(E,)`` which slots are fixed.
        values: ``(E,)`` their values (0 elsewhere).
    """

    floor: np.ndarray
    fixed: np.ndarray
    values: np.ndarray

    def equalities(self, A: sp.spmatrix) -> tuple[sp.csr_matrix, np.ndarray]:
        """The rows ``A_f ρ = values_f`` of the fixed slots."""
        rows = np.nonzero(self.fixed)[0]
        return sp.csr_matrix(A)[rows], self.values[rows]

    def snap(self, A: sp.spmatrix, rho: np.ndarray) -> np.ndarray:
        """``ρ`` with the weights the QP put at their floor or fixed value (to round-off)
        set exactly there, for the slots of one positive entry of ``A`` (the ``direct`` and
        ``shared`` maps), so that ``w = A ρ ≥ floor`` holds bit for bit."""
        a = sp.csr_matrix(A)
        w = a @ rho
        target = np.where(self.fixed, self.values, self.floor)
        near = np.abs(w - target) <= 1e-9 * np.maximum(np.abs(target), 1e-300)
        out = rho.copy()
        for i in np.nonzero(near & ((self.floor > 0) | self.fixed))[0]:
            lo, hi = a.indptr[i], a.indptr[i + 1]
            if hi - lo == 1 and a.data[lo] > 0:
                out[a.indices[lo]] = target[i] / a.data[lo]
        return out


def flat_cost_advice(cost: SquaredFeatureCost, w: np.ndarray, relevance: float) -> str:
    """The last clause of :class:`~torchikkt.errors.FlatCostWarning` for an exact fit of
    ``cost`` with slot weights ``w``: a floor or a fixed weight of a transition feature
    (velocity, acceleration) that got no weight, by name, as the fit's option and the
    recipe key."""
    from ..problem.builtin_terms import Acceleration, Velocity

    top = float(np.max(w)) if w.size else 0.0
    k, zero = 0, []
    for f in cost.features:
        size = len(cost.weight_map(f.name).steps)
        if size and float(np.max(w[k : k + size])) <= relevance * top:
            zero.append(f.name)
        k += size
    moving = [f.name for f in cost.features if isinstance(f, (Velocity, Acceleration))]
    pick = [n for n in zero if n in moving] or moving
    if not pick:
        return (
            "give a transition feature (velocity / acceleration) a positive weight with a "
            "floor (fit option min_weight, e.g. min_weight={'NAME': 0.05}) or a fixed weight "
            "(fixed_weights), or add demos or features"
        )
    name = pick[0]
    size = len(cost.weight_map(name).steps)
    floor = f"{0.1 / max(size, 1):.2g}"  # a tenth of Σ w = 1 over its slots
    return (
        f"give a transition feature a positive weight: a floor under each of its {size} "
        f"weight(s), fit(..., min_weight={{{name!r}: {floor}}}) "
        f"(options=FitOptions(min_weight=...); in a recipe fit: {{min_weight: {{{name}: "
        f"{floor}}}}}), or a fixed weight, fixed_weights={{{name!r}: {floor}}}; or add demos "
        f"or features"
    )


def _per_feature(value, names: list[str], what: str) -> dict[str, float]:
    if isinstance(value, Mapping):
        unknown = sorted(set(value) - set(names))
        if unknown:
            raise ConfigError(
                f"fit option {what} names unknown features {unknown}; the cost's features: {names}"
            )
        return {k: float(v) for k, v in value.items()}
    return dict.fromkeys(names, float(value))


def normalization_rows(cost: SquaredFeatureCost, opts: FitOptions) -> np.ndarray | None:
    """``(E,)`` 1 on the slots of the features ``opts.normalize`` names, 0 elsewhere: the
    row whose product with ``w`` is 1 in the exact fit (None: every slot, ``Σ w = 1``).

    Raises:
        ConfigError: a name that is no feature of ``cost`` (the message lists them), the
            sparsity variant ``"lp"`` (normalized by ``Σ w^p = 1``), or weight floors or
            fixed weights with it (in the units of ``Σ w = 1``).
    """
    if opts.normalize is None:
        return None
    names = [f.name for f in cost.features]
    unknown = [k for k in opts.normalize if k not in names]
    if unknown:
        raise ConfigError(f"normalize: {unknown} are not features of the cost; its are {names}")
    if opts.sparsity == "lp" or opts.bounds_weights:
        raise ConfigError(
            "normalize replaces Σ w = 1, the units of sparsity='lp', min_weight and "
            "fixed_weights; use it without them"
        )
    parts = [
        np.full(len(cost.weight_map(f.name).steps), float(f.name in opts.normalize))
        for f in cost.features
    ]
    return np.concatenate(parts)


def weight_bounds(cost: SquaredFeatureCost, opts: FitOptions) -> WeightBounds | None:
    """The floors and fixed weights that ``opts`` asks of ``cost``'s slots (None: none).

    Raises:
        ConfigError: an unknown feature name, the sparsity variant ``"lp"`` (its weights
            are not normalized by ``Σ w = 1``), a fixed value below the feature's floor, a
            weight map that cannot hold all its weights at the fixed value, or bounds that
            no weights with ``Σ w = 1`` satisfy (the message says which and how to relax).
    """
    if not opts.bounds_weights:
        return None
    if opts.sparsity == "lp":
        raise ConfigError(
            "min_weight / fixed_weights are in the units of Σ w = 1, which sparsity='lp' "
            "replaces by Σ w^p = 1; use sparsity=None or 'l2' with them"
        )
    names = [f.name for f in cost.features]
    floors = _per_feature(opts.min_weight, names, "min_weight") if opts.min_weight else {}
    fixed = _per_feature(opts.fixed_weights, names, "fixed_weights") if opts.fixed_weights else {}
    for name, value in fixed.items():
        if value < floors.get(name, 0.0):
            raise ConfigError(
                f"fixed_weights[{name!r}] = {value} is below its min_weight {floors[name]}"
            )
    parts_floor, parts_fixed, parts_value = [], [], []
    for f in cost.features:
        size = len(cost.weight_map(f.name).steps)
        parts_floor.append(np.full(size, floors.get(f.name, 0.0)))
        parts_fixed.append(np.full(size, f.name in fixed))
        parts_value.append(np.full(size, fixed.get(f.name, 0.0)))
    bounds = WeightBounds(
        np.concatenate(parts_floor), np.concatenate(parts_fixed), np.concatenate(parts_value)
    )
    _check_expressible(cost, fixed)
    _check_feasible(cost.weight_matrix().tocsr(), bounds, floors, fixed)
    return bounds


def _check_expressible(cost: SquaredFeatureCost, fixed: dict[str, float]) -> None:
    """Every fixed feature's map can hold all its weights at one value."""
    for name, value in fixed.items():
        a = cost.weight_map(name).matrix().toarray()
        target = np.full(a.shape[0], value)
        rho, *_ = np.linalg.lstsq(a, target, rcond=None)
        if np.abs(a @ rho - target).max() > 1e-9 * max(value, 1e-300):
            raise ConfigError(
                f"fixed_weights[{name!r}]: the weight map of {name!r} "
                f"({type(cost.weight_map(name)).__name__}) cannot make all {a.shape[0]} of its "
                f"weights equal to {value}; fix a feature with a 'shared' or 'direct' map, or "
                f"give it a floor (min_weight) instead"
            )


def _check_feasible(A: sp.csr_matrix, bounds: WeightBounds, floors, fixed) -> None:
    """Some ``ρ`` has ``A ρ ≥ floor``, ``Σ A ρ = 1`` and the fixed rows (a small LP)."""
    aeq_f, beq_f = bounds.equalities(A)
    ones = np.asarray(A.sum(axis=0)).ravel()
    aeq = sp.vstack([sp.csr_matrix(ones[None, :]), aeq_f], format="csr")
    beq = np.concatenate([[1.0], beq_f])
    res = linprog(
        np.zeros(A.shape[1]),
        A_ub=-A,
        b_ub=-bounds.floor,
        A_eq=aeq,
        b_eq=beq,
        bounds=(None, None),
        method="highs",
    )
    if res.status == 2:  # infeasible
        total = float(bounds.floor[~bounds.fixed].sum() + bounds.values[bounds.fixed].sum())
        raise ConfigError(
            f"no weights with Σ w = 1 satisfy min_weight={floors or None} and "
            f"fixed_weights={fixed or None} with these weight maps (the floors and fixed "
            f"weights add up to {total:.4g} over the slots, the weights to 1): lower them"
        )
