"""The ``"dense"`` backend: dense Cholesky of the whole matrix (a reference for tests)."""

from __future__ import annotations

import torch

from ..banded import BlockBandedMatrix
from .base import LinearSolver, register_backend

__all__ = ["DenseBackend"]


class DenseBackend(LinearSolver):
    """:func:`torch.linalg.cholesky_ex` of the dense ``(T n, T n)`` matrices; tests only."""

    name = "dense"

    def solve(
        self, matrix: BlockBandedMatrix, rhs: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        chol, info = torch.linalg.cholesky_ex(matrix.to_dense())
        ok = info == 0
        safe = torch.where(ok[:, None, None], chol, torch.eye(chol.shape[-1]).to(chol))
        z = torch.cholesky_solve(rhs.reshape(matrix.batch, -1, 1), safe).reshape(rhs.shape)
        z = torch.where(ok[:, None, None], z, torch.zeros_like(z))
        return z, ok & torch.isfinite(z).flatten(1).all(1)


register_backend(DenseBackend.name, DenseBackend)
