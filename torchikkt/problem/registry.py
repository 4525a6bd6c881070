"""Build terms from config dicts: ``{"type": "acceleration", "name": ..., ...}``.

Other modules add their term types with :func:`register_term`; the robot package
registers its features and constraints (``position``, ``point_contact``, ``joint_limits``,
...) when :mod:`torchikkt.robot` is imported. A factory with a ``context`` parameter gets the
``context`` given to :func:`build_term` (for robot terms, the recipe's robot scene: frames
and state blocks); this module never looks inside it.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable, Mapping

from .._checks import as_int
from ..errors import ConfigError
from .dynamics import DiscreteDynamics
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
        if not isinstance(scale, (int, float)) or isinstance(scale, bool):
            raise ConfigError(
                f"{cls.__name__} {name!r}: scale must be a number, got {scale!r} "
                f"({type(scale).__name__})"
            )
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


def resolve_callable(path: str, where: str) -> Callable:
    """The function named ``"package.module:attribute"`` (a recipe's reference to user code).

    Raises:
        ConfigError: a malformed path, a module that does not import, a missing attribute.
    """
    if not isinstance(path, str) or path.count(":") != 1:
        raise ConfigError(
            f"{where}: expected a function as 'package.module:function', got {path!r}"
        )
    module_name, attr = path.split(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise ConfigError(f"{where}: cannot import module {module_name!r}: {err}") from None
    fn = getattr(module, attr, None)
    if not callable(fn):
        raise ConfigError(f"{where}: {module_name!r} has no function {attr!r}")
    return fn


def _discrete_dynamics(
    state_dim: int,
    control_dim: int,
    f: str | None = None,
    step: str | None = None,
    dt: float | None = None,
    params: list[float] | None = None,
    param_names: list[str] | None = None,
    learn: bool = False,
    name: str = "dynamics",
    times="all",
) -> Term:
    """``{"type": "discrete_dynamics", ...}``: :class:`DiscreteDynamics` with ``f`` or ``step``
    given as ``"package.module:function"``; its parameters are fixed unless ``learn: true``
    (then ``torchikkt fit`` fits them with the weights)."""
    where = f"discrete_dynamics {name!r}"
    if (f is None) == (step is None):
        raise ConfigError(
            f"{where}: give exactly one of 'f' (continuous dynamics, explicit Euler with 'dt') "
            f"or 'step' (a discrete step function), each as 'package.module:function'"
        )
    fn = resolve_callable(f if f is not None else step, where)  # type: ignore[arg-type]
    return DiscreteDynamics(
        fn if f is not None else None,
        step=fn if step is not None else None,
        state_dim=state_dim,
        control_dim=control_dim,
        dt=dt,
        params=params,
        param_names=param_names,
        learn=bool(learn),
        name=name,
        times=times,
    )


TERM_TYPES: dict[str, Callable[..., Term]] = {
    "velocity": Velocity,
    "acceleration": Acceleration,
    "state_target": _state_target(StateTarget),
    "final_state": _state_target(FinalState),
    "linear": Linear,
    "discrete_dynamics": _discrete_dynamics,
}


def register_term(kind: str, factory: Callable[..., Term]) -> None:
    """Make ``{"type": kind, ...}`` buildable from configs.

    Args:
        kind: the type name.
        factory: builds the term from the spec's other keys; a parameter named ``context``
            receives :func:`build_term`'s ``context`` instead of a spec key.
    """
    TERM_TYPES[kind] = factory


def build_term(spec: dict, where: str = "term", context: object = None) -> Term:
    """A :class:`Term` from a config dict; unknown types and keys are :class:`ConfigError`.

    Args:
        spec: ``{"type": kind, **options}``.
        where: where the spec sits, for messages.
        context: passed to factories that take a ``context`` parameter (robot terms).
    """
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
    takes_context = "context" in params
    if takes_context and "context" in kwargs:
        raise ConfigError(f"{where}: 'context' is not a key of term type {kind!r}")
    if params and not any(p.kind is p.VAR_KEYWORD for p in params.values()):
        allowed = set(params) - {"context"}
        unknown = sorted(set(kwargs) - allowed)
        if unknown:
            raise ConfigError(
                f"{where}: unknown keys {unknown} for term type {kind!r}; "
                f"allowed: {sorted(allowed)}"
            )
    if takes_context:
        kwargs["context"] = context
    try:
        return factory(**kwargs)
    except TypeError as err:
        raise ConfigError(f"{where}: bad options for term type {kind!r}: {err}") from None
