"""The planner's module-level caches: bounded, and cleared by one call.

The planner keeps a few small caches of index maps that depend only on the shapes of a
problem (where the window blocks of a term go in a band, where a band's entries go in
LAPACK's storage, the layout of a Gram update): the same few are met again on every solve, so
computing them once saves work on every step. Each holds a bounded number of entries (the
oldest goes first), and :func:`clear_caches` (exported as :func:`torchikkt.plan.clear_caches`)
empties every one of them, e.g. in a long-running process that plans for many different
horizons. What a :class:`~torchikkt.plan.Planner` prepares for a cost and problem is kept on
the planner itself (dropped with it).
"""

from __future__ import annotations

from collections.abc import Callable, Hashable
from typing import Generic, TypeVar

__all__ = ["BoundedCache", "clear_caches", "register_cache"]

V = TypeVar("V")

_CLEARERS: list[Callable[[], None]] = []


def register_cache(clear: Callable[[], None]) -> None:
    """Have :func:`clear_caches` call ``clear`` (e.g. an ``lru_cache``'s ``cache_clear``)."""
    _CLEARERS.append(clear)


def clear_caches() -> None:
    """Empty every module-level cache of the planner (they refill as plans need them)."""
    for clear in _CLEARERS:
        clear()


class BoundedCache(Generic[V]):
    """A dict of at most ``maxsize`` entries; the oldest entry leaves when a new one comes.

    Registered with :func:`clear_caches` on creation.

    Args:
        maxsize: the most entries kept (≥ 1).
    """

    def __init__(self, maxsize: int) -> None:
        self.maxsize = int(maxsize)
        self._data: dict[Hashable, V] = {}
        register_cache(self.clear)

    def get(self, key: Hashable) -> V | None:
        """The entry of ``key``, or ``None``."""
        return self._data.get(key)

    def put(self, key: Hashable, value: V) -> None:
        """Keep ``value`` under ``key`` (dropping the oldest entry when full)."""
        if len(self._data) >= self.maxsize:
            self._data.pop(next(iter(self._data)))
        self._data[key] = value

    def clear(self) -> None:
        """Drop every entry."""
        self._data.clear()

    def __len__(self) -> int:
        return len(self._data)
