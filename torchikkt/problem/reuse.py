"""A scope inside which terms may reuse what they computed for identical inputs.

A planner evaluates the same term several times on the same windows: its values and
Jacobian, then its window Hessian, at one trajectory. Terms with an expensive shared
part (the forward kinematics of robot terms) keep the last one they computed and reuse
it for equal inputs, but only inside an :func:`evaluation_scope` and for inputs and
results outside autograd (no tensor that requires grad): the scope promises that nothing
the term reads besides its inputs (a robot's or an object's geometry) changes while it
is open. Each scope opened anew starts empty.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager, nullcontext

import torch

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


def plain_tensors() -> AbstractContextManager:
    """A context in which new tensors are plain, not wrapped by an enclosing ``torch.func``
    transform: for constants that are cached and used again outside of it (a tensor created
    inside ``vmap`` / ``jacfwd`` belongs to that transform's level, and using it after the
    transform ended fails with a functorch internal assert)."""
    disable = getattr(torch._C, "_DisableFuncTorch", None)
    return nullcontext() if disable is None else disable()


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
