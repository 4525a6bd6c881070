"""One entry point for every demo file format: :func:`load_demos` and :func:`save_demos`.

===========  =========================================  =======================================
format       path                                       reader / writer
===========  =========================================  =======================================
``npz``      ``*.npz`` (the native ``DemoSet.save``)    :func:`read_npz` / ``DemoSet.save``
``csv``      ``*.csv``, a directory of them, or a list  :func:`~.csv_format.read_csv` /
                                                        :func:`~.csv_format.write_csv`
``hdf5``     ``*.h5``, ``*.hdf5``, ``*.he5``            :func:`~.hdf5_format.read_hdf5` /
                                                        :func:`~.hdf5_format.write_hdf5`
``lerobot``  a folder with ``meta/info.json``           :func:`~.lerobot_format.read_lerobot` /
                                                        :func:`~.lerobot_format.write_lerobot`
===========  =========================================  =======================================

A folder with ``meta/info.json`` is a LeRobot dataset, any other folder a set of CSV files. A
file with another suffix is recognized by its first bytes (zip archive: npz, HDF5 signature:
hdf5, else csv).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..demos import DemoSet
from ..errors import ConfigError, SchemaError
from .csv_format import read_csv, write_csv
from .hdf5_format import HDF5_SIGNATURE, read_hdf5, write_hdf5
from .lerobot_format import is_lerobot_folder, read_lerobot, write_lerobot
from .outliers import check_outliers_flag, reject_outliers
from .resample import resample_demos

__all__ = ["FORMATS", "detect_format", "load_demos", "read_npz", "read_plan", "save_demos"]

FORMATS = ("npz", "csv", "hdf5", "lerobot")
"""The demo file formats."""

_SUFFIX = {".npz": "npz", ".csv": "csv", ".h5": "hdf5", ".hdf5": "hdf5", ".he5": "hdf5"}


def detect_format(path: str | os.PathLike[str]) -> str:
    """The format of a demo file or directory: ``"npz"``, ``"csv"``, ``"hdf5"`` or ``"lerobot"``.

    A directory with ``meta/info.json`` is a LeRobot dataset, another directory a set of CSV
    files; for a file a known suffix decides, otherwise the first bytes.

    Raises:
        FileNotFoundError: ``path`` does not exist.
    """
    source = os.fspath(path)
    if os.path.isdir(source):
        return "lerobot" if is_lerobot_folder(source) else "csv"
    if not os.path.exists(source):
        raise FileNotFoundError(f"no demo file at {source!r}")
    suffix = Path(source).suffix.lower()
    if suffix in _SUFFIX:
        return _SUFFIX[suffix]
    with open(source, "rb") as f:
        head = f.read(8)
    if head.startswith(b"PK"):
        return "npz"
    if head == HDF5_SIGNATURE:
        return "hdf5"
    return "csv"


def read_npz(
    path: str | os.PathLike[str],
    *,
    T: int | None = None,
    scale: float | Sequence[float] = 1.0,
    dtype: torch.dtype | None = None,
    check_outliers: bool = True,
) -> DemoSet:
    """Read a native ``.npz`` demo file (:meth:`~torchikkt.DemoSet.load`), optionally resampled.

    Args:
        path: The file.
        T: New horizon (:func:`~.resample.resample_demos`), or ``None`` to keep it.
        scale: Factor on the states (a number or ``(n,)``).
        dtype: Convert to this dtype, or ``None`` to keep the stored one.
        check_outliers: Refuse a sample far from its neighbours in value or velocity
            (:mod:`torchikkt.data.outliers`); ``False``: the opt-out (recipe:
            ``demos: {path: ..., check_outliers: false}``).

    Returns:
        The :class:`~torchikkt.DemoSet`.

    Raises:
        FileNotFoundError, SchemaError, ShapeError, NonFiniteError, DemoValidationError: see
            :meth:`~torchikkt.DemoSet.load`.
        DemoOutlierError: a demo holds an outlier (names the demo, step and value).
        ConfigError: a bad ``T`` or ``scale``.
    """
    demos = DemoSet.load(path)
    if check_outliers_flag(check_outliers):
        reject_outliers(demos, source=os.fspath(path))
    if T is not None:
        demos = resample_demos(demos, T)
    s = np.asarray(scale, dtype=np.float64)
    if s.ndim > 1 or (s.ndim == 1 and s.shape[0] != demos.n) or not np.all(s > 0):
        raise ConfigError(f"scale must be a positive number or {demos.n} numbers, got {scale!r}")
    if not np.all(s == 1.0):
        factor = torch.as_tensor(s, dtype=demos.dtype, device=demos.device)
        demos = demos._replace(x=demos.x * factor)
    if dtype is not None:
        demos = demos.to(dtype=dtype)
    return demos


def read_plan(path: str | os.PathLike[str], *, dt: float | None = None) -> DemoSet:
    """The planned motions in a ``plan.npz`` of ``torchikkt plan`` (``x``, ``y``) as demos.

    Args:
        path: The plan file.
        dt: Their time step (the file does not record it), or ``None``: unknown.

    Returns:
        The :class:`~torchikkt.DemoSet` of the plans, named ``plan_0``, ``plan_1``, ...

    Raises:
        FileNotFoundError: no file at ``path``.
        SchemaError: not an npz with ``x (B, T+1, n)`` and ``y (B, p)``.
    """
    source = os.fspath(path)
    if not os.path.isfile(source):
        raise FileNotFoundError(f"no plan file at {source!r}")
    try:
        with np.load(source, allow_pickle=False) as data:
            x, y = np.asarray(data["x"]), np.asarray(data["y"])
    except (KeyError, ValueError, OSError) as exc:
        raise SchemaError(
            f"{source}: not a plan file of `torchikkt plan` (an npz with x and y): {exc}"
        ) from None
    if x.ndim != 3 or y.ndim != 2 or y.shape[0] != x.shape[0]:
        raise SchemaError(
            f"{source}: x {list(x.shape)} and y {list(y.shape)} are not plans "
            "(x (B, T+1, n), y (B, p))"
        )
    return DemoSet(
        torch.as_tensor(x),
        torch.as_tensor(y) if y.shape[1] else None,  # type: ignore[arg-type]
        dt=dt,
        names=tuple(f"plan_{b}" for b in range(x.shape[0])),
    )


def is_plan_file(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is an npz with ``x`` and ``y`` and no demo ``schema`` (a plan file)."""
    source = os.fspath(path)
    if not (os.path.isfile(source) and detect_format(source) == "npz"):
        return False
    try:
        with np.load(source, allow_pickle=False) as data:
            keys = set(data.files)
    except (ValueError, OSError):
        return False
    return {"x", "y"} <= keys and "schema" not in keys


def load_demos(
    path: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
    format: str | None = None,
    **options: Any,
) -> DemoSet:
    """Load demonstrations from any supported format.

    Args:
        path: A file, a directory of CSV files, a LeRobot dataset folder, or a list of CSV
            files.
        format: ``"npz"``, ``"csv"``, ``"hdf5"`` or ``"lerobot"``; ``None``:
            :func:`detect_format`.
        **options: Passed to the reader (``T``, ``resample``, ``dt``, ``scale``, ... and the
            format's own options such as ``state_key`` or LeRobot's ``scene_keys`` and
            ``episodes``).

    Returns:
        The :class:`~torchikkt.DemoSet`.

    Raises:
        ConfigError: an unknown format or an option the reader does not take.
        FileNotFoundError, SchemaError, DemoValidationError, NonFiniteError: from the reader.
    """
    if not isinstance(path, (str, os.PathLike)):
        fmt = "csv" if format is None else format
    else:
        fmt = detect_format(path) if format is None else format
    readers: dict[str, Callable[..., DemoSet]] = {
        "npz": read_npz,
        "csv": read_csv,
        "hdf5": read_hdf5,
        "lerobot": read_lerobot,
    }
    if fmt not in readers:
        raise ConfigError(f"unknown demo format {fmt!r}; choose one of {list(FORMATS)}")
    try:
        return readers[fmt](path, **options)
    except TypeError as exc:
        if "unexpected keyword" in str(exc):
            raise ConfigError(f"the {fmt} reader does not take that option: {exc}") from None
        raise


def save_demos(
    demos: DemoSet,
    path: str | os.PathLike[str],
    format: str | None = None,
    **options: Any,
) -> list[Path]:
    """Write demonstrations in any supported format.

    Args:
        demos: The set.
        path: ``*.npz`` or ``*.h5`` / ``*.hdf5`` file, or (for CSV and LeRobot) a directory.
        format: ``"npz"``, ``"csv"``, ``"hdf5"`` or ``"lerobot"``; ``None``: from the suffix
            (no known suffix: a CSV directory).
        **options: Passed to the writer.

    Returns:
        The written files.

    Raises:
        ConfigError: an unknown format.
    """
    source = os.fspath(path)
    fmt = format or _SUFFIX.get(Path(source).suffix.lower(), "csv")
    if fmt == "npz":
        demos.save(source, **options)
        return [Path(source)]
    if fmt == "hdf5":
        return [write_hdf5(demos, source, **options)]
    if fmt == "lerobot":
        return [write_lerobot(demos, source, **options)]
    if fmt == "csv":
        if Path(source).suffix.lower() == ".csv":
            raise ConfigError(
                f"CSV demos are written one file per demo into a directory; pass a directory, "
                f"not {source!r}"
            )
        return write_csv(demos, source, **options)
    raise ConfigError(f"unknown demo format {fmt!r}; choose one of {list(FORMATS)}")
