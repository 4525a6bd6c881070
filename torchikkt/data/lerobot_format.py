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

The code is split along these lines: the metadata (``meta/info.json``, the episode tables) in
:mod:`torchikkt.data.lerobot_meta`, reading in :mod:`torchikkt.data.lerobot_read`, writing in
:mod:`torchikkt.data.lerobot_write`; this module names all their public names.
"""

from __future__ import annotations

from .lerobot_meta import (
    INFO_PATH,
    LEROBOT_READ_VERSIONS,
    LEROBOT_WRITE_VERSION,
    LeRobotScan,
    is_lerobot_folder,
)
from .lerobot_read import read_lerobot, scan_lerobot
from .lerobot_write import write_lerobot

__all__ = [
    "INFO_PATH",
    "LEROBOT_READ_VERSIONS",
    "LEROBOT_WRITE_VERSION",
    "LeRobotScan",
    "is_lerobot_folder",
    "read_lerobot",
    "scan_lerobot",
    "write_lerobot",
]
