"""The built-in terms: state velocity, acceleration and targets, linear maps of a window, a
window function, and a constant factor on any term (each a :class:`~torchikkt.problem.Term`)."""

from __future__ import annotations

import inspect
import warnings
from collections.abc import Callable, Sequence
from typing import cast

import torch

from ..errors import ConfigError, ShapeError, StartFromRestWarning
from .term_base import Term, Times


def _as_index(indices: Sequence[int] | None) -> list[int] | None:
    return None if indices is None else [int(i) for i in indices]


def _affine_windows(
    term: Term, owner: type[Term], xw: torch.Tensor, values: torch.Tensor, coef: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor] | None:
    """Values and constant Jacobian of an affine term on ``N`` windows (its analytic form).

    ``None`` when ``term``'s class changed :meth:`Term.window` below ``owner`` (its window is
    then no longer the one ``coef`` describes, and ``torch.func`` takes over).

    Args:
        term: the term.
        owner: the class whose :meth:`~Term.window` ``values`` and ``coef`` describe.
        xw: ``(N, k+1, n)`` windows.
        values: ``(N, m)`` the term on them, computed batched by the caller.
        coef: ``(m, k+1, n)`` the constant Jacobian.

    Returns:
        ``values (N, m)`` and ``jacobian (N, m, k+1, n)``.
    """
    if term.window_owner is not owner:
        return None
    return values, coef.to(xw).expand(xw.shape[0], *coef.shape).clone()


class _Selecting(Term):
    """A term on selected state coordinates (all of them when ``indices`` is None)."""

    def __init__(self, name, *, order, indices, times) -> None:
        self.indices = _as_index(indices)
        super().__init__(
            name, order=order, dim=None if indices is None else len(indices), times=times
        )

    def output_dim(self, n: int) -> int:
        if self.indices is not None:
            bad = [i for i in self.indices if not -n <= i < n]
            if bad:
                raise ShapeError(
                    f"term {self.name!r}: state indices {bad} out of range for n={n}; give "
                    f"indices in 0..{n - 1} (or -{n}..-1)"
                )
            return len(self.indices)
        return n

    def _select(self, v: torch.Tensor) -> torch.Tensor:
        idx = self.indices
        if idx is None:
            return v
        if idx and 0 <= idx[0] and idx == list(range(idx[0], idx[0] + len(idx))):
            return v[..., idx[0] : idx[0] + len(idx)]  # a run of coordinates: a slice (a view)
        return v[..., idx]

    def _selection(self, n: int, like: torch.Tensor) -> torch.Tensor:
        """``(m, n)`` the rows of the identity that :meth:`_select` picks."""
        return self._select(torch.eye(n, dtype=like.dtype, device=like.device)).T.contiguous()

    def _difference(self, xw: torch.Tensor, owner: type[Term], stencil: Sequence[float]):
        """:func:`_affine_windows` of ``window`` = ``Σ_j stencil[j] · select(x̃_j)``.

        ``stencil`` weighs the window's states oldest first; the values come from ``window``
        itself, batched over the windows (``vmap`` is not needed for these tensor ops).
        """
        sel = self._selection(xw.shape[2], xw)
        coef = torch.stack([c * sel for c in stencil], dim=1)  # (m, k+1, n)
        values = owner.window(self, xw.transpose(0, 1), xw, xw)  # y, t: unused here
        return _affine_windows(self, owner, xw, values, coef)

    def _difference_values(self, xw: torch.Tensor, owner: type[Term]) -> torch.Tensor | None:
        """The values of :meth:`_difference` alone (its Jacobian is not built)."""
        if self.window_owner is not owner:
            return None
        return owner.window(self, xw.transpose(0, 1), xw, xw)


class Velocity(_Selecting):
    """Configuration-space velocity ``x_t - x_{t-1}`` (order 1)."""

    affine = True
    scene_free = True

    def __init__(self, name: str = "velocity", indices=None, times: Times = "all") -> None:
        super().__init__(name, order=1, indices=indices, times=times)

    def window(self, xw, y, t):
        return self._select(xw[1] - xw[0])

    def value_and_jacobian(self, xw, y, t):
        return self._difference(xw, Velocity, (-1.0, 1.0))

    def values(self, xw, y, t):
        return self._difference_values(xw, Velocity)


class Acceleration(_Selecting):
    """Configuration-space acceleration ``x_t - 2 x_{t-1} + x_{t-2}`` (order 2).

    At ``t = 1`` the window is clamped to ``(x_0, x_0, x_1)`` (there is no ``x_{-1}``), so
    the value there is ``x_1 - x_0``: a *start-from-rest* term that penalizes the first
    velocity as if the motion started at rest. Whether the demos' cost had it changes the
    weights a fit recovers: demos planned without it (an outside solver, recordings that
    do not start at rest) and fitted with it gave weights 89% off (a Panda reach), so say
    which one you mean:

    - ``from_rest=False``: steps ``2..T`` only on ``times="all"``; an explicit ``times``
      holding step 1 is an error.
    - ``from_rest=True``: keep the clamped step 1 (what ``times="all"`` always did; the
      shipped demos and recipes were made with it).
    - ``None`` (default): like ``True``, with a :class:`StartFromRestWarning` when step 1
      is active.

    Args:
        name: term name.
        indices: state coordinates (all when None).
        times: active steps.
        from_rest: see above.
    """

    affine = True
    scene_free = True
    # its steps are a function of the times and from_rest: window_data caches them by both
    steps_from_times = True

    def __init__(
        self,
        name: str = "acceleration",
        indices=None,
        times: Times = "all",
        from_rest: bool | None = None,
    ) -> None:
        super().__init__(name, order=2, indices=indices, times=times)
        self.from_rest = None if from_rest is None else bool(from_rest)
        self._warned = False

    def _times_key(self, horizon: int) -> object | None:
        key = super()._times_key(horizon)
        return None if key is None else (key, self.from_rest)

    def steps(self, horizon: int) -> torch.Tensor:
        steps = super().steps(horizon)
        if not bool((steps == 1).any()):
            return steps
        if self.from_rest is False:
            if self.times != "all":
                raise ConfigError(
                    f"{self.name}: times include step 1, whose window (x_0, x_0, x_1) is a "
                    f"start-from-rest term; drop step 1 or pass from_rest=True"
                )
            return steps[steps != 1]
        if self.from_rest is None and not self._warned:
            self._warned = True
            warnings.warn(
                f"Acceleration {self.name!r} is active at step 1, whose clamped window "
                f"(x_0, x_0, x_1) adds a start-from-rest term |x_1 - x_0|^2. If the demos "
                f"did not come from a cost with that term, the fitted weights will be wrong: "
                f"pass from_rest=False (steps 2..T; in a recipe `from_rest: false`), or "
                f"from_rest=True to keep it and silence this warning",
                StartFromRestWarning,
                stacklevel=3,
            )
        return steps

    def window(self, xw, y, t):
        return self._select(xw[2] - 2.0 * xw[1] + xw[0])

    def value_and_jacobian(self, xw, y, t):
        return self._difference(xw, Acceleration, (1.0, -2.0, 1.0))

    def values(self, xw, y, t):
        return self._difference_values(xw, Acceleration)


class StateTarget(_Selecting):
    """State coordinates relative to a target: ``scale * (x_t[indices] - target)``.

    Args:
        name: term name.
        indices: state coordinates (all when None).
        target: a fixed target (a list or tensor of the output size), or a
            tuple of two ints ``(start, stop)``: the slice ``y[start:stop]`` of the scene.
        times: active steps.
        scale: a factor; ``-1`` turns ``x ≥ target`` into the inequality form ``g ≤ 0``.
    """

    affine = True
    scene_free = True  # (where the target is fixed: see __init__)

    def __init__(
        self,
        name: str,
        indices: Sequence[int] | None = None,
        target: Sequence[float] | torch.Tensor | tuple[int, int] | None = None,
        times: Times = "final",
        scale: float = 1.0,
    ) -> None:
        super().__init__(name, order=0, indices=indices, times=times)
        self.scale = float(scale)
        if target is None:
            raise ConfigError(
                f"{name}: give a target: fixed values (a list) or a slice (start, stop) of y"
            )
        if (
            isinstance(target, tuple)
            and len(target) == 2
            and all(isinstance(v, int) for v in target)
        ):
            # Checked above: two ints (the isinstance checks in all() do not narrow).
            self.y_slice: tuple[int, int] | None = cast(tuple[int, int], target)
            self.target = None
        else:
            self.y_slice = None
            self.target = torch.as_tensor(target, dtype=torch.float64)
        # a fixed target reads no scene (a subclass's own window: the class says)
        self.scene_free = self.y_slice is None and type(self).scene_free

    def window(self, xw, y, t):
        if self.y_slice is not None:
            goal = y[self.y_slice[0] : self.y_slice[1]]
        else:
            goal = self.target.to(xw)
        return self.scale * (self._select(xw[0]) - goal)

    def _fixed_target(self) -> torch.Tensor:
        if self.target is None:  # __init__ sets exactly one of y_slice / target
            raise ConfigError(f"{self.name}: give target= or y_slice= (neither is set)")
        return self.target

    def value_and_jacobian(self, xw, y, t):
        if self.y_slice is not None:
            goal = y[:, self.y_slice[0] : self.y_slice[1]]
        else:
            goal = self._fixed_target().to(xw).expand(xw.shape[0], -1)
        coef = self.scale * self._selection(xw.shape[2], xw)[:, None, :]  # (m, 1, n)
        values = self.scale * (self._select(xw[:, 0]) - goal)
        return _affine_windows(self, StateTarget, xw, values, coef)

    def values(self, xw, y, t):
        if self.window_owner is not StateTarget:
            return None
        if self.y_slice is not None:
            goal = y[:, self.y_slice[0] : self.y_slice[1]]
        else:
            goal = self._fixed_target().to(xw).expand(xw.shape[0], -1)
        return self.scale * (self._select(xw[:, 0]) - goal)

    def output_dim(self, n: int) -> int:
        m = super().output_dim(n)
        if self.y_slice is not None:
            size = self.y_slice[1] - self.y_slice[0]
        else:
            size = self._fixed_target().numel()
        if size != m:
            raise ShapeError(
                f"term {self.name!r}: the target has {size} entries but the term selects {m} state "
                f"coordinates; make them match (indices or target / y slice)"
            )
        return m


class FinalState(StateTarget):
    """:class:`StateTarget` on the final step ``T`` only."""

    def __init__(
        self, name: str = "final_state", indices=None, target=None, scale: float = 1.0
    ) -> None:
        super().__init__(name, indices=indices, target=target, times="final", scale=scale)


class Linear(Term):
    """Affine function of the window: ``C vec(x̃_t) + c``.

    Args:
        name: term name.
        C: ``(m, (k+1) n)`` matrix acting on the flattened window (oldest state first).
        c: ``(m,)`` offset (zeros when None).
        order: window order ``k``.
        times: active steps.
    """

    affine = True
    scene_free = True

    def __init__(self, name: str, C, c=None, order: int = 0, times: Times = "all") -> None:
        self.C = torch.as_tensor(C, dtype=torch.float64)
        if self.C.ndim != 2:
            raise ShapeError(f"{name}: C must be a matrix (m, (k+1)*n), got {tuple(self.C.shape)}")
        m = self.C.shape[0]
        self.c = (
            torch.zeros(m, dtype=torch.float64)
            if c is None
            else torch.as_tensor(c, dtype=torch.float64)
        )
        if self.c.shape != (m,):
            raise ShapeError(f"{name}: c must have shape ({m},), got {tuple(self.c.shape)}")
        super().__init__(name, order=order, dim=m, times=times)

    def output_dim(self, n: int) -> int:
        if self.C.shape[1] != (self.order + 1) * n:
            raise ShapeError(
                f"term {self.name!r}: C has {self.C.shape[1]} columns, expected (k+1)*n = "
                f"{(self.order + 1) * n} for order {self.order} and n={n}"
            )
        return self.C.shape[0]

    def window(self, xw, y, t):
        return self.C.to(xw) @ xw.reshape(-1) + self.c.to(xw)

    def value_and_jacobian(self, xw, y, t):
        k1, n = xw.shape[1], xw.shape[2]
        coef = self.C.to(xw)
        values = xw.reshape(xw.shape[0], k1 * n) @ coef.T + self.c.to(xw)
        return _affine_windows(self, Linear, xw, values, coef.reshape(-1, k1, n))

    def values(self, xw, y, t):
        if self.window_owner is not Linear:
            return None
        k1, n = xw.shape[1], xw.shape[2]
        return xw.reshape(xw.shape[0], k1 * n) @ self.C.to(xw).T + self.c.to(xw)


class Function(Term):
    """Any user function of a window written in torch.

    Args:
        name: term name.
        fn: ``fn(xw, y)`` or ``fn(xw, y, t)`` with ``xw (k+1, n)``, ``y (p,)``,
            ``t`` a scalar tensor; returns ``(dim,)``. It may hold learnable tensors: an
            ``nn.Module`` (or a bound method of one) contributes its parameters.
        dim: output size.
        order: window order ``k``.
        times: active steps.
        params: further tensors ``fn`` reads (a closure's ``nn.Parameter`` s, say); those
            that require grad are this term's :meth:`~Term.learnable_parameters`.
    """

    def __init__(
        self,
        name: str,
        fn: Callable[..., torch.Tensor],
        dim: int,
        order: int = 0,
        times: Times = "all",
        params: Sequence[torch.Tensor] = (),
    ) -> None:
        super().__init__(name, order=order, dim=dim, times=times)
        self.fn = fn
        self.params = list(params)
        for i, prm in enumerate(self.params):
            if not isinstance(prm, torch.Tensor):
                raise ConfigError(f"{name}: params[{i}] must be a tensor, got {type(prm).__name__}")
        try:
            nparams = len(inspect.signature(fn).parameters)
        except (TypeError, ValueError):
            nparams = 3
        if nparams not in (2, 3):
            raise ConfigError(f"{name}: fn must take (xw, y) or (xw, y, t), it takes {nparams}")
        self._with_time = nparams == 3

    def window(self, xw, y, t):
        out = self.fn(xw, y, t) if self._with_time else self.fn(xw, y)
        return out.reshape(-1)

    def learnable_parameters(self) -> list[torch.Tensor]:
        owner = (
            self.fn if isinstance(self.fn, torch.nn.Module) else getattr(self.fn, "__self__", None)
        )
        found = list(owner.parameters()) if isinstance(owner, torch.nn.Module) else []
        return _unique([p for p in found + self.params if p.requires_grad])


def _unique(tensors: Sequence[torch.Tensor]) -> list[torch.Tensor]:
    """Tensors without repeats (by identity), in order."""
    seen: set[int] = set()
    out = []
    for t in tensors:
        if id(t) not in seen:
            seen.add(id(t))
            out.append(t)
    return out


class Scaled(Term):
    """A term multiplied by a constant: ``s · φ`` (same name, window and steps).

    A factor common to all features multiplies the cost by ``s²`` and the KKT residual by
    ``s²`` (the multipliers absorb it), so the exact fit's normalized weights are the same
    whether or not the features fit the demos exactly, and the plans' optimal set is the
    same; a planner's path does depend on the scale, so where the learned cost leaves a plan
    undetermined (a flat cost: e.g. a last state that only a 3-D reach term fixes for a
    7-joint arm) it may return another of the equally good plans. The factor keeps the
    inverse KKT QP well scaled (its solver tolerances are absolute; with ``Σ w = 1`` spread
    over hundreds of weights the unscaled gradients are ~1e-5 and the QP stops before it is
    exact). The robot experiments scale every feature by 100 (lengths in cm); recipes write
    ``scale: 100``.

    A factor on *some* features is another parametrization: it divides their normalized
    weights by ``s²`` where the features fit the demos exactly (the products ``s² w``, and
    the plans, stay), and where they do not, it changes which trade-off of the residual
    ``Σ w = 1`` selects, and so the weights and the plans
    (``tests/problem/test_scaled_invariance.py``).

    Args:
        term: the term to scale.
        factor: ``s``.
    """

    scene_free = True  # (where the wrapped term's is: see __init__)

    def __init__(self, term: Term, factor: float) -> None:
        super().__init__(term.name, order=term.order, dim=term.dim, times=term.times)
        self.term, self.factor = term, float(factor)
        self.affine = term.affine
        self.scene_free = type(self).scene_free and bool(getattr(term, "scene_free", False))

    def output_dim(self, n: int) -> int:
        return self.term.output_dim(n)

    def window(self, xw, y, t):
        return self.factor * self.term.window(xw, y, t)

    def _forwards(self) -> bool:
        # a subclass with its own window: its math is not s · (the wrapped term's)
        return self.window_owner is Scaled

    def values(self, xw, y, t):
        if not self._forwards():
            return None
        got = self.term.values(xw, y, t)
        return None if got is None else self.factor * got

    def value_and_jacobian(self, xw, y, t):
        # s · (the wrapped term's analytic form), affine or not: a recipe's `scale:` keeps
        # the robot terms' analytic derivatives (through torch.func the scaled window was
        # ~10x slower to plan; the functorch assertion that once made this affine-only was
        # fixed at its source, problem.reuse.plain_tensors)
        if not self._forwards():
            return None
        got = self.term.value_and_jacobian(xw, y, t)
        return None if got is None else (self.factor * got[0], self.factor * got[1])

    def window_hessian(self, xw, y, t, weights):
        if not self._forwards():
            return super().window_hessian(xw, y, t, weights)
        # Σ w ∇²(s φ) = Σ (s w) ∇²φ: the wrapped term's own (possibly analytic) Hessian
        return self.term.window_hessian(xw, y, t, self.factor * weights)

    def learnable_parameters(self) -> list[torch.Tensor]:
        return self.term.learnable_parameters()

    def scene_slices(self) -> list[tuple[int, int]]:
        # the wrapped term's: Problem checks them against y, the planner reads them (a
        # scene slice set on the wrapped term after it was made, too)
        return self.term.scene_slices()
