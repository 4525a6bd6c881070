"""Plans of a flat cost that stop making progress: the early stop and its message.

A plan of a degenerate (nearly flat) cost wanders along directions the cost barely curves:
its stationarity jumps up and down and may never reach the tolerance (issue 24: 12 of 16
plans of such a learned cost ran ~1030 steps to ``max_iterations``). :func:`slow_scenes`
marks the scenes that went ``stall_outer * max_inner`` steps (300 by default) without
halving their stationarity or their violation; of those, the ones whose cost is flat at
their iterate -- its smallest diagonal curvature below :data:`FLAT_CURVATURE` of its
largest -- stop ``"stalled"`` with :func:`stall_message`'s advice. Scenes of costs that are not
flat go on as before (a hard but well-posed plan may need more steps).

Most such plans need not wait that long: :func:`stop_flat` checks every scene once, at the
end of the first outer iteration after :data:`EARLY_STEPS` steps that did not converge it.
Where the cost's diagonal curvature is flat (the cheap screen above) and its Hessian is
singular on the directions the constraints leave free as well (:func:`free_curvature`:
the smallest eigenvalue of ``H + ρ Jᵀ J`` over the equalities and active inequalities, ``ρ``
large, relative to the largest diagonal entry of ``H``), the plan is not determined by its
cost and stops ``"stalled"`` there, with the same advice (the issue-24 scene: 35 steps
instead of 585). A cost that is flat only where the constraints pin the trajectory (a
held state, a contact) passes the second test and goes on.
"""

from __future__ import annotations

from typing import Any

import torch

from .affine import term_jacobian
from .evaluation import Evaluation, sub_evaluation
from .model import Model
from .options import PlanOptions

__all__ = [
    "EARLY_STEPS",
    "FLAT_CURVATURE",
    "curvature_spread",
    "free_curvature",
    "slow_scenes",
    "stall_message",
    "statuses",
    "stop_flat",
    "stop_slow",
]

EARLY_STEPS = 20
"""A scene that has not converged after this many steps is checked once for a flat cost
(:func:`stop_flat`)."""
PENALTY = 1e4
"""``ρ`` of :func:`free_curvature` over the ratio of the largest diagonal entry of the cost's
Hessian to the largest squared norm of a constraint row: the constrained directions then
curve at least ``PENALTY`` times the cost's scale (rounding error of the eigenvalues:
about ``1e-16 PENALTY``, far below :data:`FLAT_CURVATURE`)."""
ACTIVE = 1e-6
"""An inequality row pins the trajectory in :func:`free_curvature` where its value is above
``-ACTIVE`` or its multiplier is positive."""

FLAT_CURVATURE = 1e-8
"""A cost whose smallest diagonal curvature over the trajectory is below this fraction of
its largest is called flat in the message (the arm and iiwa7 bench costs: 1e-3 to 1e-2; a
learned cost whose weights piled on one term: below 1e-9)."""


def slow_scenes(
    model: Model,
    opts: PlanOptions,
    st: Any,
    sub: Any,
    viol: torch.Tensor,
    stat: torch.Tensor,
) -> torch.Tensor:
    """Update the progress marks of the scenes ``sub`` and return the flat ones that stall.

    Args:
        model: the planning call's model (the cost's curvature at the iterates).
        opts: the options (``max_inner``, ``stall_outer``, ``tol_violation``).
        st: the :class:`~torchikkt.plan.augmented.ALState` (its ``mark_*`` entries are
            updated: the step count, stationarity and violation at the scene's last halving).
        sub: the scenes of this outer iteration (a ``_Subset`` of ``st``).
        viol: ``(k,)`` their violation after it.
        stat: ``(k,)`` their stationarity after it.

    Returns:
        ``(k,)`` bool: the scenes without progress in the last ``stall_outer * max_inner``
        steps whose cost is flat at their iterate.
    """
    steps = sub.take(st.iterations)
    mark_s, mark_v = sub.take(st.mark_stationarity), sub.take(st.mark_violation)
    better = (stat <= 0.5 * mark_s) | ((viol <= 0.5 * mark_v) & (viol > opts.tol_violation))
    sub.put(st.mark_step, torch.where(better, steps, sub.take(st.mark_step)))
    sub.put(st.mark_stationarity, torch.where(better, stat, mark_s))
    sub.put(st.mark_violation, torch.where(better, viol, mark_v))
    slow = (steps - sub.take(st.mark_step)) >= opts.stall_outer * opts.max_inner
    if not bool(slow.any()):
        return slow
    idx = sub.index(slow)
    flat = curvature_spread(model, st.x[idx], idx) < FLAT_CURVATURE
    out = torch.zeros_like(slow)
    out[torch.nonzero(slow).flatten()[flat]] = True
    return out


def curvature_spread(model: Model, x: torch.Tensor, scenes: torch.Tensor) -> torch.Tensor:
    """Per scene, the smallest over the largest diagonal entry of the cost's Gauss-Newton
    (or exact) Hessian at ``x`` ``(k, T+1, n)``: how flat the cost is in its flattest
    coordinate."""
    hess = model.evaluate(x, scenes, derivatives=True).derivatives()[1]
    diag = hess.diagonal().abs().reshape(x.shape[0], -1)
    return diag.amin(1) / diag.amax(1).clamp(min=1e-300)


def free_curvature(ev: Evaluation, lam_g: list[torch.Tensor]) -> torch.Tensor:
    """Per scene of the evaluation ``ev`` (with derivatives), the smallest curvature of the
    cost on the directions the constraints leave free, relative to its largest diagonal
    entry: the smallest eigenvalue of ``H + ρ Jᵀ J`` (``J`` the equality rows and the active
    inequality rows, ``lam_g`` the inequality multipliers ``(k, R, m)`` per term, ``ρ``
    :data:`PENALTY` times the cost's scale over the rows'), over ``max diag H``. Dense:
    called only for the scenes whose diagonal is flat (:func:`curvature_spread`)."""
    hess = ev.derivatives()[1].clone()
    top = hess.diagonal().abs().amax(1).clamp(min=1e-300)
    rows = [(term_jacobian(v), torch.ones_like(v.values)) for v in ev.eq]
    for v, lam in zip(ev.ineq, lam_g):
        rows.append((term_jacobian(v), ((v.values > -ACTIVE) | (lam > 0)).to(v.values)))
    norms = [jac.values.pow(2).sum((3, 4)) * on for jac, on in rows if on.numel() > 0]
    largest = torch.stack([r.flatten(1).amax(1) for r in norms]).amax(0) if norms else top
    rho = (PENALTY * top / largest.clamp(min=1e-300))[:, None, None]
    for jac, on in rows:
        if on.numel() > 0:
            hess.add_gram(jac, rho * on)
    dense = hess.to_dense()
    dense = 0.5 * (dense + dense.transpose(-1, -2))
    return torch.linalg.eigvalsh(dense)[:, 0] / top


def stop_flat(
    model: Model, opts: PlanOptions, st: Any, sub: Any, due: torch.Tensor
) -> torch.Tensor:
    """Check the scenes ``sub`` (an outer iteration's, of the ``ALState`` ``st``) once for a
    flat cost and stop those whose cost is flat on the free directions (module docstring).

    Args:
        model: the planning call's model.
        opts: the options.
        st: the AL state (its ``flat_checked``, ``stalled``, ``done`` and ``messages``).
        sub: the scenes of this outer iteration (a ``_Subset`` of ``st``).
        due: ``(k,)`` bool: the scenes that may be stopped (not converged, not stalled).

    Returns:
        ``(k,)`` bool: the scenes stopped.
    """
    due = due & (sub.take(st.iterations) >= EARLY_STEPS) & ~sub.take(st.flat_checked)
    out = torch.zeros_like(due)
    if not bool(due.any()):
        return out
    idx = sub.index(due)
    st.flat_checked[idx] = True
    ev = model.evaluate(st.x[idx], idx, derivatives=True)
    diag = ev.derivatives()[1].diagonal().abs()
    screen = diag.amin(1) / diag.amax(1).clamp(min=1e-300) < FLAT_CURVATURE
    if not bool(screen.any()):
        return out
    picked = torch.nonzero(screen).flatten()
    ev = sub_evaluation(ev, picked)
    ratio = free_curvature(ev, [lam[idx[picked]] for lam in st.lam_g])
    flat = ratio < FLAT_CURVATURE
    stop = idx[picked[flat]]
    st.stalled[stop] = True
    st.done[stop] = True
    for i, r in zip(stop.tolist(), ratio[flat].tolist()):
        st.messages[i] = (
            f"no progress to expect: after {int(st.iterations[i])} steps the cost is nearly "
            f"flat along directions the constraints leave free (its smallest curvature "
            f"there is {max(r, 0.0):.1e} of its largest), so the plan is not decided by the "
            "cost and wanders: a degenerate fit (weight piled on a term whose gradient "
            "vanishes at the demos); give the transition features (acceleration, velocity) "
            "positive weights (fit option min_weight)"
        )
    out[torch.nonzero(due).flatten()[picked[flat]]] = True
    return out


def stall_message(
    model: Model, x: torch.Tensor, scenes: torch.Tensor, opts: PlanOptions
) -> list[str]:
    """Why the scenes ``scenes`` (their trajectories ``x``) stalled, one message each."""
    out = []
    for r in curvature_spread(model, x, scenes).tolist():
        out.append(
            f"no progress: {opts.stall_outer * opts.max_inner} steps without halving the "
            f"stationarity or the violation, and the cost is nearly flat (its smallest "
            f"curvature is {r:.1e} of its largest), so the plan wanders where the cost does "
            "not decide it: a degenerate fit (weight piled on a term whose gradient vanishes "
            "at the demos); give the transition features (acceleration, velocity) positive "
            "weights, or loosen tol_stationarity"
        )
    return out


def stop_slow(model: Model, opts: PlanOptions, st: Any, scenes: torch.Tensor) -> None:
    """Stop ``scenes`` (indices into ``st``) as ``"stalled"``, with :func:`stall_message`."""
    if scenes.numel() == 0:
        return
    st.stalled[scenes] = True
    st.done[scenes] = True
    for i, msg in zip(scenes.tolist(), stall_message(model, st.x[scenes], scenes, opts)):
        st.messages[i] = msg


def statuses(st: Any, converged: torch.Tensor) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """Per scene of the :class:`~torchikkt.plan.augmented.ALState` ``st`` its status
    (:data:`~torchikkt.plan.options.STATUSES`) and message, ``converged`` ``(B,)`` given."""
    out = []
    for c, inf, s in zip(converged.tolist(), st.infeasible.tolist(), st.stalled.tolist()):
        out.append(
            "converged" if c else "infeasible" if inf else "stalled" if s else "max_iterations"
        )
    messages = tuple(st.messages.get(i, "") for i in range(len(out)))
    return tuple(out), messages
