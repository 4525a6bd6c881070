"""Which weights do the demos determine? (a diagnostic of a feature design)

The inverse KKT loss of linear maps ``w = A ρ`` is ``Σ_d ‖P_d G_d A ρ‖²`` with ``P_d`` the
projection that eliminates the multipliers of demo ``d``'s active constraints. A direction
``δρ`` with ``P_d G_d A δρ = 0`` on every demo and ``1ᵀ A δρ = 0`` changes neither the loss
nor the normalization: along it the demos cannot tell weightings apart, and an exact fit
may land anywhere on that affine set (the plans of all of them agree at the demos, but
the weights do not). :func:`identifiability` finds these directions from the singular values
of the stacked matrix ``[P_1 G_1 A; …; P_D G_D A; 1ᵀA]`` and names the weight slots they
move, so a user can drop, merge or constrain those slots before reading weights off a fit.

It is a dense SVD over the ``Q`` map parameters (``Q`` up to a few thousand), meant for
designing features, not for every fit.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from ..costs.squared import SquaredFeatureCost
from ..problem.problem import Problem
from .multipliers import Projector, active_sets


@dataclass
class Identifiability:
    """Result of :func:`identifiability`.

    Attributes:
        singular_values: ``(Q,)`` of the stacked projected gradient matrix, descending.
        nullity: number of parameter directions the demos leave free.
        free_slots: ``(feature, step)`` of the weight slots those directions move.
        free_features: feature name -> number of its free slots.
        directions: ``(E, nullity)`` slot-weight directions (orthonormal in ``ρ``).
    """

    singular_values: np.ndarray
    nullity: int
    free_slots: list[tuple[str, int]]
    free_features: dict[str, int] = field(default_factory=dict)
    directions: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))

    @property
    def identifiable(self) -> bool:
        """Whether the demos determine every weight."""
        return self.nullity == 0

    def to_dict(self) -> dict:
        """JSON-ready summary (without the directions)."""
        return {
            "nullity": self.nullity,
            "identifiable": self.identifiable,
            "free_features": dict(self.free_features),
            "free_slots": [list(s) for s in self.free_slots],
            "singular_values": self.singular_values.tolist(),
        }


def identifiability(
    cost: SquaredFeatureCost,
    problem: Problem,
    x: torch.Tensor,
    y: torch.Tensor | None = None,
    *,
    tol: float = 1e-6,
    rtol: float = 1e-9,
    slot_tol: float = 1e-6,
) -> Identifiability:
    """The weight directions that the demos do not determine.

    Args:
        cost: a :class:`SquaredFeatureCost` with linear maps (its weights are not used).
        problem: the constraints.
        x: ``(D, T+1, n)`` demos.
        y: ``(D, p)`` scenes.
        tol: activity tolerance of inequalities.
        rtol: singular values at most ``rtol`` times the largest count as zero.
        slot_tol: a slot is free when a null direction moves it by more than ``slot_tol``
            times that direction's largest slot change.

    Returns:
        :class:`Identifiability`.
    """
    y = x.new_zeros(x.shape[0], 0) if y is None else y
    x, y = x.detach().to(torch.float64), y.detach().to(torch.float64)
    problem.check_inputs(x, y)
    a = cost.weight_matrix().toarray()
    gs = cost.gradient_matrices(x, y)
    sets = active_sets(problem, x, y, tol) if problem.has_constraints else [None] * len(gs)
    blocks = []
    for d, (g, s) in enumerate(zip(gs, sets)):
        m = np.asarray(g @ a)
        if s is not None and s.size:
            b = Projector(s.jacobian, context=f"demo {d}: ").basis.numpy()
            m = m - b @ (b.T @ m)
        blocks.append(m)
    blocks.append(a.sum(axis=0, keepdims=True))
    stacked = np.vstack(blocks)
    # equilibrate the columns (the gradients of features differ by orders of magnitude)
    norms = np.linalg.norm(stacked, axis=0)
    norms = np.where(norms > 0, norms, 1.0)
    q = stacked.shape[1]
    # with at least Q rows the thin SVD has all Q right singular vectors
    _, sv, vt = np.linalg.svd(stacked / norms, full_matrices=stacked.shape[0] < q)
    sv_full = np.zeros(q)
    sv_full[: sv.size] = sv
    top = float(sv_full.max()) if q else 0.0
    null = vt[sv_full <= rtol * top] if top > 0 else vt
    directions = a @ (null.T / norms[:, None])  # slot changes, (E, nullity)
    labels = cost.slot_index()
    free: list[tuple[str, int]] = []
    if directions.size:
        scale = np.abs(directions).max(axis=0, keepdims=True)
        moved = (np.abs(directions) > slot_tol * np.where(scale > 0, scale, 1.0)).any(axis=1)
        free = [labels[e] for e in np.nonzero(moved)[0]]
    counts: dict[str, int] = {}
    for name, _ in free:
        counts[name] = counts.get(name, 0) + 1
    return Identifiability(
        singular_values=sv_full,
        nullity=int(null.shape[0]),
        free_slots=free,
        free_features=counts,
        directions=directions,
    )
