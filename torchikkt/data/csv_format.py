"""Demonstrations as CSV files: one file per demo.

Layout
------
A file holds one demonstration: a header row of column names, then one row per sample,
comma separated (RFC 4180 quoting allowed; blank lines are skipped; a UTF-8 byte order mark
is ignored). Every cell is a number as Python's ``float`` reads it; NaN and inf are errors.
Column names, matched after stripping surrounding spaces, take one of three roles:

======================  ================================================================
column                  meaning
======================  ================================================================
``t``                   optional time of the sample (name set by ``time_column``), strictly
                        increasing; gives ``dt`` (or the resampling time axis)
``y_NAME``              scene parameter field ``NAME`` of size 1 (prefix set by
                        ``scene_prefix``); the same value on every row
``y_NAME[k]``           element ``k`` of field ``NAME``; ``k`` runs over ``0 .. size-1``
``y_[k]``               element ``k`` of an unnamed ``y`` (the set gets ``y_fields=()``);
                        cannot be mixed with named fields
anything else           a state dimension, in column order (or only those listed in
                        ``state_columns``, in that order; other columns are then ignored)
======================  ================================================================

The state column names become ``x_names``, except the default names ``x0 .. x{n-1}``, which
read back as ``x_names=None``. ``y`` is laid out field after field in order of first
appearance, each field's elements by index. A demo's name is its file's stem. All files of a
set must have the same state columns and scene fields.

:func:`write_csv` writes exactly this layout, with every value as Python's ``repr`` of the
float64 value (the shortest text that reads back bit-exact, also for float32 data) and a
``t`` column ``k * dt`` when ``dt`` is known, so ``read_csv(write_csv(demos, dir))`` returns
the same ``x`` (for float32 data pass ``dtype=torch.float32``), ``y``, ``dt``, ``names``,
``y_fields`` and ``x_names``.

Example (``pick_3.csv``, a 2-D demo with a 2-D goal)::

    t,x,y,y_goal[0],y_goal[1]
    0.0,0.1,0.0,1.0,2.0
    0.01,0.15,0.02,1.0,2.0
"""

from __future__ import annotations

import csv
import io
import os
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from ..demos import DemoSet
from ..errors import DemoValidationError, NonFiniteError, SchemaError
from ..io import atomic_write
from .csv_columns import CsvColumns, classify_columns
from .resample import RawDemo, assemble, natural_key

__all__ = ["CsvColumns", "parse_csv", "read_csv", "read_csv_file", "write_csv", "csv_paths"]


def parse_csv(
    text: str,
    source: str = "<csv>",
    *,
    name: str | None = None,
    time_column: str = "t",
    scene_prefix: str = "y_",
    state_columns: Sequence[str] | None = None,
) -> tuple[RawDemo, CsvColumns]:
    """Parse the text of one CSV demo file (layout in the module docstring).

    Args:
        text: The file content.
        source: Name used in messages (the path).
        name: Demo name (default: the stem of ``source``).
        time_column: Name of the time column.
        scene_prefix: Prefix of scene parameter columns.
        state_columns: State columns to read, in order; ``None``: all others.

    Returns:
        The :class:`~torchikkt.data.resample.RawDemo` (float64) and its
        :class:`CsvColumns`.

    Raises:
        SchemaError: not a CSV table, no or a bad header, a row with the wrong number of
            cells, an empty or non-numeric cell, a missing state column.
        NonFiniteError: a cell holds NaN or inf.
        DemoValidationError: fewer than 2 rows, times not strictly increasing, a scene
            value that changes between rows.
    """
    rows = _rows(text, source)
    header = [h.strip() for h in rows[0]]
    cols, state_idx, time_idx, y_idx = classify_columns(
        header, source, time_column, scene_prefix, state_columns
    )
    values = _cell_values(rows[1:], header, source)
    if values.shape[0] < 2:
        raise DemoValidationError(
            f"{source}: has {values.shape[0]} data row(s); a demo needs at least 2 (x_0 and x_1)"
        )
    t = None if time_idx is None else _time_values(values, time_idx, header, source)
    y = _scene_values(values, y_idx, header, source) if y_idx else np.zeros(0)
    stem = Path(source).stem if name is None else name
    raw = RawDemo(
        name=stem,
        x=np.ascontiguousarray(values[:, state_idx]),
        t=t,
        y=y,
        source=source,
    )
    return raw, cols


def _rows(text: str, source: str) -> list[list[str]]:
    """The non-blank rows of a CSV text (a byte order mark dropped), header first."""
    if not isinstance(text, str):
        raise SchemaError(f"{source}: expected text, got {type(text).__name__}")
    if text.startswith("\ufeff"):
        text = text[1:]
    try:
        rows = [row for row in csv.reader(io.StringIO(text, newline=""), strict=True) if row]
    except csv.Error as exc:
        raise SchemaError(f"{source}: not a readable CSV table ({exc})") from None
    if not rows:
        raise SchemaError(f"{source}: the file is empty; expected a header row and data rows")
    return rows


def _cell_values(rows: list[list[str]], header: list[str], source: str) -> np.ndarray:
    """The data rows as a finite float64 array ``(rows, columns)``."""
    width = len(header)
    values = np.empty((len(rows), width), dtype=np.float64)
    for r, row in enumerate(rows):
        line = r + 2  # 1-based, counting the header (blank lines not counted)
        if len(row) != width:
            raise SchemaError(
                f"{source}: data row {line} has {len(row)} cells but the header has {width} "
                "columns; every row needs one value per column"
            )
        for j, cell in enumerate(row):
            s = cell.strip()
            if s == "":
                raise SchemaError(
                    f"{source}: data row {line}, column {header[j]!r} is empty; every cell "
                    "needs a number"
                )
            try:
                values[r, j] = float(s)
            except (ValueError, OverflowError):
                shown = s if len(s) <= 40 else s[:37] + "..."
                raise SchemaError(
                    f"{source}: data row {line}, column {header[j]!r} holds {shown!r}, which "
                    "is not a number (wrong dtype); cells must be numeric"
                ) from None
    bad = ~np.isfinite(values)
    if bad.any():
        r, j = (int(v) for v in np.argwhere(bad)[0])
        raise NonFiniteError(
            f"{source}: data row {r + 2}, column {header[j]!r} holds {values[r, j]}; values "
            "must be finite. Fix: repair or drop the sample"
        )
    return values


def _time_values(values: np.ndarray, time_idx: int, header: list[str], source: str):
    """The time column, checked to increase strictly."""
    t = values[:, time_idx].copy()
    steps = np.diff(t)
    if np.any(steps <= 0):
        r = int(np.argmax(steps <= 0))
        raise DemoValidationError(
            f"{source}: the time column {header[time_idx]!r} must increase strictly, but "
            f"row {r + 3} ({t[r + 1]}) does not come after row {r + 2} ({t[r]})"
        )
    return t


def _scene_values(values: np.ndarray, y_idx: list[int], header: list[str], source: str):
    """The scene vector ``(p,)``: the scene columns, the same on every row."""
    block = values[:, y_idx]
    changed = np.argwhere(block != block[0])
    if changed.size:
        r, k = (int(v) for v in changed[0])
        raise DemoValidationError(
            f"{source}: scene column {header[y_idx[k]]!r} must hold the same value on "
            f"every row, but row {r + 2} has {block[r, k]} (first row: {block[0, k]})"
        )
    return values[0, y_idx].copy()


def read_csv_file(
    path: str | os.PathLike[str],
    *,
    time_column: str = "t",
    scene_prefix: str = "y_",
    state_columns: Sequence[str] | None = None,
) -> tuple[RawDemo, CsvColumns]:
    """Read one CSV demo file without resampling (see :func:`parse_csv`).

    Raises:
        FileNotFoundError: ``path`` does not exist.
        SchemaError: the file is not UTF-8 text, or see :func:`parse_csv`.
    """
    source = os.fspath(path)
    if not os.path.exists(source):
        raise FileNotFoundError(f"no CSV file at {source!r}")
    try:
        with open(source, encoding="utf-8", newline="") as f:
            text = f.read()
    except UnicodeDecodeError as exc:
        raise SchemaError(f"{source}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    return parse_csv(
        text,
        source,
        time_column=time_column,
        scene_prefix=scene_prefix,
        state_columns=state_columns,
    )


def csv_paths(source: str | os.PathLike[str] | Sequence[str | os.PathLike[str]]) -> list[str]:
    """The CSV files a source names: a file, a directory (its ``*.csv``), or a list of files.

    Files of a directory are taken in natural order (``demo_2`` before ``demo_10``); a list
    keeps its order.

    Raises:
        FileNotFoundError: a path does not exist.
        SchemaError: a directory holds no ``.csv`` file, or the list is empty.
    """
    if isinstance(source, (str, os.PathLike)):
        path = os.fspath(source)
        if os.path.isdir(path):
            files = [
                os.path.join(path, f)
                for f in os.listdir(path)
                if f.lower().endswith(".csv") and os.path.isfile(os.path.join(path, f))
            ]
            if not files:
                raise SchemaError(f"{path}: the directory holds no .csv files")
            return sorted(files, key=lambda f: natural_key(os.path.basename(f)))
        if not os.path.exists(path):
            raise FileNotFoundError(f"no CSV file or directory at {path!r}")
        return [path]
    files = [os.fspath(p) for p in source]
    if not files:
        raise SchemaError("read_csv got an empty list of files")
    for f in files:
        if not os.path.exists(f):
            raise FileNotFoundError(f"no CSV file at {f!r}")
    return files


def check_columns_agree(items: Sequence[tuple[RawDemo, CsvColumns]]) -> list[str]:
    """Messages for files whose state columns or scene fields differ from the first file's."""
    out = []
    raw0, c0 = items[0]
    for raw, c in items[1:]:
        if c.state != c0.state:
            out.append(
                f"{raw.source}: state columns {list(c.state)} differ from {list(c0.state)} in "
                f"{raw0.source}"
            )
        if c.y_fields != c0.y_fields or c.p != c0.p:
            out.append(
                f"{raw.source}: scene fields {list(c.y_fields) or c.p} differ from "
                f"{list(c0.y_fields) or c0.p} in {raw0.source}"
            )
    return out


def read_csv(
    source: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
    *,
    T: int | None = None,
    resample: str = "normalized",
    dt: float | None = None,
    scale: float | Sequence[float] = 1.0,
    y_scale: float | Sequence[float] = 1.0,
    time_scale: float = 1.0,
    state_columns: Sequence[str] | None = None,
    time_column: str = "t",
    scene_prefix: str = "y_",
    dtype: torch.dtype | None = None,
    check_outliers: bool = True,
) -> DemoSet:
    """Read CSV demo files (one per demo, layout in the module docstring) into a DemoSet.

    Args:
        source: A file, a directory (all its ``*.csv`` files, in natural order) or a list of
            files (in that order).
        T: Common horizon to resample to; ``None``: no resampling (all files must have the
            same number of rows). See :mod:`torchikkt.data.resample`.
        resample: ``"normalized"`` or ``"time"``.
        dt: Time step of files without a time column; ``None``: unknown.
        scale: Factor on the states (a number or one per state column).
        y_scale: Factor on the scene parameters.
        time_scale: Factor on the time column (e.g. ``1e-3`` for milliseconds).
        state_columns: State columns to read, in order (``None``: all non-time, non-scene
            columns).
        time_column: Name of the time column.
        scene_prefix: Prefix of scene parameter columns.
        dtype: Result dtype; ``None``: float64.
        check_outliers: Refuse a sample far from its neighbours in value or velocity
            (:mod:`torchikkt.data.outliers`); ``False``: the opt-out (recipe:
            ``demos: {path: ..., check_outliers: false}``).

    Returns:
        A :class:`~torchikkt.DemoSet` named by the file stems.

    Raises:
        FileNotFoundError: a file does not exist.
        SchemaError: a malformed file (see :func:`parse_csv`).
        NonFiniteError: a NaN or inf cell.
        DemoValidationError: files that disagree (columns, lengths without ``T``) or a bad
            demo (see :func:`parse_csv`).
    """
    items = [
        read_csv_file(
            f, time_column=time_column, scene_prefix=scene_prefix, state_columns=state_columns
        )
        for f in csv_paths(source)
    ]
    problems = check_columns_agree(items)
    if problems:
        raise DemoValidationError(
            problems[0]
            + "; all files of a set need the same columns"
            + (f" ({len(problems) - 1} more)" if len(problems) > 1 else "")
        )
    raws = [r for r, _ in items]
    cols = items[0][1]
    return assemble(
        raws,
        T=T,
        resample=resample,
        dt=dt,
        scale=scale,
        y_scale=y_scale,
        time_scale=time_scale,
        y_fields=cols.y_fields,
        x_names=cols.x_names,
        dtype=dtype,
        check_outliers=check_outliers,
    )


_BAD_NAME = re.compile(r"[/\\\x00-\x1f]")


def _file_name(name: str) -> str:
    if name in (".", "..") or name.startswith(".") or _BAD_NAME.search(name):
        raise DemoValidationError(
            f"demo name {name!r} cannot be used as a CSV file name (it starts with '.' or "
            "holds a slash or a control character); rename the demo"
        )
    return name + ".csv"


def _fmt(v: float) -> str:
    return repr(float(v))


def csv_header(
    demos: DemoSet, time_column: str = "t", scene_prefix: str = "y_"
) -> tuple[list[str], int]:
    """The header :func:`write_csv` writes for ``demos`` and the number of state columns.

    Raises:
        DemoValidationError: a state or field name that would read back differently.
    """
    state = list(demos.x_names) if demos.x_names is not None else [f"x{i}" for i in range(demos.n)]
    for s in state:
        if s != s.strip() or s == time_column or s.startswith(scene_prefix):
            raise DemoValidationError(
                f"x_names entry {s!r} cannot be a CSV state column: it has surrounding "
                f"spaces, is the time column {time_column!r} or starts with the scene prefix "
                f"{scene_prefix!r}; rename it"
            )
    scene: list[str] = []
    if demos.y_fields:
        for fname, size in demos.y_fields:
            if "[" in fname or "]" in fname or fname != fname.strip():
                raise DemoValidationError(
                    f"y field name {fname!r} cannot be a CSV column (brackets or surrounding "
                    "spaces); rename it"
                )
            label = f"{scene_prefix}{fname}"
            scene += [label] if size == 1 else [f"{label}[{k}]" for k in range(size)]
    else:
        scene = [f"{scene_prefix}[{k}]" for k in range(demos.p)]
    head = ([time_column] if demos.dt is not None else []) + state + scene
    return head, len(state)


def write_csv(
    demos: DemoSet,
    directory: str | os.PathLike[str],
    *,
    time_column: str = "t",
    scene_prefix: str = "y_",
) -> list[Path]:
    """Write one CSV file per demo into ``directory`` (layout in the module docstring).

    Files are named ``NAME.csv`` after the demo names (``demo_000.csv`` ... when the set has
    none) and written atomically. The directory is created if needed.

    Args:
        demos: The set.
        directory: Output directory.
        time_column: Name of the time column (written when ``demos.dt`` is known).
        scene_prefix: Prefix of the scene columns.

    Returns:
        The written paths, in demo order (pass them to :func:`read_csv` to keep the order).

    Raises:
        DemoValidationError: a demo name that is not a safe file name, or a state / field
            name that would not read back the same.
    """
    head, _ = csv_header(demos, time_column, scene_prefix)
    out_dir = Path(directory)
    out_dir.mkdir(parents=True, exist_ok=True)
    if demos.names is not None:
        names = list(demos.names)
    else:
        width = max(3, len(str(demos.D - 1)))
        names = [f"demo_{d:0{width}d}" for d in range(demos.D)]
    files = [_file_name(nm) for nm in names]
    lowered = [f.lower() for f in files]
    if len(set(lowered)) != len(lowered):
        raise DemoValidationError(
            "demo names differ only in letter case, which some file systems cannot tell "
            "apart; rename them"
        )
    x = demos.x.detach().cpu().to(torch.float64).numpy()
    y = demos.y.detach().cpu().to(torch.float64).numpy()
    paths = []
    for d, fname in enumerate(files):
        ycells = [_fmt(v) for v in y[d]]
        lines = []
        for k in range(demos.T + 1):
            row = [_fmt(float(k) * demos.dt)] if demos.dt is not None else []
            row += [_fmt(v) for v in x[d, k]] + ycells
            lines.append(row)
        path = out_dir / fname

        def write(f, rows=lines):
            buf = io.StringIO()
            w = csv.writer(buf, lineterminator="\n")
            w.writerow(head)
            w.writerows(rows)
            f.write(buf.getvalue().encode("utf-8"))

        atomic_write(path, write)
        paths.append(path)
    return paths
