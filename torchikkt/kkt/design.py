"""Feature design on the demos (Sec. 3.4): which candidate weights an exact fit can learn.

:func:`design_cost` turns a problem's candidate features into the learned cost's
parametrization, dropping the weights the demos cannot inform; :func:`slot_weights` and
:func:`weight_errors` compare a learned cost with hidden weights over all candidate slots.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch

from .._clock import own_seconds
from ..costs import LinearMap, SquaredFeatureCost
from ..problem import Problem, Term
from ..robot.design import design_table
from .multipliers import Projector, active_sets

DT = torch.float64


@dataclass
class Design:
    """The learned cost's parametrization after feature design on the demos.

    Attributes:
        cost: the cost to learn, over the kept features and steps.
        maps: feature name -> ``A (R_i, q_i)``, the selection of its kept weights.
        kept: feature name -> kept steps.
        equal: feature name -> steps where all demos agree (constraint candidates, Eq. 19).
        inert: feature name -> steps whose gradient lies in the span of the equality
            constraints on every demo (any weight there leaves the KKT residual unchanged).
        candidates: number of candidate weights (one per feature and active step).
        seconds: wall time of the design.
    """

    cost: SquaredFeatureCost
    maps: dict[str, torch.Tensor]
    kept: dict[str, list[int]]
    equal: dict[str, list[int]]
    inert: dict[str, list[int]]
    candidates: int
    seconds: float

    def new_cost(self) -> SquaredFeatureCost:
        """A fresh cost with the same parametrization (all parameters 1)."""
        maps = {name: LinearMap(a.numpy()) for name, a in self.maps.items()}
        return SquaredFeatureCost(self.cost.features, self.cost.horizon, maps)

    @property
    def parameters(self) -> int:
        """Number of learned parameters ``ρ``."""
        return int(self.cost.weight_matrix().shape[1])

    def to_dict(self) -> dict:
        return {
            "candidates": self.candidates,
            "parameters": self.parameters,
            "kept": self.kept,
            "equal": self.equal,
            "inert": self.inert,
            "seconds": self.seconds,
        }


def design_cost(
    problem: Problem,
    x: torch.Tensor,
    y: torch.Tensor,
    weights: str | Mapping[str, str] = "direct",
    tol: float = 1e-8,
) -> Design:
    """Choose the learned cost's weights from the demos (Sec. 3.4).

    Two kinds of candidate weights are dropped. (1) Steps where a candidate feature takes
    the same value on every demo (:func:`~torchikkt.robot.design_table`, spread ≤ ``tol``):
    the paper turns those into equality constraints. (2) *Inert* steps: the weight's gradient
    column ``2 Jᵀφ`` lies in the span of the equality-constraint Jacobian on every demo
    (e.g. a fingertip-to-box feature while the fingertip is held on the box, or the door
    angle while the door is locked). Such a weight changes no KKT residual, so with
    ``Σ w = 1`` the exact fit could put all the mass there and learn nothing; it has no
    effect on any plan that satisfies the same constraints either.

    Args:
        problem: the candidate features (``problem.features``) and the constraints.
        x: ``(D, T+1, n)`` demos.
        y: ``(D, p)`` scenes.
        weights: ``"direct"`` (one weight per kept step) or ``"shared"`` (one weight for
            all kept steps), for all features or per feature name (default ``"direct"``).
        tol: spread below which demos count as equal.

    Returns:
        A :class:`Design`; ``design.cost`` maps ``ρ`` to the kept weights with
        :class:`~torchikkt.costs.LinearMap` selections (dropped weights are 0).
    """
    start = time.perf_counter()
    feats, horizon = problem.features, problem.horizon
    table = design_table(feats, x, y, tol=tol)
    full = SquaredFeatureCost(feats, horizon, "direct")
    columns = full.gradient_matrices(x, y)
    sets = active_sets(problem, x, y)
    inert = torch.ones(full.num_slots, dtype=torch.bool)
    for g, active in zip(columns, sets):
        dense = torch.as_tensor(g.toarray())
        jac = active.jacobian[~active.inequality]
        basis = Projector(jac, warn=False).basis.to(dense)  # dependent rows are expected here
        rest = dense - basis @ (basis.T @ dense)
        norm = dense.norm(dim=0)
        inert &= rest.norm(dim=0) <= 1e-8 * norm.clamp(min=1e-300)
    kept, equal, dead, maps, used = {}, {}, {}, {}, []
    offset = 0
    for f, row in zip(feats, table.rows):
        steps = f.steps(horizon).tolist()
        flags = inert[offset : offset + len(steps)].tolist()
        offset += len(steps)
        equal[f.name] = [s for s in steps if s in row.equal_steps]
        dead[f.name] = [s for s, b in zip(steps, flags) if b and s not in row.equal_steps]
        keep = [i for i, s in enumerate(steps) if s not in equal[f.name] + dead[f.name]]
        kept[f.name] = [steps[i] for i in keep]
        if not keep:
            continue
        spec = weights if isinstance(weights, str) else weights.get(f.name, "direct")
        if spec == "shared":
            a = torch.zeros(len(steps), 1, dtype=DT)
            a[keep, 0] = 1.0
        else:
            a = torch.zeros(len(steps), len(keep), dtype=DT)
            a[keep, torch.arange(len(keep))] = 1.0
        maps[f.name] = a
        used.append(f)
    cost = SquaredFeatureCost(used, horizon, {k: LinearMap(a.numpy()) for k, a in maps.items()})
    seconds = own_seconds(start)
    return Design(cost, maps, kept, equal, dead, full.num_slots, seconds)


def slot_weights(features: Sequence[Term], horizon: int, cost: SquaredFeatureCost) -> torch.Tensor:
    """Weights of ``cost`` over every candidate slot (feature × active step), ``Σ w = 1``.

    Features the cost does not have count as weight 0.

    Returns:
        ``(E,)``, features in the order given.
    """
    with torch.no_grad():
        got = {f.name: w.detach() for f, w in zip(cost.features, cost.feature_weights())}
    parts = [got.get(f.name, torch.zeros(len(f.steps(horizon)), dtype=DT)).to(DT) for f in features]
    w = torch.cat(parts)
    return w / w.sum()


def weight_errors(
    features: Sequence[Term],
    horizon: int,
    truth: Mapping[str, torch.Tensor],
    cost: SquaredFeatureCost,
) -> dict[str, float]:
    """Relative errors of a learned cost's weights against hidden ones (both ``Σ w = 1``).

    ``slot``: over all weights (one per feature and step); ``feature``: over the weight sums
    per feature, which ignores how a feature's weight is spread over steps the constraints
    make equivalent (e.g. a held handle angle counts the same on every step it is held).

    Args:
        features: the candidate features.
        horizon: ``T``.
        truth: feature name -> ``(R_i,)`` hidden weights (not normalized).
        cost: the learned cost.
    """
    got = slot_weights(features, horizon, cost)
    t = torch.cat([torch.as_tensor(truth[f.name], dtype=DT) for f in features])
    t = t / t.sum()
    sizes = [len(f.steps(horizon)) for f in features]
    got_f = torch.stack([v.sum() for v in got.split(sizes)])
    truth_f = torch.stack([v.sum() for v in t.split(sizes)])
    return {
        "slot": float((got - t).norm() / t.norm()),
        "feature": float((got_f - truth_f).norm() / truth_f.norm()),
    }
