"""The output contract of every front end, and safe loading.

* :func:`run_folder` holds an output folder for one run (exact fit, plan, Lightning,
  ``reproduce``): locked against a second run, a rerun or a file the run did not make
  refused without ``force``, the earlier results set aside and put back when the run fails,
  is interrupted or is killed.
* :func:`output_file` does the same for one file (``bench --json``, ``reproduce --json``).
* :func:`mark_made` / :func:`check_overwrite` let ``make-demos`` replace only files it made.
* :func:`load_torch_file` reads a checkpoint or tensor file with ``weights_only=True``
  (tensors, numbers, strings, containers and the few safe types of :data:`SAFE_GLOBALS`):
  a pickle that carries code or other classes is refused with
  :class:`~torchikkt.errors.UnsafeFileError` before any of it runs. (``np.load`` is always
  called with ``allow_pickle=False``; URDF goes through :mod:`xml.etree` with entity
  declarations refused, YAML through ``yaml.safe_load``.)

The atomic writes, destination checks and locks underneath are :mod:`torchikkt.files`
(named here too: ``torchikkt.io.atomic_write`` and the others keep working).
"""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
import re
import shutil
import signal
import threading
from collections.abc import Iterator
from pathlib import Path

from .errors import InputFileError, OutputPathError, SchemaError, UnsafeFileError
from .files import (
    LOCK_NAME,
    LOCK_SUFFIX,
    TEMPORARY_NAME,
    atomic_write,
    atomic_write_text,
    check_output_dir,
    check_output_file,
    hold_lock,
    output_lock,
    pid_alive,
    sha256_of,
    sweep_stale_temporaries,
)

__all__ = [
    "LOCK_NAME",
    "MANIFEST_NAME",
    "SAFE_GLOBALS",
    "atomic_write",
    "atomic_write_text",
    "check_output_dir",
    "check_output_file",
    "check_overwrite",
    "contract_file",
    "load_torch_file",
    "mark_made",
    "output_file",
    "output_lock",
    "read_manifest",
    "recover_output_file",
    "run_folder",
    "sweep_stale_temporaries",
    "unwind_on_sigterm",
]

# ------------------------------------------------------------------------------------------
# the output-folder contract of every front end (fit, plan, Lightning, reproduce)
# ------------------------------------------------------------------------------------------

MANIFEST_NAME = ".torchikkt-run.json"
"""The manifest of an output folder: per file a run made, its SHA-256 and the kind of run
(``fit``, ``plan``, ...). Written atomically by the run when it ends."""

_STASH = re.compile(r"^\.torchikkt-previous\.(?P<pid>\d+)$")
# A run's journal: what the folder held when it started, so the next run can undo a run
# that was killed outright (SIGKILL, power loss).
_JOURNAL = re.compile(r"^\.torchikkt-journal\.(?P<pid>\d+)\.json$")

# Beside one output file NAME: .NAME.torchikkt.lock, .NAME.torchikkt-previous.PID (the
# earlier file, set aside) and .NAME.torchikkt-run.PID.json (whether NAME existed before).
_BESIDE = re.compile(
    r"^\.(?P<name>.+)\.torchikkt"
    r"(?:\.lock|-previous\.(?P<pid>\d+)|-run\.(?P<rpid>\d+)\.json)$"
)


def _hidden(rel: str) -> bool:
    first, name = rel.split("/", 1)[0], rel.rsplit("/", 1)[-1]
    return (
        first in (LOCK_NAME, MANIFEST_NAME)
        or bool(_STASH.match(first) or _JOURNAL.match(first))
        or bool(TEMPORARY_NAME.match(name))
        or bool(_BESIDE.match(name))
    )


def contract_file(rel: str) -> bool:
    """Whether ``rel`` (a path relative to a run folder) is one of the contract's own files:
    the lock, the manifest, a journal, the earlier results set aside, a temporary."""
    return _hidden(rel)


def _files(d: Path) -> dict[str, int]:
    """Relative path -> mtime of every file under ``d`` but the contract's own."""
    out: dict[str, int] = {}
    for p in d.rglob("*"):
        rel = p.relative_to(d).as_posix()
        if p.is_file() and not _hidden(rel):
            out[rel] = p.stat().st_mtime_ns
    return out


def read_manifest(directory: str | os.PathLike[str]) -> dict[str, dict]:
    """The files recorded in ``DIRECTORY/.torchikkt-run.json`` (``{}`` when none)."""
    try:
        data = json.loads((Path(directory) / MANIFEST_NAME).read_text())
        files = data.get("files", {}) if isinstance(data, dict) else {}
        return {k: v for k, v in files.items() if isinstance(v, dict)}
    except (OSError, ValueError):
        return {}


def _write_manifest(d: Path, files: dict[str, dict]) -> None:
    text = json.dumps({"schema": "torchikkt.run-manifest", "version": 1, "files": files}, indent=1)
    atomic_write_text(d / MANIFEST_NAME, text + "\n")


def _prune_empty(d: Path, rels) -> None:
    for rel in sorted({str(Path(r).parent) for r in rels}, key=len, reverse=True):
        cur = d / rel
        while cur != d and cur.is_dir():
            try:
                cur.rmdir()
            except OSError:
                break
            cur = cur.parent


def _move(src_root: Path, dst_root: Path, rels) -> None:
    for rel in rels:
        dst = dst_root / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        os.replace(src_root / rel, dst)
    _prune_empty(src_root, rels)


def _remove_made(d: Path, before: dict[str, int]) -> None:
    """Remove the files under ``d`` that are new or changed since ``before``."""
    made = [r for r, t in _files(d).items() if before.get(r) != t]
    for rel in made:
        with contextlib.suppress(OSError):
            (d / rel).unlink()
    _prune_empty(d, made)


def _put_back(d: Path, stash: Path) -> None:
    rels = [p.relative_to(stash).as_posix() for p in stash.rglob("*") if p.is_file()]
    _move(stash, d, rels)
    shutil.rmtree(stash, ignore_errors=True)


def _recover_killed(d: Path) -> None:
    """Undo the runs into ``d`` that were killed outright: remove what such a run had made
    (its journal says what the folder held before) and put back what it had set aside."""
    for entry in list(d.iterdir()) if d.is_dir() else []:
        m = _JOURNAL.match(entry.name)
        if m is None or pid_alive(int(m["pid"])):
            continue
        with contextlib.suppress(OSError, ValueError, AttributeError):
            _remove_made(d, json.loads(entry.read_text()).get("before", {}))
        with contextlib.suppress(OSError):
            entry.unlink()
    for entry in list(d.iterdir()) if d.is_dir() else []:
        m = _STASH.match(entry.name)
        if m is not None and not pid_alive(int(m["pid"])):
            _put_back(d, entry)


@contextlib.contextmanager
def unwind_on_sigterm() -> Iterator[None]:
    """In the block, SIGTERM raises :class:`KeyboardInterrupt` (so every cleanup runs); a
    block ended by it then dies of SIGTERM (exit status 128 + 15), as the signal would.

    Nothing changes where the program (or a framework) has its own SIGTERM handler, or off
    the main thread (where Python cannot set one).
    """
    terminated: list[int] = []
    previous = None
    if threading.current_thread() is threading.main_thread():
        with contextlib.suppress(ValueError, AttributeError):
            previous = signal.getsignal(signal.SIGTERM)
            if previous in (signal.SIG_DFL, None):

                def _raise(signum, frame):
                    terminated.append(signum)
                    raise KeyboardInterrupt

                signal.signal(signal.SIGTERM, _raise)
            else:
                previous = None
    try:
        yield
    except KeyboardInterrupt:
        if terminated:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            os.kill(os.getpid(), signal.SIGTERM)
        raise
    finally:
        if previous is not None:
            with contextlib.suppress(ValueError):
                signal.signal(signal.SIGTERM, previous)


def _replaced(d: Path, kind: str, manifest: dict, writes, exclusive: bool) -> tuple[set, set]:
    """The files of an earlier run of ``kind`` (``ours``), and those the run may replace
    that no run of ``kind`` made or that were changed since (``foreign``)."""
    ours = {k for k, v in manifest.items() if v.get("kind") == kind and (d / k).is_file()}
    candidates = set(_files(d)) - ours if exclusive else set(writes)
    foreign = set()
    for rel in candidates:
        p = d / rel
        if not p.exists():
            continue
        if exclusive or rel not in manifest:
            foreign.add(rel)  # exclusive: the run may write any file, another run's too
        elif p.is_file() and manifest[rel].get("sha256") != sha256_of(p):
            foreign.add(rel)
    return ours, foreign


def _refuse(d: Path, kind: str, ours: set, foreign: set, flag: str = "--output") -> None:
    if foreign:
        names = sorted(foreign)
        listed = ", ".join(names[:4]) + (", ..." if len(names) > 4 else "")
        raise OutputPathError(
            f"{str(d)!r} holds {listed}, not made by a torchikkt {kind} run (or changed "
            f"since): refusing to overwrite; pass --force to replace it, or give another "
            f"{flag}"
        )
    if ours:
        raise OutputPathError(
            f"{str(d)!r} holds the results of an earlier {kind} run "
            f"({', '.join(sorted(ours)[:4])}{', ...' if len(ours) > 4 else ''}): "
            f"refusing to replace them; pass --force to replace them, or give "
            f"another {flag}"
        )


@contextlib.contextmanager
def run_folder(
    directory: str | os.PathLike[str],
    kind: str,
    *,
    force: bool = False,
    writes: tuple[str, ...] = (),
    exclusive: bool = False,
    replace: bool = False,
    flag: str = "--output",
) -> Iterator[Path]:
    """Hold an output folder for one run under the output-folder contract.

    * The folder is locked (:func:`output_lock`): a second run into it fails at once with
      :class:`~torchikkt.errors.OutputPathError` naming the holder's pid (exit 2 on the CLI).
    * A rerun (the manifest lists files of an earlier run of the same ``kind``) and a run
      that would replace a file no torchikkt run made (one of ``writes`` that exists and is
      not in the manifest, or was changed since) are refused without ``force``. An
      ``exclusive`` run may write any file: every file in the folder but an earlier
      same-kind run's counts as one it would replace.
    * With ``force`` those files are moved aside into a hidden ``.torchikkt-previous.PID``
      folder first. When the run succeeds, the earlier same-kind run's are deleted and the
      others come back unless the run wrote the same path; a run that fails, is interrupted
      (Ctrl-C, SIGTERM) or is killed outright gets them all back and loses what it had made
      (the next run into the folder undoes a killed run, from its journal).
    * A run that succeeds records its files (SHA-256) in :data:`MANIFEST_NAME`, atomically.

    Args:
        directory: the output folder (created when missing).
        kind: the kind of run (``"fit"``, ``"plan"``): runs of other kinds may share the
            folder (``plan`` reads ``fit``'s ``cost.npz``) without being reruns.
        force: replace earlier results and files not made by torchikkt.
        writes: the file names the run will write (relative), checked before any work.
        exclusive: the run's files are not known before it ends (``reproduce``).
        replace: with ``force``, the folder's earlier files are not put back when the run
            succeeds: the run replaces the folder as a whole (``data convert``'s dataset
            folders, where an earlier file left beside the new ones would be read as part
            of them). A run that fails still gets them all back.
        flag: what names the folder on the command line, for the messages.

    Raises:
        OutputPathError: the folder cannot be written, another run holds it, or it holds
            results or user files this run would replace and ``force`` is False.
    """
    # outermost: a SIGTERM unwinds through every cleanup below (the lock's too) first
    with unwind_on_sigterm(), output_lock(directory, f"{flag} folder") as d:
        _recover_killed(d)
        manifest = read_manifest(d)
        ours, foreign = _replaced(d, kind, manifest, writes, exclusive)
        if not force:
            _refuse(d, kind, ours, foreign, flag)
        stash = d / f".torchikkt-previous.{os.getpid()}"
        journal = d / f".torchikkt-journal.{os.getpid()}.json"
        aside = sorted(ours | {r for r in foreign if (d / r).is_file()})
        _move(d, stash, aside)
        before = _files(d)
        atomic_write_text(journal, json.dumps({"kind": kind, "before": before}) + "\n")
        try:
            try:
                yield d
            except BaseException:
                _remove_made(d, before)
                if stash.is_dir():
                    _put_back(d, stash)
                raise
            made = [r for r, t in _files(d).items() if before.get(r) != t]
            if not replace:
                _move(stash, d, [r for r in aside if r not in ours and r not in made])
            files = {
                k: v for k, v in manifest.items() if v.get("kind") != kind and (d / k).is_file()
            }
            files.update({rel: {"kind": kind, "sha256": sha256_of(d / rel)} for rel in made})
            _write_manifest(d, files)
            shutil.rmtree(stash, ignore_errors=True)
        finally:
            with contextlib.suppress(OSError):
                journal.unlink()


# ------------------------------------------------------------------------------------------
# one output file (bench --json, reproduce --json)
# ------------------------------------------------------------------------------------------


def _restore(previous: Path, p: Path) -> None:
    """Put the earlier file ``previous`` back at ``p`` (a second name of it: dropped)."""
    if p.exists() and os.path.samefile(previous, p):
        previous.unlink()  # rename() of two names of one file does nothing
    else:
        os.replace(previous, p)


def _recover_file(p: Path) -> None:
    """Undo a run into the file ``p`` that was killed outright."""
    for entry in list(p.parent.iterdir()):
        m = _BESIDE.match(entry.name)
        if m is None or m["name"] != p.name or m["rpid"] is None or pid_alive(int(m["rpid"])):
            continue
        previous = p.parent / f".{p.name}.torchikkt-previous.{m['rpid']}"
        with contextlib.suppress(OSError):
            if previous.is_file():
                _restore(previous, p)
            elif not json.loads(entry.read_text()).get("existed", True):
                p.unlink()  # the killed run's file: there was none before
        with contextlib.suppress(OSError):
            entry.unlink()


def recover_output_file(path: str | os.PathLike[str]) -> None:
    """Undo now a run into the file ``path`` that was killed outright (the earlier file
    back in place), as :func:`output_file` does first; for a front end that checks another
    destination before it enters :func:`output_file`.

    Raises:
        OutputPathError: another live run holds the file.
    """
    p = Path(path)
    if p.parent.is_dir() and not p.is_dir():
        with hold_lock(p.parent / f".{p.name}{LOCK_SUFFIX}", f"{str(p)!r}", "--json"):
            _recover_file(p)


@contextlib.contextmanager
def _removed_on_failure(folders: list[Path]) -> Iterator[None]:
    """A block that fails leaves none of ``folders`` (created for it) behind, if empty."""
    try:
        yield
    except BaseException:
        for q in folders:
            with contextlib.suppress(OSError):
                q.rmdir()
        raise


@contextlib.contextmanager
def output_file(
    path: str | os.PathLike[str], *, force: bool = False, flag: str = "--json"
) -> Iterator[Path]:
    """Hold one output file for a run (``bench --json``, ``reproduce --json``).

    The file is locked (``.NAME.torchikkt.lock`` beside it: a second run into it fails at
    once naming the holder) and an existing file is refused without ``force``. With
    ``force`` the earlier file stays in place and keeps a second name
    (``.NAME.torchikkt-previous.PID``) until the block ends without an exception; a run
    that fails or is interrupted (Ctrl-C, SIGTERM) gets it back, and one killed outright
    after it wrote the file is undone by the next run into the same file. Write the file
    atomically (:func:`atomic_write`) in the block.

    Args:
        path: the destination (its missing folders are created, and removed again when
            the run fails).
        force: replace an existing file.
        flag: the option that names the file, for the messages.

    Raises:
        OutputPathError: ``path`` exists and ``force`` is False, is a folder, is not
            writable, or another run holds it.
    """
    p = check_output_file(path)
    missing = [q for q in p.parents if not q.exists()]
    p.parent.mkdir(parents=True, exist_ok=True)
    # outermost: a SIGTERM unwinds through every cleanup below (the lock's too) first
    with unwind_on_sigterm(), _removed_on_failure(missing):
        with hold_lock(p.parent / f".{p.name}{LOCK_SUFFIX}", f"{str(p)!r}", flag):
            _recover_file(p)
            sweep_stale_temporaries(p)
            existed = p.exists()
            if existed and not force:
                raise OutputPathError(
                    f"{str(p)!r} exists (an earlier run's or yours): refusing to overwrite "
                    f"it; pass --force to replace it, or give another {flag}"
                )
            previous = p.parent / f".{p.name}.torchikkt-previous.{os.getpid()}"
            journal = p.parent / f".{p.name}.torchikkt-run.{os.getpid()}.json"
            atomic_write_text(journal, json.dumps({"existed": existed}) + "\n")
            try:
                if existed:  # a second name of the earlier file: it stays in place meanwhile
                    try:
                        os.link(p, previous)
                    except OSError:  # a file system without hard links
                        shutil.copy2(p, previous)
                try:
                    yield p
                except BaseException:
                    with contextlib.suppress(FileNotFoundError):
                        p.unlink()
                    if existed:
                        _restore(previous, p)
                    raise
                with contextlib.suppress(FileNotFoundError):
                    previous.unlink()
            finally:
                with contextlib.suppress(FileNotFoundError):
                    journal.unlink()


# ------------------------------------------------------------------------------------------
# files torchikkt made (make-demos overwrites only those)
# ------------------------------------------------------------------------------------------


def _marker(path: Path) -> Path:
    return path.with_name(f".{path.name}.torchikkt.json")


def mark_made(path: str | os.PathLike[str], by: str) -> None:
    """Record next to ``path`` (a hidden ``.NAME.torchikkt.json``) that torchikkt made it,
    with its SHA-256, so a later run may replace it while it is unchanged."""
    p = Path(path)
    atomic_write_text(_marker(p), json.dumps({"made_by": by, "sha256": sha256_of(p)}) + "\n")


def check_overwrite(path: str | os.PathLike[str], force: bool = False) -> None:
    """Refuse to replace ``path`` unless torchikkt made it (and it is unchanged) or ``force``.

    Raises:
        OutputPathError: ``path`` exists, was not made by torchikkt (or was edited since),
            and ``force`` is False.
    """
    p = Path(path)
    if force or not p.exists():
        return
    if p.is_dir():
        raise OutputPathError(f"output {str(p)!r} is a folder; give a file path")
    marker = _marker(p)
    try:
        made = json.loads(marker.read_text())
        ok = isinstance(made, dict) and made.get("sha256") == sha256_of(p)
    except (OSError, ValueError):
        ok = False
    if not ok:
        raise OutputPathError(
            f"{str(p)!r} exists and was not made by torchikkt make-demos (or was changed "
            f"since): refusing to overwrite it; pass --force to replace it, or give another "
            f"--output"
        )


SAFE_GLOBALS = (
    pathlib.PosixPath,
    pathlib.WindowsPath,
    pathlib.PurePosixPath,
    pathlib.PureWindowsPath,
)
"""Types allow-listed for :func:`load_torch_file` besides torch's own (tensors, dtypes,
numbers, strings, ``list``/``dict``/``tuple``/``OrderedDict``): paths in the saved
hyperparameters. None of them runs code when unpickled."""


def load_torch_file(path: str | os.PathLike[str], what: str = "checkpoint") -> dict:
    """``torch.load(path, weights_only=True)`` with :data:`SAFE_GLOBALS` allowed, on the CPU.

    Args:
        path: the file.
        what: what the file is, for the messages.

    Returns:
        The loaded object.

    Raises:
        InputFileError: no such file.
        UnsafeFileError: it pickles objects outside the allow-list (nothing of it ran).
        SchemaError: not a torch file (truncated, text, another format).
    """
    import pickle

    import torch

    p = Path(path)
    if not p.is_file():
        raise InputFileError(
            f"{path}: the {what} {'is a folder' if p.is_dir() else 'does not exist'}"
        )
    try:
        with torch.serialization.safe_globals(list(SAFE_GLOBALS)):
            return torch.load(p, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        if "weights_only" in str(err) or "global" in str(err).lower():
            raise UnsafeFileError(
                f"{path}: the {what} holds pickled objects outside torchikkt's allow-list "
                f"({first}); it was not loaded, and none of its code ran. torchikkt reads "
                f"only tensors, numbers, strings, containers and paths from {what}s: a file "
                f"from an untrusted source may carry code; re-save it from a trusted run"
            ) from None
        raise SchemaError(f"{path}: not a readable {what} ({first})") from None
    except Exception as err:  # torch.load's many ways to fail on a file of another kind
        raise SchemaError(
            f"{path}: not a readable {what} ({type(err).__name__}: {err}); it is truncated or "
            f"of another kind"
        ) from None
