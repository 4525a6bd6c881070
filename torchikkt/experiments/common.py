"""Shared helpers of the paper-reproduction experiments: tables, JSON rows, figures, timing.

Every experiment module exposes ``run(json_path=None, out_dir=..., quick=False) -> list[dict]``;
the helpers here keep their output uniform: :func:`format_table` prints the rows as a fixed
width table, :func:`write_rows` writes them as a JSON list, :func:`save_figure` writes a PNG
with the non-interactive matplotlib backend, and :class:`Stopwatch` times the steps.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from .._threads import torch_threads
from ..files import atomic_write_text

__all__ = [
    "Stopwatch",
    "ensure_dir",
    "format_table",
    "format_value",
    "jsonable",
    "new_figure",
    "one_thread",
    "print_table",
    "save_figure",
    "write_rows",
]


def format_value(value: Any, digits: int = 4) -> str:
    """One table cell: floats in ``%.{digits}g``, booleans as yes/no, ``None`` as ``-``.

    Args:
        value: the value.
        digits: significant digits of floats.

    Returns:
        The text of the cell.
    """
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        return f"{value:.{digits}g}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(format_value(v, digits) for v in value) + "]"
    return str(value)


def format_table(
    rows: Sequence[Mapping[str, Any]],
    columns: Sequence[str] | None = None,
    *,
    digits: int = 4,
    title: str | None = None,
) -> str:
    """Rows of dicts as a fixed-width text table.

    Args:
        rows: the rows (missing keys print as ``-``).
        columns: the keys to show, in order (default: the keys of the first row).
        digits: significant digits of floats.
        title: an optional first line.

    Returns:
        The table as one string (no trailing newline).
    """
    if columns is None:
        columns = list(rows[0]) if rows else []
    cells = [[format_value(r.get(c), digits) for c in columns] for r in rows]
    widths = [max([len(c)] + [len(row[i]) for row in cells]) for i, c in enumerate(columns)]
    lines = [] if title is None else [title]
    lines.append("  ".join(c.rjust(w) for c, w in zip(columns, widths)))
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(v.rjust(w) for v, w in zip(row, widths)) for row in cells]
    return "\n".join(lines)


def print_table(
    rows: Sequence[Mapping[str, Any]],
    columns: Sequence[str] | None = None,
    *,
    digits: int = 4,
    title: str | None = None,
) -> None:
    """Print :func:`format_table` (flushes, so progress shows in pipes)."""
    print(format_table(rows, columns, digits=digits, title=title), flush=True)


def jsonable(value: Any) -> Any:
    """``value`` with tensors, numpy scalars / arrays and tuples turned into JSON types.

    Non-finite floats become ``None`` (JSON has no NaN / infinity).
    """
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if hasattr(value, "tolist") and callable(value.tolist):  # tensors and numpy values
        return jsonable(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def ensure_dir(path: str | os.PathLike) -> Path:
    """Create a folder (and its parents) if needed and return it as a :class:`Path`."""
    p = Path(path)
    p.mkdir(parents=True, exist_ok=True)
    return p


def write_rows(path: str | os.PathLike | None, rows: Iterable[Mapping[str, Any]]) -> Path | None:
    """Write rows as a JSON list (atomically: a temporary file renamed into place).

    Args:
        path: the file (``None``: write nothing).
        rows: the rows.

    Returns:
        The path written, or ``None``.
    """
    if path is None:
        return None
    p = Path(path)
    if p.parent != Path(""):
        ensure_dir(p.parent)
    atomic_write_text(p, json.dumps(jsonable(list(rows)), indent=2) + "\n")
    return p


def new_figure(nrows: int = 1, ncols: int = 1, **kwargs):
    """A matplotlib figure and axes with the non-interactive ``Agg`` backend.

    Args:
        nrows, ncols: subplot grid.
        **kwargs: passed to :func:`matplotlib.pyplot.subplots`.

    Returns:
        ``(figure, axes)``.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt.subplots(nrows, ncols, **kwargs)


def save_figure(fig, path: str | os.PathLike, dpi: int = 120) -> Path:
    """Save a figure as PNG (creating the folder) and close it.

    Args:
        fig: a matplotlib figure.
        path: the file.
        dpi: resolution.

    Returns:
        The path written.
    """
    import matplotlib.pyplot as plt

    p = Path(path)
    ensure_dir(p.parent)
    fig.tight_layout()
    fig.savefig(p, dpi=dpi)
    plt.close(fig)
    return p


class Stopwatch:
    """Wall-clock timer of named steps.

    Example:
        >>> sw = Stopwatch()
        >>> with sw("fit"):
        ...     pass
        >>> sorted(sw.seconds)
        ['fit']
    """

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self._name: str | None = None
        self._start = 0.0
        self.created = time.perf_counter()

    def __call__(self, name: str) -> Stopwatch:
        self._name = name
        return self

    def __enter__(self) -> Stopwatch:
        self._start = time.perf_counter()
        return self

    def __exit__(self, *exc) -> None:
        name = self._name or "step"
        self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - self._start
        self._name = None

    def total(self) -> float:
        """Seconds since the stopwatch was created."""
        return time.perf_counter() - self.created


@contextmanager
def one_thread() -> Iterator[None]:
    """Run with one torch thread (the experiments' ops are tiny; more threads only add
    contention), restoring the previous count afterwards."""
    with torch_threads(1):
        yield
