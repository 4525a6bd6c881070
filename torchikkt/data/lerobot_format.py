"""Demonstrations in LeRobot dataset folders: :func:`read_lerobot` and :func:`write_lerobot`.

Needs the optional dependency pyarrow (``pip install 'torchikkt[lerobot]'``); the lerobot
package itself is never imported. Without pyarrow every function here raises
:class:`~torchikkt.errors.MissingDependencyError`.

Versions read
-------------
A LeRobot dataset is a folder whose ``meta/info.json`` names its ``codebase_version``, its
``fps``, its ``features`` (name -> ``dtype``, ``shape``, ``names``) and the ``data_path``
template of its parquet files:

``v3.0`` (the current version, written by lerobot >= 0.4)
    ``data/chunk-CCC/file-FFF.parquet`` files each hold many episodes, one row per frame;
    ``meta/episodes/chunk-CCC/file-FFF.parquet`` has one row per episode with its
    ``length``, ``tasks`` and the ``data/chunk_index`` / ``data/file_index`` of its frames.
    Minor versions above 3.0 are read the same way (with a note from inspection).
``v2.1`` and ``v2.0`` (the previous versions)
    one parquet file per episode, ``data/chunk-CCC/episode_EEEEEE.parquet``, and
    ``meta/episodes.jsonl`` with one JSON line per episode.

Every frame row has ``episode_index``, ``frame_index`` and ``timestamp`` (seconds) besides
its features. Vector features are list columns (``fixed_size_list<float>[k]``), shape
``(1,)`` features plain columns. Image and video features (``dtype`` ``image`` / ``video``:
camera frames) are never read; inspection lists them in a note.

What becomes a demo
-------------------
Each episode is one demo named ``episode_EEEEEE``: the state is the ``state_key`` feature
(default ``observation.state``; several keys are concatenated), the scene vector ``y`` is
made of the ``scene_keys`` features, each taken at the episode's first frame (``KEY``, the
same as ``KEY@first``), its last frame (``KEY@last``, e.g. the reached goal) or required to be
constant (``KEY@const``). ``dt`` is ``1 / fps``. Episodes whose timestamps are not
``frame_index / fps`` (dropped frames) keep their timestamps and need ``T=...`` to be put on a
uniform grid; episodes of different lengths need ``T=...`` too (normalized-time resampling,
:mod:`torchikkt.data.resample`).

Layout written
--------------
:func:`write_lerobot` writes a v3.0 folder that lerobot's ``LeRobotDataset`` loads:
``meta/info.json``, ``meta/stats.json``, ``meta/tasks.parquet``,
``meta/episodes/chunk-000/file-000.parquet`` (with per-episode ``stats/...`` columns) and
``data/chunk-000/file-000.parquet`` (more files past ``data_files_size_in_mb``), one row group
per episode. The state goes to ``state_key``, the scene vector (constant over each episode)
to ``scene_key``, the next state to ``action`` (a position-controlled robot's command;
``action=False`` leaves it out). What LeRobot has no field for (demo names, the scene's
field names, the exact ``dt``) is kept in the ``torchikkt`` key of the data files' parquet
metadata, which other readers ignore, so that :func:`read_lerobot` gives back the same
:class:`~torchikkt.DemoSet` (dtype, values, ``dt``, ``names``, ``x_names``, ``y_fields``).
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch

from ..demos import SCHEMA_NAME, DemoSet
from ..errors import (
    ConfigError,
    DemoValidationError,
    IKKTError,
    NonFiniteError,
    OutputPathError,
    SchemaError,
)
from .resample import MissingDependencyError, RawDemo, assemble, consistency_problems

__all__ = [
    "LEROBOT_READ_VERSIONS",
    "LEROBOT_WRITE_VERSION",
    "LeRobotScan",
    "is_lerobot_folder",
    "read_lerobot",
    "scan_lerobot",
    "write_lerobot",
]

LEROBOT_READ_VERSIONS = ("v2.0", "v2.1", "v3.0")
"""The ``codebase_version`` values :func:`read_lerobot` reads (and later v3 minors)."""

LEROBOT_WRITE_VERSION = "v3.0"
"""The ``codebase_version`` :func:`write_lerobot` writes."""

INFO_PATH = "meta/info.json"
_V3_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
_V3_EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
_V2_EPISODES = "meta/episodes.jsonl"
_CHUNKS_SIZE = 1000
_QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
_FRAME_KEYS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
_CAMERA = ("image", "video")
_FLOATS = ("float16", "float32", "float64")
_SCENE_MODES = ("first", "last", "const")
_META_KEY = b"torchikkt"
_META_VERSION = 1
_TIME_TOL = 1e-4  # seconds; lerobot's own tolerance for timestamps off frame_index / fps


def _pyarrow():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as exc:
        raise MissingDependencyError(
            "LeRobot datasets need the optional dependency pyarrow; install it with "
            "pip install 'torchikkt[lerobot]' (or pip install pyarrow)"
        ) from exc
    return pa, pq


def is_lerobot_folder(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is a LeRobot dataset folder: it has ``meta/info.json``, or (a copy
    that lost it) parquet files under ``meta/`` or ``data/`` and no CSV files."""
    root = Path(os.fspath(path))
    if (root / INFO_PATH).is_file():
        return True
    if not root.is_dir() or any(root.glob("*.csv")):
        return False
    return any(root.glob("meta/**/*.parquet")) or any(root.glob("data/**/*.parquet"))


@dataclass
class LeRobotScan:
    """What :func:`scan_lerobot` found in a dataset folder.

    Attributes:
        raws: The episodes that could be read, as raw demos.
        problems: ``(error class, message)`` for everything wrong, in reading order.
        notes: Remarks that do not stop a load (skipped camera features, version notes).
        version: ``codebase_version`` from ``meta/info.json`` (``""`` when unknown).
        fps: Frames per second, or ``None``.
        dt: The time step of the demos (``1 / fps``, or the exact one a torchikkt-written
            dataset recorded), or ``None``.
        features: ``name -> (dtype, shape)`` of every feature in ``meta/info.json``.
        episodes: Indices of the selected episodes, in order.
        lengths: Frames per selected episode, from the episode metadata.
        tasks: Number of distinct tasks of the selected episodes.
        robot_type: ``robot_type`` from ``meta/info.json``, or ``None``.
        state_keys: The state features read.
        scene_keys: The scene features read, with their ``@first`` / ``@last`` / ``@const``.
        x_names: State dimension names (from the features' ``names``), or ``None``.
        y_fields: Scene fields ``(name, size)``.
        torchikkt: Whether the dataset was written by :func:`write_lerobot`.
    """

    raws: list[RawDemo] = field(default_factory=list)
    problems: list[tuple[type[IKKTError], str]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    version: str = ""
    fps: float | None = None
    dt: float | None = None
    features: dict[str, tuple[str, tuple[int, ...]]] = field(default_factory=dict)
    episodes: list[int] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)
    tasks: int = 0
    robot_type: str | None = None
    state_keys: list[str] = field(default_factory=list)
    scene_keys: list[str] = field(default_factory=list)
    x_names: tuple[str, ...] | None = None
    y_fields: tuple[tuple[str, int], ...] = ()
    torchikkt: bool = False


# --------------------------------------------------------------------------------------------
# meta/info.json
# --------------------------------------------------------------------------------------------


def _parse_version(text: Any) -> tuple[int, int] | None:
    m = re.match(r"^v?(\d+)\.(\d+)", str(text))
    return (int(m.group(1)), int(m.group(2))) if m else None


def _read_info(root: Path, scan: LeRobotScan) -> dict[str, Any]:
    where = root / INFO_PATH
    if not where.is_file():
        has = sorted(p.name for p in root.iterdir())[:10] if root.is_dir() else []
        raise SchemaError(
            f"{root}: no {INFO_PATH}, so it is not a LeRobot dataset folder (it holds {has}); "
            "give the dataset's root folder, the one with meta/ and data/"
        )
    try:
        info = json.loads(where.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SchemaError(f"{where}: not valid JSON ({exc}); the file may be truncated") from None
    if not isinstance(info, dict):
        raise SchemaError(f"{where}: expected a JSON object, got {type(info).__name__}")
    version = info.get("codebase_version")
    parsed = _parse_version(version)
    if parsed is None:
        raise SchemaError(
            f"{where}: codebase_version is {version!r}; expected a LeRobot version such as "
            f"'v3.0' (torchikkt reads {', '.join(LEROBOT_READ_VERSIONS)})"
        )
    scan.version = str(version)
    major, minor = parsed
    if major > 3:
        raise SchemaError(
            f"{where}: codebase_version {version} is newer than this torchikkt reads "
            f"({', '.join(LEROBOT_READ_VERSIONS)}); upgrade torchikkt"
        )
    if major < 2:
        raise SchemaError(
            f"{where}: codebase_version {version} is too old (torchikkt reads "
            f"{', '.join(LEROBOT_READ_VERSIONS)}); convert the dataset to v3.0 with lerobot's "
            "conversion scripts (lerobot.scripts.convert_dataset_v21_to_v30 after the v1 -> v2 "
            "one)"
        )
    if major == 3 and minor > 0:
        scan.notes.append(
            f"codebase_version {version} is newer than v3.0; read with the v3.0 layout"
        )
    fps = info.get("fps")
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not math.isfinite(fps):
        raise SchemaError(f"{where}: fps must be a positive number, got {fps!r}")
    if fps <= 0:
        raise SchemaError(f"{where}: fps must be a positive number, got {fps!r}")
    scan.fps = float(fps)
    scan.dt = 1.0 / float(fps)
    feats = info.get("features")
    if not isinstance(feats, dict) or not feats:
        raise SchemaError(f"{where}: no 'features' mapping (feature name -> dtype, shape, names)")
    for name, ft in feats.items():
        if not isinstance(ft, dict) or "dtype" not in ft:
            raise SchemaError(f"{where}: feature {name!r} has no dtype ({ft!r})")
        shape = ft.get("shape", [1])
        if not isinstance(shape, (list, tuple)) or not all(isinstance(s, int) for s in shape):
            raise SchemaError(f"{where}: feature {name!r} has shape {shape!r}; expected a list")
        scan.features[name] = (str(ft["dtype"]), tuple(shape))
    rt = info.get("robot_type")
    scan.robot_type = None if rt is None else str(rt)
    camera = [k for k, (d, _) in scan.features.items() if d in _CAMERA]
    if camera:
        scan.notes.append(
            f"camera features are not read (torchikkt reads numeric columns only): "
            f"{', '.join(camera)}"
        )
    return info


def _numeric(scan: LeRobotScan) -> list[str]:
    return [
        f"{k} {list(s)}"
        for k, (d, s) in scan.features.items()
        if d in _FLOATS and k not in _FRAME_KEYS
    ]


def _check_key(scan: LeRobotScan, key: str, role: str, where: Path) -> int:
    """The width of a float feature ``key`` (a problem names the fix otherwise)."""
    shown = ", ".join(_numeric(scan)) or "none"
    option = "state_key" if role == "state" else "scene_keys"
    if key not in scan.features:
        raise SchemaError(
            f"{where}: no feature {key!r} for the {role}; the float features are: {shown}. "
            f"Fix: pass {option}= one (or a list) of them"
        )
    dtype, shape = scan.features[key]
    if dtype in _CAMERA:
        article = "an" if dtype == "image" else "a"
        raise SchemaError(
            f"{where}: feature {key!r} is {article} {dtype} feature (camera frames), which "
            f"torchikkt does not read; pass {option}= float features: {shown}"
        )
    if dtype not in _FLOATS:
        raise SchemaError(
            f"{where}: feature {key!r} has dtype {dtype}; the {role} must be float "
            f"({', '.join(_FLOATS)}). Float features: {shown}"
        )
    if len(shape) != 1:
        raise SchemaError(
            f"{where}: feature {key!r} has shape {list(shape)}; the {role} must be a vector "
            "(shape [k])"
        )
    return int(shape[0])


def _feature_names(info: dict[str, Any], key: str, width: int) -> list[str] | None:
    names = info["features"][key].get("names")
    if isinstance(names, dict) and len(names) == 1:
        names = next(iter(names.values()))
    if isinstance(names, list) and len(names) == width and all(isinstance(n, str) for n in names):
        return list(names)
    return None


# --------------------------------------------------------------------------------------------
# episodes metadata
# --------------------------------------------------------------------------------------------


@dataclass
class _Episode:
    index: int
    length: int
    tasks: tuple[str, ...]
    file: str  # data file, relative to the root


def _episodes_v3(root: Path, info: dict[str, Any], pq) -> list[_Episode]:
    folder = root / "meta" / "episodes"
    files = sorted(folder.glob("*/*.parquet"))
    if not files:
        raise SchemaError(
            f"{root}: no meta/episodes/chunk-*/file-*.parquet; a {info['codebase_version']} "
            "dataset lists its episodes there (copy the whole dataset folder, meta/ included)"
        )
    template = info.get("data_path") or _V3_DATA_PATH
    need = ("episode_index", "length", "data/chunk_index", "data/file_index")
    out = []
    for f in files:
        try:
            names = pq.read_schema(f).names
        except Exception as exc:  # pyarrow raises several types for a broken file
            raise SchemaError(f"{f}: not a readable parquet file ({exc})") from None
        missing = [c for c in need if c not in names]
        if missing:
            raise SchemaError(
                f"{f}: the episode table lacks columns {missing} (it has "
                f"{[c for c in names if not c.startswith('stats/')]})"
            )
        cols = [*need, *(["tasks"] if "tasks" in names else [])]
        table = pq.read_table(f, columns=cols).to_pydict()
        for i in range(len(table["episode_index"])):
            try:
                rel = template.format(
                    chunk_index=int(table["data/chunk_index"][i]),
                    file_index=int(table["data/file_index"][i]),
                    episode_index=int(table["episode_index"][i]),
                )
            except (KeyError, IndexError, ValueError) as exc:
                raise SchemaError(
                    f"{root / INFO_PATH}: data_path {template!r} cannot be filled in ({exc})"
                ) from None
            out.append(
                _Episode(
                    index=int(table["episode_index"][i]),
                    length=int(table["length"][i]),
                    tasks=tuple(table["tasks"][i] or ()) if "tasks" in table else (),
                    file=rel,
                )
            )
    return out


def _episodes_v2(root: Path, info: dict[str, Any]) -> list[_Episode]:
    where = root / _V2_EPISODES
    if not where.is_file():
        raise SchemaError(
            f"{root}: no {_V2_EPISODES}; a {info['codebase_version']} dataset lists its episodes "
            "there (copy the whole dataset folder, meta/ included)"
        )
    template = info.get("data_path") or (
        "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
    )
    chunks = info.get("chunks_size") or _CHUNKS_SIZE
    out = []
    for line_no, line in enumerate(where.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        try:
            item = json.loads(line)
            ep, length = int(item["episode_index"]), int(item["length"])
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
            raise SchemaError(
                f"{where}:{line_no}: expected a JSON object with episode_index and length ({exc})"
            ) from None
        try:
            rel = template.format(episode_chunk=ep // int(chunks), episode_index=ep)
        except (KeyError, IndexError, ValueError) as exc:
            raise SchemaError(
                f"{root / INFO_PATH}: data_path {template!r} cannot be filled in ({exc})"
            ) from None
        out.append(_Episode(ep, length, tuple(item.get("tasks") or ()), rel))
    return sorted(out, key=lambda e: e.index)


def _select(episodes: list[_Episode], wanted: Any, info: dict[str, Any]) -> list[_Episode]:
    if wanted is None:
        return episodes
    by_index = {e.index: e for e in episodes}
    have = f"{min(by_index)}..{max(by_index)}" if by_index else "none"
    if isinstance(wanted, str):
        text = wanted.strip()
        splits = info.get("splits") or {}
        if text in splits:
            text = str(splits[text])
        m = re.fullmatch(r"(\d*):(\d*)", text)
        if not m:
            raise ConfigError(
                f"episodes={wanted!r}: expected a list of episode indices, 'START:STOP' (stop "
                f"excluded, as in meta/info.json's splits) or a split name "
                f"({sorted(splits) or 'the dataset has none'})"
            )
        lo = int(m.group(1)) if m.group(1) else 0
        hi = int(m.group(2)) if m.group(2) else max(by_index, default=-1) + 1
        picked = [i for i in sorted(by_index) if lo <= i < hi]
        if not picked:
            raise ConfigError(f"episodes={wanted!r} selects none of the episodes ({have})")
        return [by_index[i] for i in picked]
    if isinstance(wanted, (bool, int, float)) or not isinstance(wanted, Sequence):
        raise ConfigError(
            f"episodes must be a list of episode indices, 'START:STOP' or a split name, got "
            f"{wanted!r}"
        )
    out = []
    for w in wanted:
        if isinstance(w, bool) or not isinstance(w, (int, np.integer)):
            raise ConfigError(f"episodes: {w!r} is not an episode index (an int)")
        if int(w) not in by_index:
            raise ConfigError(
                f"episodes: the dataset has no episode {int(w)} (it has {len(by_index)}: {have})"
            )
        out.append(by_index[int(w)])
    if len({e.index for e in out}) != len(out):
        raise ConfigError(f"episodes lists an episode twice: {list(wanted)}")
    return out


# --------------------------------------------------------------------------------------------
# frames
# --------------------------------------------------------------------------------------------


def _column(table, key: str, width: int, where: str) -> np.ndarray:
    """``(L, width)`` values of a scalar or list column (nulls are a SchemaError)."""
    pa, _ = _pyarrow()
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
        own = json.loads(meta[_META_KEY]) if _META_KEY in meta else None
    except Exception:  # a broken file is reported when its frames are read
        return None
    if not isinstance(own, dict) or own.get("schema") != SCHEMA_NAME:
        return None
    if not isinstance(own.get("state_key"), str) or not isinstance(own.get("scene_keys"), list):
        return None
    return own


def _x_names(info, states: list[str], widths: list[int], own) -> tuple[str, ...] | None:
    """The features' ``names`` (prefixed by the key when several keys are read)."""
    if own and states == [own["state_key"]] and _feature_names(info, states[0], widths[0]) is None:
        return None  # written from a set without state names
    out: list[str] = []
    for key, width in zip(states, widths):
        names = _feature_names(info, key, width)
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
    _, pq = _pyarrow()
    root = Path(os.fspath(folder))
    if not root.exists():
        raise FileNotFoundError(f"no LeRobot dataset folder at {os.fspath(folder)!r}")
    scan = LeRobotScan()
    states = _as_list(state_key, "state_key")
    scenes = _as_list(scene_keys, "scene_keys")
    if states is not None and not states:
        raise ConfigError("state_key is an empty list; name at least one float feature")
    try:
        info = _read_info(root, scan)
        v2 = _parse_version(info["codebase_version"])[0] == 2  # type: ignore[index]
        all_eps = _episodes_v2(root, info) if v2 else _episodes_v3(root, info, pq)
        total = info.get("total_episodes")
        if isinstance(total, int) and total != len(all_eps):
            scan.notes.append(
                f"meta/info.json says total_episodes = {total}, the episode metadata lists "
                f"{len(all_eps)}"
            )
        chosen = _select(all_eps, episodes, info)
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
        widths = [_check_key(scan, k, "state", where_info) for k in states]
        parsed = [_split_scene_key(s) for s in scenes]
        y_widths = [_check_key(scan, k, "scene", where_info) for k, _ in parsed]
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


def _episode_raw(sub, e: _Episode, where: str, keys: _Keys, fps: float, name: str):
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
    by_file: dict[str, list[_Episode]] = {}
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
    )


# --------------------------------------------------------------------------------------------
# writer
# --------------------------------------------------------------------------------------------


def _stats(arr: np.ndarray) -> dict[str, list]:
    raw = np.asarray(arr)
    if raw.ndim == 1:
        raw = raw[:, None]
    a = raw.astype(np.float64)
    out: dict[str, list] = {  # min and max keep an integer feature's type, as lerobot's do
        "min": raw.min(axis=0).tolist(),
        "max": raw.max(axis=0).tolist(),
        "mean": a.mean(axis=0).tolist(),
        "std": a.std(axis=0).tolist(),
        "count": [int(a.shape[0])],
    }
    for q in _QUANTILES:
        out[f"q{int(round(q * 100)):02d}"] = np.quantile(a, q, axis=0).tolist()
    return out


def _fps_of(demos: DemoSet, fps: float | None) -> tuple[float | int, float | None]:
    """The fps to write and the exact dt to record (``None``: ``1 / fps`` is the dt)."""
    if fps is not None:
        if (
            isinstance(fps, bool)
            or not isinstance(fps, (int, float))
            or not (math.isfinite(fps) and fps > 0)
        ):
            raise ConfigError(f"fps must be a positive number, got {fps!r}")
        return (int(fps) if float(fps).is_integer() else float(fps)), None
    if demos.dt is None:
        raise ConfigError(
            "the demos have no dt (time step), so the dataset's fps is unknown; pass fps=..."
        )
    rate = 1.0 / demos.dt
    near = round(rate)
    value: float | int = near if near >= 1 and abs(rate - near) <= 1e-9 * rate else rate
    return value, demos.dt


def _prepare_folder(root: Path, overwrite: bool) -> None:
    if root.exists():
        if not root.is_dir():
            raise OutputPathError(f"cannot write a LeRobot dataset at {root}: it is a file")
        if any(root.iterdir()):
            if not overwrite:
                raise OutputPathError(
                    f"{root} exists and is not empty; pass overwrite=True (--force) to replace "
                    "a dataset there, or give a new folder"
                )
            if not is_lerobot_folder(root):
                raise OutputPathError(
                    f"{root} is not empty and holds no LeRobot dataset (no {INFO_PATH}); "
                    "refusing to replace it: give a new or empty folder"
                )
    parent = root.parent if str(root.parent) else Path(".")
    if not parent.is_dir():
        raise FileNotFoundError(
            f"cannot write {root}: folder {parent} does not exist; create it first"
        )


def write_lerobot(
    demos: DemoSet,
    folder: str | os.PathLike[str],
    *,
    fps: float | None = None,
    state_key: str = "observation.state",
    scene_key: str = "observation.environment_state",
    action: bool = True,
    task: str = "torchikkt motion",
    robot_type: str | None = None,
    overwrite: bool = False,
    data_files_size_in_mb: float = 100.0,
) -> Path:
    """Write ``demos`` as a LeRobot v3.0 dataset folder (layout in the module docstring).

    The folder is built next to ``folder`` and moved into place at the end, so a failure
    leaves no half-written dataset.

    Args:
        demos: The set (each demo becomes an episode of ``T + 1`` frames).
        folder: The dataset's root folder; it must not exist or be empty (see ``overwrite``).
        fps: Frames per second; ``None``: ``1 / demos.dt`` (an integer when it is one).
        state_key: Feature of the states.
        scene_key: Feature of the scene vector ``y`` (written when ``p > 0``).
        action: Also write ``action``, the next state (the last frame repeats ``x_T``).
        task: The task text of every episode (``meta/tasks.parquet``).
        robot_type: ``robot_type`` of ``meta/info.json``.
        overwrite: Replace a LeRobot dataset already at ``folder`` (never another folder).
        data_files_size_in_mb: Start a new data file past about this size.

    Returns:
        ``Path(folder)``.

    Raises:
        MissingDependencyError: pyarrow is not installed.
        ConfigError: no ``fps`` and no ``demos.dt``, clashing feature names, a bad option.
        OutputPathError: ``folder`` is a file, or not empty without ``overwrite``.
    """
    pa, pq = _pyarrow()
    root = Path(os.fspath(folder))
    fps_value, exact_dt = _fps_of(demos, fps)
    keys = [state_key, *(["action"] if action else []), *([scene_key] if demos.p else [])]
    if len(set(keys)) != len(keys) or any(k in _FRAME_KEYS or not k for k in keys):
        raise ConfigError(
            f"feature names {keys} must be distinct, non-empty and none of {list(_FRAME_KEYS)}"
        )
    if not isinstance(task, str) or not task:
        raise ConfigError(f"task must be a non-empty text, got {task!r}")
    if not (isinstance(data_files_size_in_mb, (int, float)) and data_files_size_in_mb > 0):
        raise ConfigError(f"data_files_size_in_mb must be > 0, got {data_files_size_in_mb!r}")
    _prepare_folder(root, overwrite)

    x = demos.x.detach().cpu().numpy()
    y = demos.y.detach().cpu().numpy()
    D, L, n = x.shape
    dtype_name = "float64" if x.dtype == np.float64 else "float32"
    arrow_float = pa.float64() if x.dtype == np.float64 else pa.float32()
    y_names = [
        f"{name}[{j}]" if size > 1 else name for name, size in demos.y_fields for j in range(size)
    ]
    features: dict[str, dict[str, Any]] = {
        state_key: {
            "dtype": dtype_name,
            "shape": [n],
            "names": list(demos.x_names) if demos.x_names else None,
        }
    }
    if action:
        features["action"] = dict(features[state_key], names=features[state_key]["names"])
    if demos.p:
        features[scene_key] = {
            "dtype": dtype_name,
            "shape": [demos.p],
            "names": y_names or None,
        }
    features |= {
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    own = {
        "schema": SCHEMA_NAME,
        "version": _META_VERSION,
        "state_key": state_key,
        "scene_keys": [scene_key] if demos.p else [],
        "y_fields": [[nm, s] for nm, s in demos.y_fields] if demos.y_fields else None,
        "dt": exact_dt,
        "names": {str(d): nm for d, nm in enumerate(demos.names)} if demos.names else None,
    }
    schema = pa.schema(
        [pa.field(k, _arrow_type(pa, arrow_float, features[k]["shape"][0])) for k in keys]
        + [
            pa.field("timestamp", pa.float32()),
            pa.field("frame_index", pa.int64()),
            pa.field("episode_index", pa.int64()),
            pa.field("index", pa.int64()),
            pa.field("task_index", pa.int64()),
        ],
        metadata={_META_KEY: json.dumps(own).encode("utf-8")},
    )
    frame_bytes = (sum(features[k]["shape"][0] for k in keys)) * x.itemsize + 36
    per_file = max(1, int(data_files_size_in_mb * 1e6 // (frame_bytes * L)))
    timestamps = (np.arange(L, dtype=np.float64) / float(fps_value)).astype(np.float32)

    parent = root.parent if str(root.parent) else Path(".")
    tmp = Path(tempfile.mkdtemp(prefix=f".{root.name}.", dir=parent))
    try:
        episode_rows: list[dict[str, Any]] = []
        all_values: dict[str, list[np.ndarray]] = {k: [] for k in features}
        writer = None
        for d in range(D):
            chunk, file = divmod(d // per_file, _CHUNKS_SIZE)
            if d % per_file == 0:
                if writer is not None:
                    writer.close()
                path = tmp / _V3_DATA_PATH.format(chunk_index=chunk, file_index=file)
                path.parent.mkdir(parents=True, exist_ok=True)
                writer = pq.ParquetWriter(path, schema, compression="snappy")
            values: dict[str, np.ndarray] = {state_key: x[d]}
            if action:
                values["action"] = np.concatenate([x[d, 1:], x[d, -1:]], axis=0)
            if demos.p:
                values[scene_key] = np.repeat(y[d][None, :], L, axis=0)
            values |= {
                "timestamp": timestamps,
                "frame_index": np.arange(L, dtype=np.int64),
                "episode_index": np.full(L, d, dtype=np.int64),
                "index": np.arange(d * L, (d + 1) * L, dtype=np.int64),
                "task_index": np.zeros(L, dtype=np.int64),
            }
            arrays = [_arrow_column(pa, values[k]) for k in keys]
            arrays += [pa.array(values[k]) for k in _FRAME_KEYS]
            # d = 0 opened the first file (d % per_file == 0), so writer is set here
            cast(Any, writer).write_table(pa.Table.from_arrays(arrays, schema=schema))
            row: dict[str, Any] = {
                "episode_index": d,
                "tasks": [task],
                "length": L,
                "data/chunk_index": chunk,
                "data/file_index": file,
                "dataset_from_index": d * L,
                "dataset_to_index": (d + 1) * L,
            }
            for k in features:
                all_values[k].append(values[k])
                for stat, v in _stats(values[k]).items():
                    row[f"stats/{k}/{stat}"] = v
            row |= {"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
            episode_rows.append(row)
        if writer is not None:
            writer.close()
        episodes_path = tmp / _V3_EPISODES_PATH.format(chunk_index=0, file_index=0)
        episodes_path.parent.mkdir(parents=True, exist_ok=True)
        columns = {k: [r[k] for r in episode_rows] for k in (episode_rows[0] if D else {})}
        pq.write_table(pa.table(columns), episodes_path, compression="snappy")
        _write_tasks(tmp / "meta" / "tasks.parquet", [task], pa, pq)
        stats = {k: _stats(np.concatenate(v, axis=0)) for k, v in all_values.items() if v}
        (tmp / "meta" / "stats.json").write_text(json.dumps(stats, indent=4), encoding="utf-8")
        info = {
            "codebase_version": LEROBOT_WRITE_VERSION,
            "robot_type": robot_type,
            "total_episodes": D,
            "total_frames": D * L,
            "total_tasks": 1,
            "chunks_size": _CHUNKS_SIZE,
            "data_files_size_in_mb": (
                int(data_files_size_in_mb)
                if float(data_files_size_in_mb).is_integer()
                else data_files_size_in_mb
            ),
            "video_files_size_in_mb": 200,
            "fps": fps_value,
            "splits": {"train": f"0:{D}"},
            "data_path": _V3_DATA_PATH,
            "video_path": None,
            "features": features,
        }
        (tmp / INFO_PATH).write_text(json.dumps(info, indent=4), encoding="utf-8")
        _move_into_place(tmp, root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return root


def _arrow_type(pa, value_type, width: int):
    """A shape ``[1]`` feature is a plain column (lerobot's ``Value``), wider ones lists."""
    return value_type if width == 1 else pa.list_(value_type, width)


def _arrow_column(pa, values: np.ndarray):
    v = np.ascontiguousarray(values)
    if v.shape[1] == 1:
        return pa.array(v[:, 0])
    return pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1)), v.shape[1])


def _move_into_place(tmp: Path, root: Path) -> None:
    """Replace ``root`` (absent, empty, or a dataset) by the finished folder ``tmp``."""
    if not root.exists():
        os.replace(tmp, root)
        return
    old = Path(tempfile.mkdtemp(prefix=f".{root.name}.old.", dir=tmp.parent))
    os.replace(root, old / "dataset")
    os.replace(tmp, root)
    shutil.rmtree(old, ignore_errors=True)


def _write_tasks(path: Path, tasks: list[str], pa, pq) -> None:
    """``meta/tasks.parquet`` as pandas writes it: the task text is the index, ``task``."""
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
    }
    table = pa.table(
        {"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks)}
    ).replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode("utf-8")})
    pq.write_table(table, path)
