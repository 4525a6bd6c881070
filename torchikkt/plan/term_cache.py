"""How the evaluation model evaluates one term (:class:`TermCache`), and the offsets of
affine terms that do not read the scene, kept per preparation (:class:`SceneFreeOffsets`).

An affine term's per-scene offset is its value at ``x = 0`` (the model evaluates it on
every planning call). A term that declares :attr:`~torchikkt.problem.Term.scene_free`
gives the same offset for every scene, so :class:`SceneFreeOffsets` evaluates it once and
keeps it while the term's state is unchanged: the tensors among its attributes (equal
entries: compared with copies, since not every in-place write bumps a tensor's
``_version``: a fused optimizer step, a write through ``.data``) and its plain attributes
(equal values). A term whose tensors change between plans (a non-learnable ``Linear.c``
written in place or assigned, a parameter an optimizer step updated) is evaluated again,
and so is, on every call, a term whose attributes nest deeper than :data:`DEPTH`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import torch

from ..problem.terms import Term, TermValue
from ..problem.windows import WindowJacobian
from .affine import AffineJacobian
from .evaluation import is_affine

__all__ = ["SceneFreeOffsets", "TermCache", "term_state"]

_PLAIN = frozenset({bool, int, float, str, type(None)})
DEPTH = 4
"""How deep :func:`term_state` follows attributes (nested terms, containers)."""


def term_state(term: Term) -> tuple[list[torch.Tensor], list[Any]] | None:
    """The tensors among ``term``'s attributes and its plain attribute values, in order
    (``None`` where an object or a container lies deeper than :data:`DEPTH`: a state not
    followed to its end).

    Follows lists, tuples, dicts and objects with attributes (a wrapped term) up to
    :data:`DEPTH` levels, and takes a module's parameters and buffers (and its attributes
    not named ``_*``); the plain values
    are numbers, strings, ``None`` and numpy arrays' bytes (with the attributes' names,
    so a value moved between attributes differs). Attributes named ``*_cache`` (the memos of
    :meth:`~torchikkt.problem.Term.steps` and :meth:`~torchikkt.problem.Term.window_data`)
    are not state.
    """
    tensors: list[torch.Tensor] = []
    plain: list[Any] = []
    seen: set[int] = set()
    deep = False

    def visit(v: Any, depth: int) -> None:
        nonlocal deep
        kind = type(v)
        if kind in _PLAIN:
            plain.append(v)
        elif kind is torch.Tensor or isinstance(v, torch.Tensor):
            tensors.append(v)
        elif isinstance(v, np.ndarray):  # (no version: its values)
            plain.append((v.shape, v.dtype.str, v.tobytes()))
        elif id(v) in seen:
            plain.append(type(v))
        elif depth >= DEPTH and isinstance(v, (torch.nn.Module, list, tuple, dict)):
            deep = True  # (not followed: its state unknown)
        elif depth >= DEPTH and hasattr(v, "__dict__"):
            deep = True
        elif isinstance(v, torch.nn.Module):
            seen.add(id(v))
            plain.append(kind)
            tensors.extend(v.parameters())
            tensors.extend(v.buffers())
            for key, item in vars(v).items():  # (a term module's own attributes, a plain c)
                if not key.startswith("_"):  # (the module's internals: its tensors above)
                    plain.append(key)
                    visit(item, depth + 1)
        elif isinstance(v, (list, tuple)):
            plain.append(len(v))
            for item in v:
                visit(item, depth + 1)
        elif isinstance(v, dict):
            for key, item in v.items():
                plain.append(key)
                visit(item, depth + 1)
        elif hasattr(v, "__dict__"):
            seen.add(id(v))
            plain.append(kind)
            for key, item in vars(v).items():
                if not key.endswith("_cache"):  # (Term's memos of its steps and windows)
                    plain.append(key)
                    visit(item, depth + 1)
        else:
            plain.append(type(v))

    visit(term, 0)
    return None if deep else (tensors, plain)


class SceneFreeOffsets:
    """Per scene-free affine term, its offset ``(1, R, m)`` and the state it was made from
    (copies of its tensors, its plain values)."""

    def __init__(self) -> None:
        self._kept: dict[int, tuple[Term, list[torch.Tensor], list[Any], torch.Tensor]] = {}

    def offset(self, term: Term, zero: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """``term``'s values at ``zero (B, T+1, n)`` for the scenes ``y (B, p)``, in
        ``zero``'s dtype: of a scene-free term the kept ``(1, R, m)`` offset expanded over
        the scenes (made again where the term's state changed), of any other term
        evaluated."""
        free = getattr(term, "scene_free", False) and not term.scene_slices()
        state = term_state(term) if free else None  # (a y_slice set since: it reads y)
        if state is None or zero.shape[0] == 0:
            return term.evaluate(zero, y, jacobian=False).values.to(zero)
        tensors, plain = state
        got = self._kept.get(id(term))
        if got is None or got[0] is not term or got[2] != plain or not _same(got[1], tensors):
            one = term.evaluate(zero[:1], y[:1], jacobian=False).values.to(zero)
            got = (term, [t.detach().clone() for t in tensors], plain, one)
            self._kept[id(term)] = got
        out = got[3]
        return out.expand(y.shape[0], *out.shape[1:])


def _same(kept: list[torch.Tensor], now: list[torch.Tensor]) -> bool:
    """Whether the tensors ``now`` have the entries of the copies ``kept`` (and their
    shapes, dtypes and devices)."""
    return len(kept) == len(now) and all(
        a.shape == b.shape and a.dtype == b.dtype and a.device == b.device
        and torch.equal(a, b.detach())
        for a, b in zip(kept, now)
    )  # fmt: skip


class TermCache:
    """Evaluates one term; affine terms reuse their constant Jacobian and per-scene offset
    (that of a scene-free term kept by the preparation: :mod:`~torchikkt.plan.offsets`)."""

    def __init__(
        self,
        term: Term,
        x: torch.Tensor,
        y: torch.Tensor,
        affine: AffineJacobian | None = None,
        zero: torch.Tensor | None = None,
        kept: SceneFreeOffsets | None = None,
    ) -> None:
        self.term = term
        self.linear = is_affine(term)
        self.y = y
        if self.linear:
            if affine is None:
                affine = AffineJacobian(term, torch.zeros_like(x[:1]), y[:1])
            self.steps = affine.steps
            self.jac = affine.jac
            self.index = affine.index
            self.horizon = affine.horizon
            # the value at x = 0, (B_all, R, m) (``zero``: zeros like ``x``, shared by terms;
            # ``kept``: the preparation's offsets of scene-free terms)
            zero = torch.zeros_like(x) if zero is None else zero
            kept = SceneFreeOffsets() if kept is None else kept
            self.offset = kept.offset(term, zero, y)

    def evaluate(self, x: torch.Tensor, scenes: torch.Tensor, jacobian: bool) -> TermValue:
        if not self.linear:
            tv = self.term.evaluate(x, self.y[scenes], jacobian=jacobian)
            jac = tv.jacobian
            if tv.values.dtype != x.dtype or (jac is not None and jac.values.dtype != x.dtype):
                # a user function (or an analytic Jacobian) promoted the dtype
                if jac is not None:
                    jac = dataclasses.replace(jac, values=jac.values.to(x.dtype))
                tv = TermValue(tv.term, tv.steps, tv.values.to(x.dtype), jac)
            return tv
        b = x.shape[0]
        if self.jac.shape[1] == 0:
            values = self.offset[scenes]
        else:
            values = torch.einsum("rmkn,brkn->brm", self.jac[0], x[:, self.index])
            values = values + self.offset[scenes]
        jac = None
        if jacobian:
            jac = WindowJacobian(self.jac.expand(b, *self.jac.shape[1:]), self.index, self.horizon)
        return TermValue(self.term, self.steps, values, jac)
