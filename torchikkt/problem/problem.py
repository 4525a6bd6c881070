"""The trajectory optimization problem: features, equality and inequality constraints.

.. math::

    \\min_{x_{1:T}} f(x, y) \\quad \\text{s.t.}\\quad g(x, y) \\le 0,\\; h(x, y) = 0
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from ..errors import ConfigError, ConstraintViolationError, ShapeError
from .terms import Term, TermValue


@dataclass(frozen=True)
class ConstraintValues:
    """Constraints of a batch, each a :class:`TermValue` (values ``(B, R, m)``)."""

    equalities: list[TermValue]
    inequalities: list[TermValue]

    def max_violation(self) -> torch.Tensor:
        """Largest ``|h|`` and ``max(g, 0)`` per demo, ``(B,)``."""
        parts = [v.values.abs().flatten(1) for v in self.equalities]
        parts += [v.values.clamp(min=0).flatten(1) for v in self.inequalities]
        parts = [p for p in parts if p.shape[1] > 0]
        if not parts:
            b = (
                (self.equalities + self.inequalities)[0].values.shape[0]
                if (self.equalities or self.inequalities)
                else 0
            )
            return torch.zeros(b)
        return torch.cat(parts, dim=1).amax(dim=1)


class Problem:
    """Features and constraints of a skill over horizon ``T`` with state size ``n``.

    Args:
        horizon: ``T`` (trajectories have ``T + 1`` states).
        state_dim: ``n``.
        features: cost features ``φ`` (:class:`Term`); may be empty when the cost is a module
            of your own (the KKT loss and the planner read only the constraints).
        equalities: constraints ``h = 0``.
        inequalities: constraints ``g ≤ 0``.
        scene_dim: ``p``, the size of ``y`` (checked when given).

    Raises:
        ConfigError: duplicate names, a term that does not fit ``n``.
    """

    def __init__(
        self,
        horizon: int,
        state_dim: int,
        features: Sequence[Term],
        equalities: Sequence[Term] = (),
        inequalities: Sequence[Term] = (),
        scene_dim: int | None = None,
    ) -> None:
        if horizon < 1:
            raise ConfigError(f"horizon T must be ≥ 1, got {horizon}")
        self.horizon = int(horizon)
        self.state_dim = int(state_dim)
        self.scene_dim = scene_dim
        self.features = list(features)
        self.equalities = list(equalities)
        self.inequalities = list(inequalities)
        for t in self.terms:
            if not isinstance(t, Term):
                raise ConfigError(f"expected torchikkt Term objects, got {type(t).__name__}")
        names = [t.name for t in self.terms]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ConfigError(f"term names must be unique; repeated: {dup}")
        for t in self.terms:
            t.output_dim(self.state_dim)
            t.steps(self.horizon)

    @property
    def terms(self) -> list[Term]:
        return self.features + self.equalities + self.inequalities

    @property
    def has_constraints(self) -> bool:
        return bool(self.equalities or self.inequalities)

    def constraint_parameters(self) -> list[torch.Tensor]:
        """The learnable tensors of the constraints (each once, in term order).

        See :meth:`Term.learnable_parameters`; empty when every constraint is fixed.
        """
        seen: set[int] = set()
        out = []
        for term in self.equalities + self.inequalities:
            for prm in term.learnable_parameters():
                if id(prm) not in seen:
                    seen.add(id(prm))
                    out.append(prm)
        return out

    def check_inputs(self, x: torch.Tensor, y: torch.Tensor) -> None:
        """Raise :class:`ShapeError` unless ``x (B, T+1, n)`` and ``y (B, p)`` fit."""
        want = (self.horizon + 1, self.state_dim)
        if x.ndim != 3 or tuple(x.shape[1:]) != want:
            raise ShapeError(
                f"expected trajectories of shape (B, {want[0]}, {want[1]}) for T={self.horizon}, "
                f"n={self.state_dim}; got {tuple(x.shape)}"
            )
        if y.ndim != 2 or y.shape[0] != x.shape[0]:
            raise ShapeError(f"expected scenes y of shape ({x.shape[0]}, p), got {tuple(y.shape)}")
        if self.scene_dim is not None and y.shape[1] != self.scene_dim:
            raise ShapeError(f"expected scenes with p={self.scene_dim} entries, got {y.shape[1]}")

    def evaluate_features(
        self, x: torch.Tensor, y: torch.Tensor, *, jacobian: bool = True
    ) -> list[TermValue]:
        """All features on a batch (values ``(B, R_i, m_i)`` each)."""
        self.check_inputs(x, y)
        return [f.evaluate(x, y, jacobian=jacobian) for f in self.features]

    def evaluate_constraints(
        self, x: torch.Tensor, y: torch.Tensor, *, jacobian: bool = True
    ) -> ConstraintValues:
        """All constraints on a batch."""
        self.check_inputs(x, y)
        return ConstraintValues(
            [h.evaluate(x, y, jacobian=jacobian) for h in self.equalities],
            [g.evaluate(x, y, jacobian=jacobian) for g in self.inequalities],
        )

    def check_feasible(
        self,
        x: torch.Tensor,
        y: torch.Tensor,
        tol: float = 1e-6,
        names: Sequence[str] | None = None,
    ) -> None:
        """Raise :class:`ConstraintViolationError` when a demo violates a constraint.

        The message names the demo, the constraint, the step and the amount.
        """
        cons = self.evaluate_constraints(x, y, jacobian=False)
        for kind, vals in (("equality", cons.equalities), ("inequality", cons.inequalities)):
            for v in vals:
                amount = v.values.abs() if kind == "equality" else v.values.clamp(min=0)
                if amount.numel() == 0:
                    continue
                per = amount.amax(dim=2)  # (B, R)
                worst = per.max()
                if worst > tol:
                    b, r = divmod(int(per.argmax()), per.shape[1])
                    who = f"demo {b}" + (f" ({names[b]})" if names else "")
                    raise ConstraintViolationError(
                        f"{who} violates {kind} constraint {v.term.name!r} at step "
                        f"{int(v.steps[r])} by {float(worst):.3g} (tolerance {tol:g}); demos must "
                        f"satisfy the constraints: fix the demo or the constraint, or raise tol"
                    )
