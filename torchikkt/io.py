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
    except (RuntimeError, EOFError, OSError, ValueError) as err:
        raise SchemaError(
            f"{path}: not a readable {what} ({type(err).__name__}: {err}); it is truncated or "
            f"of another kind"
        ) from None
