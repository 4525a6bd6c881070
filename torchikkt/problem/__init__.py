"""Problem definition: k-order windows, features and constraints."""

from .dynamics import DiscreteDynamics
from .problem import ConstraintValues, Problem
from .references import ReferenceTracking
from .registry import TERM_TYPES, build_term, register_term
from .shared import SharedSource
from .terms import (
    Acceleration,
    FinalState,
    Function,
    Linear,
    Scaled,
    StartFromRestWarning,
    StateTarget,
    Term,
    TermValue,
    Velocity,
    resolve_times,
)
from .windows import WindowJacobian, evaluate_windows, window_index

__all__ = [
    "TERM_TYPES",
    "Acceleration",
    "ConstraintValues",
    "DiscreteDynamics",
    "FinalState",
    "Function",
    "Linear",
    "Problem",
    "ReferenceTracking",
    "Scaled",
    "SharedSource",
    "StartFromRestWarning",
    "StateTarget",
    "Term",
    "TermValue",
    "Velocity",
    "WindowJacobian",
    "build_term",
    "register_term",
    "evaluate_windows",
    "resolve_times",
    "window_index",
]
