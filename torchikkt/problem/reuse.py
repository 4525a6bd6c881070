"""A scope inside which terms may reuse what they computed for identical inputs.

A planner evaluates the same term several times on the same windows: its values and
Jacobian, then its window Hessian, at one trajectory. Terms with an expensive shared
part (the forward kinematics of robot terms) keep the last one they computed and reuse
it for equal inputs, but only inside an :func:`evaluation_scope` and for inputs and
results outside autograd (no tensor that requires grad): the scope promises that nothing
the term reads besides its inputs (a robot's or an object's geometry) changes while it
is open. Each scope opened anew starts empty.

It also holds the package's module-level caches of constant tensors (gather indices, the
kinematic plans of robot links): each is a :class:`BoundedCache` (least recently used,
at most ``maxsize`` entries) or a :class:`PerObjectCache` (one bounded cache per live
object, dropped with it), and :func:`clear_caches` empties them all (e.g. to free memory
on a device, or after changing a robot's geometry in place).
"""

from __future__ import annotations

import itertools
import weakref
from collections import OrderedDict
from collections.abc import Hashable, Iterator
from contextlib import contextmanager

import torch
from torch.func import debug_unwrap

_tokens = itertools.count(1)
_current: list[int] = []


@contextmanager
def evaluation_scope() -> Iterator[int]:
    """Open a reuse scope (nested scopes share the outermost one's token)."""
    _current.append(_current[0] if _current else next(_tokens))
    try:
        yield _current[-1]
    finally:
        _current.pop()


def made_in_transform(*tensors: torch.Tensor | None) -> bool:
    """Whether any of ``tensors`` was made inside a ``torch.func`` transform.

    A tensor created inside ``vmap`` / ``jacfwd`` / ``hessian`` (even a constant such as
    ``torch.arange``) belongs to that transform's level; kept in a cache and used again
    after the transform ended, it fails with a functorch internal assert. So every cache of
    tensors in torchikkt stores only what this says was made outside any transform; inside
    one the constants are made anew per call (and cached by the next call outside).

    Uses the public :func:`torch.func.debug_unwrap` only to ask (it returns a plain tensor
    itself); the unwrapped tensor is never used.
    """
    return any(t is not None and debug_unwrap(t, recurse=False) is not t for t in tensors)


def scope_token() -> int | None:
    """The open scope's token, or None where no scope is open."""
    return _current[-1] if _current else None


def _tracked(keys: tuple[torch.Tensor, ...]) -> bool:
    return any(k.requires_grad for k in keys)


def _version(t: torch.Tensor) -> int | None:
    """``t``'s version counter (bumped by every in-place write to it or a view of it), or
    None where it has none (inference tensors)."""
    try:
        return int(t._version)
    except RuntimeError:
        return None


class LastInputMemo:
    """The result for the last inputs seen inside the current scope.

    Key tensors that require grad are never matched nor stored; a caller stores only results
    that do not require grad (so a reused result carries no autograd graph).
    ``get(key_tensors)`` returns the stored result when the scope is the same and every key
    tensor equals (shape, dtype, device and values) the stored one; ``rows`` finds the rows
    of 2-d key tensors among the stored rows (fewer of them: a subset); ``put`` stores a
    result with its key tensors. The keys are kept by reference with their version counters
    (no copy): a key written in place since (its version moved) no longer matches. Tensors
    without a version counter (inference tensors) are copied.
    """

    def __init__(self) -> None:
        self._token: int | None = None
        self._keys: tuple[torch.Tensor, ...] = ()
        self._versions: tuple[int | None, ...] = ()  # None: a private copy
        self._value: object = None

    def _stored(self, keys: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, ...] | None:
        """The stored keys if the scope is the same, ``keys`` fit them and no stored key was
        written since; else None."""
        token = scope_token()
        if token is None or token != self._token or len(keys) != len(self._keys):
            return None
        if _tracked(keys):
            return None
        for k, v in zip(self._keys, self._versions):
            if v is not None and _version(k) != v:
                self._token = None  # written in place: the stored result no longer applies
                return None
        return self._keys

    def get(self, keys: tuple[torch.Tensor, ...]) -> object | None:
        stored = self._stored(keys)
        if stored is None:
            return None
        for a, b in zip(keys, stored):
            if a is b:
                continue
            if a.shape != b.shape or a.dtype != b.dtype or a.device != b.device:
                return None
            if not torch.equal(a, b):
                return None
        return self._value

    def rows(self, keys: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, object] | None:
        """``(index (M,), value)`` where every row of the key tensors ``(M, …)`` equals row
        ``index[i]`` of the stored ones ``(N, …)``, ``M < N`` (a subset of the stored
        windows, e.g. the scenes still iterating), else None."""
        stored = self._stored(keys)
        if stored is None:
            return None
        match: torch.Tensor | None = None
        for a, b in zip(keys, stored):
            if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1]:
                return None
            if a.shape[0] >= b.shape[0]:  # as many rows or more: not a subset (get's case)
                return None
            if a.dtype != b.dtype or a.device != b.device:
                return None
            eq = (a[:, None, :] == b[None, :, :]).all(-1)  # (M, N)
            match = eq if match is None else match & eq
        if match is None or match.shape[1] == 0 or not bool(match.any(1).all()):
            return None
        return match.to(torch.int8).argmax(1), self._value

    def put(self, keys: tuple[torch.Tensor, ...], value: object) -> None:
        token = scope_token()
        if token is None or _tracked(keys):
            return
        versions = tuple(_version(k) for k in keys)
        if any(v is None for v in versions):  # no version counter: keep private copies
            keys = tuple(k.clone() for k in keys)
            versions = tuple(None for _ in keys)
        self._token = token
        self._keys = keys
        self._versions = versions
        self._value = value


class BoundedCache:
    """A least-recently-used map with at most ``maxsize`` entries.

    Args:
        maxsize: the most entries kept; adding one more drops the least recently used.
    """

    def __init__(self, maxsize: int) -> None:
        if maxsize < 1:
            raise ValueError(f"maxsize must be at least 1, got {maxsize}")
        self.maxsize = maxsize
        self._data: OrderedDict[Hashable, object] = OrderedDict()

    def get(self, key: Hashable) -> object | None:
        """The value stored under ``key`` (now the most recently used), or None."""
        got = self._data.get(key)
        if got is not None:
            self._data.move_to_end(key)
        return got

    def put(self, key: Hashable, value: object) -> None:
        """Store ``value`` under ``key``, dropping the least recently used beyond ``maxsize``."""
        self._data[key] = value
        self._data.move_to_end(key)
        while len(self._data) > self.maxsize:
            self._data.popitem(last=False)

    def clear(self) -> None:
        """Drop every entry."""
        self._data.clear()

    def __len__(self) -> int:
        return len(self._data)


class PerObjectCache:
    """One :class:`BoundedCache` per live object (weakly keyed: an object's entries go
    with it), e.g. per :class:`~torchikkt.robot.Robot`.

    Args:
        maxsize: the most entries kept per object.
    """

    def __init__(self, maxsize: int) -> None:
        self.maxsize = maxsize
        self._per: weakref.WeakKeyDictionary[object, BoundedCache] = weakref.WeakKeyDictionary()

    def of(self, owner: object) -> BoundedCache:
        """The cache of ``owner`` (made empty on first use)."""
        got = self._per.get(owner)
        if got is None:
            got = self._per[owner] = BoundedCache(self.maxsize)
        return got

    def clear(self) -> None:
        """Drop the entries of every object."""
        self._per.clear()

    def __len__(self) -> int:
        return sum(len(c) for c in self._per.values())


_CACHES: list[BoundedCache | PerObjectCache] = []


def module_cache(cache: BoundedCache | PerObjectCache) -> BoundedCache | PerObjectCache:
    """Register ``cache`` as a module-level cache (so :func:`clear_caches` empties it)."""
    _CACHES.append(cache)
    return cache


def clear_caches() -> None:
    """Empty every module-level cache of torchikkt (their contents are rebuilt on demand).

    Caches held by objects (a term's resolved steps, a robot's link constants, a
    :class:`~torchikkt.kkt.KKTLoss`'s active sets) go with their objects.
    """
    for cache in _CACHES:
        cache.clear()
