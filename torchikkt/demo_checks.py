"""The checks a :class:`~torchikkt.DemoSet` runs when it is built.

Each takes one constructor argument and returns it in its checked form or raises the
library's error naming the field and the fix: :func:`as_float_tensor` (dtype),
:func:`check_finite_x` / :func:`check_finite_y` (NaN, inf), :func:`check_dt`,
:func:`check_str_tuple` (``names``, ``x_names``) and :func:`check_y_fields`.
"""

from __future__ import annotations

import math
import numbers
import operator
from collections import Counter
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
import torch

from .errors import DemoValidationError, NonFiniteError, ShapeError

__all__ = [
    "FLOAT_DTYPES",
    "as_float_tensor",
    "check_dt",
    "check_finite_x",
    "check_finite_y",
    "check_str_tuple",
    "check_y_fields",
    "demo_label",
]

FLOAT_DTYPES = (torch.float32, torch.float64)
"""The dtypes a :class:`~torchikkt.DemoSet` holds."""


def as_float_tensor(value: Any, field: str) -> torch.Tensor:
    """Convert ``value`` to a float32/float64 tensor, rejecting every other dtype.

    Tensors keep their dtype and device; numpy arrays keep float32/float64 and share memory;
    nested lists become float64 arrays.

    Raises:
        ShapeError: if the dtype is not float32/float64 or ``value`` is not array-like.
    """
    if isinstance(value, torch.Tensor):
        if value.dtype not in FLOAT_DTYPES:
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


def demo_label(d: int, names: tuple[str, ...] | None) -> str:
    return f"demo {d} ({names[d]!r})" if names is not None else f"demo {d}"


def check_finite_x(x: torch.Tensor, names: tuple[str, ...] | None) -> None:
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
        f"x must be finite, but {demo_label(d, names)} holds {value} at time step {t} "
        f"(state dims {dims}); {len(bad_demos)} demo(s) affected in all: {bad_demos[:10]}"
        f"{' ...' if len(bad_demos) > 10 else ''}. Fix: repair or drop those demos "
        "before building the DemoSet."
    )


def check_finite_y(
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
        f"y must be finite, but {demo_label(d, names)} holds {y[d, cols[0]].item()} at "
        f"{where}; {len(bad_demos)} demo(s) affected in all: {bad_demos[:10]}"
        f"{' ...' if len(bad_demos) > 10 else ''}. Fix: repair or drop those demos "
        "before building the DemoSet."
    )


def check_dt(dt: Any) -> float | None:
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


def check_str_tuple(value: Any, field: str, length: int, what: str) -> tuple[str, ...] | None:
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


def check_y_fields(value: Any, p: int) -> tuple[tuple[str, int], ...]:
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
