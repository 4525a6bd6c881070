"""Features and constraints: functions of one k-order window, active on chosen steps.

A :class:`Term` is the one small base class behind cost features ``φ_t``,
equality constraints ``h_t = 0`` and inequality constraints ``g_t ≤ 0``. A
subclass says its window order ``k``, its output size ``m`` and implements
:meth:`Term.window` for a *single* window; batching over demos and steps and the
Jacobians come from ``torch.func``, so ``window`` must be written in torch
without in-place writes to its inputs or Python control flow on tensor values.

The base class lives in :mod:`torchikkt.problem.term_base`, the built-in terms in
:mod:`torchikkt.problem.builtin_terms`; this module names them all (every import path of
0.1 keeps working, the same objects).
"""

from ..errors import StartFromRestWarning
from .builtin_terms import (
    Acceleration,
    FinalState,
    Function,
    Linear,
    Scaled,
    StateTarget,
    Velocity,
)
from .term_base import Term, TermValue, Times, resolve_times

__all__ = [
    "Acceleration",
    "FinalState",
    "Function",
    "Linear",
    "Scaled",
    "StartFromRestWarning",
    "StateTarget",
    "Term",
    "TermValue",
    "Times",
    "Velocity",
    "resolve_times",
]
