"""Problem definition: k-order windows, features and constraints."""

from .problem import ConstraintValues, Problem
from .terms import (
    Acceleration,
    FinalState,
    Function,
    Linear,
    StateTarget,
    Term,
    TermValue,
    Velocity,
    resolve_times,
)
from .windows import WindowJacobian, evaluate_windows, window_index

__all__ = [
    "Acceleration",
    "ConstraintValues",
    "FinalState",
    "Function",
    "Linear",
    "Problem",
    "StateTarget",
    "Term",
    "TermValue",
    "Velocity",
    "WindowJacobian",
    "evaluate_windows",
    "resolve_times",
    "window_index",
]
