"""Demo data: loaders and writers (npz, CSV, robomimic HDF5, LeRobot), resampling, inspection,
LASA.

Every loader returns a validated :class:`~torchikkt.DemoSet`; every problem raises a
:class:`~torchikkt.IKKTError` subclass (:class:`~torchikkt.SchemaError` for a file that does
not follow its layout, :class:`~torchikkt.DemoValidationError` for demos that disagree,
:class:`~torchikkt.NonFiniteError` for NaN / inf, :class:`MissingDependencyError` for a
missing optional package).

* :func:`load_demos` / :func:`save_demos`: any format by suffix;
  :func:`read_csv` / :func:`write_csv`, :func:`read_hdf5` / :func:`write_hdf5`,
  :func:`read_lerobot` / :func:`write_lerobot`, :func:`read_npz`, :func:`read_plan` (the
  ``plan.npz`` of ``torchikkt plan``).
* :func:`assemble`, :func:`resample_demos`: common horizon ``T``, units, ``dt``.
* :func:`inspect_file` -> :class:`InspectReport`: what a file holds and what is wrong.
* :func:`load_lasa`, :data:`LASA_SHAPES`: the LASA handwriting dataset.
* :mod:`torchikkt.data.metrics`: DTW distance, swept error area, RMSE.
"""

from .csv_format import CsvColumns, parse_csv, read_csv, write_csv
from .hdf5_format import read_hdf5, write_hdf5
from .inspection import InspectReport, inspect_file
from .lasa import LASA_DEMOS, LASA_SHAPES, load_lasa
from .lerobot_format import read_lerobot, write_lerobot
from .loaders import (
    FORMATS,
    detect_format,
    is_plan_file,
    load_demos,
    read_npz,
    read_plan,
    save_demos,
)
from .metrics import dtw_distance, resample_curve, rmse, score, swept_error_area
from .resample import (
    RESAMPLE_MODES,
    MissingDependencyError,
    RawDemo,
    assemble,
    interpolate,
    resample_demos,
)

__all__ = [
    "FORMATS",
    "LASA_DEMOS",
    "LASA_SHAPES",
    "RESAMPLE_MODES",
    "CsvColumns",
    "InspectReport",
    "MissingDependencyError",
    "RawDemo",
    "assemble",
    "detect_format",
    "dtw_distance",
    "inspect_file",
    "interpolate",
    "is_plan_file",
    "load_demos",
    "load_lasa",
    "parse_csv",
    "read_csv",
    "read_hdf5",
    "read_lerobot",
    "read_npz",
    "read_plan",
    "resample_curve",
    "resample_demos",
    "rmse",
    "save_demos",
    "score",
    "swept_error_area",
    "write_csv",
    "write_hdf5",
    "write_lerobot",
]
