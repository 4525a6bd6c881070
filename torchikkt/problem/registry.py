"""Build terms from config dicts: ``{"type": "acceleration", "name": ..., ...}``.

Other modules (robot features, say) add their term types with :func:`register_term`.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping

from .._checks import as_int
from ..errors import ConfigError
from .terms import Acceleration, FinalState, Linear, StateTarget, Term, Velocity


def _state_target(cls):
    def build(name=None, indices=None, target=None, y_slice=None, times=None, scale=1.0):
        if (target is None) == (y_slice is None):
            raise ConfigError(
                f"{cls.__name__} {name!r}: give exactly one of 'target' (fixed values) or "
                f"'y_slice' ([start, stop] of the scene vector y)"
            )
        tgt = _y_slice(y_slice, f"{cls.__name__} {name!r}") if y_slice is not None else target
        kwargs = {"indices": indices, "target": tgt, "scale": scale}
        if name is not None:
            kwargs["name"] = name
        if times is not None:
            if cls is FinalState:
                raise ConfigError(f"final_state {name!r} is active at T only; drop 'times'")
            kwargs["times"] = times
        if cls is StateTarget and "name" not in kwargs:
            kwargs["name"] = "state_target"
        return cls(**kwargs)

    return build


def _y_slice(value, where: str) -> tuple[int, int]:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise ConfigError(f"{where}: y_slice must be [start, stop] (two integers), got {value!r}")
    start, stop = (as_int(v, f"{where}: y_slice") for v in value)
    if not 0 <= start < stop:
        raise ConfigError(
            f"{where}: y_slice [{start}, {stop}] is empty or negative; give 0 <= start < stop"
        )
    return start, stop


TERM_TYPES: dict[str, Callable[..., Term]] = {
    "velocity": Velocity,
    "acceleration": Acceleration,
    "state_target": _state_target(StateTarget),
    "final_state": _state_target(FinalState),
    "linear": Linear,
}


def register_term(kind: str, factory: Callable[..., Term]) -> None:
    """Make ``{"type": kind, ...}`` buildable from configs."""
    TERM_TYPES[kind] = factory


def build_term(spec: dict, where: str = "term") -> Term:
    """A :class:`Term` from a config dict; unknown types and keys are :class:`ConfigError`."""
    if not isinstance(spec, dict) or "type" not in spec:
        raise ConfigError(f"{where}: expected a mapping with a 'type' key, got {spec!r}")
    kind = spec["type"]
    if not isinstance(kind, str) or kind not in TERM_TYPES:
        raise ConfigError(f"{where}: unknown term type {kind!r}; known: {sorted(TERM_TYPES)}")
    factory = TERM_TYPES[kind]
    kwargs = {k: v for k, v in spec.items() if k != "type"}
    params: Mapping[str, inspect.Parameter]
    try:
        params = inspect.signature(factory).parameters
    except (TypeError, ValueError):
        params = {}
    if params and not any(p.kind is p.VAR_KEYWORD for p in params.values()):
        unknown = sorted(set(kwargs) - set(params))
        if unknown:
            raise ConfigError(
                f"{where}: unknown keys {unknown} for term type {kind!r}; allowed: {sorted(params)}"
            )
    try:
        return factory(**kwargs)
    except TypeError as err:
        raise ConfigError(f"{where}: bad options for term type {kind!r}: {err}") from None
