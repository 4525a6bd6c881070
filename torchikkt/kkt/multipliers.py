"""Active constraints of demonstrations and their multipliers by least squares.

For a demo with Lagrangian gradient ``∇f + J̃cᵀ λ`` the multipliers that
minimize ``‖∇f + J̃cᵀ λ‖²`` are ``λ = -(J̃c J̃cᵀ)⁺ J̃c ∇f`` and the residual is
the projection ``(I - J̃cᵀ (J̃c J̃cᵀ)⁺ J̃c) ∇f``. We never form ``J̃c J̃cᵀ``: an SVD
``J̃cᵀ = V S Uᵀ`` with rank detection gives ``λ = -U S⁻¹ Vᵀ ∇f`` and the
residual ``∇f - V Vᵀ ∇f``, stable when the active set is nearly dependent.

Unconstrained least squares may give an active inequality a negative
multiplier, which no optimum of the forward problem has. With
``nonneg=True`` the multipliers of inequalities are bounded below by 0 (a small
bounded least-squares problem per demo, scipy's ``lsq_linear``); inequalities
whose multiplier hits 0 are then dropped from the projection. This matters when
a demo touches an inequality without being pushed against it, or when noise
puts a demo just inside the active tolerance.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np
import torch
from scipy.optimize import lsq_linear

from ..errors import RankDeficientWarning, ShapeError  # the warning: re-exported (old place)
from ..problem.problem import Problem

IMPLIED_RTOL = 1e-9
"""An active inequality row is implied by the equalities when the part of its gradient
outside their span is at most this times its norm."""


@dataclass(frozen=True)
class ActiveSet:
    """Active constraint rows of one demo.

    An active inequality whose gradient lies in the span of the equalities' gradients (the
    same constraint written twice, e.g. "above the table" on the steps of "on the table") is
    not a row here: at a point where the equalities hold it adds no direction to the KKT
    conditions (the equalities' free multipliers take its part), and kept it would make the
    active set rank-deficient and its multipliers not unique. Such rows are listed in
    ``implied``; which rows go is decided per row against the equalities only, so the choice
    does not depend on the order of the inequalities.

    Attributes:
        jacobian: ``(C, T n)`` dense Jacobian of the active rows (no grad).
        labels: ``(term name, step, component)`` per row.
        inequality: ``(C,)`` bool, True for inequality rows (on the Jacobian's device).
        implied: labels of the active inequality rows left out because the equalities imply
            them (see above).
    """

    jacobian: torch.Tensor
    labels: list[tuple[str, int, int]]
    inequality: torch.Tensor
    implied: list[tuple[str, int, int]] = field(default_factory=list)

    @property
    def size(self) -> int:
        return self.jacobian.shape[0]


def active_sets(
    problem: Problem, x: torch.Tensor, y: torch.Tensor, tol: float = 1e-6
) -> list[ActiveSet]:
    """Equalities plus inequalities with ``|g| ≤ tol``, per demo.

    Args:
        problem: the problem with the constraints.
        x: ``(D, T+1, n)`` demos.
        y: ``(D, p)`` scenes.
        tol: activity tolerance of inequalities.
    """
    d_count, tn = x.shape[0], (x.shape[1] - 1) * x.shape[2]
    with torch.no_grad():
        cons = problem.evaluate_constraints(x.detach(), y.detach())
    jacs, labels, ineq, masks = [], [], [], []
    for kind, vals in ((False, cons.equalities), (True, cons.inequalities)):
        for v in vals:
            r, m = v.values.shape[1], v.values.shape[2]
            if r * m == 0:
                continue
            jacs.append(v.required_jacobian().to_dense())  # (D, R*m, Tn)
            flat = v.values.reshape(d_count, r * m)
            masks.append(flat.abs() <= tol if kind else torch.ones_like(flat, dtype=torch.bool))
            labels += [(v.term.name, int(v.steps[i // m]), i % m) for i in range(r * m)]
            ineq += [kind] * (r * m)
    if not jacs:
        empty = x.new_zeros(0, tn)
        none = torch.zeros(0, dtype=torch.bool, device=x.device)
        return [ActiveSet(empty, [], none) for _ in range(d_count)]
    jac = torch.cat(jacs, dim=1)
    mask = torch.cat(masks, dim=1)
    # the row kinds live with the Jacobian (the KKT loss combines them with device tensors)
    ineq_t = torch.tensor(ineq, dtype=torch.bool, device=mask.device)
    out = []
    for d in range(d_count):
        keep, implied = kept_rows(jac[d], mask[d], ineq_t)
        out.append(
            ActiveSet(
                jac[d, keep],
                [labels[i] for i in keep.tolist()],
                ineq_t[keep],
                implied_labels(labels, implied),
            )
        )
    return out


def implied_labels(labels, rows: torch.Tensor) -> list[tuple[str, int, int]]:
    """The labels of ``rows`` (indices)."""
    return [labels[i] for i in rows.tolist()]


def kept_rows(
    jac: torch.Tensor, mask: torch.Tensor, inequality: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The active rows of one demo without the inequalities its equalities imply.

    Args:
        jac: ``(R, T n)`` Jacobian of all constraint rows.
        mask: ``(R,)`` bool, the active rows (every equality row is).
        inequality: ``(R,)`` bool, the inequality rows.

    Returns:
        Indices of the kept rows and of the active inequality rows left out (those whose
        gradient ``a`` has ``‖a − P a‖ ≤`` :data:`IMPLIED_RTOL` ``‖a‖``, ``P`` the projector
        onto the span of the equality rows' gradients; see :class:`ActiveSet`).
    """
    active = mask.nonzero().flatten()
    ineq = active[inequality[active]]
    eq = active[~inequality[active]]
    none = active.new_zeros(0)
    if ineq.numel() == 0 or eq.numel() == 0:
        return active, none
    rows = jac[eq].detach()
    u, s, _ = torch.linalg.svd(rows.T, full_matrices=False)
    rank = int((s > 1e-10 * s.max()).sum()) if s.numel() else 0
    if rank == 0:
        return active, none
    basis = u[:, :rank]  # (T n, r), the equality gradients' span
    a = jac[ineq].detach()
    outside = (a - (a @ basis) @ basis.T).norm(dim=1)
    implied = outside <= IMPLIED_RTOL * a.norm(dim=1)
    drop = ineq[implied]
    if drop.numel() == 0:
        return active, none
    keep = active[~torch.isin(active, drop)]
    return keep, drop


class Projector:
    """Least-squares elimination of multipliers for one active set.

    Args:
        jacobian: ``(C, T n)`` active constraint Jacobian.
        rtol: singular values below ``rtol * s_max`` count as zero.
        context: text for the rank warning (which demo).
        warn: issue :class:`~torchikkt.errors.RankDeficientWarning` for a rank-deficient
            active set (False where the caller expects dependent rows, e.g. feature design).
    """

    def __init__(
        self, jacobian: torch.Tensor, rtol: float = 1e-10, context: str = "", *, warn: bool = True
    ) -> None:
        self.size = jacobian.shape[0]
        if self.size == 0:
            self.basis = jacobian.new_zeros(jacobian.shape[1], 0)
            self.rank = 0
            return
        # Jcᵀ = V S Uᵀ  (V: Tn×C, U: C×C)
        v, s, uh = torch.linalg.svd(jacobian.T, full_matrices=False)
        rank = int((s > rtol * s.max()).sum()) if s.numel() else 0
        if warn and rank < self.size:
            warnings.warn(
                f"{context}active constraints are rank-deficient ({rank} of {self.size} "
                f"independent); their multipliers are the minimum-norm least-squares solution",
                RankDeficientWarning,
                stacklevel=3,
            )
        self.rank = rank
        self.basis = v[:, :rank]  # (Tn, r)
        self.s = s[:rank]
        self.u = uh[:rank].T  # (C, r)

    def residual(self, grad: torch.Tensor) -> torch.Tensor:
        """``(I - P) grad`` for ``grad (T n,)`` (differentiable in ``grad``)."""
        if self.rank == 0:
            return grad
        b = self.basis.to(grad)
        return grad - b @ (b.T @ grad)

    def project(
        self, grad: torch.Tensor, jacobian: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``((I - P) grad, λ)``; differentiable in ``jacobian`` too when it is given.

        With learnable constraint parameters the active Jacobian ``J (C, T n)`` carries an
        autograd graph (this projector holds its detached SVD). With ``λ₀`` the optimal
        multipliers (held constant) and ``r₀ = grad + Jᵀλ₀``, one Newton step
        ``λ = λ₀ − (J Jᵀ)⁺ J r₀`` leaves the values unchanged (``J r₀ = 0``) and makes the
        first derivatives of ``λ`` and ``r = grad + Jᵀλ`` exact in ``J`` and ``grad``: the
        term with the derivative of ``(J Jᵀ)⁺`` multiplies ``J r₀ = 0``. In ``grad`` alone
        ``r`` stays the linear ``(I − P) grad``, so higher derivatives in the cost are exact.
        """
        if jacobian is None or self.rank == 0:
            return self.residual(grad), self.multipliers(grad)
        lam0 = self.multipliers(grad.detach())
        jac = jacobian.to(grad)
        r0 = grad + jac.T @ lam0
        u, s = self.u.to(grad), self.s.to(grad)
        lam = lam0 - u @ ((u.T @ (jac @ r0)) / s**2)
        return grad + jac.T @ lam, lam

    def multipliers(self, grad: torch.Tensor) -> torch.Tensor:
        """``λ (C,)`` minimizing ``‖grad + Jcᵀ λ‖``."""
        if self.rank == 0:
            return grad.new_zeros(self.size)
        coeff = (self.basis.to(grad).T @ grad) / self.s.to(grad)
        return -(self.u.to(grad) @ coeff)


def nonneg_multipliers(active: ActiveSet, grad: torch.Tensor) -> torch.Tensor:
    """Multipliers with ``λ ≥ 0`` on inequality rows (bounded least squares, no grad).

    Args:
        active: the demo's active set.
        grad: ``(T n,)`` cost gradient.

    Returns:
        ``(C,)`` multipliers (``≥ 0`` exactly on inequality rows: projected at the end).
    """
    if active.size == 0:
        return grad.new_zeros(0)
    a = active.jacobian.T.detach().cpu().numpy()
    b = -grad.detach().cpu().numpy()
    lb = np.where(active.inequality.cpu().numpy(), 0.0, -np.inf)
    sol = lsq_linear(a, b, bounds=(lb, np.full_like(lb, np.inf)), method="bvls", tol=1e-14)
    # BVLS's last unconstrained solve can leave a bound row at -1e-16 (the BLAS's order of
    # sums): projected, so the inequality multipliers are >= 0 exactly on every machine
    return torch.as_tensor(np.maximum(sol.x, lb), dtype=grad.dtype, device=grad.device)


def live_active_sets(
    problem: Problem, x: torch.Tensor, y: torch.Tensor, tol: float = 1e-6
) -> tuple[list[ActiveSet], list[torch.Tensor], torch.Tensor]:
    """Active sets whose Jacobians keep the graph to learnable constraint parameters.

    Args:
        problem: the problem (some constraints with learnable tensors).
        x: ``(D, T+1, n)`` demos.
        y: ``(D, p)`` scenes.
        tol: activity tolerance of inequalities.

    Returns:
        The :func:`active_sets` (detached), per demo the active Jacobian ``(C_d, T n)`` with
        its graph, and the feasibility residuals ``(D,)`` ``‖h‖² + ‖max(g, 0)‖²`` at the demos
        (differentiable in the parameters).
    """
    d_count, tn = x.shape[0], (x.shape[1] - 1) * x.shape[2]
    with torch.enable_grad():
        cons = problem.evaluate_constraints(x.detach(), y.detach())
    jacs, labels, ineq, masks, feas = [], [], [], [], []
    for kind, vals in ((False, cons.equalities), (True, cons.inequalities)):
        for v in vals:
            r, m = v.values.shape[1], v.values.shape[2]
            if r * m == 0:
                continue
            jacs.append(v.required_jacobian().to_dense())
            flat = v.values.reshape(d_count, r * m)
            feas.append((flat.clamp(min=0) if kind else flat).pow(2).sum(dim=1))
            masks.append(
                flat.detach().abs() <= tol if kind else torch.ones_like(flat, dtype=torch.bool)
            )
            labels += [(v.term.name, int(v.steps[i // m]), i % m) for i in range(r * m)]
            ineq += [kind] * (r * m)
    if not jacs:
        sets = active_sets(problem, x, y, tol)
        return sets, [s.jacobian for s in sets], x.new_zeros(d_count)
    jac = torch.cat(jacs, dim=1)
    mask = torch.cat(masks, dim=1)
    ineq_t = torch.tensor(ineq, dtype=torch.bool, device=mask.device)
    sets, live = [], []
    for d in range(d_count):
        keep, implied = kept_rows(jac[d], mask[d], ineq_t)
        live.append(jac[d, keep])
        sets.append(
            ActiveSet(
                jac[d, keep].detach(),
                [labels[i] for i in keep.tolist()],
                ineq_t[keep],
                implied_labels(labels, implied),
            )
        )
    if live[0].shape[1] != tn:
        raise ShapeError(
            f"constraint Jacobians have {live[0].shape[1]} columns, expected T n = {tn}"
        )
    return sets, live, torch.stack(feas).sum(dim=0)


def multipliers_by_constraint(
    problem: Problem,
    labels: list[list[tuple[str, int, int]]],
    active: list[torch.Tensor],
) -> dict[str, torch.Tensor]:
    """Per-row multipliers of the active sets in the planner's layout.

    Args:
        problem: the problem whose constraints the rows belong to.
        labels: per demo, ``(term, step, component)`` of each active row.
        active: per demo, ``λ (C_d,)`` of those rows.

    Returns:
        Constraint name -> ``(D, R, m)`` over the constraint's active steps (as
        :attr:`~torchikkt.plan.PlanResult.multipliers`): ``λ_h`` for equalities, ``λ_g`` for
        inequalities, exactly 0 on rows that were not active. Differentiable in ``active``.
    """
    d_count = len(active)
    like = active[0] if active else torch.zeros(0, dtype=torch.float64)
    slots: dict[str, tuple[dict[int, int], int]] = {}
    for term in problem.equalities + problem.inequalities:
        steps = term.steps(problem.horizon).tolist()
        slots[term.name] = ({int(s): r for r, s in enumerate(steps)}, len(steps))
    out: dict[str, torch.Tensor] = {}
    for term in problem.equalities + problem.inequalities:
        count = slots[term.name][1]
        out[term.name] = like.new_zeros(d_count, count, term.output_dim(problem.state_dim))
    for d, (rows, lam) in enumerate(zip(labels, active)):
        per: dict[str, tuple[list[int], list[int], list[int]]] = {}
        for i, (name, step, comp) in enumerate(rows):
            at, r, c = per.setdefault(name, ([], [], []))
            at.append(i)
            r.append(slots[name][0][step])
            c.append(comp)
        for name, (at, r, c) in per.items():
            dev = lam.device
            where = (
                torch.full((len(at),), d, device=dev),
                torch.tensor(r, device=dev),
                torch.tensor(c, device=dev),
            )
            out[name] = out[name].index_put(where, lam[torch.tensor(at, device=dev)])
    return out
