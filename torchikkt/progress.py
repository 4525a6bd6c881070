"""Progress bars for long runs: a tqdm bar on a terminal, nothing when piped or quiet.

One helper for every long run (``fit_joint``, ``make-demos``, ``reproduce``, LASA,
``bench``)::

    from torchikkt.progress import bar

    with bar(total=len(starts), desc="fit_joint", unit="start") as b:
        for theta0 in starts:
            ...
            b.update(1, residual=f)      # the current figure shows in the bar

A bar is drawn (on stderr) only when stderr is a terminal and the run is not quiet: the
command line's global ``--quiet`` (or ``TORCHIKKT_QUIET=1`` in the environment, which child
processes inherit) turns every bar off; ``enable=True`` / ``False`` overrides both. Piped
output and test logs stay free of bar lines; a disabled bar costs a few attribute lookups
per update.

Code deep inside a run (the planner's outer loop) reports figures with :func:`report` to
whoever :func:`watching` that event; nothing is computed for an event nobody watches
(:func:`watched`). The planner reports ``"plan.progress"`` with ``done``, ``total``
(scenes), ``violation`` and ``stationarity`` (the largest over the unfinished scenes) and
``outer`` (the iteration) after each outer iteration of its augmented Lagrangian, and once
more when a call ends (every path: the convex QP path has no outer loop).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from typing import IO, Any, TypeVar

__all__ = [
    "Bar",
    "bar",
    "enabled",
    "planning",
    "quiet",
    "report",
    "set_quiet",
    "track",
    "watched",
    "watching",
]

T = TypeVar("T")

_ENV = "TORCHIKKT_QUIET"
MIN_INTERVAL = 0.1
"""Seconds between redraws of a bar (tqdm's ``mininterval``)."""
_WATCHERS: dict[str, list[Callable[..., None]]] = {}


def set_quiet(value: bool = True) -> None:
    """Turn every progress bar off (``True``) or back to the default (``False``), in this
    process and in the child processes it starts (``TORCHIKKT_QUIET``)."""
    if value:
        os.environ[_ENV] = "1"
    else:
        os.environ.pop(_ENV, None)


def quiet() -> bool:
    """Whether bars are off (``--quiet`` or ``TORCHIKKT_QUIET`` set to anything but 0)."""
    return os.environ.get(_ENV, "").strip().lower() not in ("", "0", "false", "no")


def enabled(file: IO[str] | None = None) -> bool:
    """Whether a bar on ``file`` (default stderr) would be drawn: a terminal, not quiet."""
    stream = sys.stderr if file is None else file
    isatty = getattr(stream, "isatty", None)
    return not quiet() and bool(isatty and isatty())


def _format(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.3g}"
    return str(value)


class Bar:
    """One progress bar (a no-op when disabled). Made by :func:`bar`."""

    def __init__(
        self,
        total: float | None,
        desc: str,
        unit: str,
        file: IO[str] | None,
        enable: bool | None,
        leave: bool,
    ) -> None:
        self.total = total
        self.n: float = 0
        self.fields: dict[str, str] = {}
        self._tqdm: Any = None
        if enable if enable is not None else enabled(file):
            from tqdm import tqdm

            self._tqdm = tqdm(
                total=total,
                desc=desc,
                unit=unit,
                file=sys.stderr if file is None else file,
                leave=leave,
                dynamic_ncols=True,
                mininterval=MIN_INTERVAL,
            )

    @property
    def active(self) -> bool:
        """Whether the bar is drawn."""
        return self._tqdm is not None

    def update(self, n: float = 1, **fields: Any) -> None:
        """Advance by ``n`` and show ``fields`` (e.g. ``loss=1e-3``) beside the count."""
        self.n += n
        if fields:
            self.fields.update({k: _format(v) for k, v in fields.items()})
        if self._tqdm is not None:
            if fields:
                self._tqdm.set_postfix(self.fields, refresh=False)
            self._tqdm.update(n)

    def set_total(self, total: float | None) -> None:
        """Change the count at the end."""
        self.total = total
        if self._tqdm is not None and self._tqdm.total != total:
            self._tqdm.total = total
            self._tqdm.refresh()

    def set(self, n: float | None = None, **fields: Any) -> None:
        """Set the count to ``n`` (when given) and show ``fields``."""
        self.update(0 if n is None else n - self.n, **fields)

    def write(self, line: str) -> None:
        """Print ``line`` on stdout without breaking the bar."""
        if self._tqdm is not None:
            self._tqdm.write(line, file=sys.stdout)
        else:
            print(line, flush=True)

    def close(self) -> None:
        if self._tqdm is not None:
            self._tqdm.close()
            self._tqdm = None


@contextmanager
def bar(
    total: float | None = None,
    desc: str = "",
    unit: str = "it",
    *,
    file: IO[str] | None = None,
    enable: bool | None = None,
    leave: bool = False,
) -> Iterator[Bar]:
    """A :class:`Bar` for the block (closed at its end, also on errors).

    Args:
        total: the count at the end (``None``: unknown, the bar counts up).
        desc: the label before the bar.
        unit: what is counted (``"scene"``, ``"start"``, ...).
        file: the stream (default stderr).
        enable: draw it (``True``), never (``False``), or on a terminal when not quiet
            (``None``).
        leave: keep the finished bar on the screen.
    """
    b = Bar(total, desc, unit, file, enable, leave)
    try:
        yield b
    finally:
        b.close()


def track(
    items: Iterable[T], total: int | None = None, desc: str = "", unit: str = "it", **kwargs
) -> Iterator[T]:
    """``items`` one by one with a bar that advances after each (see :func:`bar`)."""
    if total is None and hasattr(items, "__len__"):
        total = len(items)  # type: ignore[arg-type]
    with bar(total, desc, unit, **kwargs) as b:
        for item in items:
            yield item
            b.update(1)


@contextmanager
def planning(desc: str = "plan", **kwargs) -> Iterator[Bar]:
    """A bar of the planner calls inside the block: scenes finished out of all, the outer
    iteration and the largest violation and stationarity of the unfinished scenes (the
    planner's ``"plan.progress"`` reports). Keywords as for :func:`bar`. Inside another
    :func:`planning` block it draws nothing (the outer bar shows the plans)."""
    if watched("plan.progress"):
        kwargs["enable"] = False
    with bar(desc=desc, unit="scene", **kwargs) as b:

        def on_outer(done, total, violation, stationarity, **more) -> None:
            b.set_total(total)
            b.set(done, **more, violation=violation, stationarity=stationarity)

        if not b.active:
            yield b
            return
        with watching("plan.progress", on_outer):
            yield b


def watched(event: str) -> bool:
    """Whether anyone watches ``event`` (compute its figures only then)."""
    return bool(_WATCHERS.get(event))


def report(event: str, **fields: Any) -> None:
    """Hand ``fields`` to every watcher of ``event`` (nothing when none)."""
    for callback in _WATCHERS.get(event, ()):
        callback(**fields)


@contextmanager
def watching(event: str, callback: Callable[..., None]) -> Iterator[None]:
    """Call ``callback(**fields)`` for each :func:`report` of ``event`` inside the block."""
    _WATCHERS.setdefault(event, []).append(callback)
    try:
        yield
    finally:
        _WATCHERS[event].remove(callback)
