"""Plain-text tables on stdout, one row at a time (so long runs show their rows as they come)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

__all__ = ["print_header", "print_row", "print_rows"]


def _width(key: str) -> int:
    return max(len(key), 12)


def print_header(keys: Sequence[str]) -> None:
    """The header line of a table with columns ``keys``."""
    print("  ".join(f"{k:>{_width(k)}}" for k in keys), flush=True)


def print_row(row: Mapping[str, Any], keys: Sequence[str]) -> None:
    """One row: floats with 4 significant digits, a missing or ``None`` cell as ``-``."""
    cells = []
    for k in keys:
        v = row.get(k)
        s = "-" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))
        cells.append(f"{s:>{_width(k)}}")
    print("  ".join(cells), flush=True)


def print_rows(rows: Sequence[Mapping[str, Any]], keys: Sequence[str]) -> None:
    """A header and ``rows``."""
    print_header(keys)
    for r in rows:
        print_row(r, keys)
