"""Plans of a flat cost that stop making progress: the early stop and its message.

A plan of a degenerate (nearly flat) cost wanders along directions the cost barely curves:
its stationarity jumps up and down and may never reach the tolerance (issue 24: 12 of 16
plans of such a learned cost ran ~1030 steps to ``max_iterations``). :func:`slow_scenes`
marks the scenes that went ``max_inner`` steps (100 by default) without halving their
stationarity or their violation; of those, the ones whose cost is flat at
their iterate -- its smallest diagonal curvature below :data:`FLAT_CURVATURE` of its
largest -- stop ``"stalled"`` with :func:`stall_message`'s advice. Scenes of costs that are not
flat go on as before (a hard but well-posed plan may need more steps). The window was
``stall_outer * max_inner`` (300) steps up to issue 22; the flatness test is what decides, and
the scene of ``test_plans_of_a_flat_cost_stop_early_and_say_why`` stopped after 585 steps
with it; with the 100-step window and the polish's stagnation end
(:data:`~torchikkt.plan.polish.STAGNATION_STEPS`) after 222.
"""

from __future__ import annotations

from typing import Any

import torch

from .model import Model
from .options import PlanOptions

__all__ = [
    "FLAT_CURVATURE",
    "curvature_spread",
    "slow_scenes",
    "stall_message",
    "statuses",
    "stop_slow",
]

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
        sub: the scenes of this outer iteration (a
            :class:`~torchikkt.plan.line_search.SceneSubset` of ``st``).
        viol: ``(k,)`` their violation after it.
        stat: ``(k,)`` their stationarity after it.

    Returns:
        ``(k,)`` bool: the scenes without progress in the last ``max_inner`` steps whose
        cost is flat at their iterate.
    """
    steps = sub.take(st.iterations)
    mark_s, mark_v = sub.take(st.mark_stationarity), sub.take(st.mark_violation)
    better = (stat <= 0.5 * mark_s) | ((viol <= 0.5 * mark_v) & (viol > opts.tol_violation))
    sub.put(st.mark_step, torch.where(better, steps, sub.take(st.mark_step)))
    sub.put(st.mark_stationarity, torch.where(better, stat, mark_s))
    sub.put(st.mark_violation, torch.where(better, viol, mark_v))
    slow = (steps - sub.take(st.mark_step)) >= opts.max_inner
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


def stall_message(
    model: Model, x: torch.Tensor, scenes: torch.Tensor, opts: PlanOptions
) -> list[str]:
    """Why the scenes ``scenes`` (their trajectories ``x``) stalled, one message each."""
    out = []
    for r in curvature_spread(model, x, scenes).tolist():
        out.append(
            f"no progress: {opts.max_inner} steps without halving the "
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
