"""Reading LeRobot dataset folders: :func:`scan_lerobot` and :func:`read_lerobot`.

The layout read (v3.0, v2.1, v2.0) and what becomes a demo are described in
:mod:`torchikkt.data.lerobot_format`; the metadata parsers are in :mod:`.lerobot_meta`.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..demos import SCHEMA_NAME, DemoSet
from ..errors import ConfigError, DemoValidationError, NonFiniteError, SchemaError
from .lerobot_meta import (
    INFO_PATH,
    META_KEY,
    Episode,
    LeRobotScan,
    check_feature,
    episodes_v2,
    episodes_v3,
    feature_names,
    parse_version,
    pyarrow_modules,
    read_info,
    select_episodes,
)
from .resample import RawDemo, assemble, consistency_problems

__all__ = ["read_lerobot", "scan_lerobot"]

_SCENE_MODES = ("first", "last", "const")
_TIME_TOL = 1e-4  # seconds; lerobot's own tolerance for timestamps off frame_index / fps

# --------------------------------------------------------------------------------------------
# frames
# --------------------------------------------------------------------------------------------


def _column(table, key: str, width: int, where: str) -> np.ndarray:
    """``(L, width)`` values of a scalar or list column (nulls are a SchemaError)."""
    pa, _ = pyarrow_modules()
    col = table.column(key).combine_chunks()
    if col.null_count:
        row = int(np.flatnonzero(np.asarray(col.is_null()))[0])
        raise SchemaError(f"{where}: column {key!r} is null at row {row}")
    if (
        pa.types.is_fixed_size_list(col.type)
        or pa.types.is_list(col.type)
        or (pa.types.is_large_list(col.type))
    ):
        values = col.flatten()
        if values.null_count:
            raise SchemaError(f"{where}: column {key!r} holds null entries")
        lens = np.asarray(col.value_lengths())
        if np.any(lens != width):
            row = int(np.flatnonzero(lens != width)[0])
            raise SchemaError(
                f"{where}: column {key!r} has {int(lens[row])} values at row {row}; "
                f"meta/info.json declares shape [{width}]"
            )
        arr = np.asarray(values.to_numpy(zero_copy_only=False))
        arr = arr.reshape(len(col), width)
    elif pa.types.is_floating(col.type) or pa.types.is_integer(col.type):
        if width != 1:
            raise SchemaError(
                f"{where}: column {key!r} holds one value per row; meta/info.json declares "
                f"shape [{width}]"
            )
        arr = np.asarray(col.to_numpy(zero_copy_only=False))[:, None]
    else:
        raise SchemaError(f"{where}: column {key!r} has arrow type {col.type}; expected floats")
    if arr.dtype == np.float16:
        arr = arr.astype(np.float32)
    if arr.dtype not in (np.float32, np.float64):
        raise SchemaError(f"{where}: column {key!r} holds {arr.dtype}; expected floats")
    return arr


def _check_finite(arr: np.ndarray, key: str, where: str, frames: np.ndarray, ep: int) -> None:
    bad = ~np.isfinite(arr)
    if bad.any():
        r, c = (int(v) for v in np.argwhere(bad)[0])
        raise NonFiniteError(
            f"{where}: {key}[{c}] is {arr[r, c]} at frame_index {int(frames[r])} "
            f"({int(bad.any(axis=1).sum())} frame(s) affected). Fix: repair the episode, or "
            f"leave it out with episodes= (a list without {ep})"
        )


def _scene_value(arr: np.ndarray, mode: str, key: str, where: str) -> np.ndarray:
    if mode == "last":
        return arr[-1]
    if mode == "const":
        changed = np.argwhere(np.any(arr != arr[0], axis=1))
        if changed.size:
            raise DemoValidationError(
                f"{where}: {key} must be constant over the episode (@const), but frame "
                f"{int(changed[0][0])} differs from frame 0; use {key}@first or {key}@last"
            )
    return arr[0]


def _split_scene_key(spec: str) -> tuple[str, str]:
    key, _, mode = spec.rpartition("@")
    if not key:
        return spec, "first"
    if mode not in _SCENE_MODES:
        raise ConfigError(
            f"scene key {spec!r}: the part after '@' must be one of {list(_SCENE_MODES)}"
        )
    return key, mode


def _as_list(value: str | Sequence[str] | None, what: str) -> list[str] | None:
    if value is None:
        return None
    items = [value] if isinstance(value, str) else list(value)
    if not all(isinstance(v, str) and v for v in items):
        raise ConfigError(f"{what} must be a feature name or a list of them, got {value!r}")
    return items


def _own_meta(root: Path, files: list[str], pq) -> dict[str, Any] | None:
    if not files:
        return None
    path = root / files[0]
    if not path.is_file():
        return None
    try:
        meta = pq.read_schema(path).metadata or {}
        own = json.loads(meta[META_KEY]) if META_KEY in meta else None
    except Exception:  # a broken file is reported when its frames are read
        return None
    if not isinstance(own, dict) or own.get("schema") != SCHEMA_NAME:
        return None
    if not isinstance(own.get("state_key"), str) or not isinstance(own.get("scene_keys"), list):
        return None
    return own


def _x_names(info, states: list[str], widths: list[int], own) -> tuple[str, ...] | None:
    """The features' ``names`` (prefixed by the key when several keys are read)."""
    if own and states == [own["state_key"]] and feature_names(info, states[0], widths[0]) is None:
        return None  # written from a set without state names
    out: list[str] = []
    for key, width in zip(states, widths):
        names = feature_names(info, key, width)
        if names is None:
            names = [f"{key}[{j}]" for j in range(width)]
        elif len(states) > 1:
            names = [f"{key}.{nm}" for nm in names]
        out += names
    return tuple(out)


def scan_lerobot(
    folder: str | os.PathLike[str],
    *,
    state_key: str | Sequence[str] | None = None,
    scene_keys: str | Sequence[str] | None = None,
    episodes: str | Sequence[int] | None = None,
) -> LeRobotScan:
    """Read what can be read from a LeRobot dataset folder and list what is wrong.

    Args:
        folder: The dataset's root folder (the one with ``meta/info.json``).
        state_key: State feature(s); ``None``: the one a torchikkt-written dataset names,
            else ``observation.state``.
        scene_keys: Scene features (``KEY``, ``KEY@first``, ``KEY@last``, ``KEY@const``);
            ``None``: a torchikkt-written dataset's own, else none.
        episodes: Episode indices, ``"START:STOP"`` or a split name of ``meta/info.json``;
            ``None``: all.

    Returns:
        A :class:`LeRobotScan`; a folder that is no dataset yields one problem and no demos.

    Raises:
        FileNotFoundError: ``folder`` does not exist.
        MissingDependencyError: pyarrow is not installed.
        ConfigError: a bad ``episodes``, ``state_key`` or ``scene_keys`` value.
    """
    _, pq = pyarrow_modules()
    root = Path(os.fspath(folder))
    if not root.exists():
        raise FileNotFoundError(f"no LeRobot dataset folder at {os.fspath(folder)!r}")
    scan = LeRobotScan()
    states = _as_list(state_key, "state_key")
    scenes = _as_list(scene_keys, "scene_keys")
    if states is not None and not states:
        raise ConfigError("state_key is an empty list; name at least one float feature")
    try:
        info = read_info(root, scan)
        v2 = parse_version(info["codebase_version"])[0] == 2  # type: ignore[index]
        all_eps = episodes_v2(root, info) if v2 else episodes_v3(root, info, pq)
        total = info.get("total_episodes")
        if isinstance(total, int) and total != len(all_eps):
            scan.notes.append(
                f"meta/info.json says total_episodes = {total}, the episode metadata lists "
                f"{len(all_eps)}"
            )
        chosen = select_episodes(all_eps, episodes, info)
        scan.episodes = [e.index for e in chosen]
        scan.lengths = [e.length for e in chosen]
        scan.tasks = len({t for e in chosen for t in e.tasks})
        own = _own_meta(root, [e.file for e in chosen], pq)
        scan.torchikkt = own is not None
        if states is None:
            states = [own["state_key"]] if own else ["observation.state"]
        default_scene = scenes is None
        if scenes is None:
            scenes = list(own.get("scene_keys", [])) if own else []
        where_info = root / INFO_PATH
        widths = [check_feature(scan, k, "state", where_info) for k in states]
        parsed = [_split_scene_key(s) for s in scenes]
        y_widths = [check_feature(scan, k, "scene", where_info) for k, _ in parsed]
    except SchemaError as exc:
        scan.problems.append((SchemaError, str(exc)))
        return scan
    scan.state_keys = list(states)
    scan.scene_keys = list(scenes)
    scan.x_names = _x_names(info, states, widths, own)
    y_fields = [
        (f"{key}@last" if mode == "last" else key, w) for (key, mode), w in zip(parsed, y_widths)
    ]
    if own and default_scene and own.get("y_fields") is not None:
        fields = [(str(n), int(s)) for n, s in own["y_fields"]]
        if sum(s for _, s in fields) == sum(y_widths):
            y_fields = fields  # the scene's own field names, as written
    scan.y_fields = tuple(y_fields)
    if own and own.get("dt") is not None and scan.fps is not None:
        exact = float(own["dt"])
        if exact > 0 and abs(1.0 / exact - scan.fps) <= 1e-9 * scan.fps:
            scan.dt = exact
    names = own.get("names") if own else None
    width_of = dict(zip(states, widths)) | {k: w for (k, _), w in zip(parsed, y_widths)}
    _read_frames(root, scan, chosen, _Keys(list(states), parsed, width_of), names, pq)
    return scan


@dataclass(frozen=True)
class _Keys:
    """The features a scan reads: state keys, ``(scene key, mode)`` pairs, their widths."""

    states: list[str]
    scenes: list[tuple[str, str]]
    width: dict[str, int]

    @property
    def columns(self) -> list[str]:
        return list(dict.fromkeys([*self.states, *(k for k, _ in self.scenes)]))


def _read_table(path: Path, keys: _Keys, pq):
    """The columns of a data file that a scan needs (a SchemaError names what is missing)."""
    try:
        have = pq.read_schema(path).names
    except Exception as exc:  # pyarrow raises several types for a broken file
        raise SchemaError(f"{path}: not a readable parquet file ({exc})") from None
    missing = [k for k in ("episode_index", "frame_index", *keys.columns) if k not in have]
    if missing:
        raise SchemaError(
            f"{path}: no column(s) {missing} (meta/info.json declares them; the file has {have})"
        )
    cols = ["episode_index", "frame_index", *keys.columns]
    cols += ["timestamp"] if "timestamp" in have else []
    try:
        return pq.read_table(path, columns=cols)
    except Exception as exc:
        raise SchemaError(f"{path}: not a readable parquet file ({exc})") from None


def _episode_raw(sub, e: Episode, where: str, keys: _Keys, fps: float, name: str):
    """One episode's rows as a :class:`RawDemo`, and whether its timestamps are irregular."""
    frames = np.asarray(sub.column("frame_index").to_numpy(zero_copy_only=False))
    order = np.argsort(frames, kind="stable")
    frames = frames[order]
    if np.any(np.diff(frames) <= 0):
        raise DemoValidationError(f"{where}: frame_index repeats a frame")
    sub = sub.take(order)
    data = {k: _column(sub, k, keys.width[k], where) for k in keys.columns}
    for k, arr in data.items():
        _check_finite(arr, k, where, frames, e.index)
    parts = [data[k] for k in keys.states]
    x = np.concatenate(parts, axis=1) if len(parts) > 1 else parts[0]
    if len({p.dtype for p in parts}) > 1:
        x = x.astype(np.float64)
    y = np.zeros(0)
    if keys.scenes:
        y = np.concatenate([_scene_value(data[k], mode, k, where) for k, mode in keys.scenes])
    t = None
    if "timestamp" in sub.column_names and frames.size:
        ts = np.asarray(sub.column("timestamp").to_numpy(zero_copy_only=False), np.float64)
        if np.any(np.diff(ts) <= 0):
            raise DemoValidationError(f"{where}: timestamps must increase strictly")
        expect = ts[0] + (frames - frames[0]) / fps
        # lerobot's tolerance, widened by what float32 timestamps of long episodes can resolve
        tol = _TIME_TOL + 2.5e-7 * np.abs(ts)
        if np.any(np.abs(ts - expect) > tol) or np.any(np.diff(frames) != 1):
            t = ts
    return RawDemo(name=name, x=x, t=t, y=y, source=where), t is not None


def _read_frames(root: Path, scan: LeRobotScan, chosen, keys: _Keys, names, pq) -> None:
    by_file: dict[str, list[Episode]] = {}
    for e in chosen:
        by_file.setdefault(e.file, []).append(e)
    read: dict[int, RawDemo] = {}
    irregular = []
    for rel, eps in by_file.items():
        path = root / rel
        if not path.is_file():
            scan.problems += [
                (
                    SchemaError,
                    f"{root}: episode {e.index}: no data file {rel} (data_path of "
                    "meta/info.json); the dataset folder is incomplete",
                )
                for e in eps
            ]
            continue
        try:
            table = _read_table(path, keys, pq)
        except SchemaError as exc:
            scan.problems.append((SchemaError, str(exc)))
            continue
        ep_col = np.asarray(table.column("episode_index").to_numpy(zero_copy_only=False))
        by_episode = np.argsort(ep_col, kind="stable")
        sorted_eps = ep_col[by_episode]
        for e in eps:
            where = f"{path}: episode {e.index}"
            lo, hi = np.searchsorted(sorted_eps, [e.index, e.index + 1])
            try:
                if hi - lo != e.length:
                    raise DemoValidationError(
                        f"{where}: has {hi - lo} frames, but the episode metadata says "
                        f"{e.length}; the dataset is inconsistent (re-export it)"
                    )
                name = f"episode_{e.index:06d}"
                if isinstance(names, dict) and str(e.index) in names:
                    name = str(names[str(e.index)])
                sub = table.take(by_episode[lo:hi])
                raw, odd = _episode_raw(sub, e, where, keys, float(scan.fps or 1.0), name)
                read[e.index] = raw
                if odd:
                    irregular.append(e.index)
            except (SchemaError, DemoValidationError, NonFiniteError) as exc:
                scan.problems.append((type(exc), str(exc)))
    if irregular and scan.fps is not None:
        scan.notes.append(
            f"{len(irregular)} episode(s) have timestamps off frame_index / fps (first: "
            f"{irregular[0]}): their timestamps are used; load with T=... to resample"
        )
        for r in read.values():
            if r.t is None:
                r.t = np.arange(r.length, dtype=np.float64) / scan.fps
    scan.raws = [read[e.index] for e in chosen if e.index in read]


def read_lerobot(
    folder: str | os.PathLike[str],
    *,
    state_key: str | Sequence[str] | None = None,
    scene_keys: str | Sequence[str] | None = None,
    episodes: str | Sequence[int] | None = None,
    T: int | None = None,
    resample: str = "normalized",
    scale: float | Sequence[float] = 1.0,
    y_scale: float | Sequence[float] = 1.0,
    dtype: torch.dtype | None = None,
    check_outliers: bool = True,
) -> DemoSet:
    """Read a LeRobot dataset folder (v3.0, v2.1 or v2.0; see the module docstring).

    Args:
        folder: The dataset's root folder (the one with ``meta/info.json``).
        state_key: State feature(s), e.g. ``"observation.state"`` (the default) or
            ``["observation.state", "observation.velocity"]`` (concatenated).
        scene_keys: Scene features making ``y``, each ``KEY`` (its first frame),
            ``KEY@last`` or ``KEY@const``, e.g. ``["observation.environment_state"]``;
            ``None``: none (a torchikkt-written dataset: its own).
        episodes: Episode indices (``[0, 3, 4]``), ``"START:STOP"`` (stop excluded) or a
            split name of ``meta/info.json`` (``"train"``); ``None``: all.
        T: Common horizon to resample to; ``None``: none (episodes must then have the same
            length; LeRobot episodes rarely do).
        resample: ``"normalized"`` or ``"time"`` (see :mod:`torchikkt.data.resample`).
        scale: Factor on the states; ``y_scale`` on the scene.
        y_scale: See ``scale``.
        dtype: Result dtype; ``None`` keeps the dataset's (float32 / float64) when not
            resampled.
        check_outliers: Refuse a sample far from its neighbours in value or velocity
            (:mod:`torchikkt.data.outliers`); ``False``: the opt-out (recipe:
            ``demos: {path: ..., check_outliers: false}``).

    Returns:
        The :class:`~torchikkt.DemoSet`, one demo per episode, ``dt = 1 / fps`` (without
        resampling).

    Raises:
        FileNotFoundError: ``folder`` does not exist.
        MissingDependencyError: pyarrow is not installed.
        SchemaError: no ``meta/info.json``, an unsupported version, a missing feature, column
            or data file, a camera or non-float feature as state or scene.
        DemoValidationError: ragged episodes without ``T``, frames that disagree with the
            episode metadata, a ``@const`` scene feature that varies.
        NonFiniteError: NaN / inf in a state or scene column (names file, episode, frame).
        ConfigError: a bad option.
    """
    scan = scan_lerobot(folder, state_key=state_key, scene_keys=scene_keys, episodes=episodes)
    problems = scan.problems + consistency_problems(scan.raws) if scan.raws else scan.problems
    if problems:
        cls, msg = problems[0]
        more = f" ({len(problems) - 1} more problem(s))" if len(problems) > 1 else ""
        raise cls(msg + more)
    lengths = {r.length for r in scan.raws}
    if T is None and len(lengths) > 1:
        raise DemoValidationError(
            f"{os.fspath(folder)}: the episodes have different lengths ({min(lengths)} .. "
            f"{max(lengths)} frames); pass T=... (the recipe's demos.T) to resample them to a "
            "common horizon"
        )
    dt = None if any(r.t is not None for r in scan.raws) else scan.dt
    return assemble(
        scan.raws,
        T=T,
        resample=resample,
        dt=dt,
        scale=scale,
        y_scale=y_scale,
        y_fields=scan.y_fields,
        x_names=scan.x_names,
        dtype=dtype,
        check_outliers=check_outliers,
    )
