"""An evaluation of a planning problem, and the functions of one.

:class:`Evaluation` holds, for trajectories of some scenes, the cost ``f`` (with its gradient
and Gauss-Newton or exact Hessian in block-banded form, when asked for) and the values (and
window Jacobians) of the constraints, as :meth:`torchikkt.plan.model.Model.evaluate` returns
them. The functions below compute from one what the solvers need: the violation, the
augmented-Lagrangian merit and multiplier estimates, the gradient of the Lagrangian, an
evaluation restricted to some scenes. This module and :mod:`~torchikkt.plan.model` are the
planner's evaluation kernel: the augmented Lagrangian (:mod:`~torchikkt.plan.augmented`), the
polish (:mod:`~torchikkt.plan.polish`) and the convex path (:mod:`~torchikkt.plan.convex`) use
only the public names of the two.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

from ..problem.terms import Term, TermValue
from ..problem.windows import repeat_rows, tile_rows
from .affine import StackedConstraints, term_jacobian
from .banded import BlockBandedMatrix

__all__ = [
    "Evaluation",
    "al_merit",
    "al_multipliers",
    "batch_max",
    "is_affine",
    "lagrangian_gradient",
    "merge_evaluations",
    "select",
    "sub_evaluation",
    "term_jacobian",
    "violation",
    "window_hessian",
]


@dataclass
class Evaluation:
    """Cost and constraints of ``B`` trajectories (those of some scenes of a planning call).

    Attributes:
        f: ``(B,)`` the cost.
        eq: per equality term, its values (and window Jacobian, with derivatives).
        ineq: per inequality term, the same.
        grad_f: ``(B, T, n)`` the cost's gradient over ``x_{1:T}`` (with derivatives).
        hess_f: the cost's Gauss-Newton (or exact) Hessian (with derivatives).
        fused: the stacked affine constraints (the same for every evaluation of a model).
        curv_f: the cost's second-order part ``Σ 2 w φ ∇²φ`` when asked for apart from
            ``hess_f`` (``evaluate(split_curvature=True)``; ``hess_f`` is then the
            Gauss-Newton matrix; ``None`` where it is zero).
    """

    f: torch.Tensor
    eq: list[TermValue]
    ineq: list[TermValue]
    grad_f: torch.Tensor | None = None
    hess_f: BlockBandedMatrix | None = None
    fused: StackedConstraints | None = None
    curv_f: BlockBandedMatrix | None = None

    def gradient(self) -> torch.Tensor:
        """``grad_f`` of an evaluation with derivatives.

        Raises:
            ValueError: for an evaluation without one (a planner bug, not reachable by input:
                every caller asks for derivatives where it reads them).
        """
        if self.grad_f is None:
            raise ValueError("this evaluation has no gradient: evaluate(derivatives=True)")
        return self.grad_f

    def derivatives(self) -> tuple[torch.Tensor, BlockBandedMatrix]:
        """``(grad_f, hess_f)`` of an evaluation with derivatives.

        Raises:
            ValueError: for an evaluation without them (as :meth:`gradient`).
        """
        if self.hess_f is None:
            raise ValueError("this evaluation has no Hessian: evaluate(derivatives=True)")
        return self.gradient(), self.hess_f


def is_affine(term: Term) -> bool:
    """Whether ``term`` declares itself affine (:attr:`~torchikkt.problem.Term.affine`)."""
    return bool(term.affine)


def window_hessian(
    term: Term,
    x: torch.Tensor,
    y: torch.Tensor,
    weights: torch.Tensor,
    keep: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``Σ_i ω_{r,i} ∇² term_i`` per window: ``(B, R, K, n, K, n)`` and the index ``(R, K)``.

    ``keep (R,)`` (bool) restricts it to some of the term's steps (``weights`` are given for
    all of them); the returned blocks and index are those of the kept steps.
    """
    steps, index, tt = term.window_data(x.shape[1] - 1, x.device, x.dtype)
    if keep is not None:
        index, tt, weights = index[keep], tt[keep], weights[:, keep]
    b, r, k1, n = x.shape[0], index.shape[0], index.shape[1], x.shape[2]
    windows = x[:, index].reshape(b * r, k1, n)
    t = tile_rows(tt, b)
    yy = repeat_rows(y, r)
    flat = term.window_hessian(windows, yy, t, weights.reshape(b * r, -1))
    hess = flat.reshape(b, r, k1, n, k1, n)
    return hess, index


def batch_max(values: list[torch.Tensor], b: int, like: torch.Tensor) -> torch.Tensor:
    """Per scene, the largest entry of ``values`` (each ``(B, ...)``); 0 where there is none."""
    parts = [v.reshape(b, -1) for v in values if v.numel() > 0]
    if not parts:
        return like.new_zeros(b)
    return torch.cat(parts, dim=1).amax(dim=1)


def violation(ev: Evaluation) -> torch.Tensor:
    """``max(|h|, max(g, 0))`` per scene, ``(B,)``."""
    b = ev.f.shape[0]
    return batch_max(
        [v.values.abs() for v in ev.eq] + [v.values.clamp(min=0) for v in ev.ineq], b, ev.f
    )


def al_merit(ev: Evaluation, lam_h, lam_g, mu) -> torch.Tensor:
    """The augmented Lagrangian ``L_A`` per scene ``(B,)`` at multipliers ``λ`` and penalty
    ``μ (B,)`` (see :mod:`torchikkt.plan.solver`)."""
    m = mu[:, None, None]
    out = ev.f
    for v, lam in zip(ev.eq, lam_h):
        out = out + (lam * v.values + 0.5 * m * v.values.pow(2)).flatten(1).sum(1)
    for v, lam in zip(ev.ineq, lam_g):
        shifted = (lam + m * v.values).clamp(min=0)
        out = out + ((shifted.pow(2) - lam.pow(2)) / (2.0 * m)).flatten(1).sum(1)
    return out.clone() if out is ev.f else out


def al_multipliers(ev: Evaluation, lam_h, lam_g, mu):
    """First-order multiplier estimates ``λ_h + μ h`` and ``max(0, λ_g + μ g)``."""
    m = mu[:, None, None]
    new_h = [lam + m * v.values for v, lam in zip(ev.eq, lam_h)]
    new_g = [(lam + m * v.values).clamp(min=0) for v, lam in zip(ev.ineq, lam_g)]
    return new_h, new_g


def lagrangian_gradient(ev: Evaluation, nu_h, nu_g) -> torch.Tensor:
    """``∇f + J_hᵀ ν_h + J_gᵀ ν_g`` (the stacked affine terms in one product each)."""
    grad = ev.gradient()
    done: set[int] = set()
    fused = ev.fused
    if fused is not None:
        if fused.eq is not None:
            grad = grad + fused.eq.rmatvec(fused.flat(list(nu_h), fused.eq_pos))
            done.update(fused.eq_pos)
        if fused.ineq is not None:
            grad = grad + fused.ineq.rmatvec(fused.flat(list(nu_g), fused.ineq_pos))
            done.update(len(ev.eq) + i for i in fused.ineq_pos)
    for j, (v, nu) in enumerate(zip(ev.eq + ev.ineq, list(nu_h) + list(nu_g))):
        if j not in done and v.values.shape[1] > 0:
            grad = grad + term_jacobian(v).rmatvec(nu)
    return grad.clone() if grad is ev.grad_f else grad


def select(items, idx):
    """``[t[idx] for t in items]``: per-term tensors of some scenes."""
    return [t[idx] for t in items]


def sub_evaluation(ev: Evaluation, idx) -> Evaluation:
    """The evaluation of the scenes ``idx`` (an index tensor) of ``ev``; shared constant
    Jacobians stay shared."""

    def sub_tv(tv: TermValue) -> TermValue:
        jac = tv.jacobian
        if jac is not None:
            vals = jac.values
            if vals.shape[0] > 0 and vals.stride(0) == 0:  # a shared constant: stay shared
                sel = vals[:1].expand(len(idx), *vals.shape[1:])
            else:
                sel = vals[idx]
            jac = dataclasses.replace(jac, values=sel)
        return TermValue(tv.term, tv.steps, tv.values[idx], jac)

    return Evaluation(
        ev.f[idx],
        [sub_tv(v) for v in ev.eq],
        [sub_tv(v) for v in ev.ineq],
        None if ev.grad_f is None else ev.grad_f[idx],
        None if ev.hess_f is None else ev.hess_f.select(idx),
        ev.fused,
        None if ev.curv_f is None else ev.curv_f.select(idx),
    )


def merge_evaluations(ev_all: Evaluation, new: Evaluation, changed: torch.Tensor) -> Evaluation:
    """``ev_all`` with its scenes ``changed`` (an index tensor) replaced by ``new``, their
    evaluation (with derivatives, as ``ev_all``); constant Jacobians stay shared."""
    if changed.numel() == ev_all.f.numel():
        return new
    (old_grad, old_hess), (new_grad, new_hess) = ev_all.derivatives(), new.derivatives()
    f = ev_all.f.clone()
    f[changed] = new.f
    grad = old_grad.clone()
    grad[changed] = new_grad
    hess = old_hess.clone()
    hess.data[changed] = new_hess.data
    curv = None  # the split second-order part (second_order="auto"), where there is one
    if ev_all.curv_f is not None or new.curv_f is not None:
        if ev_all.curv_f is not None:
            curv = ev_all.curv_f.clone()
        else:
            curv = BlockBandedMatrix(torch.zeros_like(hess.data))
        curv.data[changed] = 0.0 if new.curv_f is None else new.curv_f.data

    def merge(old: TermValue, upd: TermValue) -> TermValue:
        vals = old.values.clone()
        vals[changed] = upd.values
        if is_affine(old.term):  # the same constant Jacobian
            return TermValue(old.term, old.steps, vals, old.jacobian)
        jv = term_jacobian(old).values.clone()
        jv[changed] = term_jacobian(upd).values
        return TermValue(
            old.term, old.steps, vals, dataclasses.replace(term_jacobian(old), values=jv)
        )

    return Evaluation(
        f,
        [merge(o, u) for o, u in zip(ev_all.eq, new.eq)],
        [merge(o, u) for o, u in zip(ev_all.ineq, new.ineq)],
        grad,
        hess,
        ev_all.fused,
        curv,
    )
