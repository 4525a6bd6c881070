"""The ``"torch"`` backend: a batched block Cholesky in torch (a loop over time, any device).

All scenes of a batch are factorized at once: each time step is a handful of batched
``(B, n, n)`` operations, so the cost of a solve grows slowly with ``B`` and the code runs on
any device. The polish's KKT step is batched too (:func:`batched_kkt_step`): the working-set
rows of every scene, padded to the largest count, go through one batched Schur complement.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import torch

from .base import LinearSolver, register_backend
from .kkt_host import host_kkt_step
from .kkt_system import KKTStep, KKTSystem

if TYPE_CHECKING:  # the matrix type builds on the backends, not the reverse
    from ..banded import BlockBandedMatrix

__all__ = [
    "TorchBackend",
    "TorchBandFactor",
    "batched_kkt_step",
    "block_cholesky",
    "block_cholesky_solve",
    "block_cholesky_solve_many",
]


class TorchBackend(LinearSolver):
    """Batched block-banded Cholesky in torch (:func:`block_cholesky`)."""

    name = "torch"

    def solve(
        self, matrix: BlockBandedMatrix, rhs: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        lfac, ok = block_cholesky(matrix)
        return block_cholesky_solve(lfac, ok, rhs)

    def kkt_step(self, system: KKTSystem) -> KKTStep:
        """The polish's KKT step for all scenes at once (see :func:`batched_kkt_step`)."""
        return batched_kkt_step(system, self.schur_max_rows)

    def factorize(self, matrix: BlockBandedMatrix) -> TorchBandFactor | None:
        """The block Cholesky factor of :func:`block_cholesky` (``None`` where it fails)."""
        lfac, ok = block_cholesky(matrix)
        if not bool(ok.all()) or not bool(torch.isfinite(lfac).all()):
            return None
        return TorchBandFactor(lfac)


class TorchBandFactor:
    """The factor of :func:`block_cholesky` of one matrix, solved by
    :func:`block_cholesky_solve_many` (a :class:`~torchikkt.plan.backends.BandFactor`)."""

    def __init__(self, lfac: torch.Tensor) -> None:
        self.lfac = lfac

    def solve(self, rhs: torch.Tensor) -> torch.Tensor:
        """``H⁻¹ rhs`` for ``rhs (T n, k)``."""
        _, horizon, _, n, _ = self.lfac.shape
        z = block_cholesky_solve_many(self.lfac, rhs.to(self.lfac).reshape(1, horizon, n, -1))
        return z.reshape(rhs.shape).to(rhs)


def block_cholesky(matrix: BlockBandedMatrix) -> tuple[torch.Tensor, torch.Tensor]:
    """Batched block Cholesky factor ``H = L Lᵀ`` in the same block band layout.

    Returns:
        ``L (B, T, k+1, n, n)`` with ``L[:, s, d]`` the block ``(s, s - d)`` and
        ``ok (B,)`` (``False`` where a pivot block is not positive definite; the factor
        is then continued with an identity pivot and must not be used).
    """
    h, k, n = matrix.horizon, matrix.order, matrix.n
    data = matrix.data
    lfac = torch.zeros_like(data)
    ok = torch.ones(matrix.batch, dtype=torch.bool, device=data.device)
    eye = torch.eye(n, dtype=data.dtype, device=data.device)
    for s in range(h):
        kk = min(k, s)
        # off-diagonal blocks L[s, j] for j = s-kk .. s-1 (d = s - j from kk down to 1)
        for d in range(kk, 0, -1):
            j = s - d
            acc = data[:, s, d]
            # Σ_{i = s-kk}^{j-1} L[s, i] L[j, i]ᵀ, i.e. e = s - i from kk down to d+1
            if kk > d:
                e = torch.arange(d + 1, kk + 1, device=data.device)
                ls = lfac[:, s, e]  # (B, E, n, n) = L[s, s-e]
                lj = lfac[:, j, e - d]  # L[j, s-e] = L[j, j-(e-d)]
                acc = acc - torch.einsum("bepq,berq->bpr", ls, lj)
            lfac[:, s, d] = torch.linalg.solve_triangular(
                lfac[:, j, 0], acc.transpose(-1, -2), upper=False
            ).transpose(-1, -2)
        diag = data[:, s, 0]
        if kk > 0:
            ls = lfac[:, s, 1 : kk + 1]
            diag = diag - torch.einsum("bepq,berq->bpr", ls, ls)
        chol, info = torch.linalg.cholesky_ex(diag)
        bad = info != 0
        if bool(bad.any()):
            ok = ok & ~bad
            chol = torch.where(bad[:, None, None], eye, chol)
        lfac[:, s, 0] = chol
    return lfac, ok


def block_cholesky_solve(
    lfac: torch.Tensor, ok: torch.Tensor, rhs: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Solve ``L Lᵀ z = rhs`` with the factor of :func:`block_cholesky`.

    Args:
        lfac: ``(B, T, k+1, n, n)`` factor.
        ok: ``(B,)`` where the factor is valid.
        rhs: ``(B, T, n)``.

    Returns:
        ``z (B, T, n)`` (zero where not ``ok``) and ``ok`` (also ``False`` where ``z`` is not
        finite).
    """
    out = block_cholesky_solve_many(lfac, rhs[..., None])[..., 0]
    out = torch.where(ok[:, None, None], out, torch.zeros_like(out))
    return out, ok & torch.isfinite(out).flatten(1).all(1)


def block_cholesky_solve_many(lfac: torch.Tensor, rhs: torch.Tensor) -> torch.Tensor:
    """Solve ``L Lᵀ Z = R`` for ``M`` right-hand sides per scene.

    Args:
        lfac: ``(B, T, k+1, n, n)`` factor of :func:`block_cholesky`.
        rhs: ``(B, T, n, M)``.

    Returns:
        ``Z (B, T, n, M)``.
    """
    h, k = lfac.shape[1], lfac.shape[2] - 1
    z = torch.zeros_like(rhs)
    for s in range(h):
        acc = rhs[:, s]
        kk = min(k, s)
        if kk > 0:
            acc = acc - torch.einsum(
                "bepq,beqm->bpm", lfac[:, s, 1 : kk + 1], z[:, s - kk : s].flip(1)
            )
        z[:, s] = torch.linalg.solve_triangular(lfac[:, s, 0], acc, upper=False)
    out = torch.zeros_like(rhs)
    for s in range(h - 1, -1, -1):
        acc = z[:, s]
        kk = min(k, h - 1 - s)
        if kk > 0:
            idx = torch.arange(1, kk + 1, device=rhs.device)
            blocks = lfac[:, s + idx, idx]  # (B, kk, n, n) = L[s+d, s]
            acc = acc - torch.einsum("beqp,beqm->bpm", blocks, out[:, s + 1 : s + kk + 1])
        out[:, s] = torch.linalg.solve_triangular(lfac[:, s, 0].transpose(-1, -2), acc, upper=True)
    return out


def _working_rows(system: KKTSystem):
    """The working-set rows of every scene, compacted and padded to the largest count.

    Returns:
        ``A (B, M, T, n)`` dense rows, ``c (B, M)``, ``ν_old (B, M)``, ``bounded (B, M)``
        (inequality rows), ``real (B, M)`` (not padding) and, per term, the positions
        ``(b, r, i, slot)`` of its rows (to scatter ``ν`` back).
    """
    b = system.batch
    horizon, n = system.grad_f.shape[1], system.grad_f.shape[2]
    dev, dt = system.grad_f.device, system.grad_f.dtype
    terms = [
        (jac, vals, nu, torch.ones_like(vals, dtype=torch.bool), False)
        for jac, vals, nu in zip(system.eq_jac, system.eq_values, system.nu_h)
    ] + [
        (jac, vals, nu, act, True)
        for jac, vals, nu, act in zip(
            system.ineq_jac, system.ineq_values, system.nu_g, system.active
        )
    ]
    counts = torch.zeros(b, dtype=torch.long, device=dev)
    where = []
    for term in terms:
        mask = term[3]
        flat = mask.flatten(1)  # (B, R m), row-major like torch.nonzero
        pos = torch.nonzero(mask)  # (N, 3): b, r, i
        rank = (torch.cumsum(flat.long(), 1) - 1)[flat]  # position among the scene's rows
        where.append((pos, counts[pos[:, 0]] + rank))
        counts = counts + flat.sum(1)
    m = int(counts.max()) if b else 0
    amat = torch.zeros(b, m, horizon + 1, n, dtype=dt, device=dev)
    c = torch.zeros(b, m, dtype=dt, device=dev)
    nu_old = torch.zeros_like(c)
    bounded = torch.zeros(b, m, dtype=torch.bool, device=dev)
    for (jac, vals, nu, _, is_ineq), (pos, slot) in zip(terms, where):
        if pos.shape[0] == 0:
            continue
        bi, ri, ii = pos[:, 0], pos[:, 1], pos[:, 2]
        rows = jac.values[bi, ri, ii]  # (N, K, n)
        cols = jac.index[ri]  # (N, K) state indices (0 = the fixed x_0, dropped below)
        k1 = cols.shape[1]
        amat.index_put_(
            (bi[:, None].expand(-1, k1), slot[:, None].expand(-1, k1), cols),
            rows.to(dt),
            accumulate=True,
        )
        c[bi, slot] = vals[bi, ri, ii].to(dt)
        nu_old[bi, slot] = nu[bi, ri, ii].to(dt)
        bounded[bi, slot] = is_ineq
    real = torch.arange(m, device=dev)[None, :] < counts[:, None]
    return amat[:, :, 1:], c, nu_old, bounded, real, where, terms


def batched_kkt_step(system: KKTSystem, schur_max_rows: int = 400) -> KKTStep:
    """The polish's KKT step for all scenes of ``system`` at once, in torch.

    Per scene the step is that of the host (:func:`~.kkt_host.host_kkt_step`): with
    ``Ĥ = L Lᵀ`` (:func:`block_cholesky`), ``u = Ĥ⁻¹ ∇f``, ``Y = Ĥ⁻¹ Aᵀ`` and the Schur
    complement ``S = A Y``, ``(S + εI) ν = c - A u + ε ν_old`` and ``dx = -(u + Y ν)``, with
    the same proximal ``ε = 1e-12 tr(S)/m``. The working-set rows of all scenes are padded to
    the largest count (padding rows get ``S_ii = 1`` and ``ν = 0``). Scenes where that ``ν``
    is negative on an inequality row (the working set must shrink), where a factorization
    fails, or all scenes when there are more than ``schur_max_rows`` rows, are handed to the
    host step, which solves the bound-constrained dual QP (or a sparse LU).
    """
    b = system.batch
    amat, c, nu_old, bounded, real, where, terms = _working_rows(system)
    m = amat.shape[1]
    if b == 0 or m > schur_max_rows:
        return host_kkt_step(system, schur_max_rows)
    dt = system.grad_f.dtype
    lfac, ok = block_cholesky(system.hessian)
    u, ok = block_cholesky_solve(lfac, ok, system.grad_f)
    horizon, n = u.shape[1], u.shape[2]
    if m > 0:
        ymat = block_cholesky_solve_many(lfac, amat.permute(0, 2, 3, 1))  # (B, T, n, M)
        yflat = ymat.reshape(b, horizon * n, m)
        aflat = amat.reshape(b, m, horizon * n)
        schur = aflat @ yflat
        schur = 0.5 * (schur + schur.transpose(1, 2))
        pad = (~real).to(dt)
        trace = (torch.diagonal(schur, dim1=1, dim2=2) * real.to(dt)).sum(1)
        count = real.sum(1).clamp(min=1).to(dt)
        eps = 1e-12 * torch.clamp(trace / count, min=1e-300)
        mat = schur + torch.diag_embed(eps[:, None] * real.to(dt) + pad)
        rhs = (c - (aflat @ u.reshape(b, -1, 1))[..., 0] + eps[:, None] * nu_old) * real.to(dt)
        chol, info = torch.linalg.cholesky_ex(mat)
        ok = ok & (info == 0)
        eye = torch.eye(m, dtype=dt, device=mat.device).expand_as(mat)
        chol = torch.where(ok[:, None, None], chol, eye)
        nu = torch.cholesky_solve(rhs[..., None], chol)[..., 0] * real.to(dt)
        dx = -(u + (yflat @ nu[..., None])[..., 0].reshape(b, horizon, n))
        # rows that must leave the working set: the host's dual QP does that
        ok = ok & ~((nu < 0) & bounded & real).any(1)
    else:
        nu = c
        dx = -u
    ok = ok & torch.isfinite(dx).flatten(1).all(1) & torch.isfinite(nu).all(1)
    dx = torch.where(ok[:, None, None], dx, torch.zeros_like(dx))
    out_nu = [v.clone() for v in system.nu_h] + [v.clone() for v in system.nu_g]
    for target, (pos, slot) in zip(out_nu, where):
        if pos.shape[0] == 0:
            continue
        keep = ok[pos[:, 0]]
        p, sl = pos[keep], slot[keep]
        target[p[:, 0], p[:, 1], p[:, 2]] = nu[p[:, 0], sl].to(target.dtype)
    n_eq = len(system.nu_h)
    step = KKTStep(dx, out_nu[:n_eq], out_nu[n_eq:], ok, torch.zeros_like(system.rho))
    rest = torch.nonzero(~ok).flatten()
    if rest.numel() > 0:
        step = _merge_host(system, step, rest, schur_max_rows)
    return step


def _merge_host(system: KKTSystem, step: KKTStep, rest: torch.Tensor, schur_max_rows: int):
    """``step`` with the scenes ``rest`` solved by the host step instead."""
    sub = dataclasses.replace(
        system,
        hessian=system.hessian.select(rest),
        grad_f=system.grad_f[rest],
        grad_l=system.grad_l[rest],
        eq_jac=[dataclasses.replace(j, values=j.values[rest]) for j in system.eq_jac],
        eq_values=[v[rest] for v in system.eq_values],
        nu_h=[v[rest] for v in system.nu_h],
        ineq_jac=[dataclasses.replace(j, values=j.values[rest]) for j in system.ineq_jac],
        ineq_values=[v[rest] for v in system.ineq_values],
        nu_g=[v[rest] for v in system.nu_g],
        active=[a[rest] for a in system.active],
        rho=system.rho[rest],
        damped=None if system.damped is None else system.damped[rest],
        damping=None if system.damping is None else system.damping[rest],
    )
    host = host_kkt_step(sub, schur_max_rows)
    step.dx[rest] = host.dx
    for dst, src in zip(step.nu_h + step.nu_g, host.nu_h + host.nu_g):
        dst[rest] = src
    step.ok[rest] = host.ok
    if step.damping is not None and host.damping is not None:
        step.damping[rest] = host.damping.to(step.damping)
    return step


register_backend(TorchBackend.name, TorchBackend)
