"""Small checks shared by the public entry points (fit, KKTLoss, plan, terms, recipes).

Each raises a :mod:`torchikkt.errors` type whose message says what was expected, what came
and how to fix it. Internal: users see the errors, not these functions.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

import torch

from .errors import ConfigError, NonFiniteError


def as_int(value: Any, what: str, *, minimum: int | None = None) -> int:
    """``value`` as a Python int; rejects fractions, strings and booleans.

    Python and numpy integers, integer tensors of one element and floats with an integral
    value (``20.0``) are accepted; ``2.5`` is an error rather than silently truncated.

    Raises:
        ConfigError: not an integer, or below ``minimum``.
    """
    out: int | None = None
    if isinstance(value, bool):
        out = None
    elif isinstance(value, numbers.Integral):
        out = int(value)
    elif isinstance(value, torch.Tensor) and value.numel() == 1 and not value.is_floating_point():
        out = int(value.item())
    elif isinstance(value, numbers.Real) and math.isfinite(float(value)):
        if float(value).is_integer():
            out = int(float(value))
    if out is None:
        raise ConfigError(
            f"{what}: expected an integer, got {value!r} ({type(value).__name__}); "
            f"steps, horizons and sizes are whole numbers, write e.g. {_suggest(value)}"
        )
    if minimum is not None and out < minimum:
        raise ConfigError(f"{what}: expected an integer ≥ {minimum}, got {out}")
    return out


def _suggest(value: Any) -> str:
    try:
        return str(round(float(value)))
    except (TypeError, ValueError, OverflowError):
        return "20"


def as_bool(value: Any, what: str) -> bool:
    """``value`` as a bool; only real booleans (and numpy bools) are accepted.

    A string such as ``"false"`` would be truthy in Python, so it is an error here.

    Raises:
        ConfigError: not a boolean.
    """
    if isinstance(value, bool):
        return value
    try:
        import numpy as np

        if isinstance(value, np.bool_):
            return bool(value)
    except ImportError:  # pragma: no cover - numpy is a dependency
        pass
    raise ConfigError(
        f"{what}: expected a boolean (true or false, unquoted in YAML), got {value!r} "
        f"({type(value).__name__})"
    )


def require_finite(t: torch.Tensor, what: str, fix: str = "", axes: tuple[str, ...] = ()) -> None:
    """Raise :class:`NonFiniteError` when ``t`` holds NaN or inf.

    Args:
        t: any tensor.
        what: what the tensor is, e.g. ``"demos x (D, T+1, n)"``.
        fix: how to fix it (appended to the message).
        axes: names of the leading dimensions (``("demo", "step")``) for the message.
    """
    if not isinstance(t, torch.Tensor) or not t.is_floating_point() or t.numel() == 0:
        return
    bad = ~torch.isfinite(t.detach())
    if bool(bad.any()):
        first = tuple(int(i) for i in bad.nonzero()[0])
        value = float(t.detach()[first])
        where = ", ".join(f"{a} {i}" for a, i in zip(axes, first)) or f"index {first}"
        raise NonFiniteError(
            f"{what}: expected finite values, got {int(bad.sum())} NaN/inf entries "
            f"(the first at {where}: {value}); "
            + (fix or "remove or repair those entries (np.isfinite finds them)")
        )


def _type_name(hint: Any) -> str:
    import types
    import typing

    if hint is Any:
        return "anything"
    if hint is type(None):
        return "null"
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(hint))
    if origin in (list, tuple):
        args = typing.get_args(hint)
        return f"a list of {_plural(_type_name(args[0]))}" if args else "a list"
    if origin is dict or hint is dict:
        args = typing.get_args(hint)
        return f"a mapping to {_plural(_type_name(args[1]))}" if args else "a mapping"
    if hint is list:
        return "a list"
    if hint is bool:
        return "a boolean (true/false)"
    if hint is int:
        return "an integer"
    if hint is float:
        return "a number"
    if hint is str:
        return "a string"
    return getattr(hint, "__name__", str(hint))


def _plural(name: str) -> str:
    """'a number' -> 'numbers', 'a list of numbers' -> 'lists of numbers'."""
    parts = [p.strip() for p in name.split(" or ")]
    out = []
    for p in parts:
        p = p.removeprefix("a ").removeprefix("an ")
        head, _, tail = p.partition(" ")
        out.append(
            (head + "s" if head not in ("anything", "null") else head)
            + (" " + tail if tail else "")
        )
    return " or ".join(out)


def _got(value: Any) -> str:
    text = repr(value)
    if len(text) > 60:
        text = text[:57] + "..."
    return f"{text} ({type(value).__name__})"


def _string_hint(value: Any) -> str:
    if isinstance(value, str):
        try:
            float(value)
        except ValueError:
            return ""
        return (
            "; write the number unquoted (YAML reads 1e-6 without a dot as a string: write 1.0e-6)"
        )
    return ""


def check_value(value: Any, hint: Any, where: str) -> Any:
    """``value`` checked against the type ``hint`` (and lightly coerced: ints for floats).

    Supports ``Any``, ``None``, ``bool``, ``int``, ``float``, ``str``, ``list[X]``,
    ``dict[K, V]`` and unions. Floats must be finite; ints accept integral floats (20.0)
    but not fractions (20.5); booleans must be real booleans (a string "false" is not).

    Raises:
        ConfigError: naming ``where``, the expected type and what came.
    """
    import types
    import typing

    if hint is Any or hint is object:
        return value
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        for a in args:  # exact kinds first, so 3 stays an int under int | float
            if a is not type(None) and _matches_exactly(value, a):
                return check_value(value, a, where)
        for a in args:
            if a is type(None):
                continue
            try:
                return check_value(value, a, where)
            except ConfigError:
                continue
        raise ConfigError(
            f"{where}: expected {_type_name(hint)}, got {_got(value)}{_string_hint(value)}"
        )
    if hint is type(None):
        if value is not None:
            raise ConfigError(f"{where}: expected null, got {_got(value)}")
        return None
    if hint is bool:
        return as_bool(value, where)
    if hint is int:
        if isinstance(value, str) or isinstance(value, bool):
            raise ConfigError(
                f"{where}: expected an integer, got {_got(value)}{_string_hint(value)}"
            )
        return as_int(value, where)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise ConfigError(f"{where}: expected a number, got {_got(value)}{_string_hint(value)}")
        out = float(value)
        if not math.isfinite(out):
            raise ConfigError(f"{where}: expected a finite number, got {value!r}")
        return out
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {_got(value)}")
        return value
    if hint is list or origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected {_type_name(hint)}, got {_got(value)}")
        args = typing.get_args(hint)
        if not args:
            return list(value)
        return [check_value(v, args[0], f"{where}[{i}]") for i, v in enumerate(value)]
    if hint is dict or origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected {_type_name(hint)}, got {_got(value)}")
        args = typing.get_args(hint)
        if not args:
            return dict(value)
        return {
            check_value(k, args[0], f"{where} (key {k!r})"): check_value(v, args[1], f"{where}.{k}")
            for k, v in value.items()
        }
    return value


def _matches_exactly(value: Any, hint: Any) -> bool:
    import typing

    origin = typing.get_origin(hint) or hint
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, float)
    if origin in (list, tuple):
        return isinstance(value, (list, tuple))
    if origin is dict:
        return isinstance(value, dict)
    if hint is str:
        return isinstance(value, str)
    return False
