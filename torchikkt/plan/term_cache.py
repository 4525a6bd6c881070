"""How the evaluation model evaluates one term (:class:`TermCache`), and the offsets of
affine terms that do not read the scene, kept per preparation (:class:`SceneFreeOffsets`).

An affine term's per-scene offset is its value at ``x = 0`` (the model evaluates it on
every planning call). A term that declares :attr:`~torchikkt.problem.Term.scene_free`
gives the same offset for every scene, so :class:`SceneFreeOffsets` evaluates it once and
keeps it while the term's state is unchanged, by the rule :func:`~torchikkt.plan.plan` reuses
a planner by (:class:`~torchikkt.plan.structure_key.StructureKey` of the term as an affine
one): its plain attributes by value, the terms it wraps as terms, and its tensors by their
entries (compared with copies, since not every in-place write bumps a tensor's
``_version``: a fused optimizer step, a write through ``.data``). A term whose tensors
change between plans (a non-learnable ``Linear.c`` written in place or assigned, a
parameter an optimizer step updated) is evaluated again.
"""

from __future__ import annotations

import dataclasses

import torch

from ..problem.terms import Term, TermValue
from ..problem.windows import WindowJacobian
from .affine import AffineJacobian
from .evaluation import is_affine
from .structure_key import StructureKey

__all__ = ["SceneFreeOffsets", "TermCache"]


class SceneFreeOffsets:
    """Per scene-free affine term, its offset ``(1, R, m)`` and the term's
    :class:`~torchikkt.plan.structure_key.StructureKey` it was made from (with copies of
    its tensors)."""

    def __init__(self) -> None:
        self._kept: dict[int, tuple[StructureKey, torch.Tensor]] = {}

    def offset(self, term: Term, zero: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """``term``'s values at ``zero (B, T+1, n)`` for the scenes ``y (B, p)``, in
        ``zero``'s dtype: of a scene-free term the kept ``(1, R, m)`` offset expanded over
        the scenes (made again where the term's state changed), of any other term
        evaluated."""
        free = getattr(term, "scene_free", False) and not term.scene_slices()
        if not free or zero.shape[0] == 0:  # (a y_slice set since it was made: it reads y)
            return term.evaluate(zero, y, jacobian=False).values.to(zero)
        now = StructureKey()
        now.add_object(term, affine=True)  # (its tensors by their entries)
        got = self._kept.get(id(term))
        if got is None or not got[0].same(now):
            one = term.evaluate(zero[:1], y[:1], jacobian=False).values.to(zero)
            got = (now.keep(), one)
            self._kept[id(term)] = got
        out = got[1]
        return out.expand(y.shape[0], *out.shape[1:])


class TermCache:
    """Evaluates one term; affine terms reuse their constant Jacobian and per-scene offset
    (that of a scene-free term kept by the preparation: :class:`SceneFreeOffsets`)."""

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
