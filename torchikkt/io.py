"""Safe file writing: results and user data are replaced atomically, never half-written.

* :func:`atomic_write` writes through a hidden temporary sibling and ``os.replace``. The
  temporary file is removed on an exception, on Ctrl-C (SIGINT) and on SIGTERM; one left by
  a process that was killed outright (SIGKILL, power loss) is swept by the next save of the
  same file.
* :func:`check_output_dir` / :func:`check_output_file` check a destination *before* the work
  that fills it starts.
* :func:`output_lock` keeps two runs from writing into one output folder at once.
* :func:`mark_made` / :func:`check_overwrite` let ``make-demos`` replace only files it made.
* :func:`load_torch_file` reads a checkpoint or tensor file with ``weights_only=True``
  (tensors, numbers, strings, containers and the few safe types of :data:`SAFE_GLOBALS`):
  a pickle that carries code or other classes is refused with
  :class:`~torchikkt.errors.UnsafeFileError` before any of it runs. (``np.load`` is always
  called with ``allow_pickle=False``; URDF goes through :mod:`xml.etree` with entity
  declarations refused, YAML through ``yaml.safe_load``.)
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import pathlib
import re
import secrets
import signal
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO

from .errors import InputFileError, OutputPathError, SchemaError, UnsafeFileError

# Temporary files being written now; the SIGTERM handler removes them.
_ACTIVE: set[str] = set()
# Name of a temporary sibling: .NAME.PID.HEX.tmp (older versions wrote .NAME.HEX.tmp).
_TMP = re.compile(r"^\.(?P<name>.+?)\.(?:(?P<pid>\d+)\.)?[0-9a-f]{12}\.tmp$")
# A temporary file without a pid older than this is taken to be stale.
_STALE_SECONDS = 3600.0


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True  # exists (another user's) or cannot tell: keep its file
    return True


def sweep_stale_temporaries(path: str | os.PathLike[str]) -> list[str]:
    """Remove the temporary siblings of ``path`` left by dead processes.

    Returns:
        The removed paths.
    """
    target = os.path.abspath(os.fspath(path))
    directory, base = os.path.split(target)
    removed: list[str] = []
    try:
        entries = os.listdir(directory)
    except OSError:
        return removed
    for entry in entries:
        m = _TMP.match(entry)
        if m is None or m.group("name") != base:
            continue
        full = os.path.join(directory, entry)
        if full in _ACTIVE:
            continue
        pid = m.group("pid")
        if pid is not None:
            stale = not _pid_alive(int(pid))
        else:
            try:
                stale = time.time() - os.path.getmtime(full) > _STALE_SECONDS
            except OSError:
                continue
        if stale:
            with contextlib.suppress(OSError):
                os.unlink(full)
                removed.append(full)
    return removed


def _on_sigterm(signum, frame) -> None:
    for tmp in list(_ACTIVE):
        with contextlib.suppress(OSError):
            os.unlink(tmp)
    _ACTIVE.clear()
    # Die of the signal as the default action would (exit status 128 + 15).
    signal.signal(signum, signal.SIG_DFL)
    os.kill(os.getpid(), signum)


@contextlib.contextmanager
def _sigterm_cleanup() -> Iterator[None]:
    """Install the SIGTERM handler for the duration of a write, unless the program (or a
    framework) has its own, or this is not the main thread (where Python cannot)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    try:
        previous = signal.getsignal(signal.SIGTERM)
    except (ValueError, AttributeError):  # pragma: no cover - platforms without SIGTERM
        yield
        return
    if previous not in (signal.SIG_DFL, None):
        yield
        return
    signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def atomic_write(path: str | os.PathLike[str], write: Callable[[IO[bytes]], object]) -> None:
    """Write ``path`` through a temporary file in the same directory, then ``os.replace``.

    A failure, Ctrl-C or SIGTERM while ``write`` runs leaves any existing file untouched and
    removes the temporary file; stale temporary files of ``path`` from killed processes are
    removed first.

    Args:
        path: destination; used exactly as given.
        write: called with a binary file object; its return value is ignored.

    Raises:
        FileNotFoundError: the directory of ``path`` does not exist.
        OutputPathError: ``path`` is a directory.
    """
    target = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(target))
    if not os.path.isdir(directory):
        raise FileNotFoundError(
            f"cannot write {target!r}: directory {directory!r} does not exist; create it first"
        )
    if os.path.isdir(target):
        raise OutputPathError(
            f"cannot write {target!r}: it is a directory; give a file path instead"
        )
    sweep_stale_temporaries(target)
    name = f".{os.path.basename(target)}.{os.getpid()}.{secrets.token_hex(6)}.tmp"
    tmp = os.path.join(directory, name)
    with _sigterm_cleanup():
        # 0o666 filtered by the umask: the permissions a plain open() would give.
        flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)
        fd = os.open(tmp, flags, 0o666)
        _ACTIVE.add(tmp)
        try:
            with os.fdopen(fd, "wb") as f:
                write(f)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, target)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            raise
        finally:
            _ACTIVE.discard(tmp)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """:func:`atomic_write` for a UTF-8 text."""
    atomic_write(path, lambda f: f.write(text.encode("utf-8")))


# ------------------------------------------------------------------------------------------
# destinations checked before the work
# ------------------------------------------------------------------------------------------


def _can_create_in(folder: Path) -> bool:
    """Whether a file can be created in ``folder`` (tried: ``os.access`` says yes for root
    on read-only or virtual file systems such as /proc)."""
    if not os.access(folder, os.W_OK | os.X_OK):
        return False
    probe = folder / f".torchikkt-probe-{os.getpid()}-{secrets.token_hex(4)}"
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except OSError:
        return False
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(probe)
    return True


def _check_creatable(path: Path, what: str) -> None:
    """``path`` does not exist: its nearest existing ancestor must be a writable folder."""
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise OutputPathError(
                    f"cannot create {what} {str(path)!r}: {str(parent)!r} is a file, not a "
                    f"folder; choose another path"
                )
            if not _can_create_in(parent):
                raise OutputPathError(
                    f"cannot create {what} {str(path)!r}: folder {str(parent)!r} is not "
                    f"writable; choose another path or fix its permissions"
                )
            return


def check_output_dir(path: str | os.PathLike[str]) -> Path:
    """Check that ``path`` is (or can be created as) a writable folder, before any work.

    Raises:
        OutputPathError: ``path`` or an ancestor is a file, or it is not writable.
    """
    p = Path(path)
    if p.exists():
        if not p.is_dir():
            raise OutputPathError(
                f"output folder {str(p)!r} is a file; give a folder (--output DIR)"
            )
        if not _can_create_in(p):
            raise OutputPathError(
                f"output folder {str(p)!r} is not writable; choose another --output"
            )
        return p
    _check_creatable(p, "output folder")
    return p


def check_output_file(path: str | os.PathLike[str]) -> Path:
    """Check that a file can be written at ``path`` (creating its folders), before any work.

    Raises:
        OutputPathError: ``path`` is a folder, an ancestor is a file, or it is not writable.
    """
    p = Path(path)
    if p.is_dir():
        raise OutputPathError(f"output {str(p)!r} is a folder; give a file path")
    if p.exists():
        if not _can_create_in(p.parent.resolve()):
            raise OutputPathError(f"cannot replace {str(p)!r}: its folder is not writable")
        return p
    _check_creatable(p, "file")
    return p


LOCK_NAME = ".torchikkt.lock"


@contextlib.contextmanager
def output_lock(directory: str | os.PathLike[str]) -> Iterator[Path]:
    """Hold ``DIRECTORY/.torchikkt.lock`` while a run writes into ``directory``.

    A lock left by a process that no longer runs is taken over. A folder created here is
    removed again when the run wrote nothing into it.

    Raises:
        OutputPathError: another live process holds the folder.
    """
    d = check_output_dir(directory)
    created = not d.exists()
    d.mkdir(parents=True, exist_ok=True)
    lock = d / LOCK_NAME
    info = json.dumps({"pid": os.getpid(), "started": time.time()})
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            try:
                pid = int(json.loads(lock.read_text()).get("pid", -1))
            except (OSError, ValueError, AttributeError):
                pid = -1
            if pid > 0 and _pid_alive(pid):
                raise OutputPathError(
                    f"another torchikkt run (pid {pid}) is writing into {str(d)!r}; wait for "
                    f"it to finish or give another --output folder (remove {str(lock)!r} if "
                    f"that process is not torchikkt)"
                ) from None
            with contextlib.suppress(FileNotFoundError):
                lock.unlink()  # stale: its process is gone
            continue
        with os.fdopen(fd, "w") as f:
            f.write(info)
        break
    else:  # pragma: no cover - lost two races in a row
        raise OutputPathError(f"could not lock {str(d)!r}; try again")
    try:
        yield d
    finally:
        with contextlib.suppress(FileNotFoundError):
            lock.unlink()
        if created:  # a failed run leaves no empty folder behind
            with contextlib.suppress(OSError):
                d.rmdir()  # only succeeds when empty


# ------------------------------------------------------------------------------------------
# the output-folder contract of every front end (fit, plan, Lightning)
# ------------------------------------------------------------------------------------------

MANIFEST_NAME = ".torchikkt-run.json"
"""The manifest of an output folder: per file a run made, its SHA-256 and the kind of run
(``fit``, ``plan``, ...). Written atomically by the run when it ends."""

_STASH = re.compile(r"^\.torchikkt-previous\.(?P<pid>\d+)$")


def _hidden(rel: str) -> bool:
    first = rel.split("/", 1)[0]
    return (
        first in (LOCK_NAME, MANIFEST_NAME)
        or bool(_STASH.match(first))
        or bool(_TMP.match(rel.rsplit("/", 1)[-1]))
    )


def _files(d: Path) -> dict[str, float]:
    """Relative path -> mtime of every file under ``d`` but the contract's own."""
    out: dict[str, float] = {}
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


def _restore_stashes(d: Path) -> None:
    """Put back the previous results a killed ``--force`` run had set aside."""
    for entry in d.iterdir() if d.is_dir() else []:
        m = _STASH.match(entry.name)
        if m is None or _pid_alive(int(m["pid"])):
            continue
        rels = [p.relative_to(entry).as_posix() for p in entry.rglob("*") if p.is_file()]
        _move(entry, d, rels)
        with contextlib.suppress(OSError):
            entry.rmdir()


@contextlib.contextmanager
def run_folder(
    directory: str | os.PathLike[str],
    kind: str,
    *,
    force: bool = False,
    writes: tuple[str, ...] = (),
) -> Iterator[Path]:
    """Hold an output folder for one run under the output-folder contract.

    * The folder is locked (:func:`output_lock`): a second run into it fails at once with
      :class:`~torchikkt.errors.OutputPathError` naming the holder's pid (exit 2 on the CLI).
    * A rerun (the manifest lists files of an earlier run of the same ``kind``) and a run
      that would replace a file no torchikkt run made (one of ``writes`` that exists and is
      not in the manifest, or was changed since) are refused without ``force``.
    * With ``force`` the earlier results are moved aside into a hidden
      ``.torchikkt-previous.PID`` folder first and deleted only when the run succeeds; a run
      that fails, is interrupted (Ctrl-C, SIGTERM) or is killed outright gets them back
      (the next run into the folder restores a killed run's set-aside files).
    * A run that fails removes the files it had made; one that succeeds records them
      (SHA-256) in :data:`MANIFEST_NAME`, written atomically.

    Args:
        directory: the output folder (created when missing).
        kind: the kind of run (``"fit"``, ``"plan"``): runs of other kinds may share the
            folder (``plan`` reads ``fit``'s ``cost.npz``) without being reruns.
        force: replace earlier results and files not made by torchikkt.
        writes: the file names the run will write (relative), checked before any work.

    Raises:
        OutputPathError: the folder cannot be written, another run holds it, or it holds
            results or user files this run would replace and ``force`` is False.
    """
    with output_lock(directory) as d:
        _restore_stashes(d)
        manifest = read_manifest(d)
        ours = {k for k, v in manifest.items() if v.get("kind") == kind and (d / k).is_file()}
        foreign = []
        for rel in writes:
            p = d / rel
            if p.exists() and rel not in manifest:
                foreign.append(rel)
            elif p.is_file() and rel in manifest and manifest[rel].get("sha256") != _sha256(p):
                foreign.append(rel)
        if not force:
            if foreign:
                raise OutputPathError(
                    f"{str(d)!r} holds {', '.join(sorted(foreign))}, not made by a torchikkt "
                    f"run (or changed since): refusing to overwrite; pass --force to replace "
                    f"it, or give another --output"
                )
            if ours:
                raise OutputPathError(
                    f"{str(d)!r} holds the results of an earlier {kind} run "
                    f"({', '.join(sorted(ours)[:4])}{', ...' if len(ours) > 4 else ''}): "
                    f"refusing to replace them; pass --force to replace them, or give "
                    f"another --output"
                )
        stash = d / f".torchikkt-previous.{os.getpid()}"
        aside = sorted(ours | {r for r in foreign if (d / r).is_file()})
        if aside:
            _move(d, stash, aside)
        before = _files(d)
        terminated: list[int] = []
        previous_handler = None
        main = threading.current_thread() is threading.main_thread()
        if main:
            with contextlib.suppress(ValueError, AttributeError):
                previous_handler = signal.getsignal(signal.SIGTERM)
                if previous_handler in (signal.SIG_DFL, None):

                    def _raise(signum, frame):
                        # unwind (so the folder is restored), then die of the signal below
                        terminated.append(signum)
                        raise KeyboardInterrupt

                    signal.signal(signal.SIGTERM, _raise)
                else:
                    previous_handler = None
        try:
            yield d
        except BaseException as err:  # noqa: B036 - restore on any exit, then re-raise
            made = [r for r, t in _files(d).items() if before.get(r) != t]
            for rel in made:
                with contextlib.suppress(OSError):
                    (d / rel).unlink()
            _prune_empty(d, made)
            if aside:
                _move(stash, d, aside)
                with contextlib.suppress(OSError):
                    stash.rmdir()
            if terminated and isinstance(err, KeyboardInterrupt):
                signal.signal(signal.SIGTERM, signal.SIG_DFL)
                os.kill(os.getpid(), signal.SIGTERM)
            raise
        finally:
            if previous_handler is not None:
                with contextlib.suppress(ValueError):
                    signal.signal(signal.SIGTERM, previous_handler)
        made = [r for r, t in _files(d).items() if before.get(r) != t]
        files = {k: v for k, v in manifest.items() if v.get("kind") != kind and (d / k).is_file()}
        for rel in made:
            files[rel] = {"kind": kind, "sha256": _sha256(d / rel)}
        _write_manifest(d, files)
        if aside:
            import shutil

            shutil.rmtree(stash, ignore_errors=True)


# ------------------------------------------------------------------------------------------
# files torchikkt made (make-demos overwrites only those)
# ------------------------------------------------------------------------------------------


def _marker(path: Path) -> Path:
    return path.with_name(f".{path.name}.torchikkt.json")


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def mark_made(path: str | os.PathLike[str], by: str) -> None:
    """Record next to ``path`` (a hidden ``.NAME.torchikkt.json``) that torchikkt made it,
    with its SHA-256, so a later run may replace it while it is unchanged."""
    p = Path(path)
    atomic_write_text(_marker(p), json.dumps({"made_by": by, "sha256": _sha256(p)}) + "\n")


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
        ok = isinstance(made, dict) and made.get("sha256") == _sha256(p)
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
