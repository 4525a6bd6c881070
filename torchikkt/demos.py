"""Demonstration sets: validated trajectories with their scene parameters.

A :class:`DemoSet` holds ``D`` demonstrated trajectories ``x`` of shape ``(D, T+1, n)``
(each one includes its start state ``x_0``) and the scene parameters ``y`` of shape
``(D, p)`` that each demonstration was recorded under (``p`` may be 0). It is checked once,
when it is built; everything downstream may trust its shapes, dtype and finiteness.

The file format (an ``.npz`` archive of schema ``torchikkt.demos``) is described in
:mod:`torchikkt.demo_file`; the checks run at construction live in :mod:`torchikkt.demo_checks`.

:class:`DemoDataset` and :func:`collate_demos` feed a :class:`DemoSet` to a
:class:`torch.utils.data.DataLoader`.
"""

from __future__ import annotations

import operator
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from .demo_checks import (
    FLOAT_DTYPES,
    as_float_tensor,
    check_dt,
    check_finite_x,
    check_finite_y,
    check_str_tuple,
    check_y_fields,
)
from .demo_file import SCHEMA_NAME, SCHEMA_VERSION, read_demo_file, write_demo_file
from .errors import DemoValidationError, NonFiniteError, ShapeError

__all__ = [
    "SCHEMA_NAME",
    "SCHEMA_VERSION",
    "DemoDataset",
    "DemoSet",
    "collate_demos",
]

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
        x = as_float_tensor(self.x, "x")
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
            y = as_float_tensor(self.y, "y")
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
        names = check_str_tuple(self.names, "names", D, "demo")
        y_fields = check_y_fields(self.y_fields, y.shape[1])
        check_finite_x(x, names)
        check_finite_y(y, names, y_fields)
        object.__setattr__(self, "x", x)
        object.__setattr__(self, "y", y)
        object.__setattr__(self, "dt", check_dt(self.dt))
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "y_fields", y_fields)
        object.__setattr__(
            self, "x_names", check_str_tuple(self.x_names, "x_names", n, "state dimension")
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
        if dtype is not None and dtype not in FLOAT_DTYPES:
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
        """Write the set to ``path`` as an ``.npz`` file (schema in :mod:`torchikkt.demo_file`).

        The file is written to a temporary file in the same directory and then moved into
        place with :func:`os.replace`, so a failed save never corrupts an existing file.
        The path is used exactly as given (no ``.npz`` is appended).

        Args:
            path: Destination file path.

        Raises:
            FileNotFoundError: the directory of ``path`` does not exist.
        """
        write_demo_file(path, self)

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
        arrays = read_demo_file(source)
        try:
            return cls(**arrays)
        except (ShapeError, NonFiniteError, DemoValidationError) as exc:
            raise type(exc)(f"{source!r}: {exc}") from exc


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
