"""The trajectory optimization problem: features, equality and inequality constraints.

.. math::

    \\min_{x_{1:T}} f(x, y) \\quad \\text{s.t.}\\quad g(x, y) \\le 0,\\; h(x, y) = 0
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from .._checks import as_int, require_finite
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
        self.horizon = as_int(horizon, "Problem horizon T", minimum=1)
        self.state_dim = as_int(state_dim, "Problem state_dim n", minimum=1)
        self.scene_dim = None if scene_dim is None else as_int(scene_dim, "Problem scene_dim p")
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
        if self.scene_dim is not None:
            self.check_scene_slices(self.scene_dim)

    def check_scene_slices(self, p: int) -> None:
        """Raise :class:`ShapeError` when a term reads entries of ``y`` beyond ``p``."""
        for t in self.terms:
            for start, stop in t.scene_slices():
                if stop > p or start < 0:
                    raise ShapeError(
                        f"term {t.name!r} reads y[{start}:{stop}] but the scenes have p={p} "
                        f"entries (y[0:{p}]); fix the term's y_slice or give scene vectors "
                        f"with at least {stop} entries"
                    )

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
        """Raise :class:`ShapeError` unless ``x (B, T+1, n)`` and ``y (B, p)`` fit.

        Trajectories and scenes must be float32 or float64 tensors: integers would truncate
        every step, and float16 / bfloat16 have too few bits for the projections, Cholesky
        factorizations and tolerances of the fits and the planner (cast with
        ``x.double()``; nothing is cast silently).
        """
        for name, t in (("trajectories x", x), ("scenes y", y)):
            if not isinstance(t, torch.Tensor):
                raise ShapeError(f"expected {name} as a torch.Tensor, got {type(t).__name__}")
            if t.dtype not in (torch.float32, torch.float64):
                hint = (
                    "too few bits for the fits and the planner"
                    if t.is_floating_point()
                    else "integers truncate"
                )
                raise ShapeError(
                    f"expected {name} of dtype float32 or float64, got {t.dtype} ({hint}); "
                    f"cast with .double() (float64, the inverse problems' default) or .float()"
                )
        want = (self.horizon + 1, self.state_dim)
        if x.ndim != 3 or tuple(x.shape[1:]) != want:
            raise ShapeError(
                f"expected trajectories of shape (B, {want[0]}, {want[1]}) for T={self.horizon}, "
                f"n={self.state_dim}; got {tuple(x.shape)}"
            )
        if y.ndim != 2 or y.shape[0] != x.shape[0]:
            raise ShapeError(f"expected scenes y of shape ({x.shape[0]}, p), got {tuple(y.shape)}")
        if x.shape[0] == 0:
            raise ShapeError(
                f"got an empty batch (D=0 trajectories, shape {tuple(x.shape)}); pass at least "
                f"one demo or scene"
            )
        if self.scene_dim is not None and y.shape[1] != self.scene_dim:
            raise ShapeError(f"expected scenes with p={self.scene_dim} entries, got {y.shape[1]}")
        if self.scene_dim is None:
            self.check_scene_slices(y.shape[1])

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

    def check_finite(self, x: torch.Tensor, y: torch.Tensor, what: str = "demos") -> None:
        """Raise :class:`NonFiniteError` when ``x (B, T+1, n)`` or ``y (B, p)`` hold NaN/inf.

        The message names the trajectory, the step and the coordinate of the first one.
        """
        require_finite(
            x,
            f"{what} x (B, T+1, n)",
            "NaN/inf states would make every fit, loss and plan NaN; repair or drop "
            "that trajectory (DemoSet.load and `torchikkt data inspect` check files)",
            axes=("trajectory", "step", "coordinate"),
        )
        require_finite(
            y,
            f"{what} y (B, p)",
            "repair or drop the scene vector",
            axes=("trajectory", "entry"),
        )

    def check_cost(self, cost) -> None:
        """Raise :class:`ShapeError` when ``cost`` was built for another horizon or state
        size (costs with a ``horizon`` / ``state_dim`` attribute; others are not checked)."""
        for attr, mine, what in (
            ("horizon", self.horizon, "T"),
            ("state_dim", self.state_dim, "n"),
        ):
            theirs = getattr(cost, attr, None)
            if isinstance(theirs, int) and theirs != mine:
                raise ShapeError(
                    f"the cost ({type(cost).__name__}) was built for {attr} {what}={theirs} but "
                    f"the problem has {what}={mine}; build both for the same {attr}"
                )

    def check_demos(
        self,
        x: torch.Tensor,
        y: torch.Tensor,
        *,
        check_feasibility: bool = True,
        feasibility_tol: float = 1e-6,
        names: Sequence[str] | None = None,
    ) -> None:
        """The checks of a fit's demos: shapes, at least one demo, finite values and (unless
        ``check_feasibility`` is False) the constraints within ``feasibility_tol``.

        Raises:
            ShapeError: wrong shapes or no demo.
            NonFiniteError: NaN / inf in ``x`` or ``y``.
            ConstraintViolationError: a demo violates a constraint (the worst one is named).
        """
        self.check_inputs(x, y)
        if x.shape[0] == 0:
            raise ShapeError(
                "no demonstrations (x has D=0 trajectories); a fit needs at least one demo"
            )
        self.check_finite(x, y)
        if check_feasibility and self.has_constraints:
            self.check_feasible(x, y, tol=feasibility_tol, names=names)

    def check_feasible(
        self,
        x: torch.Tensor,
        y: torch.Tensor,
        tol: float = 1e-6,
        names: Sequence[str] | None = None,
    ) -> None:
        """Raise :class:`ConstraintViolationError` when a demo violates a constraint.

        The tolerance is relative to the data's magnitude: demo ``b`` may violate a
        constraint by ``tol · max(1, max|x_b|, max|y_b|)``, so data in metres and the same
        data in micrometres (or scaled by 1e30) pass or fail alike, while data of magnitude
        up to 1 keep the absolute ``tol``. The message names the worst violation (relative
        to its demo's scale): the demo, the constraint, the step and the amount.
        """
        cons = self.evaluate_constraints(x, y, jacobian=False)
        with torch.no_grad():
            scale = torch.ones(x.shape[0], dtype=x.dtype, device=x.device)
            scale = torch.maximum(scale, x.detach().abs().flatten(1).amax(dim=1))
            if y.numel():
                scale = torch.maximum(scale, y.detach().abs().flatten(1).amax(dim=1).to(scale))
        worst = None  # (relative amount, kind, term value, demo, slot, amount)
        for kind, vals in (("equality", cons.equalities), ("inequality", cons.inequalities)):
            for v in vals:
                amount = v.values.abs() if kind == "equality" else v.values.clamp(min=0)
                if amount.numel() == 0:
                    continue
                per = amount.amax(dim=2) / scale.to(amount)[:, None]  # (B, R)
                top = float(per.max())
                if top > tol and (worst is None or top > worst[0]):
                    b, r = divmod(int(per.argmax()), per.shape[1])
                    worst = (top, kind, v, b, r, float(amount.amax(dim=2)[b, r]))
        if worst is not None:
            top, kind, v, b, r, absolute = worst
            who = f"demo {b}" + (f" ({names[b]})" if names else "")
            rel = f", {top:.3g} of its magnitude {float(scale[b]):.3g}" if scale[b] > 1 else ""
            raise ConstraintViolationError(
                f"{who} violates {kind} constraint {v.term.name!r} at step "
                f"{int(v.steps[r])} by {absolute:.3g}{rel} (the worst violation; tolerance "
                f"{tol:g} relative to max(1, |data|)); "
                f"demos must satisfy the constraints: fix the demo or the constraint, raise "
                f"the tolerance (feasibility_tol), or pass check_feasibility=False to fit "
                f"(fit.check_feasibility: false in a recipe) to fit anyway"
            )
