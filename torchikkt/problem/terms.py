"""Features and constraints: functions of one k-order window, active on chosen steps.

A :class:`Term` is the one small base class behind cost features ``φ_t``,
equality constraints ``h_t = 0`` and inequality constraints ``g_t ≤ 0``. A
subclass says its window order ``k``, its output size ``m`` and implements
:meth:`Term.window` for a *single* window; batching over demos and steps and the
Jacobians come from ``torch.func``, so ``window`` must be written in torch
without in-place writes to its inputs or Python control flow on tensor values.
"""

from __future__ import annotations

import inspect
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any, ClassVar, cast

import torch
from torch.func import hessian, vmap

from .._checks import as_int
from .._clock import load_transforms
from ..errors import ConfigError, ShapeError, StartFromRestWarning
from .reuse import made_in_transform
from .windows import WindowJacobian, evaluate_windows, window_index

Times = str | int | Sequence[int] | range | slice | Mapping[str, int]


def _step_range(start: Any, stop: Any, every: Any, given: Any, horizon: int) -> list[int]:
    """The steps ``start..stop`` (both included) every ``every`` steps (negative ends count
    from the end, as single steps do)."""
    what = f"times {given!r}"
    a, b = as_int(start, f"{what}: from"), as_int(stop, f"{what}: to")
    k = as_int(every, f"{what}: step")
    a, b = (horizon + 1 + a if a < 0 else a), (horizon + 1 + b if b < 0 else b)
    if k < 1 or a > b:
        raise ConfigError(
            f"{what} is an empty range (from {a} to {b}, step {k}); ranges include both "
            f'ends and go up: e.g. {{from: 1, to: {horizon}}} or "1:{horizon}"'
        )
    return list(range(a, b + 1, k))


def resolve_times(times: Times, horizon: int) -> torch.Tensor:
    """Turn a time specification into sorted unique steps in ``1..T``.

    Args:
        times: ``"all"`` (1..T), ``"final"`` (T), an int (negative counts from
            the end: -1 is T), a sequence of ints, a ``range`` or a ``slice``
            over ``1..T``, or an inclusive range of steps as recipes write it:
            ``"1:15"`` or ``{from: 1, to: 15}`` (steps 1 to 15, both included;
            ``"1:15:2"`` / ``{from: 1, to: 15, step: 2}`` every other step).
        horizon: ``T``.

    Returns:
        Long tensor ``(R,)``.

    Raises:
        ConfigError: for an unknown string or a step outside ``1..T``.
    """
    if isinstance(times, Mapping):
        unknown = sorted(set(times) - {"from", "to", "step"})
        if unknown or "from" not in times or "to" not in times:
            raise ConfigError(
                f"times {dict(times)!r}: a range has keys from and to (both included) and an "
                f"optional step, e.g. {{from: 1, to: {horizon}}}"
            )
        times = _step_range(times["from"], times["to"], times.get("step", 1), times, horizon)
    elif isinstance(times, str):
        if times == "all":
            return torch.arange(1, horizon + 1)
        if times == "final":
            return torch.tensor([horizon])
        parts = times.split(":")
        if len(parts) in (2, 3) and all(p.strip().lstrip("-").isdigit() for p in parts):
            nums = [int(p) for p in parts] + ([] if len(parts) == 3 else [1])
            times = _step_range(nums[0], nums[1], nums[2], times, horizon)
        else:
            raise ConfigError(
                f"times must be 'all', 'final', an int, a list of ints or an inclusive range "
                f"('1:{horizon}' or {{from: 1, to: {horizon}}}), got {times!r}"
            )
    if isinstance(times, slice):
        return torch.arange(1, horizon + 1)[times]
    if hasattr(times, "tolist"):  # numpy / torch arrays and scalars
        times = times.tolist()
    items = list(times) if isinstance(times, (Sequence, range)) else [times]
    steps = []
    for given in items:
        s = as_int(given, "times (a time step)")
        s = horizon + 1 + s if s < 0 else s
        if not 1 <= s <= horizon:
            raise ConfigError(
                f"time step {given} is outside 1..{horizon}"
                + (f" (it counts from the end: {given} is step {s})" if s != given else "")
                + f"; steps count from 1 (x_0 is fixed), -1 is the final step T and "
                f"-{horizon} the first; give a step in 1..{horizon} or -{horizon}..-1"
            )
        steps.append(s)
    return torch.tensor(sorted(set(steps)), dtype=torch.long)


class Term:
    """Base class of features and constraints.

    Args:
        name: Unique name (used in reports and weight tables).
        order: Window order ``k``: the term reads ``x_{t-k} … x_t``.
        dim: Output size ``m`` (``None`` when it follows the state size; then
            override :meth:`output_dim`).
        times: Steps where the term is active (see :func:`resolve_times`).

    Attributes:
        affine: whether :meth:`window` is ``A(t) vec(xw) + b(y, t)``: affine in the window
            with a Jacobian that does not depend on the scene (a capability, default
            ``False``). Solvers then compute its Jacobian once and skip its second
            derivatives. A subclass that overrides :meth:`window` without setting
            ``affine`` in its own body gets ``False`` again (so a nonlinear window never
            inherits the flag of an affine parent).
        window_owner: the class whose :meth:`window` this class evaluates: the nearest class
            of its MRO that defines ``window`` (set for every subclass, read-only by
            convention). An analytic form written for one class's window (its
            :meth:`value_and_jacobian`, a translation into another modelling language) holds
            for a subclass only while the subclass's ``window_owner`` is that class.
        steps_from_times: whether :meth:`steps` is the base rule (``times`` resolved by
            :func:`resolve_times`), so :meth:`window_data` may cache per time specification
            (a capability, default ``True``). A subclass that overrides :meth:`steps` without
            setting it in its own body gets ``False`` (its steps are then asked every time).
    """

    affine: bool = False
    window_owner: ClassVar[type[Term]]
    steps_from_times: ClassVar[bool] = True

    def __init_subclass__(cls, **kwargs) -> None:
        super().__init_subclass__(**kwargs)
        if "window" in cls.__dict__:
            cls.window_owner = cls
            if "affine" not in cls.__dict__:
                cls.affine = False
        if "steps" in cls.__dict__ and "steps_from_times" not in cls.__dict__:
            cls.steps_from_times = False

    def __init__(self, name: str, *, order: int, dim: int | None, times: Times = "all") -> None:
        if not isinstance(name, str) or not name:
            raise ConfigError(f"a term name must be a non-empty string, got {name!r}")
        order = as_int(order, f"{name}: window order")
        if order < 0:
            raise ConfigError(f"{name}: window order must be ≥ 0, got {order}")
        self.name = name
        self.order = order
        self.dim = dim
        self.times = times

    def window(self, xw: torch.Tensor, y: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Value of the term on one window.

        Args:
            xw: ``(k+1, n)`` states ``x_{t-k} … x_t``.
            y: ``(p,)`` scene parameters.
            t: scalar time step (float tensor), for time-dependent terms.

        Returns:
            ``(m,)``.
        """
        raise NotImplementedError

    def values(self, xw: torch.Tensor, y: torch.Tensor, t: torch.Tensor) -> torch.Tensor | None:
        """Analytic values ``(N, m)`` on ``N`` windows at once, or None (the default).

        A capability for value-only evaluations (``evaluate(..., jacobian=False)``, e.g. the
        planner's line search): a term that can compute its values batched without its
        derivatives returns them here. None falls back to :meth:`value_and_jacobian` (its
        values) and then to ``torch.func`` over :meth:`window`.

        Args:
            xw: ``(N, k+1, n)`` windows.
            y: ``(N, p)`` their scenes.
            t: ``(N,)`` their time steps (float).
        """
        return None

    def value_and_jacobian(
        self, xw: torch.Tensor, y: torch.Tensor, t: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Analytic value and Jacobian on ``N`` windows at once, or None (the default).

        A capability: a term that knows its derivatives (the robot terms: geometric
        Jacobians from the kinematic chain) returns them here, and
        :func:`~torchikkt.problem.windows.evaluate_windows` uses them instead of
        ``torch.func`` over :meth:`window`. Returning None (also for a configuration the
        term has no analytic form for) selects ``torch.func``.

        Args:
            xw: ``(N, k+1, n)`` windows.
            y: ``(N, p)`` their scenes.
            t: ``(N,)`` their time steps (float).

        Returns:
            ``values (N, m)`` and ``jacobian (N, m, k+1, n)``, or None.
        """
        return None

    def output_dim(self, n: int) -> int:
        """Output size ``m`` for state size ``n``."""
        if self.dim is None:
            raise NotImplementedError(f"{type(self).__name__} must set dim or override output_dim")
        return self.dim

    def steps(self, horizon: int) -> torch.Tensor:
        """Active steps ``(R,)`` for horizon ``T``.

        Resolved once per horizon and time specification (a planner asks on every
        evaluation); a list of times is compared by its entries, so editing it in place
        is seen.
        """
        key = self._times_key(horizon)
        cache = None if key is None else self.__dict__.setdefault("_steps_cache", {})
        if cache is None:
            return resolve_times(self.times, horizon)
        got = cache.get(key)
        if got is None:
            got = resolve_times(self.times, horizon)
            if made_in_transform(got):  # not cached: it belongs to a torch.func transform
                return got
            cache[key] = got
            if len(cache) > 8:
                cache.pop(next(iter(cache)))
        return got.clone()

    def _times_key(self, horizon: int) -> object | None:
        """A hashable key of the resolved times (None: resolve them every time)."""
        times = self.times
        if getattr(self, "__dict__", None) is None:  # a subclass with __slots__
            return None
        if isinstance(times, (str, int, range)):
            return (horizon, times)
        if isinstance(times, (list, tuple)) and all(type(s) is int for s in times):
            return (horizon, type(times), tuple(times))
        return None  # slices, arrays, tensors

    def window_data(
        self, horizon: int, device: torch.device, dtype: torch.dtype
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The active steps ``(R,)``, their window index ``(R, k+1)`` and the steps as floats
        ``(R,)`` (the ``t`` of :meth:`window`), on ``device``.

        Cached per horizon, time specification, order, device and dtype where
        :meth:`steps` is the base one (a subclass that overrides it is asked every time):
        the tensors are shared, callers must not write into them.
        """
        key = self._times_key(horizon) if self.steps_from_times else None
        cache = None if key is None else self.__dict__.setdefault("_window_cache", {})
        full = (key, self.order, device, dtype)
        got = None if cache is None else cache.get(full)
        if got is None:
            steps = self.steps(horizon).to(device)
            got = (steps, window_index(steps, self.order), steps.to(dtype))
            if cache is not None and not made_in_transform(*got):
                cache[full] = got
                if len(cache) > 8:
                    cache.pop(next(iter(cache)))
        return got

    def learnable_parameters(self) -> list[torch.Tensor]:
        """The tensors of this term that require grad (learnable constraint parameters).

        A term that is also an ``nn.Module`` returns its parameters that require grad; a
        :class:`Function` those of its function (a module, a module's bound method, or the
        ``params`` it was given). The KKT loss then differentiates with respect to them and
        :func:`torchikkt.kkt.fit_joint` fits them. Default: none.
        """
        if isinstance(self, torch.nn.Module):
            return [p for p in torch.nn.Module.parameters(self) if p.requires_grad]
        return []

    def scene_slices(self) -> list[tuple[int, int]]:
        """The ``(start, stop)`` slices of the scene vector ``y`` the term reads.

        :class:`Problem` checks them against ``p``, so a slice beyond ``y`` is an error
        instead of a silently broadcast column. The default finds a ``y_slice`` tuple and
        attributes with integer ``start`` / ``stop`` that are scene slices (such as
        :class:`~torchikkt.robot.SceneSlice`); override it when a term reads ``y`` otherwise.
        """
        out = []
        ys = getattr(self, "y_slice", None)
        if isinstance(ys, tuple) and len(ys) == 2:
            out.append((int(ys[0]), int(ys[1])))
        for value in vars(self).values():
            if type(value).__name__ == "SceneSlice":
                out.append((int(value.start), int(value.stop)))
        return out

    def evaluate(self, x: torch.Tensor, y: torch.Tensor, *, jacobian: bool = True) -> TermValue:
        """Evaluate on a batch of trajectories.

        Args:
            x: ``(B, T+1, n)``.
            y: ``(B, p)``.
            jacobian: also compute the block-sparse Jacobian.

        Returns:
            A :class:`TermValue` with values ``(B, R, m)``.
        """
        steps, index, t = self.window_data(x.shape[1] - 1, x.device, x.dtype)
        try:
            values, jac = evaluate_windows(
                self.window,
                x,
                y,
                steps,
                self.order,
                self.output_dim(x.shape[2]),
                jacobian=jacobian,
                analytic=self.value_and_jacobian,
                analytic_values=self.values,
                index=index,
                t=t,
            )
        except ShapeError as err:
            if f"{self.name!r}" in str(err):
                raise
            raise ShapeError(f"term {self.name!r} ({type(self).__name__}): {err}") from None
        return TermValue(self, steps, values, jac)

    def window_hessian(
        self, xw: torch.Tensor, y: torch.Tensor, t: torch.Tensor, weights: torch.Tensor
    ) -> torch.Tensor:
        """Weighted sum of the second derivatives of the term per window.

        .. math::

            H_j = \\sum_i w_{j,i} \\nabla^2_{\\tilde x} \\phi_i(\\tilde x_j, y_j, t_j)

        The default differentiates :meth:`window` twice with ``torch.func``; a subclass with
        known structure (e.g. analytic kinematics) may override it.

        Args:
            xw: ``(N, k+1, n)`` windows.
            y: ``(N, p)`` the scene of each window.
            t: ``(N,)`` the time step of each window (float).
            weights: ``(N, m)`` weights ``w``.

        Returns:
            ``(N, (k+1) n, (k+1) n)``.
        """
        n_win, k1, n = xw.shape
        if n_win == 0:
            return xw.new_zeros(0, k1 * n, k1 * n)
        window = self.window

        def scalar(z: torch.Tensor, yy: torch.Tensor, tt: torch.Tensor, ww: torch.Tensor):
            return (window(z.reshape(k1, n), yy, tt).reshape(-1) * ww).sum()

        load_transforms()
        out: torch.Tensor = vmap(hessian(scalar))(xw.reshape(n_win, k1 * n), y, t, weights)
        return out

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(name={self.name!r}, order={self.order}, times={self.times!r})"
        )


Term.window_owner = Term


class TermValue:
    """A term evaluated on a batch: ``values (B, R, m)``, ``steps (R,)``, Jacobian."""

    __slots__ = ("term", "steps", "values", "jacobian")

    def __init__(
        self,
        term: Term,
        steps: torch.Tensor,
        values: torch.Tensor,
        jacobian: WindowJacobian | None,
    ) -> None:
        self.term = term
        self.steps = steps
        self.values = values
        self.jacobian = jacobian

    def required_jacobian(self) -> WindowJacobian:
        """The Jacobian of an evaluation with ``jacobian=True``.

        Raises:
            ShapeError: the term returned none (a subclass whose ``evaluate`` ignores
                ``jacobian=True``; it must return a :class:`WindowJacobian` then).
        """
        if self.jacobian is None:
            raise ShapeError(
                f"term {self.term.name!r} ({type(self.term).__name__}) gave no Jacobian "
                f"from evaluate(x, y, jacobian=True); a Term subclass that overrides evaluate "
                f"must return one then"
            )
        return self.jacobian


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
        return v if self.indices is None else v[..., self.indices]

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


class Velocity(_Selecting):
    """Configuration-space velocity ``x_t - x_{t-1}`` (order 1)."""

    affine = True

    def __init__(self, name: str = "velocity", indices=None, times: Times = "all") -> None:
        super().__init__(name, order=1, indices=indices, times=times)

    def window(self, xw, y, t):
        return self._select(xw[1] - xw[0])

    def value_and_jacobian(self, xw, y, t):
        return self._difference(xw, Velocity, (-1.0, 1.0))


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

    A factor common to all features multiplies the cost by ``s²`` and changes neither the
    normalized weights nor any plan, but it keeps the inverse KKT QP well scaled (its
    solver tolerances are absolute; with ``Σ w = 1`` spread over hundreds of weights the
    unscaled gradients are ~1e-5 and the QP stops before it is exact). The robot
    experiments scale every feature by 100 (lengths in cm); recipes write ``scale: 100``.

    Args:
        term: the term to scale.
        factor: ``s``.
    """

    def __init__(self, term: Term, factor: float) -> None:
        super().__init__(term.name, order=term.order, dim=term.dim, times=term.times)
        self.term, self.factor = term, float(factor)
        self.affine = term.affine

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
