"""Infeasibility certificates: the minimum-violation problem (a phase 1) of some scenes.

Where the augmented Lagrangian's violation stops falling although its penalty grows
(:meth:`~torchikkt.plan.augmented.ALSolver.run`), :func:`minimum_violation` minimizes the
squared violation

.. math::

    φ(x) = \\tfrac12 \\|h(x)\\|^2 + \\tfrac12 \\|\\max(g(x), 0)\\|^2

from the scene's iterate by damped Newton steps (``(J_hᵀ J_h + J_gᵀ D J_g + Σ c_i ∇²c_i + δ I)
d = -∇φ``, ``D`` the violated inequality rows, ``c`` the violations, on the same block band
as the planner's steps; ``δ`` raised where the matrix is indefinite) with an Armijo line
search. Where it ends at a point ``x̄`` with ``φ(x̄) > 0`` and

.. math::

    R = \\frac{φ(x̄)}{\\|∇φ(x̄)\\|_1} \\ge \\text{radius} \\cdot X,
    \\qquad X = \\max(1, \\|x̄\\|_∞, \\|y\\|_∞),

the scene is *infeasible*: for affine constraints ``φ`` is convex, so ``φ(x) ≥ φ(x̄) +
∇φ(x̄)ᵀ(x - x̄)`` and every trajectory within ``R`` of ``x̄`` (max norm over ``x_{1:T}``)
violates a constraint -- a certificate, up to rounding. For nonlinear constraints ``x̄`` is a
stationary point of the violation (the same local verdict as IPOPT's
``Infeasible_Problem_Detected``). The rows still violated at ``x̄`` name the constraints that
conflict (:func:`conflict_message`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import torch

from .backends import LinearSolver
from .banded import BlockBandedMatrix
from .evaluation import Evaluation, is_affine, lagrangian_gradient, term_jacobian, window_hessian
from .model import Model
from .options import PlanOptions
from .steps import StepSolver

__all__ = [
    "MinimumViolation",
    "certify",
    "conflict_message",
    "minimum_violation",
    "violation_gram",
    "violation_hessian",
]


@dataclass
class MinimumViolation:
    """The end of :func:`minimum_violation` for ``k`` scenes.

    Attributes:
        x: ``(k, T+1, n)`` the last iterates (the least-violating trajectories found).
        violation: ``(k,)`` ``max(|h|, max(g, 0))`` there.
        radius: ``(k,)`` ``R = φ / ‖∇φ‖₁`` there (``inf`` where ``∇φ = 0``; 0 where feasible).
        infeasible: ``(k,)`` bool, the certificate holds (see the module).
        steps: ``(k,)`` the Gauss-Newton steps taken.
        evaluation: the evaluation at ``x`` (constraint values named by the message).
    """

    x: torch.Tensor
    violation: torch.Tensor
    radius: torch.Tensor
    infeasible: torch.Tensor
    steps: torch.Tensor
    evaluation: Evaluation


def violation_gram(model: Model, ev: Evaluation, active: list[torch.Tensor]) -> BlockBandedMatrix:
    """``Σ J_hᵀ J_h + Σ J_gᵀ diag(active) J_g``: the Gauss-Newton matrix of ``φ``.

    Args:
        model: the model ``ev`` comes from (its constant affine Gram matrices are reused).
        ev: an evaluation with derivatives.
        active: per inequality term ``(B, R, m)``, the rows counted (e.g. ``g > 0``).

    Returns:
        The matrix over the scenes of ``ev``.
    """
    prep = model.prepared
    hess = BlockBandedMatrix(torch.zeros_like(ev.derivatives()[1].data))
    b = hess.data.shape[0]
    if prep.eq_gram is not None:  # the affine equalities' Σ J_hᵀ J_h, constant
        hess.data += prep.eq_gram.data
    for i, v in enumerate(ev.eq):
        if i not in prep.const_eq:
            hess.add_gram(term_jacobian(v), torch.ones_like(v.values))
    fused = prep.fused
    if fused.ineq is not None:
        act = fused.flat(active, fused.ineq_pos).to(hess.data)
        hess.data.view(b, -1).add_(fused.ineq.gram(act))
    for i, (v, a) in enumerate(zip(ev.ineq, active)):
        if i not in fused.ineq_pos:
            hess.add_gram(term_jacobian(v), a.to(v.values))
    return hess


def violation_hessian(
    model: Model, ev: Evaluation, x: torch.Tensor, y: torch.Tensor, active: list[torch.Tensor]
) -> BlockBandedMatrix:
    """The Newton matrix of ``φ``: :func:`violation_gram` plus ``Σ c_i ∇²c_i`` of the
    nonlinear terms (``c`` = ``h``, and ``max(g, 0)``): Gauss-Newton alone converges slowly
    where the least violation is large and the constraints curved."""
    hess = violation_gram(model, ev, active)
    for v, c in [(v, v.values) for v in ev.eq] + [(v, v.values.clamp(min=0)) for v in ev.ineq]:
        if v.values.shape[1] > 0 and not is_affine(v.term) and bool((c != 0).any()):
            h, index = window_hessian(v.term, x, y, c)
            hess.add_window_blocks(h, index)
    return hess


def _parts(ev: Evaluation):
    """``φ (B,)``, ``∇φ (B, T, n)``, the violation ``(B,)`` and the violated rows of ``g``."""
    c_h = [v.values for v in ev.eq]
    c_g = [v.values.clamp(min=0) for v in ev.ineq]
    b = ev.f.shape[0]
    phi = ev.f.new_zeros(b)
    viol = ev.f.new_zeros(b)
    for c in c_h + c_g:
        if c.numel() > 0:
            phi = phi + 0.5 * c.pow(2).flatten(1).sum(1)
            viol = torch.maximum(viol, c.abs().flatten(1).amax(1))
    zero = dataclasses.replace(ev, grad_f=torch.zeros_like(ev.gradient()))
    grad = lagrangian_gradient(zero, c_h, c_g)
    return phi, grad, viol, [c > 0 for c in c_g]


def _phi(ev: Evaluation) -> torch.Tensor:
    b = ev.f.shape[0]
    phi = ev.f.new_zeros(b)
    for c in [v.values for v in ev.eq] + [v.values.clamp(min=0) for v in ev.ineq]:
        if c.numel() > 0:
            phi = phi + 0.5 * c.pow(2).flatten(1).sum(1)
    return phi


def minimum_violation(
    model: Model,
    opts: PlanOptions,
    backend: LinearSolver,
    x: torch.Tensor,
    scenes: torch.Tensor,
    y: torch.Tensor,
    tol_violation: float,
) -> MinimumViolation:
    """Minimize the squared violation ``φ`` of ``scenes`` from ``x`` (see the module).

    Args:
        model: the planning call's model.
        opts: the options (``tolerances.infeasible_steps``, ``tolerances.infeasible_radius``,
            the line search's ``armijo``, ``backtrack``, ``max_backtracks``).
        backend: the linear-algebra backend.
        x: ``(k, T+1, n)`` the start (the scenes' augmented-Lagrangian iterates).
        scenes: ``(k,)`` their indices in the call.
        y: ``(k, p)`` their scenes.
        tol_violation: the violation tolerance of the call (a scene that gets within it is
            feasible; one certified infeasible must stay above 10 times it).
    """
    tol = opts.tolerances
    steps = StepSolver(opts, backend)
    x = x.clone()
    k = x.shape[0]
    taken = torch.zeros(k, dtype=torch.long, device=x.device)
    ev = model.evaluate(x, scenes, derivatives=True)
    phi, grad, viol, act = _parts(ev)
    running = torch.ones(k, dtype=torch.bool, device=x.device)
    damping = x.new_full((k,), tol.infeasible_damping)
    for _ in range(tol.infeasible_steps):
        running &= viol > 10.0 * tol_violation  # below it no certificate: feasible enough
        if not bool(running.any()):
            break
        idx = torch.nonzero(running).flatten()
        hess = violation_hessian(model, ev, x, y, act).select(idx)
        d, solved, _ = steps.damped_step(hess, grad[idx], damping[idx])
        dd = (grad[idx] * d).flatten(1).sum(1)
        alpha = torch.ones_like(dd)
        accepted = torch.zeros_like(solved)
        xi = x[idx]
        for _ls in range(opts.max_backtracks):
            todo = solved & ~accepted & (dd < 0)
            if not bool(todo.any()):
                break
            xt = xi.clone()
            xt[:, 1:] += alpha[:, None, None] * d
            pt = _phi(model.evaluate(xt, scenes[idx], derivatives=False))
            good = todo & torch.isfinite(pt) & (pt <= phi[idx] + opts.armijo * alpha * dd)
            accepted |= good
            alpha = torch.where(todo & ~good, alpha * opts.backtrack, alpha)
        taken[idx] += 1
        moved = idx[accepted]
        running[idx[~accepted]] = False  # no decrease left: the iterate is where it ends
        if moved.numel() == 0:
            break
        xm = x[moved].clone()
        xm[:, 1:] += alpha[accepted, None, None] * d[accepted]
        x[moved] = xm
        ev = model.evaluate(x, scenes, derivatives=True)
        phi, grad, viol, act = _parts(ev)
        radius = _radius(phi, grad)
        size = _size(x, y)
        running &= radius < tol.infeasible_radius * size
    radius = _radius(phi, grad)
    certified = (viol > 10.0 * tol_violation) & (radius >= tol.infeasible_radius * _size(x, y))
    return MinimumViolation(x, viol, radius, certified, taken, ev)


def _radius(phi: torch.Tensor, grad: torch.Tensor) -> torch.Tensor:
    """``φ / ‖∇φ‖₁`` per scene (``inf`` where the gradient is 0 and ``φ > 0``)."""
    g1 = grad.abs().flatten(1).sum(1)
    return torch.where(phi > 0, phi / g1, torch.zeros_like(phi))


def _size(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``X = max(1, ‖x‖∞, ‖y‖∞)`` per scene."""
    out = x.abs().flatten(1).amax(1).clamp(min=1.0)
    if y.numel() > 0:
        out = torch.maximum(out, y.abs().flatten(1).amax(1))
    return out


def conflict_message(found: MinimumViolation, i: int, limit: int = 4) -> str:
    """What conflicts in scene ``i`` of ``found``: the constraints (term names and steps)
    still violated by at least a tenth of the least violation, and the figures."""
    ev = found.evaluation
    worst = float(found.violation[i])
    named: list[tuple[float, str, list[int]]] = []
    for v, kind in [(v, "eq") for v in ev.eq] + [(v, "ineq") for v in ev.ineq]:
        vals = v.values[i]
        if vals.numel() == 0:
            continue
        size = vals.abs() if kind == "eq" else vals.clamp(min=0)
        per_step = size.amax(-1)
        rows = torch.nonzero(per_step >= 0.1 * worst).flatten()
        if rows.numel() > 0:
            steps = sorted({int(s) for s in v.steps[rows].tolist()})
            named.append((float(per_step.max()), v.term.name, steps))
    named.sort(key=lambda t: -t[0])
    parts = [f"{name} (step{'s' if len(s) > 1 else ''} {_ranges(s)})" for _, name, s in named]
    if len(parts) > limit:
        parts = parts[:limit] + [f"{len(named) - limit} more"]
    return (
        f"infeasible: the constraints {', '.join(parts)} cannot hold together; the least "
        f"violation found is {worst:.3g} (a stationary point of the squared violation, with "
        f"no trajectory within {float(found.radius[i]):.3g} of it satisfying the linearized "
        "constraints); move the targets or limits that conflict"
    )


def _ranges(steps: list[int]) -> str:
    """``[1, 2, 3, 7]`` as ``"1-3, 7"``."""
    out: list[str] = []
    start = prev = steps[0]
    for s in steps[1:] + [None]:  # type: ignore[list-item]
        if s is not None and s == prev + 1:
            prev = s
            continue
        out.append(str(start) if start == prev else f"{start}-{prev}")
        if s is not None:
            start = prev = s
    return ", ".join(out)


def certify(
    model: Model,
    opts: PlanOptions,
    backend: LinearSolver,
    st: Any,
    scenes: torch.Tensor,
    y: torch.Tensor,
    viol: torch.Tensor,
) -> None:
    """The infeasibility check of the augmented Lagrangian's outer loop, in place on ``st``
    (its :class:`~torchikkt.plan.augmented.ALState`).

    ``scenes``: those whose violation ``viol`` fell by less than
    ``penalty.violation_decrease`` in this outer iteration (their penalty grows), and where
    every constraint is affine those of the first outer iteration; each where
    the violation stays above 10 times the tolerance, at most ``tolerances.infeasible_tries``
    times per scene, gets a :func:`minimum_violation` solve from its iterate (its steps count
    in ``st.iterations``). Certified scenes stop: ``st.infeasible``, ``st.done`` and the
    message of :func:`conflict_message` in ``st.messages``.
    """
    tol = opts.tolerances
    keep = (viol > 10.0 * opts.tol_violation) & (
        st.feasibility_tries[scenes] < tol.infeasible_tries
    )
    tgt = scenes[keep]
    if tol.infeasible_steps == 0 or tgt.numel() == 0:
        return
    st.feasibility_tries[tgt] += 1
    found = minimum_violation(model, opts, backend, st.x[tgt], tgt, y[tgt], opts.tol_violation)
    st.iterations[tgt] += found.steps
    for j in torch.nonzero(found.infeasible).flatten().tolist():
        i = int(tgt[j])
        st.infeasible[i] = st.done[i] = True
        st.messages[i] = conflict_message(found, j)
