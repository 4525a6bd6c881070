"""LeRobot dataset metadata: ``meta/info.json``, the episode tables, which episodes to read.

The layout of a LeRobot dataset folder is described in :mod:`torchikkt.data.lerobot_format`;
this module holds what the reader (:mod:`.lerobot_read`) and the writer (:mod:`.lerobot_write`)
share: the layout's constants, the pyarrow import, :class:`LeRobotScan`, and the parsers of
``meta/info.json`` and of the episode metadata (``meta/episodes/...parquet`` in v3,
``meta/episodes.jsonl`` in v2).
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, IKKTError, SchemaError
from .resample import MissingDependencyError, RawDemo

__all__ = [
    "CAMERA_DTYPES",
    "CHUNKS_SIZE",
    "FLOAT_DTYPES",
    "FRAME_KEYS",
    "INFO_PATH",
    "LEROBOT_READ_VERSIONS",
    "LEROBOT_WRITE_VERSION",
    "META_KEY",
    "META_VERSION",
    "V3_DATA_PATH",
    "V3_EPISODES_PATH",
    "Episode",
    "LeRobotScan",
    "check_feature",
    "episodes_v2",
    "episodes_v3",
    "feature_names",
    "is_lerobot_folder",
    "parse_version",
    "pyarrow_modules",
    "read_info",
    "select_episodes",
]

LEROBOT_READ_VERSIONS = ("v2.0", "v2.1", "v3.0")
"""The ``codebase_version`` values :func:`read_lerobot` reads (and later v3 minors)."""

LEROBOT_WRITE_VERSION = "v3.0"
"""The ``codebase_version`` :func:`write_lerobot` writes."""

INFO_PATH = "meta/info.json"
V3_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V3_EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
_V2_EPISODES = "meta/episodes.jsonl"
CHUNKS_SIZE = 1000
FRAME_KEYS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
CAMERA_DTYPES = ("image", "video")
FLOAT_DTYPES = ("float16", "float32", "float64")
META_KEY = b"torchikkt"
META_VERSION = 1


def pyarrow_modules():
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


def parse_version(text: Any) -> tuple[int, int] | None:
    m = re.match(r"^v?(\d+)\.(\d+)", str(text))
    return (int(m.group(1)), int(m.group(2))) if m else None


def read_info(root: Path, scan: LeRobotScan) -> dict[str, Any]:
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
    parsed = parse_version(version)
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
    camera = [k for k, (d, _) in scan.features.items() if d in CAMERA_DTYPES]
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
        if d in FLOAT_DTYPES and k not in FRAME_KEYS
    ]


def check_feature(scan: LeRobotScan, key: str, role: str, where: Path) -> int:
    """The width of a float feature ``key`` (a problem names the fix otherwise)."""
    shown = ", ".join(_numeric(scan)) or "none"
    option = "state_key" if role == "state" else "scene_keys"
    if key not in scan.features:
        raise SchemaError(
            f"{where}: no feature {key!r} for the {role}; the float features are: {shown}. "
            f"Fix: pass {option}= one (or a list) of them"
        )
    dtype, shape = scan.features[key]
    if dtype in CAMERA_DTYPES:
        article = "an" if dtype == "image" else "a"
        raise SchemaError(
            f"{where}: feature {key!r} is {article} {dtype} feature (camera frames), which "
            f"torchikkt does not read; pass {option}= float features: {shown}"
        )
    if dtype not in FLOAT_DTYPES:
        raise SchemaError(
            f"{where}: feature {key!r} has dtype {dtype}; the {role} must be float "
            f"({', '.join(FLOAT_DTYPES)}). Float features: {shown}"
        )
    if len(shape) != 1:
        raise SchemaError(
            f"{where}: feature {key!r} has shape {list(shape)}; the {role} must be a vector "
            "(shape [k])"
        )
    return int(shape[0])


def feature_names(info: dict[str, Any], key: str, width: int) -> list[str] | None:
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
class Episode:
    index: int
    length: int
    tasks: tuple[str, ...]
    file: str  # data file, relative to the root


def episodes_v3(root: Path, info: dict[str, Any], pq) -> list[Episode]:
    folder = root / "meta" / "episodes"
    files = sorted(folder.glob("*/*.parquet"))
    if not files:
        raise SchemaError(
            f"{root}: no meta/episodes/chunk-*/file-*.parquet; a {info['codebase_version']} "
            "dataset lists its episodes there (copy the whole dataset folder, meta/ included)"
        )
    template = _data_path(root, info, V3_DATA_PATH)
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
        try:
            table = pq.read_table(f, columns=cols).to_pydict()
        except Exception as exc:  # pyarrow raises several types for a broken file
            raise SchemaError(f"{f}: not a readable parquet file ({exc})") from None
        for i in range(len(table["episode_index"])):
            try:
                index, length = int(table["episode_index"][i]), int(table["length"][i])
                chunk, file = int(table["data/chunk_index"][i]), int(table["data/file_index"][i])
                tasks = tuple(table["tasks"][i] or ()) if "tasks" in table else ()
            except (TypeError, ValueError) as exc:
                raise SchemaError(
                    f"{f}: row {i} of the episode table is malformed ({exc})"
                ) from None
            try:
                rel = template.format(chunk_index=chunk, file_index=file, episode_index=index)
            except (KeyError, IndexError, ValueError, AttributeError) as exc:
                raise SchemaError(
                    f"{root / INFO_PATH}: data_path {template!r} cannot be filled in ({exc})"
                ) from None
            out.append(Episode(index=index, length=length, tasks=tasks, file=rel))
    return out


def _data_path(root: Path, info: dict[str, Any], default: str) -> str:
    """``data_path`` of ``meta/info.json`` (a template text), or the version's default."""
    template = info.get("data_path") or default
    if not isinstance(template, str):
        raise SchemaError(
            f"{root / INFO_PATH}: data_path is {template!r}; expected a path template such as "
            f"{default!r}"
        )
    return template


def episodes_v2(root: Path, info: dict[str, Any]) -> list[Episode]:
    where = root / _V2_EPISODES
    if not where.is_file():
        raise SchemaError(
            f"{root}: no {_V2_EPISODES}; a {info['codebase_version']} dataset lists its episodes "
            "there (copy the whole dataset folder, meta/ included)"
        )
    template = _data_path(
        root, info, "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
    )
    chunks = info.get("chunks_size") or CHUNKS_SIZE
    if isinstance(chunks, bool) or not isinstance(chunks, int) or chunks < 1:
        raise SchemaError(f"{root / INFO_PATH}: chunks_size is {chunks!r}; expected an int >= 1")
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
            rel = template.format(episode_chunk=ep // chunks, episode_index=ep)
        except (KeyError, IndexError, ValueError, AttributeError) as exc:
            raise SchemaError(
                f"{root / INFO_PATH}: data_path {template!r} cannot be filled in ({exc})"
            ) from None
        out.append(Episode(ep, length, tuple(item.get("tasks") or ()), rel))
    return sorted(out, key=lambda e: e.index)


def select_episodes(episodes: list[Episode], wanted: Any, info: dict[str, Any]) -> list[Episode]:
    if wanted is None:
        return episodes
    by_index = {e.index: e for e in episodes}
    have = f"{min(by_index)}..{max(by_index)}" if by_index else "none"
    if isinstance(wanted, str):
        text = wanted.strip()
        splits = info.get("splits")
        splits = splits if isinstance(splits, dict) else {}  # a malformed one names none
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
