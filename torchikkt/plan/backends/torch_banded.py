"""The ``"torch"`` backend: a batched block Cholesky in torch (a loop over time, any device).

All scenes of a batch are factorized at once: each time step is a handful of batched
``(B, n, n)`` operations, so the cost of a solve grows slowly with ``B`` and the code runs on
any device.
"""

from __future__ import annotations

import torch

from ..banded import BlockBandedMatrix
from .base import LinearSolver, register_backend

__all__ = ["TorchBackend", "block_cholesky", "block_cholesky_solve"]


class TorchBackend(LinearSolver):
    """Batched block-banded Cholesky in torch (:func:`block_cholesky`)."""

    name = "torch"

    def solve(
        self, matrix: BlockBandedMatrix, rhs: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        lfac, ok = block_cholesky(matrix)
        return block_cholesky_solve(lfac, ok, rhs)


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
    h, k = lfac.shape[1], lfac.shape[2] - 1
    z = torch.zeros_like(rhs)
    for s in range(h):
        acc = rhs[:, s]
        kk = min(k, s)
        if kk > 0:
            acc = acc - torch.einsum(
                "bepq,beq->bp", lfac[:, s, 1 : kk + 1], z[:, s - kk : s].flip(1)
            )
        z[:, s] = torch.linalg.solve_triangular(lfac[:, s, 0], acc[..., None], upper=False)[..., 0]
    out = torch.zeros_like(rhs)
    for s in range(h - 1, -1, -1):
        acc = z[:, s]
        kk = min(k, h - 1 - s)
        if kk > 0:
            # Σ_{d=1..kk} L[s+d, s]ᵀ out[s+d], L[s+d, s] = lfac[:, s+d, d]
            idx = torch.arange(1, kk + 1, device=rhs.device)
            blocks = lfac[:, s + idx, idx]  # (B, kk, n, n)
            acc = acc - torch.einsum("beqp,beq->bp", blocks, out[:, s + 1 : s + kk + 1])
        out[:, s] = torch.linalg.solve_triangular(
            lfac[:, s, 0].transpose(-1, -2), acc[..., None], upper=True
        )[..., 0]
    out = torch.where(ok[:, None, None], out, torch.zeros_like(out))
    return out, ok & torch.isfinite(out).flatten(1).all(1)


register_backend(TorchBackend.name, TorchBackend)
