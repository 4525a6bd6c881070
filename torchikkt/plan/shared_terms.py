"""Terms that share one pass per evaluation (the robot terms' forward kinematics).

The robot terms of a problem read the kinematics of a few frames at their active steps. Term
by term, each evaluation of a planning problem runs the forward kinematics once per term (and
once more for the window Hessians where the steps differ), each pass a few dozen small tensor
operations. A :class:`SharedGroup` holds the nonlinear order-0 terms of a problem that state
the same :class:`~torchikkt.problem.shared.SharedSource` (:meth:`~torchikkt.problem.Term.
shared_pass`): per evaluation it computes the union of their items (frames) once, on the
union of their active steps of every scene, and evaluates every term from it:

* a constraint on its own rows (its :class:`~torchikkt.problem.TermValue`, as
  :meth:`~torchikkt.problem.Term.evaluate` gives it);
* the cost features on all rows of the union at once, with their constant weights spread
  over the union (zero where a feature is not active): ``f``, the rows of ``∇f`` and of the
  Gauss-Newton and second-order blocks summed over the features per row, each added to the
  trajectory's gradient and band by one scatter.

:class:`~torchikkt.plan.model.Model` builds the groups once per preparation
(:func:`shared_groups`) and evaluates them first in every evaluation.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..errors import UnsupportedAnalyticForm
from ..problem.problem import Problem
from ..problem.shared import SharedSource
from ..problem.terms import Term, TermValue
from ..problem.windows import WindowJacobian
from .banded import BlockBandedMatrix

__all__ = ["SharedGroup", "SharedValues", "evaluate_groups", "shared_groups"]


@dataclass
class _Member:
    """One term of a group: where it sits in the problem and in the group's union."""

    term: Term
    kind: str  # "feature", "eq" or "ineq"
    pos: int  # its position in the model's features, equalities or inequalities
    items: list[int]  # its items in the group's united items
    rows: torch.Tensor  # (R,) its steps' positions among the union steps
    full: bool  # its steps are the union steps
    steps: torch.Tensor  # (R,)
    index: torch.Tensor  # (R, 1) its window index


@dataclass
class _Weights:
    """A feature's constant weights on the union steps (zero where it is not active)."""

    weight: torch.Tensor  # (U,)
    twice: torch.Tensor  # (U, 1) 2 w: the weights of the gradient and Gauss-Newton rows
    curvature: torch.Tensor | None  # (U, 1) 2 w above the curvature floor (None: none is)


@dataclass
class _Rows:
    """A group's constants for ``B`` scenes of ``U`` union steps each (``B U`` rows)."""

    scene: torch.Tensor  # (B U,) the scene of each row
    sub: dict[int, torch.Tensor]  # per member not on every row: its rows among them
    twice: list[torch.Tensor]  # per feature (B U, 1): 2 w
    curvature: list[torch.Tensor | None]  # per feature (B U, 1): 2 w above the floor


@dataclass
class SharedValues:
    """What the groups of one evaluation give the model.

    Attributes:
        terms: ``(kind, pos) → TermValue`` of the constraints in groups.
        f: ``(B,)`` the grouped features' cost (None: no feature in a group).
        block: ``(U,)`` the blocks of ``x_{1:T}`` of the union steps (``t - 1``).
        grad: ``(B, U, n)`` the rows of their gradient at those blocks (with derivatives).
        gauss_newton: ``(B, U, n, n)`` their Gauss-Newton diagonal blocks there.
        second: ``(B, U, n, n)`` their second-order diagonal blocks (with curvature; None
            where no feature has one).
    """

    terms: dict[tuple[str, int], TermValue]
    f: torch.Tensor | None = None
    block: torch.Tensor | None = None
    grad: torch.Tensor | None = None
    gauss_newton: torch.Tensor | None = None
    second: torch.Tensor | None = None

    def merged(self, other: SharedValues) -> SharedValues:
        """Both groups' values (their rows side by side: a scatter sums repeated blocks)."""
        f = other.f if self.f is None else self.f if other.f is None else self.f + other.f
        out = SharedValues({**self.terms, **other.terms}, f)
        if self.grad is None or other.grad is None:
            rows = other if self.grad is None else self
            out.block, out.grad = rows.block, rows.grad
            out.gauss_newton, out.second = rows.gauss_newton, rows.second
            return out
        if self.gauss_newton is None or other.gauss_newton is None or self.block is None:
            return out  # never: grad, gauss_newton and block come together
        out.block = torch.cat([self.block, other.block])  # type: ignore[list-item]
        out.grad = torch.cat([self.grad, other.grad], 1)
        out.gauss_newton = torch.cat([self.gauss_newton, other.gauss_newton], 1)
        if self.second is not None or other.second is not None:
            out.second = torch.cat(
                [
                    torch.zeros_like(v.gauss_newton) if v.second is None else v.second  # type: ignore[arg-type]
                    for v in (self, other)
                ],
                1,
            )
        return out

    def add_gradient(self, grad: torch.Tensor) -> None:
        """Add the features' gradient rows to ``grad (B, T, n)`` in place."""
        if self.grad is not None and self.block is not None:
            grad.index_add_(1, self.block, self.grad)

    def add_blocks(self, band: BlockBandedMatrix, rows: torch.Tensor | None) -> None:
        """Add diagonal blocks ``rows (B, U, n, n)`` to ``band`` in place."""
        if rows is not None and self.block is not None:
            band.data[:, :, 0].index_add_(1, self.block, rows)


class SharedGroup:
    """The terms of one :class:`~torchikkt.problem.shared.SharedSource` (module docstring).

    Args:
        source: the shared source.
        members: the terms, each with its kind and position (features with their weights).
        horizon: ``T``.
        like: a tensor of the plans' dtype and device.
        floor: the curvature floor (features' steps at or below it get no second-order part).
    """

    def __init__(self, source: SharedSource, members, horizon: int, like, floor: float):
        self.source = source
        self.horizon = horizon
        dev = like.device
        items: dict[object, int] = {}
        for term, _, _, _ in members:
            for item in term.shared_pass()[1]:
                items.setdefault(item, len(items))
        self.items = list(items)
        datas = [term.window_data(horizon, dev, like.dtype) for term, _, _, _ in members]
        self.steps = torch.unique(torch.cat([d[0] for d in datas]))  # sorted (U,)
        where = torch.full((horizon + 1,), -1, dtype=torch.long, device=dev)
        where[self.steps] = torch.arange(self.steps.numel(), device=dev)
        self.block = self.steps - 1
        self.members: list[_Member] = []
        self.weights: list[_Weights] = []  # those of the features, in order
        for (term, kind, pos, weight), (steps, index, _) in zip(members, datas):
            rows = where[steps]
            mem = _Member(
                term,
                kind,
                pos,
                [items[i] for i in term.shared_pass()[1]],
                rows,
                rows.numel() == self.steps.numel(),
                steps,
                index,
            )
            if weight is not None:
                w = like.new_zeros(self.steps.numel()).index_copy(0, rows, weight.to(like))
                curv = torch.where(w.abs() > floor, w, 0.0)
                some = bool((curv != 0).any())
                self.weights.append(
                    _Weights(w, 2.0 * w[:, None], 2.0 * curv[:, None] if some else None)
                )
            self.members.append(mem)
        self.features = [m for m in self.members if m.kind == "feature"]
        self._rows: dict[int, _Rows] = {}

    def _indices(self, b: int) -> _Rows:
        """The per-row constants of ``B`` scenes (cached per ``B``)."""
        got = self._rows.get(b)
        if got is None:
            u = self.steps.numel()
            dev = self.steps.device
            base = torch.arange(b, device=dev)[:, None] * u
            got = _Rows(
                torch.arange(b, device=dev).repeat_interleave(u),
                {
                    i: (base + m.rows[None, :]).reshape(-1)
                    for i, m in enumerate(self.members)
                    if not m.full
                },
                [w.twice.repeat(b, 1) for w in self.weights],
                [None if w.curvature is None else w.curvature.repeat(b, 1) for w in self.weights],
            )
            if len(self._rows) >= 16:  # a planner meets a few batch sizes (scenes still running)
                self._rows.pop(next(iter(self._rows)))
            self._rows[b] = got
        return got

    def evaluate(
        self, x: torch.Tensor, y: torch.Tensor, *, derivatives: bool, curvature: bool
    ) -> SharedValues:
        """The group's terms on trajectories ``x (B, T+1, n)`` of the scenes ``y (B, p)``."""
        b, n, u = x.shape[0], x.shape[2], self.steps.numel()
        rows = self._indices(b)
        xs = x.index_select(1, self.steps).reshape(b * u, n)
        ys = y.index_select(0, rows.scene)
        parts = self.source.compute(self.items, xs, ys, derivatives=derivatives)
        out = SharedValues({})
        for i, m in enumerate(self.members):
            got = [parts[j] for j in m.items]
            if m.kind == "feature":
                continue
            r = m.rows.numel()
            if not derivatives:  # values on every row of the union, then the term's
                values = m.term.from_shared(got, xs, ys, jacobian=False)[0]
                if not m.full:
                    values = values.view(b, u, -1).index_select(1, m.rows)
                out.terms[(m.kind, m.pos)] = TermValue(
                    m.term, m.steps, values.reshape(b, r, -1), None
                )
                continue
            xm, ym = xs, ys
            if not m.full:  # the term's rows (its Hessian, asked next, reuses them)
                idx = rows.sub[i]
                got = [self.source.take(p, idx) for p in got]
                xm, ym = xs.index_select(0, idx), ys.index_select(0, idx)
            values, jac = m.term.from_shared(got, xm, ym, jacobian=True)
            values = values.reshape(b, r, -1)
            wj = None
            if jac is not None:
                wj = WindowJacobian(jac.reshape(b, r, values.shape[2], 1, n), m.index, self.horizon)
            out.terms[(m.kind, m.pos)] = TermValue(m.term, m.steps, values, wj)
        if self.features:
            self._features(out, parts, xs, ys, rows, derivatives, curvature)
        return out

    def _features(self, out, parts, xs, ys, rows, derivatives, curvature) -> None:
        """The grouped features' ``f`` (and derivatives) on the union rows, into ``out``."""
        u, n = self.steps.numel(), xs.shape[1]
        b = xs.shape[0] // u
        f = grad = gn = second = None
        for k, (m, w) in enumerate(zip(self.features, self.weights)):
            got = [parts[j] for j in m.items]
            values, jac = m.term.from_shared(got, xs, ys, jacobian=derivatives)
            fk = (values.view(b, u, -1).pow(2).sum(-1) * w.weight).sum(-1)  # (0 off its steps)
            f = fk if f is None else f + fk
            if jac is None:
                continue
            twice = rows.twice[k]  # (B U, 1): 2 w, the gradient's and Gauss-Newton's weights
            g = torch.bmm((values * twice)[:, None, :], jac)
            h = torch.bmm((jac * twice[:, :, None]).mT, jac)
            grad = g if grad is None else grad + g
            gn = h if gn is None else gn + h
            curv = rows.curvature[k]
            if curvature and curv is not None:
                hc = m.term.hessian_from_shared(got, ys, values * curv)
                if hc is not None:  # (None never: the probe asked for it)
                    second = hc if second is None else second + hc
        out.f = f
        if grad is not None and gn is not None:
            out.block = self.block
            out.grad = grad.reshape(b, u, n)
            out.gauss_newton = gn.reshape(b, u, n, n)
            if second is not None:
                out.second = second.reshape(b, u, n, n)


def _probe(term: Term, x1: torch.Tensor, y1: torch.Tensor, feature: bool) -> bool:
    """Whether the term evaluates from its shared pass on the trajectory ``x1 (1, T+1, n)``
    (its items supported; a feature's second derivatives too)."""
    got = term.shared_pass()
    if got is None:
        return False
    source, items = got
    xs = x1[0, 1:2]  # (one state: the probe asks whether the forms exist, not their values)
    try:
        parts = source.compute(items, xs, y1, derivatives=True)
    except UnsupportedAnalyticForm:
        return False
    values, jac = term.from_shared(parts, xs, y1, jacobian=True)
    if not feature:
        return True
    return term.hessian_from_shared(parts, y1, torch.ones_like(values)) is not None


def shared_groups(
    features: list[tuple[Term, torch.Tensor]],
    problem: Problem,
    x1: torch.Tensor,
    y1: torch.Tensor,
    floor: float,
) -> list[SharedGroup]:
    """The groups of the nonlinear order-0 terms that share a pass, one per source.

    Args:
        features: the cost's features with their weights (those with constant weights
            ``(R,)`` may join a group; affine ones never do).
        problem: the constraints.
        x1: ``(1, T+1, n)`` a trajectory (dtype and device of the plans).
        y1: ``(1, p)`` a scene.
        floor: the curvature floor of the features' second derivatives.
    """
    entries: list[tuple[Term, str, int, torch.Tensor | None]] = [
        (t, "feature", i, w) for i, (t, w) in enumerate(features) if w.ndim == 1
    ]
    entries += [(t, "eq", i, None) for i, t in enumerate(problem.equalities)]
    entries += [(t, "ineq", i, None) for i, t in enumerate(problem.inequalities)]
    by_source: dict[int, tuple[SharedSource, list]] = {}
    for term, kind, pos, w in entries:
        got = term.shared_pass()
        if got is None or term.affine or term.order != 0:
            continue
        if term.window_data(x1.shape[1] - 1, x1.device, x1.dtype)[0].numel() == 0:
            continue
        if not _probe(term, x1, y1, kind == "feature"):
            continue
        by_source.setdefault(id(got[0]), (got[0], []))[1].append((term, kind, pos, w))
    horizon = x1.shape[1] - 1
    return [SharedGroup(s, members, horizon, x1, floor) for s, members in by_source.values()]


def evaluate_groups(
    groups: list[SharedGroup],
    x: torch.Tensor,
    y: torch.Tensor,
    *,
    derivatives: bool,
    curvature: bool,
) -> SharedValues:
    """Every group on trajectories ``x (B, T+1, n)`` of the scenes ``y (B, p)``, merged."""
    out: SharedValues | None = None
    for group in groups:
        got = group.evaluate(x, y, derivatives=derivatives, curvature=curvature)
        out = got if out is None else out.merged(got)
    return SharedValues({}) if out is None else out
