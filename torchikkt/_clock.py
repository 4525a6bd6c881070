"""Wall times that are the work's own: the one-time start-up a first call pays is kept apart.

``torch.func`` transforms (``vmap`` / ``jacfwd`` / ``hessian`` of terms without closed-form
derivatives, e.g. the robot terms' fallbacks) import ``torch._dynamo`` and the forward-mode
decompositions on their first use in a process (PyTorch's Python decompositions are wrapped
in ``torch._disable_dynamo``, whose first call imports it): 2-8 s, once. A fit that happens
to be the first user reported that import as its own time (a robot recipe's fit said 4.1 s
on the command line, 0.1 s when timed again in Python). :func:`load_transforms` does the
imports up front and records their interval; :func:`own_seconds` is the time since a start
minus the start-up recorded inside it, which the fit results report as ``seconds``.
"""

from __future__ import annotations

import importlib
import sys
import time

__all__ = ["load_transforms", "own_seconds", "startup_seconds"]

_TRANSFORM_MODULES = ("torch._decomp.decompositions_for_jvp", "torch._dynamo")
"""What the first ``torch.func`` transform imports (PyTorch 2.x)."""

_INTERVALS: list[tuple[float, float]] = []
"""``(start, end)`` of each one-time start-up step taken in this process."""


def load_transforms() -> None:
    """Import what ``torch.func`` transforms load on first use (once; cheap afterwards)."""
    if all(name in sys.modules for name in _TRANSFORM_MODULES):
        return
    start = time.perf_counter()
    # torch's own modules, named as strings: the imports are the point (nothing is used)
    for name in _TRANSFORM_MODULES:
        importlib.import_module(name)

    _INTERVALS.append((start, time.perf_counter()))


def startup_seconds(since: float | None = None) -> float:
    """Seconds of one-time start-up recorded (since ``since``, a ``time.perf_counter()``)."""
    lo = -float("inf") if since is None else since
    return sum(max(0.0, end - max(start, lo)) for start, end in _INTERVALS)


def own_seconds(start: float) -> float:
    """``time.perf_counter() - start`` less the one-time start-up taken since ``start``."""
    return time.perf_counter() - start - startup_seconds(start)
