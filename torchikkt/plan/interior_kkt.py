"""The interior-point method's linear algebra: the condensed primal-dual step on the band.

Every inequality row ``g_i(x) ≤ 0`` gets a slack ``s_i > 0`` (``g + s = 0``) and a
multiplier ``z_i > 0``; the equalities ``h(x) = 0`` keep their multipliers ``λ``. The Newton
step of the barrier problem's primal-dual equations

.. math::

    ∇f + J_hᵀ λ + J_gᵀ z = 0, \\quad h = 0, \\quad g + s = 0, \\quad S z = μ e

eliminates the slacks and their multipliers into a diagonal (``Σ = Z S⁻¹``), which leaves the
block-banded system of the equalities alone

.. math::

    (W + J_gᵀ Σ J_g)\\, dx + J_hᵀ λ^+ = -(∇f + J_gᵀ (μ S⁻¹ e + Σ (g + s))), \\quad
    J_h\\, dx = -h,

with ``W = ∇²f + Σ λ ∇²h + Σ z ∇²g`` the exact Hessian of the Lagrangian (the analytic FK
Hessians of the nonlinear terms), and ``ds = -(g + s) - J_g dx``,
``dz = μ S⁻¹ e - z - Σ ds``. ``J_gᵀ Σ J_g`` is a sum of window Gram blocks, so the matrix keeps
the band of the problem and the step costs ``O(T)``: one banded Cholesky factor of
``Ĥ = W + J_gᵀ Σ J_g + ρ J_hᵀ J_h`` per scene (the backend's
:meth:`~torchikkt.plan.backends.LinearSolver.factorize`), its solves for ``∇`` and the
equality rows, and their small dense Schur complement ``J_h Ĥ⁻¹ J_hᵀ`` (the ``ρ`` shift leaves
the solution as it is). Where ``Ĥ`` is not positive definite, IPOPT's inertia correction
adds ``δ I`` (:func:`factorize_system`): the reduced Hessian on the equalities' null space is
then positive definite, so the step is a descent direction of the barrier problem. The
factors are kept with the system: a second-order correction of the line search is one more
solve with them, no factorization.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from .backends import BandFactor, LinearSolver
from .banded import BlockBandedMatrix
from .evaluation import Evaluation, is_affine, sub_evaluation, term_jacobian, window_hessian
from .model import Model

__all__ = [
    "BarrierSystem",
    "InteriorStep",
    "barrier_step",
    "barrier_system",
    "boundary_step",
    "factorize_system",
    "lagrangian_hessian",
]


RHO_BOOST = 100.0
"""The shift ``ρ J_hᵀ J_h`` is this times the polish's scale (the mean diagonal over the mean
squared row norm): large enough that ``W + ρ J_hᵀ J_h`` is positive definite wherever the
reduced Hessian is, so the inertia correction enters only where the reduced Hessian is
indefinite (the KKT solution does not depend on ``ρ``)."""


@dataclass
class InteriorStep:
    """A primal-dual step of the barrier problem for ``B`` scenes.

    Attributes:
        dx: ``(B, T, n)`` the step of ``x_{1:T}``.
        lam_h: per equality term, the new multipliers ``λ + dλ`` ``(B, R, m)``.
        ds: per inequality term, the step of the slacks ``(B, R, m)``.
        dz: per inequality term, the step of their multipliers.
        ok: ``(B,)`` where the system was solved.
        damping: ``(B,)`` the inertia correction's relative ``δ`` (0: none entered).
    """

    dx: torch.Tensor
    lam_h: list[torch.Tensor]
    ds: list[torch.Tensor]
    dz: list[torch.Tensor]
    ok: torch.Tensor
    damping: torch.Tensor


def lagrangian_hessian(
    model: Model, ev: Evaluation, x: torch.Tensor, scenes: torch.Tensor, lam_h, z
) -> BlockBandedMatrix:
    """``∇²f + Σ λ ∇²h + Σ z ∇²g`` (a copy; affine terms add nothing).

    ``ev`` must carry the cost's exact Hessian (``evaluate(curvature=True)``).
    """
    hess = ev.derivatives()[1].clone()
    y = model.y[scenes]
    for v, w in zip(ev.eq + ev.ineq, list(lam_h) + list(z)):
        if v.values.shape[1] > 0 and not is_affine(v.term):
            blocks, index = window_hessian(v.term, x, y, w)
            hess.add_window_blocks(blocks, index)
    return hess


def _equality_shift(hess: BlockBandedMatrix, ev: Evaluation) -> torch.Tensor:
    """``ρ (B,)`` of the shift ``ρ J_hᵀ J_h``: the mean diagonal of ``hess`` over the mean
    squared norm of the equality rows (the polish's scale; 0 without equality rows)."""
    rows = [term_jacobian(v).values.pow(2).sum((3, 4)).flatten(1) for v in ev.eq]
    rows = [r for r in rows if r.shape[1] > 0]
    diag = hess.diagonal().abs().mean(1)
    if not rows:
        return torch.zeros_like(diag)
    sq = torch.cat(rows, 1).mean(1)
    return RHO_BOOST * diag / sq.clamp(min=1e-300)


@dataclass
class BarrierSystem:
    """The condensed matrix of one iteration and what its right-hand sides need.

    Attributes:
        hessian: ``W + J_gᵀ Σ J_g + ρ J_hᵀ J_h`` (``B`` banded matrices).
        grad_f: ``(B, T, n)`` the cost's gradient.
        ev: the evaluation at the iterates.
        lam_h: per equality term, ``λ``.
        s: per inequality term, the slacks.
        z: per inequality term, their multipliers.
        sigma: per inequality term, ``Σ = z / s``.
        mu: ``(B,)``.
        rho: ``(B,)`` the shift.
        factors: per scene the Cholesky factor of ``hessian + δ I`` (:func:`factorize_system`;
            ``None`` where none was found).
    """

    hessian: BlockBandedMatrix
    grad_f: torch.Tensor
    ev: Evaluation
    lam_h: list[torch.Tensor]
    s: list[torch.Tensor]
    z: list[torch.Tensor]
    sigma: list[torch.Tensor]
    mu: torch.Tensor
    rho: torch.Tensor
    factors: list[BandFactor | None] = field(default_factory=list)

    def select(self, rows: torch.Tensor) -> BarrierSystem:
        """The systems of the scenes ``rows`` (their factors too)."""
        return BarrierSystem(
            self.hessian.select(rows), self.grad_f[rows], sub_evaluation(self.ev, rows),
            [v[rows] for v in self.lam_h], [v[rows] for v in self.s],
            [v[rows] for v in self.z], [v[rows] for v in self.sigma], self.mu[rows],
            self.rho[rows], [self.factors[i] for i in rows.tolist()] if self.factors else [],
        )  # fmt: skip


def barrier_system(
    model: Model,
    ev: Evaluation,
    x: torch.Tensor,
    scenes: torch.Tensor,
    lam_h: list[torch.Tensor],
    s: list[torch.Tensor],
    z: list[torch.Tensor],
    mu: torch.Tensor,
) -> BarrierSystem:
    """The condensed matrix of the barrier problem's Newton step (module docstring).

    Args:
        model: the evaluation model.
        ev: the evaluation at ``x`` (derivatives, exact cost Hessian).
        x: ``(B, T+1, n)`` the iterates.
        scenes: ``(B,)`` their scene indices.
        lam_h: per equality term, ``λ (B, R, m)``.
        s: per inequality term, the slacks ``(B, R, m)`` (positive).
        z: per inequality term, their multipliers (positive).
        mu: ``(B,)`` the barrier parameters.
    """
    hess = lagrangian_hessian(model, ev, x, scenes, lam_h, z)
    sigma: list[torch.Tensor] = []
    for v, si, zi in zip(ev.ineq, s, z):
        sig = zi / si
        sigma.append(sig)
        if v.values.shape[1] > 0:
            hess.add_gram(term_jacobian(v), sig)
    rho = _equality_shift(hess, ev)
    rho3 = rho[:, None, None]
    for v in ev.eq:
        if v.values.shape[1] > 0:
            hess.add_gram(term_jacobian(v), rho3.expand_as(v.values))
    return BarrierSystem(hess, ev.gradient(), ev, list(lam_h), list(s), list(z), sigma, mu, rho)


DELTA_FIRST, DELTA_MIN, DELTA_MAX = 1e-4, 1e-20, 1e40
"""IPOPT's inertia correction ``δ``: the first try where a scene has none to remember, the
smallest and the largest."""

GROW_FIRST, GROW, SHRINK = 100.0, 8.0, 1.0 / 3.0
"""``δ`` grows by ``GROW_FIRST`` (``GROW`` where the scene remembers a ``δ``) until the matrix
factorizes; a scene's search starts at ``SHRINK`` times its last ``δ``."""


def factorize_system(
    backend: LinearSolver, system: BarrierSystem, last: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per scene the Cholesky factor of ``Ĥ + δ I`` with IPOPT's smallest tried ``δ``.

    ``Ĥ`` is ``W + J_gᵀ Σ J_g + ρ J_hᵀ J_h``: where it is positive definite, so is the reduced
    Hessian on the equalities' null space (the inertia the step needs); ``ρ`` is large
    enough (:data:`RHO_BOOST`) that the converse nearly holds. ``δ = 0`` is tried first, then
    ``last / 3`` (or :data:`DELTA_FIRST`) growing by 8 (or 100): an absolute ``δ`` as IPOPT's,
    not the polish's relative one with its margin, so a step near a minimum of an
    ill-conditioned problem is damped no more than it must be. Each try is one factorization
    (the backend's :meth:`~torchikkt.plan.backends.LinearSolver.factorize`); the factors go to
    ``system.factors``.

    Args:
        backend: factorizes.
        system: the scenes' systems.
        last: ``(B,)`` each scene's last ``δ`` (0: none).

    Returns:
        ``δ (B,)`` and ``ok (B,)`` (``False`` where no ``δ`` up to :data:`DELTA_MAX` helps).
    """
    hess = system.hessian
    deltas, factors = [], []
    for i, prev in enumerate(last.tolist()):
        one = hess.select(torch.tensor([i], device=hess.data.device))
        factor = backend.factorize(one)
        delta = 0.0
        if factor is None:
            delta = max(DELTA_MIN, SHRINK * prev) if prev > 0 else DELTA_FIRST
            grow = GROW if prev > 0 else GROW_FIRST
            while factor is None and delta <= DELTA_MAX:
                trial = one.clone()
                trial.add_diagonal(delta)
                factor = backend.factorize(trial)
                if factor is None:
                    delta *= grow
        factors.append(factor)
        deltas.append(delta)
    system.factors = factors
    ok = torch.tensor([f is not None for f in factors], device=last.device)
    return torch.tensor(deltas, dtype=last.dtype, device=last.device), ok


def _equality_rows(ev: Evaluation, res_h: list[torch.Tensor]):
    """The equality rows as dense ``(B, m, T n)`` and their residuals ``(B, m)``."""
    b = ev.f.shape[0]
    parts = [(term_jacobian(v), r) for v, r in zip(ev.eq, res_h) if v.values.shape[1] > 0]
    if not parts:
        return None, None
    amat = torch.cat([jac.to_dense() for jac, _ in parts], 1)
    return amat, torch.cat([r.reshape(b, -1) for _, r in parts], 1)


def _schur_solve(system: BarrierSystem, grad: torch.Tensor, amat, c):
    """``dx`` and the new ``λ`` of ``Ĥ dx + Aᵀ λ = -∇``, ``A dx = -c`` per scene, by the
    factors' solves for ``[∇, Aᵀ]`` and the dense Schur complement ``A Ĥ⁻¹ Aᵀ`` (with the
    proximal ``ε = 1e-12 tr/m`` of the polish's, toward the current ``λ``)."""
    b = grad.shape[0]
    flat = grad.reshape(b, -1)
    cols = flat[:, :, None] if amat is None else torch.cat([flat[:, :, None], amat.mT], 2)
    sol = torch.zeros_like(cols)
    ok = torch.zeros(b, dtype=torch.bool, device=grad.device)
    for i, factor in enumerate(system.factors):
        if factor is not None:
            sol[i] = factor.solve(cols[i].detach().cpu().double()).to(sol)
            ok[i] = True
    u = sol[:, :, 0]
    if amat is None:
        return -u.reshape(grad.shape), [], ok
    ymat = sol[:, :, 1:]
    schur = amat @ ymat
    schur = 0.5 * (schur + schur.mT)
    m = schur.shape[1]
    eps = 1e-12 * (torch.diagonal(schur, dim1=1, dim2=2).sum(1) / m).clamp(min=1e-300)
    eye = torch.eye(m, dtype=schur.dtype, device=schur.device)
    old = torch.cat([v.reshape(b, -1) for v in system.lam_h if v.shape[1] > 0], 1)
    rhs = c - (amat @ u[:, :, None])[:, :, 0] + eps[:, None] * old
    lam = torch.zeros_like(rhs)
    if bool(ok.any()):
        lam[ok] = torch.linalg.solve(schur[ok] + eps[ok, None, None] * eye, rhs[ok])
    dx = -(u + (ymat @ lam[:, :, None])[:, :, 0])
    out, k = [], 0
    for v in system.lam_h:
        size = v[0].numel()
        out.append(lam[:, k : k + size].reshape(v.shape) if v.shape[1] > 0 else v.clone())
        k += size if v.shape[1] > 0 else 0
    return dx.reshape(grad.shape), out, ok


def barrier_step(
    system: BarrierSystem,
    residuals: tuple[list[torch.Tensor], list[torch.Tensor]] | None = None,
) -> InteriorStep:
    """The Newton step of ``system`` (factorized by :func:`factorize_system`): the constraint
    residuals ``h`` and ``g + s`` of the iterates, or ``residuals`` in their place (a
    second-order correction).

    Args:
        system: the condensed systems with their factors.
        residuals: per equality term and per inequality term, the residuals to remove.

    Returns:
        The :class:`InteriorStep` (``damping`` zero: see :func:`factorize_system`).
    """
    ev = system.ev
    if residuals is None:
        res_h = [v.values for v in ev.eq]
        res_g = [v.values + si for v, si in zip(ev.ineq, system.s)]
    else:
        res_h, res_g = residuals
    m3 = system.mu[:, None, None]
    grad = system.grad_f.clone()
    for v, si, sig, r in zip(ev.ineq, system.s, system.sigma, res_g):
        if v.values.shape[1] > 0:
            grad = grad + term_jacobian(v).rmatvec(m3 / si + sig * r)
    rho3 = system.rho[:, None, None]
    for v, r in zip(ev.eq, res_h):
        if v.values.shape[1] > 0:
            grad = grad + term_jacobian(v).rmatvec(rho3 * r)
    amat, c = _equality_rows(ev, res_h)
    dx, lam_h, ok = _schur_solve(system, grad, amat, c)
    ds, dz = [], []
    for v, si, zi, sig, r in zip(ev.ineq, system.s, system.z, system.sigma, res_g):
        if v.values.shape[1] == 0:
            ds.append(torch.zeros_like(si))
            dz.append(torch.zeros_like(zi))
            continue
        dsi = -r - term_jacobian(v).matvec(dx)
        ds.append(dsi)
        dz.append(m3 / si - zi - sig * dsi)
    finite = torch.isfinite(dx).flatten(1).all(1)
    for t in ds + dz + lam_h:
        finite &= torch.isfinite(t).flatten(1).all(1)
    return InteriorStep(dx, lam_h, ds, dz, ok & finite, torch.zeros_like(system.mu))


def boundary_step(values: list[torch.Tensor], steps: list[torch.Tensor], tau: torch.Tensor):
    """The fraction-to-the-boundary step size ``(B,)``: the largest ``α ≤ 1`` with
    ``v + α dv ≥ (1 - τ) v`` for every positive ``v`` of ``values`` (per scene ``τ (B,)``)."""
    alpha = tau.new_ones(tau.shape)
    t3 = tau[:, None, None]
    for v, dv in zip(values, steps):
        if v.numel() == 0:
            continue
        ratio = torch.where(dv < 0, -t3 * v / dv.clamp(max=-1e-300), torch.ones_like(v))
        alpha = torch.minimum(alpha, ratio.flatten(1).amin(1).clamp(max=1.0))
    return alpha
