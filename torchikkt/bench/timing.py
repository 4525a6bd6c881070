"""Timing a call until its figure rests on enough calls: :func:`timed`."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import ConfigError

__all__ = ["MAX_CALLS", "MIN_SECONDS", "SLOW_S", "Timing", "timed"]


SLOW_S = 5.0
"""A run longer than this is not repeated (ProxSuite and OSQP take seconds to minutes at
T = 1000, where repeating changes nothing but the bench's length)."""

MIN_SECONDS = 0.2
"""The timed calls of one figure cover at least this much time (:func:`timed`): a
sub-millisecond solve is called hundreds of times, so one figure does not rest on three
calls under load."""

MAX_CALLS = 2000
"""No figure is timed over more calls than this."""


@dataclass(frozen=True)
class Timing:
    """The timed calls of one figure: ``fastest`` and ``median`` seconds over ``calls``
    calls, and the result of the fastest."""

    fastest: float
    median: float
    calls: int
    result: Any


def timed(
    fn: Callable[[], Any],
    *,
    min_calls: int = 3,
    min_seconds: float = MIN_SECONDS,
    max_calls: int = MAX_CALLS,
    clock: Callable[[], float] = time.perf_counter,
) -> Timing:
    """Call ``fn`` until at least ``min_calls`` calls and ``min_seconds`` of timed total
    (at most ``max_calls`` calls; a call over :data:`SLOW_S` ends it), each call timed by
    ``clock``.

    Raises:
        ConfigError: ``min_calls`` or ``max_calls`` below 1.
    """
    if min_calls < 1 or max_calls < 1:
        raise ConfigError(f"timed needs min_calls, max_calls >= 1; got {min_calls}, {max_calls}")
    walls: list[float] = []
    best, out, total = math.inf, None, 0.0
    while len(walls) < max_calls:
        start = clock()
        got = fn()
        wall = clock() - start
        walls.append(wall)
        total += wall
        if wall < best:
            best, out = wall, got
        if wall > SLOW_S or (len(walls) >= min_calls and total >= min_seconds):
            break
    return Timing(fastest=best, median=float(np.median(walls)), calls=len(walls), result=out)
