"""What a planner's preparation was built from, to tell when :func:`~torchikkt.plan.plan` may
reuse an earlier one.

:func:`~torchikkt.plan.plan` keeps the planners of its last calls in a bounded cache
(:data:`~torchikkt.plan.solver.PLANNERS`) and reuses one only for the same cost and problem
objects whose :class:`StructureKey` is unchanged: the same terms in the same lists, each
with the same type and the same attributes (plain values and numpy arrays by value, a
wrapped term as a term, other objects by identity), and the tensors of the affine terms
equal to what they were (compared entry by entry: an affine term's Jacobian, which the
planner prepares once, is a function of them).
Everything a :class:`~torchikkt.plan.Planner` prepares (the affine Jacobians, the band
structure, the constant matrices and the convex path's factor) is a function of those, so a
reused planner plans exactly as a fresh one; the cost's weights and the affine terms'
learnable parameters are checked again by the planner itself
(:meth:`~torchikkt.plan.model.Preparation.matches`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ..problem.problem import Problem
from ..problem.terms import Term
from .evaluation import is_affine

__all__ = ["StructureKey", "structure_key"]

_SIMPLE = frozenset({bool, int, float, str, bytes, type(None)})
_CONTAINERS = frozenset({list, tuple, dict, set, frozenset})
_DEPTH = 3  # nested containers beyond this are compared by identity


class StructureKey:
    """The structure of a (cost, problem): plain values, objects compared by identity (held,
    so their ids cannot be reused) and the tensors of affine terms with their contents."""

    __slots__ = ("contents", "objects", "seen", "values")

    def __init__(self) -> None:
        self.values: list[Any] = []
        self.objects: list[object] = []
        self.contents: list[torch.Tensor] = []
        self.seen: set[int] = set()

    def same(self, now: StructureKey) -> bool:
        """Whether ``now`` (a key of the present state) describes the same structure: the
        same plain values and objects, and the affine terms' tensors unchanged since this key
        was made (also where they were written in place)."""
        return (
            self.values == now.values
            and len(self.objects) == len(now.objects)
            and all(a is b for a, b in zip(self.objects, now.objects))
            and all(torch.equal(a, b) for a, b in zip(self.contents, now.contents))
        )

    def keep(self) -> StructureKey:
        """This key with copies of the affine terms' tensors (what :meth:`same` compares the
        present ones with)."""
        self.contents = [t.detach().clone() for t in self.contents]
        return self

    def add(self, value: Any, affine: bool, depth: int = 0) -> None:
        """One attribute value: its content where it is plain data, else its identity (and,
        in an affine term, a tensor's or a module's tensors' entries)."""
        kind = type(value)
        if kind in _SIMPLE:
            self.values.append(value)
        elif isinstance(value, np.ndarray):  # (no version to go by: its entries)
            self.values.append((kind, value.shape, value.dtype.str, value.tobytes()))
        elif kind in _CONTAINERS and depth < _DEPTH:
            self.values.append((kind, len(value)))
            if kind is dict:
                for k, v in value.items():
                    self.values.append(k)
                    self.add(v, affine, depth + 1)
            else:
                items = value if kind in (list, tuple) else sorted(value, key=repr)
                for item in items:
                    self.add(item, affine, depth + 1)
        elif isinstance(value, Term):  # a term (the problem's, one Scaled wraps): its own
            self.add_object(value, affine or is_affine(value))
        else:
            self.objects.append(value)
            self.values.append(kind)
            if affine and isinstance(value, torch.Tensor):
                self.contents.append(value.detach())
            elif affine and isinstance(value, torch.nn.Module):
                self.contents.extend(t.detach() for t in value.state_dict(keep_vars=True).values())

    def add_object(self, obj: Any, affine: bool = False) -> None:
        """An object (a term, the problem, the cost; each once): its identity, type and
        attributes, but not the caches it keeps for itself (``_``-named dicts, e.g. a term's
        resolved steps) nor a module's internals (a term module's tensors where it is
        ``affine``; the cost's weights are the planner's to check)."""
        if id(obj) in self.seen:
            return
        self.seen.add(id(obj))
        self.objects.append(obj)
        self.values.append(type(obj))
        module = isinstance(obj, torch.nn.Module)
        for name, value in getattr(obj, "__dict__", {}).items():
            if name[0] == "_" and (module or isinstance(value, dict)):
                continue
            self.values.append(name)
            self.add(value, affine)
        if module and affine:
            self.contents.extend(t.detach() for t in obj.state_dict(keep_vars=True).values())


def structure_key(cost: Any, problem: Problem) -> StructureKey:
    """The :class:`StructureKey` of ``(cost, problem)`` now (:meth:`StructureKey.keep` makes
    the one to keep)."""
    key = StructureKey()
    key.add_object(problem)
    for term in problem.terms:
        key.add_object(term, is_affine(term))
    key.add_object(cost)
    for term in getattr(cost, "features", ()):
        key.add_object(term, is_affine(term))
    return key
