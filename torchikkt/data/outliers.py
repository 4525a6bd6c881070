"""Outliers in demonstrations: a sample far from its neighbours in value or in velocity.

A sensor glitch (one sample of ``1e30``, a reading off by ``1e3``) is finite, so the
:class:`~torchikkt.DemoSet` accepts it, and an inverse KKT fit then explains the glitch
instead of the motion. Every demo loader of :mod:`torchikkt.data` (npz, CSV, HDF5, LeRobot,
LASA; :func:`~torchikkt.data.load_demos` and so a recipe's ``demos`` in ``torchikkt fit``)
runs :func:`reject_outliers` on what it read, unless ``check_outliers=False``
is passed (in a recipe: ``demos: {path: ..., check_outliers: false}``).

The criterion
-------------
It looks at the steps ``|x[d, t+1, i] - x[d, t, i]|``, the finite-difference velocity of
each demo ``d`` in each state dimension ``i``, and compares them with how far the values
of that dimension spread over the whole set:

``S_i``
    the range of all values of dimension ``i`` (every demo, every step) once the 5 % largest
    and the 5 % smallest are set aside (at least one of each from 8 samples on; fewer
    samples keep the full range, so one wild sample cannot widen the range it is judged
    by), at least the median of the ``S_j`` over the dimensions (a dimension that hardly
    moves is judged by the scale of the others) and at least ``1e-12 * median |x|``;
a step is an outlier
    when it exceeds ``threshold * S_i``, with :data:`OUTLIER_THRESHOLD` ``= 10``.

A real motion covers its range in several steps, so one step rarely reaches the trimmed
range, and never ten times over; a glitch jumps there and back. The test is scale-free
(demos in millimetres or kilometres give the same answer) and robust (a few glitches do
not move the trimmed range). A sample far from its neighbours in value makes the steps
into and out of it outliers (that sample is named); a jump in the velocity, one outlier
step, names the sample after the jump (the first sample when the jump is out of ``x_0``).
What it cannot see: a jump that shifts more than 5 % of a dimension's samples (it widens
the range it is judged by), and anything in a set of fewer than 8 samples per dimension.
It never flags the demos shipped with torchikkt, the recipes',
the LASA set or the tasks' planned demos (a test checks them all).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..demos import DemoSet
from ..errors import ConfigError, DemoOutlierError

__all__ = [
    "OUTLIER_THRESHOLD",
    "Outlier",
    "check_outliers_flag",
    "find_outliers",
    "outlier_scale",
    "reject_outliers",
]

OUTLIER_THRESHOLD = 10.0
"""A step longer than this many times the dimension's trimmed range is an outlier."""

_TRIM = 0.05  # the share of the values set aside at each end
_MIN_TRIMMED = 8  # fewer samples per dimension: the full range


@dataclass(frozen=True)
class Outlier:
    """One outlying sample: ``demos.x[demo, step, dim]``.

    Attributes:
        demo: Index of the demo.
        step: Time step of the sample (``0 .. T``).
        dim: State dimension.
        value: The sample's value.
        jump: The longest step into or out of it.
        scale: The dimension's spread ``S_i`` (see the module docstring).
        spike: ``True``: the steps into and out of the sample are both outliers (a sample far
            from its neighbours); ``False``: one step only (a jump in the velocity).
    """

    demo: int
    step: int
    dim: int
    value: float
    jump: float
    scale: float
    spike: bool


def check_outliers_flag(value: object) -> bool:
    """The loaders' ``check_outliers`` option, which must be ``True`` or ``False``."""
    if not isinstance(value, (bool, np.bool_)):
        raise ConfigError(
            f"check_outliers must be true or false, got {type(value).__name__} {value!r} "
            "(false is the opt-out of the outlier check of the demos)"
        )
    return bool(value)


def outlier_scale(demos: Sequence[np.ndarray]) -> np.ndarray:
    """The spread ``S_i`` of each state dimension over demos ``(T_d+1, n)`` (module docstring)."""
    flat = np.concatenate([np.asarray(x, dtype=np.float64) for x in demos], axis=0)
    with np.errstate(over="ignore", invalid="ignore"):  # steps past the float range: inf
        return _spread(flat)


def _spread(flat: np.ndarray) -> np.ndarray:
    N = flat.shape[0]
    k = max(int(_TRIM * N), 1) if N >= _MIN_TRIMMED else 0  # set aside at each end
    ordered = np.sort(flat, axis=0)
    spread = np.maximum(ordered[N - 1 - k] - ordered[k], 0.0)
    tiny = 1e-12 * float(np.median(np.abs(flat)))  # relative: the test stays scale-free
    return np.maximum(spread, max(float(np.median(spread)), tiny))


def _samples(demos: DemoSet | Sequence[np.ndarray]) -> list[np.ndarray]:
    if isinstance(demos, DemoSet):
        return list(demos.x.detach().cpu().double().numpy())
    return [np.asarray(x, dtype=np.float64) for x in demos]


def find_outliers(
    demos: DemoSet | Sequence[np.ndarray], threshold: float = OUTLIER_THRESHOLD
) -> list[Outlier]:
    """Every outlying sample, in demo, step and dimension order.

    Args:
        demos: A :class:`~torchikkt.DemoSet`, or demos of any lengths as arrays
            ``(T_d + 1, n)`` (a loader's samples before resampling).
        threshold: Multiple of the spread a step must exceed (module docstring).

    Returns:
        The outliers (empty for clean demos).
    """
    xs = _samples(demos)
    if not xs:
        return []
    scale = outlier_scale(xs)
    out = []
    for d, x in enumerate(xs):
        with np.errstate(over="ignore", invalid="ignore"):
            steps = np.abs(np.diff(x, axis=0))  # (T, n): step t goes from sample t to t + 1
        big = steps > threshold * scale
        for i in np.flatnonzero(big.any(axis=0)).tolist():
            out += [
                Outlier(d, s, i, float(x[s, i]), jump, float(scale[i]), spike)
                for s, jump, spike in _named_samples(big[:, i], steps[:, i])
            ]
    return sorted(out, key=lambda o: (o.demo, o.step, o.dim))


def _named_samples(flagged: np.ndarray, steps: np.ndarray) -> list[tuple[int, float, bool]]:
    """``(sample, longest step into or out of it, spike)`` for the outlier steps of one
    demo's dimension: two big steps in a row name the sample between them, one alone the
    sample after it (the first sample when it is step 0)."""
    T = flagged.shape[0]
    named: set[int] = set()
    for t in np.flatnonzero(flagged).tolist():
        if t + 1 < T and flagged[t + 1]:
            named.add(t + 1)
        elif not (t >= 1 and flagged[t - 1]):
            named.add(0 if t == 0 else t + 1)
    out = []
    for s in sorted(named):
        around = [float(steps[k]) for k in (s - 1, s) if 0 <= k < T]
        out.append((s, max(around), bool(0 < s < T and flagged[s - 1] and flagged[s])))
    return out


def reject_outliers(
    demos: DemoSet | Sequence[np.ndarray],
    threshold: float = OUTLIER_THRESHOLD,
    *,
    source: str | None = None,
    labels: Sequence[str] | None = None,
    x_names: Sequence[str] | None = None,
) -> None:
    """Raise :class:`~torchikkt.errors.DemoOutlierError` when the demos hold an outlier.

    Args:
        demos: As for :func:`find_outliers`.
        threshold: See :func:`find_outliers`.
        source: The file the demos came from, for the message.
        labels: One label per demo for the message (default: ``demo d`` and its name).
        x_names: Names of the state dimensions (default: a set's ``x_names``).

    Raises:
        DemoOutlierError: the message names the demo, the step, the state dimension, the
            value, its neighbours, and the fix.
    """
    found = find_outliers(demos, threshold)
    if not found:
        return
    o = found[0]
    if labels is None:
        names = demos.names if isinstance(demos, DemoSet) else None
        labels = [f"demo {d}" + (f" ({names[d]!r})" if names else "") for d in range(o.demo + 1)]
    if x_names is None and isinstance(demos, DemoSet):
        x_names = demos.x_names
    dim = f"state dim {o.dim}" + (f" ({x_names[o.dim]!r})" if x_names else "")
    x = _samples(demos)[o.demo][:, o.dim]
    near = ", ".join(f"step {k}: {x[k]:.6g}" for k in (o.step - 1, o.step + 1) if 0 <= k < len(x))
    kind = "far from its neighbours" if o.spike else "after a jump in the velocity"
    others = sorted({(f.demo, f.step) for f in found[1:]} - {(o.demo, o.step)})
    more = f"; {len(others)} more (demo, step): {others[:5]}" if others else ""
    raise DemoOutlierError(
        f"{source + ': ' if source else ''}{labels[o.demo]} holds an outlier at step {o.step}, "
        f"{dim}: {o.value:.6g}, {kind} ({near}); a step of {o.jump:.3g} where the values of "
        f"that dimension spread over {o.scale:.3g} (a step past {threshold:g}x the spread is an "
        f"outlier){more}. Fix: repair or drop that sample or demo; if the motion is real, "
        "load with check_outliers=False (recipe: demos: {path: ..., check_outliers: false})"
    )
