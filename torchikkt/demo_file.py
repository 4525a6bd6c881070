"""The native demo file: an ``.npz`` archive of schema ``torchikkt.demos``.

:meth:`~torchikkt.DemoSet.save` writes an uncompressed ``.npz`` archive (exactly at the path
given; no suffix is appended) and :meth:`~torchikkt.DemoSet.load` reads it back with
``allow_pickle=False``. Schema ``torchikkt.demos``, version 1:

| key             | dtype      | shape        | meaning                                 |
|-----------------|------------|--------------|-----------------------------------------|
| `schema`        | str        | ()           | always `"torchikkt.demos"`              |
| `version`       | int64      | ()           | schema version, `1`                     |
| `x`             | float32/64 | (D, T+1, n)  | trajectories; `x[:, 0]` is `x_0`        |
| `y`             | as `x`     | (D, p)       | scene parameters; `p` may be 0          |
| `dt`            | float64    | ()           | time step (s); NaN means unknown        |
| `names`         | str        | (D,) or (0,) | unique demo names; empty: none          |
| `y_field_names` | str        | (F,)         | names of column slices of `y`, in order |
| `y_field_sizes` | int64      | (F,)         | their widths; sum to `p` if `F > 0`     |
| `x_names`       | str        | (n,) or (0,) | state dimension names; empty: none      |

Readers reject a file whose ``schema`` differs or whose ``version`` is newer than they know,
and ignore keys they do not know. The dtype of ``x`` and ``y`` survives a round trip.

:meth:`~torchikkt.DemoSet.save` and :meth:`~torchikkt.DemoSet.load` call
:func:`write_demo_file` and :func:`read_demo_file`.
"""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np

from .errors import InputFileError, SchemaError
from .io import atomic_write

__all__ = ["SCHEMA_NAME", "SCHEMA_VERSION", "read_demo_file", "write_demo_file"]

SCHEMA_NAME = "torchikkt.demos"
"""Value of the ``schema`` key in a saved demo file."""

SCHEMA_VERSION = 1
"""The newest ``version`` of the demo file schema this module reads and the one it writes."""


def write_demo_file(path: str | os.PathLike[str], demos: Any) -> None:
    """Write ``demos`` (a :class:`~torchikkt.DemoSet`) to ``path`` atomically (see
    :meth:`~torchikkt.DemoSet.save`)."""
    arrays: dict[str, Any] = {
        "schema": np.array(SCHEMA_NAME),
        "version": np.array(SCHEMA_VERSION, dtype=np.int64),
        "x": demos.x.detach().cpu().numpy(),
        "y": demos.y.detach().cpu().numpy(),
        "dt": np.array(math.nan if demos.dt is None else demos.dt, dtype=np.float64),
        "names": np.array(list(demos.names or ()), dtype=np.str_),
        "y_field_names": np.array([f for f, _ in demos.y_fields], dtype=np.str_),
        "y_field_sizes": np.array([s for _, s in demos.y_fields], dtype=np.int64),
        "x_names": np.array(list(demos.x_names or ()), dtype=np.str_),
    }
    atomic_write(path, lambda f: np.savez(f, **arrays))


def read_demo_file(source: str) -> dict[str, Any]:
    """The :class:`~torchikkt.DemoSet` constructor arguments stored in the file ``source``
    (errors as :meth:`~torchikkt.DemoSet.load` lists them, but the validation of the data)."""
    if not os.path.exists(source):
        raise InputFileError(f"no DemoSet file at {source!r}.")
    if os.path.isdir(source):
        raise InputFileError(
            f"{source!r} is a folder, not a DemoSet file; give the .npz file inside it"
        )
    try:
        data = np.load(source, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        if isinstance(exc, (IsADirectoryError, PermissionError)):
            raise
        raise SchemaError(
            f"{source!r} is not an npz archive of schema {SCHEMA_NAME!r} ({exc}). "
            "Fix: pass a file written by DemoSet.save."
        ) from exc
    except Exception as exc:  # e.g. zipfile.BadZipFile for a truncated archive
        raise SchemaError(
            f"{source!r} is not a readable npz archive ({type(exc).__name__}: {exc}). "
            "Fix: pass a file written by DemoSet.save."
        ) from exc
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise SchemaError(
            f"{source!r} holds a single array, not an npz archive of schema "
            f"{SCHEMA_NAME!r}. Fix: pass a file written by DemoSet.save."
        )
    with data:
        return _read_npz(data, source)


def _read_key(data: Any, key: str, source: str, expected: str) -> np.ndarray:
    if key not in data.files:
        raise SchemaError(
            f"{source!r} lacks key {key!r} (expected {expected}). It is not a valid "
            f"{SCHEMA_NAME!r} file; re-save it with DemoSet.save."
        )
    try:
        return np.asarray(data[key])
    except Exception as exc:
        raise SchemaError(
            f"{source!r}: key {key!r} cannot be read without pickle ({exc}); expected {expected}."
        ) from exc


def _read_str_array(data: Any, key: str, source: str, expected: str) -> list[str]:
    arr = _read_key(data, key, source, expected)
    if arr.ndim != 1 or (arr.size > 0 and arr.dtype.kind != "U"):
        raise SchemaError(
            f"{source!r}: key {key!r} must be {expected}, got dtype {arr.dtype} shape {arr.shape}."
        )
    return [str(s) for s in arr.tolist()]


def _read_npz(data: Any, source: str) -> dict[str, Any]:
    """Check the schema of an open npz archive and return the DemoSet constructor kwargs."""
    schema = _read_key(data, "schema", source, f"the string {SCHEMA_NAME!r}")
    if schema.shape != () or schema.dtype.kind != "U" or str(schema) != SCHEMA_NAME:
        raise SchemaError(
            f"{source!r}: key 'schema' must be the string {SCHEMA_NAME!r}, got "
            f"{schema.tolist()!r}. It is not a torchikkt demo file."
        )
    version = _read_key(data, "version", source, f"the integer {SCHEMA_VERSION}")
    if version.shape != () or version.dtype.kind not in "iu":
        raise SchemaError(
            f"{source!r}: key 'version' must be an integer scalar (expected "
            f"{SCHEMA_VERSION}), got {version.tolist()!r} of dtype {version.dtype}."
        )
    v = int(version)
    if v > SCHEMA_VERSION:
        raise SchemaError(
            f"{source!r}: key 'version' is {v}, newer than this torchikkt reads (expected "
            f"<= {SCHEMA_VERSION}). Fix: upgrade torchikkt."
        )
    if v < 1:
        raise SchemaError(
            f"{source!r}: key 'version' is {v}; expected {SCHEMA_VERSION}. The file is corrupt."
        )
    x = _read_key(data, "x", source, "a float array (D, T+1, n)")
    y = _read_key(data, "y", source, "a float array (D, p)")
    dt_arr = _read_key(data, "dt", source, "a float scalar (NaN for unknown)")
    if dt_arr.shape != () or dt_arr.dtype.kind != "f":
        raise SchemaError(
            f"{source!r}: key 'dt' must be a float scalar (NaN for unknown), got dtype "
            f"{dt_arr.dtype} shape {dt_arr.shape}."
        )
    dt = float(dt_arr)
    names = _read_str_array(data, "names", source, "a str array (D,) or empty")
    field_names = _read_str_array(data, "y_field_names", source, "a str array (F,)")
    sizes = _read_key(data, "y_field_sizes", source, "an int64 array (F,)")
    if sizes.ndim != 1 or (sizes.size > 0 and sizes.dtype.kind not in "iu"):
        raise SchemaError(
            f"{source!r}: key 'y_field_sizes' must be an int64 array (F,), got dtype "
            f"{sizes.dtype} shape {sizes.shape}."
        )
    if sizes.shape[0] != len(field_names):
        raise SchemaError(
            f"{source!r}: keys 'y_field_names' ({len(field_names)}) and 'y_field_sizes' "
            f"({sizes.shape[0]}) must have the same length."
        )
    x_names = _read_str_array(data, "x_names", source, "a str array (n,) or empty")
    return {
        "x": x,
        "y": y,
        "dt": None if math.isnan(dt) else dt,
        "names": tuple(names) if names else None,
        "y_fields": tuple(zip(field_names, (int(s) for s in sizes.tolist()))),
        "x_names": tuple(x_names) if x_names else None,
    }
