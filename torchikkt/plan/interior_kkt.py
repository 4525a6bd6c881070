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

import numpy as np
import scipy.linalg
import torch

from ..problem.windows import WindowJacobian
from .backends import BandFactor, LinearSolver
from .banded import BlockBandedMatrix
from .evaluation import (
    Evaluation,
    is_affine,
    lagrangian_gradient,
    sub_evaluation,
    term_jacobian,
    window_hessian,
)
from .model import Model

__all__ = [
    "BarrierSystem",
    "InteriorStep",
    "SceneSchur",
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
class SceneSchur:
    """One scene's equality rows with its factor (host float64, numpy): ``A (m, T n)``,
    ``Y = Ĥ⁻¹ Aᵀ``, the damped Schur complement ``A Y + ε I`` and ``ε λ`` (the proximal
    term toward the current ``λ``; :func:`factorize_system`)."""

    amat: np.ndarray
    ymat: np.ndarray
    schur: np.ndarray
    prox: np.ndarray
    lu: tuple[np.ndarray, np.ndarray] | None = None  # its LU factors (LAPACK getrf)

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """``(A Y + ε I)⁻¹ rhs`` by the LU factors (those of ``numpy.linalg.solve``, whose
        results these are bit for bit).

        Raises:
            numpy.linalg.LinAlgError: the matrix is singular.
        """
        if self.lu is None:
            raise np.linalg.LinAlgError("singular Schur complement")
        sol, info = GETRS(self.lu[0], self.lu[1], rhs)
        if info != 0:
            raise np.linalg.LinAlgError(f"getrs failed (info {info})")
        return sol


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
        mu_s: per inequality term, ``μ / s``.
        mu: ``(B,)``.
        rho: ``(B,)`` the shift.
        factors: per scene the Cholesky factor of ``hessian + δ I`` (:func:`factorize_system`;
            ``None`` where none was found).
        schur: per scene its :class:`SceneSchur` (``None`` without equality rows or factor).
    """

    hessian: BlockBandedMatrix
    grad_f: torch.Tensor
    ev: Evaluation
    lam_h: list[torch.Tensor]
    s: list[torch.Tensor]
    z: list[torch.Tensor]
    sigma: list[torch.Tensor]
    mu_s: list[torch.Tensor]
    mu: torch.Tensor
    rho: torch.Tensor
    factors: list[BandFactor | None] = field(default_factory=list)
    schur: list[SceneSchur | None] = field(default_factory=list)

    def select(self, rows: torch.Tensor) -> BarrierSystem:
        """The systems of the scenes ``rows`` (their factors too)."""
        pick = rows.tolist()
        return BarrierSystem(
            self.hessian.select(rows), self.grad_f[rows], sub_evaluation(self.ev, rows),
            [v[rows] for v in self.lam_h], [v[rows] for v in self.s],
            [v[rows] for v in self.z], [v[rows] for v in self.sigma],
            [v[rows] for v in self.mu_s], self.mu[rows],
            self.rho[rows], [self.factors[i] for i in pick] if self.factors else [],
            [self.schur[i] for i in pick] if self.schur else [],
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
    sigma = [zi / si for si, zi in zip(s, z)]
    fused, prep = ev.fused, model.prepared
    stacked: set[int] = set()  # the affine inequalities: one product for their Gram
    if fused is not None and fused.ineq is not None:
        if hess.data[0].numel() == fused.ineq.band_size:
            # (on the CPU in float64 scipy's product on the rows' host map, ~15 µs a call)
            gram = fused.ineq.gram(fused.flat(sigma, fused.ineq_pos))
            hess.data += gram.reshape(hess.data.shape)
            stacked.update(fused.ineq_pos)
    for j, (v, sig) in enumerate(zip(ev.ineq, sigma)):
        if j not in stacked and v.values.shape[1] > 0:
            hess.add_gram(term_jacobian(v), sig)
    rho = _equality_shift(hess, ev)
    stacked = set()
    if fused is not None and fused.eq is not None and prep.eq_gram is not None:
        hess.data += rho[:, None, None, None, None] * prep.eq_gram.data  # constant Σ J_hᵀ J_h
        stacked.update(fused.eq_pos)
    for j, v in enumerate(ev.eq):
        if j not in stacked and v.values.shape[1] > 0:
            hess.add_gram(term_jacobian(v), rho[:, None, None].expand_as(v.values))
    mu_s = [mu[:, None, None] / si for si in s]
    return BarrierSystem(
        hess, ev.gradient(), ev, list(lam_h), list(s), list(z), sigma, mu_s, mu, rho
    )


GETRF, GETRS = scipy.linalg.lapack.get_lapack_funcs(("getrf", "getrs"), dtype=np.float64)
"""LAPACK's LU of the small Schur complements, called directly (once per factorization, then
one solve per step)."""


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
    (the backend's :meth:`~torchikkt.plan.backends.ShiftedBands.factor`); the factors go to
    ``system.factors``, and with them the equality rows' Schur complement and its LU factors
    (:class:`SceneSchur`, ``system.schur``): every step of the iteration (its second-order
    corrections too) is then one banded solve and a small dense one per scene.

    Args:
        backend: factorizes.
        system: the scenes' systems.
        last: ``(B,)`` each scene's last ``δ`` (0: none).

    Returns:
        ``δ (B,)`` and ``ok (B,)`` (``False`` where no ``δ`` up to :data:`DELTA_MAX` helps).
    """
    bands = backend.shifted(system.hessian)  # (the band moved to the host once per matrix)
    deltas, factors = [], []
    for i, prev in enumerate(last.tolist()):
        factor = bands.factor(i)
        delta = 0.0
        if factor is None:
            delta = max(DELTA_MIN, SHRINK * prev) if prev > 0 else DELTA_FIRST
            grow = GROW if prev > 0 else GROW_FIRST
            while factor is None and delta <= DELTA_MAX:
                factor = bands.factor(i, delta)
                if factor is None:
                    delta *= grow
        factors.append(factor)
        deltas.append(delta)
    system.factors = factors
    system.schur = _schur_parts(system)
    ok = [f is not None for f in factors]
    return torch.tensor(deltas, dtype=last.dtype, device=last.device), torch.tensor(ok).to(
        last.device
    )


def _host(t: torch.Tensor) -> np.ndarray:
    """``t`` as a float64 numpy array on the host (its own memory where it is one)."""
    if t.device.type == "cpu" and t.dtype == torch.float64 and not t.requires_grad:
        return t.numpy()
    return t.detach().to(device="cpu", dtype=torch.float64).numpy()


def _schur_parts(system: BarrierSystem) -> list[SceneSchur | None]:
    """Per scene the :class:`SceneSchur` of its equality rows (``[]`` without any): ``Y``
    by the factor's solves, ``ε = 1e-12 tr(A Y) / m`` as the polish's."""
    ev = system.ev
    parts = [_dense_rows(term_jacobian(v)) for v in ev.eq if v.values.shape[1] > 0]
    if not parts:
        return []
    amat = parts[0] if len(parts) == 1 else np.concatenate(parts, 1)
    old = _host(_flat([v for v in system.lam_h if v.shape[1] > 0], amat.shape[0]))
    out: list[SceneSchur | None] = []
    for i, factor in enumerate(system.factors):
        if factor is None:
            out.append(None)
            continue
        a = amat[i]
        y = factor.solve(torch.from_numpy(np.ascontiguousarray(a.T))).numpy()
        schur = a @ y
        schur = 0.5 * (schur + schur.T)
        m = schur.shape[0]
        eps = 1e-12 * max(float(np.trace(schur)) / m, 1e-300)
        schur[np.diag_indices(m)] += eps
        lu, piv, info = GETRF(schur)
        out.append(SceneSchur(a, y, schur, eps * old[i], (lu, piv) if info == 0 else None))
    return out


def _dense_rows(jac: WindowJacobian) -> np.ndarray:
    """The rows of ``jac`` as a dense host array ``(B, R m, T n)`` (float64): per window slot
    one scatter of the ``R`` windows' blocks (a window's slots are distinct steps)."""
    vals = _host(jac.values)  # (B, R, m, K, n)
    b, r, m, k1, n = vals.shape
    index = jac.index.cpu().numpy()
    dense = np.zeros((r, jac.horizon + 1, b, m, n))
    rows = np.arange(r)
    for k in range(k1):
        dense[rows, index[:, k]] += vals[:, :, :, k].transpose(1, 0, 2, 3)
    return dense[:, 1:].transpose(2, 0, 3, 1, 4).reshape(b, r * m, jac.horizon * n)


def _flat(parts: list[torch.Tensor], b: int) -> torch.Tensor:
    """``parts`` (each ``(B, ...)``) flattened and joined: ``(B, Σ size)``."""
    flat = [v.reshape(b, -1) for v in parts]
    return flat[0] if len(flat) == 1 else torch.cat(flat, 1)


def _schur_solve(system: BarrierSystem, grad: torch.Tensor, c: torch.Tensor | None):
    """``dx`` and the new ``λ`` (flat) of ``Ĥ dx + Aᵀ λ = -∇``, ``A dx = -c`` per scene: the
    factor's solve for ``∇`` and the stored Schur complement (:class:`SceneSchur`), on the
    host; ``ok (B,)`` where it was solved to finite values."""
    b = grad.shape[0]
    g = _host(grad.reshape(b, -1))
    cc = None if c is None else _host(c)
    dx = np.zeros_like(g)
    lam = np.zeros((b, 0 if cc is None else cc.shape[1]))
    ok = np.zeros(b, dtype=bool)
    for i, factor in enumerate(system.factors):
        if factor is None:
            continue
        u = factor.solve(torch.from_numpy(g[i][:, None])).numpy()[:, 0]
        if cc is not None:
            part = system.schur[i]
            if part is None:
                continue
            try:
                lam[i] = part.solve(cc[i] - part.amat @ u + part.prox)
            except np.linalg.LinAlgError:
                continue
            u = u + part.ymat @ lam[i]
        dx[i] = -u
        ok[i] = bool(np.isfinite(u).all() and np.isfinite(lam[i]).all())
    return (
        torch.from_numpy(dx).to(grad).reshape(grad.shape),
        torch.from_numpy(lam).to(grad),
        torch.from_numpy(ok).to(grad.device),
    )


def barrier_step(
    system: BarrierSystem,
    residuals: tuple[list[torch.Tensor], list[torch.Tensor]] | None = None,
) -> InteriorStep:
    """The Newton step of ``system`` (factorized by :func:`factorize_system`): the constraint
    residuals ``h`` and ``g + s`` of the iterates, or ``residuals`` in their place (a
    second-order correction: its step of ``x`` and ``s`` only, ``lam_h`` and ``dz`` empty).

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
    rho3 = system.rho[:, None, None]
    # ∇f + J_gᵀ (μ S⁻¹ e + Σ r_g) + J_hᵀ ρ r_h: the Lagrangian gradient's products
    nu_g = [ms + sig * r for ms, sig, r in zip(system.mu_s, system.sigma, res_g)]
    grad = lagrangian_gradient(ev, [rho3 * r for r in res_h], nu_g)
    live = [r for v, r in zip(ev.eq, res_h) if v.values.shape[1] > 0]
    c = _flat(live, grad.shape[0]) if live else None
    dx, lam, ok = _schur_solve(system, grad, c)
    ds = _slack_steps(ev, dx, res_g)
    if residuals is not None:  # a correction: x and s only
        return InteriorStep(dx, [], ds, [], ok, torch.zeros_like(system.mu))
    lam_h, k = [], 0
    for v in system.lam_h:
        size = v[0].numel()
        lam_h.append(lam[:, k : k + size].reshape(v.shape) if v.shape[1] > 0 else v.clone())
        k += size if v.shape[1] > 0 else 0
    dz = [ms - zi - sig * dsi for ms, zi, sig, dsi in zip(system.mu_s, system.z, system.sigma, ds)]
    return InteriorStep(dx, lam_h, ds, dz, ok, torch.zeros_like(system.mu))


def _slack_steps(ev: Evaluation, dx: torch.Tensor, res_g: list[torch.Tensor]) -> list[torch.Tensor]:
    """``ds = -r - J_g dx`` per inequality term (the stacked affine ones in one product)."""
    ds: list[torch.Tensor | None] = [None] * len(ev.ineq)
    fused = ev.fused
    if fused is not None and fused.ineq is not None:
        b = dx.shape[0]
        padded = torch.cat([dx.new_zeros(b, 1, dx.shape[2]), dx], 1)  # x_0 is fixed
        prod = fused.ineq.values(padded, fused.flat(res_g, fused.ineq_pos))  # J dx + r
        for j, part in zip(fused.ineq_pos, fused.ineq.split(prod)):
            ds[j] = -part
    out = []
    for v, r, d in zip(ev.ineq, res_g, ds):
        if d is None:
            d = torch.zeros_like(r) if v.values.shape[1] == 0 else -r - term_jacobian(v).matvec(dx)
        out.append(d)
    return out


def boundary_step(values: list[torch.Tensor], steps: list[torch.Tensor], tau: torch.Tensor):
    """The fraction-to-the-boundary step size ``(B,)``: the largest ``α ≤ 1`` with
    ``v + α dv ≥ (1 - τ) v`` for every positive ``v`` of ``values`` (per scene ``τ (B,)``):
    ``τ / max(-dv / v)`` where that is above ``τ``."""
    b = tau.shape[0]
    parts = [(dv / v).reshape(b, -1) for v, dv in zip(values, steps) if v.numel() > 0]
    if not parts:
        return tau.new_ones(b)
    worst = (parts[0] if len(parts) == 1 else torch.cat(parts, 1)).amin(1)
    return tau / (-worst).clamp(min=tau)  # (1 where -worst ≤ τ: τ / τ is 1 exactly)
