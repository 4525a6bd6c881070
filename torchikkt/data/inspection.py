"""Look into a demo file and say what is there and what is wrong: :func:`inspect_file`.

Unlike the loaders, inspection does not stop at the first problem: it reads every demo it
can, lists every problem it finds (``problems``: these stop a load) and what a load needs to
be told (``notes``: e.g. ragged lengths need ``T=...``), and returns an :class:`InspectReport`
whose :meth:`InspectReport.format` is the text ``torchikkt data inspect FILE`` prints.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from typing import Any

from ..demos import DemoSet
from ..errors import DemoOutlierError, IKKTError
from .csv_format import check_columns_agree, csv_paths, read_csv_file
from .loaders import detect_format
from .outliers import reject_outliers
from .resample import MissingDependencyError, RawDemo, consistency_problems, uniform_step

__all__ = ["InspectReport", "inspect_file"]


def _checked(raws: list[RawDemo]) -> list[str]:
    """The consistency problems of the raw demos, else their outlier (what a load refuses)."""
    problems = [m for _, m in consistency_problems(raws)]
    if problems:
        return problems
    labels = [f"demo {d} ({r.name!r}, {r.source})" for d, r in enumerate(raws)]
    try:
        reject_outliers([r.x for r in raws], labels=labels)
    except DemoOutlierError as exc:
        return [str(exc)]
    return []


@dataclass(frozen=True)
class InspectReport:
    """What :func:`inspect_file` found.

    Attributes:
        path: The inspected path.
        file_format: ``"npz"``, ``"csv"``, ``"hdf5"`` or ``"lerobot"``.
        names: Names of the demos that could be read, in load order.
        lengths: Samples per demo (``T_d + 1``), aligned with ``names``.
        n: State dimension (of the first readable demo), or ``None``.
        dt: The common time step, or ``None`` (unknown, or the demos differ: see ``dts``).
        dts: Time step per demo (``None``: unknown or non-uniform times).
        y_fields: Scene fields ``(name, size)``.
        p: Number of scene parameters, or ``None`` when no demo was readable.
        x_names: State dimension names, or ``None``.
        problems: What stops the file from loading (each message names the demo / column).
        notes: What a load needs to be told, and other remarks.
        details: Format specific ``(label, text)`` lines (HDF5 keys and datasets, CSV
            columns, LeRobot version and features).
    """

    path: str
    file_format: str
    names: tuple[str, ...] = ()
    lengths: tuple[int, ...] = ()
    n: int | None = None
    dt: float | None = None
    dts: tuple[float | None, ...] = ()
    y_fields: tuple[tuple[str, int], ...] = ()
    p: int | None = None
    x_names: tuple[str, ...] | None = None
    problems: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()
    details: tuple[tuple[str, str], ...] = ()

    @property
    def demos(self) -> int:
        """Number of readable demos."""
        return len(self.names)

    @property
    def T(self) -> tuple[int, ...]:
        """Horizon ``T_d`` per demo (samples minus one)."""
        return tuple(max(L - 1, 0) for L in self.lengths)

    @property
    def ok(self) -> bool:
        """Whether the file loads (possibly after the options the notes name)."""
        return not self.problems

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict of all fields plus ``demos``, ``T`` and ``ok``."""
        out = asdict(self)
        out.update(demos=self.demos, T=list(self.T), ok=self.ok)
        return out

    def format(self) -> str:
        """The report as printed text (one ``label  value`` line per item, then lists)."""
        lines = [("file", self.path), ("format", self.file_format)]
        if self.names:
            shown = ", ".join(self.names[:4]) + (
                f", ... {self.names[-1]}"
                if len(self.names) > 5
                else (f", {self.names[4]}" if len(self.names) == 5 else "")
            )
            lines.append(("demos", f"{self.demos} ({shown})"))
        else:
            lines.append(("demos", "0 readable"))
        if self.lengths:
            lo, hi = min(self.T), max(self.T)
            if lo == hi:
                lines.append(("horizon", f"T = {lo} ({lo + 1} samples) for every demo"))
            else:
                per = ", ".join(f"{nm}: {t}" for nm, t in zip(self.names[:8], self.T[:8]))
                more = ", ..." if len(self.names) > 8 else ""
                lines.append(("horizon", f"T = {lo} .. {hi} (per demo: {per}{more})"))
        if self.n is not None:
            names = f": {', '.join(self.x_names)}" if self.x_names else ""
            lines.append(("state", f"n = {self.n}{names}"))
        if self.dt is not None:
            lines.append(("time step", f"dt = {self.dt:.6g} s"))
        elif any(d is not None for d in self.dts):
            known = [d for d in self.dts if d is not None]
            lines.append(
                (
                    "time step",
                    f"differs: {min(known):.6g} .. {max(known):.6g} s "
                    f"({len(known)} of {len(self.dts)} demos known)",
                )
            )
        else:
            lines.append(("time step", "unknown"))
        if self.p is not None:
            if self.y_fields:
                fields = ", ".join(f"{nm} ({sz})" for nm, sz in self.y_fields)
                lines.append(("scene", f"p = {self.p}: {fields}"))
            else:
                lines.append(("scene", f"p = {self.p}" + (" (unnamed)" if self.p else "")))
        lines += list(self.details)
        width = max(len(k) for k, _ in lines)
        text = [f"{k:<{width}}  {v}" for k, v in lines]
        text.append(f"{'problems':<{width}}  {'none' if not self.problems else ''}".rstrip())
        text += [f"  - {p}" for p in self.problems]
        if self.notes:
            text.append("notes")
            text += [f"  - {n}" for n in self.notes]
        return "\n".join(text)


def _raw_summary(raws: list[RawDemo]) -> dict[str, Any]:
    dts = tuple(uniform_step(r.t) if r.t is not None and r.length > 1 else None for r in raws)
    return {
        "names": tuple(r.name for r in raws),
        "lengths": tuple(r.length for r in raws),
        "n": int(raws[0].x.shape[1]) if raws else None,
        "p": int(raws[0].y.shape[0]) if raws else None,
        "dts": dts,
    }


def _common_notes(raws: list[RawDemo], dts: tuple[float | None, ...]) -> tuple[list[str], Any]:
    notes = []
    lengths = [r.length for r in raws]
    if len(set(lengths)) > 1:
        notes.append(
            f"demos have different lengths ({min(lengths)} .. {max(lengths)} samples): load "
            "with T=... to resample them to a common horizon"
        )
    nonuniform = [r.name for r, d in zip(raws, dts) if r.t is not None and d is None]
    if nonuniform:
        notes.append(
            f"times are not uniformly spaced in {len(nonuniform)} demo(s) (first: "
            f"{nonuniform[0]}): load with T=... to resample"
        )
    known = [d for d in dts if d is not None]
    common = None
    if known and len(known) == len(dts):
        if max(known) - min(known) <= 1e-6 * max(known):
            common = known[0]
        else:
            notes.append(
                f"time steps differ between demos ({min(known):.6g} .. {max(known):.6g}): "
                "load with T=... (normalized-time resampling; dt becomes the mean duration / T)"
            )
    return notes, common


def _inspect_csv(path: str, time_column: str, scene_prefix: str) -> InspectReport:
    try:
        files = csv_paths(path)
    except IKKTError as exc:
        return InspectReport(path, "csv", problems=(str(exc),))
    items, problems = [], []
    for f in files:
        try:
            items.append(read_csv_file(f, time_column=time_column, scene_prefix=scene_prefix))
        except IKKTError as exc:
            problems.append(str(exc))
    if not items:
        return InspectReport(path, "csv", problems=tuple(problems))
    problems += check_columns_agree(items)
    raws = [r for r, _ in items]
    problems += _checked(raws)
    summary = _raw_summary(raws)
    notes, dt = _common_notes(raws, summary["dts"])
    cols = items[0][1]
    if cols.time is None:
        notes.append(f"no time column {time_column!r}: dt is unknown unless given (dt=...)")
    details = [("files", f"{len(files)} CSV file(s)")]
    details.append(
        (
            "columns",
            ", ".join(([cols.time] if cols.time else []) + list(cols.state))
            + (f" + {cols.p} scene column(s)" if cols.p else ""),
        )
    )
    return InspectReport(
        path,
        "csv",
        dt=dt,
        y_fields=cols.y_fields,
        x_names=cols.state,
        problems=tuple(problems),
        notes=tuple(notes),
        details=tuple(details),
        **summary,
    )


def _inspect_npz(path: str) -> InspectReport:
    try:
        demos = DemoSet.load(path)
    except IKKTError as exc:
        return InspectReport(path, "npz", problems=(str(exc),))
    names = demos.names or tuple(f"demo {d}" for d in range(demos.D))
    notes = [] if demos.names else ["the demos have no names (shown by index)"]
    try:
        reject_outliers(demos)
        problems: tuple[str, ...] = ()
    except DemoOutlierError as exc:
        problems = (str(exc),)
    if demos.dt is None:
        notes.append("dt is unknown (stored as NaN)")
    return InspectReport(
        path,
        "npz",
        names=tuple(names),
        lengths=(demos.T + 1,) * demos.D,
        n=demos.n,
        dt=demos.dt,
        dts=(demos.dt,) * demos.D,
        y_fields=demos.y_fields,
        p=demos.p,
        x_names=demos.x_names,
        problems=problems,
        notes=tuple(notes),
        details=(("dtype", str(demos.dtype).replace("torch.", "")),),
    )


def _inspect_hdf5(path: str, state_key, y_key, time_key, filter_key) -> InspectReport:
    from .hdf5_format import scan_hdf5

    try:
        scan = scan_hdf5(
            path, state_key=state_key, y_key=y_key, time_key=time_key, filter_key=filter_key
        )
    except MissingDependencyError as exc:
        return InspectReport(path, "hdf5", problems=(str(exc),))
    problems = [m for _, m in scan.problems]
    raws = scan.raws
    details = []
    if scan.demo_groups:
        origin = " (written by torchikkt)" if scan.torchikkt else ""
        details.append(("layout", "robomimic data/demo_N" + origin))
    if scan.state_keys:
        details.append(("state key", ", ".join(scan.state_keys)))
    if scan.datasets:
        shown = ", ".join(f"{k} {list(s)} {d}" for k, (s, d) in list(scan.datasets.items())[:12])
        more = f" (+{len(scan.datasets) - 12} more)" if len(scan.datasets) > 12 else ""
        details.append((f"datasets ({scan.demo_groups[0]})", shown + more))
    if not raws:
        return InspectReport(path, "hdf5", problems=tuple(problems), details=tuple(details))
    problems += _checked(raws)
    summary = _raw_summary(raws)
    notes, dt = _common_notes(raws, summary["dts"])
    if time_key is None:
        summary["dts"] = (scan.dt,) * len(raws)
        dt = scan.dt
        if dt is None:
            notes.append("no time step in the file: dt is unknown unless given (dt=...)")
    p = summary["p"]
    y_fields = scan.y_fields if sum(s for _, s in scan.y_fields) == p else ()
    return InspectReport(
        path,
        "hdf5",
        dt=dt,
        y_fields=y_fields,
        x_names=scan.x_names,
        problems=tuple(problems),
        notes=tuple(notes),
        details=tuple(details),
        **summary,
    )


def _inspect_lerobot(path: str, state_key, scene_keys, episodes) -> InspectReport:
    from .lerobot_format import scan_lerobot

    try:
        scan = scan_lerobot(path, state_key=state_key, scene_keys=scene_keys, episodes=episodes)
    except IKKTError as exc:  # pyarrow missing, a bad option
        return InspectReport(path, "lerobot", problems=(str(exc),))
    problems = [m for _, m in scan.problems]
    details = []
    if scan.version:
        robot = f", robot_type {scan.robot_type}" if scan.robot_type else ""
        origin = " (written by torchikkt)" if scan.torchikkt else ""
        details.append(("version", f"{scan.version}{robot}{origin}"))
    if scan.fps is not None:
        details.append(("fps", f"{scan.fps:g}"))
    if scan.episodes:
        details.append(
            (
                "episodes",
                f"{len(scan.episodes)} selected, {sum(scan.lengths)} frames, {scan.tasks} task(s)",
            )
        )
    if scan.features:
        shown = ", ".join(
            f"{k} {list(s)} {d}"
            for k, (d, s) in scan.features.items()
            if k not in ("timestamp", "frame_index", "episode_index", "index", "task_index")
        )
        details.append(("features", shown))
    if scan.state_keys:
        details.append(("state key", ", ".join(scan.state_keys)))
    if scan.scene_keys:
        details.append(("scene keys", ", ".join(scan.scene_keys)))
    raws = scan.raws
    if not raws:
        return InspectReport(
            path,
            "lerobot",
            problems=tuple(problems) or ("no episodes read",),
            notes=tuple(scan.notes),
            details=tuple(details),
        )
    problems += _checked(raws)
    summary = _raw_summary(raws)
    notes, dt = _common_notes(raws, summary["dts"])
    if all(r.t is None for r in raws):
        summary["dts"] = (scan.dt,) * len(raws)
        dt = scan.dt
    return InspectReport(
        path,
        "lerobot",
        dt=dt,
        y_fields=scan.y_fields,
        x_names=scan.x_names,
        problems=tuple(problems),
        notes=tuple(notes + scan.notes),
        details=tuple(details),
        **summary,
    )


def inspect_file(
    path: str | os.PathLike[str],
    *,
    state_key: str | list[str] | None = None,
    y_key: str | None = None,
    time_key: str | None = None,
    filter_key: str | None = None,
    time_column: str = "t",
    scene_prefix: str = "y_",
    scene_keys: str | list[str] | None = None,
    episodes: str | list[int] | None = None,
) -> InspectReport:
    """Report what a demo file (or CSV directory) holds and what is wrong with it.

    Never raises for a malformed file: every problem becomes a line of
    :attr:`InspectReport.problems`.

    Args:
        path: An ``.npz``, a CSV file or directory, an HDF5 file, or a LeRobot dataset folder.
        state_key: HDF5: state dataset path(s) (see :func:`~.hdf5_format.read_hdf5`);
            LeRobot: state feature(s) (see :func:`~.lerobot_format.read_lerobot`).
        y_key: HDF5 only: scene dataset path.
        time_key: HDF5 only: time dataset path.
        filter_key: HDF5 only: ``mask/<filter_key>`` demo list.
        time_column: CSV only: name of the time column.
        scene_prefix: CSV only: prefix of the scene columns.
        scene_keys: LeRobot only: the scene features.
        episodes: LeRobot only: the episodes to read.

    Returns:
        The :class:`InspectReport`.

    Raises:
        FileNotFoundError: ``path`` does not exist.
    """
    source = os.fspath(path)
    fmt = detect_format(source)
    if fmt == "npz":
        return _inspect_npz(source)
    if fmt == "hdf5":
        return _inspect_hdf5(source, state_key, y_key, time_key, filter_key)
    if fmt == "lerobot":
        return _inspect_lerobot(source, state_key, scene_keys, episodes)
    return _inspect_csv(source, time_column, scene_prefix)
