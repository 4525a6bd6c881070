"""The options of the fits of squared-feature costs, in one place: :class:`FitOptions`.

(A light module, importable without torch: the recipe schema in :mod:`torchikkt.config`
uses it. ``torchikkt.FitOptions`` and ``torchikkt.kkt.FitOptions`` are this class.)

:func:`~torchikkt.kkt.fit`, :func:`~torchikkt.kkt.fit_linear` and
:func:`~torchikkt.kkt.fit_nonlinear` take ``options=FitOptions(...)`` (or a mapping with its
keys); their keyword arguments stay and override the options they name. A recipe's ``fit:``
section (:class:`torchikkt.config.FitSection`) is a :class:`FitOptions` with one more key,
and the Lightning :class:`~torchikkt.train.LinearCostModule` keeps its options as one.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypedDict

from .errors import ConfigError

__all__ = [
    "FIT_KEYS",
    "FitKeywords",
    "FitOptions",
    "LinearKeywords",
    "NonlinearKeywords",
    "SharedKeywords",
    "fit_option_fields",
]

METHODS = ("joint", "projected")
"""Values of :attr:`FitOptions.method`."""
SPARSITY = (None, "l2", "lp")
"""Values of :attr:`FitOptions.sparsity`."""


def _weight(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and 0 <= v <= 1


def min_weight_ok(value: Any) -> bool:
    """Whether ``value`` is a :attr:`FitOptions.min_weight`: None, a number in ``[0, 1]``
    or a mapping feature name → such a number."""
    if value is None or _weight(value):
        return True
    return isinstance(value, Mapping) and all(
        isinstance(k, str) and _weight(v) for k, v in value.items()
    )


def fixed_weights_ok(value: Any) -> bool:
    """Whether ``value`` is a :attr:`FitOptions.fixed_weights`: None or a non-empty mapping
    feature name → number in ``[0, 1]``."""
    if value is None:
        return True
    return (
        isinstance(value, Mapping)
        and bool(value)
        and all(isinstance(k, str) and _weight(v) for k, v in value.items())
    )


def normalize_ok(value: Any) -> bool:
    """Whether ``value`` is a :attr:`FitOptions.normalize`: None or a non-empty list or tuple
    of feature names."""
    if value is None:
        return True
    return (
        isinstance(value, (list, tuple)) and bool(value) and all(isinstance(k, str) for k in value)
    )


@dataclass(frozen=True)
class FitOptions:
    """Options of the fits of squared-feature costs (frozen; unknown keys are errors).

    Shared by both fits:

    Attributes:
        tol: activity tolerance ``|g| ≤ tol`` of inequalities.
        nonneg: bound the multipliers of active inequalities below by 0.
        relevance: threshold (relative to the largest weight) of relevant features.
        check_feasibility: first check that every demo satisfies the constraints within
            ``feasibility_tol`` (raises :class:`~torchikkt.errors.ConstraintViolationError`);
            False is the explicit opt-out for noisy demos fitted on purpose.
        feasibility_tol: largest accepted ``|h|`` and ``max(g, 0)`` on the demos, relative
            to each demo's magnitude ``max(1, max|x|, max|y|)`` (:meth:`Problem.check_feasible`).
        warn: issue the fit's warnings (False for a fit that is only a starting point).
        method: exact fit (linear maps): ``"joint"`` (sparse, λ as variables) or
            ``"projected"`` (dense Λ).
        sparsity: exact fit: ``None``, ``"l2"`` (subtract ``gamma wᵀw``) or ``"lp"``
            (``Σ w^p = 1``).
        gamma: exact fit: strength of the ``l2`` sparsity term.
        p: exact fit: exponent of the ``lp`` variant (``p > 1``).
        dca_iterations: exact fit: iterations of the sparsity variants.
        eps: exact fit: PIQP absolute / relative tolerance.
        check_minima: exact fit: check that every demo is an isolated minimum of the learned
            cost (:mod:`torchikkt.kkt.minima`).
        min_weight: exact fit: a floor under the weights, in the units of ``Σ w = 1``: one
            number for every weight of every feature, or a mapping feature name → floor
            for those features (e.g. ``{"velocity": 0.05}``); every slot weight of such a
            feature is ``≥`` its floor, exactly (bounds on ``w = A ρ`` in the QP). The way
            to keep a transition feature in a fit that would put all weight on a term
            whose gradient vanishes at the demos (a flat cost,
            :class:`~torchikkt.errors.FlatCostWarning`).
        fixed_weights: exact fit: a mapping feature name → value: every slot weight of
            those features is that value (``Σ w = 1`` units), exactly (equalities in the QP);
            the other weights are fit. A weight map that cannot hold all of its feature's
            weights at one value is a :class:`~torchikkt.errors.ConfigError`.
        normalize: exact fit: the features whose weights sum to one (None: every feature,
            ``Σ w = 1``). A candidate family some of whose nonnegative combinations are a
            flat cost (constant on every state: the alignments of a tool axis with the 12
            icosahedral directions of ``"object_orientation"``,
            :func:`torchikkt.robot.feature_library`) can take any share of ``Σ w = 1``
            without changing the gradient, so a fit over it can scale the other weights
            down to a KKT residual of ~0; normalizing by features outside such a family
            (e.g. ``("acceleration",)``) keeps the scale, and the flat combinations are the
            fit's unidentified directions (its canonical minimum-norm solution drops them).
        restarts: L-BFGS fit (a nonlinear map): random initializations (the first one is
            the cost's own).
        max_iter: L-BFGS fit: iterations per restart.
        seed: L-BFGS fit: seed of the restarts.

    Raises:
        ConfigError: a value out of its range (names the option and what it accepts).
    """

    tol: float = 1e-6
    nonneg: bool = False
    relevance: float = 1e-6
    check_feasibility: bool = True
    feasibility_tol: float = 1e-6
    warn: bool = True
    method: str = "joint"
    sparsity: str | None = None
    gamma: float = 0.0
    p: float = 3.0
    dca_iterations: int = 50
    eps: float = 1e-10
    check_minima: bool = True
    min_weight: float | dict[str, float] | None = None
    fixed_weights: dict[str, float] | None = None
    normalize: tuple[str, ...] | list[str] | None = None
    restarts: int = 8
    max_iter: int = 200
    seed: int = 0

    SHARED: ClassVar[tuple[str, ...]] = (
        "tol",
        "nonneg",
        "relevance",
        "check_feasibility",
        "feasibility_tol",
        "warn",
    )
    """Options of both fits."""
    LINEAR: ClassVar[tuple[str, ...]] = (
        "method",
        "sparsity",
        "gamma",
        "p",
        "dca_iterations",
        "eps",
        "check_minima",
        "min_weight",
        "fixed_weights",
        "normalize",
    )
    """Options of the exact fit (:func:`~torchikkt.kkt.fit_linear`) only."""
    NONLINEAR: ClassVar[tuple[str, ...]] = ("restarts", "max_iter", "seed")
    """Options of the L-BFGS fit (:func:`~torchikkt.kkt.fit_nonlinear`) only."""

    def __post_init__(self) -> None:
        checks: dict[str, tuple[Any, str]] = {
            "tol": (lambda v: v > 0, "a number > 0"),
            "relevance": (lambda v: v >= 0, "a number ≥ 0"),
            "feasibility_tol": (lambda v: v > 0, "a number > 0"),
            "method": (lambda v: v in METHODS, f"one of {list(METHODS)}"),
            "sparsity": (lambda v: v in SPARSITY, "None, 'l2' or 'lp'"),
            "gamma": (lambda v: v >= 0, "a number ≥ 0"),
            "p": (lambda v: v > 1, "a number > 1"),
            "dca_iterations": (lambda v: v >= 0, "an integer ≥ 0"),
            "eps": (lambda v: v > 0, "a number > 0"),
            "restarts": (lambda v: v >= 1, "an integer ≥ 1"),
            "max_iter": (lambda v: v >= 1, "an integer ≥ 1"),
            "min_weight": (
                min_weight_ok,
                "None, a number in [0, 1] or a mapping feature name → number in [0, 1]",
            ),
            "fixed_weights": (
                fixed_weights_ok,
                "None or a non-empty mapping feature name → number in [0, 1]",
            ),
            "normalize": (normalize_ok, "None or a non-empty list of feature names"),
        }
        for key, (ok, expected) in checks.items():
            value = getattr(self, key)
            try:
                good = bool(ok(value))
            except TypeError:
                good = False
            if not good:
                raise ConfigError(f"fit option {key}: expected {expected}, got {value!r}")

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "fit") -> FitOptions:
        """Options from a mapping (a recipe's ``fit`` section, JSON).

        Raises:
            ConfigError: an unknown key (the message lists the known ones) or a bad value.
        """
        if not isinstance(data, Mapping):
            raise ConfigError(f"{where}: expected a mapping of fit options, got {data!r}")
        known = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(str(k) for k in data if k not in known)
        if unknown:
            raise ConfigError(f"{where}: unknown fit options {unknown}; known: {known}")
        return cls(**{k: data[k] for k in known if k in data})

    @classmethod
    def coerce(cls, options: FitOptions | Mapping[str, Any] | None) -> FitOptions:
        """``options`` as :class:`FitOptions` (None: the defaults)."""
        if options is None:
            return cls()
        if isinstance(options, FitOptions):
            return options
        return cls.from_dict(options)

    def to_dict(self) -> dict[str, Any]:
        """Every option by name (JSON-ready)."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(FitOptions)}
        for key in ("min_weight", "fixed_weights"):
            if isinstance(out[key], Mapping):
                out[key] = dict(out[key])
        if out["normalize"] is not None:
            out["normalize"] = list(out["normalize"])
        return out

    @property
    def bounds_weights(self) -> bool:
        """Whether ``min_weight`` or ``fixed_weights`` is given."""
        return self.min_weight is not None or self.fixed_weights is not None

    def check_unbounded(self, where: str) -> None:
        """Raise where a fit cannot follow ``min_weight`` / ``fixed_weights``.

        Raises:
            ConfigError: either is given (names the fit and the one that can).
        """
        if self.normalize is not None:
            raise ConfigError(
                f"{where} cannot normalize by some features (normalize={self.normalize!r}): "
                f"it is an option of the exact fit of linear weight maps (fit / fit_linear); "
                f"drop it here"
            )
        if self.bounds_weights:
            raise ConfigError(
                f"{where} cannot bound or fix weights (min_weight={self.min_weight!r}, "
                f"fixed_weights={self.fixed_weights!r}): they are options of the exact fit of "
                f"linear weight maps (fit / fit_linear); drop them here"
            )

    def replace(self, **changes: Any) -> FitOptions:
        """A copy with ``changes`` (unknown names are a :class:`ConfigError`)."""
        known = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(k for k in changes if k not in known)
        if unknown:
            raise ConfigError(f"unknown fit options {unknown}; known: {sorted(known)}")
        return dataclasses.replace(self, **changes)

    def with_keywords(self, **keywords: Any) -> FitOptions:
        """A copy with the keyword arguments a fit was called with: those not None
        override (the fits' keywords default to None, "from the options")."""
        return self.replace(**{k: v for k, v in keywords.items() if v is not None})

    def keywords(self, names: tuple[str, ...]) -> dict[str, Any]:
        """The options ``names`` as keyword arguments."""
        return {k: getattr(self, k) for k in names}

    @classmethod
    def resolve(
        cls,
        options: FitOptions | Mapping[str, Any] | None,
        keywords: Mapping[str, Any],
        allowed: tuple[str, ...] | None = None,
        where: str = "fit",
    ) -> FitOptions:
        """The options a fit runs with: ``options`` (None: the defaults) overridden by the
        keyword arguments it was called with that are not None.

        Args:
            options: :class:`FitOptions` or a mapping of its keys.
            keywords: the fit's keyword arguments named as the fields they override.
            allowed: the fields the fit takes as keywords (None: every field).
            where: the fit's name, for the message.

        Raises:
            TypeError: a keyword that is no field (as Python raises for an unexpected
                keyword argument; the message lists the fields).
            ConfigError: a keyword not one of ``allowed`` (the message says which fit it
                belongs to), or a bad value.
        """
        known = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(k for k in keywords if k not in known)
        if unknown:
            raise TypeError(
                f"{where}() got an unexpected keyword argument {unknown[0]!r} (the fit options "
                f"are {known})"
            )
        if allowed is not None:
            wrong = sorted(k for k, v in keywords.items() if k not in allowed and v is not None)
            if wrong:
                kinds = {k: "the exact (QP) fit" for k in cls.LINEAR}
                kinds.update({k: "the nonlinear (L-BFGS) fit" for k in cls.NONLINEAR})
                said = ", ".join(f"{k} ({kinds.get(k, 'another fit')})" for k in wrong)
                raise ConfigError(
                    f"{where} takes no keyword {said}; give it in options=FitOptions(...) "
                    f"to a fit that uses it"
                )
        return cls.coerce(options).with_keywords(**keywords)


class SharedKeywords(TypedDict, total=False):
    """The keyword arguments of every fit of squared-feature costs: the fields
    :attr:`FitOptions.SHARED` (None: from ``options``)."""

    tol: float | None
    nonneg: bool | None
    relevance: float | None
    check_feasibility: bool | None
    feasibility_tol: float | None
    warn: bool | None


class LinearKeywords(SharedKeywords, total=False):
    """The keyword arguments of the exact fit (:func:`~torchikkt.kkt.fit_linear`): the
    shared ones and the fields :attr:`FitOptions.LINEAR`."""

    method: str | None
    sparsity: str | None
    gamma: float | None
    p: float | None
    dca_iterations: int | None
    eps: float | None
    check_minima: bool | None
    min_weight: float | dict[str, float] | None
    fixed_weights: dict[str, float] | None
    normalize: tuple[str, ...] | list[str] | None


class NonlinearKeywords(SharedKeywords, total=False):
    """The keyword arguments of the L-BFGS fit (:func:`~torchikkt.kkt.fit_nonlinear`): the
    shared ones and the fields :attr:`FitOptions.NONLINEAR`."""

    restarts: int | None
    max_iter: int | None
    seed: int | None


class FitKeywords(LinearKeywords, NonlinearKeywords, total=False):
    """The keyword arguments of :func:`~torchikkt.kkt.fit`: every field of
    :class:`FitOptions`."""


FIT_KEYS = (
    "tol",
    "feasibility_tol",
    "check_feasibility",
    "nonneg",
    "method",
    "sparsity",
    "gamma",
    "p",
    "restarts",
    "relevance",
    "check_minima",
    "min_weight",
    "fixed_weights",
    "normalize",
)
"""The :class:`FitOptions` fields that are keys of a recipe's ``fit:``
section, in the section's order (``warn``, ``dca_iterations``, ``eps``, ``max_iter`` and
``seed`` are not recipe keys)."""


def fit_option_fields(cls: type) -> type:
    """Class decorator: make ``cls`` a frozen dataclass whose first fields are
    :data:`FIT_KEYS`, each with the type and default of its :class:`FitOptions` field
    (declared there, once), then ``cls``'s own (the recipe's
    :class:`~torchikkt.config.FitSection`)."""
    options = {f.name: f for f in dataclasses.fields(FitOptions)}
    own = dict(cls.__dict__.get("__annotations__", {}))
    cls.__annotations__ = {**{k: options[k].type for k in FIT_KEYS}, **own}
    for k in FIT_KEYS:
        f = options[k]
        copied = (
            field(default=f.default)
            if f.default is not dataclasses.MISSING
            else field(default_factory=f.default_factory)
        )
        setattr(cls, k, copied)
    return dataclass(frozen=True)(cls)
