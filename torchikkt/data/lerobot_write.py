"""Writing LeRobot v3.0 dataset folders: :func:`write_lerobot`.

The layout written is described in :mod:`torchikkt.data.lerobot_format` ("Layout written").
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch

from ..demos import SCHEMA_NAME, DemoSet
from ..errors import ConfigError, OutputPathError
from .lerobot_meta import (
    CHUNKS_SIZE,
    FRAME_KEYS,
    INFO_PATH,
    LEROBOT_WRITE_VERSION,
    META_KEY,
    META_VERSION,
    V3_DATA_PATH,
    V3_EPISODES_PATH,
    is_lerobot_folder,
    pyarrow_modules,
)

__all__ = ["write_lerobot"]

_QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)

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
    pa, pq = pyarrow_modules()
    root = Path(os.fspath(folder))
    fps_value, exact_dt = _fps_of(demos, fps)
    keys = [state_key, *(["action"] if action else []), *([scene_key] if demos.p else [])]
    _check_options(keys, task, data_files_size_in_mb)
    _prepare_folder(root, overwrite)
    x = demos.x.detach().cpu().numpy()
    features = _features(demos, state_key, scene_key, action)
    own = _own_metadata(demos, state_key, scene_key, exact_dt)
    layout = _Layout(
        state_key=state_key,
        action=action,
        scene_key=scene_key if demos.p else None,
        features=features,
        schema=_data_schema(pa, keys, features, x.dtype, own),
        per_file=_episodes_per_file(keys, features, x, data_files_size_in_mb),
        timestamps=(np.arange(x.shape[1], dtype=np.float64) / float(fps_value)).astype(np.float32),
    )
    parent = root.parent if str(root.parent) else Path(".")
    tmp = Path(tempfile.mkdtemp(prefix=f".{root.name}.", dir=parent))
    try:
        rows, all_values = _write_data(tmp, demos, layout, task, pa, pq)
        _write_meta(tmp, rows, all_values, [task], pa, pq)
        info = _info(demos, robot_type, fps_value, data_files_size_in_mb, features)
        (tmp / INFO_PATH).write_text(json.dumps(info, indent=4), encoding="utf-8")
        _move_into_place(tmp, root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return root


def _check_options(keys: list[str], task: Any, data_files_size_in_mb: Any) -> None:
    """Feature names that do not clash, a task text and a positive file size."""
    if len(set(keys)) != len(keys) or any(k in FRAME_KEYS or not k for k in keys):
        raise ConfigError(
            f"feature names {keys} must be distinct, non-empty and none of {list(FRAME_KEYS)}"
        )
    if not isinstance(task, str) or not task:
        raise ConfigError(f"task must be a non-empty text, got {task!r}")
    if not (isinstance(data_files_size_in_mb, (int, float)) and data_files_size_in_mb > 0):
        raise ConfigError(f"data_files_size_in_mb must be > 0, got {data_files_size_in_mb!r}")


def _features(
    demos: DemoSet, state_key: str, scene_key: str, action: bool
) -> dict[str, dict[str, Any]]:
    """The ``features`` of ``meta/info.json``: the written keys, then the frame keys."""
    dtype_name = "float64" if demos.dtype == torch.float64 else "float32"
    y_names = [
        f"{name}[{j}]" if size > 1 else name for name, size in demos.y_fields for j in range(size)
    ]
    features: dict[str, dict[str, Any]] = {
        state_key: {
            "dtype": dtype_name,
            "shape": [demos.n],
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
    return features


def _own_metadata(
    demos: DemoSet, state_key: str, scene_key: str, exact_dt: float | None
) -> dict[str, Any]:
    """What LeRobot has no field for, kept in the data files' ``torchikkt`` metadata key."""
    return {
        "schema": SCHEMA_NAME,
        "version": META_VERSION,
        "state_key": state_key,
        "scene_keys": [scene_key] if demos.p else [],
        "y_fields": [[nm, s] for nm, s in demos.y_fields] if demos.y_fields else None,
        "dt": exact_dt,
        "names": {str(d): nm for d, nm in enumerate(demos.names)} if demos.names else None,
    }


def _data_schema(pa, keys: list[str], features, dtype: np.dtype, own: dict[str, Any]):
    """The arrow schema of the data files: the features, the frame keys, our metadata."""
    arrow_float = pa.float64() if dtype == np.float64 else pa.float32()
    return pa.schema(
        [pa.field(k, _arrow_type(pa, arrow_float, features[k]["shape"][0])) for k in keys]
        + [
            pa.field("timestamp", pa.float32()),
            pa.field("frame_index", pa.int64()),
            pa.field("episode_index", pa.int64()),
            pa.field("index", pa.int64()),
            pa.field("task_index", pa.int64()),
        ],
        metadata={META_KEY: json.dumps(own).encode("utf-8")},
    )


def _episodes_per_file(keys: list[str], features, x: np.ndarray, size_in_mb: float) -> int:
    """How many episodes fit in one data file of about ``size_in_mb`` (at least one)."""
    frame_bytes = (sum(features[k]["shape"][0] for k in keys)) * x.itemsize + 36
    return max(1, int(size_in_mb * 1e6 // (frame_bytes * x.shape[1])))


@dataclass(frozen=True)
class _Layout:
    """What every episode of a write shares: keys, features, data schema, file size, times."""

    state_key: str
    action: bool
    scene_key: str | None  # None: no scene (p = 0)
    features: dict[str, dict[str, Any]]
    schema: Any
    per_file: int
    timestamps: np.ndarray

    @property
    def keys(self) -> list[str]:
        """The written features, in column order."""
        return [
            self.state_key,
            *(["action"] if self.action else []),
            *([self.scene_key] if self.scene_key is not None else []),
        ]


def _episode_values(x: np.ndarray, y: np.ndarray, d: int, layout: _Layout) -> dict[str, np.ndarray]:
    """Episode ``d``'s columns, by feature name (state, action, scene, frame keys)."""
    L = x.shape[1]
    values: dict[str, np.ndarray] = {layout.state_key: x[d]}
    if layout.action:
        values["action"] = np.concatenate([x[d, 1:], x[d, -1:]], axis=0)
    if layout.scene_key is not None:
        values[layout.scene_key] = np.repeat(y[d][None, :], L, axis=0)
    values |= {
        "timestamp": layout.timestamps,
        "frame_index": np.arange(L, dtype=np.int64),
        "episode_index": np.full(L, d, dtype=np.int64),
        "index": np.arange(d * L, (d + 1) * L, dtype=np.int64),
        "task_index": np.zeros(L, dtype=np.int64),
    }
    return values


def _write_data(
    tmp: Path, demos: DemoSet, layout: _Layout, task: str, pa, pq
) -> tuple[list[dict[str, Any]], dict[str, list[np.ndarray]]]:
    """Write the data files (one row group per episode); return the episode table's rows
    and every feature's values (for ``meta/stats.json``)."""
    x = demos.x.detach().cpu().numpy()
    y = demos.y.detach().cpu().numpy()
    D, L, _ = x.shape
    episode_rows: list[dict[str, Any]] = []
    all_values: dict[str, list[np.ndarray]] = {k: [] for k in layout.features}
    writer = None
    try:
        for d in range(D):
            chunk, file = divmod(d // layout.per_file, CHUNKS_SIZE)
            if d % layout.per_file == 0:
                if writer is not None:
                    writer.close()
                path = tmp / V3_DATA_PATH.format(chunk_index=chunk, file_index=file)
                path.parent.mkdir(parents=True, exist_ok=True)
                writer = pq.ParquetWriter(path, layout.schema, compression="snappy")
            values = _episode_values(x, y, d, layout)
            arrays = [_arrow_column(pa, values[k]) for k in layout.keys]
            arrays += [pa.array(values[k]) for k in FRAME_KEYS]
            # d = 0 opened the first file (d % per_file == 0), so writer is set here
            cast(Any, writer).write_table(pa.Table.from_arrays(arrays, schema=layout.schema))
            row: dict[str, Any] = {
                "episode_index": d,
                "tasks": [task],
                "length": L,
                "data/chunk_index": chunk,
                "data/file_index": file,
                "dataset_from_index": d * L,
                "dataset_to_index": (d + 1) * L,
            }
            for k in layout.features:
                all_values[k].append(values[k])
                for stat, v in _stats(values[k]).items():
                    row[f"stats/{k}/{stat}"] = v
            row |= {"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
            episode_rows.append(row)
    finally:
        if writer is not None:
            writer.close()
    return episode_rows, all_values


def _write_meta(
    tmp: Path,
    episode_rows: list[dict[str, Any]],
    all_values: dict[str, list[np.ndarray]],
    tasks: list[str],
    pa,
    pq,
) -> None:
    """``meta/episodes/...parquet``, ``meta/tasks.parquet`` and ``meta/stats.json``."""
    episodes_path = tmp / V3_EPISODES_PATH.format(chunk_index=0, file_index=0)
    episodes_path.parent.mkdir(parents=True, exist_ok=True)
    columns = {k: [r[k] for r in episode_rows] for k in (episode_rows[0] if episode_rows else {})}
    pq.write_table(pa.table(columns), episodes_path, compression="snappy")
    _write_tasks(tmp / "meta" / "tasks.parquet", tasks, pa, pq)
    stats = {k: _stats(np.concatenate(v, axis=0)) for k, v in all_values.items() if v}
    (tmp / "meta" / "stats.json").write_text(json.dumps(stats, indent=4), encoding="utf-8")


def _info(
    demos: DemoSet,
    robot_type: str | None,
    fps_value: float | int,
    data_files_size_in_mb: float,
    features: dict[str, dict[str, Any]],
) -> dict[str, Any]:
    """The content of ``meta/info.json``."""
    D, L = demos.D, demos.T + 1
    return {
        "codebase_version": LEROBOT_WRITE_VERSION,
        "robot_type": robot_type,
        "total_episodes": D,
        "total_frames": D * L,
        "total_tasks": 1,
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": (
            int(data_files_size_in_mb)
            if float(data_files_size_in_mb).is_integer()
            else data_files_size_in_mb
        ),
        "video_files_size_in_mb": 200,
        "fps": fps_value,
        "splits": {"train": f"0:{D}"},
        "data_path": V3_DATA_PATH,
        "video_path": None,
        "features": features,
    }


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
