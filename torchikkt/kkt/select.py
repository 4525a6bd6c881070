"""Choosing a protocol (features, widths, weights) by leave-one-demo-out on training demos.

:func:`leave_one_demo_out` scores each candidate on every split of the *training* demos into
one validation demo and the rest, and keeps the lowest mean score. It only ever sees indices
into the training set it is given, so held-out demos cannot reach the choice: a caller that
passes it the training demos alone has a protocol fixed before any test demo is looked at.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Generic, TypeVar

from ..errors import ConfigError

__all__ = ["Selection", "leave_one_demo_out"]

C = TypeVar("C")


@dataclass(frozen=True)
class Selection(Generic[C]):
    """The outcome of :func:`leave_one_demo_out`.

    Attributes:
        best: the chosen candidate.
        index: its index in the candidate list.
        scores: mean validation score per candidate (lower is better).
        folds: per candidate, the score of each fold (fold ``k`` validates on demo ``k``).
    """

    best: C
    index: int
    scores: list[float]
    folds: list[list[float]]


def leave_one_demo_out(
    candidates: Sequence[C],
    count: int,
    score: Callable[[C, list[int], int], float],
) -> Selection[C]:
    """Pick the candidate with the lowest mean leave-one-demo-out score.

    Args:
        candidates: the protocols to compare (any objects), simplest first: ties (and
            candidates whose score is NaN on some fold, which count as ``inf``) go to the
            earlier one.
        count: number of training demos ``D >= 2``; folds ``k = 0 .. D-1``.
        score: ``score(candidate, fit, k)`` fits the candidate on the training demos
            ``fit`` (indices into the training set, all but ``k``) and returns its error on
            training demo ``k``.

    Returns:
        The :class:`Selection`.

    Raises:
        ConfigError: no candidates or fewer than 2 demos.
    """
    if len(candidates) == 0:
        raise ConfigError("leave_one_demo_out needs at least one candidate")
    if isinstance(count, bool) or not isinstance(count, int) or count < 2:
        raise ConfigError(f"leave-one-demo-out needs at least 2 training demos, got {count!r}")
    folds: list[list[float]] = []
    for cand in candidates:
        row = []
        for k in range(count):
            value = float(score(cand, [i for i in range(count) if i != k], k))
            row.append(value if math.isfinite(value) else math.inf)
        folds.append(row)
    means = [sum(row) / count for row in folds]
    index = min(range(len(means)), key=lambda i: (means[i], i))
    return Selection(best=candidates[index], index=index, scores=means, folds=folds)
