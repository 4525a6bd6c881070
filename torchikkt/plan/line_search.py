"""The inner loop's line search: backtracking on the augmented-Lagrangian merit.

:class:`LineSearch` tries, for the running scenes of one step of the augmented-Lagrangian
inner loop (:mod:`torchikkt.plan.augmented`), the full step first, then ``line_search.trials``
shorter step sizes per round in one evaluation, and keeps per scene the largest that passes
the Armijo test; the full steps are evaluated with derivatives (for residual costs), the
shorter ones values-only. :class:`SceneSubset` is the indexing of some scenes of a batch
that the inner loop and the line search share.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .evaluation import Evaluation, al_merit, select, sub_evaluation
from .model import Model
from .options import PlanOptions

__all__ = ["LineSearch", "SceneSubset", "SearchResult"]


class SceneSubset:
    """Some of the scenes of a batch: their indices, or all of them (then nothing is indexed).

    Nested subsets (:meth:`sub`) keep the indices into the outermost batch.
    """

    __slots__ = ("all", "idx", "size")

    def __init__(self, idx: torch.Tensor | None, size: int) -> None:
        self.idx = idx
        self.all = idx is None
        self.size = size

    @classmethod
    def of(cls, mask: torch.Tensor) -> SceneSubset:
        """The scenes where ``mask (B,)`` holds."""
        if bool(mask.all()):
            return cls(None, mask.numel())
        idx = torch.nonzero(mask).flatten()
        return cls(idx, idx.numel())

    @property
    def empty(self) -> bool:
        return self.size == 0

    def index_all(self) -> torch.Tensor:
        """The indices of these scenes (also where they are all of them)."""
        return torch.arange(self.size) if self.idx is None else self.idx

    def take(self, t: torch.Tensor) -> torch.Tensor:
        """``t`` of these scenes (``t`` itself, not a copy, when they are all)."""
        return t if self.idx is None else t[self.idx]

    def take_all(self, items: list[torch.Tensor]) -> list[torch.Tensor]:
        return items if self.idx is None else select(items, self.idx)

    def eval(self, ev: Evaluation) -> Evaluation:
        return ev if self.idx is None else sub_evaluation(ev, self.idx)

    def index(self, mask: torch.Tensor) -> torch.Tensor:
        """Outer indices of the scenes of this subset where ``mask`` (over the subset) holds."""
        inner = torch.nonzero(mask).flatten()
        return inner if self.idx is None else self.idx[inner]

    def sub(self, keep: torch.Tensor) -> SceneSubset:
        """The subset of these scenes at positions ``keep``."""
        return SceneSubset(keep if self.idx is None else self.idx[keep], keep.numel())

    def put(self, dst: torch.Tensor, src: torch.Tensor) -> None:
        if self.idx is None:
            dst.copy_(src)
        else:
            dst[self.idx] = src

    def add(self, dst: torch.Tensor, value) -> None:
        if self.idx is None:
            dst += value
        else:
            dst[self.idx] += value


class SearchResult(NamedTuple):
    """What :meth:`LineSearch.search` found, per running scene ``(C,)``.

    Attributes:
        tiny: the step's decrease is below rounding.
        alpha: the step sizes (of the accepted steps; of the next try elsewhere).
        accepted: a step size passed.
        merit: the merits at the accepted points (the old ones elsewhere).
        full_ev: the evaluation with derivatives of some full steps (``None``: none).
        first: per scene its row in ``full_ev`` where it took that full step, else ``-1``.
    """

    tiny: torch.Tensor
    alpha: torch.Tensor
    accepted: torch.Tensor
    merit: torch.Tensor
    full_ev: Evaluation | None
    first: torch.Tensor


class LineSearch:
    """The backtracking line search of one planning call.

    Args:
        model: the evaluation model of the call's scenes.
        opts: the options (``armijo``, ``backtrack``, ``max_backtracks``, ``line_search``).
    """

    def __init__(self, model: Model, opts: PlanOptions) -> None:
        self.model = model
        self.opts = opts

    def search(self, x, scenes, m0, grad, step, solved, al, ekw) -> SearchResult:
        """Backtracking on the AL merit from the iterates ``x (C, T+1, n)`` of the scenes
        ``scenes (C,)`` (merits ``m0``) along ``step``; ``al``: their ``(λ_h, λ_g, μ)``.

        The full steps are tried first, with derivatives where those cost little more than
        values (every term affine: constant Hessians; residual costs: the Gauss-Newton parts
        come with the Jacobians the constraints need anyway), so a scene that takes its full
        step (about four steps in five on the FK rows) needs no re-evaluation. The scenes
        that backtrack then try ``line_search.trials`` step sizes ``α, α β, α β², …`` per
        round in one evaluation (values only) and take the largest that passes: the step
        sizes and the steps sequential backtracking would take, at a fraction of its
        evaluation calls (each call's cost hardly depends on its size here).
        """
        opts, model = self.opts, self.model
        lh, lg, m_c = al
        dd = (grad * step).flatten(1).sum(1)
        tiny = (-dd <= opts.line_search.tiny_decrease * (1.0 + m0.abs())) & solved
        alpha = torch.ones_like(m0)
        search = solved & (dd < 0) & ~tiny
        if not bool(search.any()):
            none = torch.full_like(dd, -1, dtype=torch.long)
            return SearchResult(tiny, alpha, torch.zeros_like(solved), m0.clone(), None, none)
        # derivatives at the full steps: free where every term is affine (constant Hessian),
        # cheap for residual costs; general costs take them only where a step was accepted
        with_derivatives = model.affine or model.residual
        ls = SceneSubset.of(search)
        xt = ls.take(x).clone()
        xt[:, 1:] += ls.take(step)  # α = 1 (the same arithmetic as the accepted point)
        evt = model.evaluate(xt, ls.take(scenes), derivatives=with_derivatives, **ekw)
        full_ev = evt if with_derivatives else None
        mt = al_merit(evt, ls.take_all(lh), ls.take_all(lg), ls.take(m_c))
        good = self.armijo(mt, ls.take(m0), ls.take(alpha), ls.take(dd))
        if ls.all and bool(good.all()):  # every scene takes its full step: no backtracking
            first = torch.arange(good.numel(), device=good.device)
            return SearchResult(tiny, alpha, good, mt, full_ev, first)
        accepted = torch.zeros_like(solved)
        new_merit = m0.clone()
        first = torch.full_like(dd, -1, dtype=torch.long)
        gi = ls.index(good)
        accepted[gi] = True
        new_merit[gi] = mt[good]
        first[gi] = torch.nonzero(good).flatten()
        alpha[ls.index(~good)] *= opts.backtrack
        self._backtrack(x, scenes, m0, dd, step, search, al, ekw, (alpha, accepted, new_merit))
        return SearchResult(tiny, alpha, accepted, new_merit, full_ev, first)

    def _backtrack(self, x, scenes, m0, dd, step, search, al, ekw, out) -> None:
        """The rounds of shorter step sizes for the scenes ``search`` whose full step failed;
        ``out``: ``(alpha, accepted, merit)``, updated in place."""
        opts, model = self.opts, self.model
        lh, lg, m_c = al
        alpha, accepted, new_merit = out
        tried = 1
        width = opts.line_search.trials
        while tried < opts.max_backtracks:
            ls = SceneSubset.of(search & ~accepted)
            if ls.empty:
                break
            k = min(width, opts.max_backtracks - tried)
            tried += k
            a0 = ls.take(alpha)
            sizes = a0[None, :] * opts.backtrack ** torch.arange(k, dtype=a0.dtype)[:, None]
            xb, stb = ls.take(x), ls.take(step)
            xt = xb.repeat(k, 1, 1)
            xt[:, 1:] += sizes.reshape(-1)[:, None, None] * stb.repeat(k, 1, 1)
            sc = scenes[ls.index_all()]
            evt = model.evaluate(xt, sc.repeat(k), derivatives=False, **ekw)
            lam_h = [v.repeat(k, 1, 1) for v in ls.take_all(lh)]
            lam_g = [v.repeat(k, 1, 1) for v in ls.take_all(lg)]
            mt = al_merit(evt, lam_h, lam_g, ls.take(m_c).repeat(k)).reshape(k, -1)
            ok = self.armijo(mt, ls.take(m0)[None], sizes, ls.take(dd)[None])
            # the largest passing step size per scene (sequential backtracking's choice)
            hit = ok.any(0)
            j = torch.where(hit, ok.to(torch.int8).argmax(0), k - 1)
            cols = torch.arange(j.numel())
            pick = torch.where(hit, sizes[j, cols], sizes[k - 1] * opts.backtrack)
            alpha[ls.index_all()] = pick
            gi = ls.index(hit)
            accepted[gi] = True
            new_merit[gi] = mt[j, cols][hit]

    def armijo(self, mt, m0, alpha, dd) -> torch.Tensor:
        """Where trial merits ``mt`` pass the Armijo test from ``m0`` at step sizes ``alpha``
        (slope ``dd``; up to ``line_search.merit_slack`` of rounding)."""
        slack = self.opts.line_search.merit_slack * (1.0 + m0.abs())
        return torch.isfinite(mt) & (mt <= m0 + self.opts.armijo * alpha * dd + slack)
