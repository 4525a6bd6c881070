"""The columns of a CSV demo file: which are state, time and scene (:class:`CsvColumns`).

The roles a column name takes are listed in :mod:`torchikkt.data.csv_format` ("Layout");
:func:`classify_columns` applies them to a header row.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

from ..errors import SchemaError

__all__ = ["CsvColumns", "classify_columns"]

_INDEXED = re.compile(r"^(?P<field>.*)\[(?P<index>[0-9]{1,9})\]$")


@dataclass(frozen=True)
class CsvColumns:
    """How the columns of a CSV demo file were read.

    Attributes:
        state: State column names, in state order.
        time: The time column name, or ``None`` when the file has none.
        y_fields: ``(name, size)`` scene fields in ``y`` order (``()`` for an unnamed ``y``).
        p: Number of scene parameters.
        ignored: Columns not used (only with an explicit ``state_columns``).
    """

    state: tuple[str, ...]
    time: str | None
    y_fields: tuple[tuple[str, int], ...]
    p: int
    ignored: tuple[str, ...] = ()

    @property
    def x_names(self) -> tuple[str, ...] | None:
        """``state``, or ``None`` when they are the default ``x0 .. x{n-1}``."""
        default = tuple(f"x{i}" for i in range(len(self.state)))
        return None if self.state == default else self.state


def classify_columns(
    header: list[str],
    source: str,
    time_column: str,
    scene_prefix: str,
    state_columns: Sequence[str] | None,
) -> tuple[CsvColumns, list[int], int | None, list[int]]:
    """Column roles; returns the columns and the indices of state, time and y columns."""
    seen = _header_index(header, source)
    time_idx = seen.get(time_column)
    y_cols, y_fields = _scene_columns(header, source, scene_prefix, time_idx)
    used = set(y_cols) | ({time_idx} if time_idx is not None else set())
    state_idx, ignored = _state_columns(header, source, seen, used, state_columns)
    cols = CsvColumns(
        state=tuple(header[j] for j in state_idx),
        time=time_column if time_idx is not None else None,
        y_fields=tuple(y_fields),
        p=len(y_cols),
        ignored=tuple(ignored),
    )
    return cols, state_idx, time_idx, y_cols


def _header_index(header: list[str], source: str) -> dict[str, int]:
    """Column name -> index; the names must be non-empty and distinct."""
    if not header or all(h == "" for h in header):
        raise SchemaError(f"{source}: the first row must be a header of column names, got none")
    for j, h in enumerate(header):
        if h == "":
            raise SchemaError(
                f"{source}: header column {j + 1} has an empty name; every column needs one"
            )
    seen: dict[str, int] = {}
    for j, h in enumerate(header):
        if h in seen:
            raise SchemaError(
                f"{source}: column name {h!r} appears twice (columns {seen[h] + 1} and {j + 1})"
            )
        seen[h] = j
    return seen


def _scene_columns(
    header: list[str], source: str, scene_prefix: str, time_idx: int | None
) -> tuple[list[int], list[tuple[str, int]]]:
    """The scene columns in ``y`` order and the scene fields (``[]`` for an unnamed ``y``)."""
    fields: dict[str, dict[int | None, int]] = {}
    for j, h in enumerate(header):
        if not h.startswith(scene_prefix) or j == time_idx:
            continue
        rest = h[len(scene_prefix) :]
        m = _INDEXED.match(rest)
        name, index = (m.group("field"), int(m.group("index"))) if m else (rest, None)
        if name == "" and index is None:
            raise SchemaError(
                f"{source}: column {h!r} has no field name; name scene columns "
                f"{scene_prefix}NAME, {scene_prefix}NAME[k] or {scene_prefix}[k]"
            )
        slot = fields.setdefault(name, {})
        if index in slot:
            raise SchemaError(f"{source}: scene column {h!r} is given twice")
        slot[index] = j
    y_cols: list[int] = []
    y_fields: list[tuple[str, int]] = []
    for name, slot in fields.items():
        label = f"{scene_prefix}{name}"
        if None in slot and len(slot) > 1:
            raise SchemaError(
                f"{source}: scene field {name!r} has both a plain column {label!r} and indexed "
                f"columns {label}[k]; use one form"
            )
        if None in slot:
            y_cols.append(slot[None])
            y_fields.append((name, 1))
            continue
        idx = sorted(slot)  # type: ignore[type-var]
        if idx[-1] != len(idx) - 1:
            missing = next(k for k in range(len(idx)) if k not in slot)
            raise SchemaError(
                f"{source}: scene field {name!r} lacks column {label}[{missing}]; indices "
                f"must run 0 .. size-1 (found {idx[:10]})"
            )
        y_cols.extend(slot[k] for k in idx)
        y_fields.append((name, len(idx)))
    if "" in fields and len(fields) > 1:
        raise SchemaError(
            f"{source}: unnamed scene columns {scene_prefix}[k] cannot be mixed with named "
            "fields; name them all or none"
        )
    return y_cols, ([] if "" in fields else y_fields)


def _state_columns(
    header: list[str],
    source: str,
    seen: dict[str, int],
    used: set[int],
    state_columns: Sequence[str] | None,
) -> tuple[list[int], list[str]]:
    """The state columns' indices, in state order, and the columns left unused."""
    if state_columns is None:
        state_idx = [j for j in range(len(header)) if j not in used]
        ignored: list[str] = []
    else:
        wanted = list(state_columns)
        missing_cols = [c for c in wanted if c not in seen]
        if missing_cols:
            available = [h for j, h in enumerate(header) if j not in used]
            raise SchemaError(
                f"{source}: missing state column(s) {missing_cols}; the file has state "
                f"candidates {available}"
            )
        clash = [c for c in wanted if seen[c] in used]
        if clash:
            raise SchemaError(
                f"{source}: state_columns {clash} are the time or scene columns of the file"
            )
        if len(set(wanted)) != len(wanted):
            raise SchemaError(f"{source}: state_columns lists a column twice: {wanted}")
        state_idx = [seen[c] for c in wanted]
        ignored = [h for j, h in enumerate(header) if j not in used and j not in state_idx]
    if not state_idx:
        raise SchemaError(
            f"{source}: no state columns: the header {header[:10]} has only time and scene columns"
        )
    return state_idx, ignored
