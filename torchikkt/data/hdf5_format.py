"""Demonstrations in HDF5 files with the robomimic layout.

Needs the optional dependency h5py (``pip install 'torchikkt[hdf5]'``); without it every
function here raises :class:`~torchikkt.data.resample.MissingDependencyError`.

Layout read
-----------
The robomimic convention: a group ``data`` with one group per demonstration named
``demo_N`` (taken in the order of ``N``; other members of ``data`` are ignored). Inside a demo
group the reader takes, by paths relative to the group:

* ``state_key``: the state, one dataset of shape ``(L,)`` or ``(L, k)``, e.g.
  ``"obs/robot0_eef_pos"``; several keys are concatenated along the last axis. Only float32 /
  float64 datasets are accepted. Files written by :func:`write_hdf5` name their key in the
  ``data`` attribute ``torchikkt_state_key``; for other files it must be passed (the error
  lists the datasets the first demo has).
* ``y_key`` (optional): the scene parameters, ``(p,)``, or ``(L, p)`` constant over time.
* ``time_key`` (optional): the sample times, ``(L,)`` strictly increasing.
* ``filter_key`` (optional): keep only the demos listed in the dataset ``mask/<filter_key>``
  (robomimic's train / valid splits).

``dt`` comes, first found, from ``time_key``, the ``dt`` argument, the ``data`` attribute
``dt``, or ``1 / control_freq`` from the robomimic ``env_args`` JSON attribute. Demo names are
the ``name`` attribute of each demo group, else the group name.

Layout written
--------------
:func:`write_hdf5` writes a file the reader reads back exactly (same ``x`` dtype and values,
``y``, ``dt``, ``names``, ``y_fields``, ``x_names``):

===================================  =========================================================
path                                 content
===================================  =========================================================
``data`` attrs                       ``total`` (D), ``torchikkt_schema`` ``"torchikkt.demos"``,
                                     ``torchikkt_version`` 1, ``torchikkt_state_key``,
                                     ``torchikkt_y_key``, ``dt`` (NaN: unknown), ``named``,
                                     ``y_field_names``, ``y_field_sizes``, ``x_names``
``data/demo_i`` attrs                ``num_samples`` (T+1), ``name`` (when named)
``data/demo_i/obs/state``            ``(T+1, n)`` states (the default ``state_key``)
``data/demo_i/scene``                ``(p,)`` scene parameters (the default ``y_key``)
===================================  =========================================================
"""

from __future__ import annotations

import io
import json
import math
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..demos import SCHEMA_NAME, DemoSet
from ..errors import DemoValidationError, IKKTError, SchemaError
from ..io import atomic_write
from .resample import MissingDependencyError, RawDemo, assemble, consistency_problems

__all__ = ["HDF5_SIGNATURE", "Hdf5Scan", "read_hdf5", "scan_hdf5", "write_hdf5"]

HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
"""The first 8 bytes of an HDF5 file."""

_DEMO = re.compile(r"^demo_([0-9]+)$")
_VERSION = 1


def _h5py():
    try:
        import h5py
    except ImportError as exc:
        raise MissingDependencyError(
            "HDF5 demo files need the optional dependency h5py; install it with "
            "pip install 'torchikkt[hdf5]' (or pip install h5py)"
        ) from exc
    return h5py


def _str(value: Any) -> str:
    if isinstance(value, bytes):
        return value.decode("utf-8", errors="replace")
    if isinstance(value, np.ndarray) and value.shape == ():
        return _str(value.item())
    return str(value)


def _str_list(value: Any) -> list[str]:
    arr = np.asarray(value)
    if arr.ndim == 0:
        return [_str(arr.item())]
    return [_str(v) for v in arr.tolist()]


@dataclass
class Hdf5Scan:
    """What :func:`scan_hdf5` found in a file.

    Attributes:
        raws: The demos that could be read.
        problems: ``(error class, message)`` for everything wrong, in file order.
        demo_groups: All ``demo_N`` groups, in order (after ``filter_key``).
        state_keys: The state keys used (empty when none is known).
        datasets: ``path -> (shape, dtype)`` of the datasets of the first demo group.
        dt: ``dt`` from the file's attributes, or ``None``.
        named: Whether the demos carry names (``False`` for torchikkt files written without).
        y_fields: Scene fields from the file's attributes (or ``()``).
        x_names: State names from the attributes, or made from the keys.
        torchikkt: Whether the file was written by :func:`write_hdf5`.
    """

    raws: list[RawDemo] = field(default_factory=list)
    problems: list[tuple[type[IKKTError], str]] = field(default_factory=list)
    demo_groups: list[str] = field(default_factory=list)
    state_keys: list[str] = field(default_factory=list)
    datasets: dict[str, tuple[tuple[int, ...], str]] = field(default_factory=dict)
    dt: float | None = None
    named: bool = True
    y_fields: tuple[tuple[str, int], ...] = ()
    x_names: tuple[str, ...] | None = None
    torchikkt: bool = False


def _list_datasets(group, h5py) -> dict[str, tuple[tuple[int, ...], str]]:
    out: dict[str, tuple[tuple[int, ...], str]] = {}

    def visit(name, obj):
        if isinstance(obj, h5py.Dataset):
            out[name] = (tuple(obj.shape), str(obj.dtype))

    group.visititems(visit)
    return out


def _read_float(group, key: str, where: str, h5py) -> np.ndarray:
    if key not in group:
        raise SchemaError(f"{where} lacks dataset {key!r}")
    ds = group[key]
    if not isinstance(ds, h5py.Dataset):
        raise SchemaError(f"{where}/{key} is a group, not a dataset")
    if ds.dtype not in (np.float32, np.float64):
        raise SchemaError(
            f"{where}/{key} has dtype {ds.dtype} (wrong dtype); expected float32 or float64. "
            "Fix: convert the dataset to float"
        )
    try:
        return np.asarray(ds[()])
    except (OSError, RuntimeError, ValueError) as exc:
        raise SchemaError(
            f"{where}/{key} cannot be read ({exc}); the file may be truncated"
        ) from None


def _attr_number(attrs, key: str, default, kind, source: str):
    """The ``data`` group's attribute ``key`` as one number (``kind``: int, float, bool);
    anything else is a SchemaError naming it."""
    value = attrs.get(key, default)
    try:
        arr = np.asarray(value)
        if arr.size != 1 or arr.dtype.kind not in "biuf":
            raise TypeError
        return kind(arr.reshape(()))
    except (TypeError, ValueError, OverflowError):
        raise SchemaError(
            f"{source}: attribute data.{key} is {value!r}; expected one number"
        ) from None


def _attr_ints(attrs, key: str, source: str) -> list[int]:
    """The ``data`` group's attribute ``key`` as a list of integers (a SchemaError else)."""
    arr = np.asarray(attrs.get(key, np.zeros(0, dtype=np.int64)))
    if arr.ndim > 1 or (arr.size and arr.dtype.kind not in "iu"):
        raise SchemaError(f"{source}: attribute data.{key} is {arr!r}; expected integers")
    return [int(v) for v in arr.reshape(-1).tolist()]


def _env_dt(attrs) -> float | None:
    if "env_args" not in attrs:
        return None
    try:
        env = json.loads(_str(attrs["env_args"]))
        freq = float(env["env_kwargs"]["control_freq"])
    except (ValueError, KeyError, TypeError):
        return None
    return 1.0 / freq if math.isfinite(freq) and freq > 0 else None


def scan_hdf5(
    path: str | os.PathLike[str],
    *,
    state_key: str | Sequence[str] | None = None,
    y_key: str | None = None,
    time_key: str | None = None,
    filter_key: str | None = None,
) -> Hdf5Scan:
    """Read what can be read from an HDF5 demo file and list what is wrong.

    Args:
        path: The file.
        state_key: State dataset path(s) inside each demo group (``None``: the file's own).
        y_key: Scene dataset path inside each demo group (``None``: the file's own, or none).
        time_key: Time dataset path inside each demo group, or ``None``.
        filter_key: Name of a ``mask/<filter_key>`` list of demos to keep, or ``None``.

    Returns:
        An :class:`Hdf5Scan`; a file that cannot be opened yields one problem and no demos.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        MissingDependencyError: h5py is not installed.
    """
    h5py = _h5py()
    source = os.fspath(path)
    if not os.path.exists(source):
        raise FileNotFoundError(f"no HDF5 file at {source!r}")
    scan = Hdf5Scan()
    try:
        f = h5py.File(source, "r")
    except (OSError, ValueError) as exc:
        scan.problems.append(
            (SchemaError, f"{source}: not a readable HDF5 file ({exc}); it may be truncated")
        )
        return scan
    try:
        with f:
            _scan_open(f, source, scan, h5py, state_key, y_key, time_key, filter_key)
    except (OSError, RuntimeError, KeyError) as exc:
        scan.problems.append(
            (SchemaError, f"{source}: reading failed ({exc}); the file may be truncated")
        )
    return scan


def _scan_open(f, source, scan: Hdf5Scan, h5py, state_key, y_key, time_key, filter_key) -> None:
    if "data" not in f or not isinstance(f["data"], h5py.Group):
        top = sorted(f.keys())[:10]
        scan.problems.append(
            (
                SchemaError,
                f"{source}: no 'data' group (top level has {top}); expected the robomimic "
                "layout data/demo_N/...",
            )
        )
        return
    data = f["data"]
    attrs = data.attrs
    scan.torchikkt = _str(attrs.get("torchikkt_schema", "")) == SCHEMA_NAME
    if scan.torchikkt:
        try:
            version = _attr_number(attrs, "torchikkt_version", _VERSION, int, source)
        except SchemaError as exc:
            scan.problems.append((SchemaError, str(exc)))
            return
        if version > _VERSION:
            scan.problems.append(
                (
                    SchemaError,
                    f"{source}: torchikkt_version {version} is newer than this "
                    f"torchikkt reads ({_VERSION}); upgrade torchikkt",
                )
            )
            return
    groups = _demo_groups(f, data, source, scan, h5py, filter_key)
    if groups is None:
        return
    scan.datasets = _list_datasets(data[groups[0]], h5py)
    chosen = _state_keys(attrs, source, scan, groups[0], state_key)
    if chosen is None:
        return
    keys, own_key = chosen
    scan.state_keys = keys
    if y_key is None and "torchikkt_y_key" in attrs:
        y_key = _str(attrs["torchikkt_y_key"])
    try:
        _read_metadata(attrs, source, scan, own_key)
    except SchemaError as exc:
        scan.problems.append((SchemaError, str(exc)))
        return
    for g in groups:
        where = f"{source}:data/{g}"
        grp = data[g]
        try:
            x, names = _group_state(grp, keys, where, h5py)
            if not own_key and not scan.raws:
                scan.x_names = tuple(names)
            y = np.zeros(0) if y_key is None else _group_scene(grp, y_key, x.shape[0], where, h5py)
            t = None if time_key is None else _group_time(grp, time_key, x.shape[0], where, h5py)
            name = _str(grp.attrs["name"]) if "name" in grp.attrs else g
            scan.raws.append(RawDemo(name=name, x=x, t=t, y=y, source=where))
        except (SchemaError, DemoValidationError) as exc:
            scan.problems.append((type(exc), str(exc)))


def _demo_groups(f, data, source, scan: Hdf5Scan, h5py, filter_key) -> list[str] | None:
    """The ``demo_N`` groups to read, in ``N`` order (those of ``mask/filter_key`` when
    given); ``None`` (with a problem noted) when there are none."""
    numbered = {}
    for k in data.keys():
        m = _DEMO.match(k)
        if m and isinstance(data[k], h5py.Group):
            numbered[k] = int(m.group(1))
    groups = sorted(numbered, key=numbered.__getitem__)
    if filter_key is not None:
        mask_path = f"mask/{filter_key}"
        if mask_path not in f:
            masks = sorted(f["mask"].keys()) if "mask" in f else []
            scan.problems.append(
                (SchemaError, f"{source}: no filter key {mask_path!r}; the file has {masks}")
            )
            return None
        keep = _str_list(f[mask_path][()])
        unknown = [k for k in keep if k not in groups]
        if unknown:
            scan.problems.append(
                (SchemaError, f"{source}: {mask_path} lists unknown demos {unknown[:5]}")
            )
        groups = [g for g in keep if g in groups]
    scan.demo_groups = groups
    if not groups:
        scan.problems.append(
            (SchemaError, f"{source}: 'data' holds no demo_N groups (robomimic layout)")
        )
        return None
    return groups


def _state_keys(attrs, source, scan: Hdf5Scan, first: str, state_key):
    """``(state keys, whether they are the ones a torchikkt-written file names)``, or
    ``None`` (with a problem noted) when there are none."""
    if state_key is None:
        key = attrs.get("torchikkt_state_key")
        if key is None:
            shown = ", ".join(f"{k} {list(s)}" for k, (s, _) in list(scan.datasets.items())[:20])
            scan.problems.append(
                (
                    SchemaError,
                    f"{source}: no state key given and the file does not name one; pass "
                    f"state_key= one (or a list) of the datasets of {first}: {shown}",
                )
            )
            return None
        return [_str(key)], True
    own_key = scan.torchikkt and [_str(attrs.get("torchikkt_state_key", ""))] == (
        [state_key] if isinstance(state_key, str) else list(state_key)
    )
    keys = [state_key] if isinstance(state_key, str) else list(state_key)
    if not keys:
        scan.problems.append((SchemaError, "state_key is an empty list"))
        return None
    return keys, own_key


def _read_metadata(attrs, source, scan: Hdf5Scan, own_key: bool) -> None:
    """``dt`` (robomimic's ``env_args`` too) and a torchikkt-written file's names."""
    if "dt" in attrs:
        v = _attr_number(attrs, "dt", None, float, source)
        scan.dt = v if math.isfinite(v) and v > 0 else None
    else:
        scan.dt = _env_dt(attrs)
    if scan.torchikkt:
        scan.named = _attr_number(attrs, "named", True, bool, source)
        fnames = _str_list(attrs.get("y_field_names", np.zeros(0, dtype=object)))
        fsizes = _attr_ints(attrs, "y_field_sizes", source)
        if len(fnames) != len(fsizes):
            scan.problems.append(
                (SchemaError, f"{source}: attributes y_field_names and y_field_sizes differ")
            )
        else:
            scan.y_fields = tuple(zip(fnames, fsizes))
        xn = _str_list(attrs.get("x_names", np.zeros(0, dtype=object)))
        scan.x_names = tuple(xn) if xn and own_key else None


def _group_state(grp, keys: list[str], where: str, h5py) -> tuple[np.ndarray, list[str]]:
    """A demo group's states ``(L, n)`` (the ``keys`` side by side) and their names."""
    parts: list[np.ndarray] = []
    names: list[str] = []
    for key in keys:
        arr = _read_float(grp, key, where, h5py)
        if arr.ndim == 1:
            arr = arr[:, None]
            names.append(key)
        elif arr.ndim == 2:
            names += [f"{key}[{j}]" for j in range(arr.shape[1])]
        else:
            raise SchemaError(
                f"{where}/{key} has shape {arr.shape}; a state dataset must be (L,) or (L, k)"
            )
        if parts and arr.shape[0] != parts[0].shape[0]:
            raise SchemaError(
                f"{where}: state datasets have different lengths ({parts[0].shape[0]} "
                f"in {keys[0]!r}, {arr.shape[0]} in {key!r})"
            )
        parts.append(arr)
    dtypes = {p.dtype for p in parts}
    x = np.concatenate(parts, axis=1) if len(parts) > 1 else parts[0]
    if len(dtypes) > 1:
        x = x.astype(np.float64)
    return x, names


def _group_scene(grp, y_key: str, length: int, where: str, h5py) -> np.ndarray:
    """A demo group's scene vector ``(p,)`` (an ``(L, p)`` dataset must be constant)."""
    ya = _read_float(grp, y_key, where, h5py)
    if ya.ndim == 2 and ya.shape[0] == length:
        changed = np.argwhere(ya != ya[0])
        if changed.size:
            r = int(changed[0][0])
            raise DemoValidationError(
                f"{where}/{y_key} must be constant over time, but row {r} differs from row 0"
            )
        ya = ya[0]
    if ya.ndim != 1:
        raise SchemaError(
            f"{where}/{y_key} has shape {ya.shape}; scene parameters must be (p,) or (L, p)"
        )
    return ya


def _group_time(grp, time_key: str, length: int, where: str, h5py) -> np.ndarray:
    """A demo group's sample times ``(L,)``, strictly increasing."""
    t = _read_float(grp, time_key, where, h5py).astype(np.float64)
    if t.ndim == 2 and t.shape[1] == 1:
        t = t[:, 0]
    if t.ndim != 1 or t.shape[0] != length:
        raise SchemaError(f"{where}/{time_key} has shape {t.shape}; expected ({length},)")
    if t.shape[0] > 1 and np.any(np.diff(t) <= 0):
        raise DemoValidationError(f"{where}/{time_key} must increase strictly")
    return t


def read_hdf5(
    path: str | os.PathLike[str],
    *,
    state_key: str | Sequence[str] | None = None,
    y_key: str | None = None,
    time_key: str | None = None,
    filter_key: str | None = None,
    T: int | None = None,
    resample: str = "normalized",
    dt: float | None = None,
    scale: float | Sequence[float] = 1.0,
    y_scale: float | Sequence[float] = 1.0,
    time_scale: float = 1.0,
    dtype: torch.dtype | None = None,
    check_outliers: bool = True,
) -> DemoSet:
    """Read a robomimic-layout HDF5 file (see the module docstring) into a DemoSet.

    Args:
        path: The file.
        state_key: State dataset path(s) in each demo group, e.g. ``"obs/robot0_eef_pos"``;
            ``None``: the key a torchikkt-written file names.
        y_key: Scene dataset path, or ``None`` (the file's own, or no scene parameters).
        time_key: Time dataset path, or ``None``.
        filter_key: Keep only the demos of ``mask/<filter_key>``.
        T: Common horizon to resample to (``None``: none; lengths must agree).
        resample: ``"normalized"`` or ``"time"`` (see :mod:`torchikkt.data.resample`).
        dt: Time step when the file has no times (overrides the file's attributes).
        scale: Factor on the states; ``y_scale`` on the scene; ``time_scale`` on times.
        y_scale: See ``scale``.
        time_scale: See ``scale``.
        dtype: Result dtype; ``None`` keeps the file's (float32 / float64) when not resampled.
        check_outliers: Refuse a sample far from its neighbours in value or velocity
            (:mod:`torchikkt.data.outliers`); ``False``: the opt-out (recipe:
            ``demos: {path: ..., check_outliers: false}``).

    Returns:
        The :class:`~torchikkt.DemoSet`.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        MissingDependencyError: h5py is not installed.
        SchemaError: not HDF5, truncated, no ``data/demo_N`` groups, a missing dataset, a
            non-float dataset, a bad shape, no state key.
        DemoValidationError, NonFiniteError: demos that are inconsistent or not finite.
    """
    scan = scan_hdf5(
        path, state_key=state_key, y_key=y_key, time_key=time_key, filter_key=filter_key
    )
    problems = scan.problems + consistency_problems(scan.raws) if scan.raws else scan.problems
    if problems:
        cls, msg = problems[0]
        more = f" ({len(problems) - 1} more problem(s))" if len(problems) > 1 else ""
        raise cls(msg + more)
    p = scan.raws[0].y.shape[0]
    y_fields = scan.y_fields if sum(s for _, s in scan.y_fields) == p else ()
    return assemble(
        scan.raws,
        T=T,
        resample=resample,
        dt=dt if dt is not None else scan.dt,
        scale=scale,
        y_scale=y_scale,
        time_scale=time_scale,
        y_fields=y_fields,
        x_names=scan.x_names,
        dtype=dtype,
        names=scan.named,
        check_outliers=check_outliers,
    )


def write_hdf5(
    demos: DemoSet,
    path: str | os.PathLike[str],
    *,
    state_key: str = "obs/state",
    y_key: str = "scene",
) -> Path:
    """Write ``demos`` as a robomimic-layout HDF5 file (layout in the module docstring).

    The file is built in memory and moved into place atomically.

    Args:
        demos: The set.
        path: Destination file (used as given).
        state_key: Dataset path of the states inside each demo group.
        y_key: Dataset path of the scene parameters inside each demo group.

    Returns:
        ``Path(path)``.

    Raises:
        MissingDependencyError: h5py is not installed.
        FileNotFoundError: the directory of ``path`` does not exist.
    """
    h5py = _h5py()
    x = demos.x.detach().cpu().numpy()
    y = demos.y.detach().cpu().numpy()
    strings = h5py.string_dtype("utf-8")
    buf = io.BytesIO()
    with h5py.File(buf, "w") as f:
        data = f.create_group("data")
        attrs = data.attrs
        attrs["total"] = np.int64(demos.D)
        attrs["torchikkt_schema"] = SCHEMA_NAME
        attrs["torchikkt_version"] = np.int64(_VERSION)
        attrs["torchikkt_state_key"] = state_key
        attrs["torchikkt_y_key"] = y_key
        attrs["dt"] = np.float64(math.nan if demos.dt is None else demos.dt)
        attrs["named"] = np.bool_(demos.names is not None)
        attrs.create(
            "y_field_names", np.array([n for n, _ in demos.y_fields], dtype=object), dtype=strings
        )
        attrs["y_field_sizes"] = np.array([s for _, s in demos.y_fields], dtype=np.int64)
        attrs.create("x_names", np.array(list(demos.x_names or ()), dtype=object), dtype=strings)
        for d in range(demos.D):
            g = data.create_group(f"demo_{d}")
            g.attrs["num_samples"] = np.int64(demos.T + 1)
            if demos.names is not None:
                g.attrs["name"] = demos.names[d]
            g.create_dataset(state_key, data=x[d])
            g.create_dataset(y_key, data=y[d])
    payload = buf.getvalue()

    def write(fh) -> None:
        fh.write(payload)

    atomic_write(path, write)
    return Path(path)
