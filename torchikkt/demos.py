"""Demonstration sets: validated trajectories with their scene parameters.

A :class:`DemoSet` holds ``D`` demonstrated trajectories ``x`` of shape ``(D, T+1, n)``
(each one includes its start state ``x_0``) and the scene parameters ``y`` of shape
``(D, p)`` that each demonstration was recorded under (``p`` may be 0). It is checked once,
when it is built; everything downstream may trust its shapes, dtype and finiteness.

File format
-----------
:meth:`DemoSet.save` writes an uncompressed ``.npz`` archive (exactly at the path given; no
suffix is appended) and :meth:`DemoSet.load` reads it back with ``allow_pickle=False``.
Schema ``torchikkt.demos``, version 1:

| key             | dtype      | shape        | meaning                                 |
|-----------------|------------|--------------|-----------------------------------------|
| `schema`        | str        | ()           | always `"torchikkt.demos"`              |
| `version`       | int64      | ()           | schema version, `1`                     |
| `x`             | float32/64 | (D, T+1, n)  | trajectories; `x[:, 0]` is `x_0`        |
| `y`             | as `x`     | (D, p)       | scene parameters; `p` may be 0          |
| `dt`            | float64    | ()           | time step (s); NaN means unknown        |
| `names`         | str        | (D,) or (0,) | unique demo names; empty: none          |
| `y_field_names` | str        | (F,)         | names of column slices of `y`, in order |
| `y_field_sizes` | int64      | (F,)         | their widths; sum to `p` if `F > 0`     |
| `x_names`       | str        | (n,) or (0,) | state dimension names; empty: none      |

Readers reject a file whose ``schema`` differs or whose ``version`` is newer than they know,
and ignore keys they do not know. The dtype of ``x`` and ``y`` survives a round trip.

:class:`DemoDataset` and :func:`collate_demos` feed a :class:`DemoSet` to a
:class:`torch.utils.data.DataLoader`.
"""

from __future__ import annotations

import math
import numbers
import operator
import os
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from .errors import (
    DemoValidationError,
    InputFileError,
    NonFiniteError,
    SchemaError,
    ShapeError,
)
from .io import atomic_write

__all__ = [
    "SCHEMA_NAME",
    "SCHEMA_VERSION",
    "DemoDataset",
    "DemoSet",
    "collate_demos",
]

SCHEMA_NAME = "torchikkt.demos"
"""Value of the ``schema`` key in a saved demo file."""

SCHEMA_VERSION = 1
"""The newest ``version`` of the demo file schema this module reads and the one it writes."""

_FLOAT_DTYPES = (torch.float32, torch.float64)


# --------------------------------------------------------------------------------------------
# validation helpers
# --------------------------------------------------------------------------------------------


def _as_float_tensor(value: Any, field: str) -> torch.Tensor:
    """Convert ``value`` to a float32/float64 tensor, rejecting every other dtype.

    Tensors keep their dtype and device; numpy arrays keep float32/float64 and share memory;
    nested lists become float64 arrays.

    Raises:
        ShapeError: if the dtype is not float32/float64 or ``value`` is not array-like.
    """
    if isinstance(value, torch.Tensor):
        if value.dtype not in _FLOAT_DTYPES:
            raise ShapeError(
                f"{field} must hold float32 or float64 values, got a tensor of dtype "
                f"{value.dtype}. Fix: pass {field}.double() (or .to(torch.float32))."
            )
        return value
    try:
        arr = np.asarray(value)
    except (ValueError, TypeError) as exc:
        raise ShapeError(
            f"{field} must be a float tensor or array, got {type(value).__name__} that numpy "
            f"cannot turn into a rectangular array ({exc}). Fix: pass a float array whose "
            "demos all have the same length."
        ) from exc
    if arr.dtype not in (np.float32, np.float64):
        raise ShapeError(
            f"{field} must hold float32 or float64 values, got dtype {arr.dtype}. "
            f"Fix: convert it first, e.g. {field}.astype(float) or "
            f"np.asarray({field}, dtype=float)."
        )
    if not isinstance(value, np.ndarray):
        # Non-array input (lists, scalars) carries no dtype intent: default to float64.
        arr = arr.astype(np.float64, copy=False)
    return torch.as_tensor(arr)


def _demo_label(d: int, names: tuple[str, ...] | None) -> str:
    return f"demo {d} ({names[d]!r})" if names is not None else f"demo {d}"


def _check_finite_x(x: torch.Tensor, names: tuple[str, ...] | None) -> None:
    finite = torch.isfinite(x.detach())
    if bool(finite.all()):
        return
    bad = ~finite  # (D, T+1, n)
    bad_dt = bad.any(dim=2)  # (D, T+1)
    bad_demos = bad_dt.any(dim=1).nonzero().flatten().tolist()
    d = bad_demos[0]
    t = int(bad_dt[d].nonzero()[0, 0])
    dims = bad[d, t].nonzero().flatten().tolist()
    value = x[d, t, dims[0]].item()
    raise NonFiniteError(
        f"x must be finite, but {_demo_label(d, names)} holds {value} at time step {t} "
        f"(state dims {dims}); {len(bad_demos)} demo(s) affected in all: {bad_demos[:10]}"
        f"{' ...' if len(bad_demos) > 10 else ''}. Fix: repair or drop those demos "
        "before building the DemoSet."
    )


def _check_finite_y(
    y: torch.Tensor, names: tuple[str, ...] | None, y_fields: tuple[tuple[str, int], ...]
) -> None:
    finite = torch.isfinite(y.detach())
    if bool(finite.all()):
        return
    bad = ~finite  # (D, p)
    bad_demos = bad.any(dim=1).nonzero().flatten().tolist()
    d = bad_demos[0]
    cols = bad[d].nonzero().flatten().tolist()
    where = f"column {cols[0]}"
    start = 0
    for fname, size in y_fields:
        if start <= cols[0] < start + size:
            where += f" (field {fname!r})"
            break
        start += size
    raise NonFiniteError(
        f"y must be finite, but {_demo_label(d, names)} holds {y[d, cols[0]].item()} at "
        f"{where}; {len(bad_demos)} demo(s) affected in all: {bad_demos[:10]}"
        f"{' ...' if len(bad_demos) > 10 else ''}. Fix: repair or drop those demos "
        "before building the DemoSet."
    )


def _check_dt(dt: Any) -> float | None:
    if dt is None:
        return None
    if isinstance(dt, bool) or not isinstance(dt, numbers.Real):
        raise DemoValidationError(
            f"dt must be a positive float (seconds) or None, got {type(dt).__name__} {dt!r}. "
            "Fix: pass e.g. dt=0.01, or dt=None when the time step is unknown."
        )
    value = float(dt)
    if not (math.isfinite(value) and value > 0.0):
        raise DemoValidationError(
            f"dt must be a positive finite float, got {value}. Fix: pass the time step "
            "between consecutive states in seconds, or dt=None when it is unknown."
        )
    return value


def _check_str_tuple(value: Any, field: str, length: int, what: str) -> tuple[str, ...] | None:
    if value is None:
        return None
    if isinstance(value, (str, bytes)) or not isinstance(value, Iterable):
        raise DemoValidationError(
            f"{field} must be a sequence of {length} str (one per {what}), got "
            f"{type(value).__name__} {value!r}. Fix: pass e.g. a list or tuple of str."
        )
    items = tuple(value)
    if len(items) != length:
        raise DemoValidationError(
            f"{field} must hold one name per {what}: expected {length}, got {len(items)}. "
            f"Fix: pass exactly {length} names, or {field}=None."
        )
    out = []
    for i, item in enumerate(items):
        if not isinstance(item, str) or not item or "\x00" in item:
            raise DemoValidationError(
                f"{field}[{i}] must be a non-empty str without NUL characters, got "
                f"{type(item).__name__} {item!r}. Fix: give every {what} a readable name."
            )
        out.append(str(item))
    dups = sorted(k for k, c in Counter(out).items() if c > 1)
    if dups:
        raise DemoValidationError(
            f"{field} must be unique, got duplicates {dups}. Fix: rename them, e.g. by "
            "appending an index."
        )
    return tuple(out)


def _check_y_fields(value: Any, p: int) -> tuple[tuple[str, int], ...]:
    if value is None:
        return ()
    if isinstance(value, Mapping):
        value = list(value.items())
    if isinstance(value, (str, bytes)) or not isinstance(value, Iterable):
        raise DemoValidationError(
            f"y_fields must be a sequence of (name, size) pairs, got {type(value).__name__} "
            f"{value!r}. Fix: pass e.g. (('goal', 2), ('obstacle', 3))."
        )
    fields: list[tuple[str, int]] = []
    for i, pair in enumerate(value):
        try:
            name, size = pair
        except (TypeError, ValueError):
            raise DemoValidationError(
                f"y_fields[{i}] must be a (name, size) pair, got {pair!r}. "
                "Fix: pass e.g. ('goal', 2)."
            ) from None
        if not isinstance(name, str) or not name or "\x00" in name:
            raise DemoValidationError(
                f"y_fields[{i}] name must be a non-empty str without NUL characters, got "
                f"{name!r}. Fix: give the field a readable name."
            )
        try:
            if isinstance(size, bool):
                raise TypeError
            size_int = operator.index(size)
        except TypeError:
            raise DemoValidationError(
                f"y_fields[{i}] ({name!r}) size must be a positive int, got "
                f"{type(size).__name__} {size!r}. Fix: pass the number of columns of y it spans."
            ) from None
        if size_int <= 0:
            raise DemoValidationError(
                f"y_fields[{i}] ({name!r}) size must be a positive int, got {size_int}. "
                "Fix: drop empty fields."
            )
        fields.append((str(name), size_int))
    names = [f for f, _ in fields]
    dups = sorted(k for k, c in Counter(names).items() if c > 1)
    if dups:
        raise DemoValidationError(
            f"y_fields names must be unique, got duplicates {dups}. Fix: rename them."
        )
    total = sum(s for _, s in fields)
    if fields and total != p:
        raise DemoValidationError(
            f"y_fields sizes must sum to p = y.shape[1] = {p}, got {total} from {fields}. "
            "Fix: make the fields cover the columns of y exactly, in order."
        )
    return tuple(fields)


# --------------------------------------------------------------------------------------------
# DemoSet
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False, repr=False)
class DemoSet:
    """A validated set of ``D`` demonstrations.

    Building one checks everything once; a ``DemoSet`` that exists is well formed. Inputs may
    be tensors, numpy arrays or nested lists. Tensors keep their dtype and device and numpy
    arrays their dtype (both are stored without a copy where possible, so do not modify them
    in place afterwards); lists become float64. Only float32 and float64 are accepted; ``y``
    is cast to the dtype and device of ``x``.

    Attributes:
        x: Trajectories, shape ``(D, T+1, n)``, including the start state ``x_0`` at
            ``x[:, 0]``; ``D >= 1`` and ``T >= 1``.
        y: Scene parameters, shape ``(D, p)``; ``p`` may be 0. ``None`` means ``p = 0``.
        dt: Time step between consecutive states in seconds, or ``None`` when unknown.
        names: One unique, non-empty name per demo, or ``None``.
        y_fields: Named consecutive slices of ``y`` as ``(name, size)`` pairs, in column
            order; when given, the sizes sum to ``p``. A mapping ``{name: size}`` is accepted.
        x_names: One unique, non-empty name per state dimension, or ``None``.

    Raises:
        ShapeError: ``x`` or ``y`` has a non-float dtype (int, bool, complex, float16) or the
            wrong number of dimensions or sizes.
        NonFiniteError: ``x`` or ``y`` holds NaN or inf (the message names the demo and the
            first bad time step or column).
        DemoValidationError: any other problem (``dt``, ``names``, ``y_fields``, ``x_names``).
    """

    x: torch.Tensor
    y: torch.Tensor = None  # type: ignore[assignment]  # None -> zeros (D, 0)
    dt: float | None = None
    names: tuple[str, ...] | None = None
    y_fields: tuple[tuple[str, int], ...] = ()
    x_names: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        x = _as_float_tensor(self.x, "x")
        if x.ndim != 3:
            raise ShapeError(
                f"x must have shape (D, T+1, n) (3-D), got shape {tuple(x.shape)} "
                f"({x.ndim}-D). Fix: for a single demo use x[None]; stack several with "
                "torch.stack."
            )
        D, T1, n = x.shape
        if D < 1:
            raise ShapeError(
                f"x must hold at least one demonstration, got shape {tuple(x.shape)}. "
                "Fix: check the index or slice that selected the demos."
            )
        if T1 < 2:
            raise ShapeError(
                f"x must hold at least two states per demo (x_0 and x_1; T+1 >= 2), got "
                f"shape {tuple(x.shape)}. Fix: include the start state x_0 and at least one "
                "more step."
            )
        if n < 1:
            raise ShapeError(
                f"x must have at least one state dimension, got shape {tuple(x.shape)}."
            )
        if self.y is None:
            y = x.new_zeros((D, 0))
        else:
            y = _as_float_tensor(self.y, "y")
            if y.ndim != 2:
                hint = (
                    " Fix: for one parameter per demo use y[:, None]."
                    if y.ndim == 1 and y.shape[0] == D
                    else " Fix: pass one row of parameters per demo, or y=None for none."
                )
                raise ShapeError(
                    f"y must have shape (D, p) (2-D) with D = {D}, got shape "
                    f"{tuple(y.shape)} ({y.ndim}-D).{hint}"
                )
            if y.shape[0] != D:
                raise ShapeError(
                    f"y must have one row per demo: expected y.shape[0] == D = {D} (from x), "
                    f"got shape {tuple(y.shape)}. Fix: pass the parameters of every demo in x, "
                    "in the same order."
                )
            y = y.to(dtype=x.dtype, device=x.device)
        names = _check_str_tuple(self.names, "names", D, "demo")
        y_fields = _check_y_fields(self.y_fields, y.shape[1])
        _check_finite_x(x, names)
        _check_finite_y(y, names, y_fields)
        object.__setattr__(self, "x", x)
        object.__setattr__(self, "y", y)
        object.__setattr__(self, "dt", _check_dt(self.dt))
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "y_fields", y_fields)
        object.__setattr__(
            self, "x_names", _check_str_tuple(self.x_names, "x_names", n, "state dimension")
        )

    # ---------------------------------------------------------------- shape properties

    @property
    def D(self) -> int:
        """Number of demonstrations."""
        return int(self.x.shape[0])

    @property
    def T(self) -> int:
        """Horizon: number of steps after ``x_0`` (``x.shape[1] - 1``)."""
        return int(self.x.shape[1]) - 1

    @property
    def n(self) -> int:
        """State dimension."""
        return int(self.x.shape[2])

    @property
    def p(self) -> int:
        """Number of scene parameters per demo (may be 0)."""
        return int(self.y.shape[1])

    @property
    def dtype(self) -> torch.dtype:
        """The dtype of ``x`` and ``y`` (float32 or float64)."""
        return self.x.dtype

    @property
    def device(self) -> torch.device:
        """The device of ``x`` and ``y``."""
        return self.x.device

    def __len__(self) -> int:
        return self.D

    def __repr__(self) -> str:
        parts = [
            f"D={self.D}",
            f"T={self.T}",
            f"n={self.n}",
            f"p={self.p}",
            f"dtype={self.dtype}",
            f"device={self.device}",
            f"dt={self.dt}",
        ]
        if self.names is not None:
            shown = ", ".join(repr(s) for s in self.names[:3])
            parts.append(f"names=({shown}{', ...' if self.D > 3 else ''})")
        if self.y_fields:
            parts.append(f"y_fields={self.y_fields}")
        if self.x_names is not None:
            parts.append(f"x_names={self.x_names}")
        return f"DemoSet({', '.join(parts)})"

    def _replace(self, **changes: Any) -> DemoSet:
        fields: dict[str, Any] = {
            "x": self.x,
            "y": self.y,
            "dt": self.dt,
            "names": self.names,
            "y_fields": self.y_fields,
            "x_names": self.x_names,
        }
        fields.update(changes)
        return DemoSet(**fields)

    # ---------------------------------------------------------------- selection

    def _positions(self, idx: Any) -> torch.Tensor:
        """Turn an index into a 1-D int64 tensor of non-negative positions in ``[0, D)``."""
        if isinstance(idx, slice):
            return torch.tensor(range(self.D)[idx], dtype=torch.long)
        if isinstance(idx, torch.Tensor):
            t = idx.detach().cpu()
        else:
            try:
                t = torch.as_tensor(np.asarray(idx))
            except (TypeError, ValueError, RuntimeError) as exc:
                raise TypeError(
                    f"DemoSet indices must be int, slice, list, array or tensor; got "
                    f"{type(idx).__name__}."
                ) from exc
        if t.ndim > 1:
            raise IndexError(f"DemoSet indices must be 0-D or 1-D, got shape {tuple(t.shape)}.")
        if t.dtype == torch.bool:
            if t.numel() != self.D:
                raise IndexError(
                    f"a boolean mask over a DemoSet must have length D = {self.D}, got {t.numel()}."
                )
            return t.reshape(-1).nonzero().flatten()
        if t.numel() == 0:
            return torch.zeros(0, dtype=torch.long)
        if t.dtype.is_floating_point or t.is_complex():
            raise TypeError(f"DemoSet indices must be integers or booleans, got dtype {t.dtype}.")
        t = t.reshape(-1).to(torch.long)
        out_of_range = (t >= self.D) | (t < -self.D)
        if bool(out_of_range.any()):
            raise IndexError(
                f"index {int(t[out_of_range][0])} is out of range for a DemoSet of "
                f"D = {self.D} demos."
            )
        return t % self.D

    def __getitem__(self, idx: Any) -> DemoSet:
        """Select demonstrations; the result is again a :class:`DemoSet`.

        Args:
            idx: An int (the result keeps a batch dimension of 1), a slice, a list of ints
                or bools, or a numpy array / tensor of integer positions or a boolean mask of
                length ``D``.

        Returns:
            The subset, with ``x`` of shape ``(D', T+1, n)`` and ``y`` of shape ``(D', p)``;
            ``dt``, ``y_fields`` and ``x_names`` are kept, ``names`` are subset.

        Raises:
            IndexError: an index is out of range.
            ShapeError: the selection is empty.
            DemoValidationError: the selection repeats a demo of a named set.
        """
        if isinstance(idx, (int, np.integer)) and not isinstance(idx, (bool, np.bool_)):
            i = int(idx)
            if not -self.D <= i < self.D:
                raise IndexError(f"index {i} is out of range for a DemoSet of D = {self.D} demos.")
            pos = torch.tensor([i % self.D])
        else:
            pos = self._positions(idx)
        names = None
        if self.names is not None:
            names = tuple(self.names[j] for j in pos.tolist())
        dev = pos.to(self.device)
        return self._replace(x=self.x[dev], y=self.y[dev], names=names)

    def y_field(self, name: str) -> torch.Tensor:
        """The columns of ``y`` that field ``name`` spans.

        Args:
            name: One of the names in :attr:`y_fields`.

        Returns:
            A view of ``y`` of shape ``(D, size)``.

        Raises:
            DemoValidationError: ``name`` is not a field of this set.
        """
        start = 0
        for fname, size in self.y_fields:
            if fname == name:
                return self.y[:, start : start + size]
            start += size
        valid = [f for f, _ in self.y_fields]
        raise DemoValidationError(
            f"unknown y field {name!r}; this DemoSet has fields {valid}. "
            + (
                "Fix: use one of those names."
                if valid
                else "Fix: build the DemoSet with y_fields=((name, size), ...)."
            )
        )

    # ---------------------------------------------------------------- transforms

    def to(
        self, dtype: torch.dtype | None = None, device: torch.device | str | None = None
    ) -> DemoSet:
        """Return a copy with ``x`` and ``y`` cast to ``dtype`` and/or moved to ``device``.

        Args:
            dtype: ``torch.float32`` or ``torch.float64``; ``None`` keeps the current one.
            device: Target device; ``None`` keeps the current one.

        Returns:
            A :class:`DemoSet` with the same metadata.

        Raises:
            ShapeError: ``dtype`` is not float32/float64.
        """
        if dtype is not None and dtype not in _FLOAT_DTYPES:
            raise ShapeError(
                f"DemoSet.to() accepts dtype torch.float32 or torch.float64, got {dtype}."
            )
        return self._replace(
            x=self.x.to(dtype=dtype, device=device), y=self.y.to(dtype=dtype, device=device)
        )

    def with_noise(
        self,
        sigma: float | Sequence[float] | torch.Tensor,
        generator: torch.Generator | None = None,
    ) -> DemoSet:
        """Return a copy with Gaussian noise added to ``x_1 .. x_T``; ``x_0`` stays exact.

        Args:
            sigma: Standard deviation, a non-negative float or one value per state dimension
                (shape ``(n,)``).
            generator: Optional :class:`torch.Generator` for reproducible noise; the noise is
                drawn on its device and then moved to the set's device.

        Returns:
            A :class:`DemoSet` whose ``x[:, 1:]`` has noise of shape ``(D, T, n)`` added.

        Raises:
            DemoValidationError: ``sigma`` is negative, non-finite or has the wrong shape.
        """
        s = torch.as_tensor(sigma, dtype=torch.float64)
        if s.ndim > 1 or (s.ndim == 1 and s.shape[0] != self.n):
            raise DemoValidationError(
                f"sigma must be a float or have shape (n,) = ({self.n},), got shape "
                f"{tuple(s.shape)}."
            )
        if not bool(torch.isfinite(s).all()) or bool((s < 0).any()):
            raise DemoValidationError(
                f"sigma must be finite and non-negative, got {s.tolist()}. "
                "Fix: pass the standard deviation of the noise."
            )
        gen_device = generator.device if generator is not None else self.device
        shape = (self.D, self.T, self.n)
        noise = torch.randn(shape, generator=generator, dtype=self.dtype, device=gen_device)
        noise = noise.to(self.device) * s.to(dtype=self.dtype, device=self.device)
        x = torch.cat([self.x[:, :1], self.x[:, 1:] + noise], dim=1)
        return self._replace(x=x)

    def concat(self, other: DemoSet) -> DemoSet:
        """Append the demos of ``other`` after those of this set.

        See :meth:`concatenate` for the rules.
        """
        return DemoSet.concatenate([self, other])

    @classmethod
    def concatenate(cls, sets: Iterable[DemoSet]) -> DemoSet:
        """Join demo sets along the demo axis.

        All sets must agree on ``T``, ``n``, ``p``, dtype, device, ``dt``, ``y_fields`` and
        ``x_names``. Names must be given on all sets or on none, and stay unique.

        Args:
            sets: One or more :class:`DemoSet`.

        Returns:
            A :class:`DemoSet` with ``x`` of shape ``(sum D_i, T+1, n)``.

        Raises:
            DemoValidationError: ``sets`` is empty, holds a non-DemoSet, or the sets disagree.
        """
        items = list(sets)
        if not items:
            raise DemoValidationError("concatenate() needs at least one DemoSet, got none.")
        for i, s in enumerate(items):
            if not isinstance(s, DemoSet):
                raise DemoValidationError(
                    f"concatenate() takes DemoSet objects, item {i} is {type(s).__name__}."
                )
        first = items[0]
        checks = (
            ("T", "horizon T", ""),
            ("n", "state dimension n", ""),
            ("p", "parameter count p", ""),
            ("dtype", "dtype", " Fix: convert with .to(dtype=...)."),
            ("device", "device", " Fix: move with .to(device=...)."),
            ("dt", "dt", ""),
            ("y_fields", "y_fields", ""),
            ("x_names", "x_names", ""),
        )
        for i, s in enumerate(items[1:], start=1):
            for attr, label, fix in checks:
                a, b = getattr(first, attr), getattr(s, attr)
                if a != b:
                    raise DemoValidationError(
                        f"cannot concatenate DemoSets with different {label}: set 0 has "
                        f"{a!r}, set {i} has {b!r}.{fix}"
                    )
            if (first.names is None) != (s.names is None):
                raise DemoValidationError(
                    f"cannot concatenate named and unnamed DemoSets (set 0 names: "
                    f"{'yes' if first.names is not None else 'none'}, set {i} names: "
                    f"{'yes' if s.names is not None else 'none'}). Fix: name all sets or none."
                )
        names = None
        if first.names is not None:
            names = tuple(nm for s in items for nm in s.names)  # type: ignore[union-attr]
        return first._replace(
            x=torch.cat([s.x for s in items], dim=0),
            y=torch.cat([s.y for s in items], dim=0),
            names=names,
        )

    # ---------------------------------------------------------------- persistence

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the set to ``path`` as an ``.npz`` file (schema in the module docstring).

        The file is written to a temporary file in the same directory and then moved into
        place with :func:`os.replace`, so a failed save never corrupts an existing file.
        The path is used exactly as given (no ``.npz`` is appended).

        Args:
            path: Destination file path.

        Raises:
            FileNotFoundError: the directory of ``path`` does not exist.
        """
        arrays: dict[str, Any] = {
            "schema": np.array(SCHEMA_NAME),
            "version": np.array(SCHEMA_VERSION, dtype=np.int64),
            "x": self.x.detach().cpu().numpy(),
            "y": self.y.detach().cpu().numpy(),
            "dt": np.array(math.nan if self.dt is None else self.dt, dtype=np.float64),
            "names": np.array(list(self.names or ()), dtype=np.str_),
            "y_field_names": np.array([f for f, _ in self.y_fields], dtype=np.str_),
            "y_field_sizes": np.array([s for _, s in self.y_fields], dtype=np.int64),
            "x_names": np.array(list(self.x_names or ()), dtype=np.str_),
        }
        atomic_write(path, lambda f: np.savez(f, **arrays))

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> DemoSet:
        """Read a set written by :meth:`save`.

        Args:
            path: File path.

        Returns:
            The :class:`DemoSet`, on the CPU, with the dtype it was saved with.

        Raises:
            InputFileError: ``path`` does not exist or is a folder (a ``FileNotFoundError``).
            SchemaError: the file is not an npz archive, lacks a key, has a wrong ``schema``
                string, an unsupported ``version``, or a key of the wrong kind.
            ShapeError, NonFiniteError, DemoValidationError: the stored data fail validation
                (the message starts with the path).
        """
        source = os.fspath(path)
        if not os.path.exists(source):
            raise InputFileError(f"no DemoSet file at {source!r}.")
        if os.path.isdir(source):
            raise InputFileError(
                f"{source!r} is a folder, not a DemoSet file; give the .npz file inside it"
            )
        try:
            data = np.load(source, allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            if isinstance(exc, (IsADirectoryError, PermissionError)):
                raise
            raise SchemaError(
                f"{source!r} is not an npz archive of schema {SCHEMA_NAME!r} ({exc}). "
                "Fix: pass a file written by DemoSet.save."
            ) from exc
        except Exception as exc:  # e.g. zipfile.BadZipFile for a truncated archive
            raise SchemaError(
                f"{source!r} is not a readable npz archive ({type(exc).__name__}: {exc}). "
                "Fix: pass a file written by DemoSet.save."
            ) from exc
        if not isinstance(data, np.lib.npyio.NpzFile):
            raise SchemaError(
                f"{source!r} holds a single array, not an npz archive of schema "
                f"{SCHEMA_NAME!r}. Fix: pass a file written by DemoSet.save."
            )
        with data:
            arrays = _read_npz(data, source)
        try:
            return cls(**arrays)
        except (ShapeError, NonFiniteError, DemoValidationError) as exc:
            raise type(exc)(f"{source!r}: {exc}") from exc


def _read_key(data: Any, key: str, source: str, expected: str) -> np.ndarray:
    if key not in data.files:
        raise SchemaError(
            f"{source!r} lacks key {key!r} (expected {expected}). It is not a valid "
            f"{SCHEMA_NAME!r} file; re-save it with DemoSet.save."
        )
    try:
        return np.asarray(data[key])
    except Exception as exc:
        raise SchemaError(
            f"{source!r}: key {key!r} cannot be read without pickle ({exc}); expected {expected}."
        ) from exc


def _read_str_array(data: Any, key: str, source: str, expected: str) -> list[str]:
    arr = _read_key(data, key, source, expected)
    if arr.ndim != 1 or (arr.size > 0 and arr.dtype.kind != "U"):
        raise SchemaError(
            f"{source!r}: key {key!r} must be {expected}, got dtype {arr.dtype} shape {arr.shape}."
        )
    return [str(s) for s in arr.tolist()]


def _read_npz(data: Any, source: str) -> dict[str, Any]:
    """Check the schema of an open npz archive and return the DemoSet constructor kwargs."""
    schema = _read_key(data, "schema", source, f"the string {SCHEMA_NAME!r}")
    if schema.shape != () or schema.dtype.kind != "U" or str(schema) != SCHEMA_NAME:
        raise SchemaError(
            f"{source!r}: key 'schema' must be the string {SCHEMA_NAME!r}, got "
            f"{schema.tolist()!r}. It is not a torchikkt demo file."
        )
    version = _read_key(data, "version", source, f"the integer {SCHEMA_VERSION}")
    if version.shape != () or version.dtype.kind not in "iu":
        raise SchemaError(
            f"{source!r}: key 'version' must be an integer scalar (expected "
            f"{SCHEMA_VERSION}), got {version.tolist()!r} of dtype {version.dtype}."
        )
    v = int(version)
    if v > SCHEMA_VERSION:
        raise SchemaError(
            f"{source!r}: key 'version' is {v}, newer than this torchikkt reads (expected "
            f"<= {SCHEMA_VERSION}). Fix: upgrade torchikkt."
        )
    if v < 1:
        raise SchemaError(
            f"{source!r}: key 'version' is {v}; expected {SCHEMA_VERSION}. The file is corrupt."
        )
    x = _read_key(data, "x", source, "a float array (D, T+1, n)")
    y = _read_key(data, "y", source, "a float array (D, p)")
    dt_arr = _read_key(data, "dt", source, "a float scalar (NaN for unknown)")
    if dt_arr.shape != () or dt_arr.dtype.kind != "f":
        raise SchemaError(
            f"{source!r}: key 'dt' must be a float scalar (NaN for unknown), got dtype "
            f"{dt_arr.dtype} shape {dt_arr.shape}."
        )
    dt = float(dt_arr)
    names = _read_str_array(data, "names", source, "a str array (D,) or empty")
    field_names = _read_str_array(data, "y_field_names", source, "a str array (F,)")
    sizes = _read_key(data, "y_field_sizes", source, "an int64 array (F,)")
    if sizes.ndim != 1 or (sizes.size > 0 and sizes.dtype.kind not in "iu"):
        raise SchemaError(
            f"{source!r}: key 'y_field_sizes' must be an int64 array (F,), got dtype "
            f"{sizes.dtype} shape {sizes.shape}."
        )
    if sizes.shape[0] != len(field_names):
        raise SchemaError(
            f"{source!r}: keys 'y_field_names' ({len(field_names)}) and 'y_field_sizes' "
            f"({sizes.shape[0]}) must have the same length."
        )
    x_names = _read_str_array(data, "x_names", source, "a str array (n,) or empty")
    return {
        "x": x,
        "y": y,
        "dt": None if math.isnan(dt) else dt,
        "names": tuple(names) if names else None,
        "y_fields": tuple(zip(field_names, (int(s) for s in sizes.tolist()))),
        "x_names": tuple(x_names) if x_names else None,
    }


# --------------------------------------------------------------------------------------------
# torch.utils.data
# --------------------------------------------------------------------------------------------


class DemoDataset(Dataset):
    """A map-style :class:`torch.utils.data.Dataset` over the demos of a :class:`DemoSet`.

    Item ``i`` is ``{"x": (T+1, n), "y": (p,), "index": int64 scalar}``; batch items with
    :func:`collate_demos`.

    Args:
        demos: The demonstrations.
    """

    def __init__(self, demos: DemoSet) -> None:
        if not isinstance(demos, DemoSet):
            raise DemoValidationError(
                f"DemoDataset takes a DemoSet, got {type(demos).__name__}. "
                "Fix: wrap the arrays first, e.g. DemoDataset(DemoSet(x, y))."
            )
        self.demos = demos

    def __len__(self) -> int:
        return self.demos.D

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        """Return demo ``i`` as ``{"x": (T+1, n), "y": (p,), "index": ()}``."""
        i = operator.index(i)
        D = self.demos.D
        if not -D <= i < D:
            raise IndexError(f"index {i} is out of range for a DemoDataset of {D} demos.")
        i %= D
        return {
            "x": self.demos.x[i],
            "y": self.demos.y[i],
            "index": torch.tensor(i, dtype=torch.long, device=self.demos.device),
        }


def collate_demos(items: Sequence[Mapping[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Stack items of :class:`DemoDataset` into a batch (use as ``collate_fn``).

    Args:
        items: ``B`` dicts with ``"x"`` (T+1, n), ``"y"`` (p,) and ``"index"`` ().

    Returns:
        ``{"x": (B, T+1, n), "y": (B, p), "index": (B,)}``.

    Raises:
        DemoValidationError: ``items`` is empty or an item lacks a key.
    """
    if len(items) == 0:
        raise DemoValidationError("collate_demos got an empty batch; expected >= 1 item.")
    out: dict[str, torch.Tensor] = {}
    for key in ("x", "y", "index"):
        for j, item in enumerate(items):
            if key not in item:
                raise DemoValidationError(
                    f"collate_demos: item {j} lacks key {key!r}; expected the dicts that "
                    "DemoDataset returns (keys 'x', 'y', 'index')."
                )
        out[key] = torch.stack([item[key] for item in items])
    return out
