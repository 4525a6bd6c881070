"""Safe file writing: files replaced atomically, destinations checked first, folders locked.

* :func:`atomic_write` writes through a hidden temporary sibling and ``os.replace``. The
  temporary file is removed on an exception, on Ctrl-C (SIGINT) and on SIGTERM; one left by
  a process that was killed outright (SIGKILL, power loss) is swept by the next save of the
  same file (:func:`sweep_stale_temporaries`).
* :func:`check_output_dir` / :func:`check_output_file` check a destination *before* the work
  that fills it starts.
* :func:`hold_lock` / :func:`output_lock` keep two runs from writing into one place at once.

The output-folder contract built on these (:func:`torchikkt.io.run_folder`) and the safe
loading of files live in :mod:`torchikkt.io`, which names everything of this module too.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import secrets
import signal
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO

from .errors import OutputPathError

__all__ = [
    "LOCK_NAME",
    "LOCK_SUFFIX",
    "TEMPORARY_NAME",
    "atomic_write",
    "atomic_write_text",
    "check_output_dir",
    "check_output_file",
    "hold_lock",
    "output_lock",
    "pid_alive",
    "sha256_of",
    "sweep_stale_temporaries",
]

_ACTIVE: set[str] = set()
TEMPORARY_NAME = re.compile(r"^\.(?P<name>.+?)\.(?:(?P<pid>\d+)\.)?[0-9a-f]{12}\.tmp$")
"""The name of a temporary sibling: ``.NAME.PID.HEX.tmp`` (older versions wrote
``.NAME.HEX.tmp``)."""
# A temporary file without a pid older than this is taken to be stale.
_STALE_SECONDS = 3600.0


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` runs (this one does; another user's counts as running)."""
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
        m = TEMPORARY_NAME.match(entry)
        if m is None or m.group("name") != base:
            continue
        full = os.path.join(directory, entry)
        if full in _ACTIVE:
            continue
        pid = m.group("pid")
        if pid is not None:
            stale = not pid_alive(int(pid))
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
"""The lock file of an output folder (:func:`output_lock`)."""

LOCK_SUFFIX = ".torchikkt.lock"
"""Lock files of single outputs are ``.NAME.torchikkt.lock`` beside them (:func:`hold_lock`)."""


def _lock_holder(lock: Path) -> int:
    try:
        return int(json.loads(lock.read_text()).get("pid", -1))
    except (OSError, ValueError, AttributeError):
        return -1


@contextlib.contextmanager
def hold_lock(lock: str | os.PathLike[str], what: str, flag: str = "--output") -> Iterator[Path]:
    """Hold the lock file ``lock`` (created exclusively, holding this pid) for a block.

    A lock left by a process that no longer runs is taken over.

    Args:
        lock: the lock file (its folder exists).
        what: what it guards, for the message (``"'runs/x'"``).
        flag: the option that chooses another destination, for the message.

    Raises:
        OutputPathError: another live process holds it (the message names its pid).
    """
    lock = Path(lock)
    info = json.dumps({"pid": os.getpid(), "started": time.time()})
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            pid = _lock_holder(lock)
            if pid > 0 and pid_alive(pid):
                raise OutputPathError(
                    f"another torchikkt run (pid {pid}) is writing into {what}; wait for it "
                    f"to finish or give another {flag} (remove {str(lock)!r} if that process "
                    f"is not torchikkt)"
                ) from None
            with contextlib.suppress(FileNotFoundError):
                lock.unlink()  # stale: its process is gone
            continue
        with os.fdopen(fd, "w") as f:
            f.write(info)
        break
    else:  # pragma: no cover - lost two races in a row
        raise OutputPathError(f"could not lock {what}; try again")
    try:
        yield lock
    finally:
        with contextlib.suppress(FileNotFoundError):
            lock.unlink()


@contextlib.contextmanager
def output_lock(directory: str | os.PathLike[str], flag: str = "--output folder") -> Iterator[Path]:
    """Hold ``DIRECTORY/.torchikkt.lock`` while a run writes into ``directory``.

    A lock left by a process that no longer runs is taken over. A folder created here is
    removed again when the run wrote nothing into it. ``flag``: what names the folder on
    the command line, for the message.

    Raises:
        OutputPathError: another live process holds the folder.
    """
    d = check_output_dir(directory)
    created = not d.exists()
    d.mkdir(parents=True, exist_ok=True)
    try:
        with hold_lock(d / LOCK_NAME, f"{str(d)!r}", flag):
            yield d
    finally:
        if created:  # a failed run leaves no empty folder behind
            with contextlib.suppress(OSError):
                d.rmdir()  # only succeeds when empty


def sha256_of(path: Path) -> str:
    """The SHA-256 of a file's bytes (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
