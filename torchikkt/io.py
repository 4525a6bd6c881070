"""Safe file writing: results and user data are replaced atomically, never half-written."""

from __future__ import annotations

import os
import secrets
from collections.abc import Callable
from typing import IO


def atomic_write(path: str | os.PathLike[str], write: Callable[[IO[bytes]], object]) -> None:
    """Write ``path`` through a temporary file in the same directory, then ``os.replace``.

    A failure (or interrupt) while ``write`` runs leaves any existing file untouched.

    Args:
        path: destination; used exactly as given.
        write: called with a binary file object; its return value is ignored.

    Raises:
        FileNotFoundError: the directory of ``path`` does not exist.
    """
    target = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(target))
    if not os.path.isdir(directory):
        raise FileNotFoundError(
            f"cannot write {target!r}: directory {directory!r} does not exist; create it first"
        )
    tmp = os.path.join(directory, f".{os.path.basename(target)}.{secrets.token_hex(6)}.tmp")
    # 0o666 filtered by the umask: the permissions a plain open() would give.
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """:func:`atomic_write` for a UTF-8 text."""
    atomic_write(path, lambda f: f.write(text.encode("utf-8")))
