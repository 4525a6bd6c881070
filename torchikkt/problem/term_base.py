"""The base of features and constraints: :class:`Term`, :class:`TermValue`, :func:`resolve_times`.

A :class:`Term` is the one small base class behind cost features ``φ_t``,
equality constraints ``h_t = 0`` and inequality constraints ``g_t ≤ 0``. A
subclass says its window order ``k``, its output size ``m`` and implements
:meth:`Term.window` for a *single* window; batching over demos and steps and the
Jacobians come from ``torch.func``, so ``window`` must be written in torch
without in-place writes to its inputs or Python control flow on tensor values.
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping, Sequence
from typing import Any, ClassVar

import torch
from torch.func import hessian, vmap

from .._checks import as_int
from .._clock import load_transforms
from ..errors import ConfigError, ShapeError
from .reuse import made_in_transform
from .shared import SharedSource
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
        scene_free: whether the term's value does not read the scene ``y`` (a
            capability, default ``False``). The planner then evaluates an affine term's
            offset once per preparation instead of per call, and evaluates it again when
            the entries of a tensor among the term's attributes (lists, dicts, nested
            terms, modules: four levels deep; a deeper term is evaluated on every call)
            change (replaced, written in place, through ``.data`` or by a fused
            optimizer step alike) or a plain attribute (a number, a string, a numpy
            array, a list of them) changes. A subclass that overrides :meth:`window`,
            :meth:`values`, :meth:`value_and_jacobian` or :meth:`evaluate` without
            setting ``scene_free`` in its own body gets ``False`` again.
        window_owner: the class whose :meth:`window` this class evaluates: the nearest class
            of its MRO that defines ``window`` (set for every subclass, read-only by
            convention). An analytic form written for one class's window (its
            :meth:`value_and_jacobian`, a translation into another modelling language) holds
            for a subclass only while the subclass's ``window_owner`` is that class.
        steps_from_times: whether :meth:`steps` is the base rule (``times`` resolved by
            :func:`resolve_times`), or a function of what ``_times_key`` holds, so
            :meth:`window_data` may cache per time specification (a capability, default
            ``True``). A subclass that overrides :meth:`steps` without setting it in its own
            body gets ``False`` (its steps are then asked every time).
    """

    affine: bool = False
    scene_free: bool = False
    window_owner: ClassVar[type[Term]]
    steps_from_times: ClassVar[bool] = True

    def __init_subclass__(cls, **kwargs) -> None:
        super().__init_subclass__(**kwargs)
        if "window" in cls.__dict__:
            cls.window_owner = cls
            if "affine" not in cls.__dict__:
                cls.affine = False
        evaluates = ("window", "values", "value_and_jacobian", "evaluate")
        if any(k in cls.__dict__ for k in evaluates) and "scene_free" not in cls.__dict__:
            cls.scene_free = False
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

    def shared_pass(self) -> tuple[SharedSource, tuple[Hashable, ...]] | None:
        """The pass this term shares with others, ``(source, items)``, or None (the default).

        A capability of order-0 terms (:mod:`torchikkt.problem.shared`): a term that computes
        its values and derivatives from the results of ``source`` for ``items`` (the robot
        terms: the kinematics of their frames) returns them here, and implements
        :meth:`from_shared` and :meth:`hessian_from_shared` with the same numbers as
        :meth:`value_and_jacobian` and :meth:`window_hessian`.
        """
        return None

    def from_shared(
        self,
        parts: list[object],
        x: torch.Tensor,
        y: torch.Tensor,
        *,
        jacobian: bool,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Values ``(N, m)`` and (with ``jacobian``) Jacobian ``(N, m, n)`` on ``N`` states.

        Only for a term whose :meth:`shared_pass` is not None.

        Args:
            parts: the results of the shared source for this term's items, on these rows.
            x: ``(N, n)`` the states of the rows (order 0: one state per window).
            y: ``(N, p)`` their scenes.
            jacobian: also the Jacobian (the parts then hold what derivatives need).
        """
        raise NotImplementedError(f"{type(self).__name__} shares no pass")

    def hessian_from_shared(
        self, parts: list[object], y: torch.Tensor, weights: torch.Tensor
    ) -> torch.Tensor | None:
        """``Σ_i w_i ∇² term_i`` per row ``(N, n, n)`` from shared parts computed with
        derivatives, or None where the term has no such form (then :meth:`window_hessian`)."""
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
